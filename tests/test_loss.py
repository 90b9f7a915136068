"""TD3BCResidualLoss against hand computations and stock TD3."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import Compose, GymEnv, TransformedEnv
from torchrl.objectives import SoftUpdate, TD3Loss, ValueEstimators

from reshil.loss import TD3BCResidualLoss, bc_errors, residual_penalties
from reshil.networks import ResidualMLP, make_critic, make_residual_actor
from reshil.storing import format_transitions
from reshil.transforms import InterventionTransform, ResidualActionTransform

OBS, ACT, N = 3, 2, 6


def _batch(seed=0, human_rows=(1, 4)):
    g = torch.Generator().manual_seed(seed)
    intervention = torch.zeros(N, 1, dtype=torch.bool)
    intervention[list(human_rows)] = True
    return TensorDict({
        "observation": torch.randn(N, OBS, generator=g),
        "action_base": torch.rand(N, ACT, generator=g) - 0.5,
        "action": torch.rand(N, ACT, generator=g) * 2 - 1,
        "action_human": torch.rand(N, ACT, generator=g) * 2 - 1,
        "intervention": intervention,
        "next": TensorDict({
            "observation": torch.randn(N, OBS, generator=g),
            "action_base": torch.rand(N, ACT, generator=g) - 0.5,
            "reward_shaped": torch.randn(N, 1, generator=g),
            "done": torch.tensor([[False], [True], [False], [False], [True], [False]]),
            "terminated": torch.tensor([[False], [True], [False], [False], [False], [False]]),
        }, batch_size=[N]),
    }, batch_size=[N])


def _loss(layer_norm: bool = False, **kwargs):
    torch.manual_seed(0)
    actor = make_residual_actor(OBS, ACT, hidden=(16,), zero_init=False)
    critic = make_critic(OBS, ACT, hidden=(16,), layer_norm=layer_norm)
    return TD3BCResidualLoss.res_hil(actor, critic, bounds=(-1.0, 1.0), **kwargs)


def _q(loss, params, observation, action):
    with params.to_module(loss.qvalue_network):
        td = loss.qvalue_network(TensorDict(observation=observation, action=action,
                                            batch_size=observation.shape[:1]))
    return td["state_action_value"].squeeze(-1)


def test_critic_target_and_loss_match_a_hand_computation():
    loss = _loss()
    with torch.no_grad():  # make target and online networks differ
        for p in loss.target_qvalue_network_params.values(True, True):
            p.add_(0.05)
        for p in loss.target_actor_network_params.values(True, True):
            p.add_(0.05)
    batch = _batch()
    torch.manual_seed(123)
    value, metadata = loss.value_loss(batch)

    torch.manual_seed(123)
    noise = (torch.randn_like(batch["action"]) * 0.2).clamp(-0.5, 0.5)
    nxt = batch["next"]
    with torch.no_grad():
        with loss.target_actor_network_params.to_module(loss.actor_network):
            target_residual = loss.actor_network(nxt.select("observation", "action_base")
                                                 .clone())["action_residual"]
        next_action = (nxt["action_base"] + target_residual + noise).clamp(-1.0, 1.0)
        next_q = torch.stack([_q(loss, loss.target_qvalue_network_params[i],
                                 nxt["observation"], next_action) for i in range(2)]).min(0)[0]
        target = (nxt["reward_shaped"].squeeze(-1)
                  + 0.97 * (1 - nxt["terminated"].float().squeeze(-1)) * next_q)
        predicted = [_q(loss, loss.qvalue_network_params[i], batch["observation"],
                        batch["action"]) for i in range(2)]
        expected = sum(((q - target) ** 2).mean() for q in predicted)
    torch.testing.assert_close(metadata["target_value"], target, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(value, expected, rtol=1e-6, atol=1e-6)


def test_actor_loss_matches_a_hand_computation_and_spares_the_critics():
    loss = _loss(lambda_res=0.005, lambda_bc=0.4)
    batch = _batch()
    actor_loss, metadata = loss.actor_loss(batch)
    with torch.no_grad(), loss.actor_network_params.to_module(loss.actor_network):
        residual = loss.actor_network(batch.select("observation", "action_base").clone()
                                      )["action_residual"]
    q1 = _q(loss, loss.qvalue_network_params[0], batch["observation"],
            batch["action_base"] + residual)
    human = batch["intervention"].squeeze(-1)
    bc = ((residual - (batch["action_human"] - batch["action_base"])) ** 2).sum(-1)[human].mean()
    expected = -q1.mean() + 0.005 * (residual ** 2).sum(-1).mean() + 0.4 * bc
    torch.testing.assert_close(actor_loss, expected.detach(), rtol=1e-6, atol=1e-6)
    actor_loss.backward()
    assert all(p.grad is None or not p.grad.any()
               for p in loss.qvalue_network_params.values(True, True))
    assert any(p.grad is not None and p.grad.any()
               for p in loss.actor_network_params.values(True, True))


def test_bc_and_residual_terms_on_hand_numbers():
    residual = torch.tensor([[1.0, 0.0], [0.0, 1.0], [2.0, 2.0]])
    target = torch.tensor([[0.0, 0.0], [5.0, 5.0], [1.0, 1.0]])
    mask = torch.tensor([[True], [False], [True]])
    assert bc_errors(residual, target).tolist() == [1.0, 41.0, 2.0]
    assert residual_penalties(residual).tolist() == [1.0, 1.0, 8.0]
    loss = _loss()
    rows = TensorDict(action_human=target, intervention=mask, batch_size=[3])  # no base: 0
    assert loss._bc_term(rows, residual, None).item() == 1.5  # (1 + 2) / 2
    weights = torch.tensor([2.0, 1.0, 0.5])
    # TorchRL's weighted masked mean: weighted by the masked rows' weights
    assert loss._bc_term(rows, residual, weights).item() == pytest.approx(
        (2 * 1 + 0.5 * 2) / (2 + 0.5))
    rows["intervention"] = torch.zeros(3, 1, dtype=torch.bool)
    assert loss._bc_term(rows, residual, None).item() == 0.0
    assert loss._bc_term(rows.exclude("action_human"), residual, None).item() == 0.0


def test_bc_term_reads_only_human_rows():
    loss = _loss()
    batch = _batch()
    changed = batch.clone()
    robot = ~batch["intervention"].squeeze(-1)
    changed["action_human"][robot] = 99.0  # non-human rows: must not matter
    assert loss.actor_loss(batch)[1]["loss_actor_bc"] == loss.actor_loss(changed)[1]["loss_actor_bc"]
    none = _batch(human_rows=())
    assert loss.actor_loss(none)[1]["loss_actor_bc"].item() == 0.0


def test_zero_initialised_actor_adds_nothing():
    torch.manual_seed(0)
    loss = TD3BCResidualLoss(make_residual_actor(OBS, ACT), make_critic(OBS, ACT),
                             bounds=(-1.0, 1.0))
    _, metadata = loss.actor_loss(_batch())
    assert metadata["loss_actor_residual"].item() == 0.0


def test_stock_td3_is_reproduced_without_base_action_and_extra_terms():
    torch.manual_seed(0)
    mlp, critic = ResidualMLP(OBS, ACT, hidden=(16,), zero_init=False), make_critic(OBS, ACT)
    residual_actor = TensorDictModule(copy.deepcopy(mlp), in_keys=["observation", "action_base"],
                                      out_keys=["action_residual"])
    stock_actor = TensorDictModule(copy.deepcopy(mlp), in_keys=["observation", "action_base"],
                                   out_keys=["action"])
    torch.manual_seed(1)
    ours = TD3BCResidualLoss.res_hil(residual_actor, copy.deepcopy(critic), bounds=(-1.0, 1.0),
                             lambda_res=0.0, lambda_bc=0.0)
    torch.manual_seed(1)
    stock = TD3Loss(stock_actor, copy.deepcopy(critic), bounds=(-1.0, 1.0), loss_function="l2")
    stock.make_value_estimator(ValueEstimators.TD0, gamma=0.97)
    batch = _batch()
    batch["action_base"].zero_()
    batch["next", "action_base"].zero_()
    batch["next", "reward"] = batch["next", "reward_shaped"]
    for name in ("value_loss", "actor_loss"):
        torch.manual_seed(5)
        mine = getattr(ours, name)(batch)[0]
        torch.manual_seed(5)
        theirs = getattr(stock, name)(batch)[0]
        torch.testing.assert_close(mine, theirs, rtol=1e-6, atol=1e-6)


def test_no_gradient_reaches_the_base_policy():
    base_net = torch.nn.Linear(3, 1)
    base = TensorDictModule(base_net, in_keys=["observation"], out_keys=["action_base"])
    env = TransformedEnv(GymEnv("Pendulum-v1"), Compose(
        InterventionTransform([lambda observation, proposed: None]),
        ResidualActionTransform(base)))
    actor = make_residual_actor(3, 1)
    rollout = env.rollout(8, policy=lambda td: actor(td).set("action", td["action_residual"]))
    batch = format_transitions(rollout)
    batch["next", "reward_shaped"] = batch["next", "reward"]
    loss = TD3BCResidualLoss(actor, make_critic(3, 1), bounds=(-2.0, 2.0))
    total = loss(batch)
    (total["loss_actor"] + total["loss_qvalue"]).backward()
    assert base_net.weight.grad is None and base_net.bias.grad is None


def test_keys_are_configurable():
    actor = TensorDictModule(ResidualMLP(OBS, ACT), in_keys=["observation", "a_b"],
                             out_keys=["a_r"])
    loss = TD3BCResidualLoss(actor, make_critic(OBS, ACT), bounds=(-1.0, 1.0))
    loss.set_keys(action_base="a_b", action_residual="a_r", bc_mask="human", reward="r")
    batch = _batch()
    batch.rename_key_("action_base", "a_b")
    batch["next"].rename_key_("action_base", "a_b")
    batch["next"].rename_key_("reward_shaped", "r")
    batch.rename_key_("intervention", "human")
    out = loss(batch)
    assert torch.isfinite(out["loss_actor"]) and torch.isfinite(out["loss_qvalue"])


def test_soft_update_moves_the_targets():
    loss = _loss()
    updater = SoftUpdate(loss, tau=0.005)
    before = loss.target_qvalue_network_params.clone()
    with torch.no_grad():
        for p in loss.qvalue_network_params.values(True, True):
            p.add_(1.0)
    updater.step()
    moved = [(after - old).abs().max().item() for after, old in zip(
        loss.target_qvalue_network_params.values(True, True), before.values(True, True))]
    assert max(moved) == pytest.approx(0.005, rel=1e-3)  # tau * (online - target) = 0.005


@pytest.mark.parametrize("field, value", [("lambda_res", -1.0), ("gamma", 1.5)])
def test_loss_rejects_bad_weights(field, value):
    with pytest.raises(ValueError, match=field):
        _loss(**{field: value})


@pytest.mark.parametrize("layer_norm", [False, True])
@pytest.mark.parametrize("batch_dims", [(N,), (2, 3)])
def test_the_critics_run_as_one_batched_module_with_vmaps_results(batch_dims, layer_norm):
    """reshil's critics, with LayerNorm or without, run as one batched forward
    (``forward_ensemble``) instead of TorchRL's vmapped calls: the same losses, and
    gradients within float32 rounding of the vmapped ones."""
    from torchrl.objectives.utils import _vmap_func

    from reshil.loss import _EnsembleCritics

    batch = _batch().reshape(*batch_dims)
    ours = _loss(layer_norm=layer_norm)
    if layer_norm:  # LayerNorm's affine map away from its (1, 0) start, so it counts
        with torch.no_grad():
            for name, p in ours.qvalue_network_params.items(True, True):
                if any(f"mlp.{i}." in ".".join(name) for i in (1, 4)):
                    p.add_(torch.randn_like(p) * 0.3)
    assert isinstance(ours._vmap_qvalue_network00, _EnsembleCritics)
    vmapped = copy.deepcopy(ours)
    vmapped._vmap_qvalue_network00 = _vmap_func(vmapped.qvalue_network,
                                                randomness=vmapped.vmap_randomness)
    results = []
    for loss in (ours, vmapped):
        torch.manual_seed(1)  # the target policy noise
        value, _ = loss.value_loss(batch)
        actor, _ = loss.actor_loss(batch)
        (value + actor).backward()
        grads = [p.grad.clone() for p in (*loss.qvalue_network_params.values(True, True),
                                          *loss.actor_network_params.values(True, True))
                 if p.grad is not None]
        results.append((value.detach(), actor.detach(), grads))
    (value, actor, grads), (value_v, actor_v, grads_v) = results
    torch.testing.assert_close(value, value_v, rtol=1e-6, atol=0)
    torch.testing.assert_close(actor, actor_v, rtol=1e-6, atol=0)
    assert len(grads) == len(grads_v) > 0
    for grad, grad_v in zip(grads, grads_v):
        torch.testing.assert_close(grad, grad_v, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("layer_norm", [False, True])
def test_sac_critics_run_as_one_batched_module_with_vmaps_results(layer_norm):
    """The SAC loss (HIL-SERL's) runs reshil's critics the same way: its critic, actor and
    temperature losses and their gradients match TorchRL's vmapped call."""
    from torchrl.objectives.utils import _vmap_func

    from reshil.loss import SACLossNoEntropyBackup, _EnsembleCritics
    from reshil.networks import make_gaussian_actor

    torch.manual_seed(0)
    ours = SACLossNoEntropyBackup(make_gaussian_actor(OBS, ACT, action_key="action"),
                                  make_critic(OBS, ACT, hidden=(16,), layer_norm=layer_norm),
                                  alpha_init=0.5, target_entropy=-1.0)
    assert isinstance(ours._vmap_qnetworkN0, _EnsembleCritics)
    with torch.no_grad():  # the critics apart, and each away from its initial values
        for p in ours.qvalue_network_params.values(True, True):
            p.add_(torch.randn_like(p) * 0.3)
    vmapped = copy.deepcopy(ours)
    vmapped._vmap_qnetworkN0 = _vmap_func(vmapped.qvalue_network, (None, 0),
                                          randomness=vmapped.vmap_randomness)
    batch = _batch()
    batch["next", "reward"] = batch["next", "reward_shaped"]  # SAC's reward key
    results = []
    for loss in (ours, vmapped):
        torch.manual_seed(1)  # the actions the actor samples
        value, _ = loss.qvalue_v2_loss(batch.clone())
        actor, metadata = loss.actor_loss(batch.clone())
        alpha = loss.alpha_loss(metadata["log_prob"]).mean()
        (value + actor + alpha).backward()
        grads = [p.grad.clone() for p in (*loss.qvalue_network_params.values(True, True),
                                          *loss.actor_network_params.values(True, True))
                 if p.grad is not None]
        results.append((value.detach(), actor.detach(), alpha.detach(), grads))
    for ours_value, theirs in zip(results[0][:3], results[1][:3]):
        torch.testing.assert_close(ours_value, theirs, rtol=1e-6, atol=0)
    assert len(results[0][3]) == len(results[1][3]) > 0
    for grad, grad_v in zip(results[0][3], results[1][3]):
        torch.testing.assert_close(grad, grad_v, rtol=1e-5, atol=1e-7)


def test_a_wide_critic_layer_gives_each_critics_values_and_gradients():
    """A first layer of ``WIDE_LAYER_INPUTS`` or more inputs (a pixel observation) runs as
    (W x^T)^T: the values and gradients are those of each critic run alone."""
    from reshil.networks import WIDE_LAYER_INPUTS

    torch.manual_seed(0)
    wide = WIDE_LAYER_INPUTS + 88
    critic = make_critic(wide, ACT, hidden=(16,), layer_norm=True)
    assert critic.module.mlp[0].in_features >= WIDE_LAYER_INPUTS
    members = [copy.deepcopy(critic) for _ in range(2)]
    with torch.no_grad():
        for member in members:
            for p in member.parameters():
                p.add_(torch.randn_like(p) * 0.3)
    stacked = torch.stack([TensorDict.from_module(m).detach() for m in members]) \
        .apply(lambda t: t.clone().requires_grad_())
    observation, action = torch.randn(2, 5, wide), torch.rand(2, 5, ACT) * 2 - 1
    together = critic.module.forward_ensemble(stacked.get("module"), observation, action)
    together.square().sum().backward()
    for index, member in enumerate(members):
        alone = member.module(observation[index], action[index])
        torch.testing.assert_close(together[index], alone, rtol=1e-5, atol=1e-6)
        alone.square().sum().backward()
        for name, p in member.named_parameters():
            if p.requires_grad:
                grad = stacked.get(tuple(name.split("."))).grad[index]
                torch.testing.assert_close(grad, p.grad, rtol=1e-4, atol=1e-6)
