"""The simulated world of the plug-pulling experiment, which teleopd's simulated devices read and command.

One ``World`` holds the UAM (translational plant of paper Eq. (3), PX4-like rate and thrust lags, Euler
kinematics), its arm servos, the breakaway plug, the haptic arm (URDF forward dynamics with servos), the
scripted operator, the mocap and the autopilot's attitude sensing. It is independent of teleopd's
controller code (it imports only teleopd.errors and teleopd.types).

Time: ``advance_to(t)`` integrates on a fixed grid of ``physics_step_s`` up to the last grid point <= t
and then sets the world clock ``t_s`` to t. Commands are held (zero-order) and take effect from the next
physics step. Sensors read the physical state at the last grid point. Results depend only on the seed,
the parameters and the sequence of (time, command) pairs, not on how the calls to ``advance_to`` are cut.

Order inside one physics step at t_n: mocap captures due at or before t_n; the operator (every
``update_period_s``); the plug (capture, force, break) from the gripper state at t_n; then the haptic arm
(every ``sim.haptic.step_multiple`` steps, with that multiple of dt, ending on the grid), the UAM arm and
the UAM are stepped to t_n + dt with that plug force held.

Not modelled (on purpose; say so before relying on it): the UAM's rotational dynamics (the body rates
follow their setpoint through a first-order lag, as if PX4's rate loop were ideal), moments of the plug
force (it acts at the centre of mass), the arm's reaction on the vehicle, contact with the socket stand
(only the plug link pushes back), rotor drag and ground effect beyond the linear drag, battery sag, and
any bus or network latency (the mock and emulated drivers add those).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers.sim.haptic import HapticArm
from drivers.sim.mocap import Mocap, MocapSample
from drivers.sim.operator import Operator
from drivers.sim.params import SimParams
from drivers.sim.plug import Plug
from drivers.sim.uam import UamArm, UamPlant
from teleopd.types import FloatArray, fast_frozen_init

__all__ = ["MocapSample", "Truth", "TruthSample", "World"]

_GRID_EPS = 1e-9
"""Tolerance [in steps] when rounding a requested time onto the physics grid (float noise of n * dt)."""


def _floats(values: FloatArray) -> list[float]:
    """The elements of a 1-D array (or any sequence of numbers) as a new list of Python floats."""
    if isinstance(values, np.ndarray) and values.dtype == np.float64 and values.ndim == 1:
        out: list[float] = values.tolist()
        return out
    return [float(x) for x in values]


def _ro(values: list[float] | tuple[float, ...]) -> FloatArray:
    arr = np.array(values, dtype=np.float64)
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True, eq=False)
class Truth:
    """Ground truth of the world for tests, plots and metrics (not a sensor: no noise, no delay).

    t_s: time of the physical state [s] (a whole number of physics steps, <= World.t_s).
    p_m, v_m_s: UAM centre of mass position [m] and velocity [m/s] in W.
    euler_rad: [roll, pitch, yaw] (ZYX) of the UAM body. thrust_n: applied collective thrust [N].
    f_ext_n: plug force on the UAM [N, W] applied over the last step (zero unless attached).
    attached: the plug is held by the gripper. t_attach_s / t_release_s: when it was captured / came out.
    gripper_m: gripper point in W [m]. operator_phase: one of drivers.sim.operator.PHASES.
    operator_intent_m: the operator's intended haptic tip displacement p_H* [m, haptic base frame].
    haptic_tip_displacement_m: actual p_H [m, haptic base frame].
    nan_commands: commands ignored because they held a NaN or an infinity (all actuators).
    on_ground: the UAM rests on the ground plane.
    Arrays are read-only.
    """

    t_s: float
    p_m: FloatArray
    v_m_s: FloatArray
    euler_rad: FloatArray
    f_ext_n: FloatArray
    attached: bool
    t_release_s: float | None
    gripper_m: FloatArray
    operator_phase: str
    thrust_n: float
    nan_commands: int
    t_attach_s: float | None
    operator_intent_m: FloatArray
    haptic_tip_displacement_m: FloatArray
    on_ground: bool


@fast_frozen_init
@dataclass(frozen=True, eq=False)
class TruthSample:
    """The few ground-truth values recorded at the control rate (fields as in :class:`Truth`).

    Cheap to take (two small arrays, no kinematics), unlike the full :class:`Truth`. Arrays are read-only.
    """

    t_s: float
    p_m: FloatArray
    f_ext_n: FloatArray
    attached: bool
    t_release_s: float | None
    operator_phase: str


class World:
    """The simulated world. Not thread-safe: one owner calls it (the mock drivers over virtual time)."""

    def __init__(
        self,
        params: SimParams,
        seed: int,
        haptic_urdf: Path,
        hover_position_m: FloatArray | None = None,
        simulate_haptic: bool = True,
    ):
        """Start as ``sim.autopilot.start`` says: ``air_offboard``, in hover at ``sim.uam.start_position_m``,
        level, at rest, thrust = m_true g; ``ground``, landed at the ground height under its x, y, motors
        off, with the person holding the device without intent until :meth:`note_controller_up` (teleopd's
        OFFBOARD flight begins). ``hover_position_m`` given: in hover there whatever the start. UAM arm at
        ``start_rad``; haptic arm at ``home_rad`` at rest, torque as
        ``torque_enabled_at_start``; operator in ``hover``; time 0. ``seed`` drives every noise source
        (independent streams for the operator tremor, haptic effort, attitude sensing and mocap).

        ``simulate_haptic=False``: the haptic arm and the operator holding it are not integrated (their
        state stays at the start): for a daemon whose haptic bus is a real device or an emulator with a
        world of its own, so that nobody pays for physics nobody reads."""
        self.params = params
        dt = params.physics_step_s
        self._dt = dt
        self._n = 0
        self._t_s = 0.0
        # (spawn(5)'s first four children are spawn(4)'s: adding the IMU's stream moved no other noise)
        streams = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(5)]
        rng_operator, rng_haptic, rng_attitude, rng_mocap, rng_imu = streams
        start = np.asarray(
            params.uam.start_position_m if hover_position_m is None else hover_position_m, dtype=np.float64
        )
        if start.shape != (3,) or not np.all(np.isfinite(start)):
            raise ValueError(f"hover_position_m: found {hover_position_m!r}, expected 3 finite numbers")
        on_ground = hover_position_m is None and params.autopilot.start == "ground"
        self.uam = UamPlant(params.uam, params.gravity_m_s2, dt, start, on_ground=on_ground)
        self.arm = UamArm(params.uam_arm, dt)
        self.plug = Plug(params.plug)
        self._haptic_every = params.haptic.step_multiple
        self.haptic = HapticArm(
            params.haptic, haptic_urdf, params.gravity_m_s2, dt * self._haptic_every, rng_haptic
        )
        self.operator = Operator(params.operator, rng_operator)
        if on_ground:
            self.operator.wait_for_start()  # the person waits while the vehicle takes off
        self.mocap = Mocap(params.mocap, rng_mocap)
        self._rng_attitude = rng_attitude
        self._attitude_noise_rad = params.uam.attitude_noise_rad
        self._attitude_noise_step = -1
        self._attitude_noise: list[float] = [0.0, 0.0, 0.0]
        self._attitude_noise_block: list[list[float]] = []
        self._attitude_noise_i = 0
        self._rng_imu = rng_imu
        self._imu_noise: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._imu_noise_t_s: float | None = None
        self._operator_every = max(1, round(params.operator.update_period_s / dt))
        self._rx, self._ry, self._rz = params.uam_arm.gripper_offset_body_m
        self.nan_commands = 0
        self.simulate_haptic = simulate_haptic
        self.catch_up_autopilot: Callable[[float], None] | None = None
        """Set by the in-process autopilot when ``sim.faults`` has a stall (drivers.mock.sim_devices):
        the other devices call it with the time before they advance the world, so PX4 steps through
        the window at its own rate. None: nothing to call."""
        # The sample captured at t = 0 exists before any advance: with ``mocap.latency_s`` 0 it arrives
        # at once, and a consumer waiting for it at t = 0 would otherwise wait on a world that
        # ``advance_to(0)`` never moves (a virtual-time spin). Same pose and noise draw as when the first
        # advance captured it.
        self._capture(0.0)

    # ---- time -------------------------------------------------------------------------------------

    @property
    def t_s(self) -> float:
        """World clock [s]: the latest time given to ``advance_to``."""
        return self._t_s

    def advance_to(self, t_s: float) -> None:
        """Integrate up to ``t_s`` [s] on the fixed physics grid; no-op if t_s <= the world clock.

        Deterministic for a given seed and command sequence. Cost: ~25 us of wall time per physics step
        on the project machine (20 s of world in ~0.5 s) with constant commands.
        """
        if not t_s > self._t_s:
            return
        dt = self._dt
        n_target = math.floor(t_s / dt + _GRID_EPS)
        uam = self.uam
        arm = self.arm
        plug = self.plug
        haptic = self.haptic
        operator = self.operator
        mocap = self.mocap
        every = self._operator_every if self.simulate_haptic else 0
        haptic_every = self._haptic_every if self.simulate_haptic else 0
        rx = self._rx
        ry = self._ry
        rz = self._rz
        n = self._n
        while n < n_target:
            t_n = n * dt
            while mocap.next_capture_s <= t_n:
                self._capture(t_n)
            operator_due = every != 0 and n % every == 0
            # The operator changes only the haptic arm's hand inputs (not the UAM arm, not the plug),
            # so whether the plug updates can be decided before the operator runs.
            closed = arm.q[2] >= arm.closed_rad
            plug_due = plug.attached or (closed and not plug.released)
            if operator_due or plug_due:  # the gripper point is needed only then
                cy = uam.cy
                sy = uam.sy
                ox = cy * rx - sy * ry
                oy = sy * rx + cy * ry
                gx = uam.px + ox
                gy = uam.py + oy
                gz = uam.pz + rz
                gvx = uam.vx - uam.yaw_dot * oy
                gvy = uam.vy + uam.yaw_dot * ox
                gvz = uam.vz
                if operator_due:
                    operator.update(t_n, haptic, plug, uam.yaw, (gx, gy, gz), (gvx, gvy, gvz))
                if plug_due:
                    plug.update(t_n, gx, gy, gz, gvx, gvy, gvz, closed)
            if haptic_every and (n + 1) % haptic_every == 0:
                haptic.step()
            arm.step()
            uam.step(plug.fx, plug.fy, plug.fz)
            n += 1
        self._n = n
        t_phys = n * dt
        while mocap.next_capture_s <= t_s:
            self._capture(t_phys)
        self._t_s = t_s

    def _capture(self, t_state_s: float) -> None:
        uam = self.uam
        back = self.mocap.next_capture_s - t_state_s
        self.mocap.capture(
            uam.px + uam.vx * back,
            uam.py + uam.vy * back,
            uam.pz + uam.vz * back,
            uam.roll + uam.roll_dot * back,
            uam.pitch + uam.pitch_dot * back,
            uam.yaw + uam.yaw_dot * back,
        )

    # ---- actuators (held until changed) -----------------------------------------------------------

    def _finite(self, *values: float) -> bool:
        # A finite sum proves every value finite; an infinite one may be an overflow: look closer.
        if math.isfinite(sum(values)) or all(math.isfinite(v) for v in values):
            return True
        self.nan_commands += 1
        return False

    def command_uam(self, body_rate_d_rad_s: FloatArray, thrust_n: float) -> None:
        """Body-rate setpoint [rad/s, body x/y/z] and collective thrust [N, clamped to [0, thrust_max_n]].

        A NaN or infinity anywhere: the whole command is ignored (the previous one is kept) and counted.
        The values are copied: the caller may reuse its arrays.
        """
        wx, wy, wz = _floats(body_rate_d_rad_s)
        thrust = float(thrust_n)
        if self._finite(wx, wy, wz, thrust):
            self.uam.command(wx, wy, wz, thrust)

    def hold_operator(self) -> None:
        """The person hovers with hands on the device until :meth:`note_controller_up` (``teleopd
        emulate``: the world starts before the daemon; without this the person would already be
        reaching for the socket, device displaced, when the daemon takes its start pose as home)."""
        self.operator.wait_for_start()

    def note_controller_up(self, t_s: float) -> None:
        """The controller flies the UAM from ``t_s`` [s] on (the autopilot's first control step in OFFBOARD
        under its setpoints):
        a held person starts the scenario (``hover_duration_s``, then the approach). Idempotent."""
        self.operator.start(t_s)

    def command_uam_arm(self, goal_rad: FloatArray) -> None:
        """Goal positions [rad] of arm joint 1, arm joint 2 and the gripper (closing = increasing)."""
        g0, g1, g2 = _floats(goal_rad)
        if self._finite(g0, g1, g2):
            self.arm.command((g0, g1, g2))

    def command_haptic(self, goal_rad: FloatArray, gripper_goal_rad: float) -> None:
        """Goal positions [rad] of haptic joints j1..j4 (``sim.haptic.arm_joint_names`` order) and lever."""
        goals = _floats(goal_rad)
        if len(goals) != 4:
            raise ValueError(f"command_haptic: found {len(goals)} goals, expected 4")
        g0, g1, g2, g3 = goals
        gg = float(gripper_goal_rad)
        if math.isfinite(g0 + g1 + g2 + g3 + gg) or self._finite(g0, g1, g2, g3, gg):
            self.haptic.command(goals, gg)

    def set_haptic_torque(self, enabled: bool) -> None:
        """Torque Enable of all five haptic servos (off: zero torque, integrators cleared)."""
        self.haptic.set_torque(enabled)

    # ---- sensors ----------------------------------------------------------------------------------

    def uam_attitude(self) -> tuple[FloatArray, FloatArray]:
        """(Euler [roll, pitch, yaw] rad with seeded noise ``sim.uam.attitude_noise_rad``, true body rates
        rad/s). The noise is drawn once per physics step, so reads at one instant agree."""
        if self._attitude_noise_step != self._n:
            # Drawn in blocks of 256 steps: the same stream as one standard_normal(3) per step.
            if self._attitude_noise_i >= len(self._attitude_noise_block):
                block = self._rng_attitude.standard_normal((256, 3)) * self._attitude_noise_rad
                self._attitude_noise_block = block.tolist()
                self._attitude_noise_i = 0
            self._attitude_noise = self._attitude_noise_block[self._attitude_noise_i]
            self._attitude_noise_i += 1
            self._attitude_noise_step = self._n
        u = self.uam
        n0, n1, n2 = self._attitude_noise
        return np.array((u.roll + n0, u.pitch + n1, u.yaw + n2)), np.array((u.wx, u.wy, u.wz))

    def uam_specific_force(self) -> tuple[float, float, float] | None:
        """The accelerometer's specific force [m/s^2, body FLU] now, as PX4 would stream it
        (``sim.imu``): the plant's non-gravitational acceleration rotated into the true body frame, plus
        the calibration bias and the vibration noise (white noise through a first-order low-pass at
        ``noise_corner_hz``, std ``noise_m_s2``, advanced exactly over the time since the last read, so
        two reads at one instant agree). None when ``sim.imu.enabled`` is false. Level hover: (0, 0, g)."""
        imu = self.params.imu
        if not imu.enabled:
            return None
        u = self.uam
        ax, ay, az = u.specific_force_w
        # W -> b: R(phi)^T a with R = Rz(yaw) Ry(pitch) Rx(roll) (ZYX Euler of b in W).
        cr, sr = math.cos(u.roll), math.sin(u.roll)
        cp, sp = math.cos(u.pitch), math.sin(u.pitch)
        cy, sy = u.cy, u.sy
        hx = cy * ax + sy * ay  # yaw undone
        hy = -sy * ax + cy * ay
        bx = cp * hx - sp * az  # pitch undone
        bz1 = sp * hx + cp * az
        by = cr * hy + sr * bz1  # roll undone
        bz = -sr * hy + cr * bz1
        t = self._t_s
        last, self._imu_noise_t_s = self._imu_noise_t_s, t
        sigma = imu.noise_m_s2
        if sigma > 0.0 and last != t:
            if last is None:  # stationary start: one draw of the noise's own distribution
                keep, fresh = 0.0, sigma
            else:
                keep = math.exp(-2.0 * math.pi * imu.noise_corner_hz * (t - last))
                fresh = sigma * math.sqrt(1.0 - keep * keep)
            n0, n1, n2 = self._rng_imu.standard_normal(3).tolist()
            o0, o1, o2 = self._imu_noise
            self._imu_noise = (keep * o0 + fresh * n0, keep * o1 + fresh * n1, keep * o2 + fresh * n2)
        e0, e1, e2 = self._imu_noise
        b0, b1, b2 = imu.bias_m_s2
        return (bx + b0 + e0, by + b1 + e1, bz + b2 + e2)

    def uam_thrust_command_n(self) -> float:
        """The collective thrust [N] the UAM is commanded now (clamped to [0, thrust_max_n]; the applied
        thrust follows it through the ESC lag): what the autopilot flies."""
        return float(self.uam.cmd_thrust_n)

    def uam_arm_state(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(position [rad], velocity [rad/s], effort proxy [N m]) of the 3 UAM servos, noise-free."""
        return self.arm.state()

    def haptic_state(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(position [rad], velocity [rad/s], measured effort [N m]), each (5,): j1..j4 then the gripper.

        Effort = servo torque + seeded noise, quantised to one current unit times the torque constant.
        """
        return self.haptic.state(self._n // self._haptic_every)

    def pop_mocap_samples(self) -> list[MocapSample]:
        """Every sample with arrival_t_s <= the world clock not yet popped, oldest first."""
        return self.mocap.pop(self._t_s)

    def next_mocap_arrival_s(self) -> float:
        """Arrival time [s] of the next mocap sample not yet popped."""
        return self.mocap.next_arrival_s()

    def truth_sample(self) -> TruthSample:
        """What :meth:`truth` says of the UAM position, the plug force and phases, cheaply (hot-loop safe)."""
        u = self.uam
        p = self.plug
        return TruthSample(
            self._n * self._dt,
            _ro((u.px, u.py, u.pz)),
            _ro((p.fx, p.fy, p.fz)),
            p.attached,
            p.t_release_s,
            self.operator.phase,
        )

    def truth(self) -> Truth:
        """A snapshot of the ground truth (allocates: call it at the recording rate, not per step)."""
        u = self.uam
        cy = math.cos(u.yaw)
        sy = math.sin(u.yaw)
        p = self.plug
        return Truth(
            t_s=self._n * self._dt,
            p_m=_ro([u.px, u.py, u.pz]),
            v_m_s=_ro([u.vx, u.vy, u.vz]),
            euler_rad=_ro([u.roll, u.pitch, u.yaw]),
            f_ext_n=_ro([p.fx, p.fy, p.fz]),
            attached=p.attached,
            t_release_s=p.t_release_s,
            gripper_m=_ro(
                [u.px + cy * self._rx - sy * self._ry, u.py + sy * self._rx + cy * self._ry, u.pz + self._rz]
            ),
            operator_phase=self.operator.phase,
            thrust_n=u.thrust_n,
            nan_commands=self.nan_commands,
            t_attach_s=p.t_attach_s,
            operator_intent_m=_ro(self.operator.intent_m),
            haptic_tip_displacement_m=_ro(self.haptic.tip_displacement_m.tolist()),
            on_ground=u.on_ground,
        )
