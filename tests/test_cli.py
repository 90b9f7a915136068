"""The reshil command line."""

from __future__ import annotations

import json

import pytest

from reshil import cli


def _run(capsys, *argv):
    code = cli.main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_tasks_json(capsys):
    code, out, _ = _run(capsys, "tasks", "--json")
    assert code == 0
    assert json.loads(out) == {"tasks": ["cable_2cam", "cable_3cam", "peg_in_hole_easy",
                                         "peg_in_hole_hard", "vent_insertion"]}


def test_eval_json_has_the_documented_fields(capsys):
    code, out, _ = _run(capsys, "eval", "--task", "peg_in_hole_easy", "--policy", "expert",
                        "--episodes", "3", "--seed", "1", "--json", "--quiet")
    assert code == 0
    summary = json.loads(out)
    assert summary["episodes"] == 3
    assert summary["success_rate"] == 1.0
    assert 1.0 < summary["mean_cycle_time_s"] < 10.0
    assert summary["intervention_ratio"] == 0.0


def test_eval_with_operator_counts_interventions(capsys):
    code, out, _ = _run(capsys, "eval", "--task", "peg_in_hole_easy", "--policy", "zero",
                        "--operator", "sim", "--episodes", "2", "--json", "--quiet")
    assert code == 0
    summary = json.loads(out)
    assert 0.0 < summary["intervention_ratio"] < 1.0
    # standing still, the policy makes no progress: the operator steps in for that
    assert summary["episodes_taken_over"] == 2
    assert set(summary["takeovers"]) == {"stalled"} and summary["takeovers"]["stalled"] >= 2


def test_eval_table_output(capsys):
    code, out, _ = _run(capsys, "eval", "--task", "peg_in_hole_hard", "--policy", "random",
                        "--episodes", "1", "--quiet")
    assert code == 0
    assert "success rate" in out and "intervention ratio" in out


@pytest.mark.parametrize("argv, message", [
    (["eval", "--task", "nope", "--policy", "expert"],
     "unknown task 'nope'; registered tasks: cable_2cam, cable_3cam, peg_in_hole_easy, "
     "peg_in_hole_hard, vent_insertion"),
    (["render", "--task", "peg_in_hole_easy", "--out", "unused", "--size", "4"],
     "size must be in [16, 480]"),
    (["eval", "--task", "peg_in_hole_easy", "--policy", "greedy"],
     "unknown policy 'greedy'; valid policies: expert, random, zero"),
    (["eval", "--task", "peg_in_hole_easy", "--policy", "zero", "--episodes", "0"],
     "argument --episodes: must be >= 1, got 0"),
])
def test_bad_input_is_a_clear_error_not_a_traceback(capsys, argv, message):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_render_writes_a_png_per_camera_at_reset_and_at_the_end(capsys, tmp_path):
    from matplotlib import image

    code, out, _ = _run(capsys, "render", "--task", "vent_insertion", "--seed", "0",
                        "--out", str(tmp_path), "--size", "48")
    assert code == 0
    assert "expert episode" in out and "success" in out
    names = sorted(path.name for path in tmp_path.iterdir())
    assert names == sorted(f"{camera}_{moment}.png" for moment in ("reset", "end")
                           for camera in ("overview", "wrist_left", "wrist_right"))
    reset, end = (image.imread(tmp_path / f"wrist_left_{m}.png") for m in ("reset", "end"))
    assert reset.shape[:2] == (48, 48) and reset.std() > 0.05
    assert not (reset == end).all()  # the lid moved into the vent


@pytest.mark.parametrize("command", [[], ["tasks"], ["eval"], ["render"]])
def test_help(capsys, command):
    with pytest.raises(SystemExit) as exit_info:
        cli.main([*command, "--help"])
    assert exit_info.value.code == 0
    assert "usage: reshil" in capsys.readouterr().out


@pytest.mark.parametrize("recipe,expected", [
    ("hil_serl", ["replay.batch_size=256", "td3.lambda_bc=0.0", "learner.gamma=0.97"]),
    ("res_hil", ["replay.batch_size=64", "td3.lambda_bc=0.4"]),
    ("res_hil_no_bc", ["replay.batch_size=64", "td3.lambda_bc=0.0"]),
    (None, ["replay.batch_size=64", "td3.lambda_bc=0.4"]),
])
def test_train_help_shows_the_recipes_own_values(capsys, recipe, expected):
    with pytest.raises(SystemExit):
        cli.main(["train", *([recipe] if recipe else []), "--out", "somewhere", "--help"])
    out = capsys.readouterr().out
    assert f"defaults are the {recipe or 'res_hil'} recipe's" in out
    keys = {line.strip() for line in out.splitlines() if line.startswith("  ") and
            "=" in line and not line.startswith("   ")}
    assert set(expected) <= keys, sorted(keys)[:10]


def test_print_config_shows_the_resolved_config_and_runs_nothing(capsys, tmp_path):
    import json

    cache = tmp_path / "cache"
    code = cli.main(["train", "hil_serl", "seed=3", f"base.cache={cache}", "--print-config",
                     "--out", str(tmp_path / "run")])
    assert code == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["recipe"] == "hil_serl" and shown["run_dir"] == str(tmp_path / "run")
    assert (shown["config"]["seed"], shown["config"]["replay"]["batch_size"]) == (3, 256)
    assert not cache.exists() and not (tmp_path / "run").exists()  # no demos, no folder
    with pytest.raises(SystemExit):  # a bad value is still refused
        cli.main(["train", "hil_serl", "seed=-1", "--print-config"])


@pytest.mark.parametrize("argv", [["train", "res_hil", "seed=2", "--print-config"],
                                  ["train", "hil_serl", "--help"]])
def test_print_config_and_train_help_import_no_torch(argv):
    """They read the recipe's values only: torch, TorchRL and tensordict (seconds of imports)
    stay unloaded, in a fresh process."""
    import subprocess
    import sys

    script = ("import sys\nfrom reshil import cli\ntry:\n    cli.main(%r)\nexcept SystemExit:\n"
              "    pass\nheavy = sorted(m for m in ('torch', 'torchrl', 'tensordict') "
              "if m in sys.modules)\nprint('heavy:', heavy, file=sys.stderr)\n" % argv)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert "heavy: []" in done.stderr, done.stderr[-500:]
    assert "recipe" in done.stdout or "sim_operator." in done.stdout
