"""`fapclone view`: one self-contained HTML page of a `demo`, `demo --real` or `convert` result.

    fapclone view RESULT_DIR [-o page.html] [--serve [--port N]] [--video V] [--fov-deg F] [--item NAME]

The source video with its sound, the clone playing the track (glTF, three.js), the fitted mesh
over the video, the 6 P curves, the status and residual timeline, scrubbing and frame stepping;
see docs/viewer.md.
"""
from __future__ import annotations

import sys
from dataclasses import asdict
from pathlib import Path

from tracker.cli.util import input_path, integer, output_path, print_json, real


def register(commands, bench) -> None:
    p = commands.add_parser("view", help="a self-contained HTML page of a result folder (video, clone, curves)")
    p.add_argument("folder", type=input_path, metavar="RESULT_DIR", help="a demo, demo --real or convert output folder")
    p.add_argument("-o", "--output", type=output_path, default=None,
                   help="the page (default: RESULT_DIR/view.html; with --serve: not written unless given)")
    p.add_argument("--serve", action="store_true", help="serve the page on http://127.0.0.1:PORT/ until Ctrl-C")
    p.add_argument("--port", type=integer(0, 65535), default=8000, help="port of --serve (0: any free one)")
    p.add_argument("--video", type=input_path, default=None, help="the source video (default: the folder's record of it)")
    p.add_argument("--fov-deg", type=real(1, 170), default=None,
                   help="horizontal field of view of an uncalibrated video's camera (default: the clone's, else 30)")
    p.add_argument("--item", default=None, help="in a convert batch folder: the converted file to show (default: the first)")
    p.set_defaults(func=cmd_view)


def cmd_view(args) -> int:
    from tracker.viewer.view import build_view, serve, write_page

    html, summary = build_view(args.folder, args.video, args.fov_deg, args.item)
    out = args.output
    if out is None and not args.serve:
        out = Path(summary.folder) / "view.html"
    if out is not None:
        write_page(html, out)
    report = {**asdict(summary), "output": str(out) if out is not None else None}
    if args.serve:
        def ready(url):
            print(f"fapclone view: serving {summary.folder} at {url} (Ctrl-C stops)", file=sys.stderr, flush=True)
        try:
            serve(html, args.port, ready)
        except KeyboardInterrupt:
            pass
    print_json(report)
    return 0
