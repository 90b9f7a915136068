"""n-step returns on stored transitions (ResFiT's critic target uses n = 3).

Each transition ``t`` becomes ``(o_t, a_t, sum_{k<m} gamma^k r_{t+k}, o_{t+m})`` with
``steps_to_next_obs = m``: ``m = n`` inside an episode, fewer where the episode (or the
stream) ends first. ``next`` (observation, base action, done, terminated) is taken from
transition ``t + m - 1``; every summed reward key is summed the same way. TorchRL's TD(0)
estimator reads ``steps_to_next_obs`` and discounts the bootstrap by ``gamma ** m``, so the
losses need no change.

Why not TorchRL's ``MultiStep``: it works on one collector batch and cuts every window at
the batch's end, so with 10-frame batches a fifth of the rows would get shorter returns
depending on where the batch happened to end. ``NStepStream`` holds the last ``n - 1`` rows
of a running episode back instead, and its output equals ``n_step_transitions`` on the whole
stream, whatever the batch cuts.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from reshil import keys

REWARD_KEYS = (("next", keys.REWARD), ("next", keys.REWARD_SHAPED))


def n_step_transitions(rows: TensorDictBase, n: int, gamma: float, *,
                       reward_keys=REWARD_KEYS) -> tuple[TensorDictBase, torch.Tensor]:
    """n-step versions of ``rows``, consecutive transitions of one env (``[T]``, episodes
    delimited by ``("next", "done")``); also returns which rows are *complete* (their window
    holds ``n`` transitions or reaches the episode's end), the rest being cut by the end
    of ``rows``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> rows = TensorDict({"observation": torch.arange(4.).unsqueeze(-1), "next": {
        ...     "observation": torch.arange(1., 5.).unsqueeze(-1),
        ...     "reward": torch.tensor([[1.], [2.], [4.], [8.]]),
        ...     "done": torch.tensor([[False], [True], [False], [False]])}}, [4])
        >>> out, complete = n_step_transitions(rows, 2, 0.5, reward_keys=[("next", "reward")])
        >>> out["next", "reward"].reshape(-1).tolist()
        [2.0, 2.0, 8.0, 8.0]
        >>> out["steps_to_next_obs"].reshape(-1).tolist()
        [2, 1, 2, 1]
        >>> out["next", "observation"].reshape(-1).tolist(), complete.tolist()
        ([2.0, 2.0, 4.0, 4.0], [True, True, True, False])
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if rows.ndim != 1:
        raise ValueError(f"expected consecutive transitions of one env, shape [T]; got "
                         f"{tuple(rows.shape)}")
    length = rows.shape[0]
    done = rows.get(("next", keys.DONE)).reshape(-1).bool()
    index = torch.arange(length)
    steps = torch.ones(length, dtype=torch.long)
    present = [key for key in reward_keys if key in rows.keys(True)]
    sums = {key: rows.get(key).double().clone() for key in present}
    alive = torch.ones(length, dtype=torch.bool)  # row t + k still in t's episode
    for k in range(1, n):
        ahead = index + k
        alive = alive & (ahead < length) & ~done[(ahead - 1).clamp(max=length - 1)]
        source = ahead.clamp(max=length - 1)
        for key in present:
            reward = rows.get(key).double()[source]
            mask = alive.reshape(-1, *([1] * (reward.ndim - 1)))
            sums[key] += torch.where(mask, gamma ** k * reward, torch.zeros_like(reward))
        steps += alive.long()
    last = index + steps - 1
    out = rows.clone(False)
    out.set("next", rows.get("next")[last].clone())
    for key in present:
        out.set(key, sums[key].to(rows.get(key).dtype))
    out.set(keys.STEPS_TO_NEXT_OBS, steps.unsqueeze(-1))
    complete = (steps == n) | done[last] if length else torch.zeros(0, dtype=torch.bool)
    return out, complete


class NStepStream:
    """``n_step_transitions`` over a stream fed in batches (``[T]``, one env), exactly:
    a row is released once its window is complete, and at most ``n - 1`` are held.
    ``pending(tail)`` and ``flush(tail)`` give the held rows, followed by ``tail`` (rows
    an earlier stage still holds), with their windows cut where the stream stops."""

    def __init__(self, n: int, gamma: float, *, reward_keys=REWARD_KEYS) -> None:
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        self.n, self.gamma, self.reward_keys = n, gamma, reward_keys
        self._held: TensorDictBase | None = None

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        window = batch if self._held is None else torch.cat([self._held, batch])
        out, complete = n_step_transitions(window, self.n, self.gamma,
                                           reward_keys=self.reward_keys)
        ready = int(complete.sum())  # the incomplete rows are a suffix
        self._held = window[ready:]
        return out[:ready]

    def get_state(self) -> TensorDictBase | None:
        """The rows held back (their windows not complete yet); ``set_state`` takes them
        back."""
        return self._held

    def set_state(self, held: TensorDictBase | None) -> None:
        self._held = held

    def pending(self, tail: TensorDictBase | None = None) -> TensorDictBase | None:
        parts = [td for td in (self._held, tail) if td is not None and td.shape[0] > 0]
        if not parts:
            return None
        out, _ = n_step_transitions(torch.cat(parts), self.n, self.gamma,
                                    reward_keys=self.reward_keys)
        return out

    def flush(self, tail: TensorDictBase | None = None) -> TensorDictBase | None:
        out = self.pending(tail)
        self._held = None
        return out
