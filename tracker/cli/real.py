"""`fapclone bench real --video V… [--clone C] [--split] [--reference dlib] --json`: tracking quality on real clips
(tracker.benchmarks.bench_real; the metrics are described in tracker.tracking.agreement)."""
from __future__ import annotations


from render.errors import FapcloneError

from tracker.cli.util import FIT_IOD_PX, FOV_DEG, WEIGHT, StageBars, input_path, integer, print_report


def register(commands, bench) -> None:
    q = bench.add_parser("real", help="real clips: clone from video, landmark-guided tracking, agreement "
                                      "with the detector, closures, face PSNR (JSON)")
    q.add_argument("--video", action="extend", nargs="+", required=True, type=input_path,
                   help="real clips (several after one --video, or --video repeated)")
    q.add_argument("--clone", default=None, type=input_path, help="track every clip with this clone (default: each clip's own, "
                                                 "built from it)")
    q.add_argument("--split", action="store_true", help="build each clip's clone from its first half and "
                                                        "measure on its second half")
    q.add_argument("--transcripts", default=None, type=input_path, help="transcripts CSV (default: transcripts.csv beside the "
                                                       "first clip)")
    q.add_argument("--fov-deg", type=FOV_DEG, default=None, help="horizontal field of view, degrees (default 30)")
    q.add_argument("--landmark-weight", type=WEIGHT, default=None,
                   help="weight of the landmark term in the photometric fit (default 1; 0: initialise "
                        "and check only)")
    q.add_argument("--fit-iod-px", type=FIT_IOD_PX, default=None, metavar="PX",
                   help="fit each clip at the largest power-of-two reduction that keeps the inter-ocular "
                        "distance at least PX pixels (default 60; 0: full resolution)")
    q.add_argument("--reference", choices=("dlib",), default=None,
                   help="also compare with an independent 68-point detector (dlib; the [eval] extra): "
                        "tracker and MediaPipe vs it, lip-aperture r, closure recall/precision, the "
                        "tracked gap on closed frames")
    from tracker.cli.landmarks import add_landmarker_arg
    add_landmarker_arg(q)
    q.add_argument("--json", action="store_true", help="print JSON only")
    q.set_defaults(func=cmd_bench_real)

    b = bench.add_parser("pipeline", help="a real clip: `track` wall time against the landmark pass alone, with "
                                          "and without detection running ahead of the fit (JSON)")
    b.add_argument("--video", required=True, type=input_path, help="a real clip")
    b.add_argument("--clone", default=None, type=input_path, help="clone (default: built from the clip)")
    b.add_argument("--repeat", type=integer(1, 1000), default=5, help="rounds; medians are reported (default 5)")
    b.add_argument("--fov-deg", type=FOV_DEG, default=None, help="horizontal field of view, degrees (default 30)")
    add_landmarker_arg(b)
    b.add_argument("--json", action="store_true", help="print JSON only")
    b.set_defaults(func=cmd_bench_pipeline)


def cmd_bench_real(args) -> int:
    import dataclasses
    from pathlib import Path

    from tracker.benchmarks import bench_real
    from tracker.tracking.track import TrackOptions

    for v in args.video:
        if not Path(v).is_file():
            raise FapcloneError(f"video not found: {v}")
    opt = TrackOptions(landmarker=args.landmarker)
    if args.landmark_weight is not None:
        opt = dataclasses.replace(opt, landmark_weight=args.landmark_weight)
    if args.fit_iod_px is not None:
        opt = dataclasses.replace(opt, fit_iod_px=args.fit_iod_px)
    if args.reference is not None:
        from tracker.landmarks.reference import predictor_path
        predictor_path()                      # a missing extra fails before any work
    with StageBars(disable=args.json) as bars:
        res = bench_real(args.video, args.clone, args.transcripts, args.split, args.fov_deg, opt, on_progress=bars,
                         reference=args.reference)
    print_report(res, args.json)
    return 0


def cmd_bench_pipeline(args) -> int:
    from pathlib import Path

    from tracker.benchmarks import bench_pipeline
    from tracker.tracking.track import TrackOptions

    if not Path(args.video).is_file():
        raise FapcloneError(f"video not found: {args.video}")
    with StageBars(disable=args.json) as bars:
        res = bench_pipeline(args.video, args.clone, args.repeat, args.fov_deg,
                             TrackOptions(landmarker=args.landmarker), on_progress=bars)
    print_report(res, args.json)
    return 0
