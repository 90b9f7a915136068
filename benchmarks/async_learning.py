"""Does the async learner learn as the sync one does, at the same number of updates?

Runs ``reshil train res_hil collection.learner_mode=async collection.realtime=on seed=S``
(the actor at 7 Hz of wall-clock time, the learner in parallel, the simulated operator in
the loop; 20 simulated minutes are 20 wall-clock minutes) for each seed that has no finished
run yet, then compares each evaluation point with the sync run of the same seed at the same
transitions (``benchmarks/paper_tables.py``'s ``res_hil`` runs, or ``--sync``). Both do
``learner.utd_ratio`` updates per stored transition, so matching transitions match updates;
the table shows both counts.

    python benchmarks/async_learning.py                    # seeds 0 1 2, 2 at a time
    python benchmarks/async_learning.py --compare-only     # from the finished runs
"""

from __future__ import annotations

import argparse
import csv
import pathlib
import statistics
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor


def read(folder: pathlib.Path) -> dict[int, dict]:
    with (folder / "metrics.csv").open() as handle:
        return {int(row["transitions"]): row for row in csv.DictReader(handle)}


def finished(folder: pathlib.Path, budget: int) -> bool:
    return (folder / "metrics.csv").is_file() and max(read(folder)) >= budget


def run(seed: int, out: pathlib.Path) -> None:
    folder = out / f"seed-{seed}"
    command = [sys.executable, "-m", "reshil.cli", "train", "res_hil", f"seed={seed}",
               "collection.learner_mode=async", "collection.realtime=on", "--out", str(folder),
               "--overwrite",
               "--quiet"]
    log = out / "logs" / f"seed-{seed}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("w") as handle:
        subprocess.run(command, stdout=handle, stderr=subprocess.STDOUT, check=True)


def compare(seeds: list[int], out: pathlib.Path, sync: pathlib.Path) -> str:
    lines = ["| seed | transitions | updates sync / async | success sync | success async |",
             "|---|---|---|---|---|"]
    pairs: dict[int, list[tuple[float, float]]] = {}
    for seed in seeds:
        a, s = read(out / f"seed-{seed}"), read(sync / f"seed-{seed}")
        for transitions in sorted(set(a) & set(s)):
            if transitions == 0:
                continue
            sa, ss = float(a[transitions]["success_rate"]), float(s[transitions]["success_rate"])
            pairs.setdefault(transitions, []).append((ss, sa))
            lines.append(f"| {seed} | {transitions} | {s[transitions]['updates']} / "
                         f"{a[transitions]['updates']} | {ss:.0%} | {sa:.0%} |")
    lines += ["", "| transitions (minutes) | seeds | median success sync | median success "
                  "async |", "|---|---|---|---|"]
    for transitions, values in sorted(pairs.items()):
        lines.append(f"| {transitions} ({transitions / 420:g}) | {len(values)} | "
                     f"{statistics.median(v[0] for v in values):.0%} | "
                     f"{statistics.median(v[1] for v in values):.0%} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--out", default="runs/async/res_hil", help="async run folders")
    parser.add_argument("--sync", default="runs/paper/peg_in_hole_easy/res_hil",
                        help="sync run folders (seed-S), as paper_tables.py writes them")
    parser.add_argument("--workers", type=int, default=2, help="async runs at a time")
    parser.add_argument("--compare-only", action="store_true")
    args = parser.parse_args(argv)
    out, sync = pathlib.Path(args.out), pathlib.Path(args.sync)
    budget = 20 * 420
    if not args.compare_only:
        todo = [seed for seed in args.seeds if not finished(out / f"seed-{seed}", budget)]
        with ThreadPoolExecutor(args.workers) as pool:
            list(pool.map(lambda seed: run(seed, out), todo))
    missing = [s for s in args.seeds if not finished(sync / f"seed-{s}", budget)]
    if missing:
        print(f"no finished sync run for seeds {missing} under {sync}: run "
              "`python benchmarks/paper_tables.py --grid ablation` first", file=sys.stderr)
        return 1
    print(compare(args.seeds, out, sync))
    return 0


if __name__ == "__main__":
    sys.exit(main())
