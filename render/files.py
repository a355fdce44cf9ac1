"""Files written and read safely: outputs published all at once or not at all, and one .npz reader
with one-line errors.

Writing: `Outputs`, one transaction per result
------------------------------------------------
Every output file goes through a transaction. Each file is written under a temporary name beside
its target (`.NAME.XXXXXXXX.partial.SUFFIX`, same folder so that the final rename is atomic, same
suffix so that format-by-suffix writers — OpenCV, matplotlib, trimesh — work); when the `with`
block ends without an exception, all the files are published together (renamed onto their
targets); when it ends with an exception — a FapcloneError, a full disk, Ctrl-C, SIGTERM turned into
KeyboardInterrupt by the CLI — every temporary file is removed and no target is created or
changed::

    from render.files import Outputs

    with Outputs() as out:                        # the results of one command
        write_fap(stream, "speech.fap")           # every atomic_write / VideoWriter inside joins `out`
        np.savez(out.path("p.npz"), P=P)          # or fill a temporary path yourself
        out.write("t.csv", lambda f: f.write(data))
    # here speech.fap, p.npz and t.csv all exist (new contents), or none was touched

The rules (docs/reliability.md says how each is tested):

- Joining: `atomic_write` (and everything built on it: `write_json`, `write_fap`,
  `save_calibration`, `render.clone.save`, `tracker.rig.video.VideoWriter`) is a one-file
  transaction; inside an open `Outputs` block it joins it, so a library function that writes two
  files (`save_track`, `synthesize`) is all-or-nothing on its own and also inside a caller's block.
  Nested blocks publish with the outermost one.
- Files appear only when the outermost block ends: do not read them back inside it. A pipeline
  that reads back what it wrote (the demo) writes into `Outputs.folder(target)`, a staging folder
  (hidden, inside `target`) whose whole tree is published into `target` at the end; files written
  there by nested transactions are published into it at once.
- Publishing renames the files back to back with SIGINT/SIGTERM deferred; if one rename fails, the
  ones already done are undone (replaced files restored from hard-link backups).
- Targets that are not regular files: a character device or FIFO (`/dev/null`, `/dev/stdout`, a
  named pipe) is written through (its temporary file lives in the system temp folder and is copied
  into the device when published); a folder, a block device or a socket is refused. A symlink is
  kept and the file it points to is replaced. The mode of a replaced file is kept.
- Missing parent folders are created, and removed again when the transaction fails.
- Any OSError on the way (read-only or immutable folder, parent is a file, name too long, full
  disk, closed descriptor) becomes an `OutputError` naming the target and the reason.
- `check_output(path, inputs)` fails fast, before a long computation: same checks, nothing created,
  and an output that is one of the command's inputs is refused.
"""
from __future__ import annotations

import contextvars
import errno
import json
import os
import shutil
import signal
import stat
import tempfile
import threading
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import FapcloneError, short_path

#: Temporary names: `.{name[:NAME_KEEP]}.{random}.partial{suffix}`, short enough for any target.
NAME_KEEP = 64
PARTIAL = ".partial"


class OutputError(FapcloneError):
    """An output that cannot be written or published: one line naming the path and the reason."""


def _reason(e: OSError) -> str:
    if e.errno == errno.ENOSPC:
        return "no space left on the device"
    return e.strerror or type(e).__name__


def output_error(target, e: OSError | str) -> OutputError:
    """OutputError('cannot write TARGET: REASON') from an OSError or a reason."""
    return OutputError(f"cannot write {short_path(target)}: {e if isinstance(e, str) else _reason(e)}")


# ----------------------------------------------------------------- signals
@contextmanager
def uninterrupted():
    """Defer SIGINT and SIGTERM for the duration of the block (publishing and clean-up must not be
    cut in the middle); a signal received meanwhile is re-raised when the block ends. A no-op
    outside the main thread (Python delivers signals there only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got: list[int] = []
    old = {}
    for s in (signal.SIGINT, signal.SIGTERM):
        if signal.getsignal(s) is not None:      # None: a handler not installed from Python
            old[s] = signal.signal(s, lambda signum, frame: got.append(signum))
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if got:
            signal.raise_signal(got[0])


# ------------------------------------------------------------- the targets
@dataclass
class _Target:
    path: Path          # where the content goes (symlinks resolved for regular files)
    through: bool       # a character device / FIFO: copied into, never replaced
    exists: bool        # a regular file is there now


def _classify(path: Path) -> _Target:
    """What publishing onto `path` means; OutputError when it must not be written."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        if str(path).startswith(("/dev/fd/", "/proc/self/fd/")):
            raise output_error(path, "not an open file descriptor") from None
        real = Path(os.path.realpath(path)) if os.path.islink(path) else path   # dangling link
        return _Target(real, False, False)
    except OSError as e:             # parent is a file, name too long, symlink loop, no permission
        raise output_error(path, e) from None
    if stat.S_ISREG(st.st_mode):
        return _Target(Path(os.path.realpath(path)), False, True)
    if stat.S_ISDIR(st.st_mode):
        raise output_error(path, "it is a folder")
    if stat.S_ISCHR(st.st_mode) or stat.S_ISFIFO(st.st_mode):
        return _Target(Path(path), True, False)
    raise output_error(path, "not a regular file (block device or socket); refusing to replace it")


def _missing_parents(folder: Path) -> list[Path]:
    """Ancestors of `folder` (itself included) that do not exist, outermost first."""
    out = []
    p = folder
    while not os.path.lexists(p):
        out.append(p)
        if p.parent == p:
            break
        p = p.parent
    return out[::-1]


def _temp_name(target: Path) -> tuple[str, str]:
    """(prefix, suffix) of a temporary file for `target`: the suffix is the target's (two for
    compressed names such as .yml.gz), so that writers choosing the format by name agree."""
    sfx = target.suffixes[-2:] if target.suffix.lower() in (".gz", ".bz2", ".xz") else target.suffixes[-1:]
    suffix = "".join(sfx)
    suffix = suffix if len(suffix) <= 16 else ""
    return f".{target.name[:NAME_KEEP]}.", f"{PARTIAL}{suffix}"


def _same_file(a, b) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def check_output(path, inputs=(), folder: bool = False) -> None:
    """Fail fast when `path` cannot be written, before any work and without creating anything.

    Args:
        path: an output file (or, with folder=True, an output folder).
        inputs: paths the command reads; an output that is one of them is refused.
    Raises:
        OutputError: `path` is a folder (or, for a folder, a file), a block device or socket,
        lies under a file, has a too-long name, is one of `inputs`, or its (nearest existing)
        folder is not writable (os.access: a read-only file system, an immutable folder, no
        permission). A full disk shows only when writing.
    """
    p = Path(path)
    for i in inputs:
        if _same_file(p, i):
            raise OutputError(f"output {short_path(p)} is also an input ({short_path(i)}); "
                              f"choose another output name")
    if folder:
        try:
            st = os.stat(p)
        except FileNotFoundError:
            st = None
        except OSError as e:
            raise output_error(p, e) from None
        if st is not None and not stat.S_ISDIR(st.st_mode):
            raise output_error(p, "it exists and is not a folder")
        start = p
    else:
        t = _classify(p)
        if t.through:
            return
        start = t.path.parent
    probe_in = start
    while not os.path.lexists(probe_in) and probe_in.parent != probe_in:
        probe_in = probe_in.parent
    if not os.path.isdir(probe_in):
        raise output_error(p, f"{short_path(probe_in)} is not a folder")
    if not os.access(probe_in, os.W_OK | os.X_OK):      # as root too: read-only or immutable
        try:
            ro = bool(os.statvfs(probe_in).f_flag & os.ST_RDONLY)
        except OSError:
            ro = False
        why = "read-only file system" if ro else "Operation not permitted (the folder is read-only or immutable)"
        raise output_error(p, why)


# ------------------------------------------------------------ transactions
_active: contextvars.ContextVar = contextvars.ContextVar("fapclone_outputs", default=None)


@dataclass
class _Entry:
    target: _Target
    tmp: Path
    ready: bool = True      # False while a writer (VideoWriter) still owns the temporary file


class Outputs:
    """A set of output files published together: see the module docstring.

    Methods:
        path(target) → Path: a temporary path for `target`; fill it yourself.
        write(target, write): write(binary file object) into a temporary file for `target`.
        folder(target) → Path: a staging folder whose tree is published into folder `target`.
        pending(tmp) / finished(tmp) / discard(tmp): for writers that own a temporary file for a
            while (VideoWriter): not publishable until finished; discard removes it.
        commit() / abort(): what the end of the block does (commit hands the files to an
            enclosing block, abort removes them); call them yourself only without `with` (an
            object that holds files across calls, like VideoWriter; it joins the block that was
            open when it was made).
    """

    def __init__(self):
        self._entries: dict[Path, _Entry] = {}
        self._folders: list[tuple[Path, Path]] = []   # (staging, target)
        self._made: list[Path] = []                   # folders created for targets
        self._parent: Outputs | None = _active.get()  # a transaction used without `with` joins it too
        self._token = None
        self._done = False

    # -- the block
    def __enter__(self) -> "Outputs":
        self._parent = _active.get()
        self._token = _active.set(self)
        return self

    def __exit__(self, exc_type, exc, tb):
        _active.reset(self._token)
        self._token = None
        if exc_type is None:
            self.commit()
        else:
            self.abort()
        return False

    # -- adding files
    def path(self, target) -> Path:
        """A new temporary file for `target` (created empty, mode 0600 until published); a second
        file for the same target replaces the first."""
        return self._add(Path(target)).tmp

    def write(self, target, write) -> Path:
        """Call write(f) on a binary file object of a new temporary file for `target`; OSError
        (a full disk) becomes OutputError. Returns the target."""
        target = Path(target)
        e = self._add(target)
        try:
            with open(e.tmp, "wb") as f:
                write(f)
        except OSError as err:
            self.discard(e.tmp)
            raise output_error(target, err) from None
        return target

    def folder(self, target) -> Path:
        """A staging folder for the folder `target`: fill it freely (read back too); its files are
        moved into `target` (other files there untouched) when the transaction is published, or
        removed with it. The staging folder is a hidden `.fapclone-staging.*.partial` inside
        `target` (made if missing, and removed again on failure)."""
        target = Path(target)
        check_output(target, folder=True)
        self._prepare_folder(target)
        remove_stale_staging(target)
        try:
            staging = Path(tempfile.mkdtemp(prefix=f"{STAGING_PREFIX}{os.getpid()}.", suffix=PARTIAL, dir=target))
        except OSError as e:
            raise output_error(target, e) from None
        self._folders.append((staging, target))
        return staging

    def pending(self, tmp) -> None:
        """Mark a temporary file as still being written (publishing it now is an error)."""
        self._entry_of(tmp).ready = False

    def finished(self, tmp) -> None:
        self._entry_of(tmp).ready = True

    def discard(self, tmp) -> None:
        """Forget and remove a temporary file (its target is left as it was)."""
        for k, e in list(self._entries.items()):
            if e.tmp == Path(tmp):
                del self._entries[k]
                _unlink(e.tmp)

    # -- ending
    def commit(self) -> None:
        """Publish every file, or hand them to the innermost enclosing transaction still open (a
        writer closed after its block ended publishes by itself)."""
        parent = self._parent
        while parent is not None and parent._done:
            parent = parent._parent
        if parent is not None:
            parent._adopt(self)
        else:
            self._publish()
        self._entries, self._folders, self._made = {}, [], []
        self._done = True

    def abort(self) -> None:
        """Remove every temporary file and staging folder, and the folders made for them."""
        with uninterrupted():
            for e in self._entries.values():
                _unlink(e.tmp)
            for staging, _ in self._folders:
                shutil.rmtree(staging, ignore_errors=True)
            for d in reversed(self._made):
                try:
                    os.rmdir(d)
                except OSError:
                    pass
        self._entries, self._folders, self._made = {}, [], []
        self._done = True

    # -- internals
    def _entry_of(self, tmp) -> _Entry:
        for e in self._entries.values():
            if e.tmp == Path(tmp):
                return e
        raise KeyError(tmp)

    def _staging_of(self, path: Path) -> Path | None:
        """The staging folder (of this or an enclosing transaction) holding `path`, if any."""
        t = self
        while t is not None:
            for staging, _ in t._folders:
                if Path(os.path.realpath(path)).is_relative_to(os.path.realpath(staging)):
                    return staging
            t = t._parent
        return None

    def _prepare_folder(self, folder: Path) -> Path:
        missing = _missing_parents(folder)
        for d in missing:
            try:
                os.mkdir(d)
            except FileExistsError:
                continue
            except OSError as e:
                raise output_error(d, e) from None
            self._made.append(d)
        if not os.path.isdir(folder):
            raise output_error(folder, "not a folder")
        return folder

    def _add(self, target: Path) -> _Entry:
        t = _classify(target)
        if t.through:
            where = Path(tempfile.gettempdir())
        else:
            try:
                where = self._prepare_folder(t.path.parent)
            except OutputError as e:   # name the target, not the folder
                raise output_error(target, str(e).split(": ", 1)[-1]) from None
        prefix, suffix = _temp_name(t.path)
        try:
            fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=where)
        except OSError as e:
            raise output_error(target, e) from None
        os.close(fd)
        key = t.path if not t.through else Path(target)
        old = self._entries.pop(key, None)
        if old is not None:
            _unlink(old.tmp)
        e = _Entry(t, Path(tmp))
        self._entries[key] = e
        return e

    def _adopt(self, child: "Outputs") -> None:
        """Take over a finished nested transaction's files (files inside a staging folder of ours
        are published there at once: the folder is the unit)."""
        direct = {k: e for k, e in child._entries.items() if self._staging_of(e.target.path)}
        if any(not e.ready for e in direct.values()):
            child.abort()
            raise OutputError("cannot publish a file whose writer was not closed")
        for k, e in child._entries.items():
            if k not in direct:
                old = self._entries.pop(k, None)
                if old is not None:
                    _unlink(old.tmp)
                self._entries[k] = e
        self._folders += child._folders
        self._made += child._made
        if direct:
            _publish_entries(list(direct.values()))

    def _publish(self) -> None:
        unfinished = [e for e in self._entries.values() if not e.ready]
        if unfinished:
            self.abort()
            raise OutputError(f"cannot publish {short_path(unfinished[0].target.path)}: "
                              f"its writer was not closed")
        entries = list(self._entries.values())
        staged = [e for e in entries if self._staging_of(e.target.path)]
        try:
            if staged:
                _publish_entries(staged)
            entries = [e for e in entries if e not in staged]
            for staging, target in self._folders:
                entries += self._folder_entries(staging, target)
            _publish_entries(entries)
        except BaseException:
            self.abort()
            raise
        for staging, _ in self._folders:
            shutil.rmtree(staging, ignore_errors=True)

    def _folder_entries(self, staging: Path, target: Path) -> list[_Entry]:
        out = []
        for root, _, files in os.walk(staging):
            for name in sorted(files):
                src = Path(root) / name
                dst = target / src.relative_to(staging)
                t = _classify(dst)
                if not t.through:
                    self._prepare_folder(t.path.parent)
                out.append(_Entry(t, src))
        return out


#: Name of a staging folder: STAGING_PREFIX + the pid of the process that made it + "." + random + PARTIAL.
STAGING_PREFIX = ".fapclone-staging."


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:          # another user's process: alive
        return True
    return True


def remove_stale_staging(folder) -> int:
    """Remove the staging folders in `folder` left by processes that no longer run (a killed
    command: SIGKILL, a crash); returns how many. A staging folder of a running process is kept."""
    n = 0
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return 0
    for e in entries:
        if not (e.name.startswith(STAGING_PREFIX) and e.name.endswith(PARTIAL)):
            continue
        pid = e.name[len(STAGING_PREFIX):].split(".", 1)[0]
        if pid.isdigit() and not _alive(int(pid)) and e.is_dir(follow_symlinks=False):
            shutil.rmtree(e.path, ignore_errors=True)
            n += 1
    return n


def _unlink(p: Path) -> None:
    try:
        os.unlink(p)
    except FileNotFoundError:
        pass


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _publish_entries(entries: list[_Entry]) -> None:
    """Rename every temporary file onto its target, SIGINT/SIGTERM deferred; on a failure undo the
    renames already done (previous contents restored) and raise OutputError. Write-through targets
    (devices, FIFOs) come last: they cannot be undone."""
    entries = sorted(entries, key=lambda e: e.target.through)
    mode_new = 0o666 & ~_umask()
    done: list[tuple[_Entry, Path | None]] = []
    failed = None
    with uninterrupted():
        try:
            for e in entries:
                failed = e
                t = _classify(e.target.path) if not e.target.through else e.target
                if t.through:
                    _copy_into(e.tmp, t.path)
                    _unlink(e.tmp)
                    continue
                backup = None
                if t.exists:
                    os.chmod(e.tmp, stat.S_IMODE(os.stat(t.path).st_mode))
                    backup = _backup(t.path)
                else:
                    os.chmod(e.tmp, mode_new)
                os.replace(e.tmp, t.path)
                done.append((e, backup))
        except BaseException as err:
            for e, backup in reversed(done):
                try:
                    if backup is not None:
                        os.replace(backup, e.target.path)
                    else:
                        os.unlink(e.target.path)
                except OSError:
                    pass
            for e in entries:
                _unlink(e.tmp)
            if isinstance(err, OSError):
                raise output_error(failed.target.path, err) from None
            raise
        for _, backup in done:
            if backup is not None:
                _unlink(backup)


def _backup(path: Path) -> Path | None:
    """A hard link to the current file (undo of a replace), or None where links do not work."""
    prefix, suffix = _temp_name(path)
    b = path.parent / f"{prefix}{os.getpid()}.{id(path):x}.backup{suffix}"
    try:
        os.link(path, b)
        return b
    except OSError:
        return None


def _copy_into(tmp: Path, device: Path) -> None:
    """Write a finished temporary file into a character device or FIFO (never replaced)."""
    try:
        with open(tmp, "rb") as src, open(device, "wb") as dst:
            shutil.copyfileobj(src, dst, 1 << 20)
    except OSError as e:
        raise output_error(device, e) from None


def current() -> Outputs | None:
    """The innermost open transaction, or None."""
    return _active.get()


def atomic_write(path, write) -> Path:
    """Call write(binary file object) into a temporary file beside `path`, then publish it onto
    `path` (a one-file transaction: inside an open `Outputs` block it joins it)."""
    with Outputs() as out:
        return out.write(path, write)


def publish(tmp, path) -> None:
    """Publish a finished temporary file onto `path` now (rules of the module docstring). Prefer
    `Outputs.path`, which also cleans up after failures."""
    _publish_entries([_Entry(_classify(Path(path)), Path(tmp))])


# ------------------------------------------------------------------ reading
def read_npz(path: str | os.PathLike, what: str, error=FapcloneError, keys=None) -> dict:
    """All arrays (or only `keys`) of an .npz file as a dict; `error` with one line naming the
    file when it is missing or unreadable (corrupted, truncated, pickled objects)."""
    path = Path(path)
    try:
        ok = path.is_file()
    except OSError as e:
        raise error(f"cannot read {short_path(path)}: {_reason(e)}") from None
    if not ok:
        raise error(f"{what} file not found: {short_path(path)}")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files if keys is None or k in keys}
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same user error
        detail = str(e).splitlines()[0] if str(e) else ""
        raise error(f"{short_path(path)}: not a readable {what} file ({type(e).__name__}: {detail})") from None


#: Bounds of per-frame values read from files (parameter and pose sequences): |P| in units of the
#: capture's standard deviation (a clone's useful range is a few units), axis-angle |rotation| in
#: radians (unwrapped sequences may exceed pi), |translation| in mm. Beyond them a render or a
#: projection overflows.
SEQUENCE_BOUNDS = {"P": 1e3, "rotation": 1e3, "translation": 1e6}


def numeric_array(a, what: str, error=FapcloneError) -> np.ndarray:
    """`a` as a float64 array; `error` naming `what` when its values are not real numbers (strings,
    objects, complex numbers)."""
    a = np.asarray(a)
    if a.dtype.kind not in "biuf":
        kind = "complex numbers" if a.dtype.kind == "c" else f"dtype {a.dtype}"
        raise error(f"{what} must hold real numbers, got {kind}")
    return a.astype(np.float64)


def real_array(a, what: str, shape=None, error=FapcloneError, finite: bool = True,
               bounds: tuple[float, float] | None = None) -> np.ndarray:
    """`a` as a float64 array of real numbers, checked: `shape` (a tuple with None for any size;
    e.g. (None, 6)), finiteness, and `bounds` (lo, hi) inclusive; `error` naming `what` otherwise.
    An empty dimension given as None must be non-zero."""
    v = numeric_array(a, what, error)
    if shape is not None:
        ok = v.ndim == len(shape) and all(s is None and n > 0 or n == s for n, s in zip(v.shape, shape))
        if not ok:
            want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
            raise error(f"{what} must be an array of shape {want}, got {v.shape}")
    if finite and not np.all(np.isfinite(v)):
        raise error(f"{what} contains NaN or infinite values")
    if bounds is not None and v.size and (v.min() < bounds[0] or v.max() > bounds[1]):
        raise error(f"{what} must lie in [{bounds[0]:g}, {bounds[1]:g}], got values in "
                    f"[{v.min():g}, {v.max():g}]")
    return v


def positive_number(a, what: str, error=FapcloneError, maximum: float | None = None) -> float:
    """The one finite positive number held by `a` (a scalar or one-element array), else `error`;
    also above `maximum` when given."""
    v = numeric_array(a, what, error).reshape(-1)
    if v.shape != (1,) or not (np.isfinite(v[0]) and v[0] > 0) or (maximum is not None and v[0] > maximum):
        limit = f" (at most {maximum:g})" if maximum is not None else ""
        raise error(f"{what} must be one positive number{limit}")
    return float(v[0])


def write_json(obj, path) -> Path:
    """Write obj as indented JSON to `path` atomically."""
    path = Path(path)
    atomic_write(path, lambda f: f.write((json.dumps(obj, indent=2) + "\n").encode()))
    return path
