"""Gymnasium ids for the simulated tasks, registered when ``reshil`` is imported.

Registration names the entry point as a string, so importing ``reshil`` loads neither the
simulator nor TorchRL; ``gymnasium.make`` imports ``reshil.tasks`` on first use.

    >>> import gymnasium, reshil
    >>> env = gymnasium.make("reshil/PegInHoleEasy-v0")
"""

from __future__ import annotations

import gymnasium

# gymnasium id -> reshil_envs task name (tests check this matches reshil_envs.task_names()).
GYM_IDS = {
    "reshil/PegInHoleEasy-v0": "peg_in_hole_easy",
    "reshil/PegInHoleHard-v0": "peg_in_hole_hard",
    "reshil/VentInsertion-v0": "vent_insertion",
    "reshil/Cable2Cam-v0": "cable_2cam",
    "reshil/Cable3Cam-v0": "cable_3cam",
}


def register() -> None:
    for gym_id, task in GYM_IDS.items():
        if gym_id not in gymnasium.registry:
            # make_vec's default: a vector env that checks every action before stepping
            gymnasium.register(id=gym_id, entry_point="reshil.tasks:GymnasiumEnv",
                               vector_entry_point="reshil.tasks:GymnasiumVectorEnv",
                               kwargs={"task": task}, max_episode_steps=None,
                               disable_env_checker=False)
