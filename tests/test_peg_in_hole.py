"""Peg-in-hole task semantics: reward, success, failure, randomisation, determinism, input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import reshil_envs
from reshil_envs import FailureReason
from reshil_envs.peg_in_hole import EASY, HARD, PegInHoleSettings

from conftest import aligned_config, reset_to


def test_registry_lists_every_task():
    assert reshil_envs.task_names() == ["cable_2cam", "cable_3cam", "peg_in_hole_easy",
                                        "peg_in_hole_hard", "vent_insertion"]


def test_unknown_task_lists_the_valid_ones():
    with pytest.raises(ValueError, match="peg_in_hole_easy, peg_in_hole_hard, vent_insertion"):
        reshil_envs.load("peg_in_a_haystack")


def test_observations_are_the_documented_features(peg_env):
    timestep = peg_env.reset()
    shapes = {key: value.shape for key, value in timestep.observation.items()}
    assert shapes == {"tcp_pose": (6,), "wrench": (6,), "target_pos": (3,),
                      "peg_tilt_estimate": (1,), "ur5/joint_pos": (6,), "ur5/joint_vel": (6,)}
    assert np.allclose(timestep.observation["wrench"], 0.0, atol=1e-3)  # tared at rest


def test_the_true_in_hand_tilt_is_not_observed():
    env = reshil_envs.load("peg_in_hole_easy", seed=0)
    errors = []
    for _ in range(20):
        timestep = env.reset()
        errors.append(timestep.observation["peg_tilt_estimate"][0]
                      - env.task.initial_config.peg_tilt_rad)
    assert np.std(errors) == pytest.approx(np.deg2rad(EASY.tilt_estimate_noise_deg), rel=0.5)
    assert min(np.abs(errors)) > 0


@pytest.mark.parametrize("settings", [EASY, HARD], ids=["easy", "hard"])
def test_randomisation_follows_the_paper(settings):
    env = reshil_envs.load("peg_in_hole_easy" if settings is EASY else "peg_in_hole_hard")
    configs = reshil_envs.evaluation_configs(env, 200, seed=0)
    tilts = np.rad2deg([c.peg_tilt_rad for c in configs])
    gripper = np.rad2deg([c.gripper_rotvec for c in configs])
    assert np.abs(tilts).max() <= settings.max_peg_tilt_deg
    assert np.abs(tilts).max() > 0.9 * settings.max_peg_tilt_deg
    assert np.abs(gripper[:, :2]).max() <= settings.max_gripper_tilt_deg
    assert np.all(gripper[:, 2] == 0.0)  # two axes only
    if settings.max_gripper_tilt_deg > 0:
        assert np.abs(gripper[:, :2]).min(axis=0).max() < 1.0  # spread, not constant
    offsets = np.array([c.tcp_offset for c in configs])
    assert np.all(offsets >= settings.start_offset_low)
    assert np.all(offsets <= settings.start_offset_high)


def test_evaluation_configs_are_fixed_by_the_seed(peg_env):
    first = reshil_envs.evaluation_configs(peg_env, 5, seed=3)
    peg_env.reset()  # the environment's own random stream does not affect them
    assert reshil_envs.evaluation_configs(peg_env, 5, seed=3) == first
    assert reshil_envs.evaluation_configs(peg_env, 5, seed=4) != first


def test_inserting_the_peg_succeeds_with_reward_ten():
    env = reshil_envs.load("peg_in_hole_easy", seed=0)
    expert = reshil_envs.make_expert(env)
    timestep = reset_to(env, aligned_config())
    rewards = []
    while not timestep.last():
        timestep = env.step(expert())
        rewards.append(timestep.reward)
    assert env.task.success
    assert rewards[-1] == 10.0 and all(r == 0.0 for r in rewards[:-1])
    assert timestep.discount == 0.0
    depth = env.task.peg_in_entrance_frame(env.physics)[0][2]
    assert depth >= EASY.success_depth_m


def test_time_limit_is_a_failure_with_reward_minus_two():
    env = reshil_envs.load("peg_in_hole_easy", seed=0, time_limit_s=1.0)
    timestep = env.reset()
    steps = 0
    while not timestep.last():
        timestep = env.step(np.zeros(6))
        steps += 1
    assert steps == 7  # 1 s at 7 Hz
    assert env.task.failure == FailureReason.TIME_LIMIT
    assert timestep.reward == -2.0 and timestep.discount == 0.0


def test_a_short_force_spike_is_not_a_jam():
    env = reshil_envs.load("peg_in_hole_easy", seed=0)
    reset_to(env, aligned_config(tcp_offset=(0.0, 0.020, 0.075)))
    down, up = np.array([0, 0, -1.0, 0, 0, 0]), np.array([0, 0, 1.0, 0, 0, 0])
    forces = []
    for action in [down] * 4 + [up] * 3:  # press until above the threshold, then lift
        env.step(action)
        forces.append(np.linalg.norm(env.task.wrench[:3]))
    assert max(forces) > env.task.jam_force_n
    assert env.task.failure == FailureReason.NONE


@pytest.mark.parametrize("action, message", [
    (np.zeros(5), "shape"),
    (np.zeros((2, 6)), "shape"),
    (np.array([0, 0, np.nan, 0, 0, 0]), "NaN"),
    (np.array([np.inf, 0, 0, 0, 0, 0]), "NaN or inf"),
])
def test_bad_actions_are_rejected_before_the_simulation(action, message):
    env = reshil_envs.load("peg_in_hole_easy", seed=0)
    env.reset()
    qpos, time = env.physics.data.qpos.copy(), env.physics.data.time
    with pytest.raises(ValueError, match=message):
        env.step(action)
    assert env.physics.data.time == time
    np.testing.assert_array_equal(env.physics.data.qpos, qpos)


def test_out_of_range_actions_are_clipped_to_the_action_box():
    env = reshil_envs.load("peg_in_hole_easy", seed=0)
    env.reset()
    env.step(np.array([5.0, -3.0, 0.2, 0.0, 0.0, -9.0]))
    np.testing.assert_array_equal(env.task.last_action, [1.0, -1.0, 0.2, 0.0, 0.0, -1.0])


def test_same_seed_runs_are_bitwise_identical(peg_env):
    name = "peg_in_hole_easy" if peg_env.task.settings is EASY else "peg_in_hole_hard"

    def run(seed):
        env = reshil_envs.load(name, seed=seed)
        rng = np.random.default_rng(7)
        out = []
        for _ in range(2):
            timestep = env.reset()
            out.append(np.concatenate(list(timestep.observation.values())))
            for _ in range(30):
                timestep = env.step(rng.uniform(-1, 1, 6))
                out.append(np.concatenate(list(timestep.observation.values())))
                if timestep.last():
                    break
        return np.stack(out)

    first, second, other = run(11), run(11), run(12)
    assert first.tobytes() == second.tobytes()
    assert first.shape != other.shape or first.tobytes() != other.tobytes()


@pytest.mark.parametrize("field, value", [
    ("max_peg_tilt_deg", -1.0), ("target_noise_m", -0.1), ("start_offset_low", (0.1, 0, 0)),
])
def test_settings_validate_themselves(field, value):
    with pytest.raises(ValueError, match=field):
        dataclasses.replace(EASY, **{field: value})


def test_task_constructor_rejects_bad_time_limit():
    with pytest.raises(ValueError, match="time_limit_s"):
        reshil_envs.load("peg_in_hole_easy", time_limit_s=0.0)


def test_peg_settings_are_immutable():
    with pytest.raises(dataclasses.FrozenInstanceError):
        EASY.max_peg_tilt_deg = 3.0  # type: ignore[misc]
    assert isinstance(HARD, PegInHoleSettings)
