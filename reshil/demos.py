"""Demonstration datasets on disk.

A dataset is a directory:

- ``data/``: a TensorDict memory map, one row per transition, in time order:
  ``observation`` [N, D] float32 (the flat observation, in the order of
  ``metadata["observation_keys"]``, as ``reshil.tasks.make_env`` builds it), ``action``
  [N, 6] float32, ``episode`` and ``step`` [N] int64, and under ``next``: ``observation``,
  ``reward`` [N, 1] float32, ``done`` and ``terminated`` [N, 1] bool (True on each
  episode's last step; every recorded episode succeeded). A dataset imported from
  LeRobot (``reshil.lerobot``) may hold camera frames too: ``images/CAM`` [N, H, W, 3]
  uint8.
- ``metadata.json``: ``schema``, ``task``, ``seed``, ``episodes``, ``transitions``,
  ``observation`` (``observation_facts``: state, or pixel features of which encoder),
  ``attempts``, ``observation_keys``, ``observation_dim``, ``action_dim``, ``control_hz``,
  ``demonstrator`` (its settings), ``reshil_version``, ``libraries`` (the versions of
  ``reshil.library_versions()``), ``created`` (UTC), and for a recorded dataset
  ``episode_attempts``: which attempt each episode was, so its initial configuration
  (the attempt's in ``demonstration_configs(seed)``) and so the episode can be replayed
  (``film``).

It is written to a staging directory and renamed into place, so a crash never leaves a
half-written dataset where a complete one is expected; ``data/MANIFEST.json`` records each
file's size and checksum, and loading checks them (``reshil.files``).
"""

from __future__ import annotations

import datetime
import os
import pathlib
from typing import Callable

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

import reshil
from reshil import files, keys

# 2: metadata.json says what the observations are (``observation``); a schema-1 dataset
# (before pixel training) is read as what it is, state observations.
SCHEMA = 2
READABLE_SCHEMAS = (1, 2)
STATE_OBSERVATION = {"obs": "state"}  # what a schema-1 dataset holds


def observation_facts(obs: str, image_size: int | None = None,
                      encoder_fingerprint: str | None = None) -> dict:
    """metadata.json's ``observation``: ``{"obs": "state"}``, or for pixel training
    ``{"obs": "pixels", "image_size": 84, "encoder": FINGERPRINT}`` (the features in the
    observations are that encoder's)."""
    if obs == "state":
        return dict(STATE_OBSERVATION)
    return {"obs": obs, "image_size": int(image_size), "encoder": encoder_fingerprint}


def check_observation(metadata: dict, wanted: dict, path) -> None:
    """Refuses a dataset whose observations are not ``wanted`` (``observation_facts``)."""
    held = metadata.get("observation", STATE_OBSERVATION)
    if held != wanted:
        def name(facts: dict) -> str:
            if facts.get("obs") == "state":
                return "state observations"
            return (f"{facts.get('obs')} observations at {facts.get('image_size')} px "
                    f"through encoder {facts.get('encoder')}")

        raise ValueError(f"{path} holds {name(held)}, the run needs {name(wanted)}: "
                         "collect it again with the run's settings (a recorded dataset's "
                         "episodes replay: `reshil demos show`)")


def build_dataset(arrays: dict) -> TensorDict:
    """The transition TensorDict from ``reshil.task_tools.collect_demonstrations`` arrays."""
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
    """``path`` if a dataset may be written there: new, or (with ``overwrite``) a dataset."""
    path = pathlib.Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass --overwrite to replace it")
    if path.exists() and not (path / "metadata.json").is_file():
        raise FileExistsError(f"{path} exists and is not a demonstration dataset; "
                              "--overwrite replaces only a dataset")
    return files.check_output_folder(path)


def save_dataset(path: str | pathlib.Path, data: TensorDictBase, metadata: dict, *,
                 overwrite: bool = False) -> pathlib.Path:
    """Writes ``data`` (with its manifest) and ``metadata`` to a staging folder and renames
    it to ``path``."""
    path = check_output(path, overwrite=overwrite)
    path.parent.mkdir(parents=True, exist_ok=True)
    staging = files.staging_path(path)
    files.remove(staging)
    staging.mkdir()
    files.save_memmap(data, staging / "data")
    files.atomic_write_json(staging / "metadata.json", metadata)
    if path.exists():
        files.remove(path)
    os.replace(staging, path)
    return path


# metadata.json: each key a dataset must have, and its type.
# An imported dataset's seed is null: it was not drawn from this project's seeded
# configuration stream, so there is no seed to record.
METADATA_TYPES = {"schema": int, "task": str, "seed": (int, type(None)), "episodes": int,
                  "transitions": int, "attempts": int, "observation_keys": list,
                  "observation_dim": int, "action_dim": int, "control_hz": (int, float),
                  "reshil_version": str, "created": str}


_TYPE_NAMES = {"seed": "an int or null", "control_hz": "a number"}


def _check_metadata(metadata, meta_file: pathlib.Path) -> dict:
    if not isinstance(metadata, dict):
        raise files.DataFileError(f"{meta_file} must hold a JSON object, got "
                                  f"{type(metadata).__name__}")
    if metadata.get("schema") not in READABLE_SCHEMAS:
        raise files.DataFileError(f"{meta_file}: dataset schema {metadata.get('schema')!r}; "
                                  f"this version of reshil reads schemas "
                                  f"{', '.join(map(str, READABLE_SCHEMAS))}")
    observation = metadata.get("observation", STATE_OBSERVATION)
    if metadata["schema"] >= 2 and (not isinstance(observation, dict) or
                                    observation.get("obs") not in ("state", "pixels")):
        raise files.DataFileError(f"{meta_file}: 'observation' must say obs: state or "
                                  f"pixels, got {observation!r}")
    for name, kind in METADATA_TYPES.items():
        value = metadata.get(name)
        if name not in metadata or not isinstance(value, kind) or isinstance(value, bool):
            raise files.DataFileError(f"{meta_file}: {name!r} is missing or not "
                                      f"{_TYPE_NAMES.get(name, getattr(kind, '__name__', ''))}")
    for name in ("episodes", "transitions", "attempts", "observation_dim", "action_dim",
                 "control_hz"):
        if metadata[name] < 1:
            raise files.DataFileError(f"{meta_file}: {name!r} must be >= 1, got "
                                      f"{metadata[name]}")
    if metadata["attempts"] < metadata["episodes"]:
        raise files.DataFileError(f"{meta_file}: fewer attempts ({metadata['attempts']}) "
                                  f"than episodes ({metadata['episodes']})")
    return metadata


def _check_data(data: TensorDictBase, metadata: dict, path: pathlib.Path) -> None:
    n, obs, act = metadata["transitions"], metadata["observation_dim"], metadata["action_dim"]
    expected = {keys.OBSERVATION: (n, obs), keys.ACTION: (n, act), "episode": (n,),
                "step": (n,), ("next", keys.OBSERVATION): (n, obs),
                ("next", keys.REWARD): (n, 1), ("next", keys.DONE): (n, 1),
                ("next", keys.TERMINATED): (n, 1)}
    for key, shape in expected.items():
        value = data.get(key, None)
        name = "/".join(key) if isinstance(key, tuple) else key
        if value is None:
            raise files.DataFileError(f"{path}: the data has no {name!r}")
        if tuple(value.shape) != shape:
            raise files.DataFileError(f"{path}: {name!r} has shape {tuple(value.shape)}, "
                                      f"metadata.json implies {shape}")
    episode = data["episode"]
    if int(episode.min()) < 0 or int(episode.max()) >= metadata["episodes"]:
        raise files.DataFileError(f"{path}: episode numbers outside 0..{metadata['episodes'] - 1}")
    if not torch.isfinite(data[keys.OBSERVATION]).all() or \
            not torch.isfinite(data[keys.ACTION]).all():
        raise files.DataFileError(f"{path}: observations or actions hold NaN or inf")


def load_dataset(path: str | pathlib.Path) -> tuple[TensorDictBase, dict]:
    """Reads a dataset written by ``save_dataset``: the data checked against its manifest
    and against ``metadata.json``, loaded without unpickling anything; one-line errors
    for what is not a whole dataset."""
    path = pathlib.Path(path)
    meta_file, data_dir = path / "metadata.json", path / "data"
    if not meta_file.is_file() or not data_dir.is_dir():
        raise FileNotFoundError(f"{path} is not a demonstration dataset: it needs "
                                "metadata.json and data/ (see reshil.demos)")
    metadata = _check_metadata(files.read_json(meta_file, what="dataset metadata"),
                               meta_file)
    data = files.load_memmap(data_dir, what="demonstration data")
    if data.batch_dims != 1 or data.shape[0] != metadata["transitions"]:
        raise files.DataFileError(f"{path}: metadata says {metadata['transitions']} "
                                  f"transitions, the data holds {tuple(data.shape)}")
    _check_data(data, metadata, path)
    return data, metadata


def collect(task: str, *, episodes: int, seed: int, out: str | pathlib.Path,
            overwrite: bool = False, progress: Callable[[int, int], None] | None = None,
            image_size: int = 84, encoder=None,
            settings=None) -> tuple[pathlib.Path, dict]:
    """Records ``episodes`` demonstrations of ``task`` by the scripted demonstrator
    (``settings``: its ``reshil_envs.DemonstratorSettings``, the defaults when None) and
    writes them to ``out``: with state observations, or with an ``encoder``
    (``reshil.encoder.ResNetEncoder``) the pixel observations pixel training sees
    (proprioception and each camera's features at ``image_size``)."""
    from reshil import task_tools, tasks

    tasks.check_task_name(task)
    out = check_output(out, overwrite=overwrite)  # fail before spending the time
    obs = "state" if encoder is None else "pixels"
    run = task_tools.collect_demonstrations(task, episodes=episodes, seed=seed,
                                            settings=settings, progress=progress, obs=obs,
                                            image_size=image_size, encoder=encoder)
    data = build_dataset(run["arrays"])
    metadata = {
        "schema": SCHEMA, "task": task, "seed": seed, "episodes": episodes,
        "transitions": data.shape[0], "attempts": run["attempts"],
        "observation": observation_facts(obs, image_size,
                                         None if encoder is None else encoder.fingerprint()),
        "episode_attempts": run["episode_attempts"],
        "observation_keys": run["observation_keys"],
        "observation_dim": int(data[keys.OBSERVATION].shape[-1]),
        "action_dim": int(data[keys.ACTION].shape[-1]), "control_hz": tasks.CONTROL_HZ,
        "demonstrator": run["settings"], "reshil_version": reshil.__version__,
        "libraries": reshil.library_versions(),
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    return save_dataset(out, data, metadata, overwrite=overwrite), metadata


def film(path: str | pathlib.Path, episode: int, out: str | pathlib.Path, *,
         size: int = 160) -> dict:
    """An MP4 of demonstration ``episode`` of the dataset at ``path`` (``reshil.video``).
    A recorded dataset's episode is replayed in the simulator from its initial
    configuration with its recorded actions, and must end as it was recorded (a success
    at its recorded length); a dataset with camera frames (``images/CAM``) shows those."""
    from reshil import tasks, video

    data, metadata = load_dataset(path)
    if not 0 <= episode < metadata["episodes"]:
        raise ValueError(f"{path} holds episodes 0..{metadata['episodes'] - 1}, not {episode}")
    out = files.check_output_file(out)
    rows = data[data["episode"] == episode]
    steps = rows.shape[0]
    if "images" in data.keys():
        cameras = rows.get("images")
        frames = [np.concatenate([cameras.get(name)[index].numpy()
                                  for name in sorted(cameras.keys())], axis=1)
                  for index in range(steps)]
        written = video.write_mp4(frames, out)
        return {"path": str(written), "episode": episode, "steps": steps, "replayed": False}
    starts = _episode_starts(metadata, path)
    env = tasks.load(metadata["task"], seed=metadata["seed"])
    filmer = video.Filmer(env, size=size, driver=_driver(metadata))
    configs = _episode_configs(env, metadata, starts)
    for _ in range(episode):
        next(configs)
    _replay(env, next(configs), rows[keys.ACTION], path, episode,
            observe=lambda timestep: filmer.capture())
    reason = "" if env.task.success else video.failure_reason(env)
    frames = filmer.finish(success=bool(env.task.success), reason=reason)
    env.close()
    written = video.write_mp4(frames, out)
    return {"path": str(written), "episode": episode, "steps": steps, "replayed": True}


def _episode_starts(metadata: dict, path) -> list:
    """Where each recorded episode started in the seeded stream of configurations, or a
    one-line error for a dataset that cannot be replayed."""
    starts = metadata.get("episode_attempts")
    if (metadata["seed"] is None or not isinstance(starts, list)
            or len(starts) != metadata["episodes"]):
        raise files.DataFileError(f"{path} does not record where each episode started "
                                  "(metadata.json: seed and episode_attempts; datasets "
                                  "collected before they were kept, and imported ones, do "
                                  "not): collect it again to replay it")
    return starts


def _episode_configs(env, metadata: dict, starts: list):
    """Each recorded episode's initial configuration, in episode order (from the
    dataset's ``episode_attempts`` and ``demonstration_configs(seed)``)."""
    from reshil import tasks

    stream, position = tasks.demonstration_configs(env, metadata["seed"]), 0
    for attempt in starts:
        for _ in range(int(attempt) - position):
            next(stream)
        position = int(attempt) + 1
        yield next(stream)


def _replay(env, config, actions: torch.Tensor, path, episode: int, *,
            observe: Callable) -> None:
    """Replays one recorded episode in the raw ``env`` from ``config`` with its
    ``actions``, calling ``observe(timestep)`` after the reset and every step. It must end
    as recorded (a success at the recorded length), or this raises."""
    env.task.set_next_initial_config(config)
    observe(env.reset())
    for action in actions.double().numpy():
        timestep = env.step(action)
        observe(timestep)
        if timestep.last():
            break
    replayed = {"success": bool(env.task.success), "steps": int(env.task.steps)}
    if replayed != {"success": True, "steps": len(actions)}:
        raise RuntimeError(f"episode {episode} of {path} replays as a "
                           f"{'success' if replayed['success'] else 'failure'} in "
                           f"{replayed['steps']} steps, recorded as a success in "
                           f"{len(actions)}: the simulator or the task changed since it was "
                           "recorded")


def rerender(path: str | pathlib.Path, out: str | pathlib.Path, *, encoder,
             image_size: int = 84, overwrite: bool = False,
             progress: Callable[[int], None] | None = None) -> tuple[pathlib.Path, dict]:
    """A pixel-training copy of a recorded state dataset: every episode replayed from its
    initial configuration with its recorded actions (each must end as recorded), its
    observations now proprioception and the cameras' features through ``encoder`` at
    ``image_size``. The actions, rewards and episodes are the recorded ones. (The replay
    steps the recorded float32 actions, so its states are the recorded episode's to within
    that rounding: on the vent, features within 2e-5 of a pixel dataset collected
    directly.)
    ``progress(episodes_done)`` is called after every episode."""
    from reshil import tasks

    data, metadata = load_dataset(path)
    out = check_output(out, overwrite=overwrite)
    if metadata.get("observation", STATE_OBSERVATION) != STATE_OBSERVATION:
        raise ValueError(f"{path} does not hold state observations: nothing to re-render")
    starts = _episode_starts(metadata, path)
    env = tasks.load(metadata["task"], seed=metadata["seed"], obs="pixels",
                     image_size=image_size)
    flatten = tasks.observation_function(env, encoder)
    observations = []
    for episode, config in enumerate(_episode_configs(env, metadata, starts)):
        rows = data[data["episode"] == episode]
        seen = []
        _replay(env, config, rows[keys.ACTION], path, episode,
                observe=lambda timestep: seen.append(flatten(timestep.observation)))
        observations.append(np.stack(seen))
        if progress is not None:
            progress(episode + 1)
    env.close()
    order = data["episode"].numpy()
    columns = {name: data[name].numpy() for name in (keys.ACTION, "episode", "step")}
    new = TensorDict({
        keys.OBSERVATION: torch.as_tensor(np.concatenate([o[:-1] for o in observations]),
                                          dtype=torch.float32),
        keys.ACTION: torch.as_tensor(columns[keys.ACTION]),
        "episode": torch.as_tensor(columns["episode"]),
        "step": torch.as_tensor(columns["step"]),
        "next": data["next"].exclude(keys.OBSERVATION).to_tensordict().update({
            keys.OBSERVATION: torch.as_tensor(np.concatenate([o[1:] for o in observations]),
                                              dtype=torch.float32)}),
    }, batch_size=data.shape)
    if not np.all(np.diff(order) >= 0):
        raise files.DataFileError(f"{path}: rows are not in episode order")
    renewed = {**metadata, "schema": SCHEMA,
               "observation": observation_facts("pixels", image_size, encoder.fingerprint()),
               "observation_keys": tasks.policy_observation_keys(env, encoded=True),
               "observation_dim": int(new[keys.OBSERVATION].shape[-1]),
               "rerendered_from": str(pathlib.Path(path).resolve()),
               "created": datetime.datetime.now(datetime.timezone.utc).isoformat(
                   timespec="seconds")}
    return save_dataset(out, new, renewed, overwrite=overwrite), renewed


def _driver(metadata: dict) -> str:
    demonstrator = metadata.get("demonstrator") or {}
    if demonstrator.get("kind") == "person":
        return f"person ({demonstrator.get('device', 'device')})"
    return "scripted demonstrator"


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
