"""Analytic Jacobian of the tracker's residual (render.shading.evaluate) w.r.t. [P, δω, δt]: vs central
differences and vs torch autograd through an independent torch forward model; the bench's check."""
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from render.camera import project_vjp, sample_grid, so3_exp
from render.clone import vertex_normals
from render.raster import edge_mask, rasterize, visible_samples
from render.shading import (View, blend_weights_jacobian, evaluate, jacobian_error, key_textures,
                            surface_samples)
from tracker.cli import main
from tracker.benchmarks import bench_rig

from torch_refs import bilinear_torch, blend_weights_torch, project_torch   # tests' torch references

#: A fixed quadratic shading field and bias (a_0 … a_8, b), as a view's solve might give.
SHADING = np.array([0.9, 0.05, -0.03, 0.08, 0.02, -0.01, 0.015, 0.01, -0.02, 0.05])


@pytest.fixture(scope="module")
def setup(default_clone):
    """Two views (160×120, lens distortion), smooth float64 images, samples with the order-2 basis."""
    c = default_clone
    cams, Rh, th = bench_rig(c, 160, 120)
    P = np.array([0.4, -0.3, 0.5, 0.2, -0.1, 0.3])
    Xw = c.vertices(P) @ Rh.T + th
    tex = key_textures(c)
    normals = vertex_normals(Xw, c.faces)
    views = []
    for cam in cams:
        H, W = cam.height, cam.width
        gy, gx = np.mgrid[0:H, 0:W]
        smooth = 0.5 + 0.3 * np.sin(gx / 9.0 + 0.5) * np.cos(gy / 11.0) + 0.1 * np.sin((gx + gy) / 15.0)
        ras = rasterize(sample_grid(cam, 1), Xw, c.faces)
        tri, bary, pix = visible_samples(ras, edge_mask(ras))
        views.append(View(cam, smooth, surface_samples(c, tri, bary, tex, pix, normals, order=2)))
    return c, views, P, Rh, th


def stacked(setup, x, jac=False):
    c, views, P, Rh, th = setup
    ev = evaluate(views, c, P + x[:6], so3_exp(x[6:9]) @ Rh, th + x[9:], scale=0.01, shading=[SHADING] * 2,
                  jacobian=jac, dtype=np.float64)
    return (ev.r, ev.J) if jac else ev.r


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


def torch_residuals(clone, view, P, R, t, coef):
    """The residual of one view written directly in torch (autograd reference): X_m = X0 + M·P,
    X_w = R·X_m + t, projected with the camera's distortion (torch), bilinear (torch), minus the
    fixed shading times the blended texture (blend law in torch)."""
    S, cam = view.samples, view.camera
    X0, M, tex, basis = (torch.from_numpy(a) for a in (S.X0, S.M, S.tex, S.basis))
    Xw = (X0 + M @ P) @ R.T + t
    Xc = Xw @ torch.from_numpy(cam.R).T + torch.from_numpy(cam.t)
    uv = project_torch(cam, Xc)
    obs, inside = bilinear_torch(torch.from_numpy(view.image)[..., None], uv)
    w = blend_weights_torch(clone, P)
    c = torch.from_numpy(coef)
    return (obs[:, 0] - (basis @ c[:-1]) * (tex @ w) - c[-1]) * inside


def test_jacobian_vs_autograd(setup):
    c, views, P, Rh, th = setup
    x = torch.zeros(12, dtype=torch.float64, requires_grad=True)
    _, J = stacked(setup, np.zeros(12), jac=True)
    w = x[6:9]
    W = torch.zeros(3, 3, dtype=torch.float64)
    W = W.index_put((torch.tensor([0, 0, 1, 1, 2, 2]), torch.tensor([1, 2, 0, 2, 0, 1])),
                    torch.stack([-w[2], w[1], w[2], -w[0], -w[1], w[0]]))
    R = torch.matrix_exp(W) @ torch.from_numpy(Rh)
    r = torch.cat([torch_residuals(c, v, torch.from_numpy(P) + x[:6], R, torch.from_numpy(th) + x[9:], SHADING)
                   for v in views])
    assert np.allclose(r.detach().numpy(), stacked(setup, np.zeros(12)), atol=1e-12)   # same function
    rng = np.random.default_rng(0)
    for _ in range(3):                              # random projections vᵀJ == ∇(vᵀr)
        v = torch.from_numpy(rng.normal(size=len(r)))
        (g,) = torch.autograd.grad((v * r).sum(), x, retain_graph=True)
        ref = v.numpy() @ J
        assert np.allclose(g.numpy(), ref, rtol=1e-8, atol=1e-10 * np.abs(ref).max())


def test_float32_jacobian_and_the_bench_check(setup):
    """The tracker's float32 rows are the float64 ones rounded; `jacobian_error` (the bench's
    figure) runs on the same evaluation."""
    c, views, P, Rh, th = setup
    J64 = stacked(setup, np.zeros(12), jac=True)[1]
    ev = evaluate(views, c, P, Rh, th, scale=0.01, shading=[SHADING] * 2)
    assert ev.J.dtype == np.float32 and np.allclose(ev.J, J64, rtol=1e-6, atol=1e-6 * np.abs(J64).max())
    assert jacobian_error(views, c, P, Rh, th) < 1e-5
    assert jacobian_error(views, c, P, Rh, th, dtype=np.float64) < 1e-5


def test_bench_iteration_cli():
    out = subprocess.run([sys.executable, "-m", "tracker", "bench", "iteration", "--width", "160", "--height", "120",
                          "--iterations", "2", "--json"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    for k in ("views", "width", "height", "samples", "ms_per_evaluation_median", "ms_per_iteration_median",
              "ms_visibility_median", "jacobian_max_rel_err", "levels"):
        assert k in res
    assert res["views"] == 2 and res["width"] == 160 and res["samples"] > 1000
    assert res["jacobian_max_rel_err"] <= 1e-3
    assert [lv["level"] for lv in res["levels"]] == [0, 1]


def test_bench_render_is_an_alias_and_bad_input(capsys):
    assert main(["bench", "render", "--width", "4"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "width" in err
    assert main(["bench", "iteration", "--speaker", "nobody"]) == 2
