"""Corpus conversion (`fapclone convert`): videos → track.npz, .fap and .fba, one task per input on
dask.distributed.

An input (a `Job`) is a single uncalibrated video (a pinhole camera from `fov_deg`, landmark-guided
tracking), or a recording folder: a calibration file (`calib.json`, `.yml`, `.yaml` or `.xml`) and its
videos `view0.*`, `view1.*`, … one per calibration source, as `fapclone synth` writes them.

Per job (`convert_one`, run on a worker), into a staging folder OUT/.partial/NAME-PID-…:

    1. clone      the given one, or (`clone=None`, "from-video") the speaker's own,
                  built from the job's first video (tracker.clones.from_video)        clone.npz
    2. track      tracker.tracking.track.track_videos                                 track.npz
    3. FAPs       the realised speech FAPs + head rotation 48–50 (`write_fap_files`)  NAME.fap
    4. bitstream  the low-delay bitstream, fap_quant `quant`, an I plane a second     NAME.fba
    5. record     frames, fps, residual, bits/s, timings, warnings (`ConvertResult`)   result.json
    6. publish    the staging folder renamed onto the output folder OUT/NAME (NAME: the input's
                  stem), or OUT/REL with a root folder (REL: the input's path below it, no suffix)

An output folder is published whole or not at all: a failure leaves nothing, a crash or a killed
worker at most its staging folder, removed at the end of the batch. A rerun skips the
jobs whose folder holds a readable result.json (`force` redoes them, replacing the folder once the
new one is complete); a job retried after its worker died is published once (an attempt that finds
the folder already published by another discards its own).

The batch (`convert_batch`) submits the jobs to a dask.distributed Client (`open_client`: a
LocalCluster of single-threaded worker processes, or an existing scheduler), gathers the results as
they complete and writes `manifest.csv` and `manifest.json` into OUT (one row per input, in input
order, `MANIFEST_COLUMNS`). A failing job never stops the batch: its error is recorded. A job whose
worker died is rescheduled by dask; after `distributed.scheduler.allowed-failures` deaths (default
3) it is recorded as failed too.

The library reports progress through `on_file(done, total, result)`; it prints nothing.
"""
from __future__ import annotations

import asyncio
import contextlib
import ctypes
import csv
import dataclasses
import io
import json
import logging
import math
import os
import re
import shutil
import signal
import socket
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from render.clone import save
from render.errors import FapcloneError
from render.files import Outputs, _umask, atomic_write, uninterrupted, write_json

from tracker.clones.from_video import FromVideoOptions, clone_from_video
from tracker.clones.speakers import cache_dir
from tracker.fap.codec import encode
from tracker.fap.fapfile import write_fap
from tracker.fap.params import realised_faps, stream_from_params
from tracker.limits import FAP_QUANT, FOV_DEG, SCHEDULER_TIMEOUT_S, TEXTURE_SIZE, WORKER_MEMORY_MIB, WORKERS, \
    WORKERS_PER_CORE, ParameterError
from tracker.rig.calibration import DEFAULT_FOV_DEG, read_calibration
from tracker.rig.video import video_calibration
from tracker.tracking.track import Status, TrackOptions, save_track, track_videos

FROM_VIDEO = "from-video"
RESULT_FILE = "result.json"
CLONE_FILE = "clone.npz"
TRACK_FILE = "track.npz"
MANIFEST_CSV, MANIFEST_JSON = "manifest.csv", "manifest.json"
MANIFEST_FORMAT, MANIFEST_VERSION = "fapclone-convert-manifest", 1
RESULT_FORMAT = "fapclone-convert-result"
#: ok: converted by this batch; skipped: converted before (figures from its result.json);
#: failed: see `error`; pending: not finished when the batch was interrupted.
STATUSES = ("ok", "skipped", "failed", "pending")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".m4v", ".mpg", ".mpeg", ".webm", ".wmv", ".flv")
CALIBRATION_NAMES = ("calib.json", "calib.yml", "calib.yaml", "calib.xml")
#: Folder of OUT where attempts write before they publish (removed at the end of a batch).
STAGING = ".partial"
MANIFEST_COLUMNS = ("file", "status", "frames", "fps", "residual", "bits_per_s", "seconds", "cpu_seconds",
                    "tracking_fps", "lost_frames", "flagged_frames", "clone", "output", "worker", "error")


class ConvertError(FapcloneError):
    """Bad input of a conversion batch (inputs, output folder, cluster, options)."""


class ConvertParameterError(ConvertError, ParameterError):
    """A ConvertError about one parameter (`root`, `workers`, `scheduler`, …: the CLI names its flag)."""


# ------------------------------------------------------------------ types
@dataclass(frozen=True)
class Job:
    """One conversion task.

    file: the input as given (a video or a recording folder); videos: its absolute video paths,
    one per calibration source; calibration: the recording's calibration file (None: one
    uncalibrated video); output: the absolute output folder; name: the stem of the output files;
    staging: the folder attempts write in before publishing (OUT/.partial, same file system).
    """

    file: str
    videos: tuple[str, ...]
    calibration: str | None
    output: str
    name: str
    staging: str


@dataclass(frozen=True)
class ConvertOptions:
    """Settings of every job of a batch.

    quant: fap_quant of the bitstream (0..31); fov_deg: field of view of uncalibrated videos;
    texture_size: atlas side of clones built from video (None: sized from the face in the video,
    tracker.clones.from_video.atlas_size); landmarker: the MediaPipe model file
    (None: the worker resolves it, tracker.landmarks.detect.resolve_model); force: redo jobs
    converted before.
    """

    quant: int = 1
    fov_deg: float = DEFAULT_FOV_DEG
    texture_size: int | None = None
    landmarker: str | None = None
    force: bool = False

    def __post_init__(self):
        FAP_QUANT.check("quant", self.quant)
        FOV_DEG.check("fov_deg", self.fov_deg)
        if self.texture_size is not None:
            TEXTURE_SIZE.check("texture_size", self.texture_size)


@dataclass
class ConvertResult:
    """What became of one job (a manifest row).

    status: one of STATUSES; frames, fps: of the video; residual: median robust RMS grey-level
    residual of the track; bits_per_s: of the .fba; seconds, cpu_seconds: wall and CPU time of the
    conversion on its worker; tracking_fps: frames per wall second of the tracking loop;
    lost_frames, flagged_frames: track status counts; clone: the clone's name; output: the output
    folder; worker: host:pid that converted it; error: one line when failed; warnings: one line each
    (tracking, dropped frames).
    """

    file: str
    status: str
    output: str = ""
    frames: int = 0
    fps: float = math.nan
    residual: float = math.nan
    bits_per_s: float = math.nan
    seconds: float = 0.0
    cpu_seconds: float = 0.0
    tracking_fps: float = math.nan
    lost_frames: int = 0
    flagged_frames: int = 0
    clone: str = ""
    worker: str = ""
    error: str = ""
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        """JSON-ready fields (NaN as None)."""
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "ConvertResult":
        names = {f.name for f in dataclasses.fields(cls)}
        kw = {k: v for k, v in d.items() if k in names}
        for f in dataclasses.fields(cls):
            if f.type == "float" and kw.get(f.name) is None:
                kw[f.name] = math.nan
        return cls(**kw)


@dataclass
class BatchReport:
    """A batch's outcome.

    results: one per job, in input order; counts: per status; seconds: wall time from the first
    submission to the last result; files_per_minute: jobs converted (status ok) per minute of it;
    cpu_seconds_per_file: mean worker CPU time of the converted jobs; workers: the cluster's workers
    at the start; load_average: os.getloadavg() at the end; manifest: the two files written.
    """

    results: list[ConvertResult]
    counts: dict[str, int]
    seconds: float
    files_per_minute: float
    cpu_seconds_per_file: float
    workers: int
    load_average: tuple[float, float, float]
    manifest: tuple[str, str]

    def summary(self) -> dict:
        return {"files": len(self.results), **self.counts,
                "with_warnings": sum(bool(r.warnings) for r in self.results), "seconds": round(self.seconds, 2),
                "files_per_minute": round(self.files_per_minute, 3),
                "cpu_seconds_per_file": round(self.cpu_seconds_per_file, 2), "workers": self.workers,
                "load_average": [round(v, 2) for v in self.load_average], "manifest": list(self.manifest)}


@dataclass(frozen=True)
class FapFiles:
    """The FAP files of a track: stream (FapStream), encoded (tracker.fap.codec.EncodeResult), the
    paths written and the FAP numbers coded."""

    stream: object
    encoded: object
    fap: Path
    fba: Path
    faps: list[int]


# ------------------------------------------------------------------ FAP files
def write_fap_files(clone, P, rotation, fps: float, out_dir, name: str, quant: int) -> FapFiles:
    """`name`.fap (the speech FAPs the clone realises + head rotation 48–50) and `name`.fba (the
    low-delay bitstream at fap_quant `quant`, an I plane a second) in `out_dir`, both atomically.

    Args:
        P: (F, p) parameters; rotation: (F, 3) axis-angle head rotations (model → world); fps > 0.
    """
    out_dir = Path(out_dir)
    faps = realised_faps(clone, head=True)
    stream = stream_from_params(clone, P, rotation, fps, faps, name)
    fap = write_fap(stream, out_dir / f"{name}.fap")
    enc = encode(stream, quant, max(1, int(round(fps))))
    fba = out_dir / f"{name}.fba"
    atomic_write(fba, lambda f: f.write(enc.data))
    return FapFiles(stream, enc, fap, fba, faps)


# ------------------------------------------------------------------ jobs
def find_jobs(inputs, out, root=None) -> list[Job]:
    """The jobs of `inputs` (video files and recording folders) with their output folders in `out`.

    Output folder: OUT/STEM (a video's name without its suffix, a recording folder's name), or with
    `root`, OUT/REL: the input's path relative to `root` without its suffix (GRID's s1/bbaf2n.mpg
    and s2/bbaf2n.mpg → OUT/s1/bbaf2n, OUT/s2/bbaf2n). Either way an input always gets the same
    folder, whichever other inputs come with it (a rerun on more files skips the ones done).
    Duplicates (the same file twice) are dropped.

    Raises:
        ConvertError (one line): no input, an input that does not exist, a folder that is not a
        recording, an input outside `root`, two inputs that would write the same folder.
    """
    inputs = [str(s) for s in inputs]
    if not inputs:
        raise ConvertError("no videos to convert")
    out = Path(os.path.abspath(out))
    base = None if root is None else Path(os.path.abspath(root))
    if base is not None and not base.is_dir():
        raise ConvertParameterError("root", f"{root} is not a folder")
    jobs, seen, outputs = [], set(), {}
    for spec in inputs:
        p = Path(spec)
        if p.is_dir():
            calib = next((p / n for n in CALIBRATION_NAMES if (p / n).is_file()), None)
            videos = _view_videos(p)
            if calib is None or not videos:
                raise ConvertError(f"{spec}: a folder must be a recording ({CALIBRATION_NAMES[0]} and "
                                   f"view0.mp4, view1.mp4, …)")
        elif p.is_file():
            calib, videos = None, (p,)
        else:
            raise ConvertError(f"video not found: {spec}")
        if p.resolve() in seen:
            continue
        seen.add(p.resolve())
        a = Path(os.path.abspath(p))
        if base is None:
            rel = Path(a.name)
        else:
            try:
                rel = a.relative_to(base)
            except ValueError:
                raise ConvertParameterError("root", f"{root} does not hold the input {spec}") from None
        rel = rel if calib is not None else rel.with_suffix("")
        if not rel.parts or rel.parts[0] == STAGING:
            raise ConvertError(f"{spec}: no output folder name for it in {out}")
        dest = out / rel
        if dest in outputs:
            if base is None:
                raise ConvertParameterError("root", f"is needed: {outputs[dest]} and {spec} would both write {dest} "
                                             f"(give a folder above them to mirror their folders)")
            raise ConvertError(f"{outputs[dest]} and {spec} would both write {dest}")
        outputs[dest] = spec
        jobs.append(Job(file=spec, videos=tuple(os.path.abspath(v) for v in videos),
                        calibration=None if calib is None else os.path.abspath(calib), output=str(dest),
                        name=rel.name, staging=str(out / STAGING)))
    _refuse_overlaps(jobs, out)
    return jobs


def _inside(path: Path, folder: Path) -> bool:
    """Whether `path` is `folder` or below it (both absolute)."""
    return path == folder or folder in path.parents


def _refuse_overlaps(jobs: list[Job], out: Path) -> None:
    """No conversion may delete, rename or overwrite an input (issue 19 R3): refuse, before any
    work, an output folder OUT/NAME that is an input or holds one (it is replaced when published,
    `force` or a stale result), an input inside the staging folder OUT/.partial (removed at the end
    of a batch), and an input that is one of the manifest files."""
    def forms(p) -> set[Path]:
        return {Path(os.path.abspath(p)), Path(os.path.realpath(p))}

    inputs = [(j.file, forms(j.file)) for j in jobs]
    out_forms = forms(out)
    guarded = [(Path(j.output), "its output folder") for j in jobs]
    guarded += [(o / STAGING, "the staging folder") for o in out_forms]
    for spec, paths in inputs:
        for target, what in guarded:
            for t in forms(target):
                if any(_inside(p, t) for p in paths):
                    raise ConvertError(f"{spec} is inside {what} {t}, which convert replaces or removes: "
                                       f"choose another output folder")
        for o in out_forms:
            if any(p in (o / MANIFEST_CSV, o / MANIFEST_JSON) for p in paths):
                raise ConvertError(f"{spec} would be overwritten by the manifest: choose another output folder")


def _view_videos(folder: Path) -> tuple[Path, ...]:
    """view0.*, view1.*, … of a recording folder, in order (stops at the first missing index)."""
    found = {}
    for f in folder.iterdir():
        m = re.fullmatch(r"view(\d+)", f.stem)
        if m and f.suffix.lower() in VIDEO_SUFFIXES and f.is_file():
            found.setdefault(int(m[1]), f)
    n = 0
    while n in found:
        n += 1
    return tuple(found[i] for i in range(n))


def needs_landmarker(jobs, from_video: bool) -> bool:
    """Whether a batch runs MediaPipe: clones built from video, or uncalibrated videos (tracked
    with landmarks)."""
    return from_video or any(j.calibration is None for j in jobs)


def read_result(folder) -> ConvertResult | None:
    """The result.json of a published output folder, or None when there is none readable (or its
    status is not ok)."""
    p = Path(folder) / RESULT_FILE
    try:
        d = json.loads(p.read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    if not isinstance(d, dict) or d.get("format") != RESULT_FORMAT or d.get("status") != "ok":
        return None
    try:
        return ConvertResult.from_dict(d)
    except TypeError:
        return None


# ------------------------------------------------------------------ one job
def convert_one(job: Job, options: ConvertOptions | None = None, clone=None, on_progress=None) -> ConvertResult:
    """Convert one job into its output folder (see the module docstring); never raises for a
    failing input: the result says `failed` with the error's first line.

    Args:
        clone: the Clone to track with; None builds the speaker's own from the job's first video
            (saved as clone.npz).
        on_progress: optional callable(stage, done, total) ("landmarks", "fit", "track").
    Returns:
        ConvertResult: ok (published now, or by a concurrent attempt), skipped (published before,
        `force` off), or failed.
    """
    opt = options or ConvertOptions()
    final = Path(job.output)
    if not opt.force:
        done = read_result(final)
        if done is not None:
            return dataclasses.replace(done, file=job.file, status="skipped")
    t0, c0 = time.perf_counter(), time.process_time()
    worker = f"{socket.gethostname()}:{os.getpid()}"
    stage = None
    try:
        Path(job.staging).mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=f"{job.name}-{os.getpid()}-", dir=job.staging))
        os.chmod(stage, 0o777 & ~_umask())      # mkdtemp makes 0700: the published folder honours the umask
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            res = _convert_into(job, opt, clone, stage, on_progress)
        res.warnings += [str(w.message).splitlines()[0] for w in caught if str(w.message)]
        res.worker, res.seconds, res.cpu_seconds = worker, time.perf_counter() - t0, time.process_time() - c0
        write_json({"format": RESULT_FORMAT, **res.to_dict()}, stage / RESULT_FILE)
        if not _publish(stage, final, opt.force):
            stage = None
            return dataclasses.replace(read_result(final) or res, file=job.file, status="ok")
        stage = None
        return res
    except Exception as e:  # noqa: BLE001 - a failing input is recorded, never raised
        return ConvertResult(file=job.file, status="failed", worker=worker,
                             seconds=time.perf_counter() - t0, cpu_seconds=time.process_time() - c0,
                             error=error_line(e))
    finally:
        if stage is not None:
            shutil.rmtree(stage, ignore_errors=True)


def error_line(e: BaseException) -> str:
    """One line for a failure: a FapcloneError's message, else `Type: first line`."""
    msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
    if isinstance(e, FapcloneError):
        return msg or type(e).__name__
    return f"{type(e).__name__}: {msg}" if msg else type(e).__name__


def _convert_into(job: Job, opt: ConvertOptions, clone, stage: Path, on_progress) -> ConvertResult:
    """Steps 1–4 into `stage`; returns the result (ok) without timings."""
    report = on_progress or (lambda stage_name, done, total: None)
    calibration = _calibration(job, opt)
    built = []
    if clone is None:
        clone, built = _clone_from_video(job, opt, stage, report)
    run = track_videos(clone, calibration, list(job.videos), TrackOptions(landmarker=opt.landmarker),
                       on_frame=lambda d, t: report("track", d, t))
    track = run.track
    save_track(stage / TRACK_FILE, track)
    fps = track.fps
    files = write_fap_files(clone, track.P, track.rotation, fps, stage, job.name, opt.quant)
    status, residual = track.status, track.residual
    return ConvertResult(
        file=job.file, status="ok", output=job.output, frames=int(len(status)), fps=fps,
        residual=float(np.median(residual[np.isfinite(residual)])) if np.isfinite(residual).any() else math.nan,
        bits_per_s=1000.0 * files.encoded.kbps(fps), tracking_fps=run.stats.tracking_fps,
        lost_frames=track.count(Status.LOST), flagged_frames=track.count(Status.FLAGGED),
        clone=clone.name, warnings=[*built, *run.warnings])


def _calibration(job: Job, opt: ConvertOptions):
    if job.calibration is None:
        return video_calibration(job.videos[0], opt.fov_deg)
    cal = read_calibration(job.calibration)
    if cal.n_sources != len(job.videos):
        raise ConvertError(f"{job.file}: its calibration has {cal.n_sources} video source(s), the folder "
                           f"{len(job.videos)} view video(s)")
    return cal


def _clone_from_video(job: Job, opt: ConvertOptions, stage: Path, report) -> tuple:
    """The speaker's own clone from the job's first video, saved in `stage`, and the build's
    warnings (a clip without a closure: the closed posture extrapolated)."""
    clone, rep = clone_from_video([job.videos[0]], name=job.name,
                                  options=FromVideoOptions(fov_deg=opt.fov_deg, texture_size=opt.texture_size),
                                  landmarker=opt.landmarker, on_progress=report)
    save(clone, stage / CLONE_FILE)
    return clone, list(rep.get("warnings", []))


def _publish(stage: Path, final: Path, force: bool) -> bool:
    """Rename the finished staging folder onto `final`. An existing `final` is kept (False: another
    attempt published first) unless it has no readable result or `force` is on: then it is moved
    aside (into the staging folder), replaced, and removed."""
    final.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.rename(stage, final)
        return True
    except OSError:
        if not final.exists():
            raise
    if not force and read_result(final) is not None:
        return False
    old = Path(tempfile.mkdtemp(prefix=f"{final.name}-old-", dir=stage.parent))
    os.rename(final, old / final.name)
    try:
        os.rename(stage, final)
    except OSError:
        if not final.exists():
            os.rename(old / final.name, final)      # keep the previous conversion
        raise
    shutil.rmtree(old, ignore_errors=True)
    return True


# ------------------------------------------------------------------ cluster
def default_workers() -> int:
    """One worker per core this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def worker_environment(landmarker=None) -> dict[str, str]:
    """Environment of local worker processes: the clone cache, the landmarker, headless OpenGL and
    one thread per numerical library (a worker is one task at a time)."""
    env = {"FAPCLONE_CACHE": str(cache_dir()), "PYOPENGL_PLATFORM": os.environ.get("PYOPENGL_PLATFORM", "egl"),
           "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    lm = landmarker or os.environ.get("FAPCLONE_LANDMARKER")
    if lm:
        env["FAPCLONE_LANDMARKER"] = str(lm)
    return env


def max_local_workers() -> tuple[int, str]:
    """The most local workers this machine takes, and why: WORKERS_PER_CORE per core this process
    may run on, and one per WORKER_MEMORY_MIB of available memory (at least 1)."""
    cores = default_workers()
    try:
        import psutil  # optional: it comes with dask.distributed, not declared
        avail = psutil.virtual_memory().available
    except (ImportError, OSError):  # pragma: no cover - psutil comes with distributed
        avail = None
    n = WORKERS_PER_CORE * cores
    why = f"{cores} core{'s' if cores > 1 else ''}"
    if avail is not None:
        n = min(n, max(1, int(avail // (WORKER_MEMORY_MIB << 20))))
        why += f", {avail / 2 ** 30:.1f} GiB available, about {WORKER_MEMORY_MIB} MiB per worker"
    return max(1, n), why


def check_scheduler_address(address: str) -> str:
    """`address` when it is a well-formed scheduler address (tcp:// or tls://HOST:PORT, PORT in
    1..65535; no scheme means tcp), else ParameterError."""
    m = re.fullmatch(r"(?:(tcp|tls)://)?(\[[0-9a-fA-F:]+\]|[A-Za-z0-9_.-]+):(\d{1,5})", address.strip())
    if m is None or not 1 <= int(m[3]) <= 65535:
        raise ConvertParameterError("scheduler", f"{address!r} is not a scheduler address (tcp://HOST:PORT, PORT in "
                                          f"1..65535)")
    return address.strip()


def _die_with_driver(driver_pid: int) -> None:
    """In a local worker process: die when the driver dies (Linux PR_SET_PDEATHSIG: a driver killed
    by SIGKILL or the out-of-memory killer leaves no worker behind), and ignore SIGINT (Ctrl-C goes
    to the whole process group: the driver stops its workers itself, without their tracebacks)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL, 0, 0, 0)          # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        pass
    if os.getppid() != driver_pid:                      # the driver died before prctl
        os._exit(1)
    with contextlib.suppress(ValueError, OSError):      # not the main thread
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def dask_setup(worker) -> None:
    """Worker preload of the local cluster (`open_client`): `_die_with_driver`."""
    pid = os.environ.get("FAPCLONE_DRIVER_PID")
    if pid and pid.isdigit():
        _die_with_driver(int(pid))


def _quiet_distributed() -> None:
    """Silence distributed's loggers for good (an interrupted batch's shutdown: its nanny errors
    and CancelledError tracebacks say nothing to the user)."""
    for name in ("distributed", "tornado", "asyncio"):
        logging.getLogger(name).setLevel(logging.CRITICAL + 1)


def _close_cluster(cluster) -> None:
    # a worker that tracked takes seconds to exit on a loaded machine (interpreter teardown):
    # the nanny then kills it after 4 s, with a warning that says nothing to the user
    nanny = logging.getLogger("distributed.nanny")
    level = nanny.level
    nanny.setLevel(logging.ERROR)
    try:
        cluster.close()
    finally:
        nanny.setLevel(level)


@contextlib.contextmanager
def open_client(workers: int | None = None, scheduler: str | None = None, timeout: float = 10.0,
                landmarker=None, dashboard_address: str = ":8787", tasks: int | None = None):
    """A dask.distributed Client, closed on exit (and its LocalCluster with it).

    Args:
        workers: size of the LocalCluster (default `default_workers()`), capped at `tasks`:
            single-threaded worker processes with `worker_environment`, each dying with this
            process (`dask_setup`). More than `max_local_workers()` is refused.
        scheduler: address of an existing scheduler (tcp://HOST:8786) instead of a LocalCluster;
            its workers need fapclone installed and the inputs and `out` at the same paths.
        timeout: seconds to wait for the scheduler (SCHEDULER_TIMEOUT_S).
        dashboard_address: of the LocalCluster's dashboard (":0" picks a free port).
        tasks: the number of jobs to run (None: unknown).
    Raises:
        ParameterError: workers outside WORKERS or above the machine's bound, workers with a
        scheduler, a malformed address; ConvertError: an unreachable scheduler.
    """
    from dask.distributed import Client, LocalCluster  # dask.distributed: slow to import, only for a batch

    if scheduler is not None:
        if workers is not None:
            raise ConvertParameterError("workers", "sizes the local cluster: it cannot be used with a scheduler")
        address = check_scheduler_address(scheduler)
        SCHEDULER_TIMEOUT_S.check("timeout", timeout)
        try:
            client = Client(address, timeout=timeout)
        except (OSError, ValueError, TypeError, asyncio.TimeoutError) as e:
            raise ConvertError(f"cannot connect to the scheduler {scheduler!r}: {error_line(e)}") from None
        try:
            yield client
        finally:
            client.close()
        return
    n = default_workers() if workers is None else WORKERS.check("workers", workers)
    most, why = max_local_workers()
    if n > most:
        raise ConvertParameterError("workers", f"{n} is more than this machine takes: at most {most} ({why})")
    if tasks is not None:
        n = max(1, min(n, int(tasks)))
    env = {**worker_environment(landmarker), "FAPCLONE_DRIVER_PID": str(os.getpid())}
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=dashboard_address,
                           env=env, preload=[__name__])
    try:
        client = Client(cluster)
        try:
            yield client
        finally:
            client.close()
    finally:
        _close_cluster(cluster)


# ------------------------------------------------------------------ batch
def convert_batch(client, jobs: list[Job], out, options: ConvertOptions | None = None, clone=None,
                  on_file=None) -> BatchReport:
    """Convert `jobs` on `client`'s workers; write the manifest into `out`.

    Interrupted (a signal, an error of the driver), the batch first cancels its tasks and closes
    the client and its local cluster (so no worker publishes afterwards), then writes the manifest
    from what is on disk (a job whose folder was published is `ok`, the others `pending`), removes
    the staging folder and re-raises.

    Args:
        client: a dask.distributed Client (`open_client`); None only when every job was converted
            before (a rerun without `force`: nothing to submit).
        jobs: `find_jobs(inputs, out)`.
        clone: the Clone to track every job with; None: each job's own, built from its video.
        on_file: optional callable(done, total, result) as each job ends (result None for the
            first call, after the jobs converted before were counted).
    Returns:
        BatchReport (the manifest rows are its `results`).
    """
    from dask.distributed import as_completed  # dask.distributed: slow to import, only for a batch

    opt = options or ConvertOptions()
    out = Path(out)
    total = len(jobs)
    results: dict[int, ConvertResult] = {}
    for i, job in enumerate(jobs):
        done = None if opt.force else read_result(job.output)
        if done is not None:
            results[i] = dataclasses.replace(done, file=job.file, status="skipped")
    todo = [i for i in range(total) if i not in results]
    if todo and client is None:
        raise ConvertError(f"{len(todo)} of {total} files to convert and no dask client")
    tell = on_file or (lambda done, total, result: None)
    tell(len(results), total, None)
    workers = len(client.nthreads()) if todo else 0
    t0 = time.perf_counter()
    futures: dict = {}
    try:
        if todo:
            shared = client.scatter(clone, broadcast=True, hash=False) if clone is not None else None
            futures = {client.submit(convert_one, jobs[i], opt, shared, pure=False): i for i in todo}
            for fut in as_completed(futures):
                i = futures.pop(fut)
                try:
                    r = fut.result()
                except (Exception, asyncio.CancelledError) as e:  # noqa: BLE001 - worker lost, task cancelled
                    r = ConvertResult(file=jobs[i].file, status="failed", error=f"task lost: {error_line(e)}")
                if r.status == "skipped":   # published by an earlier attempt of this batch (worker lost)
                    r = dataclasses.replace(r, status="ok")
                results[i] = r
                tell(len(results), total, r)
    except BaseException:
        with uninterrupted():
            _stop(client, list(futures))
            seconds = time.perf_counter() - t0
            for i, job in enumerate(jobs):        # what the stopped workers published
                if i not in results and not opt.force:
                    done = read_result(job.output)
                    if done is not None:
                        results[i] = dataclasses.replace(done, file=job.file, status="ok")
            rows = _rows(jobs, results)
            try:
                write_manifest(out, rows, opt, clone)
            finally:
                remove_staging(jobs)
        raise
    seconds = time.perf_counter() - t0
    rows = _rows(jobs, results)
    try:
        manifest = write_manifest(out, rows, opt, clone)
    finally:
        remove_staging(jobs)
    counts = {s: sum(r.status == s for r in rows) for s in STATUSES}
    converted = [r for r in rows if r.status == "ok"]
    return BatchReport(rows, counts, seconds, 60.0 * len(converted) / seconds if converted and seconds > 0 else 0.0,
                       float(np.mean([r.cpu_seconds for r in converted])) if converted else 0.0, workers,
                       os.getloadavg(), tuple(str(p) for p in manifest))


def _rows(jobs: list[Job], results: dict[int, ConvertResult]) -> list[ConvertResult]:
    """The manifest rows in input order: `output` names the folder only when it exists (ok or
    skipped), pending for the jobs without a result."""
    rows = []
    for i, j in enumerate(jobs):
        r = results.get(i) or ConvertResult(file=j.file, status="pending")
        out = j.output if r.status in ("ok", "skipped") else ""
        rows.append(r if r.output == out else dataclasses.replace(r, output=out))
    return rows


def _stop(client, futures) -> None:
    """Cancel the batch's tasks and close the client and its local cluster (silently: this is an
    interruption). A remote scheduler's workers cannot be stopped in a running task: the attempt
    finishes, and a rerun skips its input."""
    if client is None:
        return
    _quiet_distributed()
    with contextlib.suppress(Exception):
        if futures:
            client.cancel(futures, force=True)
    cluster = getattr(client, "cluster", None)
    with contextlib.suppress(Exception):
        client.close()
    if cluster is not None:
        with contextlib.suppress(Exception):
            cluster.close()


def write_manifest(out, rows: list[ConvertResult], options: ConvertOptions, clone=None) -> tuple[Path, Path]:
    """manifest.csv (MANIFEST_COLUMNS, one row per input) and manifest.json (the rows with their
    warnings, the options, the counts) in `out`, published together (one `Outputs` transaction:
    both or neither)."""
    out = Path(out)
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(MANIFEST_COLUMNS)
    for r in rows:
        d = r.to_dict()
        w.writerow(["" if d[k] is None else (f"{d[k]:.6g}" if isinstance(d[k], float) else d[k])
                    for k in MANIFEST_COLUMNS])
    data = buf.getvalue().encode()
    doc = {"format": MANIFEST_FORMAT, "version": MANIFEST_VERSION,
           "clone": FROM_VIDEO if clone is None else clone.name, "options": dataclasses.asdict(options),
           "counts": {s: sum(r.status == s for r in rows) for s in STATUSES},
           "files": [r.to_dict() for r in rows]}
    with Outputs():
        atomic_write(out / MANIFEST_CSV, lambda f: f.write(data))
        write_json(doc, out / MANIFEST_JSON)
    return out / MANIFEST_CSV, out / MANIFEST_JSON


def read_manifest(out) -> list[ConvertResult]:
    """The rows of OUT/manifest.json (ConvertError when it is missing or not a manifest)."""
    p = Path(out) / MANIFEST_JSON
    try:
        doc = json.loads(p.read_text())
    except (OSError, ValueError, UnicodeDecodeError) as e:
        raise ConvertError(f"{p}: not a readable manifest ({error_line(e)})") from None
    if not isinstance(doc, dict) or doc.get("format") != MANIFEST_FORMAT or not isinstance(doc.get("files"), list):
        raise ConvertError(f"{p}: not a fapclone convert manifest")
    return [ConvertResult.from_dict(d) for d in doc["files"]]


def remove_staging(jobs) -> int:
    """Remove the staging folders of the jobs' batch (left by killed or interrupted attempts);
    returns how many entries they held. Call only when no attempt is running."""
    n = 0
    for staging in sorted({Path(j.staging) for j in jobs}):
        if staging.is_dir():
            n += sum(1 for _ in staging.iterdir())
            shutil.rmtree(staging, ignore_errors=True)
    return n
