"""`fapclone bench iteration` (alias `bench render`): the cost of one Levenberg–Marquardt evaluation
of the tracker (`tracker.benchmarks.bench_iteration`).

One evaluation = `Fitter.evaluate` at the tracker's default settings, both views: the compiled
sample pass (projection, bilinear sample and gradient, blended texture, Jacobian rows), the
per-view shading solve, Huber IRLS weights and the 12×12 normal equations; also one whole LM
iteration (+ priors, damped solve) and one visibility pass (`Fitter.samples`), at the finest and
the middle pyramid level, and the Jacobian of that evaluation against central differences. The
scene: the default clone, front + profile (75°) views framing the face, OpenCV lens distortion;
observed images are the clone's own texture rendered at a nearby posture and blurred.

`fapclone bench wild --clip CLIP [--conditions yaw,occluder,…] [--frames N] [--json]`: semi-synthetic
stress tests with ground truth (`tracker.wild.bench_wild`): a clone built from the clip, played with its
own tracked speech over a real background under each condition, tracked, scored per bin.
"""
from __future__ import annotations

from tracker import limits
from tracker.cli.util import (IMAGE_EDGE, SEED, StageBars, input_path, integer, integer_type, output_folder, print_json,
                              print_report, real, real_type)


def register(commands, bench) -> None:
    q = bench.add_parser("iteration", aliases=["render"],
                         help="one LM evaluation of the tracker (residual, Jacobian, shading, normal equations)")
    q.add_argument("--speaker", default="default", type=input_path,
                   help="speaker name or clone .npz (default: default)")
    q.add_argument("--width", type=IMAGE_EDGE, default=320)
    q.add_argument("--height", type=IMAGE_EDGE, default=240)
    q.add_argument("--iterations", type=integer(1, 100_000), default=40, help="timed evaluations (default 40)")
    q.add_argument("--json", action="store_true", help="print JSON only")
    q.set_defaults(func=cmd_bench_iteration)

    from tracker.wild import CONDITIONS, QUICK
    w = bench.add_parser("wild", help="semi-synthetic stress with ground truth: a real clone played under head "
                                      "turns, occluders, low light, blur, sizes, two views (JSON / table)")
    w.add_argument("--clip", required=True, type=input_path, help="the real clip the clone and its speech come from")
    w.add_argument("--conditions", default=",".join(QUICK),
                   help=f"comma-separated conditions, or 'all' (default {','.join(QUICK)}; known: "
                        f"{', '.join(CONDITIONS)})")
    w.add_argument("--frames", type=integer_type(limits.WILD_FRAMES), default=75, help="frames per condition (default 75)")
    w.add_argument("--deg-per-frame", type=real_type(limits.DEG_PER_FRAME), default=3.0,
                   help="head turn speed of the yaw/pitch sweeps, degrees a frame (default 3)")
    w.add_argument("--background", default=None, type=input_path,
                   help="background image (default: a photograph of ../shared/data/calib beside the clip)")
    w.add_argument("--seed", type=SEED, default=0)
    w.add_argument("--keep", default=None, type=output_folder, help="keep the played videos in this folder")
    from tracker.cli.landmarks import add_landmarker_arg
    add_landmarker_arg(w)
    w.add_argument("--json", action="store_true", help="print JSON only (default: the table)")
    w.set_defaults(func=cmd_bench_wild)


def cmd_bench_iteration(args) -> int:
    from tracker.benchmarks import bench_iteration
    print_json(bench_iteration(args.speaker, args.width, args.height, args.iterations))
    return 0


def cmd_bench_wild(args) -> int:
    from pathlib import Path

    from render.errors import FapcloneError
    from tracker.tracking.track import TrackOptions
    from tracker.wild import CONDITIONS, WildOptions, bench_wild, table

    names = list(CONDITIONS) if args.conditions == "all" else [c.strip() for c in args.conditions.split(",") if c.strip()]
    unknown = [c for c in names if c not in CONDITIONS]
    if not names or unknown:
        raise FapcloneError(f"--conditions: unknown {', '.join(unknown) or '(none given)'} "
                            f"(known: {', '.join(CONDITIONS)}, or all)")
    if not Path(args.clip).is_file():
        raise FapcloneError(f"video not found: {args.clip}")
    opt = WildOptions(str(args.clip), tuple(names), args.frames, args.deg_per_frame, None if args.background is None else str(args.background),
                      args.seed, keep=None if args.keep is None else str(args.keep),
                      track=TrackOptions(landmarker=args.landmarker))
    with StageBars(disable=args.json) as bars:
        res = bench_wild(opt, on_progress=bars)
    if args.json:
        print_report(res, True)
    else:
        print(table(res))
        print(f"ok frames with an aperture error above {res['wrong_gap_mm']} mm: {res['ok_wrong']}; "
              f"{res['seconds']} s at load {res['load_average_1min']}")
    return 0
