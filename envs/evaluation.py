"""Fixed evaluation configurations and a plain episode loop (numpy policies)."""

from __future__ import annotations

import dataclasses
from typing import Callable, Protocol

import numpy as np

from .base import CONTROL_HZ, FailureReason

# Random streams derived from one user seed, kept apart so that evaluation configurations
# never coincide with the configurations demonstrations or training episodes start from.
EVALUATION_STREAM = 0x5EA1
DEMONSTRATION_STREAM = 0xD3E0


class Operator(Protocol):
    """Sees the observation and the proposed action; returns the human action or None.

    An operator may say why it took over in a ``reason`` attribute while in control (the
    simulated operator names the danger: "misaligned", "force", "stalled", ...);
    ``run_episode`` records it once per takeover, as "unspecified" where there is none (a
    person's device operator).
    """

    def reset(self) -> None: ...

    def __call__(self, observation, proposed_action: np.ndarray) -> np.ndarray | None: ...


def stream_seed(seed: int, stream: int) -> int:
    """A 32-bit seed for ``stream`` derived from the user ``seed``."""
    return int(np.random.SeedSequence([seed, stream]).generate_state(1)[0])


def evaluation_configs(env, n: int, seed: int) -> list:
    """``n`` initial configurations for the task of ``env``, fixed by ``seed``: the same
    list for every policy, method and repetition that uses this seed."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    random_state = np.random.RandomState(stream_seed(seed, EVALUATION_STREAM))
    return [env.task.sample_initial_config(random_state) for _ in range(n)]


def demonstration_configs(env, seed: int):
    """An endless stream of initial configurations for demonstrations: drawn apart from
    ``evaluation_configs`` (another stream of the same seed)."""
    random_state = np.random.RandomState(stream_seed(seed, DEMONSTRATION_STREAM))
    while True:
        yield env.task.sample_initial_config(random_state)


@dataclasses.dataclass(frozen=True)
class EpisodeResult:
    success: bool
    steps: int
    human_steps: int
    failure: FailureReason
    episode_return: float
    takeovers: tuple[str, ...] = ()  # why the operator took control, once per takeover
    # the task's looser criterion (the vent's: a lid pushed through counts); None where the
    # task has none
    lenient_success: bool | None = None

    @property
    def cycle_time_s(self) -> float:
        """Duration of the episode in seconds at the control rate."""
        return self.steps / CONTROL_HZ


def run_episode(
    env,
    policy: Callable[[dict], np.ndarray],
    *,
    operator: Operator | None = None,
    config=None,
    observe: Callable[[str | None], None] | None = None,
) -> EpisodeResult:
    """Runs one episode; the operator, if any, overrides the policy when it intervenes.

    ``policy`` maps the observation dict to an action; if it has a ``reset`` method it is
    called at the start. ``config`` pins the initial configuration. ``observe``, if given,
    is called after the reset and after every step (to film the episode) with why the
    operator drove that step, or None where the policy did.
    """
    if config is not None:
        env.task.set_next_initial_config(config)
    timestep = env.reset()
    for agent in (policy, operator):
        if hasattr(agent, "reset"):
            agent.reset()
    if observe is not None:
        observe(None)
    human_steps, episode_return, takeovers, in_control = 0, 0.0, [], False
    while not timestep.last():
        action = np.asarray(policy(timestep.observation), dtype=np.float64)
        if operator is not None:
            human = operator(timestep.observation, action)
            if human is not None and not in_control:
                takeovers.append(getattr(operator, "reason", "") or "unspecified")
            in_control = human is not None
            if in_control:
                action, human_steps = human, human_steps + 1
        timestep = env.step(action)
        episode_return += float(timestep.reward)
        if observe is not None:
            observe(takeovers[-1] if in_control else None)
    task = env.task
    return EpisodeResult(success=bool(task.success), steps=task.steps, human_steps=human_steps,
                         failure=task.failure, episode_return=episode_return,
                         lenient_success=(bool(task.lenient_success)
                                          if task.has_lenient_success else None),
                         takeovers=tuple(takeovers))
