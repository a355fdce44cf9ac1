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

Status per frame (`tracker.tracking.status.Status`): OK (tracked), INIT (initialised or
re-initialised), LOST (no face: the state is held from the last good frame — lost frames before
the first tracked one take its state —, or the fit stayed bad after re-initialisation), FLAGGED
(real video: the fit disagrees with the face landmarks or fits far worse than the clip's median;
tracker.tracking.real).

Result: `track_videos` returns a `TrackRun` (tracker.tracking.sequence): the `Track` (P, pose,
status, residual, … and per-frame extras), its `TrackStats` (timings) and warnings. Track file:
`Track.save` / `Track.load` (`save_track` / `load_track`), format in tracker.tracking.sequence.
"""
from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from render.camera import Camera, so3_log_continuous
from render.clone import Clone

from tracker.landmarks.detect import DetectAhead, LandmarkError, Landmarker
from tracker.limits import parameter_error
from tracker.rig.calibration import Calibration, read_calibration
from tracker.rig.video import open_views
from tracker.tracking.evidence import face_lost
from tracker.tracking.fit import FitOptions, Fitter, State, diverged, predict, rough_state
from tracker.tracking.sequence import (FRAME_FLAGS, TRACK_FORMAT, TRACK_VERSION, FrameResult, SequenceTracker, Track,
                                       TrackError, TrackRun, TrackStats)
from tracker.tracking.landmark_fit import landmark_vertices
from tracker.tracking.real import CheckedTracker, LandmarkTracker
from tracker.tracking.status import STATUS_NAMES, Status

__all__ = ["Tracker", "TrackOptions", "track_videos", "make_tracker", "save_track", "load_track", "diverged",
           "check_clone_matches", "uses_landmarks", "Track", "TrackRun", "TrackStats", "TrackError", "FrameResult",
           "SequenceTracker", "Status", "STATUS_NAMES", "TRACK_FORMAT", "TRACK_VERSION"]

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
        mouth_full_res: with a view fitted at a quarter of its size or less (`fit_iod_px`), refine
            the lips at the frames' full resolution (off by default: it pays only where the clone's
            texture resolves the full-size pixels; docs/real_video.md) (`real.LandmarkTracker.refine_mouth`: the photometric fit of the pixels
            around the detector's lips, from the reduced fit).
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
    mouth_full_res: bool = False
    flag_nme: float = 0.05
    flag_nme_ratio: float = 3.0
    flag_residual: float = 3.0
    mismatch_nme: float = 0.015
    pipeline: bool = True


# ------------------------------------------------------------ initialisation
class Tracker:
    """The sequence loop's state machine, frame by frame (see the module docstring).

    Args:
        clone, cameras: the clone and its V calibrated views.
        options: TrackOptions.
    """

    uses_landmarks = False
    multi_face_frames = 0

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

    @property
    def fit_cameras(self) -> list:
        """The cameras of the photometric fit (the views, full size)."""
        return self.fitter.cameras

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
        (`Fitter.pyramid`) → FrameResult."""
        pyr = self._pyramid(images, masks)
        if self.need_init:
            res = self.initialise(pyr, self.prev)
            if self._lost(res) or (self.prev is not None and self._jumped(res)):
                return self._hold(res)
            return self._accept(res, Status.INIT, reset_velocity=True)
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
            return self._accept(res, Status.INIT, reset_velocity=True)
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
        return self._accept(res, Status.OK)

    def _viseme_start(self, pyr, pose: State) -> State:
        """`pose` with P replaced by the clone's capture viseme (or neutral) of lowest cost at the
        top pyramid level (samples of one visibility pass at `pose`, shared by the candidates)."""
        p = self.clone.n_params
        cands = [np.zeros(p)] + list(self.clone.visemes.values())      # validated (p,) by Clone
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
        return FrameResult(res.state, res, status)

    def _hold(self, res):
        self.need_init = True
        self.prev2 = None
        held = self.prev if self.prev is not None else res.state
        return FrameResult(held.copy(), res, Status.LOST)


# ------------------------------------------------------------------ sequence
def _cameras_of(cameras):
    """A list of Cameras from a calibration path, a Calibration or a list of Cameras."""
    if isinstance(cameras, (str, Path)):
        cameras = read_calibration(cameras)
    if isinstance(cameras, Calibration):
        return cameras
    cams = list(cameras)
    if not cams or not all(isinstance(c, Camera) for c in cams):
        raise TrackError("cameras must be a calibration file, a Calibration or a list of Cameras")
    return cams


def check_clone_matches(clone: Clone, calibration) -> None:
    """TrackError when a calibration made for a synthetic recording names another clone
    (`Calibration.synthetic_clone`; a list of cameras names none)."""
    want = calibration.synthetic_clone if isinstance(calibration, Calibration) else None
    if want and want != clone.name:
        raise TrackError(f"clone {clone.name!r} does not match the recording (its calibration was made "
                         f"for clone {want!r})")


def uses_landmarks(options: TrackOptions, calibration) -> bool:
    """Whether a sequence is tracked with landmarks (TrackOptions.landmarks)."""
    if options.landmarks not in ("auto", "on", "off"):
        raise TrackError(f"landmarks must be auto, on or off, got {options.landmarks!r}")
    if options.landmarks != "auto":
        return options.landmarks == "on"
    synthetic = calibration.synthetic_clone if isinstance(calibration, Calibration) else None
    return synthetic is None


def track_videos(clone: Clone, cameras, video_paths, options: TrackOptions | None = None,
                 on_frame=None) -> TrackRun:
    """Track a clone in synchronised videos.

    Args:
        clone: the clone.
        cameras: calibration file path, Calibration or list of V Cameras (V views, mirror views
            included, from the videos in order).
        video_paths: N video files / image globs (one per calibration source).
        options: TrackOptions.
        on_frame: optional callable(done, total) after each frame (total None when unknown).
    Returns:
        TrackRun: `track` (`Track`: P (F, p), rotation (F, 3), translation (F, 3), residual (F,),
        iterations (F,) int32, status (F,) int8, fps (the videos' frame rate), clone, views,
        param_names; with landmarks the extras landmark_nme (F,) (NaN without a face) and
        landmarks (F, 478, 3) of view 0 (NaN without a face)), `stats` (`TrackStats`: the timings,
        retried frames, fit sizes) and `warnings` (one-line strings, with landmarks).
    Raises:
        TrackError / VideoError / CalibrationError on bad input (before any output is made).
    """
    if not isinstance(clone, Clone):
        raise TrackError("track_videos needs a Clone")
    options = options or TrackOptions()
    cal = _cameras_of(cameras)
    check_clone_matches(clone, cal)
    paths = [str(p) for p in ([video_paths] if isinstance(video_paths, (str, Path)) else video_paths)]
    rows: list[FrameResult] = []
    t0, c0, m0 = time.perf_counter(), time.process_time(), time.thread_time()
    landmarker = None
    ahead = None
    if uses_landmarks(options, cal):
        try:
            landmarker = Landmarker(options.landmarker)
        except LandmarkError as e:
            if options.landmarks != "auto":
                raise
            raise parameter_error("landmarks", f"is auto, which needs the face landmarker ({e}): set it to off to "
                                               f"track without landmarks", LandmarkError) from None
    with contextlib.ExitStack() as stack:
        mv = stack.enter_context(open_views(paths, cal))
        if landmarker is not None:
            stack.enter_context(landmarker)
        cams = list(mv.cameras)
        source = mv
        if landmarker is not None and options.pipeline:   # detection runs ahead of the fit in a thread
            own = landmark_vertices(clone) is not None   # (docs/real_video.md): every view, or view 0's check
            source = landmarker = ahead = stack.enter_context(
                DetectAhead(mv, landmarker, range(len(cams)) if own else (0,), fps=mv.fps))
        tracker = make_tracker(clone, cams, options, landmarker, mv.fps)
        total = mv.frame_count if mv.frame_count and mv.frame_count > 0 else None
        faceless = 0
        for images in source:
            r = tracker.step(images)
            found = tracker.uses_landmarks and r.landmarks is not None
            if r.status != Status.LOST and face_lost(r.fit, found, r.landmark_nme if found else None):
                r, faceless = replace(r, status=Status.LOST), faceless + 1   # no face evidence (tracking.evidence)
            rows.append(r)
            if len(rows) == 1:
                t1, c1 = time.perf_counter(), time.process_time()        # the first frame is done
            if on_frame is not None:
                on_frame(len(rows), total)
        fps = mv.fps
        timings = ahead.timings() if ahead is not None else None
    t2, c2, m2 = time.perf_counter(), time.process_time(), time.thread_time()
    spent, cpu = t2 - t0, c2 - c0
    if not rows:
        raise TrackError("the videos have no frames")
    F = len(rows)
    states = _hold_leading_lost(rows)
    extras, warnings = {}, []
    status = np.array([r.status for r in rows], np.int8)
    if tracker.uses_landmarks and all(r.landmarks is None for r in rows):
        raise TrackError(f"{paths[0]}: no face found in any of its {F} frames")
    outcome = _outcome(status, faceless, paths)
    if tracker.uses_landmarks:
        nan = np.full((478, 3), np.nan, np.float32)
        extras = {"landmark_nme": np.array([r.landmark_nme for r in rows], np.float64),
                  "landmarks": np.stack([nan if r.landmarks is None else r.landmarks for r in rows])}
        for key in FRAME_FLAGS:                   # per frame, from the trackers that report them
            if any(key in r.flags for r in rows):
                extras[key] = np.array([bool(r.flags.get(key, False)) for r in rows])
        warnings = _landmark_warnings(clone, extras["landmark_nme"], status, options)
        if tracker.multi_face_frames:
            warnings.insert(0, f"several faces in {tracker.multi_face_frames} frame(s): the largest was tracked")
    if options.mouth_full_res and not getattr(tracker, "mouth_refined", 0):
        warnings.append("mouth_full_res: no frame was fitted at a quarter of its size or less (clones built from "
                        "video, `fit_iod_px`), so the lips were not refined at full resolution")
    if outcome:
        warnings.insert(0, outcome)
    track = Track(P=np.array([s.P for s in states]), rotation=so3_log_continuous(np.array([s.R for s in states])),
                  translation=np.array([s.t for s in states]), status=status,
                  residual=np.array([r.residual for r in rows], np.float64),
                  iterations=np.array([r.iterations for r in rows], np.int32), fps=float(fps),
                  clone=clone.name, views=[c.name for c in cams], param_names=list(clone.param_names),
                  extras=extras)
    steady, steady_cpu = (F - 1) / max(t2 - t1, 1e-9), (F - 1) / max(c2 - c1, 1e-9)
    stats = TrackStats(seconds=spent, cpu_seconds=cpu, first_frame_seconds=t1 - t0, first_frame_cpu_seconds=c1 - c0,
                       tracking_fps=F / spent if spent > 0 else 0.0, tracking_fps_cpu=F / cpu if cpu > 0 else 0.0,
                       steady_fps=steady if F > 1 else 0.0, steady_fps_cpu=steady_cpu if F > 1 else 0.0,
                       retried_frames=int(tracker.retried),
                       fit_sizes=tuple(tuple(int(x) for x in c.size) for c in tracker.fit_cameras),
                       multi_face_frames=int(tracker.multi_face_frames), loop_thread_cpu_seconds=m2 - m0,
                       pipeline=timings)
    return TrackRun(track, stats, tuple(warnings))


def make_tracker(clone: Clone, cameras, options: TrackOptions, landmarker=None, fps: float = 25.0) -> SequenceTracker:
    """The sequence tracker for a clone: without a landmarker the photometric `Tracker`; with one,
    `real.LandmarkTracker` for a clone built from video (one vertex per landmark), else the
    photometric `Tracker` checked against the landmarks (`real.CheckedTracker`)."""
    if landmarker is None:
        return Tracker(clone, cameras, options)
    if landmark_vertices(clone) is not None:
        return LandmarkTracker(clone, cameras, options, landmarker, fps=fps)
    return CheckedTracker(Tracker(clone, cameras, options), landmarker, fps=fps)


#: Share of lost frames above which a track gets its one warning line.
MOSTLY_LOST = 0.5


def _outcome(status: np.ndarray, faceless: int, paths) -> str | None:
    """The end-of-track check: TrackError when no frame could be tracked (every frame lost), one
    warning line with the counts when most are lost, else None."""
    F, lost = len(status), int((status == Status.LOST).sum())
    why = f", {faceless} without face evidence" if faceless else ""
    if lost == F:
        raise TrackError(f"no frame could be tracked: all {F} frames of {paths[0]} lost{why} (is there a face, "
                         f"large enough, in the video?)")
    if lost > MOSTLY_LOST * F:
        return f"{lost} of {F} frames lost{why}: the track holds the last tracked state there"
    return None


def _hold_leading_lost(rows: list[FrameResult]) -> list[State]:
    """The frames' states, where lost frames before the first tracked one, which have no state to
    hold, get the first tracked frame's (P, pose), as a lost frame later holds the last good one."""
    states = [r.state for r in rows]
    first = next((n for n, r in enumerate(rows) if r.status != Status.LOST), None)
    if first:
        states[:first] = [states[first]] * first
    return states


def _landmark_warnings(clone: Clone, nme: np.ndarray, status: np.ndarray, options: TrackOptions) -> list[str]:
    """One-line warnings of a landmark-guided track: frames without a face, flagged frames, and a
    clone that does not match the face."""
    out = []
    missing = int(np.isnan(nme).sum())
    if missing:
        out.append(f"no face found in {missing} of {len(nme)} frames")
    flagged = int((status == Status.FLAGGED).sum())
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
def save_track(path, track, csv=None) -> Path:
    """Write a track `.npz` (and optionally a CSV, one row per frame), both published together:
    `Track.of(track).save(path, csv)` (`track`: a Track, a TrackRun or a mapping of its arrays)."""
    try:
        t = Track.of(track)
    except TrackError as e:
        raise TrackError(f"{path}: {e}") from None
    return t.save(path, csv=csv)


def load_track(path) -> Track:
    """Read and validate a track `.npz` (`Track.load`)."""
    return Track.load(path)
