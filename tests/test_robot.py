"""Your own robot: the safety filter (the one place limits hold) as a property over random
and hostile commands, and the example remote adapter behind ``RobotEnv``."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from reshil.robot import RemoteSimRobot, RobotEnv, SafetyFilter, SafetyLimits

LIMITS = SafetyLimits((-0.5, -0.2, 0.0), (-0.3, 0.2, 0.3), max_translation_m=0.01,
                      max_rotation_rad=0.1)


def test_no_command_ever_leaves_the_workspace_or_the_speed_limits():
    rng = np.random.default_rng(0)
    safety = SafetyFilter(LIMITS)
    low, high = np.array(LIMITS.workspace_low), np.array(LIMITS.workspace_high)
    for _ in range(5000):
        action = rng.normal(0, 3, 6)
        action[rng.random(6) < 0.05] = rng.choice([np.nan, np.inf, -np.inf])
        position = rng.uniform(low, high)
        command = safety(action, position)
        assert np.all(np.isfinite(command.translation_m))
        assert np.all(np.abs(command.translation_m) <= LIMITS.max_translation_m + 1e-15)
        assert np.all(np.abs(command.rotation_rad) <= LIMITS.max_rotation_rad + 1e-15)
        target = position + command.translation_m
        assert np.all(target >= low - 1e-12) and np.all(target <= high + 1e-12)
        if not np.all(np.isfinite(action)):
            assert command.held and not command.translation_m.any()


def test_a_tcp_outside_the_box_may_only_move_back_in():
    safety = SafetyFilter(LIMITS)
    outside = np.array([-0.55, 0.0, 0.35])  # below x_low, above z_high
    command = safety(np.array([-1, 0, 1, 0, 0, 0.0]), outside)
    np.testing.assert_array_equal(command.translation_m, [0, 0, 0])
    command = safety(np.array([1, 0, -1, 0, 0, 0.0]), outside)
    np.testing.assert_allclose(command.translation_m, [0.01, 0, -0.01])


def test_exact_scaling_inside_the_box():
    command = SafetyFilter(LIMITS)(np.array([0.5, -0.25, 0, 1, 0, -1]), [-0.4, 0, 0.1])
    np.testing.assert_allclose(command.translation_m, [0.005, -0.0025, 0])
    np.testing.assert_allclose(command.rotation_rad, [0.1, 0, -0.1])
    assert not command.clipped and not command.held


def test_limits_are_checked():
    with pytest.raises(ValueError, match="low < high"):
        SafetyLimits((0, 0, 0), (0, 1, 1))


@pytest.fixture(scope="module")
def remote_env():
    env = RobotEnv(RemoteSimRobot("peg_in_hole_easy", seed=0), max_steps=30, pace=False)
    yield env
    env.close()


def test_the_remote_example_is_a_valid_torchrl_env(remote_env):
    check_env_specs(remote_env)
    rollout = remote_env.rollout(30, policy=lambda td: td.set("action", torch.zeros(6)))
    assert rollout.shape[0] == 30 and bool(rollout[-1]["next", "done"])  # the time limit


def test_a_nan_command_to_the_remote_robot_holds_its_pose(remote_env):
    td = remote_env.reset()
    before = remote_env.robot.tcp_position()
    td["action"] = torch.full((6,), float("nan"))
    out = remote_env.step(td)
    assert bool(out["next", "safety_held"])
    np.testing.assert_allclose(remote_env.robot.tcp_position(), before, atol=1e-3)
    assert remote_env.safety.held >= 1
