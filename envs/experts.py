"""Scripted experts: controllers with privileged state that solve a task from any
recoverable state. The demonstrator and the simulated operator are built on them."""

from __future__ import annotations

import dataclasses

import numpy as np

from . import geometry
from .peg_in_hole import PegInHole
from .props import CHAMFER_M


@dataclasses.dataclass(frozen=True)
class PegExpertSettings:
    """Gains and tolerances of the peg-in-hole expert (units in the names)."""

    gain: float = 0.8  # fraction of the remaining error corrected per step
    hover_m: float = 0.012  # tip height above the entrance at which it aligns
    clearance_hover_m: float = 0.03  # tip height kept while still far or misaligned
    lateral_tol_m: float = 0.0008  # aligned enough to descend
    angle_tol_rad: float = np.deg2rad(1.0)
    insert_speed: float = 0.3  # fraction of the per-step maximum near and in the hole
    insert_overshoot_m: float = 0.006  # aim this far below the success depth

    def __post_init__(self) -> None:
        if not 0 < self.gain <= 1:
            raise ValueError(f"gain must be in (0, 1], got {self.gain}")
        if not 0 < self.insert_speed <= 1:
            raise ValueError(f"insert_speed must be in (0, 1], got {self.insert_speed}")


class PegInHoleExpert:
    """Aligns the peg's frame with the hole's, centres it above the entrance, inserts.

    It reads the true in-hand pose of the peg (privileged). From a bad state inside the
    chamfer (misaligned, or wedged) it backs out to the hover height and starts again.
    """

    def __init__(self, env, settings: PegExpertSettings = PegExpertSettings()) -> None:
        if not isinstance(env.task, PegInHole):
            raise TypeError(f"PegInHoleExpert needs a PegInHole task, got {type(env.task)}")
        self._env = env
        self.settings = settings
        # Where it believes the hole is, relative to where it is (entrance frame, m): zero for
        # the expert; the demonstrator sets a small error it corrects once it feels contact.
        self.aim_offset_m = np.zeros(3)

    def reset(self) -> None:
        self.aim_offset_m = np.zeros(3)

    def __call__(self, observation=None) -> np.ndarray:
        task, physics = self._env.task, self._env.physics
        s = self.settings
        controller = task.controller
        tcp_pos, tcp_rot = task.tcp_pose(physics)
        tip_pos, peg_rot = task.peg_pose(physics)
        entrance, entrance_rot = task.entrance_pose(physics)
        entrance = entrance + entrance_rot @ self.aim_offset_m
        # The grasp (peg frame in the TCP frame) as it is now; the tilt is privileged.
        grasp_rot = tcp_rot.T @ peg_rot
        grasp_tip = tcp_rot.T @ (tip_pos - tcp_pos)
        target_tcp_rot = entrance_rot @ grasp_rot.T  # peg frame == entrance frame
        rotation_error = geometry.matrix_to_rotvec(target_tcp_rot @ tcp_rot.T)
        angle = float(np.linalg.norm(rotation_error))

        tip_local = task.peg_in_entrance_frame(physics)[0] - self.aim_offset_m
        lateral = float(np.linalg.norm(tip_local[:2]))
        # Within most of the chamfer the lead-in captures the peg: descend, correcting.
        capturable = lateral < 0.7 * CHAMFER_M and angle < 2 * s.angle_tol_rad
        speed = 1.0
        if tip_local[2] > -0.001:  # at or below the top face: inserting, or stuck
            if capturable:
                depth = task.settings.success_depth_m + s.insert_overshoot_m
                target_local = np.array([0.0, 0.0, depth])
                speed = s.insert_speed
            else:
                target_local = np.array([tip_local[0], tip_local[1], -s.hover_m])  # back out
        elif lateral < s.lateral_tol_m and angle < s.angle_tol_rad or (
                capturable and tip_local[2] > -s.hover_m - 0.002):
            target_local = np.array([0.0, 0.0, 0.004])  # approach the entrance
            speed = s.insert_speed
        else:
            far = lateral > 0.004 or angle > 4 * s.angle_tol_rad
            height = max(s.clearance_hover_m, -tip_local[2]) if far else s.hover_m
            target_local = np.array([0.0, 0.0, -height])
        target_tip = entrance + entrance_rot @ target_local
        target_tcp = target_tip - target_tcp_rot @ grasp_tip
        limits = controller.settings
        translation = s.gain * (target_tcp - tcp_pos) / limits.max_translation_m
        rotation = s.gain * rotation_error / limits.max_rotation_rad
        return np.concatenate([_limit(translation, speed), _limit(rotation, 1.0)])


def _limit(vector: np.ndarray, bound: float) -> np.ndarray:
    """Scales ``vector`` down (keeping its direction) so no component exceeds ``bound``."""
    peak = float(np.max(np.abs(vector)))
    return vector if peak <= bound else vector * (bound / peak)


def make_expert(env):
    """The scripted expert for the task of ``env``."""
    if isinstance(env.task, PegInHole):
        return PegInHoleExpert(env)
    raise TypeError(f"no scripted expert for task {type(env.task).__name__}")
