"""Success of the cached ACT base policies by the episode's in-hand peg tilt, and by block
of 50 evaluation configurations: where on the task's randomisation a base policy fails, and
how much the protocol's 50 configurations move a base's success (the peg-in-hole
calibration, docs/notes.md).

    python benchmarks/tilt_breakdown.py                         # ACT-20, both peg tasks
    python benchmarks/tilt_breakdown.py --blocks 4              # 200 configurations
    python benchmarks/tilt_breakdown.py --demos 100 --seeds 0

It reads the cells ``benchmarks/base_policy.py`` made (``--cache``) and replays the fixed
evaluation configurations of evaluation seed 0. With ``--blocks K`` it replays the first
50 K of them (the first 50 are the protocol's) and prints, per task, the mean over seeds of
each block of 50, as the protocol would have measured it on that block.
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np
import torch

import reshil_envs
from reshil import task_tools, tasks
from reshil_recipes.common import cache_cell

BINS_DEG = ((0, 8), (8, 15), (15, 25))
BLOCK = 50  # the protocol's number of evaluation configurations (the paper's 50)


def replay(task: str, checkpoint: pathlib.Path, episodes: int) -> tuple[np.ndarray, np.ndarray]:
    """|peg tilt| (deg) and success (0/1) of each of the first ``episodes`` configurations."""
    env = tasks.load(task, seed=0)
    policy = task_tools.make_policy(f"base:{checkpoint}", env, seed=0, task=task)
    tilts, successes = [], []
    for config in reshil_envs.evaluation_configs(env, episodes, 0):
        tilts.append(abs(np.degrees(config.peg_tilt_rad)))
        successes.append(reshil_envs.run_episode(env, policy, config=config).success)
    env.close()
    return np.array(tilts), np.array(successes, dtype=float)


def by_tilt(tilts: np.ndarray, successes: np.ndarray) -> dict[str, tuple]:
    """{bin: (episodes, success rate)} over |peg tilt| bins, and "all"."""
    out = {}
    for low, high in BINS_DEG:
        mask = (tilts >= low) & (tilts < high)
        if mask.any():
            out[f"{low}-{high} deg"] = (int(mask.sum()), float(successes[mask].mean()))
    out["all"] = (len(successes), float(successes.mean()))
    return out


def block_means(successes_by_seed: list[np.ndarray]) -> np.ndarray:
    """Per block of 50 configurations, the success rate averaged over seeds."""
    per_seed = np.stack([s.reshape(-1, BLOCK).mean(axis=1) for s in successes_by_seed])
    return per_seed.mean(axis=0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["peg_in_hole_easy", "peg_in_hole_hard"])
    parser.add_argument("--demos", type=int, default=20, help="which cells: ACT-N")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--cache", default="runs/base_policy")
    parser.add_argument("--blocks", type=int, default=1,
                        help="replay this many blocks of 50 configurations (default: 1, the "
                             "protocol's 50)")
    args = parser.parse_args()
    if args.blocks < 1:
        parser.error(f"--blocks must be >= 1, got {args.blocks}")
    torch.set_num_threads(1)
    successes: dict[str, list[np.ndarray]] = {}
    print("| task | seed | " + " | ".join(f"{a}-{b} deg" for a, b in BINS_DEG) + " | all |")
    print("|---|---|" + "---|" * (len(BINS_DEG) + 1))
    for task in args.tasks:
        for seed in args.seeds:
            checkpoint = cache_cell(args.cache, task, args.demos, seed) / "act.pt"
            if not checkpoint.is_file():
                raise SystemExit(f"no {checkpoint}: run benchmarks/base_policy.py first")
            tilts, success = replay(task, checkpoint, BLOCK * args.blocks)
            successes.setdefault(task, []).append(success)
            cells = by_tilt(tilts, success)
            shown = [f"{cells[k][1]:.0%} of {cells[k][0]}" if k in cells else "-"
                     for k in [f"{a}-{b} deg" for a, b in BINS_DEG] + ["all"]]
            print(f"| {task} | {seed} | " + " | ".join(shown) + " |", flush=True)
    if args.blocks > 1:
        print(f"\nMean success over seeds {args.seeds}, per block of {BLOCK} configurations "
              "(block 1 is the protocol's):\n")
        print("| task | " + " | ".join(f"block {b + 1}" for b in range(args.blocks))
              + " | all |")
        print("|---|" + "---|" * (args.blocks + 1))
        for task, by_seed in successes.items():
            shown = [f"{m:.1%}" for m in block_means(by_seed)]
            overall = float(np.mean([s.mean() for s in by_seed]))
            print(f"| {task} | " + " | ".join(shown) + f" | {overall:.1%} |")


if __name__ == "__main__":
    main()
