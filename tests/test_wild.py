"""Issue 18 parts 4–7: the independent reference of `bench real`, `bench wild` (semi-synthetic stress
with ground truth), two views on real footage, the detection/fit pipeline."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest


def _run(*args, env_extra=None):
    env = dict(os.environ, **(env_extra or {}))
    return subprocess.run([sys.executable, "-m", "tracker", *args], capture_output=True, text=True, env=env)


# ------------------------------------------------------------- the reference (part 4)
def test_closed_frames_use_each_signals_own_90th_percentile():
    from tracker.tracking.real_eval import closed_frames
    g = np.array([0.0, 1, 2, 10, 10, 10, 10, 10, 10, 10, np.nan])
    # p90 of the finite values = 10 → closed below 2.5; NaN is never closed
    assert closed_frames(g).tolist() == [True, True, True] + [False] * 8
    assert closed_frames(10 * g).tolist() == closed_frames(g).tolist()      # scale-free
    assert not closed_frames(np.full(4, np.nan)).any()


def test_reference_agreement_counts_recall_precision_and_the_closed_gap():
    from tracker.tracking.real_eval import reference_agreement
    ref = np.array([0.0, 0.0, 0.0, 0.0, 1, 1, 1, 1, 1, 1])        # 4 closed frames
    mp = np.array([0.0, 0.0, 0.0, 1, 1, 1, 1, 1, 1, 1])           # closes 3 of them
    tr = np.array([0.2, 0.3, 3.0, 0.5, 9, 9, 9, 0.1, 9, 9])        # mm: closes 0, 1, 3 and 7 (wrong)
    out = reference_agreement(tr, mp, ref)
    assert out["reference_closed_frames"] == 4
    assert out["mediapipe"]["closure_recall"] == 0.75 and out["mediapipe"]["closure_precision"] == 1.0
    assert out["tracker"]["closure_recall"] == 0.75 and out["tracker"]["closure_precision"] == 0.75
    assert out["both_closed_frames"] == 3
    assert out["closed_gap_mm_median"] == 0.3                      # median of 0.2, 0.3, 3.0
    assert out["mediapipe"]["lip_aperture_r"] == pytest.approx(np.corrcoef(mp, ref)[0, 1], abs=1e-4)
    # a frame without a reference face is left out, and counted
    ref2 = ref.copy()
    ref2[0] = np.nan
    out2 = reference_agreement(tr, mp, ref2)
    assert out2["frames_compared"] == 9 and out2["frames_without_reference"] == 1
    json.dumps(out2, allow_nan=False)


def test_aperture68_is_the_inner_lip_gap_over_the_outer_eye_corners():
    from tracker.landmarks.reference import aperture68
    p = np.zeros((68, 2))
    p[36], p[45] = (0, 0), (100, 0)
    p[62], p[66] = (50, 80), (50, 86)
    assert aperture68(p) == pytest.approx(0.06)
    assert np.isnan(aperture68(np.full((2, 68, 2), np.nan))).all()


def test_dlib_reference_finds_the_face_and_its_closures(grid):
    from tracker.landmarks.reference import reference_landmarks
    from tracker.rig.video import rgb_frames
    ref = reference_landmarks("dlib", (f for n, f in rgb_frames(grid / "pwij3p.mpg") if n < 75 and n % 3 == 0))
    assert ref.detected.all() and ref.points.shape == (25, 68, 2)
    a = ref.aperture()
    # "place white in j three please": the mouth opens wide and closes
    assert a.max() > 0.1 and a.min() < 0.03
    # the eye corners lie above the mouth, inside the frame
    assert (ref.points[:, 36, 1] < ref.points[:, 66, 1]).all()
    assert (ref.points[..., 0] >= 0).all() and (ref.points[..., 0] < 360).all()


def test_cli_bench_real_with_the_dlib_reference(grid):
    r = _run("bench", "real", "--video", str(grid / "pwij3p.mpg"), "--reference", "dlib", "--json")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    ref = res["clips"][0]["reference"]
    assert ref["name"] == "dlib" and ref["frames_compared"] == 75
    # the tracker agrees with the independent detector at least as well as MediaPipe does
    assert ref["tracker"]["lip_aperture_r"] >= 0.95
    assert ref["tracker"]["lip_aperture_r"] >= ref["mediapipe"]["lip_aperture_r"] - 0.01
    assert ref["tracker"]["closure_recall"] >= 0.9 and ref["tracker"]["closure_precision"] >= 0.9
    assert ref["both_closed_frames"] > 10 and 0 <= ref["closed_gap_mm_median"] < 2.0
    o = res["overall"]["reference"]
    assert o["tracker_lip_aperture_r_min"] == ref["tracker"]["lip_aperture_r"]


def test_cli_bench_real_refuses_an_unknown_reference(grid):
    r = _run("bench", "real", "--video", str(grid / "pwij3p.mpg"), "--reference", "nope")
    assert r.returncode == 2 and r.stderr.startswith("fapclone: error:") and "Traceback" not in r.stderr
