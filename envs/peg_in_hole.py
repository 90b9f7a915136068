"""Peg-in-hole: approach, align and insert a grasped square peg into a chamfered hole.

Randomisation follows the paper ("Robot System and Tasks"): the peg is tilted in the hand
by up to 15 deg (easy) or 25 deg (hard) about one axis; in the hard variant the gripper's
orientation is also randomised by up to 10 deg about two axes; the initial gripper position
is randomised in both.

State observations (all world frame, metres / radians / newtons):

- ``ur5/joint_pos``, ``ur5/joint_vel`` (6 each): what the arm controller reports.
- ``tcp_pose`` (6): TCP position and its rotation vector relative to pointing straight down.
- ``wrench`` (6): tared wrist force/torque in the sensor frame; the only direct signal of
  contact, and the way a policy can feel a tilted peg touching the chamfer.
- ``target_pos`` (3): the hole entrance relative to the TCP, as a fixed camera's pose
  estimate would give it, with a per-episode error of std ``target_noise_m``.
- ``peg_tilt_estimate`` (1): the peg's in-hand tilt as a wrist-camera estimate would give
  it, with a per-episode error of std ``tilt_estimate_noise_deg``. The true in-hand pose is
  not observed: the paper's robot saw it only through its cameras.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
from dm_control.composer.observation import observable

from . import geometry
from .base import InsertionTask, check_settings
from .controller import ControllerSettings
from .props import HOLE_CLEARANCE_M, PEG_HALF_WIDTH_M, HoleBlock, Peg
from .ur5 import TOOL_DOWN_ROTATION

HOLE_POSITION = np.array([-0.49, -0.11, 0.0])  # block base on the table, below the home pose
HOME_QPOS = np.array([0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0])
NOMINAL_TCP_ROTATION = TOOL_DOWN_ROTATION  # the hole's sides are parallel to the TCP's x/y
PEG_TILT_AXIS = 1  # the gripper's y axis: the line through both fingertips, where a
# pinched peg pivots when it slips


@dataclasses.dataclass(frozen=True)
class PegInHoleSettings:
    """What a peg-in-hole variant randomises and how it judges an episode."""

    max_peg_tilt_deg: float
    max_gripper_tilt_deg: float  # about the gripper's x and y axes (0 in the easy variant)
    start_offset_low: tuple[float, float, float] = (-0.04, -0.04, 0.09)
    start_offset_high: tuple[float, float, float] = (0.04, 0.04, 0.13)  # TCP - entrance, m
    time_limit_s: float = 15.0  # 105 steps; the paper's ACT-20 takes ~6-8 s when it succeeds
    jam_force_n: float = 50.0  # sustained contact force that wedges the peg / risks damage
    jam_steps: int = 3  # ~0.43 s above the threshold: a jam, not an impact
    success_depth_m: float = 0.02  # peg tip this far below the block's top face
    target_noise_m: float = 0.0005  # per-episode error of the hole pose estimate
    tilt_estimate_noise_deg: float = 1.5  # per-episode error of the in-hand tilt estimate
    controller: ControllerSettings = ControllerSettings()

    def __post_init__(self) -> None:
        check_settings(self, ("max_peg_tilt_deg", "max_gripper_tilt_deg", "target_noise_m",
                              "tilt_estimate_noise_deg"))


@dataclasses.dataclass(frozen=True)
class PegInHoleConfig:
    """One initial configuration; evaluation replays a fixed list of these."""

    peg_tilt_rad: float  # in-hand tilt about the gripper's y axis
    gripper_rotvec: tuple[float, float, float]  # TCP orientation offset, world frame
    tcp_offset: tuple[float, float, float]  # TCP start minus hole entrance, world frame, m
    target_error: tuple[float, float, float]  # perception error of ``target_pos``, m
    tilt_estimate_error_rad: float  # perception error of ``peg_tilt_estimate``


EASY = PegInHoleSettings(max_peg_tilt_deg=15.0, max_gripper_tilt_deg=0.0)
HARD = PegInHoleSettings(max_peg_tilt_deg=25.0, max_gripper_tilt_deg=10.0)


class PegInHole(InsertionTask):
    """The peg-in-hole task; see the module docstring for its observations."""

    def __init__(self, settings: PegInHoleSettings) -> None:
        super().__init__(time_limit_s=settings.time_limit_s, jam_force_n=settings.jam_force_n,
                         jam_steps=settings.jam_steps, controller=settings.controller)
        self.settings = settings
        self._peg = Peg()
        self._peg_frame = self.arm.attach(self._peg, self.arm.grasp_site)
        self._block = HoleBlock()
        self._arena.attach(self._block).pos = HOLE_POSITION
        self._block.entrance.xyaxes = (*NOMINAL_TCP_ROTATION[:, 0], *NOMINAL_TCP_ROTATION[:, 1])
        self._block.entrance.quat = None

    @property
    def peg(self) -> Peg:
        return self._peg

    @property
    def block(self) -> HoleBlock:
        return self._block

    def sample_initial_config(self, random_state: np.random.RandomState) -> PegInHoleConfig:
        s = self.settings
        tilt = np.deg2rad(s.max_peg_tilt_deg)
        gripper = np.deg2rad(s.max_gripper_tilt_deg)
        return PegInHoleConfig(
            peg_tilt_rad=float(random_state.uniform(-tilt, tilt)),
            gripper_rotvec=(float(random_state.uniform(-gripper, gripper)),
                            float(random_state.uniform(-gripper, gripper)), 0.0),
            tcp_offset=tuple(float(v) for v in random_state.uniform(
                s.start_offset_low, s.start_offset_high)),
            target_error=tuple(float(v) for v in random_state.normal(0.0, s.target_noise_m, 3)),
            tilt_estimate_error_rad=float(
                random_state.normal(0.0, np.deg2rad(s.tilt_estimate_noise_deg))),
        )

    def _controller_bounds(self, physics):
        entrance = self.entrance_pose(physics)[0]
        low = entrance + np.array([-0.08, -0.08, -0.035])
        high = entrance + np.array([0.08, 0.08, 0.20])
        return low, high, NOMINAL_TCP_ROTATION

    def _initialize_object(self, physics, config: PegInHoleConfig, random_state) -> None:
        physics.bind(self._peg_frame).quat = geometry.matrix_to_quat(
            geometry.axis_rotation(PEG_TILT_AXIS, config.peg_tilt_rad))
        entrance = self.entrance_pose(physics)[0]
        rotation = geometry.rotvec_to_matrix(np.array(config.gripper_rotvec)) @ NOMINAL_TCP_ROTATION
        self.set_arm_pose(physics, entrance + np.array(config.tcp_offset), rotation, HOME_QPOS)


    def after_compile(self, physics, random_state) -> None:
        mujoco.mj_kinematics(physics.model.ptr, physics.data.ptr)
        site = physics.bind(self._block.entrance)  # the block is fixed: read its pose once
        self._entrance = (site.xpos.copy(), site.xmat.reshape(3, 3).copy())
        self._tip_site_id = int(physics.bind(self._peg.tip_site).element_id)
        super().after_compile(physics, random_state)

    def entrance_pose(self, physics) -> tuple[np.ndarray, np.ndarray]:
        """Hole entrance position and frame (+z into the hole), world frame."""
        return self._entrance

    def peg_pose(self, physics) -> tuple[np.ndarray, np.ndarray]:
        """Peg tip position and peg frame (+z toward the tip), world frame."""
        data, i = physics.data.ptr, self._tip_site_id
        return data.site_xpos[i].copy(), data.site_xmat[i].reshape(3, 3).copy()

    def tool_point(self, physics) -> np.ndarray:
        """The point the expert brings to the goal: the peg's tip."""
        return self.peg_pose(physics)[0]

    def goal_pose(self, physics) -> tuple[np.ndarray, np.ndarray]:
        return self.entrance_pose(physics)

    def peg_in_entrance_frame(self, physics) -> tuple[np.ndarray, np.ndarray]:
        """Peg tip position (x, y lateral; z depth into the hole) and the peg's rotation,
        both in the entrance frame. Depth is negative above the block."""
        entrance, entrance_rot = self.entrance_pose(physics)
        tip, peg_rot = self.peg_pose(physics)
        return entrance_rot.T @ (tip - entrance), entrance_rot.T @ peg_rot

    def _check_success(self, physics) -> bool:
        tip, _ = self.peg_in_entrance_frame(physics)
        inside = np.all(np.abs(tip[:2]) < PEG_HALF_WIDTH_M + HOLE_CLEARANCE_M + 0.001)
        return bool(inside and tip[2] >= self.settings.success_depth_m)

    def _check_task_failure(self, physics) -> bool:
        return False


    def _task_observables(self) -> dict:
        return {
            "target_pos": observable.Generic(self._observe_target),
            "peg_tilt_estimate": observable.Generic(
                lambda physics: np.array([self.initial_config.peg_tilt_rad
                                          + self.initial_config.tilt_estimate_error_rad])),
        }



def peg_in_hole_easy(**overrides) -> PegInHole:
    """Peg tilt up to 15 deg about one axis; random initial gripper position."""
    return PegInHole(dataclasses.replace(EASY, **overrides))


def peg_in_hole_hard(**overrides) -> PegInHole:
    """Peg tilt up to 25 deg; gripper orientation +-10 deg about two axes; random position."""
    return PegInHole(dataclasses.replace(HARD, **overrides))


