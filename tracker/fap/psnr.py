"""PSNR of FAPs (project choice, unconfirmed against Tekalp & Ostermann 2000).

Per FAP k over the N frames compared: PSNR_k = 10·log10((max F_k − min F_k)² / mean (F_k − F̂_k)²),
in FAP units, with the peak-to-peak range of the reference stream; the stream PSNR is the mean of
PSNR_k over the FAPs compared. FAPs compared: low-level FAPs the reference transmits in every
compared frame and whose reference range is non-zero. Frames compared: frame numbers present in
both streams. A FAP not transmitted by the test stream in a frame holds its last transmitted value
(0 before the first). An exact FAP counts as PSNR_CAP dB so that the mean stays finite.
"""
from __future__ import annotations

import numpy as np

from .errors import FapError
from .stream import FapStream

PSNR_CAP = 100.0


def held_values(s: FapStream) -> np.ndarray:
    """(N, 68) values with untransmitted entries holding the last transmitted value (0 before)."""
    idx = np.where(s.masks, np.arange(s.n_frames)[:, None], -1)
    idx = np.maximum.accumulate(idx, axis=0)
    vals = np.take_along_axis(s.values, np.maximum(idx, 0), axis=0)
    return np.where(idx >= 0, vals, 0)


def psnr_arrays(ref: np.ndarray, test: np.ndarray) -> np.ndarray:
    """(K,) PSNR in dB of test vs ref (N, K) per column (NaN where the reference range is 0)."""
    ref = np.asarray(ref, np.float64)
    test = np.asarray(test, np.float64)
    ptp = ref.max(0) - ref.min(0)
    mse = ((ref - test) ** 2).mean(0)
    with np.errstate(divide="ignore", invalid="ignore"):
        p = 10 * np.log10(ptp ** 2 / mse)
    p = np.where(mse == 0, PSNR_CAP, np.minimum(p, PSNR_CAP))
    return np.where(ptp > 0, p, np.nan)


def fap_psnr(ref: FapStream, test: FapStream, faps: list[int] | None = None) -> tuple[float, dict[int, float]]:
    """(mean PSNR dB, {FAP number: PSNR dB}) of test against ref (optionally only `faps`)."""
    common, ir, it = np.intersect1d(ref.frames, test.frames, return_indices=True)
    if len(common) == 0:
        raise FapError("the two FAP streams share no frame number")
    rm = ref.masks[ir]
    cand = np.flatnonzero(rm[:, 2:].all(0)) + 2
    if faps is not None:
        cand = np.intersect1d(cand, np.asarray(faps, int) - 1)
    rv = ref.values[ir][:, cand]
    tv = held_values(test)[it][:, cand]
    per = psnr_arrays(rv, tv)
    ok = np.isfinite(per)
    if not ok.any():
        raise FapError("no FAP with a non-zero range is transmitted in every compared frame")
    return float(per[ok].mean()), {int(c) + 1: float(v) for c, v in zip(cand[ok], per[ok])}
