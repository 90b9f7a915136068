"""Cable routing and insertion: winding, routed-then-inserted, the two camera variants."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import reshil_envs
from reshil_envs import FailureReason
from reshil_envs.cable import (CABLE_VERTICES, WRIST_VIEW_HEIGHT_M, WRIST_VIEW_M, CableConfig,
                               winding_deg)
from reshil_envs.experts import CableExpert, CableExpertSettings, socket_approach


def _config(**changes) -> CableConfig:
    config = CableConfig(grasp_offset_m=0.0, gripper_yaw_rad=0.0, tcp_offset=(-0.02, -0.1, 0.09),
                         post_offset=(0.0, 0.0), socket_offset=(0.0, 0.0),
                         target_error=(0.0, 0.0, 0.0), grasp_error_m=0.0)
    return dataclasses.replace(config, **changes)


@pytest.fixture(scope="module")
def cable_env():
    env = reshil_envs.load("cable_2cam", seed=0)
    yield env
    env.close()


def _run(env, policy, config):
    """Runs one episode; returns the winding after every step and whether the cable ever
    touched the post."""
    env.task.set_next_initial_config(config)
    timestep = env.reset()
    policy.reset()
    windings, touched = [], False
    post = env.physics.bind(env.task._post).element_id
    while not timestep.last():
        timestep = env.step(policy())
        windings.append(env.task.winding_deg(env.physics))
        contacts = env.physics.data.contact
        touched |= bool(np.any((contacts.geom[:, 0] == post) | (contacts.geom[:, 1] == post)))
    return np.array(windings), touched


def test_winding_counts_the_angle_swept_about_the_centre():
    angles = np.linspace(-np.pi / 2, np.pi / 2, 20)
    half_turn = np.column_stack([np.cos(angles), np.sin(angles)])
    assert winding_deg(half_turn, [0, 0]) == pytest.approx(180.0)
    assert winding_deg(half_turn[::-1], [0, 0]) == pytest.approx(-180.0)
    # seen from a point beside it, the same path sweeps a small clockwise angle
    assert winding_deg(half_turn, [5.0, 0.0]) == pytest.approx(-2 * np.degrees(np.arctan2(1, 5)))
    spiral = np.column_stack([np.cos(np.linspace(0, 3 * np.pi, 60)),
                              np.sin(np.linspace(0, 3 * np.pi, 60))])
    assert winding_deg(spiral, [0, 0]) == pytest.approx(540.0)


@pytest.mark.parametrize("config", [
    _config(),
    _config(grasp_offset_m=0.005, gripper_yaw_rad=-0.26, tcp_offset=(0.01, -0.13, 0.11),
            post_offset=(0.015, -0.015), socket_offset=(-0.015, 0.015)),
])
def test_the_expert_winds_the_cable_around_the_post_then_plugs_it_in(cable_env, config):
    windings, touched = _run(cable_env, reshil_envs.make_expert(cable_env), config)
    task, physics = cable_env.task, cable_env.physics
    assert task.success and task.failure == FailureReason.NONE
    assert windings[0] < 90 and windings[-1] >= task.settings.routed_deg
    assert touched  # wound around it, in contact: not a path that merely passes it
    assert task.tip_in_socket_frame(physics)[2] >= task.settings.success_depth_m


def test_plugging_in_without_routing_is_not_a_success(cable_env):
    # the expert sent straight to the socket: the cable never goes around the post
    expert = CableExpert(cable_env, CableExpertSettings(wound_deg=-1e9))
    windings, _ = _run(cable_env, expert, _config())
    task = cable_env.task
    assert task.inserted(cable_env.physics)
    assert not task.success
    assert task.failure == FailureReason.TASK and task.failure_detail == "wrong side"
    assert windings.max() < task.settings.routed_deg
    assert task.get_reward(cable_env.physics) == -2.0


def test_the_cable_keeps_its_length(cable_env):
    _run(cable_env, reshil_envs.make_expert(cable_env), _config())
    points = cable_env.task.cable_points(cable_env.physics)
    assert points.shape == (CABLE_VERTICES, 3)
    spacing = np.linalg.norm(np.diff(points, axis=0), axis=1)
    np.testing.assert_allclose(spacing, spacing.mean(), rtol=0.05)


def test_only_cable_3cam_observes_the_post():
    two, three = (reshil_envs.load(name, seed=0) for name in ("cable_2cam", "cable_3cam"))
    observed_two, observed_three = (set(env.reset().observation) for env in (two, three))
    assert observed_three - observed_two == {"obstacle_pos"}
    assert {"target_pos", "plug_grasp_estimate", "cable_keypoints",
            "socket_in_view"} <= observed_two
    timestep = three.reset()
    post = three.task.post_position(three.physics)
    np.testing.assert_allclose(timestep.observation["obstacle_pos"],
                               post - three.task.tcp_pose(three.physics)[0])
    assert set(three.task.cameras) == {"wrist_left", "wrist_right", "side"}
    assert set(two.task.cameras) == {"wrist_left", "wrist_right"}


def test_the_wrist_cameras_see_the_socket_only_up_close():
    env = reshil_envs.load("cable_2cam", seed=0, wrist_view_noise_m=0.0)
    env.task.set_next_initial_config(_config())
    timestep = env.reset()
    np.testing.assert_array_equal(timestep.observation["socket_in_view"], np.zeros(4))
    expert, seen = reshil_envs.make_expert(env), 0
    while not timestep.last():
        timestep = env.step(expert())
        offset = env.task.goal_pose(env.physics)[0] - env.task.tool_point(env.physics)
        view = timestep.observation["socket_in_view"]
        if np.hypot(offset[0], offset[1]) < WRIST_VIEW_M and -offset[2] < WRIST_VIEW_HEIGHT_M:
            np.testing.assert_allclose(view, [*offset, 1.0], atol=1e-12)
            seen += 1
        else:
            np.testing.assert_array_equal(view, np.zeros(4))
    assert env.task.success and seen >= 5  # it approached and went in under the cameras
    env.close()


def test_randomisation_covers_the_documented_ranges(cable_env):
    settings = cable_env.task.settings
    random_state = np.random.RandomState(0)
    configs = [cable_env.task.sample_initial_config(random_state) for _ in range(300)]
    for values, bound in [([c.grasp_offset_m for c in configs], settings.max_grasp_offset_m),
                          ([c.post_offset for c in configs], settings.max_placement_m),
                          ([c.socket_offset for c in configs], settings.max_placement_m),
                          (np.degrees([c.gripper_yaw_rad for c in configs]),
                           settings.max_gripper_yaw_deg)]:
        values = np.abs(np.asarray(values))
        assert values.max() <= bound and values.max() > 0.9 * bound
    placements = {cable_env.task.sample_initial_config(random_state).post_offset
                  for _ in range(3)}
    assert len(placements) == 3


def test_the_post_and_socket_move_with_the_configuration(cable_env):
    positions = []
    for offset in ((0.0, 0.0), (0.015, -0.01)):
        cable_env.task.set_next_initial_config(_config(post_offset=offset, socket_offset=offset))
        cable_env.reset()
        positions.append((cable_env.task.post_position(cable_env.physics),
                          cable_env.task.goal_pose(cable_env.physics)[0]))
    for before, after in zip(*positions):
        np.testing.assert_allclose(after[:2] - before[:2], [0.015, -0.01], atol=1e-9)


def test_same_seed_runs_are_bitwise_identical():
    def trajectory(seed):
        env = reshil_envs.load("cable_3cam", seed=seed)
        demonstrator = reshil_envs.Demonstrator(env, seed=seed)
        timestep, states = env.reset(), []
        for _ in range(40):
            timestep = env.step(demonstrator(timestep.observation))
            states.append(env.physics.data.qpos.copy())
            if timestep.last():
                break
        return np.array(states)

    first = trajectory(4)
    np.testing.assert_array_equal(first, trajectory(4))
    assert not np.array_equal(first, trajectory(5)[:len(first)])


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="routed_deg"):
        reshil_envs.load("cable_2cam", routed_deg=400.0)
    with pytest.raises(ValueError, match="success_depth_m"):
        reshil_envs.load("cable_3cam", success_depth_m=0.5)


def test_the_expert_measures_from_where_it_believes_the_socket_is(cable_env):
    # The demonstrator's aiming error shifts the socket the expert heads for; its phase
    # tests must read the tip from that believed socket (once, not twice: the bug that kept
    # the human-like demos hovering for ~2.7x the expert's time).
    cable_env.task.set_next_initial_config(_config())
    cable_env.reset()
    expert = CableExpert(cable_env)
    truth = cable_env.task.tip_in_socket_frame(cable_env.physics)
    np.testing.assert_allclose(expert.tip_from_aim(), truth, atol=1e-12)
    expert.aim_offset_m = np.array([0.003, -0.002, 0.0])
    np.testing.assert_allclose(expert.tip_from_aim(), truth - [0.003, -0.002, 0.0], atol=1e-12)


@pytest.mark.parametrize("local, angle, expected", [
    ((0.001, 0.0, -0.020), 0.0, (0.017, 0.4)),  # aligned: push in (success + overshoot)
    ((0.0025, 0.0, -0.010), 0.05, (0.017, 0.4)),  # in the 3 mm corridor below hover: push in
    ((0.0025, 0.0, -0.040), 0.05, (-0.025, 1.0)),  # corridor, high above: come down to hover
    ((0.008, 0.0, 0.0), 0.0, (-0.025, 1.0)),  # on the rim, off the corridor: back out
    ((0.020, 0.0, -0.050), 0.0, (-0.050, 1.0)),  # far off, high: come across at that height
    ((0.020, 0.0, -0.010), 0.0, (-0.025, 1.0)),  # far off, low: up to hover, clear of the rim
    ((0.0035, 0.0, -0.010), 0.0, (-0.010, 1.0)),  # near, off the corridor: hold and centre
])
def test_the_socket_approach_phases(local, angle, expected):
    depth, speed = socket_approach(np.array(local), angle, CableExpertSettings(),
                                   success_depth_m=0.012)
    assert (depth, speed) == pytest.approx(expected, abs=1e-12)
