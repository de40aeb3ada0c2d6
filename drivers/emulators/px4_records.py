"""What the PX4 emulator records of what it received, for tests and the curious: setpoints, mocap
messages, commands, and its TIMESYNC estimate of the partner's clock (frozen records).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from drivers.emulators.px4_protocol import (
    Quat,
    Vec3,
)

if TYPE_CHECKING:
    pass


@dataclass(frozen=True)
class SetpointRecord:
    """The last accepted offboard setpoint, as it came (wire frames).

    ``kind``: ``body_rate``, ``attitude`` or ``position``. ``body_rate_frd_rad_s`` and ``quaternion_wire``
    (w, x, y, z, body FRD in PX4's local frame) are None when not used; ``thrust_normalized`` is the
    clamped thrust, None when the type_mask ignores it.
    """

    arrival_s: float
    kind: str
    type_mask: int
    body_rate_frd_rad_s: Vec3 | None
    quaternion_wire: Quat | None
    thrust_normalized: float | None


@dataclass(frozen=True)
class MocapRecord:
    """A mocap message as PX4 received it (wire frames, unconverted).

    ``kind``: ``odometry``, ``vision_position_estimate`` or ``att_pos_mocap``. ``quaternion_wxyz`` is the
    message's (ODOMETRY, ATT_POS_MOCAP) or built from its ZYX Euler angles (VISION_POSITION_ESTIMATE).
    ``fused``: whether EKF2 would fuse it [FS7] (ATT_POS_MOCAP and ODOMETRY with estimator MOCAP: no).
    """

    kind: str
    arrival_s: float
    time_usec: int
    position_m: Vec3
    quaternion_wxyz: Quat
    velocity_m_s: Vec3 | None
    frame_id: int | None
    estimator_type: int | None
    reset_counter: int
    fused: bool


@dataclass(frozen=True)
class CommandRecord:
    """One command handled: when, which (MAV_CMD), from whom, and the result (None: no ACK was sent)."""

    stamp_s: float
    command: int
    result: int | None
    source: tuple[int, int]


@dataclass(frozen=True)
class TimesyncEstimate:
    """One TIMESYNC round trip the emulator started: ``offset_s`` is the peer's clock minus the emulator's
    boot clock at the round trip's midpoint, ``rtt_s`` the round trip, ``samples`` the answers so far."""

    offset_s: float
    rtt_s: float
    samples: int
