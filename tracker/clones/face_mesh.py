"""The mesh of a clone built from video: MediaPipe's face topology carrying the speaker's model,
opened at the mouth and eyes, with an inner mouth, teeth, a static skull and ears.

Given the model on the 478 landmarks (R0 (478, 3) mm, M (478, 3, p)), `build_face_mesh` assembles:

    face       the 468 canonical vertices (vertex i = landmark i) and their 898 triangles minus the
               18 closing the mouth and the 2 × 14 closing the eyes: R0/M as the model says;
    eyes       each eye hole filled by a fan around the iris centre (landmarks 468, 473);
    cavity     a bag behind the inner-lip loop (three rings and a back wall): each ring vertex moves
               like its lip vertex, fading with depth, towards the jaw (the chin, 152) on the lower
               half and towards the skull on the upper;
    teeth      two arches behind the lips: upper static, lower riding on the jaw (0.8 × the chin's
               motion: the incisors sit nearer the condyle than the menton);
    skull      rings from the face oval round the back of the head (an ellipsoid), static but for the
               first ring (half its oval vertex's motion, so the seam stretches smoothly);
    ears       a disc on each side of the skull at the tragus, static.

Texture atlas (u right, v down, [0, 1]²): the canonical face map in v ∈ [0, 0.78], then a band
v ∈ [0.80, 1] split into cavity, upper teeth, lower teeth, skull and ears (`ATLAS`). Feature points:
the landmark ones (`topology.FEATURE_POINTS`), the ears (10.1–10.6) and the skull top (11.4).
The geometry of the inner parts is an assumption (no camera sees it at rest); its sizes are
stated below as constants.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from render.clone import PARTS

from tracker.landmarks.topology import (CHIN, EYE_TRIANGLES, FACE_OVAL, FEATURE_POINTS, INNER_LIP_LOWER,
                                        INNER_LIP_UPPER, LEFT_EYE_LOWER, LEFT_EYE_UPPER, LEFT_IRIS,
                                        MOUTH_TRIANGLES, N_LANDMARKS, N_MESH, RIGHT_EYE_LOWER,
                                        RIGHT_EYE_UPPER, RIGHT_IRIS, CanonicalFace)

#: Atlas rectangles (u0, v0, u1, v1) of each part.
ATLAS = {
    "face": (0.0, 0.0, 1.0, 0.78),
    "mouth_cavity": (0.005, 0.80, 0.245, 0.995),
    "upper_teeth": (0.255, 0.80, 0.495, 0.995),
    "lower_teeth": (0.505, 0.80, 0.745, 0.995),
    "skull": (0.755, 0.80, 0.875, 0.995),
    "ears": (0.885, 0.80, 0.995, 0.995),
}
#: Cavity rings: (depth behind the lip loop mm, width factor, half-height added mm, motion kept).
CAVITY_RINGS = ((4.0, 1.0, 3.0, 0.8), (14.0, 1.1, 10.0, 0.5), (26.0, 0.8, 12.0, 0.25))
CAVITY_DEPTH_MM = 32.0
#: Teeth: arch half-width (× half the inner mouth width), height, setback behind the inner lips at
#: the midline and at the ends (mm), and the lower incisors' share of the chin's motion.
TEETH_HALF_WIDTH = 0.85
TEETH_HEIGHT_MM = 9.0
TEETH_SETBACK_MM = (5.0, 13.0)
LOWER_TEETH_JAW_SHARE = 0.8
#: Skull: rings between the face oval and the back pole; head length (nose bridge to the back of
#: the head) and height of the vertex above the forehead landmark 10 (adult means, mm).
SKULL_RINGS = 6
HEAD_DEPTH_MM = 190.0
SKULL_ABOVE_MM = 50.0


@dataclass
class FaceMesh:
    """Geometry of a clone built from video (see the module docstring).

    R0: (V, 3) mm; M: (3V, p) rows x1 y1 z1 …; faces: (T, 3) int32; uv: (V, 2); part: (V,) int8;
    fp_labels / fp_vertices (F, 3) / fp_weights (F, 3); landmark_vertices: (478,) vertex of each
    landmark (the identity: landmark i is vertex i).
    """

    R0: np.ndarray
    M: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    part: np.ndarray
    fp_labels: tuple[str, ...]
    fp_vertices: np.ndarray
    fp_weights: np.ndarray
    landmark_vertices: np.ndarray = field(default_factory=lambda: np.arange(N_LANDMARKS))


class _Builder:
    """Accumulates vertices (position, motion rows, uv, part) and triangles."""

    def __init__(self, p: int):
        self.p = p
        self.X: list[np.ndarray] = []
        self.M: list[np.ndarray] = []
        self.uv: list[np.ndarray] = []
        self.part: list[np.ndarray] = []
        self.faces: list[np.ndarray] = []
        self.n = 0

    def add(self, X, M, uv, part: str) -> np.ndarray:
        X = np.atleast_2d(np.asarray(X, np.float64))
        idx = np.arange(self.n, self.n + len(X))
        self.X.append(X)
        self.M.append(np.asarray(M, np.float64).reshape(len(X), 3, self.p))
        self.uv.append(np.atleast_2d(np.asarray(uv, np.float64)))
        self.part.append(np.full(len(X), PARTS.index(part), np.int8))
        self.n += len(X)
        return idx

    def triangles(self, faces, toward=None, outward_from=None) -> None:
        """Add triangles (global indices), each oriented to face `toward` (a point) or away from
        `outward_from` (a point)."""
        f = np.asarray(faces, np.int64).reshape(-1, 3)
        X = np.concatenate(self.X)
        a, b, c = X[f[:, 0]], X[f[:, 1]], X[f[:, 2]]
        nrm = np.cross(b - a, c - a)
        cen = (a + b + c) / 3
        d = (np.asarray(toward) - cen) if toward is not None else (cen - np.asarray(outward_from))
        flip = np.einsum("ij,ij->i", nrm, d) < 0
        f[flip] = f[flip][:, [0, 2, 1]]
        self.faces.append(f)

    def result(self):
        return (np.concatenate(self.X), np.concatenate(self.M), np.concatenate(self.uv),
                np.concatenate(self.part), np.concatenate(self.faces).astype(np.int32))


def _rect_uv(uv01: np.ndarray, rect) -> np.ndarray:
    """Map [0, 1]² coordinates into an atlas rectangle."""
    u0, v0, u1, v1 = rect
    return np.stack([u0 + uv01[:, 0] * (u1 - u0), v0 + uv01[:, 1] * (v1 - v0)], 1)


def _grid_uv(rows: int, cols: int, rect) -> np.ndarray:
    """UVs of a rows × cols vertex grid (row-major) filling an atlas rectangle."""
    r, c = np.meshgrid(np.linspace(0, 1, rows), np.linspace(0, 1, cols), indexing="ij")
    return _rect_uv(np.stack([c.ravel(), r.ravel()], 1), rect)


def _grid_faces(idx: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """Two triangles per cell of a row-major rows × cols index grid."""
    g = idx.reshape(rows, cols)
    a, b, c, d = g[:-1, :-1], g[:-1, 1:], g[1:, :-1], g[1:, 1:]
    return np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])


def face_uv(canonical: CanonicalFace) -> np.ndarray:
    """(478, 2) atlas UVs of the landmarks: the canonical map squeezed into ATLAS["face"]; the iris
    points take the UV of the canonical eye surface they lie on (frontal projection)."""
    uv = np.zeros((N_LANDMARKS, 2))
    raw = canonical.uv
    lo, hi = raw.min(0), raw.max(0)
    u0, v0, u1, v1 = ATLAS["face"]
    scale = min((u1 - u0) / (hi[0] - lo[0]), (v1 - v0) / (hi[1] - lo[1]))
    uv[:N_MESH] = np.stack([u0 + (raw[:, 0] - lo[0]) * scale, v0 + (raw[:, 1] - lo[1]) * scale], 1)
    V2 = canonical.vertices[:, :2]
    tris = canonical.triangles[list(EYE_TRIANGLES["right"]) + list(EYE_TRIANGLES["left"])]
    for k in range(N_MESH, N_LANDMARKS):
        best = None
        for t in tris:
            a, b, c = V2[t]
            T = np.array([b - a, c - a]).T
            try:
                l1, l2 = np.linalg.solve(T, V2[k] - a)
            except np.linalg.LinAlgError:
                continue
            w = np.array([1 - l1 - l2, l1, l2])
            score = w.min()
            if best is None or score > best[0]:
                best = (score, t, np.clip(w, 0, 1) / np.clip(w, 0, 1).sum())
        uv[k] = best[2] @ uv[best[1]]
    return uv


def _ring_faces(rings, cap: int) -> list[tuple[int, int, int]]:
    """Triangles joining closed vertex rings of equal length in order (two per quad), then the
    last ring to the `cap` vertex (orientation is fixed by `_Builder.triangles`)."""
    n = len(rings[0])
    faces = []
    for r0, r1 in zip(rings[:-1], rings[1:]):
        for j in range(n):
            a, b, c, d = r0[j], r0[(j + 1) % n], r1[j], r1[(j + 1) % n]
            faces += [(a, c, b), (b, c, d)]
    return faces + [(rings[-1][j], rings[-1][(j + 1) % n], cap) for j in range(n)]


def _loop(upper, lower) -> list[int]:
    """Closed loop from an upper contour (corner → corner) and a lower one sharing its corners."""
    return list(upper) + list(lower[-2:0:-1])


def build_face_mesh(R0: np.ndarray, M: np.ndarray, canonical: CanonicalFace) -> FaceMesh:
    """Assemble the clone geometry from the landmark model (R0 (478, 3) mm, M (478, 3, p))."""
    p = M.shape[2]
    b = _Builder(p)
    uv = face_uv(canonical)
    face_idx = b.add(R0, M, uv, "skin")
    b.part[0][N_MESH:] = PARTS.index("eye")                         # iris points
    drop = set(MOUTH_TRIANGLES) | set(EYE_TRIANGLES["right"]) | set(EYE_TRIANGLES["left"])
    keep = [i for i in range(len(canonical.triangles)) if i not in drop]
    b.faces.append(canonical.triangles[keep].astype(np.int64))
    front = R0[:N_MESH].mean(0) + np.array([0.0, 0.0, 500.0])
    _eyes(b, R0, front)
    _cavity(b, R0, M)
    teeth = _teeth(b, R0, M)
    skull = _skull(b, R0, M)
    ears = _ears(b, R0, skull)
    X, MM, UV, part, faces = b.result()
    labels, verts, weights = _feature_points(face_idx, teeth, skull, ears, X)
    return FaceMesh(R0=X, M=MM.reshape(-1, p), faces=faces, uv=UV, part=part, fp_labels=labels,
                    fp_vertices=verts, fp_weights=weights)


def _eyes(b: _Builder, R0, front) -> None:
    for upper, lower, iris in ((RIGHT_EYE_UPPER, RIGHT_EYE_LOWER, RIGHT_IRIS),
                               (LEFT_EYE_UPPER, LEFT_EYE_LOWER, LEFT_IRIS)):
        loop = _loop(upper, lower)
        fan = [(loop[j], loop[(j + 1) % len(loop)], iris) for j in range(len(loop))]
        b.triangles(fan, toward=front)


def _mouth_frame(R0):
    """Centre of the inner-lip loop and the inner mouth half-width (mm) at the neutral."""
    loop = _loop(INNER_LIP_UPPER, INNER_LIP_LOWER)
    c = R0[loop].mean(0)
    half = 0.5 * abs(R0[INNER_LIP_UPPER[-1], 0] - R0[INNER_LIP_UPPER[0], 0])
    return loop, c, max(half, 5.0)


def _cavity(b: _Builder, R0, M) -> None:
    loop, c, _ = _mouth_frame(R0)
    L = R0[loop]
    lower = L[:, 1] < c[1]
    n = len(loop)
    rect = ATLAS["mouth_cavity"]
    nr = len(CAVITY_RINGS) + 2
    # the lip loop again, with cavity UVs (a seam: same positions and motion as the lip vertices)
    rings = [b.add(L, M[loop], _rect_uv(np.stack([np.arange(n) / n, np.zeros(n)], 1), rect), "mouth_cavity")]
    for k, (depth, width, half_h, keep) in enumerate(CAVITY_RINGS, 1):
        X = c + width * (L - c)
        X[:, 1] += np.where(lower, -half_h, half_h)
        X[:, 2] = c[2] - depth
        jaw = np.where(lower[:, None, None], M[CHIN][None], 0.0)
        MM = keep * M[loop] + (1 - keep) * jaw
        uv01 = np.stack([np.arange(n) / n, np.full(n, k / (nr - 1))], 1)
        rings.append(b.add(X, MM, _rect_uv(uv01, rect), "mouth_cavity"))
    back_c = c - np.array([0.0, 0.0, CAVITY_DEPTH_MM])
    back = b.add(back_c, 0.5 * M[CHIN], _rect_uv(np.array([[0.5, 1.0]]), rect), "mouth_cavity")[0]
    b.triangles(_ring_faces(rings, back), toward=c + np.array([0.0, 0.0, 60.0]))


def _teeth(b: _Builder, R0, M) -> dict:
    _, c, half = _mouth_frame(R0)
    x = np.linspace(-TEETH_HALF_WIDTH * half, TEETH_HALF_WIDTH * half, 11)
    front_z = min(R0[INNER_LIP_UPPER[5], 2], R0[INNER_LIP_LOWER[5], 2])
    s0, s1 = TEETH_SETBACK_MM
    z = front_z - s0 - (s1 - s0) * (x / x[-1]) ** 2
    lip_y = 0.5 * (R0[INNER_LIP_UPPER[5], 1] + R0[INNER_LIP_LOWER[5], 1])
    out = {}
    for name, y0, y1, dz, motion in (
            ("upper_teeth", lip_y + 0.5, lip_y + 0.5 + TEETH_HEIGHT_MM, 0.0, np.zeros_like(M[CHIN])),
            ("lower_teeth", lip_y - TEETH_HEIGHT_MM, lip_y + 0.5, -2.0, LOWER_TEETH_JAW_SHARE * M[CHIN])):
        rows = 3
        ys = np.linspace(y1, y0, rows)                            # top row first
        X = np.array([[xi, yi, zi + dz] for yi in ys for xi, zi in zip(x, z)])
        MM = np.repeat(motion[None], len(X), 0)
        idx = b.add(X, MM, _grid_uv(rows, len(x), ATLAS[name]), name)
        b.triangles(_grid_faces(idx, rows, len(x)), toward=c + np.array([0.0, 0.0, 300.0]))
        out[name] = idx.reshape(rows, len(x))
    return out


def _skull(b: _Builder, R0, M) -> dict:
    """Rings from the face oval to the back pole of a head ellipsoid (adult proportions around the
    face: breadth 1.1 × the oval's, the vertex `SKULL_ABOVE_MM` above the forehead landmark 10,
    `HEAD_DEPTH_MM` from the nose bridge to the back). Ring k sits at w_k of the way from its oval
    vertex to the ellipsoid point in a direction turning from the oval's towards the back."""
    oval = np.asarray(FACE_OVAL)
    B = R0[oval]
    lo, hi = B.min(0), B.max(0)
    top = R0[10, 1] + SKULL_ABOVE_MM
    y_c = R0[168, 1]
    axes = np.array([0.55 * (hi[0] - lo[0]), top - y_c, 0.5 * HEAD_DEPTH_MM])
    centre = np.array([0.0, y_c, R0[168, 2] - 0.5 * HEAD_DEPTH_MM])
    back_dir = np.array([0.0, 0.15, -1.0]) / np.linalg.norm([0.0, 0.15, -1.0])
    d0 = B - centre
    d0 /= np.linalg.norm(d0, axis=1, keepdims=True)
    n = len(oval)
    rect = ATLAS["skull"]
    # the oval again, with skull UVs (a seam: same positions and motion as the face's boundary)
    rings = [b.add(B, M[oval], _rect_uv(np.stack([np.arange(n) / n, np.zeros(n)], 1), rect), "skull")]
    ramp = np.minimum(1.0, np.array([0.45, 0.8] + [1.0] * SKULL_RINGS))
    for k in range(1, SKULL_RINGS + 1):
        s = k / (SKULL_RINGS + 1)
        dirs = (1 - s) * d0 + s * back_dir
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        E = centre + dirs / np.sqrt(((dirs / axes) ** 2).sum(1))[:, None]
        w = ramp[k - 1]
        X = (1 - w) * B + w * E
        MM = (1 - w) * M[oval] if k <= 2 else np.zeros((n, 3, M.shape[2]))
        uv01 = np.stack([np.arange(n) / n, np.full(n, s)], 1)
        rings.append(b.add(X, MM, _rect_uv(uv01, rect), "skull"))
    pole = b.add(centre + back_dir / np.sqrt(((back_dir / axes) ** 2).sum()), np.zeros((1, 3, M.shape[2])),
                 _rect_uv(np.array([[0.5, 1.0]]), rect), "skull")[0]
    b.triangles(_ring_faces(rings, pole), outward_from=centre)
    X = np.concatenate(b.X)
    top_v = max(np.concatenate(rings[1:]), key=lambda i: X[i, 1])
    return {"centre": centre, "axes": axes, "top": int(top_v)}


def _ears(b: _Builder, R0, skull: dict) -> dict:
    """A disc on each side: centre at the tragus height (between the eye corners and the mouth),
    on the ellipsoid's side, its rim tilted 15° back."""
    centre, axes = skull["centre"], skull["axes"]
    y = 0.5 * (R0[33, 1] + R0[61, 1])
    out = {}
    rect = ATLAS["ears"]
    m = 12
    ang = np.linspace(0, 2 * np.pi, m, endpoint=False)
    for side, sgn in (("left", 1.0), ("right", -1.0)):
        c = np.array([sgn * axes[0] * 0.97, y, centre[2] + 0.25 * axes[2]])
        rim = np.stack([np.full(m, c[0]) + sgn * 6.0 * (1 + np.sin(ang)) / 2,
                        c[1] + 30.0 * np.sin(ang), c[2] - 14.0 * np.cos(ang) - 6.0 * np.sin(ang)], 1)
        X = np.vstack([c, rim])
        half = (0.0, 0.5) if side == "left" else (0.5, 1.0)
        uv01 = np.vstack([[np.mean(half), 0.5],
                          np.stack([half[0] + (half[1] - half[0]) * (0.5 + 0.45 * np.cos(ang)),
                                    0.5 + 0.45 * np.sin(ang)], 1)])
        idx = b.add(X, np.zeros((m + 1, 3, b.p)), _rect_uv(uv01, rect), "skull")
        b.triangles([(idx[0], idx[1 + j], idx[1 + (j + 1) % m]) for j in range(m)],
                    toward=c + np.array([sgn * 200.0, 0.0, 60.0]))
        top = idx[1 + int(np.argmax(rim[:, 1]))]
        bottom = idx[1 + int(np.argmin(rim[:, 1]))]
        backmost = idx[1 + int(np.argmin(rim[:, 2]))]
        out[side] = (int(top), int(backmost), int(bottom))
    return out


def _feature_points(face_idx, teeth, skull, ears, X):
    fps: dict[str, tuple[list[int], list[float]]] = {}
    for lab, spec in FEATURE_POINTS.items():
        v = [int(face_idx[k]) for k, _ in spec] + [int(face_idx[spec[0][0]])] * (3 - len(spec))
        w = [float(wt) for _, wt in spec] + [0.0] * (3 - len(spec))
        fps[lab] = (v, w)
    for lab, (side, which) in {"10.1": ("left", 0), "10.2": ("right", 0), "10.3": ("left", 1),
                               "10.4": ("right", 1), "10.5": ("left", 2), "10.6": ("right", 2)}.items():
        fps[lab] = ([ears[side][which]] * 3, [1.0, 0.0, 0.0])
    fps["11.4"] = ([skull["top"]] * 3, [1.0, 0.0, 0.0])
    up, lo = teeth["upper_teeth"], teeth["lower_teeth"]
    mid = up.shape[1] // 2
    fps["9.10"] = ([int(up[-1, mid])] * 3, [1.0, 0.0, 0.0])       # upper incisor, bottom
    fps["9.11"] = ([int(lo[0, mid])] * 3, [1.0, 0.0, 0.0])        # lower incisor, top

    def key(lab):
        g, n = lab.split(".")
        return int(g), int(n)

    labels = tuple(sorted(fps, key=key))
    return (labels, np.array([fps[k][0] for k in labels], np.int64),
            np.array([fps[k][1] for k in labels], np.float64))
