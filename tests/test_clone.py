"""The clone model and its file: geometry, blend law, validation, export."""
import json
import subprocess
import sys
import zipfile

import numpy as np
import pytest
import torch

from render import clone as clone_file
from render.clone import CloneFileError
from render.errors import FapcloneError


def test_vertices_are_linear_in_P(default_clone):
    c = default_clone
    rng = np.random.default_rng(0)
    P = rng.normal(size=(4, c.n_params))
    R = c.vertices(P)
    assert R.shape == (4, c.n_vertices, 3)
    np.testing.assert_allclose(c.vertices(np.zeros(c.n_params)), c.R0)
    np.testing.assert_allclose(R[0], c.R0 + (c.M @ P[0]).reshape(-1, 3))
    np.testing.assert_allclose(c.vertices(P[0] + P[1]) - c.R0, (R[0] - c.R0) + (R[1] - c.R0), atol=1e-9)


def test_M_rows_are_xyz_interleaved_and_static_rows_zero(default_clone):
    c = default_clone
    assert c.M.shape == (3 * c.n_vertices, 6)
    M3 = c.M.reshape(c.n_vertices, 3, 6)
    assert np.all(M3[~c.mobile] == 0)
    assert c.mobile.sum() >= 200
    # jaw opening moves the lower teeth down (-y)
    lt = c.info["lower_teeth_point"]
    assert M3[lt, 1, 0] < -1.0


def test_feature_points_follow_the_model(default_clone):
    c = default_clone
    P = np.array(c.visemes["a"])
    F0, MF = c.fp_basis()
    fp = c.feature_points(P)
    direct = np.einsum("fk,fkc->fc", c.fp_weights, c.vertices(P)[c.fp_vertices])
    np.testing.assert_allclose(fp, direct, atol=1e-9)
    np.testing.assert_allclose(F0, c.feature_points(np.zeros(6)))
    assert MF.shape == (len(c.fp_labels), 3, 6)


def test_wrong_P_is_one_clear_error(default_clone):
    with pytest.raises(FapcloneError, match="shape"):
        default_clone.vertices(np.zeros(5))
    with pytest.raises(FapcloneError, match="NaN"):
        default_clone.vertices(np.full(6, np.nan))


def test_blend_weights_normalised_decreasing_and_differentiable(default_clone):
    c = default_clone
    w = c.blend_weights(c.key_postures)
    np.testing.assert_allclose(w.sum(-1), 1.0)
    assert np.all(np.argmax(w, axis=1) == np.arange(3))        # each key dominates at its posture
    P = torch.tensor(np.array(c.visemes["ifi"]), dtype=torch.float64, requires_grad=True)
    wt = c.blend_weights(P)
    np.testing.assert_allclose(wt.detach().numpy(), c.blend_weights(P.detach().numpy()), atol=1e-12)
    (g,) = torch.autograd.grad(wt[1], P)
    eps = 1e-6
    fd = np.array([(c.blend_weights(P.detach().numpy() + eps * e)[1] -
                    c.blend_weights(P.detach().numpy() - eps * e)[1]) / (2 * eps) for e in np.eye(6)])
    np.testing.assert_allclose(g.numpy(), fd, rtol=1e-5, atol=1e-9)
    # decreasing with the distance to the key posture
    d = np.linspace(0, 3, 5)
    along = c.key_postures[0] + d[:, None] * np.ones(6) / np.sqrt(6)
    assert np.all(np.diff(c.blend_weights(along)[:, 0]) < 0)


def test_blended_texture_at_a_key_is_mostly_that_key(default_clone):
    c = default_clone
    tex = c.blended_texture(c.key_postures[2]).astype(float)
    err_own = np.abs(tex - c.textures[2]).mean()
    err_other = np.abs(tex - c.textures[0]).mean()
    assert tex.shape == c.textures.shape[1:] and err_own < err_other


def test_save_load_round_trip(default_clone, tmp_path):
    path = clone_file.save(default_clone, tmp_path / "c.npz")
    c2 = clone_file.load(path)
    for k in ("R0", "M", "faces", "uv", "textures", "key_postures", "fp_vertices", "fp_weights"):
        np.testing.assert_array_equal(getattr(c2, k), getattr(default_clone, k))
    assert c2.fp_labels == default_clone.fp_labels and c2.param_names == default_clone.param_names
    with np.load(path) as z:                               # other tools read R0 and M directly
        assert z["R0"].shape == (default_clone.n_vertices, 3)
        assert z["M"].shape == (3 * default_clone.n_vertices, 6)
    assert not list(tmp_path.glob(".*tmp"))
    np.testing.assert_array_equal(c2.param_std, default_clone.param_std)
    assert list(c2.visemes) == list(default_clone.visemes) and len(c2.visemes) > 5
    for k, v in default_clone.visemes.items():
        np.testing.assert_array_equal(c2.visemes[k], v)


def test_param_std_and_visemes_are_typed_fields(default_clone, tmp_path):
    """Clone.param_std and Clone.visemes: validated fields, stored as arrays; an older file that
    kept them in info loads with the same values (and without them in info)."""
    c = default_clone
    assert c.param_std.shape == (c.n_params,) and np.all(c.param_std > 0)
    assert "param_std" not in c.info and "visemes" not in c.info
    old = _rewrite(clone_file.save(c, tmp_path / "new.npz"), tmp_path / "old.npz",
                   meta={"info": {**c.info, "param_std": [float(v) for v in 2 * c.param_std],
                                  "visemes": {k: [float(x) for x in v] for k, v in c.visemes.items()}},
                         "viseme_names": []})
    with np.load(old) as z:
        data = {k: z[k] for k in z.files if k not in ("param_std", "viseme_postures")}
    np.savez(old, **data)
    back = clone_file.load(old)
    np.testing.assert_array_equal(back.param_std, 2 * c.param_std)
    assert list(back.visemes) == list(c.visemes) and "visemes" not in back.info
    bare = type(c)(**{**c.__dict__, "param_std": None, "visemes": None, "info": {}})
    assert np.all(bare.param_std == 1.0) and bare.visemes == {}
    for bad in ({"param_std": np.zeros(c.n_params)}, {"param_std": np.ones(c.n_params + 1)},
                {"visemes": {"a": np.ones(c.n_params - 1)}}, {"visemes": {"a": np.full(c.n_params, np.nan)}}):
        with pytest.raises(clone_file.CloneFileError, match="param_std|viseme"):
            type(c)(**{**c.__dict__, **bad})


def _rewrite(src, dst, **changes):
    with np.load(src) as z:
        data = {k: z[k] for k in z.files}
    meta = json.loads(str(data["meta"]))
    for k, v in changes.items():
        if k == "meta":
            meta.update(v)
        else:
            data[k] = v
    data["meta"] = np.array(json.dumps(meta))
    np.savez(dst, **data)
    return dst


@pytest.fixture(scope="module")
def saved(default_clone, tmp_path_factory):
    return clone_file.save(default_clone, tmp_path_factory.mktemp("clone") / "c.npz")


def bad_files(saved, tmp_path):
    raw = saved.read_bytes()
    (tmp_path / "truncated.npz").write_bytes(raw[: len(raw) // 2])
    (tmp_path / "garbage.npz").write_bytes(b"\x00not a zip file" * 50)
    with np.load(saved) as z:
        R0 = z["R0"].copy()
        M = z["M"].copy()
    R0[5, 1] = np.nan
    faces_bad = np.array([[0, 1, 10 ** 6]], np.int32)
    return {
        "truncated": tmp_path / "truncated.npz",
        "garbage": tmp_path / "garbage.npz",
        "version": _rewrite(saved, tmp_path / "v99.npz", meta={"version": 99}),
        "nan": _rewrite(saved, tmp_path / "nan.npz", R0=R0),
        "shape": _rewrite(saved, tmp_path / "shape.npz", M=M[:-3]),
        "index": _rewrite(saved, tmp_path / "index.npz", faces=faces_bad),
        "missing": tmp_path / "does_not_exist.npz",
    }


@pytest.mark.parametrize("kind,pattern", [
    ("truncated", "not a readable clone"), ("garbage", "not a readable clone"),
    ("version", "version 99"), ("nan", "NaN"), ("shape", "M must be"),
    ("index", "faces index"), ("missing", "not found")])
def test_load_rejects_bad_files_with_one_line(saved, tmp_path, kind, pattern):
    path = bad_files(saved, tmp_path)[kind]
    with pytest.raises(CloneFileError, match=pattern) as e:
        clone_file.load(path)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("kind", ["truncated", "version", "nan"])
def test_cli_bad_clone_file_exit_2_no_traceback(saved, tmp_path, kind):
    path = bad_files(saved, tmp_path)[kind]
    r = subprocess.run([sys.executable, "-m", "tracker", "clone", "info", str(path)],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_export_mesh_formats(default_clone, tmp_path):
    import trimesh
    out = tmp_path / "a.ply"
    r = subprocess.run([sys.executable, "-m", "tracker", "clone", "export", "default", "-o", str(out),
                        "--viseme", "a"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    for ext in ("glb", "obj"):
        default_clone.to_trimesh(np.array(default_clone.visemes["a"])).export(tmp_path / f"a.{ext}")
    for ext in ("ply", "glb", "obj"):
        m = trimesh.load(tmp_path / f"a.{ext}", force="mesh", process=False)
        assert len(m.vertices) >= default_clone.n_vertices - 10
    # the exported [a] posture has the jaw open: the mesh's chin is lower than the neutral's
    m = trimesh.load(out, process=False)
    assert m.vertices[:, 1].min() < default_clone.R0[:, 1].min() - 2
    r = subprocess.run([sys.executable, "-m", "tracker", "clone", "export", "default", "-o",
                        str(tmp_path / "a.xyz")], capture_output=True, text=True)
    assert r.returncode == 2 and "unsupported export format" in r.stderr


def test_npz_zip_members_are_plain_arrays(saved):
    with zipfile.ZipFile(saved) as z:
        names = set(z.namelist())
    assert {"R0.npy", "M.npy", "meta.npy", "textures.npy"} <= names
