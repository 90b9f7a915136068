"""Env transforms of the method: the residual action and the human intervention.

With both, the acting policy outputs the residual as ``action``; the environment executes
``clip(a_base + a_res)``, or the operator's action when it intervenes, and reports what it
executed under ``next`` (TorchRL keeps the policy's ``action`` as it was; what a step did
lands in its ``next``). ``reshil.storing.format_transitions`` turns that into the stored
layout. Compose them as ``Compose(InterventionTransform(...), ResidualActionTransform(...))``:
inverse transforms run last-to-first, so the residual is added before the operator looks.
"""

from __future__ import annotations

from typing import Protocol, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import Compose, Transform

from reshil import keys


class BasePolicy(Protocol):
    """A frozen TensorDict module that writes ``action_base`` from the observation.

    Optional ``reset(mask)``: a stateful base policy (action chunks, temporal ensembling)
    clears its state for the sub-envs where ``mask`` is True (all if None). Its rows carry
    ``env_index`` so it knows which sub-env each row belongs to.
    """

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase: ...


class Operator(Protocol):
    """A person (or the simulated operator) watching one environment.

    Sees the observation and the proposed executed action; returns the human action
    (a tensor shaped like the action) when it intervenes, else ``None``.
    """

    def __call__(self, observation: TensorDictBase, proposed_action: torch.Tensor
                 ) -> torch.Tensor | None: ...


def _reset_mask(tensordict: TensorDictBase | None) -> torch.Tensor | None:
    """The sub-envs being reset (``_reset``), or None when all are."""
    return None if tensordict is None else tensordict.get("_reset", None)


def _set_step_report_defaults(tensordict: TensorDictBase, action: torch.Tensor,
                              *action_keys: str) -> None:
    """At reset, the keys a step reports hold placeholders (specs require every key)."""
    for key in action_keys:
        if key not in tensordict.keys():
            tensordict.set(key, torch.zeros_like(action))


class ResidualActionTransform(Transform):
    """Adds the frozen base action: ``executed = clip(a_base + a_res, action bounds)``.

    Forward path: writes ``action_base = base_policy(observation)`` into the observation at
    reset and after every step, so that ``("next", "action_base")`` is stored and the
    critic's target never re-runs the base policy. At reset it first resets a stateful base
    policy, only for the sub-envs being reset.

    Inverse path: the policy's ``action`` is the residual. A non-finite residual row falls
    back to the base action and is reported as ``("next", "residual_nan")``; the executed
    action is reported as ``("next", "action_executed")``.

    Args:
      base_policy: frozen module writing ``action_base`` (see ``BasePolicy``).
      low, high: the action bounds; taken from the parent's action spec if omitted.

    Example:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> from torchrl.envs.utils import check_env_specs
        >>> base = TensorDictModule(lambda o: -0.5 * o[..., :1], in_keys=["observation"],
        ...                         out_keys=["action_base"])
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), ResidualActionTransform(base))
        >>> check_env_specs(env)
        >>> td = env.reset()
        >>> td["action"] = torch.zeros(1)       # zero residual: execute the base action
        >>> bool((env.step(td)["next", "action_executed"] == td["action_base"]).all())
        True
    """

    def __init__(self, base_policy: TensorDictModuleBase, *,
                 low: torch.Tensor | float | None = None,
                 high: torch.Tensor | float | None = None) -> None:
        super().__init__(in_keys=[], out_keys=[keys.ACTION_BASE],
                         in_keys_inv=[keys.ACTION], out_keys_inv=[keys.ACTION])
        self.base_policy = base_policy
        self._low, self._high = low, high
        self.nan_residuals = 0  # rows whose residual was not finite, over the lifetime
        self._last_base: torch.Tensor | None = None  # a_base last written, per sub-env

    def _bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        if self._low is not None and self._high is not None:
            return torch.as_tensor(self._low), torch.as_tensor(self._high)
        spec = self.parent.full_action_spec[keys.ACTION]
        if not isinstance(spec, Bounded):
            raise TypeError(f"the action spec must be Bounded to clip, got {type(spec).__name__}"
                            "; pass low/high to ResidualActionTransform")
        return spec.space.low, spec.space.high

    def _base_action(self, tensordict: TensorDictBase,
                     env_index: torch.Tensor | None = None) -> torch.Tensor:
        """a_base for the rows of ``tensordict`` (sub-envs ``env_index``, default all)."""
        rows = tensordict.clone(False)
        if env_index is None:
            env_index = (torch.arange(rows.numel()).reshape(rows.batch_size)
                         if rows.batch_size else torch.tensor(0))
        rows.set(keys.ENV_INDEX, env_index)
        with torch.no_grad():
            return self.base_policy(rows).get(keys.ACTION_BASE)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._last_base = self._base_action(next_tensordict)
        next_tensordict.set(keys.ACTION_BASE, self._last_base)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
               ) -> TensorDictBase:
        mask = _reset_mask(tensordict)
        partial = mask is not None and self._last_base is not None and not bool(mask.all())
        if hasattr(self.base_policy, "reset"):
            self.base_policy.reset(None if mask is None else mask.reshape(-1))
        if partial:  # query only the sub-envs being reset: a stateful policy's other rows
            # must not advance (TorchRL's reset tensordict holds only "_reset")
            reset_rows = torch.nonzero(mask.reshape(-1)).reshape(-1)
            base = self._last_base.clone()
            flat = base.reshape(mask.numel(), -1)
            flat[reset_rows] = self._base_action(
                tensordict_reset.reshape(-1)[reset_rows], reset_rows).reshape(
                    len(reset_rows), -1)
        else:
            base = self._base_action(tensordict_reset)
        self._last_base = base
        tensordict_reset.set(keys.ACTION_BASE, base)
        _set_step_report_defaults(tensordict_reset, base, keys.ACTION_EXECUTED)
        tensordict_reset.set(keys.RESIDUAL_NAN,
                             torch.zeros(*tensordict_reset.batch_size, 1, dtype=torch.bool))
        return tensordict_reset

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        residual = tensordict.get(keys.ACTION)
        base = tensordict.get(keys.ACTION_BASE)
        bad = ~torch.isfinite(residual).all(-1, keepdim=True)
        if bad.any():
            self.nan_residuals += int(bad.sum())
            residual = torch.where(bad, torch.zeros_like(residual), residual)
        if not torch.isfinite(base).all():
            raise ValueError(f"the base policy produced a non-finite action_base {base}; "
                             "nothing was executed")
        low, high = self._bounds()
        executed = torch.clamp(base + residual, low.to(base), high.to(base))
        tensordict.set(keys.ACTION, executed)
        tensordict.set(keys.ACTION_EXECUTED, executed)
        tensordict.set(keys.RESIDUAL_NAN, bad)
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase
              ) -> TensorDictBase:
        next_tensordict = super()._step(tensordict, next_tensordict)
        for key in (keys.ACTION_EXECUTED, keys.RESIDUAL_NAN):
            next_tensordict.set(key, tensordict.get(key))
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        action = self.parent.full_action_spec[keys.ACTION]
        # A base policy's output is not guaranteed in bounds (the executed action is).
        observation_spec[keys.ACTION_BASE] = Unbounded(
            shape=action.shape, dtype=action.dtype, device=action.device)
        observation_spec[keys.ACTION_EXECUTED] = action.clone()
        observation_spec[keys.RESIDUAL_NAN] = Categorical(
            2, shape=(*observation_spec.shape, 1), dtype=torch.bool,
            device=observation_spec.device)
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        """The policy's action is a residual: unbounded in sign, up to the full range."""
        action = input_spec["full_action_spec", keys.ACTION]
        width = (action.space.high - action.space.low) if isinstance(action, Bounded) else None
        if width is not None:
            input_spec["full_action_spec", keys.ACTION] = Bounded(
                low=-width, high=width, shape=action.shape, dtype=action.dtype,
                device=action.device)
        return input_spec


class InterventionTransform(Transform):
    """Lets an operator override the proposed action of each sub-env.

    Inverse path: for each sub-env, ``operators[i](observation, proposed_action)``; where it
    returns an action, that is executed instead. The step reports ``("next",
    "intervention")`` (bool), ``("next", "action_human")`` (zeros where nobody acted) and
    ``("next", "action_executed")``. It changes no reward.

    Args:
      operators: one operator per sub-env (a single one for an unbatched env).
      low, high: bounds the human action is clipped to (from the action spec if omitted).

    Example:
        >>> import torch
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> always = lambda observation, proposed: torch.full_like(proposed, 0.5)
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), InterventionTransform([always]))
        >>> out = env.rand_step(env.reset())
        >>> out["next", "intervention"].item(), out["next", "action_executed"].item()
        (True, 0.5)
    """

    def __init__(self, operators: Sequence[Operator], *,
                 low: torch.Tensor | float | None = None,
                 high: torch.Tensor | float | None = None) -> None:
        super().__init__(in_keys=[], out_keys=[keys.INTERVENTION, keys.ACTION_HUMAN],
                         in_keys_inv=[keys.ACTION], out_keys_inv=[keys.ACTION])
        self.operators = list(operators)
        if not self.operators:
            raise ValueError("operators must hold one operator per sub-env, got none")
        self._low, self._high = low, high

    def _bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        if self._low is not None and self._high is not None:
            return torch.as_tensor(self._low), torch.as_tensor(self._high)
        spec = self.parent.full_action_spec[keys.ACTION]
        return spec.space.low, spec.space.high

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        proposed = tensordict.get(keys.ACTION)
        rows = tensordict.reshape(-1)
        flat = proposed.reshape(rows.numel(), -1)
        if len(self.operators) != rows.numel():
            raise ValueError(f"{len(self.operators)} operators for {rows.numel()} sub-envs")
        human = torch.zeros_like(flat)
        intervened = torch.zeros(rows.numel(), 1, dtype=torch.bool)
        low, high = self._bounds()
        for i, operator in enumerate(self.operators):
            action = operator(rows[i], flat[i])
            if action is None:
                continue
            action = torch.as_tensor(action, dtype=flat.dtype).reshape(flat[i].shape)
            if not torch.isfinite(action).all():
                raise ValueError(f"operator {i} returned a non-finite action: {action}")
            human[i] = torch.clamp(action, low.to(action), high.to(action))
            intervened[i] = True
        executed = torch.where(intervened, human, flat).reshape(proposed.shape)
        shape = (*tensordict.batch_size, 1)
        tensordict.set(keys.ACTION, executed)
        tensordict.set(keys.ACTION_EXECUTED, executed)
        tensordict.set(keys.ACTION_HUMAN, human.reshape(proposed.shape))
        tensordict.set(keys.INTERVENTION, intervened.reshape(shape))
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase
              ) -> TensorDictBase:
        for key in (keys.INTERVENTION, keys.ACTION_HUMAN, keys.ACTION_EXECUTED):
            next_tensordict.set(key, tensordict.get(key))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
               ) -> TensorDictBase:
        mask = _reset_mask(tensordict)
        for i, operator in enumerate(self.operators):
            if hasattr(operator, "reset") and (mask is None or bool(mask.reshape(-1)[i])):
                operator.reset()
        action = self.parent.full_action_spec[keys.ACTION].zero()
        action = action.expand(*tensordict_reset.batch_size, *action.shape[-1:]).clone()
        _set_step_report_defaults(tensordict_reset, action, keys.ACTION_EXECUTED,
                                  keys.ACTION_HUMAN)
        tensordict_reset.set(keys.INTERVENTION,
                             torch.zeros(*tensordict_reset.batch_size, 1, dtype=torch.bool))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        action = self.parent.full_action_spec[keys.ACTION]
        observation_spec[keys.INTERVENTION] = Categorical(
            2, shape=(*observation_spec.shape, 1), dtype=torch.bool,
            device=observation_spec.device)
        observation_spec[keys.ACTION_HUMAN] = Unbounded(
            shape=action.shape, dtype=action.dtype, device=action.device)
        observation_spec[keys.ACTION_EXECUTED] = action.clone()
        return observation_spec


class TransitionCounter(Transform):
    """Numbers the steps of an env: ``("next", "transition_index")`` is 0, 1, 2, ... over
    the env's life (across episodes), and ``count`` is how many steps it took. A learner
    fed by another process checks with it that every transition arrived once, in order.
    """

    def __init__(self) -> None:
        super().__init__(in_keys=[], out_keys=[keys.TRANSITION_INDEX])
        self.count = 0

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase
              ) -> TensorDictBase:
        rows = next_tensordict.numel()
        index = torch.arange(self.count, self.count + rows).reshape(
            *next_tensordict.batch_size, 1)
        self.count += rows
        next_tensordict.set(keys.TRANSITION_INDEX, index)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
               ) -> TensorDictBase:
        tensordict_reset.set(keys.TRANSITION_INDEX, torch.full(
            (*tensordict_reset.batch_size, 1), -1, dtype=torch.long))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[keys.TRANSITION_INDEX] = Unbounded(
            shape=(*observation_spec.shape, 1), dtype=torch.long,
            device=observation_spec.device)
        return observation_spec


def find_transform(env, kind: type) -> Transform | None:
    """The first transform of type ``kind`` in ``env``'s transforms (nested Composes too)."""
    stack = [getattr(env, "transform", None)]
    while stack:
        part = stack.pop(0)
        if isinstance(part, kind):
            return part
        if isinstance(part, Compose):
            stack[:0] = list(part)
    return None
