"""Files written and read safely: atomic writes (temporary file in the target folder, then a
rename, so a crash never leaves a half-written output) and one .npz reader with one-line errors."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from .errors import FapcloneError


def atomic_write(path: Path, write) -> None:
    """Call write(file object) on a temporary file beside `path`, then rename it onto `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        publish(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def publish(tmp: str | os.PathLike, path: str | os.PathLike) -> None:
    """Move a finished temporary file onto `path`, with the permissions of a normal new file
    (mkstemp makes 0600 files)."""
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(tmp, 0o666 & ~mask)
    os.replace(tmp, path)


def read_npz(path: str | os.PathLike, what: str, error=FapcloneError, keys=None) -> dict:
    """All arrays (or only `keys`) of an .npz file as a dict; `error` with one line naming the
    file when it is missing or unreadable (corrupted, truncated, pickled objects)."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{what} file not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files if keys is None or k in keys}
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same user error
        detail = str(e).splitlines()[0] if str(e) else ""
        raise error(f"{path}: not a readable {what} file ({type(e).__name__}: {detail})") from None


def numeric_array(a, what: str, error=FapcloneError) -> np.ndarray:
    """`a` as a float64 array; `error` naming `what` when its values are not numbers (strings,
    objects)."""
    a = np.asarray(a)
    if a.dtype.kind not in "biuf":
        raise error(f"{what} must hold numbers, got dtype {a.dtype}")
    return a.astype(np.float64)


def positive_number(a, what: str, error=FapcloneError) -> float:
    """The one finite positive number held by `a` (a scalar or one-element array), else `error`."""
    v = numeric_array(a, what, error).reshape(-1)
    if v.shape != (1,) or not (np.isfinite(v[0]) and v[0] > 0):
        raise error(f"{what} must be one positive number")
    return float(v[0])


def write_json(obj, path) -> Path:
    """Write obj as indented JSON to `path` atomically."""
    import json
    path = Path(path)
    atomic_write(path, lambda f: f.write((json.dumps(obj, indent=2) + "\n").encode()))
    return path
