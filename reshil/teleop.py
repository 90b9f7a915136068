"""A person at the robot in simulation: the MuJoCo viewer, a device, 7 Hz wall-clock time.

- ``person_operator(kind, physics)``: the operator ``reshil train ... operator=keyboard``
  or ``operator=spacemouse`` puts in the loop. It opens MuJoCo's passive viewer on the
  task's physics (the keyboard reads its key events), and refreshes the picture at every
  step before the person's device is read.
- ``drive(...)``: ``reshil teleop``: the person drives a task alone, at 7 Hz.
- ``record(...)``: ``reshil demos record``: the same, keeping the successful episodes as a
  demonstration dataset in the scripted demonstrator's format (``reshil.demos``).

The window needs a display (a desktop, or ``xvfb-run`` on a server). Closing the window
is a safe stop: nobody is watching, so the operator holds the pose (``DeviceOperator``'s
disconnect path) and says so.
"""

from __future__ import annotations

import collections
import datetime
from typing import Callable

import numpy as np

from reshil.devices import (DeviceDisconnected, DeviceOperator, DeviceState, DeviceUnavailable,
                            Gamepad, Keyboard, SpaceMouse, gamepad_mapping, keyboard_mapping,
                            spacemouse_mapping)
from reshil.config import CONTROL_HZ
from reshil.realtime import Ticker

DEVICES = ("keyboard", "spacemouse", "gamepad")


def open_viewer(physics, *, key_callback: Callable[[int], None] | None = None):
    """MuJoCo's passive viewer on a dm_control ``physics`` (its raw model and data)."""
    import mujoco.viewer

    _check_display()
    try:
        return mujoco.viewer.launch_passive(physics.model.ptr, physics.data.ptr,
                                            key_callback=key_callback,
                                            show_left_ui=False, show_right_ui=False)
    except Exception as error:  # GLFW without a display raises a plain RuntimeError
        raise DeviceUnavailable(f"could not open the MuJoCo viewer ({error}); a person in the "
                           "loop needs a display: run on a desktop, or under xvfb-run") \
            from error


def _check_display() -> None:
    """MuJoCo's viewer exits the process when GLFW has no display: find out first."""
    import warnings

    import glfw

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # GLFW's own warning repeats the reason below
        found = glfw.init()
    if not found:
        raise DeviceUnavailable("could not open the MuJoCo viewer: GLFW found no display. A "
                                "person in the loop needs one: run on a desktop, or under "
                                "xvfb-run")


class WatchedDevice:
    """A device whose person watches ``viewer``: every read first refreshes the picture,
    and a closed window reads as a disconnect (nobody is watching: hold the pose)."""

    def __init__(self, device, viewer) -> None:
        self.device = device
        self.viewer = viewer
        self.name = device.name

    def read(self) -> DeviceState:
        if not self.viewer.is_running():
            raise DeviceDisconnected("the viewer window was closed: nobody is watching")
        self.viewer.sync()
        return self.device.read()

    def close(self) -> None:
        self.device.close()
        self.viewer.close()


def make_device(kind: str):
    """(device, mapping, key callback for the viewer) of a device kind."""
    if kind == "keyboard":
        keyboard = Keyboard()
        return keyboard, keyboard_mapping(), keyboard.on_key
    if kind == "spacemouse":
        return SpaceMouse(), spacemouse_mapping(), None
    if kind == "gamepad":
        return Gamepad(), gamepad_mapping(), None
    raise ValueError(f"unknown device {kind!r}; devices: {', '.join(DEVICES)}")


def person_operator(kind: str, physics, *, viewer_factory=open_viewer) -> DeviceOperator:
    """A person with device ``kind`` watching ``physics`` in the viewer, as an operator."""
    device, mapping, key_callback = make_device(kind)
    viewer = viewer_factory(physics, key_callback=key_callback)
    return DeviceOperator(WatchedDevice(device, viewer), mapping)


def _episodes(env, operator: DeviceOperator, configs, *, episodes: int, ticker: Ticker,
              keep: Callable[[dict], None] | None = None,
              report: Callable[[int, dict], None] | None = None) -> list[dict]:
    """Runs ``episodes`` episodes of ``env`` (a ``reshil_envs`` environment) driven by
    ``operator`` alone (hands off: hold still), one step per ``ticker`` tick, from the
    initial ``configs``; ``keep(episode_columns)`` receives each successful one."""
    from reshil.tasks import flatten_observation, observation_keys

    names = observation_keys(env)
    results = []
    for number in range(episodes):
        env.task.set_next_initial_config(next(configs))
        timestep = env.reset()
        operator.reset()
        ticker.restart()
        columns = collections.defaultdict(list)
        while not timestep.last():
            ticker.wait()
            observation = flatten_observation(timestep.observation, names)
            human = operator(observation, np.zeros(6))
            action = np.zeros(6) if human is None else np.asarray(human, dtype=float)
            columns["observation"].append(observation)
            columns["action"].append(action)
            timestep = env.step(action)
            columns["reward"].append(timestep.reward)
            columns["next_observation"].append(flatten_observation(timestep.observation,
                                                                   names))
        result = {"episode": number, "success": bool(env.task.success),
                  "steps": len(columns["action"]), "failure": env.task.failure.name.lower()}
        results.append(result)
        if report is not None:
            report(number, result)
        if result["success"] and keep is not None:
            keep(columns)
    return results


def drive(task: str, kind: str, *, episodes: int, seed: int,
          report: Callable[[int, dict], None] | None = None) -> list[dict]:
    """``reshil teleop``: a person drives ``task`` with device ``kind`` in the viewer."""
    from reshil import tasks

    tasks.check_task_name(task)
    env = tasks.load(task, seed=seed)
    operator = person_operator(kind, env.physics)
    try:
        return _episodes(env, operator, tasks.demonstration_configs(env, seed),
                         episodes=episodes, ticker=Ticker(CONTROL_HZ), report=report)
    finally:
        operator.close()


def record(task: str, kind: str, *, episodes: int, seed: int, out, overwrite: bool = False,
           report: Callable[[int, dict], None] | None = None,
           make_operator: Callable[[object], DeviceOperator] | None = None,
           ticker: Ticker | None = None):
    """``reshil demos record``: teleoperated demonstrations into a dataset (the scripted
    demonstrator's format; ``metadata["demonstrator"]`` says a person made them).
    Episodes continue until ``episodes`` of them succeeded (at most 5x as many tries).
    ``make_operator(env)`` and ``ticker`` replace the viewer's person and the 7 Hz clock
    (tests)."""
    import reshil
    from reshil import demos, tasks

    tasks.check_task_name(task)
    out = demos.check_output(out, overwrite=overwrite)  # fail before the person's time
    env = tasks.load(task, seed=seed)
    operator = (make_operator(env) if make_operator is not None
                else person_operator(kind, env.physics))
    ticker = ticker or Ticker(CONTROL_HZ)
    configs = tasks.demonstration_configs(env, seed)
    columns = collections.defaultdict(list)
    kept, starts = [], []

    def keep(episode: dict) -> None:
        steps = len(episode["action"])
        for name, values in episode.items():
            columns[name].extend(values)
        columns["terminated"].extend([False] * (steps - 1) + [True])
        columns["episode"].extend([len(kept)] * steps)
        columns["step"].extend(range(steps))
        kept.append(steps)
        starts.append(attempts)  # the attempt under way: its configuration in the stream

    attempts = 0
    try:
        while len(kept) < episodes:
            if attempts >= 5 * episodes:
                raise RuntimeError(f"only {len(kept)} of {episodes} teleoperated episodes "
                                   f"succeeded in {attempts} tries")
            _episodes(env, operator, configs, episodes=1, ticker=ticker, keep=keep,
                      report=report)
            attempts += 1
    finally:
        operator.close()
    data = demos.build_dataset({name: np.asarray(values) for name, values in columns.items()})
    metadata = {
        "schema": demos.SCHEMA, "task": task, "seed": seed, "episodes": episodes,
        "transitions": data.shape[0], "attempts": attempts, "episode_attempts": starts,
        "observation": demos.observation_facts("state"),
        "observation_keys": tasks.observation_keys(env),
        "observation_dim": int(data["observation"].shape[-1]),
        "action_dim": int(data["action"].shape[-1]), "control_hz": tasks.CONTROL_HZ,
        "demonstrator": {"kind": "person", "device": kind,
                         "mapping": _mapping_dict(operator.mapping)},
        "reshil_version": reshil.__version__, "libraries": reshil.library_versions(),
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    return demos.save_dataset(out, data, metadata, overwrite=overwrite), metadata


def _mapping_dict(mapping) -> dict:
    import dataclasses

    return {k: (list(v) if isinstance(v, tuple) else v)
            for k, v in dataclasses.asdict(mapping).items()}


__all__ = ["DEVICES", "WatchedDevice", "drive", "make_device", "open_viewer",
           "person_operator", "record"]
