"""tracker.tracking.track / evaluate / cli_track: end-to-end tracking of short OpenGL-rendered recordings
(160×120, σ = 2/255, mp4), track files, overlay, bench, and bad input (exit 2, no partial output)."""
import json
import shutil

import numpy as np
import pytest

from tracker.rig.calibration import Calibration, read_calibration, save_calibration
from tracker.cli import main
from tracker.tracking.accuracy import evaluate, load_groundtruth, per_frame_errors
from tracker.clones.speakers import get_clone
from tracker.rig.synth import SynthOptions, synthesize
from tracker.tracking.status import STATUS_NAMES, Status
from tracker.tracking.track import TrackError, TrackOptions, load_track, save_track, track_videos

SIZE = dict(width=160, height=120)


@pytest.fixture(scope="module")
def clone():
    return get_clone("default")


def _record(root, name, clone, **kw):
    out = root / name
    synthesize(clone, out, SynthOptions(**{**SIZE, "noise": 2 / 255, **kw}), speaker="default")
    return out


@pytest.fixture(scope="module")
def rec(tmp_path_factory, clone):
    return _record(tmp_path_factory.mktemp("track"), "rec", clone, seconds=1.2, seed=3)


@pytest.fixture(scope="module")
def run(rec, clone):
    return track_videos(clone, rec / "calib.json", [rec / "view0.mp4", rec / "view1.mp4"])


@pytest.fixture(scope="module")
def tracked(run):
    return run.track


def _videos(rec):
    return ["--video", str(rec / "view0.mp4"), "--video", str(rec / "view1.mp4")]


def test_track_two_views_accuracy(tracked, rec, clone):
    F = load_groundtruth(rec / "groundtruth.npz").n_frames
    assert tracked.P.shape == (F, 6) and tracked.rotation.shape == (F, 3)
    assert tracked.status.dtype == np.int8 and tracked.iterations.min() >= 1
    assert tracked.status[0] == Status.INIT and tracked.count(Status.LOST) == 0
    m = evaluate(clone, tracked, rec / "groundtruth.npz")
    # 160×120: 1 px ≈ 1.8 mm at the face; the 320×240 figures are in docs/tracking.md
    assert m["point_error_mm_mean"] < 0.6, m
    assert m["rotation_error_deg_mean"] < 0.3 and m["translation_error_mm_mean"] < 0.6, m
    assert m["lost_frames"] == 0


def test_evaluate_ground_truth_against_itself(rec, clone):
    gt = load_groundtruth(rec / "groundtruth.npz")
    m = evaluate(clone, gt, gt)
    assert m["point_error_mm_mean"] < 1e-9 and m["p_rmse"] < 1e-12 and m["rotation_error_deg_mean"] < 1e-6


def test_cli_track_writes_npz_and_csv(rec, tmp_path, clone, capsys):
    out, csv = tmp_path / "t.npz", tmp_path / "t.csv"
    gt = load_groundtruth(rec / "groundtruth.npz")
    pose = ",".join(f"{v:.6f}" for v in np.r_[gt.rotation[0], gt.translation[0] + [2, -2, 2]])
    assert main(["track", "--clone", "default", "--calib", str(rec / "calib.json"), *_videos(rec),
                 "-o", str(out), "--csv", str(csv), "--init-pose", pose, "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out)
    tr = load_track(out)
    assert summary["frames"] == tr.n_frames == gt.n_frames
    assert tr.clone == clone.name and tr.param_names == tuple(clone.param_names)
    lines = csv.read_text().splitlines()
    assert len(lines) == gt.n_frames + 1 and lines[0].startswith("frame,status,residual,iterations,jaw_open")
    assert evaluate(clone, tr, gt)["point_error_mm_mean"] < 0.6


def test_track_file_round_trip_and_errors(tracked, tmp_path):
    p = save_track(tmp_path / "a.npz", tracked)
    back = load_track(p)
    for k in ("P", "rotation", "translation", "residual", "iterations", "status"):
        assert np.array_equal(getattr(back, k), getattr(tracked, k)) and getattr(back, k).dtype == getattr(tracked, k).dtype
    assert (back.fps, back.clone, back.views, back.param_names) == (tracked.fps, tracked.clone, tracked.views,
                                                                    tracked.param_names)
    with pytest.raises(TrackError):
        load_track(tmp_path / "missing.npz")
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(TrackError):
        load_track(tmp_path / "bad.npz")
    with pytest.raises(TrackError):
        save_track(tmp_path / "b.npz", {"P": tracked.P[:-1], "rotation": tracked.rotation,
                                        "translation": tracked.translation, "residual": tracked.residual,
                                        "iterations": tracked.iterations, "status": tracked.status})
    assert not (tmp_path / "b.npz").exists()


def test_monocular_and_three_views(rec, clone):
    cal = read_calibration(rec / "calib.json")
    mono = track_videos(clone, Calibration([cal.cameras[0]], [0], {}), [rec / "view0.mp4"])
    m = evaluate(clone, mono, rec / "groundtruth.npz")
    assert m["lost_frames"] == 0 and m["point_error_mm_mean"] < 3.0, m
    three = Calibration([cal.cameras[0], cal.cameras[1], cal.cameras[0]], [0, 1, 2], {})
    tr = track_videos(clone, three, [rec / "view0.mp4", rec / "view1.mp4", rec / "view0.mp4"],
                      TrackOptions()).track
    assert tr.views == ("front", "profile", "front")
    assert evaluate(clone, tr, rec / "groundtruth.npz")["point_error_mm_mean"] < 0.8


@pytest.mark.parametrize("seed", [1, 3])
def test_first_frames_after_initialisation(tmp_path, clone, seed):
    """The frames right after the first one are checked against its residual and re-fitted (from
    the best capture viseme) when they jump: these two starts used to lose 0.5–1.9 mm there."""
    rec = _record(tmp_path, "start", clone, seconds=0.4, seed=seed, width=320, height=240)
    t = track_videos(clone, rec / "calib.json", [rec / "view0.mp4", rec / "view1.mp4"]).track
    frame_mm = per_frame_errors(clone, t, load_groundtruth(rec / "groundtruth.npz"))["point"].mean(1)
    assert t.count(Status.LOST) == 0
    assert frame_mm.max() < 0.3, np.round(frame_mm, 3)


def test_blackout_is_lost_then_recovered(tmp_path, clone):
    rec = _record(tmp_path, "black", clone, seconds=1.6, seed=5, blackout=(15, 5))
    tr = track_videos(clone, rec / "calib.json", [rec / "view0.mp4", rec / "view1.mp4"]).track
    assert np.all(tr.status[15:20] == Status.LOST)
    assert tr.status[20] == Status.INIT                 # re-initialised on the first image back
    m = evaluate(clone, tr, rec / "groundtruth.npz", recovery_mm=1.0)   # 160×120: 1 px ≈ 1.8 mm
    assert m["recovery_frames"] is not None and m["recovery_frames"] <= 5, m


def test_overlay_cli(rec, tracked, tmp_path, capsys):
    import cv2

    tp = save_track(tmp_path / "t.npz", tracked)
    out = tmp_path / "ov.mp4"
    assert main(["overlay", "--clone", "default", "--calib", str(rec / "calib.json"), *_videos(rec),
                 "--track", str(tp), "-o", str(out)]) == 0
    cap = cv2.VideoCapture(str(out))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    ok, frame = cap.read()
    assert ok and n == tracked.n_frames and frame.shape[0] == 120 and frame.shape[1] >= 2 * 160
    # a track of another clone: one line, exit 2, no output
    bad = tmp_path / "ov2.mp4"
    assert main(["overlay", "--clone", "other", "--calib", str(rec / "calib.json"), *_videos(rec),
                 "--track", str(tp), "-o", str(bad)]) == 2
    assert not bad.exists() and len(capsys.readouterr().err.strip().splitlines()) == 1


def test_bench_track_json(capsys):
    assert main(["bench", "track", "--json", "--seconds", "0.6", "--width", "160", "--height", "120"]) == 0
    r = json.loads(capsys.readouterr().out)
    for k in ("fps", "frames", "point_error_mm_mean", "point_error_mm_p99", "p_rmse",
              "rotation_error_deg_mean", "translation_error_mm_mean", "lost_frames"):
        assert k in r
    assert r["frames"] == 15 and r["fps"] > 0 and r["point_error_mm_mean"] < 1.0


# ------------------------------------------------------------------ bad input
def _bad_track(args, tmp_path, capsys):
    out = tmp_path / "bad.npz"
    code = main(["track", *args, "-o", str(out), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("fapclone: error:"), err
    assert not out.exists() and not list(tmp_path.glob("*.npz*"))
    return err[0]


def test_bad_inputs_exit_2_without_output(rec, tmp_path, clone, capsys):
    calib = str(rec / "calib.json")
    short = _record(tmp_path, "short", clone, seconds=0.8, seed=1)
    fast = _record(tmp_path, "fast", clone, seconds=1.2, seed=1, fps=30.0)
    work = tmp_path / "work"
    work.mkdir()
    # different lengths, different fps
    _bad_track(["--calib", calib, "--video", str(rec / "view0.mp4"), "--video", str(short / "view1.mp4")],
               work, capsys)
    _bad_track(["--calib", calib, "--video", str(rec / "view0.mp4"), "--video", str(fast / "view1.mp4")],
               work, capsys)
    # unreadable video
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"\x00" * 1000)
    _bad_track(["--calib", calib, "--video", str(rec / "view0.mp4"), "--video", str(junk)], work, capsys)
    _bad_track(["--calib", calib, "--video", str(rec / "view0.mp4"), "--video", str(tmp_path / "none.mp4")],
               work, capsys)
    # calibration missing a view
    one = tmp_path / "one.json"
    save_calibration(one, read_calibration(calib).cameras[:1])
    _bad_track(["--calib", str(one), *_videos(rec)], work, capsys)
    # a clone that does not match the recording
    msg = _bad_track(["--clone", "other", "--calib", calib, *_videos(rec)], work, capsys)
    assert "clone" in msg
    # bad options
    _bad_track(["--calib", calib, *_videos(rec), "--init-pose", "1,2,3"], work, capsys)
    _bad_track(["--calib", calib, *_videos(rec), "--device", "cpu"], work, capsys)   # no such option
    _bad_track(["--calib", calib, *_videos(rec), "--iterations", "1,x,2"], work, capsys)
    shutil.rmtree(work)


def test_status_codes_names_and_stored_names(tracked, tmp_path):
    assert [int(s) for s in Status] == [0, 1, 2, 3] and STATUS_NAMES == ("ok", "init", "lost", "flagged")
    assert Status(2) is Status.LOST and Status.FLAGGED.label == "flagged"
    p = save_track(tmp_path / "s.npz", tracked)
    with np.load(p) as z:
        data = dict(z)
    meta = json.loads(str(data["meta"]))
    assert meta["status_names"] == list(STATUS_NAMES)
    # a file whose codes mean something else is refused, not misread
    meta["status_names"] = ["ok", "lost", "init", "flagged"]
    np.savez(tmp_path / "other.npz", **{**data, "meta": np.array(json.dumps(meta))})
    with pytest.raises(TrackError, match="status names"):
        load_track(tmp_path / "other.npz")


def test_track_run_separates_results_and_measurements(run, tracked):
    from tracker.tracking.sequence import Track, TrackStats
    assert isinstance(run.track, Track) and isinstance(run.stats, TrackStats) and run.warnings == ()
    s = run.stats
    assert s.seconds > 0 and s.cpu_seconds > 0 and s.tracking_fps > 0 and s.steady_fps_cpu > 0
    assert s.first_frame_seconds <= s.seconds and s.fit_sizes == ((160, 120), (160, 120))
    assert tracked.views == ("front", "profile") and tracked.fps == 25.0 and tracked.landmarks is None
    with pytest.raises(AttributeError):
        tracked.P = tracked.P[:1]                            # frozen


def test_track_validator(tracked):
    """One validator, whatever the track comes from: shapes, finiteness, bounds, codes, fps."""
    from dataclasses import replace
    F = tracked.n_frames
    bad = {"P": np.zeros((0, 6)), "rotation": tracked.rotation[:-1], "translation": np.full((F, 3), np.nan),
           "status": np.full(F, 7), "iterations": np.zeros((F, 2)), "fps": 0.0}
    for k, v in bad.items():
        with pytest.raises(TrackError, match=k if k != "fps" else "fps"):
            replace(tracked, **{k: v})
    with pytest.raises(TrackError, match="landmark_nme"):
        tracked.with_extras(landmark_nme=np.zeros(F + 1))
    with pytest.raises(TrackError, match="beyond"):
        replace(tracked, P=np.full((F, 6), 1e4))
    # defaults: a P-only sequence is OK, unfitted, with no pose
    from tracker.tracking.sequence import Track
    t = Track(P=np.zeros((3, 6)))
    assert t.count(Status.OK) == 3 and np.isnan(t.residual).all() and t.iterations.dtype == np.int32
    assert not t.has_pose and t.rotation is None
    part = tracked.frames(2, 5)
    assert part.n_frames == 3 and np.array_equal(part.P, tracked.P[2:5]) and part.views == tracked.views


def test_old_track_files_and_ground_truth_load(tracked, rec, tmp_path):
    """A track file without metadata (older writers) loads; a ground truth is a Track with a pose,
    status OK, its blackout and phones; load_track refuses a ground truth (no fit results)."""
    from tracker.tracking.sequence import Track
    np.savez(tmp_path / "old.npz", **{k: getattr(tracked, k) for k in
                                      ("P", "rotation", "translation", "residual", "iterations", "status")})
    old = load_track(tmp_path / "old.npz")
    assert np.array_equal(old.P, tracked.P) and old.fps == 25.0 and old.clone == "" and old.views == ()
    gt = load_groundtruth(rec / "groundtruth.npz")
    assert isinstance(gt, Track) and gt.has_pose and gt.count(Status.OK) == gt.n_frames
    assert gt.blackout.dtype == bool and not gt.blackout.any() and len(gt.phones) > 0 and gt.clone == "default"
    with pytest.raises(TrackError, match="lacks residual, iterations, status"):
        load_track(rec / "groundtruth.npz")


def test_trackers_step_returns_frame_results(rec, clone):
    """`Tracker` follows the SequenceTracker protocol: step() → FrameResult (state, fit, Status)."""
    from tracker.rig.video import open_views
    from tracker.tracking.sequence import FrameResult, SequenceTracker
    from tracker.tracking.track import make_tracker
    with open_views([str(rec / "view0.mp4"), str(rec / "view1.mp4")], read_calibration(rec / "calib.json")) as mv:
        tr = make_tracker(clone, list(mv.cameras), TrackOptions())
        frames = iter(mv)
        results = [tr.step(next(frames)) for _ in range(2)]
    assert isinstance(tr, SequenceTracker) and not tr.uses_landmarks and tr.multi_face_frames == 0
    assert all(isinstance(r, FrameResult) for r in results)
    assert [r.status for r in results] == [Status.INIT, Status.OK] and results[1].iterations >= 1
    assert np.isfinite(results[1].residual) and results[1].landmarks is None
