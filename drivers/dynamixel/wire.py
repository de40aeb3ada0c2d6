"""Protocol 2.0 packets of the hot loop, built and parsed without the SDK's per-byte Python loops.

Why this exists: the bus's hot cycle (one FAST SYNC READ or SYNC READ of Present Current, Velocity and
Position, one SYNC WRITE of Goal Position) runs on the event loop (see :mod:`drivers.dynamixel.bus`,
"direct cycles"), where the SDK cannot: its ``rxPacket`` blocks and polls. The SDK still does everything
else (opening the port, baud rate, start-up, probes, recovery, stop) on the bus's worker thread.

Facts (``/work/shared/protocols/dynamixel.md`` section 4, from the ROBOTIS Protocol 2.0 e-Manual):

* instruction packet ``FF FF FD 00 | id | len_l len_h | instruction | params | crc_l crc_h`` with
  len = params + 3; status packet ``FF FF FD 00 | id | len | 0x55 | error | params | crc``;
* CRC-16, polynomial 0x8005, initial value 0, not reflected, over every byte from the first FF to the
  byte before the CRC, sent low byte first (check value: ping of id 1 is ``FF FF FD 00 01 03 00 01 19 4E``);
* byte stuffing: after every ``FF FF FD`` from the instruction byte to the last parameter the sender
  inserts an extra ``FD``; the length and the CRC count the stuffed bytes; FAST SYNC READ replies are not
  stuffed (fact sheet section 1.3, rustypot PR #122);
* FAST SYNC READ (0x8A) reply: one packet from the broadcast id 0xFE, then per servo ``[error, id,
  data x n, crc16]``; the last CRC is the packet's CRC over everything before it.

Everything here is pure (bytes in, values out) and safe in the hot loop: a 5-servo cycle costs a few
tens of microseconds. The tests compare every packet built here with the SDK's own bytes.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from typing import NamedTuple

HEADER = b"\xff\xff\xfd\x00"
STUFF_PATTERN = b"\xff\xff\xfd"
STUFFED = b"\xff\xff\xfd\xfd"
BROADCAST_ID = 0xFE
INST_STATUS = 0x55
INST_SYNC_READ = 0x82
INST_SYNC_WRITE = 0x83
INST_FAST_SYNC_READ = 0x8A

HEADER_BYTES = 4
ID_INDEX = 4
LENGTH_INDEX = 5
INSTRUCTION_INDEX = 7
ERROR_INDEX = 8
PARAMS_INDEX = 9
"""Byte offsets in a status packet."""
LENGTH_OVERHEAD = 3
"""What the length field counts besides the parameters of an instruction packet: instruction + CRC."""
STATUS_LENGTH_OVERHEAD = 4
"""Same for a status packet: instruction 0x55 + error + CRC."""
FRAME_BYTES = 7
"""Header, id and length: the bytes a packet has before what its length field counts."""
CRC_BYTES = 2
FAST_SERVO_OVERHEAD = 4
"""Bytes per servo around its data in a FAST SYNC READ reply: error, id, CRC."""
MAX_PACKET_BYTES = 1024
"""Longest packet the parser accepts (a 5-servo hot reply is ~80 bytes); a longer length field is noise."""

_U16 = struct.Struct("<H")


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC = _crc_table()

_CRC_WORD = [((t & 0xFF) << 8) ^ _CRC[lo ^ (t >> 8)] for t in _CRC for lo in range(256)]
"""The CRC advanced by two bytes at once: entry ``crc ^ word`` (word = the next two data bytes read
big-endian) is the register after both, since the 16-bit register is shifted out entirely by them.
65,536 entries built at import (~20 ms); about 5x faster than byte by byte in CPython."""


def crc16(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """The Protocol 2.0 CRC-16 of ``data`` (continuing from ``crc``). A few microseconds per packet."""
    n = len(data)
    if n > 1:
        table = _CRC_WORD
        for word in struct.unpack_from(f">{n >> 1}H", data):
            crc = table[crc ^ word]
    if n & 1:
        crc = ((crc << 8) & 0xFFFF) ^ _CRC[((crc >> 8) ^ data[n - 1]) & 0xFF]
    return crc


def stuff(body: bytes) -> bytes:
    """``body`` (instruction + parameters) with an ``FD`` inserted after every ``FF FF FD``."""
    return body.replace(STUFF_PATTERN, STUFFED) if STUFF_PATTERN in body else body


def unstuff(body: bytes) -> bytes:
    """The inverse of :func:`stuff` (the receiver's side)."""
    return body.replace(STUFFED, STUFF_PATTERN) if STUFFED in body else body


def instruction_packet(packet_id: int, instruction: int, params: bytes) -> bytes:
    """A complete instruction packet, stuffed, with its CRC."""
    body = stuff(bytes((instruction,)) + params)
    head = HEADER + bytes((packet_id,)) + _U16.pack(len(body) + CRC_BYTES)
    packet = head + body
    return packet + _U16.pack(crc16(packet))


def sync_read_packet(ids: Sequence[int], address: int, length: int, fast: bool) -> bytes:
    """SYNC READ (0x82) or FAST SYNC READ (0x8A) of ``length`` bytes at ``address`` from ``ids``."""
    params = _U16.pack(address) + _U16.pack(length) + bytes(ids)
    return instruction_packet(BROADCAST_ID, INST_FAST_SYNC_READ if fast else INST_SYNC_READ, params)


def sync_write_packet(address: int, size: int, values: Sequence[tuple[int, int]]) -> bytes:
    """SYNC WRITE (0x83) of one ``size``-byte little-endian value per ``(id, raw)`` (raw as unsigned)."""
    if size == 4:  # Goal Position: one struct call for all servos
        flat: list[int] = []
        for sid, raw in values:
            flat += (sid, raw & 0xFFFFFFFF)
        params = _U16.pack(address) + _U16.pack(size) + struct.pack("<" + "BI" * len(values), *flat)
        return instruction_packet(BROADCAST_ID, INST_SYNC_WRITE, params)
    parts = [_U16.pack(address), _U16.pack(size)]
    for sid, raw in values:
        parts.append(bytes((sid,)))
        parts.append((raw & ((1 << (8 * size)) - 1)).to_bytes(size, "little"))
    return instruction_packet(BROADCAST_ID, INST_SYNC_WRITE, b"".join(parts))


def fast_reply_bytes(n_servos: int, length: int) -> int:
    """Length of a FAST SYNC READ reply for ``n_servos`` servos of ``length`` data bytes each."""
    return FRAME_BYTES + 1 + n_servos * (length + FAST_SERVO_OVERHEAD)


def status_reply_bytes(length: int) -> int:
    """Length of one unstuffed status packet carrying ``length`` data bytes."""
    return FRAME_BYTES + STATUS_LENGTH_OVERHEAD + length


class Status(NamedTuple):
    """One servo's answer: ``data`` is None when the packet failed its CRC (``error`` is then 0)."""

    servo_id: int
    error: int
    data: bytes | None


class StatusReader:
    """Reassembles status packets from the bytes a port delivers, in whatever chunks they come.

    ``feed(chunk)`` returns the packets completed by it. Garbage before a header is skipped; a packet with
    a bad CRC is returned with ``data=None`` naming the id its header carried (so a SYNC READ can blame
    that servo), then parsing resumes after its header. ``fast_length``: when not None, a packet from the
    broadcast id is parsed as a FAST SYNC READ reply of that many data bytes per servo (one
    :class:`Status` per servo in it; a bad packet CRC gives a single ``Status(0xFE, 0, None)``).
    Never raises on any input (tested with arbitrary bytes).
    """

    def __init__(self, fast_length: int | None = None) -> None:
        self._buf = bytearray()
        self._fast_length = fast_length

    def clear(self) -> None:
        self._buf.clear()

    def feed(self, chunk: bytes) -> list[Status]:
        buf = self._buf
        out: list[Status] = []
        if not buf and len(chunk) >= FRAME_BYTES and chunk.startswith(HEADER):
            # The usual case: the chunk is exactly one whole packet (no copies).
            total = FRAME_BYTES + _U16.unpack_from(chunk, LENGTH_INDEX)[0]
            if total == len(chunk) and total <= MAX_PACKET_BYTES:
                if self._take(chunk, out):
                    return out
                chunk = chunk[HEADER_BYTES:]  # resume after the corrupt packet's header
        buf += chunk
        while True:
            start = buf.find(HEADER)
            if start < 0:
                # Keep a possible partial header at the end.
                keep = 3 if len(buf) >= 3 else len(buf)
                del buf[: len(buf) - keep]
                return out
            if start:
                del buf[:start]
            if len(buf) < FRAME_BYTES:
                return out
            n = _U16.unpack_from(buf, LENGTH_INDEX)[0]
            total = FRAME_BYTES + n
            if n < STATUS_LENGTH_OVERHEAD or total > MAX_PACKET_BYTES:
                del buf[:HEADER_BYTES]  # not a packet: look for the next header
                continue
            if len(buf) < total:
                return out
            if self._take(bytes(buf[:total]), out):
                del buf[:total]
            else:
                del buf[:HEADER_BYTES]  # resume after the corrupt packet's header

    def _take(self, packet: bytes, out: list[Status]) -> bool:
        """Parse one framed ``packet`` into ``out``; False when its CRC failed (a ``data=None`` status
        naming its id was added, and the caller resumes after its header)."""
        total = len(packet)
        sid = packet[ID_INDEX]
        if crc16(memoryview(packet)[:-CRC_BYTES]) != _U16.unpack_from(packet, total - CRC_BYTES)[0]:
            out.append(Status(sid, 0, None))
            return False
        if total < PARAMS_INDEX + CRC_BYTES or packet[INSTRUCTION_INDEX] != INST_STATUS:
            return True  # an instruction packet echoed on a half-duplex line: not ours
        if sid == BROADCAST_ID and self._fast_length is not None:
            out.extend(_fast_statuses(packet, self._fast_length))
        else:
            out.append(Status(sid, packet[ERROR_INDEX], unstuff(packet[PARAMS_INDEX:-CRC_BYTES])))
        return True


_FAST_LAYOUTS: dict[tuple[int, int], struct.Struct] = {}


def _fast_layout(count: int, length: int) -> struct.Struct:
    """``[error, id, data x length, crc16]`` x ``count``, as one struct (memoised)."""
    key = (count, length)
    layout = _FAST_LAYOUTS.get(key)
    if layout is None:
        layout = _FAST_LAYOUTS[key] = struct.Struct("<" + f"BB{length}sH" * count)
    return layout


def _fast_statuses(packet: bytes, length: int) -> list[Status]:
    """The per-servo blocks of a FAST SYNC READ reply whose packet CRC was already checked (the last
    block's CRC is the packet's)."""
    step = length + FAST_SERVO_OVERHEAD
    size = len(packet) - ERROR_INDEX
    count = size // step
    if count == 0 or count * step != size:
        return [Status(BROADCAST_ID, 0, None)]
    v = _fast_layout(count, length).unpack_from(packet, ERROR_INDEX)
    return [Status(v[k + 1], v[k], v[k + 2]) for k in range(0, 4 * count, 4)]
