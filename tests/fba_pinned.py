"""The pinned .fba test data: decoder vectors (tests/data/fba/) and the encoder's bit budget
(tests/data/fba_budget.json).

What is pinned is the DECODER (ISO/IEC 14496-2 specifies the decoding process, not an encoder):
`decode(bytes) → values` on fixed streams stored as files. They are

- streams the first (pure Python) coder wrote (`VECTORS`: samples, FAP 1/2, fap_quant 0..31,
  skip_frames, mask changes, 29.97 fps, alphabets over 1024 symbols split, ...), and
- damaged variants of them made byte by byte (`DAMAGED`: a damaged first start code, a lost
  segment, a cut in the middle of a plane, bytes before the first start code, no sequence end).

Each `NAME.fba` has `NAME.npz` beside it: what the decoder returned when the vector was written
(frames, masks, values, viseme, expression, fps, intra, estimated, unconfirmed, lost_frames) and
its warnings in index.json. The hand-made streams of test_fap_codec.py (written field by field
from the syntax) are checked against values derived by hand, not against a stored decode.

The encoder is free to choose any range the syntax allows: it is tested by round trip and by a
bit budget, the bits the first coder spent on each of `cases()` (163 streams).

Regenerate (only when a pinned stream or the budget is meant to change; say so in the commit):
    .venv/bin/python -m tests.fba_pinned
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from tracker.fap.fapfile import read_fap
from tracker.fap.stream import FapStream

SHARED = (Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "fap_samples").resolve()
DATA = Path(__file__).resolve().parent / "data"
VECTOR_DIR = DATA / "fba"
BUDGET = DATA / "fba_budget.json"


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


def far_frames() -> FapStream:
    """Three frames numbered 3, 20 000 and 100 000 (long skip_frames runs)."""
    s = read_fap(SHARED / "xface" / "joy.fap")
    return FapStream(s.fps, [3, 20_000, 100_000], s.masks[:3], s.values[:3], s.viseme[:3],
                     s.expression[:3])


def bench() -> FapStream:
    from tracker.benchmarks import bench_stream
    from tracker.clones.speakers import get_clone
    return bench_stream(get_clone("default"), 500)


SAMPLES = ["xface/anger.fap", "xface/beg.fap", "xface/fear.fap", "xface/joy.fap",
           "greta/AU_Interpolation_1270.fap"]


def cases():
    """(name, stream factory, fap_quant, intra_period, gender) of the 163 budget streams."""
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


#: Decoder vectors written by the first coder: file name → (stream factory, fap_quant,
#: intra_period, gender).
VECTORS = {
    "anger_q0_i25": (sample("xface/anger.fap"), 0, 25, 0),
    "anger_q2_i25": (sample("xface/anger.fap"), 2, 25, 0),
    "beg_fap12_q3_i10": (lambda: with_high_level(read_fap(SHARED / "xface/beg.fap")), 3, 10, 0),
    "fear_q31_i0": (sample("xface/fear.fap"), 31, 0, 0),
    "joy_fap12_q0_i0": (lambda: with_high_level(read_fap(SHARED / "xface/joy.fap")), 0, 0, 0),
    "greta_fap12_q1_i8": (lambda: with_high_level(read_fap(SHARED / SAMPLES[4])), 1, 8, 0),
    "gaps_q2_i25": (gaps, 2, 25, 0),
    "mask_changes_q2_i12": (mask_changes, 2, 12, 0),
    "mask_changes_2997_q20_i30": (lambda: mask_changes(30000 / 1001), 20, 30, 1),
    "big_values_q0_i25": (big_values, 0, 25, 0),
    "big_values_q1_i0": (big_values, 1, 0, 0),
    "far_frames_q1_i25": (far_frames, 1, 25, 0),
}


def _plane_starts(data: bytes) -> list[int]:
    from tracker.fap.bitstream import PLANE_START, split_segments
    return [off for code, off, _ in split_segments(data) if code == PLANE_START]


def _damaged(vectors: dict) -> dict:
    """Damaged variants, made byte by byte from the vectors: name → (bytes, how)."""
    a0, a2 = vectors["anger_q0_i25"], vectors["anger_q2_i25"]
    s0, s2 = _plane_starts(a0), _plane_starts(a2)
    first = bytearray(a2)
    first[7] = 0xFF                                      # the first plane start code's last byte
    header = bytearray(a0)
    header[s0[0] + 6] ^= 0xFF                            # inside the first plane's header
    cut = a2[:s2[1] + 40] + b"\xff\xff\xff" + a2[s2[2] - 3:]
    return {
        "anger_q2_first_code_damaged": (bytes(first), "byte 7 (the first plane start code) = 0xFF"),
        "anger_q0_first_header_hit": (bytes(header), "the first plane's 3rd payload byte inverted"),
        "anger_q0_middle_segment_lost": (a0[:s0[2]] + a0[s0[3]:], "the 3rd segment removed"),
        "anger_q2_cut_in_plane": (cut, "the 2nd segment cut after 40 bytes, 0xFFFFFF, then the "
                                       "3rd segment's last bytes"),
        "anger_q2_no_end_code": (a2[:s2[3]], "cut at the 4th plane start code"),
        "anger_q2_junk_before": (b"\x42\x17\x99" + a2, "3 bytes before the object start code"),
        "anger_q2_no_object_code": (a2[4:], "without the object start code"),
    }


def expected(d) -> dict:
    """The arrays of a DecodeResult that a vector pins."""
    s = d.stream
    return {"frames": s.frames, "masks": s.masks, "values": s.values * s.masks,
            "viseme": s.viseme * s.masks[:, :1], "expression": s.expression * s.masks[:, 1:2],
            "fps": np.float64(s.fps), "intra": d.intra, "estimated": d.estimated,
            "unconfirmed": d.unconfirmed, "lost_frames": np.int64(d.lost_frames)}


def write_vectors() -> None:
    from tracker.fap.codec import decode, encode
    VECTOR_DIR.mkdir(parents=True, exist_ok=True)
    data = {name: encode(make(), q, ip, g).data for name, (make, q, ip, g) in VECTORS.items()}
    how = {name: f"encoder of 2026-12 (q {q}, intra period {ip}, gender {g})"
           for name, (_, q, ip, g) in VECTORS.items()}
    for name, (b, h) in _damaged(data).items():
        data[name], how[name] = b, h
    index = {}
    for name, b in data.items():
        (VECTOR_DIR / f"{name}.fba").write_bytes(b)
        d = decode(b)
        np.savez_compressed(VECTOR_DIR / f"{name}.npz", **expected(d))
        index[name] = {"how": how[name], "warnings": d.warnings}
    (VECTOR_DIR / "index.json").write_text(json.dumps(index, indent=1, sort_keys=True) + "\n")


def write_budget() -> None:
    from tracker.fap.codec import encode
    streams, out = {}, {}
    for name, make, q, ip, gender in cases():
        key = name.split(" q")[0]
        if key not in streams:
            streams[key] = make()
        out[name] = encode(streams[key], q, ip, gender).bits
    BUDGET.write_text(json.dumps(out, indent=1, sort_keys=True) + "\n")


if __name__ == "__main__":
    write_vectors()
    write_budget()
