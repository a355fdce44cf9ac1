"""Accuracy of a track against a synthetic recording's ground truth.

Metrics (frames where the ground truth shows a black frame are left out of the accuracy figures;
they count as lost only if the tracker flagged them):

- point_error_mm_mean / _p99: distances between the clone's mobile vertices reconstructed with
  R0 + M·P and the tracked pose, and the same with the ground truth (mean and 99th percentile over
  all points of all frames);
- p_rmse: RMS of (P − P_gt) / param_std over frames and parameters (param_std: the clone's
  `info["param_std"]`, 1 for the shipped speakers);
- rotation_error_deg_mean: mean angle of R·R_gtᵀ; translation_error_mm_mean: mean ‖t − t_gt‖;
- lost_frames: frames with status `lost`;
- recovery_frames (recordings with a blackout): 1 + the number of frames after the last black
  one before the mean point error of a frame is back under `recovery_mm` (default 0.3 mm; 1 = the
  first image back is already within), and point_error_mm_mean_after_recovery over the frames
  from the 6th after the blackout on.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from render.camera import so3_exp, so3_log
from render.clone import Clone
from render.files import numeric_array, read_npz
from render.errors import FapcloneError

from tracker.tracking.status import Status


class EvaluateError(FapcloneError):
    """Track and ground truth that cannot be compared."""


def load_groundtruth(path) -> dict:
    """groundtruth.npz → dict of P, rotation, translation (+ blackout, gain, fps when present)."""
    raw = read_npz(path, "ground truth", EvaluateError,
                   keys=("P", "rotation", "translation", "blackout", "gain", "fps"))
    for k in ("P", "rotation", "translation"):
        if k not in raw:
            raise EvaluateError(f"{path}: ground truth lacks {k}")
    out = {k: numeric_array(v, f"{path}: {k}", EvaluateError) for k, v in raw.items()}
    P = out["P"]
    if P.ndim != 2 or len(P) == 0:
        raise EvaluateError(f"{path}: ground truth P must be (F, p) with F > 0, got {P.shape}")
    F = len(P)
    for k, shape in (("P", P.shape), ("rotation", (F, 3)), ("translation", (F, 3)), ("blackout", (F,))):
        if k in out and out[k].shape != shape:
            raise EvaluateError(f"{path}: ground truth {k} must be {shape}, got {out[k].shape}")
        if k in out and not np.all(np.isfinite(out[k])):
            raise EvaluateError(f"{path}: ground truth {k} contains NaN or infinite values")
    if "blackout" in out:
        out["blackout"] = out["blackout"] != 0
    return out


def per_frame_errors(clone: Clone, track: dict, truth: dict) -> dict:
    """Per-frame errors: point (F, Vm) mm, p (F, p) in param_std, rotation_deg (F,), translation_mm (F,)."""
    P, Pg = np.asarray(track["P"], np.float64), np.asarray(truth["P"], np.float64)
    if P.shape != Pg.shape:
        raise EvaluateError(f"track P {P.shape} and ground truth P {Pg.shape} differ "
                            f"(same recording and clone?)")
    if P.shape[1] != clone.n_params:
        raise EvaluateError(f"P has {P.shape[1]} parameters, clone {clone.name!r} has {clone.n_params}")
    R, Rg = so3_exp(np.asarray(track["rotation"])), so3_exp(np.asarray(truth["rotation"]))
    t, tg = np.asarray(track["translation"], np.float64), np.asarray(truth["translation"], np.float64)
    idx = np.flatnonzero(clone.mobile)
    X = clone.vertices(P)[:, idx]
    Xg = clone.vertices(Pg)[:, idx]
    W = np.einsum("fij,fvj->fvi", R, X) + t[:, None]
    Wg = np.einsum("fij,fvj->fvi", Rg, Xg) + tg[:, None]
    std = np.asarray(clone.info.get("param_std", np.ones(clone.n_params)), np.float64)
    return {"point": np.linalg.norm(W - Wg, axis=-1), "p": (P - Pg) / std,
            "rotation_deg": np.degrees(np.linalg.norm(so3_log(R @ np.swapaxes(Rg, 1, 2)), axis=-1)),
            "translation_mm": np.linalg.norm(t - tg, axis=-1)}


def evaluate(clone: Clone, track, truth, recovery_mm: float = 0.3) -> dict:
    """Compare a track with a ground truth.

    Args:
        clone: the clone tracked.
        track: `track_videos`' / `load_track`'s dict, or a track .npz path.
        truth: ground-truth dict (P, rotation, translation[, blackout]) or a groundtruth.npz path.
        recovery_mm: point-error threshold of `recovery_frames`.
    Returns:
        dict: frames, point_error_mm_mean, point_error_mm_p99, p_rmse, p_rmse_per_param (list),
        rotation_error_deg_mean, translation_error_mm_mean, lost_frames, (recovery_frames).
    """
    from tracker.tracking.track import load_track

    if isinstance(track, (str, Path)):
        track = load_track(track)
    if isinstance(truth, (str, Path)):
        truth = load_groundtruth(truth)
    e = per_frame_errors(clone, track, truth)
    F = len(e["point"])
    black = np.asarray(truth.get("blackout", np.zeros(F, bool)), bool).reshape(-1)
    if black.shape != (F,):
        black = np.zeros(F, bool)
    keep = ~black
    if not keep.any():
        raise EvaluateError("every frame of the ground truth is black")
    pts = e["point"][keep]
    status = np.asarray(track.get("status", np.zeros(F)), np.int64)
    out = {"frames": int(F),
           "point_error_mm_mean": float(pts.mean()),
           "point_error_mm_p99": float(np.percentile(pts, 99)),
           "p_rmse": float(np.sqrt((e["p"][keep] ** 2).mean())),
           "p_rmse_per_param": np.sqrt((e["p"][keep] ** 2).mean(0)).round(4).tolist(),
           "rotation_error_deg_mean": float(e["rotation_deg"][keep].mean()),
           "translation_error_mm_mean": float(e["translation_mm"][keep].mean()),
           "lost_frames": int((status == Status.LOST).sum())}
    if black.any():
        last = int(np.flatnonzero(black)[-1])
        frame_err = e["point"].mean(1)
        rec = None
        for n in range(last + 1, F):
            if frame_err[n] <= recovery_mm:
                rec = n - last
                break
        out["recovery_frames"] = rec
        after = slice(last + 6, F)
        out["point_error_mm_mean_after_recovery"] = float(e["point"][after].mean()) if last + 6 < F else None
    return out
