"""Lit OpenGL playback (render/gl.py): pixel-exact geometry against Camera.project, lighting,
background, bad input; a lit front + profile PNG and a jaw-opening mp4 of the default clone."""
from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import cv2
import numpy as np
import pytest
import trimesh

from render import gl
from render.camera import Camera, look_at, so3_exp
from render.clone import Clone
from render.errors import FapcloneError


def make_clone(X, faces, texture=None, M=None, fp=None) -> Clone:
    """A minimal valid Clone around a mesh (uniform or given texture, random-free)."""
    X = np.asarray(X, dtype=np.float64)
    V = len(X)
    tex = np.full((8, 8, 3), 255, np.uint8) if texture is None else texture
    fp = np.arange(min(V, 4)) if fp is None else np.asarray(fp)
    return Clone(
        name="test", R0=X, M=np.zeros((3 * V, 6)) if M is None else M,
        faces=np.asarray(faces, np.int32),
        uv=np.stack([0.5 + np.arctan2(X[:, 0], X[:, 2] + 1e-9) / (2 * np.pi),
                     np.clip(0.5 - X[:, 1] / (2 * np.abs(X).max()), 0, 1)], -1),
        part=np.zeros(V, np.int8), mobile=np.ones(V, bool), textures=np.stack([tex] * 3),
        key_postures=np.eye(3, 6) * 2, texture_names=("a", "afa", "upu"), blend_sigma=1.0,
        param_names=tuple(f"p{i}" for i in range(6)), param_meanings=("",) * 6,
        param_ranges=np.array([[-3.0, 3.0]] * 6), fp_labels=tuple(f"2.{i + 1}" for i in range(len(fp))),
        fp_vertices=np.stack([fp, fp, fp], 1), fp_weights=np.tile([1.0, 0.0, 0.0], (len(fp), 1)))


def markers_clone(centres, radius=4.0) -> Clone:
    """Small spheres (closed, outward CCW) at the given model points."""
    octa = trimesh.creation.icosphere(2, radius=1.0)
    Xs, Fs = [], []
    for i, c in enumerate(centres):
        Xs.append(np.asarray(octa.vertices) * radius + c)
        Fs.append(np.asarray(octa.faces) + i * len(octa.vertices))
    return make_clone(np.concatenate(Xs), np.concatenate(Fs))


def test_projection_matrix_maps_pixels_like_opencv():
    K = np.array([[410.0, 1.5, 150.3], [0, 395.0, 131.7], [0, 0, 1]])
    Pm = gl.projection_gl(K, 320, 240, 10.0, 1e4)
    Xc = np.array([[30.0, -20.0, 500.0], [-80.0, 60.0, 700.0]])
    Xgl = np.c_[Xc[:, 0], -Xc[:, 1], -Xc[:, 2], np.ones(2)]
    clip = Xgl @ Pm.T
    ndc = clip[:, :3] / clip[:, 3:]
    window = np.c_[(ndc[:, 0] + 1) / 2 * 320, (1 - ndc[:, 1]) / 2 * 240]  # rows downwards
    u = K[0, 0] * Xc[:, 0] / Xc[:, 2] + K[0, 1] * Xc[:, 1] / Xc[:, 2] + K[0, 2]
    v = K[1, 1] * Xc[:, 1] / Xc[:, 2] + K[1, 2]
    np.testing.assert_allclose(window - 0.5, np.c_[u, v], atol=1e-9)
    assert np.all((ndc[:, 2] > -1) & (ndc[:, 2] < 1))


def test_undistort_inverts_distortion():
    cam = Camera(np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]]), [-0.3, 0.1, 0.002, -0.001, 0.01],
                 np.eye(3), np.zeros(3), (320, 240))
    rng = np.random.default_rng(1)
    Xc = np.c_[rng.uniform(-0.5, 0.5, (50, 2)), np.ones(50)]
    uv = cam.project(Xc)
    np.testing.assert_allclose(gl.undistort_normalised(cam, uv), Xc[:, :2], atol=1e-9)


def _blob_centroids(alpha, expected):
    """Coverage-weighted centroid of the blob nearest each expected pixel."""
    n, lab = cv2.connectedComponents((alpha > 0).astype(np.uint8))
    v, u = np.mgrid[: alpha.shape[0], : alpha.shape[1]]
    found = []
    for e in expected:
        best = None
        for k in range(1, n):
            m = lab == k
            w = alpha[m]
            c = np.array([(u[m] * w).sum(), (v[m] * w).sum()]) / w.sum()
            if best is None or np.linalg.norm(c - e) < np.linalg.norm(best - e):
                best = c
        found.append(best)
    return np.array(found)


@pytest.mark.parametrize("dist", [[], [-0.25, 0.08, 0.003, -0.002, 0.0]])
def test_rendered_points_land_on_projected_pixels(dist):
    # markers spread over the image, a rotated head, a rotated off-centre camera with skew
    centres = np.array([[x, y, 0.0] for x in (-90, -30, 30, 90) for y in (-60, 0, 60)])
    clone = markers_clone(centres)
    K = np.array([[420.0, 0.8, 171.3], [0, 405.0, 112.6], [0, 0, 1]])
    R, t = look_at([40.0, -30.0, -60.0], [0.0, 0.0, 600.0], up=(0, 1, 0))
    cam = Camera(K, dist, R, t, (320, 240))
    rotation, translation = np.array([np.pi * 0.97, 0.1, -0.05]), np.array([5.0, -8.0, 620.0])
    with gl.Renderer(clone, lighting=gl.Lighting(ambient=1.0, diffuse=0.0), background=(0, 0, 0)) as r:
        rgb, alpha = r.render_rgba(cam, np.zeros(6), rotation, translation)
    expected = cam.project(centres @ so3_exp(rotation).T + translation)
    assert np.all((expected > 5) & (expected < [315, 235]))
    found = _blob_centroids(alpha, expected)
    err = np.linalg.norm(found - expected, axis=1)
    assert err.max() < 0.1, err
    # the white markers come out white where fully covered
    assert rgb[alpha > 0.99].min() > 250


def _sphere(n=3, radius=80.0):
    m = trimesh.creation.icosphere(n, radius=radius)
    return np.asarray(m.vertices), np.asarray(m.faces)


def test_lighting_ambient_directional_and_gain():
    X, F = _sphere()
    clone = make_clone(X, F, texture=np.full((8, 8, 3), 150, np.uint8))
    cam = Camera(np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]]), [], np.eye(3), np.zeros(3), (320, 240))
    ambient_only = gl.Lighting(ambient=1.0, diffuse=0.0)
    with gl.Renderer(clone, lighting=ambient_only, background=(0, 0, 0)) as r:
        flat = r.render(cam, np.zeros(6), translation=(0, 0, 500)).astype(float)
        bright = r.render(cam, np.zeros(6), translation=(0, 0, 500), gain=1.2).astype(float)
    inside = flat[..., 0] > 0
    inner = cv2.erode(inside.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert abs(np.median(flat[inner]) - 150) <= 3          # ambient 1 reproduces the albedo
    assert abs(np.median(bright[inner] / flat[inner]) - 1.2) < 0.02
    # light from the left of the image (travelling +x): the left half is brighter
    side = gl.Lighting(ambient=0.2, diffuse=0.8, direction=(1.0, 0.0, 0.3))
    with gl.Renderer(clone, lighting=side, background=(0, 0, 0)) as r:
        lit = r.render(cam, np.zeros(6), translation=(0, 0, 500)).astype(float)
    assert lit[120, 130, 0] > lit[120, 190, 0] + 40


def test_background_image_and_posture_change():
    X, F = _sphere(2)
    rng = np.random.default_rng(0)
    M = np.zeros((3 * len(X), 6))
    M[2::3, 0] = 20.0 * (X[:, 2] > 60)   # p0 pushes the front cap forward
    tex = rng.integers(0, 255, (3, 16, 16, 3), dtype=np.uint8)
    clone = make_clone(X, F, M=M)
    clone = Clone(**{**clone.__dict__, "textures": tex})
    bg = np.zeros((60, 80, 3), np.uint8)
    bg[:, :40] = (255, 0, 0)
    cam = Camera(np.array([[200.0, 0, 160], [0, 200, 120], [0, 0, 1]]), [], np.eye(3), np.zeros(3), (320, 240))
    with gl.Renderer(clone, background=bg) as r:
        a = r.render(cam, np.zeros(6), translation=(0, 0, 600))
        b = r.render(cam, np.array([2.0, 0, 0, 0, 0, 0]), translation=(0, 0, 600))
        np.testing.assert_array_equal(r.blended_texture(np.zeros(6)), clone.blended_texture(np.zeros(6)))
    assert tuple(a[5, 5]) == (255, 0, 0) and tuple(a[5, 300]) == (0, 0, 0)
    assert np.abs(a.astype(int) - b.astype(int)).sum() > 1000   # texture blend and shape changed


def test_bad_input():
    X, F = _sphere(1)
    clone = make_clone(X, F)
    cam = Camera(np.array([[200.0, 0, 160], [0, 200, 120], [0, 0, 1]]), [], np.eye(3), np.zeros(3), (64, 48))
    with gl.Renderer(clone) as r:
        with pytest.raises(FapcloneError, match="P must have shape"):
            r.render(cam, np.zeros(5))
        with pytest.raises(FapcloneError, match="rotation"):
            r.render(cam, np.zeros(6), rotation=np.zeros(4))
        with pytest.raises(FapcloneError, match="Camera"):
            r.render(np.eye(3), np.zeros(6))
        with pytest.raises(FapcloneError, match="gain"):
            r.render(cam, np.zeros(6), gain=float("nan"))
    with pytest.raises(FapcloneError, match="background"):
        gl.Renderer(clone, background=(1, 2))
    with pytest.raises(FapcloneError, match="direction"):
        gl.Renderer(clone, lighting=gl.Lighting(direction=(0, 0, 0)))


def test_default_clone_lit_front_profile_png(tmp_path, default_clone):
    from render.overlay import project_feature_points
    from tracker.rig import synth

    cams, rot, trans = synth.rig(default_clone)
    jaw = np.zeros(6)
    jaw[default_clone.param_names.index("jaw_open")] = 4.0
    with gl.Renderer(default_clone) as r:
        n = default_clone.vertex_normals()[default_clone.fp_vertices[:, 0]] @ so3_exp(rot).T
        F0 = default_clone.feature_points(np.zeros(6)) @ so3_exp(rot).T + trans
        for cam in cams:   # every feature point facing the camera lies on the rendered head
            _, alpha = r.render_rgba(cam, np.zeros(6), rot, trans)
            ray = F0 - cam.center
            facing = (n * ray).sum(1) / np.linalg.norm(ray, axis=1) < -0.3
            uv = project_feature_points(default_clone, cam, np.zeros(6), rot, trans)[facing]
            uv = uv[np.all((uv >= 0) & (uv <= [319, 239]), 1)]
            assert len(uv) > 20
            assert alpha[np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)].min() > 0.5
            assert 0.3 < alpha.mean() < 0.95                     # the face fills most of the frame
        closed = r.render(cams[0], np.zeros(6), rot, trans).astype(float)
        opened = r.render(cams[0], jaw, rot, trans).astype(float)
    uv = project_feature_points(default_clone, cams[0], jaw, rot, trans)
    mid = (uv[default_clone.fp_index("2.2")] + uv[default_clone.fp_index("2.3")]) / 2
    u, v = np.round(mid).astype(int)
    assert opened[v - 2:v + 3, u - 4:u + 5].mean() < closed[v - 2:v + 3, u - 4:u + 5].mean() - 30
    img = synth.preview(default_clone)
    assert img.shape == (240, 642, 3)
    assert cv2.imwrite(str(tmp_path / "lit_front_profile.png"), img[..., ::-1])


def test_play_jaw_opening_mp4(tmp_path, default_clone):
    from tracker.cli import main

    P = np.zeros((13, 6))
    P[:, default_clone.param_names.index("jaw_open")] = 4.5 * np.sin(np.linspace(0, np.pi, 13))
    np.savez(tmp_path / "jaw.npz", P=P, fps=25.0)
    out = tmp_path / "jaw_open.mp4"
    assert main(["play", "--clone", "default", "--params", str(tmp_path / "jaw.npz"), "-o", str(out)]) == 0
    cap = cv2.VideoCapture(str(out))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 13
    ok, first = cap.read()
    for _ in range(6):
        ok, mid = cap.read()
    assert ok and np.abs(first.astype(int) - mid.astype(int)).mean() > 1.0
