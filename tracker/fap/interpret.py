"""Model-based interpretation of received FAPs (eq. 2 of the paper) and FAP regeneration.

For the received FAPs the clone realises (mask m), P = argmin ‖A_m·P − f_m‖², i.e.
P = (A_mᵀA_m)⁻¹A_mᵀ f_m with A the clone's FAP-scaled model (convert.fap_matrix). When the subset
is under-determined (fewer rows than parameters) or ill-conditioned (σ_min/σ_max < 1/cond_max),
a Tikhonov term λ‖P − P_prior‖² with λ = (σ_max/cond_max)² is added. The linear solver
(G, c): P = G·f_m + c is cached per mask. P is clamped to the clone's parameter ranges (widened
by `margin` of their span), then every FAP the clone realises is regenerated as A·P; received FAPs
the clone does not realise (head rotation, eyebrows, FAP 1/2, …) pass through unchanged.

Cross-clone: a stream made with clone A is interpreted by clone B simply with B's Interpreter
(B's FAPU are in B's A matrix).
"""
from __future__ import annotations

import numpy as np

from .convert import REALISED_TOL, fap_matrix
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
        lo, hi = clone.param_ranges[:, 0], clone.param_ranges[:, 1]
        span = hi - lo
        self.lo, self.hi = lo - margin * span, hi + margin * span
        self.clamp = clamp
        self._cache: dict[bytes, tuple[np.ndarray, np.ndarray, np.ndarray, bool]] = {}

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

    def params(self, values: np.ndarray, masks: np.ndarray) -> np.ndarray:
        """P (N, p) from FAP values (N, 68) and masks (68,) or (N, 68) bool."""
        values = np.atleast_2d(np.asarray(values, np.float64))
        if values.shape[-1] != N_FAPS:
            raise FapError(f"FAP values must have shape (N, 68), got {values.shape}")
        masks = np.asarray(masks, bool)
        n = len(values)
        P = np.empty((n, self.A.shape[1]))
        if masks.ndim == 1 or (masks == masks[0]).all():
            groups = [(masks if masks.ndim == 1 else masks[0], slice(None))]
        else:
            uniq, inv = np.unique(masks, axis=0, return_inverse=True)
            groups = [(u, np.flatnonzero(inv.reshape(-1) == i)) for i, u in enumerate(uniq)]
        for mask, idx in groups:
            cols, G, c, _ = self.solver(mask)
            P[idx] = values[idx][:, cols] @ G.T + c
        if self.clamp:
            np.clip(P, self.lo, self.hi, out=P)
        return P

    def regenerate(self, P: np.ndarray) -> np.ndarray:
        """(N, 68) float FAPs A·P (zero where not realised)."""
        return np.atleast_2d(P) @ self.A.T

    def interpret(self, values: np.ndarray, masks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(P (N, p), regenerated FAPs (N, 68) float: realised ones from P, others passed through)."""
        P = self.params(values, masks)
        out = self.regenerate(P)
        masks = np.asarray(masks, bool)
        values = np.asarray(values, np.float64)
        if masks.ndim == 1:
            keep = np.flatnonzero(masks & ~self.realised)
            out[:, keep] = values[:, keep]
        else:
            keep = masks & ~self.realised
            out[keep] = values[keep]
        return P, out

    def interpret_stream(self, stream: FapStream) -> tuple[FapStream, np.ndarray]:
        """Interpret an integer stream; returns (stream with every realised FAP regenerated, P)."""
        P, out = self.interpret(stream.values, stream.masks)
        masks = stream.masks | self.realised
        vals = np.where(masks, np.rint(out), 0).astype(np.int64)
        return FapStream(stream.fps, stream.frames, masks, vals, stream.viseme, stream.expression,
                         stream.name, "2.1"), P
