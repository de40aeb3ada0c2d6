"""What the Motive-like emulator streams: pose sources, the tracked scene, frames, models, garbage.

Pose sources give samples ``(frame_index, capture_s, position_world_m, quaternion_wxyz)`` on the
emulator's clock, in teleopd's world W; :class:`Scene` turns one into a real-shaped NatNet frame in
Motive's axes (marker sets, rigid bodies in Motive's order, labeled markers), as Motive would.
"""

from __future__ import annotations

import math
import random
from collections.abc import Sequence
from typing import Any

from drivers.natnet.frames import position_from_world, quaternion_from_world
from drivers.natnet.records import (
    TRACKING_VALID,
    FrameOfData,
    LabeledMarkerData,
    MarkerSetData,
    MarkerSetDescription,
    ModelDefinitions,
    RigidBodyData,
    RigidBodyDescription,
)
from drivers.sim.mocap import quaternion_wxyz_from_euler

Sample = tuple[int, float, tuple[float, float, float], tuple[float, float, float, float]]
"""(frame index, capture time [s, emulator clock], position [m, W], quaternion (w, x, y, z) in W)."""

# ---- the known path (no world) --------------------------------------------------------------------
PATH_CENTER_M = (0.0, 0.0, 1.0)
"""Centre of the path without a world [m, W]: a hover height of 1 m over the room origin."""
PATH_RADIUS_M = 0.3
"""Radius of the horizontal circle [m]."""
PATH_PERIOD_S = 20.0
"""Time for one circle [s] (0.094 m/s: a slow, easily followed motion)."""
PATH_HEAVE_M = 0.1
"""Amplitude of the vertical motion at twice the circle's frequency [m]."""
PATH_TILT_RAD = 0.05
"""Amplitude of the roll and pitch oscillation [rad]."""


def path_pose(t_s: float) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    """The emulator's body pose without a world at time ``t_s`` [s]: (position [m, W], quaternion wxyz).

    A circle of :data:`PATH_RADIUS_M` about :data:`PATH_CENTER_M` every :data:`PATH_PERIOD_S`, heaving
    by :data:`PATH_HEAVE_M`, yawing with the circle and rocking by :data:`PATH_TILT_RAD`.
    """
    w = 2.0 * math.pi / PATH_PERIOD_S
    cx, cy, cz = PATH_CENTER_M
    position = (
        cx + PATH_RADIUS_M * math.cos(w * t_s),
        cy + PATH_RADIUS_M * math.sin(w * t_s),
        cz + PATH_HEAVE_M * math.sin(2.0 * w * t_s),
    )
    yaw = math.atan2(math.sin(w * t_s), math.cos(w * t_s))
    q = quaternion_wxyz_from_euler(PATH_TILT_RAD * math.sin(w * t_s), PATH_TILT_RAD * math.cos(w * t_s), yaw)
    return position, (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


class PathSource:
    """Samples of :func:`path_pose` at ``rate_hz`` from ``t0_s``, each sent ``latency_s`` after capture."""

    def __init__(self, t0_s: float, rate_hz: float, latency_s: float) -> None:
        self.t0_s = t0_s
        self.period_s = 1.0 / rate_hz
        self.latency_s = latency_s
        self._k = 0

    def next_send_s(self) -> float:
        return self.t0_s + self._k * self.period_s + self.latency_s

    def due(self, now_s: float) -> list[Sample]:
        out: list[Sample] = []
        while self.next_send_s() <= now_s:
            capture = self.t0_s + self._k * self.period_s
            position, quaternion = path_pose(capture - self.t0_s)
            out.append((self._k, capture, position, quaternion))
            self._k += 1
        return out


class WorldSource:
    """The simulated world's mocap samples (``drivers.sim.world.World``), sent at their arrival times.

    The world clock is the emulator's clock: ``advance_to(clock.now())`` then ``pop_mocap_samples()``
    (as ``drivers.mock.sim_devices.SimMocap`` does in-process).
    """

    def __init__(self, world: Any) -> None:
        self.world = world
        self.rate_hz = float(world.params.mocap.rate_hz)

    def next_send_s(self) -> float:
        t: float = self.world.next_mocap_arrival_s()
        return t

    def due(self, now_s: float) -> list[Sample]:
        self.world.advance_to(now_s)
        out: list[Sample] = []
        for s in self.world.pop_mocap_samples():
            p = s.position_m
            q = s.quaternion_wxyz
            out.append(
                (
                    round(s.capture_t_s * self.rate_hz),
                    float(s.capture_t_s),
                    (float(p[0]), float(p[1]), float(p[2])),
                    (float(q[0]), float(q[1]), float(q[2]), float(q[3])),
                )
            )
        return out


# ---- the scene ------------------------------------------------------------------------------------
MARKER_OFFSETS_BODY_M = ((0.12, 0.0, 0.03), (-0.12, 0.0, 0.03), (0.0, 0.10, 0.04), (0.0, -0.08, 0.05))
"""Marker positions on the UAM in its body frame [m] (an asymmetric set, as Motive needs)."""
STAND_POSITION_M = (1.5, 0.5, 0.0)
"""Where the extra, static rigid bodies sit [m, W] (the socket stand), 0.3 m apart along y."""
STAND_SPACING_M = 0.3
MARKER_SIZE_M = 0.014
"""Marker diameter Motive reports [m] (a 14 mm marker)."""
MARKER_RESIDUAL_M = 0.0002
MEAN_ERROR_M = 0.0003
"""Rigid-body mean marker error Motive reports for a calibrated volume [m]."""
LABELED_MODEL_SOLVED = 0x04 | 0x08
"""Labeled-marker params of a tracked body's markers: model solved + has model (fact sheet section 5)."""
LABELED_OCCLUDED = 0x01 | 0x08
"""Labeled-marker params while the body is not tracked: occluded + has model."""


def _rotate(q: Sequence[float], v: Sequence[float]) -> tuple[float, float, float]:
    """Rotate ``v`` by the unit quaternion ``q`` (w, x, y, z)."""
    w, x, y, z = q
    vx, vy, vz = v
    # t = 2 q_vec x v; v' = v + w t + q_vec x t
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (
        vx + w * tx + (y * tz - z * ty),
        vy + w * ty + (z * tx - x * tz),
        vz + w * tz + (x * ty - y * tx),
    )


class Scene:
    """The tracked objects: the UAM rigid body ``body_id`` and ``extra_bodies`` static ones (ids above it,
    listed *before* it, so a client must match by id), with their markers, streamed ``up_axis``-up."""

    def __init__(self, body_id: int, extra_bodies: int, up_axis: str) -> None:
        self.body_id = body_id
        self.up_axis = up_axis
        self.extra_ids = tuple(body_id + 1 + k for k in range(extra_bodies))
        self.names = {body_id: "uam", **{i: f"stand{k + 1}" for k, i in enumerate(self.extra_ids)}}

    def _motive_pose(
        self, position_w: Sequence[float], quaternion_w: Sequence[float]
    ) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
        p = position_from_world(position_w[0], position_w[1], position_w[2], self.up_axis)
        q = quaternion_from_world(
            quaternion_w[0], quaternion_w[1], quaternion_w[2], quaternion_w[3], self.up_axis
        )
        return p, q

    def _markers_w(
        self, position_w: Sequence[float], quaternion_w: Sequence[float]
    ) -> list[tuple[float, float, float]]:
        out = []
        for offset in MARKER_OFFSETS_BODY_M:
            r = _rotate(quaternion_w, offset)
            out.append((position_w[0] + r[0], position_w[1] + r[1], position_w[2] + r[2]))
        return out

    def frame(
        self,
        frame_number: int,
        position_w: Sequence[float],
        quaternion_w: Sequence[float],
        tracked: bool,
        timestamp_s: float,
        ticks: tuple[int, int, int],
        precision: tuple[int, int] | None,
    ) -> FrameOfData:
        """One frame: the UAM at the given pose (zeros and occluded markers when not ``tracked``)."""
        bodies: list[RigidBodyData] = []
        labeled: list[LabeledMarkerData] = []
        sets: list[MarkerSetData] = []
        all_markers: list[float] = []
        for k, extra in enumerate(self.extra_ids):
            pw = (STAND_POSITION_M[0], STAND_POSITION_M[1] + STAND_SPACING_M * k, STAND_POSITION_M[2])
            (x, y, z), (qx, qy, qz, qw) = self._motive_pose(pw, (1.0, 0.0, 0.0, 0.0))
            bodies.append(RigidBodyData(extra, x, y, z, qx, qy, qz, qw, MEAN_ERROR_M, TRACKING_VALID))
            flat = self._marker_block(extra, self._markers_w(pw, (1.0, 0.0, 0.0, 0.0)), True, labeled)
            sets.append(MarkerSetData(self.names[extra], tuple(flat)))
            all_markers += flat
        if tracked:
            (x, y, z), (qx, qy, qz, qw) = self._motive_pose(position_w, quaternion_w)
            bodies.append(RigidBodyData(self.body_id, x, y, z, qx, qy, qz, qw, MEAN_ERROR_M, TRACKING_VALID))
            markers = self._markers_w(position_w, quaternion_w)
        else:
            # What Motive streams for a body it lost: not a measurement (zeros here), flag clear.
            bodies.append(RigidBodyData(self.body_id, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0))
            markers = [(0.0, 0.0, 0.0)] * len(MARKER_OFFSETS_BODY_M)
        flat = self._marker_block(self.body_id, markers, tracked, labeled)
        sets.insert(0, MarkerSetData(self.names[self.body_id], tuple(flat)))
        sets.append(MarkerSetData("all", tuple(flat + all_markers)))
        timecode = _smpte(timestamp_s)
        return FrameOfData(
            frame_number,
            tuple(sets),
            (),
            tuple(bodies),
            (),
            (),
            tuple(labeled),
            (),
            (),
            timecode,
            0,
            timestamp_s,
            ticks[0],
            ticks[1],
            ticks[2],
            precision,
            0,
        )

    def _marker_block(
        self,
        body_id: int,
        markers_w: list[tuple[float, float, float]],
        tracked: bool,
        labeled: list[LabeledMarkerData],
    ) -> list[float]:
        flat: list[float] = []
        for k, m in enumerate(markers_w):
            x, y, z = position_from_world(m[0], m[1], m[2], self.up_axis) if tracked else (0.0, 0.0, 0.0)
            flat += (x, y, z)
            params = LABELED_MODEL_SOLVED if tracked else LABELED_OCCLUDED
            labeled.append(
                LabeledMarkerData(
                    (body_id << 16) | (k + 1), x, y, z, MARKER_SIZE_M, params, MARKER_RESIDUAL_M
                )
            )
        return flat

    def model_definitions(self, version: tuple[int, int]) -> ModelDefinitions:
        """Marker sets and rigid-body descriptions as Motive sends them for this ``version``."""
        datasets: list[Any] = []
        ids = (self.body_id, *self.extra_ids)
        for body in ids:
            names = tuple(f"{self.names[body]}_{k + 1}" for k in range(len(MARKER_OFFSETS_BODY_M)))
            datasets.append(MarkerSetDescription(self.names[body], names))
        all_names = tuple(f"{self.names[b]}_{k + 1}" for b in ids for k in range(len(MARKER_OFFSETS_BODY_M)))
        datasets.append(MarkerSetDescription("all", all_names))
        for body in ids:
            offsets: list[float] = []
            for o in MARKER_OFFSETS_BODY_M:
                offsets += position_from_world(o[0], o[1], o[2], self.up_axis)
            n = len(MARKER_OFFSETS_BODY_M)
            datasets.append(
                RigidBodyDescription(
                    self.names[body],
                    body,
                    -1,
                    (0.0, 0.0, 0.0),
                    (0.0, 0.0, 0.0, 1.0) if version >= (4, 2) else None,
                    tuple(offsets),
                    tuple(range(1, n + 1)),
                    tuple(f"{self.names[body]}_{k + 1}" for k in range(n)) if version >= (4, 0) else None,
                )
            )
        return ModelDefinitions(tuple(datasets))


SMPTE_FPS = 30
"""Frames per second of the SMPTE timecode the emulator fills in (informative; teleopd ignores it)."""


def _smpte(t_s: float) -> int:
    t = max(0.0, t_s)
    hours = int(t // 3600) % 24
    minutes = int(t // 60) % 60
    seconds = int(t) % 60
    frame = int((t - math.floor(t)) * SMPTE_FPS)
    return (hours << 24) | (minutes << 16) | (seconds << 8) | frame


# ---- garbage --------------------------------------------------------------------------------------
GARBAGE_KINDS = (
    "empty",
    "short",
    "truncated_frame",
    "trailing_junk",
    "huge_count",
    "nan_pose",
    "unknown_message",
    "random_bytes",
    "oversized",
    "bad_end_tag",
)
"""What :func:`garbage_datagram` makes, in turn: each a datagram a client must count and drop."""


def garbage_datagram(kind: str, frame_packet: bytes, body_offset: int | None, rng: random.Random) -> bytes:
    """One bad datagram of ``kind`` (see :data:`GARBAGE_KINDS`) made from a real ``frame_packet``
    (header + payload); ``body_offset`` is where the UAM's tracked rigid-body record starts in it."""
    import struct

    header = struct.Struct("<HH")
    payload = frame_packet[4:]
    if kind == "empty":
        return b""
    if kind == "short":
        return bytes(rng.randrange(256) for _ in range(3))
    if kind == "truncated_frame":
        cut = rng.randrange(1, max(2, len(payload)))
        return frame_packet[: 4 + cut]  # the header still announces the whole payload
    if kind == "trailing_junk":
        return frame_packet + b"\xde\xad\xbe\xef"
    if kind == "huge_count":
        bad = bytearray(payload)
        bad[4:8] = struct.pack("<i", 0x7FFFFFF0)  # the marker-set count
        return header.pack(7, len(bad)) + bytes(bad)
    if kind == "nan_pose" and body_offset is not None:
        bad = bytearray(frame_packet)
        bad[body_offset + 4 : body_offset + 8] = struct.pack("<f", float("nan"))  # x of a tracked body
        return bytes(bad)
    if kind == "unknown_message":
        junk = bytes(rng.randrange(256) for _ in range(16))
        return header.pack(77, len(junk)) + junk
    if kind == "oversized":
        junk = bytes(rng.randrange(256) for _ in range(8000))
        return header.pack(7, 200) + junk
    if kind == "bad_end_tag":
        bad = bytearray(frame_packet)
        bad[-4:] = struct.pack("<i", 12345)
        return bytes(bad)
    return bytes(rng.randrange(256) for _ in range(rng.randrange(4, 1400)))
