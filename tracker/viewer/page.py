"""Self-contained HTML pages: three.js inlined (`tracker.viewer.three`), the glb as base64.

- `clone_page`: the animated clone alone, drawn by `clone_view.js` through camera 0's pinhole K; its
  `window.fapclone` exposes `view` (a CloneView: setTime, render, silhouette, featurePoints), the
  page the tests use to compare three.js with `render.gl`.
"""
from __future__ import annotations

import base64
import json

import numpy as np

from tracker.viewer.three import head_html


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
