"""`fapclone bench iteration` (alias `bench render`): the cost of one Levenberg–Marquardt evaluation
of the tracker (`tracker.benchmarks.bench_iteration`).

One evaluation = `Fitter.evaluate` at the tracker's default settings, both views: the compiled
sample pass (projection, bilinear sample and gradient, blended texture, Jacobian rows), the
per-view shading solve, Huber IRLS weights and the 12×12 normal equations; also one whole LM
iteration (+ priors, damped solve) and one visibility pass (`Fitter.samples`), at the finest and
the middle pyramid level, and the Jacobian of that evaluation against central differences. The
scene: the default clone, front + profile (75°) views framing the face, OpenCV lens distortion;
observed images are the clone's own texture rendered at a nearby posture and blurred.
"""
from __future__ import annotations

from tracker.cli.util import IMAGE_EDGE, input_path, integer, print_json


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


def cmd_bench_iteration(args) -> int:
    from tracker.benchmarks import bench_iteration
    print_json(bench_iteration(args.speaker, args.width, args.height, args.iterations))
    return 0
