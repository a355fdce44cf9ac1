"""Model-aware FAP encoding (tracker.fap.model_coding), decoder-side temporal regularisation
(tracker.fap.smoothing), the codec hook they use (codec.encode_segments), and their CLI."""
from __future__ import annotations

import hashlib
import json
import subprocess
import sys

import numpy as np
import pytest

from tracker import experiments as ex
from tracker.cli import main
from tracker.fap import smoothing as sm
from tracker.fap.codec import decode, encode, encode_segments
from tracker.fap.params import realised_faps, stream_from_params
from tracker.fap.fapfile import read_fap, write_fap
from tracker.fap.interpret import Interpreter
from tracker.fap.model_coding import (ModelCodingError, ModelOptions, check_faps, encode_model,
                                      encode_model_rate, encode_model_rates, encode_stream, project)
from tracker.fap.psnr import fap_psnr
from tracker.fap.tables import FAPS, PAPER_8_FAPS

BEST8 = [3, 7, 14, 21, 39, 41, 51, 58]

#: sha256[:16] of the classic encoder's bytes and of its decoded (values, frames, masks) for
#: xface/anger.fap, computed with main at 4f587b2 (before the model-aware encoder existed).
GOLDEN = {(0, 25): (4270, "b564c9df2f67ee8f", "a72cdec78bb353b9"),
          (1, 25): (3121, "82ea1159d7921b07", "2c00619078381a05"),
          (8, 0): (1174, "bc7b1a1e1a439e82", "d8750d8cfb20ef77"),
          (31, 10): (1654, "57a3f060ac8be2d1", "7270e6863dfb3b07")}


def _h(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()[:16]


@pytest.fixture(scope="module")
def gt8(default_clone):
    return ex.synthetic_params(default_clone, 8.0, 0)


@pytest.fixture(scope="module")
def ref8(default_clone, gt8):
    return stream_from_params(default_clone, gt8.P, None, 25.0, realised_faps(default_clone))


# ------------------------------------------------------------- the classic coder is unchanged
@pytest.mark.parametrize("quant, period", sorted(GOLDEN))
def test_classic_encoder_bit_identical_and_decoding_unchanged(shared_data, quant, period):
    s = read_fap(shared_data / "fap_samples" / "xface" / "anger.fap")
    r = encode(s, quant, period)
    d = decode(r.data).stream
    n, h_data, h_dec = GOLDEN[(quant, period)]
    assert (len(r.data), _h(r.data)) == (n, h_data)
    assert _h(d.values.tobytes() + d.frames.tobytes() + d.masks.tobytes()) == h_dec


def test_encode_segments_matches_encode_and_default_ranges(ref8):
    for q in (1, 13, 31):
        a = encode(ref8, q, 25)
        assert encode_segments(ref8, q, range(0, ref8.n_frames, 25)).data == a.data
        plain = encode_segments(ref8, q, range(0, ref8.n_frames, 25), ranges="default")
        assert decode(plain.data).stream.same_as(a.recon)            # same levels, other ranges
        assert plain.bits != a.bits
    seg = encode_segments(ref8, [4, 30], [0, 100])                   # per-segment fap_quant
    dec = decode(seg.data).stream
    assert dec.same_as(seg.recon) and seg.intra[[0, 100]].all() and seg.intra.sum() == 2
    st = sm.quant_steps(dec, seg.intra)
    qp = np.array([f.qp for f in FAPS])
    assert np.array_equal(st[50], qp * 4) and np.array_equal(st[150], qp * 30)
    for bad in ([1, 5], [0, 0], [0, 500]):
        with pytest.raises(Exception, match="I-plane"):
            encode_segments(ref8, 8, bad)


# ---------------------------------------------------------------- model-aware encoder
def test_model_stream_decodes_with_the_plain_decoder(default_clone, gt8, ref8):
    P = gt8.P
    it = Interpreter(default_clone)
    for opt in (ModelOptions(16, 50), ModelOptions(16, 50, max_skip=6)):
        r = encode_model(P, default_clone, PAPER_8_FAPS, 25.0, opt)
        res = decode(r.data)                                         # the plain decoder, as any .fba
        assert not res.warnings and res.stream.same_as(r.recon)
        assert np.array_equal(res.stream.frames, r.frames)
        assert res.stream.active == list(PAPER_8_FAPS)
        steps = (np.array([FAPS[f - 1].qp for f in PAPER_8_FAPS]) * 16)
        assert np.all(res.stream.values[:, np.array(PAPER_8_FAPS) - 1] % steps == 0)
        fill = "linear" if opt.max_skip else "hold"
        out, Pd = sm.interpret_decoded(it, res.stream, sm.Decoder("eq2", fill=fill), res.intra, len(P) - 1)
        assert out.n_frames == len(P) and np.allclose(Pd, r.P)        # the encoder's model of it is exact
        if opt.max_skip:
            f = r.frames
            assert len(f) < len(P) and np.diff(f).max() <= opt.max_skip + 1
            assert set(range(0, len(P), 50)) | {len(P) - 1} <= set(f.tolist())   # I planes and the end
            assert res.intra.sum() == 4 and np.all(f[res.intra] % 50 == 0)
        else:
            assert np.array_equal(r.frames, np.arange(len(P)))
            assert fap_psnr(ref8, it.interpret_stream(res.stream)[0])[0] == pytest.approx(
                fap_psnr(ref8, out)[0])


def test_model_aware_beats_classic_at_equal_rate(default_clone, gt8, ref8):
    """At each fap_quant the model-aware levels give a higher interpreted PSNR than the classic
    coder's, and over the sweep the rate at 30 dB is lower (8 s of speech, the paper's 8)."""
    P = gt8.P
    it = Interpreter(default_clone)
    s8 = stream_from_params(default_clone, P, None, 25.0, list(PAPER_8_FAPS))
    qs = (12, 16, 20, 24, 28)
    classic, model = ([], []), ([], [])
    for q in qs:
        c = encode(s8, q, 50)
        classic[0].append(c.kbps(25.0))
        classic[1].append(fap_psnr(ref8, it.interpret_stream(decode(c.data).stream)[0])[0])
        m = encode_model(P, default_clone, PAPER_8_FAPS, 25.0, ModelOptions(q, 50))
        model[0].append(m.kbps)
        model[1].append(fap_psnr(ref8, it.interpret_stream(decode(m.data).stream)[0])[0])
    assert all(pm > pc + 1.0 for pm, pc in zip(model[1], classic[1]))
    assert ex.kbps_at(*model)[0] < 0.95 * ex.kbps_at(*classic)[0]


def test_rate_target_met_with_per_segment_quant(default_clone, gt8):
    P = gt8.P
    r, looser = encode_model_rates(P, default_clone, BEST8, [0.65, 0.75], 25.0, ModelOptions(max_skip=6))
    for t, x in ((0.65, r), (0.75, looser)):
        assert x.bits <= t * 1000 * len(P) / 25.0 and x.kbps > t - 0.03
        assert len(x.quants) == 4 and len(set(x.quants)) > 1            # one fap_quant per 2-s segment
        res = decode(x.data)
        assert res.stream.same_as(x.recon) and not res.warnings
    uniform = encode_model(P, default_clone, BEST8, 25.0, ModelOptions(11, max_skip=6))
    assert uniform.kbps <= 0.75                                        # a uniform choice within budget…
    assert looser.segment_distortion.sum() < uniform.segment_distortion.sum()   # …that the allocation beats
    assert looser.segment_distortion.sum() < r.segment_distortion.sum()
    with pytest.raises(ModelCodingError, match="cannot be reached"):
        encode_model_rate(P, default_clone, BEST8, 0.2, 25.0, ModelOptions())


def test_bad_requests(default_clone, gt8):
    with pytest.raises(ModelCodingError, match="empty"):
        check_faps(default_clone, [])
    with pytest.raises(ModelCodingError, match=r"does not realise FAP\(s\) \[15\]"):
        check_faps(default_clone, [3, 15])                             # shift_jaw: lateral, not realised
    with pytest.raises(ModelCodingError, match="3..68"):
        check_faps(default_clone, [1, 3])
    with pytest.raises(ModelCodingError, match="P must be"):
        encode_model(np.zeros((5, 3)), default_clone, PAPER_8_FAPS)
    for kw in ({"quant": 0}, {"max_skip": 15}, {"fill": "cubic"}, {"intra_period": -1}):
        with pytest.raises(ModelCodingError):
            ModelOptions(**kw)
    assert check_faps(default_clone, [54, 3, 3]) == [3, 54]


def test_projection_and_stream_input(default_clone, gt8, ref8):
    """A .fap input is projected onto the model (eq. 2 over its FAPs); frame gaps are filled in P."""
    assert np.abs(project(ref8, default_clone) - gt8.P).max() < 0.06     # integer FAPs: ≤ 0.048 (docs/fap.md)
    keep = np.ones(ref8.n_frames, bool)
    keep[[5, 6, 77]] = False
    holed = type(ref8)(25.0, ref8.frames[keep] + 10, ref8.masks[keep], ref8.values[keep],
                       ref8.viseme[keep], ref8.expression[keep], "holed")
    r, missing = encode_stream(holed, default_clone, PAPER_8_FAPS, ModelOptions(20, 50))
    assert missing == 3 and r.n_frames == ref8.n_frames
    assert r.frames[0] == 10 and r.frames[-1] == 10 + ref8.n_frames - 1
    assert np.array_equal(decode(r.data).stream.frames, r.frames)


# ------------------------------------------------------------------ temporal regularisation
def test_kalman_causality_and_lags(default_clone, ref8):
    """The causal filter's output at t ignores frames after t; the fixed-lag smoother's ignores
    frames after t + L; with no skipped frame and a huge innovation it is eq. 2 weighted."""
    it = Interpreter(default_clone)
    res = decode(encode(ref8, 20, 50).data)
    s = res.stream
    change = s.values.copy()
    change[120:] += 40 * np.where(s.masks[120:], 1, 0)
    s2 = type(s)(s.fps, s.frames, s.masks, change, s.viseme, s.expression)
    for lag, safe in ((0, 120), (3, 117)):
        d = sm.Decoder("kalman", lag=lag)
        _, P1 = sm.decode_params(it, s, d, res.intra)
        _, P2 = sm.decode_params(it, s2, d, res.intra)
        assert np.allclose(P1[:safe], P2[:safe]) and not np.allclose(P1[safe:], P2[safe:])
    _, Pl = sm.decode_params(it, s, sm.Decoder("kalman", lag=len(s.frames)), res.intra)
    _, Pr = sm.decode_params(it, s, sm.Decoder("kalman", lag=None), res.intra)
    assert np.allclose(Pl, Pr, atol=1e-9)
    loose = sm.Decoder("kalman", lag=0, dynamics=sm.Dynamics(0.11, 1e4))
    _, Pk = sm.decode_params(it, s, loose, res.intra)                 # no prior left: eq. 2 weighted
    cols = np.flatnonzero(s.masks[0] & it.realised)                   # by 1 / (step²/12 + 1/12)
    steps = sm.quant_steps(s, res.intra)
    for t in (40, 90, 170):
        w = 1.0 / (steps[t, cols] ** 2 / 12 + 1 / 12)
        A = it.A[cols]
        Pw = np.linalg.solve(A.T @ (A * w[:, None]), A.T @ (w * s.values[t, cols]))
        assert np.allclose(Pk[t], np.clip(Pw, it.lo, it.hi), atol=1e-4)
    assert sm.Decoder("kalman", lag=None).lookahead(s.frames) is None
    assert sm.Decoder("eq2", fill="linear").lookahead(np.array([0, 1, 5, 6])) == 3
    assert sm.Decoder().lookahead(np.array([0, 4])) == 0
    for kw in ({"kind": "x"}, {"fill": "cubic"}, {"lag": -1}):
        with pytest.raises(Exception):
            sm.Decoder(**kw)


def test_temporal_regularisation_gain_on_classic_streams(default_clone, gt8, ref8):
    """Same classic bitstreams: eq. 2 < eq. 2 + causal Kalman < eq. 2 + fixed-lag smoother."""
    it = Interpreter(default_clone)
    for faps in (realised_faps(default_clone), list(PAPER_8_FAPS)):
        st = stream_from_params(default_clone, gt8.P, None, 25.0, faps)
        res = decode(encode(st, 24, 50).data)
        base = fap_psnr(ref8, it.interpret_stream(res.stream)[0])[0]
        causal = fap_psnr(ref8, sm.interpret_decoded(it, res.stream, sm.Decoder("kalman", lag=0), res.intra)[0])[0]
        smooth = fap_psnr(ref8, sm.interpret_decoded(it, res.stream, sm.Decoder("kalman", lag=3), res.intra)[0])[0]
        assert base + 0.5 < causal < smooth, (len(faps), base, causal, smooth)


def test_quant_steps_read_back(ref8):
    """fap_quant recovered from the values (causally: a segment starting at the neutral posture
    reads 1 until a FAP moves)."""
    qp = np.array([f.qp for f in FAPS])
    for q in (1, 7, 31):
        res = decode(encode(ref8, q, 25).data)
        st = sm.quant_steps(res.stream, res.intra)
        assert np.array_equal(st[[10, 30, 60, 130, 199]], np.broadcast_to(qp * q, (5, 68)))
        assert np.all((st == qp) | (st == qp * q))
        early = sm.quant_steps(type(res.stream)(25.0, res.stream.frames[:12], res.stream.masks[:12],
                                                res.stream.values[:12], res.stream.viseme[:12],
                                                res.stream.expression[:12]))
        assert np.array_equal(early, st[:12])                        # the future does not matter


# ------------------------------------------------------------------------------- CLI
def test_cli_model_encode_interpret(tmp_path, capsys, default_clone, gt8, ref8):
    src = tmp_path / "s.fap"
    write_fap(ref8, src)
    out = tmp_path / "m.fba"
    assert main(["fap", "encode", str(src), "-o", str(out), "--model", "default", "--faps", *map(str, BEST8),
                 "--kbps", "0.8", "--max-skip", "6", "--intra-period", "50", "--json"]) == 0
    js = json.loads(capsys.readouterr().out)
    assert js["kbps"] <= 0.8 and js["sent_frames"] < js["frames"] == ref8.n_frames and js["faps"] == BEST8
    assert main(["fap", "decode", str(out), "-o", str(tmp_path / "d.fap")]) == 0     # plain decoder
    assert read_fap(tmp_path / "d.fap").n_frames == js["sent_frames"]
    assert main(["fap", "interpret", str(out), "--clone", "default", "-o", str(tmp_path / "i.fap"),
                 "--fill", "linear", "--json"]) == 0
    ji = json.loads(capsys.readouterr().out)
    assert ji["frames"] == ref8.n_frames and 0 < ji["lookahead_frames"] <= 6
    assert fap_psnr(ref8, read_fap(tmp_path / "i.fap"))[0] > 25
    assert main(["fap", "interpret", str(tmp_path / "d.fap"), "--clone", "default", "-o",
                 str(tmp_path / "k.fap"), "--temporal", "kalman"]) == 0
    assert read_fap(tmp_path / "k.fap").n_frames == ref8.n_frames


@pytest.mark.parametrize("extra, msg", [
    (["--faps", "3", "15"], "does not realise FAP(s) [15]"),
    (["--faps"], "empty"),
    (["--kbps", "0.05"], "cannot be reached"),
    (["--quant", "0"], "--quant"),
])
def test_cli_model_bad_input_exit_2(tmp_path, ref8, extra, msg):
    src = tmp_path / "s.fap"
    write_fap(ref8, src)
    r = subprocess.run([sys.executable, "-m", "tracker", "fap", "encode", str(src), "-o", str(tmp_path / "o.fba"),
                        "--model", "default", *extra], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o.fba").exists()
