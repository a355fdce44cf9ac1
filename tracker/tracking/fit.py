"""One frame of analysis-by-synthesis fitting: P (p) and the head pose from V calibrated views.

The algorithm (DESIGN.md, "Rendering and fitting"), per frame, coarse to fine over an image pyramid:

    for each level (coarsest first):
        visibility pass of every view at the estimate (render.raster, on the level's sample grid;
        silhouette/occlusion edges and grazing triangles dropped) → fixed surface samples
        repeat (Levenberg–Marquardt on x = [P (p), δω (3), δt (3)]):
            r_s = I_v(π_v(X_s)) − (s_v(n_s)·T(uv_s; P) + b_v)     residual + analytic Jacobian
            s_v, b_v: per-view shading field and bias, closed-form weighted least squares
            IRLS (Huber) weights, Gauss-Newton normal equations
            + prior on P (Gaussian, clone's param_std, soft barrier outside param_ranges)
            + temporal term towards the constant-velocity prediction
            step δx = −(H + λ·diag H)⁻¹ g, R ← exp([δω]×)·R, t ← t + δt

Shading model: the recordings are lit (ambient + Lambert, `render.gl`), so an observed pixel is the
texture times a smooth function of the surface normal. Each view fits s_v(n) = a·φ(n) with φ the
monomials of the world normal up to `shading_order` (0: a plain gain, 1: 1 + linear, 2: + quadratic)
and a bias b_v. The shading of a sample is held fixed in the Jacobian (like the gain of
render.shading), and the sample normals are refreshed with the visibility.

Images are grey (BT.601 luma) float32 in [0, 1]; a level's image is the frame area-resized by
2^−level and lightly blurred; the key textures are pre-filtered to the level's texel footprint so the
model is compared with the observation at the same scale (GL mipmapping does the same).

Torch runs single-threaded by default on CPU: on a loaded 2-core machine torch's intra-op threads
spin and make these small tensors ~30× slower.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from render.camera import Camera, sample_grid, scaled_camera, so3_exp, so3_log
from render.clone import Clone, face_geometry, vertex_normals
from render.errors import FapcloneError
from render.raster import edge_mask, grazing_mask, rasterize, visible_samples
from render.shading import (Samples, blend_weights_jacobian, key_textures, observe, pose_jacobian,
                            surface_normals, surface_samples, texel_footprint)


#: Smallest image side (pixels) of the top pyramid level.
MIN_TOP_PX = 50


class FitError(FapcloneError):
    """Invalid fitting input (cameras, images, options)."""


# ------------------------------------------------------------------ options
@dataclass(frozen=True)
class FitOptions:
    """Settings of the per-frame solver.

    Attributes:
        levels: pyramid levels (1 = full resolution only).
        iterations: LM iterations per level, coarsest first (len = levels; 0 skips a level in
            the per-frame fit, (re)initialisation still runs every level).
        stride: sample-grid step per level, pixels of that level (len = levels).
        blur: Gaussian blur sigma (pixels of each level) of the observed images.
        shading_order: per-view shading field in the normal, 0 (gain), 1 or 2.
        huber: Huber threshold in units of the robust (MAD) residual scale.
        prior_std: std of the Gaussian prior on P, in units of the clone's param_std.
        barrier_std: std of the soft barrier beyond param_ranges (param_std units).
        barrier_margin: barrier starts this fraction of the range outside it.
        temporal_std: stds of the temporal term (P in param_std, rotation in degrees,
            translation in mm) around the constant-velocity prediction.
        lm_lambda: initial Levenberg–Marquardt damping (relative to diag H).
        tol: convergence: max |δP| (param_std), |δω| (rad), |δt| (mm) under which a level stops.
        min_samples: fewer visible samples than this over all views = face lost.
        extra_iterations: up to this many more iterations per level while the last one lowered
            the cost by more than `extra_gain` per sample (in units of the residual scale²).
        dtype: torch dtype of the residual computation.
        device: torch device (the visibility pass stays on the CPU).
        threads: torch CPU threads (1 is fastest on a shared machine).
        exclude_parts: clone parts (render.clone.PARTS) whose surface never counts in the residual
            (it still occludes): the skull of a clone built from video is textured by assumption;
            real-video tracking also leaves out the eyes (blinks are not speech).
    """

    levels: int = 3
    iterations: tuple[int, ...] = (0, 2, 2)
    stride: tuple[int, ...] = (1, 2, 2)
    blur: float = 0.6
    shading_order: int = 2
    huber: float = 1.345
    prior_std: float = 1.0
    barrier_std: float = 0.05
    barrier_margin: float = 0.1
    temporal_std: tuple[float, float, float] = (1.0, 2.0, 4.0)
    lm_lambda: float = 1e-4
    tol: tuple[float, float, float] = (2e-3, 2e-5, 2e-3)
    min_samples: int = 100
    extra_iterations: int = 4
    extra_gain: float = 0.02
    dtype: torch.dtype = torch.float32
    device: str = "cpu"
    threads: int = 1
    exclude_parts: tuple[str, ...] = ("skull",)

    def __post_init__(self):
        L = int(self.levels)
        if L < 1 or L > 5:
            raise FitError(f"pyramid levels must be 1..5, got {self.levels}")
        its = tuple(int(i) for i in self.iterations)
        st = tuple(int(s) for s in self.stride)
        if len(its) != L or min(its) < 0 or its[-1] < 1:
            raise FitError(f"iterations needs {L} counts >= 0 (coarsest first, 0 skips a level; the "
                           f"finest >= 1), got {self.iterations}")
        if len(st) != L or min(st) < 1:
            raise FitError(f"stride needs {L} positive steps (coarsest first), got {self.stride}")
        if self.shading_order not in (0, 1, 2):
            raise FitError(f"shading_order must be 0, 1 or 2, got {self.shading_order}")
        from render.clone import PARTS
        bad = [p for p in self.exclude_parts if p not in PARTS]
        if bad:
            raise FitError(f"unknown clone parts {bad} (known: {', '.join(PARTS)})")
        object.__setattr__(self, "exclude_parts", tuple(self.exclude_parts))
        object.__setattr__(self, "iterations", its)
        object.__setattr__(self, "stride", st)


# -------------------------------------------------------------------- state
@dataclass
class State:
    """An estimate: P (p,), head rotation R (3, 3) and translation t (3,) model → world (mm)."""

    P: np.ndarray
    R: np.ndarray
    t: np.ndarray

    @classmethod
    def from_pose(cls, P, rotation, translation) -> "State":
        """From axis-angle rotation (3,) and translation (3,)."""
        return cls(np.asarray(P, np.float64).copy(), so3_exp(np.asarray(rotation, np.float64)),
                   np.asarray(translation, np.float64).copy())

    @property
    def rotation(self) -> np.ndarray:
        """(3,) axis-angle of R."""
        return so3_log(self.R)

    def copy(self) -> "State":
        return State(self.P.copy(), self.R.copy(), self.t.copy())

    def step(self, dx: np.ndarray) -> "State":
        """x ⊕ δx: P + δP, R ← exp([δω]×)·R, t + δt."""
        p = len(self.P)
        return State(self.P + dx[:p], so3_exp(dx[p:p + 3]) @ self.R, self.t + dx[p + 3:p + 6])

    def world_vertices(self, clone: Clone) -> np.ndarray:
        """(V, 3) posed vertices."""
        return clone.vertices(self.P) @ self.R.T + self.t


def predict(prev: State, prev2: State | None, damping: float = 1.0) -> State:
    """Constant-velocity prediction from the last two estimates (`damping` scales the velocity)."""
    if prev2 is None:
        return prev.copy()
    dw = so3_log(prev.R @ prev2.R.T) * damping
    return State(prev.P + damping * (prev.P - prev2.P), so3_exp(dw) @ prev.R,
                 prev.t + damping * (prev.t - prev2.t))


@dataclass
class FitResult:
    """Outcome of `Fitter.fit`.

    state: the estimate; residual: robust RMS residual (grey levels in [0, 1]) at the finest level;
    iterations: LM iterations run over all levels; samples: visible samples at the finest level;
    cost: final normalised cost; converged: the last level met the tolerance.
    """

    state: State
    residual: float
    iterations: int
    samples: int
    cost: float
    converged: bool
    contrast: float = 0.0
    shading: list = field(default_factory=list)


# ------------------------------------------------------------------- frames
def grey(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) BGR uint8 (as video readers give) or (H, W) grey → (H, W) float32 in [0, 1]."""
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[2] == 3:
        a = cv2.cvtColor(a, cv2.COLOR_BGR2GRAY)
    elif a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim != 2:
        raise FitError(f"image must be (H, W, 3) BGR or (H, W) grey, got {a.shape}")
    return a.astype(np.float32) * (1 / 255.0) if a.dtype == np.uint8 else a.astype(np.float32)


@dataclass
class Level:
    """The cameras of one pyramid level: per view the level camera and its sample grid."""

    scale: float
    cameras: list
    grids: list
    stride: int
    textures: torch.Tensor   # (Ht, Wt, K, 1) pre-filtered key textures


def shading_basis(n: torch.Tensor, order: int) -> torch.Tensor:
    """(N, B) monomials of unit normals n (N, 3): 1 | nx ny nz | nx² ny² nxny nxnz nynz."""
    cols = [torch.ones_like(n[:, 0])]
    if order >= 1:
        cols += [n[:, 0], n[:, 1], n[:, 2]]
    if order >= 2:
        cols += [n[:, 0] ** 2, n[:, 1] ** 2, n[:, 0] * n[:, 1], n[:, 0] * n[:, 2], n[:, 1] * n[:, 2]]
    return torch.stack(cols, 1)


class LevelSamples(list):
    """Per view (Samples, shading basis φ (N_v, B)) of one visibility pass, plus the views'
    model-side arrays concatenated for batched evaluation: X0 (N, 3), M (N, 3, p), tex (N, K)
    (grey), sizes (V,) the N_v."""

    def __init__(self, views):
        super().__init__(views)
        self.sizes = [len(S) for S, _ in views]
        full = [S for S, _ in views if len(S)]
        if full:
            self.X0 = torch.cat([S.X0 for S in full])
            self.M = torch.cat([S.M for S in full])
            self.tex = torch.cat([S.tex[:, :, 0] for S in full])


# ------------------------------------------------------------------- fitter
class Fitter:
    """The per-frame solver of one clone seen by calibrated cameras.

    Args:
        clone: the clone.
        cameras: V calibrated views (full-resolution cameras).
        options: FitOptions.
        reference: a typical state (sets the texture pre-filter); default: the clone facing camera 0.
    """

    def __init__(self, clone: Clone, cameras, options: FitOptions | None = None,
                 reference: State | None = None):
        self.clone = clone
        self.cameras = list(cameras)
        if not self.cameras:
            raise FitError("fitting needs at least one camera")
        self.opt = options or FitOptions()
        try:
            self.device = torch.device(self.opt.device)
        except (RuntimeError, TypeError):
            raise FitError(f"unknown torch device {self.opt.device!r}") from None
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise FitError("no CUDA device is available (use --device cpu)")
        if self.device.type == "cpu" and self.opt.threads:
            torch.set_num_threads(int(self.opt.threads))
        self.p = clone.n_params
        std = np.asarray(clone.info.get("param_std", np.ones(self.p)), np.float64).reshape(-1)
        self.param_std = std if std.shape == (self.p,) and np.all(std > 0) else np.ones(self.p)
        self.ranges = np.asarray(clone.param_ranges, np.float64)
        self.reference = reference or rough_state(clone, self.cameras)
        self._faces64 = clone.faces.astype(np.int64)
        from render.clone import PARTS
        excluded = np.isin(clone.part, [PARTS.index(p) for p in self.opt.exclude_parts])
        self._excluded = excluded[self._faces64].any(1)                 # (T,) triangles left out
        # pyramid depth: the options' levels, fewer when the top level would be under MIN_TOP_PX
        w = min(min(c.size) for c in self.cameras)
        self.n_levels = max(1, min(self.opt.levels, 1 + int(np.floor(np.log2(max(w / MIN_TOP_PX, 1.0))))))
        self._levels: dict[tuple[int, int], Level] = {}

    # -- pyramid
    def level(self, index: int, stride: int) -> Level:
        """Cameras and textures of pyramid level `index` (0 = full resolution) sampled every
        `stride` pixels."""
        key = (index, stride)
        if key not in self._levels:
            s = 0.5 ** index
            cams = [c if index == 0 else scaled_camera(c, s) for c in self.cameras]
            cams = [Camera(c.K, c.dist, c.R, c.t, c.size, flip=c.flip, name=c.name) for c in cams]
            grids = [sample_grid(c, stride) for c in cams]
            tpp = texel_footprint(self.clone, cams[0], self.reference.world_vertices(self.clone))
            self._levels[key] = Level(s, cams, grids, stride, key_textures(self.clone, 1, 1.0 / max(tpp, 1e-6)))
        return self._levels[key]

    def pyramid(self, images, levels: int | None = None) -> list[list[torch.Tensor]]:
        """Per level (0 = full), per view, the (H, W, 1) float32 image tensor.

        Args:
            images: V images ((H, W, 3) BGR uint8 or (H, W) grey float).
        """
        L = levels or self.n_levels
        if len(images) != len(self.cameras):
            raise FitError(f"{len(images)} images for {len(self.cameras)} cameras")
        out = [[] for _ in range(L)]
        for cam, img in zip(self.cameras, images):
            g = grey(img)
            if (g.shape[1], g.shape[0]) != tuple(cam.size):
                raise FitError(f"view {cam.name!r}: image {g.shape[1]}x{g.shape[0]}, calibrated for "
                               f"{cam.size[0]}x{cam.size[1]}")
            cur = g
            for lev in range(L):
                if lev > 0:
                    size = scaled_camera(cam, 0.5 ** lev).size
                    cur = cv2.resize(g, size, interpolation=cv2.INTER_AREA)
                b = cv2.GaussianBlur(cur, (0, 0), self.opt.blur) if self.opt.blur > 0 else cur
                out[lev].append(torch.from_numpy(np.ascontiguousarray(b)[..., None]).to(self.device))
        return out

    # -- visibility
    def samples(self, level: Level, state: State):
        """Per view (Samples, shading basis φ (N, B)) at the estimate (render.raster visibility on
        the level's sample grid, edges and grazing triangles dropped)."""
        Xw = state.world_vertices(self.clone)
        f = self._faces64
        geometry = face_geometry(Xw, f)                                  # world frame, all views
        nw = vertex_normals(Xw, f, geometry.normals)
        out = []
        for grid in level.grids:
            ras = rasterize(grid, Xw, f)
            tri, bary, pix = visible_samples(ras, edge_mask(ras), grazing_mask(grid, geometry) | self._excluded)
            S = surface_samples(self.clone, tri, bary, level.textures, pix, dtype=self.opt.dtype)
            if self.device.type != "cpu":
                S = Samples(S.tri, S.bary, *(x.to(self.device) for x in (S.X0, S.M, S.tex)), S.pix)
            n = torch.from_numpy(surface_normals(nw, f, tri, bary))
            out.append((S, shading_basis(n.to(self.device, self.opt.dtype), self.opt.shading_order)))
        return LevelSamples(out)

    # -- one evaluation
    def _tensors(self, state: State):
        dt, dev = self.opt.dtype, self.device
        return tuple(torch.as_tensor(a, dtype=dt, device=dev) for a in (state.P, state.R, state.t))

    def evaluate(self, level: Level, images, samples, state: State, scale=None, weights=None,
                 jacobian: bool = True, shading=None):
        """Residuals of every view at `state`, shading solved (or given: `shading`, per view the
        (B + 1,) coefficients, shading then bias), Huber IRLS weights, normal equations.

        r_s = obs_s − (s_v(n_s)·T_s + b_v); J_s = d obs_s/dx − s_v(n_s)·[dT_s/dP, 0, 0]
        (render.shading.observe and pose_jacobian, all views in one batch).
        Returns a dict: H (n, n), g (n,) (normalised by scale²; with jacobian), cost (Huber/scale²),
        scale, weights (per view (N,)), n (valid samples), rms (RMS residual), contrast (std of
        the observed samples), shading (per view coefficients).
        """
        dt = self.opt.dtype
        p = self.p
        if not isinstance(samples, LevelSamples):
            samples = LevelSamples(list(samples))
        rs, valids, coefs, obs_all, shades, grads = [], [], [], [], [], []
        if any(samples.sizes):
            w_b, dw_b = (x.to(self.device) for x in
                         blend_weights_jacobian(self.clone, torch.as_tensor(state.P, dtype=dt)))
            P, Rh, th = self._tensors(state)
            A_all = (samples.X0 + samples.M @ P) @ Rh.T                   # (N, 3) R_h X_m, all views
            T_all = samples.tex @ w_b
            sizes = [n for n in samples.sizes if n]
            A_v, T_v = torch.split(A_all, sizes), torch.split(T_all, sizes)
        i = 0
        for v, (cam, img, (S, phi)) in enumerate(zip(level.cameras, images, samples)):
            if len(S) == 0:
                coefs.append(None)
                continue
            T = T_v[i]
            obs, valid, _, grad = observe(cam, img, A_v[i], th, jacobian)
            obs = obs[:, 0]
            i += 1
            m = valid.to(dt)
            if shading is not None:
                coef = torch.as_tensor(np.asarray(shading[v]), dtype=dt, device=self.device)
            else:
                wv = m if weights is None or weights[v] is None else weights[v]
                A = torch.cat([T[:, None] * phi, torch.ones_like(T)[:, None]], 1)  # (N, B + 1)
                Aw = A * wv[:, None]
                G = (Aw.T @ A).double()
                G += 1e-9 * torch.eye(G.shape[0], dtype=G.dtype, device=G.device) * (G.diagonal().max() + 1e-12)
                coef = torch.linalg.solve(G, (Aw.T @ obs).double()).to(dt)
            shade = phi @ coef[:-1]
            rs.append((obs - shade * T - coef[-1]) * m)
            valids.append(valid)
            coefs.append(coef)
            obs_all.append(obs[valid])
            shades.append(shade)
            grads.append(grad)
        if not rs:
            return dict(H=np.zeros((p + 6, p + 6)), g=np.zeros(p + 6), cost=0.0, scale=scale or 1.0,
                        weights=[None] * len(samples), n=0, rms=float("inf"), contrast=0.0,
                        shading=coefs)
        r = torch.cat(rs)
        valid = torch.cat(valids)
        rv = r[valid]
        n_valid = int(rv.numel())
        if scale is None:
            scale = max(1.4826 * float(rv.abs().median()), 1e-3) if n_valid else 1.0
        k = self.opt.huber * scale
        a = r.abs()
        w = torch.clamp(k / a.clamp(min=1e-12), max=1.0) * valid.to(dt)
        rho = torch.where(a <= k, 0.5 * a * a, k * a - 0.5 * k * k) * valid.to(dt)
        cost = float(rho.sum()) / scale ** 2
        out = dict(cost=cost, scale=scale, n=n_valid,
                   rms=float(torch.sqrt((rv * rv).mean())) if n_valid else float("inf"),
                   contrast=float(torch.cat(obs_all).std()) if n_valid > 1 else 0.0,
                   shading=[None if c is None else c.cpu().numpy() for c in coefs])
        sizes = [len(x) for x in rs]
        ws = list(torch.split(w, sizes))
        out["weights"] = [ws.pop(0) if c is not None else None for c in coefs]
        if jacobian:
            dmodel = torch.cat(shades)[:, None] * (samples.tex @ dw_b)          # shading held fixed
            J = pose_jacobian(torch.cat(grads), A_all, Rh, samples.M, dmodel[:, None], valid)[:, 0]
            Jw = J * w[:, None]
            out["H"] = (Jw.T @ J).double().cpu().numpy() / scale ** 2
            out["g"] = (Jw.T @ r).double().cpu().numpy() / scale ** 2
        return out

    # -- priors
    def prior_terms(self, state: State, prediction: State | None):
        """Quadratic terms (H (n, n), g (n,), cost) of the P prior, the range barrier and the
        temporal term (Gauss-Newton form of ½·Σ(residual/std)²·2 = Σ(residual/std)²)."""
        p, opt = self.p, self.opt
        n = p + 6
        H = np.zeros((n, n))
        g = np.zeros(n)
        cost = 0.0

        def add(sl, r, std):
            nonlocal cost
            w = 1.0 / np.asarray(std, np.float64) ** 2
            idx = np.arange(n)[sl]
            H[idx, idx] += w
            g[idx] += w * r
            cost += float(0.5 * (w * r * r).sum())

        sp = self.param_std
        add(slice(0, p), state.P, opt.prior_std * sp)
        lo, hi = self.ranges[:, 0], self.ranges[:, 1]
        m = opt.barrier_margin * (hi - lo)
        over = np.maximum(state.P - (hi + m), 0) + np.minimum(state.P - (lo - m), 0)
        bstd = opt.barrier_std * sp
        wb = (over != 0) / bstd ** 2
        H[np.arange(p), np.arange(p)] += wb
        g[:p] += wb * over
        cost += float(0.5 * (wb * over * over).sum())
        if prediction is not None:
            ts_p, ts_r, ts_t = opt.temporal_std
            add(slice(0, p), state.P - prediction.P, ts_p * sp)
            add(slice(p, p + 3), so3_log(state.R @ prediction.R.T), np.radians(ts_r))
            add(slice(p + 3, p + 6), state.t - prediction.t, ts_t)
        return H, g, cost

    # -- the solver
    def fit(self, pyramid, init: State, prediction: State | None = None, levels=None,
            iterations=None, extra=None) -> FitResult:
        """Fit one frame.

        Args:
            pyramid: `Fitter.pyramid(images)`.
            init: starting estimate (the prediction, usually).
            prediction: the state the temporal term pulls to (None: no temporal term).
            levels: optional list of pyramid level indices to run, coarsest first (default all).
            iterations: optional per-level iteration counts (default the options').
            extra: optional callable(state) → (H (n, n), g (n,), cost) of further quadratic terms
                (Gauss-Newton form, like `prior_terms`), e.g. the landmarks of real video.
        """
        opt = self.opt
        L = len(pyramid)
        lv = list(range(L - 1, -1, -1)) if levels is None else list(levels)
        its = list(opt.iterations[-len(lv):]) if iterations is None else list(iterations)
        strides = {i: s for i, s in enumerate(reversed(opt.stride))}
        state = init.copy()
        total = 0
        converged = False
        ev = None
        nsamp = 0
        for li, n_it in zip(lv, its):
            if n_it <= 0:
                continue
            level = self.level(li, strides.get(li, 1))
            images = pyramid[li]
            samples = self.samples(level, state)
            nsamp = sum(len(s[0]) for s in samples)
            if nsamp < opt.min_samples:
                continue
            lam = opt.lm_lambda
            scale, weights, best = None, None, None
            converged = False
            gain = 0.0
            it = 0
            while it < n_it or (it < n_it + opt.extra_iterations and gain > opt.extra_gain):
                it += 1
                ev = self.evaluate(level, images, samples, state, scale, weights)
                Hp, gp, cp = self.prior_terms(state, prediction)
                if extra is not None:
                    He, ge, ce = extra(state)
                    Hp, gp, cp = Hp + He, gp + ge, cp + ce
                total += 1
                if best is not None and ev["cost"] + cp > best[1]:
                    lam *= 10                                   # rejected: back to the best, damp more
                    gain = np.inf
                else:
                    lam = max(lam * 0.1, 1e-7)
                    if best is not None:
                        gain = (best[1] - ev["cost"] - cp) / max(ev["n"], 1)
                    best = (state, ev["cost"] + cp, ev["H"] + Hp, ev["g"] + gp, ev)
                scale, weights = best[4]["scale"], best[4]["weights"]
                H, gg = best[2], best[3]
                D = np.diag(np.maximum(np.diag(H), 1e-12))
                try:
                    dx = -np.linalg.solve(H + lam * D, gg)
                except np.linalg.LinAlgError:
                    break
                if not np.all(np.isfinite(dx)):
                    break
                state = best[0].step(dx)
                if (np.abs(dx[:self.p] / self.param_std).max() < opt.tol[0]
                        and np.abs(dx[self.p:self.p + 3]).max() < opt.tol[1]
                        and np.abs(dx[self.p + 3:]).max() < opt.tol[2]):
                    converged = True
                    break
            ev = best[4] if best is not None else ev
        if ev is None:
            return FitResult(state, float("inf"), total, nsamp, float("inf"), False)
        return FitResult(state, ev["rms"], total, nsamp, float(ev["cost"] / max(ev["n"], 1)), converged,
                         ev["contrast"], ev["shading"])

    def stride_of(self, level_index: int) -> int:
        """Sample stride of pyramid level `level_index` (0 = full resolution)."""
        st = self.opt.stride
        return st[-1 - level_index] if level_index < len(st) else 1

    def cost(self, pyramid, state: State, level_index: int) -> tuple[float, int]:
        """Mean Huber cost (fixed scale 0.05) of `state` at a pyramid level, and the sample count
        (for the initialisation search)."""
        level = self.level(level_index, self.stride_of(level_index))
        samples = self.samples(level, state)
        if sum(len(s[0]) for s in samples) < self.opt.min_samples:
            return float("inf"), 0
        ev = self.evaluate(level, pyramid[level_index], samples, state, scale=0.05, jacobian=False)
        return ev["cost"] / max(ev["n"], 1), ev["n"]


# ------------------------------------------------------------ rough pose
def rough_state(clone: Clone, cameras) -> State:
    """A rough first-frame estimate: neutral P, the face upright and facing camera 0, its centre
    where the optical axes of the views pass closest to each other (one view: at the depth where
    the face box fills 80 % of the image height)."""
    from tracker.rig.synth import face_box

    centre, size = face_box(clone)
    cam0 = cameras[0]
    R = cam0.R.T @ np.diag([1.0, -1.0, -1.0])
    if len(cameras) >= 2:
        A = np.zeros((3, 3))
        b = np.zeros(3)
        for c in cameras:
            o = c.center
            d = c.R.T @ np.array([0.0, 0.0, 1.0])
            Pm = np.eye(3) - np.outer(d, d)
            A += Pm
            b += Pm @ o
        target = np.linalg.solve(A + 1e-9 * np.eye(3), b)
    else:
        depth = cam0.K[1, 1] * size[1] / (0.8 * cam0.height)
        target = cam0.center + cam0.R.T @ np.array([0.0, 0.0, depth])
    return State(np.zeros(clone.n_params), R, target - R @ centre)
