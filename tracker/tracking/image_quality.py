"""How well an image can show the lips at all: the mouth's contrast over the image's own noise.

A frame whose mouth region is faint against the pixel noise (low light: ×0.3 light and sensor
noise) cannot confirm the lip gap the detector reads, however well the fit explains the pixels:
MediaPipe reads such a mouth 2–4 mm too open, the photometric fit follows it, and neither the
fit's residual scale (which holds the model mismatch too) nor a check against the clip's own
history (a uniformly dark clip is its own norm) sees it. `mouth_snr` measures it on the frame
itself, from the detector's landmarks, independently of the face's size (both terms are per
pixel), so a small but clean face is not flagged for being small (docs/real_video.md, "Never `ok`
with a wrong gap").
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from render.shading import to_grey
from tracker.landmarks.topology import FACE_OVAL, OUTER_LIP_LOWER, OUTER_LIP_UPPER

#: Immerkær's noise kernel: the difference of two Laplacians, blind to linear ramps; on white
#: noise of σ its response has σ·‖kernel‖ = 6σ.
NOISE_KERNEL = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)
#: MAD → σ of a Gaussian.
MAD_SIGMA = 1.4826


@dataclass(frozen=True)
class MouthSNR:
    """noise: the robust pixel-noise σ over the face (grey levels, 0–255 luma); contrast: the 10–90 %
    grey-level range of the mouth region (grey levels); snr: contrast / noise (inf without noise)."""

    noise: float
    contrast: float
    snr: float


def noise_sigma(grey: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Robust σ of the pixel noise of an (H, W) grey image (its units), over the non-zero pixels of
    `mask` (default all): 1.4826 × the median |response| of `NOISE_KERNEL` / 6 (Immerkær 1996 with
    the median: edges and texture, a minority of the pixels, do not count). NaN without pixels."""
    g = np.asarray(grey, np.float32)
    r = np.abs(cv2.filter2D(g, -1, NOISE_KERNEL, borderType=cv2.BORDER_REFLECT))
    m = np.ones(g.shape, bool) if mask is None else np.asarray(mask, bool).copy()
    m[:1], m[-1:], m[:, :1], m[:, -1:] = False, False, False, False     # the border's response is not noise
    return float(MAD_SIGMA * np.median(r[m]) / 6.0) if m.any() else float("nan")


def mouth_snr(image: np.ndarray, landmarks: np.ndarray) -> MouthSNR:
    """The mouth's contrast over the face's pixel noise in one frame.

    Args:
        image: (H, W, 3) BGR uint8 frame (as video readers give).
        landmarks: (478, ≥2) detector landmarks of that frame, pixels.
    Returns:
        MouthSNR: noise over the face oval (`noise_sigma`, luma ×255); contrast over the box of the
        outer lips widened 10 % each side and 30 % up and down (lips, the skin round them, the mouth
        opening); NaN fields when the face is outside the image.
    """
    p = np.asarray(landmarks, np.float64)[:, :2]
    H, W = image.shape[:2]
    oval = np.round(p[list(FACE_OVAL)]).astype(np.int32)
    lips = p[list(OUTER_LIP_UPPER + OUTER_LIP_LOWER)]
    (lx0, ly0), (lx1, ly1) = lips.min(0), lips.max(0)
    w, h = lx1 - lx0, ly1 - ly0
    box = (np.floor([lx0 - 0.1 * w, ly0 - 0.3 * h]), np.ceil([lx1 + 0.1 * w, ly1 + 0.3 * h]))
    # the face's box (with the mouth's), the only pixels converted and filtered
    x0, y0 = np.clip(np.minimum(oval.min(0) - 2, box[0]), 0, [W, H]).astype(int)
    x1, y1 = np.clip(np.maximum(oval.max(0) + 3, box[1]), 0, [W, H]).astype(int)
    if x1 - x0 < 3 or y1 - y0 < 3:
        return MouthSNR(float("nan"), float("nan"), float("nan"))
    g = to_grey(image[y0:y1, x0:x1], bgr=True)[..., 0] * 255.0
    mask = np.zeros(g.shape, np.uint8)
    cv2.fillPoly(mask, [oval - [x0, y0]], 1)
    noise = noise_sigma(g, mask)
    bx0, by0 = np.clip(box[0], [x0, y0], [x1, y1]).astype(int) - [x0, y0]
    bx1, by1 = np.clip(box[1], [x0, y0], [x1, y1]).astype(int) - [x0, y0]
    mouth = g[by0:by1, bx0:bx1]
    if mouth.size < 4 or not np.isfinite(noise):
        return MouthSNR(noise, float("nan"), float("nan"))
    lo, hi = np.percentile(mouth, [10, 90])
    contrast = float(hi - lo)
    return MouthSNR(noise, contrast, contrast / noise if noise > 0 else float("inf"))
