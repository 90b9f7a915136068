"""Whether training several runs in one process pays on a CPU: the updates of S Res-HIL
learners of the same shapes (S seeds of one method), vmapped over their stacked parameters
with ``torch.func`` (TorchRL's ``TD3BCResidualLoss`` inside the vmap), against the same S
updates one learner after another (reshil's ``TD3Learner``, what a run does), in one run
on one thread.

One update per learner = a critic step (both critics, grad-norm clip 10, Adam) and every
``learner.policy_delay`` updates an actor step (clip 1) and a soft target update, at batch
64, 256x256 MLPs, LayerNorm critics (the recipes' learner). The stacked update keeps each
run's own: its batch, its gradient-norm clip (the norm of its own slice), its Adam state (Adam
is elementwise, so one Adam over stacked tensors is S Adams).

    python benchmarks/stacked_runs.py                       # S = 1 2 3 6
    python benchmarks/stacked_runs.py --runs 3 --iterations 500 --repeats 5 --json

This measures the lever before it is built into ``train``: it is the learner's share only
(a run's collection and evaluation would batch separately). Two things the vmap needs that
a run does not, both here and not in the library:

- the BC term as a masked sum over all rows (``_VmapBC``): the library's takes the mean over
  the selected rows (``error[mask]``), which vmap refuses (data-dependent shapes); the two
  are equal up to rounding;
- TorchRL's cached detached parameters (``LossModule._cache``) cleared around each vmapped
  call, or a cached tensor of one call leaks into the next.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from tensordict import TensorDict

from reshil.learners import TD3Learner
from reshil.loss import TD3BCResidualLoss, bc_errors
from reshil.networks import make_critic, make_residual_actor
from reshil.settings import LearnerConfig


class _VmapBC(TD3BCResidualLoss):
    """The BC term as ``sum(mask * error) / max(sum(mask), 1)``: vmap-safe, the same value
    as the library's masked mean up to rounding."""

    def _bc_term(self, tensordict, residual, weights):
        k = self.tensor_keys
        target = tensordict.get(k.action_human) - tensordict.get(k.action_base)
        error = bc_errors(residual, target)
        mask = tensordict.get(k.bc_mask).reshape(error.shape).to(error.dtype)
        return (error * mask).sum() / mask.sum().clamp(min=1.0)


def make_loss(cls, observation_dim: int, action_dim: int, hidden: list[int]):
    return cls.res_hil(make_residual_actor(observation_dim, action_dim, hidden=hidden),
                       make_critic(observation_dim, action_dim, hidden=hidden,
                                   layer_norm=True), bounds=(-1.0, 1.0))


def make_batch(batch: int, observation_dim: int, action_dim: int,
               generator: torch.Generator) -> TensorDict:
    def rand(*shape):
        return torch.rand(*shape, generator=generator) * 2 - 1

    return TensorDict({
        "observation": rand(batch, observation_dim),
        "action_base": 0.5 * rand(batch, action_dim), "action": rand(batch, action_dim),
        "action_human": rand(batch, action_dim),
        "intervention": torch.rand(batch, 1, generator=generator) < 0.5,
        "next": TensorDict({
            "observation": rand(batch, observation_dim),
            "action_base": 0.5 * rand(batch, action_dim), "reward_shaped": rand(batch, 1),
            "done": torch.zeros(batch, 1, dtype=torch.bool),
            "terminated": torch.zeros(batch, 1, dtype=torch.bool)}, batch_size=[batch]),
    }, batch_size=[batch])


class StackedLearners:
    """S learners' parameters stacked (a leading run dimension) and their TD3 update
    vmapped over it; ``settings`` as ``TD3Learner``'s."""

    def __init__(self, losses: list, settings: LearnerConfig) -> None:
        self.loss, self.settings = losses[0], settings
        each = [TensorDict.from_module(loss) for loss in losses]
        trained = {key for key, x in each[0].items(True, True) if x.requires_grad}
        self.params = torch.stack(each).contiguous().detach().clone()
        for key in trained:
            self.params.get(key).requires_grad_(True)
        self.actor = [x for x in self.params["actor_network_params"].values(True, True)
                      if x.requires_grad]
        self.critic = [x for x in self.params["qvalue_network_params"].values(True, True)
                       if x.requires_grad]
        self.targets = [(self.params[f"target_{name}"], self.params[name])
                        for name in ("actor_network_params", "qvalue_network_params")]
        adam = dict(fused=settings.fused_adam or None)
        self.actor_optimizer = torch.optim.Adam(self.actor, lr=settings.actor_lr, **adam)
        self.critic_optimizer = torch.optim.Adam(self.critic, lr=settings.critic_lr, **adam)
        self._value = torch.vmap(self._call("value_loss"), randomness="different")
        self._actor = torch.vmap(self._call("actor_loss"), randomness="different")
        self.updates = 0

    def _call(self, method: str):
        loss = self.loss

        def call(params, batch):
            loss.__dict__.pop("_cache", None)
            with params.to_module(loss):
                value = getattr(loss, method)(batch)[0]
            loss.__dict__.pop("_cache", None)
            return value

        return call

    def _step(self, optimizer, losses: torch.Tensor, params: list, clip: float) -> None:
        optimizer.zero_grad(set_to_none=True)
        losses.sum().backward()  # run s's parameters get run s's gradient only
        norms = torch.stack([p.grad.flatten(1).pow(2).sum(1) for p in params]).sum(0).sqrt()
        scale = (clip / (norms + 1e-6)).clamp(max=1.0)  # clip_grad_norm_'s, per run
        for p in params:
            p.grad.mul_(scale.view(-1, *[1] * (p.grad.dim() - 1)))
        optimizer.step()

    def update(self, batches: TensorDict) -> None:
        self._step(self.critic_optimizer, self._value(self.params, batches), self.critic,
                   self.settings.grad_clip_critic)
        self.updates += 1
        if self.updates % self.settings.policy_delay == 0:
            self._step(self.actor_optimizer, self._actor(self.params, batches), self.actor,
                       self.settings.grad_clip_actor)
            with torch.no_grad():
                for target, source in self.targets:
                    for t, s in zip(target.values(True, True), source.values(True, True)):
                        t.lerp_(s, self.settings.tau)


def updates_per_second(update, batches: list, iterations: int) -> float:
    for batch in batches[:20]:  # warm-up
        update(batch)
    start = time.perf_counter()
    for i in range(iterations):
        update(batches[i % len(batches)])
    return iterations / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, nargs="+", default=[1, 2, 3, 6],
                        help="the numbers of runs S to stack")
    parser.add_argument("--iterations", type=int, default=300, help="updates per repeat")
    parser.add_argument("--repeats", type=int, default=3, help="medians are over repeats")
    parser.add_argument("--observation-dim", type=int, default=28)
    parser.add_argument("--action-dim", type=int, default=6)
    parser.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    if min(args.runs) < 1 or args.iterations < 1 or args.repeats < 1:
        parser.error("--runs, --iterations and --repeats must be positive")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    generator = torch.Generator().manual_seed(0)
    settings = LearnerConfig()
    shapes = (args.observation_dim, args.action_dim, args.hidden)
    results = []
    for runs in args.runs:
        batches = [[make_batch(64, args.observation_dim, args.action_dim, generator)
                    for _ in range(runs)] for _ in range(16)]
        learners = [TD3Learner(make_loss(TD3BCResidualLoss, *shapes), settings)
                    for _ in range(runs)]
        stacked = StackedLearners([make_loss(_VmapBC, *shapes) for _ in range(runs)],
                                  settings)
        stacked_batches = [torch.stack(group) for group in batches]

        def one_after_another(group):
            for learner, batch in zip(learners, group):
                learner.update(batch)

        sequential, vmapped = [], []
        for _ in range(args.repeats):  # interleaved, so drift hits both alike
            sequential.append(runs * updates_per_second(one_after_another, batches,
                                                        args.iterations))
            vmapped.append(runs * updates_per_second(stacked.update, stacked_batches,
                                                     args.iterations))
        row = {"runs": runs, "one_after_another_updates_per_s": statistics.median(sequential),
               "stacked_updates_per_s": statistics.median(vmapped)}
        row["stacked_over_one_after_another"] = (row["stacked_updates_per_s"]
                                                 / row["one_after_another_updates_per_s"])
        results.append(row)
        if not args.json:
            print(f"S={runs}: one after another {row['one_after_another_updates_per_s']:.0f} "
                  f"run-updates/s, stacked {row['stacked_updates_per_s']:.0f} "
                  f"({row['stacked_over_one_after_another']:.2f}x)", flush=True)
    if args.json:
        print(json.dumps({"threads": args.threads, "iterations": args.iterations,
                          "repeats": args.repeats, "results": results}, indent=2))


if __name__ == "__main__":
    main()
