"""The residual and intervention transforms, on TorchRL envs that are not ours."""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import Compose, GymEnv, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from reshil.networks import make_residual_actor
from reshil.transforms import InterventionTransform, ResidualActionTransform


def _base(scale=-0.5):
    return TensorDictModule(lambda o: scale * o[..., :1], in_keys=["observation"],
                            out_keys=["action_base"])


def test_specs_hold_with_both_transforms_on_a_gymnasium_env():
    env = TransformedEnv(GymEnv("Pendulum-v1"), Compose(
        InterventionTransform([lambda observation, proposed: None]),
        ResidualActionTransform(_base())))
    check_env_specs(env)


def test_executed_action_is_always_in_bounds_and_finite():
    """Property: random base and residual actions, huge and NaN ones included."""
    env = TransformedEnv(GymEnv("Pendulum-v1"), ResidualActionTransform(_base(scale=3.0)))
    transform = env.transform
    generator = torch.Generator().manual_seed(0)
    td = env.reset()
    nan_rows = 0
    for _ in range(300):
        residual = torch.randn(1, generator=generator) * 10
        if torch.rand(1, generator=generator) < 0.1:
            residual = torch.tensor([float("nan")])
            nan_rows += 1
        td["action"] = residual
        out = env.step(td)
        executed = out["next", "action_executed"]
        assert torch.isfinite(executed).all()
        assert (executed >= -2.0).all() and (executed <= 2.0).all()
        if torch.isnan(residual).any():
            assert out["next", "residual_nan"].item()
            assert torch.equal(executed, td["action_base"].clamp(-2.0, 2.0))
        td = env.step_mdp(out) if not out["next", "done"].any() else env.reset()
    assert transform.nan_residuals == nan_rows > 0


def test_zero_initialised_residual_executes_the_base_action_exactly():
    env = TransformedEnv(GymEnv("Pendulum-v1"), ResidualActionTransform(_base(scale=0.3)))
    actor = make_residual_actor(3, 1)
    td = env.reset()
    for _ in range(20):
        td = actor(td)
        assert torch.equal(td["action_residual"], torch.zeros(1))
        td["action"] = td["action_residual"]
        out = env.step(td)
        assert torch.equal(out["next", "action_executed"], td["action_base"])
        td = env.step_mdp(out)


class _PerEnvCounter(torch.nn.Module):
    """Stateful base policy: a_base = steps since the last reset of *that* sub-env."""

    def __init__(self, envs):
        super().__init__()
        self.steps = torch.zeros(envs)

    def reset(self, mask=None):
        self.steps[mask if mask is not None else slice(None)] = 0

    def forward(self, env_index):
        out = self.steps[env_index].unsqueeze(-1).clone()
        self.steps[env_index] += 1
        return out


def test_base_policy_state_resets_only_for_the_sub_envs_being_reset():
    counter = _PerEnvCounter(2)
    base = TensorDictModule(counter, in_keys=["env_index"], out_keys=["action_base"])
    base.reset = counter.reset
    horizons = [3, 5]
    env = TransformedEnv(
        SerialEnv(2, [lambda h=h: TransformedEnv(GymEnv("Pendulum-v1"), StepCounter(h))
                      for h in horizons]),
        ResidualActionTransform(base, low=-2.0, high=2.0))
    td = env.reset()
    seen = [td["action_base"].reshape(-1).tolist()]
    for _ in range(7):
        td["action"] = torch.zeros(2, 1)
        _, td = env.step_and_maybe_reset(td)
        seen.append(td["action_base"].reshape(-1).tolist())
    # env 0 resets after 3 steps, env 1 after 5; each counts from 0 again only then
    assert [row[0] for row in seen] == [0, 1, 2, 0, 1, 2, 0, 1]
    assert [row[1] for row in seen] == [0, 1, 2, 3, 4, 0, 1, 2]


def test_intervention_replaces_the_action_and_is_reported():
    def operator(observation, proposed):
        return torch.tensor([1.5]) if observation["observation"][0] > 0 else None

    env = TransformedEnv(GymEnv("Pendulum-v1"), Compose(
        InterventionTransform([operator]), ResidualActionTransform(_base())))
    env.set_seed(0)
    td = env.reset()
    for _ in range(30):
        td["action"] = torch.full((1,), 0.25)
        out = env.step(td)
        human = out["next", "intervention"].item()
        expected = torch.tensor([1.5]) if human else (td["action_base"] + 0.25).clamp(-2, 2)
        torch.testing.assert_close(out["next", "action_executed"], expected)
        assert human == (td["observation"][0] > 0).item()
        # the residual target a_human - a_base is reconstructible from what is stored
        if human:
            torch.testing.assert_close(out["next", "action_human"] - td["action_base"],
                                       1.5 - td["action_base"])
        td = env.step_mdp(out)


def test_a_non_finite_base_action_is_refused_not_executed():
    import pytest

    env = TransformedEnv(GymEnv("Pendulum-v1"), ResidualActionTransform(TensorDictModule(
        lambda o: o[..., :1] * float("nan"), in_keys=["observation"], out_keys=["action_base"])))
    td = env.reset()
    td["action"] = torch.zeros(1)
    with pytest.raises(ValueError, match="non-finite action_base"):
        env.step(td)
