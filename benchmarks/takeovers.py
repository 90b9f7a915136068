"""The operator's part in a finished training run, per window of simulated minutes: the
intervention ratio (human transitions / all, the paper's measure) beside the share of the
episodes ending in the window that the operator took over at least once.

    python benchmarks/takeovers.py runs/paper_v2/peg_in_hole_easy/res_hil/seed-*
    python benchmarks/takeovers.py RUN_DIR --window-minutes 5

It reads the online buffer of the run's last checkpoint, which holds every collected
transition in collection order, so it works for runs made before ``metrics.csv`` had the
``taken_over_window`` column. The transitions held back for shaping at that checkpoint (the
last, unfinished episode) are not in the buffer, so the last window can be a few rows short.
"""

from __future__ import annotations

import argparse
import pathlib

from reshil import files, keys, run_folder, train
from reshil.config import TRANSITIONS_PER_MINUTE


def windows(run_dir: pathlib.Path, window_minutes: float) -> list[dict]:
    checkpoint = run_folder.RunFolder(run_dir).latest_checkpoint()
    if checkpoint is None:
        raise SystemExit(f"{run_dir} holds no checkpoint")
    rows = files.load_memmap(checkpoint / "buffers" / "online" / "rows",
                             what="the online replay buffer")
    intervention = rows[keys.INTERVENTION].reshape(-1)
    done = rows["next", keys.DONE].reshape(-1)
    size = int(window_minutes * TRANSITIONS_PER_MINUTE)
    counters, out = train.Counters(), []
    for start in range(0, len(intervention), size):
        counters.window_episodes = counters.window_taken_over = 0
        stop = min(start + size, len(intervention))
        train.count_takeovers(counters, intervention[start:stop], done[start:stop])
        out.append({"minutes": (start / TRANSITIONS_PER_MINUTE, stop / TRANSITIONS_PER_MINUTE),
                    "ratio": float(intervention[start:stop].float().mean()),
                    "episodes": counters.window_episodes,
                    "taken_over": counters.window_taken_over})
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=pathlib.Path, help="training run folders")
    parser.add_argument("--window-minutes", type=float, default=2.0,
                        help="window length in simulated minutes (default: 2, the "
                             "evaluation interval)")
    args = parser.parse_args()
    if args.window_minutes <= 0:
        parser.error(f"--window-minutes must be > 0, got {args.window_minutes}")
    print("| run | window (min) | intervention ratio | episodes taken over |")
    print("|---|---|---|---|")
    for run_dir in args.runs:
        for row in windows(run_dir, args.window_minutes):
            low, high = row["minutes"]
            share = (f"{row['taken_over']} / {row['episodes']}"
                     + (f" ({row['taken_over'] / row['episodes']:.0%})" if row["episodes"] else ""))
            print(f"| {run_dir} | {low:.1f}-{high:.1f} | {row['ratio']:.3f} | {share} |")


if __name__ == "__main__":
    main()
