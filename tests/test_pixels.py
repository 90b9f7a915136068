"""Pixel observations: the wrist cameras rendered offscreen, with proprioception."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

import reshil  # noqa: F401  (registers the gymnasium ids)
import reshil_envs
from reshil.tasks import image_keys, make_env, observation_keys

from conftest import TASKS

PROPRIOCEPTION = {"tcp_pose": (6,), "wrench": (6,), "ur5/joint_pos": (6,),
                  "ur5/joint_vel": (6,)}


@pytest.mark.parametrize("task", TASKS)
def test_pixel_observations_are_images_and_proprioception(task):
    env = reshil_envs.load(task, seed=0, obs="pixels")
    timestep = env.reset()
    timestep = env.step(reshil_envs.make_expert(env)())
    cameras = env.task.cameras
    assert set(cameras) >= {"wrist_left", "wrist_right"}
    shapes = {key: value.shape for key, value in timestep.observation.items()}
    assert shapes == {**PROPRIOCEPTION, **{name: (84, 84, 3) for name in cameras}}
    for name, camera in cameras.items():
        image = timestep.observation[name]
        assert image.dtype == np.uint8
        assert image.std() > 10  # a scene, not a blank frame
        # the image is of the state after the step, not of an earlier substep
        fresh = env.physics.render(84, 84, camera_id=int(env.physics.bind(camera).element_id))
        np.testing.assert_array_equal(image, fresh)
    # the state features a perception system would give are not in the pixel observation
    assert not set(timestep.observation) & {"target_pos", "peg_tilt_estimate",
                                            "lid_grasp_estimate"}
    env.close()


def test_image_size_is_a_parameter():
    env = reshil_envs.load("peg_in_hole_easy", seed=0, obs="pixels", image_size=(32, 48))
    assert env.reset().observation["wrist_left"].shape == (32, 48, 3)
    env.close()


@pytest.mark.parametrize("kwargs, message", [
    ({"obs": "depth"}, "obs must be one of state, pixels"),
    ({"obs": "pixels", "image_size": 4}, "image_size"),
    ({"obs": "pixels", "image_size": (84, 84, 3)}, "image_size"),
])
def test_bad_observation_settings_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        reshil_envs.load("peg_in_hole_easy", **kwargs)


@pytest.mark.parametrize("task", TASKS)
def test_torchrl_pixel_env_specs_hold(task):
    env = make_env(task, seed=0, obs="pixels", image_size=32)
    check_env_specs(env)
    rollout = env.rollout(3)
    assert rollout["observation"].shape == (3, 24)  # proprioception only
    assert rollout["wrist_left"].dtype == torch.uint8
    assert rollout["next", "wrist_right"].shape == (3, 32, 32, 3)
    raw = reshil_envs.load(task, obs="pixels")
    assert observation_keys(raw) == ["tcp_pose", "wrench", "ur5/joint_pos", "ur5/joint_vel"]
    assert image_keys(raw) == list(raw.task.cameras)


def test_same_seed_pixel_rollouts_are_bitwise_identical():
    def rollout(seed):
        env = make_env("vent_insertion", seed=seed, obs="pixels", image_size=32)
        torch.manual_seed(0)
        return env.rollout(6, break_when_any_done=False)

    first, second = rollout(2), rollout(2)
    for key in ("wrist_left", "wrist_right", "observation"):
        assert torch.equal(first["next", key], second["next", key])
    assert not torch.equal(first["next", "wrist_left"], rollout(3)["next", "wrist_left"])


def test_gymnasium_pixel_observations_are_a_dict():
    env = gymnasium.make("reshil/VentInsertion-v0", obs="pixels", image_size=32)
    observation, _ = env.reset(seed=0)
    assert set(observation) == {"observation", "wrist_left", "wrist_right"}
    assert env.observation_space.contains(observation)
    observation, *_ = env.step(env.action_space.sample())
    assert env.observation_space.contains(observation)
    env.close()
