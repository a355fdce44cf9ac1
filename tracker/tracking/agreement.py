"""Quality of a track on real video, without ground truth: agreement with the landmark detector,
phonetics, and the re-rendered clone against the frames.

- `lip_aperture_r`: Pearson r between the tracked inner-lip aperture (distance of FPs 2.2–2.3, mm)
  and the detector's (inner-lip landmarks 13–14 over the eye-corner distance 33–263);
- `landmark_nme`: mean distance between the projected feature points and the detector's, over the
  inter-ocular distance, per region (`topology.NME_REGIONS`) and over all;
- `closures_found` / `closures_expected`: lip-closure events of the tracked aperture
  (`closure_events`) vs the bilabial consonants of the transcript (`bilabials`); without timings the
  check is `closures_found >= closures_expected` (more events: other near-closures, e.g. /w/, /n/);
- `face_psnr_db`: the clone re-rendered (its blended texture, unlit, through the same camera) against
  the frame, over the pixels of its face surface (skin and lips; not the skull, eyes, teeth or inner
  mouth) eroded by `MASK_EROSION_IOD` of the projected inter-ocular distance (the silhouette's mixed
  pixels, half background, are not face; 2 px on GRID, 7–8 px at 1080p: relative to the face, so
  the figure does not depend on the video's resolution), RGB, peak 255;
- `frames_ok`: frames with status ok.
"""
from __future__ import annotations

import csv
import re
from pathlib import Path

import cv2
import numpy as np

from render.camera import so3_exp
from render.clone import PARTS, Clone
from render.errors import FapcloneError
from render.raster import rasterize

from tracker.landmarks.topology import INNER_LIP_LOWER, INNER_LIP_UPPER, N_LANDMARKS, lip_aperture
from tracker.tracking.fit import State
from tracker.tracking.landmark_fit import landmark_vertices
from tracker.tracking.real import region_nme
from tracker.tracking.sequence import POSE_ARRAYS, Track
from tracker.tracking.status import Status

#: A closure: the tracked inner-lip aperture under this fraction of the clip's 95th percentile
#: (or 1.5 mm, whichever is larger) for at least one frame.
CLOSURE_FRACTION = 0.12
CLOSURE_MIN_MM = 1.5
#: An open mouth: the aperture above this fraction of its 95th percentile.
OPEN_FRACTION = 0.3
#: The face mask's border left out of the PSNR, fraction of the projected inter-ocular distance
#: (outer eye corners, FPs 3.7–3.12), at least one pixel; `MASK_EROSION_PX` when the clone lacks them.
MASK_EROSION_IOD = 0.03
MASK_EROSION_PX = 2


def bilabials(transcript: str) -> int:
    """Bilabial consonants (/p b m/) of an English sentence, by spelling: p, b and m letters, a
    double letter or a spelled letter name ("b", "p", "m") counting once per word part. GRID's
    vocabulary (bin, blue, by, place, please, the letters) is read exactly this way."""
    n = 0
    for word in re.findall(r"[a-z]+", transcript.lower()):
        n += len(re.findall(r"(p+|b+|m+)", word))
    return n


def read_transcripts(path) -> dict[str, str]:
    """{video file name or utterance id: transcript} from a CSV with columns file, utterance_id,
    transcript (GRID's `transcripts.csv`)."""
    p = Path(path)
    try:
        with open(p, newline="") as f:
            rows = list(csv.DictReader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise FapcloneError(f"{path}: unreadable transcripts ({type(e).__name__})") from None
    out = {}
    for r in rows:
        text = r.get("transcript")
        if not text:
            continue
        for key in (r.get("file"), r.get("utterance_id")):
            if key:
                out[key] = text
    if not out:
        raise FapcloneError(f"{path}: no transcripts (columns file, utterance_id, transcript)")
    return out


def tracked_aperture(clone: Clone, P: np.ndarray) -> np.ndarray:
    """(F,) distance of the inner-lip midpoints (FPs 2.2, 2.3), mm."""
    F = clone.feature_points(np.asarray(P, np.float64))
    return np.linalg.norm(F[:, clone.fp_index("2.2")] - F[:, clone.fp_index("2.3")], axis=1)


def tracked_image_aperture(clone: Clone, camera, track: Track) -> np.ndarray:
    """(F,) the tracked inner-lip aperture measured the way the detectors measure theirs: the fitted
    mesh's inner-lip midpoints over its outer eye corners, projected through `camera` (image plane,
    `topology.lip_aperture` on the projected points). A clone built from video projects its landmark
    vertices 13, 14, 33, 263 (MediaPipe's own points); any other clone its FPs 2.2, 2.3, 3.7, 3.12 (NaN
    without them). dlib's `reference.aperture68` is the same gap (62–66 over 36–45)."""
    track = Track.of(track, require=POSE_ARRAYS)
    up, lo = INNER_LIP_UPPER[5], INNER_LIP_LOWER[5]
    verts = landmark_vertices(clone)
    if verts is not None:
        idx = verts[[up, lo, 33, 263]]
        pts = lambda P: clone.vertices(P)[idx]
    elif {"2.2", "2.3", "3.7", "3.12"} <= set(clone.fp_labels):
        rows = [clone.fp_index(lab) for lab in ("2.2", "2.3", "3.7", "3.12")]
        pts = lambda P: clone.feature_points(P)[rows]
    else:
        return np.full(track.n_frames, np.nan)
    out = np.empty(track.n_frames)
    lm = np.zeros((N_LANDMARKS, 2))
    for n in range(track.n_frames):
        X = pts(track.P[n]) @ so3_exp(track.rotation[n]).T + track.translation[n]
        lm[[up, lo, 33, 263]] = camera.project(X)[:, :2]
        out[n] = float(lip_aperture(lm))
    return out


def closure_events(aperture_mm: np.ndarray) -> list[tuple[int, int]]:
    """Lip-closure events of a tracked aperture: runs (first, last frame) of closed lips with an
    open mouth before and after them (a closing gesture of speech, not the closed mouth at rest
    before or after the sentence)."""
    a = np.asarray(aperture_mm, np.float64)
    top = float(np.nanpercentile(a, 95))
    closed = a <= max(CLOSURE_FRACTION * top, CLOSURE_MIN_MM)
    opened = a > OPEN_FRACTION * top
    runs, start = [], None
    for n in range(len(a) + 1):
        c = n < len(a) and closed[n]
        if c and start is None:
            start = n
        if not c and start is not None:
            if opened[:start].any() and opened[n:].any():
                runs.append((start, n - 1))
            start = None
    return runs


def erosion_px(clone: Clone, camera, P, R, t) -> int:
    """Pixels of the face mask's border left out of the PSNR at one state (`MASK_EROSION_IOD`)."""
    if not {"3.7", "3.12"} <= set(clone.fp_labels):
        return MASK_EROSION_PX
    X = clone.feature_points(P)[[clone.fp_index("3.7"), clone.fp_index("3.12")]] @ np.asarray(R).T + t
    uv = camera.project(X)
    iod = float(np.linalg.norm(uv[0] - uv[1]))
    if not np.isfinite(iod):
        return MASK_EROSION_PX
    return int(np.clip(round(MASK_EROSION_IOD * iod), 1, max(1, min(camera.size) // 4)))


def face_psnr(clone: Clone, camera, track: Track, frames, renderer=None) -> np.ndarray:
    """(F,) PSNR (dB) of the re-rendered clone (the Track's P and pose) against each frame over its face pixels.

    frames: iterable of (H, W, 3) uint8 RGB frames of `camera`, in track order.
    """
    from render.gl import Lighting, Renderer  # OpenGL (pyrender): loaded only to render

    track = Track.of(track, require=POSE_ARRAYS)
    face = np.isin(clone.part, [PARTS.index("skin")])
    keep_tri = face[clone.faces].all(1)
    out = []
    own = renderer is None
    r = Renderer(clone, lighting=Lighting(ambient=1.0, diffuse=0.0)) if own else renderer
    try:
        for n, rgb in enumerate(frames):
            if n >= track.n_frames:
                break
            P, rot, t = track.P[n], track.rotation[n], track.translation[n]
            img = r.render(camera, P, rot, t)
            R = so3_exp(rot)
            Xw = clone.vertices(P) @ R.T + t
            ras = rasterize(camera, Xw, clone.faces)
            m = ras.tri_id >= 0
            m[m] = keep_tri[ras.tri_id[m]]
            k = 2 * erosion_px(clone, camera, P, R, t) + 1
            m = cv2.erode(m.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
            if m.sum() < 50:
                out.append(np.nan)
                continue
            d = img[m].astype(np.float64) - rgb[m].astype(np.float64)
            mse = float((d * d).mean())
            out.append(10 * np.log10(255.0 ** 2 / max(mse, 1e-12)))
    finally:
        if own:
            r.close()
    return np.array(out)


def agreement(clone: Clone, camera, track: Track, landmarks: np.ndarray, transcript: str | None = None,
              psnr: np.ndarray | None = None) -> dict:
    """The metrics of the module docstring for one clip.

    Args:
        track: a Track (`track_videos`' `.track`); landmarks: (F, 478, 3) detector landmarks of view 0.
        transcript: the sentence (for the closures), psnr: `face_psnr`'s output.
    """
    track = Track.of(track, require=POSE_ARRAYS)
    P = track.P
    lm = np.asarray(landmarks, np.float64)
    have = np.all(np.isfinite(lm[:, :, :2]), axis=(1, 2))
    have &= track.status != Status.LOST      # tracked frames only (issue 19 R6)
    ap_t = tracked_aperture(clone, P)
    ap_d = lip_aperture(lm)
    r = float(np.corrcoef(ap_t[have], ap_d[have])[0, 1]) if have.sum() > 2 else float("nan")
    regions: dict[str, list[float]] = {}
    for n in np.flatnonzero(have):
        st = State(P[n], so3_exp(track.rotation[n]), track.translation[n])
        for k, v in region_nme(clone, camera, st, lm[n]).items():
            regions.setdefault(k, []).append(v)
    runs = closure_events(ap_t)
    out = {"frames": track.n_frames, "frames_ok": track.count(Status.OK),
           "status_counts": {s.label: track.count(s) for s in Status},
           "lip_aperture_r": round(r, 4),
           "landmark_nme": {k: round(float(np.mean(v)), 5) for k, v in regions.items()},
           "closure_events": [list(map(int, e)) for e in runs],
           "closures_found": len(runs)}
    if transcript is not None:
        out["transcript"] = transcript
        out["closures_expected"] = bilabials(transcript)
        out["all_closures_found"] = len(runs) >= out["closures_expected"]
    if psnr is not None:
        ok = np.isfinite(psnr)
        out["face_psnr_db"] = round(float(np.mean(psnr[ok])), 3) if ok.any() else None
        out["face_psnr_db_min"] = round(float(np.min(psnr[ok])), 3) if ok.any() else None
    return out


# ------------------------------------------------------------- independent reference
#: Closed lips for `reference_agreement`: a gap below this fraction of the signal's own 90th percentile
#: (issue 18's definition, applied to each signal: tracker, MediaPipe, the reference).
CLOSED_FRACTION_P90 = 0.25
#: A reference-closed frame is closed by the tracker when its tracked 3D gap |FP 2.2 − FP 2.3| is at most
#: this (mm): a bilabial that closes to the millimetre (issue 18).
CLOSED_BY_TRACKER_MM = 1.0


def closed_frames(gap: np.ndarray) -> np.ndarray:
    """(F,) bool: frames whose gap is below `CLOSED_FRACTION_P90` of its 90th percentile (NaN: False)."""
    g = np.asarray(gap, np.float64)
    ok = np.isfinite(g)
    if not ok.any():
        return np.zeros(len(g), bool)
    thr = CLOSED_FRACTION_P90 * float(np.percentile(g[ok], 90))
    return ok & (g < thr)


def _pearson(a: np.ndarray, b: np.ndarray) -> float | None:
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 3 or np.std(a[ok]) == 0 or np.std(b[ok]) == 0:
        return None
    return round(float(np.corrcoef(a[ok], b[ok])[0, 1]), 4)


def _recall_precision(closed: np.ndarray, truth: np.ndarray) -> tuple[float | None, float | None]:
    both = int((closed & truth).sum())
    rec = round(both / int(truth.sum()), 4) if truth.any() else None
    prec = round(both / int(closed.sum()), 4) if closed.any() else None
    return rec, prec


def reference_agreement(tracked_mm: np.ndarray, mediapipe_gap: np.ndarray, reference_gap: np.ndarray,
                        tracked_image: np.ndarray | None = None) -> dict:
    """Tracker and MediaPipe against an independent detector (`tracker.landmarks.reference`).

    Args:
        tracked_mm: (F,) tracked inner-lip aperture (`tracked_aperture`, 3D, mm);
        mediapipe_gap, reference_gap: (F,) the detectors' apertures over their inter-ocular distance
            (NaN where a detector has no face; those frames are left out of every figure);
        tracked_image: optional (F,) the tracked aperture measured like the detectors'
            (`tracked_image_aperture`: image plane, over the projected eye-corner distance).
    Returns: for "tracker" (the 3D gap), "tracker_image" (with `tracked_image`) and "mediapipe" vs the
    reference: `lip_aperture_r`, `closure_recall` (reference-closed frames the signal also calls closed)
    and `closure_precision`; closed = `closed_frames` of each signal; `closed_gap_mm_median`: the
    tracked gap's median on the frames both detectors call closed (None when there is none);
    `closed_by_tracker`: the share of reference-closed frames whose tracked 3D gap is at most
    `CLOSED_BY_TRACKER_MM` (the lips touch to the millimetre; None without such frames) and
    `closed_by_tracker_missed`: the indices (into the given arrays) of those it leaves open; the
    frame counts. MediaPipe vs the reference is the ceiling the tracker should reach.
    """
    t = np.asarray(tracked_mm, np.float64)
    m = np.asarray(mediapipe_gap, np.float64)
    d = np.asarray(reference_gap, np.float64)
    ti = np.full(len(t), np.nan) if tracked_image is None else np.asarray(tracked_image, np.float64)
    if not (len(t) == len(m) == len(d) == len(ti)):
        raise FapcloneError(f"reference_agreement: lengths differ ({len(t)}, {len(m)}, {len(d)}, {len(ti)})")
    use = np.isfinite(t) & np.isfinite(m) & np.isfinite(d)
    index = np.flatnonzero(use)
    t, m, d, ti = t[use], m[use], d[use], ti[use]
    ref_closed, mp_closed, tr_closed = closed_frames(d), closed_frames(m), closed_frames(t)
    out = {"frames_compared": int(use.sum()), "frames_without_reference": int((~np.isfinite(reference_gap)).sum()),
           "reference_closed_frames": int(ref_closed.sum())}
    signals = [("tracker", t, tr_closed), ("mediapipe", m, mp_closed)]
    if tracked_image is not None:
        signals.insert(1, ("tracker_image", ti, closed_frames(ti)))
    for name, sig, closed in signals:
        rec, prec = _recall_precision(closed, ref_closed)
        out[name] = {"lip_aperture_r": _pearson(sig, d), "closure_recall": rec, "closure_precision": prec,
                     "closed_frames": int(closed.sum())}
    both = ref_closed & mp_closed
    out["both_closed_frames"] = int(both.sum())
    out["closed_gap_mm_median"] = round(float(np.median(t[both])), 3) if both.any() else None
    touch = t[ref_closed] <= CLOSED_BY_TRACKER_MM
    out["closed_by_tracker"] = round(float(touch.mean()), 4) if ref_closed.any() else None
    out["closed_by_tracker_missed"] = [int(i) for i in index[ref_closed][~touch]]
    return out
