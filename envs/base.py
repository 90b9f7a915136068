"""What every reshil task shares: the stepping environment, the action path and the
task bookkeeping (wrench, jam detection, sparse reward, termination)."""

from __future__ import annotations

import abc
import enum

import mujoco
import numpy as np
from dm_control import composer, mjcf
from dm_control.composer.observation import observable
from dm_env import specs

from . import geometry
from .arena import Workcell
from .controller import CartesianController, ControllerSettings
from .ur5 import UR5

CONTROL_HZ = 7.0  # the paper's control rate
PHYSICS_SUBSTEPS = 28  # 28 x 5.10 ms per control step with implicitfast: peg contact is
# stable (tests/test_ur5.py, tests/test_peg_in_hole.py) at 40 % of the cost of 70 x 2.04 ms
COMPOSER_SUBSTEPS = 2  # composer's loop runs twice per control step, 14 physics steps each
SUCCESS_REWARD = 10.0  # the paper's sparse reward values
FAILURE_REWARD = -2.0
ACTION_DIM = 6
OBSERVATION_MODES = ("state", "pixels")
PROPRIOCEPTION = ("tcp_pose", "wrench")  # with the arm's joint_pos/joint_vel, in both modes
DEFAULT_IMAGE_SIZE = (84, 84)  # height, width


class FailureReason(enum.IntEnum):
    """Why an episode failed; 0 while it has not."""

    NONE = 0
    TIME_LIMIT = 1
    JAM = 2  # contact force above the jam threshold for several consecutive steps
    TASK = 3  # a task-specific failure (wrong order, pushed through, wrong side, ...)


class Environment(composer.Environment):
    """A ``composer.Environment`` that advances many physics steps per composer substep.

    Stock composer calls ``physics.step()`` and two hooks from Python for every physics
    step; the calls alone cost ~15 us each, as much as the physics of this model
    (``benchmarks/env_speed.py`` times both ways). Our tasks have no per-substep hooks, so
    composer's loop runs ``COMPOSER_SUBSTEPS`` times per control step and each pass runs a
    block of physics steps in C. (Two passes rather than one: with a single pass composer's
    observation scheduler takes a slow path that costs ~100 us per step.) A task refuses to
    run under the stock environment (see ``InsertionTask.after_step``).
    """

    def _substep(self, action) -> None:
        task = self._task
        if not isinstance(task, InsertionTask):
            raise TypeError(f"reshil Environment runs InsertionTask tasks, got {type(task)}")
        self._physics.step(task.physics_substeps // COMPOSER_SUBSTEPS)


class InsertionTask(composer.Task, abc.ABC):
    """Base of the UR5 tasks: a grasped object, a Cartesian action, sparse reward.

    ``approach_via_point``: whether the human-like demonstrator may take a detour above the
    goal on its way (``False`` where the path itself is the task, as in cable routing).

    Subclasses build the props, set ``_controller_bounds``, and implement
    ``_initialize_object``, ``_check_success``, ``_check_task_failure`` and
    ``_task_observables``.

    Args:
      time_limit_s: episode length; reaching it is a failure (reward -2), as in the paper.
      jam_force_n: contact force (tared wrist F/T magnitude) counted as jamming.
      jam_steps: consecutive control steps above ``jam_force_n`` that fail the episode.
      controller: Cartesian controller limits.
    """

    approach_via_point = True
    # Whether the task reports a looser success criterion beside its own
    # (``lenient_success``; the vent's counts a lid pushed through the opening).
    has_lenient_success = False

    def __init__(
        self,
        *,
        time_limit_s: float,
        jam_force_n: float,
        jam_steps: int,
        controller: ControllerSettings,
    ) -> None:
        if time_limit_s <= 0:
            raise ValueError(f"time_limit_s must be positive, got {time_limit_s}")
        if jam_force_n <= 0:
            raise ValueError(f"jam_force_n must be positive, got {jam_force_n}")
        if jam_steps < 1:
            raise ValueError(f"jam_steps must be >= 1, got {jam_steps}")
        self._arena = Workcell()
        self._arm = UR5()
        self._arena.attach(self._arm)
        self.time_limit_s = time_limit_s
        self.max_steps = int(round(time_limit_s * CONTROL_HZ))
        self.jam_force_n = jam_force_n
        self.jam_steps = jam_steps
        self.controller_settings = controller
        self._controller: CartesianController | None = None
        self._observables: dict | None = None
        self.observation_mode = "state"
        self.image_size = DEFAULT_IMAGE_SIZE
        self._next_initial_config = None
        self.initial_config = None
        control_timestep = 1.0 / CONTROL_HZ
        self.set_timesteps(control_timestep=control_timestep,
                           physics_timestep=control_timestep / PHYSICS_SUBSTEPS)
        self._arm.observables.joint_pos.enabled = True
        self._arm.observables.joint_vel.enabled = True
        self._reset_episode_state()


    @property
    def physics_steps_per_control_step(self) -> int:
        """Composer's loop granularity: each pass of ``Environment._substep`` runs a block
        of ``physics_substeps // COMPOSER_SUBSTEPS`` physics steps."""
        return COMPOSER_SUBSTEPS

    @property
    def physics_substeps(self) -> int:
        return PHYSICS_SUBSTEPS

    @property
    def root_entity(self) -> Workcell:
        return self._arena

    @property
    def arm(self) -> UR5:
        return self._arm

    @property
    def controller(self) -> CartesianController:
        if self._controller is None:
            raise RuntimeError("the controller exists once an Environment has compiled the task")
        return self._controller

    def action_spec(self, physics) -> specs.BoundedArray:
        return specs.BoundedArray(
            shape=(ACTION_DIM,), dtype=np.float64, minimum=-np.ones(ACTION_DIM),
            maximum=np.ones(ACTION_DIM),
            name="dx,dy,dz,drx,dry,drz (world frame, normalised to the per-step maximum)")

    def configure_observations(self, mode: str = "state",
                               image_size: int | tuple[int, int] = DEFAULT_IMAGE_SIZE) -> None:
        """``"state"``: proprioception and the task's perception features (each task's
        docstring lists them). ``"pixels"``: proprioception and one uint8 ``[H, W, 3]``
        image per camera of ``camera_names``, rendered offscreen. Call before an
        ``Environment`` is built on the task."""
        if mode not in OBSERVATION_MODES:
            raise ValueError(f"obs must be one of {', '.join(OBSERVATION_MODES)}, got {mode!r}")
        if self._observables is not None:
            raise RuntimeError("configure_observations must come before the environment is built")
        size = (image_size, image_size) if isinstance(image_size, int) else tuple(image_size)
        if len(size) != 2 or not all(isinstance(v, int) and 8 <= v <= 1024 for v in size):
            raise ValueError(f"image_size must be an int or (height, width), each in "
                             f"[8, 1024], got {image_size!r}")
        self.observation_mode = mode
        self.image_size = size

    @property
    def cameras(self) -> dict[str, mjcf.Element]:
        """The cameras a pixel observation holds, by observation key: the two wrist
        cameras, and whatever the task adds (``_task_cameras``)."""
        return {**self._arm.wrist_cameras, **self._task_cameras()}

    def _task_cameras(self) -> dict[str, mjcf.Element]:
        return {}

    @property
    def task_observables(self) -> dict:
        if self._observables is None:
            self._observables = self._build_observables()
        return self._observables

    def _build_observables(self) -> dict:
        observables = {
            "tcp_pose": observable.Generic(self._observe_tcp_pose),
            "wrench": observable.Generic(lambda physics: self.wrench.copy()),
        }
        if self.observation_mode == "pixels":
            height, width = self.image_size
            # Rendered once per control step (composer's loop runs COMPOSER_SUBSTEPS passes).
            observables.update({
                name: observable.Generic(CameraImage(camera, height, width),
                                         update_interval=COMPOSER_SUBSTEPS)
                for name, camera in self.cameras.items()})
        else:
            observables.update(self._task_observables())
        for obs in observables.values():
            obs.enabled = True
        return observables


    def set_next_initial_config(self, config) -> None:
        """Use ``config`` for the next reset instead of a random draw (evaluation)."""
        self._next_initial_config = config

    @abc.abstractmethod
    def sample_initial_config(self, random_state: np.random.RandomState):
        """Draws a task-specific initial configuration (a frozen dataclass)."""

    def after_compile(self, physics, random_state) -> None:
        mujoco.mj_kinematics(physics.model.ptr, physics.data.ptr)
        low, high, nominal = self._controller_bounds(physics)
        self._controller = CartesianController(
            physics, self._arm, settings=self.controller_settings,
            workspace_low=low, workspace_high=high, nominal_rotation=nominal)
        self._prepare_wrench_tare(physics)
        self._tcp_site_id = int(physics.bind(self._arm.tcp_site).element_id)
        # Composer evaluates every observable once here to build the specs, before any
        # reset; give them a configuration to read (drawn from a private generator, so the
        # environment's own random stream is untouched).
        self.initial_config = self.sample_initial_config(np.random.RandomState(0))

    def initialize_episode(self, physics, random_state) -> None:
        config = self._next_initial_config
        self._next_initial_config = None
        if config is None:
            config = self.sample_initial_config(random_state)
        self.initial_config = config
        self._reset_episode_state()
        self._initialize_object(physics, config, random_state)
        self.controller.reset()  # hold the new pose before forces are computed
        mujoco.mj_forward(physics.model.ptr, physics.data.ptr)
        self._update_wrench(physics)

    def _reset_episode_state(self) -> None:
        self.steps = 0
        self.success = False
        self.failure = FailureReason.NONE
        self.wrench = np.zeros(6)
        self.jam_counter = 0
        self.last_action = np.zeros(ACTION_DIM)
        self._step_start_time = 0.0

    def set_arm_pose(self, physics, tcp_pos: np.ndarray, tcp_rot: np.ndarray,
                     seed_qpos: np.ndarray) -> None:
        """Puts the arm at rest with its TCP at the given pose (IK from ``seed_qpos``)."""
        joints = physics.bind(self._arm.joints)
        qpos = physics.data.qpos.copy()
        qpos[joints.qposadr] = seed_qpos
        q = self.controller.solve_ik(qpos, tcp_pos, tcp_rot, iterations=50)
        joints.qpos = q
        joints.qvel = 0.0  # the controller holds this pose from its reset()


    def before_step(self, physics, action, random_state) -> None:
        action = validate_action(action)
        self.last_action = np.clip(action, -1.0, 1.0)
        self.controller.apply(self.last_action)
        self._step_start_time = physics.data.ptr.time

    def after_step(self, physics, random_state) -> None:
        elapsed = physics.data.ptr.time - self._step_start_time
        if abs(elapsed - self.control_timestep) > 1e-9:
            raise RuntimeError(
                "a control step advanced the physics by "
                f"{elapsed:.6f} s instead of {self.control_timestep:.6f} s: run reshil tasks "
                "with reshil_envs.Environment (or reshil_envs.load), not composer.Environment")
        self.steps += 1
        self._update_wrench(physics)
        if np.linalg.norm(self.wrench[:3]) > self.jam_force_n:
            self.jam_counter += 1
        else:
            self.jam_counter = 0
        self.success = self._check_success(physics)
        if self.success:
            return
        if self.jam_counter >= self.jam_steps:
            self.failure = FailureReason.JAM
        elif self._check_task_failure(physics):
            self.failure = FailureReason.TASK
        elif self.steps >= self.max_steps:
            self.failure = FailureReason.TIME_LIMIT

    @property
    def lenient_success(self) -> bool:
        """Success, or a task failure that the task's looser criterion counts (only
        meaningful where ``has_lenient_success``)."""
        return self.success or (self.failure == FailureReason.TASK
                                and self._lenient_task_failure())

    def _lenient_task_failure(self) -> bool:
        return False

    def get_reward(self, physics) -> float:
        if self.success:
            return SUCCESS_REWARD
        if self.failure != FailureReason.NONE:
            return FAILURE_REWARD
        return 0.0

    def should_terminate_episode(self, physics) -> bool:
        return self.success or self.failure != FailureReason.NONE

    def get_discount(self, physics) -> float:
        return 0.0 if self.should_terminate_episode(physics) else 1.0


    def _prepare_wrench_tare(self, physics) -> None:
        """The wrist F/T sensor carries the gripper and object; subtract their weight so the
        reading is the contact wrench, as a tared sensor on a real robot reports."""
        body = physics.bind(self._arm.wrist_body)
        self._wrench_body_id = int(body.element_id)
        self._ft_site_id = int(physics.bind(self._arm.flange_site).element_id)
        self._force_adr = int(physics.bind(self._arm.force_sensor).adr)
        self._torque_adr = int(physics.bind(self._arm.torque_sensor).adr)

    def _update_wrench(self, physics) -> None:
        model, data = physics.model.ptr, physics.data.ptr
        rot = data.site_xmat[self._ft_site_id].reshape(3, 3)
        mass = model.body_subtreemass[self._wrench_body_id]
        gravity_load = -mass * model.opt.gravity  # what holding the tool up takes, world
        com_offset = data.subtree_com[self._wrench_body_id] - data.site_xpos[self._ft_site_id]
        force = data.sensordata[self._force_adr:self._force_adr + 3]
        torque = data.sensordata[self._torque_adr:self._torque_adr + 3]
        force_static = rot.T @ gravity_load
        torque_static = rot.T @ _cross(com_offset, gravity_load)
        self.wrench = np.concatenate([force - force_static, torque - torque_static])


    def tcp_pose(self, physics) -> tuple[np.ndarray, np.ndarray]:
        data, i = physics.data.ptr, self._tcp_site_id
        return data.site_xpos[i].copy(), data.site_xmat[i].reshape(3, 3).copy()

    def _observe_target(self, physics) -> np.ndarray:
        """``target_pos``: the goal relative to the TCP as a fixed camera's pose estimate
        gives it, with the configuration's per-episode ``target_error``."""
        goal = self.goal_pose(physics)[0]
        return goal + np.array(self.initial_config.target_error) - self.tcp_pose(physics)[0]

    def _observe_tcp_pose(self, physics) -> np.ndarray:
        position, rotation = self.tcp_pose(physics)
        offset = geometry.matrix_to_rotvec(rotation @ self.controller.nominal_rotation.T)
        return np.concatenate([position, offset])


    @abc.abstractmethod
    def _controller_bounds(self, physics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(workspace_low, workspace_high, nominal TCP rotation) for the controller."""

    @abc.abstractmethod
    def _initialize_object(self, physics, config, random_state) -> None:
        """Places the arm and object for ``config``."""

    @abc.abstractmethod
    def _check_success(self, physics) -> bool:
        ...

    @abc.abstractmethod
    def _check_task_failure(self, physics) -> bool:
        ...

    @abc.abstractmethod
    def _task_observables(self) -> dict:
        ...

    @abc.abstractmethod
    def tool_point(self, physics) -> np.ndarray:
        """The point of the grasped object that the task brings to its goal (world, m)."""

    @abc.abstractmethod
    def goal_pose(self, physics) -> tuple[np.ndarray, np.ndarray]:
        """Where ``tool_point`` goes: position and frame (+z the insertion direction)."""


class CameraImage:
    """Renders one camera as a uint8 ``[H, W, 3]`` image, keeping its renderer.

    dm_control's ``MJCFCamera`` observable goes through ``physics.render``, which builds a
    new ``Camera`` (and its scene) for every image: several times the cost of an image from a
    kept camera (``benchmarks/env_speed.py --obs pixels`` times both).
    """

    def __init__(self, camera: mjcf.Element, height: int, width: int) -> None:
        self._element = camera
        self._size = (height, width)
        self._physics = None
        self._camera = None

    def __call__(self, physics) -> np.ndarray:
        if self._physics is not physics:
            from dm_control.mujoco.engine import Camera  # needs MUJOCO_GL, set by the package
            self._camera = Camera(physics, *self._size,
                                  camera_id=int(physics.bind(self._element).element_id))
            self._physics = physics
        return self._camera.render().copy()


def check_settings(settings, non_negative: tuple[str, ...]) -> None:
    """The checks every task's settings share: the named fields are >= 0, and the start
    box ``start_offset_low`` <= ``start_offset_high`` componentwise."""
    for name in non_negative:
        if getattr(settings, name) < 0:
            raise ValueError(f"{name} must be >= 0, got {getattr(settings, name)}")
    low, high = settings.start_offset_low, settings.start_offset_high
    if not all(lo <= hi for lo, hi in zip(low, high)):
        raise ValueError(f"start_offset_low {low} must be <= start_offset_high {high} "
                         "componentwise")


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3-vector cross product; ``np.cross`` costs ~20 us of axis handling per call."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


def validate_action(action) -> np.ndarray:
    """Rejects an action before it reaches the simulation: a masked or non-real array (its
    hidden or imaginary part would be dropped silently), a wrong shape, or non-finite."""
    if isinstance(action, np.ma.MaskedArray):
        raise ValueError("action is a masked array; pass plain numbers (masked entries "
                         "would be executed as their hidden values)")
    kind = np.asarray(action).dtype.kind
    if kind not in "fiu":
        raise ValueError(f"action must hold real numbers, got dtype "
                         f"{np.asarray(action).dtype}")
    action = np.asarray(action, dtype=np.float64)
    if action.shape != (ACTION_DIM,):
        raise ValueError(
            f"action must have shape ({ACTION_DIM},) (dx, dy, dz, drx, dry, drz), "
            f"got shape {action.shape}")
    if not np.all(np.isfinite(action)):
        raise ValueError(f"action contains NaN or inf and was not executed: {action}")
    return action
