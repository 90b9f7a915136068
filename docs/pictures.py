"""Writes every picture the README and the docs show, into docs/images:

- peg_overview.png, peg_wrist_left.png: ``peg_in_hole_easy`` at the reset of the first
  evaluation configuration of seed 0, from the scene camera and the left wrist camera
  (``reshil render``);
- policy_cameras.png: what a pixel policy sees on every task (``obs=pixels``, 84 x 84):
  each camera of the task at the reset of the first evaluation configuration of seed 0 and
  at the end of the expert's episode from it (``reshil render --size 84``), shown 2x;
- video_frame.png: two frames of an evaluation video (``reshil eval --video``) of the
  random policy with the simulated operator on that configuration: one while the policy
  drives, one while the operator has taken over (framed in red).

    python docs/pictures.py
"""

from __future__ import annotations

import argparse
import pathlib
import shutil
import sys
import tempfile

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
IMAGES = ROOT / "docs" / "images"
TASK = "peg_in_hole_easy"


def scene(out: pathlib.Path) -> list[pathlib.Path]:
    from reshil import task_tools

    with tempfile.TemporaryDirectory() as folder:
        task_tools.render_scene(TASK, seed=0, out=folder, size=256)
        written = []
        for camera, name in (("overview", "peg_overview.png"),
                             ("wrist_left", "peg_wrist_left.png")):
            shutil.copyfile(pathlib.Path(folder) / f"{camera}_reset.png", out / name)
            written.append(out / name)
    return written


def policy_cameras(out: pathlib.Path, size: int = 84, zoom: int = 2) -> pathlib.Path:
    from matplotlib import image
    from PIL import Image

    from reshil import files, task_tools, tasks

    rows, width = [], 0
    with tempfile.TemporaryDirectory() as folder:
        for task in tasks.task_names():
            where = pathlib.Path(folder) / task
            task_tools.render_scene(task, seed=0, out=where, size=size)
            cameras = list(tasks.load(task).task.cameras)
            tiles = [image.imread(where / f"{camera}_{moment}.png")[..., :3]
                     for moment in ("reset", "end") for camera in cameras]
            rows.append(np.concatenate(tiles, axis=1))
            width = max(width, rows[-1].shape[1])
    padded = [np.pad(row, ((0, 4), (0, width - row.shape[1]), (0, 0)), constant_values=1.0)
              for row in rows]
    picture = (np.concatenate(padded, axis=0) * 255).astype(np.uint8)
    picture = picture.repeat(zoom, axis=0).repeat(zoom, axis=1)
    path = out / "policy_cameras.png"
    staging = files.staging_path(path)
    Image.fromarray(picture).save(staging, format="png")
    staging.replace(path)
    return path


def video_frame(out: pathlib.Path) -> pathlib.Path:
    from PIL import Image

    from reshil import files, task_tools, video

    with tempfile.TemporaryDirectory() as folder:
        summary = task_tools.evaluate(TASK, "random", episodes=1, seed=0, operator="sim",
                                      video=folder, video_episodes=1)
        frames = video.read_mp4(summary["videos"][0])
    red = np.array(video.OPERATOR_RED)
    framed = [index for index, frame in enumerate(frames)
              if np.abs(frame[1, frames.shape[2] // 2].astype(int) - red).max() < 40]
    if not framed:
        raise RuntimeError("the operator never took over in the filmed episode")
    picture = np.concatenate([frames[max(framed[0] - 3, 0)], frames[framed[0] + 1]], axis=0)
    path = out / "video_frame.png"
    staging = files.staging_path(path)
    Image.fromarray(picture).save(staging, format="png")
    staging.replace(path)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default=str(IMAGES),
                        help="folder to write them to (default: docs/images)")
    args = parser.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for path in [*scene(out), policy_cameras(out), video_frame(out)]:
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
