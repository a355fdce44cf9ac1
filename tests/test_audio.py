"""Sound in the videos (tracker.rig.video: Audio, source_audio, decode_audio, mux_audio, VideoWriter
with audio=): every video written from a source with audio carries it in sync.

The output's audio is decoded here with PyAV directly (a reference decoder independent of
`decode_audio`) and cross-correlated with the source's: the lag must be at most half a frame and
the length must match the video's within a frame. The "listen check" is measured: the RMS envelopes
(10 ms windows) of output and source correlate (r ≥ 0.95), so the speech is there, not noise or
silence. Sources without audio give videos without an audio stream, and no error.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
CLIP = "pwij3p.mpg"
FPS = 25.0


# ----------------------------------------------------------------- a reference decoder
def ref_decode(path) -> dict:
    """The first audio stream of `path` as mono float64 samples placed on the file's clock, with
    the file's first video frame time: {samples, rate, t0 (time of samples[0]), video_t0,
    video_frames, audio_duration_s} (PyAV only)."""
    import av
    with av.open(str(path)) as c:
        out = {"video_t0": None, "video_frames": 0}
        if c.streams.video:
            v = c.streams.video[0]
            out["video_t0"] = float((v.start_time or 0) * v.time_base)
            out["video_frames"] = sum(1 for _ in c.decode(v))
    with av.open(str(path)) as c:
        if not c.streams.audio:
            return {**out, "samples": None}
        a = c.streams.audio[0]
        out["audio_duration_s"] = None if a.duration is None else float(a.duration * a.time_base)
        chunks, t0 = [], None
        for fr in c.decode(a):
            x = fr.to_ndarray().astype(np.float64)
            if not fr.format.is_planar:
                x = x.reshape(-1, len(fr.layout.channels)).T
            if fr.format.name.startswith("s16"):
                x /= 32768.0
            if t0 is None:
                t0 = float(fr.time)
            chunks.append(x.mean(0))
        out.update(samples=np.concatenate(chunks), rate=a.codec_context.sample_rate, t0=t0)
    return out


def lag_seconds(out: np.ndarray, src: np.ndarray, rate: int, max_lag_s: float = 0.5) -> float:
    """The lag (s) maximising the cross-correlation of `out` with `src` (positive: `out` later)."""
    n = len(out) + len(src)
    size = 1 << (n - 1).bit_length()
    xc = np.fft.irfft(np.fft.rfft(out, size) * np.conj(np.fft.rfft(src, size)), size)
    lags = np.concatenate([np.arange(0, size // 2), np.arange(-size // 2, 0)])
    keep = np.abs(lags) <= max_lag_s * rate
    return float(lags[keep][np.argmax(xc[keep])] / rate)


def envelope(x: np.ndarray, rate: int, win_s: float = 0.01) -> np.ndarray:
    w = int(rate * win_s)
    n = len(x) // w
    return np.sqrt((x[: n * w].reshape(n, w) ** 2).mean(1))


def aligned(out: dict, src: dict, start_s: float, seconds: float):
    """(output samples, source samples) of the same stretch: output time 0 (its first frame) and
    source time `start_s` on the source's clock (relative to its first video frame)."""
    rate = out["rate"]
    o0 = int(round((out["video_t0"] - out["t0"]) * rate))       # output's first frame, in samples
    s0 = int(round((src["video_t0"] + start_s - src["t0"]) * rate))
    n = int(seconds * rate)
    return out["samples"][o0:o0 + n], src["samples"][s0:s0 + n]


def check_sync(out_path, src_path, start_s: float, frames: int, fps: float = FPS):
    """The checks of every test: lag ≤ ½ frame, length = frames / fps within a frame, envelope r."""
    out, src = ref_decode(out_path), ref_decode(src_path)
    assert out["samples"] is not None, f"{out_path} has no audio stream"
    assert out["video_frames"] == frames
    rate = out["rate"]
    assert rate == src["rate"]
    video_s = frames / fps
    decoded_s = len(out["samples"]) / rate
    assert abs(decoded_s - video_s) <= 1 / fps, (decoded_s, video_s)
    assert abs(out["audio_duration_s"] - video_s) <= 1 / fps, (out["audio_duration_s"], video_s)
    # the whole stretch of the source the video covers (where the source has sound)
    left = len(src["samples"]) / rate - (src["video_t0"] + start_s - src["t0"])   # source sound after start
    o, s = aligned(out, src, start_s, min(video_s, left) - 0.05)
    lag = lag_seconds(o, s, rate)
    assert abs(lag) <= 0.5 / fps, f"audio off by {lag * 1000:.1f} ms"
    r = np.corrcoef(envelope(o, rate), envelope(s, rate))[0, 1]
    assert r >= 0.95, f"RMS envelope correlation {r:.3f}"
    return lag, r


def copy_frames(src, dst, first=0, last=None, audio=None):
    """Write frames first..last-1 of `src` to `dst` with the VideoWriter (the product's path)."""
    from tracker.rig.video import VideoWriter, open_views
    n = 0
    with open_views([str(src)]) as mv, VideoWriter(dst, mv.fps, mv.sizes[0], audio=audio) as w:
        for i, (f,) in enumerate(mv):
            if i >= first and (last is None or i < last):
                w.write(f)
                n += 1
    return n


def run(*args, **kw):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "tracker", *map(str, args)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600, **kw)


# ----------------------------------------------------------------- the library
def test_source_audio_of_grid_and_of_silent_sources(grid, tmp_path):
    from tracker.rig.video import source_audio
    a = source_audio(grid / CLIP)
    assert a is not None and a.start == pytest.approx(0.0, abs=1e-6)
    assert source_audio(grid / CLIP, first_frame=25).start == pytest.approx(1.0, abs=1e-6)
    assert source_audio(grid / CLIP, offset=0.3).start == pytest.approx(-0.3, abs=1e-6)
    silent = tmp_path / "silent.mp4"
    copy_frames(grid / CLIP, silent, last=10)
    assert source_audio(silent) is None


def test_source_audio_unreadable_raises_or_warns(tmp_path):
    from tracker.rig.video import VideoError, source_audio
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"not a video at all")
    with pytest.raises(VideoError, match="cannot read"):
        source_audio(bad)
    with pytest.warns(UserWarning, match="without its sound"):
        assert source_audio(bad, warn=True) is None


def test_decode_audio_places_and_pads(grid):
    from tracker.rig.video import decode_audio
    full, rate = decode_audio(grid / CLIP)
    assert rate == 44100 and full.shape[0] == 2 and full.dtype == np.float32
    ref = ref_decode(grid / CLIP)
    assert len(ref["samples"]) == full.shape[1]
    assert np.allclose(full.mean(0), ref["samples"], atol=1e-6)
    part, _ = decode_audio(grid / CLIP, start=1.0, seconds=0.5)
    assert part.shape[1] == 22050
    assert np.array_equal(part, full[:, 44100:44100 + 22050])
    early, _ = decode_audio(grid / CLIP, start=-0.25, seconds=1.0)      # silence, then the source
    assert not early[:, :11025].any()
    assert np.array_equal(early[:, 11025:], full[:, :44100 - 11025])
    late, _ = decode_audio(grid / CLIP, start=2.9, seconds=1.0)          # the source, then silence
    tail = full.shape[1] - int(round(2.9 * 44100))
    assert late.shape[1] == 44100 and np.array_equal(late[:, :tail], full[:, -tail:]) and not late[:, tail:].any()


def test_writer_carries_the_whole_sound_in_sync(grid, tmp_path):
    from tracker.rig.video import source_audio
    out = tmp_path / "copy.mp4"
    n = copy_frames(grid / CLIP, out, audio=source_audio(grid / CLIP))
    assert n == 75
    lag, r = check_sync(out, grid / CLIP, 0.0, n)
    assert not list(tmp_path.glob(".*partial*"))          # no temporary file left


def test_writer_trims_to_the_frames_written(grid, tmp_path):
    """Frames 25..59 (1.0 s to 2.4 s) carry the source's sound from 1.0 s, 35 frames long."""
    from tracker.rig.video import source_audio
    out = tmp_path / "part.mp4"
    n = copy_frames(grid / CLIP, out, first=25, last=60, audio=source_audio(grid / CLIP, first_frame=25))
    assert n == 35
    check_sync(out, grid / CLIP, 1.0, n)


def test_writer_refuses_sound_in_avi(grid, tmp_path):
    from tracker.rig.video import VideoError, VideoWriter, source_audio
    with pytest.raises(VideoError, match="cannot carry sound"):
        VideoWriter(tmp_path / "x.avi", 25, (64, 48), audio=source_audio(grid / CLIP))
    assert not list(tmp_path.iterdir())


def test_unreadable_audio_publishes_nothing(grid, tmp_path):
    """The sound is added at close: a source that vanished meanwhile is one VideoError, and the
    video is not published (no half-made file)."""
    import shutil

    from tracker.rig.video import VideoError, source_audio
    clip = tmp_path / "clip.mpg"
    shutil.copy(grid / CLIP, clip)
    audio = source_audio(clip)
    clip.unlink()
    with pytest.raises(VideoError, match="not found"):
        copy_frames(grid / CLIP, tmp_path / "out.mp4", last=5, audio=audio)
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_demo_videos_carry_a_real_clips_sound(grid, tmp_path, default_clone, other_clone):
    """`demo --real`'s videos step (tracker.demo.write_videos) with the clip's sound, as
    run_real_demo calls it: side_by_side.mp4 and overlay.mp4 both in sync with the clip."""
    from tracker.demo import _frames, write_videos
    from tracker.rig.video import video_calibration
    from tracker.rig.synth import rig
    from tracker.tracking.sequence import Track
    from tracker.rig.video import source_audio

    F = 40
    cal = video_calibration(grid / CLIP, 30.0)
    cam = cal.cameras[0]
    _, rot0, trans0 = rig(default_clone, cam.width, cam.height)
    track = Track(P=np.zeros((F, 6)), rotation=np.repeat(np.asarray(rot0)[None], F, 0),
                  translation=np.repeat(np.asarray(trans0)[None], F, 0), fps=FPS)
    write_videos(default_clone, other_clone, cal.cameras, ((f,) for f in _frames(grid / CLIP)), tmp_path, track,
                 track.P, track.P, track.rotation, FPS, audio=source_audio(grid / CLIP, fps=FPS))
    for name in ("side_by_side.mp4", "overlay.mp4"):
        check_sync(tmp_path / name, grid / CLIP, 0.0, F)


# ----------------------------------------------------------------- the commands
@pytest.fixture(scope="module")
def params_75(tmp_path_factory):
    """A 75-frame P sequence (a slow jaw opening) for `fapclone play`."""
    d = tmp_path_factory.mktemp("params")
    P = np.zeros((75, 6))
    P[:, 0] = np.sin(np.linspace(0, 3 * np.pi, 75))
    np.savez(d / "p.npz", P=P, fps=FPS)
    return d / "p.npz"


def test_play_audio_offset(grid, tmp_path, params_75):
    """`play --audio CLIP --audio-offset 0.2`: the clip's sound delayed by 0.2 s (silence first)."""
    out = tmp_path / "play.mp4"
    r = run("play", "--params", params_75, "--width", 160, "--height", 120, "--audio", grid / CLIP,
            "--audio-offset", 0.2, "-o", out)
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["frames"] == 75 and info["audio"]["start_s"] == pytest.approx(-0.2)
    o, s = ref_decode(out), ref_decode(grid / CLIP)
    rate = o["rate"]
    assert abs(len(o["samples"]) / rate - 3.0) <= 1 / FPS
    assert np.abs(o["samples"][: int(0.18 * rate)]).max() < 1e-3          # the delay is silence
    lag = lag_seconds(o["samples"][: int(2.7 * rate)], s["samples"][: int(2.7 * rate)], rate)
    assert abs(lag - 0.2) <= 0.5 / FPS, lag


def test_play_without_audio_has_no_audio_stream(tmp_path, params_75):
    out = tmp_path / "silent.mp4"
    r = run("play", "--params", params_75, "--width", 64, "--height", 48, "-o", out)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["audio"] is None
    assert ref_decode(out)["samples"] is None and ref_decode(out)["video_frames"] == 75


@pytest.mark.parametrize("extra, msg", [
    (["--audio", "{silent}"], "no audio stream"),
    (["--audio", "{missing}"], "not found"),
    (["--audio", "{notmedia}"], "cannot read"),
    (["--audio", "{clip}", "--audio-offset", "nan"], "--audio-offset"),
    (["--audio", "{clip}", "-o", "{avi}"], "cannot carry sound"),
    (["--audio-offset", "0.5"], "needs --audio"),
])
def test_play_audio_bad_input(grid, tmp_path, params_75, extra, msg):
    silent = tmp_path / "silent.mp4"
    copy_frames(grid / CLIP, silent, last=3)
    (tmp_path / "notmedia.wav").write_text("not a sound\n")
    names = {"silent": silent, "missing": tmp_path / "nope.wav", "notmedia": tmp_path / "notmedia.wav",
             "clip": grid / CLIP, "avi": tmp_path / "out.avi"}
    extra = [e.format(**names) for e in extra]
    out = ["-o", str(tmp_path / "out.mp4")] if "-o" not in extra else []
    r = run("play", "--params", params_75, "--width", 64, "--height", 48, *extra, *out)
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fapclone: error:") and msg in lines[0], r.stderr
    assert not (tmp_path / "out.mp4").exists() and not (tmp_path / "out.avi").exists()


def test_overlay_carries_the_clips_sound(grid, tmp_path, default_clone):
    """`fapclone overlay --video CLIP`: the overlay has the clip's sound, in sync."""
    from tracker.rig.video import video_calibration
    from tracker.rig.synth import rig

    cam = video_calibration(grid / CLIP, 30.0).cameras[0]
    _, rot0, trans0 = rig(default_clone, cam.width, cam.height)
    F = 75
    track = {"P": np.zeros((F, 6)), "rotation": np.repeat(np.asarray(rot0)[None], F, 0),
             "translation": np.repeat(np.asarray(trans0)[None], F, 0), "residual": np.zeros(F),
             "iterations": np.zeros(F, np.int32), "status": np.zeros(F, np.int8), "fps": FPS}
    np.savez(tmp_path / "track.npz", **track)
    out = tmp_path / "overlay.mp4"
    r = run("overlay", "--video", grid / CLIP, "--track", tmp_path / "track.npz", "-o", out)
    assert r.returncode == 0, r.stderr
    check_sync(out, grid / CLIP, 0.0, F)


def test_overlay_of_a_silent_recording_is_silent(tmp_path):
    """A synthetic recording has no sound: the overlay works and has no audio stream."""
    rec = tmp_path / "rec"
    r = run("synth", "--seconds", 0.4, "--width", 96, "--height", 72, "--out", rec)
    assert r.returncode == 0, r.stderr
    r = run("track", "--calib", rec / "calib.json", "--video", rec / "view0.mp4", "--video", rec / "view1.mp4",
            "-o", tmp_path / "track.npz", "--quiet")
    assert r.returncode == 0, r.stderr
    out = tmp_path / "overlay.mp4"
    r = run("overlay", "--calib", rec / "calib.json", "--video", rec / "view0.mp4", "--video", rec / "view1.mp4",
            "--track", tmp_path / "track.npz", "-o", out)
    assert r.returncode == 0, r.stderr
    info = ref_decode(out)
    assert info["samples"] is None and info["video_frames"] == 10


def test_full_disk_while_adding_the_sound(grid, tmp_path, params_75):
    """A disk with room for the silent video but not for the copy with sound: one line, exit 2,
    and nothing left on the disk (tmpfs in a private mount namespace, as tests/test_cli_robustness)."""
    import shutil
    if shutil.which("unshare") is None or subprocess.run(
            ["unshare", "-m", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt"], capture_output=True).returncode:
        pytest.skip("no private mount namespace with a tmpfs here")
    args = ["play", "--params", params_75, "--width", 64, "--height", 48, "--audio", grid / CLIP]
    assert run(*args[:-2], "-o", tmp_path / "silent.mp4").returncode == 0
    assert run(*args, "-o", tmp_path / "sound.mp4").returncode == 0
    V, A = (tmp_path / "silent.mp4").stat().st_size, (tmp_path / "sound.mp4").stat().st_size
    size_k = -(-(V + A // 2) // 4096) * 4                    # the video fits, the copy with sound does not
    mnt = tmp_path / "full"
    mnt.mkdir()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    script = (f'mount -t tmpfs -o size={size_k}k tmpfs "{mnt}" && "$@"; rc=$?; ls -A "{mnt}" > "{tmp_path}/left"; '
              f'exit $rc')
    r = subprocess.run(["unshare", "-m", "sh", "-c", script, "sh", sys.executable, "-m", "tracker",
                        *map(str, args), "-o", str(mnt / "p.mp4")], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=300)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and not ln.startswith("\r")]
    assert r.returncode == 2, r.stderr[-2000:]
    assert len(lines) == 1 and lines[0].startswith("fapclone: error:") and "no space left" in lines[0] \
        and "adding the sound" in lines[0], r.stderr
    assert (tmp_path / "left").read_text() == ""


def test_play_audio_from_a_sound_file(tmp_path, params_75):
    """A plain sound file (16-bit mono WAV written with the standard library): a 440 Hz burst at
    1.0–1.5 s is heard at 1.0–1.5 s of the video."""
    import wave
    rate = 22050
    t = np.arange(int(2.0 * rate)) / rate
    x = np.where((t >= 1.0) & (t < 1.5), 0.5 * np.sin(2 * np.pi * 440 * t), 0.0)
    wav = tmp_path / "burst.wav"
    with wave.open(str(wav), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(rate)
        w.writeframes((x * 32767).astype("<i2").tobytes())
    out = tmp_path / "play.mp4"
    r = run("play", "--params", params_75, "--width", 64, "--height", 48, "--audio", wav, "-o", out)
    assert r.returncode == 0, r.stderr
    o = ref_decode(out)
    assert o["rate"] == rate and abs(len(o["samples"]) / rate - 3.0) <= 1 / FPS    # padded to the video
    env = envelope(o["samples"], rate)
    on = np.flatnonzero(env > 0.1) * 0.01
    assert abs(on[0] - 1.0) <= 0.5 / FPS and abs(on[-1] + 0.01 - 1.5) <= 0.5 / FPS, (on[0], on[-1])
    assert lag_seconds(o["samples"][: len(x)], x, rate) == pytest.approx(0.0, abs=0.5 / FPS)


def test_source_whose_video_starts_late(grid, tmp_path):
    """A source whose video stream starts 0.5 s after its audio (the clip remuxed with PyAV, video
    time stamps shifted): the video's first frame goes with the sound of 0.5 s on the source's clock."""
    import av

    from tracker.rig.video import source_audio
    shifted = tmp_path / "late.mkv"
    with av.open(str(grid / CLIP)) as src, av.open(str(shifted), "w") as dst:
        vin, ain = src.streams.video[0], src.streams.audio[0]
        vout, aout = dst.add_stream_from_template(vin), dst.add_stream_from_template(ain)
        late = int(round(0.5 / vin.time_base))
        for pkt in src.demux(vin, ain):
            if pkt.dts is None:
                continue
            if pkt.stream is vin:
                pkt.pts, pkt.dts = pkt.pts + late, pkt.dts + late
                pkt.stream = vout
            else:
                pkt.stream = aout
            dst.mux(pkt)
    a = source_audio(shifted)
    assert a.start == pytest.approx(0.5, abs=1e-3)
    out = tmp_path / "copy.mp4"
    n = copy_frames(shifted, out, audio=a)
    check_sync(out, shifted, 0.0, n)
    # and it is not the sound of time 0: the first 0.5 s of the source are not at the video's start
    o, s = ref_decode(out), ref_decode(shifted)
    wrong = s["samples"][: len(o["samples"])]
    assert abs(lag_seconds(o["samples"][: len(wrong)], wrong, o["rate"]) + 0.5) <= 0.5 / FPS
