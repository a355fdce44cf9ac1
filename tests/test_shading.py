"""Shading on visible samples: bilinear sampling, blend weights, the shading solve, robust weights,
the evaluation's residual on a rendered scene, errors."""
import cv2
import numpy as np
import pytest
import torch

from render.errors import FapcloneError
from render.shading import (View, bilinear, blend_weights_jacobian, evaluate, key_textures, normal_equations,
                            robust_weights, shading_basis, solve_shading, surface_samples)
from tracker.benchmarks import bench_rig, observed_images

from torch_refs import bilinear_torch, blend_weights_torch   # the tests' torch references (tests/)


def test_bilinear_matches_opencv_and_its_derivative():
    rng = np.random.default_rng(0)
    img = rng.random((30, 40, 2)).astype(np.float64)
    xy = rng.uniform([0, 0], [39, 29], (500, 2))
    val, inside, d = bilinear(img, xy, grad=True)
    ref = np.stack([cv2.remap(img[..., c].astype(np.float32), xy[:, None, 0].astype(np.float32),
                              xy[:, None, 1].astype(np.float32), cv2.INTER_LINEAR)[:, 0] for c in range(2)], 1)
    assert inside.all() and np.abs(val - ref).max() < 1e-2           # OpenCV uses 5-bit weights
    t = torch.from_numpy(xy).requires_grad_(True)
    v, _ = bilinear_torch(torch.from_numpy(img), t)
    for c in range(2):
        (g,) = torch.autograd.grad(v[:, c].sum(), t, retain_graph=True)
        assert np.allclose(g.numpy(), d[:, c], atol=1e-12)
    out = np.array([[-0.1, 3.0], [39.5, 3.0], [5.0, 29.01]])
    v, ins = bilinear(img, out)
    assert not ins.any() and (v == 0).all()


def test_blend_weights_jacobian(default_clone):
    p = np.array([0.3, -0.5, 1.1, 0.0, 0.4, -0.2])
    w, dw = blend_weights_jacobian(default_clone, p)
    assert np.allclose(w, default_clone.blend_weights(p))
    P = torch.tensor(p, requires_grad=True)
    wt = blend_weights_torch(default_clone, P)
    assert np.allclose(wt.detach().numpy(), w)
    for k in range(len(w)):
        (g,) = torch.autograd.grad(wt[k], P, retain_graph=True)
        assert np.allclose(g.numpy(), dw[k], atol=1e-12)


def test_gain_bias_closed_form():
    """Order 0 of the shading solve is a gain and a bias per view (here: per channel)."""
    rng = np.random.default_rng(1)
    model = rng.random((400, 3))
    bias = np.array([0.05, -0.02, 0.1])
    obs = 0.8 * model + bias + 1e-3 * rng.normal(size=(400, 3))
    obs[:20] = 5.0                      # outliers given zero weight
    w = np.ones(400)
    w[:20] = 0
    ones = np.ones((400, 1))
    for c in range(3):
        g, b = solve_shading(obs[:, c], model[:, c], ones, w)
        assert abs(g - 0.8) < 2e-3 and abs(b - bias[c]) < 2e-3
        g, b = solve_shading(obs[:, c], np.ones(400), ones, w)     # no contrast: identity gain
        assert np.isclose(g, 1.0)                                    # (the old torch.allclose tolerance)


def test_quadratic_shading_field_recovered():
    """Order 2: observed = (φ(n)·a)·T + b is solved exactly from the samples' normals."""
    rng = np.random.default_rng(2)
    n = rng.normal(size=(500, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    phi = shading_basis(n, 2)
    assert phi.shape == (500, 9) and np.allclose(phi[:, 0], 1) and np.allclose(phi[:, 1:4], n)
    a = np.array([0.9, 0.1, -0.05, 0.2, 0.03, -0.02, 0.01, 0.04, -0.03])
    T = rng.random(500)
    coef = solve_shading((phi @ a) * T + 0.07, T, phi, np.ones(500))
    assert np.allclose(coef, np.r_[a, 0.07], atol=1e-6)
    coef32 = solve_shading((phi @ a) * T + 0.07, T, phi, np.ones(500), np.float32)    # the tracker's
    assert np.allclose(coef32, np.r_[a, 0.07], atol=1e-4)


def test_robust_weights():
    r = np.array([[0.01], [-0.02], [0.015], [1.0], [-0.012]])
    valid = np.array([True, True, True, True, False])
    h = robust_weights(r, valid, "huber")
    t = robust_weights(r, valid, "tukey")
    assert h[0] == 1 and 0 < h[3] < 0.1 and h[4] == 0
    assert t[3] == 0 and t[4] == 0 and 0 < t[0] < 1
    with pytest.raises(FapcloneError):
        robust_weights(r, valid, "cauchy")


def test_normal_equations():
    rng = np.random.default_rng(3)
    J, r, w = rng.normal(size=(300, 12)), rng.normal(size=300), rng.random(300)
    H, g = normal_equations(r, J, w)
    assert np.allclose(H, J.T @ (w[:, None] * J)) and np.allclose(g, J.T @ (w * r))
    H32, g32 = normal_equations(r, J.astype(np.float32), w)
    assert H32.dtype == np.float64 and np.allclose(H32, H, rtol=1e-5, atol=1e-4)


@pytest.fixture(scope="module")
def scene(default_clone):
    """The tracker's Fitter (one level, every pixel, gain/bias shading) on images of the clone."""
    from tracker.tracking.fit import FitOptions, Fitter, State
    c = default_clone
    cams, Rh, th = bench_rig(c, 160, 120)
    P = np.zeros(c.n_params)
    imgs = observed_images(c, cams, P, Rh, th)
    F = Fitter(c, cams, FitOptions(levels=1, iterations=(1,), stride=(1,), shading_order=0))
    return c, cams, Rh, th, P, imgs, F, State(P, Rh, th)


def test_residual_small_at_truth_and_grows_off_it(scene):
    from tracker.tracking.fit import State
    c, cams, Rh, th, P, imgs, F, truth = scene
    pyr = F.pyramid([im[..., ::-1] for im in imgs])
    lev = F.level(0, 1)
    S = F.samples(lev, truth)
    med = []
    for dP in (0.0, 1.5):
        Pq = P.copy()
        Pq[0] += dP
        ev = F.evaluate(lev, pyr[0], S, State(Pq, Rh, th + [dP * 5, 0, 0]), jacobian=False)
        n0 = ev.sizes[0]
        v = ev.valid[:n0]
        assert v.mean() > 0.95
        med.append(float(np.abs(ev.r[:n0][v]).mean()))
    assert med[0] < 0.05 and med[1] > 1.3 * med[0], med


def test_bad_inputs(scene):
    c, cams, Rh, th, P, imgs, F, truth = scene
    tex = key_textures(c)
    img = np.ascontiguousarray(imgs[0][..., 0])
    S = surface_samples(c, np.array([0, 1]), np.full((2, 3), 1 / 3), tex)
    with pytest.raises(FapcloneError, match="does not match camera"):
        evaluate([View(cams[0], img[:-1], S)], c, P, Rh, th)
    with pytest.raises(FapcloneError, match="P must have 6"):
        evaluate([View(cams[0], img, S)], c, P[:5], Rh, th)
    with pytest.raises(FapcloneError, match="rotation"):
        evaluate([View(cams[0], img, S)], c, P, Rh[:2], th)
    with pytest.raises(FapcloneError, match="grey"):
        evaluate([View(cams[0], imgs[0], S)], c, P, Rh, th)
    with pytest.raises(FapcloneError, match="outside"):
        surface_samples(c, np.array([len(c.faces)]), np.full((1, 3), 1 / 3), tex)
    with pytest.raises(FapcloneError, match="normals"):
        surface_samples(c, np.array([0]), np.full((1, 3), 1 / 3), tex, order=2)
    with pytest.raises(FapcloneError, match="channels"):
        key_textures(c, 2)


def test_key_texture_mipmap_and_texel_footprint(default_clone):
    from render.camera import Camera
    from render.shading import texel_footprint
    from tracker.benchmarks import bench_rig
    c = default_clone
    full, half = key_textures(c), key_textures(c, 1, 0.5)
    assert full.shape == (1024, 1024, 3, 1) and half.shape == (512, 512, 3, 1)
    assert abs(float(full.mean()) - float(half.mean())) < 2e-3          # area filter keeps the mean
    assert key_textures(c, 3, 0.25).shape == (256, 256, 3, 3)
    with pytest.raises(FapcloneError):
        key_textures(c, 1, 0.0)
    cams, Rh, th = bench_rig(c, 320, 240)
    Xw = c.R0 @ Rh.T + th
    f1 = texel_footprint(c, cams[0], Xw)
    K = cams[0].K.copy()
    K[:2, :3] *= 0.5
    small = Camera(K, cams[0].dist, cams[0].R, cams[0].t, (160, 120))
    assert 1.0 < f1 < 20.0
    assert texel_footprint(c, small, Xw) == pytest.approx(2 * f1, rel=0.05)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_compiled_bilinear_equals_torch_reference(dtype):
    rng = np.random.default_rng(2)
    img = torch.tensor(rng.random((17, 23, 3)), dtype=dtype)
    xy = torch.tensor(np.concatenate([rng.uniform(-2, 25, (500, 2)), [[0, 0], [22, 16], [22.0, 3.5], [-1e-9, 4]]]),
                      dtype=dtype)
    for grad in (False, True):
        a, b = bilinear(img.numpy(), xy.numpy(), grad), bilinear_torch(img, xy, grad)
        assert len(a) == len(b) == (3 if grad else 2) and np.array_equal(a[1], b[1].numpy())
        tol = 1e-6 if dtype == torch.float32 else 1e-12
        for u, v in ((a[0], b[0]),) + (((a[2], b[2]),) if grad else ()):
            assert u.dtype == v.numpy().dtype and np.allclose(u, v.numpy(), atol=tol)
