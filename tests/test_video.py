"""Episode videos: an evaluation, a takeover, a run's final policy and a demonstration
filmed as MP4s and read back."""

from __future__ import annotations

import json

import numpy as np
import pytest

from reshil import cli, demos, task_tools, video

SIZE = 160  # the default tile


def _frames_expected(steps: int) -> int:
    """The reset, one frame per step, and the outcome held on screen."""
    return 1 + steps + int(round(video.HOLD_S * video.CONTROL_HZ))


def test_an_evaluation_video_has_a_frame_per_step_and_marks_the_takeovers(tmp_path):
    """The random policy with the simulated operator: it takes over, so some frames have
    the red border; the file reads back with one frame per step, the cameras side by
    side; filming leaves the episodes as they were."""
    kwargs = {"episodes": 1, "seed": 0, "operator": "sim"}
    filmed = task_tools.evaluate("peg_in_hole_easy", "random", **kwargs, video=tmp_path)
    plain = task_tools.evaluate("peg_in_hole_easy", "random", **kwargs)
    assert {k: v for k, v in filmed.items() if k != "videos"} == plain
    assert plain["episodes_taken_over"] == 1
    (path,) = filmed["videos"]
    frames = video.read_mp4(path)
    env = task_tools.load("peg_in_hole_easy")
    cameras = len(video.camera_ids(env))
    env.close()
    assert frames.shape[1:] == (SIZE + video.STRIP, SIZE * cameras, 3)
    assert plain["success_rate"] == 1.0  # the operator brings this one home
    assert frames.shape[0] == _frames_expected(round(plain["mean_cycle_time_s"] * 7))
    red = np.array(video.OPERATOR_RED)
    # the border's colour survives H.264 within a few levels
    bordered = [np.abs(frame[1, SIZE // 2].astype(int) - red).max() < 40 for frame in frames]
    assert any(bordered) and not all(bordered)
    assert not bordered[0]  # the reset frame: nobody has acted


def test_write_mp4_is_atomic_and_refuses_no_frames(tmp_path):
    path = tmp_path / "empty.mp4"
    with pytest.raises(ValueError, match="no frames"):
        video.write_mp4([], path)
    assert list(tmp_path.iterdir()) == []  # no half file, no staging file
    frames = [np.full((32, 48, 3), value, np.uint8) for value in (0, 128, 255)]
    video.write_mp4(frames, path)
    back = video.read_mp4(path)
    assert back.shape == (3, 32, 48, 3)
    assert np.abs(back.astype(int) - np.stack(frames)).max() <= 3


def test_a_run_films_its_final_policy_and_eval_films_a_run(tiny, tmp_path, capsys):
    run = tmp_path / "run"
    overrides = [item for item in tiny if not item.startswith("evaluation.videos=")]
    code = cli.main(["train", "res_hil", *overrides, "evaluation.videos=1", "--out", str(run),
                     "--quiet"])
    assert code == 0
    (final,) = sorted((run / "videos").iterdir())
    assert final.suffix == ".mp4" and video.read_mp4(final).shape[0] > \
        _frames_expected(0)
    capsys.readouterr()
    assert cli.main(["eval", "--policy", f"run:{run}", "--video", str(tmp_path / "eval"),
                     "--video-episodes", "2", "--json", "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert len(summary["videos"]) == 2
    # the same policy on the same first configuration: the same film as the run's own
    first = video.read_mp4(summary["videos"][0])
    assert first.shape == video.read_mp4(final).shape


def test_demos_show_replays_an_episode_as_it_was_recorded(tmp_path, capsys):
    dataset = tmp_path / "demos"
    demos.collect("peg_in_hole_easy", episodes=2, seed=3, out=dataset)
    data, _ = demos.load_dataset(dataset)
    steps = int((data["episode"] == 1).sum())
    assert cli.main(["demos", "show", str(dataset), "--episode", "1",
                     "--out", str(tmp_path / "one.mp4")]) == 0
    assert "replayed in the simulator" in capsys.readouterr().out
    assert video.read_mp4(tmp_path / "one.mp4").shape[0] == _frames_expected(steps)


def test_demos_show_refuses_what_it_cannot_film(tmp_path, capsys):
    dataset = tmp_path / "demos"
    demos.collect("peg_in_hole_easy", episodes=1, seed=0, out=dataset)
    with pytest.raises(SystemExit):
        cli.main(["demos", "show", str(dataset), "--episode", "1", "--out",
                  str(tmp_path / "x.mp4")])
    assert "holds episodes 0..0, not 1" in capsys.readouterr().err
    metadata = json.loads((dataset / "metadata.json").read_text())
    del metadata["episode_attempts"]  # as a dataset collected before it was kept
    (dataset / "metadata.json").write_text(json.dumps(metadata))
    with pytest.raises(SystemExit):
        cli.main(["demos", "show", str(dataset), "--out", str(tmp_path / "x.mp4")])
    assert "episode_attempts" in capsys.readouterr().err
    assert not (tmp_path / "x.mp4").exists()
