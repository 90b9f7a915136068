"""A simulated operator that intervenes the way the paper's operators did.

The paper's rule: take over "when the current motion is likely to cause failure, damage, or
an unrecoverable departure from the intended task progression", and release "once the
system has returned to a recoverable state". Here that rule is explicit and parametrised:

- take over when any *danger* holds: the contact force approaches the jam threshold; the
  peg is at insertion depth but misaligned and still heading in; the tool leaves the task
  region; the task departs from its progression (``departure_m`` worse than the best it
  reached since the last release); or it has made no progress for ``stall_steps`` steps. A person reacts late:
  control changes hands ``reaction_delay_steps`` after the danger is first seen.
- while in control, send the scripted expert's action with human-like noise and a gain
  that varies from one intervention to the next.
- release after at least ``min_hold_steps``, once no danger holds and the task is clearly
  further along than it ever was before the intervention (its distance to completion at
  most ``release_fraction`` of the best it had reached); an insertion the operator has
  started is finished, not handed back mid-way.

The operator sees the scene (privileged simulator state, as a person watching the robot)
and the proposed action; it never reads the learner.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from . import geometry
from .experts import make_expert
from .cable import CableRouting
from .peg_in_hole import PegInHole
from .settings import check_finite_non_negative, setting
from .vent import LID_HALF_LENGTH_M, OPENING_HALF_M, PANEL_THICKNESS_M, VentInsertion


@dataclasses.dataclass(frozen=True)
class OperatorSettings:
    """The simulated operator's intervention rule: thresholds, reaction and hand (units in
    the names)."""

    force_warning_n: float = setting(
        25.0, "force at which a person sees the part strain (half the jam threshold)")
    near_height_m: float = setting(
        0.012, "tip this close above the entrance counts as at insertion depth")
    # What the chamfer and the compliance absorb. Driven straight in at full speed from
    # 12 mm above the entrance, the peg went in 4/4 times at <= 3 mm off axis for every
    # in-hand tilt up to 8 deg, and at most 1/4 times at 10 deg
    # (benchmarks/operator_tolerance.py); 6 deg keeps a margin to that edge.
    lateral_tol_m: float = setting(
        0.003, "lateral misalignment a person accepts at insertion depth")
    angle_tol_deg: float = setting(
        6.0, "tilt a person accepts at insertion depth (8 deg still went in 4/4 times)")
    region_radius_m: float = setting(0.06, "task region: tip within this of the hole axis")
    region_height_m: float = setting(
        0.11, "task region: tip at most this far above the entrance")
    departure_m: float = setting(
        0.015, "takeover when progress gets this much worse than its best since release")
    stall_steps: int = setting(10, "takeover after this many steps without progress "
                                   "(1.4 s at 7 Hz)")
    stall_progress_m: float = setting(
        0.005, "the progress measure must shrink this much to count as progress")
    release_fraction: float = setting(
        0.7, "release once progress is this fraction of its best so far")
    min_hold_steps: int = setting(3, "a takeover lasts at least this many steps")
    reaction_delay_steps: tuple[int, int] = setting(
        (1, 3), "reaction delay, drawn per takeover in [low, high] steps (0.14-0.43 s)")
    action_noise: float = setting(
        0.05, "std of the noise on the normalised expert action (0.5 mm)")
    gain_range: tuple[float, float] = setting(
        (0.7, 1.0), "per takeover, a gain in this range scales the expert action")
    order_margin_m: float = setting(
        0.003, "vent: edge B this close above the top face, over the opening, while A is "
               "not in, is about to go in first")
    through_margin_m: float = setting(
        0.003, "vent: edge A this close to the panel's underside is being pushed through")

    def __post_init__(self) -> None:
        check_finite_non_negative(self)
        low, high = self.reaction_delay_steps
        if not 0 <= low <= high:
            raise ValueError(f"reaction_delay_steps must be 0 <= low <= high, got "
                             f"{self.reaction_delay_steps}")
        if self.stall_steps < 1 or self.min_hold_steps < 0:
            raise ValueError(f"stall_steps must be >= 1 and min_hold_steps >= 0, got "
                             f"{self.stall_steps} and {self.min_hold_steps}")
        if not 0 < self.release_fraction <= 1:
            raise ValueError(f"release_fraction must be in (0, 1], got {self.release_fraction}")
        if not 0 < self.gain_range[0] <= self.gain_range[1] <= 1:
            raise ValueError(f"gain_range must satisfy 0 < low <= high <= 1, got "
                             f"{self.gain_range}")


@dataclasses.dataclass(frozen=True)
class Assessment:
    """What the operator sees in one step."""

    progress: float  # a distance to completion (m); smaller is better
    dangers: tuple[str, ...]  # names of the danger conditions that hold
    committed: bool  # mid-way through a step a person would not hand back (an insertion)


class PegMonitor:
    """Progress and danger for peg-in-hole, from privileged state."""

    ANGLE_TO_M = 0.05  # m per rad: weighs misalignment into the progress measure

    def __init__(self, env, settings: OperatorSettings) -> None:
        self._env = env
        self._settings = settings

    def assess(self, proposed_action: np.ndarray) -> Assessment:
        task, physics, s = self._env.task, self._env.physics, self._settings
        tip, peg_rot = task.peg_in_entrance_frame(physics)
        lateral = float(np.linalg.norm(tip[:2]))
        angle = float(np.linalg.norm(geometry.matrix_to_rotvec(peg_rot)))
        depth = float(tip[2])  # > 0: inside the hole
        force = float(np.linalg.norm(task.wrench[:3]))
        misaligned = lateral > s.lateral_tol_m or angle > np.deg2rad(s.angle_tol_deg)
        entrance_rot = task.entrance_pose(physics)[1]
        heading_in = float(entrance_rot[:, 2] @ proposed_action[:3]) > 0.0
        dangers = []
        if force > s.force_warning_n:
            dangers.append("force")
        if misaligned and -depth < s.near_height_m and (heading_in or depth > 0):
            dangers.append("misaligned")
        if lateral > s.region_radius_m or -depth > s.region_height_m:
            dangers.append("region")
        progress = (lateral + max(task.settings.success_depth_m - depth, 0.0)
                    + self.ANGLE_TO_M * angle)
        return Assessment(progress=progress, dangers=tuple(dangers), committed=depth > 0.0)


class VentMonitor:
    """Progress and danger for the vent, from privileged state. Progress: before edge A is
    in, the distance of A to where it goes in plus what the turn down still has to cover;
    once A is in, how far B still has to go down."""

    ANGLE_TO_M = 0.05  # m per rad, as for the peg
    APPROACH_TILT_RAD = np.deg2rad(15.0)  # the expert's approach tilt, edge A down

    def __init__(self, env, settings: OperatorSettings) -> None:
        self._env = env
        self._settings = settings
        self._entry = np.array([OPENING_HALF_M[0] - 0.0025, 0.0, 0.007])  # A goes in there
        self._turn_m = 2 * LID_HALF_LENGTH_M * np.sin(self.APPROACH_TILT_RAD)

    def assess(self, proposed_action: np.ndarray) -> Assessment:
        task, physics, s = self._env.task, self._env.physics, self._settings
        a, b = (task.corners_in_vent_frame(physics, e) for e in "ab")
        a_in = task.edge_in(physics, "a")
        centre, lid_v = task.lid_in_vent_frame(physics)
        force = float(np.linalg.norm(task.wrench[:3]))
        over_opening = np.all(np.abs(b[:, :2]) < np.array(OPENING_HALF_M) + 0.002)
        dangers = []
        if force > s.force_warning_n:
            dangers.append("force")
        if not a_in and over_opening and b[:, 2].max() > -s.order_margin_m:
            dangers.append("order")
        if a[:, 2].max() > PANEL_THICKNESS_M - s.through_margin_m:
            dangers.append("through")
        if np.hypot(*centre[:2]) > s.region_radius_m or -centre[2] > s.region_height_m:
            dangers.append("region")
        if a_in:
            progress = max(task.settings.edge_in_depth_m - float(b[:, 2].min()), 0.0)
        else:
            tilted = geometry.axis_rotation(1, -self.APPROACH_TILT_RAD)
            tilt_error = float(np.linalg.norm(geometry.matrix_to_rotvec(tilted @ lid_v.T)))
            progress = (self._turn_m + float(np.linalg.norm(a.mean(axis=0) - self._entry))
                        + self.ANGLE_TO_M * tilt_error)
        return Assessment(progress=progress, dangers=tuple(dangers), committed=a_in)


class CableMonitor:
    """Progress and danger for the cable tasks, from privileged state. Progress: the arc
    the plug still has to travel around the post to wind the cable (at the expert's routing
    radius), then the distance of the plug's tip to its place in the socket."""

    ROUTE_RADIUS_M = 0.06  # the expert's
    WOUND_DEG = 230.0

    def __init__(self, env, settings: OperatorSettings) -> None:
        self._env = env
        self._settings = settings

    def assess(self, proposed_action: np.ndarray) -> Assessment:
        task, physics, s = self._env.task, self._env.physics, self._settings
        winding = task.winding_deg(physics)
        routed = task.routed(physics)
        tip = task.tip_in_socket_frame(physics)  # z: depth into the socket
        lateral = float(np.hypot(tip[0], tip[1]))
        force = float(np.linalg.norm(task.wrench[:3]))
        point = task.tool_point(physics)
        from_post = float(np.linalg.norm(point[:2] - task.post_position(physics)[:2]))
        dangers = []
        if force > s.force_warning_n:
            dangers.append("force")
        if not routed and lateral < 0.03 and -tip[2] < s.near_height_m:
            dangers.append("wrong side")  # about to plug in a cable that is not routed
        if from_post > 3 * s.region_radius_m or point[2] > s.region_height_m + 0.05:
            dangers.append("region")
        to_wind = np.deg2rad(max(self.WOUND_DEG - winding, 0.0)) * self.ROUTE_RADIUS_M
        to_insert = lateral + max(task.settings.success_depth_m - tip[2], 0.0)
        progress = to_wind + to_insert
        return Assessment(progress=progress, dangers=tuple(dangers),
                          committed=routed and tip[2] > 0.0)


def make_monitor(env, settings: OperatorSettings):
    if isinstance(env.task, PegInHole):
        return PegMonitor(env, settings)
    if isinstance(env.task, VentInsertion):
        return VentMonitor(env, settings)
    if isinstance(env.task, CableRouting):
        return CableMonitor(env, settings)
    raise TypeError(f"no operator monitor for task {type(env.task).__name__}")


class SimulatedOperator:
    """Operator interface: ``operator(observation, proposed_action)`` returns the human
    action (a 6-vector in [-1, 1]) while the operator is in control, else ``None``.

    Args:
      env: the environment the operator watches (privileged state).
      settings: thresholds of the intervention rule.
      seed: seeds the reaction delays, noise and gains.
    """

    def __init__(self, env, settings: OperatorSettings = OperatorSettings(), *,
                 seed: int | None = None) -> None:
        self.settings = settings
        self._expert = make_expert(env)
        self._monitor = make_monitor(env, settings)
        self._random = np.random.RandomState(seed)
        self.reset()

    @property
    def random_state(self) -> np.random.RandomState:
        """The generator of delays, noise and gains (a training checkpoint saves it)."""
        return self._random

    def reset(self) -> None:
        """Forgets the previous episode; call at every episode start."""
        self.in_control = False
        self.reason = ""
        self._pending_delay: int | None = None
        self._pending_reason = ""
        self._held_steps = 0
        self._gain = 1.0
        self._progress_history: list[float] = []
        self._best_progress = np.inf
        self._release_at = 0.0

    def __call__(self, observation, proposed_action: np.ndarray) -> np.ndarray | None:
        s = self.settings
        assessment = self._monitor.assess(np.asarray(proposed_action, dtype=float))
        self._best_progress = min(self._best_progress, assessment.progress)
        if self.in_control:
            self._held_steps += 1
            if (self._held_steps >= s.min_hold_steps and not assessment.dangers
                    and not assessment.committed and assessment.progress <= self._release_at):
                self._release(assessment)
                return None
            return self._human_action()

        self._progress_history.append(assessment.progress)
        reason = ",".join(assessment.dangers) or self._departed() or self._stalled()
        if self._pending_delay is None and reason:
            self._pending_delay = int(self._random.randint(s.reaction_delay_steps[0],
                                                           s.reaction_delay_steps[1] + 1))
            self._pending_reason = reason
        if self._pending_delay is not None:
            if self._pending_delay == 0:
                if not reason:  # the danger passed while the person was reacting: they
                    self._pending_delay = None  # see it resolve and keep their hands off
                    return None
                return self._take_over(assessment)
            self._pending_delay -= 1
        return None

    def _departed(self) -> str:
        history = self._progress_history
        return "departing" if history[-1] > min(history) + self.settings.departure_m else ""

    def _stalled(self) -> str:
        history, s = self._progress_history, self.settings
        if len(history) <= s.stall_steps:
            return ""
        window = history[-s.stall_steps - 1:]
        return "stalled" if window[0] - min(window[1:]) < s.stall_progress_m else ""

    def _take_over(self, assessment: Assessment) -> np.ndarray:
        self.in_control = True
        self.reason = self._pending_reason
        self._pending_delay = None
        self._held_steps = 0
        self._gain = float(self._random.uniform(*self.settings.gain_range))
        self._release_at = self.settings.release_fraction * self._best_progress
        return self._human_action()

    def _release(self, assessment: Assessment) -> None:
        self.in_control = False
        self.reason = ""
        self._progress_history = [assessment.progress]

    def _human_action(self) -> np.ndarray:
        action = self._gain * self._expert()
        action = action + self._random.normal(0.0, self.settings.action_noise, action.shape)
        return np.clip(action, -1.0, 1.0)
