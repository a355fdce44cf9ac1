"""Benchmarks behind `fapclone bench …`: each times the code path the product runs and returns a dict
(the CLI prints it as JSON).

- `bench_iteration`: one Levenberg–Marquardt evaluation of the tracker (`Fitter.evaluate`), one LM
  iteration and one visibility pass at the tracker's settings, and the Jacobian of that evaluation
  against central differences.
- `bench_fap`: codec (encode, decode) and interpretation throughput.
- `bench_track`: synthesise a recording, track it, compare with the ground truth.
- `bench_calibrate`: board detection and stereo calibration on real image pairs.
- `bench_real`: real clips, each its own clone, agreement with the detector (and with an independent
  one, `reference="dlib"`), closures, face PSNR.
- `bench_pipeline`: `track` against the landmark pass alone, with and without detection running ahead.
- `bench wild` (semi-synthetic stress with ground truth) is `tracker.wild.bench_wild`.

The scene of `bench_iteration`: the default clone, front + profile (75°) views framing the face, OpenCV
lens distortion; observed images are the clone's own texture rendered at a nearby posture and blurred.
"""
from __future__ import annotations

import dataclasses
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from render.camera import Camera, look_at
from render.errors import FapcloneError
from render.raster import rasterize
from render.shading import View, bilinear, jacobian_error

from tracker.clones.from_video import FromVideoOptions, clone_from_video
from tracker.clones.speakers import get_clone
from tracker.fap.codec import decode, encode
from tracker.fap.interpret import Interpreter
from tracker.fap.params import HEAD_FAPS, fap_matrix, stream_from_params
from tracker.fap.stream import FapStream
from tracker.landmarks.detect import detect_landmarks
from tracker.landmarks.reference import reference_landmarks
from tracker.landmarks.topology import lip_aperture
from tracker.limits import BENCH_FRAMES, BENCH_IMAGE_EDGE, BENCH_REPEAT
from tracker.rig.board_calibration import calibrate_rig
from tracker.rig.calibration import DEFAULT_FOV_DEG, Calibration, read_calibration
from tracker.rig.synth import SynthOptions, synthesize
from tracker.rig.video import open_views, rgb_frames, video_calibration
from tracker.tracking.accuracy import evaluate, load_groundtruth
from tracker.tracking.agreement import (agreement, face_psnr, read_transcripts, reference_agreement, tracked_aperture,
                                      tracked_image_aperture)
from tracker.tracking.fit import FitOptions, Fitter, State
from tracker.tracking.track import TrackOptions, track_videos


def bench_rig(clone, width: int, height: int, profile_deg: float = 75.0):
    """Front + profile cameras framing the face, and the head pose facing the front camera.

    Returns: cameras [front, profile], R_h (3, 3), t_h (3,).
    """
    lo, hi = clone.R0.min(0), clone.R0.max(0)
    centre = (lo + hi) / 2
    distance = 500.0
    f = 0.9 * min(width / (hi[0] - lo[0]), height / (hi[1] - lo[1])) * distance
    Rh = np.diag([1.0, -1.0, -1.0])            # model +y up, +z forward → camera 0 y down, facing it
    target = np.array([0.0, 0.0, distance])
    th = target - Rh @ centre
    a = np.radians(profile_deg)
    eye = target + distance * np.array([np.sin(a), 0.0, -np.cos(a)])
    R1, t1 = look_at(eye, target, up=(0.0, 1.0, 0.0))
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    dist = np.array([-0.05, 0.02, 0.0005, -0.0004, 0.0])
    cams = [Camera(K, dist, np.eye(3), np.zeros(3), (width, height), name="front"),
            Camera(K, dist, R1, t1, (width, height), name="profile")]
    return cams, Rh, th


def observed_images(clone, cameras, P, Rh, th, channels: int = 3):
    """Images of the clone's blended texture at P from each camera (numpy reference, blurred)."""

    Xw = clone.vertices(P) @ Rh.T + th
    tex = clone.blended_texture(P).astype(np.float32) / 255.0
    out = []
    for cam in cameras:
        ras = rasterize(cam, Xw, clone.faces)
        img = np.full((cam.height, cam.width, 3), 0.2, np.float32)
        m = ras.tri_id >= 0
        uv = np.einsum("nk,nkc->nc", ras.bary[m].astype(np.float64), clone.uv[clone.faces[ras.tri_id[m]]])
        Ht, Wt = tex.shape[:2]
        xy = np.stack([uv[:, 0] * Wt - 0.5, uv[:, 1] * Ht - 0.5], 1).clip(0, [Wt - 1, Ht - 1])
        img[m] = bilinear(tex, xy.astype(np.float32))[0]
        out.append(cv2.GaussianBlur(img, (0, 0), 1.0))
    return out


def iteration_setup(speaker="default", width: int = 320, height: int = 240, options=None):
    """The scene of `bench_iteration`: a Fitter at the tracker's settings (or `options`), the frame's
    pyramid and the state it is evaluated at (P = 0.5 on the first two parameters; the images show
    P + 0.2). Returns (fitter, pyramid, state)."""

    clone = get_clone(speaker)
    cams, Rh, th = bench_rig(clone, width, height)
    P = np.zeros(clone.n_params)
    P[: min(2, clone.n_params)] = 0.5
    frames = [cv2.cvtColor(np.clip(im * 255 + 0.5, 0, 255).astype(np.uint8), cv2.COLOR_RGB2BGR)
              for im in observed_images(clone, cams, P + 0.2, Rh, th)]    # as a video reader gives them
    fitter = Fitter(clone, cams, options or FitOptions())
    return fitter, fitter.pyramid(frames), State(P, Rh, th)


def _median_ms(f, repeat: int) -> tuple[float, float, float]:
    """Median and p90 wall time and median CPU time (this process) of f(), ms."""
    wall, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        f()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return (round(1e3 * float(np.median(wall)), 3), round(1e3 * float(np.percentile(wall, 90)), 3),
            round(1e3 * float(np.median(cpu)), 3))


def bench_iteration(speaker="default", width: int = 320, height: int = 240, repeat: int = 40,
                    options=None) -> dict:
    """Cost of one Levenberg–Marquardt evaluation of the tracker (`Fitter.evaluate`, i.e.
    `render.shading.evaluate`, with the Jacobian, at the finest pyramid level), of one whole LM
    iteration (evaluation + priors + damped solve + step) and of one visibility pass
    (`Fitter.samples`), at the tracker's default settings (`FitOptions()`); the Jacobian of that
    same evaluation against central differences (`render.shading.jacobian_error`); the same
    figures at the middle level. Wall and CPU (`time.process_time`) medians: on a shared machine
    the CPU figure is the one to compare.

    The scene: `bench_rig` (front + profile views with lens distortion), images of the clone's own
    blended texture at a nearby posture, blurred (`observed_images`), 8-bit as from a video.
    """
    BENCH_IMAGE_EDGE.check("width", width)
    BENCH_IMAGE_EDGE.check("height", height)
    BENCH_REPEAT.check("repeat", repeat)
    fitter, pyr, state = iteration_setup(speaker, width, height, options)
    out = {"views": len(fitter.cameras), "width": width, "height": height,
           "shading_order": fitter.opt.shading_order, "levels": []}
    for li in (0, 1) if len(pyr) > 1 else (0,):
        level = fitter.level(li, fitter.stride_of(li))
        samples = fitter.samples(level, state)
        first = fitter.evaluate(level, pyr[li], samples, state)                 # a level's first evaluation
        vis, vis90, vis_cpu = _median_ms(lambda: fitter.samples(level, state), max(5, repeat // 4))
        ev, ev90, ev_cpu = _median_ms(lambda: fitter.evaluate(level, pyr[li], samples, state, first.scale,
                                                              first.weights), repeat)
        it, _, it_cpu = _median_ms(lambda: fitter._levenberg_marquardt(level, pyr[li], samples, state, state, 1),
                                   repeat)
        views = [View(c, im, S) for c, im, S in zip(level.cameras, pyr[li], samples)]
        row = {"level": li, "stride": level.stride, "image_size": list(level.cameras[0].size),
               "samples": sum(len(S) for S in samples), "valid_samples": first.n,
               "ms_per_evaluation_median": ev, "ms_per_evaluation_p90": ev90, "ms_per_evaluation_cpu_median": ev_cpu,
               "ms_per_iteration_median": it, "ms_per_iteration_cpu_median": it_cpu,
               "ms_visibility_median": vis, "ms_visibility_p90": vis90, "ms_visibility_cpu_median": vis_cpu,
               "jacobian_max_rel_err": jacobian_error(views, fitter.clone, state.P, state.R, state.t,
                                                      dtype=fitter.opt.dtype)}
        out["levels"].append(row)
    finest = out["levels"][0]
    out.update({k: finest[k] for k in ("samples", "stride", "ms_per_evaluation_median", "ms_per_evaluation_p90",
                                       "ms_per_evaluation_cpu_median", "ms_per_iteration_median",
                                       "ms_per_iteration_cpu_median", "ms_visibility_median",
                                       "ms_visibility_cpu_median", "jacobian_max_rel_err")})
    out.update({"vertices": fitter.clone.n_vertices, "triangles": len(fitter.clone.faces),
                "texture_size": list(fitter.level(0, fitter.stride_of(0)).textures.shape[:2]),
                "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None})
    return out


# ------------------------------------------------------------------ FAP codec
def bench_stream(clone, n: int, n_faps: int = 36, fps: float = 25.0, seed: int = 0):
    """A smooth n-frame FapStream of `n_faps` FAPs: the clone's linear FAPs (strongest first) and head
    rotation from a sinusoidal P trajectory, padded if needed with eyelid/eyebrow FAPs (sinusoids)."""
    A = fap_matrix(clone)
    strength = np.abs(A).max(1)
    order = [int(k) + 1 for k in np.argsort(-strength) if strength[k] > 0]
    faps = sorted(order[:n_faps - 3] + list(HEAD_FAPS))
    rng = np.random.default_rng(seed)
    t = np.arange(n) / fps
    freq = rng.uniform(0.5, 4.0, (1, clone.n_params))
    ph = rng.uniform(0, 2 * np.pi, (1, clone.n_params))
    P = 1.5 * np.sin(2 * np.pi * freq * t[:, None] + ph)
    rot = 0.05 * np.sin(2 * np.pi * 0.3 * t[:, None] + np.array([0.0, 1.0, 2.0]))
    s = stream_from_params(clone, P, rot, fps, faps, "bench")
    extra = [k for k in (19, 20, 21, 22, 31, 32, 33, 34, 35, 36) if k not in faps][:max(0, n_faps - len(faps))]
    masks, values = s.masks.copy(), s.values.copy()
    for j, k in enumerate(extra):
        masks[:, k - 1] = True
        values[:, k - 1] = np.rint(100 * np.sin(2 * np.pi * (0.7 + 0.3 * j) * t)).astype(np.int64)
    return FapStream(fps, s.frames, masks, values, s.viseme, s.expression, "bench")


def bench_fap(frames: int = 2000, quant: int = 20, speaker="default", repeat: int = 3,
              interpret_frames: int = 200_000) -> dict:
    """Encode, decode and encode+decode frames/s of `bench_stream` (36 FAPs, 25 fps, intra period
    25), and interpretation frames/s of `interpret_frames` frames batched (per-frame masks, as
    `Interpreter.interpret_stream` passes them).

    The compiled loops are loaded (or compiled) by a first call on 50 frames (`warmup_s`); each
    figure is the best of `repeat` runs, as wall time (`*_frames_per_s`) and as this process's
    CPU time (`*_cpu_frames_per_s`: less sensitive to a shared machine's load, `load_avg`).
    """
    BENCH_FRAMES.check("frames", frames)
    c = get_clone(speaker)
    s = bench_stream(c, frames)
    w0 = time.perf_counter()
    decode(encode(bench_stream(c, 50), quant, 25).data)
    warmup = time.perf_counter() - w0

    def best(fn):
        wall = cpu = np.inf
        for _ in range(repeat):
            t, p = time.perf_counter(), time.process_time()
            out = fn()
            wall, cpu = min(wall, time.perf_counter() - t), min(cpu, time.process_time() - p)
        return out, wall, cpu

    res, e_wall, e_cpu = best(lambda: encode(s, quant, 25))
    dec, d_wall, d_cpu = best(lambda: decode(res.data))
    if not dec.stream.same_as(res.recon) or dec.warnings:
        raise FapcloneError("bench fap: the decoded stream differs from the encoder's reconstruction")
    it = Interpreter(c)
    n = int(interpret_frames)
    reps = n // s.n_frames + 1
    vals = np.tile(s.values.astype(np.float64), (reps, 1))[:n]
    masks = np.tile(s.masks, (reps, 1))[:n]
    it.interpret(vals[:10], masks[:10])
    _, i_wall, i_cpu = best(lambda: it.interpret(vals, masks))
    rate = lambda k, t: round(k / t)  # noqa: E731
    return {"faps": len(s.active), "frames": s.n_frames, "fps": s.fps, "quant": quant,
            "kbps": round(res.kbps(s.fps), 3), "i_planes": int(res.intra.sum()),
            "encode_frames_per_s": rate(frames, e_wall), "decode_frames_per_s": rate(frames, d_wall),
            "encode_decode_frames_per_s": rate(frames, e_wall + d_wall),
            "interpret_frames_per_s": rate(n, i_wall),
            "encode_cpu_frames_per_s": rate(frames, e_cpu), "decode_cpu_frames_per_s": rate(frames, d_cpu),
            "encode_decode_cpu_frames_per_s": rate(frames, e_cpu + d_cpu),
            "interpret_cpu_frames_per_s": rate(n, i_cpu),
            "warmup_s": round(warmup, 3), "load_avg": round(os.getloadavg()[0], 2)}


# ------------------------------------------------------------------ tracking
def bench_track(speaker="default", synth=None, options=None, monocular: bool = False, keep=None,
                on_progress=None) -> dict:
    """Synthesise a recording (`SynthOptions`), track it (`TrackOptions`), evaluate against the truth.

    Args:
        on_progress: optional `on_progress(stage, n, total)` callback ("synth", "track").
    Returns: tracking fps (wall and CPU; whole loop and steady, i.e. after the first frame), the
    first frame's time, the `tracker.tracking.accuracy` figures, the settings, the load average.
    """
    sopt = synth or SynthOptions(seconds=10.0, noise=2 / 255)
    options = options or TrackOptions()
    clone = get_clone(speaker)
    def stage(name):
        return None if on_progress is None else (lambda done, total: on_progress(name, done, total))

    with tempfile.TemporaryDirectory(prefix="fapclone-bench-track-") as tmp:
        out = Path(keep) if keep else Path(tmp)
        t0 = time.perf_counter()
        synthesize(clone, out, sopt, speaker=str(speaker), on_frame=stage("synth"))
        synth_s = time.perf_counter() - t0
        cal = read_calibration(out / "calib.json")
        videos = [str(out / "view0.mp4"), str(out / "view1.mp4")]
        cams = cal
        if monocular:
            cams = Calibration([cal.cameras[0]], [0], cal.info)
            videos = videos[:1]
        run = track_videos(clone, cams, videos, options, on_frame=stage("track"))
        track, st = run.track, run.stats
        if keep:
            track.save(out / "track.npz")
        result = evaluate(clone, track, load_groundtruth(out / "groundtruth.npz"))
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    return {"fps": round(st.tracking_fps, 2), "fps_cpu": round(st.tracking_fps_cpu, 2),
            "fps_steady": round(st.steady_fps, 2), "fps_steady_cpu": round(st.steady_fps_cpu, 2),
            "first_frame_seconds": round(st.first_frame_seconds, 3),
            "first_frame_cpu_seconds": round(st.first_frame_cpu_seconds, 3), **result,
            "speaker": str(speaker), "width": sopt.width, "height": sopt.height,
            "views": 1 if monocular else 2, "seconds": sopt.seconds, "noise": sopt.noise,
            "blackout": None if sopt.blackout is None else f"{sopt.blackout[0]}:{sopt.blackout[1]}",
            "light_drift": sopt.light_drift,
            "iterations_mean": float(np.mean(track.iterations)), "retried_frames": st.retried_frames,
            "synth_seconds": round(synth_s, 2), "track_seconds": round(st.seconds, 2),
            "device": options.fit.device, "load_average_1min": load}


# --------------------------------------------------------------- calibration
def bench_calibrate(data, repeat: int = 3) -> dict:
    """Best-of-`repeat` time of detecting a 9×6 chessboard and calibrating leftNN/rightNN.jpg pairs."""
    data = Path(data)
    left, right = sorted(data.glob("left*.jpg")), sorted(data.glob("right*.jpg"))
    if not left or not right:
        raise FapcloneError(f"no leftNN.jpg / rightNN.jpg images in {data}")
    times = []
    for _ in range(max(1, repeat)):
        t = time.perf_counter()
        r = calibrate_rig("chessboard:9x6:1", [[str(f) for f in left], [str(f) for f in right]],
                          warn=lambda m: None)
        times.append(time.perf_counter() - t)
    return {"bench": "calibrate", "images": len(left) + len(right), "seconds": min(times),
            "images_per_s": (len(left) + len(right)) / min(times), "rms": r.rms,
            "stereo_rms": r.stereo_rms[0], "baseline_squares": r.baselines_mm[0]}


# ------------------------------------------------------------------ real video
#: Targets of `bench real` (issue 11).
REAL_TARGETS = {"lip_aperture_r": 0.9, "landmark_nme_lips": 0.03, "face_psnr_db": 28.0,
                "tracking_fps": 15.0, "clone_seconds": 60.0}


def bench_real(videos, clone=None, transcripts=None, split: bool = False, fov_deg: float | None = None,
               options=None, on_progress=None, reference: str | None = None) -> dict:
    """Build (or take) a clone, track each real clip with it and measure agreement (tracking.agreement).

    Args:
        videos: clip paths; clone: a clone (name or file) for every clip, default each clip's own
            built from the clip (`split`: from its first half, measured on its second half).
        transcripts: `read_transcripts` CSV (default: transcripts.csv beside the first video, if any).
        options: TrackOptions.
        reference: an independent detector (`tracker.landmarks.reference.REFERENCES`, "dlib"): each
            clip's measured frames are also compared with it (`agreement.reference_agreement`:
            tracker vs reference and MediaPipe vs reference).
    Returns: per clip metrics, the overall figures and the targets met.
    """


    fov = DEFAULT_FOV_DEG if fov_deg is None else fov_deg
    options = options or TrackOptions()
    report = on_progress or (lambda stage, done, total: None)
    if transcripts is None:
        guess = Path(videos[0]).parent / "transcripts.csv"
        transcripts = guess if guess.is_file() else None
    texts = read_transcripts(transcripts) if transcripts else {}
    fixed = get_clone(clone) if clone is not None else None
    clips = []
    for i, video in enumerate(videos):
        cal = video_calibration(video, fov)
        with open_views([str(video)]) as mv:
            n_frames = mv.frame_count
        half = n_frames // 2 if split else 0
        build_s = None
        if fixed is None:
            t0 = time.perf_counter()
            frames = (0, half) if split else None
            c, rep = clone_from_video([video], options=FromVideoOptions(fov_deg=fov, frames=frames),
                                      landmarker=options.landmarker,
                                      on_progress=lambda s, d, t: report(f"clone {Path(video).stem}", d, t))
            build_s = time.perf_counter() - t0
        else:
            c = fixed
        run = track_videos(c, cal, [str(video)], options,
                           on_frame=lambda d, t: report(f"track {Path(video).stem}", d, t))
        track = run.track
        lo = half
        cam = cal.cameras[0]
        rgb = (f for n, f in rgb_frames(video) if n >= lo)
        psnr = face_psnr(c, cam, track.frames(lo, track.n_frames), rgb)
        name = Path(video).name
        text = texts.get(name) or texts.get(Path(video).stem)
        m = agreement(c, cam, track.frames(lo, track.n_frames), track.landmarks[lo:], text, psnr)
        if reference is not None:
            ref = reference_landmarks(reference, (f for n, f in rgb_frames(video) if n >= lo),
                                      on_frame=lambda d, t: report(f"{reference} {Path(video).stem}", d,
                                                                   track.n_frames - lo))
            n_ref = len(ref.detected)
            m["reference"] = {"name": reference, **reference_agreement(
                tracked_aperture(c, track.P[lo:lo + n_ref]), lip_aperture(track.landmarks[lo:lo + n_ref]),
                ref.aperture(), tracked_image_aperture(c, cam, track.frames(lo, lo + n_ref)))}
            m["reference"]["closed_by_tracker_missed"] = [lo + i for i in m["reference"]["closed_by_tracker_missed"]]
        if split:   # bilabials have no timings: closures are counted over the whole clip
            whole = agreement(c, cam, track, track.landmarks, text)
            m.update({k: whole[k] for k in ("closure_events", "closures_found", "closures_expected",
                                            "all_closures_found") if k in whole})
        m.update(video=str(video), clone=c.name, tracking_fps=round(run.stats.tracking_fps, 2),
                 tracking_fps_cpu=round(run.stats.tracking_fps_cpu, 2),
                 clone_seconds=None if build_s is None else round(build_s, 2),
                 measured_frames=[lo, track.n_frames])
        clips.append(m)
        report("clips", i + 1, len(videos))

    def agg(key, fn=np.mean):
        vals = [c[key] for c in clips if c.get(key) is not None and np.isfinite(c[key])]
        return round(float(fn(vals)), 4) if vals else None

    lips = [c["landmark_nme"].get("lips") for c in clips if "lips" in c["landmark_nme"]]
    overall = {"lip_aperture_r_mean": agg("lip_aperture_r"), "lip_aperture_r_min": agg("lip_aperture_r", np.min),
               "landmark_nme_lips_mean": round(float(np.mean(lips)), 5) if lips else None,
               "landmark_nme_lips_max": round(float(np.max(lips)), 5) if lips else None,
               "face_psnr_db_mean": agg("face_psnr_db"), "face_psnr_db_min": agg("face_psnr_db", np.min),
               "tracking_fps_mean": agg("tracking_fps"), "tracking_fps_cpu_mean": agg("tracking_fps_cpu"),
               "clone_seconds_max": agg("clone_seconds", np.max),
               "closures_found": int(sum(c["closures_found"] for c in clips)),
               "closures_expected": int(sum(c.get("closures_expected", 0) for c in clips)),
               "frames_ok": int(sum(c["frames_ok"] for c in clips)),
               "frames": int(sum(c["frames"] for c in clips))}
    if reference is not None:
        def ref_agg(who, key, fn):
            vals = [c["reference"][who][key] for c in clips if c["reference"][who][key] is not None]
            return round(float(fn(vals)), 4) if vals else None
        gaps = [c["reference"]["closed_gap_mm_median"] for c in clips
                if c["reference"]["closed_gap_mm_median"] is not None]
        overall["reference"] = {
            "name": reference,
            **{f"{who}_{key}_{fn.__name__}": ref_agg(who, key, fn) for who in ("tracker", "tracker_image", "mediapipe")
               for key in ("lip_aperture_r", "closure_recall", "closure_precision") for fn in (np.min, np.mean)},
            "closed_by_tracker_min": min((c["reference"]["closed_by_tracker"] for c in clips
                                          if c["reference"]["closed_by_tracker"] is not None), default=None),
            "closed_gap_mm_median_max": round(float(np.max(gaps)), 3) if gaps else None,
            "tracker_beats_mediapipe_r": all(
                c["reference"]["tracker"]["lip_aperture_r"] is not None
                and c["reference"]["mediapipe"]["lip_aperture_r"] is not None
                and c["reference"]["tracker"]["lip_aperture_r"] >= c["reference"]["mediapipe"]["lip_aperture_r"]
                for c in clips)}
    t = REAL_TARGETS
    met = {"lip_aperture_r": overall["lip_aperture_r_min"] is not None and overall["lip_aperture_r_min"] >= t["lip_aperture_r"],
           "landmark_nme_lips": overall["landmark_nme_lips_max"] is not None and overall["landmark_nme_lips_max"] <= t["landmark_nme_lips"],
           # None: not measured (a clip without a transcript)
           "closures": (all(c["all_closures_found"] for c in clips)
                        if all("all_closures_found" in c for c in clips) else None),
           "face_psnr_db": overall["face_psnr_db_min"] is not None and overall["face_psnr_db_min"] >= t["face_psnr_db"],
           "tracking_fps": overall["tracking_fps_mean"] is not None and overall["tracking_fps_mean"] >= t["tracking_fps"]}
    if fixed is None:
        met["clone_seconds"] = overall["clone_seconds_max"] is not None and overall["clone_seconds_max"] <= t["clone_seconds"]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    return {"clips": clips, "overall": overall, "targets": t, "targets_met": met, "split": split,
            "fov_deg": fov, "load_average_1min": load}


# ------------------------------------------------------------------ pipeline
def bench_pipeline(video, clone=None, repeat: int = 5, fov_deg: float | None = None, options=None,
                   on_progress=None) -> dict:
    """Wall time of tracking a real clip against the landmark pass alone (issue 18: track ≤ 1.15 ×).

    Per round, in turn: `detect_landmarks(video)` (what `fapclone landmarks` runs), `track_videos`
    with detection running ahead of the fit in a thread (`TrackOptions.pipeline`, the default) and
    without it (detect, then fit, frame by frame). Each opens its own landmarker (as each command
    does). The clone (default: built from the clip, `clone_from_video`) is made once, not timed.
    Medians over `repeat` rounds; the ratios (track / landmarks) are less sensitive to a shared
    machine's load than the seconds, which is why the three runs alternate.

    Returns: seconds (median, all runs) of each, the ratios (of the medians, and paired per round:
    `ratio_pipelined_per_round_median`, `speedup_per_round_median` = sequential / pipelined),
    CPU seconds (this process, all threads: less load-sensitive) and from them
    `ratio_two_free_cores_estimate` = max(fit, detection) / detection, the ratio a machine with two
    free cores would give if the overlap were perfect (fit = sequential track CPU − landmarks CPU),
    the pipelined run's stages measured per thread (`stage_cpu_seconds_median`: fit = the loop
    thread's CPU, detection = the other threads' (decoding, MediaPipe), landmarks_alone) and
    `ratio_stage_cpu` = max(fit, detection) / landmarks_alone, the overlap (`overlap_seconds_median`,
    wall: the detection thread busy, blocked on the fit, the fit starved of detections;
    `tracker.landmarks.detect.AheadTimings`), frames, tracking fps, whether the
    pipelined and sequential tracks are identical (they must be), the load average before and after.
    """
    BENCH_REPEAT.check("repeat", repeat)
    fov = DEFAULT_FOV_DEG if fov_deg is None else fov_deg
    options = options or TrackOptions()
    report = on_progress or (lambda stage, done, total: None)
    load0 = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    if clone is None:
        c, _ = clone_from_video([video], options=FromVideoOptions(fov_deg=fov), landmarker=options.landmarker)
    else:
        c = get_clone(clone)
    cal = video_calibration(video, fov)
    times = {"landmarks": [], "track_pipelined": [], "track_sequential": []}
    cpu = {k: [] for k in times}
    stage = {"fit": [], "detection": []}                 # the pipelined run's threads, CPU s
    overlap = {"busy": [], "blocked": [], "starved": []}
    tracks = {}
    for k in range(repeat):
        t, c0 = time.perf_counter(), time.process_time()
        lm = detect_landmarks(video, options.landmarker)
        times["landmarks"].append(time.perf_counter() - t)
        cpu["landmarks"].append(time.process_time() - c0)
        for name, pipe in (("track_pipelined", True), ("track_sequential", False)):
            t, c0 = time.perf_counter(), time.process_time()
            run = track_videos(c, cal, [str(video)], dataclasses.replace(options, pipeline=pipe))
            times[name].append(time.perf_counter() - t)
            cpu[name].append(time.process_time() - c0)
            tracks[name] = run.track
            if pipe:
                st = run.stats
                stage["fit"].append(st.loop_thread_cpu_seconds)
                stage["detection"].append(st.cpu_seconds - st.loop_thread_cpu_seconds)
                if st.pipeline is not None:
                    overlap["busy"].append(st.pipeline.busy_seconds)
                    overlap["blocked"].append(st.pipeline.blocked_seconds)
                    overlap["starved"].append(st.pipeline.starved_seconds)
        report("rounds", k + 1, repeat)
    med = {k: float(np.median(v)) for k, v in times.items()}
    cpu_med = {k: float(np.median(v)) for k, v in cpu.items()}
    stage_med = {k: float(np.median(v)) for k, v in stage.items()}
    # the fit stage (the loop thread) against the landmark pass alone, both CPU: with two free cores
    # and a perfect overlap, track / landmarks = max(fit, detection) / landmarks
    fit_det = max(stage_med["fit"], stage_med["detection"]) / max(cpu_med["landmarks"], 1e-9)
    # what an unshared machine with two free cores would give: detection and the rest overlap fully
    fit_cpu = max(cpu_med["track_sequential"] - cpu_med["landmarks"], 0.0)
    a, b = tracks["track_pipelined"], tracks["track_sequential"]
    same = bool(np.array_equal(a.P, b.P) and np.array_equal(a.status, b.status))
    return {"video": str(video), "frames": a.n_frames, "landmark_frames": int(len(lm.detected)),
            "repeat": repeat, **{f"{k}_seconds_median": round(v, 3) for k, v in med.items()},
            "seconds": {k: [round(x, 3) for x in v] for k, v in times.items()},
            "ratio_pipelined": round(med["track_pipelined"] / med["landmarks"], 3),
            "ratio_sequential": round(med["track_sequential"] / med["landmarks"], 3),
            # paired within each round (the three runs of a round see about the same load)
            "ratio_pipelined_per_round_median": round(float(np.median(
                np.array(times["track_pipelined"]) / np.array(times["landmarks"]))), 3),
            "speedup_per_round_median": round(float(np.median(
                np.array(times["track_sequential"]) / np.array(times["track_pipelined"]))), 3),
            "ratio_target": 1.15,
            "tracking_fps_pipelined": round(a.n_frames / med["track_pipelined"], 2),
            "cpu_seconds_median": {k: round(v, 3) for k, v in cpu_med.items()},
            "fit_cpu_seconds_estimate": round(fit_cpu, 3),
            "ratio_two_free_cores_estimate": round(max(fit_cpu, cpu_med["landmarks"]) / max(cpu_med["landmarks"], 1e-9), 3),
            "stage_cpu_seconds_median": {"fit": round(stage_med["fit"], 3), "detection": round(stage_med["detection"], 3),
                                         "landmarks_alone": round(cpu_med["landmarks"], 3)},
            "ratio_stage_cpu": round(fit_det, 3),
            "overlap_seconds_median": {k: round(float(np.median(v)), 3) if v else None for k, v in overlap.items()},
            "identical_tracks": same, "clone": c.name,
            "load_average_1min_before": load0,
            "load_average_1min_after": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
            "cpu_count": os.cpu_count()}
