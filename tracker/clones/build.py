"""Guided linear analysis of a viseme capture (the paper's model building).

1. Rigid registration of every posture on the static points (removes head motion).
2. Parameters extracted in order, each one's scores normalised to unit variance, regressed on all
   points and subtracted from the residual:
   jaw_open (lower-teeth point height), jaw_advance (its residual depth),
   lip_protrusion (1st PC of the lip residuals), lip_stretch (next PC of the lip residuals),
   upper_lip_raise (1st PC of the upper-lip residuals), lower_lip_lower (1st PC of the lower-lip).
3. R0 = the model's reconstruction of the neutral posture, so P = 0 is the neutral face.

Capture file (.npz): `points` (N, n, 3) mm, `labels` (N,) str, and index arrays `lower_teeth`
(one index), `static`, `lips`, `upper_lip`, `lower_lip` (and optionally `jaw`); `neutral` names the
neutral label (default "sil").
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from render.files import numeric_array, read_npz
from render.errors import FapcloneError

PARAM_NAMES = ("jaw_open", "jaw_advance", "lip_protrusion", "lip_stretch",
               "upper_lip_raise", "lower_lip_lower")
PARAM_MEANINGS = (
    "jaw opening (lower-teeth point moving down)",
    "jaw advance (lower teeth moving forward)",
    "lip protrusion and rounding (lips forward, corners closer)",
    "lip stretching (corners apart)",
    "upper-lip vertical movement (up)",
    "lower-lip vertical movement (down), independent of the jaw",
)
SUBSETS = ("lower_teeth", "static", "lips", "upper_lip", "lower_lip")


class CaptureError(FapcloneError):
    """A capture file that cannot be analysed."""


@dataclass
class Model:
    """Result of the guided analysis.

    R0: (n, 3) neutral reconstruction; M: (3n, 6); scores: (N, 6) parameters of every posture
    (P = scores, neutral at 0); labels: (N,); variance_explained: (6,) fractions of the total
    variance of the registered capture; registered: (N, n, 3).
    """
    R0: np.ndarray
    M: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    variance_explained: np.ndarray
    registered: np.ndarray
    names: tuple = PARAM_NAMES

    @property
    def total_explained(self) -> float:
        return float(self.variance_explained.sum())

    def report(self) -> dict:
        return {"variance_explained": {n: float(v) for n, v in zip(self.names, self.variance_explained)},
                "total": self.total_explained, "postures": int(len(self.labels)),
                "points": int(self.R0.shape[0])}


def _procrustes(A: np.ndarray, B: np.ndarray):
    """Centroids, the best rotation R (A → B) and the reflection-corrected singular values."""
    ca, cb = A.mean(0), B.mean(0)
    H = (A - ca).T @ (B - cb)
    U, S, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return ca, cb, R, S * np.array([1.0, 1.0, d])


def kabsch(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation R, translation t minimising Σ‖R·A_i + t − B_i‖² (A, B (k, 3))."""
    ca, cb, R, _ = _procrustes(A, B)
    return R, cb - R @ ca


def similarity(A: np.ndarray, B: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Scale s, rotation R, translation t minimising Σ‖s·R·A_i + t − B_i‖² (Umeyama; A, B (k, 3))."""
    ca, cb, R, S = _procrustes(A, B)
    s = float(S.sum() / ((A - ca) ** 2).sum())
    return s, R, cb - s * R @ ca


def register(points: np.ndarray, static: np.ndarray, iterations: int = 3) -> np.ndarray:
    """Align every posture (N, n, 3) rigidly on its static points to their mean shape."""
    Y = points.copy()
    ref = Y[0, static]
    for _ in range(iterations):
        for i in range(len(Y)):
            R, t = kabsch(Y[i, static], ref)
            Y[i] = Y[i] @ R.T + t
        ref = Y[:, static].mean(0)
    return Y


def _coords(idx: np.ndarray) -> np.ndarray:
    """Flattened coordinate columns (x, y, z) of point indices."""
    idx = np.atleast_1d(idx)
    return (3 * idx[:, None] + np.arange(3)).reshape(-1)


def _first_pc(D: np.ndarray) -> np.ndarray:
    """Scores (N,) of the first principal component of D (N, k)."""
    U, S, _ = np.linalg.svd(D, full_matrices=False)
    return U[:, 0] * S[0]


def guided_pca(points: np.ndarray, labels, subsets: dict, neutral: str = "sil") -> Model:
    """Build the 6-parameter model of a capture (see the module docstring).

    Args:
        points: (N, n, 3) postures, mm.
        labels: (N,) posture names; one of them is `neutral`.
        subsets: index arrays `lower_teeth` (1), `static`, `lips`, `upper_lip`, `lower_lip`.
    """
    labels = np.asarray(labels).astype(str)
    N, n, _ = points.shape
    if len(np.atleast_1d(subsets["static"])) < 3:
        raise CaptureError("at least 3 static points are needed for registration")
    Y = register(points, np.asarray(subsets["static"]))
    mean = Y.mean(0).reshape(-1)
    D = Y.reshape(N, -1) - mean
    total = float((D ** 2).sum())
    lt = int(np.atleast_1d(subsets["lower_teeth"])[0])
    lips, up, lo = (np.asarray(subsets[k]) for k in ("lips", "upper_lip", "lower_lip"))

    def jaw_y(R):
        return -R[:, 3 * lt + 1]

    def jaw_z(R):
        return R[:, 3 * lt + 2]

    def pc(cols, sign_cols, sign_dir):
        def f(R):
            s = _first_pc(R[:, cols])
            # orient: positive along sign_dir on sign_cols (mean displacement)
            g = np.polyfit(s, R[:, sign_cols] @ sign_dir, 1)[0] if s.std() > 0 else 1.0
            return s if g >= 0 else -s
        return f

    lip_c, up_c, lo_c = _coords(lips), _coords(up), _coords(lo)
    X0 = mean.reshape(n, 3)
    # sign directions: protrusion = lips forward; stretch = corners outward; upper lip up; lower down
    fwd = np.tile([0.0, 0.0, 1.0], len(lips))
    outward = np.concatenate([[np.sign(X0[i, 0]), 0.0, 0.0] for i in lips])
    steps = (jaw_y, jaw_z, pc(lip_c, lip_c, fwd), pc(lip_c, lip_c, outward),
             pc(up_c, up_c, np.tile([0.0, 1.0, 0.0], len(up))),
             pc(lo_c, lo_c, np.tile([0.0, -1.0, 0.0], len(lo))))
    scores, loads, explained = [], [], []
    for step in steps:
        s = step(D)
        s = s - s.mean()
        sd = s.std()
        if sd < 1e-12:
            raise CaptureError("capture has no variation for a model parameter (degenerate capture)")
        s = s / sd
        m = D.T @ s / (s @ s)
        before = float((D ** 2).sum())
        D = D - np.outer(s, m)
        explained.append((before - float((D ** 2).sum())) / total)
        scores.append(s)
        loads.append(m)
    S = np.stack(scores, 1)
    M = np.stack(loads, 1)
    if neutral not in labels:
        raise CaptureError(f"capture has no neutral posture labelled {neutral!r}")
    s0 = S[np.flatnonzero(labels == neutral)[0]]
    R0 = (mean + M @ s0).reshape(n, 3)
    return Model(R0=R0, M=M, scores=S - s0, labels=labels,
                 variance_explained=np.array(explained), registered=Y)


def load_capture(path: str | Path) -> tuple[np.ndarray, np.ndarray, dict, str]:
    """Read and validate a capture file; returns points, labels, subsets, neutral label."""
    path = Path(path)
    data = read_npz(path, "capture", CaptureError)
    for k in ("points", "labels", *SUBSETS):
        if k not in data:
            raise CaptureError(f"{path}: capture lacks '{k}'")
    P = numeric_array(data["points"], f"{path}: points", CaptureError)
    if P.ndim != 3 or P.shape[2] != 3 or P.shape[0] < 8:
        raise CaptureError(f"{path}: points must be (N >= 8, n, 3), got {P.shape}")
    if not np.all(np.isfinite(P)):
        raise CaptureError(f"{path}: points contain NaN or infinite values")
    labels = np.asarray(data["labels"]).astype(str)
    if labels.shape != (P.shape[0],):
        raise CaptureError(f"{path}: labels must be ({P.shape[0]},)")
    subsets = {}
    for k in SUBSETS:
        idx = np.atleast_1d(numeric_array(data[k], f"{path}: subset '{k}'", CaptureError))
        if idx.ndim != 1 or np.any(idx != np.round(idx)):
            raise CaptureError(f"{path}: subset '{k}' must be a list of point indices")
        idx = idx.astype(np.int64)
        if idx.size == 0 or idx.min() < 0 or idx.max() >= P.shape[1]:
            raise CaptureError(f"{path}: subset '{k}' is empty or indexes outside 0..{P.shape[1] - 1}")
        subsets[k] = idx
    if len(subsets["static"]) < 3:
        raise CaptureError(f"{path}: at least 3 static points are needed for registration")
    neutral = str(data["neutral"]) if "neutral" in data else "sil"
    return P, labels, subsets, neutral


def capture_extras(path: str | Path, n_points: int) -> tuple[str | None, np.ndarray | None]:
    """The optional `speaker` name and `faces` (T, 3) point indices of a capture file (checked)."""
    path = Path(path)
    data = read_npz(path, "capture", CaptureError, keys=("speaker", "faces"))
    speaker = None
    if "speaker" in data:
        sp = np.asarray(data["speaker"])
        if sp.shape != () or sp.dtype.kind not in "US":
            raise CaptureError(f"{path}: speaker must be one name")
        speaker = str(sp)
    faces = None
    if "faces" in data:
        f = numeric_array(data["faces"], f"{path}: faces", CaptureError)
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or np.any(f != np.round(f)) \
                or f.min() < 0 or f.max() >= n_points:
            raise CaptureError(f"{path}: faces must be (T, 3) point indices in 0..{n_points - 1}")
        faces = f.astype(np.int64)
    return speaker, faces
