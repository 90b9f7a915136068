"""Each baseline recipe end to end on a tiny budget (``act``, ``act_100``, ``resfit``,
``hil_serl``), and the pieces they add: n-step storage and SAC's target."""

from __future__ import annotations

import csv
import dataclasses
import json

import pytest
import torch
from tensordict import TensorDict

import reshil
from reshil import cli, keys, recipes
from reshil.config import TrainConfig
from reshil.loss import SACLossNoEntropyBackup
from reshil.networks import make_critic, make_gaussian_actor


def _run(capsys, tmp_path, recipe, overrides):
    run_dir = tmp_path / recipe
    code = cli.main(["train", recipe, *overrides, "--out", str(run_dir), "--quiet"])
    out = capsys.readouterr()
    assert code == 0, out.err
    with (run_dir / "metrics.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    return run_dir, rows, out.out


def test_recipe_names_include_the_papers_rows():
    names = recipes.recipe_names()
    for name in ("res_hil", "naive_res_hil", "res_hil_no_zero_init", "res_hil_no_shaping",
                 "res_hil_no_bc", "act", "act_100", "resfit", "hil_serl"):
        assert name in names


def test_act_evaluates_the_frozen_base_on_the_schedule(tiny, tmp_path, capsys):  # noqa: F811
    run_dir, rows, out = _run(capsys, tmp_path, "act", tiny)
    assert [int(r["transitions"]) for r in rows] == [0, 30, 60]
    assert len({r["success_rate"] for r in rows}) == 1  # frozen: one level throughout
    assert all(r["updates"] == "0" and r["loss_qvalue"] == "" for r in rows)
    assert "act (frozen, ACT-2)" in out
    assert not (run_dir / "checkpoints").exists()


def test_act_100_is_act_with_100_demos():
    module, values = recipes.resolve("act_100")
    assert module is recipes.resolve("act")[0] and values["base.n_demos"] == 100


def test_resfit_trains_a_residual_with_n_step_returns_and_no_operator(
        tiny, tmp_path, capsys):  # noqa: F811
    run_dir, rows, _ = _run(capsys, tmp_path, "resfit",
                            [*tiny, "learner.critic_warmup_updates=0"])
    config = TrainConfig.from_dict(json.loads((run_dir / "config.json").read_text())["config"])
    assert (config.replay.n_step, config.operator, config.td3.lambda_bc,
            config.td3.lambda_res) == (3, "none", 0.0, 0.0)
    assert float(rows[-1]["intervention_ratio"]) == 0.0
    # a pure TD3 objective: the actor loss is its RL term alone (no BC, no penalty)
    assert float(rows[-1]["loss_actor"]) == pytest.approx(float(rows[-1]["loss_actor_rl"]))
    from reshil.buffers import PairedReplayBuffer
    from reshil.nstep import NStepTransform
    from reshil.shaping import InterventionRewardTransform
    from reshil.storing import StoredLayout, on_extend

    # a dump loads into a buffer with the same transforms (their held rows are in it)
    buffers = PairedReplayBuffer(1000, transform=on_extend(
        StoredLayout(), InterventionRewardTransform(), NStepTransform(3, 0.99)))
    buffers.loads(run_dir / "checkpoints" / "transitions-00000060" / "buffers")
    steps = buffers.online.storage.get(slice(0, len(buffers.online)))[keys.STEPS_TO_NEXT_OBS]
    assert int(steps.max()) == 3 and int(steps.min()) >= 1
    demo_steps = buffers.demo.storage.get(slice(0, len(buffers.demo)))[keys.STEPS_TO_NEXT_OBS]
    assert int(demo_steps.max()) == 3  # the demos are n-step too


def test_hil_serl_trains_sac_with_no_base(tiny, tmp_path, capsys):  # noqa: F811
    run_dir, rows, out = _run(capsys, tmp_path, "hil_serl", tiny)
    assert rows[-1]["loss_actor"] != "" and rows[-1]["loss_alpha"] != ""
    assert float(rows[-1]["alpha"]) > 0
    assert "at the start (no base policy)" in out
    assert float(rows[-1]["intervention_ratio"]) > 0  # the operator is in the loop
    # `reshil eval --policy run:DIR` rebuilds the SAC policy (its mean, no base)
    code = cli.main(["eval", "--task", "peg_in_hole_easy", "--policy", f"run:{run_dir}",
                     "--episodes", "2", "--seed", "0", "--json", "--quiet"])
    assert code == 0
    assert json.loads(capsys.readouterr().out)["success_rate"] == float(rows[-1]["success_rate"])


def _sac_batch(n=8, terminated=False):
    return TensorDict({
        "observation": torch.randn(n, 3), "action": torch.rand(n, 2) * 2 - 1,
        "next": TensorDict({"observation": torch.randn(n, 3), "reward": torch.rand(n, 1),
                            "done": torch.full((n, 1), terminated),
                            "terminated": torch.full((n, 1), terminated)}, [n])}, [n])


@pytest.mark.parametrize("backup", [False, True])
def test_sac_target_backs_the_entropy_up_only_when_asked(backup):
    torch.manual_seed(0)
    actor = make_gaussian_actor(3, 2, action_key="action")
    loss = SACLossNoEntropyBackup(actor, make_critic(3, 2), alpha_init=1.0,
                                  backup_entropy=backup)
    batch = _sac_batch()
    targets = []
    for log_alpha in (0.0, 3.0):
        loss.log_alpha.data.fill_(log_alpha)
        torch.manual_seed(1)  # the same next-action sample
        targets.append(loss.qvalue_v2_loss(batch.clone())[0].detach())  # via the target
    assert torch.equal(targets[0], targets[1]) is (not backup)
    assert loss._alpha.item() == pytest.approx(torch.e ** 3)  # the actor's alpha is intact


OWN_RECIPE = """\"\"\"A recipe of one's own: Res-HIL's wiring with other values.\"\"\"
from reshil_recipes.res_hil import build

DEFAULTS = {"td3.lambda_bc": 0.1, "collection.exploration_noise": 0.02}
"""


def test_a_recipe_outside_the_package_trains_by_module_path(tiny, tmp_path, capsys,
                                                            monkeypatch):  # noqa: F811
    package = tmp_path / "my_pkg"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "my_recipe.py").write_text(OWN_RECIPE)
    monkeypatch.syspath_prepend(str(tmp_path))
    module, values = recipes.resolve("my_pkg.my_recipe")
    assert values == {"td3.lambda_bc": 0.1, "collection.exploration_noise": 0.02}
    run_dir, rows, _ = _run(capsys, tmp_path, "my_pkg.my_recipe", tiny)
    saved = json.loads((run_dir / "config.json").read_text())
    assert saved["recipe"] == "my_pkg.my_recipe" and saved["config"]["td3"]["lambda_bc"] == 0.1
    assert int(rows[-1]["transitions"]) == 60
    code = cli.main(["eval", "--task", "peg_in_hole_easy", "--policy", f"run:{run_dir}",
                     "--episodes", "2", "--seed", "0", "--json", "--quiet"])
    assert code == 0
    assert json.loads(capsys.readouterr().out)["success_rate"] == float(rows[-1]["success_rate"])


def test_a_module_that_is_not_a_recipe_is_refused_by_name(tmp_path, monkeypatch):
    (tmp_path / "not_a_recipe.py").write_text("x = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ValueError, match="not_a_recipe is not a recipe: it has no build"):
        recipes.resolve("not_a_recipe")
    with pytest.raises(ValueError, match="unknown recipe 'no_such.recipe'.*or a module path"):
        recipes.resolve("no_such.recipe")
    with pytest.raises(ValueError, match="no recipe module 'no_such.recipe' can be imported"):
        recipes.load("no_such.recipe")


def test_a_recipe_runs_as_a_script(tiny, tmp_path):  # noqa: F811
    import os
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "reshil_recipes.res_hil", *tiny,
                           "budget_transitions_override=30", "--out", str(tmp_path / "run"),
                           "--quiet"], capture_output=True, text=True, timeout=600,
                          cwd=tmp_path, env={**os.environ, "MUJOCO_GL": "egl"})
    assert done.returncode == 0, done.stderr[-2000:]
    assert "| res_hil, " in done.stdout and "RuntimeWarning" not in done.stderr
    assert (tmp_path / "run" / "metrics.csv").is_file()


def test_a_recipe_on_another_env_trains_and_evaluates_through_the_cli(tmp_path, capsys,
                                                                      monkeypatch):
    """Pendulum-v1 (gymnasium): no success signal, a 1-D action, none of reshil's tasks."""
    import pathlib

    monkeypatch.syspath_prepend(str(pathlib.Path(__file__).parent))
    run_dir, rows, out = _run(capsys, tmp_path, "pendulum_recipe", ["seed=1"])
    assert [int(row["transitions"]) for row in rows] == [0, 400]
    assert int(rows[-1]["updates"]) > 0 and float(rows[-1]["loss_qvalue"]) > 0
    assert rows[-1]["success_rate"] == "" and "| pendulum_recipe, " in out
    code = cli.main(["eval", "--policy", f"run:{run_dir}", "--json", "--quiet"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["task"] == "Pendulum-v1" and summary["success_rate"] is None
    # the same evaluation as the run's last row: the same configurations, the same actor
    assert summary["mean_abs_residual"] == float(rows[-1]["mean_abs_residual"]) > 0


def test_a_cached_base_made_with_other_act_settings_is_refused_by_name(tiny, tmp_path,
                                                                        monkeypatch):
    import dataclasses
    import shutil

    from reshil_recipes import common

    from conftest import TINY_ACT

    made = next(item for item in tiny if item.startswith("base.checkpoint=")).split("=", 1)[1]
    cell = common.cache_cell(tmp_path, "peg_in_hole_easy", 2, TINY_ACT.seed)
    cell.mkdir(parents=True)
    shutil.copy(made, cell / "act.pt")
    threads = torch.load(made, weights_only=True)["torch_threads"]
    # the settings and the thread count it was made with find it ...
    assert common.base_checkpoint("peg_in_hole_easy", 2, tmp_path, TINY_ACT, threads=threads,
                                  progress=False) == cell / "act.pt"
    # ... others are refused, naming each setting that differs, before anything is made
    other = dataclasses.replace(TINY_ACT, chunk_size=8, kl_weight=1.0)
    with pytest.raises(ValueError, match=r"pretrained with act.chunk_size=4 \(asked: 8\), "
                                         r"act.kl_weight=10.0 \(asked: 1.0\)"):
        common.base_checkpoint("peg_in_hole_easy", 2, tmp_path, other, threads=threads,
                               progress=False)
    with pytest.raises(ValueError, match=f"base.pretrain_threads={threads} \\(asked: "
                                         f"{threads + 1}\\)"):
        common.base_checkpoint("peg_in_hole_easy", 2, tmp_path, TINY_ACT,
                               threads=threads + 1, progress=False)
    # ... and so is one pretrained on a CPU with other instruction sets (other rounding)
    other_cpu = {"capability": "NOT_THIS_ONE", "extensions": [], "overrides": {}}
    with monkeypatch.context() as patch:
        patch.setattr(reshil, "cpu_features", lambda: other_cpu)
        with pytest.raises(ValueError, match=r"the CPU instruction sets \{'capability': .*"
                                             r"\(this machine: \{'capability': 'NOT_THIS"):
            common.base_checkpoint("peg_in_hole_easy", 2, tmp_path, TINY_ACT,
                                   threads=threads, progress=False)
    # one from before the record is taken, with a warning that it cannot be checked
    checkpoint = torch.load(cell / "act.pt", weights_only=True)
    del checkpoint["cpu"]
    torch.save(checkpoint, cell / "act.pt")
    with pytest.warns(UserWarning, match="records no CPU instruction sets"):
        common.base_checkpoint("peg_in_hole_easy", 2, tmp_path, TINY_ACT, threads=threads,
                               progress=False)
    # and act.* settings with a given checkpoint are a contradiction
    config = TrainConfig.from_overrides([*tiny, "act.chunk_size=8"])
    with pytest.raises(ValueError, match="act.* settings make a base policy"):
        common.resolve_base(config, progress=False)


def test_a_made_base_is_pretrained_as_configured_and_cached(tmp_path):
    from reshil_recipes import common

    from reshil import base_policy

    config = TrainConfig.from_overrides([
        f"base.cache={tmp_path}", "base.n_demos=1", "base.iterations_per_demo=3", "seed=5",
        "act.hidden_dim=32", "act.nheads=4", "act.chunk_size=4", "base.pretrain_threads=1"])
    threads = torch.get_num_threads()
    path, dataset = common.resolve_base(config, progress=False)
    assert torch.get_num_threads() == threads  # restored after pretraining
    assert path == common.cache_cell(tmp_path, "peg_in_hole_easy", 1, 5) / "act.pt"
    made = base_policy.load_checkpoint(path)
    assert made["torch_threads"] == 1
    assert made["config"] == dataclasses.asdict(config.pretraining())
    assert made["config"]["iterations"] == 3 and made["config"]["seed"] == 5
    assert common.resolve_base(config, progress=False) == (path, dataset)  # found again


def test_demonstrator_settings_make_demonstrations_of_their_own(tmp_path):
    """``demonstrator.*`` keys reach the demonstrator; the demonstrations they make are
    cached in a cell of their own, and the default cell keeps its name."""
    import json

    from reshil import demos
    from reshil_recipes import common

    default = TrainConfig.from_overrides([f"base.cache={tmp_path}", "base.n_demos=1",
                                          "seed=5"])
    jittery = default.with_values({"demonstrator.jitter": 0.12})
    made = common.demo_dataset(default, progress=False)
    other = common.demo_dataset(jittery, progress=False)
    assert made == common.cache_cell(tmp_path, "peg_in_hole_easy", 1, 5) / "demos"
    assert made.parent.name == "1demos-seed5"
    assert other.parent.name.startswith("1demos-seed5-demonstrator")
    (data, metadata), (other_data, other_metadata) = map(demos.load_dataset, (made, other))
    assert metadata["demonstrator"]["jitter"] == 0.06
    assert other_metadata["demonstrator"]["jitter"] == 0.12
    assert not torch.equal(data["action"][:10], other_data["action"][:10])
    assert common.demo_dataset(jittery, progress=False) == other  # found again
    # a cell whose demonstrations were made with other settings is refused by name
    meta_file = made / "metadata.json"
    meta_file.write_text(json.dumps({**json.loads(meta_file.read_text()),
                                     "demonstrator": other_metadata["demonstrator"]}))
    with pytest.raises(ValueError, match=r"with the demonstrator's jitter=0.12 "
                                         r"\(asked: 0.06\); use another base.cache"):
        common.demo_dataset(default, progress=False)
    # and demonstrator.* settings with given demonstrations are a contradiction
    with pytest.raises(ValueError, match=r"demonstrator.\* settings make demonstrations"):
        common.resolve_base(jittery.with_values({"base.demos": str(other)}), progress=False)


def test_a_cached_base_s_stopped_pretraining_continues_when_asked_again(tmp_path,
                                                                       monkeypatch):
    import dataclasses

    from reshil import base_policy
    from reshil_recipes import common

    from conftest import TINY_ACT

    act = dataclasses.replace(TINY_ACT, iterations=base_policy.SAVE_EVERY + 10)
    pretrain, seen = base_policy.pretrain, []

    def stopped(*args, **kwargs):
        def progress(iteration, loss):
            if iteration == base_policy.SAVE_EVERY + 4:
                raise KeyboardInterrupt  # a stop after the first save
        return pretrain(*args, **{**kwargs, "progress": progress})

    monkeypatch.setattr(base_policy, "pretrain", stopped)
    with pytest.raises(KeyboardInterrupt):
        common.base_checkpoint("peg_in_hole_easy", 2, tmp_path, act, progress=False)
    cell = common.cache_cell(tmp_path, "peg_in_hole_easy", 2, act.seed)
    assert (cell / common.PRETRAIN_STATE).is_file() and not (cell / "act.pt").exists()
    monkeypatch.setattr(base_policy, "pretrain", lambda *args, **kwargs: pretrain(
        *args, **{**kwargs, "progress": lambda iteration, loss: seen.append(iteration)}))
    path = common.base_checkpoint("peg_in_hole_easy", 2, tmp_path, act, progress=False)
    assert path == cell / "act.pt" and not (cell / common.PRETRAIN_STATE).exists()
    assert seen == list(range(base_policy.SAVE_EVERY, act.iterations))  # only the rest ran
