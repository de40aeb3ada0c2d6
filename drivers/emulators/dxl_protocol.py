"""Dynamixel Protocol 2.0 framing for the servo emulator: CRC-16, byte stuffing, packets, a stream parser.

Facts (in our words, from ``/work/shared/protocols/dynamixel.md`` section 4, which cites the ROBOTIS
e-Manual "Protocol 2.0" [P2] and dynamixel-sdk 4.1.0 [SDK]):

* Packet: ``FF FF FD 00 | ID | LEN_L LEN_H | INST | params... | CRC_L CRC_H``; LEN counts the bytes after
  itself (instruction, parameters as stuffed, CRC). A status packet has INST 0x55 and the error byte as its
  first parameter. Multi-byte values are little-endian.
* CRC-16: polynomial 0x8005, initial value 0, not reflected, over every byte from the first FF to the byte
  before the CRC, sent low byte first (check value: a ping of id 1 is ``FF FF FD 00 01 03 00 01 19 4E``).
* Byte stuffing: wherever ``FF FF FD`` occurs from the instruction byte to the last parameter the sender
  inserts an extra ``FD``; LEN and CRC cover the stuffed bytes; the receiver checks the CRC, then removes
  the extra ``FD``. Fast Sync/Bulk Read replies are not stuffed [RP #122].

Everything here is pure (no I/O, no clock): the emulator passes the time into :class:`PacketParser`.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

from drivers.dynamixel import wire

HEADER = b"\xff\xff\xfd\x00"
"""The four bytes opening every Protocol 2.0 packet (three header bytes and the reserved 0x00)."""

BROADCAST_ID = 0xFE
"""Packet id every servo receives; no status comes back for READ/WRITE-type instructions [P2]."""

MAX_ID = 0xFC
"""Highest servo id (252) [P2]; 0xFD and 0xFF are not used as ids."""

STATUS = 0x55
"""Instruction byte of a status packet [P2]."""

ALERT_BIT = 0x80
"""Status error byte bit 7: the servo has a hardware error (read Hardware Error Status) [P2]."""

PREFIX_LENGTH = 7
"""Bytes before the instruction: header (3), reserved (1), id (1), length (2)."""

MIN_LENGTH = 3
"""Smallest legal LEN: instruction byte and CRC, no parameters."""

MAX_PACKET_BYTES = 1024
"""Longest packet the emulator accepts, whole frame: dynamixel-sdk 4.1.0 never sends more
(``TXPACKET_MAX_LEN = 1024`` in protocol2_packet_handler.py), so a longer LEN is line noise."""


class Instruction(IntEnum):
    """Instruction bytes of Protocol 2.0 [P2]."""

    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    REG_WRITE = 0x04
    ACTION = 0x05
    FACTORY_RESET = 0x06
    REBOOT = 0x08
    CLEAR = 0x10
    STATUS = 0x55
    SYNC_READ = 0x82
    SYNC_WRITE = 0x83
    FAST_SYNC_READ = 0x8A
    BULK_READ = 0x92
    BULK_WRITE = 0x93
    FAST_BULK_READ = 0x9A


class ErrorNumber(IntEnum):
    """Bits 0-6 of the status error byte [P2, SDK robotis_def/protocol2_packet_handler]."""

    NONE = 0
    RESULT_FAIL = 1
    INSTRUCTION = 2
    CRC = 3
    DATA_RANGE = 4
    DATA_LENGTH = 5
    DATA_LIMIT = 6
    ACCESS = 7


crc16 = wire.crc16
"""CRC-16 of Protocol 2.0 (the driver's, drivers.dynamixel.wire: it is checked there against the SDK's own
packets, and the SDK's CRC checks every reply of this emulator in the driver's tests)."""


def stuff(body: bytes | bytearray) -> bytes:
    """Insert the stuffing ``FD`` after every ``FF FF FD`` of ``body`` (instruction byte .. last parameter).

    The window is the body only: the bytes before the instruction (length) can never read ``FF FF``.
    """
    if b"\xff\xff\xfd" not in body:
        return bytes(body)
    out = bytearray()
    a = b = -1  # the two bytes before the current one, in the unstuffed body
    for c in body:
        out.append(c)
        if a == 0xFF and b == 0xFF and c == 0xFD:
            out.append(0xFD)
        a, b = b, c
    return bytes(out)


def unstuff(body: bytes | bytearray) -> bytes | None:
    """Remove the stuffing ``FD`` after every ``FF FF FD`` of ``body``; the exact inverse of :func:`stuff`.

    Returns None when ``body`` is not a stuffed stream (an ``FF FF FD`` not followed by ``FD``).
    """
    if b"\xff\xff\xfd" not in body:
        return bytes(body)
    out = bytearray()
    a = b = -1  # the last two bytes written to ``out``
    skip = False
    for c in body:
        if skip:
            if c != 0xFD:
                return None
            skip = False
            continue
        out.append(c)
        if a == 0xFF and b == 0xFF and c == 0xFD:
            skip = True
        a, b = b, c
    if skip:
        return None
    return bytes(out)


def frame(packet_id: int, body: bytes | bytearray, *, stuffed: bool = True) -> bytes:
    """A whole packet around ``body`` (instruction byte and parameters): header, id, LEN, body, CRC.

    ``stuffed=False`` for Fast Sync/Bulk Read replies, which are sent as they are [RP #122].
    """
    payload = stuff(body) if stuffed else bytes(body)
    n = len(payload) + 2
    packet = HEADER + bytes((packet_id & 0xFF, n & 0xFF, (n >> 8) & 0xFF)) + payload
    crc = crc16(packet)
    return packet + bytes((crc & 0xFF, crc >> 8))


def encode_instruction(packet_id: int, instruction: int, params: bytes | bytearray = b"") -> bytes:
    """An instruction packet (stuffed, with its CRC), as a master sends it."""
    return frame(packet_id, bytes((instruction,)) + bytes(params))


def encode_status(packet_id: int, error: int, params: bytes | bytearray = b"") -> bytes:
    """A status packet (stuffed, with its CRC): instruction 0x55, the error byte, then ``params``."""
    return frame(packet_id, bytes((STATUS, error & 0xFF)) + bytes(params))


@dataclass(frozen=True, slots=True)
class Packet:
    """One received packet: ``id``, ``instruction`` byte and the unstuffed ``params``.

    For a status packet ``params[0]`` is the error byte.
    """

    id: int
    instruction: int
    params: bytes


@dataclass(slots=True)
class ParserStats:
    """What :class:`PacketParser` threw away (monotonic counts since it was made)."""

    packets: int = 0
    garbage_bytes: int = 0
    """Bytes skipped while looking for a header (line noise, partial packets)."""
    crc_errors: int = 0
    """Complete frames whose CRC did not match (dropped, no reply: as real servos)."""
    malformed: int = 0
    """Frames with an impossible LEN or a broken stuffing sequence."""
    abandoned: int = 0
    """Partial frames dropped because no byte arrived for ``partial_timeout_s``."""


class PacketParser:
    """Turns a byte stream into packets: skips garbage until the next header, checks the CRC, unstuffs.

    Feed it whatever arrived (any split: one byte at a time or many packets at once) with the time it
    arrived; it returns the packets completed by these bytes, in order. A bad CRC drops that frame and
    the search resumes one byte after its header, so a good packet that follows noise is still found. A
    partial frame waits for the rest; it is dropped when a later header in the buffer already forms a
    complete packet with a good CRC (the partial frame was noise that looked like a header), or when no
    byte arrived for ``partial_timeout_s`` (a master never pauses inside a packet: the SDK writes each
    packet with one ``write``). ``unstuff_params=False`` parses Fast Sync/Bulk Read replies (tests).

    Not thread-safe; hot-loop safe (work is linear in the bytes fed).
    """

    def __init__(self, partial_timeout_s: float, *, unstuff_params: bool = True) -> None:
        self._buf = bytearray()
        self._timeout_s = partial_timeout_s
        self._last_rx_s: float | None = None
        self._unstuff = unstuff_params
        self.stats = ParserStats()

    @property
    def pending_bytes(self) -> int:
        """Bytes held waiting for the rest of a packet."""
        return len(self._buf)

    def feed(self, data: bytes | bytearray, now_s: float) -> list[Packet]:
        """Append ``data`` (arrived at ``now_s`` [s]) and return every packet it completed."""
        buf = self._buf
        if buf and self._last_rx_s is not None and now_s - self._last_rx_s > self._timeout_s:
            self.stats.abandoned += 1
            self.stats.garbage_bytes += len(buf)
            buf.clear()
        self._last_rx_s = now_s
        buf += data
        out: list[Packet] = []
        stats = self.stats
        while buf:
            i = buf.find(HEADER)
            if i < 0:
                # Keep a tail that may be the start of a header split across reads.
                keep = (
                    3 if buf.endswith(HEADER[:3]) else 2 if buf.endswith(HEADER[:2]) else int(buf[-1] == 0xFF)
                )
                stats.garbage_bytes += len(buf) - keep
                del buf[: len(buf) - keep]
                break
            if i > 0:
                stats.garbage_bytes += i
                del buf[:i]
            if len(buf) < PREFIX_LENGTH:
                break
            length = buf[5] | (buf[6] << 8)
            if length < MIN_LENGTH or length + PREFIX_LENGTH > MAX_PACKET_BYTES:
                stats.malformed += 1
                stats.garbage_bytes += 1
                del buf[:1]
                continue
            end = PREFIX_LENGTH + length
            if len(buf) < end:
                skip = self._later_complete_packet(buf)
                if skip is None:
                    break  # wait for the rest
                stats.garbage_bytes += skip
                del buf[:skip]
                continue
            crc = buf[end - 2] | (buf[end - 1] << 8)
            if crc16(memoryview(buf)[: end - 2]) != crc:
                stats.crc_errors += 1
                stats.garbage_bytes += 1
                del buf[:1]
                continue
            body = bytes(buf[PREFIX_LENGTH : end - 2])
            packet_id = buf[4]
            del buf[:end]
            plain = unstuff(body) if self._unstuff else body
            if plain is None or not plain:
                stats.malformed += 1
                continue
            stats.packets += 1
            out.append(Packet(packet_id, plain[0], plain[1:]))
        return out

    @staticmethod
    def _later_complete_packet(buf: bytearray) -> int | None:
        """Offset of a later header in ``buf`` that starts a complete frame with a good CRC, else None."""
        start = 1
        n = len(buf)
        while True:
            j = buf.find(HEADER, start)
            if j < 0 or j + PREFIX_LENGTH > n:
                return None
            length = buf[j + 5] | (buf[j + 6] << 8)
            end = j + PREFIX_LENGTH + length
            if length >= MIN_LENGTH and end <= n:
                crc = buf[end - 2] | (buf[end - 1] << 8)
                if crc16(memoryview(buf)[j : end - 2]) == crc:
                    return j
            start = j + 1
