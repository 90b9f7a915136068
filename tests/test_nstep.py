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
