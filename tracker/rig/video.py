"""Multi-view video I/O: N synchronised sources read in lock-step, and an atomic video writer.

A *source* is a video file, an image-sequence glob (`'cam0/*.png'`) or a folder of images. A
*view* is what the tracker sees: a source's whole frame, or, with a calibration, a region of
interest cut out of it and mirrored left-right for a mirror view (`Camera.roi`, `Camera.flip`), so
one camera filming a face and its mirror image gives two views.

Sources are read frame by frame (memory does not grow with length). At open they are checked for
equal fps and equal frame count (VideoError otherwise). Dropped frames are detected from the
timestamps of a video (a gap of more than 1.5 frame periods) or from the numbers in the file names
of an image sequence (img_0007.png followed by img_0009.png): each drop is warned about, recorded in
`MultiView.dropped`, and by default filled by repeating the source's previous frame so that the
views stay aligned in time (`drops="error"` raises instead, `drops="keep"` only warns).

Sound: `VideoWriter(..., audio=Audio(...))` carries a source's audio into the video it writes, in
sync with the frames (`source_audio` says which stretch of a source goes with which frames; the
muxing is PyAV's, `mux_audio`).
"""
from __future__ import annotations

import errno
import glob
import os
import re
import tempfile
import warnings
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np

from render.camera import Camera
from render.errors import FapcloneError, NativeMessages, short_path
from render.files import Outputs, current, output_error, uninterrupted

from tracker.rig.calibration import (DEFAULT_FOV_DEG, Calibration, CalibrationError, default_sources,
                                     read_calibration, single_view_calibration)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp")
DEFAULT_FPS = 25.0
FPS_TOLERANCE = 0.005   # relative
#: Frame rates a video may be written at (OpenCV's writers misbehave outside).
MAX_FPS = 1000.0
#: Largest frame edge written (pixels).
MAX_FRAME_EDGE = 16384


class VideoError(FapcloneError):
    """Unreadable, mismatched or malformed video input or output."""


@dataclass(frozen=True)
class Drop:
    """A gap in one source: `missing` frames lost before output frame `frame`."""

    source: int
    name: str
    frame: int
    missing: int


# ------------------------------------------------------------------ sources
def natural_key(s: str):
    """Sort key putting img2 before img10."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", s)]


def expand_source(spec: str) -> list[str] | None:
    """The sorted image files of a glob or folder, or None when `spec` is a single (video) file."""
    p = Path(spec)
    if p.is_dir():
        files = [str(f) for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES]
    elif any(ch in spec for ch in "*?["):
        files = glob.glob(spec)
    else:
        return None
    if not files:
        raise VideoError(f"no images match {spec}")
    return sorted(files, key=natural_key)


def read_image(path: str, quiet: NativeMessages | None = None) -> tuple[np.ndarray | None, str]:
    """(H, W, 3) uint8 BGR image of a file (None when unreadable) and what the decoder complained
    about ("" when nothing: libjpeg's "Premature end of JPEG file" means a truncated file decoded
    with a grey end). The decoder's own message is captured, never printed."""
    quiet = quiet or NativeMessages()
    with quiet:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    return img, quiet.first_line


def _frame_number(path: str) -> int | None:
    m = re.findall(r"\d+", Path(path).stem)
    return int(m[-1]) if m else None


def find_drops(stamps: np.ndarray, period: float | None = None) -> list[tuple[int, int]]:
    """Gaps in a frame time line.

    Args:
        stamps: (N,) increasing frame times (any unit, e.g. ms or frame numbers).
        period: the frame period in the same unit; default the median step.
    Returns:
        [(i, missing)]: `missing` frames are lost between frame i-1 and frame i (steps > 1.5 periods).
    """
    stamps = np.asarray(stamps, dtype=np.float64)
    if stamps.size < 2:
        return []
    steps = np.diff(stamps)
    period = float(np.median(steps)) if period is None else float(period)
    if period <= 0:
        return []
    return [(i + 1, int(round(s / period)) - 1) for i, s in enumerate(steps) if s > 1.5 * period]


class _Video:
    """One video file read with cv2.VideoCapture; `read()` → (frame, timestamp ms) or None."""

    def __init__(self, path: str):
        if not Path(path).is_file():
            raise VideoError(f"video not found: {short_path(path)}")
        self.name = path
        self.quiet = NativeMessages()       # FFmpeg's messages ("moov atom not found") captured
        self.damaged, self.first_damage = 0, ""
        with self.quiet:
            self.cap = cv2.VideoCapture(path)
        if not self.cap.isOpened():
            detail = f" ({self.quiet.first_line})" if self.quiet.first_line else ""
            raise VideoError(f"cannot read video {short_path(path)}{detail}")
        fps = float(self.cap.get(cv2.CAP_PROP_FPS))
        self.fps = fps if np.isfinite(fps) and 0 < fps <= MAX_FPS else None
        self.frame_count = max(0, int(self.cap.get(cv2.CAP_PROP_FRAME_COUNT)))
        with self.quiet:
            ok, first = self.cap.read()
        if not ok or first is None:
            detail = f" ({self.quiet.first_line})" if self.quiet.first_line else ""
            raise VideoError(f"cannot decode a frame of {short_path(path)}{detail}")
        self.size = (first.shape[1], first.shape[0])
        self._pending = (first, self.cap.get(cv2.CAP_PROP_POS_MSEC))

    def read(self):
        if self._pending is not None:
            out, self._pending = self._pending, None
            return out
        with self.quiet:
            ok, frame = self.cap.read()
        if self.quiet.text:
            self.damaged += 1
            self.first_damage = self.first_damage or self.quiet.first_line
        if not ok or frame is None:
            return None
        if (frame.shape[1], frame.shape[0]) != self.size:
            raise VideoError(f"{self.name}: frame size changes mid-stream")
        return frame, self.cap.get(cv2.CAP_PROP_POS_MSEC)

    def close(self):
        self.cap.release()
        self.quiet.close()


class _Images:
    """An image sequence; `read()` → (frame, frame number from the file name) or None."""

    def __init__(self, spec: str, files: list[str], fps: float | None):
        self.name = spec
        self.quiet = NativeMessages()
        self.damaged, self.first_damage = 0, ""
        self.files = files
        self.fps = fps
        self.frame_count = len(files)
        first = self._load(files[0])
        self.size = (first.shape[1], first.shape[0])
        numbers = [_frame_number(f) for f in files]
        if None in numbers or not np.all(np.diff(numbers) > 0):   # not numbered in order: use the order
            numbers = list(range(len(files)))
        self.numbers = numbers
        self.period = float(np.median(np.diff(numbers))) if len(files) > 1 else 1.0
        self._i = 0

    def _load(self, f):
        img, damage = read_image(f, self.quiet)
        if img is None:
            raise VideoError(f"cannot read image {short_path(f)}" + (f" ({damage})" if damage else ""))
        if damage:
            self.damaged += 1
            self.first_damage = self.first_damage or f"{f}: {damage}"
        return img

    def read(self):
        if self._i >= len(self.files):
            return None
        f = self.files[self._i]
        img = self._load(f)
        if (img.shape[1], img.shape[0]) != self.size:
            raise VideoError(f"{f}: size {img.shape[1]}x{img.shape[0]} differs from the sequence's "
                             f"{self.size[0]}x{self.size[1]}")
        self._i += 1
        return img, float(self.numbers[self._i - 1])

    def close(self):
        self.quiet.close()


# ------------------------------------------------------------------ reader
class MultiView:
    """Lock-step reader of N sources; iterate to get, per frame, a list of V BGR uint8 images.

    Attributes:
        fps: the common frame rate.
        frame_count: the common number of frames in the files (drops filled may add frames).
        sizes: (V,) (width, height) of each view.
        cameras: (V,) the calibrated views, or None.
        dropped: the Drops seen so far.
    """

    def __init__(self, specs, calibration=None, fps: float | None = None, drops: str = "fill"):
        if isinstance(specs, (str, os.PathLike)):
            specs = [specs]
        specs = [str(s) for s in specs]
        if not specs:
            raise VideoError("no video sources given")
        if drops not in ("fill", "keep", "error"):
            raise VideoError(f"drops must be fill, keep or error, got {drops!r}")
        self.drops = drops
        self.sources = []
        try:
            for s in specs:
                files = expand_source(s)
                self.sources.append(_Video(s) if files is None else _Images(s, files, fps))
            self._check_rates(fps)
            self.cameras, self._view_source = self._views(_as_calibration(calibration))
        except BaseException:
            self.close()
            raise
        self.dropped: list[Drop] = []
        self.index = 0
        n = len(self.sources)
        self._last, self._clock, self._queue = [None] * n, [None] * n, [[] for _ in range(n)]
        # frame period per source (ms for videos, 1 for numbered images); shrinks to the smallest step seen
        self._period = [1000.0 / self.fps if isinstance(s, _Video) else s.period for s in self.sources]

    # -- checks
    def _check_rates(self, fps):
        rates = [s.fps for s in self.sources if isinstance(s, _Video) and s.fps]
        for s in self.sources:
            if isinstance(s, _Video) and s.fps and rates and abs(s.fps - rates[0]) > FPS_TOLERANCE * rates[0]:
                raise VideoError(f"frame rates differ: {self.sources[0].name} {rates[0]:g} fps, "
                                 f"{s.name} {s.fps:g} fps")
        self.fps = float(rates[0] if rates else fps or DEFAULT_FPS)
        counts = [s.frame_count for s in self.sources]
        if len(set(counts)) > 1:
            detail = ", ".join(f"{s.name}: {s.frame_count}" for s in self.sources)
            raise VideoError(f"sources have different lengths ({detail})")
        self.frame_count = counts[0]

    def _views(self, cal: Calibration | None):
        if cal is None:
            return None, list(range(len(self.sources)))
        if cal.n_sources != len(self.sources):
            raise CalibrationError(f"calibration has views from {cal.n_sources} video(s), "
                                   f"{len(self.sources)} given")
        for cam, si in zip(cal.cameras, cal.sources):
            src = self.sources[si]
            W, H = src.size
            if cam.roi is None:
                if tuple(cam.size) != (W, H):
                    raise CalibrationError(f"view {cam.name!r}: calibrated for {cam.size[0]}x{cam.size[1]} "
                                           f"images, {src.name} is {W}x{H}")
            else:
                x, y, w, h = cam.roi
                if x + w > W or y + h > H:
                    raise CalibrationError(f"view {cam.name!r}: roi {list(cam.roi)} outside the "
                                           f"{W}x{H} frames of {src.name}")
        return cal.cameras, list(cal.sources)

    @property
    def sizes(self) -> list[tuple[int, int]]:
        if self.cameras is None:
            return [s.size for s in self.sources]
        return [tuple(c.size) for c in self.cameras]

    @property
    def n_views(self) -> int:
        return len(self._view_source)

    # -- reading
    def _next_source_frame(self, i: int):
        """The next frame of source i on the common time line (repeats of the last frame after a drop)."""
        if self._queue[i]:
            return self._queue[i].pop(0)
        src = self.sources[i]
        got = src.read()
        if got is None:
            return None
        frame, stamp = got
        out = [frame]
        if self._clock[i] is not None:
            step = stamp - self._clock[i]
            for _, missing in find_drops([self._clock[i], stamp], self._period[i]):
                self._report(i, missing)
                if self.drops == "fill":
                    out = [self._last[i]] * missing + [frame]
            if 0 < step < self._period[i]:
                self._period[i] = step
        self._clock[i], self._last[i] = stamp, frame
        self._queue[i] = out[1:]
        return out[0]

    def _report(self, i: int, missing: int):
        src = self.sources[i]
        drop = Drop(i, src.name, self.index, missing)
        self.dropped.append(drop)
        msg = f"{src.name}: {missing} dropped frame(s) before frame {self.index}"
        if self.drops == "error":
            raise VideoError(msg)
        warnings.warn(msg + (" (filled by repeating the previous frame)" if self.drops == "fill" else ""),
                      stacklevel=4)

    def read(self) -> list[np.ndarray] | None:
        """The next frame of every view, (H, W, 3) uint8 BGR each, or None at the end."""
        frames = [self._next_source_frame(i) for i in range(len(self.sources))]
        if any(f is None for f in frames):
            if any(f is not None for f in frames):
                ended = [s.name for s, f in zip(self.sources, frames) if f is None]
                warnings.warn(f"{', '.join(ended)} ended at frame {self.index} before the other "
                              f"source(s); stopping there", stacklevel=2)
            self._warn_damage()
            return None
        self.index += 1
        return [self._cut(frames[si], cam) for si, cam in
                zip(self._view_source, self.cameras or [None] * len(self._view_source))]

    def _warn_damage(self) -> None:
        """One warning per source whose decoder complained (counted, decoded frames used)."""
        for s in self.sources:
            if s.damaged and not getattr(s, "_warned", False):
                s._warned = True
                warnings.warn(f"{s.name}: {s.damaged} damaged frame(s) decoded anyway "
                              f"(first: {s.first_damage})", stacklevel=3)

    @staticmethod
    def _cut(frame: np.ndarray, cam: Camera | None) -> np.ndarray:
        if cam is None:
            return frame
        if cam.roi is not None:
            x, y, w, h = cam.roi
            frame = frame[y:y + h, x:x + w]
        if cam.flip:
            frame = frame[:, ::-1]
        return np.ascontiguousarray(frame)

    def __iter__(self):
        while True:
            views = self.read()
            if views is None:
                return
            yield views

    def close(self):
        for s in self.sources:
            s.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def _as_calibration(calibration) -> Calibration | None:
    if calibration is None or isinstance(calibration, Calibration):
        return calibration
    if isinstance(calibration, (str, os.PathLike)):
        return read_calibration(calibration)
    cams = list(calibration)
    return Calibration(cams, default_sources(cams), {})


def open_views(paths_or_globs, calibration=None, fps: float | None = None, drops: str = "fill") -> MultiView:
    """Open N synchronised sources for lock-step reading.

    Args:
        paths_or_globs: video files, image globs or image folders, one per source (video).
        calibration: a calibration file path, a Calibration or a list of Cameras; views are then
            cut out by roi and flipped as the cameras say (V views from N sources).
        fps: frame rate of image sequences (default: the videos', else 25).
        drops: what to do with dropped frames: "fill" (repeat the previous frame), "keep", "error".
    Returns:
        A MultiView: iterate it for lists of V (H, W, 3) uint8 BGR images.
    Raises:
        VideoError / CalibrationError: unreadable sources, different fps or lengths, bad roi.
    """
    return MultiView(paths_or_globs, calibration, fps=fps, drops=drops)


def rgb_frames(source, wanted=None):
    """(index, (H, W, 3) uint8 RGB frame) of one source (a video file, an image glob or folder),
    in order; only the indices in `wanted` when given (reading stops after the last of them).
    VideoError when a wanted frame is missing."""
    last = None if wanted is None else max(wanted)
    seen = set()
    with open_views([str(source)]) as mv:
        for n, (bgr,) in enumerate(mv):
            if last is not None and n > last:
                break
            if wanted is None or n in wanted:
                seen.add(n)
                yield n, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    if wanted is not None and set(wanted) - seen:
        raise VideoError(f"{source}: cannot read frame(s) {sorted(set(wanted) - seen)[:5]}")


# ------------------------------------------------------------------ audio
#: AAC bit rate of the sound carried into written videos (bits/s).
AUDIO_BITRATE = 128_000
#: Suffixes whose videos can carry sound (AAC).
AUDIO_SUFFIXES = (".mp4", ".m4v", ".mov", ".mkv")


@dataclass(frozen=True)
class Audio:
    """The sound carried into a written video (`VideoWriter(..., audio=)`).

    Attributes:
        path: a file with an audio stream (a video or a sound file FFmpeg reads).
        start: seconds on the source's clock (its presentation time stamps) heard with the written
            video's first frame. The sound covers exactly the frames written (count / fps seconds):
            what the source lacks before its first or after its last sample is silence.
    """

    path: str
    start: float = 0.0


def _av():
    import av  # PyAV: slow to import, only to read/write media
    return av


def _av_reason(e: BaseException) -> str:
    return (str(e).splitlines() or [type(e).__name__])[0][:200]


def _open_media(path):
    """A PyAV input container; VideoError when FFmpeg cannot read the file."""
    av = _av()
    if not Path(path).is_file():
        raise VideoError(f"audio source not found: {short_path(path)}")
    try:
        return av.open(str(path))
    except (av.FFmpegError, OSError, ValueError) as e:
        raise VideoError(f"cannot read {short_path(path)} ({_av_reason(e)})") from None


def _stream_start(stream) -> float:
    """A stream's first presentation time, seconds (0 when the file does not say)."""
    if stream.start_time is None or stream.time_base is None:
        return 0.0
    return float(stream.start_time * stream.time_base)


def source_audio(path, first_frame: int = 0, offset: float = 0.0, fps: float | None = None,
                 warn: bool = False) -> Audio | None:
    """The Audio that goes with a video made from the frames of `path` from `first_frame` on, or
    None when `path` has no audio stream (a synthetic recording, an image sequence).

    Clock: frame n of a video is shown at its video stream's start time + n / fps (`fps`: the frame
    rate the frames were read at, default the stream's); a sound file (no video stream) starts at
    its audio stream's start. `offset` (seconds) delays the sound: positive heard later, negative
    earlier (`fapclone play --audio-offset`).

    Raises VideoError when FFmpeg cannot read `path` (a folder or glob of images: None); with
    `warn`, warns instead and returns None (the video is then written silent, and says so).
    """
    if expand_source_quiet(path) is not None:
        return None
    try:
        media = _open_media(path)
    except VideoError as e:
        if not warn:
            raise
        warnings.warn(f"{e}: the video is written without its sound", stacklevel=2)
        return None
    with media as c:
        if not c.streams.audio:
            return None
        if c.streams.video:
            v = c.streams.video[0]
            rate = fps or float(v.average_rate or v.guessed_rate or DEFAULT_FPS)
            t0 = _stream_start(v) + first_frame / rate
        else:
            t0 = _stream_start(c.streams.audio[0])
    return Audio(str(path), t0 - float(offset))


def expand_source_quiet(spec) -> list[str] | None:
    """`expand_source` that answers None for anything but an image folder or glob with images."""
    try:
        return expand_source(str(spec))
    except VideoError:
        return None


def _planar(frame) -> np.ndarray:
    """(C, n) float32 samples in [-1, 1] of a decoded PyAV AudioFrame, whatever its sample format."""
    a = frame.to_ndarray()
    C = len(frame.layout.channels)
    if not frame.format.is_planar:
        a = a.reshape(-1, C).T
    if a.dtype == np.uint8:
        return (a.astype(np.float32) - 128.0) / 128.0
    if np.issubdtype(a.dtype, np.integer):
        return (a.astype(np.float64) / float(-np.iinfo(a.dtype).min)).astype(np.float32)
    return a.astype(np.float32)


def decode_audio(path, start: float = 0.0, seconds: float | None = None) -> tuple[np.ndarray, int]:
    """The first audio stream of `path`, from `start` seconds on its clock.

    Each decoded frame is placed by its time stamp (gaps are silence). More than two channels keep
    the first two.

    Args:
        start: seconds on the source's clock of the first sample returned (before the source's
            first sample: silence).
        seconds: length returned (exactly round(seconds · rate) samples, silence past the end);
            None: to the source's last sample.
    Returns:
        samples (C, N) float32 in [-1, 1] (C = 1 or 2) and the sample rate (Hz).
    Raises:
        VideoError: unreadable file or no audio stream.
    """
    av = _av()
    with _open_media(path) as c:
        if not c.streams.audio:
            raise VideoError(f"{short_path(path)} has no audio stream")
        st = c.streams.audio[0]
        rate = int(st.codec_context.sample_rate or st.rate or 0)
        if rate <= 0:
            raise VideoError(f"{short_path(path)}: the audio stream has no sample rate")
        C = min(2, max(1, st.codec_context.channels or 1))
        pieces, end = [], 0
        try:
            for fr in c.decode(st):
                a = _planar(fr)
                if a.shape[0] < C:
                    a = np.repeat(a[:1], C, 0)
                a = a[:C]
                t = fr.time if fr.time is not None else end / rate + start
                at = int(round((t - start) * rate))
                pieces.append((at, a))
                end = at + a.shape[1]
        except (av.FFmpegError, OSError, ValueError) as e:
            if not pieces:
                raise VideoError(f"cannot decode the audio of {short_path(path)} ({_av_reason(e)})") from None
            warnings.warn(f"{short_path(path)}: audio decoding stopped early ({_av_reason(e)})", stacklevel=2)
    N = int(round(seconds * rate)) if seconds is not None else max([at + a.shape[1] for at, a in pieces] + [0])
    out = np.zeros((C, max(N, 0)), np.float32)
    for at, a in pieces:
        lo, hi = max(at, 0), min(at + a.shape[1], N)
        if hi > lo:
            out[:, lo:hi] = a[:, lo - at:hi - at]
    return out, rate


def mux_audio(video, audio: Audio, output, frames: int, fps: float) -> None:
    """Write `output`: the video stream of `video` (copied, not re-encoded) and the sound of `audio`
    re-encoded to AAC (AUDIO_BITRATE), covering the `frames` frames at `fps` (frames / fps
    seconds), interleaved by time. `output`'s format follows its suffix.

    Raises VideoError (unreadable audio source) or the OSError / av.FFmpegError of the writing.
    """
    av = _av()
    samples, rate = decode_audio(audio.path, audio.start, frames / fps)
    layout = "mono" if samples.shape[0] == 1 else "stereo"
    with av.open(str(video)) as src, av.open(str(output), "w") as dst:
        vin = src.streams.video[0]
        vout = dst.add_stream_from_template(vin)
        aout = dst.add_stream("aac", rate=rate, layout=layout)
        aout.bit_rate = AUDIO_BITRATE
        step = 1024
        done = 0

        def audio_until(t: float | None):
            nonlocal done
            last = samples.shape[1] if t is None else min(samples.shape[1], int(t * rate))
            while done < last:
                chunk = np.ascontiguousarray(samples[:, done:done + step])
                fr = av.AudioFrame.from_ndarray(chunk, format="fltp", layout=layout)
                fr.sample_rate, fr.pts, fr.time_base = rate, done, Fraction(1, rate)
                for p in aout.encode(fr):
                    dst.mux(p)
                done += chunk.shape[1]
            if t is None:
                for p in aout.encode(None):
                    dst.mux(p)

        for pkt in src.demux(vin):
            if pkt.dts is None:          # the demuxer's flush packet
                continue
            audio_until(float(pkt.dts * pkt.time_base) + 0.5)
            pkt.stream = vout
            dst.mux(pkt)
        audio_until(None)


# ------------------------------------------------------------------ writer
FOURCC = {".mp4": "mp4v", ".m4v": "mp4v", ".mov": "mp4v", ".avi": "MJPG", ".mkv": "MJPG"}


def _disk_full(path) -> bool:
    try:
        st = os.statvfs(os.path.dirname(os.path.abspath(path)))
    except OSError:
        return False
    return st.f_bavail * st.f_frsize < 64 * 1024


class VideoWriter:
    """Atomic video writer: frames go to a temporary file beside `path`, published on a clean close.

    Use as a context manager; an exception inside the block discards the partial file. Inside an
    open `render.files.Outputs` block the video joins it (published with the other files).
    `close()` checks what OpenCV wrote — OpenCV's writers fail silently, e.g. on a full disk —
    by reopening the file: a video that does not hold every frame written is refused
    (VideoError), never published.

    With `audio`, close() then muxes that sound, trimmed to the frames written, into the file
    (`mux_audio`: the video stream copied, the sound re-encoded to AAC) before the check and the
    publication; a failure there (a full disk included) publishes nothing.

    Args:
        path: output video (.mp4/.mov: 'mp4v'; .avi/.mkv: 'MJPG').
        fps: frame rate, in (0, MAX_FPS].
        size: (width, height) of every frame, each in 1..MAX_FRAME_EDGE.
        audio: the sound heard with the first frame on (`Audio`, `source_audio`), or None (silent);
            .mp4/.m4v/.mov/.mkv only.
    """

    def __init__(self, path, fps: float, size: tuple[int, int], fourcc: str | None = None,
                 audio: Audio | None = None):
        self.path = Path(path)
        suffix = self.path.suffix.lower()
        if fourcc is None and suffix not in FOURCC:
            raise VideoError(f"{short_path(path)}: unknown video suffix (use {', '.join(FOURCC)})")
        if audio is not None and suffix not in AUDIO_SUFFIXES:
            raise VideoError(f"{short_path(path)}: a {suffix or 'suffixless'} video cannot carry sound "
                             f"(use {', '.join(AUDIO_SUFFIXES)})")
        self.audio = audio
        try:
            fps = float(fps)
        except (TypeError, ValueError):
            fps = float("nan")
        if not (np.isfinite(fps) and 0 < fps <= MAX_FPS):
            raise VideoError(f"{short_path(path)}: fps must be in (0, {MAX_FPS:g}], got {fps}")
        self.size = (int(size[0]), int(size[1]))
        if not all(0 < v <= MAX_FRAME_EDGE for v in self.size):
            raise VideoError(f"{short_path(path)}: frame size must be 1..{MAX_FRAME_EDGE} pixels, got {size}")
        self.fps = fps
        self.count = 0
        self._quiet = NativeMessages()      # OpenCV/FFmpeg writer messages, captured
        self._noise = ""
        # the open transaction holds the temporary file (its abort removes it whatever happens
        # here); without one, a private transaction published by close()
        self._own = current() is None
        self._out = Outputs() if self._own else current()
        self._tmp = self._out.path(self.path)
        self._out.pending(self._tmp)
        with self._quiet:
            self._w = cv2.VideoWriter(str(self._tmp), cv2.VideoWriter_fourcc(*(fourcc or FOURCC[suffix])),
                                      self.fps, self.size)
        if not self._w.isOpened():
            self._w = None
            full = _disk_full(self._tmp)
            self._out.discard(self._tmp)
            if full:
                raise VideoError(f"cannot write {short_path(path)}: no space left on the device "
                                 f"(the video writer did not open)")
            detail = f" ({self._quiet.first_line})" if self._quiet.first_line else ""
            raise VideoError(f"cannot open a video writer for {short_path(path)}{detail}")

    def write(self, frame: np.ndarray) -> None:
        """Append a frame: (H, W, 3) BGR or (H, W) grey, uint8 or float in [0, 1]."""
        f = np.asarray(frame)
        if f.dtype != np.uint8:
            f = (np.clip(f.astype(np.float32), 0, 1) * 255 + 0.5).astype(np.uint8)
        if f.ndim == 2:
            f = cv2.cvtColor(f, cv2.COLOR_GRAY2BGR)
        if f.ndim != 3 or f.shape[2] != 3 or (f.shape[1], f.shape[0]) != self.size:
            raise VideoError(f"{short_path(self.path)}: frame of shape {frame.shape} does not match the "
                             f"video's {self.size[0]}x{self.size[1]} BGR")
        with self._quiet:
            self._w.write(np.ascontiguousarray(f))
        self._noise = self._noise or self._quiet.first_line
        self.count += 1

    def close(self) -> Path:
        """Finish the file, check it holds every frame, and publish it (or hand it to the open
        transaction)."""
        if self._w is None:
            return self.path
        try:
            with self._quiet:
                self._w.release()
            self._noise = self._noise or self._quiet.first_line
            self._w = None
            self._check()
            if self.audio is not None:
                self._add_audio()
                self._check()
        except BaseException:
            self.abort()
            raise
        self._out.finished(self._tmp)
        if self._own:
            self._out.commit()
        self._tmp = None                    # closed: abort() no longer discards it
        self._quiet.close()
        return self.path

    def _add_audio(self) -> None:
        """Mux `self.audio` into the temporary file (through a second temporary file beside it)."""
        av = _av()
        fd, name = tempfile.mkstemp(prefix=f".{self.path.name[:64]}.", suffix=".partial.audio" + self._tmp.suffix,
                                    dir=self._tmp.parent)
        os.close(fd)
        try:
            try:
                mux_audio(self._tmp, self.audio, name, self.count, self.fps)
            except (av.FFmpegError, OSError) as e:
                if getattr(e, "errno", None) == errno.ENOSPC or _disk_full(name):
                    raise VideoError(f"cannot write {short_path(self.path)}: no space left on the device "
                                     f"(adding the sound)") from None
                raise VideoError(f"cannot add the sound of {short_path(self.audio.path)} to "
                                 f"{short_path(self.path)} ({_av_reason(e)})") from None
            os.replace(name, self._tmp)
        finally:
            if os.path.exists(name):
                os.unlink(name)

    def _check(self) -> None:
        """VideoError unless the temporary file reopens with `count` frames."""
        why = ""
        try:
            size = os.path.getsize(self._tmp)
        except OSError as e:
            raise output_error(self.path, e) from None
        if self.count == 0:
            why = "no frame was written"
        elif size == 0:
            why = "the file is empty (disk full?)"
        else:
            with self._quiet:
                cap = cv2.VideoCapture(str(self._tmp))
                n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else 0
                cap.release()
            if n != self.count:
                why = f"the video holds {n} of the {self.count} frames written"
        if why and _disk_full(self._tmp):
            why = f"no space left on the device ({why})"
        if why:
            detail = f"; {self._noise}" if self._noise else ""
            raise VideoError(f"cannot write {short_path(self.path)}: {why}{detail}")

    def abort(self) -> None:
        """Discard the partial file."""
        with uninterrupted():
            if getattr(self, "_w", None) is not None:
                with self._quiet:
                    self._w.release()
                self._w = None
            if self._tmp is not None:
                self._out.discard(self._tmp)
            self._quiet.close()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        if exc_type is None:
            self.close()
        else:
            self.abort()
        return False


def video_calibration(video, fov_deg: float = DEFAULT_FOV_DEG) -> Calibration:
    """The Calibration of one uncalibrated video (a file or an image glob): `single_view_calibration`
    at its frame size (a pinhole camera of horizontal field of view `fov_deg`)."""
    with open_views([str(video)]) as mv:
        size = mv.sizes[0]
    return single_view_calibration(size, fov_deg)
