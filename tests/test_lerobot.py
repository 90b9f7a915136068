"""LeRobotDataset export and import: the round trip gives the same transitions, cameras
come back as frames, missing columns are filled as documented, an imported dataset makes
a base policy that evaluates, and a run's takeover episodes export."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

pa = pytest.importorskip("pyarrow")  # the lerobot extra (installed by the dev extra)
import pyarrow.parquet as pq  # noqa: E402

from reshil import base_policy, cli, demos, files, lerobot, run_folder, task_tools  # noqa: E402
from reshil.tasks import SUCCESS_REWARD  # noqa: E402

from conftest import TINY_ACT  # noqa: E402

TASK = "peg_in_hole_easy"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("demos") / "easy"
    demos.collect(TASK, episodes=3, seed=0, out=path)
    return path


def _same(a, b) -> None:
    assert sorted(map(str, a.keys(True, True))) == sorted(map(str, b.keys(True, True)))
    for key in a.keys(True, True):
        assert a.get(key).dtype == b.get(key).dtype, key
        assert torch.equal(a.get(key), b.get(key)), key


def test_the_round_trip_gives_the_same_transitions(dataset, tmp_path):
    exported = lerobot.export_dataset(dataset, tmp_path / "lerobot")
    info = json.loads((exported / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 7
    assert info["total_episodes"] == 3
    frames = pq.read_table(exported / lerobot.DATA_FILE)
    assert {"observation.state", "action", "next.reward", "next.done", "timestamp",
            "frame_index", "episode_index", "index", "task_index"} <= set(frames.column_names)
    assert frames.num_rows == info["total_frames"]
    episodes = pq.read_table(exported / lerobot.EPISODES_FILE).to_pylist()
    assert [row["length"] for row in episodes] == [
        int((demos.load_dataset(dataset)[0]["episode"] == e).sum()) for e in range(3)]
    path, metadata = lerobot.import_dataset(exported, tmp_path / "back", task=TASK)
    original, saved = demos.load_dataset(dataset)
    back, _ = demos.load_dataset(path)
    _same(original.to_tensordict(), back.to_tensordict())
    assert metadata["observation_keys"] == saved["observation_keys"]
    # drawn from no seeded configuration stream: no seed, and no replay in the simulator
    assert metadata["seed"] is None and demos.summary(path)["seed"] is None
    with pytest.raises(files.DataFileError, match="does not record where each episode"):
        demos.film(path, 0, tmp_path / "episode.mp4")


def test_missing_columns_are_filled_and_columns_are_mapped(dataset, tmp_path):
    """A dataset with its state under another name and no next observation, reward or
    done: the next frame's observation (the last frame's own), the success reward on the
    last step, done there."""
    exported = lerobot.export_dataset(dataset, tmp_path / "lerobot")
    table = pq.read_table(exported / lerobot.DATA_FILE)
    table = table.drop_columns(["next.observation.state", "next.reward", "next.done"])
    table = table.rename_columns(["observation.environment_state" if name ==
                                  "observation.state" else name for name in table.column_names])
    pq.write_table(table, exported / lerobot.DATA_FILE)
    with pytest.raises(ValueError, match="no 'observation.state' column"):
        lerobot.import_dataset(exported, tmp_path / "x", task=TASK)
    path, _ = lerobot.import_dataset(exported, tmp_path / "back", task=TASK,
                                     key_map={"observation": "observation.environment_state"})
    original, _ = demos.load_dataset(dataset)
    back, _ = demos.load_dataset(path)
    last = original["next", "done"].reshape(-1)
    assert torch.equal(back["observation"], original["observation"])
    assert torch.equal(back["next", "observation"][~last], original["next", "observation"][~last])
    assert torch.equal(back["next", "observation"][last], original["observation"][last])
    assert torch.equal(back["next", "done"], original["next", "done"])
    assert back["next", "reward"].reshape(-1).tolist() == [
        SUCCESS_REWARD if end else 0.0 for end in last.tolist()]


def test_cameras_come_back_as_frames_and_show(dataset, tmp_path, capsys):
    original, metadata = demos.load_dataset(dataset)
    data = original.to_tensordict()
    n = data.shape[0]
    ramp = torch.linspace(0, 255, 32).to(torch.uint8)
    # smooth pictures that move over time (what a codec keeps within a few levels)
    images = {camera: (ramp[None, :, None, None] + torch.arange(n)[:, None, None, None] * 3
                       + offset).clamp(0, 255).to(torch.uint8).expand(n, 32, 32, 3).clone()
              for camera, offset in (("wrist_left", 0), ("wrist_right", 40))}
    data.set("images", images)
    with_cameras = demos.save_dataset(tmp_path / "cams", data, metadata)
    exported = lerobot.export_dataset(with_cameras, tmp_path / "lerobot")
    info = json.loads((exported / "meta" / "info.json").read_text())
    assert info["features"]["observation.images.wrist_left"]["dtype"] == "video"
    path, metadata = lerobot.import_dataset(exported, tmp_path / "back", task=TASK)
    assert metadata["demonstrator"]["cameras"] == ["wrist_left", "wrist_right"]
    back, _ = demos.load_dataset(path)
    for camera, frames in images.items():
        got = back["images", camera]
        assert got.shape == frames.shape and got.dtype == torch.uint8
        assert (got.int() - frames.int()).abs().float().mean() < 3.0
    assert cli.main(["demos", "show", str(path), "--episode", "2", "--out",
                     str(tmp_path / "two.mp4")]) == 0
    assert "its camera frames" in capsys.readouterr().out
    from reshil import video

    steps = int((back["episode"] == 2).sum())
    assert video.read_mp4(tmp_path / "two.mp4").shape == (steps, 32, 64, 3)


def test_an_imported_dataset_pretrains_a_base_that_evaluates(dataset, tmp_path, capsys):
    exported = tmp_path / "lerobot"
    assert cli.main(["demos", "export-lerobot", str(dataset), "--out", str(exported)]) == 0
    assert cli.main(["demos", "import-lerobot", str(exported), "--task", TASK,
                     "--out", str(tmp_path / "back")]) == 0
    data, metadata = demos.load_dataset(tmp_path / "back")
    checkpoint = base_policy.save_checkpoint(tmp_path / "act.pt",
                                             base_policy.pretrain(data, metadata, TINY_ACT))
    summary = task_tools.evaluate(TASK, f"base:{checkpoint}", episodes=1, seed=0)
    assert summary["episodes"] == 1 and 0.0 <= summary["success_rate"] <= 1.0


def test_what_cannot_be_imported_is_a_clear_error(dataset, tmp_path, monkeypatch):
    exported = lerobot.export_dataset(dataset, tmp_path / "lerobot")
    with pytest.raises(ValueError, match="has 1 entries; .*state observation has 28"):
        lerobot.import_dataset(exported, tmp_path / "x", task=TASK,
                               key_map={"observation": "timestamp"})
    with pytest.raises(ValueError, match="observation and action both name"):
        lerobot.import_dataset(exported, tmp_path / "x", task=TASK,
                               key_map={"observation": "action"})
    with pytest.raises(ValueError, match="unknown key_map part 'state'"):
        lerobot.import_dataset(exported, tmp_path / "x", task=TASK, key_map={"state": "a"})
    info_file = exported / "meta" / "info.json"
    info = json.loads(info_file.read_text())
    info_file.write_text(json.dumps({**info, "fps": 30}))
    with pytest.raises(ValueError, match="recorded at 30 fps"):
        lerobot.import_dataset(exported, tmp_path / "x", task=TASK)
    info_file.write_text(json.dumps({**info, "codebase_version": "v2.1"}))
    with pytest.raises(ValueError, match="this reads v3"):
        lerobot.import_dataset(exported, tmp_path / "x", task=TASK)
    with pytest.raises(FileExistsError):
        lerobot.export_dataset(dataset, exported)
    import builtins

    real_import = builtins.__import__

    def without_pyarrow(name, *args, **kwargs):
        if name.startswith("pyarrow"):
            raise ImportError(name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", without_pyarrow)
    with pytest.raises(ValueError, match=r'pip install "reshil\[lerobot\]"'):
        lerobot.export_dataset(dataset, tmp_path / "y")
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_a_runs_takeover_episodes_export(tiny, tmp_path):
    run = tmp_path / "run"
    overrides = [item for item in tiny if not item.startswith("budget_transitions_override")]
    assert cli.main(["train", "res_hil", *overrides, "budget_transitions_override=210",
                     "--out", str(run), "--quiet"]) == 0
    path, episodes = lerobot.export_interventions(run, tmp_path / "takeovers")
    frames = pq.read_table(path / lerobot.DATA_FILE).to_pydict()
    assert episodes >= 1 and len(set(frames["episode_index"])) == episodes
    for episode in range(episodes):
        rows = [i for i, e in enumerate(frames["episode_index"]) if e == episode]
        assert any(frames["intervention"][i] for i in rows)  # each has a takeover
        assert frames["next.done"][rows[-1]] and not any(frames["next.done"][i]
                                                         for i in rows[:-1])
    # where the operator acted, the executed action is the operator's
    acted = np.array(frames["intervention"])
    assert np.allclose(np.array(frames["action"])[acted], np.array(frames["action.human"])[acted])
    state, _ = run_folder.RunFolder(run).load_checkpoint()
    assert sum(len(frames["index"]) for _ in [0]) <= state["counters"]["transitions"]


def test_only_whole_episodes_of_a_ring_buffer_are_exported():
    done = torch.tensor([0, 1, 0, 0, 1, 1, 0, 0], dtype=torch.bool)
    # oldest first: episodes end at rows 1, 4 and 5; rows 6-7 are still running
    assert lerobot.whole_episodes(done, full=False) == [slice(0, 2), slice(2, 5), slice(5, 6)]
    # a full buffer's oldest episode may have lost its first steps to the newest rows
    assert lerobot.whole_episodes(done, full=True) == [slice(2, 5), slice(5, 6)]
    assert lerobot.whole_episodes(torch.zeros(4, dtype=torch.bool), full=False) == []
