"""A human-like demonstrator: the scripted expert as a person at a SpaceMouse drives it.

People demonstrate differently from one episode to the next and imperfectly within one:

- speed and gain vary per episode (some move briskly, some carefully);
- the hand adds noise, part of it slowly varying (a drift, not only jitter);
- they hesitate now and then (a few steps of no motion), and steady their hand for the
  fine motion near the hole;
- they do not take the shortest path: the approach passes a via point off to one side;
- they misjudge where the hole is by a millimetre or two, touch the chamfer or the face,
  feel it, and correct: the demonstrations contain contact, search and recovery, which a
  policy trained on them needs (in an early probe, demos without contact left ACT-20 at
  0-14% success on the peg task).

Every parameter is a field of ``DemonstratorSettings``; every draw comes from the seed.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .experts import make_expert
from .settings import check_finite_non_negative, setting


@dataclasses.dataclass(frozen=True)
class DemonstratorSettings:
    """The scripted demonstrator's human-like variability, in the demonstrations a made
    base policy learns from (normalised action units unless a unit is named)."""

    speed_range: tuple[float, float] = setting(
        (0.5, 1.0), "per episode, a speed in this range scales the motion")
    gain_range: tuple[float, float] = setting(
        (0.5, 0.9), "per episode, the fraction of the error corrected per step")
    jitter: float = setting(0.06, "std of the hand's white noise per step")
    drift: float = setting(0.08, "std of the slowly varying part of the hand's noise")
    drift_correlation: float = setting(
        0.85, "the drift's correlation from one step to the next (0.85 at 7 Hz: about 1 s "
              "of memory), in [0, 1)")
    hesitation_probability: float = setting(
        0.03, "per step, the chance that a pause starts, in [0, 1]")
    hesitation_steps: tuple[int, int] = setting(
        (1, 4), "a pause's length, drawn in [low, high] steps")
    detour_m: tuple[float, float] = setting(
        (0.01, 0.03), "the lateral offset of the via point the approach passes, drawn in "
                      "[low, high]")
    aim_error_m: float = setting(
        0.0015, "std of the per-episode error in where the person thinks the hole is")
    contact_force_n: float = setting(
        3.0, "force at which the person feels contact and corrects the aim")
    fine_motion_m: float = setting(
        0.03, "within this of the hole the hand steadies ...")
    fine_motion_noise: float = setting(0.25, "... down to this fraction of its noise")

    def __post_init__(self) -> None:
        check_finite_non_negative(self)
        if self.fine_motion_m <= 0 or self.fine_motion_noise > 1:
            raise ValueError(f"fine_motion_m must be > 0 and fine_motion_noise <= 1, got "
                             f"{self.fine_motion_m} and {self.fine_motion_noise}")
        for name in ("speed_range", "gain_range", "hesitation_steps", "detour_m"):
            low, high = getattr(self, name)
            if not 0 <= low <= high:
                raise ValueError(f"{name} must satisfy 0 <= low <= high, got {(low, high)}")
        if not 0 <= self.drift_correlation < 1:
            raise ValueError(f"drift_correlation must be in [0, 1), got {self.drift_correlation}")
        if not 0 <= self.hesitation_probability <= 1:
            raise ValueError(
                f"hesitation_probability must be in [0, 1], got {self.hesitation_probability}")


class Demonstrator:
    """Policy interface: ``demonstrator(observation) -> action``; ``reset()`` per episode.

    Args:
      env: the environment it demonstrates in (it reads privileged state, as the expert).
      settings: its variability.
      seed: seeds every per-episode and per-step draw.
    """

    def __init__(self, env, settings: DemonstratorSettings = DemonstratorSettings(), *,
                 seed: int | None = None) -> None:
        self.settings = settings
        self._env = env
        self._expert = make_expert(env)
        self._random = np.random.RandomState(seed)
        self.reset()

    def reset(self) -> None:
        s, r = self.settings, self._random
        self.speed = float(r.uniform(*s.speed_range))
        self.gain = float(r.uniform(*s.gain_range))
        self._drift = np.zeros(6)
        self._pause = 0
        angle = r.uniform(0, 2 * np.pi)
        self._detour = r.uniform(*s.detour_m) * np.array([np.cos(angle), np.sin(angle), 0.0])
        self._via_pending = True
        self._expert.reset()
        self._expert.aim_offset_m = np.array([*r.normal(0.0, s.aim_error_m, 2), 0.0])

    def __call__(self, observation=None) -> np.ndarray:
        s, r = self.settings, self._random
        task = self._env.task
        if self._expert.aim_offset_m.any() and np.linalg.norm(task.wrench[:3]) > s.contact_force_n:
            self._expert.aim_offset_m = np.zeros(3)  # felt the part: now it knows where it is
        self._drift = (s.drift_correlation * self._drift
                       + np.sqrt(1 - s.drift_correlation ** 2) * r.normal(0.0, s.drift, 6))
        if self._pause > 0:
            self._pause -= 1
            return np.clip(0.3 * self._drift, -1.0, 1.0)  # a hand at rest still drifts
        if r.uniform() < s.hesitation_probability:
            self._pause = int(r.randint(s.hesitation_steps[0], s.hesitation_steps[1] + 1))
        action = (self._via_point_action()
                  if self._via_pending and task.approach_via_point else None)
        if action is None:
            action = self.gain / self._expert.settings.gain * self._expert()
        noise = self._drift + r.normal(0.0, s.jitter, 6)
        return np.clip(self.speed * action + self._steadiness() * noise, -1.0, 1.0)

    def _steadiness(self) -> float:
        """1 far from the hole, ``fine_motion_noise`` at it."""
        s, task, physics = self.settings, self._env.task, self._env.physics
        distance = float(np.linalg.norm(task.tool_point(physics) - task.goal_pose(physics)[0]))
        return float(np.clip(distance / s.fine_motion_m, s.fine_motion_noise, 1.0))

    def _via_point_action(self) -> np.ndarray | None:
        """Heads for a point beside and above the hole first; None once it is reached."""
        task, physics = self._env.task, self._env.physics
        goal, goal_rot = task.goal_pose(physics)
        via = goal + goal_rot @ self._detour + np.array([0.0, 0.0, 0.05])
        error = via - task.tool_point(physics)
        if np.linalg.norm(error) < 0.01:
            self._via_pending = False
            return None
        step = error / task.controller.settings.max_translation_m
        step *= min(1.0, 1.0 / np.max(np.abs(step)))
        return np.concatenate([self.gain * step, np.zeros(3)])
