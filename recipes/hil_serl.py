"""HIL-SERL (Luo et al. 2024): full-policy SAC in the RLPD style, with the operator in the
loop and no base policy.

    reshil train hil_serl task=peg_in_hole_easy seed=0

SAC (``reshil.loss.SACLossNoEntropyBackup``) learns the whole action from scratch: the
policy is a tanh-Gaussian on the observation, run through the residual pipeline with a
zero base (``ZeroBasePolicy``), so the transforms, buffers and stored layout are Res-HIL's.
Batches are 50/50 from the demo buffer (the 20 demonstrations, and every intervention) and
the online buffer (everything); there is no BC term, no residual penalty and no shaping.

The values are HIL-SERL's (``make_sac_pixel_agent`` and ``SACAgent`` in the authors'
``serl_launcher``): discount 0.97, batch 256, actor, critic and temperature lr 3e-4,
tau 0.005, 2 critics, initial temperature 0.01, target entropy -|A|/2, no entropy in the
backup, 256x256 networks with tanh activations and LayerNorm (policy and critics), and 2
critic steps per actor step. Its gradient clipping is not in those files; ours (1 / 10) is
kept. The update-to-data ratio is the shared 4.
"""

from __future__ import annotations

# What `reshil train RECIPE --help` and `--print-config` read (DEFAULTS, PRESETS) imports
# nothing heavy: torch and TorchRL are imported where the recipe builds (~4 s of imports).
import functools
from typing import TYPE_CHECKING

from reshil.config import TrainConfig

if TYPE_CHECKING:
    from reshil.train import Setup

DEFAULTS: dict = {
    "shaping.lambda_int": 0.0, "td3.lambda_bc": 0.0, "td3.lambda_res": 0.0,  # none of them
    "learner.gamma": 0.97, "learner.actor_lr": 3e-4, "learner.critic_lr": 3e-4,
    "learner.tau": 0.005, "learner.policy_delay": 2, "replay.batch_size": 256,
    "networks.critic_layer_norm": True,
    "sac.alpha_init": 0.01, "sac.target_entropy_per_dim": -0.5, "sac.backup_entropy": False,
    "collection.exploration_noise": 0.0,  # SAC explores by sampling its policy
}


def build(config: TrainConfig, *, progress: bool = True) -> Setup:
    from tensordict.nn import TensorDictModule, TensorDictSequential
    from torch import nn
    from torchrl.objectives import ValueEstimators

    from reshil import base_policy, demos, keys, tasks
    from reshil.base_policy import ZeroBasePolicy
    from reshil.buffers import PairedReplayBuffer
    from reshil.learners import SACLearner, resolve_device, seed_everything
    from reshil.loss import SACLossNoEntropyBackup
    from reshil.networks import make_critic, make_gaussian_actor
    from reshil.shaping import InterventionRewardTransform
    from reshil.storing import StoredLayout, on_extend
    from reshil.train import Setup

    from .common import demo_dataset, demo_transitions, encoder_files, envs

    action_dim = tasks.ACTION_DIM  # the tasks' relative Cartesian motion
    device = resolve_device(config.device)
    dataset = demo_dataset(config, progress=progress)
    seed_everything(config.seed)

    environments = envs(config, functools.partial(ZeroBasePolicy, action_dim))
    observation_dim = environments["eval_env"].observation_spec[keys.OBSERVATION].shape[-1]
    data, _ = demos.load_dataset(dataset)
    stats = base_policy.normalisation(data[keys.OBSERVATION].float(),
                                      data[keys.ACTION].float())
    normalise = {"observation_loc": stats["observation_mean"],
                 "observation_scale": stats["observation_std"]}
    networks, sac = config.networks, config.sac
    actor = make_gaussian_actor(observation_dim, action_dim, hidden=networks.hidden_sizes,
                                activation=nn.Tanh, layer_norm=True, **normalise)
    critic = make_critic(observation_dim, action_dim, hidden=networks.hidden_sizes,
                         layer_norm=networks.critic_layer_norm, activation=nn.Tanh, **normalise)
    loss = SACLossNoEntropyBackup(
        actor, critic, num_qvalue_nets=2, alpha_init=sac.alpha_init,
        target_entropy=sac.target_entropy_per_dim * action_dim,
        backup_entropy=sac.backup_entropy)
    # Q on the executed action (the human's where it acted); the shaped reward equals the
    # task's, shaping.lambda_int being 0. (SACLoss would take the actor's output key for action.)
    loss.set_keys(action=keys.ACTION, reward=keys.REWARD_SHAPED)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=config.learner.gamma)
    loss.to(device)
    actor.to(device)

    # Collected batches in, stored rows out: the stored layout, then the shaping (with
    # lambda_int 0 it only holds rows back as Res-HIL's does, so both store alike).
    buffers = PairedReplayBuffer(
        config.replay.capacity, demo_fraction=config.replay.demo_fraction,
        transform=on_extend(StoredLayout(), InterventionRewardTransform(config.shaping)))
    buffers.extend_demos(demo_transitions(dataset, ZeroBasePolicy(action_dim)))
    # SAC explores by sampling its own distribution (the collector's RANDOM exploration).
    policy = TensorDictSequential(actor, TensorDictModule(
        nn.Identity(), in_keys=[keys.ACTION_RESIDUAL], out_keys=[keys.ACTION]))

    return Setup(
        **environments, policy=policy, actor=actor,
        learner=SACLearner(loss, config.learner), buffers=buffers, device=device,
        base_files={**encoder_files(config), "demos": dataset},
        policy_file={"task": config.task, "base_checkpoint": None, "actor_kind": "gaussian",
                     "base_demonstrations": None, "observation_dim": int(observation_dim),
                     "action_dim": action_dim, "hidden_sizes": list(networks.hidden_sizes)})


__all__ = ["DEFAULTS", "build"]


if __name__ == "__main__":
    from .common import run_as_script

    run_as_script("hil_serl")
