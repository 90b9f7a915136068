"""The ``reshil`` command line.

    reshil tasks [--json]
    reshil eval --task peg_in_hole_easy --policy expert --episodes 50 --seed 0 [--json]
    reshil eval --task peg_in_hole_hard --policy random --operator sim

Run ``reshil COMMAND --help`` for each command's options.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Sequence


def _cmd_tasks(args: argparse.Namespace) -> int:
    from reshil import tasks

    names = tasks.task_names()
    if args.json:
        print(json.dumps({"tasks": names}))
    else:
        print("\n".join(names))
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from reshil import tasks

    tasks.check_task_name(args.task)
    if args.policy not in tasks.POLICY_NAMES:
        raise ValueError(f"unknown policy {args.policy!r}; valid policies: "
                         f"{', '.join(tasks.POLICY_NAMES)}")
    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")

    def progress(configs):
        return tqdm(configs, desc=f"eval {args.task} {args.policy}", unit="episode",
                    disable=args.quiet, file=sys.stderr)

    summary = tasks.evaluate(args.task, args.policy, episodes=args.episodes, seed=args.seed,
                             operator=args.operator, progress=progress)
    if args.json:
        print(json.dumps(summary))
        return 0
    cycle = summary["mean_cycle_time_s"]
    rows = [
        ("task", summary["task"]),
        ("policy", summary["policy"] + (" + simulated operator" if args.operator else "")),
        ("episodes", summary["episodes"]),
        ("success rate", f"{summary['success_rate']:.1%}"),
        ("mean cycle time (successes)", "-" if cycle is None else f"{cycle:.2f} s"),
        ("intervention ratio", f"{summary['intervention_ratio']:.3f}"),
        ("failures", ", ".join(f"{k}: {v}" for k, v in summary["failures"].items()) or "-"),
    ]
    width = max(len(name) for name, _ in rows)
    for name, value in rows:
        print(f"{name:<{width}}  {value}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="reshil",
        description="Human-in-the-loop residual RL (Res-HIL) on TorchRL, with simulated UR5 "
                    "insertion tasks.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    tasks_parser = commands.add_parser("tasks", help="list the registered simulated tasks",
                                       description="List the registered simulated tasks.")
    tasks_parser.add_argument("--json", action="store_true",
                              help="print one JSON object instead of one name per line")
    tasks_parser.set_defaults(func=_cmd_tasks)

    eval_parser = commands.add_parser(
        "eval", help="evaluate a policy on fixed initial configurations of a task",
        description="Evaluate a policy on a fixed list of initial configurations of a task. "
                    "The list is derived from --seed and is the same for every policy, so "
                    "results are comparable across policies and methods.")
    eval_parser.add_argument("--task", required=True, help="task name (see `reshil tasks`)")
    eval_parser.add_argument(
        "--policy", required=True,
        help="expert (scripted, privileged state), random (uniform actions) or zero "
             "(stand still)")
    eval_parser.add_argument(
        "--operator", choices=["sim"], default=None,
        help="put the simulated operator in the loop: it takes over when the motion is "
             "likely to fail and releases once the task is recoverable")
    eval_parser.add_argument("--episodes", type=int, default=50,
                             help="number of episodes (default: 50, the paper's protocol)")
    eval_parser.add_argument("--seed", type=int, default=0,
                             help="fixes the initial configurations, the random policy and "
                                  "the operator (default: 0)")
    eval_parser.add_argument("--json", action="store_true",
                             help="print one JSON object: episodes, success_rate, "
                                  "mean_cycle_time_s, intervention_ratio, mean_return, "
                                  "failures")
    eval_parser.add_argument("--quiet", action="store_true", help="no progress bar")
    eval_parser.set_defaults(func=_cmd_eval)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ValueError as error:
        parser.exit(2, f"reshil {args.command}: error: {error}\n")


if __name__ == "__main__":
    sys.exit(main())
