"""Adaptive binary arithmetic coder (H.263 Annex E style, 16-bit integer), as MPEG4_FAP.md states.

top = 65535, quarter points 16384 / 32768 / 49152. A model of n symbols has frequencies freq[j], all 1 at the start, and the standard's descending
cumulative table cumul[j] = Σ_{i≥j} freq[i] (cumul[0] = total). Coding symbol s:
    range = high − low + 1
    high  = low − 1 + range·cumul[s] // cumul[0];  low = low + range·cumul[s+1] // cumul[0]
then the E1/E2/E3 renormalisation with pending opposite bits; after each symbol freq[s] += 1
(cumul[0..s] += 1), and when the total reaches 16383 every frequency becomes (f + 1) // 2.

Representation (same numbers, cheaper updates): since every frequency is 1 + the symbol's count,
a model is [n, seen] with `seen` the sorted list of symbols counted so far (and, for the decoder,
g[i] = seen[i] + i, the positions of the extra units). Then Σ_{i<j} freq[i] = j + #(seen < j),
cumul[j] = total − that, total = n + len(seen), and the update is one sorted insert. Halving
(f + 1) // 2 = 1 + count // 2 keeps the form.

A block is a run of symbols coded from a fresh coder state and ended by a flush (one more opposite
bit, then 0 if low < 16384 else 1, followed by the pending bits): `encode_block` returns its bits.
The decoder pre-reads 16 bits and, after the block, steps back 14 (the encoder wrote 2 bits after
its last renormalisation, the decoder had read 16).

A model entry may also be a plain int T: a static uniform model of T symbols (the low bits of
symbols split off large alphabets, see codec.py). A fresh adaptive model codes its first symbol
exactly as the static model of the same size (every frequency 1).

Two forms of the same coder:
- `encode_block` / `decode_block`: the readable reference (lists, CPython), used by the tests;
- the compiled coder the codec runs (`encode_plane`, `decode_plane`, numba): one call codes the
  blocks of one plane, item j with model j of a `Models` set (arrays; each model's cumulative
  counts in a Fenwick tree: prefix sums and the decoder's symbol search in O(log n)) or with a
  static model, coder and bit-writer state in local variables (array arguments cost reference
  counting per call, so nothing is called per bit or per symbol).
  tests/test_fap_codec.py checks both give the same bits and symbols.
"""
from __future__ import annotations

from bisect import bisect_left, bisect_right

import numba
import numpy as np

from .bitstream import ZERO_RUN

TOP = 65535
Q1 = 16384
HALF = 32768
Q3 = 49152
MAX_TOTAL = 16383
PREREAD = 16
OVERREAD = 14


def new_model(n: int) -> list:
    """An adaptive model of n symbols, every frequency 1: [n, seen, g]."""
    return [n, [], []]


def cumul(m: list) -> list[int]:
    """The standard's descending cumulative table cumul[0..n] of model m (for tests and docs)."""
    n, seen = m[0], m[1]
    tot = n + len(seen)
    return [tot - (j + bisect_left(seen, j)) for j in range(n + 1)]


def rescale(m: list) -> None:
    """Halve the frequencies of model m in place: f ← (f + 1) // 2, i.e. count ← count // 2."""
    seen = m[1]
    new = []
    i = 0
    while i < len(seen):
        j = bisect_right(seen, seen[i])
        new += [seen[i]] * ((j - i) // 2)
        i = j
    m[1] = new
    m[2] = [v + k for k, v in enumerate(new)]


def encode_block(models: list, syms: list[int]) -> str:
    """Bits ('0'/'1' string) coding syms[i] with models[i] (adapted in place), then a flush."""
    low, high, pend = 0, TOP, 0
    out = []
    app = out.append
    for m, s in zip(models, syms):
        rng = high - low + 1
        if m.__class__ is int:
            high = low - 1 + rng * (m - s) // m
            low = low + rng * (m - s - 1) // m
        else:
            seen = m[1]
            tot = m[0] + len(seen)
            p = bisect_right(seen, s)
            high = low - 1 + rng * (tot - s - bisect_left(seen, s)) // tot
            low = low + rng * (tot - s - 1 - p) // tot
            seen.insert(p, s)
            if tot + 1 >= MAX_TOTAL:
                rescale(m)
        while True:
            if high < HALF:
                app("0" + "1" * pend if pend else "0")
                pend = 0
            elif low >= HALF:
                app("1" + "0" * pend if pend else "1")
                pend = 0
                low -= HALF
                high -= HALF
            elif low >= Q1 and high < Q3:
                pend += 1
                low -= Q1
                high -= Q1
            else:
                break
            low += low
            high += high + 1
    pend += 1
    app("0" + "1" * pend if low < Q1 else "1" + "0" * pend)
    return "".join(out)


def decode_block(bits: str, pos: int, models: list) -> tuple[list[int], int]:
    """Decode len(models) symbols from bits[pos:]; returns (symbols, position after the block).

    `bits` must be followed by at least 16 padding characters; IndexError if the data runs out.
    """
    code = int(bits[pos:pos + PREREAD], 2)
    pos += PREREAD
    low, high = 0, TOP
    out = []
    app = out.append
    for m in models:
        rng = high - low + 1
        if m.__class__ is int:
            s = m - 1 - ((code - low + 1) * m - 1) // rng
            high = low - 1 + rng * (m - s) // m
            low = low + rng * (m - s - 1) // m
        else:
            seen, g = m[1], m[2]
            tot = m[0] + len(seen)
            u = tot - 1 - ((code - low + 1) * tot - 1) // rng
            e = bisect_right(g, u - 1)
            s = seen[e - 1] if e and g[e - 1] == u - 1 else u - e
            p = bisect_right(seen, s)
            high = low - 1 + rng * (tot - s - bisect_left(seen, s)) // tot
            low = low + rng * (tot - s - 1 - p) // tot
            seen.insert(p, s)
            g.insert(p, s + p)
            p += 1
            if p < len(g):
                g[p:] = [v + 1 for v in g[p:]]
            if tot + 1 >= MAX_TOTAL:
                rescale(m)
        app(s)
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
            code += code + (bits[pos] == "1")
            pos += 1
    return out, pos - OVERREAD




# ----------------------------------------------------------------- compiled coder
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
                        pre = 0
                        i = s
                        while i > 0:
                            pre += tree[j, i]
                            i -= i & -i
                        c_hi = t - pre
                        c_lo = c_hi - freq[j, s]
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
                    freq[j, s] += 1
                    i = s + 1
                    while i <= size[j]:
                        tree[j, i] += 1
                        i += i & -i
                    tot[j] += 1
                    if tot[j] >= MAX_TOTAL:
                        _halve(freq, tree, tot, size, j)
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
    Bits past the end read as 0. Returns (status, position after the plane)."""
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
                        return INVALID, pos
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
                    pre = 0
                    i = s
                    while i > 0:
                        pre += tree[j, i]
                        i -= i & -i
                    c_hi = t - pre
                    c_lo = c_hi - freq[j, s]
                else:
                    t = (n_sym[j] + (1 << k) - 1) >> k if part == 0 else 1 << k
                    s = t - 1 - ((code - low + 1) * t - 1) // rng
                    if s < 0 or s >= t:
                        return INVALID, pos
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
                    freq[j, s] += 1
                    i = s + 1
                    while i <= size[j]:
                        tree[j, i] += 1
                        i += i & -i
                    tot[j] += 1
                    if tot[j] >= MAX_TOTAL:
                        _halve(freq, tree, tot, size, j)
                val = s if part == 0 else (val << k) | s
            if val >= n_sym[j]:
                return OUTSIDE, pos
            out[j] = val
            j += 1
        pos -= OVERREAD
        if pos > nb:
            return ENDED, pos
    return DECODED, pos
