"""`fapclone convert`: a corpus of videos to track.npz, .fap and .fba on dask.distributed
(tracker.batch).

    fapclone convert VIDEO|RECORDING… --clone C.npz|NAME|from-video --out DIR [--root DIR]
                     [--workers N | --scheduler tcp://HOST:8786] [--fap-quant Q] [--force] [--json]

Exit status: 0 when every input is converted (now or before), 1 when some failed (the counts are
printed, the errors are in the manifest), 2 on bad input (nothing written).
"""
from __future__ import annotations

import contextlib
import sys
import time
from pathlib import Path

from render.errors import short_path

from tracker import limits
from tracker.cli.util import FAP_QUANT, FOV_DEG, input_path, integer_type, output_folder, print_json, progress, \
    real_type


def register(commands, bench) -> None:
    p = commands.add_parser("convert", help="convert videos to tracks and FAP streams (.fap, .fba), one task "
                                            "per video on dask.distributed")
    p.add_argument("inputs", nargs="+", metavar="VIDEO", type=input_path,
                   help="video files (one uncalibrated view each) or recording folders (calib.json + "
                        "view0.mp4, view1.mp4, …)")
    p.add_argument("--clone", required=True, type=input_path,
                   help="clone .npz or speaker name to track every input with, or 'from-video': each "
                        "input's own clone, built from its (first) video and saved as clone.npz")
    p.add_argument("--out", required=True, type=output_folder,
                   help="output folder: one folder per input, manifest.csv/.json")
    p.add_argument("--root", default=None, metavar="DIR", type=input_path,
                   help="mirror the inputs' folders below DIR in --out (default: OUT/NAME per input, "
                        "NAME the video's stem)")
    p.add_argument("--workers", type=integer_type(limits.WORKERS), default=None,
                   help="worker processes of the local cluster (default: one per core; never more than the "
                        "inputs; at most 4 per core and one per 512 MiB of available memory)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="an existing dask scheduler (tcp://HOST:8786) instead of a local cluster; its "
                        "workers must see the inputs and --out at the same paths")
    p.add_argument("--timeout", type=real_type(limits.SCHEDULER_TIMEOUT_S), default=10.0,
                   help="seconds to wait for --scheduler (default 10)")
    p.add_argument("--fap-quant", type=FAP_QUANT, default=1, help="fap_quant of the .fba, 0..31 (default 1)")
    p.add_argument("--fov-deg", type=FOV_DEG, default=None,
                   help="horizontal field of view of uncalibrated videos (default 30, see the README)")
    p.add_argument("--texture-size", type=integer_type(limits.TEXTURE_SIZE), default=None,
                   help="texture atlas side of clones built from video (default: about 3 texels per video "
                        "pixel across the face, 256-2048: 512 on GRID)")
    from tracker.cli.landmarks import add_landmarker_arg
    add_landmarker_arg(p)
    p.add_argument("--force", action="store_true", help="redo inputs converted before")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_convert)


def _options(args):
    from tracker.batch import ConvertOptions
    from tracker.rig.calibration import DEFAULT_FOV_DEG

    return ConvertOptions(quant=args.fap_quant, fov_deg=DEFAULT_FOV_DEG if args.fov_deg is None else args.fov_deg,
                          texture_size=args.texture_size, landmarker=args.landmarker, force=args.force)


def cmd_convert(args) -> int:
    import dataclasses

    from tracker.clones.speakers import get_clone
    from tracker.batch import FROM_VIDEO, convert_batch, find_jobs, needs_landmarker

    opt = _options(args)
    out = Path(args.out)
    jobs = find_jobs(args.inputs, out, args.root)
    clone = None if args.clone == FROM_VIDEO else get_clone(args.clone)
    if needs_landmarker(jobs, clone is None):       # checked here, not once per input on a worker
        from tracker.landmarks.detect import Landmarker
        with Landmarker(opt.landmarker) as lm:
            opt = dataclasses.replace(opt, landmarker=str(lm.model.absolute()))
    failures: list[str] = []
    bar = None

    def on_file(done, total, result):
        nonlocal bar
        if bar is None:
            bar = progress(total, "convert", unit="file", disable=args.quiet)
            bar.update(done)
            return
        bar.update(done - bar.n)
        if result is not None and result.status == "failed":
            failures.append(result.file)
            bar.set_postfix(failed=len(failures))
            bar.write(f"fapclone: warning: {short_path(result.file)}: {result.error}", file=sys.stderr)

    t0 = time.perf_counter()
    try:
        with _client(args, jobs, opt) as client:
            started = time.perf_counter() - t0
            dashboard = None if client is None else client.dashboard_link
            if dashboard:
                print(f"fapclone: dask dashboard: {dashboard}", file=sys.stderr)
            report = convert_batch(client, jobs, out, opt, clone, on_file=on_file)
    finally:
        if bar is not None:
            bar.close()
    summary = {**report.summary(), "startup_seconds": round(started, 2),
               "total_seconds": round(time.perf_counter() - t0, 2), "out": str(out),
               "dashboard": None if dashboard is None else str(dashboard)}
    if args.json:
        print_json(summary)
    else:
        c = report.counts
        print(f"converted {c['ok']}, skipped {c['skipped']}, failed {c['failed']} of {summary['files']} "
              f"files in {summary['seconds']} s ({summary['files_per_minute']} files/min on "
              f"{summary['workers']} workers); manifest: {report.manifest[0]}")
        if summary["with_warnings"]:
            print(f"{summary['with_warnings']} files with warnings (flagged or lost frames, dropped frames): "
                  f"see {report.manifest[1]}")
    sys.stdout.flush()
    if report.counts["failed"]:
        print(f"fapclone: {report.counts['failed']} of {len(jobs)} files failed (see "
              f"{short_path(report.manifest[0])})", file=sys.stderr)
        return 1
    return 0


def _client(args, jobs, opt):
    """open_client, or no cluster at all (None) when every job was converted before (a rerun)."""
    from tracker.batch import open_client, read_result

    if not opt.force and all(read_result(j.output) is not None for j in jobs):
        return contextlib.nullcontext(None)
    return open_client(args.workers, args.scheduler, args.timeout, landmarker=opt.landmarker, tasks=len(jobs))
