"""Per-frame tracking status: one code per frame of a track (stored as int8, names in the file).

- `OK` (0): tracked;
- `INIT` (1): the track was initialised or re-initialised on this frame;
- `LOST` (2): no face, or the fit stayed bad after re-initialisation: the state is held from the
  last good frame (lost frames before the first tracked one take its state);
- `FLAGGED` (3): real video: the fit disagrees with the face landmarks or fits far worse than the
  clip's median (`tracker.tracking.real`).

This module imports nothing of the project, so every tracker and reader can use it.
"""
from __future__ import annotations

from enum import IntEnum

__all__ = ["Status", "STATUS_NAMES"]


class Status(IntEnum):
    """A frame's tracking status (the module docstring); `name.lower()` is its name in track files."""

    OK = 0
    INIT = 1
    LOST = 2
    FLAGGED = 3

    @property
    def label(self) -> str:
        """The lower-case name stored in track files and CSVs ("ok", "init", "lost", "flagged")."""
        return self.name.lower()


#: The status names in code order (stored in every track file's metadata).
STATUS_NAMES = tuple(s.label for s in Status)
