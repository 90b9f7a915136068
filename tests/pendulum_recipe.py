"""A recipe outside reshil's packages: Res-HIL's parts on gymnasium's Pendulum-v1, with a
stand-in base policy (a fixed linear controller) and nobody in the loop. Pendulum has no
success signal and a 1-D action; ``tests/test_recipes.py`` trains it through
``reshil train pendulum_recipe``."""

from __future__ import annotations

import dataclasses

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.envs import Compose, GymEnv, TransformedEnv

from reshil import keys
from reshil.buffers import PairedReplayBuffer
from reshil.config import TrainConfig
from reshil.loss import TD3BCResidualLoss
from reshil.networks import make_critic, make_residual_actor
from reshil.shaping import InterventionRewardTransform
from reshil.storing import StoredLayout, on_extend
from reshil.learners import seed_everything, TD3Learner
from reshil.train import Setup
from reshil.transforms import InterventionTransform, ResidualActionTransform

DEFAULTS = {"task": "Pendulum-v1", "operator": "none", "budget_transitions_override": 400,
            "evaluation.episodes": 2, "evaluation.batch": 1, "learner.learning_starts": 64,
            "learner.utd_ratio": 1.0, "replay.batch_size": 32, "networks.hidden_sizes": (32, 32)}


def base_policy() -> TensorDictModule:
    """A frozen base: a torque against the pendulum's angle."""
    return TensorDictModule(lambda observation: -0.5 * observation[..., 1:2],
                            in_keys=[keys.OBSERVATION], out_keys=[keys.ACTION_BASE])


def nobody(observation, proposed_action):
    return None


def make_env(seed: int, *, operator: bool) -> TransformedEnv:
    transforms = [ResidualActionTransform(base_policy())]
    if operator:
        transforms.insert(0, InterventionTransform([nobody]))
    env = TransformedEnv(GymEnv("Pendulum-v1"), Compose(*transforms))
    env.set_seed(seed)
    return env


def demonstrations(env: TransformedEnv, steps: int = 64):
    """The base's own rollout as the demo buffer's rows (every row a 'human' one)."""
    with torch.no_grad():
        rollout = env.rollout(steps, policy=lambda td: td.set(
            keys.ACTION, torch.zeros(*td.shape, 1)), break_when_any_done=False)
    rows = StoredLayout().inv(rollout)
    rows.set(keys.INTERVENTION, torch.ones(steps, 1, dtype=torch.bool))
    rows.set(keys.ACTION_HUMAN, rows.get(keys.ACTION).clone())
    return rows


def build(config: TrainConfig, *, progress: bool = True) -> Setup:
    seed_everything(config.seed)
    env = make_env(config.seed, operator=True)
    eval_env = make_env(config.evaluation.seed, operator=False)
    actor = make_residual_actor(3, 1, hidden=config.networks.hidden_sizes)
    critic = make_critic(3, 1, hidden=config.networks.hidden_sizes)
    loss = TD3BCResidualLoss.res_hil(actor, critic, bounds=(-2.0, 2.0),
                                     gamma=config.learner.gamma,
                                     **dataclasses.asdict(config.td3))
    buffers = PairedReplayBuffer(
        config.replay.capacity, demo_fraction=config.replay.demo_fraction,
        transform=on_extend(StoredLayout(), InterventionRewardTransform(config.shaping)))
    buffers.extend_demos(demonstrations(make_env(config.seed + 1, operator=True)))
    policy = TensorDictSequential(actor, TensorDictModule(
        nn.Identity(), in_keys=[keys.ACTION_RESIDUAL], out_keys=[keys.ACTION]))
    return Setup(
        env=env, policy=policy, actor=actor, eval_env=eval_env,
        eval_configs=list(range(config.evaluation.episodes)),
        set_configs=lambda configs: eval_env.set_seed(config.evaluation.seed + configs[0]),
        learner=TD3Learner(loss, config.learner), buffers=buffers, random_states={},
        success_key=None,
        policy_file={"task": config.task, "base_checkpoint": None, "observation_dim": 3,
                     "action_dim": 1, "hidden_sizes": list(config.networks.hidden_sizes)})
