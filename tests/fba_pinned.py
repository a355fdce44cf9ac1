"""The streams whose .fba bytes are pinned in tests/data/fba_pinned.json (bit-identity of the codec).

Written before the codec was compiled (numba) so that test_fap_codec.py::test_bitstreams_are_pinned
proves the rewrite writes exactly the bytes the first (pure Python) coder wrote. Each case is
(name, stream factory, fap_quant, intra_period, gender); every stream is deterministic.

Regenerate (only when the bitstream is meant to change, and say so in the commit):
    .venv/bin/python -m tests.fba_pinned > tests/data/fba_pinned.json
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from tracker.fap.fapfile import format_fap, read_fap
from tracker.fap.stream import FapStream

SHARED = (Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "fap_samples").resolve()
PINNED = Path(__file__).resolve().parent / "data" / "fba_pinned.json"


def with_high_level(s: FapStream) -> FapStream:
    """The stream with FAP 1 and 2 added (varying fields) to exercise their coding."""
    n = s.n_frames
    m = s.masks.copy()
    m[:, :2] = True
    t = np.arange(n)
    vis = np.stack([t % 15, (t // 3) % 15, (7 * t) % 64, t % 2], 1)
    exp = np.stack([t % 7, (5 * t) % 64, (t // 2) % 7, 63 - (3 * t) % 64, t % 2, (t // 4) % 2], 1)
    return FapStream(s.fps, s.frames, m, s.values, vis, exp, s.name)


def sample(name: str):
    return lambda: read_fap(SHARED / name)


def gaps() -> FapStream:
    """beg.fap with dropped frames (skip_frames, also a gap of 20 across a mask change)."""
    s = read_fap(SHARED / "xface" / "beg.fap")
    keep = np.ones(s.n_frames, bool)
    keep[[5, 6, 40, 41, 42] + list(range(60, 80))] = False
    return FapStream(s.fps, s.frames[keep] + 3, s.masks[keep], s.values[keep], s.viseme[keep],
                     s.expression[keep])


def mask_changes(fps: float = 25.0) -> FapStream:
    """120 frames, 20 FAPs, the mask changing every 7 to 17 frames, FAP 1/2 in some segments;
    large jumps force extra I planes (P differences beyond the largest range)."""
    rng = np.random.default_rng(12)
    n = 120
    t = np.arange(n)
    faps = np.array([3, 4, 5, 6, 7, 12, 13, 14, 16, 17, 19, 20, 31, 32, 39, 48, 49, 51, 52, 53]) - 1
    masks = np.zeros((n, 68), bool)
    start = 0
    while start < n:
        length = int(rng.integers(7, 18))
        sub = rng.random(len(faps)) < 0.7
        masks[start:start + length, faps[sub]] = True
        masks[start:start + length, :2] = rng.random(2) < 0.5
        start += length
    qp = np.array([4, 2, 2, 2, 2, 2, 2, 1, 1, 1, 1, 1, 2, 2, 2, 128, 128, 2, 2, 2])
    values = np.zeros((n, 68), np.int64)
    values[:, faps] = np.rint(qp * 500 * np.sin(t[:, None] / 5 + np.arange(len(faps)))).astype(np.int64)
    values[60, faps] = -qp * 1800                               # a jump no P range holds
    values *= masks
    vis = np.stack([t % 15, (t * 7) % 15, (11 * t) % 64, (t // 5) % 2], 1)
    exp = np.stack([(t // 3) % 7, (9 * t) % 64, t % 7, (t * t) % 64, (t // 7) % 2, t % 2], 1)
    return FapStream(fps, t, masks, values, vis, exp, "changes")


def big_values() -> FapStream:
    """Values near the codable limit (fap_quant 0: alphabets over 1024 symbols are split)."""
    s = read_fap(SHARED / "xface" / "anger.fap")
    v = s.values.copy()
    v[:, 2] = np.rint(4 * 1800 * np.sin(np.arange(s.n_frames) / 3)).astype(np.int64)
    v *= s.masks
    return FapStream(s.fps, s.frames, s.masks, v, s.viseme, s.expression, s.name)


def bench() -> FapStream:
    from tracker.benchmarks import bench_stream
    from tracker.clones.speakers import get_clone
    return bench_stream(get_clone("default"), 500)


SAMPLES = ["xface/anger.fap", "xface/beg.fap", "xface/fear.fap", "xface/joy.fap",
           "greta/AU_Interpolation_1270.fap"]


def cases():
    out = []
    for name in SAMPLES:
        for hl in (False, True):
            f = sample(name)
            make = (lambda f=f: with_high_level(f())) if hl else f
            for q in (0, 1, 3, 20, 31):
                for ip in (0, 10, 25):
                    out.append((f"{name}{'+fap12' if hl else ''} q{q} i{ip}", make, q, ip, 0))
    for q in (0, 2, 20):
        out.append((f"gaps q{q} i25", gaps, q, 25, 0))
        out.append((f"mask_changes q{q} i12", mask_changes, q, 12, 0))
        out.append((f"mask_changes 29.97 q{q} i30", lambda: mask_changes(30000 / 1001), q, 30, 1))
    out.append(("big_values q0 i25", big_values, 0, 25, 0))
    out.append(("big_values q1 i0", big_values, 1, 0, 0))
    for q in (1, 20):
        out.append((f"bench500 q{q} i25", bench, q, 25, 0))
    return out


def sha(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()


def digests() -> dict:
    """{case: sha256 of the .fba} and {'input ' + stream: sha256 of its .fap text}."""
    from tracker.fap.codec import encode
    out, inputs, streams = {}, {}, {}
    for name, make, q, ip, gender in cases():
        key = "input " + name.split(" q")[0]
        if key not in streams:
            streams[key] = make()
            inputs[key] = sha(format_fap(streams[key]).encode())
        out[name] = sha(encode(streams[key], q, ip, gender).data)
    return {**inputs, **out}


if __name__ == "__main__":
    print(json.dumps(digests(), indent=1, sort_keys=True))
