"""The training configuration: one typed schema, its validation, ``key=value`` overrides.

The defaults are the paper's appendix table. What the paper leaves open
(exploration noise, update-to-data ratio, network sizes, residual bound, when learning
starts, how often to evaluate) is a field here with the reason for its value.

    >>> config = TrainConfig.from_overrides(["lambda_bc=0", "budget_minutes=10"])
    >>> config.lambda_bc, config.budget_transitions()
    (0.0, 4200)
    >>> TrainConfig.from_overrides(["lambda_cb=0"])
    Traceback (most recent call last):
    ...
    ValueError: unknown config key 'lambda_cb'; did you mean lambda_bc, lambda_int, lambda_res? (`reshil train RECIPE --help` lists every key)
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import pathlib
import typing
from typing import Any, Literal

CONTROL_HZ = 7  # the paper's control rate (reshil.tasks checks the tasks run at it)
TRANSITIONS_PER_MINUTE = CONTROL_HZ * 60  # the paper counts its budgets in minutes
PERSON_OPERATORS = ("keyboard", "spacemouse", "gamepad")  # a person at a device
# The paper's budgets: 20 simulated minutes on peg-in-hole easy, 45 on every other task.
PAPER_BUDGET_MINUTES = {"peg_in_hole_easy": 20.0}
OTHER_TASKS_BUDGET_MINUTES = 45.0


MAX_SEED = 2**32 - 1  # numpy's generators take seeds in [0, 2**32 - 1]
# Rows each replay buffer may hold: two buffers of 10M rows of a state task (~0.4 kB a row)
# take ~8 GB; far beyond any budget here (45 simulated minutes are 18,900 transitions).
MAX_BUFFER_CAPACITY = 10_000_000
MAX_WIDTH = 4096  # of a hidden layer: wider does not fit a CPU learner's memory or time
MAX_THREADS = 256  # torch threads; more only queue behind each other on any machine here
PATH_KEYS = ("base_checkpoint", "demos", "base_cache")  # stored absolute in config.json


def paper_budget_minutes(task: str) -> float:
    """The paper's training budget for ``task``, in simulated minutes."""
    return PAPER_BUDGET_MINUTES.get(task, OTHER_TASKS_BUDGET_MINUTES)


def _field(default: Any, doc: str) -> Any:
    return dataclasses.field(default=default, metadata={"doc": doc})


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Every knob of a training run. ``reshil train RECIPE --help`` prints these docs."""

    # The task and the run
    task: str = _field("peg_in_hole_easy", "task name (see `reshil tasks`)")
    seed: int = _field(0, "seeds networks, exploration, the operator and training episodes")
    budget_minutes: float = _field(
        0.0, "budget in simulated minutes at 7 Hz (1 minute = 420 transitions); 0 means the "
             "paper's budget for the task: 20 for peg_in_hole_easy, 45 for the others")
    budget_transitions_override: int = _field(
        0, "budget in transitions; when > 0 it replaces budget_minutes")
    operator: Literal["sim", "none", "keyboard", "spacemouse", "gamepad"] = _field(
        "sim", "who intervenes: the simulated operator, nobody, or a person at the keyboard, "
               "with a SpaceMouse or a gamepad, watching the MuJoCo viewer (docs/human-in-the-loop.md: Putting "
               "a human in the loop)")

    # The base policy
    base_checkpoint: str = _field(
        "", "ACT checkpoint (`reshil pretrain`); empty: collect n_demos demos and pretrain "
            "one, cached under base_cache by task, seed and n_demos")
    n_demos: int = _field(20, "demonstrations for the base policy and the demo buffer")
    demos: str = _field(
        "", "a demonstration dataset for the demo buffer (e.g. your own, `reshil demos "
            "record`), with base_checkpoint trained on it; empty: n_demos scripted demos, "
            "cached under base_cache")
    base_cache: str = _field("runs/base_policy", "cache folder for made base policies")
    base_iterations_per_demo: int = _field(
        100, "ACT pretraining iterations per demonstration when one is made (the same "
             "~170 epochs for 20 or 100 demos)")

    # Networks
    hidden_sizes: tuple[int, ...] = _field(
        (256, 256), "hidden layers of the residual actor and of each critic (open in the "
                    "paper; TD3's sizes)")
    residual_scale: float = _field(
        1.0, "a_res = scale * tanh(.): the residual's bound in normalised action units "
             "(open in the paper; 1.0 lets a correction reach any action from a centred base)")
    zero_init: bool = _field(True, "zero-initialise the residual's output layer")
    critic_layer_norm: bool = _field(
        True, "LayerNorm in the critics (RLPD-style; open in the paper: without it the "
              "critic loss grew again after 4 minutes in our runs, see docs/notes.md)")

    # TD3 + BC (the paper's appendix table)
    gamma: float = _field(0.97, "discount")
    tau: float = _field(0.005, "Polyak coefficient of the target networks")
    actor_lr: float = _field(3e-4, "actor learning rate (Adam)")
    critic_lr: float = _field(3e-4, "critic learning rate (Adam)")
    fused_adam: bool = _field(
        True, "Adam as torch's fused kernel: the same update as the per-tensor loop (false), "
              "rounded differently, and 1.12x the updates/s (benchmarks/update_speed.py)")
    batch_size: int = _field(64, "batch size of an update")
    demo_fraction: float = _field(0.5, "share of every batch drawn from the demo buffer")
    policy_delay: int = _field(2, "critic steps per actor step and target update")
    policy_noise: float = _field(0.2, "target policy smoothing noise (std)")
    noise_clip: float = _field(0.5, "target policy smoothing noise clip")
    lambda_res: float = _field(0.005, "weight of the residual penalty ||a_res||^2")
    lambda_bc: float = _field(0.4, "weight of the BC term on human corrections (0: no BC)")
    grad_clip_actor: float = _field(1.0, "gradient-norm clip of the actor")
    grad_clip_critic: float = _field(10.0, "gradient-norm clip of the critics")
    n_step: int = _field(1, "n-step returns in the critic target (1: TD(0); ResFiT: 3)")

    # SAC (the hil_serl recipe; HIL-SERL's values)
    alpha_init: float = _field(0.01, "SAC's initial temperature")
    target_entropy_per_dim: float = _field(
        -0.5, "SAC's target entropy per action dimension (-3 for the 6-D action)")
    backup_entropy: bool = _field(
        False, "include the entropy term in SAC's TD target (HIL-SERL: no)")

    # Intervention-aware reward shaping
    lambda_int: float = _field(0.05, "penalty scale before an intervention onset (0: no "
                                     "shaping)")
    shaping_rho: float = _field(0.6, "decay of the penalty per step back from the onset")
    shaping_steps: int = _field(3, "I: autonomous steps penalised before each onset")
    shaping_onsets: int = _field(2, "K: onsets penalised per episode")

    # Collection and updates
    exploration_noise: float = _field(
        0.05, "std of the Gaussian noise on the residual while collecting, in normalised "
              "action units (0.05 = 0.5 mm per step, the hole's clearance per side; open "
              "in the paper)")
    utd_ratio: float = _field(
        4.0, "updates per collected transition, the same for every method (open in the "
             "paper, whose learner runs in parallel; at 1 the TD3 term drove the residual "
             "to its bound and success to 0% in our runs, see docs/notes.md)")
    frames_per_batch: int = _field(10, "transitions collected between update phases")
    learning_starts: int = _field(
        256, "online transitions before the first update (the demo buffer is full from the "
             "start; this gives the critic some on-policy data first)")
    critic_warmup_updates: int = _field(
        0, "critic-only updates before the first actor step (open in the paper; ResFiT "
           "warms its critic up first)")
    learner_mode: Literal["auto", "sync", "async"] = _field(
        "auto", "sync: collect a batch, then update; async: an actor process collects "
                "while the learner updates continuously (at most utd_ratio updates per "
                "transition received); auto: async when a person is in the loop")
    weight_sync_every: int = _field(
        20, "async: learner updates between weight syncs to the actor process")
    realtime: Literal["auto", "on", "off"] = _field(
        "auto", "step the collection env at 7 Hz of wall-clock time; auto: on when a person "
                "is in the loop")
    buffer_capacity: int = _field(
        200_000, "rows each replay buffer holds (preallocated in memory on first write)")

    # Evaluation, logging, checkpoints
    eval_every_minutes: float = _field(
        2.0, "evaluate (and checkpoint) every this many simulated minutes")
    eval_episodes: int = _field(50, "fixed evaluation configurations (the paper: 50)")
    eval_seed: int = _field(0, "fixes the evaluation configurations: the same for every "
                               "method and repetition")
    eval_batch: int = _field(
        10, "evaluation episodes run side by side, as sub-envs of one TorchRL SerialEnv, so "
            "the base and the actor see them as one batch (1.57x faster than 1, one after "
            "another, on the ACT-20 base's evaluation; docs/results.md: Speed)")
    logger: Literal["csv", "tensorboard", "wandb"] = _field(
        "csv", "TorchRL logger for scalars (metrics.csv is always written)")
    device: str = _field("auto", "learner device: auto (cuda when present), cpu or cuda")
    threads: int = _field(1, "torch threads (1: the env and the learner share the cores)")

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise ValueError(f"{field.name} must be a finite number, got {value!r}")
        for name in ("seed", "eval_seed"):
            if not 0 <= getattr(self, name) <= MAX_SEED:
                raise ValueError(f"{name} must be in [0, 2**32 - 1], got {getattr(self, name)}")
        if self.buffer_capacity > MAX_BUFFER_CAPACITY:
            raise ValueError(f"buffer_capacity must be <= {MAX_BUFFER_CAPACITY:,}, got "
                             f"{self.buffer_capacity:,}")
        if self.threads > MAX_THREADS:
            raise ValueError(f"threads must be <= {MAX_THREADS}, got {self.threads}")
        if self.hidden_sizes and max(self.hidden_sizes) > MAX_WIDTH:
            raise ValueError(f"hidden_sizes must be at most {MAX_WIDTH} wide, got "
                             f"{self.hidden_sizes!r}")
        if self.budget_minutes == 0:  # frozen: resolve the task's budget once, here
            object.__setattr__(self, "budget_minutes", paper_budget_minutes(self.task))
        positive = ("budget_minutes", "n_demos", "base_iterations_per_demo", "batch_size",
                    "policy_delay", "frames_per_batch", "buffer_capacity",
                    "eval_every_minutes", "eval_episodes", "eval_batch", "threads",
                    "residual_scale",
                    "actor_lr", "critic_lr", "grad_clip_actor", "grad_clip_critic",
                    "n_step", "alpha_init", "weight_sync_every")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        non_negative = ("budget_transitions_override", "lambda_res", "lambda_bc",
                        "lambda_int", "policy_noise", "noise_clip", "exploration_noise",
                        "utd_ratio", "learning_starts", "shaping_steps", "shaping_onsets",
                        "critic_warmup_updates")
        for name in non_negative:
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("gamma", "tau"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)!r}")
        if not 0 < self.demo_fraction < 1:
            raise ValueError(f"demo_fraction must be in (0, 1), got {self.demo_fraction!r}")
        if self.batch_size * self.demo_fraction != int(self.batch_size * self.demo_fraction):
            raise ValueError(f"batch_size * demo_fraction must be whole, got "
                             f"{self.batch_size} * {self.demo_fraction}")
        if not 0 < self.shaping_rho <= 1:
            raise ValueError(f"shaping_rho must be in (0, 1], got {self.shaping_rho!r}")
        if not self.hidden_sizes or min(self.hidden_sizes) < 1:
            raise ValueError(f"hidden_sizes must be positive widths, got {self.hidden_sizes!r}")
        if self.device not in ("auto", "cpu") and not self.device.startswith("cuda"):
            raise ValueError(f"device must be auto, cpu or cuda[:N], got {self.device!r}")
        for name in ("operator", "logger", "learner_mode", "realtime"):
            choices = typing.get_args(_hints()[name])
            if getattr(self, name) not in choices:
                raise ValueError(f"{name} must be one of {', '.join(choices)}, got "
                                 f"{getattr(self, name)!r}")
        if self.person_in_loop and self.learner_mode == "sync":
            raise ValueError(f"operator={self.operator} puts a person in the loop: "
                             "learner_mode=sync would freeze the robot during every update "
                             "phase; use learner_mode=async (or auto)")

    @property
    def person_in_loop(self) -> bool:
        return self.operator in PERSON_OPERATORS

    def is_async(self) -> bool:
        """Whether collection runs in its own process, beside the learner."""
        return self.learner_mode == "async" or (self.learner_mode == "auto"
                                                and self.person_in_loop)

    def is_realtime(self) -> bool:
        """Whether the collection env waits for 7 Hz wall-clock deadlines."""
        return self.realtime == "on" or (self.realtime == "auto" and self.person_in_loop)

    def budget_transitions(self) -> int:
        if self.budget_transitions_override > 0:
            return self.budget_transitions_override
        return round(self.budget_minutes * TRANSITIONS_PER_MINUTE)

    def eval_every_transitions(self) -> int:
        return max(1, round(self.eval_every_minutes * TRANSITIONS_PER_MINUTE))

    def with_absolute_paths(self) -> TrainConfig:
        """The same config with its paths (``PATH_KEYS``) absolute: a run folder then
        resumes from any working directory."""
        return dataclasses.replace(self, **{
            name: str(pathlib.Path(getattr(self, name)).absolute())
            for name in PATH_KEYS if getattr(self, name)})

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, values: dict) -> TrainConfig:
        check_keys(values)
        hints = _hints()
        return cls(**{name: _coerce(name, hints[name], value) for name, value in values.items()})

    @classmethod
    def from_overrides(cls, overrides: list[str], base: dict | None = None) -> TrainConfig:
        """``base`` (a recipe's values) updated by ``key=value`` strings."""
        values = dict(base or {})
        for item in overrides:
            name, sep, raw = item.partition("=")
            if not sep or not name:
                raise ValueError(f"expected key=value, got {item!r}")
            check_keys({name: raw})
            values[name] = _coerce(name, _hints()[name], raw)
        return cls.from_dict(values)

    @classmethod
    def help_text(cls, defaults: dict | None = None) -> str:
        """One line per key: name, type, default (``defaults`` as a recipe sets them), doc."""
        config = cls.from_dict(defaults or {})
        lines = []
        for field in dataclasses.fields(cls):
            value = getattr(config, field.name)
            shown = ",".join(map(str, value)) if isinstance(value, tuple) else value
            lines.append(f"  {field.name}={shown}\n      {field.metadata['doc']}")
        return "\n".join(lines)


def reference_markdown() -> str:
    """The config reference page (``docs/config.md``): every key, its default and its doc,
    from the schema itself. Regenerate the page with ``python -m reshil.config``."""
    config = TrainConfig()
    rows = ["# Config reference", "",
            "Every key of `reshil train RECIPE key=value ...`, with `TrainConfig`'s default "
            "(the `res_hil` recipe's; `reshil train RECIPE --help` lists a recipe's own "
            "values). Made from the schema's own help text by `python -m reshil.config`.",
            "", "| key | default | what |", "|---|---|---|"]
    for field in dataclasses.fields(TrainConfig):
        value = getattr(config, field.name)
        shown = ",".join(map(str, value)) if isinstance(value, tuple) else value
        doc = field.metadata["doc"].replace("|", "\\|")
        rows.append(f"| `{field.name}` | {f'`{shown}`' if shown != '' else '(empty)'} | {doc} |")
    return "\n".join(rows) + "\n"


def _hints() -> dict:
    return typing.get_type_hints(TrainConfig)


def check_keys(values: dict) -> None:
    valid = [field.name for field in dataclasses.fields(TrainConfig)]
    for name in values:
        if name not in valid:
            close = difflib.get_close_matches(str(name), valid, n=3, cutoff=0.5)
            hint = f"; did you mean {', '.join(sorted(close))}?" if close else ""
            raise ValueError(f"unknown config key {str(name)[:80]!r}{hint} (`reshil train "
                             "RECIPE --help` lists every key)")


def _coerce(name: str, hint: Any, value: Any) -> Any:
    """``value`` (a string from the command line, or a JSON value) as the field's type."""
    origin = typing.get_origin(hint)
    try:
        if hint is bool:
            if isinstance(value, bool):
                return value
            lowered = str(value).lower()
            if lowered in ("true", "1", "yes"):
                return True
            if lowered in ("false", "0", "no"):
                return False
            raise ValueError("expected true or false")
        if hint is int:
            if isinstance(value, float) and not value.is_integer():
                raise ValueError("expected an integer")
            return int(str(value).replace("_", "")) if isinstance(value, str) else int(value)
        if hint is float:
            if isinstance(value, bool):
                raise ValueError("expected a number")
            return float(value)
        if hint is str:
            if not isinstance(value, str):
                raise ValueError("expected a string")
            return value
        if origin is tuple:
            items = value.split(",") if isinstance(value, str) else list(value)
            return tuple(int(item) for item in items)
        if origin is Literal:
            if value not in typing.get_args(hint):
                raise ValueError(f"expected one of {', '.join(typing.get_args(hint))}")
            return value
    except (ValueError, TypeError, OverflowError) as error:
        shown = repr(value) if len(repr(value)) <= 80 else repr(value)[:77] + "..."
        raise ValueError(f"bad value for {name}: {shown} ({error})") from None
    raise TypeError(f"no parser for {name} of type {hint}")


if __name__ == "__main__":
    print(reference_markdown(), end="")
