"""The compiled inner loops of the .fba codec (numba, cache=True).

- (the bit writer with start-code emulation prevention, `put_bit`, `put_bits`, `put_start_code`,
  lives in bitstream.py; its kernels are compiled into these loops);
- the arithmetic coder of one plane (`encode_plane`, `decode_plane`): the coder of _arith.py
  (the readable reference), item j coded with adaptive model j of a `Models` set (arrays; each
  model's cumulative counts in a Fenwick tree: prefix sums and the decoder's symbol search in
  O(log n)) or with a static model; coder and writer state in local variables (array arguments
  cost reference counting per call, so nothing is called per bit or per symbol);
- a segment's writer (`write_segment`), the I-header reader (`read_i_header`) and the plane
  reader (`read_planes`) of codec.py.

Every compiled function that calls another compiled function lives in this file: numba's cache
notices changes to a function's own file only, and a call chain across files can run stale code.
"""
from __future__ import annotations

import numba
import numpy as np

from ._arith import HALF, MAX_TOTAL, OVERREAD, PREREAD, Q1, Q3, TOP
from .bitstream import PLANE_START, ZERO_RUN, put_array, put_bit, put_bits, put_start_code  # noqa: F401 - used by codec

# ----------------------------------------------------------------- reader
# ----------------------------------------------------------------- arithmetic coder
class Models:
    """M adaptive models (one per item) of size[m] symbols: freq (M, W) frequencies, tree
    (M, W + 1) their Fenwick sums, tot (M,) totals."""

    def __init__(self, sizes: np.ndarray):
        self.size = np.ascontiguousarray(sizes, np.int64).reshape(-1)
        w = int(self.size.max()) if len(self.size) else 1
        self.freq = np.ones((len(self.size), w), np.int64)
        self.tree = np.zeros((len(self.size), w + 1), np.int64)
        self.tot = np.zeros(len(self.size), np.int64)

    def arrays(self):
        return self.freq, self.tree, self.tot, self.size


@numba.njit(cache=True, nogil=True)
def reset(freq, tree, tot, size):
    """Every model restarts: every frequency 1."""
    for m in range(len(size)):
        n = size[m]
        for i in range(n):
            freq[m, i] = 1
        for i in range(1, n + 1):
            tree[m, i] = i & -i
        tot[m] = n


@numba.njit(cache=True, nogil=True)
def _halve(freq, tree, tot, size, m):
    """f ← (f + 1) // 2 for model m, its Fenwick sums rebuilt."""
    n = size[m]
    t = 0
    for i in range(n):
        f = (freq[m, i] + 1) // 2
        freq[m, i] = f
        tree[m, i + 1] = f
        t += f
    for i in range(1, n + 1):
        j = i + (i & -i)
        if j <= n:
            tree[m, j] += tree[m, i]
    tot[m] = t


@numba.njit(cache=True, nogil=True)
def _interval(freq, tree, t, j, s):
    """(c_lo, c_hi) of symbol s in adaptive model j (total t): the counts above it, from the top
    (the coder's order), by the Fenwick prefix sum of the symbols below it."""
    pre = 0
    i = s
    while i > 0:
        pre += tree[j, i]
        i -= i & -i
    return t - pre - freq[j, s], t - pre


@numba.njit(cache=True, nogil=True)
def _count(freq, tree, tot, size, j, s):
    """Symbol s seen once more in model j (its Fenwick sums too), the model halved at MAX_TOTAL."""
    freq[j, s] += 1
    i = s + 1
    while i <= size[j]:
        tree[j, i] += 1
        i += i & -i
    tot[j] += 1
    if tot[j] >= MAX_TOTAL:
        _halve(freq, tree, tot, size, j)


@numba.njit(cache=True, nogil=True)
def encode_plane(buf, st, syms, n_sym, k_low, adaptive, blocks, freq, tree, tot, size):
    """Code one plane: item j's symbol syms[j] (< n_sym[j]) as its high part syms[j] >> k_low[j]
    (adaptive model j if `adaptive`, else a static uniform model: a fresh model's first symbol)
    and k_low[j] static low bits; each block (items up to blocks[b]) starts a coder and ends
    with a flush. Bits go to buf at st[0] with emulation prevention (st[1]: zeros before)."""
    n, z = st[0], st[1]
    j = 0
    for e in blocks:
        low, high, pend = 0, TOP, 0
        while j < e:
            k = k_low[j]
            for part in range(2):
                if part == 1 and k == 0:
                    break
                if part == 0:
                    s = syms[j] >> k
                    if adaptive:
                        t = tot[j]
                        c_lo, c_hi = _interval(freq, tree, t, j, s)
                    else:
                        t = (n_sym[j] + (1 << k) - 1) >> k
                        c_hi = t - s
                        c_lo = c_hi - 1
                else:
                    t = 1 << k
                    s = syms[j] & (t - 1)
                    c_hi = t - s
                    c_lo = c_hi - 1
                rng = high - low + 1
                high = low - 1 + rng * c_hi // t
                low = low + rng * c_lo // t
                while True:
                    if high < HALF:
                        b = 0
                    elif low >= HALF:
                        b = 1
                        low -= HALF
                        high -= HALF
                    elif low >= Q1 and high < Q3:
                        pend += 1
                        low = 2 * (low - Q1)
                        high = 2 * (high - Q1) + 1
                        continue
                    else:
                        break
                    for r in range(pend + 1):            # the bit, then the pending opposites
                        bit = b if r == 0 else 1 - b
                        buf[n] = bit
                        n += 1
                        z = 0 if bit else z + 1
                        if z == ZERO_RUN:
                            buf[n] = 1
                            n += 1
                            z = 0
                    pend = 0
                    low += low
                    high += high + 1
                if part == 0 and adaptive:               # count s in model j
                    _count(freq, tree, tot, size, j, s)
            j += 1
        pend += 1                                        # flush
        b = 0 if low < Q1 else 1
        for r in range(pend + 1):
            bit = b if r == 0 else 1 - b
            buf[n] = bit
            n += 1
            z = 0 if bit else z + 1
            if z == ZERO_RUN:
                buf[n] = 1
                n += 1
                z = 0
    st[0], st[1] = n, z


#: decode_plane status: the symbols decoded / the data is not a valid code / a symbol outside
#: its alphabet / the data ends inside a block.
DECODED, INVALID, OUTSIDE, ENDED = 0, 1, 2, 3


@numba.njit(cache=True, nogil=True)
def decode_plane(bits, pos, out, n_sym, k_low, adaptive, blocks, freq, tree, tot, size):
    """Decode one plane coded by `encode_plane` from bits[pos:] into out (items' symbols).
    Bits past the end read as 0 (an invalid symbol read there is reported as ENDED). Returns
    (status, position after the plane)."""
    nb = len(bits)
    j = 0
    for e in blocks:
        code = 0
        for i in range(PREREAD):
            code = 2 * code + (bits[pos + i] if pos + i < nb else 0)
        pos += PREREAD
        low, high = 0, TOP
        while j < e:
            k = k_low[j]
            val = 0
            for part in range(2):
                if part == 1 and k == 0:
                    break
                rng = high - low + 1
                if part == 0 and adaptive:
                    t = tot[j]
                    u = t - 1 - ((code - low + 1) * t - 1) // rng
                    if u < 0 or u >= t:
                        return (ENDED if pos > nb else INVALID), pos
                    m = size[j]
                    s = 0
                    step = 1
                    while step * 2 <= m:
                        step *= 2
                    while step:                          # largest s with prefix(s) <= u
                        if s + step <= m and tree[j, s + step] <= u:
                            s += step
                            u -= tree[j, s]
                        step //= 2
                    c_lo, c_hi = _interval(freq, tree, t, j, s)
                else:
                    t = (n_sym[j] + (1 << k) - 1) >> k if part == 0 else 1 << k
                    s = t - 1 - ((code - low + 1) * t - 1) // rng
                    if s < 0 or s >= t:
                        return (ENDED if pos > nb else INVALID), pos
                    c_hi = t - s
                    c_lo = c_hi - 1
                high = low - 1 + rng * c_hi // t
                low = low + rng * c_lo // t
                while True:
                    if high < HALF:
                        pass
                    elif low >= HALF:
                        low -= HALF
                        high -= HALF
                        code -= HALF
                    elif low >= Q1 and high < Q3:
                        low -= Q1
                        high -= Q1
                        code -= Q1
                    else:
                        break
                    low += low
                    high += high + 1
                    code += code + (bits[pos] if pos < nb else 0)
                    pos += 1
                if part == 0 and adaptive:
                    _count(freq, tree, tot, size, j, s)
                val = s if part == 0 else (val << k) | s
            if val >= n_sym[j]:
                return (ENDED if pos > nb else OUTSIDE), pos
            out[j] = val
            j += 1
        pos -= OVERREAD
        if pos > nb:
            return ENDED, pos
    return DECODED, pos

# ----------------------------------------------------------------- segments
@numba.njit(cache=True, nogil=True)
def _put_skip(buf, st, skip):
    if skip <= 0:
        put_bit(buf, st, 0)
        return
    put_bit(buf, st, 1)
    while skip >= 15:
        put_bits(buf, st, 15, 4)
        skip -= 15
    put_bits(buf, st, skip, 4)


@numba.njit(cache=True, nogil=True)
def write_segment(buf, st, fr, sec, off, t, skip, q, mask_bits, gender, ranges, new, markers,
                   sym_i, n_i, k_i, sym_p, n_p, k_p, blocks, skips, freq, tree, tot, size,
                   frame_bits):
    """Write one segment: the plane start code, the I plane (header, then its blocks coded with
    fresh models: static uniform ones), the P planes (adaptive models, one per item).

    t: the I plane's time in seconds; ranges (4, K), new (4,) bool: range codes and which are
    sent; sym_i (C,) / sym_p (T−1, C): symbols of each item, n_*: their alphabet sizes, k_*: low
    bits split off; blocks: item index ending each block; skips (T−1,): the P planes' skip_frames.
    """
    s0 = st[0]
    put_start_code(buf, st, PLANE_START)
    put_bits(buf, st, 0b1011, 4)                  # is_intra, paramset 01, is_frame_rate
    put_bits(buf, st, fr, 8)
    put_bits(buf, st, sec, 4)
    put_bits(buf, st, off, 1)
    put_bit(buf, st, 1)                           # is_time_code
    put_bits(buf, st, (t // 3600) % 32, 5)
    put_bits(buf, st, (t // 60) % 60, 6)
    put_bit(buf, st, 1)                           # marker
    put_bits(buf, st, t % 60, 6)
    _put_skip(buf, st, skip)
    put_bits(buf, st, q, 5)
    for b in mask_bits:
        put_bit(buf, st, b)
    put_bit(buf, st, gender)
    put_bit(buf, st, 0)                           # coding_type: predictive
    for j in range(4):
        put_bit(buf, st, 1 if new[j] else 0)
        if new[j]:
            for c in range(len(markers)):
                if markers[c]:
                    put_bit(buf, st, 1)
                put_bits(buf, st, ranges[j, c], 5)
    encode_plane(buf, st, sym_i, n_i, k_i, False, blocks, freq, tree, tot, size)
    frame_bits[0] = st[0] - s0
    reset(freq, tree, tot, size)
    for p in range(sym_p.shape[0]):
        s0 = st[0]
        put_bits(buf, st, 0b001, 3)               # is_intra 0, paramset 01
        _put_skip(buf, st, skips[p])
        encode_plane(buf, st, sym_p[p], n_p, k_p, True, blocks, freq, tree, tot, size)
        frame_bits[p + 1] = st[0] - s0



# ----------------------------------------------------------------- readers
OK, FULL, INTRA, END = 0, 1, 2, 10
ERRORS = {11: "fba_paramset_mask is not 'FAPs only'",
           12: "decoded symbol outside its range",
           13: "decoded viseme or expression field out of range",
           14: "P plane without a preceding I plane",
           15: "invalid arithmetic-coded data",
           21: "missing marker bit in the time code",
           22: "invalid time code",
           23: "missing marker bit before a group mask",
           24: "DCT coding (coding_type 1) is not supported",
           25: "missing marker bit in the ranges",
           26: "first I plane carries no frame rate",
           27: "frame rate 0"}


@numba.njit(cache=True, nogil=True)
def _read_field(bits, pos, n):
    v = 0
    for i in range(n):
        v = 2 * v + bits[pos + i]
    return v


@numba.njit(cache=True, nogil=True)
def read_i_header(bits, pos, mask, ranges, group, group_start):
    """Read an I plane's header at bits[pos] (its is_intra bit) up to its coded blocks.

    Fills mask (68,) and, for each range set sent, ranges[j, :K] (K masked low-level FAPs).
    Returns (status, position, frame_rate, seconds, frequency_offset, has frame rate, time code
    seconds (−1: none), skip_frames, fap_quant, sent range sets as 4 bits (imax first)); status
    0, or END (data ends) or an `ERRORS` code.
    """
    n = len(bits)
    fr = sec = off = has_fps = skip = q = new = 0
    tcode = -1
    if pos + 4 > n:
        return END, pos, fr, sec, off, has_fps, tcode, skip, q, new
    if bits[pos] == 0:
        return 14, pos, fr, sec, off, has_fps, tcode, skip, q, new
    if _read_field(bits, pos + 1, 2) != 1:
        return 11, pos, fr, sec, off, has_fps, tcode, skip, q, new
    p = pos + 3
    if bits[p]:
        if p + 14 > n:
            return END, pos, fr, sec, off, has_fps, tcode, skip, q, new
        has_fps = 1
        fr, sec, off = _read_field(bits, p + 1, 8), _read_field(bits, p + 9, 4), bits[p + 13]
        p += 14
    else:
        p += 1
    if p + 1 > n:
        return END, pos, fr, sec, off, has_fps, tcode, skip, q, new
    if bits[p]:
        if p + 19 > n:
            return END, pos, fr, sec, off, has_fps, tcode, skip, q, new
        h, m = _read_field(bits, p + 1, 5), _read_field(bits, p + 6, 6)
        if bits[p + 12] == 0:
            return 21, pos, fr, sec, off, has_fps, tcode, skip, q, new
        s = _read_field(bits, p + 13, 6)
        if m > 59 or s > 59:
            return 22, pos, fr, sec, off, has_fps, tcode, skip, q, new
        tcode = h * 3600 + m * 60 + s
        p += 19
    else:
        p += 1
    if p + 1 > n:
        return END, pos, fr, sec, off, has_fps, tcode, skip, q, new
    if bits[p]:
        p += 1
        while True:
            if p + 4 > n:
                return END, pos, fr, sec, off, has_fps, tcode, skip, q, new
            v = _read_field(bits, p, 4)
            p += 4
            skip += v
            if v != 15:
                break
    else:
        p += 1
    if p + 5 > n:
        return END, pos, fr, sec, off, has_fps, tcode, skip, q, new
    q = _read_field(bits, p, 5)
    p += 5
    for g in range(10):
        if p + 3 > n:
            return END, pos, fr, sec, off, has_fps, tcode, skip, q, new
        if bits[p] == 0:
            return 23, pos, fr, sec, off, has_fps, tcode, skip, q, new
        mt = _read_field(bits, p + 1, 2)
        p += 3
        for c in range(group_start[g], group_start[g + 1]):
            if mt == 0:
                mask[c] = False
            elif mt == 3:
                mask[c] = True
            else:
                if p + 1 > n:
                    return END, pos, fr, sec, off, has_fps, tcode, skip, q, new
                mask[c] = bits[p] == 1
                p += 1
    if p + 2 > n:
        return END, pos, fr, sec, off, has_fps, tcode, skip, q, new
    if bits[p + 1]:
        return 24, pos, fr, sec, off, has_fps, tcode, skip, q, new
    p += 2                                        # suggested_gender, coding_type
    for j in range(4):
        if p + 1 > n:
            return END, pos, fr, sec, off, has_fps, tcode, skip, q, new
        sent = bits[p]
        p += 1
        new = 2 * new + sent
        if not sent:
            continue
        count = 0
        last = -1
        k = 0
        for c in range(2, 68):
            if not mask[c]:
                continue
            count = count + 1 if group[c] == last else 1
            last = group[c]
            if count % 4 == 0:
                if p + 1 > n:
                    return END, pos, fr, sec, off, has_fps, tcode, skip, q, new
                if bits[p] == 0:
                    return 25, pos, fr, sec, off, has_fps, tcode, skip, q, new
                p += 1
            if p + 5 > n:
                return END, pos, fr, sec, off, has_fps, tcode, skip, q, new
            ranges[j, k] = _read_field(bits, p, 5)
            p += 5
            k += 1
    return 0, p, fr, sec, off, has_fps, tcode, skip, q, new


@numba.njit(cache=True, nogil=True)
def read_planes(bits, damaged, pos, first_skip, t0, n_i, k_i, off_i, n_p, k_p, off_p, step, top,
                 blocks, freq, tree, tot, size, rv, rec, skips):
    """Decode planes from bits[pos:] into rec (rows: reconstructed items) and skips.

    first_skip ≥ 0: an I plane whose header was read (its skip_frames) starts at pos; else P
    planes continue a segment whose t0 planes were decoded (rv: their reconstruction).
    Returns (status, planes decoded, position): status OK at the end of the payload (or the
    stuffing before a start code), FULL when rec is full, INTRA at an I plane (not read), or
    an error code (`ERRORS`) for the plane that failed (not counted).
    """
    n = len(bits)
    C = len(step)
    sym = np.empty(C, np.int64)
    t = t0
    out = 0
    while True:
        left = n - pos
        intra = first_skip >= 0
        if not intra:
            if left == 0:
                return (END if damaged else OK), out, pos
            if left < 8 and not damaged:
                ones = True
                for i in range(pos, n):
                    if bits[i] == 0:
                        ones = False
                if ones:
                    return OK, out, pos
        if out == rec.shape[0]:
            return FULL, out, pos
        if intra:
            skip = first_skip
            first_skip = -1
        else:
            if bits[pos]:
                return INTRA, out, pos
            if left < 4:
                return 10, out, pos
            if _read_field(bits, pos + 1, 2) != 1:
                return 11, out, pos
            p = pos + 3
            skip = 0
            if bits[p]:
                p += 1
                while True:
                    if p + 4 > n:
                        return 10, out, pos
                    v = _read_field(bits, p, 4)
                    p += 4
                    skip += v
                    if v != 15:
                        break
            else:
                p += 1
            if t == 0:
                return 14, out, pos
            pos = p
            if t == 1:
                reset(freq, tree, tot, size)
        if intra:
            status, pos = decode_plane(bits, pos, sym, n_i, k_i, False, blocks, freq, tree, tot, size)
        else:
            status, pos = decode_plane(bits, pos, sym, n_p, k_p, True, blocks, freq, tree, tot, size)
        if status != 0:
            return (15, 12, 10)[status - 1], out, pos
        for j in range(C):
            lev = sym[j] - (off_i[j] if intra else off_p[j])
            v = lev * step[j] if intra else rv[j] + lev * step[j]
            if top[j] >= 0 and (v < 0 or v > top[j]):
                return 13, out, pos
            rec[out, j] = v
        for j in range(C):
            rv[j] = rec[out, j]
        skips[out] = skip
        out += 1
        t += 1
