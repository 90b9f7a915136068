"""What misalignment at the hole entrance does the task absorb without any correction?

The simulated operator treats a peg that arrives misaligned within ``near_height_m`` of the
entrance, heading in, as a danger (``OperatorSettings.lateral_tol_m`` / ``angle_tol_deg``).
A person accepts what the chamfer and the compliant controller absorb. This measures it:
the peg tip is put 12 mm above the entrance, ``lateral`` off the axis in 4 directions, with
the peg tilted in the hand by ``tilt``, and the tool then drives straight in at full speed
with no correction. It prints the successes out of 4 for each cell.

    python benchmarks/operator_tolerance.py                      # peg_in_hole_easy
    python benchmarks/operator_tolerance.py --tilts 0 4 8 10 --laterals-mm 0 2 3 4 5
"""

from __future__ import annotations

import argparse

import numpy as np

import reshil_envs
from reshil_envs.peg_in_hole import PegInHoleConfig


def place_tip(env, direction, lateral_m: float, tilt_deg: float, height_m: float):
    """Resets with the peg tip at ``lateral_m`` along ``direction`` and ``height_m`` above
    the entrance (entrance frame), found by a few fixed-point corrections of the TCP."""
    offset = np.array([0.0, 0.0, 0.05])
    for _ in range(4):
        config = PegInHoleConfig(peg_tilt_rad=np.deg2rad(tilt_deg), gripper_rotvec=(0, 0, 0),
                                 tcp_offset=tuple(offset), target_error=(0, 0, 0),
                                 tilt_estimate_error_rad=0.0)
        env.task.set_next_initial_config(config)
        timestep = env.reset()
        tip, _ = env.task.peg_in_entrance_frame(env.physics)
        entrance_rot = env.task.entrance_pose(env.physics)[1]
        wanted = np.array([lateral_m * direction[0], lateral_m * direction[1], -height_m])
        offset = offset + entrance_rot @ (wanted - tip)
    return timestep, entrance_rot


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="peg_in_hole_easy")
    parser.add_argument("--tilts", type=float, nargs="+", default=[0, 2, 4, 6, 8, 10, 12])
    parser.add_argument("--laterals-mm", type=float, nargs="+", default=[0, 1, 2, 3, 4, 5, 6])
    parser.add_argument("--height-mm", type=float, default=12.0)
    args = parser.parse_args()
    env = reshil_envs.load(args.task, seed=0)
    print("| tilt in hand | " + " | ".join(f"{x:g} mm" for x in args.laterals_mm) + " |")
    print("|---|" + "---|" * len(args.laterals_mm))
    for tilt in args.tilts:
        cells = []
        for lateral_mm in args.laterals_mm:
            successes = 0
            for angle in np.linspace(0, 2 * np.pi, 4, endpoint=False):
                timestep, entrance_rot = place_tip(env, (np.cos(angle), np.sin(angle)),
                                                   lateral_mm / 1000, tilt,
                                                   args.height_mm / 1000)
                straight_in = np.zeros(6)
                straight_in[:3] = entrance_rot[:, 2]  # full speed along the hole axis
                while not timestep.last():
                    timestep = env.step(straight_in)
                successes += bool(env.task.success)
            cells.append(f"{successes}/4")
        print(f"| {tilt:g}° | " + " | ".join(cells) + " |", flush=True)
    env.close()


if __name__ == "__main__":
    main()
