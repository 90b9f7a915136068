"""Evaluating a policy the way training does: the residual actor without exploration noise
and without the operator, on a recipe's fixed evaluation configurations, one episode after
another or a batch side by side; and a finished run's final policy in its own recipe's
evaluation env (``evaluate_run``)."""

from __future__ import annotations

import pathlib
from typing import TYPE_CHECKING, Callable

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from reshil import files, keys
from reshil.config import CONTROL_HZ, TrainConfig
from reshil.run_folder import POLICY_FORMAT, RunFolder

if TYPE_CHECKING:
    from reshil.train import Setup


def evaluate_actor(setup: Setup, *, residual: bool = True) -> dict:
    """Success rate, mean cycle time (successes, s at 7 Hz) and mean |a_res| of the actor
    without exploration noise and without the operator, on ``setup.eval_configs``; and the
    success rate under the task's looser criterion where the evaluation env writes one
    (``setup.lenient_success_key``; None elsewhere). ``residual=False`` evaluates the base
    policy alone (a zero residual).

    A batched ``eval_env`` (``evaluation.batch`` > 1) runs the configurations in waves of its
    batch size, one per sub-env, stepping only the sub-envs whose episode is still going
    (TorchRL's partial steps); an unbatched one runs them one after another."""
    episodes = _batched_episodes if setup.eval_env.batch_size else _episodes
    act = _evaluation_policy(setup, residual=residual)
    successes, lenient, cycle_steps, residual_sum, residual_count = 0, 0, [], 0.0, 0
    lenient_known = False
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for success, lenient_success, steps, abs_residual_sum, residual_entries in \
                episodes(setup, act):
            if success:
                successes += 1
                cycle_steps.append(steps)
            if lenient_success is not None:
                lenient_known = True
                lenient += lenient_success
            residual_sum += abs_residual_sum
            residual_count += residual_entries
    known = setup.success_key is not None
    return {"success_rate": successes / len(setup.eval_configs) if known else None,
            "success_rate_lenient": (lenient / len(setup.eval_configs) if lenient_known
                                     else None),
            "mean_cycle_time_s": (float(np.mean(cycle_steps)) / CONTROL_HZ
                                  if cycle_steps else None),
            "mean_abs_residual": residual_sum / max(residual_count, 1)}


def _evaluation_policy(setup: Setup, *, residual: bool = True) -> Callable:
    """The actor as the evaluation env's policy: its residual is the env's ``action``
    (zeroed with ``residual=False``)."""

    def act(td: TensorDictBase) -> TensorDictBase:
        out = setup.actor(td.to(setup.device)).to("cpu")
        if not residual:
            out.set(keys.ACTION_RESIDUAL, torch.zeros_like(out.get(keys.ACTION_RESIDUAL)))
        out.set(keys.ACTION, out.get(keys.ACTION_RESIDUAL))
        return out

    return act


def _flag(td: TensorDictBase, key) -> torch.Tensor | None:
    """A success flag of ``td`` (None for no key, or where the env writes none)."""
    return None if key is None else td.get(key, None)


def _episodes(setup: Setup, act: Callable):
    """(success, lenient success or None, steps, sum of |a_res|, entries of a_res) of each
    evaluation episode, one after another."""
    for config in setup.eval_configs:
        setup.set_configs([config])
        rollout = setup.eval_env.rollout(max_steps=100_000, policy=act, auto_reset=True,
                                         break_when_any_done=True)
        residuals = rollout.get(keys.ACTION_RESIDUAL)
        success = setup.success_key is not None and bool(rollout[-1][setup.success_key])
        lenient = _flag(rollout[-1], setup.lenient_success_key)
        yield (success, None if lenient is None else bool(lenient), rollout.shape[0],
               float(residuals.abs().sum()), residuals.numel())


def _batched_episodes(setup: Setup, act: Callable, max_steps: int = 100_000):
    """(success, lenient success or None, steps, sum of |a_res|, entries of a_res) of each
    evaluation episode, a wave of episodes side by side: one per sub-env, a finished one no
    longer stepped (its ``_step`` is False)."""
    env = setup.eval_env
    size = env.batch_size[0]
    configs = setup.eval_configs
    for start in range(0, len(configs), size):
        wave = configs[start:start + size]
        setup.set_configs(wave)
        active = torch.arange(size) < len(wave)  # a short last wave leaves sub-envs idle
        steps = torch.zeros(size, dtype=torch.long)
        success = torch.zeros(size, dtype=torch.bool)
        lenient, lenient_known = torch.zeros(size, dtype=torch.bool), False
        abs_residual = torch.zeros(size, dtype=torch.float64)
        td = env.reset()
        for _ in range(max_steps):
            td = act(td)
            td.set("_step", active.clone())
            td = env.step(td)
            abs_residual += torch.where(  # summed per step, as the rollout's sum does
                active, td.get(keys.ACTION_RESIDUAL).abs().sum(-1).double(), 0.0)
            steps += active.long()
            done = td.get(("next", keys.DONE)).reshape(-1) & active
            if setup.success_key is not None:
                success |= td.get(setup.success_key).reshape(-1) & done
            flag = _flag(td, setup.lenient_success_key)
            if flag is not None:
                lenient_known = True
                lenient |= flag.reshape(-1) & done
            active &= ~done
            if not active.any():
                break
            td = step_mdp(td)
        else:
            raise RuntimeError(f"evaluation episodes still running after {max_steps} steps")
        width = td.get(keys.ACTION_RESIDUAL).shape[-1]
        for row in range(len(wave)):
            yield (bool(success[row]), bool(lenient[row]) if lenient_known else None,
                   int(steps[row]), float(abs_residual[row]), int(steps[row]) * width)


def film_actor(setup: Setup, out: str | pathlib.Path, *, episodes: int,
               residual: bool = True, max_steps: int = 100_000) -> list[pathlib.Path]:
    """MP4s of the actor on the first ``episodes`` evaluation configurations, evaluated as
    ``evaluate_actor`` does (no noise, no operator), one file each in ``out``
    (``reshil.video``). The evaluation env must be one of reshil's tasks; a batched one
    films its first sub-env, the others idle."""
    from reshil import tasks, video

    if not tasks.is_task_env(setup.eval_env):
        raise ValueError("only the episodes of reshil's tasks can be filmed")
    env, composer = setup.eval_env, tasks.first_composer_env(setup.eval_env)
    act = _evaluation_policy(setup, residual=residual)
    first = torch.arange(env.batch_size[0]) == 0 if env.batch_size else None
    paths = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for index, config in enumerate(setup.eval_configs[:episodes]):
            setup.set_configs([config])
            filmer = video.Filmer(composer)
            td = env.reset()
            filmer.capture()
            for _ in range(max_steps):
                td = act(td)
                if first is not None:
                    td.set("_step", first.clone())
                td = env.step(td)
                filmer.capture()
                if bool(td.get(("next", keys.DONE)).reshape(-1)[0]):
                    break
                td = step_mdp(td)
            else:
                raise RuntimeError(f"the filmed episode still runs after {max_steps} steps")
            success = setup.success_key is not None and \
                bool(td.get(setup.success_key).reshape(-1)[0])
            reason = "" if success else video.failure_reason(composer)
            paths.append(video.write_mp4(filmer.finish(success=success, reason=reason),
                                         pathlib.Path(out) / video.film_name(index, success,
                                                                             reason)))
    return paths


def evaluate_run(run_dir: str | pathlib.Path, *, task: str | None = None,
                 episodes: int | None = None, seed: int | None = None,
                 progress: bool = False, video: str | pathlib.Path | None = None,
                 video_episodes: int = 3) -> dict:
    """A run's final policy (``RUN_DIR/policy.pt``) evaluated as its training evaluated it:
    its recipe rebuilt from ``config.json`` (``reshil.recipes``), the actor's weights
    loaded, and ``evaluate_actor`` on the recipe's evaluation env, ``episodes`` fixed
    configurations of ``seed`` (the run's ``evaluation.episodes`` and ``evaluation.seed`` when
    omitted). Works for any recipe, reshil's tasks or not; ``task``, if given, must be the
    run's. ``video``: a folder to film the first ``video_episodes`` of them into
    (``film_actor``; reshil's tasks)."""
    from reshil import recipes

    folder = RunFolder(run_dir)
    if video is not None:
        files.check_output_folder(video)  # before the minutes the evaluation takes
    saved = folder.read_config()
    module, _ = recipes.resolve(saved["recipe"])
    changes = {"evaluation.episodes": episodes, "evaluation.seed": seed}
    config = TrainConfig.from_dict(saved["config"]).with_values(
        {name: value for name, value in changes.items() if value is not None})
    if task is not None and task != config.task:
        raise ValueError(f"{folder.path} was trained on {config.task!r}, not {task!r}")
    policy_path = folder.path / "policy.pt"
    if not policy_path.is_file():
        raise FileNotFoundError(f"{folder.path} holds no policy.pt (is it a training run?)")
    policy = files.load_weights(policy_path, what="run policy")
    if not isinstance(policy, dict) or policy.get("format") != POLICY_FORMAT or \
            not isinstance(policy.get("actor"), dict):
        raise files.DataFileError(f"{policy_path} is not a reshil run policy with an actor")
    setup = module.build(folder.rebuild_config(config), progress=progress)
    from reshil.base_policy import check_state_dict

    check_state_dict(setup.actor, policy["actor"], policy_path)
    setup.actor.load_state_dict(policy["actor"])
    if video is not None:
        from reshil import tasks

        if not tasks.is_task_env(setup.eval_env):  # before the evaluation's minutes
            raise ValueError(f"{folder.path}'s recipe does not run one of reshil's tasks: "
                             "its episodes have no cameras to film")
    result = {"recipe": saved["recipe"], "task": config.task,
              "episodes": config.evaluation.episodes, "transitions": policy.get("transitions"),
              **evaluate_actor(setup)}
    if video is not None:
        result["videos"] = [str(path) for path in
                            film_actor(setup, video, episodes=video_episodes)]
    return result


