"""The tests' way to run the command line: `python -m tracker …` in a subprocess from the project
root (tests never import the CLI module)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_cli(*args, check: bool = True, env_extra: dict | None = None, timeout: float = 600,
            cwd=ROOT) -> subprocess.CompletedProcess:
    """Run `fapclone ARGS…` (str() of each) with this checkout first on PYTHONPATH; with `check`,
    assert exit 0 (stderr shown on failure). Returns the CompletedProcess (text stdout/stderr)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), **(env_extra or {})}
    r = subprocess.run([sys.executable, "-m", "tracker", *map(str, args)], capture_output=True, text=True,
                       cwd=cwd, env=env, timeout=timeout)
    if check:
        assert r.returncode == 0, r.stderr
    return r
