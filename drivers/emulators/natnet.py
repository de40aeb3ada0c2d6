"""A Motive-like NatNet server on loopback, streaming the simulated world's rigid body (or a known path).

What it does, after OptiTrack Motive as the fact sheet ``shared/protocols/natnet.md`` describes it:

* a command socket (``command_port``, Motive's 1510) answering NAT_CONNECT with NAT_SERVERINFO (to the
  datagram's source), NAT_REQUEST_MODELDEF with NAT_MODELDEF, NAT_ECHOREQUEST with NAT_ECHORESPONSE
  (token + server ticks), NAT_REQUEST ``FrameRate`` / ``Bitstream``, NAT_REQUEST_FRAMEOFDATA with the
  last frame, anything else with NAT_UNRECOGNIZED_REQUEST; NAT_KEEPALIVE gets no reply (section 3);
* frames (NAT_FRAMEOFDATA, NatNet 3.0/3.1/4.0/4.1/4.2 framing) from its data socket (``data_port``,
  Motive's 1511): in ``unicast`` to the source endpoint of every NAT_CONNECT, forgotten after
  ``client_timeout_s`` without a datagram from it (Motive drops silent unicast clients after "a few
  seconds"); in ``multicast`` to ``multicast_group:data_port`` on the loopback interface with TTL 0,
  so nothing leaves the machine;
* the body's pose: with a world, each mocap sample (``world.pop_mocap_samples()`` after
  ``world.advance_to(clock.now())``) converted to Motive's axes and sent at its arrival time, stamped
  with its capture time (camera mid-exposure ticks); without one, :func:`natnet_scene.path_pose` at
  ``rate_hz`` (120 Hz), sent ``latency_s`` after capture. The server clock runs ``server_clock_epoch_s``
  ahead of the emulator's clock at ``clock_frequency_hz`` ticks per second, as a Windows QPC would;
* scripted faults: :meth:`NatNetEmulator.script_dropout` (nothing in or out, as a Wi-Fi drop),
  :meth:`NatNetEmulator.script_tracking_loss` (the body streamed untracked), and
  :meth:`NatNetEmulator.send_garbage` (bad datagrams of every kind in ``GARBAGE_KINDS``).

What it does not model: several Motive instances, a bitstream change (a version requested in
NAT_CONNECT or ``Bitstream,X.Y`` is answered but not applied), skeletons, assets, force plates and
devices (their sections are streamed empty), camera timing jitter.

Loopback only: ``address`` must be a 127.0.0.0/8 address (checked), so a test can never send to a
network. Runs on the event loop it is started on; every send is non-blocking.
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import random
import socket
import struct
from collections import deque
from collections.abc import Mapping
from typing import Any

import structlog

from drivers.emulators.natnet_scene import (
    GARBAGE_KINDS,
    PathSource,
    Scene,
    WorldSource,
    garbage_datagram,
)
from drivers.natnet import build
from drivers.natnet.parse import parse_connect, parse_echo_request, parse_packet, parse_text
from drivers.natnet.records import (
    KNOWN_VERSIONS,
    NAT_CONNECT,
    NAT_DISCONNECT,
    NAT_ECHOREQUEST,
    NAT_ECHORESPONSE,
    NAT_FRAMEOFDATA,
    NAT_KEEPALIVE,
    NAT_MODELDEF,
    NAT_REQUEST,
    NAT_REQUEST_FRAMEOFDATA,
    NAT_REQUEST_MODELDEF,
    NAT_RESPONSE,
    NAT_SERVERINFO,
    NAT_UNRECOGNIZED_REQUEST,
    ParseError,
    ServerInfo,
)
from drivers.sim.faults import MocapFaults, MocapFrame
from teleopd.errors import ConfigError
from teleopd.ports import Clock

_log = structlog.get_logger("teleopd.emulate.natnet")

MOTIVE_FOR_NATNET = {
    (3, 0): (2, 2, 0, 0),
    (3, 1): (2, 3, 0, 0),
    (4, 0): (3, 0, 0, 0),
    (4, 1): (3, 1, 0, 0),
    (4, 2): (3, 1, 1, 0),
}
"""The Motive version the emulator claims for each NatNet bitstream (Motive 2.x streams 3.x, Motive
3.0 4.0, Motive 3.1 4.1: fact sheet section 4)."""

DEFAULT_CLOCK_FREQUENCY_HZ = 10_000_000
"""Server tick rate: the 10 MHz of Windows' QueryPerformanceCounter on current machines (section 4)."""
DEFAULT_SERVER_EPOCH_S = 1000.0
"""How far the server clock is ahead of the emulator's clock [s]: not zero, so a client that mixed
up the two clocks would be off by a visible amount."""
DEFAULT_PATH_LATENCY_S = 0.004
"""Capture-to-send delay without a world [s] (Motive's processing on a small system is a few ms)."""
CAMERA_READOUT_S = 0.002
"""Mid-exposure to camera-data-received delay written in the frame stamps [s] (capped to half the
capture-to-send delay)."""
MAX_SEND_LAG_S = 0.1
"""Samples whose send time is more than this in the past [s] (the emulator's loop was stalled, or the
world was advanced over a long gap) are skipped, not sent in a burst."""
FRAME_NUMBER_BASE = 1000
"""First frame number (Motive's numbers run from when it started, never from our start)."""
SENT_LOG_SIZE = 20_000
"""How many sent frames :attr:`NatNetEmulator.sent` remembers (~170 s at 120 Hz)."""


class NatNetEmulator:
    """The Motive-like server (see the module docstring). Ports 0 are ephemeral (the bound ports are
    then in :attr:`command_port` / :attr:`data_port` after :meth:`start`)."""

    def __init__(
        self,
        clock: Clock,
        world: Any | None = None,
        *,
        natnet_version: tuple[int, int] = (4, 1),
        connection: str = "unicast",
        command_port: int = 0,
        data_port: int = 0,
        address: str = "127.0.0.1",
        multicast_group: str = "239.255.42.99",
        rigid_body_id: int = 1,
        extra_bodies: int = 1,
        up_axis: str = "y",
        rate_hz: float = 120.0,
        latency_s: float = DEFAULT_PATH_LATENCY_S,
        clock_frequency_hz: int = DEFAULT_CLOCK_FREQUENCY_HZ,
        server_clock_epoch_s: float = DEFAULT_SERVER_EPOCH_S,
        client_timeout_s: float = 5.0,
        answer_echo: bool = True,
        application: str = "Motive",
        seed: int = 0,
    ) -> None:
        version = (int(natnet_version[0]), int(natnet_version[1]))
        if connection not in ("unicast", "multicast"):
            raise ValueError(f"connection: found {connection!r}, expected unicast or multicast")
        if not ipaddress.IPv4Address(address).is_loopback:
            raise ValueError(f"address: found {address!r}, expected a loopback address (127.0.0.0/8)")
        self.clock = clock
        self.world = world
        self.natnet_version = version
        self.connection = connection
        self.address = address
        self.multicast_group = multicast_group
        self.rigid_body_id = rigid_body_id
        self.up_axis = up_axis
        self.rate_hz = float(world.params.mocap.rate_hz) if world is not None else float(rate_hz)
        self.latency_s = latency_s
        self.clock_frequency_hz = clock_frequency_hz
        self.server_clock_epoch_s = server_clock_epoch_s
        self.precision_timestamp = version[0] >= 4
        self.client_timeout_s = client_timeout_s
        self.answer_echo = answer_echo
        self.application = application
        self.command_port = command_port
        self.data_port = data_port
        self.scene = Scene(rigid_body_id, extra_bodies, up_axis)
        self._rng = random.Random(seed)
        self._cmd: asyncio.DatagramTransport | None = None
        self._data: asyncio.DatagramTransport | None = None
        self._data_sock: socket.socket | None = None
        self._task: asyncio.Task[None] | None = None
        self._t0_s = 0.0
        self._dropout_until_s = float("-inf")
        self._tracking_lost_until_s = float("-inf")
        self._last_packet: bytes | None = None
        self._last_body_offset: int | None = None
        self._garbage_i = 0
        self._stopped = False
        self.clients: dict[tuple[str, int], float] = {}
        """Unicast destinations: source endpoint of a NAT_CONNECT -> when it was last heard from."""
        self.connects_received = 0
        self.keepalives_received = 0
        self.disconnects_received = 0
        self.requests_received: dict[int, int] = {}
        self.frames_sent = 0
        self.frames_dropped_scripted = 0
        self.frames_skipped_late = 0
        self.garbage_sent = 0
        self.send_errors = 0
        self.sent: deque[
            tuple[int, float, tuple[float, float, float], tuple[float, float, float, float], bool]
        ] = deque(maxlen=SENT_LOG_SIZE)
        """Every frame sent: (frame number, capture time [s, emulator clock], position [m, W],
        quaternion wxyz [W], tracked) - the truth the tests compare a client's poses with."""

    # ---- lifecycle ---------------------------------------------------------------------------------
    async def start(self) -> None:
        """Bind the sockets on the running loop and start streaming."""
        if self._cmd is not None:
            return
        loop = asyncio.get_running_loop()
        cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        cmd.setblocking(False)
        cmd.bind((self.address, self.command_port))
        self.command_port = cmd.getsockname()[1]
        data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        data.setblocking(False)
        try:
            data.bind((self.address, self.data_port))
            if self.connection == "multicast":
                data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(self.address))
                data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
                data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)  # never leaves this host
        except OSError:
            cmd.close()
            data.close()
            raise
        self.data_port = data.getsockname()[1]
        self._data_sock = data
        self._cmd, _ = await loop.create_datagram_endpoint(lambda: _CommandEndpoint(self), sock=cmd)
        self._data, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol, sock=data)
        self._t0_s = self.clock.now()
        source: Any = (
            WorldSource(self.world)
            if self.world is not None
            else PathSource(self._t0_s, self.rate_hz, self.latency_s)
        )
        self._task = loop.create_task(self._stream(source), name="natnet-emulator")
        _log.info(
            "natnet_emulator_started",
            address=self.address,
            command_port=self.command_port,
            data_port=self.data_port,
            connection=self.connection,
            natnet_version=f"{self.natnet_version[0]}.{self.natnet_version[1]}",
            source="world" if self.world is not None else "path",
        )

    async def stop(self) -> None:
        """Stop streaming and close the sockets; idempotent."""
        if self._stopped:
            return
        self._stopped = True
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await asyncio.wait_for(task, timeout=2.0)
        for transport in (self._data, self._cmd):
            if transport is not None:
                transport.close()
        self._data = None
        self._cmd = None
        self._data_sock = None

    def config_overrides(self) -> dict[str, str]:
        """The ``--set`` options that point teleopd's natnet driver at this emulator."""
        return {
            "devices.mocap.driver": "natnet",
            "devices.mocap.server_address": self.address,
            "devices.mocap.local_address": self.address,
            "devices.mocap.connection": self.connection,
            "devices.mocap.multicast_group": self.multicast_group,
            "devices.mocap.command_port": str(self.command_port),
            "devices.mocap.data_port": str(self.data_port),
            "devices.mocap.rigid_body_id": str(self.rigid_body_id),
            "devices.mocap.up_axis": self.up_axis,
        }

    # ---- scripted faults ---------------------------------------------------------------------------
    def script_dropout(self, duration_s: float) -> None:
        """From now for ``duration_s`` [s]: nothing sent, nothing heard (frames captured meanwhile are lost;
        their numbers are skipped)."""
        self._dropout_until_s = self.clock.now() + duration_s

    def script_tracking_loss(self, duration_s: float) -> None:
        """From now for ``duration_s`` [s]: the body is streamed untracked (flag clear, pose zeros)."""
        self._tracking_lost_until_s = self.clock.now() + duration_s

    def send_garbage(self, n: int) -> None:
        """Send ``n`` bad datagrams (cycling through ``GARBAGE_KINDS``) to every destination, now."""
        packet = self._last_packet or build.build_packet(
            NAT_FRAMEOFDATA, self._frame_payload(0, 0.0, (0.0, 0.0, 1.0), (1.0, 0.0, 0.0, 0.0), True)[0]
        )
        for _ in range(n):
            kind = GARBAGE_KINDS[self._garbage_i % len(GARBAGE_KINDS)]
            self._garbage_i += 1
            self._send_frame_datagram(garbage_datagram(kind, packet, self._last_body_offset, self._rng))
            self.garbage_sent += 1

    @property
    def dropout_active(self) -> bool:
        return self.clock.now() < self._dropout_until_s

    # ---- server clock ------------------------------------------------------------------------------
    def ticks(self, t_s: float) -> int:
        """Server clock ticks at emulator time ``t_s`` [s]."""
        return round((t_s + self.server_clock_epoch_s) * self.clock_frequency_hz)

    def server_info(self) -> ServerInfo:
        v = self.natnet_version
        return ServerInfo(
            self.application,
            MOTIVE_FOR_NATNET.get(v, (9, 9, 0, 0)),
            (v[0], v[1], 0, 0),
            clock_frequency_hz=self.clock_frequency_hz,
            data_port=self.data_port,
            multicast=self.connection == "multicast",
            multicast_group=self.multicast_group if self.connection == "multicast" else "0.0.0.0",
        )

    # ---- streaming ---------------------------------------------------------------------------------
    async def _stream(self, source: Any) -> None:
        clock = self.clock
        faults = MocapFaults(getattr(getattr(self.world, "params", None), "faults", ()))
        with clock.participant():
            while True:
                await clock.sleep_until(source.next_send_s())
                now = clock.now()
                for frame_index, capture_s, position, quaternion in source.due(now):
                    send_s = capture_s + (self.latency_s if self.world is None else self._world_latency_s())
                    if now - send_s > MAX_SEND_LAG_S:
                        self.frames_skipped_late += 1
                        continue
                    if faults.enabled:  # sim.faults: a gap, a replayed old frame, a moved one
                        out = faults.apply(MocapFrame(frame_index, capture_s, position, quaternion))
                        if out is None:
                            self.frames_dropped_scripted += 1
                            continue
                        frame_index, capture_s = out.index, out.capture_s
                        position, quaternion = out.position_m, out.quaternion_wxyz
                    try:
                        self._emit(FRAME_NUMBER_BASE + frame_index, capture_s, position, quaternion, now)
                    except Exception as exc:  # an emulator bug must not stop the stream silently
                        self.send_errors += 1
                        _log.warning("natnet_emulator_send_failed", error=repr(exc))

    def _world_latency_s(self) -> float:
        return float(self.world.params.mocap.latency_s) if self.world is not None else self.latency_s

    def _frame_payload(
        self,
        frame_number: int,
        capture_s: float,
        position: tuple[float, float, float],
        quaternion: tuple[float, float, float, float],
        tracked: bool,
    ) -> tuple[bytes, int | None]:
        now = self.clock.now()
        readout = min(CAMERA_READOUT_S, 0.5 * max(0.0, now - capture_s))
        ticks = (self.ticks(capture_s), self.ticks(capture_s + readout), self.ticks(now))
        precision = (0, 0) if self.precision_timestamp else None  # "0 when no precision time source"
        frame = self.scene.frame(
            frame_number, position, quaternion, tracked, capture_s - self._t0_s, ticks, precision
        )
        payload = build.build_frame(frame, self.natnet_version)
        offset = None
        if tracked:
            record = struct.pack("<i3f4ffH", *frame.rigid_bodies[-1])
            found = payload.find(record)
            offset = found + 4 if found >= 0 else None
        return payload, offset

    def _emit(
        self,
        frame_number: int,
        capture_s: float,
        position: tuple[float, float, float],
        quaternion: tuple[float, float, float, float],
        now: float,
    ) -> None:
        if now < self._dropout_until_s:
            self.frames_dropped_scripted += 1
            return
        tracked = now >= self._tracking_lost_until_s
        payload, offset = self._frame_payload(frame_number, capture_s, position, quaternion, tracked)
        packet = build.build_packet(NAT_FRAMEOFDATA, payload)
        self._last_packet = packet
        if offset is not None:
            self._last_body_offset = offset
        self._send_frame_datagram(packet)
        self.frames_sent += 1
        self.sent.append((frame_number, capture_s, position, quaternion, tracked))

    def _send_frame_datagram(self, datagram: bytes) -> None:
        transport = self._data
        if transport is None:
            return
        if self.connection == "multicast":
            destinations = [(self.multicast_group, self.data_port)]
        else:
            now = self.clock.now()
            for client, seen in list(self.clients.items()):
                if now - seen > self.client_timeout_s:
                    del self.clients[client]
                    _log.info("natnet_emulator_client_timed_out", client=f"{client[0]}:{client[1]}")
            destinations = list(self.clients)
        for destination in destinations:
            try:
                if datagram:
                    transport.sendto(datagram, destination)
                elif self._data_sock is not None:  # asyncio's sendto drops an empty datagram
                    self._data_sock.sendto(datagram, destination)
            except OSError:
                self.send_errors += 1

    # ---- commands ----------------------------------------------------------------------------------
    def _reply(self, message_id: int, payload: bytes, destination: tuple[str, int]) -> None:
        if self._cmd is not None:
            try:
                self._cmd.sendto(build.build_packet(message_id, payload), destination)
            except OSError:
                self.send_errors += 1

    def on_command(self, data: bytes, source: tuple[str, int]) -> None:
        """One datagram on the command port (see the module docstring for the answers)."""
        if self.dropout_active:
            return
        if source in self.clients:
            self.clients[source] = self.clock.now()
        try:
            message_id, payload = parse_packet(data)
        except ParseError:
            return  # Motive ignores what it cannot read
        self.requests_received[message_id] = self.requests_received.get(message_id, 0) + 1
        if message_id == NAT_CONNECT:
            parse_connect(payload)
            self.connects_received += 1
            if self.connection == "unicast":
                self.clients[source] = self.clock.now()
            self._reply(NAT_SERVERINFO, build.build_server_info(self.server_info()), source)
        elif message_id == NAT_KEEPALIVE:
            self.keepalives_received += 1
        elif message_id == NAT_DISCONNECT:
            self.disconnects_received += 1
            self.clients.pop(source, None)
        elif message_id == NAT_REQUEST_MODELDEF:
            defs = self.scene.model_definitions(self.natnet_version)
            self._reply(NAT_MODELDEF, build.build_model_definitions(defs, self.natnet_version), source)
        elif message_id == NAT_ECHOREQUEST and self.answer_echo:
            token = parse_echo_request(payload)
            self._reply(
                NAT_ECHORESPONSE, build.build_echo_response(token, self.ticks(self.clock.now())), source
            )
        elif message_id == NAT_REQUEST:
            command = parse_text(payload)
            if command == "FrameRate":
                self._reply(NAT_RESPONSE, struct.pack("<f", self.rate_hz), source)
            elif command.startswith("Bitstream"):
                v = self.natnet_version
                self._reply(NAT_RESPONSE, build.build_text(f"Bitstream,{v[0]}.{v[1]}"), source)
            else:
                self._reply(NAT_UNRECOGNIZED_REQUEST, b"", source)
        elif message_id == NAT_REQUEST_FRAMEOFDATA and self._last_packet is not None:
            if self._cmd is not None:
                self._cmd.sendto(self._last_packet, source)
        else:
            self._reply(NAT_UNRECOGNIZED_REQUEST, b"", source)


class _CommandEndpoint(asyncio.DatagramProtocol):
    def __init__(self, emulator: NatNetEmulator) -> None:
        self.emulator = emulator

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        try:
            self.emulator.on_command(data, (str(addr[0]), int(addr[1])))
        except Exception as exc:  # a bad request costs that request only
            _log.warning("natnet_emulator_command_failed", error=repr(exc))


_OPTION_KEYS = (
    "natnet_version",
    "connection",
    "command_port",
    "data_port",
    "address",
    "multicast_group",
    "rigid_body_id",
    "extra_bodies",
    "up_axis",
    "client_timeout_s",
    "answer_echo",
    "seed",
)


def _version_option(value: Any) -> tuple[int, int]:
    if isinstance(value, str):
        parts = value.split(".")
    elif isinstance(value, list | tuple):
        parts = [str(v) for v in value]
    else:
        parts = [str(value)]
    try:
        version = (int(parts[0]), int(parts[1]))
    except (ValueError, IndexError):
        raise ValueError(f"found {value!r}, expected a NatNet version such as 4.1 or 3.1") from None
    if version not in KNOWN_VERSIONS:
        raise ValueError(
            f"found {value!r}, expected one of {', '.join(f'{a}.{b}' for a, b in KNOWN_VERSIONS)}"
        )
    return version


def create_emulator(device: str, world: Any, clock: Clock, options: Mapping[str, Any]) -> NatNetEmulator:
    """The emulator for ``device`` (``mocap``) over ``world``; ``options`` (all optional): natnet_version
    (``"4.1"``), connection (``unicast``), command_port / data_port (Motive's 1510 / 1511; 0 =
    ephemeral), address (``127.0.0.1``), multicast_group, rigid_body_id (1), extra_bodies (1), up_axis,
    client_timeout_s, answer_echo, seed. Raises ConfigError naming every bad option."""
    problems: list[str] = []
    if device != "mocap":
        problems.append(f"emulate.{device}: the NatNet emulator serves the mocap device only")
    kwargs: dict[str, Any] = {"command_port": 1510, "data_port": 1511}
    for key, value in options.items():
        path = f"emulate.{device}.{key}"
        if key not in _OPTION_KEYS:
            problems.append(f"{path}: unknown option; expected one of: {', '.join(_OPTION_KEYS)}")
            continue
        try:
            if key == "natnet_version":
                kwargs[key] = _version_option(value)
            elif key in ("command_port", "data_port", "rigid_body_id", "extra_bodies", "seed"):
                if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                    raise ValueError(f"found {value!r}, expected an integer >= 0")
                kwargs[key] = value
            elif key == "answer_echo":
                if not isinstance(value, bool):
                    raise ValueError(f"found {value!r}, expected true or false")
                kwargs[key] = value
            elif key == "client_timeout_s":
                if not isinstance(value, int | float) or isinstance(value, bool) or value <= 0:
                    raise ValueError(f"found {value!r}, expected a number of seconds > 0")
                kwargs[key] = float(value)
            else:
                kwargs[key] = str(value)
        except ValueError as exc:
            problems.append(f"{path}: {exc}")
    if problems:
        raise ConfigError(problems)
    try:
        return NatNetEmulator(clock, world, **kwargs)
    except ValueError as exc:
        raise ConfigError([f"emulate.{device}: {exc}"]) from exc
