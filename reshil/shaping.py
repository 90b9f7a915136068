"""Intervention-aware reward shaping (the paper's Method).

For each of the first ``K`` intervention segments of an episode, with onset at step ``t``
(the first human step), the ``I`` autonomous transitions before it are penalised::

    r[t - 1 - i] -= lambda_int * rho ** i,    i = 0 .. I - 1

walking back from ``t - 1`` and stopping at the episode's start or at a human step: only
autonomous transitions of the same episode are penalised.

The penalty of a transition depends on up to ``I`` transitions after it, so it is not an env
transform: ``InterventionRewardShaper`` holds back the last ``I`` transitions of each env
until nothing later can change them, and is exact however the stream is cut into batches;
``InterventionRewardTransform`` is it as a TorchRL replay-buffer transform.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from reshil import keys
from reshil.settings import ShapingConfig
from reshil.storing import StreamTransform, rows_from_state, rows_to_state


def intervention_penalties(
    intervention: torch.Tensor,
    done: torch.Tensor,
    config: ShapingConfig,
    *,
    previous_intervention: bool = False,
    onsets_so_far: int = 0,
    first_new: int = 0,
) -> tuple[torch.Tensor, int]:
    """Penalties (>= 0, to subtract) for one env's consecutive transitions.

    Args:
      intervention: [T] bool, the transition's action came from the operator.
      done: [T] bool, the episode ends with this transition.
      previous_intervention: whether the transition just before index 0 (same episode) was
        human; an intervention at index 0 is then a continuation, not an onset.
      onsets_so_far: onsets already counted in the episode running at index 0.
      first_new: onsets before this index were already processed (streaming); their
        penalties are not returned again.

    Returns the [T] penalties and the onset count of the episode running at the end.
    """
    intervention = intervention.reshape(-1).tolist()
    done = done.reshape(-1).tolist()
    penalties = [0.0] * len(intervention)
    onsets = onsets_so_far
    previous = previous_intervention
    episode_start = 0  # first index of the episode running at t (within this array)
    for t, human in enumerate(intervention):
        if human and not previous:
            if onsets < config.penalised_onsets and t >= first_new:
                for i in range(config.penalised_steps):
                    j = t - 1 - i
                    if j < episode_start or intervention[j]:
                        break
                    penalties[j] += config.lambda_int * config.rho ** i
            onsets += 1
        previous = human
        if done[t]:
            onsets, previous, episode_start = 0, False, t + 1
    return torch.tensor(penalties, dtype=torch.float64), onsets


class InterventionRewardShaper:
    """Writes ``("next", "reward_shaped")`` into a stream of transitions, with look-ahead.

    Feed it collector batches (``[T]`` for one env, ``[n_envs, T]`` for batched envs) in
    order; it returns the transitions whose shaped reward is final, flattened to ``[N]``,
    and holds back at most ``I`` per env. ``flush()`` returns what is held (at the end).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> shaper = InterventionRewardShaper(ShapingConfig())
        >>> human = torch.tensor([False] * 10 + [True])
        >>> batch = TensorDict({"intervention": human.unsqueeze(-1), "next": TensorDict(
        ...     reward=torch.zeros(11, 1), done=torch.zeros(11, 1, dtype=torch.bool),
        ...     batch_size=[11])}, batch_size=[11])
        >>> ready = shaper(batch)  # the last 3 rows could still be penalised: held back
        >>> ready.shape, round(ready["next", "reward_shaped"][-1].item(), 6)
        (torch.Size([8]), -0.018)
        >>> [round(r, 6) for r in shaper.flush()["next", "reward_shaped"].reshape(-1).tolist()]
        [-0.03, -0.05, 0.0]
    """

    def __init__(self, config: ShapingConfig, *, intervention_key=keys.INTERVENTION,
                 reward_key=("next", keys.REWARD), done_key=("next", keys.DONE),
                 shaped_key=("next", keys.REWARD_SHAPED)) -> None:
        self.config = config
        self.intervention_key = intervention_key
        self.reward_key = reward_key
        self.done_key = done_key
        self.shaped_key = shaped_key
        self._held: dict[int, TensorDictBase] = {}
        self._previous: dict[int, bool] = {}  # intervention flag just before the held rows
        self._onsets: dict[int, int] = {}  # onsets counted in the episode before held rows

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        if batch.ndim == 1:
            return self._process(0, batch)
        if batch.ndim != 2:
            raise ValueError(f"expected a batch of shape [T] or [n_envs, T], got {batch.shape}")
        return torch.cat([self._process(env, batch[env]) for env in range(batch.shape[0])])

    def pending(self) -> TensorDictBase | None:
        """The transitions held back right now (not released; None when none are held)."""
        held = [td for td in self._held.values() if td.shape[0] > 0]
        return torch.cat(held) if held else None

    def flush(self) -> TensorDictBase | None:
        """Releases every held transition (call once the stream has ended); None when
        nothing is held."""
        held = self.pending()
        self._held.clear()
        self._previous.clear()
        self._onsets.clear()
        return held

    def get_state(self) -> dict:
        """What the stream holds, per env: the held rows (``held``), and the flag and onset
        count of the episode running at the first held row; ``set_state`` takes it back,
        so a resumed run shapes as if it had not stopped."""
        return {"held": dict(self._held), "previous": dict(self._previous),
                "onsets": dict(self._onsets)}

    def set_state(self, state: dict) -> None:
        self._held = dict(state["held"])
        self._previous = {int(env): bool(flag) for env, flag in state["previous"].items()}
        self._onsets = {int(env): int(count) for env, count in state["onsets"].items()}

    def _process(self, env: int, new: TensorDictBase) -> TensorDictBase:
        new = new.clone(False)
        new.set(self.shaped_key, new.get(self.reward_key).clone())  # penalties come next
        held = self._held.get(env)
        window = new if held is None else torch.cat([held, new])
        first_new = 0 if held is None else held.shape[0]
        intervention = window.get(self.intervention_key).reshape(-1).bool()
        done = window.get(self.done_key).reshape(-1).bool()
        penalties, _ = intervention_penalties(
            intervention, done, self.config, previous_intervention=self._previous.get(env, False),
            onsets_so_far=self._onsets.get(env, 0), first_new=first_new)
        shaped = window.get(self.shaped_key)
        window.set(self.shaped_key, (shaped.double() - penalties.reshape(shaped.shape)
                                     ).to(shaped.dtype))

        # Final: everything up to the last episode end, and all but the last I rows.
        ends = torch.nonzero(done).reshape(-1)
        last_end = int(ends[-1]) + 1 if len(ends) else 0
        cut = max(last_end, window.shape[0] - self.config.penalised_steps)
        ready, held = window[:cut], window[cut:]
        # State for the next call: the episode running at the first held row.
        previous, onsets = self._previous.get(env, False), self._onsets.get(env, 0)
        if cut > 0:
            _, onsets = intervention_penalties(intervention[:cut], done[:cut], self.config,
                                               previous_intervention=previous,
                                               onsets_so_far=onsets, first_new=cut)
            previous = bool(intervention[cut - 1]) and not bool(done[cut - 1])
        self._held[env], self._previous[env], self._onsets[env] = held, previous, onsets
        return ready


class InterventionRewardTransform(StreamTransform):
    """The intervention-aware reward shaping as a TorchRL replay-buffer transform, the
    pattern of ``MultiStepTransform``: on ``extend`` its inverse writes the shaped reward
    (``("next", "reward_shaped")``) and passes on only the rows nothing later can change,
    holding back at most ``I`` rows per env across calls (``[T]`` for one env,
    ``[n_envs, T]`` for several, rows released env after env). ``flush()`` gives what it
    holds once the stream has ended; its ``state_dict`` carries the held rows through a
    checkpoint. Sampling leaves rows as they are.

    TorchRL runs a ``Compose``'s inverses last to first, so a ``MultiStepTransform`` that
    should see the shaped reward goes before it:
    ``Compose(MultiStepTransform(n, gamma, reward_keys=["reward_shaped"]),
    InterventionRewardTransform(config))`` (``reshil.storing.on_extend`` writes them in
    the order they run).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, ReplayBuffer
        >>> shaping = InterventionRewardTransform(ShapingConfig())
        >>> buffer = ReplayBuffer(storage=LazyTensorStorage(100), transform=shaping)
        >>> human = torch.tensor([False] * 10 + [True])
        >>> _ = buffer.extend(TensorDict({"intervention": human.unsqueeze(-1),
        ...     "next": TensorDict(reward=torch.zeros(11, 1),
        ...                        done=torch.zeros(11, 1, dtype=torch.bool),
        ...                        batch_size=[11])}, batch_size=[11]))
        >>> len(buffer)  # the last 3 rows could still be penalised: held back
        8
        >>> _ = buffer.extend(shaping.flush())
        >>> [round(r, 6) for r in buffer[7:11]["next", "reward_shaped"].reshape(-1).tolist()]
        [-0.018, -0.03, -0.05, 0.0]
    """

    def __init__(self, config: ShapingConfig = ShapingConfig(), **keys_) -> None:
        super().__init__()
        self.shaper = InterventionRewardShaper(config, **keys_)

    def release(self, rows: TensorDictBase) -> TensorDictBase:
        return self.shaper(rows)

    def release_all(self) -> TensorDictBase | None:
        return self.shaper.flush()

    def get_state(self) -> dict:
        state = self.shaper.get_state()
        return {"held": {env: rows_to_state(rows) for env, rows in state["held"].items()},
                "previous": state["previous"], "onsets": state["onsets"]}

    def set_state(self, state: dict) -> None:
        held = {int(env): rows_from_state(rows) for env, rows in state["held"].items()}
        self.shaper.set_state({"held": {env: rows for env, rows in held.items()
                                        if rows is not None},
                               "previous": state["previous"], "onsets": state["onsets"]})
