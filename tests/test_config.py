"""The training config: types, validation, overrides, help; the recipes and presets."""

from __future__ import annotations

import dataclasses
import inspect
import json

import pytest
from reshil_envs import OperatorSettings

from reshil import recipes
from reshil.config import (SECTIONS, TRANSITIONS_PER_MINUTE, ACTConfig, ShapingConfig,
                           TrainConfig, schema)
from reshil.loss import TD3BCResidualLoss


def test_defaults_are_the_papers_appendix_table():
    c = TrainConfig()
    assert (c.learner.gamma, c.learner.tau, c.learner.actor_lr, c.learner.critic_lr,
            c.replay.batch_size, c.replay.demo_fraction) == (0.97, 0.005, 3e-4, 3e-4, 64, 0.5)
    assert (c.learner.policy_delay, c.td3.policy_noise, c.td3.noise_clip) == (2, 0.2, 0.5)
    assert (c.shaping.lambda_int, c.td3.lambda_res, c.td3.lambda_bc) == (0.05, 0.005, 0.4)
    assert (c.learner.grad_clip_actor, c.learner.grad_clip_critic) == (1.0, 10.0)
    assert (c.shaping.penalised_onsets, c.shaping.penalised_steps, c.shaping.rho) == (2, 3, 0.6)


def test_budget_in_minutes_or_transitions():
    assert TrainConfig(budget_minutes=20).budget_transitions() == 20 * TRANSITIONS_PER_MINUTE
    assert TrainConfig(budget_transitions_override=123).budget_transitions() == 123


def test_the_default_budget_is_the_papers_for_the_task():
    # The paper's budgets: 20 minutes on peg-in-hole easy, 45 on every other task.
    assert TrainConfig().budget_minutes == 20.0
    assert TrainConfig(task="peg_in_hole_easy").budget_transitions() == 8400
    for task in ("peg_in_hole_hard", "vent_insertion", "cable_2cam", "cable_3cam"):
        assert TrainConfig(task=task).budget_minutes == 45.0
        assert TrainConfig(task=task).budget_transitions() == 45 * TRANSITIONS_PER_MINUTE
    assert TrainConfig(task="peg_in_hole_hard", budget_minutes=10).budget_minutes == 10.0
    saved = TrainConfig(task="peg_in_hole_hard").to_dict()
    assert saved["budget_minutes"] == 45.0  # the run folder records the resolved budget
    with pytest.raises(ValueError, match="budget_minutes must be > 0"):
        TrainConfig(budget_minutes=-1)


def test_overrides_are_typed():
    c = TrainConfig.from_overrides(["networks.zero_init=false", "networks.hidden_sizes=64,32",
                                    "seed=3", "td3.lambda_bc=0", "operator=none",
                                    "sim_operator.gain_range=0.5,0.8",
                                    "sim_operator.reaction_delay_steps=0,2"])
    assert c.networks.zero_init is False and c.networks.hidden_sizes == (64, 32) and c.seed == 3
    assert c.td3.lambda_bc == 0.0 and isinstance(c.td3.lambda_bc, float) and c.operator == "none"
    assert c.sim_operator.gain_range == (0.5, 0.8) and c.sim_operator.reaction_delay_steps == (0, 2)
    with pytest.raises(ValueError, match="bad value for sim_operator.gain_range: '0.5' "
                                         r"\(expected 2 comma-separated values\)"):
        TrainConfig.from_overrides(["sim_operator.gain_range=0.5"])


def test_unknown_key_names_it_and_the_closest_ones_not_every_key():
    with pytest.raises(ValueError, match="unknown config key 'td3.lamda_bc'") as error:
        TrainConfig.from_overrides(["td3.lamda_bc=0"])
    assert "did you mean td3.lambda_bc" in str(error.value)
    assert "--help" in str(error.value) and len(str(error.value)) < 200
    named = [name for name, _ in schema() if name in str(error.value).split("(")[0]]
    assert 1 <= len(named) <= 3, named
    # a section's key without its section, or in the wrong one, is pointed to its place
    for given, meant in (("lambda_bc", "td3.lambda_bc"), ("learner.batch_size",
                                                          "replay.batch_size")):
        with pytest.raises(ValueError, match=f"did you mean .*{meant}"):
            TrainConfig.from_overrides([f"{given}=1"])


@pytest.mark.parametrize("item", ["learner.utd_ratio=nan", "collection.exploration_noise=nan",
                                  "td3.lambda_res=nan", "td3.lambda_bc=nan",
                                  "shaping.lambda_int=nan", "td3.policy_noise=nan",
                                  "td3.noise_clip=nan", "sac.target_entropy_per_dim=nan",
                                  "budget_minutes=inf", "learner.gamma=-inf"])
def test_non_finite_values_are_refused_by_name(item):
    name = item.split("=")[0]
    with pytest.raises(ValueError, match=f"^{name} must be a finite number"):
        TrainConfig.from_overrides([item])


@pytest.mark.parametrize("item, message", [
    ("seed=-5", "seed must be in \\[0, 2\\*\\*32 - 1\\], got -5"),
    ("evaluation.seed=4294967296", "^evaluation.seed must be in"),
    ("replay.capacity=10000000000000", "^replay.capacity must be <= 10,000,000"),
    ("networks.hidden_sizes=99999", "^networks.hidden_sizes must be at most 4096 wide"),
    ("act.nheads=3", r"^act.hidden_dim \(128\) must be divisible by nheads \(3\)"),
    ("sim_operator.release_fraction=0", "^sim_operator.release_fraction must be in"),
    ("threads=1000", "threads must be <= 256"),
])
def test_out_of_range_values_are_refused_by_name(item, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig.from_overrides([item])


@pytest.mark.parametrize("item, message", [
    ("seed=abc", "bad value for seed: 'abc'"),
    ("networks.zero_init=maybe", "bad value for networks.zero_init"),
    ("operator=robot", "bad value for operator"),
    ("learner.gamma=1.5", "^learner.gamma must be in"),
    ("replay.batch_size=0", "^replay.batch_size must be > 0"),
    ("replay.demo_fraction=1", "^replay.demo_fraction must be in"),
    ("td3.lambda_bc=-1", "^td3.lambda_bc must be >= 0"),
    ("collection.learner_mode=later", "bad value for collection.learner_mode"),
    ("act.iterations=5", "unknown config key 'act.iterations'"),  # base.* sets it
    ("seed", "expected key=value"),
])
def test_bad_values_are_clear_errors(item, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig.from_overrides([item])


def test_help_lists_every_key_with_its_default_and_doc():
    text = TrainConfig.help_text()
    for name, field in schema():
        assert f"  {name}=" in text
        assert field.metadata["doc"] in text
    assert "td3.lambda_bc=0.4" in text and "networks.hidden_sizes=256,256" in text
    for section in SECTIONS:
        assert f" {section}.*: " in text  # each section under its heading


def test_every_section_is_the_dataclass_its_component_takes():
    c = TrainConfig.from_overrides(["shaping.rho=0.5", "sim_operator.angle_tol_deg=4"])
    assert c.shaping == ShapingConfig(rho=0.5)  # reshil.shaping's own config
    assert c.sim_operator == OperatorSettings(angle_tol_deg=4.0)  # the simulated operator's
    assert dataclasses.fields(c.td3) and {field.name for field in dataclasses.fields(c.td3)} \
        <= set(inspect.signature(TD3BCResidualLoss).parameters)  # its constructor's
    assert c.pretraining() == ACTConfig(iterations=20 * 100, seed=0)
    assert TrainConfig.from_overrides(["seed=4", "base.n_demos=3",
                                       "base.iterations_per_demo=7"]).pretraining() \
        == ACTConfig(iterations=21, seed=4)
    with pytest.raises(TypeError, match="shaping must be a ShapingConfig"):
        TrainConfig(shaping=ACTConfig())


def test_round_trip_through_the_saved_dict():
    c = TrainConfig.from_overrides(["networks.hidden_sizes=8,8", "shaping.lambda_int=0",
                                    "sim_operator.gain_range=0.5,0.6"])
    saved = json.loads(c.to_json())
    assert saved["shaping"]["lambda_int"] == 0.0 and saved["networks"]["hidden_sizes"] == [8, 8]
    assert TrainConfig.from_dict(saved) == c
    assert TrainConfig.from_flat(c.to_flat()) == c
    assert c.with_values({"evaluation.episodes": 3}).evaluation.episodes == 3


def test_presets_are_a_few_flags_over_res_hil():
    module, values = recipes.resolve("naive_res_hil")
    assert module is recipes.resolve("res_hil")[0]
    assert values == {"networks.zero_init": False, "shaping.lambda_int": 0.0,
                      "td3.lambda_bc": 0.0}
    assert recipes.resolve("res_hil_no_zero_init")[1] == {"networks.zero_init": False}
    assert recipes.resolve("res_hil_no_shaping")[1] == {"shaping.lambda_int": 0.0}
    assert recipes.resolve("res_hil_no_bc")[1] == {"td3.lambda_bc": 0.0}
    with pytest.raises(ValueError, match=r"unknown recipe 'res_hill' \(did you mean "
                                         r"'res_hil'\?\); recipes: act, act_100, hil_serl, res_hil, naive_res_hil"):
        recipes.resolve("res_hill")


@pytest.mark.parametrize("backend", ["tensorboard", "wandb", "mlflow"])
def test_a_logger_backend_that_is_not_installed_names_its_extra(backend, monkeypatch):
    import importlib.util

    from reshil import run_folder

    assert TrainConfig.from_overrides([f"logger={backend}"]).logger == backend
    found = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",  # as on a machine without it
                        lambda name, *args: None if name == backend else found(name, *args))
    with pytest.raises(ValueError, match=f'^logger={backend} needs the {backend}'
                                         f'( and \\w+ packages| package): '
                                         f'pip install "reshil\\[{backend}\\]"$'):
        run_folder.check_logger(backend)
