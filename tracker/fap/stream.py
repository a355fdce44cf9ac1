"""FapStream: a FAP sequence in memory (what .fap files and .fba bitstreams hold).

Arrays are indexed by frame and by FAP number − 1 (column 0 = FAP 1 … column 67 = FAP 68):
    frames: (N,) int64 frame numbers, strictly increasing, ≥ 0.
    masks: (N, 68) bool, FAPs transmitted in each frame.
    values: (N, 68) int64 low-level FAP values in FAP units (0 where not transmitted; columns 0
        and 1 are unused, the high-level FAPs live in `viseme` and `expression`).
    viseme: (N, 4) int64 (select1, select2, blend, def); expression: (N, 6) int64 (select1,
        intensity1, select2, intensity2, init_face, def), meaningful where FAP 1 / 2 is masked.

Values outside the standard's ranges (high-level fields outside VISEME_MAX / EXPRESSION_MAX, a
low-level FAP beyond the largest coding range, ±31·60·QP) are kept as they are: real files carry
them. `out_of_range` counts them per field (readers warn with it); the .fba encoder clamps them.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import FapError
from .tables import EXPRESSION_FIELDS, EXPRESSION_MAX, FAPS, N_FAPS, VISEME_FIELDS, VISEME_MAX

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
    """FapError unless fps > 0, frame numbers increase and every value fits in ±VALUE_LIMIT."""
    if not (np.isfinite(s.fps) and 0 < s.fps < 1e6):
        raise FapError(f"frame rate must be positive, got {s.fps}")
    if s.n_frames and (s.frames[0] < 0 or np.any(np.diff(s.frames) <= 0)):
        raise FapError("frame numbers must be >= 0 and strictly increasing")
    if s.n_frames and s.frames[-1] > VALUE_LIMIT:
        raise FapError(f"frame numbers must fit in {VALUE_LIMIT}")
    for arr in (s.values, s.viseme, s.expression):
        if np.any(np.abs(arr) > VALUE_LIMIT):
            raise FapError(f"FAP values must fit in ±{VALUE_LIMIT}")


#: Largest |value| of each low-level FAP in the standard's largest coding range (31·60·QP).
FAP_LIMIT = np.array([0, 0] + [31 * 60 * f.qp for f in FAPS[2:]], np.int64)


def out_of_range(s: FapStream) -> dict[str, tuple[int, str]]:
    """{field: (count, range)} of the transmitted values outside the standard's ranges: FAP 1/2
    fields (VISEME_MAX, EXPRESSION_MAX; minimum 0) and low-level FAPs beyond ±FAP_LIMIT."""
    out = {}
    for arr, tops, names, col in ((s.viseme, VISEME_MAX, VISEME_FIELDS, 0),
                                  (s.expression, EXPRESSION_MAX, EXPRESSION_FIELDS, 1)):
        bad = ((arr < 0) | (arr > np.array(tops))) & s.masks[:, col:col + 1]
        for j in np.flatnonzero(bad.any(0)):
            out[names[j]] = (int(bad[:, j].sum()), f"0..{tops[j]}")
    bad = (np.abs(s.values) > FAP_LIMIT) & s.masks
    for c in np.flatnonzero(bad[:, 2:].any(0)) + 2:
        out[f"FAP {c + 1} ({FAPS[c].name})"] = (int(bad[:, c].sum()), f"±{FAP_LIMIT[c]}")
    return out


def range_warnings(s: FapStream) -> list[str]:
    """[] or one line counting, per field, the values outside the standard's range (`out_of_range`)."""
    bad = out_of_range(s)
    if not bad:
        return []
    return [f"{sum(n for n, _ in bad.values())} values outside the standard's ranges, read as they "
            "are: " + ", ".join(f"{k} {n} (range {r})" for k, (n, r) in bad.items())]
