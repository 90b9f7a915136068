"""The paper's comparisons in simulation: a grid of tasks x methods x seeds, run with
``reshil train``, then its tables (success after 10 minutes, final success, cycle time, the
component ablation) as markdown and its figures (success and intervention ratio against
simulated minutes, one line per method, the ACT-20/100 levels dashed).

    python benchmarks/paper_tables.py --grid ablation                    # easy, 4 variants
    python benchmarks/paper_tables.py --grid methods --tasks peg_in_hole_easy peg_in_hole_hard
    python benchmarks/paper_tables.py --grid methods --tables-only        # from what is there
    python benchmarks/paper_tables.py --grid methods --status             # what is left, CPU h
    python benchmarks/paper_tables.py --rebuild results                   # every kept grid

Each run writes its own folder, OUT/TASK/METHOD/seed-S (``reshil train``'s run folder:
metrics.csv is the run's CSV; its output goes to OUT/logs/). A grid resumes: finished runs are
skipped, runs with a checkpoint continue with ``--resume``, the rest start. Runs go to a
pool of ``--workers`` worker processes on this machine (one ``reshil train`` process each,
one torch thread each), or, with ``--ray ADDRESS`` (``--ray local`` starts one), to Ray
tasks of one CPU each; the OUT folder must then be on a filesystem every node sees.

Budgets are the paper's: for the methods ``reshil train``'s defaults, 20 simulated minutes
on peg-in-hole easy and 45 on the other tasks; for the ablation 30 (``ABLATION_MINUTES``).
The grids share run folders: the ablation resumes a finished 20-minute run to 30, and the
methods tables read it at 20. The "after 10 minutes" table reads the evaluation at 10
minutes of the same runs. Key=value overrides after ``--`` go to every run, e.g.
``-- obs=pixels`` for the paper's camera observations; the tables say which mode their
runs observed.

A ``--keep`` folder also gets a ``grid.json`` saying which grid and tasks it holds (and the
docs' copy of its figures, from ``--figures``), so that ``--rebuild ROOT`` rebuilds the
tables and figures of every kept grid under ROOT, from the committed files alone.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import functools
import json
import os
import pathlib
import statistics
import sys
import time

from reshil import files
from reshil.config import TRANSITIONS_PER_MINUTE, TrainConfig
from reshil.encoder import load_encoder
from reshil.grid import execute
from reshil.run_folder import RunFolder

LABELS = {
    "act": "ACT (20 demos)", "act_100": "ACT (100 demos)", "hil_serl": "HIL-SERL",
    "resfit": "ResFiT (100 demos)", "naive_res_hil": "Naive Res-HIL", "res_hil": "Res-HIL",
    "res_hil_no_zero_init": "w/o zero initialization",
    "res_hil_no_shaping": "w/o reward shaping", "res_hil_no_bc": "w/o BC loss",
}
GRIDS = {
    "methods": ["act", "act_100", "hil_serl", "resfit", "naive_res_hil", "res_hil"],
    "ablation": ["res_hil", "res_hil_no_zero_init", "res_hil_no_shaping", "res_hil_no_bc"],
}
FROZEN = ("act", "act_100")  # evaluated, not trained: dashed levels in the figures
# The paper's ablation ran 30 minutes ("not converged within 30 minutes"); the methods
# tables read each task's own budget (reshil.config.paper_budget_minutes).
ABLATION_MINUTES = 30.0
BUDGET_KEYS = ("budget_minutes", "budget_transitions_override")
REPO = pathlib.Path(__file__).resolve().parents[1]  # where a committed encoder file is read
CONVERGED = 0.95  # "time to convergence": the first evaluation at or above this success

# The paper's numbers (its Tables I-III and the ablation table), percent and seconds.
_TASKS = ("peg_in_hole_easy", "peg_in_hole_hard", "vent_insertion", "cable_2cam", "cable_3cam")


def _row(*values):
    return {task: value for task, value in zip(_TASKS, values) if value is not None}


PAPER = {
    "after_10": {"hil_serl": _row(90, 30, 10, 0, 0), "resfit": _row(0, 0, 0, 0, 0),
                 "naive_res_hil": _row(12, 0, 0, 0, 0), "res_hil": _row(100, 64, 50, 66, 92)},
    # HIL-SERL's vent: 84 under the strict criterion, 100 counting a lid pushed through
    # (the footnote; "final_lenient")
    "final": {"act": _row(36, 28, 44, 46, 70), "act_100": _row(84, 60, 80, 80, 92),
              "hil_serl": _row(100, 94, 84, 0, 0), "resfit": _row(4, 0, 0, 0, 0),
              "naive_res_hil": _row(24, 12, 12, 0, 0), "res_hil": _row(100, 96, 100, 88, 100)},
    "cycle": {"act": _row(6.37, 8.17, 6.79, 7.40, 9.90),
              "act_100": _row(2.88, 5.70, 6.00, 6.64, 7.95),
              "hil_serl": _row(2.21, 2.65, 2.04),
              "res_hil": _row(2.67, 3.40, 5.98, 7.01, 8.26)},
    # the cycle-time table's last column: the mean over the five tasks (none for HIL-SERL,
    # which solves neither cable task)
    "cycle_average": {"act": 7.73, "act_100": 5.83, "res_hil": 5.46},
    "final_lenient": {"hil_serl": {"vent_insertion": 100}},
    # (success %, minutes to convergence; None: not converged in the paper's 30 minutes)
    "ablation": {"res_hil": (100, 8), "res_hil_no_zero_init": (100, 16),
                 "res_hil_no_shaping": (92, None), "res_hil_no_bc": (20, None)},
}


# ---------------------------------------------------------------------------- the grid

@dataclasses.dataclass(frozen=True)
class Run:
    task: str
    method: str
    seed: int

    def folder(self, out: pathlib.Path) -> pathlib.Path:
        return out / self.task / self.method / f"seed-{self.seed}"

    def log(self, out: pathlib.Path) -> pathlib.Path:
        """Its output (beside the run folder, which a fresh start replaces)."""
        return out / "logs" / f"{self.task}-{self.method}-seed-{self.seed}.log"


def grid_budget(grid: str, task: str, overrides: list[str]) -> int:
    """The transitions a grid's runs on ``task`` must reach: the paper's budget for the
    task (``--grid methods``) or ``ABLATION_MINUTES`` (``--grid ablation``), unless the
    overrides set a budget."""
    defaults = [f"budget_minutes={ABLATION_MINUTES:g}"] if grid == "ablation" else []
    chosen = [item for item in overrides if item.split("=", 1)[0] in BUDGET_KEYS]
    return TrainConfig.from_overrides([f"task={task}", *defaults, *chosen]).budget_transitions()


def status(run_dir: pathlib.Path, budget: int | None = None) -> str:
    """``done`` (metrics reach ``budget`` transitions; None: the run's own budget),
    ``partial`` (a checkpoint to resume from: a stopped run, or a finished one that a longer
    budget extends) or ``missing``."""
    folder = RunFolder(run_dir)
    try:
        saved = folder.read_config()
    except FileNotFoundError:
        return "missing"
    rows = folder.read_metrics()
    if budget is None:
        budget = TrainConfig.from_dict(saved["config"]).budget_transitions()
    if rows and rows[-1]["transitions"] >= budget:
        return "done"
    return "partial" if folder.latest_checkpoint() is not None else "missing"


def command(run: Run, out: pathlib.Path, overrides: list[str],
            budget: int | None = None) -> list[str]:
    """The ``reshil train`` command line that makes (or continues) ``run`` up to ``budget``
    transitions (None: the budget the overrides give); a run that stopped short of it
    resumes, with its budget extended where it was shorter (the same run as one started with
    the longer budget: ``tests/test_train.py``)."""
    run_dir = run.folder(out)
    train = [sys.executable, "-m", "reshil.cli", "train"]
    if status(run_dir, budget) == "partial":
        saved = TrainConfig.from_dict(RunFolder(run_dir).read_config()["config"])
        extend = []
        if budget is not None and budget > saved.budget_transitions():
            extend = [f"budget_transitions_override={budget}"
                      if saved.budget_transitions_override > 0 or
                      budget % TRANSITIONS_PER_MINUTE else
                      f"budget_minutes={budget // TRANSITIONS_PER_MINUTE}"]
        return [*train, "--resume", str(run_dir), *extend, "--quiet"]
    return [*train, run.method, f"task={run.task}", f"seed={run.seed}", "threads=1",
            *overrides, "--out", str(run_dir), "--overwrite", "--quiet"]


KEPT_FILES = ("metrics.csv", "config.json", "timing.json")  # what --keep copies of a run


def keep(run: Run, out: pathlib.Path, results: pathlib.Path) -> list[pathlib.Path]:
    """Copies a finished run's ``KEPT_FILES`` to the same place under ``results``: what the
    tables and figures rebuild from, small enough to commit (the run folder's checkpoints
    and buffers stay behind)."""
    return [files.atomic_copy(run.folder(out) / name, run.folder(results) / name)
            for name in KEPT_FILES if (run.folder(out) / name).is_file()]


def run_grid(runs: list[Run], out: pathlib.Path, overrides: list[str], *, workers: int,
             ray_address: str | None = None, progress: bool = True,
             budgets: dict[str, int] | None = None,
             results_folder: pathlib.Path | None = None) -> dict[Run, dict]:
    """Runs what is missing of ``runs`` (skips finished ones, resumes partial ones), each
    up to its task's budget in ``budgets`` (transitions; None: the overrides' budget);
    with ``results_folder``, each run that finishes is kept there as it finishes
    (``keep``)."""
    budgets = budgets or {}
    todo = [run for run in runs if status(run.folder(out), budgets.get(run.task)) != "done"]
    skipped = len(runs) - len(todo)
    if skipped:
        print(f"{skipped} of {len(runs)} runs already finished: skipped")
    jobs = {run: (command(run, out, overrides, budgets.get(run.task)), str(run.log(out)))
            for run in todo}
    results: dict[Run, dict] = {}
    from tqdm import tqdm

    bar = tqdm(total=len(todo), desc="grid", unit="run", disable=not progress)

    def finish(run: Run, result: dict) -> None:
        results[run] = result
        if results_folder is not None and result["returncode"] == 0 and \
                status(run.folder(out), budgets.get(run.task)) == "done":
            keep(run, out, results_folder)
        bar.update(1)

    if ray_address is not None:
        import ray  # optional: pip install "reshil[ray]"

        ray.init(address=None if ray_address == "local" else ray_address,
                 ignore_reinit_error=True)
        remote = ray.remote(num_cpus=1)(execute)
        pending = {remote.remote(*job): run for run, job in jobs.items()}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            finish(pending.pop(ready[0]), ray.get(ready[0]))
    else:
        # Each run is its own `reshil train` process; threads only wait on them.
        with concurrent.futures.ThreadPoolExecutor(max_workers=workers) as pool:
            futures = {pool.submit(execute, *job): run for run, job in jobs.items()}
            for future in concurrent.futures.as_completed(futures):
                finish(futures[future], future.result())
    bar.close()
    failed = [run for run, result in results.items() if result["returncode"] != 0]
    for run in failed:
        print(f"FAILED: {run} (see {run.log(out)})", file=sys.stderr)
    return results


def _progress(run_dir: pathlib.Path) -> tuple[int, dict[str, float], float | None]:
    """The transitions a run folder's metrics reached (0: none yet), its training's
    seconds per transition so far (timing.json): ``cpu`` where it counted its CPU
    seconds, ``wall`` where it has a wall clock; and its CPU seconds (None: not counted)."""
    rows = RunFolder(run_dir).read_metrics()
    path = run_dir / "timing.json"
    timing = files.read_json(path, what="the run's timing") if path.is_file() else {}
    transitions = timing.get("transitions") or 0
    rates = {kind: timing[f"{kind}_s"] / transitions for kind in ("cpu", "wall")
             if transitions > 0 and timing.get(f"{kind}_s") is not None}
    return (rows[-1]["transitions"] if rows else 0), rates, timing.get("cpu_s")


def grid_status(runs: list[Run], out: pathlib.Path, budgets: dict[str, int]) -> str:
    """What ``run_grid`` would still run, per task and method, as a markdown table: seeds
    finished, stopped (with how far they got) and not started, the CPU minutes its runs
    have spent (timing.json's ``cpu_s``; ``+``: some ran before it was counted, or have no
    timing; ``?``: none counted) and the CPU minutes left.

    The estimate is the transitions left times a median of seconds per transition of the
    grid's runs (timing.json), the first of: the same task and method's CPU seconds
    (``cpu_s``, whatever else shared the machine), the method's CPU seconds on the other
    tasks (marked ``*``), then the same two from wall clocks (marked ``<=``: a wall clock
    also counts the time a run waited or was stopped, so it bounds the cost from above).
    The ACT rows' cost is their base's pretraining, which no run folder records: "?"."""
    rates: dict[tuple[str, str, str], list[float]] = {}
    cells: dict[tuple[str, str], dict] = {}
    for run in runs:
        reached, measured, cpu = _progress(run.folder(out))
        for kind, rate in measured.items():
            rates.setdefault((kind, run.task, run.method), []).append(rate)
            rates.setdefault((kind, "*", run.method), []).append(rate)
        budget = budgets.get(run.task) or TrainConfig(task=run.task).budget_transitions()
        state = status(run.folder(out), budgets.get(run.task))
        cell = cells.setdefault((run.task, run.method), {
            "done": [], "partial": [], "missing": [], "left": 0, "spent": 0.0,
            "uncounted": False})
        cell[state].append(f"s{run.seed}" + (f" ({reached / TRANSITIONS_PER_MINUTE:g} min)"
                                             if state == "partial" and reached else ""))
        if state != "done":
            cell["left"] += budget - (reached if state == "partial" else 0)
        if state != "missing" and run.method not in FROZEN:
            cell["spent"] += (cpu or 0.0) / 60
            cell["uncounted"] |= cpu is None
    lines = ["| task | method | finished | stopped (reached) | not started | CPU minutes spent "
             "| CPU minutes left |", "|---|---|---|---|---|---|---|"]
    total, unknown = 0.0, 0
    for (task, method), cell in cells.items():
        sources = [(kind, where) for kind in ("cpu", "wall") for where in (task, "*")
                   if (kind, where, method) in rates]
        ran = cell["done"] or cell["partial"]
        spent = ("-" if method in FROZEN or not ran else
                 "?" if cell["uncounted"] and not cell["spent"] else
                 f"{cell['spent']:.0f}" + ("+" if cell["uncounted"] else ""))
        if not cell["left"]:
            estimate = "0"
        elif method in FROZEN or not sources:
            estimate, unknown = "?", unknown + 1
        else:
            kind, where = sources[0]
            minutes = cell["left"] * statistics.median(rates[kind, where, method]) / 60
            total += minutes
            estimate = ("<= " if kind == "wall" else "") + f"{minutes:.0f}" + \
                ("*" if where == "*" else "")
        lines.append(f"| {task} | {method} | {', '.join(cell['done']) or '-'} | "
                     f"{', '.join(cell['partial']) or '-'} | "
                     f"{', '.join(cell['missing']) or '-'} | "
                     f"{spent} | {estimate} |")
    lines.append(f"\nAbout {total / 60:.1f} CPU hours left, estimated as above (one run per "
                 "core: divide by --workers for the wall time)" +
                 (f", plus {unknown} cell(s) of unknown cost (?)" if unknown else "") + ".")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- tables

Runs = dict[int, list[dict]]  # one method on one task: each finished seed's metric rows


def finished(out: pathlib.Path, tasks: list[str], methods: list[str], seeds: list[int],
             budgets: dict[str, int] | None = None):
    """(task, method, seed, run folder) of each run that reached its task's budget in
    ``budgets`` (transitions), or its own budget where ``budgets`` has none."""
    budgets = budgets or {}
    for task in tasks:
        for method in methods:
            for seed in seeds:
                run_dir = Run(task, method, seed).folder(out)
                if status(run_dir, budgets.get(task)) == "done":
                    yield task, method, seed, RunFolder(run_dir)


def load(out: pathlib.Path, tasks: list[str], methods: list[str], seeds: list[int],
         budgets: dict[str, int] | None = None) -> dict[tuple[str, str], Runs]:
    """The metric rows of every finished run (``finished``), by (task, method), then by
    seed; a run trained longer than its task's budget in ``budgets`` (for another grid) is
    read up to that budget."""
    budgets = budgets or {}
    found: dict[tuple[str, str], Runs] = {}
    for task, method, seed, folder in finished(out, tasks, methods, seeds, budgets):
        rows, budget = _with_final_eval(folder), budgets.get(task)
        found.setdefault((task, method), {})[seed] = \
            rows if budget is None else [row for row in rows if row["transitions"] <= budget]
    return found


FINAL_EVAL = "final-eval.json"  # `reshil eval --policy run:DIR --json` of the final policy


def _with_final_eval(folder: RunFolder) -> list[dict]:
    """The run's metric rows; where its last row lacks a metric that a later reshil logs
    (a run from before it existed) and the folder holds ``final-eval.json``, the last row
    takes that metric from it. Only if the file evaluated the same policy on the same
    episodes: its transitions and strict success must be the last row's, else an error."""
    rows = folder.read_metrics()
    path = folder.path / FINAL_EVAL
    if not rows or not path.is_file():
        return rows
    final, last = files.read_json(path, what="the final policy's evaluation"), rows[-1]
    if (final["transitions"], final["success_rate"]) != (last["transitions"],
                                                       last["success_rate"]):
        raise ValueError(
            f"{path}: evaluated {final['transitions']} transitions at "
            f"{final['success_rate']:.0%}, the run's last row has {last['transitions']} "
            f"at {last['success_rate']:.0%}: not the final evaluation's episodes")
    missing = {key: final[key] for key in ("success_rate_lenient",)
               if last.get(key) is None and key in final}
    return rows[:-1] + [{**last, **missing}] if missing else rows


def compute_table(out: pathlib.Path, tasks: list[str], methods: list[str], seeds: list[int],
                  budgets: dict[str, int] | None = None) -> str:
    """The CPU minutes of each finished run's training process (timing.json's ``cpu_s``),
    the cost of a cell whatever else shared the machine or how long the run was stopped:
    a wall clock counts both. A run extended for another grid counts its extension; "-":
    a run from before the count (or resumed from a checkpoint from before it)."""
    cpu: dict[tuple[str, str], dict[int, float | None]] = {}
    for task, method, seed, folder in finished(out, tasks, methods, seeds, budgets):
        path = folder.path / "timing.json"
        seconds = (files.read_json(path, what="the run's timing").get("cpu_s")
                   if path.is_file() else None)
        cpu.setdefault((task, method), {})[seed] = None if seconds is None else seconds / 60
    return _table("CPU minutes per run (the training process, all its threads)", tasks,
                  [m for m in methods if m not in FROZEN], lambda task, method:
                  cpu.get((task, method)), None, percent=False)


def provenance(out: pathlib.Path, tasks: list[str], methods: list[str], seeds: list[int],
               budgets: dict[str, int] | None = None) -> str:
    """Which commits, dates and machines the finished runs ran at, from their config.json
    (start and resumes); runs from before reshil recorded it are counted apart."""
    commits, dates, machines, unrecorded = set(), set(), set(), 0
    for *_, folder in finished(out, tasks, methods, seeds, budgets):
        record = folder.read_config().get("provenance")
        parts = [] if record is None else [record["started"], *record["resumed"]]
        parts = [part for part in parts if part is not None]
        if not parts:
            unrecorded += 1
        for part in parts:
            commit = (part["commit"] or "no git checkout")[:7]
            commits.add(commit + (" (modified)" if part["tree"] == "modified" else ""))
            dates.add(part["utc"][:10])
            machine, features = part["machine"], part["machine"].get("cpu_features")
            machines.add(f"{machine['cpu']}, {machine['cores']} cores" +
                         ("" if features is None else f", {features['capability']}"))
    if not commits and not unrecorded:
        return "none finished"
    said = []
    if commits:
        said.append(f"commits {', '.join(sorted(commits))}; dates {', '.join(sorted(dates))}; "
                    f"machines: {'; '.join(sorted(machines))}")
    if unrecorded:
        said.append(f"{unrecorded} run(s) from before config.json recorded this (their "
                    "folder's README says where they ran)")
    return ". ".join(said)


def observation_modes(out: pathlib.Path, tasks: list[str], methods: list[str],
                      seeds: list[int], budgets: dict[str, int] | None = None) -> str:
    """What the finished runs observed, from their config.json: "state", or "pixels
    (84 px, encoder FINGERPRINT)"; several modes joined if the grid mixes them."""
    modes = set()
    for *_, folder in finished(out, tasks, methods, seeds, budgets):
        saved = folder.read_config()
        config = TrainConfig.from_dict(saved["config"])
        modes.add("state" if config.obs == "state" else
                  f"pixels ({config.image_size} px, encoder {_encoder_name(saved, config)})")
    return ", ".join(sorted(modes)) or "none finished"


def _encoder_name(saved: dict, config: TrainConfig) -> str:
    """A pixel run's encoder by its fingerprint (what the caches name it by): as its
    config.json records it, or, for a run from before config.json recorded it, as the
    weights file it names gives it, read from this checkout's copy of that file. So the
    runs of one encoder group together whichever way they were recorded. A run whose file
    is not here is named by the file."""
    recorded = (saved.get("observation") or {}).get("encoder")
    if recorded:
        return recorded
    if not config.encoder.weights:
        return "default"
    named = _encoder_file(config.encoder.weights)
    here = pathlib.Path(named) if pathlib.Path(named).is_absolute() else REPO / named
    return _fingerprint_of(here) if here.is_file() else named


@functools.cache
def _fingerprint_of(path: pathlib.Path) -> str:
    return load_encoder(path).fingerprint()


def _encoder_file(weights: str) -> str:
    """A weights file as the repository names it: two grids in two checkouts that read
    ``/a/results/encoders/E/encoder.pt`` and ``/b/results/encoders/E/encoder.pt`` read
    the same committed file."""
    parts = pathlib.PurePath(weights).parts
    for at in range(len(parts) - 1):
        if parts[at:at + 2] == ("results", "encoders"):
            return str(pathlib.PurePath(*parts[at:]))
    return weights


def at_minutes(rows: list[dict], minutes: float) -> dict | None:
    """The evaluation at ``minutes`` simulated minutes (None if the run has none there)."""
    target = round(minutes * TRANSITIONS_PER_MINUTE)
    return next((row for row in rows if row["transitions"] == target), None)


def mean_curve(runs: list[list[dict]], column: str) -> list[tuple[float, float]]:
    """(minutes, mean over seeds) at the evaluation points every seed has."""
    return [(minutes, mean) for minutes, mean, _, _ in spread_curve(runs, column)]


def spread_curve(runs: list[list[dict]], column: str
                 ) -> list[tuple[float, float, float, float]]:
    """(minutes, mean, lowest, highest over seeds) at the evaluation points every seed
    has; a point where no seed has a value (the first row's intervention ratio) is left
    out, not drawn as 0."""
    points = set.intersection(*[{row["transitions"] for row in rows} for rows in runs]) \
        if runs else set()
    curve = []
    for transitions in sorted(points):
        values = [next(r[column] for r in rows if r["transitions"] == transitions)
                  for rows in runs]
        values = [v for v in values if v is not None]
        if values:
            curve.append((transitions / TRANSITIONS_PER_MINUTE, statistics.mean(values),
                          min(values), max(values)))
    return curve


def _number(value: float | None, *, percent: bool, decimals: int = 2) -> str:
    return ("-" if value is None else f"{100 * value:.0f}" if percent else
            f"{value:,.{decimals}f}")


def _cell(values: dict[int, float | None], *, percent: bool, paper=None,
          decimals: int = 2) -> str:
    """The mean over the seeds that have a value, then each seed's value ("-": none, e.g.
    a cycle time with no success), then the paper's."""
    def show(value):
        return _number(value, percent=percent, decimals=decimals)

    present = [v for v in values.values() if v is not None]
    shown = show(statistics.mean(present)) if present else "-"
    if values:
        shown += " (" + ", ".join(f"s{seed} {show(value)}" for seed, value in
                                  sorted(values.items())) + ")"
    if paper is not None:
        shown += f" [paper {paper}]"
    return shown


def _table(title: str, tasks: list[str], methods: list[str], value, paper_key: str | None,
           *, percent: bool = True, average: bool = False, decimals: int = 2) -> str:
    """One markdown table, a row per method and a column per task. ``average`` adds the
    mean over the tasks of the per-task means, for a method with a value on every task
    (the paper's five-task average beside it when all five are shown)."""
    average = average and len(tasks) > 1
    header = [*tasks, "average over these tasks"] if average else tasks
    lines = [f"**{title}**", "", "| Method | " + " | ".join(header) + " |",
             "|---|" + "---|" * len(header)]
    for method in methods:
        cells, means = [], []
        for task in tasks:
            values = value(task, method)
            paper = PAPER.get(paper_key, {}).get(method, {}).get(task) if paper_key else None
            cells.append(_cell(values, percent=percent, paper=paper, decimals=decimals)
                         if values is not None else "not run")
            present = [v for v in (values or {}).values() if v is not None]
            means.append(statistics.mean(present) if present else None)
        if average:
            paper = (PAPER.get(f"{paper_key}_average", {}).get(method)
                     if set(tasks) == set(_TASKS) else None)
            average_cell = _number(None if None in means else statistics.mean(means),
                                   percent=percent, decimals=decimals)
            cells.append(average_cell + ("" if paper is None else f" [paper {paper}]"))
        lines.append(f"| {LABELS.get(method, method)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _per_seed(data: dict[tuple[str, str], Runs], task: str, method: str,
              select) -> dict[int, float | None] | None:
    """``select(rows)`` of each finished seed of ``method`` on ``task``; None: none ran."""
    runs = data.get((task, method))
    return {seed: select(rows) for seed, rows in runs.items()} if runs else None


def _at_10(rows: list[dict]) -> float | None:
    row = at_minutes(rows, 10.0)
    return None if row is None else row["success_rate"]


def _human(row: dict) -> float | None:
    """The human transitions up to ``row``, from its ratio over the run."""
    ratio = row.get("intervention_ratio")
    return None if ratio is None else ratio * row["transitions"]


def _ratio_first_2(rows: list[dict]) -> float | None:
    """The intervention ratio over the first 2 simulated minutes (the row there)."""
    row = at_minutes(rows, 2.0)
    return None if row is None else row.get("intervention_ratio")


def _ratio_last_2(rows: list[dict]) -> float | None:
    """The intervention ratio from the last row at least 2 simulated minutes before the
    last to the last: the last 2 minutes where an evaluation fell then (a 20-minute run:
    18-20), else a little more (a 45-minute run, its rows at 42, 44 and 45: 42-45)."""
    last = rows[-1]
    start = [row for row in rows
             if row["transitions"] <= last["transitions"] - 2 * TRANSITIONS_PER_MINUTE]
    if not start or _human(last) is None or _human(start[-1]) is None:
        return None
    return ((_human(last) - _human(start[-1]))
            / (last["transitions"] - start[-1]["transitions"]))


def tables(data: dict[tuple[str, str], Runs], tasks: list[str], methods: list[str]) -> str:
    """The paper's tables as markdown: mean over seeds, each seed's value, the paper's in
    brackets."""
    def success_10(task, method):
        return _per_seed(data, task, method, _at_10)

    def success_final(task, method):
        return _per_seed(data, task, method, lambda rows: rows[-1]["success_rate"])

    def lenient_final(task, method):
        return _per_seed(data, task, method, lambda rows: rows[-1].get("success_rate_lenient"))

    def cycle(task, method):
        return _per_seed(data, task, method, lambda rows: rows[-1]["mean_cycle_time_s"])

    def ratio(select):
        return lambda task, method: _per_seed(data, task, method, select)

    trained = [m for m in methods if m not in FROZEN]
    parts = [
        _table("Success after 10 simulated minutes (%)", tasks, trained, success_10,
               "after_10"),
        _table("Final success (%); ACT without online fine-tuning", tasks, methods,
               success_final, "final"),
        _table("Cycle time of successful episodes (s), final evaluation", tasks, methods,
               cycle, "cycle", percent=False, average=True),
        _table("Intervention ratio over the run (the operator's share of the collected "
               "transitions)", tasks, trained,
               ratio(lambda rows: rows[-1].get("intervention_ratio")), None, percent=False,
               decimals=3),
        _table("Intervention ratio in the first 2 simulated minutes", tasks, trained,
               ratio(_ratio_first_2), None, percent=False, decimals=3),
        _table("Intervention ratio in the last 2 simulated minutes (on a 45-minute run, "
               "whose last evaluations fall at 42, 44 and 45, the last 3: 42-45)", tasks,
               trained, ratio(_ratio_last_2), None, percent=False, decimals=3),
        _table("Human transitions over the run (cumulative)", tasks, trained,
               ratio(lambda rows: _human(rows[-1])), None, percent=False, decimals=0),
    ]
    lenient = [task for task in tasks if task == "vent_insertion"]
    if lenient:  # "-": a run from before the metric existed, without a final-eval.json
        parts.append(_table("Final success counting a lid pushed through the opening (%), "
                            "the paper's footnote", lenient, trained, lenient_final,
                            "final_lenient"))
    return "\n\n".join(parts)


ONLINE = ("hil_serl", "resfit", "naive_res_hil", "res_hil")  # the tables' trained methods
CABLE_TASKS = ("cable_2cam", "cable_3cam")


def _best_after_10(rows):
    res_hil, others = _at_10(rows["res_hil"]), [_at_10(rows[m]) for m in ONLINE if m != "res_hil"]
    return None if None in (res_hil, *others) else res_hil >= max(others)


def _at_or_above_act_100(rows):
    return rows["res_hil"][-1]["success_rate"] >= rows["act_100"][-1]["success_rate"]


def _hil_serl_fails(rows):
    return rows["hil_serl"][-1]["success_rate"] == 0.0


def _fewer_interventions(rows):
    res_hil, hil_serl = (rows[m][-1]["intervention_ratio"] for m in ("res_hil", "hil_serl"))
    return None if None in (res_hil, hil_serl) else res_hil < hil_serl


def _faster_than_its_base(rows):
    final, base = rows["res_hil"][-1]["mean_cycle_time_s"], rows["res_hil"][0]["mean_cycle_time_s"]
    # no success at the end: no cycle time, so not below; a base with no success has none to
    # compare with (None: cannot tell)
    return None if base is None else final is not None and final < base


# The paper's claims as checks of one seed: (claim, the tasks it speaks of (None: all), the
# methods whose same-seed runs it reads, holds(rows by method) -> True / False / None).
CLAIMS = [
    ("Res-HIL at or above every other online method after 10 minutes", None, ONLINE,
     _best_after_10),
    ("Res-HIL's final success at or above ACT (100 demos)", None, ("res_hil", "act_100"),
     _at_or_above_act_100),
    ("HIL-SERL fails the cable tasks (final success 0%)", CABLE_TASKS, ("hil_serl",),
     _hil_serl_fails),
    ("Res-HIL's intervention ratio over the run below HIL-SERL's", None,
     ("res_hil", "hil_serl"), _fewer_interventions),
    ("Res-HIL's final cycle time below its ACT-20 base's (its run's 0-minute evaluation)",
     None, ("res_hil",), _faster_than_its_base),
]


def claims_table(data: dict[tuple[str, str], Runs], tasks: list[str],
                 seeds: list[int]) -> str:
    """Whether each of the paper's claims holds, per task and per seed: a seed's check
    reads the same seed's run of every method it compares ("not run": one is missing;
    "n/a": the claim does not speak of the task)."""
    lines = ["**The paper's claims, per seed** (seed s of each method compared; \"?\": "
             "cannot tell)", "", "| Claim | " + " | ".join(tasks) + " |",
             "|---|" + "---|" * len(tasks)]
    for claim, about, needs, holds in CLAIMS:
        cells = []
        for task in tasks:
            if about is not None and task not in about:
                cells.append("n/a")
                continue
            verdicts = {}
            for seed in seeds:
                runs = {m: data.get((task, m), {}).get(seed) for m in needs}
                if None in runs.values():
                    verdicts[seed] = "not run"
                    continue
                verdict = holds(runs)
                verdicts[seed] = "?" if verdict is None else "yes" if verdict else "no"
            known = [v for v in verdicts.values() if v in ("yes", "no")]
            per_seed = ", ".join(f"s{seed} {v}" for seed, v in verdicts.items())
            cells.append(f"{known.count('yes')} of {len(known)} ({per_seed})" if known
                         else f"cannot tell ({per_seed})" if "?" in verdicts.values()
                         else "not run")
        lines.append(f"| {claim} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def convergence_minutes(runs: Runs) -> float | None:
    """The first evaluation at which the seed-mean success reaches 95%, in minutes."""
    return next((minutes for minutes, success in mean_curve(list(runs.values()),
                                                            "success_rate")
                 if success >= CONVERGED), None)


def ablation_table(data: dict[tuple[str, str], Runs], task: str, variants: list[str]) -> str:
    lines = [f"**Component ablation on {task}**", "",
             "| Variant | Final success (%) | Time to convergence (>= 95%) | Paper |",
             "|---|---|---|---|"]
    for variant in variants:
        runs = data.get((task, variant))
        paper_success, paper_time = PAPER["ablation"].get(variant, (None, None))
        paper = "-" if paper_success is None else \
            f"{paper_success}, {f'{paper_time}m' if paper_time else '>30m (not converged)'}"
        if not runs:
            lines.append(f"| {LABELS.get(variant, variant)} | not run | not run | {paper} |")
            continue
        budget = next(iter(runs.values()))[-1]["simulated_minutes"]
        minutes = convergence_minutes(runs)
        shown = f"{minutes:g}m" if minutes is not None else f">{budget:g}m (not converged)"
        final = _cell({seed: rows[-1]["success_rate"] for seed, rows in runs.items()},
                      percent=True)
        lines.append(f"| {LABELS.get(variant, variant)} | {final} | {shown} | {paper} |")
    return "\n".join(lines)


def figures(data: dict[tuple[str, str], Runs], tasks: list[str],
            methods: list[str], folder: pathlib.Path) -> list[pathlib.Path]:
    """Success rate and intervention ratio against simulated minutes (and, on the top
    axis, the transitions collected by then), per task: each method's mean over seeds,
    shaded from its lowest to its highest seed; the frozen ACT bases as lines."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot

    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for task in tasks:
        for column, label in (("success_rate", "success rate"),
                              ("intervention_ratio_window", "intervention ratio")):
            figure, axes = pyplot.subplots(figsize=(6, 3.6))
            drawn = False
            for method in methods:
                runs = data.get((task, method))
                if not runs:
                    continue
                curve = spread_curve(list(runs.values()), column)
                if not curve:
                    continue
                if method in FROZEN:
                    if column == "success_rate":
                        axes.axhline(curve[0][1], linestyle="--", color="grey" if
                                     method == "act" else "black", label=LABELS[method])
                        drawn = True
                    continue
                minutes, mean, low, high = zip(*curve)
                (line,) = axes.plot(minutes, mean, marker="o", markersize=3,
                                    label=f"{LABELS.get(method, method)} ({len(runs)} "
                                          f"seed{'' if len(runs) == 1 else 's'})")
                if len(runs) > 1:
                    axes.fill_between(minutes, low, high, color=line.get_color(), alpha=0.15,
                                      linewidth=0)
                drawn = True
            if not drawn:
                pyplot.close(figure)
                continue
            axes.set_xlabel("training time (simulated minutes at 7 Hz)")
            # the same axis in collected transitions (7 Hz: TRANSITIONS_PER_MINUTE a minute)
            top = axes.secondary_xaxis("top", functions=(
                lambda m: m * TRANSITIONS_PER_MINUTE, lambda t: t / TRANSITIONS_PER_MINUTE))
            top.set_xlabel("transitions collected", fontsize=8)
            axes.set_ylabel(f"{label} (mean; shaded: seeds' range)")
            axes.set_ylim(-0.02, 1.02)
            axes.set_title(task)
            axes.grid(alpha=0.3)
            axes.legend(loc="best", fontsize=7)
            figure.tight_layout()
            paths.append(files.atomic_save_png(
                figure, folder / f"{task}-{column.removesuffix('_window')}.png"))
    return paths


# ---------------------------------------------------------------------------- main

def write_tables(out: pathlib.Path, grid: str, tasks: list[str], methods: list[str],
                 seeds: list[int], budgets: dict[str, int], *, ablation: bool,
                 also_figures: pathlib.Path | None = None
                 ) -> tuple[str, list[pathlib.Path]]:
    """The grid's tables (OUT/tables-GRID.md) and figures (OUT/figures/GRID/, and a copy in
    ``also_figures``) from the runs finished in ``out``; returns the tables' text and the
    figures' paths."""
    data = load(out, tasks, methods, seeds, budgets)
    if ablation:
        text = "\n\n".join(ablation_table(data, task, methods) for task in tasks)
    else:
        text = tables(data, tasks, methods)
        if set(ONLINE) | {"act_100"} <= set(methods):
            text += "\n\n" + claims_table(data, tasks, seeds)
    text += "\n\n" + compute_table(out, tasks, methods, seeds, budgets)
    minutes = ", ".join(f"{task} {budgets[task] / TRANSITIONS_PER_MINUTE:g}" for task in tasks)
    text = (f"Observations: {observation_modes(out, tasks, methods, seeds, budgets)}. "
            f"Budgets (simulated minutes): {minutes}.\n\n"
            f"Runs: {provenance(out, tasks, methods, seeds, budgets)}.\n\n" + text)
    out.mkdir(parents=True, exist_ok=True)
    files.atomic_write_text(out / f"tables-{grid}.md", text + "\n")
    folders = [out / "figures" / grid, *([also_figures] if also_figures else [])]
    return text, [path for folder in folders for path in figures(data, tasks, methods, folder)]


MANIFEST = "grid.json"  # in a kept results folder: the grid, tasks and docs figures it holds


def write_manifest(results: pathlib.Path, grid: str, tasks: list[str], methods: list[str],
                   seeds: list[int], figures: str | None) -> None:
    """Records in ``results`` what ``--rebuild`` needs to rebuild its tables: a folder kept
    over several grid processes (one task or seed at a time) holds the union of their
    tasks, and keeps its docs figures folder unless a new one is given."""
    path = results / MANIFEST
    old = read_manifest(path) if path.is_file() else {}
    if old and old["grid"] != grid:
        raise ValueError(f"{results} holds the {old['grid']} grid's runs, not {grid}'s: "
                         "give another --keep")
    manifest = {"grid": grid, "tasks": _in_order(_TASKS, old.get("tasks", []), tasks),
                "methods": _in_order(GRIDS[grid], old.get("methods", []), methods),
                "seeds": sorted({*old.get("seeds", []), *seeds})}
    if figures or old.get("figures"):
        manifest["figures"] = figures or old["figures"]
    results.mkdir(parents=True, exist_ok=True)
    files.atomic_write_json(path, manifest)


def _in_order(order, *lists: list[str]) -> list[str]:
    """The union of ``lists``, in ``order`` first, then the rest as they came."""
    union = dict.fromkeys(item for items in lists for item in items)
    return [item for item in order if item in union] + [i for i in union if i not in order]


def read_manifest(path: pathlib.Path) -> dict:
    try:
        manifest = json.loads(path.read_text())
        grid, tasks, methods = manifest["grid"], manifest["tasks"], manifest["methods"]
        seeds = [int(seed) for seed in manifest["seeds"]]
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ValueError(f"{path}: not a grid manifest ({error!r})") from None
    if grid not in GRIDS or not set(tasks) <= set(_TASKS) or not (tasks and methods and seeds):
        raise ValueError(f"{path}: unknown grid or tasks, or none: {manifest}")
    return manifest


def rebuild(root: pathlib.Path) -> list[pathlib.Path]:
    """The tables and figures of every kept grid under ``root`` (each folder with a
    ``grid.json``), from their runs' kept files; a docs figures folder named in a
    manifest is relative to ``root``'s parent, the repository. Returns what was written."""
    manifests = sorted(root.glob(f"*/{MANIFEST}"))
    if not manifests:
        raise FileNotFoundError(f"no {MANIFEST} under {root}: nothing to rebuild")
    written = []
    for path in manifests:
        manifest = read_manifest(path)
        grid, tasks = manifest["grid"], manifest["tasks"]
        budgets = {task: grid_budget(grid, task, []) for task in tasks}
        figures = manifest.get("figures")
        _, drawn = write_tables(
            path.parent, grid, tasks, manifest["methods"], manifest["seeds"], budgets,
            ablation=grid == "ablation" and manifest["methods"] == GRIDS["ablation"],
            also_figures=root.resolve().parent / figures if figures else None)
        written += [path.parent / f"tables-{grid}.md", *drawn]
    return written


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    overrides = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--grid", choices=sorted(GRIDS), default="methods",
                        help="which methods: the paper's comparison or the ablation")
    parser.add_argument("--methods", nargs="+", help="override the grid's methods")
    parser.add_argument("--tasks", nargs="+", help="tasks (default: peg_in_hole_easy; "
                        "both peg tasks for --grid methods)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--out", default="runs/paper", help="grid folder (default: %(default)s)")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                        help="runs at a time on this machine (default: the cores, %(default)s)")
    parser.add_argument("--ray", metavar="ADDRESS",
                        help="run each run as a Ray task: a cluster address, or 'local'")
    parser.add_argument("--keep", metavar="RESULTS",
                        help="copy each run's metrics.csv, config.json and timing.json to "
                             "RESULTS/TASK/METHOD/seed-S as it finishes, and build the tables "
                             "and figures there too: a folder to commit, which --tables-only "
                             "--out RESULTS rebuilds from")
    parser.add_argument("--figures", metavar="FOLDER",
                        help="also draw the figures into FOLDER (e.g. docs/images/...), "
                             "beside OUT/figures/GRID")
    parser.add_argument("--tables-only", action="store_true",
                        help="build the tables and figures from the finished runs; run nothing")
    parser.add_argument("--status", action="store_true",
                        help="say what the grid in OUT still has to run and its estimated "
                             "CPU minutes; run nothing")
    parser.add_argument("--rebuild", metavar="ROOT", nargs="?", const="results",
                        help="rebuild the tables and figures of every kept grid under ROOT "
                             "(default: %(const)s): each folder with a grid.json, as --keep "
                             "writes; run nothing")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    if args.rebuild is not None:
        for path in rebuild(pathlib.Path(args.rebuild)):
            print(f"rebuilt: {path}")
        return 0

    methods = args.methods or GRIDS[args.grid]
    tasks = args.tasks or (["peg_in_hole_easy", "peg_in_hole_hard"] if args.grid == "methods"
                           else ["peg_in_hole_easy"])
    out = pathlib.Path(args.out)
    budgets = {task: grid_budget(args.grid, task, overrides) for task in tasks}
    runs = [Run(task, method, seed) for task in tasks for method in methods
            for seed in args.seeds]
    if args.status:
        print(grid_status(runs, out, budgets))
        return 0
    if not args.tables_only:
        if args.keep is not None:
            write_manifest(pathlib.Path(args.keep), args.grid, tasks, methods, args.seeds,
                           args.figures)
        start = time.perf_counter()
        chosen = any(item.split("=", 1)[0] in BUDGET_KEYS for item in overrides)
        defaults = [] if chosen or args.grid != "ablation" else \
            [f"budget_minutes={ABLATION_MINUTES:g}"]
        results = run_grid(runs, out, [*defaults, *overrides], workers=args.workers,
                           ray_address=args.ray, progress=not args.quiet, budgets=budgets,
                           results_folder=None if args.keep is None else pathlib.Path(args.keep))
        wall = time.perf_counter() - start
        print(f"grid: {len(results)} runs in {wall / 60:.1f} min wall "
              f"({args.workers if args.ray is None else 'ray'} workers)")
        if any(result["returncode"] != 0 for result in results.values()):
            return 1
    folders = [out] if args.keep is None else [out, pathlib.Path(args.keep)]
    paths = []
    for folder in folders:  # the docs' copy (--figures) from the last: the kept results
        text, drawn = write_tables(
            folder, args.grid, tasks, methods, args.seeds, budgets,
            ablation=args.grid == "ablation" and not args.methods,
            also_figures=pathlib.Path(args.figures) if args.figures and folder == folders[-1]
            else None)
        paths += drawn
    print(text)
    for folder in folders:
        print(f"\ntables: {folder / f'tables-{args.grid}.md'}")
    for path in paths:
        print(f"figure: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
