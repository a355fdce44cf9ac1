"""One frame of analysis-by-synthesis fitting: P (p) and the head pose from V calibrated views.

The algorithm (docs/tracking.md, "Algorithm"), per frame, coarse to fine over an image pyramid:

    for each level (coarsest first):
        visibility pass of every view at the estimate (render.raster, on the level's sample grid;
        silhouette/occlusion edges, grazing triangles and masked-out pixels dropped) → fixed
        surface samples (render.shading.surface_samples)
        repeat (Levenberg–Marquardt on x = [P (p), δω (3), δt (3)]):
            one evaluation (render.shading.evaluate):
                r_s = I_v(π_v(X_s)) − (s_v(n_s)·T(uv_s; P) + b_v)     residual + analytic Jacobian
                s_v, b_v: per-view shading field and bias, closed-form weighted least squares
                Huber IRLS weights, Gauss–Newton normal equations
            + prior on P (Gaussian, clone's param_std, soft barrier outside param_ranges)
            + temporal term towards the constant-velocity prediction
            step δx = −(H + λ·diag H)⁻¹ g, R ← exp([δω]×)·R, t ← t + δt

Shading model: the recordings are lit (ambient + Lambert, `render.gl`), so an observed pixel is the
texture times a smooth function of the surface normal. Each view fits s_v(n) = a·φ(n) with φ the
monomials of the world normal up to `shading_order` (0: a plain gain, 1: 1 + linear, 2: + quadratic)
and a bias b_v. The shading of a sample is held fixed in the Jacobian, and the sample normals are
refreshed with the visibility.

Images are grey (BT.601 luma) float32 in [0, 1]; a level's image is the frame area-resized by
2^−level and lightly blurred; the key textures are pre-filtered to the level's texel footprint so the
model is compared with the observation at the same scale (GL mipmapping does the same).

Sample masks (the hook for real video, e.g. a face region from landmarks): `Fitter.pyramid(images,
masks=...)` takes per view an optional (H, W) image-space mask (non-zero = use); samples whose
sample-grid cell is mostly outside it are dropped in every visibility pass of that frame.

Everything runs on the CPU in numpy and compiled numba loops (render.shading, render.raster);
torch is not imported.
"""
from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field

import cv2
import numpy as np

from render.camera import Camera, cropped_camera, sample_grid, scaled_camera, so3_exp, so3_log
from render.clone import PARTS, Clone, face_box, face_geometry, vertex_normals
from render.errors import FapcloneError
from render.raster import edge_mask, grazing_mask, rasterize, visible_samples
from render.shading import (HUBER, Evaluation, Samples, View, evaluate, key_textures, shading_basis, to_grey,  # noqa: F401
                            surface_samples, texel_footprint)

from tracker.limits import DEVICES, check_choice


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
        dtype: dtype of the Jacobian rows and of the normal-equation products (numpy dtype or
            its name; a torch dtype is read by name): float32 (default: half the memory traffic,
            the Jacobian check still holds to ~1e-7) or float64 (for checks). The per-sample
            arithmetic is float64, the normal equations are solved in float64.
        device: "cpu", the only one: the loop is numpy + compiled numba code.
            (The torch-era field `threads` is gone: nothing in the loop uses torch.)
        exclude_parts: clone parts (render.clone.PARTS) whose surface never counts in the residual
            (it still occludes): the skull of a clone built from video is textured by assumption;
            real-video tracking also leaves out the eyes (blinks are not speech).
    """

    levels: int = 3
    iterations: tuple[int, ...] = (0, 2, 2)
    stride: tuple[int, ...] = (1, 2, 2)
    blur: float = 0.6
    shading_order: int = 2
    huber: float = HUBER
    prior_std: float = 1.0
    barrier_std: float = 0.05
    barrier_margin: float = 0.1
    temporal_std: tuple[float, float, float] = (1.0, 2.0, 4.0)
    lm_lambda: float = 1e-4
    tol: tuple[float, float, float] = (2e-3, 2e-5, 2e-3)
    min_samples: int = 100
    extra_iterations: int = 4
    extra_gain: float = 0.02
    dtype: object = np.float32
    device: str = "cpu"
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
        bad = [p for p in self.exclude_parts if p not in PARTS]
        if bad:
            raise FitError(f"unknown clone parts {bad} (known: {', '.join(PARTS)})")
        object.__setattr__(self, "exclude_parts", tuple(self.exclude_parts))
        check_choice("device", str(self.device), DEVICES, FitError,
                     ": the fitting loop runs on the CPU only (compiled numba loops; at ~10k samples a frame a "
                     "GPU would wait on kernel launches)")
        try:
            dt = np.dtype(str(self.dtype).removeprefix("torch.") if not isinstance(self.dtype, type) else self.dtype)
        except TypeError:
            dt = None
        if dt not in (np.float32, np.float64):
            raise FitError(f"dtype must be float32 or float64, got {self.dtype!r}")
        object.__setattr__(self, "iterations", its)
        object.__setattr__(self, "stride", st)
        object.__setattr__(self, "dtype", dt.type)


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


def gaussian_terms(state: State, param_std: np.ndarray, prior_std: float, prediction: State | None = None,
                   temporal_std=(1.0, 2.0, 4.0)):
    """Diagonal Gauss–Newton terms (h (p + 6,), g (p + 6,), cost) of the Gaussian prior on P (std
    prior_std × param_std) and, with a prediction, of the temporal term towards it (stds: P in
    param_std, rotation in degrees, translation in mm): ½·Σ(residual/std)². Shared by the
    photometric fit and the landmark fit."""
    p = len(state.P)
    w, wt = _gaussian_weights(np.asarray(param_std, np.float64), float(prior_std), tuple(temporal_std))
    h = np.zeros(p + 6)
    g = np.zeros(p + 6)
    h[:p] = w
    g[:p] = w * state.P
    cost = 0.5 * float(w @ (state.P * state.P))
    if prediction is not None:
        d = np.empty(p + 6)
        d[:p] = state.P - prediction.P
        d[p:p + 3] = so3_log(state.R @ prediction.R.T)
        d[p + 3:] = state.t - prediction.t
        h += wt
        g += wt * d
        cost += 0.5 * float(wt @ (d * d))
    return h, g, cost


_GAUSSIAN_WEIGHTS: dict = {}


def _gaussian_weights(sp: np.ndarray, prior_std: float, temporal_std: tuple) -> tuple[np.ndarray, np.ndarray]:
    """The constant weights of `gaussian_terms` (prior (p,), temporal (p + 6,)), computed once per
    (param_std, stds) (the fitting loop asks for them at every evaluation)."""
    key = (sp.tobytes(), prior_std, temporal_std)
    out = _GAUSSIAN_WEIGHTS.get(key)
    if out is None:
        ts_p, ts_r, ts_t = temporal_std
        w = 1.0 / (prior_std * sp) ** 2
        wt = np.concatenate([1.0 / (ts_p * sp) ** 2, np.full(3, 1.0 / np.radians(ts_r) ** 2),
                             np.full(3, 1.0 / ts_t ** 2)])
        w.setflags(write=False)
        wt.setflags(write=False)
        if len(_GAUSSIAN_WEIGHTS) > 64:
            _GAUSSIAN_WEIGHTS.clear()
        out = _GAUSSIAN_WEIGHTS[key] = (w, wt)
    return out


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
    """(H, W, 3) BGR uint8 (as video readers give) or (H, W) grey → (H, W) float32 in [0, 1]
    (`render.shading.to_grey`, the conversion the key textures go through too)."""
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[2] == 3:
        return to_grey(a, bgr=True)[..., 0]
    if a.ndim == 3 and a.shape[2] == 1:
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
    textures: np.ndarray   # (Ht, Wt, K, 1) grey key textures pre-filtered to the level


class Pyramid(list):
    """Per level (0 = full resolution), per view, the (H, W) float32 grey image of a frame; `masks`
    per level per view the (H, W) float32 coverage of the frame's sample mask (None: no mask)."""

    def __init__(self, levels, masks=None):
        super().__init__(levels)
        self.masks = masks if masks is not None else [[None] * len(lv) for lv in levels]


def grid_mask(coverage: np.ndarray, stride: int, grid: Camera) -> np.ndarray:
    """(Hg, Wg) bool of the sample-grid cells (`render.camera.sample_grid(level camera, stride)`)
    at least half covered by a level's mask `coverage` (H, W) in [0, 1].

    Grid pixel (i, j) is the image point (stride·i + 0.5, stride·j + 0.5): the centre of the 2×2
    pixels from (stride·i, stride·j).
    """
    c = coverage
    cell = 0.25 * (c[:-1, :-1] + c[1:, :-1] + c[:-1, 1:] + c[1:, 1:])
    Wg, Hg = grid.size
    return cell[::stride, ::stride][:Hg, :Wg] >= 0.5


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
        self.p = clone.n_params
        self.param_std = clone.param_std
        self.ranges = np.asarray(clone.param_ranges, np.float64)
        self.reference = reference or rough_state(clone, self.cameras)
        self._faces64 = clone.faces.astype(np.int64)
        excluded = np.isin(clone.part, [PARTS.index(p) for p in self.opt.exclude_parts])
        self._excluded = excluded[self._faces64].any(1)                 # (T,) triangles left out
        # pyramid depth: the options' levels, fewer when the top level would be under MIN_TOP_PX
        w = min(min(c.size) for c in self.cameras)
        self.n_levels = max(1, min(self.opt.levels, 1 + int(np.floor(np.log2(max(w / MIN_TOP_PX, 1.0))))))
        self._levels: dict[tuple[int, int], Level] = {}
        self._sizes: dict[tuple[int, int], tuple[int, int]] = {}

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

    def cropped(self, boxes, stride: int | None = None) -> "Fitter":
        """This fitter at full resolution on windows of its views' images, one level: `boxes` per
        view (x, y, w, h) in full-resolution pixels (`render.camera.cropped_camera`), None leaving
        the view out; sampled every `stride` pixels (default this fitter's finest stride). The key
        textures are this fitter's level 0's (not filtered again), so a window per frame costs no
        set-up. Fit it with `pyramid` of the windows' pixels, views in order."""
        keep = [v for v, b in enumerate(boxes) if b is not None]
        if not keep:
            raise FitError("cropped: no view has a window")
        base = self.level(0, self.stride_of(0))
        stride = base.stride if stride is None else int(stride)
        out = copy.copy(self)
        out.opt = dataclasses.replace(self.opt, levels=1, iterations=self.opt.iterations[-1:], stride=(stride,))
        out.cameras = [cropped_camera(self.cameras[v], boxes[v]) for v in keep]
        out.n_levels = 1
        out._sizes = {}
        out._levels = {(0, stride): Level(1.0, out.cameras, [sample_grid(c, stride) for c in out.cameras],
                                          stride, base.textures)}
        return out

    def pyramid(self, images, levels: int | None = None, masks=None) -> Pyramid:
        """Per level (0 = full), per view, the (H, W) float32 grey image (`Pyramid`).

        Args:
            images: V images ((H, W, 3) BGR uint8 or (H, W) grey float).
            levels: number of levels (default `n_levels`).
            masks: optional per view (H, W) sample mask of the frame (bool or [0, 1]; non-zero =
                use; None entries = no mask): samples outside it are dropped (`grid_mask`).
        """
        L = levels or self.n_levels
        if len(images) != len(self.cameras):
            raise FitError(f"{len(images)} images for {len(self.cameras)} cameras")
        if masks is not None and len(masks) != len(self.cameras):
            raise FitError(f"{len(masks)} masks for {len(self.cameras)} cameras")
        out = [[] for _ in range(L)]
        cover = [[] for _ in range(L)]
        for v, (cam, img) in enumerate(zip(self.cameras, images)):
            g = grey(img)
            if (g.shape[1], g.shape[0]) != tuple(cam.size):
                raise FitError(f"view {cam.name!r}: image {g.shape[1]}x{g.shape[0]}, calibrated for "
                               f"{cam.size[0]}x{cam.size[1]}")
            m = None if masks is None or masks[v] is None else self._mask(masks[v], cam)
            cur = g
            for lev in range(L):
                if lev > 0:
                    cur = cv2.resize(g, self._level_size(v, lev), interpolation=cv2.INTER_AREA)
                b = cv2.GaussianBlur(cur, (0, 0), self.opt.blur) if self.opt.blur > 0 else cur
                out[lev].append(np.ascontiguousarray(b, np.float32))
                cover[lev].append(None if m is None else
                                  (m if lev == 0 else cv2.resize(m, cur.shape[::-1], interpolation=cv2.INTER_AREA)))
        return Pyramid(out, cover)

    def _level_size(self, view: int, index: int) -> tuple[int, int]:
        """(width, height) of pyramid level `index` of a view (`scaled_camera`'s rounding), cached."""
        key = (view, index)
        if key not in self._sizes:
            self._sizes[key] = scaled_camera(self.cameras[view], 0.5 ** index).size
        return self._sizes[key]

    @staticmethod
    def _mask(mask, cam: Camera) -> np.ndarray:
        m = np.asarray(mask)
        if m.shape != (cam.size[1], cam.size[0]):
            raise FitError(f"view {cam.name!r}: mask {m.shape[::-1]}, image {cam.size[0]}x{cam.size[1]}")
        return (m > 0).astype(np.float32) if m.dtype == bool or m.dtype.kind in "iu" else np.clip(m, 0, 1).astype(np.float32)

    # -- visibility
    def samples(self, level: Level, state: State, masks=None) -> list[Samples]:
        """Per view the visible `Samples` at the estimate (render.raster visibility on the level's
        sample grid; edges, grazing triangles and, with `masks` (per view the level's mask
        coverage, `Pyramid.masks[level]`), masked-out cells dropped), with their shading basis."""
        Xw = state.world_vertices(self.clone)
        f = self._faces64
        geometry = face_geometry(Xw, f)                                  # world frame, all views
        nw = vertex_normals(Xw, f, geometry.normals)
        out = []
        for v, grid in enumerate(level.grids):
            ras = rasterize(grid, Xw, f)
            drop = edge_mask(ras)
            if masks is not None and masks[v] is not None:
                drop |= ~grid_mask(masks[v], level.stride, grid)
            tri, bary, pix = visible_samples(ras, drop, grazing_mask(grid, geometry) | self._excluded)
            out.append(surface_samples(self.clone, tri, bary, level.textures, pix, nw, self.opt.shading_order))
        return out

    # -- one evaluation
    def evaluate(self, level: Level, images, samples, state: State, scale=None, weights=None,
                 jacobian: bool = True, shading=None) -> Evaluation:
        """`render.shading.evaluate` of the level's views at `state`: residuals, shading solved
        (or given: `shading`, per view the (B + 1,) coefficients), Huber IRLS weights (`scale`:
        the robust scale, None = this evaluation's MAD), normal equations (with `jacobian`).

        Args:
            level: `level(...)`; images: the level's images (`pyramid[index]`); samples: the
                level's `samples(...)`; weights: per view shading-solve weights (IRLS weights of
                the level's best evaluation) or None.
        """
        views = [View(c, im, S) for c, im, S in zip(level.cameras, images, samples)]
        return evaluate(views, self.clone, state.P, state.R, state.t, scale=scale, weights=weights,
                        shading=shading, huber=self.opt.huber, jacobian=jacobian, dtype=self.opt.dtype)

    # -- priors
    def prior_terms(self, state: State, prediction: State | None):
        """Quadratic terms (H (n, n), g (n,), cost) of the P prior, the range barrier and the
        temporal term (Gauss–Newton form of ½·Σ(residual/std)²; all diagonal)."""
        p, opt = self.p, self.opt
        sp = self.param_std
        h, g, cost = gaussian_terms(state, sp, opt.prior_std, prediction, opt.temporal_std)
        lo, hi = self.ranges[:, 0], self.ranges[:, 1]                    # barrier outside the ranges
        m = opt.barrier_margin * (hi - lo)
        over = np.maximum(state.P - (hi + m), 0) + np.minimum(state.P - (lo - m), 0)
        if over.any():                                                   # (adds zeros otherwise)
            wb = (over != 0) / (opt.barrier_std * sp) ** 2
            h[:p] += wb
            g[:p] += wb * over
            cost += 0.5 * float(wb @ (over * over))
        return np.diag(h), g, cost

    # -- the solver
    def fit(self, pyramid, init: State, prediction: State | None = None, levels=None,
            iterations=None, extra=None) -> FitResult:
        """Fit one frame.

        Args:
            pyramid: `Fitter.pyramid(images)` (its masks, if any, apply).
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
        masks = getattr(pyramid, "masks", None)
        state = init.copy()
        total = 0
        converged = False
        ev = None
        nsamp = 0
        for li, n_it in zip(lv, its):
            if n_it <= 0:
                continue
            level = self.level(li, self.stride_of(li))
            samples = self.samples(level, state, None if masks is None else masks[li])
            nsamp = sum(len(S) for S in samples)
            if nsamp < opt.min_samples:
                continue
            state, ev, n_run, converged = self._levenberg_marquardt(level, pyramid[li], samples, state,
                                                                    prediction, n_it, extra)
            total += n_run
        if ev is None:
            return FitResult(state, float("inf"), total, nsamp, float("inf"), False)
        return FitResult(state, ev.rms, total, nsamp, float(ev.cost / max(ev.n, 1)), converged,
                         ev.contrast, ev.shading)

    def _levenberg_marquardt(self, level: Level, images, samples, state: State, prediction, n_it: int,
                             extra=None):
        """LM iterations on one level's fixed samples, lazy acceptance: a step that raises the cost
        is undone at the next evaluation and λ grows ×10. Returns (state, the best Evaluation,
        evaluations run, converged)."""
        opt = self.opt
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
            if best is not None and ev.cost + cp > best.total:
                lam *= 10                                   # rejected: back to the best, damp more
                gain = np.inf
            else:
                lam = max(lam * 0.1, 1e-7)
                if best is not None:
                    gain = (best.total - ev.cost - cp) / max(ev.n, 1)
                best = _Best(state, ev.cost + cp, ev.H + Hp, ev.g + gp, ev)
            scale, weights = best.ev.scale, best.ev.weights
            D = np.diag(np.maximum(np.diag(best.H), 1e-12))
            try:
                dx = -np.linalg.solve(best.H + lam * D, best.g)
            except np.linalg.LinAlgError:
                break
            if not np.all(np.isfinite(dx)):
                break
            state = best.state.step(dx)
            if (np.abs(dx[:self.p] / self.param_std).max() < opt.tol[0]
                    and np.abs(dx[self.p:self.p + 3]).max() < opt.tol[1]
                    and np.abs(dx[self.p + 3:]).max() < opt.tol[2]):
                converged = True
                break
        return state, best.ev, it, converged

    def stride_of(self, level_index: int) -> int:
        """Sample stride of pyramid level `level_index` (0 = full resolution)."""
        st = self.opt.stride
        return st[-1 - level_index] if level_index < len(st) else 1

    def cost(self, pyramid, state: State, level_index: int) -> tuple[float, int]:
        """Mean Huber cost (fixed scale 0.05) of `state` at a pyramid level, and the sample count
        (for the initialisation search)."""
        level = self.level(level_index, self.stride_of(level_index))
        masks = getattr(pyramid, "masks", None)
        samples = self.samples(level, state, None if masks is None else masks[level_index])
        if sum(len(S) for S in samples) < self.opt.min_samples:
            return float("inf"), 0
        ev = self.evaluate(level, pyramid[level_index], samples, state, scale=0.05, jacobian=False)
        return ev.cost / max(ev.n, 1), ev.n


@dataclass
class _Best:
    """The accepted state of a level's LM iterations: its total cost (data + priors), the
    combined normal equations and its Evaluation."""

    state: State
    total: float
    H: np.ndarray
    g: np.ndarray
    ev: Evaluation


def diverged(clone: Clone, s: State, pred: State | None, opt) -> bool:
    """A fit that cannot be right: non-finite, P half a range beyond the clone's ranges, or (with a
    prediction) a pose step above `opt.max_translation_step` (mm) / `opt.max_rotation_step_deg`
    (`tracker.tracking.track.TrackOptions`; here, beside the fit, so that every sequence tracker
    shares it)."""
    if not (np.all(np.isfinite(s.P)) and np.all(np.isfinite(s.t)) and np.all(np.isfinite(s.R))):
        return True
    lo, hi = clone.param_ranges[:, 0], clone.param_ranges[:, 1]
    span = hi - lo
    if np.any(s.P < lo - 0.5 * span) or np.any(s.P > hi + 0.5 * span):
        return True
    if pred is None:
        return False
    dr = np.degrees(np.linalg.norm(so3_log(s.R @ pred.R.T)))
    return bool(np.linalg.norm(s.t - pred.t) > opt.max_translation_step or dr > opt.max_rotation_step_deg)


# ------------------------------------------------------------ rough pose
def rough_state(clone: Clone, cameras) -> State:
    """A rough first-frame estimate: neutral P, the face upright and facing camera 0, its centre
    where the optical axes of the views pass closest to each other (one view: at the depth where
    the face box fills 80 % of the image height)."""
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
