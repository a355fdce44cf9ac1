"""FapStream: a FAP sequence in memory (what .fap files and .fba bitstreams hold).

Arrays are indexed by frame and by FAP number − 1 (column 0 = FAP 1 … column 67 = FAP 68):
    frames: (N,) int64 frame numbers, strictly increasing, ≥ 0.
    masks: (N, 68) bool, FAPs transmitted in each frame.
    values: (N, 68) int64 low-level FAP values in FAP units (0 where not transmitted; columns 0
        and 1 are unused, the high-level FAPs live in `viseme` and `expression`).
    viseme: (N, 4) int64 (select1, select2, blend, def); expression: (N, 6) int64 (select1,
        intensity1, select2, intensity2, init_face, def), meaningful where FAP 1 / 2 is masked.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import FapError
from .tables import EXPRESSION_MAX, N_FAPS, VISEME_MAX

#: Largest |value| a stream may hold (the .fba codec's own limit is lower: 1860·QP).
VALUE_LIMIT = 2 ** 31 - 1


@dataclass(eq=False)
class FapStream:
    fps: float
    frames: np.ndarray
    masks: np.ndarray
    values: np.ndarray
    viseme: np.ndarray
    expression: np.ndarray
    name: str = ""
    version: str = "2.1"
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        self.frames = np.asarray(self.frames, dtype=np.int64).reshape(-1)
        n = len(self.frames)
        self.masks = np.asarray(self.masks, dtype=bool).reshape(n, N_FAPS)
        self.values = np.asarray(self.values, dtype=np.int64).reshape(n, N_FAPS)
        self.viseme = np.asarray(self.viseme, dtype=np.int64).reshape(n, 4)
        self.expression = np.asarray(self.expression, dtype=np.int64).reshape(n, 6)
        validate(self)

    @property
    def n_frames(self) -> int:
        return len(self.frames)

    @property
    def active(self) -> list[int]:
        """FAP numbers transmitted in at least one frame."""
        return [int(k) + 1 for k in np.flatnonzero(self.masks.any(0))]

    def mask_changes(self) -> list[int]:
        """Frame indices (not numbers) where the mask differs from the previous frame's."""
        if self.n_frames < 2:
            return []
        return [int(i) + 1 for i in np.flatnonzero((self.masks[1:] != self.masks[:-1]).any(1))]

    def same_as(self, other: "FapStream") -> bool:
        """True when both streams hold the same frames, masks and transmitted values."""
        if self.n_frames != other.n_frames or not np.array_equal(self.frames, other.frames):
            return False
        if not np.array_equal(self.masks, other.masks):
            return False
        m = self.masks
        return (np.array_equal(self.values * m, other.values * m)
                and np.array_equal(self.viseme[m[:, 0]], other.viseme[m[:, 0]])
                and np.array_equal(self.expression[m[:, 1]], other.expression[m[:, 1]]))


def validate(s: FapStream) -> None:
    """FapError unless fps > 0, frame numbers increase, values fit and high-level fields are in range."""
    if not (np.isfinite(s.fps) and 0 < s.fps < 1e6):
        raise FapError(f"frame rate must be positive, got {s.fps}")
    if s.n_frames and (s.frames[0] < 0 or np.any(np.diff(s.frames) <= 0)):
        raise FapError("frame numbers must be >= 0 and strictly increasing")
    if np.any(np.abs(s.values) > VALUE_LIMIT):
        raise FapError(f"FAP values must fit in ±{VALUE_LIMIT}")
    for arr, top, col, what in ((s.viseme, VISEME_MAX, 0, "viseme"),
                                (s.expression, EXPRESSION_MAX, 1, "expression")):
        rows = arr[s.masks[:, col]]
        bad = (rows < 0) | (rows > np.array(top))
        if bad.any():
            i, j = np.argwhere(bad)[0]
            raise FapError(f"{what} field {j + 1} must be in 0..{top[j]}, got {rows[i, j]}")
