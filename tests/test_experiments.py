"""Rate–distortion (Fig. 7) and cross-clone (Fig. 6) experiments, and their CLI."""
from __future__ import annotations

import itertools
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from tracker import experiments as ex
from tracker.cli import main
from tracker.fap.params import fap_matrix, realised_faps
from tracker.fap.tables import PAPER_8_FAPS


@pytest.fixture(scope="module")
def gt36(default_clone):
    return ex.synthetic_params(default_clone, 36.0, 0)


@pytest.fixture(scope="module")
def rd36(default_clone, gt36):
    return ex.rate_distortion(default_clone, gt36.P, gt36.fps)


def test_kbps_at_interpolates_flags_and_misses():
    v, f = ex.kbps_at([3.0, 1.0, 2.0], [40.0, 20.0, 35.0])       # unsorted input
    assert not f and v == pytest.approx(1.0 + (30 - 20) / (35 - 20) * 1.0)
    assert ex.kbps_at([1.0, 2.0], [31.0, 40.0]) == (1.0, True)
    assert ex.kbps_at([1.0, 2.0], [10.0, 29.9]) == (None, False)
    assert ex.kbps_at([1.0, 2.0, 3.0], [20.0, 30.0, 33.0]) == (2.0, False)


def test_best_subset_is_best_conditioned(default_clone):
    S = ex.best_subset(default_clone)
    assert len(S) == 6 and set(S) <= set(PAPER_8_FAPS)
    A = fap_matrix(default_clone)
    conds = {T: np.linalg.cond(A[np.array(T) - 1]) for T in itertools.combinations(PAPER_8_FAPS, 6)}
    assert np.linalg.cond(A[np.array(S) - 1]) == pytest.approx(min(conds.values()))
    for cands in ((23, 24, 25, 26, 27, 28), (3, 14, 16)):            # eyeballs (no row of A); too few
        with pytest.raises(ex.ExperimentError):
            ex.best_subset(default_clone, cands, 6)


def test_rate_distortion_curves(default_clone, rd36):
    r = rd36
    assert r["measured_faps"] == realised_faps(default_clone) and r["n_measured_faps"] >= 29
    assert set(r["curves"]) == set(ex.CURVES)
    for name, c in r["curves"].items():
        assert c["fap_quant"] == list(range(1, 32))
        assert len(c["kbps"]) == len(c["psnr_db"]) == 31
        assert c["kbps"][0] > c["kbps"][-1] > 0, name                  # coarser quantiser, fewer bits
        assert c["psnr_db"][0] > c["psnr_db"][-1], name
    a, b = r["curves"]["reference"], r["curves"]["regularised"]
    assert a["kbps"] == b["kbps"]                                      # the same bitstreams
    assert r["curves"]["subset8"]["faps"] == list(PAPER_8_FAPS)
    assert len(r["curves"]["subset26"]["faps"]) == 26
    k8 = r["curves"]["subset8"]["kbps"]
    assert max(k8) < min(a["kbps"])                                    # 8 FAPs cost less at every quant
    gain = np.subtract(b["psnr_db"], a["psnr_db"])
    assert np.median(gain) == pytest.approx(r["regularization_gain_db_median"], abs=1e-3)
    assert (gain[1:] > 3).all()                                        # eq. 2 helps at every coarse quant


def test_rate_distortion_paper_claims_measured(rd36):
    """The paper's figures on the 36 s ground-truth stream (see docs/experiments.md for the values)."""
    r = rd36
    assert r["regularization_gain_db_median"] >= 7.0
    k = r["kbps_at_30db"]
    assert k["reference"] is not None and not r["above_30db_everywhere"]["reference"]
    assert k["subset8"] is not None and k["subset8"] < 0.5 * k["reference"]
    assert r["above_30db_everywhere"]["regularised"]                   # eq. 2 keeps ≥ 30 dB at q = 31


def test_rd_files(tmp_path, rd36):
    ex.write_rd_csv(rd36, tmp_path / "rd.csv")
    rows = (tmp_path / "rd.csv").read_text().splitlines()
    assert rows[0] == "curve,n_coded_faps,fap_quant,kbps,psnr_db" and len(rows) == 1 + 5 * 31
    ex.plot_rate_distortion(rd36, tmp_path / "rd.png")
    img = cv2.imread(str(tmp_path / "rd.png"))
    assert img is not None and img.shape[0] > 300 and img.std() > 10


def test_cross_clone_closures_and_placement(default_clone, other_clone, gt36):
    closures = ex.closures_of(gt36)
    P, cl = gt36.P[:250], closures[closures < 250]
    r = ex.cross_clone(default_clone, [default_clone, other_clone], P, cl)
    d, o = r["clones"]["default"], r["clones"]["other"]
    assert r["lips_closed_on_all"] and d["closure_gap_max_mm"] < 1.0 and o["closure_gap_max_mm"] < 1.0
    assert d["open_gap_max_mm"] > 8 and o["open_gap_max_mm"] > 8      # the lips do open in between
    assert o["advance_mm"] - d["advance_mm"] > 1.0                    # each keeps its own placement
    assert abs(o["width_mm"] - d["width_mm"]) > 1.0
    with pytest.raises(ex.ExperimentError, match="no bilabial"):
        ex.cross_clone(default_clone, [other_clone], P, [])


def test_load_params_errors(tmp_path, default_clone):
    with pytest.raises(ex.ExperimentError, match="not found"):
        ex.load_params(tmp_path / "none.npz", default_clone)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ex.ExperimentError, match="readable"):
        ex.load_params(tmp_path / "junk.npz", default_clone)
    np.savez(tmp_path / "bad.npz", P=np.zeros((10, 3)))
    with pytest.raises(ex.ExperimentError, match="P must be"):
        ex.load_params(tmp_path / "bad.npz", default_clone)


def test_cli_rate_distortion_and_cross_clone(tmp_path, capsys, default_clone):
    src = ex.synthetic_params(default_clone, 8.0, 3)
    inp = tmp_path / "gt.npz"
    from tracker.rig.synth import plan, SynthOptions
    rec = plan(default_clone, SynthOptions(seconds=8.0, seed=3))
    np.savez(inp, P=rec.P, rotation=rec.rotation, fps=25.0, phones=np.array([p[0] for p in rec.phones]),
             phone_frames=np.array([p[1:] for p in rec.phones]))
    assert main(["experiment", "rate-distortion", "--input", str(inp), "--quants", "1,8,31",
                 "--out", str(tmp_path / "rd"), "--json", "--curves", "seed"]) == 0
    js = json.loads(capsys.readouterr().out)
    assert js["curves"]["reference"]["fap_quant"] == [1, 8, 31] and js["frames"] == len(src.P)
    for f in ("rate_distortion.json", "rate_distortion.png", "rate_distortion.csv"):
        assert (tmp_path / "rd" / f).stat().st_size > 0
    assert main(["experiment", "cross-clone", "--input", str(inp), "--out", str(tmp_path / "cc")]) == 0
    out = capsys.readouterr().out
    assert "closure gap" in out and (tmp_path / "cc" / "cross_clone.png").stat().st_size > 10000
    js = json.loads((tmp_path / "cc" / "cross_clone.json").read_text())
    assert set(js["clones"]) == {"default", "other"} and js["closure_frames"] == ex.closures_of(src).tolist()


BEST8 = [3, 7, 14, 21, 39, 41, 51, 58]


@pytest.fixture(scope="module")
def rd_model(default_clone):
    """Every curve (the seed's and issue 14's) on 8 s of speech, I plane every 2 s."""
    src = ex.synthetic_params(default_clone, 8.0, 0)
    return ex.rate_distortion(default_clone, src.P, src.fps, [10, 18, 26, 31], 50,
                              curves=ex.ALL_CURVES, best8=BEST8)


def test_rate_distortion_model_curves(rd_model, tmp_path):
    r = rd_model
    assert list(r["curves"]) == list(ex.ALL_CURVES) and set(r["per_curve"]) == set(ex.ALL_CURVES)
    for name, c in r["per_curve"].items():
        assert {"kbps_at_30db", "regularization_gain_db_median", "intra_period", "decoder",
                "lookahead_frames", "low_delay"} <= set(c) and c["intra_period"] == 50, name
    pc, cv = r["per_curve"], r["curves"]
    assert pc["regularised_kalman"]["lookahead_frames"] == 0 and pc["regularised_kalman"]["low_delay"]
    assert pc["regularised_smoother"]["lookahead_frames"] == ex.SMOOTHER_LAG
    assert pc["model8"]["low_delay"] and pc["best8"]["low_delay"]
    assert 0 < pc["best8_skip"]["lookahead_frames"] <= 6 and not pc["best8_skip"]["low_delay"]
    assert pc["best8_hold"]["low_delay"] and all(f < 1 for f in pc["best8_hold"]["sent_fraction"])
    assert pc["regularised_kalman"]["temporal_gain_db_median"] > 0.3
    assert pc["regularised_smoother"]["temporal_gain_db_median"] > pc["regularised_kalman"]["temporal_gain_db_median"]
    assert pc["subset8_smoother"]["temporal_gain_db_median"] > 0.5
    assert pc["regularised"]["regularization_gain_db_median"] == r["regularization_gain_db_median"]
    assert pc["regularised_smoother"]["regularization_gain_db_median"] > r["regularization_gain_db_median"]
    assert cv["best8"]["faps"] == BEST8 and r["best8_selected_on"] == "given"
    # same FAPs, same fap_quant: the model-aware encoder's stream is read better by eq. 2
    assert all(m > c for m, c in zip(cv["model8"]["psnr_db"], cv["subset8"]["psnr_db"]))
    # skip_frames send fewer planes; per-segment fap_quant stays within its targets
    assert all(f < 1 for f in pc["best8_skip"]["sent_fraction"])
    assert all(a <= b + 1e-9 for a, b in zip(cv["best8_rate"]["kbps"], cv["best8_skip"]["kbps"]))
    assert cv["reference_plain"]["psnr_db"] == cv["reference"]["psnr_db"]    # same levels
    assert all(p > a for p, a in zip(cv["reference_plain"]["kbps"], cv["reference"]["kbps"]))
    assert {"subset8/reference", "subset8/reference_plain", "best8_skip/reference"} <= set(r["ratios_at_30db"])
    ex.write_rd_csv(r, tmp_path / "rd.csv")
    assert len((tmp_path / "rd.csv").read_text().splitlines()) == 1 + len(ex.ALL_CURVES) * 4
    ex.plot_rate_distortion(r, tmp_path / "rd.png")
    img = cv2.imread(str(tmp_path / "rd.png"))
    assert img is not None and img.shape[1] > 1.6 * img.shape[0]              # two panels


def test_rd_subset_beats_the_papers_8(default_clone):
    """On its (training) trajectory the chosen 8 reach 30 dB at a lower classic-coder rate."""
    from tracker.fap.codec import decode, encode
    from tracker.fap.params import stream_from_params
    from tracker.fap.interpret import Interpreter
    from tracker.fap.psnr import fap_psnr
    P = ex.synthetic_params(default_clone, 12.0, 1).P
    qs = list(range(6, 32, 3))
    S = ex.rd_subset(default_clone, P, 25.0, 50, qs)
    assert len(S) == 8 and set(S) <= set(realised_faps(default_clone)) and S != list(PAPER_8_FAPS)
    it = Interpreter(default_clone)
    ref = stream_from_params(default_clone, P, None, 25.0, realised_faps(default_clone))

    def rate(faps):
        st = stream_from_params(default_clone, P, None, 25.0, faps)
        pts = [(encode(st, q, 50), q) for q in qs]
        return ex.kbps_at([r.kbps(25.0) for r, _ in pts],
                          [fap_psnr(ref, it.interpret_stream(decode(r.data).stream)[0])[0] for r, _ in pts])[0]
    assert rate(S) < 0.95 * rate(list(PAPER_8_FAPS))
    with pytest.raises(ex.ExperimentError, match="does not realise"):
        ex.rd_subset(default_clone, P, 25.0, 50, qs, start=[3, 15, 16, 17, 51, 52, 53, 54])


def test_cli_rate_distortion_model_curves(tmp_path, capsys):
    assert main(["experiment", "rate-distortion", "--seconds", "4", "--quants", "16,31", "--intra-period", "50",
                 "--curves", "best8_rate,regularised_kalman", "--best8", *map(str, BEST8),
                 "--out", str(tmp_path / "rd"), "--json"]) == 0
    js = json.loads(capsys.readouterr().out)
    assert set(js["curves"]) == {"reference", "regularised_kalman", "best8_skip", "best8_rate"}
    assert js["per_curve"]["best8_rate"]["intra_period"] == 50
    assert main(["experiment", "rate-distortion", "--seconds", "4", "--quants", "31", "--curves", "model8",
                 "--out", str(tmp_path / "rd2")]) == 0
    assert "model8" in capsys.readouterr().out


@pytest.mark.parametrize("args, msg", [
    (["rate-distortion", "--curves", "bogus"], "--curves"),
    (["rate-distortion", "--best8", "3", "15", "16", "17", "51", "52", "53", "54"], "does not realise"),
    (["rate-distortion", "--best8", "3", "14"], "8 distinct"),
    (["rate-distortion", "--best8"], "empty"),
    (["rate-distortion", "--quants", "0-3"], "1..31"),
    (["rate-distortion", "--quants", "a,b"], "--quants"),
    (["rate-distortion", "--input", "missing.npz"], "not found"),
    (["cross-clone", "--quant", "40"], "--quant"),
])
def test_cli_bad_input_exit_2(tmp_path, args, msg):
    r = subprocess.run([sys.executable, "-m", "tracker", "experiment", *args, "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o" / "rate_distortion.json").exists()


def test_load_params_reads_a_ground_truth_as_a_track(tmp_path, default_clone):
    """load_params and synthetic_params give the same Track: P, pose, fps and the phones (closures)."""
    from tracker.rig.synth import SynthOptions, plan
    from tracker.tracking.sequence import Track
    src = ex.synthetic_params(default_clone, 4.0, 2)
    rec = plan(default_clone, SynthOptions(seconds=4.0, seed=2))
    np.savez(tmp_path / "gt.npz", P=rec.P, rotation=rec.rotation, fps=25.0,
             phones=np.array([p[0] for p in rec.phones]), phone_frames=np.array([p[1:] for p in rec.phones]))
    t = ex.load_params(tmp_path / "gt.npz", default_clone)
    assert isinstance(t, Track) and isinstance(src, Track)
    assert np.array_equal(t.P, src.P) and np.array_equal(t.rotation, src.rotation) and t.translation is None
    assert t.phones == src.phones and len(ex.closures_of(t)) > 0
    assert np.array_equal(ex.closures_of(t), ex.closures_of(src)) and t.source == str(tmp_path / "gt.npz")
    np.savez(tmp_path / "nop.npz", rotation=rec.rotation)
    with pytest.raises(ex.ExperimentError, match="no 'P' array"):
        ex.load_params(tmp_path / "nop.npz", default_clone)
