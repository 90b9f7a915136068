"""Demonstrations: the human-like demonstrator and the on-disk dataset."""

from __future__ import annotations

import dataclasses
import json

import mujoco
import numpy as np
import pytest
import torch

import reshil
import reshil_envs
from reshil import cli, demos
from reshil.tasks import make_env, observation_keys
from reshil_envs import DemonstratorSettings


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("demos") / "easy"
    demos.collect("peg_in_hole_easy", episodes=4, seed=0, out=path)
    return path


def test_dataset_schema_and_episode_boundaries(dataset):
    data, metadata = demos.load_dataset(dataset)
    n = metadata["transitions"]
    assert data.shape == (n,)
    assert data["observation"].shape == (n, 28) and data["action"].shape == (n, 6)
    assert data["observation"].dtype == torch.float32
    ends = data["next", "done"].reshape(-1)
    assert int(ends.sum()) == metadata["episodes"] == 4
    assert bool(ends[-1])
    # each episode's steps count from 0, and its last step is the done one
    for episode in range(4):
        rows = data["episode"] == episode
        assert data["step"][rows].tolist() == list(range(int(rows.sum())))
        assert data["next", "done"][rows].reshape(-1).nonzero().reshape(-1).tolist() == [
            int(rows.sum()) - 1]
    # consecutive rows of an episode chain: next observation is the following observation
    inner = ~ends[:-1]
    assert torch.equal(data["next", "observation"][:-1][inner], data["observation"][1:][inner])
    assert torch.equal(data["next", "reward"][ends].reshape(-1), torch.full((4,), 10.0))


def test_metadata_documents_the_dataset(dataset):
    metadata = json.loads((dataset / "metadata.json").read_text())
    assert metadata["task"] == "peg_in_hole_easy" and metadata["seed"] == 0
    assert metadata["observation_keys"] == observation_keys(reshil_envs.load("peg_in_hole_easy"))
    assert metadata["demonstrator"] == json.loads(json.dumps(
        dataclasses.asdict(DemonstratorSettings())))
    assert metadata["attempts"] >= metadata["episodes"]
    assert metadata["control_hz"] == 7.0 and metadata["reshil_version"]
    assert metadata["libraries"]["torch"] == torch.__version__
    assert metadata["libraries"]["mujoco"] == mujoco.__version__


def test_flat_observation_matches_the_torchrl_env():
    """The dataset's flat observation is the one make_env builds, for the same state."""
    env = make_env("peg_in_hole_easy", seed=0)
    td = env.reset()
    raw = env.base_env._env
    keys = observation_keys(raw)
    flat = np.concatenate([np.ravel(raw._observation_updater.get_observation()[k])
                           for k in keys])
    torch.testing.assert_close(td["observation"], torch.as_tensor(flat, dtype=torch.float32))


def test_demonstrations_start_apart_from_the_evaluation_configurations():
    env = reshil_envs.load("peg_in_hole_easy")
    evaluation = reshil_envs.evaluation_configs(env, 50, seed=0)
    stream = reshil_envs.demonstration_configs(env, seed=0)
    demonstration = [next(stream) for _ in range(100)]
    assert not set(evaluation) & set(demonstration)


def test_collection_is_deterministic(tmp_path):
    first = demos.collect("peg_in_hole_hard", episodes=2, seed=5, out=tmp_path / "a")[0]
    second = demos.collect("peg_in_hole_hard", episodes=2, seed=5, out=tmp_path / "b")[0]
    a, b = demos.load_dataset(first)[0], demos.load_dataset(second)[0]
    assert (a == b).all()


def test_demonstrator_is_human_like_not_the_expert():
    """Slower than the expert, varied from episode to episode, and in contact on the way."""
    env = reshil_envs.load("peg_in_hole_easy", seed=1)
    demonstrator = reshil_envs.Demonstrator(env, seed=1)
    expert = reshil_envs.make_expert(env)
    configs = reshil_envs.evaluation_configs(env, 8, seed=1)
    human = [reshil_envs.run_episode(env, demonstrator, config=c) for c in configs]
    scripted = [reshil_envs.run_episode(env, expert, config=c) for c in configs]
    assert np.mean([r.success for r in human]) >= 0.85
    assert np.mean([r.steps for r in human]) > 1.2 * np.mean([r.steps for r in scripted])
    assert np.std([r.steps for r in human]) > np.std([r.steps for r in scripted])


def test_existing_dataset_is_not_overwritten_by_accident(dataset):
    with pytest.raises(FileExistsError, match="--overwrite"):
        demos.collect("peg_in_hole_easy", episodes=1, seed=0, out=dataset)


def test_corrupt_or_foreign_directories_give_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a demonstration dataset"):
        demos.load_dataset(tmp_path)
    (tmp_path / "data").mkdir()
    (tmp_path / "metadata.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        demos.load_dataset(tmp_path)
    (tmp_path / "metadata.json").write_text(json.dumps({"schema": 99}))
    with pytest.raises(ValueError, match="schema 99"):
        demos.load_dataset(tmp_path)


def test_demos_cli(dataset, tmp_path, capsys):
    assert cli.main(["demos", "info", str(dataset), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["episodes"] == 4 and info["demonstrator_success_rate"] > 0
    assert info["libraries"] == reshil.library_versions()
    assert cli.main(["demos", "info", str(dataset)]) == 0
    assert f"torch {torch.__version__}, torchrl " in capsys.readouterr().out
    out = tmp_path / "cli"
    assert cli.main(["demos", "collect", "--task", "peg_in_hole_hard", "--n", "1",
                     "--out", str(out), "--quiet"]) == 0
    assert "wrote 1 demonstrations" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["demos", "collect", "--task", "peg_in_hole_hard", "--n", "1",
                  "--out", str(out), "--quiet"])
    assert exit_info.value.code == 2 and "--overwrite" in capsys.readouterr().err
    # the demonstrator's settings, as train's demonstrator.* keys
    assert cli.main(["demos", "collect", "--task", "peg_in_hole_hard", "--n", "1",
                     "--out", str(out), "--overwrite", "--quiet", "--demonstrator",
                     "jitter=0.1", "--demonstrator", "speed_range=0.6,0.9"]) == 0
    settings = json.loads((out / "metadata.json").read_text())["demonstrator"]
    assert settings["jitter"] == 0.1 and settings["speed_range"] == [0.6, 0.9]
    for item, said in [("jiter=0.1", "did you mean demonstrator.jitter"),
                       ("jitter=-1", "demonstrator.jitter must be finite and >= 0")]:
        with pytest.raises(SystemExit) as exit_info:
            cli.main(["demos", "collect", "--task", "peg_in_hole_hard", "--n", "1",
                      "--out", str(out), "--overwrite", "--quiet", "--demonstrator", item])
        assert exit_info.value.code == 2 and said in capsys.readouterr().err


@pytest.mark.parametrize("field, value", [("speed_range", (1.0, 0.5)),
                                          ("drift_correlation", 1.0), ("jitter", -0.1),
                                          ("aim_error_m", float("nan")),
                                          ("detour_m", (-0.01, 0.03)),
                                          ("fine_motion_m", 0.0),
                                          ("fine_motion_noise", 1.5)])
def test_demonstrator_settings_validate_themselves(field, value):
    with pytest.raises(ValueError, match=field):
        DemonstratorSettings(**{field: value})


def test_library_versions_name_every_numeric_library(monkeypatch):
    versions = reshil.library_versions()
    assert list(versions) == ["python", "reshil", *reshil.NUMERIC_LIBRARIES]
    assert versions["torch"] == torch.__version__ and versions["numpy"] == np.__version__
    monkeypatch.setattr(reshil, "NUMERIC_LIBRARIES", ("no_such_library_for_reshil",))
    assert reshil.library_versions()["no_such_library_for_reshil"] == "not installed"
