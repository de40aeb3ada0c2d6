"""``teleopd probe mocap``: connect to a Motive server, listen for a while, report what it streams.

Read-only towards Motive (NAT_CONNECT, a model-definition request, keep-alives, echo requests,
NAT_DISCONNECT in unicast): it changes no setting. The answer is plain JSON-able data.
"""

from __future__ import annotations

import asyncio
import math
from typing import Any

from drivers.natnet.frame_parse import FrameBodies
from drivers.natnet.frames import position_to_world, quaternion_to_world
from drivers.natnet.link import NatNetLink
from drivers.natnet.records import version_str
from drivers.natnet.settings import DEFAULTS, parse_settings
from teleopd.clock import MonotonicClock
from teleopd.ports import Clock


def _probe_settings(
    server: str,
    local: str | None,
    connection: str,
    command_port: int,
    data_port: int,
    up_axis: str,
    group: str,
) -> Any:
    section = {
        "server_address": server,
        "local_address": local or "",
        "connection": connection,
        "command_port": command_port,
        "data_port": data_port,
        "up_axis": up_axis,
        "multicast_group": group,
        "echo_interval_s": 0.0,
    }
    return parse_settings(section, "probe")


async def probe_mocap_async(
    server: str,
    local: str | None,
    connection: str,
    command_port: int,
    data_port: int,
    seconds: float,
    *,
    up_axis: str = "y",
    multicast_group: str = DEFAULTS.multicast_group,
    clock: Clock | None = None,
) -> dict[str, object]:
    """:func:`probe_mocap` on the running event loop (for callers that already have one)."""
    settings = _probe_settings(server, local, connection, command_port, data_port, up_axis, multicast_group)
    clock = clock if clock is not None else MonotonicClock()
    bodies: dict[int, dict[str, object]] = {}
    first: list[FrameBodies] = []
    last: list[FrameBodies] = []
    received = [0]

    def on_frame(frame: FrameBodies, arrival_s: float) -> None:
        received[0] += 1
        if not first:
            first.append(frame)
        last[:] = [frame]
        for body in frame.rigid_bodies:
            position: list[float] | None = None
            quaternion: list[float] | None = None
            if math.isfinite(body.x_m + body.y_m + body.z_m):
                position = list(position_to_world(body.x_m, body.y_m, body.z_m, up_axis))
            q = quaternion_to_world(body.qx, body.qy, body.qz, body.qw, up_axis)
            if q is not None:
                quaternion = list(q)
            bodies[body.id] = {
                "id": body.id,
                "tracking_valid": body.tracking_valid,
                "position_m": position,
                "quaternion_wxyz": quaternion,
                "mean_error_m": body.mean_error_m if math.isfinite(body.mean_error_m) else None,
                "frame_number": frame.frame_number,
                "timestamp_s": frame.timestamp_s,
            }

    link = NatNetLink(settings, clock, on_frame, device="probe", log_connect=False)
    info = await link.open()
    t0 = clock.now()
    try:
        if seconds > 0:
            await clock.sleep_until(t0 + seconds)
    finally:
        elapsed = clock.now() - t0
        await link.close()
    names = link.model_definitions.rigid_body_names() if link.model_definitions is not None else {}
    for body_id, entry in bodies.items():
        entry["name"] = names.get(body_id)
    return {
        "server": f"{settings.server_address}:{settings.command_port}",
        "connection": settings.connection,
        "server_application": info.application,
        "server_version": version_str(info.application_version),
        "natnet_version": version_str(info.natnet_version),
        "clock_frequency_hz": info.clock_frequency_hz,
        "frame_rate_hz": _frame_rate(first, last, received[0], elapsed, info.clock_frequency_hz),
        "frames_received": received[0],
        "frames_missed": link.frames_missed,
        "packets_dropped": dict(link.bad.counts),
        "seconds": elapsed,
        "rigid_bodies": [bodies[k] for k in sorted(bodies)],
    }


def _frame_rate(
    first: list[FrameBodies],
    last: list[FrameBodies],
    received: int,
    elapsed_s: float,
    frequency_hz: int | None,
) -> float | None:
    """Frame-number delta over the camera-stamp delta (Motive's own rate, immune to network jitter),
    else frames received per second of listening; None with fewer than two frames."""
    if received < 2 or not first or not last:
        return None
    a, b = first[0], last[0]
    if (
        frequency_hz
        and b.stamp_mid_exposure_ticks > a.stamp_mid_exposure_ticks
        and b.frame_number > a.frame_number
    ):
        return (
            (b.frame_number - a.frame_number)
            * frequency_hz
            / (b.stamp_mid_exposure_ticks - a.stamp_mid_exposure_ticks)
        )
    return received / elapsed_s if elapsed_s > 0 else None


def probe_mocap(
    server: str,
    local: str | None,
    connection: str,
    command_port: int,
    data_port: int,
    seconds: float,
    *,
    up_axis: str = "y",
    multicast_group: str = DEFAULTS.multicast_group,
) -> dict[str, object]:
    """Connect to Motive at ``server`` and listen ``seconds`` [s]; what it streams, as JSON-able data.

    Keys: server, connection, server_application, server_version, natnet_version, clock_frequency_hz,
    frame_rate_hz (measured; None with fewer than two frames), frames_received, frames_missed,
    packets_dropped, seconds, rigid_bodies: a list (by id) of {id, name (from the model definitions, or
    None), tracking_valid, position_m [3] in teleopd's world (from ``up_axis``), quaternion_wxyz [4],
    mean_error_m, frame_number, timestamp_s (Motive's clock)} from the last frame that carried each
    body (position / quaternion None when the stream held no usable numbers).

    Raises ConfigError for bad arguments, DriverInitError (sockets, unknown NatNet version, connection
    type not what Motive streams) and DriverTimeoutError naming the server when nothing answers. Blocks
    the calling thread (runs its own event loop): for the CLI, not for a running daemon.
    """
    return asyncio.run(
        probe_mocap_async(
            server,
            local,
            connection,
            command_port,
            data_port,
            seconds,
            up_axis=up_axis,
            multicast_group=multicast_group,
        )
    )
