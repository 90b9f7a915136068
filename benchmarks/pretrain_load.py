"""ACT pretraining speed alone and beside one busy process, per torch thread count, measured
in one session.

A made base policy is pretrained on ``base.pretrain_threads`` threads (1 by default). With
as many threads as cores, one other busy process on the machine makes every matmul wait for
the slowest thread; with one thread, pretraining keeps a core of its own. This measures
seconds per iteration for each thread count, alone and with a competitor (a process that
spins on one core, as another job would), and the ratio of the two.

    python benchmarks/pretrain_load.py                        # threads 1 and 2, 100 iterations
    python benchmarks/pretrain_load.py --threads 1 2 --iterations 200 --repeats 3 --json
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

import torch

from reshil import base_policy, demos
from reshil.settings import ACTConfig

SPIN = "while True:\n    pass\n"  # one core, fully busy, no memory traffic to speak of


def seconds_per_iteration(data, metadata, iterations: int, threads: int) -> float:
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        start = time.perf_counter()
        base_policy.pretrain(data, metadata, ACTConfig(iterations=iterations))
        return (time.perf_counter() - start) / iterations
    finally:
        torch.set_num_threads(before)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="peg_in_hole_easy")
    parser.add_argument("--demos", type=int, default=20, help="demonstrations (default: 20)")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2],
                        help="torch thread counts to measure (default: 1 2)")
    parser.add_argument("--iterations", type=int, default=100,
                        help="pretraining iterations per measurement (default: 100)")
    parser.add_argument("--repeats", type=int, default=3,
                        help="measurements per cell; the median is reported (default: 3)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    if min(args.threads) < 1 or args.iterations < 1 or args.repeats < 1 or args.demos < 1:
        parser.error("--threads, --iterations, --repeats and --demos must be >= 1")

    with tempfile.TemporaryDirectory() as folder:
        dataset = pathlib.Path(folder) / "demos"
        demos.collect(args.task, episodes=args.demos, seed=0, out=dataset)
        data, metadata = demos.load_dataset(dataset)
        seconds_per_iteration(data, metadata, 5, 1)  # warm-up: first-call costs
        rows = []
        for threads in args.threads:
            alone = [seconds_per_iteration(data, metadata, args.iterations, threads)
                     for _ in range(args.repeats)]
            competitor = subprocess.Popen([sys.executable, "-c", SPIN])
            try:
                time.sleep(0.5)  # let it reach full speed
                loaded = [seconds_per_iteration(data, metadata, args.iterations, threads)
                          for _ in range(args.repeats)]
            finally:
                competitor.kill()
                competitor.wait()
            rows.append({"threads": threads, "alone_s_per_it": statistics.median(alone),
                         "loaded_s_per_it": statistics.median(loaded),
                         "slowdown": statistics.median(loaded) / statistics.median(alone),
                         "alone_all": alone, "loaded_all": loaded})
    if args.json:
        print(json.dumps({"task": args.task, "demos": args.demos,
                          "iterations": args.iterations, "repeats": args.repeats,
                          "rows": rows}))
        return 0
    print(f"ACT pretraining on {args.demos} {args.task} demos, median of {args.repeats} x "
          f"{args.iterations} iterations; one spinning process beside it when loaded")
    print("| threads | alone (s/it) | beside a busy process (s/it) | slowdown |")
    print("|---|---|---|---|")
    for row in rows:
        print(f"| {row['threads']} | {row['alone_s_per_it']:.3f} | "
              f"{row['loaded_s_per_it']:.3f} | {row['slowdown']:.2f}x |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
