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
#: notebooks, real video (MediaPipe + tracking of GRID clips), corpora on dask, the demo, videos
#: with sound, headless Chromium (glTF, viewer), bench wild.
SLOW_MODULES = {"test_notebooks", "test_real_video", "test_demo", "test_convert", "test_cli_robustness",
                "test_audio", "test_wild", "test_viewer", "test_gltf"}
#: Single slow tests of other modules, "module::test" (parametrised variants included): the CLI
#: end to end (subprocesses or whole commands in-process), videos written, long experiments, the
#: encoder's full bit budget. Chosen from `--durations=0` of the whole suite (2026-12-18).
SLOW_TESTS = {
    "test_build::test_cli_build_json", "test_build::test_bad_captures",
    "test_calibration_rig::test_cli_subprocess_error_is_one_line",
    "test_clone::test_cli_bad_clone_file_exit_2_no_traceback", "test_clone::test_export_mesh_formats",
    "test_experiments::test_cli_bad_input_exit_2", "test_experiments::test_cli_rate_distortion_and_cross_clone",
    "test_experiments::test_cli_rate_distortion_model_curves",
    "test_experiments::test_rate_distortion_model_curves",
    "test_fap_codec::test_encoder_round_trip_and_bit_budget",
    "test_fap_interpret::test_cli_end_to_end",
    "test_fap_model::test_cli_model_bad_input_exit_2", "test_fap_model::test_cli_model_encode_interpret",
    "test_fap_model::test_rate_target_met_with_per_segment_quant",
    "test_gl::test_play_jaw_opening_mp4", "test_gl::test_default_clone_lit_front_profile_png",
    "test_jacobian::test_bench_iteration_cli",
    "test_synth::test_synth_cli_two_seconds_outputs_load", "test_synth::test_play_cli_and_bad_input",
    "test_synth::test_play_fap_files",
    "test_track::test_overlay_cli", "test_track::test_bad_inputs_exit_2_without_output",
    "test_track::test_blackout_is_lost_then_recovered",
    "test_hd_mouth::test_mouth_box_is_the_lips_grown_and_clipped",
    "test_hd_mouth::test_hd_lips_are_refined_at_full_resolution",
}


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
