"""The calibration file: calibrated views of a capture rig, JSON, with OpenCV FileStorage import/export.

JSON format (version 1)::

    {"format": "fapclone-calibration", "version": 1,
     "views": [{"name": "front", "size": [w, h], "K": [[...], [...], [...]], "dist": [k1, k2, p1, p2, k3],
                "R": [[...], [...], [...]], "t": [x, y, z], "roi": null | [x, y, w, h], "flip": false,
                "source": 0}, ...],
     "info": {...}}

Each view is a `render.camera.Camera` (K, dist, size describe the view's own image, after the ROI crop
and the left-right flip of a mirror view). `source` is the index of the video (or image sequence) that
holds the view: a mirror rig has two views cut out of one camera's frame, with the same source and an
ROI each. Extrinsics map world → camera, X_c = R·X_w + t, t in mm; camera 0 is the world by convention
(`calibrate` writes it so). `info` is free JSON (RMS, board, images used...); one fact in it is
typed: `info["clone"]`, the clone a synthetic recording (`fapclone synth`) was rendered from,
read as `Calibration.synthetic_clone`.

OpenCV FileStorage (.yml/.yaml/.xml, optionally .gz): `M1 D1 M2 D2 R T` as OpenCV's stereo_calib
sample writes them (R, T map camera-1 coordinates to camera-2 coordinates), plus `R1 R2 P1 P2 Q` of
stereoRectify on export. A single-camera file (`camera_matrix`, `distortion_coefficients`,
`image_width`, `image_height`, as OpenCV's calibration sample writes) is also read.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from render.camera import Camera
from render.files import Outputs, atomic_write
from render.errors import FapcloneError

from tracker.limits import FOV_DEG

FORMAT = "fapclone-calibration"
VERSION = 1
OPENCV_SUFFIXES = (".yml", ".yaml", ".xml", ".yml.gz", ".yaml.gz", ".xml.gz")


class CalibrationError(FapcloneError):
    """Invalid calibration file, board images or rig description."""


@dataclass
class Calibration:
    """A calibration file's content.

    Attributes:
        cameras: the V calibrated views.
        sources: (V,) index of the video holding each view (mirror views share one).
        info: free metadata (JSON-serialisable).
        synthetic_clone: the name of the clone a synthetic recording was rendered from
            (`info["clone"]`, written by `fapclone synth`), None for a real rig. It decides whether
            tracking uses face landmarks by default and which clone may track the recording.
    """

    cameras: list[Camera]
    sources: list[int]
    info: dict = field(default_factory=dict)
    synthetic_clone: str | None = None

    def __post_init__(self):
        name = self.synthetic_clone if self.synthetic_clone is not None else self.info.get("clone")
        if name is not None and (not isinstance(name, str) or not name):
            raise CalibrationError(f"calibration info \"clone\" must be a clone name, got {name!r}")
        self.synthetic_clone = name or None

    @property
    def n_sources(self) -> int:
        return max(self.sources) + 1


def default_sources(cameras: list[Camera]) -> list[int]:
    """One video per view, except when every view has an ROI: then all are cut out of video 0."""
    if cameras and all(c.roi is not None for c in cameras):
        return [0] * len(cameras)
    return list(range(len(cameras)))


def _check_sources(cameras: list[Camera], sources: list[int], where: str) -> list[int]:
    if len(sources) != len(cameras):
        raise CalibrationError(f"{where}: {len(sources)} sources for {len(cameras)} views")
    if any(not isinstance(s, (int, np.integer)) or isinstance(s, bool) or s < 0 for s in sources):
        raise CalibrationError(f"{where}: view sources must be integers >= 0, got {list(sources)}")
    sources = [int(s) for s in sources]
    if sorted(set(sources)) != list(range(max(sources) + 1)):
        raise CalibrationError(f"{where}: view sources must number the videos 0..N-1, got {sources}")
    for s in set(sources):
        shared = [c for c, si in zip(cameras, sources) if si == s]
        if len(shared) > 1 and any(c.roi is None for c in shared):
            raise CalibrationError(f"{where}: views sharing source {s} must each have an roi")
    return sources


# ------------------------------------------------------------------ JSON
def calibration_to_dict(cameras: list[Camera], info: dict | None = None,
                        sources: list[int] | None = None) -> dict:
    """The JSON document of a calibration (see the module docstring)."""
    cameras = list(cameras)
    if not cameras:
        raise CalibrationError("a calibration needs at least one view")
    sources = _check_sources(cameras, default_sources(cameras) if sources is None else list(sources),
                             "calibration")
    views = []
    for i, (c, s) in enumerate(zip(cameras, sources)):
        views.append({
            "name": c.name or f"view{i}",
            "size": [int(c.size[0]), int(c.size[1])],
            "K": c.K.tolist(), "dist": c.dist.tolist(), "R": c.R.tolist(), "t": c.t.tolist(),
            "roi": None if c.roi is None else [int(v) for v in c.roi],
            "flip": bool(c.flip), "source": s})
    return {"format": FORMAT, "version": VERSION, "views": views, "info": _jsonable(info or {})}


def save_calibration(path, cameras: list[Camera], info: dict | None = None,
                     sources: list[int] | None = None) -> Path:
    """Write a calibration file atomically: JSON, or OpenCV FileStorage by suffix (.yml/.yaml/.xml).

    Args:
        path: output file; its folder is created.
        cameras: the V views (camera 0 should be the world: R = I, t = 0).
        info: free metadata stored under "info" (JSON only).
        sources: (V,) video index of each view; default `default_sources(cameras)`.
    """
    path = Path(path)
    if _is_opencv(path):
        return export_opencv(path, cameras, sources)
    doc = calibration_to_dict(cameras, info, sources)
    text = json.dumps(doc, indent=2, allow_nan=False).encode()
    atomic_write(path, lambda f: f.write(text + b"\n"))
    return path


def read_calibration(path) -> Calibration:
    """Read and validate a calibration file (JSON, or OpenCV FileStorage by suffix).

    Raises:
        CalibrationError: one line naming the file and the problem.
    """
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"calibration file not found: {path}")
    if _is_opencv(path):
        return import_opencv(path)
    try:
        doc = json.loads(path.read_text())
    except RecursionError:
        raise CalibrationError(f"{path}: not a calibration file (JSON nested too deeply)") from None
    except (OSError, ValueError) as e:          # JSONDecodeError, UnicodeDecodeError, huge integers
        raise CalibrationError(f"{path}: not a readable JSON calibration file ({_first_line(e)})") from None
    return calibration_from_dict(doc, str(path))


def load_calibration(path) -> list[Camera]:
    """The validated views of a calibration file (see `read_calibration` for sources and info)."""
    return read_calibration(path).cameras


def calibration_from_dict(doc, where: str = "calibration") -> Calibration:
    """Validate a JSON document and build its Calibration."""
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise CalibrationError(f"{where}: not a fapclone calibration (\"format\" must be {FORMAT!r})")
    if doc.get("version") != VERSION:
        raise CalibrationError(f"{where}: unsupported calibration version {doc.get('version')!r} "
                               f"(this fapclone reads version {VERSION})")
    views = doc.get("views")
    if not isinstance(views, list) or not views:
        raise CalibrationError(f"{where}: \"views\" must be a non-empty list")
    info = doc.get("info", {})
    if not isinstance(info, dict):
        raise CalibrationError(f"{where}: \"info\" must be an object")
    cameras, sources = [], []
    for i, v in enumerate(views):
        label = f"{where}: view {i}"
        if not isinstance(v, dict):
            raise CalibrationError(f"{label} must be an object")
        missing = [k for k in ("size", "K", "dist", "R", "t") if k not in v]
        if missing:
            raise CalibrationError(f"{label} lacks {', '.join(missing)}")
        try:
            K = _array(v["K"], (3, 3), "K")
            R = _array(v["R"], (3, 3), "R")
            t = _array(v["t"], (3,), "t")
            dist = _array(v["dist"], None, "dist")
            size = _ints(v["size"], 2, "size")
            roi = None if v.get("roi") is None else _ints(v["roi"], 4, "roi")
            flip = v.get("flip", False)
            if not isinstance(flip, bool):
                raise CalibrationError("flip must be true or false")
            name = v.get("name", f"view{i}")
            if not isinstance(name, str):
                raise CalibrationError("name must be a string")
            _check_magnitudes(K, dist, t, size)
            cameras.append(Camera(K=K, dist=dist, R=R, t=t, size=size, roi=roi, flip=flip, name=name))
        except FapcloneError as e:
            raise CalibrationError(f"{label}: {_first_line(e)}") from None
        sources.append(v.get("source", None))
    if all(s is None for s in sources):
        sources = default_sources(cameras)
    elif any(s is None for s in sources):
        raise CalibrationError(f"{where}: \"source\" given for some views only")
    return Calibration(cameras, _check_sources(cameras, sources, where), info)


#: Plausibility bounds of a view: focal lengths at most MAX_FOCAL_FACTOR × the image's largest edge
#: (a 1000× telephoto), image edges, |t| (mm) and distortion coefficients.
MAX_FOCAL_FACTOR = 1000.0
MAX_IMAGE_EDGE = 65536
MAX_TRANSLATION_MM = 1e7
MAX_DISTORTION = 1e4


def _check_magnitudes(K, dist, t, size) -> None:
    """CalibrationError for values that are finite but absurd (they would overflow projections)."""
    if min(size) <= 0 or max(size) > MAX_IMAGE_EDGE:
        raise CalibrationError(f"size must be 1..{MAX_IMAGE_EDGE} pixels a side, got {list(size)}")
    f_max = MAX_FOCAL_FACTOR * max(size)
    if not (0 < K[0, 0] <= f_max and 0 < K[1, 1] <= f_max):
        raise CalibrationError(f"focal lengths must be in (0, {f_max:g}] pixels ({MAX_FOCAL_FACTOR:g} x the "
                               f"image size), got fx {K[0, 0]:g}, fy {K[1, 1]:g}")
    if np.abs(K[:2, 2]).max() > f_max or abs(K[0, 1]) > f_max:
        raise CalibrationError("principal point or skew out of range")
    if np.abs(t).max() > MAX_TRANSLATION_MM:
        raise CalibrationError(f"t must be within ±{MAX_TRANSLATION_MM:g} mm")
    if dist.size and np.abs(dist).max() > MAX_DISTORTION:
        raise CalibrationError(f"distortion coefficients must be within ±{MAX_DISTORTION:g}")


def _array(value, shape, what) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationError(f"{what} must be numbers") from None
    if shape is None:
        if a.ndim != 1:
            raise CalibrationError(f"{what} must be a flat list of numbers")
    elif a.shape != shape:
        raise CalibrationError(f"{what} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise CalibrationError(f"{what} must be finite")
    return a


def _ints(value, n, what) -> tuple[int, ...]:
    if not isinstance(value, (list, tuple)) or len(value) != n or \
            any(isinstance(x, bool) or not isinstance(x, int) for x in value):
        raise CalibrationError(f"{what} must be a list of {n} integers, got {value!r}")
    return tuple(value)


def _jsonable(obj):
    """obj with numpy scalars/arrays and paths converted to plain JSON values; NaN/inf → None."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise CalibrationError(f"calibration info: value of type {type(obj).__name__} is not JSON")


def _first_line(e: BaseException) -> str:
    s = str(e).strip()
    return s.splitlines()[0] if s else type(e).__name__


# ------------------------------------------------------------------ OpenCV FileStorage
def _is_opencv(path: Path) -> bool:
    return path.name.lower().endswith(OPENCV_SUFFIXES)


def relative_pose(cam1: Camera, cam2: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(R (3, 3), T (3,)) mapping cam1 coordinates to cam2 coordinates: X2 = R·X1 + T (OpenCV's R, T)."""
    R = cam2.R @ cam1.R.T
    return R, cam2.t - R @ cam1.t


def export_opencv(path, cameras: list[Camera], sources: list[int] | None = None) -> Path:
    """Write a 1- or 2-view calibration as OpenCV FileStorage (format by suffix), atomically.

    Two views: `M1 D1 M2 D2 R T` (stereo_calib sample), `R1 R2 P1 P2 Q` (stereoRectify) when both
    views have the same size, `image_width image_height` and, per view i = 1, 2,
    `size_i roi_i flip_i name_i source_i` (fapclone's extras; OpenCV ignores them).
    One view: `camera_matrix distortion_coefficients image_width image_height`.
    """
    path = Path(path)
    cameras = list(cameras)
    if len(cameras) not in (1, 2):
        raise CalibrationError(f"OpenCV FileStorage export holds 1 or 2 views, got {len(cameras)}")
    sources = _check_sources(cameras, default_sources(cameras) if sources is None else list(sources),
                             str(path))
    with Outputs() as out:
        tmp = out.path(path)                 # same suffix (.yml.gz too): FileStorage decides by the name
        fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
        if not fs.isOpened():
            raise CalibrationError(f"{path}: cannot write OpenCV FileStorage")
        c0 = cameras[0]
        fs.write("image_width", int(c0.size[0]))
        fs.write("image_height", int(c0.size[1]))
        if len(cameras) == 1:
            fs.write("camera_matrix", c0.K)
            fs.write("distortion_coefficients", c0.dist.reshape(1, -1))
        else:
            c1 = cameras[1]
            R, T = relative_pose(c0, c1)
            fs.write("M1", c0.K)
            fs.write("D1", c0.dist.reshape(1, -1))
            fs.write("M2", c1.K)
            fs.write("D2", c1.dist.reshape(1, -1))
            fs.write("R", R)
            fs.write("T", T.reshape(3, 1))
            if c0.size == c1.size:
                R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(c0.K, c0.dist, c1.K, c1.dist, c0.size, R, T.reshape(3, 1))
                for k, m in (("R1", R1), ("R2", R2), ("P1", P1), ("P2", P2), ("Q", Q)):
                    fs.write(k, m)
        for i, c in enumerate(cameras, 1):
            fs.write(f"size_{i}", np.array(c.size, dtype=np.int32).reshape(1, 2))
            if c.roi is not None:
                fs.write(f"roi_{i}", np.array(c.roi, dtype=np.int32).reshape(1, 4))
            fs.write(f"flip_{i}", int(c.flip))
            fs.write(f"name_{i}", c.name or f"view{i - 1}")
            fs.write(f"source_{i}", int(sources[i - 1]))
        fs.release()
    return path


def import_opencv(*paths, size: tuple[int, int] | None = None) -> Calibration:
    """Read OpenCV FileStorage file(s) (e.g. the sample's intrinsics.yml + extrinsics.yml).

    Args:
        paths: one or more FileStorage files; their nodes are merged.
        size: (width, height) of the images when the files do not hold it.
    Returns:
        A 1-view (camera_matrix) or 2-view (M1 D1 M2 D2 R T) Calibration, camera 0 = world.
    """
    nodes: dict = {}
    where = ", ".join(str(p) for p in paths)
    for p in paths:
        p = Path(p)
        if not p.is_file():
            raise CalibrationError(f"calibration file not found: {p}")
        try:
            fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
            if not fs.isOpened():
                raise CalibrationError(f"{p}: not a readable OpenCV FileStorage file")
            root = fs.root()
            for key in root.keys():
                n = root.getNode(key)
                if n.isString():
                    nodes[key] = n.string()
                elif n.isInt() or n.isReal():
                    nodes[key] = n.real()
                elif n.isMap():
                    m = n.mat()
                    if m is not None:
                        nodes[key] = np.asarray(m, dtype=np.float64)
            fs.release()
        except (cv2.error, SystemError) as e:
            raise CalibrationError(f"{p}: not a readable OpenCV FileStorage file ({_first_line(e)})") from None

    def mat(key, shape=None):
        if key not in nodes or not isinstance(nodes[key], np.ndarray):
            raise CalibrationError(f"{where}: OpenCV calibration lacks matrix {key}")
        m = nodes[key]
        if shape is not None:
            if m.size != int(np.prod(shape)):
                raise CalibrationError(f"{where}: {key} must have {int(np.prod(shape))} values, got {m.size}")
            m = m.reshape(shape)
        return m.reshape(shape) if shape else m.reshape(-1)

    def view_size(i):
        if f"size_{i}" in nodes:
            w, h = mat(f"size_{i}", (2,))
            return int(w), int(h)
        if "image_width" in nodes and "image_height" in nodes:
            return int(nodes["image_width"]), int(nodes["image_height"])
        if size is not None:
            return tuple(int(s) for s in size)
        raise CalibrationError(f"{where}: image size not in the file (pass size=(width, height))")

    def view_extra(i):
        roi = tuple(int(v) for v in mat(f"roi_{i}", (4,))) if f"roi_{i}" in nodes else None
        flip = bool(nodes.get(f"flip_{i}", 0))
        name = nodes.get(f"name_{i}")
        return roi, flip, name if isinstance(name, str) else f"view{i - 1}"

    try:
        if "M1" in nodes:
            Ks = [mat("M1", (3, 3)), mat("M2", (3, 3))]
            Ds = [mat("D1"), mat("D2")]
            Rs = [np.eye(3), mat("R", (3, 3))]
            ts = [np.zeros(3), mat("T", (3,))]
        elif "camera_matrix" in nodes:
            Ks, Ds = [mat("camera_matrix", (3, 3))], [mat("distortion_coefficients")]
            Rs, ts = [np.eye(3)], [np.zeros(3)]
        else:
            raise CalibrationError(f"{where}: no M1/M2 or camera_matrix node (not an OpenCV calibration)")
        cams = []
        for i, (K, D, R, t) in enumerate(zip(Ks, Ds, Rs, ts), 1):
            roi, flip, name = view_extra(i)
            _check_magnitudes(np.asarray(K, float), np.asarray(D, float).reshape(-1), np.asarray(t, float),
                              tuple(int(v) for v in view_size(i)))
            cams.append(Camera(K=K, dist=D, R=R, t=t, size=view_size(i), roi=roi, flip=flip, name=name))
    except CalibrationError:
        raise
    except FapcloneError as e:
        raise CalibrationError(f"{where}: {_first_line(e)}") from None
    sources = [int(nodes[f"source_{i}"]) for i in range(1, len(cams) + 1)] \
        if all(f"source_{i}" in nodes for i in range(1, len(cams) + 1)) else default_sources(cams)
    return Calibration(cams, _check_sources(cams, sources, where),
                       {"imported_from": [str(p) for p in paths]})


# ------------------------------------------------------------ one uncalibrated view
#: Horizontal field of view assumed for a single video without a calibration file. Talking-head
#: recordings (GRID, studio interviews) are shot at about a metre with a moderate telephoto: the face
#: spans a third of a 30° view there. A wrong guess mostly trades focal length against depth (the
#: clone's size is fixed in mm), so the pose and P barely move; say --fov-deg for a wide webcam (60°+).
DEFAULT_FOV_DEG = 30.0


def pinhole_camera(size: tuple[int, int], fov_deg: float = DEFAULT_FOV_DEG, name: str = "view0") -> Camera:
    """A pinhole camera at the image centre: horizontal field of view `fov_deg`, square pixels, no
    distortion, at the world origin (it is camera 0)."""
    w, h = int(size[0]), int(size[1])
    FOV_DEG.check("fov_deg", fov_deg, CalibrationError)
    if w < 16 or h < 16:
        raise CalibrationError(f"image too small for a camera: {w}x{h}")
    f = 0.5 * w / np.tan(np.radians(fov_deg) / 2)
    K = np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])
    return Camera(K, np.zeros(0), np.eye(3), np.zeros(3), (w, h), name=name)


def single_view_calibration(size: tuple[int, int], fov_deg: float = DEFAULT_FOV_DEG) -> Calibration:
    """The Calibration of one uncalibrated video of frames `size` (width, height) pixels:
    `pinhole_camera` at that size (`tracker.rig.video.video_calibration` reads the size from a video)."""
    if isinstance(size, (str, Path)) or len(size) != 2:
        raise CalibrationError("single_view_calibration takes the frame size (width, height); "
                               "tracker.rig.video.video_calibration reads it from a video")
    cam = pinhole_camera(size, fov_deg)
    return Calibration([cam], [0], {"fov_deg": float(fov_deg), "assumed": True,
                                    "note": "pinhole camera from --fov-deg, no calibration file"})
