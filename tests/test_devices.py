"""Device operators from recorded or fake event streams: dead-band, take-over and release,
scaling, handover, a disconnect mid-episode, the SpaceMouse's HID reports, the keyboard's
keys, and the viewer-watching wrapper (the window's logic, without a window)."""

from __future__ import annotations

import os
import shutil
import struct
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from reshil import keys, tasks
from reshil.devices import (DeviceDisconnected, DeviceMapping, DeviceOperator, DeviceState,
                            DeviceUnavailable, GLFW_KEYS, Keyboard, SpaceMouse,
                            SpaceMouseReports, keyboard_mapping, spacemouse_mapping)
from reshil.teleop import WatchedDevice
from reshil.transforms import InterventionTransform

PROPOSED = np.full(6, 0.3)


class Replay:
    """A device replaying a list of readings; an exception in the list is raised."""

    name = "replay"

    def __init__(self, readings) -> None:
        self.readings = list(readings)

    def read(self) -> DeviceState:
        reading = self.readings.pop(0)
        if isinstance(reading, Exception):
            raise reading
        return reading

    def close(self) -> None:
        pass


def at(*motion, buttons=()) -> DeviceState:
    return DeviceState(motion=np.array(motion, dtype=float), buttons=tuple(buttons))


REST = at(0, 0, 0, 0, 0, 0)
MAPPING = DeviceMapping(deadband=10.0, scale=(0.01,) * 6, handover_steps=1)


def run(operator, n):
    return [operator(None, PROPOSED) for _ in range(n)]


def test_motion_inside_the_deadband_leaves_the_policy_in_control():
    operator = DeviceOperator(Replay([REST, at(10, -10, 5, 0, 0, 9.9)]), MAPPING)
    assert run(operator, 2) == [None, None]
    assert not operator.in_control


def test_motion_beyond_the_deadband_takes_over_and_release_hands_back():
    stream = [REST, at(30, 0, 0, 0, 0, 0), at(0, -60, 0, 0, 0, 0), REST, REST]
    operator = DeviceOperator(Replay(stream), MAPPING)
    out = run(operator, 5)
    assert out[0] is None and out[3] is None and out[4] is None
    # (|v| - deadband) * scale, from zero at the dead-band's edge
    np.testing.assert_allclose(out[1], [0.2, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(out[2], [0, -0.5, 0, 0, 0, 0])


def test_a_button_alone_takes_over_and_holds_still():
    operator = DeviceOperator(Replay([at(0, 0, 0, 0, 0, 0, buttons=(False, True)), REST]),
                              MAPPING)
    held, released = run(operator, 2)
    np.testing.assert_array_equal(held, np.zeros(6))
    assert released is None


def test_scaling_is_clipped_to_the_action_bounds():
    operator = DeviceOperator(Replay([at(1000, -1000, 0, 0, 0, 0)]), MAPPING)
    np.testing.assert_array_equal(run(operator, 1)[0], [1, -1, 0, 0, 0, 0])


def test_spacemouse_mapping_full_deflection_is_the_speed_and_flips_y_and_z():
    mapping = spacemouse_mapping(deadband=30.0, speed=0.8)
    action = mapping.action(at(350, 350, 350, 350, 350, 350))
    np.testing.assert_allclose(action, [0.8, -0.8, -0.8, 0.8, -0.8, -0.8])
    np.testing.assert_allclose(mapping.action(at(30, 0, 0, 0, 0, 0)), np.zeros(6))


def test_the_handover_cross_fades_in_and_out_by_equal_steps():
    push = at(110, 0, 0, 0, 0, 0)  # human action +1.0 on x
    mapping = DeviceMapping(deadband=10.0, scale=(0.01,) * 6, handover_steps=4)
    operator = DeviceOperator(Replay([push] * 5 + [REST] * 4), mapping)
    out = run(operator, 9)
    human = np.array([1.0, 0, 0, 0, 0, 0])
    weights = [0.25, 0.5, 0.75, 1.0, 1.0]  # taking over
    for weight, action in zip(weights, out[:5]):
        np.testing.assert_allclose(action, (1 - weight) * PROPOSED + weight * human)
    for weight, action in zip([0.75, 0.5, 0.25], out[5:8]):  # releasing: device at rest
        np.testing.assert_allclose(action, (1 - weight) * PROPOSED)
    assert out[8] is None
    # no step change at take-over: from the policy's action, a quarter of the gap per step
    executed = np.array([PROPOSED, *out[:4]])
    np.testing.assert_allclose(np.diff(executed, axis=0), np.tile((human - PROPOSED) / 4, (4, 1)))


def test_a_disconnect_mid_episode_holds_the_pose_with_one_clear_message(caplog):
    stream = [at(60, 0, 0, 0, 0, 0), DeviceDisconnected("USB unplugged"),
              DeviceDisconnected("USB unplugged"), REST, REST]
    operator = DeviceOperator(Replay(stream), MAPPING)
    with caplog.at_level("ERROR", logger="reshil.devices"):
        out = run(operator, 5)
    np.testing.assert_array_equal(out[1], np.zeros(6))  # hold: no motion, still flagged
    np.testing.assert_array_equal(out[2], np.zeros(6))
    assert operator.disconnected is False  # answered again at step 4
    assert out[3] is None and out[4] is None  # at rest after reconnecting: handed back
    errors = [r for r in caplog.records if r.levelname == "ERROR"]
    assert len(errors) == 1 and "disconnected mid-episode" in errors[0].getMessage()
    assert "USB unplugged" in operator.message and "holding the pose" in operator.message


def test_a_non_finite_reading_is_a_disconnect_never_an_action():
    operator = DeviceOperator(Replay([at(np.nan, 0, 0, 0, 0, 0)]), MAPPING)
    np.testing.assert_array_equal(run(operator, 1)[0], np.zeros(6))
    assert operator.disconnected


def test_random_streams_never_leave_the_bounds_or_give_a_nan():
    rng = np.random.default_rng(0)
    readings = []
    for _ in range(2000):
        kind = rng.integers(6)
        if kind == 0:
            readings.append(DeviceDisconnected("flaky"))
        elif kind == 1:
            readings.append(at(*rng.choice([np.nan, np.inf, -np.inf, 1e9], 6)))
        else:
            readings.append(at(*rng.normal(0, 200, 6), buttons=tuple(rng.random(2) < 0.1)))
    mapping = DeviceMapping(deadband=30.0, scale=(0.004,) * 6, handover_steps=3)
    operator = DeviceOperator(Replay(readings), mapping)
    for _ in range(2000):
        action = operator(None, rng.uniform(-1, 1, 6))
        if action is not None:
            assert np.all(np.isfinite(action)) and np.all(np.abs(action) <= 1.0)


def test_mapping_rejects_bad_parameters():
    with pytest.raises(ValueError, match="deadband"):
        DeviceMapping(deadband=-1.0, scale=(1.0,) * 6)
    with pytest.raises(ValueError, match="one entry per action axis"):
        DeviceMapping(deadband=1.0, scale=(1.0,) * 5)
    with pytest.raises(ValueError, match="signs"):
        DeviceMapping(deadband=1.0, scale=(1.0,) * 6, signs=(1, 1, 1, 1, 1, 0.5))


# ---------------------------------------------------------------------------- SpaceMouse

def report(kind: int, *values: int) -> list[int]:
    return [kind, *struct.pack(f"<{len(values)}h", *values)]


def test_spacemouse_reports_parse_translation_rotation_and_buttons():
    parser = SpaceMouseReports()
    parser.feed(report(1, 100, -200, 300))  # older devices: translation only ...
    parser.feed(report(2, -1, 2, -350))  # ... then rotation in report 2
    parser.feed([3, 0b10])
    state = parser.state()
    np.testing.assert_array_equal(state.motion, [100, -200, 300, -1, 2, -350])
    assert state.buttons == (False, True)
    parser.feed(report(1, 5, 6, 7, 8, 9, 10))  # newer devices: all six in report 1
    np.testing.assert_array_equal(parser.state().motion, [5, 6, 7, 8, 9, 10])


class FakeHid:
    """The ``hid`` module with one SpaceMouse whose reports are scripted."""

    def __init__(self, reports, vendor_id=0x256F) -> None:
        self.reports, self.vendor_id = reports, vendor_id

    def enumerate(self):
        return [{"vendor_id": self.vendor_id, "path": b"/dev/hidraw7"}]

    def device(self):
        fake = self

        class Device:
            def open_path(self, path):
                assert path == b"/dev/hidraw7"

            def set_nonblocking(self, flag):
                pass

            def read(self, size):
                item = fake.reports.pop(0) if fake.reports else []
                if isinstance(item, Exception):
                    raise item
                return item

            def close(self):
                pass

        return Device()


def test_spacemouse_over_fake_hid_takes_over_and_a_read_error_is_a_safe_stop():
    reports = [report(1, 0, 0, 5, 0, 0, 0), [],  # step 1: at rest (inside the dead-band)
               report(1, 0, 0, 190, 0, 0, 0), [],  # step 2: pushed down 190 units
               OSError("read error")]  # step 3: unplugged
    mouse = SpaceMouse(hid_module=FakeHid(reports))
    operator = DeviceOperator(mouse, spacemouse_mapping(deadband=30.0, handover_steps=1))
    out = run(operator, 3)
    assert out[0] is None
    np.testing.assert_allclose(out[1], [0, 0, -160 / 320, 0, 0, 0])  # z down in the world
    np.testing.assert_array_equal(out[2], np.zeros(6))
    assert operator.disconnected and "read error" in operator.message


def test_no_spacemouse_is_a_clear_error():
    with pytest.raises(DeviceUnavailable, match="no SpaceMouse found"):
        SpaceMouse(hid_module=FakeHid([], vendor_id=0x1234))


# ---------------------------------------------------------------------------- keyboard

class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_a_key_press_holds_its_axis_for_hold_s_and_enter_toggles_holding():
    clock = Clock()
    keyboard = Keyboard(hold_s=0.5, clock=clock)
    keyboard.on_key(GLFW_KEYS["up"])
    keyboard.on_key(GLFW_KEYS["right"])
    np.testing.assert_array_equal(keyboard.read().motion, [1, -1, 0, 0, 0, 0])
    clock.now = 0.5
    np.testing.assert_array_equal(keyboard.read().motion, [1, -1, 0, 0, 0, 0])
    clock.now = 0.51  # no auto-repeat came: released
    np.testing.assert_array_equal(keyboard.read().motion, np.zeros(6))
    keyboard.on_key(GLFW_KEYS["enter"])
    assert keyboard.read().buttons == (True,)
    keyboard.on_key(GLFW_KEYS["enter"])
    assert keyboard.read().buttons == (False,)
    keyboard.on_key(ord("W"))  # unbound keys are the viewer's, not ours
    np.testing.assert_array_equal(keyboard.read().motion, np.zeros(6))


def test_keyboard_operator_moves_at_the_key_speed_and_releases_after_the_hold():
    clock = Clock()
    keyboard = Keyboard(hold_s=0.3, clock=clock)
    operator = DeviceOperator(keyboard, keyboard_mapping(speed=0.5, handover_steps=1))
    assert operator(None, PROPOSED) is None
    keyboard.on_key(GLFW_KEYS["page_down"])
    np.testing.assert_allclose(operator(None, PROPOSED), [0, 0, -0.5, 0, 0, 0])
    clock.now = 1.0
    assert operator(None, PROPOSED) is None


def test_unknown_key_names_are_refused():
    with pytest.raises(ValueError, match="unknown keys"):
        Keyboard({"f13": (0, 1.0)})


# ---------------------------------------------------------------------------- viewer

class FakeViewer:
    def __init__(self) -> None:
        self.running, self.syncs = True, 0

    def is_running(self) -> bool:
        return self.running

    def sync(self) -> None:
        self.syncs += 1

    def close(self) -> None:
        self.running = False


def test_the_viewer_is_synced_before_each_read_and_closing_it_is_a_safe_stop():
    viewer = FakeViewer()
    device = WatchedDevice(Replay([at(60, 0, 0, 0, 0, 0)] * 3), viewer)
    operator = DeviceOperator(device, MAPPING)
    assert operator(None, PROPOSED) is not None and viewer.syncs == 1
    viewer.running = False
    np.testing.assert_array_equal(operator(None, PROPOSED), np.zeros(6))
    assert "viewer window was closed" in operator.message


def test_person_operator_wires_the_keyboard_into_the_viewer_key_callback():
    from reshil import teleop

    opened = {}

    def viewer_factory(physics, key_callback):
        opened["physics"], opened["callback"] = physics, key_callback
        return FakeViewer()

    env = tasks.load("peg_in_hole_easy", seed=0)
    operator = teleop.person_operator("keyboard", env.physics, viewer_factory=viewer_factory)
    assert opened["physics"] is env.physics
    assert operator(None, PROPOSED) is None
    opened["callback"](GLFW_KEYS["up"])  # what the viewer thread calls on a key press
    assert operator(None, PROPOSED)[0] > PROPOSED[0]
    env.close()


# ---------------------------------------------------------------------------- in the loop

def test_a_device_operator_drives_a_task_through_the_intervention_transform():
    env = tasks.make_env("peg_in_hole_easy", seed=0)
    stream = [REST, at(110, 0, 0, 0, 0, 0), at(110, 0, 0, 0, 0, 0), REST]
    env.append_transform(InterventionTransform([DeviceOperator(Replay(stream), MAPPING)]))
    td = env.reset()
    flags, executed = [], []
    for _ in range(4):
        td["action"] = torch.full((6,), 0.3)
        td = env.step(td)
        flags.append(bool(td["next", keys.INTERVENTION]))
        executed.append(td["next", keys.ACTION_EXECUTED][0].item())
        td = td["next"]
    assert flags == [False, True, True, False]
    np.testing.assert_allclose(executed, [0.3, 1.0, 1.0, 0.3], rtol=1e-6)
    env.close()


# ---------------------------------------------------------------------------- recording

class ExpertHands:
    """A person who moves the device exactly as the scripted expert would act."""

    name = "expert hands"

    def __init__(self, env) -> None:
        import reshil_envs

        self._expert = reshil_envs.make_expert(env)

    def read(self) -> DeviceState:
        return DeviceState(motion=np.asarray(self._expert(), dtype=float))

    def close(self) -> None:
        pass


def test_teleoperated_demos_are_recorded_in_the_scripted_dataset_format(tmp_path):
    from reshil import demos, teleop
    from reshil.realtime import Ticker

    from test_realtime import FakeTime

    clock = FakeTime()
    mapping = DeviceMapping(deadband=0.0, scale=(1.0,) * 6, handover_steps=1)
    path, metadata = teleop.record(
        "peg_in_hole_easy", "keyboard", episodes=2, seed=0, out=tmp_path / "demos",
        make_operator=lambda env: DeviceOperator(ExpertHands(env), mapping),
        ticker=Ticker(7.0, clock=clock.clock, sleep=clock.sleep))
    data, loaded = demos.load_dataset(path)
    assert loaded["episodes"] == loaded["attempts"] == 2  # the expert's hands succeed
    assert loaded["demonstrator"]["kind"] == "person"
    assert loaded["demonstrator"]["device"] == "keyboard"
    assert data.shape[0] == loaded["transitions"] and int(data["episode"].max()) == 1
    assert bool(data["next", "terminated"][-1]) and data["next", "terminated"].sum() == 2
    info = demos.summary(path)  # `reshil demos info` reads it like a scripted dataset
    assert info["episodes"] == 2
    # paced: one tick per step, 1/7 s apart within each episode (resets are not paced)
    steps = data.shape[0]
    assert clock.now == pytest.approx(100.0 + (steps - loaded["attempts"]) / 7)


def test_teleop_without_a_display_is_a_clear_cli_error(monkeypatch, capsys):
    from reshil import cli

    monkeypatch.setenv("DISPLAY", "")
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["teleop", "--task", "peg_in_hole_easy", "--device", "keyboard"])
    assert exit_info.value.code == 2
    assert "needs one: run on a desktop, or under xvfb-run" in capsys.readouterr().err


VIEWER_SCRIPT = r"""
import subprocess, time
import numpy as np
from reshil import tasks, teleop
from reshil.devices import GLFW_KEYS
env = tasks.load("peg_in_hole_easy", seed=0)
env.reset()
operator = teleop.person_operator("keyboard", env.physics)
assert operator(None, np.zeros(6)) is None
time.sleep(1.0)
window = subprocess.run(["xdotool", "search", "--name", "MuJoCo"], capture_output=True,
                        text=True, check=True).stdout.split()[0]
subprocess.run(["xdotool", "windowfocus", window], check=True)
subprocess.run(["xdotool", "key", "Up"], check=True)  # a real X key event
time.sleep(0.3)
action = operator(None, np.zeros(6))
env.step(action)
operator.device.viewer.close()
time.sleep(0.3)
held = operator(None, np.zeros(6))
print("ACTION", action.tolist(), "HELD", held.tolist())
"""


@pytest.mark.skipif(not (shutil.which("Xvfb") and shutil.which("xdotool")),
                    reason="needs Xvfb and xdotool (apt-get install xvfb xdotool)")
def test_the_keyboard_drives_the_real_viewer_on_a_virtual_display(tmp_path):
    display = ":%d" % (90 + os.getpid() % 100)
    server = subprocess.Popen(["Xvfb", display, "-screen", "0", "800x600x24"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(1.0)
        result = subprocess.run([sys.executable, "-c", VIEWER_SCRIPT], capture_output=True,
                                text=True, timeout=120, env={**os.environ, "DISPLAY": display})
    finally:
        server.terminate()
        server.wait()
    assert result.returncode == 0, result.stderr[-2000:]
    line = [row for row in result.stdout.splitlines() if row.startswith("ACTION")][0]
    # Up: +x at the keyboard's default speed, through the take-over cross-fade (2 steps)
    assert "ACTION [0.25, 0.0, 0.0, 0.0, 0.0, 0.0]" in line
    assert line.endswith("HELD [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]")


# ---------------------------------------------------------------------------- gamepad

class FakePygame:
    """The parts of pygame a ``Gamepad`` uses, with one scripted joystick."""

    class error(Exception):
        pass

    def __init__(self, axes, buttons, connected=1) -> None:
        self.axes, self.buttons, self.connected = axes, buttons, connected
        fake = self

        class Joystick:
            def __init__(self, index):
                self.alive = True

            def init(self):
                pass

            def get_init(self):
                return self.alive

            def get_axis(self, i):
                return fake.axes[i]

            def get_button(self, i):
                return fake.buttons[i]

            def quit(self):
                self.alive = False

        class joystick:  # noqa: N801 - pygame's module name
            init = staticmethod(lambda: None)
            get_count = staticmethod(lambda: fake.connected)

        joystick.Joystick = Joystick
        self.joystick = joystick
        self.event = type("event", (), {"pump": staticmethod(lambda: None)})


def test_gamepad_sticks_triggers_and_buttons_map_to_the_six_axes():
    from reshil.devices import Gamepad, gamepad_mapping

    pygame = FakePygame(axes=[0.5, -1.0, -1.0, 0.0, 0.25, 1.0], buttons=[0, 0, 0, 0, 1, 0])
    pad = Gamepad(pygame_module=pygame)
    state = pad.read()
    # left x, -left y, right trigger - left trigger, -right y, right x, RB - LB
    np.testing.assert_allclose(state.motion, [0.5, 1.0, 1.0, -0.25, 0.0, -1.0])
    operator = DeviceOperator(pad, gamepad_mapping(deadband=0.15, speed=0.85,
                                                   handover_steps=1))
    np.testing.assert_allclose(operator(None, PROPOSED),
                               [0.35, 0.85, 0.85, -0.1, 0.0, -0.85])
    pad.close()  # the stick reports itself gone: a safe stop
    np.testing.assert_array_equal(operator(None, PROPOSED), np.zeros(6))
    assert "gamepad was disconnected" in operator.message
    with pytest.raises(DeviceUnavailable, match="no gamepad 0 found"):
        Gamepad(pygame_module=FakePygame([0.0] * 6, [0] * 6, connected=0))
