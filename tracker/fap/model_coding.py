"""Model-aware FAP encoding (issue 14): the encoder knows the decoder's clone and spends its bits on
what eq. 2 cannot infer. The bitstream is the standard's low-delay syntax, written by the classic
coder (`codec.encode_segments`), so the plain decoder reads it (`codec.decode`, then
`interpret.Interpreter` / `smoothing`), like any other .fba.

The decoder being modelled: the received FAPs S (K of them) give P̂ = clamp(G·x̂ + c) (eq. 2, G
and c the Interpreter's own solver for the mask), every realised FAP is regenerated as A·P̂, and a
skipped frame gets the P of its neighbours (`fill`: "linear" interpolation between the received
frames around it — look-ahead — or "hold" the last one — causal). The distortion of a frame is

    D(P̂, P) = Σ_j w_j (A_j·(P̂ − P))² = (P̂ − P)ᵀ·Q·(P̂ − P),   Q = Σ_j w_j A_jᵀA_j

over every FAP j the clone realises, with w_j = 1 / ptp_j² (ptp_j: peak-to-peak of FAP j of the
input, as in the project's PSNR) and then, for `reweight` passes, w_j = 1 / mse_j of the previous
pass (the PSNR is a mean of per-FAP logarithms, whose gradient weighs each FAP by 1/mse_j).

Recipe (`encode_model`), each a named step below:
1. `project`: P of every input frame (eq. 2 over every realised FAP the input sends), so the coded
   values are consistent with some P.
2. `_Model.levels`: every frame's reconstruction is a point x̂ of the quantiser lattice (step
   QP_k·fap_quant per FAP k); the encoder takes the one whose interpretation is nearest in the Q
   metric (all 2^K corners of the lattice cell around A_S·P for K ≤ 10, else the rounded point
   improved by ±1 moves per FAP).
   Any lattice point is reachable: an I plane codes x̂/step, a P plane the difference of two.
3. `_Model.select`: frames to send (skip_frames), by dynamic programming over the frames:
   minimise Σ D (sent frames, and skipped ones as the decoder fills them) + μ·(planes sent),
   μ = `skip_weight` × the mean quantisation distortion of a frame, gaps ≤ `max_skip`, every I
   plane (frame number a multiple of the intra period, and the last frame) sent; then
   `_Model.refine` re-chooses each sent frame's corner for the frames it fills, and the selection
   runs once more on the refined levels (`SELECT_ROUNDS`).
4. `encode_segments`: the lattice values at the sent frames, I planes at the intra period (time
   based), coded by the classic coder, which reproduces them exactly (checked).

`encode_model_rate(s)` meets a rate target: a bisection on one fap_quant finds the finest that fits,
then each I-plane segment gets its own fap_quant (per-segment `fap_quant` in its I plane) among
that one's ±RATE_SPAN neighbours by equal-slope Lagrangian allocation (min Σ D_j + λ·bits_j; λ by
bisection) of the segments' exact bits and distortions, and the bits left are spent greedily.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from .codec import encode_segments
from .errors import FapError
from .interpret import Interpreter
from .stream import FapStream
from .tables import FAPS, N_FAPS

from tracker.limits import MAX_SKIP as MAX_SKIP_LIMIT

_QP = np.array([f.qp for f in FAPS], np.int64)
#: Above this many coded FAPs the 2^K corner search becomes coordinate descent.
MAX_CORNER_FAPS = 10
#: Default μ / (mean quantisation distortion of a frame): what a sent plane must save to be sent
#: (chosen on the synthetic speech of `default`, seed 1; see docs/experiments.md).
SKIP_WEIGHT = 5.0
#: Longest run of skipped frames (one skip_frames nibble holds up to 14).
MAX_SKIP = 6
FILLS = ("linear", "hold")
#: A target within this factor of fap_quant 31's rate is searched over every fap_quant.
NON_MONOTONE = 0.85
#: fap_quant values around the uniform one tried per segment by `encode_model_rate`.
RATE_SPAN = 4
#: Rounds of frame selection and level refinement.
SELECT_ROUNDS = 2


class ModelCodingError(FapError):
    """A request the model-aware encoder cannot honour (FAPs, clone, rate target)."""


@dataclass(frozen=True)
class ModelOptions:
    """Settings of the model-aware encoder (see the module docstring).

    quant: fap_quant 1..31; intra_period: frames between I planes (frame numbers: an I plane at
    every multiple, 0 = only the first); max_skip: longest run of skipped frames (0: send every
    frame); skip_weight: μ in units of the mean quantisation distortion of a frame; fill: the
    decoder's filling of skipped frames the encoder assumes; reweight: 1/mse reweighting passes.
    """
    quant: int = 20
    intra_period: int = 50
    max_skip: int = 0
    skip_weight: float = SKIP_WEIGHT
    fill: str = "linear"
    reweight: int = 2

    def __post_init__(self):
        if not 1 <= int(self.quant) <= 31:
            raise ModelCodingError(f"fap_quant must be 1..31 for the model-aware encoder, got {self.quant}")
        if self.intra_period < 0:
            raise ModelCodingError("intra period must be >= 0")
        MAX_SKIP_LIMIT.check("max_skip", self.max_skip, ModelCodingError)
        if not self.skip_weight >= 0:
            raise ModelCodingError(f"skip weight must be >= 0, got {self.skip_weight}")
        if self.fill not in FILLS:
            raise ModelCodingError(f"fill must be one of {FILLS}, got {self.fill!r}")
        if self.reweight < 0:
            raise ModelCodingError("reweight must be >= 0")


@dataclass
class ModelEncodeResult:
    """data: the .fba bytes; frames: (M,) frame numbers sent; quants: fap_quant per segment;
    recon: the decoded stream (sent frames only), intra (M,) its I planes; P: (N, p) the
    parameters the modelled decoder (eq. 2 + `fill`) recovers at every frame; segment_bits /
    segment_distortion: per I-plane segment (frames [k·intra_period, (k+1)·intra_period)), exact
    bits and Σ D (weights 1/ptp²)."""
    data: bytes
    frames: np.ndarray
    quants: list[int]
    faps: list[int]
    n_frames: int
    fps: float
    recon: FapStream
    P: np.ndarray
    segment_bits: np.ndarray
    segment_distortion: np.ndarray
    intra: np.ndarray
    options: ModelOptions = field(default_factory=ModelOptions)

    @property
    def bits(self) -> int:
        return 8 * len(self.data)

    @property
    def kbps(self) -> float:
        return self.bits / (self.n_frames / self.fps) / 1000.0


# ------------------------------------------------------------------ checks
def check_faps(clone, faps) -> list[int]:
    """Sorted unique FAP numbers, or ModelCodingError: empty, outside 3..68, or not realised by
    the clone (its decoder would ignore them). Fewer than p FAPs are allowed: eq. 2 then uses
    its Tikhonov prior, which the encoder models too."""
    faps = sorted({int(f) for f in faps}) if faps is not None else []
    if not faps:
        raise ModelCodingError("the FAP subset is empty")
    bad = [f for f in faps if not 3 <= f <= N_FAPS]
    if bad:
        raise ModelCodingError(f"FAP numbers must be 3..68, got {bad}")
    it = Interpreter(clone)
    missing = [f for f in faps if not it.realised[f - 1]]
    if missing:
        raise ModelCodingError(f"clone {clone.name!r} does not realise FAP(s) {missing} (a model-aware "
                               "stream codes only FAPs the decoder's clone moves)")
    return faps


def project(stream: FapStream, clone) -> np.ndarray:
    """(N, p) P of every frame of `stream` by eq. 2 over the realised FAPs it sends (step 1)."""
    it = Interpreter(clone)
    if not (stream.masks & it.realised).any():
        raise ModelCodingError(f"the stream sends no FAP that clone {clone.name!r} realises")
    return it.params(stream.values, stream.masks)


# -------------------------------------------------------------- the model
class _Model:
    """The encoder's copy of the decoder: clone, coded FAPs, eq. 2 solver, distortion metric."""

    def __init__(self, clone, faps: list[int], P: np.ndarray):
        self.interp = Interpreter(clone)
        self.faps = check_faps(clone, faps)
        self.S = np.array(self.faps) - 1
        mask = np.zeros(N_FAPS, bool)
        mask[self.S] = True
        self.mask = mask
        cols, G, c, _ = self.interp.solver(mask)
        self.G, self.c = G, c                                   # P = G·x[S] + c
        self.P = np.asarray(P, np.float64)
        self.m = np.flatnonzero(self.interp.realised)
        self.Am = self.interp.A[self.m]                         # (J, p)
        self.ref = np.rint(self.P @ self.Am.T)                  # (N, J) the original integer FAPs
        ptp = np.ptp(self.ref, 0)
        self.w0 = 1.0 / np.maximum(ptp, 1.0) ** 2
        self.target = self.P @ self.interp.A[self.S].T          # (N, K) A_S·P

    def metric(self, w: np.ndarray) -> np.ndarray:
        """(p, p) L with L·Lᵀ = Q = Σ_j w_j A_jᵀ A_j (Cholesky; `dist` takes L)."""
        Q = (self.Am * w[:, None]).T @ self.Am
        return np.linalg.cholesky(Q + np.eye(len(Q)) * 1e-12 * np.trace(Q))

    def decoded(self, X: np.ndarray, step: np.ndarray) -> np.ndarray:
        """(…, p) P̂ of lattice levels X (…, K): clamp(G·(X·step) + c), as the Interpreter."""
        Ph = (X * step) @ self.G.T + self.c
        return np.clip(Ph, self.interp.lo, self.interp.hi) if self.interp.clamp else Ph

    @staticmethod
    def dist(E: np.ndarray, L: np.ndarray) -> np.ndarray:
        """(…) eᵀQe = ‖eᵀL‖² of errors E (…, p), L from `metric`."""
        Y = E @ L
        return (Y * Y).sum(-1)

    def levels(self, step: np.ndarray, Lq: np.ndarray) -> np.ndarray:
        """(N, K) int lattice levels of every frame, nearest in the Q metric (step 2)."""
        K = len(self.S)
        base = np.floor(self.target / step)
        if K <= MAX_CORNER_FAPS:
            corners = np.array(list(itertools.product((0.0, 1.0), repeat=K)))
            best = np.zeros(len(base), np.int64)
            bestd = np.full(len(base), np.inf)
            for chunk in np.array_split(np.arange(len(corners)), max(1, len(corners) // 64)):
                L = base[:, None, :] + corners[chunk][None]
                d = self.dist(self.decoded(L, step) - self.P[:, None], Lq)
                j = np.argmin(d, 1)
                dj = d[np.arange(len(base)), j]
                better = dj < bestd
                best[better], bestd[better] = chunk[j[better]], dj[better]
            return (base + corners[best]).astype(np.int64)
        X = np.rint(self.target / step)
        d = self.dist(self.decoded(X, step) - self.P, Lq)
        for _ in range(4):
            changed = False
            for k in range(K):
                for delta in (-1.0, 1.0):
                    Y = X.copy()
                    Y[:, k] += delta
                    dy = self.dist(self.decoded(Y, step) - self.P, Lq)
                    ok = dy < d - 1e-15
                    if ok.any():
                        X[ok], d[ok] = Y[ok], dy[ok]
                        changed = True
            if not changed:
                break
        return X.astype(np.int64)

    def fill(self, Ph: np.ndarray, sent: np.ndarray, how: str) -> np.ndarray:
        """(N, p) P at every frame from P̂ (M, p) at the sent frame indices (the decoder's fill)."""
        grid = np.arange(len(self.P))
        if how == "linear":
            return np.stack([np.interp(grid, sent, Ph[:, j]) for j in range(Ph.shape[1])], 1)
        return Ph[np.searchsorted(sent, grid, side="right") - 1]

    def select(self, Ph: np.ndarray, Lq: np.ndarray, mu: float, max_skip: int, how: str,
               forced: np.ndarray) -> np.ndarray:
        """(M,) sorted frame indices to send (step 3); Ph (N, p) P̂ if frame t is sent."""
        n = len(Ph)
        own = self.dist(Ph - self.P, Lq)
        if max_skip == 0 or n < 3:
            return np.arange(n)
        G = max_skip + 1
        gapcost = np.full((G + 1, n), np.inf)                   # gapcost[g, j]: skip j-g+1..j-1
        gapcost[1] = 0.0
        pf = np.concatenate([[0], np.cumsum(forced)])
        for g in range(2, G + 1):
            j = np.arange(g, n)
            i = j - g
            tot = np.zeros(len(j))
            for k in range(1, g):
                w = k / g if how == "linear" else 0.0
                tot += self.dist((1 - w) * Ph[i] + w * Ph[j] - self.P[i + k], Lq)
            ok = pf[j] - pf[i + 1] == 0                         # no forced frame skipped
            gapcost[g, j] = np.where(ok, tot, np.inf)
        best = np.full(n, np.inf)
        prev = np.zeros(n, np.int64)
        best[0] = own[0] + mu
        for j in range(1, n):
            g = np.arange(1, min(G, j) + 1)
            v = best[j - g] + gapcost[g, j]
            k = int(np.argmin(v))
            best[j] = v[k] + own[j] + mu
            prev[j] = j - g[k]
        sent = [n - 1]
        while sent[-1] != 0:
            sent.append(int(prev[sent[-1]]))
        return np.array(sent[::-1], np.int64)

    def refine(self, X: np.ndarray, sent: np.ndarray, step: np.ndarray, Lq: np.ndarray, how: str,
               sweeps: int = 2) -> np.ndarray:
        """Levels X (M, K) of the sent frames re-chosen for the frames the decoder fills from them:
        each sent frame takes the corner of its lattice cell minimising its own D plus that of
        the skipped frames it fills (neighbours fixed; even, then odd positions)."""
        K, M = len(self.S), len(sent)
        if M < 2 or np.all(np.diff(sent) == 1) or K > MAX_CORNER_FAPS:
            return X
        corners = np.array(list(itertools.product((0.0, 1.0), repeat=K)))
        cand = np.floor(self.target[sent] / step)[:, None, :] + corners[None]   # (M, C, K)
        Pc = self.decoded(cand, step)                                          # (M, C, p)
        X = X.astype(np.float64).copy()
        Ph = self.decoded(X, step)
        sides = (-1, 1) if how == "linear" else (1,)            # a held frame depends on its left
        for _ in range(sweeps):
            for parity in (0, 1):
                idx = np.arange(parity, M, 2)
                cost = self.dist(Pc[idx] - self.P[sent[idx]][:, None], Lq)   # (m, C)
                for side in sides:
                    nb = idx + side
                    row = np.flatnonzero((nb >= 0) & (nb < M))
                    i, b = idx[row], nb[row]
                    gap = np.abs(sent[b] - sent[i])
                    for k in range(1, int(gap.max()) if len(gap) else 1):
                        has = gap > k
                        t = sent[i[has]] + side * k                 # a skipped frame they fill
                        w = k / gap[has] if how == "linear" else np.zeros(int(has.sum()))
                        E = ((1 - w)[:, None, None] * Pc[i[has]] + (w[:, None] * Ph[b[has]])[:, None, :]
                             - self.P[t][:, None])
                        cost[row[has]] += self.dist(E, Lq)
                j = np.argmin(cost, 1)
                X[idx] = cand[idx, j]
                Ph[idx] = Pc[idx, j]
        return X.astype(np.int64)

    def mse(self, Pall: np.ndarray) -> np.ndarray:
        """(J,) mean squared error of the regenerated integer FAPs."""
        return ((np.rint(Pall @ self.Am.T) - self.ref) ** 2).mean(0)


# -------------------------------------------------------------- encoding
def _forced(n: int, intra_period: int) -> np.ndarray:
    f = np.zeros(n, bool)
    f[0] = f[-1] = True
    if intra_period:
        f[::intra_period] = True
    return f


def _segment_ids(frames: np.ndarray, intra_period: int) -> np.ndarray:
    return frames // intra_period if intra_period else np.zeros(len(frames), np.int64)


def _plan(model: _Model, opt: ModelOptions):
    """Levels, sent frames and decoded P at every frame for one fap_quant (steps 2–3)."""
    n = len(model.P)
    step = (_QP[model.S] * int(opt.quant)).astype(np.float64)
    forced = _forced(n, opt.intra_period)
    w = model.w0
    for _ in range(opt.reweight + 1):
        Lq = model.metric(w)
        X = model.levels(step, Lq)
        Ph = model.decoded(X, step)
        mu = opt.skip_weight * float(model.dist(Ph - model.P, Lq).mean())
        sent = model.select(Ph, Lq, mu, opt.max_skip, opt.fill, forced)
        Xs = model.refine(X[sent], sent, step, Lq, opt.fill)
        for _ in range(SELECT_ROUNDS - 1):
            X[sent], Ph[sent] = Xs, model.decoded(Xs, step)
            sent = model.select(Ph, Lq, mu, opt.max_skip, opt.fill, forced)
            Xs = model.refine(X[sent], sent, step, Lq, opt.fill)
        Pall = model.fill(model.decoded(Xs, step), sent, opt.fill)
        w = 1.0 / np.maximum(model.mse(Pall), 1e-3)
    return Xs, sent, Pall, step


def _write(model: _Model, parts, fps: float, name: str, opt: ModelOptions,
           first_frame: int = 0) -> ModelEncodeResult:
    """Code the per-segment plans `parts` [(X (M_s, K) levels, sent (M_s,), step (K,), quant)] as
    one bitstream (step 4) and evaluate the modelled decoder on it."""
    n = len(model.P)
    sent = np.concatenate([p[1] for p in parts])
    vals_s = np.concatenate([(p[0] * p[2]).astype(np.int64) for p in parts])
    m = len(sent)
    vals = np.zeros((m, N_FAPS), np.int64)
    vals[:, model.S] = vals_s
    stream = FapStream(fps, sent + first_frame, np.broadcast_to(model.mask, (m, N_FAPS)), vals,
                       np.zeros((m, 4), np.int64), np.zeros((m, 6), np.int64), name, "2.1")
    seg = _segment_ids(sent, opt.intra_period)
    starts = np.flatnonzero(np.concatenate([[True], seg[1:] != seg[:-1]]))
    quants = [int(p[3]) for p in parts]
    res = encode_segments(stream, quants if len(quants) == len(starts) else quants[0], starts)
    if not np.array_equal(res.recon.values, stream.values):  # pragma: no cover - a codec bug
        raise AssertionError("the classic coder did not reproduce the lattice values")
    Ph = model.decoded(vals_s.astype(np.float64), 1.0)
    Pall = model.fill(Ph, sent, opt.fill)
    nseg = int(_segment_ids(np.array([n - 1]), opt.intra_period)[0]) + 1
    fseg = _segment_ids(np.arange(n), opt.intra_period)
    seg_d = np.bincount(fseg, model.dist(Pall - model.P, model.metric(model.w0)), minlength=nseg)
    seg_b = np.bincount(seg, res.frame_bits, minlength=nseg).astype(np.float64)
    return ModelEncodeResult(res.data, sent + first_frame, quants, list(model.faps), n, fps, res.recon,
                             Pall, seg_b, seg_d, res.intra, opt)


def encode_model(P: np.ndarray, clone, faps, fps: float = 25.0, options: ModelOptions = ModelOptions(),
                 name: str = "", first_frame: int = 0) -> ModelEncodeResult:
    """Model-aware encoding of the parameter trajectory P (N, p) of `clone` (frames first_frame ..
    first_frame + N − 1) as a stream of `faps` (see the module docstring). A FapStream input:
    `encode_stream`."""
    P = _check_params(P, clone)
    model = _Model(clone, faps, P)
    X, sent, _, step = _plan(model, options)
    return _write(model, [(X, sent, step, options.quant)], fps, name or clone.name, options, first_frame)


def encode_model_rate(P: np.ndarray, clone, faps, kbps: float, fps: float = 25.0,
                      options: ModelOptions = ModelOptions(), name: str = "",
                      on_progress=None, first_frame: int = 0) -> ModelEncodeResult:
    """The best stream of at most `kbps` kbit/s, with one fap_quant per segment (options.quant
    is ignored); ModelCodingError if fap_quant 31 everywhere exceeds the target. See
    `encode_model_rates`."""
    return encode_model_rates(P, clone, faps, [kbps], fps, options, name, on_progress, first_frame)[0]


def encode_model_rates(P: np.ndarray, clone, faps, targets, fps: float = 25.0,
                       options: ModelOptions = ModelOptions(), name: str = "",
                       on_progress=None, first_frame: int = 0) -> list[ModelEncodeResult]:
    """`encode_model_rate` for each rate target (kbit/s), sharing the uniform-fap_quant codings.

    Recipe per target: fap_quant 31 first (reachability), then a bisection on one fap_quant for
    the whole stream finds q₀, the finest one within the budget; the codings at q₀ − RATE_SPAN ..
    q₀ + RATE_SPAN give each segment's exact bits and distortion (metric weighted by 1/mse of
    the q₀ stream); equal-slope allocation (min Σ D_j + λ·bits_j, λ by bisection) picks each
    segment's fap_quant, and the bits left are spent greedily on the best ΔD/Δbits refinements.
    Each fap_quant is coded once over all targets; on_progress(done, None) after each.
    """
    P = _check_params(P, clone)
    targets = [float(k) for k in targets]
    if not targets or not all(k > 0 and np.isfinite(k) for k in targets):
        raise ModelCodingError(f"rate targets must be positive numbers of kbit/s, got {targets}")
    model = _Model(clone, faps, P)
    runs: dict[int, tuple] = {}

    def run(q):
        if q not in runs:
            opt = ModelOptions(q, options.intra_period, options.max_skip, options.skip_weight,
                               options.fill, options.reweight)
            X, sent, _, step = _plan(model, opt)
            runs[q] = ((X, sent, step, q), _write(model, [(X, sent, step, q)], fps, name, opt))
            if on_progress is not None:
                on_progress(len(runs), None)
        return runs[q]
    return [_allocate(model, run, k * 1000.0 * len(P) / fps, fps, name or clone.name, options, first_frame)
            for k in targets]


def _allocate(model: _Model, run, budget: float, fps: float, name: str, options: ModelOptions,
              first_frame: int) -> ModelEncodeResult:
    """Per-segment fap_quant within `budget` bits (see `encode_model_rates`)."""
    n = len(model.P)
    kbps = budget * fps / n / 1000.0
    fits = lambda q: run(q)[1].bits <= budget  # noqa: E731
    if not fits(31):
        # rates are not always monotone in fap_quant (short streams): within NON_MONOTONE of
        # fap_quant 31's rate, look at every fap_quant before giving up
        ok = [q for q in range(30, 0, -1) if fits(q)] if run(31)[1].bits * NON_MONOTONE <= budget else []
        if not ok:
            raise ModelCodingError(f"rate target {kbps:.4g} kbit/s cannot be reached: the coarsest setting "
                                   f"(fap_quant 31, max_skip {options.max_skip}) needs {run(31)[1].kbps:.3f} kbit/s")
        hi = ok[-1]
    else:
        lo, hi = 0, 31                                          # run(hi) fits, run(q ≤ lo) does not
        if fits(1):
            hi = 1
        while hi - lo > 1:
            mid = (lo + hi) // 2
            lo, hi = (lo, mid) if fits(mid) else (mid, hi)
    qs = list(range(max(1, hi - RATE_SPAN), min(31, hi + RATE_SPAN) + 1))
    Lq = model.metric(1.0 / np.maximum(model.mse(run(hi)[1].P), 1e-3))
    fseg = _segment_ids(np.arange(n), options.intra_period)
    B = np.array([run(q)[1].segment_bits for q in qs])         # (Q, segments)
    D = np.array([np.bincount(fseg, model.dist(run(q)[1].P - model.P, Lq), minlength=B.shape[1]) for q in qs])
    fixed = run(hi)[1].bits - run(hi)[1].segment_bits.sum()    # start codes, end code, stuffing
    cols = np.arange(B.shape[1])

    def total(choice):
        return B[choice, cols].sum() + fixed

    def pick(lam):
        return np.argmin(D + lam * B, 0)
    lam_lo, lam_hi = 0.0, 1.0
    while total(pick(lam_hi)) > budget:
        lam_hi *= 4.0
    for _ in range(60):
        mid = 0.5 * (lam_lo + lam_hi)
        lam_lo, lam_hi = (mid, lam_hi) if total(pick(mid)) > budget else (lam_lo, mid)
    choice = pick(lam_hi)
    while True:                                                 # spend what is left
        finer = np.maximum(choice - 1, 0)
        extra = np.where(choice > 0, B[finer, cols] - B[choice, cols], np.inf)
        gain = np.where(choice > 0, (D[choice, cols] - D[finer, cols]) / np.maximum(extra, 1e-9), -np.inf)
        ok = (gain > 0) & (total(choice) + extra <= budget)
        if not ok.any():
            break
        choice[int(np.argmax(np.where(ok, gain, -np.inf)))] -= 1
    while True:
        parts = []
        for s, qi in enumerate(choice):
            X, sent, step, q = run(qs[qi])[0]
            keep = _segment_ids(sent, options.intra_period) == s
            parts.append((X[keep], sent[keep], step, q))
        res = _write(model, parts, fps, name, options, first_frame)
        if res.bits <= budget:
            return res
        coarser = np.minimum(choice + 1, len(qs) - 1)           # a few bits too many (stuffing)
        worse = np.where(choice < len(qs) - 1, (D[coarser, cols] - D[choice, cols])
                         / np.maximum(B[choice, cols] - B[coarser, cols], 1e-9), np.inf)
        j = int(np.argmin(worse))
        if not np.isfinite(worse[j]):
            return _write(model, [run(hi)[0]], fps, name, options, first_frame)
        choice[j] += 1


def encode_stream(stream: FapStream, clone, faps, options: ModelOptions = ModelOptions(),
                  kbps: float | None = None, on_progress=None) -> tuple[ModelEncodeResult, int]:
    """(result, frames interpolated) of the model-aware coding of a FAP stream: P by `project`,
    missing frame numbers between the first and the last filled by linear interpolation of P,
    then `encode_model` (or `encode_model_rate` when `kbps` is given)."""
    if stream.n_frames == 0:
        raise ModelCodingError("cannot encode an empty FAP stream")
    P = project(stream, clone)
    f0 = int(stream.frames[0])
    grid = np.arange(f0, int(stream.frames[-1]) + 1)
    missing = len(grid) - stream.n_frames
    if missing:
        P = np.stack([np.interp(grid, stream.frames, P[:, j]) for j in range(P.shape[1])], 1)
    name = stream.name or clone.name
    if kbps is None:
        return encode_model(P, clone, faps, stream.fps, options, name, f0), missing
    return encode_model_rate(P, clone, faps, kbps, stream.fps, options, name, on_progress, f0), missing


def _check_params(P, clone) -> np.ndarray:
    P = np.atleast_2d(np.asarray(P, np.float64))
    if P.ndim != 2 or P.shape[1] != clone.n_params or len(P) < 1 or not np.all(np.isfinite(P)):
        raise ModelCodingError(f"P must be finite (N >= 1, {clone.n_params}) for clone {clone.name!r}, "
                               f"got {P.shape}")
    return P
