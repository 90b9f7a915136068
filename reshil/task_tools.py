"""Tools on reshil's simulated tasks, outside the TorchRL adapter (``reshil.tasks``): numpy
policies on the raw tasks (the scripted expert, which reads the simulator's state, random,
zero, a frozen ACT base), ``evaluate`` (``reshil eval --task`` for those, with the simulated
operator if asked), rendering, and demonstration collection. A trained run is evaluated
the one way its training evaluated it: ``reshil.evaluation``."""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import json
import pathlib
import time
from typing import Callable, Literal

import reshil_envs  # first: it sets MUJOCO_GL=egl, which must precede importing dm_control

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

import reshil  # noqa: E402
from reshil import files  # noqa: E402
from reshil.settings import EncoderConfig  # noqa: E402
from reshil import video as reshil_video  # noqa: E402
from reshil.tasks import (ACTION_DIM, load, observation_function,  # noqa: E402
                          policy_observation_keys)


PolicyName = Literal["expert", "random", "zero"]
POLICY_NAMES: tuple[str, ...] = ("expert", "random", "zero")


class BasePolicyRunner:
    """A frozen base policy (``base:CKPT``) as a numpy policy on the raw composer env. A
    pixel base needs its ``encoder`` (the one its observations were encoded with) and a
    pixel env of its image size."""

    def __init__(self, path: str, env: reshil_envs.Environment, *, task: str,
                 encoder=None) -> None:
        from reshil import base_policy

        checkpoint = base_policy.load_checkpoint(path, task=task)
        observation = checkpoint.get("observation", {})
        pixels = observation.get("obs", "state") != "state"
        if pixels and (encoder is None or encoder.fingerprint() != observation.get("encoder")):
            raise ValueError(
                f"{path} is a pixel base ({observation.get('image_size')} px, encoder "
                f"{observation.get('encoder')}): pass the encoder it was trained with "
                f"(`reshil eval --encoder FILE`; "
                + ("none given)" if encoder is None
                   else f"the one given is {encoder.fingerprint()})"))
        if not pixels and encoder is not None:
            raise ValueError(f"{path} is a state base: it takes no encoder")
        self._keys = policy_observation_keys(env, encoded=pixels)
        self._observe = observation_function(env, encoder if pixels else None)
        if checkpoint["observation_keys"] != self._keys:
            raise ValueError(f"{path} was trained on observations {checkpoint['observation_keys']}, "
                             f"the env gives {self._keys}")
        self.policy = base_policy.FrozenACTPolicy(checkpoint, num_envs=1)

    def reset(self) -> None:
        self.policy.reset()

    def __call__(self, observation: dict) -> np.ndarray:
        flat = torch.as_tensor(self._observe(observation), dtype=torch.float32)
        td = self.policy(TensorDict({"observation": flat, "env_index": torch.tensor(0)}))
        return td["action_base"].double().numpy()


def make_policy(name: str, env: reshil_envs.Environment, *, seed: int, task: str | None = None,
                encoder=None) -> Callable[[dict], np.ndarray]:
    """A numpy policy by name: ``expert`` (scripted, privileged), ``random`` (uniform in the
    action box), ``zero`` (stand still), ``base:CKPT`` (a pretrained ACT base policy; a
    pixel one with its ``encoder``). A trained run is evaluated as its training evaluated
    it (``reshil.evaluation``)."""
    if name.startswith("base:"):
        return BasePolicyRunner(name.removeprefix("base:"), env, task=task, encoder=encoder)
    if encoder is not None:
        raise ValueError(f"--encoder is for a pixel base (base:CKPT), not {name!r}")
    if name == "expert":
        return reshil_envs.make_expert(env)
    if name == "random":
        random_state = np.random.RandomState(seed)
        return lambda observation: random_state.uniform(-1.0, 1.0, ACTION_DIM)
    if name == "zero":
        return lambda observation: np.zeros(ACTION_DIM)
    raise ValueError(f"unknown policy {name!r}; valid policies: {', '.join(POLICY_NAMES)}, "
                     "base:CKPT")


def evaluate(
    task: str,
    policy: str,
    *,
    episodes: int,
    seed: int,
    operator: Literal["sim"] | None = None,
    progress: Callable | None = None,
    video=None,
    video_episodes: int = 3,
    encoder=None,
) -> dict:
    """Runs ``policy`` on ``episodes`` fixed initial configurations of ``task`` (derived
    from ``seed``, the same for every policy) and summarises the results.

    Returns a dict with ``episodes``, ``success_rate``, ``mean_cycle_time_s`` (over
    successful episodes; None if there is none), ``intervention_ratio`` (human steps over
    all steps), ``mean_return``, the count of each failure reason, ``episodes_taken_over``
    (episodes with at least one takeover) and ``takeovers`` (the count of takeovers by the
    reason the operator gave); without an operator the last two are 0 and empty.
    ``video``: a folder the first ``video_episodes`` episodes are filmed into (MP4s,
    ``reshil.video``; filming does not change the episodes), listed under ``videos``.
    ``encoder``: a pixel base's (``base:CKPT``); the env then renders the cameras at the
    base's image size.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if operator not in (None, "sim"):
        raise ValueError(f"operator must be 'sim' or None, got {operator!r}")
    if encoder is None:
        env = load(task, seed=seed)
    else:
        from reshil import base_policy

        facts = (base_policy.load_checkpoint(policy.removeprefix("base:"), task=task)
                 .get("observation", {}) if policy.startswith("base:") else {})
        env = load(task, seed=seed, obs="pixels", image_size=facts.get("image_size", 84))
    act = make_policy(policy, env, seed=seed, task=task, encoder=encoder)
    human = reshil_envs.SimulatedOperator(env, seed=seed) if operator == "sim" else None
    configs = reshil_envs.evaluation_configs(env, episodes, seed)
    iterator = progress(configs) if progress is not None else configs
    results, videos = [], []
    if video is not None:
        files.check_output_folder(video)
    for index, config in enumerate(iterator):
        filmer = reshil_video.Filmer(env) if video is not None and index < video_episodes \
            else None
        observe = None if filmer is None else (lambda why: filmer.capture(operator=why))
        result = reshil_envs.run_episode(env, act, operator=human, config=config,
                                         observe=observe)
        results.append(result)
        if filmer is not None:
            reason = "" if result.success else reshil_video.failure_reason(env)
            videos.append(str(reshil_video.write_mp4(
                filmer.finish(success=result.success, reason=reason),
                pathlib.Path(video) / reshil_video.film_name(index, result.success, reason))))
    env.close()
    summary = summarise(results, task=task, policy=policy, operator=operator, seed=seed)
    return {**summary, "videos": videos} if video is not None else summary


def render_scene(task: str, *, seed: int, out, size: int = 256) -> dict:
    """Writes one PNG per camera (``overview`` and those of ``obs="pixels"``) at reset and
    at the end of an expert episode from the first evaluation configuration of ``seed``,
    drawn at MuJoCo's default tessellation; returns the episode's outcome and the paths."""

    from matplotlib import image
    from reshil_envs.arena import PICTURE_QUALITY

    if not 16 <= size <= 480:
        raise ValueError(f"size must be in [16, 480] (the offscreen buffer), got {size}")
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    env = load(task, seed=seed)
    quality = env.physics.model.vis.quality  # before the first image builds the GL context
    for name, value in PICTURE_QUALITY.items():
        setattr(quality, name, value)
    cameras = reshil_video.camera_ids(env)
    paths = []

    def snapshot(moment: str) -> None:
        for name, camera in cameras.items():
            path = out / f"{name}_{moment}.png"
            image.imsave(path, env.physics.render(size, size, camera_id=camera))
            paths.append(str(path))

    env.task.set_next_initial_config(reshil_envs.evaluation_configs(env, 1, seed)[0])
    timestep = env.reset()
    expert = reshil_envs.make_expert(env)
    snapshot("reset")
    while not timestep.last():
        timestep = env.step(expert())
    snapshot("end")
    result = {"task": task, "seed": seed, "success": bool(env.task.success),
              "steps": int(env.task.steps), "failure": env.task.failure.name.lower(),
              "images": paths}
    env.close()
    return result


def collect_demonstrations(task: str, *, episodes: int, seed: int,
                           settings: reshil_envs.DemonstratorSettings | None = None,
                           max_attempts: int | None = None,
                           progress: Callable[[int, int], None] | None = None,
                           obs: str = "state", image_size: int = 84, encoder=None) -> dict:
    """Records ``episodes`` successful episodes of the human-like demonstrator.

    Initial configurations come from ``reshil_envs.demonstration_configs(seed)``, apart from
    the evaluation configurations. Failed attempts are discarded (and counted).
    Returns numpy arrays (``observation``, ``action``, ``reward``, ``next_observation``,
    ``terminated``, ``episode``, ``step``) and the run's facts for the metadata
    (``episode_attempts``: the attempt each kept episode was, which names its initial
    configuration in ``demonstration_configs(seed)``).
    ``progress(successes, attempts)`` is called after every attempt. With
    ``obs="pixels"`` and an ``encoder``, the observations are what pixel training sees:
    proprioception, then each camera's features (``reshil.tasks.observation_function``).
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    settings = settings or reshil_envs.DemonstratorSettings()
    max_attempts = max_attempts or 5 * episodes
    env = load(task, seed=seed, obs=obs, image_size=image_size)
    keys = policy_observation_keys(env, encoded=encoder is not None)
    observe = observation_function(env, encoder)
    demonstrator = reshil_envs.Demonstrator(env, settings, seed=seed)
    configs = reshil_envs.demonstration_configs(env, seed)
    columns = collections.defaultdict(list)
    attempts = successes = 0
    starts = []  # each kept episode's attempt: its configuration in the stream
    while successes < episodes:
        if attempts >= max_attempts:
            raise RuntimeError(f"only {successes} of {episodes} demonstrations succeeded in "
                               f"{attempts} attempts on {task}")
        env.task.set_next_initial_config(next(configs))
        timestep = env.reset()
        demonstrator.reset()
        episode = collections.defaultdict(list)
        seen = observe(timestep.observation)  # each observation made (encoded) once
        while not timestep.last():
            action = demonstrator()
            episode["observation"].append(seen)
            episode["action"].append(action)
            timestep = env.step(action)
            episode["reward"].append(timestep.reward)
            seen = observe(timestep.observation)
            episode["next_observation"].append(seen)
        attempts += 1
        if env.task.success:
            steps = len(episode["action"])
            for name, values in episode.items():
                columns[name].extend(values)
            columns["terminated"].extend([False] * (steps - 1) + [True])
            columns["episode"].extend([successes] * steps)
            columns["step"].extend(range(steps))
            starts.append(attempts - 1)
            successes += 1
        if progress is not None:
            progress(successes, attempts)
    env.close()
    arrays = {name: np.asarray(values) for name, values in columns.items()}
    return {"arrays": arrays, "observation_keys": keys, "attempts": attempts,
            "episode_attempts": starts, "settings": dataclasses.asdict(settings)}


def randomise_appearance(physics, random: np.random.RandomState) -> None:
    """Draws new colours and lights into ``physics.model``: every geom's and material's
    RGB scaled by a factor in [0.6, 1.4] and tinted per channel by up to +-0.1, each
    light's diffuse and ambient intensity scaled by [0.5, 1.5] and its position moved by
    up to 0.3 m. Geometry and cameras stay: what the encoder must see is unchanged."""
    model = physics.model
    for rgba in (model.geom_rgba, model.mat_rgba):
        if len(rgba):
            scale = random.uniform(0.6, 1.4, (len(rgba), 1))
            tint = random.uniform(-0.1, 0.1, (len(rgba), 3))
            rgba[:, :3] = np.clip(rgba[:, :3] * scale + tint, 0.0, 1.0)
    if model.nlight:
        model.light_diffuse[:] = np.clip(
            model.light_diffuse * random.uniform(0.5, 1.5, (model.nlight, 1)), 0.0, 1.0)
        model.light_ambient[:] = np.clip(
            model.light_ambient * random.uniform(0.5, 1.5, (model.nlight, 1)), 0.0, 1.0)
        model.light_pos[:] += random.uniform(-0.3, 0.3, (model.nlight, 3))


def scene_views(task: str, *, episodes: int, snapshots: int, seed: int, image_size: int,
                progress: Callable[[], None] | None = None) -> np.ndarray:
    """Pairs of images of the same moment, for pretraining an encoder without labels:
    ``[N, 2, H, W, 3]`` uint8, N = episodes x snapshots x cameras. Each moment is a step
    of a demonstrator's episode (human-like: it wanders, pauses and corrects) from
    ``demonstration_configs(seed)``, never an evaluation configuration; each of the
    task's cameras renders it as the task shows it, then under ``randomise_appearance``.
    ``progress()`` is called after every episode."""
    env = load(task, seed=seed)
    random = np.random.RandomState(seed)
    demonstrator = reshil_envs.Demonstrator(env, seed=seed)
    configs = reshil_envs.demonstration_configs(env, seed)
    cameras = [int(env.physics.bind(c).element_id) for c in env.task.cameras.values()]
    model = env.physics.model
    appearance = {name: getattr(model, name).copy() for name in
                  ("geom_rgba", "mat_rgba", "light_diffuse", "light_ambient", "light_pos")}
    pairs = []
    for _ in range(episodes):
        env.task.set_next_initial_config(next(configs))
        timestep = env.reset()
        demonstrator.reset()
        moments = []
        while not timestep.last():
            timestep = env.step(demonstrator())
            moments.append(env.physics.get_state().copy())
        chosen = sorted(random.choice(len(moments), min(snapshots, len(moments)),
                                      replace=False))
        for index in chosen:
            with env.physics.reset_context():
                env.physics.set_state(moments[index])
            for camera in cameras:
                plain = env.physics.render(image_size, image_size, camera_id=camera)
                randomise_appearance(env.physics, random)
                varied = env.physics.render(image_size, image_size, camera_id=camera)
                for name, value in appearance.items():
                    getattr(model, name)[:] = value
                pairs.append(np.stack([plain, varied]))
        if progress is not None:
            progress()
    env.close()
    return np.stack(pairs)


ENCODER_FILE = "encoder.pt"


def default_encoder(settings: EncoderConfig, image_size: int, *, progress: bool = True
                    ) -> pathlib.Path:
    """The default encoder's file for ``image_size`` images: pretrained once (renders of
    every task's scenes, ``scene_views``; ``reshil.encoder.pretrain_contrastive``) and
    cached under ``settings.cache`` in a cell named by everything that changes its
    weights: the settings, the image size, the tasks, the thread count, the library
    versions and the CPU's instruction sets (``reshil.cpu_features``: another CPU pretrains
    other weights from the same settings)."""
    from reshil import encoder

    recipe = {"format": encoder.ENCODER_FORMAT, "image_size": image_size,
              "tasks": reshil_envs.task_names(), "libraries": reshil.library_versions(),
              "cpu": reshil.cpu_features(),
              **{key: value for key, value in dataclasses.asdict(settings).items()
                 if key not in ("weights", "cache")}}
    key = hashlib.sha256(json.dumps(recipe, sort_keys=True).encode()).hexdigest()[:12]
    path = pathlib.Path(settings.cache) / f"resnet10-{image_size}px-{key}" / ENCODER_FILE
    if path.is_file():
        return path
    return _make_default_encoder(path, settings, image_size, recipe, progress=progress)


def _make_default_encoder(path: pathlib.Path, settings: EncoderConfig, image_size: int,
                          recipe: dict, *, progress: bool) -> pathlib.Path:
    from tqdm import tqdm

    from reshil import encoder

    started = time.perf_counter()
    names = reshil_envs.task_names()
    bar = tqdm(total=len(names) * settings.episodes_per_task,
               desc="render scenes for the encoder", unit="episode", disable=not progress)
    pairs = np.concatenate([scene_views(
        name, episodes=settings.episodes_per_task, snapshots=settings.snapshots,
        seed=settings.seed, image_size=image_size, progress=lambda: bar.update(1))
        for name in names])
    bar.close()
    rendered_s = time.perf_counter() - started
    bar = tqdm(total=settings.iterations, desc="pretrain the encoder", unit="it",
               disable=not progress)
    before = torch.get_num_threads()
    torch.set_num_threads(settings.threads)
    try:
        made = encoder.pretrain_contrastive(torch.from_numpy(pairs), settings,
                                            progress=lambda iteration, loss: bar.update(1))
    finally:
        torch.set_num_threads(before)
        bar.close()
    path.parent.mkdir(parents=True, exist_ok=True)
    files.atomic_write_json(path.parent / "recipe.json", recipe)
    return encoder.save_encoder(path, made, recipe=recipe, pairs=int(pairs.shape[0]),
                                render_s=round(rendered_s, 1),
                                pretrain_s=round(time.perf_counter() - started - rendered_s,
                                                 1))


def summarise(results: list, **context) -> dict:
    successes = [r for r in results if r.success]
    steps = sum(r.steps for r in results)
    failures = collections.Counter(r.failure.name.lower() for r in results if not r.success)
    takeovers = collections.Counter(reason for r in results for reason in r.takeovers)
    lenient = [r.lenient_success for r in results if r.lenient_success is not None]
    return {
        **context,
        "episodes": len(results),
        "success_rate": len(successes) / len(results),
        # the task's looser criterion (the vent's: a lid pushed through counts), if it has one
        "success_rate_lenient": sum(lenient) / len(results) if lenient else None,
        "mean_cycle_time_s": (float(np.mean([r.cycle_time_s for r in successes]))
                              if successes else None),
        "intervention_ratio": sum(r.human_steps for r in results) / steps,
        "mean_return": float(np.mean([r.episode_return for r in results])),
        "failures": dict(sorted(failures.items())),
        "episodes_taken_over": sum(bool(r.takeovers) for r in results),
        "takeovers": dict(sorted(takeovers.items())),
    }


__all__ = ["BasePolicyRunner", "POLICY_NAMES", "collect_demonstrations",
           "evaluate", "make_policy", "render_scene", "summarise"]
