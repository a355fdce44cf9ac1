"""A clone of a real speaker built from video (`fapclone clone from-video`).

The recipe (docs/real_video.md), each step a function below:

    1. landmarks      MediaPipe Face Landmarker on every frame (tracker.landmarks.detect);
                      several videos must show one person (`check_identity`: the rigid landmarks'
                      scale-normalised shape, IDENTITY_MM);
    2. frames         the usable ones: a face found, upright, not at the edge of the image;
    3. capture        per frame the 478 landmarks back-projected through the view's camera: the
                      face's distance from its size (a first similarity onto MediaPipe's canonical
                      face, mm, gives mm per pixel, × the focal length), each landmark's depth from
                      MediaPipe's relative z (at the scale of x); then a similarity (Umeyama) on
                      the rigid set (`topology.STATIC`) onto the canonical face: the head frame,
                      head motion removed, perspective undone as the tracker's camera will redo
                      it; what remains is the speech motion plus noise (the noise floor: the
                      jitter of the rigid points, reported);
    4. model          the guided PCA of tracker.clones.build on that capture (the chin stands in for
                      the lower-teeth point: no camera sees the teeth) → R0 + M·P, 6 parameters;
                      then the neutral is brought to lip contact (`lip_contact`): the lip modes
                      moved, least from the closest-lipped frames, until the inner lips touch (gap
                      ≤ CONTACT_MM, none crossing); a clip whose lips never close gets its closed
                      posture this way, extrapolated from the model, with a warning;
    5. mesh           tracker.clones.face_mesh: the face topology opened at the mouth and eyes, inner
                      mouth, teeth on the jaw, static skull and ears, feature points;
    6. frame fits     the clone fitted to every frame's landmarks through the view's camera (pose by
                      PnP, then P and pose by Gauss-Newton: tracker.tracking.landmark_fit);
    7. key frames     the frames whose fitted P is nearest to [a] (jaw open), [afa] (lower lip raised
                      with little jaw) and [upu] (lips protruded with little jaw), P normalised by
                      the parameter std;
    8. textures       each key texture sampled from its frame with visibility
                      (tracker.clones.video_texture), unseen texels from the neutral frame, then
                      the other key frames, then the mirror side, then inpainted; the skull and
                      ears are painted with the hair and skin colours measured around the face.
    9. lip weights    (`FromVideoOptions.lip_weights`) steps 3–8 run first on the frames whose lip
                      landmarks are unambiguous (`sure_frames`); that clone tracks every frame
                      (`lip_consistency`, the real-video tracker on the landmarks already found), and
                      where its photometric fit overrules the detector's lips (`landmark_overruled`,
                      as under a moustache) the frame's inner-lip landmarks get weight 0 and the
                      fit's stand in; steps 3–8 then run again on every frame, and again with
                      the rebuilt clone's weights until the suspect frames stop changing (at most
                      LIP_WEIGHT_ROUNDS weighings). The report's `lip_weights` gives the
                      per-frame weights and the suspect frames.

Scale: MediaPipe's canonical face (pupil distance 63.6 mm, an adult mean): a single uncalibrated
view has no absolute scale. `iod_mm` rescales the clone so its pupils are that far apart.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from render.camera import project_camera_points
from render.clone import PARTS, Clone
from render.errors import FapcloneError

from tracker.clones.build import PARAM_MEANINGS, PARAM_NAMES, guided_pca, similarity
from tracker.clones.face_mesh import ATLAS, build_face_mesh
from tracker.clones.video_texture import fill_texture, mirror_texels, sample_view, texel_map
from tracker.landmarks.detect import Landmarker, detect_landmarks, resolve_model
from tracker.landmarks.topology import (CHIN, FACE_OVAL, INNER_LIP_LOWER, INNER_LIP_UPPER, LEFT_IRIS,
                                        LIPS, LOWER_LIP, N_LANDMARKS, RIGHT_IRIS, STATIC, UPPER_LIP,
                                        canonical_face, interocular_px, lip_aperture)
from tracker.limits import IOD_MM, parameter_error
from tracker.rig.calibration import pinhole_camera
from tracker.rig.video import rgb_frames
from tracker.tracking.landmark_fit import (contact_landmarks, fit_landmarks, inner_lip_offsets, landmark_model,
                                           landmark_vertices, pnp_pose)

KEYS = ("a", "afa", "upu")
MOBILE_MM = 0.05
#: Inner-lip gap over the eye-corner distance: below CLOSED the lips touch (GRID: ≤ 0.015 on /p/),
#: a clip must open to at least MIN_OPEN somewhere to show the inner mouth.
CLOSED = 0.02
MIN_OPEN = 0.06
#: The closed posture's inner-lip gap (mm, the midline FP 2.2–2.3) is at most CONTACT_MM, and no
#: inner-lip pair crosses (upper below lower) by more than CROSS_MM.
CONTACT_MM = 0.3
CROSS_MM = 0.0
#: The parameters that may move to bring the lips to contact: all but jaw_advance (index in
#: PARAM_NAMES).
CONTACT_PARAMS = (0, 2, 3, 4, 5)
#: How hard `lip_contact` presses the whole inner-lip line together (mm per unit of parameter
#: change): gently when the neutral frame shows closed lips (only the detector's residual gap goes:
#: the lips move 0.18 mm RMS on pwij3p, still 0.47 mm from its rest frames), firmly when the clip
#: never closes (the extrapolated lips of pwij3p's frames 20–41 lie 0.89 mm RMS from the clip's real
#: rest posture, 1.35 mm when pressed gently, 3.3 mm at the closest-lipped frame).
PRESS_CLOSED_MM = 1.0
PRESS_OPEN_MM = 0.1
#: Two videos show different people when the RMS distance of their median rigid-landmark shapes
#: (head frame, scaled to the canonical face, so size does not count) exceeds IDENTITY_MM. On the six
#: GRID speakers: 0.23–0.56 mm between halves of one clip, 1.07–2.58 mm between speakers.
IDENTITY_MM = 0.8
#: At most this many weighings of the lip landmarks (`_weighted_rebuild`): pwij3p's rest frames
#: misread converge in 2 (the second confirms the first's 19 suspect frames); every closed frame of
#: the clip misread needs 4 (suspect 3, 26, 24, 24; the closed lips 8.4, 0.83, 0.77, 0.68 mm RMS from
#: the clean clone's after each rebuild, 7.2 mm believed).
LIP_WEIGHT_ROUNDS = 4
#: Landmarks nearer than this (pixels) to the image border make a frame unusable.
BORDER_PX = 2.0
#: Texels of the key textures per video pixel across the face (sharp after mipmapping at the video's scale).
TEXELS_PER_PIXEL = 3.0


class FromVideoError(FapcloneError):
    """A video that cannot give a clone (no face, too short, too static)."""


@dataclass(frozen=True)
class FromVideoOptions:
    """Settings of `clone_from_video`.

    fov_deg: horizontal field of view of uncalibrated videos; iod_mm: pupil distance to scale to
    (None: the canonical face's 63.6 mm); texture_size: atlas side in texels (None: the power of two
    nearest `TEXELS_PER_PIXEL` × the face's width in the video, 256–2048); min_frames: fewest
    usable frames; frames: optional (start, stop) frame range of every video (e.g. the first half);
    lip_weights: weight the lip landmarks by their photometric consistency (`lip_consistency`) and
    rebuild where the pixels overrule them.
    """

    fov_deg: float = 30.0
    iod_mm: float | None = None
    texture_size: int | None = None
    min_frames: int = 20
    frames: tuple[int, int] | None = None
    lip_weights: bool = True


@dataclass
class Capture:
    """The viseme capture of step 3.

    points: (N, 478, 3) head-frame shapes, mm; refs: N (video, frame) pairs; aperture: (N,)
    inner-lip gap / eye-corner distance (detector); scale: (N,) mm per pixel; static_std_mm: RMS
    temporal std of the rigid points; jitter_mm: white-noise std of the rigid points from second
    differences (the landmark noise floor).
    """

    points: np.ndarray
    refs: list
    aperture: np.ndarray
    scale: np.ndarray
    static_std_mm: float
    jitter_mm: float


def clone_from_video(videos, name: str | None = None, options: FromVideoOptions | None = None,
                     landmarker=None, landmarks=None, on_progress=None) -> tuple[Clone, dict]:
    """Build a clone from one or more videos of the same speaker (one view each).

    Args:
        videos: video paths.
        name: clone name (default: the first video's stem).
        landmarker: model file for the landmarker (tracker.landmarks.detect.resolve_model).
        landmarks: optional precomputed LandmarkTracks, one per video.
        on_progress: optional callable(stage, done, total).
    Returns:
        (clone, report): the report gives the variance explained per parameter, the noise floor,
        the key frames, the texture sources, the lip landmarks' weights (`lip_weights`: per frame,
        the suspect frames; with `FromVideoOptions.lip_weights`) and the timings.
    """
    opt = options or FromVideoOptions()
    videos = [str(v) for v in ([videos] if isinstance(videos, (str, Path)) else videos)]
    if not videos:
        raise FromVideoError("clone from-video needs at least one video")
    name = name or Path(videos[0]).stem
    report_cb = on_progress or (lambda stage, done, total: None)
    times = {}
    t0 = time.perf_counter()
    model_path = resolve_model(landmarker)
    if landmarks is None:
        landmarks = []
        with Landmarker(model_path) as lm:
            for v in videos:
                landmarks.append(detect_landmarks(v, landmarker=lm,
                                                  on_frame=lambda d, t: report_cb("landmarks", d, t)))
    times["landmarks"] = time.perf_counter() - t0
    canonical = canonical_face(model_path)
    cameras = [_camera(tr, opt.fov_deg) for tr in landmarks]
    refs = usable_frames(landmarks, opt)
    _check_frame_range(landmarks, refs, opt, videos)
    sure = sure_frames(landmarks, refs) if opt.lip_weights else refs
    if len(sure) < opt.min_frames:
        sure = refs
    clone, rep = _build(name, videos, landmarks, sure, cameras, canonical, opt, report_cb, times)
    if opt.lip_weights:
        clone, rep = _weighted_rebuild(clone, rep, name, videos, landmarks, refs, sure, cameras, canonical,
                                       opt, report_cb, times)
    times["total"] = time.perf_counter() - t0
    rep["seconds"] = {k: round(v, 2) for k, v in times.items()}
    return clone, rep


def _weighted_rebuild(clone, rep, name, videos, landmarks, refs, sure, cameras, canonical, opt, report_cb,
                      times) -> tuple[Clone, dict]:
    """Step 9's rounds: the clone (built from the `sure` frames) weighs every frame's lip landmarks
    (`lip_consistency`, always against the detector's own landmarks) and the clone is rebuilt from
    every frame on the weighted ones; again with the rebuilt clone until the suspect frames no longer
    change, at most LIP_WEIGHT_ROUNDS weighings. The report gets `lip_weights` (the weights the final
    clone was built from, the suspect count of each round)."""
    t = time.perf_counter()
    rebuild = 0.0
    used, prev, counts = None, None, []
    for _ in range(LIP_WEIGHT_ROUNDS):
        cons = lip_consistency(clone, videos, landmarks, refs, cameras,
                               on_frame=lambda d, n: report_cb("consistency", d, n))
        suspect = set(np.flatnonzero(cons.suspect).tolist())
        counts.append(len(suspect))
        if used is None and not suspect and len(sure) == len(refs):
            break                                  # the first pass had every frame and is believed
        if used is not None and suspect == prev:
            break                                  # converged: this clone was built from these weights
        t5 = time.perf_counter()
        clone, rep = _build(name, videos, cons.corrected(landmarks), refs, cameras, canonical, opt, report_cb, {})
        rebuild += time.perf_counter() - t5
        used, prev = cons, suspect
        if not suspect:
            break                                  # every frame believed: the unweighted clone
    weights = (used or cons).report()
    weights.update(first_pass_frames=len(sure), rebuilt=used is not None, rounds=len(counts),
                   suspect_per_round=counts)
    rep["lip_weights"] = weights
    times["consistency"] = time.perf_counter() - t - rebuild
    times["rebuild"] = rebuild
    return clone, rep


def _build(name, videos, landmarks, refs, cameras, canonical, opt, report_cb, times) -> tuple[Clone, dict]:
    """Steps 3–8 of the recipe on these landmarks: (clone, report); `times` gets the steps' seconds."""
    t1 = time.perf_counter()
    cap = landmark_capture(landmarks, refs, canonical.vertices, cameras)
    warnings: list[str] = []
    _check_capture(cap, opt, videos)
    identity = check_identity(cap, videos)
    if cap.aperture.min() > CLOSED:                      # the closed posture comes from the model
        warnings.append(f"{', '.join(videos)}: the lips never close (smallest inner-lip gap "
                        f"{cap.aperture.min():.3f} of the eye-corner distance, {CLOSED} counts as closed): "
                        f"the closed posture is extrapolated from the lip modes to contact")
    if opt.iod_mm is not None:
        k = _iod_scale(cap.points, opt.iod_mm)
        cap.points *= k
        cap.static_std_mm *= k
        cap.jitter_mm *= k
    labels, neutral = _labels(cap)
    subsets = {"lower_teeth": np.array([CHIN]), "static": np.array(STATIC), "lips": np.array(LIPS),
               "upper_lip": np.array(UPPER_LIP), "lower_lip": np.array(LOWER_LIP)}
    model = guided_pca(cap.points, labels, subsets, neutral=neutral)
    never_closed = bool(cap.aperture.min() > CLOSED)
    model, contact = lip_contact(model, press_mm=PRESS_OPEN_MM if never_closed else PRESS_CLOSED_MM)
    contact["extrapolated"] = never_closed
    if not contact["reached"]:
        warnings.append(f"{', '.join(videos)}: the lip modes bring the inner lips only to a "
                        f"{contact['gap_mm']:.2f} mm gap (lowest pair {contact['min_pair_gap_mm']:.2f} mm), "
                        f"not to contact")
    mesh = build_face_mesh(model.R0, model.M.reshape(N_LANDMARKS, 3, -1), canonical)
    size = opt.texture_size or atlas_size(landmarks, refs)
    times["model"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    clone = _assemble(name, mesh, model, cap, videos, opt, neutral)
    states = fit_frames(clone, landmarks, refs, cameras, on_frame=lambda d, t: report_cb("fit", d, t))
    P_fit = np.array([s.state.P for s in states])
    keys = key_frames(P_fit, clone)
    times["fit"] = time.perf_counter() - t2
    t3 = time.perf_counter()
    neutral_i = labels.index(neutral)
    textures, sources = key_textures(clone, videos, cameras, refs, states, keys, neutral_i, size,
                                     landmarks)
    times["textures"] = time.perf_counter() - t3
    key_post = P_fit[[keys[k] for k in KEYS]]
    d = np.linalg.norm(key_post[:, None] - key_post[None], axis=-1)
    sigma = max(0.5 * float(np.median(d[np.triu_indices(len(KEYS), 1)])), 0.1)
    info = dict(clone.info)
    info["key_frames"] = {k: {"video": refs[keys[k]][0], "frame": int(refs[keys[k]][1]),
                              "P": [round(float(v), 4) for v in P_fit[keys[k]]]} for k in KEYS}
    info["visemes"] = {"sil": [0.0] * clone.n_params, **{k: [float(v) for v in P_fit[keys[k]]] for k in KEYS}}
    info["texture_sources"] = sources
    clone = dataclasses.replace(clone, textures=textures, key_postures=key_post, blend_sigma=sigma, info=info)
    rep = {"name": name, "videos": videos, "frames": len(refs), **model.report(),
           "multi_face_frames": int(sum(tr.multi_face_frames for tr in landmarks)),
           "noise_floor_mm": {"static_std": round(cap.static_std_mm, 4), "jitter": round(cap.jitter_mm, 4)},
           "residual_rms_mm": round(_residual_rms(model), 4),
           "aperture_max": round(float(cap.aperture.max()), 4),
           "aperture_min": round(float(cap.aperture.min()), 4), "neutral_frame": _ref_dict(refs[neutral_i]),
           "lip_contact": contact, "identity": identity, "warnings": warnings,
           "key_frames": info["key_frames"], "texture_sources": sources,
           "landmark_fit_nme_median": round(float(np.median([s.nme for s in states])), 5),
           "vertices": clone.n_vertices, "triangles": int(len(clone.faces)),
           "fapu_mm": {k: round(v * 1024, 3) for k, v in clone.fapu().items() if k != "AU"}}
    return clone, rep


# ---------------------------------------------------------------- steps
@dataclass
class LipConsistency:
    """Step 9: the lip landmarks weighed against the pixels (`lip_consistency`).

    refs: the N (video, frame) pairs of the build; weight: (N,) the detector's lip landmarks' weight
    (1: the pixels agree, 0: the photometric fit overruled them, `LandmarkTracker.landmark_overruled`
    on a frame tracked `ok` or `init`); fitted: (N, 478, 2) the tracked clone's landmark points (pixels)
    of every frame, NaN where it was not tracked; suspect: (N,) weight < 1; status: N tracked status
    names ("ok", "init", "flagged", "lost", "untracked").
    """

    refs: list
    weight: np.ndarray
    fitted: np.ndarray
    status: list

    @property
    def suspect(self) -> np.ndarray:
        return self.weight < 1.0

    def corrected(self, tracks) -> list:
        """The tracks with every weighted frame's inner-lip landmarks (`topology.INNER_LIP_UPPER` and
        `INNER_LIP_LOWER`, x and y; z kept) moved to w · detector + (1 − w) · photometric fit. The
        outer lips stay the detector's: a moustache or low contrast misleads it at the lip line,
        and on pwij3p's misread rest frames moving the outer lips too left the rebuilt closed lips
        0.32 mm RMS from the clean clone's, against 0.24 mm (docs/real_video.md)."""
        out = [dataclasses.replace(tr, points=tr.points.copy()) for tr in tracks]
        lips = np.array(INNER_LIP_UPPER + INNER_LIP_LOWER)
        for (v, n), w, F in zip(self.refs, self.weight, self.fitted):
            if w < 1.0:
                p = out[v].points[n]
                p[lips, :2] = (w * p[lips, :2] + (1.0 - w) * F[lips]).astype(p.dtype)
        return out

    def report(self) -> dict:
        s = np.flatnonzero(self.suspect)
        return {"suspect": int(len(s)), "frames": len(self.refs),
                "suspect_frames": [_ref_dict(self.refs[i]) for i in s],
                "weights": [round(float(w), 3) for w in self.weight]}


def sure_frames(tracks, refs) -> list:
    """The frames whose lip landmarks the first pass of `lip_consistency` trusts outright: the
    detector's inner-lip aperture (`topology.lip_aperture`) at most CLOSED or above
    `real.CONTACT_BAND_APERTURE` (0.06 of the eye-corner distance). Between lies what a moustache,
    a beard or low contrast makes of closed lips (0.04–0.05), and the transitions into and out of a
    closure: those frames are left to the pixels."""
    from tracker.tracking.real import CONTACT_BAND_APERTURE
    out = []
    for v, n in refs:
        a = float(lip_aperture(tracks[v].points[n]))
        if a <= CLOSED or a > CONTACT_BAND_APERTURE:
            out.append((v, n))
    return out


class _ReplayDetector:
    """A landmarker (`.detect(rgb, t_ms)`) that returns a LandmarkTrack's frames in order, from `start`."""

    def __init__(self, track, start: int):
        self.track, self.n = track, start

    def detect(self, rgb, t_ms):
        n, self.n = self.n, self.n + 1
        if n >= self.track.n_frames or not self.track.detected[n]:
            return []
        return [(self.track.points[n].astype(np.float32),)]


def lip_consistency(clone: Clone, videos, tracks, refs, cameras, on_frame=None) -> LipConsistency:
    """Step 9: the photometric consistency of the lip landmarks. The first clone (its textures made
    from these landmarks) tracks every video with the real-video tracker (`real.LandmarkTracker`,
    the detector replaced by the landmarks already found): where its photometric fit follows the
    image against the detector (`landmark_overruled`: one calls the lips closed, the other open —
    a moustache, a beard, lipstick, low contrast) on a frame tracked `ok` or `init`, the frame's lip landmarks
    get weight 0 and the fit's inner lips stand in for them (`LipConsistency.corrected`)."""
    from tracker.tracking.real import LandmarkTracker     # tracker.tracking imports the clones' helpers
    from tracker.tracking.status import Status
    from tracker.tracking.track import TrackOptions

    verts = landmark_vertices(clone)
    index = {r: i for i, r in enumerate(refs)}
    weight = np.ones(len(refs))
    fitted = np.full((len(refs), N_LANDMARKS, 2), np.nan)
    status = ["untracked"] * len(refs)
    done = 0
    for v in sorted({v for v, _ in refs}):
        ns = [n for vv, n in refs if vv == v]
        lo, hi = min(ns), max(ns)
        tk = LandmarkTracker(clone, [cameras[v]], TrackOptions(), _ReplayDetector(tracks[v], lo),
                             fps=tracks[v].fps)
        for n, rgb in rgb_frames(videos[v], range(lo, hi + 1)):
            r = tk.step([cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)])
            i = index.get((v, n))
            if i is None:
                continue
            status[i] = r.status.label
            st = r.state
            X = (clone.R0[verts] + clone.M3[verts] @ st.P) @ st.R.T + st.t
            fitted[i] = project_camera_points(cameras[v], cameras[v].to_camera(X))
            if tk.landmark_overruled[-1] and r.status in (Status.OK, Status.INIT):
                weight[i] = 0.0
            done += 1
            if on_frame is not None:
                on_frame(done, len(refs))
    return LipConsistency(list(refs), weight, fitted, status)


def atlas_size(tracks, refs) -> int:
    """The texture atlas side for these frames: the power of two nearest TEXELS_PER_PIXEL × the
    median face width (landmark extent, pixels) over the face's share of the atlas width, 256–2048."""
    widths = [np.ptp(tracks[v].points[n][:, 0]) for v, n in refs]
    want = TEXELS_PER_PIXEL * float(np.median(widths)) / 0.9
    return int(np.clip(2 ** round(np.log2(max(want, 1.0))), 256, 2048))



def _camera(track, fov_deg):
    return pinhole_camera(track.size, fov_deg)


def usable_frames(tracks, opt: FromVideoOptions) -> list[tuple[int, int]]:
    """(video, frame) of every frame with a face inside the image (optionally in opt.frames)."""
    refs = []
    for v, tr in enumerate(tracks):
        lo, hi = (0, tr.n_frames) if opt.frames is None else opt.frames
        W, H = tr.size
        for n in range(max(lo, 0), min(hi, tr.n_frames)):
            if not tr.detected[n]:
                continue
            p = tr.points[n]
            if (p[:, 0].min() < BORDER_PX or p[:, 1].min() < BORDER_PX or p[:, 0].max() > W - 1 - BORDER_PX
                    or p[:, 1].max() > H - 1 - BORDER_PX):
                continue
            refs.append((v, n))
    return refs


def _check_frame_range(tracks, refs, opt: FromVideoOptions, videos) -> None:
    """A frame range past every video's end is a parameter error (not an empty capture); too few
    usable frames is said before the capture is built."""
    if opt.frames is not None and all(opt.frames[0] >= tr.n_frames for tr in tracks):
        n = max(tr.n_frames for tr in tracks)
        raise parameter_error("frames", f"{opt.frames[0]}:{opt.frames[1]} starts after the last frame "
                                        f"({n} frames in {', '.join(videos)})", FromVideoError)
    if len(refs) < opt.min_frames:
        raise FromVideoError(f"{', '.join(videos)}: {len(refs)} usable frames (a face, upright, inside the image; "
                             f"at least {opt.min_frames} are needed to build a clone)")


def back_project(points: np.ndarray, camera, mm_per_px: float) -> np.ndarray:
    """(478, 3) camera-frame points (mm, OpenCV axes) of one frame's landmarks (pixels + relative
    depth): the face at distance f·mm_per_px, each landmark at that distance plus its relative depth
    in mm, on its pixel's ray (the camera's distortion is ignored: uncalibrated views have none)."""
    K = camera.K
    Z = K[0, 0] * mm_per_px + points[:, 2] * mm_per_px
    x = (points[:, 0] - K[0, 2]) / K[0, 0]
    y = (points[:, 1] - K[1, 2]) / K[1, 1]
    return np.stack([x * Z, y * Z, Z], 1)


def landmark_capture(tracks, refs, canonical_mm: np.ndarray, cameras) -> Capture:
    """Step 3: every usable frame's landmarks in the head frame (see the module docstring)."""
    static = np.array(STATIC)
    flip = np.array([1.0, -1.0, -1.0])                       # OpenCV camera axes → y up, z to the camera
    pts, scales, aper = [], [], []
    for v, n in refs:
        p = tracks[v].points[n].astype(np.float64)
        X = p * flip                                         # weak perspective, pixels
        s, _, _ = similarity(X[static], canonical_mm[static])
        Xc = back_project(p, cameras[v], s) * flip
        s2, R, t = similarity(Xc[static], canonical_mm[static])
        pts.append(s2 * Xc @ R.T + t)
        scales.append(s)
        aper.append(float(lip_aperture(p)))
    Q = np.array(pts)
    S = Q[:, static]
    static_std = float(np.sqrt(((S - S.mean(0)) ** 2).sum(-1).mean()))
    if len(Q) >= 3:
        d2 = S[2:] - 2 * S[1:-1] + S[:-2]
        jitter = float(np.sqrt((d2 ** 2).sum(-1).mean() / 6.0))    # white noise: var(d²x) = 6σ²
    else:
        jitter = float("nan")
    return Capture(Q, list(refs), np.array(aper), np.array(scales), static_std, jitter)


def _check_capture(cap: Capture, opt: FromVideoOptions, videos) -> None:
    n = len(cap.refs)
    if n < opt.min_frames:
        raise FromVideoError(f"{', '.join(videos)}: {n} usable frames (a face, upright, inside the image; at "
                             f"least {opt.min_frames} are needed to build a clone)")
    if cap.aperture.max() < MIN_OPEN:
        raise FromVideoError(f"{', '.join(videos)}: no open-mouth frame (largest inner-lip gap "
                             f"{cap.aperture.max():.3f} of the eye-corner distance, {MIN_OPEN} needed): the "
                             f"speaker must speak")


def check_identity(cap: Capture, videos) -> dict:
    """Refuse videos of different people: per video the median shape of the rigid landmarks
    (`topology.STATIC`, head frame: already scaled onto the canonical face, so the face's size and
    distance do not count), compared pairwise by RMS point distance (mm); above IDENTITY_MM the
    build stops and says which videos differ. Returns the largest distance and its pair."""
    vids = np.array([v for v, _ in cap.refs])
    present = sorted(set(vids.tolist()))
    if len(present) < 2:
        return {"videos": len(present), "max_shape_distance_mm": 0.0}
    static = list(STATIC)
    med = {v: np.median(cap.points[vids == v][:, static], 0) for v in present}
    worst, pair = 0.0, (present[0], present[0])
    for i, a in enumerate(present):
        for b in present[i + 1:]:
            d = float(np.sqrt(((med[a] - med[b]) ** 2).sum(-1).mean()))
            if d > worst:
                worst, pair = d, (a, b)
    if worst > IDENTITY_MM:
        a, b = pair
        raise FromVideoError(f"{videos[a]} and {videos[b]} show different people: their rigid face "
                             f"landmarks (eyes, nose bridge, forehead, scale-normalised) differ by "
                             f"{worst:.2f} mm RMS (one person: under {IDENTITY_MM} mm); build one clone per person")
    return {"videos": len(present), "max_shape_distance_mm": round(worst, 3),
            "pair": [videos[pair[0]], videos[pair[1]]]}


def inner_lip_gaps(R: np.ndarray) -> tuple[np.ndarray, float]:
    """The inner-lip gaps of a (478, 3) head-frame shape (mm, y up): per pair of the inner-lip loop
    (upper point i over lower point i, corners left out) the upper's height above the lower's (< 0:
    the lips cross), and the midline gap |FP 2.2 − FP 2.3| (landmarks 13–14, 3-D)."""
    mid = float(np.linalg.norm(R[INNER_LIP_UPPER[5]] - R[INNER_LIP_LOWER[5]]))
    return inner_lip_offsets(R)[:, 1], mid


def lip_contact(model, params=CONTACT_PARAMS, contact_mm: float = CONTACT_MM, press_mm: float = PRESS_OPEN_MM):
    """Bring the model's neutral (P = 0) to inner-lip contact.

    Minimises |δ|² + Σ_i (g_i(δ)/press_mm)² over the shift δ of the `params` (in units of their std,
    the guided PCA's scores having std 1), where g(δ) are the inner-lip pair gaps of
    R0 + M·δ (`inner_lip_gaps`, linear in δ), subject to g_i ≥ −CROSS_MM (no interpenetration) and
    the midline gap ≤ `contact_mm`: the lips are pressed together along their whole line with the
    least change from the chosen neutral frame. When the neutral frame was closed this is a small
    correction (0.1–0.5 mm of the detector's residual gap); a clip that never closes gets its closed
    posture by extrapolating the lip modes. The model is returned re-centred (R0 += M·δ, scores −= δ).

    Returns:
        (model, report): report has the gaps before and after (mm), δ and `reached` (False: the
        constraints could not be met; the best shift is kept when it improves on the frame).
    """
    from scipy.optimize import minimize  # scipy's subpackages: slow to import, only here

    n = model.R0.shape[0]
    M3 = model.M.reshape(n, 3, -1)
    idx = list(params)
    g0, mid0 = inner_lip_gaps(model.R0)
    G = inner_lip_offsets(M3)[:, 1][:, idx]                   # (pairs, k) d gap / d δ, mm per std
    m_up, m_lo = INNER_LIP_UPPER[5], INNER_LIP_LOWER[5]

    def shape(d):
        return model.R0 + M3[:, :, idx] @ d

    def mid_gap(d):
        R = shape(d)
        return float(np.linalg.norm(R[m_up] - R[m_lo]))

    scale = press_mm
    fun = lambda d: float(d @ d + (((g0 + G @ d) / scale) ** 2).sum())
    jac = lambda d: 2 * d + 2 * G.T @ ((g0 + G @ d) / scale ** 2)
    cons = [{"type": "ineq", "fun": lambda d: g0 + G @ d + CROSS_MM, "jac": lambda d: G},
            {"type": "ineq", "fun": lambda d: contact_mm - mid_gap(d)}]
    res = minimize(fun, np.zeros(len(idx)), jac=jac, constraints=cons, method="SLSQP",
                   options={"maxiter": 200, "ftol": 1e-10})
    d = res.x if np.all(np.isfinite(res.x)) else np.zeros(len(idx))
    delta = np.zeros(model.M.shape[1])
    delta[idx] = d
    R0 = model.R0 + (model.M @ delta).reshape(n, 3)
    g1, mid1 = inner_lip_gaps(R0)
    reached = bool(mid1 <= contact_mm + 1e-3 and g1.min() >= -CROSS_MM - 1e-3)
    if not reached and not (mid1 < mid0 and g1.min() >= min(g0.min(), 0.0) - 1e-3):
        delta[:] = 0.0                                        # no better than the frame: keep it
        R0, g1, mid1 = model.R0, g0, mid0
    out = dataclasses.replace(model, R0=R0, scores=model.scores - delta)
    return out, {"reached": reached, "gap_mm_before": round(mid0, 3), "gap_mm": round(mid1, 3),
                 "min_pair_gap_mm": round(float(g1.min()), 3), "max_pair_gap_mm": round(float(g1.max()), 3),
                 "shift_std": [round(float(v), 3) for v in delta]}


def _iod_scale(points: np.ndarray, iod_mm: float) -> float:
    IOD_MM.check("iod_mm", iod_mm, FromVideoError)
    d = np.linalg.norm(points[:, LEFT_IRIS] - points[:, RIGHT_IRIS], axis=-1)
    return iod_mm / float(np.median(d))


def _labels(cap: Capture) -> tuple[list[str], str]:
    """Frame labels "v:frame" and the neutral one: among closed-lip frames, the one nearest the
    median closed shape (lips and jaw)."""
    labels = [f"{v}:{n}" for v, n in cap.refs]
    closed = np.flatnonzero(cap.aperture <= max(CLOSED, np.quantile(cap.aperture, 0.05)))
    if closed.size == 0:
        closed = np.array([int(np.argmin(cap.aperture))])
    pts = cap.points[closed][:, list(LIPS) + [CHIN]]
    med = np.median(pts, 0)
    best = closed[int(np.argmin(((pts - med) ** 2).sum((1, 2))))]
    return labels, labels[best]


def _residual_rms(model) -> float:
    """RMS (mm per point) of the registered capture minus its 6-parameter reconstruction."""
    N, n, _ = model.registered.shape
    rec = model.R0.reshape(-1) + model.scores @ model.M.T
    return float(np.sqrt(((model.registered.reshape(N, -1) - rec) ** 2).sum(1).mean() / n))


def _ref_dict(ref) -> dict:
    return {"video": int(ref[0]), "frame": int(ref[1])}


def _assemble(name, mesh, model, cap: Capture, videos, opt, neutral) -> Clone:
    """The clone with placeholder grey textures (replaced by `key_textures`)."""
    V = len(mesh.R0)
    M = mesh.M
    mobile = np.linalg.norm(M.reshape(V, 3, -1), axis=(1, 2)) > MOBILE_MM
    lo, hi = model.scores.min(0), model.scores.max(0)
    pad = 0.15 * (hi - lo)
    p = M.shape[1]
    tex = np.full((len(KEYS), 16, 16, 3), 128, np.uint8)
    info = {"source": "video", "videos": videos, "frames": len(cap.refs), "neutral": neutral,
            "landmarks": {"topology": "mediapipe-478", "vertices": mesh.landmark_vertices.tolist()},
            "camera": {"fov_deg": opt.fov_deg}, "param_std": [float(v) for v in model.scores.std(0)],
            "variance_explained": model.report(),
            "noise_floor_mm": {"static_std": cap.static_std_mm, "jitter": cap.jitter_mm}}
    key_post = np.zeros((len(KEYS), p))
    key_post[0, 0], key_post[1, 5], key_post[2, 2] = 1.0, -1.0, 1.0
    return Clone(name=name, R0=mesh.R0, M=M, faces=mesh.faces, uv=mesh.uv, part=mesh.part, mobile=mobile,
                 textures=tex, key_postures=key_post, texture_names=KEYS, blend_sigma=1.0,
                 param_names=PARAM_NAMES, param_meanings=PARAM_MEANINGS,
                 param_ranges=np.stack([lo - pad, hi + pad], 1), fp_labels=mesh.fp_labels,
                 fp_vertices=mesh.fp_vertices, fp_weights=mesh.fp_weights, info=info)


def fit_frames(clone: Clone, tracks, refs, cameras, on_frame=None) -> list:
    """Step 6: the landmark fit of every usable frame (warm-started along each video); where the
    detector calls the lips closed, its inner-lip points are brought to contact first
    (`landmark_fit.contact_landmarks`), so the closed-lip texture is sampled on closed geometry."""
    model = landmark_model(clone)
    out = []
    prev = None
    for i, (v, n) in enumerate(refs):
        lm, _ = contact_landmarks(tracks[v].points[n])          # closed lips fitted (and textured) at contact
        cont = prev is not None and prev[0] == v and prev[1] == n - 1
        init = prev[2].state if cont else pnp_pose(model, cameras[v], lm)
        fit = fit_landmarks(clone, model, cameras[v], lm, init, iterations=15)
        out.append(fit)
        prev = (v, n, fit)
        if on_frame is not None:
            on_frame(i + 1, len(refs))
    return out


def key_frames(P: np.ndarray, clone: Clone) -> dict[str, int]:
    """Step 7: indices of the [a], [afa], [upu] frames (see the module docstring)."""
    std = np.maximum(P.std(0), 1e-9)
    Z = (P - np.median(P, 0)) / std
    jaw = Z[:, 0]
    low_jaw = jaw <= np.median(jaw)
    keys = {"a": int(np.argmax(jaw))}
    score_upu = np.where(low_jaw, Z[:, 2], -np.inf)
    score_upu[keys["a"]] = -np.inf
    keys["upu"] = int(np.argmax(score_upu))
    score_afa = np.where(low_jaw, -Z[:, 5] - 0.5 * np.abs(Z[:, 2]), -np.inf)
    score_afa[[keys["a"], keys["upu"]]] = -np.inf
    keys["afa"] = int(np.argmax(score_afa))
    return keys


def key_textures(clone: Clone, videos, cameras, refs, fits, keys: dict, neutral_i: int, size: int,
                 tracks) -> tuple[np.ndarray, dict]:
    """Step 8: the three key textures (K, size, size, 3) uint8 and where their texels came from."""
    tmap = texel_map(clone, (size, size))
    mirror = mirror_texels(clone, tmap)
    order = [keys[k] for k in KEYS]
    need = sorted(set(order + [neutral_i]))
    wanted: dict[int, set[int]] = {}
    for i in need:
        v, n = refs[i]
        wanted.setdefault(v, set()).add(n)
    frames = {v: dict(rgb_frames(videos[v], ns)) for v, ns in wanted.items()}
    sample_parts = [PARTS.index(p) for p in ("skin", "eye", "mouth_cavity")]   # teeth: painted
    samples = {}
    for i in need:
        v, n = refs[i]
        st = fits[i].state
        samples[i] = sample_view(clone, tmap, cameras[v], st.P, st.R, st.t, frames[v][n], sample_parts)
    paint, colours = _painted_parts(clone, tmap, frames, refs, fits, cameras, keys, tracks)
    textures, sources = [], {}
    for k in KEYS:
        i = keys[k]
        chain = [samples[i], samples[neutral_i]] + [samples[keys[o]] for o in KEYS if o != k]
        chain.append(paint)
        img, rep = fill_texture(tmap, chain, mirror)
        textures.append(img)
        sources[k] = rep
    sources["colours"] = colours
    return np.stack(textures), sources


def _painted_parts(clone, tmap, frames, refs, fits, cameras, keys, tracks):
    """A texture painting the skull/ears (hair above the face oval, skin for the ears) and the
    unseen inner mouth (the darkest inner-mouth colour seen, teeth ivory), and its mask."""
    i = keys["a"]
    v, n = refs[i]
    img = frames[v][n]
    lm = tracks[v].points[n]
    top = lm[10, :2]
    centre = lm[list(FACE_OVAL), :2].mean(0)
    up = (top - centre) / max(np.linalg.norm(top - centre), 1e-6)
    iod = float(interocular_px(lm))
    hair_pts = top + up * 0.6 * iod + np.outer(np.linspace(-0.3, 0.3, 7) * iod, [up[1], -up[0]])
    hair = _mean_colour(img, hair_pts)
    cheek = _mean_colour(img, lm[[50, 280, 205, 425], :2])
    inner = _inner_mouth_colour(img, lm)
    part_of_texel = np.full(tmap.tri.shape, -1, np.int64)
    cov = tmap.covered
    part_of_texel[cov] = clone.part[clone.faces[tmap.tri[cov], 0]]
    tex = np.zeros(tmap.tri.shape + (3,), np.float32)
    mask = np.zeros(tmap.tri.shape, bool)
    skull = part_of_texel == PARTS.index("skull")
    u0, v0, u1, v1 = ATLAS["ears"]
    ys, xs = np.nonzero(skull)
    is_ear = (xs / tmap.tri.shape[1] >= u0) & (ys / tmap.tri.shape[0] >= v0)
    tex[ys, xs] = np.where(is_ear[:, None], cheek, hair)
    mask |= skull
    for name, colour in (("mouth_cavity", inner), ("upper_teeth", (214, 204, 186)), ("lower_teeth", (206, 196, 178))):
        m = part_of_texel == PARTS.index(name)
        tex[m] = colour
        mask |= m
    return (tex, mask), {"hair": [round(float(c), 1) for c in hair], "skin": [round(float(c), 1) for c in cheek],
                         "inner_mouth": [round(float(c), 1) for c in inner]}


def _mean_colour(img: np.ndarray, pts: np.ndarray) -> np.ndarray:
    H, W = img.shape[:2]
    p = np.rint(pts).astype(int)
    p[:, 0] = p[:, 0].clip(0, W - 1)
    p[:, 1] = p[:, 1].clip(0, H - 1)
    return np.median(img[p[:, 1], p[:, 0]].astype(np.float32), 0)


def _inner_mouth_colour(img: np.ndarray, lm: np.ndarray) -> np.ndarray:
    """Median colour of the darkest third of the pixels inside the inner-lip loop (the cavity)."""
    loop = list(INNER_LIP_UPPER) + list(INNER_LIP_LOWER[-2:0:-1])
    poly = np.rint(lm[loop, :2]).astype(np.int32)
    m = np.zeros(img.shape[:2], np.uint8)
    cv2.fillPoly(m, [poly], 1)
    px = img[m > 0].astype(np.float32)
    if len(px) < 5:
        return np.array([60.0, 25.0, 30.0])
    lum = px @ np.array([0.299, 0.587, 0.114])
    dark = px[lum <= np.quantile(lum, 0.33)]
    return np.median(dark, 0)
