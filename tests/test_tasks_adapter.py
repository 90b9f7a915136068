"""The TorchRL and gymnasium views of the tasks."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import torch
from torchrl.envs import CatTensors, Compose, DoubleToFloat, TransformedEnv
from torchrl.envs.libs.dm_control import DMControlWrapper
from torchrl.envs.utils import check_env_specs

import reshil  # noqa: F401  (registers the gymnasium ids)
import reshil_envs
from reshil import gym_registration
from reshil.tasks import (ComposerEnv, load, make_env, observation_keys,
                          policy_observation_keys)

from conftest import TASKS

STATE_DIMS = {"peg_in_hole_easy": 28, "peg_in_hole_hard": 28, "vent_insertion": 29,
              "cable_2cam": 44, "cable_3cam": 47}


def test_every_task_has_a_documented_state_size():
    assert sorted(STATE_DIMS) == reshil_envs.task_names()


@pytest.mark.parametrize("task", TASKS)
def test_torchrl_env_specs_hold(task):
    env = make_env(task, seed=0)
    check_env_specs(env)
    rollout = env.rollout(4)
    assert rollout["observation"].dtype == torch.float32
    assert rollout["next", "reward"].dtype == torch.float32
    assert rollout["observation"].shape == (4, STATE_DIMS[task])


def test_torchrl_rollouts_with_the_same_seed_are_identical():
    def rollout(seed):
        env = make_env("peg_in_hole_easy", seed=seed)
        torch.manual_seed(0)
        return env.rollout(20, break_when_any_done=False)

    first, second = rollout(5), rollout(5)
    assert torch.equal(first["next", "observation"], second["next", "observation"])
    assert not torch.equal(first["next", "observation"], rollout(6)["next", "observation"])


def test_success_and_failure_are_reported_next_to_the_observation():
    env = make_env("peg_in_hole_easy", seed=0, time_limit_s=0.5)  # 4 steps
    rollout = env.rollout(10, policy=lambda td: td.set("action", torch.zeros(6)))
    assert rollout.shape == (4,)
    assert rollout["next", "terminated"][-1].item()
    assert rollout["next", "failure_reason"][-1].item() == int(reshil_envs.FailureReason.TIME_LIMIT)
    assert not rollout["next", "success"].any()
    assert rollout["next", "reward"][-1].item() == -2.0


def test_torchrl_env_rejects_nan_actions():
    env = make_env("peg_in_hole_easy", seed=0)
    td = env.reset()
    td["action"] = torch.tensor([0.0, float("nan"), 0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="NaN"):
        env.step(td)


def test_composer_wrapper_refuses_other_environments():
    with pytest.raises(TypeError, match="composer.Environment"):
        ComposerEnv(object())


def test_composer_wrapper_refuses_frame_skip():
    with pytest.raises(ValueError, match="frame_skip"):
        ComposerEnv(load("peg_in_hole_easy", seed=0), frame_skip=2)


class StockComposerEnv(ComposerEnv):
    """ComposerEnv through the stock wrapper's step and per-entry ``spec.encode``."""

    _step = DMControlWrapper._step

    def read_obs(self, observations):
        out = DMControlWrapper.read_obs(self, observations)
        out["success"] = torch.tensor([self._env.task.success])
        out["failure_reason"] = torch.tensor([int(self._env.task.failure)])
        if self._env.task.has_lenient_success:
            out["lenient_success"] = torch.tensor([self._env.task.lenient_success])
        return out


def stock_make_env(task, seed, obs):
    """``make_env`` as built on TorchRL's stock path: float64 wrapper, DoubleToFloat,
    CatTensors."""
    raw = load(task, seed=seed, obs=obs, time_limit_s=2.0)
    base = StockComposerEnv(raw, device="cpu")
    keys = observation_keys(raw)
    return TransformedEnv(base, Compose(
        DoubleToFloat(in_keys=[*keys, "reward"], in_keys_inv=["action"]),
        CatTensors(in_keys=policy_observation_keys(raw, encoded=False),
                   out_key="observation", sort=False)))


def random_rollout(env, steps):
    torch.manual_seed(0)
    return env.rollout(steps, break_when_any_done=False)  # episodes of 14 steps: resets


@pytest.mark.parametrize("task,obs,steps", [("peg_in_hole_easy", "state", 40),
                                            ("cable_3cam", "state", 40),
                                            ("vent_insertion", "pixels", 16)])
def test_the_lean_step_gives_the_stock_path_s_tensordicts(task, obs, steps):
    new = random_rollout(make_env(task, seed=3, obs=obs, time_limit_s=2.0), steps)
    old = random_rollout(stock_make_env(task, seed=3, obs=obs), steps)
    assert new["next", "done"].any()  # the rollout crosses an automatic reset
    assert set(new.keys(True, True)) == set(old.keys(True, True))
    for key in old.keys(True, True):
        assert new[key].dtype == old[key].dtype, key
        assert torch.equal(new[key], old[key]), key


def test_the_float64_wrapper_keeps_the_stock_wrapper_s_specs():
    new = ComposerEnv(load("peg_in_hole_easy", seed=0))
    old = StockComposerEnv(load("peg_in_hole_easy", seed=0))
    assert new.full_observation_spec == old.full_observation_spec
    assert new.full_action_spec == old.full_action_spec
    assert new.full_reward_spec == old.full_reward_spec
    assert new.action_spec.dtype == torch.float64
    first, second = random_rollout(new, 5), random_rollout(old, 5)
    assert set(first.keys(True, True)) == set(second.keys(True, True))
    for key in second.keys(True, True):
        assert first[key].dtype == second[key].dtype, key
        assert torch.equal(first[key], second[key]), key


def test_float_dtype_must_be_floating():
    with pytest.raises(ValueError, match="floating"):
        ComposerEnv(load("peg_in_hole_easy", seed=0), float_dtype=torch.int64)


def test_gymnasium_ids_cover_every_task():
    assert sorted(gym_registration.GYM_IDS.values()) == reshil_envs.task_names()


@pytest.mark.parametrize("gym_id", sorted(gym_registration.GYM_IDS))
def test_gymnasium_make_works(gym_id):
    env = gymnasium.make(gym_id)
    observation, info = env.reset(seed=1)
    assert observation.shape == env.observation_space.shape
    assert info == {"success": False, "failure_reason": reshil_envs.FailureReason.NONE}
    observation, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(observation)
    assert reward == 0.0 and not truncated
    again, _ = env.reset(seed=1)
    first, _ = gymnasium.make(gym_id).reset(seed=1)
    np.testing.assert_array_equal(again, first)
    env.close()
    env.close()  # idempotent


def test_flat_observation_order_is_the_composer_order():
    raw = reshil_envs.load("peg_in_hole_easy", seed=0)
    keys = observation_keys(raw)
    assert keys == ["tcp_pose", "wrench", "target_pos", "peg_tilt_estimate",
                    "ur5/joint_pos", "ur5/joint_vel"]


def test_res_hil_transforms_run_on_a_task_with_the_simulated_operator():
    from tensordict.nn import TensorDictModule
    from torchrl.envs import Compose

    from reshil.storing import format_transitions
    from reshil.tasks import SimulatedOperator
    from reshil.transforms import InterventionTransform, ResidualActionTransform

    env = make_env("peg_in_hole_easy", seed=0)
    standing_still = TensorDictModule(lambda o: torch.zeros(*o.shape[:-1], 6),
                                      in_keys=["observation"], out_keys=["action_base"])
    env.append_transform(Compose(InterventionTransform([SimulatedOperator(env, seed=0)]),
                                 ResidualActionTransform(standing_still)))
    check_env_specs(env)
    rollout = format_transitions(env.rollout(105, policy=lambda td: td.set(
        "action", torch.zeros(6))))
    human = rollout["intervention"].reshape(-1)
    assert human.any() and not human.all()  # a base that stands still gets rescued
    assert torch.equal(rollout["action"][human], rollout["action_human"][human])
    assert torch.equal(rollout["action"][~human], rollout["action_base"][~human])
