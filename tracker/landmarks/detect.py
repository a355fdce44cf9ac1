"""MediaPipe Face Landmarker (Tasks API, VIDEO mode) over a video, and landmark track files.

`detect_landmarks(video)` runs the landmarker frame by frame and returns a `LandmarkTrack`: per frame
478 landmarks (pixels + relative depth), the 52 blendshape scores, the facial transformation
matrix and a detected flag. Settings and why:

- `num_faces=2` (at most `max_faces`): with one face, MediaPipe's VIDEO mode switches on its own
  landmark smoothing, which lags a frame and flattens fast lip events (a /p/ closure reads open);
  with more it is off and identical to IMAGE mode. The largest face is kept; frames with several
  faces are counted (`LandmarkTrack.multi_face_frames`).
- Frames whose landmarks are upside down (eyes below the mouth: MediaPipe answers a flipped frame
  with a confident, wrong face) are dropped as not detected.
- The model file is found by `resolve_model`: `--landmarker PATH`, then `$FAPCLONE_LANDMARKER`,
  then `~/.cache/fapclone/face_landmarker.task`, downloading it there once if absent.
- MediaPipe's C++ logging goes straight to file descriptor 2 when the landmarker is created; it is
  silenced there (and only there), so errors still reach the exception.

mediapipe is imported only here (it costs ~0.7 s): see the README for how it is installed without
the GUI OpenCV build it declares.
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import queue
import sys
import tempfile
import threading
import time
import urllib.request
import zipfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from render.errors import FapcloneError
from render.files import atomic_write, numeric_array, positive_number, read_npz

from tracker.landmarks.topology import LEFT_EYE_UPPER, N_LANDMARKS, OUTER_LIP_LOWER, RIGHT_EYE_UPPER
from tracker.limits import parameter_error
from tracker.rig.video import open_views

MODEL_ENV = "FAPCLONE_LANDMARKER"
MODEL_NAME = "face_landmarker.task"
MODEL_URL = ("https://storage.googleapis.com/mediapipe-models/face_landmarker/face_landmarker/float16/1/"
             "face_landmarker.task")
#: SHA-256 of the model file MODEL_URL serves (3,758,596 bytes; the bundle in
#: ../shared/data/models that the tests use is the same file): a download that differs is refused.
MODEL_SHA256 = "64184e229b263107bc2b804c6625db1341ff2bb731874b0bcc2fe6544e0bc9ff"
TRACK_FORMAT = "fapclone-landmarks"
TRACK_VERSION = 1


class LandmarkError(FapcloneError):
    """No usable landmarker, or an unusable landmark file or video."""


# ------------------------------------------------------------------ the model
def default_model_path() -> Path:
    return Path(os.environ.get("FAPCLONE_CACHE", Path.home() / ".cache" / "fapclone")) / MODEL_NAME


def resolve_model(path=None, download: bool = True) -> Path:
    """The landmarker model file: `path`, else $FAPCLONE_LANDMARKER, else the cache (downloaded once
    from MODEL_URL, kept only if its SHA-256 is MODEL_SHA256).

    Raises LandmarkError with one line saying where to put the file when none can be had, or that
    the downloaded file is not the expected one.
    """
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise LandmarkError(f"landmarker model not found: {path}")
        return p
    env = os.environ.get(MODEL_ENV)
    if env:
        p = Path(env)
        if not p.is_file():
            raise LandmarkError(f"${MODEL_ENV} names {env}, which is not a file")
        return p
    p = default_model_path()
    if p.is_file():
        return p
    if download:
        try:
            with urllib.request.urlopen(MODEL_URL, timeout=20) as r:
                data = r.read()
            if len(data) < 1_000_000 or not zipfile.is_zipfile(io.BytesIO(data)):
                raise OSError("not a model bundle")
        except OSError:
            pass
        else:
            digest = hashlib.sha256(data).hexdigest()
            if digest != MODEL_SHA256:
                raise parameter_error("landmarker", f"is needed: the model downloaded from {MODEL_URL} has SHA-256 "
                                                    f"{digest[:12]}…, not {MODEL_SHA256[:12]}… (changed or damaged), "
                                                    f"so it was not cached; put a trusted face_landmarker.task at "
                                                    f"{p}, or give its path", LandmarkError)
            _cache_file(p, data)
            return p
    raise parameter_error("landmarker", f"is needed: no face landmarker model found (download {MODEL_URL} to "
                                        f"{p}, or give its path, or set ${MODEL_ENV})", LandmarkError)


def _cache_file(path: Path, data: bytes) -> None:
    """Write a cache file now, outside any `Outputs` transaction (a cache is not a command's
    output: the command reads it at once): a temporary file beside it, then a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def _quiet_fd2():
    """Send file descriptor 2 to /dev/null (MediaPipe's C++ logs bypass sys.stderr)."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):
        yield
        return
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(null)


def _import_mediapipe():
    try:  # mediapipe is slow to import (1.7 s measured here): only when landmarks are detected
        import mediapipe as mp
        from mediapipe.tasks.python import vision
        from mediapipe.tasks.python.core.base_options import BaseOptions
    except ImportError as e:
        raise LandmarkError(f"mediapipe is not installed ({e}): pip install --no-deps mediapipe==1.2.2 "
                            "certifi (see the README)") from None
    return mp, vision, BaseOptions


class Landmarker:
    """A MediaPipe FaceLandmarker in VIDEO mode; use as a context manager.

    Args:
        model: model file (see `resolve_model`); max_faces: faces the detector may return (≥ 2
            keeps MediaPipe's own smoothing off, see the module docstring).
    """

    def __init__(self, model=None, max_faces: int = 2):
        mp, vision, BaseOptions = _import_mediapipe()
        self._mp = mp
        self.model = resolve_model(model)
        opts = vision.FaceLandmarkerOptions(
            base_options=BaseOptions(model_asset_path=str(self.model)),
            running_mode=vision.RunningMode.VIDEO, num_faces=max(2, int(max_faces)),
            output_face_blendshapes=True, output_facial_transformation_matrixes=True)
        try:
            with _quiet_fd2():
                self._lm = vision.FaceLandmarker.create_from_options(opts)
        except (RuntimeError, FileNotFoundError, ValueError, OSError) as e:
            raise LandmarkError(f"{self.model}: not a usable face landmarker model ({str(e).splitlines()[0]})") \
                from None
        self._t = -1

    def detect(self, rgb: np.ndarray, timestamp_ms: int | None = None):
        """Faces of one (H, W, 3) uint8 RGB frame → list of (points (478, 3) px, blendshapes (52,),
        names, matrix (4, 4)), largest face first. Timestamps must increase (default: +40 ms)."""
        H, W = rgb.shape[:2]
        t = self._t + 40 if timestamp_ms is None else max(int(timestamp_ms), self._t + 1)
        self._t = t
        img = self._mp.Image(image_format=self._mp.ImageFormat.SRGB, data=np.ascontiguousarray(rgb))
        res = self._lm.detect_for_video(img, t)
        faces = []
        for k, lms in enumerate(res.face_landmarks):
            pts = np.array([(p.x * W - 0.5, p.y * H - 0.5, p.z * W) for p in lms], np.float32)
            bs = res.face_blendshapes[k] if res.face_blendshapes else []
            names = tuple(c.category_name for c in bs)
            scores = np.array([c.score for c in bs], np.float32)
            mat = (np.asarray(res.facial_transformation_matrixes[k], np.float32)
                   if res.facial_transformation_matrixes else np.full((4, 4), np.nan, np.float32))
            faces.append((pts, scores, names, mat))
        faces.sort(key=lambda f: -float(np.ptp(f[0][:, 0]) * np.ptp(f[0][:, 1])))
        return faces

    def close(self) -> None:
        if getattr(self, "_lm", None) is not None:
            self._lm.close()
            self._lm = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass


def upright(points: np.ndarray) -> bool:
    """True when the eyes lie above the mouth in the image (MediaPipe answers upside-down faces)."""
    eyes = points[list(RIGHT_EYE_UPPER + LEFT_EYE_UPPER), 1].mean()
    mouth = points[list(OUTER_LIP_LOWER), 1].mean()
    return bool(eyes < mouth)


# ------------------------------------------------------------------ tracks
@dataclass(frozen=True, eq=False)
class LandmarkTrack:
    """Landmarks of a video, frame by frame.

    points: (F, 478, 3) float32 pixels (x right, y down) + relative depth z (px, smaller = nearer);
        NaN where no face was detected.
    blendshapes: (F, 52) float32 scores (NaN where not detected); blendshape_names: 52 names.
    transforms: (F, 4, 4) float32 facial transformation matrices (canonical cm → MediaPipe's
        virtual camera); detected: (F,) bool; n_faces: (F,) int16 faces the detector returned.
    fps, size (W, H), source (the video), model (the model file).
    """

    points: np.ndarray
    blendshapes: np.ndarray
    blendshape_names: tuple[str, ...]
    transforms: np.ndarray
    detected: np.ndarray
    n_faces: np.ndarray
    fps: float
    size: tuple[int, int]
    source: str = ""
    model: str = ""

    @property
    def n_frames(self) -> int:
        return len(self.detected)

    @property
    def multi_face_frames(self) -> int:
        return int((self.n_faces > 1).sum())

    def blendshape(self, name: str) -> np.ndarray:
        """(F,) scores of one blendshape (e.g. "jawOpen")."""
        try:
            return self.blendshapes[:, self.blendshape_names.index(name)]
        except ValueError:
            raise LandmarkError(f"no blendshape {name!r}") from None

    def summary(self) -> dict:
        return {"frames": self.n_frames, "detected": int(self.detected.sum()),
                "missing": int((~self.detected).sum()), "multi_face_frames": self.multi_face_frames,
                "fps": self.fps, "size": list(self.size), "source": self.source}


def detect_landmarks(video, model=None, on_frame=None, landmarker: Landmarker | None = None) -> LandmarkTrack:
    """Run the landmarker over every frame of `video` (a file or an image glob).

    Args:
        model: model file (`resolve_model`); landmarker: an open Landmarker to reuse instead.
        on_frame: optional callable(done, total) after each frame.
    Raises:
        LandmarkError / VideoError on an unusable model or video; LandmarkError when no frame has
        a face.
    """
    own = landmarker is None
    lm = Landmarker(model) if own else landmarker
    rows_p, rows_b, rows_m, det, nf = [], [], [], [], []
    names: tuple[str, ...] = ()
    try:
        with open_views([str(video)]) as mv:
            fps = float(mv.fps)
            size = tuple(mv.sizes[0])
            total = mv.frame_count if mv.frame_count and mv.frame_count > 0 else None
            for n, (bgr,) in enumerate(mv):
                faces = lm.detect(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), int(round(1000.0 * n / fps)))
                faces = [f for f in faces if upright(f[0])]
                nf.append(len(faces))
                if faces:
                    pts, bs, nm, mat = faces[0]
                    names = names or nm
                    rows_p.append(pts)
                    rows_b.append(bs if len(bs) == len(names) else np.full(len(names), np.nan, np.float32))
                    rows_m.append(mat)
                    det.append(True)
                else:
                    rows_p.append(None)
                    rows_b.append(None)
                    rows_m.append(None)
                    det.append(False)
                if on_frame is not None:
                    on_frame(n + 1, total)
    finally:
        if own:
            lm.close()
    if not det:
        raise LandmarkError(f"{video}: the video has no frames")
    if not any(det):
        raise LandmarkError(f"{video}: no face found in any of its {len(det)} frames")
    B = max(len(names), 1)
    nan_p = np.full((N_LANDMARKS, 3), np.nan, np.float32)
    return LandmarkTrack(
        points=np.stack([p if p is not None else nan_p for p in rows_p]),
        blendshapes=np.stack([b if b is not None else np.full(B, np.nan, np.float32) for b in rows_b]),
        blendshape_names=names, transforms=np.stack([m if m is not None else np.full((4, 4), np.nan, np.float32)
                                                     for m in rows_m]),
        detected=np.array(det, bool), n_faces=np.array(nf, np.int16), fps=fps,
        size=(int(size[0]), int(size[1])), source=str(video), model=str(lm.model))


def save_landmarks(path, track: LandmarkTrack) -> Path:
    """Write a landmark track `.npz` atomically."""
    meta = {"format": TRACK_FORMAT, "version": TRACK_VERSION, "blendshape_names": list(track.blendshape_names),
            "size": list(track.size), "source": track.source, "model": track.model,
            "conventions": "points: pixels x right, y down (pixel centres at integers), z relative depth "
                           "in pixels (smaller = nearer); NaN where no face"}
    arrays = {"points": track.points, "blendshapes": track.blendshapes, "transforms": track.transforms,
              "detected": track.detected, "n_faces": track.n_faces, "fps": np.float64(track.fps),
              "meta": np.array(json.dumps(meta))}
    path = Path(path)
    atomic_write(path, lambda f: np.savez_compressed(f, **arrays))
    return path


def load_landmarks(path) -> LandmarkTrack:
    """Read and validate a landmark track `.npz` (LandmarkError with one line on any problem)."""
    data = read_npz(path, "landmarks", LandmarkError)
    try:
        meta = json.loads(str(data["meta"]))
    except (KeyError, ValueError, TypeError):
        raise LandmarkError(f"{path}: not a fapclone landmark file (no valid metadata)") from None
    if not isinstance(meta, dict) or meta.get("format") != TRACK_FORMAT:
        raise LandmarkError(f"{path}: not a fapclone landmark file")
    if meta.get("version") != TRACK_VERSION:
        raise LandmarkError(f"{path}: unsupported landmark file version {meta.get('version')!r}")
    for k in ("points", "blendshapes", "transforms", "detected", "n_faces"):
        if k not in data:
            raise LandmarkError(f"{path}: landmark file lacks '{k}'")
    pts = numeric_array(data["points"], f"{path}: points", LandmarkError).astype(np.float32)
    if pts.ndim != 3 or pts.shape[1:] != (N_LANDMARKS, 3) or len(pts) == 0:
        raise LandmarkError(f"{path}: points must be (F, {N_LANDMARKS}, 3), got {pts.shape}")
    F = len(pts)
    det = numeric_array(data["detected"], f"{path}: detected", LandmarkError)
    nf = numeric_array(data["n_faces"], f"{path}: n_faces", LandmarkError)
    bs = numeric_array(data["blendshapes"], f"{path}: blendshapes", LandmarkError).astype(np.float32)
    tf = numeric_array(data["transforms"], f"{path}: transforms", LandmarkError).astype(np.float32)
    names = meta.get("blendshape_names", [])
    if (det.shape != (F,) or nf.shape != (F,) or tf.shape != (F, 4, 4) or bs.ndim != 2 or len(bs) != F
            or not isinstance(names, list) or len(names) != bs.shape[1]):
        raise LandmarkError(f"{path}: landmark arrays disagree in length or shape")
    det = det.astype(bool)
    if not np.all(np.isfinite(pts[det])):
        raise LandmarkError(f"{path}: detected frames hold NaN or infinite landmarks")
    size = meta.get("size", [0, 0])
    if not (isinstance(size, list) and len(size) == 2 and all(isinstance(s, int) and s > 0 for s in size)):
        raise LandmarkError(f"{path}: invalid image size {size!r}")
    return LandmarkTrack(points=pts, blendshapes=bs, blendshape_names=tuple(str(n) for n in names),
                         transforms=tf, detected=det, n_faces=nf.astype(np.int16),
                         fps=positive_number(data.get("fps", 25.0), f"{path}: fps", LandmarkError),
                         size=(size[0], size[1]), source=str(meta.get("source", "")),
                         model=str(meta.get("model", "")))


# ------------------------------------------------------------------ pipeline
def _put_unless_stopped(q: queue.Queue, item, stop: threading.Event) -> bool:
    """Put `item` on the bounded queue `q`, waiting for room until `stop` is set (then False)."""
    while not stop.is_set():
        try:
            q.put(item, timeout=0.1)
            return True
        except queue.Full:
            continue
    return False


def _stop_thread(thread: threading.Thread | None, q: queue.Queue, stop: threading.Event) -> None:
    """Set `stop`, drain `q` until the producer `thread` has ended (it may be blocked on a full
    queue), join it."""
    stop.set()
    if thread is None:
        return
    while thread.is_alive():
        try:
            q.get(timeout=0.05)
        except queue.Empty:
            pass
    thread.join()


class _Prefetch:
    """An iterable of `frames` read `depth` items ahead in a thread; the source's error is raised
    where its frame would have come; `close()` stops the thread."""

    _END = object()

    def __init__(self, frames, depth: int = 2):
        self._frames = frames
        self._queue = queue.Queue(maxsize=max(1, int(depth)))
        self._stop = threading.Event()
        self._thread = None

    def _run(self) -> None:
        try:
            for item in self._frames:
                if not self._put(item):
                    return
            self._put(self._END)
        except BaseException as e:            # raised in the reader, at this frame
            self._put(e)

    def _put(self, item) -> bool:
        return _put_unless_stopped(self._queue, item, self._stop)

    def __iter__(self):
        self._thread = threading.Thread(target=self._run, name="fapclone-decode", daemon=True)
        self._thread.start()
        while True:
            item = self._queue.get()
            if item is self._END:
                return
            if isinstance(item, BaseException):
                raise item
            yield item

    def close(self) -> None:
        _stop_thread(self._thread, self._queue, self._stop)


@dataclass(frozen=True)
class AheadTimings:
    """Wall seconds of a `DetectAhead` pipeline: busy_seconds, the detection thread decoding and
    detecting; blocked_seconds, that thread waiting for room in the queue (the fit is slower);
    starved_seconds, the caller (the fit) waiting for the next frame (detection is slower)."""

    busy_seconds: float = 0.0
    blocked_seconds: float = 0.0
    starved_seconds: float = 0.0


class DetectAhead:
    """Detection running ahead of the fit: a thread reads the frames and runs the landmarker on them
    while the caller fits the previous ones (MediaPipe's native code and the numba fitting loops
    release the GIL, so the two share the cores). A bounded queue (`depth` frames) keeps memory flat.

    Iterate it instead of the frame source: it yields the same frame tuples, in order. Pass it to the
    tracker as its landmarker: its `detect(rgb, timestamp_ms)` returns the faces the thread found for
    that frame and view (calls must come in the order frames, then `views`, as the trackers make them;
    the thread used the same timestamps, `round(1000 · frame / fps)`). An error in the thread (an
    unreadable frame) is raised in the caller at that frame. `close()` (or leaving the `with` block)
    stops the thread; the landmarker is the caller's and stays open.

    The overlap is measured (wall seconds, `timings()` → `AheadTimings`): the thread's time decoding
    and detecting (`busy_seconds`) and blocked on a full queue (`blocked_seconds`: the fit is the
    slower stage), the caller's time waiting for a frame (`starved_seconds`: detection is).

    The frames are decoded `decode_ahead` frames ahead of the detection, in a thread of their own
    (`_Prefetch`; 0: in the detection thread): MediaPipe alone keeps more than one core busy, so
    with the fit on one of two cores, decoding beside the detection shortens the detection stage.

    Args:
        frames: an iterable of per-view BGR uint8 frame tuples (`tracker.rig.video.open_views`).
        landmarker: an open `Landmarker`; views: the views detected per frame; fps: the frame rate.
    """

    _END = object()

    def __init__(self, frames, landmarker, views, fps: float = 25.0, depth: int = 4, decode_ahead: int = 2):
        self._frames = _Prefetch(frames, decode_ahead) if decode_ahead > 0 else frames
        self._lm = landmarker
        self._views = tuple(views)
        self._fps = float(fps) if fps and fps > 0 else 25.0
        self._queue = queue.Queue(maxsize=max(1, int(depth)))
        self._stop = threading.Event()
        self._pending: list = []
        self._busy = self._blocked = self._starved = 0.0
        self._thread = threading.Thread(target=self._run, name="fapclone-detect", daemon=True)
        self._thread.start()

    def _put(self, item) -> bool:
        t0 = time.perf_counter()
        try:
            return _put_unless_stopped(self._queue, item, self._stop)
        finally:
            self._blocked += time.perf_counter() - t0

    def _run(self) -> None:
        try:
            frames = iter(self._frames)
            n = 0
            while True:
                t0 = time.perf_counter()
                images = next(frames, None)
                if images is None or self._stop.is_set():
                    break
                t = int(round(1000.0 * n / self._fps))
                faces = [self._lm.detect(cv2.cvtColor(images[v], cv2.COLOR_BGR2RGB), t) for v in self._views]
                self._busy += time.perf_counter() - t0
                n += 1
                if not self._put((images, faces)):
                    return
            if not self._stop.is_set():
                self._put(self._END)
        except BaseException as e:            # raised in the caller, at this frame
            self._put(e)

    def timings(self) -> "AheadTimings":
        """The pipeline's overlap so far (wall seconds; see the class docstring)."""
        return AheadTimings(self._busy, self._blocked, self._starved)

    def __iter__(self):
        while True:
            t0 = time.perf_counter()
            item = self._queue.get()
            self._starved += time.perf_counter() - t0
            if item is self._END:
                return
            if isinstance(item, BaseException):
                raise item
            images, faces = item
            self._pending = list(faces)
            yield images

    def detect(self, rgb, timestamp_ms=None):
        """The faces the thread found for the current frame's next view (see the class docstring)."""
        if not self._pending:
            raise LandmarkError("DetectAhead: more detections asked for than views detected")
        return self._pending.pop(0)

    def close(self) -> None:
        _stop_thread(self._thread, self._queue, self._stop)
        if isinstance(self._frames, _Prefetch):
            self._frames.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
