"""How far a run's observations went outside its demonstrations' statistics.

The residual actor and the critics normalise their observation input with the
demonstrations' mean and std, the base policy's (a std is floored at
``reshil.base_policy.STD_FLOOR``, so a value that never moved in the demonstrations stays
finite). Online, the robot meets states the demonstrations did not hold. This reads a run's
online replay buffer from its latest checkpoint and its actor's normalisation from
``policy.pt``, and says how large the normalised inputs ``|z| = |o - mean| / std`` got:

    python benchmarks/input_range.py runs/paper/peg_in_hole_easy/res_hil/seed-0 [RUN ...]
    python benchmarks/input_range.py RUN --json

Per run: the observation's width, how many of its values had their std floored, the online
rows, the share of rows whose largest |z| is above 10, 20 and 100, the mean |z| and the
largest |z|, with the observation entry it is in and whether its std was floored. It
measures; it changes nothing.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np
import torch

import reshil_envs
from reshil import base_policy, files, keys
from reshil.run_folder import RunFolder

THRESHOLDS = (10.0, 20.0, 100.0)


def actor_normalisation(folder: RunFolder) -> tuple[torch.Tensor, torch.Tensor]:
    """(loc, scale) of the actor's observation normalisation, from the run's ``policy.pt``:
    the ``loc`` and ``scale`` buffers of its ``Normalise`` module (the residual actor's
    ``normalise``, the first module of HIL-SERL's actor)."""
    policy = files.load_weights(folder.path / "policy.pt", what="run policy")
    actor = policy.get("actor", {}) if isinstance(policy, dict) else {}
    width = policy.get("observation_dim") if isinstance(policy, dict) else None
    for name, loc in actor.items():
        prefix, _, leaf = name.rpartition(".")
        scale = actor.get(f"{prefix}.scale")
        if leaf == "loc" and scale is not None and loc.shape == scale.shape == (width,):
            return loc.float(), scale.float()
    raise ValueError(f"{folder.path}/policy.pt: its actor has no observation normalisation "
                     f"(loc and scale buffers of {width} values)")


def online_observations(folder: RunFolder) -> torch.Tensor:
    """The observations in the online buffer of the run's latest checkpoint."""
    checkpoint = folder.latest_checkpoint()
    if checkpoint is None or not checkpoint.is_dir():
        raise FileNotFoundError(f"{folder.path} holds no checkpoint (its online buffer is "
                                "in one)")
    files.verify_manifest(checkpoint)
    online = checkpoint / "buffers" / "online"
    rows = files.read_json(online / "buffer.json", what="the online buffer's size")["rows"]
    if not rows:
        raise ValueError(f"{folder.path}: the online buffer is empty")
    data = files.load_memmap(online / "rows", what="online transitions")
    return data.get(keys.OBSERVATION)[:rows].float()


def value_names(folder: RunFolder, width: int) -> list[str] | None:
    """The observation entry each of the ``width`` values belongs to (``wrench``,
    ``wrist_left_features``, ...), from the demonstrations the run keeps (their
    ``metadata.json`` names the entries in order) and the task's observation spec (each
    entry's size; the cameras' features share what is left); None if the run keeps none."""
    meta_file = folder.path / "base" / "demos" / "metadata.json"
    if not meta_file.is_file():
        return None
    metadata = files.read_json(meta_file, what="the run's demonstrations' metadata")
    names = metadata["observation_keys"]
    spec = reshil_envs.load(metadata["task"]).observation_spec()
    sizes = {name: int(np.prod(spec[name].shape)) for name in names if name in spec}
    cameras = [name for name in names if name not in sizes]
    left = width - sum(sizes.values())
    if cameras:
        sizes.update({name: left // len(cameras) for name in cameras})
    if sum(sizes.values()) != width:
        raise ValueError(f"{meta_file}: its entries hold {sum(sizes.values())} values, the "
                         f"observation {width}")
    return [name for name in names for _ in range(sizes[name])]


def input_range(run: str | pathlib.Path) -> dict:
    """The figures above for the run in folder ``run``."""
    folder = RunFolder(run)
    loc, scale = actor_normalisation(folder)
    observations = online_observations(folder)
    if observations.shape[-1] != loc.shape[-1]:
        raise ValueError(f"{folder.path}: observations of {observations.shape[-1]} values, "
                         f"a normalisation of {loc.shape[-1]}")
    z = ((observations - loc) / scale).abs()
    largest_per_row = z.max(dim=-1).values
    floored = scale <= base_policy.STD_FLOOR * (1 + 1e-4)  # float32 storage of the floor
    largest_at = int(z.max(dim=0).values.argmax())
    names = value_names(folder, loc.numel())
    return {"run": str(run), "values": int(loc.numel()), "floored": int(floored.sum()),
            "online_rows": int(observations.shape[0]),
            **{f"rows_above_{threshold:g}": float((largest_per_row > threshold).float().mean())
               for threshold in THRESHOLDS},
            "mean_abs_z": float(z.mean()), "max_abs_z": float(z.max()),
            "max_is_floored": bool(floored[largest_at]),
            "max_in": None if names is None else names[largest_at]}


def table(results: list[dict]) -> str:
    head = ["run", "values (floored)", "online rows",
            *[f"rows with max abs z > {threshold:g}" for threshold in THRESHOLDS],
            "mean abs z", "largest abs z"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for result in results:
        said = [result["max_in"] or "", "floored" if result["max_is_floored"] else ""]
        largest = f"{result['max_abs_z']:.0f}" + (f" ({', '.join(filter(None, said))})"
                                                 if any(said) else "")
        lines.append("| " + " | ".join([
            result["run"], f"{result['values']} ({result['floored']})",
            f"{result['online_rows']:,}",
            *[f"{result[f'rows_above_{threshold:g}']:.3f}" for threshold in THRESHOLDS],
            f"{result['mean_abs_z']:.2f}", largest]) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0] + " Reads each run's latest checkpoint.",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", help="run folders (reshil train --out) that "
                                                "hold a checkpoint")
    parser.add_argument("--json", action="store_true", help="JSON instead of a table")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    try:
        results = [input_range(run) for run in args.runs]
    except (ValueError, OSError) as error:
        parser.exit(2, f"input_range.py: error: {error}\n")
    print(json.dumps(results, indent=2) if args.json else table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
