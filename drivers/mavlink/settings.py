"""Settings of the MAVLink autopilot driver (``devices.autopilot`` with ``driver: mavlink``).

:func:`parse_mavlink_settings` validates one config section and returns a frozen
:class:`MavlinkSettings`, or raises one :class:`~teleopd.errors.ConfigError` listing every problem,
each starting with the full key path (``devices.autopilot.url: found ..., expected ...``). Keys the
section does not set take the values of :data:`DEFAULTS` (the same values ``config/default.yaml``
documents; a unit test keeps the two equal).

Connection strings follow pymavlink's ``mavutil.mavlink_connection`` spelling for the three kinds this
driver supports:

* ``udpin:HOST:PORT`` (also ``udp:HOST:PORT``): listen on HOST:PORT and answer the address the
  autopilot's packets come from (PX4 SITL's onboard link sends to 14540);
* ``udpout:HOST:PORT``: send to HOST:PORT from an ephemeral port (the autopilot listens);
* ``DEVICE[,BAUD]`` (``/dev/ttyACM0,921600``): a serial port, raw 8N1, no flow control.
"""

from __future__ import annotations

import ipaddress
import termios
from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

from drivers.mavlink.frames import WorldFrame
from teleopd.errors import ConfigError


class MocapMessage(StrEnum):
    """Which MAVLink message carries the mocap pose to PX4's EKF2 (fact sheet section 7)."""

    ODOMETRY = "odometry"
    """ODOMETRY (331), estimator_type VISION, pose frame LOCAL_FRD or LOCAL_NED (PX4 >= 1.14)."""
    VISION_POSITION_ESTIMATE = "vision_position_estimate"
    """VISION_POSITION_ESTIMATE (102): position + ZYX Euler angles, no velocity (any PX4 version)."""


class StopAction(StrEnum):
    """What teleopd commands on stop when it was steering (armed, OFFBOARD, streaming)."""

    HOLD = "hold"
    LAND = "land"


@dataclass(frozen=True)
class UdpIn:
    """Listen on ``host:port``; the peer is learnt from the autopilot's packets."""

    host: str
    port: int


@dataclass(frozen=True)
class UdpOut:
    """Send to ``host:port`` (the autopilot listens there)."""

    host: str
    port: int


@dataclass(frozen=True)
class SerialPort:
    """A serial device (USB CDC or a TELEM UART) at ``baud`` bit/s."""

    device: str
    baud: int


Endpoint = UdpIn | UdpOut | SerialPort

DEFAULT_SERIAL_BAUD = 921600
"""bit/s when a serial URL names no baud: the PX4 TELEM 2 onboard default (SER_TEL2_BAUD); USB ignores it."""

_MAX_PORT = 65535
_MAX_MAVLINK_ID = 255
"""System and component ids are uint8 on the wire (MAVLink common.xml); 0 means broadcast."""

DEFAULTS: Mapping[str, Any] = {
    "url": "udpin:0.0.0.0:14540",
    "system_id": 1,
    "component_id": 191,
    "heartbeat_timeout_s": 2.0,
    "command_timeout_s": 0.5,
    "command_retries": 2,
    "mocap_message": "odometry",
    "world_frame": "flu",
    "stop_action": "hold",
    "signing_key_file": "",
    "attitude_rate_hz": 250.0,
    "attitude_target_rate_hz": 50.0,
    "thrust_max_age_s": 0.25,
    "imu_rate_hz": 250.0,
    "imu_max_age_s": 0.02,
}
"""Values for keys a section leaves out (the same as config/default.yaml's ``devices.autopilot``):
PX4 SITL's onboard port; the vehicle's system id and MAV_COMP_ID_ONBOARD_COMPUTER; 2 missed 1 Hz
heartbeats; 0.5 s per command try and 2 retries (1.5 s in all, inside the daemon's 2 s close budget);
ODOMETRY in LOCAL_FRD; hold on stop; no signing; ATTITUDE at 250 Hz, the control rate (PX4 streams 100 Hz
on its onboard link by default, older than one 4 ms control tick by up to 10 ms); ATTITUDE_TARGET (the
thrust PX4 flies) at 50 Hz (PX4's onboard default is 10 Hz, ``mavlink_main.cpp``); a thrust older than
0.25 s (2.5 periods of PX4's default rate, should the rate request be refused) is not reported;
HIGHRES_IMU (the accelerometer's specific force, for the detection velocity) at 250 Hz, asked as
ATTITUDE is (PX4 sends one per ``vehicle_imu`` sample, ``IMU_INTEG_RATE`` default 200 Hz, so it delivers
at most that; onboard default 50 Hz, ``mavlink_main.cpp``), and not reported when older than 0.02 s
(4 periods at 200 Hz)."""

_KEYS = ("driver", *DEFAULTS)


@dataclass(frozen=True)
class MavlinkSettings:
    """One autopilot link, validated.

    ``system_id``/``component_id`` are teleopd's own ids on the link (a companion computer: the
    vehicle's system id, component 191). The autopilot is found from its HEARTBEAT, not configured.
    ``signing_key`` is the 32-byte MAVLink 2 signing secret read from ``signing_key_file`` (None: off).
    ``attitude_rate_hz`` is asked of PX4 for ATTITUDE with SET_MESSAGE_INTERVAL (0: leave PX4's rate),
    ``attitude_target_rate_hz`` likewise for ATTITUDE_TARGET. ``thrust_max_age_s``: the attitude reading
    carries the thrust of the newest ATTITUDE_TARGET only if it arrived at most this long before the
    ATTITUDE (else NaN) [s]. ``imu_rate_hz`` is asked of PX4 for HIGHRES_IMU (0: not asked and not used:
    the reading's ``specific_force_m_s2`` stays None); ``imu_max_age_s``: the reading carries the newest
    HIGHRES_IMU's specific force only if it arrived at most this long before the ATTITUDE (or after it),
    else None [s].
    """

    url: str
    endpoint: Endpoint
    system_id: int
    component_id: int
    heartbeat_timeout_s: float
    command_timeout_s: float
    command_retries: int
    mocap_message: MocapMessage
    world_frame: WorldFrame
    stop_action: StopAction
    signing_key_file: str
    signing_key: bytes | None
    attitude_rate_hz: float
    attitude_target_rate_hz: float
    thrust_max_age_s: float
    imu_rate_hz: float
    imu_max_age_s: float

    @property
    def command_budget_s(self) -> float:
        """Longest a command waits for its ACK over all tries [s]."""
        return self.command_timeout_s * (self.command_retries + 1)


class _BadValueError(Exception):
    """One bad value; the message is what was expected."""


def parse_url(url: object) -> Endpoint:
    """A pymavlink-style connection string -> an :class:`Endpoint`; ValueError says what is expected."""
    expected = (
        "expected udpin:HOST:PORT, udpout:HOST:PORT or a serial DEVICE[,BAUD] "
        "such as udpin:0.0.0.0:14540 or /dev/ttyACM0,921600"
    )
    if not isinstance(url, str) or not url.strip():
        raise ValueError(expected)
    text = url.strip()
    kind, sep, rest = text.partition(":")
    if sep and kind in ("udpin", "udp", "udpout"):
        host, sep2, port_text = rest.rpartition(":")
        if not sep2 or not host or not port_text.isdigit():
            raise ValueError(f"{expected} (HOST:PORT is malformed)")
        port = int(port_text)
        if kind == "udpout" and not 0 < port <= _MAX_PORT:
            raise ValueError(f"a port in 1..{_MAX_PORT} (udpout needs the autopilot's port)")
        if not 0 <= port <= _MAX_PORT:
            raise ValueError(f"a port in 0..{_MAX_PORT}")
        _check_host(host)
        return UdpOut(host, port) if kind == "udpout" else UdpIn(host, port)
    if text.startswith("/") or text.upper().startswith("COM"):
        device, _, baud_text = text.partition(",")
        baud = DEFAULT_SERIAL_BAUD
        if baud_text:
            if not baud_text.strip().isdigit():
                raise ValueError(f"{expected} (the baud rate {baud_text!r} is not a number)")
            baud = int(baud_text)
        if not hasattr(termios, f"B{baud}"):
            raise ValueError(f"a baud rate this system supports (e.g. 57600, 115200, 921600), not {baud}")
        return SerialPort(device, baud)
    raise ValueError(expected)


def _check_host(host: str) -> None:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        if not all(part and (part.isalnum() or "-" in part) for part in host.split(".")):
            raise ValueError(f"a host name or IP address, not {host!r}") from None


def _int_in(v: Any, lo: int, hi: int) -> int:
    if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
        raise _BadValueError(f"an integer in {lo}..{hi}")
    return v


def _positive(v: Any, most: float) -> float:
    """A number in (0, ``most``] (issue 13 item 9: every numeric option has a physical bound)."""
    if isinstance(v, bool) or not isinstance(v, int | float) or not 0.0 < float(v) <= most:
        raise _BadValueError(f"a number in (0, {most:g}]")
    return float(v)


def _nonneg(v: Any, most: float) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not 0.0 <= float(v) <= most:
        raise _BadValueError(f"a number in [0, {most:g}]")
    return float(v)


def _enum(cls: type[StrEnum]) -> Any:
    def parse(v: Any) -> Any:
        try:
            return cls(v)
        except ValueError:
            raise _BadValueError("one of " + ", ".join(repr(m.value) for m in cls)) from None

    return parse


def _url(v: Any) -> Endpoint:
    try:
        return parse_url(v)
    except ValueError as exc:
        raise _BadValueError(str(exc)) from None


def read_signing_key(path: Path) -> bytes:
    """The 32-byte MAVLink 2 signing secret from a file holding it as 64 hex digits (whitespace ignored).

    Raises _BadValueError naming what is wrong (missing file, unreadable, wrong length or not hex).
    """
    try:
        text = path.read_text(encoding="ascii")
    except FileNotFoundError:
        raise _BadValueError(f"an existing key file (no file at {str(path)!r})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise _BadValueError(f"a readable key file of 64 hex digits ({path}: {exc})") from None
    digits = "".join(text.split())
    try:
        key = bytes.fromhex(digits)
    except ValueError:
        raise _BadValueError(f"a key file of 64 hex digits ({path} holds non-hex characters)") from None
    if len(key) != 32:
        raise _BadValueError(
            f"a key file of 64 hex digits, the 32-byte secret ({path} holds {len(key)} bytes)"
        )
    return key


def parse_mavlink_settings(section: Mapping[str, Any], path: str) -> MavlinkSettings:
    """Validate ``section`` (the mapping at config key ``path``, e.g. ``devices.autopilot``).

    Returns the settings; raises ConfigError with every problem, each starting with its full key path.
    Reads ``signing_key_file`` when it is set (relative paths are relative to the working directory).
    Not for the hot loop (called once at config load).
    """
    problems: list[str] = []
    for key in section:
        if key not in _KEYS:
            problems.append(f"{path}.{key}: unknown key; expected one of: {', '.join(sorted(_KEYS))}")
    merged = {**DEFAULTS, **{k: v for k, v in section.items() if k in DEFAULTS}}
    parsers: dict[str, Any] = {
        "url": _url,
        "system_id": lambda v: _int_in(v, 1, _MAX_MAVLINK_ID),
        "component_id": lambda v: _int_in(v, 1, _MAX_MAVLINK_ID),
        "heartbeat_timeout_s": lambda v: _positive(v, 60.0),
        "command_timeout_s": lambda v: _positive(v, 60.0),
        "command_retries": lambda v: _int_in(v, 0, 10),
        "mocap_message": _enum(MocapMessage),
        "world_frame": _enum(WorldFrame),
        "stop_action": _enum(StopAction),
        "signing_key_file": lambda v: (
            v if isinstance(v, str) else _raise(_BadValueError("a path (or '' for off)"))
        ),
        "attitude_rate_hz": lambda v: _nonneg(v, 1000.0),  # MAVLink streams: PX4 sends at most ~1 kHz
        "attitude_target_rate_hz": lambda v: _nonneg(v, 1000.0),
        "thrust_max_age_s": lambda v: _positive(v, 10.0),
        "imu_rate_hz": lambda v: _nonneg(v, 1000.0),
        "imu_max_age_s": lambda v: _positive(v, 1.0),  # an acceleration older than 1 s aids nothing
    }
    parsed: dict[str, Any] = {}
    for key, parse in parsers.items():
        try:
            parsed[key] = parse(merged[key])
        except _BadValueError as exc:
            problems.append(f"{path}.{key}: found {merged[key]!r}, expected {exc}")
    key_bytes: bytes | None = None
    key_file = parsed.get("signing_key_file", "")
    if key_file:
        try:
            key_bytes = read_signing_key(Path(key_file))
        except _BadValueError as exc:
            problems.append(f"{path}.signing_key_file: found {key_file!r}, expected {exc}")
    if key_bytes is not None and isinstance(parsed.get("url"), UdpOut):
        problems.append(
            f"{path}.signing_key_file: found {key_file!r} with a udpout url, expected signing only on a link "
            "where the autopilot speaks first (udpin or serial): teleopd takes its signing timestamp from "
            "the autopilot's first signed packet"
        )
    if problems:
        raise ConfigError(problems)
    return MavlinkSettings(
        url=str(merged["url"]).strip(),
        endpoint=parsed["url"],
        system_id=parsed["system_id"],
        component_id=parsed["component_id"],
        heartbeat_timeout_s=parsed["heartbeat_timeout_s"],
        command_timeout_s=parsed["command_timeout_s"],
        command_retries=parsed["command_retries"],
        mocap_message=parsed["mocap_message"],
        world_frame=parsed["world_frame"],
        stop_action=parsed["stop_action"],
        signing_key_file=key_file,
        signing_key=key_bytes,
        attitude_rate_hz=parsed["attitude_rate_hz"],
        attitude_target_rate_hz=parsed["attitude_target_rate_hz"],
        thrust_max_age_s=parsed["thrust_max_age_s"],
        imu_rate_hz=parsed["imu_rate_hz"],
        imu_max_age_s=parsed["imu_max_age_s"],
    )


def _raise(exc: Exception) -> Any:
    raise exc
