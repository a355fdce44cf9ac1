"""The two procedural speakers: geometry, feature points, FAPU, determinism, differences."""
import numpy as np
import pytest

from tracker.clones.speakers import SPEAKERS, generate_clone, get_clone
from render.errors import FapcloneError

REQUIRED_FP = (
    [f"2.{i}" for i in range(1, 11)] + ["3.1", "3.3", "3.5", "3.6", "9.15"] +
    [f"5.{i}" for i in range(1, 5)] + [f"8.{i}" for i in range(1, 11)] + ["9.1", "9.2", "9.3"])

# Adult ranges (mm) for the FAPU distances: interpupillary distance 54-74 mm (ES), iris diameter
# 10-13 mm (IRISD), eye-nose 40-60 mm, mouth-nose 15-30 mm, mouth width 40-60 mm (anthropometric
# tables, e.g. Farkas 1994; documented in the README).
FAPU_RANGES = {"ES": (54, 74), "IRISD": (10, 13), "ENS": (40, 60), "MNS": (15, 30), "MW": (40, 60)}


@pytest.mark.parametrize("name", ["default", "other"])
def test_speaker_geometry(name):
    c = get_clone(name)
    assert c.n_vertices >= 1500 and c.mobile.sum() >= 200
    assert c.textures.shape[0] == 3 and min(c.textures.shape[1:3]) >= 512
    assert c.texture_names == ("a", "afa", "upu")
    for fp in REQUIRED_FP:
        assert fp in c.fp_labels, fp
    fapu = {k: v * 1024 for k, v in c.fapu().items()}
    for k, (lo, hi) in FAPU_RANGES.items():
        assert lo <= fapu[k] <= hi, (k, fapu[k])
    skin = c.faces[np.all(c.part[c.faces] == 0, axis=1)]
    # a closed skin whose only boundary is the mouth slit (lip edges at the lip line)
    e = np.sort(np.concatenate([skin[:, [0, 1]], skin[:, [1, 2]], skin[:, [2, 0]]]), axis=1)
    edges, count = np.unique(e, axis=0, return_counts=True)
    assert count.max() == 2
    boundary = np.unique(edges[count == 1])
    F0, _ = c.fp_basis()
    lip_y = F0[c.fp_index("2.2"), 1]
    assert len(boundary) > 10
    assert np.all(np.abs(c.R0[boundary, 1] - lip_y) < 1.5)
    assert np.all(np.abs(c.R0[boundary, 0]) <= abs(F0[c.fp_index("2.4"), 0]) + 0.5)
    # left is +x: the left mouth corner 8.3 has x > 0, the left pupil too
    F0, _ = c.fp_basis()
    assert F0[c.fp_index("8.3"), 0] > 0 and F0[c.fp_index("3.5"), 0] > 0
    assert F0[c.fp_index("9.3"), 2] > F0[c.fp_index("9.15"), 2]        # nose tip forward


def test_speakers_differ_in_morphology_and_placement():
    a, b = get_clone("default"), get_clone("other")
    fa, fb = a.fapu(), b.fapu()
    assert abs(fa["MW"] - fb["MW"]) * 1024 > 2 and abs(fa["ES"] - fb["ES"]) * 1024 > 1
    # idiosyncrasy: the upper lip of `other` is placed further ahead of its lower lip
    def lip_offset(c):
        F0, _ = c.fp_basis()
        return F0[c.fp_index("8.1"), 2] - F0[c.fp_index("8.2"), 2]
    assert lip_offset(b) > lip_offset(a) + 1.0


def test_generation_is_deterministic():
    c1, c2 = generate_clone("default"), get_clone("default")
    np.testing.assert_array_equal(c1.textures, c2.textures)
    np.testing.assert_allclose(c1.M, c2.M)


def test_bilabial_visemes_close_the_lips():
    from tracker.clones.speakers import make_capture
    from tracker.clones.build import register
    c = get_clone("default")
    cap = make_capture("default")
    Y = register(cap["points"], cap["static"])
    labels = list(cap["labels"])
    up, lo = c.fp_vertices[c.fp_index("2.2"), 0], c.fp_vertices[c.fp_index("2.3"), 0]
    for lab in ("apa", "ipi", "upu"):
        captured = Y[labels.index(lab)]
        assert abs(captured[up, 1] - captured[lo, 1]) < 0.6, lab       # real closures in the capture
        fp = c.feature_points(np.array(c.visemes[lab]))
        gap = fp[c.fp_index("2.2"), 1] - fp[c.fp_index("2.3"), 1]
        assert abs(gap) < 1.5, (lab, gap)                              # and nearly so in the model
    fp = c.feature_points(np.array(c.visemes["a"]))
    assert fp[c.fp_index("2.2"), 1] - fp[c.fp_index("2.3"), 1] > 8.0


def test_unknown_speaker_is_a_clear_error():
    with pytest.raises(FapcloneError, match="unknown speaker"):
        get_clone("nobody")
    assert set(SPEAKERS) == {"default", "other"}


def test_feature_point_labels_are_mpeg4_and_candide_compatible(shared_data):
    """Every clone FP is a standard MPEG-4 feature point; the CANDIDE-3 mapping (Ahlberg 2001,
    Appendix B) names the same points for the speech FAPs' groups."""
    import csv
    from tracker.fap.tables import FEATURE_POINTS
    c = get_clone("default")
    assert set(c.fp_labels) <= set(FEATURE_POINTS)
    with open(shared_data / "candide3" / "candide3_mpeg4_ffp_vertices.csv") as f:
        candide = {row["ffp"] for row in csv.DictReader(f)}
    speech = {fp for fp in candide if fp.split(".")[0] in ("2", "8", "9")}
    missing = speech - set(c.fp_labels)
    assert not missing, missing
