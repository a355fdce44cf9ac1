"""`fapclone bench wild`: semi-synthetic stress tests of real-video tracking, with ground truth.

The recipe (`bench_wild`), as named steps:

1. **clone**: a clone built from a real clip (`clones.from_video.clone_from_video`: real texture);
2. **speech**: the clip tracked with that clone (`track_videos`): its own P sequence and head pose,
   the ground truth of every stress video (P; the head turned by the condition's yaw/pitch);
3. **play**: the clone rendered by the lit OpenGL renderer of `fapclone play` (`render.gl.Renderer`),
   composited over a real background (a photograph of `../shared/data/calib`, no face in it), through
   a pinhole camera of the condition's size (30° horizontal field of view, so a smaller image has a
   smaller face), then degraded (`degrade`: occluder, low light + noise, motion blur) and written
   as an mp4 (`tracker.rig.video.VideoWriter`);
4. **track**: `track_videos` on that video as on any real clip (landmarks auto, no ground truth);
5. **score**: per frame the P error (RMS over the parameters, in the clone's std units) and the
   inner-lip aperture error |gap − true gap| (FPs 2.2–2.3, mm); per bin (`CONDITIONS`) their
   medians and 90th percentiles over the frames `ok`, the status counts, and `ok_wrong`: frames `ok`
   whose aperture error exceeds `WRONG_GAP_MM` (a frame beyond reach must be `flagged` or `lost`,
   never `ok` with a wrong gap); and MediaPipe's own aperture error on the same frames
   (`detector_aperture_error`), the detector the tracker should do better than.

Conditions: `yaw` (a sweep −75…75°, binned by |yaw|), `pitch` (±30°), `occluder` (a microphone over
the mouth on the middle third of the frames; its bin holds the occluded frames), `hand` (a skin-coloured
hand-shaped patch), `low_light` (×0.3 light, Gaussian noise σ 6 grey levels), `blur` (a 9-px motion
blur), `size_WxH` (176×144 … 1920×1080; the reference is `size_360x288`), and `two_views_yaw`
(front + a profile camera at `PROFILE_DEG` round the head, a yaw sweep −90…90°, binned by signed
yaw: + turns towards the profile camera; beyond −60° no view sees the face: the seed's rig) and
`three_views_yaw` (a profile on each side, the same sweep).
"""
from __future__ import annotations

import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from render.camera import Camera, look_at, so3_exp, so3_log
from render.errors import FapcloneError
from tracker.limits import DEG_PER_FRAME, WILD_FRAMES

from tracker.clones.from_video import FromVideoOptions, clone_from_video
from tracker.landmarks.topology import INNER_LIP_LOWER, INNER_LIP_UPPER
from tracker.rig.calibration import Calibration, pinhole_camera
from tracker.rig.video import VideoWriter, video_calibration
from tracker.tracking.agreement import tracked_aperture
from tracker.tracking.status import STATUS_NAMES, Status
from tracker.tracking.track import TrackOptions, track_videos

#: An `ok` frame whose aperture error exceeds this is wrong (mm).
WRONG_GAP_MM = 2.0
#: The profile camera of the two-view rig, degrees round the head from the front camera.
PROFILE_DEG = 75.0
FOV_DEG = 30.0
BASE_SIZE = (360, 288)
SIZES = ((176, 144), (360, 288), (640, 480), (1280, 720), (1920, 1080))
#: Condition → bin edges of |yaw| or |pitch| (degrees), None for one bin.
CONDITIONS = {
    "yaw": (0, 15, 30, 45, 60, 75.01),
    "pitch": (0, 10, 20, 30.01),
    "occluder": None, "hand": None, "low_light": None, "blur": None,
    **{f"size_{w}x{h}": None for w, h in SIZES},
    # signed: the head turns towards the profile camera (+) or away from it (−)
    "two_views_yaw": (-90.01, -60, -30, 0, 30, 45, 60, 75, 90.01),
    "three_views_yaw": (-90.01, -75, -60, -45, -30, 0, 30, 45, 60, 75, 90.01),
}
QUICK = ("yaw", "occluder", "size_360x288")


@dataclass(frozen=True)
class WildOptions:
    """clip: the real clip the clone and the speech come from; conditions: names of `CONDITIONS`;
    frames: frames per condition's video (the speech repeats, mirrored, when longer than the clip);
    deg_per_frame: the head's angular speed in the sweeps (their length follows: 4 × amplitude / speed);
    background: a background image (default: the first `left*.jpg` of ../shared/data/calib beside the
    clip's folder, else a grey); seed: noise."""
    clip: str
    conditions: tuple[str, ...] = QUICK
    frames: int = 75
    deg_per_frame: float = 3.0
    background: str | None = None
    seed: int = 0
    profile_deg: float = PROFILE_DEG
    keep: str | None = None
    track: object = field(default=None)      # TrackOptions


def _rot(axis: int, deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def sweep(n: int, amplitude: float) -> np.ndarray:
    """(n,) degrees: 0 → +amplitude → −amplitude → 0, at constant angular speed."""
    u = np.arange(n) / max(n - 1, 1)
    return amplitude * np.interp(u, [0, 0.25, 0.75, 1.0], [0, 1, -1, 0])


def speech_indices(n: int, n_clip: int) -> np.ndarray:
    """(n,) frame of the clip played at each output frame: forward, backward, forward…"""
    period = max(2 * n_clip - 2, 1)
    k = np.arange(n) % period
    return np.where(k < n_clip, k, period - k)


def degrade(rgb: np.ndarray, condition: str, mouth, rng, occluded: bool) -> np.ndarray:
    """The condition's image degradation of an (H, W, 3) uint8 RGB frame.

    mouth: ((x, y) centre, width) of the mouth in pixels (FPs 2.2/2.3 and the corners 8.3/8.4)."""
    img = rgb
    (cx, cy), mw = mouth
    if condition in ("occluder", "hand") and occluded:
        img = img.copy()
        if condition == "occluder":      # a microphone: a dark grille head and its handle below
            r = int(round(0.75 * mw))
            cv2.line(img, (int(cx), int(cy)), (int(cx + 0.3 * r), img.shape[0]), (25, 25, 28),
                     max(2, int(0.5 * r)))
            cv2.circle(img, (int(cx), int(cy)), r, (60, 60, 66), -1, cv2.LINE_AA)
            for k in range(-r, r, max(2, r // 4)):
                cv2.line(img, (int(cx - r), int(cy + k)), (int(cx + r), int(cy + k)), (35, 35, 40), 1)
        else:                            # a hand: skin-coloured palm and fingers over the mouth
            skin = tuple(int(v) for v in np.median(rgb[int(cy - 0.9 * mw):int(cy - 0.6 * mw),
                                                       int(cx - 0.4 * mw):int(cx + 0.4 * mw)].reshape(-1, 3), 0))
            cv2.ellipse(img, (int(cx + 0.3 * mw), int(cy + 0.3 * mw)), (int(0.8 * mw), int(0.55 * mw)), 20, 0, 360,
                        skin, -1, cv2.LINE_AA)
            for k in range(4):
                y = int(cy - 0.25 * mw + k * 0.22 * mw)
                cv2.line(img, (int(cx + 0.4 * mw), y), (int(cx - 0.75 * mw), y - int(0.1 * mw)), skin,
                         max(2, int(0.2 * mw)), cv2.LINE_AA)
                cv2.line(img, (int(cx + 0.3 * mw), y + int(0.1 * mw)), (int(cx - 0.6 * mw), y),
                         tuple(int(0.8 * v) for v in skin), 1, cv2.LINE_AA)
    elif condition == "low_light":
        x = img.astype(np.float32) * 0.3 + rng.normal(0, 6.0, img.shape).astype(np.float32)
        img = np.clip(x + 0.5, 0, 255).astype(np.uint8)
    elif condition == "blur":          # a 9-px linear motion blur at 30°
        k = np.zeros((9, 9), np.float32)
        k[4, :] = 1.0
        k = cv2.warpAffine(k, cv2.getRotationMatrix2D((4.0, 4.0), 30.0, 1.0), (9, 9))
        img = cv2.filter2D(img, -1, k / k.sum())
    return img


def _background(opt: WildOptions) -> np.ndarray:
    path = opt.background
    if path is None:
        cands = sorted((Path(opt.clip).resolve().parent.parent / "calib").glob("**/left*.jpg"))
        path = str(cands[0]) if cands else None
    if path is None:
        return np.full((288, 360, 3), 110, np.uint8)
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FapcloneError(f"{path}: unreadable background image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def condition_size(name: str) -> tuple[int, int]:
    if name.startswith("size_"):
        w, h = name[5:].split("x")
        return int(w), int(h)
    return BASE_SIZE


def rig(name: str, size, head_t: np.ndarray, profile_deg: float):
    """The condition's cameras: camera 0 (the world) a pinhole of `size`; with two views also a
    profile camera at `profile_deg` round the head position `head_t`, looking at it."""
    c0 = pinhole_camera(size, FOV_DEG, name="front")
    cams = [c0]
    sides = {"two_views": (1.0,), "three_views": (1.0, -1.0)}.get(name.rsplit("_", 1)[0], ())
    for side in sides:
        a = side * np.radians(profile_deg)
        d = float(np.linalg.norm(head_t))
        eye = head_t + d * np.array([np.sin(a), 0.0, -np.cos(a)])
        R1, t1 = look_at(eye, head_t, up=(0.0, 1.0, 0.0))
        cams.append(Camera(c0.K.copy(), np.zeros(0), R1, t1, c0.size,
                           name="profile" if side > 0 else "profile_right"))
    return Calibration(cams, list(range(len(cams))), {"note": "bench wild rig", "assumed": False})


#: The sweeps' amplitudes, degrees.
SWEEPS = {"yaw": 75.0, "pitch": 30.0, "two_views_yaw": 90.0, "three_views_yaw": 90.0}


def condition_frames(name: str, opt: WildOptions) -> int:
    """Frames of a condition's video: `opt.frames`, or for a sweep 4 × amplitude / `deg_per_frame` + 1."""
    if name in SWEEPS:
        return int(np.ceil(4 * SWEEPS[name] / opt.deg_per_frame)) + 1
    return opt.frames


def _angles(name: str, n: int):
    """(yaw, pitch) degrees per frame and the binned quantity of the condition."""
    z = np.zeros(n)
    if name == "yaw":
        y = sweep(n, 75.0)
        return y, z, np.abs(y)
    if name in ("two_views_yaw", "three_views_yaw"):
        y = sweep(n, 90.0)
        return y, z, y
    if name == "pitch":
        p = sweep(n, 30.0)
        return z, p, np.abs(p)
    return z, z, None


def play_condition(clone, name: str, speech: dict, opt: WildOptions, folder: Path, background) -> dict:
    """Render one condition's video(s) into `folder`: returns the ground truth (P, rotation,
    translation (F, 3)), the bin quantity, the occluded frames and the calibration."""
    from render.gl import Renderer  # OpenGL (pyrender): loaded only to render

    n = condition_frames(name, opt)
    size = condition_size(name)
    idx = speech_indices(n, len(speech["P"]))
    P = speech["P"][idx]
    R_face = speech["R_face"]
    t_head = speech["t_head"].copy()
    yaw, pitch, quantity = _angles(name, n)
    cal = rig(name, size, t_head, opt.profile_deg)
    rot = np.array([so3_log(R_face @ _rot(1, yaw[k]) @ _rot(0, pitch[k])) for k in range(n)])
    trans = np.repeat(t_head[None], n, 0)
    occluded = np.zeros(n, bool)
    if name in ("occluder", "hand"):
        occluded[n // 3: 2 * n // 3] = True
    rng = np.random.default_rng(opt.seed)
    videos = [folder / f"{name}_view{v}.mp4" for v in range(len(cal.cameras))]
    i22, i23, i83, i84 = (clone.fp_index(k) for k in ("2.2", "2.3", "8.3", "8.4"))
    with Renderer(clone, background=background) as r:
        writers = [VideoWriter(p, 25.0, size) for p in videos]
        try:
            for k in range(n):
                Rk = so3_exp(rot[k])
                F = clone.feature_points(P[k]) @ Rk.T + trans[k]
                for cam, w in zip(cal.cameras, writers):
                    img = r.render(cam, P[k], rot[k], trans[k])
                    uv = cam.project(F[[i22, i23, i83, i84]])
                    mouth = ((uv[0] + uv[1]) / 2, float(np.linalg.norm(uv[2] - uv[3])))
                    img = degrade(img, name, mouth, rng, bool(occluded[k]))
                    w.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        except BaseException:
            for w in writers:
                w.abort()
            raise
        for w in writers:
            w.close()
    return {"P": P, "rotation": rot, "translation": trans, "quantity": quantity, "occluded": occluded,
            "calibration": cal, "videos": [str(p) for p in videos], "yaw": yaw, "pitch": pitch}


def detector_aperture_error(clone, camera, truth: dict, landmarks) -> np.ndarray:
    """(F,) mm: MediaPipe's own inner-lip gap (landmarks 13–14 of view 0) against the true one (FPs
    2.2–2.3 projected), in the image plane, in mm at the mouth's true depth (pixels × z / f); NaN
    without a face. The detector's accuracy on the same frames, for comparison with the tracker's
    (which is 3D: the lips' depth difference is invisible to a 2D gap)."""
    lm = np.asarray(landmarks, np.float64)
    i22, i23 = clone.fp_index("2.2"), clone.fp_index("2.3")
    out = np.full(len(lm), np.nan)
    for n in range(len(lm)):
        F = clone.feature_points(truth["P"][n])[[i22, i23]] @ so3_exp(truth["rotation"][n]).T + truth["translation"][n]
        z = float(camera.to_camera(F.mean(0, keepdims=True))[0, 2])
        uv = camera.project(F)
        gap_px = np.linalg.norm(lm[n, INNER_LIP_UPPER[5], :2] - lm[n, INNER_LIP_LOWER[5], :2])
        out[n] = abs(gap_px - float(np.linalg.norm(uv[0] - uv[1]))) * z / float(camera.K[0, 0])
    return out


def score(clone, truth: dict, track, edges, camera=None) -> list[dict]:
    """`track` (a `Track`) against `truth` (`play_condition`'s) per bin: frames, status counts, P error and aperture error (median, p90 over `ok` frames;
    mean over all frames), `ok_wrong` (`WRONG_GAP_MM`); with `camera` (view 0) and the track's
    landmarks also the detector's own aperture error (`detector_aperture_error`, median over the
    bin's frames with a face)."""
    det = None
    if camera is not None and track.landmarks is not None:
        det = detector_aperture_error(clone, camera, truth, track.landmarks)

    status = track.status
    ap_err = np.abs(tracked_aperture(clone, track.P) - tracked_aperture(clone, truth["P"]))
    p_err = np.sqrt(np.mean((track.P - truth["P"]) ** 2, axis=1))
    n = len(status)
    bins = []
    if edges is None:
        if truth["occluded"].any():
            bins = [("occluded", truth["occluded"]), ("not occluded", ~truth["occluded"])]
        else:
            bins = [("all", np.ones(n, bool))]
    else:
        q = truth["quantity"]
        for lo, hi in zip(edges[:-1], edges[1:]):
            bins.append((f"{round(lo):g}…{round(hi):g}°", (q >= lo) & (q < hi)))

    def stat(v, fn):
        return None if len(v) == 0 else round(float(fn(v)), 3)

    out = []
    for label, m in bins:
        ok = m & (status == Status.OK)
        out.append({"bin": label, "frames": int(m.sum()),
                    "status_counts": {s: int((status[m] == i).sum()) for i, s in enumerate(STATUS_NAMES)},
                    "ok_fraction": round(float(ok.sum() / max(m.sum(), 1)), 3),
                    "aperture_error_mm_median_ok": stat(ap_err[ok], np.median),
                    "aperture_error_mm_p90_ok": stat(ap_err[ok], lambda v: np.percentile(v, 90)),
                    "aperture_error_mm_mean_all": stat(ap_err[m], np.mean),
                    "p_error_median_ok": stat(p_err[ok], np.median),
                    "ok_wrong": int((ok & (ap_err > WRONG_GAP_MM)).sum()),
                    "detector_aperture_error_mm_median": None if det is None else
                    stat(det[m & np.isfinite(det)], np.median)})
    return out


def clip_speech(clip: str, track_options=None, on_progress=None) -> tuple:
    """The clip's clone (built from it, `FOV_DEG`) and its speech as `play_condition` plays it: {"P"
    (F, p), "R_face" (3, 3), "t_head" (3,)}, the tracked P and the median head pose of its `ok`
    frames (near-frontal on GRID; the conditions turn the head from there)."""
    topt = track_options or TrackOptions()
    report = on_progress or (lambda stage, done, total: None)
    clone, _ = clone_from_video([clip], options=FromVideoOptions(fov_deg=FOV_DEG), landmarker=topt.landmarker,
                                on_progress=lambda s, d, t: report("clone", d, t))
    real = track_videos(clone, video_calibration(clip, FOV_DEG), [clip], topt,
                        on_frame=lambda d, t: report("speech", d, t))
    good = real.track.status == Status.OK
    if good.sum() < 3:
        raise FapcloneError(f"{clip}: too few frames tracked ok to play its speech")
    return clone, {"P": real.track.P, "R_face": so3_exp(np.median(real.track.rotation[good], axis=0)),
                   "t_head": np.median(real.track.translation[good], axis=0)}


def bench_wild(opt: WildOptions, on_progress=None) -> dict:
    """The recipe of the module docstring. Returns {"clip", "clone", "conditions": {name: {"bins": […],
    "views", "size", "tracking_fps"}}, "ok_wrong" (all conditions), the settings, the load}."""
    unknown = [c for c in opt.conditions if c not in CONDITIONS]
    if unknown:
        raise FapcloneError(f"unknown condition(s) {', '.join(unknown)} (known: {', '.join(CONDITIONS)})")
    if not Path(opt.clip).is_file():
        raise FapcloneError(f"video not found: {opt.clip}")
    WILD_FRAMES.check("frames", opt.frames)
    DEG_PER_FRAME.check("deg_per_frame", opt.deg_per_frame)
    topt = opt.track or TrackOptions()
    report = on_progress or (lambda stage, done, total: None)
    t0 = time.perf_counter()
    clone, speech = clip_speech(opt.clip, topt, report)
    prep_s = time.perf_counter() - t0
    background = _background(opt)
    results = {}
    with tempfile.TemporaryDirectory(prefix="fapclone-bench-wild-") as tmp:
        folder = Path(opt.keep) if opt.keep else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        for i, name in enumerate(opt.conditions):
            truth = play_condition(clone, name, speech, opt, folder, background)
            tr = track_videos(clone, truth["calibration"], truth["videos"], topt,
                              on_frame=lambda d, t: report(f"track {name}", d, t))
            results[name] = {"views": len(truth["calibration"].cameras), "size": list(condition_size(name)),
                             "bins": score(clone, truth, tr.track, CONDITIONS[name], truth["calibration"].cameras[0]),
                             "tracking_fps": round(tr.stats.tracking_fps, 2), "warnings": list(tr.warnings)}
            report("conditions", i + 1, len(opt.conditions))
    ok_wrong = sum(b["ok_wrong"] for r in results.values() for b in r["bins"])
    occl = [b for n in ("occluder", "hand") if n in results for b in results[n]["bins"] if b["bin"] == "occluded"]
    return {"clip": str(opt.clip), "clone": clone.name, "frames_per_condition": opt.frames,
            "deg_per_frame": opt.deg_per_frame,
            "wrong_gap_mm": WRONG_GAP_MM, "conditions": results, "ok_wrong": ok_wrong,
            "occluded_frames_ok": sum(b["status_counts"]["ok"] for b in occl) if occl else None,
            "profile_deg": opt.profile_deg, "prepare_seconds": round(prep_s, 2),
            "seconds": round(time.perf_counter() - t0, 2),
            "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None}


def table(res: dict) -> str:
    """The printed table of `bench_wild`'s result (one row per condition and bin)."""
    rows = ["| condition | bin | frames | ok / init / lost / flagged | aperture error ok, median (p90) mm | "
            "P error ok, median | ok with a wrong gap | MediaPipe's aperture error, median mm |",
            "|---|---|---|---|---|---|---|---|"]
    for name, r in res["conditions"].items():
        for b in r["bins"]:
            s = b["status_counts"]
            fmt = lambda v: "—" if v is None else f"{v:.2f}"  # noqa: E731
            rows.append(f"| {name} | {b['bin']} | {b['frames']} | {s['ok']} / {s['init']} / {s['lost']} / "
                        f"{s['flagged']} | {fmt(b['aperture_error_mm_median_ok'])} "
                        f"({fmt(b['aperture_error_mm_p90_ok'])}) | {fmt(b['p_error_median_ok'])} | {b['ok_wrong']} | "
                        f"{fmt(b.get('detector_aperture_error_mm_median'))} |")
    return "\n".join(rows)
