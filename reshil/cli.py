"""The ``reshil`` command line.

    reshil tasks [--json]
    reshil eval --task peg_in_hole_easy --policy expert --episodes 50 --seed 0 [--json]
    reshil eval --task peg_in_hole_hard --policy random --operator sim
    reshil demos collect --task peg_in_hole_easy --n 20 --seed 0 --out demos/easy-20
    reshil demos info demos/easy-20
    reshil pretrain --task peg_in_hole_easy --demos demos/easy-20 --out act.pt
    reshil train res_hil task=peg_in_hole_easy seed=0
    reshil train --resume runs/train/res_hil-peg_in_hole_easy-seed0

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

    from reshil import task_tools, tasks

    if args.task is None or args.policy.startswith("run:"):
        return _eval_run(args)
    args.episodes = 50 if args.episodes is None else args.episodes
    args.seed = 0 if args.seed is None else args.seed
    tasks.check_task_name(args.task)
    if args.policy not in task_tools.POLICY_NAMES and not args.policy.startswith("base:"):
        raise ValueError(f"unknown policy {args.policy!r}; valid policies: "
                         f"{', '.join(task_tools.POLICY_NAMES)}, base:CKPT, run:RUN_DIR")
    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")

    def progress(configs):
        return tqdm(configs, desc=f"eval {args.task} {args.policy}", unit="episode",
                    disable=args.quiet, file=sys.stderr)

    encoder = None
    if args.encoder is not None:
        from reshil.encoder import load_encoder

        encoder = load_encoder(args.encoder)
    summary = task_tools.evaluate(args.task, args.policy, episodes=args.episodes,
                                  seed=args.seed, operator=args.operator, progress=progress,
                                  video=args.video, video_episodes=args.video_episodes,
                                  encoder=encoder)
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
    if args.operator:
        reasons = ", ".join(f"{k}: {v}" for k, v in summary["takeovers"].items())
        rows.append(("episodes taken over", f"{summary['episodes_taken_over']}"
                                             + (f" (takeovers: {reasons})" if reasons else "")))
    rows += [("video", path) for path in summary.get("videos", [])]
    width = max(len(name) for name, _ in rows)
    for name, value in rows:
        print(f"{name:<{width}}  {value}")
    return 0


def _ignore_torchrl_deprecations() -> None:
    """TorchRL 0.15 warns on import that its weight updaters are deprecated; nothing to act
    on."""
    import warnings

    warnings.filterwarnings("ignore", category=DeprecationWarning,
                            message=".*WeightUpdaterBase is deprecated.*")


def _eval_run(args: argparse.Namespace) -> int:
    """``reshil eval --policy run:DIR``: the run's final policy in its own recipe's
    evaluation env (any recipe, reshil's tasks or not), as its training evaluated it: no
    operator, no exploration noise. ``--task``, if given, must be the run's."""
    _ignore_torchrl_deprecations()
    from reshil import evaluation

    if not args.policy.startswith("run:"):
        raise ValueError("give --task, or --policy run:RUN_DIR to evaluate a run in its own "
                         "recipe's evaluation env")
    if args.encoder:
        raise ValueError("--encoder is for a pixel base:CKPT; a run keeps its own encoder")
    if args.operator:
        raise ValueError("--operator joins expert, random, zero and base: policies; a run's "
                         "policy is evaluated as its training evaluated it, with no operator")
    summary = evaluation.evaluate_run(args.policy.removeprefix("run:"), task=args.task,
                                      episodes=args.episodes, seed=args.seed,
                                      progress=not args.quiet, video=args.video,
                                      video_episodes=args.video_episodes)
    if args.json:
        print(json.dumps(summary))
        return 0
    videos = summary.pop("videos", [])
    width = max(map(len, summary))
    for name, value in summary.items():
        print(f"{name:<{width}}  {'-' if value is None else value}")
    for path in videos:
        print(f"{'video':<{width}}  {path}")
    return 0


def _cmd_render(args: argparse.Namespace) -> int:
    from reshil import task_tools, tasks

    tasks.check_task_name(args.task)
    result = task_tools.render_scene(args.task, seed=args.seed, out=args.out, size=args.size)
    outcome = "success" if result["success"] else f"failure ({result['failure']})"
    print(f"{args.task}, seed {args.seed}: expert episode of {result['steps']} steps, {outcome}")
    for path in result["images"]:
        print(path)
    return 0


def _pixel_encoder(name: str, image_size: int, *, quiet: bool):
    """The encoder a pixel dataset is made with: ``default`` (the project's, pretrained once
    and cached under runs/encoder) or a ResNet weights file."""
    from reshil.encoder import load_encoder
    from reshil.settings import EncoderConfig

    if not 16 <= image_size <= 480:
        raise ValueError(f"--image-size must be in [16, 480], got {image_size}")
    if name == "default":
        from reshil.task_tools import default_encoder

        return load_encoder(default_encoder(EncoderConfig(), image_size, progress=not quiet))
    return load_encoder(name)


def _cmd_demos_collect(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from reshil import demos
    from reshil.config import TrainConfig

    demos.check_output(args.out, overwrite=args.overwrite)  # before any work or progress bar
    # parsed and checked as train's demonstrator.* keys are
    settings = TrainConfig.from_overrides(
        [f"demonstrator.{item}" for item in args.demonstrator]).demonstrator
    encoder = None if args.obs == "state" else \
        _pixel_encoder(args.encoder, args.image_size, quiet=args.quiet)
    with tqdm(total=args.n, desc=f"demos {args.task}", unit="demo", disable=args.quiet,
              file=sys.stderr) as bar:
        def progress(successes: int, attempts: int) -> None:
            bar.update(successes - bar.n)
            bar.set_postfix(attempts=attempts)

        path, metadata = demos.collect(args.task, episodes=args.n, seed=args.seed,
                                       out=args.out, overwrite=args.overwrite,
                                       progress=progress, image_size=args.image_size,
                                       encoder=encoder, settings=settings)
    print(f"wrote {metadata['episodes']} demonstrations ({metadata['transitions']} "
          f"transitions, {metadata['attempts']} attempts) to {path}")
    return 0


def _print_episode(number: int, result: dict) -> None:
    outcome = "success" if result["success"] else f"failed ({result['failure']})"
    print(f"episode {number + 1}: {outcome}, {result['steps'] / 7:.1f} s", flush=True)


def _cmd_demos_record(args: argparse.Namespace) -> int:
    from reshil import demos, teleop

    demos.check_output(args.out, overwrite=args.overwrite)  # before the person's time
    path, metadata = teleop.record(args.task, args.device, episodes=args.n, seed=args.seed,
                                   out=args.out, overwrite=args.overwrite,
                                   report=_print_episode)
    print(f"wrote {metadata['episodes']} teleoperated demonstrations "
          f"({metadata['transitions']} transitions, {metadata['attempts']} tries) to {path}")
    return 0


def _cmd_teleop(args: argparse.Namespace) -> int:
    from reshil import teleop

    results = teleop.drive(args.task, args.device, episodes=args.episodes, seed=args.seed,
                           report=_print_episode)
    successes = sum(r["success"] for r in results)
    print(f"{successes}/{len(results)} episodes succeeded")
    return 0


def _cmd_demos_info(args: argparse.Namespace) -> int:
    from reshil import demos

    info = demos.summary(args.path)
    if args.json:
        print(json.dumps(info))
        return 0
    width = max(len(name) for name in info)
    for name, value in info.items():
        if isinstance(value, float):
            value = f"{value:.3f}"
        elif isinstance(value, dict):
            value = ", ".join(f"{library} {version}" for library, version in value.items())
        print(f"{name.replace('_', ' '):<{width}}  {value}")
    return 0


def _cmd_demos_show(args: argparse.Namespace) -> int:
    from reshil import demos

    result = demos.film(args.path, args.episode, args.out)
    how = "replayed in the simulator" if result["replayed"] else "its camera frames"
    print(f"episode {result['episode']} ({result['steps']} steps, {how}): {result['path']}")
    return 0


def _cmd_demos_rerender(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from reshil import demos

    encoder = _pixel_encoder(args.encoder, args.image_size, quiet=args.quiet)
    _, metadata = demos.load_dataset(args.path)
    bar = tqdm(total=metadata["episodes"], desc="re-render", unit="episode",
               disable=args.quiet, file=sys.stderr)
    path, renewed = demos.rerender(args.path, args.out, encoder=encoder,
                                   image_size=args.image_size, overwrite=args.overwrite,
                                   progress=lambda done: bar.update(done - bar.n))
    bar.close()
    print(f"{renewed['episodes']} episodes re-rendered at {args.image_size} px through "
          f"encoder {renewed['observation']['encoder']}: {path}")
    return 0


def _cmd_demos_export(args: argparse.Namespace) -> int:
    from reshil import lerobot

    if args.source.startswith("run:"):
        path, episodes = lerobot.export_interventions(args.source.removeprefix("run:"),
                                                      args.out, overwrite=args.overwrite)
        print(f"wrote the {episodes} episodes with a takeover to {path}")
    else:
        path = lerobot.export_dataset(args.source, args.out, overwrite=args.overwrite)
        print(f"wrote {path}")
    return 0


def _cmd_demos_import(args: argparse.Namespace) -> int:
    _ignore_torchrl_deprecations()  # TorchRL's LeRobot helpers import its collectors
    from reshil import lerobot

    columns = {}
    for item in args.columns:
        part, equals, column = item.partition("=")
        if not equals or not column:
            raise ValueError(f"expected PART=COLUMN, got {item!r}")
        columns[part] = column
    path, metadata = lerobot.import_dataset(args.source, args.out, task=args.task,
                                            key_map=columns, overwrite=args.overwrite)
    print(f"wrote {metadata['episodes']} demonstrations ({metadata['transitions']} "
          f"transitions) of {metadata['task']} to {path}")
    return 0


def _cmd_pretrain(args: argparse.Namespace) -> int:
    import pathlib

    import torch
    from tqdm import tqdm

    from reshil import base_policy, demos, files, settings, tasks

    tasks.check_task_name(args.task)
    files.check_output_file(args.out)  # before minutes of training
    # the pretraining's resumable state: the same command continues a stopped one from it
    state = pathlib.Path(f"{args.out}.pretrain-state")
    data, metadata = demos.load_dataset(args.demos)
    if metadata["task"] != args.task:
        raise ValueError(f"{args.demos} holds demonstrations of {metadata['task']!r}, "
                         f"not {args.task!r}")
    iterations = (settings.scaled_iterations(metadata["episodes"])
                  if args.iterations is None else args.iterations)
    config = base_policy.ACTConfig(iterations=iterations, seed=args.seed,
                                   chunk_size=args.chunk_size, hidden_dim=args.hidden_dim)
    threads = torch.get_num_threads()
    torch.set_num_threads(args.threads)
    try:
        with tqdm(total=config.iterations, desc=f"pretrain ACT on {metadata['episodes']} demos",
                  unit="it", disable=args.quiet, file=sys.stderr) as bar:
            def progress(iteration: int, loss: float) -> None:
                bar.update(iteration + 1 - bar.n)
                if iteration % 20 == 0:
                    bar.set_postfix(loss=f"{loss:.3f}")

            path = base_policy.pretrain_to(args.out, data, metadata, config,
                                           progress=progress, state_file=state)
    finally:
        torch.set_num_threads(threads)
    print(f"wrote {path} (ACT {config.hidden_dim} hidden, chunk {config.chunk_size}, "
          f"{config.iterations} iterations, {metadata['episodes']} demonstrations)")
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    import pathlib

    _ignore_torchrl_deprecations()
    # Only what resolves the config, before --print-config returns: torch and TorchRL take
    # seconds to import.
    from reshil import recipes
    from reshil.config import TrainConfig

    if args.resume:
        from reshil import run_folder

        # argparse reads the first key=value after --resume DIR as the recipe
        overrides = [*([args.recipe] if args.recipe and "=" in args.recipe else []),
                     *args.overrides]
        if (args.recipe and "=" not in args.recipe) or args.out or args.overwrite:
            raise ValueError("--resume RUN_DIR continues a run with its saved recipe, config "
                             "and folder; give no recipe, --out or --overwrite with it")
        extendable = ("budget_minutes", "budget_transitions_override")
        for item in overrides:
            if item.split("=", 1)[0] not in extendable:
                raise ValueError(f"--resume takes only a new budget ({', '.join(extendable)}), "
                                 f"not {item.split('=', 1)[0]!r}: the rest is the run's")
        folder = run_folder.RunFolder(args.resume)
        saved = folder.read_config()
        recipe, run_dir = saved["recipe"], pathlib.Path(args.resume)
        module, _ = recipes.resolve(recipe)
        saved_config = TrainConfig.from_dict(saved["config"])
        config = TrainConfig.from_overrides(overrides, base=saved_config.to_flat())
        before = saved_config.budget_transitions()
        if overrides and config.budget_transitions() == before:
            raise ValueError(f"the budget stays at {before} transitions (with "
                             "budget_transitions_override > 0, that key sets it; "
                             "budget_minutes does not)")
        if args.print_config:
            return _print_config(recipe, config, run_dir)
    else:
        if not args.recipe:
            raise ValueError("give a recipe (or --resume RUN_DIR); recipes: "
                             f"{', '.join(recipes.recipe_names())}")
        recipe = args.recipe
        module, values = recipes.resolve(recipe)
        config = TrainConfig.from_overrides(args.overrides, base=values).with_absolute_paths()
        run_dir = pathlib.Path(args.out or f"runs/train/{recipe}-{config.task}-seed{config.seed}")
        if args.print_config:
            return _print_config(recipe, config, run_dir)
        from reshil import files, run_folder

        folder = run_folder.RunFolder(run_dir)
        files.check_output_folder(run_dir)
        if folder.holds_run() and not args.overwrite:
            raise FileExistsError(f"{run_dir} holds a run; continue it with --resume {run_dir}, "
                                  "or pass --overwrite or another --out")
        if folder.holds_foreign_files():
            raise FileExistsError(f"{run_dir} holds files that are not a reshil run; give "
                                  "another --out (--overwrite replaces only a run)")
    import torch

    from reshil import files, report, run_folder, train

    run_folder.check_logger(config.logger)
    torch.set_num_threads(config.threads)  # the env and the learner share the cores
    replace = not args.resume and args.overwrite and folder.holds_run()
    if replace:
        folder.lock()  # a run another process is training is never replaced
    try:
        # a resumed run rebuilds from the base its folder keeps, wherever the folder is now
        setup = module.build(folder.rebuild_config(config) if args.resume else config,
                             progress=not args.quiet)
        if replace:
            # only now: everything the new run needs (its base, demonstrations) is there
            files.remove(run_dir)
    finally:
        folder.unlock()
    logger = run_folder.make_logger(config.logger, run_dir, recipe)
    rows = train.train(setup, config, run_dir, recipe=recipe, resume=bool(args.resume),
                       logger=logger, progress=not args.quiet)
    print(report.results_table(setup, config, rows, recipe=recipe))
    print(f"\nrun folder: {run_dir}\nplots: {run_dir / 'success_rate.png'}, "
          f"{run_dir / 'intervention_ratio.png'}")
    return 0


def _print_config(recipe: str, config, run_dir) -> int:
    """``--print-config``: the resolved run, as JSON; nothing is built or written."""
    import json

    print(json.dumps({"recipe": recipe, "run_dir": str(run_dir), "config": config.to_dict()},
                     indent=2))
    return 0


def _train_epilog(recipe: str | None = None) -> str:
    """The recipes, then every config key with ``recipe``'s value (res_hil's if None)."""
    from reshil import recipes
    from reshil.config import TrainConfig

    shown = recipes.resolve(recipe)[1] if recipe else {}
    lines = ["recipes:"]
    for name in recipes.recipe_names():
        module, values = recipes.resolve(name)
        changes = " ".join(f"{k}={v}" for k, v in values.items()) or "(the defaults below)"
        lines.append(f"  {name:<22} {changes}")
    lines += ["", f"config keys (key=value; defaults are the {recipe or 'res_hil'} recipe's):",
              TrainConfig.help_text(shown)]
    return "\n".join(lines)


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose epilog may be computed when help is printed (the train
    epilog imports the recipes, hence torch: too slow for every command's start)."""

    def __init__(self, *args, epilog_factory=None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.epilog_factory = epilog_factory

    def format_help(self) -> str:
        if self.epilog_factory is not None:
            self.epilog = self.epilog_factory()
        return super().format_help()


def _seed(text: str) -> int:
    """An argparse type: a seed numpy's generators take."""
    value = _integer(text)
    if not 0 <= value <= 2**32 - 1:
        raise argparse.ArgumentTypeError(f"must be in [0, 2**32 - 1], got {value}")
    return value


def _positive(text: str) -> int:
    """An argparse type: an integer >= 1."""
    value = _integer(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _threads(text: str) -> int:
    """An argparse type: a torch thread count (reshil.config.MAX_THREADS at most)."""
    from reshil.config import MAX_THREADS

    value = _positive(text)
    if value > MAX_THREADS:
        raise argparse.ArgumentTypeError(f"must be <= {MAX_THREADS}, got {value}")
    return value


def _integer(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text[:40]!r}") from None


def _add_person_arguments(parser: argparse.ArgumentParser) -> None:
    """--task, --device and --seed of the commands where a person drives a task."""
    parser.add_argument("--task", required=True, help="task name (see `reshil tasks`)")
    parser.add_argument("--device", required=True, choices=["keyboard", "spacemouse", "gamepad"])
    parser.add_argument("--seed", type=_seed, default=0, help="seeds the initial configurations")


def _recipe_asking_for_help(argv: list[str]) -> str | None:
    """The recipe of ``reshil train RECIPE ... --help``, so its help shows its own values;
    None without one (or for a name that is no recipe: the help lists them)."""
    if not argv or argv[0] != "train" or not {"-h", "--help"} & set(argv):
        return None
    skip = False
    for item in argv[1:]:
        if skip:
            skip = False
        elif item in ("--out", "--resume"):
            skip = True  # its value is a path, not a recipe
        elif not item.startswith("-") and "=" not in item:
            from reshil import recipes

            return item if item in recipes.recipe_names() or "." in item else None
    return None


def build_parser(help_recipe: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="reshil",
        description="Human-in-the-loop residual RL (Res-HIL) on TorchRL, with simulated UR5 "
                    "insertion tasks.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                     parser_class=_Parser)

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
    eval_parser.add_argument("--task", help="task name (see `reshil tasks`); needed but for "
                                            "--policy run:RUN_DIR, which is evaluated in its "
                                            "own recipe's evaluation env (any recipe, "
                                            "reshil's tasks or not; the run's episodes and "
                                            "seed unless given; --task must then be the "
                                            "run's)")
    eval_parser.add_argument(
        "--policy", required=True,
        help="expert (scripted, privileged state), random (uniform actions), zero "
             "(stand still), base:CKPT (a pretrained ACT base policy, `reshil pretrain`), or "
             "run:RUN_DIR (a training run's final policy, `reshil train`, evaluated as its "
             "training evaluated it)")
    eval_parser.add_argument(
        "--operator", choices=["sim"], default=None,
        help="put the simulated operator in the loop (not with run:): it takes over when the "
             "motion is likely to fail and releases once the task is recoverable")
    eval_parser.add_argument("--episodes", type=_positive, default=None,
                             help="number of episodes (default: 50, the paper's protocol; "
                                  "a run: its evaluation.episodes)")
    eval_parser.add_argument("--seed", type=_seed, default=None,
                             help="fixes the initial configurations, the random policy and "
                                  "the operator (default: 0; a run: its evaluation.seed)")
    eval_parser.add_argument("--json", action="store_true",
                             help="print one JSON object: episodes, success_rate, "
                                  "mean_cycle_time_s, intervention_ratio, mean_return, "
                                  "failures, episodes_taken_over, takeovers (by the "
                                  "operator's reason); for run: recipe, task, episodes, "
                                  "transitions, success_rate, mean_cycle_time_s, "
                                  "mean_abs_residual")
    eval_parser.add_argument("--video", metavar="DIR",
                             help="film the first --video-episodes episodes into DIR as "
                                  "MP4s: the scene and wrist cameras side by side, the "
                                  "operator's takeovers framed in red, the outcome at the end")
    eval_parser.add_argument("--video-episodes", type=_positive, default=3,
                             help="how many episodes --video films (default: 3)")
    eval_parser.add_argument("--encoder", metavar="FILE",
                             help="a pixel base's encoder weights (base:CKPT trained with "
                                  "obs=pixels; its run folder keeps them as "
                                  "base/encoder.pt)")
    eval_parser.add_argument("--quiet", action="store_true", help="no progress bar")
    eval_parser.set_defaults(func=_cmd_eval)

    render_parser = commands.add_parser(
        "render", help="write PNGs of a task's scene from every camera",
        description="Write one PNG per camera (the overview camera, the two wrist cameras, "
                    "and the task's side camera if it has one) at reset and at the end of "
                    "an expert episode, from the first evaluation configuration of --seed: "
                    "a look at the robot, the object and the target. Renders offscreen "
                    "(MUJOCO_GL=egl); no display needed.")
    render_parser.add_argument("--task", required=True, help="task name (see `reshil tasks`)")
    render_parser.add_argument("--seed", type=_seed, default=0,
                               help="picks the initial configuration (default: 0)")
    render_parser.add_argument("--out", required=True, help="directory for the PNGs")
    render_parser.add_argument("--size", type=int, default=256,
                               help="image height and width in pixels, 16-480 (default: 256)")
    render_parser.set_defaults(func=_cmd_render)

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
    collect_parser.add_argument("--n", type=_positive, default=20,
                                help="successful demonstrations to record (default: 20)")
    collect_parser.add_argument("--seed", type=_seed, default=0,
                                help="seeds the configurations and the demonstrator")
    collect_parser.add_argument("--out", required=True, help="dataset directory to write")
    collect_parser.add_argument("--overwrite", action="store_true",
                                help="replace --out if it exists")
    collect_parser.add_argument("--obs", choices=("state", "pixels"), default="state",
                                help="state (the default) or pixels: proprioception and each "
                                     "camera's features through the encoder, what obs=pixels "
                                     "trains on")
    collect_parser.add_argument("--image-size", type=int, default=84,
                                help="--obs pixels: camera images are this many pixels "
                                     "square (default: 84)")
    collect_parser.add_argument("--encoder", default="default",
                                help="--obs pixels: default (the project's encoder, made once "
                                     "under runs/encoder) or a ResNet weights file")
    collect_parser.add_argument("--demonstrator", action="append", default=[],
                                metavar="KEY=VALUE",
                                help="one of the demonstrator's settings, repeatable: the "
                                     "demonstrator.* keys of `reshil train --help` without "
                                     "their section (e.g. --demonstrator jitter=0.1)")
    collect_parser.add_argument("--quiet", action="store_true", help="no progress bar")
    collect_parser.set_defaults(func=_cmd_demos_collect)
    record_parser = demos_commands.add_parser(
        "record", help="record N teleoperated demonstrations (a person, in the viewer)",
        description="Drive the task yourself in MuJoCo's viewer at 7 Hz with a keyboard or "
                    "a SpaceMouse, and record N successful episodes into DIR, in the same "
                    "dataset format as `demos collect` (metadata.json's demonstrator says a "
                    "person made them). Keys: arrows move in x/y, Page Up/Down in z, "
                    "Insert/Delete, Home/End and [ / ] rotate; Enter toggles holding "
                    "control. Needs a display.")
    _add_person_arguments(record_parser)
    record_parser.add_argument("--n", type=_positive, default=20,
                               help="successful demonstrations to record (default: 20)")
    record_parser.add_argument("--out", required=True, help="dataset directory to write")
    record_parser.add_argument("--overwrite", action="store_true",
                               help="replace --out if it exists")
    record_parser.set_defaults(func=_cmd_demos_record)
    info_parser = demos_commands.add_parser("info", help="summarise a dataset",
                                            description="Summarise a demonstration dataset.")
    info_parser.add_argument("path", help="dataset directory")
    info_parser.add_argument("--json", action="store_true", help="print one JSON object")
    info_parser.set_defaults(func=_cmd_demos_info)

    show_parser = demos_commands.add_parser(
        "show", help="film one demonstration as an MP4",
        description="Film episode N of a dataset: a recorded episode is replayed in the "
                    "simulator from its initial configuration with its recorded actions "
                    "(and must end as recorded), the scene and wrist cameras side by side; "
                    "an imported dataset's camera frames are shown as they are.")
    show_parser.add_argument("path", help="dataset directory")
    show_parser.add_argument("--episode", type=_integer, default=0,
                             help="episode number, from 0 (default: 0)")
    show_parser.add_argument("--out", required=True, help="MP4 file to write")
    show_parser.set_defaults(func=_cmd_demos_show)

    rerender_parser = demos_commands.add_parser(
        "rerender", help="a recorded state dataset as pixel training's observations",
        description="Replay every episode of a recorded state dataset (collected or "
                    "teleoperated with `demos record`) from its initial configuration with "
                    "its recorded actions, and write a copy whose observations are what "
                    "obs=pixels trains on: proprioception and the cameras' features through "
                    "the encoder. Each episode must end as recorded. Use it as base.demos "
                    "in a pixel run, with a base pretrained on it (`reshil pretrain`).")
    rerender_parser.add_argument("path", help="state dataset directory")
    rerender_parser.add_argument("--out", required=True, help="dataset directory to write")
    rerender_parser.add_argument("--image-size", type=int, default=84,
                                 help="camera images are this many pixels square (default: 84)")
    rerender_parser.add_argument("--encoder", default="default",
                                 help="default (the project's encoder, made once under "
                                      "runs/encoder) or a ResNet weights file")
    rerender_parser.add_argument("--overwrite", action="store_true",
                                 help="replace --out if it holds a dataset")
    rerender_parser.add_argument("--quiet", action="store_true", help="no progress bar")
    rerender_parser.set_defaults(func=_cmd_demos_rerender)

    export_parser = demos_commands.add_parser(
        "export-lerobot", help="write a dataset, or a run's takeover episodes, as a "
                               "LeRobotDataset",
        description="Write a demonstration dataset (DATASET), or the episodes of a run in "
                    "which the operator took over (run:RUN_DIR, from its last checkpoint), "
                    "as a LeRobotDataset v3.0 folder (parquet frames, MP4 cameras, meta/; "
                    "reshil/lerobot.py lists the columns). Needs pyarrow: "
                    "pip install \"reshil[lerobot]\".")
    export_parser.add_argument("source", help="dataset directory, or run:RUN_DIR")
    export_parser.add_argument("--out", required=True, help="LeRobot dataset folder to write")
    export_parser.add_argument("--overwrite", action="store_true",
                               help="replace an existing LeRobot dataset at --out")
    export_parser.set_defaults(func=_cmd_demos_export)

    import_parser = demos_commands.add_parser(
        "import-lerobot", help="read a LeRobotDataset as demonstrations of a task",
        description="Read a LeRobotDataset v3.0 folder (state, actions, cameras) as a "
                    "demonstration dataset of TASK, for `reshil pretrain`. Its observation "
                    "must be the task's flat state observation, its action the 6-D relative "
                    "motion, at 7 Hz. Name the columns with PART=COLUMN (parts: "
                    "observation, action, next_observation, reward, done; defaults: "
                    "observation.state, action, next.observation.state, next.reward, "
                    "next.done; the last three may be missing). Needs pyarrow: "
                    "pip install \"reshil[lerobot]\".")
    import_parser.add_argument("source", help="LeRobot dataset folder")
    import_parser.add_argument("columns", nargs="*", metavar="PART=COLUMN",
                               help="where a part of each transition is (see above)")
    import_parser.add_argument("--task", required=True, help="task name (see `reshil tasks`)")
    import_parser.add_argument("--out", required=True, help="dataset directory to write")
    import_parser.add_argument("--overwrite", action="store_true",
                               help="replace an existing dataset at --out")
    import_parser.set_defaults(func=_cmd_demos_import)

    teleop_parser = commands.add_parser(
        "teleop", help="drive a simulated task by hand in the MuJoCo viewer",
        description="Drive a simulated task yourself at 7 Hz of wall-clock time, watching "
                    "MuJoCo's viewer: the device moves the tool relative to its pose, and "
                    "letting go holds it still. Keyboard: arrows move in x/y, Page Up/Down "
                    "in z, Insert/Delete, Home/End and [ / ] rotate; Enter toggles holding "
                    "control. SpaceMouse: needs hidapi (pip install -e \".[devices]\"). "
                    "Needs a display (a desktop, or xvfb-run).")
    _add_person_arguments(teleop_parser)
    teleop_parser.add_argument("--episodes", type=_positive, default=5,
                               help="episodes to drive (default: 5)")
    teleop_parser.set_defaults(func=_cmd_teleop)

    pretrain_parser = commands.add_parser(
        "pretrain", help="train the ACT base policy on a demonstration dataset",
        description="Train TorchRL's ACT (ACTModel + ACTLoss) on a demonstration dataset, "
                    "with observation and action normalisation from the demos and chunked "
                    "targets. The checkpoint holds weights, normalisation and config and "
                    "loads with torch.load(..., weights_only=True). Every 250 iterations the "
                    "pretraining's state is saved to OUT.pretrain-state: the same command "
                    "continues a stopped pretraining from it, to the same weights, and the "
                    "file goes once OUT is written.")
    pretrain_parser.add_argument("--task", required=True, help="task the demos are of")
    pretrain_parser.add_argument("--demos", required=True, help="dataset directory")
    pretrain_parser.add_argument("--out", required=True, help="checkpoint file to write")
    from reshil.config import ACTConfig  # light: no torch

    defaults = ACTConfig()
    pretrain_parser.add_argument(
        "--iterations", type=_positive, default=None,
        help="training iterations (default: 100 per demonstration, e.g. 2000 for 20 demos)")
    pretrain_parser.add_argument("--chunk-size", type=_positive, default=defaults.chunk_size,
                                 help=f"actions per chunk (default: {defaults.chunk_size})")
    pretrain_parser.add_argument("--hidden-dim", type=_positive, default=defaults.hidden_dim,
                                 help=f"transformer width (default: {defaults.hidden_dim})")
    pretrain_parser.add_argument("--seed", type=_seed, default=0)
    pretrain_parser.add_argument("--threads", type=_threads, default=1,
                                 help="torch threads (default: 1, which keeps its pace when "
                                      "other processes share the cores: "
                                      "benchmarks/pretrain_load.py)")
    pretrain_parser.add_argument("--quiet", action="store_true", help="no progress bar")
    pretrain_parser.set_defaults(func=_cmd_pretrain)
    train_parser = commands.add_parser(
        "train", help="train a recipe online (Res-HIL, its ablations) into a run folder",
        formatter_class=argparse.RawDescriptionHelpFormatter, epilog_factory=lambda: _train_epilog(help_recipe),
        description="Train RECIPE on a simulated task with the simulated operator in the "
                    "loop (operator=keyboard|spacemouse|gamepad puts you there instead, at "
                    "7 Hz, with the learner in parallel). The run folder gets config.json, metrics.csv (one row per "
                    "evaluation point), success/intervention plots, policy.pt and "
                    "checkpoints; --resume continues a run that was stopped. The base "
                    "policy comes from base.checkpoint=CKPT, or is made on the fly "
                    "(base.n_demos demos, ACT pretraining) and cached under base.cache.")
    train_parser.add_argument("recipe", nargs="?", help="recipe or preset name (below)")
    train_parser.add_argument("overrides", nargs="*", metavar="key=value",
                              help="config values over the recipe's (keys below)")
    train_parser.add_argument("--out", help="run folder (default: "
                                            "runs/train/RECIPE-TASK-seedSEED)")
    train_parser.add_argument("--resume", metavar="RUN_DIR",
                              help="continue a stopped run from its last checkpoint; "
                                   "budget_minutes=M or budget_transitions_override=N with "
                                   "it extends the run's budget")
    train_parser.add_argument("--overwrite", action="store_true",
                              help="replace the run folder if it holds a run")
    train_parser.add_argument("--quiet", action="store_true", help="no progress bars")
    train_parser.add_argument("--print-config", action="store_true",
                              help="print the resolved config (the recipe's values, then "
                                   "key=value) as JSON and run nothing")
    train_parser.set_defaults(func=_cmd_train)
    return parser




def _one_line(error: BaseException) -> str:
    """The error as one line of at most 300 characters (a long path is cut)."""
    if isinstance(error, OSError) and error.strerror and error.filename:
        text = f"{error.strerror}: {error.filename}"
    else:
        text = str(error)
    text = " ".join(text.split())
    return text if len(text) <= 300 else text[:297] + "..."


def main(argv: Sequence[str] | None = None) -> int:
    from reshil.devices import DeviceUnavailable

    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(help_recipe=_recipe_asking_for_help(argv))
    # Options and key=value items in any order: argparse stops filling the train
    # command's key=value list at the first option, so the rest is collected here.
    args, extras = parser.parse_known_args(argv)
    if extras:
        overrides = [item for item in extras if "=" in item and not item.startswith("-")]
        unknown = [item for item in extras if item not in overrides]
        if args.command != "train" or unknown:
            parser.error(f"unrecognized arguments: {' '.join(unknown or extras)[:200]}")
        args.overrides = [*args.overrides, *overrides]
    try:
        return args.func(args)
    except (ValueError, OSError, DeviceUnavailable) as error:
        parser.exit(2, f"reshil {args.command}: error: {_one_line(error)}\n")


if __name__ == "__main__":
    sys.exit(main())
