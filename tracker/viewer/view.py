"""`fapclone view`: one self-contained HTML page of a result folder (`tracker.viewer.result`).

`build_view` reads the folder, exports the clone animated by the track as glb (`render.gltf`,
camera 0 in the scene), transcodes the source video to WebM with its sound
(`tracker.viewer.media`), and assembles the page (`tracker.viewer.page.viewer_page`): three.js,
the glb, the video and the curves' data all inside the one file. `serve` serves it on 127.0.0.1.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np

from render.errors import FapcloneError
from render.files import Outputs
from render.gltf import Animation, CameraInfo, clone_gltf, glb_bytes

from tracker.tracking.status import STATUS_NAMES
from tracker.viewer.media import transcode_webm
from tracker.viewer.page import viewer_page
from tracker.viewer.result import load_result


@dataclass(frozen=True)
class ViewSummary:
    """What the page holds: kind of folder, frames, fps, clone, video (path or None), has_audio,
    size of the page (bytes), camera 0's size and fov."""

    folder: str
    kind: str
    frames: int
    fps: float
    clone: str
    video: str | None
    has_audio: bool
    page_bytes: int
    size: tuple[int, int]
    fov_deg: float


def build_view(folder, video=None, fov_deg: float | None = None, item: str | None = None) -> tuple[str, ViewSummary]:
    """(HTML text, summary) of the page for result folder `folder` (see tracker.viewer.result)."""
    r = load_result(folder, video, fov_deg, item)
    tr, cam = r.track, r.camera
    F = tr.n_frames
    anim = Animation(tr.P, tr.fps, tr.rotation, tr.translation, name="track")
    glb = glb_bytes(*clone_gltf(r.clone, anim, CameraInfo(cam.K, cam.size)))
    webm = None
    if r.video is not None:
        webm = transcode_webm(r.video, max_frames=F)
        if tuple(webm.size) != tuple(cam.size):
            raise FapcloneError(f"{r.video}: frames of {webm.size[0]}x{webm.size[1]}, camera 0 is "
                                f"{cam.size[0]}x{cam.size[1]}")
        if webm.frames != F:
            warnings.warn(f"{r.video}: {webm.frames} frames, the track {F}")
    residual = [float(v) if math.isfinite(v) else None for v in tr.residual]
    data = {"fps": tr.fps, "size": list(cam.size), "K": cam.K.tolist(), "P": tr.P.tolist(),
            "status": tr.status.astype(int).tolist(), "status_names": list(STATUS_NAMES),
            "residual": residual, "param_names": list(r.clone.param_names), "clone": r.clone.name,
            "video": r.video.name if r.video is not None else None,
            "has_audio": bool(webm is not None and webm.has_audio), "kind": r.kind}
    html = viewer_page(data, glb, webm.data if webm else None, r.folder.name)
    fov = float(np.degrees(2 * np.arctan2(cam.size[0] / 2, cam.K[0, 0])))
    return html, ViewSummary(str(r.folder), r.kind, F, tr.fps, r.clone.name,
                             str(r.video) if r.video else None, data["has_audio"], len(html.encode()),
                             tuple(cam.size), round(fov, 3))


def write_page(html: str, path) -> Path:
    """Write the page atomically (`render.files.Outputs`)."""
    data = html.encode()
    with Outputs() as out:
        out.write(Path(path), lambda f: f.write(data))
    return Path(path)


def serve(html: str, port: int = 8000, on_ready=None) -> None:
    """Serve the page at http://127.0.0.1:PORT/ (only on the loopback interface) until interrupted.

    on_ready(url) is called once the socket listens (port 0: any free port).
    """
    body = html.encode()

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self):                          # noqa: N802 (http.server's name)
            if self.path.split("?")[0] not in ("/", "/index.html"):
                self.send_error(404)
                return
            self.send_response(200)
            self.send_header("Content-Type", "text/html; charset=utf-8")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):
            pass

    with ThreadingHTTPServer(("127.0.0.1", int(port)), Handler) as server:
        if on_ready is not None:
            on_ready(f"http://127.0.0.1:{server.server_address[1]}/")
        server.serve_forever()
