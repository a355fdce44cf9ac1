"""An independent face-landmark detector for evaluation: dlib's 68-point shape predictor (iBUG 300-W
markup) behind dlib's HOG face detector. It shares nothing with MediaPipe (other training data, other
model, other face detector), so agreement with it is a held-out check of both the tracker and
MediaPipe (`tracker.tracking.agreement.reference_agreement`, `fapclone bench real --reference dlib`).

Optional extra `[eval]`: `dlib-bin` (a prebuilt dlib) and `face-recognition-models` (its wheel ships
`shape_predictor_68_face_landmarks.dat`); nothing is downloaded at run time.

68-point indices used (0-based): outer eye corners 36 (subject's right) and 45 (left); inner-lip
midpoints 62 (upper) and 66 (lower).
"""
from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from render.errors import FapcloneError

#: The references `bench real --reference` knows.
REFERENCES = ("dlib",)
EYE_OUTER = (36, 45)
INNER_LIP_MID = (62, 66)
#: Frames narrower than this are upsampled once before the HOG detector (its smallest face is 80 px: 176×144 clips need it).
UPSAMPLE_BELOW_PX = 320
MISSING = ("--reference dlib needs the [eval] extra: pip install dlib-bin face-recognition-models "
           "(or pip install -e \".[eval]\")")


def predictor_path() -> str:
    """Path of dlib's 68-point model shipped by face-recognition-models, or FapcloneError. The package
    is located, not imported: its `__init__` needs `pkg_resources`, gone from setuptools ≥ 81."""
    spec = importlib.util.find_spec("face_recognition_models")
    if spec is None or not spec.submodule_search_locations:
        raise FapcloneError(MISSING)
    f = Path(list(spec.submodule_search_locations)[0]) / "models" / "shape_predictor_68_face_landmarks.dat"
    if not f.is_file():
        raise FapcloneError(f"{f}: dlib's 68-point model is missing (reinstall face-recognition-models)")
    return str(f)


@dataclass
class ReferenceLandmarks:
    """points: (F, 68, 2) pixels (x right, y down), NaN where no face was found; detected: (F,) bool."""
    points: np.ndarray
    detected: np.ndarray
    name: str = "dlib"

    def aperture(self) -> np.ndarray:
        """(F,) inner-lip gap (62–66) over the outer eye-corner distance (36–45), image plane; NaN
        without a face. The same normalisation as MediaPipe's `topology.lip_aperture`."""
        return aperture68(self.points)


def aperture68(points: np.ndarray) -> np.ndarray:
    """(...,) gap of the inner-lip midpoints over the outer eye-corner distance of (..., 68, 2)."""
    p = np.asarray(points, np.float64)
    gap = np.linalg.norm(p[..., INNER_LIP_MID[0], :] - p[..., INNER_LIP_MID[1], :], axis=-1)
    iod = np.linalg.norm(p[..., EYE_OUTER[0], :] - p[..., EYE_OUTER[1], :], axis=-1)
    return gap / iod


class Dlib68:
    """dlib's HOG face detector + 68-point shape predictor, frame by frame (the largest face)."""

    def __init__(self):
        path = predictor_path()
        try:
            import dlib  # optional (dlib): only for the dlib reference
        except ImportError:
            raise FapcloneError(MISSING) from None
        self._dlib = dlib
        self.detector = dlib.get_frontal_face_detector()
        self.predictor = dlib.shape_predictor(path)

    def detect(self, rgb: np.ndarray) -> np.ndarray | None:
        """(68, 2) pixels of the largest face of an (H, W, 3) uint8 RGB frame, or None."""
        img = np.ascontiguousarray(rgb, np.uint8)
        up = 1 if img.shape[1] < UPSAMPLE_BELOW_PX else 0
        rects = self.detector(img, up)
        if len(rects) == 0:
            return None
        r = max(rects, key=lambda q: q.width() * q.height())
        s = self.predictor(img, r)
        return np.array([[s.part(i).x, s.part(i).y] for i in range(68)], np.float64)

    def run(self, frames, on_frame=None) -> ReferenceLandmarks:
        """ReferenceLandmarks of an iterable of RGB frames (`on_frame(done, None)` after each)."""
        pts, det = [], []
        for n, rgb in enumerate(frames):
            p = self.detect(rgb)
            det.append(p is not None)
            pts.append(np.full((68, 2), np.nan) if p is None else p)
            if on_frame is not None:
                on_frame(n + 1, None)
        return ReferenceLandmarks(np.array(pts).reshape(-1, 68, 2), np.array(det, bool))


def reference_landmarks(name: str, frames, on_frame=None) -> ReferenceLandmarks:
    """Landmarks of `frames` (RGB) by the named independent reference (`REFERENCES`)."""
    if name != "dlib":
        raise FapcloneError(f"unknown reference {name!r} (known: {', '.join(REFERENCES)})")
    return Dlib68().run(frames, on_frame)
