"""SIGKILL soak: a small ``reshil train`` run killed again and again (at random moments and
while it writes checkpoints), resumed after every kill, against the same run never killed.

    python benchmarks/kill_soak.py --kills 20 --out runs/kill_soak

It passes when all its kills land before the run ends, every resume finishes, the killed
run's final transition and update counts, ``metrics.csv`` (wall-clock column aside) and
replay buffers equal the uninterrupted run's, and its folder holds nothing the
uninterrupted run's does not (no staging file, no old checkpoint). It prints a summary and writes ``OUT/report.json``.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import pathlib
import random
import signal
import subprocess
import sys
import time

from tqdm import tqdm

from reshil import files, run_folder

TASK = "peg_in_hole_easy"


def reshil(*argv: str) -> list[str]:
    return [sys.executable, "-m", "reshil.cli", *argv]


def make_base(out: pathlib.Path) -> pathlib.Path:
    """Two demonstrations and a small ACT: the soak is about the run folder, not the base."""
    demos, act = out / "demos", out / "act.pt"
    if not act.is_file():
        subprocess.run(reshil("demos", "collect", "--task", TASK, "--n", "2", "--seed", "0",
                              "--out", str(demos), "--overwrite", "--quiet"), check=True)
        subprocess.run(reshil("pretrain", "--task", TASK, "--demos", str(demos), "--out",
                              str(act), "--iterations", "20", "--hidden-dim", "32",
                              "--threads", "1", "--quiet"), check=True)
    return act


def overrides(act: pathlib.Path, cache: pathlib.Path, budget: int) -> list[str]:
    return [f"base.checkpoint={act}", "base.n_demos=2", f"base.cache={cache}",
            f"budget_transitions_override={budget}", f"evaluation.every_minutes={60 / 420}",
            "evaluation.episodes=2", "learner.learning_starts=16", "networks.hidden_sizes=32,32",
            "replay.batch_size=16",
            "learner.utd_ratio=1"]


def metrics(run: pathlib.Path) -> list[dict]:
    with (run / "metrics.csv").open() as handle:
        return [{k: v for k, v in row.items() if k != "wall_s"} for row in csv.DictReader(handle)]


def writing_checkpoint(run: pathlib.Path) -> bool:
    folder = run / "checkpoints"
    return folder.is_dir() and any(files.is_staging(p) for p in folder.iterdir())


def soak(command: list[str], resume: list[str], run: pathlib.Path, kills: int,
         rng: random.Random, max_wait_s: float) -> dict:
    """Starts ``command``; kills it ``kills`` times (resuming with ``resume`` each time),
    half of them at a random moment, half as soon as a checkpoint is being written; then
    lets the last resume finish."""
    kinds = {"random": 0, "during_checkpoint": 0}
    finished_early = 0
    bar = tqdm(total=kills, desc="kills", unit="kill")
    while kinds["random"] + kinds["during_checkpoint"] < kills:
        # killed before it wrote config.json, a run is started again, not resumed
        argv = resume if (run / "config.json").is_file() else command
        process = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        during = rng.random() < 0.5
        # a kill during a checkpoint waits for one (up to a minute)
        deadline = time.monotonic() + (60.0 if during else rng.uniform(1.0, max_wait_s))
        while process.poll() is None and time.monotonic() < deadline:
            if during and writing_checkpoint(run):
                break
            time.sleep(0.002)
        if process.poll() is not None:  # it finished (or failed) before the kill
            if process.returncode != 0:
                raise SystemExit(f"a run failed: {process.stderr.read().decode()[-2000:]}")
            finished_early += 1
            break
        process.send_signal(signal.SIGKILL)
        process.wait()
        kinds["during_checkpoint" if during and writing_checkpoint(run) else "random"] += 1
        bar.update(1)
    bar.close()
    final = subprocess.run(resume if (run / "config.json").is_file() else command,
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    if final.returncode != 0 and finished_early == 0:
        raise SystemExit(f"the last resume failed: {final.stderr.decode()[-2000:]}")
    return {"kills": kinds, "finished_before_a_kill": finished_early}


def compare(run: pathlib.Path, reference: pathlib.Path) -> dict:
    state, folder = run_folder.RunFolder(run).load_checkpoint()
    ref_state, ref_folder = run_folder.RunFolder(reference).load_checkpoint()
    buffers_equal = True
    for name in ("online", "demo"):
        rows = files.load_memmap(folder / "buffers" / name / "rows", what=name)
        expected = files.load_memmap(ref_folder / "buffers" / name / "rows", what=name)
        buffers_equal &= rows.shape == expected.shape and bool((rows == expected).all())
    listing = sorted(str(p.relative_to(run)) for p in run.rglob("*") if "logs" not in p.parts)
    ref_listing = sorted(str(p.relative_to(reference)) for p in reference.rglob("*")
                         if "logs" not in p.parts)
    return {"transitions": [state["counters"]["transitions"],
                            ref_state["counters"]["transitions"]],
            "updates": [state["learner"]["updates"], ref_state["learner"]["updates"]],
            "metrics_equal": metrics(run) == metrics(reference),
            "buffers_equal": buffers_equal,
            "stale": sorted(set(listing) - set(ref_listing)),
            "missing": sorted(set(ref_listing) - set(listing))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--kills", type=int, default=20, help="SIGKILLs (default: 20)")
    parser.add_argument("--budget", type=int, default=2400,
                        help="transitions of the run (default: 2400, evaluated and "
                             "checkpointed every 60)")
    parser.add_argument("--seed", type=int, default=0, help="seeds the kill moments")
    parser.add_argument("--max-wait", type=float, default=20.0,
                        help="longest wait before a random kill, s (default: 20; a resume "
                             "takes ~10 s to reach its loop here, so some kills land while it "
                             "starts and some while it trains)")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/kill_soak"))
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    args.out.mkdir(parents=True, exist_ok=True)
    act = make_base(args.out)
    values = overrides(act.resolve(), (args.out / "cache").resolve(), args.budget)
    reference, run = args.out / "uninterrupted", args.out / "killed"
    started = time.perf_counter()
    subprocess.run(reshil("train", "res_hil", *values, "--out", str(reference), "--overwrite",
                          "--quiet"), check=True, stdout=subprocess.DEVNULL)
    reference_s = time.perf_counter() - started
    files.remove(run)
    started = time.perf_counter()
    report = soak(reshil("train", "res_hil", *values, "--out", str(run), "--quiet"),
                  reshil("train", "--resume", str(run), "--quiet"), run, args.kills,
                  random.Random(args.seed), args.max_wait)
    report.update(compare(run, reference), uninterrupted_s=round(reference_s, 1),
                  soak_s=round(time.perf_counter() - started, 1), budget=args.budget)
    killed = sum(report["kills"].values())
    report["passed"] = (killed == args.kills
                        and report["transitions"][0] == report["transitions"][1]
                        and report["updates"][0] == report["updates"][1]
                        and report["metrics_equal"] and report["buffers_equal"]
                        and not report["stale"] and not report["missing"])
    files.atomic_write_json(args.out / "report.json", report)
    print(json.dumps(report, indent=2))
    sys.exit(0 if report["passed"] else 1)


if __name__ == "__main__":
    main()
