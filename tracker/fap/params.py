"""Clone → FAP conversion: the linear map FAP = A·P of a clone, head rotation ↔ FAPs 48–50.

A FAP moving a feature point is the displacement of that point from the neutral posture along the
FAP's axis and sign (tables.Fap.axis/sign), in its FAPU (Clone.fapu()). With FP(P) = F0 + MF·P
(Clone.fp_basis()) this is linear: FAP_k = sign_k · MF[fp_k, axis_k, :] · P / FAPU_k = A[k]·P.

Head rotation (FAPs 48 pitch, 49 yaw, 50 roll, in AU = 1e-5 rad): R_fap = R_refᵀ·R_h where R_h is
the head pose (model → world) and R_ref the orientation of the frontal neutral head (default
FRONTAL: facing camera 0, whose frame is OpenCV's x right, y down, z forward). R_fap is decomposed
as Ry(yaw)·Rx(pitch)·Rz(roll) in the head frame (+x the face's left, +y up, +z forward); with the
table's positive directions all three are right-handed rotations: pitch > 0 about +x turns the
face down, yaw > 0 about +y turns it to its left, roll > 0 about +z tilts it to its right.
"""
from __future__ import annotations

import numpy as np

from render.camera import so3_exp, so3_log

from .errors import FapError
from .stream import VALUE_LIMIT, FapStream
from .tables import FAPS, HEAD_FAPS, N_FAPS

#: Orientation (model → world) of a frontal neutral head facing camera 0.
FRONTAL = np.diag([1.0, -1.0, -1.0])
AU = 1e-5
#: A FAP moving less than this (FAP units per unit parameter, i.e. per std over the capture)
#: is not realised by the clone: below one integer FAP unit it is lost in quantisation.
REALISED_TOL = 1.0


def fap_matrix(clone) -> np.ndarray:
    """(68, p) float64 A with FAP = A·P for every FAP moving a feature point the clone has
    (zero rows for the others: high-level, rotations, dilations, missing feature points)."""
    fapu = clone.fapu()
    F0, MF = clone.fp_basis()
    A = np.zeros((N_FAPS, clone.n_params))
    for f in FAPS:
        if f.axis is None or f.feature_point not in clone.fp_labels:
            continue
        u = fapu.get(f.fapu)
        if u is None or not np.isfinite(u) or u <= 0:
            continue
        A[f.number - 1] = f.sign * MF[clone.fp_index(f.feature_point), f.axis] / u
    return A


def realised_mask(clone) -> np.ndarray:
    """(68,) bool: the speech FAPs the clone realises (non-zero rows of A)."""
    return np.abs(fap_matrix(clone)).max(1) > REALISED_TOL


def realised_faps(clone, head: bool = False) -> list[int]:
    """FAP numbers the clone realises from P (and 48–50 if head=True)."""
    nums = [int(k) + 1 for k in np.flatnonzero(realised_mask(clone))]
    return sorted(nums + list(HEAD_FAPS)) if head else nums


def faps_from_params(clone, P: np.ndarray, rotation: np.ndarray | None = None,
                     R_ref: np.ndarray = FRONTAL) -> tuple[np.ndarray, np.ndarray]:
    """Float FAPs of postures P.

    Args:
        P: (N, p) or (p,) parameters; rotation: optional (N, 3) axis-angle head rotations
            (model → world) or (N, 3, 3) matrices.
    Returns:
        values (N, 68) float64 (0 where not realised), mask (68,) bool of the FAPs produced.
    """
    P = np.atleast_2d(np.asarray(P, np.float64))
    if P.shape[-1] != clone.n_params or not np.all(np.isfinite(P)):
        raise FapError(f"P must be finite with shape (N, {clone.n_params}), got {P.shape}")
    A = fap_matrix(clone)
    mask = np.abs(A).max(1) > REALISED_TOL
    values = P @ (A * mask[:, None]).T
    if rotation is not None:
        values[:, np.array(HEAD_FAPS) - 1] = head_faps(rotation, R_ref)
        mask[np.array(HEAD_FAPS) - 1] = True
    return values, mask


def head_faps(rotation: np.ndarray, R_ref: np.ndarray = FRONTAL) -> np.ndarray:
    """(N, 3) float FAPs 48–50 (pitch, yaw, roll in AU) of head rotations (N, 3) axis-angle or (N, 3, 3)."""
    R = np.asarray(rotation, np.float64)
    if R.ndim == 1 or R.shape[-2:] != (3, 3):
        R = so3_exp(R.reshape(-1, 3))
    if not np.all(np.isfinite(R)):
        raise FapError("head rotations must be finite")
    Rf = np.asarray(R_ref).T @ R.reshape(-1, 3, 3)
    pitch = np.arcsin(np.clip(-Rf[:, 1, 2], -1, 1))
    yaw = np.arctan2(Rf[:, 0, 2], Rf[:, 2, 2])
    roll = np.arctan2(Rf[:, 1, 0], Rf[:, 1, 1])
    return np.stack([pitch, yaw, roll], -1) / AU


def head_rotation(faps: np.ndarray, R_ref: np.ndarray = FRONTAL) -> np.ndarray:
    """(N, 3) axis-angle head rotations (model → world) from FAPs 48–50 (N, 3) in AU."""
    a = np.asarray(faps, np.float64).reshape(-1, 3) * AU
    ex, ey, ez = np.eye(3)
    R = so3_exp(a[:, 1:2] * ey) @ so3_exp(a[:, 0:1] * ex) @ so3_exp(a[:, 2:3] * ez)
    return so3_log(np.asarray(R_ref) @ R)


def param_bounds(clone, margin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) (p,) each: the clone's parameter ranges widened by `margin` of their span (what
    Interpreter and `stream_from_params(clamp=True)` clamp P to)."""
    lo, hi = clone.param_ranges[:, 0], clone.param_ranges[:, 1]
    span = hi - lo
    return lo - margin * span, hi + margin * span


def clamp_params(clone, P: np.ndarray) -> tuple[np.ndarray, dict[str, int]]:
    """(P clamped to the clone's parameter ranges, {parameter: values clamped})."""
    P = np.atleast_2d(np.asarray(P, np.float64))
    lo, hi = param_bounds(clone)
    out = (P < lo) | (P > hi)
    names = list(clone.param_names)
    counts = {(names[j] if j < len(names) else f"P{j}"): int(out[:, j].sum())
              for j in np.flatnonzero(out.any(0))}
    return np.clip(P, lo, hi), counts


def stream_from_params(clone, P: np.ndarray, rotation: np.ndarray | None = None, fps: float = 25.0,
                       faps: list[int] | None = None, name: str = "",
                       R_ref: np.ndarray = FRONTAL, clamp: bool = False) -> FapStream:
    """An integer FapStream (frames 0..N−1) of the FAPs the clone realises, or of `faps` (those of
    them the clone can produce: any non-zero row of A, and 48–50 when rotations are given).

    clamp: clamp P to the clone's parameter ranges first (`clamp_params`, as Interpreter does);
    the counts go to `info["clamped_params"]`. FapError if a FAP does not fit in ±VALUE_LIMIT.
    """
    clamped = {}
    if clamp:
        P, clamped = clamp_params(clone, P)
    values, mask = faps_from_params(clone, P, rotation, R_ref)
    if faps is not None:  # explicit FAPs: any linear one (even below REALISED_TOL) or 48-50
        faps = np.asarray(faps, int)
        if np.any((faps < 3) | (faps > N_FAPS)):
            raise FapError("FAP numbers must be 3..68")
        A = fap_matrix(clone)
        sel = np.zeros(N_FAPS, bool)
        sel[faps - 1] = True
        lin = sel & (np.abs(A).max(1) > 0)
        values[:, lin] = np.atleast_2d(P) @ A[lin].T
        mask = sel & (lin | mask)
    n = len(values)
    values = np.where(mask, np.rint(values), 0)
    if np.any(np.abs(values) > VALUE_LIMIT):
        k = int(np.argmax((np.abs(values) > VALUE_LIMIT).any(0)))
        raise FapError(f"FAP {k + 1} reaches {np.abs(values[:, k]).max():.3g}, beyond ±{VALUE_LIMIT} "
                       "(P far outside the clone's parameter ranges?)")
    s = FapStream(fps, np.arange(n), np.broadcast_to(mask, (n, N_FAPS)), values.astype(np.int64),
                  np.zeros((n, 4), np.int64), np.zeros((n, 6), np.int64), name or clone.name)
    if clamped:
        s.info["clamped_params"] = clamped
    return s
