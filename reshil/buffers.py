"""Paired replay buffers: ``online`` (every transition) and ``demo`` (the demonstrations
and every intervention transition), sampled in exact halves."""

from __future__ import annotations

import pathlib
from typing import Callable

import torch
from tensordict import TensorDictBase
from torchrl.data import LazyTensorStorage, ReplayBuffer, Storage
from torchrl.envs import Compose, Transform

from reshil import files, keys, storing


TRANSFORM_FILE = "transform.pt"


def _buffer(storage: Storage) -> ReplayBuffer:
    return ReplayBuffer(storage=storage, batch_size=None)


class _OnSample(Transform):
    """A plain callable as a buffer transform: applied to sampled batches only (TorchRL
    wraps one the same way)."""

    def __init__(self, function: Callable[[TensorDictBase], TensorDictBase]) -> None:
        super().__init__()
        self.function = function

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.function(tensordict)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict


def _as_transform(transform) -> Compose:
    """What a TorchRL ``ReplayBuffer`` makes of its ``transform`` argument: a ``Compose``
    (empty for None), a plain callable applied on sampling."""
    if transform is None:
        transform = Compose()
    elif not isinstance(transform, Compose):
        if not isinstance(transform, Transform):
            if not callable(transform):
                raise TypeError(f"transform must be a TorchRL Transform or a callable, got "
                                f"{type(transform).__name__}")
            transform = _OnSample(transform)
        transform = Compose(transform)
    transform.eval()
    return transform


class PairedReplayBuffer:
    """Two TorchRL replay buffers sampled ``demo_fraction`` / rest in every batch, with the
    interface of a TorchRL replay buffer: ``len``, ``extend``, ``sample``, ``transform``,
    any TorchRL tensor storage, ``state_dict`` / ``load_state_dict`` and ``dumps`` /
    ``loads``.

    ``ReplayBufferEnsemble`` splits exactly only with ``sample_from_all`` and then returns
    a ``[2, B/2]`` layout; with weights the split is right only on average. Two samples
    and a ``torch.cat`` give the exact split, flat, with an ``is_demo`` flag.

    Args:
      capacity: rows each buffer holds (the oldest are overwritten beyond it).
      demo_fraction: share of every batch drawn from the demo buffer (the paper: 0.5).
      intervention_key: the flag of the rows that go to the demo buffer too.
      storage: makes each buffer's TorchRL storage from ``capacity`` (default:
        ``LazyTensorStorage``; e.g. ``LazyMemmapStorage`` keeps the rows on disk).
      transform: a TorchRL transform, as a ``ReplayBuffer``'s: its inverse runs on every
        ``extend`` before the rows are split (e.g. ``reshil.storing.on_extend(StoredLayout(),
        InterventionRewardTransform(...))``: collected batches in, stored rows out), its
        forward on every sampled batch (after ``is_demo`` is set). A plain callable is
        applied to sampled batches only, as TorchRL does. Transforms that hold rows back
        (``reshil.storing.StreamTransform``) release them with ``flush()``, and their held
        rows are part of ``state_dict`` and ``dumps``.
      batch_size: the default of ``sample()``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> buffers = PairedReplayBuffer(capacity=100)
        >>> rows = TensorDict(observation=torch.randn(10, 3),
        ...                   intervention=torch.arange(10).unsqueeze(-1) < 4, batch_size=[10])
        >>> buffers.extend(rows)        # 10 rows online, the 4 human rows also in demo
        >>> len(buffers.online), len(buffers.demo), len(buffers)
        (10, 4, 14)
        >>> buffers.sample(8)["is_demo"].sum().item()
        4
    """

    def __init__(self, capacity: int = 200_000, *, demo_fraction: float = 0.5,
                 intervention_key=keys.INTERVENTION,
                 storage: Callable[[int], Storage] = LazyTensorStorage,
                 transform: Callable[[TensorDictBase], TensorDictBase] | None = None,
                 batch_size: int | None = None) -> None:
        if not 0 < demo_fraction < 1:
            raise ValueError(f"demo_fraction must be in (0, 1), got {demo_fraction}")
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self.demo_fraction = demo_fraction
        self.intervention_key = intervention_key
        self.transform = _as_transform(transform)
        self.batch_size = batch_size
        self._storage = storage
        self.online = _buffer(storage(capacity))
        self.demo = _buffer(storage(capacity))

    def __len__(self) -> int:
        """Rows held in both buffers (a human row counts in each)."""
        return len(self.online) + len(self.demo)

    def extend(self, transitions: TensorDictBase) -> None:
        """Adds collected transitions, through the transform's inverse: all to ``online``,
        the human ones to ``demo`` too. An empty batch adds nothing. Rows are stored
        detached: a buffer holds data, not autograd graphs."""
        if len(self.transform):
            transitions = self.transform.inv(transitions)
        self._store(transitions)

    def flush(self) -> None:
        """The stream has ended: stores what the transform's stages hold back (each
        stage's rows passed through the stages after it)."""
        self._store(storing.flush(self.transform))

    def _store(self, transitions: TensorDictBase | None) -> None:
        if transitions is None:
            return
        transitions = transitions.detach().reshape(-1)
        if transitions.shape[0] == 0:
            return
        self.online.extend(transitions)
        human = transitions.get(self.intervention_key).reshape(-1).bool()
        if human.any():
            self.demo.extend(transitions[human])

    def extend_demos(self, demonstrations: TensorDictBase) -> None:
        """Adds the initial demonstrations (``demo`` only)."""
        self.demo.extend(demonstrations.detach().reshape(-1))

    def split(self, batch_size: int) -> tuple[int, int]:
        """(rows from demo, rows from online) in a batch of ``batch_size``."""
        demo_rows = batch_size * self.demo_fraction
        if demo_rows != int(demo_rows):
            raise ValueError(
                f"batch_size * demo_fraction must be a whole number, got {batch_size} * "
                f"{self.demo_fraction}")
        return int(demo_rows), batch_size - int(demo_rows)

    def sample(self, batch_size: int | None = None) -> TensorDictBase:
        """A flat batch with exactly ``batch_size * demo_fraction`` demo rows first, then
        online rows, and the per-row flag ``is_demo`` (``batch_size``: the constructor's
        when omitted)."""
        batch_size = self.batch_size if batch_size is None else batch_size
        if batch_size is None:
            raise ValueError("give sample() a batch_size, or the buffer one when it is made")
        demo_rows, online_rows = self.split(batch_size)
        if len(self.demo) == 0 or len(self.online) == 0:
            raise RuntimeError(
                f"both buffers need data before sampling: demo has {len(self.demo)} rows, "
                f"online has {len(self.online)}")
        demo = self.demo.sample(demo_rows)
        online = self.online.sample(online_rows)
        demo.set(keys.IS_DEMO, torch.ones(demo_rows, 1, dtype=torch.bool))
        online.set(keys.IS_DEMO, torch.zeros(online_rows, 1, dtype=torch.bool))
        batch = torch.cat([demo, online])
        return self.transform(batch) if len(self.transform) else batch

    def state_dict(self) -> dict:
        """Both buffers' filled rows (nested dicts of tensors) and writer states, and the
        transform's state (the rows its stages hold back): what ``load_state_dict`` takes
        back, and what ``torch.save`` writes and ``torch.load(..., weights_only=True)``
        reads."""
        state = {name: {**(storing.rows_to_state(buffer.storage[:len(buffer)]) if len(buffer)
                           else {"size": 0, "rows": {}}),
                        "writer": buffer.writer.state_dict()}
                 for name, buffer in (("online", self.online), ("demo", self.demo))}
        return {**state, "transform": self.transform.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        loaded = {}
        for name in ("online", "demo"):
            part = state[name]
            buffer = _buffer(self._storage(self.capacity))
            rows = storing.rows_from_state(part)
            if rows is not None:
                buffer.extend(rows)
            buffer.writer.load_state_dict(part["writer"])
            loaded[name] = buffer
        self.transform.load_state_dict(state.get("transform", {}))
        self.online, self.demo = loaded["online"], loaded["demo"]

    def dumps(self, path: str | pathlib.Path) -> None:
        """Writes the rows both buffers hold (and each writer's cursor) under ``path``, and
        the transform's state (``transform.pt``, when it has one).

        TorchRL's ``ReplayBuffer.dumps`` memory-maps the whole preallocated capacity (and
        refuses an empty storage); this writes only the filled rows, as TensorDict memory
        maps with their manifests (``reshil.files``), so a checkpoint costs what the data
        costs and a truncated one is refused when read.
        """
        path = pathlib.Path(path)
        for name, buffer in (("online", self.online), ("demo", self.demo)):
            folder = path / name
            folder.mkdir(parents=True, exist_ok=True)
            rows = len(buffer)
            if rows:
                files.save_memmap(buffer.storage[:rows], folder / "rows")
            # a round-robin writer's state is its cursor and write count (plain integers)
            writer = {key: value for key, value in buffer.writer.state_dict().items()
                      if isinstance(value, int)}
            files.atomic_write_json(folder / "buffer.json", {"rows": rows, "writer": writer})
        transform = self.transform.state_dict()
        if transform:
            files.atomic_torch_save(transform, path / TRANSFORM_FILE)

    def loads(self, path: str | pathlib.Path) -> None:
        """Reads both buffers back from ``dumps(path)``, replacing what they held; a
        missing, truncated or inconsistent file is a one-line error naming it."""
        path = pathlib.Path(path)
        capacity = self.capacity
        loaded = {}
        for name in ("online", "demo"):
            folder = path / name
            info = files.read_json(folder / "buffer.json", what=f"the {name} buffer's size")
            if isinstance(info, dict) and "cursor" in info:  # written before the writer state
                info = {"rows": info["rows"], "writer": {"_cursor": info["cursor"],
                                                         "_write_count": info["rows"]}}
            writer = info.get("writer") if isinstance(info, dict) else None
            if not isinstance(writer, dict) or not all(
                    isinstance(value, int) and not isinstance(value, bool)
                    for value in (info.get("rows"), writer.get("_cursor"))):
                raise files.DataFileError(f"{folder / 'buffer.json'} must hold integer rows "
                                          "and a writer state")
            rows, cursor = info["rows"], writer["_cursor"]
            # a round-robin writer's cursor is the row count until the buffer is full
            if not ((0 <= rows < capacity and cursor == rows)
                    or (rows == capacity and 0 <= cursor < capacity)):
                raise files.DataFileError(f"{folder / 'buffer.json'}: rows {rows} and cursor "
                                          f"{cursor} do not fit a buffer of {capacity}")
            buffer = _buffer(self._storage(capacity))
            if rows:
                data = files.load_memmap(folder / "rows", what=f"the {name} replay buffer")
                if data.batch_dims != 1 or data.shape[0] != rows:
                    raise files.DataFileError(f"{folder / 'rows'} holds {tuple(data.shape)} "
                                              f"rows, {folder / 'buffer.json'} says {rows}")
                buffer.extend(data)
            elif (folder / "rows").exists():
                raise files.DataFileError(f"{folder / 'buffer.json'} says 0 rows, but "
                                          f"{folder / 'rows'} exists")
            buffer.writer.load_state_dict(writer)
            loaded[name] = buffer
        online, demo = (loaded[name] for name in ("online", "demo"))
        if len(online) and len(demo) and \
                set(online[:1].keys(True, True)) != set(demo[:1].keys(True, True)):
            raise files.DataFileError(f"{path}: the online and demo buffers hold different "
                                      "keys")
        self._load_transform_state(path / TRANSFORM_FILE)
        self.online, self.demo = online, demo

    def _load_transform_state(self, file: pathlib.Path) -> None:
        expected = self.transform.state_dict()
        if not expected and not file.exists():
            return  # a transform without state, as written
        if not file.is_file():
            raise files.DataFileError(f"{file} is missing: the buffer's transform holds rows "
                                      "back, and their state was not written")
        state = files.load_weights(file, what="replay-buffer transform state")
        if not isinstance(state, dict) or set(state) != set(expected):
            raise files.DataFileError(f"{file} holds the state of other transforms (keys "
                                      f"{sorted(state) if isinstance(state, dict) else '?'}, "
                                      f"this buffer's {sorted(expected)})")
        try:
            self.transform.load_state_dict(state)
        except (KeyError, TypeError, ValueError, RuntimeError) as error:
            raise files.DataFileError(f"{file}: not a state of this buffer's transform "
                                      f"({str(error).splitlines()[0][:160]})") from None


def label_demonstrations(demonstrations: TensorDictBase, base_policy, *,
                         observation_key=keys.OBSERVATION) -> TensorDictBase:
    """Adds ``action_base`` (root and next) by running ``base_policy`` over each demo
    episode in order, resetting it at each episode start, as the residual transform does
    online. ``demonstrations`` is ``[N]`` in time order with ``("next", "done")``.

    Demonstrated actions become ``action_human`` too, flagged as ``intervention``: they are
    the human rows of the BC term.
    """
    demos = demonstrations.clone(False).reshape(-1)
    done = demos.get(("next", keys.DONE)).reshape(-1).bool()
    base, next_base = [], []
    with torch.no_grad():
        start = 0
        for end in (torch.nonzero(done).reshape(-1) + 1).tolist() + [len(demos)]:
            if end <= start:
                continue
            episode = demos[start:end]
            if hasattr(base_policy, "reset"):
                base_policy.reset()
            for t in range(len(episode)):
                row = episode[t:t + 1].select(observation_key)
                base.append(base_policy(row).get(keys.ACTION_BASE))
            last = episode[-1:].get("next").select(observation_key)
            final = base_policy(last).get(keys.ACTION_BASE)
            next_base.extend(base[start + 1:end] + [final])
            start = end
    demos.set(keys.ACTION_BASE, torch.cat(base))
    demos.set(("next", keys.ACTION_BASE), torch.cat(next_base))
    demos.set(keys.ACTION_HUMAN, demos.get(keys.ACTION))
    demos.set(keys.INTERVENTION, torch.ones(len(demos), 1, dtype=torch.bool))
    return demos
