"""Procedural head geometry of a speaker: a closed latitude/longitude surface with a mouth slit,
a mouth cavity, teeth, and the MPEG-4 feature points, all in the neutral-face frame (mm).

The skin is a deformed surface of revolution around the y axis: θ the azimuth (0 = facing +z, +π/2 = the face's
left, +x), ψ the angle along a sagittal profile; rows and columns are denser around the mouth and the face. One row at the
lip line is duplicated between the mouth corners: the upper and lower lips are separate edges that
touch at the neutral. Texture coordinates are the grid parameters (a warped cylindrical map).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from render.clone import PARTS

SKIN, UPPER_TEETH, LOWER_TEETH, CAVITY = (PARTS.index(n) for n in
                                          ("skin", "upper_teeth", "lower_teeth", "mouth_cavity"))
#: Atlas layout: the skin uses v in [0, SKIN_V]; teeth and cavity share the strip below.
SKIN_V = 0.875


@dataclass(frozen=True)
class Morphology:
    """Shape of a speaker (mm)."""
    half_width: float = 74.0      # skull half width (x)
    half_height: float = 118.0    # half height (y)
    half_depth: float = 96.0      # front half depth (z)
    eye_y: float = 30.0
    eye_x: float = 32.0           # half the interpupillary distance
    iris_radius: float = 5.9
    nose_tip_y: float = -2.0
    nose_length: float = 26.0     # protrusion of the tip
    nose_width: float = 17.0
    subnasal_y: float = -20.0
    lip_y: float = -43.0          # lip line
    mouth_half_width: float = 25.0
    upper_lip_height: float = 8.0     # vermilion heights
    lower_lip_height: float = 10.0
    lip_thickness: float = 7.0        # forward bulge of the lips
    upper_lip_advance: float = 0.0    # idiosyncrasy: upper lip placed ahead (+) of the lower one
    chin_y: float = -100.0
    jaw_taper: float = 0.72           # jaw width relative to the skull at the chin
    ear_size: float = 1.0


@dataclass
class HeadMesh:
    """Neutral mesh and the labels needed to articulate, texture and annotate it."""
    X: np.ndarray          # (V, 3) neutral vertices
    faces: np.ndarray      # (T, 3)
    uv: np.ndarray         # (V, 2)
    part: np.ndarray       # (V,) int8
    theta: np.ndarray      # (V,) azimuth of skin vertices (nan elsewhere)
    psi: np.ndarray        # (V,) profile angle of skin vertices (nan elsewhere)
    lip_side: np.ndarray   # (V,) +1 upper-lip edge row, -1 lower-lip edge row, 0 elsewhere
    fp_labels: tuple = ()
    fp_vertices: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))
    fp_weights: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    lower_teeth_point: int = -1
    grid: dict = field(default_factory=dict)   # u→θ and v→ψ samples of the skin map


def _warped(n: int, centres, widths, gains, lo: float, hi: float, periodic: bool) -> np.ndarray:
    """n samples of [lo, hi] with density 1 + Σ gain·gauss(centre, width) (inverse CDF)."""
    x = np.linspace(lo, hi, 20001)
    dens = np.ones_like(x)
    for c, w, g in zip(centres, widths, gains):
        dens += g * np.exp(-0.5 * ((x - c) / w) ** 2)
    cdf = np.concatenate([[0], np.cumsum((dens[1:] + dens[:-1]) / 2 * np.diff(x))])
    cdf /= cdf[-1]
    q = np.arange(n) / n if periodic else np.linspace(0, 1, n)
    return np.interp(q, cdf, x)


def _gauss(a, c, s):
    return np.exp(-0.5 * ((a - c) / s) ** 2)


def _smooth(a, lo, hi):
    """Smoothstep from 0 at lo to 1 at hi (lo > hi allowed)."""
    t = np.clip((a - lo) / (hi - lo), 0, 1)
    return t * t * (3 - 2 * t)


def _profile(m: Morphology, psi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sagittal profile: height y and relative radius ρ at profile angle ψ (π/2 top, −π/2 under
    the chin). Superellipses: rounder skull, squarer chin (flat front and flat underside)."""
    s, c = np.sin(psi), np.abs(np.cos(psi))
    k = np.where(s >= 0, 2.2, 4.0)
    a = np.where(s >= 0, m.half_height, abs(m.chin_y) + 6.0)
    return a * np.sign(s) * np.abs(s) ** (2 / k), c ** (2 / k)


def _psi_at(m: Morphology, y: float) -> float:
    """Profile angle whose height is y (inverse of _profile)."""
    k, a = (2.2, m.half_height) if y >= 0 else (4.0, abs(m.chin_y) + 6.0)
    return float(np.sign(y) * np.arcsin(min(abs(y) / a, 1.0) ** (k / 2)))


def skin_surface(m: Morphology, theta: np.ndarray, psi: np.ndarray) -> np.ndarray:
    """Skin points (..., 3) at azimuth θ and profile angle ψ (radians). Rows of constant ψ have
    constant height y: the features are horizontal displacements, so the lip line is level."""
    theta, psi = np.broadcast_arrays(np.asarray(theta, float), np.asarray(psi, float))
    y, rho = _profile(m, psi)
    st, ct = np.sin(theta), np.cos(theta)
    front = np.clip(ct, 0, None)
    az = np.where(ct > 0, m.half_depth, m.half_depth * 1.04)
    taper = 1.0 - (1.0 - m.jaw_taper) * _smooth(y, -15.0, m.chin_y + 10) * front ** 0.5
    ax = m.half_width * taper
    r = rho / np.sqrt((st / ax) ** 2 + (ct / az) ** 2)
    x = r * st
    ax_ = np.abs(x)
    bump = np.zeros_like(x)
    # nose: ridge from the brow to the tip, wings
    ridge_t = np.clip((m.eye_y - y) / (m.eye_y - m.nose_tip_y), 0, 1.25)
    ridge_w = 5.0 + 4.0 * ridge_t
    bump += m.nose_length * ridge_t ** 1.4 * _gauss(x, 0, ridge_w) * _smooth(y, m.subnasal_y - 3, m.nose_tip_y + 2)
    bump += 7.0 * _gauss(ax_, m.nose_width / 2, 4.5) * _gauss(y, m.subnasal_y + 7, 5.0)
    # eye sockets, eyes (slight bulge inside the socket), brow ridge
    bump -= 9.0 * _gauss(ax_, m.eye_x, 13.0) * _gauss(y, m.eye_y + 1, 9.0)
    bump += 3.5 * _gauss(ax_, m.eye_x, 6.5) * _gauss(y, m.eye_y, 4.5)
    bump += 4.0 * _gauss(ax_, m.eye_x - 2, 16.0) * _gauss(y, m.eye_y + 15, 5.0)
    # cheeks, cheek bones
    bump += 5.0 * _gauss(ax_, 44, 12) * _gauss(y, m.lip_y + 22, 14)
    bump += 3.0 * _gauss(ax_, 50, 9) * _gauss(y, m.eye_y - 18, 7)
    # lips: upper and lower bulges meeting at the lip line, upper-lip mass, philtrum
    mouth = _smooth(ax_, m.mouth_half_width + 8, m.mouth_half_width - 6)
    up = _gauss(y, m.lip_y + 0.55 * m.upper_lip_height, 0.65 * m.upper_lip_height)
    lo = _gauss(y, m.lip_y - 0.5 * m.lower_lip_height, 0.7 * m.lower_lip_height)
    bump += mouth * (m.lip_thickness * (up + 0.9 * lo) + m.upper_lip_advance * up)
    bump += 4.0 * _gauss(x, 0, 14) * _gauss(y, m.lip_y + 12, 8)
    bump -= 1.2 * _gauss(x, 0, 2.5) * _gauss(y, m.lip_y + 13, 4)
    # mentolabial sulcus and chin boss
    bump -= 2.5 * _gauss(x, 0, 16) * _gauss(y, m.lip_y - 19, 4)
    bump += 5.0 * _gauss(x, 0, 16) * _gauss(y, m.chin_y + 22, 11)
    bump *= front ** 1.5
    # ears (static), at the sides
    ear_t = np.pi / 2 + 0.12
    side = _gauss(np.abs(theta), ear_t, 0.16) * _gauss(y, 4, 17 * m.ear_size)
    bump += 13.0 * m.ear_size * side * _smooth(rho, 0.6, 0.9)
    rr = r + bump
    return np.stack([rr * st, y, rr * ct], -1)


def build_head(m: Morphology, n_theta: int = 80, n_rows: int = 58) -> HeadMesh:
    """Mesh the skin, mouth cavity and teeth of morphology m."""
    theta = _warped(n_theta, [0.0], [0.45], [3.5], -np.pi, np.pi, periodic=True)
    theta = theta - theta[n_theta // 2]                   # θ = 0 is a column (the midline)
    psi_lip, psi_eye = _psi_at(m, m.lip_y), _psi_at(m, m.eye_y)
    psi = _warped(n_rows, [psi_lip, psi_eye, (psi_lip + psi_eye) / 2], [0.12, 0.1, 0.25],
                  [6.0, 1.5, 1.0], np.pi / 2, -np.pi / 2, periodic=False)[1:-1]
    iL = int(np.argmin(np.abs(psi - psi_lip)))
    psi[iL] = psi_lip
    rows = np.concatenate([psi[: iL + 1], psi[iL:]])      # lip row duplicated (upper, then lower)
    nr = len(rows)
    T, Ps = np.meshgrid(theta, rows)
    X = np.concatenate([skin_surface(m, T, Ps).reshape(-1, 3),
                        skin_surface(m, np.zeros(2), np.array([np.pi / 2, -np.pi / 2]))])
    top, bottom = nr * n_theta, nr * n_theta + 1
    idx = np.arange(nr * n_theta).reshape(nr, n_theta)
    x_lip = X[idx[iL], 0]
    slit = (np.abs(x_lip) < m.mouth_half_width) & (np.cos(theta) > 0)
    idx[iL + 1, ~slit] = idx[iL, ~slit]                   # weld the lips outside the mouth
    faces = []
    for i in range(nr - 1):
        if i == iL:
            continue                                      # the slit (and degenerate welded quads)
        a, b = idx[i], idx[i + 1]
        a2, b2 = np.roll(a, -1), np.roll(b, -1)
        right = np.arange(n_theta) < n_theta // 2          # mirror the diagonals: a symmetric mesh
        faces += [np.where(right[:, None], np.stack([a, b, a2], 1), np.stack([a, b, b2], 1)),
                  np.where(right[:, None], np.stack([b, b2, a2], 1), np.stack([a, b2, a2], 1))]
    ring0, ring1 = idx[0], idx[-1]
    faces += [np.stack([np.full(n_theta, top), ring0, np.roll(ring0, -1)], 1)[:, [0, 2, 1]],
              np.stack([np.full(n_theta, bottom), ring1, np.roll(ring1, -1)], 1)]
    faces = np.concatenate(faces)
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    used = np.unique(faces)
    remap = np.full(len(X), -1)
    remap[used] = np.arange(len(used))
    faces = remap[faces]
    # texture coordinates: the grid parameters (a warped cylindrical map); v grows downwards
    row_v = np.linspace(0, 1, n_rows)[1:-1]
    row_v = np.concatenate([row_v[: iL + 1], row_v[iL:]])
    U = np.concatenate([np.broadcast_to(np.arange(n_theta) / n_theta, (nr, n_theta)).reshape(-1), [0.5, 0.5]])
    Vv = np.concatenate([np.broadcast_to(row_v[:, None], (nr, n_theta)).reshape(-1), [0.0, 1.0]]) * SKIN_V
    th = np.concatenate([T.reshape(-1), [0.0, 0.0]])
    ps = np.concatenate([Ps.reshape(-1), [np.pi / 2, -np.pi / 2]])
    Xs = X[used]
    n = np.cross(Xs[faces[:, 1]] - Xs[faces[:, 0]], Xs[faces[:, 2]] - Xs[faces[:, 0]])
    if np.mean(np.einsum("ij,ij->i", n, Xs[faces].mean(1))) < 0:
        faces = faces[:, ::-1]
    lip_side = np.zeros(len(used), np.int8)
    lip_side[remap[idx[iL, slit]]] = 1
    lip_side[remap[idx[iL + 1, slit]]] = -1
    head = HeadMesh(Xs, faces.astype(np.int64), np.stack([U[used], Vv[used]], 1),
                    np.full(len(used), SKIN, np.int8), th[used], ps[used], lip_side)
    head.grid = {"u": np.arange(n_theta + 1) / n_theta, "theta": np.r_[theta, theta[0] + 2 * np.pi],
                 "v": np.r_[0.0, row_v, 1.0] * SKIN_V, "psi": np.r_[np.pi / 2, rows, -np.pi / 2]}
    _add_inner_parts(head, m)
    _place_feature_points(head, m, remap, idx, iL, slit, theta)
    return head


def texel_positions(head: HeadMesh, m: Morphology, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Neutral skin position (size, size, 3) of every texel of the skin atlas, and its θ."""
    g = head.grid
    u = (np.arange(size) + 0.5) / size
    v = (np.arange(size) + 0.5) / size
    th = np.interp(u, g["u"], np.unwrap(g["theta"]))
    th = (th + np.pi) % (2 * np.pi) - np.pi
    ps = np.interp(np.minimum(v, SKIN_V), g["v"], g["psi"])
    T, Ps = np.meshgrid(th, ps)
    return skin_surface(m, T, Ps), T


def _append(head: HeadMesh, X, faces, uv, part):
    off = len(head.X)
    head.X = np.concatenate([head.X, X])
    head.faces = np.concatenate([head.faces, faces + off])
    head.uv = np.concatenate([head.uv, uv])
    head.part = np.concatenate([head.part, np.full(len(X), part, np.int8)])
    nan = np.full(len(X), np.nan)
    head.theta = np.concatenate([head.theta, nan])
    head.psi = np.concatenate([head.psi, nan])
    head.lip_side = np.concatenate([head.lip_side, np.zeros(len(X), np.int8)])
    return off


def _grid_faces(nr: int, nc: int, flip: bool) -> np.ndarray:
    i, j = np.meshgrid(np.arange(nr - 1), np.arange(nc - 1), indexing="ij")
    a = (i * nc + j).reshape(-1)
    b, c, d = a + nc, a + nc + 1, a + 1
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return f[:, ::-1] if flip else f


def _add_inner_parts(head: HeadMesh, m: Morphology) -> None:
    """Mouth cavity (a bowl behind the lips, facing forward) and the two teeth arches."""
    z_lip = skin_surface(m, 0.0, _psi_at(m, m.lip_y))[2]
    # cavity: a bowl of half-ellipsoid behind the lips, seen from inside (normals toward +z)
    nr, nc = 12, 16
    a, b = np.meshgrid(np.linspace(-1, 1, nr), np.linspace(-1, 1, nc), indexing="ij")
    cx, cy = 0.9 * m.mouth_half_width * b, m.lip_y - 5 + 17 * a
    depth = 30.0 + 12.0 * (1 - (a ** 2 + b ** 2) / 2)
    Xc = np.stack([cx, cy, z_lip - 10 - depth], -1).reshape(-1, 3)
    uvc = np.stack([0.5 + 0.45 * (b.reshape(-1) + 1) / 2, SKIN_V + 0.01 + 0.1 * (1 - a.reshape(-1)) / 2], 1)
    _append(head, Xc, _grid_faces(nr, nc, flip=False), uvc, CAVITY)
    fix_orientation(head, CAVITY, toward=np.array([0.0, 0.0, 1.0]))
    # teeth: arches of radius rt, upper static, lower on the jaw
    rt, ang = 27.0, np.linspace(-0.9, 0.9, 24)
    for part, (y0, y1), dz, v0 in ((UPPER_TEETH, (m.lip_y - 1.0, m.lip_y + 9.0), 0.0, 0.0),
                                   (LOWER_TEETH, (m.lip_y - 10.0, m.lip_y - 0.5), -1.6, 0.5)):
        zc = z_lip - 8.5 - rt + dz
        hs = np.linspace(y0, y1, 4)
        A, H = np.meshgrid(ang, hs, indexing="ij")
        Xt = np.stack([rt * np.sin(A), H, zc + rt * np.cos(A)], -1).reshape(-1, 3)
        uvt = np.stack([0.02 + 0.44 * (A.reshape(-1) + 0.9) / 1.8 + 0.0 * v0,
                        SKIN_V + 0.015 + 0.04 * (H.reshape(-1) - y0) / (y1 - y0) + 0.055 * (part == LOWER_TEETH)], 1)
        _append(head, Xt, _grid_faces(len(ang), len(hs), flip=False), uvt, part)
        fix_orientation(head, part, toward=np.array([0.0, 0.0, 1.0]))


def fix_orientation(head: HeadMesh, part: int, toward: np.ndarray) -> None:
    """Flip the triangles of `part` whose normals point away from `toward` on average."""
    sel = np.all(head.part[head.faces] == part, axis=1)
    f = head.faces[sel]
    X = head.X
    n = np.cross(X[f[:, 1]] - X[f[:, 0]], X[f[:, 2]] - X[f[:, 0]])
    if np.mean(n @ toward) < 0:
        head.faces[sel] = f[:, ::-1]


# ---------------------------------------------------------------- feature points
def _skin_point(head: HeadMesh, x: float, y: float) -> tuple[np.ndarray, np.ndarray]:
    """Triangle and barycentrics of the front-most skin point with neutral (x, y)."""
    X, F = head.X, head.faces
    skin = np.all(head.part[F] == SKIN, axis=1)
    A, B, C = X[F[:, 0]], X[F[:, 1]], X[F[:, 2]]
    n = np.cross(B - A, C - A)
    ok = skin & (n[:, 2] > 0)
    v0, v1 = B[:, :2] - A[:, :2], C[:, :2] - A[:, :2]
    p = np.array([x, y]) - A[:, :2]
    den = v0[:, 0] * v1[:, 1] - v0[:, 1] * v1[:, 0]
    den = np.where(np.abs(den) < 1e-12, 1e-12, den)
    l1 = (p[:, 0] * v1[:, 1] - p[:, 1] * v1[:, 0]) / den
    l2 = (v0[:, 0] * p[:, 1] - v0[:, 1] * p[:, 0]) / den
    l0 = 1 - l1 - l2
    inside = ok & (l0 >= -1e-9) & (l1 >= -1e-9) & (l2 >= -1e-9)
    if not inside.any():
        raise RuntimeError(f"no skin triangle under ({x:.1f}, {y:.1f})")
    z = l0 * A[:, 2] + l1 * B[:, 2] + l2 * C[:, 2]
    k = np.flatnonzero(inside)[np.argmax(z[inside])]
    w = np.clip(np.array([l0[k], l1[k], l2[k]]), 0, None)
    return F[k], w / w.sum()


def _edge_point(row_vertices: np.ndarray, X: np.ndarray, x: float) -> tuple[np.ndarray, np.ndarray]:
    """Point at abscissa x on the polyline of row_vertices (ordered by x)."""
    xs = X[row_vertices, 0]
    order = np.argsort(xs)
    rv, xs = row_vertices[order], xs[order]
    j = int(np.clip(np.searchsorted(xs, x) - 1, 0, len(xs) - 2))
    a = float(np.clip((x - xs[j]) / (xs[j + 1] - xs[j]), 0, 1))
    return np.array([rv[j], rv[j + 1], rv[j]]), np.array([1 - a, a, 0.0])


def _place_feature_points(head, m, remap, idx, iL, slit, theta) -> None:
    X = head.X
    j0 = int(np.argmin(np.abs(theta)))
    upper = remap[idx[iL, slit]]
    lower = remap[idx[iL + 1, slit]]
    cols = np.flatnonzero(slit)
    jl, jr = cols[np.argmax(theta[cols])] + 1, cols[np.argmin(theta[cols])] - 1   # welded corners
    corner_l, corner_r = remap[idx[iL, jl]], remap[idx[iL, jr]]
    upper_row = np.concatenate([[corner_r], upper, [corner_l]])
    lower_row = np.concatenate([[corner_r], lower, [corner_l]])
    xc = X[corner_l, 0]
    mw = m.mouth_half_width
    y_up, y_lo = m.lip_y + m.upper_lip_height, m.lip_y - m.lower_lip_height
    fps: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    vtx = lambda v: (np.array([v, v, v]), np.array([1.0, 0, 0]))  # noqa: E731
    fps["2.2"] = vtx(remap[idx[iL, j0]])
    fps["2.3"] = vtx(remap[idx[iL + 1, j0]])
    fps["2.4"], fps["2.5"] = vtx(corner_l), vtx(corner_r)
    fps["2.6"] = _edge_point(upper_row, X, xc / 2)
    fps["2.7"] = _edge_point(upper_row, X, -xc / 2)
    fps["2.8"] = _edge_point(lower_row, X, xc / 2)
    fps["2.9"] = _edge_point(lower_row, X, -xc / 2)
    targets = {
        "2.1": (0, m.chin_y + 4), "2.10": (0, m.chin_y + 22),
        "2.11": (18, m.chin_y + 10), "2.12": (-18, m.chin_y + 10),
        "2.13": (0.92 * m.half_width * m.jaw_taper, m.lip_y - 20), "2.14": (-0.92 * m.half_width * m.jaw_taper, m.lip_y - 20),
        "3.1": (m.eye_x, m.eye_y + m.iris_radius), "3.2": (-m.eye_x, m.eye_y + m.iris_radius),
        "3.3": (m.eye_x, m.eye_y - m.iris_radius), "3.4": (-m.eye_x, m.eye_y - m.iris_radius),
        "3.5": (m.eye_x, m.eye_y), "3.6": (-m.eye_x, m.eye_y),
        "3.7": (m.eye_x + 14, m.eye_y), "3.8": (-m.eye_x + 14, m.eye_y),
        "3.11": (m.eye_x - 14, m.eye_y), "3.12": (-m.eye_x - 14, m.eye_y),
        "4.1": (12, m.eye_y + 13), "4.2": (-12, m.eye_y + 13), "4.3": (m.eye_x, m.eye_y + 18),
        "4.4": (-m.eye_x, m.eye_y + 18), "4.5": (m.eye_x + 20, m.eye_y + 13), "4.6": (-m.eye_x - 20, m.eye_y + 13),
        "5.1": (mw + 16, m.lip_y + 12), "5.2": (-mw - 16, m.lip_y + 12),
        "5.3": (50, m.eye_y - 18), "5.4": (-50, m.eye_y - 18),
        "8.1": (0, y_up), "8.2": (0, y_lo), "8.3": (xc + 1.5, m.lip_y), "8.4": (-xc - 1.5, m.lip_y),
        "8.5": (xc / 2, m.lip_y + 0.9 * m.upper_lip_height), "8.6": (-xc / 2, m.lip_y + 0.9 * m.upper_lip_height),
        "8.7": (xc / 2, m.lip_y - 0.85 * m.lower_lip_height), "8.8": (-xc / 2, m.lip_y - 0.85 * m.lower_lip_height),
        "8.9": (-6, y_up + 0.8), "8.10": (6, y_up + 0.8),
        "9.1": (m.nose_width / 2 + 1, m.subnasal_y + 7), "9.2": (-m.nose_width / 2 - 1, m.subnasal_y + 7),
        "9.3": (0, m.nose_tip_y), "9.4": (-6, m.subnasal_y + 2), "9.5": (6, m.subnasal_y + 2),
        "9.6": (-6, m.eye_y + 4), "9.7": (6, m.eye_y + 4), "9.12": (0, m.eye_y - 14),
        "9.13": (5, m.eye_y - 12), "9.14": (-5, m.eye_y - 12), "9.15": (0, m.subnasal_y),
        "11.1": (0, 80), "11.2": (-35, 75), "11.3": (35, 75),
    }
    for label, (x, y) in targets.items():
        fps[label] = _skin_point(head, x, y)
    # ears: the outermost points at the ear level, and the top of the skull
    side = np.flatnonzero(head.part == SKIN)
    for label, sgn, dy in (("10.1", 1, 20), ("10.2", -1, 20), ("10.3", 1, 0), ("10.4", -1, 0),
                           ("10.5", 1, -15), ("10.6", -1, -15)):
        cand = side[(np.abs(X[side, 1] - (6 + dy)) < 6) & (np.abs(X[side, 2]) < 25)]
        fps[label] = vtx(cand[np.argmax(sgn * X[cand, 0])])
    fps["11.4"] = vtx(side[np.argmax(X[side, 1])])
    labels = tuple(sorted(fps, key=lambda s: tuple(int(t) for t in s.split("."))))
    head.fp_labels = labels
    head.fp_vertices = np.stack([fps[k][0] for k in labels]).astype(np.int64)
    head.fp_weights = np.stack([fps[k][1] for k in labels])
    low = np.flatnonzero(head.part == LOWER_TEETH)
    # the lower incisor tip: the front-most top point of the lower arch
    top = low[X[low, 1] >= X[low, 1].max() - 1e-6]
    head.lower_teeth_point = int(top[np.argmax(X[top, 2])])
