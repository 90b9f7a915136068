"""Paired replay buffers: ``online`` (every transition) and ``demo`` (the demonstrations
and every intervention transition), sampled in exact halves (SPEC section 4.4)."""

from __future__ import annotations

import pathlib

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage, ReplayBuffer

from reshil import files, keys


def _buffer(capacity: int) -> ReplayBuffer:
    return ReplayBuffer(storage=LazyTensorStorage(capacity), batch_size=None)


class PairedReplayBuffer:
    """Two TorchRL replay buffers sampled ``demo_fraction`` / rest in every batch.

    ``ReplayBufferEnsemble`` splits exactly only with ``sample_from_all`` and then returns
    a ``[2, B/2]`` layout; with weights the split is right only on average (NOTES.md). Two
    samples and a ``torch.cat`` give the exact split, flat, with an ``is_demo`` flag.

    Args:
      capacity: rows each buffer holds (the oldest are overwritten beyond it).
      demo_fraction: share of every batch drawn from the demo buffer (the paper: 0.5).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> buffers = PairedReplayBuffer(capacity=100)
        >>> rows = TensorDict(observation=torch.randn(10, 3),
        ...                   intervention=torch.arange(10).unsqueeze(-1) < 4, batch_size=[10])
        >>> buffers.extend(rows)        # 10 rows online, the 4 human rows also in demo
        >>> len(buffers.online), len(buffers.demo)
        (10, 4)
        >>> buffers.sample(8)["is_demo"].sum().item()
        4
    """

    def __init__(self, capacity: int = 200_000, *, demo_fraction: float = 0.5,
                 intervention_key=keys.INTERVENTION) -> None:
        if not 0 < demo_fraction < 1:
            raise ValueError(f"demo_fraction must be in (0, 1), got {demo_fraction}")
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.demo_fraction = demo_fraction
        self.intervention_key = intervention_key
        self.online = _buffer(capacity)
        self.demo = _buffer(capacity)

    def extend(self, transitions: TensorDictBase) -> None:
        """Adds collected transitions: all to ``online``, the human ones to ``demo`` too.
        An empty batch adds nothing. Rows are stored detached: a buffer holds data, not
        autograd graphs."""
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

    def sample(self, batch_size: int) -> TensorDictBase:
        """A flat batch with exactly ``batch_size * demo_fraction`` demo rows first, then
        online rows, and the per-row flag ``is_demo``."""
        demo_rows, online_rows = self.split(batch_size)
        if len(self.demo) == 0 or len(self.online) == 0:
            raise RuntimeError(
                f"both buffers need data before sampling: demo has {len(self.demo)} rows, "
                f"online has {len(self.online)}")
        demo = self.demo.sample(demo_rows)
        online = self.online.sample(online_rows)
        demo.set(keys.IS_DEMO, torch.ones(demo_rows, 1, dtype=torch.bool))
        online.set(keys.IS_DEMO, torch.zeros(online_rows, 1, dtype=torch.bool))
        return torch.cat([demo, online])

    def dumps(self, path: str | pathlib.Path) -> None:
        """Writes the rows both buffers hold (and each writer's cursor) under ``path``.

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
            cursor = int(getattr(buffer.writer, "_cursor", rows))
            files.atomic_write_json(folder / "buffer.json", {"rows": rows, "cursor": cursor})

    def loads(self, path: str | pathlib.Path) -> None:
        """Reads both buffers back from ``dumps(path)``, replacing what they held; a
        missing, truncated or inconsistent file is a one-line error naming it."""
        path = pathlib.Path(path)
        capacity = self.online.storage.max_size
        loaded = {}
        for name in ("online", "demo"):
            folder = path / name
            info = files.read_json(folder / "buffer.json", what=f"the {name} buffer's size")
            if not isinstance(info, dict) or not all(
                    isinstance(info.get(k), int) and not isinstance(info.get(k), bool)
                    for k in ("rows", "cursor")):
                raise files.DataFileError(f"{folder / 'buffer.json'} must hold integer rows "
                                          "and cursor")
            rows, cursor = info["rows"], info["cursor"]
            # a round-robin writer's cursor is the row count until the buffer is full
            if not ((0 <= rows < capacity and cursor == rows)
                    or (rows == capacity and 0 <= cursor < capacity)):
                raise files.DataFileError(f"{folder / 'buffer.json'}: rows {rows} and cursor "
                                          f"{cursor} do not fit a buffer of {capacity}")
            buffer = _buffer(capacity)
            if rows:
                data = files.load_memmap(folder / "rows", what=f"the {name} replay buffer")
                if data.batch_dims != 1 or data.shape[0] != rows:
                    raise files.DataFileError(f"{folder / 'rows'} holds {tuple(data.shape)} "
                                              f"rows, {folder / 'buffer.json'} says {rows}")
                buffer.extend(data)
                buffer.writer._cursor = cursor
            elif (folder / "rows").exists():
                raise files.DataFileError(f"{folder / 'buffer.json'} says 0 rows, but "
                                          f"{folder / 'rows'} exists")
            loaded[name] = buffer
        online, demo = (loaded[name] for name in ("online", "demo"))
        if len(online) and len(demo) and \
                set(online[:1].keys(True, True)) != set(demo[:1].keys(True, True)):
            raise files.DataFileError(f"{path}: the online and demo buffers hold different "
                                      "keys")
        self.online, self.demo = online, demo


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
