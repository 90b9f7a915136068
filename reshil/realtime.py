"""Real-time pacing: the environment steps at the control rate in wall-clock time.

A person watching the robot needs it to move at the rate the policy was trained for (the
paper's 7 Hz), and a real robot needs its commands on time. ``RealTimePacing`` is an env
transform whose inverse path, the last thing before an action is executed, waits for the
step's deadline. Deadlines lie on a fixed grid (``start + k / hz``), so a short delay in
one step does not push the following ones back: the next step comes on time. A step that
starts more than ``tolerance_s`` after its deadline is *late*: it is still executed, never
dropped, and it is logged with how late it was. One that is behind by half a period or
more restarts the grid from itself, so a stall is never followed by a burst of catch-up
steps.

Each step reports, under ``next``, when it started (``step_started_s``, on the system's
monotonic clock, which every process of a machine shares) and whether it was late
(``step_late``), so jitter can be measured wherever the transitions end up
(``benchmarks/realtime_pacing.py``).
"""

from __future__ import annotations

import logging
import time
from typing import Callable

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import Transform

from reshil import keys

log = logging.getLogger("reshil.realtime")


class Ticker:
    """Deadlines on a grid at ``hz``: ``wait()`` sleeps until the next one and returns
    (start time, late). A tick behind by half a period or more restarts the grid.

    Args:
      hz: the rate.
      tolerance_s: a tick starting later than this past its deadline is late (logged);
        10 ms is 7% of a 7 Hz period.
      clock, sleep: seconds and a sleep (tests pass fake ones).
    """

    def __init__(self, hz: float, *, tolerance_s: float = 0.01,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        if not hz > 0:
            raise ValueError(f"hz must be positive, got {hz}")
        self.period = 1.0 / hz
        self.tolerance_s = tolerance_s
        self._clock, self._sleep = clock, sleep
        self.ticks = 0
        self.late_ticks = 0
        self.periods: list[float] = []  # between consecutive ticks since the last restart
        self.restart()

    def restart(self) -> None:
        """The next tick starts a new grid (after a reset: homing is not paced)."""
        self._deadline: float | None = None
        self._last: float | None = None

    def wait(self) -> tuple[float, bool]:
        now = self._clock()
        if self._deadline is None:
            self._deadline = now
        if self._deadline - now > 0:
            self._sleep(self._deadline - now)
            now = self._clock()
        behind = now - self._deadline
        late = behind > self.tolerance_s
        if late:
            self.late_ticks += 1
            log.warning("step %d started %.1f ms after its deadline (%.0f Hz); executed late",
                        self.ticks, 1e3 * behind, 1.0 / self.period)
        if behind >= self.period / 2:
            self._deadline = now  # restart the grid here: no catch-up burst
        if self._last is not None:
            self.periods.append(now - self._last)
        self._last = now
        self._deadline += self.period
        self.ticks += 1
        return now, late

    def stats(self) -> dict:
        """Tick periods (s) so far: median, p99, max, and the late ticks."""
        return period_stats(np.asarray(self.periods), self.late_ticks, self.ticks)


class RealTimePacing(Transform):
    """Waits for each step's wall-clock deadline at ``hz`` before the action is executed.

    Put it last in the env's transforms, so that its inverse runs first: the wait happens
    before the operator reads its device and before the action is sent.

    Args:
      hz: the control rate (7 for the paper's robot).
      tolerance_s, clock, sleep: as ``Ticker``.
    """

    def __init__(self, hz: float, *, tolerance_s: float = 0.01,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        super().__init__(in_keys=[], out_keys=[keys.STEP_STARTED, keys.STEP_LATE])
        self.ticker = Ticker(hz, tolerance_s=tolerance_s, clock=clock, sleep=sleep)
        self._started, self._late = 0.0, False

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._started, self._late = self.ticker.wait()
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase
              ) -> TensorDictBase:
        shape = (*next_tensordict.batch_size, 1)
        next_tensordict.set(keys.STEP_STARTED,
                            torch.full(shape, self._started, dtype=torch.float64))
        next_tensordict.set(keys.STEP_LATE, torch.full(shape, self._late, dtype=torch.bool))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
               ) -> TensorDictBase:
        # A reset (the robot homing, the scene being re-arranged) is not paced; the next
        # step starts a new grid.
        self.ticker.restart()
        shape = (*tensordict_reset.batch_size, 1)
        tensordict_reset.set(keys.STEP_STARTED, torch.zeros(shape, dtype=torch.float64))
        tensordict_reset.set(keys.STEP_LATE, torch.zeros(shape, dtype=torch.bool))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape = (*observation_spec.shape, 1)
        observation_spec[keys.STEP_STARTED] = Unbounded(shape=shape, dtype=torch.float64,
                                                        device=observation_spec.device)
        observation_spec[keys.STEP_LATE] = Categorical(2, shape=shape, dtype=torch.bool,
                                                       device=observation_spec.device)
        return observation_spec

    def stats(self) -> dict:
        """Step periods (s) so far: median, p99, max, and the late steps."""
        return self.ticker.stats()


def period_stats(periods: np.ndarray, late_steps: int, steps: int) -> dict:
    """Median, p99 and max of step periods (s), with the late steps out of ``steps``."""
    if periods.size == 0:
        return {"steps": steps, "late_steps": late_steps, "median_s": None, "p99_s": None,
                "max_s": None}
    return {"steps": steps, "late_steps": late_steps,
            "median_s": float(np.median(periods)), "p99_s": float(np.quantile(periods, 0.99)),
            "max_s": float(periods.max())}


__all__ = ["RealTimePacing", "Ticker", "period_stats"]
