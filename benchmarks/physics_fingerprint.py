"""A fingerprint of each task's physics and cameras under the installed libraries: every
task stepped from its seed-0 reset with the same pseudo-random actions, its observations
hashed, and its first camera images hashed. Run it under two library versions (each in its
own environment) to see whether an upgrade would change the tasks, and so the results:

    python benchmarks/physics_fingerprint.py                       # every task, 150 steps
    python benchmarks/physics_fingerprint.py --tasks cable_2cam --steps 300

Equal hashes: the same observations, bit for bit.
"""

from __future__ import annotations

import argparse
import hashlib

import numpy as np

import reshil
from reshil_envs import load, task_names


def state_hash(task: str, steps: int) -> str:
    env = load(task, seed=0)
    spec = env.action_spec()
    generator = np.random.RandomState(0)
    digest = hashlib.sha256()
    time_step = env.reset()
    for _ in range(steps):
        action = 0.3 * generator.uniform(spec.minimum, spec.maximum).astype(spec.dtype)
        time_step = env.step(action)
        for name in sorted(time_step.observation):
            digest.update(np.ascontiguousarray(time_step.observation[name]).tobytes())
        if time_step.last():
            time_step = env.reset()
    return digest.hexdigest()[:16]


def image_hash(task: str) -> str:
    observation = load(task, seed=0, obs="pixels").reset().observation
    digest = hashlib.sha256()
    for name in sorted(observation):
        if np.asarray(observation[name]).ndim == 3:  # the cameras' H x W x 3 images
            digest.update(np.ascontiguousarray(observation[name]).tobytes())
    return digest.hexdigest()[:16]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=task_names(), choices=task_names())
    parser.add_argument("--steps", type=int, default=150, help="control steps per task")
    args = parser.parse_args()
    if args.steps < 1:
        parser.error("--steps must be positive")
    versions = reshil.library_versions()
    print(f"mujoco {versions['mujoco']}, dm_control {versions['dm_control']}, "
          f"CPU features {reshil.cpu_features()}")
    print("| task | observations after the steps | first camera images |")
    print("|---|---|---|")
    for task in args.tasks:
        print(f"| {task} | {state_hash(task, args.steps)} | {image_hash(task)} |", flush=True)


if __name__ == "__main__":
    main()
