"""Frame numbers of decoded .fba planes, across damage.

Within an unbroken run of planes the numbers are exact: each plane's skip_frames counts the frames
since the previous one. Across a loss (damage detected inside a segment, a segment skipped) they
are not counted on: the run after the loss is placed by the time codes of its I planes (seconds,
`int(frame // fps)` modulo 32 hours, as codec.py writes them). Each time code gives its plane's
second; the run's planes keep their exact relative numbers, so the run's first number must lie in
every I plane's second (shifted by its offset) and beyond the frames before. `place`:
- one number left: exact;
- several: the first of them (the start of the time-code second; exact when the first I plane
  after the loss starts its second, as the encoder's do with intra period = fps and neither a mask
  change nor a range overflow), flagged `estimated` and announced with the range it may lie in;
- a time code contradicting the numbers before it (undetected damage) starts a new run there;
  frames decoded before a loss that are numbered beyond the next run's time code are dropped.
Every loss is a warning counting the frame numbers missing.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .stream import VALUE_LIMIT

#: Time codes count seconds modulo 32 hours (5-bit hours).
TIME_WRAP = 32 * 3600


@dataclass
class Piece:
    """One decoded I plane and the P planes after it."""
    offset: int                  # byte offset of its segment's start code
    skip: int                    # skip_frames of the I plane
    tcode: int | None            # its time code (seconds modulo TIME_WRAP)
    rel: np.ndarray              # (n,) frame number − the I plane's
    masks: np.ndarray            # (n, 68)
    vals: np.ndarray             # (n, 68)
    vis: np.ndarray              # (n, 4)
    exp: np.ndarray              # (n, 6)
    fps: float
    after_loss: bool             # planes may have been lost before it


def second(f: int, fps: float) -> int:
    """The (unwrapped) time-code second of frame number f, as the encoder computes it."""
    return int(np.int64(f) // fps)


def second_span(T: int, fps: float) -> tuple[int, int]:
    """(first, last) frame numbers of second T."""
    a = max(0, math.floor(T * fps) - 1)
    while second(a, fps) < T:
        a += 1
    while a > 0 and second(a - 1, fps) >= T:
        a -= 1
    b = max(a, math.floor((T + 1) * fps))
    while b > a and second(b, fps) > T:
        b -= 1
    while second(b + 1, fps) <= T:
        b += 1
    return a, b


class _Run:
    """Pieces decoded without a loss between them: their planes are numbered first + rel."""

    def __init__(self, pieces: list[Piece]):
        self.pieces = pieces
        starts, base = [0], 0
        for prev, p in zip(pieces, pieces[1:]):
            base += int(prev.rel[-1]) + 1 + p.skip
            starts.append(base)
        self.starts = starts                       # relative number of each piece's I plane
        self.rel = np.concatenate([s + p.rel for s, p in zip(starts, pieces)])
        self.skip = pieces[0].skip
        self.after_loss = pieces[0].after_loss
        self.fps = pieces[0].fps
        self.offset = pieces[0].offset

    def candidates(self, lo: int, hi: int) -> tuple[int, int, int]:
        """(a, b, k): the first plane's numbers a..b within lo..hi allowed by the time codes of
        the pieces before piece k; k = len(pieces) when none conflicts."""
        a, b = lo, hi
        for k, (s, p) in enumerate(zip(self.starts, self.pieces)):
            if p.tcode is None:
                continue
            t_min = second(a + s, self.fps)
            T = p.tcode + TIME_WRAP * -(-(t_min - p.tcode) // TIME_WRAP)
            f0, f1 = second_span(T, self.fps)
            na, nb = max(a, f0 - s), min(b, f1 - s)
            if na > nb:
                return a, b, k
            a, b = na, nb
        return a, b, len(self.pieces)

    def split(self, k: int) -> tuple["_Run", "_Run"]:
        """(pieces before k, pieces from k on as a run after a loss)."""
        tail = [replace(self.pieces[k], after_loss=True)] + self.pieces[k + 1:]
        return _Run(self.pieces[:k]), _Run(tail)


def _runs(pieces: list[Piece]) -> list[_Run]:
    groups: list[list[Piece]] = []
    for p in pieces:
        if groups and not p.after_loss:
            groups[-1].append(p)
        else:
            groups.append([p])
    return [_Run(g) for g in groups]


def place(pieces: list[Piece], warnings: list[str]) -> tuple[np.ndarray, np.ndarray, int]:
    """(frame numbers (N,) of the pieces' planes in order, −1 where dropped; estimated (N,) bool;
    frame numbers missing after losses). Appends what it did to `warnings` (module docstring)."""
    queue = _runs(pieces)
    done: list[tuple[np.ndarray, np.ndarray]] = []
    lost = 0
    while queue:
        run = queue.pop(0)
        last = _last(done)
        if not run.after_loss:
            a, b, k = run.candidates(last + 1 + run.skip, last + 1 + run.skip)
            if k == 0:
                warnings.append(f"byte {run.offset}: the time code contradicts the frame number "
                                "(undetected damage); numbering from the time code")
                queue.insert(0, _Run([replace(run.pieces[0], after_loss=True)] + run.pieces[1:]))
                continue
        else:
            a, b, k = run.candidates(last + 1 + run.skip, VALUE_LIMIT)
            if k == 0:
                n = _drop_from(done, run.candidates(0, VALUE_LIMIT)[0])
                warnings.append(f"byte {run.offset}: {n} frames decoded before it are numbered "
                                "beyond its time code (undetected damage) and were dropped")
                last = _last(done)
                a, b, k = run.candidates(last + 1, VALUE_LIMIT)
        if 0 < k < len(run.pieces):
            warnings.append(f"byte {run.pieces[k].offset}: the time code contradicts the frame "
                            "numbers before it (undetected damage); numbering from the time codes")
            run, tail = run.split(k)
            queue.insert(0, tail)
        exact = a == b or not run.after_loss
        if run.after_loss:
            gap = a - last - 1
            lost += gap
            if not exact:
                warnings.append(f"{len(run.rel)} frames after the damage are numbered from {a}, an "
                                f"estimate: their time codes allow a start anywhere in {a}..{b} "
                                f"(frame numbers missing: {gap} to {b - last - 1})")
            elif gap:
                warnings.append(f"frames {last + 1}..{a - 1} missing after the damage ({gap} frame "
                                f"numbers); numbering resumes at {a}, from the time codes")
            else:
                warnings.append(f"no frame missing after the damage; numbering resumes at {a}")
        f = a + run.rel
        over = f > VALUE_LIMIT
        if over.any():
            warnings.append(f"{int(over.sum())} frames numbered beyond {VALUE_LIMIT} were dropped")
            f = np.where(over, -1, f)
        done.append((f, np.full(len(f), not exact)))
    return np.concatenate([f for f, _ in done]), np.concatenate([e for _, e in done]), lost


def _last(done) -> int:
    for f, _ in reversed(done):
        kept = f[f >= 0]
        if len(kept):
            return int(kept[-1])
    return -1


def _drop_from(done, first: int) -> int:
    """Drop (−1) the frames numbered ≥ first; returns how many."""
    n = 0
    for f, _ in done:
        sel = f >= first
        n += int(sel.sum())
        f[sel] = -1
    return n
