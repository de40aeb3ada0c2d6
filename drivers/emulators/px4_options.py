"""The PX4 emulator's arguments and ``emulators.autopilot`` options: their checks, types and coercion
(every problem named with its key), for :class:`~drivers.emulators.px4.Px4Emulator` and
:func:`~drivers.emulators.px4.create_emulator`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from drivers.emulators.px4_commander import (
    default_mode_for_start,
)

if TYPE_CHECKING:
    pass


MAX_STREAM_RATE_HZ = 1000.0
"""Fastest stream SET_MESSAGE_INTERVAL may ask for here (1 ms; PX4 limits by link bandwidth)."""


# ---- arguments and options -------------------------------------------------------------------------


def _check_arguments(
    *,
    system_id: Any,
    component_id: Any,
    com_of_loss_t_s: Any,
    start_mode: Any,
    hover_thrust_normalized: Any,
    hover_thrust_n: Any,
    rates: tuple[Any, ...],
    world_frame: Any,
    offboard_loss_action: Any,
    hold_controller: Any,
) -> list[str]:
    problems: list[str] = []
    for name, value in (("system_id", system_id), ("component_id", component_id)):
        if not _is_int(value) or not 1 <= value <= 255:
            problems.append(f"{name}: found {value!r}, expected an integer in 1..255")
    if not _is_number(com_of_loss_t_s) or not 0.0 <= com_of_loss_t_s <= 60.0:
        problems.append(
            f"com_of_loss_t_s: found {com_of_loss_t_s!r}, expected a number in 0..60 s (COM_OF_LOSS_T)"
        )
    try:
        default_mode_for_start(str(start_mode))
    except KeyError as exc:
        problems.append(f"start_mode: {exc.args[0]}")
    if not _is_number(hover_thrust_normalized) or not 0.0 < hover_thrust_normalized < 1.0:
        problems.append(
            f"hover_thrust_normalized: found {hover_thrust_normalized!r}, expected a number in (0, 1)"
        )
    if not _is_number(hover_thrust_n) or not hover_thrust_n > 0.0:
        problems.append(f"hover_thrust_n: found {hover_thrust_n!r}, expected a number > 0 [N]")
    for rate in rates:
        if not _is_number(rate) or not 0.0 <= rate <= MAX_STREAM_RATE_HZ:
            problems.append(f"stream rate: found {rate!r}, expected a number in 0..{MAX_STREAM_RATE_HZ:g} Hz")
    if world_frame not in ("flu", "enu"):
        problems.append(f"world_frame: found {world_frame!r}, expected 'flu' or 'enu'")
    if not _is_int(offboard_loss_action) or not 0 <= offboard_loss_action <= 7:
        problems.append(
            f"offboard_loss_action: found {offboard_loss_action!r}, expected an integer 0..7 (COM_OBL_RC_ACT)"
        )
    if hold_controller not in ("position", "level"):
        problems.append(f"hold_controller: found {hold_controller!r}, expected 'position' or 'level'")
    return problems


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(float(v))


_OPTION_TYPES: Mapping[str, str] = {
    "system_id": "int",
    "component_id": "int",
    "listen_host": "str",
    "listen_port": "port",
    "target_host": "str",
    "target_port": "port",
    "com_of_loss_t_s": "float",
    "start_mode": "str",
    "start_armed": "bool",
    "takeoff_altitude_m": "float",
    "takeoff_speed_m_s": "float",
    "hover_thrust_normalized": "float",
    "hover_thrust_n": "float",
    "heartbeat_rate_hz": "float",
    "attitude_rate_hz": "float",
    "attitude_quaternion_rate_hz": "float",
    "local_position_rate_hz": "float",
    "timesync_rate_hz": "float",
    "world_frame": "str",
    "offboard_loss_action": "int",
    "resume_offboard_on_signal": "bool",
    "rc_available": "bool",
    "rc_loss_action": "int",
    "hold_controller": "str",
    "disarm_land_delay_s": "float",
    "disarm_preflight_delay_s": "float",
}
"""The ``options`` :func:`create_emulator` takes (each the constructor argument of that name, except
``listen_host``/``listen_port`` and ``target_host``/``target_port``, which make ``listen`` and ``target``)."""


def _coerce(raw: Any, kind: str) -> Any:
    """An option value as ``kind`` (int, float, bool, str, port); ValueError says what is expected."""
    if kind == "str":
        if not isinstance(raw, str) or not raw.strip():
            raise ValueError("a non-empty string")
        return raw.strip()
    if kind == "bool":
        if isinstance(raw, bool):
            return raw
        if isinstance(raw, str) and raw.strip().lower() in ("true", "false", "1", "0", "yes", "no"):
            return raw.strip().lower() in ("true", "1", "yes")
        raise ValueError("true or false")
    if kind in ("int", "port"):
        if isinstance(raw, bool):
            raise ValueError("an integer")
        try:
            value = int(raw) if isinstance(raw, int) else int(str(raw).strip())
        except ValueError:
            raise ValueError("an integer") from None
        if kind == "port" and not 0 <= value <= 65535:
            raise ValueError("a UDP port in 0..65535")
        return value
    if isinstance(raw, bool):
        raise ValueError("a number")
    try:
        value_f = float(raw)
    except (TypeError, ValueError):
        raise ValueError("a number") from None
    if not math.isfinite(value_f):
        raise ValueError("a finite number")
    return value_f
