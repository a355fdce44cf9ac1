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


# ------------------------------------------------------------------ the fast subset
#: Test modules that are slow as a whole: end to end through `python -m tracker` subprocesses,
#: notebooks, real video (MediaPipe + tracking of GRID clips), corpora on dask, the demo.
SLOW_MODULES = {"test_notebooks", "test_real_video", "test_demo", "test_convert", "test_cli_robustness"}
#: Single slow tests of other modules, "module::test" (parametrised variants included).
SLOW_TESTS = set()


def pytest_collection_modifyitems(config, items):
    """Mark `slow` centrally (SLOW_MODULES, SLOW_TESTS), so that `pytest -m "not slow"` is the
    developer's fast subset; CI (`.ci/run`) runs everything."""
    slow = pytest.mark.slow
    for item in items:
        module = item.module.__name__.rpartition(".")[2] if item.module else ""
        if module in SLOW_MODULES or f"{module}::{getattr(item, 'originalname', item.name)}" in SLOW_TESTS:
            item.add_marker(slow)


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
