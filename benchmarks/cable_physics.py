"""The cable tasks' physics choices, measured: the expert's episodes (routing with the cable
wrapped around the post, then the insertion) under each integrator, physics step and cable
model, in one run.

    python benchmarks/cable_physics.py                 # 10 episodes per variant
    python benchmarks/cable_physics.py --episodes 20 --json

Variants: the task as it ships (``implicitfast``, 14 steps of 10.2 ms, no bending
stiffness); the ``discrete`` integrator at 10.2 ms and at 5.1 ms; and flex elasticity
(bending stiffness, which needs ``discrete``) at 5.1 ms. For each: control steps per second
of the raw env with the expert driving it, success, jams, and the largest contact force.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import statistics
import time

import numpy as np

import reshil_envs  # before dm_control: sets MUJOCO_GL
from reshil_envs import cable

VARIANTS = {
    "as shipped: implicitfast, 14 x 10.2 ms": dict(integrator="implicitfast", substeps=14),
    "discrete, 14 x 10.2 ms": dict(integrator="discrete", substeps=14),
    "discrete, 28 x 5.1 ms": dict(integrator="discrete", substeps=28),
    "discrete, 28 x 5.1 ms, bending stiffness": dict(integrator="discrete", substeps=28,
                                                     young=2e6),
}


class _Variant(cable.CableRouting):
    """The cable task with another integrator, physics step or cable model."""

    def __init__(self, integrator: str, substeps: int, young: float | None = None) -> None:
        super().__init__(cable.CableSettings(observe_obstacle=False))
        self._substeps = substeps
        self.set_timesteps(control_timestep=self.control_timestep,
                           physics_timestep=self.control_timestep / substeps)
        root = self.root_entity.mjcf_model
        root.option.integrator = integrator
        if young is not None:
            flex = root.find("flexcomp", "cable")
            flex.elasticity.young = young
            flex.elasticity.poisson = 0.3
            flex.elasticity.thickness = 2 * cable.CABLE_RADIUS_M
            # composer's arena runs 5 noslip iterations; discrete refuses them with an
            # elastic flex
            root.option.noslip_iterations = 0

    @property
    def physics_substeps(self) -> int:
        return self._substeps


def measure(label: str, settings: dict, episodes: int) -> dict:
    try:
        env = reshil_envs.Environment(_Variant(**settings), random_state=0,
                                      recompile_mjcf_every_episode=False,
                                      strip_singleton_obs_buffer_dim=True, legacy_step=True)
    except ValueError as error:  # MuJoCo refuses the combination: report it as the result
        return {"variant": label, "episodes": 0, "steps_per_s": float("nan"),
                "success_rate": float("nan"), "outcomes": {"refused": str(error).splitlines()[-1]},
                "peak_force_n": float("nan")}
    expert = reshil_envs.make_expert(env)
    outcomes, steps, peak = collections.Counter(), 0, 0.0
    start = time.perf_counter()
    for config in reshil_envs.evaluation_configs(env, episodes, 0):
        env.task.set_next_initial_config(config)
        timestep = env.reset()
        expert.reset()
        while not timestep.last():
            timestep = env.step(expert())
            steps += 1
            peak = max(peak, float(np.linalg.norm(env.task.wrench[:3])))
        outcomes["success" if env.task.success else env.task.failure.name.lower()] += 1
    elapsed = time.perf_counter() - start
    env.close()
    return {"variant": label, "episodes": episodes, "steps_per_s": steps / elapsed,
            "success_rate": outcomes["success"] / episodes, "outcomes": dict(outcomes),
            "peak_force_n": peak}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=10, help="expert episodes per variant")
    parser.add_argument("--repeats", type=int, default=1,
                        help="repeats, interleaved; steps/s is their median")
    parser.add_argument("--json", action="store_true", help="print one JSON object per line")
    args = parser.parse_args()
    os.environ.setdefault("LP_NUM_THREADS", "1")
    results = {label: [] for label in VARIANTS}
    for _ in range(args.repeats):
        for label, settings in VARIANTS.items():
            results[label].append(measure(label, settings, args.episodes))
            print(f"measured: {results[label][-1]}", flush=True)
    if not args.json:
        print("\n| variant | steps/s with the expert | success | outcomes | peak force (N) |\n"
              "|---|---|---|---|---|")
    for label, runs in results.items():
        row = {**runs[-1], "steps_per_s": statistics.median(r["steps_per_s"] for r in runs)}
        if args.json:
            print(json.dumps(row))
        else:
            print(f"| {label} | {row['steps_per_s']:.0f} | {row['success_rate']:.0%} | "
                  f"{row['outcomes']} | {row['peak_force_n']:.0f} |")


if __name__ == "__main__":
    main()
