"""Where a policy's cable episodes end: for each of the first N evaluation configurations,
the outcome, whether and when the cable was routed, the winding, the plug's tip relative to
the socket at the end (off its axis, and depth: negative is above the entrance) and the
peak contact force. It locates the cable tasks' failures for calibration (docs/notes.md, "Calibrating
the cable for ACT-20").

    python benchmarks/cable_failures.py \
        --policy base:runs/base_policy/cable_2cam/20demos-seed0/act.pt
    python benchmarks/cable_failures.py --task cable_3cam --policy expert --episodes 10
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

import reshil_envs
from reshil import task_tools, tasks


def episodes(task: str, policy_name: str, n: int) -> list[dict]:
    env = tasks.load(task, seed=0)
    policy = task_tools.make_policy(policy_name, env, seed=0, task=task)
    out = []
    for config in reshil_envs.evaluation_configs(env, n, 0):
        env.task.set_next_initial_config(config)
        timestep = env.reset()
        if hasattr(policy, "reset"):
            policy.reset()
        peak, routed_at = 0.0, None
        while not timestep.last():
            timestep = env.step(np.asarray(policy(timestep.observation), dtype=np.float64))
            peak = max(peak, float(np.linalg.norm(env.task.wrench[:3])))
            if routed_at is None and env.task.routed(env.physics):
                routed_at = env.task.steps
        tip = env.task.tip_in_socket_frame(env.physics)
        out.append({"success": env.task.success, "failure": env.task.failure.name.lower(),
                    "steps": env.task.steps, "routed_at": routed_at,
                    "winding_deg": env.task.winding_deg(env.physics),
                    "off_axis_mm": 1000 * float(np.hypot(tip[0], tip[1])),
                    "depth_mm": 1000 * float(tip[2]), "peak_force_n": peak})
    env.close()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="cable_2cam", choices=("cable_2cam", "cable_3cam"))
    parser.add_argument("--policy", required=True,
                        help="as for `reshil eval`: expert, random, zero, base:CKPT, run:DIR")
    parser.add_argument("--episodes", type=int, default=20)
    args = parser.parse_args()
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    torch.set_num_threads(1)
    rows = episodes(args.task, args.policy, args.episodes)
    print("| episode | outcome | steps | routed at step | winding | tip off axis | tip depth | "
          "peak force |")
    print("|---|---|---|---|---|---|---|---|")
    for i, r in enumerate(rows):
        outcome = "success" if r["success"] else r["failure"]
        print(f"| {i} | {outcome} | {r['steps']} | {r['routed_at'] or '-'} | "
              f"{r['winding_deg']:.0f} deg | {r['off_axis_mm']:.1f} mm | {r['depth_mm']:.1f} mm "
              f"| {r['peak_force_n']:.0f} N |")
    routed = [r for r in rows if r["routed_at"] is not None]
    print(f"\n{sum(r['success'] for r in rows)} of {len(rows)} succeeded; {len(routed)} routed, "
          f"their tips ending a median {np.median([r['off_axis_mm'] for r in routed]):.1f} mm "
          "off the socket's axis" if routed else "")


if __name__ == "__main__":
    main()
