"""Shading on visible samples, residuals and their analytic Jacobian (torch).

Deferred rendering: a visibility pass (`render.raster`) gives, per view, the visible surface samples
(triangle, barycentrics) at the current estimate; everything here is a smooth function of the 12
unknowns on that fixed sample set:

    X_s   = R_h · Σ_k b_k (R0 + M·P)[f_k] + t_h              model → world (head pose)
    r_s   = I_v(π_v(X_s)) − (g_v · T(uv_s; P) + b_v)          residual, (N, C)
    T(uv; P) = Σ_k w_k(P) T_k(uv)                             blended texture (clone's blend law)

I_v is bilinearly sampled (any pyramid level: pass the level's camera, `render.camera.scaled_camera`),
the key-texture colours T_k(uv_s) are sampled once per visibility pass (`surface_samples`).
g_v, b_v (per channel) are solved in closed form (`solve_gain_bias`) and held fixed in the Jacobian.

Unknowns, in this order (12 for p = 6): x = [P (p), δω (3), δt (3)], with the head pose updated as
R_h ← exp([δω]×)·R_h, t_h ← t_h + δt (left-multiplied increment in the world frame), so that
dX/dδω = −[R_h·X_m]× and dX/dδt = I.

Channels: C = 1 (grey, ITU-R BT.601 luma, the default: 3× cheaper than colour and the tracker's
choice) or C = 3 (RGB); images and textures are float in [0, 1].
The image gradient is the exact derivative of the bilinear interpolant (the Jacobian is that of the
function being minimised; it agrees with autograd to rounding). Blur the pyramid levels for a smooth
basin of convergence.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numba
import numpy as np
import torch

from .camera import Camera, project_vjp
from .clone import Clone, unit_rows
from .errors import FapcloneError

LUMA = (0.299, 0.587, 0.114)


class ShadingError(FapcloneError):
    """Invalid input to the shading / residual code."""


# ------------------------------------------------------------------- images
def to_grey(img):
    """(…, H, W, 3) uint8 or float RGB → (…, H, W, 1) float32 luma in [0, 1] (numpy in, numpy out)."""
    img = np.asarray(img)
    scale = 1 / 255.0 if img.dtype == np.uint8 else 1.0
    g = (img[..., 0] * LUMA[0] + img[..., 1] * LUMA[1] + img[..., 2] * LUMA[2]) * scale
    return g.astype(np.float32)[..., None]


def image_tensor(img, channels: int = 1) -> torch.Tensor:
    """An observed image as the (H, W, C) float32 tensor the residual samples.

    Args:
        img: (H, W), (H, W, 1) or (H, W, 3) array, uint8 (0..255) or float (0..1).
        channels: 1 (grey) or 3 (RGB).
    """
    a = np.asarray(img)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[2] not in (1, 3):
        raise ShadingError(f"image must be (H, W), (H, W, 1) or (H, W, 3), got {a.shape}")
    if channels == 1 and a.shape[2] == 3:
        return torch.from_numpy(to_grey(a))
    if channels != a.shape[2]:
        raise ShadingError(f"cannot make a {channels}-channel image from {a.shape[2]} channels")
    a = a.astype(np.float32) / 255.0 if a.dtype == np.uint8 else a.astype(np.float32)
    return torch.from_numpy(np.ascontiguousarray(a))


def key_textures(clone: Clone, channels: int = 1, scale: float = 1.0) -> torch.Tensor:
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
    return torch.from_numpy(np.ascontiguousarray(np.stack(out, 2)))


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


def bilinear(img: torch.Tensor, xy: torch.Tensor, grad: bool = False):
    """Bilinear samples of an image at pixel positions (pixel centres at integers).

    Args:
        img: (H, W, C) tensor.
        xy: (N, 2) positions (x, y), any float dtype (the result has img's dtype unless xy is wider).
        grad: also return the exact derivative of the interpolant.
    Returns:
        val (N, C); inside (N,) bool (all four neighbours in the image); with grad, d (N, C, 2)
        = (d/dx, d/dy). Samples outside have val = 0 (and d = 0).

    A compiled loop on CPU tensors; the torch version (differentiable) when a gradient is tracked
    or the tensors live on another device.
    """
    if img.requires_grad or xy.requires_grad or img.device.type != "cpu" or xy.device.type != "cpu":
        return _bilinear_torch(img, xy, grad)
    dt = torch.float64 if xy.dtype == torch.float64 else img.dtype
    a = img.detach().to(dt).contiguous().numpy()
    q = xy.detach().to(dt).contiguous().numpy()
    val = np.empty((q.shape[0], a.shape[2]), a.dtype)
    inside = np.empty(q.shape[0], np.bool_)
    d = np.empty((q.shape[0], a.shape[2], 2) if grad else (0, a.shape[2], 2), a.dtype)
    _bilinear_kernel(a, q, val, inside, d, grad)
    out = (torch.from_numpy(val), torch.from_numpy(inside))
    return out + (torch.from_numpy(d),) if grad else out


@numba.njit(cache=True, nogil=True)
def _bilinear_kernel(img, xy, val, inside, d, grad):  # pragma: no cover - compiled
    H, W, C = img.shape
    for n in range(xy.shape[0]):
        x, y = xy[n, 0], xy[n, 1]
        ok = x >= 0 and y >= 0 and x <= W - 1 and y <= H - 1
        inside[n] = ok
        if not ok:
            for c in range(C):
                val[n, c] = 0.0
                if grad:
                    d[n, c, 0] = 0.0
                    d[n, c, 1] = 0.0
            continue
        x0, y0 = min(int(np.floor(x)), W - 2), min(int(np.floor(y)), H - 2)
        fx, fy = x - x0, y - y0
        for c in range(C):
            a, b = img[y0, x0, c], img[y0, x0 + 1, c]
            cc, dd = img[y0 + 1, x0, c], img[y0 + 1, x0 + 1, c]
            top = a + fx * (b - a)
            bot = cc + fx * (dd - cc)
            val[n, c] = top + fy * (bot - top)
            if grad:
                d[n, c, 0] = (b - a) + fy * ((dd - cc) - (b - a))
                d[n, c, 1] = bot - top


def _bilinear_torch(img: torch.Tensor, xy: torch.Tensor, grad: bool = False):
    """`bilinear` in torch ops (differentiable, any device): the reference of the compiled one."""
    H, W, C = img.shape
    x, y = xy[:, 0], xy[:, 1]
    inside = (x >= 0) & (y >= 0) & (x <= W - 1) & (y <= H - 1)
    x = torch.where(inside, x, torch.zeros_like(x))
    y = torch.where(inside, y, torch.zeros_like(y))
    x0 = torch.clamp(x.floor(), max=W - 2).long()
    y0 = torch.clamp(y.floor(), max=H - 2).long()
    fx = (x - x0).to(img.dtype if xy.dtype != torch.float64 else torch.float64)[:, None]
    fy = (y - y0).to(fx.dtype)[:, None]
    flat = img.reshape(-1, C).to(fx.dtype)
    i00 = y0 * W + x0
    a, b = flat[i00], flat[i00 + 1]
    c, d = flat[i00 + W], flat[i00 + W + 1]
    top = a + fx * (b - a)
    bot = c + fx * (d - c)
    m = inside[:, None].to(fx.dtype)
    val = (top + fy * (bot - top)) * m
    if not grad:
        return val, inside
    gx = (b - a) + fy * ((d - c) - (b - a))
    gy = bot - top
    return val, inside, torch.stack([gx, gy], -1) * m[..., None]


# ------------------------------------------------------------------ samples
@dataclass
class Samples:
    """The visible surface samples of one view, fixed for one visibility pass.

    Attributes:
        tri: (N,) int64 triangle index; bary: (N, 3) barycentrics (float64 tensors).
        X0: (N, 3) neutral model position Σ_k b_k R0[f_k]; M: (N, 3, p) its basis, X_m = X0 + M·P.
        tex: (N, K, C) key-texture colours T_k(uv_s).
        pix: (N, 2) int pixel where the visibility pass saw the sample (diagnostics).
    """

    tri: torch.Tensor
    bary: torch.Tensor
    X0: torch.Tensor
    M: torch.Tensor
    tex: torch.Tensor
    pix: torch.Tensor

    def __len__(self) -> int:
        return int(self.tri.shape[0])

    def to(self, dtype: torch.dtype) -> "Samples":
        """The same samples with float tensors in `dtype` (float32 for speed, float64 for checks)."""
        return Samples(self.tri, self.bary.to(dtype), self.X0.to(dtype), self.M.to(dtype),
                       self.tex.to(dtype), self.pix)


@functools.lru_cache(maxsize=4)
def _face_table(clone: Clone):
    """(T, 3, 3 + 3p + 2) per triangle corner: R0 | M rows | uv (one gather per sample), in
    float64 and float32."""
    f = clone.faces.astype(np.int64)
    V, p = clone.n_vertices, clone.n_params
    per_vertex = np.concatenate([clone.R0, clone.M.reshape(V, 3 * p), clone.uv], 1)
    t64 = torch.from_numpy(np.ascontiguousarray(per_vertex[f]))
    return {torch.float64: t64, torch.float32: t64.float()}


def surface_samples(clone: Clone, tri, bary, textures: torch.Tensor, pix=None,
                    dtype: torch.dtype = torch.float32) -> Samples:
    """Precompute what the residual needs of each visible sample.

    Args:
        clone: the clone (R0, M, faces, uv).
        tri: (N,) triangle indices; bary: (N, 3) barycentrics (numpy or torch).
        textures: (Ht, Wt, K, C) key textures (`key_textures`).
        pix: optional (N, 2) pixels (kept for diagnostics).
        dtype: float dtype of the result.
    """
    tri = torch.as_tensor(np.asarray(tri), dtype=torch.int64)
    b = torch.as_tensor(np.asarray(bary), dtype=torch.float64)
    if tri.ndim != 1 or b.shape != (tri.shape[0], 3):
        raise ShadingError(f"samples need tri (N,) and bary (N, 3), got {tuple(tri.shape)} {tuple(b.shape)}")
    table = _face_table(clone)[torch.float64 if dtype == torch.float64 else torch.float32]
    if len(tri) and (tri.min() < 0 or tri.max() >= len(table)):
        raise ShadingError(f"sample triangles outside 0..{len(table) - 1}")
    p = clone.n_params
    corners = table.index_select(0, tri)                              # (N, 3, 3 + 3p + 2)
    bt = b.to(table.dtype)
    row = bt[:, 0:1] * corners[:, 0] + bt[:, 1:2] * corners[:, 1] + bt[:, 2:3] * corners[:, 2]
    X0, M, uv = row[:, :3], row[:, 3:3 + 3 * p].reshape(-1, 3, p), row[:, 3 + 3 * p:]
    Ht, Wt, K, C = textures.shape
    xy = torch.stack([(uv[:, 0] * Wt - 0.5).clamp(0, Wt - 1), (uv[:, 1] * Ht - 0.5).clamp(0, Ht - 1)], 1)
    tex = bilinear(textures.reshape(Ht, Wt, K * C), xy.to(textures.dtype))[0].reshape(-1, K, C)
    pix = torch.zeros((len(tri), 2), dtype=torch.int64) if pix is None else torch.as_tensor(np.asarray(pix))
    return Samples(tri, b.to(dtype), X0.to(dtype), M.to(dtype), tex.to(dtype), pix)


def surface_normals(normals: np.ndarray, faces: np.ndarray, tri, bary) -> np.ndarray:
    """(N, 3) unit normals of samples: barycentric interpolation of vertex normals (V, 3)
    (`render.clone.vertex_normals`), faces (T, 3), tri (N,), bary (N, 3) (numpy)."""
    return unit_rows(np.einsum("nk,nkc->nc", bary, normals[faces[tri]]))


# ------------------------------------------------------------- blend weights
def blend_weights_jacobian(clone: Clone, P: torch.Tensor):
    """The clone's texture weights w(P) = softmax(−‖P − P_k‖/σ) and their derivative.

    Args:
        P: (p,) tensor.
    Returns:
        w: (K,) weights; dw: (K, p) d w / d P.
    """
    keys = torch.as_tensor(clone.key_postures, dtype=P.dtype)
    diff = P[None, :] - keys                                          # (K, p)
    d = torch.sqrt((diff * diff).sum(-1) + 1e-12)
    w = torch.softmax(-d / clone.blend_sigma, dim=0)
    dz = -diff / (clone.blend_sigma * d[:, None])                     # d z_k / d P
    dw = w[:, None] * (dz - (w[:, None] * dz).sum(0, keepdim=True))
    return w, dw


# ------------------------------------------------------- residual, Jacobian
def check_view(camera: Camera, image: torch.Tensor, samples: Samples) -> None:
    """ShadingError when the image does not match the camera or the samples' channels."""
    if image.ndim != 3:
        raise ShadingError(f"image tensor must be (H, W, C), got {tuple(image.shape)}")
    H, W, C = image.shape
    if (W, H) != tuple(camera.size):
        raise ShadingError(f"image size {W}x{H} does not match camera {camera.name!r} size "
                           f"{camera.size[0]}x{camera.size[1]} (pass the pyramid level's camera)")
    if samples.tex.shape[-1] != C:
        raise ShadingError(f"image has {C} channels, samples' textures {samples.tex.shape[-1]}")


def _as(x, dtype) -> torch.Tensor:
    return x.to(dtype) if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x), dtype=dtype)


def observe(camera: Camera, image: torch.Tensor, A: torch.Tensor, th: torch.Tensor, jacobian: bool = True):
    """The image side of a view's residual: the observed image at the projections of posed samples.

    Args:
        camera: the view's camera at the image's pyramid level; image: (H, W, C).
        A: (N, 3) head-rotated model points R_h·X_m; th: (3,) head translation (X_world = A + th).
        jacobian: also return the gradient.
    Returns:
        obs (N, C) bilinear samples; valid (N,) bool (in front of the camera, inside the image);
        uv (N, 2) pixels; grad (N, C, 3) d obs / d X_world with jacobian, else None.
    """
    Rc = torch.as_tensor(camera.R, dtype=A.dtype, device=A.device)
    tc = torch.as_tensor(camera.t, dtype=A.dtype, device=A.device)
    Xc = (A + th) @ Rc.T + tc
    valid = Xc[:, 2] > 1.0
    Xc = torch.where(valid[:, None], Xc, torch.ones_like(Xc))
    uv, vjp = project_vjp(camera, Xc)
    if not jacobian:
        obs, inside = bilinear(image, uv)
        return obs, valid & inside, uv, None
    obs, inside, dI = bilinear(image, uv, grad=True)                  # dI (N, C, 2)
    grad = (vjp(dI.transpose(0, 1)) @ Rc).transpose(0, 1)             # chain rule to the world frame
    return obs, valid & inside, uv, grad


def pose_jacobian(grad: torch.Tensor, A: torch.Tensor, rotation: torch.Tensor, M: torch.Tensor,
                  model_jacobian: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Jacobian of residuals r = obs − model w.r.t. x = [P, δω, δt] (any number of views).

    J = grad·(R_h·M | −[R_h X_m]× | I) − [d model/dP, 0, 0], 0 on invalid rows.

    Args:
        grad: (N, C, 3) d obs / d X_world (`observe`); A: (N, 3) R_h·X_m; rotation: (3, 3) R_h;
        M: (N, 3, p) the samples' basis; model_jacobian: (N, C, p) d model / d P (shading fixed);
        valid: (N,) bool.
    Returns:
        J (N, C, p + 6).
    """
    dP = torch.einsum("ncj,njp->ncp", grad @ rotation, M) - model_jacobian
    dw = torch.cross(A[:, None, :].expand_as(grad), grad, dim=-1)    # (R_h X_m) × ∇
    return torch.cat([dP, dw, grad], -1) * valid[:, None, None].to(grad.dtype)


def residual_jacobian(camera: Camera, image: torch.Tensor, samples: Samples, clone: Clone, P,
                      rotation, translation, gain=None, bias=None, jacobian: bool = True):
    """Residuals of one view and their Jacobian w.r.t. x = [P, δω, δt].

    Args:
        camera: the view's camera at the image's pyramid level.
        image: (H, W, C) observed image (`image_tensor`), float.
        samples: the view's visible samples (`surface_samples`); their dtype sets the compute dtype.
        clone: the clone (blend law).
        P: (p,) parameters; rotation: (3, 3) head rotation R_h (model → world); translation: (3,) t_h.
        gain, bias: (C,) per-view photometric correction (default 1, 0).
        jacobian: also return J.
    Returns:
        r: (N, C) residuals (0 where invalid); valid: (N,) bool (in front of the camera, inside the
        image); with jacobian, J: (N, C, n) with n = p + 6 (0 on invalid rows). Also `model`
        (N, C) = T(uv; P), the blended texture, for `solve_gain_bias`.
        Returned as a dict {"r", "valid", "model", "observed" (N, C), "uv" (N, 2) projected
        pixels, "J"?}.
    """
    check_view(camera, image, samples)
    dt = samples.X0.dtype
    p = samples.M.shape[-1]
    P = _as(P, dt).reshape(-1)
    if P.shape[0] != p:
        raise ShadingError(f"P must have {p} values, got {P.shape[0]}")
    Rh = _as(rotation, dt)
    th = _as(translation, dt).reshape(-1)
    if Rh.shape != (3, 3) or th.shape != (3,):
        raise ShadingError(f"head pose needs a (3, 3) rotation and a (3,) translation, got "
                           f"{tuple(Rh.shape)} {tuple(th.shape)}")
    C = image.shape[-1]
    g = torch.ones(C, dtype=dt) if gain is None else _as(gain, dt).reshape(C)
    b = torch.zeros(C, dtype=dt) if bias is None else _as(bias, dt).reshape(C)

    A = (samples.X0 + samples.M @ P) @ Rh.T                           # R_h X_m
    obs, valid, uv, grad = observe(camera, image, A, th, jacobian)
    w, dw = blend_weights_jacobian(clone, P)
    model = torch.einsum("nkc,k->nc", samples.tex, w)                 # (N, C)
    r = (obs - (g * model + b)) * valid[:, None].to(dt)
    out = {"r": r, "valid": valid, "model": model, "observed": obs, "uv": uv}
    if jacobian:
        dmodel = g[None, :, None] * torch.einsum("nkc,kp->ncp", samples.tex, dw)
        out["J"] = pose_jacobian(grad, A, Rh, samples.M, dmodel, valid)
    return out


def solve_gain_bias(observed: torch.Tensor, model: torch.Tensor, weights: torch.Tensor | None = None):
    """Per-channel gain and bias minimising Σ w (observed − (g·model + b))² (closed form).

    Args:
        observed, model: (N, C); weights: (N,) ≥ 0 (0 for invalid samples), default all 1.
    Returns:
        g (C,), b (C,) — (1, 0) where the model has no contrast.
    """
    w = torch.ones(observed.shape[0], dtype=observed.dtype) if weights is None else weights.to(observed.dtype)
    sw = w.sum().clamp(min=1e-12)
    mm = (w[:, None] * model).sum(0) / sw
    mo = (w[:, None] * observed).sum(0) / sw
    dm, do = model - mm, observed - mo
    var = (w[:, None] * dm * dm).sum(0)
    cov = (w[:, None] * dm * do).sum(0)
    ok = var > 1e-12 * sw
    g = torch.where(ok, cov / torch.where(ok, var, torch.ones_like(var)), torch.ones_like(var))
    return g, mo - g * mm


def robust_weights(r: torch.Tensor, valid: torch.Tensor, kind: str = "huber", scale=None):
    """IRLS weights of residuals r (N, C) (invalid rows get 0).

    kind "huber": w = min(1, k/|r|), k = 1.345 σ; "tukey": w = (1 − (r/c)²)² for |r| < c, c = 4.685 σ.
    σ = `scale`, or 1.4826 · the median absolute residual over the valid samples (robust, MAD).
    |r| is the norm over channels. Returns (N,) weights in [0, 1].
    """
    a = r.norm(dim=-1) if r.shape[-1] > 1 else r[:, 0].abs()
    if scale is None:
        av = a[valid]
        scale = 1.4826 * float(av.median()) if av.numel() else 1.0
    scale = max(float(scale), 1e-6)
    if kind == "huber":
        k = 1.345 * scale
        w = torch.clamp(k / a.clamp(min=1e-12), max=1.0)
    elif kind == "tukey":
        c = 4.685 * scale
        w = torch.clamp(1 - (a / c) ** 2, min=0) ** 2
    else:
        raise ShadingError(f"robust weights must be 'huber' or 'tukey', got {kind!r}")
    return w * valid.to(w.dtype)


def normal_equations(r: torch.Tensor, J: torch.Tensor, w: torch.Tensor):
    """Gauss-Newton system of Σ w ‖r‖²: H = Jᵀ W J (n, n), g = Jᵀ W r (n,), in float64.

    Args: r (N, C), J (N, C, n), w (N,).  The step is δx = −H⁻¹ g.
    """
    Jf = J.reshape(-1, J.shape[-1])
    wf = w[:, None].expand(r.shape).reshape(-1).to(J.dtype)
    Jw = Jf * wf[:, None]
    H = (Jw.T @ Jf).double()
    g = (Jw.T @ r.reshape(-1)).double()
    return H, g
