"""What `fapclone view` shows, read from a result folder of `demo`, `demo --real` or `convert`.

| folder | track | clone | source video | camera 0 |
|---|---|---|---|---|
| `demo --real` | track.npz | speaker.npz | real_metrics.json "video" | pinhole, the clone's fov_deg (clone.info camera) |
| `demo` | track.npz | the track's clone (`default`) | recording/view0.* | recording/calib.json view 0 |
| `convert` job (OUT/NAME) | track.npz | clone.npz, else the track's clone | result.json "file" (a video, or a recording folder's view0) | pinhole at the batch's fov (OUT/manifest.json), else the clone's, else 30° / the recording's calibration |
| `convert` batch (OUT) | the first converted job of manifest.json (or `item`) | | | |

A relative video path is looked up from the working directory, then from the folder. `video`
overrides it. The video's frame size must be camera 0's.
"""
from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from render.camera import Camera
from render.clone import load as load_clone
from render.errors import FapcloneError

from tracker.batch import read_manifest
from tracker.clones.speakers import get_clone
from tracker.rig.calibration import DEFAULT_FOV_DEG, load_calibration, pinhole_camera
from tracker.rig.video import open_views
from tracker.tracking.sequence import Track
from tracker.tracking.track import load_track

_VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".mpg", ".mpeg", ".webm")


@dataclass
class ResultFolder:
    """The pieces of a result folder (see the module doc): kind ("demo", "demo-real", "convert"),
    folder, track (a `Track`), clone, video (path or None), camera (camera 0)."""

    kind: str
    folder: Path
    track: Track
    clone: object
    video: Path | None
    camera: Camera


def _json(path: Path) -> dict:
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise FapcloneError(f"{path}: not readable JSON ({e})") from None
    if not isinstance(doc, dict):
        raise FapcloneError(f"{path}: not a JSON object")
    return doc


def _find_video(name, folder: Path) -> Path | None:
    if not name:
        return None
    p = Path(str(name))
    for cand in ([p] if p.is_absolute() else [Path.cwd() / p, folder / p, folder / p.name]):
        if cand.is_dir():                       # a recording folder: its view 0
            cand = next((v for v in sorted(cand.glob("view0.*")) if v.suffix.lower() in _VIDEO_SUFFIXES), None)
        if cand is not None and cand.is_file():
            return cand
    return None


def _recording_camera(rec: Path) -> Camera | None:
    for name in ("calib.json", "calib.yml", "calib.yaml", "calib.xml"):
        if (rec / name).is_file():
            return load_calibration(rec / name)[0]
    return None


def _tracked_fov(folder: Path, clone, default: float) -> float:
    """The field of view the folder's track was made with: the convert batch's (manifest.json
    options.fov_deg in the parent folder), else the clone's (built from video), else `default`."""
    manifest = folder.parent / "manifest.json"
    if manifest.is_file():
        try:
            fov = json.loads(manifest.read_text()).get("options", {}).get("fov_deg")
            if isinstance(fov, (int, float)) and 1 <= fov <= 170:
                return float(fov)
        except (OSError, ValueError, AttributeError):
            pass
    fov = (clone.info.get("camera") or {}).get("fov_deg") if isinstance(clone.info.get("camera"), dict) else None
    return float(fov) if isinstance(fov, (int, float)) and 1 <= fov <= 170 else default


def load_result(folder, video=None, fov_deg: float | None = None, item: str | None = None) -> ResultFolder:
    """Read a result folder (module doc); FapcloneError naming what is missing."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FapcloneError(f"result folder not found: {folder}")
    if (folder / "manifest.json").is_file() and not (folder / "track.npz").is_file():
        rows = [r for r in read_manifest(folder) if r.output and (Path(r.output) / "track.npz").is_file()]
        if item is not None:
            rows = [r for r in rows if Path(r.output).name == item or Path(r.file).stem == item]
        if not rows:
            raise FapcloneError(f"{folder}: no converted file{' named ' + item if item else ''} with a track.npz")
        folder = Path(rows[0].output)
    if not (folder / "track.npz").is_file():
        raise FapcloneError(f"{folder}: no track.npz (not the result folder of a demo, a real-video demo or a convert)")
    track = load_track(folder / "track.npz")
    camera = None
    source = None
    if (folder / "real_metrics.json").is_file():
        kind = "demo-real"
        source = _json(folder / "real_metrics.json").get("video")
    elif (folder / "summary.json").is_file() and (folder / "recording").is_dir():
        kind = "demo"
        source = str(folder / "recording")
        camera = _recording_camera(folder / "recording")
    elif (folder / "result.json").is_file():
        kind = "convert"
        source = _json(folder / "result.json").get("file")
    else:
        kind = "track"
    clone_file = next((folder / n for n in ("speaker.npz", "clone.npz") if (folder / n).is_file()), None)
    clone = load_clone(clone_file) if clone_file else get_clone(track.clone or "default")
    if track.n_params != clone.n_params:
        raise FapcloneError(f"the track has {track.n_params} parameters, clone {clone.name!r} {clone.n_params}")
    vpath = Path(video) if video is not None else _find_video(source, folder)
    if video is not None and not vpath.is_file():
        raise FapcloneError(f"video not found: {video}")
    if vpath is None:
        warnings.warn(f"{folder}: source video {source or '?'} not found (give the video): the page has no video")
    if camera is None and source and Path(str(source)).is_dir():
        camera = _recording_camera(Path(str(source)))
    if camera is None:
        if vpath is None:
            raise FapcloneError(f"{folder}: no calibration and no video to take camera 0's image size from")
        with open_views([str(vpath)]) as mv:
            size = mv.sizes[0]
        fov = fov_deg if fov_deg is not None else _tracked_fov(folder, clone, DEFAULT_FOV_DEG)
        camera = pinhole_camera(size, fov)
    if camera.dist.size and np.any(camera.dist):
        warnings.warn("camera 0 has lens distortion: the page draws through its pinhole part "
                      "(render.gl's images add the distortion)")
    return ResultFolder(kind, folder, track, clone, vpath, camera)
