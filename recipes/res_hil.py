"""Res-HIL (the paper's method): a residual on a frozen ACT base, trained online with
TD3 + residual penalty + BC on human corrections, intervention-aware reward shaping and
50/50 demo/online batches, with the (simulated) operator in the loop.

    reshil train res_hil task=peg_in_hole_easy seed=0

The defaults are ``reshil.config.TrainConfig`` (the paper's appendix table). The paper's
ablation rows are presets over it: a few flags each, see ``PRESETS``.
"""

from __future__ import annotations

from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import AdditiveGaussianModule

from reshil import base_policy, keys
from reshil.buffers import PairedReplayBuffer
from reshil.config import TrainConfig
from reshil.loss import TD3BCResidualLoss
from reshil.networks import make_critic, make_residual_actor
from reshil.nstep import NStepTransform, n_step_transitions
from reshil.storing import StoredLayout, on_extend
from reshil.learners import resolve_device, seed_everything, TD3Learner
from reshil.train import Setup

from .common import (FrozenBase, demo_transitions, envs, frozen_base, nobody, resolve_base,
                     run_as_script, shaping)

DEFAULTS: dict = {}  # TrainConfig's defaults are this recipe's

# The paper's rows, each a few flags over Res-HIL.
PRESETS: dict[str, dict] = {
    "naive_res_hil": {"zero_init": False, "lambda_int": 0.0, "lambda_bc": 0.0},
    "res_hil_no_zero_init": {"zero_init": False},
    "res_hil_no_shaping": {"lambda_int": 0.0},
    "res_hil_no_bc": {"lambda_bc": 0.0},
}


def exploration_policy(actor: TensorDictModule, config: TrainConfig,
                       action_dim: int) -> TensorDictSequential:
    """The actor, Gaussian noise on its residual, and the residual as the env's ``action``."""
    modules = [actor]
    if config.exploration_noise > 0:
        spec = Bounded(-config.residual_scale, config.residual_scale, shape=(action_dim,))
        modules.append(AdditiveGaussianModule(
            spec, sigma_init=config.exploration_noise, sigma_end=config.exploration_noise,
            annealing_num_steps=1, action_key=keys.ACTION_RESIDUAL))
    modules.append(TensorDictModule(nn.Identity(), in_keys=[keys.ACTION_RESIDUAL],
                                    out_keys=[keys.ACTION]))
    return TensorDictSequential(*modules)


def build(config: TrainConfig, *, progress: bool = True) -> Setup:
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
    actor = make_residual_actor(observation_dim, action_dim, hidden=config.hidden_sizes,
                                scale=config.residual_scale, zero_init=config.zero_init,
                                **normalise)
    critic = make_critic(observation_dim, action_dim, hidden=config.hidden_sizes,
                         layer_norm=config.critic_layer_norm, **normalise)
    loss = TD3BCResidualLoss.res_hil(actor, critic, bounds=(-1.0, 1.0), gamma=config.gamma,
                                     lambda_res=config.lambda_res, lambda_bc=config.lambda_bc,
                                     policy_noise=config.policy_noise,
                                     noise_clip=config.noise_clip).to(device)
    actor.to(device)

    # A collected batch on its way into the buffers: the stored layout, the reward shaping
    # (rows held back until no later onset can penalise them), n-step returns if asked.
    n_step = [NStepTransform(config.n_step, config.gamma)] if config.n_step > 1 else []
    buffers = PairedReplayBuffer(config.buffer_capacity, demo_fraction=config.demo_fraction,
                                 transform=on_extend(StoredLayout(), shaping(config), *n_step))
    demos = demo_transitions(dataset, frozen_base(base))
    if config.n_step > 1:
        demos, _ = n_step_transitions(demos, config.n_step, config.gamma)
    buffers.extend_demos(demos)

    return Setup(
        **environments, policy=exploration_policy(actor, config, action_dim), actor=actor,
        learner=TD3Learner(loss, config), buffers=buffers, device=device,
        policy_file={"task": config.task, "base_checkpoint": str(base_path.resolve()),
                     "base_demonstrations": int(base["demonstrations"]),
                     "observation_dim": int(observation_dim), "action_dim": int(action_dim),
                     "hidden_sizes": list(config.hidden_sizes),
                     "residual_scale": config.residual_scale})


__all__ = ["DEFAULTS", "PRESETS", "build", "exploration_policy", "nobody"]


if __name__ == "__main__":
    run_as_script("res_hil")
