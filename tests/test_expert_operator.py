"""The scripted expert and the simulated operator."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import reshil_envs
from reshil_envs import OperatorSettings, SimulatedOperator
from reshil_envs.operator import Assessment

from conftest import CABLE_TASKS, TASKS


def _episodes(task: str) -> int:
    """20 episodes; 8 for the cable tasks (up to 210 steps each, the slowest physics). The
    50-episode figures come from `reshil eval` (docs/results.md)."""
    return 8 if task in CABLE_TASKS else 20


def _run(task, policy_name, *, operator: bool, episodes: int, seed: int = 0):
    env = reshil_envs.load(task, seed=seed)
    rng = np.random.RandomState(seed)
    policy = {"expert": reshil_envs.make_expert(env),
              "random": lambda observation: rng.uniform(-1, 1, 6)}[policy_name]
    human = SimulatedOperator(env, seed=seed) if operator else None
    results = [reshil_envs.run_episode(env, policy, operator=human, config=config)
               for config in reshil_envs.evaluation_configs(env, episodes, seed)]
    success = np.mean([r.success for r in results])
    ratio = sum(r.human_steps for r in results) / sum(r.steps for r in results)
    return success, ratio


@pytest.mark.parametrize("task", TASKS)
def test_expert_solves_the_task(task):
    success, _ = _run(task, "expert", operator=False, episodes=_episodes(task))
    assert success >= 0.95


@pytest.mark.parametrize("task", TASKS)
def test_operator_rescues_a_random_policy_without_driving_everything(task):
    # 20 episodes on every task: at the cable's ~90% (docs/results.md), 8 episodes fall below 80%
    # about one time in five, whatever the code; 20 do about one time in twenty.
    success, ratio = _run(task, "random", operator=True, episodes=20)
    assert success >= 0.8
    assert 0.05 < ratio < 0.95


@pytest.mark.parametrize("task", TASKS)
def test_random_policy_alone_fails(task):
    success, _ = _run(task, "random", operator=False, episodes=_episodes(task))
    assert success < 0.1


def test_operator_leaves_the_expert_alone():
    _, ratio = _run("peg_in_hole_easy", "expert", operator=True, episodes=10)
    assert ratio == 0.0


class _ScriptedMonitor:
    """Replays a list of assessments, one per step."""

    def __init__(self, assessments):
        self._assessments = iter(assessments)

    def assess(self, proposed_action):
        return next(self._assessments)


def _operator_with(assessments, **settings):
    env = reshil_envs.load("peg_in_hole_easy", seed=0)
    env.reset()
    operator = SimulatedOperator(env, OperatorSettings(**settings), seed=0)
    operator._monitor = _ScriptedMonitor(assessments)
    return operator


def test_takeover_waits_the_reaction_delay_and_release_needs_progress():
    safe = Assessment(progress=0.10, dangers=(), committed=False)
    danger = Assessment(progress=0.10, dangers=("force",), committed=False)
    better = Assessment(progress=0.06, dangers=(), committed=False)  # 0.06 <= 0.7 * 0.10
    operator = _operator_with([safe, danger, danger, danger, safe, safe, better, better],
                              reaction_delay_steps=(2, 2), min_hold_steps=1)
    controlled = [operator(None, np.zeros(6)) is not None for _ in range(8)]
    # danger seen at step 1; two more policy steps (1, 2); human from step 3 until the
    # progress reaches 70 % of the best so far (step 6), released there.
    assert controlled == [False, False, False, True, True, True, False, False]


def test_a_danger_that_passes_during_the_reaction_delay_brings_no_takeover():
    safe = Assessment(progress=0.10, dangers=(), committed=False)
    danger = Assessment(progress=0.10, dangers=("misaligned",), committed=False)
    operator = _operator_with([safe, danger, safe, safe, safe, safe],
                              reaction_delay_steps=(2, 2), min_hold_steps=1)
    assert [operator(None, np.zeros(6)) for _ in range(6)] == [None] * 6


def test_operator_finishes_an_insertion_it_started():
    committed = Assessment(progress=0.001, dangers=(), committed=True)
    danger = Assessment(progress=0.02, dangers=("misaligned",), committed=True)
    operator = _operator_with([danger] + [committed] * 6, reaction_delay_steps=(0, 0))
    controlled = [operator(None, np.zeros(6)) is not None for _ in range(7)]
    assert all(controlled)


class _ScheduledOperator:
    """In control on the given steps, with the given reason for each takeover."""

    def __init__(self, schedule: dict[int, str]):
        self._schedule, self.reason, self._step = schedule, "", 0

    def reset(self):
        self._step = 0

    def __call__(self, observation, proposed_action):
        self.reason = self._schedule.get(self._step, "")
        self._step += 1
        return np.zeros(6) if self.reason else None


def test_an_episode_records_each_takeover_once_with_its_reason():
    env = reshil_envs.load("peg_in_hole_easy", seed=0)
    # in control on steps 2-4 (one takeover) and 6 and 8 (two more); the zero policy and
    # the zero human action keep the episode running past step 8.
    operator = _ScheduledOperator({2: "force", 3: "force", 4: "force", 6: "stalled",
                                   8: "misaligned"})
    result = reshil_envs.run_episode(env, lambda observation: np.zeros(6), operator=operator)
    assert result.steps > 8
    assert result.takeovers == ("force", "stalled", "misaligned")
    assert result.human_steps == 5


def test_the_summary_counts_takeovers_by_reason():
    from reshil.task_tools import summarise
    from reshil_envs.base import FailureReason

    def episode(takeovers):
        return reshil_envs.EpisodeResult(success=True, steps=10, human_steps=len(takeovers),
                                         failure=FailureReason.NONE, episode_return=10.0,
                                         takeovers=takeovers)

    summary = summarise([episode(("misaligned",)), episode(()),
                         episode(("misaligned", "force"))])
    assert summary["episodes_taken_over"] == 2
    assert summary["takeovers"] == {"force": 1, "misaligned": 2}
    assert summary["intervention_ratio"] == 3 / 30


def test_human_actions_stay_in_the_action_box():
    env = reshil_envs.load("peg_in_hole_hard", seed=2)
    operator = SimulatedOperator(env, OperatorSettings(action_noise=0.5), seed=2)
    rng = np.random.RandomState(2)
    timestep = env.reset()
    while not timestep.last():
        proposed = rng.uniform(-1, 1, 6)
        human = operator(timestep.observation, proposed)
        if human is not None:
            assert np.all(np.abs(human) <= 1.0) and np.all(np.isfinite(human))
        timestep = env.step(proposed if human is None else human)


@pytest.mark.parametrize("field, value", [
    ("reaction_delay_steps", (3, 1)), ("stall_steps", 0), ("release_fraction", 1.5),
    ("gain_range", (0.0, 1.0)),
])
def test_operator_settings_validate_themselves(field, value):
    with pytest.raises(ValueError, match=field):
        dataclasses.replace(OperatorSettings(), **{field: value})
