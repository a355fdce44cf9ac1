"""`fapclone bench render`: cost of one solver iteration of the fitting loop (`tracker.benchmarks`).

One iteration = for every view: visibility pass on the sample grid, edge mask, sample
precomputation, residuals + analytic Jacobian, gain/bias, IRLS weights and the 12×12 normal
equations. The scene: the default clone, front + profile (75°) views framing the face, OpenCV lens
distortion; observed images are the clone's own texture rendered at a nearby posture and blurred.
"""
from __future__ import annotations

from tracker.cli.util import IMAGE_EDGE, input_path, integer, print_json


def register(commands, bench) -> None:
    q = bench.add_parser("render", help="one solver iteration: visibility + residual + Jacobian, 2 views")
    q.add_argument("--speaker", default="default", type=input_path,
                   help="speaker name or clone .npz (default: default)")
    q.add_argument("--width", type=IMAGE_EDGE, default=320)
    q.add_argument("--height", type=IMAGE_EDGE, default=240)
    q.add_argument("--stride", type=integer(1, 64), default=2,
                   help="sample grid step, pixels (default 2, the tracker's finest level)")
    q.add_argument("--channels", type=int, default=1, choices=(1, 3), help="1 grey (default) or 3 RGB")
    q.add_argument("--iterations", type=integer(1, 100_000), default=40, help="timed iterations (default 40)")
    q.add_argument("--threads", type=integer(0, 1024), default=1,
                   help="torch threads (default 1, as the tracker; 0: torch's choice)")
    q.add_argument("--json", action="store_true", help="print JSON only")
    q.set_defaults(func=cmd_bench_render)


def cmd_bench_render(args) -> int:
    from tracker.benchmarks import bench_render
    print_json(bench_render(args.speaker, args.width, args.height, args.stride, args.channels,
                            args.iterations, args.threads))
    return 0
