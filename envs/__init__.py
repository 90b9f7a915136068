"""reshil_envs: dm_control composer UR5 insertion tasks, scripted experts and a simulated
operator. Framework-free: imports mujoco, dm_control and numpy only.

    >>> import reshil_envs
    >>> env = reshil_envs.load("peg_in_hole_easy", seed=0)
    >>> timestep = env.reset()
"""

from __future__ import annotations

import os

# Headless offscreen rendering; must be set before dm_control is imported (dm_control
# picks its GL backend on import, and without a display GLFW fails).
os.environ.setdefault("MUJOCO_GL", "egl")

from .base import Environment, FailureReason, InsertionTask  # noqa: E402
from .demonstrator import Demonstrator, DemonstratorSettings  # noqa: E402
from .evaluation import (EpisodeResult, demonstration_configs, evaluation_configs,  # noqa: E402
                         run_episode)
from .experts import make_expert  # noqa: E402
from .operator import OperatorSettings, SimulatedOperator  # noqa: E402
from .registry import load, task_names  # noqa: E402

__all__ = [
    "Demonstrator", "DemonstratorSettings", "Environment", "EpisodeResult",
    "demonstration_configs", "FailureReason", "InsertionTask", "OperatorSettings",
    "SimulatedOperator", "evaluation_configs", "load", "make_expert", "run_episode",
    "task_names",
]
