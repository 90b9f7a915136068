"""Control steps per second of a task: the raw composer env and the TorchRL env with its
transforms, measured in one run, in free motion (the peg never touches anything).

    python benchmarks/env_speed.py                      # peg_in_hole_easy, 5 repeats
    python benchmarks/env_speed.py --task peg_in_hole_hard --steps 3000 --json

It also times dm_control's ``physics.step()`` called once per physics step against one call
for a whole control step: the cost that ``reshil_envs.Environment`` removes.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch

import reshil_envs  # before dm_control: sets MUJOCO_GL
from reshil.tasks import load, make_env, task_names


def free_motion_actions(steps: int) -> np.ndarray:
    """A smooth, bounded figure of motion 4-8 cm above the hole (excursions ~1.5 cm)."""
    t = np.arange(steps)[:, None]
    phases = np.array([[0.0, 1.0, 2.0, 0.5, 1.5, 2.5]])
    periods = np.array([[19.0, 23.0, 29.0, 31.0, 37.0, 41.0]])
    scale = np.array([[0.5, 0.5, 0.3, 0.3, 0.3, 0.3]])
    return scale * np.sin(2 * np.pi * t / periods + phases)


def time_raw(task: str, actions: np.ndarray, episode_steps: int) -> tuple[float, int]:
    env = load(task, seed=0)
    env.reset()
    contacts = 0
    start = time.perf_counter()
    for i, action in enumerate(actions):
        if i % episode_steps == 0:
            env.reset()
        env.step(action)
        contacts += env.physics.data.ncon > 0
    elapsed = time.perf_counter() - start
    env.close()
    return len(actions) / elapsed, contacts


def time_torchrl(task: str, actions: np.ndarray, episode_steps: int) -> float:
    env = make_env(task, seed=0)
    actions = torch.as_tensor(actions, dtype=torch.float32)
    td = env.reset()
    start = time.perf_counter()
    for i, action in enumerate(actions):
        if i % episode_steps == 0:
            td = env.reset()
        td["action"] = action
        _, td = env.step_and_maybe_reset(td)
    elapsed = time.perf_counter() - start
    env.close()
    return len(actions) / elapsed


def time_physics_calls(task: str, control_steps: int = 200) -> tuple[float, float]:
    """Microseconds per control step: ``physics.step()`` per physics step, and one
    ``physics.step(n)`` call."""
    env = load(task, seed=0)
    env.reset()
    physics, n = env.physics, env.task.physics_substeps
    start = time.perf_counter()
    for _ in range(control_steps):
        for _ in range(n):
            physics.step()
    per_call = (time.perf_counter() - start) / control_steps * 1e6
    start = time.perf_counter()
    for _ in range(control_steps):
        physics.step(n)
    batched = (time.perf_counter() - start) / control_steps * 1e6
    env.close()
    return per_call, batched


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="peg_in_hole_easy", choices=task_names())
    parser.add_argument("--steps", type=int, default=2000, help="control steps per repeat")
    parser.add_argument("--repeats", type=int, default=5, help="medians are over repeats")
    parser.add_argument("--episode-steps", type=int, default=100,
                        help="reset every this many steps (resets are part of the cost)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    torch.set_num_threads(1)

    actions = free_motion_actions(args.steps)
    raw, wrapped, ratios = [], [], []
    contacts = 0
    for _ in range(args.repeats):  # interleaved, so both see the same machine load
        rate, touched = time_raw(args.task, actions, args.episode_steps)
        raw.append(rate)
        contacts += touched
        wrapped.append(time_torchrl(args.task, actions, args.episode_steps))
        ratios.append(wrapped[-1] / raw[-1])
    per_call, batched = time_physics_calls(args.task)
    result = {
        "task": args.task,
        "steps": args.steps,
        "repeats": args.repeats,
        "raw_steps_per_s": statistics.median(raw),
        "torchrl_steps_per_s": statistics.median(wrapped),
        "torchrl_over_raw": statistics.median(ratios),
        "torchrl_overhead_ms_per_step": 1e3 * (1 / statistics.median(wrapped)
                                              - 1 / statistics.median(raw)),
        "steps_in_contact": contacts,
        "physics_us_per_control_step_one_call_per_physics_step": per_call,
        "physics_us_per_control_step_one_call": batched,
        "torch_threads": torch.get_num_threads(),
    }
    if args.json:
        print(json.dumps(result))
        return
    print(f"task {args.task}, {args.steps} control steps x {args.repeats} repeats, "
          f"1 torch thread, free motion ({contacts} steps with contact)")
    print(f"  raw composer env         {result['raw_steps_per_s']:8.0f} steps/s (median)")
    print(f"  TorchRL env + transforms {result['torchrl_steps_per_s']:8.0f} steps/s (median)")
    print(f"  ratio TorchRL / raw      {result['torchrl_over_raw']:8.2f} "
          f"(+{result['torchrl_overhead_ms_per_step']:.2f} ms per step)")
    print(f"  physics per control step: {per_call:.0f} us as {reshil_envs.base.PHYSICS_SUBSTEPS} "
          f"physics.step() calls, {batched:.0f} us as one call")


if __name__ == "__main__":
    main()
