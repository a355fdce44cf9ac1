"""Fitting a clone to detected face landmarks: the head pose by PnP, then pose and P together by
Gauss-Newton on the reprojection error of the landmarks.

This is the independent eye of real-video tracking (docs/real_video.md): it initialises and
re-initialises the photometric fit, pulls it as a soft prior, and checks it. The recipe:

    correspondences (`landmark_model`): clone points X_i(P) = A_i + B_i·P matched to detector points
        l_i = Σ_k W_ik·landmark_k; a clone built from video has one vertex per landmark (dense), any
        other clone matches through its MPEG-4 feature points (`topology.FEATURE_POINTS`);
    pose (`pnp_pose`): cv2.solvePnP on the clone points at the current P;
    refinement (`fit_landmarks`): Levenberg–Marquardt on x = [P, δω, δt], residuals
        r_i = π(R_c(R_h X_i(P) + t_h) + t_c) − l_i in units of `sigma` (a fraction of the
        inter-ocular distance), Huber-weighted, plus the clone's prior on P (param_std) and, when
        given, a temporal prior towards a prediction.

Conventions as in `tracker.tracking.fit`: the head pose maps model → world, R_h ← exp([δω]×)·R_h.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from render.camera import Camera, project_camera_points
from render.shading import huber_cost, normal_equations, point_residuals, robust_weights
from render.clone import Clone
from render.errors import FapcloneError

from tracker.landmarks.topology import (FACE_OVAL, FEATURE_POINTS, INNER_LIP_LOWER, INNER_LIP_UPPER,
                                        LEFT_EYE_LOWER, LEFT_EYE_UPPER, N_LANDMARKS, N_MESH,
                                        RIGHT_EYE_LOWER, RIGHT_EYE_UPPER, fp_weights_matrix,
                                        interocular_px, lip_aperture)
from tracker.tracking.fit import State, gaussian_terms

#: Landmarks left out of the dense fit: the face oval (a silhouette contour that slides over the
#: surface as the head turns) and the eyelid margins (blinks are not speech).
EXCLUDED = frozenset(FACE_OVAL + RIGHT_EYE_UPPER[1:-1] + RIGHT_EYE_LOWER[1:-1] + LEFT_EYE_UPPER[1:-1]
                     + LEFT_EYE_LOWER[1:-1])
#: The detector calls the lips closed at an inner-lip gap (landmarks 13–14) of at most
#: CONTACT_APERTURE of the inter-ocular distance (as `clones.from_video.CLOSED`: GRID's /p/ reads
#: ≤ 0.015); it then still leaves 0.1–0.5 px between its inner-lip points, 0.3–0.7 mm on the face.
CONTACT_APERTURE = 0.02
#: Key of the dense landmark → vertex map in a clone's info.
INFO_KEY = "landmarks"


class LandmarkFitError(FapcloneError):
    """A clone without landmark correspondences, or unusable landmarks."""


@dataclass(frozen=True)
class LandmarkModel:
    """Clone points matched to detector landmarks.

    A: (L, 3) neutral clone points (mm, model frame); B: (L, 3, p) their articulation;
    W: (L, 478) detector weights (l = W @ landmarks); labels: L names ("lm 13" or an FP label);
    dense: whether the clone has one vertex per landmark.
    """

    A: np.ndarray
    B: np.ndarray
    W: np.ndarray
    labels: tuple[str, ...]
    dense: bool

    def points(self, P: np.ndarray) -> np.ndarray:
        """(L, 3) clone points at P."""
        return self.A + self.B @ np.asarray(P, np.float64)

    def detector(self, landmarks: np.ndarray) -> np.ndarray:
        """(L, 2) detector points from (478, ≥2) landmarks."""
        return self.W @ np.asarray(landmarks, np.float64)[:, :2]


def landmark_vertices(clone: Clone) -> np.ndarray | None:
    """(478,) clone vertex of each landmark for clones built from video, else None."""
    spec = clone.info.get(INFO_KEY)
    if not isinstance(spec, dict) or "vertices" not in spec:
        return None
    v = np.asarray(spec["vertices"], np.int64)
    if v.shape != (N_LANDMARKS,) or v.min() < 0 or v.max() >= clone.n_vertices:
        raise LandmarkFitError(f"clone {clone.name!r}: invalid landmark map in its metadata")
    return v


def landmark_model(clone: Clone) -> LandmarkModel:
    """The clone's landmark correspondences: dense (every mesh landmark but `EXCLUDED`) for clones
    built from video, else its feature points that have a landmark (FEATURE_POINTS)."""
    verts = landmark_vertices(clone)
    if verts is not None:
        keep = np.array([k for k in range(N_MESH) if k not in EXCLUDED])
        W = np.zeros((len(keep), N_LANDMARKS))
        W[np.arange(len(keep)), keep] = 1.0
        return LandmarkModel(clone.R0[verts[keep]], clone.M3[verts[keep]], W,
                             tuple(f"lm {k}" for k in keep), True)
    labels = [lab for lab in clone.fp_labels if lab in FEATURE_POINTS]
    if len(labels) < 6:
        raise LandmarkFitError(f"clone {clone.name!r} has {len(labels)} feature points with a face "
                               f"landmark (at least 6 are needed)")
    F0, MF = clone.fp_basis()
    rows = [clone.fp_index(lab) for lab in labels]
    return LandmarkModel(F0[rows], MF[rows], fp_weights_matrix(labels), tuple(labels), False)


def contact_landmarks(landmarks: np.ndarray, aperture: float = CONTACT_APERTURE) -> tuple[np.ndarray, bool]:
    """The landmarks with the inner lips brought to contact when the detector calls them closed.

    At a lip aperture (`topology.lip_aperture`) ≤ `aperture`, each pair of the inner-lip loop
    (upper point i, lower point i, corners excluded) is replaced by its midpoint in the image
    plane (x, y; the relative depth z is kept): the detector's own verdict, closed, made exact.
    Returns a copy (or the input, untouched) and whether it was applied.

    Args:
        landmarks: (478, ≥2) detector points, pixels.
    """
    lm = np.asarray(landmarks, np.float64)
    if not np.all(np.isfinite(lm[:, :2])) or not float(lip_aperture(lm)) <= aperture:
        return lm, False
    up, lo = list(INNER_LIP_UPPER[1:-1]), list(INNER_LIP_LOWER[1:-1])
    out = lm.copy()
    mid = 0.5 * (lm[up, :2] + lm[lo, :2])
    out[up, :2] = mid
    out[lo, :2] = mid
    return out, True


#: The inner-lip pairs: upper point i over lower point i of the inner-lip loop, the corners (shared by
#: both lips) left out; pair 4 is the midline (landmarks 13–14, FPs 2.2–2.3).
LIP_PAIRS = (INNER_LIP_UPPER[1:-1], INNER_LIP_LOWER[1:-1])
#: The components of each pair's offset the contact term holds (0 x, 1 y, 2 z of the head frame):
#: the vertical gap and the depth, so that the lips touch in 3D, not only as seen from the front.
CONTACT_AXES = (1, 2)


def inner_lip_offsets(R: np.ndarray) -> np.ndarray:
    """(pairs, 3, ...) upper minus lower point of each inner-lip pair (`LIP_PAIRS`) of a (478, 3, ...)
    head-frame array: a shape (mm, y up: [:, 1] is the gap, < 0 where the lips cross) or its
    articulation (478, 3, p). The one formula for the inner-lip pair gaps (the clone build's
    `from_video.lip_contact` and the tracker's contact term)."""
    R = np.asarray(R, np.float64)
    return R[list(LIP_PAIRS[0])] - R[list(LIP_PAIRS[1])]


@dataclass(frozen=True)
class LipContact:
    """The clone's inner-lip pair offsets as a linear function of P, for the contact term.

    A: (pairs, axes) neutral offsets (mm, head frame, `inner_lip_offsets` in `CONTACT_AXES`: the gap y,
    ≥ 0 and ≤ 0.3 mm at the contact neutral, and the depth z); B: (pairs, axes, p) their change per
    unit of P.
    """

    A: np.ndarray
    B: np.ndarray

    def offsets(self, P: np.ndarray) -> np.ndarray:
        """(pairs, axes) the pairs' offsets at P, mm."""
        return self.A + self.B @ np.asarray(P, np.float64)

    def gaps(self, P: np.ndarray) -> np.ndarray:
        """(pairs,) the pairs' vertical gaps at P (upper above lower), mm."""
        return self.offsets(P)[:, CONTACT_AXES.index(1)]


def lip_contact_model(clone: Clone) -> LipContact | None:
    """The inner-lip offset model of a clone built from video (None for other clones)."""
    verts = landmark_vertices(clone)
    if verts is None:
        return None
    ax = list(CONTACT_AXES)
    return LipContact(inner_lip_offsets(clone.R0[verts])[:, ax], inner_lip_offsets(clone.M3[verts])[:, ax])


def contact_terms(contact: LipContact, state: State, sigma_mm: float, weight: float = 1.0):
    """The inner-lip contact term of a Gauss-Newton cost: residuals (offsets(P) − offsets(0)) / sigma_mm
    of every pair and axis (the lips held as they touch at the contact neutral, in 3D), quadratic,
    scaled by `weight`.

    Returns H (p + 6, p + 6), g (p + 6,) and the cost ½·weight·Σ r²."""
    p = contact.B.shape[-1]
    r = ((contact.offsets(state.P) - contact.A) / sigma_mm).reshape(-1)
    J = np.zeros((len(r), p + 6))
    J[:, :p] = contact.B.reshape(-1, p) / sigma_mm
    H, g = normal_equations(r, J, np.full(len(r), weight))
    return H, g, 0.5 * weight * float(r @ r)


# --------------------------------------------------------------------- pose
def pnp_pose(model: LandmarkModel, camera: Camera, landmarks: np.ndarray, P=None) -> State:
    """Head pose (model → world) from the detector landmarks by cv2.solvePnP (SQPnP, then iterative
    refinement) with the clone points at P (neutral by default)."""
    P = np.zeros(model.B.shape[2]) if P is None else np.asarray(P, np.float64)
    X = model.points(P)
    uv = model.detector(landmarks)
    dist = camera.dist if camera.dist.size else np.zeros(5)
    ok, rvec, tvec = cv2.solvePnP(X, uv, camera.K, dist, flags=cv2.SOLVEPNP_SQPNP)
    if not ok:
        raise LandmarkFitError("PnP failed on the landmarks")
    ok, rvec, tvec = cv2.solvePnP(X, uv, camera.K, dist, rvec, tvec, True, flags=cv2.SOLVEPNP_ITERATIVE)
    Rpc = cv2.Rodrigues(rvec)[0]                  # model → camera
    R = camera.R.T @ Rpc                          # model → world
    t = camera.R.T @ (tvec.reshape(3) - camera.t)
    return State(P.copy(), R, t)


# --------------------------------------------------------------- refinement
@dataclass(frozen=True)
class LandmarkFit:
    """Outcome of `fit_landmarks`.

    state: the estimate; rms_px: RMS reprojection error (pixels, unweighted);
    nme: mean point error over the inter-ocular distance; errors_px: (L,) per-point errors;
    iterations: LM iterations run.
    """

    state: State
    rms_px: float
    nme: float
    errors_px: np.ndarray
    iterations: int


def project_state(model: LandmarkModel, camera: Camera, state: State) -> np.ndarray:
    """(L, 2) pixels of the clone's landmark points at `state`."""
    Xw = model.points(state.P) @ state.R.T + state.t
    return project_camera_points(camera, camera.to_camera(Xw))


def residual_jacobian(model: LandmarkModel, camera: Camera, state: State, target: np.ndarray):
    """Reprojection residuals (2L,) (pixels) and their Jacobian (2L, p + 6) with respect to
    x = [P, δω, δt] (left rotation increment, as `State.step`): one compiled pass over the points
    (`render.shading.point_residuals`)."""
    return point_residuals(camera, model.A, model.B, state.P, state.R, state.t, target)


def landmark_terms(model: LandmarkModel, camera: Camera, target: np.ndarray, state: State, sigma_px: float,
                   huber: float = 2.0, weight: float = 1.0, jacobian: bool = True):
    """The landmarks' share of a Gauss-Newton cost at `state`: residuals in units of `sigma_px`,
    Huber-weighted (threshold `huber` sigmas: render.shading's robust weights, normal equations
    and Huber cost), scaled by `weight`.

    Args:
        target: (L, 2) detector points of `model` (`LandmarkModel.detector`).
    Returns:
        H (p + 6, p + 6), g (p + 6,) (None without jacobian) and the cost
        ½·Σ ρ(r/σ) · weight.
    """
    r, J = residual_jacobian(model, camera, state, target)
    r = r / sigma_px
    cost = weight * huber_cost(r, huber)
    if not jacobian:
        return None, None, cost
    w = robust_weights(r, np.ones(len(r), bool), scale=1.0, k=huber)
    H, g = normal_equations(r, J / sigma_px, weight * w)
    return H, g, cost


def fit_landmarks(clone: Clone, model: LandmarkModel, camera: Camera, landmarks: np.ndarray,
                  init: State | None = None, prediction: State | None = None, sigma: float = 0.01,
                  prior_std: float = 1.0, temporal_std: tuple[float, float, float] = (0.5, 2.0, 4.0),
                  huber: float = 2.0, iterations: int = 10, fit_params: bool = True) -> LandmarkFit:
    """Fit P and the head pose to one frame's landmarks.

    Args:
        landmarks: (478, ≥2) detector points, pixels.
        init: starting state (default: PnP at neutral P).
        prediction: optional state the temporal prior pulls to (stds: P in param_std, rotation in
            degrees, translation in mm).
        sigma: landmark noise, fraction of the inter-ocular distance (0.01 ≈ 0.5 px on GRID).
        prior_std: Gaussian prior on P in units of the clone's param_std.
        huber: Huber threshold in units of sigma.
        fit_params: False fits the pose only (P held at init's).
    """
    lm = np.asarray(landmarks, np.float64)
    if lm.shape[0] != N_LANDMARKS or not np.all(np.isfinite(lm[:, :2])):
        raise LandmarkFitError(f"landmarks must be ({N_LANDMARKS}, 2+) finite values")
    target = model.detector(lm)
    iod = float(interocular_px(lm))
    if not iod > 1.0:
        raise LandmarkFitError("degenerate landmarks (no inter-ocular distance)")
    s = sigma * iod
    p = clone.n_params
    std = clone.param_std
    state = init.copy() if init is not None else pnp_pose(model, camera, lm)
    free = np.arange(p + 6) if fit_params else np.arange(p, p + 6)

    def cost_terms(st: State, jac: bool):
        H, g, cost = landmark_terms(model, camera, target, st, s, huber, jacobian=jac)
        h, gp, cp = gaussian_terms(st, std, prior_std, prediction, temporal_std)
        if jac:
            H[np.diag_indices_from(H)] += h
            g += gp
        return cost + cp, H, g

    lam = 1e-3
    cost, H, g = cost_terms(state, True)
    it = 0
    for it in range(1, iterations + 1):
        Hf, gf = H[np.ix_(free, free)], g[free]
        D = np.diag(np.maximum(np.diag(Hf), 1e-9))
        try:
            d = -np.linalg.solve(Hf + lam * D, gf)
        except np.linalg.LinAlgError:
            break
        dx = np.zeros(p + 6)
        dx[free] = d
        cand = state.step(dx)
        c2, H2, g2 = cost_terms(cand, True)
        if c2 <= cost:
            converged = cost - c2 < 1e-6 * max(cost, 1.0)
            state, cost, H, g = cand, c2, H2, g2
            lam = max(lam * 0.3, 1e-7)
            if converged:
                break
        else:
            lam *= 10.0
            if lam > 1e6:
                break
    err = np.linalg.norm(project_state(model, camera, state) - target, axis=1)
    return LandmarkFit(state, float(np.sqrt((err ** 2).mean())), float(err.mean() / iod), err, it)
