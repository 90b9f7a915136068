"""Cable routing and insertion: wind a grasped cable around a post, then plug its end in.

The cable is a 1-D ``flexcomp`` (MuJoCo 4 removed ``<composite>`` and the cable
plugin): a chain of vertices held at fixed spacing by edge equality constraints, pinned at
one end to a clamp on the table, its other end joined (a ``connect`` equality) to a
right-angle plug that the gripper holds. It has no bending stiffness: flex elasticity in
1-D adds a hinge body per edge, needs the ``discrete`` integrator and runs at 0.43x the
speed of the cable as it ships (``benchmarks/cable_physics.py`` measures the variants), and
a limp cable routes the way a real one does around a post. Without elasticity the task runs
``implicitfast`` at 10.2 ms physics steps, under which the arm's impedance is stable; with
``discrete`` at that step it is not (the same benchmark: jams at the force limit).

The task, seen from above: the clamp is south-west of a vertical post, the socket north-west
of it. Routed means the cable winds around the post counter-clockwise, from the clamp past
the post's south, east and north sides, by at least ``routed_deg``; then the plug goes down
into the socket.

- success: the plug's tip ``success_depth_m`` into the socket with the cable routed;
- failure (``FailureReason.TASK``): the plug inserted with the cable not routed (the cable
  on the wrong side of the post);
- the time limit and the jam force, as for every task.

Randomisation ("Robot System and Tasks"): where the gripper holds the cable's end (the plug's
offset along its axis), the initial gripper pose (position and yaw), and the post's and the
socket's placement (ours; the paper names only the first two), within ±5 mm, as
fixtures on a bench are placed.

State observations (world frame, metres / radians / newtons):

- ``ur5/joint_pos``, ``ur5/joint_vel``, ``tcp_pose``, ``wrench``: as for every task.
- ``target_pos`` (3): the socket's entrance relative to the TCP (a fixed camera's estimate,
  per-episode error of std ``target_noise_m``).
- ``plug_grasp_estimate`` (1): the plug's offset along its axis in the fingers (wrist-camera
  estimate, error std ``grasp_noise_m``).
- ``cable_keypoints`` (12): four points along the cable relative to the TCP, as a camera's
  cable tracker gives them (per-step noise of std ``keypoint_noise_m``).
- ``socket_in_view`` (4): the socket's entrance relative to the plug's tip, and 1, while the
  wrist cameras see it (within ``WRIST_VIEW_M`` laterally, at most ``WRIST_VIEW_HEIGHT_M``
  above; per-step error of std ``wrist_view_noise_m``); zeros elsewhere. ``target_pos``
  spans the whole route, so ACT, normalising it by its spread over the demos, barely reads
  its last centimetre; this feature's spread is millimetres.
- ``obstacle_pos`` (3), ``cable_3cam`` only: the post relative to the TCP, which the third
  (side) camera sees. In ``cable_2cam`` the post's place is not observed: the policy finds
  it by touch or routes with margin.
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

CENTRE = np.array([-0.49, -0.11, 0.0])  # the post's nominal place, below the home pose
HOME_QPOS = np.array([0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0])
NOMINAL_TCP_ROTATION = TOOL_DOWN_ROTATION
CLAMP_OFFSET = np.array([-0.08, -0.10, 0.0])  # cable's fixed end, from the nominal post
SOCKET_OFFSET = np.array([-0.10, 0.07, 0.0])  # socket's nominal place, from the post
POST_RADIUS_M = 0.02
POST_HEIGHT_M = 0.08
CABLE_LENGTH_M = 0.42
CABLE_VERTICES = 22
CABLE_RADIUS_M = 0.004
CABLE_MASS_KG = 0.03
CABLE_DAMPING = 0.02  # N s/m on each vertex slide: flexcomp has no joint damping
PLUG_HALF_WIDTH_M = 0.006  # 12 mm square plug
PLUG_TIP_M = 0.030  # tip this far below the grasp point (the plug's +z points at its tip)
PLUG_TOP_M = -0.008
CABLE_EXIT = np.array([PLUG_HALF_WIDTH_M + CABLE_RADIUS_M, 0.0, 0.012])  # plug frame
SOCKET_CLEARANCE_M = 0.001
SOCKET_CHAMFER_M = 0.002
SOCKET_DEPTH_M = 0.025
SOCKET_HEIGHT_M = 0.04
SOCKET_HALF_SIZE_M = 0.025
KEYPOINTS = np.linspace(0, CABLE_VERTICES - 1, 6).round().astype(int)[1:-1]
CABLE_SUBSTEPS = 14  # 14 x 10.2 ms per control step: half the peg's, see CableRouting
WRIST_VIEW_M = 0.04  # the wrist cameras see the socket with the plug's tip this close (laterally)
WRIST_VIEW_HEIGHT_M = 0.08  # ... and at most this high above its entrance
CABLE_BIT = 2  # contype/conaffinity bit: the cable touches the table, the post, the socket,
# but not the gripper or the plug (it leaves the plug beside the fingers)


@dataclasses.dataclass(frozen=True)
class CableSettings:
    """What the cable tasks randomise and how they judge an episode."""

    observe_obstacle: bool  # cable_3cam: the side camera sees the post
    max_grasp_offset_m: float = 0.005  # plug offset along its axis in the fingers
    max_gripper_yaw_deg: float = 15.0
    start_offset_low: tuple[float, float, float] = (-0.05, -0.13, 0.08)
    start_offset_high: tuple[float, float, float] = (0.01, -0.08, 0.11)  # TCP - post base
    # post and socket, each axis. The paper randomises only the grasp and the gripper pose;
    # at +-15 mm ACT-20 reached 4-18% (docs/notes.md, calibrating the cable)
    max_placement_m: float = 0.005
    time_limit_s: float = 30.0  # 210 steps; the expert takes ~5.6 s
    jam_force_n: float = 50.0
    jam_steps: int = 3
    routed_deg: float = 200.0  # winding of the cable around the post, counter-clockwise
    success_depth_m: float = 0.012
    target_noise_m: float = 0.0005
    grasp_noise_m: float = 0.0005
    keypoint_noise_m: float = 0.003
    wrist_view_noise_m: float = 0.0005  # per-step error of the wrist cameras' socket estimate
    controller: ControllerSettings = ControllerSettings()

    def __post_init__(self) -> None:
        check_settings(self, ("max_grasp_offset_m", "max_gripper_yaw_deg", "max_placement_m",
                              "target_noise_m", "grasp_noise_m", "keypoint_noise_m",
                              "wrist_view_noise_m"))
        if not 0 < self.success_depth_m < SOCKET_DEPTH_M:
            raise ValueError(f"success_depth_m must be in (0, {SOCKET_DEPTH_M}), got "
                             f"{self.success_depth_m}")
        if not 0 < self.routed_deg < 360:
            raise ValueError(f"routed_deg must be in (0, 360), got {self.routed_deg}")


@dataclasses.dataclass(frozen=True)
class CableConfig:
    """One initial configuration; evaluation replays a fixed list of these."""

    grasp_offset_m: float  # plug offset along its axis (toward its tip) in the fingers
    gripper_yaw_rad: float
    tcp_offset: tuple[float, float, float]  # TCP start minus the nominal post base, m
    post_offset: tuple[float, float]  # post minus its nominal place, m
    socket_offset: tuple[float, float]  # socket minus its nominal place, m
    target_error: tuple[float, float, float]
    grasp_error_m: float


class Plug(composer.Entity):
    """A right-angle cable plug. Its frame is the grasp point; +z points at its tip."""

    def _build(self, name: str = "plug") -> None:
        self._mjcf_root = mjcf.RootElement(model=name)
        self._body = self._mjcf_root.worldbody.add("body", name="plug")
        self._body.gravcomp = 1.0
        half = (PLUG_TIP_M - PLUG_TOP_M) / 2
        self._body.add("geom", name="plug", type="box",
                       size=(PLUG_HALF_WIDTH_M, PLUG_HALF_WIDTH_M, half),
                       pos=(0, 0, PLUG_TOP_M + half), mass=0.02, rgba=(0.15, 0.6, 0.25, 1),
                       friction=PART_FRICTION, contype=1, conaffinity=1, condim=3, group=2)
        self._tip = self._body.add("site", name="tip", pos=(0, 0, PLUG_TIP_M), size=(0.002,),
                                   rgba=(1, 0, 0, 1))

    @property
    def mjcf_model(self) -> mjcf.RootElement:
        return self._mjcf_root

    @property
    def body(self) -> mjcf.Element:
        return self._body

    @property
    def tip_site(self) -> mjcf.Element:
        return self._tip


class CableRouting(InsertionTask):
    """The cable tasks; see the module docstring."""

    approach_via_point = False  # the route is the task: no detour to the socket first

    def __init__(self, settings: CableSettings) -> None:
        super().__init__(time_limit_s=settings.time_limit_s, jam_force_n=settings.jam_force_n,
                         jam_steps=settings.jam_steps, controller=settings.controller)
        self.settings = settings
        # The cable's 63 degrees of freedom and its contacts cost most of the step: run half
        # as many physics steps as the peg (benchmarks/cable_physics.py).
        control_timestep = self.control_timestep
        self.set_timesteps(control_timestep=control_timestep,
                           physics_timestep=control_timestep / CABLE_SUBSTEPS)
        root = self._arena.mjcf_model
        # implicitfast: the arm's damping integrated implicitly, stable at 10.2 ms. (Flex
        # elasticity would need "discrete"; this cable has none, see the module docstring.)
        root.option.integrator = "implicitfast"
        self._arena.table.conaffinity = 1 | CABLE_BIT
        self._plug = Plug()
        self._plug_frame = self.arm.attach(self._plug, self.arm.grasp_site)
        obstacle = dict(friction=(0.5, 0.005, 0.0001), contype=1 | CABLE_BIT,
                        conaffinity=1 | CABLE_BIT, condim=3, group=2)
        self._post_body = root.worldbody.add("body", name="post", pos=CENTRE)
        self._post = self._post_body.add(
            "geom", name="post", type="cylinder", size=(POST_RADIUS_M, POST_HEIGHT_M / 2),
            pos=(0, 0, POST_HEIGHT_M / 2), rgba=(0.8, 0.3, 0.2, 1), **obstacle)
        self._socket_body = root.worldbody.add("body", name="socket",
                                               pos=CENTRE + SOCKET_OFFSET + [0, 0, SOCKET_HEIGHT_M])
        half = PLUG_HALF_WIDTH_M + SOCKET_CLEARANCE_M
        for spec in opening_walls((half, half), depth=SOCKET_DEPTH_M, chamfer=SOCKET_CHAMFER_M,
                                  outer=(SOCKET_HALF_SIZE_M, SOCKET_HALF_SIZE_M),
                                  floor_bottom=-SOCKET_HEIGHT_M):
            self._socket_body.add("geom", type="box", rgba=(0.35, 0.35, 0.4, 1), **obstacle,
                                  **spec)
        self._entrance = self._socket_body.add(
            "site", name="entrance", size=(0.003,), rgba=(0, 0, 1, 1),
            xyaxes=(*NOMINAL_TCP_ROTATION[:, 0], *NOMINAL_TCP_ROTATION[:, 1]))
        clamp = CENTRE + CLAMP_OFFSET + [0, 0, CABLE_RADIUS_M + 0.001]
        root.worldbody.add("geom", name="clamp", type="box", size=(0.012, 0.012, 0.008),
                           pos=clamp + [0, 0, -CABLE_RADIUS_M - 0.001 + 0.008],
                           rgba=(0.2, 0.2, 0.2, 1), contype=0, conaffinity=0, group=1)
        spacing = CABLE_LENGTH_M / (CABLE_VERTICES - 1)
        # Laid out along +x from the clamp; every reset lays it on a slack curve instead.
        cable = root.worldbody.add(
            "flexcomp", name="cable", type="grid", dim=1, count=(CABLE_VERTICES, 1, 1),
            spacing=(spacing, spacing, spacing), radius=CABLE_RADIUS_M, mass=CABLE_MASS_KG,
            pos=clamp + [CABLE_LENGTH_M / 2, 0, 0], rgba=(0.1, 0.1, 0.12, 1))
        cable.edge.equality = "true"
        contact = cable.contact
        contact.condim, contact.contype, contact.conaffinity = 3, CABLE_BIT, CABLE_BIT
        contact.selfcollide, contact.friction = "none", (0.6, 0.005, 0.0001)
        cable.add("pin", id=[0])  # the clamped end
        # The plug end: connect the last vertex to the plug's cable exit.
        root.equality.add("connect", name="plug_end", body1=f"cable_{CABLE_VERTICES - 1}",
                          body2=self._plug.body, anchor=(0, 0, 0))
        if settings.observe_obstacle:  # the paper's third camera, with a global view
            self._side_camera = root.worldbody.add(
                "camera", name="side", pos=CENTRE + [-0.02, -0.50, 0.42],
                xyaxes=(1, 0, 0, 0, 0.64, 0.77), fovy=50)

    @property
    def physics_substeps(self) -> int:
        return CABLE_SUBSTEPS

    def _task_cameras(self) -> dict:
        return {"side": self._side_camera} if self.settings.observe_obstacle else {}

    def sample_initial_config(self, random_state: np.random.RandomState) -> CableConfig:
        s = self.settings
        yaw = np.deg2rad(s.max_gripper_yaw_deg)
        return CableConfig(
            grasp_offset_m=float(random_state.uniform(-s.max_grasp_offset_m,
                                                      s.max_grasp_offset_m)),
            gripper_yaw_rad=float(random_state.uniform(-yaw, yaw)),
            tcp_offset=tuple(float(v) for v in random_state.uniform(s.start_offset_low,
                                                                    s.start_offset_high)),
            post_offset=tuple(float(v) for v in random_state.uniform(
                -s.max_placement_m, s.max_placement_m, 2)),
            socket_offset=tuple(float(v) for v in random_state.uniform(
                -s.max_placement_m, s.max_placement_m, 2)),
            target_error=tuple(float(v) for v in random_state.normal(0.0, s.target_noise_m, 3)),
            grasp_error_m=float(random_state.normal(0.0, s.grasp_noise_m)),
        )

    def _controller_bounds(self, physics):
        low = CENTRE + np.array([-0.20, -0.20, 0.035])
        high = CENTRE + np.array([0.15, 0.15, 0.25])
        return low, high, NOMINAL_TCP_ROTATION

    def after_compile(self, physics, random_state) -> None:
        model = physics.model.ptr
        flex = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_FLEX, "cable")
        self._vertex_adr = int(model.flex_vertadr[flex])
        bodies = model.flex_vertbodyid[self._vertex_adr:self._vertex_adr + CABLE_VERTICES]
        free = bodies[1:]  # the pinned clamp vertex belongs to the world body
        if (bodies[0] != 0) or (free == 0).any():
            raise RuntimeError("expected the cable pinned at vertex 0 only")
        self._vertex_bodies = free
        self._vertex_qpos = np.concatenate([
            model.jnt_qposadr[model.body_jntadr[b]] + np.arange(3) for b in free])
        self._vertex_dofs = np.concatenate([
            model.jnt_dofadr[model.body_jntadr[b]] + np.arange(3) for b in free])
        model.dof_damping[self._vertex_dofs] = CABLE_DAMPING
        self._cable_layout = model.body_pos[self._vertex_bodies].copy()  # where qpos is 0
        mujoco.mj_kinematics(model, physics.data.ptr)
        self._clamp = physics.data.ptr.flexvert_xpos[self._vertex_adr].copy()
        self._plug_end = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_EQUALITY, "plug_end")
        model.eq_data[self._plug_end, 0:3] = 0.0  # anchor on the vertex body ...
        model.eq_data[self._plug_end, 3:6] = CABLE_EXIT  # ... and on the plug (connect anchors are computed at qpos0)
        self._frame_pos = physics.bind(self._plug_frame).pos.copy()
        self._post_id = int(physics.bind(self._post_body).element_id)
        self._socket_id = int(physics.bind(self._socket_body).element_id)
        self._tip_site_id = int(physics.bind(self._plug.tip_site).element_id)
        self._entrance_site_id = int(physics.bind(self._entrance).element_id)
        self._plug_body_id = int(physics.bind(self._plug.body).element_id)
        super().after_compile(physics, random_state)

    def _initialize_object(self, physics, config: CableConfig, random_state) -> None:
        model, data = physics.model.ptr, physics.data.ptr
        model.body_pos[self._post_id] = CENTRE + [*config.post_offset, 0.0]
        model.body_pos[self._socket_id] = (CENTRE + SOCKET_OFFSET
                                           + [*config.socket_offset, SOCKET_HEIGHT_M])
        physics.bind(self._plug_frame).pos = self._frame_pos + [0, 0, config.grasp_offset_m]
        rotation = geometry.axis_rotation(2, config.gripper_yaw_rad) @ NOMINAL_TCP_ROTATION
        self.set_arm_pose(physics, CENTRE + np.array(config.tcp_offset), rotation, HOME_QPOS)
        mujoco.mj_kinematics(model, data)
        # Lay the cable on the table: a slack curve from the clamp to below the plug, then up.
        plug_rot = data.xmat[self._plug_body_id].reshape(3, 3)
        end = data.xpos[self._plug_body_id] + plug_rot @ CABLE_EXIT
        points = _slack_curve(self._clamp, end, CABLE_LENGTH_M, CABLE_VERTICES,
                              CABLE_RADIUS_M + 0.0005, away_from=model.body_pos[self._post_id])
        data.qpos[self._vertex_qpos] = (points[1:] - self._cable_layout).reshape(-1)
        data.qvel[self._vertex_dofs] = 0.0

    def _reset_episode_state(self) -> None:
        super()._reset_episode_state()
        self.failure_detail = ""
        self._keypoint_noise = np.zeros(12)
        self._view_noise = np.zeros(3)

    def tip_in_socket_frame(self, physics) -> np.ndarray:
        """The plug's tip relative to the socket entrance (x, y lateral; z depth)."""
        data = physics.data.ptr
        rotation = data.site_xmat[self._entrance_site_id].reshape(3, 3)
        return rotation.T @ (data.site_xpos[self._tip_site_id]
                             - data.site_xpos[self._entrance_site_id])

    def cable_points(self, physics) -> np.ndarray:
        """``[CABLE_VERTICES, 3]``: the cable's vertices, clamp first (world, m)."""
        adr = self._vertex_adr
        return physics.data.ptr.flexvert_xpos[adr:adr + CABLE_VERTICES].copy()

    def post_position(self, physics) -> np.ndarray:
        return physics.data.ptr.xpos[self._post_id].copy()

    def winding_deg(self, physics) -> float:
        """How far the cable winds around the post, counter-clockwise seen from above:
        the angle its vertices sweep about the post's axis, clamp to plug, in degrees."""
        return winding_deg(self.cable_points(physics)[:, :2], self.post_position(physics)[:2])

    def routed(self, physics) -> bool:
        return self.winding_deg(physics) >= self.settings.routed_deg

    def inserted(self, physics) -> bool:
        tip = self.tip_in_socket_frame(physics)
        inside = np.all(np.abs(tip[:2]) < PLUG_HALF_WIDTH_M + SOCKET_CLEARANCE_M + 0.001)
        return bool(inside and tip[2] >= self.settings.success_depth_m)

    def tool_point(self, physics) -> np.ndarray:
        return physics.data.ptr.site_xpos[self._tip_site_id].copy()

    def goal_pose(self, physics) -> tuple[np.ndarray, np.ndarray]:
        data = physics.data.ptr
        return (data.site_xpos[self._entrance_site_id].copy(),
                data.site_xmat[self._entrance_site_id].reshape(3, 3).copy())

    def _check_success(self, physics) -> bool:
        return self.inserted(physics) and self.routed(physics)

    def _check_task_failure(self, physics) -> bool:
        if self.inserted(physics):  # and not routed: success is checked first
            self.failure_detail = "wrong side"
            return True
        return False

    def _task_observables(self) -> dict:
        observables = {
            "target_pos": observable.Generic(self._observe_target),
            "plug_grasp_estimate": observable.Generic(
                lambda physics: np.array([self.initial_config.grasp_offset_m
                                          + self.initial_config.grasp_error_m])),
            "cable_keypoints": observable.Generic(self._observe_keypoints),
            "socket_in_view": observable.Generic(self._observe_socket_in_view),
        }
        if self.settings.observe_obstacle:
            observables["obstacle_pos"] = observable.Generic(
                lambda physics: self.post_position(physics) - self.tcp_pose(physics)[0])
        return observables

    def before_step(self, physics, action, random_state) -> None:
        super().before_step(physics, action, random_state)
        # the tracker's error for the observation after this step, from the task's stream
        self._keypoint_noise = random_state.normal(0.0, self.settings.keypoint_noise_m, 12)
        self._view_noise = random_state.normal(0.0, self.settings.wrist_view_noise_m, 3)

    def _observe_socket_in_view(self, physics) -> np.ndarray:
        # the entrance relative to the plug's tip, and 1, while the wrist cameras see it
        offset = self.goal_pose(physics)[0] - self.tool_point(physics)
        visible = (np.hypot(offset[0], offset[1]) < WRIST_VIEW_M
                   and -offset[2] < WRIST_VIEW_HEIGHT_M)
        if not visible:
            return np.zeros(4)
        return np.concatenate([offset + self._view_noise, [1.0]])

    def _observe_keypoints(self, physics) -> np.ndarray:
        # four inner points: the clamp is fixed and the last vertex is at the plug
        points = self.cable_points(physics)[KEYPOINTS]
        return (points - self.tcp_pose(physics)[0]).reshape(-1) + self._keypoint_noise


def winding_deg(points: np.ndarray, centre: np.ndarray) -> float:
    """The angle a polyline ``points`` (``[n, 2]``) sweeps about ``centre``, first point to
    last, counter-clockwise positive, in degrees (each segment's share taken in (-180, 180])."""
    relative = np.asarray(points)[:, :2] - np.asarray(centre)[:2]
    steps = np.diff(np.arctan2(relative[:, 1], relative[:, 0]))
    return float(np.degrees(((steps + np.pi) % (2 * np.pi) - np.pi).sum()))


def _slack_curve(start: np.ndarray, end: np.ndarray, length: float, n: int,
                 height: float, away_from: np.ndarray) -> np.ndarray:
    """``n`` points from ``start`` to ``end``, each exactly ``length / (n - 1)`` from the
    next (the edge constraints' rest length, so the first physics step has nothing to
    correct): along the table (at ``height``), bowed sideways (to the side away from the
    point ``away_from``) to take up the slack, then up to ``end``."""
    spacing = length / (n - 1)
    below_end = np.array([end[0], end[1], height])
    chord = below_end[:2] - start[:2]
    span = max(float(np.linalg.norm(chord)), 1e-6)
    side = np.array([-chord[1], chord[0]]) / span
    if side @ (away_from[:2] - (start[:2] + below_end[:2]) / 2) > 0:
        side = -side
    t = np.linspace(0.0, 1.0, 200)

    def walk(amplitude: float) -> tuple[np.ndarray, float]:
        """Steps of ``spacing`` along the path; returns the points and how far past
        ``end`` the last one would have to go (negative: it falls short)."""
        xy = start[:2] + np.outer(t, chord) + np.outer(amplitude * np.sin(np.pi * t), side)
        path = np.vstack([np.column_stack([xy, np.full(len(t), height)]), end])
        points = [path[0]]
        k = 1
        for _ in range(n - 1):
            # the first path point at least ``spacing`` from the last point placed
            far = np.nonzero(np.linalg.norm(path[k:] - points[-1], axis=1) >= spacing)[0]
            if len(far) == 0:  # ran off the end of the path: carry on straight
                step = path[-1] - points[-1]
                points.append(points[-1] + spacing * step / max(np.linalg.norm(step), 1e-12))
                k = len(path)
                continue
            k += int(far[0])
            a, b = path[k - 1], path[k]
            # the point on segment a-b at distance ``spacing`` from the last point
            d, f = b - a, a - points[-1]
            qa, qb, qc = d @ d, 2 * f @ d, f @ f - spacing ** 2
            u = (-qb + np.sqrt(max(qb * qb - 4 * qa * qc, 0.0))) / (2 * qa)
            points.append(a + u * d)
        points = np.array(points)
        along = float((points[-1] - end) @ (end - points[-2]))
        return points, along

    low, high = 0.0, length  # bisect the bow so that the last point lands on ``end``
    for _ in range(30):  # to 0.4 nm
        mid = (low + high) / 2
        if walk(mid)[1] > 0:  # overshoots: bow more to use up the length
            low = mid
        else:
            high = mid
    points = walk(low)[0]
    points[-1] = end  # within the bisection's tolerance of it
    return points


def cable_2cam(**overrides) -> CableRouting:
    """Route and insert; the post's place is not observed (two wrist cameras)."""
    return CableRouting(dataclasses.replace(CableSettings(observe_obstacle=False), **overrides))


def cable_3cam(**overrides) -> CableRouting:
    """Route and insert; a side camera sees the post (its place is observed)."""
    return CableRouting(dataclasses.replace(CableSettings(observe_obstacle=True), **overrides))
