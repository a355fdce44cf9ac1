"""A viseme capture made from a real face geometry: the ICT FaceKit face area (MIT licence).

The ICT file (`ict_face_speech_subset.npz`, units cm, +y up, +z towards the viewer, +x the face's
left, so already the MPEG-4 head frame) has ARKit-style blendshapes. Each of the corpus's 35
postures is a mixture of its jaw and mouth blendshapes, with token variation; the result is a
capture in mm that the guided PCA builder analyses like any other.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from render.errors import FapcloneError
from render.files import read_npz, real_array
from tracker.clones.articulation import CONSONANTS, CONTEXTS, VOWELS

#: The ICT FaceKit face area in the shared data folder (`fapclone clone capture ict`'s default).
DEFAULT_ICT_FILE = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "ict_facekit" / \
    "ict_face_speech_subset.npz"
#: Arrays an ICT file must hold.
ICT_KEYS = ("neutral", "blend_deltas", "blend_names", "landmarks68", "tris")

#: Vowel mixtures of ICT blendshapes (weights in [0, 1]; _L/_R are applied to both sides).
ICT_VOWELS = {
    "a": {"jawOpen": 0.55, "mouthLowerDown": 0.3, "mouthUpperUp": 0.15, "mouthStretch": 0.15},
    "e": {"jawOpen": 0.25, "mouthStretch": 0.35, "mouthSmile": 0.25, "mouthLowerDown": 0.15},
    "E": {"jawOpen": 0.35, "mouthStretch": 0.25, "mouthSmile": 0.1, "mouthLowerDown": 0.2},
    "i": {"jawOpen": 0.12, "mouthStretch": 0.5, "mouthSmile": 0.45},
    "y": {"jawOpen": 0.12, "mouthPucker": 0.8, "mouthFunnel": 0.2},
    "u": {"jawOpen": 0.15, "mouthPucker": 0.9, "mouthFunnel": 0.35},
    "o": {"jawOpen": 0.3, "mouthFunnel": 0.7, "mouthPucker": 0.3},
    "O": {"jawOpen": 0.42, "mouthFunnel": 0.5, "mouthLowerDown": 0.15},
    "2": {"jawOpen": 0.2, "mouthPucker": 0.6, "mouthFunnel": 0.45},
    "9": {"jawOpen": 0.35, "mouthFunnel": 0.45, "mouthPucker": 0.2},
}


def _consonant(cons: str, v: dict) -> dict:
    j = v.get("jawOpen", 0.0)
    keep = {k: w for k, w in v.items() if k in ("mouthPucker", "mouthFunnel", "mouthStretch", "mouthSmile")}
    if cons == "p":
        return {**keep, "jawOpen": 0.4 * j, "mouthClose": 0.4 * j + 0.05, "mouthPress": 0.4}
    if cons == "f":
        return {"jawOpen": 0.3 * j + 0.05, "mouthRollLower": 0.7, "mouthUpperUp": 0.3,
                "mouthShrugUpper": 0.2}
    if cons == "t":
        return {**keep, "jawOpen": 0.3 * j + 0.08}
    if cons == "s":
        return {**keep, "jawOpen": 0.1 * j + 0.06, "mouthStretch": keep.get("mouthStretch", 0) + 0.2}
    if cons == "S":
        return {"jawOpen": 0.1 * j + 0.08, "mouthFunnel": 0.8, "mouthPucker": 0.4}
    if cons == "k":
        return {**keep, "jawOpen": 0.6 * j + 0.05}
    if cons == "l":
        return {**keep, "jawOpen": 0.5 * j + 0.08}
    if cons == "R":
        return {**keep, "jawOpen": 0.65 * j + 0.06, "mouthFunnel": max(keep.get("mouthFunnel", 0), 0.25)}
    raise ValueError(cons)


def _read_ict(path: Path):
    """(neutral (V, 3) mm, deltas (B, V, 3) mm, names (B,), landmarks68 (68,), tris (T, 3)) of an
    ICT file, checked; FapcloneError naming the file and the first problem."""
    z = read_npz(path, "ICT FaceKit", keys=ICT_KEYS)
    missing = [k for k in ICT_KEYS if k not in z]
    if missing:
        raise FapcloneError(f"{path}: not an ICT FaceKit file (no {', '.join(missing)})")
    neutral = real_array(z["neutral"], f"{path}: neutral", (None, 3)) * 10.0
    V = len(neutral)
    deltas = real_array(z["blend_deltas"], f"{path}: blend_deltas", (None, V, 3)) * 10.0
    names = [str(n) for n in np.asarray(z["blend_names"]).reshape(-1)]
    if len(names) != len(deltas):
        raise FapcloneError(f"{path}: {len(names)} blend_names for {len(deltas)} blend_deltas")
    lm = real_array(z["landmarks68"], f"{path}: landmarks68", (68,), bounds=(0, V - 1))
    tris = real_array(z["tris"], f"{path}: tris", (None, 3), bounds=(0, V - 1))
    if np.any(lm != np.round(lm)) or np.any(tris != np.round(tris)):
        raise FapcloneError(f"{path}: landmarks68 and tris must hold vertex indices (integers)")
    return neutral, deltas, names, lm.astype(np.int64), tris.astype(np.int64)


def ict_capture(path: str | Path, seed: int = 0, noise_mm: float = 0.1) -> dict:
    """Capture dict (as `fapclone clone capture` writes) from the ICT FaceKit file at `path`."""
    neutral, deltas, names, lm, tris = _read_ict(Path(path))
    index = {n: i for i, n in enumerate(names)}

    def shape(mix: dict, rng) -> np.ndarray:
        X = neutral.copy()
        for k, w in mix.items():
            w = float(np.clip(w + rng.normal(0, 0.03), 0, 1))
            for n in (k, f"{k}_L", f"{k}_R"):
                if n in index:
                    X += w * deltas[index[n]]
        return X

    rng = np.random.default_rng(seed)
    corpus = {"sil": {}}
    corpus.update({v: ICT_VOWELS[v] for v in VOWELS})
    for v in CONTEXTS:
        for c in CONSONANTS:
            corpus[f"{v}{c}{v}"] = _consonant(c, ICT_VOWELS[v])
    labels = list(corpus)
    pts = np.stack([shape(corpus[k], rng) if k != "sil" else neutral for k in labels])
    pts = pts + rng.normal(0, noise_mm, pts.shape)
    motion = np.abs(deltas[[index[n] for n in names if n.startswith(("jaw", "mouth"))]]).max((0, 2))
    moving = motion > 0.05
    static = np.argsort(motion)[:800]             # the least moving forehead/temple points
    lips_lm = neutral[lm[48:68]]
    d = np.linalg.norm(neutral[:, None, :2] - lips_lm[None, :, :2], axis=-1).min(1)
    lips = np.flatnonzero((d < 4.0) & moving)
    mouth_y = lips_lm[:, 1].mean()
    return {
        "points": pts, "labels": np.array(labels), "neutral": np.array("sil"), "faces": tris,
        "lower_teeth": np.array([lm[8]]),          # chin landmark: the ICT face has no teeth
        "static": static,
        "jaw": np.flatnonzero(neutral[:, 1] < mouth_y),
        "lips": lips,
        "upper_lip": lips[neutral[lips, 1] > mouth_y],
        "lower_lip": lips[neutral[lips, 1] <= mouth_y],
    }
