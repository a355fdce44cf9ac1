"""`fapclone demo [--out DIR] [--quick]`: the whole system on the embedded `default` speaker.

    synthesise a two-view recording of `default` (36 s; --quick: 6 s)       recording/
      → track it (tracker.track.track_videos)                               track.npz, track.csv
      → FAP stream of the track (33 speech FAPs + head rotation 48–50)      speech.fap
      → low-delay bitstream (fap_quant --quant)                             speech.fba
      → decode → interpret (eq. 2) with `default` and with `other`          decoded.fap
      → original view | reconstructed (default) | `other` clone             side_by_side.mp4
      → fitted model drawn on both views                                    overlay.mp4
      → rate–distortion of the tracked stream (Fig. 7)                      rate_distortion.png/.csv/.json
      → cross-clone closures (Fig. 6)                                       cross_clone.png/.json
      → tracking accuracy, fps, bit rates, PSNRs                            summary.json (+ printed)

Playback pose: the decoded head rotation (FAPs 48–50) with the tracked translation (FAPs carry no
translation); `other` is placed by its own rig framing plus the tracked translation offset.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from render.files import atomic_write
from render.errors import FapcloneError

from .cliutil import progress


def register(commands, bench) -> None:
    p = commands.add_parser("demo", help="synthesise, track, code, decode, interpret, play back (the whole paper)")
    p.add_argument("--out", default="demo", help="output folder (default: ./demo)")
    p.add_argument("--quick", action="store_true", help="6 s instead of 36 s (≤ 3 min)")
    p.add_argument("--seconds", type=float, default=None, help="recording length (overrides --quick)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quant", type=int, default=1, help="fap_quant of speech.fba (1..31, default 1)")
    p.add_argument("--json", action="store_true", help="print summary.json instead of the text summary")
    p.set_defaults(func=cmd_demo)


class _Steps:
    """Prints each step's name and duration on stderr."""

    def __init__(self):
        self.times: dict[str, float] = {}

    def __call__(self, name):
        self.name = name
        print(f"fapclone demo: {name} …", file=sys.stderr, flush=True)
        return self

    def __enter__(self):
        self.t0 = time.perf_counter()

    def __exit__(self, *exc):
        self.times[self.name] = round(time.perf_counter() - self.t0, 2)


def synth_step(clone, out: Path, seconds: float, seed: int) -> dict:
    from .synth import SynthOptions, synthesize
    opt = SynthOptions(seconds=seconds, seed=seed)
    with progress(opt.n_frames, "synth", disable=False) as bar:
        return synthesize(clone, out, opt, speaker="default", progress=lambda n: bar.update(1))


def track_step(clone, rec: Path, out: Path) -> dict:
    """Track the recording's two views; write track.npz/.csv; returns the track dict."""
    from .track import save_track, track_videos
    track = track_videos(clone, rec / "calib.json", [str(rec / "view0.mp4"), str(rec / "view1.mp4")],
                         progress=True)
    save_track(out / "track.npz", track, csv=out / "track.csv")
    return track


def accuracy_step(clone, track: dict, rec: Path) -> dict:
    """Tracking accuracy against the recording's ground truth (tracker.evaluate)."""
    from .evaluate import evaluate
    return evaluate(clone, track, rec / "groundtruth.npz")


def placed_like(src, dst, camera, translation: np.ndarray) -> np.ndarray:
    """(F, 3) translations placing clone `dst` as `src` was placed by `translation` (F, 3): dst's
    own rig framing (its face centre in front of camera 0) plus src's offset from its framing."""
    from .synth import rig
    _, _, t_src = rig(src, camera.width, camera.height)
    _, _, t_dst = rig(dst, camera.width, camera.height)
    return t_dst + (np.asarray(translation) - t_src)


def overlay_frame(image, clone, camera, P, rotation, translation, alpha: float = 0.35) -> np.ndarray:
    """(H, W, 3) uint8 RGB: the fitted wireframe blended at `alpha` over the image, then the lip
    contours and feature points drawn opaque (render.overlay)."""
    from render.overlay import draw_feature_points, draw_lip_contours, draw_wireframe
    wire = draw_wireframe(image, clone, camera, P, rotation, translation)
    img = (image * (1 - alpha) + wire * alpha + 0.5).astype(np.uint8)
    img = draw_lip_contours(img, clone, camera, P, rotation, translation)
    return draw_feature_points(img, clone, camera, P, rotation, translation)


def _frames(path: Path):
    import cv2
    cap = cv2.VideoCapture(str(path))
    try:
        while True:
            ok, f = cap.read()
            if not ok:
                return
            yield cv2.cvtColor(f, cv2.COLOR_BGR2RGB)
    finally:
        cap.release()


def videos_step(default, other, rec: Path, out: Path, track: dict, P_def, P_oth, rot_dec, fps: float) -> None:
    """side_by_side.mp4 (view 0 | default reconstructed | other) and overlay.mp4 (model on both views)."""
    import cv2

    from render.gl import Renderer
    from render.overlay import side_by_side

    from .calibration import load_calibration
    from .video import VideoWriter

    cams = load_calibration(rec / "calib.json")
    cam = cams[0]
    trans_o = placed_like(default, other, cam, track["translation"])
    F = len(P_def)
    # one GL context at a time (pyrender's EGL platform terminates the display on delete): the
    # `other` renders come first, kept PNG-compressed in memory
    with Renderer(other) as ro, progress(F, "render other", disable=False) as bar:
        other_png = []
        for n in range(F):
            other_png.append(cv2.imencode(".png", ro.render(cam, P_oth[n], rot_dec[n], trans_o[n]))[1])
            bar.update(1)
    labels = ["original (view 0)", "reconstructed: default", "interpreted by: other"]
    views = zip(_frames(rec / "view0.mp4"), _frames(rec / "view1.mp4"))
    sbs = overlay = None
    try:
        with Renderer(default) as rd, progress(F, "videos", disable=False) as bar:
            for n, (v0, v1) in zip(range(F), views):
                a = rd.render(cam, P_def[n], rot_dec[n], track["translation"][n])
                b = cv2.imdecode(other_png[n], cv2.IMREAD_UNCHANGED)
                img = side_by_side([v0, a, b], labels=labels)
                pose = (track["P"][n], track["rotation"][n], track["translation"][n])
                ov = side_by_side([overlay_frame(v, default, c, *pose) for v, c in zip((v0, v1), cams)],
                                  labels=["tracked model, view 0", "view 1"])
                if sbs is None:
                    sbs = VideoWriter(out / "side_by_side.mp4", fps, (img.shape[1], img.shape[0]))
                    overlay = VideoWriter(out / "overlay.mp4", fps, (ov.shape[1], ov.shape[0]))
                sbs.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
                overlay.write(cv2.cvtColor(ov, cv2.COLOR_RGB2BGR))
                bar.update(1)
    except BaseException:
        for wtr in (sbs, overlay):
            if wtr is not None:
                wtr.abort()
        raise
    if sbs is None:
        raise FapcloneError(f"{rec / 'view0.mp4'}: no frame could be read")
    sbs.close()
    overlay.close()


def run_demo(out: Path, seconds: float, seed: int = 0, quant: int = 1) -> dict:
    """Run every step into `out`; returns the summary (also written to summary.json)."""
    from .cli_experiment import run_cross_clone, run_rate_distortion, write_json
    from .experiments import load_params
    from .fap.codec import decode, encode
    from .fap.convert import head_rotation, realised_faps, stream_from_params
    from .fap.fapfile import write_fap
    from .fap.interpret import Interpreter
    from .fap.psnr import fap_psnr
    from .speakers import get_clone

    step = _Steps()
    t_start = time.perf_counter()
    default, other = get_clone("default"), get_clone("other")
    rec = out / "recording"
    with step("synthesise"):
        syn = synth_step(default, rec, seconds, seed)
    with step("track"):
        track = track_step(default, rec, out)
    with step("accuracy"):
        acc = accuracy_step(default, track, rec)
    fps = float(syn["fps"])
    with step("FAP code / decode / interpret"):
        faps = realised_faps(default, head=True)
        stream = stream_from_params(default, track["P"], track["rotation"], fps, faps, "speech")
        write_fap(stream, out / "speech.fap")
        enc = encode(stream, quant, 25)
        atomic_write(out / "speech.fba", lambda f: f.write(enc.data))
        dec = decode((out / "speech.fba").read_bytes()).stream
        write_fap(dec, out / "decoded.fap")
        speech = realised_faps(default)
        interp_d, P_def = Interpreter(default).interpret_stream(dec)
        _, P_oth = Interpreter(other).interpret_stream(dec)
        rot_dec = head_rotation(np.where(dec.masks[:, 47:50], dec.values[:, 47:50], 0))
        psnr = {"decoded_db": round(fap_psnr(stream, dec, speech)[0], 3),
                "interpreted_db": round(fap_psnr(stream, interp_d, speech)[0], 3),
                "decoded_head_db": round(fap_psnr(stream, dec, [48, 49, 50])[0], 3)}
    with step("videos"):
        videos_step(default, other, rec, out, track, P_def, P_oth, rot_dec, fps)
    params = load_params(rec / "groundtruth.npz", default)
    tracked = {"P": np.asarray(track["P"], np.float64), "fps": fps, "closures": params["closures"],
               "source": str(out / "track.npz")}
    with step("rate-distortion"):
        rd = run_rate_distortion(default, tracked, out)
    with step("cross-clone"):
        cc = run_cross_clone(default, other, tracked, out, quant) if len(params["closures"]) else None
    summary = {
        "out": str(out), "seconds": seconds, "frames": syn["frames"], "fps": fps,
        "synth_frames_per_s": syn["frames_per_second"],
        "tracking": {"frames_per_s": round(float(track.get("tracking_fps", 0.0)), 3),
                     "frames_ok": int(np.sum(np.asarray(track["status"]) == 0)), "accuracy": acc},
        "fap": {"faps": faps, "n_faps": len(faps), "quant": quant, "kbps": round(enc.kbps(fps), 4),
                "bits": enc.bits, "psnr": psnr},
        "rate_distortion": {k: rd[k] for k in ("n_measured_faps", "regularization_gain_db_median",
                                               "kbps_at_30db", "above_30db_everywhere",
                                               "ratio_subset8_to_reference_at_30db", "subsets")},
        "cross_clone": None if cc is None else {
            "closure_frames": len(cc["closure_frames"]), "lips_closed_on_all": cc["lips_closed_on_all"],
            "clones": cc["clones"]},
        "step_seconds": step.times, "total_seconds": round(time.perf_counter() - t_start, 2),
        "files": sorted(p.name for p in out.iterdir() if p.is_file()) + ["recording/"],
    }
    write_json(summary, out / "summary.json")
    return summary


def summary_text(s: dict) -> str:
    from .cli_experiment import summary_lines
    rd = s["rate_distortion"]
    acc = s["tracking"]["accuracy"]
    lines = [f"fapclone demo: {s['seconds']:g} s, {s['frames']} frames at {s['fps']:g} fps → {s['out']}",
             f"  synthesis {s['synth_frames_per_s']} frames/s; tracking {s['tracking']['frames_per_s']} frames/s",
             "  tracking accuracy: " + ", ".join(f"{k} {v}" for k, v in acc.items()
                                                 if isinstance(v, (int, float)))[:300],
             f"  speech.fba: {s['fap']['n_faps']} FAPs, fap_quant {s['fap']['quant']}, {s['fap']['kbps']} kbit/s;"
             f" PSNR decoded {s['fap']['psnr']['decoded_db']} dB, interpreted {s['fap']['psnr']['interpreted_db']} dB"]
    lines += summary_lines({**rd, "curves": rd["kbps_at_30db"], "seconds": s["seconds"],
                            "source": "tracked stream"})[1:]
    if s["cross_clone"]:
        cc = s["cross_clone"]
        lines.append(f"  cross-clone: {cc['closure_frames']} closure frames, lips closed on both: "
                     f"{cc['lips_closed_on_all']} (max gap " +
                     ", ".join(f"{n} {c['closure_gap_max_mm']:.2f} mm" for n, c in cc["clones"].items()) + ")")
    lines.append(f"  total {s['total_seconds']:.0f} s; files: {', '.join(s['files'])}")
    return "\n".join(lines)


def cmd_demo(args) -> int:
    seconds = args.seconds if args.seconds is not None else (6.0 if args.quick else 36.0)
    if not 0 < seconds <= 600:
        raise FapcloneError(f"--seconds must be in (0, 600], got {seconds}")
    if not 1 <= args.quant <= 31:
        raise FapcloneError(f"--quant must be in 1..31, got {args.quant}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise FapcloneError(f"output {out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    s = run_demo(out, seconds, args.seed, args.quant)
    print(json.dumps(s, indent=2) if args.json else summary_text(s))
    return 0
