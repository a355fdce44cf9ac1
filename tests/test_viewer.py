"""`fapclone view` (tracker/viewer): the self-contained page of a result folder, opened in headless
Chromium. It seeks to frames and checks that the drawn clone matches that frame's posture (against
render.gl: silhouette IoU ≥ 0.97, feature points within 1 px), that the video sits on the frame, that
the curves and the readout show the track's values, that the page makes no network request, and
that the video keeps the source's sound in sync."""
from __future__ import annotations

import base64
import json
import os
import re
import signal
import subprocess
import sys
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from render.camera import so3_exp
from render.gl import FACING_ROTATION, Renderer
from cli_run import run_cli          # python -m tracker in a subprocess (tests/)

ROOT = Path(__file__).resolve().parents[1]
F = 12            # frames of the GRID clip shown
SEEK = (2, 9)


def fake_track(clone, n: int, fps: float, translation=(0.0, 10.0, 1100.0), seed=0) -> dict:
    """A track-file dict: smooth P within the clone's ranges, the head facing camera 0, turning a little."""
    rng = np.random.default_rng(seed)
    lo, hi = clone.param_ranges.T
    t = np.arange(n)[:, None]
    P = 0.5 * (lo + hi) / 2 + 0.5 * (hi - lo) / 2 * np.sin(2 * np.pi * (t / n * rng.uniform(0.5, 1.5, 6) + rng.uniform(0, 1, 6)))
    rot = FACING_ROTATION + 0.08 * np.sin(2 * np.pi * t / n + np.array([0.0, 1.0, 2.0]))
    trans = np.asarray(translation) + np.c_[3 * np.sin(2 * np.pi * t / n), np.zeros((n, 2))]
    status = np.zeros(n, np.int8)
    status[0] = 1
    status[n // 2] = 3
    return {"P": P, "rotation": rot, "translation": trans, "residual": 0.02 + 0.01 * np.cos(t[:, 0]),
            "iterations": np.full(n, 5), "status": status, "fps": fps, "clone": clone.name,
            "views": ["view0"], "param_names": list(clone.param_names)}


@pytest.fixture(scope="module")
def convert_folder(tmp_path_factory, default_clone, grid):
    """A `convert` job folder: result.json naming a real GRID clip (with sound), a track of `default`."""
    from tracker.tracking.track import save_track
    d = tmp_path_factory.mktemp("view") / "pwij3p"
    d.mkdir()
    track = fake_track(default_clone, F, 25.0)
    save_track(d / "track.npz", track)
    (d / "result.json").write_text(json.dumps({"file": str(grid / "pwij3p.mpg"), "status": "done"}))
    return d, track


@pytest.fixture(scope="module")
def page(convert_folder, tmp_path_factory):
    d, _ = convert_folder
    out = tmp_path_factory.mktemp("page") / "page.html"
    summary = json.loads(run_cli("view", d, "-o", out).stdout)
    return out, summary


def gl_render(clone, camera, P, rot, trans):
    with Renderer(clone, background=(0, 0, 0)) as r:
        _, alpha = r.render_rgba(camera, P, rot, trans)
    return alpha > 0.5, camera.project(clone.feature_points(P) @ so3_exp(rot).T + trans)


def test_view_reports_the_folder(page, convert_folder):
    out, s = page
    assert s["kind"] == "convert" and s["frames"] == F and s["fps"] == 25.0 and s["clone"] == "default"
    assert s["has_audio"] and s["video"].endswith("pwij3p.mpg") and s["size"] == [360, 288]
    assert s["fov_deg"] == pytest.approx(30.0) and out.stat().st_size == s["page_bytes"]


def test_the_page_draws_the_frame_it_seeks_to(page, convert_folder, default_clone, tmp_path):
    from tracker.rig.calibration import pinhole_camera
    from tracker.viewer.node import run_page

    out, _ = page
    _, track = convert_folder
    expr = ("(async () => { const v = fapcloneViewer; const r = []; for (const n of %s) { await v.seek(n); "
            "r.push({frame: v.frame(), t: v.video.currentTime, mask: v.clone.silhouette(), fp: v.clone.featurePoints(), "
            "overlay_fp: v.overlay.featurePoints(), "
            "curves: [...document.querySelectorAll('#curves polyline')].map((p) => p.getAttribute('points')), "
            "map: {...document.getElementById('curves').dataset}, "
            "cursor: Number(document.getElementById('cursor').getAttribute('x1')), "
            "values: [...document.querySelectorAll('#values td.v')].map((c) => c.textContent), "
            "label: document.getElementById('frame').textContent, duration: v.video.duration}); } return r; })()"
            % json.dumps(list(SEEK)))
    shots = run_page(out, expr, screenshot=tmp_path / "view.png")
    cam = pinhole_camera((360, 288), 30.0)
    W, H = cam.size
    for n, shot in zip(SEEK, shots):
        assert shot["frame"] == n
        assert n / 25.0 <= shot["t"] < (n + 1) / 25.0           # the video shows frame n
        assert shot["duration"] == pytest.approx(F / 25.0, abs=0.05)
        P, rot, trans = track["P"][n], track["rotation"][n], track["translation"][n]
        ref, fp_ref = gl_render(default_clone, cam, P, rot, trans)
        mask = np.frombuffer(base64.b64decode(shot["mask"]), np.uint8).reshape(H, W).astype(bool)
        iou = (mask & ref).sum() / (mask | ref).sum()
        assert ref.sum() > 500 and iou >= 0.97, (n, iou)
        for fp in (shot["fp"], shot["overlay_fp"]):
            assert np.linalg.norm(np.asarray(fp) - fp_ref, axis=1).max() <= 1.0
        # the curves are the track's P: invert the plot's mapping y = y0 − v·dy, x = x0 + n·dx
        m = {k: float(v) for k, v in shot["map"].items()}
        for k, pts in enumerate(shot["curves"]):
            xy = np.array([[float(c) for c in p.split(",")] for p in pts.split()])
            np.testing.assert_allclose((xy[:, 0] - m["x0"]) / m["dx"], np.arange(F), atol=1e-3)
            np.testing.assert_allclose((m["y0"] - xy[:, 1]) / m["dy"], track["P"][:, k], atol=2e-3 / m["dy"] + 1e-9)
        assert shot["cursor"] == pytest.approx(m["x0"] + n * m["dx"])
        assert [float(v) for v in shot["values"]] == pytest.approx(list(P), abs=6e-4)
        assert f"frame {n} / {F - 1}" in shot["label"]
    assert "status flagged" not in shots[0]["label"]
    # the checks can fail: frame 2's drawing is not frame 9's posture
    ref, fp_ref = gl_render(default_clone, cam, track["P"][9], track["rotation"][9], track["translation"][9])
    assert np.linalg.norm(np.asarray(shots[0]["fp"]) - fp_ref, axis=1).max() > 1.0


def test_the_page_plays_the_video_with_its_sound_and_the_clone_follows(page, convert_folder):
    from tracker.viewer.node import run_page
    out, _ = page
    _, track = convert_folder
    expr = ("(async () => { const v = fapcloneViewer; v.play(); const t0 = performance.now(); "
            "while (v.video.currentTime < 0.2 && performance.now() - t0 < 20000) await new Promise((r) => setTimeout(r, 50)); "
            "await new Promise((r) => requestAnimationFrame(r)); v.pause(); "
            "return {frame: v.frame(), t: v.clone.time, video_t: v.video.currentTime, w: v.clone.weights(), "
            "audio: v.video.webkitAudioDecodedByteCount}; })()")
    r = run_page(out, expr)
    assert r["audio"] > 0                                   # Chromium decoded the sound
    assert 0 < r["frame"] == min(int(np.floor(r["t"] * 25.0)), F - 1)
    assert r["t"] <= r["video_t"] + 1e-6
    want = [np.interp(r["t"], np.arange(F) / 25.0, track["P"][:, k]) for k in range(6)]
    np.testing.assert_allclose(r["w"], want, atol=1e-4)    # the glb's weights at the video's clock


def _audio(path, seconds: float) -> tuple[np.ndarray, int]:
    import av
    with av.open(str(path)) as c:
        s = c.streams.audio[0]
        rate = s.codec_context.sample_rate
        chunks = []
        for f in c.decode(s):
            a = f.to_ndarray()
            scale = 32768.0 if a.dtype == np.int16 else 1.0
            a = a.astype(np.float64) / scale
            ch = len(f.layout.channels)
            chunks.append(a.reshape(-1, ch).mean(1) if f.format.is_packed else a.mean(0))
    return np.concatenate(chunks)[:int(seconds * rate)], rate


def test_the_page_video_keeps_the_source_sound_in_sync(page, grid, tmp_path):
    from scipy.signal import resample_poly
    out, _ = page
    m = re.search(r'<script id="webm" type="application/octet-stream">([^<]*)</script>', out.read_text())
    webm = tmp_path / "v.webm"
    webm.write_bytes(base64.b64decode(m.group(1)))
    ours, r1 = _audio(webm, F / 25.0)
    src, r0 = _audio(grid / "pwij3p.mpg", F / 25.0)
    src = resample_poly(src, r1, r0)
    assert len(ours) / r1 == pytest.approx(F / 25.0, abs=0.03)      # as long as the frames shown
    n = min(len(ours), len(src))
    a, b = ours[:n] - ours[:n].mean(), src[:n] - src[:n].mean()
    assert np.std(b) > 0 and np.std(a) > 0.3 * np.std(b)
    c = np.correlate(a, b, "full")
    lag = np.argmax(c) - (n - 1)
    assert abs(lag) / r1 <= 0.5 / 25.0, lag / r1                     # within half a frame
    assert c.max() / np.sqrt((a * a).sum() * (b * b).sum()) > 0.8


def test_view_of_a_demo_folder_uses_its_recording_and_calibration(tmp_path, default_clone):
    """A `demo` folder (summary.json, recording/ from synth, track.npz): a silent synthetic video,
    camera 0 from recording/calib.json."""
    from tracker.rig.synth import SynthOptions, synthesize
    from tracker.tracking.track import save_track
    from tracker.viewer.node import run_page

    d = tmp_path / "demo"
    synthesize(default_clone, d / "recording", SynthOptions(seconds=0.24, fps=25.0, seed=1))
    gt = np.load(d / "recording" / "groundtruth.npz")
    n = len(gt["P"])
    track = fake_track(default_clone, n, 25.0)
    track.update(P=gt["P"], rotation=gt["rotation"], translation=gt["translation"])
    save_track(d / "track.npz", track)
    (d / "summary.json").write_text("{}")
    s = json.loads(run_cli("view", d).stdout)
    assert s["kind"] == "demo" and s["frames"] == n and not s["has_audio"]
    assert s["output"] == str(d / "view.html") and s["video"].endswith("view0.mp4")
    got = run_page(d / "view.html", "(async () => { await fapcloneViewer.seek(3); return fapcloneViewer.clone.weights(); })()")
    np.testing.assert_allclose(got, gt["P"][3], atol=1e-5)


def test_view_of_a_convert_batch_folder_shows_its_job_at_the_batch_fov(convert_folder, tmp_path):
    from tracker.batch import ConvertOptions, ConvertResult, write_manifest
    d, _ = convert_folder
    batch = tmp_path / "batch"
    job = batch / d.name
    job.mkdir(parents=True)
    for f in ("track.npz", "result.json"):
        (job / f).write_bytes((d / f).read_bytes())
    write_manifest(batch, [ConvertResult(file="missing.mpg", status="failed"),
                           ConvertResult(file=str(d.name) + ".mpg", status="ok", output=str(job))],
                   ConvertOptions(fov_deg=40.0))
    s = json.loads(run_cli("view", batch, "-o", tmp_path / "p.html").stdout)
    assert s["folder"] == str(job) and s["kind"] == "convert" and s["fov_deg"] == pytest.approx(40.0)
    r = run_cli("view", batch, "--item", "nope", "-o", tmp_path / "q.html", check=False)
    assert r.returncode == 2 and "nope" in r.stderr


def test_view_bad_input_is_one_line(tmp_path, convert_folder):
    d, _ = convert_folder
    (tmp_path / "empty").mkdir()
    for args, needle in [((tmp_path / "none",), "not found"), ((tmp_path / "empty",), "no track.npz"),
                         ((d, "--video", tmp_path / "none.mpg"), "none.mpg")]:
        r = run_cli("view", *args, "-o", tmp_path / "p.html", check=False)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("fapclone: error:") and needle in lines[0], r.stderr
        assert not (tmp_path / "p.html").exists()


def test_view_serve_answers_on_loopback_only(convert_folder):
    d, _ = convert_folder
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.Popen([sys.executable, "-m", "tracker", "view", str(d), "--serve", "--port", "0"], cwd=ROOT,
                         env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = p.stderr.readline()
        url = re.search(r"http://127\.0\.0\.1:\d+/", line).group(0)
        body = urllib.request.urlopen(url, timeout=30).read().decode()
        assert body.startswith("<!doctype html>") and 'id="curves"' in body and 'id="webm"' in body
        with pytest.raises(urllib.error.HTTPError):
            urllib.request.urlopen(url + "etc/passwd", timeout=30)
    finally:
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    assert json.loads(out)["output"] is None and not (d / "view.html").exists()


def test_three_is_inlined_from_npm_with_its_licence():
    """The import map holds three.js, GLTFLoader and their imports, none left relative (a data: URL
    has no folder), and the page carries three.js's licence."""
    from tracker.viewer.three import head_html, import_map, node_modules
    m = import_map()
    assert {"three", "three/build/three.core.js", "three/addons/loaders/GLTFLoader.js",
            "three/addons/utils/BufferGeometryUtils.js"} <= set(m)
    core = (node_modules() / "three" / "build" / "three.core.js").read_text()
    assert base64.b64decode(m["three/build/three.core.js"].split(",", 1)[1]).decode() == core
    for name, url in m.items():
        src = base64.b64decode(url.split(",", 1)[1]).decode()
        assert not re.search(r"""(from|import)\s*['"]\.\.?/""", src), name
    head = head_html()
    assert "The MIT License" in head and "three.js authors" in head
