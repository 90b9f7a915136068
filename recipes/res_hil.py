"""Res-HIL (the paper's method): a residual on a frozen ACT base, trained online with
TD3 + residual penalty + BC on human corrections, intervention-aware reward shaping and
50/50 demo/online batches, with the (simulated) operator in the loop.

    reshil train res_hil task=peg_in_hole_easy seed=0

The defaults are ``reshil.config.TrainConfig`` (the paper's appendix table). The paper's
ablation rows are presets over it: a few flags each, see ``PRESETS``.
"""

from __future__ import annotations

# What `reshil train RECIPE --help` and `--print-config` read (DEFAULTS, PRESETS) imports
# nothing heavy: torch and TorchRL are imported where the recipe builds (~4 s of imports).
import dataclasses
from typing import TYPE_CHECKING

from reshil.config import TrainConfig

if TYPE_CHECKING:
    from tensordict.nn import TensorDictModule, TensorDictSequential

    from reshil.train import Setup

DEFAULTS: dict = {}  # TrainConfig's defaults are this recipe's

# The paper's rows, each a few flags over Res-HIL.
PRESETS: dict[str, dict] = {
    "naive_res_hil": {"networks.zero_init": False, "shaping.lambda_int": 0.0,
                      "td3.lambda_bc": 0.0},
    "res_hil_no_zero_init": {"networks.zero_init": False},
    "res_hil_no_shaping": {"shaping.lambda_int": 0.0},
    "res_hil_no_bc": {"td3.lambda_bc": 0.0},
}


def exploration_policy(actor: TensorDictModule, config: TrainConfig,
                       action_dim: int) -> TensorDictSequential:
    """The actor, Gaussian noise on its residual, and the residual as the env's ``action``."""
    from tensordict.nn import TensorDictModule, TensorDictSequential
    from torch import nn
    from torchrl.data import Bounded
    from torchrl.modules import AdditiveGaussianModule

    from reshil import keys

    modules = [actor]
    noise, scale = config.collection.exploration_noise, config.networks.residual_scale
    if noise > 0:
        spec = Bounded(-scale, scale, shape=(action_dim,))
        modules.append(AdditiveGaussianModule(
            spec, sigma_init=noise, sigma_end=noise, annealing_num_steps=1,
            action_key=keys.ACTION_RESIDUAL))
    modules.append(TensorDictModule(nn.Identity(), in_keys=[keys.ACTION_RESIDUAL],
                                    out_keys=[keys.ACTION]))
    return TensorDictSequential(*modules)


def build(config: TrainConfig, *, progress: bool = True) -> Setup:
    from reshil import base_policy, keys
    from reshil.buffers import PairedReplayBuffer
    from reshil.learners import TD3Learner, resolve_device, seed_everything
    from reshil.loss import TD3BCResidualLoss
    from reshil.networks import make_critic, make_residual_actor
    from reshil.nstep import NStepTransform, n_step_transitions
    from reshil.shaping import InterventionRewardTransform
    from reshil.storing import StoredLayout, on_extend
    from reshil.train import Setup

    from .common import (FrozenBase, demo_transitions, encoder_files, envs, frozen_base,
                         resolve_base)

    device = resolve_device(config.device)
    base_path, dataset = resolve_base(config, progress=progress)
    base = base_policy.load_checkpoint(base_path)  # once: each frozen copy is built from it
    # Seeded after the base is resolved: making one (pretraining) consumes torch's RNG, and
    # a run must not depend on whether its base was cached.
    seed_everything(config.seed)

    environments = envs(config, FrozenBase(base_path))
    observation_dim = environments["eval_env"].observation_spec[keys.OBSERVATION].shape[-1]
    normalise = {"observation_loc": base["stats"]["observation_mean"],  # the demos' statistics
                 "observation_scale": base["stats"]["observation_std"]}
    action_dim = environments["eval_env"].action_spec.shape[-1]
    networks = config.networks
    actor = make_residual_actor(observation_dim, action_dim, hidden=networks.hidden_sizes,
                                scale=networks.residual_scale, zero_init=networks.zero_init,
                                **normalise)
    critic = make_critic(observation_dim, action_dim, hidden=networks.hidden_sizes,
                         layer_norm=networks.critic_layer_norm, **normalise)
    # The td3 section's fields are the loss's own arguments.
    loss = TD3BCResidualLoss.res_hil(actor, critic, bounds=(-1.0, 1.0),
                                     gamma=config.learner.gamma,
                                     **dataclasses.asdict(config.td3)).to(device)
    actor.to(device)

    # A collected batch on its way into the buffers: the stored layout, the reward shaping
    # (rows held back until no later onset can penalise them), n-step returns if asked.
    replay, gamma = config.replay, config.learner.gamma
    n_step = [NStepTransform(replay.n_step, gamma)] if replay.n_step > 1 else []
    buffers = PairedReplayBuffer(
        replay.capacity, demo_fraction=replay.demo_fraction,
        transform=on_extend(StoredLayout(), InterventionRewardTransform(config.shaping),
                            *n_step))
    demos = demo_transitions(dataset, frozen_base(base))
    if replay.n_step > 1:
        demos, _ = n_step_transitions(demos, replay.n_step, gamma)
    buffers.extend_demos(demos)

    return Setup(
        **environments, policy=exploration_policy(actor, config, action_dim), actor=actor,
        learner=TD3Learner(loss, config.learner), buffers=buffers, device=device,
        base_files={**encoder_files(config), "checkpoint": base_path, "demos": dataset},
        policy_file={"task": config.task, "base_checkpoint": str(base_path.resolve()),
                     "base_demonstrations": int(base["demonstrations"]),
                     "observation_dim": int(observation_dim), "action_dim": int(action_dim),
                     "hidden_sizes": list(networks.hidden_sizes),
                     "residual_scale": networks.residual_scale})


__all__ = ["DEFAULTS", "PRESETS", "build", "exploration_policy"]


if __name__ == "__main__":
    from .common import run_as_script

    run_as_script("res_hil")
