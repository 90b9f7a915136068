"""Step timing of the 7 Hz control loop while the async learner trains on the same cores.

Runs ``reshil train res_hil collection.learner_mode=async collection.realtime=on`` (the
simulated operator in the loop, the ACT-20 base) for ``--steps`` control steps, once per
``--utd`` value, and prints the actor's step periods: median (and its deviation from 1/7 s),
p99, max, late steps (started more than 10 ms after their deadline), and whether every
transition the actor stepped reached the learner. At 116 updates/s (docs/results.md,
"Speed"), utd 4 keeps the learner busy a quarter of the time at 7 Hz, and utd 16 keeps it
busy all the time. The learner also runs its 50-episode evaluations (every 2 simulated
minutes) meanwhile.

    python benchmarks/realtime_pacing.py                      # 1000 steps, utd 4 and 16
    python benchmarks/realtime_pacing.py --steps 300 --utd 4  # a quick look

Each run is a subprocess with its own run folder under ``--out``; the figures come from
its ``actor.json``. Measure on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys
import time

PERIOD_S = 1 / 7


def run(steps: int, utd: float, seed: int, out: pathlib.Path, task: str) -> dict:
    folder = out / f"utd-{utd:g}"
    command = [sys.executable, "-m", "reshil.cli", "train", "res_hil", f"task={task}",
               f"seed={seed}", "collection.learner_mode=async", "collection.realtime=on",
               f"learner.utd_ratio={utd}",
               f"budget_transitions_override={steps}", "--out", str(folder), "--overwrite",
               "--quiet"]
    started = time.perf_counter()
    result = subprocess.run(command, capture_output=True, text=True)
    wall = time.perf_counter() - started
    if result.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} failed:\n{result.stderr[-3000:]}")
    report = json.loads((folder / "actor.json").read_text())
    pacing = report["pacing"]
    rows = (folder / "metrics.csv").read_text().splitlines()
    updates = int(rows[-1].split(",")[3])
    return {"utd": utd, "steps": pacing["steps"], "median_ms": 1e3 * pacing["median_s"],
            "median_deviation_pct": 100 * (pacing["median_s"] - PERIOD_S) / PERIOD_S,
            "p99_ms": 1e3 * pacing["p99_s"], "max_ms": 1e3 * pacing["max_s"],
            "late_steps": pacing["late_steps"], "produced": report["produced"],
            "received": report["received"], "updates": updates, "wall_s": wall}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=1000, help="control steps per run")
    parser.add_argument("--utd", type=float, nargs="+", default=[4.0, 16.0],
                        help="learner updates per transition, one run each")
    parser.add_argument("--task", default="peg_in_hole_easy")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="runs/bench/realtime_pacing", help="run folders")
    parser.add_argument("--json", action="store_true", help="print JSON lines")
    args = parser.parse_args(argv)
    out = pathlib.Path(args.out)
    print("| utd | steps | median period (ms) | vs 1/7 s | p99 (ms) | max (ms) | late steps "
          "| actor -> learner | updates | wall (s) |\n|---|---|---|---|---|---|---|---|---|---|",
          flush=True)
    for utd in args.utd:
        row = run(args.steps, utd, args.seed, out, args.task)
        if args.json:
            print(json.dumps(row), flush=True)
            continue
        print(f"| {utd:g} | {row['steps']} | {row['median_ms']:.2f} | "
              f"{row['median_deviation_pct']:+.2f}% | {row['p99_ms']:.2f} | "
              f"{row['max_ms']:.2f} | {row['late_steps']} | "
              f"{row['produced']} -> {row['received']} | {row['updates']} | "
              f"{row['wall_s']:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
