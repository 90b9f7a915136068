"""Our simulated tasks (``reshil_envs``) as TorchRL and gymnasium environments.

This is the only module of ``reshil`` that imports ``reshil_envs``: the method's components
(transforms, buffers, loss, networks) never do, so they run unchanged on a real robot.

    >>> from torchrl.envs.utils import check_env_specs
    >>> from reshil.tasks import make_env
    >>> env = make_env("peg_in_hole_easy", seed=0)
    >>> check_env_specs(env)
    >>> rollout = env.rollout(5)
    >>> rollout["observation"].shape
    torch.Size([5, 28])

With ``obs="pixels"`` the flat ``"observation"`` holds proprioception only, and each camera
(``wrist_left``, ``wrist_right``, and a task's own, e.g. ``side``) is a uint8 ``[H, W, 3]``
entry of its own name.
"""

from __future__ import annotations

import collections
import dataclasses
from typing import Callable, Literal

import reshil_envs  # first: it sets MUJOCO_GL=egl, which must precede importing dm_control
from reshil_envs.base import CONTROL_HZ, FailureReason, validate_action

import gymnasium  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from dm_control import composer  # noqa: E402
from torchrl.data import Categorical, Unbounded  # noqa: E402
from torchrl.envs import (CatTensors, Compose, DoubleToFloat, SerialEnv,  # noqa: E402
                          TransformedEnv)
from tensordict import TensorDict  # noqa: E402
from torchrl.envs.libs.dm_control import DMControlWrapper  # noqa: E402

from reshil import config as _config  # noqa: E402

# The training clock (budgets in simulated minutes, cycle times, 7 Hz pacing) is the
# tasks' control rate; one number, checked where both are known.
if CONTROL_HZ != _config.CONTROL_HZ:
    raise ImportError(f"reshil_envs steps at {CONTROL_HZ} Hz but reshil.config counts "
                      f"{_config.CONTROL_HZ} Hz")

OBSERVATION_KEY = "observation"
INFO_KEYS = ("success", "failure_reason")  # written next to the observation, not inside it


def task_names() -> list[str]:
    return reshil_envs.task_names()


def check_task_name(name: str) -> str:
    if name not in reshil_envs.task_names():
        raise ValueError(
            f"unknown task {name!r}; registered tasks: {', '.join(reshil_envs.task_names())}")
    return name


def load(task: str, *, seed: int | None = None, obs: str = "state",
         image_size: int | tuple[int, int] = 84, **overrides) -> reshil_envs.Environment:
    """The raw composer environment of ``task`` with ``obs`` observations."""
    return reshil_envs.load(check_task_name(task), seed=seed, obs=obs, image_size=image_size,
                            **overrides)


def observation_keys(env: composer.Environment) -> list[str]:
    """The observation entries that make up the flat policy observation, in order: every
    entry but the camera images."""
    return [key for key, spec in env.observation_spec().items() if key not in image_keys(env)]


def image_keys(env: composer.Environment) -> list[str]:
    """The camera images of a pixel environment (empty with state observations)."""
    return [key for key, spec in env.observation_spec().items() if spec.dtype == np.uint8]


def flatten_observation(observation: dict, keys: list[str]) -> np.ndarray:
    """The flat observation: the entries of ``keys`` concatenated, as ``make_env``'s
    ``CatTensors`` does."""
    return np.concatenate([np.ravel(observation[key]) for key in keys])


class ComposerEnv(DMControlWrapper):
    """``DMControlWrapper`` for ``composer.Environment``.

    The stock wrapper accepts only ``dm_control.rl.control.Environment`` (a type check) and
    seeds through ``env.task._random``, which composer tasks do not have; composer keeps
    its generator on the environment. This subclass changes exactly those two things and
    adds ``success`` and ``failure_reason`` (a ``reshil_envs.FailureReason`` code) to every
    step.
    """

    def _check_kwargs(self, kwargs: dict) -> None:
        env = kwargs.get("env")
        if not isinstance(env, composer.Environment):
            raise TypeError(f"env must be a dm_control composer.Environment, got {type(env)}")

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            return
        self._env.random_state.seed(seed % 2**32)
        self.reset()

    def _reset(self, tensordict=None, **kwargs):
        # The generator's state before the reset draws the episode's configuration: with
        # the episode's actions, it replays the episode (a resumed training run does).
        self.episode_start_state = self._env.random_state.get_state()
        return super()._reset(tensordict, **kwargs)

    def _make_specs(self, env) -> None:
        super()._make_specs(env)
        self.observation_spec["success"] = Categorical(
            2, shape=(1,), dtype=torch.bool, device=self.device)
        self.observation_spec["failure_reason"] = Unbounded(
            shape=(1,), dtype=torch.int64, device=self.device)

    def read_obs(self, observations) -> dict:
        out = super().read_obs(observations)
        task = self._env.task
        out["success"] = torch.tensor([task.success], device=self.device)
        out["failure_reason"] = torch.tensor([int(task.failure)], device=self.device)
        return out


def make_env(
    task: str,
    *,
    seed: int | None = None,
    device: str | torch.device = "cpu",
    obs: str = "state",
    image_size: int | tuple[int, int] = 84,
    **overrides,
) -> TransformedEnv:
    """A TorchRL environment for ``task``: float32 observations concatenated into
    ``"observation"`` (order: ``observation_keys``), a float32 6-D action in [-1, 1],
    ``"success"`` and ``"failure_reason"`` next to the observation. With
    ``obs="pixels"``, the camera images too (uint8, ``image_size`` square or (H, W)).

    ``overrides`` replace fields of the task's settings (e.g. ``time_limit_s=20``).
    """
    raw = load(task, seed=seed, obs=obs, image_size=image_size, **overrides)
    keys = observation_keys(raw)
    base = ComposerEnv(raw, device=device)
    return TransformedEnv(base, Compose(
        DoubleToFloat(in_keys=[*keys, "reward"], in_keys_inv=["action"]),
        # sort=False: CatTensors sorts keys by default; keep observation_keys' order, the one
        # the gymnasium env and the demonstration datasets use.
        CatTensors(in_keys=keys, out_key=OBSERVATION_KEY, sort=False),
    ))


def composer_env_of(env) -> reshil_envs.Environment:
    """The composer environment inside a (transformed) TorchRL env from ``make_env``."""
    base = env.base_env if isinstance(env, TransformedEnv) else env
    if not isinstance(base, ComposerEnv):
        raise TypeError(f"expected an env from reshil.tasks.make_env, got {type(base).__name__}")
    return base._env


def demonstration_configs(env: reshil_envs.Environment, seed: int):
    """The endless stream of demonstration configurations of ``seed`` (apart from the
    evaluation configurations), for a ``load`` environment."""
    return reshil_envs.demonstration_configs(env, seed)


def workspace(env: reshil_envs.Environment) -> tuple[np.ndarray, np.ndarray]:
    """The box (low, high corners, world frame, m) the task's controller keeps the TCP in."""
    low, high, _ = env.task._controller_bounds(env.physics)
    return low, high


def evaluation_configs(env, n: int, seed: int) -> list:
    """The ``n`` fixed evaluation configurations of ``seed`` for a ``make_env`` env (the
    same list ``evaluate`` and every training run use). A ``make_batched_env`` env gives
    the same list as one of its sub-envs: they all run the same task."""
    sub_envs = _sub_envs(env)
    return reshil_envs.evaluation_configs(
        composer_env_of(sub_envs[0] if sub_envs else env), n, seed)


def _sub_envs(env) -> list | None:
    """The sub-envs of a (transformed) ``make_batched_env`` env, started; None for an
    unbatched env."""
    base = env.base_env if isinstance(env, TransformedEnv) else env
    if not isinstance(base, SerialEnv):
        return None
    if base.is_closed:
        base.start()
    return base._envs  # SerialEnv keeps its envs in _envs


def evaluation_generators(env) -> list[np.random.RandomState]:
    """The composer generators of a ``make_env`` env, or of each sub-env of a
    ``make_batched_env`` env."""
    sub_envs = _sub_envs(env)
    return [composer_env_of(sub).random_state for sub in (sub_envs or [env])]


def set_next_config(env, config) -> None:
    """Pins the next reset of a ``make_env`` env to ``config``."""
    composer_env_of(env).task.set_next_initial_config(config)


def check_batch_actions(actions, stepped=None) -> None:
    """Checks the action of every sub-env that is about to step (``stepped``: a mask, all
    when None) before any does: sub-envs step one after another, and a bad action met
    half-way would leave the batch half-stepped."""
    rows = np.asarray(actions.detach().cpu() if isinstance(actions, torch.Tensor) else actions)
    rows = rows.reshape(rows.shape[0], -1) if rows.ndim else rows
    for index, row in enumerate(rows):
        if stepped is not None and not bool(stepped[index]):
            continue
        try:
            validate_action(row)
        except ValueError as error:
            raise ValueError(f"sub-env {index}: {error}; no sub-env was stepped") from None


class CheckedSerialEnv(SerialEnv):
    """TorchRL's ``SerialEnv`` that checks every sub-env's action before any steps."""

    def _step(self, tensordict):
        stepped = tensordict.get("_step", None)
        check_batch_actions(tensordict.get("action"),
                            None if stepped is None else stepped.reshape(-1))
        return super()._step(tensordict)


class GymnasiumVectorEnv(gymnasium.vector.SyncVectorEnv):
    """``gymnasium.make_vec``'s env for our ids: gymnasium's ``SyncVectorEnv`` of
    ``GymnasiumEnv``, checking every sub-env's action before any steps."""

    def __init__(self, num_envs: int = 1, **kwargs) -> None:
        kwargs.pop("max_episode_steps", None)
        super().__init__([lambda: GymnasiumEnv(**kwargs) for _ in range(num_envs)])

    def step(self, actions):
        check_batch_actions(actions)
        return super().step(actions)


def make_batched_env(task: str, num_envs: int, *, seed: int = 0, **kwargs) -> SerialEnv:
    """``num_envs`` ``make_env`` envs side by side in a TorchRL ``SerialEnv`` (batch size
    ``[num_envs]``; every action checked before any sub-env steps); sub-env ``i`` is seeded
    ``seed + i``. ``kwargs`` go to ``make_env``."""
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    return CheckedSerialEnv(num_envs, [lambda i=i: make_env(task, seed=seed + i, **kwargs)
                                       for i in range(num_envs)])


def set_next_configs(env, configs: list) -> None:
    """Pins the next reset of the first ``len(configs)`` sub-envs of a (transformed)
    ``make_batched_env`` env to ``configs``, one each; an unbatched ``make_env`` env takes
    a list of one."""
    sub_envs = _sub_envs(env)
    if sub_envs is None:
        if len(configs) != 1:
            raise ValueError(f"an unbatched env takes one config, got {len(configs)}")
        set_next_config(env, configs[0])
        return
    if len(configs) > len(sub_envs):
        raise ValueError(f"{len(configs)} configs for {len(sub_envs)} sub-envs")
    for sub_env, config in zip(sub_envs, configs):
        set_next_config(sub_env, config)


class SimulatedOperator:
    """``reshil_envs.SimulatedOperator`` behind the torch operator interface of
    ``reshil.transforms.InterventionTransform``: it watches the task of ``env`` (a
    ``make_env`` environment) and returns a float32 tensor when it takes over."""

    def __init__(self, env, settings: reshil_envs.OperatorSettings | None = None, *,
                 seed: int | None = None) -> None:
        self._operator = reshil_envs.SimulatedOperator(
            composer_env_of(env), settings or reshil_envs.OperatorSettings(), seed=seed)

    def reset(self) -> None:
        self.episode_start_state = self._operator.random_state.get_state()  # as the env's
        self._operator.reset()

    @property
    def random_state(self) -> np.random.RandomState:
        return self._operator.random_state

    def __call__(self, observation, proposed_action: torch.Tensor) -> torch.Tensor | None:
        human = self._operator(None, proposed_action.detach().cpu().double().numpy())
        return None if human is None else torch.as_tensor(human, dtype=torch.float32)


class GymnasiumEnv(gymnasium.Env):
    """A gymnasium view of a task: flat float64 observation (order: ``observation_keys``),
    6-D action in [-1, 1], ``info`` with ``success`` and ``failure_reason``."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(CONTROL_HZ)}

    def __init__(self, task: str, render_mode: Literal["rgb_array"] | None = None,
                 obs: str = "state", image_size: int | tuple[int, int] = 84,
                 **overrides) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self._env = load(task, obs=obs, image_size=image_size, **overrides)
        self._keys = observation_keys(self._env)
        self._images = image_keys(self._env)
        specs = self._env.observation_spec()
        size = sum(int(np.prod(specs[key].shape)) for key in self._keys)
        flat = gymnasium.spaces.Box(-np.inf, np.inf, (size,), np.float64)
        if self._images:  # pixels: {"observation": proprioception, camera: image, ...}
            self.observation_space = gymnasium.spaces.Dict({
                OBSERVATION_KEY: flat,
                **{key: gymnasium.spaces.Box(0, 255, specs[key].shape, np.uint8)
                   for key in self._images}})
        else:
            self.observation_space = flat
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (6,), np.float64)

    @property
    def composer_env(self) -> reshil_envs.Environment:
        return self._env

    def _flatten(self, observation: dict):
        flat = flatten_observation(observation, self._keys)
        if not self._images:
            return flat
        return {OBSERVATION_KEY: flat, **{key: observation[key] for key in self._images}}

    def _info(self) -> dict:
        task = self._env.task
        return {"success": bool(task.success), "failure_reason": FailureReason(task.failure)}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._env.random_state.seed(seed % 2**32)
        timestep = self._env.reset()
        return self._flatten(timestep.observation), self._info()

    def step(self, action):
        timestep = self._env.step(action)
        terminated = timestep.last()
        return (self._flatten(timestep.observation), float(timestep.reward), terminated, False,
                self._info())

    def render(self):
        return self._env.physics.render(height=480, width=640, camera_id="overview")

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None



PolicyName = Literal["expert", "random", "zero"]
POLICY_NAMES: tuple[str, ...] = ("expert", "random", "zero")


class BasePolicyRunner:
    """A frozen base policy (``base:CKPT``) as a numpy policy on the raw composer env."""

    def __init__(self, path: str, env: reshil_envs.Environment, *, task: str) -> None:
        from reshil import base_policy

        self._keys = observation_keys(env)
        checkpoint = base_policy.load_checkpoint(
            path, task=task, observation_dim=sum(
                int(np.prod(s.shape)) for s in env.observation_spec().values()))
        if checkpoint["observation_keys"] != self._keys:
            raise ValueError(f"{path} was trained on observations {checkpoint['observation_keys']}, "
                             f"the env gives {self._keys}")
        self.policy = base_policy.FrozenACTPolicy(checkpoint, num_envs=1)

    def reset(self) -> None:
        self.policy.reset()

    def __call__(self, observation: dict) -> np.ndarray:
        flat = torch.as_tensor(flatten_observation(observation, self._keys), dtype=torch.float32)
        td = self.policy(TensorDict({"observation": flat, "env_index": torch.tensor(0)}))
        return td["action_base"].double().numpy()


class ResidualRunner:
    """A trained run's final policy (``run:RUN_DIR``): its frozen base plus the residual
    actor of ``RUN_DIR/policy.pt``, executing ``clip(a_base + a_res, -1, 1)``."""

    def __init__(self, run_dir: str, env: reshil_envs.Environment, *, task: str) -> None:
        import pathlib

        from reshil.networks import make_residual_actor

        from reshil import files
        from reshil.base_policy import check_state_dict

        path = pathlib.Path(run_dir) / "policy.pt"
        if not path.is_file():
            raise FileNotFoundError(f"{run_dir} holds no policy.pt (is it a training run?)")
        saved = files.load_weights(path, what="run policy")
        if not isinstance(saved, dict) or saved.get("format") != "reshil-residual-1":
            raise ValueError(f"{path} is not a reshil residual policy")
        for name, kind in (("task", str), ("observation_dim", int), ("action_dim", int),
                           ("hidden_sizes", list), ("actor", dict)):
            if not isinstance(saved.get(name), kind):
                raise ValueError(f"{path}: {name!r} is missing or not a {kind.__name__}")
        if saved["task"] != task:
            raise ValueError(f"{run_dir} was trained on {saved['task']!r}, not {task!r}")
        if saved.get("actor_kind") == "gaussian" or saved.get("base_checkpoint") is None:
            # full-policy SAC (hil_serl): no base
            from reshil.networks import make_gaussian_actor

            self.base = None
            self.action_dim = saved["action_dim"]
            self.actor = make_gaussian_actor(saved["observation_dim"], saved["action_dim"],
                                             hidden=saved["hidden_sizes"])
        else:
            if not isinstance(saved["base_checkpoint"], str) or \
                    not isinstance(saved.get("residual_scale"), (int, float)):
                raise ValueError(f"{path}: 'base_checkpoint' and 'residual_scale' must be a "
                                 "path and a number")
            self.base = BasePolicyRunner(saved["base_checkpoint"], env, task=task)
            self.actor = make_residual_actor(saved["observation_dim"], saved["action_dim"],
                                             hidden=saved["hidden_sizes"],
                                             scale=saved["residual_scale"])
        check_state_dict(self.actor, saved["actor"], path)
        self.actor.load_state_dict(saved["actor"])
        self.actor.eval()
        self._keys = observation_keys(env)

    def reset(self) -> None:
        if self.base is not None:
            self.base.reset()

    @torch.no_grad()
    def __call__(self, observation: dict) -> np.ndarray:
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        base = self.base(observation) if self.base is not None else np.zeros(self.action_dim)
        flat = torch.as_tensor(flatten_observation(observation, self._keys), dtype=torch.float32)
        with set_exploration_type(ExplorationType.DETERMINISTIC):  # as the loop evaluates
            td = self.actor(TensorDict(observation=flat,
                                       action_base=torch.as_tensor(base, dtype=torch.float32)))
        residual = td["action_residual"].double().numpy()
        return np.clip(base + residual, -1.0, 1.0)


def make_policy(name: str, env: reshil_envs.Environment, *, seed: int, task: str | None = None
                ) -> Callable[[dict], np.ndarray]:
    """A numpy policy by name: ``expert`` (scripted, privileged), ``random`` (uniform in the
    action box), ``zero`` (stand still), ``base:CKPT`` (a pretrained ACT base policy),
    ``run:RUN_DIR`` (a training run's final base + residual policy)."""
    if name.startswith("run:"):
        return ResidualRunner(name.removeprefix("run:"), env, task=task)
    if name.startswith("base:"):
        return BasePolicyRunner(name.removeprefix("base:"), env, task=task)
    if name == "expert":
        return reshil_envs.make_expert(env)
    if name == "random":
        random_state = np.random.RandomState(seed)
        return lambda observation: random_state.uniform(-1.0, 1.0, 6)
    if name == "zero":
        return lambda observation: np.zeros(6)
    raise ValueError(f"unknown policy {name!r}; valid policies: {', '.join(POLICY_NAMES)}, "
                     "base:CKPT, run:RUN_DIR")


def evaluate(
    task: str,
    policy: str,
    *,
    episodes: int,
    seed: int,
    operator: Literal["sim"] | None = None,
    progress: Callable | None = None,
) -> dict:
    """Runs ``policy`` on ``episodes`` fixed initial configurations of ``task`` (derived
    from ``seed``, the same for every policy) and summarises the results.

    Returns a dict with ``episodes``, ``success_rate``, ``mean_cycle_time_s`` (over
    successful episodes; None if there is none), ``intervention_ratio`` (human steps over
    all steps), ``mean_return``, the count of each failure reason, ``episodes_taken_over``
    (episodes with at least one takeover) and ``takeovers`` (the count of takeovers by the
    reason the operator gave); without an operator the last two are 0 and empty.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if operator not in (None, "sim"):
        raise ValueError(f"operator must be 'sim' or None, got {operator!r}")
    env = load(task, seed=seed)
    act = make_policy(policy, env, seed=seed, task=task)
    human = reshil_envs.SimulatedOperator(env, seed=seed) if operator == "sim" else None
    configs = reshil_envs.evaluation_configs(env, episodes, seed)
    iterator = progress(configs) if progress is not None else configs
    results = [reshil_envs.run_episode(env, act, operator=human, config=c) for c in iterator]
    env.close()
    return summarise(results, task=task, policy=policy, operator=operator, seed=seed)


def render_scene(task: str, *, seed: int, out, size: int = 256) -> dict:
    """Writes one PNG per camera (``overview`` and those of ``obs="pixels"``) at reset and
    at the end of an expert episode from the first evaluation configuration of ``seed``,
    drawn at MuJoCo's default tessellation; returns the episode's outcome and the paths."""
    import pathlib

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
    cameras = {"overview": "overview", **{
        name: int(env.physics.bind(camera).element_id)
        for name, camera in env.task.cameras.items()}}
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
                           progress: Callable[[int, int], None] | None = None) -> dict:
    """Records ``episodes`` successful episodes of the human-like demonstrator.

    Initial configurations come from ``reshil_envs.demonstration_configs(seed)``, apart from
    the evaluation configurations. Failed attempts are discarded (and counted).
    Returns numpy arrays (``observation``, ``action``, ``reward``, ``next_observation``,
    ``terminated``, ``episode``, ``step``) and the run's facts for the metadata.
    ``progress(successes, attempts)`` is called after every attempt.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    settings = settings or reshil_envs.DemonstratorSettings()
    max_attempts = max_attempts or 5 * episodes
    env = load(task, seed=seed)
    keys = observation_keys(env)
    demonstrator = reshil_envs.Demonstrator(env, settings, seed=seed)
    configs = reshil_envs.demonstration_configs(env, seed)
    columns = collections.defaultdict(list)
    attempts = successes = 0
    while successes < episodes:
        if attempts >= max_attempts:
            raise RuntimeError(f"only {successes} of {episodes} demonstrations succeeded in "
                               f"{attempts} attempts on {task}")
        env.task.set_next_initial_config(next(configs))
        timestep = env.reset()
        demonstrator.reset()
        episode = collections.defaultdict(list)
        while not timestep.last():
            action = demonstrator()
            episode["observation"].append(flatten_observation(timestep.observation, keys))
            episode["action"].append(action)
            timestep = env.step(action)
            episode["reward"].append(timestep.reward)
            episode["next_observation"].append(flatten_observation(timestep.observation, keys))
        attempts += 1
        if env.task.success:
            steps = len(episode["action"])
            for name, values in episode.items():
                columns[name].extend(values)
            columns["terminated"].extend([False] * (steps - 1) + [True])
            columns["episode"].extend([successes] * steps)
            columns["step"].extend(range(steps))
            successes += 1
        if progress is not None:
            progress(successes, attempts)
    env.close()
    arrays = {name: np.asarray(values) for name, values in columns.items()}
    return {"arrays": arrays, "observation_keys": keys, "attempts": attempts,
            "settings": dataclasses.asdict(settings)}


def summarise(results: list, **context) -> dict:
    successes = [r for r in results if r.success]
    steps = sum(r.steps for r in results)
    failures = collections.Counter(r.failure.name.lower() for r in results if not r.success)
    takeovers = collections.Counter(reason for r in results for reason in r.takeovers)
    return {
        **context,
        "episodes": len(results),
        "success_rate": len(successes) / len(results),
        "mean_cycle_time_s": (float(np.mean([r.cycle_time_s for r in successes]))
                              if successes else None),
        "intervention_ratio": sum(r.human_steps for r in results) / steps,
        "mean_return": float(np.mean([r.episode_return for r in results])),
        "failures": dict(sorted(failures.items())),
        "episodes_taken_over": sum(bool(r.takeovers) for r in results),
        "takeovers": dict(sorted(takeovers.items())),
    }


__all__ = ["ComposerEnv", "GymnasiumEnv", "INFO_KEYS", "OBSERVATION_KEY", "POLICY_NAMES",
           "SimulatedOperator", "check_task_name", "collect_demonstrations", "composer_env_of",
           "demonstration_configs", "evaluation_configs", "evaluation_generators",
           "flatten_observation", "evaluate",
           "load", "make_batched_env", "make_env", "make_policy", "observation_keys",
           "set_next_config", "set_next_configs", "summarise", "task_names", "workspace"]
