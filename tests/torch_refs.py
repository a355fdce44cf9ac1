"""The tests' differentiable references in torch (autograd checks of the analytic derivatives).

The library is numpy + numba only (torch is a test dependency): these are the torch forms the
derivative tests differentiate. The lens model is not written again: `distortion_terms` is plain
arithmetic and runs on tensors as it is.
"""
from __future__ import annotations

import torch

from render.camera import distortion_terms


def project_torch(cam, Xc: torch.Tensor) -> torch.Tensor:
    """(..., 2) pixels of (..., 3) camera-frame points (as `render.camera.project_jacobian`'s uv)."""
    iz = 1.0 / Xc[..., 2]
    x, y = Xc[..., 0] * iz, Xc[..., 1] * iz
    xd, yd, _, _ = distortion_terms(x, y, cam._coefficients[5:])
    fx, s, cx, fy, cy = cam._coefficients[:5]
    return torch.stack([fx * xd + s * yd + cx, fy * yd + cy], -1)


def bilinear_torch(img: torch.Tensor, xy: torch.Tensor, grad: bool = False):
    """`render.shading.bilinear` in torch ops (differentiable): the reference of the compiled one.

    img (H, W, C), xy (N, 2) → val (N, C), inside (N,) [, d (N, C, 2)]."""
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


def blend_weights_torch(clone, P: torch.Tensor) -> torch.Tensor:
    """The clone's texture weights softmax(−‖P − P_k‖/σ), (K,), differentiable in P (p,)."""
    keys = torch.as_tensor(clone.key_postures, dtype=P.dtype)
    d = torch.sqrt(((P[None, :] - keys) ** 2).sum(-1) + 1e-12)
    return torch.softmax(-d / clone.blend_sigma, dim=-1)
