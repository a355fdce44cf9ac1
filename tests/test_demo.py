"""`fapclone demo` end to end on a 1-second recording (synth → track → FAP → videos → experiments)."""
from __future__ import annotations

import json
import subprocess
import sys

import cv2
import pytest

OUTPUTS = ("speech.fap", "speech.fba", "decoded.fap", "track.npz", "track.csv", "side_by_side.mp4",
           "overlay.mp4", "rate_distortion.png", "rate_distortion.csv", "rate_distortion.json", "summary.json")


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "d"
    r = subprocess.run([sys.executable, "-m", "tracker", "demo", "--seconds", "1", "--out", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return out, r


def test_demo_outputs(demo):
    out, r = demo
    for f in OUTPUTS:
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    for f in ("view0.mp4", "view1.mp4", "calib.json", "groundtruth.npz"):
        assert (out / "recording" / f).is_file()
    assert "fapclone demo:" in r.stdout and "kbit/s" in r.stdout and "regularization gain" in r.stdout
    assert "synthesise" in r.stderr and "track" in r.stderr                 # progress shown


def test_demo_videos_and_plot(demo):
    out, _ = demo
    for name, panels in (("side_by_side.mp4", 3), ("overlay.mp4", 2)):
        cap = cv2.VideoCapture(str(out / name))
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        ok, frame = cap.read()
        cap.release()
        assert ok and n == 25, (name, n)
        assert frame.shape[1] > panels * 300 and frame.std() > 10
    img = cv2.imread(str(out / "rate_distortion.png"))
    assert img is not None and img.std() > 10


def test_demo_summary(demo):
    out, _ = demo
    s = json.loads((out / "summary.json").read_text())
    assert s["frames"] == 25 and s["fap"]["n_faps"] == len(s["fap"]["faps"])
    assert {48, 49, 50} <= set(s["fap"]["faps"])                            # head rotation is sent
    acc = s["tracking"]["accuracy"]
    assert acc["frames"] == 25 and acc["point_error_mm_mean"] < 2.0          # the tracker did track
    assert s["tracking"]["frames_per_s"] > 0
    assert s["fap"]["kbps"] > 0 and s["fap"]["psnr"]["decoded_db"] > 40      # fap_quant 1: near lossless
    assert s["rate_distortion"]["kbps_at_30db"]["subset8"] is not None
    # the model-aware curve beside the seed's five (issue 21)
    rd = s["rate_distortion"]
    assert {"reference", "regularised", "subset26", "subset8", "subset6", "best8_skip", "best8_rate"} <= \
        set(rd["kbps_at_30db"])
    assert len(rd["subsets"]["best8_rate"]) == 8 and "best8_rate/reference" in rd["ratios_at_30db"]
    png = json.loads((out / "rate_distortion.json").read_text())
    assert "best8_rate" in png["curves"]


def test_demo_printed_summary_is_rounded(demo):
    """The printed figures are rounded (issue 21: not `point_error_mm_mean 0.09562894769848852`),
    and the model-aware curve is in it."""
    import re
    _, r = demo
    assert "best8_rate" in r.stdout and "model-aware encoder" in r.stdout
    long_numbers = re.findall(r"\d+\.\d{5,}", r.stdout)
    assert not long_numbers, long_numbers


def test_num_rounds_for_people():
    from tracker.cli.demo import num
    assert [num(v) for v in (0.09562894769848852, 49.71, 1234.5, 3, None, True, float("nan"))] == \
        ["0.0956", "49.7", "1234", "3", "None", "True", "nan"]


@pytest.mark.parametrize("args, msg", [(["--quant", "0"], "--quant"), (["--seconds", "-1"], "--seconds")])
def test_demo_bad_input_exit_2(tmp_path, args, msg):
    r = subprocess.run([sys.executable, "-m", "tracker", "demo", "--out", str(tmp_path / "o"), *args],
                       capture_output=True, text=True)
    assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "o").exists()


def test_demo_out_is_a_file(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    r = subprocess.run([sys.executable, "-m", "tracker", "demo", "--out", str(f), "--seconds", "1"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "not a folder" in r.stderr and f.read_text() == "x"


def test_side_by_side_panels_are_capped(tmp_path, default_clone, other_clone):
    """Views taller than SIDE_BY_SIDE_MAX_HEIGHT are shown scaled down in side_by_side.mp4 (three
    1080p panels would be 5764 px wide); overlay.mp4 keeps the view's size."""
    import numpy as np

    from tracker.demo import SIDE_BY_SIDE_MAX_HEIGHT, write_videos
    from tracker.rig.calibration import pinhole_camera
    from tracker.tracking.fit import rough_state
    cam = pinhole_camera((1440, 1152))
    s = rough_state(default_clone, [cam])
    F, p = 2, default_clone.n_params
    from tracker.tracking.sequence import Track
    track = Track(P=np.zeros((F, p)), rotation=np.tile(s.rotation, (F, 1)), translation=np.tile(s.t, (F, 1)))
    views = [(np.full((1152, 1440, 3), 90, np.uint8),)] * F
    write_videos(default_clone, other_clone, [cam], views, tmp_path, track, np.zeros((F, p)),
                 np.zeros((F, other_clone.n_params)), track.rotation, 25.0)
    sbs, ov = cv2.VideoCapture(str(tmp_path / "side_by_side.mp4")), cv2.VideoCapture(str(tmp_path / "overlay.mp4"))
    assert sbs.get(cv2.CAP_PROP_FRAME_HEIGHT) == SIDE_BY_SIDE_MAX_HEIGHT == 720
    assert sbs.get(cv2.CAP_PROP_FRAME_WIDTH) == 3 * 900 + 2 * 2
    assert (ov.get(cv2.CAP_PROP_FRAME_WIDTH), ov.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (1440, 1152)
    ok, frame = sbs.read()
    assert ok and frame[40:, 902:1802].std() > 20                  # the clone was drawn in its panel
