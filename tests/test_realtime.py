"""Real-time pacing on a fake clock: deadlines on a grid, late steps logged and executed,
resets not paced, and the keys a paced step reports. (Measured pacing on this machine is in
``benchmarks/realtime_pacing.py``, never asserted here.)"""

from __future__ import annotations

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from reshil import keys, tasks
from reshil.realtime import RealTimePacing, Ticker


class FakeTime:
    """A clock that advances only by sleeping, or when a test says work took time."""

    def __init__(self) -> None:
        self.now = 100.0
        self.slept: list[float] = []

    def clock(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.slept.append(seconds)
        self.now += seconds


def test_ticks_fall_on_a_grid_whatever_each_step_took():
    time = FakeTime()
    ticker = Ticker(4.0, clock=time.clock, sleep=time.sleep)
    starts = []
    for work in (0.0, 0.1, 0.2, 0.05):
        starts.append(ticker.wait()[0])
        time.now += work  # the step's own work
    assert starts == [100.0, 100.25, 100.5, 100.75]
    assert time.slept == pytest.approx([0.25, 0.15, 0.05])
    assert ticker.late_ticks == 0 and ticker.periods == pytest.approx([0.25] * 3)


def test_a_late_tick_is_executed_logged_and_restarts_the_grid(caplog):
    time = FakeTime()
    ticker = Ticker(4.0, clock=time.clock, sleep=time.sleep)
    ticker.wait()
    time.now += 0.4  # overran its 0.25 s by 0.15 s
    with caplog.at_level("WARNING", logger="reshil.realtime"):
        started, late = ticker.wait()
    assert late and started == pytest.approx(100.4)
    assert "started 150.0 ms after its deadline" in caplog.text
    assert ticker.wait() == (pytest.approx(100.65), False)  # from the late tick: no burst
    assert ticker.stats()["late_steps"] == 1 and ticker.stats()["steps"] == 3


def test_a_slightly_late_tick_is_logged_and_the_next_one_is_back_on_the_grid():
    time = FakeTime()
    ticker = Ticker(4.0, clock=time.clock, sleep=time.sleep)
    ticker.wait()
    time.now += 0.27  # 20 ms past the next deadline: late, but less than half a period
    assert ticker.wait() == (pytest.approx(100.27), True)
    assert ticker.wait() == (pytest.approx(100.5), False)
    time.now += 0.255  # 5 ms: within the 10 ms tolerance, on time
    assert ticker.wait()[1] is False and ticker.late_ticks == 1


def test_pacing_transform_reports_start_times_and_does_not_pace_resets():
    time = FakeTime()
    env = tasks.make_env("peg_in_hole_easy", seed=0)
    pacing = RealTimePacing(7.0, clock=time.clock, sleep=time.sleep)
    env.append_transform(pacing)
    check_env_specs(env)
    time.now = 200.0
    pacing.ticker.restart()
    rollout = env.rollout(5, policy=lambda td: td.set("action", torch.zeros(6)))
    started = rollout["next", keys.STEP_STARTED].reshape(-1)
    assert started.tolist() == pytest.approx([200.0 + i / 7 for i in range(5)])
    assert not rollout["next", keys.STEP_LATE].any()
    env.reset()  # a reset: the next step starts a new grid at once
    time.now += 10.0
    td = env.rand_step(env.reset())
    assert td["next", keys.STEP_STARTED].item() == pytest.approx(time.now)
    env.close()


def test_bad_rate_is_refused():
    with pytest.raises(ValueError, match="hz must be positive"):
        Ticker(0.0)
