"""A P + pose sequence, one type: `Track` (results), `TrackStats` (measurements), the tracker protocol.

- `Track`: per frame P (F, p), the head pose (axis-angle rotation (F, 3) model → world,
  translation (F, 3) mm), `status` (F,) `Status` codes, the fit's `residual` (F,) and
  `iterations` (F,), the frame rate, the clone and view names, and per-frame `extras`
  (`landmark_nme` (F,), `landmarks` (F, 478, 3), a ground truth's `blackout` (F,) and `gain` (F,)).
  Ground truth (`tracker.rig.synth.write_groundtruth`) is a `Track` with status OK, residual NaN,
  its `blackout`/`gain` extras and its `phones`. Every `Track` is checked by ONE validator
  (`__post_init__`), whatever it is read from.
- `TrackStats`: what a tracking run measured (seconds, CPU seconds, fps, fit sizes, …), kept out
  of the track file.
- `TrackRun`: `track_videos`' result: the `Track`, its `TrackStats`, its warnings.
- `FrameResult` / `SequenceTracker`: the per-frame interface every sequence tracker implements
  (`tracker.tracking.track.Tracker`, `tracker.tracking.real.LandmarkTracker`, `CheckedTracker`).

Track file (`Track.save`): `.npz` with `P` (F, p), `rotation` (F, 3), `translation` (F, 3),
`residual` (F,) float64, `iterations` (F,) int32, `status` (F,) int8, `fps` (), optional
`landmark_nme` (F,), and `meta` (JSON: format "fapclone-track", version 1, clone, views,
status_names, param_names); optional CSV, one row per frame. `Track.load` also reads a ground
truth (`groundtruth.npz`), an older track file without `meta`, and any `.npz` with a `P` array
(`require` says which arrays must be there; the others are filled: pose None, status OK,
residual NaN, iterations 0).
"""
from __future__ import annotations

import csv as csv_module
import io
import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

from render.errors import FapcloneError
from render.files import SEQUENCE_BOUNDS, Outputs, numeric_array, positive_number, read_npz

from tracker.tracking.status import STATUS_NAMES, Status

__all__ = ["Track", "TrackStats", "TrackRun", "FrameResult", "SequenceTracker", "TrackError",
           "TRACK_FORMAT", "TRACK_VERSION", "FRAME_FLAGS", "TRACK_ARRAYS", "POSE_ARRAYS", "MAX_FPS"]

TRACK_FORMAT = "fapclone-track"
TRACK_VERSION = 1
#: The arrays of a track file; a ground truth has the first three.
TRACK_ARRAYS = ("P", "rotation", "translation", "residual", "iterations", "status")
POSE_ARRAYS = ("P", "rotation", "translation")
#: Frame rates accepted from a file.
MAX_FPS = 1000.0
#: Per-frame extras read from and written to files (name → dtype).
_FILE_EXTRAS = {"landmark_nme": np.float64, "blackout": bool, "gain": np.float64,
                "lip_contact": bool, "landmark_overruled": bool}
#: Per-frame booleans of real-video tracks (`real.LandmarkTracker`, `FrameResult.flags`): lip_contact
#: (the lips were fitted to contact: the detector or the pixels called them closed), landmark_overruled
#: (the fit and the detector disagree on closed lips: the pixels won).
FRAME_FLAGS = ("lip_contact", "landmark_overruled")
#: Extras written to track files (a ground truth's blackout/gain stay in the ground truth).
_SAVED_EXTRAS = ("landmark_nme", *FRAME_FLAGS)


class TrackError(FapcloneError):
    """Invalid tracking input or track file."""


@dataclass(frozen=True, eq=False)
class Track:
    """A P + pose sequence of F frames (see the module docstring); validated on construction.

    Attributes:
        P: (F, p) float64 parameters (|P| ≤ SEQUENCE_BOUNDS["P"]).
        rotation: (F, 3) float64 axis-angle model → world (continuous in time), or None (unknown).
        translation: (F, 3) float64 mm, or None.
        status: (F,) int8 `Status` codes (default all OK).
        residual: (F,) float64 robust RMS grey-level residual (default NaN: not a fit).
        iterations: (F,) int32 LM iterations (default 0).
        fps: frames per second (0 < fps ≤ MAX_FPS).
        clone, views, param_names: the clone's name, the view names, the P names ("" / () unknown).
        extras: per-frame arrays whose first axis is F (landmark_nme (F,) float64 NaN without a
            face, landmarks (F, 478, 3), blackout (F,) bool, gain (F,)).
        phones: a ground truth's (label, first frame, last frame) per phone.
        source: where it was read from ("" when made in memory).
    """

    P: np.ndarray
    rotation: np.ndarray | None = None
    translation: np.ndarray | None = None
    status: np.ndarray | None = None
    residual: np.ndarray | None = None
    iterations: np.ndarray | None = None
    fps: float = 25.0
    clone: str = ""
    views: tuple[str, ...] = ()
    param_names: tuple[str, ...] = ()
    extras: Mapping[str, np.ndarray] = field(default_factory=dict)
    phones: tuple[tuple[str, int, int], ...] = ()
    source: str = ""

    # ------------------------------------------------------------ the validator
    def __post_init__(self):
        where = self.source or "track"
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 - frozen
        P = numeric_array(self.P, f"{where}: P", TrackError)
        if P.ndim != 2 or len(P) == 0 or P.shape[1] == 0:
            raise TrackError(f"{where}: P must be (F, p) with F > 0, got {P.shape}")
        F = len(P)
        set_("P", P)
        for k in ("rotation", "translation"):
            a = getattr(self, k)
            if a is not None:
                a = numeric_array(a, f"{where}: {k}", TrackError)
                if a.shape != (F, 3):
                    raise TrackError(f"{where}: {k} must be {(F, 3)}, got {a.shape}")
                set_(k, a)
        for k in POSE_ARRAYS:
            a = getattr(self, k)
            if a is None:
                continue
            if not np.all(np.isfinite(a)):
                raise TrackError(f"{where}: {k} contains NaN or infinite values")
            if np.abs(a).max() > SEQUENCE_BOUNDS[k]:
                raise TrackError(f"{where}: {k} has values beyond ±{SEQUENCE_BOUNDS[k]:g}")
        for k, dtype, fill in (("residual", np.float64, np.nan), ("iterations", np.int32, 0),
                               ("status", np.int8, int(Status.OK))):
            a = getattr(self, k)
            if a is None:
                set_(k, np.full(F, fill, dtype))
                continue
            a = numeric_array(a, f"{where}: {k}", TrackError)
            if a.shape != (F,):
                raise TrackError(f"{where}: {k} must be {(F,)}, got {a.shape}")
            if k != "residual" and not np.all(np.isfinite(a)):
                raise TrackError(f"{where}: {k} contains NaN or infinite values")
            set_(k, a.astype(dtype))
        if np.any((self.status < 0) | (self.status >= len(Status))):
            raise TrackError(f"{where}: status values must be 0..{len(Status) - 1}")
        set_("fps", positive_number(self.fps, f"{where}: fps", TrackError, maximum=MAX_FPS))
        set_("clone", str(self.clone))
        set_("views", tuple(str(v) for v in self.views))
        set_("param_names", tuple(str(v) for v in self.param_names))
        if self.param_names and len(self.param_names) != P.shape[1]:
            raise TrackError(f"{where}: {len(self.param_names)} parameter names for {P.shape[1]} parameters")
        extras = {}
        for k, v in dict(self.extras).items():
            dtype = _FILE_EXTRAS.get(k)
            a = np.asarray(v) if dtype is None else (
                numeric_array(v, f"{where}: {k}", TrackError) != 0 if dtype is bool
                else numeric_array(v, f"{where}: {k}", TrackError).astype(dtype))
            if a.ndim == 0 or len(a) != F or (k in _FILE_EXTRAS and a.ndim != 1):
                raise TrackError(f"{where}: {k} must be ({F},{'' if k in _FILE_EXTRAS else ' …'}), got {a.shape}")
            extras[k] = a
        set_("extras", extras)
        phones = tuple((str(lab), int(a), int(b)) for lab, a, b in self.phones)
        set_("phones", phones)

    # ------------------------------------------------------------ properties
    @property
    def n_frames(self) -> int:
        """F."""
        return len(self.P)

    @property
    def n_params(self) -> int:
        """p."""
        return self.P.shape[1]

    @property
    def has_pose(self) -> bool:
        """Whether rotation and translation are both known."""
        return self.rotation is not None and self.translation is not None

    @property
    def landmark_nme(self) -> np.ndarray | None:
        """(F,) feature-point error over the inter-ocular distance (NaN without a face), or None."""
        return self.extras.get("landmark_nme")

    @property
    def landmarks(self) -> np.ndarray | None:
        """(F, 478, 3) detector landmarks of view 0 (NaN without a face), or None."""
        return self.extras.get("landmarks")

    @property
    def blackout(self) -> np.ndarray:
        """(F,) bool: a ground truth's black frames (all False otherwise)."""
        b = self.extras.get("blackout")
        return np.zeros(self.n_frames, bool) if b is None else b

    def count(self, status: Status) -> int:
        """Frames with this status."""
        return int((self.status == status).sum())

    # ------------------------------------------------------------ derived tracks
    def frames(self, lo: int, hi: int) -> "Track":
        """Frames lo..hi−1 (every per-frame array and extra sliced; phones dropped)."""
        cut = lambda a: None if a is None else a[lo:hi]  # noqa: E731
        return replace(self, P=self.P[lo:hi], rotation=cut(self.rotation), translation=cut(self.translation),
                       status=self.status[lo:hi], residual=self.residual[lo:hi],
                       iterations=self.iterations[lo:hi], extras={k: v[lo:hi] for k, v in self.extras.items()},
                       phones=())

    def with_extras(self, **extras) -> "Track":
        """A copy with these per-frame extras added (or replaced)."""
        return replace(self, extras={**self.extras, **extras})

    # ------------------------------------------------------------ files
    @classmethod
    def load(cls, path, require: Sequence[str] = TRACK_ARRAYS, what: str = "track") -> "Track":
        """Read and validate a track `.npz`, a ground truth or a P file (the module docstring).

        Args:
            require: the arrays that must be present (a fapclone-track file needs all of
                TRACK_ARRAYS whatever this says).
            what: the kind of file, for the messages ("track", "ground truth", "params").
        Raises:
            TrackError naming the file.
        """
        p = Path(path)
        data = read_npz(p, what, TrackError)
        meta: dict[str, Any] = {}
        if "meta" in data:
            try:
                meta = json.loads(str(data["meta"]))
            except (ValueError, TypeError):
                raise TrackError(f"{path}: corrupted {what} metadata") from None
            if not isinstance(meta, dict):
                raise TrackError(f"{path}: corrupted {what} metadata")
        if "format" in meta or "status_names" in meta:
            if meta.get("format") != TRACK_FORMAT:
                raise TrackError(f"{path}: not a fapclone track (format {meta.get('format')!r})")
            if meta.get("version") != TRACK_VERSION:
                raise TrackError(f"{path}: unsupported track version {meta.get('version')!r}")
            names = meta.get("status_names", list(STATUS_NAMES))
            if names != list(STATUS_NAMES):
                raise TrackError(f"{path}: status names {names!r} are not {list(STATUS_NAMES)!r}")
            require = TRACK_ARRAYS
        missing = [k for k in require if k not in data]
        if missing:
            raise TrackError(f"{path}: {what} lacks {', '.join(missing)}")
        views = meta.get("views", [])
        names = meta.get("param_names", [])
        extras = {k: data[k] for k in _FILE_EXTRAS if k in data}
        phones = ()
        if "phones" in data and "phone_frames" in data:
            labels = np.asarray(data["phones"]).reshape(-1)
            spans = numeric_array(data["phone_frames"], f"{path}: phone_frames", TrackError)
            if spans.shape != (len(labels), 2) or not np.all(np.isfinite(spans)) or np.abs(spans).max(initial=0) > 2 ** 31:
                raise TrackError(f"{path}: phone_frames must be ({len(labels)}, 2) frame numbers, got {spans.shape}")
            phones = tuple((str(lab), int(a), int(b)) for lab, (a, b) in zip(labels, spans))
        return cls(P=data["P"], rotation=data.get("rotation"), translation=data.get("translation"),
                   status=data.get("status"), residual=data.get("residual"), iterations=data.get("iterations"),
                   fps=data.get("fps", 25.0), clone=str(meta.get("clone", "")),
                   views=[str(v) for v in views] if isinstance(views, list) else [],
                   param_names=[str(v) for v in names] if isinstance(names, list) else [],
                   extras=extras, phones=phones, source=str(path))

    def save(self, path, csv=None) -> Path:
        """Write the track `.npz` (and optionally a CSV, one row per frame: frame, status,
        residual, iterations, P names…, rx ry rz, tx ty tz), both published together
        (`render.files.Outputs`): after an error neither is created or changed."""
        if not self.has_pose:
            raise TrackError(f"{path}: a track file needs the rotation and translation of every frame")
        meta = {"format": TRACK_FORMAT, "version": TRACK_VERSION, "clone": self.clone,
                "views": list(self.views), "status_names": list(STATUS_NAMES),
                "param_names": list(self.param_names)}
        arrays = {k: getattr(self, k) for k in TRACK_ARRAYS}
        arrays.update({k: self.extras[k] for k in _SAVED_EXTRAS if k in self.extras})
        arrays["fps"] = np.float64(self.fps)
        arrays["meta"] = np.array(json.dumps(meta))
        path = Path(path)
        with Outputs() as out:
            out.write(path, lambda f: np.savez_compressed(f, **arrays))
            if csv is not None:
                out.write(Path(csv), lambda f: f.write(self.csv_text()))
        return path

    def csv_text(self) -> bytes:
        """The CSV form: frame, status (name), residual, iterations, P names…, rx ry rz, tx ty tz."""
        buf = io.StringIO()
        w = csv_module.writer(buf)
        names = list(self.param_names or [f"P{i + 1}" for i in range(self.n_params)])
        w.writerow(["frame", "status", "residual", "iterations", *names, "rx", "ry", "rz", "tx", "ty", "tz"])
        for n in range(self.n_frames):
            w.writerow([n, Status(int(self.status[n])).label, f"{self.residual[n]:.6g}", int(self.iterations[n]),
                        *(f"{v:.6g}" for v in self.P[n]), *(f"{v:.8g}" for v in self.rotation[n]),
                        *(f"{v:.6g}" for v in self.translation[n])])
        return buf.getvalue().encode()

    @classmethod
    def of(cls, track, what: str = "track", require: Sequence[str] = TRACK_ARRAYS) -> "Track":
        """A Track from a Track (itself), a file path (`load`) or a mapping of the same names
        (validated like any other)."""
        if isinstance(track, Track):
            return track
        if isinstance(track, (str, Path)):
            return cls.load(track, require=require, what=what)
        if isinstance(track, TrackRun):
            return track.track
        if isinstance(track, Mapping):
            d = dict(track)
            missing = [k for k in require if k not in d]
            if missing:
                raise TrackError(f"{what} lacks {', '.join(missing)}")
            known = {"P", "rotation", "translation", "status", "residual", "iterations", "fps", "clone",
                     "views", "param_names"}
            kw = {k: d[k] for k in known if k in d}
            extras = {k: d[k] for k in ("landmark_nme", "landmarks", "blackout", "gain") if k in d}
            return cls(**kw, extras=extras)
        raise TrackError(f"{what} must be a Track, a track file or a mapping of its arrays")


@dataclass(frozen=True)
class TrackStats:
    """What a tracking run measured (`track_videos`), beside the `Track`.

    Attributes:
        seconds, cpu_seconds: wall and CPU time of the loop (decoding included).
        first_frame_seconds, first_frame_cpu_seconds: opening the videos and the first frame's
            initialisation.
        tracking_fps, tracking_fps_cpu: frames per wall-clock / CPU second of the loop (CPU: the
            speed on an unshared machine).
        steady_fps, steady_fps_cpu: the same over the frames after the first (0 with one frame).
        retried_frames: frames that asked for second opinions.
        fit_sizes: per view the (width, height) the photometric fit ran at, at the last (re)start.
        multi_face_frames: frames where view 0 showed several faces (the largest was tracked).
        loop_thread_cpu_seconds: CPU time of the thread that ran the loop (with the detection
            pipeline: the fit; `cpu_seconds` − this is the other threads': decoding and detection).
        pipeline: with the detection pipeline, its overlap (`tracker.landmarks.detect.AheadTimings`:
            the detection thread busy and blocked, the fit starved, wall seconds), else None.
    """

    seconds: float
    cpu_seconds: float
    first_frame_seconds: float
    first_frame_cpu_seconds: float
    tracking_fps: float
    tracking_fps_cpu: float
    steady_fps: float
    steady_fps_cpu: float
    retried_frames: int = 0
    fit_sizes: tuple[tuple[int, int], ...] = ()
    multi_face_frames: int = 0
    loop_thread_cpu_seconds: float = 0.0
    pipeline: Any = None


@dataclass(frozen=True, eq=False)
class TrackRun:
    """`track_videos`' result: the track, what the run measured, and one-line warnings."""

    track: Track
    stats: TrackStats
    warnings: tuple[str, ...] = ()


@dataclass(frozen=True)
class FrameResult:
    """One frame of a sequence tracker.

    Attributes:
        state: the frame's `tracker.tracking.fit.State` (held from the last good frame when lost).
        fit: the frame's `FitResult`, or None when nothing was fitted (no face).
        status: its `Status`.
        landmarks: view 0's (478, 3) detector landmarks, or None (no face, or no landmarks used).
        landmark_nme: the fitted feature points' error over the inter-ocular distance (NaN: none).
        flags: the frame's FRAME_FLAGS (name → bool), for the trackers that report them.
    """

    state: Any
    fit: Any
    status: Status
    landmarks: np.ndarray | None = None
    landmark_nme: float = float("nan")
    flags: Mapping[str, bool] = field(default_factory=dict)

    @property
    def residual(self) -> float:
        """The fit's residual (NaN without a fit)."""
        return float("nan") if self.fit is None else float(self.fit.residual)

    @property
    def iterations(self) -> int:
        """The fit's LM iterations (0 without a fit)."""
        return 0 if self.fit is None else int(self.fit.iterations)


@runtime_checkable
class SequenceTracker(Protocol):
    """What `track_videos` needs of a tracker.

    Attributes:
        uses_landmarks: whether `step` detects face landmarks (its results carry them).
        retried: frames that asked for second opinions so far.
        multi_face_frames: frames where view 0 showed several faces so far.
        fit_cameras: the cameras the photometric fit runs with now (their sizes: `fit_sizes`).
    """

    uses_landmarks: bool

    @property
    def retried(self) -> int: ...

    @property
    def multi_face_frames(self) -> int: ...

    @property
    def fit_cameras(self) -> list: ...

    def step(self, images) -> FrameResult:
        """Track one frame of V images ((H, W, 3) BGR uint8)."""
        ...
