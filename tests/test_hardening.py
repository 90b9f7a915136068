"""What a crafted or damaged file, a careless command line and a bad action meet: no code
runs from a data file, no damaged file loads, no traceback, nothing deleted that is not
ours, no half-stepped batch."""

from __future__ import annotations

import importlib.util
import json
import os
import pathlib
import random
import re
import shutil
import subprocess
import sys

import gymnasium
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from reshil import buffers, cli, demos, files, run_folder, tasks

from conftest import load_benchmark

takeovers = load_benchmark("takeovers")

ERROR_LINE = re.compile(r"^reshil( [\w-]+)*: error: \S.*$")


class Payload:
    """Unpickling it creates ``marker``: the proof that a loader ran code from a file."""

    def __init__(self, marker: pathlib.Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (pathlib.Path.touch, (pathlib.Path(self.marker),))


def _run_cli(argv, capsys) -> tuple[int, str]:
    """``reshil ARGV`` in-process: its exit code and stderr. Any exception but the exit is
    a traceback the user would have seen."""
    capsys.readouterr()
    try:
        code = cli.main([str(a) for a in argv])
    except SystemExit as stop:
        code = stop.code
    return code, capsys.readouterr().err


def _assert_refused(code, err, *, name: str | None = None) -> None:
    assert code not in (0, None), err
    assert "Traceback" not in err, err
    last = [line for line in err.splitlines() if line.strip()][-1]
    assert ERROR_LINE.match(last), err
    if name is not None:
        assert name in last, last


@pytest.fixture(scope="module")
def dataset(tiny):
    """The two demonstrations the ``tiny`` run's base was pretrained on."""
    cache = pathlib.Path(next(i for i in tiny if i.startswith("base.cache=")).split("=", 1)[1])
    return cache / "peg_in_hole_easy" / "2demos-seed0" / "demos"


@pytest.fixture(scope="module")
def finished_run(tiny, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("runs") / "run"
    code = cli.main(["train", "res_hil", *tiny, "budget_transitions_override=30",
                     "--out", str(run_dir), "--quiet"])
    assert code == 0
    return run_dir


def _copy(source: pathlib.Path, tmp_path: pathlib.Path, name: str) -> pathlib.Path:
    target = tmp_path / name
    shutil.copytree(source, target, symlinks=True)
    return target


def _plant_pickle(memmap_dir: pathlib.Path, marker: pathlib.Path, *, reseal: bool) -> None:
    """Rewrites a memory map with an extra leaf that unpickles to ``marker``; ``reseal``
    recomputes the manifest too, as an attacker with write access can."""
    data = TensorDict.load_memmap(memmap_dir).to_tensordict()
    data["payload"] = Payload(marker)
    shutil.rmtree(memmap_dir)
    data.memmap_(memmap_dir)
    if reseal:
        files.write_manifest(memmap_dir)


def _checkpoint_dir(run_dir: pathlib.Path) -> pathlib.Path:
    return run_folder.RunFolder(run_dir).latest_checkpoint()


# ------------------------------------------------------------------ code from data files

@pytest.mark.parametrize("reseal", [False, True])
def test_no_loader_runs_a_pickle_payload(reseal, dataset, finished_run, tiny, tmp_path,
                                         capsys):
    marker = tmp_path / "MARKER"
    cases = []

    # A demonstration dataset with a payload leaf.
    bad_demos = _copy(dataset, tmp_path, "demos")
    _plant_pickle(bad_demos / "data", marker, reseal=reseal)
    base = next(item for item in tiny if item.startswith("base.checkpoint="))
    cases += [["demos", "info", bad_demos],
              ["pretrain", "--task", "peg_in_hole_easy", "--demos", bad_demos,
               "--out", tmp_path / "act.pt"],
              ["train", "res_hil", *tiny, f"base.demos={bad_demos}", "--out", tmp_path / "r1"]]
    # A base cache whose cell holds the payload dataset (and no base yet).
    cache = tmp_path / "cache"
    cell = cache / "peg_in_hole_easy" / "2demos-seed0"
    cell.mkdir(parents=True)
    shutil.copytree(bad_demos, cell / "demos")
    no_base = [item for item in tiny if not item.startswith(("base.checkpoint=", "base.cache="))]
    cases.append(["train", "res_hil", *no_base, f"base.cache={cache}", "--out", tmp_path / "r2"])
    # A run folder whose online buffer, the buffers' transform state (the rows held back
    # for shaping) or config hold the payload.
    for part in ("online", "demo"):
        run = _copy(finished_run, tmp_path, f"run-{part}")
        _plant_pickle(_checkpoint_dir(run) / "buffers" / part / "rows", marker, reseal=reseal)
        if reseal:
            files.write_manifest(_checkpoint_dir(run))
        cases.append(["train", "--resume", run])
    run = _copy(finished_run, tmp_path, "run-held")
    held = _checkpoint_dir(run) / "buffers" / "transform.pt"
    assert held.is_file()
    state = torch.load(held, weights_only=True)
    torch.save({**state, "transforms.0._extra_state": Payload(marker)}, held)
    if reseal:
        files.write_manifest(_checkpoint_dir(run))
    cases.append(["train", "--resume", run])
    # The run's own copy of its demonstrations and of its base (what a resume and an
    # evaluation rebuild from), and a folder without them whose config names bad demos.
    run = _copy(finished_run, tmp_path, "run-base-demos")
    files.remove(run / "base" / "demos")
    shutil.copytree(bad_demos, run / "base" / "demos")
    shutil.rmtree(run / "checkpoints")  # resumed from the start: it reads its demos
    cases.append(["train", "--resume", run])
    run = _copy(finished_run, tmp_path, "run-base-act")
    torch.save({"format": "reshil-act-1", "payload": Payload(marker)}, run / "base" / "act.pt")
    cases += [["train", "--resume", run],
              ["eval", "--policy", f"run:{run}", "--episodes", "1", "--quiet"]]
    run = _copy(finished_run, tmp_path, "run-config")
    files.remove(run / "base")  # as a folder written before runs kept their base
    saved = json.loads((run / "config.json").read_text())
    saved["config"]["base"]["demos"] = str(bad_demos)
    (run / "config.json").write_text(json.dumps(saved))
    shutil.rmtree(run / "checkpoints")  # resumed from the start: it reads its demos
    cases.append(["train", "--resume", run])

    # Pickled objects in place of checkpoints.
    for name in ("policy.pt", "checkpoints/x/state.pt"):
        run = _copy(finished_run, tmp_path, f"run-{name.replace('/', '-')}")
        target = run / name if name == "policy.pt" else _checkpoint_dir(run) / "state.pt"
        torch.save({"format": "reshil-residual-1", "payload": Payload(marker)}, target)
        if name != "policy.pt" and reseal:
            files.write_manifest(_checkpoint_dir(run))
        cases.append(["eval", "--task", "peg_in_hole_easy", "--policy", f"run:{run}",
                      "--episodes", "1", "--quiet"] if name == "policy.pt"
                     else ["train", "--resume", run])
    act = tmp_path / "payload-act.pt"
    torch.save({"format": "reshil-act-1", "payload": Payload(marker)}, act)
    cases += [["train", "res_hil", *[i for i in tiny if i != base], f"base.checkpoint={act}",
               "--out", tmp_path / "r3"],
              ["eval", "--task", "peg_in_hole_easy", "--policy", f"base:{act}", "--quiet"]]

    for argv in cases:
        code, err = _run_cli(argv, capsys)
        _assert_refused(code, err)
        assert not marker.exists(), f"code ran from a file: reshil {' '.join(map(str, argv))}"

    # The API and the benchmark script.
    loaders = [lambda: demos.load_dataset(bad_demos), lambda: demos.summary(bad_demos),
               lambda: buffers.PairedReplayBuffer(100).loads(
                   _checkpoint_dir(tmp_path / "run-online") / "buffers"),
               lambda: takeovers.windows(tmp_path / "run-online", 1.0),
               lambda: files.load_memmap(bad_demos / "data", what="test")]
    for load in loaders:
        with pytest.raises(files.DataFileError):
            load()
        assert not marker.exists()


# ------------------------------------------------------------------ damaged files

def _truncate(path: pathlib.Path) -> None:
    size = path.stat().st_size
    with path.open("r+b") as handle:
        handle.truncate(max(size // 2, 0))


def test_every_kind_of_file_we_write_is_refused_truncated(dataset, finished_run, tiny,
                                                          tmp_path, capsys):
    base = pathlib.Path(next(i for i in tiny if i.startswith("base.checkpoint=")).split("=", 1)[1])
    checks = []  # (file to truncate, command that reads it)

    def run_copy(name):
        return _copy(finished_run, tmp_path, name)

    d = _copy(dataset, tmp_path, "d-obs")
    checks.append((d / "data" / "observation.memmap", ["demos", "info", d]))
    d = _copy(dataset, tmp_path, "d-next")
    checks.append((d / "data" / "next" / "reward.memmap", ["demos", "info", d]))
    d = _copy(dataset, tmp_path, "d-meta")
    checks.append((d / "metadata.json", ["demos", "info", d]))
    d = _copy(dataset, tmp_path, "d-manifest")
    checks.append((d / "data" / files.MANIFEST, ["demos", "info", d]))
    act = tmp_path / "act.pt"
    shutil.copy(base, act)
    checks.append((act, ["eval", "--task", "peg_in_hole_easy", "--policy", f"base:{act}",
                         "--quiet"]))
    r = run_copy("r-policy")
    checks.append((r / "policy.pt", ["eval", "--task", "peg_in_hole_easy", "--policy",
                                     f"run:{r}", "--quiet"]))
    for name, relative in [("r-state", "state.pt"),
                           ("r-online", "buffers/online/rows/observation.memmap"),
                           ("r-demo", "buffers/demo/rows/next/action_base.memmap"),
                           ("r-bufjson", "buffers/online/buffer.json"),
                           ("r-manifest", files.MANIFEST)]:
        r = run_copy(name)
        checks.append((_checkpoint_dir(r) / relative, ["train", "--resume", r]))
    r = run_copy("r-held")
    checks.append((_checkpoint_dir(r) / "buffers" / "transform.pt", ["train", "--resume", r]))
    for name, relative in [("r-config", "config.json"), ("r-metrics", "metrics.csv"),
                           ("r-latest", "checkpoints/LATEST")]:
        r = run_copy(name)
        checks.append((r / relative, ["train", "--resume", r]))

    for path, argv in checks:
        if path.name == "LATEST":
            path.write_text("transitions-000")  # a cut name
        elif path.name == "metrics.csv":
            path.write_text(path.read_text()[: len(path.read_text()) // 2] + "\x00,,\n")
        else:
            _truncate(path)
        code, err = _run_cli(argv, capsys)
        assert code not in (0, None), f"{path} truncated, yet: {err[-500:]}"
        _assert_refused(code, err)
        assert str(path.parent.name) in err or path.name in err, (path, err)

    # Rows zeroed in place (the size unchanged): the checksum tells.
    r = run_copy("r-zeroed")
    leaf = _checkpoint_dir(r) / "buffers" / "online" / "rows" / "observation.memmap"
    leaf.write_bytes(bytes(leaf.stat().st_size))
    code, err = _run_cli(["train", "--resume", r], capsys)
    _assert_refused(code, err, name="checksum differs")

    # A buffer.json that lies about the size.
    r = run_copy("r-lie")
    info = _checkpoint_dir(r) / "buffers" / "online" / "buffer.json"
    info.write_text(json.dumps({"rows": 7, "cursor": 7}))
    files.write_manifest(_checkpoint_dir(r))
    code, err = _run_cli(["train", "--resume", r], capsys)
    _assert_refused(code, err, name="buffer.json")


def test_a_truncated_memmap_is_refused_not_zero_filled(tmp_path):
    data = TensorDict({"x": torch.arange(12.0).reshape(6, 2)}, [6])
    files.save_memmap(data, tmp_path / "m")
    _truncate(tmp_path / "m" / "x.memmap")
    with pytest.raises(files.DataFileError, match="x.memmap holds 24 bytes"):
        files.load_memmap(tmp_path / "m", what="test")
    assert (tmp_path / "m" / "x.memmap").stat().st_size == 24  # not extended either
    # Without a manifest (an older reshil's file) the sizes are checked from the layout.
    TensorDict({"x": torch.arange(12.0).reshape(6, 2)}, [6]).memmap_(tmp_path / "old")
    _truncate(tmp_path / "old" / "x.memmap")
    with pytest.raises(files.DataFileError, match="48 are needed"):
        files.load_memmap(tmp_path / "old", what="test")


def test_a_weights_file_with_objects_is_one_line_naming_it(tmp_path):
    marker = tmp_path / "MARKER"
    torch.save({"x": Payload(marker)}, tmp_path / "w.pt")
    with pytest.raises(files.DataFileError) as error:
        files.load_weights(tmp_path / "w.pt")
    assert str(tmp_path / "w.pt") in str(error.value) and "\n" not in str(error.value)
    assert "\x1b" not in str(error.value) and not marker.exists()


# ------------------------------------------------------------------ --overwrite

def test_overwrite_never_removes_what_is_not_a_run(tiny, tmp_path, capsys):
    folder = tmp_path / "photos"
    folder.mkdir()
    (folder / "holiday.jpg").write_bytes(b"\xff\xd8")
    code, err = _run_cli(["train", "res_hil", *tiny, "--out", folder, "--overwrite"], capsys)
    _assert_refused(code, err, name="not a reshil run")
    assert (folder / "holiday.jpg").is_file()


def test_overwrite_removes_a_run_only_once_the_new_one_can_start(finished_run, tiny, tmp_path,
                                                                 capsys):
    run = _copy(finished_run, tmp_path, "run")
    before = sorted(str(p.relative_to(run)) for p in run.rglob("*"))
    others = [item for item in tiny if not item.startswith("base.checkpoint=")]
    code, err = _run_cli(["train", "res_hil", *others, "base.checkpoint=/nonexistent/act.pt",
                          "--out", run, "--overwrite"], capsys)
    _assert_refused(code, err, name="/nonexistent/act.pt")
    assert sorted(str(p.relative_to(run)) for p in run.rglob("*")) == before
    code, err = _run_cli(["train", "res_hil", *tiny, "budget_transitions_override=30",
                          "logger=wandb" if importlib.util.find_spec("wandb") is None
                          else "logger=csv", "--out", run, "--overwrite"], capsys)
    if importlib.util.find_spec("wandb") is None:
        _assert_refused(code, err, name='pip install "reshil[wandb]"')
        assert sorted(str(p.relative_to(run)) for p in run.rglob("*")) == before


def test_a_folder_left_by_a_run_killed_before_its_config_is_trained_into(tiny, tmp_path,
                                                                         capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / run_folder.LOCK_FILE).touch()  # taken, then killed before config.json
    (run / ".config.json.tmp-12345").write_text("{")
    code, err = _run_cli(["train", "res_hil", *tiny, "budget_transitions_override=30",
                          "--out", run, "--quiet"], capsys)
    assert code == 0, err
    assert not (run / ".config.json.tmp-12345").exists() and not (run / run_folder.LOCK_FILE).exists()


def test_options_and_key_values_in_any_order(tiny, tmp_path, capsys):
    run = tmp_path / "run"
    code, err = _run_cli(["train", "res_hil", "--out", run, *tiny,
                          "budget_transitions_override=30", "--quiet"], capsys)
    assert code == 0, err
    assert json.loads((run / "config.json").read_text())["config"][
        "budget_transitions_override"] == 30


# ------------------------------------------------------------------ half steps

def test_a_batched_env_checks_every_action_before_any_sub_env_steps():
    env = tasks.make_batched_env("peg_in_hole_easy", 2)
    td = env.reset()
    td["action"] = torch.zeros(2, 6)
    td["action"][1, 0] = float("nan")
    with pytest.raises(ValueError, match="sub-env 1: .*no sub-env was stepped"):
        env.step(td)
    assert [tasks.composer_env_of(sub).task.steps for sub in env._envs] == [0, 0]
    td["action"] = torch.zeros(2, 6)
    env.step(td)
    assert [tasks.composer_env_of(sub).task.steps for sub in env._envs] == [1, 1]
    env.close()


def test_a_gymnasium_vector_env_checks_every_action_before_any_sub_env_steps():
    env = gymnasium.make_vec("reshil/PegInHoleEasy-v0", num_envs=2)
    env.reset(seed=0)
    actions = np.zeros((2, 6))
    actions[1, 2] = np.inf
    with pytest.raises(ValueError, match="sub-env 1"):
        env.step(actions)
    assert [sub.unwrapped.composer_env.task.steps for sub in env.envs] == [0, 0]
    env.close()


@pytest.mark.parametrize("action", [np.zeros(6, dtype=complex),
                                    np.ma.masked_array(np.zeros(6), mask=[1, 0, 0, 0, 0, 0]),
                                    np.array(["0"] * 6)])
def test_complex_masked_and_text_actions_are_refused(action):
    env = gymnasium.make("reshil/PegInHoleEasy-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="masked|real numbers"):
        env.step(action)
    assert env.unwrapped.composer_env.task.steps == 0
    env.close()


# ------------------------------------------------------------------ fuzzing the CLI

def _bad_invocations(rng: random.Random, paths: dict) -> list[list[str]]:
    """Generated command lines, each with at least one thing clearly wrong."""
    ints = ["-1", "0", "-99999999999", "abc", "1.5", "", "nan", "4294967296", "1e3"]
    floats = ["nan", "inf", "-inf", "-1", "abc", "", "1e400"]
    tasks_bad = ["peg", "PEG_IN_HOLE_EASY", "", "x" * 300, "../etc", "peg_in_hole_easy "]
    keys_bad = ["lambda_cb", "utd", "seeds", "lr", "budget", "Task", "x" * 100]
    float_keys = ["learner.utd_ratio", "collection.exploration_noise", "td3.lambda_res",
                  "td3.lambda_bc", "shaping.lambda_int", "td3.policy_noise", "td3.noise_clip",
                  "budget_minutes", "learner.gamma",
                  "learner.tau", "learner.actor_lr", "replay.demo_fraction",
                  "networks.residual_scale", "act.lr", "act.dropout",
                  "sim_operator.angle_tol_deg"]
    int_keys = ["seed", "replay.batch_size", "replay.capacity", "base.n_demos", "threads",
                "evaluation.episodes", "evaluation.batch", "learner.policy_delay",
                "collection.frames_per_batch", "replay.n_step", "act.chunk_size",
                "sim_operator.stall_steps"]
    choice_keys = ["operator", "logger", "collection.learner_mode", "collection.realtime",
                   "device"]
    bad_paths = [paths["missing"], paths["under_file"], paths["long"], paths["a_file"],
                 paths["empty_dir"], paths["bad_meta_list"], paths["bad_meta_keys"],
                 paths["no_action"], paths["zero_ckpt"], paths["half_ckpt"], paths["not_ckpt"],
                 paths["wrong_shape_ckpt"], paths["bad_config_run"], paths["bad_metrics_run"]]
    valid_task = "peg_in_hole_easy"
    out = []

    def any_path():
        return str(rng.choice(bad_paths))

    def bad_policy_path():  # eval reads only a run's policy.pt: its config may be bad
        return str(rng.choice(bad_paths[:-2]))

    generators = [
        lambda: [rng.choice(["", "trian", "evaluate", "demo", "tasks2", "-x"])],
        lambda: ["tasks", rng.choice(["--jsn", "extra", "--json=1"])],
        lambda: ["eval", "--task", rng.choice(tasks_bad), "--policy", "zero"],
        lambda: ["eval", "--task", valid_task, "--policy", rng.choice(
            ["expert2", "base:", "run:", f"base:{any_path()}", f"run:{bad_policy_path()}",
             ""])],
        lambda: ["eval", "--task", valid_task, "--policy", "zero", "--episodes",
                 rng.choice(ints)],
        lambda: ["eval", "--task", valid_task, "--policy", "zero", "--seed",
                 rng.choice([v for v in ints if v != "0"])],
        lambda: ["eval", "--task", valid_task, "--policy", "zero", "--operator",
                 rng.choice(["human", "SIM", ""])],
        lambda: ["render", "--task", rng.choice([valid_task, *tasks_bad]), "--out",
                 rng.choice([paths["under_file"], paths["a_file"]]),
                 "--size", rng.choice(["8", "481", "0", "-3", "x", "256"])],
        lambda: ["demos", "info", any_path()],
        lambda: ["demos", rng.choice(["collect", "record"]), "--task", rng.choice(tasks_bad),
                 "--out", str(paths["missing"]), "--n", "1"] + (
                     ["--device", "keyboard"] if rng.random() < 0.5 else []),
        lambda: ["demos", "collect", "--task", valid_task, "--out",
                 str(rng.choice([paths["under_file"], paths["a_file"], paths["long"]])),
                 "--n", rng.choice(["1", *ints])],
        lambda: ["pretrain", "--task", valid_task, "--demos", any_path(), "--out",
                 str(paths["missing"] / "act.pt")],
        lambda: ["pretrain", "--task", rng.choice([valid_task, *tasks_bad]),
                 "--demos", str(paths["good_demos"]), "--out",
                 str(rng.choice([paths["empty_dir"], paths["under_file"] / "a.pt"])),
                 rng.choice(["--threads", "--iterations", "--chunk-size", "--hidden-dim"]),
                 rng.choice(["1", *ints])],
        lambda: ["pretrain", "--task", valid_task, "--demos", str(paths["good_demos"]),
                 "--out", str(paths["missing"] / "a.pt"), "--hidden-dim",
                 rng.choice(["7", "9", "1", "3"])],
        lambda: ["pretrain", "--task", "peg_in_hole_hard", "--demos",
                 str(paths["good_demos"]), "--out", str(paths["missing"] / "a.pt")],
        lambda: ["train", rng.choice(["res_hill", "sac", "", "RES_HIL", "x" * 200])],
        lambda: ["train", "res_hil", f"{rng.choice(keys_bad)}={rng.choice(ints)}"],
        lambda: ["train", "res_hil", f"{rng.choice(float_keys)}={rng.choice(floats)}"],
        lambda: ["train", "res_hil", f"{rng.choice(int_keys)}={rng.choice(['-1', 'abc', '1.5'])}"],
        lambda: ["train", "res_hil", f"{rng.choice(int_keys[1:])}=0"],
        lambda: ["train", "res_hil", f"{rng.choice(choice_keys)}={rng.choice(['x', '', 'gpu9'])}"],
        lambda: ["train", "res_hil", rng.choice(["seed", "=1", "seed:1",
                                                 "networks.hidden_sizes=a,b",
                                                 "networks.hidden_sizes=",
                                                 "networks.hidden_sizes=0",
                                                 "networks.hidden_sizes=99999",
                                                 "replay.batch_size=63",
                                                 "replay.capacity=10000000000000",
                                                 "operator=keyboard collection.learner_mode=sync"])],
        lambda: ["train", "res_hil", f"task={rng.choice(tasks_bad)}", "--out",
                 str(paths["missing"] / "run")],
        lambda: ["train", "res_hil", "--out", str(rng.choice(
            [paths["under_file"], paths["a_file"], paths["non_run_dir"]])), rng.choice(
                ["", "--overwrite"])],
        lambda: ["train", "res_hil", f"base.checkpoint={any_path()}", "--out",
                 str(paths["missing"] / "run2"), "--overwrite"],
        lambda: ["train", "res_hil", f"base.demos={any_path()}",
                 f"base.checkpoint={paths['good_ckpt']}", "--out", str(paths["missing"] / "r")],
        lambda: ["train", "--resume", any_path()],
        lambda: ["train", "--resume", str(paths["good_run"]), rng.choice(
            ["res_hil", "seed=1", "--overwrite", "--out=x"])],
        lambda: ["train", "res_hil", rng.choice(["--resum", "--out", "--quite", "-x"])],
        lambda: ["teleop", "--task", rng.choice(tasks_bad), "--device",
                 rng.choice(["keyboard", "joystick"])],
    ]
    while len(out) < 520:
        argv = rng.choice(generators)()
        out.append([item for item in argv if item is not None])
    return out


@pytest.fixture(scope="module")
def fuzz_paths(dataset, finished_run, tiny, tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz")
    base = pathlib.Path(next(i for i in tiny if i.startswith("base.checkpoint=")).split("=", 1)[1])
    a_file = root / "a_file"
    a_file.write_text("not a folder")
    (root / "empty_dir").mkdir()
    (root / "non_run_dir").mkdir()
    (root / "non_run_dir" / "notes.txt").write_text("mine")
    paths = {"missing": root / "missing", "a_file": a_file, "under_file": a_file / "x",
             "long": root / ("p" * 5000), "empty_dir": root / "empty_dir",
             "non_run_dir": root / "non_run_dir", "good_demos": dataset, "good_ckpt": base,
             "good_run": finished_run}
    for name, change in [("bad_meta_list", lambda m: []), ("bad_meta_keys", lambda m: {
            k: v for k, v in m.items() if k not in ("transitions", "task")})]:
        path = shutil.copytree(dataset, root / name)
        (path / "metadata.json").write_text(json.dumps(change(json.loads(
            (path / "metadata.json").read_text()))))
        paths[name] = path
    path = shutil.copytree(dataset, root / "no_action")
    data = TensorDict.load_memmap(path / "data").to_tensordict()
    del data["action"]
    shutil.rmtree(path / "data")
    files.save_memmap(data, path / "data")
    paths["no_action"] = path
    (root / "zero.pt").write_bytes(b"")
    paths["zero_ckpt"] = root / "zero.pt"
    (root / "half.pt").write_bytes(base.read_bytes()[: base.stat().st_size // 2])
    paths["half_ckpt"] = root / "half.pt"
    torch.save({"format": "something-else"}, root / "other.pt")
    paths["not_ckpt"] = root / "other.pt"
    checkpoint = torch.load(base, weights_only=True)
    name = next(iter(checkpoint["state_dict"]))
    checkpoint["state_dict"][name] = torch.zeros(3, 3, 3)
    torch.save(checkpoint, root / "wrong_shape.pt")
    paths["wrong_shape_ckpt"] = root / "wrong_shape.pt"
    run = shutil.copytree(finished_run, root / "bad_config_run")
    (run / "config.json").write_text('{"recipe": "res_hil", "config": {"seed": "many"}}')
    paths["bad_config_run"] = run
    run = shutil.copytree(finished_run, root / "bad_metrics_run")
    (run / "metrics.csv").write_text("garbage\n\x00\x01,\n")
    paths["bad_metrics_run"] = run
    return paths


class _Accepted(BaseException):
    """Raised where a run would start for real: the CLI's error handling cannot swallow it."""


def test_fuzzed_command_lines_fail_cleanly_in_process(fuzz_paths, capsys, tmp_path,
                                                      monkeypatch):
    from reshil import base_policy, train

    def accepted(*args, **kwargs):
        raise _Accepted("a bad invocation was accepted: it pretrains or trains")

    monkeypatch.setattr(base_policy, "pretrain", accepted)
    monkeypatch.setattr(train, "Collection", accepted)  # the loop, once a run folder is read
    monkeypatch.chdir(tmp_path)  # default run and cache folders would appear here
    rng = random.Random(20261217)
    invocations = _bad_invocations(rng, fuzz_paths)
    assert len(invocations) >= 500
    for argv in invocations:
        code, err = _run_cli(argv, capsys)
        try:
            _assert_refused(code, err)
        except AssertionError:
            pytest.fail(f"reshil {' '.join(argv)[:300]}: exit {code}, stderr:\n{err[-2000:]}")
    assert not fuzz_paths["missing"].exists()  # no bad invocation wrote anything
    assert (fuzz_paths["non_run_dir"] / "notes.txt").is_file()
    assert list(tmp_path.iterdir()) == []


def test_a_sample_of_fuzzed_command_lines_fails_cleanly_as_processes(fuzz_paths, tmp_path):
    rng = random.Random(7)
    sample = rng.sample(_bad_invocations(random.Random(20261217), fuzz_paths), 12)
    environment = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    for argv in sample:
        done = subprocess.run([sys.executable, "-m", "reshil.cli", *argv], capture_output=True,
                              text=True, env=environment, timeout=300, cwd=tmp_path)
        _assert_refused(done.returncode, done.stderr)
    assert list(tmp_path.iterdir()) == []  # no default run or cache folder appeared


def test_a_checkpoint_of_another_version_says_so(finished_run, tmp_path, capsys):
    run = _copy(finished_run, tmp_path, "older")
    state_file = _checkpoint_dir(run) / "state.pt"
    state = torch.load(state_file, weights_only=True)
    torch.save({**state, "format": "reshil-train-1"}, state_file)
    files.write_manifest(_checkpoint_dir(run))
    code, err = _run_cli(["train", "--resume", run], capsys)
    _assert_refused(code, err, name="written by another version of reshil")
    assert "reshil-train-1" in err and run_folder.STATE_FORMAT in err
