"""The training config: types, validation, overrides, help; the recipes and presets."""

from __future__ import annotations

import dataclasses

import pytest

from reshil import recipes
from reshil.config import TRANSITIONS_PER_MINUTE, TrainConfig


def test_defaults_are_the_papers_appendix_table():
    c = TrainConfig()
    assert (c.gamma, c.tau, c.actor_lr, c.critic_lr, c.batch_size, c.demo_fraction) == \
        (0.97, 0.005, 3e-4, 3e-4, 64, 0.5)
    assert (c.policy_delay, c.policy_noise, c.noise_clip) == (2, 0.2, 0.5)
    assert (c.lambda_int, c.lambda_res, c.lambda_bc) == (0.05, 0.005, 0.4)
    assert (c.grad_clip_actor, c.grad_clip_critic) == (1.0, 10.0)
    assert (c.shaping_onsets, c.shaping_steps, c.shaping_rho) == (2, 3, 0.6)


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
    c = TrainConfig.from_overrides(["zero_init=false", "hidden_sizes=64,32", "seed=3",
                                    "lambda_bc=0", "operator=none"])
    assert c.zero_init is False and c.hidden_sizes == (64, 32) and c.seed == 3
    assert c.lambda_bc == 0.0 and isinstance(c.lambda_bc, float) and c.operator == "none"


def test_unknown_key_names_it_and_the_closest_ones_not_every_key():
    with pytest.raises(ValueError, match="unknown config key 'lamda_bc'") as error:
        TrainConfig.from_overrides(["lamda_bc=0"])
    assert "did you mean lambda_bc" in str(error.value)
    assert "--help" in str(error.value) and len(str(error.value)) < 200
    named = [field.name for field in dataclasses.fields(TrainConfig)
             if field.name in str(error.value).split("(")[0]]
    assert 1 <= len(named) <= 3, named


@pytest.mark.parametrize("item", ["utd_ratio=nan", "exploration_noise=nan", "lambda_res=nan",
                                  "lambda_bc=nan", "lambda_int=nan", "policy_noise=nan",
                                  "noise_clip=nan", "target_entropy_per_dim=nan",
                                  "budget_minutes=inf", "gamma=-inf"])
def test_non_finite_values_are_refused_by_name(item):
    name = item.split("=")[0]
    with pytest.raises(ValueError, match=f"^{name} must be a finite number"):
        TrainConfig.from_overrides([item])


@pytest.mark.parametrize("item, message", [
    ("seed=-5", "seed must be in \\[0, 2\\*\\*32 - 1\\], got -5"),
    ("eval_seed=4294967296", "eval_seed must be in"),
    ("buffer_capacity=10000000000000", "buffer_capacity must be <= 10,000,000"),
    ("hidden_sizes=99999", "hidden_sizes must be at most 4096 wide"),
    ("threads=1000", "threads must be <= 256"),
])
def test_out_of_range_values_are_refused_by_name(item, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig.from_overrides([item])


@pytest.mark.parametrize("item, message", [
    ("seed=abc", "bad value for seed: 'abc'"),
    ("zero_init=maybe", "bad value for zero_init"),
    ("operator=robot", "bad value for operator"),
    ("gamma=1.5", "gamma must be in"),
    ("batch_size=0", "batch_size must be > 0"),
    ("demo_fraction=1", "demo_fraction must be in"),
    ("lambda_bc=-1", "lambda_bc must be >= 0"),
    ("seed", "expected key=value"),
])
def test_bad_values_are_clear_errors(item, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig.from_overrides([item])


def test_help_lists_every_key_with_its_default_and_doc():
    text = TrainConfig.help_text()
    for field in dataclasses.fields(TrainConfig):
        assert f"  {field.name}=" in text
        assert field.metadata["doc"] in text
    assert "lambda_bc=0.4" in text and "hidden_sizes=256,256" in text


def test_round_trip_through_the_saved_dict():
    c = TrainConfig.from_overrides(["hidden_sizes=8,8", "lambda_int=0"])
    assert TrainConfig.from_dict(c.to_dict()) == c


def test_presets_are_a_few_flags_over_res_hil():
    module, values = recipes.resolve("naive_res_hil")
    assert module is recipes.resolve("res_hil")[0]
    assert values == {"zero_init": False, "lambda_int": 0.0, "lambda_bc": 0.0}
    assert recipes.resolve("res_hil_no_zero_init")[1] == {"zero_init": False}
    assert recipes.resolve("res_hil_no_shaping")[1] == {"lambda_int": 0.0}
    assert recipes.resolve("res_hil_no_bc")[1] == {"lambda_bc": 0.0}
    with pytest.raises(ValueError, match=r"unknown recipe 'res_hill' \(did you mean "
                                         r"'res_hil'\?\); recipes: act, act_100, hil_serl, res_hil, naive_res_hil"):
        recipes.resolve("res_hill")
