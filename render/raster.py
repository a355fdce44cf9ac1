"""Visibility pass: which triangle, at which barycentrics and depth, every pixel of a view sees.

Three rasterizers with one output (`Raster`):
- `rasterize`: an exact z-buffer compiled with numba (the one the tracker uses, ~0.3 ms a view at
  160×120), vertices projected by a compiled loop over `render.camera.distortion_terms`;
- `rasterize_numpy`: the same z-buffer vectorised in numpy (reference, no compilation);
- `rasterize_gl`: a pyrender (OpenGL, EGL offscreen) id pass with flat per-triangle id colours, whose
  ids are validated by recomputed barycentrics (multisampling blends ids at edges: those are dropped).

Conventions: pixel (0, 0) is the centre of the top-left pixel, a pixel is covered by a triangle when
its centre lies inside the triangle (edges included). Distortion is applied to the vertices and the
projected triangles are straight-edged (exact for small triangles). Barycentrics are perspective
correct: the surface point is Σ_k bary_k · X[faces[tri, k]]. Depth is the camera-frame z in mm.
Triangles facing away from the camera (oriented counter-clockwise seen from outside) are culled.
"""
from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np

from .camera import Camera, distortion_terms, project_camera_points
from .clone import FaceGeometry
from .errors import FapcloneError

#: Near plane, mm: triangles with a vertex closer than this to the camera are dropped.
NEAR = 1.0


class RasterError(FapcloneError):
    """Invalid input to the visibility pass."""


class Raster(NamedTuple):
    """Output of a visibility pass (unpacks as `tri_id, bary, depth`).

    tri_id: (H, W) int32 triangle index, −1 where no triangle is seen.
    bary: (H, W, 3) float32 perspective-correct barycentrics (0 where empty).
    depth: (H, W) float32 camera-frame z, mm (inf where empty).
    """

    tri_id: np.ndarray
    bary: np.ndarray
    depth: np.ndarray


def check_mesh(Xw, faces) -> tuple[np.ndarray, np.ndarray]:
    """Xw (V, 3) float64 and faces (T, 3) int64 (no copy when they already are), or RasterError."""
    Xw = np.asarray(Xw, dtype=np.float64)
    faces = np.asarray(faces)
    if Xw.ndim != 2 or Xw.shape[1] != 3:
        raise RasterError(f"vertices must be (V, 3), got {Xw.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.dtype.kind not in "iu":
        raise RasterError(f"faces must be (T, 3) integers, got {faces.shape} {faces.dtype}")
    if faces.size and (faces.min() < 0 or faces.max() >= len(Xw)):
        raise RasterError(f"faces index vertices outside 0..{len(Xw) - 1}")
    if not np.isfinite(Xw).all():
        raise RasterError("vertices contain NaN or infinite values")
    return Xw, faces.astype(np.int64, copy=False)


def front_facing(camera: Camera, Xw: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(T,) bool: triangle in front of the near plane and facing the camera (CCW from outside)."""
    return _front_facing(camera.to_camera(Xw), faces)


def _front_facing(Xc: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b, c = Xc[faces[:, 0]], Xc[faces[:, 1]], Xc[faces[:, 2]]
    u, v = b - a, c - a
    # (u × v) · a < 0: the outward normal points towards the camera centre
    d = ((u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1]) * a[:, 0] + (u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2]) * a[:, 1]
         + (u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]) * a[:, 2])
    return (a[:, 2] > NEAR) & (b[:, 2] > NEAR) & (c[:, 2] > NEAR) & (d < 0)


#: Bounding-box sizes (pixels) of the triangle buckets the rasterizer broadcasts over.
_BUCKETS = (1, 2, 3, 4, 5, 6, 8, 10, 12, 16, 20, 24, 32, 48, 64, 96, 128, 192, 256, 384, 512, 768,
            1024, 1536, 2048, 4096, 8192)
#: Tolerance of the inside test on barycentrics (closes rounding cracks on shared edges).
_EPS = 1e-7


def _triangle_setup(uv: np.ndarray, iz: np.ndarray, faces: np.ndarray, x0: np.ndarray, y0: np.ndarray):
    """Per triangle (T rows), the affine planes of the perspective-correct barycentric numerators
    q1 = b1/z1, q2 = b2/z2 and of 1/z over the pixel grid, relative to the corner (x0, y0).

    b1, b2 are the screen barycentrics; bary = (1/z − q1 − q2, q1, q2)·z. Returns (T, 3, 3) float64
    C with value_j(x, y) = C[:, j, 0]·(x − x0) + C[:, j, 1]·(y − y0) + C[:, j, 2] for j = q1, q2, 1/z,
    the (T, 2, 3) planes of b1, b2 (same layout) and the (T,) signed screen area.
    """
    f0, f1, f2 = faces[:, 0], faces[:, 1], faces[:, 2]
    ux, uy = uv[:, 0], uv[:, 1]
    px, py = ux[f0] - x0, uy[f0] - y0
    e1x, e1y = ux[f1] - ux[f0], uy[f1] - uy[f0]
    e2x, e2y = ux[f2] - ux[f0], uy[f2] - uy[f0]
    area = e1x * e2y - e1y * e2x
    inv = 1.0 / np.where(area == 0, 1.0, area)
    b1 = np.stack([e2y * inv, -e2x * inv, (e2x * py - e2y * px) * inv], 1)
    b2 = np.stack([-e1y * inv, e1x * inv, (e1y * px - e1x * py) * inv], 1)
    z0, z1, z2 = iz[f0], iz[f1], iz[f2]
    izp = (z1 - z0)[:, None] * b1 + (z2 - z0)[:, None] * b2
    izp[:, 2] += z0
    C = np.stack([b1 * z1[:, None], b2 * z2[:, None], izp], 1)
    return C, np.stack([b1, b2], 1), area


@numba.njit(cache=True, nogil=True)
def _zbuffer(uv, z, faces, W, H, zbuf, tri, bary):  # pragma: no cover - compiled
    """Scan every front-facing triangle's bounding box; keep the nearest covering triangle.

    Front-facing ⟺ negative signed screen area (CCW from outside, image y down), in front of the
    near plane; the same test as `_front_facing` in camera space for a non-flipping projection.
    """
    for t in range(faces.shape[0]):
        i0, i1, i2 = faces[t, 0], faces[t, 1], faces[t, 2]
        if not (z[i0] > NEAR and z[i1] > NEAR and z[i2] > NEAR):
            continue
        x0, y0, x1, y1, x2, y2 = uv[i0, 0], uv[i0, 1], uv[i1, 0], uv[i1, 1], uv[i2, 0], uv[i2, 1]
        area = (x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0)
        if not (area < 0.0):                      # back-facing, degenerate or NaN projection
            continue
        xmin = max(int(np.ceil(min(x0, x1, x2))), 0)
        xmax = min(int(np.floor(max(x0, x1, x2))), W - 1)
        ymin = max(int(np.ceil(min(y0, y1, y2))), 0)
        ymax = min(int(np.floor(max(y0, y1, y2))), H - 1)
        inv = 1.0 / area
        z0, z1, z2 = 1.0 / z[i0], 1.0 / z[i1], 1.0 / z[i2]
        for y in range(ymin, ymax + 1):
            for x in range(xmin, xmax + 1):
                b1 = ((x - x0) * (y2 - y0) - (y - y0) * (x2 - x0)) * inv
                b2 = ((y - y0) * (x1 - x0) - (x - x0) * (y1 - y0)) * inv
                b0 = 1.0 - b1 - b2
                if b0 < -_EPS or b1 < -_EPS or b2 < -_EPS:
                    continue
                q0, q1, q2 = b0 * z0, b1 * z1, b2 * z2
                s = q0 + q1 + q2                  # 1/z, perspective correct
                d = 1.0 / s
                if d < zbuf[y, x]:
                    zbuf[y, x] = d
                    tri[y, x] = t
                    bary[y, x, 0] = q0 / s
                    bary[y, x, 1] = q1 / s
                    bary[y, x, 2] = q2 / s


def _projected_mesh(camera: Camera, Xw, faces):
    """The checked mesh's faces (T, 3), camera-frame vertices Xc (V, 3) and their pixels uv (V, 2)
    (NaN/inf behind the camera): what every rasterizer starts from."""
    Xw, faces = check_mesh(Xw, faces)
    Xc = camera.to_camera(Xw)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = project_camera_points(camera, Xc)
    return faces, Xc, uv


_distort = numba.njit(nogil=True)(distortion_terms)


@numba.njit(cache=True, nogil=True)
def _project_kernel(Xw, Rc, tc, cam, uv, z):  # pragma: no cover - compiled
    """Camera-frame depth z (V,) and distorted pixels uv (V, 2) of world points (NaN behind the
    camera), as `render.camera.project_camera_points`."""
    fx, sk, cx, fy, cy = cam[0], cam[1], cam[2], cam[3], cam[4]
    c = cam[5:]
    for v in range(Xw.shape[0]):
        x0, x1, x2 = Xw[v, 0], Xw[v, 1], Xw[v, 2]
        X = Rc[0, 0] * x0 + Rc[0, 1] * x1 + Rc[0, 2] * x2 + tc[0]
        Y = Rc[1, 0] * x0 + Rc[1, 1] * x1 + Rc[1, 2] * x2 + tc[1]
        Z = Rc[2, 0] * x0 + Rc[2, 1] * x1 + Rc[2, 2] * x2 + tc[2]
        z[v] = Z
        if Z > 1e-9:
            xd, yd, _, _ = _distort(X / Z, Y / Z, c)
            uv[v, 0] = fx * xd + sk * yd + cx
            uv[v, 1] = fy * yd + cy
        else:
            uv[v, 0] = np.nan
            uv[v, 1] = np.nan


def rasterize(camera: Camera, Xw, faces) -> Raster:
    """Exact z-buffer visibility of a triangle mesh in one view (compiled loop over triangles).

    Args:
        camera: the view (its `size` sets H, W).
        Xw: (V, 3) world vertices, mm.
        faces: (T, 3) triangles, counter-clockwise seen from outside.
    Returns:
        Raster(tri_id (H, W) int32, bary (H, W, 3) float32, depth (H, W) float32).
    """
    Xw, faces = check_mesh(Xw, faces)
    W, H = camera.size
    uv, z = np.empty((len(Xw), 2)), np.empty(len(Xw))
    _project_kernel(np.ascontiguousarray(Xw), np.ascontiguousarray(camera.R), np.ascontiguousarray(camera.t),
                    np.array(camera._coefficients), uv, z)
    depth = np.full((H, W), np.inf, np.float32)
    tri_id = np.full((H, W), -1, np.int32)
    bary = np.zeros((H, W, 3), np.float32)
    _zbuffer(uv, z, np.ascontiguousarray(faces), W, H, depth, tri_id, bary)
    return Raster(tri_id, bary, depth)


def rasterize_numpy(camera: Camera, Xw, faces) -> Raster:
    """`rasterize` vectorised in numpy (the reference the compiled loop is tested against).

    Triangles are bucketed by bounding-box size; each bucket tests its B×B pixel centres by
    broadcasting, and a min-reduction on (depth bits << 32 | triangle) keys resolves the z-buffer.
    """
    faces, Xc, uv = _projected_mesh(camera, Xw, faces)
    W, H = camera.size
    idx = np.flatnonzero(_front_facing(Xc, faces))
    with np.errstate(divide="ignore"):
        iz = 1.0 / Xc[:, 2]
    f = faces[idx]
    tu, tv = uv[f, 0], uv[f, 1]                                   # (T', 3)
    with np.errstate(invalid="ignore"):
        x0 = np.maximum(np.ceil(tu.min(1)), 0)
        y0 = np.maximum(np.ceil(tv.min(1)), 0)
        bw = np.minimum(np.floor(tu.max(1)), W - 1) - x0 + 1
        bh = np.minimum(np.floor(tv.max(1)), H - 1) - y0 + 1
    ok = (bw > 0) & (bh > 0)                                      # NaN (bad projection) compares False
    idx, f, x0, y0, bw, bh = idx[ok], f[ok], x0[ok], y0[ok], bw[ok], bh[ok]
    C, _, area = _triangle_setup(uv, iz, f, x0, y0)
    ok = area != 0
    idx, C, x0, y0, bw, bh = idx[ok], C[ok], x0[ok], y0[ok], bw[ok], bh[ok]
    # planes scaled by z0 (a positive factor per triangle): values O(1), signs unchanged
    z0 = 1.0 / C[:, 2, 2]
    C32 = (C * z0[:, None, None]).astype(np.float32)
    base = (y0 * W + x0).astype(np.int64)
    side = np.maximum(bw, bh)
    bucket = np.searchsorted(_BUCKETS, side)
    cand = {k: [] for k in ("key", "pix", "tri", "q1", "q2", "s")}
    n_cand = 0
    for j in np.unique(bucket):
        B = _BUCKETS[j]
        sel = np.flatnonzero(bucket == j)
        c = C32[sel][:, :, :, None, None]                          # (n, 3, 3, 1, 1)
        d = np.arange(B, dtype=np.float32)
        dx, dy = d[None, None, :], d[None, :, None]
        q1 = c[:, 0, 0] * dx + c[:, 0, 1] * dy + c[:, 0, 2]       # (n, B, B)
        q2 = c[:, 1, 0] * dx + c[:, 1, 1] * dy + c[:, 1, 2]
        sz = c[:, 2, 0] * dx + c[:, 2, 1] * dy + c[:, 2, 2]
        inside = (q1 >= -_EPS) & (q2 >= -_EPS) & (sz - q1 - q2 >= -_EPS)
        if B > 1:
            inside &= (dx < bw[sel, None, None]) & (dy < bh[sel, None, None])
        nz = np.flatnonzero(inside)
        t = nz // (B * B)
        yy, xx = (nz // B) % B, nz % B
        st = sel[t]
        q1, q2, sz = q1.ravel()[nz], q2.ravel()[nz], sz.ravel()[nz]
        depth_bits = (z0[st] / sz).astype(np.float32).view(np.int32).astype(np.int64)
        cand["key"].append((depth_bits << 32) | (np.arange(len(nz)) + n_cand))
        cand["pix"].append(base[st] + yy * W + xx)
        cand["tri"].append(st)
        cand["q1"].append(q1)
        cand["q2"].append(q2)
        cand["s"].append(sz)
        n_cand += len(nz)
    empty = np.iinfo(np.int64).max
    zbuf = np.full(H * W, empty, np.int64)
    tri_id = np.full(H * W, -1, np.int32)
    bary = np.zeros((H * W, 3), np.float32)
    depth = np.full(H * W, np.inf, np.float32)
    if n_cand:
        cand = {k: np.concatenate(v) for k, v in cand.items()}
        np.minimum.at(zbuf, cand["pix"], cand["key"])
        pix = np.flatnonzero(zbuf != empty)
        key = zbuf[pix]
        win = key & 0xFFFFFFFF
        q1, q2, sz = cand["q1"][win], cand["q2"][win], cand["s"][win]
        tri_id[pix] = idx[cand["tri"][win]]
        # perspective-correct barycentrics (b_k / z_k normalised); depth from the key
        bary[pix] = np.stack([sz - q1 - q2, q1, q2], 1) / sz[:, None]
        depth[pix] = (key >> 32).astype(np.int32).view(np.float32)
    return Raster(tri_id.reshape(H, W), bary.reshape(H, W, 3), depth.reshape(H, W))


@numba.njit(cache=True, nogil=True)
def _edge_kernel(tri, depth, depth_jump, edge):  # pragma: no cover - compiled
    H, W = tri.shape
    for y in range(H):
        for x in range(W):
            if tri[y, x] < 0:
                edge[y, x] = False
                continue
            d = depth[y, x]
            e = x == 0 or y == 0 or x == W - 1 or y == H - 1            # the border is a silhouette
            if not e:
                for yy, xx in ((y, x - 1), (y, x + 1), (y - 1, x), (y + 1, x)):
                    if tri[yy, xx] < 0 or not abs(depth[yy, xx] - d) <= depth_jump:
                        e = True
                        break
            edge[y, x] = e


def edge_mask(raster: Raster, depth_jump: float = 5.0) -> np.ndarray:
    """(H, W) bool: covered pixels on a silhouette or occlusion edge.

    A covered pixel is an edge when one of its 4 neighbours is empty, or lies more than
    `depth_jump` mm nearer or farther (another surface), or it is on the image border; inner
    triangle edges are not edges. (A compiled loop.)
    """
    edge = np.empty(raster.tri_id.shape, np.bool_)
    _edge_kernel(np.ascontiguousarray(raster.tri_id), np.ascontiguousarray(raster.depth), float(depth_jump), edge)
    return edge


@numba.njit(cache=True, nogil=True)
def _grazing_kernel(fn, csum, centre, c2, out):  # pragma: no cover - compiled
    for t in range(fn.shape[0]):
        r0 = csum[t, 0] - 3.0 * centre[0]                               # 3 × (centroid − camera centre)
        r1 = csum[t, 1] - 3.0 * centre[1]
        r2 = csum[t, 2] - 3.0 * centre[2]
        n0, n1, n2 = fn[t, 0], fn[t, 1], fn[t, 2]
        d = n0 * r0 + n1 * r1 + n2 * r2
        out[t] = d * d < c2 * (n0 * n0 + n1 * n1 + n2 * n2) * (r0 * r0 + r1 * r1 + r2 * r2)


def grazing_mask(camera: Camera, geometry: FaceGeometry, min_cos: float = 0.15) -> np.ndarray:
    """(T,) bool: triangles seen at a grazing angle, |cos(normal, view ray)| < min_cos.

    Args:
        geometry: the world-frame `render.clone.face_geometry(Xw, faces)` (shared by the views).
    Squared, no square roots: d² < min_cos² ‖n‖² ‖ray‖² (a compiled loop).
    """
    fn, csum = geometry
    out = np.empty(len(fn), np.bool_)
    _grazing_kernel(np.ascontiguousarray(fn, np.float64), np.ascontiguousarray(csum, np.float64),
                    np.ascontiguousarray(camera.center), float(min_cos) ** 2, out)
    return out


@numba.njit(cache=True, nogil=True)
def _visible_kernel(tri_id, bary, drop, bad, tri, b, pix):  # pragma: no cover - compiled
    H, W = tri_id.shape
    n = 0
    for y in range(H):
        for x in range(W):
            t = tri_id[y, x]
            if t < 0 or (drop.shape[0] and drop[y, x]) or (bad.shape[0] and bad[t]):
                continue
            tri[n] = t
            b[n, 0], b[n, 1], b[n, 2] = bary[y, x, 0], bary[y, x, 1], bary[y, x, 2]
            pix[n, 0], pix[n, 1] = x, y
            n += 1
    return n


def visible_samples(raster: Raster, mask: np.ndarray | None = None,
                    bad_triangles: np.ndarray | None = None):
    """The visible surface samples of a view: one per covered pixel of `raster`, in raster order.

    Rasterize on `render.camera.sample_grid(camera, stride)` to get the fitting loop's samples (cell
    centres of the image, every `stride` pixels).

    Args:
        raster: the visibility pass.
        mask: optional (H, W) bool of pixels to drop (e.g. `edge_mask`).
        bad_triangles: optional (T,) bool of triangles to drop (e.g. `grazing_mask`).
    Returns:
        tri (N,) int64, bary (N, 3) float64, pix (N, 2) int64 raster pixel (x, y).
    """
    tri_id = np.ascontiguousarray(raster.tri_id)
    if mask is not None and mask.shape != tri_id.shape:
        raise RasterError(f"mask must be {tri_id.shape}, got {mask.shape}")
    drop = np.zeros((0, 0), np.bool_) if mask is None else np.ascontiguousarray(mask, np.bool_)
    bad = np.zeros(0, np.bool_) if bad_triangles is None else np.ascontiguousarray(bad_triangles, np.bool_)
    if bad.shape[0] and tri_id.size and tri_id.max() >= bad.shape[0]:
        raise RasterError(f"bad_triangles has {bad.shape[0]} entries, the raster sees triangle {tri_id.max()}")
    N = int((tri_id >= 0).sum())
    tri, b, pix = np.empty(N, np.int64), np.empty((N, 3)), np.empty((N, 2), np.int64)
    n = _visible_kernel(tri_id, np.ascontiguousarray(raster.bary), drop, bad, tri, b, pix)
    return tri[:n], b[:n], pix[:n]


# ------------------------------------------------------------ OpenGL id pass
def _renderer(size):
    import pyrender  # OpenGL: loaded only to render
    return pyrender.OffscreenRenderer(viewport_width=size[0], viewport_height=size[1])


def rasterize_gl(camera: Camera, Xw, faces, renderer=None) -> Raster:
    """The visibility pass through pyrender (OpenGL offscreen, EGL headless): flat id colours.

    Front-facing triangles are drawn unlit with their index + 1 as a 24-bit RGB colour, vertices
    pre-distorted (as `rasterize`). Multisampling blends colours at triangle edges: each decoded id
    is validated by recomputing its barycentrics at the pixel centre and dropped (−1) if outside.

    Args:
        camera, Xw (V, 3), faces (T, 3): as `rasterize`.
        renderer: optional pyrender.OffscreenRenderer of the camera's size (reuse it across calls).
    Returns:
        Raster (barycentrics and depth recomputed exactly for the validated ids).
    """
    import pyrender  # OpenGL: loaded only to render

    faces, Xc, uv = _projected_mesh(camera, Xw, faces)
    W, H = camera.size
    keep = np.flatnonzero(_front_facing(Xc, faces))
    z = Xc[:, 2]
    K = camera.K
    # camera-frame points whose undistorted pinhole projection is the distorted pixel
    Xp = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z], 1)
    f = faces[keep]
    ok = np.all(np.isfinite(Xp[f]), axis=(1, 2))
    f, keep = f[ok], keep[ok]
    ids = keep + 1
    rgb = np.stack([ids & 255, (ids >> 8) & 255, (ids >> 16) & 255], 1).astype(np.float32) / 255.0
    pos = (Xp[f].reshape(-1, 3) * np.array([1.0, -1.0, -1.0])).astype(np.float32)  # OpenGL camera frame
    col = np.repeat(np.concatenate([rgb, np.ones((len(f), 1), np.float32)], 1), 3, axis=0)
    tri_id = np.full((H, W), -1, np.int32)
    if len(f):
        mat = pyrender.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0], doubleSided=True)
        prim = pyrender.Primitive(positions=pos, color_0=col, material=mat, mode=pyrender.constants.GLTF.TRIANGLES)
        scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[1.0, 1.0, 1.0])
        scene.add(pyrender.Mesh([prim]))
        zmin, zmax = float(z[f].min()), float(z[f].max())
        # OpenCV pixel centres are at integers, OpenGL's at +0.5: shift the principal point
        cam = pyrender.IntrinsicsCamera(K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5,
                                        znear=max(zmin * 0.5, NEAR * 0.5), zfar=zmax * 2)
        scene.add(cam, pose=np.eye(4))
        own = renderer is None
        r = _renderer((W, H)) if own else renderer
        try:
            color, _ = r.render(scene, flags=pyrender.RenderFlags.FLAT)
        finally:
            if own:
                r.delete()
        c = color[..., :3].astype(np.int64)
        tri_id = (c[..., 0] | (c[..., 1] << 8) | (c[..., 2] << 16)) - 1
        tri_id[(tri_id < 0) | (tri_id >= len(faces))] = -1
        tri_id = tri_id.astype(np.int32)
    return _validated(camera, uv, Xc[:, 2], faces, tri_id)


def _validated(camera: Camera, uv, z, faces, tri_id) -> Raster:
    """Keep the ids whose triangle contains the pixel centre; exact barycentrics and depth."""
    H, W = tri_id.shape
    ys, xs = np.nonzero(tri_id >= 0)
    t = tri_id[ys, xs].astype(np.int64)
    f = faces[t]
    p0, p1, p2 = uv[f[:, 0]], uv[f[:, 1]], uv[f[:, 2]]
    e1, e2 = p1 - p0, p2 - p0
    area = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    dx, dy = xs - p0[:, 0], ys - p0[:, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        b1 = (dx * e2[:, 1] - dy * e2[:, 0]) / area
        b2 = (dy * e1[:, 0] - dx * e1[:, 1]) / area
    b0 = 1 - b1 - b2
    good = (b0 >= -1e-6) & (b1 >= -1e-6) & (b2 >= -1e-6)
    out_id = np.full((H, W), -1, np.int32)
    bary = np.zeros((H, W, 3), np.float32)
    depth = np.full((H, W), np.inf, np.float32)
    ys, xs, t, f = ys[good], xs[good], t[good], f[good]
    bz = np.stack([b0[good], b1[good], b2[good]], 1) / z[f]
    s = bz.sum(1)
    out_id[ys, xs] = t
    bary[ys, xs] = bz / s[:, None]
    depth[ys, xs] = 1 / s
    return Raster(out_id, bary, depth)
