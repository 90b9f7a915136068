"""The batched evaluation (``evaluation.batch`` sub-envs side by side) gives what the sequential
one gives, episode for episode."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule

import reshil_envs
from reshil import evaluation, keys, recipes, tasks, train
from reshil.config import TrainConfig

TASK = "peg_in_hole_easy"


def _target_slice() -> slice:
    env = reshil_envs.load(TASK, seed=0)
    specs = env.observation_spec()
    start = 0
    for key in tasks.observation_keys(env):
        size = int(np.prod(specs[key].shape))
        if key == "target_pos":
            return slice(start, start + size)
        start += size
    raise AssertionError("no target_pos observation")


def _homing_actor() -> TensorDictModule:
    """Drives the TCP at the hole: a_res = clip(20 * target_pos) in x, y, z, 0 in rotation.
    Only exactly rounded operations (slice, multiply, clamp, concatenate), so a row gives
    bitwise the same action alone as in a batch: the two evaluations must agree exactly."""
    target = _target_slice()

    def act(observation: torch.Tensor) -> torch.Tensor:
        move = (20.0 * observation[..., target]).clamp(-1.0, 1.0)
        return torch.cat([move, torch.zeros_like(move)], dim=-1)

    return TensorDictModule(act, in_keys=[keys.OBSERVATION], out_keys=[keys.ACTION_RESIDUAL])


def _setup(tiny, batch: int) -> train.Setup:
    # hil_serl has a zero base (stateless, no matrix products), so with the homing actor
    # every executed action is computed the same way in both evaluations.
    module, defaults = recipes.resolve("hil_serl")
    config = TrainConfig.from_overrides([*tiny, "evaluation.episodes=5",
                                         f"evaluation.batch={batch}"],
                                        defaults)
    setup = module.build(config, progress=False)
    setup.actor = _homing_actor()
    return setup


def test_batched_evaluation_matches_the_sequential_one(tiny):
    sequential, batched = _setup(tiny, 1), _setup(tiny, 2)
    assert sequential.eval_env.batch_size == torch.Size([])
    assert batched.eval_env.batch_size == torch.Size([2])  # waves of 2, 2 and 1 episodes
    assert [c.tcp_offset for c in batched.eval_configs] == \
        [c.tcp_offset for c in sequential.eval_configs]
    one_by_one = list(evaluation._episodes(sequential, evaluation._evaluation_policy(sequential)))
    side_by_side = list(evaluation._batched_episodes(batched, evaluation._evaluation_policy(batched)))
    assert len(one_by_one) == len(side_by_side) == 5
    for (s1, l1, n1, r1, c1), (s2, l2, n2, r2, c2) in zip(one_by_one, side_by_side):
        assert (s1, n1, c1) == (s2, n2, c2)
        assert l1 is None and l2 is None  # the peg task has no looser criterion
        assert r1 == pytest.approx(r2, rel=1e-6)
    # The episodes are not all alike: the check above compares different lengths.
    assert len({steps for _, _, steps, _, _ in one_by_one}) > 1
    summary, expected = evaluation.evaluate_actor(batched), evaluation.evaluate_actor(sequential)
    assert summary["success_rate_lenient"] is None and expected["success_rate_lenient"] is None
    del summary["success_rate_lenient"], expected["success_rate_lenient"]
    assert summary == pytest.approx(expected, rel=1e-6)


def test_configs_are_pinned_per_sub_env():
    env = tasks.make_batched_env(TASK, 2, seed=0)
    configs = tasks.evaluation_configs(env, 3, seed=0)
    assert [c.tcp_offset for c in configs] == \
        [c.tcp_offset for c in tasks.evaluation_configs(tasks.make_env(TASK, seed=0), 3, 0)]
    tasks.set_next_configs(env, configs[1:])
    env.reset()
    for sub_env, config in zip(env._envs, configs[1:]):
        assert tasks.composer_env_of(sub_env).task.initial_config == config
    with pytest.raises(ValueError, match="3 configs for 2 sub-envs"):
        tasks.set_next_configs(env, configs)
    with pytest.raises(ValueError, match="an unbatched env takes one config"):
        tasks.set_next_configs(tasks.make_env(TASK, seed=0), configs[:2])
    with pytest.raises(ValueError, match="num_envs must be >= 1"):
        tasks.make_batched_env(TASK, 0)


def test_the_evaluation_counts_a_lid_pushed_through_as_a_lenient_success():
    """The vent's looser criterion reaches ``evaluate_actor``: an actor that pushes the lid
    through once edge A is in fails every episode, and every one counts as lenient."""
    from test_vent import _config

    module, defaults = recipes.resolve("hil_serl")  # a zero base: the residual is the action
    config = TrainConfig.from_overrides(["task=vent_insertion", "evaluation.episodes=2",
                                         "evaluation.batch=1"], defaults)
    setup = module.build(config, progress=False)
    setup.eval_configs = [_config(), _config(tcp_offset=(0.01, 0.0, 0.10))]
    raw = tasks.first_composer_env(setup.eval_env)
    expert = reshil_envs.make_expert(raw)

    def push_through(observation: torch.Tensor) -> torch.Tensor:
        if raw.task.steps == 0:
            expert.reset()
        if raw.task.edge_in(raw.physics, "a"):
            action = np.array([0.0, 0.0, -1.0, 0.0, 0.0, 0.0])  # straight down, still tilted
        else:
            action = expert()
        return torch.as_tensor(action, dtype=torch.float32)

    setup.actor = TensorDictModule(push_through, in_keys=[keys.OBSERVATION],
                                   out_keys=[keys.ACTION_RESIDUAL])
    result = evaluation.evaluate_actor(setup)
    assert result["success_rate"] == 0.0
    assert result["success_rate_lenient"] == 1.0
    assert raw.task.failure_detail == "pushed through"
