"""The TorchRL and gymnasium views of the tasks."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

import reshil  # noqa: F401  (registers the gymnasium ids)
import reshil_envs
from reshil import gym_registration
from reshil.tasks import ComposerEnv, make_env, observation_keys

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
