"""Bit I/O for the .fba bitstream: start codes, byte alignment and start-code emulation prevention.

Writer: bits are kept as a '0'/'1' string; after 22 consecutive zero bits (counted over everything
written, start codes included) the writer inserts a '1' so the payload never holds 23 zeros, the
prefix of a start code. Start codes (0x000001XX) are byte-aligned: before one the writer stuffs
'1' bits to the byte boundary (project choice: '1's, so stuffing can never be read as a P frame,
whose first bit is 0).

Reader: `split_segments` finds the byte-aligned start codes and returns each payload with its
emulation-prevention bits removed; a `BitReader` reads fields from one payload.
"""
from __future__ import annotations

from .errors import FapError

OBJECT_START = 0x1BA
PLANE_START = 0x1BB
SEQUENCE_END = 0x1B1
ZERO_RUN = 22
_RUN = "0" * ZERO_RUN


class BitError(FapError):
    """Bits missing or inconsistent inside one segment (the decoder resynchronises on it)."""


class BitWriter:
    def __init__(self):
        self._chunks: list[str] = []
        self._n = 0
        self._zeros = 0  # zero bits at the end of what was written

    @property
    def n_bits(self) -> int:
        return self._n

    def write_bits(self, bits: str) -> None:
        """Append a '0'/'1' string, inserting emulation-prevention '1's."""
        z = self._zeros
        if z + len(bits) >= ZERO_RUN and "0" * ZERO_RUN in ("0" * z + bits):
            bits = self._protect(bits)
        self._chunks.append(bits)
        self._n += len(bits)
        tail = len(bits) - len(bits.rstrip("0"))
        self._zeros = z + tail if tail == len(bits) else tail

    def _protect(self, bits: str) -> str:
        out, z = [], self._zeros
        for b in bits:
            out.append(b)
            z = z + 1 if b == "0" else 0
            if z == ZERO_RUN:
                out.append("1")
                z = 0
        return "".join(out)

    def write(self, value: int, n: int) -> None:
        """Append `value` as an n-bit unsigned field."""
        if n:
            self.write_bits(format(value, f"0{n}b"))

    def start_code(self, code: int) -> None:
        """Stuff '1's to the byte boundary, then the 32-bit start code 0x000001XX (not protected)."""
        pad = -self._n % 8
        if pad:
            self.write_bits("1" * pad)
            pad = -self._n % 8  # an inserted '1' may have moved the boundary
            if pad:
                self.write_bits("1" * pad)
        bits = format(code, "032b")
        self._chunks.append(bits)
        self._n += 32
        self._zeros = len(bits) - len(bits.rstrip("0"))

    def to_bytes(self) -> bytes:
        bits = "".join(self._chunks)
        bits += "1" * (-len(bits) % 8)
        return int(bits, 2).to_bytes(len(bits) // 8, "big") if bits else b""


def split_segments(data: bytes) -> list[tuple[int, int, str]]:
    """[(start code, byte offset of the code, payload bits without emulation bits)] of a stream.

    Bytes before the first start code are returned with code None. A payload in which 22 zeros
    are followed by a 0 keeps its bits up to there and gets the flag bit string suffix "!" (the
    reader treats it as damage at that point).
    """
    out = []
    pos = data.find(b"\x00\x00\x01")
    if pos != 0:
        out.append((None, 0, _unprotect(data[:pos if pos >= 0 else len(data)], 0)))
    while pos >= 0:
        if pos + 4 > len(data):
            out.append((-1, pos, ""))
            break
        code = 0x100 | data[pos + 3]
        nxt = data.find(b"\x00\x00\x01", pos + 4)
        body = data[pos + 4:nxt if nxt >= 0 else len(data)]
        tz = (data[pos + 3] & -data[pos + 3]).bit_length() - 1 if data[pos + 3] else 8
        out.append((code, pos, _unprotect(body, tz)))
        pos = nxt
    return out


def _unprotect(body: bytes, zeros: int) -> str:
    if not body:
        return ""
    bits = "0" * zeros + format(int.from_bytes(body, "big"), f"0{8 * len(body)}b")
    out, start = [], 0
    while True:
        p = bits.find(_RUN, start)
        if p < 0:
            out.append(bits[start:])
            break
        q = p + ZERO_RUN
        out.append(bits[start:q])
        if q < len(bits) and bits[q] != "1":
            out.append("!")
            break
        start = q + 1
    return "".join(out)[zeros:]


class BitReader:
    """Reads fields from one segment's payload bits; BitError past the end or at a damaged spot."""

    def __init__(self, bits: str):
        self.damaged = bits.endswith("!")
        self.bits = bits.rstrip("!")
        self.pos = 0

    @property
    def left(self) -> int:
        return len(self.bits) - self.pos

    def read(self, n: int) -> int:
        if not n:
            return 0
        end = self.pos + n
        if end > len(self.bits):
            raise BitError("unexpected end of data" if not self.damaged else
                           "start-code emulation (23 zero bits) inside a segment")
        v = int(self.bits[self.pos:end], 2)
        self.pos = end
        return v

    def only_stuffing_left(self) -> bool:
        """True when what is left is the '1' stuffing before the next start code (< 8 bits)."""
        rest = self.bits[self.pos:]
        return len(rest) < 8 and rest == "1" * len(rest) and not self.damaged
