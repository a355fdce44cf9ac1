"""The low-delay (predictive) FAP bitstream codec (.fba) of ISO/IEC 14496-2 (MPEG-4 Visual).

References: ISO/IEC 14496-2:2004, the FBA (face and body animation) object: bitstream syntax
(cl. 6.2.10: fba_object, fba_object_plane, fba_object_plane_header, fap_object_plane data,
decode_new_minmax, skip_frames, time code), semantics (cl. 6.3.10: fap_quant, the range fields
in units of 60, the group masks), the decoding process (cl. 7.12: dequantisation, prediction
from the previous reconstruction, the adaptive arithmetic decoder; the encoder is not
specified), and the FAP tables (QP, default ranges, FAPU, visemes, expressions: Annex C). The
standard's text is not public: the clause numbers are those of the 2004 edition's structure and
were not checked against its pages; the facts come from ../shared/reference/MPEG4_FAP.md.

Stream: fba_object_start_code, then per segment a byte-aligned fba_object_plane_start_code and one
I plane followed by P planes, then the sequence end code. I planes come first, on every mask
change, every `intra_period` frames, and where a P difference would leave the codable range.

Plane syntax (bits): is_intra(1) fba_paramset_mask(2)=01; I only: is_frame_rate(1)=1
frame_rate(8) seconds(4) frequency_offset(1), is_time_code(1)=1 hours(5) minutes(6) marker(1)
seconds(6); skip_frames(1) [+ 4-bit nibbles, 15 = add 15 and continue]; I only: fap_quant(5),
10 × (marker(1) fap_mask_type(2) [mask bits]), suggested_gender(1), coding_type(1)=0,
is_i_new_max/is_i_new_min/is_p_new_max/is_p_new_min (1 each, + a 5-bit range in units of 60 per
masked FAP 3..68, a marker bit before every 4th masked FAP of a group). Then the arithmetic-coded
blocks (_arith.py), each flushed: viseme fields (FAP 1), expression fields (FAP 2), low-level FAPs.

Quantisation: qstep = QP·fap_quant (fap_quant 0: exact values); level 0 if |x| ≤ qstep/2, else
sign(x)·⌊(|x| + qstep/2)/qstep⌋; I planes code Q(x), P planes Q(x_t − x̂_{t−1}) (closed loop).
Viseme/expression selects and the def/init bits: raw in I, differences in P; blend and
intensities: quantised with qstep = fap_quant. Symbol = level − min level of the range.

Project choices (not confirmed by a public source), documented in docs/fap.md:
- ranges are re-based on the defaults at every I plane (each I plane is self-contained);
- per segment the encoder keeps the default ranges or sends the tightest covering ones, flag by
  flag, whichever costs fewer bits (side information + exact adaptive code length,
  `_choose_ranges`): small alphabets make the models learn fast but cost 5 bits per FAP;
- a level range of more than 1024 symbols (e.g. fap_quant 0) is coded as a high part with the
  adaptive model and the low bits with a static uniform model;
- values the bitstream cannot carry are clamped by the encoder and counted
  (`EncodeResult.clamped`): high-level fields to their ranges, low-level FAPs to the largest
  range (31·60 levels, `value_limits`); the skip_frames fields of a stream are bounded
  (`MAX_SKIP_BITS`);
- a segment behind a damaged start code is decoded all the same when its bits decode cleanly;
  frame numbers after a loss come from the I planes' time codes (__numbering.py).

Implementation: per segment, the decisions (where it ends, its ranges) are taken in Python on
arrays; the closed-loop quantiser (`_levels`) and the range costs (`_choose`) are compiled here,
the writing of a segment, the reading of an I header and of planes, and the arithmetic coder in
_planes.py (numba).

What is pinned is the decoder (cl. 7.12 is normative, an encoder is any that writes valid
syntax): tests/test_fap_codec.py decodes stored streams (tests/data/fba: the first coder's and
damaged ones) and hand-made ones written field by field, and tests the encoder by round trip
and by a bit budget (no more bits than the first coder on 163 streams).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from .bitstream import OBJECT_START, PLANE_START, SEQUENCE_END, ZERO_RUN, pack, segments, unprotect
from .errors import FapStreamError
from ._numbering import Piece, place, second
from ._planes import (ERRORS, FULL, INTRA, OK, Models, put_start_code, read_i_header, read_planes,
                     write_segment)
from .stream import FapStream
from .tables import (EXPRESSION_FIELDS, EXPRESSION_MAX, FAPS, GROUPS, N_FAPS, VISEME_FIELDS,
                     VISEME_MAX)

MAX_SYMBOLS = 1024
RANGE_UNIT = 60
#: Most bits the skip_frames fields of one stream may take beyond their first bit (4 Mbit:
#: ≈ 15.7 M skipped frame numbers): a frame number 2^31 − 1 would take 573 Mbit.
MAX_SKIP_BITS = 1 << 22
_QP = np.array([f.qp for f in FAPS], np.int64)
_R_DEF_I = np.array([math.ceil((f.i_range or 0) / RANGE_UNIT) for f in FAPS], np.int64)
_R_DEF_P = np.array([math.ceil((f.p_range or 0) / RANGE_UNIT) for f in FAPS], np.int64)
_VIS_QUANT = (False, False, True, False)  # blend is quantised
_EXP_QUANT = (False, True, False, True, False, False)
_GROUP = np.array([f.group for f in FAPS], np.int64)
_GROUP_START = np.array([GROUPS[g][0] - 1 for g in range(1, 11)] + [N_FAPS], np.int64)
_NO_TOP = 1 << 62


@dataclass
class EncodeResult:
    data: bytes
    recon: FapStream
    frame_bits: np.ndarray  # (N,) bits of each plane (start codes and stuffing included)
    intra: np.ndarray  # (N,) bool, I planes
    clamped: dict = field(default_factory=dict)  # {field: values clamped to what the stream carries}

    @property
    def bits(self) -> int:
        return 8 * len(self.data)

    def kbps(self, fps: float) -> float:
        f = self.recon.frames
        dur = (f[-1] - f[0] + 1) / fps if len(f) else 1.0
        return self.bits / dur / 1000.0


@dataclass
class DecodeResult:
    stream: FapStream
    warnings: list[str] = field(default_factory=list)
    intra: np.ndarray | None = None
    #: (N,) bool: frame number estimated after damage (the time codes left it open, _numbering.py).
    estimated: np.ndarray | None = None
    #: Frame numbers missing where damage was detected (a lower bound where `estimated`).
    lost_frames: int = 0
    #: (N,) bool: decoded from a segment before damage was detected in it (numbers and values
    #: unchecked: the damage may lie before the point where it was detected).
    unconfirmed: np.ndarray | None = None


# --------------------------------------------------------------------- shared
def quantise(d, qstep):
    """Levels of integer array d with step qstep (array or int ≥ 1): the inverse of the
    dequantisation of ISO/IEC 14496-2 cl. 7.12 (level·qstep), rounding half away from zero."""
    a = np.abs(d)
    lev = (2 * a + qstep) // (2 * qstep)
    return np.where(2 * a <= qstep, 0, np.sign(d) * lev)


def max_levels(cols: np.ndarray, q: int) -> np.ndarray:
    """(K, 32) largest level for each range code 0..31 of FAP columns `cols`: code·60 / fap_quant
    rounded up (the is_*_new_* range fields, ISO/IEC 14496-2 cl. 6.3.10; at fap_quant 0 code·60·QP)."""
    r = np.arange(32, dtype=np.int64) * RANGE_UNIT
    if q == 0:
        return r[None, :] * _QP[cols][:, None]
    return np.broadcast_to((r + q - 1) // q, (len(cols), 32)).copy()


def field_levels(top: int, q: int) -> int:
    """Largest level of a high-level field of maximum `top` quantised by q (0: exact)."""
    return top if q == 0 else (2 * top + q) // (2 * q)


def value_limits(q: int) -> np.ndarray:
    """(68,) largest |value| of each low-level FAP the bitstream carries at fap_quant q: the
    largest whose level fits the largest range, 31·60 levels (0 for FAP 1/2)."""
    top = max_levels(np.arange(N_FAPS), q)[:, 31]
    lim = top if q == 0 else (_QP * q * (2 * top + 1) - 1) // 2
    lim[:2] = 0
    return lim


def _split(n: int) -> int:
    """Low bits split off an alphabet of n symbols so the adaptive part has ≤ MAX_SYMBOLS."""
    k = 0
    while (n + (1 << k) - 1) >> k > MAX_SYMBOLS:
        k += 1
    return k


def _splits(n: np.ndarray) -> np.ndarray:
    """`_split` of every alphabet size in n."""
    k = np.zeros(n.shape, np.int64)
    while True:
        over = (n + (1 << k) - 1) >> k > MAX_SYMBOLS
        if not over.any():
            return k
        k += over


def frame_rate_fields(fps: float) -> tuple[int, int, int]:
    """(frame_rate, seconds, frequency_offset) closest to fps: fps = (fr + s/16)·(1000/1001)^off
    (the frame-rate fields of the I plane header, ISO/IEC 14496-2 cl. 6.2.10 / 6.3.10)."""
    best = None
    for off in (0, 1):
        base = fps * (1001 / 1000 if off else 1)
        fr = int(base)
        s = round((base - fr) * 16)
        if s == 16:
            fr, s = fr + 1, 0
        if not 0 <= fr <= 255:
            continue
        err = abs(fields_fps(fr, s, off) - fps)
        if best is None or err < best[0] - 1e-12:
            best = (err, fr, s, off)
    if best is None or (best[1] == 0 and best[2] == 0):
        raise FapStreamError(f"frame rate {fps} cannot be coded (0 < fps < 256)")
    return best[1:]


def fields_fps(fr: int, s: int, off: int) -> float:
    fps = fr + s / 16
    return fps * 1000 / 1001 if off else fps


# --------------------------------------------------------- what a segment codes
@dataclass
class _Items:
    """What a segment codes, item by item (viseme fields, expression fields, FAPs), for I and P
    planes: symbol = level + offset, alphabet size, low bits split off, reconstruction step, and
    (raw high-level fields) the largest value the decoder accepts (−1: unchecked)."""
    cols: np.ndarray        # (K,) FAP columns
    blocks: np.ndarray      # (B,) item index ending each block (a flush after each)
    off_i: np.ndarray
    off_p: np.ndarray
    n_i: np.ndarray
    n_p: np.ndarray
    k_i: np.ndarray
    k_p: np.ndarray
    step: np.ndarray
    top: np.ndarray
    nvis: int
    nexp: int
    mask: np.ndarray        # (68,)

    @property
    def n(self) -> int:
        return len(self.step)


@dataclass
class _Plan:
    """Everything about coding a segment that depends on its mask and fap_quant only."""
    mask: np.ndarray
    q: int
    cols: np.ndarray          # (K,) masked low-level FAP columns
    step: np.ndarray          # (K,) their reconstruction step (QP·q; 1 at q = 0)
    ml: np.ndarray            # (K, 32) largest level of each range code
    top: np.ndarray           # (K,) largest level
    defaults: np.ndarray      # (4, K) default range codes (imax, imin, pmax, pmin)
    markers: np.ndarray       # (K,) bool: a marker bit before the FAP's range
    mask_bits: np.ndarray     # the I header's 10 group masks (uint8 bits)
    high: tuple               # (off_i, off_p, n_i, n_p, step, top) of the FAP 1/2 fields
    blocks: list              # block ends of the FAP 1/2 fields
    items: dict = field(default_factory=dict)   # ranges bytes → _Items


_PLANS: dict = {}


def _plan(mask: np.ndarray, q: int) -> _Plan:
    key = (mask.tobytes(), q)
    p = _PLANS.get(key)
    if p is not None:
        return p
    cols = np.flatnonzero(mask[2:]) + 2
    ml = max_levels(cols, q)
    bits = []
    for g in range(1, 11):
        m = [int(mask[f - 1]) for f in GROUPS[g]]
        bits += [1] + ([0, 0] if not any(m) else [1, 1] if all(m) else [0, 1] + m)
    high, blocks = [], []
    for on, tops, quant in ((mask[0], VISEME_MAX, _VIS_QUANT), (mask[1], EXPRESSION_MAX, _EXP_QUANT)):
        if on:
            lv = np.array([field_levels(t, q) if qq else t for t, qq in zip(tops, quant)], np.int64)
            pmin = lv + np.array(quant, np.int64)
            raw = ~np.array(quant) | (q == 0)
            high.append((np.zeros(len(lv), np.int64), pmin, lv + 1, 2 * pmin + 1,
                         np.array([q if (qq and q) else 1 for qq in quant], np.int64),
                         np.where(raw, np.array(tops, np.int64), -1)))
            blocks.append((blocks[-1] if blocks else 0) + len(lv))
    high = tuple(np.concatenate([h[j] for h in high]) if high else np.zeros(0, np.int64)
                 for j in range(6))
    p = _Plan(mask.copy(), q, cols, _QP[cols] * q if q else np.ones(len(cols), np.int64), ml,
              ml[:, 31].copy(), np.stack(_default_ranges(cols)), np.array(_range_markers(cols), bool),
              np.array(bits, np.uint8), high, blocks)
    if len(_PLANS) > 4096:
        _PLANS.clear()
    _PLANS[key] = p
    return p


def _items(plan: _Plan, ranges: np.ndarray) -> _Items:
    """The items of a segment with range codes `ranges` (4, K)."""
    key = ranges.tobytes()
    it = plan.items.get(key)
    if it is not None:
        return it
    off_i, off_p, n_i, n_p, step, top = plan.high
    blocks = list(plan.blocks)
    K = len(plan.cols)
    if K:
        k = np.arange(K)
        imax, imin, pmax, pmin = (plan.ml[k, r] for r in ranges)
        off_i, off_p = np.concatenate([off_i, imin]), np.concatenate([off_p, pmin])
        n_i, n_p = np.concatenate([n_i, imax + imin + 1]), np.concatenate([n_p, pmax + pmin + 1])
        step = np.concatenate([step, plan.step])
        top = np.concatenate([top, np.full(K, -1, np.int64)])
        blocks.append(len(step))
    it = _Items(plan.cols, np.array(blocks, np.int64), off_i, off_p, n_i, n_p, _splits(n_i),
                _splits(n_p), step, top, 4 * bool(plan.mask[0]), 6 * bool(plan.mask[1]), plan.mask)
    if len(plan.items) > 256:
        plan.items.clear()
    plan.items[key] = it
    return it


def _default_ranges(cols):
    return (_R_DEF_I[cols], _R_DEF_I[cols], _R_DEF_P[cols], _R_DEF_P[cols])


def _range_markers(cols):
    """True before every 4th masked FAP of a group (4th, 8th, …)."""
    out, count, last = [], 0, None
    for c in cols:
        g = FAPS[c].group
        count = count + 1 if g == last else 1
        last = g
        out.append(count % 4 == 0)
    return out


# -------------------------------------------------------------------- encoder
def encode(stream: FapStream, quant: int = 0, intra_period: int = 25, gender: int = 0) -> EncodeResult:
    """Code a FapStream; the result holds the bytes and the decoder's exact reconstruction.

    The syntax is ISO/IEC 14496-2's (cl. 6.2.10); the choices the standard leaves to an encoder
    (where I planes go, which ranges are sent) are this project's (module docstring).

    Values the bitstream cannot carry are clamped (`value_limits`, the high-level field ranges)
    and counted per field in `EncodeResult.clamped`. FapStreamError for a bad quant, an empty
    stream, an uncodable frame rate, or frame numbers whose skips exceed `MAX_SKIP_BITS`.
    """
    if not 0 <= int(quant) <= 31:
        raise FapStreamError(f"fap_quant must be 0..31, got {quant}")
    if intra_period < 0:
        raise FapStreamError("intra period must be >= 0 (0: only when needed)")
    if stream.n_frames == 0:
        raise FapStreamError("cannot encode an empty FAP stream")
    q = int(quant)
    ends = np.array(stream.mask_changes() + [stream.n_frames], np.int64)

    def segments(a):
        b = int(ends[np.searchsorted(ends, a, side="right")])
        return (min(b, a + intra_period) if intra_period else b), q

    return _encode(stream, segments, gender, _choose_ranges, q)


def encode_segments(stream: FapStream, quant, starts, gender: int = 0,
                    ranges: str = "adaptive") -> EncodeResult:
    """`encode` with the segmentation chosen by the caller (the model-aware encoder's hook).

    Args:
        starts: frame indices (not numbers) of the I planes, 0 first, increasing; as in `encode`,
            a mask change or a P difference beyond the largest range also starts one.
        quant: one fap_quant 0..31, or one per entry of `starts` (per-segment fap_quant; an I plane
            the encoder adds keeps its segment's).
        ranges: "adaptive" (`_choose_ranges`, what `encode` does) or "default": the standard's
            default ranges wherever they cover the levels (is_*_new_* = 0, the plain 2002-style
            coder), the tightest covering ones elsewhere.
    """
    n = stream.n_frames
    if n == 0:
        raise FapStreamError("cannot encode an empty FAP stream")
    starts = [int(v) for v in starts]
    qs = [int(v) for v in np.broadcast_to(np.asarray(quant), (len(starts),))]
    if not starts or starts[0] != 0 or any(b <= a for a, b in zip(starts, starts[1:])) or starts[-1] >= n:
        raise FapStreamError("I-plane frame indices must start at 0, increase and lie in the stream")
    if any(not 0 <= q <= 31 for q in qs):
        raise FapStreamError(f"fap_quant must be 0..31, got {qs}")
    if ranges not in ("adaptive", "default"):
        raise FapStreamError(f"ranges must be 'adaptive' or 'default', got {ranges!r}")
    changes = np.array(stream.mask_changes() + [n], np.int64)
    bounds = np.array(starts[1:] + [n], np.int64)

    def segments(a):
        j = int(np.searchsorted(bounds, a, side="right"))       # the caller's segment holding a
        return min(int(bounds[j]), int(changes[np.searchsorted(changes, a, side="right")])), qs[j]

    return _encode(stream, segments, gender,
                   _choose_ranges if ranges == "adaptive" else _default_ranges_where_covering, min(qs))


def _encode(stream: FapStream, segments, gender: int, choose, clamp_quant: int) -> EncodeResult:
    """The coder: `segments(a)` → (end, fap_quant) of the segment starting at frame index a (the
    encoder may end it earlier, a P level beyond the largest range); `choose` the range policy;
    values clamped to what fap_quant `clamp_quant` can carry (`value_limits`)."""
    fr_fields = frame_rate_fields(stream.fps)
    fps = fields_fps(*fr_fields)
    n = stream.n_frames
    skips = np.diff(stream.frames, prepend=-1) - 1
    skip_bits = np.where(skips > 0, 4 * (skips // 15 + 1), 0)
    if skip_bits.sum() > MAX_SKIP_BITS:
        raise FapStreamError(
            f"frame numbers {stream.frames[0]}..{stream.frames[-1]} skip {skips.sum()} frames: "
            f"their skip_frames fields would take {skip_bits.sum()} bits, more than the encoder's "
            f"limit of {MAX_SKIP_BITS} (renumber the frames from 0)")
    values, vis, exp, clamped = _clamp(stream, clamp_quant)
    buf = np.empty(_capacity(stream, skip_bits), np.uint8)
    st = np.zeros(2, np.int64)
    put_start_code(buf, st, OBJECT_START)
    rec_vals = np.zeros((n, N_FAPS), np.int64)
    rec_vis = np.zeros((n, 4), np.int64)
    rec_exp = np.zeros((n, 6), np.int64)
    frame_bits = np.zeros(n, np.int64)
    intra = np.zeros(n, bool)
    a = 0
    while a < n:
        b, q = segments(a)
        b = _encode_segment(buf, st, stream, values, vis, exp, skips, a, b, q, fr_fields, fps,
                            gender, rec_vals, rec_vis, rec_exp, frame_bits, choose)
        intra[a] = True
        a = b
    put_start_code(buf, st, SEQUENCE_END)
    recon = FapStream(fps, stream.frames.copy(), stream.masks.copy(), rec_vals,
                      np.clip(rec_vis, 0, VISEME_MAX), np.clip(rec_exp, 0, EXPRESSION_MAX),
                      stream.name, "2.1")
    return EncodeResult(pack(buf[:st[0]]), recon, frame_bits, intra, clamped)


def _capacity(s: FapStream, skip_bits: np.ndarray) -> int:
    """An upper bound of the bits the stream takes (before packing)."""
    items = 10 * s.n_frames + int(s.masks.sum())
    bits = items * (2 * 17 + 2) + s.n_frames * 64 + int(skip_bits.sum())   # symbols, P headers
    bits += (s.n_frames + 2) * (48 + 64 + 30 + 4 * (N_FAPS * 6 + 1))       # start codes, I headers
    return bits + bits // ZERO_RUN + 64


def _clamp(s: FapStream, q: int):
    """(values, viseme, expression, {field: count}) with what the bitstream cannot carry clamped."""
    counts = {}
    lim = value_limits(q)
    values = s.values
    over = (np.abs(values) > lim) & s.masks
    over[:, :2] = False
    if over.any():
        values = np.clip(values, -lim, lim)
        for c in np.flatnonzero(over.any(0)):
            counts[f"FAP {c + 1} ({FAPS[c].name})"] = int(over[:, c].sum())
    out = []
    for arr, tops, names, col in ((s.viseme, VISEME_MAX, VISEME_FIELDS, 0),
                                  (s.expression, EXPRESSION_MAX, EXPRESSION_FIELDS, 1)):
        top = np.array(tops)
        bad = ((arr < 0) | (arr > top)) & s.masks[:, col:col + 1]
        if bad.any():
            arr = np.clip(arr, 0, top)
            for j in np.flatnonzero(bad.any(0)):
                counts[names[j]] = int(bad[:, j].sum())
        out.append(arr)
    return values, out[0], out[1], counts


@numba.njit(cache=True, nogil=True)
def _levels(X, step, top):
    """(L, R, cut) of integer data X (T, K): levels and reconstruction of the closed loop (I first
    row, P after: each P level quantises the difference to the previous reconstruction), and the
    first row t ≥ 1 with a level beyond `top` (K,) (T if none)."""
    T, K = X.shape
    L = np.empty_like(X)
    R = np.empty_like(X)
    cut = T
    for t in range(T):
        for k in range(K):
            s = step[k]
            r = R[t - 1, k] if t else 0
            d = X[t, k] - r
            a = abs(d)
            lv = 0 if 2 * a <= s else (2 * a + s) // (2 * s)
            if d < 0:
                lv = -lv
            L[t, k] = lv
            R[t, k] = r + lv * s
            if t and cut == T and abs(lv) > top[k]:
                cut = t
    return L, R, cut


def _encode_segment(buf, st, s, values, vis, exp, skips, a, b, q, fr_fields, fps, gender,
                    rec_vals, rec_vis, rec_exp, frame_bits, choose):
    """Code frames a..b−1 (possibly fewer, returned) as one I plane and P planes; `choose`: the
    range policy (`_choose_ranges` or `_default_ranges_where_covering`)."""
    plan = _plan(s.masks[a], q)
    L, R, cut = _levels(values[a:b][:, plan.cols], plan.step, plan.top)
    b = a + cut
    L, R = L[:cut], R[:cut]
    ranges = np.stack(choose(L, plan.ml, plan.defaults, int(plan.markers.sum())))
    parts = []
    for on, src, dst, quant in ((plan.mask[0], vis, rec_vis, _VIS_QUANT),
                                (plan.mask[1], exp, rec_exp, _EXP_QUANT)):
        if on:
            step = np.array([q if (qq and q) else 1 for qq in quant], np.int64)
            LF, RF, _ = _levels(src[a:b], step, np.full(len(quant), _NO_TOP))
            dst[a:b] = RF
            parts.append(LF)
    rec_vals[a:b, plan.cols] = R
    parts.append(L)
    it = _items(plan, ranges)
    lev = np.concatenate(parts, 1) if len(parts) > 1 else L
    fr, sec, off = fr_fields
    write_segment(buf, st, fr, sec, off, second(s.frames[a], fps), int(skips[a]), q,
                   plan.mask_bits, gender & 1, ranges, (ranges != plan.defaults).any(1),
                   plan.markers, lev[0] + it.off_i, it.n_i, it.k_i, lev[1:] + it.off_p, it.n_p,
                   it.k_p, it.blocks, skips[a + 1:b],
                   *Models((it.n_p + (1 << it.k_p) - 1) >> it.k_p).arrays(), frame_bits[a:b])
    return b


# --------------------------------------------------------------- range choice
def _tight_ranges(L, ml):
    """Tightest range codes (imax, imin, pmax, pmin), (K,) each, covering the levels L (T, K)."""
    return tuple(_tight(np.ascontiguousarray(L), ml))


@numba.njit(cache=True, nogil=True)
def _tight(L, ml):
    T, K = L.shape
    out = np.zeros((4, K), np.int64)
    for pair in range(2):
        if pair == 0:
            t0, t1 = 0, min(T, 1)
        else:
            t0, t1 = 1, T
        if t1 <= t0:
            continue
        for k in range(K):
            hi, lo = 0, 0
            for t in range(t0, t1):
                hi = max(hi, L[t, k])
                lo = max(lo, -L[t, k])
            for r in range(32):
                out[2 * pair, k] += ml[k, r] < hi
                out[2 * pair + 1, k] += ml[k, r] < lo
    return out


def _default_ranges_where_covering(L, ml, defaults, markers):
    """The range policy of a plain coder: each of the four range sets the standard's defaults if
    they cover the levels L (T, K) of the segment, else the tightest covering codes."""
    tight = _tight_ranges(L, ml)
    return tuple(np.asarray(d if np.all(d >= tt) else tt, np.int64)
                 for d, tt in zip(np.asarray(defaults, np.int64).reshape(4, -1), tight))


def _choose_ranges(L, ml, defaults, markers):
    """Range codes (imax, imin, pmax, pmin), (K,) each, for the levels L (T, K) of one segment.

    Each of the four is_*_new_* flags either keeps the defaults (1 bit, if they cover the levels)
    or sends the tightest covering code of every FAP (1 + 5·K bits + markers, smaller alphabets).
    The encoder picks, for the I pair and for the P pair, the combination with the fewest bits:
    header bits plus the code length of the fresh adaptive models (`adaptive_bits`). Any choice
    is a valid stream (the decoder reads the ranges it is sent); costs within `TIE_BITS` of each
    other are a tie, kept by the first combination tried.
    """
    L = np.ascontiguousarray(L)
    out = _choose(L, ml, np.asarray(defaults, np.int64).reshape(4, -1), 5 * L.shape[1] + markers,
                  TIE_BITS)
    return tuple(out)


#: Range-choice costs (bits, float sums of log-gamma terms) closer than this are a tie: the
#: choice never hangs on the last bits of a floating-point sum.
TIE_BITS = 1e-6


@numba.njit(cache=True, nogil=True)
def _choose(L, ml, defaults, side_bits, tie):
    """(4, K) range codes with the fewest bits for the I pair (row 0 of L) and the P pair (rows 1:),
    each pair trying (new, new), (new, default), (default, new), (default, default) in this order
    (a later one must be cheaper by more than `tie` bits); a default is allowed only where it
    covers the levels."""
    T, K = L.shape
    tight = _tight(L, ml)
    out = np.empty((4, K), np.int64)
    codes = np.empty((2, K), np.int64)
    lo = np.empty(K, np.int64)
    n = np.empty(K, np.int64)
    bits_col = np.empty(K)
    for pair in range(2):
        lev = np.empty((K, 0), np.int64)
        if pair == 0:
            lev = L[:min(T, 1)].T.copy()
        elif T > 1:
            lev = np.sort(L[1:].T.copy())
        best = np.inf
        for combo in range(4):
            ok = True
            nnew = 0
            for j in range(2):
                r = 2 * pair + j
                if (combo >> (1 - j)) & 1:
                    for c in range(K):
                        if defaults[r, c] < tight[r, c]:
                            ok = False
                        codes[j, c] = defaults[r, c]
                else:
                    nnew += 1
                    for c in range(K):
                        codes[j, c] = tight[r, c]
            if not ok:
                continue
            for c in range(K):
                lo[c] = ml[c, codes[1, c]]
                n[c] = ml[c, codes[0, c]] + lo[c] + 1
            total = float(side_bits * nnew)
            if lev.shape[1]:
                _column_bits(lev, lo, n, bits_col)
                total += bits_col.sum()
            if total < best - tie:
                best = total
                out[2 * pair:2 * pair + 2] = codes
    return out


@numba.njit(cache=True, nogil=True)
def _column_bits(S, lo, n, out):
    """out[k] = code length (bits) of column k of S + lo[k] with a fresh adaptive model of n[k]
    symbols (see `adaptive_bits`); S (K, N): each column's symbols in increasing order (equal
    symbols adjacent, so their counts are runs)."""
    K, N = S.shape
    for c in range(K):
        k = 0
        while (n[c] + (1 << k) - 1) >> k > MAX_SYMBOLS:
            k += 1
        m = (n[c] + (1 << k) - 1) >> k
        acc = 0.0
        run = 0
        for t in range(N):
            run += 1
            if t == N - 1 or (S[c, t + 1] + lo[c]) >> k != (S[c, t] + lo[c]) >> k:
                acc += math.lgamma(run + 1)
                run = 0
        nats = math.lgamma(N + m) - math.lgamma(m) - acc
        out[c] = nats / math.log(2) + N * k


def adaptive_bits(symbols, n) -> np.ndarray:
    """Code length (bits) of each column of `symbols` (N, K) in 0..n_k−1 with a fresh adaptive
    model of n_k symbols (n: (K,) or one int; a 1-D `symbols` is one column).

    The model (frequencies start at 1, +1 per symbol) gives the sequence the probability
    Π c_j! (m − 1)! / (N + m − 1)! (m symbols, counts c_j); alphabets over MAX_SYMBOLS add k
    static low bits per symbol (`_split`). Halving at total 16383 is ignored (long segments only).
    """
    S = np.asarray(symbols, np.int64)
    S = S[:, None] if S.ndim == 1 else S
    N, K = S.shape
    n = np.ascontiguousarray(np.broadcast_to(np.asarray(n, np.int64), (K,)))
    out = np.zeros(K)
    if N:
        _column_bits(np.sort(S.T), np.zeros(K, np.int64), n, out)
    return out


# -------------------------------------------------------------------- decoder
def decode(data: bytes) -> DecodeResult:
    """Decode a .fba stream (ISO/IEC 14496-2 cl. 7.12, syntax cl. 6.2.10). Damage is reported in
    `warnings`; decoding resumes at the next I plane (the next fba_object_plane_start_code).

    Frame numbers are never counted across a loss: after damage they come from the I planes' time
    codes (__numbering.py); `lost_frames` counts the numbers missing, `estimated` flags numbers the
    time codes leave open. A segment behind a damaged start code is decoded all the same when its
    bits decode cleanly. FapStreamError when the data holds no start code or no decodable frame.
    """
    data = bytes(data)
    segs = segments(data)
    codes = [c for c, *_ in segs]
    if OBJECT_START not in codes and PLANE_START not in codes:
        raise FapStreamError("not an FBA stream (no fba_object_start_code 0x000001BA)")
    dec = _Decoder(data)
    if OBJECT_START not in codes:
        dec.warn("no fba_object_start_code 0x000001BA (damaged?); decoding the planes")
    ended = False
    for i, (code, off, bits, damaged) in enumerate(segs):
        end = segs[i + 1][1] if i + 1 < len(segs) else len(data)
        if code == PLANE_START:
            dec.segment(off, bits, damaged)
        elif code == SEQUENCE_END:
            ended = True
            break
        elif code == OBJECT_START:
            if len(bits) and not _only_stuffing(bits):
                dec.salvage(off + 4, end, f"byte {off + 4}: {end - off - 4} bytes after the "
                            "fba_object_start_code (a damaged plane start code?)")
        elif code is None:
            dec.salvage(0, end, f"{end} bytes before the first start code")
        elif code == -1:
            dec.loss(f"byte {off}: a start code cut by the end of the data")
        else:
            dec.salvage(off + 4, end, f"byte {off}: unknown start code 0x{code:08X}")
    if not ended:
        dec.warn("no sequence end code: the stream may have been cut after its last frame")
    return dec.result()


def _only_stuffing(bits) -> bool:
    return len(bits) < 8 and bool(np.all(bits == 1))


#: A plane segment holds at least this many bytes (an I header without frame rate or time code).
_MIN_SEGMENT = 6


class _Decoder:
    """Decodes segments into pieces (numbering.Piece), then numbers them (numbering.place)."""

    def __init__(self, data: bytes):
        self.data = data
        self.pieces: list[Piece] = []
        self.warnings: list[str] = []
        self.lost = False               # planes may have been lost since the last piece
        self.fps = None

    def warn(self, msg):
        self.warnings.append(msg)

    def loss(self, msg):
        self.warn(msg)
        self.lost = True

    def salvage(self, start, end, what):
        """Bytes start..end not behind a valid plane start code (a damaged one): decoded as a
        plane segment if they, or they less their first 1..4 bytes, decode cleanly to the end;
        else skipped, a loss if they could have held a plane."""
        arr = np.frombuffer(self.data, np.uint8)
        for b in range(start, min(start + 5, end)):
            bits, damaged = unprotect(np.unpackbits(arr[b:end]), 0)
            if damaged or len(bits) < 8 * _MIN_SEGMENT or not bits[0]:
                continue
            trial = _Decoder(self.data)
            trial.fps = self.fps
            if trial.segment(b, bits, False, strict=True):
                n = sum(len(p.rel) for p in trial.pieces)
                self.warn(f"{what}: the {n} frames after it decode cleanly and are kept")
                self.warnings += trial.warnings
                trial.pieces[0].after_loss = self.lost
                self.pieces += trial.pieces
                self.lost = False
                self.fps = self.fps or trial.fps
                return
        if end - start >= _MIN_SEGMENT:
            self.loss(f"{what}; skipped to the next start code")
        else:
            self.warn(f"{what}; ignored")

    def segment(self, off, bits, damaged, strict=False) -> bool:
        """Decode one plane segment (I planes, each followed by P planes) into pieces; on damage
        keep what decoded before it and warn. strict: keep nothing unless every plane decodes."""
        pos, found, err = 0, [], None
        mask = np.zeros(N_FAPS, np.bool_)
        ranges = np.zeros((4, N_FAPS), np.int64)
        while True:
            if found and not damaged and (pos == len(bits) or _only_stuffing(bits[pos:])):
                break
            status, pos, fr, sec, foff, has_fps, tcode, skip, q, new = read_i_header(
                bits, pos, mask, ranges, _GROUP, _GROUP_START)
            if not status:
                fps = fields_fps(fr, sec, foff) if has_fps else self.fps
                status = 26 if fps is None else 27 if fps <= 0 else 0
            if status:
                err = status
                break
            self.fps = self.fps or fps
            plan = _plan(mask, q)
            K = len(plan.cols)
            codes = np.where(np.array([(new >> (3 - j)) & 1 for j in range(4)], bool)[:, None],
                             ranges[:, :K], plan.defaults)
            it = _items(plan, codes)
            rec, sk, status, pos = self._planes(bits, damaged, pos, skip, it)
            if len(rec):
                found.append((off, skip, None if tcode < 0 else tcode, fps, it, rec, sk))
            if status == INTRA:
                continue
            if status != OK:
                err = status
            break
        if strict and (err is not None or not found):
            return False
        for p in found:
            self._add(*p)
        if err is not None and found:
            self.pieces[-1].damaged = True
        if err is not None:
            why = ERRORS.get(err) or ("start-code emulation (23 zero bits) inside a segment"
                                       if damaged else "unexpected end of data")
            n = sum(len(p[5]) for p in found)
            self.loss(f"damaged data in the segment at byte {off} (bit {pos} of it, after {n} "
                      f"decoded planes): {why}; resuming at the next I plane")
        return True

    def _planes(self, bits, damaged, pos, skip, it):
        """(reconstructed items (n, C), skips (n,), status, position) of the I plane at pos and
        the P planes after it (`planes.read_planes`, in chunks)."""
        models = Models((it.n_p + (1 << it.k_p) - 1) >> it.k_p)
        rv = np.zeros(it.n, np.int64)
        recs, sks, t, first = [], [], 0, skip
        while True:
            cap = max(16, min(1 << 15, (len(bits) - pos) // 4 + 2))
            rec = np.empty((cap, it.n), np.int64)
            sk = np.empty(cap, np.int64)
            status, m, pos = read_planes(bits, damaged, pos, first, t, it.n_i, it.k_i, it.off_i,
                                          it.n_p, it.k_p, it.off_p, it.step, it.top, it.blocks,
                                          *models.arrays(), rv, rec, sk)
            recs.append(rec[:m])
            sks.append(sk[:m])
            t += m
            first = -1
            if status != FULL:
                if len(recs) == 1:
                    return recs[0], sks[0], status, pos
                return np.concatenate(recs), np.concatenate(sks), status, pos

    def _add(self, off, skip, tcode, fps, it, rec, sk):
        n = len(rec)
        rel = np.cumsum(sk + 1) - (sk[0] + 1)
        vals = np.zeros((n, N_FAPS), np.int64)
        vals[:, it.cols] = rec[:, it.nvis + it.nexp:]
        vis = np.zeros((n, 4), np.int64)
        exp = np.zeros((n, 6), np.int64)
        if it.nvis:
            vis[:] = np.clip(rec[:, :4], 0, VISEME_MAX)
        if it.nexp:
            exp[:] = np.clip(rec[:, it.nvis:it.nvis + 6], 0, EXPRESSION_MAX)
        self.pieces.append(Piece(off, int(skip), tcode, rel, np.broadcast_to(it.mask, (n, N_FAPS)),
                                 vals, vis, exp, fps, self.lost))
        self.lost = False

    def result(self) -> DecodeResult:
        if not self.pieces:
            raise FapStreamError("no decodable frame in the FBA stream" +
                                 (f" ({self.warnings[0]})" if self.warnings else ""))
        fps = self._frame_rate()
        frames, estimated, unconfirmed, lost = place(self.pieces, self.warnings)
        keep = frames >= 0
        if not keep.any():
            raise FapStreamError(f"no decodable frame in the FBA stream ({self.warnings[-1]})")
        cat = lambda name: np.concatenate([getattr(p, name) for p in self.pieces])[keep]  # noqa: E731
        intra = np.concatenate([np.arange(len(p.rel)) == 0 for p in self.pieces])[keep]
        stream = FapStream(fps, frames[keep], cat("masks"), cat("vals"), cat("vis"), cat("exp"))
        return DecodeResult(stream, self.warnings, intra, estimated[keep], lost, unconfirmed[keep])

    def _frame_rate(self) -> float:
        """The frame rate most I planes carry (the others are damaged): set on every piece."""
        rates = [p.fps for p in self.pieces]
        fps = max(set(rates), key=lambda r: (rates.count(r), -rates.index(r)))
        odd = sum(abs(r - fps) > 1e-9 for r in rates)
        if odd:
            self.warn(f"{odd} I planes carry another frame rate than {fps:g} (damaged?); "
                      f"using {fps:g}")
            for p in self.pieces:
                p.fps = fps
        return fps
