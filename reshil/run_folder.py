"""The files of one run, and its logger.

The run folder::

    RUN_DIR/config.json        the resolved config, with the recipe's name, the library
                               versions (``reshil.library_versions()``) and where and when
                               it ran: its start's and each resume's commit, UTC time and
                               machine (``reshil.provenance()``), and its observations
                               (``demos.observation_facts``: a pixel run's encoder by
                               its fingerprint)
    RUN_DIR/metrics.csv        one row per evaluation point (METRIC_COLUMNS)
    RUN_DIR/timing.json        where the wall time went: collecting (stepping the env,
                               shaping, storing), updating, evaluating, checkpointing
    RUN_DIR/success_rate.png, intervention_ratio.png   against simulated minutes
    RUN_DIR/policy.pt          the latest policy (the residual actor, and what rebuilds it)
    RUN_DIR/base/              the run's own copy of its base policy (act.pt) and of its
                               demonstrations (demos/): the folder evaluates and resumes
                               where it is moved or copied, without the cache it came from
    RUN_DIR/checkpoints/LATEST the name of the last complete checkpoint
    RUN_DIR/checkpoints/NAME/  state.pt (networks, optimisers, targets, counters, RNG
                               states) and buffers/ (both replay buffers, with the rows
                               their transforms hold back)
    RUN_DIR/logs/              TorchRL logger output (CSV by default)
    RUN_DIR/train.lock         held while a process trains in the folder
"""

from __future__ import annotations

import csv
import dataclasses
import io
import os
import pathlib
import re
from typing import TYPE_CHECKING

import numpy as np
import torch

import reshil
from reshil import files
from reshil.config import TrainConfig
from reshil.settings import ACTConfig

if TYPE_CHECKING:
    from reshil.buffers import PairedReplayBuffer
    from reshil.train import Counters

# 2: the rows the buffer's transforms hold back are in the buffer's dump (transform.pt)
STATE_FORMAT = "reshil-train-2"
POLICY_FORMAT = "reshil-residual-1"

METRIC_COLUMNS = [
    "transitions", "simulated_minutes", "wall_s", "updates", "episodes",
    "success_rate", "success_rate_lenient", "mean_cycle_time_s", "intervention_ratio",
    "intervention_ratio_window", "episodes_window", "taken_over_window", "mean_abs_residual", "loss_qvalue", "loss_actor",
    "loss_actor_rl", "loss_actor_residual", "loss_actor_bc", "loss_alpha", "alpha",
]

# Where a run folder keeps its base (RunFolder.keep_base), relative to the folder.
BASE_FILES = {"checkpoint": "base/act.pt", "demos": "base/demos",
              "encoder": "base/encoder.pt"}  # a pixel run's frozen encoder

CHECKPOINT_NAME = re.compile(r"^transitions-\d{8}$")  # what _checkpoint names them
LOCK_FILE = "train.lock"


class RunFolder:
    """The files of one run (see the module docstring)."""

    def __init__(self, path: str | pathlib.Path) -> None:
        self.path = pathlib.Path(path)
        self.checkpoints = self.path / "checkpoints"
        self.metrics = self.path / "metrics.csv"
        self._lock = None

    def holds_run(self) -> bool:
        """Whether the folder holds a run of ours (its config.json names a recipe)."""
        try:
            self.read_config()
        except (OSError, ValueError):
            return False
        return True

    def holds_foreign_files(self) -> bool:
        """Whether the folder holds anything but a run of ours, its lock and a crash's
        staging files: such a folder is never trained into or removed."""
        if not self.path.is_dir() or self.holds_run():
            return False
        return any(child.name != LOCK_FILE and not files.is_staging(child)
                   for child in self.path.iterdir())

    def lock(self) -> None:
        """Takes the folder for this process: a second process training into the same
        folder would interleave checkpoints. The lock goes with the process (a killed
        run's lock is free again)."""
        import fcntl

        self.path.mkdir(parents=True, exist_ok=True)
        handle = (self.path / LOCK_FILE).open("a")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.close()
            raise FileExistsError(f"{self.path} is in use by another reshil train "
                                  "process") from None
        self._lock = handle

    def unlock(self) -> None:
        if self._lock is not None:
            (self.path / LOCK_FILE).unlink(missing_ok=True)
            self._lock.close()
            self._lock = None

    def clean(self) -> list[pathlib.Path]:
        """Removes what a crash left: staging files and folders of any process, and every
        checkpoint folder but the latest (one half-deleted, or never pointed at)."""
        removed = files.remove_staging(self.path) + files.remove_staging(self.checkpoints)
        latest = self.latest_checkpoint()
        if self.checkpoints.is_dir():
            for child in self.checkpoints.iterdir():
                if child.is_dir() and child != latest:
                    files.remove(child)
                    removed.append(child)
        return removed

    def keep_base(self, base_files: dict) -> dict:
        """Copies the files the run's base comes from (``Setup.base_files``: ``checkpoint``,
        ``demos``, a pixel run's ``encoder``) into RUN_DIR/base; returns their names there, relative to the folder."""
        kept = {}
        for name, target in BASE_FILES.items():
            source = base_files.get(name)
            if source is not None:
                if pathlib.Path(source).resolve() != (self.path / target).resolve():
                    files.atomic_copy(source, self.path / target)
                kept[name] = target
        return kept

    def rebuild_config(self, config: TrainConfig) -> TrainConfig:
        """The config that rebuilds this run's recipe from its own folder: the base and the
        demonstrations the folder keeps (``keep_base``) in place of where they came from
        (the checkpoint carries its own ACT settings). A folder written before runs kept
        their base rebuilds from the paths its config names."""
        values = {}
        if (self.path / BASE_FILES["checkpoint"]).is_file():
            values["base.checkpoint"] = str((self.path / BASE_FILES["checkpoint"]).resolve())
        if (self.path / BASE_FILES["demos"]).is_dir():
            values["base.demos"] = str((self.path / BASE_FILES["demos"]).resolve())
        if (self.path / BASE_FILES["encoder"]).is_file():
            values["encoder.weights"] = str((self.path / BASE_FILES["encoder"]).resolve())
        if not values:
            return config
        if "base.checkpoint" in values:
            config = dataclasses.replace(config, act=ACTConfig())
        return config.with_values(values)

    def write_config(self, recipe: str, config: TrainConfig, extra: dict) -> None:
        self.path.mkdir(parents=True, exist_ok=True)
        payload = {"recipe": recipe, "config": config.to_dict(), **extra,
                   "libraries": reshil.library_versions(),
                   "provenance": {"started": reshil.provenance(), "resumed": []}}
        files.atomic_write_json(self.path / "config.json", payload)

    def record_resume(self, config: TrainConfig) -> None:
        """config.json with ``config`` in place of the saved one (a resumed run's new
        budget) and this resume's provenance (``reshil.provenance()``) added to
        ``provenance.resumed``; the rest as it was written. A folder from before
        provenance was recorded gets only the resume's."""
        saved = self.read_config()
        record = saved.get("provenance", {"started": None, "resumed": []})
        record = {**record, "resumed": [*record.get("resumed", []), reshil.provenance()]}
        files.atomic_write_json(self.path / "config.json",
                                {**saved, "config": config.to_dict(), "provenance": record})

    def read_config(self) -> dict:
        file = self.path / "config.json"
        if not file.is_file():
            raise FileNotFoundError(f"{self.path} is not a run folder: no config.json")
        saved = files.read_json(file, what="a run's config")
        if not isinstance(saved, dict) or not isinstance(saved.get("recipe"), str) or \
                not isinstance(saved.get("config"), dict):
            raise files.DataFileError(f"{file} is not a reshil run config (it needs 'recipe' "
                                      "and 'config')")
        return saved

    def read_metrics(self) -> list[dict]:
        if not self.metrics.is_file():
            return []
        try:
            with self.metrics.open(newline="") as handle:
                reader = csv.DictReader(handle)
                # an older run may lack columns added since, never have others
                if reader.fieldnames is None or "transitions" not in reader.fieldnames or \
                        not set(reader.fieldnames) <= set(METRIC_COLUMNS):
                    raise files.DataFileError(f"{self.metrics}: its header is not reshil's "
                                              "metric columns (truncated or altered)")
                raw = list(reader)
        except (UnicodeDecodeError, csv.Error) as error:
            raise files.DataFileError(f"{self.metrics} is not a readable CSV: {error}") from None
        rows = []
        for number, row in enumerate(raw, start=2):
            parsed = {name: _number(value) for name, value in row.items()
                      if name is not None and value is not None}
            if None in row or len(parsed) != len(reader.fieldnames) or \
                    not isinstance(parsed["transitions"], int) or \
                    (rows and parsed["transitions"] <= rows[-1]["transitions"]):
                raise files.DataFileError(f"{self.metrics}, line {number}: not a metrics row "
                                          "(truncated or altered)")
            rows.append(parsed)
        return rows

    def write_metrics(self, rows: list[dict]) -> None:
        text = io.StringIO(newline="")
        writer = csv.DictWriter(text, fieldnames=METRIC_COLUMNS, lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow({name: "" if row.get(name) is None else row[name]
                             for name in METRIC_COLUMNS})
        files.atomic_write_text(self.metrics, text.getvalue())

    def write_timing(self, counters: Counters, wall_s: float) -> None:
        """timing.json: the run's ``wall_s`` seconds so far, split by phase, and its CPU
        seconds (``cpu_s``: None for a run resumed from before they were counted)."""
        phases = {name: round(getattr(counters, f"{name}_s"), 1)
                  for name in ("collect", "update", "evaluate", "checkpoint")}
        other = wall_s - sum(phases.values())
        files.atomic_write_json(self.path / "timing.json", {
            "transitions": counters.transitions, "wall_s": round(wall_s, 1),
            **{f"{name}_s": value for name, value in phases.items()},
            "other_s": round(max(other, 0.0), 1),
            "cpu_s": None if counters.cpu_s is None else round(counters.cpu_s, 1)})

    def latest_checkpoint(self) -> pathlib.Path | None:
        pointer = self.checkpoints / "LATEST"
        if not pointer.is_file():
            return None
        name = pointer.read_text(errors="replace").strip()
        if not CHECKPOINT_NAME.match(name):  # never a path out of checkpoints/
            raise files.DataFileError(f"{pointer} names {name[:80]!r}, not a checkpoint of "
                                      "ours (transitions-NNNNNNNN)")
        return self.checkpoints / name

    def save_checkpoint(self, name: str, state: dict,
                        buffers: PairedReplayBuffer) -> pathlib.Path:
        """Writes everything to ``checkpoints/NAME`` with a manifest of every file, then
        points ``LATEST`` at it: a crash while writing leaves the previous checkpoint the
        latest, intact, and the next start removes the rest (``clean``)."""
        target = self.checkpoints / name
        staging = files.staging_path(target)
        files.remove(staging)
        staging.mkdir(parents=True)
        buffers.dumps(staging / "buffers")
        torch.save(state, staging / "state.pt")
        files.write_manifest(staging)
        previous = self.latest_checkpoint()
        files.remove(target)
        os.replace(staging, target)
        files.atomic_write_text(self.checkpoints / "LATEST", name)
        if previous is not None and previous != target:
            files.remove(previous)
        return target

    def load_checkpoint(self) -> tuple[dict, pathlib.Path]:
        folder = self.latest_checkpoint()
        if folder is None or not folder.is_dir():
            raise FileNotFoundError(f"{self.path} holds no complete checkpoint to resume from")
        if (folder / files.MANIFEST).is_file():
            files.verify_manifest(folder)
        state = files.load_weights(folder / "state.pt", what="training checkpoint")
        written = state.get("format") if isinstance(state, dict) else None
        if isinstance(written, str) and written.startswith("reshil-train-") and \
                written != STATE_FORMAT:
            raise files.DataFileError(f"{folder / 'state.pt'} was written by another version "
                                      f"of reshil (format {written}; this one reads "
                                      f"{STATE_FORMAT}): resume it with that version, or "
                                      "start the run again")
        if written != STATE_FORMAT:
            raise files.DataFileError(f"{folder / 'state.pt'} is not a reshil training "
                                      "checkpoint")
        for key in ("counters", "policy", "learner", "rng"):
            if not isinstance(state.get(key), dict):
                raise files.DataFileError(f"{folder / 'state.pt'}: {key!r} is missing")
        return state, folder

    def write_policy(self, policy: dict) -> None:
        files.atomic_torch_save(policy, self.path / "policy.pt")

    def plot(self, rows: list[dict], *, title: str,
             start_label: str = "at the start of training") -> list[pathlib.Path]:
        """Success rate and intervention ratio against simulated minutes, the first
        evaluation's success rate as a dashed line (``start_label``: what it is; for a
        residual run, the base alone); a point without a value (the first row's
        intervention ratio) is not drawn."""
        import matplotlib

        matplotlib.use("Agg")
        from matplotlib import pyplot

        minutes = [row["simulated_minutes"] for row in rows]
        paths = []
        for column, label in (("success_rate", "success rate"),
                              ("intervention_ratio_window", "intervention ratio")):
            values = [np.nan if row.get(column) is None else row[column] for row in rows]
            figure, axes = pyplot.subplots(figsize=(5, 3.2))
            axes.plot(minutes, values, marker="o", label=title)
            if column == "success_rate" and rows[0][column] is not None:
                # the starting level, dashed as the paper's ACT lines
                axes.axhline(rows[0][column], linestyle="--", color="grey",
                             label=start_label)
            axes.set_xlabel("training time (simulated minutes at 7 Hz)")
            axes.set_ylabel(label)
            axes.set_ylim(-0.02, 1.02)
            axes.grid(alpha=0.3)
            axes.legend(loc="best", fontsize=8)
            figure.tight_layout()
            paths.append(files.atomic_save_png(
                figure, self.path / f"{column.removesuffix('_window')}.png"))
        return paths


def _number(value: str):
    if value == "":
        return None
    try:
        number = float(value)
    except ValueError:
        return value
    return int(number) if number.is_integer() and "." not in value else number



def drop_logged_after(log_dir: pathlib.Path, transitions: int) -> None:
    """Keeps, in TorchRL's CSV logger files under ``log_dir``, one row per step up to
    ``transitions``: a resumed run logs again what it logged after its checkpoint, and the
    logger appends (other backends keep what they have)."""
    for path in log_dir.rglob("scalars/*.csv"):
        kept, seen = [], set()
        for line in path.read_text(errors="replace").splitlines():
            try:
                step = int(float(line.split(",", 1)[0]))
            except ValueError:
                continue
            if step <= transitions and step not in seen:
                seen.add(step)
                kept.append(line + "\n")
        files.atomic_write_text(path, "".join(kept))


def forget_logged_after(logger, log_dir: pathlib.Path, transitions: int) -> None:
    """Before a resumed run logs again what it logged after its checkpoint: TorchRL's CSV
    files keep one row per step up to ``transitions`` (``drop_logged_after``), and a
    TensorBoard logger's next event file opens with TensorBoard's purge marker at
    ``transitions + 1`` (``SummaryWriter``'s ``purge_step``: readers drop the events at
    and after it written before it). W&B and MLflow keep what they have."""
    drop_logged_after(log_dir, transitions)
    from torchrl.record.loggers.tensorboard import TensorboardLogger

    if isinstance(logger, TensorboardLogger):
        writer = logger.experiment
        writer.purge_step = transitions + 1
        writer.close()  # the next scalar reopens it: a new file, the marker first


# The packages each TorchRL logger backend imports (MLFlowLogger logs hyperparameters
# through omegaconf); each backend is an extra of reshil's of its name.
LOGGER_PACKAGES = {"csv": (), "tensorboard": ("tensorboard",), "wandb": ("wandb",),
                   "mlflow": ("mlflow", "omegaconf")}


def check_logger(kind: str) -> None:
    """Fails before any work when the logger's backend is not installed, naming the extra
    that installs it."""
    import importlib.util

    missing = [name for name in LOGGER_PACKAGES.get(kind, ())
               if importlib.util.find_spec(name) is None]
    if missing:
        raise ValueError(f"logger={kind} needs the {' and '.join(missing)} package"
                         f"{'s' if len(missing) > 1 else ''}: pip install \"reshil[{kind}]\"")


def hyperparameters(recipe: str, config: TrainConfig) -> dict:
    """The resolved config as a logger's hyperparameters: one ``section.key`` entry each,
    every value a number, a string or a flag (what every backend takes; a tuple or None
    is written as its text)."""
    flat = {"recipe": recipe, **config.to_flat()}
    return {name: value if isinstance(value, (bool, int, float, str)) else str(value)
            for name, value in flat.items()}


def log_row(logger, row: dict) -> None:
    """One metrics row, the same as metrics.csv's, to the TorchRL logger: each column with
    a value, at the row's transition count."""
    for name in METRIC_COLUMNS:
        if name != "transitions" and row.get(name) is not None:
            logger.log_scalar(name, row[name], step=row["transitions"])


def make_logger(kind: str, run_dir: str | pathlib.Path, recipe: str):
    """TorchRL's logger of ``kind`` (csv, tensorboard, wandb, mlflow) writing under
    RUN_DIR/logs."""
    from torchrl.record.loggers import get_logger

    log_dir = pathlib.Path(run_dir) / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    return get_logger(kind, logger_name=str(log_dir), experiment_name=recipe)


