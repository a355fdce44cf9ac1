"""Decoder-side temporal regularisation of the interpreted parameters P (issue 14), and the filling
of frames the stream skips (`skip_frames`).

Eq. 2 (`interpret.Interpreter`) solves each received frame alone. This module adds a prior on how P
moves in time and estimates P at *every* frame number from the first to the last received one:

- Dynamics (`Dynamics`): each parameter is an independent critically damped second-order
  (AR(2)) process around the neutral posture, x_t = 2r·x_{t−1} − r²·x_{t−2} + w_t, with
  r = exp(−1/(τ·fps)) and w_t ~ N(0, (s·σ_j)²), σ_j the clone's `param_std` (unit variance for
  the procedural clones). τ (time constant, s) and s (innovation std per 25-fps frame, in units of
  σ_j; scaled by (25/fps)^1.5 at other rates) are the speech-rate model: defaults τ = 0.11 s,
  s = 0.5, fitted to the synthetic speech of `default`, seed 1 (AR(2) fit: poles ≈ 0.69, a
  critically damped pair; residual ≈ 0.5 σ), never to the streams the experiments score.
- Observation: the received FAPs the clone realises, f = A_m·P + v, v ~ N(0, diag(Δ_k²/12 +
  1/12)): Δ_k the quantiser step of FAP k (QP·fap_quant, read back causally from the decoded values,
  `quant_steps`), 1/12 the integer rounding; i.e. eq. 2 weighted by each FAP's quantisation
  noise, plus the prior. (Observing eq. 2's unweighted solution P̃ = G·f_m instead, with
  covariance G·diag(Δ²/12)·Gᵀ, gained 0.4–0.6 dB less on the classic coder's streams.)
  Frames not in the stream have no observation.
- Estimators (`Decoder`): "eq2" (the seed's decoder: eq. 2 per frame; skipped frames held —
  `fill="hold"`, no look-ahead — or linearly interpolated in P — `fill="linear"`, look-ahead =
  the gap), "kalman" with `lag=0` (causal Kalman filter: a low-delay decoder), `lag=L` (fixed-lag
  smoother: L frames of look-ahead), `lag=None` (Rauch–Tung–Striebel smoother over the whole
  stream: offline). P is clamped to the clone's ranges, as eq. 2's is.

Shapes: P (N, p); states (N, 2p) ordered [x_t (p), x_{t−1} (p)].
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import FapError
from .interpret import Interpreter
from .stream import FapStream
from .tables import FAPS, N_FAPS

_QP = np.array([f.qp for f in FAPS], np.int64)
#: Frame rate at which `Dynamics.innovation` is stated.
REF_FPS = 25.0


@dataclass(frozen=True)
class Dynamics:
    """Speech-rate prior on each parameter (see the module docstring)."""
    time_constant_s: float = 0.11
    innovation: float = 0.5

    def matrices(self, std: np.ndarray, fps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(F (2p, 2p), W (2p, 2p) process noise, C0 (2p, 2p) stationary covariance) at `fps`."""
        if not (self.time_constant_s > 0 and self.innovation > 0 and fps > 0):
            raise FapError("dynamics: time constant, innovation and fps must be positive")
        std = np.asarray(std, np.float64)
        p = len(std)
        r = math.exp(-1.0 / (self.time_constant_s * fps))
        a1, a2 = 2 * r, -r * r
        I = np.eye(p)
        F = np.block([[a1 * I, a2 * I], [I, np.zeros((p, p))]])
        sw = self.innovation * std * (REF_FPS / fps) ** 1.5
        W = np.zeros((2 * p, 2 * p))
        W[:p, :p] = np.diag(sw ** 2)
        # stationary covariance of [x_t, x_{t-1}] of an AR(2): var, lag-1 covariance
        var = sw ** 2 * (1 - a2) / ((1 + a2) * ((1 - a2) ** 2 - a1 ** 2))
        cov1 = var * a1 / (1 - a2)
        C0 = np.block([[np.diag(var), np.diag(cov1)], [np.diag(cov1), np.diag(var)]])
        return F, W, C0


@dataclass(frozen=True)
class Decoder:
    """How the interpreter turns the received frames into P at every frame.

    kind: "eq2" (per frame) or "kalman"; fill (eq2 only): "hold" or "linear" for skipped frames;
    lag (kalman only): 0 causal filter, L > 0 fixed-lag smoother, None whole-stream RTS.
    """
    kind: str = "eq2"
    fill: str = "hold"
    lag: int | None = 0
    dynamics: Dynamics = Dynamics()

    def __post_init__(self):
        if self.kind not in ("eq2", "kalman"):
            raise FapError(f"decoder kind must be 'eq2' or 'kalman', got {self.kind!r}")
        if self.fill not in ("hold", "linear"):
            raise FapError(f"fill must be 'hold' or 'linear', got {self.fill!r}")
        if self.lag is not None and (int(self.lag) != self.lag or self.lag < 0):
            raise FapError(f"lag must be None or an integer >= 0, got {self.lag!r}")

    @property
    def name(self) -> str:
        if self.kind == "eq2":
            return f"eq. 2, skipped frames {'held' if self.fill == 'hold' else 'interpolated'}"
        if self.lag == 0:
            return "eq. 2 + causal Kalman filter"
        return "eq. 2 + RTS smoother" if self.lag is None else f"eq. 2 + fixed-lag smoother ({self.lag} frames)"

    def lookahead(self, frames: np.ndarray) -> int | None:
        """Frames of look-ahead the decoder needs on received frame numbers `frames` (None: the
        whole stream)."""
        if self.kind == "kalman":
            return None if self.lag is None else int(self.lag)
        if self.fill == "hold" or len(frames) < 2:
            return 0
        return int(np.diff(frames).max() - 1)


def quant_steps(stream: FapStream, intra: np.ndarray | None = None) -> np.ndarray:
    """(N, 68) quantiser step QP_k·fap_quant of each FAP, with fap_quant read back causally from
    the values received so far in the segment.

    Within a segment (an I plane and its P planes; `intra` (N,) bool, else the whole stream is one
    segment) every value of FAP k is a multiple of QP_k·fap_quant; at frame t the estimate is the
    gcd over the segment's FAPs of gcd(their values up to t) / QP_k (a multiple of fap_quant
    while every level received shares a factor; 1 while all are 0). Every FAP of the frame gets
    that step, those still at 0 included (their values lie anywhere within half a step of 0).
    """
    n = stream.n_frames
    intra = np.zeros(n, bool) if intra is None else np.asarray(intra, bool).copy()
    if n:
        intra[0] = True
    seg = np.cumsum(intra) - 1
    out = np.empty((n, N_FAPS))
    v = np.abs(np.where(stream.masks, stream.values, 0))
    for s in range(int(seg[-1]) + 1 if n else 0):
        rows = np.flatnonzero(seg == s)
        g = np.gcd.accumulate(v[rows], axis=0)                  # (T_s, 68) running gcd per FAP
        ok = (g > 0) & (g % _QP == 0)
        q = np.gcd.reduce(np.where(ok, g // _QP, 0), axis=1)    # (T_s,)
        out[rows] = _QP[None, :] * np.maximum(q, 1)[:, None]
    return out


def _fill(P: np.ndarray, frames: np.ndarray, grid: np.ndarray, fill: str) -> np.ndarray:
    """P (N, p) at received `frames` → (len(grid), p) at every frame of `grid`."""
    if fill == "linear":
        return np.stack([np.interp(grid, frames, P[:, j]) for j in range(P.shape[1])], 1)
    idx = np.searchsorted(frames, grid, side="right") - 1
    return P[np.maximum(idx, 0)]


def kalman_params(interp: Interpreter, stream: FapStream, steps: np.ndarray, grid: np.ndarray,
                  lag: int | None, dynamics: Dynamics, std: np.ndarray) -> np.ndarray:
    """(len(grid), p) P estimated at every frame number of `grid` from the received realised
    FAPs (noise from the quantiser steps `steps` (N, 68)), with the AR(2) prior; lag 0 filter,
    L fixed-lag, None RTS."""
    A = interp.A
    p = A.shape[1]
    F, W, C0 = dynamics.matrices(std, stream.fps)
    T = len(grid)
    pos = np.searchsorted(grid, stream.frames)
    obs = {int(t): i for t, i in zip(pos, range(stream.n_frames))}
    xs_f = np.zeros((T, 2 * p))
    Cs_f = np.zeros((T, 2 * p, 2 * p))
    xs_p = np.zeros((T, 2 * p))
    Cs_p = np.zeros((T, 2 * p, 2 * p))
    x, C = np.zeros(2 * p), C0.copy()
    for t in range(T):
        if t:
            x, C = F @ x, F @ C @ F.T + W
        xs_p[t], Cs_p[t] = x, C
        i = obs.get(t)
        if i is not None:
            cols = np.flatnonzero(stream.masks[i] & interp.realised)
            if len(cols):
                H = A[cols]                                     # (k, p), on x_t only
                R = steps[i, cols] ** 2 / 12.0 + 1.0 / 12.0
                S = H @ C[:p, :p] @ H.T + np.diag(R)
                K = np.linalg.solve(S, H @ C[:p, :]).T          # (2p, k)
                x = x + K @ (stream.values[i, cols] - H @ x[:p])
                C = C - K @ H @ C[:p, :]
                C = 0.5 * (C + C.T)
        xs_f[t], Cs_f[t] = x, C
    if lag == 0:
        out = xs_f[:, :p]
    elif lag is None:
        out = _rts(xs_f, Cs_f, xs_p, Cs_p, F, 0, T)[:, :p]
    else:
        out = np.empty((T, p))
        for t in range(T):
            e = min(T, t + lag + 1)
            out[t] = _rts(xs_f, Cs_f, xs_p, Cs_p, F, t, e)[0, :p]
    return out


def _rts(xf, Cf, xp, Cp, F, a, b):
    """RTS smoothed states (b − a, 2p) over frames a..b−1 from the filter's results."""
    xs = xf[a:b].copy()
    Cs = Cf[b - 1].copy()
    for t in range(b - 2, a - 1, -1):
        J = np.linalg.solve(Cp[t + 1].T, (Cf[t] @ F.T).T).T
        xs[t - a] = xf[t] + J @ (xs[t - a + 1] - xp[t + 1])
        Cs = Cf[t] + J @ (Cs - Cp[t + 1]) @ J.T
    return xs


def decode_params(interp: Interpreter, stream: FapStream, decoder: Decoder = Decoder(),
                  intra: np.ndarray | None = None, last_frame: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(frames (T,) every frame number from the first received to `last_frame` (default the last
    received), P (T, p)) of a decoded stream, by `decoder`."""
    if stream.n_frames == 0:
        raise FapError("no frame to interpret")
    last = int(stream.frames[-1]) if last_frame is None else int(last_frame)
    if last < stream.frames[-1]:
        raise FapError("last_frame is before the last received frame")
    grid = np.arange(int(stream.frames[0]), last + 1)
    if decoder.kind == "eq2":
        P = interp.params(stream.values, stream.masks)
        return grid, _fill(P, stream.frames, grid, decoder.fill)
    std = interp.clone.param_std
    P = kalman_params(interp, stream, quant_steps(stream, intra), grid, decoder.lag, decoder.dynamics, std)
    if interp.clamp:
        np.clip(P, interp.lo, interp.hi, out=P)
    return grid, P


def regenerated_stream(interp: Interpreter, frames: np.ndarray, P: np.ndarray, fps: float,
                       name: str = "") -> FapStream:
    """The integer stream of every FAP the clone realises, rint(A·P), at `frames` (T,)."""
    vals = np.rint(interp.regenerate(P)).astype(np.int64)
    n = len(frames)
    masks = np.broadcast_to(interp.realised, (n, N_FAPS))
    return FapStream(fps, frames, masks, np.where(masks, vals, 0), np.zeros((n, 4), np.int64),
                     np.zeros((n, 6), np.int64), name, "2.1")


def interpret_decoded(interp: Interpreter, stream: FapStream, decoder: Decoder = Decoder(),
                      intra: np.ndarray | None = None, last_frame: int | None = None) -> tuple[FapStream, np.ndarray]:
    """(stream of every realised FAP at every frame, P (T, p)): `decode_params` then regeneration.
    Unlike `Interpreter.interpret_stream`, FAPs the clone does not realise are not passed through."""
    frames, P = decode_params(interp, stream, decoder, intra, last_frame)
    return regenerated_stream(interp, frames, P, stream.fps, stream.name), P
