"""Tracking real video: the photometric fit initialised, pulled and checked by face landmarks.

Two trackers, by clone:

- a clone built from video (one vertex per landmark: `landmark_fit.landmark_vertices`) is tracked
  by `LandmarkTracker`, below;
- any other clone (the procedural speakers, ICT) matches the landmarks only approximately, through
  its feature points: it is tracked by the photometric `tracker.tracking.track.Tracker` as on
  synthetic video, and `CheckedTracker` checks every frame against the landmarks (status and the
  mismatch warning), so `default` on a real person is reported, not silently trusted.

`LandmarkTracker.step`, per frame (the same interface as `Tracker.step`):

    1. landmarks     MediaPipe on every view (`tracker.landmarks.detect.Landmarker`);
    2. landmark fit  pose and P from the landmarks of the view that sees the face best (`best_view`:
                     view 0 with one view; `landmark_fit.fit_landmarks`), from
                     the constant-velocity prediction, or from PnP when the track (re)starts; a view
                     seen beyond LANDMARK_SIGMA_FLAT_DEG has its landmarks' σ scaled up
                     (`landmark_sigma_scale`: a half-profile's landmarks lag the turn);
                     at a (re)start each view's working resolution is chosen from its face size
                     (`working_levels`): high-definition frames are fitted at the power-of-two
                     reduction that keeps the inter-ocular distance about `TrackOptions.fit_iod_px`,
                     so a 1080p clip is tracked like a 360×288 one (as fast, and with the same
                     balance of image and landmark terms; docs/real_video.md);
    3. photometric   the analysis-by-synthesis fit (`Fitter.fit`) from there, the landmarks of every
                     view that sees the face within `MAX_LANDMARK_VIEW_DEG` (`landmark_views`; the
                     best one when none does) kept in its cost as a soft term (`landmark_terms`, weight
                     `TrackOptions.landmark_weight`); the skull and the eyes do not count in the
                     residual (`FitOptions.exclude_parts`), so hair, background and blinks do not
                     pull the fit, and the edge mask drops the silhouette;
    3b. lip contact  where the detector calls the lips closed (aperture ≤ CONTACT_APERTURE), its
                     inner-lip points are merged to contact (`landmark_fit.contact_landmarks`) and
                     the contact term (`landmark_fit.contact_terms`) joins the cost; where the fit
                     calls them closed and the detector open (beyond OVERRULE_APERTURE: a moustache,
                     low contrast), the pixels win: the frame is `landmark_overruled` and refitted
                     at contact (per-frame `lip_contact`, `landmark_overruled` in the track);
                     where the detector reads them slightly open (≤ CONTACT_BAND_APERTURE), the
                     frame is fitted at contact too and the image decides (CONTACT_RESIDUAL_*);
    3c. the lips at  with a view fitted at a quarter of its size or less (1080p), the pixels around
        full size    the lips at full resolution refine that fit (`refine_mouth`, MOUTH_*);
    4. status        `ok`; `init` when the track (re)started; `flagged` when the frame is beyond
                     reach (the image fixes the lip gap to no better than APERTURE_STD_MM:
                     `aperture_std`; the fit opens the mouth beyond the detector by OPEN_FLAG_MARGIN;
                     a closure on badly explained pixels: CONTACT_RESIDUAL_RATIO, CLOSED_RESIDUAL_RATIO;
                     the mouth too faint against the image's own noise: MIN_MOUTH_SNR,
                     `image_quality.mouth_snr`), when the fitted feature
                     points disagree with the detector in the best view (lips/eyes/nose/chin error
                     over the inter-ocular distance above `TrackOptions.flag_nme`, or above
                     `flag_nme_ratio` × the clip's median: e.g. an occluded mouth) or the photometric
                     residual is above `flag_residual` × the clip's median so far (the landmark error
                     over the unshortened inter-ocular distance in units of the view's σ: `foreshortening`;
                     the residual of the best view: `view_residuals`); `lost` when no
                     view has a face, or the fit diverged (`track.diverged`): the state is held and
                     the next frame restarts from PnP;
    5. image only    where no view has a face (or a half-profile's landmarks failed the fit) after an
                     `ok` frame, the photometric fit alone from the prediction, kept while its residual
                     stays near the accepted frames' (`_track_without_landmarks`, COAST_RESIDUAL_RATIO):
                     `ok` where `aperture_std` passes, else `flagged` (MAX_COASTED_FLAGGED in a row).
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from render.camera import scaled_camera
from render.clone import Clone

from tracker.landmarks.detect import upright
from tracker.landmarks.topology import LIPS, NME_REGIONS, fp_weights_matrix, interocular_px, lip_aperture
from tracker.tracking.evidence import MIN_FACE_EVIDENCE, face_evidence
from tracker.tracking.fit import Fitter, State, diverged, gaussian_terms, predict
from tracker.tracking.image_quality import mouth_snr
from tracker.tracking.landmark_fit import (CONTACT_APERTURE, LandmarkFitError, contact_landmarks, contact_terms,
                                           fit_landmarks, landmark_model, landmark_terms, lip_contact_model,
                                           pnp_pose)
from tracker.tracking.sequence import FrameResult
from tracker.tracking.status import Status

#: The relative landmark-disagreement check (`TrackOptions.flag_nme_ratio`) compares a frame with
#: the median of the previous FLAG_NME_WINDOW frames' errors (flagged ones included, so a lasting
#: change, e.g. a head turned away, becomes the norm after half the window), once it has
#: FLAG_NME_AFTER of them.
FLAG_NME_AFTER = 5
FLAG_NME_WINDOW = 75

#: The inner-lip contact term holds the pairs' offsets (gap and depth: `landmark_fit.CONTACT_AXES`) at
#: the contact neutral's within CONTACT_SIGMA_CLOSED_MM (mm) on frames the detector calls closed, and
#: within CONTACT_SIGMA_MM on the contact fits where the image decides (the edge of a closure, the
#: pixels over the detector). At 0.1 on detector-closed frames lbbc2a 38 (closed to the eye and to both
#: detectors, the first frame of a closure: the temporal prediction still open) stayed 1.5 mm open;
#: at 0.05 on the edge's contact fit it costs over CONTACT_RESIDUAL_TOLERANCE more than the open fit on
#: lbax4n 36–37, closed to the eye, which then stayed open (docs/real_video.md).
CONTACT_SIGMA_MM = 0.1
CONTACT_SIGMA_CLOSED_MM = 0.05
#: A frame is `landmark_overruled` when one of the fit and the detector calls the lips closed
#: (aperture ≤ `landmark_fit.CONTACT_APERTURE` of the inter-ocular distance) and the other open
#: beyond OVERRULE_APERTURE (the band between is the detectors' own uncertainty at a closure).
OVERRULE_APERTURE = 0.035
#: Frames whose detector aperture lies between `landmark_fit.CONTACT_APERTURE` and CONTACT_BAND_APERTURE
#: (slightly open to MediaPipe, often closed to the eye and to dlib: the transitions into and out of
#: a bilabial) are fitted twice, open (the detector's landmarks) and at contact (its inner lips
#: merged, the contact term on), and the image decides (`LandmarkTracker.step`): the contact fit is
#: kept when its photometric residual is within CONTACT_RESIDUAL_TOLERANCE of the open fit's (the
#: constrained model explains the pixels as well: prefer it) and within CONTACT_RESIDUAL_RATIO × the
#: median residual of the clip's closed frames (`_closed_residual`: the pixels are explained as well as at
#: a closure, not a hand over the mouth). A frame fitted closed where the detector reads the lips open
#: (> CONTACT_APERTURE) beyond that ratio is `flagged`: a closure neither the detector nor the pixels support.
CONTACT_BAND_APERTURE = 0.06
CONTACT_RESIDUAL_TOLERANCE = 0.02
CONTACT_RESIDUAL_RATIO = 2.0
#: A frame is `flagged` when the image cannot fix the lip gap to better than APERTURE_STD_MM
#: (`LandmarkTracker.aperture_std`: 0.05–0.20 mm on the six GRID clips, 0.11–0.13 on bench wild's
#: clean 360×288 video; motion blur 0.31+, 176×144 0.4–0.9): the frame is beyond reach.
APERTURE_STD_MM = 0.25
#: A frame is `flagged` when the fit opens the mouth more than the detector does by over
#: OPEN_FLAG_MARGIN of the inter-ocular distance (fitted FP 2.2–2.3 aperture − `topology.lip_aperture`):
#: the image cannot show an opening the detector does not see, so the fit went beyond reach (a hand
#: over the mouth in bench wild: +0.06–0.10; at most 0.036 on the six GRID clips). The reverse (the
#: fit closed, the detector open) is the pixels over the detector (`landmark_overruled`), flagged only
#: when the pixels are badly explained too (CONTACT_RESIDUAL_RATIO).
OPEN_FLAG_MARGIN = 0.045
#: With a view fitted at a quarter of its resolution or less (`working_levels` ≥ MOUTH_MIN_LEVEL:
#: 1080p close-ups), the lips are refined at the frames' full resolution
#: (`LandmarkTracker.refine_mouth`, `TrackOptions.mouth_full_res`): the pixels inside the box of the
#: detector's lip landmarks grown by MOUTH_BOX_MARGIN × the inter-ocular distance, sampled at the
#: stride that keeps about MOUTH_GRID cells, fitted for MOUTH_ITERATIONS Levenberg-Marquardt
#: iterations from the reduced fit (the landmark and contact terms, the prior and the temporal term
#: as in that fit), the pose held (MOUTH_POSE_HOLD). At half resolution (720p) it measured no gain
#: (docs/real_video.md).
MOUTH_MIN_LEVEL = 2
MOUTH_BOX_MARGIN = 0.25
MOUTH_ITERATIONS = 3
MOUTH_GRID = 12000
#: The pose is held at the reduced fit's during the refinement (std, degrees and mm): the whole face
#: fixed it; moved by the window's pixels alone it lowered the face PSNR of an upscaled clip by 2.4 dB.
MOUTH_POSE_HOLD = (0.05, 0.1)
#: A frame is `flagged` when its mouth's contrast is below MIN_MOUTH_SNR × the face's pixel noise
#: (`image_quality.mouth_snr` on the working image of the best view: 58–170 on the six GRID clips,
#: ≥ 55 on bench wild's clean, blurred and 176×144 video, 48–76 on a GRID clip downscaled to 176×144;
#: low light (×0.3 light, noise σ 6) 7.5–18.2): the image cannot confirm the gap the detector reads there.
MIN_MOUTH_SNR = 30.0
#: A frame fitted closed is `flagged` when its photometric residual is above CLOSED_RESIDUAL_RATIO ×
#: the median of the clip's accepted closed frames (once CLOSED_REFERENCE_AFTER of them), whatever
#: the detector reads: a closure the clone explains that badly is not the lips (bench wild's hand over
#: the mouth 3.7–3.8×, a flat patch over pwij3p's 4.0–4.4×; clean closures on the six GRID clips at
#: most 2.3×). Unlike `_closed_residual` it never falls back on all frames (open frames cost more, so
#: that median let the hand's first closures through).
CLOSED_RESIDUAL_RATIO = 3.0
CLOSED_REFERENCE_AFTER = 3
#: A frame tracked by the image alone (`LandmarkTracker._track_without_landmarks`: no face found, or
#: the half-profile's landmarks failed) is kept only while the residual of the view that sees the face
#: best stays within COAST_RESIDUAL_RATIO × the accepted frames' median (bench wild: 0.5–1.1 × where the
#: track held, 2.4–2.8 × where it ran away past a turn's reversal).
COAST_RESIDUAL_RATIO = 1.5
#: Beyond this view angle (degrees, at the prediction) the detector's call of closed lips does not
#: hold the fit at contact (bench wild: at 65° MediaPipe read closed lips 5 mm open).
CONTACT_VIEW_DEG = 60.0
#: Image-only frames whose lip gap the image does not fix (`flagged`) carry the track on (a head turning
#: back from beyond the detector's reach) for at most this many frames in a row.
MAX_COASTED_FLAGGED = 6
#: Clone parts left out of the photometric residual on real video.
REAL_EXCLUDED_PARTS = ("skull", "eye")


def working_levels(landmarks, fit_iod_px: float, previous=None, max_level: int = 4) -> tuple[int, ...]:
    """Per view the number of halvings k of its frames for the photometric fit: the largest k
    (≤ `max_level`) whose inter-ocular distance (`topology.interocular_px`, outer eye corners)
    stays ≥ `fit_iod_px` pixels; 0 with `fit_iod_px` 0. A view without landmarks (None) keeps its
    `previous` level (default 0).

    Args:
        landmarks: per view (478, ≥2) detector points in full-resolution pixels, or None.
        previous: per view the current levels, or None.
    """
    ks = []
    for v, lm in enumerate(landmarks):
        if lm is None:
            ks.append(0 if previous is None else int(previous[v]))
            continue
        iod = float(interocular_px(lm))
        k = 0
        if fit_iod_px > 0 and np.isfinite(iod):
            while k < max_level and iod / 2 ** (k + 1) >= fit_iod_px:
                k += 1
        ks.append(k)
    return tuple(ks)


def frontality(landmarks) -> float:
    """How squarely a view sees the face, from its (478, ≥2) detector landmarks: the smaller over the
    larger image distance from the nose tip (1) to the outer eye corners (33, 263), 1 facing the
    camera, towards 0 in profile; 0 without landmarks (None or non-finite)."""
    if landmarks is None:
        return 0.0
    p = np.asarray(landmarks, np.float64)[:, :2]
    a, b = np.linalg.norm(p[1] - p[33]), np.linalg.norm(p[1] - p[263])
    if not (np.isfinite(a) and np.isfinite(b)) or max(a, b) <= 0:
        return 0.0
    return float(min(a, b) / max(a, b))


def best_view(landmarks) -> int | None:
    """The view that sees the face best (highest `frontality`; the lowest index on ties), None when no
    view has landmarks. Real-video tracking (re)initialises and checks the fit in that view."""
    scores = [frontality(lm) if lm is not None else -1.0 for lm in landmarks]
    if max(scores) < 0:
        return None
    return int(np.argmax(scores))


#: Views that see the face more obliquely than this (the angle between the head's forward axis and
#: the ray to the camera, at the landmark-fit state) are left out of the landmark term when another
#: view sees it better: MediaPipe's landmarks of a half-profile pull the lips open (bench wild).
MAX_LANDMARK_VIEW_DEG = 50.0


#: Up to this view angle (`view_angles`, degrees) a view's landmarks keep the landmark term's σ
#: (`TrackOptions.landmark_sigma`); beyond it σ grows as (cos LANDMARK_SIGMA_FLAT_DEG / cos angle)²
#: (`landmark_sigma_scale`): MediaPipe's landmarks of a half-profile lag the turn (bench wild, one view,
#: 54° turned read 47°) and disagree with the fit by ~1/cos² of the frontal error (the projected
#: inter-ocular distance shrinks by cos, their pixel error grows), so the image decides the pose there.
LANDMARK_SIGMA_FLAT_DEG = 20.0
#: The scale is capped (a view at 85° and beyond).
LANDMARK_SIGMA_MAX_SCALE = 10.0
LANDMARK_SIGMA_POWER = 6.0


def landmark_sigma_scale(angle_deg) -> np.ndarray:
    """Factor (≥ 1) on the landmark term's σ of a view seeing the face at `angle_deg` (`view_angles`):
    1 up to LANDMARK_SIGMA_FLAT_DEG, then (cos LANDMARK_SIGMA_FLAT_DEG / cos angle)², at most
    LANDMARK_SIGMA_MAX_SCALE. Array in, array out."""
    a = np.radians(np.clip(np.asarray(angle_deg, np.float64), 0.0, 90.0))
    c0 = np.cos(np.radians(LANDMARK_SIGMA_FLAT_DEG))
    with np.errstate(divide="ignore"):
        s = np.where(a <= np.radians(LANDMARK_SIGMA_FLAT_DEG), 1.0, (c0 / np.maximum(np.cos(a), 1e-6)) ** LANDMARK_SIGMA_POWER)
    return np.minimum(s, LANDMARK_SIGMA_MAX_SCALE)


def foreshortening(clone: Clone, camera, state: State) -> float:
    """How much `camera` sees the face's inter-ocular distance shortened at `state`: the projected
    distance of the outer eye corners (FPs 3.12, 3.7: landmarks 33, 263) over the same 3D distance seen
    square-on at their depth (|ΔX| · fx / z); ≈ cos(yaw), 1 facing the camera (1 when the clone lacks
    those points). The landmark error's per-view normalisation: an error over the projected inter-ocular
    distance grows as 1/cos with the turn for the same pixels."""
    if not {"3.7", "3.12"} <= set(clone.fp_labels):
        return 1.0
    X = clone.feature_points(state.P)[[clone.fp_index("3.12"), clone.fp_index("3.7")]] @ state.R.T + state.t
    uv = camera.project(X)
    z = float(np.mean(camera.to_camera(X)[:, 2]))
    square = float(np.linalg.norm(X[0] - X[1])) * float(camera.K[0, 0]) / max(z, 1e-9)
    f = float(np.linalg.norm(uv[0] - uv[1])) / max(square, 1e-9)
    return float(np.clip(f, 0.0, 1.0)) if np.isfinite(f) else 1.0


def view_angles(cameras, state: State) -> np.ndarray:
    """(V,) degrees between the head's forward axis (+z of the model, `state.R`) and the direction from
    the head (`state.t`) to each camera centre: 0 facing the camera, 90 in profile."""
    fwd = state.R[:, 2]
    out = []
    for cam in cameras:
        d = cam.center - state.t
        c = float(fwd @ d / max(np.linalg.norm(d), 1e-9))
        out.append(float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))))
    return np.array(out)


def landmark_views(landmarks, cameras, state: State, max_deg: float = MAX_LANDMARK_VIEW_DEG) -> list:
    """The views' landmarks with those of views seeing the face beyond `max_deg` (`view_angles`)
    replaced by None, unless no view is within it: then the best-facing view with landmarks is kept."""
    ang = view_angles(cameras, state)
    keep = [lm if (lm is not None and a <= max_deg) else None for lm, a in zip(landmarks, ang)]
    if all(k is None for k in keep):
        have = [v for v, lm in enumerate(landmarks) if lm is not None]
        if have:
            v = min(have, key=lambda i: ang[i])
            keep[v] = landmarks[v]
    return keep


def view_residuals(fitter: Fitter, pyramid, state: State) -> np.ndarray:
    """(V,) RMS photometric residual of each view alone at `state` (grey levels in [0, 1]) at the
    finest level of `pyramid` (`Fitter.evaluate`, no Jacobian; each view's shading is solved on its own
    samples, as in the joint fit, so the values are the joint evaluation's split by view); inf for a
    view without valid samples. With one view, that view's value is the fit's `FitResult.residual`."""
    level = fitter.level(0, fitter.stride_of(0))
    masks = getattr(pyramid, "masks", None)
    samples = fitter.samples(level, state, None if masks is None else masks[0])
    ev = fitter.evaluate(level, pyramid[0], samples, state, jacobian=False)
    out, i = [], 0
    for n in ev.sizes:
        r, ok = ev.r[i:i + n], ev.valid[i:i + n]
        i += n
        out.append(float(np.sqrt(np.mean(r[ok] ** 2))) if ok.any() else float("inf"))
    return np.array(out)


def region_nme(clone: Clone, camera, state: State, landmarks: np.ndarray) -> dict[str, float]:
    """Mean distance between the clone's projected feature points and the detector's, over the
    inter-ocular distance, per region of `topology.NME_REGIONS` (regions the clone lacks are
    skipped) and over all of them ("all")."""
    iod = float(interocular_px(landmarks))
    out, errs = {}, []
    X = clone.feature_points(state.P) @ state.R.T + state.t
    uv = camera.project(X)
    for region, labels in NME_REGIONS.items():
        have = [lab for lab in labels if lab in clone.fp_labels]
        if not have:
            continue
        det = fp_weights_matrix(have) @ np.asarray(landmarks, np.float64)[:, :2]
        e = np.linalg.norm(uv[[clone.fp_index(lab) for lab in have]] - det, axis=1) / iod
        out[region] = float(e.mean())
        errs.append(e)
    out["all"] = float(np.concatenate(errs).mean()) if errs else float("nan")
    return out


def mouth_box(size: tuple[int, int], landmarks, margin: float = MOUTH_BOX_MARGIN):
    """(x, y, w, h) window of a frame of `size` (width, height): the box of the lip landmarks
    ((478, 2|3) detector pixels) grown by `margin` × their inter-ocular distance, clipped to the
    frame; None without landmarks or when nothing of it is inside."""
    if landmarks is None:
        return None
    uv = np.asarray(landmarks, np.float64)[list(LIPS), :2]
    if not np.all(np.isfinite(uv)):
        return None
    pad = margin * float(interocular_px(landmarks))
    x0, y0 = np.maximum(np.floor(uv.min(0) - pad), 0).astype(int)
    x1, y1 = np.minimum(np.ceil(uv.max(0) + pad) + 1, size).astype(int)
    return (int(x0), int(y0), int(x1 - x0), int(y1 - y0)) if x1 > x0 and y1 > y0 else None


class LandmarkTracker:
    """Sequence state machine of real-video tracking (see the module docstring).

    Args:
        clone, cameras: the clone and its V views.
        options: TrackOptions (its `fit` gets REAL_EXCLUDED_PARTS added).
        landmarker: an open `tracker.landmarks.detect.Landmarker` (owned by the caller).
    """

    uses_landmarks = True

    def __init__(self, clone: Clone, cameras, options, landmarker, fps: float = 25.0):
        self._diverged = diverged
        self.clone = clone
        self.cameras = list(cameras)
        self.opt = options
        parts = tuple(dict.fromkeys(options.fit.exclude_parts + REAL_EXCLUDED_PARTS))
        self.fit_options = dataclasses.replace(options.fit, exclude_parts=parts)
        self.work_levels = (0,) * len(self.cameras)    # per view halvings of the photometric fit
        self._fitters: dict[tuple[int, ...], Fitter] = {}
        self.model = landmark_model(clone)
        self.contact = lip_contact_model(clone)
        self.fp_lips = ((clone.fp_index("2.2"), clone.fp_index("2.3"))
                        if {"2.2", "2.3"} <= set(clone.fp_labels) else None)
        self.landmarker = landmarker
        self.fps = float(fps) if fps and fps > 0 else 25.0
        self.prev: State | None = None
        self.prev2: State | None = None
        self.restart = True                     # the next frame starts from PnP on its landmarks
        self._residuals: dict[tuple[int, ...], list[float]] = {}   # accepted residuals, per working level
        self._last_ok = False                   # the previous frame `ok` (or image-only, `_image_only_result`)
        self._coast_flagged = 0                 # image-only frames `flagged` in a row
        self.coasted: list[bool] = []           # per frame: tracked without landmarks (`_track_without_landmarks`)
        self._sigma_scales = None               # per view `landmark_sigma_scale` of this frame's fit
        self.check_nme: list[float] = []        # per frame: the status check's `nme` (`_disagrees`)
        self._view_residuals: dict[tuple[int, ...], list[float]] = {}   # accepted best-view residuals, per level
        self._all_view_residuals: dict[tuple[int, ...], list[float]] = {}   # the same, flagged too (a track's first frames)
        self.frame = 0
        self.retried = 0
        self.nme: list[float] = []              # per frame, NaN without landmarks
        self.lip_contact: list[bool] = []       # per frame: lips fitted to contact (detector or pixels closed)
        self.landmark_overruled: list[bool] = []  # per frame: fit and detector disagree on closed lips
        self.multi_face_frames = 0              # frames where view 0 showed several faces (largest kept)
        self._fp_basis = clone.fp_basis()
        self._closed_residuals: dict[tuple[int, ...], list[float]] = {}   # accepted, fitted closed, per level
        self.aperture_stds: list[float] = []    # per fitted frame: `aperture_std`, mm
        self.over_opened: list[bool] = []       # per fitted frame: the fit more open than the detector (flagged)
        self._mouth_fitter: Fitter | None = None
        self.mouth_refined = 0                  # frames whose lips `refine_mouth` refitted at full resolution
        self.mouth_snrs: list[float] = []       # per fitted frame: `image_quality.mouth_snr`'s snr, best view

    def _detect(self, images):
        out = []
        t = int(round(1000.0 * self.frame / self.fps))
        for v, img in enumerate(images):
            faces = self.landmarker.detect(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), t)
            faces = [f for f in faces if upright(f[0])]
            self.multi_face_frames += v == 0 and len(faces) > 1
            out.append(faces[0][0] if faces else None)
        self.frame += 1
        return out

    @property
    def residuals(self) -> list[float]:
        """The accepted frames' photometric residuals at the current working resolution (a
        residual depends on the resolution it was measured at)."""
        return self._residuals.setdefault(self.work_levels, [])

    def _check_residual(self, pyr, res, view: int) -> float:
        """The residual the status checks: that of the view that sees the face best (`view`,
        `view_residuals`), whose pixels show the face as the accepted frames' best views did; with one
        view the fit's own. A pooled residual of several views rises when a second view sees the face
        obliquely (its silhouette, foreshortened texture), which flagged well-tracked frames."""
        if len(self.cameras) == 1:
            return float(res.residual)
        return float(view_residuals(self.fitter, pyr, res.state)[view])

    def _residual_high(self, value: float, ratio: float | None = None) -> bool:
        """`value` (`_check_residual`) above `ratio` (default `flag_residual`) × the median of the
        accepted frames' at the current working resolution; while fewer than FLAG_NME_AFTER frames
        are accepted, of every frame's so far, flagged ones included (a closed mouth costs less than an
        open one: with a closed first frame alone as the reference, a 1080p close-up's open frames read
        3.4 ×, and being flagged they never joined the reference)."""
        ref = self._view_residuals.get(self.work_levels, [])
        if len(ref) < FLAG_NME_AFTER:
            ref = self._all_view_residuals.get(self.work_levels, [])
        ratio = self.opt.flag_residual if ratio is None else ratio
        return bool(ref) and value > ratio * float(np.median(ref))

    def _track_without_landmarks(self, images):
        """A frame where no view has a face, the track running and the previous frame `ok` (or
        tracked so since the last `ok` one): the photometric fit alone (no landmark term) from the
        constant-velocity prediction, kept when it passes the checks that need no detector: enough
        samples, finite, a face in the pixels (`evidence.face_evidence` ≥ MIN_FACE_EVIDENCE: a black
        frame explains its flat pixels with a tiny residual), not diverged, and the residual of the view that sees the face best
        (`view_angles`; `_check_residual`) within COAST_RESIDUAL_RATIO × the accepted frames' median
        (no detector checks these frames: the pixels must be explained as well as usual). The
        caller calls it `ok` only when the image also fixes the lip gap (`aperture_std` ≤
        APERTURE_STD_MM), `flagged` otherwise (the track goes on: a head turning back). Analysis by
        synthesis tracks where the detector fails (a head turned past MediaPipe's reach, ≈ 60°).
        Returns (FitResult, aperture σ) or None (then the frame is `lost`, as without it)."""
        if len(self._view_residuals.get(self.work_levels, [])) < FLAG_NME_AFTER:
            return None                                     # no reference to hold it to yet
        pyr = self.fitter.pyramid(self._working_images(images))
        # from the constant-velocity prediction, then (a head stopping or turning back) from the last state
        for pred in (predict(self.prev, self.prev2, self.opt.velocity_damping), self.prev):
            res = self.fitter.fit(pyr, pred, pred)
            if (res.samples < self.opt.fit.min_samples or not np.isfinite(res.residual)
                    or face_evidence(res.residual, res.contrast) < MIN_FACE_EVIDENCE
                    or self._diverged(self.clone, res.state, pred, self.opt)):
                continue
            v = int(np.argmin(view_angles(self.cameras, res.state)))
            if not self._residual_high(self._check_residual(pyr, res, v), COAST_RESIDUAL_RATIO):
                return res, self.aperture_std(pyr, res.state)
        return None

    def _disagrees(self, nme: float, history=None) -> bool:
        """The fit and the detector disagree: the error over `flag_nme`, or over `flag_nme_ratio`
        × the median of the previous `FLAG_NME_WINDOW` frames' of `history` (default `nme`; when
        `FLAG_NME_AFTER` have one). `step` passes `check_nme`'s, this frame's last: over the inter-ocular distance seen square-on (`foreshortening`),
        so that a turned head's shortened eye line does not inflate the same pixel error, and in units
        of the best view's landmark σ (`landmark_sigma_scale`): landmarks the fit trusts k × less are
        expected to disagree with it k × more (a half-profile's, which lag the turn)."""
        if nme > self.opt.flag_nme:
            return True
        history = self.nme if history is None else history
        recent = np.asarray(history[-FLAG_NME_WINDOW - 1:-1], np.float64)   # ends with this frame's
        recent = recent[np.isfinite(recent)]
        return len(recent) >= FLAG_NME_AFTER and nme > self.opt.flag_nme_ratio * float(np.median(recent))

    @property
    def fit_cameras(self) -> list:
        """The cameras of the photometric fit at the current working resolution."""
        return self.fitter.cameras

    @property
    def fitter(self) -> Fitter:
        """The photometric fitter at the current working resolution (`work_levels`): its cameras
        are the views' scaled by 2^−k (`render.camera.scaled_camera`)."""
        ks = self.work_levels
        if ks not in self._fitters:
            cams = [c if k == 0 else scaled_camera(c, 0.5 ** k) for c, k in zip(self.cameras, ks)]
            self._fitters[ks] = Fitter(self.clone, cams, self.fit_options)
        return self._fitters[ks]

    @property
    def mouth_fitter(self) -> Fitter:
        """The full-resolution, one-level photometric fitter of `refine_mouth`."""
        if self._mouth_fitter is None:
            self._mouth_fitter = Fitter(self.clone, self.cameras, dataclasses.replace(
                self.fit_options, levels=1, iterations=(MOUTH_ITERATIONS,), stride=(1,)))
        return self._mouth_fitter

    def refine_mouth(self, images, raw, res, prediction, extra):
        """The lips at full resolution when the face was fitted reduced: `res` (the reduced fit's
        FitResult) with its state replaced by the fit of the frames' full-size pixels inside
        `mouth_box` of each view's detector landmarks `raw` (`Fitter.cropped`: the windows alone are
        filtered and rasterised; MOUTH_ITERATIONS iterations from `res.state`, the same `extra`
        terms and `prediction`, the pose held at `res.state`'s: MOUTH_POSE_HOLD); `res` unchanged when no view has a window, the mouth has too few
        samples or that fit fails. The residual stays the reduced fit's, the one the clip's checks
        compare."""
        boxes = [mouth_box(cam.size, lm) for cam, lm in zip(self.cameras, raw)]
        if all(b is None for b in boxes):
            return res
        area = max(b[2] * b[3] for b in boxes if b is not None)
        f = self.mouth_fitter.cropped(boxes, stride=max(1, int(np.ceil(np.sqrt(area / MOUTH_GRID)))))
        crops = [img[y:y + h, x:x + w] for img, b in zip(images, boxes) if b is not None for x, y, w, h in [b]]
        hold = (np.inf, MOUTH_POSE_HOLD[0], MOUTH_POSE_HOLD[1])

        def terms(state):
            # the pose held at the reduced fit's (the whole face fixed it; the window alone would not)
            h, g, cost = gaussian_terms(state, self.clone.param_std, np.inf, res.state, hold)
            H = np.diag(h)
            if extra is not None:
                He, ge, ce = extra(state)
                H, g, cost = H + He, g + ge, cost + ce
            return H, g, cost

        out = f.fit(f.pyramid(crops, levels=1), res.state, prediction, extra=terms)
        if out.samples < self.opt.fit.min_samples or not np.isfinite(out.residual) or \
                self._diverged(self.clone, out.state, res.state, self.opt):
            return res
        self.mouth_refined += 1
        return dataclasses.replace(res, state=out.state)

    def _working_images(self, images):
        """The frames resized (area) to the fitter's cameras."""
        return [img if k == 0 else cv2.resize(img, cam.size, interpolation=cv2.INTER_AREA)
                for img, k, cam in zip(images, self.work_levels, self.fitter.cameras)]

    def _extra(self, lms, closed: bool = False, sigma_mm: float = CONTACT_SIGMA_MM):
        """The landmark term of every view with landmarks, for `Fitter.fit(extra=…)`; with `closed`
        (the lips are closed) also the inner-lip contact term (`landmark_fit.contact_terms`, σ
        `sigma_mm`)."""
        scales = self._sigma_scales if self._sigma_scales is not None else np.ones(len(self.cameras))
        views = [(cam, self.model.detector(lm), self.opt.landmark_sigma * float(interocular_px(lm)) * float(k))
                 for cam, lm, k in zip(self.cameras, lms, scales) if lm is not None]
        w = self.opt.landmark_weight
        contact = self.contact if closed and w > 0 else None

        def extra(state):
            H = g = None
            cost = 0.0
            for cam, target, s in views:
                Hv, gv, cv = landmark_terms(self.model, cam, target, state, s, weight=w)
                H = Hv if H is None else H + Hv
                g = gv if g is None else g + gv
                cost += cv
            if contact is not None:
                Hv, gv, cv = contact_terms(contact, state, sigma_mm, weight=w)
                H, g, cost = H + Hv, g + gv, cost + cv
            return H, g, cost

        return extra if views and w > 0 else None

    def _overruled(self, state: State, raw0, view: int = 0) -> tuple[bool, bool]:
        """The pixels over the detector, reported: the fit and the detector disagree on whether the
        lips are closed. The fitted inner-lip aperture (FP 2.2–2.3 projected through `view`, whose
        detector landmarks are `raw0`, over
        the detector's inter-ocular distance) is closed (≤ CONTACT_APERTURE) where the detector's
        (`topology.lip_aperture`) is open (> OVERRULE_APERTURE), or the reverse: the photometric
        fit followed the image where the landmarks said otherwise (a moustache read as an open
        mouth, lips in low contrast). The landmarks still started the fit and guard it (status).
        Returns (overruled, the fit calls the lips closed, the fit more open than the detector by over
        OPEN_FLAG_MARGIN)."""
        if raw0 is None or self.fp_lips is None:
            return False, False, False
        X = self.clone.feature_points(state.P)[list(self.fp_lips)] @ state.R.T + state.t
        uv = self.cameras[view].project(X)
        fitted = float(np.linalg.norm(uv[0] - uv[1])) / float(interocular_px(raw0))
        det = float(lip_aperture(raw0))
        closed = fitted <= CONTACT_APERTURE
        over = (closed and det > OVERRULE_APERTURE) or (det <= CONTACT_APERTURE and fitted > OVERRULE_APERTURE)
        return over, closed, fitted - det > OPEN_FLAG_MARGIN

    def _closed_residual(self) -> float | None:
        """The median photometric residual (`_check_residual`: the best view's) of the accepted
        frames fitted with closed lips at the current working resolution (all accepted frames while
        fewer than FLAG_NME_AFTER were closed; None before FLAG_NME_AFTER frames): what a
        well-explained closure costs on this clip."""
        closed = self._closed_residuals.get(self.work_levels, [])
        use = closed if len(closed) >= FLAG_NME_AFTER else self._view_residuals.get(self.work_levels, [])
        return float(np.median(use)) if len(use) >= FLAG_NME_AFTER else None

    def _closure_cost(self) -> float | None:
        """The median photometric residual (`_check_residual`) of the clip's accepted frames fitted
        closed at the current working resolution, None before CLOSED_REFERENCE_AFTER of them (no fallback on open frames)."""
        closed = self._closed_residuals.get(self.work_levels, [])
        return float(np.median(closed)) if len(closed) >= CLOSED_REFERENCE_AFTER else None

    def _mouth_snr(self, images, landmarks, view: int) -> float:
        """`image_quality.mouth_snr` of `view`'s frame at its working resolution (what the fit sees:
        the frame area-resized by 2^−k, the landmarks scaled alike); NaN without landmarks."""
        if landmarks is None:
            return float("nan")
        k = self.work_levels[view]
        img = images[view]
        if k:
            img = cv2.resize(img, self.fitter.cameras[view].size, interpolation=cv2.INTER_AREA)
        return mouth_snr(img, np.asarray(landmarks, np.float64)[:, :2] * 0.5 ** k).snr

    def aperture_std(self, pyr, state: State) -> float:
        """How well the image alone fixes the inner-lip aperture at `state`, mm: the standard deviation
        of the 3D gap |FP 2.2 − FP 2.3| under the photometric cost's Gauss-Newton curvature at the finest
        level (JᵀWJ over the robust scale², every pixel an independent sample of that noise) plus the
        clone's prior on P (no landmarks, no temporal term): σ² = jᵀ(H_image + H_prior)⁻¹j, j = ∂gap/∂x.
        Low contrast, noise, blur and a small face all raise it; inf when it cannot be evaluated."""
        if self.fp_lips is None:
            return float("inf")
        f = self.fitter
        level = f.level(0, f.stride_of(0))
        masks = getattr(pyr, "masks", None)
        samples = f.samples(level, state, None if masks is None else masks[0])
        if sum(len(S) for S in samples) < self.opt.fit.min_samples:
            return float("inf")
        ev = f.evaluate(level, pyr[0], samples, state)
        H = ev.H + f.prior_terms(state, None)[0]
        i2, i3 = self.fp_lips
        d = self._fp_basis[0][i2] - self._fp_basis[0][i3] + (self._fp_basis[1][i2] - self._fp_basis[1][i3]) @ state.P
        j = np.zeros(H.shape[0])
        j[:self.clone.n_params] = (d / max(float(np.linalg.norm(d)), 1e-9)) @ (self._fp_basis[1][i2] - self._fp_basis[1][i3])
        try:
            v = float(j @ np.linalg.solve(H, j))
        except np.linalg.LinAlgError:
            return float("inf")
        return float(np.sqrt(v)) if np.isfinite(v) and v >= 0 else float("inf")

    def _flags(self) -> dict[str, bool]:
        """This frame's FRAME_FLAGS."""
        return {"lip_contact": bool(self.lip_contact[-1]), "landmark_overruled": bool(self.landmark_overruled[-1])}

    def step(self, images):
        """Track one frame of V images ((H, W, 3) BGR uint8) → FrameResult (landmarks: view 0's
        detector landmarks; flags: lip_contact, landmark_overruled)."""
        raw = self._detect(images)
        # the fit's targets: the detector's, its inner lips at contact where it calls them closed;
        # the raw landmarks stay the check (`region_nme`, status)
        fitted = [None if lm is None else contact_landmarks(lm) for lm in raw]
        lms = [None if f is None else f[0] for f in fitted]
        vb = best_view(lms)                                 # the view that sees the face best
        self.lip_contact.append(vb is not None and bool(fitted[vb][1]))
        if vb is None:            # no face: hold the last state, restart after
            self.nme.append(np.nan)
            self.check_nme.append(np.nan)
            self.landmark_overruled.append(False)
            kept = self._track_without_landmarks(images) if (self._last_ok and not self.restart) else None
            if kept is not None:  # tracked by the image alone: `ok` where the image fixes the lip gap
                return self._image_only_result(kept, raw[0])
            self.coasted.append(False)
            self._last_ok = False
            self.restart = True
            held = self.prev.copy() if self.prev is not None else \
                State(np.zeros(self.clone.n_params), np.eye(3), np.zeros(3))
            return FrameResult(held, None, Status.LOST, raw[0], flags=self._flags())
        restart = self.prev is None or self.restart
        if restart:
            self.work_levels = working_levels(lms, self.opt.fit_iod_px, self.work_levels)
        pyr = self.fitter.pyramid(self._working_images(images))
        pred = None if restart else predict(self.prev, self.prev2, self.opt.velocity_damping)
        half_profile = pred is not None and float(view_angles([self.cameras[vb]], pred)[0]) > CONTACT_VIEW_DEG
        if half_profile and self.lip_contact[-1]:
            # a half-profile's closure call is not held, nor tried (the contact band below)
            self.lip_contact[-1] = False
            lms[vb] = raw[vb]
        start = pred
        try:
            if pred is not None and self.coasted and self.coasted[-1]:
                # the detector is back after frames tracked by the image alone: its first landmarks
                # (a half-profile) do not move the start away from the track (they pulled an open mouth shut)
                raise LandmarkFitError("tracked without landmarks: start from the prediction")
            init = pred if pred is not None else pnp_pose(self.model, self.cameras[vb], lms[vb])
            k = float(landmark_sigma_scale(view_angles([self.cameras[vb]], init)[0]))   # a half-profile: less weight
            start = fit_landmarks(self.clone, self.model, self.cameras[vb], lms[vb], init, prediction=pred,
                                  sigma=self.opt.landmark_sigma * k, iterations=8).state
        except LandmarkFitError:
            if start is None:
                start = self.prev.copy() if self.prev is not None else None
        if start is None:
            start = pnp_pose(self.model, self.cameras[vb], lms[vb])
        self._sigma_scales = landmark_sigma_scale(view_angles(self.cameras, start))
        extra = self._extra(landmark_views(lms, self.cameras, start), closed=self.lip_contact[-1],
                            sigma_mm=CONTACT_SIGMA_CLOSED_MM)        # the terms of the fit kept (refine_mouth)
        res = self.fitter.fit(pyr, start, pred, extra=extra)
        det_ap = float(lip_aperture(raw[vb]))
        if (self.contact is not None and not self.lip_contact[-1] and det_ap <= CONTACT_BAND_APERTURE and not half_profile
                and res.samples >= self.opt.fit.min_samples and np.isfinite(res.residual)):
            # slightly open to the detector: fit at contact too, and let the image decide
            closed = list(lms)
            closed[vb], _ = contact_landmarks(raw[vb], aperture=np.inf)
            alt_extra = self._extra(landmark_views(closed, self.cameras, start), closed=True)
            alt = self.fitter.fit(pyr, res.state, pred, extra=alt_extra)
            ref = self._closed_residual()
            well = ref is None or self._check_residual(pyr, alt, vb) <= CONTACT_RESIDUAL_RATIO * ref
            if (alt.samples >= self.opt.fit.min_samples and well
                    and alt.residual <= (1.0 + CONTACT_RESIDUAL_TOLERANCE) * res.residual):
                res, extra = alt, alt_extra
                self.lip_contact[-1] = True
        over, fit_closed, over_open = self._overruled(res.state, raw[vb], vb)
        if over and fit_closed and self.contact is not None and not self.lip_contact[-1]:
            # the pixels call the lips closed where the detector reads them open: hold the closure
            # the image shows (contact term on, the detector's inner lips merged), from this fit
            closed = list(lms)
            closed[vb], _ = contact_landmarks(raw[vb], aperture=np.inf)
            extra = self._extra(landmark_views(closed, self.cameras, start), closed=True)
            res = self.fitter.fit(pyr, res.state, pred, extra=extra)
            self.lip_contact[-1] = True
        if (self.opt.mouth_full_res and max(self.work_levels) >= MOUTH_MIN_LEVEL
                and res.samples >= self.opt.fit.min_samples):
            res = self.refine_mouth(images, raw, res, pred, extra)
        self.landmark_overruled.append(over)
        status = Status.INIT if restart else Status.OK
        nme = region_nme(self.clone, self.cameras[vb], res.state, raw[vb])["all"]
        self.nme.append(nme)
        self.check_nme.append(nme * foreshortening(self.clone, self.cameras[vb], res.state)
                              / float(self._sigma_scales[vb]))
        beyond = (not restart and self._last_ok
                  and float(view_angles([self.cameras[vb]], pred)[0]) > MAX_LANDMARK_VIEW_DEG)
        if (res.samples < self.opt.fit.min_samples or not np.isfinite(res.residual)
                or self._diverged(self.clone, res.state, pred, self.opt)):
            kept = self._track_without_landmarks(images) if beyond else None
            if kept is not None:   # the half-profile's landmarks failed the fit; the image alone holds it
                return self._image_only_result(kept, raw[0], nme)
            self.restart = True                             # held; the next frame starts from PnP
            held = self.prev if self.prev is not None else start
            self._last_ok = False
            self.coasted.append(False)
            return FrameResult(held.copy(), res, Status.LOST, raw[0], nme, flags=self._flags())
        self.over_opened.append(bool(over_open))
        self.aperture_stds.append(self.aperture_std(pyr, res.state))
        # a closure the detector does not see, on pixels the clone explains badly (a hand over the
        # mouth, not a moustache): the image does not support it either
        # (residuals of the view that sees the face best, as every residual check: `_check_residual`)
        check_res = self._check_residual(pyr, res, vb)
        high = self._residual_high(check_res)
        if len(self._view_residuals.get(self.work_levels, [])) < FLAG_NME_AFTER:   # all it is read for
            self._all_view_residuals.setdefault(self.work_levels, []).append(check_res)
        ref = self._closed_residual()
        unsupported = (fit_closed and det_ap > CONTACT_APERTURE and ref is not None
                       and check_res > CONTACT_RESIDUAL_RATIO * ref)
        # a closure far costlier than the clip's closures (whatever the detector reads), or a mouth too
        # faint against the image's noise to confirm the detector's gap (low light)
        cost = self._closure_cost()
        unsupported |= fit_closed and cost is not None and check_res > CLOSED_RESIDUAL_RATIO * cost
        self.mouth_snrs.append(self._mouth_snr(images, raw[vb], vb))
        faint = bool(self.mouth_snrs[-1] < MIN_MOUTH_SNR)
        if over_open or unsupported or faint or self.aperture_stds[-1] > APERTURE_STD_MM \
                or self._disagrees(self.check_nme[-1], self.check_nme) or high:
            status = Status.FLAGGED
        else:
            self.residuals.append(res.residual)
            self._view_residuals.setdefault(self.work_levels, []).append(check_res)
            if fit_closed:
                self._closed_residuals.setdefault(self.work_levels, []).append(check_res)
        reentry = bool(self.coasted) and self.coasted[-1]        # the detector is back after image-only frames
        if beyond and (status == Status.FLAGGED or reentry):
            kept = self._track_without_landmarks(images)
            # the image alone passes where the half-profile's landmarks failed, or explains it better
            if (kept is not None and kept[1] <= APERTURE_STD_MM
                    and (status == Status.FLAGGED or kept[0].residual < res.residual)):
                self.over_opened.pop()
                self.aperture_stds.pop()
                return self._image_only_result(kept, raw[0], nme)
        self.prev2 = None if restart else self.prev
        self.prev = res.state
        self.restart = False
        self._last_ok = status == Status.OK
        self.coasted.append(False)
        return FrameResult(res.state, res, status, raw[0], nme, flags=self._flags())

    def _image_only_result(self, kept, landmarks0, nme=np.nan) -> FrameResult:
        """The FrameResult of a frame tracked by `_track_without_landmarks` (`kept`: its FitResult and
        aperture σ): `ok` when the image fixes the lip gap, else `flagged`; the track goes on from it."""
        res, sd = kept
        self.lip_contact[-1] = False            # no contact term in the image-only fit
        self.coasted.append(True)
        self.over_opened.append(False)
        self.aperture_stds.append(sd)
        self.prev2, self.prev = self.prev, res.state
        self.restart = False
        status = Status.OK if sd <= APERTURE_STD_MM else Status.FLAGGED
        # a `flagged` one carries the track on for at most MAX_COASTED_FLAGGED frames in a row
        self._coast_flagged = 0 if status == Status.OK else self._coast_flagged + 1
        self._last_ok = self._coast_flagged <= MAX_COASTED_FLAGGED
        return FrameResult(res.state, res, status, landmarks0, nme, flags=self._flags())


class CheckedTracker:
    """A photometric `Tracker` whose frames are checked against the landmarks of view 0: flagged
    when the fitted feature points disagree with the detector by more than `flag_nme`."""

    uses_landmarks = True

    def __init__(self, tracker, landmarker, fps: float = 25.0):
        self.inner = tracker
        self.clone, self.cameras, self.opt = tracker.clone, tracker.cameras, tracker.opt
        self.landmarker = landmarker
        self.fps = float(fps) if fps and fps > 0 else 25.0
        self.frame = 0
        self.multi_face_frames = 0

    @property
    def retried(self) -> int:
        return self.inner.retried

    @property
    def fit_cameras(self) -> list:
        return self.inner.fit_cameras

    def step(self, images) -> FrameResult:
        """Track one frame (`Tracker.step`) and check it against view 0's landmarks."""
        faces = self.landmarker.detect(cv2.cvtColor(images[0], cv2.COLOR_BGR2RGB),
                                       int(round(1000.0 * self.frame / self.fps)))
        self.frame += 1
        faces = [f for f in faces if upright(f[0])]
        self.multi_face_frames += len(faces) > 1
        lm = faces[0][0] if faces else None
        r = self.inner.step(images)
        nme = np.nan if lm is None else region_nme(self.clone, self.cameras[0], r.state, lm)["all"]
        status = r.status
        if status != Status.LOST and (lm is None or nme > self.opt.flag_nme):
            status = Status.FLAGGED
        return FrameResult(r.state, r.fit, status, lm, nme)
