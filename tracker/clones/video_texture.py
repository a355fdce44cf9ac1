"""Key textures of a clone sampled from video frames into its UV atlas, with visibility.

    texel map (`texel_map`):   every texel of the atlas → (triangle, barycentrics), by rasterising
                               the mesh in UV space once;
    sampling (`sample_view`):  the texels' surface points at a frame's fitted state, projected into
                               the frame; a texel is seen when the z-buffer of that view
                               (render.raster) holds the same surface there (depth within
                               `DEPTH_TOL_MM`) and the surface faces the camera (cos ≥ `MIN_COS`);
                               its colour is the frame bilinearly sampled there;
    filling (`fill_texture`):  unseen texels from fallback samplings in order (other frames), then
                               from their left/right mirror texel, then by inpainting (OpenCV Telea)
                               from what is around them; texels outside every triangle get the
                               nearest texel's colour so mipmaps do not bleed.

Shapes: textures (H, W, 3) float32 RGB in [0, 255]; masks (H, W) bool.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from render.camera import Camera
from render.clone import Clone, face_geometry
from render.raster import rasterize
from render.shading import bilinear

DEPTH_TOL_MM = 2.0
MIN_COS = 0.25
#: Largest distance (mm) from a texel's mirrored point to the surface for the mirror fill.
MIRROR_TOL_MM = 4.0


@dataclass(frozen=True)
class TexelMap:
    """tri: (H, W) int32 triangle of each texel (−1 outside every triangle); bary: (H, W, 3)."""

    tri: np.ndarray
    bary: np.ndarray

    @property
    def covered(self) -> np.ndarray:
        return self.tri >= 0


def texel_map(clone: Clone, size: tuple[int, int]) -> TexelMap:
    """Rasterise the clone's triangles in UV space at atlas size (W, H) (texel centres)."""
    W, H = size
    tri = np.full((H, W), -1, np.int32)
    bary = np.zeros((H, W, 3), np.float32)
    uvp = np.stack([clone.uv[:, 0] * W - 0.5, clone.uv[:, 1] * H - 0.5], 1)
    for t, f in enumerate(clone.faces):
        a, b, c = uvp[f]
        x0, y0 = np.floor(np.minimum(np.minimum(a, b), c)).astype(int)
        x1, y1 = np.ceil(np.maximum(np.maximum(a, b), c)).astype(int)
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W - 1), min(y1, H - 1)
        if x1 < x0 or y1 < y0:
            continue
        xs, ys = np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1 + 1))
        den = (b[1] - c[1]) * (a[0] - c[0]) + (c[0] - b[0]) * (a[1] - c[1])
        if abs(den) < 1e-12:
            continue
        l0 = ((b[1] - c[1]) * (xs - c[0]) + (c[0] - b[0]) * (ys - c[1])) / den
        l1 = ((c[1] - a[1]) * (xs - c[0]) + (a[0] - c[0]) * (ys - c[1])) / den
        l2 = 1 - l0 - l1
        inside = (l0 >= -1e-6) & (l1 >= -1e-6) & (l2 >= -1e-6)
        tri[ys[inside], xs[inside]] = t
        bary[ys[inside], xs[inside]] = np.stack([l0[inside], l1[inside], l2[inside]], 1)
    return TexelMap(tri, bary)


def sample_view(clone: Clone, tmap: TexelMap, camera: Camera, P, R, t, frame_rgb: np.ndarray,
                parts=None) -> tuple[np.ndarray, np.ndarray]:
    """Colours of the texels seen in one frame.

    Args:
        P, R, t: the fitted state (P (p,), model → world rotation (3, 3) and translation (3,)).
        frame_rgb: (H, W, 3) uint8 RGB frame of `camera`.
        parts: optional part indices whose texels may be sampled (default all).
    Returns:
        texture (Ht, Wt, 3) float32 (0 where unseen), seen (Ht, Wt) bool.
    """
    Xw = clone.vertices(P) @ np.asarray(R).T + np.asarray(t)
    ras = rasterize(camera, Xw, clone.faces)
    ys, xs = np.nonzero(tmap.covered)
    tri = tmap.tri[ys, xs]
    f = clone.faces[tri]
    if parts is not None:
        ok = np.isin(clone.part[f[:, 0]], list(parts))
        ys, xs, tri, f = ys[ok], xs[ok], tri[ok], f[ok]
    bary = tmap.bary[ys, xs].astype(np.float64)
    X = np.einsum("nk,nkc->nc", bary, Xw[f])
    Xc = camera.to_camera(X)
    uv = camera.project(X)
    H, W = ras.tri_id.shape
    px = np.rint(uv).astype(np.int64, copy=False) if np.all(np.isfinite(uv)) else \
        np.rint(np.nan_to_num(uv, nan=-1.0)).astype(np.int64)
    inside = (Xc[:, 2] > 0) & (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H)
    depth = np.full(len(X), np.inf)
    depth[inside] = ras.depth[px[inside, 1], px[inside, 0]]
    geo = face_geometry(Xw, clone.faces)
    n = geo.normals[tri]
    ray = camera.center - X
    cos = np.einsum("ij,ij->i", n, ray) / np.maximum(np.linalg.norm(n, axis=1) * np.linalg.norm(ray, axis=1), 1e-12)
    seen = inside & (np.abs(depth - Xc[:, 2]) < DEPTH_TOL_MM) & (cos >= MIN_COS)
    Ht, Wt = tmap.tri.shape
    tex = np.zeros((Ht, Wt, 3), np.float32)
    mask = np.zeros((Ht, Wt), bool)
    if seen.any():
        xy = np.clip(uv[seen], 0.0, np.array([W, H]) - 1.0 - 1e-6)         # every neighbour inside
        tex[ys[seen], xs[seen]] = bilinear(frame_rgb.astype(np.float32), xy)[0]
        mask[ys[seen], xs[seen]] = True
    return tex, mask


def mirror_texels(clone: Clone, tmap: TexelMap) -> tuple[np.ndarray, np.ndarray]:
    """For every covered texel, the texel of its left/right mirror surface point (x → −x on the
    neutral mesh, nearest surface point's UV): (ys, xs) index arrays, −1 where none."""
    from scipy.spatial import cKDTree  # scipy's subpackages: slow to import, only here

    H, W = tmap.tri.shape
    ys, xs = np.nonzero(tmap.covered)
    f = clone.faces[tmap.tri[ys, xs]]
    b = tmap.bary[ys, xs].astype(np.float64)
    X = np.einsum("nk,nkc->nc", b, clone.R0[f])
    tree = cKDTree(X)
    d, j = tree.query(X * np.array([-1.0, 1.0, 1.0]))
    my = np.full((H, W), -1, np.int64)
    mx = np.full((H, W), -1, np.int64)
    ok = d < MIRROR_TOL_MM
    my[ys[ok], xs[ok]] = ys[j[ok]]
    mx[ys[ok], xs[ok]] = xs[j[ok]]
    return my, mx


def fill_texture(tmap: TexelMap, samples, mirror=None) -> tuple[np.ndarray, dict]:
    """One texture from samples in order of preference.

    Args:
        samples: [(texture, seen)] from `sample_view`, the key frame first.
        mirror: optional `mirror_texels` result.
    Returns:
        (H, W, 3) uint8 texture, and the fraction of covered texels taken from each source
        ("frame_0", "frame_1", …, "mirror", "inpainted").
    """
    cov = tmap.covered
    tex = np.zeros(cov.shape + (3,), np.float32)
    have = np.zeros(cov.shape, bool)
    n_cov = max(int(cov.sum()), 1)
    report = {}
    for k, (t, seen) in enumerate(samples):
        new = seen & ~have & cov
        tex[new] = t[new]
        have |= new
        report[f"frame_{k}"] = round(float(new.sum()) / n_cov, 4)
    if mirror is not None:
        my, mx = mirror
        cand = cov & ~have & (my >= 0)
        ys, xs = np.nonzero(cand)
        src_ok = have[my[ys, xs], mx[ys, xs]]
        ys, xs = ys[src_ok], xs[src_ok]
        tex[ys, xs] = tex[my[ys, xs], mx[ys, xs]]
        have[ys, xs] = True
        report["mirror"] = round(len(ys) / n_cov, 4)
    holes = cov & ~have
    report["inpainted"] = round(float(holes.sum()) / n_cov, 4)
    img = np.clip(tex + 0.5, 0, 255).astype(np.uint8)
    if holes.any() and have.any():
        img = cv2.inpaint(img, holes.astype(np.uint8), 5, cv2.INPAINT_TELEA)
    elif not have.any():
        img[:] = 128
    # outside every triangle: the nearest covered texel (no bleeding of black into mipmaps)
    if (~cov).any() and cov.any():
        _, idx = cv2.distanceTransformWithLabels((~cov).astype(np.uint8), cv2.DIST_L2, 5,
                                                 labelType=cv2.DIST_LABEL_PIXEL)
        ys, xs = np.nonzero(cov)
        lut = np.zeros((idx.max() + 1, 3), np.uint8)
        lut[idx[ys, xs]] = img[ys, xs]
        out = lut[idx]
        out[cov] = img[cov]
        img = out
    return img, report
