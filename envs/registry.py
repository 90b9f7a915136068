"""Named task constructors: ``load(name, seed=...)`` builds a ready environment."""

from __future__ import annotations

from typing import Callable

from .base import Environment, InsertionTask
from .peg_in_hole import peg_in_hole_easy, peg_in_hole_hard

_TASKS: dict[str, Callable[..., InsertionTask]] = {
    "peg_in_hole_easy": peg_in_hole_easy,
    "peg_in_hole_hard": peg_in_hole_hard,
}


def task_names() -> list[str]:
    """The registered task names, sorted."""
    return sorted(_TASKS)


def make_task(name: str, **overrides) -> InsertionTask:
    """Builds the task ``name``; ``overrides`` replace fields of its settings."""
    if name not in _TASKS:
        raise ValueError(f"unknown task {name!r}; registered tasks: {', '.join(task_names())}")
    return _TASKS[name](**overrides)


def load(name: str, *, seed: int | None = None, **overrides) -> Environment:
    """A ready environment for task ``name``, seeded with ``seed``.

    The same seed gives bitwise-identical episodes.
    """
    return Environment(make_task(name, **overrides), random_state=seed,
                       recompile_mjcf_every_episode=False,
                       strip_singleton_obs_buffer_dim=True, legacy_step=True,
                       raise_exception_on_physics_error=True)
