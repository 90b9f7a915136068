"""ACT trained on 20 and on 100 demonstrations, in the layout of the paper's Table II rows
"ACT (20 demos)" and "ACT (100 demos)": success on 50 fixed evaluation configurations,
mean over seeds, for each registered task.

    python benchmarks/base_policy.py --out runs/base_policy            # 3 seeds, all tasks
    python benchmarks/base_policy.py --tasks peg_in_hole_easy --seeds 0 --iterations-per-demo 25
    python benchmarks/base_policy.py --tasks cable_3cam --demos 20 --threads 1   # one row
    python benchmarks/base_policy.py --obs pixels                     # from the cameras
    python benchmarks/base_policy.py --obs pixels --out results/2026-12-17-act-pixels --tables-only

With ``--obs pixels`` the bases learn from proprioception and the cameras' features
through the frozen encoder (``--encoder``: the default one, made once, or a weights file),
as ``reshil train act obs=pixels`` makes them; their cells are the ones such runs reuse.

Pretraining runs 100 iterations per demonstration by default (2000 for ACT-20, 10,000 for
ACT-100): the same number of passes over the data.

Demonstrations and checkpoints are cached under --out, so an interrupted run resumes.
"""

from __future__ import annotations

import argparse
import pathlib
import statistics
import time

import torch

import reshil
from reshil import base_policy, demos, files, settings, task_tools, tasks
from reshil_recipes.common import PRETRAIN_STATE, cache_cell

PAPER = {  # the paper's Table II (final success, %)
    "ACT (20 demos)": {"peg_in_hole_easy": 36, "peg_in_hole_hard": 28, "vent_insertion": 44,
                       "cable_2cam": 46, "cable_3cam": 70},
    "ACT (100 demos)": {"peg_in_hole_easy": 84, "peg_in_hole_hard": 60, "vent_insertion": 80,
                        "cable_2cam": 80, "cable_3cam": 92},
}


def run_one(task: str, n_demos: int, seed: int, out: pathlib.Path, iterations: int,
            episodes: int, encoder=None, image_size: int = 84) -> dict:
    observation = demos.observation_facts(
        "state" if encoder is None else "pixels", image_size,
        None if encoder is None else encoder.fingerprint())
    # the cells `reshil train` makes and reuses
    cell = cache_cell(out, task, n_demos, seed, observation)
    result_file = cell / "result.json"
    if result_file.is_file():
        result = files.read_json(result_file, what="a cached ACT evaluation")
        if result["iterations"] != iterations:
            raise SystemExit(f"{cell} holds a base pretrained for {result['iterations']} "
                             f"iterations, not {iterations}: pass another --out")
        return result
    cell.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    dataset = cell / "demos"
    if not dataset.is_dir():
        demos.collect(task, episodes=n_demos, seed=seed, out=dataset, image_size=image_size,
                      encoder=encoder)
    collected = time.perf_counter()
    checkpoint_path = cell / "act.pt"
    resumed = (cell / PRETRAIN_STATE).is_file()  # then pretrain_s is the rest's time only
    if not checkpoint_path.is_file():
        data, metadata = demos.load_dataset(dataset)
        config = base_policy.ACTConfig(iterations=iterations, seed=seed)
        # a stopped grid's pretraining continues from its state
        base_policy.pretrain_to(checkpoint_path, data, metadata, config,
                                state_file=cell / PRETRAIN_STATE)
    trained = time.perf_counter()
    summary = task_tools.evaluate(task, f"base:{checkpoint_path}", episodes=episodes, seed=0,
                                  encoder=encoder)
    result = {**summary, "n_demos": n_demos, "train_seed": seed, "iterations": iterations,
              "observation": observation,
              "libraries": reshil.library_versions(), "provenance": reshil.provenance(),
              "collect_s": collected - start, "pretrain_s": trained - collected,
              "pretrain_resumed": resumed,
              "eval_s": time.perf_counter() - trained}
    files.atomic_write_json(result_file, result)
    return result


def table_from_cells(out: pathlib.Path, task_list: list[str], seeds: list[int],
                     demo_counts: list[int], obs: str, image_size: int) -> str:
    """The rows' table from the finished cells' ``result.json``: success per seed and its
    mean, and the mean cycle time of the successes, the paper's success beside them;
    "not run" where a seed has no cell. Pixel cells are read whatever encoder they name,
    and the encoders found are listed."""
    encoders, lines = set(), []
    header = "| Method | " + " | ".join(task_list) + " |"
    for n_demos in sorted(set(demo_counts)):
        label = f"ACT ({n_demos} demos)"
        cells = []
        for task in task_list:
            success, cycle = {}, {}
            for seed in seeds:
                name = f"{n_demos}demos-seed{seed}" + (f"-{obs}{image_size}-*" if obs != "state"
                                                       else "")
                found = sorted((out / task).glob(f"{name}/result.json"))
                if len(found) > 1:
                    raise ValueError(f"{out / task}: cells of several encoders for "
                                     f"{n_demos} demos, seed {seed}: {found}")
                if found:
                    result = files.read_json(found[0], what="a cached ACT evaluation")
                    success[seed], cycle[seed] = result["success_rate"], \
                        result["mean_cycle_time_s"]
                    encoders.add(result["observation"].get("encoder"))
            if not success:
                cells.append("not run")
                continue
            per_seed = ", ".join(f"s{seed} {100 * rate:.0f}" for seed, rate in success.items())
            times = [t for t in cycle.values() if t is not None]
            cells.append(f"{100 * statistics.mean(success.values()):.0f} ({per_seed}; paper "
                         f"{PAPER[label].get(task, '-')}); "
                         + (f"{statistics.mean(times):.2f} s" if times else "no success"))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    said = f"observations: {obs}" + (
        f" ({image_size} px, encoder {', '.join(sorted(map(str, encoders)))})"
        if obs != "state" and encoders else "")
    return "\n".join([said, "", "Success % (per seed; the paper's); mean cycle time of the "
                       "successes", "", header, "|" + "---|" * (len(task_list) + 1), *lines])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="runs/base_policy", help="cache and results folder")
    parser.add_argument("--tasks", nargs="+", default=tasks.task_names())
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--iterations-per-demo", type=int,
                        default=settings.ITERATIONS_PER_DEMO,
                        help="pretraining iterations per demonstration (default: %(default)s)")
    parser.add_argument("--episodes", type=int, default=50, help="evaluation configurations")
    # 1: the cells are the ones `reshil train` makes and reuses (base.pretrain_threads=1),
    # which refuses a cell pretrained on another thread count
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--demos", type=int, nargs="+", choices=(20, 100), default=[20, 100],
                        help="which rows: ACT-20, ACT-100 or both (default: both)")
    parser.add_argument("--obs", choices=("state", "pixels"), default="state",
                        help="what the bases observe (default: state)")
    parser.add_argument("--image-size", type=int, default=84, help="--obs pixels: image size")
    parser.add_argument("--encoder", default="default",
                        help="--obs pixels: default (the project's, made once under "
                             "encoder.cache) or a ResNet weights file")
    parser.add_argument("--tables-only", action="store_true",
                        help="the table from the cells' result.json files under --out (with "
                             "--obs pixels, whatever encoder they name); run nothing")
    args = parser.parse_args()
    if args.tables_only:
        print(table_from_cells(pathlib.Path(args.out), args.tasks, args.seeds, args.demos,
                               args.obs, args.image_size))
        return
    encoder = None
    if args.obs == "pixels":
        from reshil.encoder import load_encoder
        from reshil.task_tools import default_encoder

        encoder = load_encoder(default_encoder(settings.EncoderConfig(), args.image_size)
                               if args.encoder == "default" else args.encoder)
    torch.set_num_threads(args.threads)
    out = pathlib.Path(args.out)
    rows = {}
    for n_demos in sorted(set(args.demos)):
        label = f"ACT ({n_demos} demos)"
        for task in args.tasks:
            iterations = settings.scaled_iterations(n_demos, args.iterations_per_demo)
            results = [run_one(task, n_demos, seed, out, iterations, args.episodes,
                               encoder=encoder, image_size=args.image_size)
                       for seed in args.seeds]
            rates = [100 * r["success_rate"] for r in results]
            rows.setdefault(label, {})[task] = (statistics.mean(rates), min(rates), max(rates))
            print(f"{label} {task}: {rates} "
                  f"(pretrain {statistics.mean(r['pretrain_s'] for r in results):.0f} s)")
    print(f"\nobservations: {args.obs}"
          + (f" ({args.image_size} px, encoder {encoder.fingerprint()})" if encoder else ""))
    header = "| Method | " + " | ".join(args.tasks) + " |"
    print("\n" + header + "\n|" + "---|" * (len(args.tasks) + 1))
    for label, cells in rows.items():
        shown = [f"{mean:.0f} ({low:.0f}-{high:.0f}; paper {PAPER[label].get(task, '-')})"
                 for task, (mean, low, high) in cells.items()]
        print(f"| {label} | " + " | ".join(shown) + " |")


if __name__ == "__main__":
    main()
