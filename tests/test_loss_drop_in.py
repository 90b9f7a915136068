"""TD3BCResidualLoss in place of TorchRL's TD3Loss: TorchRL's TD3 training pieces on
gymnasium's Pendulum, only the loss class changed, give the same networks."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import (LazyTensorStorage, ReplayBuffer, TensorDictPrioritizedReplayBuffer)
from torchrl.envs import GymEnv
from torchrl.modules import MLP, AdditiveGaussianModule, TanhModule, ValueOperator
from torchrl.objectives import SoftUpdate, TD3Loss

from reshil.loss import TD3BCResidualLoss


def _networks(env):
    """The actor and critic of TorchRL's TD3 example, small."""
    torch.manual_seed(0)
    spec = env.action_spec
    actor = TensorDictSequential(
        TensorDictModule(MLP(num_cells=[32, 32], out_features=1, activation_class=nn.ReLU),
                         in_keys=["observation"], out_keys=["param"]),
        TanhModule(in_keys=["param"], out_keys=["action"], spec=spec))
    critic = ValueOperator(MLP(num_cells=[32, 32], out_features=1, activation_class=nn.ReLU),
                           in_keys=["observation", "action"])
    td = env.reset()
    actor(td)
    critic(td)  # initialise the lazy layers
    return actor, critic


def _prioritized_buffers_work() -> bool:
    """TorchRL's prioritized sampler needs its C++ extension, built against one torch
    version; a torchrl wheel on another torch (this project's CPU torch 2.13.0) lacks it."""
    try:
        TensorDictPrioritizedReplayBuffer(alpha=0.7, beta=0.5, storage=LazyTensorStorage(4),
                                          batch_size=2).extend(
            TensorDict(x=torch.zeros(4, 1), batch_size=[4]))
    except RuntimeError:
        return False
    return True


def _train(loss_class, *, prioritized: bool | str, updates: int = 300):
    """``prioritized``: False, True (TorchRL's prioritized buffer), or "weights" (a plain
    buffer whose samples carry seeded ``priority_weight``s, as a prioritized one's do)."""
    env = GymEnv("Pendulum-v1")
    env.set_seed(0)
    actor, critic = _networks(env)
    actor, critic = copy.deepcopy(actor), copy.deepcopy(critic)
    torch.manual_seed(1)
    loss = loss_class(actor, critic, action_spec=env.action_spec)
    if loss_class is TD3BCResidualLoss:
        assert loss.lambda_res == 0.005  # the defaults are the paper's: set them to 0 here
        loss.lambda_res = loss.lambda_bc = 0.0
    exploration = TensorDictSequential(actor, AdditiveGaussianModule(
        env.action_spec, sigma_init=0.1, sigma_end=0.1, annealing_num_steps=1))
    collector = Collector(env, exploration, frames_per_batch=50, total_frames=updates * 2)
    storage = LazyTensorStorage(10_000)
    # the prioritized sampler draws from numpy's global generator unless given its own
    buffer = (TensorDictPrioritizedReplayBuffer(alpha=0.7, beta=0.5, storage=storage,
                                                priority_key="td_error", batch_size=32,
                                                generator=torch.Generator().manual_seed(2))
              if prioritized is True
              else ReplayBuffer(storage=storage, batch_size=32, prefetch=0))
    weights = torch.Generator().manual_seed(3)
    actor_opt = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=1e-3)
    critic_opt = torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=1e-3)
    target = SoftUpdate(loss, tau=0.05)
    done = 0
    for batch in collector:
        buffer.extend(batch.reshape(-1))
        for _ in range(25):
            sample = buffer.sample()
            if prioritized == "weights":
                sample["priority_weight"] = torch.rand(32, generator=weights) + 0.5
            terms = loss(sample)
            assert sample["td_error"].shape == (32,)  # what a prioritized buffer reads
            critic_opt.zero_grad()
            terms["loss_qvalue"].backward()
            critic_opt.step()
            if done % 2 == 0:
                terms = loss(sample)
                actor_opt.zero_grad()
                terms["loss_actor"].backward()
                actor_opt.step()
                target.step()
            if prioritized is True:
                buffer.update_tensordict_priority(sample)
            done += 1
        if done >= updates:
            break
    collector.shutdown()
    return ([p.detach().clone() for p in actor.parameters()],
            [p.detach().clone() for p in loss.qvalue_network_params.values(True, True)])


@pytest.mark.parametrize("prioritized", [
    False, "weights",
    pytest.param(True, marks=pytest.mark.skipif(
        not _prioritized_buffers_work(),
        reason="TorchRL's prioritized buffer needs its C++ extension, which this torchrl "
               "wheel lacks for this torch build"))])
def test_td3_bc_residual_loss_trains_as_td3_loss_in_torchrls_td3_pieces(prioritized):
    theirs = _train(TD3Loss, prioritized=prioritized)
    ours = _train(TD3BCResidualLoss, prioritized=prioritized)
    for mine, expected in zip(ours, theirs):
        assert len(mine) == len(expected)
        for a, b in zip(mine, expected):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    # and the networks did train
    first = _networks(GymEnv("Pendulum-v1"))[0]
    assert any(not torch.equal(a, b) for a, b in zip(ours[0], first.parameters()))


def test_forward_writes_td_error_and_honours_priority_weights():
    env = GymEnv("Pendulum-v1")
    actor, critic = _networks(env)
    loss = TD3BCResidualLoss(actor, critic, action_spec=env.action_spec, lambda_bc=1.0)
    torch.manual_seed(0)
    rows = env.rollout(8)
    rows["action_human"] = torch.rand(8, 1)
    rows["intervention"] = torch.tensor([True, False] * 4).unsqueeze(-1)
    torch.manual_seed(2)
    plain = loss.actor_loss(rows)[1]
    rows["priority_weight"] = torch.tensor([1.0, 0.0] * 4)
    torch.manual_seed(2)
    weighted = loss.actor_loss(rows)[1]
    for name in ("loss_actor_rl", "loss_actor_residual"):
        assert not torch.isclose(plain[name], weighted[name])
    loss(rows)
    assert rows["td_error"].shape == (8,)


def test_in_keys_list_everything_read_and_missing_keys_are_named():
    env = GymEnv("Pendulum-v1")
    actor, critic = _networks(env)
    loss = TD3BCResidualLoss(actor, critic, action_spec=env.action_spec)
    for key in ("action_human", "intervention", "action_base", ("next", "action_base"),
                "observation", "action", ("next", "reward")):
        assert key in loss.in_keys, key
    for key in ("loss_actor_bc", "loss_actor_residual", "loss_actor_rl", "loss_qvalue"):
        assert key in loss.out_keys
    rows = env.rollout(4)
    with pytest.raises(KeyError, match=r"needs 'observation'.*network reads it"):
        loss.actor_loss(rows.exclude("observation"))
    with pytest.raises(KeyError, match=r"\('next', 'reward'\).*set_keys\(reward="):
        loss.value_loss(rows.exclude(("next", "reward")))


def test_set_keys_renames_every_key_and_the_factories_take_theirs():
    from reshil.networks import make_critic, make_residual_actor

    actor = make_residual_actor(3, 1, observation_key="obs", base_key="a_b",
                                residual_key="a_r")
    critic = make_critic(3, 1, observation_key="obs", action_key="act")
    loss = TD3BCResidualLoss(actor, critic, bounds=(-2.0, 2.0))
    loss.set_keys(action_base="a_b", action_residual="a_r", action="act",
                  action_human="human", bc_mask="mask", reward="r")
    n = 5
    rows = TensorDict({"obs": torch.randn(n, 3), "a_b": torch.rand(n, 1), "act": torch.rand(n, 1),
                       "human": torch.rand(n, 1), "mask": torch.ones(n, 1, dtype=torch.bool),
                       "next": TensorDict({"obs": torch.randn(n, 3), "a_b": torch.rand(n, 1),
                                           "r": torch.randn(n, 1),
                                           "done": torch.zeros(n, 1, dtype=torch.bool),
                                           "terminated": torch.zeros(n, 1, dtype=torch.bool)},
                                          [n])}, [n])
    out = loss(rows)
    assert torch.isfinite(out["loss_actor"]) and out["loss_actor_bc"] > 0
