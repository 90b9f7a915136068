"""TD3 + residual penalty + masked BC: the Res-HIL loss; and SAC with
HIL-SERL's target (no entropy term in the backup) for the full-policy baseline."""

from __future__ import annotations

import dataclasses

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torchrl.objectives import SACLoss, TD3Loss, ValueEstimators

from reshil import keys


def bc_errors(residual: torch.Tensor, target_residual: torch.Tensor) -> torch.Tensor:
    """Per row, ``||a_res - (a_human - a_base)||^2`` (the BC term before its masked mean)."""
    return (residual - target_residual).pow(2).sum(-1)


def residual_penalties(residual: torch.Tensor) -> torch.Tensor:
    """Per row, ``||a_res||^2`` (the residual penalty before its mean)."""
    return residual.pow(2).sum(-1)


class _AddBase(TensorDictModuleBase):
    """``action = action_base + residual``, with ``action_base`` zero when the data has none:
    turns the residual actor into an actor of executed actions, so TD3's target computation
    applies unchanged. The actor's output (``source``) is copied to ``residual`` when they
    differ (a TD3 actor writes ``action``: that is then its residual)."""

    def __init__(self, base_key, source_key, residual_key, action_key) -> None:
        super().__init__()
        self.set_keys(base_key, source_key, residual_key, action_key)

    def set_keys(self, base_key, source_key, residual_key, action_key) -> None:
        self.base_key, self.source_key = base_key, source_key
        self.in_keys = [base_key, source_key]
        self.out_keys = list(dict.fromkeys([residual_key, action_key]))
        self.residual_key, self.action_key = residual_key, action_key

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        residual = tensordict.get(self.source_key)
        base = tensordict.get(self.base_key, None)
        if self.residual_key != self.source_key:
            tensordict.set(self.residual_key, residual)
        tensordict.set(self.action_key, residual if base is None else base + residual)
        return tensordict


class _EnsembleCritics:
    """TorchRL's vmapped critic call (``TD3Loss._vmap_qvalue_network00``: a TensorDict of
    inputs ``[E, *batch]`` and the E critics' stacked parameters in, the TensorDict with the
    value out; with ``shared_inputs``, ``SACLoss._vmap_qnetworkN0``: inputs ``[*batch]``
    that every critic reads) as one batched forward of a critic that has
    ``forward_ensemble`` (``reshil.networks.CriticMLP``): the same products without vmap's
    Python around them (``benchmarks/update_speed.py``)."""

    def __init__(self, network: TensorDictModule, shared_inputs: bool = False) -> None:
        self.network = network
        self.shared_inputs = shared_inputs

    @staticmethod
    def applies_to(network, deactivate_vmap: bool) -> bool:
        """Whether a loss's critic runs this way: reshil's critic, one value out, and the
        loss not told to loop (``deactivate_vmap``)."""
        return not deactivate_vmap and len(network.out_keys) == 1 and \
            getattr(getattr(network, "module", None), "supports_ensemble", False)

    def __call__(self, tensordict: TensorDictBase, params: TensorDictBase) -> TensorDictBase:
        inputs = [tensordict.get(key) for key in self.network.in_keys]
        batch_size = tensordict.batch_size
        if self.shared_inputs:
            ensemble = params.batch_size[0]
            inputs = [x.expand(ensemble, *x.shape) for x in inputs]
            batch_size = torch.Size([ensemble, *batch_size])
        value = self.network.module.forward_ensemble(params.get("module"), *inputs)
        return TensorDict({self.network.out_keys[0]: value}, batch_size=batch_size)


class TD3BCResidualLoss(TD3Loss):
    """The Res-HIL objective for a residual actor on top of a frozen base policy: a drop-in
    for TorchRL's ``TD3Loss``.

    Critic (TD3's ``value_loss``): ``y = r + gamma (1 - d) min_i Q'_i(o', a')`` with
    ``a' = clip(a_base' + pi'(o', a_base') + clip(eps, -c, c))`` built from the stored next
    base action; each critic regresses ``Q_i(o, a)`` on the stored *executed* action.

    Actor: ``-Q_1(o, clip(a_base + a_res)) + lambda_res ||a_res||^2 + lambda_bc L_BC``
    (clipped to the action bounds as the env executes it; the critics are only ever
    trained on in-bound actions), where ``L_BC`` is the mean of
    ``||a_res - (a_human - a_base)||^2`` over the rows with a human action (``bc_mask``,
    by default ``intervention``: demonstrations and interventions; zero when there is
    none). The critics' parameters are detached in the actor loss, and the base policy is
    never run: ``a_base`` comes from the data.

    **In place of ``TD3Loss``.** It takes ``TD3Loss``'s arguments with their defaults and
    meanings (``loss_function="smooth_l1"``, the TD(0) estimator with TorchRL's default
    discount, ``reward`` as the reward key, ``delay_actor``, ``delay_qvalue``,
    ``priority_key``, ``reduction``, ``separate_losses``, ``use_prioritized_weights``) and
    adds ``lambda_res`` and ``lambda_bc``. Without ``action_base`` in the data the base is
    zero; without ``action_human`` or the mask the BC term is zero; an actor that writes
    ``action`` (a TD3 actor) is taken as proposing the residual. So with
    ``lambda_res = lambda_bc = 0`` on TD3's data it is ``TD3Loss``. ``forward`` returns
    ``TD3Loss``'s outputs plus ``loss_actor_rl``, ``loss_actor_residual`` and
    ``loss_actor_bc`` (``state_action_value_actor`` is the first critic's, the only one
    the actor's loss reads), and writes ``td_error`` for a prioritized buffer; prioritized-replay
    weights (``priority_weight``) weigh every term. ``value_loss`` and ``actor_loss`` are
    separate methods so the loop can delay the actor. reshil's critics
    (``reshil.networks.make_critic``, with LayerNorm or without) run as one batched forward
    (``CriticMLP.forward_ensemble``) where ``TD3Loss`` vmaps a functional call: the same
    losses, faster; any other critic goes through TorchRL's vmap, as in ``TD3Loss``.

    Res-HIL's settings (the MSE critic loss, the shaped reward, the paper's discount) are
    ``TD3BCResidualLoss.res_hil(actor, critic, bounds=...)``. ``docs/loss.md`` swaps it into
    TorchRL's TD3 training pieces, in a script CI runs.

    Args:
      actor_network: residual actor reading ``observation`` and ``action_base``, writing
        ``action_residual`` (``reshil.networks.make_residual_actor``), or any TD3 actor.
      qvalue_network: critic reading ``observation`` and ``action``, writing
        ``state_action_value`` (``reshil.networks.make_critic``); copied per critic.
      lambda_res, lambda_bc: weights of the residual penalty and the BC term (the paper:
        0.005, 0.4).
      The others: as ``TD3Loss``.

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
        ...                         "reward": torch.zeros(n, 1),
        ...                         "done": torch.zeros(n, 1, dtype=torch.bool),
        ...                         "terminated": torch.zeros(n, 1, dtype=torch.bool)}, [n])},
        ...     batch_size=[n])
        >>> sorted(loss(batch).keys())  # doctest: +NORMALIZE_WHITESPACE
        ['loss_actor', 'loss_actor_bc', 'loss_actor_residual', 'loss_actor_rl', 'loss_qvalue',
         'next_state_value', 'pred_value', 'state_action_value_actor', 'target_value']
        >>> batch["td_error"].shape  # for a prioritized buffer
        torch.Size([8])
    """

    @dataclasses.dataclass
    class _AcceptedKeys(TD3Loss._AcceptedKeys):
        """Keys TD3 reads, plus: ``action_base`` (a_base, root and next; optional),
        ``action_residual`` (the actor's output), ``action_human`` (the BC target;
        optional), ``bc_mask`` (rows with a human action; optional)."""

        action_base: str = keys.ACTION_BASE
        action_residual: str = keys.ACTION_RESIDUAL
        action_human: str = keys.ACTION_HUMAN
        bc_mask: str = keys.INTERVENTION

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = [*TD3Loss.out_keys, "loss_actor_rl", "loss_actor_residual", "loss_actor_bc"]

    def __init__(
        self,
        actor_network: TensorDictModule,
        qvalue_network: TensorDictModule,
        *,
        action_spec=None,
        bounds: tuple[float, float] | None = None,
        num_qvalue_nets: int = 2,
        policy_noise: float = 0.2,
        noise_clip: float = 0.5,
        loss_function: str = "smooth_l1",
        delay_actor: bool = True,
        delay_qvalue: bool = True,
        gamma: float | None = None,
        priority_key: str | None = None,
        separate_losses: bool = False,
        reduction: str | None = None,
        deactivate_vmap: bool = False,
        use_prioritized_weights: str | bool = "auto",
        lambda_res: float = 0.005,
        lambda_bc: float = 0.4,
    ) -> None:
        for name, value in (("lambda_res", lambda_res), ("lambda_bc", lambda_bc)):
            if not value >= 0:
                raise ValueError(f"{name} must be >= 0, got {value}")
        residual_key = self.default_keys.action_residual
        out_keys = getattr(actor_network, "out_keys", [])
        # A TD3 actor writes the action itself: with no base, that is the residual.
        source = residual_key if residual_key in out_keys or "action" not in out_keys \
            else "action"
        executed_actor = TensorDictSequential(
            actor_network, _AddBase(keys.ACTION_BASE, source, residual_key, keys.ACTION))
        super().__init__(executed_actor, qvalue_network, action_spec=action_spec,
                         bounds=bounds, num_qvalue_nets=num_qvalue_nets,
                         policy_noise=policy_noise, noise_clip=noise_clip,
                         loss_function=loss_function, delay_actor=delay_actor,
                         delay_qvalue=delay_qvalue, gamma=gamma, priority_key=priority_key,
                         separate_losses=separate_losses, reduction=reduction,
                         deactivate_vmap=deactivate_vmap,
                         use_prioritized_weights=use_prioritized_weights)
        self.lambda_res = lambda_res
        self.lambda_bc = lambda_bc

    @classmethod
    def res_hil(cls, actor_network: TensorDictModule, qvalue_network: TensorDictModule, *,
                gamma: float = 0.97, **kwargs) -> TD3BCResidualLoss:
        """The loss with the paper's settings: the sum of the critics' mean squared errors
        (``loss_function="l2"``), the shaped reward (``reward_shaped``) and TD(0) with
        discount ``gamma`` (0.97). ``kwargs`` go to the constructor."""
        if not 0 <= gamma <= 1:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        loss = cls(actor_network, qvalue_network, loss_function="l2", **kwargs)
        loss.set_keys(reward=keys.REWARD_SHAPED)
        loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
        return loss

    def _make_vmap(self) -> None:
        super()._make_vmap()
        # Critics that can run as one batched module do (``deactivate_vmap``: the loop the
        # caller asked for, as TD3Loss).
        if _EnsembleCritics.applies_to(self.qvalue_network, self.deactivate_vmap):
            self._vmap_qvalue_network00 = _EnsembleCritics(self.qvalue_network)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        super()._forward_value_estimator_keys(**kwargs)
        if hasattr(self, "actor_network"):  # keep the residual -> executed step on the keys
            k, sequence = self.tensor_keys, self.actor_network
            add_base = sequence.module[-1]
            actor_out = sequence.module[0].out_keys
            source = k.action_residual if k.action_residual in actor_out or \
                add_base.source_key not in actor_out else add_base.source_key
            add_base.set_keys(k.action_base, source, k.action_residual, k.action)
            sequence.in_keys, sequence.out_keys = sequence._compute_in_and_out_keys(
                sequence.module)
            self._in_keys = None

    def _set_in_keys(self) -> None:
        super()._set_in_keys()
        k = self.tensor_keys
        extra = [k.action_human, k.bc_mask, ("next", k.action_base)]
        self._in_keys = list(dict.fromkeys([*self._in_keys, *extra]))

    def _require(self, tensordict: TensorDictBase, names: list) -> None:
        for key in names:
            if key not in tensordict.keys(True):
                name = key[-1] if isinstance(key, tuple) and key[0] == "next" else key
                field = next((f for f, v in vars(self.tensor_keys).items() if v == name), None)
                how = (f"; name yours with loss.set_keys({field}=...)" if field else
                       "; the actor or critic network reads it (give it yours' in_keys)")
                raise KeyError(f"TD3BCResidualLoss needs {key!r} in the batch{how}")

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        k = self.tensor_keys
        actor_in = [key for key in self.actor_network.in_keys if key != k.action_base]
        self._require(tensordict, actor_in)
        weights = self._maybe_get_priority_weight(tensordict)
        rows = tensordict.select(*self.actor_network.in_keys, strict=False)
        with self.actor_network_params.to_module(self.actor_network,
                                                 preserve_module_state=False):
            rows = self.actor_network(rows)
        # Q is a function of the executed action, clip(a_base + a_res): the critics never
        # see anything outside the bounds, so the actor must not climb Q out there.
        rows.set(k.action, torch.clamp(rows.get(k.action), self.min_action, self.max_action))
        # Only the first critic enters the actor's loss: run it alone (TD3Loss runs both).
        critics = self._vmap_qvalue_network00
        first = self._cached_detach_qvalue_network_params
        if isinstance(critics, _EnsembleCritics):  # an ensemble of one
            q1 = critics(rows.select(*self.qvalue_network.in_keys, strict=False).unsqueeze(0),
                         first[:1]).get(k.state_action_value)[0]
        else:
            with first[0].to_module(self.qvalue_network, preserve_module_state=False):
                q1 = self.qvalue_network(rows.select(*self.qvalue_network.in_keys,
                                                     strict=False)).get(k.state_action_value)
        q1 = q1.squeeze(-1)
        residual = rows.get(k.action_residual)
        loss_rl = self._reduce_loss(-q1, tensordict=tensordict, weights=weights)
        loss_residual = self._reduce_loss(residual_penalties(residual),
                                          tensordict=tensordict, weights=weights)
        loss_bc = self._bc_term(tensordict, residual, weights)
        loss = loss_rl + self.lambda_res * loss_residual + self.lambda_bc * loss_bc
        metadata = {"state_action_value_actor": q1.detach(), "loss_actor_rl": loss_rl.detach(),
                    "loss_actor_residual": loss_residual.detach(),
                    "loss_actor_bc": loss_bc.detach()}
        self._clear_weakrefs(tensordict, "actor_network_params", "qvalue_network_params",
                             "target_actor_network_params", "target_qvalue_network_params")
        return loss, metadata

    def _bc_term(self, tensordict: TensorDictBase, residual: torch.Tensor,
                 weights: torch.Tensor | None) -> torch.Tensor:
        """The mean of ``||a_res - (a_human - a_base)||^2`` over the masked rows (weighted
        with ``weights``); zero without a human action or a mask in the data."""
        k = self.tensor_keys
        human, mask = tensordict.get(k.action_human, None), tensordict.get(k.bc_mask, None)
        if human is None or mask is None:
            return self._reduce_loss(residual.sum(-1) * 0.0, tensordict=tensordict)
        base = tensordict.get(k.action_base, None)
        target = human if base is None else human - base
        error = bc_errors(residual, target)
        mask = mask.reshape(error.shape).bool()
        if weights is None and self.reduction == "mean":
            # _reduce_loss's masked mean, over the selected rows: rounded as before
            # _reduce_loss served here, so same-seed runs did not move
            return error[mask].mean() if mask.any() else error.sum() * 0.0
        return self._reduce_loss(error, tensordict=tensordict, mask=mask, weights=weights)

    def value_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        k = self.tensor_keys
        self._require(tensordict, [k.action, *[("next", key) for key in (
            k.reward, k.done, k.terminated)], *self.qvalue_network.in_keys])
        return super().value_loss(tensordict)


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

    def _make_vmap(self) -> None:
        super()._make_vmap()
        # reshil's critics as one batched forward, as in TD3BCResidualLoss (SAC v2 reads
        # every critic on the same inputs: the N0 call)
        if self._version == 2 and _EnsembleCritics.applies_to(self.qvalue_network,
                                                              self.deactivate_vmap):
            self._vmap_qnetworkN0 = _EnsembleCritics(self.qvalue_network, shared_inputs=True)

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
