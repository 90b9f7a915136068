"""TD3 + residual penalty + masked BC: the Res-HIL loss (SPEC section 4.5)."""

from __future__ import annotations

import dataclasses

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torchrl.objectives import TD3Loss, ValueEstimators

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
