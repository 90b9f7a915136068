"""reshil: human-in-the-loop residual reinforcement learning on TorchRL."""

from __future__ import annotations

import importlib.metadata
import platform

from reshil import gym_registration

__version__ = "0.1.0"

# The libraries whose numerics a dataset, a base policy or a run depends on: the same seed
# and code can give a different ACT base when one of them changes version.
NUMERIC_LIBRARIES = ("torch", "torchrl", "tensordict", "mujoco", "dm_control", "numpy")


def library_versions() -> dict[str, str]:
    """Python, reshil and ``NUMERIC_LIBRARIES`` versions, recorded beside every dataset,
    checkpoint and run so that a result that moves between machines can be traced."""
    versions = {"python": platform.python_version(), "reshil": __version__}
    for name in NUMERIC_LIBRARIES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


gym_registration.register()
