"""reshil: human-in-the-loop residual reinforcement learning on TorchRL."""

from __future__ import annotations

from reshil import gym_registration

__version__ = "0.1.0"

gym_registration.register()
