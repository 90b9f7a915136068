"""Vent insertion: the order rule (A then B), push-through, observations, determinism."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import reshil_envs
from reshil_envs import FailureReason
from reshil_envs.experts import VentExpert, VentExpertSettings
from reshil_envs.vent import PANEL_THICKNESS_M, VentConfig


def _config(**changes) -> VentConfig:
    """A straight grasp, the TCP 10 cm above the opening, no perception error."""
    config = VentConfig(grasp_offset_m=0.0, lid_tilt_rad=0.0, gripper_yaw_rad=0.0,
                        tcp_offset=(0.0, 0.0, 0.10), target_error=(0.0, 0.0, 0.0),
                        grasp_error_m=0.0, tilt_estimate_error_rad=0.0)
    return dataclasses.replace(config, **changes)


@pytest.fixture(scope="module")
def vent_env():
    env = reshil_envs.load("vent_insertion", seed=0)
    yield env
    env.close()


def _run(env, policy, config) -> list[tuple[bool, bool]]:
    """Runs one episode; returns (A in, B in) after every step."""
    env.task.set_next_initial_config(config)
    timestep = env.reset()
    if hasattr(policy, "reset"):
        policy.reset()
    edges = []
    while not timestep.last():
        timestep = env.step(policy())
        edges.append((env.task.edge_in(env.physics, "a"), env.task.edge_in(env.physics, "b")))
    return edges


@pytest.mark.parametrize("config", [
    _config(),
    _config(grasp_offset_m=0.008, lid_tilt_rad=np.deg2rad(-8), gripper_yaw_rad=0.26,
            tcp_offset=(0.04, -0.04, 0.08)),
])
def test_a_then_b_is_a_success(vent_env, config):
    edges = _run(vent_env, reshil_envs.make_expert(vent_env), config)
    assert vent_env.task.success and vent_env.task.lenient_success
    assert vent_env.task.failure == FailureReason.NONE
    first_a = next(i for i, (a, _) in enumerate(edges) if a)
    first_b = next(i for i, (_, b) in enumerate(edges) if b)
    assert first_a < first_b == len(edges) - 1  # the episode ends as B goes in
    assert all(a for a, _ in edges[first_a:])  # A stayed in


def test_b_first_is_a_failure(vent_env):
    # the expert's approach mirrored: edge B tilted down, so B reaches the opening first
    expert = VentExpert(vent_env, VentExpertSettings(approach_tilt_rad=np.deg2rad(-15)))
    edges = _run(vent_env, expert, _config())
    assert vent_env.task.failure == FailureReason.TASK and not vent_env.task.success
    assert vent_env.task.failure_detail == "wrong order"
    assert not vent_env.task.lenient_success  # the lid is not through: still a failure
    assert edges[-1] == (False, True)
    assert vent_env.task.get_reward(vent_env.physics) == -2.0


def test_a_flat_push_is_a_failure(vent_env):
    # lowered flat and centred: both edges go in during the same step
    expert = VentExpert(vent_env, VentExpertSettings(approach_tilt_rad=0.0, wall_gap_m=0.001))
    edges = _run(vent_env, expert, _config())
    assert vent_env.task.failure == FailureReason.TASK and not vent_env.task.success
    assert vent_env.task.failure_detail == "pushed in flat"
    assert not vent_env.task.lenient_success
    assert edges[-1] == (True, True) and not any(a or b for a, b in edges[:-1])


def test_pushing_edge_a_through_the_vent_is_a_failure(vent_env):
    expert = reshil_envs.make_expert(vent_env)
    task, physics = vent_env.task, vent_env.physics

    def push_down_once_a_is_in():
        if task.edge_in(physics, "a"):
            return np.array([0.0, 0.0, -1.0, 0.0, 0.0, 0.0])  # straight down, still tilted
        return expert()

    edges = _run(vent_env, push_down_once_a_is_in, _config())
    assert task.failure == FailureReason.TASK and task.failure_detail == "pushed through"
    assert task.lenient_success and not task.success  # the paper's footnote counts it
    assert task.corners_in_vent_frame(physics, "a")[:, 2].max() > PANEL_THICKNESS_M
    assert not edges[-1][1]  # B never went in


def test_observations_are_the_documented_features(vent_env):
    timestep = vent_env.reset()
    shapes = {key: value.shape for key, value in timestep.observation.items()}
    assert shapes == {"tcp_pose": (6,), "wrench": (6,), "target_pos": (3,),
                      "lid_grasp_estimate": (2,), "ur5/joint_pos": (6,), "ur5/joint_vel": (6,)}
    assert np.allclose(timestep.observation["wrench"], 0.0, atol=1e-3)  # tared at rest


def test_the_true_grasp_is_not_observed(vent_env):
    errors = []
    for _ in range(20):
        timestep = vent_env.reset()
        config = vent_env.task.initial_config
        estimate = timestep.observation["lid_grasp_estimate"]
        errors.append(estimate - [config.grasp_offset_m, config.lid_tilt_rad])
    errors = np.array(errors)
    assert np.all(np.abs(errors).max(axis=0) > 0)
    assert np.abs(errors[:, 0]).max() < 0.003 and np.abs(errors[:, 1]).max() < np.deg2rad(5)


def test_randomisation_covers_the_documented_ranges(vent_env):
    settings = vent_env.task.settings
    random_state = np.random.RandomState(0)
    configs = [vent_env.task.sample_initial_config(random_state) for _ in range(300)]
    offsets = np.array([c.grasp_offset_m for c in configs])
    tilts = np.degrees([c.lid_tilt_rad for c in configs])
    yaws = np.degrees([c.gripper_yaw_rad for c in configs])
    assert np.abs(offsets).max() <= settings.max_grasp_offset_m
    assert np.abs(offsets).max() > 0.9 * settings.max_grasp_offset_m
    assert np.abs(tilts).max() <= settings.max_lid_tilt_deg
    assert np.abs(tilts).max() > 0.9 * settings.max_lid_tilt_deg
    assert np.abs(yaws).max() <= settings.max_gripper_yaw_deg
    assert np.abs(yaws).max() > 0.9 * settings.max_gripper_yaw_deg


def test_same_seed_runs_are_bitwise_identical():
    def trajectory(seed):
        env = reshil_envs.load("vent_insertion", seed=seed)
        demonstrator = reshil_envs.Demonstrator(env, seed=seed)
        timestep, states = env.reset(), []
        while not timestep.last():
            timestep = env.step(demonstrator(timestep.observation))
            states.append(env.physics.data.qpos.copy())
        return np.array(states)

    first = trajectory(4)
    np.testing.assert_array_equal(first, trajectory(4))
    other = trajectory(5)
    assert first.shape != other.shape or not np.array_equal(first, other)


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="edge_in_depth_m"):
        reshil_envs.load("vent_insertion", edge_in_depth_m=0.05)
    with pytest.raises(ValueError, match="max_lid_tilt_deg"):
        reshil_envs.load("vent_insertion", max_lid_tilt_deg=-1.0)


def test_an_episode_result_and_its_summary_report_the_lenient_criterion(vent_env):
    from reshil.task_tools import summarise

    expert = reshil_envs.make_expert(vent_env)
    task, physics = vent_env.task, vent_env.physics

    def push_through(observation):
        if task.edge_in(physics, "a"):
            return np.array([0.0, 0.0, -1.0, 0.0, 0.0, 0.0])
        return expert()

    pushed = reshil_envs.run_episode(vent_env, push_through, config=_config())
    inserted = reshil_envs.run_episode(vent_env, reshil_envs.make_expert(vent_env),
                                       config=_config())
    assert (pushed.success, pushed.lenient_success) == (False, True)
    assert (inserted.success, inserted.lenient_success) == (True, True)
    summary = summarise([pushed, inserted])
    assert (summary["success_rate"], summary["success_rate_lenient"]) == (0.5, 1.0)
    peg = reshil_envs.load("peg_in_hole_easy", seed=0)
    assert reshil_envs.run_episode(peg, lambda observation: np.zeros(6)).lenient_success is None
    assert summarise([reshil_envs.run_episode(peg, lambda o: np.zeros(6))])[
        "success_rate_lenient"] is None
