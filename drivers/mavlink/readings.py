"""What the MAVLink driver reads besides the attitude: the quaternion, local position, battery and the
autopilot's identity (frozen records in teleopd's frames and SI units), and the small decoders they
need (PARAM_VALUE's bytewise INT32, enum names, addresses).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

_FLOAT_PACK = struct.Struct("<f")

_INT32_PACK = struct.Struct("<i")

_UINT32_PACK = struct.Struct("<I")


@dataclass(frozen=True)
class QuaternionReading:
    """ATTITUDE_QUATERNION in teleopd's frames: body FLU in W (w, x, y, z) and body rates FLU [rad/s]."""

    stamp_s: float
    quaternion_wxyz: np.ndarray
    body_rate_rad_s: np.ndarray


@dataclass(frozen=True)
class LocalPositionReading:
    """LOCAL_POSITION_NED (PX4's EKF estimate) in W: position [m] and velocity [m/s]."""

    stamp_s: float
    position_m: np.ndarray
    velocity_m_s: np.ndarray


@dataclass(frozen=True)
class BatteryReading:
    """BATTERY_STATUS: pack voltage [V] (NaN unknown), current [A] (NaN unknown), remaining in [0, 1]
    (NaN unknown)."""

    stamp_s: float
    voltage_v: float
    current_a: float
    remaining_fraction: float


@dataclass(frozen=True)
class AutopilotIdentity:
    """Who the target autopilot is, from its first heartbeat."""

    system_id: int
    component_id: int
    autopilot: str
    """MAV_AUTOPILOT name without the prefix, e.g. ``PX4``."""
    vehicle_type: str
    """MAV_TYPE name without the prefix, e.g. ``QUADROTOR``."""


def _enum_name(enum: str, value: int, prefix: str) -> str:
    entry = mavlink.enums.get(enum, {}).get(int(value))
    if entry is None:
        return str(value)
    name: str = entry.name
    return name[len(prefix) :] if name.startswith(prefix) else name


def _address_text(address: Any) -> str:
    """A source address for logs: ``host:port`` for UDP, ``the serial port`` for None."""
    if address is None:
        return "the serial port"
    if isinstance(address, tuple) and len(address) >= 2:
        return f"{address[0]}:{address[1]}"
    return str(address)


def _finite(*values: float) -> bool:
    return math.isfinite(sum(values)) or all(map(math.isfinite, values))


def decode_param_value(value: float, param_type: int) -> float | int:
    """PARAM_VALUE's float field -> the parameter's value: integer types are copied bytewise into the
    float by PX4 (section 6), so INT32/UINT32 are reinterpreted, not cast; REAL32 is returned as is."""
    if param_type == mavlink.MAV_PARAM_TYPE_INT32:
        return int(_INT32_PACK.unpack(_FLOAT_PACK.pack(value))[0])
    if param_type == mavlink.MAV_PARAM_TYPE_UINT32:
        return int(_UINT32_PACK.unpack(_FLOAT_PACK.pack(value))[0])
    if param_type in (mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_REAL64):
        return float(value)
    return int(value)
