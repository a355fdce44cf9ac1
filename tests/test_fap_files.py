"""FAP tables against the reference csv; .fap reader/writer on the real samples and every variant."""
import csv

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from tracker.fap.errors import FapError, FapFileError
from tracker.fap.fapfile import format_fap, parse_fap, read_fap, write_fap
from tracker.fap.tables import FAPS, FEATURE_POINTS, GROUPS, fap


def test_table_matches_reference_csv(shared_data):
    path = shared_data.parent / "reference" / "fap_table.csv"
    rows = list(csv.DictReader(open(path)))
    assert len(rows) == 68 == len(FAPS)
    for r, f in zip(rows, FAPS):
        assert int(r["fap"]) == f.number and r["name"] == f.name and int(r["fap_group"]) == f.group
        assert (r["fapu"] or None) == f.fapu and int(r["qp"]) == f.qp
        assert (r["positive_direction"] or None) == f.direction
        assert (r["feature_point"] or None) == f.feature_point
        if f.number > 2:
            assert {"B": True, "U": False}[r["uni_bi"]] == f.bidirectional
            assert r["i_range_default_value_over_qp"] == f"+-{f.i_range}"
            assert r["p_range_default_value_over_qp"] == f"+-{f.p_range}"
    assert [len(GROUPS[g]) for g in range(1, 11)] == [2, 16, 12, 8, 4, 5, 3, 10, 4, 4]
    sizes = [sum(1 for k in FEATURE_POINTS if k.split(".")[0] == str(g)) for g in range(2, 12)]
    assert sizes == [14, 14, 6, 4, 4, 1, 10, 15, 10, 6]


def test_name_lookup_with_aliases():
    assert fap("open_jaw").number == 3
    assert fap("stretch_l_corner").number == 6 and fap("lower_b_lip_lm").number == 10
    assert fap("thrust_r_eyebal").number == 28 and fap("stretch_l_cornerlip").number == 6
    assert fap("STRETCH_L_CORNERLIP_O").number == 53
    assert fap("53").number == 53
    with pytest.raises(FapError):
        fap("no_such_fap")
    with pytest.raises(FapError):
        fap(69)


def sample_files(shared_data):
    files = sorted((shared_data / "fap_samples").rglob("*.fap"))
    assert len(files) == 5, files
    return files


def test_every_sample_round_trips(shared_data, tmp_path):
    for f in sample_files(shared_data):
        s = read_fap(f)
        assert s.n_frames >= 1 and s.fps == 25
        out = write_fap(s, tmp_path / f.name)
        t = read_fap(out)
        assert t.same_as(s) and np.array_equal(t.values, s.values), f
        assert read_fap(write_fap(t, tmp_path / "again.fap")).same_as(s)


def test_sample_contents(shared_data):
    g = read_fap(shared_data / "fap_samples" / "greta" / "AU_Interpolation_1270.fap")
    assert g.active == [19, 20, 21, 22] and g.values[0, 18:22].tolist() == [626, 626, 133, 133]
    assert g.name == "AU Interpolation_1270.fap"
    b = read_fap(shared_data / "fap_samples" / "xface" / "beg.fap")
    assert b.n_frames == 107 and b.frames[-1] == 106 and b.name.startswith("C:\\Users")
    assert b.mask_changes() == [29, 35]


MASK = ["0"] * 68


def mask(*faps, n=68):
    m = ["0"] * n
    for k in faps:
        m[k - 1] = "1"
    return " ".join(m)


def test_variants():
    base = parse_fap(f"2.1 x 25 2\n{mask(1, 2, 3)}\n0 1 2 30 1 3 40 0 0 1 0 -12\n{mask(1, 2, 3)}\n1 1 2 30 1 3 40 0 0 1 0 -13\n")
    assert base.viseme[0].tolist() == [1, 2, 30, 1] and base.expression[1].tolist() == [3, 40, 0, 0, 1, 0]
    assert base.values[:, 2].tolist() == [-12, -13]
    crlf = parse_fap("# comment\r\n2.0 my face name 25 2  \r\n" + mask(3).replace(" ", "\t") +
                     "\r\n0\t5 \r\n\r\n" + mask(3) + "\r\n1 6\r\n")
    assert crlf.version == "2.0" and crlf.name == "my face name" and crlf.values[:, 2].tolist() == [5, 6]
    greta = parse_fap("2.1 g 25 1\n" + mask(1, 2, 19, n=69) + "\n0 7 3 99\n")
    assert greta.viseme[0].tolist() == [7, 0, 63, 0] and greta.expression[0, 0] == 3
    assert greta.values[0, 18] == 99
    one_based = parse_fap(f"2.1 x 25 2\n{mask(3)}\n1 5\n{mask(3)}\n2 6\n")
    assert one_based.frames.tolist() == [0, 1]
    change = parse_fap(f"2.1 x 25 3\n{mask(3)}\n0 5\n{mask(3, 4)}\n1 6 7\n{mask(4)}\n2 8\n")
    assert change.mask_changes() == [1, 2] and change.values[2, 3] == 8
    headerless = parse_fap(f"{mask(3)}\n0 5\n")
    assert headerless.fps == 25 and headerless.values[0, 2] == 5
    assert parse_fap(f"2.1\n{mask(3)}\n0 5\n").version == "2.1"
    assert parse_fap(f"30\n{mask(3)}\n0 5\n").fps == 30
    t = parse_fap(format_fap(greta))
    assert t.same_as(greta)


@pytest.mark.parametrize("text,line", [
    ("2.1 x 25 1\n" + mask(3) + "\n0 5 6\n", 3),                 # too many values
    ("2.1 x 25 1\n" + mask(3) + "\n0 five\n", 3),                # not an integer
    ("2.1 x 25 1\n0 1 0\n0 5\n", 2),                             # short mask
    ("3.7 x 25 1\n" + mask(3) + "\n0 5\n", 1),                   # unknown version
    ("2.1 x 25 1\n" + mask(3) + "\n", 2),                        # mask without values
    ("2.1 x 25 2\n" + mask(3) + "\n1 5\n" + mask(3) + "\n0 5\n", 5),  # decreasing frames
    ("2.1 x 25 1\n" + mask(3) + "\n4 5\n", 3),                   # frame beyond nframes
])
def test_errors_name_the_line(text, line):
    with pytest.raises(FapFileError, match=f":{line}:"):
        parse_fap(text, "f.fap")


def test_missing_file(tmp_path):
    with pytest.raises(FapFileError):
        read_fap(tmp_path / "none.fap")


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet=st.sampled_from("0123456789 -.\n\r\t#x"), max_size=600))
def test_fuzz_random_text(text):
    try:
        parse_fap(text)
    except FapError:
        pass


@settings(max_examples=150, deadline=None)
@given(st.data())
def test_fuzz_mutated_sample(shared_data, data):
    text = (shared_data / "fap_samples" / "xface" / "joy.fap").read_text()[:3000]
    for _ in range(data.draw(st.integers(1, 5))):
        i = data.draw(st.integers(0, len(text) - 1))
        text = text[:i] + data.draw(st.sampled_from(["", "1", "0", " ", "\n", "-", "9999999999999", "a"])) + text[i + 1:]
    try:
        parse_fap(text)
    except FapError:
        pass


# ------------------------------------------------------------ values beyond the standard's ranges
DATA = __import__("pathlib").Path(__file__).parent / "data" / "fap"


def test_samples_hold_no_value_out_of_range(shared_data):
    from tracker.fap.stream import out_of_range
    for f in sample_files(shared_data):
        assert out_of_range(read_fap(f)) == {}, f


def test_out_of_range_fields_are_read_as_they_are():
    """Issue 12 part 4: FAP 1/2 fields and low-level FAPs outside the standard's ranges are read
    as written, counted per field in one warning."""
    from tracker.fap.stream import out_of_range, range_warnings
    s = read_fap(DATA / "out_of_range_fields.fap")
    assert s.n_frames == 6
    assert s.viseme[:, 0].tolist() == [1, 15, 14, 3, 3, 0] and s.viseme[3].tolist() == [3, 3, 100, 2]
    assert s.expression[2].tolist() == [7, -1, 0, 0, 0, 1] and s.expression[4, 1] == -63
    assert s.values[2, 2] == 8000 and s.values[3, 50] == -5000
    assert out_of_range(s) == {
        "viseme_select1": (1, "0..14"), "viseme_select2": (1, "0..14"), "viseme_blend": (3, "0..63"),
        "viseme_def": (1, "0..1"), "expression_select1": (1, "0..6"),
        "expression_intensity1": (2, "0..63"), "expression_intensity2": (1, "0..63"),
        "init_face": (1, "0..1"), "FAP 3 (open_jaw)": (1, "±7440"),
        "FAP 51 (lower_t_midlip_o)": (1, "±3720")}
    (w,) = range_warnings(s)
    assert w.startswith("13 values outside") and "expression_intensity1 2 (range 0..63)" in w
    t = parse_fap(format_fap(s))
    assert t.same_as(s)                                        # written back as they are
    n = read_fap(DATA / "negative_intensity.fap")
    assert n.n_frames == 40 and set(n.expression[:, 1].tolist()) == {-1}
    assert set(out_of_range(n)) == {"expression_intensity1", "expression_intensity2"}
    assert out_of_range(n)["expression_intensity1"] == (40, "0..63")


def test_a_value_that_is_no_number_is_still_refused():
    with pytest.raises(FapFileError, match=r"not_a_number.fap:5: '2O' is not an integer"):
        read_fap(DATA / "not_a_number.fap")
    with pytest.raises(FapFileError, match=":3:.*out of range"):
        parse_fap("2.1 x 25 1\n" + mask(3) + "\n0 99999999999\n", "f.fap")


def test_cli_tolerant_reading(tmp_path, capsys):
    """info/interpret use the values as they are (one warning); encode clamps and counts them."""
    import json
    from tracker.cli import main
    src = DATA / "out_of_range_fields.fap"
    assert main(["fap", "info", str(src)]) == 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "13 values outside the standard's ranges" in err
    fba = tmp_path / "o.fba"
    assert main(["fap", "encode", str(src), "-o", str(fba), "--quant", "2", "--json"]) == 0
    out = capsys.readouterr()
    info = json.loads(out.out)
    assert info["clamped"] == 13 and info["clamped_per_field"]["viseme_blend"] == 3
    assert "13 values clamped" in out.err
    dec = tmp_path / "d.fap"
    assert main(["fap", "decode", str(fba), "-o", str(dec)]) == 0
    d = read_fap(dec)
    assert d.viseme[:, 0].tolist() == [1, 14, 14, 3, 3, 0] and d.expression[2, 1] == 0
    assert d.values[2, 2] == 4 * 2 * ((1860 + 1) // 2)       # the largest FAP 3 level at quant 2
    out = tmp_path / "i.fap"
    assert main(["fap", "interpret", str(DATA / "negative_intensity.fap"), "--clone", "default",
                 "-o", str(out)]) == 0
    assert capsys.readouterr().err.count("\n") == 1
    assert set(read_fap(out).expression[:, 1].tolist()) == {-1}     # passed through as they are
