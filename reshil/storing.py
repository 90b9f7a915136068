"""From collected batches to stored rows: the stored layout, and what the replay-buffer
transforms that hold rows back across ``extend`` calls have in common.

A collected batch reaches the replay buffers through TorchRL replay-buffer transforms,
run on ``extend`` (their inverse) in this order::

    StoredLayout()                      # the stored layout (see ``reshil.keys``)
    InterventionRewardTransform(...)    # reward shaping, holds back I rows per env
    NStepTransform(n, gamma)            # n-step returns (optional), holds back n - 1 rows

``on_extend(*stages)`` makes the ``Compose`` that runs them in the order written (TorchRL
runs a ``Compose``'s inverses last to first); ``PairedReplayBuffer(transform=...)`` takes
it, as a TorchRL ``ReplayBuffer`` does.
"""

from __future__ import annotations

from typing import Iterator

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import Compose, Transform

from reshil import keys

# What both replay buffers hold (they must have the same keys to be sampled together).
STORED_KEYS = [
    keys.OBSERVATION, keys.ACTION, keys.ACTION_BASE, keys.ACTION_RESIDUAL, keys.ACTION_HUMAN,
    keys.INTERVENTION, keys.STEPS_TO_NEXT_OBS,
    ("next", keys.OBSERVATION), ("next", keys.ACTION_BASE), ("next", keys.REWARD),
    ("next", keys.REWARD_SHAPED), ("next", keys.DONE), ("next", keys.TERMINATED),
]


def format_transitions(batch: TensorDictBase) -> TensorDictBase:
    """Collected rows -> the stored layout (see ``reshil.keys``): ``action`` becomes the
    executed action, the policy's proposal moves to ``action_residual``, and the step's
    ``intervention``, ``action_human`` and ``residual_nan`` move to the root."""
    out = batch.clone(False)
    nxt = out.get("next")
    out.set(keys.ACTION_RESIDUAL, out.get(keys.ACTION))
    out.set(keys.ACTION, nxt.pop(keys.ACTION_EXECUTED))
    if keys.ACTION_EXECUTED in out.keys():  # the previous step's report, carried over
        del out[keys.ACTION_EXECUTED]
    for key in (keys.INTERVENTION, keys.ACTION_HUMAN, keys.RESIDUAL_NAN):
        if key in nxt.keys():
            out.set(key, nxt.pop(key))
    out.set(keys.STEPS_TO_NEXT_OBS, torch.ones(*out.shape, 1, dtype=torch.long))
    return out


class StoredLayout(Transform):
    """``format_transitions`` as a replay-buffer transform: on ``extend``, collected rows
    become the stored layout and keep only ``keys`` (default ``STORED_KEYS``), with
    ``("next", "reward_shaped")`` set to the task's reward for a later shaping stage to
    lower. Sampled rows pass as they are."""

    def __init__(self, keys_: list = STORED_KEYS) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self.stored_keys = list(keys_)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        rows = format_transitions(tensordict)
        rows.set(("next", keys.REWARD_SHAPED), rows.get(("next", keys.REWARD)).clone())
        missing = [key for key in self.stored_keys if key not in rows.keys(True)]
        if missing:
            raise KeyError(f"collected rows lack {missing[0]!r} of the stored layout (their "
                           f"keys: {sorted(map(str, rows.keys(True, True)))})")
        return rows.select(*self.stored_keys)


class StreamTransform(Transform):
    """Base of the replay-buffer transforms that hold rows back across ``extend`` calls,
    as TorchRL's ``MultiStepTransform`` does: ``release(rows)`` returns what is final and
    keeps the rest, ``release_all()`` what is held once the stream has ended. On top of
    that it gives:

    - ``flush()``: ``release_all()`` for a plain TorchRL buffer, ``buffer.extend(t.flush())``
      storing those rows as they are (the buffer hands them back to this transform);
    - the held rows in the module's ``state_dict`` (``get_extra_state``), so a TorchRL
      buffer's ``state_dict`` / ``dumps`` carries them, and ``torch.load(...,
      weights_only=True)`` reads them back;
    - sampled rows pass as they are.
    """

    def __init__(self) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self._released: TensorDictBase | None = None  # flushed, on its way to the buffer

    def release(self, rows: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError

    def release_all(self) -> TensorDictBase | None:
        raise NotImplementedError

    def get_state(self) -> dict:
        """The held rows and flags, as plain tensors, dicts and numbers."""
        raise NotImplementedError

    def set_state(self, state: dict) -> None:
        raise NotImplementedError

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase | None:
        released, self._released = self._released, None
        if released is not None and tensordict.shape == released.shape and \
                (tensordict.select(*released.keys(True, True)) == released).all():
            return tensordict  # flush()'s rows (the buffer passes a copy): stored as they are
        ready = self.release(tensordict)
        if ready.shape[0] or self._feeds_another_transform():
            return ready  # TorchRL's transforms take an empty batch
        return None  # a buffer's extend takes None for nothing, an empty batch it refuses

    def _feeds_another_transform(self) -> bool:
        container = self.__dict__.get("_container")
        container = container() if container is not None else None
        return isinstance(container, Compose) and container.transforms[0] is not self

    def flush(self) -> TensorDictBase | None:
        """What is held back, final as the stream ends there (None if nothing): call once
        the stream has ended and ``extend`` the buffer with it, which stores these rows as
        they are. (``PairedReplayBuffer.flush()`` does this for every stage.)"""
        self._released = self.release_all()
        return self._released

    def get_extra_state(self) -> dict:
        return self.get_state()

    def set_extra_state(self, state: dict) -> None:
        self._released = None
        self.set_state(state)


def rows_to_state(rows: TensorDictBase | None) -> dict | None:
    """Rows as nested dicts of plain tensors (what ``weights_only`` loading accepts; a
    memory-mapped tensor is a subclass it refuses); ``rows_from_state`` takes them back."""
    if rows is None:
        return None
    return {"size": int(rows.shape[0]),
            "rows": rows.apply(lambda tensor: tensor.clone().as_subclass(torch.Tensor)
                               ).to_dict() if rows.shape[0] else {}}


def rows_from_state(state: dict | None) -> TensorDictBase | None:
    if state is None:
        return None
    return TensorDict.from_dict(state["rows"], batch_size=[state["size"]],
                                auto_batch_size=False) if state["size"] else None


def on_extend(*stages: Transform) -> Compose:
    """The ``Compose`` whose inverses run ``stages`` in the order given (TorchRL runs a
    ``Compose``'s inverses last to first), for a buffer's ``transform``.

    Example:
        >>> from reshil.shaping import InterventionRewardTransform, ShapingConfig
        >>> pipeline = on_extend(StoredLayout(), InterventionRewardTransform(ShapingConfig()))
        >>> [type(stage).__name__ for stage in reversed(pipeline.transforms)]
        ['StoredLayout', 'InterventionRewardTransform']
    """
    return Compose(*reversed(stages))


def extend_order(transform: Transform) -> Iterator[Transform]:
    """The stages of ``transform`` in the order ``extend`` runs them (nested ``Compose``
    flattened)."""
    if isinstance(transform, Compose):
        for stage in reversed(transform.transforms):
            yield from extend_order(stage)
    else:
        yield transform


def flush(transform: Transform) -> TensorDictBase | None:
    """Ends the stream: what every ``StreamTransform`` in ``transform`` holds, passed
    through the stages after it, as one batch of final rows (None if nothing is held)."""
    pending: TensorDictBase | None = None
    for stage in extend_order(transform):
        parts = []
        if pending is not None:
            released = stage.inv(pending)
            if released is not None:
                parts.append(released)
        if isinstance(stage, StreamTransform):
            parts.append(stage.release_all())
        parts = [part for part in parts if part is not None and part.shape[0]]
        pending = torch.cat(parts) if parts else None
    return pending
