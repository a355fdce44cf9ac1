"""tracker.tracking.track / evaluate / cli_track: end-to-end tracking of short OpenGL-rendered recordings
(160×120, σ = 2/255, mp4), track files, overlay, bench, and bad input (exit 2, no partial output)."""
import json
import shutil

import numpy as np
import pytest

from tracker.rig.calibration import Calibration, read_calibration, save_calibration
from tracker.cli import main
from tracker.tracking.evaluate import evaluate, load_groundtruth, per_frame_errors
from tracker.clones.speakers import get_clone
from tracker.rig.synth import SynthOptions, synthesize
from tracker.tracking.track import (STATUS_LOST, STATUS_NAMES, TrackError, TrackOptions, load_track,
                           save_track, track_videos)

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
def tracked(rec, clone):
    return track_videos(clone, rec / "calib.json", [rec / "view0.mp4", rec / "view1.mp4"])


def _videos(rec):
    return ["--video", str(rec / "view0.mp4"), "--video", str(rec / "view1.mp4")]


def test_track_two_views_accuracy(tracked, rec, clone):
    F = len(load_groundtruth(rec / "groundtruth.npz")["P"])
    assert tracked["P"].shape == (F, 6) and tracked["rotation"].shape == (F, 3)
    assert tracked["status"].dtype == np.int8 and tracked["iterations"].min() >= 1
    assert tracked["status"][0] == 1 and (tracked["status"] == STATUS_LOST).sum() == 0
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
    pose = ",".join(f"{v:.6f}" for v in np.r_[gt["rotation"][0], gt["translation"][0] + [2, -2, 2]])
    assert main(["track", "--clone", "default", "--calib", str(rec / "calib.json"), *_videos(rec),
                 "-o", str(out), "--csv", str(csv), "--init-pose", pose, "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out)
    tr = load_track(out)
    assert summary["frames"] == len(tr["P"]) == len(gt["P"])
    assert tr["clone"] == clone.name and tr["status_names"] == list(STATUS_NAMES)
    lines = csv.read_text().splitlines()
    assert len(lines) == len(gt["P"]) + 1 and lines[0].startswith("frame,status,residual,iterations,jaw_open")
    assert evaluate(clone, tr, gt)["point_error_mm_mean"] < 0.6


def test_track_file_round_trip_and_errors(tracked, tmp_path):
    p = save_track(tmp_path / "a.npz", tracked)
    back = load_track(p)
    for k in ("P", "rotation", "translation", "residual", "iterations", "status"):
        assert np.array_equal(back[k], np.asarray(tracked[k]).astype(back[k].dtype))
    with pytest.raises(TrackError):
        load_track(tmp_path / "missing.npz")
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(TrackError):
        load_track(tmp_path / "bad.npz")
    with pytest.raises(TrackError):
        save_track(tmp_path / "b.npz", {**tracked, "P": tracked["P"][:-1]})
    assert not (tmp_path / "b.npz").exists()


def test_monocular_and_three_views(rec, clone):
    cal = read_calibration(rec / "calib.json")
    mono = track_videos(clone, Calibration([cal.cameras[0]], [0], {}), [rec / "view0.mp4"])
    m = evaluate(clone, mono, rec / "groundtruth.npz")
    assert m["lost_frames"] == 0 and m["point_error_mm_mean"] < 3.0, m
    three = Calibration([cal.cameras[0], cal.cameras[1], cal.cameras[0]], [0, 1, 2], {})
    tr = track_videos(clone, three, [rec / "view0.mp4", rec / "view1.mp4", rec / "view0.mp4"],
                      TrackOptions())
    assert tr["views"] == ["front", "profile", "front"]
    assert evaluate(clone, tr, rec / "groundtruth.npz")["point_error_mm_mean"] < 0.8


@pytest.mark.parametrize("seed", [1, 3])
def test_first_frames_after_initialisation(tmp_path, clone, seed):
    """The frames right after the first one are checked against its residual and re-fitted (from
    the best capture viseme) when they jump: these two starts used to lose 0.5–1.9 mm there."""
    rec = _record(tmp_path, "start", clone, seconds=0.4, seed=seed, width=320, height=240)
    t = track_videos(clone, rec / "calib.json", [rec / "view0.mp4", rec / "view1.mp4"])
    frame_mm = per_frame_errors(clone, t, load_groundtruth(rec / "groundtruth.npz"))["point"].mean(1)
    assert not np.any(t["status"] == STATUS_LOST)
    assert frame_mm.max() < 0.3, np.round(frame_mm, 3)


def test_blackout_is_lost_then_recovered(tmp_path, clone):
    rec = _record(tmp_path, "black", clone, seconds=1.6, seed=5, blackout=(15, 5))
    tr = track_videos(clone, rec / "calib.json", [rec / "view0.mp4", rec / "view1.mp4"])
    assert np.all(tr["status"][15:20] == STATUS_LOST)
    assert tr["status"][20] == 1                            # re-initialised on the first image back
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
    assert ok and n == len(tracked["P"]) and frame.shape[0] == 120 and frame.shape[1] >= 2 * 160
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
