"""Wiring shared by the recipes: the base policy (made on the fly and cached) and the
demonstrations in the stored layout."""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import pathlib
import warnings
from typing import Callable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import Compose, TransformedEnv

import reshil
from reshil import base_policy, demos, files, keys, tasks
from reshil.buffers import label_demonstrations
from reshil.config import CONTROL_HZ, ACTConfig, TrainConfig
from reshil.realtime import RealTimePacing
from reshil.storing import STORED_KEYS
from reshil.transforms import InterventionTransform, ResidualActionTransform, TransitionCounter
from reshil_envs import DemonstratorSettings


# ----------------------------------------------------------------- the visual encoder

def encoder_file(config: TrainConfig, *, progress: bool = True) -> pathlib.Path | None:
    """The run's encoder weights: ``encoder.weights``, or the default encoder (made once);
    None with state observations."""
    if config.obs == "state":
        return None
    if config.encoder.weights:
        return pathlib.Path(config.encoder.weights)
    from reshil.task_tools import default_encoder

    return default_encoder(config.encoder, config.image_size, progress=progress)


@functools.lru_cache(maxsize=4)
def _loaded_encoder(path: str, modified_ns: int):
    from reshil.encoder import load_encoder

    return load_encoder(path)


def load_encoder(path: pathlib.Path | None):
    """The frozen encoder of ``path`` (None: None), read once per process and shared by
    the envs that encode with it (it holds no state)."""
    if path is None:
        return None
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no encoder weights at {path}")
    return _loaded_encoder(str(path.resolve()), path.stat().st_mtime_ns)


def encoder_files(config: TrainConfig) -> dict:
    """``Setup.base_files``' entry for the run's encoder (a run folder keeps it): none
    with state observations."""
    path = encoder_file(config, progress=False)
    return {} if path is None else {"encoder": path}


def observation_of(config: TrainConfig, *, progress: bool = True) -> dict:
    """What the run's observations are (``demos.observation_facts``): the facts that
    datasets and base policies made for it must match."""
    encoder = load_encoder(encoder_file(config, progress=progress))
    return demos.observation_facts(config.obs, config.image_size,
                                   None if encoder is None else encoder.fingerprint())


# ------------------------------------------------------------------ base and demos

def cache_cell(cache: str | pathlib.Path, task: str, n_demos: int, seed: int,
               observation: dict | None = None,
               demonstrator: DemonstratorSettings = DemonstratorSettings()) -> pathlib.Path:
    """Where a made base policy lives: ``CACHE/TASK/{n}demos-seed{seed}/{demos,act.pt}``
    for state observations, ``.../{n}demos-seed{seed}-pixels{size}-{encoder}`` for pixel
    ones (``benchmarks/base_policy.py`` uses the same cells). Demonstrator settings other
    than the defaults make other demonstrations: their cell ends in ``-demonstrator``
    and 8 hex digits of a hash of the settings (the default cells keep their names)."""
    name = f"{n_demos}demos-seed{seed}"
    if observation is not None and observation["obs"] != "state":
        name += f"-{observation['obs']}{observation['image_size']}-{observation['encoder']}"
    if demonstrator != DemonstratorSettings():
        facts = json.dumps(dataclasses.asdict(demonstrator), sort_keys=True)
        name += f"-demonstrator{hashlib.sha256(facts.encode()).hexdigest()[:8]}"
    return pathlib.Path(cache) / task / name


def demonstrations(task: str, n_demos: int, seed: int, cache: str | pathlib.Path, *,
                   progress: bool = True, encoder: pathlib.Path | None = None,
                   image_size: int = 84,
                   demonstrator: DemonstratorSettings = DemonstratorSettings()
                   ) -> pathlib.Path:
    """The dataset of ``n_demos`` demonstrations of ``task`` for ``seed`` by the scripted
    demonstrator with ``demonstrator`` settings, collected once: state observations, or
    with an ``encoder`` file the pixel features it gives."""
    module = load_encoder(encoder)
    observation = demos.observation_facts("state" if module is None else "pixels",
                                          image_size,
                                          None if module is None else module.fingerprint())
    dataset = cache_cell(cache, task, n_demos, seed, observation, demonstrator) / "demos"
    if not dataset.is_dir():
        bar = _bar(n_demos, f"demos {task}", "demo", progress)
        demos.collect(task, episodes=n_demos, seed=seed, out=dataset,
                      progress=lambda successes, attempts: bar.update(successes - bar.n),
                      image_size=image_size, encoder=module, settings=demonstrator)
        bar.close()
    # A cell made before the demonstrator's defaults changed keeps its name: refuse it.
    held = files.read_json(dataset / "metadata.json", what="a demonstration dataset's "
                           "metadata").get("demonstrator") or {}
    wanted = json.loads(json.dumps(dataclasses.asdict(demonstrator)))  # tuples as lists
    if held != wanted:
        differ = ", ".join(f"{name}={held.get(name)!r} (asked: {value!r})"
                           for name, value in wanted.items() if held.get(name) != value)
        raise ValueError(f"{dataset} was collected with the demonstrator's {differ}; use "
                         "another base.cache")
    return dataset


PRETRAIN_STATE = "pretrain-state.pt"  # a cell's resumable pretraining, until act.pt is written


def base_checkpoint(task: str, n_demos: int, cache: str | pathlib.Path, act: ACTConfig, *,
                    threads: int = 1, progress: bool = True,
                    encoder: pathlib.Path | None = None, image_size: int = 84,
                    demonstrator: DemonstratorSettings = DemonstratorSettings()
                    ) -> pathlib.Path:
    """An ACT base policy pretrained with ``act`` (its seed picks the cell and the
    demonstrations) on ``threads`` torch threads on ``demonstrations(...)``, once, and
    cached. A cached base made with other settings, another thread count or on a CPU with
    other instruction sets (``reshil.cpu_features``; the weights depend on both: matmul
    rounding) is refused: its cell is keyed by task, demonstrations (their number and the
    ``demonstrator`` settings), seed and observations only."""
    dataset = demonstrations(task, n_demos, act.seed, cache, progress=progress,
                             encoder=encoder, image_size=image_size,
                             demonstrator=demonstrator)
    path = dataset.parent / "act.pt"
    if path.is_file():
        made = base_policy.load_checkpoint(path, task=task)
        wanted = dataclasses.asdict(act)
        differ = [f"act.{name}={made['config'].get(name)!r} (asked: {value!r})"
                  for name, value in wanted.items() if made["config"].get(name) != value]
        if made.get("torch_threads") != threads:
            differ.append(f"base.pretrain_threads={made.get('torch_threads')!r} (asked: "
                          f"{threads!r})")
        here = reshil.cpu_features()
        if "cpu" not in made:
            warnings.warn(f"{path} records no CPU instruction sets (pretrained before reshil "
                          "recorded them): whether this machine would pretrain the same "
                          "weights cannot be checked", stacklevel=2)
        elif made["cpu"] != here:
            differ.append(f"the CPU instruction sets {made['cpu']} (this machine: {here})")
        if differ:
            raise ValueError(f"{path} was pretrained with {', '.join(differ)}; use another "
                             "base.cache, or the settings it was made with")
        return path
    data, metadata = demos.load_dataset(dataset)
    bar = _bar(act.iterations, f"pretrain ACT on {n_demos} demos", "it", progress)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    # A stopped pretraining (ACT-100's takes tens of minutes on one core) continues from
    # its last saved state when the cell is asked for again.
    try:
        return base_policy.pretrain_to(
            path, data, metadata, act, state_file=dataset.parent / PRETRAIN_STATE,
            progress=lambda iteration, loss: bar.update(iteration + 1 - bar.n))
    finally:
        torch.set_num_threads(before)
        bar.close()


def demo_dataset(config: TrainConfig, *, progress: bool = True) -> pathlib.Path:
    """The run's demonstrations: ``config.base.demos`` (a dataset of the run's task, e.g.
    teleoperated with ``reshil demos record``, with the run's observations), or the
    scripted demonstrator's, cached."""
    if not config.base.demos:
        return demonstrations(config.task, config.base.n_demos, config.seed, config.base.cache,
                              progress=progress, encoder=encoder_file(config, progress=progress),
                              image_size=config.image_size, demonstrator=config.demonstrator)
    _, metadata = demos.load_dataset(config.base.demos)  # clear errors for what is not one
    if metadata["task"] != config.task:
        raise ValueError(f"base.demos={config.base.demos} holds {metadata['task']} "
                         f"demonstrations, not {config.task}")
    demos.check_observation(metadata, observation_of(config, progress=progress),
                            f"base.demos={config.base.demos}")
    return pathlib.Path(config.base.demos)


def resolve_base(config: TrainConfig, *, progress: bool = True
                 ) -> tuple[pathlib.Path, pathlib.Path]:
    """(base checkpoint, demo dataset) for a run: given, or made and cached. What is given
    is checked before anything is collected or pretrained."""
    tasks.check_task_name(config.task)
    if config.base.checkpoint:
        given = base_policy.load_checkpoint(config.base.checkpoint, task=config.task)
        demos.check_observation(given, observation_of(config, progress=progress),
                                f"base.checkpoint={config.base.checkpoint}")
    if config.base.checkpoint and config.act != ACTConfig():
        raise ValueError("act.* settings make a base policy, base.checkpoint gives one: set "
                         "one or the other")
    if config.base.demos and config.demonstrator != DemonstratorSettings():
        raise ValueError("demonstrator.* settings make demonstrations, base.demos gives them: "
                         "set one or the other")
    if config.base.demos and not config.base.checkpoint:
        raise ValueError(f"base.demos={config.base.demos} needs the base policy trained on "
                         f"them: run `reshil pretrain --task {config.task} --demos "
                         f"{config.base.demos} "
                         "--out CKPT` and pass base.checkpoint=CKPT")
    dataset = demo_dataset(config, progress=progress)
    if config.base.checkpoint:
        return pathlib.Path(config.base.checkpoint), dataset
    return base_checkpoint(config.task, config.base.n_demos, config.base.cache,
                           config.pretraining(), threads=config.base.pretrain_threads,
                           progress=progress, encoder=encoder_file(config, progress=progress),
                           image_size=config.image_size,
                           demonstrator=config.demonstrator), dataset


def demo_transitions(dataset: pathlib.Path, base: TensorDictBase) -> TensorDictBase:
    """The demonstrations in the stored layout: ``action_base`` from the frozen ``base``
    (run over each episode as online), the demonstrated action as ``action_human`` and as
    executed ``action``, its residual target ``a - a_base`` as ``action_residual``, and the
    task's reward as the shaped one (demonstrations have no intervention onsets)."""
    data, _ = demos.load_dataset(dataset)
    labelled = label_demonstrations(data.to_tensordict(), base)
    labelled.set(keys.ACTION_RESIDUAL, labelled.get(keys.ACTION) - labelled.get(keys.ACTION_BASE))
    labelled.set(("next", keys.REWARD_SHAPED), labelled.get(("next", keys.REWARD)).clone())
    labelled.set(keys.STEPS_TO_NEXT_OBS, torch.ones(*labelled.shape, 1, dtype=torch.long))
    return labelled.select(*STORED_KEYS)


def env_options(config: TrainConfig) -> dict:
    """``tasks.make_env``'s observation arguments for the run: state, or the cameras at
    ``image_size`` through the run's encoder (made first if it is the default)."""
    if config.obs == "state":
        return {}
    return {"obs": "pixels", "image_size": config.image_size,
            "encoder": load_encoder(encoder_file(config, progress=False))}


def nobody(observation, proposed_action):
    """The operator of a run without one: never intervenes (keeps the stored layout)."""
    return None


def make_operator(config: TrainConfig, env):
    """The operator of ``config.operator`` watching ``env`` (a ``tasks.make_env`` env)."""
    if config.operator == "sim":
        return tasks.SimulatedOperator(env, config.sim_operator, seed=config.seed)
    if config.person_in_loop:
        from reshil import teleop

        return teleop.person_operator(config.operator, tasks.composer_env_of(env).physics)
    return nobody


@dataclasses.dataclass(frozen=True)
class CollectionEnv:
    """Makes the collection env: the task, the operator (if any) seeing
    ``clip(a_base + a_res)`` and able to take over, ``make_base()`` writing ``a_base``,
    7 Hz wall-clock pacing when ``config.is_realtime()``, and a transition counter.
    Picklable, so that an actor process (``collection.learner_mode=async``) makes its own."""

    config: TrainConfig
    make_base: Callable[[], TensorDictModuleBase]

    def build(self):
        """(env, operator)."""
        env = tasks.make_env(self.config.task, seed=self.config.seed, **env_options(self.config))
        operator = make_operator(self.config, env)
        transforms = [InterventionTransform([operator]), ResidualActionTransform(self.make_base())]
        if self.config.is_realtime():  # last: its inverse (the wait) runs first
            transforms.append(RealTimePacing(CONTROL_HZ))
        transforms.append(TransitionCounter())
        env.append_transform(Compose(*transforms))
        return env, operator

    def __call__(self):
        return self.build()[0]


@dataclasses.dataclass(frozen=True)
class FrozenBase:
    """Picklable factory of a frozen ACT base read from ``checkpoint`` (one per env: each
    keeps its own chunk state, per sub-env for a batched env of ``num_envs``)."""

    checkpoint: pathlib.Path

    def __call__(self, num_envs: int = 1) -> base_policy.FrozenACTPolicy:
        return frozen_base(base_policy.load_checkpoint(self.checkpoint), num_envs=num_envs)


def evaluation_env(config: TrainConfig, make_base: Callable[..., TensorDictModuleBase]):
    """The evaluation env, with its own base and no operator: ``evaluation.batch`` sub-envs side
    by side (``tasks.make_batched_env``, one base over the batch, ``make_base(num_envs=B)``),
    or one env when ``evaluation.batch`` is 1."""
    batch = min(config.evaluation.batch, config.evaluation.episodes)
    if batch == 1:
        env = tasks.make_env(config.task, seed=config.evaluation.seed, **env_options(config))
    else:
        env = tasks.make_batched_env(config.task, batch, seed=config.evaluation.seed,
                                     **env_options(config))
        env = env if isinstance(env, TransformedEnv) else TransformedEnv(env)
    env.append_transform(ResidualActionTransform(make_base(num_envs=batch)))
    return env


def envs(config: TrainConfig, make_base: Callable[..., TensorDictModuleBase]) -> dict:
    """The ``Setup`` fields about environments: the collection env (``CollectionEnv``; in
    async mode only its factory, the actor process makes it), the evaluation env (its own
    base, no operator), the fixed evaluation configurations, and the numpy generators a
    checkpoint saves (env, operator; in async mode they live in the actor process).
    ``make_base(num_envs=1)`` must be picklable for async mode."""
    factory = CollectionEnv(config, make_base)
    env, random_states, episode_start = None, {}, None
    if not config.is_async():
        env, operator = factory.build()
        base_env = env.base_env
        random_states["env"] = tasks.composer_env_of(env).random_state
        watched = {"env": base_env}
        if config.operator == "sim":
            random_states["operator"] = operator.random_state
            watched["operator"] = operator

        def start_states() -> dict:
            return {name: part.episode_start_state for name, part in watched.items()}
        episode_start = start_states
    eval_env = evaluation_env(config, make_base)
    # Per-step observation noise (the cable's) draws from the evaluation envs' generators:
    # saved too, so that a resumed run evaluates as the uninterrupted one.
    for index, generator in enumerate(tasks.evaluation_generators(eval_env)):
        random_states[f"eval-{index}"] = generator
    return {"env": env, "make_env": factory, "eval_env": eval_env,
            "random_states": random_states, "episode_start": episode_start,
            "eval_configs": tasks.evaluation_configs(eval_env, config.evaluation.episodes,
                                                     config.evaluation.seed),
            "set_configs": lambda configs: tasks.set_next_configs(eval_env, configs)}


def frozen_base(checkpoint: dict, num_envs: int = 1) -> base_policy.FrozenACTPolicy:
    """A frozen copy of the base for one env, or for the ``num_envs`` sub-envs of a batched
    env (each env keeps its own chunk state)."""
    return base_policy.FrozenACTPolicy(checkpoint, num_envs=num_envs)


def run_as_script(name: str) -> None:
    """``python -m reshil_recipes.NAME key=value ...`` is ``reshil train NAME key=value
    ...`` (the way TorchRL's example scripts run)."""
    import sys

    from reshil.cli import main

    sys.exit(main(["train", name, *sys.argv[1:]]))


def _bar(total: int, desc: str, unit: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, disable=not enabled)


__all__ = ["CollectionEnv", "FrozenBase", "base_checkpoint", "cache_cell",
           "demo_dataset", "demo_transitions", "demonstrations", "encoder_file", "encoder_files",
           "env_options",
           "envs", "frozen_base", "load_encoder", "make_operator", "nobody", "observation_of",
           "resolve_base", "run_as_script"]
