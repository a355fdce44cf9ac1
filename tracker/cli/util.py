"""Small helpers shared by the CLI modules: JSON printing, atomic output paths, progress bars."""
from __future__ import annotations

import json
import sys
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from render.errors import FapcloneError


def print_json(obj) -> None:
    """Print obj as indented JSON on stdout (numpy scalars and arrays converted)."""
    def default(o):
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, Path):
            return str(o)
        raise TypeError(f"not JSON serialisable: {type(o).__name__}")
    json.dump(obj, sys.stdout, indent=2, default=default)
    sys.stdout.write("\n")


def input_file(path: str, what: str = "input") -> Path:
    """Path of an existing file, or FapcloneError naming it."""
    p = Path(path)
    if not p.is_file():
        raise FapcloneError(f"{what} file not found: {path}")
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
