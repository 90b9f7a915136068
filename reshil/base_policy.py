"""The frozen base policy: TorchRL's ACT (``ACTModel`` + ``ACTLoss``) pretrained from
demonstrations, executed with action chunks and temporal ensembling.

    ckpt = pretrain(data, metadata, ACTConfig())          # or: reshil pretrain ...
    save_checkpoint("act.pt", ckpt)
    policy = FrozenACTPolicy(load_checkpoint("act.pt"), num_envs=1)
    td = policy(TensorDict(observation=obs, env_index=torch.tensor(0)))  # -> action_base

The checkpoint holds only tensors and plain values, so it loads with
``torch.load(..., weights_only=True)``.
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torchrl.modules.models import ACTModel
from torchrl.objectives import ACTLoss

import reshil
from reshil import files, keys
from reshil.settings import ACTConfig

CHECKPOINT_FORMAT = "reshil-act-1"
STD_FLOOR = 1e-3  # normalisation: features that barely vary in the demos stay finite


def chunk_targets(actions: torch.Tensor, episode: torch.Tensor, chunk: int) -> torch.Tensor:
    """``[N, chunk, A]``: for each step, its action and the ``chunk - 1`` after it in the same
    episode; past the episode's end the last action repeats (``ACTLoss`` has no pad mask)."""
    n = actions.shape[0]
    offsets = torch.arange(chunk)
    index = torch.arange(n).unsqueeze(-1) + offsets  # [N, chunk]
    last_of_episode = torch.zeros(n, dtype=torch.long)
    for value in episode.unique():
        rows = torch.nonzero(episode == value).reshape(-1)
        last_of_episode[rows] = rows.max()
    index = torch.minimum(index, last_of_episode.unsqueeze(-1))
    return actions[index]


def normalisation(observation: torch.Tensor, action: torch.Tensor) -> dict[str, torch.Tensor]:
    """Mean and std of observations and actions, std floored at ``STD_FLOOR``."""
    return {"observation_mean": observation.mean(0),
            "observation_std": observation.std(0).clamp_min(STD_FLOOR),
            "action_mean": action.mean(0), "action_std": action.std(0).clamp_min(STD_FLOOR)}


def temporal_ensemble(predictions: torch.Tensor, k: float) -> torch.Tensor:
    """ACT's temporal ensembling: ``predictions`` ``[m, A]`` are the actions predicted for the
    current step, oldest first; weights ``exp(-k i)``, normalised."""
    weights = torch.exp(-k * torch.arange(len(predictions), dtype=predictions.dtype))
    return (weights.unsqueeze(-1) * predictions).sum(0) / weights.sum()


def _model(config: ACTConfig, observation_dim: int, action_dim: int) -> ACTModel:
    return ACTModel(observation_dim, action_dim, config.chunk_size, hidden_dim=config.hidden_dim,
                    nheads=config.nheads, num_encoder_layers=config.num_encoder_layers,
                    num_decoder_layers=config.num_decoder_layers,
                    latent_dim=config.latent_dim, dropout=config.dropout)


SAVE_EVERY = 250  # pretraining iterations between two saves of its resumable state


def _pretraining_key(config: ACTConfig, observation: torch.Tensor, action: torch.Tensor,
                     episode: torch.Tensor) -> dict:
    """What a pretraining's weights depend on: a resumable state saved under another key
    would not continue the same pretraining."""
    import hashlib

    digest = hashlib.sha256()
    for tensor in (observation, action, episode):
        digest.update(tensor.contiguous().numpy().tobytes())
    return {"config": dataclasses.asdict(config), "data": digest.hexdigest(),
            "torch_threads": torch.get_num_threads(), "cpu": reshil.cpu_features(),
            "libraries": reshil.library_versions()}


def pretrain(data: TensorDictBase, metadata: dict, config: ACTConfig = ACTConfig(), *,
             progress: Callable[[int, float], None] | None = None,
             state_file: str | pathlib.Path | None = None,
             save_every: int = SAVE_EVERY) -> dict:
    """Trains ACT on a demonstration dataset (``reshil.demos``); returns the checkpoint.

    With ``state_file``, the pretraining's state (weights, AdamW's moments, both random
    generators, the iteration) is written there atomically every ``save_every`` iterations,
    and a pretraining that finds one continues from it: stopped and resumed, it gives the
    weights of one that ran through, to the bit (``tests/test_base_policy.py``). A state
    from another pretraining (other settings, data, thread count, instruction sets or
    libraries) is a one-line error. The caller removes the file once it has saved the
    checkpoint (``pretrain_to`` does both). ``progress(iteration, loss)`` is called after
    each iteration run here."""
    if save_every < 1:
        raise ValueError(f"save_every must be >= 1, got {save_every}")
    torch.manual_seed(config.seed)
    observation = data[keys.OBSERVATION].float()
    action = data[keys.ACTION].float()
    episode = data["episode"].reshape(-1)
    stats = normalisation(observation, action)
    key = None if state_file is None else _pretraining_key(config, observation, action, episode)
    observation = (observation - stats["observation_mean"]) / stats["observation_std"]
    chunks = chunk_targets((action - stats["action_mean"]) / stats["action_std"],
                           episode, config.chunk_size)
    model = _model(config, observation.shape[-1], action.shape[-1])
    actor = TensorDictModule(model, in_keys=[keys.OBSERVATION, "action_chunk"],
                             out_keys=["action_pred", "mu", "log_var"])
    loss = ACTLoss(actor, kl_weight=config.kl_weight)
    loss.set_keys(action_chunk="action_chunk")  # its default is ("vla_action", "chunk")
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr,
                                  weight_decay=config.weight_decay)
    generator = torch.Generator().manual_seed(config.seed)
    start = 0
    if state_file is not None and pathlib.Path(state_file).is_file():
        saved = files.load_weights(state_file, what="ACT pretraining state")
        if not isinstance(saved, dict) or saved.get("key") != key:
            raise ValueError(f"{state_file} holds the state of another pretraining (other "
                             "settings, demonstrations, thread count, instruction sets or "
                             "libraries); remove it to pretrain from the start")
        model.load_state_dict(saved["model"])
        optimizer.load_state_dict(saved["optimizer"])
        generator.set_state(saved["generator"])
        torch.set_rng_state(saved["global_generator"])
        start = int(saved["iteration"])
    model.train()
    for iteration in range(start, config.iterations):
        rows = torch.randint(len(observation), (config.batch_size,), generator=generator)
        terms = loss(TensorDict({keys.OBSERVATION: observation[rows],
                                 "action_chunk": chunks[rows]}, batch_size=[len(rows)]))
        optimizer.zero_grad()
        terms["loss_act"].backward()
        optimizer.step()
        if progress is not None:
            progress(iteration, float(terms["loss_act"].detach()))
        done = iteration + 1
        if state_file is not None and done % save_every == 0 and done < config.iterations:
            files.atomic_torch_save({
                "key": key, "iteration": done, "model": model.state_dict(),
                "optimizer": optimizer.state_dict(), "generator": generator.get_state(),
                "global_generator": torch.get_rng_state()}, state_file)
    return {"format": CHECKPOINT_FORMAT, "task": metadata["task"],
            "observation_keys": list(metadata["observation_keys"]),
            "observation_dim": int(observation.shape[-1]), "action_dim": int(action.shape[-1]),
            "demonstrations": int(metadata["episodes"]), "config": dataclasses.asdict(config),
            # what the observations are (state, or which encoder's pixel features)
            "observation": dict(metadata.get("observation", {"obs": "state"})),
            # the weights depend on the thread count and the CPU's instruction sets too
            # (matmul rounding): record them all
            "libraries": reshil.library_versions(), "torch_threads": torch.get_num_threads(),
            "cpu": reshil.cpu_features(),
            "stats": stats, "state_dict": model.state_dict()}


def save_checkpoint(path: str | pathlib.Path, checkpoint: dict) -> pathlib.Path:
    """Writes atomically: a crash mid-write never corrupts an existing checkpoint."""
    path = pathlib.Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"cannot write the checkpoint to {path}: it is a folder")
    path.parent.mkdir(parents=True, exist_ok=True)
    return files.atomic_torch_save(checkpoint, path)


def pretrain_to(path: str | pathlib.Path, data: TensorDictBase, metadata: dict,
                config: ACTConfig = ACTConfig(), *, state_file: str | pathlib.Path,
                progress: Callable[[int, float], None] | None = None) -> pathlib.Path:
    """``pretrain`` resumably from ``state_file``, then ``save_checkpoint`` at ``path``;
    the state goes only once the checkpoint is written, so a stop at any moment loses at
    most ``SAVE_EVERY`` iterations and the same call continues. Returns the path."""
    saved = save_checkpoint(path, pretrain(data, metadata, config, progress=progress,
                                           state_file=state_file))
    pathlib.Path(state_file).unlink(missing_ok=True)
    return saved


CHECKPOINT_KEYS = {"task": str, "observation_keys": list, "observation_dim": int,
                   "action_dim": int, "demonstrations": int, "config": dict, "stats": dict,
                   "state_dict": dict}


def load_checkpoint(path: str | pathlib.Path, *, task: str | None = None,
                    observation_dim: int | None = None) -> dict:
    """Loads with ``weights_only=True`` and checks it is a whole ACT checkpoint for
    ``task`` with ``observation_dim`` inputs (when given), whose weights fit its model."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    checkpoint = files.load_weights(path, what="ACT checkpoint")
    if not isinstance(checkpoint, dict) or checkpoint.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a reshil ACT checkpoint (format "
                         f"{CHECKPOINT_FORMAT!r})")
    for name, kind in CHECKPOINT_KEYS.items():
        if not isinstance(checkpoint.get(name), kind):
            raise ValueError(f"{path}: {name!r} is missing or not a {kind.__name__}")
    if task is not None and checkpoint["task"] != task:
        raise ValueError(f"{path} was trained on {checkpoint['task']!r}, not {task!r}")
    if observation_dim is not None and checkpoint["observation_dim"] != observation_dim:
        raise ValueError(f"{path} expects observations of size "
                         f"{checkpoint['observation_dim']}, the env gives {observation_dim}")
    try:
        config = ACTConfig(**checkpoint["config"])
    except TypeError as error:
        raise ValueError(f"{path}: its ACT config does not fit this reshil: {error}") from None
    model = _model(config, checkpoint["observation_dim"], checkpoint["action_dim"])
    check_state_dict(model, checkpoint["state_dict"], path)
    sizes = {"observation": checkpoint["observation_dim"], "action": checkpoint["action_dim"]}
    for what, size in sizes.items():
        for stat in ("mean", "std"):
            value = checkpoint["stats"].get(f"{what}_{stat}")
            if not isinstance(value, torch.Tensor) or tuple(value.shape) != (size,) or \
                    not torch.isfinite(value).all() or (stat == "std" and (value <= 0).any()):
                raise ValueError(f"{path}: its normalisation {what}_{stat} must be {size} "
                                 "finite values (std > 0)")
    return checkpoint


def check_state_dict(model: torch.nn.Module, state_dict: dict, path) -> None:
    """One line on the first weight of ``state_dict`` that ``model`` cannot take (a missing
    or extra name, a wrong shape): ``load_state_dict`` prints one line per tensor."""
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state_dict))
    extra = sorted(set(state_dict) - set(expected))
    if missing or extra:
        raise ValueError(f"{path}: its weights do not fit the model ({len(missing)} missing, "
                         f"{len(extra)} unexpected; first: "
                         f"{(missing or extra)[0]!r})")
    for name, tensor in state_dict.items():
        if not isinstance(tensor, torch.Tensor) or tensor.shape != expected[name].shape:
            shape = tuple(tensor.shape) if isinstance(tensor, torch.Tensor) else type(tensor)
            raise ValueError(f"{path}: weight {name!r} has shape {shape}, the model needs "
                             f"{tuple(expected[name].shape)}")
        if tensor.is_floating_point() and not torch.isfinite(tensor).all():
            raise ValueError(f"{path}: weight {name!r} holds NaN or inf")


class FrozenACTPolicy(TensorDictModuleBase):
    """ACT as a frozen base policy: reads ``observation`` (and ``env_index``), writes
    ``action_base``.

    Every step it predicts a chunk for each row and temporally ensembles all the chunks
    still covering the current step (ACT's scheme, weights ``exp(-k i)`` oldest first).
    State is kept per sub-env (``num_envs``, rows located by ``env_index``) and cleared by
    ``reset(mask)`` for the sub-envs in ``mask`` only. Eval mode, no parameter requires
    grad.
    """

    def __init__(self, checkpoint: dict, *, num_envs: int = 1,
                 temporal_ensemble_k: float | None = None) -> None:
        super().__init__()
        self.config = ACTConfig(**checkpoint["config"])
        self.k = self.config.temporal_ensemble_k if temporal_ensemble_k is None \
            else temporal_ensemble_k
        self.model = _model(self.config, checkpoint["observation_dim"], checkpoint["action_dim"])
        self.model.load_state_dict(checkpoint["state_dict"])
        self.model.eval()
        for parameter in self.model.parameters():
            parameter.requires_grad_(False)
        for name, value in checkpoint["stats"].items():
            self.register_buffer(name, value.clone())
        self.in_keys = [keys.OBSERVATION, keys.ENV_INDEX]
        self.out_keys = [keys.ACTION_BASE]
        self.num_envs = num_envs
        self._history: list[list[tuple[int, torch.Tensor]]] = [[] for _ in range(num_envs)]
        self._steps = [0] * num_envs

    def reset(self, mask: torch.Tensor | None = None) -> None:
        """Clears the chunk state of the sub-envs where ``mask`` is True (all if None)."""
        envs = range(self.num_envs) if mask is None else torch.nonzero(
            mask.reshape(-1)).reshape(-1).tolist()
        for env in envs:
            self._history[env] = []
            self._steps[env] = 0

    def train(self, mode: bool = True) -> FrozenACTPolicy:
        return super().train(False)  # frozen: dropout stays off whatever a caller asks

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        observation = tensordict.get(keys.OBSERVATION)
        rows = observation.reshape(-1, observation.shape[-1]).float()
        env_index = tensordict.get(keys.ENV_INDEX, None)
        envs = (torch.zeros(1, dtype=torch.long) if env_index is None
                else env_index.reshape(-1)).tolist()
        if len(envs) != rows.shape[0]:
            raise ValueError(f"{len(envs)} env_index values for {rows.shape[0]} observations")
        normalised = (rows - self.observation_mean) / self.observation_std
        chunks, _, _ = self.model(normalised)  # z = 0 at inference
        actions = []
        for row, env in enumerate(envs):
            if not 0 <= env < self.num_envs:
                raise ValueError(f"env_index {env} outside 0..{self.num_envs - 1}")
            t, history = self._steps[env], self._history[env]
            history.append((t, chunks[row]))
            history[:] = [(start, chunk) for start, chunk in history
                          if t - start < self.config.chunk_size]
            current = torch.stack([chunk[t - start] for start, chunk in history])
            actions.append(temporal_ensemble(current, self.k))
            self._steps[env] = t + 1
        action = torch.stack(actions) * self.action_std + self.action_mean
        tensordict.set(keys.ACTION_BASE,
                       action.reshape(*observation.shape[:-1], -1).to(observation.dtype))
        return tensordict


class ZeroBasePolicy(TensorDictModuleBase):
    """A base policy that always proposes 0: with it the residual is the whole action
    (``clip(0 + a_res)``), so full-policy methods (HIL-SERL) run through the same
    transforms, buffers and stored layout as the residual ones.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> ZeroBasePolicy(6)(TensorDict(observation=torch.randn(2, 5), batch_size=[2]))[
        ...     "action_base"].abs().sum().item()
        0.0
    """

    def __init__(self, action_dim: int, num_envs: int = 1) -> None:
        super().__init__()  # stateless: any batch; num_envs only matches FrozenACTPolicy's
        self.action_dim = action_dim
        self.in_keys = [keys.OBSERVATION]
        self.out_keys = [keys.ACTION_BASE]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        observation = tensordict.get(keys.OBSERVATION)
        tensordict.set(keys.ACTION_BASE, observation.new_zeros(
            *observation.shape[:-1], self.action_dim))
        return tensordict
