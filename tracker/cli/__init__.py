"""The `fapclone` command line (also `python -m tracker`).

Each command group lives in its own module exposing `register(commands, bench)`, where both are
argparse sub-parser collections: `commands` for top-level commands, `bench` for `fapclone bench …`.
A command's handler is stored with `set_defaults(func=handler)`; it takes the parsed arguments and
returns an exit status (0 or None for success). Declare file arguments with the types of
`tracker.cli.util` (`input_path`, `output_path`, `output_folder`) and numbers with its validators
(`integer`, `real`, …): the boundary below then checks outputs before the work starts.

`main` is the one boundary between the library and the user (docs/reliability.md):

- bad input: any FapcloneError, and any OSError (a read-only folder, an output that is a folder,
  a full disk, a too-long name, a closed descriptor), is one line `fapclone: error: …` on stderr,
  exit status 2; `--debug` shows the traceback instead. Usage errors are one line too.
- outputs are checked before the work (`render.files.check_output`): writable, not a folder, not
  one of the inputs, two outputs not the same file. Files are published by the library's
  `render.files.Outputs` transactions: all of a result or nothing.
- SIGINT, SIGTERM and SIGHUP raise KeyboardInterrupt in the main thread (never inside an import:
  delivered again once it is over), so every open transaction removes its temporary files and
  publishes nothing; exit status 128 + the signal number, one line `fapclone: interrupted`.
  Once the command has returned (its files published), a signal is ignored: the report is
  delivered and the status is the command's (a process entry keeps them ignored to the end).
- library errors name parameters (`tracker.limits.ParameterError`: `fov_deg must be …`): the
  line names the command's flag instead (`--fov-deg must be …`). An OpenCV `cv2.error` that
  escapes a solver is one line too.
- stdout is the command's report, delivered when the command has succeeded (so it never
  announces a file that was not published); a reader that went away (a closed pipe: `| head -1`)
  ends the command quietly with status 141 (128 + SIGPIPE), whatever PYTHONUNBUFFERED says.
- native libraries' messages on descriptor 2 (FFmpeg "moov atom not found", OpenCV's writer
  warnings, libjpeg, Mesa) are captured, never shown before our line; the readers turn the ones
  that matter into their own messages. Python warnings print as one line `fapclone: warning: …`;
  numpy's RuntimeWarnings are counted and reported in one line at the end of a successful command.
  `--debug` shows everything as it comes.
"""
from __future__ import annotations

import argparse
import importlib
import io
import os
import signal
import sys
import threading
import warnings

from render.errors import FapcloneError, short_path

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
    "tracker.cli.export",
    "tracker.cli.view",
    "tracker.cli.bench",
    "tracker.cli.fap",
    "tracker.cli.experiment",
)

#: Exit statuses.
EXIT_ERROR = 2
EXIT_PIPE = 128 + signal.SIGPIPE
#: Signals that end a command cleanly (temporary files removed, nothing published).
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class Parser(argparse.ArgumentParser):
    """argparse with one-line usage errors (`fapclone: error: argument --fps: … (see fapclone play
    --help)`), like every other refusal."""

    def error(self, message):
        self.exit(EXIT_ERROR, f"fapclone: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="fapclone",
        description="Video-realistic 3D talking clones: track, code and interpret MPEG-4 FAPs.",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks and native library messages")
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
    return EXIT_ERROR


# ------------------------------------------------------------------ the boundary
class Interrupted(KeyboardInterrupt):
    """SIGINT, SIGTERM or SIGHUP received: unwinds like Ctrl-C."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


__all__ = ["main", "COMMAND_MODULES"]


def main(argv: list[str] | None = None) -> int:
    """Run one command; returns its exit status (0 success, 2 bad input, 128+N signal N)."""
    real_stdout = sys.stdout
    report = io.StringIO()
    sys.stdout = report
    ok = False
    signals = _Signals()
    try:
        with signals:
            try:
                status, ok = _run(argv, signals)
            finally:
                sys.stdout = real_stdout
            if ok:                     # signals ignored now (signals.finished): the result is out
                status = _deliver(report.getvalue(), real_stdout, status)
                ok = False
    except KeyboardInterrupt as e:     # a signal outside the command (while parsing)
        status = 128 + getattr(e, "signum", signal.SIGINT)
        _say(_stopped(status - 128))
    finally:
        sys.stdout = real_stdout
        if argv is None and signals.finished:      # the process ends now: no late 143
            _ignore(STOP_SIGNALS)
    return status


def _ignore(signals) -> None:
    if threading.current_thread() is threading.main_thread():
        for s in signals:
            try:
                signal.signal(s, signal.SIG_IGN)
            except (OSError, ValueError):
                pass


def _run(argv, signals=None) -> tuple[int, bool]:
    """(status, whether the report on stdout is to be delivered)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:            # --help (0) or a usage error (2, its line printed)
        return (e.code if isinstance(e.code, int) else EXIT_ERROR), True
    if not getattr(args, "func", None):
        if signals is not None:
            signals.finished = True
        return _usage(parser), True
    from tracker.cli.util import check_paths
    with _NativeStderr(enabled=not args.debug), _Warnings() as warned:
        try:
            check_paths(args)
            status = int(args.func(args) or 0)
            if signals is not None:
                signals.finished = True
            warned.report()
            return status, True
        except KeyboardInterrupt as e:
            signum = getattr(e, "signum", signal.SIGINT)
            _say(_stopped(signum))
            return 128 + signum, False
        except BrokenPipeError:
            _quiet_stream(sys.stderr)
            return EXIT_PIPE, False
        except (FapcloneError, OSError, MemoryError, RecursionError) as e:
            if args.debug:
                raise
            _say(f"fapclone: error: {_message(e, parser, args)}")
            return EXIT_ERROR, False
        except Exception as e:
            if args.debug or not _is_cv2_error(e):
                raise
            _say(f"fapclone: error: {_cv2_message(e)}")
            return EXIT_ERROR, False


def _is_cv2_error(e: BaseException) -> bool:
    return type(e).__name__ == "error" and (type(e).__module__ or "").startswith("cv2")


def _cv2_message(e: BaseException) -> str:
    """One line for an OpenCV error (`cv2.error: … (-215:Assertion failed) npoints >= 0 in function
    'solvePnP'`): the failed function and its reason."""
    text = " ".join(str(e).split())
    func = getattr(e, "func", "") or ""
    err = getattr(e, "err", "") or text[-160:]
    return f"OpenCV could not solve this input ({func.strip() or 'cv2'}: {str(err).strip()[:160]})"


def _stopped(signum: int) -> str:
    return ("fapclone: interrupted" if signum == signal.SIGINT else
            f"fapclone: {signal.Signals(signum).name} received, stopped")


def _message(e: BaseException, parser=None, args=None) -> str:
    """One line for an error (a ParameterError names the command's flag, when it has one)."""
    from tracker.limits import ParameterError
    if isinstance(e, ParameterError) and parser is not None:
        from tracker.cli.util import flag_for
        flag = flag_for(parser, args, e.parameter)
        if flag is not None:
            return f"{flag} {e.detail}".splitlines()[0]
    if isinstance(e, FapcloneError):
        text = str(e).splitlines()[0] if str(e).strip() else type(e).__name__
        return text
    if isinstance(e, OSError):
        name = e.filename if e.filename is not None else None
        reason = e.strerror or str(e) or type(e).__name__
        return f"{short_path(name)}: {reason}" if name is not None else reason
    if isinstance(e, MemoryError):
        return "not enough memory for this input"
    if isinstance(e, RecursionError):
        return "input nested too deeply"
    return type(e).__name__


def _say(line: str) -> None:
    """Print one line on stderr; a stderr that went away is ignored."""
    try:
        print(line, file=sys.stderr, flush=True)
    except (OSError, ValueError, AttributeError):
        pass


def _deliver(text: str, stream, status: int) -> int:
    """Write the report on stdout; a closed stdout ends quietly with EXIT_PIPE."""
    if not text:
        return status
    try:
        if stream is None:
            return EXIT_PIPE
        stream.write(text)
        stream.flush()
    except (BrokenPipeError, ValueError):
        _quiet_stream(stream)
        return EXIT_PIPE
    except OSError:
        _quiet_stream(stream)
        return EXIT_PIPE
    return status


def _quiet_stream(stream) -> None:
    """Point a broken stream's descriptor at /dev/null, so the interpreter's final flush does
    not print "Exception ignored … BrokenPipeError"."""
    try:
        fd = stream.fileno()
    except (AttributeError, OSError, ValueError):
        return
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, fd)
        os.close(devnull)
    except OSError:
        pass


class _Signals:
    """STOP_SIGNALS raise Interrupted in the main thread; previous handlers restored on exit.

    Never in the middle of an import: an exception there leaves half-initialised modules behind
    (networkx then fails with "Algorithm already exists", torch may abort) and some libraries
    swallow it in `except:` around their imports. Never inside llvmlite (numba loading or compiling
    a kernel): raised in one of its ctypes callbacks the exception is swallowed ("Exception ignored
    on calling ctypes callback function", the signal lost), raised in a constructor it leaves an
    object whose destructor prints a traceback at exit. Never inside PyOpenGL: raised in the Python
    converter of a ctypes argument it comes out as `ctypes.ArgumentError("argument 3: Interrupted:
    SIGINT")`, a traceback instead of a stop. A signal that arrives there is delivered again every
    RETRY_S seconds until the import, the llvmlite or the OpenGL call is over; so is one that lands
    in a destructor (`__del__`: pyrender's `OffscreenRenderer` releasing its context). The clean-up itself is
    protected by `render.files.uninterrupted`, so a second signal cannot cut it.
    """

    RETRY_S = 0.05

    def __init__(self):
        self.old = {}
        self.finished = False      # the command returned: a signal now changes nothing

    def _handler(self, signum, frame):
        if self.finished:
            return
        if _deferred(frame):
            t = threading.Timer(self.RETRY_S, os.kill, (os.getpid(), signum))
            t.daemon = True
            t.start()
            return
        raise Interrupted(signum)

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for s in STOP_SIGNALS:
                try:
                    self.old[s] = signal.signal(s, self._handler)
                except (OSError, ValueError):
                    pass
        return self

    def __exit__(self, *exc):
        for s, h in self.old.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)
        return False


#: Where a signal must not raise (see `_Signals`): an import, the ctypes bindings of llvmlite and
#: PyOpenGL.
_DEFERRED_PLACES = ("<frozen importlib", f"{os.sep}llvmlite{os.sep}", f"{os.sep}OpenGL{os.sep}")


def _deferred(frame) -> bool:
    """True when `frame` (or a caller) is executing an import, llvmlite or PyOpenGL code, or a
    destructor (`__del__`: an exception there is printed as "Exception ignored" and the signal lost)."""
    while frame is not None:
        name = frame.f_code.co_filename
        if (name.startswith(_DEFERRED_PLACES[0]) or any(p in name for p in _DEFERRED_PLACES[1:])
                or frame.f_code.co_name == "__del__"):
            return True
        frame = frame.f_back
    return False


class _NativeStderr:
    """Descriptor 2 → a temporary file for the command (native libraries' messages); Python's
    sys.stderr keeps writing to the terminal through a duplicate of the original descriptor.
    FAPCLONE_NATIVE_LOG=FILE keeps the messages (appended to FILE, with a Python traceback of
    every thread should the process crash)."""

    def __init__(self, enabled: bool = True):
        self.enabled = enabled
        self.saved = None

    def __enter__(self):
        if not self.enabled:
            return self
        import tempfile
        log = os.environ.get("FAPCLONE_NATIVE_LOG")
        try:
            self.sink = open(log, "ab") if log else tempfile.TemporaryFile()
            self.saved = os.dup(2)
        except OSError:
            self.saved = None
            return self
        if log:
            import faulthandler
            faulthandler.enable(self.sink, all_threads=True)
        self.old_stderr = sys.stderr
        self.new_stderr = None
        try:
            real = sys.stderr is not None and sys.stderr.fileno() == 2
        except (AttributeError, OSError, ValueError):
            real = False
        if real:
            sys.stderr.flush()
            self.new_stderr = open(os.dup(self.saved), "w", buffering=1, encoding=sys.stderr.encoding,
                                   errors="backslashreplace")
            sys.stderr = self.new_stderr
        os.dup2(self.sink.fileno(), 2)
        return self

    def __exit__(self, *exc):
        if self.saved is None:
            return False
        try:
            if sys.stderr is not None:
                sys.stderr.flush()
        except (OSError, ValueError):
            pass
        os.dup2(self.saved, 2)
        os.close(self.saved)
        if self.new_stderr is not None:
            sys.stderr = self.old_stderr
            try:
                self.new_stderr.close()
            except OSError:
                pass
        self.sink.close()
        return False


class _Warnings:
    """Python warnings as one line each (`fapclone: warning: …`); numpy's RuntimeWarnings counted
    and reported in one line by `report()` (called when the command succeeded)."""

    def __init__(self):
        self.numeric, self.first = 0, ""

    def _show(self, message, category, filename, lineno, file=None, line=None):
        text = str(message).strip().splitlines()
        text = text[0] if text else category.__name__
        if issubclass(category, RuntimeWarning):
            self.numeric += 1
            self.first = self.first or text
            return
        _say(f"fapclone: warning: {text}")

    def __enter__(self):
        self.ctx = warnings.catch_warnings()
        self.ctx.__enter__()
        warnings.showwarning = self._show
        return self

    def report(self) -> None:
        if self.numeric:
            n = self.numeric
            _say(f"fapclone: warning: {n} numerical warning{'s' if n > 1 else ''} "
                 f"(first: {self.first}); results may hold NaN or clipped values")
            self.numeric, self.first = 0, ""

    def __exit__(self, *exc):
        self.ctx.__exit__(*exc)
        return False


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
