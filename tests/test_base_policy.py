"""The ACT base policy: pretraining, checkpoints, frozen execution with temporal ensembling."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch
from tensordict import TensorDict

from reshil import base_policy, cli, demos
from reshil.base_policy import ACTConfig, FrozenACTPolicy

TINY = ACTConfig(chunk_size=4, hidden_dim=32, nheads=4, num_encoder_layers=1,
                 num_decoder_layers=1, latent_dim=8, iterations=5, batch_size=16)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("act") / "demos"
    demos.collect("peg_in_hole_easy", episodes=2, seed=0, out=path)
    return path


@pytest.fixture(scope="module")
def checkpoint(dataset):
    data, metadata = demos.load_dataset(dataset)
    return base_policy.pretrain(data, metadata, TINY)


def test_temporal_ensembling_matches_a_hand_computation():
    predictions = torch.tensor([[1.0], [2.0], [3.0]])  # oldest first
    weights = [1.0, math.exp(-0.5), math.exp(-1.0)]
    expected = sum(w * p for w, p in zip(weights, [1.0, 2.0, 3.0])) / sum(weights)
    assert base_policy.temporal_ensemble(predictions, 0.5).item() == pytest.approx(expected)
    assert base_policy.temporal_ensemble(predictions, 0.0).item() == pytest.approx(2.0)


def test_chunk_targets_stay_inside_their_episode():
    actions = torch.arange(5.0).unsqueeze(-1)
    chunks = base_policy.chunk_targets(actions, torch.tensor([0, 0, 0, 1, 1]), 3)
    assert chunks.squeeze(-1).tolist() == [[0, 1, 2], [1, 2, 2], [2, 2, 2], [3, 4, 4], [4, 4, 4]]


def test_policy_ensembles_the_chunks_covering_the_step(checkpoint):
    policy = FrozenACTPolicy(checkpoint, temporal_ensemble_k=0.3)
    observations = torch.randn(3, checkpoint["observation_dim"])
    outputs = [policy(TensorDict(observation=o, env_index=torch.tensor(0)))["action_base"]
               for o in observations]
    normalised = (observations - policy.observation_mean) / policy.observation_std
    with torch.no_grad():
        chunks = policy.model(normalised)[0]  # the chunk predicted at each step
    current = torch.stack([chunks[0, 2], chunks[1, 1], chunks[2, 0]])  # oldest first
    expected = base_policy.temporal_ensemble(current, 0.3) * policy.action_std + policy.action_mean
    torch.testing.assert_close(outputs[2], expected)


def test_chunk_state_resets_only_for_the_sub_envs_being_reset(checkpoint):
    policy = FrozenACTPolicy(checkpoint, num_envs=2)
    fresh = FrozenACTPolicy(checkpoint, num_envs=2)
    observations = torch.randn(4, 2, checkpoint["observation_dim"])
    both = torch.tensor([0, 1])
    for t in range(3):
        policy(TensorDict(observation=observations[t], env_index=both, batch_size=[2]))
    policy.reset(torch.tensor([True, False]))
    after = policy(TensorDict(observation=observations[3], env_index=both, batch_size=[2]))
    first_step = fresh(TensorDict(observation=observations[3], env_index=both, batch_size=[2]))
    torch.testing.assert_close(after["action_base"][0], first_step["action_base"][0])
    assert not torch.allclose(after["action_base"][1], first_step["action_base"][1])
    assert policy._steps == [1, 4]


def test_base_policy_is_frozen(checkpoint):
    policy = FrozenACTPolicy(checkpoint)
    policy.train()
    assert not policy.training and not policy.model.training
    assert not any(p.requires_grad for p in policy.parameters())


def test_checkpoint_round_trips(checkpoint, tmp_path):
    path = base_policy.save_checkpoint(tmp_path / "act.pt", checkpoint)
    loaded = base_policy.load_checkpoint(path, task="peg_in_hole_easy", observation_dim=28)
    for name, value in checkpoint["state_dict"].items():
        assert torch.equal(loaded["state_dict"][name], value)
    assert loaded["libraries"] == checkpoint["libraries"]
    assert loaded["libraries"]["torch"] == torch.__version__
    assert loaded["torch_threads"] == torch.get_num_threads()
    observation = torch.randn(28)
    a = FrozenACTPolicy(checkpoint)(TensorDict(observation=observation))["action_base"]
    b = FrozenACTPolicy(loaded)(TensorDict(observation=observation))["action_base"]
    assert torch.equal(a, b)


def test_bad_checkpoints_give_clear_errors(checkpoint, tmp_path):
    path = base_policy.save_checkpoint(tmp_path / "act.pt", checkpoint)
    with pytest.raises(ValueError, match="trained on 'peg_in_hole_easy', not 'peg_in_hole_hard'"):
        base_policy.load_checkpoint(path, task="peg_in_hole_hard")
    with pytest.raises(ValueError, match="observations of size 28"):
        base_policy.load_checkpoint(path, observation_dim=30)
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"\x00not a checkpoint" * 10)
    with pytest.raises(ValueError, match="corrupt.pt is not a readable ACT checkpoint"):
        base_policy.load_checkpoint(corrupt)
    with pytest.raises(FileNotFoundError):
        base_policy.load_checkpoint(tmp_path / "missing.pt")


class _Payload:
    """An arbitrary object: unpickling it could run code, so weights_only must refuse it."""


def test_weights_only_loading_refuses_a_pickle_payload(tmp_path):
    path = tmp_path / "payload.pt"
    torch.save({"format": base_policy.CHECKPOINT_FORMAT, "payload": _Payload()}, path)
    with pytest.raises(ValueError, match="holds objects other than tensors.*refused"):
        base_policy.load_checkpoint(path)


def test_pretrain_and_eval_from_the_command_line(dataset, tmp_path, capsys):
    out = tmp_path / "cli.pt"
    assert cli.main(["pretrain", "--task", "peg_in_hole_easy", "--demos", str(dataset),
                     "--out", str(out), "--iterations", "3", "--chunk-size", "4",
                     "--hidden-dim", "32", "--quiet"]) == 0
    assert out.is_file() and "wrote" in capsys.readouterr().out
    assert cli.main(["eval", "--task", "peg_in_hole_easy", "--policy", f"base:{out}",
                     "--episodes", "1", "--json", "--quiet"]) == 0
    assert json.loads(capsys.readouterr().out)["episodes"] == 1
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["pretrain", "--task", "peg_in_hole_hard", "--demos", str(dataset),
                  "--out", str(out), "--quiet"])
    assert exit_info.value.code == 2
    assert "demonstrations of 'peg_in_hole_easy'" in capsys.readouterr().err


class _Stop(Exception):
    pass


def _stop_after(count: int):
    def progress(iteration: int, loss: float) -> None:
        if iteration + 1 == count:
            raise _Stop  # as a kill would, right after the state of `count` was saved
    return progress


def test_a_stopped_pretraining_resumes_to_the_weights_of_one_that_ran_through(dataset,
                                                                               tmp_path):
    data, metadata = demos.load_dataset(dataset)
    config = dataclasses.replace(TINY, iterations=12)
    through = base_policy.pretrain(data, metadata, config)
    state = tmp_path / "state.pt"
    # stopped after iteration 9: the last state saved is the one of iteration 8
    with pytest.raises(_Stop):
        base_policy.pretrain(data, metadata, config, state_file=state, save_every=4,
                             progress=_stop_after(9))
    assert torch.load(state, weights_only=True)["iteration"] == 8
    seen = []
    resumed = base_policy.pretrain(data, metadata, config, state_file=state, save_every=4,
                                   progress=lambda iteration, loss: seen.append(iteration))
    assert seen == list(range(8, 12))  # only what was left ran
    assert through["state_dict"].keys() == resumed["state_dict"].keys()
    for name, tensor in through["state_dict"].items():
        assert torch.equal(tensor, resumed["state_dict"][name]), name
    # another pretraining's state is refused, not continued
    with pytest.raises(ValueError, match="state of another pretraining"):
        base_policy.pretrain(data, metadata, dataclasses.replace(config, seed=1),
                             state_file=state, save_every=4)


def test_a_stopped_cli_pretraining_continues_and_its_state_goes(dataset, tmp_path, capsys,
                                                                monkeypatch):
    out = tmp_path / "act.pt"
    argv = ["pretrain", "--task", "peg_in_hole_easy", "--demos", str(dataset), "--out",
            str(out), "--iterations", "300", "--chunk-size", "4", "--hidden-dim", "32",
            "--quiet"]
    pretrain = base_policy.pretrain
    monkeypatch.setattr(base_policy, "pretrain", lambda *a, **k: pretrain(
        *a, **{**k, "progress": _stop_after(260)}))
    with pytest.raises(_Stop):
        cli.main(argv)
    state = tmp_path / "act.pt.pretrain-state"
    assert torch.load(state, weights_only=True)["iteration"] == 250 and not out.exists()
    monkeypatch.setattr(base_policy, "pretrain", pretrain)
    assert cli.main(argv) == 0
    assert out.is_file() and not state.exists()


def test_act_config_validates_itself():
    with pytest.raises(ValueError, match="divisible by nheads"):
        ACTConfig(hidden_dim=30, nheads=8)


def test_frozen_act_is_a_base_policy_for_the_residual_transform(checkpoint):
    from torchrl.envs.utils import check_env_specs

    from reshil.tasks import make_env
    from reshil.transforms import ResidualActionTransform

    env = make_env("peg_in_hole_easy", seed=0)
    policy = FrozenACTPolicy(checkpoint)
    env.append_transform(ResidualActionTransform(policy))
    check_env_specs(env)
    rollout = env.rollout(5, policy=lambda td: td.set("action", torch.zeros(6)))
    assert torch.equal(rollout["next", "action_executed"],
                       rollout["action_base"].clamp(-1.0, 1.0))


def test_the_act_table_rebuilds_from_the_cells_result_files(tmp_path):
    """``benchmarks/base_policy.py --tables-only``: the table from committed result.json
    files alone, per seed, with "not run" where a seed has no cell."""
    import json

    from conftest import load_benchmark

    benchmark = load_benchmark("base_policy")
    for seed, (rate, cycle) in enumerate([(0.12, 9.0), (0.22, None)]):
        cell = tmp_path / "vent_insertion" / f"20demos-seed{seed}-pixels84-abc"
        cell.mkdir(parents=True)
        (cell / "result.json").write_text(json.dumps({
            "success_rate": rate, "mean_cycle_time_s": cycle,
            "observation": {"obs": "pixels", "image_size": 84, "encoder": "abc"}}))
    text = benchmark.table_from_cells(tmp_path, ["vent_insertion", "cable_2cam"], [0, 1, 2],
                                      [20, 100], "pixels", 84)
    assert "encoder abc" in text
    assert "| ACT (20 demos) | 17 (s0 12, s1 22; paper 44); 9.00 s | not run |" in text
    assert "| ACT (100 demos) | not run | not run |" in text


def test_a_stopped_act_row_cell_continues_and_records_that_it_did(dataset, tmp_path,
                                                                  monkeypatch):
    """``benchmarks/base_policy.py``'s cells: a pretraining stopped after a save continues
    from it when the grid asks for the cell again; the state goes with the checkpoint, and
    the cell's result says it resumed."""
    from conftest import load_benchmark

    benchmark = load_benchmark("base_policy")
    pretrain = base_policy.pretrain

    def tiny(stop_at=None):
        def progress(iteration, loss):
            if iteration + 1 == stop_at:
                raise _Stop
        return lambda data, metadata, config, **kwargs: pretrain(
            data, metadata, dataclasses.replace(TINY, iterations=6, seed=config.seed),
            **{**kwargs, "save_every": 2, "progress": progress})

    monkeypatch.setattr(base_policy, "pretrain", tiny(stop_at=5))
    with pytest.raises(_Stop):
        benchmark.run_one("peg_in_hole_easy", 2, 0, tmp_path, iterations=6, episodes=2)
    (cell,) = (tmp_path / "peg_in_hole_easy").iterdir()
    state = cell / "pretrain-state.pt"
    assert torch.load(state, weights_only=True)["iteration"] == 4
    assert not (cell / "act.pt").exists()
    monkeypatch.setattr(base_policy, "pretrain", tiny())
    result = benchmark.run_one("peg_in_hole_easy", 2, 0, tmp_path, iterations=6, episodes=2)
    assert result["pretrain_resumed"] is True and result["episodes"] == 2
    assert (cell / "act.pt").is_file() and not state.exists()
    assert json.loads((cell / "result.json").read_text()) == json.loads(json.dumps(result))
