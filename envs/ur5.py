"""A UR5 arm built from primitive geoms, with the real kinematics and link masses.

The kinematic chain follows the Denavit-Hartenberg parameters Universal Robots publish for
the UR5: every link is a body whose hinge turns about its own z axis, and the next link sits
at ``(a_i, 0, d_i)`` rotated by ``alpha_i`` about x. This reproduces the DH forward
kinematics exactly (``dh_forward_kinematics``; tested to 1e-9 m), with no meshes needed.

Two actuations, both gravity compensated:

- ``"cartesian"`` (what the tasks use): a Cartesian impedance at the tool centre point,
  computed by MuJoCo every physics step through site-transmission position actuators:
  stiffness ``CARTESIAN_STIFFNESS`` (diagonal, in the tool-down frame), critical damping.
  This is how real insertion setups run (impedance/admittance control): a misaligned
  contact builds tens of newtons, not a thousand.
- ``"joint"``: a position servo per joint (``JOINT_KP``), for users who bring their own
  joint-space controller. Joint-space compliance is strongly coupled in Cartesian space
  (a vertical push deflects the tool sideways by millimetres), which is why the tasks do not
  use it.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from dm_control import composer, mjcf
from dm_control.composer.observation import observable

# UR5 DH parameters (Universal Robots, "DH parameters for calculations of kinematics and
# dynamics"); metres and radians.
DH_D = (0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823)
DH_A = (0.0, -0.425, -0.39225, 0.0, 0.0, 0.0)
DH_ALPHA = (np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0)
LINK_MASSES_KG = (3.7, 8.393, 2.275, 1.219, 1.219, 0.1879)  # same source as DH
JOINT_NAMES = (
    "shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3",
)
LINK_NAMES = ("shoulder", "upper_arm", "forearm", "wrist_1_link", "wrist_2_link", "wrist_3_link")

# Cartesian impedance at the TCP, in the tool-down frame (x, y, z in N/m; rotations about
# x, y, z in N m/rad). 4 kN/m: a 1 cm position error pushes with 40 N, near the 2-3 kN/m that
# impedance-controlled insertion work runs at, and stiff enough to track a 1 cm step to ~1 mm
# in one 1/7 s control step. The low rotational stiffness lets a chamfer tilt the peg into
# line, as a compliant wrist does.
CARTESIAN_STIFFNESS = (4000.0, 4000.0, 4000.0, 80.0, 80.0, 40.0)
# Critical damping 2 sqrt(K Lambda) for the TCP's effective mass Lambda at the insertion
# pose (measured: 4.0, 7.7, 4.0 kg; 0.38, 0.20, 0.005 kg m^2 in the tool-down frame).
CARTESIAN_DAMPING = (253.0, 351.0, 253.0, 11.0, 8.0, 0.9)
CARTESIAN_FORCE_LIMIT = (150.0, 150.0, 150.0, 20.0, 20.0, 20.0)  # N, N m: safety saturation
# Tool pointing straight down, its x/y axes along the base's y/x: the home pose's TCP frame.
TOOL_DOWN_ROTATION = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])

# Joint servo stiffness (N m / rad) and damping (N m s / rad, critical at the insertion pose)
# for ``actuation="joint"``.
JOINT_KP = (900.0, 900.0, 450.0, 40.0, 40.0, 25.0)
JOINT_KV = (55.0, 75.0, 36.0, 2.1, 1.7, 0.7)
JOINT_ARMATURE = (0.05, 0.05, 0.02, 0.005, 0.005, 0.005)  # kg m^2, reflected rotor inertia
JOINT_RANGE = (-2 * np.pi, 2 * np.pi)  # the UR5's +-360 deg on every joint
JOINT_TORQUE_LIMIT_NM = (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)  # UR5 size 3/1 joints

TOOL_LENGTH_M = 0.15  # flange to the tool centre point between the fingertips
TOOL_MASS_KG = 0.35  # gripper body, carried by the F/T sensor
LINK_RADIUS_M = 0.045  # visual/inertial radius of the arm links


def dh_forward_kinematics(q: np.ndarray) -> np.ndarray:
    """Returns the 4x4 pose of the flange in the base frame for joint angles ``q``."""
    pose = np.eye(4)
    for theta, d, a, alpha in zip(q, DH_D, DH_A, DH_ALPHA):
        ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
        pose = pose @ np.array([
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ])
    return pose


def _link_inertia(mass: float, length: float) -> list[float]:
    """Diagonal inertia of a solid cylinder of radius LINK_RADIUS_M, about its centre."""
    r = LINK_RADIUS_M
    axial = 0.5 * mass * r * r
    transverse = mass * (3 * r * r + length * length) / 12.0
    return [transverse, transverse, max(axial, 1e-4)]


class UR5(composer.Entity):
    """The arm, a simple two-finger gripper, a flange force/torque sensor and a TCP site.

    The gripper is rigid (no gripper action): every task starts with its object grasped and
    attaches it at ``grasp_site`` with ``attach``.
    """

    def _build(self, name: str = "ur5",
               actuation: Literal["cartesian", "joint"] = "cartesian") -> None:
        if actuation not in ("cartesian", "joint"):
            raise ValueError(f"actuation must be 'cartesian' or 'joint', got {actuation!r}")
        self.actuation = actuation
        self._mjcf_root = mjcf.RootElement(model=name)
        default = self._mjcf_root.default
        default.geom.contype = 0  # the arm does not collide; the gripper and object do
        default.geom.conaffinity = 0
        default.geom.rgba = (0.6, 0.65, 0.7, 1.0)
        default.geom.group = 1

        base = self._mjcf_root.worldbody.add("body", name="base")
        base.add("geom", type="cylinder", size=(0.075, 0.04), pos=(0, 0, 0.04),
                 rgba=(0.2, 0.2, 0.25, 1))
        # The frame the Cartesian impedance measures the TCP pose in.
        self._reference_site = base.add(
            "site", name="impedance_reference", size=(0.001,),
            xyaxes=(*TOOL_DOWN_ROTATION[:, 0], *TOOL_DOWN_ROTATION[:, 1]))
        parent = base
        self._joints = []
        self._links = []
        for i in range(6):
            link = parent.add("body", name=LINK_NAMES[i])
            if i > 0:
                link.pos = (DH_A[i - 1], 0.0, DH_D[i - 1])
                link.quat = (np.cos(DH_ALPHA[i - 1] / 2), np.sin(DH_ALPHA[i - 1] / 2), 0, 0)
            link.gravcomp = 1.0
            joint = link.add("joint", name=JOINT_NAMES[i], type="hinge", axis=(0, 0, 1),
                             range=JOINT_RANGE, armature=JOINT_ARMATURE[i], damping=0.5)
            segment = np.array([DH_A[i], 0.0, DH_D[i]])
            length = float(np.linalg.norm(segment))
            link.add("inertial", pos=segment / 2, mass=LINK_MASSES_KG[i],
                     diaginertia=_link_inertia(LINK_MASSES_KG[i], length))
            link.add("geom", type="cylinder", size=(LINK_RADIUS_M, 0.05))  # joint housing
            if length > 1e-6:
                link.add("geom", type="capsule", fromto=(0, 0, 0, *segment),
                         size=(0.8 * LINK_RADIUS_M,))
            self._joints.append(joint)
            self._links.append(link)
            parent = link

        flange = parent.add("body", name="flange", pos=(0, 0, DH_D[5]))
        flange.gravcomp = 1.0
        self._ft_site = flange.add("site", name="ft_sensor", size=(0.01,), rgba=(1, 0, 0, 1))
        self._flange_site = self._ft_site
        gripper = flange.add("body", name="gripper")
        gripper.gravcomp = 1.0
        gripper.add("inertial", pos=(0, 0, 0.06), mass=TOOL_MASS_KG,
                    diaginertia=(4e-4, 4e-4, 2e-4))
        collide = dict(contype=1, conaffinity=1, rgba=(0.25, 0.25, 0.3, 1), group=2)
        gripper.add("geom", name="palm", type="box", size=(0.03, 0.045, 0.04),
                    pos=(0, 0, 0.045), **collide)
        for side in (-1, 1):
            gripper.add("geom", name=f"finger_{'lr'[side > 0]}", type="box",
                        size=(0.012, 0.006, 0.035), pos=(0, side * 0.018, TOOL_LENGTH_M - 0.035),
                        **collide)
        self._tcp_site = gripper.add("site", name="tcp", pos=(0, 0, TOOL_LENGTH_M),
                                     size=(0.005,), rgba=(0, 1, 0, 1))
        self._grasp_site = gripper.add("site", name="grasp", pos=(0, 0, TOOL_LENGTH_M),
                                       size=(0.002,))
        # Two wrist cameras, beside the palm on either side of the finger line, looking at a
        # point 6 cm beyond the fingertips (the grasped object and what it goes into).
        self._wrist_cameras = {
            "wrist_left": gripper.add("camera", name="wrist_left", pos=(-0.06, 0.0, 0.07),
                                      xyaxes=(0, 1, 0, 0.919, 0, -0.394), fovy=70),
            "wrist_right": gripper.add("camera", name="wrist_right", pos=(0.06, 0.0, 0.07),
                                       xyaxes=(0, -1, 0, -0.919, 0, -0.394), fovy=70),
        }

        self._actuators = []
        if actuation == "cartesian":
            for i, axis in enumerate(("x", "y", "z", "rx", "ry", "rz")):
                gear = [0.0] * 6
                gear[i] = 1.0
                self._actuators.append(self._mjcf_root.actuator.add(
                    "position", name=f"impedance_{axis}", site=self._tcp_site,
                    refsite=self._reference_site, gear=gear, kp=CARTESIAN_STIFFNESS[i],
                    kv=CARTESIAN_DAMPING[i], ctrlrange=(-4.0, 4.0),
                    forcerange=(-CARTESIAN_FORCE_LIMIT[i], CARTESIAN_FORCE_LIMIT[i])))
        else:
            for i, joint in enumerate(self._joints):
                self._actuators.append(self._mjcf_root.actuator.add(
                    "position", name=JOINT_NAMES[i], joint=joint, kp=JOINT_KP[i],
                    kv=JOINT_KV[i], ctrlrange=JOINT_RANGE,
                    forcerange=(-JOINT_TORQUE_LIMIT_NM[i], JOINT_TORQUE_LIMIT_NM[i])))
        self._force_sensor = self._mjcf_root.sensor.add(
            "force", name="wrist_force", site=self._ft_site)
        self._torque_sensor = self._mjcf_root.sensor.add(
            "torque", name="wrist_torque", site=self._ft_site)

    def _build_observables(self) -> "UR5Observables":
        return UR5Observables(self)

    @property
    def mjcf_model(self) -> mjcf.RootElement:
        return self._mjcf_root

    @property
    def joints(self) -> list:
        return self._joints

    @property
    def actuators(self) -> list:
        return self._actuators

    @property
    def reference_site(self):
        """Frame of the Cartesian impedance's pose (fixed to the base, tool-down axes)."""
        return self._reference_site

    @property
    def wrist_cameras(self) -> dict:
        """``{"wrist_left": camera, "wrist_right": camera}`` (mjcf elements)."""
        return dict(self._wrist_cameras)

    @property
    def tcp_site(self):
        return self._tcp_site

    @property
    def flange_site(self):
        return self._flange_site

    @property
    def grasp_site(self):
        return self._grasp_site

    @property
    def force_sensor(self):
        return self._force_sensor

    @property
    def torque_sensor(self):
        return self._torque_sensor

    @property
    def wrist_body(self):
        """The body whose subtree the wrist F/T sensor carries (the flange)."""
        return self._ft_site.parent


class UR5Observables(composer.Observables):
    """Proprioception a UR5 controller reports: joint positions and velocities."""

    @composer.observable
    def joint_pos(self) -> observable.MJCFFeature:
        return observable.MJCFFeature("qpos", self._entity.joints)

    @composer.observable
    def joint_vel(self) -> observable.MJCFFeature:
        return observable.MJCFFeature("qvel", self._entity.joints)
