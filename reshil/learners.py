"""The learners a recipe gives ``train``: TD3's update schedule (``TD3Learner``: a critic
step every update, the actor and the targets every ``learner.policy_delay``), SAC's
(``SACLearner``), and the device and seeds they run with."""

from __future__ import annotations

import random

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.objectives import SoftUpdate

from reshil.settings import LearnerConfig

# The loss terms a learner reports, in metrics.csv's order.
LOSS_TERMS = ("loss_qvalue", "loss_actor", "loss_actor_rl", "loss_actor_residual",
              "loss_actor_bc", "loss_alpha", "alpha")


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {name!r} asked for, but no CUDA device is available")
    return device


def seed_everything(seed: int) -> None:
    """Seeds torch, numpy and random: a recipe calls it before building anything, so network
    initialisation, exploration noise and sampling follow ``seed``."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


class TD3Learner:
    """The update of a TD3-family loss: a critic step every update, an actor step and a
    soft target update every ``policy_delay`` updates (after ``critic_warmup_updates``
    critic-only ones), each with its gradient-norm clip; ``settings`` is the config's
    ``learner`` section.

    The optimisers hold the loss's parameter lists (``convert_to_functional`` copies the
    critics: optimising the module passed in would train nothing).
    """

    def __init__(self, loss, settings: LearnerConfig) -> None:
        self.loss = loss
        self.settings = settings
        self.actor_params = list(loss.actor_network_params.values(True, True))
        self.critic_params = list(loss.qvalue_network_params.values(True, True))
        self.actor_optimizer = _adam(self.actor_params, settings.actor_lr, settings)
        self.critic_optimizer = _adam(self.critic_params, settings.critic_lr, settings)
        self.target_updater = SoftUpdate(loss, tau=settings.tau)
        self.updates = 0

    _optimizers = ("actor_optimizer", "critic_optimizer")

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        # Critic step: both critics regress on the (shaped) TD target.
        loss_qvalue, _ = self.loss.value_loss(batch)
        _step(self.critic_optimizer, loss_qvalue, self.critic_params,
              self.settings.grad_clip_critic)
        terms = {"loss_qvalue": float(loss_qvalue.detach())}
        self.updates += 1
        # Delayed actor step (after the critic's warm-up) and target update.
        if self.updates % self.settings.policy_delay == 0:
            if self.updates > self.settings.critic_warmup_updates:
                loss_actor, metadata = self.loss.actor_loss(batch)
                _step(self.actor_optimizer, loss_actor, self.actor_params,
                      self.settings.grad_clip_actor)
                terms["loss_actor"] = float(loss_actor.detach())
                for name in ("loss_actor_rl", "loss_actor_residual", "loss_actor_bc"):
                    terms[name] = float(metadata[name])
            self.target_updater.step()
        return terms

    def state_dict(self) -> dict:
        return {"loss": self.loss.state_dict(), "updates": self.updates,
                **{name: getattr(self, name).state_dict() for name in self._optimizers}}

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        for name in self._optimizers:
            getattr(self, name).load_state_dict(state[name])
        self.updates = state["updates"]


def _adam(params: list, lr: float, settings: LearnerConfig) -> torch.optim.Adam:
    # fused=False is PyTorch's CPU default, the per-tensor loop (foreach=None picks it).
    return torch.optim.Adam(params, lr=lr, fused=settings.fused_adam or None)


def _step(optimizer: torch.optim.Optimizer, loss: torch.Tensor, params: list,
          clip: float | None) -> None:
    """One optimiser step on ``loss``, its gradient norm clipped to ``clip`` first."""
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if clip is not None:
        nn.utils.clip_grad_norm_(params, clip)
    optimizer.step()


class SACLearner(TD3Learner):
    """The update of a SAC loss (``reshil.loss.SACLossNoEntropyBackup``): a critic step and
    a soft target update every update, an actor and a temperature step every
    ``policy_delay`` updates (HIL-SERL's critic-to-actor ratio), the networks' gradient norms
    clipped as in ``TD3Learner``."""

    _optimizers = ("actor_optimizer", "critic_optimizer", "alpha_optimizer")

    def __init__(self, loss, settings: LearnerConfig) -> None:
        super().__init__(loss, settings)
        self.alpha_optimizer = _adam([loss.log_alpha], settings.actor_lr, settings)

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        loss_qvalue, _ = self.loss.qvalue_v2_loss(batch)
        _step(self.critic_optimizer, loss_qvalue, self.critic_params,
              self.settings.grad_clip_critic)
        self.target_updater.step()
        terms = {"loss_qvalue": float(loss_qvalue.detach())}
        self.updates += 1
        if self.updates % self.settings.policy_delay == 0 and \
                self.updates > self.settings.critic_warmup_updates:
            loss_actor, metadata = self.loss.actor_loss(batch)
            _step(self.actor_optimizer, loss_actor, self.actor_params,
                  self.settings.grad_clip_actor)
            loss_alpha = self.loss.alpha_loss(metadata["log_prob"]).mean()
            _step(self.alpha_optimizer, loss_alpha, [self.loss.log_alpha], None)
            terms.update(loss_actor=float(loss_actor.detach()),
                         loss_alpha=float(loss_alpha.detach()),
                         alpha=float(self.loss.log_alpha.detach().exp()))
        return terms


