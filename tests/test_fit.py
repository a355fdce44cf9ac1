"""tracker.tracking.fit: state algebra, shading basis, gradient of the fitting cost vs finite differences,
priors, convergence from perturbed starts on lit OpenGL renders, options validation."""
import numpy as np
import pytest

from render.camera import so3_exp, so3_log
from tracker.tracking.fit import FitError, FitOptions, Fitter, State, grey, predict, rough_state, shading_basis
from tracker.clones.speakers import get_clone
from gl_scene import lit_scene                 # the tests' lit GL scene (tests/)


@pytest.fixture(scope="module")
def clone():
    return get_clone("default")


@pytest.fixture(scope="module")
def scene(clone):
    """Two views (160×120), a head pose, a posture and lit GL renders of it."""
    return lit_scene(clone, 160, 120, shift=(3.0, -2.0, 4.0))


def test_state_step_and_prediction():
    rng = np.random.default_rng(0)
    s0 = State.from_pose(rng.normal(size=6), [0.1, 0.2, -0.3], [1.0, 2.0, 600.0])
    dx = rng.normal(size=12) * 0.01
    s1 = s0.step(dx)
    assert np.allclose(s1.P, s0.P + dx[:6])
    assert np.allclose(s1.R, so3_exp(dx[6:9]) @ s0.R)
    assert np.allclose(s1.R @ s1.R.T, np.eye(3), atol=1e-12)
    s2 = s1.step(dx)
    # constant velocity: predicting from (s0, s1) gives s2 exactly (same increment)
    pr = predict(s1, s0)
    assert np.allclose(pr.P, s2.P) and np.allclose(pr.R, s2.R, atol=1e-12) and np.allclose(pr.t, s2.t)
    assert np.allclose(predict(s1, None).t, s1.t)
    assert np.allclose(State.from_pose(s1.P, s1.rotation, s1.t).R, s1.R, atol=1e-12)


def test_shading_basis():
    u = np.random.default_rng(0).normal(size=(50, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    assert shading_basis(u, 0).shape == (50, 1)
    B = shading_basis(u, 2)
    assert B.shape == (50, 9) and np.allclose(B[:, 1:4], u) and np.allclose(B[:, 0], np.ones(50))


def test_grey_conventions():
    bgr = np.zeros((4, 5, 3), np.uint8)
    bgr[..., 2] = 255                                     # pure red in BGR
    g = grey(bgr)
    assert g.shape == (4, 5) and np.allclose(g, 0.299, atol=1e-6)
    # frames and textures share one conversion: a BGR frame greys as its RGB texture does
    from render.shading import to_grey
    rgb = np.random.default_rng(1).integers(0, 256, (6, 7, 3), dtype=np.uint8)
    assert np.array_equal(grey(rgb[..., ::-1]), to_grey(rgb)[..., 0])
    with pytest.raises(FitError):
        grey(np.zeros((2, 2, 2)))


def test_gradient_matches_finite_differences(clone, scene):
    """g of the normal equations = the exact gradient of the Huber cost (shading, scale and
    samples fixed), all 12 unknowns, float64."""
    cams, truth, images = scene
    F = Fitter(clone, cams, FitOptions(dtype=np.float64, levels=1, iterations=(1,), stride=(1,)))
    pyr = F.pyramid(images)
    lev = F.level(0, 1)
    s = truth.step(np.r_[0.3, -0.2, 0.1, 0.2, -0.3, 0.2, 0.004, -0.003, 0.002, 0.6, -0.5, 0.4])
    S = F.samples(lev, s)
    ev = F.evaluate(lev, pyr[0], S, s)
    fixed = dict(scale=ev.scale, shading=ev.shading, jacobian=False)
    eps = np.r_[[1e-4] * 6, [1e-6] * 3, [1e-4] * 3]
    fd = np.zeros(12)
    for j in range(12):
        e = np.zeros(12)
        e[j] = eps[j]
        cp = F.evaluate(lev, pyr[0], S, s.step(e), **fixed).cost
        cm = F.evaluate(lev, pyr[0], S, s.step(-e), **fixed).cost
        fd[j] = (cp - cm) / (2 * eps[j])
    ev2 = F.evaluate(lev, pyr[0], S, s, scale=ev.scale, shading=ev.shading)
    rel = np.abs(ev2.g - fd) / (np.abs(fd) + 1e-3 * np.abs(fd).max())
    assert rel.max() < 2e-2, (ev2.g, fd)
    # Gauss-Newton H is symmetric positive semi-definite
    H = ev2.H
    assert np.allclose(H, H.T) and np.linalg.eigvalsh(H).min() > -1e-6 * np.abs(H).max()


def test_prior_terms_gradient(clone, scene):
    cams, truth, _ = scene
    F = Fitter(clone, cams)
    pred = truth.step(np.r_[[0.2] * 6, 0.01, 0.0, -0.01, 1.0, 0.0, -1.0])
    s = State(truth.P + np.r_[0, 0, 0, 0, 9.0, 0], truth.R, truth.t)        # beyond the range: barrier
    H, g, c = F.prior_terms(s, pred)
    eps = 1e-6
    fd = np.array([(F.prior_terms(s.step(e), pred)[2] - F.prior_terms(s.step(-e), pred)[2]) / (2 * eps)
                   for e in np.eye(12) * eps])
    assert np.allclose(g, fd, rtol=1e-3, atol=1e-3 * np.abs(fd).max())
    assert np.all(np.diag(H) > 0)


@pytest.mark.parametrize("offset", [
    np.r_[0.5, -0.3, 0.3, 0.3, -0.4, 0.4, 0.02, -0.02, 0.015, 3.0, -3.0, 4.0],
    np.r_[-0.8, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.04, 0.0, -5.0, 2.0, 0.0],
])
def test_fit_converges_on_gl_render(clone, scene, offset):
    cams, truth, images = scene
    F = Fitter(clone, cams, FitOptions(levels=2, iterations=(6, 6), stride=(1, 1)))
    pyr = F.pyramid(images)
    res = F.fit(pyr, truth.step(offset))
    s = res.state
    X = clone.vertices(s.P)[clone.mobile] @ s.R.T + s.t
    Xg = clone.vertices(truth.P)[clone.mobile] @ truth.R.T + truth.t
    err = np.linalg.norm(X - Xg, axis=1)
    assert err.mean() < 0.5, err.mean()                  # 160×120: 1 px ≈ 1.8 mm
    assert np.degrees(np.linalg.norm(so3_log(s.R @ truth.R.T))) < 0.3
    assert res.residual < 0.02 and res.samples > 2000 and res.iterations >= 2


def test_black_image_has_no_contrast(clone, scene):
    cams, truth, images = scene
    F = Fitter(clone, cams)
    res = F.fit(F.pyramid([np.zeros_like(im) for im in images]), truth)
    assert res.contrast < 1e-6


def test_rough_state_near_the_rig_pose(clone):
    from tracker.rig.synth import rig
    cams, rot, trans = rig(clone, 320, 240)
    s = rough_state(clone, cams)
    assert np.linalg.norm(s.t - trans) < 5.0
    assert np.degrees(np.linalg.norm(so3_log(s.R @ so3_exp(rot).T))) < 1.0
    mono = rough_state(clone, cams[:1])
    assert abs(mono.t[2] - trans[2]) < 0.4 * trans[2]


def test_options_validation(clone, scene):
    with pytest.raises(FitError):
        FitOptions(levels=2, iterations=(3,), stride=(1, 2))
    with pytest.raises(FitError):
        FitOptions(shading_order=3)
    with pytest.raises(FitError):
        FitOptions(iterations=(1, 1, 0))                  # the finest level must run
    assert FitOptions(iterations=(0, 0, 1)).iterations == (0, 0, 1)
    with pytest.raises(FitError):
        FitOptions(levels=0, iterations=(), stride=())
    cams, truth, images = scene
    F = Fitter(clone, cams)
    with pytest.raises(FitError):
        F.pyramid(images[:1])
    with pytest.raises(FitError):
        F.pyramid([im[:50] for im in images])
    with pytest.raises(FitError):
        Fitter(clone, [])


def test_sample_masks_drop_samples(clone, scene):
    """The real-video hook: a per-view image mask given with the frame drops the samples outside it
    at every level (here: the left half of view 0; nothing at all: no samples, face lost)."""
    cams, truth, images = scene
    F = Fitter(clone, cams)
    lev = F.level(0, F.stride_of(0))
    full = F.samples(lev, truth)
    H, W = images[0].shape[:2]
    left = np.zeros((H, W), bool)
    left[:, : W // 2] = True
    pyr = F.pyramid(images, masks=[left, None])
    S = F.samples(lev, truth, pyr.masks[0])
    x_img = S[0].pix[:, 0] * lev.stride + 0.5
    assert 0 < len(S[0]) < len(full[0]) and np.all(x_img < W / 2)
    assert len(S[1]) == len(full[1])
    assert F.fit(pyr, truth).samples > 0
    res = F.fit(F.pyramid(images, masks=[np.zeros((H, W), bool)] * 2), truth)
    assert res.samples == 0 and not np.isfinite(res.residual)
    with pytest.raises(FitError):
        F.pyramid(images, masks=[left])
    with pytest.raises(FitError):
        F.pyramid(images, masks=[left[:-1], None])


def test_dtype_and_device_options():
    import torch
    assert FitOptions(dtype=torch.float64).dtype is np.float64 and FitOptions().dtype is np.float32
    assert FitOptions(dtype="float64").dtype is np.float64
    with pytest.raises(FitError):
        FitOptions(dtype=np.int32)
    with pytest.raises(FitError, match="CPU"):
        FitOptions(device="cuda")
