"""The training configuration: a typed schema in sections, its validation, ``key=value``
overrides.

A run's settings are the run's own keys (task, seed, budget, who operates) and one section
per component, each a frozen dataclass that the component takes whole: ``base`` (where the
base policy comes from), ``act`` (how one is pretrained), ``encoder`` (the frozen visual
encoder of ``obs=pixels``), ``networks``, ``learner`` (the updates, TD3's and SAC's
alike), ``td3`` and ``sac`` (their own terms), ``replay`` (the paired buffers and n-step),
``shaping`` (``reshil.shaping``), ``collection``, ``evaluation``, ``sim_operator`` (the
simulated operator's thresholds) and ``demonstrator`` (the scripted demonstrator's
variability, in the demonstrations a made base policy learns from). On the command line a
section's key is ``section.key=value``.

The defaults are the paper's appendix table. What the paper leaves open (exploration
noise, update-to-data ratio, network sizes, residual bound, when learning starts, how often
to evaluate) is a field here with the reason for its value.

    >>> config = TrainConfig.from_overrides(["td3.lambda_bc=0", "budget_minutes=10"])
    >>> config.td3.lambda_bc, config.budget_transitions()
    (0.0, 4200)
    >>> TrainConfig.from_overrides(["td3.lamda_bc=0"])
    Traceback (most recent call last):
    ...
    ValueError: unknown config key 'td3.lamda_bc'; did you mean td3.lambda_bc, td3.lambda_res? (`reshil train RECIPE --help` lists every key)
    >>> TrainConfig.from_overrides(["lambda_bc=0"])
    Traceback (most recent call last):
    ...
    ValueError: unknown config key 'lambda_bc'; did you mean td3.lambda_bc, td3.lambda_res, shaping.lambda_int? (`reshil train RECIPE --help` lists every key)
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import pathlib
import typing
from typing import Any, Iterator, Literal

# Light on purpose (no torch): `reshil train RECIPE --help` and `--print-config` read it.
from reshil_envs.demonstrator import DemonstratorSettings
from reshil_envs.operator import OperatorSettings

from reshil.settings import (ACTConfig, BaseConfig, CollectionConfig, EncoderConfig,
                             EvaluationConfig,
                             LearnerConfig, NetworkConfig, ReplayConfig, SACConfig,
                             ShapingConfig, TD3Config, check_choices, check_fields, check_seed,
                             hints, scaled_iterations)
from reshil.settings import field as _field

CONTROL_HZ = 7  # the paper's control rate (reshil.tasks checks the tasks run at it)
TRANSITIONS_PER_MINUTE = CONTROL_HZ * 60  # the paper counts its budgets in minutes
PERSON_OPERATORS = ("keyboard", "spacemouse", "gamepad")  # a person at a device
# The paper's budgets: 20 simulated minutes on peg-in-hole easy, 45 on every other task.
PAPER_BUDGET_MINUTES = {"peg_in_hole_easy": 20.0}
OTHER_TASKS_BUDGET_MINUTES = 45.0
MAX_THREADS = 256  # torch threads; more only queue behind each other on any machine here
PATH_KEYS = ("base.checkpoint", "base.demos", "base.cache", "encoder.weights",
             "encoder.cache")  # stored absolute in config.json


def paper_budget_minutes(task: str) -> float:
    """The paper's training budget for ``task``, in simulated minutes."""
    return PAPER_BUDGET_MINUTES.get(task, OTHER_TASKS_BUDGET_MINUTES)


SECTIONS = ("base", "act", "encoder", "networks", "learner", "td3", "sac", "replay", "shaping",
            "collection", "evaluation", "sim_operator", "demonstrator")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Every knob of a training run. ``reshil train RECIPE --help`` prints these docs."""

    task: str = _field("peg_in_hole_easy", "task name (see `reshil tasks`)")
    seed: int = _field(0, "seeds networks, exploration, the operator, training episodes and "
                          "a made base policy")
    budget_minutes: float = _field(
        0.0, "budget in simulated minutes at 7 Hz (1 minute = 420 transitions); 0 means the "
             "paper's budget for the task: 20 for peg_in_hole_easy, 45 for the others",
        "positive")
    budget_transitions_override: int = _field(
        0, "budget in transitions; when > 0 it replaces budget_minutes", "non_negative")
    operator: Literal["sim", "none", "keyboard", "spacemouse", "gamepad"] = _field(
        "sim", "who intervenes: the simulated operator (its thresholds: sim_operator.*), "
               "nobody, or a person at the keyboard, with a SpaceMouse or a gamepad, "
               "watching the MuJoCo viewer (docs/human-in-the-loop.md: Putting a human in "
               "the loop)")
    logger: Literal["csv", "tensorboard", "wandb", "mlflow"] = _field(
        "csv", "TorchRL logger for scalars (metrics.csv is always written); tensorboard, "
               "wandb and mlflow are extras: pip install \"reshil[tensorboard]\"")
    device: str = _field("auto", "learner device: auto (cuda when present), cpu or cuda")
    threads: int = _field(1, "torch threads (1: the env and the learner share the cores)",
                          "positive")
    obs: Literal["state", "pixels"] = _field(
        "state", "what the policies and critics observe: state (proprioception and the "
                 "task's state estimates, which a robot gets only through perception: a "
                 "privileged, fast mode) or pixels (proprioception and the cameras through "
                 "the frozen encoder, as the paper's robot; the encoder section)")
    image_size: int = _field(84, "obs=pixels: camera images are image_size x image_size",
                             "positive")

    base: BaseConfig = BaseConfig()
    act: ACTConfig = ACTConfig()
    encoder: EncoderConfig = EncoderConfig()
    networks: NetworkConfig = NetworkConfig()
    learner: LearnerConfig = LearnerConfig()
    td3: TD3Config = TD3Config()
    sac: SACConfig = SACConfig()
    replay: ReplayConfig = ReplayConfig()
    shaping: ShapingConfig = ShapingConfig()
    collection: CollectionConfig = CollectionConfig()
    evaluation: EvaluationConfig = EvaluationConfig()
    sim_operator: OperatorSettings = OperatorSettings()
    demonstrator: DemonstratorSettings = DemonstratorSettings()

    def __post_init__(self) -> None:
        for name in SECTIONS:
            section, kind = getattr(self, name), _section_class(name)
            if type(section) is not kind:
                raise TypeError(f"{name} must be a {kind.__name__}, got "
                                f"{type(section).__name__}")
        if self.budget_minutes == 0:  # frozen: resolve the task's budget once, here
            object.__setattr__(self, "budget_minutes", paper_budget_minutes(self.task))
        check_fields(self)
        check_seed(self, "seed")
        if not 16 <= self.image_size <= 480:
            raise ValueError(f"image_size must be in [16, 480] (the offscreen buffer), got "
                             f"{self.image_size}")
        if self.threads > MAX_THREADS:
            raise ValueError(f"threads must be <= {MAX_THREADS}, got {self.threads}")
        if self.device not in ("auto", "cpu") and not self.device.startswith("cuda"):
            raise ValueError(f"device must be auto, cpu or cuda[:N], got {self.device!r}")
        check_choices(self)
        if self.person_in_loop and self.collection.learner_mode == "sync":
            raise ValueError(f"operator={self.operator} puts a person in the loop: "
                             "collection.learner_mode=sync would freeze the robot during "
                             "every update phase; use async (or auto)")

    @property
    def person_in_loop(self) -> bool:
        return self.operator in PERSON_OPERATORS

    def is_async(self) -> bool:
        """Whether collection runs in its own process, beside the learner."""
        mode = self.collection.learner_mode
        return mode == "async" or (mode == "auto" and self.person_in_loop)

    def is_realtime(self) -> bool:
        """Whether the collection env waits for 7 Hz wall-clock deadlines."""
        realtime = self.collection.realtime
        return realtime == "on" or (realtime == "auto" and self.person_in_loop)

    def budget_transitions(self) -> int:
        if self.budget_transitions_override > 0:
            return self.budget_transitions_override
        return round(self.budget_minutes * TRANSITIONS_PER_MINUTE)

    def eval_every_transitions(self) -> int:
        return max(1, round(self.evaluation.every_minutes * TRANSITIONS_PER_MINUTE))

    def pretraining(self) -> ACTConfig:
        """The ACT config a made base is pretrained with: ``act`` with its derived
        iterations (``base.n_demos`` x ``base.iterations_per_demo``) and the run's seed."""
        return dataclasses.replace(
            self.act, iterations=scaled_iterations(self.base.n_demos,
                                                   self.base.iterations_per_demo),
            seed=self.seed)

    def with_absolute_paths(self) -> TrainConfig:
        """The same config with its paths (``PATH_KEYS``) absolute: a run folder then
        resumes from any working directory."""
        values = self.to_flat()
        return self.with_values({name: str(pathlib.Path(values[name]).absolute())
                                 for name in PATH_KEYS if values[name]})

    def with_values(self, values: dict) -> TrainConfig:
        """The same config with ``values`` (``{"section.key": value}``) replaced."""
        return TrainConfig.from_flat({**self.to_flat(), **values})

    def to_flat(self) -> dict:
        """``{"key": value, "section.key": value, ...}``: every key, in --help's order."""
        return {name: getattr(_owner(self, name), name.rpartition(".")[2])
                for name, _ in schema()}

    def to_dict(self) -> dict:
        """Nested, one dict per section (config.json's ``config``)."""
        nested: dict = {}
        for name, value in self.to_flat().items():
            section, _, key = name.rpartition(".")
            (nested.setdefault(section, {}) if section else nested)[key] = \
                list(value) if isinstance(value, tuple) else value
        return nested

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, values: dict) -> TrainConfig:
        """From ``to_dict``'s nested form (config.json)."""
        flat = {}
        for name, value in values.items():
            if name in SECTIONS and isinstance(value, dict):
                flat.update({f"{name}.{key}": item for key, item in value.items()})
            else:
                flat[name] = value
        return cls.from_flat(flat)

    @classmethod
    def from_flat(cls, values: dict) -> TrainConfig:
        """From ``{"key": value, "section.key": value}`` (values typed or strings)."""
        check_keys(values)
        top, sections = {}, {name: {} for name in SECTIONS}
        for name, value in values.items():
            section, _, key = name.rpartition(".")
            (sections[section] if section else top)[key] = _coerce(
                name, hints(_section_class(section))[key], value)
        made = {}
        for name, given in sections.items():
            try:
                made[name] = _section_class(name)(**given)
            except ValueError as error:
                raise ValueError(f"{name}.{error}") from None
        return cls(**top, **made)

    @classmethod
    def from_overrides(cls, overrides: list[str], base: dict | None = None) -> TrainConfig:
        """``base`` (a recipe's values, ``{"section.key": value}``) updated by
        ``key=value`` strings."""
        values = dict(base or {})
        for item in overrides:
            name, sep, raw = item.partition("=")
            if not sep or not name:
                raise ValueError(f"expected key=value, got {item!r}")
            check_keys({name: raw})
            values[name] = raw
        return cls.from_flat(values)

    @classmethod
    def help_text(cls, defaults: dict | None = None) -> str:
        """Every key by section: ``key=value`` (``defaults`` as a recipe sets them) and its
        doc."""
        values = cls.from_flat(defaults or {}).to_flat()
        lines, section = [], None
        for name, field in schema():
            owner = name.rpartition(".")[0]
            if owner != section:
                section = owner
                title = f"{owner}.*" if owner else "the run"
                lines.append(f"\n {title}: {_summary(_section_class(owner))}")
            lines.append(f"  {name}={_shown(values[name])}\n      {field.metadata['doc']}")
        return "\n".join(lines).lstrip("\n")


def schema() -> Iterator[tuple[str, dataclasses.Field]]:
    """Every key (``name`` or ``section.name``) with its field, in --help's order: the
    run's own keys, then each section's. Derived fields are no keys."""
    for field in dataclasses.fields(TrainConfig):
        if field.name not in SECTIONS:
            yield field.name, field
    for section in SECTIONS:
        for field in dataclasses.fields(_section_class(section)):
            if not field.metadata.get("derived"):
                yield f"{section}.{field.name}", field


def reference_markdown() -> str:
    """The config reference page (``docs/config.md``): every key by section, its default
    and its doc, from the schema itself. Regenerate the page with ``python -m
    reshil.config``."""
    values = TrainConfig().to_flat()
    rows = ["# Config reference", "",
            "Every key of `reshil train RECIPE key=value ...`, with `TrainConfig`'s default "
            "(the `res_hil` recipe's; `reshil train RECIPE --help` lists a recipe's own "
            "values). A section's key is written `section.key=value`; each section is a "
            "dataclass that its component takes whole. Made from the schema's own help text "
            "by `python -m reshil.config`."]
    section = None
    for name, field in schema():
        owner = name.rpartition(".")[0]
        if owner != section:
            section = owner
            title = f"`{owner}.*`" if owner else "The run"
            cls = _section_class(owner)
            rows += ["", f"## {title}", "", f"{_summary(cls)} (`{cls.__module__}."
                     f"{cls.__name__}`)", "", "| key | default | what |", "|---|---|---|"]
        shown = _shown(values[name])
        doc = field.metadata["doc"].replace("|", "\\|")
        rows.append(f"| `{name}` | {f'`{shown}`' if shown != '' else '(empty)'} | {doc} |")
    derived = [(f"{section}.{field.name}", field) for section in SECTIONS
               for field in dataclasses.fields(_section_class(section))
               if field.metadata.get("derived")]
    if derived:
        rows += ["", "Set by other keys, not keys themselves: " + "; ".join(
            f"`{name}` ({field.metadata['derived']})" for name, field in derived) + "."]
    return "\n".join(rows) + "\n"


def check_keys(values: dict) -> None:
    valid = [name for name, _ in schema()]
    for name in values:
        if name not in valid:
            # first a section's key given without its section (or in another one), then
            # the closest spellings
            tail = str(name).rpartition(".")[2]
            close = [key for key in valid if key.rpartition(".")[2] == tail]
            close += [key for key in difflib.get_close_matches(str(name), valid, n=3,
                                                               cutoff=0.5) if key not in close]
            hint = f"; did you mean {', '.join(close[:3])}?" if close else ""
            raise ValueError(f"unknown config key {str(name)[:80]!r}{hint} (`reshil train "
                             "RECIPE --help` lists every key)")


def _section_class(section: str) -> type:
    return hints(TrainConfig)[section] if section else TrainConfig


def _owner(config: TrainConfig, name: str) -> Any:
    section = name.rpartition(".")[0]
    return getattr(config, section) if section else config


def _summary(cls: type) -> str:
    if cls is TrainConfig:
        return "the task, the seed, the budget, who operates, where the learner runs"
    return " ".join((cls.__doc__ or "").split("\n\n")[0].split())


def _shown(value: Any) -> Any:
    return ",".join(map(str, value)) if isinstance(value, tuple) else value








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
            if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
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
            args = typing.get_args(hint)
            kinds = [args[0]] * len(items) if args[-1] is Ellipsis else list(args)
            if len(kinds) != len(items):
                raise ValueError(f"expected {len(kinds)} comma-separated values")
            return tuple(_coerce(name, kind, item) for kind, item in zip(kinds, items))
        if origin is Literal:
            if value not in typing.get_args(hint):
                raise ValueError(f"expected one of {', '.join(typing.get_args(hint))}")
            return value
    except (ValueError, TypeError, OverflowError) as error:
        if str(error).startswith("bad value for "):
            raise
        shown = repr(value) if len(repr(value)) <= 80 else repr(value)[:77] + "..."
        raise ValueError(f"bad value for {name}: {shown} ({error})") from None
    raise TypeError(f"no parser for {name} of type {hint}")


if __name__ == "__main__":
    from reshil import config  # the module by its name: its classes' names then read so

    print(config.reference_markdown(), end="")
