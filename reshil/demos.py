"""Demonstration datasets on disk.

A dataset is a directory:

- ``data/``: a TensorDict memory map, one row per transition, in time order:
  ``observation`` [N, D] float32 (the flat observation, in the order of
  ``metadata["observation_keys"]``, as ``reshil.tasks.make_env`` builds it), ``action``
  [N, 6] float32, ``episode`` and ``step`` [N] int64, and under ``next``: ``observation``,
  ``reward`` [N, 1] float32, ``done`` and ``terminated`` [N, 1] bool (True on each
  episode's last step; every recorded episode succeeded).
- ``metadata.json``: ``schema``, ``task``, ``seed``, ``episodes``, ``transitions``,
  ``attempts``, ``observation_keys``, ``observation_dim``, ``action_dim``, ``control_hz``,
  ``demonstrator`` (its settings), ``reshil_version``, ``libraries`` (the versions of
  ``reshil.library_versions()``), ``created`` (UTC).

It is written to a temporary directory and renamed into place, so a crash never leaves a
half-written dataset where a complete one is expected.
"""

from __future__ import annotations

import datetime
import json
import os
import pathlib
import shutil
from typing import Callable

import torch
from tensordict import TensorDict, TensorDictBase

import reshil
from reshil import keys

SCHEMA = 1


def build_dataset(arrays: dict) -> TensorDict:
    """The transition TensorDict from ``reshil.tasks.collect_demonstrations`` arrays."""
    n = len(arrays["action"])
    terminated = torch.as_tensor(arrays["terminated"], dtype=torch.bool).reshape(n, 1)
    return TensorDict({
        keys.OBSERVATION: torch.as_tensor(arrays["observation"], dtype=torch.float32),
        keys.ACTION: torch.as_tensor(arrays["action"], dtype=torch.float32),
        "episode": torch.as_tensor(arrays["episode"], dtype=torch.int64),
        "step": torch.as_tensor(arrays["step"], dtype=torch.int64),
        "next": TensorDict({
            keys.OBSERVATION: torch.as_tensor(arrays["next_observation"], dtype=torch.float32),
            keys.REWARD: torch.as_tensor(arrays["reward"], dtype=torch.float32).reshape(n, 1),
            keys.DONE: terminated.clone(),
            keys.TERMINATED: terminated,
        }, batch_size=[n]),
    }, batch_size=[n])


def check_output(path: str | pathlib.Path, *, overwrite: bool) -> pathlib.Path:
    path = pathlib.Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass --overwrite to replace it")
    return path


def save_dataset(path: str | pathlib.Path, data: TensorDictBase, metadata: dict, *,
                 overwrite: bool = False) -> pathlib.Path:
    """Writes ``data`` and ``metadata`` to ``path`` atomically (temporary dir, rename)."""
    path = check_output(path, overwrite=overwrite)
    staging = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir(parents=True)
    data.memmap_(staging / "data")
    (staging / "metadata.json").write_text(json.dumps(metadata, indent=2, sort_keys=True))
    if path.exists():
        shutil.rmtree(path)
    os.replace(staging, path)
    return path


def load_dataset(path: str | pathlib.Path) -> tuple[TensorDictBase, dict]:
    """Reads a dataset written by ``save_dataset``; clear errors for what is not one."""
    path = pathlib.Path(path)
    meta_file, data_dir = path / "metadata.json", path / "data"
    if not meta_file.is_file() or not data_dir.is_dir():
        raise FileNotFoundError(f"{path} is not a demonstration dataset: it needs "
                                "metadata.json and data/ (see reshil.demos)")
    try:
        metadata = json.loads(meta_file.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{meta_file} is not valid JSON: {error}") from error
    if metadata.get("schema") != SCHEMA:
        raise ValueError(f"{path} has dataset schema {metadata.get('schema')!r}; this "
                         f"version of reshil reads schema {SCHEMA}")
    data = TensorDict.load_memmap(data_dir)
    if data.shape[0] != metadata["transitions"]:
        raise ValueError(f"{path}: metadata says {metadata['transitions']} transitions, "
                         f"data holds {data.shape[0]}")
    return data, metadata


def collect(task: str, *, episodes: int, seed: int, out: str | pathlib.Path,
            overwrite: bool = False, progress: Callable[[int, int], None] | None = None
            ) -> tuple[pathlib.Path, dict]:
    """Records ``episodes`` demonstrations of ``task`` and writes them to ``out``."""
    from reshil import tasks

    tasks.check_task_name(task)
    out = check_output(out, overwrite=overwrite)  # fail before spending the time
    run = tasks.collect_demonstrations(task, episodes=episodes, seed=seed, progress=progress)
    data = build_dataset(run["arrays"])
    metadata = {
        "schema": SCHEMA, "task": task, "seed": seed, "episodes": episodes,
        "transitions": data.shape[0], "attempts": run["attempts"],
        "observation_keys": run["observation_keys"],
        "observation_dim": int(data[keys.OBSERVATION].shape[-1]),
        "action_dim": int(data[keys.ACTION].shape[-1]), "control_hz": tasks.CONTROL_HZ,
        "demonstrator": run["settings"], "reshil_version": reshil.__version__,
        "libraries": reshil.library_versions(),
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    return save_dataset(out, data, metadata, overwrite=overwrite), metadata


def summary(path: str | pathlib.Path) -> dict:
    """What ``reshil demos info`` prints."""
    data, metadata = load_dataset(path)
    lengths = torch.bincount(data["episode"]).float()
    return {
        "path": str(path), "task": metadata["task"], "seed": metadata["seed"],
        "episodes": metadata["episodes"], "transitions": metadata["transitions"],
        "attempts": metadata["attempts"],
        "demonstrator_success_rate": metadata["episodes"] / metadata["attempts"],
        "mean_episode_s": float(lengths.mean()) / metadata["control_hz"],
        "observation_dim": metadata["observation_dim"],
        "action_dim": metadata["action_dim"],
        "mean_abs_action": float(data[keys.ACTION].abs().mean()),
        "reshil_version": metadata["reshil_version"],
        # datasets written before the versions were recorded have none
        "libraries": metadata.get("libraries", "not recorded"),
        "created": metadata["created"],
    }
