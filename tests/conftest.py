from __future__ import annotations

import importlib.util
import pathlib
import sys

import numpy as np
import pytest

import reshil_envs
from reshil_envs.peg_in_hole import PegInHoleConfig

from reshil import base_policy, demos
from reshil.base_policy import ACTConfig

PEG_TASKS = ("peg_in_hole_easy", "peg_in_hole_hard")
CABLE_TASKS = ("cable_2cam", "cable_3cam")
TASKS = (*PEG_TASKS, "vent_insertion", *CABLE_TASKS)  # every registered task
BENCHMARKS = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"


def load_benchmark(name: str):
    """``benchmarks/NAME.py`` as a module: the benchmarks are scripts, not a package."""
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # a dataclass looks its module up while it is defined
    spec.loader.exec_module(module)
    return module


TINY_ACT = ACTConfig(chunk_size=4, hidden_dim=32, nheads=4, num_encoder_layers=1,
                     num_decoder_layers=1, latent_dim=8, iterations=5, batch_size=16)


@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    """key=value overrides for a run of 60 transitions, evaluated every 30, on a tiny ACT."""
    cache = tmp_path_factory.mktemp("cache")
    dataset = cache / "peg_in_hole_easy" / "2demos-seed0" / "demos"
    demos.collect("peg_in_hole_easy", episodes=2, seed=0, out=dataset)
    data, metadata = demos.load_dataset(dataset)
    path = base_policy.save_checkpoint(cache / "tiny_act.pt",
                                       base_policy.pretrain(data, metadata, TINY_ACT))
    return [f"base.checkpoint={path}", "base.n_demos=2", f"base.cache={cache}",
            "budget_transitions_override=60", f"evaluation.every_minutes={30 / 420}",
            "evaluation.episodes=2", "learner.learning_starts=16", "networks.hidden_sizes=32,32",
            "replay.batch_size=16", "learner.utd_ratio=1",
            "evaluation.videos=0"]  # tests/test_video.py films a run's end


TINY_IMAGE = 32  # px: pixel tests render and encode small images


@pytest.fixture(scope="session")
def tiny_encoder(tmp_path_factory):
    """A seeded, untrained ResNet-10 written as a weights file (pixel tests check the
    plumbing, not what the features are worth)."""
    import torch

    from reshil.encoder import ResNetEncoder, save_encoder

    torch.manual_seed(0)
    return save_encoder(tmp_path_factory.mktemp("encoder") / "encoder.pt",
                        ResNetEncoder().freeze())


@pytest.fixture(scope="session")
def tiny_pixels(tmp_path_factory, tiny, tiny_encoder):
    """``tiny``'s overrides for a pixel run (32 px, ``tiny_encoder``), with a tiny ACT
    base pretrained on 2 pixel demonstrations of peg_in_hole_easy."""
    from reshil.encoder import load_encoder
    from reshil_recipes.common import cache_cell

    cache = tmp_path_factory.mktemp("pixel-cache")
    encoder = load_encoder(tiny_encoder)
    facts = demos.observation_facts("pixels", TINY_IMAGE, encoder.fingerprint())
    dataset = cache_cell(cache, "peg_in_hole_easy", 2, 0, facts) / "demos"
    demos.collect("peg_in_hole_easy", episodes=2, seed=0, out=dataset, image_size=TINY_IMAGE,
                  encoder=encoder)
    data, metadata = demos.load_dataset(dataset)
    path = base_policy.save_checkpoint(cache / "tiny_act.pt",
                                       base_policy.pretrain(data, metadata, TINY_ACT))
    kept = [item for item in tiny if not item.startswith(("base.checkpoint=", "base.cache="))]
    return [*kept, f"base.checkpoint={path}", f"base.cache={cache}", "obs=pixels",
            f"image_size={TINY_IMAGE}", f"encoder.weights={tiny_encoder}"]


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
