"""``teleopd probe autopilot``: who is on a MAVLink link, and how it is set up for offboard.

One short session over the same driver the daemon uses: wait for the autopilot's heartbeat (the
first one whose ``autopilot`` field is not MAV_AUTOPILOT_INVALID), ask for AUTOPILOT_VERSION with
MAV_CMD_REQUEST_MESSAGE and read COM_OF_LOSS_T (fact sheet ``shared/protocols/mavlink-px4.md``
sections 3 and 6). Nothing is armed or commanded; no setpoint is sent.
"""

from __future__ import annotations

import asyncio
import dataclasses
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from drivers.mavlink.autopilot import MavlinkAutopilot
from drivers.mavlink.settings import (
    MavlinkSettings,
    MocapMessage,
    SerialPort,
    parse_mavlink_settings,
    parse_url,
)
from teleopd.clock import MonotonicClock
from teleopd.errors import ConfigError, DriverInitError, DriverTimeoutError

PROBE_SYSTEM_ID = 1
PROBE_COMPONENT_ID = 191
"""The probe talks as the companion computer (vehicle system 1, MAV_COMP_ID_ONBOARD_COMPUTER), the ids
the daemon uses by default; PX4 only refuses commands from its own system and component ids."""
ANSWER_TIMEOUT_MIN_S = 0.5
"""Each question after the heartbeat (version, parameter) gets at least this long to be answered [s]."""
ATTITUDE_WAIT_S = 1.0
"""How long the doctor waits for an ATTITUDE after the heartbeat [s] (PX4 streams it at 100 Hz)."""
IMU_WAIT_S = 1.0
"""How long the doctor waits for a HIGHRES_IMU after the heartbeat [s] (PX4 streams it at 50 Hz on an
Onboard link by default, ``mavlink_main.cpp``)."""
ODOMETRY_MIN_PX4 = (1, 14)
"""PX4 takes ODOMETRY poses in LOCAL_FRD from v1.14 (fact sheet section 7)."""
OFFBOARD_LOSS_ACTIONS = {
    0: "Position",
    1: "Altitude",
    2: "Stabilized",
    3: "Return",
    4: "Land",
    5: "Hold",
    6: "Terminate",
    7: "Disarm",
}
"""COM_OBL_RC_ACT values (fact sheet section 4)."""
_RELEASE_TYPE = 255
"""FIRMWARE_VERSION_TYPE_OFFICIAL: a release, printed without a suffix."""
_BYTE = 0xFF


def firmware_version_text(flight_sw_version: int) -> str:
    """AUTOPILOT_VERSION.flight_sw_version (major << 24 | minor << 16 | patch << 8 | type) as text:
    ``1.14.3`` for a release (type 255), else ``1.15.0-dev``/``-alpha``/``-beta``/``-rc``."""
    major = (flight_sw_version >> 24) & _BYTE
    minor = (flight_sw_version >> 16) & _BYTE
    patch = (flight_sw_version >> 8) & _BYTE
    kind = flight_sw_version & _BYTE
    text = f"{major}.{minor}.{patch}"
    if kind == _RELEASE_TYPE:
        return text
    entry = mavlink.enums["FIRMWARE_VERSION_TYPE"].get(kind)
    suffix = entry.name.removeprefix("FIRMWARE_VERSION_TYPE_").lower() if entry is not None else f"type{kind}"
    return f"{text}-{suffix}"


async def probe_autopilot_async(url: str, timeout_s: float) -> dict[str, object]:
    """See :func:`probe_autopilot`."""
    try:
        parse_url(url)
    except ValueError as exc:
        raise ConfigError([f"--url: found {url!r}, {exc}"]) from None
    if not timeout_s > 0.0:
        raise ConfigError([f"--timeout-s: found {timeout_s}, expected a number > 0"])
    settings = parse_mavlink_settings(
        {
            "url": url,
            "system_id": PROBE_SYSTEM_ID,
            "component_id": PROBE_COMPONENT_ID,
            "heartbeat_timeout_s": timeout_s,
            "attitude_rate_hz": 0.0,
            "attitude_target_rate_hz": 0.0,
            "imu_rate_hz": 0.0,
        },
        "probe",
    )
    clock = MonotonicClock()
    ap = MavlinkAutopilot("autopilot", settings, clock)
    await ap.open()  # waits up to timeout_s for the heartbeat
    try:
        if ap.identity is None:
            raise DriverTimeoutError(
                f"autopilot: no autopilot heartbeat on {url} within {timeout_s} s; check that PX4 runs and "
                "sends to this link (SITL: udpin:0.0.0.0:14540; serial: the device, MAV_x_CONFIG, "
                "MAV_x_MODE Onboard, the baud rate)"
            )
        answer_s = max(ANSWER_TIMEOUT_MIN_S, timeout_s)
        version_msg = await ap.request_message(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, answer_s)
        loss = await ap.read_param("COM_OF_LOSS_T")
        status = ap.status()
        ident = ap.identity
        return {
            "url": url,
            "system_id": ident.system_id,
            "component_id": ident.component_id,
            "autopilot": ident.autopilot,
            "vehicle_type": ident.vehicle_type,
            "armed": status.armed,
            "mode": status.mode,
            "firmware_version": (
                None if version_msg is None else firmware_version_text(int(version_msg.flight_sw_version))
            ),
            "offboard_loss_timeout_s": None if loss is None else float(loss),
        }
    finally:
        await ap.close()


def probe_autopilot(url: str, timeout_s: float) -> dict[str, object]:
    """Probe the autopilot at pymavlink connection string ``url``, waiting up to ``timeout_s`` [s].

    Returns ``system_id``, ``component_id``, ``autopilot`` (``PX4`` for MAV_AUTOPILOT_PX4),
    ``vehicle_type`` (MAV_TYPE name, e.g. ``QUADROTOR``), ``armed``, ``mode`` (pymavlink's PX4 name),
    ``firmware_version`` (from AUTOPILOT_VERSION; None if unanswered), ``offboard_loss_timeout_s``
    (COM_OF_LOSS_T [s]; None if unanswered), and the ``url``. Raises DriverTimeoutError naming the URL
    when no autopilot heartbeat arrives, DriverInitError when the link cannot be opened, ConfigError for a
    malformed URL. Runs its own event loop: call it from synchronous code (the CLI).
    """
    return asyncio.run(probe_autopilot_async(url, timeout_s))


Check = tuple[str, str, str, str]
"""A ``teleopd doctor`` line: (name, level ``ok``/``warn``/``fail``, detail, fix)."""


def doctor_checks(device: str, settings: MavlinkSettings, params: Any) -> list[Check]:
    """``teleopd doctor`` for an autopilot on the MAVLink driver: read only (no command, no setpoint, no
    stream-rate change). Checks that the link opens, that an autopilot answers and is PX4, its firmware
    (ODOMETRY needs PX4 >= 1.14), COM_OF_LOSS_T and COM_OBL_RC_ACT, that ATTITUDE streams, that
    HIGHRES_IMU streams (unless ``imu_rate_hz`` is 0: not used), and (from the
    config alone, whatever the link does) whether a UDP link is signed (:func:`signing_check`).
    ``params`` (RuntimeParams) is not needed. Runs its own event loop: call it from synchronous code."""
    del params
    checks = asyncio.run(_doctor(device, settings))
    signing = signing_check(device, settings)
    return checks if signing is None else [*checks, signing]


SIGNING_FIX = (
    "make a key (`openssl rand -hex 32 > /etc/teleopd/mavlink.key`, mode 0600) and set "
    "devices.autopilot.signing_key_file to it (udpin or serial: teleopd takes its signing timestamp "
    "from PX4's first signed packet); give PX4 the same key with a SETUP_SIGNING message (id 256) over "
    "its USB link while disarmed (PX4 stores it on the SD card, /mavlink/mavlink-signing-key.bin; "
    "PX4 with signing support, PX4-Autopilot PR #25284, user guide v1.18 'MAVLink Message Signing'; "
    "builds with that change's first form also need the parameter MAV_SIGN_CFG = 2). Older PX4 cannot "
    "sign: keep the "
    "link on a network only PX4 and the companion share, or use the serial/USB link"
)
"""What ``teleopd doctor`` says to do about an unsigned UDP link (sources: PX4 user guide, "MAVLink
Message Signing", docs.px4.io main and v1.18; PX4-Autopilot PR #25284 "feat(mavlink): mavlink signing
support", which first used MAV_SIGN_CFG: 0 off, 1 all links but USB, 2 all links)."""


def signing_check(device: str, settings: MavlinkSettings) -> Check | None:
    """The signing line of the doctor: ``warn`` for a UDP link without MAVLink 2 signing (anyone on the
    network can send packets with the autopilot's ids: teleopd drops those from another address once
    it has locked the autopilot's, but a sender that speaks first, or during a link loss, is taken for
    the autopilot), ``ok`` for a signed link; None for an unsigned serial link (a wire only the two ends
    share). From the config only; no I/O."""
    name = f"{device} signing"
    if settings.signing_key is not None:
        return (name, "ok", f"MAVLink 2 signing on ({settings.signing_key_file})", "")
    if isinstance(settings.endpoint, SerialPort):
        return None
    return (
        name,
        "warn",
        f"UDP link {settings.url} runs without MAVLink 2 signing: any host on the network can send "
        "packets with the autopilot's ids (teleopd drops those from another address than the autopilot's "
        "first heartbeat, but cannot tell a spoofer that speaks first or during a link loss)",
        SIGNING_FIX,
    )


async def _doctor(device: str, settings: MavlinkSettings) -> list[Check]:
    url = settings.url
    read_only = dataclasses.replace(
        settings, attitude_rate_hz=0.0, attitude_target_rate_hz=0.0, imu_rate_hz=0.0
    )
    ap = MavlinkAutopilot(device, read_only, MonotonicClock())
    try:
        await ap.open()
    except DriverInitError as exc:
        await ap.close()
        return [(device, "fail", str(exc), "fix the link, then run teleopd doctor again")]
    out: list[Check] = []
    try:
        ident = ap.identity
        if ident is None:
            return [
                (
                    device,
                    "fail",
                    f"no autopilot heartbeat on {url} within {settings.heartbeat_timeout_s} s",
                    "check that PX4 runs and sends to this link (SITL: port 14540; serial: MAV_x_CONFIG, "
                    "MAV_x_MODE Onboard, the baud rate); teleopd probe autopilot --url URL",
                )
            ]
        status = ap.status()
        detail = (
            f"{ident.autopilot} {ident.vehicle_type} (system {ident.system_id}, component "
            f"{ident.component_id}) on {url}: {'armed' if status.armed else 'disarmed'}, {status.mode}"
        )
        if ident.autopilot != "PX4":
            out.append((device, "warn", detail, "teleopd's modes, commands and failsafe assume PX4"))
        else:
            out.append((device, "ok", detail, ""))
        version = await ap.request_message(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, ANSWER_TIMEOUT_MIN_S)
        name = f"{device} firmware"
        if version is None:
            out.append((name, "warn", "AUTOPILOT_VERSION not answered", "check the firmware (PX4 >= 1.14)"))
        else:
            sw = int(version.flight_sw_version)
            text = firmware_version_text(sw)
            major_minor = ((sw >> 24) & _BYTE, (sw >> 16) & _BYTE)
            if settings.mocap_message is MocapMessage.ODOMETRY and major_minor < ODOMETRY_MIN_PX4:
                out.append(
                    (
                        name,
                        "warn",
                        f"PX4 {text}: ODOMETRY in LOCAL_FRD needs PX4 >= 1.14",
                        "update PX4, or set devices.autopilot.mocap_message: vision_position_estimate",
                    )
                )
            else:
                out.append((name, "ok", f"{ident.autopilot} {text}", ""))
        loss = await ap.read_param("COM_OF_LOSS_T")
        if loss is None:
            out.append((f"{device} COM_OF_LOSS_T", "warn", "not answered", "read it in QGroundControl"))
        else:
            out.append((f"{device} COM_OF_LOSS_T", "ok", f"{float(loss):g} s offboard-loss timeout", ""))
        action = await ap.read_param("COM_OBL_RC_ACT")
        if action is None:
            out.append((f"{device} COM_OBL_RC_ACT", "warn", "not answered", "read it in QGroundControl"))
        else:
            what = OFFBOARD_LOSS_ACTIONS.get(int(action), "unknown")
            out.append((f"{device} COM_OBL_RC_ACT", "ok", f"{int(action)} ({what}) on offboard loss", ""))
        if await _attitude_arrives(ap):
            out.append((f"{device} ATTITUDE", "ok", "streaming", ""))
        else:
            out.append(
                (
                    f"{device} ATTITUDE",
                    "warn",
                    f"no ATTITUDE within {ATTITUDE_WAIT_S} s of the heartbeat",
                    "set the link's MAV_x_MODE to Onboard (it streams ATTITUDE)",
                )
            )
        if settings.imu_rate_hz > 0.0:
            out.append(await _imu_check(device, ap, settings.imu_rate_hz))
        return out
    finally:
        await ap.close()


async def _imu_check(device: str, ap: MavlinkAutopilot, rate_hz: float) -> Check:
    """Whether HIGHRES_IMU (the accelerometer the extraction detector's velocity uses) streams at PX4's
    own rate (the doctor asks for no rate)."""
    name = f"{device} HIGHRES_IMU"
    if await ap.wait_message(mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, IMU_WAIT_S) is not None:
        return (name, "ok", f"streaming (teleopd asks for {rate_hz:g} Hz when it runs)", "")
    return (
        name,
        "warn",
        f"no HIGHRES_IMU within {IMU_WAIT_S} s of the heartbeat: the extraction detector would fall back "
        "to the mocap-only velocity",
        "set the link's MAV_x_MODE to Onboard (it streams HIGHRES_IMU; teleopd asks for "
        "devices.autopilot.imu_rate_hz at connect), or set devices.autopilot.imu_rate_hz: 0 to fly "
        "without it",
    )


async def _attitude_arrives(ap: MavlinkAutopilot) -> bool:
    if ap.latest_attitude() is not None:
        return True
    msg = await ap.wait_message(mavlink.MAVLINK_MSG_ID_ATTITUDE, ATTITUDE_WAIT_S)
    return msg is not None
