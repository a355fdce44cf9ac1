"""The `fapclone` command line (also `python -m tracker`).

Each command group lives in its own module exposing `register(commands, bench)`, where both are
argparse sub-parser collections: `commands` for top-level commands, `bench` for `fapclone bench …`.
A command's handler is stored with `set_defaults(func=handler)`; it takes the parsed arguments and
returns an exit status (0 or None for success).

Any FapcloneError (bad input) is printed as one line on stderr with exit status 2; `--debug`
shows the traceback instead. Ctrl-C exits with status 130.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from render.errors import FapcloneError

#: Modules that register commands, in help order. A module not yet present is skipped.
COMMAND_MODULES = (
    "tracker.cli.demo",
    "tracker.cli.clone",
    "tracker.cli.landmarks",
    "tracker.cli.track",
    "tracker.cli.real",
    "tracker.cli.convert",
    "tracker.cli.calibrate",
    "tracker.cli.play",
    "tracker.cli.bench",
    "tracker.cli.fap",
    "tracker.cli.experiment",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fapclone",
        description="Video-realistic 3D talking clones: track, code and interpret MPEG-4 FAPs.",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    bench_parser = commands.add_parser("bench", help="benchmarks (print JSON)")
    bench = bench_parser.add_subparsers(dest="bench", metavar="BENCH")
    bench_parser.set_defaults(func=lambda a: _usage(bench_parser))
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name == name:
                continue
            raise
        module.register(commands, bench)
    return parser


def _usage(parser: argparse.ArgumentParser) -> int:
    parser.print_help(sys.stderr)
    return 2



def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        return _usage(parser)
    try:
        status = args.func(args)
        return int(status or 0)
    except FapcloneError as e:
        if args.debug:
            raise
        print(f"fapclone: error: {str(e).splitlines()[0] if str(e) else type(e).__name__}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("fapclone: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
