"""The low-delay (predictive) FAP bitstream codec (.fba), as described in MPEG4_FAP.md.

Stream: fba_object_start_code, then per segment a byte-aligned fba_object_plane_start_code and one
I plane followed by P planes, then the sequence end code. I planes come first, on every mask
change, every `intra_period` frames, and where a P difference would leave the codable range.

Plane syntax (bits): is_intra(1) fba_paramset_mask(2)=01; I only: is_frame_rate(1)=1
frame_rate(8) seconds(4) frequency_offset(1), is_time_code(1)=1 hours(5) minutes(6) marker(1)
seconds(6); skip_frames(1) [+ 4-bit nibbles, 15 = add 15 and continue]; I only: fap_quant(5),
10 × (marker(1) fap_mask_type(2) [mask bits]), suggested_gender(1), coding_type(1)=0,
is_i_new_max/is_i_new_min/is_p_new_max/is_p_new_min (1 each, + a 5-bit range in units of 60 per
masked FAP 3..68, a marker bit before every 4th masked FAP of a group). Then the arithmetic-coded
blocks (arith.py), each flushed: viseme fields (FAP 1), expression fields (FAP 2), low-level FAPs.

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
- after damage, the frame number of the resynchronising I plane is estimated from its time code
  (exact when I planes fall on whole seconds).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.special import gammaln

from . import arith
from .bitstream import (OBJECT_START, PLANE_START, SEQUENCE_END, BitError, BitReader, BitWriter,
                        split_segments)
from .errors import FapStreamError
from .stream import FapStream
from .tables import EXPRESSION_MAX, FAPS, GROUPS, N_FAPS, VISEME_MAX

MAX_SYMBOLS = 1024
RANGE_UNIT = 60
_QP = np.array([f.qp for f in FAPS], np.int64)
_R_DEF_I = np.array([math.ceil((f.i_range or 0) / RANGE_UNIT) for f in FAPS], np.int64)
_R_DEF_P = np.array([math.ceil((f.p_range or 0) / RANGE_UNIT) for f in FAPS], np.int64)
_VIS_QUANT = (False, False, True, False)  # blend is quantised
_EXP_QUANT = (False, True, False, True, False, False)


@dataclass
class EncodeResult:
    data: bytes
    recon: FapStream
    frame_bits: np.ndarray  # (N,) bits of each plane (start codes and stuffing included)
    intra: np.ndarray  # (N,) bool, I planes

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


# --------------------------------------------------------------------- shared
def quantise(d, qstep):
    """Levels of integer array d with step qstep (array or int ≥ 1)."""
    a = np.abs(d)
    lev = (2 * a + qstep) // (2 * qstep)
    return np.where(2 * a <= qstep, 0, np.sign(d) * lev)


def max_levels(cols: np.ndarray, q: int) -> np.ndarray:
    """(K, 32) largest level for each range code 0..31 of FAP columns `cols`."""
    r = np.arange(32, dtype=np.int64) * RANGE_UNIT
    if q == 0:
        return r[None, :] * _QP[cols][:, None]
    return np.broadcast_to((r + q - 1) // q, (len(cols), 32)).copy()


def field_levels(top: int, q: int) -> int:
    """Largest level of a high-level field of maximum `top` quantised by q (0: exact)."""
    return top if q == 0 else (2 * top + q) // (2 * q)


def _split(n: int) -> int:
    """Low bits split off an alphabet of n symbols so the adaptive part has ≤ MAX_SYMBOLS."""
    k = 0
    while (n + (1 << k) - 1) >> k > MAX_SYMBOLS:
        k += 1
    return k


class _Coder:
    """Alphabets of one segment: per coded item (fields, then FAPs) min level and size for I and P."""

    def __init__(self, mask, q, ranges):
        self.mask, self.q = mask, q
        self.cols = np.flatnonzero(mask[2:]) + 2
        self.blocks = []  # (kind, offsets (n,), sizes I (n,), sizes P (n,))
        if mask[0]:
            self.blocks.append(("vis",) + self._fields(VISEME_MAX, _VIS_QUANT))
        if mask[1]:
            self.blocks.append(("exp",) + self._fields(EXPRESSION_MAX, _EXP_QUANT))
        if len(self.cols):
            ml = max_levels(self.cols, q)
            k = np.arange(len(self.cols))
            imax, imin, pmax, pmin = (ml[k, r] for r in ranges)
            self.blocks.append(("fap", (imin, pmin), imax + imin + 1, pmax + pmin + 1))

    def _fields(self, tops, quant):
        lv = np.array([field_levels(t, self.q) if qq else t for t, qq in zip(tops, quant)])
        pmin = lv + np.array(quant, int)
        return (np.zeros(len(lv), np.int64), pmin), lv + 1, 2 * pmin + 1

    def models(self, b, intra):
        kind, (imin, pmin), ni, npp = self.blocks[b]
        sizes = ni if intra else npp
        out = []
        for n in sizes.tolist():
            k = _split(n)
            out.append((arith.new_model((n + (1 << k) - 1) >> k), k))
        return out


def _flatten(models, syms):
    if all(k == 0 for _, k in models):
        return [m for m, _ in models], syms
    fm, fs = [], []
    for (m, k), s in zip(models, syms):
        fm.append(m)
        fs.append(s >> k)
        if k:
            fm.append(1 << k)
            fs.append(s & ((1 << k) - 1))
    return fm, fs


def _unflatten(models, syms):
    if all(k == 0 for _, k in models):
        return syms
    out, i = [], 0
    for _, k in models:
        if k:
            out.append((syms[i] << k) | syms[i + 1])
            i += 2
        else:
            out.append(syms[i])
            i += 1
    return out


def _flat_models(models):
    out = []
    for m, k in models:
        out.append(m)
        if k:
            out.append(1 << k)
    return out


def frame_rate_fields(fps: float) -> tuple[int, int, int]:
    """(frame_rate, seconds, frequency_offset) closest to fps: fps = (fr + s/16)·(1000/1001)^off."""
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


# -------------------------------------------------------------------- encoder
def encode(stream: FapStream, quant: int = 0, intra_period: int = 25, gender: int = 0) -> EncodeResult:
    """Code a FapStream; the result holds the bytes and the decoder's exact reconstruction."""
    if not 0 <= int(quant) <= 31:
        raise FapStreamError(f"fap_quant must be 0..31, got {quant}")
    if intra_period < 0:
        raise FapStreamError("intra period must be >= 0 (0: only when needed)")
    if stream.n_frames == 0:
        raise FapStreamError("cannot encode an empty FAP stream")
    q = int(quant)
    fr_fields = frame_rate_fields(stream.fps)
    fps = fields_fps(*fr_fields)
    n = stream.n_frames
    w = BitWriter()
    w.start_code(OBJECT_START)
    rec_vals = np.zeros((n, N_FAPS), np.int64)
    rec_vis = np.zeros((n, 4), np.int64)
    rec_exp = np.zeros((n, 6), np.int64)
    frame_bits = np.zeros(n, np.int64)
    intra = np.zeros(n, bool)
    changes = set(stream.mask_changes())
    a = 0
    while a < n:
        b = a + 1
        while b < n and b not in changes and (intra_period == 0 or b - a < intra_period):
            b += 1
        b = _encode_segment(w, stream, a, b, q, fr_fields, fps, gender, rec_vals, rec_vis, rec_exp,
                            frame_bits)
        intra[a] = True
        a = b
    w.start_code(SEQUENCE_END)
    recon = FapStream(fps, stream.frames.copy(), stream.masks.copy(), rec_vals,
                      np.clip(rec_vis, 0, VISEME_MAX), np.clip(rec_exp, 0, EXPRESSION_MAX),
                      stream.name, "2.1")
    return EncodeResult(w.to_bytes(), recon, frame_bits, intra)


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
    starts = [int(v) for v in starts]
    qs = [int(v) for v in np.broadcast_to(np.asarray(quant), (len(starts),))]
    if n == 0:
        raise FapStreamError("cannot encode an empty FAP stream")
    if not starts or starts[0] != 0 or any(b <= a for a, b in zip(starts, starts[1:])) or starts[-1] >= n:
        raise FapStreamError("I-plane frame indices must start at 0, increase and lie in the stream")
    if any(not 0 <= q <= 31 for q in qs):
        raise FapStreamError(f"fap_quant must be 0..31, got {qs}")
    if ranges not in ("adaptive", "default"):
        raise FapStreamError(f"ranges must be 'adaptive' or 'default', got {ranges!r}")
    choose = _choose_ranges if ranges == "adaptive" else _default_ranges_where_covering
    fr_fields = frame_rate_fields(stream.fps)
    fps = fields_fps(*fr_fields)
    w = BitWriter()
    w.start_code(OBJECT_START)
    rec_vals = np.zeros((n, N_FAPS), np.int64)
    rec_vis = np.zeros((n, 4), np.int64)
    rec_exp = np.zeros((n, 6), np.int64)
    frame_bits = np.zeros(n, np.int64)
    intra = np.zeros(n, bool)
    changes = set(stream.mask_changes())
    ends = starts[1:] + [n]
    a, j = 0, 0
    while a < n:
        while a >= ends[j]:
            j += 1
        b = a + 1
        while b < ends[j] and b not in changes:
            b += 1
        b = _encode_segment(w, stream, a, b, qs[j], fr_fields, fps, gender, rec_vals, rec_vis, rec_exp,
                            frame_bits, choose)
        intra[a] = True
        a = b
    w.start_code(SEQUENCE_END)
    recon = FapStream(fps, stream.frames.copy(), stream.masks.copy(), rec_vals,
                      np.clip(rec_vis, 0, VISEME_MAX), np.clip(rec_exp, 0, EXPRESSION_MAX),
                      stream.name, "2.1")
    return EncodeResult(w.to_bytes(), recon, frame_bits, intra)


def _closed_loop(X, qstep):
    """Levels (T, K) and reconstruction (T, K) of integer data X: I first row, P after."""
    T = len(X)
    L = np.empty_like(X)
    R = np.empty_like(X)
    if qstep is None:
        L[0] = X[0]
        L[1:] = np.diff(X, axis=0)
        return L, X.copy()
    r = quantise(X[0], qstep) * qstep
    L[0] = r // qstep
    R[0] = r
    for t in range(1, T):
        lv = quantise(X[t] - r, qstep)
        r = r + lv * qstep
        L[t] = lv
        R[t] = r
    return L, R


def _fields_loop(V, tops, quant, q):
    """Levels/reconstruction of high-level fields (T, F): raw fields exact, quantised ones by q."""
    L = np.empty_like(V)
    R = np.empty_like(V)
    for j, qq in enumerate(quant):
        if qq and q:
            L[:, j:j + 1], R[:, j:j + 1] = _closed_loop(V[:, j:j + 1], q)
        else:
            L[:, j:j + 1], R[:, j:j + 1] = _closed_loop(V[:, j:j + 1], None)
    return L, R


def _encode_segment(w, s, a, b, q, fr_fields, fps, gender, rec_vals, rec_vis, rec_exp, frame_bits,
                    choose=None):
    """Code frames a..b−1 (possibly fewer, returned) as one I plane and P planes; `choose`: the
    range policy (default `_choose_ranges`)."""
    mask = s.masks[a]
    cols = np.flatnonzero(mask[2:]) + 2
    qstep = _QP[cols] * q if q else None
    L, R = _closed_loop(s.values[a:b][:, cols], qstep)
    ml = max_levels(cols, q)
    top = ml[:, 31]
    if len(cols) and np.any(np.abs(L[0]) > top):
        j = int(np.argmax(np.abs(L[0]) > top))
        raise FapStreamError(f"frame {s.frames[a]}: FAP {cols[j] + 1} value {s.values[a, cols[j]]} "
                             f"is outside the codable range ±{RANGE_UNIT * 31}·QP")
    if len(cols) and b - a > 1:
        over = np.flatnonzero((np.abs(L[1:]) > top).any(1))
        if len(over):
            b = a + 1 + int(over[0])
            L, R = L[:b - a], R[:b - a]
    ranges = (choose or _choose_ranges)(L, ml, _default_ranges(cols), sum(_range_markers(cols)))
    LV = RV = LE = RE = None
    if mask[0]:
        LV, RV = _fields_loop(s.viseme[a:b], VISEME_MAX, _VIS_QUANT, q)
        rec_vis[a:b] = RV
    if mask[1]:
        LE, RE = _fields_loop(s.expression[a:b], EXPRESSION_MAX, _EXP_QUANT, q)
        rec_exp[a:b] = RE
    rec_vals[a:b, cols] = R
    coder = _Coder(mask, q, ranges)
    data = {"vis": LV, "exp": LE, "fap": L}
    syms = []
    for kind, (imin, pmin), _, _ in coder.blocks:
        lev = data[kind]
        sy = lev.copy()
        sy[0] += imin
        sy[1:] += pmin
        syms.append(sy.tolist())
    for t in range(b - a):
        i = a + t
        start = w.n_bits
        skip = int(s.frames[i] - (s.frames[i - 1] if i > 0 else -1) - 1)
        if t == 0:
            _write_i_header(w, s.frames[i], fps, fr_fields, skip, q, mask, gender, ranges, cols)
            models = [coder.models(k, True) for k in range(len(coder.blocks))]
        else:
            w.write(0, 1)
            w.write(1, 2)
            _write_skip(w, skip)
            if t == 1:
                models = [coder.models(k, False) for k in range(len(coder.blocks))]
        for k in range(len(coder.blocks)):
            fm, fs = _flatten(models[k], syms[k][t])
            w.write_bits(arith.encode_block(fm, fs))
        frame_bits[i] = w.n_bits - start
    return b


def _tight_ranges(L, ml):
    """Tightest range codes (imax, imin, pmax, pmin), (K,) each, covering the levels L (T, K)."""
    need = lambda lev: (ml < lev[:, None]).sum(1)  # noqa: E731
    out = []
    for lev in (L[:1], L[1:]):
        if lev.size == 0:
            out += [np.zeros(L.shape[1], np.int64)] * 2
            continue
        out += [need(np.maximum(lev.max(0), 0)), need(np.maximum(-lev.min(0), 0))]
    return tuple(out)


def _choose_ranges(L, ml, defaults, markers):
    """Range codes (imax, imin, pmax, pmin), (K,) each, for the levels L (T, K) of one segment.

    Each of the four is_*_new_* flags either keeps the defaults (1 bit, if they cover the levels)
    or sends the tightest covering code of every FAP (1 + 5·K bits + markers, smaller alphabets).
    The encoder picks, for the I pair and for the P pair, the combination with the fewest bits:
    header bits plus the exact code length of the fresh adaptive models (`adaptive_bits`).
    """
    K = L.shape[1]
    tight = _tight_ranges(L, ml)
    out = []
    for pair, lev in ((0, L[:1]), (1, L[1:])):
        t, d = tight[2 * pair:2 * pair + 2], defaults[2 * pair:2 * pair + 2]
        best = None
        for keep in ((False, False), (False, True), (True, False), (True, True)):
            if any(k and np.any(d[j] < t[j]) for j, k in enumerate(keep)):
                continue                                  # the default does not cover the levels
            codes = [d[j] if k else t[j] for j, k in enumerate(keep)]
            hi, lo = ml[np.arange(K), codes[0]], ml[np.arange(K), codes[1]]
            bits = (5 * K + markers) * keep.count(False)
            bits += float(adaptive_bits(lev + lo, hi + lo + 1).sum())
            if best is None or bits < best[0]:
                best = (bits, codes)
        out += best[1]
    return tuple(np.asarray(c, np.int64) for c in out)


def _default_ranges_where_covering(L, ml, defaults, markers):
    """The range policy of a plain coder: each of the four range sets the standard's defaults if
    they cover the levels L (T, K) of the segment, else the tightest covering codes."""
    tight = _tight_ranges(L, ml)
    return tuple(np.asarray(d if np.all(d >= t) else t, np.int64) for d, t in zip(defaults, tight))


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
    n = np.broadcast_to(np.asarray(n, np.int64), (K,))
    k = np.zeros(K, np.int64)                                  # low bits split off, as `_split`
    m = n.copy()
    while np.any(m > MAX_SYMBOLS):
        k += m > MAX_SYMBOLS
        m = (n + (1 << k) - 1) >> k
    if N == 0:
        return np.zeros(K)
    stride = int(m.max()) + 1                                  # one key range per column
    key, counts = np.unique(np.arange(K) * stride + (S >> k), return_counts=True)
    per_col = np.bincount(key // stride, gammaln(counts + 1.0), minlength=K)
    nats = gammaln(N + m) - gammaln(m) - per_col
    return nats / math.log(2) + N * k


def _write_skip(w, skip):
    if skip <= 0:
        w.write(0, 1)
        return
    w.write(1, 1)
    while skip >= 15:
        w.write(15, 4)
        skip -= 15
    w.write(skip, 4)


def _write_i_header(w, frame, fps, fr_fields, skip, q, mask, gender, ranges, cols):
    w.start_code(PLANE_START)
    w.write(1, 1)
    w.write(1, 2)
    w.write(1, 1)
    fr, sec, off = fr_fields
    w.write(fr, 8), w.write(sec, 4), w.write(off, 1)
    w.write(1, 1)
    t = int(frame // fps) if fps > 0 else 0
    w.write((t // 3600) % 32, 5), w.write((t // 60) % 60, 6), w.write(1, 1), w.write(t % 60, 6)
    _write_skip(w, skip)
    w.write(q, 5)
    for g in range(1, 11):
        bits = [bool(mask[f - 1]) for f in GROUPS[g]]
        w.write(1, 1)
        if not any(bits):
            w.write(0, 2)
        elif all(bits):
            w.write(3, 2)
        else:
            w.write(1, 2)
            w.write_bits("".join("1" if x else "0" for x in bits))
    w.write(gender & 1, 1)
    w.write(0, 1)
    defaults = _default_ranges(cols)
    for r, d in zip(ranges, defaults):
        if np.array_equal(r, d):
            w.write(0, 1)
            continue
        w.write(1, 1)
        _write_ranges(w, cols, r)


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


def _write_ranges(w, cols, r):
    for mk, v in zip(_range_markers(cols), r.tolist()):
        if mk:
            w.write(1, 1)
        w.write(v, 5)


# -------------------------------------------------------------------- decoder
def decode(data: bytes) -> DecodeResult:
    """Decode a .fba stream. Damage is reported in `warnings`; decoding resumes at the next I plane.

    FapStreamError when the data holds no fba_object_start_code or no decodable frame.
    """
    segs = split_segments(bytes(data))
    if not any(c == OBJECT_START for c, _, _ in segs):
        raise FapStreamError("not an FBA stream (no fba_object_start_code 0x000001BA)")
    st = _DecState()
    for code, off, bits in segs:
        if code == PLANE_START:
            st.segment(off, bits)
        elif code == SEQUENCE_END:
            break
        elif code == OBJECT_START or (code is None and not bits):
            continue
        elif code is None:
            st.warn(f"ignored {len(bits) // 8} bytes before the first start code")
        else:
            st.lost = True
            st.warn(f"byte {off}: unknown start code 0x{code:08X}; skipped to the next start code")
    if not st.frames:
        raise FapStreamError("no decodable frame in the FBA stream" +
                             (f" ({st.warnings[0]})" if st.warnings else ""))
    n = len(st.frames)
    order = np.argsort(np.array(st.frames), kind="stable")
    frames = np.array(st.frames)[order]
    keep = np.concatenate([[True], np.diff(frames) > 0])
    if not keep.all():
        st.warn("repeated frame numbers after resynchronisation were dropped")
    sel = order[keep]
    stream = FapStream(st.fps, frames[keep], np.array(st.masks)[sel], np.array(st.vals).reshape(n, N_FAPS)[sel],
                       np.array(st.vis).reshape(n, 4)[sel], np.array(st.exp).reshape(n, 6)[sel])
    return DecodeResult(stream, st.warnings, np.array(st.intra)[sel])


class _DecState:
    def __init__(self):
        self.frames, self.masks, self.vals, self.vis, self.exp, self.intra = [], [], [], [], [], []
        self.warnings: list[str] = []
        self.fps = None
        self.prev = -1
        self.lost = False  # frames may have been lost since self.prev

    def warn(self, msg):
        self.warnings.append(msg)

    def segment(self, off, bits):
        r = BitReader(bits)
        ctx = None
        count = 0
        try:
            while r.left and not r.only_stuffing_left():
                ctx = self._plane(r, ctx)
                count += 1
        except (BitError, IndexError, ValueError) as e:
            where = f"frame {self.prev}" if count else "its first plane"
            self.lost = True
            self.warn(f"damaged data in the segment at byte {off} (bit {r.pos} of it, after "
                      f"{where}): {e}; resuming at the next I plane")

    def _plane(self, r, ctx):
        intra = r.read(1)
        if r.read(2) != 1:
            raise BitError("fba_paramset_mask is not 'FAPs only'")
        if intra:
            fps, tcode = self._i_fields(r)
        elif ctx is None:
            raise BitError("P plane without a preceding I plane")
        skip = self._skip(r)
        if intra:
            ctx = self._i_header(r, fps)
            frame = self.prev + 1 + skip
            if self.lost and tcode is not None:
                frame = max(self.prev + 1, math.ceil(tcode * ctx["fps"] - 1e-9))
                self.warn(f"resynchronised at an I plane, frame number {frame} estimated from "
                          "its time code")
            self.lost = False
        else:
            frame = self.prev + 1 + skip
        if frame > 2 ** 31:
            raise BitError("frame number out of range")
        coder, q = ctx["coder"], ctx["q"]
        if intra:
            ctx["models"] = [coder.models(k, True) for k in range(len(coder.blocks))]
        elif ctx["t"] == 1:
            ctx["models"] = [coder.models(k, False) for k in range(len(coder.blocks))]
        padded = r.bits + "0" * arith.PREREAD
        out = {}
        for k, (kind, (imin, pmin), ni, npp) in enumerate(coder.blocks):
            models = ctx["models"][k]
            sy, pos = arith.decode_block(padded, r.pos, _flat_models(models))
            if pos > len(r.bits):
                raise BitError("unexpected end of data")
            r.pos = pos
            sy = np.array(_unflatten(models, sy), np.int64)
            if np.any(sy >= (ni if intra else npp)):
                raise BitError("decoded symbol outside its range")
            out[kind] = sy - (imin if intra else pmin)
        ctx["t"] += 1
        self._reconstruct(ctx, out, intra, q)
        self.frames.append(frame)
        self.prev = frame
        self.intra.append(bool(intra))
        if self.fps is None:
            self.fps = ctx["fps"]
        return ctx

    def _reconstruct(self, ctx, out, intra, q):
        mask, coder = ctx["mask"], ctx["coder"]
        cols = coder.cols
        vals = np.zeros(N_FAPS, np.int64)
        vis = np.zeros(4, np.int64)
        exp = np.zeros(6, np.int64)
        if len(cols):
            qstep = _QP[cols] * q if q else 1
            lev = out["fap"]
            ctx["rv"] = lev * qstep if intra else ctx["rv"] + lev * qstep
            vals[cols] = ctx["rv"]
        for key, tops, quant, dst in (("vis", VISEME_MAX, _VIS_QUANT, vis),
                                      ("exp", EXPRESSION_MAX, _EXP_QUANT, exp)):
            if key not in out:
                continue
            step = np.array([q if (qq and q) else 1 for qq in quant])
            lev = out[key]
            ctx[key] = lev * step if intra else ctx[key] + lev * step
            raw = ~np.array(quant) | (q == 0)
            if np.any(raw & ((ctx[key] < 0) | (ctx[key] > np.array(tops)))):
                raise BitError(f"decoded {key} field out of range")
            dst[:] = np.clip(ctx[key], 0, tops)
        self.masks.append(mask.copy())
        self.vals.append(vals)
        self.vis.append(vis)
        self.exp.append(exp)

    def _i_fields(self, r):
        fps = None
        if r.read(1):
            fr, sec, off = r.read(8), r.read(4), r.read(1)
            fps = fields_fps(fr, sec, off)
            if fps <= 0:
                raise BitError("frame rate 0")
        tcode = None
        if r.read(1):
            h, m = r.read(5), r.read(6)
            if not r.read(1):
                raise BitError("missing marker bit in the time code")
            sec = r.read(6)
            if m > 59 or sec > 59:
                raise BitError("invalid time code")
            tcode = h * 3600 + m * 60 + sec
        return fps, tcode

    @staticmethod
    def _skip(r):
        if not r.read(1):
            return 0
        total = 0
        while True:
            v = r.read(4)
            total += v
            if v != 15:
                return total

    def _i_header(self, r, fps):
        if fps is None:
            fps = self.fps
        if fps is None:
            raise BitError("first I plane carries no frame rate")
        if self.fps is not None and abs(fps - self.fps) > 1e-9:
            self.warn(f"frame rate changes from {self.fps} to {fps}; keeping {self.fps}")
        q = r.read(5)
        mask = np.zeros(N_FAPS, bool)
        for g in range(1, 11):
            if not r.read(1):
                raise BitError(f"missing marker bit before the mask of group {g}")
            mt = r.read(2)
            ids = np.array(GROUPS[g]) - 1
            if mt == 3:
                mask[ids] = True
            elif mt:
                mask[ids] = [bool(r.read(1)) for _ in ids]
        r.read(1)  # suggested_gender
        if r.read(1):
            raise BitError("DCT coding (coding_type 1) is not supported")
        cols = np.flatnonzero(mask[2:]) + 2
        ranges = list(_default_ranges(cols))
        marks = _range_markers(cols)
        for j in range(4):
            if r.read(1):
                vals = []
                for mk in marks:
                    if mk and not r.read(1):
                        raise BitError("missing marker bit in the ranges")
                    vals.append(r.read(5))
                ranges[j] = np.array(vals, np.int64)
        return {"fps": fps, "q": q, "mask": mask, "coder": _Coder(mask, q, ranges), "t": 0}
