"""`fapclone track`, `fapclone overlay` and `fapclone bench track`.

    fapclone track --clone C --calib calib.json --video v0.mp4 [--video v1.mp4 …] -o track.npz
                   [--csv FILE] [--init-pose RX,RY,RZ,TX,TY,TZ] [--levels 3]
    fapclone overlay --clone C --calib calib.json --video v0.mp4 [--video v1.mp4] --track track.npz
                   -o overlay.mp4
    fapclone bench track [--json] [--seconds 10] [--speaker default] [--width 320 --height 240]
                   [--monocular] [--blackout START:COUNT] [--light-drift G] [--seed N]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from render.errors import FapcloneError, short_path

from tracker.cli.util import (FIT_IOD_PX, FOV_DEG, IMAGE_EDGE, OPACITY, SEED, SECONDS, StageBars, input_file, input_path, int_list,
                              integer, output_folder, output_path, print_json, print_report, progress_callback,
                              real)

#: Bounds of the solver arguments: pyramid levels (as FitOptions), iterations per level, stride.
MAX_LEVELS = 5
MAX_ITERATIONS = 100
MAX_STRIDE = 64


def register(commands, bench) -> None:
    p = commands.add_parser("track", help="track P and the head pose in calibrated videos")
    p.add_argument("--clone", default="default", type=input_path, help="default, other or a clone .npz")
    _view_args(p)
    p.add_argument("-o", "--output", required=True, type=output_path, help="output track .npz")
    p.add_argument("--csv", default=None, type=output_path,
                   help="also write a CSV, one row per frame (published together with the .npz)")
    p.add_argument("--init-pose", default=None, metavar="RX,RY,RZ,TX,TY,TZ",
                   help="first-frame head pose: axis-angle (rad) and translation (mm), model → world")
    _solver_args(p)
    p.add_argument("--landmarks", choices=("auto", "on", "off"), default="auto",
                   help="MediaPipe face landmarks to initialise, pull and check the fit (auto: on for real "
                        "video, off for `fapclone synth` recordings)")
    p.add_argument("--fit-iod-px", type=FIT_IOD_PX, default=None, metavar="PX",
                   help="clones built from video: fit each view at the largest power-of-two reduction "
                        "that keeps the inter-ocular distance at least PX pixels (default 60: 360x288 "
                        "GRID at full size, 1080p at a quarter; 0: full resolution)")
    p.add_argument("--mouth-full-res", action=argparse.BooleanOptionalAction, default=None,
                   help="clones built from video: where a view is fitted at a quarter of its size or "
                        "less, refine the lips on the frames' full-resolution pixels (default off: see "
                        "docs/real_video.md)")
    from tracker.cli.landmarks import add_landmarker_arg
    add_landmarker_arg(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_track)

    p = commands.add_parser("overlay", help="draw a track over its videos, views side by side (Fig. 4)")
    p.add_argument("--clone", default="default", type=input_path, help="default, other or a clone .npz")
    _view_args(p)
    p.add_argument("--track", required=True, type=input_path, help="track .npz")
    p.add_argument("--landmarks", default=None, metavar="LM.npz", type=input_path,
                   help="also draw these landmarks (`fapclone landmarks`) on view 0")
    p.add_argument("-o", "--output", required=True, type=output_path, help="output video (.mp4)")
    p.add_argument("--no-wireframe", action="store_true", help="feature points and lips only")
    p.add_argument("--alpha", type=OPACITY, default=0.35, help="opacity of the wireframe, 0..1 (default 0.35)")
    p.set_defaults(func=cmd_overlay)

    q = bench.add_parser("track", help="synthesise, track and compare with the ground truth")
    q.add_argument("--speaker", default="default", type=input_path, help="default, other or a clone .npz")
    q.add_argument("--seconds", type=SECONDS, default=10.0)
    q.add_argument("--seed", type=SEED, default=0)
    q.add_argument("--width", type=IMAGE_EDGE, default=320)
    q.add_argument("--height", type=IMAGE_EDGE, default=240)
    q.add_argument("--noise", type=real(0, 1, hi_open=True), default=2 / 255, help="noise std, fraction of full scale")
    q.add_argument("--monocular", action="store_true", help="track the front view only")
    q.add_argument("--blackout", default=None, metavar="START:COUNT")
    q.add_argument("--light-drift", type=real(0, 1, hi_open=True), default=0.0, metavar="G")
    q.add_argument("--keep", default=None, type=output_folder,
                   help="keep the recording and track in this folder (published at the end)")
    q.add_argument("--json", action="store_true", help="print JSON only")
    _solver_args(q)
    q.set_defaults(func=cmd_bench_track)


def _view_args(p) -> None:
    p.add_argument("--calib", default=None, type=input_path,
                   help="calibration file (optional with one video: a pinhole camera from --fov-deg)")
    p.add_argument("--video", action="append", required=True, type=input_path,
                   help="video of a view (repeat per video)")
    p.add_argument("--fov-deg", type=FOV_DEG, default=None,
                   help="horizontal field of view of a single uncalibrated video, degrees (default 30, see the README)")


def view_calibration(args):
    """The calibration of --calib, or of one uncalibrated --video (pinhole camera from --fov-deg)."""
    from tracker.rig.calibration import DEFAULT_FOV_DEG, read_calibration
    from tracker.rig.video import video_calibration
    if args.calib is not None:
        if args.fov_deg is not None:
            raise FapcloneError("--fov-deg is for a video without --calib")
        return read_calibration(args.calib)
    if len(args.video) != 1:
        raise FapcloneError(f"{len(args.video)} videos need a calibration file (--calib)")
    v = args.video[0]
    if not any(ch in v for ch in "*?[") and not Path(v).exists():
        raise FapcloneError(f"video not found: {short_path(v)}")
    return video_calibration(v, DEFAULT_FOV_DEG if args.fov_deg is None else args.fov_deg)


#: FitOptions' defaults as the help states them (importing the fitter here would load numba and the
#: render stack for every command's --help; tests/test_cli_robustness.py checks that these match
#: FitOptions).
HELP_DEFAULTS = {"levels": "3", "iterations": "0,2,2", "stride": "1,2,2"}


def _solver_args(p) -> None:
    p.add_argument("--levels", type=integer(1, MAX_LEVELS), default=None,
                   help=f"pyramid levels, 1..{MAX_LEVELS} (default {HELP_DEFAULTS['levels']})")
    p.add_argument("--iterations", type=int_list(0, MAX_ITERATIONS, MAX_LEVELS), default=None, metavar="N,N",
                   help=f"LM iterations per level, coarsest first, each 0..{MAX_ITERATIONS} "
                        f"(default {HELP_DEFAULTS['iterations']})")
    p.add_argument("--stride", type=int_list(1, MAX_STRIDE, MAX_LEVELS), default=None, metavar="S,S",
                   help=f"sample stride per level, coarsest first, each 1..{MAX_STRIDE} "
                        f"(default {HELP_DEFAULTS['stride']})")


def solver_options(args, init_pose=None):
    """TrackOptions from the CLI arguments."""
    from tracker.tracking.fit import FitOptions
    from tracker.tracking.track import TrackOptions

    base = FitOptions()
    levels = base.levels if args.levels is None else args.levels
    its, st = args.iterations, args.stride
    if levels != base.levels:
        its = its or tuple(([1] * max(0, levels - 2) + [2, 2])[-levels:])
        st = st or tuple([1] * (levels - 1) + [2])
    fit = FitOptions(levels=levels, iterations=its or base.iterations, stride=st or base.stride)
    return TrackOptions(fit=fit, init_pose=init_pose)


def parse_pose(spec):
    if spec is None:
        return None
    try:
        v = [float(x) for x in spec.split(",")]
    except ValueError:
        v = []
    if len(v) != 6 or not np.all(np.isfinite(v)) or np.abs(v[:3]).max() > 4 * np.pi or np.abs(v[3:]).max() > 1e5:
        raise FapcloneError(f"--init-pose must be 6 numbers RX,RY,RZ,TX,TY,TZ (|R| <= 4 pi rad, |T| <= 1e5 mm), "
                            f"got {spec[:60]!r}")
    return tuple(v)


def cmd_track(args) -> int:
    from tracker.clones.speakers import get_clone
    from tracker.tracking.status import Status
    from tracker.tracking.track import track_videos

    import dataclasses

    opt = solver_options(args, parse_pose(args.init_pose))
    opt = dataclasses.replace(opt, landmarks=args.landmarks, landmarker=args.landmarker)
    if args.fit_iod_px is not None:
        opt = dataclasses.replace(opt, fit_iod_px=args.fit_iod_px)
    if args.mouth_full_res is not None:
        opt = dataclasses.replace(opt, mouth_full_res=args.mouth_full_res)
    for v in args.video:
        if not any(ch in v for ch in "*?[") and not Path(v).exists():
            raise FapcloneError(f"video not found: {short_path(v)}")
    cal = view_calibration(args)
    clone = get_clone(args.clone)
    with progress_callback("track", disable=args.quiet) as bar:
        run = track_videos(clone, cal, args.video, opt, on_frame=bar)
    track = run.track
    track.save(args.output, csv=args.csv)
    for w in run.warnings:
        print(f"fapclone: warning: {w}", file=sys.stderr)
    out = {"frames": track.n_frames, "fps": round(run.stats.tracking_fps, 2),
           "lost_frames": track.count(Status.LOST), "init_frames": track.count(Status.INIT),
           "flagged_frames": track.count(Status.FLAGGED),
           "residual_median": float(np.nanmedian(track.residual)), "fit_sizes": [list(s) for s in run.stats.fit_sizes],
           "output": args.output}
    nme = track.landmark_nme
    if nme is not None and np.isfinite(nme).any():
        out["landmark_nme_median"] = round(float(np.nanmedian(nme)), 5)
    print_json(out)
    return 0


def cmd_overlay(args) -> int:
    from tracker.clones.speakers import get_clone
    from tracker.playback import overlay_video
    from tracker.tracking.track import load_track

    input_file(args.track, "track")
    cal = view_calibration(args)
    clone = get_clone(args.clone)
    tr = load_track(args.track)
    lms = None
    if args.landmarks is not None:
        from tracker.landmarks.detect import load_landmarks
        lt = load_landmarks(input_file(args.landmarks, "landmarks"))
        _check_landmarks_match(lt, args.landmarks, tr.n_frames, tuple(cal.cameras[0].size))
        lms = lt.points
    with progress_callback("overlay") as bar:
        n = overlay_video(clone, cal, args.video, tr, args.output, args.alpha, not args.no_wireframe,
                          on_frame=bar, landmarks=lms)
    print_json({"frames": n, "output": args.output})
    return 0


#: Landmarks farther than this many image sizes outside the image are refused (not drawable).
LANDMARK_MARGIN = 4


def _check_landmarks_match(lt, path, frames: int, size: tuple[int, int]) -> None:
    """The landmark file belongs to this video and track: same frame count and image size,
    coordinates near the image (checked before the work, issue 19 R8)."""
    where = short_path(path)
    if lt.n_frames != frames:
        raise FapcloneError(f"{where}: {lt.n_frames} frames of landmarks for a {frames}-frame track")
    if tuple(lt.size) != size:
        raise FapcloneError(f"{where}: landmarks of {lt.size[0]}x{lt.size[1]} images for a {size[0]}x{size[1]} video")
    pts = lt.points[lt.detected][..., :2]
    if pts.size and float(np.abs(pts).max()) > LANDMARK_MARGIN * max(size):
        raise FapcloneError(f"{where}: landmark coordinates up to {float(np.abs(pts).max()):.3g} px, far outside "
                            f"the {size[0]}x{size[1]} image")


def cmd_bench_track(args) -> int:
    from tracker.benchmarks import bench_track
    from tracker.cli.play import parse_blackout
    from tracker.rig.synth import SynthOptions

    sopt = SynthOptions(seconds=args.seconds, seed=args.seed, width=args.width, height=args.height,
                        noise=args.noise, light_drift=args.light_drift, blackout=parse_blackout(args.blackout))
    from contextlib import nullcontext

    from render.files import Outputs
    # --keep: the recording and the track are staged and published at the end (a pipeline that
    # reads back what it writes cannot run inside a plain Outputs block)
    with (Outputs() if args.keep else nullcontext()) as outs, StageBars(disable=args.json) as bars:
        keep = outs.folder(args.keep) if args.keep else None
        report = bench_track(args.speaker, sopt, solver_options(args), args.monocular, keep, on_progress=bars)
    print_report(report, args.json)
    return 0
