"""ACT alone (the paper's "ACT (20 demos)" and "ACT (100 demos)" rows): the frozen base
policy, evaluated on the training schedule with nothing trained, so its level can be drawn
beside the online methods.

    reshil train act task=peg_in_hole_easy seed=0            # ACT-20
    reshil train act_100 task=peg_in_hole_easy seed=0        # ACT-100

The base is the one ``res_hil`` (ACT-20) and ``resfit`` (ACT-100) start from: the same
cached cell for the same task, seed and ``base.n_demos``.
"""

from __future__ import annotations

# What `reshil train RECIPE --help` and `--print-config` read (DEFAULTS, PRESETS) imports
# nothing heavy: torch and TorchRL are imported where the recipe builds (~4 s of imports).
import functools
from typing import TYPE_CHECKING

from reshil.config import TrainConfig

if TYPE_CHECKING:
    from reshil.train import Setup

DEFAULTS: dict = {"operator": "none"}
PRESETS: dict[str, dict] = {"act_100": {"base.n_demos": 100}}


def build(config: TrainConfig, *, progress: bool = True) -> Setup:
    from reshil import base_policy, keys, tasks
    from reshil.networks import make_residual_actor
    from reshil.train import Setup

    from .common import encoder_files, evaluation_env, frozen_base, resolve_base

    base_path, dataset = resolve_base(config, progress=progress)
    base = base_policy.load_checkpoint(base_path)
    eval_env = evaluation_env(config, functools.partial(frozen_base, base))
    observation_dim = eval_env.observation_spec[keys.OBSERVATION].shape[-1]
    # A zero residual: the evaluation executes a_base exactly.
    actor = make_residual_actor(observation_dim, eval_env.action_spec.shape[-1], hidden=(1,),
                                zero_init=True)
    return Setup(
        env=eval_env, policy=actor, actor=actor, eval_env=eval_env,
        eval_configs=tasks.evaluation_configs(eval_env, config.evaluation.episodes,
                                              config.evaluation.seed),
        set_configs=lambda configs: tasks.set_next_configs(eval_env, configs),
        learner=None, buffers=None, random_states={},
        base_files={**encoder_files(config), "checkpoint": base_path, "demos": dataset},
        policy_file={"task": config.task, "base_checkpoint": str(base_path.resolve()),
                     "base_demonstrations": int(base["demonstrations"])})


__all__ = ["DEFAULTS", "PRESETS", "build"]


if __name__ == "__main__":
    from .common import run_as_script

    run_as_script("act")
