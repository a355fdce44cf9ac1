"""Overlays (render/overlay.py): drawn points land on the projected feature points (±0.5 px),
wireframe culling, lip contours, the side-by-side compositor, bad input."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from render import overlay
from render.camera import Camera, look_at, so3_exp
from render.clone import Clone
from render.errors import FapcloneError

LIP_LABELS = ("8.1", "8.2", "8.3", "8.4", "8.5", "8.6", "8.7", "8.8", "8.9", "8.10",
              "2.2", "2.3", "2.4", "2.5", "2.6", "2.7", "2.8", "2.9")


def sphere_clone(seed=0) -> Clone:
    """A sphere 'head' with a random articulatory basis and lip-like feature points (barycentric)."""
    m = trimesh.creation.icosphere(3, radius=80.0)
    X = np.asarray(m.vertices)
    V = len(X)
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(3 * V, 6)) * (X[:, 2] > 30).repeat(3)[:, None]
    front = np.flatnonzero(np.asarray(m.triangles_center)[:, 2] > 60)
    tri = rng.choice(front, len(LIP_LABELS), replace=False)
    w = rng.dirichlet(np.ones(3), len(LIP_LABELS))
    return Clone(
        name="sphere", R0=X, M=M, faces=np.asarray(m.faces, np.int32),
        uv=np.stack([0.5 + np.arctan2(X[:, 0], X[:, 2]) / (2 * np.pi), 0.5 - X[:, 1] / 160], -1),
        part=np.zeros(V, np.int8), mobile=X[:, 2] > 30, textures=np.full((3, 4, 4, 3), 128, np.uint8),
        key_postures=np.eye(3, 6), texture_names=("a", "afa", "upu"), blend_sigma=1.0,
        param_names=tuple(f"p{i}" for i in range(6)), param_meanings=("",) * 6,
        param_ranges=np.array([[-3.0, 3.0]] * 6), fp_labels=LIP_LABELS,
        fp_vertices=np.asarray(m.faces)[tri].astype(np.int64), fp_weights=w)


def camera(dist=(-0.2, 0.05, 0.001, 0.002, 0.0)) -> Camera:
    R, t = look_at([60.0, -20.0, 0.0], [0.0, 0.0, 600.0], up=(0, 1, 0))
    return Camera(np.array([[900.0, 0, 157.2], [0, 880.0, 123.9], [0, 0, 1]]), dist, R, t, (320, 240))


POSE = (np.array([np.pi * 0.95, 0.12, 0.05]), np.array([3.0, -4.0, 600.0]))


def test_pose_points_matches_definition():
    X = np.random.default_rng(2).normal(size=(5, 3))
    r, t = POSE
    np.testing.assert_allclose(overlay.pose_points(X, r, t), (so3_exp(r) @ X.T).T + t, atol=1e-12)


def test_drawn_feature_points_land_on_projected_points():
    clone, cam = sphere_clone(), camera()
    P = np.array([0.5, -1.0, 0.3, 0.0, 0.8, -0.2])
    expected = cam.project(overlay.pose_points(clone.feature_points(P), *POSE))
    assert np.all((expected > 3) & (expected < [317, 237]))
    black = np.zeros((240, 320, 3), np.uint8)
    uv = overlay.project_feature_points(clone, cam, P, *POSE)
    np.testing.assert_allclose(uv, expected, atol=1e-9)
    v, u = np.mgrid[:240, :320]
    for i, e in enumerate(expected):   # one point per image: centroid of the drawn disc
        img = overlay.draw_points(black, uv[i:i + 1], color=(255, 255, 255), radius=2.0)
        w = img[..., 0].astype(float)
        c = np.array([(u * w).sum(), (v * w).sum()]) / w.sum()
        assert np.linalg.norm(c - e) <= 0.5, (clone.fp_labels[i], c, e)
    # and all at once through the model-level call
    img = overlay.draw_feature_points(black, clone, cam, P, *POSE, color=(255, 255, 255))
    lit = img[np.clip(np.round(expected[:, 1]).astype(int), 0, 239),
              np.clip(np.round(expected[:, 0]).astype(int), 0, 319), 0]
    assert np.all(lit > 100)


def test_wireframe_culls_back_faces_and_covers_the_head():
    clone, cam = sphere_clone(), camera(dist=())
    black = np.zeros((240, 320, 3), np.uint8)
    Xw = overlay.posed_vertices(clone, np.zeros(6), *POSE)
    tri = overlay.front_faces(clone, cam, Xw)
    assert 0.4 < len(tri) / len(clone.faces) < 0.6          # about half a sphere faces the camera
    img = overlay.draw_wireframe(black, clone, cam, np.zeros(6), *POSE, color=(0, 255, 0))
    centre = np.round(cam.project(POSE[1])).astype(int)
    patch = img[centre[1] - 20:centre[1] + 20, centre[0] - 20:centre[0] + 20, 1]
    assert (patch > 0).mean() > 0.2                           # dense lines over the face
    assert img[..., 0].max() == 0 and img[:, :25].max() == 0   # green only, nothing left of the head


def test_lip_contours_chain_corner_to_corner():
    clone, cam = sphere_clone(), camera()
    chains = overlay.lip_contours(clone)
    assert len(chains) == 4
    F0, _ = clone.fp_basis()
    for ch in chains:
        assert np.all(np.diff(F0[ch, 0]) >= 0)
    names = [{clone.fp_labels[i] for i in ch} for ch in chains]
    assert names[0] == set(overlay.OUTER_LIP[0]) and names[3] == set(overlay.INNER_LIP[1])
    img = overlay.draw_lip_contours(np.zeros((240, 320, 3), np.uint8), clone, cam, np.zeros(6), *POSE)
    assert img.any()
    full = overlay.draw_model(np.zeros((240, 320), np.uint8), clone, cam, np.zeros(6), *POSE)
    assert full.shape == (240, 320, 3) and full.any()


def test_side_by_side_sizes_and_labels():
    a = np.full((240, 320, 3), 50, np.uint8)
    b = np.full((120, 100), 200, np.uint8)
    c = np.zeros((240, 160, 3), np.float32) + 0.5
    out = overlay.side_by_side([a, b, c], labels=["front", "profile", ""], gap=4)
    assert out.shape == (240, 320 + 4 + 200 + 4 + 160, 3) and out.dtype == np.uint8
    assert out[5:10, 2:30].max() == 255                         # the caption is written
    assert np.all(out[200, 330] == 200) and np.all(out[200, 600] == 128)
    assert np.all(out[:, 320:324] == 0)
    small = overlay.side_by_side([a, a], height=120, gap=0)
    assert small.shape == (120, 320, 3)


def test_bad_input():
    clone, cam = sphere_clone(), camera()
    with pytest.raises(FapcloneError):
        overlay.draw_points(np.zeros((4, 4, 4)), [[1, 1]])
    with pytest.raises(FapcloneError, match="rotation"):
        overlay.draw_feature_points(np.zeros((8, 8, 3), np.uint8), clone, cam, np.zeros(6), np.zeros(2), POSE[1])
    with pytest.raises(FapcloneError, match="P must have shape"):
        overlay.draw_wireframe(np.zeros((8, 8, 3), np.uint8), clone, cam, np.zeros(7), *POSE)
    with pytest.raises(FapcloneError, match="labels"):
        overlay.side_by_side([np.zeros((4, 4, 3), np.uint8)], labels=["a", "b"])
    with pytest.raises(FapcloneError):
        overlay.side_by_side([])
