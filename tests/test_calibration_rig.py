"""Rig calibration (tracker/rig/board_calibration.py, `fapclone calibrate`): real OpenCV stereo pairs, a synthetic
ChArUco rig, a synthetic mirror-split recording, bad inputs."""
from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from render.camera import Camera, look_at, so3_exp
from tracker.rig.board_calibration import (Detector, ViewSpec, calibrate_rig, parse_board, parse_roi, read_image_list,
                               render_board, write_board_image)
from tracker.rig.calibration import CalibrationError, read_calibration
from tracker.cli import main
from tracker.rig.video import VideoWriter, open_views

CHARUCO = "charuco:7x5:30:22:4X4_50"
W, H = 640, 480


# ------------------------------------------------------------------ real OpenCV stereo pairs
@pytest.fixture(scope="module")
def stereo_dir(shared_data):
    d = shared_data / "calib" / "opencv_stereo"
    assert (d / "stereo_calib.xml").is_file(), f"missing {d}/stereo_calib.xml"
    return d


def opencv_reference(left, right):
    """OpenCV alone, the stereo sample's detection (adaptive threshold, normalise, 11x11 sub-pixel), then
    calibrateCamera per camera and stereoCalibrate with CALIB_FIX_INTRINSIC."""
    obj = np.zeros((54, 3), np.float32)
    obj[:, :2] = np.mgrid[0:9, 0:6].T.reshape(-1, 2)
    pts = {0: [], 1: []}
    for a, b in zip(left, right):
        found = []
        for f in (a, b):
            g = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
            ok, c = cv2.findChessboardCorners(g, (9, 6), flags=cv2.CALIB_CB_ADAPTIVE_THRESH
                                              | cv2.CALIB_CB_NORMALIZE_IMAGE)
            assert ok, f
            found.append(cv2.cornerSubPix(g, c, (11, 11), (-1, -1),
                                          (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.01)))
        pts[0].append(found[0])
        pts[1].append(found[1])
    objs = [obj] * len(left)
    _, K1, D1, *_ = cv2.calibrateCamera(objs, pts[0], (640, 480), None, None)
    _, K2, D2, *_ = cv2.calibrateCamera(objs, pts[1], (640, 480), None, None)
    rms, *_, T, _, _ = cv2.stereoCalibrate(objs, pts[0], pts[1], K1, D1, K2, D2, (640, 480),
                                           flags=cv2.CALIB_FIX_INTRINSIC)
    return rms, float(np.linalg.norm(T))


def test_real_stereo_matches_opencv(stereo_dir):
    left, right = read_image_list(stereo_dir / "stereo_calib.xml")
    assert len(left) == len(right) == 13
    ref_rms, ref_base = opencv_reference(left, right)
    # same detection window, no rejection: the same problem as OpenCV's
    same = calibrate_rig("chessboard:9x6:1", [left, right], subpix_window=11, reject=None)
    assert same.stereo_rms[0] == pytest.approx(ref_rms, rel=0.05)
    assert same.baselines_mm[0] == pytest.approx(ref_base, rel=0.01)
    # defaults (adaptive sub-pixel window, outlier rejection): no worse than OpenCV, same baseline
    best = calibrate_rig("chessboard:9x6:1", [left, right])
    assert best.stereo_rms[0] <= ref_rms * 1.05
    assert best.baselines_mm[0] == pytest.approx(ref_base, rel=0.01)
    assert len(best.images_used) + len(best.images_rejected) == 13


def test_real_stereo_cli_json_in_mm(stereo_dir, tmp_path, capsys):
    out = tmp_path / "calib.json"
    rc = main(["calibrate", "--board", "chessboard:9x6:25", "--view", str(stereo_dir / "left*.jpg"),
               "--view", str(stereo_dir / "right*.jpg"), "-o", str(out), "--json"])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    assert {"views", "rms", "stereo_rms", "baseline_mm", "images_used", "images_rejected"} <= set(s)
    assert len(s["rms"]) == 2 and all(0 < r < 0.5 for r in s["rms"]) and 0 < s["stereo_rms"] < 0.5
    # the sample's baseline is about 3.3 squares
    assert 3.2 < s["baseline_squares"] < 3.45
    assert s["baseline_mm"] == pytest.approx(25 * s["baseline_squares"])
    cal = read_calibration(out)
    assert np.allclose(cal.cameras[0].R, np.eye(3)) and np.allclose(cal.cameras[0].t, 0)
    assert np.linalg.norm(cal.cameras[1].center) == pytest.approx(s["baseline_mm"])
    assert cal.info["stereo_rms"] == s["stereo_rms"]
    # export as OpenCV YAML through the image list
    rc = main(["calibrate", "--board", "chessboard:9x6:25", "--image-list", str(stereo_dir / "stereo_calib.xml"),
               "-o", str(tmp_path / "calib.yml")])
    assert rc == 0
    fs = cv2.FileStorage(str(tmp_path / "calib.yml"), cv2.FILE_STORAGE_READ)
    assert np.linalg.norm(fs.getNode("T").mat()) == pytest.approx(s["baseline_mm"], rel=1e-6)
    fs.release()


def test_bad_images_are_skipped_with_warnings(stereo_dir, tmp_path, capsys):
    L, R = tmp_path / "L", tmp_path / "R"
    L.mkdir(), R.mkdir()
    for i in (1, 3, 4, 5, 6):
        shutil.copy(stereo_dir / f"left{i:02d}.jpg", L / f"left{i:02d}.jpg")
        shutil.copy(stereo_dir / f"right{i:02d}.jpg", R / f"right{i:02d}.jpg")
    shutil.copy(stereo_dir / "left07.jpg", L / "left07.jpg")                        # unpaired
    cv2.imwrite(str(L / "left20.png"), np.full((480, 640, 3), 128, np.uint8))       # no board
    cv2.imwrite(str(R / "right20.png"), np.full((480, 640, 3), 128, np.uint8))
    (L / "left21.png").write_bytes(b"\x89PNG garbage")                            # unreadable
    shutil.copy(stereo_dir / "right08.jpg", R / "right21.png")
    out = tmp_path / "c.json"
    rc = main(["calibrate", "--board", "chessboard:9x6:25", "--view", str(L), "--view", str(R),
               "-o", str(out), "--json"])
    err = capsys.readouterr()
    assert rc == 0, err.err
    s = json.loads(err.out)
    assert "left07.jpg" in err.err and "unpaired" in err.err
    assert "no board found" in err.err and "left20.png" in err.err
    assert "unreadable" in err.err and "left21.png" in err.err
    assert len(s["images_used"]) == 5
    reasons = {r["reason"].split(" ")[0] for r in s["images_rejected"]}
    assert {"no", "unreadable"} <= reasons
    # too few usable pairs: one clear line, exit 2, no output file
    for f in list(L.glob("left0[3-6].jpg")):
        f.unlink()
    rc = main(["calibrate", "--board", "chessboard:9x6:25", "--view", str(L), "--view", str(R),
               "-o", str(tmp_path / "none.json")])
    err = capsys.readouterr().err
    assert rc == 2 and "too few usable" in err and err.strip().splitlines()[-1].startswith("fapclone: error:")
    assert "Traceback" not in err and not (tmp_path / "none.json").exists()


@pytest.mark.parametrize("args, message", [
    (["--board", "chessboard:9x6"], "board must be"),
    (["--board", "charuco:7x5:30:40:4X4_50"], "marker size"),
    (["--board", "charuco:7x5:30:22:9X9_1"], "unknown ArUco dictionary"),
    (["--board", "chessboard:9x6:25", "--view", "/nonexistent/*.png"], "no images match"),
    (["--board", "chessboard:9x6:25", "--view", "x", "--roi", "1,2,3"], "roi must be"),
    (["--board", "chessboard:9x6:25"], "needs --view"),
])
def test_bad_arguments_exit_2(tmp_path, capsys, args, message):
    rc = main(["calibrate", *args, "-o", str(tmp_path / "c.json")])
    err = capsys.readouterr().err
    assert rc == 2 and message in err and len(err.strip().splitlines()) == 1


# ------------------------------------------------------------------ synthetic ChArUco rig
@pytest.fixture(scope="module")
def charuco_rig(tmp_path_factory):
    """12 board poses seen by a front camera and a second camera 45° to the side (~270 mm away)."""
    board = parse_board(CHARUCO)
    c0 = Camera(K=[[600, 0, 318], [0, 602, 242], [0, 0, 1]], dist=[-0.1, 0.05, 0, 0, 0], R=np.eye(3),
                t=[0, 0, 0], size=(W, H), name="front")
    R1, t1 = look_at([250, 0, 100], [0, 0, 550])
    c1 = Camera(K=[[600, 0, 322], [0, 602, 238], [0, 0, 1]], dist=[0.05, 0, 0, 0, 0], R=R1, t=t1, size=(W, H),
                name="side")
    rng = np.random.default_rng(0)
    bw, bh = board.size_mm
    images = []
    for _ in range(12):
        Rb = so3_exp(rng.normal(0, 0.25, 3) + [0, -0.25, 0])
        tb = np.array([rng.uniform(-60, 60), rng.uniform(-40, 40), rng.uniform(450, 650)]) - Rb @ [bw / 2, bh / 2, 0]
        images.append([render_board(board, c, Rb, tb) for c in (c0, c1)])
    folder = tmp_path_factory.mktemp("charuco")
    files = [[], []]
    for i, pair in enumerate(images):
        for v, img in enumerate(pair):
            f = folder / f"cam{v}" / f"{i:03d}.png"
            f.parent.mkdir(exist_ok=True)
            cv2.imwrite(str(f), img)
            files[v].append(str(f))
    return board, (c0, c1), images, files


def test_render_board_matches_projection(charuco_rig):
    """The synthetic images are right: detected corners lie where the cameras project them."""
    board, cams, _, _ = charuco_rig
    Rb, tb = so3_exp([0.2, -0.3, 0.05]), np.array([-100.0, -70, 520])
    for cam in cams:
        det = Detector(board)(render_board(board, cam, Rb, tb))
        err = det.points - cam.project(det.object_points @ Rb.T + tb)
        assert len(det.ids) >= 20 and np.sqrt((err ** 2).sum(1).mean()) < 0.25


def check_rig(cameras, truth):
    for cam, ref in zip(cameras, truth):
        assert cam.K[0, 0] == pytest.approx(ref.K[0, 0], rel=0.005)
        assert cam.K[1, 1] == pytest.approx(ref.K[1, 1], rel=0.005)
    base = np.linalg.norm(cameras[1].center - cameras[0].center)
    assert abs(base - np.linalg.norm(truth[1].center - truth[0].center)) < 1.0
    return base


def test_synthetic_charuco_rig(charuco_rig, tmp_path, capsys):
    board, truth, _, files = charuco_rig
    cam0_folder = files[0][0].rsplit("/", 1)[0]                     # a folder, and a glob
    cam1_glob = files[1][0].rsplit("/", 1)[0] + "/*.png"
    rc = main(["calibrate", "--board", CHARUCO, "--view", cam0_folder, "--view", cam1_glob,
               "--names", "front,side", "-o", str(tmp_path / "c.json"), "--json"])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    cal = read_calibration(tmp_path / "c.json")
    check_rig(cal.cameras, truth)
    assert [v["name"] for v in s["views"]] == ["front", "side"] and s["stereo_rms"] < 0.3
    assert abs(s["baseline_mm"] - np.linalg.norm(truth[1].center)) < 1.0


# ------------------------------------------------------------------ mirror rig
def mirror_frame(pair):
    """One 2W×H camera frame: the front view on the left, the mirror (reflected) view on the right."""
    return np.hstack([pair[0], pair[1][:, ::-1]])


def test_mirror_split_recording(charuco_rig, tmp_path, capsys):
    """One camera films the board and its mirror image; calibrate both views, then read two views."""
    board, truth, images, _ = charuco_rig
    rig = tmp_path / "rig"
    rig.mkdir()
    for i, pair in enumerate(images):
        cv2.imwrite(str(rig / f"frame{i:03d}.png"), mirror_frame(pair))
    out = tmp_path / "mirror.json"
    rc = main(["calibrate", "--board", CHARUCO, "--view", str(rig / "*.png"), "--roi", f"0,0,{W},{H}",
               "--roi", f"{W},0,{W},{H},flip", "--names", "front,mirror", "-o", str(out), "--json"])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    cal = read_calibration(out)
    assert cal.sources == [0, 0] and cal.cameras[1].flip and cal.cameras[1].roi == (W, 0, W, H)
    check_rig(cal.cameras, truth)
    assert len(s["images_used"]) == len(images)
    # a recording of that rig reads as two views, the mirror one un-mirrored
    video = tmp_path / "take.avi"
    with VideoWriter(video, 25, (2 * W, H)) as vw:
        for pair in images[:3]:
            vw.write(cv2.cvtColor(mirror_frame(pair), cv2.COLOR_GRAY2BGR))
    with open_views([video], calibration=out) as mv:
        assert mv.n_views == 2 and mv.sizes == [(W, H), (W, H)]
        frames = list(mv)
    assert len(frames) == 3
    for views, pair in zip(frames, images):
        for got, ref in zip(views, pair):
            assert np.abs(got[..., 1].astype(float) - ref).mean() < 4     # MJPG is lossy


def test_roi_parsing_and_board_printing(tmp_path):
    assert parse_roi("640,0,640,480,flip") == ((640, 0, 640, 480), True)
    assert parse_roi("0,0,10,20") == ((0, 0, 10, 20), False)
    with pytest.raises(CalibrationError):
        parse_roi("0,0,-1,20")
    from PIL import Image
    png = write_board_image("chessboard:9x6:25", tmp_path / "b.png", dpi=254, margin_mm=10)
    im = Image.open(png)
    assert im.size == (2700, 1950) and round(im.info["dpi"][0]) == 254   # (250 + 20) mm at 10 px/mm
    board = parse_board(CHARUCO)
    img = board.image(10, 0)
    det = Detector(board)(cv2.resize(img, None, fx=0.25, fy=0.25, interpolation=cv2.INTER_AREA))
    assert det is not None and len(det.ids) == (7 - 1) * (5 - 1)
    pdf = write_board_image(CHARUCO, tmp_path / "b.pdf", dpi=72)
    assert pdf.read_bytes()[:4] == b"%PDF"
    rc = main(["calibrate", "board", "--board", CHARUCO, "-o", str(tmp_path / "c.png")])
    assert rc == 0 and (tmp_path / "c.png").is_file()


def test_views_without_board_everywhere_raise(tmp_path):
    blank = tmp_path / "blank"
    blank.mkdir()
    for i in range(4):
        cv2.imwrite(str(blank / f"{i}.png"), np.full((120, 160), 200, np.uint8))
    files = sorted(str(p) for p in blank.iterdir())
    with pytest.raises(CalibrationError, match="too few usable images"):
        calibrate_rig(CHARUCO, [files], [ViewSpec(0)], warn=lambda m: None)


@pytest.mark.parametrize("spec", ["chessboard:9x6:20", "charuco:6x6:20:15:5X5_100:legacy", "charuco:5x7:20:15:6X6_50"])
def test_printed_boards_detect_at_scale(spec):
    """A board's own picture is detected, with corners at the printed spacing (4 px/mm, 10 mm margin)."""
    board = parse_board(spec)
    img = board.image(4, 10)
    det = Detector(board)(img)
    n_inner = (board.cols * board.rows) if board.kind == "chessboard" else (board.cols - 1) * (board.rows - 1)
    assert det is not None and len(det.ids) == n_inner
    ox, oy = board.corner_origin_mm()
    expected = (det.object_points[:, :2] - [ox, oy] + 10) * 4 - 0.5
    assert np.abs(det.points - expected).max() < 0.3


def test_cli_subprocess_error_is_one_line(tmp_path):
    import subprocess
    import sys
    p = subprocess.run([sys.executable, "-m", "tracker", "calibrate", "--board", "chessboard:9x6:25", "--view",
                        str(tmp_path / "*.png"), "-o", str(tmp_path / "c.json")], capture_output=True, text=True)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "no images match" in p.stderr
