"""Corpus conversion on dask.distributed (tracker.batch, `fapclone convert`): a real 2-worker
LocalCluster of single-threaded processes, short synthetic two-view recordings (`fapclone synth`,
160×120) and the shared GRID clips (clones built from video with the real MediaPipe model); a
failing input recorded without stopping the batch; reruns that skip, `--force`; a worker killed
(SIGKILL) mid-task whose job is retried and published once; bad input → exit 2, nothing written."""
from __future__ import annotations

import json
import os
import re
import signal
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from tracker.cli import main
from tracker.batch import (MANIFEST_COLUMNS, RESULT_FILE, STAGING, ConvertError, ConvertOptions, convert_batch,
                             find_jobs, open_client, read_manifest)
from tracker.fap.codec import decode
from tracker.fap.fapfile import read_fap
from tracker.tracking.track import load_track

SYNTH_SECONDS = 0.4     # 10 frames


# ------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def client():
    """A 2-worker LocalCluster, one thread each, as `fapclone convert` starts it."""
    with open_client(2, dashboard_address=":0") as c:
        yield c


@pytest.fixture(scope="module")
def recordings(tmp_path_factory, default_clone):
    """Three short synthetic two-view recordings of `default` (calib.json, view0.mp4, view1.mp4)."""
    from tracker.rig.synth import SynthOptions, synthesize
    root = tmp_path_factory.mktemp("recordings")
    for seed in range(3):
        synthesize(default_clone, root / f"rec{seed}", SynthOptions(seconds=SYNTH_SECONDS, seed=seed, width=160,
                                                                    height=120), speaker="default")
    return root


@pytest.fixture(scope="module")
def broken(tmp_path_factory):
    """A file that is no video, and a real video without a face (noise)."""
    d = tmp_path_factory.mktemp("broken")
    (d / "garbage.mp4").write_bytes(os.urandom(4000))
    w = cv2.VideoWriter(str(d / "noise.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 25, (96, 80))
    rng = np.random.default_rng(0)
    for _ in range(6):
        w.write(rng.integers(0, 255, (80, 96, 3), np.uint8))
    w.release()
    return d


def _files(out: Path) -> set[str]:
    return {str(p.relative_to(out)) for p in out.rglob("*")}


def _check_outputs(folder: Path, name: str, frames: int, from_video: bool = False) -> dict:
    """The published folder of one input: exactly its files, each readable and consistent."""
    want = {"track.npz", f"{name}.fap", f"{name}.fba", RESULT_FILE} | ({"clone.npz"} if from_video else set())
    assert {p.name for p in folder.iterdir()} == want
    tr = load_track(folder / "track.npz")
    assert tr.n_frames == frames
    fap = read_fap(folder / f"{name}.fap")
    dec = decode((folder / f"{name}.fba").read_bytes())
    assert fap.n_frames == dec.stream.n_frames == frames and not dec.warnings
    res = json.loads((folder / RESULT_FILE).read_text())
    assert res["status"] == "ok" and res["frames"] == frames and res["error"] == ""
    bits = 8 * (folder / f"{name}.fba").stat().st_size
    assert res["bits_per_s"] == pytest.approx(bits / (frames / res["fps"]), rel=1e-9)
    return {"track": tr, "result": res}


def _manifest_csv(out: Path) -> list[dict]:
    import csv
    with open(out / "manifest.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows and tuple(rows[0]) == MANIFEST_COLUMNS
    return rows


# ------------------------------------------------------------------ library
def test_batch_failures_reruns_and_force(client, recordings, broken, default_clone, tmp_path):
    inputs = [str(recordings / "rec0"), str(recordings / "rec1"), str(broken / "garbage.mp4"),
              str(broken / "noise.avi")]
    out = tmp_path / "out"
    jobs = find_jobs(inputs, out)
    assert [j.name for j in jobs] == ["rec0", "rec1", "garbage", "noise"]
    assert jobs[0].calibration.endswith("calib.json") and len(jobs[0].videos) == 2 and jobs[2].calibration is None
    calls = []
    clone = default_clone
    rep = convert_batch(client, jobs, out, ConvertOptions(), clone,
                        on_file=lambda d, t, r: calls.append((d, t, None if r is None else r.status)))
    assert rep.counts == {"ok": 2, "skipped": 0, "failed": 2, "pending": 0}
    assert calls[0] == (0, 4, None) and [c[0] for c in calls] == [0, 1, 2, 3, 4] and rep.workers == 2
    by = {r.file: r for r in rep.results}
    assert [r.file for r in rep.results] == inputs           # input order, each once
    assert "cannot read" in by[inputs[2]].error or "video" in by[inputs[2]].error
    assert "no face" in by[inputs[3]].error
    first = {}
    for job in jobs[:2]:
        got = _check_outputs(Path(job.output), job.name, 10)
        first[job.name] = got["track"].P
        r = by[job.file]
        assert r.status == "ok" and r.clone == "default" and r.frames == 10 and r.fps == 25.0
        assert np.isfinite(r.residual) and 0 < r.residual < 0.1 and r.bits_per_s > 1000 and r.seconds > 0
    assert _files(out) == {"manifest.csv", "manifest.json", "rec0", "rec1",       # nothing of the failures
                           *(f"rec{k}/{f}" for k in (0, 1) for f in ("track.npz", f"rec{k}.fap", f"rec{k}.fba",
                                                                     RESULT_FILE))}
    rows = _manifest_csv(out)
    assert [(r["file"], r["status"]) for r in rows] == [(inputs[0], "ok"), (inputs[1], "ok"), (inputs[2], "failed"),
                                                        (inputs[3], "failed")]
    assert rows[3]["error"] == by[inputs[3]].error and rows[0]["frames"] == "10"
    assert [r["output"] for r in rows] == [jobs[0].output, jobs[1].output, "", ""]   # failed: no folder
    mask = os.umask(0)
    os.umask(mask)
    for job in jobs[:2]:                      # the published folders honour the umask (not mkdtemp's 0700)
        assert Path(job.output).stat().st_mode & 0o777 == 0o777 & ~mask
    assert [r.status for r in read_manifest(out)] == ["ok", "ok", "failed", "failed"]

    # rerun: the converted inputs are skipped (not resubmitted), the failures are tried again
    stamps = lambda: [(Path(j.output) / RESULT_FILE).stat().st_mtime_ns for j in jobs[:2]]  # noqa: E731
    stamp = stamps()
    rep2 = convert_batch(client, jobs, out, ConvertOptions(), clone)
    assert rep2.counts == {"ok": 0, "skipped": 2, "failed": 2, "pending": 0}
    assert stamps() == stamp
    assert rep2.results[0].residual == by[inputs[0]].residual

    # --force redoes one; the new folder replaces the old whole, same track (deterministic)
    rep3 = convert_batch(client, jobs[:1], out, ConvertOptions(force=True), clone)
    assert rep3.counts["ok"] == 1
    np.testing.assert_array_equal(_check_outputs(Path(jobs[0].output), "rec0", 10)["track"].P, first["rec0"])
    assert not (out / STAGING).exists()


def test_worker_killed_mid_batch(client, recordings, default_clone, tmp_path):
    """SIGKILL the worker converting an input while it writes; dask reruns the task elsewhere and the
    input is published once, complete; the killed attempt's staging folder is removed."""
    out = tmp_path / "out"
    jobs = find_jobs([str(recordings / f"rec{k}") for k in range(3)], out)
    pids = set(client.run(os.getpid).values())
    killed = {}

    def kill_first_writer():
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not killed:
            for p in (out / STAGING).glob("*") if (out / STAGING).is_dir() else ():
                m = re.match(r"(rec\d)-(\d+)-", p.name)
                if m and int(m[2]) in pids:           # only our own worker processes
                    os.kill(int(m[2]), signal.SIGKILL)
                    killed.update(name=m[1], pid=int(m[2]))
                    return
            time.sleep(0.02)

    watcher = threading.Thread(target=kill_first_writer, daemon=True)
    watcher.start()
    rep = convert_batch(client, jobs, out, ConvertOptions(), default_clone)
    watcher.join(5)
    assert killed, "no worker was caught writing"
    assert rep.counts == {"ok": 3, "skipped": 0, "failed": 0, "pending": 0}
    assert [r.file for r in rep.results] == [j.file for j in jobs]
    victim = next(r for r in rep.results if r.file.endswith(killed["name"]))
    assert not victim.worker.endswith(f":{killed['pid']}")      # converted again by a live worker
    for j in jobs:
        _check_outputs(Path(j.output), j.name, 10)
    assert sorted(p.name for p in out.iterdir()) == ["manifest.csv", "manifest.json", "rec0", "rec1", "rec2"]
    assert [r["status"] for r in _manifest_csv(out)] == ["ok"] * 3


# ------------------------------------------------------------------ CLI
def test_cli_local_cluster_synthetic(recordings, broken, tmp_path, capsys):
    """The default path: `fapclone convert` starts its own 2-worker LocalCluster; a failing input
    makes exit status 1 with the counts; a rerun starts no cluster and skips everything."""
    out = tmp_path / "conv"
    args = ["convert", str(recordings / "rec2"), str(broken / "garbage.mp4"), "--clone", "default", "--out", str(out),
            "--workers", "2", "--json"]
    assert main(args) == 1
    cap = capsys.readouterr()
    s = json.loads(cap.out)
    assert (s["files"], s["ok"], s["failed"], s["workers"]) == (2, 1, 1, 2) and s["files_per_minute"] > 0
    assert "dask dashboard: http://" in cap.err and "1 of 2 files failed" in cap.err
    assert "garbage.mp4" in cap.err and "Traceback" not in cap.err
    _check_outputs(out / "rec2", "rec2", 10)
    assert main(args[:2] + args[3:]) == 0             # without the failing input: all skipped
    cap = capsys.readouterr()
    s = json.loads(cap.out)
    assert (s["skipped"], s["ok"], s["workers"]) == (1, 0, 0) and "dashboard" not in cap.err


def test_cli_grid_from_video(client, grid, tmp_path, capsys):
    """Two GRID clips, each tracked with its own clone built from it, on the 2-worker cluster
    given by --scheduler."""
    out = tmp_path / "grid"
    clips = [str(grid / "pwij3p.mpg"), str(grid / "bbaf2n.mpg")]
    args = ["convert", *clips, "--clone", "from-video", "--texture-size", "256", "--out", str(out),
            "--scheduler", client.scheduler.address, "--json"]
    assert main(args) == 0
    s = json.loads(capsys.readouterr().out)
    assert (s["ok"], s["failed"], s["workers"]) == (2, 0, 2)
    from render.clone import load
    for clip in clips:
        name = Path(clip).stem
        got = _check_outputs(out / name, name, 75, from_video=True)
        assert load(out / name / "clone.npz").name == name and got["result"]["clone"] == name
        tr = got["track"]
        assert tr.landmark_nme is not None and np.nanmedian(tr.landmark_nme) < 0.03   # landmark-guided, own clone
        assert got["result"]["lost_frames"] == 0
    assert [r["status"] for r in _manifest_csv(out)] == ["ok", "ok"]


def test_cli_clip_without_a_closure_keeps_the_clone_warning(client, grid, tmp_path, capsys):
    """A clip whose lips never close (pwij3p frames 20–41) converts with its own clone, and the
    clone build's warning (the closed posture extrapolated) reaches the job's result and the manifest."""
    clip = tmp_path / "open.mp4"
    cap = cv2.VideoCapture(str(grid / "pwij3p.mpg"))
    frames = [f for ok, f in iter(cap.read, (False, None)) if ok]
    writer = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, frames[0].shape[1::-1])
    for f in frames[20:42]:
        writer.write(f)
    writer.release()
    out = tmp_path / "out"
    assert main(["convert", str(clip), "--clone", "from-video", "--texture-size", "256", "--out", str(out),
                 "--scheduler", client.scheduler.address, "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert (s["ok"], s["failed"]) == (1, 0)
    result = json.loads((out / "open" / RESULT_FILE).read_text())
    assert any("never close" in w for w in result["warnings"]), result["warnings"]


@pytest.mark.parametrize("extra, message", [
    (["--workers", "0"], "argument --workers: must be an integer in 1..1024"),
    (["--fap-quant", "40"], "argument --fap-quant: must be an integer in 0..31"),
    (["--texture-size", "9"], "argument --texture-size"),
    (["--scheduler", "nonsense"], "--scheduler 'nonsense' is not a scheduler address"),
    (["--scheduler", "tcp://127.0.0.1:99999"], "is not a scheduler address (tcp://HOST:PORT, PORT in 1..65535)"),
    (["--workers", "1000"], "--workers 1000 is more than this machine takes: at most"),
    (["--scheduler", "tcp://127.0.0.1:1", "--timeout", "0.3"], "cannot connect to the scheduler"),
    (["--scheduler", "tcp://127.0.0.1:1", "--workers", "2"], "--workers sizes the local cluster: it cannot be used "
                                                             "with a scheduler"),
])
def test_cli_bad_options(recordings, tmp_path, capsys, extra, message):
    out = tmp_path / "never"
    assert main(["convert", str(recordings / "rec0"), "--clone", "default", "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1 and not out.exists()


def test_cli_bad_inputs(recordings, broken, tmp_path, capsys):
    out = tmp_path / "never"
    bad_clone = tmp_path / "clone.npz"
    bad_clone.write_bytes(b"PK\x03\x04 not a zip")
    a_file = tmp_path / "a_file"
    a_file.write_text("keep me")
    rec = str(recordings / "rec0")
    for args, message in [
        ([str(tmp_path / "missing.mp4"), "--clone", "default", "--out", str(out)], "video not found"),
        ([rec, "--clone", "default", "--out", str(rec)], "also an input"),
        ([rec, "--clone", str(bad_clone), "--out", str(out)], "not a readable clone"),
        ([rec, "--clone", "nobody", "--out", str(out)], "unknown speaker"),
        ([str(broken), "--clone", "default", "--out", str(out)], "must be a recording"),
        ([rec, "--clone", "default", "--out", str(a_file)], "is not a folder"),
        (["--clone", "default", "--out", str(out)], "the following arguments are required: VIDEO"),
    ]:
        assert main(["convert", *args]) == 2, args
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err
        assert not out.exists() and a_file.read_text() == "keep me"


def test_find_jobs_layout(tmp_path):
    """OUT/STEM by default; with a root, the inputs' folders mirrored below it (GRID: s1/bbaf2n.mpg
    and s2/bbaf2n.mpg); the same file twice is one job; two inputs that would write one folder are
    refused."""
    for s in ("s1", "s2"):
        (tmp_path / s).mkdir()
        (tmp_path / s / "bbaf2n.mpg").write_bytes(b"x")
    (tmp_path / "s1" / "lbax4n.avi").write_bytes(b"x")
    a, b, c = tmp_path / "s1" / "bbaf2n.mpg", tmp_path / "s2" / "bbaf2n.mpg", tmp_path / "s1" / "lbax4n.avi"
    out = tmp_path / "out"
    assert [j.output for j in find_jobs([a, c, a], out)] == [str(out / "bbaf2n"), str(out / "lbax4n")]
    with pytest.raises(ConvertError, match="root is needed: .* would both write"):
        find_jobs([a, b], out)
    jobs = find_jobs([a, b], out, root=tmp_path)
    assert [Path(j.output).relative_to(out).as_posix() for j in jobs] == ["s1/bbaf2n", "s2/bbaf2n"]
    assert find_jobs([a], out, root=tmp_path)[0].output == jobs[0].output     # whatever comes with it
    with pytest.raises(ConvertError, match="root .* does not hold the input"):
        find_jobs([a], out, root=tmp_path / "s2")
    with pytest.raises(ConvertError, match="no videos"):
        find_jobs([], out)


# ------------------------------------------------------------------ issue 19: never an input lost
def _tree(folder: Path) -> dict:
    out = {}
    for p in sorted(folder.rglob("*")):
        st = p.lstat()
        out[str(p.relative_to(folder))] = (st.st_size, st.st_mtime_ns, p.is_dir())
    return out


def test_cli_refuses_an_output_folder_that_is_or_holds_an_input(recordings, grid, tmp_path, capsys):
    """R3: OUT/NAME equal to an input (a recording, a video without suffix), an input inside OUT/NAME,
    an input inside OUT/.partial (removed at the end) or named like a manifest: exit 2 before any
    work, nothing touched, with or without --force."""
    import shutil
    d = tmp_path / "d"
    shutil.copytree(recordings / "rec0", d / "rec")
    shutil.copy(grid / "bbaf2n.mpg", d / "vid")                        # OUT/vid is the input itself
    (d / "clip").mkdir()
    shutil.copy(grid / "bbaf2n.mpg", d / "clip" / "inner.mpg")
    shutil.copy(grid / "bbaf2n.mpg", d / "clip.mpg")                  # OUT/clip holds clip/inner.mpg
    (d / ".partial").mkdir()
    shutil.copy(grid / "bbaf2n.mpg", d / ".partial" / "x.mpg")
    shutil.copy(grid / "bbaf2n.mpg", d / "manifest.json")
    before = _tree(d)
    for args in ([str(d / "rec")], [str(d / "vid")], [str(d / "clip.mpg"), str(d / "clip" / "inner.mpg")],
                 [str(d / ".partial" / "x.mpg")], [str(d / "manifest.json")]):
        for force in ([], ["--force"]):
            rc = main(["convert", *args, "--clone", "default", "--out", str(d), "--workers", "1", *force])
            err = capsys.readouterr().err
            assert rc == 2, (args, err)
            lines = err.strip().splitlines()
            assert len(lines) == 1 and "choose another output folder" in lines[0], err
            assert _tree(d) == before, args


def test_cli_workers_capped_at_the_inputs(recordings, tmp_path, capsys):
    """R4: --workers 4 with one input starts one worker."""
    out = tmp_path / "o"
    assert main(["convert", str(recordings / "rec1"), "--clone", "default", "--out", str(out), "--workers", "4",
                 "--json", "--quiet"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert (s["workers"], s["ok"]) == (1, 1)


def test_cli_broken_landmarker_is_refused_up_front(broken, tmp_path, capsys):
    """R8: a landmarker model that does not load is exit 2 before any cluster starts, not one
    failure per input."""
    model = tmp_path / "broken.task"
    model.write_bytes(b"PK\x03\x04" + os.urandom(3000))
    out = tmp_path / "o"
    t0 = time.perf_counter()
    rc = main(["convert", str(broken / "noise.avi"), "--clone", "default", "--out", str(out),
               "--landmarker", str(model), "--workers", "1"])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "not a usable face landmarker model" in err, err
    assert not out.exists() and "dashboard" not in err and time.perf_counter() - t0 < 30


# ------------------------------------------------------------------ interruptions (subprocesses)
ROOT = Path(__file__).resolve().parents[1]


def _env() -> dict:
    e = dict(os.environ)
    e["PYTHONPATH"] = str(ROOT) + os.pathsep + e.get("PYTHONPATH", "")
    return e


def _start(args, **kw):
    import subprocess
    import sys
    return subprocess.Popen([sys.executable, "-m", "tracker", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env=_env(), **kw)


def _descendants(pid: int) -> list:
    import psutil
    try:
        return psutil.Process(pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return []


def _wait_for(cond, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return False


def _check_manifest_against_disk(out: Path, inputs: list[str]) -> list[str]:
    """manifest.csv and manifest.json both there and equal; a row is ok exactly when its folder is
    published whole (its result.json readable), pending otherwise; no staging folder, no other
    folder. Returns the statuses."""
    rows = _manifest_csv(out)
    doc = json.loads((out / "manifest.json").read_text())
    assert [r["file"] for r in rows] == inputs == [f["file"] for f in doc["files"]]
    assert [r["status"] for r in rows] == [f["status"] for f in doc["files"]]
    published = set()
    for r in rows:
        folder = out / Path(r["file"]).name
        if r["status"] == "ok":
            assert r["output"] == str(folder)
            _check_outputs(folder, folder.name, 10)
            published.add(folder.name)
        else:
            assert r["status"] == "pending" and r["output"] == "" and not folder.exists(), r
    assert {p.name for p in out.iterdir()} == {"manifest.csv", "manifest.json", *published}
    return [r["status"] for r in rows]


@pytest.mark.slow
@pytest.mark.parametrize("how", ["SIGTERM-driver", "SIGINT-group"])
def test_interrupted_cli_stops_its_workers_then_writes_the_manifest(recordings, tmp_path, how):
    """R5: a signal during a batch: the workers are stopped first (nothing published after the
    manifest: checked 3 s later), the manifest matches the disk, no staging folder, one line on
    stderr (no distributed/nanny noise, no traceback), status 128 + signal; no process left."""
    import shutil
    src = tmp_path / "in"
    inputs = []
    for k in range(4):
        shutil.copytree(recordings / f"rec{k % 3}", src / f"r{k}")
        inputs.append(str(src / f"r{k}"))
    out = tmp_path / "o"
    proc = _start(["convert", *inputs, "--clone", "default", "--out", out, "--workers", "1", "--quiet"],
                  start_new_session=True)
    # interrupt once the first input is published (a batch half done)
    assert _wait_for(lambda: any((out / f"r{k}" / RESULT_FILE).exists() for k in range(4)) or proc.poll() is not None,
                     240), "nothing converted"
    kids = _descendants(proc.pid)
    sig = signal.SIGTERM if how == "SIGTERM-driver" else signal.SIGINT
    if how == "SIGTERM-driver":
        proc.send_signal(sig)
    else:
        os.killpg(proc.pid, sig)
    _, err = proc.communicate(timeout=120)
    err = err.decode()
    assert proc.returncode == 128 + sig, err
    lines = [ln for ln in err.strip().splitlines() if "dask dashboard" not in ln]
    assert lines == [("fapclone: interrupted" if sig == signal.SIGINT else "fapclone: SIGTERM received, stopped")], err
    assert _wait_for(lambda: not any(k.is_running() and k.status() != "zombie" for k in kids), 20), "workers left"
    first = _check_manifest_against_disk(out, inputs)
    time.sleep(3)                                 # nothing published after the manifest
    assert _check_manifest_against_disk(out, inputs) == first
    assert "ok" in first and "pending" in first, first


@pytest.mark.slow
def test_no_worker_outlives_a_killed_driver(recordings, tmp_path):
    """R4: SIGKILL of the driver (what the out-of-memory killer does): its workers die too."""
    import psutil
    out = tmp_path / "o"
    proc = _start(["convert", str(recordings / "rec0"), str(recordings / "rec1"), "--clone", "default", "--out", out,
                   "--workers", "2", "--quiet"], start_new_session=True)
    try:
        assert _wait_for(lambda: (out / STAGING).is_dir() or proc.poll() is not None, 240)
        kids = _descendants(proc.pid)
        assert proc.poll() is None and len(kids) >= 2, kids        # the worker processes
        proc.kill()
        proc.wait(30)

        def gone():
            return all(not k.is_running() or k.status() == psutil.STATUS_ZOMBIE for k in kids)
        assert _wait_for(gone, 20), [k for k in kids if k.is_running()]
    finally:
        for k in _descendants(proc.pid):
            k.kill()
