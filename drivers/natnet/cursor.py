"""Bounds-checked reading of a NatNet packet: the ``struct`` layouts of its fixed records and
:class:`_Cursor`, which raises :class:`~drivers.natnet.records.ParseError` naming the field and offset
where the bytes ran out or stopped making sense. Pure.
"""

from __future__ import annotations

import math
import struct
from functools import lru_cache

from drivers.natnet.records import ParseError

# ---- the cursor ----------------------------------------------------------------------------------
_I32 = struct.Struct("<i")
_U16 = struct.Struct("<H")
_QU64 = struct.Struct("<Q")
_RB = struct.Struct("<i3f4ffH")  # 38 bytes
_MARKER = struct.Struct("<i3ffHf")  # 26 bytes: labeled markers and asset markers
_TRAILER = struct.Struct("<IIdQQQ")  # timecode, subframe, timestamp, 3 high-resolution stamps: 40 bytes
_PRECISION = struct.Struct("<II")
_END = struct.Struct("<Hi")  # frame params, end-of-data tag
_RB_DESC_HEAD = struct.Struct("<ii3f")
_SERVER_TAIL = struct.Struct("<4B4BQHB4B")
_ECHO_RESPONSE = struct.Struct("<QQ")

_TRAILER_TAIL_BYTES = _END.size
_TRAILER_TAIL_WITH_PRECISION_BYTES = _PRECISION.size + _END.size


@lru_cache(maxsize=512)
def _floats(n: int) -> struct.Struct:
    return struct.Struct(f"<{n}f")


@lru_cache(maxsize=512)
def _ints(n: int) -> struct.Struct:
    return struct.Struct(f"<{n}i")


def _finite(values: tuple[float, ...] | tuple[int | float, ...]) -> bool:
    # NaN or +-inf anywhere makes the sum non-finite. The values come from float32/int32 fields, so a
    # finite sum cannot overflow float64 (65536 bytes hold fewer than 2**14 values of at most 3.4e38).
    return math.isfinite(sum(values))


class _Cursor:
    """Reads a bytes object from ``off`` to ``end`` and raises ParseError on anything out of bounds."""

    __slots__ = ("buf", "end", "off")

    def __init__(self, buf: bytes, off: int, end: int) -> None:
        self.buf = buf
        self.off = off
        self.end = end

    def need(self, n: int, field: str) -> None:
        if self.off + n > self.end:
            raise ParseError(field, self.off, f"truncated: needs {n} bytes, {self.end - self.off} left")

    def unpack(self, layout: struct.Struct, field: str) -> tuple[int | float, ...]:
        off = self.off
        if off + layout.size > self.end:
            raise ParseError(field, off, f"truncated: needs {layout.size} bytes, {self.end - off} left")
        self.off = off + layout.size
        return layout.unpack_from(self.buf, off)

    def i32(self, field: str) -> int:
        off = self.off
        if off + 4 > self.end:
            raise ParseError(field, off, f"truncated: needs 4 bytes, {self.end - off} left")
        self.off = off + 4
        value: int = _I32.unpack_from(self.buf, off)[0]
        return value

    def count(self, field: str, min_item_bytes: int) -> int:
        """An int32 count of items, each at least ``min_item_bytes`` long, that must fit in what is left."""
        start = self.off
        n = self.i32(field + ".count")
        left = self.end - self.off
        if n < 0 or n * min_item_bytes > left:
            raise ParseError(field + ".count", start, f"{n} items cannot fit in the {left} bytes left")
        return n

    def floats(self, n: int, field: str) -> tuple[float, ...]:
        values = self.unpack(_floats(n), field) if n else ()
        if not _finite(values):
            raise ParseError(field, self.off - 4 * n, "non-finite value")
        return values

    def string(self, field: str) -> str:
        off = self.off
        nul = self.buf.find(b"\0", off, self.end)
        if nul < 0:
            raise ParseError(field, off, "string without a NUL terminator before the end")
        try:
            text = self.buf[off:nul].decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ParseError(field, off, f"not UTF-8 ({exc.reason})") from None
        self.off = nul + 1
        return text

    def section(self, field: str, sized: bool) -> int:
        """In 4.1+ the int32 byte size after a count: returns where the section must end (else -1)."""
        if not sized:
            return -1
        start = self.off
        size = self.i32(field + ".size")
        if size < 0 or size > self.end - self.off:
            raise ParseError(field + ".size", start, f"{size} bytes, {self.end - self.off} left")
        return self.off + size

    def close_section(self, field: str, section_end: int, size_offset: int) -> None:
        if section_end >= 0 and self.off != section_end:
            used = self.off - (size_offset + 4)
            said = section_end - (size_offset + 4)
            raise ParseError(field + ".size", size_offset, f"says {said} bytes, the section used {used}")


def _as_bytes(data: bytes | bytearray | memoryview) -> bytes:
    return data if isinstance(data, bytes) else bytes(data)
