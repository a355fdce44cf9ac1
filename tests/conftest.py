"""Shared fixtures: the real data folder and the two procedural clones (built once per session)."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("MPLBACKEND", "Agg")
# Hermetic clone cache for the test session (subprocesses inherit it).
os.environ.setdefault("FAPCLONE_CACHE", tempfile.mkdtemp(prefix="fapclone-cache-"))

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = (ROOT / ".." / "shared" / "data").resolve()
#: The MediaPipe model the real-video tests use (never downloaded: the shared copy).
LANDMARKER = SHARED_DATA / "models" / "face_landmarker.task"
os.environ.setdefault("FAPCLONE_LANDMARKER", str(LANDMARKER))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """../shared/data: tests that need it fail loudly when it is missing."""
    assert SHARED_DATA.is_dir(), f"real data folder missing: {SHARED_DATA}"
    return SHARED_DATA


@pytest.fixture(scope="session")
def default_clone():
    from tracker.clones.speakers import get_clone
    return get_clone("default")


@pytest.fixture(scope="session")
def other_clone():
    from tracker.clones.speakers import get_clone
    return get_clone("other")


@pytest.fixture(scope="session")
def landmarker_model() -> Path:
    """The shared MediaPipe Face Landmarker model (fails loudly when it is missing)."""
    assert LANDMARKER.is_file(), f"MediaPipe model missing: {LANDMARKER}"
    return LANDMARKER


@pytest.fixture(scope="session")
def grid(shared_data) -> Path:
    """The shared GRID clips."""
    d = shared_data / "grid"
    assert (d / "pwij3p.mpg").is_file(), f"GRID clips missing in {d}"
    return d
