"""Helpers shared by the CLI modules: argument types and validators, JSON printing, progress bars.

Argument types (argparse `type=`), one place for every command:

- files: `input_path` (a file the command reads), `output_path` (a file it writes),
  `output_folder` (a folder it writes into). They return str subclasses; before the handler runs,
  `check_paths` refuses outputs that cannot be written (read-only folder, a folder where a file is
  expected, a path under a file, a too-long name), outputs that are one of the inputs, and two
  outputs naming the same file — so a long computation never ends on "cannot write".
- numbers: `integer(lo, hi)`, `real(lo, hi)` (finite; `lo_open`/`hi_open` for strict bounds),
  `integer_type(bound)` / `real_type(bound)` from a library limit (`tracker.limits`: the library
  owns its bounds, the CLI parses with them), and the named ones below (`SEED`, `FPS`, `OPACITY`,
  …). A bad value is the one-line usage error
  `fapclone CMD: error: argument --fps: must be a number in (0, 1000], got 'nan'`.
- flags: the library names parameters (`tracker.limits.ParameterError`); `flag_for` finds the flag
  that sets one in the command being run, and the boundary shows that flag.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from render.errors import FapcloneError, short_path

from tracker import limits


# ------------------------------------------------------------ file arguments
class InputPath(str):
    """A path the command reads (from `input_path`)."""


class OutputPath(str):
    """A file the command writes (from `output_path`)."""


class OutputFolder(str):
    """A folder the command writes into (from `output_folder`)."""


def input_path(text: str) -> InputPath:
    """argparse type of a file the command reads (a clone name, a glob are fine too)."""
    return InputPath(text)


def output_path(text: str) -> OutputPath:
    """argparse type of a file the command writes."""
    if not text:
        raise argparse.ArgumentTypeError("the output path is empty")
    return OutputPath(text)


def output_folder(text: str) -> OutputFolder:
    """argparse type of a folder the command writes into."""
    if not text:
        raise argparse.ArgumentTypeError("the output folder is empty")
    return OutputFolder(text)


def _values(args, kind) -> list[str]:
    out = []
    for v in vars(args).values():
        for x in (v if isinstance(v, (list, tuple)) else [v]):
            if isinstance(x, kind):
                out.append(str(x))
    return out


def check_paths(args) -> None:
    """Fail fast on the outputs named by the arguments (see the module docstring)."""
    from render.files import check_output

    inputs = [p for p in _values(args, InputPath) if os.path.lexists(p)]
    files = _values(args, OutputPath)
    seen: dict[str, str] = {}
    for f in files:
        key = os.path.realpath(f)
        if key in seen and not _is_device(f):
            raise FapcloneError(f"two outputs name the same file: {short_path(f)}")
        seen[key] = f
        check_output(f, inputs)
    for d in _values(args, OutputFolder):
        check_output(d, inputs, folder=True)


def _is_device(path: str) -> bool:
    try:
        return not os.path.isfile(path) and os.path.exists(path) and not os.path.isdir(path)
    except OSError:
        return False


# ------------------------------------------------------------ number arguments
def integer(lo: int | None = None, hi: int | None = None):
    """argparse type: an integer in [lo, hi] (None: unbounded on that side)."""
    bound = limits.Bound(lo, hi, integer=True)

    def parse(text: str) -> int:
        try:
            v = int(text, 10)
        except (TypeError, ValueError):
            v = None
        if v is None or not bound.contains(v):
            raise argparse.ArgumentTypeError(f"must be {bound.describe()}, got {_shown(text)}")
        return v
    parse.__name__ = "integer"
    parse.bounds = (lo, hi, False, False, True)      # read by the bounds tests
    return parse


def real(lo: float | None = None, hi: float | None = None, lo_open: bool = False, hi_open: bool = False):
    """argparse type: a finite number in [lo, hi] ("(" / ")" with lo_open / hi_open)."""
    bound = limits.Bound(lo, hi, lo_open=lo_open, hi_open=hi_open)

    def parse(text: str) -> float:
        try:
            v = float(text)
        except (TypeError, ValueError):
            v = math.nan
        if not bound.contains(v):
            raise argparse.ArgumentTypeError(f"must be {bound.describe()}, got {_shown(text)}")
        return v
    parse.__name__ = "number"
    parse.bounds = (lo, hi, lo_open, hi_open, False)
    return parse


def int_list(lo: int, hi: int, max_items: int = 256):
    """argparse type: comma-separated integers, each in [lo, hi], at most max_items."""
    one = integer(lo, hi)

    def parse(text: str) -> tuple[int, ...]:
        items = text.split(",")
        if not text or len(items) > max_items:
            raise argparse.ArgumentTypeError(f"must be 1 to {max_items} comma-separated integers, "
                                             f"got {_shown(text)}")
        return tuple(one(t.strip()) for t in items)
    parse.__name__ = "integer list"
    parse.bounds = (lo, hi, False, False, True)
    parse.is_list = True
    return parse


def integer_type(bound: "limits.Bound"):
    """argparse type of an integer parameter bounded by a library limit (`tracker.limits`)."""
    return integer(None if bound.lo is None else int(bound.lo), None if bound.hi is None else int(bound.hi))


def real_type(bound: "limits.Bound"):
    """argparse type of a real parameter bounded by a library limit (`tracker.limits`)."""
    return real(bound.lo, bound.hi, lo_open=bound.lo_open, hi_open=bound.hi_open)


#: Library parameter → the argparse `dest`s that may set it (when not the parameter's own name).
FLAG_ALIASES = {"repeat": ("iterations",), "quant": ("fap_quant", "quant"), "width": ("width",),
                "timeout": ("timeout",)}


def flag_for(parser: argparse.ArgumentParser, args, parameter: str) -> str | None:
    """The flag (`--fov-deg`) of the command being run (`args`) that sets library parameter
    `parameter`, or None when it has none."""
    dests = (parameter, *FLAG_ALIASES.get(parameter, ()))
    actions, p = [], parser
    while p is not None:
        actions += p._actions
        sub = next((a for a in p._actions if isinstance(a, argparse._SubParsersAction)), None)
        name = None if sub is None else getattr(args, sub.dest, None)
        p = None if name is None else sub.choices.get(name)
    for dest in dests:
        for a in actions:
            if a.dest == dest and a.option_strings:
                return max(a.option_strings, key=len)
    return None


def _shown(text: str) -> str:
    return repr(text if len(text) <= 40 else text[:37] + "...")


#: The named validators (bounds documented in docs/reliability.md).
SEED = integer(0, 2 ** 32 - 1)
FPS = real(0, 1000, lo_open=True)                 # frames per second
OPACITY = real(0, 1)                              # overlay alpha
IMAGE_EDGE = integer_type(limits.IMAGE_EDGE)      # pixels
SECONDS = real(0, 3600, lo_open=True)             # a recording's length
FAP_QUANT = integer_type(limits.FAP_QUANT)
INTRA_PERIOD = integer(0, 100_000)
COUNT = integer_type(limits.COUNT)                # frames, repetitions
FOV_DEG = real_type(limits.FOV_DEG)               # horizontal field of view of an uncalibrated video
IOD_MM = real_type(limits.IOD_MM)                 # a speaker's pupil distance
WEIGHT = real(0, 1000)                            # a cost term's weight
FIT_IOD_PX = real(0, 10_000)                      # inter-ocular distance of the photometric fit, pixels


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def json_ready(obj):
    """obj with numpy scalars and arrays, paths converted, and every NaN or infinite number as
    None: what JSON can hold (`Infinity` and `NaN` are not JSON)."""
    if isinstance(obj, dict):
        return {k: json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v) for v in obj]
    if isinstance(obj, (np.generic, np.ndarray, Path)):
        return json_ready(_json_default(obj))
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def print_json(obj) -> None:
    """Print obj as indented JSON on stdout (`json_ready`: NaN and infinities as null)."""
    json.dump(json_ready(obj), sys.stdout, indent=2, default=_json_default, allow_nan=False)
    sys.stdout.write("\n")


def print_report(report: dict, compact: bool) -> None:
    """A benchmark's report on stdout: one JSON line (`--json`, for scripts) or indented."""
    if compact:
        print(json.dumps(json_ready(report), default=_json_default, allow_nan=False))
    else:
        print_json(report)
    sys.stdout.flush()


def dependent_options(args, needed: str, present: bool, flags: dict[str, str]) -> None:
    """Refuse options that only work with another (`--kbps needs --model`) when it is absent.

    Args:
        needed: the flag (or `--temporal smoother`) they need; present: whether it was given.
        flags: argparse dest → flag of the dependent options; one counts as given when its value
            is neither None nor False (declare their default None, so that an explicit default
            value is seen too).
    """
    if present:
        return
    given = [flag for dest, flag in flags.items()
             if getattr(args, dest, None) is not None and getattr(args, dest) is not False]
    if given:
        raise FapcloneError(f"{', '.join(given)} need{'s' if len(given) == 1 else ''} {needed}")


def input_file(path: str, what: str = "input") -> Path:
    """Path of an existing file, or FapcloneError naming it."""
    p = Path(path)
    if not p.is_file():
        raise FapcloneError(f"{what} file not found: {short_path(path)}")
    return p


def progress(total: int | None, desc: str, unit: str = "frame", disable: bool | None = None):
    """A tqdm progress bar on stderr showing count, rate (fps) and ETA."""
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, unit=unit, dynamic_ncols=True, file=sys.stderr,
                disable=disable, leave=False)


@contextmanager
def progress_callback(desc: str, unit: str = "frame", disable: bool | None = None):
    """A progress bar driven by the library's `on_frame(done, total)` callbacks.

    Yields the callback; the bar is created at its first call (when the total is known) and closed
    on exit.
    """
    bar = None

    def update(done: int, total: int | None = None) -> None:
        nonlocal bar
        if bar is None:
            bar = progress(total, desc, unit, disable)
        bar.update(done - bar.n)

    try:
        yield update
    finally:
        if bar is not None:
            bar.close()


class StageBars:
    """`on_progress(stage, done, total)` for multi-step library calls: one bar per stage, the previous
    one closed when a new stage starts."""

    def __init__(self, disable: bool | None = None):
        self.disable = disable
        self.stage, self.bar = None, None

    def __call__(self, stage: str, done: int, total: int | None = None) -> None:
        if stage != self.stage:
            self.close()
            self.stage, self.bar = stage, progress(total, stage, disable=self.disable)
        self.bar.update(done - self.bar.n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        self.stage, self.bar = None, None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
