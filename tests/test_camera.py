"""Cameras: projection vs OpenCV, projection Jacobian vs finite differences and autograd, pyramid."""
import cv2
import numpy as np
import pytest
import torch

from render.camera import (Camera, CameraError, grid_to_image, look_at, project_jacobian, project_vjp,
                           sample_grid, scaled_camera, so3_exp)
from render.errors import FapcloneError

from torch_refs import project_torch   # the tests' torch reference of the projection (tests/)

DISTS = {
    "k1k2p1p2k3": np.array([-0.21, 0.08, 0.0012, -0.0009, -0.015]),
    "rational": np.array([-0.3, 0.1, 0.001, 0.002, 0.01, 0.05, -0.02, 0.01]),
    "thin_prism": np.array([-0.1, 0.02, 0.001, -0.001, 0.0, 0.01, 0.0, 0.0, 0.002, -0.001, 0.001, 0.0005]),
}


def camera(dist, skew=0.0):
    R, t = look_at([120.0, -60.0, -500.0], [0.0, 0.0, 0.0])
    K = np.array([[800.0, skew, 319.5], [0, 790.0, 241.2], [0, 0, 1]])
    return Camera(K, dist, R, t, (640, 480), name="c")


def checkerboard_and_cube():
    gy, gx = np.mgrid[0:7, 0:10]
    board = np.stack([gx * 25.0 - 112.5, gy * 25.0 - 75.0, np.zeros_like(gx, float)], -1).reshape(-1, 3)
    cube = np.array([[x, y, z] for x in (-60, 60) for y in (-60, 60) for z in (-60, 60)], float) + [10, 5, 30]
    return np.concatenate([board, cube])


@pytest.mark.parametrize("name", list(DISTS))
def test_projection_matches_opencv(name):
    cam = camera(DISTS[name])
    X = checkerboard_and_cube()
    ref, _ = cv2.projectPoints(X, cv2.Rodrigues(cam.R)[0], cam.t, cam.K, cam.dist)
    ref = ref[:, 0]
    assert np.abs(cam.project(X) - ref).max() < 0.01
    uv, _ = project_jacobian(cam, cam.to_camera(X))
    assert np.abs(uv - ref).max() < 0.01


@pytest.mark.parametrize("name", list(DISTS))
def test_projection_jacobian_vs_opencv_and_fd(name):
    cam = camera(DISTS[name])
    X = checkerboard_and_cube()
    _, J = project_jacobian(cam, cam.to_camera(X))
    # OpenCV's d(pixel)/d(tvec) is d(pixel)/d(Xc) (projectPoints ignores skew: none here)
    _, jac = cv2.projectPoints(X, cv2.Rodrigues(cam.R)[0], cam.t, cam.K, cam.dist)
    Jcv = jac[:, 3:6].reshape(-1, 2, 3)
    assert np.abs(J - Jcv).max() / np.abs(Jcv).max() < 1e-6
    cam = camera(DISTS[name], skew=0.7)
    Xc = cam.to_camera(X)
    _, J = project_jacobian(cam, Xc)
    h = 1e-4
    fd = np.stack([(project_jacobian(cam, Xc + h * e)[0] - project_jacobian(cam, Xc - h * e)[0]) / (2 * h)
                   for e in np.eye(3)], -1)
    assert np.abs(J - fd).max() / np.abs(fd).max() < 1e-7


def test_projection_jacobian_torch_autograd():
    cam = camera(DISTS["rational"], skew=0.3)
    Xn = cam.to_camera(checkerboard_and_cube())
    uv_np, J = project_jacobian(cam, Xn)
    Xc = torch.tensor(Xn, requires_grad=True)
    uv = project_torch(cam, Xc)
    for c in range(2):
        (g,) = torch.autograd.grad(uv[:, c].sum(), Xc, retain_graph=True)
        assert np.allclose(g.numpy(), J[:, c], rtol=1e-10, atol=1e-12)
    assert np.allclose(uv.detach().numpy(), cam.project(checkerboard_and_cube()))
    assert np.allclose(uv_np, uv.detach().numpy(), rtol=0, atol=1e-9)


@pytest.mark.parametrize("name", [""] + list(DISTS))
def test_projection_vjp_is_g_times_the_jacobian(name):
    """project_vjp = gᵀ·project_jacobian (leading dimensions of g broadcast)."""
    cam = camera(DISTS.get(name, ()), skew=0.7)
    Xc = cam.to_camera(checkerboard_and_cube())
    uv_ref, J = project_jacobian(cam, Xc)
    g = np.random.default_rng(4).normal(size=(3, len(Xc), 2))
    ref = np.einsum("cnu,nuj->cnj", g, J)
    uv, vjp = project_vjp(cam, Xc)
    assert np.array_equal(uv, uv_ref) and np.allclose(vjp(g), ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())
    assert np.allclose(vjp(g[0]), ref[0], rtol=1e-12, atol=1e-12 * np.abs(ref).max())


def test_scaled_camera_and_sample_grid():
    cam = camera(DISTS["k1k2p1p2k3"])
    X = checkerboard_and_cube()
    u = cam.project(X)
    half = scaled_camera(cam, 0.5)
    assert half.size == (320, 240)
    assert np.allclose(half.project(X), 0.5 * (u + 0.5) - 0.5)
    for s in (1, 2, 3):
        g = sample_grid(cam, s)
        assert np.allclose(grid_to_image(g.project(X), s), u)
        # the last grid point stays inside the interpolation domain
        assert (g.width - 1) * s + 0.5 <= cam.width - 1 and (g.height - 1) * s + 0.5 <= cam.height - 1


def test_so3_exp_is_rotation():
    R = so3_exp(np.array([0.3, -0.2, 0.1]))
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1)


@pytest.mark.parametrize("kwargs, msg", [
    (dict(K=np.eye(2)), "K must be 3x3"),
    (dict(K=np.diag([0.0, 500.0, 1.0])), "focal"),
    (dict(dist=np.zeros(3)), "distortion"),
    (dict(R=np.eye(3) * 2), "rotation"),
    (dict(t=np.zeros(2)), "t must"),
    (dict(size=(0, 10)), "size"),
])
def test_bad_camera(kwargs, msg):
    args = dict(K=np.array([[500.0, 0, 160], [0, 500, 120], [0, 0, 1]]), dist=np.zeros(5), R=np.eye(3),
                t=np.zeros(3), size=(320, 240))
    args.update(kwargs)
    with pytest.raises(FapcloneError, match=msg):
        Camera(**args)
    with pytest.raises(CameraError):
        Camera(**args)


def test_tilted_sensor_unsupported():
    cam = camera(np.r_[DISTS["thin_prism"], 0.01, 0.0])
    X = checkerboard_and_cube()
    with pytest.raises(CameraError, match="tilted"):
        cam.project(X)
    with pytest.raises(CameraError, match="tilted"):
        project_vjp(cam, cam.to_camera(X))


def test_bad_scales():
    cam = camera(())
    with pytest.raises(FapcloneError):
        scaled_camera(cam, 0.0)
    with pytest.raises(FapcloneError):
        sample_grid(cam, 0)


def test_so3_log_inverts_exp_near_pi():
    """Head poses facing camera 0 sit near a half-turn: the log must stay exact there."""
    from render.camera import so3_exp, so3_log
    rng = np.random.default_rng(3)
    for _ in range(50):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        for angle in (np.pi, np.pi - 1e-5, np.pi - 1e-3, 1e-9, 0.3):
            R = so3_exp(angle * axis)
            np.testing.assert_allclose(so3_exp(so3_log(R)), R, atol=1e-9)
            assert np.linalg.norm(so3_log(R)) == pytest.approx(angle, abs=1e-7)


def test_one_rotation_fast_paths_equal_the_batched_formulas():
    """`hat`, `so3_exp` and `so3_log` of one vector / matrix (scalar arithmetic, the fitting loop's
    case) equal the same functions on a batch of one (numpy), at every angle, NaN kept."""
    from render.camera import hat, so3_exp, so3_log
    rng = np.random.default_rng(4)
    for angle in (0.0, 1e-9, 5e-5, 1.1e-4, 0.3, 2.0, np.pi - 2e-3, np.pi - 1e-3, np.pi - 1e-6, np.pi):
        for _ in range(20):
            axis = rng.normal(size=3)
            w = angle * axis / np.linalg.norm(axis)
            np.testing.assert_array_equal(hat(w), hat(w[None])[0])
            R = so3_exp(w)
            np.testing.assert_allclose(R, so3_exp(w[None])[0], rtol=0, atol=1e-15)
            np.testing.assert_allclose(so3_log(R), so3_log(R[None])[0], rtol=0, atol=1e-13)
    assert np.isnan(so3_exp(np.array([np.nan, 0.0, 0.0]))).all()
    assert np.isnan(so3_log(np.full((3, 3), np.nan))).all()


def test_so3_log_continuous_through_the_half_turn():
    from render.camera import so3_exp, so3_log, so3_log_continuous
    rng = np.random.default_rng(1)
    ax = rng.normal(size=(200, 3))
    ax /= np.linalg.norm(ax, axis=1, keepdims=True)
    th = np.pi - 10.0 ** rng.uniform(-9, -1, 200)
    R = so3_exp(ax * th[:, None])
    assert np.allclose(so3_exp(so3_log(R)), R, atol=1e-9)
    # a head turning through the half-turn: continuous vectors, same matrices
    seq = so3_exp(np.array([np.pi, 0, 0]) + np.linspace(-0.1, 0.1, 21)[:, None] * [1, 0.2, 0])
    w = so3_log_continuous(seq)
    assert np.allclose(so3_exp(w), seq, atol=1e-9) and np.abs(np.diff(w, axis=0)).max() < 0.02


@pytest.mark.parametrize("dist", [
    [-0.12, 0.03, 0.001, -0.002, -0.004],
    [-0.1, 0.02, 0.0005, 0.001, 0.0, 0.05, -0.01, 0.002],
    [0.05, -0.02, 0.001, 0.0, 0.003, 0.0, 0.0, 0.0, 0.001, -0.0005, 0.0008, 0.0002],
])
def test_distortion_matches_kornia(dist):
    """kornia's OpenCV (Brown–Conrady) model is an independent reference for ours."""
    import torch
    from kornia.geometry.calibration import distort_points
    from render.camera import Camera
    K = np.array([[410.0, 0.0, 161.2], [0.0, 405.0, 118.7], [0.0, 0.0, 1.0]])
    cam = Camera(K, dist, np.eye(3), np.zeros(3), (320, 240))
    rng = np.random.default_rng(4)
    X = np.c_[rng.uniform(-120, 120, (200, 2)), rng.uniform(300, 600, 200)]
    ideal = X[:, :2] / X[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
    ref = distort_points(torch.from_numpy(ideal), torch.from_numpy(K), torch.tensor(dist, dtype=torch.float64))
    np.testing.assert_allclose(cam.project(X), ref.numpy(), atol=1e-8)
