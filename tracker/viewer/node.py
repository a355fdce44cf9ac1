"""Node tooling around the pages and the glb: the Khronos glTF-Validator and headless Chromium.

Both run with the system's `node` on the npm packages of package.json (`gltf-validator`,
`puppeteer-core`; `npm ci`), Chromium is the system's (`/usr/bin/chromium`, Debian's package, or
`$FAPCLONE_CHROMIUM`), never a downloaded build. The tests use them; `NodeToolError` says what is
missing.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

from render.errors import FapcloneError

from tracker.viewer.three import node_modules

_SCRIPTS = Path(__file__).resolve().parent / "node"


class NodeToolError(FapcloneError):
    """node, an npm package or chromium is missing, or a script failed."""


def chromium() -> str:
    path = os.environ.get("FAPCLONE_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
    if not Path(path).is_file():
        raise NodeToolError(f"chromium not found ({path}): install Debian's package (apt-get install chromium), "
                            f"as .ci/run does")
    return path


def _node(script: str, *args: str, timeout: float = 300) -> str:
    node = shutil.which("node")
    if node is None:
        raise NodeToolError("node is not installed (apt-get install nodejs npm)")
    mods = node_modules()
    for pkg in ("gltf-validator", "puppeteer-core"):
        if not (mods / pkg / "package.json").is_file():
            raise NodeToolError(f"npm package {pkg} missing in {mods} (run `npm ci` in the project root)")
    r = subprocess.run([node, str(_SCRIPTS / script), *args], capture_output=True, text=True, timeout=timeout,
                       env={**os.environ, "FAPCLONE_CHROMIUM": os.environ.get("FAPCLONE_CHROMIUM", "")})
    if r.returncode != 0:
        raise NodeToolError(f"{script} failed: {r.stderr.strip()[-2000:]}")
    return r.stdout


def validate_gltf(path) -> dict:
    """The Khronos glTF-Validator's report of one .glb/.gltf: {numErrors, numWarnings, numInfos,
    numHints, messages: [{code, message, severity, pointer}]} plus `info`."""
    line = _node("validate.cjs", str(path)).strip().splitlines()[-1]
    doc = json.loads(line)
    return {**doc["issues"], "info": doc.get("info", {})}


def run_page(page, expression: str = "null", screenshot=None, viewport: tuple[int, int] = (1280, 900),
             timeout: float = 300):
    """Open the local HTML file `page` in headless Chromium, await `window.fapcloneReady`, then the
    JavaScript `expression`; returns its JSON value. A page or console error raises NodeToolError."""
    args = [str(page), expression, "--viewport", f"{viewport[0]}x{viewport[1]}", "--chromium", chromium()]
    if screenshot is not None:
        args += ["--screenshot", str(screenshot)]
    return json.loads(_node("browser.cjs", *args, timeout=timeout))
