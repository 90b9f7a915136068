"""Intervention-aware reward shaping: hand-computed arrays and exact streaming."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import Compose, MultiStepTransform

from reshil.shaping import (InterventionRewardShaper, InterventionRewardTransform,
                            ShapingConfig, intervention_penalties)
from reshil.storing import format_transitions

PAPER = ShapingConfig(lambda_int=0.05, rho=0.6, penalised_steps=3, penalised_onsets=2)


def _flags(length, ones):
    flags = torch.zeros(length, dtype=torch.bool)
    flags[list(ones)] = True
    return flags


def _penalties(intervention, done=(), length=None):
    length = length or len(intervention)
    human = intervention if isinstance(intervention, torch.Tensor) else _flags(length, intervention)
    return intervention_penalties(human, _flags(length, done), PAPER)[0]


def test_onset_penalises_the_three_steps_before_it():
    penalties = _penalties(range(10, 14), length=20)
    expected = torch.zeros(20, dtype=torch.float64)
    expected[[9, 8, 7]] = torch.tensor([0.05, 0.03, 0.018], dtype=torch.float64)
    torch.testing.assert_close(penalties, expected, rtol=0, atol=1e-15)


def test_only_the_first_k_onsets_of_an_episode_are_penalised():
    penalties = _penalties([5, 10, 15], length=20)  # three one-step segments
    assert penalties[2:5].sum() > 0 and penalties[7:10].sum() > 0
    assert penalties[12:15].sum() == 0  # the third onset with K = 2


def test_the_cap_counts_per_episode():
    penalties = _penalties([5, 10, 18], done=[15], length=25)
    assert penalties[15].item() == 0.0  # 15 is the previous episode's last step
    assert penalties[16:18].tolist() == pytest.approx([0.03, 0.05])  # new episode: counted


def test_an_onset_right_after_a_segment_penalises_only_the_step_between():
    penalties = _penalties([5, 6, 8], length=12)  # segment 5-6, step 7 autonomous, onset 8
    assert penalties[7].item() == pytest.approx(0.05)
    assert penalties[:5].tolist() == pytest.approx([0, 0, 0.018, 0.03, 0.05])  # first onset
    assert penalties[5:7].tolist() == [0.0, 0.0]  # human steps are never penalised


def test_an_onset_at_the_start_of_an_episode_does_not_reach_the_previous_one():
    at_first_step = _penalties([5], done=[4], length=10)
    assert at_first_step.sum() == 0
    at_second_step = _penalties([6], done=[4], length=10)
    assert at_second_step.tolist() == pytest.approx([0, 0, 0, 0, 0, 0.05, 0, 0, 0, 0])


def _stream(length, seed):
    generator = torch.Generator().manual_seed(seed)
    human = torch.zeros(length, dtype=torch.bool)
    t = 0
    while t < length:
        t += int(torch.randint(1, 9, (1,), generator=generator))
        human[t:t + int(torch.randint(1, 5, (1,), generator=generator))] = True
        t += 4
    done = torch.rand(length, generator=generator) < 0.04
    reward = torch.randn(length, generator=generator)
    return TensorDict({
        "step_id": torch.arange(length).unsqueeze(-1),
        "intervention": human.unsqueeze(-1),
        "next": TensorDict(reward=reward.unsqueeze(-1), done=done.unsqueeze(-1),
                           batch_size=[length]),
    }, batch_size=[length])


def _reference(stream):
    penalties, _ = intervention_penalties(stream["intervention"], stream["next", "done"], PAPER)
    return stream["next", "reward"].squeeze(-1).double() - penalties


def _chunks(stream_per_env, batch):
    length = stream_per_env[0].shape[0]
    for start in range(0, length, batch):
        chunk = torch.stack([s[start:start + batch] for s in stream_per_env])
        yield chunk if len(stream_per_env) > 1 else chunk[0]


def _shape_in_batches(stream_per_env, batch):
    shaper = InterventionRewardShaper(PAPER)
    out = [shaper(chunk) for chunk in _chunks(stream_per_env, batch)]
    out.append(shaper.flush())
    return torch.cat([o for o in out if o is not None])


def _shape_in_a_torchrl_buffer(stream_per_env, batch):
    """The same stream through a plain TorchRL ReplayBuffer with the shaping transform."""
    shaping = InterventionRewardTransform(PAPER)
    buffer = ReplayBuffer(storage=LazyTensorStorage(10_000), transform=shaping)
    for chunk in _chunks(stream_per_env, batch):
        buffer.extend(chunk)
    if (rest := shaping.flush()) is not None:
        buffer.extend(rest)
    return buffer[:]


@pytest.mark.parametrize("shape", [_shape_in_batches, _shape_in_a_torchrl_buffer])
@pytest.mark.parametrize("batch", [1, 7, 64])
@pytest.mark.parametrize("envs", [1, 2])
def test_streaming_is_exact_for_any_batch_cut_and_several_envs(shape, batch, envs):
    streams = [_stream(400, seed) for seed in range(envs)]
    for stream, env in zip(streams, range(envs)):
        stream.set("env", torch.full((400, 1), env))
    shaped = shape(streams, batch)
    assert shaped.shape[0] == 400 * envs  # nothing lost, nothing duplicated
    for env, stream in enumerate(streams):
        rows = shaped[shaped["env"].squeeze(-1) == env]
        order = rows["step_id"].squeeze(-1).argsort()
        got = rows["next", "reward_shaped"].squeeze(-1)[order].double()
        torch.testing.assert_close(got, _reference(stream).float().double(), rtol=0, atol=1e-6)


@pytest.mark.parametrize("batch", [1, 5, 64])
def test_multistep_transform_composed_after_the_shaping(batch):
    """TorchRL's MultiStepTransform on the shaped reward: streamed through the composed
    transforms it gives what it gives on the whole shaped stream at once."""
    stream = _stream(300, 3)
    stream["next", "terminated"] = stream["next", "done"].clone()
    stream["observation"] = torch.arange(300.0).unsqueeze(-1)
    stream["next", "observation"] = stream["observation"] + 1
    shaping = InterventionRewardTransform(PAPER)
    multistep = dict(n_steps=3, gamma=0.97, reward_keys=["reward_shaped"])
    buffer = ReplayBuffer(storage=LazyTensorStorage(1000), transform=Compose(
        MultiStepTransform(**multistep), shaping))  # inverse order: shaping, then n-step
    for chunk in _chunks([stream], batch):
        buffer.extend(chunk)
    whole = stream.clone()
    whole["next", "reward_shaped"] = _reference(stream).float().unsqueeze(-1)
    expected = ReplayBuffer(storage=LazyTensorStorage(1000),
                            transform=MultiStepTransform(**multistep))
    expected.extend(whole)
    got, want = buffer[:], expected[:]
    # the shaping holds back its last rows until flushed, the n-step its last n: compare
    # what both released
    rows = min(len(got), len(want))
    assert rows >= 300 - 3 - PAPER.penalised_steps
    for key in (("next", "reward_shaped"), ("next", "observation"), "steps_to_next_obs"):
        torch.testing.assert_close(got[:rows][key], want[:rows][key], rtol=0, atol=1e-6)


def test_shaping_holds_back_at_most_i_transitions_per_env():
    shaper = InterventionRewardShaper(PAPER)
    ready = shaper(torch.stack([_stream(50, 0), _stream(50, 1)]))
    assert ready.shape[0] >= 2 * (50 - PAPER.penalised_steps)


def test_format_transitions_moves_the_step_report_to_the_root():
    batch = TensorDict({
        "action": torch.full((2, 1), 0.1),
        "action_executed": torch.zeros(2, 1),  # stale copy of the previous step's report
        "next": TensorDict(action_executed=torch.full((2, 1), 0.7),
                           intervention=torch.tensor([[True], [False]]),
                           action_human=torch.tensor([[0.7], [0.0]]), batch_size=[2]),
    }, batch_size=[2])
    out = format_transitions(batch)
    torch.testing.assert_close(out["action"], torch.full((2, 1), 0.7))
    torch.testing.assert_close(out["action_residual"], torch.full((2, 1), 0.1))
    assert out["intervention"].tolist() == [[True], [False]]
    assert "action_executed" not in out.keys() and "action_executed" not in out["next"].keys()


@pytest.mark.parametrize("field, value", [("rho", 0.0), ("lambda_int", -1.0),
                                          ("penalised_steps", -1)])
def test_shaping_config_validates_itself(field, value):
    with pytest.raises(ValueError, match=field):
        ShapingConfig(**{field: value})
