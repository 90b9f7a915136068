"""The arm: exact DH kinematics, tracking in free motion, compliance in contact."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from dm_control import composer, mjcf

import reshil_envs
from reshil_envs import ur5
from reshil_envs.peg_in_hole import PegInHole

from conftest import aligned_config, contact_force, reset_to


@pytest.mark.parametrize("actuation", ["cartesian", "joint"])
def test_forward_kinematics_matches_dh_model(actuation):
    arm = ur5.UR5(actuation=actuation)
    physics = mjcf.Physics.from_mjcf_model(arm.mjcf_model)
    flange = physics.bind(arm.wrist_body)
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(100):
        q = rng.uniform(-np.pi, np.pi, 6)
        physics.bind(arm.joints).qpos = q
        mujoco.mj_kinematics(physics.model.ptr, physics.data.ptr)
        pose = ur5.dh_forward_kinematics(q)
        worst = max(worst, np.abs(flange.xpos - pose[:3, 3]).max(),
                    np.abs(flange.xmat.reshape(3, 3) - pose[:3, :3]).max())
    assert worst < 1e-9


def test_link_masses_are_the_ur5s():
    arm = ur5.UR5()
    physics = mjcf.Physics.from_mjcf_model(arm.mjcf_model)
    masses = [float(physics.bind(arm.mjcf_model.find("body", name)).mass)
              for name in ur5.LINK_NAMES]
    np.testing.assert_allclose(masses, ur5.LINK_MASSES_KG)


def test_unknown_actuation_is_rejected():
    with pytest.raises(ValueError, match="actuation"):
        ur5.UR5(actuation="torque")


def test_tracking_error_in_free_motion_is_small():
    """Median per-step TCP position error under 2 mm for random small deltas."""
    env = reshil_envs.load("peg_in_hole_easy", seed=0)
    reset_to(env, aligned_config(tcp_offset=(0.0, 0.0, 0.12)))
    rng = np.random.default_rng(0)
    errors = []
    for _ in range(60):
        action = rng.uniform(-0.5, 0.5, 6)
        env.step(action)
        commanded = env.task.controller.commanded_pos
        errors.append(np.linalg.norm(env.task.tcp_pose(env.physics)[0] - commanded))
    assert contact_force(env) < 5.0  # still in free motion
    assert np.median(errors) < 0.002, np.median(errors)


def _drive_down_onto_face(env, steps: int):
    """Full-speed descent with the peg 20 mm off axis: it lands on the flat face, beyond the
    3 mm chamfer. Returns the peak tared force within each control step (read every
    physics step, not only at the end of the control step)."""
    reset_to(env, aligned_config(tcp_offset=(0.0, 0.020, 0.075)))
    task, physics = env.task, env.physics
    action = np.array([0.0, 0.0, -1.0, 0.0, 0.0, 0.0])
    peaks = []
    for _ in range(steps):
        task.before_step(physics, action, env.random_state)
        peak = 0.0
        for _ in range(task.physics_substeps):
            physics.step()
            task._update_wrench(physics)
            peak = max(peak, contact_force(env))
        task.after_step(physics, env.random_state)
        peaks.append(peak)
    return peaks


def test_first_contact_step_stays_below_jam_threshold():
    env = reshil_envs.load("peg_in_hole_easy", seed=0)
    peaks = _drive_down_onto_face(env, steps=8)
    first_contact = next(i for i, peak in enumerate(peaks) if peak > 15.0)
    print(f"peak force in the first contact step: {peaks[first_contact]:.1f} N "
          f"(jam threshold {env.task.jam_force_n} N)")
    assert peaks[first_contact] < env.task.jam_force_n
    tip_lateral = np.linalg.norm(env.task.peg_in_entrance_frame(env.physics)[0][:2])
    assert tip_lateral == pytest.approx(0.020, abs=0.002)  # pushed, not walked sideways


def test_sustained_push_on_the_face_jams():
    env = reshil_envs.load("peg_in_hole_easy", seed=0)
    _drive_down_onto_face(env, steps=10)
    assert env.task.failure == reshil_envs.FailureReason.JAM
    assert env.task.get_reward(env.physics) == -2.0


def test_commanded_pose_respects_workspace_and_tilt_limits():
    """Property: whatever the actions, the commanded TCP pose stays in its limits."""
    env = reshil_envs.load("peg_in_hole_hard", seed=1)
    rng = np.random.default_rng(1)
    for _ in range(3):
        env.reset()
        controller = env.task.controller
        for _ in range(60):
            action = rng.choice([-1.0, 1.0], size=6) * rng.uniform(0.5, 1.0, 6)
            timestep = env.step(action)
            position, rotation = controller.commanded_pos, controller.commanded_rot
            assert np.all(position >= controller.workspace_low - 1e-12)
            assert np.all(position <= controller.workspace_high + 1e-12)
            tilt = reshil_envs.geometry.matrix_to_rotvec(
                rotation @ controller.nominal_rotation.T)
            assert np.linalg.norm(tilt) <= controller.settings.max_tilt_rad + 1e-9
            if timestep.last():
                break


def test_joint_servo_actuation_follows_the_commanded_pose():
    """The controller's IK path for ``UR5(actuation="joint")``."""
    arena = reshil_envs.arena.Workcell()
    arm = ur5.UR5(actuation="joint")
    arena.attach(arm)
    physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
    physics.model.opt.timestep = 1.0 / 7 / reshil_envs.base.PHYSICS_SUBSTEPS
    controller = reshil_envs.controller.CartesianController(
        physics, arm, settings=reshil_envs.controller.ControllerSettings(),
        workspace_low=np.full(3, -1.0), workspace_high=np.full(3, 1.0),
        nominal_rotation=ur5.TOOL_DOWN_ROTATION)
    start = np.array([-0.45, -0.11, 0.25])
    physics.bind(arm.joints).qpos = controller.solve_ik(
        physics.data.qpos.copy(), start, ur5.TOOL_DOWN_ROTATION, iterations=50)
    controller.reset()
    physics.forward()
    for action in [np.array([0.5, 0.0, -0.5, 0.0, 0.0, 0.0])] * 5 + [np.zeros(6)] * 3:
        controller.apply(action)
        physics.step(reshil_envs.base.PHYSICS_SUBSTEPS)
    np.testing.assert_allclose(controller.commanded_pos, start + [0.025, 0.0, -0.025],
                               atol=1e-6)
    np.testing.assert_allclose(physics.bind(arm.tcp_site).xpos, controller.commanded_pos,
                               atol=0.001)


def test_stock_composer_environment_is_refused():
    task = PegInHole(reshil_envs.peg_in_hole.EASY)
    env = composer.Environment(task, strip_singleton_obs_buffer_dim=True)
    env.reset()
    with pytest.raises(RuntimeError, match="reshil_envs.Environment"):
        env.step(np.zeros(6))
