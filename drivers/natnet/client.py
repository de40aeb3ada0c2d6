"""``NatNetMocap``: teleopd's :class:`teleopd.ports.Mocap` over OptiTrack Motive's NatNet stream.

The link (:mod:`drivers.natnet.link`) brings accepted frames; for each one this module, in the receive
callback (a few microseconds, no control work):

1. finds the configured rigid body **by its streaming id** (never by position in the list);
2. stamps the pose with its **capture time**: the frame's camera mid-exposure stamp mapped from the
   server clock to the daemon clock (:mod:`drivers.natnet.clock_map`), never later than the arrival,
   and strictly after the previous pose's stamp; the capture-to-arrival latency is kept in
   :meth:`NatNetMocap.statistics` (and is ``arrival_s - stamp_s`` of every pose);
3. converts it **once** to teleopd's Z-up world (:mod:`drivers.natnet.frames`);
4. puts it in a one-slot mailbox that :meth:`NatNetMocap.wait_pose` empties: every pose is returned
   at most once; one not taken before the next frame is replaced (counted as superseded).

A body whose tracking-valid bit is clear, or that is missing from the frame, is delivered as a pose with
``tracking_valid=False`` (the safety layer acts on it; it is never replaced by an older pose). Its
position and orientation are always the origin and the identity: what Motive streams for an untracked
body is not specified (zeros or an old pose), so nothing stale can pass for a measurement, and no pose
is ever NaN. A *tracked* record whose quaternion is not a
rotation is a corrupt packet: counted (``bad_pose``) and not delivered.

Velocity is not estimated here: teleopd's constant-velocity Kalman filter
(``teleopd/estimation/mocap_filter.py``) applies each position at its capture time, so the mocap
latency does not bias the velocity (docs/method.md).

Health (:meth:`NatNetMocap.health`, cheap, called at the control rate):

* ``lost``: no frame from the server for ``lost_after_s`` (or the client is closed);
* ``fault``: the server switched to a NatNet version the parser does not know (frames are refused);
* ``degraded``: the body is not tracked or not in the frames, no frame for ``late_after_s``, no frame
  yet, or the last capture-to-arrival latency above ``max_latency_s``;
* ``ok`` otherwise.
"""

from __future__ import annotations

import asyncio
import math

import numpy as np

from drivers.natnet.frame_parse import FrameBodies
from drivers.natnet.frames import position_to_world, quaternion_to_world
from drivers.natnet.link import NatNetLink
from drivers.natnet.records import TRACKING_VALID
from drivers.natnet.settings import NatNetSettings
from teleopd.errors import DriverIOError
from teleopd.messages import DeviceHealth, HealthState, MocapPose
from teleopd.ports import Clock

STAMP_STEP_S = 1e-6
"""When a mapped capture time is not after the previous pose's (the clock map's estimate moved back by
more than a frame period), the stamp is set this much [s] after the previous one: stamps strictly
increase, as the frames' true capture times do."""

_OK = DeviceHealth(HealthState.OK)
_IDENTITY = (1.0, 0.0, 0.0, 0.0)
_ORIGIN = (0.0, 0.0, 0.0)


class NatNetMocap:
    """The UAM rigid body from Motive over NatNet 3.x / 4.x (unicast or multicast).

    ``settings``: see :class:`drivers.natnet.settings.NatNetSettings`. ``clock``: the daemon clock (a
    :class:`teleopd.clock.MonotonicClock`: this is real I/O). Not thread-safe: one event loop owns it.
    """

    def __init__(self, settings: NatNetSettings, clock: Clock, name: str = "mocap") -> None:
        self.name = name
        self.settings = settings
        self.clock = clock
        self._link = NatNetLink(settings, clock, self._on_frame, device=name)
        self._latest: MocapPose | None = None
        self._event = asyncio.Event()
        self._open = False
        self._closed = False
        self._last_stamp_s: float | None = None
        self._last_valid = False
        self._last_missing = False
        self._last_latency_s = 0.0
        self.poses_delivered = 0
        self.poses_taken = 0
        self.poses_superseded = 0
        self.poses_invalid = 0
        self.body_missing = 0
        self.stamps_clamped = 0
        self.stamps_unmapped = 0
        self._latency_sum_s = 0.0
        self._latency_max_s = 0.0

    @property
    def link(self) -> NatNetLink:
        return self._link

    async def open(self) -> None:
        """Connect to Motive (see :meth:`NatNetLink.open` for the errors raised); idempotent while open."""
        if self._open:
            return
        if self._closed:
            raise DriverIOError(f"{self.name}: the NatNet client is closed; make a new one")
        await self._link.open()
        self._open = True

    async def wait_pose(self) -> MocapPose:
        """The next pose (each pose once, the newest when several arrived since the last call).

        Waits as long as no frame comes: staleness is the caller's to judge from ``stamp_s`` (and
        ``health()`` says lost). Raises DriverIOError once the client is closed. Cancellation-safe.
        """
        while self._latest is None:
            if self._closed or not self._open:
                raise DriverIOError(
                    f"{self.name}: NatNet client not open (call open(); closed clients stay closed)"
                )
            self._event.clear()
            await self._event.wait()
        pose = self._latest
        self._latest = None
        self.poses_taken += 1
        return pose

    def latest_pose_nowait(self) -> MocapPose | None:
        """Take the pose in the mailbox without waiting (None when empty); the same once-only rule."""
        pose, self._latest = self._latest, None
        if pose is not None:
            self.poses_taken += 1
        return pose

    # ---- per frame (receive callback) -------------------------------------------------------------
    def _on_frame(self, frame: FrameBodies, arrival_s: float) -> None:
        s = self.settings
        capture_s: float | None = None
        clock_map = self._link.clock_map
        if clock_map is not None and frame.stamp_mid_exposure_ticks > 0:
            capture_s = clock_map.to_daemon_s(frame.stamp_mid_exposure_ticks)
        if capture_s is None or not math.isfinite(capture_s):
            capture_s = arrival_s  # no server clock to map: the arrival is the best bound we have
            self.stamps_unmapped += 1
        if capture_s > arrival_s:
            capture_s = arrival_s
        last = self._last_stamp_s
        if last is not None and capture_s <= last:
            self.stamps_clamped += 1
            capture_s = min(last + STAMP_STEP_S, arrival_s)
            if capture_s <= last:
                self._link.bad.note("stamp_not_after_previous", f"arrival {arrival_s:.6f} s")
                return

        body = frame.rigid_body(s.rigid_body_id)
        if body is None:
            self.body_missing += 1
            pose = self._untracked(capture_s, arrival_s)
            self._last_missing = True
        elif body.params & TRACKING_VALID:
            quaternion = quaternion_to_world(body.qx, body.qy, body.qz, body.qw, s.up_axis)
            if quaternion is None:
                self._link.bad.note("bad_pose", f"rigid body {body.id}: quaternion is not a rotation")
                return
            position = position_to_world(body.x_m, body.y_m, body.z_m, s.up_axis)
            pose = MocapPose(capture_s, arrival_s, np.array(position), np.array(quaternion), True)
            self._last_missing = False
        else:
            pose = self._untracked(capture_s, arrival_s)
            self._last_missing = False
        self._last_valid = pose.tracking_valid
        latency = arrival_s - capture_s
        self._last_latency_s = latency
        self._latency_sum_s += latency
        if latency > self._latency_max_s:
            self._latency_max_s = latency
        self._last_stamp_s = capture_s
        if self._latest is not None:
            self.poses_superseded += 1
        self._latest = pose
        self.poses_delivered += 1
        self._event.set()

    def _untracked(self, stamp_s: float, arrival_s: float) -> MocapPose:
        """A tracking_valid=False pose: origin and identity, whatever Motive streamed (zeros, an old pose,
        or not numbers at all: fact sheet section 6), so nothing stale can pass for a measurement."""
        self.poses_invalid += 1
        return MocapPose(stamp_s, arrival_s, np.array(_ORIGIN), np.array(_IDENTITY), False)

    # ---- health, statistics, close ----------------------------------------------------------------
    def health(self) -> DeviceHealth:
        """ok / degraded / fault / lost as the module docstring defines them; cheap, never blocks."""
        if not self._open or self._closed:
            return DeviceHealth(HealthState.LOST, "closed" if self._closed else "not open")
        link = self._link
        s = self.settings
        if link.version_error is not None:
            return DeviceHealth(HealthState.FAULT, link.version_error)
        now = self.clock.now()
        last = link.last_frame_arrival_s
        since = last if last is not None else (link.opened_s if link.opened_s is not None else now)
        age = now - since
        where = f"Motive at {s.server_address}"
        if age > s.lost_after_s:
            return DeviceHealth(
                HealthState.LOST,
                f"no NatNet frame from {where} for {age:.2f} s (lost after {s.lost_after_s:g} s); check that "
                f"Motive is streaming ({s.connection}) and the network between it and this machine",
            )
        if last is None:
            return DeviceHealth(HealthState.DEGRADED, f"connected to {where}, waiting for the first frame")
        if self._last_missing:
            return DeviceHealth(
                HealthState.DEGRADED,
                f"rigid body {s.rigid_body_id} is not in {where}'s frames; check its Streaming ID in Motive "
                "matches devices.mocap.rigid_body_id and that rigid bodies are streamed",
            )
        if not self._last_valid:
            return DeviceHealth(
                HealthState.DEGRADED,
                f"rigid body {s.rigid_body_id} is not tracked (tracking-valid flag clear): markers occluded "
                "or out of the cameras' view",
            )
        if age > s.late_after_s:
            return DeviceHealth(
                HealthState.DEGRADED, f"frames late: the last one arrived {age * 1e3:.0f} ms ago"
            )
        if self._last_latency_s > s.max_latency_s:
            return DeviceHealth(
                HealthState.DEGRADED,
                f"capture-to-arrival latency {self._last_latency_s * 1e3:.1f} ms above "
                f"{s.max_latency_s * 1e3:.0f} ms; check the network (Wi-Fi?) and Motive's load",
            )
        return _OK

    def statistics(self) -> dict[str, object]:
        """Link counters plus the pose figures: deliveries, invalid poses, latency [s]; never blocks."""
        n = self.poses_delivered
        return {
            **self._link.statistics(),
            "rigid_body_id": self.settings.rigid_body_id,
            "poses_delivered": n,
            "poses_taken": self.poses_taken,
            "poses_superseded": self.poses_superseded,
            "poses_invalid": self.poses_invalid,
            "body_missing": self.body_missing,
            "stamps_clamped": self.stamps_clamped,
            "stamps_unmapped": self.stamps_unmapped,
            "latency_last_s": self._last_latency_s if n else None,
            "latency_mean_s": self._latency_sum_s / n if n else None,
            "latency_max_s": self._latency_max_s if n else None,
        }

    async def close(self) -> None:
        """Leave Motive (NAT_DISCONNECT in unicast), close the sockets, wake any waiter; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._open = False
        await self._link.close()
        self._event.set()
