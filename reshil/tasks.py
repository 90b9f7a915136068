"""Our simulated tasks (``reshil_envs``) as TorchRL and gymnasium environments.

With ``reshil.task_tools`` (numpy policies on the raw tasks, ``evaluate``, rendering,
demonstration collection), the only module of ``reshil`` that imports ``reshil_envs``: the
method's components (transforms, buffers, loss, networks) never do, so they run unchanged
on a real robot. This adapter imports no policy.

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

from typing import Callable, Literal

import reshil_envs  # first: it sets MUJOCO_GL=egl, which must precede importing dm_control
from reshil_envs.base import (ACTION_DIM, CONTROL_HZ, SUCCESS_REWARD, FailureReason,
                              validate_action)

import gymnasium  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from dm_control import composer  # noqa: E402
from tensordict import TensorDict, TensorDictBase  # noqa: E402
from torchrl.data import Categorical, Unbounded  # noqa: E402
from torchrl.envs import CatTensors, Compose, SerialEnv, TransformedEnv  # noqa: E402
from torchrl.envs.libs.dm_control import DMControlWrapper  # noqa: E402

from reshil import config as _config  # noqa: E402

# The training clock (budgets in simulated minutes, cycle times, 7 Hz pacing) is the
# tasks' control rate; one number, checked where both are known.
if CONTROL_HZ != _config.CONTROL_HZ:
    raise ImportError(f"reshil_envs steps at {CONTROL_HZ} Hz but reshil.config counts "
                      f"{_config.CONTROL_HZ} Hz")

OBSERVATION_KEY = "observation"
PROPRIOCEPTION_KEY = "proprioception"  # a batched pixel env's flat proprioception, briefly
# written next to the observation, not inside it; "lenient_success" only by a task with a
# looser success criterion beside its own (the vent's: a lid pushed through counts)
INFO_KEYS = ("success", "failure_reason", "lenient_success")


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


def policy_observation_keys(env: composer.Environment, *, encoded: bool) -> list[str]:
    """The entries concatenated into ``"observation"``, in order: ``observation_keys``,
    then with ``encoded`` (a pixel env behind an encoder) each camera's features."""
    from reshil.encoder import feature_key

    cameras = image_keys(env)
    if encoded and not cameras:
        raise ValueError("an encoder needs pixel observations (obs='pixels')")
    return observation_keys(env) + ([feature_key(c) for c in cameras] if encoded else [])


def observation_function(env: composer.Environment, encoder=None
                         ) -> Callable[[dict], np.ndarray]:
    """The flat observation ``make_env`` builds, from a raw env's observation dict: the
    proprioception or state entries, then (with ``encoder``, on a pixel env) each camera's
    features, encoded as ``EncodeImages`` does (the step's cameras as one batch)."""
    keys, cameras = observation_keys(env), image_keys(env)
    if encoder is None:
        return lambda observation: flatten_observation(observation, keys)
    policy_observation_keys(env, encoded=True)  # refuses a state env

    def observe(observation: dict) -> np.ndarray:
        images = torch.from_numpy(np.stack([observation[c] for c in cameras]))
        with torch.no_grad():
            features = encoder(images).numpy()
        return np.concatenate([flatten_observation(observation, keys), features.reshape(-1)])

    return observe


def flatten_observation(observation: dict, keys: list[str]) -> np.ndarray:
    """The flat observation: the entries of ``keys`` concatenated, as ``make_env``'s
    ``CatTensors`` does."""
    return np.concatenate([np.ravel(observation[key]) for key in keys])


class ComposerEnv(DMControlWrapper):
    """``DMControlWrapper`` for ``composer.Environment``.

    The stock wrapper accepts only ``dm_control.rl.control.Environment`` (a type check) and
    seeds through ``env.task._random``, which composer tasks do not have; composer keeps
    its generator on the environment. This subclass changes those two things and adds
    ``success`` and ``failure_reason`` (a ``reshil_envs.FailureReason`` code) to every
    step, and ``lenient_success`` on a task that has a looser criterion beside its own
    (``task.has_lenient_success``: the vent's, where a lid pushed through counts).

    ``float_dtype`` is the dtype of the float observations, the reward and the action
    (float64 by default, as the stock wrapper's). ``make_env`` asks for float32: each
    entry is converted once, in numpy, where a ``DoubleToFloat`` transform would cast
    every entry again in torch (an extra pass of the transform stack per step).

    A step builds its output directly: every observation entry copied into a tensor of
    the spec's dtype and shape, without the per-entry ``spec.encode`` of ``GymLikeEnv``
    (its type dispatch cost more than the copy). The values, keys, dtypes and shapes are
    the stock path's; a test compares them step by step. ``frame_skip`` is refused: a
    task's control step already runs its physics substeps.
    """

    def __init__(self, env=None, *, float_dtype: torch.dtype = torch.float64, **kwargs):
        if not float_dtype.is_floating_point:
            raise ValueError(f"float_dtype must be a floating dtype, got {float_dtype}")
        self._float_dtype = float_dtype
        super().__init__(env=env, **kwargs)

    def _check_kwargs(self, kwargs: dict) -> None:
        env = kwargs.get("env")
        if not isinstance(env, composer.Environment):
            raise TypeError(f"env must be a dm_control composer.Environment, got {type(env)}")
        if self.wrapper_frame_skip != 1:
            raise ValueError("ComposerEnv takes no frame_skip: a task's control step already "
                             f"runs its physics substeps (got frame_skip={self.frame_skip})")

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
        dtype = self._float_dtype
        if dtype != torch.float64:
            for key, spec in list(self.observation_spec.items()):
                if spec.dtype == torch.float64:
                    self.observation_spec[key] = spec.to(dtype)
            self.reward_spec = self.reward_spec.to(dtype)
            self.action_spec = self.action_spec.to(dtype)
        self.observation_spec["success"] = Categorical(
            2, shape=(1,), dtype=torch.bool, device=self.device)
        self.observation_spec["failure_reason"] = Unbounded(
            shape=(1,), dtype=torch.int64, device=self.device)
        self._lenient = bool(env.task.has_lenient_success)
        if self._lenient:
            self.observation_spec["lenient_success"] = Categorical(
                2, shape=(1,), dtype=torch.bool, device=self.device)
        # (numpy dtype, shape) of every entry the composer env observes, for read_obs
        self._entries = {key: (torch.empty((), dtype=spec.dtype).numpy().dtype,
                               tuple(spec.shape))
                         for key, spec in self.observation_spec.items()
                         if key not in INFO_KEYS}

    def read_obs(self, observations) -> dict:
        out = {}
        for key, value in observations.items():
            dtype, shape = self._entries[key]
            # np.array copies: composer may reuse its observation buffers at the next step
            out[key] = torch.from_numpy(np.array(value, dtype=dtype).reshape(shape))
        task = self._env.task
        out["success"] = torch.tensor([task.success])
        out["failure_reason"] = torch.tensor([int(task.failure)])
        if self._lenient:
            out["lenient_success"] = torch.tensor([task.lenient_success])
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        # float64 for the controller, as the stock wrapper's action spec gives it
        action = tensordict.get(self.action_key).detach().cpu().numpy().astype(np.float64)
        observation, reward, terminated, truncated, done, _ = self._output_transform(
            self._env.step(action))
        out = self.read_obs(observation)
        out[self.reward_key] = torch.tensor([0.0 if reward is None else reward],
                                            dtype=self._float_dtype)
        out["done"] = torch.tensor([done])
        out["terminated"] = torch.tensor([terminated])
        out["truncated"] = torch.tensor([truncated])
        return TensorDict(out, batch_size=self.batch_size, device=self.device)


def make_env(
    task: str,
    *,
    seed: int | None = None,
    device: str | torch.device = "cpu",
    obs: str = "state",
    image_size: int | tuple[int, int] = 84,
    encoder=None,
    observation_key: str = OBSERVATION_KEY,
    **overrides,
) -> TransformedEnv:
    """A TorchRL environment for ``task``: float32 observations concatenated into
    ``"observation"`` (order: ``observation_keys``), a float32 6-D action in [-1, 1],
    ``"success"`` and ``"failure_reason"`` next to the observation. With
    ``obs="pixels"``, the camera images too (uint8, ``image_size`` square or (H, W));
    with an ``encoder`` (``reshil.encoder.ResNetEncoder``) as well, each image is
    replaced by its features at every step and ``"observation"`` is the proprioception
    then every camera's features (``policy_observation_keys``), as pixel training uses.

    ``observation_key`` names the flat observation's entry (``make_batched_env`` has its
    sub-envs write proprioception under another name, then encodes the batch).
    ``overrides`` replace fields of the task's settings (e.g. ``time_limit_s=20``).
    """
    raw = load(task, seed=seed, obs=obs, image_size=image_size, **overrides)
    base = ComposerEnv(raw, device=device, float_dtype=torch.float32)
    transforms = []
    if encoder is not None:
        from reshil.encoder import EncodeImages

        transforms.append(EncodeImages(encoder, image_keys(raw)))
    # sort=False: CatTensors sorts keys by default; keep observation_keys' order, the one
    # the gymnasium env and the demonstration datasets use.
    transforms.append(CatTensors(in_keys=policy_observation_keys(raw, encoded=encoder
                                                                 is not None),
                                 out_key=observation_key, sort=False))
    return TransformedEnv(base, Compose(*transforms))


def composer_env_of(env) -> reshil_envs.Environment:
    """The composer environment inside a (transformed) TorchRL env from ``make_env``."""
    base = env.base_env if isinstance(env, TransformedEnv) else env
    if not isinstance(base, ComposerEnv):
        raise TypeError(f"expected an env from reshil.tasks.make_env, got {type(base).__name__}")
    return base._env


def is_task_env(env) -> bool:
    """Whether ``env`` is a (transformed, or batched) env of reshil's tasks, whose
    episodes can be filmed (``reshil.video``)."""
    sub_envs = _sub_envs(env)
    base = sub_envs[0] if sub_envs else env
    base = base.base_env if isinstance(base, TransformedEnv) else base
    return isinstance(base, ComposerEnv)


def first_composer_env(env) -> reshil_envs.Environment:
    """The composer environment of a ``make_env`` env, or of the first sub-env of a
    ``make_batched_env`` env."""
    sub_envs = _sub_envs(env)
    return composer_env_of(sub_envs[0] if sub_envs else env)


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


def make_batched_env(task: str, num_envs: int, *, seed: int = 0, encoder=None, **kwargs
                     ) -> SerialEnv | TransformedEnv:
    """``num_envs`` ``make_env`` envs side by side in a TorchRL ``SerialEnv`` (batch size
    ``[num_envs]``; every action checked before any sub-env steps); sub-env ``i`` is seeded
    ``seed + i``. ``kwargs`` go to ``make_env``.

    With an ``encoder`` (pixel observations), the sub-envs give their images and the
    batch is encoded as one: every sub-env's cameras in one call of the encoder (a larger
    batch costs less per image on a CPU), then ``"observation"`` as ``make_env`` builds
    it. (A convolution may round a larger batch differently in the last bits; at 32 px the
    features came out bitwise equal to one env's.)"""
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    # With an encoder, each sub-env writes its proprioception under its own name: a
    # partial step (some sub-envs done) writes the sub-envs' entries into the batch's, so
    # a sub-env's "observation" may not be another size than the batch's.
    inner = {} if encoder is None else {"observation_key": PROPRIOCEPTION_KEY}
    batched = CheckedSerialEnv(num_envs, [
        lambda i=i: make_env(task, seed=seed + i, **inner, **kwargs) for i in range(num_envs)])
    if encoder is None:
        return batched
    from reshil.encoder import EncodeImages, feature_key

    cameras = [key for key, spec in batched.observation_spec.items()
               if spec.dtype == torch.uint8]
    if not cameras:
        raise ValueError("an encoder needs pixel observations (obs='pixels')")
    return TransformedEnv(batched, Compose(
        EncodeImages(encoder, cameras),
        CatTensors(in_keys=[PROPRIOCEPTION_KEY, *map(feature_key, cameras)],
                   out_key=OBSERVATION_KEY, sort=False)))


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
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float64)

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


__all__ = ["ACTION_DIM", "SUCCESS_REWARD", "ComposerEnv", "GymnasiumEnv", "INFO_KEYS",
           "OBSERVATION_KEY", "SimulatedOperator",
           "check_task_name", "composer_env_of", "demonstration_configs", "evaluation_configs",
           "evaluation_generators", "first_composer_env", "flatten_observation", "is_task_env",
           "load", "make_batched_env",
           "make_env", "observation_function", "observation_keys", "policy_observation_keys",
           "set_next_config", "set_next_configs",
           "task_names", "workspace"]
