"""Small helpers shared by the CLI modules: JSON printing, atomic output paths, progress bars."""
from __future__ import annotations

import json
import sys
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
