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
- the compiled coder the codec runs: planes.encode_plane / decode_plane (numba, Fenwick-tree
  models); tests/test_fap_codec.py checks both give the same bits and symbols.
"""
from __future__ import annotations

from bisect import bisect_left, bisect_right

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
