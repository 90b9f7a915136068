"""Vent insertion: seat a grasped lid in a vent opening, edge A first, then edge B.

The paper's vent lid hooks in on one edge and clips in on the other: edge A must go in
first. Here the lid is a plate on a handle, and the vent a panel with a rectangular
through-opening (a small chamfer on its rim) over an empty housing. The clips are not
simulated; the order rule stands for them:

- an edge is *in* when both of its bottom corners are inside the opening's outline and at
  least ``edge_in_depth_m`` below the panel's top face;
- success: both edges in, A's current stay in the opening having begun at an earlier step
  than B's, and the lid not pushed through;
- failure (``FailureReason.TASK``): B goes in while A has not been in for at least one
  step (B first, or both at once: a lid pushed in flat), or a bottom corner goes more than
  ``through_margin_m`` below the panel (the lid pushed through the vent);
- the time limit and the jam force, as for every task.

Randomisation ("Robot System and Tasks"): the lid's grasp (where along its length the
gripper holds the handle, and the handle's tilt in the fingers about the fingertip line) and
the initial gripper pose (position, and yaw about the vertical).

State observations (world frame, metres / radians / newtons):

- ``ur5/joint_pos``, ``ur5/joint_vel``, ``tcp_pose``, ``wrench``: as for peg-in-hole.
- ``target_pos`` (3): the opening's centre relative to the TCP, from a fixed camera's pose
  estimate (per-episode error of std ``target_noise_m``). The vent's orientation is fixed
  in the cell and known.
- ``lid_grasp_estimate`` (2): the grasp offset along the lid (m) and the in-hand tilt (rad),
  as a wrist-camera estimate gives them (per-episode errors of std ``grasp_noise_m`` and
  ``tilt_estimate_noise_deg``). The true in-hand pose is not observed.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
from dm_control import composer, mjcf
from dm_control.composer.observation import observable

from . import geometry
from .base import InsertionTask, check_settings
from .controller import ControllerSettings
from .props import PART_FRICTION, opening_walls
from .ur5 import TOOL_DOWN_ROTATION

VENT_POSITION = np.array([-0.49, -0.11, 0.0])  # housing on the table, below the home pose
HOME_QPOS = np.array([0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0])
NOMINAL_TCP_ROTATION = TOOL_DOWN_ROTATION  # the opening's sides are parallel to the TCP x/y
LID_TILT_AXIS = 1  # the gripper's y axis: the fingertip line, where a pinched handle pivots

LID_HALF_LENGTH_M = 0.040  # along the lid's x: edge A at +x, edge B at -x
LID_HALF_WIDTH_M = 0.025
LID_THICKNESS_M = 0.004
HANDLE_HALF_WIDTH_M = 0.008
HANDLE_TOP_M = -0.010  # handle from 10 mm inside the fingers ...
PLATE_TOP_M = 0.026  # ... down to the plate; the lid frame is the grasp point, +z down
LID_MASS_KG = 0.06
VENT_CLEARANCE_M = 0.001  # per side
VENT_CHAMFER_M = 0.002
PANEL_THICKNESS_M = 0.012
PANEL_HALF_SIZE_M = (0.075, 0.060)
PANEL_TOP_M = 0.060  # height of the panel's top face above the table
HOUSING_WALL_M = 0.008


@dataclasses.dataclass(frozen=True)
class VentSettings:
    """What the vent task randomises and how it judges an episode."""

    max_grasp_offset_m: float = 0.008  # grasp point along the lid, from its centre
    # Handle tilt in the fingers: the peg's easy range. At 8 deg ACT-20 reached 72% (60-80)
    # against the paper's 44%; at 15 it reaches 52% (44-64) (docs/results.md, the ACT base policies).
    max_lid_tilt_deg: float = 15.0
    max_gripper_yaw_deg: float = 15.0  # initial TCP yaw about the vertical
    start_offset_low: tuple[float, float, float] = (-0.04, -0.04, 0.08)
    start_offset_high: tuple[float, float, float] = (0.04, 0.04, 0.12)  # TCP - opening, m
    time_limit_s: float = 15.0  # 105 steps; the expert takes ~3.9 s
    jam_force_n: float = 50.0
    jam_steps: int = 3
    edge_in_depth_m: float = 0.004  # an edge's bottom corners this far below the top face
    through_margin_m: float = 0.004  # a corner this far below the panel: pushed through
    target_noise_m: float = 0.0005
    grasp_noise_m: float = 0.0005
    tilt_estimate_noise_deg: float = 1.0
    controller: ControllerSettings = ControllerSettings()

    def __post_init__(self) -> None:
        check_settings(self, ("max_grasp_offset_m", "max_lid_tilt_deg", "max_gripper_yaw_deg",
                              "target_noise_m", "grasp_noise_m", "tilt_estimate_noise_deg"))
        if not 0 < self.edge_in_depth_m < PANEL_THICKNESS_M:
            raise ValueError(f"edge_in_depth_m must be in (0, {PANEL_THICKNESS_M}), got "
                             f"{self.edge_in_depth_m}")


@dataclasses.dataclass(frozen=True)
class VentConfig:
    """One initial configuration; evaluation replays a fixed list of these."""

    grasp_offset_m: float  # lid centre minus grasp point, along the lid's x
    lid_tilt_rad: float  # in-hand tilt about the gripper's y axis
    gripper_yaw_rad: float  # TCP yaw about the vertical
    tcp_offset: tuple[float, float, float]  # TCP start minus opening centre, world, m
    target_error: tuple[float, float, float]  # perception error of ``target_pos``, m
    grasp_error_m: float  # perception error of the grasp offset
    tilt_estimate_error_rad: float  # perception error of the in-hand tilt


class Lid(composer.Entity):
    """A plate on a handle. Its frame is the grasp point: +z down the handle to the plate,
    +x toward edge A."""

    def _build(self, name: str = "lid") -> None:
        self._mjcf_root = mjcf.RootElement(model=name)
        self._body = self._mjcf_root.worldbody.add("body", name="lid")
        self._body.gravcomp = 1.0
        common = dict(friction=PART_FRICTION, contype=1, conaffinity=1, condim=3, group=2)
        handle_half = (PLATE_TOP_M - HANDLE_TOP_M) / 2
        self._body.add("geom", name="handle", type="box",
                       size=(HANDLE_HALF_WIDTH_M, HANDLE_HALF_WIDTH_M, handle_half),
                       pos=(0, 0, HANDLE_TOP_M + handle_half), mass=0.3 * LID_MASS_KG,
                       rgba=(0.3, 0.3, 0.35, 1), **common)
        self._plate = self._body.add(
            "geom", name="plate", type="box",
            size=(LID_HALF_LENGTH_M, LID_HALF_WIDTH_M, LID_THICKNESS_M / 2),
            pos=(0, 0, PLATE_TOP_M + LID_THICKNESS_M / 2), mass=0.7 * LID_MASS_KG,
            rgba=(0.2, 0.55, 0.8, 1), **common)
        bottom = PLATE_TOP_M + LID_THICKNESS_M
        self._corners = {}
        for edge, x in (("a", LID_HALF_LENGTH_M), ("b", -LID_HALF_LENGTH_M)):
            # edge A's marker is red, B's is yellow: the order is visible in the renders
            self._body.add("site", name=f"edge_{edge}", pos=(x, 0, bottom), size=(0.003,),
                           rgba=(0.9, 0.1, 0.1, 1) if edge == "a" else (0.9, 0.8, 0.1, 1))
            self._corners[edge] = [
                self._body.add("site", name=f"edge_{edge}_{k}", pos=(x, y, bottom),
                               size=(0.001,), rgba=(0, 0, 0, 0))
                for k, y in enumerate((LID_HALF_WIDTH_M, -LID_HALF_WIDTH_M))]

    @property
    def mjcf_model(self) -> mjcf.RootElement:
        return self._mjcf_root

    @property
    def body(self) -> mjcf.Element:
        return self._body

    def corner_sites(self, edge: str) -> list[mjcf.Element]:
        return self._corners[edge]


class VentHousing(composer.Entity):
    """A panel with a chamfered rectangular through-opening over an empty housing.
    ``opening`` is a site at the opening's centre on the top face: +z points into the vent,
    +x toward the side where edge A goes."""

    def _build(self, name: str = "vent") -> None:
        self._mjcf_root = mjcf.RootElement(model=name)
        body = self._mjcf_root.worldbody.add("body", name="panel", pos=(0, 0, PANEL_TOP_M))
        half = (LID_HALF_LENGTH_M + VENT_CLEARANCE_M, LID_HALF_WIDTH_M + VENT_CLEARANCE_M)
        # The panel's x/y are the world's; the opening's long side (the lid's x) runs along
        # the world y, as the TCP's x does at the nominal pose.
        walls = opening_walls((half[1], half[0]), depth=PANEL_THICKNESS_M,
                              chamfer=VENT_CHAMFER_M, outer=PANEL_HALF_SIZE_M[::-1])
        common = dict(type="box", friction=PART_FRICTION, contype=1, conaffinity=1, condim=3,
                      group=2, rgba=(0.75, 0.75, 0.7, 1))
        self._geoms = [body.add("geom", **common, **spec) for spec in walls]
        height = PANEL_TOP_M - PANEL_THICKNESS_M
        outer_x, outer_y = PANEL_HALF_SIZE_M[1], PANEL_HALF_SIZE_M[0]
        w = HOUSING_WALL_M / 2
        for k, (size, pos) in enumerate([
                ((w, outer_y, height / 2), (outer_x - w, 0, -PANEL_THICKNESS_M - height / 2)),
                ((w, outer_y, height / 2), (-outer_x + w, 0, -PANEL_THICKNESS_M - height / 2)),
                ((outer_x, w, height / 2), (0, outer_y - w, -PANEL_THICKNESS_M - height / 2)),
                ((outer_x, w, height / 2), (0, -outer_y + w, -PANEL_THICKNESS_M - height / 2))]):
            self._geoms.append(body.add("geom", name=f"housing_{k}", size=size, pos=pos,
                                        **{**common, "rgba": (0.5, 0.5, 0.55, 1)}))
        # +z into the vent; +x (edge A's side) along the world y, like the nominal TCP x.
        self._opening = body.add(
            "site", name="opening", pos=(0, 0, 0), size=(0.004,), rgba=(0, 0, 1, 1),
            xyaxes=(*NOMINAL_TCP_ROTATION[:, 0], *NOMINAL_TCP_ROTATION[:, 1]))
        self._body = body

    @property
    def mjcf_model(self) -> mjcf.RootElement:
        return self._mjcf_root

    @property
    def opening(self) -> mjcf.Element:
        return self._opening


OPENING_HALF_M = (LID_HALF_LENGTH_M + VENT_CLEARANCE_M, LID_HALF_WIDTH_M + VENT_CLEARANCE_M)


class VentInsertion(InsertionTask):
    """The vent task; see the module docstring for its rules and observations."""

    has_lenient_success = True  # a lid pushed through counts (``_lenient_task_failure``)

    def __init__(self, settings: VentSettings = VentSettings()) -> None:
        super().__init__(time_limit_s=settings.time_limit_s, jam_force_n=settings.jam_force_n,
                         jam_steps=settings.jam_steps, controller=settings.controller)
        self.settings = settings
        self._lid = Lid()
        self._lid_frame = self.arm.attach(self._lid, self.arm.grasp_site)
        self._vent = VentHousing()
        self._arena.attach(self._vent).pos = VENT_POSITION

    @property
    def lid(self) -> Lid:
        return self._lid

    def sample_initial_config(self, random_state: np.random.RandomState) -> VentConfig:
        s = self.settings
        tilt, yaw = np.deg2rad(s.max_lid_tilt_deg), np.deg2rad(s.max_gripper_yaw_deg)
        return VentConfig(
            grasp_offset_m=float(random_state.uniform(-s.max_grasp_offset_m,
                                                      s.max_grasp_offset_m)),
            lid_tilt_rad=float(random_state.uniform(-tilt, tilt)),
            gripper_yaw_rad=float(random_state.uniform(-yaw, yaw)),
            tcp_offset=tuple(float(v) for v in random_state.uniform(
                s.start_offset_low, s.start_offset_high)),
            target_error=tuple(float(v) for v in random_state.normal(0.0, s.target_noise_m, 3)),
            grasp_error_m=float(random_state.normal(0.0, s.grasp_noise_m)),
            tilt_estimate_error_rad=float(
                random_state.normal(0.0, np.deg2rad(s.tilt_estimate_noise_deg))),
        )

    def _controller_bounds(self, physics):
        opening = self.opening_pose(physics)[0]
        low = opening + np.array([-0.09, -0.09, -0.005])
        high = opening + np.array([0.09, 0.09, 0.20])
        return low, high, NOMINAL_TCP_ROTATION

    def _initialize_object(self, physics, config: VentConfig, random_state) -> None:
        frame = physics.bind(self._lid_frame)
        tilt = geometry.axis_rotation(LID_TILT_AXIS, config.lid_tilt_rad)
        frame.quat = geometry.matrix_to_quat(tilt)
        # the gripper holds the handle ``grasp_offset_m`` from the lid's centre
        frame.pos = self._frame_pos + tilt @ np.array([config.grasp_offset_m, 0.0, 0.0])
        opening = self.opening_pose(physics)[0]
        rotation = geometry.axis_rotation(2, config.gripper_yaw_rad) @ NOMINAL_TCP_ROTATION
        self.set_arm_pose(physics, opening + np.array(config.tcp_offset), rotation, HOME_QPOS)

    def _reset_episode_state(self) -> None:
        super()._reset_episode_state()
        self._edge_in_since = {"a": None, "b": None}
        self.failure_detail = ""


    def after_compile(self, physics, random_state) -> None:
        mujoco.mj_kinematics(physics.model.ptr, physics.data.ptr)
        site = physics.bind(self._vent.opening)  # the vent is fixed: read its pose once
        self._opening = (site.xpos.copy(), site.xmat.reshape(3, 3).copy())
        self._corner_ids = {edge: [int(physics.bind(s).element_id)
                                   for s in self._lid.corner_sites(edge)] for edge in "ab"}
        self._lid_body_id = int(physics.bind(self._lid.body).element_id)
        self._frame_pos = physics.bind(self._lid_frame).pos.copy()  # the grasp site's
        super().after_compile(physics, random_state)

    def opening_pose(self, physics) -> tuple[np.ndarray, np.ndarray]:
        """Opening centre on the top face and the vent frame (+z into the vent, +x toward
        edge A's side), world frame."""
        return self._opening

    def lid_pose(self, physics) -> tuple[np.ndarray, np.ndarray]:
        """Centre of the plate's bottom face and the lid frame (+z down, +x toward A)."""
        data = physics.data.ptr
        rotation = data.xmat[self._lid_body_id].reshape(3, 3).copy()
        corners = np.concatenate([data.site_xpos[self._corner_ids[e]] for e in "ab"])
        return corners.mean(axis=0), rotation

    def corners_in_vent_frame(self, physics, edge: str) -> np.ndarray:
        """``[2, 3]``: edge ``edge``'s bottom corners in the vent frame (z: depth below the
        top face, negative above it)."""
        opening, rotation = self.opening_pose(physics)
        points = physics.data.ptr.site_xpos[self._corner_ids[edge]]
        return (points - opening) @ rotation

    def lid_in_vent_frame(self, physics) -> tuple[np.ndarray, np.ndarray]:
        opening, rotation = self.opening_pose(physics)
        centre, lid_rotation = self.lid_pose(physics)
        return rotation.T @ (centre - opening), rotation.T @ lid_rotation

    def edge_in(self, physics, edge: str) -> bool:
        corners = self.corners_in_vent_frame(physics, edge)
        inside = np.all(np.abs(corners[:, :2]) < np.array(OPENING_HALF_M) + 0.0005)
        return bool(inside and np.all(corners[:, 2] >= self.settings.edge_in_depth_m))

    def tool_point(self, physics) -> np.ndarray:
        """The point the expert brings to the goal: the plate's bottom centre."""
        return self.lid_pose(physics)[0]

    def goal_pose(self, physics) -> tuple[np.ndarray, np.ndarray]:
        return self.opening_pose(physics)

    def after_step(self, physics, random_state) -> None:
        for edge in "ab":
            if not self.edge_in(physics, edge):
                self._edge_in_since[edge] = None
            elif self._edge_in_since[edge] is None:
                self._edge_in_since[edge] = self.steps  # the step count before this step
        super().after_step(physics, random_state)

    def _check_success(self, physics) -> bool:
        a, b = self._edge_in_since["a"], self._edge_in_since["b"]
        return a is not None and b is not None and a < b and not self._pushed_through(physics)

    def _pushed_through(self, physics) -> bool:
        depth = max(self.corners_in_vent_frame(physics, e)[:, 2].max() for e in "ab")
        return bool(depth > PANEL_THICKNESS_M + self.settings.through_margin_m)

    def _lenient_task_failure(self) -> bool:
        # The paper's footnote: HIL-SERL "reaches 100% if insertions in which the lid is
        # pushed through the opening without following the prescribed insertion sequence
        # are counted as successful". The other order failures leave the lid in the
        # opening's edge or flat in it, not through it: they still fail.
        return self.failure_detail == "pushed through"

    def _check_task_failure(self, physics) -> bool:
        a, b = self._edge_in_since["a"], self._edge_in_since["b"]
        if b is not None and (a is None or a >= b):
            self.failure_detail = "wrong order" if a is None else "pushed in flat"
            return True
        if self._pushed_through(physics):
            self.failure_detail = "pushed through"
            return True
        return False


    def _task_observables(self) -> dict:
        return {
            "target_pos": observable.Generic(self._observe_target),
            "lid_grasp_estimate": observable.Generic(self._observe_grasp),
        }


    def _observe_grasp(self, physics) -> np.ndarray:
        c = self.initial_config
        return np.array([c.grasp_offset_m + c.grasp_error_m,
                         c.lid_tilt_rad + c.tilt_estimate_error_rad])


def vent_insertion(**overrides) -> VentInsertion:
    """Lid grasp and initial gripper pose randomised; edge A in first, then edge B."""
    return VentInsertion(dataclasses.replace(VentSettings(), **overrides))
