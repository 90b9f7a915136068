"""TD3 + residual penalty + masked BC: the Res-HIL loss (SPEC section 4.5); and SAC with
HIL-SERL's target (no entropy term in the backup) for the full-policy baseline."""

from __future__ import annotations

import dataclasses

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torchrl.objectives import SACLoss, TD3Loss, ValueEstimators

from reshil import keys


def masked_bc_loss(residual: torch.Tensor, target_residual: torch.Tensor,
                   mask: torch.Tensor) -> torch.Tensor:
    """Mean over masked rows of ``||a_res - (a_human - a_base)||^2``; 0 with no such row."""
    mask = mask.reshape(-1).bool()
    if not mask.any():
        return residual.sum() * 0.0  # keeps the graph, contributes nothing
    error = (residual - target_residual).pow(2).sum(-1).reshape(-1)
    return error[mask].mean()


def residual_penalty(residual: torch.Tensor) -> torch.Tensor:
    """Mean over rows of ``||a_res||^2``."""
    return residual.pow(2).sum(-1).mean()


class _AddBase(TensorDictModuleBase):
    """``action = action_base + action_residual``: turns the residual actor into an actor of
    executed actions, so TD3's target computation applies unchanged."""

    def __init__(self, base_key, residual_key, action_key) -> None:
        super().__init__()
        self.set_keys(base_key, residual_key, action_key)

    def set_keys(self, base_key, residual_key, action_key) -> None:
        self.in_keys = [base_key, residual_key]
        self.out_keys = [action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        base, residual = (tensordict.get(key) for key in self.in_keys)
        tensordict.set(self.out_keys[0], base + residual)
        return tensordict


class TD3BCResidualLoss(TD3Loss):
    """The Res-HIL objective for a residual actor on top of a frozen base policy.

    Critic (TD3's ``value_loss``, with MSE): ``y = r~ + gamma (1 - d) min_i Q'_i(o', a')`` with
    ``a' = clip(a_base' + pi'(o', a_base') + clip(eps, -c, c))`` built from the stored next
    base action; each critic regresses ``Q_i(o, a)`` on the stored *executed* action, and the
    loss is the sum over critics of the mean squared error.

    Actor: ``-Q_1(o, clip(a_base + a_res)) + lambda_res ||a_res||^2 + lambda_bc L_BC``
    (clipped to the action bounds as the env executes it; the critics are only ever
    trained on in-bound actions), where
    ``L_BC`` is the mean of ``||a_res - (a_human - a_base)||^2`` over the rows with a human
    action (``intervention``: demonstrations and interventions; zero when there is none).
    The critics' parameters are detached in the actor loss, and the base policy is never run:
    ``a_base`` comes from the data.

    Everything else is TorchRL's ``TD3Loss``: functional parameters and target networks
    (``convert_to_functional``; use ``SoftUpdate``), the vmapped critics, the TD(0) value
    estimator, ``set_keys``. ``forward`` returns the terms separately; ``value_loss`` and
    ``actor_loss`` are separate methods so the loop can delay the actor. Only ``actor_loss``
    is rewritten: TD3's maximises Q alone and does not expose the actor's output, which the
    residual penalty and the BC term need.

    Args:
      actor_network: residual actor reading ``observation`` and ``action_base``, writing
        ``action_residual`` (``reshil.networks.make_residual_actor``).
      qvalue_network: critic reading ``observation`` and ``action``, writing
        ``state_action_value`` (``reshil.networks.make_critic``); copied per critic.
      action_spec / bounds: the executed action's bounds (one of the two).
      gamma: discount (the paper: 0.97).
      lambda_res, lambda_bc: weights of the residual penalty and the BC term (0.005, 0.4).
      policy_noise, noise_clip: target policy smoothing (0.2, 0.5).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from reshil.networks import make_critic, make_residual_actor
        >>> loss = TD3BCResidualLoss(make_residual_actor(3, 2), make_critic(3, 2),
        ...                          bounds=(-1.0, 1.0))
        >>> n = 8
        >>> batch = TensorDict({
        ...     "observation": torch.randn(n, 3), "action_base": torch.rand(n, 2) - 0.5,
        ...     "action": torch.rand(n, 2) - 0.5, "action_human": torch.zeros(n, 2),
        ...     "intervention": torch.zeros(n, 1, dtype=torch.bool),
        ...     "next": TensorDict({"observation": torch.randn(n, 3),
        ...                         "action_base": torch.rand(n, 2) - 0.5,
        ...                         "reward_shaped": torch.zeros(n, 1),
        ...                         "done": torch.zeros(n, 1, dtype=torch.bool),
        ...                         "terminated": torch.zeros(n, 1, dtype=torch.bool)}, [n])},
        ...     batch_size=[n])
        >>> sorted(loss(batch).keys())  # doctest: +NORMALIZE_WHITESPACE
        ['loss_actor', 'loss_actor_bc', 'loss_actor_residual', 'loss_actor_rl', 'loss_qvalue',
         'next_state_value', 'pred_value', 'state_action_value_actor', 'target_value']
    """

    @dataclasses.dataclass
    class _AcceptedKeys(TD3Loss._AcceptedKeys):
        """Keys TD3 reads, plus: ``action_base`` (a_base, root and next),
        ``action_residual`` (the actor's output), ``action_human`` (BC target), ``bc_mask``
        (rows with a human action). ``reward`` defaults to the shaped reward."""

        action_base: str = keys.ACTION_BASE
        action_residual: str = keys.ACTION_RESIDUAL
        action_human: str = keys.ACTION_HUMAN
        bc_mask: str = keys.INTERVENTION
        reward: str = keys.REWARD_SHAPED

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        actor_network: TensorDictModule,
        qvalue_network: TensorDictModule,
        *,
        action_spec=None,
        bounds: tuple[float, float] | None = None,
        gamma: float = 0.97,
        lambda_res: float = 0.005,
        lambda_bc: float = 0.4,
        policy_noise: float = 0.2,
        noise_clip: float = 0.5,
        num_qvalue_nets: int = 2,
        deactivate_vmap: bool = False,
    ) -> None:
        for name, value in (("lambda_res", lambda_res), ("lambda_bc", lambda_bc)):
            if value < 0:
                raise ValueError(f"{name} must be >= 0, got {value}")
        if not 0 <= gamma <= 1:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        executed_actor = TensorDictSequential(
            actor_network, _AddBase(keys.ACTION_BASE, keys.ACTION_RESIDUAL, keys.ACTION))
        super().__init__(executed_actor, qvalue_network, action_spec=action_spec,
                         bounds=bounds, num_qvalue_nets=num_qvalue_nets,
                         policy_noise=policy_noise, noise_clip=noise_clip,
                         loss_function="l2", deactivate_vmap=deactivate_vmap)
        self.lambda_res = lambda_res
        self.lambda_bc = lambda_bc
        self.make_value_estimator(ValueEstimators.TD0, gamma=gamma)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        super()._forward_value_estimator_keys(**kwargs)
        if hasattr(self, "actor_network"):  # keep the residual -> executed step on the keys
            k, sequence = self.tensor_keys, self.actor_network
            sequence.module[-1].set_keys(k.action_base, k.action_residual, k.action)
            sequence.in_keys, sequence.out_keys = sequence._compute_in_and_out_keys(
                sequence.module)
            self._in_keys = None

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        k = self.tensor_keys
        rows = tensordict.select(*self.actor_network.in_keys, strict=False)
        with self.actor_network_params.to_module(self.actor_network,
                                                 preserve_module_state=False):
            rows = self.actor_network(rows)
        # Q is a function of the executed action, clip(a_base + a_res): the critics never
        # see anything outside the bounds, so the actor must not climb Q out there.
        rows.set(k.action, torch.clamp(rows.get(k.action), self.min_action, self.max_action))
        with self._cached_detach_qvalue_network_params[0].to_module(
                self.qvalue_network, preserve_module_state=False):
            q1 = self.qvalue_network(rows.select(*self.qvalue_network.in_keys, strict=False))
        q1 = q1.get(k.state_action_value).squeeze(-1)
        residual = rows.get(k.action_residual)
        target = tensordict.get(k.action_human) - tensordict.get(k.action_base)
        loss_rl = -q1.mean()
        loss_residual = residual_penalty(residual)
        loss_bc = masked_bc_loss(residual, target, tensordict.get(k.bc_mask))
        loss = loss_rl + self.lambda_res * loss_residual + self.lambda_bc * loss_bc
        metadata = {"state_action_value_actor": q1.detach(), "loss_actor_rl": loss_rl.detach(),
                    "loss_actor_residual": loss_residual.detach(),
                    "loss_actor_bc": loss_bc.detach()}
        return loss, metadata

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """All terms at once, batch means (the loop usually calls ``value_loss`` and, every
        ``policy_delay`` steps, ``actor_loss``)."""
        loss_actor, actor = self.actor_loss(tensordict)
        loss_qvalue, value = self.value_loss(tensordict)
        return TensorDict(
            loss_actor=loss_actor, loss_qvalue=loss_qvalue,
            loss_actor_rl=actor["loss_actor_rl"],
            loss_actor_residual=actor["loss_actor_residual"],
            loss_actor_bc=actor["loss_actor_bc"],
            state_action_value_actor=actor["state_action_value_actor"].mean(),
            pred_value=value["pred_value"].mean(), target_value=value["target_value"].mean(),
            next_state_value=value["next_state_value"].mean())


class SACLossNoEntropyBackup(SACLoss):
    """TorchRL's ``SACLoss`` (v2, no value network) with the entropy term left out of the TD
    target when ``backup_entropy=False``: ``y = r + gamma (1 - d) min_i Q'_i(o', a')``,
    ``a' ~ pi(o')`` (HIL-SERL's and SERL's ``backup_entropy=False``). The actor and
    temperature losses are SAC's. Written here because ``SACLoss`` always backs the
    entropy up; with ``backup_entropy=True`` this is ``SACLoss`` unchanged.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from reshil.networks import make_critic, make_gaussian_actor
        >>> actor = make_gaussian_actor(3, 2, action_key="action")
        >>> loss = SACLossNoEntropyBackup(actor, make_critic(3, 2), target_entropy=-1.0)
        >>> n = 4
        >>> batch = TensorDict({"observation": torch.randn(n, 3), "action": torch.zeros(n, 2),
        ...     "next": TensorDict({"observation": torch.randn(n, 3),
        ...                         "reward": torch.zeros(n, 1),
        ...                         "done": torch.ones(n, 1, dtype=torch.bool),
        ...                         "terminated": torch.ones(n, 1, dtype=torch.bool)}, [n])},
        ...     batch_size=[n])
        >>> sorted(loss(batch).keys())
        ['alpha', 'entropy', 'loss_actor', 'loss_alpha', 'loss_qvalue']
    """

    def __init__(self, *args, backup_entropy: bool = False, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.backup_entropy = backup_entropy
        self._in_target = False

    @property
    def _alpha(self):
        alpha = super()._alpha
        return torch.zeros_like(alpha) if self._in_target else alpha

    def _compute_target_v2(self, tensordict) -> torch.Tensor:
        self._in_target = not self.backup_entropy
        try:
            return super()._compute_target_v2(tensordict)
        finally:
            self._in_target = False
