"""drivers.dynamixel.wire: the hot loop's Protocol 2.0 packets, byte for byte as dynamixel-sdk builds
them, and a status reader that reassembles replies from any chunking and survives any byte stream."""

from __future__ import annotations

import random
import struct
from typing import Any

import pytest
from dynamixel_sdk import COMM_SUCCESS, PacketHandler
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.dynamixel import wire
from drivers.emulators.dxl_protocol import crc16 as emulator_crc16
from drivers.emulators.dxl_protocol import encode_status

HOT_ADDRESS = 126
HOT_LENGTH = 10


class RecordingPort:
    """What PacketHandler needs of a port to build and send a packet; keeps what it sends."""

    def __init__(self) -> None:
        self.is_using = False
        self.sent: list[bytes] = []

    def clearPort(self) -> None:
        pass

    def writePort(self, packet: list[int]) -> int:
        self.sent.append(bytes(packet))
        return len(packet)

    def setPacketTimeout(self, n: int) -> None:
        pass

    def setPacketTimeoutMillis(self, ms: float) -> None:
        pass


def sdk_bytes(call: str, *args: Any) -> bytes:
    port = RecordingPort()
    result = getattr(PacketHandler(2.0), call)(port, *args)
    assert result == COMM_SUCCESS or call == "syncWriteTxOnly"
    return port.sent[-1]


def test_crc_matches_the_protocol_check_value_and_the_sdks_crc() -> None:
    # given the fact sheet's check value (ping of id 1) and dynamixel-sdk's own CRC routine
    assert wire.instruction_packet(1, 0x01, b"") == bytes.fromhex("FFFFFD0001030001194E")
    sdk = PacketHandler(2.0)
    rng = random.Random(0)
    for n in range(0, 90):
        data = bytes(rng.randrange(256) for _ in range(n))
        assert wire.crc16(data) == sdk.updateCRC(0, list(data), n)
        assert wire.crc16(data[n // 2 :], wire.crc16(data[: n // 2])) == wire.crc16(data)  # continues


@pytest.mark.parametrize("fast", [False, True])
def test_group_read_packets_are_the_sdks_bytes(fast: bool) -> None:
    ids = [1, 2, 3, 4, 5]
    expected = sdk_bytes("syncReadTx", HOT_ADDRESS, HOT_LENGTH, ids, len(ids), fast)
    assert wire.sync_read_packet(ids, HOT_ADDRESS, HOT_LENGTH, fast) == expected


@given(raws=st.lists(st.integers(-(2**31), 2**31 - 1), min_size=1, max_size=6))
@settings(max_examples=200, deadline=None)
def test_goal_writes_are_the_sdks_bytes_including_byte_stuffing(raws: list[int]) -> None:
    # given any goal positions (negative ones as two's complement), ids 1..n
    values = [(i + 1, r) for i, r in enumerate(raws)]
    params: list[int] = []
    for sid, raw in values:
        params += [sid, *((raw & 0xFFFFFFFF).to_bytes(4, "little"))]
    expected = sdk_bytes("syncWriteTxOnly", 116, 4, params, len(params))
    assert wire.sync_write_packet(116, 4, values) == expected


@pytest.mark.parametrize("ids", [[1], [1, 2, 3], [1, 2, 3, 4, 5]])
def test_the_torque_off_write_the_loop_sends_itself_is_the_sdks_bytes(ids: list[int]) -> None:
    # Torque Enable (address 64, 1 byte) = 0 for every servo: what the driver sends through the SDK on
    # close, and, when the worker cannot finish a close, from the event loop as prebuilt bytes
    params: list[int] = []
    for sid in ids:
        params += (sid, 0)
    expected = sdk_bytes("syncWriteTxOnly", 64, 1, params, len(params))
    assert wire.sync_write_packet(64, 1, [(sid, 0) for sid in ids]) == expected


def test_a_goal_that_contains_the_header_pattern_is_stuffed() -> None:
    # given a raw goal whose bytes are FF FF FD: the sender must insert an FD (fact sheet section 4)
    packet = wire.sync_write_packet(116, 4, [(1, 0x00FDFFFF)])
    body = packet[7:-2]
    assert wire.STUFFED in body
    assert wire.unstuff(body)[6:10] == bytes((0xFF, 0xFF, 0xFD, 0x00))  # instruction, address, size, id
    assert struct.unpack_from("<H", packet, 5)[0] == len(packet) - 7


def status(sid: int, data: bytes, error: int = 0) -> bytes:
    return encode_status(sid, error, data)


def fast_reply(blocks: list[tuple[int, int, bytes]]) -> bytes:
    """A FAST SYNC READ reply built independently of wire.py: per servo [error, id, data, crc]."""
    n = 1 + sum(len(d) + 4 for _, _, d in blocks)
    packet = bytearray(wire.HEADER + bytes((0xFE, n & 0xFF, n >> 8, 0x55)))
    crc = emulator_crc16(packet)
    for sid, error, data in blocks:
        part = bytes((error, sid)) + data
        crc = emulator_crc16(part, crc)
        packet += part + bytes((crc & 0xFF, crc >> 8))
        crc = emulator_crc16(packet[-2:], crc)
    return bytes(packet)


def test_status_packets_come_out_whole_from_any_chunking_with_garbage_between() -> None:
    # given three status packets (one with a stuffed FF FF FD in its data) and garbage around them
    data = [bytes(range(10)), b"\xff\xff\xfd\x01\x02\x03\x04\x05\x06\x07", bytes(10)]
    stream = b"\x00\x13" + status(1, data[0]) + b"\xfd" + status(2, data[1], error=0x80) + status(3, data[2])
    for cut in range(1, len(stream)):
        reader = wire.StatusReader(None)
        got = reader.feed(stream[:cut]) + reader.feed(stream[cut:])
        # then each is returned once, unstuffed, with its error byte
        assert [(g.servo_id, g.error, g.data) for g in got] == [
            (1, 0, data[0]),
            (2, 0x80, data[1]),
            (3, 0, data[2]),
        ]


def test_a_corrupt_status_packet_names_the_id_in_its_header_and_the_next_one_still_parses() -> None:
    bad = bytearray(status(4, bytes(10)))
    bad[-1] ^= 0xFF
    reader = wire.StatusReader(None)
    got = reader.feed(bytes(bad) + status(5, bytes(range(10))))
    assert [(g.servo_id, g.data is None) for g in got] == [(4, True), (5, False)]


def test_a_fast_sync_read_reply_gives_one_status_per_servo_and_a_bad_crc_one_failure() -> None:
    blocks = [(sid, 0x80 if sid == 3 else 0, bytes((sid,)) * HOT_LENGTH) for sid in range(1, 6)]
    reply = fast_reply(blocks)
    assert len(reply) == wire.fast_reply_bytes(5, HOT_LENGTH)
    got = wire.StatusReader(HOT_LENGTH).feed(reply)
    assert [(g.servo_id, g.error, g.data) for g in got] == [(s, e, d) for s, e, d in blocks]
    corrupt = bytearray(reply)
    corrupt[20] ^= 0x01
    got = wire.StatusReader(HOT_LENGTH).feed(bytes(corrupt))
    assert [(g.servo_id, g.data) for g in got] == [(0xFE, None)]


@given(noise=st.binary(max_size=400), cut=st.integers(0, 400))
@settings(max_examples=300, deadline=None)
def test_any_byte_stream_never_raises(noise: bytes, cut: int) -> None:
    reader = wire.StatusReader(HOT_LENGTH)
    for g in reader.feed(noise[:cut]) + reader.feed(noise[cut:]):
        assert 0 <= g.servo_id <= 0xFF


@given(noise=st.binary(max_size=400).map(lambda b: b.replace(b"\xff", b"")), cut=st.integers(0, 440))
@settings(max_examples=300, deadline=None)
def test_a_packet_after_garbage_is_found(noise: bytes, cut: int) -> None:
    # given bytes that cannot start a header (no FF), then a valid status packet, cut anywhere
    good = status(7, bytes(range(10)))
    stream = noise + good
    reader = wire.StatusReader(HOT_LENGTH)
    got = reader.feed(stream[:cut]) + reader.feed(stream[cut:])
    # then exactly that packet comes out
    assert [(g.servo_id, g.data) for g in got] == [(7, bytes(range(10)))]
