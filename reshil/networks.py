"""MLP builders for the residual actor and the critics."""

from __future__ import annotations

from typing import Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP, ValueOperator

from reshil import keys


class ResidualMLP(nn.Module):
    """``a_res = scale * tanh(MLP([o, a_base]))``.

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
                 zero_init: bool = True) -> None:
        super().__init__()
        if scale <= 0:
            raise ValueError(f"scale must be positive, got {scale}")
        self.mlp = MLP(in_features=observation_dim + action_dim, out_features=action_dim,
                       num_cells=list(hidden), activation_class=nn.ReLU)
        self.scale = scale
        if zero_init:
            output_layer = self.mlp[-1]
            nn.init.zeros_(output_layer.weight)
            nn.init.zeros_(output_layer.bias)

    def forward(self, observation: torch.Tensor, action_base: torch.Tensor) -> torch.Tensor:
        return self.scale * torch.tanh(self.mlp(observation, action_base))


def make_residual_actor(observation_dim: int, action_dim: int, *,
                        hidden: Sequence[int] = (256, 256), scale: float = 1.0,
                        zero_init: bool = True) -> TensorDictModule:
    """The residual actor pi_theta(o, a_base): reads ``observation`` and ``action_base``,
    writes ``action_residual``.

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
                    zero_init=zero_init),
        in_keys=[keys.OBSERVATION, keys.ACTION_BASE], out_keys=[keys.ACTION_RESIDUAL])


def make_critic(observation_dim: int, action_dim: int, *,
                hidden: Sequence[int] = (256, 256), layer_norm: bool = False
                ) -> ValueOperator:
    """Q(o, a) on the executed ``action``: writes ``state_action_value``.

    ``layer_norm`` adds LayerNorm after each hidden layer (RLPD-style critics, HIL-SERL).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> critic = make_critic(4, 2, layer_norm=True)
        >>> td = TensorDict(observation=torch.randn(3, 4), action=torch.randn(3, 2),
        ...                 batch_size=[3])
        >>> critic(td)["state_action_value"].shape
        torch.Size([3, 1])
    """
    mlp = MLP(in_features=observation_dim + action_dim, out_features=1,
              num_cells=list(hidden), activation_class=nn.ReLU,
              norm_class=nn.LayerNorm if layer_norm else None,
              norm_kwargs=[{"normalized_shape": width} for width in hidden]
              if layer_norm else None)
    return ValueOperator(mlp, in_keys=[keys.OBSERVATION, keys.ACTION])
