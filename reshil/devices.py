"""A person's hands on the loop: input devices behind the operator interface.

``DeviceOperator`` turns a device (a SpaceMouse, the keyboard) into an operator of
``reshil.transforms.InterventionTransform``, like the simulated operator:

- **take-over**: any axis beyond the dead-band, or a held button, takes control;
- **release**: when every axis is back inside the dead-band and no button is held,
  control goes back to the policy;
- **scaling**: device units beyond the dead-band times ``scale`` give the normalised
  action (1.0 is the controller's per-step maximum: 1 cm and 0.1 rad at 7 Hz), so the
  action starts from zero at the dead-band's edge instead of jumping to its value there;
- **handover**: over ``handover_steps`` steps the executed action cross-fades from the
  policy's proposal to the person's action at take-over, and back at release. Actions
  are relative motions, so the commanded pose moves by at most one step's motion either
  way; the cross-fade also keeps the commanded *velocity* free of a step change;
- **disconnect**: a device that stops answering mid-episode is a safe stop. The operator
  holds the pose (a zero motion, flagged as an intervention so the policy cannot move the
  robot while nobody can stop it), logs one clear message, and takes the device back
  once it answers again.

A device reports a ``DeviceState`` in its own units; ``DeviceMapping`` says how those map
to the robot's six action axes. The SpaceMouse reads HID reports through ``hidapi``
(``pip install -e ".[devices]"``); the keyboard reads the key events of MuJoCo's passive
viewer (``reshil.teleop``); a gamepad goes through pygame's SDL joysticks
(``pip install -e ".[gamepad]"``).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from typing import Callable, Protocol, Sequence

import numpy as np

log = logging.getLogger("reshil.devices")

AXES = ("x", "y", "z", "rx", "ry", "rz")


@dataclasses.dataclass(frozen=True)
class DeviceState:
    """One reading of a device: six axes in device units (translation x, y, z, then
    rotation x, y, z, in the device's own frame) and its buttons."""

    motion: np.ndarray
    buttons: tuple[bool, ...] = ()


class DeviceDisconnected(RuntimeError):
    """The device stopped answering (unplugged, out of range, its driver closed)."""


class DeviceUnavailable(RuntimeError):
    """A device, or the viewer its person watches, cannot be opened at all."""


class Device(Protocol):
    """An input device. ``read()`` returns the latest state without blocking, or raises
    ``DeviceDisconnected``."""

    name: str

    def read(self) -> DeviceState: ...

    def close(self) -> None: ...


@dataclasses.dataclass(frozen=True)
class DeviceMapping:
    """From device units to the normalised action.

    ``action[i] = sign[i] * scale[i] * deadbanded(motion[axes[i]])``, clipped to [-1, 1],
    where ``deadbanded(v) = sign(v) * max(|v| - deadband, 0)``.

    Args:
      deadband: device units; every axis within it and no button held means hands off.
      scale: normalised action per device unit beyond the dead-band, per action axis.
      axes: the device axis that drives each action axis (x, y, z, rx, ry, rz).
      signs: +1 or -1 per action axis (a device's y often points at the user).
      handover_steps: steps of the cross-fade at take-over and at release (1: none).
      takeover_buttons: which buttons take over (holding still); None: any button.
    """

    deadband: float
    scale: tuple[float, ...]
    axes: tuple[int, ...] = (0, 1, 2, 3, 4, 5)
    signs: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    handover_steps: int = 3
    takeover_buttons: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        if not self.deadband >= 0:
            raise ValueError(f"deadband must be >= 0, got {self.deadband}")
        for name in ("scale", "axes", "signs"):
            if len(getattr(self, name)) != 6:
                raise ValueError(f"{name} needs one entry per action axis ({', '.join(AXES)}), "
                                 f"got {getattr(self, name)}")
        if any(not s > 0 for s in self.scale):
            raise ValueError(f"scale must be positive, got {self.scale}")
        if any(s not in (1, -1) for s in self.signs):
            raise ValueError(f"signs must be +1 or -1, got {self.signs}")
        if self.handover_steps < 1:
            raise ValueError(f"handover_steps must be >= 1, got {self.handover_steps}")

    def action(self, state: DeviceState) -> np.ndarray:
        """The person's normalised action for ``state`` (zero inside the dead-band)."""
        motion = np.asarray(state.motion, dtype=float)[list(self.axes)]
        beyond = np.sign(motion) * np.maximum(np.abs(motion) - self.deadband, 0.0)
        return np.clip(np.asarray(self.signs) * np.asarray(self.scale) * beyond, -1.0, 1.0)

    def active(self, state: DeviceState) -> bool:
        """Hands on: an axis beyond the dead-band, or a take-over button held."""
        buttons = state.buttons if self.takeover_buttons is None else [
            state.buttons[i] for i in self.takeover_buttons if i < len(state.buttons)]
        return bool(np.any(np.abs(np.asarray(state.motion, dtype=float)) > self.deadband)
                    or any(buttons))


class DeviceOperator:
    """A person with ``device``, behind the operator interface: ``operator(observation,
    proposed_action)`` returns the executed human action while the person has (or is
    taking, or handing back) control, else ``None``.

    Args:
      device: what the person holds (``SpaceMouse``, ``Keyboard``, or any ``Device``).
      mapping: dead-band, scaling, axes and handover (see ``DeviceMapping``).
      on_step: called first at every step (the teleop viewer syncs its picture here, so
        the person decides on what the robot is doing now).
    """

    def __init__(self, device: Device, mapping: DeviceMapping, *,
                 on_step: Callable[[], None] | None = None) -> None:
        self.device = device
        self.mapping = mapping
        self.on_step = on_step
        self.disconnected = False
        self.message = ""
        self.reset()

    def reset(self) -> None:
        """A new episode: the policy starts in control."""
        self._weight = 0.0  # the person's share of the executed action, 0..1

    @property
    def in_control(self) -> bool:
        return self._weight > 0.0

    def __call__(self, observation, proposed_action) -> np.ndarray | None:
        if self.on_step is not None:
            self.on_step()
        proposed = np.asarray(proposed_action, dtype=float).reshape(6)
        try:
            state = self.device.read()
            if not np.all(np.isfinite(np.asarray(state.motion, dtype=float))):
                raise DeviceDisconnected(f"{self.device.name} sent a non-finite reading "
                                         f"{state.motion}")
        except DeviceDisconnected as error:
            return self._safe_stop(str(error))
        if self.disconnected:
            self.disconnected = False
            log.warning("%s answers again: the person has control back (release the "
                        "device to hand control to the policy)", self.device.name)
        step = 1.0 / self.mapping.handover_steps
        if self.mapping.active(state):
            self._weight = min(1.0, self._weight + step)
        else:
            self._weight = max(0.0, self._weight - step)
        if self._weight == 0.0:
            return None
        human = self.mapping.action(state)
        return np.clip((1.0 - self._weight) * proposed + self._weight * human, -1.0, 1.0)

    def close(self) -> None:
        """Closes the device (and the viewer a ``WatchedDevice`` holds)."""
        self.device.close()

    def _safe_stop(self, reason: str) -> np.ndarray:
        if not self.disconnected:
            self.disconnected = True
            self.message = (f"{self.device.name} disconnected mid-episode ({reason}): holding "
                            "the pose (zero motion) until it answers again")
            log.error(self.message)
        self._weight = 1.0  # once it answers, the person has control and hands it back
        return np.zeros(6)


# ---------------------------------------------------------------------------- SpaceMouse

SPACEMOUSE_VENDOR_IDS = (0x046D, 0x256F)  # Logitech (older 3Dconnexion devices), 3Dconnexion
SPACEMOUSE_FULL_SCALE = 350.0  # device units at full deflection (HID reports, +-350)


def spacemouse_mapping(*, deadband: float = 30.0, speed: float = 1.0,
                       handover_steps: int = 3) -> DeviceMapping:
    """A SpaceMouse lying in front of the robot, its cable away from the person.

    The 3Dconnexion HID frame has x to the right, y towards the person and z down, and the
    world frame of our tasks has x to the right, y away from the person and z up, so y and
    z (and their rotations) flip. ``speed`` is the action at full deflection (1.0: the
    controller's maximum, 1 cm and 0.1 rad per step). Defaults: a dead-band of 30 units
    (9% of the range: a resting hand does not take over).
    """
    scale = speed / (SPACEMOUSE_FULL_SCALE - deadband)
    return DeviceMapping(deadband=deadband, scale=(scale,) * 6,
                         signs=(1.0, -1.0, -1.0, 1.0, -1.0, -1.0),
                         handover_steps=handover_steps)


class SpaceMouseReports:
    """Parses the HID reports of a 3Dconnexion SpaceMouse into a ``DeviceState``.

    Report 1 holds the translation (x, y, z as little-endian int16), and on newer devices
    (SpaceMouse Compact, Wireless) the rotation too, in the same report (13 bytes); on
    older ones, report 2 holds the rotation. Report 3 holds the buttons as a bit mask.
    """

    def __init__(self, n_buttons: int = 2) -> None:
        self.motion = np.zeros(6)
        self.buttons = (False,) * n_buttons

    def feed(self, report: Sequence[int]) -> None:
        data = bytes(report)
        if not data:
            return
        kind = data[0]
        if kind == 1 and len(data) >= 7:
            self.motion[:3] = np.frombuffer(data[1:7], dtype="<i2")
            if len(data) >= 13:
                self.motion[3:] = np.frombuffer(data[7:13], dtype="<i2")
        elif kind == 2 and len(data) >= 7:
            self.motion[3:] = np.frombuffer(data[1:7], dtype="<i2")
        elif kind == 3:
            mask = int.from_bytes(data[1:], "little")
            self.buttons = tuple(bool(mask >> i & 1) for i in range(len(self.buttons)))

    def state(self) -> DeviceState:
        return DeviceState(motion=self.motion.copy(), buttons=self.buttons)


class SpaceMouse:
    """A 3Dconnexion SpaceMouse read over HID (``hidapi``), without blocking.

    Args:
      path: the HID path of the device; default: the first 3Dconnexion device found.
      hid_module: the ``hid`` module (tests pass a fake one).
    """

    name = "SpaceMouse"

    def __init__(self, path: bytes | None = None, *, hid_module=None) -> None:
        hid = hid_module if hid_module is not None else _import_hid()
        if path is None:
            found = [d for d in hid.enumerate() if d.get("vendor_id") in SPACEMOUSE_VENDOR_IDS]
            if not found:
                raise DeviceUnavailable(
                    "no SpaceMouse found (3Dconnexion vendor ids "
                    f"{', '.join(hex(v) for v in SPACEMOUSE_VENDOR_IDS)}); is it plugged in, "
                    "and may this user read /dev/hidraw* (a udev rule)?")
            path = found[0]["path"]
        self._device = hid.device()
        try:
            self._device.open_path(path)
        except OSError as error:
            raise DeviceUnavailable(f"could not open the SpaceMouse at {path!r}: {error}") \
                from error
        self._device.set_nonblocking(1)
        self._reports = SpaceMouseReports()

    def read(self) -> DeviceState:
        try:
            while True:  # every report that arrived since the last step; the latest wins
                report = self._device.read(64)
                if not report:
                    break
                self._reports.feed(report)
        except (OSError, ValueError) as error:
            raise DeviceDisconnected(f"SpaceMouse read failed: {error}") from error
        return self._reports.state()

    def close(self) -> None:
        self._device.close()


def _import_hid():
    try:
        import hid
    except ImportError as error:
        raise DeviceUnavailable("the SpaceMouse needs hidapi: pip install -e \".[devices]\" "
                          "(and the system's libhidapi / a udev rule for /dev/hidraw*)") \
            from error
    return hid


# ---------------------------------------------------------------------------- keyboard

# GLFW key codes, as MuJoCo's passive viewer passes them to its key callback. The arrows
# and the block above them, because the viewer binds many letters to its own toggles.
GLFW_KEYS = {"up": 265, "down": 264, "left": 263, "right": 262, "page_up": 266,
             "page_down": 267, "insert": 260, "delete": 261, "home": 268, "end": 269,
             "[": 91, "]": 93, "enter": 257}
KEYBOARD_BINDINGS: dict[str, tuple[int, float]] = {  # key -> (action axis, direction)
    "up": (0, 1.0), "down": (0, -1.0), "left": (1, 1.0), "right": (1, -1.0),
    "page_up": (2, 1.0), "page_down": (2, -1.0), "insert": (3, 1.0), "delete": (3, -1.0),
    "home": (4, 1.0), "end": (4, -1.0), "[": (5, 1.0), "]": (5, -1.0),
}
KEYBOARD_HOLD_KEY = "enter"  # toggles holding control without moving


def keyboard_mapping(*, speed: float = 0.5, handover_steps: int = 2) -> DeviceMapping:
    """The keyboard's units are 1 per pressed key: a dead-band of 0.5 and ``speed`` the
    action a pressed key gives (0.5: 5 mm per step)."""
    return DeviceMapping(deadband=0.5, scale=(2.0 * speed,) * 6,
                         handover_steps=handover_steps)


class Keyboard:
    """Keys as a device: feed ``on_key(keycode)`` the viewer's key presses.

    A viewer reports presses (and the system's auto-repeat while a key is held), not
    releases, so a press holds its axis at full deflection for ``hold_s``: long enough
    to bridge the gap before auto-repeat starts (0.25-0.6 s on common systems). The
    hold key (Enter) toggles holding control without moving.

    Args:
      bindings: key name -> (action axis, direction); names of ``GLFW_KEYS``.
      hold_s: how long one press holds its axis.
      clock: seconds (tests pass a fake one).
    """

    name = "keyboard"

    def __init__(self, bindings: dict[str, tuple[int, float]] | None = None, *,
                 hold_s: float = 0.6, clock: Callable[[], float] = time.monotonic) -> None:
        bindings = KEYBOARD_BINDINGS if bindings is None else bindings
        unknown = sorted(set(bindings) - set(GLFW_KEYS))
        if unknown:
            raise ValueError(f"unknown keys {unknown}; known: {', '.join(GLFW_KEYS)}")
        self._bindings = {GLFW_KEYS[name]: axis for name, axis in bindings.items()}
        self._hold_code = GLFW_KEYS[KEYBOARD_HOLD_KEY]
        self._hold_s = hold_s
        self._clock = clock
        self._pressed: dict[int, float] = {}  # keycode -> time of its last press
        self._holding = False
        self._lock = threading.Lock()  # the viewer calls on_key from its own thread

    def on_key(self, keycode: int) -> None:
        with self._lock:
            if keycode == self._hold_code:
                self._holding = not self._holding
            elif keycode in self._bindings:
                self._pressed[keycode] = self._clock()

    def read(self) -> DeviceState:
        now = self._clock()
        motion = np.zeros(6)
        with self._lock:
            for code, pressed_at in self._pressed.items():
                if now - pressed_at <= self._hold_s:
                    axis, direction = self._bindings[code]
                    motion[axis] += direction
            holding = self._holding
        return DeviceState(motion=np.clip(motion, -1.0, 1.0), buttons=(holding,))

    def close(self) -> None:
        pass


# ---------------------------------------------------------------------------- gamepad

def gamepad_mapping(*, deadband: float = 0.15, speed: float = 0.7,
                    handover_steps: int = 3) -> DeviceMapping:
    """A gamepad's axes run over [-1, 1]; sticks drift at rest, hence a 0.15 dead-band.
    ``speed`` is the action at full deflection."""
    return DeviceMapping(deadband=deadband, scale=(speed / (1.0 - deadband),) * 6,
                         handover_steps=handover_steps)


class Gamepad:
    """A gamepad through pygame's SDL joystick API (``pip install -e ".[gamepad]"``), in
    the standard (Xbox) layout: left stick moves in x / y, the triggers up (right) and
    down (left), the right stick tilts about x / y, the shoulder buttons turn about z.
    Any face button (A, B, X, Y) takes over holding still.

    Args:
      index: which joystick.
      pygame_module: the ``pygame`` module (tests pass a fake one).
    """

    name = "gamepad"
    AXES = {"left_x": 0, "left_y": 1, "left_trigger": 2, "right_x": 3, "right_y": 4,
            "right_trigger": 5}
    BUTTONS = {"a": 0, "b": 1, "x": 2, "y": 3, "left_shoulder": 4, "right_shoulder": 5}

    def __init__(self, index: int = 0, *, pygame_module=None) -> None:
        if pygame_module is None:
            try:
                import pygame as pygame_module
            except ImportError as error:
                raise DeviceUnavailable('the gamepad needs pygame: pip install -e ".[gamepad]"') \
                    from error
        self._pygame = pygame_module
        self._pygame.joystick.init()
        if self._pygame.joystick.get_count() <= index:
            raise DeviceUnavailable(f"no gamepad {index} found "
                                    f"({self._pygame.joystick.get_count()} connected)")
        self._stick = self._pygame.joystick.Joystick(index)
        self._stick.init()

    def read(self) -> DeviceState:
        try:
            self._pygame.event.pump()
            if not self._stick.get_init():
                raise DeviceDisconnected("the gamepad was disconnected")
            axis, button = self._stick.get_axis, self._stick.get_button
            a, b = self.AXES, self.BUTTONS
            trigger = lambda name: (axis(a[name]) + 1.0) / 2.0  # noqa: E731 - rests at -1
            motion = np.array([
                axis(a["left_x"]), -axis(a["left_y"]),
                trigger("right_trigger") - trigger("left_trigger"),
                -axis(a["right_y"]), axis(a["right_x"]),
                float(button(b["right_shoulder"])) - float(button(b["left_shoulder"]))])
            buttons = tuple(bool(button(b[name])) for name in ("a", "b", "x", "y"))
        except self._pygame.error as error:
            raise DeviceDisconnected(f"gamepad read failed: {error}") from error
        return DeviceState(motion=motion, buttons=buttons)

    def close(self) -> None:
        self._stick.quit()


__all__ = ["AXES", "Device", "DeviceDisconnected", "DeviceUnavailable", "DeviceMapping", "DeviceOperator",
           "DeviceState", "GLFW_KEYS", "Gamepad", "KEYBOARD_BINDINGS", "Keyboard", "SpaceMouse",
           "SpaceMouseReports", "gamepad_mapping", "keyboard_mapping", "spacemouse_mapping"]
