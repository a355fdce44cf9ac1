"""The MediaPipe model download (tracker/landmarks/detect.py): cached only when its SHA-256 is the
pinned one. No network: urlopen is replaced by the bytes under test."""
import hashlib
import io
import urllib.request
import zipfile

import pytest

from tracker.landmarks.detect import MODEL_SHA256, LandmarkError, resolve_model


def _serve(monkeypatch, tmp_path, data):
    monkeypatch.setattr(urllib.request, "urlopen", lambda url, timeout=None: io.BytesIO(data))
    monkeypatch.delenv("FAPCLONE_LANDMARKER", raising=False)
    monkeypatch.setenv("FAPCLONE_CACHE", str(tmp_path / "cache"))


def test_pinned_hash_is_the_shared_bundle(landmarker_model):
    assert hashlib.sha256(landmarker_model.read_bytes()).hexdigest() == MODEL_SHA256


def test_the_expected_model_is_cached(monkeypatch, tmp_path, landmarker_model):
    data = landmarker_model.read_bytes()
    _serve(monkeypatch, tmp_path, data)
    p = resolve_model()
    assert p == tmp_path / "cache" / "face_landmarker.task" and p.read_bytes() == data


def test_a_changed_model_is_refused_and_not_cached(monkeypatch, tmp_path, landmarker_model):
    """A valid-looking bundle (a zip over 1 MB) whose bytes differ is refused with one line that
    names both hashes' starts and where to put a trusted file."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("face_landmarker.tflite", landmarker_model.read_bytes()[:1_200_000] + b"changed")
    _serve(monkeypatch, tmp_path, buf.getvalue())
    with pytest.raises(LandmarkError, match="SHA-256") as e:
        resolve_model()
    msg = str(e.value)
    assert "\n" not in msg and MODEL_SHA256[:12] in msg and "landmarker" in msg
    assert not (tmp_path / "cache" / "face_landmarker.task").exists()
