"""The NatNet link: sockets, connection, keep-alive, echo, and the filter every datagram goes through.

Shared by the client (:mod:`drivers.natnet.client`) and the probe (:mod:`drivers.natnet.probe`); it
knows nothing of poses. Protocol facts are from ``shared/protocols/natnet.md`` (sections named inline).

Sockets (section 3), all asyncio datagram endpoints on the running loop (no threads, no blocking):

* the *command socket*, bound to the local interface address on an ephemeral port: NAT_CONNECT and
  every request leave from it and the replies come back to it. It is never ``connect()``-ed (the
  kernel would then drop unicast frames, which come from the server's data port).
* ``unicast``: the server sends the frames to the command socket too (to the source endpoint of our
  NAT_CONNECT); NAT_KEEPALIVE goes to the server's command port every ``keepalive_interval_s``.
* ``multicast``: a second socket bound to the group address and the data port (SO_REUSEADDR, so
  other clients on this machine can listen too) joins the group on the local interface.

Every datagram (the filter of section 9): one from another address than the configured server (in
unicast also: from another port than its command port or data port) is dropped (``foreign_source``);
one whose length is not ``4 + payload_bytes`` is dropped (``malformed_header``); frames are parsed
completely (:func:`parse.parse_frame_bodies`) before any of it is used (``malformed_frame``), and a
frame whose number is not newer than the last one is dropped (``stale_frame``) unless Motive restarted
(or a take looped): the number jumped far back *and* Motive's own timestamp (``timestamp_s``, its
software clock) went back too, and the next frame confirms it (its number follows that frame's and its
timestamp is later). Such a frame is held back (``restart_unconfirmed`` while it waits); the confirming
frame restarts the numbering and the clock map. A frame far back whose timestamp does not go back, or a
held one the next frame does not confirm (the old numbering goes on), is a replayed or forged datagram:
dropped as ``stale_frame``. Unknown message ids are counted and ignored.
Each drop is counted, logged at most once per ``bad_packet_log_interval_s`` (with the counts since
the last log line), and costs that one datagram only.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
from collections.abc import Callable
from typing import Any

import structlog

from drivers.natnet import build
from drivers.natnet.clock_map import ServerClockMap
from drivers.natnet.frame_parse import FrameBodies, parse_frame_bodies
from drivers.natnet.parse import (
    parse_echo_response,
    parse_model_definitions,
    parse_packet,
    parse_server_info,
    parse_text,
)
from drivers.natnet.records import (
    DATASET_MARKER_SET,
    DATASET_RIGID_BODY,
    FRAME_MODELS_CHANGED,
    KNOWN_VERSIONS,
    NAT_CONNECT,
    NAT_DISCONNECT,
    NAT_ECHOREQUEST,
    NAT_ECHORESPONSE,
    NAT_FRAMEOFDATA,
    NAT_KEEPALIVE,
    NAT_MESSAGESTRING,
    NAT_MODELDEF,
    NAT_REQUEST_MODELDEF,
    NAT_RESPONSE,
    NAT_SERVERINFO,
    NAT_UNRECOGNIZED_REQUEST,
    ModelDefinitions,
    ParseError,
    ServerInfo,
    is_known_version,
    version_str,
)
from drivers.natnet.settings import NatNetSettings
from teleopd.errors import DriverInitError, DriverTimeoutError
from teleopd.ports import Clock

_log = structlog.get_logger("teleopd.natnet")

FrameHandler = Callable[[FrameBodies, float], None]
"""Called (in the receive callback) with each accepted frame and its arrival time on the daemon clock."""

CLIENT_NAME = "teleopd"
CLIENT_VERSION = (0, 1, 0, 0)
CLIENT_NATNET_VERSION = (4, 1, 0, 0)
"""What teleopd says of itself in NAT_CONNECT's sSender block (informative only for the server)."""

MODELDEF_MASK = (1 << DATASET_MARKER_SET) | (1 << DATASET_RIGID_BODY)
"""NAT_REQUEST_MODELDEF type mask: marker sets + rigid bodies (0x3). Motive 3.1 answers only a request
that carries a mask (section 7, field report)."""

MODELDEF_REQUEST_MIN_INTERVAL_S = 1.0
"""At most one model-definition request per second when frames keep saying the models changed."""

RESTART_BACK_FRAMES = 120
"""A frame number this far below the last one (1 s at 120 Hz) may be a Motive restart or a looped take,
not a reordered datagram (those are a few frames old at most): when Motive's timestamp went back too and
the next frame confirms it, the numbering and the clock map restart (module docstring)."""

HOUSEKEEPING_PERIOD_S = 0.1
"""How often the link checks its keep-alive, echo, reconnect and model-request deadlines [s]."""

MAX_OUTSTANDING_ECHOES = 16
"""Echo requests remembered while waiting for their answer (older ones are forgotten)."""

RECEIVE_BUFFER_BYTES = 1 << 20
"""SO_RCVBUF asked for each socket: ~2500 frames of 400 bytes, so a stalled loop loses nothing for
seconds (the kernel may grant less; nothing depends on it)."""


class BadPacketLog:
    """Counts dropped datagrams by reason and logs them at most once per ``interval_s``.

    The first drop is logged at once; later ones are summed into the next line (counts since the last
    line, and the latest detail). Cheap: a dict increment per drop; the detail is formatted only when
    a line is written. Safe in the receive callback.
    """

    def __init__(self, device: str, server: str, clock: Clock, interval_s: float) -> None:
        self.device = device
        self.server = server
        self.clock = clock
        self.interval_s = interval_s
        self.counts: dict[str, int] = {}
        self._since_log: dict[str, int] = {}
        self._last_log_s: float | None = None
        self.lines_logged = 0

    def note(self, reason: str, detail: object = None) -> None:
        self.counts[reason] = self.counts.get(reason, 0) + 1
        self._since_log[reason] = self._since_log.get(reason, 0) + 1
        now = self.clock.now()
        if self._last_log_s is not None and now - self._last_log_s < self.interval_s:
            return
        self._last_log_s = now
        self.lines_logged += 1
        _log.warning(
            "natnet_packets_dropped",
            device=self.device,
            server=self.server,
            since_last_report=dict(self._since_log),
            latest=reason,
            detail=str(detail) if detail is not None else None,
            hint="datagrams that are not well-formed NatNet from the configured server are dropped",
        )
        self._since_log.clear()

    @property
    def total(self) -> int:
        return sum(self.counts.values())


class _Endpoint(asyncio.DatagramProtocol):
    def __init__(self, link: NatNetLink, via: str) -> None:
        self.link = link
        self.via = via

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        self.link._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        self.link.bad.note("socket_error", exc)


class NatNetLink:
    """One connection to a Motive server (see the module docstring)."""

    def __init__(
        self,
        settings: NatNetSettings,
        clock: Clock,
        on_frame: FrameHandler,
        *,
        device: str = "mocap",
        log_connect: bool = True,
    ) -> None:
        """``on_frame`` gets each accepted frame; ``log_connect`` False keeps the connection line out of
        the log (the probe prints its own report)."""
        self.settings = settings
        self._log_connect = log_connect
        self.clock = clock
        self.device = device
        self._on_frame = on_frame
        self.server = settings.server_address
        self.bad = BadPacketLog(
            device, f"{self.server}:{settings.command_port}", clock, settings.bad_packet_log_interval_s
        )
        self.server_info: ServerInfo | None = None
        self.version: tuple[int, int, int, int] | None = None
        self.version_error: str | None = None
        self.model_definitions: ModelDefinitions | None = None
        self.clock_map: ServerClockMap | None = None
        self.local_address = ""
        self.last_frame_arrival_s: float | None = None
        self.last_frame_number: int | None = None
        self.last_frame_timestamp_s: float | None = None
        """Motive's software-clock timestamp of the last accepted frame [s, Motive's clock]."""
        self._restart_candidate: tuple[int, float] | None = None
        """(frame number, Motive timestamp) of a frame that looks like a restart, until the next frame."""
        self.opened_s: float | None = None
        self.frames_accepted = 0
        self.frame_gaps = 0
        self.frames_missed = 0
        self.restarts_seen = 0
        self.connects_sent = 0
        self.reconnects = 0
        self.keepalives_sent = 0
        self.echoes_sent = 0
        self.echoes_answered = 0
        self.messages_ignored = 0
        self.server_messages: list[str] = []
        self._command: asyncio.DatagramTransport | None = None
        self._data: asyncio.DatagramTransport | None = None
        self._info_waiter: asyncio.Future[ServerInfo] | None = None
        self._task: asyncio.Task[None] | None = None
        self._echo_sent: dict[int, float] = {}
        self._echo_token = 0
        self._last_connect_s = 0.0
        self._modeldef_wanted = False
        self._last_modeldef_s = -1e9
        self._closed = False
        self._source_ports: frozenset[int] | None = (
            frozenset((settings.command_port, settings.data_port))
            if settings.connection == "unicast"
            else None
        )
        """Unicast: the server's ports a datagram may come from (replies from its command port, frames
        from its data port, section 3); None in multicast, where the group already selects the stream."""

    # ---- open / close -----------------------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        return self._command is not None and not self._closed

    def _where(self) -> str:
        s = self.settings
        return (
            f"{s.connection} from {self.local_address or 'any'} to Motive at {self.server}:{s.command_port}"
        )

    async def open(self) -> ServerInfo:
        """Open the sockets, NAT_CONNECT, wait for NAT_SERVERINFO and check it; start the housekeeping.

        Raises DriverInitError (bad address, socket or group; a NatNet version the parser does not
        know; a connection type Motive does not stream) or DriverTimeoutError (no server info after
        ``connect_tries`` x ``connect_timeout_s``). Sockets are closed again on failure.
        """
        if self._closed:
            raise DriverInitError(f"{self.device}: NatNet link already closed; make a new one")
        s = self.settings
        loop = asyncio.get_running_loop()
        try:
            self.local_address = s.local_address or _route_address(self.server, s.command_port)
            command = _udp_socket()
            try:
                command.bind((self.local_address, 0))
            except OSError as exc:
                command.close()
                raise DriverInitError(
                    f"{self.device}: cannot bind the NatNet command socket to {self.local_address}: {exc}; "
                    "check devices.mocap.local_address is an address of this machine on the mocap network"
                ) from exc
            self._command, _ = await loop.create_datagram_endpoint(
                lambda: _Endpoint(self, "command"), sock=command
            )
            if s.connection == "multicast":
                data = _multicast_socket(self.device, s.multicast_group, s.data_port, self.local_address)
                self._data, _ = await loop.create_datagram_endpoint(
                    lambda: _Endpoint(self, "data"), sock=data
                )
            info = await self._connect()
            self._check_server(info)
        except BaseException:
            self._close_transports()
            raise
        self.opened_s = self.clock.now()
        self._request_model_definitions()
        self._task = loop.create_task(self._housekeeping(), name=f"natnet-link:{self.device}")
        if self._log_connect:
            _log.info(
                "natnet_connected",
                device=self.device,
                server=f"{self.server}:{s.command_port}",
                application=info.application,
                application_version=version_str(info.application_version),
                natnet_version=version_str(info.natnet_version),
                connection=s.connection,
                local_address=self.local_address,
                clock_frequency_hz=info.clock_frequency_hz,
            )
        return info

    async def _connect(self) -> ServerInfo:
        s = self.settings
        loop = asyncio.get_running_loop()
        for _ in range(s.connect_tries):
            self._info_waiter = loop.create_future()
            self._send_connect()
            try:
                return await asyncio.wait_for(asyncio.shield(self._info_waiter), timeout=s.connect_timeout_s)
            except TimeoutError:
                continue
            finally:
                self._info_waiter = None
        raise DriverTimeoutError(
            f"{self.device}: no NAT_SERVERINFO from Motive at {self.server}:{s.command_port} after "
            f"{s.connect_tries} NAT_CONNECT tries of {s.connect_timeout_s:g} s ({self._where()}); check "
            "Motive is running with streaming enabled, its Local Interface faces this network, the command "
            "port and that no firewall drops UDP"
        )

    def _check_server(self, info: ServerInfo) -> None:
        s = self.settings
        problem = self._version_problem(info)
        if problem is not None:
            raise DriverInitError(f"{self.device}: {problem}")
        if info.multicast is not None and info.multicast != (s.connection == "multicast"):
            streams = "multicast" if info.multicast else "unicast"
            raise DriverInitError(
                f"{self.device}: Motive at {self.server} streams {streams} but devices.mocap.connection "
                f"is {s.connection}; set devices.mocap.connection={streams} (or change Motive's "
                "Transmission Type)"
            )
        if s.connection == "multicast":
            if info.data_port is not None and info.data_port != s.data_port:
                raise DriverInitError(
                    f"{self.device}: Motive at {self.server} streams on data port {info.data_port} but "
                    f"devices.mocap.data_port is {s.data_port}; set devices.mocap.data_port={info.data_port}"
                )
            if info.multicast_group not in (None, "0.0.0.0", s.multicast_group):
                raise DriverInitError(
                    f"{self.device}: Motive at {self.server} streams to group {info.multicast_group} but "
                    f"devices.mocap.multicast_group is {s.multicast_group}; set it to {info.multicast_group}"
                )

    def _version_problem(self, info: ServerInfo) -> str | None:
        v = info.natnet_version
        if is_known_version(v):
            return None
        known = ", ".join(f"{a}.{b}" for a, b in KNOWN_VERSIONS)
        return (
            f"Motive at {self.server} ({info.application} {version_str(info.application_version)}) streams "
            f"NatNet {version_str(v)}, which teleopd's parser does not know (known: {known}); frames would "
            "be misparsed, so none are used. Set Motive's streaming bitstream to a known version, or update "
            "teleopd"
        )

    def _adopt(self, info: ServerInfo) -> None:
        self.server_info = info
        if self._source_ports is not None and info.data_port:
            self._source_ports = frozenset(
                (self.settings.command_port, self.settings.data_port, info.data_port)
            )
        problem = self._version_problem(info)
        self.version_error = problem
        self.version = None if problem is not None else info.natnet_version
        frequency = info.clock_frequency_hz
        if frequency:
            if self.clock_map is None or self.clock_map.frequency_hz != frequency:
                self.clock_map = ServerClockMap(frequency, self.settings.clock_window_s)
        else:
            self.clock_map = None

    async def close(self) -> None:
        """Stop the housekeeping, say NAT_DISCONNECT (unicast), close the sockets; idempotent."""
        if self._closed:
            return
        self._closed = True
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await asyncio.wait_for(task, timeout=1.0)
        if self._command is not None and self.settings.connection == "unicast":
            self._send(NAT_DISCONNECT)
        self._close_transports()

    def _close_transports(self) -> None:
        for transport in (self._data, self._command):
            if transport is not None:
                transport.close()
        self._data = None
        self._command = None

    # ---- sending ----------------------------------------------------------------------------------
    def _send(self, message_id: int, payload: bytes = b"") -> None:
        if self._command is None:
            return
        try:
            self._command.sendto(
                build.build_packet(message_id, payload), (self.server, self.settings.command_port)
            )
        except OSError as exc:  # e.g. the interface went down: counted, the link retries on its own
            self.bad.note("send_failed", exc)

    def _send_connect(self) -> None:
        self._last_connect_s = self.clock.now()
        self.connects_sent += 1
        self._send(NAT_CONNECT, build.build_connect(CLIENT_NAME, CLIENT_VERSION, CLIENT_NATNET_VERSION))

    def _request_model_definitions(self) -> None:
        self._last_modeldef_s = self.clock.now()
        self._modeldef_wanted = False
        self._send(NAT_REQUEST_MODELDEF, build.build_request_modeldef(MODELDEF_MASK))

    def _send_echo(self) -> None:
        self._echo_token = (self._echo_token + 1) & 0xFFFFFFFFFFFFFFFF
        sent = self._echo_sent
        sent[self._echo_token] = self.clock.now()
        while len(sent) > MAX_OUTSTANDING_ECHOES:
            del sent[next(iter(sent))]
        self.echoes_sent += 1
        self._send(NAT_ECHOREQUEST, build.build_echo_request(self._echo_token))

    async def _housekeeping(self) -> None:
        """Keep-alive (unicast), echo requests, NAT_CONNECT again after a silence, model requests."""
        s = self.settings
        clock = self.clock
        next_keepalive = clock.now() + s.keepalive_interval_s
        next_echo = clock.now()
        deadline = clock.now()
        while True:
            deadline += HOUSEKEEPING_PERIOD_S
            await clock.sleep_until(deadline)
            now = clock.now()
            if deadline < now - HOUSEKEEPING_PERIOD_S:
                deadline = now  # the loop was stalled: skip the missed checks, never burst
            try:
                if s.connection == "unicast" and now >= next_keepalive:
                    next_keepalive = now + s.keepalive_interval_s
                    self.keepalives_sent += 1
                    self._send(NAT_KEEPALIVE)
                if s.echo_interval_s > 0 and now >= next_echo:
                    next_echo = now + s.echo_interval_s
                    self._send_echo()
                last = (
                    self.last_frame_arrival_s
                    if self.last_frame_arrival_s is not None
                    else self.opened_s or now
                )
                if now - last >= s.reconnect_after_s and now - self._last_connect_s >= s.reconnect_after_s:
                    # Safe to repeat (section 3); a unicast server that forgot us registers us again.
                    self.reconnects += 1
                    self._send_connect()
                if self._modeldef_wanted and now - self._last_modeldef_s >= MODELDEF_REQUEST_MIN_INTERVAL_S:
                    self._request_model_definitions()
            except Exception as exc:  # never let housekeeping die: count it and go on
                self.bad.note("housekeeping_error", repr(exc))

    # ---- receiving --------------------------------------------------------------------------------
    def _on_datagram(self, data: bytes, addr: tuple[Any, int]) -> None:
        arrival_s = self.clock.now()
        ports = self._source_ports
        if addr[0] != self.server or (ports is not None and addr[1] not in ports):
            self.bad.note("foreign_source", f"{addr[0]}:{addr[1]}")
            return
        try:
            message_id, payload = parse_packet(data)
            if message_id == NAT_FRAMEOFDATA:
                self._frame(payload, arrival_s)
            elif message_id == NAT_SERVERINFO:
                self._server_info(payload)
            elif message_id == NAT_MODELDEF:
                self._model_definitions(payload)
            elif message_id == NAT_ECHORESPONSE:
                self._echo_response(payload, arrival_s)
            elif message_id == NAT_MESSAGESTRING:
                text = parse_text(payload)
                self.server_messages = [*self.server_messages[-9:], text]
                _log.info("natnet_server_message", device=self.device, text=text)
            elif message_id in (NAT_RESPONSE, NAT_UNRECOGNIZED_REQUEST):
                self.messages_ignored += 1
            else:
                self.messages_ignored += 1
                self.bad.note("unknown_message", f"message id {message_id}, {len(payload)} bytes")
        except ParseError as exc:
            self.bad.note("malformed_header" if exc.field.startswith("header") else "malformed_payload", exc)
        except Exception as exc:  # a bug must cost one datagram, never the daemon
            self.bad.note("internal_error", repr(exc))

    def _frame(self, payload: bytes, arrival_s: float) -> None:
        version = self.version
        if version is None:
            self.bad.note("unknown_version", self.version_error or "no NAT_SERVERINFO yet")
            return
        try:
            frame = parse_frame_bodies(payload, version)
        except ParseError as exc:
            self.bad.note("malformed_frame", exc)
            return
        number = frame.frame_number
        stamp = frame.timestamp_s
        last = self.last_frame_number
        candidate, self._restart_candidate = self._restart_candidate, None
        if last is not None:
            if number <= last:
                last_stamp = self.last_frame_timestamp_s
                if (
                    candidate is not None
                    and candidate[0] < number <= candidate[0] + RESTART_BACK_FRAMES
                    and (stamp > candidate[1])
                ):
                    # The frame after a restart-looking one continues its numbering: Motive restarted.
                    self.restarts_seen += 1
                    if self.clock_map is not None:
                        self.clock_map.reset()
                    _log.warning(
                        "natnet_restart",
                        device=self.device,
                        server=self.server,
                        frame=number,
                        after_frame=last,
                        timestamp_s=stamp,
                        hint="Motive restarted or a take looped: the frame numbers and the clock map restart",
                    )
                elif last - number > RESTART_BACK_FRAMES and last_stamp is not None and stamp < last_stamp:
                    self._restart_candidate = (number, stamp)
                    self.bad.note("restart_unconfirmed", f"frame {number} after frame {last}: held back")
                    return
                else:
                    self.bad.note(
                        "stale_frame",
                        f"frame {number} (timestamp {stamp:.4f} s) after frame {last} ({last_stamp} s)",
                    )
                    return
            elif number > last + 1:
                self.frame_gaps += 1
                self.frames_missed += number - last - 1
        if candidate is not None and not (last is not None and number <= last):
            self.bad.note("stale_frame", f"frame {candidate[0]} not followed by its numbering: a replay")
        self.last_frame_number = number
        self.last_frame_timestamp_s = stamp
        self.last_frame_arrival_s = arrival_s
        self.frames_accepted += 1
        clock_map = self.clock_map
        if clock_map is not None and frame.stamp_transmit_ticks > 0:
            clock_map.observe_frame(arrival_s, frame.stamp_transmit_ticks)
        if frame.params & FRAME_MODELS_CHANGED:
            self._modeldef_wanted = True
        self._on_frame(frame, arrival_s)

    def _server_info(self, payload: bytes) -> None:
        info = parse_server_info(payload)
        self._adopt(info)
        waiter = self._info_waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(info)

    def _model_definitions(self, payload: bytes) -> None:
        if self.version is None:
            return
        self.model_definitions = parse_model_definitions(payload, self.version)

    def _echo_response(self, payload: bytes, arrival_s: float) -> None:
        token, ticks = parse_echo_response(payload)
        sent = self._echo_sent.pop(token, None)
        if sent is None:
            self.bad.note("unexpected_echo", f"token {token}")
            return
        self.echoes_answered += 1
        if self.clock_map is not None:
            self.clock_map.observe_echo(sent, arrival_s, ticks)

    def statistics(self) -> dict[str, object]:
        """Counters and connection facts (for diagnostics and the probe); cheap, never blocks."""
        info = self.server_info
        cm = self.clock_map
        return {
            "server": f"{self.server}:{self.settings.command_port}",
            "connection": self.settings.connection,
            "local_address": self.local_address,
            "server_application": info.application if info else None,
            "server_version": version_str(info.application_version) if info else None,
            "natnet_version": version_str(info.natnet_version) if info else None,
            "frames_accepted": self.frames_accepted,
            "frame_gaps": self.frame_gaps,
            "frames_missed": self.frames_missed,
            "restarts_seen": self.restarts_seen,
            "dropped": dict(self.bad.counts),
            "dropped_total": self.bad.total,
            "messages_ignored": self.messages_ignored,
            "connects_sent": self.connects_sent,
            "reconnects": self.reconnects,
            "keepalives_sent": self.keepalives_sent,
            "echoes_sent": self.echoes_sent,
            "echoes_answered": self.echoes_answered,
            "clock_offset_s": cm.offset_s() if cm else None,
            "echo_round_trip_s": cm.echo_round_trip_s() if cm else None,
            "clock_map_resets": cm.resets if cm else 0,
        }


def _udp_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setblocking(False)
    with contextlib.suppress(OSError):
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
    return sock


def _route_address(server: str, port: int) -> str:
    """The local address the kernel routes to ``server`` from (a UDP connect sends nothing)."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.connect((server, port))
        address: str = probe.getsockname()[0]
        return address
    except OSError as exc:
        raise DriverInitError(
            f"no route to the Motive PC {server}: {exc}; check devices.mocap.server_address and the network"
        ) from exc
    finally:
        probe.close()


def _multicast_socket(device: str, group: str, port: int, interface: str) -> socket.socket:
    """Bound to ``group:port`` (Linux delivers group traffic to a socket bound to the group or to
    INADDR_ANY, not to one bound to the interface address: section 3) and joined on ``interface``."""
    sock = _udp_socket()
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((group, port))
        membership = socket.inet_aton(group) + socket.inet_aton(interface)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, membership)
    except OSError as exc:
        sock.close()
        raise DriverInitError(
            f"{device}: cannot join the NatNet multicast group {group}:{port} on {interface}: {exc}; check "
            "devices.mocap.local_address is this machine's address on the mocap network and that the "
            "interface allows multicast (or use connection: unicast)"
        ) from exc
    return sock


__all__ = ["BadPacketLog", "FrameHandler", "NatNetLink"]
