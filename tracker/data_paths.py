"""Where the shared real data is, wherever the caller runs from (a notebook's kernel starts in
`notebooks/`, a script anywhere).

The data (GRID clips, the MediaPipe model, …; see its README) lives beside the project, in
`<project root>/../shared/data`, and is never copied into the repository. `shared_data()` finds it
from this package's own location, not from the current folder; the environment variable
`FAPCLONE_SHARED_DATA` names another folder (needed when the package is installed away from its
source tree, e.g. not in editable mode)::

    from tracker.data_paths import shared_data
    clip = shared_data("grid", "pwij3p.mpg")          # <project>/../shared/data/grid/pwij3p.mpg
"""
from __future__ import annotations

import os
from pathlib import Path

from render.errors import FapcloneError

#: Environment variable naming the shared data folder (overrides the location beside the project).
ENV = "FAPCLONE_SHARED_DATA"


def project_root() -> Path:
    """The folder holding the `tracker` package (the repository root of a source checkout)."""
    return Path(__file__).resolve().parents[1]


def shared_data_root() -> Path:
    """`$FAPCLONE_SHARED_DATA` when set (relative to the current folder if relative), else
    `<project root>/../shared/data`; absolute, not checked."""
    env = os.environ.get(ENV, "").strip()
    base = Path(env).expanduser() if env else project_root() / ".." / "shared" / "data"
    return base.resolve()


def shared_data(*parts: str, check: bool = True) -> Path:
    """The absolute path of `parts` inside the shared data folder (`shared_data_root`).

    Raises FapcloneError (one line saying where it looked and how to point elsewhere) when `check`
    and the path does not exist.
    """
    root = shared_data_root()
    path = root.joinpath(*parts)
    if check and not path.exists():
        where = f"${ENV}" if os.environ.get(ENV, "").strip() else "beside the project"
        raise FapcloneError(f"shared data not found: {path} (looked {where}; set ${ENV} to the folder "
                            f"that holds grid/, models/, …)")
    return path
