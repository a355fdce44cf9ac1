"""Bit I/O for the .fba bitstream: start codes, byte alignment and start-code emulation prevention.

Writer: after 22 consecutive zero bits (counted over everything written, start codes included) the
writer inserts a '1' so the payload never holds 23 zeros, the prefix of a start code. Start codes
(0x000001XX) are byte-aligned: before one the writer stuffs '1' bits to the byte boundary (project
choice: '1's, so stuffing can never be read as a P frame, whose first bit is 0).

Reader: `segments` finds the byte-aligned start codes and returns each payload with its
emulation-prevention bits removed (the codec's compiled readers parse the payloads).

Bits live in uint8 arrays of 0/1 (one bit a byte). The compiled writer (`put_bit`, `put_bits`,
`put_start_code`, below) works on a buffer `buf` and a state `st` = [bits written, trailing zeros]; the
codec's compiled loops call it directly, `BitWriter` wraps it for Python callers.
"""
from __future__ import annotations

import numba
import numpy as np

from .errors import FapError

OBJECT_START = 0x1BA
PLANE_START = 0x1BB
SEQUENCE_END = 0x1B1
ZERO_RUN = 22


# ------------------------------------------------------- compiled bit writer
@numba.njit(cache=True, nogil=True)
def put_bit(buf, st, b):
    """Append bit b (0/1) to buf at st[0], inserting a '1' after 22 zeros (st[1] counts them)."""
    n = st[0]
    buf[n] = b
    n += 1
    if b:
        st[1] = 0
    else:
        z = st[1] + 1
        if z == ZERO_RUN:
            buf[n] = 1
            n += 1
            z = 0
        st[1] = z
    st[0] = n


@numba.njit(cache=True, nogil=True)
def put_bits(buf, st, value, n):
    """Append `value` as an n-bit unsigned field (protected)."""
    for i in range(n - 1, -1, -1):
        put_bit(buf, st, (value >> i) & 1)


@numba.njit(cache=True, nogil=True)
def put_start_code(buf, st, code):
    """Stuff '1's to the byte boundary, then the 32-bit start code 0x000001XX (not protected)."""
    while st[0] % 8:
        put_bit(buf, st, 1)
    n = st[0]
    for i in range(31, -1, -1):
        buf[n] = (code >> i) & 1
        n += 1
    st[0] = n
    z = 0
    while z < 32 and not (code >> z) & 1:
        z += 1
    st[1] = z


@numba.njit(cache=True, nogil=True)
def put_array(buf, st, bits):
    for b in bits:
        put_bit(buf, st, b)



class BitError(FapError):
    """Bits missing or inconsistent inside one segment (the decoder resynchronises on it)."""


def pack(bits: np.ndarray) -> bytes:
    """Bytes of a 0/1 array, the last byte completed with '1's."""
    pad = -len(bits) % 8
    if pad:
        bits = np.concatenate([bits, np.ones(pad, np.uint8)])
    return np.packbits(bits).tobytes()


class BitWriter:
    """Python front of the compiled writer (fields, '0'/'1' strings, start codes)."""

    def __init__(self, capacity: int = 1 << 12):
        self._buf = np.zeros(capacity, np.uint8)
        self._st = np.zeros(2, np.int64)

    @property
    def n_bits(self) -> int:
        return int(self._st[0])

    def _room(self, n: int) -> None:
        need = int(self._st[0]) + n + n // ZERO_RUN + 48
        if need > len(self._buf):
            self._buf = np.concatenate([self._buf, np.zeros(max(need, 2 * len(self._buf)), np.uint8)])

    def write_bits(self, bits: str) -> None:
        """Append a '0'/'1' string, inserting emulation-prevention '1's."""
        self._room(len(bits))
        put_array(self._buf, self._st, np.frombuffer(bits.encode(), np.uint8) - 48)

    def write(self, value: int, n: int) -> None:
        """Append `value` as an n-bit unsigned field."""
        self._room(n)
        put_bits(self._buf, self._st, value, n)

    def start_code(self, code: int) -> None:
        self._room(40)
        put_start_code(self._buf, self._st, code)

    def bits(self) -> np.ndarray:
        return self._buf[:self.n_bits]

    def to_bytes(self) -> bytes:
        return pack(self.bits())


@numba.njit(cache=True, nogil=True)
def unprotect(raw, zeros):
    """(payload bits, damaged) of raw segment bits: each '1' after 22 zeros is removed (`zeros`:
    trailing zero bits of the start code before it, counted into the first run). Where 22 zeros
    are followed by a 0 the payload stops and damaged is True."""
    out = np.empty(len(raw), np.uint8)
    n = 0
    z = zeros
    for i in range(len(raw)):
        b = raw[i]
        if z == ZERO_RUN:
            if b == 0:
                return out[:n], True
            z = 0
            continue
        out[n] = b
        n += 1
        z = 0 if b else z + 1
    return out[:n], False


def segments(data: bytes) -> list[tuple[int | None, int, np.ndarray, bool]]:
    """[(start code, byte offset of the code, payload bits (uint8 0/1), damaged)] of a stream.

    Bytes before the first start code come first with code None; a start code cut by the end of
    the data has code −1 and no payload. `damaged`: 22 zeros followed by a 0 inside the payload
    (the payload is kept up to there).
    """
    out = []
    arr = np.frombuffer(data, np.uint8)
    pos = data.find(b"\x00\x00\x01")
    if pos != 0:
        end = pos if pos >= 0 else len(data)
        out.append((None, 0) + unprotect(np.unpackbits(arr[:end]), 0))
    while pos >= 0:
        if pos + 4 > len(data):
            out.append((-1, pos, np.zeros(0, np.uint8), False))
            break
        last = data[pos + 3]
        nxt = data.find(b"\x00\x00\x01", pos + 4)
        body = arr[pos + 4:nxt if nxt >= 0 else len(data)]
        tz = (last & -last).bit_length() - 1 if last else 8
        out.append((0x100 | last, pos) + unprotect(np.unpackbits(body), tz))
        pos = nxt
    return out


def to_str(bits: np.ndarray) -> str:
    return (bits + 48).tobytes().decode("ascii")


def split_segments(data: bytes) -> list[tuple[int, int, str]]:
    """`segments` with the payloads as '0'/'1' strings, a damaged one ending in "!"."""
    return [(c, off, to_str(b) + ("!" if dmg else "")) for c, off, b, dmg in segments(data)]
