"""Warm-up after an install: compile and cache the numba kernels, generate the procedural clones.

A fresh clone's first command otherwise pays for both (numba compiles every `cache=True` kernel
it reaches, ≈ 5 s per process family, and `default`/`other` are generated on first use). setup.sh
runs `python -m tracker.warmup`: the demo recipe on a 1-second recording in a temporary folder
(synthesis, tracking, FAP coding and decoding, interpretation, videos, both experiments), so the
kernels are compiled with the argument types the commands use, then the folder is removed.

The numba cache lives beside the sources (`__pycache__`, keyed on each kernel's file): after an
edit of `render.camera.distortion_terms`, which other files' kernels compile in, delete
`render/__pycache__/*.nb*` and run this again (tests/test_compiled.py fails on a stale cache).
"""
from __future__ import annotations

import shutil
import sys
import tempfile
import time
from pathlib import Path

from tracker.demo import run_demo

#: Seconds of the warm-up recording (long enough to reach every stage of the demo).
WARMUP_SECONDS = 1.0


def warm_up(on_step=None) -> float:
    """Run the demo recipe once on a short recording in a temporary folder; returns the seconds
    it took. on_step(name) is called as each stage starts."""
    t0 = time.perf_counter()
    tmp = Path(tempfile.mkdtemp(prefix="fapclone-warmup-"))
    try:
        run_demo(tmp / "demo", WARMUP_SECONDS, 0, 1, on_step=on_step)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return time.perf_counter() - t0


def main() -> int:
    seconds = warm_up(on_step=lambda name: print(f"fapclone warm-up: {name} …", file=sys.stderr, flush=True))
    print(f"fapclone warm-up: numba kernels compiled and cached, clones generated ({seconds:.1f} s)",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
