"""Model-based interpretation of received FAPs (eq. 2 of the paper) and FAP regeneration.

For the received FAPs the clone realises (mask m), P = argmin ‖A_m·P − f_m‖², i.e.
P = (A_mᵀA_m)⁻¹A_mᵀ f_m with A the clone's FAP-scaled model (convert.fap_matrix). When the subset
is under-determined (fewer rows than parameters) or ill-conditioned (σ_min/σ_max < 1/cond_max),
a Tikhonov term λ‖P − P_prior‖² with λ = (σ_max/cond_max)² is added. The linear solver
(G, c): P = G·f_m + c is cached per mask. P is clamped to the clone's parameter ranges (widened
by `margin` of their span), then every FAP the clone realises is regenerated as A·P; received FAPs
the clone does not realise (head rotation, eyebrows, FAP 1/2, …) pass through unchanged.

Batches: frames are grouped by mask (`_groups`: runs of equal masks, else np.unique), and each
group is one pass of `_solve_rows` (numba): P = F_m·Gᵀ + c, the clamp, A·P and the pass-through
fused per frame, i.e. the two matrix products of the group without their (N, 68) intermediates
(BLAS on these tall, 6-column products was 3 times slower, and multithreaded on shared cores).

Cross-clone: a stream made with clone A is interpreted by clone B simply with B's Interpreter
(B's FAPU are in B's A matrix).
"""
from __future__ import annotations

import numba
import numpy as np

from .params import REALISED_TOL, fap_matrix, param_bounds
from .errors import FapError
from .stream import FapStream
from .tables import N_FAPS


class Interpreter:
    """Interprets FAPs with one clone; vectorised over frames."""

    def __init__(self, clone, prior: np.ndarray | None = None, cond_max: float = 1e3,
                 clamp: bool = True, margin: float = 0.0):
        self.clone = clone
        A = fap_matrix(clone)
        self.realised = np.abs(A).max(1) > REALISED_TOL
        self.A = A * self.realised[:, None]
        p = clone.n_params
        self.prior = np.zeros(p) if prior is None else np.asarray(prior, np.float64).reshape(p)
        self.cond_max = float(cond_max)
        self.lo, self.hi = param_bounds(clone, margin)
        self.clamp = clamp
        self._cache: dict[bytes, tuple[np.ndarray, np.ndarray, np.ndarray, bool]] = {}
        self._full: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

    def solver(self, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """(cols, G (p, k), c (p,), regularised) for received mask (68,) bool: P = G·f[cols] + c."""
        m = np.asarray(mask, bool) & self.realised
        key = m.tobytes()
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        cols = np.flatnonzero(m)
        Am = self.A[cols]
        p = self.A.shape[1]
        if len(cols) == 0:
            out = (cols, np.zeros((p, 0)), self.prior.copy(), True)
        else:
            s = np.linalg.svd(Am, compute_uv=False)
            reg = len(cols) < p or s[-1] < s[0] / self.cond_max
            if reg:
                lam = (s[0] / self.cond_max) ** 2
                H = np.linalg.inv(Am.T @ Am + lam * np.eye(p))
                out = (cols, H @ Am.T, lam * H @ self.prior, True)
            else:
                out = (cols, np.linalg.pinv(Am), np.zeros(p), False)
        self._cache[key] = out
        return out

    @staticmethod
    def _groups(masks: np.ndarray) -> list[tuple[np.ndarray, np.ndarray | None]]:
        """[(mask, frame indices or None for all)] of the distinct masks of masks (68,)/(N, 68)."""
        if masks.ndim == 1:
            return [(masks, None)]
        change = np.flatnonzero((masks[1:] != masks[:-1]).any(1)) + 1
        if len(change) == 0:
            return [(masks[0], None)]
        if len(change) < 64:
            starts = np.concatenate([[0], change, [len(masks)]])
            runs: dict[bytes, list] = {}
            for a, b in zip(starts[:-1], starts[1:]):
                runs.setdefault(masks[a].tobytes(), [masks[a]]).append(np.arange(a, b))
            return [(r[0], np.concatenate(r[1:])) for r in runs.values()]
        uniq, inv = np.unique(masks, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        order = np.argsort(inv, kind="stable")
        bounds = np.searchsorted(inv[order], np.arange(len(uniq) + 1))
        return [(u, order[bounds[i]:bounds[i + 1]]) for i, u in enumerate(uniq)]

    def _run(self, values, masks, regenerate: bool):
        values = np.ascontiguousarray(np.atleast_2d(np.asarray(values, np.float64)))
        if values.ndim != 2 or values.shape[-1] != N_FAPS:
            raise FapError(f"FAP values must have shape (N, 68), got {values.shape}")
        masks = np.asarray(masks, bool)
        n, p = len(values), self.A.shape[1]
        P = np.empty((n, p))
        out = np.empty((n if regenerate else 0, N_FAPS))
        real = np.flatnonzero(self.realised)
        for mask, idx in self._groups(masks):
            cols, G, c, _ = self.solver(mask)
            rows = np.arange(n) if idx is None else idx
            keep = np.flatnonzero(mask & ~self.realised)
            _solve_rows(values, rows, cols, np.ascontiguousarray(G.T), c, self.lo, self.hi,
                        self.clamp, self.A, real, keep, P, out)
        return P, out

    def params(self, values: np.ndarray, masks: np.ndarray) -> np.ndarray:
        """P (N, p) from FAP values (N, 68) and masks (68,) or (N, 68) bool."""
        return self._run(values, masks, False)[0]

    def regenerate(self, P: np.ndarray) -> np.ndarray:
        """(N, 68) float FAPs A·P (zero where not realised)."""
        return np.atleast_2d(P) @ self.A.T

    def interpret(self, values: np.ndarray, masks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(P (N, p), regenerated FAPs (N, 68) float: realised ones from P, others passed through)."""
        return self._run(values, masks, True)

    def interpret_stream(self, stream: FapStream) -> tuple[FapStream, np.ndarray]:
        """Interpret an integer stream; returns (stream with every realised FAP regenerated, P)."""
        P, out = self.interpret(stream.values, stream.masks)
        masks = stream.masks | self.realised
        vals = np.where(masks, np.rint(out), 0).astype(np.int64)
        return FapStream(stream.fps, stream.frames, masks, vals, stream.viseme, stream.expression,
                         stream.name, "2.1"), P


@numba.njit(cache=True, nogil=True)
def _solve_rows(values, rows, cols, Gt, c, lo, hi, clamp, A, real, keep, P, out):
    """For each frame i in rows: P[i] = Σ_k values[i, cols[k]]·Gt[k] + c, clamped to lo..hi if
    clamp; if out has rows, out[i] = A·P[i] on the realised FAPs `real`, values[i] on `keep`,
    0 elsewhere."""
    p = len(c)
    regen = out.shape[0] > 0
    for i in rows:
        for j in range(p):
            P[i, j] = c[j]
        for k in range(len(cols)):
            v = values[i, cols[k]]
            for j in range(p):
                P[i, j] += v * Gt[k, j]
        if clamp:
            for j in range(p):
                P[i, j] = min(max(P[i, j], lo[j]), hi[j])
        if regen:
            for f in range(out.shape[1]):
                out[i, f] = 0.0
            for r in real:
                acc = 0.0
                for j in range(p):
                    acc += A[r, j] * P[i, j]
                out[i, r] = acc
            for f in keep:
                out[i, f] = values[i, f]
