"""Paired replay buffers."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from reshil.buffers import PairedReplayBuffer, label_demonstrations


def _rows(n, *, human_every=0, start=0):
    ids = torch.arange(start, start + n).unsqueeze(-1)
    human = (ids % human_every == 0) if human_every else torch.zeros(n, 1, dtype=torch.bool)
    return TensorDict(row=ids, observation=torch.randn(n, 3), intervention=human,
                      batch_size=[n])


def test_every_batch_is_exactly_half_demo():
    buffers = PairedReplayBuffer(capacity=10_000)
    buffers.extend(_rows(500))
    buffers.extend_demos(_rows(100, start=10_000))
    for _ in range(1000):
        batch = buffers.sample(64)
        assert batch.shape == (64,)
        assert int(batch["is_demo"].sum()) == 32
        assert bool((batch["row"][batch["is_demo"].squeeze(-1)] >= 10_000).all())


def test_intervention_transitions_land_in_both_buffers():
    buffers = PairedReplayBuffer(capacity=100)
    buffers.extend(_rows(20, human_every=5))  # rows 0, 5, 10, 15 are human
    assert len(buffers.online) == 20
    assert sorted(buffers.demo[:]["row"].reshape(-1).tolist()) == [0, 5, 10, 15]


def test_dump_and_load_round_trip_then_keep_sampling(tmp_path):
    buffers = PairedReplayBuffer(capacity=100)
    buffers.extend(_rows(30, human_every=3))
    buffers.extend_demos(_rows(7, start=100))
    buffers.dumps(tmp_path / "buffers")
    restored = PairedReplayBuffer(capacity=100)
    restored.loads(tmp_path / "buffers")
    for name in ("online", "demo"):
        original, loaded = getattr(buffers, name)[:], getattr(restored, name)[:]
        assert (original == loaded).all()
    restored.extend(_rows(5, start=200))
    assert len(restored.online) == 35
    assert int(restored.sample(16)["is_demo"].sum()) == 8


def test_loading_a_missing_dump_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="online/buffer.json: missing"):
        PairedReplayBuffer().loads(tmp_path)


@pytest.mark.parametrize("fraction", [0.0, 1.0, -0.5])
def test_demo_fraction_must_be_a_proper_share(fraction):
    with pytest.raises(ValueError, match="demo_fraction"):
        PairedReplayBuffer(demo_fraction=fraction)


def test_batch_that_cannot_split_exactly_is_refused():
    buffers = PairedReplayBuffer()
    with pytest.raises(ValueError, match="whole number"):
        buffers.split(63)


def test_sampling_before_both_buffers_hold_data_is_refused():
    buffers = PairedReplayBuffer()
    buffers.extend(_rows(4))
    with pytest.raises(RuntimeError, match="demo has 0 rows"):
        buffers.sample(4)


class _CountingBase(torch.nn.Module):
    """A stateful base policy: a_base = steps since its last reset."""

    def __init__(self):
        super().__init__()
        self.steps = 0

    def reset(self, mask=None):
        self.steps = 0

    def forward(self, observation):
        out = torch.full((*observation.shape[:-1], 1), float(self.steps))
        self.steps += 1
        return out


def test_demonstrations_get_base_actions_in_episode_order():
    n = 5
    demos = TensorDict({
        "observation": torch.randn(n, 3), "action": torch.randn(n, 1),
        "next": TensorDict(observation=torch.randn(n, 3),
                           done=torch.tensor([[False], [False], [True], [False], [True]]),
                           batch_size=[n]),
    }, batch_size=[n])
    base = TensorDictModule(_CountingBase(), in_keys=["observation"], out_keys=["action_base"])
    base.reset = base.module.reset
    labelled = label_demonstrations(demos, base)
    assert labelled["action_base"].reshape(-1).tolist() == [0, 1, 2, 0, 1]  # reset per episode
    assert labelled["next", "action_base"].reshape(-1).tolist() == [1, 2, 3, 1, 2]
    assert bool(labelled["intervention"].all())
    assert torch.equal(labelled["action_human"], demos["action"])


def test_the_buffer_interface_a_torchrl_user_expects(tmp_path):
    from torchrl.data import LazyMemmapStorage

    rows = TensorDict(observation=torch.arange(20.0).unsqueeze(-1),
                      intervention=(torch.arange(20) % 4 == 0).unsqueeze(-1), batch_size=[20])
    folders = iter(tmp_path / f"storage-{i}" for i in range(2))  # one per buffer, on disk
    buffers = PairedReplayBuffer(
        8, storage=lambda size: LazyMemmapStorage(size, scratch_dir=next(folders)),
        transform=lambda batch: batch.set("seen", torch.ones(len(batch), 1)), batch_size=4)
    buffers.extend(rows)  # 20 rows into 8: the online buffer wraps around
    assert len(buffers.online) == 8 and len(buffers.demo) == 5 and len(buffers) == 13
    batch = buffers.sample()
    assert batch.shape == (4,) and batch["seen"].all() and int(batch["is_demo"].sum()) == 2

    copy = PairedReplayBuffer(8)
    copy.load_state_dict(buffers.state_dict())
    torch.save(buffers.state_dict(), tmp_path / "buffers.pt")
    reloaded = PairedReplayBuffer(8)
    reloaded.load_state_dict(torch.load(tmp_path / "buffers.pt", weights_only=True))
    for other in (copy, reloaded):
        for name in ("online", "demo"):
            assert (getattr(other, name)[:] == getattr(buffers, name)[:]).all()
            assert getattr(other, name).writer.state_dict() == \
                getattr(buffers, name).writer.state_dict()
    # the next write lands where it would have in the original
    more = TensorDict(observation=torch.full((1, 1), 99.0),
                      intervention=torch.zeros(1, 1, dtype=torch.bool), batch_size=[1])
    buffers.extend(more)
    copy.extend(more)
    assert (copy.online[:] == buffers.online[:]).all()

    buffers.dumps(tmp_path / "dump")
    loaded = PairedReplayBuffer(8)
    loaded.loads(tmp_path / "dump")
    assert (loaded.online[:] == buffers.online[:]).all()
    assert loaded.online.writer.state_dict() == buffers.online.writer.state_dict()


# ------------------------------------------- collected batches in, stored rows out

def _collected(n: int, seed: int) -> TensorDict:
    """A collection env's rows (the layout before ``StoredLayout``): the step's report
    under ``next``, the residual as ``action``; episodes of random length, operator
    segments of random length."""
    generator = torch.Generator().manual_seed(seed)
    done = torch.rand(n, 1, generator=generator) < 0.05
    human = torch.rand(n, 1, generator=generator) < 0.15
    human = human | torch.roll(human, 1, 0) | torch.roll(human, 2, 0)  # segments
    step = torch.arange(float(n)).unsqueeze(-1)

    def random(*shape):
        return torch.randn(n, *shape, generator=generator)

    return TensorDict({
        "observation": step.expand(n, 3).clone(), "action": random(6),
        "action_base": random(6),
        "next": TensorDict({
            "observation": (step + 1).expand(n, 3).clone(), "action_base": random(6),
            "reward": random(1), "done": done, "terminated": done & (random(1) > 0),
            "action_executed": random(6), "intervention": human,
            "action_human": random(6) * human}, [n])}, [n])


def _pipeline(n_step: int = 3):
    from reshil.nstep import NStepTransform
    from reshil.shaping import InterventionRewardTransform, ShapingConfig
    from reshil.storing import StoredLayout, on_extend

    return on_extend(StoredLayout(), InterventionRewardTransform(ShapingConfig()),
                     *([NStepTransform(n_step, 0.9)] if n_step > 1 else []))


def _by_hand(stream: TensorDict, n_step: int = 3) -> TensorDict:
    """The pure functions on the whole stream: layout, shaping, n-step."""
    from reshil.nstep import n_step_transitions
    from reshil.shaping import ShapingConfig, intervention_penalties
    from reshil.storing import STORED_KEYS, format_transitions

    rows = format_transitions(stream)
    penalties, _ = intervention_penalties(rows["intervention"], rows["next", "done"],
                                          ShapingConfig())
    rows["next", "reward_shaped"] = (rows["next", "reward"].double()
                                     - penalties.unsqueeze(-1)).float()
    rows = rows.select(*STORED_KEYS)
    return n_step_transitions(rows, n_step, 0.9)[0] if n_step > 1 else rows


@pytest.mark.parametrize("cut", [1, 10, 37])
@pytest.mark.parametrize("n_step", [1, 3])
def test_collected_batches_become_the_stored_rows_the_pure_functions_give(cut, n_step):
    stream = _collected(300, cut)
    buffers = PairedReplayBuffer(1000, transform=_pipeline(n_step))
    for start in range(0, 300, cut):
        buffers.extend(stream[start:start + cut])
    assert len(buffers.online) <= 300 and len(buffers.online) >= 300 - 3 - (n_step - 1)
    buffers.flush()
    expected = _by_hand(stream, n_step)
    assert len(buffers.online) == 300  # nothing lost or duplicated
    assert set(buffers.online[:].keys(True, True)) == set(expected.keys(True, True))
    torch.testing.assert_close(buffers.online[:].to_dict(), expected.to_dict(), rtol=0,
                               atol=1e-6)
    human = expected["intervention"].reshape(-1)
    assert (buffers.demo[:] == expected[human]).all()  # the human rows, in order


@pytest.mark.parametrize("how", ["dumps", "state_dict"])
def test_a_buffer_saved_mid_stream_continues_as_if_never_stopped(how, tmp_path):
    stream = _collected(200, 5)
    whole = PairedReplayBuffer(1000, transform=_pipeline())
    for start in range(0, 200, 9):
        whole.extend(stream[start:start + 9])
    whole.flush()

    first = PairedReplayBuffer(1000, transform=_pipeline())
    for start in range(0, 108, 9):
        first.extend(stream[start:start + 9])
    state = first.transform.state_dict()  # Compose order: n-step, shaping, layout
    n_step_held = state["transforms.0._extra_state"]["held"]
    shaping_held = state["transforms.1._extra_state"]["held"][0]
    assert n_step_held["size"] == 2 and shaping_held["size"] == 3  # held back right now
    second = PairedReplayBuffer(1000, transform=_pipeline())
    if how == "dumps":
        first.dumps(tmp_path / "dump")
        second.loads(tmp_path / "dump")
    else:
        torch.save(first.state_dict(), tmp_path / "buffers.pt")
        second.load_state_dict(torch.load(tmp_path / "buffers.pt", weights_only=True))
    for start in range(108, 200, 9):
        second.extend(stream[start:start + 9])
    second.flush()
    for name in ("online", "demo"):
        assert (getattr(second, name)[:] == getattr(whole, name)[:]).all()


def test_a_dump_loads_only_into_a_buffer_with_the_same_transforms(tmp_path):
    from reshil import files

    stream = _collected(50, 0)
    with_transforms = PairedReplayBuffer(100, transform=_pipeline())
    with_transforms.extend(stream)
    with_transforms.extend_demos(with_transforms.online[:4])
    with_transforms.dumps(tmp_path / "with")
    with pytest.raises(files.DataFileError, match="state of other transforms"):
        PairedReplayBuffer(100).loads(tmp_path / "with")
    with pytest.raises(files.DataFileError, match="state of other transforms"):
        PairedReplayBuffer(100, transform=_pipeline(n_step=1)).loads(tmp_path / "with")
    plain = PairedReplayBuffer(100)
    plain.extend(with_transforms.online[:])
    plain.dumps(tmp_path / "plain")
    with pytest.raises(files.DataFileError, match="transform.pt is missing"):
        PairedReplayBuffer(100, transform=_pipeline()).loads(tmp_path / "plain")


def test_flush_passes_each_stages_rows_through_the_stages_after_it():
    from reshil import storing

    stream = _collected(40, 2)
    pipeline = _pipeline()
    released = [pipeline.inv(stream[:20]), pipeline.inv(stream[20:])]
    rest = storing.flush(pipeline)
    # shaping held its last 3 rows; they went through the n-step stage, which then
    # released them with what it held itself
    got = torch.cat([part for part in (*released, rest) if part is not None])
    torch.testing.assert_close(got.to_dict(), _by_hand(stream).to_dict(), rtol=0, atol=1e-6)
    assert storing.flush(pipeline) is None  # nothing is held any more


def test_collected_rows_missing_a_stored_key_are_refused_by_name():
    from reshil.storing import StoredLayout

    stream = _collected(5, 0)
    del stream["next", "terminated"]
    with pytest.raises(KeyError, match="terminated"):
        PairedReplayBuffer(10, transform=StoredLayout()).extend(stream)


def test_a_transform_that_is_not_one_is_refused():
    with pytest.raises(TypeError, match="TorchRL Transform or a callable"):
        PairedReplayBuffer(10, transform=3)
