"""Parameters of the simulated world (drivers.sim): one frozen dataclass tree, parsed and validated once.

Everything the simulated plant, plug, haptic arm, operator and mocap use is a field here, with its unit
in its name. ``SimParams.from_mapping`` parses the mapping found under the top-level ``sim:`` key of a
scenario file (missing keys take their defaults, so a test can override one value) and raises
``teleopd.errors.ConfigError`` listing every problem as
``"<source>: sim.<key.path>: found <value>, expected <what>"``. ``SimParams.defaults()`` gives the
defaults, which ``config/scenarios/plug_pull.yaml`` repeats value by value.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar

from drivers.sim.faults import Fault, parse_faults
from teleopd.errors import ConfigError

# ---------------------------------------------------------------------------------------------------
# Value checks: each field carries one of these in its metadata under "spec".


@dataclass(frozen=True)
class _Num:
    """A finite real number, optionally bounded (``gt``/``ge`` below, ``le`` above)."""

    gt: float | None = None
    ge: float | None = None
    le: float | None = None

    def expected(self) -> str:
        parts = []
        if self.gt is not None:
            parts.append(f"> {self.gt:g}")
        if self.ge is not None:
            parts.append(f">= {self.ge:g}")
        if self.le is not None:
            parts.append(f"<= {self.le:g}")
        return "a finite number" + (" " + " and ".join(parts) if parts else "")

    def check(self, value: Any) -> float | None:
        if isinstance(value, bool) or not isinstance(value, int | float):
            return None
        x = float(value)
        if not math.isfinite(x):
            return None
        if self.gt is not None and not x > self.gt:
            return None
        if self.ge is not None and not x >= self.ge:
            return None
        if self.le is not None and not x <= self.le:
            return None
        return x


@dataclass(frozen=True)
class _Vec:
    """A list of exactly ``n`` numbers, each satisfying ``elem``; ``unit`` also asks for norm 1 (+-1 %)."""

    n: int
    elem: _Num = _Num()
    unit: bool = False

    def expected(self) -> str:
        what = f"a list of {self.n} numbers"
        elem = self.elem.expected()
        if elem != "a finite number":
            what += " each " + elem.removeprefix("a finite number ")
        if self.unit:
            what += " with Euclidean norm 1"
        return what

    def check(self, value: Any) -> tuple[float, ...] | None:
        if not isinstance(value, list | tuple) or len(value) != self.n:
            return None
        out: list[float] = []
        for v in value:
            x = self.elem.check(v)
            if x is None:
                return None
            out.append(x)
        if self.unit:
            norm = math.sqrt(sum(x * x for x in out))
            if abs(norm - 1.0) > 0.01:
                return None
            out = [x / norm for x in out]
        return tuple(out)


@dataclass(frozen=True)
class _Int:
    """A whole number in [ge, le]."""

    ge: int
    le: int

    def expected(self) -> str:
        return f"a whole number from {self.ge} to {self.le}"

    def check(self, value: Any) -> int | None:
        if isinstance(value, bool) or not isinstance(value, int) or not self.ge <= value <= self.le:
            return None
        return value


@dataclass(frozen=True)
class _Flag:
    def expected(self) -> str:
        return "true or false"

    def check(self, value: Any) -> bool | None:
        return value if isinstance(value, bool) else None


@dataclass(frozen=True)
class _Text:
    def expected(self) -> str:
        return "a non-empty string"

    def check(self, value: Any) -> str | None:
        return value if isinstance(value, str) and value else None


@dataclass(frozen=True)
class _TextList:
    n: int

    def expected(self) -> str:
        return f"a list of {self.n} distinct non-empty strings"

    def check(self, value: Any) -> tuple[str, ...] | None:
        if not isinstance(value, list | tuple) or len(value) != self.n:
            return None
        if not all(isinstance(v, str) and v for v in value) or len(set(value)) != self.n:
            return None
        return tuple(value)


@dataclass(frozen=True)
class _Choice:
    """One of a few fixed strings."""

    options: tuple[str, ...]

    def expected(self) -> str:
        return "one of " + ", ".join(self.options)

    def check(self, value: Any) -> str | None:
        return value if isinstance(value, str) and value in self.options else None


@dataclass(frozen=True)
class PilotAction:
    """One scripted action of the safety pilot at the RC (``sim.autopilot.pilot``).

    At ``at_s`` [s, world time] the pilot flips the RC mode switch to ``mode`` (None: no flip; PX4 takes
    it as a new intended mode, so POSCTL takes control back from OFFBOARD), and/or holds the sticks at
    ``stick_velocity_m_s`` [m/s, W] for ``for_s`` [s] (PX4's POSCTL flies them as a velocity setpoint;
    other modes ignore them). Sticks are centred outside every action's window.
    """

    at_s: float
    mode: str | None = None
    stick_velocity_m_s: tuple[float, float, float] | None = None
    for_s: float = 0.0


_PILOT_KEYS = {"at_s", "mode", "stick_velocity_m_s", "for_s"}

PILOT_MODES = ("POSCTL", "LOITER", "LAND")
"""The RC mode switch positions a scripted pilot may select (PX4 mode names)."""


@dataclass(frozen=True)
class _PilotScript:
    """A list of pilot actions (mappings with at_s, mode and/or stick_velocity_m_s + for_s)."""

    def expected(self) -> str:
        return (
            "a list of mappings, each with at_s (a number >= 0 [s]) and mode ("
            + ", ".join(PILOT_MODES)
            + ") and/or stick_velocity_m_s (3 numbers [m/s, W]) with for_s (a number > 0 [s])"
        )

    def check(self, value: Any) -> tuple[PilotAction, ...] | None:
        if not isinstance(value, list | tuple):
            return None
        actions: list[PilotAction] = []
        for item in value:
            if not isinstance(item, Mapping) or not set(item) <= _PILOT_KEYS:
                return None
            at_s = _NONNEG.check(item.get("at_s"))
            mode = item.get("mode")
            if at_s is None or (mode is not None and mode not in PILOT_MODES):
                return None
            stick: tuple[float, ...] | None = None
            for_s = 0.0
            if "stick_velocity_m_s" in item:
                stick = _Vec(3).check(item["stick_velocity_m_s"])
                duration = _POS.check(item.get("for_s"))
                if stick is None or duration is None:
                    return None
                for_s = duration
            elif "for_s" in item or mode is None:
                return None
            velocity = (stick[0], stick[1], stick[2]) if stick is not None else None
            actions.append(PilotAction(at_s, mode, velocity, for_s))
        return tuple(sorted(actions, key=lambda a: a.at_s))


_Spec = _Num | _Int | _Vec | _Flag | _Text | _TextList | _Choice | _PilotScript

_POS = _Num(gt=0.0)
_NONNEG = _Num(ge=0.0)
_ANY = _Num()


def _f(default: Any, spec: _Spec) -> Any:
    """A dataclass field with a default and a check."""
    return field(default=default, metadata={"spec": spec})


# ---------------------------------------------------------------------------------------------------
# The tree.


@dataclass(frozen=True)
class UamParams:
    """The UAM's translational plant, paper Eq. (3), with actuator lags standing in for PX4 and the ESCs."""

    #: true total mass (the controller's nominal m^ is 2.5: a 8 % model error)
    mass_kg: float = _f(2.7, _POS)
    #: linear aerodynamic drag per axis
    drag_n_s_m: float = _f(0.3, _NONNEG)
    #: collective thrust limit: 4 motors x ~12 N (U3-KV700, 11-inch props, 4S)
    thrust_max_n: float = _f(48.0, _POS)
    #: first-order lag from commanded to applied thrust (ESC + rotor spin-up)
    thrust_time_constant_s: float = _f(0.03, _POS)
    #: first-order lag of the body rates behind their setpoint (PX4 rate loop)
    rate_time_constant_s: float = _f(0.05, _POS)
    #: hover start point in W (the world starts level, at rest, F = m g)
    start_position_m: tuple[float, float, float] = _f((0.0, 0.0, 1.0), _Vec(3))
    #: start heading (0: body x = world x, toward the socket)
    start_yaw_rad: float = _f(0.0, _Num(ge=-math.pi, le=math.pi))
    #: flat ground: a falling vehicle stops here
    ground_height_m: float = _f(0.0, _ANY)
    #: white noise (std) on the Euler angles the autopilot reports
    attitude_noise_rad: float = _f(0.001, _NONNEG)


@dataclass(frozen=True)
class MotorParams:
    """The UAM's motors as PX4 drives them (drivers/sim/motors.py): normalised thrust -> newtons."""

    #: motors sharing the collective thrust (a quadrotor)
    count: int = _f(4, _Int(ge=1, le=12))
    #: static thrust of one motor at full command; 4 x 24.525 N hovers 2.5 kg at command 0.5
    thrust_full_command_n: float = _f(24.525, _POS)
    #: thrust curve T = T_full (a m^2 + (1 - a) m) of the motor command m; 1: thrust ~ command^2
    curve_quadratic_fraction: float = _f(1.0, _Num(ge=0.0, le=1.0))
    #: PX4 THR_MDL_FAC: the mixer solves f m^2 + (1 - f) m = u for m (PX4 default 0: m = u)
    thr_mdl_fac: float = _f(0.0, _Num(ge=0.0, le=1.0))


@dataclass(frozen=True)
class UamArmParams:
    """The UAM's 3 servos (arm joint 1, arm joint 2, gripper) and where the gripper sits on the body."""

    #: first-order lag of each joint behind its goal (Dynamixel position loop)
    time_constant_s: float = _f(0.05, _POS)
    #: joint speed limit (XM430 no-load ~4.8 rad/s, XM540 ~3.1 rad/s)
    velocity_limit_rad_s: float = _f(4.0, _POS)
    #: start joint angles (gripper open)
    start_rad: tuple[float, float, float] = _f((0.0, 0.0, 0.0), _Vec(3))
    #: effort proxy: reported effort = clip(k (goal - q), +-torque_limit)
    stiffness_nm_rad: float = _f(8.0, _NONNEG)
    #: XM540-W270, XM430-W350, XM430-W350 stall torques at 12 V
    torque_limit_nm: tuple[float, float, float] = _f((10.6, 4.1, 4.1), _Vec(3, _POS))
    #: gripper point from the centre of mass, yaw frame (arm keeps it level)
    gripper_offset_body_m: tuple[float, float, float] = _f((0.35, 0.0, -0.15), _Vec(3))
    #: the gripper holds the plug at or above this joint angle
    gripper_closed_rad: float = _f(0.4, _ANY)


@dataclass(frozen=True)
class PlugParams:
    """The breakaway plug in its socket: a stiff damped link while held, nothing once pulled out."""

    #: socket in W: 0.6 m ahead of the start gripper point, same height
    socket_position_m: tuple[float, float, float] = _f((0.95, 0.0, 0.85), _Vec(3))
    #: outward unit normal: pulling along it (back, -x) extracts the plug
    normal_world: tuple[float, float, float] = _f((-1.0, 0.0, 0.0), _Vec(3, unit=True))
    #: the closed gripper captures the plug within this distance of the socket
    capture_radius_m: float = _f(0.04, _POS)
    #: link stiffness while held (10 N at 6.7 mm)
    stiffness_n_m: float = _f(1500.0, _POS)
    #: link damping while held
    damping_n_s_m: float = _f(30.0, _NONNEG)
    #: the plug comes out when the pull along the normal exceeds this
    withdrawal_force_n: float = _f(10.0, _POS)


@dataclass(frozen=True)
class HapticParams:
    """The haptic arm plant: URDF rigid-body dynamics and five XM430-W350 in current-based position mode.

    Per-joint vectors are ordered as ``arm_joint_names``; the gripper lever has its own scalars.
    """

    #: URDF joints of the 4-DOF arm, in teleopd's order
    arm_joint_names: tuple[str, str, str, str] = _f(("j1", "j2", "j3", "j4"), _TextList(4))
    #: URDF joint of the squeeze lever (locked in the arm model, simulated apart)
    gripper_joint_name: str = _f("gripper", _Text())
    #: URDF frame of the tooltip O_H,E where the hand acts
    tip_frame_name: str = _f("tip", _Text())
    #: start pose, at rest (non-singular for config/haptic_arm.urdf)
    home_rad: tuple[float, float, float, float] = _f((0.0, 0.0, 0.0, 0.0), _Vec(4))
    #: start lever angle (open)
    gripper_home_rad: float = _f(0.0, _ANY)
    #: servos hold the home pose from t = 0
    torque_enabled_at_start: bool = _f(True, _Flag())
    #: servo P gain: stiff against a hand (default XM P gain ~19 N m/rad at full PWM)
    kp_nm_rad: tuple[float, float, float, float] = _f((40.0, 40.0, 40.0, 8.0), _Vec(4, _NONNEG))
    #: servo I gain (Position I Gain): removes the sag under the arm's weight
    ki_nm_rad_s: tuple[float, float, float, float] = _f((30.0, 30.0, 30.0, 30.0), _Vec(4, _NONNEG))
    #: servo damping (~ XM430 back-EMF 4.1 N m / 4.8 rad/s); j4 kept explicit-stable
    kd_nm_s_rad: tuple[float, float, float, float] = _f((0.8, 1.0, 0.8, 0.06), _Vec(4, _NONNEG))
    #: lever servo P gain
    gripper_kp_nm_rad: float = _f(4.0, _NONNEG)
    #: lever servo I gain
    gripper_ki_nm_rad_s: float = _f(20.0, _NONNEG)
    #: lever servo damping (integrated implicitly)
    gripper_kd_nm_s_rad: float = _f(0.02, _NONNEG)
    #: Goal Current caps per arm servo (torque cap = current x k_t)
    current_limit_a: tuple[float, float, float, float] = _f((2.0, 2.0, 2.0, 0.85), _Vec(4, _POS))
    #: Goal Current cap of the lever servo
    gripper_current_limit_a: float = _f(0.85, _POS)
    #: XM430-W350: 4.1 N m at 2.3 A stall (shared/protocols/dynamixel.md)
    torque_constant_nm_a: float = _f(1.78, _POS)
    #: Present Current resolution: the measured effort is quantised to this x k_t
    current_unit_a: float = _f(0.00269, _POS)
    #: white noise (std) on the measured effort, ~2 current units
    effort_noise_nm: float = _f(0.01, _NONNEG)
    #: multiplies the URDF joint damping (viscous friction); 0 removes it
    urdf_damping_scale: float = _f(1.0, _NONNEG)
    #: spring of the mechanical stops beyond the URDF position limits; 0 = none
    limit_stop_stiffness_nm_rad: float = _f(50.0, _NONNEG)
    #: damping of the mechanical stops
    limit_stop_damping_nm_s_rad: float = _f(0.1, _NONNEG)
    #: the haptic arm is integrated every 2 physics steps (2 ms): halves its cost
    step_multiple: int = _f(2, _Int(ge=1, le=10))


@dataclass(frozen=True)
class OperatorParams:
    """The scripted person at the haptic device: intent by phase, a spring-damper hand, a reaction time."""

    #: operator decisions (phase, intent, correction, tremor) every 10 ms
    update_period_s: float = _f(0.01, _POS)
    #: hand spring toward the target point (relaxed grip)
    hand_stiffness_n_m: float = _f(100.0, _NONNEG)
    #: hand damping (a human arm's endpoint damping is ~5-30 N s/m)
    hand_damping_n_s_m: float = _f(20.0, _NONNEG)
    #: hand spring once the person reacts to the release: a firm grip holding against the force feedback
    grip_stiffness_n_m: float = _f(400.0, _NONNEG)
    #: the person's effort limit: the hand force never exceeds this
    max_hand_force_n: float = _f(25.0, _POS)
    #: hand tremor force (std per axis)
    tremor_std_n: float = _f(0.05, _NONNEG)
    #: tremor corner frequency (first-order low-pass of white noise)
    tremor_bandwidth_hz: float = _f(8.0, _POS)
    #: target = home + 4 x intent + correction (the person knows the device is stiff)
    intent_feedforward: float = _f(4.0, _NONNEG)
    #: integral correction rate on (intent - actual p_H)
    integral_gain_1_s: float = _f(1.5, _NONNEG)
    #: bound of the integral correction per axis
    integral_limit_m: float = _f(0.3, _NONNEG)
    #: hands on, no intent
    hover_duration_s: float = _f(3.0, _NONNEG)
    #: intended p_H per metre of gripper-to-socket error (seen by the person)
    approach_gain_m_per_m: float = _f(0.4, _POS)
    #: bound of the intended p_H per axis while approaching
    approach_limit_m: float = _f(0.06, _POS)
    #: approach ends when the gripper is this close to the socket ...
    approach_done_distance_m: float = _f(0.02, _POS)
    #: ... and slower than this
    approach_done_speed_m_s: float = _f(0.03, _POS)
    #: squeeze at least this long, until the plug is held
    grasp_duration_s: float = _f(1.0, _NONNEG)
    #: finger torque on the haptic gripper lever (closes it to ~0.75 rad)
    squeeze_torque_nm: float = _f(0.4, _ANY)
    #: time to reach the full squeeze
    squeeze_ramp_s: float = _f(0.2, _POS)
    #: intended p_H along the socket normal grows at this rate ...
    pull_rate_m_s: float = _f(0.02, _POS)
    #: ... up to this (the plug force then ramps at ~3-3.5 N/s)
    pull_limit_m: float = _f(0.04, _POS)
    #: the person keeps pulling until this long after the release (human simple reaction times are
    #: ~0.15-0.30 s: Kosinski, "A Literature Review on Reaction Time", citing Welford 1980)
    reaction_time_s: float = _f(0.25, _NONNEG)
    #: then brings p_H back to zero over this long (`return`), then `done` (same firm grip)
    return_time_s: float = _f(2.0, _NONNEG)


@dataclass(frozen=True)
class MocapParams:
    """The motion-capture system: fixed-rate samples of the true pose, late and noisy."""

    #: capture rate
    rate_hz: float = _f(120.0, _POS)
    #: capture-to-arrival delay
    latency_s: float = _f(0.008, _NONNEG)
    #: white noise (std) per axis on the position
    position_noise_m: float = _f(0.0002, _NONNEG)
    #: white noise (std) per Euler angle before the quaternion
    attitude_noise_rad: float = _f(0.002, _NONNEG)


@dataclass(frozen=True)
class ImuParams:
    """The autopilot's accelerometer as PX4 streams it (HIGHRES_IMU: sensor_combined, already low-passed by
    IMU_ACCEL_CUTOFF): the specific force in body FLU, biased and noisy."""

    #: whether the simulated PX4 reports it (false: rehearse a vehicle whose IMU stream is off)
    enabled: bool = _f(True, _Flag())
    #: noise (std per axis) left after PX4's accelerometer low-pass, the frame's vibration: PX4's own
    #: default assumption (EKF2_ACC_NOISE 0.35 m/s^2), not a measurement of the paper's vehicle
    noise_m_s2: float = _f(0.35, _NONNEG)
    #: corner of that noise (first-order low-pass of white noise; PX4's IMU_ACCEL_CUTOFF default 30 Hz)
    noise_corner_hz: float = _f(30.0, _POS)
    #: constant bias per body axis left by calibration (a few 0.01 m/s^2 on a calibrated Pixhawk)
    bias_m_s2: tuple[float, float, float] = _f((0.05, -0.04, 0.08), _Vec(3))


@dataclass(frozen=True)
class AutopilotParams:
    """How the simulated PX4 starts and what its safety pilot does (the in-process sim autopilot reads
    these; PX4's own parameter names in the comments)."""

    #: ground: landed, motors off, disarmed in POSCTL at uam.start_position_m's x, y on the ground;
    #: air_offboard: in flight at uam.start_position_m, armed in OFFBOARD (failsafe from the 1st setpoint)
    start: str = _f("ground", _Choice(("ground", "air_offboard")))
    #: MIS_TAKEOFF_ALT: a takeoff climbs this far above home (the ground); 1.0: to the stand's start point
    takeoff_altitude_m: float = _f(1.0, _POS)
    #: COM_OF_LOSS_T: setpoints missing this long -> PX4's offboard-loss failsafe (PX4 default 1 s)
    offboard_loss_timeout_s: float = _f(0.5, _Num(ge=0.0, le=60.0))
    #: the safety pilot's scripted RC actions (empty: the pilot never touches the RC)
    pilot: tuple[PilotAction, ...] = _f((), _PilotScript())


@dataclass(frozen=True)
class SimParams:
    """Root of the simulated world's parameters (the ``sim:`` section of a scenario file)."""

    #: how long `teleopd sim` runs the scenario by default (covers t_e + T_e of the plug pull)
    duration_s: float = _f(40.0, _POS)
    #: fixed integration step of the world (UAM, plug, UAM arm, operator clock)
    physics_step_s: float = _f(0.001, _Num(gt=0.0, le=0.01))
    #: true gravity of the world, along -z of W
    gravity_m_s2: float = _f(9.81, _POS)
    uam: UamParams = field(default_factory=UamParams, metadata={"section": UamParams})
    motors: MotorParams = field(default_factory=MotorParams, metadata={"section": MotorParams})
    uam_arm: UamArmParams = field(default_factory=UamArmParams, metadata={"section": UamArmParams})
    plug: PlugParams = field(default_factory=PlugParams, metadata={"section": PlugParams})
    haptic: HapticParams = field(default_factory=HapticParams, metadata={"section": HapticParams})
    operator: OperatorParams = field(default_factory=OperatorParams, metadata={"section": OperatorParams})
    mocap: MocapParams = field(default_factory=MocapParams, metadata={"section": MocapParams})
    imu: ImuParams = field(default_factory=ImuParams, metadata={"section": ImuParams})
    autopilot: AutopilotParams = field(default_factory=AutopilotParams, metadata={"section": AutopilotParams})
    #: faults to rehearse, applied at the device edge (drivers/sim/faults.py); empty: none
    faults: tuple[Fault, ...] = field(default=(), metadata={"faults": True})

    ROOT: ClassVar[str] = "sim"

    @staticmethod
    def defaults() -> SimParams:
        """The default world: the paper's plug-pulling stand, see config/scenarios/plug_pull.yaml."""
        return SimParams()

    @staticmethod
    def from_mapping(data: Mapping[str, Any], source: str) -> SimParams:
        """Parse the mapping under the ``sim:`` key of a scenario file.

        Inputs: ``data`` (nested mappings of plain YAML values), ``source`` (file name for messages).
        Missing keys take their defaults. Raises ConfigError with one message per problem: unknown
        keys, wrong types or shapes, values out of range, and cross-field conditions (the thrust limit
        must exceed the weight; the operator period must be a whole number of physics steps).
        """
        problems: list[str] = []
        parsed = _parse_section(SimParams, data, SimParams.ROOT, source, problems)
        if problems or parsed is None:
            raise ConfigError(problems or [f"{source}: {SimParams.ROOT}: found nothing, expected a mapping"])
        assert isinstance(parsed, SimParams)
        _cross_checks(parsed, source, problems)
        if problems:
            raise ConfigError(problems)
        return parsed


def load_sim_params(path: Path) -> SimParams:
    """Read a scenario YAML file and parse its top-level ``sim:`` section (defaults if it has none)."""
    import yaml

    with path.open(encoding="utf-8") as fh:
        doc = yaml.safe_load(fh)
    if doc is None:
        doc = {}
    if not isinstance(doc, Mapping):
        raise ConfigError([f"{path}: found {type(doc).__name__}, expected a YAML mapping"])
    section = doc.get(SimParams.ROOT, {})
    if not isinstance(section, Mapping):
        raise ConfigError([f"{path}: {SimParams.ROOT}: found {section!r}, expected a mapping"])
    return SimParams.from_mapping(section, str(path))


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _parse_section(cls: type, data: Any, path: str, source: str, problems: list[str]) -> object | None:
    if not isinstance(data, Mapping):
        problems.append(f"{source}: {path}: found {_show(data)}, expected a mapping")
        return None
    known = {f.name: f for f in fields(cls)}
    for key in data:
        if key not in known:
            problems.append(
                f"{source}: {path}.{key}: found an unknown key, expected one of {', '.join(known)}"
            )
    kwargs: dict[str, Any] = {}
    for name, fld in known.items():
        if name not in data:
            continue
        value = data[name]
        if fld.metadata.get("faults"):
            faults = parse_faults(value, f"{path}.{name}", source, problems)
            if faults is not None:
                kwargs[name] = faults
            continue
        sub = fld.metadata.get("section")
        if sub is not None:
            parsed = _parse_section(sub, value, f"{path}.{name}", source, problems)
            if parsed is not None:
                kwargs[name] = parsed
            continue
        spec: _Spec = fld.metadata["spec"]
        checked = spec.check(value)
        if checked is None:
            problems.append(f"{source}: {path}.{name}: found {_show(value)}, expected {spec.expected()}")
        else:
            kwargs[name] = checked
    assert all(f.default is not MISSING or f.default_factory is not MISSING for f in known.values())
    result: object = cls(**kwargs)
    return result


def _cross_checks(p: SimParams, source: str, problems: list[str]) -> None:
    weight_n = p.uam.mass_kg * p.gravity_m_s2
    if p.uam.thrust_max_n <= weight_n:
        problems.append(
            f"{source}: sim.uam.thrust_max_n: found {p.uam.thrust_max_n:g}, "
            f"expected more than the weight mass_kg x gravity_m_s2 = {weight_n:.3g} N"
        )
    ratio = p.operator.update_period_s / p.physics_step_s
    if ratio < 1.0 - 1e-9 or abs(ratio - round(ratio)) > 1e-6:
        problems.append(
            f"{source}: sim.operator.update_period_s: found {p.operator.update_period_s:g}, "
            f"expected a whole multiple of sim.physics_step_s = {p.physics_step_s:g}"
        )
    if p.operator.approach_done_distance_m > p.plug.capture_radius_m:
        problems.append(
            f"{source}: sim.operator.approach_done_distance_m: found "
            f"{p.operator.approach_done_distance_m:g}, expected <= sim.plug.capture_radius_m = "
            f"{p.plug.capture_radius_m:g} (the operator would stop outside the capture zone)"
        )
