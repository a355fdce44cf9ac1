"""Visibility pass: exact z-buffer rasterizer, pyrender id pass, masks, samples."""
import os

import numpy as np
import pytest

from render.camera import Camera
from render.clone import face_geometry, vertex_normals
from render.errors import FapcloneError
from render.raster import (edge_mask, grazing_mask, rasterize, rasterize_gl, rasterize_numpy,
                           visible_samples)

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


def pinhole(W=64, H=48, f=60.0, dist=()):
    return Camera(np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]]), dist, np.eye(3), np.zeros(3),
                  (W, H))


def quad(z, half=20.0, cx=0.0):
    """Two triangles facing the camera (normal −z), CCW seen from the camera."""
    X = np.array([[-half + cx, -half, z], [half + cx, -half, z], [half + cx, half, z], [-half + cx, half, z]])
    # seen from −z looking +z with y down: (0, 3, 2) … orientation checked by the front-facing test
    return X, np.array([[0, 3, 2], [0, 2, 1]])


@pytest.fixture(params=[rasterize, rasterize_numpy], ids=["numba", "numpy"])
def raster_fn(request):
    return request.param


def test_quad_coverage_barycentrics_depth(raster_fn):
    cam = pinhole()
    X, F = quad(100.0)
    r = raster_fn(cam, X, F)
    u = cam.project(X)
    xs, ys = np.meshgrid(np.arange(64), np.arange(48))
    inside = (xs >= u[:, 0].min()) & (xs <= u[:, 0].max()) & (ys >= u[:, 1].min()) & (ys <= u[:, 1].max())
    assert np.array_equal(r.tri_id >= 0, inside)
    m = r.tri_id >= 0
    Xs = np.einsum("nk,nkc->nc", r.bary[m].astype(np.float64), X[F[r.tri_id[m]]])
    assert np.abs(cam.project(Xs) - np.stack([xs[m], ys[m]], 1)).max() < 1e-3
    assert np.allclose(r.depth[m], 100.0, atol=1e-3)
    assert np.all(np.isinf(r.depth[~m])) and np.all(r.tri_id[~m] == -1)


def test_back_faces_culled_and_nearest_wins(raster_fn):
    cam = pinhole()
    X, F = quad(100.0)
    assert np.all(raster_fn(cam, X, F[:, ::-1]).tri_id == -1)
    X2, F2 = quad(80.0, half=8.0, cx=5.0)
    Xa = np.concatenate([X, X2])
    Fa = np.concatenate([F, F2 + 4])
    r = raster_fn(cam, Xa, Fa)
    near = np.isin(r.tri_id, [2, 3])
    assert near.sum() > 30
    assert np.allclose(r.depth[near], 80.0, atol=1e-3)
    # the same surfaces win regardless of triangle order (ties on a quad's diagonal may swap)
    r2 = raster_fn(cam, Xa, Fa[::-1])
    assert np.array_equal(np.isin(r2.tri_id, [0, 1]), near)
    assert np.array_equal(r2.tri_id >= 0, r.tri_id >= 0)
    assert np.allclose(r2.depth, r.depth)


def test_perspective_correct_barycentrics_on_tilted_plane(raster_fn):
    cam = pinhole()
    X = np.array([[-30.0, -20.0, 60.0], [30.0, -20.0, 140.0], [0.0, 25.0, 90.0]])
    F = np.array([[0, 2, 1]])
    r = raster_fn(cam, X, F)
    if (r.tri_id < 0).all():
        r = raster_fn(cam, X, F[:, ::-1])
        F = F[:, ::-1]
    m = r.tri_id >= 0
    Xs = np.einsum("nk,nkc->nc", r.bary[m].astype(np.float64), X[F[r.tri_id[m]]])
    ys, xs = np.nonzero(m)
    # the surface point of each pixel projects back onto the pixel centre (perspective-correct)
    assert np.abs(cam.to_camera(Xs)[:, 2] - r.depth[m]).max() < 1e-3
    assert np.abs(cam.project(Xs) - np.stack([xs, ys], 1)).max() < 1e-3


def test_edge_and_grazing_masks():
    cam = pinhole()
    X, F = quad(100.0)
    r = rasterize(cam, X, F)
    e = edge_mask(r)
    ys, xs = np.nonzero(r.tri_id >= 0)
    border = (xs == xs.min()) | (xs == xs.max()) | (ys == ys.min()) | (ys == ys.max())
    assert np.array_equal(e[ys, xs], border)
    tri, bary, pix = visible_samples(r, e)
    assert len(tri) == (~border).sum()
    assert np.allclose(bary.sum(1), 1) and np.all(r.tri_id[pix[:, 1], pix[:, 0]] == tri)
    assert not grazing_mask(cam, face_geometry(X, F)).any()
    Xg = X.copy()
    Xg[:, 2] = 100.0 + X[:, 0] * 30       # nearly edge-on
    assert grazing_mask(cam, face_geometry(Xg, F)).all()


def test_grazing_mask_vs_cosines(default_clone):
    """The square-root-free test = |cos(normal, view ray)| < min_cos, from the camera frame."""
    from tracker.benchmarks import bench_rig
    cams, Rh, th = bench_rig(default_clone, 320, 240)
    Xw, F = default_clone.R0 @ Rh.T + th, default_clone.faces
    for cam in cams:
        Xc = cam.to_camera(Xw)
        a, b, c = Xc[F[:, 0]], Xc[F[:, 1]], Xc[F[:, 2]]
        n, ray = np.cross(b - a, c - a), (a + b + c) / 3
        cos = np.abs((n * ray).sum(1)) / (np.linalg.norm(n, axis=1) * np.linalg.norm(ray, axis=1))
        for min_cos in (0.15, 0.5):
            mask = grazing_mask(cam, face_geometry(Xw, F), min_cos)
            assert 0 < mask.sum() < len(F)
            assert np.array_equal(mask, cos < min_cos)


def test_vertex_normals_vs_accumulated_face_normals(default_clone):
    from render.shading import surface_normals
    X, F = default_clone.vertices(np.full(6, 0.5)), default_clone.faces
    fn = np.cross(X[F[:, 1]] - X[F[:, 0]], X[F[:, 2]] - X[F[:, 0]])
    ref = np.zeros_like(X)
    for k in range(3):
        np.add.at(ref, F[:, k], fn)
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    n = vertex_normals(X, F)
    assert np.allclose(n, ref, atol=1e-12)
    assert np.array_equal(vertex_normals(X, F, face_geometry(X, F).normals), n)
    assert np.array_equal(default_clone.vertex_normals(np.full(6, 0.5)), n)
    t = np.arange(len(F))
    assert np.allclose(surface_normals(n, F, t, np.eye(3)[t % 3]), n[F[t, t % 3]])   # at a corner


def test_default_clone_exact_vs_opengl(default_clone):
    from tracker.benchmarks import bench_rig
    c = default_clone
    cams, Rh, th = bench_rig(c, 320, 240)
    Xw = c.vertices(np.zeros(c.n_params)) @ Rh.T + th
    for cam in cams:
        a = rasterize(cam, Xw, c.faces)
        b = rasterize_gl(cam, Xw, c.faces)
        gl = b.tri_id >= 0
        assert gl.sum() > 0.3 * (a.tri_id >= 0).sum()   # MSAA-blended edges are dropped
        assert not (gl & (a.tri_id < 0)).any()
        agree = (a.tri_id == b.tri_id)[gl].mean()
        assert agree >= 0.99, agree
        same = gl & (a.tri_id == b.tri_id)
        assert np.abs(a.bary[same] - b.bary[same]).max() < 1e-4


def test_compiled_and_numpy_rasterizers_agree(default_clone):
    from render.camera import sample_grid
    from tracker.benchmarks import bench_rig
    c = default_clone
    cams, Rh, th = bench_rig(c, 320, 240)
    Xw = c.vertices(np.array(c.visemes["a"])) @ Rh.T + th
    for cam in cams + [sample_grid(cams[1], 2)]:
        a, b = rasterize(cam, Xw, c.faces), rasterize_numpy(cam, Xw, c.faces)
        cov = (a.tri_id >= 0) | (b.tri_id >= 0)
        assert (a.tri_id == b.tri_id)[cov].mean() > 0.999
        same = cov & (a.tri_id == b.tri_id)
        assert np.abs(a.bary[same] - b.bary[same]).max() < 1e-4
        assert np.abs(a.depth[same] - b.depth[same]).max() < 1e-3


@pytest.mark.parametrize("X, F, msg", [
    (np.zeros((4, 2)), np.array([[0, 1, 2]]), "vertices"),
    (np.zeros((4, 3)), np.array([[0, 1, 4]]), "outside"),
    (np.zeros((4, 3)), np.array([[0.0, 1, 2]]), "integers"),
    (np.full((4, 3), np.nan), np.array([[0, 1, 2]]), "NaN"),
])
def test_bad_mesh(X, F, msg):
    with pytest.raises(FapcloneError, match=msg):
        rasterize(pinhole(), X, F)
