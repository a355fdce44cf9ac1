"""Analytic Jacobian of the residual w.r.t. [P, δω, δt]: vs central differences and torch autograd."""
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from render.camera import sample_grid, so3_exp
from render.raster import edge_mask, rasterize, visible_samples
from render.shading import Samples, key_textures, residual_jacobian, surface_samples
from tracker.cli import main
from tracker.benchmarks import bench_rig


@pytest.fixture(scope="module")
def setup(default_clone):
    c = default_clone
    cams, Rh, th = bench_rig(c, 160, 120)
    P = np.array([0.4, -0.3, 0.5, 0.2, -0.1, 0.3])
    Xw = c.vertices(P) @ Rh.T + th
    tex = key_textures(c)
    views = []
    for cam in cams:
        H, W = cam.height, cam.width
        gy, gx = np.mgrid[0:H, 0:W]
        smooth = 0.5 + 0.3 * np.sin(gx / 9.0 + 0.5) * np.cos(gy / 11.0) + 0.1 * np.sin((gx + gy) / 15.0)
        ras = rasterize(sample_grid(cam, 1), Xw, c.faces)
        tri, bary, pix = visible_samples(ras, edge_mask(ras))
        S = surface_samples(c, tri, bary, tex, pix, dtype=torch.float64)
        views.append((cam, torch.from_numpy(smooth[..., None]), S))
    return c, views, P, Rh, th


def stacked(setup, x, jac=False, gain=0.9, bias=0.05):
    c, views, P, Rh, th = setup
    outs = [residual_jacobian(cam, img, S, c, P + x[:6], so3_exp(x[6:9]) @ Rh, th + x[9:], [gain], [bias],
                              jacobian=jac) for cam, img, S in views]
    r = torch.cat([o["r"].reshape(-1) for o in outs]).numpy()
    return (r, torch.cat([o["J"].reshape(-1, 12) for o in outs]).numpy()) if jac else r


def test_jacobian_vs_central_differences(setup):
    _, J = stacked(setup, np.zeros(12), jac=True)
    assert len(J) > 2000 and np.abs(J).max() > 0
    eps = np.r_[[1e-5] * 6, [1e-7] * 3, [1e-5] * 3]
    for j in range(12):
        e = np.zeros(12)
        e[j] = eps[j]
        fd = (stacked(setup, e) - stacked(setup, -e)) / (2 * eps[j])
        rel = np.abs(J[:, j] - fd).max() / np.abs(fd).max()
        assert rel <= 1e-3, (j, rel)
        assert np.linalg.norm(J[:, j] - fd) / np.linalg.norm(fd) <= 1e-5


def test_jacobian_vs_autograd(setup):
    c, views, P, Rh, th = setup
    x = torch.zeros(12, dtype=torch.float64, requires_grad=True)
    _, J = stacked(setup, np.zeros(12), jac=True)
    w = x[6:9]
    W = torch.zeros(3, 3, dtype=torch.float64)
    W = W.index_put((torch.tensor([0, 0, 1, 1, 2, 2]), torch.tensor([1, 2, 0, 2, 0, 1])),
                    torch.stack([-w[2], w[1], w[2], -w[0], -w[1], w[0]]))
    R = torch.matrix_exp(W) @ torch.from_numpy(Rh)
    rs = [residual_jacobian(cam, img, S, c, torch.from_numpy(P) + x[:6], R, torch.from_numpy(th) + x[9:],
                            [0.9], [0.05], jacobian=False)["r"].reshape(-1) for cam, img, S in views]
    r = torch.cat(rs)
    rng = np.random.default_rng(0)
    for _ in range(3):                              # random projections vᵀJ == ∇(vᵀr)
        v = torch.from_numpy(rng.normal(size=len(r)))
        (g,) = torch.autograd.grad((v * r).sum(), x, retain_graph=True)
        ref = v.numpy() @ J
        assert np.allclose(g.numpy(), ref, rtol=1e-8, atol=1e-10 * np.abs(ref).max())


def test_colour_jacobian_is_three_grey_ones(setup):
    """C = 3: each channel's residual and Jacobian = the grey path's on that channel."""
    c, views, P, Rh, th = setup
    tex3 = key_textures(c, 3)
    gain, bias = [0.9, 1.1, 1.0], [0.05, -0.02, 0.0]
    for cam, img, S1 in views:
        S = surface_samples(c, S1.tri, S1.bary, tex3, dtype=torch.float64)
        img3 = torch.cat([img, 1 - img, 0.5 * img], -1)
        o = residual_jacobian(cam, img3, S, c, P, Rh, th, gain, bias)
        for ch in range(3):
            Sc = Samples(S.tri, S.bary, S.X0, S.M, S.tex[..., ch:ch + 1], S.pix)
            oc = residual_jacobian(cam, img3[..., ch:ch + 1], Sc, c, P, Rh, th, gain[ch:ch + 1], bias[ch:ch + 1])
            assert torch.equal(o["valid"], oc["valid"])
            assert torch.allclose(o["r"][:, ch], oc["r"][:, 0], atol=1e-12)
            assert torch.allclose(o["J"][:, ch], oc["J"][:, 0], rtol=1e-12, atol=1e-12 * float(oc["J"].abs().max()))


def test_bench_render_cli():
    out = subprocess.run([sys.executable, "-m", "tracker", "bench", "render", "--width", "160", "--height", "120",
                          "--iterations", "2", "--json"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    for k in ("views", "width", "height", "samples", "ms_per_iteration_median", "jacobian_max_rel_err"):
        assert k in res
    assert res["views"] == 2 and res["width"] == 160 and res["samples"] > 1000
    assert res["jacobian_max_rel_err"] <= 1e-3


def test_bench_render_bad_input(capsys):
    assert main(["bench", "render", "--width", "4"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "width" in err
    assert main(["bench", "render", "--speaker", "nobody"]) == 2
