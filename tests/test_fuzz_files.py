"""Fuzzing of the project's .npz readers: clone files, track files, capture files, ground truths
and experiment inputs. Whatever the bytes or the arrays inside, a reader returns a valid result or
raises a FapcloneError (one line at the CLI, exit 2), never anything else."""
import io
import json
import zipfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from render import clone as clone_file
from render.errors import FapcloneError
from tracker.clones import build
from tracker.tracking import accuracy
from tracker import experiments
from tracker.tracking import track

FUZZ = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

#: Replacement values: wrong shapes, dtypes, non-finite numbers, strings, empties.
ARRAYS = st.one_of(
    st.just(np.zeros(0)), st.just(np.array(3.5)), st.just(np.array("text")),
    st.just(np.array([np.nan, np.inf, 1.0])), st.just(np.ones((2, 2, 2, 2), np.uint8)),
    st.just(np.array([True, False])), st.just(np.full((5, 3), -7, np.int64)),
    st.builds(lambda s, v: np.full(s, v), st.tuples(st.integers(0, 6), st.integers(0, 4)),
              st.sampled_from([0.0, -1.0, 1e300, np.nan, 2 ** 40])),
)
JSON = st.recursive(st.none() | st.booleans() | st.floats(allow_nan=True) | st.integers() | st.text(max_size=8),
                    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=4),
                    max_leaves=12)


def write_npz(path, arrays: dict) -> None:
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def arrays_of(path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def survives(reader, path):
    """Call reader(path): a result or a FapcloneError with a one-line message."""
    try:
        return reader(path)
    except FapcloneError as e:
        assert "\n" not in str(e) and str(e)
        return None


def mutate_field(base: dict, data) -> dict:
    arrays = dict(base)
    key = data.draw(st.sampled_from(sorted(arrays) + ["<drop>"]))
    if key == "<drop>":
        arrays.pop(data.draw(st.sampled_from(sorted(arrays))))
    else:
        arrays[key] = data.draw(ARRAYS)
    return arrays


def mutate_bytes(raw: bytes, data) -> bytes:
    b = bytearray(raw)
    for _ in range(data.draw(st.integers(1, 8))):
        i = data.draw(st.integers(0, len(b) - 1))
        b[i] = data.draw(st.integers(0, 255))
    if data.draw(st.booleans()):
        b = b[:data.draw(st.integers(0, len(b)))]
    return bytes(b)


# ------------------------------------------------------- clone and capture files
@pytest.fixture(scope="module")
def small_clone_arrays(default_clone, tmp_path_factory):
    """The default clone's arrays with 16² textures (fast to write and read again)."""
    c = default_clone
    small = clone_file.Clone(**{**{k: getattr(c, k) for k in c.__dataclass_fields__},
                                "textures": np.ascontiguousarray(c.textures[:, ::64, ::64])})
    path = tmp_path_factory.mktemp("fuzz") / "small.npz"
    clone_file.save(small, path)
    return arrays_of(path)


@pytest.fixture(scope="module")
def capture_arrays():
    from tracker.clones.speakers import make_capture
    return {k: np.asarray(v) for k, v in make_capture("default").items()}


@pytest.mark.parametrize("reader, arrays", [(clone_file.load, "small_clone_arrays"),
                                             (build.load_capture, "capture_arrays")], ids=["clone", "capture"])
@FUZZ
@given(data=st.data())
def test_fuzz_file_arrays(reader, arrays, request, tmp_path_factory, data):
    """One array replaced (wrong shape, dtype, non-finite, text) or dropped."""
    path = tmp_path_factory.mktemp("a") / "f.npz"
    write_npz(path, mutate_field(request.getfixturevalue(arrays), data))
    survives(reader, path)


@FUZZ
@given(data=st.data())
def test_fuzz_clone_metadata(small_clone_arrays, tmp_path_factory, data):
    meta = json.loads(str(small_clone_arrays["meta"]))
    key = data.draw(st.sampled_from(sorted(meta)))
    meta[key] = data.draw(JSON)
    path = tmp_path_factory.mktemp("m") / "c.npz"
    write_npz(path, {**small_clone_arrays, "meta": np.array(json.dumps(meta))})
    c = survives(clone_file.load, path)
    if c is not None:
        clone_file.validate(c)


@FUZZ
@given(data=st.data())
def test_fuzz_clone_bytes(small_clone_arrays, tmp_path_factory, data):
    buf = io.BytesIO()
    np.savez(buf, **small_clone_arrays)
    path = tmp_path_factory.mktemp("b") / "c.npz"
    path.write_bytes(mutate_bytes(buf.getvalue(), data))
    survives(clone_file.load, path)


# ----------------------------------------------------- track, ground truth
@pytest.fixture(scope="module")
def track_arrays(tmp_path_factory):
    F = 6
    rng = np.random.default_rng(0)
    t = {"P": rng.normal(size=(F, 6)), "rotation": np.tile([np.pi, 0, 0], (F, 1)),
         "translation": np.tile([0.0, 0.0, 600.0], (F, 1)), "residual": np.full(F, 0.01),
         "iterations": np.full(F, 5), "status": np.zeros(F, np.int8), "fps": 25.0, "clone": "default",
         "views": ["front", "profile"]}
    path = tmp_path_factory.mktemp("fuzz") / "track.npz"
    track.save_track(path, t)
    return arrays_of(path)


@FUZZ
@given(data=st.data())
def test_fuzz_track_file(track_arrays, default_clone, tmp_path_factory, data):
    path = tmp_path_factory.mktemp("t") / "track.npz"
    write_npz(path, mutate_field(track_arrays, data))
    t = survives(track.load_track, path)
    if t is not None:   # a track that loads can be evaluated against itself or refused cleanly
        survives(lambda p: accuracy.evaluate(default_clone, t, p), path)
    survives(lambda p: experiments.load_params(p, default_clone), path)


@FUZZ
@given(data=st.data())
def test_fuzz_groundtruth(track_arrays, default_clone, tmp_path_factory, data):
    """evaluate(clone, track, groundtruth.npz) with a damaged ground truth."""
    truth = {k: track_arrays[k] for k in ("P", "rotation", "translation", "fps")}
    truth["blackout"] = np.zeros(len(truth["P"]), bool)
    path = tmp_path_factory.mktemp("g") / "groundtruth.npz"
    write_npz(path, mutate_field(truth, data))
    tr = {k: track_arrays[k] for k in ("P", "rotation", "translation", "status")}
    survives(lambda p: accuracy.evaluate(default_clone, tr, p), path)


def test_zip_of_a_pickled_object_is_refused(tmp_path):
    """An .npz whose member is a pickled object array is refused without unpickling it."""
    path = tmp_path / "evil.npz"
    with zipfile.ZipFile(path, "w") as z:
        buf = io.BytesIO()
        np.save(buf, np.array([{"a": 1}], dtype=object), allow_pickle=True)
        z.writestr("meta.npy", buf.getvalue())
    with pytest.raises(FapcloneError, match="not a readable clone file"):
        clone_file.load(path)


# ---------------------------------------------------------------- calibration
@pytest.fixture(scope="module")
def calibration_text(default_clone, tmp_path_factory):
    from tracker.rig.calibration import save_calibration
    from tracker.rig.synth import rig
    path = tmp_path_factory.mktemp("fuzz") / "calib.json"
    save_calibration(path, rig(default_clone)[0], {"synthetic": True})
    return path.read_text()


@FUZZ
@given(data=st.data())
def test_fuzz_calibration_document(calibration_text, tmp_path_factory, data):
    """Whole calibration documents: top-level fields replaced, bytes mutated, as .json and .yml."""
    from tracker.rig.calibration import load_calibration
    doc = json.loads(calibration_text)
    if data.draw(st.booleans()):
        key = data.draw(st.sampled_from(sorted(doc) + ["views"]))
        doc[key] = data.draw(JSON)
        raw = json.dumps(doc).encode()
    else:
        raw = mutate_bytes(calibration_text.encode(), data)
    suffix = data.draw(st.sampled_from([".json", ".yml"]))
    path = tmp_path_factory.mktemp("cal") / f"calib{suffix}"
    path.write_bytes(raw)
    cams = survives(load_calibration, path)
    if cams is not None:
        assert all(c.K.shape == (3, 3) and np.all(np.isfinite(c.K)) for c in cams)


# ------------------------------------------------------- real video: landmarks, model bundle
@pytest.fixture(scope="module")
def landmark_file(tmp_path_factory):
    from tracker.landmarks.detect import LandmarkTrack, save_landmarks
    rng = np.random.default_rng(0)
    F = 4
    tr = LandmarkTrack(points=rng.uniform(0, 300, (F, 478, 3)).astype(np.float32),
                       blendshapes=rng.uniform(0, 1, (F, 52)).astype(np.float32),
                       blendshape_names=tuple(f"b{i}" for i in range(52)),
                       transforms=np.tile(np.eye(4, dtype=np.float32), (F, 1, 1)),
                       detected=np.ones(F, bool), n_faces=np.ones(F, np.int16), fps=25.0, size=(360, 288))
    return save_landmarks(tmp_path_factory.mktemp("lm") / "lm.npz", tr)


@FUZZ
@given(data=st.data())
def test_fuzz_landmark_files(landmark_file, tmp_path, data):
    from tracker.landmarks.detect import load_landmarks
    p = tmp_path / "lm.npz"
    if data.draw(st.booleans()):
        write_npz(p, mutate_field(arrays_of(landmark_file), data))
    else:
        p.write_bytes(mutate_bytes(landmark_file.read_bytes(), data))
    survives(load_landmarks, p)


@FUZZ
@given(data=st.data())
def test_fuzz_model_bundle_metadata(landmarker_model, tmp_path, data):
    """The canonical mesh reader on damaged metadata (and a damaged bundle): a CanonicalFace or one
    FapcloneError line."""
    from tracker.landmarks.topology import _METADATA, canonical_face
    with zipfile.ZipFile(landmarker_model) as z:
        meta = z.read(_METADATA)
    p = tmp_path / "m.task"
    with zipfile.ZipFile(p, "w", zipfile.ZIP_DEFLATED if data.draw(st.booleans()) else zipfile.ZIP_STORED) as z:
        z.writestr(_METADATA, mutate_bytes(meta, data))
    if data.draw(st.booleans()):
        p.write_bytes(mutate_bytes(p.read_bytes(), data))
    survives(canonical_face, p)


@pytest.mark.parametrize("field,value", [(10, 99), (8, 1)])     # compression method 99; "encrypted" flag
def test_model_bundle_with_an_unreadable_member(landmarker_model, tmp_path, field, value):
    """Two zip damages the fuzzer found (zipfile raises NotImplementedError / RuntimeError for
    them): one FapcloneError line."""
    import struct

    from tracker.landmarks.topology import _METADATA, canonical_face
    with zipfile.ZipFile(landmarker_model) as z:
        meta = z.read(_METADATA)
    p = tmp_path / "m.task"
    with zipfile.ZipFile(p, "w") as z:
        z.writestr(_METADATA, meta)
    b = bytearray(p.read_bytes())
    i = b.rfind(b"PK\x01\x02")                                   # its central-directory entry
    b[i + field:i + field + 2] = struct.pack("<H", value)
    p.write_bytes(bytes(b))
    with pytest.raises(FapcloneError, match="no readable canonical face mesh"):
        canonical_face(p)
