"""The live view through the daemon (issue 17 item 3): ``teleopd run`` with ``service.foxglove.enabled``
serves the recorded topics over the Foxglove WebSocket protocol; a real WebSocket client (``websockets``,
subprotocol ``foxglove.sdk.v1``) reads serverInfo and advertise, subscribes to ``/phase`` and
``/force/estimate`` by channel id and receives their message-data frames, whose JSON has every field of
the recorder's schema; ``teleopd status`` shows the client and the messages sent; a client that connects,
subscribes and disconnects again and again leaves the daemon flying and the counters consistent.

Every wait is bounded in count and time (the daemon runs for a fixed duration in its own thread).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
import struct
import threading
import time
from pathlib import Path
from typing import Any

import websockets

from teleopd.errors import TeleopdError
from teleopd.record.topics import TOPIC_SCHEMAS, schema_name
from teleopd.service.client import request

SUBPROTOCOL = "foxglove.sdk.v1"
"""The subprotocol the SDK's server accepts (it refuses the older foxglove.websocket.v1 handshake)."""

MESSAGE_DATA = 0x01
"""Opcode of a binary message-data frame: u8 opcode, u32 subscription id, u64 log time [ns], payload
(little-endian; Foxglove WebSocket protocol)."""

HEADER = struct.Struct("<BIQ")


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def start_daemon(tmp_path: Path, port: int, duration_s: float) -> tuple[threading.Thread, dict[str, Any]]:
    return start_daemon_with(tmp_path, port, duration_s, [])


def start_daemon_with(
    tmp_path: Path, port: int, duration_s: float, more: list[str]
) -> tuple[threading.Thread, dict[str, Any]]:
    """``teleopd run`` (run_daemon) in a thread with the live view on ``port`` and ``more`` overrides."""
    from teleopd.runner import run_daemon

    result: dict[str, Any] = {}

    def daemon() -> None:
        try:
            result["r"] = run_daemon(
                overrides=[
                    "service.foxglove.enabled=true",
                    f"service.foxglove.port={port}",
                    f"service.control_socket={tmp_path / 'control.sock'}",
                    *more,
                ],
                out=tmp_path / "run.mcap",
                duration_s=duration_s,
            )
        except BaseException as exc:  # reported by the test
            result["error"] = exc

    thread = threading.Thread(target=daemon, name="daemon")
    thread.start()
    return thread, result


async def connect(port: int) -> Any:
    for _ in range(200):  # the server binds before the loops start: at most a few seconds
        try:
            return await websockets.connect(
                f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], open_timeout=2.0
            )
        except OSError:
            await asyncio.sleep(0.05)
    raise AssertionError(f"no live view on 127.0.0.1:{port}")


async def advertised(ws: Any) -> dict[str, dict[str, Any]]:
    """serverInfo, then the advertise message(s) until every recorded topic is known: topic -> channel."""
    info = json.loads(await asyncio.wait_for(ws.recv(), 5.0))
    assert info["op"] == "serverInfo" and info["name"] == "teleopd"
    channels: dict[str, dict[str, Any]] = {}
    for _ in range(50):
        if set(TOPIC_SCHEMAS) <= set(channels):
            break
        message = json.loads(await asyncio.wait_for(ws.recv(), 5.0))
        if message["op"] == "advertise":
            channels.update({c["topic"]: c for c in message["channels"]})
    return channels


async def leave(ws: Any, abrupt: bool) -> None:
    """Disconnect: a clean close while reading what still comes (a client that stops reading makes its
    close wait behind its own backlog), or an abrupt one (the TCP connection dropped: a viewer killed,
    the link lost)."""
    if abrupt:
        ws.transport.abort()
        return

    async def read_rest() -> None:
        with contextlib.suppress(websockets.ConnectionClosed):
            async for _ in ws:
                pass

    reader = asyncio.create_task(read_rest())
    await ws.close()
    await asyncio.wait_for(reader, 5.0)


def test_a_websocket_client_receives_phase_and_force_estimates_live(tmp_path: Path) -> None:
    port = free_port()
    thread, result = start_daemon(tmp_path, port, duration_s=6.0)
    received: dict[str, list[dict[str, Any]]] = {"/phase": [], "/force/estimate": []}
    seen: dict[str, Any] = {}

    async def client() -> None:
        ws = await connect(port)
        try:
            seen["subprotocol"] = ws.subprotocol
            channels = await advertised(ws)
            seen["channels"] = channels
            subscriptions = {1: "/phase", 2: "/force/estimate"}
            await ws.send(
                json.dumps(
                    {
                        "op": "subscribe",
                        "subscriptions": [
                            {"id": sid, "channelId": channels[topic]["id"]}
                            for sid, topic in subscriptions.items()
                        ],
                    }
                )
            )
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline and min(len(v) for v in received.values()) < 20:
                frame = await asyncio.wait_for(ws.recv(), 5.0)
                if not isinstance(frame, bytes):
                    continue
                opcode, sid, log_time_ns = HEADER.unpack_from(frame)
                assert opcode == MESSAGE_DATA and sid in subscriptions
                payload = json.loads(frame[HEADER.size :])
                assert log_time_ns == round(payload["t"] * 1e9)
                received[subscriptions[sid]].append(payload)
            status = request(tmp_path / "control.sock", "status")
            seen["status"] = status["foxglove"]
        finally:
            await leave(ws, abrupt=False)

    try:
        asyncio.run(client())
    finally:
        thread.join(30.0)
    assert not thread.is_alive() and "error" not in result, result.get("error")
    # the SDK's subprotocol, every recorded topic advertised with the recorder's schema name and schema
    assert seen["subprotocol"] == SUBPROTOCOL
    for topic, schema in TOPIC_SCHEMAS.items():
        channel = seen["channels"][topic]
        assert (channel["encoding"], channel["schemaEncoding"]) == ("json", "jsonschema")
        assert channel["schemaName"] == schema_name(topic)
        assert json.loads(channel["schema"]) == schema
    # message-data frames for both topics, each with every field its schema requires
    for topic, messages in received.items():
        assert len(messages) >= 20, (topic, len(messages))
        required = set(TOPIC_SCHEMAS[topic]["required"])
        for message in messages:
            assert required <= set(message), (topic, required - set(message))
    assert {m["phase"] for m in received["/phase"]} <= {"nominal", "recovery"}
    assert all(len(m["control_n"]) == 3 for m in received["/force/estimate"])
    # teleopd status: the client, its two subscriptions, messages sent
    fox = seen["status"]
    assert fox["enabled"] is True and fox["error"] is None
    assert fox["address"] == f"ws://127.0.0.1:{port}"
    assert (fox["clients"], fox["subscriptions"]) == (1, 2)
    assert fox["sent"] >= 40
    assert result["r"].summary["setpoints_sent"] > 0


def test_clients_coming_and_going_leave_the_daemon_flying(tmp_path: Path) -> None:
    port = free_port()
    thread, result = start_daemon(tmp_path, port, duration_s=8.0)
    rounds = {"done": 0}

    async def churn() -> None:
        first = await connect(port)  # wait for the loops to run: a first /phase message
        try:
            channels = await advertised(first)
            subscribe = {"id": 1, "channelId": channels["/phase"]["id"]}
            await first.send(json.dumps({"op": "subscribe", "subscriptions": [subscribe]}))
            for _ in range(50):
                if isinstance(await asyncio.wait_for(first.recv(), 10.0), bytes):
                    break
        finally:
            await leave(first, abrupt=False)
        deadline = time.monotonic() + 3.0
        for n in range(30):  # connect, subscribe to everything, read one frame, disconnect
            if time.monotonic() > deadline:
                break
            ws = await websockets.connect(
                f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], open_timeout=2.0
            )
            try:
                channels = await advertised(ws)
                subscriptions = [{"id": i, "channelId": c["id"]} for i, c in enumerate(channels.values())]
                await ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))
                for _ in range(20):
                    if isinstance(await asyncio.wait_for(ws.recv(), 2.0), bytes):
                        break
            finally:
                await leave(ws, abrupt=n % 2 == 1)
            rounds["done"] += 1

    try:
        asyncio.run(churn())
        status: dict[str, Any] = {}
        for _ in range(40):  # the SDK reports the last unsubscribe shortly after the close
            with contextlib.suppress(TeleopdError):
                status = request(tmp_path / "control.sock", "status")["foxglove"]
            if status.get("clients") == 0:
                break
            time.sleep(0.05)
    finally:
        thread.join(30.0)
    assert not thread.is_alive() and "error" not in result, result.get("error")
    assert rounds["done"] >= 5
    assert (status["clients"], status["subscriptions"], status["error"]) == (0, 0, None)
    assert status["sent"] >= rounds["done"]
    assert result["r"].summary["setpoints_sent"] > 0


def test_a_message_that_cannot_be_encoded_is_dropped_and_counted_and_the_next_one_sent() -> None:
    from teleopd.record.live import FoxgloveLive

    live = FoxgloveLive("127.0.0.1", 0, drain_period_s=3600.0)  # drained by the test
    live.start()
    frames: list[bytes] = []

    async def client() -> None:
        ws = await connect(live.port)
        try:
            channels = await advertised(ws)
            subscribe = {"id": 5, "channelId": channels["/phase"]["id"]}
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [subscribe]}))
            for _ in range(100):  # the SDK reports the subscription on its own thread
                live.drain()  # (reads the server's reports: drained by the test)
                if live.statistics().subscriptions == 1:
                    break
                await asyncio.sleep(0.02)
            # given a subscribed client, when the loop offers a message with a value JSON cannot hold, then
            # a good one, and the drain thread runs
            assert live.offer_nowait("/phase", 1.0, {"phase": object()})
            assert live.offer_nowait("/phase", 2.0, {"phase": "nominal"})
            assert live.drain() == 1
            frame = await asyncio.wait_for(ws.recv(), 5.0)
            assert isinstance(frame, bytes)
            frames.append(frame)
        finally:
            await leave(ws, abrupt=False)

    try:
        asyncio.run(client())
        stats = live.statistics()
    finally:
        live.close()
    # then the bad one is dropped and counted, the good one reaches the client with its log time
    assert (stats.sent, stats.dropped) == (1, 1)
    opcode, sid, log_time_ns = HEADER.unpack_from(frames[0])
    assert (opcode, sid, log_time_ns) == (MESSAGE_DATA, 5, 2_000_000_000)
    assert json.loads(frames[0][HEADER.size :]) == {"t": 2.0, "phase": "nominal"}


def test_a_client_that_stops_reading_loses_messages_in_the_sdk_while_teleopd_hands_over_every_one() -> None:
    from teleopd.record.live import FoxgloveLive

    live = FoxgloveLive("127.0.0.1", 0, drain_period_s=3600.0)  # drained by the test
    live.start()
    offered, big = 3000, "a" * 20_000  # 60 MB: beyond the socket buffers and the SDK's 1024-message backlog
    seen: dict[str, int] = {}

    async def scenario() -> None:
        # given a client with a 4 KiB receive buffer that subscribes to /phase and never reads again,
        raw = socket.socket()
        raw.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        raw.connect(("127.0.0.1", live.port))
        stalled = await websockets.connect(
            f"ws://127.0.0.1:{live.port}", sock=raw, subprotocols=[SUBPROTOCOL], max_queue=1, open_timeout=2.0
        )
        reader = await connect(live.port)  # and one that reads
        received = [0]
        try:
            for ws in (stalled, reader):
                channels = await advertised(ws)
                phase = {"id": 1, "channelId": channels["/phase"]["id"]}
                await ws.send(json.dumps({"op": "subscribe", "subscriptions": [phase]}))
            for _ in range(100):
                live.drain()  # (reads the server's reports: drained by the test)
                if live.statistics().subscriptions == 2:
                    break
                await asyncio.sleep(0.02)

            async def read() -> None:
                with contextlib.suppress(websockets.ConnectionClosed):
                    async for frame in reader:
                        received[0] += isinstance(frame, bytes)

            reading = asyncio.create_task(read())

            def push() -> None:  # the loop's offers and the drain thread's work, in a worker thread
                for i in range(offered):
                    live.offer_nowait("/phase", i * 1e-3, {"phase": big})
                    if i % 100 == 99:
                        flush()

            def flush() -> None:
                """A drain, then drains until the server process took it all (at most 10 s): the server
                logs to the SDK as fast as the pipe brings it, whatever the stalled client does."""
                live.drain()
                deadline = time.monotonic() + 10.0
                while live._pending and time.monotonic() < deadline:
                    time.sleep(0.002)
                    live.drain()

            # when 3000 large messages are offered and drained
            await asyncio.wait_for(asyncio.to_thread(push), 60.0)
            for _ in range(100):  # the reader catches up with what its backlog kept
                if received[0] > 0 and live.statistics().sent == offered:
                    break
                await asyncio.sleep(0.05)
            seen.update(received=received[0], clients=live.statistics().clients)
            reading.cancel()
        finally:
            await leave(reader, abrupt=True)
            await leave(stalled, abrupt=True)

    try:
        asyncio.run(scenario())
        stats = live.statistics()
    finally:
        live.close()
    # then teleopd handed every message to the server process without refusing one (its Channel.log never
    # waited for the stalled client, or the pipe would have backed up into drops), the reading client was
    # served, and the stalled one was not disconnected
    assert (stats.sent, stats.dropped) == (offered, 0)
    assert seen["received"] > 0
    assert seen["clients"] == 2
