"""n-step returns on stored transitions (ResFiT's critic target uses n = 3).

Each transition ``t`` becomes ``(o_t, a_t, sum_{k<m} gamma^k r_{t+k}, o_{t+m})`` with
``steps_to_next_obs = m``: ``m = n`` inside an episode, fewer where the episode (or the
stream) ends first. ``next`` (observation, base action, done, terminated) is taken from
transition ``t + m - 1``; every summed reward key is summed the same way. TorchRL's TD(0)
estimator reads ``steps_to_next_obs`` and discounts the bootstrap by ``gamma ** m``, so the
losses need no change.

``NStepTransform`` is ``NStepStream`` as a replay-buffer transform. Why not TorchRL's
``MultiStepTransform``, which holds rows back across ``extend`` calls too (the older
``MultiStep`` post-processor cuts every window at its batch's end):

- it leaves the done keys of row ``t`` as they are while ``next`` comes from
  ``t + m - 1``, so a row whose window reaches a termination keeps ``terminated = False``
  and TD(0) bootstraps from the terminal observation (``tests/test_nstep.py`` shows it);
- it renames every summed reward to ``("next", "original_reward")``, so with the task's
  and the shaped reward the second overwrites the first;
- it has no way to release the last ``n`` rows when the stream ends.

Rewards, ``next`` observations and ``steps_to_next_obs`` are the same as its own where it
releases a row (the test checks that too).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from reshil import keys
from reshil.storing import StreamTransform, rows_from_state, rows_to_state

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


class NStepTransform(StreamTransform):
    """``NStepStream`` as a TorchRL replay-buffer transform: on ``extend`` it releases the
    rows whose n-step window is complete and holds at most ``n - 1`` back (one env's
    consecutive rows, ``[T]``); ``flush()`` releases them with their windows cut where the
    stream ends; its ``state_dict`` carries them through a checkpoint.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, ReplayBuffer
        >>> n_step = NStepTransform(3, 0.5, reward_keys=[("next", "reward")])
        >>> buffer = ReplayBuffer(storage=LazyTensorStorage(10), transform=n_step)
        >>> _ = buffer.extend(TensorDict({"observation": torch.arange(4.).unsqueeze(-1),
        ...     "next": TensorDict(observation=torch.arange(1., 5.).unsqueeze(-1),
        ...                        reward=torch.ones(4, 1),
        ...                        done=torch.zeros(4, 1, dtype=torch.bool),
        ...                        batch_size=[4])}, batch_size=[4]))
        >>> len(buffer), buffer[:]["next", "reward"].reshape(-1).tolist()
        (2, [1.75, 1.75])
        >>> _ = buffer.extend(n_step.flush())
        >>> buffer[:]["next", "reward"].reshape(-1).tolist()
        [1.75, 1.75, 1.5, 1.0]
    """

    def __init__(self, n: int, gamma: float, *, reward_keys=REWARD_KEYS) -> None:
        super().__init__()
        self.stream = NStepStream(n, gamma, reward_keys=reward_keys)

    def release(self, rows: TensorDictBase) -> TensorDictBase:
        return self.stream(rows)

    def release_all(self) -> TensorDictBase | None:
        return self.stream.flush()

    def get_state(self) -> dict:
        return {"held": rows_to_state(self.stream.get_state())}

    def set_state(self, state: dict) -> None:
        self.stream.set_state(rows_from_state(state["held"]))
