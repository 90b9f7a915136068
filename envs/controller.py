"""Relative Cartesian end-effector control: differential IK into the UR5's soft joint servos.

An action is a 6-vector in [-1, 1]: a translation and a rotation vector of the tool centre
point (TCP), both in the world frame, scaled by a per-step maximum. It moves the commanded
TCP pose, which never strays more than ``max_deviation_m`` / ``max_deviation_rad`` from the
measured pose: in free motion the two agree to the tracking lag (<1 mm), so this is the
paper's "relative motion with respect to the current pose". Damped-least-squares IK turns
the commanded pose into joint targets for the position servos.

The servos are soft (``ur5.JOINT_KP``), so the arm is compliant like an impedance-controlled
insertion setup: pressing on a surface builds force over a few steps, up to about stiffness
x ``max_deviation_m`` (tens of newtons), instead of a thousand within one step. Moving the
commanded pose rather than re-anchoring it at the measured pose each step matters: the
joint-space stiffness is coupled, and re-anchoring would turn each step's sideways
deflection into the next step's start, so a pushed peg would walk across a surface.

Every commanded pose goes through ``clamp_target`` before any joint target is computed:
the TCP stays inside the task's workspace box and within ``max_tilt_rad`` of the nominal
orientation, whatever the action asks for.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from . import geometry


@dataclasses.dataclass(frozen=True)
class ControllerSettings:
    """Limits and gains of the Cartesian controller (units in the field names)."""

    max_translation_m: float = 0.01  # per 1/7 s step: 7 cm/s, a brisk SpaceMouse motion
    max_rotation_rad: float = 0.1  # per step: 40 deg/s
    ik_damping: float = 0.02  # DLS damping; keeps steps finite near singularities
    ik_iterations: int = 2  # a 1 cm step converges to <0.01 mm in two iterations
    max_tilt_rad: float = 0.8  # TCP orientation within 46 deg of nominal (safety limit)
    max_deviation_m: float = 0.015  # commanded - measured TCP position: caps contact force
    max_deviation_rad: float = 0.1  # commanded - measured TCP orientation

    def __post_init__(self) -> None:
        for name in ("max_translation_m", "max_rotation_rad", "ik_damping", "max_tilt_rad",
                     "max_deviation_m", "max_deviation_rad"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"{name} must be positive, got {value}")
        if self.ik_iterations < 1:
            raise ValueError(f"ik_iterations must be >= 1, got {self.ik_iterations}")


class CartesianController:
    """Turns normalised 6-D actions into actuator set points for one arm in one physics:
    the Cartesian impedance's set point, or IK joint targets for joint servos.

    Args:
      physics: the composer physics holding the arm.
      arm: the ``UR5`` entity.
      settings: limits and IK gains.
      workspace_low, workspace_high: corners of the box (world frame, metres) the TCP
        target is clamped to.
      nominal_rotation: 3x3 TCP orientation that ``max_tilt_rad`` is measured from.
    """

    def __init__(
        self,
        physics,
        arm,
        *,
        settings: ControllerSettings,
        workspace_low: np.ndarray,
        workspace_high: np.ndarray,
        nominal_rotation: np.ndarray,
    ) -> None:
        self.settings = settings
        self.workspace_low = np.asarray(workspace_low, dtype=float)
        self.workspace_high = np.asarray(workspace_high, dtype=float)
        self.nominal_rotation = np.asarray(nominal_rotation, dtype=float)
        self._model = physics.model.ptr
        self._data = physics.data.ptr
        self._scratch = mujoco.MjData(self._model)  # IK never touches the simulation's data
        self._qpos_adr = _contiguous(physics.bind(arm.joints).qposadr, "qpos")
        self._dof_adr = _contiguous(physics.bind(arm.joints).dofadr, "dof")
        self._site_id = int(physics.bind(arm.tcp_site).element_id)
        self._actuator_ids = _contiguous(physics.bind(arm.actuators).element_id, "actuator")
        self._ctrl_low = physics.model.actuator_ctrlrange[self._actuator_ids, 0].copy()
        self._ctrl_high = physics.model.actuator_ctrlrange[self._actuator_ids, 1].copy()
        self._cartesian = arm.actuation == "cartesian"
        reference = physics.bind(arm.reference_site)
        self._reference_pos = reference.xpos.copy()  # fixed to the base
        self._reference_rot = reference.xmat.reshape(3, 3).copy()
        self._jacp = np.zeros((3, self._model.nv))
        self._jacr = np.zeros((3, self._model.nv))
        self._jac = np.zeros((6, self._dof_adr.stop - self._dof_adr.start))
        self._error = np.zeros(6)
        self._damping_eye = settings.ik_damping ** 2 * np.eye(6)
        self._normal = np.zeros((6, 6))
        self._solution = np.zeros(6)

    def tcp_pose(self, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP position and rotation matrix for the full ``qpos`` (from kinematics, not
        from possibly stale ``site_xpos``)."""
        self._scratch.qpos[:] = qpos
        mujoco.mj_kinematics(self._model, self._scratch)
        return (self._scratch.site_xpos[self._site_id].copy(),
                self._scratch.site_xmat[self._site_id].reshape(3, 3).copy())

    def reset(self) -> None:
        """Anchors the commanded pose at the measured pose and holds it (call at every
        episode start, after placing the arm)."""
        self.commanded_pos, self.commanded_rot = self.tcp_pose(self._data.qpos)
        self._set_ctrl(self.commanded_pos, self.commanded_rot)

    def target_from_action(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The commanded pose after ``action``, clamped: near the measured pose, inside the
        workspace, within the tilt limit."""
        s = self.settings
        measured_pos, measured_rot = self.tcp_pose(self._data.qpos)
        position = self.commanded_pos + action[:3] * s.max_translation_m
        deviation = position - measured_pos
        distance = float(np.linalg.norm(deviation))
        if distance > s.max_deviation_m:
            position = measured_pos + deviation * (s.max_deviation_m / distance)
        rotation = geometry.rotvec_to_matrix(action[3:] * s.max_rotation_rad) @ self.commanded_rot
        deviation_rot = geometry.matrix_to_rotvec(rotation @ measured_rot.T)
        angle = float(np.linalg.norm(deviation_rot))
        if angle > s.max_deviation_rad:
            rotation = geometry.rotvec_to_matrix(
                deviation_rot * (s.max_deviation_rad / angle)) @ measured_rot
        return self.clamp_target(position, rotation)

    def clamp_target(
        self, position: np.ndarray, rotation: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Workspace box on position; at most ``max_tilt_rad`` away from nominal."""
        position = np.clip(position, self.workspace_low, self.workspace_high)
        offset = geometry.matrix_to_rotvec(rotation @ self.nominal_rotation.T)
        angle = np.linalg.norm(offset)
        if angle > self.settings.max_tilt_rad:
            offset *= self.settings.max_tilt_rad / angle
            rotation = geometry.rotvec_to_matrix(offset) @ self.nominal_rotation
        return position, rotation

    def solve_ik(
        self, qpos: np.ndarray, target_pos: np.ndarray, target_rot: np.ndarray,
        iterations: int | None = None, *, kinematics_done: bool = False,
    ) -> np.ndarray:
        """Arm joint angles that bring the TCP to the target, starting from ``qpos``.

        ``kinematics_done`` says the scratch data already holds the kinematics of ``qpos``
        (``tcp_pose`` just ran), which saves one pass on the per-step path.
        """
        scratch = self._scratch
        if not kinematics_done:
            scratch.qpos[:] = qpos
            mujoco.mj_kinematics(self._model, scratch)
        jac = self._jac
        for i in range(iterations or self.settings.ik_iterations):
            if i > 0:
                mujoco.mj_kinematics(self._model, scratch)
            mujoco.mj_comPos(self._model, scratch)
            self._error[:3] = target_pos - scratch.site_xpos[self._site_id]
            self._error[3:] = geometry.matrix_to_rotvec(
                target_rot @ scratch.site_xmat[self._site_id].reshape(3, 3).T)
            mujoco.mj_jacSite(self._model, scratch, self._jacp, self._jacr, self._site_id)
            jac[:3] = self._jacp[:, self._dof_adr]
            jac[3:] = self._jacr[:, self._dof_adr]
            # (J J^T + damping^2 I) x = error by Cholesky: np.linalg.solve costs ~45 us
            # of type checks per call on a 6x6 system.
            np.matmul(jac, jac.T, out=self._normal)
            self._normal += self._damping_eye
            mujoco.mju_cholFactor(self._normal, 0.0)
            mujoco.mju_cholSolve(self._solution, self._normal, self._error)
            scratch.qpos[self._qpos_adr] += jac.T @ self._solution
        return scratch.qpos[self._qpos_adr].copy()

    def apply(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Moves the commanded pose by ``action`` and sets the actuators to it."""
        target_pos, target_rot = self.target_from_action(action)
        self.commanded_pos, self.commanded_rot = target_pos, target_rot
        self._set_ctrl(target_pos, target_rot)
        return target_pos, target_rot

    def _set_ctrl(self, position: np.ndarray, rotation: np.ndarray) -> None:
        """Callers have just run ``tcp_pose`` on the measured qpos, so the scratch data
        holds its kinematics (the IK starts from there)."""
        if self._cartesian:  # the impedance's set point, in its reference frame
            ctrl = np.concatenate([
                self._reference_rot.T @ (position - self._reference_pos),
                geometry.matrix_to_rotvec(self._reference_rot.T @ rotation)])
        else:
            ctrl = self.solve_ik(None, position, rotation, kinematics_done=True)
        self._data.ctrl[self._actuator_ids] = np.clip(ctrl, self._ctrl_low, self._ctrl_high)


def _contiguous(addresses, what: str) -> slice:
    """The arm's joints as a slice of qpos/qvel: cheaper than fancy indexing per step."""
    addresses = np.asarray(addresses)
    if not np.array_equal(addresses, np.arange(addresses[0], addresses[0] + len(addresses))):
        raise ValueError(f"the arm's {what} addresses must be contiguous, got {addresses}")
    return slice(int(addresses[0]), int(addresses[0]) + len(addresses))
