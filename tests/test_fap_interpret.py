"""Clone → FAP conversion, interpretation (eq. 2), cross-clone, PSNR, and the CLI end to end."""
import numpy as np

from tracker.cli import main
from tracker.fap.params import (fap_matrix, faps_from_params, head_faps, head_rotation,
                                 realised_faps, stream_from_params)
from tracker.fap.fapfile import read_fap
from tracker.fap.interpret import Interpreter
from tracker.fap.psnr import psnr_arrays
from tracker.fap.tables import N_FAPS, PAPER_8_FAPS


def random_P(clone, n, seed=0):
    lo, hi = clone.param_ranges.T
    return np.random.default_rng(seed).uniform(0.8 * lo, 0.8 * hi, (n, clone.n_params))


def test_fap_matrix_is_feature_point_displacement(default_clone):
    c = default_clone
    A = fap_matrix(c)
    P = random_P(c, 3)
    fp = c.feature_points(P)
    F0 = c.feature_points(np.zeros(c.n_params))
    u = c.fapu()
    j = c.fp_index("2.1")
    assert np.allclose(P @ A[2], -(fp[:, j, 1] - F0[j, 1]) / u["MNS"])     # open_jaw: down
    j = c.fp_index("8.3")
    assert np.allclose(P @ A[52], (fp[:, j, 0] - F0[j, 0]) / u["MW"])      # FAP 53: left
    nums = realised_faps(c)
    assert set(PAPER_8_FAPS) <= set(nums) and all(3 <= k <= 68 for k in nums)
    assert 48 not in nums and {48, 49, 50} <= set(realised_faps(c, head=True))


def test_head_rotation_round_trip_and_signs():
    w = np.random.default_rng(1).normal(0, 0.2, (20, 3))
    from render.camera import so3_exp
    from tracker.fap.params import FRONTAL
    R = FRONTAL @ so3_exp(w)
    f = head_faps(R)
    assert np.allclose(so3_exp(head_rotation(f)), R, atol=1e-12)
    ex = np.array([[0.1, 0, 0]])
    assert np.allclose(head_faps(FRONTAL @ so3_exp(ex)), [[1e4, 0, 0]])   # pitch about +x


def test_interpretation_is_exact_on_float_faps(default_clone):
    c = default_clone
    P = random_P(c, 200)
    F, mask = faps_from_params(c, P)
    it = Interpreter(c)
    nums = np.array(realised_faps(c))
    rng = np.random.default_rng(3)
    subsets = [list(PAPER_8_FAPS)] + [rng.choice(nums, rng.integers(8, len(nums) + 1), replace=False)
                                      for _ in range(30)]
    exact = 0
    for sub in subsets:
        m = np.zeros(N_FAPS, bool)
        m[np.asarray(sub) - 1] = True
        _, _, _, reg = it.solver(m)
        if reg:
            continue
        P2, F2 = it.interpret(np.where(m, F, 0.0), m)
        assert np.abs(P2 - P).max() < 1e-6
        assert np.abs(F2[:, mask] - F[:, mask]).max() < 1e-6
        exact += 1
    assert exact >= 25
    assert len(it._cache) >= exact


def test_under_determined_subset_is_regularised_and_clamped(default_clone):
    c = default_clone
    it = Interpreter(c)
    m = np.zeros(N_FAPS, bool)
    m[[2, 50]] = True  # FAPs 3 and 51 only
    _, _, _, reg = it.solver(m)
    assert reg
    F, _ = faps_from_params(c, random_P(c, 50))
    P = it.params(np.where(m, F, 0) * 50, m)
    assert np.all(P >= c.param_ranges[:, 0] - 1e-12) and np.all(P <= c.param_ranges[:, 1] + 1e-12)


def test_cross_clone(default_clone, other_clone):
    P = random_P(default_clone, 100, seed=5)
    s = stream_from_params(default_clone, P)
    out, Pb = Interpreter(other_clone).interpret_stream(s)
    assert out.n_frames == 100 and np.all(np.isfinite(Pb))
    assert set(realised_faps(other_clone)) <= set(out.active)


def test_psnr_definition():
    ref = np.array([[0.0], [10.0], [0.0], [10.0]])
    assert np.isclose(psnr_arrays(ref, ref + 1)[0], 20.0)
    assert psnr_arrays(ref, ref)[0] == 100.0


def test_cli_end_to_end(default_clone, other_clone, shared_data, tmp_path, capsys):
    P = random_P(default_clone, 120, seed=7)
    pose = np.zeros((120, 6))
    pose[:, :3] = [np.pi, 0, 0]
    pose[:, 1] += 0.05 * np.sin(np.arange(120) / 10)
    np.savez(tmp_path / "track.npz", P=P, pose=pose)
    fap = tmp_path / "a.fap"
    assert main(["fap", "from-params", str(tmp_path / "track.npz"), "--clone", "default", "-o", str(fap)]) == 0
    s = read_fap(fap)
    assert s.n_frames == 120 and {48, 49, 50} <= set(s.active)
    capsys.readouterr()
    assert main(["fap", "info", str(fap), "--json"]) == 0
    assert '"frames": 120' in capsys.readouterr().out
    fba = tmp_path / "a.fba"
    assert main(["fap", "encode", str(fap), "-o", str(fba), "--quant", "0", "--json"]) == 0
    out = capsys.readouterr().out
    assert '"kbps"' in out and '"bits"' in out
    dec = tmp_path / "d.fap"
    assert main(["fap", "decode", str(fba), "-o", str(dec)]) == 0
    assert read_fap(dec).same_as(s)
    reg = tmp_path / "r.fap"
    assert main(["fap", "interpret", str(dec), "--clone", "default", "-o", str(reg),
                 "--params", str(tmp_path / "p.npz")]) == 0
    r = read_fap(reg)
    lin = np.array(realised_faps(default_clone)) - 1
    worst = np.abs(r.values[:, lin] - s.values[:, lin]).max()
    assert worst <= 3, worst
    assert np.array_equal(r.values[:, 47:50], s.values[:, 47:50])
    assert np.abs(np.load(tmp_path / "p.npz")["P"] - P).max() < 0.05
    capsys.readouterr()
    assert main(["fap", "psnr", str(fap), str(reg), "--json"]) == 0
    assert '"psnr_db"' in capsys.readouterr().out
    assert main(["fap", "interpret", str(fap), "--clone", "other", "-o", str(tmp_path / "o.fap")]) == 0
    # bad input: one line on stderr, exit 2, no output file
    bad = tmp_path / "bad.fap"
    bad.write_text("2.1 x 25 1\n0 1\n")
    assert main(["fap", "encode", str(bad), "-o", str(tmp_path / "bad.fba")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "bad.fap:2" in err and not (tmp_path / "bad.fba").exists()
    assert main(["fap", "decode", str(bad), "-o", str(tmp_path / "x.fap")]) == 2
    sample = sorted((shared_data / "fap_samples" / "xface").glob("*.fap"))[0]
    assert main(["fap", "encode", str(sample), "-o", str(tmp_path / "x.fba"), "--quant", "4"]) == 0


def test_from_params_clamps_p_outside_the_ranges(default_clone, tmp_path, capsys):
    """Issue 12 part 2: P = 1e30 used to become INT64_MIN FAPs in a .fap fapclone refused to read.
    Now P is clamped to the clone's parameter ranges (as interpret clamps), with a warning."""
    import pytest
    from tracker.fap.params import clamp_params
    from tracker.fap.errors import FapError
    c = default_clone
    P = random_P(c, 6, seed=2)
    P[2, 0], P[3, 1], P[4] = 1e30, -1e30, 50.0
    np.savez(tmp_path / "p.npz", P=P)
    fap = tmp_path / "p.fap"
    assert main(["fap", "from-params", str(tmp_path / "p.npz"), "--clone", "default", "-o", str(fap)]) == 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "8 values of P outside" in err
    s = read_fap(fap)
    Pc, counts = clamp_params(c, P)
    assert sum(counts.values()) == 8
    assert s.same_as(stream_from_params(c, Pc))
    assert np.abs(s.values).max() < 10 ** 5
    P2 = Interpreter(c).params(s.values, s.masks)
    lo, hi = c.param_ranges.T
    assert np.all(P2 >= lo - 1e-9) and np.all(P2 <= hi + 1e-9)
    with pytest.raises(FapError, match="beyond"):
        stream_from_params(c, P)                              # the library without clamp refuses
