"""The paper's experiments: rate–distortion of coded FAPs (Fig. 7) and cross-clone playback (Fig. 6).

Rate–distortion (`rate_distortion`): from per-frame parameters P of a clone (ground truth or a
track), the original stream is the integer FAP stream of every speech FAP the clone realises
(`tracker.fap.convert.realised_faps`: 29 for `default`; the paper's clone realised 36). For each
fap_quant of the standard's whole range 1–31, the low-delay codec codes and `decode` decodes:
- "reference"  (a): all realised FAPs coded, the decoded values used as they are;
- "regularised" (b): the same bitstream interpreted by eq. 2 with the clone (every FAP regenerated);
- "subset26" / "subset8" / "subset6" (c): only those FAPs coded (groups 2 + 8; the paper's 3, 14,
  16, 17, 51–54; `subset6`: the 6 of the paper's 8 whose rows of A are best conditioned), the other
  FAPs extrapolated by the clone (eq. 2).
PSNR (`tracker.fap.psnr.fap_psnr`) is always measured on all realised FAPs against the original.
Bit rate: total bits of the .fba bitstream / duration (start codes and headers included).

Cross-clone (`cross_clone`): the stream of one clone (coded, decoded) interpreted by eq. 2 with
each clone; at bilabial closures the inner-lip gap (FP 2.2.y − 2.3.y, mm) must stay < 1 mm on
both, while each clone keeps its own lip placement (upper-lip advance 8.1.z − 8.2.z and mouth
width 8.3.x − 8.4.x of its own morphology).
"""
from __future__ import annotations

import csv
import itertools
import json
from pathlib import Path

import numpy as np

from render.files import SEQUENCE_BOUNDS, atomic_write, numeric_array, positive_number, read_npz, real_array, write_json
from render.errors import FapcloneError

from tracker.fap.codec import decode, encode
from tracker.fap.convert import fap_matrix, realised_faps, stream_from_params
from tracker.fap.interpret import Interpreter
from tracker.fap.psnr import fap_psnr
from tracker.fap.tables import LIP_FAPS, PAPER_8_FAPS

#: The standard's whole fap_quant range (0 is lossless).
QUANTS = tuple(range(1, 32))
#: PSNR level of the paper's bit-rate comparison, dB.
TARGET_DB = 30.0
#: Curve names in plot order, with their legend labels.
CURVES = ("reference", "regularised", "subset26", "subset8", "subset6")


class ExperimentError(FapcloneError):
    """Bad input to an experiment."""


# ------------------------------------------------------------------ inputs
def synthetic_params(clone, seconds: float = 36.0, seed: int = 0, fps: float = 25.0) -> dict:
    """The ground-truth trajectory a synthetic recording of `clone` would have (no rendering).

    Returns:
        dict P (F, p), rotation (F, 3), fps, closures (K,) int frame indices of bilabial closures,
        source (str).
    """
    from tracker.rig.synth import SynthOptions, plan
    opt = SynthOptions(seconds=seconds, seed=seed, fps=fps)
    rec = plan(clone, opt)
    return {"P": rec.P, "rotation": rec.rotation, "fps": float(fps),
            "closures": closure_frames([p[0] for p in rec.phones], [p[1:] for p in rec.phones]),
            "source": f"synthetic trajectory of {clone.name!r} ({seconds:g} s, seed {seed})"}


def closure_frames(labels, spans) -> np.ndarray:
    """(K,) sorted frame indices held by bilabial phones; labels (N,), spans (N, 2) first/last."""
    from tracker.rig.synth import is_bilabial
    out = [np.arange(int(a), int(b) + 1) for lab, (a, b) in zip(labels, spans) if is_bilabial(str(lab))]
    return np.unique(np.concatenate(out)) if out else np.zeros(0, np.int64)


def load_params(path, clone) -> dict:
    """P and what goes with it from a groundtruth.npz (tracker.rig.synth) or a track .npz (the tracker).

    Returns:
        dict P (F, p), rotation (F, 3) or None, fps, closures (K,) (empty without phones), source.
    """
    p = Path(path)
    d = read_npz(p, "input", ExperimentError)
    if "P" not in d:
        raise ExperimentError(f"{path}: no 'P' array (a groundtruth.npz or track .npz holds one)")
    P = numeric_array(d["P"], f"{path}: P", ExperimentError)
    if P.ndim != 2 or P.shape[1] != clone.n_params or len(P) < 2 or not np.all(np.isfinite(P)):
        raise ExperimentError(f"{path}: P must be finite (F >= 2, {clone.n_params}) for clone "
                              f"{clone.name!r}, got {P.shape}")
    if np.abs(P).max() > SEQUENCE_BOUNDS["P"]:
        raise ExperimentError(f"{path}: P has values beyond ±{SEQUENCE_BOUNDS['P']:g}")
    rot = d.get("rotation")
    rot = np.asarray(rot, np.float64) if rot is not None and np.shape(rot) == (len(P), 3) else None
    if rot is not None:
        rot = real_array(rot, f"{path}: rotation", error=ExperimentError,
                         bounds=(-SEQUENCE_BOUNDS["rotation"], SEQUENCE_BOUNDS["rotation"]))
    fps = positive_number(d.get("fps", 25.0), f"{path}: fps", ExperimentError, maximum=1000.0)
    closures = np.zeros(0, np.int64)
    if "phones" in d and "phone_frames" in d:
        closures = closure_frames(d["phones"], d["phone_frames"])
    return {"P": P, "rotation": rot, "fps": fps, "closures": closures, "source": str(p)}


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


def subsets(clone) -> dict[str, list[int]]:
    """Coded FAPs of each curve: realised speech FAPs, groups 2 + 8, the paper's 8, `best_subset`."""
    return {"reference": realised_faps(clone), "regularised": realised_faps(clone),
            "subset26": list(LIP_FAPS), "subset8": list(PAPER_8_FAPS), "subset6": best_subset(clone)}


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
                    on_progress=None) -> dict:
    """Bit rate vs FAP PSNR of every curve (see the module docstring).

    Args:
        P: (F, p) parameters of `clone`; quants: fap_quant values (1..31);
        on_progress: optional callable(done, total) called after each coded bitstream.
    Returns:
        JSON-ready dict: measured_faps, subsets, frames, fps, intra_period, curves {name: {faps,
        fap_quant, kbps, psnr_db}}, regularization_gain_db (per quant), regularization_gain_db_median,
        kbps_at_30db {name: kbps | None}, above_30db_everywhere {name: bool}.
    """
    P = np.atleast_2d(np.asarray(P, np.float64))
    quants = [int(q) for q in quants]
    if not quants or any(not 1 <= q <= 31 for q in quants):
        raise ExperimentError(f"fap_quant values must be in 1..31, got {quants}")
    measured = realised_faps(clone)
    ref = stream_from_params(clone, P, None, fps, measured, clone.name)
    interp = Interpreter(clone)
    sets = subsets(clone)
    curves = {n: {"faps": sets[n], "fap_quant": quants, "kbps": [], "psnr_db": []} for n in CURVES}
    coded = [("reference", ("reference", "regularised"))] + [(n, (n,)) for n in CURVES[2:]]
    done, total = 0, len(coded) * len(quants)
    for name, outs in coded:
        stream = ref if name == "reference" else stream_from_params(clone, P, None, fps, sets[name], clone.name)
        for q in quants:
            res = encode(stream, q, intra_period)
            rate = res.kbps(fps)
            dec = decode(res.data).stream
            for out in outs:
                test = dec if out == "reference" else interp.interpret_stream(dec)[0]
                curves[out]["kbps"].append(round(rate, 6))
                curves[out]["psnr_db"].append(round(fap_psnr(ref, test, measured)[0], 4))
            done += 1
            if on_progress is not None:
                on_progress(done, total)
    gain = np.subtract(curves["regularised"]["psnr_db"], curves["reference"]["psnr_db"])
    at = {n: kbps_at(c["kbps"], c["psnr_db"]) for n, c in curves.items()}
    return {"clone": clone.name, "measured_faps": measured, "n_measured_faps": len(measured),
            "subsets": {n: sets[n] for n in CURVES[2:]}, "frames": len(P), "fps": fps,
            "seconds": len(P) / fps, "intra_period": intra_period, "target_db": TARGET_DB,
            "regularization_gain_db": [round(float(g), 4) for g in gain],
            "regularization_gain_db_median": round(float(np.median(gain)), 4),
            "kbps_at_30db": {n: (None if v is None else round(v, 4)) for n, (v, _) in at.items()},
            "above_30db_everywhere": {n: f for n, (_, f) in at.items()},
            "ratio_subset8_to_reference_at_30db": _ratio(at["subset8"][0], at["reference"][0]),
            "curves": curves}


def _ratio(a, b):
    return None if a is None or b is None or b <= 0 else round(a / b, 4)


def write_rd_csv(result: dict, path) -> Path:
    """CSV: curve, n_coded_faps, fap_quant, kbps, psnr_db (one row per curve and fap_quant)."""
    import io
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
    return {"reference": f"{n} FAPs coded", "regularised": f"{n} FAPs coded + eq. 2",
            "subset26": f"{len(s['subset26'])} FAPs (groups 2+8) + clone",
            "subset8": "8 FAPs (" + ", ".join(map(str, s["subset8"])) + ") + clone",
            "subset6": "6 FAPs (" + ", ".join(map(str, s["subset6"])) + ") + clone"}


def plot_rate_distortion(result: dict, path) -> Path:
    """PNG like the paper's Fig. 7: FAP PSNR (dB) vs bit rate (kbit/s), one line per curve."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = curve_labels(result)
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=110)
    styles = {"reference": "o-", "regularised": "s-", "subset26": "^-", "subset8": "D-", "subset6": "v-"}
    for name, c in result["curves"].items():
        ax.plot(c["kbps"], c["psnr_db"], styles.get(name, ".-"), ms=3, lw=1.2, label=labels[name])
    ax.axhline(result["target_db"], color="0.4", lw=0.8, ls="--")
    ax.axvline(1.0, color="0.6", lw=0.8, ls=":")
    ax.set_xlabel("bit rate (kbit/s)")
    ax.set_ylabel(f"FAP PSNR over the {result['n_measured_faps']} realised FAPs (dB)")
    ax.set_title(f"{result['clone']}: {result['seconds']:.0f} s at {result['fps']:g} fps, "
                 f"fap_quant {min(result['curves']['reference']['fap_quant'])}–"
                 f"{max(result['curves']['reference']['fap_quant'])}, intra period {result['intra_period']}",
                 fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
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
    from render.gl import Renderer
    from render.overlay import side_by_side

    from tracker.rig.synth import rig
    cams, rot, trans = rig(clone, width, height)
    with Renderer(clone) as r:
        return [side_by_side([r.render(cam, p, rot, trans) for cam in cams]) for p in P_frames]


def plot_cross_clone(result: dict, clones, frames: list[int], path, fps: float = 25.0) -> Path:
    """PNG like the paper's Fig. 6: each clone (rows) at the same frames (columns), front | profile."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
                        on_progress=None) -> dict:
    """Run the experiment and write rate_distortion.json/.png/.csv into `out`; returns the result.

    `params`: `load_params` / `synthetic_params`' dict; on_progress(done, total) per bitstream.
    """
    res = rate_distortion(clone, params["P"], params["fps"], list(quants or QUANTS), intra_period,
                          on_progress=on_progress)
    res["source"] = params["source"]
    write_json(res, out / "rate_distortion.json")
    write_rd_csv(res, out / "rate_distortion.csv")
    plot_rate_distortion(res, out / "rate_distortion.png")
    return res


def run_cross_clone(source, target, params: dict, out: Path, quant: int = 1) -> dict:
    """Run the cross-clone experiment, write cross_clone.json/.png into `out`; returns the JSON result."""
    res = cross_clone(source, [source, target], params["P"], params["closures"], params["fps"], quant)
    frames = figure_frames(params["P"], params["closures"])
    plot_cross_clone(res, [source, target], frames, out / "cross_clone.png", params["fps"])
    js = json_ready(res)
    js.update(source_params=params["source"], figure_frames=frames)
    write_json(js, out / "cross_clone.json")
    return js
