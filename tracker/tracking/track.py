"""Tracking a sequence: the per-frame solver (`tracker.tracking.fit`) run over synchronised videos.

Per frame (streamed from `tracker.rig.video.open_views`: memory does not grow with the length):

1. predict the state from the last two frames (constant velocity) and fit from there, with the
   temporal term pulling towards the prediction (`Fitter.fit`);
2. check the fit: the face is *lost* when too few samples are visible or the image has no contrast
   over the face (black frames); the fit has *failed* when its residual jumps above
   `jump` × the running median of recent good frames, or it diverged (non-finite, a pose far from the
   prediction, P far outside the clone's ranges);
3. on failure, re-initialise: a coarse search at the top pyramid level around the last good state,
   then a full fit; the better of the two fits is kept.

The first frame starts from `--init-pose` when given, else from a rough pose (`fit.rough_state`:
the face upright, facing camera 0, where the optical axes meet) refined by a coarse grid search over
translations at the top pyramid level, then Levenberg–Marquardt from the best candidates.

Status per frame: 0 `ok` (tracked), 1 `init` (initialised or re-initialised), 2 `lost` (no face:
the state is held from the last good frame — lost frames before the first tracked one take its
state —, or the fit stayed bad after re-initialisation), 3 `flagged` (real video: the fit
disagrees with the face landmarks or fits far worse than the clip's median; tracker.tracking.real).

Track file (`save_track`): `.npz` with `P` (F, p), `rotation` (F, 3) axis-angle model → world
(continuous in time), `translation` (F, 3) mm, `residual` (F,) robust RMS grey-level residual,
`iterations` (F,), `status` (F,) int8, `fps` (), and `meta` (JSON: clone name, views, status names,
options); optional CSV with one row per frame.
"""
from __future__ import annotations

import contextlib
import csv as csv_module
import io
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from render.camera import Camera, so3_log, so3_log_continuous
from render.clone import Clone
from render.files import SEQUENCE_BOUNDS, Outputs, numeric_array, positive_number, read_npz
from render.errors import FapcloneError

from tracker.tracking.fit import FitOptions, Fitter, State, predict, rough_state

STATUS_OK, STATUS_INIT, STATUS_LOST, STATUS_FLAGGED = 0, 1, 2, 3
STATUS_NAMES = ("ok", "init", "lost", "flagged")
TRACK_FORMAT = "fapclone-track"
TRACK_VERSION = 1


class TrackError(FapcloneError):
    """Invalid tracking input or track file."""


@dataclass(frozen=True)
class TrackOptions:
    """Sequence-level settings.

    Attributes:
        fit: the per-frame solver's options.
        init_pose: optional (6,) first-frame rotation (axis-angle, 3) + translation (mm, 3).
        init_P: optional (p,) first-frame P (default neutral).
        velocity_damping: factor on the constant-velocity prediction (1 = full velocity).
        jump: residual above jump × the running median = failure.
        retry, retry_hard: residual above retry × the running median: the frame is refitted from
            zero velocity; still above retry_hard ×: with the re-initialisation iterations, then
            from the capture viseme of lowest cost (until one is under it); the best fit is kept.
        min_contrast: grey-level std over the visible samples under which the face is lost.
        max_translation_step, max_rotation_step_deg: pose change from the prediction above which
            the fit diverged.
        search_translation_mm: half-width of the first-frame translation search (x, y; z with
            two or more views).
        reinit_translation_mm: half-width of the re-initialisation search.
        init_iterations: LM iterations per level when (re)initialising.
        landmarks: "auto" (real video: on unless the calibration was written by `fapclone synth`),
            "on" or "off": MediaPipe face landmarks initialise, pull and check the fit of a clone
            built from video, and check the fit of any other clone (tracker.tracking.real).
        landmarker: the landmarker model file (tracker.landmarks.detect.resolve_model).
        landmark_weight: weight of the landmark term in the photometric cost, for clones built from
            video (0: initialise and check only, as always for other clones).
        landmark_sigma: landmark noise, fraction of the inter-ocular distance.
        fit_iod_px: clones built from video: each view is fitted photometrically at the largest
            power-of-two reduction of its frames that keeps the inter-ocular distance (outer eye
            corners) at least this many pixels, chosen when the track (re)starts (0: full
            resolution). 60 keeps GRID's 360×288 clips (65–77 px) at full resolution and fits a
            1080p one at 480×270.
        flag_nme: feature-point error over the inter-ocular distance above which a frame is flagged.
        flag_nme_ratio: clones built from video: a frame is also flagged when its feature-point
            error is above this × the median of the previous 75 frames' (`real.FLAG_NME_WINDOW`;
            GRID's clean clips peak at 2.45 ×; a mouth hidden by a skin-coloured patch gives 3–4 ×).
        flag_residual: photometric residual above this × the clip's median: flagged.
        pipeline: with landmarks, detection runs ahead of the fit in a thread
            (`tracker.landmarks.detect.DetectAhead`); False: detect, then fit, frame by frame.
        mismatch_nme: median feature-point error (over the inter-ocular distance) above which the
            clone is reported not to match the face in the video (a clone built from the speaker
            scores about 0.005 on GRID; `default`, whose photometric fit leaves a real face,
            1.1–1.3).
    """

    fit: FitOptions = field(default_factory=FitOptions)
    init_pose: tuple[float, ...] | None = None
    init_P: tuple[float, ...] | None = None
    velocity_damping: float = 0.9
    jump: float = 2.0
    retry: float = 1.1
    retry_hard: float = 1.25
    min_contrast: float = 0.02
    max_translation_step: float = 25.0
    max_rotation_step_deg: float = 12.0
    search_translation_mm: float = 16.0
    reinit_translation_mm: float = 8.0
    init_iterations: int = 8
    landmarks: str = "auto"
    landmarker: str | None = None
    landmark_weight: float = 1.0
    landmark_sigma: float = 0.01
    fit_iod_px: float = 60.0
    flag_nme: float = 0.05
    flag_nme_ratio: float = 3.0
    flag_residual: float = 3.0
    mismatch_nme: float = 0.015
    pipeline: bool = True


def diverged(clone: Clone, s: State, pred: State | None, opt: TrackOptions) -> bool:
    """A fit that cannot be right: non-finite, P half a range beyond the clone's ranges, or (with a
    prediction) a pose step above `max_translation_step` / `max_rotation_step_deg`."""
    if not (np.all(np.isfinite(s.P)) and np.all(np.isfinite(s.t)) and np.all(np.isfinite(s.R))):
        return True
    lo, hi = clone.param_ranges[:, 0], clone.param_ranges[:, 1]
    span = hi - lo
    if np.any(s.P < lo - 0.5 * span) or np.any(s.P > hi + 0.5 * span):
        return True
    if pred is None:
        return False
    dr = np.degrees(np.linalg.norm(so3_log(s.R @ pred.R.T)))
    return bool(np.linalg.norm(s.t - pred.t) > opt.max_translation_step or dr > opt.max_rotation_step_deg)


# ------------------------------------------------------------ initialisation
class Tracker:
    """The sequence loop's state machine, frame by frame (see the module docstring).

    Args:
        clone, cameras: the clone and its V calibrated views.
        options: TrackOptions.
    """

    def __init__(self, clone: Clone, cameras, options: TrackOptions | None = None):
        self.clone = clone
        self.cameras = list(cameras)
        self.opt = options or TrackOptions()
        self.fitter = Fitter(clone, self.cameras, self.opt.fit)
        self.prev: State | None = None     # last good state
        self.prev2: State | None = None    # the one before (velocity)
        self.residuals: list[float] = []   # recent good residuals
        self.need_init = True
        self.retried = 0                   # frames that asked for second opinions
        self.wins = [0, 0, 0]              # which second opinion was kept

    # -- pieces
    def _pyramid(self, images, masks=None):
        return self.fitter.pyramid(images, self.fitter.n_levels, masks)

    def _search(self, pyr, around: State, half: float, depth_factors=None) -> State:
        """Grid search of translations at the top pyramid level, then LM there from the best 3 (6 with
        one view).

        x, y offsets in ±half; z in {−half, 0, half}, or with `depth_factors` (one view) the face
        moved along camera 0's ray by those factors of its distance.
        """
        top = len(pyr) - 1
        steps = np.array([-1.0, -0.5, 0.0, 0.5, 1.0]) * half if half > 0 else np.zeros(1)
        c0 = self.cameras[0].center
        if depth_factors is None:
            zs = [around.t + [0, 0, dz] for dz in (np.array([-1.0, 0.0, 1.0]) * half if half > 0 else [0.0])]
        else:
            zs = [c0 + f * (around.t - c0) for f in depth_factors]
        cands = []
        for tz in zs:
            for dy in steps:
                for dx in steps:
                    s = State(around.P.copy(), around.R.copy(), tz + self.cameras[0].R.T @ [dx, dy, 0.0])
                    c, n = self.fitter.cost(pyr, s, top)
                    cands.append((c, s))
        cands.sort(key=lambda cs: cs[0])
        best = None
        its = self.opt.init_iterations
        for c, s in cands[:3 if depth_factors is None else 6]:    # one view: depth is ambiguous
            if not np.isfinite(c):
                continue
            r = self.fitter.fit(pyr, s, None, levels=[top], iterations=[its])
            c2, _ = self.fitter.cost(pyr, r.state, top)
            if best is None or c2 < best[0]:
                best = (c2, r.state)
        return around if best is None else best[1]

    def _full_fit(self, pyr, start: State, prediction: State | None = None):
        L = len(pyr)
        its = [self.opt.init_iterations] * L
        return self.fitter.fit(pyr, start, prediction, levels=list(range(L - 1, -1, -1)), iterations=its)

    def initialise(self, pyr, around: State | None = None):
        """(Re)initialisation fit. First frame: from `init_pose`, else a search around the rough
        state. Later (after a failure): a full fit from `around` (the last good state); when that
        fit is not good, one from the capture viseme that suits the images best at `around`'s pose,
        then one after a translation search around it; the lowest residual is kept."""
        mono = len(self.cameras) == 1
        if around is None:
            if self.opt.init_pose is not None:
                pose = np.asarray(self.opt.init_pose, np.float64).reshape(-1)
                P0 = np.zeros(self.clone.n_params) if self.opt.init_P is None else np.asarray(self.opt.init_P)
                return self._full_fit(pyr, State.from_pose(P0, pose[:3], pose[3:6]))
            start = self._search(pyr, rough_state(self.clone, self.cameras), self.opt.search_translation_mm,
                                 (0.75, 0.85, 0.93, 1.0, 1.07, 1.15, 1.3) if mono else None)
            return self._full_fit(pyr, start)
        res = self._full_fit(pyr, around)
        for start in (lambda: self._viseme_start(pyr, around),
                      lambda: self._search(pyr, around, self.opt.reinit_translation_mm)):
            if not self._lost(res) and not self._jumped(res):
                break
            alt = self._full_fit(pyr, start())
            if alt.residual < res.residual or not np.isfinite(res.residual):
                res = alt
        return res

    # -- checks
    def _lost(self, res) -> bool:
        return (res.samples < self.opt.fit.min_samples or res.contrast < self.opt.min_contrast
                or not np.isfinite(res.residual))

    def _diverged(self, res, pred: State) -> bool:
        return diverged(self.clone, res.state, pred, self.opt)

    def _jumped(self, res) -> bool:
        if not self.residuals:
            return False
        return res.residual > self.opt.jump * float(np.median(self.residuals[-25:]))

    # -- one frame
    def step(self, images, masks=None):
        """Track one frame of V images ((H, W, 3) BGR uint8), optionally with per-view sample masks
        (`Fitter.pyramid`). Returns (State, FitResult | None, status)."""
        pyr = self._pyramid(images, masks)
        if self.need_init:
            res = self.initialise(pyr, self.prev)
            if self._lost(res) or (self.prev is not None and self._jumped(res)):
                return self._hold(res)
            return self._accept(res, STATUS_INIT, reset_velocity=True)
        pred = predict(self.prev, self.prev2, self.opt.velocity_damping)
        res = self.fitter.fit(pyr, pred, pred, levels=list(range(self.fitter.n_levels - 1, -1, -1)))
        if self._lost(res):
            return self._hold(res)
        if self._diverged(res, pred) or self._jumped(res):
            alt = self.initialise(pyr, self.prev)
            if not self._lost(alt) and (alt.residual < res.residual or self._diverged(res, pred)):
                res = alt
            if self._lost(res) or self._jumped(res) or self._diverged(res, pred):
                return self._hold(res)
            return self._accept(res, STATUS_INIT, reset_velocity=True)
        if self._suspect(res):
            self.retried += 1
            # second opinions: from zero velocity, with more iterations, from the best capture viseme
            levels = list(range(self.fitter.n_levels - 1, -1, -1))
            for k, make in enumerate((lambda: self.fitter.fit(pyr, self.prev, pred, levels=levels),
                                      lambda: self._full_fit(pyr, pred, pred),
                                      lambda: self._full_fit(pyr, self._viseme_start(pyr, pred), pred))):
                alt = make()
                if not self._lost(alt) and not self._diverged(alt, pred) and alt.residual < res.residual:
                    res = alt
                    self.wins[k] += 1
                if not self._suspect(res, self.opt.retry_hard if k < 2 else self.opt.retry):
                    break
        return self._accept(res, STATUS_OK)

    def _viseme_start(self, pyr, pose: State) -> State:
        """`pose` with P replaced by the clone's capture viseme (or neutral) of lowest cost at the
        top pyramid level (samples of one visibility pass at `pose`, shared by the candidates)."""
        p = self.clone.n_params
        cands = [np.zeros(p)] + [np.asarray(v, np.float64) for v in (self.clone.info.get("visemes") or {}).values()]
        cands = [P for P in cands if P.shape == (p,) and np.all(np.isfinite(P))]
        top = len(pyr) - 1
        level = self.fitter.level(top, self.fitter.stride_of(top))
        samples = self.fitter.samples(level, pose, pyr.masks[top])
        costs = []
        for P in cands:
            ev = self.fitter.evaluate(level, pyr[top], samples, State(P, pose.R, pose.t), scale=0.05, jacobian=False)
            costs.append(ev.cost / max(ev.n, 1))
        return State(cands[int(np.argmin(costs))].copy(), pose.R.copy(), pose.t.copy())

    def _suspect(self, res, factor: float | None = None) -> bool:
        f = self.opt.retry if factor is None else factor
        return bool(self.residuals) and res.residual > f * float(np.median(self.residuals[-25:]))

    def _accept(self, res, status, reset_velocity=False):
        self.prev2 = None if reset_velocity else self.prev
        self.prev = res.state
        self.residuals.append(res.residual)
        self.need_init = False
        return res.state, res, status

    def _hold(self, res):
        self.need_init = True
        self.prev2 = None
        held = self.prev if self.prev is not None else res.state
        return held.copy(), res, STATUS_LOST


# ------------------------------------------------------------------ sequence
def _cameras_of(cameras):
    """A list of Cameras from a calibration path, a Calibration or a list of Cameras."""
    from tracker.rig.calibration import Calibration, read_calibration

    if isinstance(cameras, (str, Path)):
        cameras = read_calibration(cameras)
    if isinstance(cameras, Calibration):
        return cameras
    cams = list(cameras)
    if not cams or not all(isinstance(c, Camera) for c in cams):
        raise TrackError("cameras must be a calibration file, a Calibration or a list of Cameras")
    return cams


def check_clone_matches(clone: Clone, calibration) -> None:
    """TrackError when a calibration made for a synthetic recording names another clone."""
    info = getattr(calibration, "info", None) or {}
    want = info.get("clone")
    if want and want != clone.name:
        raise TrackError(f"clone {clone.name!r} does not match the recording (its calibration was made "
                         f"for clone {want!r})")


def uses_landmarks(options: TrackOptions, calibration) -> bool:
    """Whether a sequence is tracked with landmarks (TrackOptions.landmarks)."""
    if options.landmarks not in ("auto", "on", "off"):
        raise TrackError(f"landmarks must be auto, on or off, got {options.landmarks!r}")
    if options.landmarks != "auto":
        return options.landmarks == "on"
    info = getattr(calibration, "info", None) or {}
    return not info.get("clone")                 # synthetic recordings name their clone


def track_videos(clone: Clone, cameras, video_paths, options: TrackOptions | None = None,
                 on_frame=None) -> dict:
    """Track a clone in synchronised videos.

    Args:
        clone: the clone.
        cameras: calibration file path, Calibration or list of V Cameras (V views, mirror views
            included, from the videos in order).
        video_paths: N video files / image globs (one per calibration source).
        options: TrackOptions.
        on_frame: optional callable(done, total) after each frame (total None when unknown).
    Returns:
        dict: P (F, p), rotation (F, 3), translation (F, 3), residual (F,), iterations (F,) int32,
        status (F,) int8, fps (the videos' frame rate), seconds (wall time of the loop),
        tracking_fps (frames per wall-clock second of the loop, decoding included), cpu_seconds and
        tracking_fps_cpu (the same per CPU second of this process: the speed on an unshared
        machine), first_frame_seconds / first_frame_cpu_seconds (opening the videos and the first
        frame's initialisation), steady_fps / steady_fps_cpu (the frames after the first),
        retried_frames (frames that asked for second opinions), clone (name), views, param_names,
        fit_sizes (per view the (width, height) the photometric fit ran at, at the last (re)start:
        the full frames, or for clones built from video their `fit_iod_px` reduction);
        with landmarks also landmark_nme (F,) (NaN without a face), landmarks (F, 478, 3) of view 0
        (NaN without a face) and warnings (one-line strings).
    Raises:
        TrackError / VideoError / CalibrationError on bad input (before any output is made).
    """
    from tracker.rig.video import open_views

    if not isinstance(clone, Clone):
        raise TrackError("track_videos needs a Clone")
    options = options or TrackOptions()
    cal = _cameras_of(cameras)
    check_clone_matches(clone, cal)
    paths = [str(p) for p in ([video_paths] if isinstance(video_paths, (str, Path)) else video_paths)]
    rows = {k: [] for k in ("P", "rotation", "translation", "residual", "iterations", "status")}
    t0, c0 = time.perf_counter(), time.process_time()
    landmarker = None
    if uses_landmarks(options, cal):
        from tracker.landmarks.detect import Landmarker, LandmarkError
        try:
            landmarker = Landmarker(options.landmarker)
        except LandmarkError as e:
            if options.landmarks != "auto":
                raise
            raise LandmarkError(f"{e} (or track without landmarks: --landmarks off)") from None
    with contextlib.ExitStack() as stack:
        mv = stack.enter_context(open_views(paths, cal))
        if landmarker is not None:
            stack.enter_context(landmarker)
        cams = list(mv.cameras)
        source = mv
        if landmarker is not None:
            from tracker.landmarks.detect import DetectAhead
            from tracker.tracking.landmark_fit import landmark_vertices
            from tracker.tracking.real import CheckedTracker, LandmarkTracker
            own = landmark_vertices(clone) is not None
            if options.pipeline:       # detection runs ahead of the fit in a thread (docs/real_video.md)
                source = landmarker = stack.enter_context(
                    DetectAhead(mv, landmarker, range(len(cams)) if own else (0,), fps=mv.fps))
            if own:
                tracker = LandmarkTracker(clone, cams, options, landmarker, fps=mv.fps)
            else:
                tracker = CheckedTracker(Tracker(clone, cams, options), landmarker, fps=mv.fps)
        else:
            tracker = Tracker(clone, cams, options)
        total = mv.frame_count if mv.frame_count and mv.frame_count > 0 else None
        for images in source:
            state, res, status = tracker.step(images)
            if not rows["P"]:
                t1, c1 = time.perf_counter(), time.process_time()        # the first frame is done
            rows["P"].append(state.P)
            rows["rotation"].append(state.R)
            rows["translation"].append(state.t)
            rows["residual"].append(np.nan if res is None else res.residual)
            rows["iterations"].append(0 if res is None else res.iterations)
            rows["status"].append(status)
            if on_frame is not None:
                on_frame(len(rows["P"]), total)
        fps = mv.fps
    t2, c2 = time.perf_counter(), time.process_time()
    spent, cpu = t2 - t0, c2 - c0
    if not rows["P"]:
        raise TrackError("the videos have no frames")
    F = len(rows["P"])
    _hold_leading_lost(rows)
    steady, steady_cpu = (F - 1) / max(t2 - t1, 1e-9), (F - 1) / max(c2 - c1, 1e-9)
    extra = {}
    if landmarker is not None and all(lm is None for lm in tracker.landmarks):
        raise TrackError(f"{paths[0]}: no face found in any of its {F} frames")
    if landmarker is not None:
        nan = np.full((478, 3), np.nan, np.float32)
        extra = {"landmark_nme": np.array(tracker.nme, np.float64),
                 "landmarks": np.stack([nan if lm is None else lm for lm in tracker.landmarks])}
        extra["warnings"] = _landmark_warnings(clone, extra["landmark_nme"], np.array(rows["status"]), options)
        if tracker.multi_face_frames:
            extra["warnings"].insert(0, f"several faces in {tracker.multi_face_frames} frame(s): the largest was tracked")
    return {**extra, "P": np.array(rows["P"]), "rotation": so3_log_continuous(np.array(rows["rotation"])),
            "translation": np.array(rows["translation"]), "residual": np.array(rows["residual"], np.float64),
            "iterations": np.array(rows["iterations"], np.int32), "status": np.array(rows["status"], np.int8),
            "fps": float(fps), "seconds": spent, "tracking_fps": F / spent if spent > 0 else 0.0,
            "cpu_seconds": cpu, "tracking_fps_cpu": F / cpu if cpu > 0 else 0.0, "retried_frames": tracker.retried,
            "first_frame_seconds": t1 - t0, "first_frame_cpu_seconds": c1 - c0,
            "steady_fps": steady if F > 1 else 0.0, "steady_fps_cpu": steady_cpu if F > 1 else 0.0,
            "clone": clone.name, "views": [c.name for c in cams], "param_names": list(clone.param_names),
            "fit_sizes": [list(c.size) for c in getattr(tracker, "fitter", tracker).cameras]}


def _hold_leading_lost(rows: dict) -> None:
    """Lost frames before the first tracked one have no state to hold: give them the first
    tracked frame's (P, pose), as a lost frame later holds the last good one."""
    status = rows["status"]
    first = next((n for n, s in enumerate(status) if s != STATUS_LOST), None)
    if not first:
        return
    for k in ("P", "rotation", "translation"):
        rows[k][:first] = [rows[k][first]] * first


def _landmark_warnings(clone: Clone, nme: np.ndarray, status: np.ndarray, options: TrackOptions) -> list[str]:
    """One-line warnings of a landmark-guided track: frames without a face, flagged frames, and a
    clone that does not match the face."""
    out = []
    missing = int(np.isnan(nme).sum())
    if missing:
        out.append(f"no face found in {missing} of {len(nme)} frames")
    flagged = int((status == STATUS_FLAGGED).sum())
    if flagged:
        out.append(f"{flagged} of {len(nme)} frames flagged (fit disagrees with the landmarks or fits far "
                   f"worse than the clip's median)")
    if np.isfinite(nme).any():
        med = float(np.nanmedian(nme))
        if med > options.mismatch_nme:
            out.append(f"clone {clone.name!r} does not match the face in the video (median feature-point "
                       f"error {100 * med:.1f}% of the inter-ocular distance, over {100 * options.mismatch_nme:.1f}%"
                       f"): build the speaker's own clone with `fapclone clone from-video`")
    return out


# ---------------------------------------------------------------- track files
_ARRAYS = ("P", "rotation", "translation", "residual", "iterations", "status")


def save_track(path, track: dict, csv=None) -> Path:
    """Write a track `.npz` (and optionally a CSV, one row per frame), both published together
    (`render.files.Outputs`): after an error neither is created or changed.

    Args:
        path: output .npz.
        track: `track_videos`' dict (P, rotation, translation, residual, iterations, status, fps, ...).
        csv: optional CSV path: frame, status, residual, iterations, P names…, rx ry rz, tx ty tz.
    """
    t = _check_track(track, str(path))
    meta = {"format": TRACK_FORMAT, "version": TRACK_VERSION, "clone": track.get("clone", ""),
            "views": list(track.get("views", [])), "status_names": list(STATUS_NAMES),
            "param_names": list(track.get("param_names", []))}
    arrays = {k: t[k] for k in _ARRAYS}
    if "landmark_nme" in track:
        nme = np.asarray(track["landmark_nme"], np.float64)
        if nme.shape != t["status"].shape:
            raise TrackError(f"{path}: landmark_nme must be ({len(t['status'])},), got {nme.shape}")
        arrays["landmark_nme"] = nme
    arrays["fps"] = np.float64(track.get("fps", 25.0))
    arrays["meta"] = np.array(json.dumps(meta))
    path = Path(path)
    with Outputs() as out:
        out.write(path, lambda f: np.savez_compressed(f, **arrays))
        if csv is not None:
            out.write(Path(csv), lambda f: f.write(_csv_text(track, t)))
    return path


def _csv_text(track: dict, t: dict) -> bytes:
    """The CSV form of a checked track: frame, status, residual, iterations, P names…, rx ry rz, tx ty tz."""
    buf = io.StringIO()
    w = csv_module.writer(buf)
    p = t["P"].shape[1]
    names = list(track.get("param_names") or [f"P{i + 1}" for i in range(p)])
    w.writerow(["frame", "status", "residual", "iterations", *names, "rx", "ry", "rz", "tx", "ty", "tz"])
    for n in range(len(t["P"])):
        w.writerow([n, STATUS_NAMES[int(t["status"][n])], f"{t['residual'][n]:.6g}", int(t["iterations"][n]),
                    *(f"{v:.6g}" for v in t["P"][n]), *(f"{v:.8g}" for v in t["rotation"][n]),
                    *(f"{v:.6g}" for v in t["translation"][n])])
    return buf.getvalue().encode()


def _check_track(track: dict, where: str) -> dict:
    missing = [k for k in _ARRAYS if k not in track]
    if missing:
        raise TrackError(f"{where}: track lacks {', '.join(missing)}")
    P = numeric_array(track["P"], f"{where}: P", TrackError)
    if P.ndim != 2 or len(P) == 0:
        raise TrackError(f"{where}: P must be (F, p) with F > 0, got {P.shape}")
    F = len(P)
    out = {"P": P}
    for k, shape in (("rotation", (F, 3)), ("translation", (F, 3)), ("residual", (F,)),
                     ("iterations", (F,)), ("status", (F,))):
        a = numeric_array(track[k], f"{where}: {k}", TrackError)
        if a.shape != shape:
            raise TrackError(f"{where}: {k} must be {shape}, got {a.shape}")
        out[k] = a
    for k in ("P", "rotation", "translation"):
        if not np.all(np.isfinite(out[k])):
            raise TrackError(f"{where}: {k} contains NaN or infinite values")
        if np.abs(out[k]).max() > SEQUENCE_BOUNDS[k]:
            raise TrackError(f"{where}: {k} has values beyond ±{SEQUENCE_BOUNDS[k]:g}")
    out["iterations"] = out["iterations"].astype(np.int32)
    out["status"] = out["status"].astype(np.int8)
    if np.any((out["status"] < 0) | (out["status"] >= len(STATUS_NAMES))):
        raise TrackError(f"{where}: status values must be 0..{len(STATUS_NAMES) - 1}")
    out["residual"] = out["residual"].astype(np.float64)
    return out


def load_track(path) -> dict:
    """Read and validate a track `.npz` → dict (the arrays, fps, clone, views, status_names)."""
    p = Path(path)
    data = read_npz(p, "track", TrackError)
    meta = {}
    if "meta" in data:
        try:
            meta = json.loads(str(data["meta"]))
        except (ValueError, TypeError):
            raise TrackError(f"{path}: corrupted track metadata") from None
        if not isinstance(meta, dict) or meta.get("format") != TRACK_FORMAT:
            raise TrackError(f"{path}: not a fapclone track (format "
                             f"{meta.get('format') if isinstance(meta, dict) else None!r})")
        if meta.get("version") != TRACK_VERSION:
            raise TrackError(f"{path}: unsupported track version {meta.get('version')!r}")
    out = _check_track(data, str(path))
    out["fps"] = positive_number(data.get("fps", 25.0), f"{path}: fps", TrackError)
    views = meta.get("views", [])
    out["clone"] = str(meta.get("clone", ""))
    out["views"] = [str(v) for v in views] if isinstance(views, list) else []
    out["status_names"] = list(STATUS_NAMES)
    if "landmark_nme" in data:
        nme = numeric_array(data["landmark_nme"], f"{path}: landmark_nme", TrackError).astype(np.float64)
        if nme.shape != out["status"].shape:
            raise TrackError(f"{path}: landmark_nme must be ({len(out['status'])},), got {nme.shape}")
        out["landmark_nme"] = nme
    return out
