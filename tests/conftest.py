from __future__ import annotations

import numpy as np
import pytest

import reshil_envs
from reshil_envs.peg_in_hole import PegInHoleConfig

PEG_TASKS = ("peg_in_hole_easy", "peg_in_hole_hard")


@pytest.fixture(scope="module", params=PEG_TASKS)
def peg_env(request):
    env = reshil_envs.load(request.param, seed=0)
    yield env
    env.close()


def aligned_config(tcp_offset=(0.0, 0.0, 0.09)) -> PegInHoleConfig:
    """A peg held straight, the TCP at ``tcp_offset`` from the hole entrance, no noise."""
    return PegInHoleConfig(peg_tilt_rad=0.0, gripper_rotvec=(0.0, 0.0, 0.0),
                           tcp_offset=tuple(tcp_offset), target_error=(0.0, 0.0, 0.0),
                           tilt_estimate_error_rad=0.0)


def reset_to(env, config):
    env.task.set_next_initial_config(config)
    return env.reset()


def contact_force(env) -> float:
    return float(np.linalg.norm(env.task.wrench[:3]))
