"""The lips at full resolution when the face is fitted reduced (issue 18, part 2): the window camera
(`render.camera.cropped_camera`), the fitter on windows (`Fitter.cropped`), the lips' window
(`real.mouth_box`) and, on bench wild's 1080p video with ground truth, the refinement itself
(`TrackOptions.mouth_full_res`)."""
from __future__ import annotations

import numpy as np
import pytest

from render.camera import CameraError, cropped_camera
from tracker.clones.speakers import get_clone
from tracker.landmarks.topology import LIPS, interocular_px
from tracker.tracking.fit import FitError, FitOptions, Fitter, State
from tracker.tracking.real import MOUTH_BOX_MARGIN, mouth_box
from gl_scene import lit_scene                 # the tests' lit GL scene (tests/)


@pytest.fixture(scope="module")
def clone():
    return get_clone("default")


@pytest.fixture(scope="module")
def scene(clone):
    """One 320×240 view, a posture and a lit GL render of it."""
    cams, state, images = lit_scene(clone, 320, 240)
    return cams[0], state, images[0]


def _mouth_window(clone, cam, state, pad=12):
    uv = cam.project(clone.vertices(state.P)[clone.mobile] @ state.R.T + state.t)
    x0, y0 = np.floor(uv.min(0)).astype(int) - pad
    x1, y1 = np.ceil(uv.max(0)).astype(int) + pad
    x0, y0 = max(x0, 0), max(y0, 0)
    return (int(x0), int(y0), int(min(x1, cam.width) - x0), int(min(y1, cam.height) - y0))


def test_cropped_camera_moves_the_principal_point(clone, scene):
    cam, truth, _ = scene
    box = (40, 30, 100, 80)
    c = cropped_camera(cam, box)
    pts = clone.vertices(truth.P)[::500] @ truth.R.T + truth.t             # world points on the face
    assert np.allclose(c.project(pts), cam.project(pts) - [40, 30])
    assert c.size == (100, 80) and c.roi is None
    for bad in ((-1, 0, 10, 10), (0, 0, cam.width + 1, 10), (cam.width - 5, 0, 10, 10), (0, 0, 0, 10)):
        with pytest.raises(CameraError, match="not inside"):
            cropped_camera(cam, bad)


def test_fitter_on_a_window_samples_the_full_images_pixels_there(clone, scene):
    """The cropped fitter sees the same samples as the full fitter inside the window (the window is
    cut from the full-resolution image, not resampled) and fits from there: its residual at the truth
    is the render's, and from a wrong posture it converges to the truth."""
    cam, truth, image = scene
    F = Fitter(clone, [cam], FitOptions(levels=1, iterations=(6,), stride=(1,)))
    x, y, w, h = box = _mouth_window(clone, cam, truth)
    C = F.cropped([box])
    assert C.cameras[0].size == (w, h) and C.n_levels == 1
    crop = image[y:y + h, x:x + w]
    full = F.samples(F.level(0, 1), truth)[0]
    win = C.samples(C.level(0, 1), truth)[0]
    inside = ((full.pix[:, 0] >= x) & (full.pix[:, 0] < x + w) & (full.pix[:, 1] >= y) & (full.pix[:, 1] < y + h))
    assert abs(len(win) - inside.sum()) <= 0.02 * inside.sum()
    ev = C.evaluate(C.level(0, 1), C.pyramid([crop], levels=1)[0], [win], truth)
    assert ev.rms < 0.02
    start = State(truth.P + np.array([0.6, 0, 0.3, 0, -0.4, 0]), truth.R, truth.t)
    res = C.fit(C.pyramid([crop], levels=1), start)
    assert np.abs(res.state.P - truth.P).max() < 0.5 * np.abs(start.P - truth.P).max(), res.state.P
    with pytest.raises(FitError, match="no view"):
        F.cropped([None])


@pytest.fixture(scope="module")
def pw_landmarks(grid, landmarker_model):
    from tracker.landmarks.detect import detect_landmarks
    return detect_landmarks(grid / "pwij3p.mpg", landmarker_model)


def test_mouth_box_is_the_lips_grown_and_clipped(pw_landmarks):
    lm = pw_landmarks.points[10]
    uv = lm[list(LIPS), :2]
    pad = MOUTH_BOX_MARGIN * float(interocular_px(lm))
    x, y, w, h = mouth_box((360, 288), lm)
    assert x <= uv[:, 0].min() - pad + 1 and x + w >= uv[:, 0].max() + pad
    assert y <= uv[:, 1].min() - pad + 1 and y + h >= uv[:, 1].max() + pad
    assert w < 0.5 * 360 and h < 0.5 * 288
    x2, y2, w2, h2 = mouth_box((int(uv[:, 0].mean()), 288), lm)       # the frame ends mid-mouth
    assert x2 + w2 == int(uv[:, 0].mean())
    assert mouth_box((360, 288), None) is None
    assert mouth_box((360, 288), lm + [1000, 0, 0]) is None                # entirely outside


def test_hd_lips_are_refined_at_full_resolution(grid, landmarker_model, tmp_path):
    """bench wild's 1080p video (the clone of a GRID clip playing its own speech, so the truth is
    known): the face is fitted at a quarter of the size, and the lips refined at full resolution
    fit closer to the truth than without (75 frames: P error 0.25 → 0.15 std, aperture error p90
    0.38 → 0.20 mm; docs/real_video.md)."""
    from tracker.tracking.track import TrackOptions, track_videos
    from tracker.wild import WildOptions, _background, clip_speech, play_condition, score

    clip = str(grid / "pwij3p.mpg")
    clone, speech = clip_speech(clip, TrackOptions(landmarker=str(landmarker_model)))
    opt = WildOptions(clip=clip, frames=30)
    truth = play_condition(clone, "size_1920x1080", speech, opt, tmp_path, _background(opt))
    out = {}
    for on in (False, True):
        tr = track_videos(clone, truth["calibration"], truth["videos"], TrackOptions(mouth_full_res=on))
        assert tr.stats.fit_sizes == ((480, 270),)                  # the face fitted at a quarter
        (b,) = score(clone, truth, tr.track, None, truth["calibration"].cameras[0])
        out[on] = b
        assert b["status_counts"]["ok"] >= 25          # (the residual check flags a few open frames at 1080p)
        assert not any(w.startswith("mouth_full_res") for w in tr.warnings), tr.warnings
    assert out[True]["p_error_median_ok"] < 0.8 * out[False]["p_error_median_ok"], out
    assert out[True]["aperture_error_mm_p90_ok"] <= out[False]["aperture_error_mm_p90_ok"] + 0.02, out
    # asked for where nothing is fitted reduced (GRID's 360×288 at full size): said, not silently ignored
    from tracker.rig.video import video_calibration
    from tracker.wild import FOV_DEG
    grid_run = track_videos(clone, video_calibration(clip, FOV_DEG), [clip], TrackOptions(mouth_full_res=True))
    assert any(w.startswith("mouth_full_res: no frame was fitted at a quarter") for w in grid_run.warnings)
