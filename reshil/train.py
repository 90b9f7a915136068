"""The online training loop, its run folder, checkpoints and evaluation.

``train(setup, config, run_dir)`` reads top to bottom in the order it runs: collect a batch
with TorchRL's collector (exploration noise on the residual, the operator in the loop),
shape the rewards, store both buffers, update at ``utd_ratio`` (critic step, delayed actor
step, target update), and at every evaluation point evaluate, log and checkpoint.

What is trained and how it is wired (env, base policy, actor, loss) is a recipe's job
(``recipes/``); this module only runs it.

The run folder::

    RUN_DIR/config.json        the resolved config, with the recipe's name and the library
                               versions (``reshil.library_versions()``)
    RUN_DIR/metrics.csv        one row per evaluation point (METRIC_COLUMNS)
    RUN_DIR/timing.json        where the wall time went: collecting (stepping the env,
                               shaping, storing), updating, evaluating, checkpointing
    RUN_DIR/success_rate.png, intervention_ratio.png   against simulated minutes
    RUN_DIR/policy.pt          the latest policy (base checkpoint path + residual actor)
    RUN_DIR/checkpoints/LATEST the name of the last complete checkpoint
    RUN_DIR/checkpoints/NAME/  state.pt (networks, optimisers, targets, counters, RNG
                               states) and buffers/ (both replay buffers)
    RUN_DIR/logs/              TorchRL logger output (CSV by default)
"""

from __future__ import annotations

import csv
import dataclasses
import io
import os
import pathlib
import random
import re
import time
from typing import Callable

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp
from torchrl.objectives import SoftUpdate

import reshil
from reshil import files, keys
from reshil.buffers import PairedReplayBuffer
from reshil.config import TRANSITIONS_PER_MINUTE, TrainConfig
from reshil.storing import STORED_KEYS

# 2: the rows the buffer's transforms hold back are in the buffer's dump (transform.pt)
STATE_FORMAT = "reshil-train-2"
POLICY_FORMAT = "reshil-residual-1"
CONTROL_HZ = TRANSITIONS_PER_MINUTE / 60

METRIC_COLUMNS = [
    "transitions", "simulated_minutes", "wall_s", "updates", "episodes",
    "success_rate", "mean_cycle_time_s", "intervention_ratio", "intervention_ratio_window",
    "episodes_window", "taken_over_window", "mean_abs_residual", "loss_qvalue", "loss_actor",
    "loss_actor_rl", "loss_actor_residual", "loss_actor_bc", "loss_alpha", "alpha",
]
LOSS_TERMS = ("loss_qvalue", "loss_actor", "loss_actor_rl", "loss_actor_residual",
              "loss_actor_bc", "loss_alpha", "alpha")


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {name!r} asked for, but no CUDA device is available")
    return device


def seed_everything(seed: int) -> None:
    """Seeds torch, numpy and random: a recipe calls it before building anything, so network
    initialisation, exploration noise and sampling follow ``seed``."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


class TD3Learner:
    """The update of a TD3-family loss: a critic step every update, an actor step and a
    soft target update every ``policy_delay`` updates (after ``critic_warmup_updates``
    critic-only ones), each with its gradient-norm clip.

    The optimisers hold the loss's parameter lists (``convert_to_functional`` copies the
    critics: optimising the module passed in would train nothing).
    """

    def __init__(self, loss, config: TrainConfig) -> None:
        self.loss = loss
        self.config = config
        self.actor_params = list(loss.actor_network_params.values(True, True))
        self.critic_params = list(loss.qvalue_network_params.values(True, True))
        self.actor_optimizer = _adam(self.actor_params, config.actor_lr, config)
        self.critic_optimizer = _adam(self.critic_params, config.critic_lr, config)
        self.target_updater = SoftUpdate(loss, tau=config.tau)
        self.updates = 0

    _optimizers = ("actor_optimizer", "critic_optimizer")

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        # Critic step: both critics regress on the (shaped) TD target.
        loss_qvalue, _ = self.loss.value_loss(batch)
        _step(self.critic_optimizer, loss_qvalue, self.critic_params,
              self.config.grad_clip_critic)
        terms = {"loss_qvalue": float(loss_qvalue.detach())}
        self.updates += 1
        # Delayed actor step (after the critic's warm-up) and target update.
        if self.updates % self.config.policy_delay == 0:
            if self.updates > self.config.critic_warmup_updates:
                loss_actor, metadata = self.loss.actor_loss(batch)
                _step(self.actor_optimizer, loss_actor, self.actor_params,
                      self.config.grad_clip_actor)
                terms["loss_actor"] = float(loss_actor.detach())
                for name in ("loss_actor_rl", "loss_actor_residual", "loss_actor_bc"):
                    terms[name] = float(metadata[name])
            self.target_updater.step()
        return terms

    def state_dict(self) -> dict:
        return {"loss": self.loss.state_dict(), "updates": self.updates,
                **{name: getattr(self, name).state_dict() for name in self._optimizers}}

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        for name in self._optimizers:
            getattr(self, name).load_state_dict(state[name])
        self.updates = state["updates"]


def _adam(params: list, lr: float, config: TrainConfig) -> torch.optim.Adam:
    # fused=False is PyTorch's CPU default, the per-tensor loop (foreach=None picks it).
    return torch.optim.Adam(params, lr=lr, fused=config.fused_adam or None)


def _step(optimizer: torch.optim.Optimizer, loss: torch.Tensor, params: list,
          clip: float | None) -> None:
    """One optimiser step on ``loss``, its gradient norm clipped to ``clip`` first."""
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if clip is not None:
        nn.utils.clip_grad_norm_(params, clip)
    optimizer.step()


class SACLearner(TD3Learner):
    """The update of a SAC loss (``reshil.loss.SACLossNoEntropyBackup``): a critic step and
    a soft target update every update, an actor and a temperature step every
    ``policy_delay`` updates (HIL-SERL's critic-to-actor ratio), the networks' gradient
    norms clipped as in ``TD3Learner``."""

    _optimizers = ("actor_optimizer", "critic_optimizer", "alpha_optimizer")

    def __init__(self, loss, config: TrainConfig) -> None:
        super().__init__(loss, config)
        self.alpha_optimizer = _adam([loss.log_alpha], config.actor_lr, config)

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        loss_qvalue, _ = self.loss.qvalue_v2_loss(batch)
        _step(self.critic_optimizer, loss_qvalue, self.critic_params,
              self.config.grad_clip_critic)
        self.target_updater.step()
        terms = {"loss_qvalue": float(loss_qvalue.detach())}
        self.updates += 1
        if self.updates % self.config.policy_delay == 0 and \
                self.updates > self.config.critic_warmup_updates:
            loss_actor, metadata = self.loss.actor_loss(batch)
            _step(self.actor_optimizer, loss_actor, self.actor_params,
                  self.config.grad_clip_actor)
            loss_alpha = self.loss.alpha_loss(metadata["log_prob"]).mean()
            _step(self.alpha_optimizer, loss_alpha, [self.loss.log_alpha], None)
            terms.update(loss_actor=float(loss_actor.detach()),
                         loss_alpha=float(loss_alpha.detach()),
                         alpha=float(self.loss.log_alpha.detach().exp()))
        return terms


@dataclasses.dataclass
class Setup:
    """What a recipe wires for ``train``.

    Attributes:
      env: the collection env (the residual and intervention transforms inside it); None
        in async mode, where the actor process makes its own with ``make_env``.
      make_env: a picklable factory of the collection env (for the actor process).
      policy: the exploration policy the collector runs (writes ``action``: the residual).
      actor: the residual actor, evaluated without noise; ``policy`` shares its weights.
      eval_env: an env with the residual transform and no operator; batched (sub-envs
        evaluated side by side) or not.
      eval_configs: the fixed evaluation configurations; ``set_configs(configs)`` pins the
        next reset of ``eval_env``'s first ``len(configs)`` sub-envs to them (a list of one
        for an unbatched env).
      learner: the update (``TD3Learner``, ``SACLearner``); None for a frozen policy,
        which ``train`` only evaluates (the ``act`` recipe).
      buffers: the paired replay buffers, demo buffer already filled; collected batches go
        in as they are, their transform makes stored rows of them (``reshil.storing``: the
        stored layout, the reward shaping, n-step returns).
      random_states: numpy generators outside torch (env, operator, evaluation sub-envs)
        a checkpoint saves.
      episode_start: the states of the collection env's generators (``random_states``
        names) at the start of its running episode; with that episode's actions, a
        checkpoint replays it on resume, so a resumed run continues exactly (sync mode).
      policy_file: what ``policy.pt`` holds besides the actor weights (base checkpoint,
        sizes), so ``reshil eval --policy run:DIR`` can rebuild the policy.
      success_key: the evaluation env's success flag, read at each episode's last step
        (reshil's tasks write ``("next", "success")``); None for a task with none, whose
        ``success_rate`` and ``mean_cycle_time_s`` are then empty.
      episode_start: None for a collection env whose episode cannot be replayed: a resumed
        run then starts a new episode at the checkpoint (as async mode does).
    """

    env: EnvBase | None
    policy: TensorDictModuleBase
    actor: TensorDictModuleBase
    eval_env: EnvBase
    eval_configs: list
    set_configs: Callable[[list], None]
    learner: TD3Learner | SACLearner | None
    buffers: PairedReplayBuffer | None
    random_states: dict[str, np.random.RandomState]
    policy_file: dict
    device: torch.device = torch.device("cpu")
    make_env: Callable[[], EnvBase] | None = None
    episode_start: Callable[[], dict[str, tuple]] | None = None
    success_key: tuple | str | None = ("next", "success")


# ---------------------------------------------------------------------------- evaluation

def evaluate_actor(setup: Setup, *, residual: bool = True) -> dict:
    """Success rate, mean cycle time (successes, s at 7 Hz) and mean |a_res| of the actor
    without exploration noise and without the operator, on ``setup.eval_configs``.
    ``residual=False`` evaluates the base policy alone (a zero residual).

    A batched ``eval_env`` (``eval_batch`` > 1) runs the configurations in waves of its
    batch size, one per sub-env, stepping only the sub-envs whose episode is still going
    (TorchRL's partial steps); an unbatched one runs them one after another."""
    episodes = _batched_episodes if setup.eval_env.batch_size else _episodes
    act = _evaluation_policy(setup, residual=residual)
    successes, cycle_steps, residual_sum, residual_count = 0, [], 0.0, 0
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for success, steps, abs_residual_sum, residual_entries in episodes(setup, act):
            if success:
                successes += 1
                cycle_steps.append(steps)
            residual_sum += abs_residual_sum
            residual_count += residual_entries
    known = setup.success_key is not None
    return {"success_rate": successes / len(setup.eval_configs) if known else None,
            "mean_cycle_time_s": (float(np.mean(cycle_steps)) / CONTROL_HZ
                                  if cycle_steps else None),
            "mean_abs_residual": residual_sum / max(residual_count, 1)}


def _evaluation_policy(setup: Setup, *, residual: bool = True) -> Callable:
    """The actor as the evaluation env's policy: its residual is the env's ``action``
    (zeroed with ``residual=False``)."""

    def act(td: TensorDictBase) -> TensorDictBase:
        out = setup.actor(td.to(setup.device)).to("cpu")
        if not residual:
            out.set(keys.ACTION_RESIDUAL, torch.zeros_like(out.get(keys.ACTION_RESIDUAL)))
        out.set(keys.ACTION, out.get(keys.ACTION_RESIDUAL))
        return out

    return act


def _episodes(setup: Setup, act: Callable):
    """(success, steps, sum of |a_res|, entries of a_res) of each evaluation episode, one
    after another."""
    for config in setup.eval_configs:
        setup.set_configs([config])
        rollout = setup.eval_env.rollout(max_steps=100_000, policy=act, auto_reset=True,
                                         break_when_any_done=True)
        residuals = rollout.get(keys.ACTION_RESIDUAL)
        success = setup.success_key is not None and bool(rollout[-1][setup.success_key])
        yield (success, rollout.shape[0],
               float(residuals.abs().sum()), residuals.numel())


def _batched_episodes(setup: Setup, act: Callable, max_steps: int = 100_000):
    """(success, steps, sum of |a_res|, entries of a_res) of each evaluation episode, a
    wave of episodes side by side: one per sub-env, a finished one no longer stepped (its
    ``_step`` is False)."""
    env = setup.eval_env
    size = env.batch_size[0]
    configs = setup.eval_configs
    for start in range(0, len(configs), size):
        wave = configs[start:start + size]
        setup.set_configs(wave)
        active = torch.arange(size) < len(wave)  # a short last wave leaves sub-envs idle
        steps = torch.zeros(size, dtype=torch.long)
        success = torch.zeros(size, dtype=torch.bool)
        abs_residual = torch.zeros(size, dtype=torch.float64)
        td = env.reset()
        for _ in range(max_steps):
            td = act(td)
            td.set("_step", active.clone())
            td = env.step(td)
            abs_residual += torch.where(  # summed per step, as the rollout's sum does
                active, td.get(keys.ACTION_RESIDUAL).abs().sum(-1).double(), 0.0)
            steps += active.long()
            done = td.get(("next", keys.DONE)).reshape(-1) & active
            if setup.success_key is not None:
                success |= td.get(setup.success_key).reshape(-1) & done
            active &= ~done
            if not active.any():
                break
            td = step_mdp(td)
        else:
            raise RuntimeError(f"evaluation episodes still running after {max_steps} steps")
        width = td.get(keys.ACTION_RESIDUAL).shape[-1]
        for row in range(len(wave)):
            yield (bool(success[row]), int(steps[row]), float(abs_residual[row]),
                   int(steps[row]) * width)


def evaluate_run(run_dir: str | pathlib.Path, *, episodes: int | None = None,
                 seed: int | None = None, progress: bool = False) -> dict:
    """A run's final policy (``RUN_DIR/policy.pt``) evaluated as its training evaluated it:
    its recipe rebuilt from ``config.json`` (``reshil.recipes``), the actor's weights
    loaded, and ``evaluate_actor`` on the recipe's evaluation env, ``episodes`` fixed
    configurations of ``seed`` (the run's ``eval_episodes`` and ``eval_seed`` when
    omitted). Works for any recipe, reshil's tasks or not."""
    from reshil import recipes

    folder = RunFolder(run_dir)
    saved = folder.read_config()
    module, _ = recipes.resolve(saved["recipe"])
    config = TrainConfig.from_dict(saved["config"])
    changes = {"eval_episodes": episodes, "eval_seed": seed}
    config = TrainConfig.from_dict({**config.to_dict(), **{name: value for name, value in
                                                         changes.items() if value is not None}})
    policy_path = folder.path / "policy.pt"
    if not policy_path.is_file():
        raise FileNotFoundError(f"{folder.path} holds no policy.pt (is it a training run?)")
    policy = files.load_weights(policy_path, what="run policy")
    if not isinstance(policy, dict) or policy.get("format") != POLICY_FORMAT or \
            not isinstance(policy.get("actor"), dict):
        raise files.DataFileError(f"{policy_path} is not a reshil run policy with an actor")
    setup = module.build(config, progress=progress)
    from reshil.base_policy import check_state_dict

    check_state_dict(setup.actor, policy["actor"], policy_path)
    setup.actor.load_state_dict(policy["actor"])
    return {"recipe": saved["recipe"], "task": config.task, "episodes": config.eval_episodes,
            "transitions": policy.get("transitions"), **evaluate_actor(setup)}


# ---------------------------------------------------------------------------- run folder

def _random_state_to_tensors(state: np.random.RandomState) -> dict:
    name, key, position, has_gauss, cached = state.get_state()
    return {"name": name, "key": torch.from_numpy(key.astype(np.int64)),
            "position": int(position), "has_gauss": int(has_gauss), "cached": float(cached)}


def _random_state_from_tensors(state: np.random.RandomState, saved: dict) -> None:
    state.set_state((saved["name"], saved["key"].numpy().astype(np.uint32),
                     saved["position"], saved["has_gauss"], saved["cached"]))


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

    def write_config(self, recipe: str, config: TrainConfig, extra: dict) -> None:
        self.path.mkdir(parents=True, exist_ok=True)
        payload = {"recipe": recipe, "config": config.to_dict(), **extra,
                   "libraries": reshil.library_versions()}
        files.atomic_write_json(self.path / "config.json", payload)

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
        """timing.json: the run's ``wall_s`` seconds so far, split by phase."""
        phases = {name: round(getattr(counters, f"{name}_s"), 1)
                  for name in ("collect", "update", "evaluate", "checkpoint")}
        other = wall_s - sum(phases.values())
        files.atomic_write_json(self.path / "timing.json", {
            "transitions": counters.transitions, "wall_s": round(wall_s, 1),
            **{f"{name}_s": value for name, value in phases.items()},
            "other_s": round(max(other, 0.0), 1)})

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

    def plot(self, rows: list[dict], *, title: str) -> list[pathlib.Path]:
        """Success rate and intervention ratio against simulated minutes."""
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
                             label="at the start of training")
            axes.set_xlabel("training time (simulated minutes at 7 Hz)")
            axes.set_ylabel(label)
            axes.set_ylim(-0.02, 1.02)
            axes.grid(alpha=0.3)
            axes.legend(loc="best", fontsize=8)
            figure.tight_layout()
            path = self.path / f"{column.removesuffix('_window')}.png"
            staging = files.staging_path(path)
            figure.savefig(staging, dpi=120, format="png")
            os.replace(staging, path)
            pyplot.close(figure)
            paths.append(path)
        return paths


def _number(value: str):
    if value == "":
        return None
    try:
        number = float(value)
    except ValueError:
        return value
    return int(number) if number.is_integer() and "." not in value else number


# ---------------------------------------------------------------------------- the loop

@dataclasses.dataclass
class Counters:
    """What a run has done so far (saved in checkpoints)."""

    transitions: int = 0
    human_transitions: int = 0
    episodes: int = 0
    next_eval: int = 0
    window_transitions: int = 0
    window_human: int = 0
    # Episodes that ended in this window, those of them the operator took over at least
    # once, and whether the running episode has been taken over so far.
    window_episodes: int = 0
    window_taken_over: int = 0
    episode_taken_over: bool = False
    wall_s: float = 0.0
    update_debt: float = 0.0  # fractional updates owed at a non-integer utd_ratio
    # Wall seconds by phase (timing.json); collect_s is sync mode only (in async mode the
    # actor process collects).
    collect_s: float = 0.0
    update_s: float = 0.0
    evaluate_s: float = 0.0
    checkpoint_s: float = 0.0


def count_takeovers(counters: Counters, intervention: torch.Tensor,
                    done: torch.Tensor) -> None:
    """Counts the episodes that end in a batch of consecutive transitions, and those the
    operator took control of at least once; an episode may span batches."""
    for human, ends in zip(intervention.reshape(-1).tolist(), done.reshape(-1).tolist()):
        counters.episode_taken_over |= human
        if ends:
            counters.window_episodes += 1
            counters.window_taken_over += counters.episode_taken_over
            counters.episode_taken_over = False


def _mean_terms(terms: list[dict]) -> dict:
    return {name: (float(np.mean(values)) if (values := [t[name] for t in terms if name in t])
                   else None) for name in LOSS_TERMS}


class Collection:
    """Sync mode's collection: the exploration policy steps the collection env with
    TorchRL's ``step_and_maybe_reset``, ``frames`` transitions a batch, and the running
    episode's actions are kept.

    Why not TorchRL's ``Collector``: it always starts with a reset, and a resumed run must
    continue the episode that was running at its checkpoint. ``start(replay)`` rebuilds
    that episode instead: the env's and the operator's generators set back to the
    episode's start, a reset, and the saved actions stepped again (the physics, the base
    policy's chunks and the operator are deterministic given those). The generators must
    then be where the checkpoint saved them, or the resume stops with an error.
    """

    def __init__(self, setup: Setup) -> None:
        self.setup = setup
        self.actions: list[torch.Tensor] = []
        self.carrier: TensorDictBase | None = None

    def start(self, replay: dict | None = None, expected: dict | None = None) -> None:
        env = self.setup.env
        with torch.no_grad():
            if replay is None:
                self.carrier = env.reset()
                return
            for name, saved in replay["start"].items():
                _random_state_from_tensors(self.setup.random_states[name], saved)
            torch_state = torch.get_rng_state()
            self.carrier = env.reset()
            for action in replay["actions"]:
                self.carrier.set(keys.ACTION, action.clone())
                out, self.carrier = env.step_and_maybe_reset(self.carrier)
                self.actions.append(action.clone())
                if out.get(("next", keys.DONE)).any():
                    raise RuntimeError("resume: the replayed episode ended before the "
                                       "checkpoint did; the run cannot continue exactly")
            torch.set_rng_state(torch_state)
        for name in replay["start"]:
            now = _random_state_to_tensors(self.setup.random_states[name])
            if not torch.equal(now["key"], expected[name]["key"]) or \
                    now["position"] != expected[name]["position"]:
                raise RuntimeError(f"resume: replaying the running episode did not bring the "
                                   f"{name} generator back to its checkpoint (another "
                                   "library version or thread count?); the run cannot "
                                   "continue exactly")

    def batch(self, frames: int) -> TensorDictBase:
        """The next ``frames`` transitions, ``[frames]``."""
        env, steps = self.setup.env, []
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            for _ in range(frames):
                carrier = self.setup.policy(self.carrier.to(self.setup.device)).to("cpu")
                self.actions.append(carrier.get(keys.ACTION).clone())
                out, self.carrier = env.step_and_maybe_reset(carrier)
                if out.get(("next", keys.DONE)).any():
                    self.actions.clear()
                steps.append(out)
        return torch.stack(steps)

    def state(self) -> dict | None:
        """The running episode: its generators' start states and its actions so far (None
        before the first reset)."""
        if self.carrier is None or self.setup.episode_start is None:
            return None  # not started, or an env that cannot replay its episode
        start = self.setup.episode_start()
        shape = self.setup.env.full_action_spec[keys.ACTION].shape
        return {"start": {name: _random_state_to_tensors(_generator(state))
                          for name, state in start.items()},
                "actions": torch.stack(self.actions) if self.actions
                else torch.zeros(0, *shape)}


def _generator(state: tuple) -> np.random.RandomState:
    generator = np.random.RandomState()
    generator.set_state(state)
    return generator


def train(setup: Setup, config: TrainConfig, run_dir: str | pathlib.Path, *,
          recipe: str, resume: bool = False, logger=None,
          progress: bool = True) -> list[dict]:
    """Runs (or resumes) a training run into ``run_dir``; returns the metric rows."""
    folder = RunFolder(run_dir)
    folder.lock()
    try:
        folder.clean()  # what a crash left: staging files, checkpoints not pointed at
        if setup.learner is None:
            return _evaluate_frozen(setup, config, folder, recipe=recipe, logger=logger)
        return _train(setup, config, folder, recipe=recipe, resume=resume, logger=logger,
                      progress=progress)
    finally:
        folder.unlock()


def _train(setup: Setup, config: TrainConfig, folder: RunFolder, *, recipe: str,
           resume: bool, logger, progress: bool) -> list[dict]:
    from tqdm import tqdm

    budget = config.budget_transitions()
    eval_every = config.eval_every_transitions()
    counters, rows, replay = Counters(), [], None
    if resume and folder.latest_checkpoint() is not None:
        counters, rows, replay = _restore(setup, folder)
    else:  # a new run, or one stopped before its first checkpoint: from the start
        folder.write_config(recipe, config, {"policy_file": setup.policy_file})
    if logger is not None:
        drop_logged_after(folder.path / "logs", counters.transitions if rows else -1)
    collection = Collection(setup) if setup.env is not None else None  # None: async
    started = time.perf_counter() - counters.wall_s
    terms: list[dict] = []
    live = {"success": "-"}  # the progress bar's: last evaluation, and this window's ratio

    def evaluate_log_checkpoint() -> None:
        counters.wall_s = time.perf_counter() - started
        clock = time.perf_counter()
        result = evaluate_actor(setup)
        counters.evaluate_s += time.perf_counter() - clock
        row = {"transitions": counters.transitions,
               "simulated_minutes": counters.transitions / TRANSITIONS_PER_MINUTE,
               "wall_s": round(counters.wall_s, 1), "updates": setup.learner.updates,
               "episodes": counters.episodes, **result,
               "intervention_ratio": counters.human_transitions / max(counters.transitions, 1),
               "intervention_ratio_window": (counters.window_human
                                             / max(counters.window_transitions, 1)),
               "episodes_window": counters.window_episodes,
               "taken_over_window": (counters.window_taken_over / counters.window_episodes
                                     if counters.window_episodes else None),
               **_mean_terms(terms)}
        rows.append(row)
        terms.clear()
        counters.window_transitions = counters.window_human = 0
        counters.window_episodes = counters.window_taken_over = 0
        counters.next_eval = counters.transitions + eval_every
        folder.write_metrics(rows)
        folder.plot(rows, title=f"{recipe} ({config.task}, seed {config.seed})")
        if logger is not None:
            for name, value in row.items():
                if value is not None:
                    logger.log_scalar(name, value, step=counters.transitions)
        clock = time.perf_counter()
        _checkpoint(setup, folder, counters, collection)
        counters.checkpoint_s += time.perf_counter() - clock
        folder.write_timing(counters, time.perf_counter() - started)
        live["success"] = _percent(row["success_rate"])

    bar = tqdm(total=budget, initial=counters.transitions, unit="transition",
               desc=f"{recipe} {config.task} seed {config.seed}", disable=not progress)

    def store(batch: TensorDictBase) -> None:
        """Count what a collected batch did, store it (the buffers' transforms shape it,
        holding rows back until final), and owe its updates once learning has started."""
        human = int(batch["next", keys.INTERVENTION].sum())
        counters.transitions += batch.shape[0]
        counters.human_transitions += human
        counters.window_transitions += batch.shape[0]
        counters.window_human += human
        counters.episodes += int(batch["next", keys.DONE].sum())
        count_takeovers(counters, batch["next", keys.INTERVENTION], batch["next", keys.DONE])
        bar.update(batch.shape[0])
        bar.set_postfix(success=live["success"], interventions=(
            f"{counters.window_human / max(counters.window_transitions, 1):.2f}"),
            refresh=False)
        setup.buffers.extend(batch)
        if len(setup.buffers.online) >= config.learning_starts:
            counters.update_debt += batch.shape[0] * config.utd_ratio

    def update() -> None:
        clock = time.perf_counter()
        counters.update_debt -= 1
        sample = setup.buffers.sample(config.batch_size).to(setup.device)
        terms.append(setup.learner.update(sample))
        counters.update_s += time.perf_counter() - clock

    if not rows:
        evaluate_log_checkpoint()  # the starting point: the base policy alone (zero init)
    remaining = budget - counters.transitions
    if remaining > 0 and config.is_async():
        report = _collect_and_learn_async(setup, config, remaining, store, update, counters,
                                          rows, evaluate_log_checkpoint)
        files.atomic_write_json(folder.path / "actor.json", report)
    elif remaining > 0:
        collection.start(replay, expected=replay and replay["expected"])
        while counters.transitions < budget:
            clock = time.perf_counter()
            # Collect, then shape and store both buffers.
            store(collection.batch(min(config.frames_per_batch, budget - counters.transitions)))
            counters.collect_s += time.perf_counter() - clock
            # Update at the update-to-data ratio once learning has started.
            while counters.update_debt >= 1:
                update()
            # Evaluate, log and checkpoint at fixed intervals.
            if counters.transitions >= counters.next_eval or counters.transitions >= budget:
                evaluate_log_checkpoint()
    # The run is over: what the buffers' transforms hold back is final now.
    setup.buffers.flush()
    bar.close()
    return rows


def _collect_and_learn_async(setup: Setup, config: TrainConfig, remaining: int,
                             store: Callable, update: Callable, counters: Counters,
                             rows: list[dict], evaluate_log_checkpoint: Callable) -> dict:
    """``learner_mode=async``: an actor process (``reshil.actor``) collects while this
    process stores what arrives and updates continuously, at most ``utd_ratio`` updates
    per stored transition (the same updates as sync mode, at the learner's own pace).
    Weights go to the actor every ``weight_sync_every`` updates. At an evaluation point
    the learner stops storing until it has done the updates owed up to there, so a row
    means what it means in sync mode (the same transitions and updates).
    Every transition the actor steps is stored: the check at the end raises if not.
    Returns the actor's report (RUN_DIR/actor.json): transitions produced and received,
    and its pacing statistics when it ran in real time."""
    from reshil.actor import ActorFinished, ActorProcess

    if setup.make_env is None:
        raise ValueError("learner_mode=async needs the recipe's collection env factory "
                         "(Setup.make_env)")
    actor = ActorProcess(setup.make_env, setup.policy, total_frames=remaining,
                         frames_per_batch=min(config.frames_per_batch, remaining),
                         seed=config.seed, threads=config.threads)
    first_index, received, finished = None, 0, None
    updates_since_sync = 0
    try:
        while True:
            # Store what has arrived, unless an evaluation is due: then the batches wait in
            # the queue (the actor does not) until the learner has done the updates owed
            # for the data up to that point, as sync mode has at its evaluations.
            due = counters.transitions >= counters.next_eval
            if finished is None and not due:
                item = actor.get(timeout=0.2 if counters.update_debt < 1 else 0.0)
                if isinstance(item, ActorFinished):
                    finished = item
                elif item is not None:
                    index = item["next", keys.TRANSITION_INDEX].reshape(-1)
                    first_index = int(index[0]) if first_index is None else first_index
                    expected = torch.arange(first_index + received,
                                            first_index + received + index.numel())
                    if not torch.equal(index, expected):
                        raise RuntimeError(f"transitions from the actor arrived out of order "
                                           f"or with a gap: got {index.tolist()}, expected "
                                           f"{expected.tolist()}")
                    received += index.numel()
                    store(item)
                    continue  # drain the queue before updating
            # Update, and sync weights to the actor at the configured period.
            if counters.update_debt >= 1:
                update()
                updates_since_sync += 1
                if updates_since_sync >= config.weight_sync_every:
                    actor.publish(setup.policy)
                    updates_since_sync = 0
                continue
            # Caught up: evaluate, log and checkpoint at fixed intervals, and at the end.
            if due or (finished is not None and rows[-1]["transitions"] < counters.transitions):
                evaluate_log_checkpoint()
            elif finished is not None:
                break
    finally:
        actor.close()
    if finished.produced != received:
        raise RuntimeError(f"the actor stepped {finished.produced} transitions but the "
                           f"learner received {received}")
    return {"produced": finished.produced, "received": received, "pacing": finished.pacing}


def _evaluate_frozen(setup: Setup, config: TrainConfig, folder: RunFolder, *, recipe: str,
                     logger=None) -> list[dict]:
    """A frozen policy on the training schedule. Nothing is collected or learned, and its
    evaluation is deterministic (fixed configurations, no noise, no operator), so it is
    evaluated once and that result is the row of every evaluation point."""
    folder.write_config(recipe, config, {"policy_file": setup.policy_file})
    result = evaluate_actor(setup)
    every, budget = config.eval_every_transitions(), config.budget_transitions()
    points = sorted({*range(0, budget, every), budget})
    rows = [{"transitions": t, "simulated_minutes": t / TRANSITIONS_PER_MINUTE,
             "wall_s": 0.0, "updates": 0, "episodes": 0, **result} for t in points]
    folder.write_metrics(rows)
    folder.plot(rows, title=f"{recipe} ({config.task}, seed {config.seed})")
    if logger is not None:
        for row in rows:
            for name in ("success_rate", "mean_cycle_time_s"):
                if row[name] is not None:
                    logger.log_scalar(name, row[name], step=row["transitions"])
    return rows


def _checkpoint(setup: Setup, folder: RunFolder, counters: Counters,
                collection: Collection | None) -> None:
    state = {
        "format": STATE_FORMAT,
        "counters": dataclasses.asdict(counters),
        "policy": setup.policy.state_dict(),
        "learner": setup.learner.state_dict(),
        "rng": {"torch": torch.get_rng_state(),
                "numpy": _random_state_to_tensors(_global_numpy_state()),
                "python": random.getstate(),
                **{name: _random_state_to_tensors(state)
                   for name, state in setup.random_states.items()}},
        # sync mode: the running episode, replayed on resume (None: not started, or async)
        "episode": None if collection is None else collection.state(),
    }
    folder.save_checkpoint(f"transitions-{counters.transitions:08d}", state, setup.buffers)
    folder.write_policy({**setup.policy_file, "format": POLICY_FORMAT,
                         "transitions": counters.transitions,
                         "actor": setup.actor.state_dict()})


def _global_numpy_state() -> np.random.RandomState:
    state = np.random.RandomState()
    state.set_state(np.random.get_state())
    return state


def _restore(setup: Setup, folder: RunFolder) -> tuple[Counters, list[dict], dict | None]:
    """Networks, optimisers, targets, both buffers (with the rows their transforms hold
    back), counters and RNG states from the last checkpoint, and the running episode to
    replay (sync mode).

    In async mode the actor process's env cannot be replayed: the episode that was running
    is cut there, the rows the transforms held are stored as they were, and collection
    restarts with a new episode."""
    state, checkpoint = folder.load_checkpoint()
    known = {field.name for field in dataclasses.fields(Counters)}
    if not set(state["counters"]) <= known:
        raise files.DataFileError(f"{checkpoint / 'state.pt'}: unknown counters "
                                  f"{sorted(set(state['counters']) - known)}")
    counters = Counters(**state["counters"])  # a checkpoint older than a field: its default
    try:
        setup.policy.load_state_dict(state["policy"])
        setup.learner.load_state_dict(state["learner"])
    except (RuntimeError, KeyError, ValueError) as error:
        raise files.DataFileError(f"{checkpoint / 'state.pt'}: its networks do not fit this "
                                  f"run's ({str(error).splitlines()[0][:160]})") from None
    setup.buffers.loads(checkpoint / "buffers")
    rng = state["rng"]
    missing = [name for name in ("torch", "numpy", "python", *setup.random_states)
               if name not in rng]
    if missing:
        raise files.DataFileError(f"{checkpoint / 'state.pt'}: no saved state of the "
                                  f"{missing[0]} generator")
    torch.set_rng_state(rng["torch"])
    numpy_state = np.random.RandomState()
    _random_state_from_tensors(numpy_state, rng["numpy"])
    np.random.set_state(numpy_state.get_state())
    random.setstate(_as_tuple(rng["python"]))
    for name, generator in setup.random_states.items():
        _random_state_from_tensors(generator, rng[name])
    replay = state.get("episode")
    if replay is not None:
        replay = {**replay, "expected": {name: rng[name] for name in replay["start"]}}
    if setup.env is None or replay is None:  # async, or an older checkpoint: cut there
        counters.episode_taken_over = False
        setup.buffers.flush()
        replay = None
    rows = [row for row in folder.read_metrics() if row["transitions"] <= counters.transitions]
    if not rows or rows[-1]["transitions"] != counters.transitions:
        # the row of an evaluation point is written before its checkpoint
        raise files.DataFileError(f"{folder.metrics} has no row for the checkpoint at "
                                  f"{counters.transitions} transitions (truncated or altered)")
    return counters, rows, replay


def _as_tuple(value):
    return tuple(_as_tuple(item) for item in value) if isinstance(value, (list, tuple)) \
        else value


# ---------------------------------------------------------------------------- reporting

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


LOGGER_PACKAGES = {"csv": None, "tensorboard": "tensorboard", "wandb": "wandb"}


def check_logger(kind: str) -> None:
    """Fails before any work when the logger's backend is not installed."""
    import importlib.util

    package = LOGGER_PACKAGES.get(kind)
    if package is not None and importlib.util.find_spec(package) is None:
        raise ValueError(f"logger={kind} needs the {package} package: pip install {package}")


def make_logger(kind: str, run_dir: str | pathlib.Path, recipe: str):
    """TorchRL's logger of ``kind`` (csv, tensorboard, wandb) writing under RUN_DIR/logs."""
    from torchrl.record.loggers import get_logger

    log_dir = pathlib.Path(run_dir) / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    return get_logger(kind, logger_name=str(log_dir), experiment_name=recipe)


def _percent(value: float | None) -> str:
    return "-" if value is None else f"{value:.0%}"


def results_table(setup: Setup, config: TrainConfig, rows: list[dict], *, recipe: str) -> str:
    """The base policy against the trained run, as a markdown table: success and mean
    cycle time on the fixed evaluation configurations (no operator, no noise), and the
    intervention ratio in the first and in the last evaluation window of training."""
    demos = setup.policy_file.get("base_demonstrations")
    final = rows[-1]
    if setup.learner is None:  # a frozen policy: nothing was trained
        cycle = final["mean_cycle_time_s"]
        return "\n".join([
            f"| {config.task}, seed {config.seed} | success | cycle time (s) |", "|---|---|---|",
            f"| {recipe} (frozen, ACT-{demos}) | {_percent(final['success_rate'])} | "
            f"{'-' if cycle is None else f'{cycle:.2f}'} |"])
    if demos is None:
        base, base_label = rows[0], "at the start (no base policy)"
    elif config.zero_init:
        base, base_label = rows[0], f"ACT-{demos} base"  # zero init executes a_base exactly
    else:
        base, base_label = evaluate_actor(setup, residual=False), f"ACT-{demos} base"
    window = f"{config.eval_every_minutes:g} min"
    first_window = rows[1]["intervention_ratio_window"] if len(rows) > 1 else None

    def cells(row: dict, ratio: float | None, when: str) -> str:
        cycle = row["mean_cycle_time_s"]
        shown_ratio = "-" if ratio is None else f"{ratio:.3f} ({when})"
        return (f"{_percent(row['success_rate'])} | {'-' if cycle is None else f'{cycle:.2f}'} | "
                f"{shown_ratio}")

    minutes = final["simulated_minutes"]
    return "\n".join([
        f"| {config.task}, seed {config.seed} | success | cycle time (s) | intervention ratio |",
        "|---|---|---|---|",
        f"| {base_label} | {cells(base, first_window, 'first ' + window)} |",
        f"| {recipe}, {minutes:g} min | "
        f"{cells(final, final['intervention_ratio_window'], 'last ' + window)} |",
    ])
