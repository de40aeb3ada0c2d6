"""The composition root: config -> law params, drivers, the daemon (design.md: wiring.py).

This is the only module of ``teleopd`` that imports ``drivers``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from teleopd.clock import realtime_event_loop
from teleopd.config import RawConfig, dump_yaml, load_raw
from teleopd.console_script import STATUS_CONDITION_KEYS, ConsoleAction, parse_console_script
from teleopd.control.haptic import AdmittanceParams, GripperParams, HapticRecoveryParams
from teleopd.control.thrust_model import ThrustModelParams
from teleopd.control.uam import (
    ArmMapParams,
    AttitudeParams,
    PositionControlParams,
    TeleopParams,
    ThrustParams,
)
from teleopd.core import ControlParams, HapticParams
from teleopd.errors import ConfigError
from teleopd.estimation.aided_velocity import AidedVelocityParams
from teleopd.estimation.detector import DetectorParams
from teleopd.estimation.force_observer import ForceObserverParams
from teleopd.estimation.mocap_filter import MocapFilterParams
from teleopd.estimation.torque_observer import TorqueObserverParams
from teleopd.geofence import GeofenceParams
from teleopd.messages import CONTROL_COMMANDS
from teleopd.model.haptic_arm import HapticArmModel, HapticModelSpec
from teleopd.phase import Mode, PhaseParams
from teleopd.ports import Autopilot, Clock, Mocap, ServoBus
from teleopd.safety import SafetyParams


@dataclass(frozen=True)
class RealtimeParams:
    """The loops' threads' scheduling (config ``service.realtime``; applied by teleopd.service.realtime)."""

    policy: str
    """none | fifo | rr."""
    priority: int
    cpus: tuple[int, ...]
    """CPUs for the loops' threads; empty: every CPU (left as inherited)."""
    lock_memory: bool
    gc: str
    """default | freeze."""


@dataclass(frozen=True)
class FoxgloveParams:
    """The live view (config ``service.foxglove``; served by teleopd.record.live on the real clock)."""

    enabled: bool
    host: str
    """Address the WebSocket server listens on."""
    port: int
    """Its TCP port (1..65535)."""
    max_rate_hz: float
    """Most messages a second sent per topic (the recording keeps every one) [Hz]."""


@dataclass(frozen=True)
class ServiceParams:
    """The daemon's service settings (config ``service``); empty strings mean "the documented default"."""

    control_socket: str
    socket_group: str
    max_request_bytes: int
    request_timeout_s: float
    max_clients: int
    max_clients_per_peer: int
    max_connections_per_s: float
    max_connections_per_peer_per_s: float
    recording_dir: str
    recording_max_total_bytes: int
    start_timeout_s: float
    stop_timeout_s: float
    realtime: RealtimeParams
    foxglove: FoxgloveParams


@dataclass(frozen=True)
class RuntimeParams:
    """Everything the daemon needs, built once from a validated config."""

    raw: RawConfig
    mode: Mode
    control: ControlParams
    haptic: HapticParams
    mocap_filter: MocapFilterParams
    detection_velocity: AidedVelocityParams | None
    """The detection observer's accelerometer-aided velocity; None: ``detection_velocity.source: mocap``."""
    detector_unarmed_warn_after_s: float
    """``detector.unarmed_warn_after_s``: nominal flight with the detector unarmed this long is logged."""
    model: HapticArmModel
    haptic_urdf: Path
    base_hz: int
    haptic_hz: int
    control_hz: int
    arm_bus_hz: int
    diagnostics_hz: int
    status_hz: int
    control_sync: str
    """rates.control_sync: ``none`` or ``mocap`` (phase-lock the control task to pose arrivals)."""
    control_sync_delay_s: float
    control_sync_slew: float
    control_sync_wait_s: float
    """rates.control_sync_wait_s: how long a phase-locked control tick may wait for a late pose [s]."""
    loop_wait: str
    """rates.loop_wait: ``sleep`` or ``spin`` (teleopd.clock.realtime_event_loop), on the real clock."""
    recorder_queue_size: int
    homing_warn_after_s: float
    """haptic.homing_warn_after_s: how long homing may last before the daemon logs it (and again as often)."""
    service: ServiceParams
    sim: Any
    """The simulated world's params (drivers.sim.params.SimParams), parsed once from ``sim``."""
    console_actions: tuple[ConsoleAction, ...]
    """A rehearsal's scripted console (``console.actions``; empty: none). Run only by ``teleopd sim`` and
    ``teleopd run --console-script``: teleopd never sends these commands by itself."""
    device_settings: Mapping[str, Any]
    """Per device on a real driver (dynamixel, mavlink, natnet): its settings as that driver's
    ``factory.parse_settings`` built them from ``devices.<name>`` (sim and mock devices have none)."""


def _detection_velocity(v: Any, gravity_m_s2: float) -> AidedVelocityParams | None:
    """``detection_velocity`` as the aided filter's params (None for ``source: mocap``)."""
    dv = v["detection_velocity"]
    if dv["source"] == "mocap":
        return None
    return AidedVelocityParams(
        position_noise_m=v["mocap_filter"]["position_noise_m"],
        # std sigma through a first-order low-pass at f_c: low-frequency density sigma^2 / (pi f_c)
        accel_psd_m2_s3=dv["accel_noise_m_s2"] ** 2 / (math.pi * dv["accel_noise_corner_hz"]),
        bias_psd_m2_s5=dv["bias_drift_m_s2"] ** 2,
        unaided_psd_m2_s3=v["mocap_filter"]["acceleration_psd_m2_s3"],
        initial_bias_std_m_s2=dv["initial_bias_m_s2"],
        reset_innovation_m=dv["reset_innovation_m"],
        max_inputs=dv["max_inputs"],
        max_reading_age_s=dv["max_reading_age_s"],
        gravity_m_s2=gravity_m_s2,
        max_accel_m_s2=dv["max_accel_m_s2"],
        reset_sigma=dv["reset_sigma"],
        fallback_after_s=dv["fallback_after_s"],
    )


def build_params(raw: RawConfig) -> RuntimeParams:
    """Turn a leaf-validated config into the law params records (may raise ConfigError)."""
    v: Mapping[str, Any] = raw.values
    uam = v["uam"]
    m, g = uam["nominal_mass_kg"], uam["gravity_m_s2"]
    hap = v["haptic"]
    urdf = Path(hap["urdf"])
    if not urdf.is_absolute():
        urdf = raw.base_dir_of["haptic.urdf"] / urdf
    model = HapticArmModel.from_spec(
        HapticModelSpec(
            urdf_path=urdf,
            arm_joints=tuple(hap["arm_joints"]),  # type: ignore[arg-type]
            gripper_joint=hap["gripper_joint"],
            tip_frame=hap["tip_frame"],
        )
    )
    thrust = uam["thrust"]
    safety = SafetyParams(
        thrust_min_n=thrust["min_n"],
        thrust_max_n=thrust["max_n"],
        body_rate_max_rad_s=uam["attitude"]["body_rate_max_rad_s"],
        arm_joint_min_rad=uam["arm"]["joint_min_rad"],
        arm_joint_max_rad=uam["arm"]["joint_max_rad"],
        haptic_joint_min_rad=model.joint_lower_rad,
        haptic_joint_max_rad=model.joint_upper_rad,
        haptic_gripper_min_rad=model.gripper_lower_rad,
        haptic_gripper_max_rad=model.gripper_upper_rad,
        haptic_goal_rate_max_rad_s=hap["goal_rate_max_rad_s"],
        mocap_timeout_s=v["safety"]["mocap_timeout_s"],
        attitude_timeout_s=v["safety"]["attitude_timeout_s"],
        haptic_timeout_s=v["safety"]["haptic_timeout_s"],
    )
    teleop = uam["teleop"]
    mode = Mode(v["mode"])

    def observer(name: str) -> ForceObserverParams:
        o = v["observers"][name]
        return ForceObserverParams(
            nu=o["nu"], gamma_zeta=o["gamma_zeta"], gamma_chi=o["gamma_chi"], mass_kg=m, gravity_m_s2=g
        )

    det = v["detector"]
    control = ControlParams(
        teleop=TeleopParams(
            v_max_m_s=teleop["v_max_m_s"],
            p_h_max_m=teleop["p_h_max_m"],
            axis_map=teleop["axis_map"],
            axis_sign=teleop["axis_sign"],
        ),
        yaw_rate_max_rad_s=teleop["yaw_rate_max_rad_s"],
        position_control=PositionControlParams(
            mass_kg=m, gravity_m_s2=g, k_p=uam["position_control"]["k_p"], k_d=uam["position_control"]["k_d"]
        ),
        thrust=ThrustParams(
            thrust_min_n=thrust["min_n"], thrust_max_n=thrust["max_n"], tilt_max_rad=thrust["tilt_max_rad"]
        ),
        attitude=AttitudeParams(
            k_r=uam["attitude"]["k_r"], body_rate_max_rad_s=uam["attitude"]["body_rate_max_rad_s"]
        ),
        thrust_model=ThrustModelParams(
            hover_thrust_normalized=uam["thrust_model"]["hover_thrust_normalized"], hover_thrust_n=m * g
        ),
        arm_map=ArmMapParams(**uam["arm"]),
        observer_control=observer("control"),
        observer_detection=observer("detection"),
        detector=DetectorParams(
            threshold_n_s=det["threshold_n_s"],
            measurement_noise_n=det["measurement_noise_n"],
            rate_process_noise_n2_s3=det["rate_process_noise_n2_s3"],
            trigger=det["trigger"],
        ),
        phase=PhaseParams(
            mode=mode,
            recovery_duration_s=v["recovery"]["duration_s"],
            max_entry_speed_m_s=v["recovery"]["max_entry_speed_m_s"],
            rearm_below_n_s=det["rearm_below_n_s"],
            arm_after_quiet_s=det["arm_after_quiet_s"],
            geofence=GeofenceParams(
                min_m=v["safety"]["geofence"]["min_m"],
                max_m=v["safety"]["geofence"]["max_m"],
                margin_m=v["safety"]["geofence"]["margin_m"],
            ),
        ),
        safety=safety,
        force_compensation=v["recovery"]["force_compensation"],
        rebase_average_s=v["recovery"]["rebase_average_s"],
        rebase_grip_open_fraction=v["recovery"]["rebase_grip_open_fraction"],
        observer_gap_reinit_after_s=v["observers"]["gap_reinit_after_s"],
        takeover_brake_accel_m_s2=uam["takeover_brake_accel_m_s2"],
    )
    haptic = HapticParams(
        admittance=AdmittanceParams(
            m_d=hap["m_d"], d_d=hap["d_d"], k_fb=hap["k_fb"], force_feedback_gain=hap["force_feedback_gain"]
        ),
        gripper=GripperParams(**hap["gripper"]),
        recovery=HapticRecoveryParams(
            k_recovery=hap["k_recovery"], max_lead_rad=hap["recovery_max_lead_rad"]
        ),
        torque_observer=TorqueObserverParams(k_i=hap["k_i"], reinit_after_s=hap["observer_reinit_after_s"]),
        axis_map=teleop["axis_map"],
        axis_sign=teleop["axis_sign"],
        safety=safety,
        homing_tolerance_rad=hap["homing_tolerance_rad"],
    )
    rates = v["rates"]
    return RuntimeParams(
        raw=raw,
        mode=mode,
        control=control,
        haptic=haptic,
        mocap_filter=MocapFilterParams(**v["mocap_filter"]),
        detection_velocity=_detection_velocity(v, g),
        detector_unarmed_warn_after_s=v["detector"]["unarmed_warn_after_s"],
        model=model,
        haptic_urdf=urdf,
        base_hz=rates["base_hz"],
        haptic_hz=rates["haptic_hz"],
        control_hz=rates["control_hz"],
        arm_bus_hz=rates["arm_bus_hz"],
        diagnostics_hz=rates["diagnostics_hz"],
        status_hz=rates["status_hz"],
        control_sync=rates["control_sync"],
        control_sync_delay_s=rates["control_sync_delay_s"],
        control_sync_slew=rates["control_sync_slew"],
        control_sync_wait_s=rates["control_sync_wait_s"],
        loop_wait=rates["loop_wait"],
        recorder_queue_size=v["recorder"]["queue_size"],
        homing_warn_after_s=hap["homing_warn_after_s"],
        service=ServiceParams(
            **{k: x for k, x in v["service"].items() if k not in ("realtime", "foxglove")},
            realtime=RealtimeParams(**v["service"]["realtime"]),
            foxglove=FoxgloveParams(**v["service"]["foxglove"]),
        ),
        sim=sim_params(raw),
        console_actions=tuple(
            parse_console_script(v.get("console", {}), CONTROL_COMMANDS, STATUS_CONDITION_KEYS)
        ),
        device_settings=device_settings(raw),
    )


def load_params(files: list[Path], overrides: list[str]) -> RuntimeParams:
    """Load, validate and build in one go (the sim section included)."""
    return build_params(load_raw(files, overrides))


def sim_params(raw: RawConfig) -> Any:
    """The simulated world's params from the config's ``sim`` section (validated by drivers.sim).

    Each problem is re-labelled with the file (or ``--set``) that set the offending key.
    """
    from drivers.sim.params import SimParams

    marker = "<sim-source>"
    try:
        return SimParams.from_mapping(raw.values.get("sim", {}), marker)
    except ConfigError as exc:
        raise ConfigError([_relabel(p, marker, raw.sources) for p in exc.problems]) from exc


DEVICE_NAMES = ("haptic_bus", "arm_bus", "autopilot", "mocap")

REAL_DRIVER_FACTORIES = {
    "dynamixel": "drivers.dynamixel.factory",
    "mavlink": "drivers.mavlink.factory",
    "natnet": "drivers.natnet.factory",
}
"""Driver name -> the module that builds it. Each such module has
``parse_settings(device, section, path) -> settings`` (raises ConfigError whose problems start with the
full key path, e.g. ``devices.haptic_bus.port: ...``) and
``create(device, settings, clock, params) -> port``."""


def _factory(device: str, driver: str) -> Any | None:
    """The factory module of a real driver, or None for ``sim`` and ``mock``."""
    module_name = REAL_DRIVER_FACTORIES.get(driver)
    if module_name is None:
        return None
    import importlib

    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name is not None and module_name.startswith(exc.name):
            raise ConfigError(
                [
                    f"devices.{device}.driver: the {driver!r} driver is not in this build "
                    f"({module_name} is missing)"
                ]
            ) from exc
        raise


def device_settings(raw: RawConfig) -> dict[str, Any]:
    """Validate and build the settings of every device on a real driver (all problems at once), each
    problem labelled with the file (or ``--set``) that set the key."""
    out: dict[str, Any] = {}
    problems: list[str] = []
    for name in DEVICE_NAMES:
        section = raw.values["devices"][name]
        try:
            factory = _factory(name, section["driver"])
            if factory is not None:
                out[name] = factory.parse_settings(name, section, f"devices.{name}")
        except ConfigError as exc:
            problems += [_label_source(p, raw.sources) for p in exc.problems]
    if problems:
        raise ConfigError(problems)
    return out


def _source_of(problem: str, sources: Mapping[str, str]) -> str | None:
    """The file (or ``--set``) that set the key a ``key.path: ...`` problem names, or its nearest parent."""
    parts = problem.split(":", 1)[0].split(".")
    for n in range(len(parts), 0, -1):
        src = sources.get(".".join(parts[:n]))
        if src is not None:
            return src
    return None


def _label_source(problem: str, sources: Mapping[str, str]) -> str:
    """Prefix ``key.path: rest`` with the source that set the key (unchanged when none did)."""
    src = _source_of(problem, sources)
    return problem if src is None else f"{src}: {problem}"


def _relabel(problem: str, marker: str, sources: Mapping[str, str]) -> str:
    if not problem.startswith(marker + ": "):
        return problem
    rest = problem[len(marker) + 2 :]
    return f"{_source_of(rest, sources) or 'sim defaults'}: {rest}"


@dataclass
class Devices:
    """The four device ports plus, in simulation, the world (for /sim/truth)."""

    haptic_bus: ServoBus
    arm_bus: ServoBus
    autopilot: Autopilot
    mocap: Mocap
    world: Any | None = None


def build_devices(params: RuntimeParams, clock: Clock, seed: int) -> Devices:
    """Instantiate each configured driver; ``sim`` devices share one simulated world."""
    v = params.raw.values
    drivers = {name: v["devices"][name]["driver"] for name in ("haptic_bus", "arm_bus", "autopilot", "mocap")}
    world = None
    if "sim" in drivers.values():
        from drivers.sim.world import World

        world = World(
            params.sim,
            seed=seed,
            haptic_urdf=params.haptic_urdf,
            simulate_haptic=drivers["haptic_bus"] == "sim",  # else nobody reads the world's haptic arm
        )
        _schedule_stalls(params.sim.faults, clock)
    from drivers.mock import sim_devices, static

    def pick(name: str, sim_factory: Any, mock_factory: Any) -> Any:
        if drivers[name] == "sim":
            return sim_factory()
        if drivers[name] == "mock":
            return mock_factory()
        factory = _factory(name, drivers[name])
        if factory is None or name not in params.device_settings:
            raise ConfigError([f"devices.{name}.driver: {drivers[name]!r} is not available in this build"])
        return factory.create(name, params.device_settings[name], clock, params)

    home = np.zeros(5)
    return Devices(
        haptic_bus=pick(
            "haptic_bus",
            lambda: sim_devices.SimHapticBus(world, clock, v["devices"]["haptic_bus"].get("ids")),
            lambda: static.StaticServoBus("haptic_bus", clock, home),
        ),
        arm_bus=pick(
            "arm_bus",
            lambda: sim_devices.SimArmBus(world, clock, v["devices"]["arm_bus"].get("ids")),
            lambda: static.StaticServoBus("arm_bus", clock, np.zeros(3)),
        ),
        autopilot=pick(
            "autopilot",
            lambda: sim_devices.SimAutopilot(
                world,
                clock,
                params.control.position_control.mass_kg,
                params.control.thrust_model.hover_thrust_normalized,
            ),
            lambda: static.StaticAutopilot(clock),
        ),
        mocap=pick(
            "mocap",
            lambda: sim_devices.SimMocap(world, clock),
            lambda: static.StaticMocap(clock),
        ),
        world=world,
    )


def _schedule_stalls(faults: Sequence[Any], clock: Clock) -> None:
    """The ``stall`` faults of ``sim.faults``: on a virtual clock, windows in which every daemon task
    stops (``VirtualClock.add_stall``); a real-time clock cannot stop its own process (rehearse a stall
    on the wire with ``kill -STOP`` / ``kill -CONT``), so there they are refused."""
    stalls = [f for f in faults if f.kind == "stall"]
    if not stalls:
        return
    add_stall = getattr(clock, "add_stall", None)
    if add_stall is None:
        raise ConfigError(
            [
                "sim.faults: a stall is rehearsed on the virtual clock (teleopd sim) only; against a "
                "running daemon use kill -STOP <pid> / kill -CONT <pid>"
            ]
        )
    for f in stalls:
        add_stall(f.at_s, f.duration_s)


def run_emulators(
    devices: Sequence[str],
    *,
    scenario: Path,
    config_files: Sequence[Path],
    overrides: Sequence[str],
    seed: int,
    options: Mapping[str, Mapping[str, Any]],
    on_ready: Callable[[dict[str, str]], None],
    install_signals: Callable[[Callable[[], None]], None],
    truth_out: Path | None = None,
    truth_hz: float = 50.0,
) -> None:
    """``teleopd emulate``: wire-level emulators of ``devices`` over one simulated world (the scenario's
    sim section) on the monotonic clock, until a signal; ``on_ready`` gets the ``--set`` overrides that
    point ``teleopd run`` at them. ``truth_out``: also record the world's ``/sim/truth`` at ``truth_hz``
    to that MCAP (stamped on this process's clock: seconds since the emulators started), so a rehearsal
    shows what really happened beside the daemon's own recording.

    Raises:
        TeleopdError: the truth recording failed (e.g. a full disk), after the emulators stopped.
    """
    import asyncio

    from drivers.emulators.serve import serve
    from drivers.sim.world import World
    from teleopd.clock import MonotonicClock
    from teleopd.daemon import sim_truth_record
    from teleopd.record.writer import McapRecorder

    params = load_params([scenario, *config_files], list(overrides))
    clock = MonotonicClock()
    world = World(params.sim, seed=seed, haptic_urdf=params.haptic_urdf)
    if any(f.kind == "stall" for f in params.sim.faults):
        import structlog

        structlog.get_logger("teleopd.emulate").warning(
            "stall_not_emulated",
            detail="the emulators cannot stop the daemon: rehearse a stall with kill -STOP <pid>, "
            "then kill -CONT <pid>",
        )
    if "autopilot" in devices:
        world.hold_operator()  # the person starts when the daemon's first setpoint arrives
    thrust = params.control.thrust_model
    merged = {name: dict(opts) for name, opts in options.items()}
    merged.setdefault("autopilot", {}).update(
        hover_thrust_normalized=thrust.hover_thrust_normalized, hover_thrust_n=thrust.hover_thrust_n
    )
    # The emulated PX4 starts as the world does: armed in the air (the rehearsal start), or disarmed
    # on the ground; a takeoff climbs to the scenario's MIS_TAKEOFF_ALT.
    autopilot = params.sim.autopilot
    in_air = autopilot.start == "air_offboard"
    merged["autopilot"].setdefault("start_armed", in_air)
    merged["autopilot"].setdefault("start_mode", "OFFBOARD" if in_air else "POSCTL")
    merged["autopilot"].setdefault("takeoff_altitude_m", autopilot.takeoff_altitude_m)
    # The servos start as an earlier teleopd run left them (modes, Return Delay Time, current limits of
    # the config, torque on): the simulated haptic device is held from t = 0 as in the sim, rather than
    # falling onto its stops while the daemon configures it.
    for bus in ("haptic_bus", "arm_bus"):
        merged.setdefault(bus, {}).setdefault("preset", _servo_preset(params.raw.values["devices"][bus]))

    recorder: McapRecorder | None = None
    if truth_out is not None:
        recorder = McapRecorder(truth_out, queue_size=params.recorder_queue_size)
        meta = {"config_yaml": dump_yaml(params.raw), "seed": str(seed), "recorded_by": "teleopd emulate"}
        recorder.start({"teleopd": meta})

    async def record_truth(rec: McapRecorder) -> None:
        period_s = 1.0 / truth_hz
        t = clock.now()
        while True:
            t += period_s
            await clock.sleep_until(t)
            now = clock.now()
            world.advance_to(now)
            rec.offer_nowait("/sim/truth", now, sim_truth_record(world.truth_sample(), now))

    async def main() -> None:
        stop = asyncio.Event()
        install_signals(stop.set)
        truth = asyncio.ensure_future(record_truth(recorder)) if recorder is not None else None
        try:
            await serve(devices, world, clock, merged, stop, on_ready)
        finally:
            if truth is not None:
                truth.cancel()

    try:
        with asyncio.Runner(loop_factory=realtime_event_loop) as runner:
            runner.run(main())
    finally:
        if recorder is not None:
            recorder.close()


def _servo_preset(section: Mapping[str, Any]) -> dict[str, int | list[int]]:
    """The registers teleopd's Dynamixel driver would leave on the bus of ``section`` (its config)."""
    from drivers.dynamixel.tables import MODEL_FACTS, OPERATING_MODES

    units = [MODEL_FACTS[m].current_unit_a for m in section["models"]]
    current = [round(float(a) / u) for a, u in zip(section["current_limit_a"], units, strict=True)]
    return {
        "Operating Mode": [OPERATING_MODES[m] for m in section["operating_modes"]],
        "Return Delay Time": int(section["return_delay_time_us"]) // 2,
        "Current Limit": current,
        "Goal Current": current,
        "Torque Enable": 1,
    }


def device_checks(params: RuntimeParams) -> list[tuple[str, str, str, str]]:
    """``teleopd doctor``'s device lines ``(name, level, detail, fix)``: each device on a real driver is
    probed through that driver (read only); simulated and mock devices have nothing to probe."""
    v = params.raw.values
    out: list[tuple[str, str, str, str]] = []
    for name in DEVICE_NAMES:
        driver = v["devices"][name]["driver"]
        if driver in ("sim", "mock"):
            out.append((name, "ok", f"driver {driver}: nothing to probe", ""))
            continue
        factory = _factory(name, driver)
        doctor = getattr(factory, "doctor_checks", None)
        if doctor is None:
            out.append((name, "warn", f"the {driver} driver has no preflight probe", ""))
            continue
        out += doctor(name, params.device_settings[name], params)
    return out


# --- probes and calibration (read-only device tools of the CLI) -----------------------------------
def probe_servos(
    port: str, baud_rate: int | None, ids: Sequence[int] | None, scan_baud: bool
) -> tuple[list[dict[str, object]], str]:
    """``teleopd probe servos``: every servo found on ``port`` (read only) and a readable table."""
    from drivers.dynamixel.probe import format_servo_table
    from drivers.dynamixel.probe import probe_servos as probe

    rows = probe(port, baud_rate, ids, scan_baud)
    return rows, format_servo_table(rows)


def probe_autopilot(url: str, timeout_s: float) -> dict[str, object]:
    """``teleopd probe autopilot``: who answers at ``url`` (PX4, mode, armed, failsafe timeout)."""
    from drivers.mavlink.probe import probe_autopilot as probe

    return probe(url, timeout_s)


def probe_mocap(
    server: str, local: str | None, connection: str, command_port: int, data_port: int, seconds: float
) -> dict[str, object]:
    """``teleopd probe mocap``: the Motive server's versions, frame rate and rigid bodies."""
    from drivers.natnet.probe import probe_mocap as probe

    return probe(server, local, connection, command_port, data_port, seconds)


def calibrate_haptic(
    config_files: Sequence[Path],
    overrides: Sequence[str],
    port: str,
    wait_for_range: Callable[[], None],
    wait_for_home: Callable[[], None],
) -> dict[str, Any]:
    """``teleopd calibrate haptic``: the haptic bus on ``port`` with torque off; returns the site-config
    overlay (joint ranges and home pose) to write."""
    from drivers.dynamixel.calibrate import calibrate_haptic as calibrate
    from teleopd.clock import MonotonicClock

    params = load_params(
        list(config_files),
        [*overrides, "devices.haptic_bus.driver=dynamixel", f"devices.haptic_bus.port={port}"],
    )
    overlay: dict[str, Any] = calibrate(
        params.device_settings["haptic_bus"], wait_for_range, wait_for_home, MonotonicClock()
    )
    return overlay
