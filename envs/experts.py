"""Scripted experts: controllers with privileged state that solve a task from any
recoverable state. The demonstrator and the simulated operator are built on them."""

from __future__ import annotations

import dataclasses

import numpy as np

from . import geometry
from .cable import CableRouting
from .peg_in_hole import PegInHole
from .props import CHAMFER_M
from .vent import LID_HALF_LENGTH_M, OPENING_HALF_M, VentInsertion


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


@dataclasses.dataclass(frozen=True)
class VentExpertSettings:
    """Gains and poses of the vent expert (units in the names; vent frame: x toward edge
    A's side, z into the vent)."""

    gain: float = 0.8
    approach_tilt_rad: float = np.deg2rad(15.0)  # edge A down, B up, for the first contact
    wall_gap_m: float = 0.0025  # edge A's bottom aimed this far inside the opening's A side
    hover_m: float = 0.012  # edge A this high above the top face while aligning
    clearance_hover_m: float = 0.03  # and this high while still far off
    a_depth_m: float = 0.007  # edge A's depth to reach, then to hold while B comes down
    lateral_tol_m: float = 0.0015  # aligned enough to lower edge A in
    angle_tol_rad: float = np.deg2rad(2.0)
    pivot_step_rad: float = 0.05  # per step, while turning the lid flat about edge A
    insert_speed: float = 0.4

    def __post_init__(self) -> None:
        if not 0 < self.gain <= 1:
            raise ValueError(f"gain must be in (0, 1], got {self.gain}")


class VentExpert:
    """Tilts the lid edge A down, lowers edge A into the opening at its A side, then turns
    the lid flat about edge A so that B follows. From a bad state (A resting on the rim, B
    about to enter first) it lifts the lid back to the hover height and starts again. It
    reads the true in-hand pose of the lid (privileged)."""

    def __init__(self, env, settings: VentExpertSettings = VentExpertSettings()) -> None:
        if not isinstance(env.task, VentInsertion):
            raise TypeError(f"VentExpert needs a VentInsertion task, got {type(env.task)}")
        self._env = env
        self.settings = settings
        self.aim_offset_m = np.zeros(3)  # as for the peg expert: where it believes the vent is

    def reset(self) -> None:
        self.aim_offset_m = np.zeros(3)

    def __call__(self, observation=None) -> np.ndarray:
        task, physics, s = self._env.task, self._env.physics, self.settings
        opening, vent_rot = task.opening_pose(physics)
        opening = opening + vent_rot @ self.aim_offset_m
        tcp_pos, tcp_rot = task.tcp_pose(physics)
        centre, lid_rot = task.lid_pose(physics)
        grasp_rot = tcp_rot.T @ lid_rot  # the lid in the TCP frame, as it is now (privileged)
        grasp_pos = tcp_rot.T @ (centre - tcp_pos)
        lid_v = vent_rot.T @ lid_rot  # the lid's frame in the vent frame
        a_mid = vent_rot.T @ (centre - opening) + lid_v @ np.array([LID_HALF_LENGTH_M, 0, 0])
        speed = 1.0
        if task.edge_in(physics, "a"):
            # Turn flat about edge A: a bounded step of the rotation, edge A held in place.
            turn = geometry.matrix_to_rotvec(lid_v.T)  # lid frame -> flat, in the lid frame
            angle = float(np.linalg.norm(turn))
            step = turn if angle <= s.pivot_step_rad else turn * (s.pivot_step_rad / angle)
            target_rot = lid_v @ geometry.rotvec_to_matrix(step)
            a_target = np.array([LID_HALF_LENGTH_M, 0.0, s.a_depth_m])
            gain, speed = 1.0, s.insert_speed
        else:
            target_rot = geometry.axis_rotation(1, -s.approach_tilt_rad)
            a_x = OPENING_HALF_M[0] - s.wall_gap_m
            tilt_error = float(np.linalg.norm(geometry.matrix_to_rotvec(target_rot @ lid_v.T)))
            lateral = float(np.hypot(a_mid[0] - a_x, a_mid[1]))
            aligned = lateral < s.lateral_tol_m and tilt_error < s.angle_tol_rad
            if a_mid[2] > -0.001 and not (aligned or lateral < 2 * s.lateral_tol_m):
                depth = -s.hover_m  # resting on the rim, or off: back out
            elif aligned or (a_mid[2] > -s.hover_m - 0.002 and lateral < 2 * s.lateral_tol_m
                             and tilt_error < 2 * s.angle_tol_rad):
                depth, speed = s.a_depth_m, s.insert_speed
            else:
                far = lateral > 0.004 or tilt_error > 4 * s.angle_tol_rad
                depth = -max(s.clearance_hover_m, -a_mid[2]) if far else -s.hover_m
            a_target = np.array([a_x, 0.0, depth])
            gain = s.gain
        target_centre = a_target - target_rot @ np.array([LID_HALF_LENGTH_M, 0.0, 0.0])
        target_lid_rot = vent_rot @ target_rot
        target_tcp_rot = target_lid_rot @ grasp_rot.T
        target_tcp = opening + vent_rot @ target_centre - target_tcp_rot @ grasp_pos
        limits = task.controller.settings
        translation = gain * (target_tcp - tcp_pos) / limits.max_translation_m
        rotation = gain * geometry.matrix_to_rotvec(target_tcp_rot @ tcp_rot.T) \
            / limits.max_rotation_rad
        return np.concatenate([_limit(translation, speed), _limit(rotation, 1.0)])


@dataclasses.dataclass(frozen=True)
class CableExpertSettings:
    """Gains and path of the cable expert (units in the names)."""

    gain: float = 0.8
    route_radius_m: float = 0.06  # the plug's tip circles the post at this radius ...
    route_height_m: float = 0.02  # ... this high above the table, below the post's top
    route_step_deg: float = 35.0  # how far ahead on the circle it aims
    wound_deg: float = 230.0  # winding it makes before heading for the socket
    hover_m: float = 0.025  # tip height above the socket while aligning
    lateral_tol_m: float = 0.0015
    angle_tol_rad: float = np.deg2rad(2.0)
    insert_speed: float = 0.4
    insert_overshoot_m: float = 0.005

    def __post_init__(self) -> None:
        if not 0 < self.gain <= 1:
            raise ValueError(f"gain must be in (0, 1], got {self.gain}")


class CableExpert:
    """Circles the post counter-clockwise with the plug low, so that the cable winds around
    it, until the cable is wound ``wound_deg``; then brings the plug over the socket, turns
    it square to the socket and pushes it in. From a plug stuck on the socket's rim it backs
    up and aligns again. It reads the cable's and the post's true state (privileged)."""

    def __init__(self, env, settings: CableExpertSettings = CableExpertSettings()) -> None:
        if not isinstance(env.task, CableRouting):
            raise TypeError(f"CableExpert needs a CableRouting task, got {type(env.task)}")
        self._env = env
        self.settings = settings
        self.aim_offset_m = np.zeros(3)  # where it believes the socket is, as for the peg
        self._heading_for_socket = False

    def reset(self) -> None:
        self.aim_offset_m = np.zeros(3)
        self._heading_for_socket = False

    def tip_from_aim(self) -> np.ndarray:
        """The plug's tip relative to where the expert believes the socket's entrance is
        (the true one shifted by ``aim_offset_m``), in the entrance frame."""
        task, physics = self._env.task, self._env.physics
        entrance, entrance_rot = task.goal_pose(physics)
        entrance = entrance + entrance_rot @ self.aim_offset_m
        return entrance_rot.T @ (task.tool_point(physics) - entrance)

    def __call__(self, observation=None) -> np.ndarray:
        task, physics, s = self._env.task, self._env.physics, self.settings
        tcp_pos, tcp_rot = task.tcp_pose(physics)
        tip = task.tool_point(physics)
        target_rot = task.controller.nominal_rotation  # square to the socket
        post = task.post_position(physics)
        winding = task.winding_deg(physics)
        if winding >= s.wound_deg:
            self._heading_for_socket = True
        elif winding < task.settings.routed_deg:
            self._heading_for_socket = False  # the cable slipped off: wind it again
        speed = 1.0
        if not self._heading_for_socket:
            offset = tip[:2] - post[:2]
            angle = np.arctan2(offset[1], offset[0]) + np.deg2rad(s.route_step_deg)
            target_tip = np.array([*(post[:2] + s.route_radius_m * np.array(
                [np.cos(angle), np.sin(angle)])), s.route_height_m])
            if tip[2] < s.route_height_m - 0.005 and task.tip_in_socket_frame(physics)[2] > -0.01:
                target_tip = tip + np.array([0.0, 0.0, 0.03])  # out of the socket first
        else:
            entrance, entrance_rot = task.goal_pose(physics)
            entrance = entrance + entrance_rot @ self.aim_offset_m
            angle = float(np.linalg.norm(geometry.matrix_to_rotvec(target_rot @ tcp_rot.T)))
            depth, speed = socket_approach(self.tip_from_aim(), angle, s,
                                           task.settings.success_depth_m)
            target_tip = entrance + entrance_rot @ np.array([0.0, 0.0, depth])
        target_tcp = target_tip - target_rot @ tcp_rot.T @ (tip - tcp_pos)
        limits = task.controller.settings
        translation = s.gain * (target_tcp - tcp_pos) / limits.max_translation_m
        rotation = s.gain * geometry.matrix_to_rotvec(target_rot @ tcp_rot.T) \
            / limits.max_rotation_rad
        return np.concatenate([_limit(translation, speed), _limit(rotation, 1.0)])


def socket_approach(local: np.ndarray, angle: float, s: CableExpertSettings,
                    success_depth_m: float) -> tuple[float, float]:
    """The cable expert's last phase: the target depth of the plug's tip along the socket's
    axis (negative: above the entrance) and the speed limit, from the tip's position
    ``local`` relative to the aimed entrance and the plug's angle to the socket's axis.

    Aligned, or in the corridor that the chamfer captures (3 mm) anywhere below the hover
    height: push in. On the rim and off the corridor: back out to the hover height. Far off:
    come across, no lower than it is (clear of the rim). Near but off the corridor: hold the
    height (at most the hover height) and centre, as a person pauses to realign."""
    lateral = float(np.hypot(local[0], local[1]))
    aligned = lateral < s.lateral_tol_m and angle < s.angle_tol_rad
    corridor = lateral < 2 * s.lateral_tol_m
    if local[2] > -0.001 and not (aligned or corridor):
        return -s.hover_m, 1.0
    if aligned or (local[2] > -s.hover_m - 0.002 and corridor):
        return success_depth_m + s.insert_overshoot_m, s.insert_speed
    if lateral > 0.004 or angle > 4 * s.angle_tol_rad:
        return -max(s.hover_m, -float(local[2])), 1.0
    return max(float(local[2]), -s.hover_m), 1.0


def _limit(vector: np.ndarray, bound: float) -> np.ndarray:
    """Scales ``vector`` down (keeping its direction) so no component exceeds ``bound``."""
    peak = float(np.max(np.abs(vector)))
    return vector if peak <= bound else vector * (bound / peak)


def make_expert(env):
    """The scripted expert for the task of ``env``."""
    if isinstance(env.task, PegInHole):
        return PegInHoleExpert(env)
    if isinstance(env.task, VentInsertion):
        return VentExpert(env)
    if isinstance(env.task, CableRouting):
        return CableExpert(env)
    raise TypeError(f"no scripted expert for task {type(env.task).__name__}")
