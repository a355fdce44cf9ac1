"""The .fba codec: lossless at quant 0, decoder = encoder reconstruction, rate falls with quant,
damage handling, bitstream details and fuzzing."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from tracker.fap import _arith as arith, _planes as planes
from tracker.fap.bitstream import PLANE_START, BitWriter, split_segments
from tracker.fap import codec
from tracker.fap.codec import adaptive_bits, decode, encode, fields_fps, frame_rate_fields, quantise
from tracker.fap.errors import FapError, FapStreamError
from tracker.fap.fapfile import read_fap
from tracker.fap.stream import FapStream

import fba_pinned                       # the pinned decoder vectors and the bit budget (tests/)
from fba_pinned import with_high_level   # the streams' variant with FAP 1/2


def samples(shared_data):
    files = sorted((shared_data / "fap_samples").rglob("*.fap"))
    assert len(files) == 5
    return [read_fap(f) for f in files]




def test_quant0_is_lossless_on_every_sample(shared_data):
    for s in samples(shared_data):
        for stream in (s, with_high_level(s)):
            res = encode(stream, 0, 25)
            d = decode(res.data)
            assert d.warnings == [] and d.stream.same_as(stream)
            assert d.stream.fps == stream.fps


def test_decoder_equals_encoder_reconstruction_and_rate_falls(shared_data):
    for s in samples(shared_data)[1:]:
        s = with_high_level(s)
        bits = []
        for q in (1, 2, 4, 8, 16, 31):
            res = encode(s, q, 10)
            d = decode(res.data)
            assert d.warnings == [] and d.stream.same_as(res.recon)
            bits.append(res.bits)
        assert all(b2 < b1 for b1, b2 in zip(bits, bits[1:])), bits


def test_closed_loop_error_is_half_a_step(shared_data):
    from tracker.fap.tables import QP
    s = samples(shared_data)[1]
    for q in (1, 3, 7):
        res = encode(s, q, 25)
        err = np.abs(res.recon.values - s.values) * s.masks
        assert np.all(err <= (np.array(QP) * q) // 2)


def test_quantiser_rule():
    d = np.array([-7, -6, -5, -2, -1, 0, 1, 2, 3, 5, 6, 7])
    assert quantise(d, 4).tolist() == [-2, -2, -1, 0, 0, 0, 0, 0, 1, 1, 2, 2]
    X = np.random.default_rng(0).integers(-500, 500, (30, 5))          # the compiled closed loop
    step = np.array([1, 2, 4, 7, 40])
    L, R, cut = codec._levels(X, step, np.full(5, 10 ** 9))
    r = np.zeros(5, np.int64)
    for t in range(30):
        assert np.array_equal(L[t], quantise(X[t] - r, step))
        r = r + L[t] * step
        assert np.array_equal(R[t], r)
    assert cut == 30 and codec._levels(X, step, np.full(5, 3))[2] == 1


def test_frame_rate_fields():
    assert frame_rate_fields(25) == (25, 0, 0)
    fr = frame_rate_fields(30000 / 1001)
    assert fr[2] == 1 and abs(fields_fps(*fr) - 30000 / 1001) < 1e-9
    assert fields_fps(*frame_rate_fields(12.5)) == 12.5


def test_skip_frames_and_intra_planes(shared_data):
    s = samples(shared_data)[2]  # beg: two mask changes
    keep = np.ones(s.n_frames, bool)
    keep[[5, 6, 40, 41, 42] + list(range(60, 80))] = False
    g = FapStream(s.fps, s.frames[keep], s.masks[keep], s.values[keep], s.viseme[keep], s.expression[keep])
    res = encode(g, 0, 0)
    assert decode(res.data).stream.same_as(g)
    assert res.intra.sum() == 1 + len(g.mask_changes())
    res = encode(g, 2, 10)
    assert res.intra.sum() > 1 + len(g.mask_changes())


def test_emulation_prevention():
    w = BitWriter()
    w.start_code(PLANE_START)
    w.write_bits("0" * 100 + "1")
    data = w.to_bytes()
    assert data[4:].find(b"\x00\x00\x01") < 0
    segs = split_segments(data)
    assert segs[-1][2].startswith("0" * 100 + "1")


def test_arith_model_counts_like_the_standard():
    m = arith.new_model(5)
    assert arith.cumul(m) == [5, 4, 3, 2, 1, 0]
    arith.encode_block([m, m], [2, 0])
    assert arith.cumul(m) == [7, 5, 4, 2, 1, 0]
    big = arith.new_model(3)
    arith.encode_block([big] * 20000, [1] * 20000)
    assert arith.cumul(big)[0] < arith.MAX_TOTAL


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 3000), data=st.data())
def test_adaptive_bits_is_the_coders_code_length(n, data):
    """The encoder's cost model equals what the arithmetic coder writes (to the flush's bits)."""
    syms = data.draw(st.lists(st.integers(0, n - 1), min_size=1, max_size=300))
    k = codec._split(n)
    m = arith.new_model((n + (1 << k) - 1) >> k)           # one model for the column
    models, flat = [], []
    for s in syms:
        models += [m, 1 << k] if k else [m]
        flat += [s >> k, s & ((1 << k) - 1)] if k else [s]
    bits = len(arith.encode_block(models, flat))
    assert abs(bits - adaptive_bits(np.array(syms), n)[0]) <= 3
    cols = np.stack([np.array(syms), np.array(syms) % 7], 1)          # columns are independent
    both = adaptive_bits(cols, [n, 7])
    assert both[0] == adaptive_bits(cols[:, 0], n)[0] and both[1] == adaptive_bits(cols[:, 1], 7)[0]


def test_range_flags_are_chosen_for_the_fewest_bits(shared_data, monkeypatch):
    """Per segment the encoder sends new ranges only where they pay: never more bits than always
    sending the tightest ranges (the former rule) or always keeping the defaults."""
    rules = {"tight": lambda L, ml, defaults, markers: codec._tight_ranges(L, ml),
             "default": lambda L, ml, defaults, markers: tuple(
                 d if np.all(d >= t) else t for t, d in zip(codec._tight_ranges(L, ml), defaults))}
    for s in samples(shared_data)[:3]:
        for q in (1, 4, 16):
            chosen = encode(s, q, 25).bits
            for name, rule in rules.items():
                with monkeypatch.context() as m:
                    m.setattr(codec, "_choose_ranges", rule)
                    other = encode(s, q, 25)
                assert decode(other.data).stream.same_as(other.recon)
                assert chosen <= other.bits, (s.name, q, name)


def test_damaged_stream_resumes_at_next_i_plane(shared_data):
    s = samples(shared_data)[1]
    res = encode(s, 2, 25)
    data = res.data
    starts = [off for code, off, _ in split_segments(data) if code == PLANE_START]
    assert len(starts) >= 4
    cut = data[:starts[1] + 40] + data[starts[2] - 3:]  # truncate segment 2 in its middle
    cut = cut[:starts[1] + 40] + b"\xff\xff\xff" + cut[starts[1] + 43:]
    d = decode(cut)
    assert d.warnings and any("damaged" in w for w in d.warnings)
    rec = res.recon
    got = {int(f): i for i, f in enumerate(d.stream.frames)}
    assert all(f in got for f in range(25)) and all(f in got for f in range(50, s.n_frames))
    for f in list(range(25)) + list(range(50, s.n_frames)):
        assert np.array_equal(d.stream.values[got[f]], rec.values[f])
    assert len(got) < s.n_frames
    assert not d.estimated[:25].any() and d.estimated[d.stream.frames >= 50].all()
    assert d.unconfirmed[(d.stream.frames > 25) & (d.stream.frames < 50)].all()


def signed(s: FapStream) -> FapStream:
    """s with FAP 3 sent everywhere, carrying a value unique to each frame number."""
    m = s.masks.copy()
    m[:, 2] = True
    v = s.values.copy()
    v[:, 2] = (s.frames * 7919) % 1999 - 999
    return FapStream(s.fps, s.frames, m, v * m, s.viseme, s.expression)


def source_frame(s: FapStream):
    """decoded row → the source frame number whose row it equals (None: no source row)."""
    rows = {(s.masks[i].tobytes(), (s.values[i] * s.masks[i]).tobytes()): int(s.frames[i])
            for i in range(s.n_frames)}
    return lambda d, i: rows.get((d.masks[i].tobytes(), (d.values[i] * d.masks[i]).tobytes()))


def test_issue_12_first_plane_start_code_damaged(shared_data):
    """Issue 12 part 3: with the first plane's start code damaged the old decoder dropped frames
    0-24 and renumbered the rest from 0, silently. Now the segment is decoded all the same."""
    s = samples(shared_data)[1]                       # anger.fap, 108 frames
    data = encode(s, 2, 25).data
    assert data[4:8] == b"\x00\x00\x01\xbb"
    for pos, byte in ((7, 0xFF), (6, 0x02), (5, 0x10), (4, 0x80)):
        bad = bytearray(data)
        bad[pos] = byte
        d = decode(bytes(bad))
        assert d.stream.same_as(decode(data).stream), pos
        assert len(d.warnings) == 1 and "decode cleanly and are kept" in d.warnings[0], d.warnings
        assert "0x-" not in d.warnings[0] and not d.estimated.any() and d.lost_frames == 0


def test_lost_segments_keep_frame_numbers(shared_data):
    """Frames after a lost segment keep their numbers (time codes); the loss is counted."""
    s = signed(samples(shared_data)[1])               # anger.fap
    res = encode(s, 0, 25)
    starts = [off for code, off, _ in split_segments(res.data) if code == PLANE_START]
    whose = source_frame(res.recon)
    first_gone = res.data[:starts[0]] + res.data[starts[1]:]          # a segment and its start code
    header_hit = bytearray(res.data)
    header_hit[starts[0] + 6] ^= 0xFF                                 # the first plane's header
    middle_gone = res.data[:starts[2]] + res.data[starts[3]:]
    for data, missing in ((first_gone, range(25)), (bytes(header_hit), range(25)),
                          (middle_gone, range(50, 75))):
        d = decode(data)
        assert d.warnings
        kept = d.stream.frames.tolist()
        assert kept == [f for f in range(108) if f not in missing]
        assert all(whose(d.stream, i) == f for i, f in enumerate(kept))
        assert d.lost_frames == len(missing)
        assert any(str(len(missing)) in w for w in d.warnings)
    cut = decode(res.data[:starts[3]])                                # cut at a segment boundary
    assert cut.stream.frames[-1] == 74 and any("sequence end" in w for w in cut.warnings)


def test_warnings_are_clean(shared_data):
    """No internal message ('string index out of range') or negative start code in warnings."""
    s = samples(shared_data)[4]
    data = encode(with_high_level(s), 1, 8).data
    msgs = []
    for cut in range(10, len(data), 7):
        try:
            msgs += decode(data[:cut]).warnings
        except FapStreamError as e:
            msgs.append(str(e))
    assert any("cut by the end" in m for m in msgs) and any("unexpected end" in m for m in msgs)
    assert not any("index" in m or "0x-" in m for m in msgs)


_DAMAGE = st.lists(st.tuples(st.sampled_from(["code", "zero", "flip", "trunc", "segment"]),
                             st.integers(0, 10 ** 6), st.integers(1, 255)), min_size=1, max_size=3)


def _damage(data: bytes, ops, segments_too: bool) -> bytes:
    b = bytearray(data)
    for op, i, x in ops:
        starts = [off for code, off, _ in split_segments(bytes(b)) if code == PLANE_START]
        if op == "segment" and not segments_too:
            op = "code"
        if op == "code" and starts:
            j = starts[i % len(starts)] + x % 4
            b[j] ^= x
        elif op == "segment" and len(starts) > 1:
            k = i % (len(starts) - 1)
            del b[starts[k]:starts[k + 1]]
        elif op == "zero":
            j = i % len(b)
            b[j:j + 3 + x % 8] = bytes(min(3 + x % 8, len(b) - j))
        elif op == "flip":
            b[i % len(b)] ^= 1 << (x % 8)
        elif op == "trunc":
            del b[max(8, i % len(b)):]
    return bytes(b)


@settings(max_examples=120, deadline=None)
@given(which=st.sampled_from(["anger", "beg"]), intra=st.sampled_from([25, 10]), ops=_DAMAGE)
def test_fuzz_damage_never_renumbers_silently(shared_data, which, intra, ops):
    """Damage never yields a frame at a wrong number unless it is flagged (`estimated`: placed
    from time codes that leave the number open; `unconfirmed`: decoded before detected damage in
    its segment); lost frames always leave a warning. Whole segments lost are seen by the time
    codes only when segments span a second or more (anger at intra period 25)."""
    s = signed(read_fap(shared_data / "fap_samples" / "xface" / f"{which}.fap"))
    res = encode(s, 0, intra)
    bad = _damage(res.data, ops, segments_too=(which, intra) == ("anger", 25))
    try:
        d = decode(bad)
    except FapError:
        return
    whose = source_frame(res.recon)
    flagged = d.estimated | d.unconfirmed
    for i, g in enumerate(d.stream.frames):
        f = whose(d.stream, i)
        assert f is None or f == g or flagged[i], (i, int(g), f)
    if not set(s.frames.tolist()) <= set(d.stream.frames.tolist()):
        assert d.warnings


@settings(max_examples=60, deadline=None)
@given(ops=st.lists(st.tuples(st.sampled_from(["code", "segment", "trunc"]),
                              st.integers(0, 10 ** 6), st.integers(1, 255)), min_size=1, max_size=3))
def test_fuzz_lost_segments_whole_seconds(shared_data, ops):
    """With I planes on whole seconds (intra period = fps, no mask change) lost and damaged
    segments never move a frame, flagged or not."""
    s = signed(samples(shared_data)[1])
    res = encode(s, 0, 25)
    try:
        d = decode(_damage(res.data, ops, True))
    except FapError:
        return
    whose = source_frame(res.recon)
    assert all(whose(d.stream, i) == g for i, g in enumerate(d.stream.frames) if not d.unconfirmed[i])


def test_not_a_stream():
    with pytest.raises(FapStreamError):
        decode(b"hello world")
    with pytest.raises(FapStreamError):
        decode(b"\x00\x00\x01\xba\x00\x00\x01\xb1")


def test_encoder_clamps_what_the_stream_cannot_carry(shared_data):
    """Out-of-range values are coded as the nearest value the bitstream carries, and counted."""
    from tracker.fap.codec import value_limits
    s = with_high_level(samples(shared_data)[1])
    v, vis, exp = s.values.copy(), s.viseme.copy(), s.expression.copy()
    v[0, 2] = 4 * 1860 * 2                                  # FAP 3, QP 4: beyond 31·60·QP
    v[3, 47] = -10 ** 7                                      # FAP 48, QP 128
    vis[1, 0], exp[2, 1], exp[4, 3] = 20, -5, 64             # viseme_select1, intensities
    wild = FapStream(s.fps, s.frames, s.masks, v, vis, exp)
    for q in (0, 1, 7):
        res = encode(wild, q, 25)
        assert res.clamped == {"FAP 3 (open_jaw)": 1, "FAP 48 (head_pitch)": 1, "viseme_select1": 1,
                               "expression_intensity1": 1, "expression_intensity2": 1}
        lim = value_limits(q)
        tame = FapStream(s.fps, s.frames, s.masks, np.clip(v, -lim, lim), np.clip(vis, 0, [14, 14, 63, 1]),
                         np.clip(exp, 0, [6, 63, 6, 63, 1, 1]))
        same = encode(tame, q, 25)
        assert same.clamped == {} and same.data == res.data
        d = decode(res.data)
        assert d.warnings == [] and d.stream.same_as(res.recon)
        assert res.recon.viseme[1, 0] == 14 and res.recon.expression[2, 1] == 0
        step = 4 * q or 1
        assert abs(res.recon.values[0, 2] - 4 * 1860) <= step // 2 + step * (q > 0)
    assert encode(s, 3, 25).clamped == {}
    with pytest.raises(FapError):
        encode(s, 32)


def test_skip_frames_are_bounded(shared_data):
    """A frame number 2^31 − 1 is refused at once (its skip_frames would take 573 Mbit), gaps of
    up to millions of frames cost their nibbles only."""
    s = samples(shared_data)[4]
    one = FapStream(s.fps, [2 ** 31 - 1], s.masks[:1], s.values[:1], s.viseme[:1], s.expression[:1])
    with pytest.raises(FapStreamError, match="skip"):
        encode(one, 1)
    far = FapStream(s.fps, [3, 1_000_000, 5_000_000], s.masks[:3], s.values[:3], s.viseme[:3],
                    s.expression[:3])
    res = encode(far, 1, 25)
    assert 4 * (5_000_000 // 15) < res.bits < 4 * (5_000_000 // 15) + 4000
    d = decode(res.data)
    assert d.warnings == [] and d.stream.frames.tolist() == [3, 1_000_000, 5_000_000]


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_fuzz_mutated_bitstream(shared_data, data):
    s = samples(shared_data)[4]
    sub = FapStream(s.fps, s.frames[:30], s.masks[:30], s.values[:30], s.viseme[:30], s.expression[:30])
    b = bytearray(encode(with_high_level(sub), data.draw(st.sampled_from([0, 1, 5])), 8).data)
    for _ in range(data.draw(st.integers(1, 6))):
        i = data.draw(st.integers(0, len(b) - 1))
        op = data.draw(st.sampled_from(["flip", "zero", "cut", "insert"]))
        if op == "flip":
            b[i] ^= 1 << data.draw(st.integers(0, 7))
        elif op == "zero":
            b[i:i + 3] = b"\x00\x00\x00"
        elif op == "cut":
            del b[i:i + data.draw(st.integers(1, 20))]
        else:
            b[i:i] = bytes(data.draw(st.lists(st.integers(0, 255), max_size=8)))
    try:
        decode(bytes(b))
    except FapError:
        pass


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=300))
def test_fuzz_random_bytes(raw):
    for blob in (raw, b"\x00\x00\x01\xba\x00\x00\x01\xbb" + raw):
        try:
            decode(blob)
        except FapError:
            pass


# ------------------------------------------------------------ the pinned decoder
def test_decoder_vectors_are_pinned():
    """decode(bytes) of every stored stream (tests/data/fba: streams of the first coder and
    damaged variants of them, tests/fba_pinned.py) returns exactly the stored frames, masks,
    values, flags and warnings."""
    import json
    index = json.loads((fba_pinned.VECTOR_DIR / "index.json").read_text())
    assert len(index) == 19
    for name, info in index.items():
        d = decode((fba_pinned.VECTOR_DIR / f"{name}.fba").read_bytes())
        want = np.load(fba_pinned.VECTOR_DIR / f"{name}.npz")
        got = fba_pinned.expected(d)
        assert sorted(got) == sorted(want.files), name
        for k in want.files:
            assert np.array_equal(got[k], want[k]), (name, k)
        assert d.warnings == info["warnings"], name


def _i_header(w, q, groups, fps=25, seconds=0, skip=0, ranges=((), (), (), ()), marker=1):
    """The fields of an I plane header (ISO/IEC 14496-2 fba_object_plane_header and
    fap_object_plane's I part), written one by one: groups {group: FAP numbers sent}."""
    from tracker.fap.tables import GROUPS
    w.write(0b101, 3)                                  # is_intra, fba_paramset_mask 01
    if fps:
        w.write(1, 1)
        w.write(fps, 8)
        w.write(0, 4)                                  # seconds (sixteenths)
        w.write(0, 1)                                  # frequency_offset
    else:
        w.write(0, 1)                                  # is_frame_rate 0
    w.write(1, 1)                                      # is_time_code
    w.write(seconds // 3600, 5)
    w.write(seconds // 60 % 60, 6)
    w.write(marker, 1)
    w.write(seconds % 60, 6)
    _skip(w, skip)
    w.write(q, 5)
    for g in range(1, 11):
        w.write(1, 1)                                  # marker
        sent = groups.get(g, ())
        if not sent:
            w.write(0b00, 2)
        else:
            w.write(0b01, 2)
            for f in GROUPS[g]:
                w.write(int(f in sent), 1)
    w.write(0, 1)                                      # suggested_gender
    w.write(0, 1)                                      # coding_type: predictive
    for codes in ranges:                               # is_i_new_max .. is_p_new_min
        w.write(int(bool(codes)), 1)
        for c in codes:
            w.write(c, 5)


def _skip(w, n):
    if not n:
        w.write(0, 1)
        return
    w.write(1, 1)
    while n >= 15:
        w.write(15, 4)
        n -= 15
    w.write(n, 4)


def _p_header(w, skip=0):
    w.write(0b001, 3)                                  # is_intra 0, fba_paramset_mask 01
    _skip(w, skip)


def test_hand_made_stream_one_fap():
    """A stream written field by field from the syntax: FAP 3 only, fap_quant 2, a new I max
    range (code 2: 2·60/2 = 60 levels), P planes skipping frames. Values derived by hand:
    qstep = QP 4 × 2 = 8; I level 10 → 80; P levels −3, +7 → 56, 112."""
    from tracker.fap.bitstream import OBJECT_START, SEQUENCE_END
    w = BitWriter()
    w.start_code(OBJECT_START)
    w.start_code(PLANE_START)
    _i_header(w, 2, {2: (3,)}, ranges=((2,), (), (), ()))
    # I alphabet: max 60 levels (new), min 18·60/2 = 540 (default ±1080/60 = 18): 601 symbols,
    # symbol = level + 540; a static uniform model.
    w.write_bits(arith.encode_block([601], [10 + 540]))
    p_model = arith.new_model(2 * 180 + 1)             # P: ±6·60/2 = 180 levels (default ±360)
    _p_header(w, skip=2)
    w.write_bits(arith.encode_block([p_model], [-3 + 180]))
    _p_header(w)
    w.write_bits(arith.encode_block([p_model], [7 + 180]))
    w.start_code(SEQUENCE_END)
    d = decode(w.to_bytes())
    assert d.warnings == [] and d.stream.fps == 25
    assert d.stream.frames.tolist() == [0, 3, 4]
    assert np.flatnonzero(d.stream.masks.any(0)).tolist() == [2] and d.stream.masks[:, 2].all()
    assert d.stream.values[:, 2].tolist() == [80, 56, 112]
    assert d.intra.tolist() == [True, False, False] and d.lost_frames == 0
    # The same stream from the encoder: its own ranges, the same values.
    s = FapStream(25, [0, 3, 4], d.stream.masks, d.stream.values, d.stream.viseme, d.stream.expression)
    again = decode(encode(s, 2, 0).data)
    assert again.warnings == [] and again.stream.same_as(d.stream)


def test_hand_made_stream_visemes_two_segments():
    """FAP 1 only at fap_quant 0 (raw fields), a P plane of differences, then a second segment
    whose I plane omits the frame rate and skips 48 frames in four nibbles (15 15 15 3)."""
    from tracker.fap.bitstream import OBJECT_START, SEQUENCE_END
    w = BitWriter()
    w.start_code(OBJECT_START)
    w.start_code(PLANE_START)
    _i_header(w, 0, {1: (1,)})
    # viseme_select1, viseme_select2, viseme_blend, viseme_def: I symbols = values (0..14, 0..14,
    # 0..63, 0..1); P symbols = difference + (14, 14, 64, 1) of alphabets 29, 29, 129, 3.
    w.write_bits(arith.encode_block([15, 15, 64, 2], [3, 7, 40, 1]))
    _p_header(w)
    w.write_bits(arith.encode_block([arith.new_model(n) for n in (29, 29, 129, 3)],
                                    [2 + 14, -7 + 14, 10 + 64, -1 + 1]))
    w.start_code(PLANE_START)
    _i_header(w, 0, {1: (1,)}, fps=0, seconds=2, skip=48)
    w.write_bits(arith.encode_block([15, 15, 64, 2], [14, 0, 63, 0]))
    w.start_code(SEQUENCE_END)
    d = decode(w.to_bytes())
    assert d.warnings == [] and d.stream.fps == 25
    assert d.stream.frames.tolist() == [0, 1, 50]
    assert d.stream.masks[:, 0].all() and d.stream.masks[:, 1:].sum() == 0
    assert d.stream.viseme.tolist() == [[3, 7, 40, 1], [5, 0, 50, 0], [14, 0, 63, 0]]
    assert d.intra.tolist() == [True, False, True]


def test_hand_made_stream_missing_time_code_marker_is_damage():
    """A first I plane whose time code lacks its marker bit is damage: its segment is lost and
    said so; the next segment (1 s later, skip_frames 24) decodes, numbered from its time code."""
    from tracker.fap.bitstream import OBJECT_START, SEQUENCE_END
    w = BitWriter()
    w.start_code(OBJECT_START)
    w.start_code(PLANE_START)
    _i_header(w, 0, {1: (1,)}, marker=0)
    w.write_bits(arith.encode_block([15, 15, 64, 2], [4, 0, 0, 0]))
    w.start_code(PLANE_START)
    _i_header(w, 0, {1: (1,)}, seconds=1, skip=24)
    w.write_bits(arith.encode_block([15, 15, 64, 2], [1, 2, 3, 1]))
    w.start_code(SEQUENCE_END)
    d = decode(w.to_bytes())
    assert d.stream.viseme.tolist() == [[1, 2, 3, 1]]
    assert any("missing marker bit in the time code" in m for m in d.warnings), d.warnings
    # numbered from its time code (1 s at 25 fps), flagged as an estimate after the loss
    assert d.stream.frames.tolist() == [25] and d.estimated.all() and d.lost_frames == 25


def test_range_choice_does_not_hang_on_summation_order():
    """The range choice is the same whatever the order of the FAP columns (which changes the
    order of the floating-point sums of the costs): ties are ties (codec.TIE_BITS)."""
    rng = np.random.default_rng(3)
    cols = np.arange(2, 40)
    plan = codec._plan(np.isin(np.arange(68), cols), 4)
    for trial in range(30):
        L = rng.integers(-3, 4, (rng.integers(2, 40), len(cols))) * rng.integers(0, 3, len(cols))
        base = np.stack(codec._choose_ranges(L, plan.ml, plan.defaults, 2))
        perm = rng.permutation(len(cols))
        other = np.stack(codec._choose_ranges(L[:, perm], plan.ml[perm], plan.defaults[:, perm], 2))
        assert np.array_equal(base[:, perm], other), trial


# -------------------------------------------------------------- encoder: budget
#: How many more bits than the first coder the encoder may spend on a budget stream (measured
#: 2026-12-18: 0 on all 163, the bytes are unchanged; the range choice compares lgamma code
#: lengths with a tie tolerance instead of copying numpy's and scipy's last bits).
BUDGET_TOLERANCE = 0.002


def _budget(names=None):
    import json
    budget = json.loads(fba_pinned.BUDGET.read_text())
    streams = {}
    worst = 0.0
    for name, make, q, ip, gender in fba_pinned.cases():
        if names is not None and name not in names:
            continue
        key = name.split(" q")[0]
        if key not in streams:
            streams[key] = make()
        res = encode(streams[key], q, ip, gender)
        d = decode(res.data)
        assert d.warnings == [] and d.stream.same_as(res.recon), name
        if q == 0:
            assert res.recon.same_as(streams[key]), name
        worst = max(worst, res.bits / budget[name] - 1)
        assert res.bits <= budget[name] * (1 + BUDGET_TOLERANCE), (name, res.bits, budget[name])
    return worst


FAST_BUDGET = ["xface/anger.fap q1 i25", "xface/beg.fap+fap12 q3 i10", "xface/joy.fap q20 i0",
               "greta/AU_Interpolation_1270.fap+fap12 q31 i25", "gaps q2 i25",
               "mask_changes q2 i12", "mask_changes 29.97 q20 i30", "big_values q0 i25",
               "big_values q1 i0"]


def test_encoder_round_trip_and_bit_budget_subset():
    """A subset of the budget streams: decoded = the encoder's reconstruction (= the input at
    fap_quant 0), and no more bits than the first coder spent (+ BUDGET_TOLERANCE)."""
    _budget(set(FAST_BUDGET))


def test_encoder_round_trip_and_bit_budget():
    """All 163 budget streams (samples with and without FAP 1/2, fap_quant 0..31, intra periods
    0/10/25, gaps, mask changes, 29.97 fps, split alphabets, the bench stream)."""
    _budget()


@settings(max_examples=12, deadline=None)
@given(n=st.integers(1, 3000), data=st.data())
def test_compiled_coder_equals_the_reference(n, data):
    """planes.encode_plane/decode_plane (numba: Fenwick models, split low bits, emulation
    prevention) write the reference coder's bits and read its symbols back, over planes long
    enough to halve the models (total 16383)."""
    k = codec._split(n)
    m = (n + (1 << k) - 1) >> k
    n_planes = data.draw(st.integers(1, 40))
    hot = data.draw(st.integers(0, n - 1))
    rng = np.random.default_rng(data.draw(st.integers(0, 2 ** 32 - 1)))
    reps = 17000 // n_planes if m < 60 else 1                 # small alphabets: reach the halving
    syms = np.where(rng.random((n_planes * reps, 2)) < 0.7, hot, rng.integers(0, n, (n_planes * reps, 2)))
    ref = [arith.new_model(m), arith.new_model(m)]
    w = BitWriter()
    for row in syms:
        fm, fs = [], []
        for j, s in enumerate(row.tolist()):
            fm += [ref[j], 1 << k] if k else [ref[j]]
            fs += [s >> k, s & ((1 << k) - 1)] if k else [s]
        w.write_bits(arith.encode_block(fm, fs))
    models = planes.Models(np.array([m, m]))
    planes.reset(*models.arrays())
    buf, st_ = np.zeros(w.n_bits + 64, np.uint8), np.zeros(2, np.int64)
    sizes, low, blocks = np.array([n, n]), np.array([k, k]), np.array([2])
    for row in syms:
        planes.encode_plane(buf, st_, row, sizes, low, True, blocks, *models.arrays())
    assert np.array_equal(buf[:st_[0]], w.bits())
    from tracker.fap.bitstream import unprotect
    bits, damaged = unprotect(buf[:st_[0]], 0)
    planes.reset(*models.arrays())
    out, pos = np.zeros(2, np.int64), 0
    for row in syms:
        status, pos = planes.decode_plane(bits, pos, out, sizes, low, True, blocks, *models.arrays())
        assert status == planes.DECODED and out.tolist() == row.tolist()
    assert pos == len(bits)
