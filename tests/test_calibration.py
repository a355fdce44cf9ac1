"""The calibration file (tracker/calibration.py): JSON round trip, validation, OpenCV FileStorage."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from render.camera import Camera, so3_exp
from tracker.rig.calibration import (CalibrationError, export_opencv, import_opencv, load_calibration,
                                 read_calibration, relative_pose, save_calibration)


def rig(mirror: bool = False) -> list[Camera]:
    roi0, roi1 = ((0, 0, 640, 480), (640, 0, 640, 480)) if mirror else (None, None)
    c0 = Camera(K=[[800, 0, 320], [0, 810, 240], [0, 0, 1]], dist=[0.1, -0.2, 0.001, 0.002, 0.01],
                R=np.eye(3), t=[0, 0, 0], size=(640, 480), roi=roi0, name="front")
    c1 = Camera(K=[[700, 0.5, 300], [0, 705, 250], [0, 0, 1]], dist=[0.01, 0, 0, 0, 0],
                R=so3_exp([0.1, 0.9, 0.02]), t=[-300, 2, 130], size=(640, 480), roi=roi1, flip=mirror,
                name="profile")
    return [c0, c1]


def same(a: Camera, b: Camera) -> bool:
    return (np.allclose(a.K, b.K) and np.allclose(a.dist, b.dist) and np.allclose(a.R, b.R)
            and np.allclose(a.t, b.t) and a.size == b.size and a.roi == b.roi and a.flip == b.flip
            and a.name == b.name)


@pytest.mark.parametrize("suffix", [".json", ".yml", ".yaml", ".xml", ".yml.gz"])
@pytest.mark.parametrize("mirror", [False, True])
def test_round_trip(tmp_path, suffix, mirror):
    cams = rig(mirror)
    path = save_calibration(tmp_path / f"cal{suffix}", cams, info={"rms": np.float64(0.25)})
    cal = read_calibration(path)
    assert all(same(a, b) for a, b in zip(cal.cameras, cams))
    assert cal.sources == ([0, 0] if mirror else [0, 1])
    assert all(same(a, b) for a, b in zip(load_calibration(path), cams))
    assert [p.name for p in tmp_path.iterdir()] == [path.name]     # no temporary left behind
    if suffix == ".json":
        doc = json.loads(path.read_text())
        assert doc["format"] == "fapclone-calibration" and doc["version"] == 1
        assert set(doc["views"][0]) == {"name", "size", "K", "dist", "R", "t", "roi", "flip", "source"}
        assert doc["info"] == {"rms": 0.25}


def test_opencv_export_is_what_opencv_reads(tmp_path):
    """M1 D1 M2 D2 R T as the stereo sample writes them: X2 = R·X1 + T; R1 R2 P1 P2 Q present."""
    cams = rig()
    export_opencv(tmp_path / "c.yml", cams)
    fs = cv2.FileStorage(str(tmp_path / "c.yml"), cv2.FILE_STORAGE_READ)
    M1, M2, D2 = fs.getNode("M1").mat(), fs.getNode("M2").mat(), fs.getNode("D2").mat()
    R, T = fs.getNode("R").mat(), fs.getNode("T").mat()
    assert fs.getNode("Q").mat().shape == (4, 4) and fs.getNode("P2").mat().shape == (3, 4)
    fs.release()
    assert np.allclose(M1, cams[0].K) and np.allclose(M2, cams[1].K) and np.allclose(D2.ravel(), cams[1].dist)
    X = np.array([[10.0, -20.0, 700.0], [-50, 30, 900]])
    X1, X2 = cams[0].to_camera(X), cams[1].to_camera(X)
    assert np.allclose(X1 @ R.T + T.ravel(), X2)
    assert np.allclose(np.linalg.norm(T), np.linalg.norm(cams[1].center - cams[0].center))


def test_import_opencv_sample_files(tmp_path):
    """intrinsics.yml + extrinsics.yml exactly as OpenCV's stereo_calib.cpp writes them (no image size)."""
    cams = rig()
    R, T = relative_pose(*cams)
    fs = cv2.FileStorage(str(tmp_path / "intrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    for k, v in (("M1", cams[0].K), ("D1", cams[0].dist.reshape(1, -1)), ("M2", cams[1].K),
                 ("D2", cams[1].dist.reshape(1, -1))):
        fs.write(k, v)
    fs.release()
    fs = cv2.FileStorage(str(tmp_path / "extrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    for k, v in (("R", R), ("T", T.reshape(3, 1)), ("R1", np.eye(3)), ("P1", np.eye(3, 4))):
        fs.write(k, v)
    fs.release()
    with pytest.raises(CalibrationError, match="image size"):
        import_opencv(tmp_path / "intrinsics.yml", tmp_path / "extrinsics.yml")
    cal = import_opencv(tmp_path / "intrinsics.yml", tmp_path / "extrinsics.yml", size=(640, 480))
    for a, b in zip(cal.cameras, cams):
        assert np.allclose(a.K, b.K) and np.allclose(a.R, b.R) and np.allclose(a.t, b.t)
    with pytest.raises(CalibrationError, match="lacks matrix R"):
        import_opencv(tmp_path / "intrinsics.yml", size=(640, 480))


def test_import_single_camera_sample_file(tmp_path):
    fs = cv2.FileStorage(str(tmp_path / "out_camera_data.xml"), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 320)
    fs.write("image_height", 240)
    fs.write("camera_matrix", np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]]))
    fs.write("distortion_coefficients", np.zeros((5, 1)))
    fs.release()
    (cam,) = load_calibration(tmp_path / "out_camera_data.xml")
    assert cam.size == (320, 240) and cam.K[0, 0] == 300 and np.allclose(cam.t, 0)


def _doc():
    return json.loads(json.dumps({"format": "fapclone-calibration", "version": 1, "views": [
        {"name": "a", "size": [640, 480], "K": [[500, 0, 320], [0, 500, 240], [0, 0, 1]], "dist": [0, 0, 0, 0, 0],
         "R": np.eye(3).tolist(), "t": [0, 0, 0], "roi": None, "flip": False, "source": 0}], "info": {}}))


@pytest.mark.parametrize("change, message", [
    (lambda d: d.update(format="x"), "not a fapclone calibration"),
    (lambda d: d.update(version=7), "unsupported calibration version 7"),
    (lambda d: d.update(views=[]), "non-empty list"),
    (lambda d: d["views"][0].pop("K"), "view 0 lacks K"),
    (lambda d: d["views"][0].update(K=[[1, 2], [3, 4]]), "K must have shape"),
    (lambda d: d["views"][0].update(R=(2 * np.eye(3)).tolist()), "rotation"),
    (lambda d: d["views"][0].update(t=[0, "x", 0]), "t must be numbers"),
    (lambda d: d["views"][0].update(dist=[0, 0, 0]), "distortion"),
    (lambda d: d["views"][0].update(size=[640]), "size must be a list of 2 integers"),
    (lambda d: d["views"][0].update(roi=[0, 0, 10, 10]), "differs from image size"),
    (lambda d: d["views"][0].update(source=1), "number the videos"),
    (lambda d: d["views"][0].update(flip="yes"), "flip must be"),
])
def test_validation_errors_are_one_line(tmp_path, change, message):
    doc = _doc()
    change(doc)
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(CalibrationError, match=message) as e:
        load_calibration(p)
    assert "\n" not in str(e.value) and "bad.json" in str(e.value)


def test_unreadable_files(tmp_path):
    with pytest.raises(CalibrationError, match="not found"):
        load_calibration(tmp_path / "none.json")
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(CalibrationError, match="not a readable JSON"):
        load_calibration(tmp_path / "x.json")
    (tmp_path / "x.yml").write_text("this: [is not: opencv")
    with pytest.raises(CalibrationError):
        load_calibration(tmp_path / "x.yml")
    two_sources_one_frame = rig()
    with pytest.raises(CalibrationError, match="must each have an roi"):
        save_calibration(tmp_path / "y.json", two_sources_one_frame, sources=[0, 0])
    assert not (tmp_path / "y.json").exists()


json_values = st.recursive(st.none() | st.booleans() | st.integers(-5, 2000) | st.floats(allow_nan=True)
                           | st.text(max_size=4), lambda c: st.lists(c, max_size=4)
                           | st.dictionaries(st.text(max_size=4), c, max_size=4), max_leaves=12)


@settings(max_examples=150, deadline=None)
@given(key=st.sampled_from(["name", "size", "K", "dist", "R", "t", "roi", "flip", "source"]), value=json_values)
def test_fuzz_view_fields(tmp_path_factory, key, value):
    """Any value in any field either loads as a valid camera or raises CalibrationError."""
    doc = _doc()
    doc["views"][0][key] = value
    p = tmp_path_factory.mktemp("fz") / "c.json"
    p.write_text(json.dumps(doc))
    try:
        (cam,) = load_calibration(p)
    except CalibrationError as e:
        assert "\n" not in str(e)
    else:
        assert cam.K.shape == (3, 3) and np.all(np.isfinite(cam.K))


def test_synthetic_clone_is_a_typed_fact(tmp_path):
    """Calibration.synthetic_clone: the clone named by a synthetic recording's calibration
    (info["clone"], as `fapclone synth` writes it), None for a real rig; a bad name is refused."""
    from tracker.rig.calibration import (Calibration, CalibrationError, pinhole_camera, read_calibration,
                                         save_calibration)
    cam = pinhole_camera((320, 240))
    save_calibration(tmp_path / "s.json", [cam], {"synthetic": True, "clone": "default"})
    save_calibration(tmp_path / "r.json", [cam], {"rms": 0.3})
    assert read_calibration(tmp_path / "s.json").synthetic_clone == "default"
    assert read_calibration(tmp_path / "r.json").synthetic_clone is None
    assert Calibration([cam], [0], {"clone": "other"}).synthetic_clone == "other"
    with pytest.raises(CalibrationError, match="clone"):
        Calibration([cam], [0], {"clone": 3})
