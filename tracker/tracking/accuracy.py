"""Accuracy of a track against a synthetic recording's ground truth.

Metrics (frames where the ground truth shows a black frame are left out of the accuracy figures;
they count as lost only if the tracker flagged them):

- point_error_mm_mean / _p99: distances between the clone's mobile vertices reconstructed with
  R0 + M·P and the tracked pose, and the same with the ground truth (mean and 99th percentile over
  all points of all frames);
- p_rmse: RMS of (P − P_gt) / param_std over frames and parameters (the clone's
  `Clone.param_std`);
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
from render.errors import FapcloneError

from tracker.tracking.sequence import POSE_ARRAYS, Track, TrackError
from tracker.tracking.status import Status

__all__ = ["EvaluateError", "load_groundtruth", "per_frame_errors", "evaluate"]


class EvaluateError(FapcloneError):
    """Track and ground truth that cannot be compared."""


def load_groundtruth(path) -> Track:
    """groundtruth.npz (`tracker.rig.synth.write_groundtruth`) → Track: P, rotation, translation,
    fps, the `blackout` (F,) bool and `gain` (F,) extras and the phones when present
    (`Track.load`, EvaluateError naming the file)."""
    try:
        return Track.load(path, require=POSE_ARRAYS, what="ground truth")
    except TrackError as e:
        raise EvaluateError(str(e)) from None


def _posed(track, what: str) -> Track:
    """A Track with a pose from a Track, a path or a mapping; EvaluateError otherwise."""
    try:
        t = Track.of(track, what, require=POSE_ARRAYS)
    except TrackError as e:
        raise EvaluateError(str(e)) from None
    if not t.has_pose:
        raise EvaluateError(f"{t.source or what}: {what} lacks rotation or translation")
    return t


def per_frame_errors(clone: Clone, track: Track, truth: Track) -> dict:
    """Per-frame errors: point (F, Vm) mm, p (F, p) in param_std, rotation_deg (F,), translation_mm (F,)."""
    track, truth = _posed(track, "track"), _posed(truth, "ground truth")
    P, Pg = track.P, truth.P
    if P.shape != Pg.shape:
        raise EvaluateError(f"track P {P.shape} and ground truth P {Pg.shape} differ "
                            f"(same recording and clone?)")
    if P.shape[1] != clone.n_params:
        raise EvaluateError(f"P has {P.shape[1]} parameters, clone {clone.name!r} has {clone.n_params}")
    R, Rg = so3_exp(track.rotation), so3_exp(truth.rotation)
    t, tg = track.translation, truth.translation
    idx = np.flatnonzero(clone.mobile)
    X = clone.vertices(P)[:, idx]
    Xg = clone.vertices(Pg)[:, idx]
    W = np.einsum("fij,fvj->fvi", R, X) + t[:, None]
    Wg = np.einsum("fij,fvj->fvi", Rg, Xg) + tg[:, None]
    std = clone.param_std
    return {"point": np.linalg.norm(W - Wg, axis=-1), "p": (P - Pg) / std,
            "rotation_deg": np.degrees(np.linalg.norm(so3_log(R @ np.swapaxes(Rg, 1, 2)), axis=-1)),
            "translation_mm": np.linalg.norm(t - tg, axis=-1)}


def evaluate(clone: Clone, track, truth, recovery_mm: float = 0.3) -> dict:
    """Compare a track with a ground truth.

    Args:
        clone: the clone tracked.
        track: a Track (`track_videos`' `.track`, `load_track`), or a track .npz path.
        truth: the ground truth (a Track with a pose[, blackout]) or a groundtruth.npz path.
        recovery_mm: point-error threshold of `recovery_frames`.
    Returns:
        dict: frames, point_error_mm_mean, point_error_mm_p99, p_rmse, p_rmse_per_param (list),
        rotation_error_deg_mean, translation_error_mm_mean, lost_frames, (recovery_frames).
    """
    track = Track.load(track) if isinstance(track, (str, Path)) else _posed(track, "track")
    truth = load_groundtruth(truth) if isinstance(truth, (str, Path)) else _posed(truth, "ground truth")
    e = per_frame_errors(clone, track, truth)
    F = len(e["point"])
    black = truth.blackout
    keep = ~black
    if not keep.any():
        raise EvaluateError("every frame of the ground truth is black")
    pts = e["point"][keep]
    out = {"frames": int(F),
           "point_error_mm_mean": float(pts.mean()),
           "point_error_mm_p99": float(np.percentile(pts, 99)),
           "p_rmse": float(np.sqrt((e["p"][keep] ** 2).mean())),
           "p_rmse_per_param": np.sqrt((e["p"][keep] ** 2).mean(0)).round(4).tolist(),
           "rotation_error_deg_mean": float(e["rotation_deg"][keep].mean()),
           "translation_error_mm_mean": float(e["translation_mm"][keep].mean()),
           "lost_frames": track.count(Status.LOST)}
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
