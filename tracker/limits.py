"""The library's limits on its parameters, in one place (issue 20 item 3), like kornia's
`core/check.py`: each bound is a constant here, the library checks its arguments with it and raises
`ParameterError` naming the *parameter* (`fov_deg must be a number in [5, 170], got 1`), and the
command line builds its argparse types from the same constants (`tracker.cli.util.integer_type`,
`real_type`). Only `tracker/cli/` speaks of flags: the boundary (`tracker.cli.main`) rewrites a
ParameterError's parameter into the flag that sets it (`tracker.cli.util.FLAGS`).

A bound is inclusive unless `lo_open` / `hi_open`; numbers must be finite.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from render.errors import FapcloneError

__all__ = ["Bound", "ParameterError", "parameter_error", "FOV_DEG", "IOD_MM", "FAP_QUANT", "WORKERS", "TEXTURE_SIZE",
           "SCHEDULER_TIMEOUT_S", "IMAGE_EDGE", "COUNT", "DEVICES", "BENCH_IMAGE_EDGE", "BENCH_REPEAT", "BENCH_FRAMES", "WORKER_MEMORY_MIB",
           "WORKERS_PER_CORE", "MAX_SKIP", "check_choice"]


class ParameterError(FapcloneError):
    """A parameter outside its bound, or parameters that do not go together.

    `parameter` is the library's name (`fov_deg`); `detail` the rest of the sentence (`must be a
    number in [5, 170], got 1`); str(e) is `parameter detail` (a library message). The CLI shows the
    flag instead of the parameter (`--fov-deg must be …`)."""

    def __init__(self, parameter: str, detail: str):
        self.parameter, self.detail = parameter, detail
        super().__init__(f"{parameter} {detail}")


_KINDS: dict[type, type] = {}


def parameter_error(parameter: str, detail: str, kind: type = FapcloneError) -> ParameterError:
    """A ParameterError that is also a `kind` (a module's own error class: `FitError`,
    `CalibrationError`, …), so that callers catching `kind` still catch it."""
    if kind is FapcloneError or issubclass(kind, ParameterError):
        cls = ParameterError if kind is FapcloneError else kind
    else:
        cls = _KINDS.get(kind)
        if cls is None:
            cls = _KINDS[kind] = type(kind.__name__, (kind, ParameterError), {"__module__": kind.__module__})
    return cls(parameter, detail)


@dataclass(frozen=True)
class Bound:
    """[lo, hi] (open on a side with lo_open / hi_open; None: unbounded), integers only when
    `integer`; `unit` is said in messages (`degrees`)."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    integer: bool = False
    unit: str = ""

    def contains(self, v) -> bool:
        if self.integer:
            if isinstance(v, bool) or not hasattr(v, "__index__"):
                return False
            v = v.__index__()
        else:
            try:
                v = float(v)
            except (TypeError, ValueError):
                return False
            if not math.isfinite(v):
                return False
        if self.lo is not None and (v <= self.lo if self.lo_open else v < self.lo):
            return False
        if self.hi is not None and (v >= self.hi if self.hi_open else v > self.hi):
            return False
        return True

    def describe(self) -> str:
        """`an integer in 1..1024`, `a number in [5, 170]`, `a number > 0` …"""
        if self.integer:
            if self.lo is not None and self.hi is not None:
                return f"an integer in {int(self.lo)}..{int(self.hi)}"
            if self.lo is not None:
                return f"an integer >= {int(self.lo)}"
            return f"an integer <= {int(self.hi)}" if self.hi is not None else "an integer"
        lo, hi = self.lo, self.hi
        if lo is None and hi is None:
            return "a number (finite)"
        if hi is None:
            return f"a number {'>' if self.lo_open else '>='} {lo:g}"
        if lo is None:
            return f"a number {'<' if self.hi_open else '<='} {hi:g}"
        return f"a number in {'(' if self.lo_open else '['}{lo:g}, {hi:g}{')' if self.hi_open else ']'}"

    def check(self, parameter: str, value, kind: type = FapcloneError):
        """`value` when inside the bound, else `parameter_error(parameter, …, kind)`."""
        if not self.contains(value):
            unit = f" {self.unit}" if self.unit else ""
            raise parameter_error(parameter, f"must be {self.describe()}{unit}, got {value!r}", kind)
        return int(value) if self.integer else float(value)


def check_choice(parameter: str, value, choices, kind: type = FapcloneError, why: str = ""):
    """`value` when one of `choices`, else `parameter_error` (`why` appended)."""
    if value not in choices:
        raise parameter_error(parameter, f"must be one of {', '.join(map(str, choices))}, got {value!r}{why}", kind)
    return value


#: Horizontal field of view of an uncalibrated video. The PnP solver of the first pose fails on
#: real faces below 2° (cv2.error on every frame of GRID's bbaf2n at 1.5° and 1.2°, none at 2°,
#: where the face is 13.6 m away); 5° keeps a margin (5.5 m). Above 170° a pinhole model is
#: meaningless.
FOV_DEG = Bound(5, 170, unit="degrees")
#: `bench wild`: frames per condition (the sweeps need a few frames per bin), and the head's turn
#: per frame in the yaw and pitch sweeps.
WILD_FRAMES = Bound(6, 100_000, integer=True)
DEG_PER_FRAME = Bound(0.1, 20, unit="degrees")
#: A speaker's pupil distance (adults: 50–75 mm).
IOD_MM = Bound(40, 90, unit="mm")
#: fap_quant of the FAP bitstream (ISO/IEC 14496-2: 5 bits).
FAP_QUANT = Bound(0, 31, integer=True)
#: Worker processes of a local convert cluster (a syntax bound; `tracker.batch.max_local_workers`
#: is the machine's bound).
WORKERS = Bound(1, 1024, integer=True)
#: Memory a convert worker needs (a tracking worker with MediaPipe and OpenGL peaks near 500 MiB).
WORKER_MEMORY_MIB = 512
#: Workers per core beyond which a local cluster is refused (they would only share the cores).
WORKERS_PER_CORE = 4
#: Texture atlas side of a clone built from video, texels.
TEXTURE_SIZE = Bound(128, 4096, integer=True)
#: Seconds to wait for a dask scheduler.
SCHEDULER_TIMEOUT_S = Bound(0, 3600, lo_open=True, unit="s")
#: Devices of the fitting loop (numpy + compiled numba code).
DEVICES = ("cpu",)
#: An image edge (a recording's width or height), pixels.
IMAGE_EDGE = Bound(16, 4096, integer=True, unit="px")
#: A count of frames or repetitions.
COUNT = Bound(1, 1_000_000, integer=True)
#: Image edges of the tracking benchmark's recording; its repetitions; a benchmark's frames.
BENCH_IMAGE_EDGE, BENCH_REPEAT, BENCH_FRAMES = IMAGE_EDGE, COUNT, COUNT
#: Frames a FAP model-based encoder may skip in a row (its skip counter).
MAX_SKIP = Bound(0, 14, integer=True)
