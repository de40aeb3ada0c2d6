"""Rigid-body model of the haptic arm over Pinocchio (method.md items 8 and 9).

The haptic device is a 4-DOF serial arm (joints ``theta_H``) with a 1-DOF gripper lever at its wrist.
Following the paper, the arm's dynamic model treats the gripper as a rigid mass carried by the wrist:
the gripper joint is locked (``pinocchio.buildReducedModel``) at a reference angle, so the lever's mass
and inertia are folded into the last arm link. The resulting model gives, for the arm dynamics

    M(theta) theta_dd + C(theta, theta_dot) theta_dot + G(theta) = tau_H + tau_H,E

(``tau_H`` the servo torque, ``tau_H,E`` the operator's torque), the terms used by the admittance law
(Eq. (12)) and the operator torque observer (Eq. (13)): ``M``, the Christoffel ``C`` (so that
``M_dot = C + C^T``), ``G``, and the position and translational Jacobian of the tooltip ``O_H,E``.

Frames: every vector is expressed in the haptic base frame (the URDF root link, z up; gravity is
``-9.81 e_z`` as Pinocchio's default). Joint angles in rad, velocities in rad/s, torques in N m.

This module reads the URDF once, in :meth:`HapticArmModel.from_spec`; it reads no clock and logs nothing.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from teleopd.errors import ConfigError
from teleopd.types import FloatArray

_REVOLUTE_JOINT_TYPES = frozenset(
    {"JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned"}
)
"""Pinocchio joint models of a bounded 1-DOF revolute joint (a URDF ``revolute`` joint)."""

_ARM_DOF = 4
"""The haptic arm of the paper has four joints (theta_H in R^4)."""


@dataclass(frozen=True)
class HapticModelSpec:
    """Where the haptic arm's URDF is and which of its joints and frames play which role.

    Fields:
        urdf_path: the URDF file (config key ``haptic.urdf``).
        arm_joints: the four arm joints, root to tip, in the URDF's kinematic order; their order is
            the order of every joint vector of the model (``theta_H[i]`` is ``arm_joints[i]``).
        gripper_joint: the revolute joint of the gripper lever; locked in the arm model.
        tip_frame: the frame whose origin is the tooltip ``O_H,E`` (the point the operator holds).
        gripper_lock_rad: the gripper angle at which the lever is frozen into the arm model (rad); it must
            lie within the gripper joint's limits. The lever's mass is small, so the choice matters little.
    """

    urdf_path: Path
    arm_joints: tuple[str, str, str, str] = ("j1", "j2", "j3", "j4")
    gripper_joint: str = "gripper"
    tip_frame: str = "tip"
    gripper_lock_rad: float = 0.0


class HapticArmModel:
    """M, C, G, forward kinematics and Jacobian of the 4-DOF haptic arm (gripper locked as a rigid mass).

        Build it with :meth:`from_spec`. Every method takes ``q_rad`` (4,) float64 joint angles in rad (and
        ``v_rad_s`` (4,) rad/s where needed), in the order of ``HapticModelSpec.arm_joints``, and returns
        new arrays that later calls do not overwrite. A NaN input gives NaN outputs (no exception): the laws
        that consume them hold their state on NaN. Inputs must be float64 numpy arrays: a wrong shape raises
    ValueError and a list raises Boost.Python.ArgumentError (both from Pinocchio).

        The only mutable state is Pinocchio's scratch buffer (``pinocchio.Data``), which every call overwrites
        before reading; the instance is therefore not thread-safe: give each thread (for example the
        simulator's plant and the control task) its own instance.

        Hot loop: :meth:`dynamics` and :meth:`kinematics` are the calls meant for every tick (together about
        10 us with Pinocchio 4.1 on the 2-core development machine). The other methods are for tests, the
        simulator and tools.
    """

    def __init__(
        self,
        model: pin.Model,
        tip_frame_id: int,
        gripper_lower_rad: float,
        gripper_upper_rad: float,
        gripper_inertia_kg_m2: float,
    ) -> None:
        """Wrap an already reduced, validated Pinocchio model; use :meth:`from_spec` instead."""
        self._model = model
        self._data = model.createData()
        self._tip_frame_id = int(tip_frame_id)
        self._nv = int(model.nv)
        lower: FloatArray = np.array(model.lowerPositionLimit, dtype=np.float64)
        upper: FloatArray = np.array(model.upperPositionLimit, dtype=np.float64)
        lower.flags.writeable = False
        upper.flags.writeable = False
        self._lower = lower
        self._upper = upper
        self._gripper_lower_rad = float(gripper_lower_rad)
        self._gripper_upper_rad = float(gripper_upper_rad)
        self._gripper_inertia_kg_m2 = float(gripper_inertia_kg_m2)
        self._world_aligned = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_spec(cls, spec: HapticModelSpec) -> HapticArmModel:
        """Read the URDF, lock the gripper joint and check that the arm is the 4-DOF arm the spec names.

        Raises:
            ConfigError: the file is missing or unreadable, is not well-formed XML or not a URDF; a named
                joint or frame is missing; an arm joint or the gripper joint is not a bounded revolute
                joint; the URDF has other movable joints; ``arm_joints`` are not in kinematic order;
                a joint's limits are empty; ``gripper_lock_rad`` is outside the gripper limits; or the
                inertias give a mass matrix that is not positive definite. Every message names the file.
        """
        path = Path(spec.urdf_path)
        where = f"haptic arm URDF {path}"
        try:
            xml_text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(
                [f"{where}: cannot read the file ({exc.strerror or exc}); expected a URDF file"]
            ) from exc
        try:
            root = ET.fromstring(xml_text)
        except ET.ParseError as exc:
            raise ConfigError(
                [f"{where}: not well-formed XML ({exc}); expected a URDF <robot> document"]
            ) from exc
        if root.tag != "robot":
            raise ConfigError([f"{where}: the root element is <{root.tag}>; expected <robot>"])
        try:
            full = pin.buildModelFromXML(xml_text)
        except (ValueError, RuntimeError) as exc:
            raise ConfigError(
                [f"{where}: Pinocchio rejected the URDF ({exc}); expected a valid URDF"]
            ) from exc

        problems: list[str] = []
        names = [str(n) for n in full.names]
        wanted = [*spec.arm_joints, spec.gripper_joint]
        for role, joint_name in [
            *(("arm_joints", j) for j in spec.arm_joints),
            ("gripper_joint", spec.gripper_joint),
        ]:
            if joint_name not in names:
                problems.append(
                    f"{where}: {role} names joint '{joint_name}', which the URDF does not have "
                    f"(movable joints: {', '.join(names[1:]) or 'none'})"
                )
        if len(set(wanted)) != len(wanted):
            problems.append(
                f"{where}: arm_joints and gripper_joint must be five distinct joints; found {wanted}"
            )
        if not full.existFrame(spec.tip_frame):
            problems.append(f"{where}: tip_frame '{spec.tip_frame}' is not a link or frame of the URDF")
        if problems:
            raise ConfigError(problems)

        for joint_name in wanted:
            joint = full.joints[full.getJointId(joint_name)]
            if joint.shortname() not in _REVOLUTE_JOINT_TYPES or joint.nq != 1 or joint.nv != 1:
                problems.append(
                    f"{where}: joint '{joint_name}' is a {joint.shortname()}; "
                    "expected a bounded revolute joint"
                )
        extra = [n for n in names[1:] if n not in wanted]
        if extra:
            problems.append(
                f"{where}: movable joints {extra} are neither arm_joints nor gripper_joint; "
                "expected exactly the four arm joints and the gripper joint (make the others fixed)"
            )
        if problems:
            raise ConfigError(problems)

        gripper_id = full.getJointId(spec.gripper_joint)
        g_q = full.joints[gripper_id].idx_q
        g_v = full.joints[gripper_id].idx_v
        gripper_lower = float(full.lowerPositionLimit[g_q])
        gripper_upper = float(full.upperPositionLimit[g_q])
        if not gripper_lower <= spec.gripper_lock_rad <= gripper_upper:
            problems.append(
                f"{where}: gripper_lock_rad = {spec.gripper_lock_rad} is outside the limits of joint "
                f"'{spec.gripper_joint}' [{gripper_lower}, {gripper_upper}]"
            )
        for joint_name in wanted:
            idx = full.joints[full.getJointId(joint_name)].idx_q
            lo, hi = float(full.lowerPositionLimit[idx]), float(full.upperPositionLimit[idx])
            if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
                problems.append(
                    f"{where}: joint '{joint_name}' has limits [{lo}, {hi}]; expected finite lower < upper"
                )
        if problems:
            raise ConfigError(problems)

        q_ref = pin.neutral(full)
        q_ref[g_q] = spec.gripper_lock_rad
        # J_g of the paper: inertia of everything distal to the gripper joint about its axis, i.e. the
        # diagonal entry of the full model's joint-space inertia at that joint.
        m_full = pin.crba(full, full.createData(), q_ref)
        gripper_inertia = float(m_full[g_v, g_v])

        reduced = pin.buildReducedModel(full, [gripper_id], q_ref)
        reduced_names = [str(n) for n in reduced.names][1:]
        if reduced_names != list(spec.arm_joints):
            raise ConfigError(
                [
                    f"{where}: arm_joints {list(spec.arm_joints)} are not in the URDF's kinematic order "
                    f"{reduced_names}; list them root to tip"
                ]
            )
        if reduced.nv != _ARM_DOF:  # pragma: no cover - implied by the checks above
            raise ConfigError([f"{where}: the arm model has {reduced.nv} DOF; expected {_ARM_DOF}"])

        tip_id = int(reduced.getFrameId(spec.tip_frame))
        model = cls(reduced, tip_id, gripper_lower, gripper_upper, gripper_inertia)
        eig = np.linalg.eigvalsh(model.mass_matrix(np.zeros(_ARM_DOF)))
        if not (np.all(np.isfinite(eig)) and eig[0] > 0.0):
            raise ConfigError(
                [
                    f"{where}: the link inertias give a mass matrix with eigenvalues {eig.tolist()} at the "
                    "zero pose; expected positive definite (check every <inertial> of the arm)"
                ]
            )
        return model

    # ------------------------------------------------------------------ constants

    @property
    def nv(self) -> int:
        """Number of arm joints (4)."""
        return self._nv

    @property
    def joint_lower_rad(self) -> FloatArray:
        """Lower limits of the four arm joints from the URDF (4,), rad (read-only array)."""
        return self._lower

    @property
    def joint_upper_rad(self) -> FloatArray:
        """Upper limits of the four arm joints from the URDF (4,), rad (read-only array)."""
        return self._upper

    @property
    def gripper_lower_rad(self) -> float:
        """Lower limit of the gripper joint from the URDF, rad."""
        return self._gripper_lower_rad

    @property
    def gripper_upper_rad(self) -> float:
        """Upper limit of the gripper joint from the URDF, rad."""
        return self._gripper_upper_rad

    @property
    def gripper_inertia_kg_m2(self) -> float:
        """``J_g`` of the paper: inertia of the gripper lever (and what it carries) about its axis, kg m^2."""
        return self._gripper_inertia_kg_m2

    # ------------------------------------------------------------------ dynamics

    def mass_matrix(self, q_rad: FloatArray) -> FloatArray:
        """``M(theta)`` (4, 4), kg m^2, symmetric positive definite. Hot-loop safe."""
        m: FloatArray = pin.crba(self._model, self._data, q_rad)
        return m

    def coriolis_matrix(self, q_rad: FloatArray, v_rad_s: FloatArray) -> FloatArray:
        """``C(theta, theta_dot)`` (4, 4), N m s: the Christoffel-symbol Coriolis matrix.

        ``C theta_dot`` is the Coriolis and centrifugal torque, and ``M_dot = C + C^T`` (so
        ``M_dot - 2 C`` is skew-symmetric), which the exact momentum observer (Eq. (13)) relies on.
        Hot-loop safe.
        """
        c: FloatArray = pin.computeCoriolisMatrix(self._model, self._data, q_rad, v_rad_s)
        return c

    def gravity(self, q_rad: FloatArray) -> FloatArray:
        """``G(theta)`` (4,), N m: the joint torque that holds the arm still against gravity (= dU/dq)."""
        g: FloatArray = pin.computeGeneralizedGravity(self._model, self._data, q_rad)
        return g

    def dynamics(self, q_rad: FloatArray, v_rad_s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(M, C, G)`` at one state, for the hot loop (see the single-term methods for units)."""
        model, data = self._model, self._data
        m: FloatArray = pin.crba(model, data, q_rad)
        c: FloatArray = pin.computeCoriolisMatrix(model, data, q_rad, v_rad_s)
        g: FloatArray = pin.computeGeneralizedGravity(model, data, q_rad)
        return m, c, g

    def potential_energy(self, q_rad: FloatArray) -> float:
        """Gravitational potential energy of the arm (gripper included), J, zero at base height."""
        return float(pin.computePotentialEnergy(self._model, self._data, q_rad))

    def kinetic_energy(self, q_rad: FloatArray, v_rad_s: FloatArray) -> float:
        """Kinetic energy ``0.5 v^T M v`` of the arm, J."""
        return float(pin.computeKineticEnergy(self._model, self._data, q_rad, v_rad_s))

    def forward_dynamics(self, q_rad: FloatArray, v_rad_s: FloatArray, tau_nm: FloatArray) -> FloatArray:
        """``theta_dd`` (4,), rad/s^2, solving ``M theta_dd + C theta_dot + G = tau`` (ABA).

        ``tau_nm`` is the total joint torque (servo plus operator). The URDF's joint damping and friction
        are not modelled here (nor in M, C, G). For tests and the simulator.
        """
        a: FloatArray = pin.aba(self._model, self._data, q_rad, v_rad_s, tau_nm)
        return a

    def tick_terms(
        self, q_rad: FloatArray, v_rad_s: FloatArray
    ) -> tuple[list[list[float]], list[list[float]], list[float], list[float], list[list[float]]]:
        """Everything one haptic tick needs, as plain-float (nested) lists, in one call.

        ``(M rows (4x4) kg m^2, C rows (4x4) N m s, G (4) N m, tip position (3) m, tip Jacobian rows
        (3x4) m/rad)``: the values of :meth:`dynamics` and :meth:`kinematics` (the same Pinocchio calls,
        in the same order), without their intermediate arrays, for the haptic core's plain-float laws.
        Hot-loop safe.
        """
        model, data, frame_id = self._model, self._data, self._tip_frame_id
        m: list[list[float]] = pin.crba(model, data, q_rad).tolist()
        c: list[list[float]] = pin.computeCoriolisMatrix(model, data, q_rad, v_rad_s).tolist()
        g: list[float] = pin.computeGeneralizedGravity(model, data, q_rad).tolist()
        j6 = pin.computeFrameJacobian(model, data, q_rad, frame_id, self._world_aligned)
        tip: list[float] = pin.updateFramePlacement(model, data, frame_id).translation.tolist()
        return m, c, g, tip, j6[:3].tolist()

    # ------------------------------------------------------------------ kinematics

    def tip_position(self, q_rad: FloatArray) -> FloatArray:
        """Position of the tooltip ``O_H,E`` in the haptic base frame (3,), m."""
        return self.kinematics(q_rad)[0]

    def tip_jacobian(self, q_rad: FloatArray) -> FloatArray:
        """Translational Jacobian of ``O_H,E`` (3, 4), m/rad: ``p_dot = J theta_dot`` in the base frame."""
        return self.kinematics(q_rad)[1]

    def kinematics(self, q_rad: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``(tip position (3,) m, tip Jacobian (3, 4) m/rad)`` in the base frame, one pass. Hot-loop safe."""
        model, data, frame_id = self._model, self._data, self._tip_frame_id
        j6: FloatArray = pin.computeFrameJacobian(model, data, q_rad, frame_id, self._world_aligned)
        # computeFrameJacobian has placed the joints at q; updateFramePlacement recomputes the same
        # oMf[tip] from them and returns it directly (reading data.oMf[tip] through its Python proxy costs
        # twice as much). Its .translation is a view into Pinocchio's buffer: copy it.
        tip = pin.updateFramePlacement(model, data, frame_id)
        p: FloatArray = np.array(tip.translation, dtype=np.float64)
        return p, j6[:3].copy()
