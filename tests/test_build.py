"""Guided PCA builder: registration, parameter order, variance explained, CLI."""
import json
import subprocess
import sys

import numpy as np
import pytest

from render.camera import so3_exp
from tracker.clones.build import CaptureError, guided_pca, kabsch, load_capture, register
from tracker.clones.speakers import make_capture


def test_kabsch_recovers_a_rigid_motion():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(30, 3))
    R = so3_exp(np.array([0.3, -0.2, 0.5]))
    t = np.array([1.0, 2.0, -3.0])
    R2, t2 = kabsch(A, A @ R.T + t)
    np.testing.assert_allclose(R2, R, atol=1e-10)
    np.testing.assert_allclose(t2, t, atol=1e-10)


@pytest.fixture(scope="module", params=["default", "other"])
def capture(request):
    return make_capture(request.param)


def test_registration_removes_head_motion(capture):
    Y = register(capture["points"], capture["static"])
    spread = Y[:, capture["static"]].std(0).mean()
    assert spread < 0.3          # the marker noise (0.15 mm) remains, the head motion (4 mm) is gone
    assert capture["points"][:, capture["static"]].std(0).mean() > 2.0


def test_six_parameters_explain_more_than_96_percent(capture):
    m = guided_pca(capture["points"], capture["labels"], capture)
    assert m.M.shape == (3 * capture["points"].shape[1], 6)
    assert m.total_explained >= 0.96
    assert np.all(m.variance_explained > 0)
    # unit variance scores, neutral at zero
    np.testing.assert_allclose(m.scores.std(0), 1.0, rtol=1e-9)
    np.testing.assert_allclose(m.scores[list(m.labels).index("sil")], 0.0, atol=1e-12)
    # jaw first: the jaw parameter correlates with the true jaw angle
    r = np.corrcoef(m.scores[:, 0], capture["true_controls"][:, 0])[0, 1]
    assert r > 0.95
    # protrusion parameter follows the true protrusion control
    r = np.corrcoef(m.scores[:, 2], capture["true_controls"][:, 2])[0, 1]
    assert r > 0.8


def test_ict_facekit_build_reports_variance(shared_data):
    from tracker.clones.ict import ict_capture
    cap = ict_capture(shared_data / "ict_facekit" / "ict_face_speech_subset.npz")
    assert cap["points"].shape[0] >= 34
    m = guided_pca(cap["points"], cap["labels"], cap)
    rep = m.report()
    print("ICT variance explained:", json.dumps(rep))
    assert 0.5 < rep["total"] <= 1.0 and len(rep["variance_explained"]) == 6


def test_cli_build_json(tmp_path):
    cap = tmp_path / "cap.npz"
    out = tmp_path / "clone.npz"
    r = subprocess.run([sys.executable, "-m", "tracker", "clone", "capture", "default", "-o", str(cap)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([sys.executable, "-m", "tracker", "clone", "build", str(cap), "-o", str(out), "--json"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert set(rep["variance_explained"]) == {"jaw_open", "jaw_advance", "lip_protrusion", "lip_stretch",
                                              "upper_lip_raise", "lower_lip_lower"}
    assert rep["total"] >= 0.96
    from render.clone import load
    assert load(out).n_params == 6


def test_bad_captures(tmp_path):
    cap = make_capture("default")
    bad = dict(cap)
    bad["points"] = cap["points"].copy()
    bad["points"][0, 0, 0] = np.nan
    np.savez(tmp_path / "nan.npz", **bad)
    with pytest.raises(CaptureError, match="NaN"):
        load_capture(tmp_path / "nan.npz")
    bad = {k: v for k, v in cap.items() if k != "lips"}
    np.savez(tmp_path / "nolips.npz", **bad)
    r = subprocess.run([sys.executable, "-m", "tracker", "clone", "build", str(tmp_path / "nolips.npz"),
                        "-o", str(tmp_path / "x.npz")], capture_output=True, text=True)
    assert r.returncode == 2 and "lips" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "x.npz").exists()
