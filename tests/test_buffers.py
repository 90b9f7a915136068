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
