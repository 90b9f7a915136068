"""Wall time of one evaluation (the 50 fixed configurations, no operator, no noise) of a
training run's starting policy, the cached ACT-20 base alone, with the episodes run one
after another (``evaluation.batch=1``) and side by side (``evaluation.batch=B``), measured
in one run.

    python benchmarks/eval_speed.py                                  # peg easy, seed 0
    python benchmarks/eval_speed.py --task peg_in_hole_hard --batches 1 10 25 --repeats 3

The starting evaluation is a run's most expensive one: the base fails in about half the
episodes, and a failed episode runs until it jams or reaches the time limit. The script
builds the ``res_hil`` setup, so the base must be cached (``reshil train res_hil`` or
``benchmarks/base_policy.py`` makes it). It prints the success rate and cycle time of each
batch size too: they should agree (the batched base sees the same observations, rounded
in a different order).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from reshil import evaluation, recipes, train
from reshil.config import TrainConfig


def setup_for(task: str, seed: int, batch: int, episodes: int) -> train.Setup:
    module, defaults = recipes.resolve("res_hil")
    config = TrainConfig.from_overrides(
        [f"task={task}", f"seed={seed}", f"evaluation.batch={batch}",
         f"evaluation.episodes={episodes}"],
        defaults)
    return module.build(config, progress=False)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="peg_in_hole_easy")
    parser.add_argument("--seed", type=int, default=0, help="the base's seed (its cell)")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 10])
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=3, help="medians are over repeats")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    setups = {batch: setup_for(args.task, args.seed, batch, args.episodes)
              for batch in args.batches}
    seconds = {batch: [] for batch in args.batches}
    results = {}
    for _ in range(args.repeats):  # interleaved: every batch size sees the same load
        for batch, setup in setups.items():
            start = time.perf_counter()
            results[batch] = evaluation.evaluate_actor(setup)
            seconds[batch].append(time.perf_counter() - start)
    first = args.batches[0]
    rows = [{"eval_batch": batch, "seconds": statistics.median(seconds[batch]),
             "speedup": statistics.median(a / b for a, b in zip(seconds[first], seconds[batch])),
             "success_rate": results[batch]["success_rate"],
             "mean_cycle_time_s": results[batch]["mean_cycle_time_s"]}
            for batch in args.batches]
    if args.json:
        print(json.dumps({"task": args.task, "seed": args.seed, "episodes": args.episodes,
                          "repeats": args.repeats, "rows": rows}))
        return
    print(f"{args.task}, ACT-20 seed {args.seed} alone, {args.episodes} episodes, "
          f"median of {args.repeats}")
    print(f"{'eval_batch':>10} {'seconds':>8} {'speedup':>8} {'success':>8} {'cycle (s)':>10}")
    for row in rows:
        cycle = row["mean_cycle_time_s"]
        print(f"{row['eval_batch']:>10} {row['seconds']:8.1f} {row['speedup']:8.2f} "
              f"{row['success_rate']:8.0%} {'-' if cycle is None else f'{cycle:.2f}':>10}")


if __name__ == "__main__":
    main()
