"""Frame numbers of decoded .fba planes, across damage.

Within a run of planes decoded without a loss the numbers are exact: each plane's skip_frames
counts the frames since the previous one. Across a loss they are not counted on: the run after it
is placed by the time codes of its I planes (seconds, `int(frame // fps)` modulo 32 hours, as
codec.py writes them). Each time code gives its plane's second; the run's planes keep their exact
relative numbers, so the run's first number must lie in every I plane's second (shifted by its
offset) and after the confirmed frames before it. `place`:
- one number left: exact;
- several: the first of them, flagged `estimated` (the start of the time-code second: exact when
  the first I plane after the loss starts its second, as the encoder's I planes do with intra
  period = fps and neither a mask change nor a range overflow), the range in the warning;
- the P planes decoded from a segment before damage was detected in it are kept but flagged
  `unconfirmed` (the damage may lie before the point where it was detected: their numbers and
  values may be wrong), are not used to place what follows, and are dropped where they collide
  with it;
- a whole segment missing (start code included) shows only in the time codes: an I plane whose
  time code is later than its counted number starts a run placed by its time codes (unless the
  next I plane's time code agrees with the count: then that one time code is damaged); a time code
  earlier than the confirmed frames before it is damaged itself, and is not used.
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
    damaged: bool = False        # damage was detected after its planes (P planes unconfirmed)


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

    def candidates(self, lo: int, hi: int) -> tuple[int, int, int, bool]:
        """(a, b, k, early): the first plane's numbers a..b within lo..hi allowed by the time codes
        of the pieces before piece k; k = len(pieces) when none conflicts, else early tells
        whether piece k's time code is earlier than a..b allows (else later)."""
        a, b = lo, hi
        for k, (s, p) in enumerate(zip(self.starts, self.pieces)):
            if p.tcode is None:
                continue
            t_min = second(a + s, self.fps)
            T = p.tcode + TIME_WRAP * round((t_min - p.tcode) / TIME_WRAP)
            f0, f1 = second_span(T, self.fps)
            na, nb = max(a, f0 - s), min(b, f1 - s)
            if na > nb:
                return a, b, k, f1 - s < a
            a, b = na, nb
        return a, b, len(self.pieces), False

    def split(self, k: int) -> tuple["_Run", "_Run"]:
        """(pieces before k, pieces from k on as a run after a loss)."""
        tail = [replace(self.pieces[k], after_loss=True)] + self.pieces[k + 1:]
        return _Run(self.pieces[:k]), _Run(tail)

    def unconfirmed(self) -> np.ndarray:
        """(n,) bool: P planes of pieces after which damage was detected."""
        return np.concatenate([np.full(len(p.rel), p.damaged) & (p.rel > 0) for p in self.pieces])


def _runs(pieces: list[Piece]) -> list[_Run]:
    groups: list[list[Piece]] = []
    for p in pieces:
        if groups and not p.after_loss:
            groups[-1].append(p)
        else:
            groups.append([p])
    return [_Run(g) for g in groups]


@dataclass
class _Placed:
    frames: np.ndarray       # (n,) numbers, −1 dropped
    estimated: np.ndarray    # (n,) bool
    unconfirmed: np.ndarray  # (n,) bool
    offset: int


def place(pieces: list[Piece], warnings: list[str]):
    """(frame numbers (N,) of the pieces' planes in order, −1 where dropped; estimated (N,) bool;
    unconfirmed (N,) bool; frame numbers missing after losses). Appends what it did to
    `warnings` (module docstring)."""
    queue = _runs(pieces)
    done: list[_Placed] = []
    lost = 0
    while queue:
        run = queue.pop(0)
        sure = _last(done, confirmed=True)
        if not run.after_loss:
            first = _last(done) + 1 + run.skip
            a, b, k, early = run.candidates(first, first)
            if k == 0 and not early and _conflict_free(run, first) > 1:
                warnings.append(f"byte {run.offset}: the time code is later than the counted frame "
                                f"number {first}, unlike the next one (damaged?); it is not used")
                a = b = first
                k = _conflict_free(run, first)
            elif k == 0 and not early:               # a whole segment lost before it
                queue.insert(0, _Run([replace(run.pieces[0], after_loss=True)] + run.pieces[1:]))
                warnings.append(f"byte {run.offset}: the time code is later than the counted frame "
                                f"number {first}: frames were lost before it (a whole segment?)")
                continue
            if k == 0:
                warnings.append(f"byte {run.offset}: the time code is earlier than the frame number "
                                f"{first} counted to it (damaged?); the time code is not used")
                a = b = first
                k = _conflict_free(run, first)
        else:
            lo = sure + 1 + run.skip
            a, b, k, early = run.candidates(lo, VALUE_LIMIT)
            if k == 0:                               # earlier than the confirmed frames before it
                warnings.append(f"byte {run.offset}: the time code is earlier than the frames "
                                "before it (damaged?); the time code is not used")
                a, b = lo, VALUE_LIMIT
                k = _conflict_free(run, lo)
        if k < len(run.pieces):
            warnings.append(f"byte {run.pieces[k].offset}: the time code contradicts the frame "
                            "numbers counted to it (damage or a lost segment); numbering from the "
                            "time codes")
            run, tail = run.split(k)
            queue.insert(0, tail)
        if run.after_loss:
            lost += _announce(run, a, b, _last(done), warnings)
        f = a + run.rel
        over = f > VALUE_LIMIT
        if over.any():
            warnings.append(f"{int(over.sum())} frames numbered beyond {VALUE_LIMIT} were dropped")
            f = np.where(over, -1, f)
        dropped, where = _drop_unconfirmed(done, int(f[f >= 0][0]) if (f >= 0).any() else VALUE_LIMIT)
        if dropped:
            warnings.append(f"{dropped} frames decoded before the damage in the segment at byte "
                            f"{where} collide with the numbers after it and were dropped")
        unconf = run.unconfirmed()
        done.append(_Placed(f, np.full(len(f), a != b), unconf, run.offset))
    return (np.concatenate([p.frames for p in done]), np.concatenate([p.estimated for p in done]),
            np.concatenate([p.unconfirmed for p in done]), lost)


def _conflict_free(run: _Run, first: int) -> int:
    """Index of the first piece after the first whose time code contradicts numbering from first."""
    if len(run.pieces) == 1:
        return 1
    k = _Run(run.pieces[1:]).candidates(first + run.starts[1], first + run.starts[1])[2]
    return k + 1


def _announce(run: _Run, a: int, b: int, last: int, warnings: list[str]) -> int:
    """Warn where a run after a loss was placed; returns the frame numbers missing before it."""
    gap = max(0, a - last - 1)
    if a != b:
        top = "?" if b >= VALUE_LIMIT else b
        warnings.append(f"{len(run.rel)} frames after the damage are numbered from {a}, an "
                        f"estimate: their time codes allow a start anywhere in {a}..{top} "
                        f"({gap} or more frame numbers missing before them)")
    elif gap:
        warnings.append(f"frames {last + 1}..{a - 1} missing after the damage ({gap} frame "
                        f"numbers); numbering resumes at {a}, from the time codes")
    else:
        warnings.append(f"no frame missing after the damage; numbering resumes at {a}")
    return gap


def _last(done: list[_Placed], confirmed: bool = False) -> int:
    for p in reversed(done):
        sel = p.frames >= 0
        if confirmed:
            sel &= ~p.unconfirmed
        kept = p.frames[sel]
        if len(kept):
            return int(kept[-1])
    return -1


def _drop_unconfirmed(done: list[_Placed], first: int) -> tuple[int, int]:
    """Drop (−1) the unconfirmed frames numbered ≥ first; (how many, offset of their segment)."""
    n, where = 0, -1
    for p in done:
        sel = p.unconfirmed & (p.frames >= first)
        if sel.any():
            n += int(sel.sum())
            p.frames[sel] = -1
            where = p.offset
    return n, where
