"""Synthetic recordings (tracker/rig/synth.py), playback sequences (tracker/playback.py) and the `synth` /
`play` commands."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from render.camera import so3_exp, so3_log
from render.overlay import project_feature_points
from tracker import playback
from tracker.rig import synth
from tracker.rig.calibration import load_calibration
from tracker.cli import main


def read_video(path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    cap.release()
    return frames


def test_speech_trajectory_rate_closures_and_range(default_clone):
    rng = np.random.default_rng(4)
    fps, F = 25.0, 250
    P, phones = synth.speech_trajectory(default_clone, F, fps, rng)
    vis = synth.capture_visemes(default_clone)
    assert P.shape == (F, 6) and np.all(np.isfinite(P))
    speech = [p for p in phones if p[0] != "sil"]
    rate = len(speech) / (F / fps)
    assert 8.0 <= rate <= 15.0, rate          # 10-15 phones/s, minus pauses and closure holds
    bilabials = [p for p in phones if synth.is_bilabial(p[0])]
    assert bilabials, "a 10 s sequence should contain bilabials"
    for label, n0, n1 in bilabials:          # real closures: the captured posture, held 2-3 frames
        assert 2 <= n1 - n0 + 1 <= 3
        np.testing.assert_array_equal(P[n0:n1 + 1], np.repeat(vis[label][None], n1 - n0 + 1, 0))
    np.testing.assert_array_equal(P[0], vis["sil"])
    np.testing.assert_array_equal(P[-1], vis["sil"])
    lo, hi = np.min(list(vis.values()), 0), np.max(list(vis.values()), 0)
    assert np.all(P >= lo - 1e-9) and np.all(P <= hi + 1e-9)   # PCHIP does not overshoot
    assert np.abs(np.diff(P, axis=0)).max() < 6.0               # smooth at 25 fps


def test_head_motion_bounds_and_continuity(default_clone):
    opt = synth.SynthOptions(seconds=6.0, seed=2)
    rec = synth.plan(default_clone, opt)
    _, rot0, trans0 = synth.rig(default_clone)
    R0 = so3_exp(rot0)
    rel = np.einsum("ji,fjk->fik", R0, so3_exp(rec.rotation))        # R_base^T · R
    angle = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert angle.max() <= 8.0 * np.sqrt(3) + 1e-6 and angle.max() > 3.0
    d = rec.translation - trans0
    assert np.abs(d).max() <= 15.0 + 1e-9 and np.abs(d).max() > 8.0
    assert np.linalg.norm(np.diff(rec.rotation, axis=0), axis=1).max() < 0.05   # no axis flips
    assert np.abs(np.diff(d, axis=0)).max() < 3.0


def test_rig_frames_the_face_in_both_views(default_clone):
    cams, rot, trans = synth.rig(default_clone, 320, 240, profile_deg=75.0)
    assert np.allclose(cams[0].R, np.eye(3)) and np.allclose(cams[0].t, 0)
    ang = np.degrees(np.arccos(np.clip(cams[1].R[2] @ cams[0].R[2], -1, 1)))
    assert abs(ang - 75.0) < 1e-6
    for cam in cams:
        uv = project_feature_points(default_clone, cam, np.zeros(6), rot, trans)
        inside = np.all((uv > 0) & (uv < [319, 239]), 1)
        assert inside.mean() > 0.9
    uv = project_feature_points(default_clone, cams[0], np.zeros(6), rot, trans)
    face = uv[[default_clone.fp_index(s) for s in ("2.1", "11.1")], 1]
    assert 150 < face[0] - face[1] < 235                          # chin to hairline: most of 240 px
    left = uv[default_clone.fp_index("3.5"), 0]                   # the face's left eye: image right
    assert left > uv[default_clone.fp_index("3.6"), 0]


def test_light_gains_and_degrade():
    g = synth.light_gains(11, 0.2)
    assert g[0] == pytest.approx(0.8) and g[-1] == pytest.approx(1.2) and np.all(np.diff(g) > 0)
    img = np.full((100, 100, 3), 128, np.uint8)
    noisy = synth.degrade(img, np.random.default_rng(0), noise=0.02)
    assert abs((noisy.astype(float) - 128).std() - 0.02 * 255) < 0.2
    blurred = synth.degrade(np.pad(img, ((0, 0), (0, 100), (0, 0))), np.random.default_rng(0), blur=2.0)
    assert 0 < blurred[50, 101, 0] < 128


def test_options_and_clone_checks(default_clone):
    with pytest.raises(synth.SynthError, match="noise"):
        synth.SynthOptions(noise=-0.1)
    with pytest.raises(synth.SynthError, match="blackout"):
        synth.SynthOptions(blackout=(3, 0))
    with pytest.raises(synth.SynthError, match="blackout starts"):
        synth.plan(default_clone, synth.SynthOptions(seconds=1.0, blackout=(100, 2)))
    bare = type(default_clone)(**{**default_clone.__dict__, "visemes": {}})
    with pytest.raises(synth.SynthError, match="visemes"):
        synth.plan(bare, synth.SynthOptions(seconds=1.0))


def test_synth_cli_two_seconds_outputs_load(tmp_path, default_clone):
    out = tmp_path / "rec"
    rc = main(["synth", "--speaker", "default", "--seconds", "2", "--seed", "3", "--out", str(out),
               "--noise", "0.008", "--blackout", "20:3", "--light-drift", "0.2"])
    assert rc == 0
    gt = np.load(out / "groundtruth.npz")
    F = 50
    assert gt["P"].shape == (F, 6) and gt["rotation"].shape == (F, 3) and gt["translation"].shape == (F, 3)
    assert float(gt["fps"]) == 25.0 and gt["blackout"][20:23].all() and gt["blackout"].sum() == 3
    idx = gt["point_index"]
    X = default_clone.vertices(gt["P"][7])[idx] @ so3_exp(gt["rotation"][7]).T + gt["translation"][7]
    np.testing.assert_allclose(gt["points"][7], X, atol=1e-3)
    assert json.loads(str(gt["meta"]))["options"]["seed"] == 3
    cams = load_calibration(out / "calib.json")
    assert len(cams) == 2 and cams[0].size == (320, 240)
    views = [read_video(out / f"view{i}.mp4") for i in range(2)]
    for frames in views:
        assert len(frames) == F and frames[0].shape == (240, 320, 3)
        assert frames[21].max() == 0 and frames[19].mean() > 30       # blackout, then a face
    # the face is where the ground truth puts it: the nose tip is on the (skin-coloured) face
    uv = project_feature_points(default_clone, cams[0], gt["P"][5], gt["rotation"][5], gt["translation"][5])
    u, v = np.round(uv[default_clone.fp_index("9.3")]).astype(int)
    b, g, r = views[0][5][v, u].astype(int)
    assert r > b + 20
    # light drift: the same face is brighter at the end than at the start
    assert views[0][-1].astype(float).mean() > views[0][0].astype(float).mean() + 5


def test_play_cli_and_bad_input(tmp_path, default_clone, capsys):
    P = np.zeros((6, 6))
    P[:, 0] = np.linspace(0, 4, 6)
    np.savez(tmp_path / "p.npz", P=P)
    out = tmp_path / "jaw.mp4"
    assert main(["play", "--clone", "default", "--params", str(tmp_path / "p.npz"), "-o", str(out)]) == 0
    frames = read_video(out)
    assert len(frames) == 6
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).sum() > 10000
    capsys.readouterr()

    def fails(argv, match):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and match in err, err

    np.savez(tmp_path / "bad.npz", P=np.zeros((4, 5)))
    fails(["play", "--params", str(tmp_path / "bad.npz"), "-o", str(tmp_path / "x.mp4")], "P must be")
    fails(["play", "--params", str(tmp_path / "missing.npz"), "-o", str(tmp_path / "x.mp4")], "not found")
    np.savez(tmp_path / "rot.npz", P=P, rotation=np.zeros((6, 4)))
    fails(["play", "--params", str(tmp_path / "rot.npz"), "-o", str(tmp_path / "x.mp4")], "rotation")
    bad = {"format": "fapclone-calibration", "version": 1, "views": [
        {"size": [320, 240], "K": [[500, 0, 160], [0, 500, 120]], "dist": [], "R": np.eye(3).tolist(),
         "t": [0, 0, 0]}]}
    (tmp_path / "c.json").write_text(json.dumps(bad))
    fails(["play", "--params", str(tmp_path / "p.npz"), "--calib", str(tmp_path / "c.json"),
           "-o", str(tmp_path / "x.mp4")], "K")
    fails(["play", "--params", str(tmp_path / "p.npz"), "--view", "3", "-o", str(tmp_path / "x.mp4")], "view")
    fails(["synth", "--seconds", "1", "--out", str(tmp_path / "s"), "--blackout", "a:b"], "blackout")
    fails(["synth", "--speaker", str(tmp_path / "nope.npz"), "--out", str(tmp_path / "s")], "nope.npz")
    assert not (tmp_path / "x.mp4").exists() and not (tmp_path / "s").exists()


def test_play_fap_files(tmp_path, default_clone, shared_data):
    from tracker.fap.params import stream_from_params
    from tracker.fap.fapfile import write_fap

    # a jaw opening and a head turn, coded as FAPs by the clone, played back through interpretation
    P = np.zeros((8, 6))
    P[:, 0] = np.linspace(0, 4, 8)
    rot = synth.rig(default_clone)[1]
    rotation = np.array([so3_log(so3_exp(rot) @ so3_exp([0, a, 0])) for a in np.linspace(0, 0.2, 8)])
    write_fap(stream_from_params(default_clone, P, rotation, fps=25.0), tmp_path / "jaw.fap")
    seq = playback.load_sequence(str(tmp_path / "jaw.fap"), default_clone)
    assert np.abs(seq.P[:, 0] - P[:, 0]).max() < 0.1
    np.testing.assert_allclose(so3_exp(seq.rotation), so3_exp(rotation), atol=1e-3)
    out = tmp_path / "jaw_fap.mp4"
    assert main(["play", "--params", str(tmp_path / "jaw.fap"), "-o", str(out)]) == 0
    frames = read_video(out)
    assert len(frames) == 8 and np.abs(frames[0].astype(int) - frames[-1].astype(int)).mean() > 1.0
    # a real file (Greta, 1 frame) plays
    real = shared_data / "fap_samples" / "greta" / "AU_Interpolation_1270.fap"
    assert main(["play", "--params", str(real), "-o", str(tmp_path / "greta.mp4")]) == 0
    assert len(read_video(tmp_path / "greta.mp4")) == 1


def test_views_of_different_canvas_sizes_share_one_renderer(default_clone):
    """Two distorted views of different sizes (640x480 and 320x240) render with one Renderer:
    a mesh bound in one GL context must not be drawn by another."""
    from render.camera import Camera
    from render.gl import Renderer
    K1 = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    K2 = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    dist = np.array([-0.05, 0.01, 0.0, 0.0, 0.0])
    cams = [Camera(K1, dist, np.eye(3), np.zeros(3), (640, 480)),
            Camera(K2, dist, np.eye(3), np.zeros(3), (320, 240))]
    with Renderer(default_clone) as r:
        imgs = [r.render(c, np.zeros(6)) for c in cams for _ in range(2)]
    assert imgs[0].shape == (480, 640, 3) and imgs[2].shape == (240, 320, 3)
    assert imgs[0].std() > 10 and imgs[2].std() > 10
