"""How well a frozen encoder's features predict what a pixel policy must perceive: a
linear probe per task, fitted on demonstration configurations and scored (R^2) on the
evaluation configurations, which neither the probe nor the default encoder ever saw.

    python benchmarks/encoder_probe.py                          # the default encoder (made once)
    python benchmarks/encoder_probe.py --encoder resnet10t.pth --tasks peg_in_hole_hard

Targets, read from the simulator at each probed moment:

- ``hole offset`` (3): the goal entrance minus the tool point (peg tip, lid edge, plug
  tip), m; ``in-hand tilt`` (peg: the peg's tilt in the fingers, rad); ``lid grasp``
  (vent: grasp offset along the lid and its tilt); ``plug grasp`` (cable: the plug's
  offset in the fingers); ``post offset`` (cable_3cam: the post minus the TCP).

Three inputs are probed, each a ridge regression on inputs standardised as the
policies' are (the std floored at ``reshil.base_policy.STD_FLOOR``; its penalty chosen on a
held-out fifth of the fitting moments): proprioception alone (what the
features must add to), proprioception with the encoder's features of every camera (the
pixel observation), and the same with an untrained ResNet-10 (what pretraining adds).
Moments: every ``--every``-th step of the scripted demonstrator's episodes (human-like).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

import reshil_envs  # before dm_control: sets MUJOCO_GL
from reshil import tasks
from reshil.base_policy import STD_FLOOR
from reshil.config import TrainConfig
from reshil.encoder import ResNetEncoder, load_encoder

PROBE_SEED = 1000  # the fitting moments' demonstration stream: not the default encoder's 0
PENALTIES = (1e-2, 1e-1, 1.0, 10.0, 100.0, 1000.0)


def targets(env) -> dict[str, np.ndarray]:
    """What the policy must perceive at this moment, by name."""
    task, physics = env.task, env.physics
    config = task.initial_config
    out = {"hole offset": task.goal_pose(physics)[0] - task.tool_point(physics)}
    if hasattr(config, "peg_tilt_rad"):
        out["in-hand tilt"] = np.array([config.peg_tilt_rad])
    if hasattr(config, "lid_tilt_rad"):
        out["lid grasp"] = np.array([config.grasp_offset_m, config.lid_tilt_rad])
    elif hasattr(config, "grasp_offset_m"):
        out["plug grasp"] = np.array([config.grasp_offset_m])
    if getattr(task.settings, "observe_obstacle", False):
        out["post offset"] = task.post_position(physics) - task.tcp_pose(physics)[0]
    return out


def moments(task: str, configs, episodes: int, every: int, image_size: int, seed: int):
    """(proprioception, images per camera, targets) at every ``every``-th step."""
    env = tasks.load(task, seed=seed, obs="pixels", image_size=image_size)
    demonstrator = reshil_envs.Demonstrator(env, seed=seed)
    proprio_keys, cameras = tasks.observation_keys(env), tasks.image_keys(env)
    rows = {"proprio": [], "images": [], "targets": []}
    for _ in range(episodes):
        env.task.set_next_initial_config(next(configs))
        timestep = env.reset()
        demonstrator.reset()
        step = 0
        while not timestep.last():
            if step % every == 0:
                rows["proprio"].append(tasks.flatten_observation(timestep.observation,
                                                                 proprio_keys))
                rows["images"].append(np.stack([timestep.observation[c] for c in cameras]))
                rows["targets"].append(targets(env))
            timestep = env.step(demonstrator())
            step += 1
    env.close()
    return rows


def encode(encoder, images: list[np.ndarray]) -> np.ndarray:
    with torch.no_grad():
        return np.stack([encoder(torch.from_numpy(batch)).reshape(-1).numpy()
                         for batch in images])


def ridge_r2(x_fit, y_fit, x_test, y_test) -> float:
    """R^2 on the test moments (mean over the target's dimensions) of a ridge fit whose
    penalty is chosen on the last fifth of the fitting moments.

    The inputs are standardised as the policies standardise theirs: by the fitting
    moments' mean and std, the std floored at ``STD_FLOOR``. (Without the floor, a feature
    that is all but dead on the fitting moments, std 1e-5, and fires on a test moment
    stands thousands of stds out there, and one such input ruins a fit that is otherwise
    good: the kept default encoder on peg_in_hole_hard, docs/results.md.)"""
    mean, std = x_fit.mean(0), np.maximum(x_fit.std(0), STD_FLOOR)
    x_fit, x_test = (x_fit - mean) / std, (x_test - mean) / std
    y_mean = y_fit.mean(0)

    def fit(x, y, penalty):
        gram = x.T @ x + penalty * np.eye(x.shape[1])
        return np.linalg.solve(gram, x.T @ (y - y_mean))

    def r2(x, y, weights):
        residual = ((y - y_mean - x @ weights) ** 2).sum(0)
        total = ((y - y.mean(0)) ** 2).sum(0) + 1e-12
        return float(np.mean(1 - residual / total))

    split = int(0.8 * len(x_fit))
    best = max(PENALTIES, key=lambda p: r2(x_fit[split:], y_fit[split:],
                                           fit(x_fit[:split], y_fit[:split], p)))
    return r2(x_test, y_test, fit(x_fit, y_fit, best))


def quiet_features(x_fit: np.ndarray, x_test: np.ndarray) -> dict:
    """The inputs that all but never vary on the fitting moments (std below
    ``STD_FLOOR``, where the policies' normalisation floors it), and how far out the
    test moments take them: their largest value in floored stds. A policy normalised on
    demonstrations meets such an input as far out of its data."""
    mean, std = x_fit.mean(0), x_fit.std(0)
    quiet = std < STD_FLOOR
    far = np.abs(x_test[:, quiet] - mean[quiet]) / STD_FLOOR
    return {"count": int(quiet.sum()), "max_test_stds": float(far.max()) if quiet.any() else 0.0,
            "test_moments_beyond_10": float((far > 10).any(1).mean()) if quiet.any() else 0.0}


def probe(task: str, encoders: dict, args) -> dict:
    env = tasks.load(task)
    fit_rows = moments(task, tasks.demonstration_configs(env, PROBE_SEED), args.fit_episodes,
                       args.every, args.image_size, PROBE_SEED)
    test_rows = moments(task, iter(reshil_envs.evaluation_configs(env, args.test_episodes, 0)),
                        args.test_episodes, args.every, args.image_size, 0)
    env.close()
    inputs = {"proprioception": (np.stack(fit_rows["proprio"]), np.stack(test_rows["proprio"]))}
    for name, encoder in encoders.items():
        inputs[f"proprioception + {name}"] = (
            np.hstack([inputs["proprioception"][0], encode(encoder, fit_rows["images"])]),
            np.hstack([inputs["proprioception"][1], encode(encoder, test_rows["images"])]))
    result = {"task": task, "fit_moments": len(fit_rows["proprio"]),
              "test_moments": len(test_rows["proprio"]), "r2": {},
              "quiet_features": {name: quiet_features(x_fit, x_test)
                                 for name, (x_fit, x_test) in inputs.items()}}
    for target in test_rows["targets"][0]:
        y_fit = np.stack([t[target] for t in fit_rows["targets"]])
        y_test = np.stack([t[target] for t in test_rows["targets"]])
        result["r2"][target] = {name: ridge_r2(x_fit, y_fit, x_test, y_test)
                                for name, (x_fit, x_test) in inputs.items()}
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--encoder", default="default",
                        help="default (the project's, made once under encoder.cache) or a "
                             "weights file")
    parser.add_argument("--tasks", nargs="+", default=tasks.task_names(),
                        choices=tasks.task_names())
    parser.add_argument("--image-size", type=int, default=84)
    parser.add_argument("--fit-episodes", type=int, default=30)
    parser.add_argument("--test-episodes", type=int, default=20)
    parser.add_argument("--every", type=int, default=5, help="probe every this many steps")
    parser.add_argument("--json", action="store_true", help="one JSON object per task")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.encoder == "default":
        from reshil.task_tools import default_encoder

        path = default_encoder(TrainConfig().encoder, args.image_size)
    else:
        path = args.encoder
    torch.manual_seed(0)
    encoders = {"encoder": load_encoder(path), "untrained ResNet-10": ResNetEncoder().freeze()}
    print(f"encoder {path} (fingerprint {encoders['encoder'].fingerprint()}), "
          f"{args.image_size} px")
    results = []
    for task in args.tasks:
        started = time.perf_counter()
        result = {**probe(task, encoders, args), "seconds": time.perf_counter() - started}
        results.append(result)
        if args.json:
            print(json.dumps(result), flush=True)
    columns = list(results[0]["r2"][next(iter(results[0]["r2"]))])
    print("\n| task | target | " + " | ".join(f"R^2 {c}" for c in columns) + " |")
    print("|---|---|" + "---|" * len(columns))
    for r in results:
        for target, scores in r["r2"].items():
            print(f"| {r['task']} | {target} | "
                  + " | ".join(f"{scores[c]:.2f}" for c in columns) + " |")
    print(f"\n| task | input | inputs with fitting std < {STD_FLOOR:g} | their largest "
          "test value (floored stds) | test moments with one beyond 10 |")
    print("|---|---|---|---|---|")
    for r in results:
        for name, quiet in r["quiet_features"].items():
            print(f"| {r['task']} | {name} | {quiet['count']} | {quiet['max_test_stds']:.0f} | "
                  f"{quiet['test_moments_beyond_10']:.0%} |")
    print(f"\nmoments: fit {results[0]['fit_moments']}, test {results[0]['test_moments']} "
          f"({results[0]['task']}); probes fitted on demonstration configurations "
          f"(seed {PROBE_SEED}), scored on evaluation configurations (seed 0)")


if __name__ == "__main__":
    main()
