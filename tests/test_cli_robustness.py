"""The CLI's promise under hostile input (issue 12; docs/reliability.md).

Every case below is a representative of one root cause, across the commands. A refused case must
give exit status 2, exactly one line on stderr (ours, never a traceback or a native library's
message), nothing on stdout, and no new or changed file where the command writes. Interrupted
cases must leave no temporary file and publish all of a result or nothing.

Most cases run in-process (`tracker.cli.main`, stderr read at the descriptor level with capfd, so
native messages would show); signals, closed pipes and full disks run `python -m tracker` in a
subprocess (full disks in a tiny tmpfs of a private mount namespace).
"""
from __future__ import annotations

import json
import os
import random
import shutil
import signal
import socket
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from tracker.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[1]
W, H = 64, 48           # tiny recordings keep the suite fast


# ----------------------------------------------------------------- helpers
def snapshot(folder: Path) -> dict:
    """relative path → (size, mtime_ns, mode) of everything under `folder` (hidden files too)."""
    out = {}
    for root, dirs, files in os.walk(folder):
        for name in dirs + files:
            p = Path(root) / name
            st = os.lstat(p)
            out[str(p.relative_to(folder))] = (st.st_size, st.st_mtime_ns, st.st_mode)
    return out


def partials(folder: Path) -> list[str]:
    """Temporary files or staging folders left anywhere under `folder`."""
    return [str(p) for p in folder.rglob("*") if ".partial" in p.name or ".fapclone-probe" in p.name]


def visible_lines(text: str) -> list[str]:
    """The lines a terminal shows: a progress bar redrawn with carriage returns and cleared at the
    end (tqdm, leave=False) leaves nothing."""
    out = []
    for line in text.split("\n"):
        seg = line.split("\r")[-1].strip()
        if seg:
            out.append(seg)
    return out


def cli(capfd, *args) -> tuple[int, str, str]:
    capfd.readouterr()
    rc = main([str(a) for a in args])
    out, err = capfd.readouterr()
    return rc, out, err


def assert_refused(rc, out, err, contains: str | None = None):
    lines = visible_lines(err)
    assert rc == 2, (rc, err)
    assert len(lines) == 1, err
    assert lines[0].startswith("fapclone"), err
    assert "Traceback" not in err and out == "", (out, err)
    if contains is not None:
        assert contains in lines[0], lines[0]


def refused(capfd, where: Path, *args, contains: str | None = None) -> str:
    """Run a command that must be refused; checks the promise and that `where` is unchanged."""
    before = snapshot(where)
    rc, out, err = cli(capfd, *args)
    assert_refused(rc, out, err, contains)
    assert snapshot(where) == before, "files created or changed"
    return err.strip()


def env() -> dict:
    e = dict(os.environ)
    e["PYTHONPATH"] = str(ROOT) + os.pathsep + e.get("PYTHONPATH", "")
    return e


def _text(p: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    """stdout/stderr decoded without newline translation (a progress bar's '\r' stays '\r')."""
    p.stdout = p.stdout.decode("utf-8", "replace") if isinstance(p.stdout, bytes) else p.stdout
    p.stderr = p.stderr.decode("utf-8", "replace") if isinstance(p.stderr, bytes) else p.stderr
    return p


def run_sub(args, **kw) -> subprocess.CompletedProcess:
    return _text(subprocess.run([sys.executable, "-m", "tracker", *map(str, args)], capture_output=True,
                                env=kw.pop("env", env()), cwd=kw.pop("cwd", None), timeout=kw.pop("timeout", 120),
                                **kw))


# ---------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """A tiny recording (64x48, 5 frames), its FAP stream (.fap, .fba) and a track file."""
    from tracker.tracking.track import save_track

    d = tmp_path_factory.mktemp("robust")
    assert main(["synth", "--seconds", "0.2", "--width", str(W), "--height", str(H), "--out", str(d / "rec")]) == 0
    assert main(["fap", "from-params", str(d / "rec" / "groundtruth.npz"), "--clone", "default",
                 "-o", str(d / "s.fap")]) == 0
    assert main(["fap", "encode", str(d / "s.fap"), "-o", str(d / "s.fba")]) == 0
    gt = np.load(d / "rec" / "groundtruth.npz")
    F = len(gt["P"])
    save_track(d / "track.npz", {"P": gt["P"], "rotation": gt["rotation"], "translation": gt["translation"],
                                 "residual": np.zeros(F), "iterations": np.ones(F), "status": np.zeros(F),
                                 "fps": 25.0, "clone": "default"})
    (d / "afile").write_text("a file, not a folder\n")
    (d / "adir").mkdir()
    return d


@pytest.fixture
def out(tmp_path):
    """An empty folder the refused commands may not touch."""
    return tmp_path


def unshare_ok() -> str | None:
    """None when a private mount namespace with a tmpfs can be made here, else the reason."""
    if shutil.which("unshare") is None:
        return "unshare not installed"
    r = subprocess.run(["unshare", "-m", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt && true"],
                       capture_output=True, text=True)
    return None if r.returncode == 0 else f"no private mount namespace: {r.stderr.strip()[:200]}"


def full_disk(tmp_path: Path, args: list, preexisting: dict | None = None, size: str = "192k"):
    """Run `python -m tracker ARGS` with {full} in ARGS replaced by a tmpfs of `size` filled up
    (after writing `preexisting` name → bytes into it). Returns (CompletedProcess, listing of the
    tmpfs after the command: name → bytes of the preexisting files, size of the others)."""
    reason = unshare_ok()
    if reason:
        print(f"full-disk case skipped: {reason}")
        pytest.skip(reason)
    mnt = tmp_path / "full"
    mnt.mkdir()
    seed = tmp_path / "seed"
    seed.mkdir()
    for k, v in (preexisting or {}).items():
        (seed / k).write_bytes(v)
    listing = tmp_path / "listing.json"
    lister = (f"import os, json; d={str(mnt)!r}; json.dump({{n: (open(os.path.join(d, n), 'rb').read().hex() "
              f"if n in {list(preexisting or {})!r} else os.path.getsize(os.path.join(d, n))) "
              f"for n in os.listdir(d) if n != 'fill'}}, open({str(listing)!r}, 'w'))")
    script = (f'mount -t tmpfs -o size={size} tmpfs "{mnt}" && cp -a "{seed}/." "{mnt}/" && '
              f'(dd if=/dev/zero of="{mnt}/fill" bs=4k 2>/dev/null; true) && '
              f'"$@"; rc=$?; "{sys.executable}" -c "$LISTER"; exit $rc')
    cmd = [str(a).replace("{full}", str(mnt)) for a in args]
    e = env()
    e["LISTER"] = lister
    r = _text(subprocess.run(["unshare", "-m", "sh", "-c", script, "sh", sys.executable, "-m", "tracker", *cmd],
                             capture_output=True, env=e, timeout=180))
    found = json.loads(listing.read_text())
    return r, {k: (bytes.fromhex(v) if k in (preexisting or {}) else v) for k, v in found.items()}


def one_line_error(r: subprocess.CompletedProcess, contains: str | None = None):
    lines = visible_lines(r.stderr)
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert len(lines) == 1 and lines[0].startswith("fapclone") and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert r.stdout == ""
    if contains:
        assert contains in lines[0], lines[0]


# ===================================================== 1. output-side OSErrors
OUTPUT_COMMANDS = [   # (name, argv builder: (work, target) → argv); the target is a file path
    ("fap decode", lambda w, t: ["fap", "decode", w / "s.fba", "-o", t]),
    ("fap encode", lambda w, t: ["fap", "encode", w / "s.fap", "-o", t]),
    ("fap from-params", lambda w, t: ["fap", "from-params", w / "rec" / "groundtruth.npz", "--clone", "default", "-o", t]),
    ("fap interpret -o", lambda w, t: ["fap", "interpret", w / "s.fap", "--clone", "default", "-o", t]),
    ("fap interpret --params", lambda w, t: ["fap", "interpret", w / "s.fap", "--clone", "default",
                                              "-o", t.parent.parent / "i_ok.fap", "--params", t]),
    ("clone export .obj", lambda w, t: ["clone", "export", "default", "-o", t.with_suffix(".obj")]),
    ("clone capture", lambda w, t: ["clone", "capture", "default", "-o", t.with_suffix(".npz")]),
    ("track -o", lambda w, t: ["track", "--calib", w / "rec" / "calib.json", "--video", w / "rec" / "view0.mp4",
                               "--video", w / "rec" / "view1.mp4", "-o", t.with_suffix(".npz")]),
    ("track --csv", lambda w, t: ["track", "--calib", w / "rec" / "calib.json", "--video", w / "rec" / "view0.mp4",
                                  "--video", w / "rec" / "view1.mp4", "-o", t.parent.parent / "t_ok.npz",
                                  "--csv", t.with_suffix(".csv")]),
    ("overlay", lambda w, t: ["overlay", "--calib", w / "rec" / "calib.json", "--video", w / "rec" / "view0.mp4",
                              "--video", w / "rec" / "view1.mp4", "--track", w / "track.npz", "-o", t.with_suffix(".mp4")]),
    ("play", lambda w, t: ["play", "--params", w / "track.npz", "--width", W, "--height", H, "-o", t.with_suffix(".mp4")]),
    ("calibrate convert", lambda w, t: ["calibrate", "convert", w / "rec" / "calib.json", t.with_suffix(".yml")]),
    ("calibrate board", lambda w, t: ["calibrate", "board", "--board", "chessboard:4x3:10", "--dpi", "50",
                                      "-o", t.with_suffix(".png")]),
    ("synth --out", lambda w, t: ["synth", "--seconds", "0.1", "--width", W, "--height", H, "--out", t]),
    ("experiment --out", lambda w, t: ["experiment", "cross-clone", "--seconds", "1", "--out", t]),
    ("demo --out", lambda w, t: ["demo", "--seconds", "0.2", "--out", t]),
    ("bench track --keep", lambda w, t: ["bench", "track", "--seconds", "0.2", "--width", W, "--height", H,
                                         "--keep", t]),
]


@pytest.mark.parametrize("name,argv", OUTPUT_COMMANDS, ids=[c[0] for c in OUTPUT_COMMANDS])
def test_output_under_a_file(work, out, capfd, name, argv):
    """Parent is a file (as root, the stand-in for a read-only folder): every command refuses up
    front, one line naming the path."""
    (out / "sub").mkdir()
    blocker = out / "sub" / "afile"
    blocker.write_text("x")
    refused(capfd, out, *argv(work, blocker / "x.fap"), contains="cannot write")


FILE_OUTPUT_COMMANDS = [c for c in OUTPUT_COMMANDS if "--out" not in c[0] and "--keep" not in c[0]
                        and "interpret --params" not in c[0] and "--csv" not in c[0]]


@pytest.mark.parametrize("name,argv", FILE_OUTPUT_COMMANDS, ids=[c[0] for c in FILE_OUTPUT_COMMANDS])
def test_output_is_a_folder(work, out, capfd, name, argv):
    target = argv(work, out / "sub" / "x.fap")[-1]
    Path(target).mkdir(parents=True)
    (Path(target) / "keep.txt").write_text("precious")
    refused(capfd, out, *argv(work, out / "sub" / "x.fap"), contains="it is a folder")


def test_output_folder_is_a_file(work, out, capfd):
    (out / "r").write_text("x")
    refused(capfd, out, "synth", "--seconds", "0.1", "--width", W, "--height", H, "--out", out / "r",
            contains="not a folder")


def test_name_too_long(work, out, capfd):
    refused(capfd, out, "fap", "decode", work / "s.fba", "-o", out / ("x" * 300 + ".fap"), contains="too long")
    err = refused(capfd, out, "clone", "info", "x" * 5000, contains="too long")
    assert len(err) < 300                                 # the name is shortened in the message


def test_closed_descriptor(work, out, capfd):
    fd = 1000 + random.randrange(1000)
    refused(capfd, out, "fap", "decode", work / "s.fba", "-o", f"/dev/fd/{fd}", contains="not an open file descriptor")


def test_immutable_folder(work, out, capfd):
    """A read-only folder that stops root too: chattr +i (skipped where the file system has no
    immutable flag)."""
    ro = out / "ro"
    ro.mkdir()
    (ro / "old.fap").write_text("old")
    if subprocess.run(["chattr", "+i", str(ro)], capture_output=True).returncode != 0:
        pytest.skip("chattr +i not supported here")
    try:
        refused(capfd, out, "fap", "decode", work / "s.fba", "-o", ro / "x.fap", contains="not permitted")
        refused(capfd, out, "fap", "decode", work / "s.fba", "-o", ro / "old.fap", contains="not permitted")
        refused(capfd, out, "synth", "--seconds", "0.1", "--width", W, "--height", H, "--out", ro / "r",
                contains="not permitted")
    finally:
        subprocess.run(["chattr", "-i", str(ro)])


# ---- full disk (tmpfs in a private mount namespace)
def test_full_disk_small_file_keeps_the_old_one(work, tmp_path):
    r, found = full_disk(tmp_path, ["fap", "decode", work / "s.fba", "-o", "{full}/x.fap"],
                         preexisting={"x.fap": b"old contents\n"})
    one_line_error(r, "no space left")
    assert found == {"x.fap": b"old contents\n"}


def test_full_disk_synth_publishes_no_video(work, tmp_path):
    """OpenCV's writer fails silently on a full disk: the check on close refuses the videos."""
    r, found = full_disk(tmp_path, ["synth", "--seconds", "0.2", "--width", W, "--height", H, "--out", "{full}/r"],
                         size="64k")
    one_line_error(r, "no space left")
    assert found == {}


def test_full_disk_track_and_csv(work, tmp_path):
    r, found = full_disk(tmp_path, ["track", "--calib", work / "rec" / "calib.json", "--video", work / "rec" / "view0.mp4",
                                    "--video", work / "rec" / "view1.mp4", "-o", "{full}/t.npz", "--csv", "{full}/t.csv"])
    one_line_error(r, "no space left")
    assert found == {}


def test_full_disk_second_file_of_interpret(work, tmp_path):
    """The .fap goes to a good disk, the P file to a full one: neither is published."""
    r, found = full_disk(tmp_path, ["fap", "interpret", work / "s.fap", "--clone", "default",
                                    "-o", tmp_path / "i.fap", "--params", "{full}/p.npz"])
    one_line_error(r, "no space left")
    assert found == {} and not (tmp_path / "i.fap").exists()


# ============================================== special files, inputs as outputs
def test_dev_null_is_written_through(work, capfd):
    before = os.stat("/dev/null")
    rc, out, err = cli(capfd, "fap", "decode", work / "s.fba", "-o", "/dev/null")
    after = os.stat("/dev/null")
    assert rc == 0 and err == ""
    assert stat.S_ISCHR(after.st_mode) and after.st_rdev == before.st_rdev and after.st_ino == before.st_ino


def test_fifo_is_written_through(work, tmp_path, capfd):
    fifo = tmp_path / "pipe.fap"
    os.mkfifo(fifo)
    got = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_bytes()))
    reader.start()
    rc, _, err = cli(capfd, "fap", "decode", work / "s.fba", "-o", fifo)
    reader.join(10)
    assert rc == 0 and err == ""
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)
    assert main(["fap", "decode", str(work / "s.fba"), "-o", str(tmp_path / "plain.fap")]) == 0
    assert got and got[0] == (tmp_path / "plain.fap").read_bytes()


def test_socket_is_refused(work, out, capfd):
    s = socket.socket(socket.AF_UNIX)
    s.bind(str(out / "sock.fap"))
    try:
        refused(capfd, out, "fap", "decode", work / "s.fba", "-o", out / "sock.fap", contains="not a regular file")
    finally:
        s.close()


def test_symlink_is_kept(work, tmp_path, capfd):
    real = tmp_path / "real.fap"
    real.write_text("old")
    link = tmp_path / "link.fap"
    link.symlink_to(real)
    rc, _, err = cli(capfd, "fap", "decode", work / "s.fba", "-o", link)
    assert rc == 0 and link.is_symlink() and real.read_text().startswith("2.1")


@pytest.mark.parametrize("case", ["decode", "convert", "track-video", "track-two-outputs", "interpret-two-outputs"])
def test_output_equal_to_input(work, tmp_path, capfd, case):
    for f in ("s.fba", "s.fap"):
        shutil.copy(work / f, tmp_path / f)
    shutil.copytree(work / "rec", tmp_path / "rec")
    rec = tmp_path / "rec"
    argv = {
        "decode": ["fap", "decode", tmp_path / "s.fba", "-o", tmp_path / "s.fba"],
        "convert": ["calibrate", "convert", rec / "calib.json", rec / "calib.json"],
        "track-video": ["track", "--calib", rec / "calib.json", "--video", rec / "view0.mp4",
                        "--video", rec / "view1.mp4", "-o", rec / "view0.mp4"],
        "track-two-outputs": ["track", "--calib", rec / "calib.json", "--video", rec / "view0.mp4",
                              "--video", rec / "view1.mp4", "-o", tmp_path / "t.npz", "--csv", tmp_path / "t.npz"],
        "interpret-two-outputs": ["fap", "interpret", tmp_path / "s.fap", "--clone", "default",
                                  "-o", tmp_path / "x", "--params", tmp_path / "x"],
    }[case]
    refused(capfd, tmp_path, *argv)


# ================================================ 2. signals, pipes (subprocesses)
def handlers_installed(pid: int) -> bool:
    """True once the process catches SIGTERM (the CLI boundary is in place)."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    for line in text.splitlines():
        if line.startswith("SigCgt:"):
            return bool(int(line.split()[1], 16) >> (signal.SIGTERM - 1) & 1)
    return False


def interrupt_at_random(args, sig, cwd: Path, expected_s: float, rng: random.Random):
    """Start the command, wait until the boundary catches signals, send `sig` after a random delay
    in [0, expected_s]; returns (returncode, stderr, delay)."""
    errf = open(cwd / "stderr.txt", "w+", newline="")
    e = env()
    e["FAPCLONE_NATIVE_LOG"] = str(cwd.parent / f"{cwd.name}-native.log")   # kept for a post-mortem
    p = subprocess.Popen([sys.executable, "-m", "tracker", *map(str, args)], stdout=subprocess.DEVNULL,
                         stderr=errf, env=e, cwd=cwd)
    t0 = time.monotonic()
    while not handlers_installed(p.pid) and p.poll() is None and time.monotonic() - t0 < 60:
        time.sleep(0.01)
    delay = rng.uniform(0, expected_s)
    time.sleep(delay)
    if p.poll() is None:
        p.send_signal(sig)
    rc = p.wait(120)
    errf.seek(0)
    return rc, errf.read(), delay


SIGNAL_CASES = [("synth", signal.SIGINT, 0), ("synth", signal.SIGTERM, 1), ("synth", signal.SIGTERM, 2),
                ("track", signal.SIGINT, 3), ("track", signal.SIGTERM, 4)]


@pytest.mark.parametrize("command,sig,seed", SIGNAL_CASES, ids=[f"{c}-{s.name}-{n}" for c, s, n in SIGNAL_CASES])
def test_signal_at_a_random_moment(work, tmp_path, command, sig, seed):
    rng = random.Random(1000 + seed)
    if command == "synth":
        args = ["synth", "--seconds", "1", "--width", W, "--height", H, "--out", "r"]
        files, expected = {"view0.mp4", "view1.mp4", "calib.json", "groundtruth.npz"}, 3.0
        folder = tmp_path / "r"
    else:
        args = ["track", "--calib", work / "rec" / "calib.json", "--video", work / "rec" / "view0.mp4",
                "--video", work / "rec" / "view1.mp4", "-o", "out/t.npz", "--csv", "out/t.csv", "--quiet"]
        files, expected = {"t.npz", "t.csv"}, 6.0
        folder = tmp_path / "out"
    rc, err, delay = interrupt_at_random(args, sig, tmp_path, expected, rng)
    print(f"{command} {sig.name} after {delay:.2f} s: rc {rc}")
    native = tmp_path.parent / f"{tmp_path.name}-native.log"
    if rc not in (0, 128 + sig) and native.exists():
        print(native.read_text()[-4000:])
    assert "Traceback" not in err and "Exception ignored" not in err, err[-2000:]
    assert partials(tmp_path) == []
    present = set(os.listdir(folder)) if folder.exists() else set()
    if rc == 0 or (rc == -sig and present == files):     # finished before the signal: all published
        assert present == files                          # (-sig: it came during interpreter shutdown,
                                                         # after the CLI returned, and killed it there)
    else:
        assert rc == 128 + sig, (rc, err[-2000:])
        assert present == set(), present                 # nothing published
        assert visible_lines(err)[-1].startswith("fapclone: "), err[-500:]


@pytest.mark.parametrize("unbuffered", [False, True], ids=["buffered", "unbuffered"])
@pytest.mark.parametrize("case", ["clone-info", "fap-info", "decode-json"])
def test_closed_pipe(work, tmp_path, case, unbuffered):
    """The reader went away (`| head -1`, `| true`): quiet, status 141, files still published."""
    args = {"clone-info": ["clone", "info", "default", "--json"],
            "fap-info": ["fap", "info", "--json", work / "s.fap"],
            "decode-json": ["fap", "decode", work / "s.fba", "-o", tmp_path / "d.fap", "--json"]}[case]
    e = env()
    if unbuffered:
        e["PYTHONUNBUFFERED"] = "1"
    r, w = os.pipe()
    os.close(r)                                          # nobody will ever read
    p = subprocess.run([sys.executable, "-m", "tracker", *map(str, args)], stdout=w, stderr=subprocess.PIPE,
                       text=True, env=e, timeout=120)
    os.close(w)
    assert p.returncode == 141 and p.stderr == "", (p.returncode, p.stderr)
    if case == "decode-json":
        assert (tmp_path / "d.fap").read_text().startswith("2.1")


def test_closed_stdout(work, tmp_path):
    p = subprocess.run(f'"{sys.executable}" -m tracker fap info --json "{work / "s.fap"}" >&-', shell=True,
                       capture_output=True, text=True, env=env(), timeout=120)
    assert p.returncode == 141 and p.stderr == "", (p.returncode, p.stderr)


# ===================================================== 3. third-party noise
def test_truncated_mp4_is_our_line(work, tmp_path, capfd):
    bad = tmp_path / "bad.mp4"
    bad.write_bytes((work / "rec" / "view0.mp4").read_bytes()[:300])
    err = refused(capfd, tmp_path, "track", "--calib", work / "rec" / "calib.json", "--video", bad,
                  "--video", work / "rec" / "view1.mp4", "-o", tmp_path / "t.npz", contains="cannot read video")
    assert "moov atom not found" in err                  # FFmpeg's reason, inside our one line


def test_truncated_jpegs_are_counted_warnings(shared_data, tmp_path, capfd):
    src = shared_data / "calib" / "opencv_stereo"
    for f in sorted(src.glob("left0*.jpg"))[:5] + sorted(src.glob("right0*.jpg"))[:5]:
        shutil.copy(f, tmp_path / f.name)
    for f in ("left01.jpg", "right02.jpg"):
        (tmp_path / f).write_bytes((tmp_path / f).read_bytes()[:15000])
    rc, out, err = cli(capfd, "calibrate", "--board", "chessboard:9x6:25", "--view", tmp_path / "left*.jpg",
                       "--view", tmp_path / "right*.jpg", "-o", tmp_path / "c.json", "--json")
    assert rc == 0 and "Premature end" not in err.replace("(Premature end of JPEG file)", "")
    assert all(line.startswith("fapclone: warning: ") for line in visible_lines(err)), err
    assert err.count("damaged") == 2
    assert json.loads(out)["output"] == str(tmp_path / "c.json")


def test_numpy_warnings_are_one_counted_line(capfd):
    """numpy's RuntimeWarnings are counted into one line at the end of a successful command."""
    import tracker.cli as cli_module

    def noisy(args):
        np.float64(1e308) * 10                           # overflow
        np.log(np.zeros(3))                              # divide by zero
        print("report")
        return 0

    parser = cli_module.build_parser
    try:
        cli_module.build_parser = lambda: _with_command(parser(), noisy)
        rc, out, err = cli(capfd, "noisy")
    finally:
        cli_module.build_parser = parser
    assert rc == 0 and out == "report\n"
    lines = visible_lines(err)
    assert len(lines) == 1 and lines[0].startswith("fapclone: warning: 2 numerical warnings"), err


def _with_command(parser, func):
    sub = next(a for a in parser._actions if a.dest == "command")
    sub.add_parser("noisy").set_defaults(func=func)
    return parser


# ================================================= 4. values read from files
def npz(path: Path, **arrays) -> Path:
    np.savez(path, **arrays)
    return path


def P6(n=5):
    return np.zeros((n, 6))


BAD_PARAMS = {
    "fps (2,)": dict(P=P6(), fps=np.array([25.0, 30.0])),
    "fps (0,)": dict(P=P6(), fps=np.zeros(0)),
    "fps string": dict(P=P6(), fps=np.array("fast")),
    "fps nan": dict(P=P6(), fps=np.array(np.nan)),
    "P 3-D": dict(P=np.zeros((5, 6, 2))),
    "P strings": dict(P=np.array([["a"] * 6] * 5)),
    "P complex": dict(P=np.zeros((5, 6)) + 1j),
    "P empty": dict(P=np.zeros((0, 6))),
    "P wrong width": dict(P=np.zeros((5, 4))),
    "P inf": dict(P=np.full((5, 6), np.inf)),
    "P 1e200": dict(P=np.full((5, 6), 1e200)),
    "rotation 1e200": dict(P=P6(), rotation=np.full((5, 3), 1e200), pose=np.full((5, 3), 1e200)),
}


@pytest.mark.parametrize("command,case", [(c, k) for c in ("play", "from-params") for k in BAD_PARAMS
                                          if not (c == "from-params" and k == "P 1e200")])   # clamped: below
def test_bad_parameter_files(tmp_path, capfd, command, case):
    f = npz(tmp_path / "p.npz", **BAD_PARAMS[case])
    o = tmp_path / "o"
    o.mkdir()
    argv = (["play", "--params", f, "--width", W, "--height", H, "-o", o / "x.mp4"] if command == "play" else
            ["fap", "from-params", f, "--clone", "default", "-o", o / "x.fap"])
    refused(capfd, o, *argv)


def write_empty_fap(path: Path) -> Path:
    path.write_text("2.1 empty 25 0\n")
    return path


@pytest.mark.parametrize("command", ["interpret", "play"])
def test_empty_fap(tmp_path, capfd, command):
    f = write_empty_fap(tmp_path / "e.fap")
    o = tmp_path / "o"
    o.mkdir()
    argv = (["fap", "interpret", f, "--clone", "default", "-o", o / "x.fap"] if command == "interpret" else
            ["play", "--params", f, "--width", W, "--height", H, "-o", o / "x.mp4"])
    refused(capfd, o, *argv, contains="no frames")


def test_ict_file_without_its_keys(work, out, capfd):
    refused(capfd, out, "clone", "capture", "ict", "--ict-file", work / "track.npz", "-o", out / "c.npz",
            contains="not an ICT FaceKit file")


def test_deeply_nested_calibration(work, tmp_path, capfd):
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    o = tmp_path / "o"
    o.mkdir()
    refused(capfd, o, "calibrate", "convert", deep, o / "c.json", contains="nested too deeply")
    refused(capfd, o, "track", "--calib", deep, "--video", work / "rec" / "view0.mp4", "-o", o / "t.npz",
            contains="nested too deeply")


def test_absurd_focal_length(work, tmp_path, capfd):
    doc = json.loads((work / "rec" / "calib.json").read_text())
    doc["views"][0]["K"][0][0] = 1e300
    f = tmp_path / "c.json"
    f.write_text(json.dumps(doc))
    o = tmp_path / "o"
    o.mkdir()
    refused(capfd, o, "calibrate", "convert", f, o / "c.yml", contains="focal")


# ================================================= 5. numbers on the command line
BAD_NUMBERS = {
    "synth --seed -5": lambda w, o: ["synth", "--seed", "-5", "--out", o / "r"],
    "synth --seconds 1e12": lambda w, o: ["synth", "--seconds", "1e12", "--out", o / "r"],
    "synth --blur 1e9": lambda w, o: ["synth", "--blur", "1e9", "--out", o / "r"],
    "synth --fps nan": lambda w, o: ["synth", "--fps", "nan", "--out", o / "r"],
    "synth --width 1e6": lambda w, o: ["synth", "--width", "1000000", "--out", o / "r"],
    "play --fps 0": lambda w, o: ["play", "--params", w / "track.npz", "--fps", "0", "-o", o / "x.mp4"],
    "play --fps nan": lambda w, o: ["play", "--params", w / "track.npz", "--fps", "nan", "-o", o / "x.mp4"],
    "from-params --fps inf": lambda w, o: ["fap", "from-params", w / "rec" / "groundtruth.npz", "--clone", "default",
                                           "--fps", "inf", "-o", o / "x.fap"],
    "overlay --alpha nan": lambda w, o: ["overlay", "--calib", w / "rec" / "calib.json", "--video", w / "rec" / "view0.mp4",
                                         "--track", w / "track.npz", "--alpha", "nan", "-o", o / "x.mp4"],
    "overlay --alpha -5": lambda w, o: ["overlay", "--calib", w / "rec" / "calib.json", "--video", w / "rec" / "view0.mp4",
                                        "--track", w / "track.npz", "--alpha", "-5", "-o", o / "x.mp4"],
    "calibrate --reject nan": lambda w, o: ["calibrate", "--board", "chessboard:9x6:25", "--view", "x*.jpg",
                                            "--reject", "nan", "-o", o / "c.json"],
    "calibrate --subpix -3": lambda w, o: ["calibrate", "--board", "chessboard:9x6:25", "--view", "x*.jpg",
                                           "--subpix", "-3", "-o", o / "c.json"],
    "calibrate board --dpi 1e9": lambda w, o: ["calibrate", "board", "--board", "chessboard:9x6:25", "--dpi", "1e9",
                                               "-o", o / "b.png"],
    "calibrate board huge": lambda w, o: ["calibrate", "board", "--board", "chessboard:900x600:25", "--dpi", "2400",
                                          "-o", o / "b.png"],
    "track --levels 0": lambda w, o: ["track", "--calib", w / "rec" / "calib.json", "--video", w / "rec" / "view0.mp4",
                                      "--levels", "0", "-o", o / "t.npz"],
    "track --iterations 1e9": lambda w, o: ["track", "--calib", w / "rec" / "calib.json", "--video", w / "rec" / "view0.mp4",
                                            "--iterations", "0,2,1000000000", "-o", o / "t.npz"],
    "track --init-pose nan": lambda w, o: ["track", "--calib", w / "rec" / "calib.json", "--video", w / "rec" / "view0.mp4",
                                           "--init-pose", "nan,0,0,0,0,0", "-o", o / "t.npz"],
    "encode --quant 99": lambda w, o: ["fap", "encode", w / "s.fap", "--quant", "99", "-o", o / "x.fba"],
    "encode --intra-period -1": lambda w, o: ["fap", "encode", w / "s.fap", "--intra-period", "-1", "-o", o / "x.fba"],
    "experiment --quants 0-99": lambda w, o: ["experiment", "rate-distortion", "--quants", "0-99", "--out", o],
    "experiment --seconds nan": lambda w, o: ["experiment", "rate-distortion", "--seconds", "nan", "--out", o],
    "demo --seconds 1e9": lambda w, o: ["demo", "--seconds", "1e9", "--out", o / "d"],
    "export --params count": lambda w, o: ["clone", "export", "default", "--params", "1", "2", "-o", o / "x.ply"],
    "export --params 1e300": lambda w, o: ["clone", "export", "default", "--params", *["1e300"] * 6, "-o", o / "x.ply"],
    "bench render --iterations -1": lambda w, o: ["bench", "render", "--iterations", "-1"],
    "blackout garbage": lambda w, o: ["synth", "--blackout", "-3:x", "--out", o / "r"],
}


@pytest.mark.parametrize("case", list(BAD_NUMBERS), ids=list(BAD_NUMBERS))
def test_bad_numbers(work, out, capfd, case):
    refused(capfd, out, *BAD_NUMBERS[case](work, out))


def test_solver_help_states_the_defaults(capfd):
    """`--levels` once said "default 2" when the default was 3: the help is checked against FitOptions."""
    from tracker.cli.track import HELP_DEFAULTS
    from tracker.tracking.fit import FitOptions
    base = FitOptions()
    assert HELP_DEFAULTS == {"levels": str(base.levels), "iterations": ",".join(map(str, base.iterations)),
                             "stride": ",".join(map(str, base.stride))}
    with pytest.raises(SystemExit):
        build_parser().parse_args(["track", "--help"])
    assert f"(default {base.levels})" in " ".join(capfd.readouterr().out.split())


def test_duplicate_quants_cost_one_run(tmp_path, capfd):
    """20,000 copies of one fap_quant are measured once (cost proportional to the real work)."""
    rc, out, err = cli(capfd, "experiment", "rate-distortion", "--seconds", "2", "--quants", ",".join(["5"] * 20000),
                       "--out", tmp_path, "--json")
    assert rc == 0, err
    assert json.loads(out)["curves"]["reference"]["fap_quant"] == [5]


def test_every_output_argument_is_checked_and_every_number_validated():
    """Convention for new commands: outputs use output_path/output_folder (checked before the work)
    and numbers the shared validators (no bare int/float)."""
    from tracker.cli.util import output_folder, output_path

    import argparse

    def walk(parser, name):
        for a in parser._actions:
            if isinstance(a, argparse._SubParsersAction):
                for sub_name, sub in a.choices.items():
                    yield from walk(sub, f"{name} {sub_name}")
            else:
                yield name, a
    bad = []
    for name, a in walk(build_parser(), "fapclone"):
        outputish = a.dest in ("output", "out", "csv", "keep") or (a.dest == "params" and "interpret" in name)
        if outputish and a.type not in (output_path, output_folder):
            bad.append(f"{name} {a.dest}: not an output type")
        if a.type in (int, float) and not a.choices:
            bad.append(f"{name} {a.dest}: bare {a.type.__name__}")
    assert bad == []


# ========================================== 6. FAP bounds (tracker/fap/ work, issue 12 parts 3-4)
def test_fap_frame_number_2_31(tmp_path, capfd):
    f = tmp_path / "big.fap"
    mask = " ".join(["0"] * 2 + ["1"] + ["0"] * 65)
    f.write_text(f"2.1 big 25 {2 ** 31}\n{mask}\n0 10\n{mask}\n{2 ** 31 - 1} 10\n")
    p = run_sub(["fap", "encode", f, "-o", tmp_path / "big.fba"], timeout=5)     # used to hang
    assert p.returncode in (0, 2) and "Traceback" not in p.stderr and len(visible_lines(p.stderr)) <= 1


def test_from_params_1e30(tmp_path, capfd):
    f = npz(tmp_path / "p.npz", P=np.full((3, 6), 1e30))
    rc, out, err = cli(capfd, "fap", "from-params", f, "--clone", "default", "-o", tmp_path / "x.fap")
    if rc == 0:                        # clamped: the file must read back
        assert main(["fap", "info", str(tmp_path / "x.fap")]) == 0
    else:
        assert_refused(rc, out, err)


# ========================================================= 7. the library API
def test_outputs_all_or_nothing(tmp_path):
    from render.files import Outputs, atomic_write
    (tmp_path / "a.txt").write_text("old a")
    with pytest.raises(RuntimeError):
        with Outputs():
            atomic_write(tmp_path / "a.txt", lambda f: f.write(b"new a"))
            atomic_write(tmp_path / "sub" / "b.txt", lambda f: f.write(b"new b"))
            raise RuntimeError("second step failed")
    assert (tmp_path / "a.txt").read_text() == "old a" and not (tmp_path / "sub").exists()
    assert partials(tmp_path) == []
    with Outputs() as out:
        atomic_write(tmp_path / "a.txt", lambda f: f.write(b"new a"))
        np.save(out.path(tmp_path / "c.npy"), np.arange(3))
        assert not (tmp_path / "c.npy").exists()         # published only at the end
    assert (tmp_path / "a.txt").read_text() == "new a" and np.load(tmp_path / "c.npy").tolist() == [0, 1, 2]


def test_outputs_rolls_back_a_failed_publish(tmp_path):
    """A rename that fails half-way undoes the ones done (the old contents come back)."""
    from render.files import OutputError, Outputs
    (tmp_path / "a.txt").write_text("old a")
    with pytest.raises(OutputError, match="it is a folder"):
        with Outputs() as out:
            out.write(tmp_path / "a.txt", lambda f: f.write(b"new a"))
            out.write(tmp_path / "z.txt", lambda f: f.write(b"new z"))
            (tmp_path / "z.txt").mkdir()                 # the target turns into a folder meanwhile
    assert (tmp_path / "a.txt").read_text() == "old a" and partials(tmp_path) == []


def test_outputs_staging_folder(tmp_path):
    from render.files import Outputs, atomic_write
    target = tmp_path / "demo"
    with pytest.raises(KeyboardInterrupt):
        with Outputs() as out:
            stage = out.folder(target)
            atomic_write(stage / "rec" / "x.txt", lambda f: f.write(b"x"))
            assert (stage / "rec" / "x.txt").read_bytes() == b"x"     # readable inside the block
            raise KeyboardInterrupt
    assert not target.exists() and partials(tmp_path) == []
    with Outputs() as out:
        stage = out.folder(target)
        atomic_write(stage / "rec" / "x.txt", lambda f: f.write(b"x"))
    assert (target / "rec" / "x.txt").read_bytes() == b"x" and partials(tmp_path) == []


@pytest.mark.parametrize("suffix", [".obj", ".gltf"])
def test_mesh_export_with_companions_is_complete_and_creates_its_folder(tmp_path, capfd, suffix):
    """.obj (material, texture) and .gltf (buffers): every file published together, named after
    the mesh, and the mesh reads back."""
    rc, _, err = cli(capfd, "clone", "export", "default", "-o", tmp_path / "new" / f"face{suffix}")
    assert rc == 0, err
    names = sorted(os.listdir(tmp_path / "new"))
    assert f"face{suffix}" in names and len(names) >= 2 and all(n.startswith("face") for n in names), names
    import trimesh
    m = trimesh.load(tmp_path / "new" / f"face{suffix}", process=False, force="mesh")
    assert len(m.vertices) > 1000 and partials(tmp_path) == []


# ===================================================== issue 19: the new commands
G = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "grid"


def _noise_video(path: Path, frames: int = 12, size=(160, 120)) -> Path:
    import cv2
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25, size)
    rng = np.random.default_rng(0)
    for _ in range(frames):
        w.write(rng.integers(0, 255, (size[1], size[0], 3), np.uint8))
    w.release()
    return path


# ---- R1, R2: tracebacks
@pytest.mark.parametrize("argv", [
    lambda w, o: ["clone", "from-video", G / "bbaf2n.mpg", "-o", o / "x.npz", "--fov-deg", "1"],
    lambda w, o: ["clone", "from-video", G / "bbaf2n.mpg", "-o", o / "x.npz", "--fov-deg", "1.5"],
    lambda w, o: ["track", "--clone", "default", "--video", G / "bbaf2n.mpg", "-o", o / "t.npz", "--fov-deg", "1"],
    lambda w, o: ["bench", "real", "--video", G / "bbaf2n.mpg", "--fov-deg", "1.5"],
    lambda w, o: ["demo", "--real", G / "bbaf2n.mpg", "--out", o / "d", "--fov-deg", "1"],
    lambda w, o: ["convert", G / "bbaf2n.mpg", "--clone", "default", "--out", o / "c", "--fov-deg", "1"],
], ids=["from-video-1", "from-video-1.5", "track", "bench-real", "demo-real", "convert"])
def test_fov_below_what_the_solver_takes_is_a_usage_error(work, out, capfd, argv):
    """R1: the lower bound of --fov-deg is what the PnP solver takes (tracker.limits.FOV_DEG)."""
    from tracker.limits import FOV_DEG
    err = refused(capfd, out, *argv(work, out), contains="argument --fov-deg")
    assert f"[{FOV_DEG.lo:g}, {FOV_DEG.hi:g}]" in err


def test_cv2_error_at_the_boundary_is_one_line(monkeypatch, capfd):
    """R1: an OpenCV error escaping a solver is one line (not a traceback)."""
    import cv2
    import tracker.cli.fap as fap_cli

    def boom(args):
        cv2.solvePnP(np.zeros((0, 3)), np.zeros((0, 2)), np.eye(3), None)
    monkeypatch.setattr(fap_cli, "cmd_info", boom)
    rc, out, err = cli(capfd, "fap", "info", "x.fap")
    assert_refused(rc, out, err, contains="OpenCV could not solve this input")


@pytest.mark.slow
def test_frames_past_the_end_is_one_line(out, capfd):
    """R2: --frames 80:90 on a 75-frame clip (was an IndexError)."""
    refused(capfd, out, "clone", "from-video", G / "bbaf2n.mpg", "-o", out / "x.npz", "--frames", "80:90",
            contains="--frames 80:90 starts after the last frame (75 frames")


# ---- R6: useless tracks
def test_face_evidence_values():
    """The correlation of the observed samples with the fitted prediction, from the fit's own
    residual and contrast; lost without landmarks under MIN_FACE_EVIDENCE, with landmarks when
    the fit cannot be compared with them."""
    from types import SimpleNamespace as NS
    from tracker.tracking.evidence import MIN_FACE_EVIDENCE, face_evidence, face_lost
    assert face_evidence(0.0, 0.1) == 1.0 and face_evidence(0.1, 0.1) == 0.0 and face_evidence(0.2, 0.1) == 0.0
    assert face_evidence(0.06, 0.1) == pytest.approx(0.8)
    assert face_evidence(float("inf"), 0.1) == 0.0 and face_evidence(0.01, 0.0) == 0.0
    real, noise = NS(residual=0.016, contrast=0.153), NS(residual=0.067, contrast=0.068)
    assert not face_lost(real, False) and face_lost(noise, False) and face_lost(None, False)
    assert not face_lost(noise, True, 0.02) and face_lost(real, True, float("nan"))
    assert face_evidence(0.067, 0.068) < MIN_FACE_EVIDENCE < face_evidence(0.016, 0.153)


def test_noise_video_without_landmarks_is_never_ok(tmp_path, capfd):
    """R6: --landmarks off on pure noise: no frame is `ok`, so exit 2 with one line."""
    v = _noise_video(tmp_path / "noise.avi")
    refused(capfd, tmp_path, "track", "--clone", "default", "--video", v, "-o", tmp_path / "t.npz",
            "--landmarks", "off", contains="no frame could be tracked: all 12 frames")


def test_mostly_lost_track_is_one_counted_warning(work, tmp_path, capfd):
    """R6: a recording whose last 7 of 10 frames are noise: exit 0, the tracked frames ok, the
    noise frames lost, one warning line with the counts."""
    import cv2
    from tracker.rig.video import open_views
    from tracker.tracking.track import Status, load_track
    rec = tmp_path / "rec"
    assert main(["synth", "--seconds", "0.4", "--width", "160", "--height", "120", "--out", str(rec)]) == 0
    rng = np.random.default_rng(1)
    for v in ("view0", "view1"):
        with open_views([str(rec / f"{v}.mp4")]) as mv:
            frames = [im for (im,) in mv]
        w = cv2.VideoWriter(str(rec / f"{v}.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 25, frames[0].shape[1::-1])
        for k, im in enumerate(frames):
            w.write(im if k < 3 else rng.integers(0, 255, im.shape, np.uint8))
        w.release()
    capfd.readouterr()
    rc, out, err = cli(capfd, "track", "--calib", rec / "calib.json", "--video", rec / "view0.avi", "--video",
                       rec / "view1.avi", "-o", tmp_path / "t.npz")
    assert rc == 0, err
    warn = [ln for ln in visible_lines(err) if "frames lost" in ln]
    assert len(warn) == 1 and warn[0].startswith("fapclone: warning: ") and " of 10 frames lost" in warn[0], err
    st = load_track(tmp_path / "t.npz").status
    assert (st[:3] != Status.LOST).all() and (st[3:] == Status.LOST).sum() >= 6, st


def test_json_never_holds_nan_or_infinity(capsys):
    from tracker.cli.util import json_ready, print_json, print_report
    doc = {"a": float("inf"), "b": [np.float64("nan"), 1.5], "c": np.array([np.inf, 2.0]), "d": {"e": -np.inf}}
    assert json_ready(doc) == {"a": None, "b": [None, 1.5], "c": [None, 2.0], "d": {"e": None}}
    print_json(doc)
    print_report(doc, compact=True)
    text = capsys.readouterr().out
    assert "Infinity" not in text and "NaN" not in text
    first, second = text.split("\n}\n")
    assert json.loads(first + "}") == json.loads(second) == json_ready(doc)


# ---- R7: dependent options
@pytest.mark.parametrize("extra,message", [
    (["--kbps", "2"], "--kbps needs --model"),
    (["--max-skip", "0"], "--max-skip needs --model"),
    (["--faps", "3", "4"], "--faps needs --model"),
    (["--fill", "linear"], "--fill needs --model"),
    (["--kbps", "2", "--fill", "hold"], "--kbps, --fill need --model"),
    (["--model", "default", "--max-skip", "15"], "argument --max-skip: must be an integer in 0..14"),
])
def test_fap_encode_dependent_options(work, out, capfd, extra, message):
    refused(capfd, out, "fap", "encode", work / "s.fap", "-o", out / "x.fba", *extra, contains=message)


def test_fap_encode_max_skip_bound_works(work, out, capfd):
    """The advertised upper bound of --max-skip is one that works."""
    rc, o, err = cli(capfd, "fap", "encode", work / "s.fap", "-o", out / "x.fba", "--model", "default",
                     "--max-skip", "14", "--json")
    assert rc == 0, err
    assert json.loads(o)["max_skip"] == 14


def test_interpret_lag_needs_smoother(work, out, capfd):
    refused(capfd, out, "fap", "interpret", work / "s.fap", "--clone", "default", "-o", out / "i.fap", "--lag", "5",
            contains="--lag needs --temporal smoother")
    refused(capfd, out, "fap", "interpret", work / "s.fap", "--clone", "default", "-o", out / "i.fap", "--lag", "5",
            "--temporal", "kalman", contains="--lag needs --temporal smoother")


@pytest.mark.parametrize("extra", [["--quick"], ["--seconds", "3"]])
def test_demo_real_refuses_synthetic_options(out, capfd, extra):
    refused(capfd, out, "demo", "--real", G / "bbaf2n.mpg", "--out", out / "d", *extra,
            contains="cannot be used with --real")


# ---- R8: inputs checked before the work
def test_demo_real_missing_transcripts_is_refused_first(out, capfd):
    t0 = time.perf_counter()
    refused(capfd, out, "demo", "--real", G / "bbaf2n.mpg", "--out", out / "d", "--transcripts", out / "missing.csv",
            contains="transcripts file not found")
    assert time.perf_counter() - t0 < 20          # not after the pipeline


# ---- R9: a signal once the result is out
def test_signal_after_the_command_returned_is_success(work, monkeypatch, capfd):
    """R9: SIGTERM after the command published and returned (here: while the boundary reports
    the warnings) changes nothing: status 0 and the report delivered."""
    import tracker.cli as boundary
    real_report = boundary._Warnings.report

    def report_then_signal(self):
        real_report(self)
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)
    monkeypatch.setattr(boundary._Warnings, "report", report_then_signal)
    rc, out, err = cli(capfd, "fap", "info", work / "s.fap", "--json")
    assert rc == 0, err
    assert json.loads(out)["frames"] == 5 and "SIGTERM" not in err


# ---- issue 20 item 3: limits owned by the library, flags only in the CLI
def test_library_errors_name_parameters_and_the_cli_names_flags(capfd):
    """The library raises with parameter names; the CLI shows the flag of the command run."""
    from tracker.limits import FOV_DEG, ParameterError
    from tracker.rig.calibration import CalibrationError, pinhole_camera
    with pytest.raises(CalibrationError) as e:
        pinhole_camera((64, 48), 1.0)
    assert isinstance(e.value, ParameterError) and e.value.parameter == "fov_deg"
    assert str(e.value).startswith("fov_deg must be a number in [5, 170]") and "--" not in str(e.value)
    from tracker.tracking.fit import FitError, FitOptions
    with pytest.raises(FitError, match="^device must be one of cpu"):
        FitOptions(device="cuda")
    from tracker.benchmarks import bench_iteration
    with pytest.raises(ParameterError, match="^repeat must be an integer in 1..1000000, got 0"):
        bench_iteration("default", 64, 48, repeat=0)
    # the CLI: the flag of the command being run
    rc, out, err = cli(capfd, "bench", "iteration", "--iterations", "0")
    assert rc == 2 and visible_lines(err)[0].startswith("fapclone: error: argument --iterations"), err
    assert FOV_DEG.contains(5) and not FOV_DEG.contains(4.99) and not FOV_DEG.contains(float("nan"))


def test_no_library_message_names_a_flag():
    """Only tracker/cli/ speaks of flags: no `--flag` in a raise/warn outside it."""
    import re
    bad = []
    for base in ("tracker", "render"):
        for f in (ROOT / base).rglob("*.py"):
            if "cli" in f.relative_to(ROOT).parts:
                continue
            text = f.read_text()
            for m in re.finditer(r"(raise \w+|warnings\.warn|Error)\((f?\"[^\n]*?--[a-z][a-z-]+)", text):
                if "pip install" not in m.group(2):        # another program's flags
                    bad.append(f"{f.relative_to(ROOT)}: {m.group(2)[:80]}")
    assert bad == []



# ---- every numeric option at and beyond its advertised bounds (hypothesis)
def _numeric_options(path: list[str]) -> dict:
    """flag → (lo, hi, lo_open, hi_open, integer, is_list) of the numeric options of a command."""
    import argparse
    p = build_parser()
    for name in path:
        p = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction)).choices[name]
    return {a.option_strings[-1]: (*a.type.bounds, getattr(a.type, "is_list", False)) for a in p._actions
            if a.option_strings and hasattr(a.type, "bounds")}


def _values(bounds):
    """Values at, inside and beyond the bounds, and garbage."""
    from hypothesis import strategies as st
    lo, hi, lo_open, hi_open, integer, is_list = bounds
    step = 1 if integer else 1e-6 * max(1.0, abs(lo or 0), abs(hi or 0))
    edge = []
    for v, is_open, sign in ((lo, lo_open, -1), (hi, hi_open, 1)):
        if v is not None:
            edge += [v, v + sign * step, v + sign * 1e6 * step]
            if is_open:
                edge.append(v - sign * step)
    inside = (st.integers(int(lo if lo is not None else -100), int(hi if hi is not None else 100)) if integer else
              st.floats(lo if lo is not None else -1e3, hi if hi is not None else 1e3, exclude_min=lo_open,
                        exclude_max=hi_open, allow_nan=False))
    one = st.one_of(st.sampled_from(edge), inside, st.sampled_from([float("nan"), float("inf"), "-inf", "1e400",
                                                                     "", "x", "0x10", "1_0"]))
    text = one.map(lambda v: str(int(v)) if integer and isinstance(v, float) and v == v and abs(v) < 1e18
                   and v == int(v) else str(v))
    if is_list:
        return st.lists(text, min_size=1, max_size=4).map(",".join)
    return text


def _inside(bounds, text: str) -> bool:
    lo, hi, lo_open, hi_open, integer, is_list = bounds
    try:
        vals = [int(t, 10) if integer else float(t) for t in text.split(",")] if is_list else \
            [int(text, 10) if integer else float(text)]
    except ValueError:
        return False
    import math
    return all(math.isfinite(v) and (lo is None or (v > lo if lo_open else v >= lo))
               and (hi is None or (v < hi if hi_open else v <= hi)) for v in vals)


def _run_numeric_case(capfd, tmp, base, flag, bounds, value, check):
    import shutil
    o = tmp / "o"
    if o.exists():
        shutil.rmtree(o)
    o.mkdir()
    argv = [str(a).replace("{o}", str(o)) for a in base] + [f"{flag}={value}"]
    rc, out, err = cli(capfd, *argv)
    assert "Traceback" not in err, err
    if rc == 0:
        assert _inside(bounds, value), (flag, value, "accepted beyond its bounds")
        check(o, out)
    else:
        assert_refused(rc, out, err)
        if not _inside(bounds, value):
            assert f"argument {flag}" in visible_lines(err)[0], err


def _check_track(o, out):
    from tracker.tracking.track import load_track
    assert load_track(o / "t.npz").n_frames == 5


def _check_fba(o, out):
    from tracker.fap.codec import decode
    assert decode((o / "x.fba").read_bytes()).stream.n_frames == 5


def _check_clone(o, out):
    from render.clone import load
    assert load(o / "x.npz").n_params > 0


def _check_convert(o, out):
    assert [r["status"] for r in json.loads((o / "c" / "manifest.json").read_text())["files"]] == ["ok"]


def _check_json(o, out):
    doc = json.loads(out)
    assert isinstance(doc, dict)


NUMERIC_COMMANDS = {
    "track": (["track"], lambda w: ["track", "--calib", w / "rec" / "calib.json", "--video", w / "rec" / "view0.mp4",
                                    "--video", w / "rec" / "view1.mp4", "-o", "{o}/t.npz"], _check_track, 12, False),
    "fap encode": (["fap", "encode"], lambda w: ["fap", "encode", w / "s.fap", "-o", "{o}/x.fba"], _check_fba, 25, False),
    "fap encode --model": (["fap", "encode"], lambda w: ["fap", "encode", w / "s.fap", "-o", "{o}/x.fba", "--model",
                                                          "default"], _check_fba, 12, False),
    "clone from-video": (["clone", "from-video"], lambda w: ["clone", "from-video", G / "bbaf2n.mpg", "-o", "{o}/x.npz",
                                                             "--frames", "0:30"], _check_clone, 5, True),
    "convert": (["convert"], lambda w: ["convert", w / "rec", "--clone", "default", "--out", "{o}/c", "--quiet"],
                _check_convert, 5, True),
    "bench real": (["bench", "real"], lambda w: ["bench", "real", "--video", G / "bbaf2n.mpg", "--json"], _check_json,
                   2, True),
}


@pytest.mark.parametrize("command", [pytest.param(c, marks=[pytest.mark.slow] if NUMERIC_COMMANDS[c][4] else [])
                                     for c in NUMERIC_COMMANDS])
def test_numeric_options_at_and_beyond_their_bounds(work, tmp_path, capfd, command):
    """Every numeric option of track, clone from-video, convert, fap encode and bench real, drawn
    at, inside and beyond its advertised bounds (and garbage): exit 0 with a right result, or
    exit 2 with one line; never a traceback; a value beyond the bounds never accepted."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st
    path, base, check, examples, _ = NUMERIC_COMMANDS[command]
    options = _numeric_options(path)
    assert options, command

    @settings(max_examples=examples, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(st.data())
    def case(data):
        flag = data.draw(st.sampled_from(sorted(options)), label="option")
        value = data.draw(_values(options[flag]), label="value")
        _run_numeric_case(capfd, tmp_path, base(work), flag, options[flag], value, check)
    case()


# ---- issue 19, "also seen"
def test_stale_staging_of_a_killed_command_is_removed_by_a_rerun(tmp_path):
    """A staging folder left by a killed process (here: a pid that does not run) is removed when
    a new transaction stages in the same folder; one of a running process is kept."""
    from render.files import STAGING_PREFIX, Outputs
    target = tmp_path / "demo"
    target.mkdir()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = target / f"{STAGING_PREFIX}{int(dead.stdout)}.abcd1234.partial"
    (stale / "recording").mkdir(parents=True)
    (stale / "recording" / "view0.mp4").write_bytes(b"x" * 100)
    live = target / f"{STAGING_PREFIX}{os.getppid()}.efgh5678.partial"
    live.mkdir()
    with Outputs() as out:
        stage = out.folder(target)
        (stage / "a.txt").write_text("a")
        assert stage.name.startswith(f"{STAGING_PREFIX}{os.getpid()}.")
    assert not stale.exists() and live.is_dir() and (target / "a.txt").read_text() == "a"


def test_clone_export_reports_on_stdout(tmp_path, capfd):
    rc, out, err = cli(capfd, "clone", "export", "default", "-o", tmp_path / "x.obj")
    assert rc == 0 and out.strip() == f"wrote {tmp_path / 'x.obj'}" and visible_lines(err) == [], (out, err)


def test_calibration_rejections_are_one_counted_line():
    from tracker.rig.board_calibration import _counted
    items = [f"left{k:02d}.jpg, right{k:02d}.jpg (3.{k} px stereo RMS)" for k in range(13)]
    line = _counted("outlier pair left-right", items)
    assert "\n" not in line and line.startswith("rejecting 13 outlier pair left-right(s): left00.jpg")
    assert line.endswith("… (10 more)")
    assert _counted("outlier image set", items[:1]) == f"rejecting 1 outlier image set: {items[0]}"


def _landmark_file(path: Path, frames: int, size=(W, H), scale: float = 1.0) -> Path:
    from tracker.landmarks.detect import LandmarkTrack, save_landmarks
    rng = np.random.default_rng(0)
    pts = (rng.uniform(0, 1, (frames, 478, 3)) * [size[0], size[1], 1] * scale).astype(np.float32)
    save_landmarks(path, LandmarkTrack(points=pts, blendshapes=np.zeros((frames, 1), np.float32),
                                       blendshape_names=("x",), transforms=np.tile(np.eye(4, dtype=np.float32),
                                                                                  (frames, 1, 1)),
                                       detected=np.ones(frames, bool), n_faces=np.ones(frames, np.int16), fps=25.0,
                                       size=size, source="test", model="test"))
    return path


@pytest.mark.parametrize("case,message", [
    ("frames", "3 frames of landmarks for a 5-frame track"),
    ("size", "landmarks of 128x96 images for a 64x48 video"),
    ("1e30", "far outside the 64x48 image"),
])
def test_overlay_landmarks_cross_checked_first(work, tmp_path, capfd, case, message):
    """R8: a landmark file of another frame count, image size, or with absurd coordinates."""
    lm = {"frames": lambda: _landmark_file(tmp_path / "lm.npz", 3),
          "size": lambda: _landmark_file(tmp_path / "lm.npz", 5, (128, 96)),
          "1e30": lambda: _landmark_file(tmp_path / "lm.npz", 5, scale=1e30)}[case]()
    out = tmp_path / "o"
    out.mkdir()
    refused(capfd, out, "overlay", "--calib", work / "rec" / "calib.json", "--video", work / "rec" / "view0.mp4",
            "--video", work / "rec" / "view1.mp4", "--track", work / "track.npz", "--landmarks", lm,
            "-o", out / "o.mp4", contains=message)


@pytest.mark.slow
def test_full_disk_convert_publishes_both_manifests_or_neither(work, tmp_path):
    """R5: convert into a full file system: the input fails (recorded), the manifest cannot be
    written: one line, exit 2, and neither manifest file (never manifest.csv alone), no staging
    folder, no output folder."""
    r, listing = full_disk(tmp_path, ["convert", work / "rec", "--clone", "default", "--out", "{full}",
                                      "--workers", "1", "--quiet"], size="256k")
    assert "Traceback" not in r.stderr, r.stderr[-2000:]
    lines = [ln for ln in visible_lines(r.stderr) if "dask dashboard" not in ln and "warning" not in ln]
    assert r.returncode == 2 and len(lines) == 1 and "cannot write" in lines[0], r.stderr[-2000:]
    assert set(listing) <= {".fapclone-probe"} and not any(".partial" in n or n.startswith("manifest") or n == "rec"
                                                          for n in listing), listing


@pytest.fixture(scope="module")
def bb_clone(tmp_path_factory):
    """bbaf2n's own clone (clone from-video, the real MediaPipe model)."""
    p = tmp_path_factory.mktemp("bb") / "bb.npz"
    assert main(["clone", "from-video", str(G / "bbaf2n.mpg"), "-o", str(p)]) == 0
    return p


@pytest.mark.slow
@pytest.mark.parametrize("extra", [["--fit-iod-px", "10"], ["--fov-deg", "170"]], ids=["fit-iod-px-10", "fov-170"])
def test_useless_real_tracks_are_refused(bb_clone, tmp_path, capfd, extra):
    """R6: every frame lost at a 10-px face (was exit 0, silent), and --fov-deg 170 where the fit
    cannot be compared with the landmarks (was 'no face found in 10 of 10 frames' and 9 ok)."""
    refused(capfd, tmp_path, "track", "--clone", bb_clone, "--video", G / "bbaf2n.mpg", "-o", tmp_path / "t.npz",
            *extra, contains="no frame could be tracked: all 75 frames")



def test_a_signal_is_deferred_inside_imports_llvmlite_and_pyopengl():
    """A stop signal is delivered again later when it lands in an import, in llvmlite (numba's
    bindings: an exception in its ctypes callbacks is swallowed, one in a constructor leaves an
    object whose destructor prints a traceback at exit), in PyOpenGL (in a ctypes argument converter
    it becomes a ctypes.ArgumentError) or in a destructor, and raised anywhere else."""
    import sys as _sys

    from tracker.cli import _deferred
    here = _sys._getframe()
    assert not _deferred(here)
    scope = {"_sys": _sys}
    exec(compile("def probe():\n    return _sys._getframe()\n", f"/venv/site-packages{os.sep}llvmlite{os.sep}binding"
                 f"{os.sep}ffi.py", "exec"), scope)
    assert _deferred(scope["probe"]())
    exec(compile("def probe():\n    return _sys._getframe()\n", "<frozen importlib._bootstrap>", "exec"), scope)
    assert _deferred(scope["probe"]())
    # PyOpenGL: raised in a ctypes argument converter the stop became ctypes.ArgumentError (a traceback)
    exec(compile("def probe():\n    return _sys._getframe()\n", f"/venv/site-packages{os.sep}OpenGL{os.sep}"
                 f"wrapper.py", "exec"), scope)
    assert _deferred(scope["probe"]())
    exec(compile("def probe():\n    return _sys._getframe()\n", f"/venv/site-packages{os.sep}pyrender{os.sep}"
                 f"renderer.py", "exec"), scope)
    assert not _deferred(scope["probe"]())
    seen = []

    class Held:
        def __del__(self):                 # a destructor: an exception there is "ignored", the signal lost
            seen.append(_deferred(_sys._getframe()))
    Held()
    assert seen == [True]
