"""The compiled (numba, `cache=True`) kernels equal their Python functions.

numba's cache is keyed on the file of the kernel only: a kernel that compiles in a function of
another module (`render.camera.distortion_terms` in the raster and shading kernels) keeps the
old code after that function changes. Each test runs a kernel compiled and as its `.py_func`
(the same source run by Python, calling the current helpers), so a stale cache fails here,
loudly, instead of silently fitting with an old lens model. Fix: delete the `*.nbi`/`*.nbc`
files under `render/__pycache__/` (setup.sh's warm-up compiles them again).
"""
import numpy as np
import pytest

from render import raster, shading
from render.camera import (Camera, distortion_jacobian, distortion_terms, hat, look_at, project_camera_points,
                           project_jacobian)
from render.clone import vertex_normals
from render.raster import edge_mask, rasterize, visible_samples
from render.shading import View, evaluate, key_textures, point_residuals, surface_samples
from render.camera import sample_grid, so3_exp
from tracker.benchmarks import bench_rig
from tracker.fap import codec
from tracker.tracking.fit import State

DISTS = [np.zeros(5), np.array([-0.21, 0.08, 0.0012, -0.0009, -0.015]),
         np.array([-0.3, 0.1, 0.001, 0.002, 0.01, 0.05, -0.02, 0.01]),
         np.array([-0.1, 0.02, 0.001, -0.001, 0.0, 0.01, 0.0, 0.0, 0.002, -0.001, 0.001, 0.0005])]


@pytest.mark.parametrize("dist", DISTS, ids=["pinhole", "k5", "rational", "thin_prism"])
def test_projection_kernel_equals_python(dist):
    R, t = look_at([120.0, -60.0, -500.0], [0.0, 0.0, 0.0])
    cam = Camera(np.array([[800.0, 0.4, 319.5], [0, 790.0, 241.2], [0, 0, 1]]), dist, R, t, (640, 480))
    X = np.random.default_rng(0).uniform(-150, 150, (300, 3))
    args = (X, np.ascontiguousarray(cam.R), np.ascontiguousarray(cam.t), np.array(cam._coefficients))
    uv, z = np.empty((300, 2)), np.empty(300)
    raster._project_kernel(*args, uv, z)
    uv_py, z_py = np.empty((300, 2)), np.empty(300)
    raster._project_kernel.py_func(*args, uv_py, z_py)
    np.testing.assert_allclose(uv, uv_py, rtol=0, atol=1e-9)
    np.testing.assert_allclose(uv, project_camera_points(cam, X @ cam.R.T + cam.t), rtol=0, atol=1e-9)


def test_distortion_compiles_to_the_python_formula():
    rng = np.random.default_rng(1)
    for c in DISTS:
        c12 = np.zeros(12)
        c12[:len(c)] = c
        for x, y in rng.uniform(-0.6, 0.6, (50, 2)):
            a = shading._distort(x, y, c12)
            b = distortion_terms(x, y, c12)
            assert np.allclose(a, b, rtol=1e-13, atol=1e-15)
            assert np.allclose(shading._distort_jacobian(x, y, a[2], a[3], c12),
                               distortion_jacobian(x, y, b[2], b[3], c12), rtol=1e-12, atol=1e-14)


def test_residual_rows_kernel_equals_its_python_function(default_clone, monkeypatch):
    """The fitting loop's per-sample kernel (projection, bilinear, Jacobian rows) compiled vs run
    by Python, through `evaluate` on two distorted views."""
    c = default_clone
    cams, Rh, th = bench_rig(c, 64, 48)
    cams = [Camera(k.K, DISTS[2], k.R, k.t, k.size, name=k.name) for k in cams]
    P = np.array([0.4, -0.3, 0.5, 0.2, -0.1, 0.3])
    Xw = c.vertices(P) @ Rh.T + th
    tex = key_textures(c)
    normals = vertex_normals(Xw, c.faces)
    views = []
    for cam in cams:
        gy, gx = np.mgrid[0:cam.height, 0:cam.width]
        img = (0.5 + 0.3 * np.sin(gx / 3.0) * np.cos(gy / 4.0)).astype(np.float32)
        ras = rasterize(sample_grid(cam, 1), Xw, c.faces)
        tri, bary, pix = (a[::6] for a in visible_samples(ras, edge_mask(ras)))  # every 6th: Python is slow
        views.append(View(cam, img, surface_samples(c, tri, bary, tex, pix, normals, order=2)))
    assert all(len(v.samples.tri) > 50 for v in views)

    def run():
        return evaluate(views, c, P + 0.01, so3_exp(np.array([0.01, -0.02, 0.005])) @ Rh, th + 0.3,
                        scale=0.01, jacobian=True, dtype=np.float64)

    compiled = run()
    monkeypatch.setattr(shading, "_rows_kernel", shading._rows_kernel.py_func)
    python = run()
    np.testing.assert_allclose(compiled.r, python.r, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(compiled.J, python.J, rtol=1e-9, atol=1e-9 * np.abs(python.J).max())


@pytest.mark.parametrize("dist", DISTS, ids=["pinhole", "k5", "rational", "thin_prism"])
def test_point_residuals_kernel_equals_the_projection_chain_rule(dist, monkeypatch):
    """The landmark term's compiled pass (`point_residuals`) against its Python function, the numpy
    chain rule through `render.camera.project_jacobian` (the code it replaced) and central
    differences of the residual along `State.step`."""
    R, t = look_at([120.0, -60.0, -500.0], [0.0, 0.0, 0.0])
    cam = Camera(np.array([[800.0, 0.4, 319.5], [0, 790.0, 241.2], [0, 0, 1]]), dist, R, t, (640, 480))
    rng = np.random.default_rng(3)
    L, p = 40, 6
    X0, M = rng.uniform(-60, 60, (L, 3)), rng.normal(0, 3, (L, 3, p))
    st = State(rng.normal(0, 0.5, p), so3_exp(np.array([0.05, -0.1, 0.02])), np.array([2.0, -3.0, 10.0]))
    target = rng.uniform(0, 600, (L, 2))
    r, J = point_residuals(cam, X0, M, st.P, st.R, st.t, target)
    assert r.shape == (2 * L,) and J.shape == (2 * L, p + 6)
    # the numpy chain rule (landmark_fit.residual_jacobian before the kernel)
    Am = (X0 + M @ st.P) @ st.R.T
    uv, Jp = project_jacobian(cam, cam.to_camera(Am + st.t))
    JR = Jp @ cam.R
    Jn = np.concatenate([JR @ (st.R @ M), -JR @ hat(Am), JR], 2).reshape(-1, p + 6)
    np.testing.assert_allclose(r, (uv - target).reshape(-1), rtol=0, atol=1e-9)
    np.testing.assert_allclose(J, Jn, rtol=1e-10, atol=1e-10 * np.abs(Jn).max())
    # central differences along State.step
    eps = 1e-6
    for k in range(p + 6):
        dx = np.zeros(p + 6)
        dx[k] = eps
        a, b = st.step(dx), st.step(-dx)
        fd = (point_residuals(cam, X0, M, a.P, a.R, a.t, target)[0]
              - point_residuals(cam, X0, M, b.P, b.R, b.t, target)[0]) / (2 * eps)
        np.testing.assert_allclose(J[:, k], fd, rtol=1e-5, atol=1e-5 * np.abs(J).max())
    monkeypatch.setattr(shading, "_points_kernel", shading._points_kernel.py_func)
    r_py, J_py = point_residuals(cam, X0, M, st.P, st.R, st.t, target)
    np.testing.assert_allclose(r, r_py, rtol=0, atol=1e-10)
    np.testing.assert_allclose(J, J_py, rtol=1e-12, atol=1e-12 * np.abs(J).max())


def test_grey_kernel_equals_the_numpy_conversion():
    """`to_grey`'s compiled pass of a uint8 frame is bit-identical to the numpy formula (float64
    weighted sum, then float32), BGR and RGB."""
    img = np.random.default_rng(5).integers(0, 256, (37, 53, 3), dtype=np.uint8)
    for bgr in (True, False):
        r, b = (2, 0) if bgr else (0, 2)
        s = 1 / 255.0
        ref = (img[..., r] * (shading.LUMA[0] * s) + img[..., 1] * (shading.LUMA[1] * s)
               + img[..., b] * (shading.LUMA[2] * s)).astype(np.float32)[..., None]
        np.testing.assert_array_equal(shading.to_grey(img, bgr=bgr), ref)
        np.testing.assert_array_equal(shading.to_grey(img[:, ::-1], bgr=bgr), ref[:, ::-1])   # not contiguous
    f = img.astype(np.float64) / 255.0                                   # float input: the numpy path
    assert np.allclose(shading.to_grey(f, bgr=True), shading.to_grey(img, bgr=True), atol=1e-6)


def test_fap_kernels_equal_their_python_functions():
    rng = np.random.default_rng(2)
    X = rng.integers(-900, 900, (40, 6))
    step, top = np.array([1, 2, 4, 7, 40, 128]), np.full(6, 200)
    for a, b in zip(codec._levels(X, step, top), codec._levels.py_func(X, step, top)):
        assert np.array_equal(a, b)
    cols = np.arange(2, 20)
    plan = codec._plan(np.isin(np.arange(68), cols), 3)
    L = rng.integers(-20, 21, (30, len(cols)))
    args = (L, plan.ml, plan.defaults, 5 * len(cols), codec.TIE_BITS)
    assert np.array_equal(codec._choose(*args), codec._choose.py_func(*args))
