"""MLP builders for the residual actor and the critics."""

from __future__ import annotations

from typing import Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP, NormalParamExtractor, ProbabilisticActor, TanhNormal, \
    ValueOperator

from reshil import keys


class Normalise(nn.Module):
    """``(o - loc) / scale`` with fixed statistics (buffers: saved, moved, never trained).

    Raw observations mix metres, radians and newtons (the wrench reaches tens of N while
    positions move by millimetres); the demonstrations' statistics put every input on one
    scale, as the base policy's normalisation does."""

    def __init__(self, loc: torch.Tensor, scale: torch.Tensor) -> None:
        super().__init__()
        if (torch.as_tensor(scale) <= 0).any():
            raise ValueError("observation scale must be positive everywhere")
        self.register_buffer("loc", torch.as_tensor(loc, dtype=torch.float32).clone())
        self.register_buffer("scale", torch.as_tensor(scale, dtype=torch.float32).clone())

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return (observation - self.loc) / self.scale


def _normaliser(observation_dim: int, loc, scale) -> Normalise:
    if loc is None or scale is None:
        return Normalise(torch.zeros(observation_dim), torch.ones(observation_dim))
    return Normalise(loc, scale)


class ResidualMLP(nn.Module):
    """``a_res = scale * tanh(MLP([normalise(o), a_base]))``.

    With ``zero_init`` only the output layer (weights and bias) starts at zero, so before
    training ``a_res`` is exactly 0 and the executed action is exactly ``a_base``; the
    hidden layers keep their default initialisation so gradients flow from the first step.
    ``scale`` bounds the residual (a documented config value: the paper leaves it open).

    Example:
        >>> import torch
        >>> net = ResidualMLP(4, 2, hidden=(8,), scale=0.5, zero_init=False)
        >>> bool(net(torch.randn(10, 4), torch.randn(10, 2)).abs().max() <= 0.5)
        True
    """

    def __init__(self, observation_dim: int, action_dim: int, *,
                 hidden: Sequence[int] = (256, 256), scale: float = 1.0,
                 zero_init: bool = True, observation_loc: torch.Tensor | None = None,
                 observation_scale: torch.Tensor | None = None) -> None:
        super().__init__()
        if scale <= 0:
            raise ValueError(f"scale must be positive, got {scale}")
        self.normalise = _normaliser(observation_dim, observation_loc, observation_scale)
        self.mlp = MLP(in_features=observation_dim + action_dim, out_features=action_dim,
                       num_cells=list(hidden), activation_class=nn.ReLU)
        self.scale = scale
        if zero_init:
            output_layer = self.mlp[-1]
            nn.init.zeros_(output_layer.weight)
            nn.init.zeros_(output_layer.bias)

    def forward(self, observation: torch.Tensor, action_base: torch.Tensor) -> torch.Tensor:
        return self.scale * torch.tanh(self.mlp(self.normalise(observation), action_base))


# From this many inputs a batched critic layer computes (W x^T)^T instead of x W^T: a
# pixel critic's first layer (1,054 inputs). On the 256-wide layers it does not pay.
# Measured with benchmarks/update_speed.py --critic-layer-norm --wide-layer-inputs N
# (docs/notes.md, "A pixel critic's wide first layer").
WIDE_LAYER_INPUTS = 512


class CriticMLP(nn.Module):
    """``Q(o, a) = MLP([normalise(o), a])``."""

    def __init__(self, observation_dim: int, action_dim: int, *, hidden: Sequence[int],
                 layer_norm: bool, observation_loc: torch.Tensor | None = None,
                 observation_scale: torch.Tensor | None = None,
                 activation: type[nn.Module] = nn.ReLU) -> None:
        super().__init__()
        self.normalise = _normaliser(observation_dim, observation_loc, observation_scale)
        self.mlp = MLP(in_features=observation_dim + action_dim, out_features=1,
                       num_cells=list(hidden), activation_class=activation,
                       norm_class=nn.LayerNorm if layer_norm else None,
                       norm_kwargs=[{"normalized_shape": width} for width in hidden]
                       if layer_norm else None)

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.normalise(observation), action)

    @property
    def supports_ensemble(self) -> bool:
        """Whether ``forward_ensemble`` can run it: Linear and LayerNorm layers and
        parameter-free activations."""
        return all(isinstance(layer, (nn.Linear, nn.LayerNorm))
                   or not any(True for _ in layer.parameters()) for layer in self.mlp)

    def forward_ensemble(self, params, observation: torch.Tensor,
                         action: torch.Tensor) -> torch.Tensor:
        """E critics at once: ``params`` holds each parameter and buffer of this module
        stacked over a leading dimension E (TorchRL's layout for a loss's critics), the
        inputs are ``[E, *batch, D]``; each layer is one batched matrix product for all E,
        the computation ``torch.vmap`` of ``forward`` does, without vmap's Python around
        it (``TD3BCResidualLoss`` uses it for its critics)."""
        ensemble, *batch, _ = observation.shape
        loc = params.get(("normalise", "loc")).unsqueeze(-2)
        scale = params.get(("normalise", "scale")).unsqueeze(-2)
        x = torch.cat([(observation.reshape(ensemble, -1, observation.shape[-1]) - loc) / scale,
                       action.reshape(ensemble, -1, action.shape[-1])], -1)
        for index, layer in enumerate(self.mlp):
            if isinstance(layer, nn.Linear):
                weight = params.get(("mlp", str(index), "weight"))
                bias = params.get(("mlp", str(index), "bias"))
                if layer.in_features >= WIDE_LAYER_INPUTS:
                    # (W x^T)^T: the weight's gradient comes out as [E, out, in], its own
                    # layout; x W^T's comes out transposed and is copied into it (2.4 ms an
                    # update for the 1,054-wide first layer of a pixel critic)
                    x = torch.baddbmm(bias.unsqueeze(-1), weight, x.transpose(-1, -2)) \
                        .transpose(-1, -2)
                else:
                    x = torch.baddbmm(bias.unsqueeze(-2), x, weight.transpose(-1, -2))
            elif isinstance(layer, nn.LayerNorm):
                # normalised once for all E, then each critic's own affine map
                x = nn.functional.layer_norm(x, layer.normalized_shape, eps=layer.eps)
                if layer.elementwise_affine:
                    x = x * params.get(("mlp", str(index), "weight")).unsqueeze(-2)
                    if layer.bias is not None:
                        x = x + params.get(("mlp", str(index), "bias")).unsqueeze(-2)
            else:
                x = layer(x)
        return x.reshape(ensemble, *batch, x.shape[-1])


def make_residual_actor(observation_dim: int, action_dim: int, *,
                        hidden: Sequence[int] = (256, 256), scale: float = 1.0,
                        zero_init: bool = True, observation_loc: torch.Tensor | None = None,
                        observation_scale: torch.Tensor | None = None,
                        observation_key=keys.OBSERVATION, base_key=keys.ACTION_BASE,
                        residual_key=keys.ACTION_RESIDUAL) -> TensorDictModule:
    """The residual actor pi_theta(o, a_base): reads ``observation`` and ``action_base``,
    writes ``action_residual`` (each key renamed by its argument).
    ``observation_loc/scale`` normalise the observation (identity when omitted).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> actor = make_residual_actor(4, 2)
        >>> td = TensorDict(observation=torch.randn(3, 4), action_base=torch.randn(3, 2),
        ...                 batch_size=[3])
        >>> actor(td)["action_residual"].abs().max().item()
        0.0
    """
    return TensorDictModule(
        ResidualMLP(observation_dim, action_dim, hidden=hidden, scale=scale,
                    zero_init=zero_init, observation_loc=observation_loc,
                    observation_scale=observation_scale),
        in_keys=[observation_key, base_key], out_keys=[residual_key])


def make_critic(observation_dim: int, action_dim: int, *,
                hidden: Sequence[int] = (256, 256), layer_norm: bool = False,
                observation_loc: torch.Tensor | None = None,
                observation_scale: torch.Tensor | None = None,
                activation: type[nn.Module] = nn.ReLU, observation_key=keys.OBSERVATION,
                action_key=keys.ACTION,
                value_key=keys.STATE_ACTION_VALUE) -> ValueOperator:
    """Q(o, a) on the executed ``action``: writes ``state_action_value`` (each key renamed
    by its argument).

    ``layer_norm`` adds LayerNorm after each hidden layer (RLPD-style critics, HIL-SERL);
    ``observation_loc/scale`` normalise the observation (identity when omitted).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> critic = make_critic(4, 2, layer_norm=True)
        >>> td = TensorDict(observation=torch.randn(3, 4), action=torch.randn(3, 2),
        ...                 batch_size=[3])
        >>> critic(td)["state_action_value"].shape
        torch.Size([3, 1])
    """
    return ValueOperator(
        CriticMLP(observation_dim, action_dim, hidden=hidden, layer_norm=layer_norm,
                  observation_loc=observation_loc, observation_scale=observation_scale,
                  activation=activation),
        in_keys=[observation_key, action_key], out_keys=[value_key])


def make_gaussian_actor(observation_dim: int, action_dim: int, *,
                        hidden: Sequence[int] = (256, 256),
                        activation: type[nn.Module] = nn.Tanh, layer_norm: bool = True,
                        observation_loc: torch.Tensor | None = None,
                        observation_scale: torch.Tensor | None = None,
                        action_key=keys.ACTION_RESIDUAL) -> ProbabilisticActor:
    """A tanh-squashed Gaussian policy on the observation alone (SAC's, for full-policy RL
    with no base): ``loc, scale = MLP(normalise(o))``, ``scale = exp(.)`` floored at 1e-5,
    action in [-1, 1], written to ``action_key``. The defaults are HIL-SERL's policy
    network (256x256, tanh, LayerNorm).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> actor = make_gaussian_actor(4, 2)
        >>> out = actor(TensorDict(observation=torch.randn(5, 4), batch_size=[5]))
        >>> bool(out["action_residual"].abs().max() <= 1)
        True
    """
    mlp = MLP(in_features=observation_dim, out_features=2 * action_dim, num_cells=list(hidden),
              activation_class=activation, norm_class=nn.LayerNorm if layer_norm else None,
              norm_kwargs=[{"normalized_shape": width} for width in hidden]
              if layer_norm else None)
    net = nn.Sequential(_normaliser(observation_dim, observation_loc, observation_scale), mlp,
                        NormalParamExtractor(scale_mapping="exp", scale_lb=1e-5))
    module = TensorDictModule(net, in_keys=[keys.OBSERVATION], out_keys=["loc", "scale"])
    return ProbabilisticActor(module, in_keys=["loc", "scale"], out_keys=[action_key],
                              distribution_class=TanhNormal,
                              distribution_kwargs={"low": -1.0, "high": 1.0})
