"""Issue 18 parts 4–7: the independent reference of `bench real`, `bench wild` (semi-synthetic stress
with ground truth), two views on real footage, the detection/fit pipeline."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from tracker.tracking.sequence import Track


def _run(*args, env_extra=None):
    env = dict(os.environ, **(env_extra or {}))
    return subprocess.run([sys.executable, "-m", "tracker", *args], capture_output=True, text=True, env=env)


# ------------------------------------------------------------- the reference (part 4)
def test_closed_frames_use_each_signals_own_90th_percentile():
    from tracker.tracking.agreement import closed_frames
    g = np.array([0.0, 1, 2, 10, 10, 10, 10, 10, 10, 10, np.nan])
    # p90 of the finite values = 10 → closed below 2.5; NaN is never closed
    assert closed_frames(g).tolist() == [True, True, True] + [False] * 8
    assert closed_frames(10 * g).tolist() == closed_frames(g).tolist()      # scale-free
    assert not closed_frames(np.full(4, np.nan)).any()


def test_reference_agreement_counts_recall_precision_and_the_closed_gap():
    from tracker.tracking.agreement import reference_agreement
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
    # the tracked aperture measured like the detectors' (image plane) and the frames closed to the millimetre
    assert ref["tracker_image"]["lip_aperture_r"] >= 0.95 and o["tracker_image_lip_aperture_r_min"] is not None
    assert ref["closed_by_tracker"] >= 0.95 and o["closed_by_tracker_min"] == ref["closed_by_tracker"]
    assert len(ref["closed_by_tracker_missed"]) <= 1


def test_cli_bench_real_refuses_an_unknown_reference(grid):
    r = _run("bench", "real", "--video", str(grid / "pwij3p.mpg"), "--reference", "nope")
    assert r.returncode == 2 and r.stderr.startswith("fapclone: error:") and "Traceback" not in r.stderr


# ------------------------------------------------------------- bench wild (part 5)
def test_sweeps_and_the_played_speech():
    from tracker.wild import WildOptions, condition_frames, speech_indices, sweep
    s = sweep(9, 60.0)
    assert s[0] == 0 and s[2] == 60 and s[6] == -60 and s[-1] == 0
    assert np.abs(np.diff(s)).max() == pytest.approx(30.0)
    assert speech_indices(8, 4).tolist() == [0, 1, 2, 3, 2, 1, 0, 1]      # forward, back, forward
    opt = WildOptions("x.mpg", deg_per_frame=3.0)
    assert condition_frames("yaw", opt) == 101 and condition_frames("blur", opt) == opt.frames


def test_occluders_cover_the_mouth_and_only_the_mouth():
    from tracker.wild import degrade
    rng = np.random.default_rng(0)
    img = np.full((288, 360, 3), 180, np.uint8)
    img[160:180, 150:210] = (200, 150, 120)                                # skin above the mouth
    mouth = ((180.0, 200.0), 40.0)
    for name in ("occluder", "hand"):
        out = degrade(img, name, mouth, rng, occluded=True)
        changed = np.any(out != img, axis=2)
        assert changed[195:206, 170:191].all(), name                      # the mouth is hidden
        assert not changed[:120].any(), name                               # the eyes are not
        assert np.array_equal(degrade(img, name, mouth, rng, occluded=False), img)
    dark = degrade(img, "low_light", mouth, rng, False)
    assert 45 < dark.mean() < 65 and dark.std() > 3                        # ×0.3 and noise
    blur = degrade(np.where(np.arange(360)[None, :, None] < 180, 0, 255).repeat(288, 0).astype(np.uint8),
                   "blur", mouth, rng, False)
    assert 0 < blur[100, 178] < 255                                        # the edge is smeared


def test_score_bins_errors_and_catches_ok_frames_with_a_wrong_gap(default_clone):
    from tracker.tracking.agreement import tracked_aperture
    from tracker.wild import score
    n = 8
    P = np.zeros((n, default_clone.n_params))
    P[:, 0] = np.linspace(0, 2, n)                                          # the jaw opens
    est = P.copy()
    est[5, 0] += 3.0                                                        # one frame far off
    status = np.array([1, 0, 0, 0, 0, 0, 3, 2])
    truth = {"P": P, "quantity": np.array([0, 5, 10, 20, 40, 50, 60, 70.0]), "occluded": np.zeros(n, bool)}
    bins = score(default_clone, truth, Track(P=est, status=status), (0, 30, 75.01))
    lo, hi = bins
    assert lo["frames"] == 4 and hi["frames"] == 4
    assert lo["status_counts"] == {"ok": 3, "init": 1, "lost": 0, "flagged": 0}
    assert lo["aperture_error_mm_median_ok"] == 0 and lo["ok_wrong"] == 0
    gap = abs(tracked_aperture(default_clone, est[5:6]) - tracked_aperture(default_clone, P[5:6]))[0]
    assert gap > 2.0 and hi["ok_wrong"] == 1
    assert hi["status_counts"] == {"ok": 2, "init": 0, "lost": 1, "flagged": 1}
    json.dumps(bins, allow_nan=False)


def test_cli_bench_wild_small(grid):
    r = _run("bench", "wild", "--clip", str(grid / "pwij3p.mpg"), "--conditions", "yaw,occluder",
             "--frames", "30", "--deg-per-frame", "5", "--json")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    yaw = {b["bin"]: b for b in res["conditions"]["yaw"]["bins"]}
    assert sum(b["frames"] for b in yaw.values()) == 61
    front = yaw["0…15°"]
    assert front["status_counts"]["ok"] >= front["frames"] // 2
    assert front["aperture_error_mm_median_ok"] < 1.5
    far = yaw["60…75°"]
    assert far["ok_wrong"] == 0                          # beyond reach: flagged or lost, not wrong
    # 45–60°: the half-profile landmarks weighted down and the landmark check per view
    # (`real.landmark_sigma_scale`, `real.foreshortening`): 10 of 14 `ok` (2 before), none wrong
    turned = yaw["45…60°"]
    assert turned["status_counts"]["ok"] >= 12 and turned["aperture_error_mm_median_ok"] <= 1.0, turned
    # past the detector's reach (≈ 60°) the image alone tracks on from the last `ok` frame (0 `ok` before)
    assert far["status_counts"]["ok"] >= 8 and far["aperture_error_mm_median_ok"] <= 1.2, far
    assert sum(b["ok_wrong"] for b in yaw.values()) <= 1, yaw
    occ = {b["bin"]: b for b in res["conditions"]["occluder"]["bins"]}
    assert occ["occluded"]["frames"] == 10 and occ["occluded"]["status_counts"]["ok"] == 0
    assert res["occluded_frames_ok"] == 0


def test_cli_bench_wild_refuses_bad_input(grid, tmp_path):
    for args in (("--clip", str(tmp_path / "none.mpg")),
                 ("--clip", str(grid / "pwij3p.mpg"), "--conditions", "yaw,sideways"),
                 ("--clip", str(grid / "pwij3p.mpg"), "--deg-per-frame", "0")):
        r = _run("bench", "wild", *args)
        assert r.returncode == 2 and r.stderr.startswith("fapclone: error:") and "Traceback" not in r.stderr, args


# ------------------------------------------------------------- two views (part 6)
def _face(nose_x: float, iod: float = 60.0):
    p = np.zeros((478, 3))
    p[33, :2], p[263, :2] = (100 - iod / 2, 100), (100 + iod / 2, 100)
    p[1, :2] = (nose_x, 130)
    return p


def test_frontality_and_the_best_view():
    from tracker.tracking.real import best_view, frontality
    assert frontality(_face(100)) == pytest.approx(1.0)
    assert 0 < frontality(_face(125)) < frontality(_face(110)) < 1
    assert frontality(None) == 0.0 and frontality(np.full((478, 3), np.nan)) == 0.0
    assert best_view([_face(125), _face(102)]) == 1
    assert best_view([_face(100), _face(100)]) == 0
    assert best_view([None, _face(125)]) == 1 and best_view([None, None]) is None


# ------------------------------------------------------------- the pipeline (part 7)
class _CountingLandmarker:
    """A stand-in that only records calls: DetectAhead's ordering and errors, not MediaPipe."""

    def __init__(self, fail_at=None):
        self.calls, self.fail_at = [], fail_at

    def detect(self, rgb, t):
        if self.fail_at is not None and len(self.calls) == self.fail_at:
            raise ValueError("bad frame")
        self.calls.append((int(rgb[0, 0, 0]), t))          # the frame's red byte as its id
        return [("faces of", int(rgb[0, 0, 0]))]


def _frames(n, views=2):
    return [tuple(np.full((4, 4, 3), (0, 0, 10 * k + v), np.uint8) for v in range(views)) for k in range(n)]


def test_detect_ahead_yields_every_frame_in_order_with_its_detections():
    from tracker.landmarks.detect import DetectAhead
    lm = _CountingLandmarker()
    frames = _frames(12)
    got = []
    with DetectAhead(iter(frames), lm, views=(0, 1), fps=25.0, depth=2) as ahead:
        for images in ahead:
            got.append((images[0][0, 0, 2], [ahead.detect(None), ahead.detect(None)]))
    assert [g[0] for g in got] == [10 * k for k in range(12)]                  # the red byte = the id
    assert [g[1] for g in got] == [[[("faces of", 10 * k)], [("faces of", 10 * k + 1)]] for k in range(12)]
    assert [t for _, t in lm.calls[::2]] == [40 * k for k in range(12)]        # the trackers' timestamps


def test_detect_ahead_raises_the_threads_error_at_its_frame_and_stops_early():
    from tracker.landmarks.detect import DetectAhead
    ahead = DetectAhead(iter(_frames(10)), _CountingLandmarker(fail_at=6), views=(0, 1))
    seen = 0
    with pytest.raises(ValueError, match="bad frame"):
        for _ in ahead:
            seen += 1
    ahead.close()
    assert seen == 3                                                          # frames 0–2 (6 calls)
    lm = _CountingLandmarker()
    with DetectAhead(iter(_frames(1000, 1)), lm, views=(0,), depth=2) as ahead:
        next(iter(ahead))
    assert len(lm.calls) < 10                                                 # bounded: it stopped


class _SlowLandmarker(_CountingLandmarker):
    def __init__(self, seconds):
        super().__init__()
        self.seconds = seconds

    def detect(self, rgb, t):
        time.sleep(self.seconds)
        return super().detect(rgb, t)


def test_detect_ahead_measures_which_stage_waits():
    """`AheadTimings`: a slow detector starves the caller; a slow caller blocks the thread."""
    from tracker.landmarks.detect import DetectAhead
    with DetectAhead(iter(_frames(8, 1)), _SlowLandmarker(0.02), views=(0,), depth=2) as ahead:
        for _ in ahead:
            pass
        slow_detector = ahead.timings()
    assert slow_detector.busy_seconds >= 8 * 0.02 * 0.9
    assert slow_detector.starved_seconds >= 0.5 * slow_detector.busy_seconds
    assert slow_detector.blocked_seconds < 0.5 * slow_detector.busy_seconds          # (a busy machine delays the caller)
    with DetectAhead(iter(_frames(8, 1)), _CountingLandmarker(), views=(0,), depth=2) as ahead:
        for _ in ahead:
            time.sleep(0.02)
        slow_fit = ahead.timings()
    assert slow_fit.blocked_seconds >= 4 * 0.02 * 0.9                  # the queue full behind the caller
    assert slow_fit.starved_seconds < 0.05 + 0.5 * slow_fit.blocked_seconds


def test_detect_ahead_decodes_in_a_thread_of_its_own_and_raises_its_error_at_its_frame():
    from tracker.landmarks.detect import DetectAhead
    readers = []

    def source(n, fail_at=None):
        for k, f in enumerate(_frames(n, 1)):
            readers.append(threading.current_thread().name)
            if k == fail_at:
                raise ValueError("unreadable frame")
            yield f

    lm = _CountingLandmarker()
    with DetectAhead(source(6), lm, views=(0,), depth=2) as ahead:
        got = [images[0][0, 0, 2] for images in ahead]
    assert got == [10 * k for k in range(6)] and [c for c, _ in lm.calls] == got
    assert set(readers) == {"fapclone-decode"}
    seen = 0
    with pytest.raises(ValueError, match="unreadable frame"):
        with DetectAhead(source(10, fail_at=4), _CountingLandmarker(), views=(0,)) as ahead:
            for _ in ahead:
                seen += 1
    assert seen == 4
    readers.clear()
    with DetectAhead(source(3), _CountingLandmarker(), views=(0,), decode_ahead=0) as ahead:
        assert len(list(ahead)) == 3
    assert set(readers) == {"fapclone-detect"}


def test_pipelined_tracking_equals_sequential_tracking(grid):
    from tracker.clones.from_video import clone_from_video
    from tracker.rig.video import video_calibration
    from tracker.tracking.track import TrackOptions, track_videos
    video = str(grid / "pwij3p.mpg")
    clone, _ = clone_from_video([video], options=None)
    cal = video_calibration(video)
    a = track_videos(clone, cal, [video], TrackOptions(pipeline=True)).track
    b = track_videos(clone, cal, [video], TrackOptions(pipeline=False)).track
    assert np.array_equal(a.P, b.P) and np.array_equal(a.status, b.status)
    assert np.array_equal(a.landmarks, b.landmarks, equal_nan=True)


def test_cli_bench_pipeline(grid):
    r = _run("bench", "pipeline", "--video", str(grid / "pwij3p.mpg"), "--repeat", "1", "--json")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert res["identical_tracks"] and res["frames"] == res["landmark_frames"] == 75
    assert res["landmarks_seconds_median"] > 0 and res["ratio_pipelined"] > 0
    assert res["ratio_pipelined"] == pytest.approx(res["track_pipelined_seconds_median"] / res["landmarks_seconds_median"],
                                                   abs=2e-3)                # of the rounded seconds
    assert res["ratio_two_free_cores_estimate"] >= 1.0                  # max(fit, detection) / detection
    assert res["cpu_seconds_median"]["track_sequential"] > res["cpu_seconds_median"]["landmarks"] > 0
    # the stages per thread: the fit (the loop thread) and detection (the others) add up to the run's CPU
    stage = res["stage_cpu_seconds_median"]
    assert stage["fit"] > 0 and stage["detection"] > 0.5 * stage["landmarks_alone"]
    assert stage["fit"] + stage["detection"] == pytest.approx(res["cpu_seconds_median"]["track_pipelined"], abs=0.05)
    assert res["ratio_stage_cpu"] == pytest.approx(max(stage["fit"], stage["detection"]) / stage["landmarks_alone"],
                                                   abs=5e-3)
    ov = res["overlap_seconds_median"]
    assert 0 < ov["busy"] <= res["track_pipelined_seconds_median"]
    assert ov["blocked"] >= 0 and ov["starved"] >= 0


def test_detector_aperture_error_reads_the_detectors_gap_at_the_mouths_depth(default_clone):
    from render.camera import so3_exp
    from render.gl import FACING_ROTATION
    from tracker.rig.calibration import pinhole_camera
    from tracker.wild import detector_aperture_error
    cam = pinhole_camera((360, 288))
    P = np.zeros((2, default_clone.n_params))
    P[:, 0] = 1.5                                                           # an open jaw
    truth = {"P": P, "rotation": np.repeat(FACING_ROTATION[None], 2, 0),
             "translation": np.repeat(np.array([[0.0, 0.0, 600.0]]), 2, 0)}
    F = default_clone.feature_points(P[0]) @ so3_exp(FACING_ROTATION).T + truth["translation"][0]
    uv = cam.project(F[[default_clone.fp_index("2.2"), default_clone.fp_index("2.3")]])
    lm = np.full((2, 478, 3), np.nan)
    lm[:, 13, :2], lm[:, 14, :2] = uv[0], uv[1]
    lm[1, 14, 1] += 10.0                                                    # the detector reads 10 px more
    err = detector_aperture_error(default_clone, cam, truth, lm)
    z = F[[default_clone.fp_index("2.2"), default_clone.fp_index("2.3")], 2].mean()
    assert err[0] < 0.05
    assert err[1] == pytest.approx(10.0 * z / cam.K[0, 0], rel=0.05)


def test_cli_bench_wild_two_views_track_past_the_reach_of_one(grid):
    r = _run("bench", "wild", "--clip", str(grid / "pwij3p.mpg"), "--conditions", "two_views_yaw",
             "--deg-per-frame", "6", "--json")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)["conditions"]["two_views_yaw"]
    assert res["views"] == 2
    bins = {b["bin"]: b for b in res["bins"]}
    far = [bins["60…75°"], bins["75…90°"]]              # turned towards the profile camera
    assert sum(b["status_counts"]["ok"] for b in far) >= 1   # one view: none past 60° (bench wild's yaw)
    away = bins["-90…-60°"]        # turned away from it: no detector face; the image alone, from the last `ok`
    assert away["ok_wrong"] == 0, away
    # from −30° to 90° every frame is `ok` (or `init`): the residual checked in the view that sees
    # the face best (`real.view_residuals`; the pooled one flagged 6 of 24 frames between −30° and 30°),
    # but the second frame of the track (its gap 2.1 mm too open, against a closed first frame alone)
    for label in ("-30…0°", "0…30°", "30…45°", "45…60°", "60…75°", "75…90°"):
        c = bins[label]["status_counts"]
        assert c["lost"] == 0 and c["ok"] + c["init"] >= bins[label]["frames"] - (label == "0…30°") \
            and c["init"] <= 1, (label, bins[label])
    assert bins["-60…-30°"]["status_counts"]["ok"] >= 8, bins["-60…-30°"]         # 5 of 12 before
    for b in bins.values():
        # (75–90°: 5 frames of a profile at 360×288, 0.96–1.12 mm as the clone build changes; 0.96 at 3° a frame)
        assert b["aperture_error_mm_median_ok"] is None or b["aperture_error_mm_median_ok"] <= 1.25, b
    assert sum(b["ok_wrong"] for b in bins.values()) == 0, bins


def test_view_angles_and_the_views_kept_for_the_landmark_term():
    from render.camera import Camera, look_at
    from tracker.tracking.fit import State
    from tracker.tracking.real import landmark_views, view_angles
    K = np.array([[500.0, 0, 180], [0, 500, 144], [0, 0, 1]])
    head = np.array([0.0, 0.0, 600.0])
    cams = [Camera(K, np.zeros(0), np.eye(3), np.zeros(3), (360, 288))]
    for deg in (75.0, -75.0):
        a = np.radians(deg)
        R, t = look_at(head + 600 * np.array([np.sin(a), 0, -np.cos(a)]), head, up=(0.0, 1.0, 0.0))
        cams.append(Camera(K, np.zeros(0), R, t, (360, 288)))
    facing = State(np.zeros(6), np.diag([1.0, -1.0, -1.0]), head)     # model +z towards camera 0
    assert view_angles(cams, facing) == pytest.approx([0, 75, 75], abs=1e-6)
    lms = [np.zeros((478, 3))] * 3
    kept = landmark_views(lms, cams, facing)
    assert kept[0] is lms[0] and kept[1] is None and kept[2] is None
    # turned 70° towards camera 2: camera 2 is 5° off, camera 0 70°, camera 1 145°
    c, s_ = np.cos(np.radians(70)), np.sin(np.radians(70))
    turned = State(np.zeros(6), np.diag([1.0, -1.0, -1.0]) @ np.array([[c, 0, -s_], [0, 1, 0], [s_, 0, c]]), head)
    ang = view_angles(cams, turned)
    assert ang == pytest.approx([70, 145, 5], abs=1e-6)
    assert [k is not None for k in landmark_views(lms, cams, turned)] == [False, False, True]
    # no view within the limit: the best-facing one with landmarks is kept
    assert [k is not None for k in landmark_views([lms[0], lms[1], None], cams, turned)] == [True, False, False]


def test_cli_bench_wild_frames_beyond_reach_are_not_ok(grid):
    """A skin-coloured hand over the mouth, low light, motion blur and a 176×144 video: the fit cannot
    know the lip gap there (issue 18: `ok` with the gap 3–6 mm wrong before), so those frames are
    flagged or lost, not `ok` with a wrong gap: every occluded frame of the hand (3 of 13 were `ok`,
    all wrong, before `CLOSED_RESIDUAL_RATIO`), no low-light frame with a wrong gap (25 of 40 before
    `MIN_MOUTH_SNR`); the clean 360×288 video stays `ok`."""
    r = _run("bench", "wild", "--clip", str(grid / "pwij3p.mpg"), "--conditions",
             "hand,low_light,blur,size_176x144,size_360x288", "--frames", "40", "--json")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)["conditions"]
    hand = {b["bin"]: b for b in res["hand"]["bins"]}
    occluded = hand["occluded"]                          # 13 frames
    assert occluded["status_counts"]["ok"] == 0 and occluded["ok_wrong"] == 0, hand
    assert hand["not occluded"]["status_counts"]["ok"] >= hand["not occluded"]["frames"] - 2, hand
    for name in ("low_light", "blur", "size_176x144"):
        assert sum(b["ok_wrong"] for b in res[name]["bins"]) == 0, res[name]
    clean = res["size_360x288"]["bins"][0]
    assert clean["status_counts"]["ok"] >= clean["frames"] - 2 and clean["ok_wrong"] == 0, clean


# ------------------------------------------------------------- the image's own noise (never ok with a wrong gap)
def test_noise_sigma_recovers_white_noise_and_ignores_ramps_and_edges():
    from tracker.tracking.image_quality import noise_sigma
    rng = np.random.default_rng(1)
    y, x = np.mgrid[:120, :160].astype(np.float32)
    smooth = 0.8 * x + 0.3 * y + 40.0 * (x > 80)                          # a ramp and one hard edge
    assert noise_sigma(smooth) < 0.05
    for sigma in (1.0, 3.0, 6.0):
        g = smooth + rng.normal(0, sigma, smooth.shape).astype(np.float32)
        assert noise_sigma(g) == pytest.approx(sigma, rel=0.1)
    mask = np.zeros(smooth.shape, bool)
    mask[:, :60] = True                                                    # noise only where the mask is
    g = smooth.copy()
    g[:, :60] += rng.normal(0, 4.0, (120, 60)).astype(np.float32)
    assert noise_sigma(g, mask) == pytest.approx(4.0, rel=0.1)
    assert np.isnan(noise_sigma(g, np.zeros(g.shape, bool)))


def test_mouth_snr_flags_low_light_but_not_a_clean_or_small_face(grid, landmarker_model):
    """A real GRID frame's mouth stands out of its noise well above MIN_MOUTH_SNR, at its size and
    downscaled to 176×144 (INTER_AREA: a small face is not a faint one); bench wild's low light (×0.3,
    noise σ 6) is below it."""
    import dataclasses

    import cv2

    from tracker.landmarks.detect import Landmarker
    from tracker.tracking.image_quality import mouth_snr
    from tracker.tracking.real import MIN_MOUTH_SNR
    from tracker.wild import degrade
    cap = cv2.VideoCapture(str(grid / "pwij3p.mpg"))
    for _ in range(10):
        ok, frame = cap.read()
    assert ok
    small = cv2.resize(frame, (176, 144), interpolation=cv2.INTER_AREA)
    rgb = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
    dark = cv2.cvtColor(degrade(rgb, "low_light", ((0, 0), 0), np.random.default_rng(0), False), cv2.COLOR_RGB2BGR)
    with Landmarker(landmarker_model) as lm:
        faces = lm.detect(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
        assert faces
        p = faces[0][0]
        clean, low = mouth_snr(frame, p), mouth_snr(dark, p)
        tiny = mouth_snr(small, (p[:, :2] + 0.5) * (176 / frame.shape[1]) - 0.5)
    assert clean.snr > 2 * MIN_MOUTH_SNR and tiny.snr > 1.5 * MIN_MOUTH_SNR, (clean, tiny)
    assert low.snr < MIN_MOUTH_SNR / 2, low
    assert low.noise > 4 * clean.noise and low.contrast < 0.4 * clean.contrast
    json.dumps(dataclasses.asdict(clean), allow_nan=False)


def test_landmark_sigma_grows_with_the_view_angle():
    from tracker.tracking.real import (LANDMARK_SIGMA_FLAT_DEG, LANDMARK_SIGMA_MAX_SCALE, LANDMARK_SIGMA_POWER,
                                       landmark_sigma_scale)
    s = landmark_sigma_scale(np.array([0.0, 10.0, LANDMARK_SIGMA_FLAT_DEG, 45.0, 60.0, 89.0, 120.0]))
    assert s[:3].tolist() == [1.0, 1.0, 1.0]                               # near-frontal views: unchanged
    c0 = np.cos(np.radians(LANDMARK_SIGMA_FLAT_DEG))
    assert s[3] == pytest.approx((c0 / np.cos(np.radians(45.0))) ** LANDMARK_SIGMA_POWER)
    assert 1 < s[3] < s[4] and s[4] == s[5] == s[6] == LANDMARK_SIGMA_MAX_SCALE   # monotone, capped
    assert float(landmark_sigma_scale(30.0)) > 1.0


def test_foreshortening_is_the_cosine_of_the_turn(default_clone):
    from render.camera import Camera
    from tracker.tracking.fit import State
    from tracker.tracking.real import foreshortening
    K = np.array([[800.0, 0, 180], [0, 800, 144], [0, 0, 1]])
    cam = Camera(K, np.zeros(0), np.eye(3), np.zeros(3), (360, 288))
    facing = np.diag([1.0, -1.0, -1.0])                                    # model +z towards the camera
    for deg in (0.0, 30.0, 60.0):
        a = np.radians(deg)
        yaw = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        st = State(np.zeros(default_clone.n_params), facing @ yaw, np.array([0.0, 0.0, 2000.0]))
        assert foreshortening(default_clone, cam, st) == pytest.approx(np.cos(a), abs=0.03), deg


def test_view_residuals_split_the_joint_evaluation_by_view(default_clone):
    from render.gl import FACING_ROTATION
    from render.camera import so3_exp
    from tracker.rig.calibration import pinhole_camera
    from tracker.tracking.fit import Fitter, FitOptions, State
    from tracker.tracking.real import view_residuals
    cam = pinhole_camera((200, 160), 30.0)
    st = State(np.zeros(default_clone.n_params), so3_exp(FACING_ROTATION), np.array([0.0, 0.0, 650.0]))
    f = Fitter(default_clone, [cam, cam], FitOptions())
    rng = np.random.default_rng(1)
    img = rng.integers(0, 255, (160, 200, 3), dtype=np.uint8)
    flat = np.full_like(img, 128)
    pyr = f.pyramid([flat, img])
    r = view_residuals(f, pyr, st)
    assert r.shape == (2,) and np.all(np.isfinite(r)) and r[1] > 3 * r[0]   # the noisy view's is the larger
    level = f.level(0, f.stride_of(0))
    ev = f.evaluate(level, pyr[0], f.samples(level, st), st, jacobian=False)
    edges = np.cumsum([0, *ev.sizes])
    n = np.array([ev.valid[a:b].sum() for a, b in zip(edges[:-1], edges[1:])])
    assert ev.rms == pytest.approx(np.sqrt((r ** 2 * n).sum() / n.sum()), rel=1e-3)   # they pool to the joint rms
