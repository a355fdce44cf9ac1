"""Multi-view reader and atomic writer (tracker/video.py)."""
from __future__ import annotations

import struct
import warnings

import cv2
import numpy as np
import pytest

from render.camera import Camera
from tracker.rig.calibration import Calibration, CalibrationError, save_calibration
from tracker.rig.video import VideoError, VideoWriter, find_drops, open_views

W, H = 64, 48


def frame(i: int, w: int = W, h: int = H) -> np.ndarray:
    """A frame whose mean grey level encodes i, with a left-right asymmetric pattern."""
    f = np.full((h, w, 3), 10 + 20 * i, np.uint8)
    f[:, : w // 4] = 0
    return f


def level(img: np.ndarray) -> int:
    """Recover i from frame(i) after lossy coding."""
    return int(round((float(img[:, img.shape[1] // 2:].mean()) - 10) / 20))


def write_video(path, n, fps=25.0, w=W, h=H, start=0):
    with VideoWriter(path, fps, (w, h)) as vw:
        for i in range(n):
            vw.write(frame(start + i, w, h))
    return path


def add_gap(src, dst, at: int, missing: int):
    """Rewrite an mp4's time-to-sample table so that `missing` frame periods vanish before frame `at`."""
    d = bytearray(open(src, "rb").read())

    def find(off, end, chain):
        while off < end:
            size, typ = struct.unpack(">I4s", d[off:off + 8])
            if typ == b"stts":
                return chain + [(off, size)]
            if typ == b"edts":   # drop the edit list (it would clip the longer time line)
                d[off + 4:off + 8] = b"free"
            if typ in (b"moov", b"trak", b"mdia", b"minf", b"stbl"):
                found = find(off + 8, off + size, chain + [(off, size)])
                if found:
                    return found
            off += size

    chain = find(0, len(d), [])
    off, size = chain[-1]
    n, delta = struct.unpack(">II", d[off + 16:off + 24])
    entries = [(at - 1, delta), (1, delta * (missing + 1)), (n - at, delta)]
    body = struct.pack(">I4sII", 16 + 8 * len(entries), b"stts", 0, len(entries)) + \
        b"".join(struct.pack(">II", *e) for e in entries)
    grow = len(body) - size
    for o, s in chain[:-1]:
        d[o:o + 4] = struct.pack(">I", s + grow)
    d[off:off + size] = body
    open(dst, "wb").write(bytes(d))


def test_writer_roundtrip_and_atomic(tmp_path):
    p = write_video(tmp_path / "a.mp4", 6)
    assert [f.name for f in tmp_path.iterdir()] == ["a.mp4"]
    with open_views([p]) as mv:
        assert mv.fps == pytest.approx(25.0) and mv.frame_count == 6 and mv.sizes == [(W, H)]
        got = [level(v[0]) for v in mv]
    assert got == list(range(6))
    # an exception inside the block leaves nothing behind
    with pytest.raises(RuntimeError):
        with VideoWriter(tmp_path / "b.mp4", 25, (W, H)) as vw:
            vw.write(frame(0))
            raise RuntimeError("crash")
    assert sorted(f.name for f in tmp_path.iterdir()) == ["a.mp4"]
    with VideoWriter(tmp_path / "c.avi", 25, (W, H)) as vw:
        with pytest.raises(VideoError, match="does not match"):
            vw.write(np.zeros((H + 1, W, 3), np.uint8))
        vw.write(np.zeros((H, W), np.float32))   # grey float frames are accepted
    assert vw.count == 1 and (tmp_path / "c.avi").is_file()


def test_lockstep_videos_and_image_sequence(tmp_path):
    a = write_video(tmp_path / "a.mp4", 5)
    b = write_video(tmp_path / "b.mp4", 5, w=32, h=24, start=1)
    seq = tmp_path / "seq"
    seq.mkdir()
    for i in range(5):
        cv2.imwrite(str(seq / f"img_{i + 1}.png"), frame(i + 2))
    with open_views([a, b, str(seq / "img_*.png")]) as mv:
        assert mv.sizes == [(W, H), (32, 24), (W, H)] and mv.frame_count == 5
        frames = [[level(v) for v in views] for views in mv]
    assert frames == [[i, i + 1, i + 2] for i in range(5)]


def test_mismatches_are_clear_errors(tmp_path):
    a = write_video(tmp_path / "a.mp4", 5)
    with pytest.raises(VideoError, match="frame rates differ"):
        open_views([a, write_video(tmp_path / "b.mp4", 5, fps=30)])
    with pytest.raises(VideoError, match="different lengths"):
        open_views([a, write_video(tmp_path / "c.mp4", 4)])
    (tmp_path / "bad.mp4").write_bytes(b"not a video at all")
    with pytest.raises(VideoError, match="bad.mp4"):
        open_views([a, tmp_path / "bad.mp4"])
    with pytest.raises(VideoError, match="not found"):
        open_views([tmp_path / "missing.mp4"])
    with pytest.raises(VideoError, match="no images match"):
        open_views([str(tmp_path / "nothing_*.png")])


def test_mirror_split_views_from_calibration(tmp_path):
    """One 2W-wide camera frame holds a front view (left half) and a mirror view (right half, flipped)."""
    src = tmp_path / "rig.mp4"
    with VideoWriter(src, 25, (2 * W, H)) as vw:
        for i in range(3):
            f = np.zeros((H, 2 * W, 3), np.uint8)
            f[:, :W] = frame(i)
            f[:, W:] = frame(i + 3)[:, ::-1]     # the mirror shows the scene reversed
            vw.write(f)
    K = [[50, 0, W / 2], [0, 50, H / 2], [0, 0, 1]]
    cams = [Camera(K=K, dist=[], R=np.eye(3), t=[0, 0, 0], size=(W, H), roi=(0, 0, W, H), name="front"),
            Camera(K=K, dist=[], R=np.eye(3), t=[100, 0, 0], size=(W, H), roi=(W, 0, W, H), flip=True,
                   name="mirror")]
    cal = save_calibration(tmp_path / "cal.json", cams, sources=[0, 0])
    with open_views([src], calibration=cal) as mv:
        assert mv.n_views == 2 and mv.sizes == [(W, H), (W, H)]
        out = list(mv)
    assert [[level(v) for v in views] for views in out] == [[i, i + 3] for i in range(3)]
    # after the flip the dark stripe is on the left again, as in the scene
    assert out[0][1][:, : W // 4 - 2].mean() < 20 < out[0][1][:, W // 2:].mean()
    with pytest.raises(CalibrationError, match="outside"):
        bad = [cams[0], Camera(K=K, dist=[], R=np.eye(3), t=[0, 0, 0], size=(W, H), roi=(W + 8, 0, W, H))]
        open_views([src], calibration=Calibration(bad, [0, 0]))
    with pytest.raises(CalibrationError, match="views from 1 video"):
        open_views([src, src], calibration=cal)


def test_find_drops():
    assert find_drops([0, 40, 80, 200, 240]) == [(3, 2)]
    assert find_drops([0, 1, 2, 3]) == []
    assert find_drops([0, 2, 4, 8], period=2) == [(3, 1)]


def test_dropped_frames_from_video_timestamps(tmp_path):
    """Two streams each lose 2 frame periods, at different places; filling keeps them aligned."""
    for name, at in (("a", 3), ("b", 6)):
        write_video(tmp_path / f"{name}0.mp4", 10)
        add_gap(tmp_path / f"{name}0.mp4", tmp_path / f"{name}.mp4", at, 2)
    paths = [tmp_path / "a.mp4", tmp_path / "b.mp4"]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with open_views(paths) as mv:
            frames = [[level(v) for v in views] for views in mv]
            drops = [(d.source, d.frame, d.missing) for d in mv.dropped]
    assert drops == [(0, 3, 2), (1, 6, 2)]
    assert any("a.mp4: 2 dropped frame(s) before frame 3" in str(w.message) for w in caught)
    # time line of 12 slots; a source repeats its last frame over its gap
    a = [0, 1, 2, 2, 2, 3, 4, 5, 6, 7, 8, 9]
    b = [0, 1, 2, 3, 4, 5, 5, 5, 6, 7, 8, 9]
    assert frames == [list(x) for x in zip(a, b)]
    with pytest.raises(VideoError, match="dropped"):
        with open_views(paths, drops="error") as mv:
            list(mv)


def test_dropped_frames_from_image_numbers(tmp_path):
    for i in (0, 1, 2, 5, 6):
        cv2.imwrite(str(tmp_path / f"f{i:04d}.png"), frame(i))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with open_views([str(tmp_path)], drops="keep", fps=50) as mv:
            assert mv.fps == 50
            got = [level(v[0]) for v in mv]
            assert [(d.frame, d.missing) for d in mv.dropped] == [(3, 2)]
    assert got == [0, 1, 2, 5, 6]


def test_streaming_reads_lazily(tmp_path):
    """The reader holds one frame per source: reading a long sequence keeps no list of frames."""
    for i in range(40):
        cv2.imwrite(str(tmp_path / f"{i:03d}.png"), frame(i % 10))
    mv = open_views([str(tmp_path / "*.png")])
    it = iter(mv)
    next(it)
    src = mv.sources[0]
    assert src._i == 1 and not any(isinstance(v, np.ndarray) for v in vars(src).values())
    assert sum(1 for _ in it) == 39


def test_real_grid_clips_read_in_lock_step(shared_data):
    """Two real MPEG-1 clips of the GRID corpus (360x288, 25 fps, 3 s) read frame by frame."""
    from tracker.rig.video import open_views
    clips = sorted((shared_data / "grid").glob("*.mpg"))
    assert len(clips) == 6
    mv = open_views([str(clips[0]), str(clips[1])])
    assert mv.fps == pytest.approx(25.0, abs=0.01)
    assert mv.sizes == [(360, 288), (360, 288)]
    n = 0
    for frames in mv:
        assert len(frames) == 2 and frames[0].shape == (288, 360, 3) and frames[0].dtype == np.uint8
        n += 1
    assert n == mv.frame_count and 70 <= n <= 80
    assert frames[0].std() > 10          # real content, not a blank decode
