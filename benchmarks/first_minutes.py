"""Res-HIL's first simulated minutes: success evaluated every minute, and what the learner
does meanwhile, to find why success dips below the base before it climbs.

    python benchmarks/first_minutes.py                              # seeds 0-2, 4 minutes
    python benchmarks/first_minutes.py --seeds 0 --minutes 2 --probe-every 100
    python benchmarks/first_minutes.py --variant warmup=learner.critic_warmup_updates=1000
    python benchmarks/first_minutes.py --recipe naive_res_hil -- task=peg_in_hole_hard

Each run is ``reshil train RECIPE`` with ``evaluation.every_minutes=1`` (the protocol's 50
fixed configurations at 0, 1, 2, ... minutes) and ``budget_minutes=--minutes``; its folder
(``--out/VARIANT/seedN``) is a normal run folder. Every ``--probe-every`` updates, before
the update, a probe reads the batch the learner is given and writes a row of
``diagnostics.csv`` beside ``metrics.csv``:

- ``residual_online``, ``residual_demo``: mean |a_res| the actor proposes now on the
  batch's online and demonstration rows;
- ``q_gain``: Q1(o, clip(a_base + a_res)) - Q1(o, a_base) on the online rows: how much
  better than the base the critic believes the actor's residual is;
- ``loss_qvalue``: the critic loss of the update (from the learner);
- ``grad_rl``, ``grad_bc``, ``grad_cos``: the norms of the actor gradients of the RL term
  (-Q1) and the weighted BC term (lambda_bc L_BC), and their cosine.

The probe runs no optimiser step and draws no random numbers, so a probed run is the run
``reshil train`` makes with the same config (tests/test_first_minutes.py checks it).

``--variant NAME=KEY=VALUE[,KEY=VALUE]`` adds a row of runs with other values (``default``
is the recipe's); ``-- key=value`` goes to every run. Finished runs are kept: the
benchmark resumes where it stopped. It prints, per variant and minute, success per seed
and the probes' means over the minute before.
"""

from __future__ import annotations

import argparse
import csv
import fcntl
import io
import math
import pathlib
import statistics

import torch

from reshil import files, keys, recipes, train
from reshil.config import TRANSITIONS_PER_MINUTE, TrainConfig
from reshil.loss import _EnsembleCritics

COLUMNS = ("update", "transitions", "residual_online", "residual_demo", "q_gain",
           "loss_qvalue", "grad_rl", "grad_bc", "grad_cos")


class ProbedLearner:
    """A ``TD3Learner`` whose update is probed every ``every`` updates (see the module's
    docstring); the update itself is the learner's."""

    def __init__(self, learner, every: int, transitions) -> None:
        self.learner, self.every, self.transitions = learner, every, transitions
        self.rows: list[dict] = []

    def __getattr__(self, name):  # state_dict, load_state_dict, updates, ...
        return getattr(self.learner, name)

    def update(self, batch):
        probe = self.learner.updates % self.every == 0
        row = self.probe(batch) if probe else None
        terms = self.learner.update(batch)
        if row is not None:
            self.rows.append({**row, "loss_qvalue": terms["loss_qvalue"]})
        return terms

    def probe(self, batch) -> dict:
        loss = self.learner.loss
        k = loss.tensor_keys
        params = [p for p in loss.actor_network_params.values(True, True) if p.requires_grad]
        rows = batch.select(*loss.actor_network.in_keys, strict=False)
        with loss.actor_network_params.to_module(loss.actor_network,
                                                 preserve_module_state=False):
            rows = loss.actor_network(rows)
        residual = rows.get(k.action_residual)
        demo = batch.get(keys.IS_DEMO).reshape(-1)
        base = batch.get(k.action_base)
        critics = loss.qvalue_network_params.detach()[:1]

        def q1(action):
            inputs = [action if key == k.action else batch.get(key)
                      for key in loss.qvalue_network.in_keys]
            if isinstance(loss._vmap_qvalue_network00, _EnsembleCritics):
                return loss.qvalue_network.module.forward_ensemble(
                    critics.get("module"), *[x.unsqueeze(0) for x in inputs])[0].squeeze(-1)
            with critics[0].to_module(loss.qvalue_network, preserve_module_state=False):
                return loss.qvalue_network.module(*inputs).squeeze(-1)

        executed = torch.clamp(base + residual, loss.min_action, loss.max_action)
        q_residual = q1(executed)
        loss_rl = -q_residual.mean()
        loss_bc = loss.lambda_bc * loss._bc_term(batch, residual, None)
        grad_rl = torch.autograd.grad(loss_rl, params, retain_graph=True, allow_unused=True)
        grad_bc = torch.autograd.grad(loss_bc, params, allow_unused=True)
        flat_rl, flat_bc = (torch.cat([(g if g is not None else torch.zeros_like(p)).reshape(-1)
                                       for g, p in zip(grads, params)])
                            for grads in (grad_rl, grad_bc))
        with torch.no_grad():
            gain = (q_residual - q1(base.clamp(loss.min_action, loss.max_action)))[~demo]
            norms = flat_rl.norm(), flat_bc.norm()
            cos = (flat_rl @ flat_bc / (norms[0] * norms[1])).item() \
                if norms[0] > 0 and norms[1] > 0 else math.nan
            absolute = residual.abs().mean(-1)
            return {"update": self.learner.updates, "transitions": self.transitions(),
                    "residual_online": absolute[~demo].mean().item(),
                    "residual_demo": absolute[demo].mean().item(),
                    "q_gain": gain.mean().item(), "grad_rl": norms[0].item(),
                    "grad_bc": norms[1].item(), "grad_cos": cos}


def run_one(recipe: str, overrides: list[str], seed: int, minutes: float, every: int,
            folder: pathlib.Path) -> tuple[list[dict], list[dict]]:
    metrics, diagnostics = folder / "metrics.csv", folder / "diagnostics.csv"
    if diagnostics.is_file():  # finished before
        return _read(metrics), _read(diagnostics)
    module, values = recipes.resolve(recipe)
    config = TrainConfig.from_overrides(
        [f"seed={seed}", f"budget_minutes={minutes}", "evaluation.every_minutes=1",
         *overrides], base=values).with_absolute_paths()
    torch.set_num_threads(config.threads)
    setup = module.build(config, progress=True)
    counted = {"transitions": 0}
    probed = ProbedLearner(setup.learner, every, lambda: counted["transitions"])
    setup.learner = probed
    buffers_extend = setup.buffers.extend

    def extend(batch):  # the transitions stored so far, for the probe rows
        counted["transitions"] += batch.shape[0]
        return buffers_extend(batch)

    setup.buffers.extend = extend
    if folder.exists():
        files.remove(folder)  # an unfinished run: start it again
    rows = train.train(setup, config, folder, recipe=recipe)
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=COLUMNS)
    writer.writeheader()
    writer.writerows(probed.rows)
    files.atomic_write_text(diagnostics, buffer.getvalue())
    return rows, _read(diagnostics)


def _read(path: pathlib.Path) -> list[dict]:
    with open(path, newline="") as handle:
        return [{key: float(value) if value not in ("", None) else math.nan
                 for key, value in row.items()} for row in csv.DictReader(handle)]


def summary(runs: dict[int, tuple[list[dict], list[dict]]]) -> str:
    """Per minute: success per seed, the mean |a_res| the policy executed in that point's
    evaluation episodes (``metrics.csv``'s ``mean_abs_residual``, mean over seeds), then
    the probes' means (over seeds) in the minute before that point."""
    lines = ["| minute | success per seed (%) | evaluation's mean |a_res| | actor's mean |a_res| "
             "online / demo | Q1 gain | critic loss | |grad RL| / |grad BC| | cos |",
             "|---|---|---|---|---|---|---|---|"]
    minutes = sorted({round(float(r["simulated_minutes"]), 6) for rows, _ in runs.values()
                      for r in rows})
    for minute in minutes:
        at = [next((r for r in rows if round(float(r["simulated_minutes"]), 6) == minute),
                   None) for rows, _ in runs.values()]
        success = [100 * float(r["success_rate"]) if r else math.nan for r in at]
        evaluated = [float(r["mean_abs_residual"]) for r in at
                    if r and r["mean_abs_residual"] not in ("", None)
                    and not math.isnan(float(r["mean_abs_residual"]))]
        window = [d for _, probes in runs.values() for d in probes
                  if minute - 1 < d["transitions"] / TRANSITIONS_PER_MINUTE <= minute]

        def mean(name):
            values = [d[name] for d in window if not math.isnan(d[name])]
            return statistics.mean(values) if values else math.nan

        lines.append(
            f"| {minute:g} | {' / '.join(f'{s:.0f}' for s in success)} | "
            f"{statistics.mean(evaluated) if evaluated else math.nan:.3f} | "
            f"{mean('residual_online'):.3f} / {mean('residual_demo'):.3f} | "
            f"{mean('q_gain'):+.3f} | {mean('loss_qvalue'):.3f} | "
            f"{mean('grad_rl'):.3f} / {mean('grad_bc'):.3f} | {mean('grad_cos'):+.2f} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--recipe", default="res_hil")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--minutes", type=float, default=4.0,
                        help="simulated minutes per run (default: %(default)s)")
    parser.add_argument("--probe-every", type=int, default=50,
                        help="updates between probes (default: %(default)s)")
    parser.add_argument("--variant", action="append", default=[], metavar="NAME=K=V[,K=V]",
                        help="another row of runs with these values (repeatable)")
    parser.add_argument("--out", default="runs/first_minutes", help="runs and results")
    parser.add_argument("overrides", nargs="*", help="key=value for every run (after --)")
    args = parser.parse_args()
    if args.probe_every < 1 or args.minutes <= 0:
        parser.error("--probe-every must be >= 1 and --minutes > 0")
    for item in args.overrides:
        if "=" not in item:
            parser.error(f"after --, give key=value config values, got {item!r}")
    variants = {"default": []}
    for item in args.variant:
        name, sep, values = item.partition("=")
        if not sep or not name or "=" not in values:
            parser.error(f"--variant takes NAME=KEY=VALUE[,KEY=VALUE], got {item!r}")
        variants[name] = values.split(",")
    out = pathlib.Path(args.out) / args.recipe
    out.mkdir(parents=True, exist_ok=True)
    # one benchmark process per folder: another would restart the run this one trains
    lock = (out / ".first_minutes.lock").open("a")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise SystemExit(f"{out} is in use by another first_minutes.py") from None
    for name, values in variants.items():
        runs = {seed: run_one(args.recipe, [*args.overrides, *values], seed, args.minutes,
                              args.probe_every, out / name / f"seed{seed}")
                for seed in args.seeds}
        print(f"\n{args.recipe}, {name}{' (' + ', '.join(values) + ')' if values else ''}, "
              f"seeds {' / '.join(map(str, args.seeds))}")
        print(summary(runs))


if __name__ == "__main__":
    main()
