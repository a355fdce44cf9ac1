"""Benchmarks behind `fapclone bench …`: each times the code path the product runs and returns a dict
(the CLI prints it as JSON).

- `bench_iteration`: one Levenberg–Marquardt evaluation of the tracker (`Fitter.evaluate`), one LM
  iteration and one visibility pass at the tracker's settings, and the Jacobian of that evaluation
  against central differences.
- `bench_fap`: codec (encode, decode) and interpretation throughput.
- `bench_track`: synthesise a recording, track it, compare with the ground truth.
- `bench_calibrate`: board detection and stereo calibration on real image pairs.

The scene of `bench_iteration`: the default clone, front + profile (75°) views framing the face, OpenCV
lens distortion; observed images are the clone's own texture rendered at a nearby posture and blurred.
"""
from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

from render.errors import FapcloneError


def bench_rig(clone, width: int, height: int, profile_deg: float = 75.0):
    """Front + profile cameras framing the face, and the head pose facing the front camera.

    Returns: cameras [front, profile], R_h (3, 3), t_h (3,).
    """
    from render.camera import Camera, look_at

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
    import cv2

    from render.raster import rasterize
    from render.shading import bilinear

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
    import cv2

    from tracker.clones.speakers import get_clone
    from tracker.tracking.fit import FitOptions, Fitter, State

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
    from render.shading import View, jacobian_error

    if width < 16 or height < 16:
        raise FapcloneError(f"--width/--height must be >= 16, got {width}x{height}")
    if repeat < 1:
        raise FapcloneError(f"--iterations must be >= 1, got {repeat}")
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
    from tracker.fap.convert import HEAD_FAPS, fap_matrix, stream_from_params
    from tracker.fap.stream import FapStream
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


def bench_fap(frames: int = 2000, quant: int = 1, speaker="default") -> dict:
    """Encode, decode and encode+decode frames/s of `bench_stream`, and batched interpretation frames/s."""
    from tracker.clones.speakers import get_clone
    from tracker.fap.codec import decode, encode
    from tracker.fap.interpret import Interpreter
    if frames < 1:
        raise FapcloneError(f"--frames must be >= 1, got {frames}")
    c = get_clone(speaker)
    s = bench_stream(c, frames)
    t0 = time.perf_counter()
    res = encode(s, quant, 25)
    t1 = time.perf_counter()
    dec = decode(res.data)
    t2 = time.perf_counter()
    if not dec.stream.same_as(res.recon):
        raise FapcloneError("bench fap: the decoded stream differs from the encoder's reconstruction")
    it = Interpreter(c)
    n = 200_000
    vals = np.tile(s.values.astype(np.float64), (n // s.n_frames + 1, 1))[:n]
    it.interpret(vals[:10], s.masks[0])  # warm the cache
    t3 = time.perf_counter()
    it.interpret(vals, s.masks[0])
    t4 = time.perf_counter()
    return {"faps": len(s.active), "frames": s.n_frames, "fps": s.fps, "quant": quant,
            "kbps": round(res.kbps(s.fps), 3),
            "encode_frames_per_s": round(s.n_frames / (t1 - t0)),
            "decode_frames_per_s": round(s.n_frames / (t2 - t1)),
            "encode_decode_frames_per_s": round(s.n_frames / (t2 - t0)),
            "interpret_frames_per_s": round(n / (t4 - t3))}


# ------------------------------------------------------------------ tracking
def bench_track(speaker="default", synth=None, options=None, monocular: bool = False, keep=None,
                on_progress=None) -> dict:
    """Synthesise a recording (`SynthOptions`), track it (`TrackOptions`), evaluate against the truth.

    Args:
        on_progress: optional `on_progress(stage, n, total)` callback ("synth", "track").
    Returns: tracking fps (wall and CPU; whole loop and steady, i.e. after the first frame), the
    first frame's time, the `tracker.tracking.evaluate` figures, the settings, the load average.
    """
    from tracker.clones.speakers import get_clone
    from tracker.rig.calibration import Calibration, read_calibration
    from tracker.rig.synth import SynthOptions, synthesize
    from tracker.tracking.evaluate import evaluate, load_groundtruth
    from tracker.tracking.track import TrackOptions, save_track, track_videos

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
        track = track_videos(clone, cams, videos, options, on_frame=stage("track"))
        if keep:
            save_track(out / "track.npz", track)
        result = evaluate(clone, track, load_groundtruth(out / "groundtruth.npz"))
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    return {"fps": round(track["tracking_fps"], 2), "fps_cpu": round(track["tracking_fps_cpu"], 2),
            "fps_steady": round(track["steady_fps"], 2), "fps_steady_cpu": round(track["steady_fps_cpu"], 2),
            "first_frame_seconds": round(track["first_frame_seconds"], 3),
            "first_frame_cpu_seconds": round(track["first_frame_cpu_seconds"], 3), **result,
            "speaker": str(speaker), "width": sopt.width, "height": sopt.height,
            "views": 1 if monocular else 2, "seconds": sopt.seconds, "noise": sopt.noise,
            "blackout": None if sopt.blackout is None else f"{sopt.blackout[0]}:{sopt.blackout[1]}",
            "light_drift": sopt.light_drift,
            "iterations_mean": float(np.mean(track["iterations"])), "retried_frames": track["retried_frames"],
            "synth_seconds": round(synth_s, 2), "track_seconds": round(track["seconds"], 2),
            "device": options.fit.device, "load_average_1min": load}


# --------------------------------------------------------------- calibration
def bench_calibrate(data, repeat: int = 3) -> dict:
    """Best-of-`repeat` time of detecting a 9×6 chessboard and calibrating leftNN/rightNN.jpg pairs."""
    from tracker.rig.calibrate import calibrate_rig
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
