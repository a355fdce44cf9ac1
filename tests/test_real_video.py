"""Real video end to end on the shared GRID clips: MediaPipe landmarks, the canonical mesh, the
landmark fit, a clone built from video, landmark-guided tracking with honest status, the metrics of
`bench real`, and the CLI (landmarks, clone from-video, track without a calibration, demo --real).
No mock of MediaPipe: the real model in ../shared/data/models."""
from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from render.clone import PARTS, load, save
from render.errors import FapcloneError
from tracker.cli import main
from tracker.landmarks import topology as topo
from tracker.landmarks.detect import (LandmarkError, Landmarker, detect_landmarks, load_landmarks,
                                      resolve_model, save_landmarks, upright)
from tracker.rig.calibration import pinhole_camera
from tracker.rig.video import video_calibration
from tracker.tracking.sequence import Track
from tracker.tracking.status import Status
from tracker.tracking.landmark_fit import (fit_landmarks, landmark_model, pnp_pose, project_state,
                                           residual_jacobian)
from tracker.tracking.fit import State


# ------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def pw_video(grid):
    return grid / "pwij3p.mpg"


@pytest.fixture(scope="module")
def pw_landmarks(pw_video, landmarker_model):
    return detect_landmarks(pw_video, landmarker_model)


@pytest.fixture(scope="module")
def pw_build(pw_video, pw_landmarks, landmarker_model):
    from tracker.clones.from_video import FromVideoOptions, clone_from_video
    return clone_from_video([pw_video], options=FromVideoOptions(texture_size=256), landmarker=landmarker_model,
                            landmarks=[pw_landmarks])


@pytest.fixture(scope="module")
def pw_clone(pw_build):
    return pw_build[0]


@pytest.fixture(scope="module")
def pw_track(pw_clone, pw_video):
    from tracker.tracking.track import TrackOptions, track_videos
    return track_videos(pw_clone, video_calibration(pw_video), [str(pw_video)], TrackOptions())


# ----------------------------------------------------------------- landmarks
def test_landmarks_of_a_grid_clip(pw_landmarks):
    tr = pw_landmarks
    assert tr.n_frames == 75 and tr.detected.all() and tr.size == (360, 288) and tr.fps == 25.0
    assert tr.points.shape == (75, 478, 3) and tr.blendshapes.shape == (75, 52)
    assert "jawOpen" in tr.blendshape_names and np.all(np.abs(tr.transforms[:, 3, 3] - 1) < 1e-5)
    gap = topo.lip_aperture(tr.points)
    # "place white in j three please": /p/ closures at frames ~10-12 and ~42-44, open in between
    assert gap[10:13].min() < 0.015 and gap[42:45].min() < 0.015
    assert gap[2:8].min() > 0.1 and gap.max() > 0.15
    assert 40 < np.median(topo.interocular_px(tr.points)) < 100


def test_landmark_file_round_trip_and_errors(pw_landmarks, tmp_path):
    p = save_landmarks(tmp_path / "lm.npz", pw_landmarks)
    back = load_landmarks(p)
    assert np.array_equal(back.points, pw_landmarks.points) and back.blendshape_names == pw_landmarks.blendshape_names
    bad = tmp_path / "bad.npz"
    np.savez(bad, points=np.zeros((3, 10, 3)))
    with pytest.raises(LandmarkError, match="metadata|landmark"):
        load_landmarks(bad)
    trunc = tmp_path / "trunc.npz"
    trunc.write_bytes(p.read_bytes()[:100])
    with pytest.raises(LandmarkError):
        load_landmarks(trunc)


def test_upside_down_faces_are_rejected(pw_video, landmarker_model):
    cap = cv2.VideoCapture(str(pw_video))
    ok, bgr = cap.read()
    cap.release()
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    with Landmarker(landmarker_model) as lm:
        upright_faces = lm.detect(rgb, 0)
        flipped = lm.detect(np.ascontiguousarray(rgb[::-1]), 40)
    assert upright_faces and upright(upright_faces[0][0])
    assert all(not upright(f[0]) for f in flipped)        # MediaPipe answers, the check refuses


def test_model_resolution_and_bad_models(tmp_path, monkeypatch, landmarker_model):
    assert resolve_model(landmarker_model) == landmarker_model
    with pytest.raises(LandmarkError, match="not found"):
        resolve_model(tmp_path / "none.task")
    monkeypatch.setenv("FAPCLONE_LANDMARKER", str(tmp_path / "none.task"))
    with pytest.raises(LandmarkError, match="FAPCLONE_LANDMARKER"):
        resolve_model()
    monkeypatch.delenv("FAPCLONE_LANDMARKER")
    monkeypatch.setenv("FAPCLONE_CACHE", str(tmp_path / "cache"))
    with pytest.raises(LandmarkError, match="download .* to .*face_landmarker.task"):
        resolve_model(download=False)
    corrupt = tmp_path / "corrupt.task"
    corrupt.write_bytes(b"PK\x03\x04" + bytes(1000))
    with pytest.raises(LandmarkError, match="not a usable face landmarker model"):
        Landmarker(corrupt)


def test_canonical_mesh_from_the_model_bundle(landmarker_model, shared_data):
    c = topo.canonical_face(landmarker_model)
    obj = shared_data / "mediapipe" / "canonical_face_model.obj"
    v, vt, f = [], [], []
    for line in obj.read_text().splitlines():
        s = line.split()
        if s and s[0] == "v":
            v.append([float(x) for x in s[1:4]])
        elif s and s[0] == "vt":
            vt.append([float(x) for x in s[1:3]])
        elif s and s[0] == "f":
            f.append([[int(i) - 1 for i in c_.split("/")[:2]] for c_ in s[1:4]])
    v, vt, f = np.array(v) * 10.0, np.array(vt), np.array(f)
    assert np.abs(c.vertices[:468] - v).max() < 1e-4
    assert np.array_equal(c.triangles, f[:, :, 0])
    uv_obj = np.zeros((468, 2))
    uv_obj[f[:, :, 0].ravel()] = vt[f[:, :, 1].ravel()]
    assert np.abs(c.uv - np.c_[uv_obj[:, 0], 1 - uv_obj[:, 1]]).max() < 1e-5     # v down here
    # the triangles closing the mouth and the eyes lie on their loops
    mouth = set(topo.INNER_LIP_UPPER + topo.INNER_LIP_LOWER)
    assert set(c.triangles[list(topo.MOUTH_TRIANGLES)].ravel()) <= mouth
    assert set(c.triangles[list(topo.EYE_TRIANGLES["left"])].ravel()) <= set(topo.LEFT_EYE_UPPER + topo.LEFT_EYE_LOWER)
    # MPEG-4 axes: the face's left (263) at +x, up +y, towards the viewer +z
    assert c.vertices[263, 0] > 0 > c.vertices[33, 0] and c.vertices[10, 1] > c.vertices[152, 1]
    assert 60 < np.linalg.norm(c.vertices[473] - c.vertices[468]) < 67
    with pytest.raises(FapcloneError, match="canonical face mesh"):
        topo.canonical_face(obj)


def test_feature_point_table():
    for lab, spec in topo.FEATURE_POINTS.items():
        assert abs(sum(w for _, w in spec) - 1) < 1e-9 and all(0 <= k < topo.N_LANDMARKS for k, _ in spec)
    assert topo.fp_weights_matrix(["8.3", "2.2"]).sum(1).tolist() == [1.0, 1.0]


# --------------------------------------------------------------- landmark fit
def test_landmark_fit_jacobian_and_exact_recovery(default_clone):
    c = default_clone
    m = landmark_model(c)
    assert not m.dense and len(m.labels) > 40
    cam = pinhole_camera((360, 288), 30.0)
    true = State(np.array([1.0, -0.5, 0.8, 0.3, -0.4, 0.6]),
                 cv2.Rodrigues(np.array([np.pi + 0.05, 0.1, -0.03]))[0], np.array([5.0, -8.0, 900.0]))
    uv = project_state(m, cam, true)
    lm = np.zeros((478, 3))
    # detector points of the FPs: give every landmark of a 1-landmark FP its projection
    for i, lab in enumerate(m.labels):
        spec = topo.FEATURE_POINTS[lab]
        if len(spec) == 1:
            lm[spec[0][0], :2] = uv[i]
    one = [i for i, lab in enumerate(m.labels) if len(topo.FEATURE_POINTS[lab]) == 1]
    m1 = type(m)(m.A[one], m.B[one], m.W[one], tuple(m.labels[i] for i in one), False)
    fit = fit_landmarks(c, m1, cam, lm, pnp_pose(m1, cam, lm, true.P * 0.5), prior_std=1e3, iterations=30)
    assert fit.rms_px < 1e-3 and np.abs(fit.state.P - true.P).max() < 1e-3
    # the Jacobian against central differences
    r, J = residual_jacobian(m, cam, true, uv)
    Jn = np.zeros_like(J)
    for j in range(12):
        e = np.zeros(12)
        e[j] = 1e-6
        Jn[:, j] = (residual_jacobian(m, cam, true.step(e), uv)[0] - residual_jacobian(m, cam, true.step(-e), uv)[0]) / 2e-6
    assert np.abs(J - Jn).max() < 1e-5 * np.abs(Jn).max()


# ------------------------------------------------------------- clone from video
def test_clone_from_video(pw_build, pw_landmarks, tmp_path):
    clone, rep = pw_build
    assert rep["frames"] == 75 and rep["total"] > 0.9              # variance explained by the 6 parameters
    assert list(rep["variance_explained"]) == ["jaw_open", "jaw_advance", "lip_protrusion", "lip_stretch",
                                               "upper_lip_raise", "lower_lip_lower"]
    assert rep["variance_explained"]["jaw_open"] == max(rep["variance_explained"].values())
    assert 0 < rep["noise_floor_mm"]["jitter"] < 0.5 and rep["landmark_fit_nme_median"] < 0.005
    for part in ("skin", "upper_teeth", "lower_teeth", "mouth_cavity", "eye", "skull"):
        assert (clone.part == PARTS.index(part)).any(), part
    lower, upper = PARTS.index("lower_teeth"), PARTS.index("upper_teeth")
    M3 = clone.M3
    assert np.abs(M3[clone.part == lower]).max() > 0.1 and np.abs(M3[clone.part == upper]).max() == 0
    # the skull is static but for its seam with the face oval (the oval copy and two rings)
    moving_skull = np.abs(M3[clone.part == PARTS.index("skull")]).max((1, 2)) > 0
    assert 0 < moving_skull.sum() <= 3 * len(topo.FACE_OVAL)
    # the key frames: [a] opens the lips wider than [afa] and [upu] (the detector says so)
    assert clone.texture_names == ("a", "afa", "upu")
    kf = clone.info["key_frames"]
    gap = topo.lip_aperture(pw_landmarks.points)
    assert gap[kf["a"]["frame"]] > max(gap[kf["afa"]["frame"]], gap[kf["upu"]["frame"]]) and gap[kf["a"]["frame"]] > 0.1
    f = clone.fapu()
    assert 55 < f["ES"] * 1024 < 75 and 40 < f["MW"] * 1024 < 65 and 12 < f["MNS"] * 1024 < 35
    from tracker.fap.params import realised_faps
    assert {3, 4, 5, 6, 7, 16, 17, 51, 52, 53, 54} <= set(realised_faps(clone))
    # an ordinary clone file: saved, loaded, exported
    p = save(clone, tmp_path / "pw.npz")
    back = load(p)
    assert np.array_equal(back.R0, clone.R0) and back.info["landmarks"]["topology"] == "mediapipe-478"
    assert main(["clone", "export", str(p), "-o", str(tmp_path / "pw.obj")]) == 0
    assert (tmp_path / "pw.obj").stat().st_size > 10_000
    # the key texture [a] holds the face: skin colours in the middle of the face region
    tex = clone.textures[0]
    assert 60 < tex[tex.shape[0] // 3, tex.shape[1] // 2].mean() < 250


def test_clone_from_video_refuses_unusable_clips(pw_video, pw_landmarks, landmarker_model, tmp_path):
    from tracker.clones.from_video import FromVideoError, FromVideoOptions, clone_from_video
    with pytest.raises(FromVideoError, match="10 usable frames"):
        clone_from_video([pw_video], options=FromVideoOptions(frames=(0, 10)), landmarks=[pw_landmarks],
                         landmarker=landmarker_model)
    with pytest.raises(FromVideoError, match="no open-mouth frame"):      # the closed mouth after speech
        clone_from_video([pw_video], options=FromVideoOptions(frames=(56, 75), min_frames=10),
                         landmarks=[pw_landmarks], landmarker=landmarker_model)


# ------------------------------------------------------------------- tracking
def test_tracking_real_video_agrees_with_the_detector(pw_clone, pw_track, pw_video):
    from tracker.tracking.agreement import agreement, read_transcripts
    tr = pw_track.track
    assert tr.n_frames == 75 and tr.count(Status.OK) >= 70, tr.status
    assert not any("does not match" in w for w in pw_track.warnings), pw_track.warnings
    texts = read_transcripts(pw_video.parent / "transcripts.csv")
    m = agreement(pw_clone, video_calibration(pw_video).cameras[0], tr, tr.landmarks, texts["pwij3p"])
    assert m["lip_aperture_r"] > 0.9, m
    assert m["landmark_nme"]["lips"] < 0.03, m
    assert m["closures_expected"] == 2 and m["all_closures_found"], m


def test_a_face_lost_for_some_frames_is_held_then_found_again(pw_clone, pw_video, tmp_path):
    from tracker.tracking.track import TrackOptions, track_videos
    cap = cv2.VideoCapture(str(pw_video))
    out = tmp_path / "gap.mp4"
    w = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"mp4v"), 25, (360, 288))
    n = 0
    while True:
        ok, f = cap.read()
        if not ok or n >= 40:
            break
        w.write(np.zeros_like(f) if 20 <= n < 24 else f)
        n += 1
    w.release()
    run = track_videos(pw_clone, video_calibration(out), [str(out)], TrackOptions())
    tr = run.track
    assert (tr.status[20:24] == Status.LOST).all() and np.isnan(tr.landmark_nme[20:24]).all()
    for a in (tr.P, tr.rotation, tr.translation):              # held from frame 19
        assert np.allclose(a[20:24], a[19])
    assert (tr.status[25:] == Status.OK).all() and np.nanmax(tr.landmark_nme[25:]) < 0.02
    assert any("no face found in 4 of 40" in w for w in run.warnings)


def test_leading_lost_frames_take_the_first_tracked_state(pw_clone, pw_video, tmp_path):
    from tracker.tracking.track import TrackOptions, track_videos
    cap = cv2.VideoCapture(str(pw_video))
    out = tmp_path / "lead.mp4"
    w = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"mp4v"), 25, (360, 288))
    for n in range(12):
        ok, f = cap.read()
        w.write(np.zeros_like(f) if n < 3 else f)
    w.release()
    tr = track_videos(pw_clone, video_calibration(out), [str(out)], TrackOptions()).track
    assert (tr.status[:3] == Status.LOST).all() and tr.status[3] != Status.LOST
    for a in (tr.P, tr.rotation, tr.translation):              # no made-up pose before the face
        assert np.allclose(a[:3], a[3])
    assert 500 < tr.translation[0, 2] < 2000                  # the face in front of the camera


def test_the_model_download_is_cached_at_once(monkeypatch, tmp_path, landmarker_model):
    """No network in the tests: urlopen answers with the shared bundle's bytes; the cache file must
    be usable at once, even inside an open Outputs transaction (it is not an output)."""
    import io
    import urllib.request
    from render.files import Outputs
    data = landmarker_model.read_bytes()
    monkeypatch.setattr(urllib.request, "urlopen", lambda url, timeout=None: io.BytesIO(data))
    monkeypatch.delenv("FAPCLONE_LANDMARKER")
    monkeypatch.setenv("FAPCLONE_CACHE", str(tmp_path / "cache"))
    with Outputs():
        p = resolve_model()
        assert p == tmp_path / "cache" / "face_landmarker.task" and p.read_bytes() == data
        Landmarker(p).close()
    monkeypatch.setattr(urllib.request, "urlopen", lambda url, timeout=None: io.BytesIO(b"<html>nope</html>"))
    monkeypatch.setenv("FAPCLONE_CACHE", str(tmp_path / "cache2"))
    with pytest.raises(LandmarkError, match="download"):
        resolve_model()
    assert not (tmp_path / "cache2" / "face_landmarker.task").exists()


def test_clone_from_an_image_sequence(pw_video, tmp_path, landmarker_model):
    from tracker.clones.from_video import FromVideoOptions, clone_from_video
    d = tmp_path / "frames"
    d.mkdir()
    cap = cv2.VideoCapture(str(pw_video))
    n = 0
    while True:
        ok, f = cap.read()
        if not ok:
            break
        cv2.imwrite(str(d / f"f{n:03d}.png"), f)
        n += 1
    clone, rep = clone_from_video([str(d / "*.png")], options=FromVideoOptions(texture_size=256),
                                  landmarker=landmarker_model)
    assert rep["frames"] == 75 and rep["total"] > 0.9


def test_a_clone_of_someone_else_is_reported(pw_video, default_clone):
    from tracker.tracking.track import TrackOptions, track_videos
    run = track_videos(default_clone, video_calibration(pw_video), [str(pw_video)], TrackOptions())
    assert np.nanmedian(run.track.landmark_nme) > 0.015
    assert any("does not match" in w for w in run.warnings)
    assert run.track.count(Status.OK) == 0                        # no frame of the wrong clone is `ok`


def test_face_psnr_of_the_own_clone(pw_clone, pw_track, pw_video):
    from tracker.rig.video import open_views
    from tracker.tracking.agreement import face_psnr
    with open_views([str(pw_video)]) as mv:
        frames = [cv2.cvtColor(v[0], cv2.COLOR_BGR2RGB) for v in mv][:20]
    psnr = face_psnr(pw_clone, video_calibration(pw_video).cameras[0], pw_track.track, frames)
    assert len(psnr) == 20 and np.nanmean(psnr) > 28, psnr


def test_bilabials_and_closures():
    from tracker.tracking.agreement import bilabials, closure_events
    assert [bilabials(s) for s in ("bin blue at f two now", "place white in j three please",
                                   "lay blue at x four now", "set blue in a one again")] == [2, 2, 1, 1]
    a = np.array([0.5, 0.5, 8, 9, 0.4, 0.3, 9, 10, 8, 1.0, 9, 0.5, 0.5])
    assert closure_events(a) == [(4, 5), (9, 9)]          # the closed mouth at rest is not an event


# ------------------------------------------------------------------------ CLI
def _run(*args, env_extra=None):
    import os
    env = dict(os.environ, **(env_extra or {}))
    return subprocess.run([sys.executable, "-m", "tracker", *args], capture_output=True, text=True, env=env)


def test_cli_landmarks_track_without_calibration_and_fap(pw_video, tmp_path, pw_clone):
    lm = tmp_path / "lm.npz"
    r = _run("landmarks", str(pw_video), "-o", str(lm), "--json", "--quiet")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["detected"] == 75 and load_landmarks(lm).n_frames == 75
    cp = save(pw_clone, tmp_path / "pw.npz")
    tp = tmp_path / "track.npz"
    r = _run("track", "--clone", str(cp), "--video", str(pw_video), "-o", str(tp), "--quiet")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["frames"] == 75 and out["landmark_nme_median"] < 0.01
    from tracker.tracking.track import load_track
    saved = load_track(tp)                                    # the per-frame lip flags are in the file
    assert saved.extras["lip_contact"].shape == (75,) and saved.extras["lip_contact"].sum() >= 20
    assert saved.extras["landmark_overruled"].shape == (75,)
    fap = tmp_path / "speech.fap"
    assert main(["fap", "from-params", str(tp), "--clone", str(cp), "-o", str(fap)]) == 0
    from tracker.fap.fapfile import read_fap
    s = read_fap(fap)
    assert s.n_frames == 75 and s.masks[:, 47:50].all()      # the head rotation of the track comes along
    ov = tmp_path / "overlay.mp4"
    assert main(["overlay", "--clone", str(cp), "--video", str(pw_video), "--track", str(tp),
                 "--landmarks", str(lm), "-o", str(ov)]) == 0
    assert cv2.VideoCapture(str(ov)).get(cv2.CAP_PROP_FRAME_COUNT) == 75


def test_cli_real_video_bad_inputs(tmp_path, pw_video):
    black = tmp_path / "black.mp4"
    w = cv2.VideoWriter(str(black), cv2.VideoWriter_fourcc(*"mp4v"), 25, (160, 120))
    for _ in range(8):
        w.write(np.zeros((120, 160, 3), np.uint8))
    w.release()
    for args, msg in (
            (("clone", "from-video", str(black), "-o", str(tmp_path / "c.npz")), "no face found"),
            (("track", "--clone", "default", "--video", str(black), "-o", str(tmp_path / "t.npz")), "no face found"),
            (("landmarks", str(black), "-o", str(tmp_path / "l.npz")), "no face found"),
            (("clone", "from-video", str(pw_video), "--frames", "56:75", "-o", str(tmp_path / "c.npz")),
             "19 usable frames"),
            (("track", "--clone", "default", "--video", str(pw_video), "--video", str(pw_video), "-o",
              str(tmp_path / "t.npz")), "need a calibration file"),
            (("track", "--clone", "default", "--video", str(pw_video), "--fov-deg", "500", "-o",
              str(tmp_path / "t.npz")), "fov-deg"),
    ):
        r = _run(*args)
        assert r.returncode == 2, (args, r.stderr)
        lines = [ln for ln in r.stderr.splitlines() if ln.startswith("fapclone:")]
        assert lines and msg in lines[-1] and "Traceback" not in r.stderr, (args, r.stderr)
    assert not any(tmp_path.glob("[ctl].npz"))
    r = _run("demo", "--real", str(black), "--out", str(tmp_path / "nodemo" / "sub"))
    assert r.returncode == 2 and "no face found" in r.stderr and not (tmp_path / "nodemo").exists()
    r = _run("landmarks", str(pw_video), "-o", str(tmp_path / "l.npz"),
             env_extra={"FAPCLONE_LANDMARKER": str(tmp_path / "missing.task")})
    assert r.returncode == 2 and "FAPCLONE_LANDMARKER" in r.stderr and "Traceback" not in r.stderr


def test_demo_real_end_to_end(pw_video, tmp_path):
    out = tmp_path / "demo"
    r = _run("demo", "--real", str(pw_video), "--out", str(out), "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    m = json.loads(r.stdout)
    for f in ("side_by_side.mp4", "overlay.mp4", "speech.fap", "speech.fba", "real_metrics.json", "speaker.npz"):
        assert (out / f).is_file(), f
    assert m["lip_aperture_r"] > 0.9 and m["all_closures_found"] and m["face_psnr_db"] > 28
    assert m["fap"]["psnr"]["decoded_db"] > 40
    cap = cv2.VideoCapture(str(out / "side_by_side.mp4"))
    assert cap.get(cv2.CAP_PROP_FRAME_COUNT) == 75
    ok, frame = cap.read()
    assert ok and frame.shape[1] > 3 * 300          # original | speaker's clone | other


def test_working_levels_keep_the_face_size():
    from tracker.tracking.real import working_levels

    def face(iod):
        lm = np.zeros((478, 3))
        lm[33, :2], lm[263, :2] = (100.0, 200.0), (100.0 + iod, 200.0)
        return lm

    assert working_levels([face(66)], 60) == (0,)              # GRID: full resolution
    assert working_levels([face(166)], 60) == (1,)             # 720p: half
    assert working_levels([face(249), face(130)], 60) == (2, 1)  # 1080p: a quarter; per view
    assert working_levels([face(2000)], 60) == (4,)            # at most four halvings
    assert working_levels([face(249)], 0) == (0,)              # 0: full resolution
    assert working_levels([None], 60) == (0,)
    assert working_levels([None, face(249)], 60, previous=(1, 0)) == (1, 2)   # no face: keeps its level


def test_high_definition_video_is_tracked_like_the_original(pw_clone, pw_track, pw_video, tmp_path):
    """The clip upscaled 4× (1440×1152, lossless frames): the photometric fit runs at the clone's
    scale (a quarter, 360×288), the track agrees with the original's and the face PSNR is the same
    figure (its border erosion is relative to the face, not a fixed number of pixels)."""
    from tracker.tracking.agreement import face_psnr
    from tracker.tracking.track import TrackOptions, track_videos
    cap = cv2.VideoCapture(str(pw_video))
    native, hd = [], []
    for n in range(16):
        ok, f = cap.read()
        big = cv2.resize(f, (1440, 1152), interpolation=cv2.INTER_CUBIC)
        cv2.imwrite(str(tmp_path / f"f{n:02d}.png"), big, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        native.append(cv2.cvtColor(f, cv2.COLOR_BGR2RGB))
        hd.append(cv2.cvtColor(big, cv2.COLOR_BGR2RGB))
    frames = str(tmp_path / "*.png")
    cam_hd = video_calibration(frames).cameras[0]
    run = track_videos(pw_clone, video_calibration(frames), [frames], TrackOptions())
    tr, ref = run.track, pw_track.track
    assert run.stats.fit_sizes == ((360, 288),)
    assert (tr.status[1:] == Status.OK).all() and np.nanmedian(tr.landmark_nme) < 0.012, tr.landmark_nme
    gap = lambda t: pw_clone.feature_points(t.P)[:, pw_clone.fp_index("2.2"), 1] \
        - pw_clone.feature_points(t.P)[:, pw_clone.fp_index("2.3"), 1]
    assert np.corrcoef(gap(tr), gap(ref)[:16])[0, 1] > 0.95
    every2 = lambda t: Track(P=t.P[:16:2], rotation=t.rotation[:16:2], translation=t.translation[:16:2])
    psnr_native = np.nanmean(face_psnr(pw_clone, video_calibration(pw_video).cameras[0], every2(ref),
                                       native[::2]))
    psnr_same = np.nanmean(face_psnr(pw_clone, cam_hd, every2(ref), hd[::2]))   # the same states, in HD
    psnr_hd = np.nanmean(face_psnr(pw_clone, cam_hd, every2(tr), hd[::2]))
    assert abs(psnr_same - psnr_native) < 0.8 and psnr_hd > psnr_native - 1.0, (psnr_native, psnr_same, psnr_hd)
    full = track_videos(pw_clone, video_calibration(frames), [str(tmp_path / "f0[0-2].png")],
                        TrackOptions(fit_iod_px=0))
    assert full.stats.fit_sizes == ((1440, 1152),)


def test_a_hidden_mouth_is_flagged(pw_clone, pw_video, tmp_path, monkeypatch):
    """A skin-coloured patch over the mouth for 10 frames: the detector still answers and the fit
    looks plausible (a closed mouth), but the two disagree far more than on the rest of the clip,
    so those frames are `flagged`, not `ok` (TrackOptions.flag_nme_ratio); the image says so too:
    the flat patch leaves the mouth no contrast (`real.MIN_MOUTH_SNR`) and the closure costs 4 × the
    clip's closures (`real.CLOSED_RESIDUAL_RATIO`)."""
    from tracker.tracking import real
    from tracker.tracking.track import TrackOptions, track_videos
    cap = cv2.VideoCapture(str(pw_video))
    out = tmp_path / "hand.mp4"
    w = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"mp4v"), 25, (360, 288))
    for n in range(45):
        ok, f = cap.read()
        w.write(cv2.rectangle(f.copy(), (140, 170), (230, 230), (90, 120, 160), -1) if 30 <= n < 40 else f)
    w.release()
    run = track_videos(pw_clone, video_calibration(out), [str(out)], TrackOptions())
    st = run.track.status
    assert (st[30:40] == Status.FLAGGED).sum() >= 6, st
    assert (st[1:30] == Status.OK).all() and (st[41:] == Status.OK).all(), st
    assert any("flagged" in w for w in run.warnings), run.warnings
    loose = track_videos(pw_clone, video_calibration(out), [str(out)], TrackOptions(flag_nme_ratio=1e9))
    # without the ratio check the checks of frames beyond reach flag every one of them
    assert (loose.track.status[30:40] != Status.OK).all(), loose.track.status
    # what the ratio check adds over `aperture_std` (which flags 8 of the 10)
    monkeypatch.setattr(real, "MIN_MOUTH_SNR", 0.0)
    monkeypatch.setattr(real, "CLOSED_RESIDUAL_RATIO", np.inf)
    looser = track_videos(pw_clone, video_calibration(out), [str(out)], TrackOptions(flag_nme_ratio=1e9))
    assert (looser.track.status[30:40] == Status.OK).sum() > (st[30:40] == Status.OK).sum(), looser.track.status


def test_the_disagreement_ratio_adapts_to_a_lasting_change():
    """A lasting 4× rise of the landmark error (e.g. a head turned away) is flagged at first and
    becomes the norm after half the FLAG_NME_WINDOW (a short one stays flagged:
    test_a_hidden_mouth_is_flagged); before FLAG_NME_AFTER earlier frames the ratio is not used."""
    from types import SimpleNamespace

    from tracker.tracking.real import FLAG_NME_WINDOW, LandmarkTracker
    from tracker.tracking.track import TrackOptions
    t = SimpleNamespace(nme=[0.005] * 100, opt=TrackOptions())
    flags = []
    for _ in range(FLAG_NME_WINDOW):
        t.nme.append(0.02)                       # step() appends a frame's error before the check
        flags.append(LandmarkTracker._disagrees(t, 0.02))
    half = FLAG_NME_WINDOW // 2
    assert all(flags[:half - 1]) and not any(flags[half + 1:]), flags
    assert not LandmarkTracker._disagrees(SimpleNamespace(nme=[0.005] * 3 + [0.02], opt=TrackOptions()), 0.02)


# ------------------------------------------------- issue 18: a clone from any clip, lip contact
def _write_clip(src, path, frames):
    """Frames `frames` (a range) of video `src` written losslessly enough (mp4v) to `path`."""
    cap = cv2.VideoCapture(str(src))
    out = None
    for n in range(max(frames) + 1):
        ok, f = cap.read()
        assert ok
        if n in frames:
            if out is None:
                out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (f.shape[1], f.shape[0]))
            out.write(f)
    out.release()
    return path


def _inner_gaps(clone, P=None):
    """Inner-lip pair gaps (mm, upper above lower) and the midline gap |FP2.2 − FP2.3| of a clone
    built from video, at P (neutral by default)."""
    from tracker.clones.from_video import inner_lip_gaps
    from tracker.tracking.landmark_fit import landmark_vertices
    P = np.zeros(clone.n_params) if P is None else P
    R = clone.R0 + (clone.M @ P).reshape(-1, 3)
    g, _ = inner_lip_gaps(R[landmark_vertices(clone)])
    F = clone.feature_points(P)
    return g, float(np.linalg.norm(F[clone.fp_index("2.2")] - F[clone.fp_index("2.3")]))


def test_the_closed_posture_has_the_inner_lips_touching(pw_build):
    clone, rep = pw_build
    g, mid = _inner_gaps(clone)
    assert mid <= 0.3 + 1e-6 and g.min() >= -1e-3                     # touching, not crossing
    c = rep["lip_contact"]
    assert c["gap_mm_before"] > c["gap_mm"] and not c["extrapolated"] and rep["warnings"] == []
    assert abs(c["gap_mm"] - mid) < 1e-3


def test_a_clip_without_a_closure_gets_a_clone_with_a_warning(pw_build, pw_video, pw_landmarks, landmarker_model):
    """pwij3p's frames 20–41 avoid every closure (the detector's smallest gap is 0.049 of the
    eye-corner distance): the closed posture is extrapolated from the lip modes to contact, and it
    lies near the closed posture the whole clip shows (its rest frames 56–74)."""
    from tracker.clones.from_video import CLOSED, FromVideoOptions, clone_from_video
    from tracker.clones.build import kabsch
    assert topo.lip_aperture(pw_landmarks.points[20:42]).min() > 2 * CLOSED
    clone, rep = clone_from_video([pw_video], options=FromVideoOptions(texture_size=256, frames=(20, 42)),
                                  landmarker=landmarker_model, landmarks=[pw_landmarks])
    assert len(rep["warnings"]) == 1 and "never close" in rep["warnings"][0]
    assert rep["lip_contact"]["extrapolated"] and rep["lip_contact"]["gap_mm_before"] > 3.0
    g, mid = _inner_gaps(clone)
    assert mid <= 0.3 + 1e-6 and g.min() >= -1e-3
    # against the whole clip's rest posture (its own neutral is a closed frame), rigidly aligned
    full = pw_build[0]
    from tracker.tracking.landmark_fit import landmark_vertices
    A, B = clone.R0[landmark_vertices(clone)], full.R0[landmark_vertices(full)]
    R, t = kabsch(A[list(topo.STATIC)], B[list(topo.STATIC)])
    A = A @ R.T + t
    lips = list(topo.LIPS)
    assert np.sqrt(((A[lips] - B[lips]) ** 2).sum(-1).mean()) < 1.5
    assert rep["total"] > 0.9


def test_cli_clone_from_clips_without_closure_two_clips_and_two_people(pw_video, grid, tmp_path):
    env_run = dict(capture_output=True, text=True, timeout=300)
    a = _write_clip(pw_video, tmp_path / "a.mp4", range(0, 38))
    b = _write_clip(pw_video, tmp_path / "b.mp4", range(38, 75))
    r = subprocess.run([sys.executable, "-m", "tracker", "clone", "from-video", str(pw_video), "--frames", "20:42",
                        "-o", str(tmp_path / "open.npz"), "--texture-size", "256"], **env_run)
    assert r.returncode == 0, r.stderr
    warn = [ln for ln in r.stderr.splitlines() if ln.startswith("fapclone: warning:")]
    assert len(warn) == 1 and "never close" in warn[0] and "Traceback" not in r.stderr
    # two clips of one speaker combine their postures
    r = subprocess.run([sys.executable, "-m", "tracker", "clone", "from-video", str(a), str(b), "-o",
                        str(tmp_path / "ab.npz"), "--texture-size", "256", "--json"], **env_run)
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["frames"] == 75 and rep["identity"]["videos"] == 2 and rep["identity"]["max_shape_distance_mm"] < 0.8
    assert rep["lip_contact"]["gap_mm"] <= 0.3 and rep["warnings"] == []
    # two people: refused with the reason, nothing written
    r = subprocess.run([sys.executable, "-m", "tracker", "clone", "from-video", str(a), str(grid / "lbax4n.mpg"),
                        "-o", str(tmp_path / "two.npz"), "--texture-size", "256"], **env_run)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "show different people" in r.stderr and r.stderr.startswith("fapclone: error:")
    assert not (tmp_path / "two.npz").exists()


class _MoustacheDetector:
    """The real MediaPipe landmarker whose inner-lip points are read `open_iod` of the
    inter-ocular distance apart on `frames` (as under a moustache: the detector sees a gap of
    0.04–0.05 where the lips are closed): the detector is wrong there, the pixels are not."""

    def __init__(self, landmarker, frames, open_iod=0.045):
        self.inner, self.frames, self.open_iod, self.n = landmarker, set(frames), open_iod, 0

    def detect(self, rgb, t_ms):
        faces = self.inner.detect(rgb, t_ms)
        if self.n in self.frames and faces:
            lm = faces[0][0].copy()
            d = 0.5 * self.open_iod * float(topo.interocular_px(lm))
            lm[list(topo.INNER_LIP_UPPER[1:-1]), 1] -= d
            lm[list(topo.INNER_LIP_LOWER[1:-1]), 1] += d
            faces = [(lm,) + tuple(faces[0][1:])] + list(faces[1:])
        self.n += 1
        return faces


def test_the_pixels_overrule_a_detector_that_reads_closed_lips_open(pw_clone, pw_video, landmarker_model):
    """pwij3p's rest frames 56–74 (lips closed: the detector's gap ≤ 0.007) read 0.045 open by a
    detector misled as by a moustache: the photometric fit keeps the lips closed and each such frame
    says `landmark_overruled`; where the detector is right (the open frames) it is never overruled."""
    from tracker.tracking.real import LandmarkTracker
    from tracker.tracking.track import TrackOptions
    cal = video_calibration(pw_video)
    cap = cv2.VideoCapture(str(pw_video))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    wrong = range(56, 75)
    with Landmarker(landmarker_model) as lm:
        tk = LandmarkTracker(pw_clone, cal.cameras, TrackOptions(), _MoustacheDetector(lm, wrong), fps=25.0)
        gaps, seen = [], []
        for f in frames:
            r = tk.step([f])
            st = r.state
            seen.append(r.landmarks)
            F = pw_clone.feature_points(st.P)
            gaps.append(float(np.linalg.norm(F[pw_clone.fp_index("2.2")] - F[pw_clone.fp_index("2.3")])))
    gaps, over = np.array(gaps), np.array(tk.landmark_overruled)
    assert len(over) == len(frames) == 75
    assert over[list(wrong)].mean() >= 0.8                                # the pixels win on the misread frames
    assert np.median(gaps[list(wrong)]) <= 1.0
    aperture = topo.lip_aperture(np.stack(seen))
    assert not over[aperture > 0.07].any()                                # never where the detector sees a clear opening


def test_the_track_reports_lip_contact_and_overruled_frames(pw_track, pw_clone, pw_landmarks, tmp_path):
    """Per frame: lip_contact where the detector calls the lips closed (fitted to contact), and
    landmark_overruled; both saved and loaded with the track. On the clean clip the fit keeps the
    closed frames closed (|FP2.2 − FP2.3| median ≤ 1 mm, was 1.17 mm before the contact term)."""
    from tracker.tracking.track import TrackError, load_track, save_track
    tr = pw_track.track
    closed = topo.lip_aperture(pw_landmarks.points) <= 0.02
    over, contact = tr.extras["landmark_overruled"], tr.extras["lip_contact"]
    assert over.dtype == bool and contact.dtype == bool
    assert np.array_equal(contact & ~over, closed & ~over)          # overruled frames may be held closed
    assert over.sum() <= 3                                           # the clean clip: the detector is right
    F = np.array([pw_clone.feature_points(p) for p in tr.P])
    gap = np.linalg.norm(F[:, pw_clone.fp_index("2.2")] - F[:, pw_clone.fp_index("2.3")], axis=1)
    assert np.median(gap[closed]) <= 1.0 and np.median(gap[~closed]) > 3.0
    back = load_track(save_track(tmp_path / "t.npz", tr))
    assert np.array_equal(back.extras["lip_contact"], contact)
    assert np.array_equal(back.extras["landmark_overruled"], over)
    with pytest.raises(TrackError, match="lip_contact"):
        save_track(tmp_path / "bad.npz", tr.with_extras(lip_contact=contact[:-1]))
    assert not (tmp_path / "bad.npz").exists()


def test_contact_landmarks_and_the_contact_term(pw_clone, pw_landmarks):
    from tracker.tracking.landmark_fit import contact_landmarks, contact_terms, lip_contact_model
    up, lo = list(topo.INNER_LIP_UPPER[1:-1]), list(topo.INNER_LIP_LOWER[1:-1])
    closed, opened = pw_landmarks.points[60], pw_landmarks.points[22]        # rest / [a]-like opening
    c, applied = contact_landmarks(closed)
    assert applied and np.allclose(c[up, :2], c[lo, :2]) and np.array_equal(c[:, 2], closed[:, 2])
    assert np.abs(c[up, :2] - closed[up, :2]).max() < 1.0                    # the detector was nearly closed
    o, applied = contact_landmarks(opened)
    assert not applied and np.array_equal(o, opened)
    # the contact term: zero at the contact neutral, its gradient the cost's (finite differences)
    con = lip_contact_model(pw_clone)
    g0 = con.gaps(np.zeros(pw_clone.n_params))                              # the vertical gaps at contact
    assert g0.min() >= -1e-3 and g0.max() <= 0.5
    st = State(np.zeros(pw_clone.n_params), np.eye(3), np.zeros(3))
    H, g, cost = contact_terms(con, st, 0.1)
    assert cost == 0 and np.allclose(g, 0)
    st = State(np.array([0.8, 0.1, -0.3, 0.2, 0.4, -0.5]), np.eye(3), np.zeros(3))
    H, g, cost = contact_terms(con, st, 0.1, weight=2.0)
    eps = 1e-6
    for k in range(pw_clone.n_params):
        d = np.zeros(pw_clone.n_params + 6)
        d[k] = eps
        num = (contact_terms(con, st.step(d), 0.1, weight=2.0)[2] - contact_terms(con, st.step(-d), 0.1, weight=2.0)[2]) / (2 * eps)
        assert abs(num - g[k]) <= 1e-4 * max(1.0, abs(g[k])), k
    assert np.allclose(g[pw_clone.n_params:], 0) and np.all(np.linalg.eigvalsh(H) >= -1e-9)


def test_identity_of_two_clips(pw_landmarks, landmarker_model, grid):
    """One person's two halves are one person; two GRID speakers are two (check_identity)."""
    from tracker.clones.from_video import (FromVideoError, FromVideoOptions, IDENTITY_MM, _camera, check_identity,
                                           landmark_capture)
    from tracker.landmarks.topology import canonical_face
    can = canonical_face(landmarker_model).vertices
    lb = detect_landmarks(grid / "lbax4n.mpg", landmarker_model)
    tracks = [pw_landmarks, pw_landmarks, lb]
    cams = [_camera(t, 30.0) for t in tracks]
    one = landmark_capture(tracks, [(0, n) for n in range(37)] + [(1, n) for n in range(37, 75)], can, cams)
    rep = check_identity(one, ["a", "b", "c"])
    assert rep["videos"] == 2 and 0 < rep["max_shape_distance_mm"] < 0.6 * IDENTITY_MM
    two = landmark_capture(tracks, [(0, n) for n in range(37)] + [(2, n) for n in range(75)], can, cams)
    with pytest.raises(FromVideoError, match="a and c show different people"):
        check_identity(two, ["a", "b", "c"])


# ------------------------------------------ issue 18 follow-up: closures at the edge, frames beyond reach
def _track_with(detector_factory, clone, video, landmarker_model):
    """Step a LandmarkTracker over every frame of `video` with a detector wrapping the real MediaPipe;
    returns the tracker and the per-frame |FP2.2 − FP2.3| gaps (mm) and statuses."""
    from tracker.tracking.real import LandmarkTracker
    from tracker.tracking.track import TrackOptions
    cal = video_calibration(video)
    cap = cv2.VideoCapture(str(video))
    gaps, status = [], []
    with Landmarker(landmarker_model) as lm:
        tk = LandmarkTracker(clone, cal.cameras, TrackOptions(), detector_factory(lm), fps=25.0)
        while True:
            ok, f = cap.read()
            if not ok:
                break
            r = tk.step([f])
            F = clone.feature_points(r.state.P)
            gaps.append(float(np.linalg.norm(F[clone.fp_index("2.2")] - F[clone.fp_index("2.3")])))
            status.append(r.status)
    return tk, np.array(gaps), np.array(status)


def test_slightly_open_detector_readings_of_closed_lips_are_fitted_closed(pw_clone, pw_video, landmarker_model):
    """pwij3p's closed rest frames 56–74 read slightly open (inner-lip points 0.022 of the eye-corner
    distance further apart: aperture ≈ 0.03, between CONTACT_APERTURE and the overrule's 0.035, where
    MediaPipe reads many closures dlib calls closed): fitted open and at contact, the image keeps the
    contact fit on about half of them (lip_contact; the others settle at 0.9–1.3 mm), halving the median gap."""
    from tracker.tracking.real import CONTACT_BAND_APERTURE
    rest = list(range(56, 75))
    tk, gaps, status = _track_with(lambda lm: _MoustacheDetector(lm, rest, open_iod=0.022), pw_clone, pw_video,
                                   landmarker_model)
    contact = np.array(tk.lip_contact)
    assert np.median(gaps[rest]) <= 0.6, gaps[rest]                  # 0.92 mm fitted open only
    assert contact[rest].mean() >= 0.4, contact[rest]               # the image kept the contact fit
    assert (status[rest] == Status.OK).mean() >= 0.8, status[rest]
    assert CONTACT_BAND_APERTURE >= 0.035


def test_a_face_too_small_to_resolve_the_lips_is_flagged(pw_clone, pw_video, tmp_path):
    """The same clip at 176×144 (≈ 32 px between the eye corners, 2 mm a pixel at the mouth): the
    image cannot fix the lip gap to APERTURE_STD_MM (`LandmarkTracker.aperture_std`), so the frames
    are flagged, where the clip at its own 360×288 is tracked ok (bench wild: 176×144 was `ok` with
    the gap 5 mm wrong)."""
    from tracker.tracking.track import TrackOptions, track_videos
    cap = cv2.VideoCapture(str(pw_video))
    small = tmp_path / "small.mp4"
    w = cv2.VideoWriter(str(small), cv2.VideoWriter_fourcc(*"mp4v"), 25, (176, 144))
    for n in range(30):
        ok, f = cap.read()
        w.write(cv2.resize(f, (176, 144), interpolation=cv2.INTER_AREA))
    w.release()
    st = track_videos(pw_clone, video_calibration(small), [str(small)], TrackOptions()).track.status
    assert (st[1:] == Status.FLAGGED).mean() >= 0.8, st


def test_clean_frames_have_the_lip_gap_fixed_by_the_image(pw_track):
    """On the clean clip no frame is beyond reach: every frame after the first is `ok`."""
    st = pw_track.track.status
    assert (st[1:] == Status.OK).all(), st


# ------------------------------------------ issue 18 items 1b, 2: contact in 3D, the aperture measured like the detectors'
def test_the_contact_term_holds_the_inner_lip_pairs_in_gap_and_depth(pw_clone):
    """The contact term holds each inner-lip pair's offset in y (the gap) and z (the depth) at the
    contact neutral's: with the gap alone the lips could touch as seen from the front and stay
    apart in 3D (pwij3p 42: 1.13 mm). The clone build's gaps are the same formula's y."""
    from tracker.clones.from_video import inner_lip_gaps
    from tracker.tracking.landmark_fit import (CONTACT_AXES, contact_terms, inner_lip_offsets, landmark_vertices,
                                               lip_contact_model)
    con = lip_contact_model(pw_clone)
    verts = landmark_vertices(pw_clone)
    assert CONTACT_AXES == (1, 2) and con.A.shape == (9, 2) and con.B.shape == (9, 2, pw_clone.n_params)
    P = np.array([0.8, 0.1, -0.3, 0.2, 0.4, -0.5])
    off = inner_lip_offsets(pw_clone.vertices(P)[verts])
    assert np.allclose(con.offsets(P), off[:, [1, 2]]) and np.allclose(con.gaps(P), off[:, 1])
    assert np.allclose(inner_lip_gaps(pw_clone.vertices(P)[verts])[0], off[:, 1])
    d = off - inner_lip_offsets(pw_clone.R0[verts])
    _, _, cost = contact_terms(con, State(P, np.eye(3), np.zeros(3)), 0.1)
    assert cost == pytest.approx(0.5 * ((d[:, 1:] / 0.1) ** 2).sum())
    assert cost > 1.01 * 0.5 * ((d[:, 1] / 0.1) ** 2).sum()                # the depth counts


def test_frames_fitted_at_contact_close_to_the_millimetre(pw_track, pw_clone):
    """Every frame of the clean clip fitted at contact (`lip_contact`: the detector, or the image at the
    edge, calls the lips closed) has its 3D gap |FP 2.2 − FP 2.3| ≤ 1 mm (before the contact held the
    depth, frame 42, the first of a /p/, stayed 1.13 mm open)."""
    from tracker.tracking.agreement import tracked_aperture
    tr = pw_track.track
    gap, con = tracked_aperture(pw_clone, tr.P), tr.extras["lip_contact"]
    assert con.sum() >= 25
    assert gap[con].max() <= 1.0, [(int(n), round(float(gap[n]), 2)) for n in np.flatnonzero(con & (gap > 1.0))]


def test_the_tracked_aperture_measured_like_the_detectors(pw_track, pw_clone, pw_video):
    """`tracked_image_aperture`: the fitted mesh's landmarks 13, 14, 33, 263 projected, as MediaPipe's
    `lip_aperture` (and dlib's `aperture68`) measures its own: same units as the detector's, closed
    where it is closed, open where it is open."""
    from tracker.tracking.agreement import tracked_image_aperture
    tr = pw_track.track
    cam = video_calibration(pw_video).cameras[0]
    a, det = tracked_image_aperture(pw_clone, cam, tr), topo.lip_aperture(tr.landmarks)
    assert a.shape == (75,) and np.isfinite(a).all()
    assert np.corrcoef(a, det)[0, 1] >= 0.97
    opened = det > 0.08
    assert 0.8 <= np.median(a[opened] / det[opened]) <= 1.25
    assert np.median(a[det <= 0.02]) <= 0.02


def test_reference_agreement_reports_the_share_closed_by_the_tracker_and_the_image_aperture():
    from tracker.tracking.agreement import CLOSED_BY_TRACKER_MM, reference_agreement
    ref = np.array([0.0, 0.0, 0.0, np.nan, 0.0, 1, 1, 1, 1, 1, 1])           # 4 closed frames, one without a face
    mp = np.array([0.0, 0.0, 0.0, 0.0, 1, 1, 1, 1, 1, 1, 1])
    tr = np.array([0.2, 0.9, 1.4, 0.1, 0.5, 9, 9, 9, 9, 9, 8])                 # mm: frame 2 stays open
    img = np.array([0.0, 0.01, 0.02, 0.0, 0.01, 0.1, 0.1, 0.12, 0.1, 0.1, 0.09])
    assert CLOSED_BY_TRACKER_MM == 1.0
    out = reference_agreement(tr, mp, ref, img)
    assert out["closed_by_tracker"] == 0.75 and out["closed_by_tracker_missed"] == [2]   # indices of the input
    assert out["tracker_image"]["lip_aperture_r"] == pytest.approx(
        np.corrcoef(np.delete(img, 3), np.delete(ref, 3))[0, 1], abs=1e-4)
    assert out["tracker_image"]["closure_recall"] == 1.0
    assert "tracker_image" not in reference_agreement(tr, mp, ref)
    none = reference_agreement(tr, mp, np.ones(11))
    assert none["closed_by_tracker"] is None and none["closed_by_tracker_missed"] == []
    json.dumps(out, allow_nan=False)
    with pytest.raises(FapcloneError, match="lengths differ"):
        reference_agreement(tr, mp, ref, img[:-1])


def test_a_closure_whose_first_frame_the_prediction_holds_open_is_closed(grid, landmarker_model):
    """lbbc2a 38, the first frame of a closure (closed to the eye, to MediaPipe and to dlib; the
    constant-velocity prediction still 4 mm open): the contact term of a detector-closed frame (σ
    CONTACT_SIGMA_CLOSED_MM) closes it to the millimetre, as every other frame the detector calls closed
    (at σ 0.1 mm it stayed 1.5 mm open)."""
    from tracker.clones.from_video import FromVideoOptions, clone_from_video
    from tracker.tracking.agreement import tracked_aperture
    from tracker.tracking.track import TrackOptions, track_videos
    video = grid / "lbbc2a.mpg"
    lm = detect_landmarks(video, landmarker_model)
    clone, _ = clone_from_video([video], options=FromVideoOptions(texture_size=256), landmarker=landmarker_model,
                                landmarks=[lm])
    tr = track_videos(clone, video_calibration(video), [str(video)], TrackOptions()).track
    gap = tracked_aperture(clone, tr.P)
    closed = topo.lip_aperture(tr.landmarks) <= 0.02
    assert closed[38] and gap[38] <= 1.0, gap[36:41]
    assert gap[closed].max() <= 1.0, [(int(n), round(float(gap[n]), 2)) for n in np.flatnonzero(closed & (gap > 1.0))]


def test_the_image_plane_aperture_of_a_clone_with_feature_points_only(default_clone):
    """A clone not built from video measures through its FPs 2.2, 2.3 (inner-lip midpoints) and 3.7,
    3.12 (outer eye corners): seen from the front and far, the projected gap over the projected
    eye-corner distance is their 3D ratio in the image plane (x, y)."""
    from tracker.tracking.agreement import tracked_image_aperture
    c = default_clone
    cam = pinhole_camera((360, 288), 10.0)
    P = np.zeros((2, c.n_params))
    P[1, 0] = 2.0 * c.param_std[0]                                        # jaw open
    tr = Track(P, rotation=np.tile([0.0, np.pi, 0.0], (2, 1)), translation=np.tile([0.0, 0.0, 3000.0], (2, 1)))
    a = tracked_image_aperture(c, cam, tr)
    F = np.array([c.feature_points(p) for p in P])[:, [c.fp_index(k) for k in ("2.2", "2.3", "3.7", "3.12")], :2]
    want = np.linalg.norm(F[:, 0] - F[:, 1], axis=1) / np.linalg.norm(F[:, 2] - F[:, 3], axis=1)
    assert np.allclose(a, want, rtol=0.02, atol=1e-4) and a[1] > a[0] + 0.05


# ------------------------------------ issue 18: clone building weights the lip landmarks by the pixels
def _lips_rms(a, b):
    """RMS distance (mm) of the lip landmarks of two clones built from video at their closed
    postures (P = 0), rigidly aligned on the rigid landmarks."""
    from tracker.clones.build import kabsch
    from tracker.tracking.landmark_fit import landmark_vertices
    A, B = a.R0[landmark_vertices(a)], b.R0[landmark_vertices(b)]
    R, t = kabsch(A[list(topo.STATIC)], B[list(topo.STATIC)])
    A = A @ R.T + t
    lips = list(topo.LIPS)
    return float(np.sqrt(((A[lips] - B[lips]) ** 2).sum(-1).mean()))


def test_clone_building_weights_the_lip_landmarks_by_their_photometric_consistency(
        pw_build, pw_video, pw_landmarks, landmarker_model):
    """pwij3p's closed rest frames 56–74 read 0.045 open (`_MoustacheDetector`, as under a
    moustache). Believed outright, those landmarks give a clone whose closed lips lie 2.4 mm RMS from
    the clean clone's, and tracking it with the misled detector leaves the rest frames ~4.8 mm open.
    Weighted by the pixels, exactly those frames are suspect (weight 0, their inner lips the
    photometric fit's), the closed lips come within 0.5 mm of the clean clone's and the rest frames
    are tracked closed again. The clean clip has no suspect frame and gives the same clone."""
    from tracker.clones.from_video import FromVideoOptions, clone_from_video
    wrong = range(56, 75)
    with Landmarker(landmarker_model) as lm:
        det = _MoustacheDetector(lm, wrong)
        det.model = lm.model                                  # as recorded in the LandmarkTrack
        misread = detect_landmarks(pw_video, landmarker=det)
    assert topo.lip_aperture(misread.points[list(wrong)]).min() > 0.04
    built = {w: clone_from_video([pw_video], options=FromVideoOptions(texture_size=256, lip_weights=w),
                                 landmarker=landmarker_model, landmarks=[misread]) for w in (False, True)}
    (plain, plain_rep), (weighted, rep) = built[False], built[True]
    clean, clean_rep = pw_build
    lw = rep["lip_weights"]
    assert "lip_weights" not in plain_rep
    suspect = {f["frame"] for f in lw["suspect_frames"]}
    assert suspect <= set(wrong) and len(suspect) >= 17 and lw["suspect"] == len(suspect) and lw["rebuilt"]
    assert len(lw["weights"]) == lw["frames"] == rep["frames"] == 75
    assert all((w == 0.0) == (n in suspect) for n, w in enumerate(lw["weights"]))
    assert json.loads(json.dumps(lw)) == lw
    # the closed posture: near the clean clone's with the weights, far without
    assert _lips_rms(plain, clean) > 1.5 and _lips_rms(weighted, clean) < 0.5
    g, mid = _inner_gaps(weighted)
    assert mid <= 0.3 + 1e-6 and g.min() >= -1e-3
    # tracked with the misled detector, the rest frames close again
    gap = {}
    for key, c in (("plain", plain), ("weighted", weighted)):
        tk, gaps, _ = _track_with(lambda lm: _MoustacheDetector(lm, wrong), c, pw_video, landmarker_model)
        gap[key] = float(np.median(gaps[list(wrong)]))
    assert gap["plain"] > 2.0 and gap["weighted"] <= 1.0, gap
    # a clean clip: nothing suspect, the clone is the unweighted one
    assert clean_rep["lip_weights"]["suspect"] == 0 and "consistency" in clean_rep["seconds"]
    unweighted, unweighted_rep = clone_from_video([pw_video], options=FromVideoOptions(texture_size=256, lip_weights=False),
                                                  landmarker=landmarker_model, landmarks=[pw_landmarks])
    assert unweighted_rep["key_frames"] == clean_rep["key_frames"]
    assert np.allclose(unweighted.R0, clean.R0, atol=1e-6) and np.allclose(unweighted.M, clean.M, atol=1e-6)


def test_cli_clone_from_video_reports_the_lip_weights(pw_video, tmp_path):
    """`clone from-video --json` reports the lip landmarks' weights: per frame, the suspect frames,
    the first pass's frames; on the clean clip nothing is suspect."""
    out = tmp_path / "pw.npz"
    r = _run("clone", "from-video", str(pw_video), "-o", str(out), "--texture-size", "256", "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    lw = rep["lip_weights"]
    assert lw["frames"] == rep["frames"] == len(lw["weights"]) == 75
    assert lw["suspect"] == 0 and lw["suspect_frames"] == [] and set(lw["weights"]) == {1.0}
    assert 20 <= lw["first_pass_frames"] < 75 and lw["rebuilt"]         # pwij3p has 2 frames in the band
    assert rep["seconds"]["consistency"] > 0 and rep["seconds"]["rebuild"] > 0
    assert load(out).n_params == 6
    r = _run("clone", "from-video", str(pw_video), "-o", str(tmp_path / "believed.npz"), "--texture-size", "256",
             "--frames", "0:30", "--no-lip-weights", "--json")          # the detector believed: no weighing
    assert r.returncode == 0, r.stderr
    assert "lip_weights" not in json.loads(r.stdout) and "consistency" not in json.loads(r.stdout)["seconds"]


def test_a_clip_whose_every_closure_is_misread_is_weighted_in_rounds(pw_build, pw_video, landmarker_model):
    """Every frame of pwij3p the detector calls closed (29, aperture ≤ 0.02) read 0.045 open, as for
    a speaker with a moustache: believed, the clip never closes and the extrapolated closed lips
    lie 7.2 mm RMS from the clean clone's. The first pass (no closed frame) finds 3 suspect frames;
    each rebuilt clone finds more, until the suspect frames stop changing (at most
    LIP_WEIGHT_ROUNDS weighings): the closed lips come within 1 mm of the clean clone's."""
    from tracker.clones.from_video import LIP_WEIGHT_ROUNDS, FromVideoOptions, clone_from_video
    clean, _ = pw_build
    with Landmarker(landmarker_model) as lm:
        closed = [n for n, a in enumerate(topo.lip_aperture(detect_landmarks(pw_video, landmarker=lm).points))
                  if a <= 0.02]
        det = _MoustacheDetector(lm, closed)
        det.model = lm.model
        misread = detect_landmarks(pw_video, landmarker=det)
    assert len(closed) >= 20 and topo.lip_aperture(misread.points).min() > 0.04
    plain, plain_rep = clone_from_video([pw_video], options=FromVideoOptions(texture_size=256, lip_weights=False),
                                        landmarker=landmarker_model, landmarks=[misread])
    weighted, rep = clone_from_video([pw_video], options=FromVideoOptions(texture_size=256),
                                     landmarker=landmarker_model, landmarks=[misread])
    lw = rep["lip_weights"]
    assert "never close" in plain_rep["warnings"][0] and _lips_rms(plain, clean) > 3.0
    assert 2 <= lw["rounds"] <= LIP_WEIGHT_ROUNDS and len(lw["suspect_per_round"]) == lw["rounds"]
    assert lw["suspect_per_round"][0] < lw["suspect"]                 # each rebuilt clone sees more
    suspect = {f["frame"] for f in lw["suspect_frames"]}
    assert len(suspect & set(closed)) >= 0.7 * len(closed) and len(suspect - set(closed)) <= 2
    assert _lips_rms(weighted, clean) < 1.0
    g, mid = _inner_gaps(weighted)
    assert mid <= 0.3 + 1e-6 and g.min() >= -1e-3
