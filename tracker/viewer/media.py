"""The source video as a file the browser plays: WebM, VP9 video and Opus sound (PyAV).

Browsers do not play MPEG-1 (.mpg, GRID's format) nor every .mp4, so `fapclone view` transcodes
the source once: frame n keeps its time n / fps (the track's frame clock: the first video frame is
t = 0), the sound keeps its offset to the first video frame (samples before it are dropped), VP9 at
a keyframe every 10 frames so that seeking to a frame is quick.
"""
from __future__ import annotations

import io
from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from render.errors import FapcloneError


@dataclass(frozen=True)
class WebmVideo:
    """A transcoded video: data (bytes of a .webm), frames, fps, size (width, height), has_audio."""

    data: bytes
    frames: int
    fps: float
    size: tuple[int, int]
    has_audio: bool


def transcode_webm(path, max_frames: int | None = None, crf: int = 32) -> WebmVideo:
    """Transcode the video at `path` (its first video and audio streams) to WebM VP9 + Opus in memory.

    max_frames: stop after this many video frames (the track's length).
    """
    import av  # PyAV: slow to import, only to read/write media

    try:
        src = av.open(str(path))
    except (av.error.FFmpegError, OSError) as e:
        raise FapcloneError(f"{path}: cannot read the video ({e})") from None
    with src:
        if not src.streams.video:
            raise FapcloneError(f"{path}: no video stream")
        vin = src.streams.video[0]
        ain = src.streams.audio[0] if src.streams.audio else None
        rate = vin.average_rate or vin.guessed_rate or Fraction(25)
        fps = float(rate)
        buf = io.BytesIO()
        out = av.open(buf, mode="w", format="webm")
        vrate = Fraction(rate).limit_denominator(1001)
        vout = out.add_stream("libvpx-vp9", rate=vrate)
        vout.width, vout.height = vin.codec_context.width, vin.codec_context.height
        vout.pix_fmt = "yuv420p"
        vout.options = {"deadline": "realtime", "cpu-used": "8", "crf": str(crf), "b": "0", "g": "10",
                        "row-mt": "1"}
        aout = resampler = None
        if ain is not None:
            aout = out.add_stream("libopus", rate=48000)
            aout.layout = "stereo" if (ain.codec_context.channels or 1) > 1 else "mono"
            resampler = av.AudioResampler(format="s16", layout=aout.layout, rate=48000)
        streams = [vin] + ([ain] if ain is not None else [])
        t0 = None
        n = 0
        samples = 0
        audio_frames = []
        for frame in src.decode(*streams):
            if isinstance(frame, av.VideoFrame):
                if max_frames is not None and n >= max_frames:
                    continue
                if t0 is None:
                    t0 = frame.time or 0.0
                img = frame.reformat(format="yuv420p")
                img.pts = n
                img.time_base = 1 / vrate
                for packet in vout.encode(img):
                    out.mux(packet)
                n += 1
            else:
                audio_frames.append(frame)
        for packet in vout.encode():
            out.mux(packet)
        if aout is not None and t0 is not None:
            end = n / fps
            for frame in audio_frames:
                for r in resampler.resample(frame):
                    samples = _mux_audio(out, aout, r, frame.time, t0, end, samples)
            for r in resampler.resample(None):
                samples = _mux_audio(out, aout, r, None, t0, end, samples)
            for packet in aout.encode():
                out.mux(packet)
        out.close()
    if n == 0:
        raise FapcloneError(f"{path}: the video has no frames")
    return WebmVideo(buf.getvalue(), n, fps, (vout.width, vout.height), aout is not None and samples > 0)


def _mux_audio(out, stream, frame, time, t0, end, samples) -> int:
    """Mux one resampled audio frame at its time relative to the first video frame (the part
    before t = 0 and after the last video frame dropped); returns the samples written so far."""
    import av  # PyAV: slow to import, only to read/write media

    rate = 48000
    start = samples if time is None else int(round((time - t0) * rate))
    data = frame.to_ndarray()                      # (1, n·channels) s16 packed
    ch = len(frame.layout.channels)
    pcm = data.reshape(-1, ch)
    if start < samples:                            # overlap or before t = 0: drop the early part
        pcm = pcm[samples - start:]
        start = samples
    pcm = pcm[:max(int(end * rate) - start, 0)]
    if len(pcm) == 0:
        return samples
    if start > samples:                            # a gap: silence
        pcm = np.concatenate([np.zeros((start - samples, ch), pcm.dtype), pcm])
    f = av.AudioFrame.from_ndarray(np.ascontiguousarray(pcm.reshape(1, -1)), format="s16", layout=frame.layout.name)
    f.sample_rate = rate
    f.pts = samples
    f.time_base = Fraction(1, rate)
    for packet in stream.encode(f):
        out.mux(packet)
    return samples + len(pcm)
