"""`fapclone track`, `fapclone overlay` and `fapclone bench track`.

    fapclone track --clone C --calib calib.json --video v0.mp4 [--video v1.mp4 …] -o track.npz
                   [--csv FILE] [--init-pose RX,RY,RZ,TX,TY,TZ] [--device cpu] [--levels 3]
    fapclone overlay --clone C --calib calib.json --video v0.mp4 [--video v1.mp4] --track track.npz
                   -o overlay.mp4
    fapclone bench track [--json] [--seconds 10] [--speaker default] [--width 320 --height 240]
                   [--monocular] [--blackout START:COUNT] [--light-drift G] [--seed N]
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from render.errors import FapcloneError

from tracker.cli.util import StageBars, input_file, print_json, progress_callback


def register(commands, bench) -> None:
    p = commands.add_parser("track", help="track P and the head pose in calibrated videos")
    p.add_argument("--clone", default="default", help="default, other or a clone .npz")
    p.add_argument("--calib", required=True, help="calibration file")
    p.add_argument("--video", action="append", required=True, help="video of a view (repeat per video)")
    p.add_argument("-o", "--output", required=True, help="output track .npz")
    p.add_argument("--csv", default=None, help="also write a CSV, one row per frame")
    p.add_argument("--init-pose", default=None, metavar="RX,RY,RZ,TX,TY,TZ",
                   help="first-frame head pose: axis-angle (rad) and translation (mm), model → world")
    _solver_args(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_track)

    p = commands.add_parser("overlay", help="draw a track over its videos, views side by side (Fig. 4)")
    p.add_argument("--clone", default="default", help="default, other or a clone .npz")
    p.add_argument("--calib", required=True, help="calibration file")
    p.add_argument("--video", action="append", required=True, help="video of a view (repeat per video)")
    p.add_argument("--track", required=True, help="track .npz")
    p.add_argument("-o", "--output", required=True, help="output video (.mp4)")
    p.add_argument("--no-wireframe", action="store_true", help="feature points and lips only")
    p.add_argument("--alpha", type=float, default=0.35, help="opacity of the wireframe (default 0.35)")
    p.set_defaults(func=cmd_overlay)

    q = bench.add_parser("track", help="synthesise, track and compare with the ground truth")
    q.add_argument("--speaker", default="default", help="default, other or a clone .npz")
    q.add_argument("--seconds", type=float, default=10.0)
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--width", type=int, default=320)
    q.add_argument("--height", type=int, default=240)
    q.add_argument("--noise", type=float, default=2 / 255, help="noise std, fraction of full scale")
    q.add_argument("--monocular", action="store_true", help="track the front view only")
    q.add_argument("--blackout", default=None, metavar="START:COUNT")
    q.add_argument("--light-drift", type=float, default=0.0, metavar="G")
    q.add_argument("--keep", default=None, help="keep the recording and track in this folder")
    q.add_argument("--json", action="store_true", help="print JSON only")
    _solver_args(q)
    q.set_defaults(func=cmd_bench_track)


def _solver_args(p) -> None:
    p.add_argument("--device", default="cpu", help="cpu (the only device: the fitting loop is compiled numba code)")
    p.add_argument("--levels", type=int, default=None, help="pyramid levels (default 2)")
    p.add_argument("--iterations", default=None, metavar="N,N", help="LM iterations per level, coarsest first")
    p.add_argument("--stride", default=None, metavar="S,S", help="sample stride per level, coarsest first")


def _ints(spec, what):
    try:
        return tuple(int(v) for v in spec.split(","))
    except ValueError:
        raise FapcloneError(f"--{what} must be comma-separated integers, got {spec!r}") from None


def solver_options(args, init_pose=None):
    """TrackOptions from the CLI arguments."""
    from tracker.tracking.fit import FitOptions
    from tracker.tracking.track import TrackOptions

    dev = str(args.device)
    if dev != "cpu":
        raise FapcloneError(f"--device {dev}: the fitting loop runs on the CPU only (compiled numba loops)")
    base = FitOptions()
    levels = base.levels if args.levels is None else args.levels
    its = _ints(args.iterations, "iterations") if args.iterations else None
    st = _ints(args.stride, "stride") if args.stride else None
    if levels != base.levels:
        its = its or tuple(([1] * max(0, levels - 2) + [2, 2])[-levels:])
        st = st or tuple([1] * (levels - 1) + [2])
    fit = FitOptions(levels=levels, iterations=its or base.iterations, stride=st or base.stride, device=dev)
    return TrackOptions(fit=fit, init_pose=init_pose)


def parse_pose(spec):
    if spec is None:
        return None
    try:
        v = [float(x) for x in spec.split(",")]
    except ValueError:
        v = []
    if len(v) != 6 or not np.all(np.isfinite(v)):
        raise FapcloneError(f"--init-pose must be 6 numbers RX,RY,RZ,TX,TY,TZ, got {spec!r}")
    return tuple(v)


def cmd_track(args) -> int:
    from tracker.rig.calibration import read_calibration
    from tracker.clones.speakers import get_clone
    from tracker.tracking.track import save_track, track_videos

    opt = solver_options(args, parse_pose(args.init_pose))
    for v in args.video:
        if not any(ch in v for ch in "*?[") and not Path(v).exists():
            raise FapcloneError(f"video not found: {v}")
    cal = read_calibration(args.calib)
    clone = get_clone(args.clone)
    with progress_callback("track", disable=args.quiet) as bar:
        track = track_videos(clone, cal, args.video, opt, on_frame=bar)
    save_track(args.output, track, csv=args.csv)
    status = track["status"]
    print_json({"frames": int(len(status)), "fps": round(track["tracking_fps"], 2),
                "lost_frames": int((status == 2).sum()), "init_frames": int((status == 1).sum()),
                "residual_median": float(np.nanmedian(track["residual"])), "output": args.output})
    return 0


def cmd_overlay(args) -> int:
    from tracker.clones.speakers import get_clone
    from tracker.playback import overlay_video
    from tracker.rig.calibration import read_calibration
    from tracker.tracking.track import load_track

    input_file(args.track, "track")
    cal = read_calibration(args.calib)
    clone = get_clone(args.clone)
    tr = load_track(args.track)
    with progress_callback("overlay") as bar:
        n = overlay_video(clone, cal, args.video, tr, args.output, args.alpha, not args.no_wireframe,
                          on_frame=bar)
    print_json({"frames": n, "output": args.output})
    return 0


def cmd_bench_track(args) -> int:
    from tracker.benchmarks import bench_track
    from tracker.cli.play import parse_blackout
    from tracker.rig.synth import SynthOptions

    sopt = SynthOptions(seconds=args.seconds, seed=args.seed, width=args.width, height=args.height,
                        noise=args.noise, light_drift=args.light_drift, blackout=parse_blackout(args.blackout))
    with StageBars(disable=args.json) as bars:
        report = bench_track(args.speaker, sopt, solver_options(args), args.monocular, args.keep, on_progress=bars)
    if args.json:
        print(json.dumps(report))
    else:
        print_json(report)
    sys.stdout.flush()
    return 0
