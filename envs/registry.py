"""Named task constructors: ``load(name, seed=...)`` builds a ready environment."""

from __future__ import annotations

from typing import Callable

from .base import DEFAULT_IMAGE_SIZE, Environment, InsertionTask
from .cable import cable_2cam, cable_3cam
from .peg_in_hole import peg_in_hole_easy, peg_in_hole_hard
from .vent import vent_insertion

_TASKS: dict[str, Callable[..., InsertionTask]] = {
    "peg_in_hole_easy": peg_in_hole_easy,
    "peg_in_hole_hard": peg_in_hole_hard,
    "vent_insertion": vent_insertion,
    "cable_2cam": cable_2cam,
    "cable_3cam": cable_3cam,
}


def task_names() -> list[str]:
    """The registered task names, sorted."""
    return sorted(_TASKS)


def make_task(name: str, *, obs: str = "state",
              image_size: int | tuple[int, int] = DEFAULT_IMAGE_SIZE, **overrides) -> InsertionTask:
    """Builds the task ``name`` with ``obs`` observations (``"state"`` or ``"pixels"``,
    see ``InsertionTask.configure_observations``); ``overrides`` replace fields of its
    settings."""
    if name not in _TASKS:
        raise ValueError(f"unknown task {name!r}; registered tasks: {', '.join(task_names())}")
    task = _TASKS[name](**overrides)
    task.configure_observations(obs, image_size)
    return task


def load(name: str, *, seed: int | None = None, obs: str = "state",
         image_size: int | tuple[int, int] = DEFAULT_IMAGE_SIZE, **overrides) -> Environment:
    """A ready environment for task ``name``, seeded with ``seed``.

    The same seed gives bitwise-identical episodes.
    """
    task = make_task(name, obs=obs, image_size=image_size, **overrides)
    return Environment(task, random_state=seed,
                       recompile_mjcf_every_episode=False,
                       strip_singleton_obs_buffer_dim=True, legacy_step=True,
                       raise_exception_on_physics_error=True)
