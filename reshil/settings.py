"""The sections of the training configuration: one frozen dataclass per component, which
the component takes whole, with each field's help text and checks.

They import nothing heavy and nothing of the tasks: the method's parts (``reshil.shaping``
takes ``ShapingConfig``, ``reshil.learners`` ``LearnerConfig``) use them in any TorchRL
project. ``reshil.config.TrainConfig`` puts them together with the run's own keys and the
simulated operator's settings.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import typing
from typing import Any, Literal

# Pretraining length scales with the data: the same number of passes over 20 or 100 demos
# (~170 epochs of batch-64 rows). A fixed 2000 iterations left ACT-100 at ~34 epochs,
# under-trained: 42% against 84% with 10,000 iterations (easy, seed 0; docs/results.md).
ITERATIONS_PER_DEMO = 100


def scaled_iterations(n_demos: int, per_demo: int = ITERATIONS_PER_DEMO) -> int:
    """Pretraining iterations for a dataset of ``n_demos`` demonstrations."""
    if n_demos < 1 or per_demo < 1:
        raise ValueError(f"n_demos and per_demo must be >= 1, got {n_demos} and {per_demo}")
    return n_demos * per_demo


MAX_SEED = 2**32 - 1  # numpy's generators take seeds in [0, 2**32 - 1]
# Rows each replay buffer may hold: two buffers of 10M rows of a state task (~0.4 kB a row)
# take ~8 GB; far beyond any budget here (45 simulated minutes are 18,900 transitions).
MAX_BUFFER_CAPACITY = 10_000_000
MAX_WIDTH = 4096  # of a hidden layer: wider does not fit a CPU learner's memory or time


def field(default: Any, doc: str, check: str | None = None, derived: str | None = None) -> Any:
    """A field with its help text; ``check`` is "positive", "non_negative" or "unit"
    (in [0, 1]), tested by ``check_fields``; a ``derived`` field is no key: the text
    says what sets it."""
    metadata = {"doc": doc, "check": check, "derived": derived}
    if isinstance(default, (list, dict)):
        raise TypeError("config defaults must be immutable")
    return dataclasses.field(default=default, metadata=metadata)


def check_fields(section: Any) -> None:
    """Every float finite, every ``check`` of the section's fields (its ``__post_init__``
    calls this)."""
    for field in dataclasses.fields(section):
        value = getattr(section, field.name)
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"{field.name} must be a finite number, got {value!r}")
        check = field.metadata.get("check")
        if check == "positive" and not value > 0:
            raise ValueError(f"{field.name} must be > 0, got {value!r}")
        if check == "non_negative" and value < 0:
            raise ValueError(f"{field.name} must be >= 0, got {value!r}")
        if check == "unit" and not 0 <= value <= 1:
            raise ValueError(f"{field.name} must be in [0, 1], got {value!r}")


@functools.cache
def hints(cls: type) -> dict:
    """A class's resolved type hints (once per class: every parsed key asks)."""
    return typing.get_type_hints(cls)


def check_seed(section: Any, name: str) -> None:
    if not 0 <= getattr(section, name) <= MAX_SEED:
        raise ValueError(f"{name} must be in [0, 2**32 - 1], got {getattr(section, name)}")


def check_choices(section: Any) -> None:
    for name, hint in hints(type(section)).items():
        if typing.get_origin(hint) is Literal and getattr(section, name) not in \
                typing.get_args(hint):
            raise ValueError(f"{name} must be one of {', '.join(typing.get_args(hint))}, got "
                             f"{getattr(section, name)!r}")


@dataclasses.dataclass(frozen=True)
class BaseConfig:
    """The frozen base policy and the demonstrations: given, or made and cached."""

    checkpoint: str = field(
        "", "ACT checkpoint (`reshil pretrain`); empty: collect base.n_demos demos and "
            "pretrain one (the act section), cached under base.cache")
    demos: str = field(
        "", "a demonstration dataset for the demo buffer (e.g. your own, `reshil demos "
            "record`), with base.checkpoint trained on it; empty: base.n_demos scripted "
            "demos, cached under base.cache")
    n_demos: int = field(20, "demonstrations for the base policy and the demo buffer",
                          "positive")
    cache: str = field("runs/base_policy", "cache folder for made base policies")
    iterations_per_demo: int = field(
        ITERATIONS_PER_DEMO,
        "ACT pretraining iterations per demonstration when one is made: the same number of "
        "passes over 20 or 100 demos (~170 epochs of batch-64 rows; a fixed 2000 left "
        "ACT-100 under-trained, docs/results.md)", "positive")
    pretrain_threads: int = field(
        1, "torch threads for pretraining a made base. The weights depend on it (matmul "
           "rounding): a cached base made with another count is refused. One thread keeps "
           "pretraining at its pace when other processes share the cores "
           "(benchmarks/pretrain_load.py)", "positive")

    def __post_init__(self) -> None:
        check_fields(self)


@dataclasses.dataclass(frozen=True)
class ACTConfig:
    """ACT's size and pretraining (TorchRL's ``ACTModel`` and ``ACTLoss``).

    The defaults are a small ACT (0.95M parameters; ACTModel's own defaults have 10.6M):
    0.17 s per batch-64 pretraining iteration on one thread here (docs/results.md:
    Pretraining beside another process)."""

    chunk_size: int = field(16, "actions per prediction (2.3 s at 7 Hz)", "positive")
    hidden_dim: int = field(128, "transformer width", "positive")
    num_encoder_layers: int = field(2, "transformer encoder layers", "positive")
    num_decoder_layers: int = field(2, "transformer decoder layers", "positive")
    nheads: int = field(8, "attention heads (hidden_dim must divide by it)", "positive")
    latent_dim: int = field(32, "size of the CVAE's style latent", "positive")
    dropout: float = field(0.1, "dropout in the transformer", "unit")
    kl_weight: float = field(10.0, "weight of the KL term (ACT's value)", "non_negative")
    lr: float = field(1e-4, "AdamW learning rate", "positive")
    weight_decay: float = field(1e-4, "AdamW weight decay", "non_negative")
    batch_size: int = field(64, "rows per pretraining iteration", "positive")
    iterations: int = field(2000, "pretraining iterations", "positive",
                             derived="base.n_demos x base.iterations_per_demo")
    temporal_ensemble_k: float = field(
        0.01, "ACT's temporal ensembling: weights exp(-k i), oldest prediction first",
        "non_negative")
    seed: int = field(0, "seeds the initial weights and the batches", derived="seed")

    def __post_init__(self) -> None:
        check_fields(self)
        if self.hidden_dim % self.nheads:
            raise ValueError(f"hidden_dim ({self.hidden_dim}) must be divisible by nheads "
                             f"({self.nheads})")


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    """The residual actor's and the critics' networks."""

    hidden_sizes: tuple[int, ...] = field(
        (256, 256), "hidden layers of the residual actor and of each critic (open in the "
                    "paper; TD3's sizes)")
    residual_scale: float = field(
        1.0, "a_res = scale * tanh(.): the residual's bound in normalised action units "
             "(open in the paper; 1.0 lets a correction reach any action from a centred "
             "base)", "positive")
    zero_init: bool = field(True, "zero-initialise the residual's output layer")
    critic_layer_norm: bool = field(
        True, "LayerNorm in the critics (RLPD-style; open in the paper: without it the "
              "critic loss grew again after 4 minutes in our runs, see docs/notes.md)")

    def __post_init__(self) -> None:
        check_fields(self)
        if not self.hidden_sizes or min(self.hidden_sizes) < 1:
            raise ValueError(f"hidden_sizes must be positive widths, got {self.hidden_sizes!r}")
        if max(self.hidden_sizes) > MAX_WIDTH:
            raise ValueError(f"hidden_sizes must be at most {MAX_WIDTH} wide, got "
                             f"{self.hidden_sizes!r}")


@dataclasses.dataclass(frozen=True)
class LearnerConfig:
    """The updates, TD3's and SAC's alike (``reshil.learners``): optimisers, targets, how
    many and from when."""

    gamma: float = field(0.97, "discount", "unit")
    tau: float = field(0.005, "Polyak coefficient of the target networks", "unit")
    actor_lr: float = field(3e-4, "actor learning rate (Adam)", "positive")
    critic_lr: float = field(3e-4, "critic learning rate (Adam)", "positive")
    fused_adam: bool = field(
        True, "Adam as torch's fused kernel: the same update as the per-tensor loop (false), "
              "rounded differently, and 1.12x the updates/s (benchmarks/update_speed.py)")
    policy_delay: int = field(2, "critic steps per actor step and target update", "positive")
    grad_clip_actor: float = field(1.0, "gradient-norm clip of the actor", "positive")
    grad_clip_critic: float = field(10.0, "gradient-norm clip of the critics", "positive")
    utd_ratio: float = field(
        4.0, "updates per collected transition, the same for every method (open in the "
             "paper, whose learner runs in parallel; at 1 the TD3 term drove the residual "
             "to its bound and success to 0% in our runs, see docs/notes.md)", "non_negative")
    learning_starts: int = field(
        256, "online transitions before the first update (the demo buffer is full from the "
             "start; this gives the critic some on-policy data first)", "non_negative")
    critic_warmup_updates: int = field(
        0, "critic-only updates before the first actor step (open in the paper; ResFiT "
           "warms its critic up first)", "non_negative")

    def __post_init__(self) -> None:
        check_fields(self)


@dataclasses.dataclass(frozen=True)
class TD3Config:
    """TD3 + BC's own terms (``reshil.loss.TD3BCResidualLoss``; the field names are its
    arguments)."""

    policy_noise: float = field(0.2, "target policy smoothing noise (std)", "non_negative")
    noise_clip: float = field(0.5, "target policy smoothing noise clip", "non_negative")
    lambda_res: float = field(0.005, "weight of the residual penalty ||a_res||^2",
                               "non_negative")
    lambda_bc: float = field(0.4, "weight of the BC term on human corrections (0: no BC)",
                              "non_negative")

    def __post_init__(self) -> None:
        check_fields(self)


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """SAC's own terms (the hil_serl recipe; HIL-SERL's values)."""

    alpha_init: float = field(0.01, "initial temperature", "positive")
    target_entropy_per_dim: float = field(
        -0.5, "target entropy per action dimension (-3 for the 6-D action)")
    backup_entropy: bool = field(False, "include the entropy term in the TD target "
                                         "(HIL-SERL: no)")

    def __post_init__(self) -> None:
        check_fields(self)


@dataclasses.dataclass(frozen=True)
class ReplayConfig:
    """The paired replay buffers (``reshil.buffers.PairedReplayBuffer``) and the stored
    returns."""

    capacity: int = field(200_000, "rows each replay buffer holds (preallocated in memory "
                                    "on first write)", "positive")
    batch_size: int = field(64, "rows of an update's batch", "positive")
    demo_fraction: float = field(0.5, "share of every batch drawn from the demo buffer")
    n_step: int = field(1, "n-step returns in the critic target (1: TD(0); ResFiT: 3)",
                         "positive")

    def __post_init__(self) -> None:
        check_fields(self)
        if self.capacity > MAX_BUFFER_CAPACITY:
            raise ValueError(f"capacity must be <= {MAX_BUFFER_CAPACITY:,}, got "
                             f"{self.capacity:,}")
        if not 0 < self.demo_fraction < 1:
            raise ValueError(f"demo_fraction must be in (0, 1), got {self.demo_fraction!r}")
        if self.batch_size * self.demo_fraction != int(self.batch_size * self.demo_fraction):
            raise ValueError(f"batch_size * demo_fraction must be whole, got "
                             f"{self.batch_size} * {self.demo_fraction}")


@dataclasses.dataclass(frozen=True)
class ShapingConfig:
    """The intervention-aware reward shaping (``reshil.shaping``); the paper's appendix
    values by default.

        >>> ShapingConfig(penalised_onsets=3).lambda_int
        0.05
    """

    lambda_int: float = field(0.05, "penalty scale before an intervention onset, relative "
                                     "to the +10 / -2 sparse reward (0: no shaping)",
                               "non_negative")
    rho: float = field(0.6, "decay of the penalty per step back from the onset")
    penalised_steps: int = field(3, "I: autonomous steps penalised before each onset",
                                  "non_negative")
    penalised_onsets: int = field(2, "K: onsets penalised per episode", "non_negative")

    def __post_init__(self) -> None:
        check_fields(self)
        if not 0 < self.rho <= 1:
            raise ValueError(f"rho must be in (0, 1], got {self.rho!r}")


@dataclasses.dataclass(frozen=True)
class CollectionConfig:
    """How transitions are collected: exploration, batches, the actor process, pacing."""

    exploration_noise: float = field(
        0.05, "std of the Gaussian noise on the residual while collecting, in normalised "
              "action units (0.05 = 0.5 mm per step, the hole's clearance per side; open "
              "in the paper)", "non_negative")
    frames_per_batch: int = field(10, "transitions collected between update phases",
                                   "positive")
    learner_mode: Literal["auto", "sync", "async"] = field(
        "auto", "sync: collect a batch, then update; async: an actor process collects "
                "while the learner updates continuously (at most learner.utd_ratio updates "
                "per transition received); auto: async when a person is in the loop")
    weight_sync_every: int = field(
        20, "async: learner updates between weight syncs to the actor process", "positive")
    realtime: Literal["auto", "on", "off"] = field(
        "auto", "step the collection env at 7 Hz of wall-clock time; auto: on when a person "
                "is in the loop")

    def __post_init__(self) -> None:
        check_fields(self)
        check_choices(self)


@dataclasses.dataclass(frozen=True)
class EvaluationConfig:
    """The evaluation protocol: fixed configurations on a schedule of simulated time."""

    every_minutes: float = field(
        2.0, "evaluate (and checkpoint) every this many simulated minutes", "positive")
    episodes: int = field(50, "fixed evaluation configurations (the paper: 50)", "positive")
    seed: int = field(0, "fixes the evaluation configurations: the same for every method "
                          "and repetition")
    batch: int = field(
        10, "evaluation episodes run side by side, as sub-envs of one TorchRL SerialEnv, so "
            "the base and the actor see them as one batch (1.57x faster than 1, one after "
            "another, on the ACT-20 base's evaluation; docs/results.md: Speed)", "positive")
    videos: int = field(
        2, "at the end of a run, this many of its evaluation episodes filmed into "
           "RUN_DIR/videos (MP4, the task's cameras side by side; 0: none; reshil's tasks)",
        "non_negative")

    def __post_init__(self) -> None:
        check_fields(self)
        check_seed(self, "seed")


@dataclasses.dataclass(frozen=True)
class EncoderConfig:
    """The frozen visual encoder of ``obs=pixels`` (``reshil.encoder``): a ResNet state
    dict of your own, or the project's default ResNet-10, pretrained once without labels
    on renders of the tasks' scenes and cached (``reshil.encoder.pretrain_contrastive``)."""

    weights: str = field(
        "", "a ResNet-10/18/34 state dict (torchvision's or timm's layout, .pth or "
            ".safetensors; e.g. ImageNet weights); empty: the default encoder, pretrained "
            "once under encoder.cache")
    cache: str = field("runs/encoder", "cache folder of the default encoder")
    episodes_per_task: int = field(
        40, "default encoder: demonstration episodes rendered per task (their "
            "configurations, never the evaluation ones)", "positive")
    snapshots: int = field(6, "default encoder: moments of each episode rendered, from "
                              "every camera", "positive")
    iterations: int = field(600, "default encoder: contrastive pretraining iterations",
                            "positive")
    batch_size: int = field(64, "default encoder: image pairs per iteration", "positive")
    lr: float = field(1e-3, "default encoder: AdamW learning rate", "positive")
    temperature: float = field(0.1, "default encoder: the contrastive loss's temperature",
                               "positive")
    threads: int = field(2, "default encoder: torch threads while pretraining (the "
                            "weights depend on it: part of the cache key)", "positive")
    seed: int = field(0, "default encoder: seeds the renders, the weights and the batches")

    def __post_init__(self) -> None:
        check_fields(self)
        check_seed(self, "seed")
        if self.batch_size < 2:
            raise ValueError(f"batch_size must be >= 2 (a contrastive batch needs "
                             f"negatives), got {self.batch_size}")


# What sections a TrainConfig has, in the order --help shows them.


__all__ = ["ACTConfig", "BaseConfig", "CollectionConfig", "EncoderConfig", "EvaluationConfig", "LearnerConfig",
           "NetworkConfig", "ReplayConfig", "SACConfig", "ShapingConfig", "TD3Config",
           "check_choices", "check_fields", "check_seed", "field", "hints",
           "scaled_iterations"]
