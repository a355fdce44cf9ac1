"""The fitting loop's model, once: visible surface samples, their shading, the residual, its analytic
Jacobian, the IRLS weights and the normal equations (numpy + numba).

Deferred rendering: a visibility pass (`render.raster`) gives, per view, the visible surface samples
(triangle, barycentrics) at the current estimate; everything here is a smooth function of the
n = p + 6 unknowns on that fixed sample set:

    X_s      = R_h · Σ_k b_k (R0 + M·P)[f_k] + t_h            model → world (head pose)
    r_s      = I_v(π_v(X_s)) − (s_v(n_s) · T(uv_s; P) + b_v)   residual, grey levels in [0, 1]
    T(uv; P) = Σ_k w_k(P) T_k(uv)                              blended key textures (clone's blend law)
    s_v(n)   = a_v · φ(n)                                      per-view shading field

I_v is the view's grey image (ITU-R BT.601 luma), sampled bilinearly at the projection π_v (OpenCV
lens model, `render.camera`; any pyramid level: pass the level's camera). The key-texture values
T_k(uv_s) and the monomials φ(n_s) of the world normal (order 0: 1; 1: + nx ny nz; 2: + nx² ny² nxny
nxnz nynz) are computed once per visibility pass (`surface_samples`). The shading coefficients a_v
and the bias b_v are solved in closed form at every evaluation (`solve_shading`; order 0 is a plain
gain and bias) and held fixed in the Jacobian.

Unknowns, in this order: x = [P (p), δω (3), δt (3)], the head pose updated as R_h ← exp([δω]×)·R_h,
t_h ← t_h + δt (left-multiplied increment in the world frame), so that dX/dδω = −[R_h·X_m]× and
dX/dδt = I. The image gradient is the exact derivative of the bilinear interpolant (the Jacobian is
that of the function being minimised); samples sit at the centres of bilinear cells
(`render.camera.sample_grid`), where the interpolant is smooth.

One evaluation (`evaluate`, what each Levenberg–Marquardt iteration of `tracker.tracking.fit` runs):
per view a compiled loop over the samples (projection, bilinear sample and gradient, blended texture,
Jacobian rows), the shading solve, then over all views the robust scale, Huber IRLS weights, the cost
and the Gauss–Newton normal equations. `jacobian_error` checks the Jacobian of that same code against
central differences.

Arrays are numpy, float64 for geometry and the per-sample rows, float32 images; the compiled loops
(numba, `cache=True`: compiled once per install, in `render/__pycache__`) release the GIL.
Note: numba's cache does not see edits of `render.camera.distortion_terms`, which these kernels
compile in; after changing it, delete `render/__pycache__/shading.*.nb*` (a stale cache fails
tests/test_compiled.py, which compares the compiled kernels with their Python functions).
No torch here: the differentiable references of the tests are tests/torch_refs.py.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field

import cv2
import numba
import numpy as np

from .camera import Camera, distortion_jacobian, distortion_terms, so3_exp
from .clone import Clone
from .errors import FapcloneError

LUMA = (0.299, 0.587, 0.114)
#: Huber threshold in units of the robust residual scale (95 % efficiency on Gaussian residuals).
HUBER = 1.345
#: 1.4826 · median |r| estimates the standard deviation of Gaussian residuals (MAD scale).
MAD_TO_STD = 1.4826
#: Smallest robust residual scale, grey levels (a perfect fit must not make the weights blow up).
MIN_SCALE = 1e-3
#: Near plane, mm (as render.raster.NEAR): samples closer to a camera are invalid.
NEAR = 1.0

_distort = numba.njit(nogil=True)(distortion_terms)
_distort_jacobian = numba.njit(nogil=True)(distortion_jacobian)


class ShadingError(FapcloneError):
    """Invalid input to the shading / residual code."""


# ------------------------------------------------------------------- images
def to_grey(img, bgr: bool = False):
    """(…, H, W, 3) uint8 or float colour → (…, H, W, 1) float32 BT.601 luma in [0, 1].

    The one grey conversion of the project: video frames (`bgr=True`, as OpenCV reads them) and
    key textures (RGB) go through it, so model and observation are quantised alike (no rounding
    to 8 bits: uint8 input is scaled by 1/255 after the weighted sum).
    """
    img = np.asarray(img)
    scale = 1 / 255.0 if img.dtype == np.uint8 else 1.0
    r, b = (2, 0) if bgr else (0, 2)
    c = (LUMA[0] * scale, LUMA[1] * scale, LUMA[2] * scale)
    if img.ndim == 3 and img.dtype == np.uint8 and img.shape[2] == 3:    # a video frame: one compiled pass
        out = np.empty(img.shape[:2] + (1,), np.float32)
        _grey_kernel(np.ascontiguousarray(img), r, b, c[0], c[1], c[2], out)
        return out
    g = img[..., r] * c[0] + img[..., 1] * c[1] + img[..., b] * c[2]
    return g.astype(np.float32)[..., None]


@numba.njit(cache=True, nogil=True)
def _grey_kernel(img, r, b, c0, c1, c2, out):  # pragma: no cover - compiled
    """`to_grey` of an (H, W, 3) uint8 image: the same float64 sum, in the same order, rounded to float32."""
    for y in range(img.shape[0]):
        for x in range(img.shape[1]):
            out[y, x, 0] = np.float32(float(img[y, x, r]) * c0 + float(img[y, x, 1]) * c1 + float(img[y, x, b]) * c2)


def key_textures(clone: Clone, channels: int = 1, scale: float = 1.0) -> np.ndarray:
    """(Ht, Wt, K, C) float32 key textures in [0, 1] (grey for C = 1), texture k at [:, :, k].

    Interleaved so that one bilinear lookup reads all K textures. `scale` < 1 area-resizes them
    (a mipmap level: use 1 / `texel_footprint` so that a texel is about a pixel). Compute it once
    per clone and level.
    """
    if channels not in (1, 3):
        raise ShadingError(f"channels must be 1 or 3, got {channels}")
    if not (np.isfinite(scale) and 0 < scale):
        raise ShadingError(f"texture scale must be positive, got {scale}")
    K, Ht, Wt, _ = clone.textures.shape
    size = (max(8, int(round(Wt * min(scale, 1.0)))), max(8, int(round(Ht * min(scale, 1.0)))))
    out = []
    for tex in clone.textures:
        t = to_grey(tex) if channels == 1 else tex.astype(np.float32) / 255.0
        if size != (Wt, Ht):
            t = cv2.resize(t, size, interpolation=cv2.INTER_AREA).reshape(size[1], size[0], channels)
        out.append(t)
    return np.ascontiguousarray(np.stack(out, 2))


def texel_footprint(clone: Clone, camera: Camera, Xw: np.ndarray) -> float:
    """Median edge length, in texels of the clone's textures, of one image pixel of `camera`.

    Args:
        Xw: (V, 3) world vertices of the clone's posture.
    """
    f = clone.faces
    ff = f[(camera.to_camera(Xw)[f, 2] > 1).all(1)]
    uv = camera.project(Xw)
    Ht, Wt = clone.textures.shape[1:3]
    tuv = clone.uv * [Wt, Ht]

    def area2(q):   # twice the triangle areas of 2-D points q (V, 2)
        e1, e2 = q[ff[:, 1]] - q[ff[:, 0]], q[ff[:, 2]] - q[ff[:, 0]]
        return np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])

    a_img, a_tex = area2(uv), area2(tuv)
    ok = (a_img > 1e-6) & (a_tex > 1e-9) & np.isfinite(a_img)
    return float(np.sqrt(np.median(a_tex[ok] / a_img[ok]))) if ok.any() else 1.0


# ----------------------------------------------------------------- bilinear
@numba.njit(cache=True, nogil=True)
def _bilinear_at(img, c, x, y):  # pragma: no cover - compiled
    """Value and exact derivative (d/dx, d/dy) of the bilinear interpolant of channel c of img
    (H, W, C) at (x, y), and whether all four neighbours are in the image (else zeros)."""
    H, W = img.shape[0], img.shape[1]
    if not (x >= 0 and y >= 0 and x <= W - 1 and y <= H - 1):
        return 0.0, 0.0, 0.0, False
    x0, y0 = min(int(np.floor(x)), W - 2), min(int(np.floor(y)), H - 2)
    fx, fy = x - x0, y - y0
    a, b = img[y0, x0, c], img[y0, x0 + 1, c]
    cc, dd = img[y0 + 1, x0, c], img[y0 + 1, x0 + 1, c]
    top = a + fx * (b - a)
    bot = cc + fx * (dd - cc)
    return top + fy * (bot - top), (b - a) + fy * ((dd - cc) - (b - a)), bot - top, True


@numba.njit(cache=True, nogil=True)
def _bilinear_kernel(img, xy, val, inside, d, grad):  # pragma: no cover - compiled
    C = img.shape[2]
    for n in range(xy.shape[0]):
        for c in range(C):
            v, gx, gy, ok = _bilinear_at(img, c, xy[n, 0], xy[n, 1])
            val[n, c] = v
            if grad:
                d[n, c, 0] = gx
                d[n, c, 1] = gy
        inside[n] = ok


def bilinear(img, xy, grad: bool = False):
    """Bilinear samples of an image at pixel positions (pixel centres at integers).

    Args:
        img: (H, W, C) numpy array.
        xy: (N, 2) positions (x, y), any float dtype (the result has img's dtype unless xy is wider).
        grad: also return the exact derivative of the interpolant.
    Returns:
        val (N, C); inside (N,) bool (all four neighbours in the image); with grad, d (N, C, 2)
        = (d/dx, d/dy). Samples outside have val = 0 (and d = 0).

    A compiled loop (tests/torch_refs.py holds the differentiable torch reference it is tested
    against).
    """
    q = np.asarray(xy)
    dt = np.float64 if q.dtype == np.float64 else img.dtype
    a = np.ascontiguousarray(img, dt)
    q = np.ascontiguousarray(q, dt)
    val = np.empty((q.shape[0], a.shape[2]), a.dtype)
    inside = np.empty(q.shape[0], np.bool_)
    d = np.empty((q.shape[0], a.shape[2], 2) if grad else (0, a.shape[2], 2), a.dtype)
    _bilinear_kernel(a, q, val, inside, d, grad)
    return (val, inside) + ((d,) if grad else ())


# ------------------------------------------------------------------ samples
def basis_size(order: int) -> int:
    """Number B of shading monomials of `order` (0: 1, 1: 4, 2: 9)."""
    if order not in (0, 1, 2):
        raise ShadingError(f"shading order must be 0, 1 or 2, got {order}")
    return (1, 4, 9)[order]


@numba.njit(cache=True, nogil=True)
def _basis_row(nx, ny, nz, order, out):  # pragma: no cover - compiled
    out[0] = 1.0
    if order >= 1:
        out[1], out[2], out[3] = nx, ny, nz
    if order >= 2:
        out[4], out[5], out[6], out[7], out[8] = nx * nx, ny * ny, nx * ny, nx * nz, ny * nz


@numba.njit(cache=True, nogil=True)
def _basis_kernel(n, order, out):  # pragma: no cover - compiled
    for i in range(n.shape[0]):
        _basis_row(n[i, 0], n[i, 1], n[i, 2], order, out[i])


def shading_basis(n: np.ndarray, order: int) -> np.ndarray:
    """(N, B) monomials φ of unit normals n (N, 3): 1 | nx ny nz | nx² ny² nxny nxnz nynz."""
    n = np.ascontiguousarray(n, np.float64)
    out = np.empty((n.shape[0], basis_size(order)))
    _basis_kernel(n, order, out)
    return out


@dataclass
class Samples:
    """The visible surface samples of one view, fixed for one visibility pass (numpy).

    Attributes:
        tri: (N,) int64 triangle index; bary: (N, 3) float64 barycentrics.
        X0: (N, 3) neutral model position Σ_k b_k R0[f_k]; M: (N, 3, p) its basis, X_m = X0 + M·P.
        tex: (N, K) grey key-texture values T_k(uv_s).
        basis: (N, B) shading monomials φ(n_s) of the world normal (B = 1: a plain gain).
        pix: (N, 2) int64 pixel (x, y) of the sample grid where the visibility pass saw the sample.
    """

    tri: np.ndarray
    bary: np.ndarray
    X0: np.ndarray
    M: np.ndarray
    tex: np.ndarray
    basis: np.ndarray
    pix: np.ndarray

    def __len__(self) -> int:
        return int(self.tri.shape[0])


@functools.lru_cache(maxsize=4)
def _faces64(clone: Clone) -> np.ndarray:
    return np.ascontiguousarray(clone.faces, np.int64)


@functools.lru_cache(maxsize=4)
def _vertex_table(clone: Clone) -> np.ndarray:
    """(V, 3 + 3p + 2) float64 per vertex: R0 | M rows (x, y, z) | uv (gathered by the samples)."""
    V, p = clone.n_vertices, clone.n_params
    return np.ascontiguousarray(np.concatenate([clone.R0, clone.M.reshape(V, 3 * p), clone.uv], 1))


@numba.njit(cache=True, nogil=True)
def _sample_normal(normals, faces, t, b0, b1, b2):  # pragma: no cover - compiled
    """Unit normal of a sample: barycentric interpolation of its triangle's vertex normals."""
    f0, f1, f2 = faces[t, 0], faces[t, 1], faces[t, 2]
    nx = b0 * normals[f0, 0] + b1 * normals[f1, 0] + b2 * normals[f2, 0]
    ny = b0 * normals[f0, 1] + b1 * normals[f1, 1] + b2 * normals[f2, 1]
    nz = b0 * normals[f0, 2] + b1 * normals[f1, 2] + b2 * normals[f2, 2]
    s = 1.0 / max(np.sqrt(nx * nx + ny * ny + nz * nz), 1e-12)
    return nx * s, ny * s, nz * s


@numba.njit(cache=True, nogil=True)
def _normals_kernel(normals, faces, tri, bary, out):  # pragma: no cover - compiled
    for n in range(tri.shape[0]):
        out[n, 0], out[n, 1], out[n, 2] = _sample_normal(normals, faces, tri[n], bary[n, 0], bary[n, 1], bary[n, 2])


def surface_normals(normals: np.ndarray, faces: np.ndarray, tri, bary) -> np.ndarray:
    """(N, 3) unit normals of samples: barycentric interpolation of vertex normals (V, 3)
    (`render.clone.vertex_normals`), faces (T, 3), tri (N,), bary (N, 3) (what `surface_samples`
    computes for the shading basis)."""
    tri = np.ascontiguousarray(tri, np.int64)
    out = np.empty((len(tri), 3))
    _normals_kernel(np.ascontiguousarray(normals, np.float64), np.ascontiguousarray(faces, np.int64), tri,
                    np.ascontiguousarray(bary, np.float64), out)
    return out


@numba.njit(cache=True, nogil=True)
def _samples_kernel(tri, bary, table, faces, normals, tex, order, X0, M, texv, basis):  # pragma: no cover
    p = M.shape[2]
    K = tex.shape[2]
    Ht, Wt = tex.shape[0], tex.shape[1]
    F = table.shape[1]
    row = np.empty(F)
    for n in range(tri.shape[0]):
        t = tri[n]
        b0, b1, b2 = bary[n, 0], bary[n, 1], bary[n, 2]
        f0, f1, f2 = faces[t, 0], faces[t, 1], faces[t, 2]
        for j in range(F):
            row[j] = b0 * table[f0, j] + b1 * table[f1, j] + b2 * table[f2, j]
        for i in range(3):
            X0[n, i] = row[i]
            for j in range(p):
                M[n, i, j] = row[3 + i * p + j]
        u, v = row[3 + 3 * p], row[4 + 3 * p]
        x = min(max(u * Wt - 0.5, 0.0), Wt - 1.0)
        y = min(max(v * Ht - 0.5, 0.0), Ht - 1.0)
        for k in range(K):
            texv[n, k] = _bilinear_at(tex, k, x, y)[0]
        if normals.shape[0] == 0:
            basis[n, 0] = 1.0
            continue
        nx, ny, nz = _sample_normal(normals, faces, t, b0, b1, b2)
        _basis_row(nx, ny, nz, order, basis[n])


def surface_samples(clone: Clone, tri, bary, textures: np.ndarray, pix=None, normals=None,
                    order: int = 0) -> Samples:
    """Precompute what the residual needs of each visible sample (one compiled gather).

    Args:
        clone: the clone (R0, M, faces, uv).
        tri: (N,) triangle indices; bary: (N, 3) barycentrics.
        textures: (Ht, Wt, K, 1) or (Ht, Wt, K) grey key textures (`key_textures`).
        pix: optional (N, 2) sample-grid pixels (kept for diagnostics and masks).
        normals: (V, 3) unit vertex normals of the posed mesh in the world frame
            (`render.clone.vertex_normals`): the samples' normals are their barycentric
            interpolation, renormalised. Required for order > 0.
        order: shading order (0, 1, 2) of the basis φ.
    """
    tri = np.ascontiguousarray(tri, np.int64)
    b = np.ascontiguousarray(bary, np.float64)
    if tri.ndim != 1 or b.shape != (tri.shape[0], 3):
        raise ShadingError(f"samples need tri (N,) and bary (N, 3), got {tri.shape} {b.shape}")
    table = _vertex_table(clone)
    faces = _faces64(clone)
    if len(tri) and (tri.min() < 0 or tri.max() >= len(faces)):
        raise ShadingError(f"sample triangles outside 0..{len(faces) - 1}")
    B = basis_size(order)
    if order > 0 and normals is None:
        raise ShadingError("a shading order above 0 needs the vertex normals")
    tex = np.asarray(textures)
    tex = tex[..., 0] if tex.ndim == 4 else tex
    if tex.ndim != 3 or tex.shape[2] != len(clone.textures):
        raise ShadingError(f"textures must be (Ht, Wt, K[, 1]) grey with K = {len(clone.textures)}, "
                           f"got {np.shape(textures)}")
    nrm = np.zeros((0, 3)) if normals is None else np.ascontiguousarray(normals, np.float64)
    N, p = len(tri), clone.n_params
    X0, M = np.empty((N, 3)), np.empty((N, 3, p))
    texv, basis = np.empty((N, tex.shape[2])), np.empty((N, B))
    _samples_kernel(tri, b, table, faces, nrm,
                    np.ascontiguousarray(tex), order, X0, M, texv, basis)
    pix = np.zeros((N, 2), np.int64) if pix is None else np.asarray(pix, np.int64)
    return Samples(tri, b, X0, M, texv, basis, pix)


# ------------------------------------------------------------- blend weights
def blend_weights_jacobian(clone: Clone, P):
    """The clone's texture weights w(P) = softmax(−‖P − P_k‖/σ) and their derivative.

    Args:
        P: (p,) parameters.
    Returns:
        w: (K,) weights; dw: (K, p) d w / d P.
    """
    P = np.asarray(P, np.float64)
    keys = clone.key_postures
    diff = P[None, :] - keys                                          # (K, p)
    d = ((diff * diff).sum(-1) + 1e-12) ** 0.5
    z = -d / clone.blend_sigma
    z = z - z.max()
    e = np.exp(z)
    w = e / e.sum()
    dz = -diff / (clone.blend_sigma * d[:, None])                     # d z_k / d P
    dw = w[:, None] * (dz - (w[:, None] * dz).sum(0)[None, :])
    return w, dw


# ------------------------------------------------------- residual, Jacobian
@dataclass
class View:
    """One view at one pyramid level: its camera (the level's), its observed grey image (H, W)
    float32 and the visible samples of the current visibility pass."""

    camera: Camera
    image: np.ndarray
    samples: Samples


@dataclass
class Evaluation:
    """One evaluation of the fitting cost over all views (`evaluate`).

    Attributes:
        cost: Huber cost Σ ρ(r_s) / scale² over the valid samples.
        scale: the robust residual scale used (grey levels).
        n: number of valid samples; rms: RMS residual over them (inf when none);
        contrast: std of the observed grey levels at the valid samples.
        shading: per view the (B + 1,) coefficients (a_v, then the bias b_v), None for an empty view.
        weights: per view the (N_v,) IRLS weights (0 on invalid samples), None for an empty view.
        r: (N,) residuals of all views in order (0 where invalid); valid: (N,) bool.
        H: (n, n) Gauss–Newton matrix JᵀWJ / scale², g: (n,) JᵀWr / scale² (None without jacobian).
        J: (N, n) Jacobian rows dr/dx, shading held fixed (0 on invalid rows; None without jacobian).
    """

    cost: float
    scale: float
    n: int
    rms: float
    contrast: float
    shading: list
    weights: list
    r: np.ndarray
    valid: np.ndarray
    H: np.ndarray | None = None
    g: np.ndarray | None = None
    J: np.ndarray | None = None
    sizes: list = field(default_factory=list)


def check_view(view: View, p: int) -> None:
    """ShadingError when a view's image does not match its camera or its samples the p unknowns."""
    im = view.image
    if not isinstance(im, np.ndarray) or im.ndim != 2:
        raise ShadingError(f"image must be an (H, W) grey numpy array, got {getattr(im, 'shape', type(im))}")
    H, W = im.shape
    if (W, H) != tuple(view.camera.size):
        raise ShadingError(f"image size {W}x{H} does not match camera {view.camera.name!r} size "
                           f"{view.camera.size[0]}x{view.camera.size[1]} (pass the pyramid level's camera)")
    if view.samples.M.shape[2] != p:
        raise ShadingError(f"P must have {view.samples.M.shape[2]} values, got {p}")


@numba.njit(cache=True, nogil=True)
def _shading_row(basis, n, t, D):  # pragma: no cover - compiled
    """Row n of the design of `solve_shading`: D[n] = [t·φ_n, 1]."""
    B = basis.shape[1]
    for i in range(B):
        D[n, i] = t * basis[n, i]
    D[n, B] = 1.0


@numba.njit(cache=True, nogil=True, fastmath=True)
def _gram_kernel(A, w, b, G, rhs):  # pragma: no cover - compiled
    """G = Σ_n w_n A_n A_nᵀ (m, m), rhs = Σ_n w_n A_n b_n (m,), float64 sums over the rows of A
    (N, m), in blocks of 256 rows copied transposed so that the inner sums vectorise. (A BLAS
    product was 2–5× slower in the tracker: OpenBLAS's threads spin on a busy machine.)"""
    N, m = A.shape
    BS = 256
    blk = np.empty((m, BS))
    wblk = np.empty((m, BS))
    G[:] = 0.0
    rhs[:] = 0.0
    for s in range(0, N, BS):
        L = min(BS, N - s)
        for k in range(L):
            wk = w[s + k]
            for i in range(m):
                a = A[s + k, i]
                blk[i, k] = a
                wblk[i, k] = wk * a
        for i in range(m):
            acc = 0.0
            for k in range(L):
                acc += wblk[i, k] * b[s + k]
            rhs[i] += acc
            for j in range(i, m):
                acc = 0.0
                for k in range(L):
                    acc += wblk[i, k] * blk[j, k]
                G[i, j] += acc
    for i in range(m):
        for j in range(i):
            G[i, j] = G[j, i]


@numba.njit(cache=True, nogil=True)
def _model_point(X0, M, P, Rh, th, Rc, tc, n):  # pragma: no cover - compiled
    """Point n of X_m = X0 + M·P: A = R_h X_m (the rotated model point, for the Jacobian) and its
    camera coordinates (X, Y, Z) = R_c (A + t_h) + t_c."""
    xm0 = X0[n, 0]
    xm1 = X0[n, 1]
    xm2 = X0[n, 2]
    for j in range(P.shape[0]):
        xm0 += M[n, 0, j] * P[j]
        xm1 += M[n, 1, j] * P[j]
        xm2 += M[n, 2, j] * P[j]
    a0 = Rh[0, 0] * xm0 + Rh[0, 1] * xm1 + Rh[0, 2] * xm2
    a1 = Rh[1, 0] * xm0 + Rh[1, 1] * xm1 + Rh[1, 2] * xm2
    a2 = Rh[2, 0] * xm0 + Rh[2, 1] * xm1 + Rh[2, 2] * xm2
    w0, w1, w2 = a0 + th[0], a1 + th[1], a2 + th[2]
    X = Rc[0, 0] * w0 + Rc[0, 1] * w1 + Rc[0, 2] * w2 + tc[0]
    Y = Rc[1, 0] * w0 + Rc[1, 1] * w1 + Rc[1, 2] * w2 + tc[1]
    Z = Rc[2, 0] * w0 + Rc[2, 1] * w1 + Rc[2, 2] * w2 + tc[2]
    return a0, a1, a2, X, Y, Z


@numba.njit(cache=True, nogil=True)
def _jacobian_row(hx, hy, jxx, jxy, jyx, jyy, iz, x, y, Rc, Rh, M, n, a0, a1, a2, J, row):  # pragma: no cover
    """J[row] = d q / dx, x = [P, δω, δt], of a quantity q of the image point of model point n
    (X_m = X0[n] + M[n]·P, A = R_h X_m = (a0, a1, a2)) whose derivative in the distorted pixel is
    (hx, hy) = dq/d(u, v) · K (∇I · K for a sample's grey level; K's rows for the pixel itself);
    (x, y) the normalised point, iz = 1/Z_c, (jxx, jxy, jyx, jyy) the distortion Jacobian. The
    chain rule through the camera R_c and the head pose (left increment: dX/dδω = −[A]×)."""
    p = M.shape[2]
    bx = (hx * jxx + hy * jyx) * iz                                # d q / d X_c
    by = (hx * jxy + hy * jyy) * iz
    bz = -(bx * x + by * y)
    g0 = Rc[0, 0] * bx + Rc[1, 0] * by + Rc[2, 0] * bz            # world frame: R_cᵀ ∇
    g1 = Rc[0, 1] * bx + Rc[1, 1] * by + Rc[2, 1] * bz
    g2 = Rc[0, 2] * bx + Rc[1, 2] * by + Rc[2, 2] * bz
    m0 = Rh[0, 0] * g0 + Rh[1, 0] * g1 + Rh[2, 0] * g2             # model frame: R_hᵀ ∇
    m1 = Rh[0, 1] * g0 + Rh[1, 1] * g1 + Rh[2, 1] * g2
    m2 = Rh[0, 2] * g0 + Rh[1, 2] * g1 + Rh[2, 2] * g2
    for j in range(p):
        J[row, j] = m0 * M[n, 0, j] + m1 * M[n, 1, j] + m2 * M[n, 2, j]
    J[row, p] = a1 * g2 - a2 * g1                                  # (R_h X_m) × ∇
    J[row, p + 1] = a2 * g0 - a0 * g2
    J[row, p + 2] = a0 * g1 - a1 * g0
    J[row, p + 3] = g0
    J[row, p + 4] = g1
    J[row, p + 5] = g2


@numba.njit(cache=True, nogil=True)
def _rows_kernel(X0, M, tex, basis, P, Rh, th, w, Rc, tc, cam, img, jac, weights, solve,
                 obs, T, valid, J, D, ws):  # pragma: no cover - compiled
    """Per sample of one view: observed value, blended texture, validity, with `jac` the image side
    of the Jacobian row d obs/dx; with `solve` the design row D and weight ws of the shading solve
    (`weights`, or 1 on valid samples when empty; 0 where invalid)."""
    N, K = X0.shape[0], w.shape[0]
    fx, sk, cx, fy, cy = cam[0], cam[1], cam[2], cam[3], cam[4]
    c = cam[5:]
    for n in range(N):
        a0, a1, a2, X, Y, Z = _model_point(X0, M, P, Rh, th, Rc, tc, n)
        t = 0.0
        for k in range(K):
            t += tex[n, k] * w[k]
        T[n] = t
        x = y = iz = rad = drad = val = gu = gv = 0.0
        ok = Z > NEAR
        if ok:
            iz = 1.0 / Z
            x, y = X * iz, Y * iz
            xd, yd, rad, drad = _distort(x, y, c)
            val, gu, gv, ok = _bilinear_at(img, 0, fx * xd + sk * yd + cx, fy * yd + cy)
        valid[n] = ok
        if solve:
            _shading_row(basis, n, t, D)
            ws[n] = (weights[n] if weights.shape[0] else 1.0) if ok else 0.0
        if not ok:
            obs[n] = 0.0
            if jac:
                for j in range(J.shape[1]):
                    J[n, j] = 0.0
            continue
        obs[n] = val
        if not jac:
            continue
        jxx, jxy, jyx, jyy = _distort_jacobian(x, y, rad, drad, c)
        _jacobian_row(gu * fx, gu * sk + gv * fy, jxx, jxy, jyx, jyy, iz, x, y,   # ∇I · K
                      Rc, Rh, M, n, a0, a1, a2, J, n)


@numba.njit(cache=True, nogil=True)
def _residual_kernel(obs, T, valid, basis, tex, dw, coef, jac, J, r):  # pragma: no cover - compiled
    """r = (obs − (φ·a)·T − b)·valid and, with jac, the model side of J: J[:, :p] −= (φ·a)·dT/dP,
    dT/dP = Σ_k T_k dw_k/dP."""
    B = basis.shape[1]
    K, p = dw.shape[0], dw.shape[1]
    for n in range(obs.shape[0]):
        if not valid[n]:
            r[n] = 0.0
            continue
        shade = 0.0
        for i in range(B):
            shade += basis[n, i] * coef[i]
        r[n] = obs[n] - shade * T[n] - coef[B]
        if jac:
            for j in range(p):
                d = 0.0
                for k in range(K):
                    d += tex[n, k] * dw[k, j]
                J[n, j] -= shade * d


@numba.njit(cache=True, nogil=True)
def _points_kernel(X0, M, P, Rh, th, Rc, tc, cam, target, r, J):  # pragma: no cover - compiled
    """Per model point n (X_m = X0[n] + M[n]·P): r[2n], r[2n + 1] = its pixel (u, v) − target[n] and
    J[2n], J[2n + 1] their rows d(u, v)/dx (`_jacobian_row` with K's rows). No near-plane test
    (as `render.camera.project_jacobian`: the caller keeps the points in front)."""
    fx, sk, cx, fy, cy = cam[0], cam[1], cam[2], cam[3], cam[4]
    c = cam[5:]
    for n in range(X0.shape[0]):
        a0, a1, a2, X, Y, Z = _model_point(X0, M, P, Rh, th, Rc, tc, n)
        iz = 1.0 / Z
        x, y = X * iz, Y * iz
        xd, yd, rad, drad = _distort(x, y, c)
        r[2 * n] = fx * xd + sk * yd + cx - target[n, 0]
        r[2 * n + 1] = fy * yd + cy - target[n, 1]
        jxx, jxy, jyx, jyy = _distort_jacobian(x, y, rad, drad, c)
        _jacobian_row(fx, sk, jxx, jxy, jyx, jyy, iz, x, y, Rc, Rh, M, n, a0, a1, a2, J, 2 * n)
        _jacobian_row(0.0, fy, jxx, jxy, jyx, jyy, iz, x, y, Rc, Rh, M, n, a0, a1, a2, J, 2 * n + 1)


def point_residuals(camera: Camera, X0: np.ndarray, M: np.ndarray, P, R, t, target: np.ndarray):
    """Reprojection residuals of model points and their Jacobian, one compiled pass (the landmark
    term of real-video tracking, `tracker.tracking.landmark_fit.residual_jacobian`).

    Args:
        camera: the view; X0 (L, 3), M (L, 3, p): the points X_m = X0 + M·P (mm, model frame);
            P (p,), R (3, 3), t (3,): the state (model → world); target (L, 2) pixels.
    Returns:
        r (2L,): (u, v) − target per point, pixels; J (2L, p + 6): d r / d[P, δω, δt] (the left
        rotation increment of `tracker.tracking.fit.State.step`), float64.
    """
    Rc, tc, cam = _camera_constants(camera)
    X0 = np.ascontiguousarray(X0, np.float64)
    M = np.ascontiguousarray(M, np.float64)
    L, p = X0.shape[0], M.shape[2]
    r, J = np.empty(2 * L), np.empty((2 * L, p + 6))
    _points_kernel(X0, M, np.ascontiguousarray(P, np.float64), np.ascontiguousarray(R, np.float64),
                   np.ascontiguousarray(t, np.float64), Rc, tc, cam, np.ascontiguousarray(target, np.float64), r, J)
    return r, J


@numba.njit(cache=True, nogil=True)
def _robust_weight(a, c, kind):  # pragma: no cover - compiled
    """IRLS weight of |r| = a with threshold c: Huber (kind 0) min(1, c/a), Tukey (1) (1 − (a/c)²)²."""
    if kind == 0:
        return 1.0 if a <= c else c / a
    return (1.0 - (a / c) ** 2) ** 2 if a < c else 0.0


@numba.njit(cache=True, nogil=True)
def _weights_kernel(a, valid, c, kind, w):  # pragma: no cover - compiled
    for n in range(a.shape[0]):
        w[n] = _robust_weight(a[n], c, kind) if valid[n] else 0.0


@numba.njit(cache=True, nogil=True)
def _irls_kernel(r, valid, obs, c, w, stats):  # pragma: no cover - compiled
    """Huber weights w and the sums stats = [Σρ, n, Σr², Σobs, Σobs²] over the valid samples."""
    for n in range(r.shape[0]):
        if not valid[n]:
            w[n] = 0.0
            continue
        a = abs(r[n])
        w[n] = _robust_weight(a, c, 0)
        stats[0] += 0.5 * a * a if a <= c else c * a - 0.5 * c * c
        stats[1] += 1.0
        stats[2] += r[n] * r[n]
        stats[3] += obs[n]
        stats[4] += obs[n] * obs[n]


def _camera_constants(camera: Camera):
    """(R (3, 3), t (3,), [fx, skew, cx, fy, cy, k1 … s4] (17,)) of a camera, cached on it."""
    cc = camera.__dict__.get("_kernel_constants")
    if cc is None:
        cc = (np.ascontiguousarray(camera.R), np.ascontiguousarray(camera.t),
              np.array(camera._coefficients, np.float64))
        object.__setattr__(camera, "_kernel_constants", cc)
    return cc


def _solve_shading_system(D: np.ndarray, w: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """Weighted least squares D·c ≈ observed (design rows D (N, B + 1), weights w), float64 sums
    and solve, with the ridge of `solve_shading` towards the identity shading a = e_0 (not on the
    bias)."""
    B = D.shape[1] - 1
    G, rhs = np.empty((B + 1, B + 1)), np.empty(B + 1)
    _gram_kernel(D, w, observed, G, rhs)
    ridge = 1e-9 * (G.diagonal().max() + 1e-12)
    a0 = np.zeros(B + 1)
    a0[0] = 1.0
    b = rhs - G @ a0                                  # solve for the step from a0
    G[np.arange(B), np.arange(B)] += ridge
    try:
        return a0 + np.linalg.solve(G, b)
    except np.linalg.LinAlgError:
        return a0


@numba.njit(cache=True, nogil=True)
def _design_kernel(model, basis, D):  # pragma: no cover - compiled
    for n in range(model.shape[0]):
        _shading_row(basis, n, model[n], D)


def solve_shading(observed: np.ndarray, model: np.ndarray, basis: np.ndarray, weights: np.ndarray,
                  dtype=np.float64) -> np.ndarray:
    """Shading coefficients a (B,) and bias b minimising Σ w (observed − (φ·a)·model − b)².

    Closed-form weighted least squares with a tiny ridge (1e-9 of the Gram matrix's largest
    diagonal entry) pulling a towards the identity shading (a = e_0: s ≡ 1), so that a model
    without contrast gets gain 1 and the bias takes the difference. (`evaluate` writes the same
    design rows in its compiled sample pass.)

    Args:
        observed, model: (N,); basis: (N, B) φ (column 0 the constant 1); weights: (N,) ≥ 0.
        dtype: of the stored design rows (`evaluate` uses its `dtype`, float32 in the tracker:
            coefficients to ~1e-6); the sums are float64.
    Returns:
        (B + 1,) float64: a, then b.
    """
    basis = np.ascontiguousarray(basis, np.float64)
    N, B = basis.shape
    D = np.empty((N, B + 1), dtype)
    _design_kernel(np.ascontiguousarray(model, np.float64), basis, D)
    return _solve_shading_system(D, np.ascontiguousarray(weights, np.float64),
                                 np.ascontiguousarray(observed, np.float64))


def robust_scale(r: np.ndarray, valid: np.ndarray) -> float:
    """MAD scale 1.4826 · median |r| over the valid samples, at least MIN_SCALE (1.0 when none)."""
    a = np.abs(r[valid])
    return max(MAD_TO_STD * float(np.median(a)), MIN_SCALE) if a.size else 1.0


def robust_weights(r: np.ndarray, valid: np.ndarray, kind: str = "huber", scale=None, k: float | None = None):
    """IRLS weights of residuals r (N,) or (N, C) (|r| the norm over channels); invalid rows get 0.

    kind "huber": w = min(1, k·σ/|r|), k = 1.345 (default; what `evaluate` uses); "tukey":
    w = (1 − (r/(kσ))²)² for |r| < kσ, k = 4.685. σ = `scale`, or `robust_scale` (MAD).
    Returns (N,) weights in [0, 1].
    """
    r = np.asarray(r, np.float64)
    a = np.abs(r) if r.ndim == 1 else np.linalg.norm(r, axis=1)
    valid = np.asarray(valid, np.bool_)
    scale = robust_scale(a, valid) if scale is None else max(float(scale), 1e-12)
    if kind not in ("huber", "tukey"):
        raise ShadingError(f"robust weights must be 'huber' or 'tukey', got {kind!r}")
    c = (HUBER if kind == "huber" else 4.685) if k is None else k
    w = np.empty(len(a))
    _weights_kernel(np.ascontiguousarray(a), valid, c * scale, 0 if kind == "huber" else 1, w)
    return w


def huber_cost(r: np.ndarray, k: float = HUBER) -> float:
    """Σ ρ(r) of residuals already in units of their scale: ½r² for |r| ≤ k, k|r| − ½k² beyond
    (the cost whose IRLS weights `robust_weights(kind="huber")` gives)."""
    a = np.abs(np.asarray(r, np.float64))
    return float(np.where(a <= k, 0.5 * a * a, k * a - 0.5 * k * k).sum())


def normal_equations(r: np.ndarray, J: np.ndarray, w: np.ndarray):
    """Gauss–Newton system of ½ Σ w r²: H = Jᵀ W J (n, n), g = Jᵀ W r (n,), float64 sums.

    Args: r (N,), J (N, n) (float32 rows in the fitting loop), w (N,). The step is δx = −H⁻¹ g.
    """
    n = J.shape[1]
    H, g = np.empty((n, n)), np.empty(n)
    _gram_kernel(np.ascontiguousarray(J), np.ascontiguousarray(w, np.float64), np.ascontiguousarray(r, np.float64), H, g)
    return H, g


def evaluate(views, clone: Clone, P, R, t, scale=None, weights=None, shading=None,
             huber: float = HUBER, jacobian: bool = True, dtype=np.float32) -> Evaluation:
    """The fitting cost of all views at the state (P, R_h, t_h), its normal equations and diagnostics.

    Steps: per view the compiled sample pass (`_rows_kernel`: the residual's image side, blended
    texture, Jacobian rows, and the shading system weighted by `weights` or the valid samples),
    the shading solve (`solve_shading`'s system; or the given `shading`), the residuals
    r = obs − (φ·a)·T − b and J = d obs/dx − (φ·a)·[dT/dP, 0, 0] (shading held fixed,
    `_residual_kernel`); over all views the robust scale (`robust_scale`, unless given), the Huber
    weights (`robust_weights`' formula) and cost (`_irls_kernel`) and `normal_equations`.

    Args:
        views: V `View`s (camera, image, samples) of one pyramid level.
        clone: the clone (blend law).
        P: (p,) parameters; R: (3, 3) head rotation R_h (model → world); t: (3,) t_h.
        scale: residual scale (None: MAD of this evaluation's residuals).
        weights: per view (N_v,) weights of the shading solve (the IRLS weights of the level's
            best evaluation), or None / None entries for the valid samples.
        shading: per view (B + 1,) coefficients to use instead of solving them.
        huber: Huber threshold in units of the scale.
        jacobian: also compute J, H and g.
        dtype: of J and the normal-equation products (float32 or float64; the per-sample
            arithmetic is float64 either way).
    Returns:
        Evaluation.
    """
    P = np.ascontiguousarray(P, np.float64).reshape(-1)
    R = np.ascontiguousarray(R, np.float64)
    t = np.ascontiguousarray(t, np.float64).reshape(-1)
    p = len(P)
    n_x = p + 6
    if p != clone.n_params:
        raise ShadingError(f"P must have {clone.n_params} values, got {p}")
    if R.shape != (3, 3) or t.shape != (3,):
        raise ShadingError(f"head pose needs a (3, 3) rotation and a (3,) translation, got {R.shape} {t.shape}")
    wb, dwb = blend_weights_jacobian(clone, P)
    sizes = [len(view.samples) for view in views]
    N = sum(sizes)
    obs, T, r, valid = np.empty(N), np.empty(N), np.empty(N), np.empty(N, np.bool_)
    J = np.empty((N if jacobian else 0, n_x), dtype)
    coefs, i = [], 0
    for v, view in enumerate(views):
        check_view(view, p)
        S, sl = view.samples, slice(i, i + sizes[v])
        i += sizes[v]
        if sizes[v] == 0:
            coefs.append(None)
            continue
        given = shading is not None and shading[v] is not None
        sw = weights[v] if weights is not None and weights[v] is not None else np.zeros(0)
        rows = 0 if given else sizes[v]
        D, ws = np.empty((rows, S.basis.shape[1] + 1), dtype), np.empty(rows)
        Rc, tc, cam = _camera_constants(view.camera)
        Jv = J[sl] if jacobian else J
        _rows_kernel(S.X0, S.M, S.tex, S.basis, P, R, t, wb, Rc, tc, cam, view.image[..., None], jacobian,
                     sw, not given, obs[sl], T[sl], valid[sl], Jv, D, ws)
        coef = np.asarray(shading[v], np.float64) if given else _solve_shading_system(D, ws, obs[sl])
        _residual_kernel(obs[sl], T[sl], valid[sl], S.basis, S.tex, dwb, coef, jacobian, Jv, r[sl])
        coefs.append(coef)
    if scale is None:
        scale = robust_scale(r, valid)
    w, stats = np.empty(N), np.zeros(5)
    k = huber * scale
    _irls_kernel(r, valid, obs, k, w, stats)
    n = int(stats[1])
    mean = stats[3] / max(n, 1)
    ev = Evaluation(cost=stats[0] / scale ** 2, scale=float(scale), n=n,
                    rms=float(np.sqrt(stats[2] / n)) if n else float("inf"),
                    contrast=float(np.sqrt(max(stats[4] / n - mean * mean, 0.0))) if n > 1 else 0.0,
                    shading=coefs, weights=_split(w, coefs, sizes), r=r, valid=valid, sizes=sizes)
    if jacobian:
        H, g = normal_equations(r, J, w)
        ev.H, ev.g, ev.J = H / scale ** 2, g / scale ** 2, J
    return ev


def _split(x: np.ndarray, coefs, sizes):
    """Per view slices of the concatenated x (None for empty views)."""
    out, i = [], 0
    for c, s in zip(coefs, sizes):
        out.append(None if c is None else x[i:i + s])
        i += s
    return out


def jacobian_error(views, clone: Clone, P, R, t, eps=None, dtype=np.float32) -> float:
    """Max over the n unknowns of ‖J_j − J_fd,j‖ / ‖J_fd,j‖: the Jacobian of `evaluate` against
    central differences of its own residuals (shading and scale of the first evaluation held fixed,
    rows whose validity changes left out).

    Args:
        eps: (n,) steps; default 1e-5 for P and δt (mm), 1e-7 for δω (rad).
        dtype: of the Jacobian checked (the tracker's float32 by default).
    """
    P = np.asarray(P, np.float64)
    p = len(P)
    eps = np.r_[[1e-5] * p, [1e-7] * 3, [1e-5] * 3] if eps is None else np.asarray(eps, np.float64)
    ev0 = evaluate(views, clone, P, R, t, jacobian=False)
    ev = evaluate(views, clone, P, R, t, scale=ev0.scale, shading=ev0.shading, dtype=dtype)

    def residuals(dx):
        e = evaluate(views, clone, P + dx[:p], so3_exp(dx[p:p + 3]) @ R, t + dx[p + 3:], scale=ev0.scale,
                     shading=ev0.shading, jacobian=False)
        return e.r, e.valid

    worst = 0.0
    for j in range(p + 6):
        dx = np.zeros(p + 6)
        dx[j] = eps[j]
        (rp, vp), (rm, vm) = residuals(dx), residuals(-dx)
        keep = vp & vm & ev.valid
        fd = (rp - rm)[keep] / (2 * eps[j])
        err = np.linalg.norm(ev.J[keep, j] - fd) / max(np.linalg.norm(fd), 1e-300)
        worst = max(worst, float(err))
    return worst
