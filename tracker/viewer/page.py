"""Self-contained HTML pages: three.js inlined (`tracker.viewer.three`), the glb as base64.

- `clone_page`: the animated clone alone, drawn by `clone_view.js` through camera 0's pinhole K; its
  `window.fapclone` exposes `view` (a CloneView: setTime, render, silhouette, featurePoints), the
  page the tests use to compare three.js with `render.gl`;
- `viewer_page`: the `fapclone view` page (`viewer.js`).
"""
from __future__ import annotations

import base64
import html as _html
import json

import numpy as np

from tracker.viewer.three import head_html, module_source


def _json(obj) -> str:
    """JSON safe inside a <script> element (no '</' sequences)."""
    return json.dumps(obj, allow_nan=False).replace("</", "<\\/")


def clone_page(glb: bytes, K: np.ndarray, size: tuple[int, int], lit: bool = False) -> str:
    """An HTML page drawing the glb's clone on a size[0] × size[1] canvas through pinhole K (3, 3)."""
    W, H = (int(v) for v in size)
    config = {"K": np.asarray(K, float).tolist(), "size": [W, H], "lit": bool(lit)}
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>fapclone clone</title>
{head_html()}<style>body {{ margin: 0; background: #222; }}</style></head>
<body><canvas id="clone" width="{W}" height="{H}"></canvas>
<script id="glb" type="application/octet-stream">{base64.b64encode(glb).decode()}</script>
<script type="module">
import {{ CloneView, base64ToBytes }} from 'fapclone/clone_view.js';
const config = {_json(config)};
const view = new CloneView(document.getElementById('clone'),
                           base64ToBytes(document.getElementById('glb').textContent), config);
window.fapclone = {{ view }};
window.fapcloneReady = view.ready;
</script></body></html>
"""


_STYLE = """
body { margin: 0; background: #1b1d22; color: #ddd; font: 13px system-ui, sans-serif; }
header { padding: 8px 14px; font-size: 15px; background: #262a31; }
header small { color: #999; margin-left: 10px; }
#panels { display: flex; gap: 14px; padding: 10px 14px; }
.panel { flex: 1; max-width: 620px; }
.stack { position: relative; background: #000; }
.stack video, .stack canvas { display: block; width: 100%; height: auto; }
.stack canvas { position: absolute; left: 0; top: 0; }
#clone { display: block; width: 100%; height: auto; background: #30343c; }
.caption { color: #aaa; padding: 4px 0; }
#controls { padding: 4px 14px; display: flex; align-items: center; gap: 8px; }
#controls button { background: #343a44; color: #eee; border: 1px solid #555; padding: 4px 10px; cursor: pointer; }
#scrub { flex: 1; }
#frame { font-family: monospace; min-width: 430px; }
#plots { display: flex; gap: 14px; padding: 4px 14px 14px; }
#plots svg { width: 100%; background: #23262c; display: block; }
#values td { padding: 1px 8px; font-family: monospace; }
#values td.v { text-align: right; min-width: 60px; }
"""


def viewer_page(data: dict, glb: bytes, webm: bytes | None, title: str) -> str:
    """The `fapclone view` page: `data` = {fps, size, K, P, status, status_names, residual,
    param_names, video: name or None, …} (JSON), the glb, the WebM video (or None)."""
    W, H = data["size"]
    t = _html.escape(title)
    video_b64 = base64.b64encode(webm).decode() if webm is not None else ""
    viewer_js = module_source("viewer.js")
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>fapclone view: {t}</title>
{head_html(extra={"fapclone/viewer.js": viewer_js})}<style>{_STYLE}</style></head>
<body>
<header>fapclone view <b>{t}</b><small>{len(data["P"])} frames at {data["fps"]:g} fps · clone {_html.escape(data["clone"])}
 · ←/→ step, space play, click the curves to seek</small></header>
<div id="panels">
 <div class="panel"><div class="stack"><video id="video" width="{W}" height="{H}" preload="auto" playsinline></video>
  <canvas id="overlay" width="{W}" height="{H}"></canvas></div>
  <div class="caption">source video{" (with its sound)" if data.get("has_audio") else ""} ·
  <label><input type="checkbox" id="mesh" checked> fitted mesh</label></div></div>
 <div class="panel"><canvas id="clone" width="{W}" height="{H}"></canvas>
  <div class="caption">the clone playing the track (glTF, three.js), camera 0's view</div></div>
</div>
<div id="controls"><button id="prev" title="previous frame (←)">◀</button><button id="play">▶ play</button>
<button id="next" title="next frame (→)">▶</button><input type="range" id="scrub" min="0" value="0" step="1">
<span id="frame"></span></div>
<div id="plots"><div style="flex: 1"><svg id="curves"></svg><svg id="timeline"></svg></div>
<table id="values"></table></div>
<script id="data" type="application/json">{_json(data)}</script>
<script id="glb" type="application/octet-stream">{base64.b64encode(glb).decode()}</script>
<script id="webm" type="application/octet-stream">{video_b64}</script>
<script type="module">import 'fapclone/viewer.js';</script>
</body></html>
"""
