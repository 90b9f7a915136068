"""Your own robot: the interface a real robot provides, and the one place its limits hold.

Everything in reshil talks to a robot through a TorchRL env. ``RobotEnv`` makes one from
any object with the ``Robot`` interface below, so the recipes, transforms, operators and
the async learner work on a real arm as on the simulated tasks:

- **observations**: ``observe()`` returns a dict of float arrays, always the same keys and
  shapes (``observation_spec()``), concatenated in that order into ``observation``. The
  simulated tasks give the TCP pose (position and quaternion), the tare'd wrist wrench,
  the joint positions and velocities, and the task's own keys; a policy trained on one
  robot needs the same keys on the next. ``success`` / ``failure`` end an episode.
- **actions**: a 6-vector in [-1, 1]: a translation and a rotation vector of the TCP, in
  the robot's base frame, relative to the current pose, as fractions of the per-step
  maximum (``SafetyLimits.max_translation_m`` / ``max_rotation_rad``).
- **control rate**: ``control_hz`` (the paper's 7). ``RobotEnv`` paces every step to it
  in wall-clock time and logs a late step (``reshil.realtime``).
- **safety limits**: ``SafetyLimits``, enforced by ``SafetyFilter`` in ``RobotEnv._step``,
  the only path by which a command reaches ``Robot.move``: a non-finite action becomes a
  hold, each axis is clipped to [-1, 1], the motion is capped per step, and the target
  stays inside the workspace box. The robot's own controller should enforce its limits
  too; this is the library's side.

``RemoteSimRobot`` is the example adapter: one of our simulated tasks run as a server in
another process, driven over a socket as if it were a remote robot.
"""

from __future__ import annotations

import dataclasses
import logging
import multiprocessing as mp
from multiprocessing.connection import Client, Listener
from typing import Protocol

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from reshil.realtime import Ticker

log = logging.getLogger("reshil.robot")


@dataclasses.dataclass(frozen=True)
class SafetyLimits:
    """Workspace and velocity limits of a robot (base frame, metres and radians).

    Args:
      workspace_low, workspace_high: the box the TCP position must stay in.
      max_translation_m: TCP motion per step at action 1.0 (7 Hz: 1 cm is 7 cm/s).
      max_rotation_rad: TCP rotation per step at action 1.0.
    """

    workspace_low: tuple[float, float, float]
    workspace_high: tuple[float, float, float]
    max_translation_m: float = 0.01
    max_rotation_rad: float = 0.1

    def __post_init__(self) -> None:
        low, high = np.asarray(self.workspace_low), np.asarray(self.workspace_high)
        if low.shape != (3,) or high.shape != (3,) or not np.all(low < high):
            raise ValueError(f"the workspace needs low < high on x, y, z, got "
                             f"{self.workspace_low} and {self.workspace_high}")
        if not (self.max_translation_m > 0 and self.max_rotation_rad > 0):
            raise ValueError("max_translation_m and max_rotation_rad must be positive")


@dataclasses.dataclass
class SafeCommand:
    """What ``SafetyFilter`` lets through: a TCP motion for one step."""

    translation_m: np.ndarray
    rotation_rad: np.ndarray
    held: bool  # a non-finite action: the robot holds its pose
    clipped: bool  # the action was cut by a bound or the workspace


class SafetyFilter:
    """The one place a command is made safe before it leaves the library."""

    def __init__(self, limits: SafetyLimits) -> None:
        self.limits = limits
        self.held = 0
        self.clipped = 0

    def __call__(self, action, tcp_position) -> SafeCommand:
        action = np.asarray(action, dtype=float).reshape(6)
        position = np.asarray(tcp_position, dtype=float).reshape(3)
        if not (np.all(np.isfinite(action)) and np.all(np.isfinite(position))):
            self.held += 1
            log.error("non-finite action %s (or TCP position %s): holding the pose",
                      action, position)
            return SafeCommand(np.zeros(3), np.zeros(3), held=True, clipped=False)
        bounded = np.clip(action, -1.0, 1.0)
        translation = bounded[:3] * self.limits.max_translation_m
        target = np.clip(position + translation, self.limits.workspace_low,
                         self.limits.workspace_high)
        # A TCP already outside the box (a reset, a person's push) may only move back in.
        outside_low = position < np.asarray(self.limits.workspace_low)
        outside_high = position > np.asarray(self.limits.workspace_high)
        translation = np.where(outside_low, np.maximum(translation, 0.0),
                               np.where(outside_high, np.minimum(translation, 0.0),
                                        target - position))
        rotation = bounded[3:] * self.limits.max_rotation_rad
        clipped = not np.allclose(bounded, action) or not np.allclose(
            translation, bounded[:3] * self.limits.max_translation_m)
        self.clipped += int(clipped)
        return SafeCommand(translation, rotation, held=False, clipped=clipped)


class Robot(Protocol):
    """What a robot provides to ``RobotEnv``."""

    control_hz: float
    limits: SafetyLimits

    def observation_spec(self) -> dict[str, tuple[int, ...]]:
        """Observation keys and shapes, in the order they are concatenated."""

    def reset(self, seed: int | None = None) -> dict[str, np.ndarray]:
        """Brings the robot to a start pose (blocking, not paced); the observation."""

    def tcp_position(self) -> np.ndarray:
        """The measured TCP position (base frame, m), for the workspace check."""

    def move(self, translation_m: np.ndarray, rotation_rad: np.ndarray) -> None:
        """Sends one step's TCP motion (already made safe); returns without waiting."""

    def observe(self) -> tuple[dict[str, np.ndarray], float, bool, bool]:
        """(observation, reward, success, failure) after the last ``move``."""

    def close(self) -> None: ...


class RobotEnv(EnvBase):
    """A TorchRL env over a ``Robot``: paced at ``robot.control_hz``, every command through
    ``SafetyFilter``. Reports ``success``, ``safety_held`` and ``step_late`` per step.

    Args:
      robot: the robot.
      max_steps: an episode's time limit in steps (a failure when reached).
      pace: wait for wall-clock deadlines (switch off only for a simulated robot in tests).
    """

    def __init__(self, robot: Robot, *, max_steps: int, pace: bool = True) -> None:
        super().__init__(device="cpu", batch_size=torch.Size([]))
        self.robot = robot
        self.max_steps = max_steps
        self.safety = SafetyFilter(robot.limits)
        self.ticker = Ticker(robot.control_hz) if pace else None
        self._layout = dict(robot.observation_spec())
        dim = int(sum(np.prod(shape) for shape in self._layout.values()))
        flag = lambda: Categorical(2, shape=(1,), dtype=torch.bool)  # noqa: E731
        self.observation_spec = Composite(observation=Unbounded(shape=(dim,)),
                                          success=flag(), safety_held=flag(), step_late=flag())
        self.action_spec = Bounded(-1.0, 1.0, shape=(6,))
        self.reward_spec = Unbounded(shape=(1,))
        self.done_spec = Composite(done=flag(), terminated=flag(), truncated=flag())
        self._steps = 0

    def _flat(self, observation: dict) -> torch.Tensor:
        parts = [np.ravel(np.asarray(observation[key], dtype=np.float32)) for key in self._layout]
        return torch.as_tensor(np.concatenate(parts))

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        observation = self.robot.reset()
        self._steps = 0
        if self.ticker is not None:
            self.ticker.restart()
        false = torch.zeros(1, dtype=torch.bool)
        return TensorDict(observation=self._flat(observation), success=false.clone(),
                          safety_held=false.clone(), step_late=false.clone(),
                          done=false.clone(), terminated=false.clone(),
                          truncated=false.clone())

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        late = False
        if self.ticker is not None:
            _, late = self.ticker.wait()
        command = self.safety(tensordict.get("action").detach().cpu().numpy(),
                              self.robot.tcp_position())
        self.robot.move(command.translation_m, command.rotation_rad)
        observation, reward, success, failure = self.robot.observe()
        self._steps += 1
        truncated = self._steps >= self.max_steps and not (success or failure)
        done = bool(success or failure or truncated)
        return TensorDict(
            observation=self._flat(observation),
            reward=torch.tensor([reward], dtype=torch.float32),
            success=torch.tensor([bool(success)]), safety_held=torch.tensor([command.held]),
            step_late=torch.tensor([late]), done=torch.tensor([done]),
            terminated=torch.tensor([bool(success or failure)]),
            truncated=torch.tensor([truncated]))

    def _set_seed(self, seed: int | None) -> None:
        return None

    def close(self, *, raise_if_closed: bool = True) -> None:
        self.robot.close()
        super().close(raise_if_closed=raise_if_closed)


# ---------------------------------------------------------------------------- example

def _serve(task: str, seed: int, address, authkey: bytes, ready) -> None:
    """The 'robot': a simulated task answering commands over a socket."""
    from reshil.tasks import FailureReason, load, observation_keys

    env = load(task, seed=seed)
    names = observation_keys(env)
    controller = env.task.controller_settings
    with Listener(address, authkey=authkey) as listener:
        ready.set()
        with listener.accept() as connection:
            timestep = None
            while True:
                message, *args = connection.recv()
                if message == "close":
                    break
                if message == "spec":
                    timestep = timestep or env.reset()
                    connection.send({k: np.shape(timestep.observation[k]) for k in names})
                elif message == "reset":
                    timestep = env.reset()
                    connection.send({k: timestep.observation[k] for k in names})
                elif message == "tcp":
                    connection.send(env.task.tcp_pose(env.physics)[0])
                elif message == "move":
                    translation, rotation = args
                    action = np.concatenate([translation / controller.max_translation_m,
                                             rotation / controller.max_rotation_rad])
                    timestep = env.step(np.clip(action, -1.0, 1.0))
                    connection.send(None)
                elif message == "observe":
                    task_ = env.task
                    connection.send(({k: timestep.observation[k] for k in names},
                                     float(timestep.reward or 0.0), bool(task_.success),
                                     task_.failure != FailureReason.NONE
                                     and not task_.success))
    env.close()


class RemoteSimRobot:
    """Example adapter: a simulated task served by another process over a socket, as a
    remote robot would be (commands out, states back, nothing shared).

    A real adapter keeps this shape: ``reset`` homes the arm, ``move`` sends a Cartesian
    step to the robot's controller, ``observe`` reads its state, ``tcp_position`` reads
    the measured pose. The workspace here is the task's own box, with a margin.
    """

    control_hz = 7.0

    def __init__(self, task: str = "peg_in_hole_easy", *, seed: int = 0,
                 limits: SafetyLimits | None = None) -> None:
        from reshil import tasks

        probe = tasks.load(task, seed=seed)
        low, high = tasks.workspace(probe)
        probe.close()
        self.limits = limits or SafetyLimits(tuple(low), tuple(high))
        context = mp.get_context("spawn")
        address, authkey = ("127.0.0.1", _free_port()), b"reshil-example"
        ready = context.Event()
        self._server = context.Process(target=_serve, daemon=True,
                                       args=(task, seed, address, authkey, ready))
        self._server.start()
        if not ready.wait(timeout=120):
            raise RuntimeError("the simulated robot server did not start")
        self._connection = Client(address, authkey=authkey)

    def _ask(self, *message):
        self._connection.send(message)
        return self._connection.recv()

    def observation_spec(self) -> dict[str, tuple[int, ...]]:
        return self._ask("spec")

    def reset(self, seed: int | None = None) -> dict[str, np.ndarray]:
        return self._ask("reset")

    def tcp_position(self) -> np.ndarray:
        return self._ask("tcp")

    def move(self, translation_m: np.ndarray, rotation_rad: np.ndarray) -> None:
        self._ask("move", np.asarray(translation_m), np.asarray(rotation_rad))

    def observe(self):
        return self._ask("observe")

    def close(self) -> None:
        if self._server.is_alive():
            self._connection.send(("close",))
            self._server.join(timeout=10)
        self._connection.close()


def _free_port() -> int:
    import socket

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


__all__ = ["RemoteSimRobot", "Robot", "RobotEnv", "SafeCommand", "SafetyFilter",
           "SafetyLimits"]
