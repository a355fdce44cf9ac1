#!/usr/bin/env bash
# Set up fapclone in ./.venv: the CPU build of torch first (so nothing pulls a CUDA build), then the
# package with its test and eval extras (eval: dlib, the independent reference of bench real). Safe to run again.
set -euo pipefail
cd "$(dirname "$0")"
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
.venv/bin/python -m pip install -q torch==2.13.0
.venv/bin/python -m pip install -q -e ".[test,eval]"
# MediaPipe (face landmarks of real video) without its declared dependencies: mediapipe 1.2.x asks for
# the GUI build opencv-contrib-python, which would install a second cv2 over the headless one. What it
# really needs at run time (certifi, matplotlib, numpy) comes with the package above. Keep this its
# own --no-deps step, after everything else: a later resolve of mediapipe would pull the GUI OpenCV.
.venv/bin/python -m pip install -q --no-deps "mediapipe==1.2.2"
# Node packages of the glTF export tests and the viewer (package.json / package-lock.json: three,
# gltf-validator, puppeteer-core), with the system's node and npm. Chromium is Debian's package
# (.ci/run installs it with nodejs and npm as root); no browser is downloaded.
if command -v npm >/dev/null 2>&1; then
  npm ci --no-audit --no-fund --loglevel=error
else
  echo "setup.sh: npm not found: install nodejs, npm and chromium (apt-get install -y nodejs npm chromium)," \
       "then run setup.sh again; fapclone view and tests/test_gltf.py, tests/test_viewer.py need them" >&2
fi
# Warm-up: compile and cache the numba kernels and generate the procedural clones now (the demo recipe
# on a 1-second recording in a temporary folder), so that a new user's first command runs at full speed.
.venv/bin/python -m tracker.warmup
