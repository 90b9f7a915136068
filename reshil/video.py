"""Episode videos: what a policy, an operator or a demonstrator did, as an MP4 to watch.

Each frame puts the task's cameras side by side, at ``size`` pixels square: the scene
camera (``overview``) first, then the wrist cameras and any camera the task adds (the
cameras of ``obs="pixels"``). A strip under them gives the time, and who drives: while the
operator is in control the frame has a red border and the strip names the operator and
why it took over. The last ``HOLD_S`` seconds repeat the final frame with the outcome:
success and its cycle time, or failure and its reason.

Frames are encoded as H.264 at the control rate (7 Hz) with PyAV. TorchRL's
``VideoRecorder`` and ``CSVLogger`` write MP4 through torchcodec, which loads FFmpeg's
shared libraries from the machine (a plain laptop or CI image has none); PyAV's wheels
carry their own FFmpeg, so a ``pip install`` is all a user needs.
"""

from __future__ import annotations

import fractions
import os
import pathlib
from typing import Iterable

import numpy as np

from reshil import files

CONTROL_HZ = 7  # the tasks' control rate, one frame per control step
HOLD_S = 2.0  # how long the outcome stays on screen at the end
STRIP = 24  # pixels: the caption strip under the cameras
BORDER = 4  # pixels: the red frame while the operator drives
SCENE_CAMERA = "overview"
OPERATOR_RED = (220, 40, 40)
SUCCESS_GREEN = (40, 170, 70)


def camera_ids(env) -> dict[str, int]:
    """The cameras a frame shows, by name: the scene camera, then those of the task (the
    wrist cameras first), as MuJoCo camera ids of the composer ``env``'s model."""
    return {SCENE_CAMERA: SCENE_CAMERA, **{
        name: int(env.physics.bind(camera).element_id)
        for name, camera in env.task.cameras.items()}}


class Filmer:
    """Collects the frames of one episode of the composer environment ``env``: call
    ``capture`` after the reset and after every step, then ``finish``."""

    def __init__(self, env, *, size: int = 160, driver: str = "policy") -> None:
        if not 32 <= size <= 480 or size % 2:
            raise ValueError(f"size must be even and in [32, 480] (the offscreen buffer), "
                             f"got {size}")
        self._env = env
        self._size = size
        self._cameras = camera_ids(env)
        self._driver = driver  # who acts while the operator does not
        self.frames: list[np.ndarray] = []

    def capture(self, *, operator: str | None = None) -> None:
        """One frame of the scene now; ``operator``: why the operator drives, None while
        the policy does."""
        physics = self._env.physics
        tiles = [physics.render(self._size, self._size, camera_id=camera)
                 for camera in self._cameras.values()]
        seconds = len(self.frames) / CONTROL_HZ
        if operator is None:
            caption, colour = f"t = {seconds:4.1f} s   {self._driver}", (235, 235, 235)
        else:
            caption, colour = f"t = {seconds:4.1f} s   OPERATOR: {operator}", OPERATOR_RED
        frame = _compose(tiles, caption, colour)
        if operator is not None:
            frame[:BORDER], frame[-BORDER:] = OPERATOR_RED, OPERATOR_RED
            frame[:, :BORDER], frame[:, -BORDER:] = OPERATOR_RED, OPERATOR_RED
        self.frames.append(frame)

    def finish(self, *, success: bool, reason: str = "") -> list[np.ndarray]:
        """The episode's frames with its outcome held on screen for ``HOLD_S`` seconds."""
        if not self.frames:
            raise RuntimeError("no frame was captured")
        steps = len(self.frames) - 1  # the first frame is the reset
        if success:
            text, colour = f"SUCCESS in {steps / CONTROL_HZ:.1f} s", SUCCESS_GREEN
        else:
            text, colour = f"FAILURE: {reason or 'unspecified'}", OPERATOR_RED
        last = _caption(self.frames[-1].copy(), text, colour, banner=True)
        return [*self.frames, *[last] * int(round(HOLD_S * CONTROL_HZ))]


def _compose(tiles: list[np.ndarray], caption: str, colour) -> np.ndarray:
    row = np.concatenate(tiles, axis=1)
    frame = np.concatenate([row, np.zeros((STRIP, row.shape[1], 3), np.uint8)], axis=0)
    return _caption(frame, caption, colour)


def _caption(frame: np.ndarray, text: str, colour, *, banner: bool = False) -> np.ndarray:
    """``text`` in the strip under the cameras; ``banner``: also across the cameras."""
    from PIL import Image, ImageDraw, ImageFont

    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image)
    height = frame.shape[0]
    font = ImageFont.load_default(size=14)
    draw.rectangle((0, height - STRIP, frame.shape[1], height), fill=(20, 20, 20))
    draw.text((8, height - STRIP + 4), text, fill=colour, font=font)
    if banner:
        middle = (height - STRIP) // 2
        draw.rectangle((0, middle - 22, frame.shape[1], middle + 22), fill=(20, 20, 20))
        draw.text((12, middle - 14), text, fill=colour, font=ImageFont.load_default(size=24))
    return np.array(image)  # writable: the operator border is drawn on it


def write_mp4(frames: Iterable[np.ndarray], path: str | pathlib.Path, *,
              fps: float = CONTROL_HZ) -> pathlib.Path:
    """``frames`` (uint8 ``[H, W, 3]``, all one size, H and W even) as an H.264 MP4,
    through a staging file and a rename."""
    import av

    path = files.check_output_file(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    staging = files.staging_path(path)
    count = 0
    try:
        # the staging name does not end in .mp4: the container is named explicitly
        with av.open(str(staging), mode="w", format="mp4") as container:
            stream = None
            for frame in frames:
                if stream is None:
                    height, width = frame.shape[:2]
                    rate = fractions.Fraction(fps).limit_denominator(1001)  # PyAV: a ratio
                    stream = container.add_stream("libx264", rate=rate)
                    stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
                for packet in stream.encode(av.VideoFrame.from_ndarray(
                        np.ascontiguousarray(frame), format="rgb24")):
                    container.mux(packet)
                count += 1
            if stream is None:
                raise ValueError(f"no frames to write to {path}")
            for packet in stream.encode():
                container.mux(packet)
        os.replace(staging, path)
    finally:
        files.remove(staging)
    return path


def read_mp4(path: str | pathlib.Path) -> np.ndarray:
    """The frames of an MP4, uint8 ``[T, H, W, 3]``."""
    import av

    with av.open(str(path)) as container:
        return np.stack([frame.to_ndarray(format="rgb24")
                         for frame in container.decode(video=0)])


def film_name(index: int, success: bool, reason: str = "") -> str:
    """``episode-003-success.mp4``, ``episode-004-failure-time_limit.mp4``."""
    outcome = "success" if success else f"failure-{(reason or 'unspecified').replace(' ', '_')}"
    return f"episode-{index:03d}-{outcome}.mp4"


def failure_reason(env) -> str:
    """Why the composer ``env``'s episode failed, as words: the task's own detail where it
    gives one (``wrong order``), else the failure's name (``time_limit``, ``jam``)."""
    detail = getattr(env.task, "failure_detail", "")
    return detail or env.task.failure.name.lower()


__all__ = ["CONTROL_HZ", "Filmer", "camera_ids", "failure_reason", "film_name", "read_mp4",
           "write_mp4"]
