"""The training loop end to end on a tiny budget: run folder, resume, atomic checkpoints,
determinism, ``reshil train`` and ``reshil eval --policy run:DIR``."""

from __future__ import annotations

import csv
import json
import pathlib

import pytest
import torch

import reshil
from reshil import base_policy, cli, demos, files, recipes, run_folder, train
from reshil.config import TrainConfig

from conftest import TINY_ACT, load_benchmark

takeovers = load_benchmark("takeovers")


def _train(capsys, *argv):
    code = cli.main(["train", *argv, "--quiet"])
    return code, capsys.readouterr()


def _metrics(run_dir):
    with (run_dir / "metrics.csv").open() as handle:
        return list(csv.DictReader(handle))


def test_provenance_names_no_commit_without_a_git_checkout(monkeypatch):
    def no_git(*args, **kwargs):
        raise FileNotFoundError("git")

    monkeypatch.setattr(reshil.subprocess, "run", no_git)
    record = reshil.provenance()
    assert record["commit"] is None and record["tree"] is None
    assert record["machine"]["cores"] >= 1 and record["utc"].endswith("+00:00")


def test_a_tiny_run_writes_the_run_folder(tiny, tmp_path, capsys):
    run_dir = tmp_path / "run"
    code, out = _train(capsys, "res_hil", *tiny, "--out", str(run_dir))
    assert code == 0, out.err
    saved = json.loads((run_dir / "config.json").read_text())
    assert saved["recipe"] == "res_hil" and saved["config"]["budget_transitions_override"] == 60
    assert saved["libraries"] == reshil.library_versions()
    assert saved["observation"] == {"obs": "state"}
    started = saved["provenance"]["started"]  # where and when it ran, for the tables
    assert started["commit"] == reshil.provenance()["commit"]
    assert started["machine"] == reshil.provenance()["machine"]
    assert started["utc"].endswith("+00:00") and saved["provenance"]["resumed"] == []
    rows = _metrics(run_dir)
    assert list(rows[0]) == run_folder.METRIC_COLUMNS
    assert [int(r["transitions"]) for r in rows] == [0, 30, 60]
    assert [float(r["simulated_minutes"]) for r in rows] == [0.0, 30 / 420, 60 / 420]
    assert float(rows[0]["mean_abs_residual"]) == 0.0  # zero init: the base alone
    # utd 1 from the first batch after which online holds >= 16 rows: batch 2 (20 collected,
    # 3 held back by the shaping), so batches 2..6 give 50 updates
    assert int(rows[-1]["updates"]) == 50
    assert rows[-1]["loss_qvalue"] != "" and rows[0]["loss_qvalue"] == ""
    # every episode is counted in the window it ends in
    assert sum(int(r["episodes_window"]) for r in rows) == int(rows[-1]["episodes"])
    # benchmarks/takeovers.py, from the checkpoint's buffer, agrees with the first window
    first = takeovers.windows(run_dir, 30 / 420)[0]
    assert first["ratio"] == pytest.approx(float(rows[1]["intervention_ratio_window"]))
    assert first["episodes"] == int(rows[1]["episodes_window"])
    taken = rows[1]["taken_over_window"]
    assert (first["taken_over"] / first["episodes"] if first["episodes"] else "") == (
        float(taken) if taken else "")
    for name in ("success_rate.png", "intervention_ratio.png", "policy.pt"):
        assert (run_dir / name).is_file()
    assert (run_dir / "success_rate.png").read_bytes()[:4] == b"\x89PNG"
    assert (run_dir / "checkpoints" / "LATEST").read_text() == "transitions-00000060"
    assert "| ACT-2 base |" in out.out and "| res_hil, 0.14 min |" in out.out
    assert "(last 0.071 min)" in out.out  # minutes rounded for people
    # no intervention ratio before the first transition (no made-up 0 to plot)
    assert rows[0]["intervention_ratio"] == rows[0]["intervention_ratio_window"] == ""
    assert float(rows[1]["intervention_ratio"]) >= 0
    assert str(run_dir / "success_rate.png") in out.out
    assert any((run_dir / "logs").rglob("*.csv"))  # TorchRL's CSV logger
    timing = json.loads((run_dir / "timing.json").read_text())
    assert timing["transitions"] == 60
    phases = [timing[f"{name}_s"] for name in ("collect", "update", "evaluate", "checkpoint")]
    assert min(phases) >= 0 and timing["evaluate_s"] > 0 and timing["update_s"] > 0
    assert sum(phases) + timing["other_s"] == pytest.approx(timing["wall_s"], abs=0.5)
    assert timing["cpu_s"] > 0  # the process's CPU seconds, beside the wall clock

    # `reshil eval --task T --policy run:DIR` is the loop's own evaluation of the final
    # policy: the same fixed configurations, the same base + residual, the same numbers.
    code = cli.main(["eval", "--task", "peg_in_hole_easy", "--policy", f"run:{run_dir}",
                     "--episodes", "2", "--seed", "0", "--json", "--quiet"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["success_rate"] == float(rows[-1]["success_rate"])
    cycle = rows[-1]["mean_cycle_time_s"]
    assert summary["mean_cycle_time_s"] == (pytest.approx(float(cycle)) if cycle else None)


def test_an_existing_run_is_not_overwritten_silently(tiny, tmp_path, capsys):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "config.json").write_text('{"recipe": "res_hil", "config": {}}')
    with pytest.raises(SystemExit) as stop:
        _train(capsys, "res_hil", *tiny, "--out", str(run_dir))
    assert stop.value.code == 2
    assert "--resume" in capsys.readouterr().err


def test_bad_keys_and_recipes_are_clear_cli_errors(capsys):
    with pytest.raises(SystemExit) as stop:
        _train(capsys, "res_hil", "lambda_cb=0")
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert "unknown config key 'lambda_cb'; did you mean td3.lambda_bc" in err
    with pytest.raises(SystemExit):
        _train(capsys, "res_hill")
    err = capsys.readouterr().err
    assert "recipes: act, act_100, hil_serl, res_hil, naive_res_hil" in err
    assert "or a module path" in err


def test_help_lists_recipes_and_keys(capsys):
    with pytest.raises(SystemExit):
        cli.main(["train", "--help"])
    out = capsys.readouterr().out
    assert "naive_res_hil" in out and \
        "networks.zero_init=False shaping.lambda_int=0.0 td3.lambda_bc=0.0" in out
    assert "td3.lambda_bc=0.4" in out and "collection.exploration_noise=0.05" in out


def _without_wall_clock(rows):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


@pytest.mark.parametrize("stop_at", [0, 30])
def test_resume_continues_a_stopped_run_exactly(stop_at, tiny, tmp_path, capsys, monkeypatch):
    """Stopped right after a checkpoint, mid-episode, a resumed run ends with the metrics,
    counts and buffers of the run that never stopped."""
    code, out = _train(capsys, "res_hil", *tiny, "--out", str(tmp_path / "whole"))
    assert code == 0, out.err
    run_dir = tmp_path / "run"
    original = train._checkpoint

    def stop_after(setup, folder, counters, collection):
        original(setup, folder, counters, collection)
        if counters.transitions == stop_at:
            raise KeyboardInterrupt  # killed right after this checkpoint

    monkeypatch.setattr(train, "_checkpoint", stop_after)
    with pytest.raises(KeyboardInterrupt):
        _train(capsys, "res_hil", *tiny, "--out", str(run_dir))
    monkeypatch.setattr(train, "_checkpoint", original)
    state, _ = run_folder.RunFolder(run_dir).load_checkpoint()
    assert state["counters"]["transitions"] == stop_at
    if stop_at:
        assert len(state["episode"]["actions"]) > 0  # stopped mid-episode: it is replayed

    stopped_cpu = state["counters"]["cpu_s"]
    code, out = _train(capsys, "--resume", str(run_dir))
    assert code == 0, out.err
    assert _without_wall_clock(_metrics(run_dir)) == \
        _without_wall_clock(_metrics(tmp_path / "whole"))
    # the CPU seconds go on from the checkpoint's
    assert json.loads((run_dir / "timing.json").read_text())["cpu_s"] > stopped_cpu > 0
    state, folder = run_folder.RunFolder(run_dir).load_checkpoint()
    whole, whole_folder = run_folder.RunFolder(tmp_path / "whole").load_checkpoint()
    assert state["counters"]["transitions"] == 60
    assert state["learner"]["updates"] == whole["learner"]["updates"] == 50
    for name in ("online", "demo"):
        rows = files.load_memmap(folder / "buffers" / name / "rows", what=name)
        expected = files.load_memmap(whole_folder / "buffers" / name / "rows", what=name)
        assert (rows == expected).all()
    assert sorted(p.name for p in run_dir.iterdir()) == \
        sorted(p.name for p in (tmp_path / "whole").iterdir())  # nothing stale left
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir()) == \
        ["LATEST", "transitions-00000060"]


def test_a_run_stopped_before_its_first_checkpoint_resumes_from_the_start(
        tiny, tmp_path, capsys, monkeypatch):
    run_dir = tmp_path / "run"

    def killed(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(train, "evaluate_actor", killed)
    with pytest.raises(KeyboardInterrupt):
        _train(capsys, "res_hil", *tiny, "--out", str(run_dir))
    monkeypatch.undo()
    assert (run_dir / "config.json").is_file() and not (run_dir / "checkpoints").exists()
    code, out = _train(capsys, "--resume", str(run_dir))
    assert code == 0, out.err
    assert [int(r["transitions"]) for r in _metrics(run_dir)] == [0, 30, 60]


def test_a_run_folder_resumes_from_any_working_directory(tiny, tmp_path, capsys,
                                                         monkeypatch):
    relative = [item for item in tiny if not item.startswith("base.cache=")]
    monkeypatch.chdir(tmp_path)
    cache = pathlib.Path(next(i for i in tiny if i.startswith("base.cache=")).split("=", 1)[1])
    (tmp_path / "cache").symlink_to(cache)
    code, out = _train(capsys, "res_hil", *relative, "base.cache=cache",
                       "budget_transitions_override=30", "--out", "run")
    assert code == 0, out.err
    saved = json.loads((tmp_path / "run" / "config.json").read_text())["config"]
    assert pathlib.Path(saved["base"]["cache"]).is_absolute()
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    code, out = _train(capsys, "--resume", str(tmp_path / "run"))
    assert code == 0, out.err


def test_a_moved_run_folder_evaluates_and_resumes_without_its_cache(tiny, tmp_path, capsys):
    """The folder keeps its base and demonstrations: moved to another place, with the
    checkpoint and cache it was trained from gone, it evaluates as before and resumes."""
    import shutil

    given = dict(item.split("=", 1) for item in tiny)
    own = tmp_path / "source"
    shutil.copytree(given["base.cache"], own / "cache")
    shutil.copyfile(given["base.checkpoint"], own / "act.pt")
    overrides = [f"{key}={value}" for key, value in given.items()
                 if key not in ("base.cache", "base.checkpoint")]
    code, out = _train(capsys, "res_hil", *overrides, f"base.cache={own / 'cache'}",
                       f"base.checkpoint={own / 'act.pt'}", "budget_transitions_override=30",
                       "--out", str(tmp_path / "run"))
    assert code == 0, out.err
    assert torch.load(tmp_path / "run" / "policy.pt",
                      weights_only=True)["base_checkpoint"] == "base/act.pt"
    assert (tmp_path / "run" / "base" / "act.pt").read_bytes() == \
        (own / "act.pt").read_bytes()
    before = cli.main(["eval", "--policy", f"run:{tmp_path / 'run'}", "--json", "--quiet"])
    assert before == 0
    expected = json.loads(capsys.readouterr().out)

    shutil.rmtree(own)  # the cache and the checkpoint the run was made from are gone
    moved = tmp_path / "elsewhere" / "moved"
    moved.parent.mkdir()
    shutil.move(tmp_path / "run", moved)
    assert cli.main(["eval", "--policy", f"run:{moved}", "--json", "--quiet"]) == 0
    assert json.loads(capsys.readouterr().out) == expected
    code, out = _train(capsys, "--resume", str(moved), "budget_transitions_override=60")
    assert code == 0, out.err
    assert [int(r["transitions"]) for r in _metrics(moved)] == [0, 30, 60]
    assert torch.load(moved / "policy.pt", weights_only=True)["base_checkpoint"] == \
        "base/act.pt"


def test_crash_leftovers_are_removed_on_the_next_start(tiny, tmp_path, capsys):
    run_dir = tmp_path / "run"
    code, out = _train(capsys, "res_hil", *tiny, "budget_transitions_override=30",
                       "--out", str(run_dir))
    assert code == 0, out.err
    checkpoints = run_dir / "checkpoints"
    stale = [checkpoints / ".transitions-00000040.tmp-99999", run_dir / ".policy.pt.tmp-4242",
             checkpoints / "transitions-00000010"]  # a staging folder, a file, a half-deleted
    stale[0].mkdir()
    stale[1].write_bytes(b"half")
    (stale[2] / "buffers").mkdir(parents=True)
    run_folder.RunFolder(run_dir).clean()
    assert not any(path.exists() for path in stale)
    assert (checkpoints / "transitions-00000030" / "state.pt").is_file()


def test_the_csv_logger_has_one_row_per_step_after_a_resume(tiny, tmp_path, capsys):
    run_dir = tmp_path / "run"
    code, out = _train(capsys, "res_hil", *tiny, "--out", str(run_dir))
    assert code == 0, out.err
    log = next((run_dir / "logs").rglob("scalars/success_rate.csv"))
    log.write_text(log.read_text() + "60,0.5\n90,0.5\n")  # as a stop after logging leaves
    run_folder.drop_logged_after(run_dir / "logs", 60)
    steps = [line.split(",")[0] for line in log.read_text().splitlines()]
    assert steps == ["0", "30", "60"]


def test_tensorboard_reads_each_step_once_after_a_resume(tmp_path):
    """A run that logged past its checkpoint (at 30) logs those steps again on resuming:
    TensorBoard's reader keeps only the resumed run's values."""
    pytest.importorskip("tensorboard")  # the dev extra installs it
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    stopped = run_folder.make_logger("tensorboard", tmp_path, "res_hil")
    for step in (0, 30, 60, 90):
        stopped.log_scalar("success_rate", 0.1, step=step)
    stopped.experiment.close()
    resumed = run_folder.make_logger("tensorboard", tmp_path, "res_hil")
    run_folder.forget_logged_after(resumed, tmp_path / "logs", 30)
    for step in (60, 90):
        resumed.log_scalar("success_rate", 0.9, step=step)
    resumed.experiment.close()
    folders = {path.parent for path in (tmp_path / "logs").rglob("events.out.tfevents.*")}
    assert len(folders) == 1
    accumulator = EventAccumulator(str(folders.pop()))
    accumulator.Reload()
    assert [(event.step, pytest.approx(event.value)) for event in
            accumulator.Scalars("success_rate")] == [(0, 0.1), (30, 0.1), (60, 0.9), (90, 0.9)]


def test_every_metric_and_the_config_go_through_the_chosen_logger(tiny, tmp_path, capsys):
    """logger=tensorboard: TensorBoard's event files hold each metrics.csv column with a
    value, at each row's transitions, and the resolved config as hyperparameters."""
    pytest.importorskip("tensorboard")  # the dev extra installs it
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run_dir = tmp_path / "run"
    code, out = _train(capsys, "res_hil", *tiny, "logger=tensorboard", "--out", str(run_dir))
    assert code == 0, out.err
    rows = _metrics(run_dir)
    events = {}
    for path in (run_dir / "logs").rglob("events.out.tfevents.*"):
        accumulator = EventAccumulator(str(path.parent))
        accumulator.Reload()
        events[path.parent] = accumulator
    scalars = {tag: [(event.step, event.value) for event in accumulator.Scalars(tag)]
               for accumulator in events.values() for tag in accumulator.Tags()["scalars"]}
    for column in run_folder.METRIC_COLUMNS[1:]:
        expected = [(int(row["transitions"]), pytest.approx(float(row[column]), rel=1e-6))
                    for row in rows if row[column] != ""]
        assert scalars.get(column, []) == expected, column
    from tensorboard.plugins.hparams import plugin_data_pb2

    logged = {}
    for accumulator in events.values():
        try:
            content = accumulator.PluginTagToContent("hparams")
        except KeyError:  # the scalars' event file; add_hparams writes one of its own
            continue
        for blob in content.values():
            start = plugin_data_pb2.HParamsPluginData.FromString(blob).session_start_info
            for name, value in start.hparams.items():
                logged[name] = getattr(value, value.WhichOneof("kind"))
    config = TrainConfig.from_overrides([*tiny, "logger=tensorboard"]).with_absolute_paths()
    assert logged["recipe"] == "res_hil"
    assert logged["replay.batch_size"] == config.replay.batch_size
    assert logged["networks.hidden_sizes"] == str(config.networks.hidden_sizes)
    assert len(logged) == len(config.to_flat()) + 1


def test_a_missing_logger_backend_is_one_line_before_anything_runs(tmp_path, capsys,
                                                                   monkeypatch):
    import importlib.util

    found = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",  # a machine without tensorboard
                        lambda name, *args: None if name == "tensorboard" else found(name, *args))
    cache = tmp_path / "cache"
    with pytest.raises(SystemExit) as stop:
        _train(capsys, "res_hil", "logger=tensorboard", f"base.cache={cache}",
               "--out", str(tmp_path / "run"))
    assert stop.value.code == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        'reshil train: error: logger=tensorboard needs the tensorboard package: '
        'pip install "reshil[tensorboard]"']
    assert not cache.exists() and not (tmp_path / "run").exists()  # nothing collected


def test_a_crash_while_checkpointing_keeps_the_last_good_one(tiny, tmp_path, monkeypatch):
    config = TrainConfig.from_overrides(tiny)
    setup = recipes.resolve("res_hil")[0].build(config, progress=False)
    folder = run_folder.RunFolder(tmp_path)
    train._checkpoint(setup, folder, train.Counters(transitions=10), None)

    def crash(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", crash)
    with pytest.raises(OSError):
        train._checkpoint(setup, folder, train.Counters(transitions=20), None)
    monkeypatch.undo()
    state, checkpoint = folder.load_checkpoint()
    assert state["counters"]["transitions"] == 10 and checkpoint.name == "transitions-00000010"


def test_updates_reach_the_collection_policy(tiny):
    config = TrainConfig.from_overrides(tiny)
    setup = recipes.resolve("res_hil")[0].build(config, progress=False)
    setup.buffers.online.extend(setup.buffers.demo.sample(32))  # stored rows, online
    output_layer = setup.actor.module.mlp[-1]
    assert output_layer.weight.abs().max() == 0  # zero init
    for _ in range(config.learner.policy_delay):
        setup.learner.update(setup.buffers.sample(config.replay.batch_size))
    assert output_layer.weight.abs().max() > 0  # the actor the collector runs has moved
    policy_actor = setup.policy.module[0].module.mlp[-1]
    assert policy_actor is output_layer


def test_same_seed_runs_give_identical_metrics(tiny, tmp_path, capsys):
    rows = []
    for name in ("a", "b"):
        code, out = _train(capsys, "res_hil", *tiny, "budget_transitions_override=30",
                           "--out", str(tmp_path / name))
        assert code == 0, out.err
        rows.append([{k: v for k, v in r.items() if k != "wall_s"}
                     for r in _metrics(tmp_path / name)])
    assert rows[0] == rows[1]


def test_your_own_demos_fill_the_demo_buffer_and_need_their_base(tiny, tmp_path):
    own = tmp_path / "own"
    demos.collect("peg_in_hole_easy", episodes=1, seed=5, out=own)
    data, _ = demos.load_dataset(own)
    config = TrainConfig.from_overrides([*tiny, f"base.demos={own}"])
    setup = recipes.resolve("res_hil")[0].build(config, progress=False)
    assert len(setup.buffers.demo) == data.shape[0]
    no_base = [item for item in tiny if not item.startswith("base.checkpoint=")]
    with pytest.raises(ValueError, match="needs the base policy trained on them"):
        recipes.resolve("res_hil")[0].build(
            TrainConfig.from_overrides([*no_base, f"base.demos={own}"]), progress=False)
    other = tmp_path / "hard"
    demos.collect("peg_in_hole_hard", episodes=1, seed=0, out=other)
    with pytest.raises(ValueError, match="holds peg_in_hole_hard demonstrations"):
        recipes.resolve("res_hil")[0].build(
            TrainConfig.from_overrides([*tiny, f"base.demos={other}"]), progress=False)


@pytest.mark.parametrize("task", ["vent_insertion", "cable_3cam"])
def test_the_other_tasks_train_end_to_end(task, tiny, tmp_path, capsys):
    dataset = tmp_path / "demos"
    demos.collect(task, episodes=2, seed=0, out=dataset)
    data, metadata = demos.load_dataset(dataset)
    checkpoint = base_policy.save_checkpoint(tmp_path / "act.pt",
                                             base_policy.pretrain(data, metadata, TINY_ACT))
    overrides = [item for item in tiny if not item.startswith("base.checkpoint=")]
    run_dir = tmp_path / "run"
    code, out = _train(capsys, "res_hil", *overrides, f"task={task}",
                       f"base.checkpoint={checkpoint}", "--out", str(run_dir))
    assert code == 0, out.err
    rows = _metrics(run_dir)
    assert [int(r["transitions"]) for r in rows] == [0, 30, 60]
    code = cli.main(["eval", "--task", task, "--policy", f"run:{run_dir}", "--episodes", "2",
                     "--seed", "0", "--json", "--quiet"])
    assert code == 0
    assert json.loads(capsys.readouterr().out)["success_rate"] == float(rows[-1]["success_rate"])


def test_takeovers_are_counted_once_per_episode_across_batches():
    counters = train.Counters()
    flag = lambda *values: torch.tensor(values, dtype=torch.bool).unsqueeze(-1)  # noqa: E731
    # episode 1: a human step, ends in batch 1; episode 2: no human step; episode 3: its
    # human steps in batch 2, its end in batch 3; episode 4 still running.
    train.count_takeovers(counters, flag(0, 1, 1, 0, 0, 0), flag(0, 0, 0, 1, 0, 1))
    train.count_takeovers(counters, flag(0, 1, 1), flag(0, 0, 0))
    train.count_takeovers(counters, flag(0, 0, 1), flag(1, 0, 0))
    assert (counters.window_episodes, counters.window_taken_over) == (3, 2)
    assert counters.episode_taken_over  # episode 4 has had a human step


def test_resume_extends_the_budget_as_if_it_had_been_the_budget(tiny, tmp_path, capsys):
    """A finished 60-transition run resumed with a 90-transition budget ends as a run of 90
    from the start: its last checkpoint was written before the end-of-run flush, so the
    stream continues exactly."""
    short, straight = tmp_path / "short", tmp_path / "straight"
    code, out = _train(capsys, "res_hil", *tiny, "--out", str(short))
    assert code == 0, out.err
    code, out = _train(capsys, "--resume", str(short), "budget_transitions_override=90")
    assert code == 0, out.err
    code, out = _train(capsys, "res_hil", *tiny, "budget_transitions_override=90",
                       "--out", str(straight))
    assert code == 0, out.err

    def rows(run):
        return [{k: v for k, v in row.items() if k != "wall_s"} for row in _metrics(run)]

    assert [int(row["transitions"]) for row in rows(short)] == [0, 30, 60, 90]
    assert rows(short) == rows(straight)
    saved = json.loads((short / "config.json").read_text())
    assert saved["config"]["budget_transitions_override"] == 90  # config.json says what ran
    assert len(saved["provenance"]["resumed"]) == 1  # and when each part ran
    assert saved["provenance"]["started"]["utc"] <= saved["provenance"]["resumed"][0]["utc"]
    state = [run_folder.RunFolder(run).load_checkpoint()[1] for run in (short, straight)]
    for name in ("online", "demo"):
        a, b = (files.load_memmap(folder / "buffers" / name / "rows", what=name)
                for folder in state)
        assert (a == b).all()


def test_resume_takes_only_a_budget_and_not_a_smaller_one(tiny, tmp_path, capsys):
    run = tmp_path / "run"
    assert _train(capsys, "res_hil", *tiny, "--out", str(run))[0] == 0
    for argv, message in [
            (["td3.lambda_bc=0"], "takes only a new budget"),
            (["budget_minutes=30"], "budget_transitions_override > 0, that key sets it"),
            (["budget_transitions_override=30"], "has collected 60 transitions already")]:
        with pytest.raises(SystemExit):
            _train(capsys, "--resume", str(run), *argv)
        assert message in capsys.readouterr().err
