"""The ``reshil`` command line.

    reshil tasks [--json]
    reshil eval --task peg_in_hole_easy --policy expert --episodes 50 --seed 0 [--json]
    reshil eval --task peg_in_hole_hard --policy random --operator sim
    reshil demos collect --task peg_in_hole_easy --n 20 --seed 0 --out demos/easy-20
    reshil demos info demos/easy-20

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


def _cmd_demos_collect(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from reshil import demos

    demos.check_output(args.out, overwrite=args.overwrite)  # before any work or progress bar
    with tqdm(total=args.n, desc=f"demos {args.task}", unit="demo", disable=args.quiet,
              file=sys.stderr) as bar:
        def progress(successes: int, attempts: int) -> None:
            bar.update(successes - bar.n)
            bar.set_postfix(attempts=attempts)

        path, metadata = demos.collect(args.task, episodes=args.n, seed=args.seed,
                                       out=args.out, overwrite=args.overwrite,
                                       progress=progress)
    print(f"wrote {metadata['episodes']} demonstrations ({metadata['transitions']} "
          f"transitions, {metadata['attempts']} attempts) to {path}")
    return 0


def _cmd_demos_info(args: argparse.Namespace) -> int:
    from reshil import demos

    info = demos.summary(args.path)
    if args.json:
        print(json.dumps(info))
        return 0
    width = max(len(name) for name in info)
    for name, value in info.items():
        shown = f"{value:.3f}" if isinstance(value, float) else value
        print(f"{name.replace('_', ' '):<{width}}  {shown}")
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

    demos_parser = commands.add_parser(
        "demos", help="record and inspect demonstration datasets",
        description="Record demonstrations from the human-like demonstrator (the scripted "
                    "expert with a person's variability: speed, noise, hesitations, "
                    "detours, aiming errors it corrects on contact), or summarise a dataset.")
    demos_commands = demos_parser.add_subparsers(dest="demos_command", required=True,
                                                 metavar="DEMOS_COMMAND")
    collect_parser = demos_commands.add_parser(
        "collect", help="record N successful demonstrations to a dataset directory",
        description="Record N successful demonstrations of a task into DIR (a TensorDict "
                    "memory map plus metadata.json; schema in reshil/demos.py). Initial "
                    "configurations are drawn apart from the evaluation configurations.")
    collect_parser.add_argument("--task", required=True, help="task name (see `reshil tasks`)")
    collect_parser.add_argument("--n", type=int, default=20,
                                help="successful demonstrations to record (default: 20)")
    collect_parser.add_argument("--seed", type=int, default=0,
                                help="seeds the configurations and the demonstrator")
    collect_parser.add_argument("--out", required=True, help="dataset directory to write")
    collect_parser.add_argument("--overwrite", action="store_true",
                                help="replace --out if it exists")
    collect_parser.add_argument("--quiet", action="store_true", help="no progress bar")
    collect_parser.set_defaults(func=_cmd_demos_collect)
    info_parser = demos_commands.add_parser("info", help="summarise a dataset",
                                            description="Summarise a demonstration dataset.")
    info_parser.add_argument("path", help="dataset directory")
    info_parser.add_argument("--json", action="store_true", help="print one JSON object")
    info_parser.set_defaults(func=_cmd_demos_info)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileExistsError, FileNotFoundError) as error:
        parser.exit(2, f"reshil {args.command}: error: {error}\n")


if __name__ == "__main__":
    sys.exit(main())
