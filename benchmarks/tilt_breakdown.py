"""Success of the cached ACT base policies by the episode's in-hand peg tilt: where on the
task's randomisation a base policy fails (the peg-in-hole calibration, README).

    python benchmarks/tilt_breakdown.py                         # ACT-20, both peg tasks
    python benchmarks/tilt_breakdown.py --demos 100 --seeds 0

It reads the cells ``benchmarks/base_policy.py`` made (``--cache``) and replays the same 50
fixed evaluation configurations (evaluation seed 0).
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np
import torch

import reshil_envs
from reshil import tasks
from reshil_recipes.common import cache_cell

BINS_DEG = ((0, 8), (8, 15), (15, 25))


def breakdown(task: str, checkpoint: pathlib.Path, episodes: int) -> dict[str, tuple]:
    """{bin: (episodes, success rate)} over |peg tilt| bins, and "all"."""
    env = tasks.load(task, seed=0)
    policy = tasks.make_policy(f"base:{checkpoint}", env, seed=0, task=task)
    tilts, successes = [], []
    for config in reshil_envs.evaluation_configs(env, episodes, 0):
        tilts.append(abs(np.degrees(config.peg_tilt_rad)))
        successes.append(reshil_envs.run_episode(env, policy, config=config).success)
    env.close()
    tilts, successes = np.array(tilts), np.array(successes, dtype=float)
    out = {}
    for low, high in BINS_DEG:
        mask = (tilts >= low) & (tilts < high)
        if mask.any():
            out[f"{low}-{high} deg"] = (int(mask.sum()), float(successes[mask].mean()))
    out["all"] = (len(successes), float(successes.mean()))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["peg_in_hole_easy", "peg_in_hole_hard"])
    parser.add_argument("--demos", type=int, default=20, help="which cells: ACT-N")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--cache", default="runs/base_policy")
    parser.add_argument("--episodes", type=int, default=50)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print("| task | seed | " + " | ".join(f"{a}-{b} deg" for a, b in BINS_DEG) + " | all |")
    print("|---|---|" + "---|" * (len(BINS_DEG) + 1))
    for task in args.tasks:
        for seed in args.seeds:
            checkpoint = cache_cell(args.cache, task, args.demos, seed) / "act.pt"
            if not checkpoint.is_file():
                raise SystemExit(f"no {checkpoint}: run benchmarks/base_policy.py first")
            cells = breakdown(task, checkpoint, args.episodes)
            shown = [f"{cells[k][1]:.0%} of {cells[k][0]}" if k in cells else "-"
                     for k in [f"{a}-{b} deg" for a, b in BINS_DEG] + ["all"]]
            print(f"| {task} | {seed} | " + " | ".join(shown) + " |", flush=True)


if __name__ == "__main__":
    main()
