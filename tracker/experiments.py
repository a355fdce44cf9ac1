"""The paper's experiments: rate–distortion of coded FAPs (Fig. 7) and cross-clone playback (Fig. 6).

Rate–distortion (`rate_distortion`): from per-frame parameters P of a clone (ground truth or a
track), the original stream is the integer FAP stream of every speech FAP the clone realises
(`tracker.fap.params.realised_faps`: 33 for `default` and `other`, 36 with the head rotation
FAPs 48–50, as many as the paper's clone). For each
fap_quant of the standard's whole range 1–31, the low-delay codec codes and `decode` decodes:
- "reference"  (a): all realised FAPs coded, the decoded values used as they are;
- "regularised" (b): the same bitstream interpreted by eq. 2 with the clone (every FAP regenerated);
- "subset26" / "subset8" / "subset6" (c): only those FAPs coded (groups 2 + 8; the paper's 3, 14,
  16, 17, 51–54; `subset6`: the 6 of the paper's 8 whose rows of A are best conditioned), the other
  FAPs extrapolated by the clone (eq. 2).
PSNR (`tracker.fap.psnr.fap_psnr`) is always measured on all realised FAPs against the original.
Bit rate: total bits of the .fba bitstream / duration (start codes and headers included).
Issue 14 adds `MODEL_CURVES` (`SPECS`: coder × coded FAPs × decoder): the plain-range coder, the
temporal regularisation of `tracker.fap.smoothing`, and the model-aware encoder of
`tracker.fap.model_coding` on the paper's 8 and on `rd_subset`'s 8, with skip_frames and
per-segment fap_quant; every stream is decoded by the plain `decode`.

Cross-clone (`cross_clone`): the stream of one clone (coded, decoded) interpreted by eq. 2 with
each clone; at bilabial closures the inner-lip gap (FP 2.2.y − 2.3.y, mm) must stay < 1 mm on
both, while each clone keeps its own lip placement (upper-lip advance 8.1.z − 8.2.z and mouth
width 8.3.x − 8.4.x of its own morphology).
"""
from __future__ import annotations

import csv
import io
import itertools
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from render.errors import FapcloneError
from render.files import atomic_write, write_json
from render.overlay import side_by_side

from tracker.fap.codec import adaptive_bits, decode, encode, encode_segments
from tracker.fap.interpret import Interpreter
from tracker.fap.model_coding import MAX_SKIP, ModelOptions, encode_model, encode_model_rates
from tracker.fap.params import fap_matrix, realised_faps, stream_from_params
from tracker.fap.psnr import fap_psnr, psnr_arrays
from tracker.fap.smoothing import Decoder, interpret_decoded
from tracker.fap.tables import FAPS, LIP_FAPS, PAPER_8_FAPS
from tracker.rig.synth import SynthError, SynthOptions, is_bilabial, plan, rig
from tracker.tracking.sequence import Track, TrackError

#: The standard's whole fap_quant range (0 is lossless).
QUANTS = tuple(range(1, 32))
#: PSNR level of the paper's bit-rate comparison, dB.
TARGET_DB = 30.0
#: The seed's five curves (Fig. 7), in plot order.
CURVES = ("reference", "regularised", "subset26", "subset8", "subset6")
#: The curves of issue 14 (model-aware encoder, temporal regularisation, plain-range reference).
MODEL_CURVES = ("reference_plain", "subset8_plain", "regularised_kalman", "regularised_smoother",
                "subset8_smoother", "model8", "model8_skip", "best8", "best8_hold", "best8_skip", "best8_rate")
ALL_CURVES = CURVES + MODEL_CURVES
#: Look-ahead (frames) of the fixed-lag smoother curves (as good as the whole-stream RTS: 39.40
#: vs 39.39 dB on the 33-FAP stream at fap_quant 16).
SMOOTHER_LAG = 3
#: Seed of the synthetic speech on which the encoder's choices are made (subset `best8`; the
#: skip weight and the dynamics' defaults were fitted on it too), never the scored trajectory
#: unless asked for (--seed 1).
TRAIN_SEED = 1
_EQ2 = Decoder()
_LINEAR = Decoder("eq2", fill="linear")


@dataclass(frozen=True)
class CurveSpec:
    """How a curve's bitstreams are made and read.

    coder: "classic" (`codec.encode`, adaptive ranges), "plain" (default ranges, the 2002-style
    coder, `codec.encode_segments(ranges="default")`), "model" (`model_coding.encode_model`, one
    fap_quant) or "model_rate" (`model_coding.encode_model_rates`: per-segment fap_quant, at the
    rates of the "model" curve of the same FAPs as targets);
    subset: key of the coded FAPs in `subsets`; decoder: None (decoded values as they are) or a
    `smoothing.Decoder`; max_skip: frames the model-aware encoder may skip in a row.
    """
    coder: str
    subset: str
    decoder: Decoder | None
    max_skip: int = 0

    @property
    def fill(self) -> str:
        """How the decoder fills skipped frames (what the model-aware encoder plans for)."""
        return self.decoder.fill if self.decoder is not None and self.decoder.kind == "eq2" else "linear"

    @property
    def bitstreams(self) -> tuple:
        return (self.coder, self.subset, self.max_skip, self.fill)


SPECS = {
    "reference": CurveSpec("classic", "reference", None),
    "regularised": CurveSpec("classic", "reference", _EQ2),
    "subset26": CurveSpec("classic", "subset26", _EQ2),
    "subset8": CurveSpec("classic", "subset8", _EQ2),
    "subset6": CurveSpec("classic", "subset6", _EQ2),
    "reference_plain": CurveSpec("plain", "reference", None),
    "subset8_plain": CurveSpec("plain", "subset8", _EQ2),
    "regularised_kalman": CurveSpec("classic", "reference", Decoder("kalman", lag=0)),
    "regularised_smoother": CurveSpec("classic", "reference", Decoder("kalman", lag=SMOOTHER_LAG)),
    "subset8_smoother": CurveSpec("classic", "subset8", Decoder("kalman", lag=SMOOTHER_LAG)),
    "model8": CurveSpec("model", "subset8", _EQ2),
    "model8_skip": CurveSpec("model", "subset8", _LINEAR, MAX_SKIP),
    "best8": CurveSpec("model", "best8", _EQ2),
    "best8_hold": CurveSpec("model", "best8", _EQ2, MAX_SKIP),
    "best8_skip": CurveSpec("model", "best8", _LINEAR, MAX_SKIP),
    "best8_rate": CurveSpec("model_rate", "best8", _LINEAR, MAX_SKIP),
}


class ExperimentError(FapcloneError):
    """Bad input to an experiment."""


# ------------------------------------------------------------------ inputs
def synthetic_params(clone, seconds: float = 36.0, seed: int = 0, fps: float = 25.0) -> Track:
    """The ground-truth trajectory a synthetic recording of `clone` would have (no rendering).

    Returns:
        Track: P (F, p), rotation (F, 3), translation (F, 3), fps, the phones (`closures_of`: the
        bilabial closures), source (a description).
    """
    opt = SynthOptions(seconds=seconds, seed=seed, fps=fps)
    rec = plan(clone, opt)
    return Track(P=rec.P, rotation=rec.rotation, translation=rec.translation, fps=float(fps), clone=clone.name,
                 phones=tuple((str(p[0]), int(p[1]), int(p[2])) for p in rec.phones),
                 source=f"synthetic trajectory of {clone.name!r} ({seconds:g} s, seed {seed})")


def closure_frames(labels, spans) -> np.ndarray:
    """(K,) sorted frame indices held by bilabial phones; labels (N,), spans (N, 2) first/last."""
    out = [np.arange(int(a), int(b) + 1) for lab, (a, b) in zip(labels, spans) if is_bilabial(str(lab))]
    return np.unique(np.concatenate(out)) if out else np.zeros(0, np.int64)


def closures_of(track: Track) -> np.ndarray:
    """(K,) the frames of a sequence's bilabial closures (`closure_frames` of its phones; empty
    without phones)."""
    return closure_frames([p[0] for p in track.phones], [p[1:] for p in track.phones])


def load_params(path, clone) -> Track:
    """P and what goes with it from a groundtruth.npz (tracker.rig.synth) or a track .npz (the tracker)
    (`Track.load`: P required, rotation None when absent), checked for the clone: at least 2 frames of
    its p parameters. ExperimentError naming the file."""
    try:
        t = Track.load(path, require=("P",), what="input")
    except TrackError as e:
        raise ExperimentError(str(e).replace("input lacks P", "no 'P' array (a groundtruth.npz or track .npz "
                                                                "holds one)")) from None
    if t.n_params != clone.n_params or t.n_frames < 2:
        raise ExperimentError(f"{path}: P must be finite (F >= 2, {clone.n_params}) for clone "
                              f"{clone.name!r}, got {t.P.shape}")
    return t


# ----------------------------------------------------------- FAP subsets
def best_subset(clone, candidates=PAPER_8_FAPS, k: int = 6) -> list[int]:
    """The k of `candidates` whose rows of the clone's FAP matrix A are best conditioned
    (smallest σ_max/σ_min), ties to the lexicographically first."""
    A = fap_matrix(clone)
    best, best_c = None, np.inf
    for S in itertools.combinations(sorted(candidates), k):
        s = np.linalg.svd(A[np.array(S) - 1], compute_uv=False)
        c = s[0] / s[-1] if s[-1] > 0 else np.inf
        if c < best_c:
            best, best_c = list(S), c
    if best is None:
        raise ExperimentError(f"no {k} of FAPs {list(candidates)} determine the {clone.n_params} parameters")
    return best


def subsets(clone, best8: list[int] | None = None) -> dict[str, list[int]]:
    """Coded FAPs of each curve: realised speech FAPs, groups 2 + 8, the paper's 8, `best_subset`
    (and `best8`, e.g. from `rd_subset`, when given)."""
    out = {"reference": realised_faps(clone), "regularised": realised_faps(clone),
           "subset26": list(LIP_FAPS), "subset8": list(PAPER_8_FAPS), "subset6": best_subset(clone)}
    if best8 is not None:
        out["best8"] = sorted(int(f) for f in best8)
    return out


def rd_subset(clone, P: np.ndarray, fps: float = 25.0, intra_period: int = 50, quants=QUANTS,
              start=PAPER_8_FAPS) -> list[int]:
    """The len(start) realised FAPs that reach TARGET_DB at the lowest rate when coded by the
    classic coder and interpreted by eq. 2 (trajectory P (F, p) of the clone): a swap local
    search from `start`.

    Exact per-FAP reconstructions come from one classic encoding of every realised FAP per
    fap_quant (the closed loop is per FAP); each FAP's rate is the exact code length of its
    levels with fresh adaptive models per segment (`codec.adaptive_bits`, tightest ranges, + 10
    bits of range side information per segment and the I symbol), so the rate of a subset is
    the sum over its FAPs (headers, common to all subsets of one size, left out).
    """
    measured = np.array(realised_faps(clone))
    start = sorted(int(f) for f in start)
    if not set(start) <= set(measured.tolist()):
        raise ExperimentError(f"start subset {start} holds FAPs clone {clone.name!r} does not realise")
    it = Interpreter(clone)
    Am = it.A[measured - 1]
    ref = stream_from_params(clone, P, None, fps, measured.tolist(), clone.name)
    F = ref.values[:, measured - 1].astype(np.float64)
    qp = np.array([FAPS[f - 1].qp for f in measured])
    recon, bits = [], []
    for q in quants:
        res = encode(ref, q, intra_period)
        R = res.recon.values[:, measured - 1]
        seg = np.cumsum(res.intra) - 1
        b = np.zeros(len(measured))
        for k in range(int(seg[-1]) + 1):
            L = R[seg == k] // (qp * q)
            d = np.diff(L, axis=0)
            b += 10 + np.log2(2 * np.abs(L[0]) + 2)
            if len(d):
                b += adaptive_bits(d - d.min(0), d.max(0) - d.min(0) + 1)
        recon.append(R)
        bits.append(b)
    seconds = len(P) / fps

    def rate(S):
        idx = np.searchsorted(measured, S)
        cols, G, c, _ = it.solver(np.isin(np.arange(1, 69), S))
        ps = []
        for R in recon:
            Ph = np.clip(R[:, idx] @ G.T + c, it.lo, it.hi)
            ps.append(float(np.nanmean(psnr_arrays(F, np.rint(Ph @ Am.T)))))
        v, _ = kbps_at(np.array(bits)[:, idx].sum(1) / seconds / 1000.0, ps)
        return np.inf if v is None else v

    best, best_v = start, rate(start)
    while True:
        cands = [sorted([x for x in best if x != o] + [int(i)]) for o in best for i in measured if i not in best]
        vals = [rate(S) for S in cands]
        k = int(np.argmin(vals))
        if vals[k] >= best_v - 1e-9:
            return best
        best, best_v = cands[k], vals[k]


# --------------------------------------------------------- rate–distortion
def kbps_at(kbps, psnr, level: float = TARGET_DB) -> tuple[float | None, bool]:
    """(lowest bit rate at which the curve is ≥ level, whole-curve-above flag).

    The points are taken in order of bit rate; where the curve crosses `level` between two
    points the rate is linearly interpolated. When every point is ≥ level the lowest measured rate
    is returned (an upper bound) with the flag set; None when no point reaches level.
    """
    k = np.asarray(kbps, np.float64)
    p = np.asarray(psnr, np.float64)
    o = np.argsort(k, kind="stable")
    k, p = k[o], p[o]
    ok = np.flatnonzero(p >= level)
    if len(ok) == 0:
        return None, False
    i = int(ok[0])
    if i == 0:
        return float(k[0]), bool(np.all(p >= level))
    t = (level - p[i - 1]) / (p[i] - p[i - 1])
    return float(k[i - 1] + t * (k[i] - k[i - 1])), False


def rate_distortion(clone, P: np.ndarray, fps: float = 25.0, quants=QUANTS, intra_period: int = 25,
                    on_progress=None, curves=CURVES, best8: list[int] | None = None) -> dict:
    """Bit rate vs FAP PSNR of every curve (see the module docstring and `SPECS`).

    Args:
        P: (F, p) parameters of `clone`; quants: fap_quant values (1..31);
        on_progress: optional callable(done, total) called after each coded bitstream;
        curves: names from ALL_CURVES (the seed's five by default; "reference", the baseline of
            the gains, and best8_skip, the rate targets of best8_rate, are added when missing);
        best8: the FAPs of the best8 curves (default: `rd_subset` on the clone's synthetic speech
            of seed TRAIN_SEED, or on P itself when the clone has no capture visemes).
    Returns:
        JSON-ready dict: measured_faps, subsets, frames, fps, intra_period, curves {name: {faps,
        fap_quant, kbps, psnr_db}}, regularization_gain_db (per quant), regularization_gain_db_median,
        kbps_at_30db {name: kbps | None}, above_30db_everywhere {name: bool}, per_curve {name:
        {kbps_at_30db, regularization_gain_db_median (vs reference at equal rate),
        temporal_gain_db_median (vs the same bitstreams without the temporal filter), intra_period,
        coder, decoder, lookahead_frames, low_delay, n_coded_faps, sent_fraction}}, ratios_at_30db.
    """
    P = np.atleast_2d(np.asarray(P, np.float64))
    quants = [int(q) for q in quants]
    if not quants or any(not 1 <= q <= 31 for q in quants):
        raise ExperimentError(f"fap_quant values must be in 1..31, got {quants}")
    curves = list(curves)
    unknown = [c for c in curves if c not in SPECS]
    if unknown or not curves:
        raise ExperimentError(f"unknown curve(s) {unknown}; choose from {', '.join(ALL_CURVES)}")
    if "reference" not in curves:                               # the baseline of every gain
        curves = ["reference"] + curves
    if "best8_rate" in curves and "best8_skip" not in curves:
        curves = curves + ["best8_skip"]
    curves = [c for c in ALL_CURVES if c in curves]
    measured = realised_faps(clone)
    ref = stream_from_params(clone, P, None, fps, measured, clone.name)
    interp = Interpreter(clone)
    needs_best8 = any(SPECS[c].subset == "best8" for c in curves)
    best8_source = None
    if needs_best8 and best8 is None:
        best8, best8_source = _train_best8(clone, P, fps, intra_period)
    elif needs_best8:
        best8_source = "given"
    sets = subsets(clone, best8 if needs_best8 else None)
    out_curves = {n: {"faps": sets[SPECS[n].subset], "fap_quant": quants, "kbps": [], "psnr_db": []}
                  for n in curves}
    extra = {n: {"lookahead": [], "sent": []} for n in curves}
    groups: dict[tuple, list[str]] = {}
    for n in curves:
        groups.setdefault(SPECS[n].bitstreams, []).append(n)
    done, total = 0, len(groups) * len(quants)
    for (coder, subset, max_skip, fill), names in groups.items():
        faps = sets[subset]
        stream = ref if subset == "reference" else stream_from_params(clone, P, None, fps, faps, clone.name)
        coded = _rate_controlled(clone, P, fps, faps, intra_period, max_skip, fill, out_curves, subset) \
            if coder == "model_rate" else None
        for k, q in enumerate(quants):
            if coded is None:
                data, rate = _code(coder, clone, P, fps, stream, faps, q, intra_period, max_skip, fill)
            else:
                data, rate = coded[k].data, coded[k].kbps
            res = decode(data)
            for n in names:
                test, look = _interpreted(interp, res, SPECS[n].decoder, len(P))
                out_curves[n]["kbps"].append(round(rate, 6))
                out_curves[n]["psnr_db"].append(round(fap_psnr(ref, test, measured)[0], 4))
                extra[n]["lookahead"].append(look)
                extra[n]["sent"].append(res.stream.n_frames / len(P))
            done += 1
            if on_progress is not None:
                on_progress(done, total)
    at = {n: kbps_at(c["kbps"], c["psnr_db"]) for n, c in out_curves.items()}
    out = {"clone": clone.name, "measured_faps": measured, "n_measured_faps": len(measured),
           "subsets": {n: sets[SPECS[n].subset] for n in curves if n not in ("reference", "regularised")},
           "frames": len(P), "fps": fps, "seconds": len(P) / fps, "intra_period": intra_period,
           "target_db": TARGET_DB,
           "kbps_at_30db": {n: (None if v is None else round(v, 4)) for n, (v, _) in at.items()},
           "above_30db_everywhere": {n: f for n, (_, f) in at.items()}}
    if "regularised" in out_curves:
        gain = np.subtract(out_curves["regularised"]["psnr_db"], out_curves["reference"]["psnr_db"])
        out["regularization_gain_db"] = [round(float(g), 4) for g in gain]
        out["regularization_gain_db_median"] = round(float(np.median(gain)), 4)
    if "subset8" in at and "reference" in at:
        out["ratio_subset8_to_reference_at_30db"] = _ratio(at["subset8"][0], at["reference"][0])
    if best8_source is not None:
        out["best8_selected_on"] = best8_source
    out["per_curve"] = {n: _curve_summary(n, out_curves, at, extra[n], intra_period) for n in curves}
    out["ratios_at_30db"] = {f"{a}/{b}": _ratio(at[a][0], at[b][0])
                             for a in curves for b in ("reference", "reference_plain")
                             if b in at and a != b and len(out_curves[a]["faps"]) <= 8}
    out["curves"] = out_curves
    return out


def _train_best8(clone, P, fps, intra_period):
    """`rd_subset` on the clone's synthetic speech of seed TRAIN_SEED (36 s), else on P."""
    try:
        train = synthetic_params(clone, 36.0, TRAIN_SEED, fps).P
        where = f"synthetic speech of {clone.name!r}, seed {TRAIN_SEED} (36 s)"
    except SynthError:
        train, where = P, "the scored input itself (the clone has no capture visemes)"
    return rd_subset(clone, train, fps, intra_period), where


def _rate_controlled(clone, P, fps, faps, intra_period, max_skip, fill, curves, subset):
    """Per-segment fap_quant streams at the rates of the uniform model-aware curve of the same
    FAPs and skip setting (computed before it in curve order)."""
    twin = next(n for n in MODEL_CURVES if SPECS[n].bitstreams == ("model", subset, max_skip, fill))
    if twin not in curves:
        raise ExperimentError(f"curve {twin} is needed for its rate-controlled twin")
    targets = [k + 1e-6 for k in curves[twin]["kbps"]]         # undo their rounding to 6 decimals
    return encode_model_rates(P, clone, faps, targets, fps,
                              ModelOptions(intra_period=intra_period, max_skip=max_skip, fill=fill))


def _code(coder, clone, P, fps, stream, faps, q, intra_period, max_skip, fill) -> tuple[bytes, float]:
    """(bitstream, kbit/s) of one curve point."""
    if coder == "model":
        r = encode_model(P, clone, faps, fps, ModelOptions(q, intra_period, max_skip, fill=fill))
        return r.data, r.kbps
    if coder == "plain":
        starts = range(0, stream.n_frames, intra_period) if intra_period else [0]
        r = encode_segments(stream, q, starts, ranges="default")
    else:
        r = encode(stream, q, intra_period)
    return r.data, r.kbps(fps)


def _interpreted(interp, res, decoder, n_frames):
    """(test stream, look-ahead frames) of a decoded bitstream `res` read by `decoder`."""
    if decoder is None:
        return res.stream, 0
    full = res.stream.n_frames == n_frames
    if decoder == _EQ2 and full:
        return interp.interpret_stream(res.stream)[0], 0          # the seed's decoder, as it was
    test, _ = interpret_decoded(interp, res.stream, decoder, res.intra, n_frames - 1)
    return test, decoder.lookahead(res.stream.frames)


def _gain_at_equal_rate(c, r) -> float | None:
    """Median over the points of curve c of PSNR_c − PSNR_r at the same rate (r linearly
    interpolated in rate), over c's points inside r's rate range; None without overlap."""
    k = np.asarray(r["kbps"])
    o = np.argsort(k)
    k, p = k[o], np.asarray(r["psnr_db"])[o]
    kc, pc = np.asarray(c["kbps"]), np.asarray(c["psnr_db"])
    inside = (kc >= k[0] - 1e-9) & (kc <= k[-1] + 1e-9)
    if not inside.any():
        return None
    return round(float(np.median(pc[inside] - np.interp(kc[inside], k, p))), 4)


#: The curve without the temporal filter that shares each filtered curve's bitstreams.
_UNFILTERED = {"regularised_kalman": "regularised", "regularised_smoother": "regularised",
               "subset8_smoother": "subset8"}


def _curve_summary(name, curves, at, extra, intra_period) -> dict:
    spec = SPECS[name]
    c = curves[name]
    look = extra["lookahead"]
    d = {"kbps_at_30db": None if at[name][0] is None else round(at[name][0], 4),
         "above_30db_everywhere": at[name][1],
         "regularization_gain_db_median": (_gain_at_equal_rate(c, curves["reference"])
                                           if "reference" in curves else None),
         "intra_period": intra_period, "coder": spec.coder, "n_coded_faps": len(c["faps"]),
         "decoder": "decoded values as they are" if spec.decoder is None else spec.decoder.name,
         "lookahead_frames": None if any(v is None for v in look) else int(max(look)),
         "low_delay": all(v == 0 for v in look),
         "sent_fraction": [round(v, 4) for v in extra["sent"]] if spec.max_skip else 1.0}
    if spec.coder == "model_rate":
        d["fap_quant_meaning"] = "the uniform fap_quant of the best8_skip point whose rate is the target"
    base = _UNFILTERED.get(name)
    if base in curves:
        d["temporal_gain_db_median"] = round(float(np.median(np.subtract(c["psnr_db"], curves[base]["psnr_db"]))), 4)
    return d


def _ratio(a, b):
    return None if a is None or b is None or b <= 0 else round(a / b, 4)


def write_rd_csv(result: dict, path) -> Path:
    """CSV: curve, n_coded_faps, fap_quant, kbps, psnr_db (one row per curve and fap_quant)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["curve", "n_coded_faps", "fap_quant", "kbps", "psnr_db"])
    for name, c in result["curves"].items():
        for q, k, p in zip(c["fap_quant"], c["kbps"], c["psnr_db"]):
            w.writerow([name, len(c["faps"]), q, f"{k:.6f}", f"{p:.4f}"])
    atomic_write(Path(path), lambda f: f.write(buf.getvalue().encode()))
    return Path(path)


def curve_labels(result: dict) -> dict[str, str]:
    n = result["n_measured_faps"]
    s = result["subsets"]
    look = {k: v.get("lookahead_frames") for k, v in result.get("per_curve", {}).items()}

    def lk(name):
        v = look.get(name)
        return "offline" if v is None and name in look else ("low delay" if not v else f"look-ahead {v} fr.")
    faps = lambda k: ", ".join(map(str, s[k]))  # noqa: E731
    labels = {"reference": f"{n} FAPs coded", "regularised": f"{n} FAPs coded + eq. 2",
              "reference_plain": f"{n} FAPs coded, default ranges (plain)",
              "regularised_kalman": f"{n} FAPs + eq. 2 + causal Kalman ({lk('regularised_kalman')})",
              "regularised_smoother": f"{n} FAPs + eq. 2 + smoother ({lk('regularised_smoother')})"}
    if "subset26" in s:
        labels["subset26"] = f"{len(s['subset26'])} FAPs (groups 2+8) + clone"
    if "subset8" in s:
        labels["subset8"] = f"8 FAPs ({faps('subset8')}) + clone"
        labels["subset8_plain"] = "8 FAPs (paper) + clone, default ranges (plain)"
        labels["subset8_smoother"] = f"8 FAPs (paper) + clone + smoother ({lk('subset8_smoother')})"
    if "subset6" in s:
        labels["subset6"] = f"6 FAPs ({faps('subset6')}) + clone"
    if "model8" in s:
        labels["model8"] = "8 FAPs (paper), model-aware encoder + clone (low delay)"
    if "model8_skip" in s:
        labels["model8_skip"] = f"8 FAPs (paper), model-aware + skip_frames ({lk('model8_skip')})"
    if "best8" in s:
        labels["best8"] = f"8 FAPs ({faps('best8')}), model-aware (low delay)"
    if "best8_hold" in s:
        labels["best8_hold"] = f"8 FAPs ({faps('best8_hold')}), model-aware + skip, held (low delay)"
    if "best8_skip" in s:
        labels["best8_skip"] = f"8 FAPs ({faps('best8_skip')}), model-aware + skip ({lk('best8_skip')})"
    if "best8_rate" in s:
        labels["best8_rate"] = f"the same, fap_quant per 2-s segment ({lk('best8_rate')})"
    return labels


_STYLES = {"reference": "o-", "regularised": "s-", "subset26": "^-", "subset8": "D-", "subset6": "v-",
           "reference_plain": "o--", "subset8_plain": "D--", "regularised_kalman": "s--",
           "regularised_smoother": "s:", "subset8_smoother": "D:", "model8": "P-", "model8_skip": "P--",
           "best8": "X-", "best8_hold": "X:", "best8_skip": "X--", "best8_rate": "*-"}
#: Curves drawn in the right panel when the issue-14 curves are present (≤ 8 coded FAPs).
_SMALL = ("subset8", "subset6", "subset8_plain", "subset8_smoother", "model8", "model8_skip", "best8",
          "best8_hold", "best8_skip", "best8_rate")


def plot_rate_distortion(result: dict, path) -> Path:
    """PNG like the paper's Fig. 7: FAP PSNR (dB) vs bit rate (kbit/s), one line per curve; with
    the issue-14 curves, two panels (all realised FAPs coded | 8 or 6 coded)."""
    import matplotlib  # matplotlib: slow to import, only to plot
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # matplotlib: slow to import, only to plot

    labels = curve_labels(result)
    names = list(result["curves"])
    two = any(n in MODEL_CURVES for n in names)
    fig, axes = plt.subplots(1, 2 if two else 1, figsize=(13, 7.2) if two else (7, 4.5), dpi=110,
                             squeeze=False)
    panels = [[n for n in names if n not in _SMALL], [n for n in names if n in _SMALL]] if two else [names]
    for k, (ax, group) in enumerate(zip(axes[0], panels)):
        for name in group:
            c = result["curves"][name]
            ax.plot(c["kbps"], c["psnr_db"], _STYLES.get(name, ".-"), ms=3, lw=1.2, label=labels.get(name, name))
        ax.axhline(result["target_db"], color="0.4", lw=0.8, ls="--")
        ax.axvline(1.0, color="0.6", lw=0.8, ls=":")
        if two and k == 1:
            ax.axvline(0.6, color="0.6", lw=0.8, ls="-.")
        ax.set_xlabel("bit rate (kbit/s)")
        ax.set_ylabel(f"FAP PSNR over the {result['n_measured_faps']} realised FAPs (dB)")
        ax.grid(alpha=0.3)
        if two:
            ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.12))
        else:
            ax.legend(fontsize=8, loc="lower right")
    q = result["curves"][names[0]]["fap_quant"]
    fig.suptitle(f"{result['clone']}: {result['seconds']:.0f} s at {result['fps']:g} fps, "
                 f"fap_quant {min(q)}–{max(q)}, intra period {result['intra_period']}", fontsize=9)
    fig.tight_layout()
    out = Path(path)
    atomic_write(out, lambda f: fig.savefig(f, format="png"))
    plt.close(fig)
    return out


# -------------------------------------------------------------- cross-clone
def lip_measures(clone, P: np.ndarray) -> dict[str, np.ndarray]:
    """(F,) mm each: inner-lip gap 2.2.y − 2.3.y, upper-lip advance 8.1.z − 8.2.z, mouth width
    8.3.x − 8.4.x of the clone at parameters P (F, p)."""
    fp = clone.feature_points(np.atleast_2d(P))
    i = clone.fp_index
    return {"gap": fp[:, i("2.2"), 1] - fp[:, i("2.3"), 1],
            "advance": fp[:, i("8.1"), 2] - fp[:, i("8.2"), 2],
            "width": fp[:, i("8.3"), 0] - fp[:, i("8.4"), 0]}


def cross_clone(source, targets, P: np.ndarray, closures, fps: float = 25.0, quant: int = 1,
                intra_period: int = 25, gap_mm: float = 1.0) -> dict:
    """The stream of `source` at P (F, p), coded at `quant` and decoded, interpreted by each clone.

    Args:
        targets: clones interpreting the stream (the source itself included if wanted);
        closures: (K,) frame indices of bilabial closures.
    Returns:
        dict: kbps, closure_frames, per clone {name: {P (F, p) list-free ndarray, closure_gap_max_mm,
        closure_gap_mean_mm, open_gap_max_mm, advance_mm, width_mm, neutral_advance_mm,
        neutral_width_mm, closures_preserved}}, lips_closed_on_all.
    """
    closures = np.asarray(closures, np.int64)
    if len(closures) == 0:
        raise ExperimentError("no bilabial closure frame to check (the input has no phones)")
    if closures.min() < 0 or closures.max() >= len(P):
        raise ExperimentError("closure frames outside the sequence")
    stream = stream_from_params(source, P, None, fps, realised_faps(source), source.name)
    res = encode(stream, quant, intra_period)
    dec = decode(res.data).stream
    out = {"source": source.name, "quant": quant, "kbps": round(res.kbps(fps), 4),
           "frames": len(P), "closure_frames": closures.tolist(), "gap_threshold_mm": gap_mm, "clones": {}}
    for c in targets:
        Pc = Interpreter(c).params(dec.values, dec.masks)
        m = lip_measures(c, Pc)
        n = lip_measures(c, np.zeros((1, c.n_params)))
        g = np.abs(m["gap"][closures])
        out["clones"][c.name] = {
            "P": Pc, "closure_gap_max_mm": round(float(g.max()), 4),
            "closure_gap_mean_mm": round(float(g.mean()), 4),
            "open_gap_max_mm": round(float(m["gap"].max()), 4),
            "advance_mm": round(float(m["advance"][closures].mean()), 4),
            "width_mm": round(float(m["width"][closures].mean()), 4),
            "neutral_advance_mm": round(float(n["advance"][0]), 4),
            "neutral_width_mm": round(float(n["width"][0]), 4),
            "closures_preserved": bool(g.max() < gap_mm)}
    out["lips_closed_on_all"] = all(v["closures_preserved"] for v in out["clones"].values())
    return out


def figure_frames(P: np.ndarray, closures, n: int = 4) -> list[int]:
    """n frames to show: a closure, the widest jaw opening, and evenly spread others, sorted."""
    P = np.atleast_2d(P)
    picks = [int(closures[len(closures) // 2])] if len(closures) else []
    picks.append(int(np.argmax(P[:, 0])))
    for f in np.linspace(0, len(P) - 1, n + 2)[1:-1].astype(int):
        if len(picks) >= n:
            break
        if all(abs(f - p) > 3 for p in picks):
            picks.append(int(f))
    return sorted(set(picks))[:n]


def render_row(clone, P_frames: np.ndarray, width: int = 240, height: int = 180) -> list[np.ndarray]:
    """Lit front | profile renders (H, 2W + 2, 3) uint8 of the clone at each posture (K, p)."""
    from render.gl import Renderer        # OpenGL: loaded only to render

    cams, rot, trans = rig(clone, width, height)
    with Renderer(clone) as r:
        return [side_by_side([r.render(cam, p, rot, trans) for cam in cams]) for p in P_frames]


def plot_cross_clone(result: dict, clones, frames: list[int], path, fps: float = 25.0) -> Path:
    """PNG like the paper's Fig. 6: each clone (rows) at the same frames (columns), front | profile."""
    import matplotlib  # matplotlib: slow to import, only to plot
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # matplotlib: slow to import, only to plot

    rows = [render_row(c, result["clones"][c.name]["P"][frames]) for c in clones]
    closures = set(result["closure_frames"])
    fig, axes = plt.subplots(len(rows), len(frames), figsize=(3.2 * len(frames), 1.5 * len(rows) + 0.4),
                             dpi=110, squeeze=False)
    for r, (c, imgs) in enumerate(zip(clones, rows)):
        for k, (f, img) in enumerate(zip(frames, imgs)):
            ax = axes[r, k]
            ax.imshow(img)
            ax.set_xticks([])
            ax.set_yticks([])
            gap = lip_measures(c, result["clones"][c.name]["P"][f])["gap"][0]
            ax.set_xlabel(f"lip gap {gap:.1f} mm", fontsize=7, labelpad=1)
            if r == 0:
                ax.set_title(f"frame {f} ({f / fps:.2f} s)" + (", bilabial" if f in closures else ""),
                             fontsize=8)
            if k == 0:
                ax.set_ylabel(c.name, fontsize=9)
    fig.suptitle(f"stream of {result['source']!r} (fap_quant {result['quant']}) interpreted by each clone",
                 fontsize=9)
    fig.tight_layout()
    out = Path(path)
    atomic_write(out, lambda f: fig.savefig(f, format="png"))
    plt.close(fig)
    return out


def json_ready(result: dict) -> dict:
    """A copy of a cross-clone result without the per-clone P arrays (for JSON output)."""
    out = json.loads(json.dumps({k: v for k, v in result.items() if k != "clones"}))
    out["clones"] = {n: {k: v for k, v in d.items() if k != "P"} for n, d in result["clones"].items()}
    return out


# ------------------------------------------------------------ runs with files
def run_rate_distortion(clone, params: dict, out: Path, intra_period: int = 25, quants=None,
                        on_progress=None, curves=CURVES, best8=None) -> dict:
    """Run the experiment and write rate_distortion.json/.png/.csv into `out`; returns the result.

    `params`: `load_params` / `synthetic_params`' Track; on_progress(done, total) per bitstream.
    """
    res = rate_distortion(clone, params.P, params.fps, list(quants or QUANTS), intra_period,
                          on_progress=on_progress, curves=curves, best8=best8)
    res["source"] = params.source
    write_json(res, out / "rate_distortion.json")
    write_rd_csv(res, out / "rate_distortion.csv")
    plot_rate_distortion(res, out / "rate_distortion.png")
    return res


def run_cross_clone(source, target, params: Track, out: Path, quant: int = 1) -> dict:
    """Run the cross-clone experiment on `params` (a Track with phones), write cross_clone.json/.png
    into `out`; returns the JSON result."""
    closures = closures_of(params)
    res = cross_clone(source, [source, target], params.P, closures, params.fps, quant)
    frames = figure_frames(params.P, closures)
    plot_cross_clone(res, [source, target], frames, out / "cross_clone.png", params.fps)
    js = json_ready(res)
    js.update(source_params=params.source, figure_frames=frames)
    write_json(js, out / "cross_clone.json")
    return js
