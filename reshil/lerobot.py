"""Demonstrations to and from the LeRobotDataset format (v3.0, on disk).

``export_dataset`` writes a demonstration dataset (``reshil.demos``) as a LeRobotDataset;
``export_interventions`` writes a run's episodes in which the operator took over, from its
last checkpoint; ``import_dataset`` reads a LeRobotDataset (state, actions and cameras) as
a demonstration dataset of one of reshil's tasks, from which ``reshil pretrain`` makes a
base policy.

The layout (one chunk, one file each: our datasets are small)::

    meta/info.json                     codebase_version v3.0, fps, features, path templates
    meta/stats.json                    min, max, mean, std and count of each feature
    meta/tasks.parquet                 the task's text and its task_index
    meta/episodes/chunk-000/file-000.parquet   each episode's length, rows and video span
    data/chunk-000/file-000.parquet    one row per frame
    videos/observation.images.CAM/chunk-000/file-000.mp4   each camera, episodes end to end

The frame columns of an export: ``observation.state`` (the flat observation, in the order
of the dataset's ``observation_keys``), ``action``, ``next.observation.state`` (so the
last step of each episode keeps its next observation and the transitions come back
exactly), ``next.reward``, ``next.done``, and LeRobot's ``timestamp``, ``frame_index``,
``episode_index``, ``index``, ``task_index``; a run's intervention episodes add
``action.base``, ``action.human`` and ``intervention``. Cameras (``images/CAM`` in a
dataset) become ``observation.images.CAM`` videos.

Why not TorchRL's ``LeRobotDatasetAdapter``: it reads and writes through the ``lerobot``
package (>= 0.6.1, which needs Python >= 3.12), and every ``lerobot`` release that installs
on Python 3.11 pins torch below 2.11. This module reads and writes the documented files
with pyarrow (the ``lerobot`` extra: ``pip install "reshil[lerobot]"``) and PyAV, and
names the imported columns with TorchRL's ``lerobot_columns_to_tensordict``.
"""

from __future__ import annotations

import datetime
import os
import pathlib

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

import reshil
from reshil import demos, files, keys, video

CODEBASE_VERSION = "v3.0"
DATA_FILE = "data/chunk-000/file-000.parquet"
EPISODES_FILE = "meta/episodes/chunk-000/file-000.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
IMAGE_PREFIX = "observation.images."
ROBOT_TYPE = "ur5"

# What import_dataset reads each part of a transition from (key_map overrides these).
# next_observation, reward and done may be missing from a dataset (see import_dataset).
DEFAULT_KEY_MAP = {"observation": "observation.state", "action": "action",
                   "next_observation": "next.observation.state", "reward": "next.reward",
                   "done": "next.done"}
_ROLE_KEYS = {"observation": keys.OBSERVATION, "action": keys.ACTION,
              "next_observation": ("next", keys.OBSERVATION),
              "reward": ("next", keys.REWARD), "done": ("next", keys.DONE)}


def _pyarrow():
    try:
        import pyarrow
        import pyarrow.parquet
    except ImportError:
        raise ValueError('LeRobot datasets need the pyarrow package: '
                         'pip install "reshil[lerobot]"') from None
    return pyarrow


# ---------------------------------------------------------------------------- export

def export_dataset(source: str | pathlib.Path, out: str | pathlib.Path, *,
                   overwrite: bool = False) -> pathlib.Path:
    """The demonstration dataset at ``source`` as a LeRobotDataset at ``out``."""
    _pyarrow()
    data, metadata = demos.load_dataset(source)
    fps = metadata["control_hz"]
    return _write(out, data.to_tensordict(), task=metadata["task"],
                  fps=int(fps) if float(fps).is_integer() else fps,
                  observation_keys=metadata["observation_keys"],
                  extra={}, overwrite=overwrite)


def export_interventions(run_dir: str | pathlib.Path, out: str | pathlib.Path, *,
                         overwrite: bool = False) -> tuple[pathlib.Path, int]:
    """The episodes of a run in which the operator took over at least once, as its last
    checkpoint's online buffer holds them (whole episodes only, ``whole_episodes``: the
    one still running at the checkpoint is left out, and a full buffer's oldest), as a
    LeRobotDataset at ``out``; returns the path and the number of episodes."""
    from reshil.config import CONTROL_HZ, TrainConfig
    from reshil.run_folder import RunFolder

    _pyarrow()
    folder = RunFolder(run_dir)
    config = TrainConfig.from_dict(folder.read_config()["config"])
    checkpoint = folder.latest_checkpoint()
    if checkpoint is None or not checkpoint.is_dir():
        raise FileNotFoundError(f"{folder.path} holds no checkpoint to read its episodes from")
    files.verify_manifest(checkpoint)
    online = checkpoint / "buffers" / "online"
    info = files.read_json(online / "buffer.json", what="the online buffer's size")
    if not info.get("rows"):
        raise ValueError(f"{folder.path}: the online buffer is empty")
    rows = files.load_memmap(online / "rows", what="online transitions").to_tensordict()
    cursor = info.get("writer", {}).get("_cursor", info.get("cursor", 0))  # older: cursor
    full = info["rows"] == config.replay.capacity
    if full and cursor:  # the oldest row is next
        rows = torch.cat([rows[cursor:], rows[:cursor]])
    if (rows.get(keys.STEPS_TO_NEXT_OBS) != 1).any():
        raise ValueError(f"{folder.path} stored n-step rows (replay.n_step > 1): their next "
                         "observation is not the next frame's")
    episodes = whole_episodes(rows.get(("next", keys.DONE)).reshape(-1), full=full)
    selected = [rows[episode] for episode in episodes
                if rows[episode].get(keys.INTERVENTION).any()]
    if not selected:
        raise ValueError(f"{folder.path}: no whole episode in its buffer had a takeover")
    for number, episode in enumerate(selected):
        episode.set("episode", torch.full((episode.shape[0],), number, dtype=torch.int64))
        episode.set("step", torch.arange(episode.shape[0], dtype=torch.int64))
    data = torch.cat(selected)
    base = data.get(keys.ACTION_BASE).float()
    extra = {"action.base": base, "action.human": data.get(keys.ACTION_HUMAN).float(),
             "intervention": data.get(keys.INTERVENTION).reshape(-1).bool()}
    from reshil import tasks

    observation_keys = tasks.observation_keys(tasks.load(config.task))
    path = _write(out, data, task=config.task, fps=CONTROL_HZ,
                  observation_keys=observation_keys, extra=extra, overwrite=overwrite)
    return path, len(selected)


def whole_episodes(done: torch.Tensor, *, full: bool) -> list[slice]:
    """The episodes a ring buffer's rows (oldest first, ``done`` per row) hold whole, as
    slices. The episode still running at the newest row is left out; so is the oldest
    one of a full buffer, whose first steps may have been overwritten (a full buffer does
    not say whether it wrapped, nor where the overwritten episode began)."""
    ends = torch.nonzero(done).reshape(-1).tolist()
    starts = [0] + [end + 1 for end in ends[:-1]]
    episodes = [slice(start, end + 1) for start, end in zip(starts, ends)]
    return episodes[1:] if full else episodes


def _write(out, data: TensorDictBase, *, task: str, fps: int, observation_keys: list,
           extra: dict, overwrite: bool) -> pathlib.Path:
    pa = _pyarrow()
    import pyarrow.parquet as pq

    out = pathlib.Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists; pass --overwrite to replace it")
    if out.exists() and not (out / "meta" / "info.json").is_file():
        raise FileExistsError(f"{out} exists and is not a LeRobot dataset; --overwrite "
                              "replaces only one")
    files.check_output_folder(out)
    n = data.shape[0]
    episode = data.get("episode").reshape(-1).numpy().astype(np.int64)
    step = data.get("step").reshape(-1).numpy().astype(np.int64)
    numeric = {
        "observation.state": data.get(keys.OBSERVATION).float().numpy(),
        "action": data.get(keys.ACTION).float().numpy(),
        "next.observation.state": data.get(("next", keys.OBSERVATION)).float().numpy(),
        "next.reward": data.get(("next", keys.REWARD)).reshape(-1).float().numpy(),
        "next.done": data.get(("next", keys.DONE)).reshape(-1).numpy(),
        **{name: value.numpy() for name, value in extra.items()},
    }
    images = data.get("images").to_dict() if "images" in data.keys() else {}
    features = {}
    for name, value in numeric.items():
        shape = list(value.shape[1:]) or [1]
        features[name] = {"dtype": "bool" if value.dtype == np.bool_ else "float32",
                          "shape": shape, "names": None}
    for camera, frames in images.items():
        height, width = frames.shape[1:3]
        features[IMAGE_PREFIX + camera] = {
            "dtype": "video", "shape": [int(height), int(width), 3],
            "names": ["height", "width", "channels"],
            "info": {"video.height": int(height), "video.width": int(width),
                     "video.codec": "h264", "video.pix_fmt": "yuv420p",
                     "video.is_depth_map": False, "video.fps": fps, "video.channels": 3,
                     "has_audio": False}}
    for name in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        features[name] = {"dtype": "float32" if name == "timestamp" else "int64",
                          "shape": [1], "names": None}

    staging = files.staging_path(out)
    files.remove(staging)
    (staging / "meta").mkdir(parents=True)
    columns = {name: _arrow_column(pa, value) for name, value in numeric.items()}
    columns.update({
        "timestamp": pa.array((step / fps).astype(np.float32)),
        "frame_index": pa.array(step), "episode_index": pa.array(episode),
        "index": pa.array(np.arange(n, dtype=np.int64)),
        "task_index": pa.array(np.zeros(n, dtype=np.int64))})
    (staging / DATA_FILE).parent.mkdir(parents=True)
    pq.write_table(pa.table(columns), staging / DATA_FILE)

    episodes = sorted(set(episode.tolist()))
    bounds = {e: (int(np.argmax(episode == e)), int((episode == e).sum())) for e in episodes}
    for camera, frames in images.items():
        path = staging / VIDEO_PATH.format(video_key=IMAGE_PREFIX + camera, chunk_index=0,
                                           file_index=0)
        video.write_mp4((frame for frame in frames.numpy()), path, fps=fps)
    episode_rows = {"episode_index": episodes, "tasks": [[task]] * len(episodes),
                    "length": [bounds[e][1] for e in episodes],
                    "data/chunk_index": [0] * len(episodes),
                    "data/file_index": [0] * len(episodes),
                    "dataset_from_index": [bounds[e][0] for e in episodes],
                    "dataset_to_index": [bounds[e][0] + bounds[e][1] for e in episodes],
                    "meta/episodes/chunk_index": [0] * len(episodes),
                    "meta/episodes/file_index": [0] * len(episodes)}
    for camera in images:
        key = IMAGE_PREFIX + camera
        episode_rows[f"videos/{key}/chunk_index"] = [0] * len(episodes)
        episode_rows[f"videos/{key}/file_index"] = [0] * len(episodes)
        episode_rows[f"videos/{key}/from_timestamp"] = [bounds[e][0] / fps for e in episodes]
        episode_rows[f"videos/{key}/to_timestamp"] = [sum(bounds[e]) / fps for e in episodes]
    (staging / EPISODES_FILE).parent.mkdir(parents=True)
    pq.write_table(pa.table(episode_rows), staging / EPISODES_FILE)
    pq.write_table(pa.table({"task_index": [0], "task": [task]}),
                   staging / "meta" / "tasks.parquet")
    files.atomic_write_json(staging / "meta" / "stats.json",
                            {name: _stats(value) for name, value in numeric.items()})
    files.atomic_write_json(staging / "meta" / "info.json", {
        "codebase_version": CODEBASE_VERSION, "robot_type": ROBOT_TYPE,
        "total_episodes": len(episodes), "total_frames": n, "total_tasks": 1,
        "chunks_size": 1000, "fps": fps, "splits": {"train": f"0:{len(episodes)}"},
        "data_path": DATA_PATH, "video_path": VIDEO_PATH if images else None,
        "features": features,
        "reshil": {"version": reshil.__version__, "task": task,
                   "observation_keys": list(observation_keys),
                   "created": datetime.datetime.now(datetime.timezone.utc).isoformat(
                       timespec="seconds")}})
    if out.exists():
        files.remove(out)
    os.replace(staging, out)
    return out


def _arrow_column(pa, value: np.ndarray):
    if value.ndim == 1:
        return pa.array(value)
    flat = pa.array(value.reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, int(np.prod(value.shape[1:])))


def _stats(value: np.ndarray) -> dict:
    value = value.astype(np.float64).reshape(value.shape[0], -1)
    return {"min": value.min(0).tolist(), "max": value.max(0).tolist(),
            "mean": value.mean(0).tolist(), "std": value.std(0).tolist(),
            "count": [int(value.shape[0])]}


# ---------------------------------------------------------------------------- import

def read_frames(root: str | pathlib.Path) -> tuple[dict, dict]:
    """The frames of the LeRobotDataset at ``root`` as columns (numpy arrays, images
    decoded to uint8 ``[N, H, W, 3]``), in ``index`` order, and its ``info.json``."""
    _pyarrow()
    import pyarrow.parquet as pq

    root = pathlib.Path(root)
    info_file = root / "meta" / "info.json"
    if not info_file.is_file():
        raise FileNotFoundError(f"{root} is not a LeRobot dataset: it has no meta/info.json")
    info = files.read_json(info_file, what="LeRobot dataset info")
    version = str(info.get("codebase_version", "")) if isinstance(info, dict) else ""
    if not version.startswith("v3"):
        raise files.DataFileError(
            f"{info_file}: codebase_version {version or 'missing'}; this reads v3.x "
            "(convert older datasets with lerobot's convert_dataset_v21_to_v30)")
    features = info.get("features")
    if not isinstance(features, dict) or not isinstance(info.get("fps"), (int, float)):
        raise files.DataFileError(f"{info_file} needs features and fps")
    data_files = sorted((root / "data").rglob("*.parquet"))
    if not data_files:
        raise files.DataFileError(f"{root}: no data/*.parquet")
    try:
        import pyarrow as pa

        table = pa.concat_tables([pq.read_table(path) for path in data_files])
    except Exception as error:  # pyarrow's errors have no common base but Exception
        raise files.DataFileError(f"{root}: the data parquet files do not read: "
                                  f"{error}") from None
    order = np.argsort(table.column("index").to_numpy()) if "index" in table.column_names \
        else np.arange(table.num_rows)
    columns = {}
    for name in table.column_names:
        feature = features.get(name, {})
        if feature.get("dtype") == "image":
            columns[name] = _decode_images(table.column(name).to_pylist())[order]
        elif feature.get("dtype") not in ("string",):
            columns[name] = _numpy(table.column(name))[order]
    for name, feature in features.items():
        if feature.get("dtype") == "video":
            columns[name] = _video_frames(root, info, name, columns["episode_index"])
    return columns, info


def _numpy(column) -> np.ndarray:
    import pyarrow as pa

    column = column.combine_chunks()
    if pa.types.is_fixed_size_list(column.type) or pa.types.is_list(column.type):
        rows = column.to_pylist()
        return np.asarray(rows)
    return column.to_numpy(zero_copy_only=False)


def _decode_images(cells: list) -> np.ndarray:
    import io

    from PIL import Image

    return np.stack([np.asarray(Image.open(io.BytesIO(cell["bytes"])).convert("RGB"))
                     for cell in cells])


def _video_frames(root: pathlib.Path, info: dict, key: str,
                  episode_index: np.ndarray) -> np.ndarray:
    """A video feature's frames in dataset order: each episode's span of its file."""
    import pyarrow.parquet as pq

    episodes = sorted((row for path in sorted((root / "meta" / "episodes").rglob("*.parquet"))
                       for row in pq.read_table(path).to_pylist()),
                      key=lambda row: row["episode_index"])
    fps, decoded, frames = float(info["fps"]), {}, []
    for row in episodes:
        path = root / info["video_path"].format(
            video_key=key, chunk_index=int(row[f"videos/{key}/chunk_index"]),
            file_index=int(row[f"videos/{key}/file_index"]))
        if path not in decoded:
            if not path.is_file():
                raise files.DataFileError(f"{root}: {key}'s video {path} is missing")
            decoded[path] = video.read_mp4(path)
        start = int(round(float(row[f"videos/{key}/from_timestamp"]) * fps))
        frames.append(decoded[path][start:start + int(row["length"])])
    stacked = np.concatenate(frames)
    if stacked.shape[0] != episode_index.shape[0]:
        raise files.DataFileError(f"{root}: {key}'s videos hold {stacked.shape[0]} frames "
                                  f"for {episode_index.shape[0]} rows")
    return stacked


def import_dataset(source: str | pathlib.Path, out: str | pathlib.Path, *, task: str,
                   key_map: dict[str, str] | None = None,
                   overwrite: bool = False) -> tuple[pathlib.Path, dict]:
    """The LeRobotDataset at ``source`` as a demonstration dataset of ``task`` at ``out``.

    ``key_map`` names the column each part of a transition comes from (``observation``,
    ``action``, ``next_observation``, ``reward``, ``done``; ``DEFAULT_KEY_MAP`` otherwise).
    The observation must be ``task``'s flat state observation (``reshil tasks`` lists its
    keys; the base policy acts on it), the action its 6-D relative motion, at the tasks'
    7 Hz. A dataset without ``next_observation`` takes the next frame's observation (the
    episode's last frame: its own); without ``reward``, the task's success reward on each
    episode's last step, 0 before it; without ``done``, each episode's last step. Every
    ``observation.images.CAM`` column (video or image) is kept as ``images/CAM``."""
    from torchrl.data.datasets.lerobot import lerobot_columns_to_tensordict

    from reshil import tasks

    tasks.check_task_name(task)
    unknown = set(key_map or {}) - set(DEFAULT_KEY_MAP)
    if unknown:
        raise ValueError(f"unknown key_map part {sorted(unknown)[0]!r}; the parts: "
                         f"{', '.join(DEFAULT_KEY_MAP)}")
    roles = {**DEFAULT_KEY_MAP, **(key_map or {})}
    for role, column in roles.items():
        twice = [other for other in roles if other != role and roles[other] == column]
        if twice:
            raise ValueError(f"{role} and {twice[0]} both name the column {column!r}")
    out = demos.check_output(out, overwrite=overwrite)
    columns, info = read_frames(source)
    if int(info["fps"]) != tasks.CONTROL_HZ:
        raise ValueError(f"{source} is recorded at {info['fps']} fps; reshil's tasks step "
                         f"at {tasks.CONTROL_HZ} Hz")
    for role in ("observation", "action"):
        if roles[role] not in columns:
            raise ValueError(f"{source} has no {roles[role]!r} column for the {role} (its "
                             f"columns: {', '.join(sorted(columns))}); name one with "
                             f"{role}=COLUMN")
    cameras = {name: name.removeprefix(IMAGE_PREFIX) for name in columns
               if name.startswith(IMAGE_PREFIX)}
    # TorchRL's naming of LeRobot columns, told where each part of ours lives
    selected = {name: torch.as_tensor(columns[name]) for name in
                [*(roles[r] for r in roles if roles[r] in columns), "episode_index",
                 "frame_index", *cameras]}
    frames = lerobot_columns_to_tensordict(selected, key_map={
        **{roles[role]: _ROLE_KEYS[role] for role in roles if roles[role] in columns},
        "episode_index": "episode", "frame_index": "step",
        **{name: ("images", camera) for name, camera in cameras.items()}})
    data = _transitions(frames, source)

    env = tasks.load(task)
    observation_keys = tasks.observation_keys(env)
    dim = sum(int(np.prod(spec.shape)) for spec in env.observation_spec().values())
    env.close()
    if data[keys.OBSERVATION].shape[-1] != dim:
        raise ValueError(f"{source}'s {roles['observation']!r} has "
                         f"{data[keys.OBSERVATION].shape[-1]} entries; {task}'s state "
                         f"observation has {dim} ({', '.join(observation_keys)}): name the "
                         "column that holds it with observation=COLUMN")
    if data[keys.ACTION].shape[-1] != tasks.ACTION_DIM:
        raise ValueError(f"{source}'s {roles['action']!r} has {data[keys.ACTION].shape[-1]} "
                         f"entries; {task}'s action has {tasks.ACTION_DIM}")
    episodes = int(data["episode"].max()) + 1
    metadata = {
        # no seed: the episodes were not drawn from this project's seeded configurations
        "schema": demos.SCHEMA, "task": task, "seed": None, "episodes": episodes,
        "transitions": data.shape[0], "attempts": episodes,
        "observation": demos.observation_facts("state"),
        "observation_keys": observation_keys, "observation_dim": dim,
        "action_dim": tasks.ACTION_DIM, "control_hz": tasks.CONTROL_HZ,
        "demonstrator": {"kind": "lerobot", "source": str(pathlib.Path(source).resolve()),
                         "key_map": roles, "cameras": sorted(cameras.values())},
        "reshil_version": reshil.__version__, "libraries": reshil.library_versions(),
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    return demos.save_dataset(out, data, metadata, overwrite=overwrite), metadata


def _transitions(frames: TensorDictBase, source) -> TensorDict:
    """The dataset's transitions: episodes renumbered 0.., frames in order, and what the
    LeRobot dataset did not hold filled in (see ``import_dataset``)."""
    from reshil.tasks import SUCCESS_REWARD

    episode, step = frames.get("episode").reshape(-1), frames.get("step").reshape(-1)
    order = torch.as_tensor(np.lexsort((step.numpy(), episode.numpy())))
    frames = frames[order]
    episode, step = frames.get("episode").reshape(-1), frames.get("step").reshape(-1)
    first = torch.ones_like(episode, dtype=torch.bool)
    first[1:] = episode[1:] != episode[:-1]
    last = torch.ones_like(first)
    last[:-1] = first[1:]
    if not torch.equal(step, _steps_from(first)):
        raise files.DataFileError(f"{source}: frame_index does not count 0, 1, 2, ... "
                                  "within each episode")
    observation = _rows(frames.get(keys.OBSERVATION))
    n = observation.shape[0]
    nxt = frames.get("next", None)
    if nxt is not None and keys.OBSERVATION in nxt.keys():
        next_observation = _rows(nxt.get(keys.OBSERVATION))
    else:
        next_observation = torch.where(last[:, None], observation,
                                       torch.roll(observation, -1, 0))
    if nxt is not None and keys.REWARD in nxt.keys():
        reward = nxt.get(keys.REWARD).float().reshape(n, 1)
    else:
        reward = torch.where(last, SUCCESS_REWARD, 0.0).reshape(n, 1).float()
    if nxt is not None and keys.DONE in nxt.keys():
        done = nxt.get(keys.DONE).bool().reshape(n, 1)
    else:
        done = last.reshape(n, 1).clone()
    data = TensorDict({
        keys.OBSERVATION: observation, keys.ACTION: _rows(frames.get(keys.ACTION)),
        "episode": torch.cumsum(first.long(), 0) - 1, "step": step.long(),
        "next": TensorDict({keys.OBSERVATION: next_observation, keys.REWARD: reward,
                            keys.DONE: done, keys.TERMINATED: done.clone()}, [n]),
    }, [n])
    if "images" in frames.keys():
        data.set("images", frames.get("images").apply(lambda image: image.to(torch.uint8)))
    return data


def _rows(value: torch.Tensor) -> torch.Tensor:
    """A column as float32 rows [N, D] (a scalar column is [N, 1])."""
    value = value.float()
    return value.reshape(value.shape[0], -1)


def _steps_from(first: torch.Tensor) -> torch.Tensor:
    """0, 1, 2, ... restarting where ``first`` is True."""
    index = torch.arange(first.shape[0])
    starts = torch.where(first, index, torch.zeros_like(index))
    return index - torch.cummax(starts, 0).values


__all__ = ["DEFAULT_KEY_MAP", "export_dataset", "export_interventions", "import_dataset",
           "read_frames", "whole_episodes"]
