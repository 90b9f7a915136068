"""n-step returns: hand numbers, episode and stream ends, and streaming == the pure
function whatever the batch cuts."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from reshil import keys
from reshil.nstep import NStepStream, n_step_transitions


def _stream(dones: list[bool]) -> TensorDict:
    n = len(dones)
    reward = torch.arange(1.0, n + 1).unsqueeze(-1)
    return TensorDict({
        "observation": torch.arange(float(n)).unsqueeze(-1),
        "next": TensorDict({"observation": torch.arange(1.0, n + 1).unsqueeze(-1),
                            "reward": reward, "reward_shaped": -reward,
                            "done": torch.tensor(dones).unsqueeze(-1),
                            "terminated": torch.tensor(dones).unsqueeze(-1)}, [n])}, [n])


def test_three_step_returns_equal_a_hand_computation():
    # rewards 1..6, the episode ends at row 3 (index), then rows 4-5 run on.
    rows = _stream([False, False, False, True, False, False])
    out, complete = n_step_transitions(rows, 3, 0.5)
    g = 0.5
    assert out["next", "reward"].reshape(-1).tolist() == pytest.approx([
        1 + g * 2 + g * g * 3, 2 + g * 3 + g * g * 4, 3 + g * 4, 4, 5 + g * 6, 6])
    assert out["next", "reward_shaped"].reshape(-1).tolist() == pytest.approx(
        [-r for r in out["next", "reward"].reshape(-1).tolist()])
    assert out[keys.STEPS_TO_NEXT_OBS].reshape(-1).tolist() == [3, 3, 2, 1, 2, 1]
    assert out["next", "observation"].reshape(-1).tolist() == [3, 4, 4, 4, 6, 6]
    assert out["next", "done"].reshape(-1).tolist() == [False, True, True, True, False, False]
    assert out["observation"].reshape(-1).tolist() == [0, 1, 2, 3, 4, 5]
    assert complete.tolist() == [True, True, True, True, False, False]


def test_one_step_is_the_identity():
    rows = _stream([False, True, False, False, True])
    out, complete = n_step_transitions(rows, 1, 0.9)
    assert torch.equal(out["next", "reward"], rows["next", "reward"])
    assert torch.equal(out["next", "observation"], rows["next", "observation"])
    assert out[keys.STEPS_TO_NEXT_OBS].reshape(-1).tolist() == [1] * 5 and bool(complete.all())


@pytest.mark.parametrize("cut", [1, 4, 7])
def test_streaming_matches_the_pure_function_for_any_batch_cut(cut):
    generator = torch.Generator().manual_seed(cut)
    dones = (torch.rand(200, generator=generator) < 0.08).tolist()
    rows = _stream(dones)
    expected, _ = n_step_transitions(rows, 3, 0.97)
    stream, released = NStepStream(3, 0.97), []
    for start in range(0, 200, cut):
        released.append(stream(rows[start:start + cut]))
        held = stream.pending()
        assert held is None or held.shape[0] <= 2
    released.append(stream.flush())
    got = torch.cat([td for td in released if td is not None and td.shape[0]])
    assert got.shape[0] == 200  # nothing lost or duplicated
    assert (got == expected).all()


def test_pending_puts_an_earlier_stages_rows_after_the_held_ones():
    rows = _stream([False] * 6)
    stream = NStepStream(3, 0.5)
    stream(rows[:4])  # releases rows 0-1, holds 2-3
    pending = stream.pending(rows[4:])
    assert pending["observation"].reshape(-1).tolist() == [2, 3, 4, 5]
    assert pending[keys.STEPS_TO_NEXT_OBS].reshape(-1).tolist() == [3, 3, 2, 1]


@pytest.mark.parametrize("cut", [1, 5, 13])
def test_the_transform_in_a_torchrl_buffer_matches_the_pure_function(cut):
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    from reshil.nstep import NStepTransform

    generator = torch.Generator().manual_seed(cut)
    rows = _stream((torch.rand(120, generator=generator) < 0.1).tolist())
    expected, _ = n_step_transitions(rows, 3, 0.97)
    n_step = NStepTransform(3, 0.97)
    buffer = ReplayBuffer(storage=LazyTensorStorage(200), transform=n_step)
    for start in range(0, 120, cut):
        buffer.extend(rows[start:start + cut])
        if start == 60:  # its state round-trips through a TorchRL buffer's state_dict
            copy = ReplayBuffer(storage=LazyTensorStorage(200), transform=NStepTransform(3, 0.97))
            copy.load_state_dict(buffer.state_dict())
            buffer, n_step = copy, copy.transform[0]
    buffer.extend(n_step.flush())
    assert len(buffer) == 120 and (buffer[:] == expected).all()


def test_torchrls_multistep_transform_differs_only_in_the_terminal_flags():
    """Why reshil has its own n-step transform: on the rows it releases, TorchRL's
    MultiStepTransform gives the same rewards, next observations and step counts, but
    keeps row t's done flags while its next observation is t + m - 1's, so a window that
    reaches a termination would bootstrap from the terminal observation."""
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.envs import MultiStepTransform

    generator = torch.Generator().manual_seed(0)
    rows = _stream((torch.rand(60, generator=generator) < 0.12).tolist())
    ours, _ = n_step_transitions(rows, 3, 0.9, reward_keys=[("next", "reward")])
    buffer = ReplayBuffer(storage=LazyTensorStorage(100),
                          transform=MultiStepTransform(3, 0.9))
    for start in range(0, 60, 7):
        buffer.extend(rows[start:start + 7])
    theirs = buffer[:]
    released = len(theirs)
    assert released == 60 - 3  # it never releases its last n rows
    ours = ours[:released]
    torch.testing.assert_close(theirs["next", "reward"], ours["next", "reward"])
    assert torch.equal(theirs["next", "observation"], ours["next", "observation"])
    assert torch.equal(theirs[keys.STEPS_TO_NEXT_OBS].reshape(-1),
                       ours[keys.STEPS_TO_NEXT_OBS].reshape(-1))
    # the rows whose window ends at a termination further on
    ends_later = (ours["next", "terminated"] & ~rows[:released]["next", "terminated"]).reshape(-1)
    assert ends_later.sum() >= 2
    assert not theirs["next", "terminated"].reshape(-1)[ends_later].any()
    assert ours["next", "terminated"].reshape(-1)[ends_later].all()
    differs = theirs["next", "terminated"] != ours["next", "terminated"]
    assert torch.equal(differs.reshape(-1), ends_later)
