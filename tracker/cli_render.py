"""`fapclone bench render`: cost of one solver iteration of the fitting loop, and its Jacobian check.

One iteration = for every view: visibility pass on the sample grid, edge mask, sample
precomputation, residuals + analytic Jacobian, gain/bias, IRLS weights and the 12×12 normal
equations. The scene: the default clone, front + profile (75°) views framing the face, OpenCV lens
distortion; observed images are the clone's own texture rendered at a nearby posture and blurred.
"""
from __future__ import annotations

import time

import numpy as np

from render.errors import FapcloneError
from .cliutil import print_json


def register(commands, bench) -> None:
    q = bench.add_parser("render", help="one solver iteration: visibility + residual + Jacobian, 2 views")
    q.add_argument("--speaker", default="default", help="speaker name or clone .npz (default: default)")
    q.add_argument("--width", type=int, default=320)
    q.add_argument("--height", type=int, default=240)
    q.add_argument("--stride", type=int, default=2,
                   help="sample grid step, pixels (default 2, the tracker's finest level)")
    q.add_argument("--channels", type=int, default=1, choices=(1, 3), help="1 grey (default) or 3 RGB")
    q.add_argument("--iterations", type=int, default=40, help="timed iterations (default 40)")
    q.add_argument("--threads", type=int, default=1,
                   help="torch threads (default 1, as the tracker; 0: torch's choice)")
    q.add_argument("--json", action="store_true", help="print JSON only")
    q.set_defaults(func=cmd_bench_render)


def bench_rig(clone, width: int, height: int, profile_deg: float = 75.0):
    """Front + profile cameras framing the face, and the head pose facing the front camera.

    Returns: cameras [front, profile], R_h (3, 3), t_h (3,).
    """
    from render.camera import Camera, look_at

    lo, hi = clone.R0.min(0), clone.R0.max(0)
    centre = (lo + hi) / 2
    distance = 500.0
    f = 0.9 * min(width / (hi[0] - lo[0]), height / (hi[1] - lo[1])) * distance
    Rh = np.diag([1.0, -1.0, -1.0])            # model +y up, +z forward → camera 0 y down, facing it
    target = np.array([0.0, 0.0, distance])
    th = target - Rh @ centre
    a = np.radians(profile_deg)
    eye = target + distance * np.array([np.sin(a), 0.0, -np.cos(a)])
    R1, t1 = look_at(eye, target, up=(0.0, 1.0, 0.0))
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    dist = np.array([-0.05, 0.02, 0.0005, -0.0004, 0.0])
    cams = [Camera(K, dist, np.eye(3), np.zeros(3), (width, height), name="front"),
            Camera(K, dist, R1, t1, (width, height), name="profile")]
    return cams, Rh, th


class Iteration:
    """The per-view work of one solver iteration, set up once for a clone and its images."""

    def __init__(self, clone, cameras, images, stride: int = 1, channels: int = 1, dtype=None,
                 texture_scale: float = 1.0):
        import torch

        from render.camera import sample_grid
        from render.shading import image_tensor, key_textures

        self.clone, self.cameras, self.stride = clone, cameras, stride
        self.grids = [sample_grid(c, stride) for c in cameras]
        self.images = [image_tensor(im, channels) for im in images]
        self.textures = key_textures(clone, channels, texture_scale)
        self.dtype = dtype or torch.float32
        self.gain_bias = [(None, None)] * len(cameras)   # per view, carried to the next iteration

    def samples(self, P, Rh, th):
        """Visibility pass of every view at the estimate → list of Samples."""
        from render.raster import edge_mask, rasterize, visible_samples
        from render.shading import surface_samples

        Xw = self.clone.vertices(P) @ Rh.T + th
        out = []
        for grid in self.grids:
            ras = rasterize(grid, Xw, self.clone.faces)
            tri, bary, pix = visible_samples(ras, edge_mask(ras))
            out.append(surface_samples(self.clone, tri, bary, self.textures, pix, dtype=self.dtype))
        return out

    def __call__(self, P, Rh, th):
        """One iteration: samples, residuals, Jacobians, gain/bias, IRLS weights, normal equations."""
        from render.shading import normal_equations, residual_jacobian, robust_weights, solve_gain_bias

        H = np.zeros((12, 12))
        g = np.zeros(12)
        n = 0
        for v, (cam, img, S) in enumerate(zip(self.cameras, self.images, self.samples(P, Rh, th))):
            gain, bias = self.gain_bias[v]
            o = residual_jacobian(cam, img, S, self.clone, P, Rh, th, gain, bias, jacobian=True)
            w = robust_weights(o["r"], o["valid"])
            self.gain_bias[v] = solve_gain_bias(o["observed"], o["model"], w)
            Hv, gv = normal_equations(o["r"], o["J"], w)
            H += Hv.numpy()
            g += gv.numpy()
            n += len(S)
        return H, g, n


def observed_images(clone, cameras, P, Rh, th, channels: int = 3):
    """Images of the clone's blended texture at P from each camera (numpy reference, blurred)."""
    import cv2
    import torch

    from render.raster import rasterize
    from render.shading import bilinear

    Xw = clone.vertices(P) @ Rh.T + th
    tex = clone.blended_texture(P).astype(np.float32) / 255.0
    out = []
    for cam in cameras:
        ras = rasterize(cam, Xw, clone.faces)
        img = np.full((cam.height, cam.width, 3), 0.2, np.float32)
        m = ras.tri_id >= 0
        uv = np.einsum("nk,nkc->nc", ras.bary[m].astype(np.float64), clone.uv[clone.faces[ras.tri_id[m]]])
        Ht, Wt = tex.shape[:2]
        xy = np.stack([uv[:, 0] * Wt - 0.5, uv[:, 1] * Ht - 0.5], 1).clip(0, [Wt - 1, Ht - 1])
        img[m] = bilinear(torch.from_numpy(tex), torch.from_numpy(xy.astype(np.float32)))[0].numpy()
        out.append(cv2.GaussianBlur(img, (0, 0), 1.0))
    return out


def jacobian_check(it: Iteration, P, Rh, th) -> float:
    """Max over the 12 unknowns of ‖J − J_fd‖ / ‖J_fd‖ (central differences, float64), both views."""
    import torch

    from render.camera import so3_exp
    from render.shading import residual_jacobian

    S64 = [s.to(torch.float64) for s in it.samples(P, Rh, th)]
    imgs = [im.double() for im in it.images]
    eps = np.r_[[1e-5] * 6, [1e-7] * 3, [1e-5] * 3]

    def stacked(x, jac=False):
        Pp, R, t = P + x[:6], so3_exp(x[6:9]) @ Rh, th + x[9:]
        outs = [residual_jacobian(c, im, s, it.clone, Pp, R, t, jacobian=jac)
                for c, im, s in zip(it.cameras, imgs, S64)]
        r = torch.cat([o["r"].reshape(-1) for o in outs]).numpy()
        return (r, torch.cat([o["J"].reshape(-1, 12) for o in outs]).numpy()) if jac else r

    _, J = stacked(np.zeros(12), jac=True)
    worst = 0.0
    for j in range(12):
        e = np.zeros(12)
        e[j] = eps[j]
        fd = (stacked(e) - stacked(-e)) / (2 * eps[j])
        worst = max(worst, float(np.linalg.norm(J[:, j] - fd) / max(np.linalg.norm(fd), 1e-300)))
    return worst


def cmd_bench_render(args) -> int:
    import torch

    from .speakers import get_clone

    if args.width < 16 or args.height < 16:
        raise FapcloneError(f"--width/--height must be >= 16, got {args.width}x{args.height}")
    if args.iterations < 1 or args.stride < 1:
        raise FapcloneError("--iterations and --stride must be >= 1")
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    clone = get_clone(args.speaker)
    cams, Rh, th = bench_rig(clone, args.width, args.height)
    P = np.zeros(clone.n_params)
    P[: min(2, clone.n_params)] = 0.5
    images = observed_images(clone, cams, P + 0.2, Rh, th)
    from render.shading import texel_footprint
    # textures at the views' mipmap level (about a texel per pixel), as the tracker samples them
    scale = 1.0 / max(1.0, texel_footprint(clone, cams[0], clone.vertices(P) @ Rh.T + th))
    it = Iteration(clone, cams, images, args.stride, args.channels, texture_scale=scale)
    _, _, n = it(P, Rh, th)                                   # warm-up
    times = []
    for _ in range(args.iterations):
        t0 = time.perf_counter()
        it(P, Rh, th)
        times.append(time.perf_counter() - t0)
    rel = jacobian_check(it, P, Rh, th)
    result = {
        "views": len(cams), "width": args.width, "height": args.height, "samples": n,
        "stride": args.stride, "channels": args.channels,
        "ms_per_iteration_median": round(1e3 * float(np.median(times)), 3),
        "ms_per_iteration_p90": round(1e3 * float(np.percentile(times, 90)), 3),
        "jacobian_max_rel_err": rel, "vertices": clone.n_vertices, "triangles": len(clone.faces),
        "torch_threads": torch.get_num_threads(), "texture_size": list(it.textures.shape[:2]),
    }
    print_json(result)
    return 0
