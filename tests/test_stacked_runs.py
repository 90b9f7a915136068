"""benchmarks/stacked_runs.py measures S learners' updates vmapped over stacked parameters:
that stacked update must be S of reshil's ``TD3Learner`` updates, run by run (its own
batch, gradient clip and Adam state), or the benchmark times other math."""

from __future__ import annotations

import copy

import torch
from tensordict import TensorDict

from reshil.learners import TD3Learner
from reshil.settings import LearnerConfig

from conftest import load_benchmark

stacked_runs = load_benchmark("stacked_runs")


def test_the_stacked_update_is_each_run_s_own_update():
    torch.manual_seed(0)
    runs, shapes = 3, (5, 2, [32, 32])
    # a small actor clip, so the per-run clip acts (the actor's norms differ per run)
    settings = LearnerConfig(fused_adam=False, grad_clip_actor=0.05)
    losses = [stacked_runs.make_loss(stacked_runs._VmapBC, *shapes) for _ in range(runs)]
    for loss in losses:
        loss.policy_noise = 0.0  # TD3's target noise: drawn differently under vmap
    alone = [TD3Learner(copy.deepcopy(loss), settings) for loss in losses]
    stacked = stacked_runs.StackedLearners(losses, settings)
    generator = torch.Generator().manual_seed(1)
    for _ in range(4):  # two critic-only updates and two with the actor and targets
        batches = [stacked_runs.make_batch(16, 5, 2, generator) for _ in range(runs)]
        for learner, batch in zip(alone, batches):
            learner.update(batch)
        stacked.update(torch.stack(batches))
    for run, learner in enumerate(alone):
        expected = TensorDict.from_module(learner.loss)
        got = stacked.params[run]
        moved = False
        for key, value in expected.items(True, True):
            torch.testing.assert_close(got.get(key), value, rtol=1e-4, atol=1e-5)
            moved |= not torch.equal(value, TensorDict.from_module(losses[run]).get(key))
        assert moved  # the updates changed the weights (the comparison is not vacuous)
