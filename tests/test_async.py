"""The async learner (``collection.learner_mode=async``): an actor process collects while the
learner updates. No transition is lost, the updates are the sync mode's, the actor's pacing
is reported, and an actor that fails says why."""

from __future__ import annotations

import json
import math

import pytest
import torch

from reshil import keys, recipes, train
from reshil.actor import ActorFinished, ActorProcess
from reshil.config import CollectionConfig, TrainConfig


def _run(tiny, tmp_path, *overrides):
    config = TrainConfig.from_overrides([*tiny, *overrides])
    setup = recipes.resolve("res_hil")[0].build(config, progress=False)
    rows = train.train(setup, config, tmp_path, recipe="res_hil", progress=False)
    return setup, rows, json.loads((tmp_path / "actor.json").read_text())


def test_every_transition_the_actor_stepped_reaches_the_buffers(tiny, tmp_path):
    setup, rows, report = _run(tiny, tmp_path, "collection.learner_mode=async")
    assert report["produced"] == report["received"] == 60
    assert len(setup.buffers.online) == 60  # the shaping's held rows flushed at the end
    # the demo buffer grew by exactly the human transitions among them
    online = setup.buffers.online[:60]
    human = int(online[keys.INTERVENTION].sum())
    demo_rows = len(setup.buffers.demo)
    assert [row["transitions"] for row in rows] == [0, 30, 60]  # sync mode's points
    assert demo_rows == _demo_rows_at_start(tiny) + human
    # utd 1 from the first batch after which online holds >= 16 rows: the same 50 updates
    # as the sync run of test_train
    assert rows[-1]["updates"] == 50


def _demo_rows_at_start(tiny) -> int:
    config = TrainConfig.from_overrides(tiny)
    return len(recipes.resolve("res_hil")[0].build(config, progress=False).buffers.demo)


def test_a_realtime_actor_reports_its_pacing(tiny, tmp_path):
    _, rows, report = _run(tiny, tmp_path, "collection.learner_mode=async",
                           "collection.realtime=on",
                           "budget_transitions_override=20", f"evaluation.every_minutes={20 / 420}")
    assert report["produced"] == 20
    assert report["pacing"]["steps"] == 20 and report["pacing"]["median_s"] > 0


def _broken_env():
    raise RuntimeError("the robot is not plugged in")


def test_an_actor_that_fails_raises_its_traceback_in_the_learner(tiny):
    config = TrainConfig.from_overrides(tiny)
    setup = recipes.resolve("res_hil")[0].build(config, progress=False)
    actor = ActorProcess(_broken_env, setup.policy, frames_per_batch=10, total_frames=20,
                         seed=0)
    with pytest.raises(RuntimeError, match="the robot is not plugged in"):
        while actor.get(timeout=60) is None:
            pass


def test_a_person_in_the_loop_means_async_and_realtime_and_never_sync():
    assert TrainConfig(operator="keyboard").is_async()
    assert TrainConfig(operator="spacemouse").is_realtime()
    assert not TrainConfig().is_async() and not TrainConfig().is_realtime()
    assert TrainConfig(collection=CollectionConfig(learner_mode="async")).is_async()
    with pytest.raises(ValueError, match="collection.learner_mode=sync would freeze the robot"):
        TrainConfig.from_overrides(["operator=keyboard", "collection.learner_mode=sync"])


def test_published_weights_reach_the_actor_between_batches(tiny):
    config = TrainConfig.from_overrides([*tiny, "collection.exploration_noise=0"])
    setup = recipes.resolve("res_hil")[0].build(config, progress=False)
    actor = ActorProcess(setup.make_env, setup.policy, frames_per_batch=5, total_frames=40,
                         seed=0)
    batches = []
    try:
        while not batches:
            batch = actor.get(timeout=60)
            batches += [batch] if batch is not None else []
        assert batches[0][keys.ACTION_RESIDUAL].abs().max() == 0  # zero init
        with torch.no_grad():
            setup.actor.module.mlp[-1].bias.fill_(0.5)  # a residual of tanh(0.5) everywhere
        actor.publish(setup.policy)
        while (item := actor.get(timeout=60)) is None or not isinstance(item, ActorFinished):
            if item is not None:
                batches.append(item)
    finally:
        actor.close()
    residuals = [float(b[keys.ACTION_RESIDUAL].mean()) for b in batches]
    assert residuals[-1] == pytest.approx(math.tanh(0.5), abs=1e-5), residuals
    assert sum(len(b) for b in batches) == 40
