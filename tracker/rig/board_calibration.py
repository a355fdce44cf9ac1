"""Rig calibration from board images: boards, detection, per-camera and stereo calibration.

Boards (`parse_board`):
    chessboard:COLSxROWS:SQUARE_MM                       COLS×ROWS *inner* corners (OpenCV's patternSize)
    charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT[:legacy]  COLS×ROWS *squares* (OpenCV's CharucoBoard size),
                                                         DICT e.g. 4X4_50 or DICT_5X5_100; `legacy` =
                                                         OpenCV < 4.6 layout (setLegacyPattern)
Board frame: origin at the first corner (chessboard) or the board's top-left corner (ChArUco), x along
the columns, y along the rows, z into the board; millimetres.

Pipeline (`calibrate_rig`): group the images of each view into frames (by the number in the file name,
or one image split into several views by ROIs for a mirror rig), detect the board in every view
(sub-pixel chessboard corners; ChArUco through CharucoDetector + matchImagePoints), calibrate each
view alone (calibrateCamera), drop outlier images (per-image RMS > `reject` × median and > 1 px) and
recalibrate, then calibrate every view i > 0 against view 0 with fixed intrinsics (stereoCalibrate,
only on the corners seen in both views of a frame), dropping outlier frames the same way. View 0 is
the world (R = I, t = 0). Unreadable files, images without a board and unpaired images are skipped
with a warning naming them; too few usable images or pairs raise one CalibrationError.

A mirror view is calibrated as a second, virtual camera: its ROI is cut out of the frame and mirrored
left-right (`flip`) before detection, which makes the reflected camera a proper right-handed pinhole.
"""
from __future__ import annotations

import re
import warnings
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
from PIL import Image

from render.camera import Camera
from render.files import atomic_write

from tracker.rig.calibration import CalibrationError
from tracker.rig.video import expand_source, natural_key, read_image

SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.01)
CALIB_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-7)
OUTLIER_FLOOR_PX = 1.0
DIST_FLAGS = {   # number of free distortion coefficients → calibrateCamera flags
    0: cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    2: cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    4: cv2.CALIB_FIX_K3,
    5: 0,
    8: cv2.CALIB_RATIONAL_MODEL,
}


# ------------------------------------------------------------------ boards
@dataclass(frozen=True)
class Board:
    """A calibration board. `cols`×`rows`: inner corners (chessboard) or squares (ChArUco)."""

    kind: str
    cols: int
    rows: int
    square_mm: float
    marker_mm: float | None = None
    dictionary: str | None = None
    legacy: bool = False

    @property
    def spec(self) -> str:
        s = f"{self.kind}:{self.cols}x{self.rows}:{self.square_mm:g}"
        if self.kind == "charuco":
            s += f":{self.marker_mm:g}:{self.dictionary}" + (":legacy" if self.legacy else "")
        return s

    @property
    def squares(self) -> tuple[int, int]:
        """(columns, rows) of squares on the printed board."""
        return (self.cols + 1, self.rows + 1) if self.kind == "chessboard" else (self.cols, self.rows)

    @property
    def size_mm(self) -> tuple[float, float]:
        c, r = self.squares
        return c * self.square_mm, r * self.square_mm

    def corners(self) -> np.ndarray:
        """(N, 3) all corner positions in the board frame, mm, in id order."""
        if self.kind == "charuco":
            return np.asarray(self.cv_board().getChessboardCorners(), np.float64).reshape(-1, 3)
        j, i = np.mgrid[0:self.rows, 0:self.cols]
        pts = np.stack([i.ravel(), j.ravel(), np.zeros(i.size)], -1) * self.square_mm
        return pts.astype(np.float64)

    def corner_origin_mm(self) -> tuple[float, float]:
        """Board-frame position of the printed board's top-left corner, mm."""
        return (-self.square_mm, -self.square_mm) if self.kind == "chessboard" else (0.0, 0.0)

    def cv_board(self):
        """The cv2.aruco.CharucoBoard (ChArUco only)."""
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        b = cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_mm, self.marker_mm, d)
        b.setLegacyPattern(self.legacy)
        return b

    def image(self, px_per_mm: float, margin_mm: float = 0.0) -> np.ndarray:
        """(H, W) uint8 picture of the board (white margin around), `px_per_mm` pixels per mm."""
        bw, bh = self.size_mm
        W = int(round((bw + 2 * margin_mm) * px_per_mm))
        H = int(round((bh + 2 * margin_mm) * px_per_mm))
        m = int(round(margin_mm * px_per_mm))
        if self.kind == "charuco":
            # generate at whole pixels per square (OpenCV asserts on some odd sizes), then fit
            k = max(int(round(self.square_mm * px_per_mm)), 8)
            inner = self.cv_board().generateImage((self.cols * k, self.rows * k), marginSize=0, borderBits=1)
            if inner.shape != (H - 2 * m, W - 2 * m):
                inner = cv2.resize(inner, (W - 2 * m, H - 2 * m), interpolation=cv2.INTER_AREA)
            return cv2.copyMakeBorder(inner, m, H - m - inner.shape[0], m, W - m - inner.shape[1],
                                      cv2.BORDER_CONSTANT, value=255)
        img = np.full((H, W), 255, np.uint8)
        c, r = self.squares
        for y in range(r):
            for x in range(c):
                if (x + y) % 2 == 0:
                    x0, x1 = (int(round(m + k * self.square_mm * px_per_mm)) for k in (x, x + 1))
                    y0, y1 = (int(round(m + k * self.square_mm * px_per_mm)) for k in (y, y + 1))
                    img[y0:y1, x0:x1] = 0
        return img


def parse_board(spec: str) -> Board:
    """A Board from `chessboard:9x6:25` or `charuco:7x5:30:22:4X4_50[:legacy]`; CalibrationError if bad."""
    parts = str(spec).strip().split(":")
    kind = parts[0].lower()
    usage = ("board must be chessboard:COLSxROWS:SQUARE_MM or "
             "charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT[:legacy]")
    n_parts = {"chessboard": (3,), "charuco": (5, 6)}
    if kind not in n_parts or len(parts) not in n_parts[kind]:
        raise CalibrationError(f"{usage}, got {spec!r}")
    m = re.fullmatch(r"(\d+)[xX](\d+)", parts[1])
    if not m:
        raise CalibrationError(f"board size must be COLSxROWS, got {parts[1]!r}")
    cols, rows = int(m.group(1)), int(m.group(2))
    try:
        square = float(parts[2])
        marker = float(parts[3]) if kind == "charuco" else None
    except ValueError:
        raise CalibrationError(f"board square and marker sizes must be numbers (mm), got {spec!r}") from None
    if not (np.isfinite(square) and square > 0):
        raise CalibrationError(f"board square size must be > 0 mm, got {parts[2]}")
    if kind == "chessboard":
        if cols < 2 or rows < 2:
            raise CalibrationError(f"chessboard needs at least 2x2 inner corners, got {cols}x{rows}")
        if cols == rows:
            warnings.warn("a square chessboard's orientation is ambiguous between views; "
                          "prefer COLS != ROWS", stacklevel=2)
        return Board("chessboard", cols, rows, square)
    if cols < 3 or rows < 3:
        raise CalibrationError(f"ChArUco board needs at least 3x3 squares, got {cols}x{rows}")
    if not (np.isfinite(marker) and 0 < marker < square):
        raise CalibrationError(f"ChArUco marker size must be in (0, square size), got {parts[3]}")
    name = parts[4].upper()
    name = name if name.startswith("DICT_") else "DICT_" + name
    if not hasattr(cv2.aruco, name):
        raise CalibrationError(f"unknown ArUco dictionary {parts[4]!r} (e.g. 4X4_50, 5X5_100, 6X6_250)")
    legacy = False
    if len(parts) == 6:
        if parts[5].lower() != "legacy":
            raise CalibrationError(f"last ChArUco field must be 'legacy', got {parts[5]!r}")
        legacy = True
    n_markers = (cols * rows) // 2
    size = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)).bytesList.shape[0]
    if n_markers > size:
        raise CalibrationError(f"{name} has {size} markers, a {cols}x{rows} ChArUco board needs {n_markers}")
    return Board("charuco", cols, rows, square, marker, name, legacy)


# ------------------------------------------------------------------ detection
@dataclass
class Detection:
    """Board corners found in one image: ids (M,), pixels (M, 2), board points (M, 3) mm."""

    ids: np.ndarray
    points: np.ndarray
    object_points: np.ndarray


class Detector:
    """Board detection in (H, W) grey or (H, W, 3) BGR uint8 images."""

    def __init__(self, board: Board, min_corners: int = 6, subpix_window: int | None = None):
        """subpix_window: cornerSubPix half-size (chessboard); default 0.4 × the corner spacing, 2..11 px."""
        self.board = board
        self.min_corners = min_corners
        self.subpix_window = subpix_window
        if board.kind == "charuco":
            self._board = board.cv_board()
            self._det = cv2.aruco.CharucoDetector(self._board)
        self._corners = board.corners()

    def __call__(self, image: np.ndarray) -> Detection | None:
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        return self._charuco(gray) if self.board.kind == "charuco" else self._chessboard(gray)

    def _chessboard(self, gray):
        b = self.board
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        found, c = cv2.findChessboardCorners(gray, (b.cols, b.rows), flags=flags)
        if not found:
            return None
        c = c.reshape(-1, 2)
        grid = c.reshape(b.rows, b.cols, 2)
        spacing = min(np.linalg.norm(np.diff(grid, axis=0), axis=-1).min(),
                      np.linalg.norm(np.diff(grid, axis=1), axis=-1).min())
        win = self.subpix_window or int(np.clip(spacing * 0.4, 2, 11))
        c = cv2.cornerSubPix(gray, c.reshape(-1, 1, 2).astype(np.float32), (win, win), (-1, -1),
                             SUBPIX_CRITERIA).reshape(-1, 2)
        ids = np.arange(len(c))
        return Detection(ids, c.astype(np.float64), self._corners[ids])

    def _charuco(self, gray):
        corners, ids, _, _ = self._det.detectBoard(gray)
        if ids is None or len(ids) < self.min_corners:
            return None
        obj, img = self._board.matchImagePoints(corners, ids)
        ids = ids.reshape(-1).astype(int)
        return Detection(ids, np.asarray(img, np.float64).reshape(-1, 2),
                         np.asarray(obj, np.float64).reshape(-1, 3))


# ------------------------------------------------------------------ frames
@dataclass(frozen=True)
class ViewSpec:
    """Where a view's images come from: a source index, an optional ROI (x, y, w, h) and a flip."""

    source: int
    roi: tuple[int, int, int, int] | None = None
    flip: bool = False


def parse_roi(text: str) -> tuple[tuple[int, int, int, int], bool]:
    """`X,Y,W,H[,flip]` → ((x, y, w, h), flip)."""
    parts = [p.strip() for p in str(text).split(",")]
    flip = len(parts) == 5 and parts[4].lower() == "flip"
    try:
        if len(parts) not in (4, 5) or (len(parts) == 5 and not flip):
            raise ValueError
        x, y, w, h = (int(p) for p in parts[:4])
    except ValueError:
        raise CalibrationError(f"roi must be X,Y,W,H or X,Y,W,H,flip (pixels), got {text!r}") from None
    if x < 0 or y < 0 or w <= 0 or h <= 0:
        raise CalibrationError(f"roi must have x, y >= 0 and w, h > 0, got {text!r}")
    return (x, y, w, h), flip


def read_image_list(path, n_views: int = 2) -> list[list[str]]:
    """Split an OpenCV image list (stereo_calib.xml: left, right, left, right, …) into n_views lists."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"image list not found: {path}")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        node = fs.getFirstTopLevelNode() if fs.isOpened() else None
        if node is None or not node.isSeq():
            raise CalibrationError(f"{path}: not an OpenCV image list (a sequence of file names)")
        names = [node.at(i).string() for i in range(node.size())]
        fs.release()
    except (cv2.error, SystemError):
        raise CalibrationError(f"{path}: not an OpenCV FileStorage image list") from None
    if not names or len(names) % n_views:
        raise CalibrationError(f"{path}: {len(names)} names do not split into {n_views} views")
    return [[str(path.parent / n) for n in names[v::n_views]] for v in range(n_views)]


def frame_key(path: str) -> str:
    """Pairing key of an image: the last number in its file name, else its stem."""
    stem = Path(path).stem
    nums = re.findall(r"\d+", stem)
    return str(int(nums[-1])) if nums else stem


def group_frames(files: list[list[str]], warn: Callable[[str], None]) -> list[list[str]]:
    """Per source lists of files → frames (one file per source), paired by `frame_key`.

    Files that have no partner in every source are skipped with a warning.
    """
    if len(files) == 1:
        return [[f] for f in files[0]]
    keyed = []
    for fl in files:
        d: dict[str, str] = {}
        for f in fl:
            k = frame_key(f)
            if k in d:
                raise CalibrationError(f"{f} and {d[k]} have the same frame number; name images so "
                                       f"that the views of one frame share a number")
            d[k] = f
        keyed.append(d)
    common = set.intersection(*(set(d) for d in keyed))
    unpaired = sorted((f for d in keyed for k, f in d.items() if k not in common), key=natural_key)
    if unpaired:
        warn(f"skipping {len(unpaired)} unpaired image(s): {', '.join(unpaired)}")
    return [[d[k] for d in keyed] for k in sorted(common, key=natural_key)]


def cut_view(image: np.ndarray, view: ViewSpec) -> np.ndarray:
    """The view's image cut out of its source frame ((H, W, 3) → (h, w, 3))."""
    if view.roi is not None:
        x, y, w, h = view.roi
        if x + w > image.shape[1] or y + h > image.shape[0]:
            raise CalibrationError(f"roi {list(view.roi)} outside a {image.shape[1]}x{image.shape[0]} image")
        image = image[y:y + h, x:x + w]
    return np.ascontiguousarray(image[:, ::-1] if view.flip else image)


# ------------------------------------------------------------------ calibration
@dataclass
class RigCalibration:
    """Result of `calibrate_rig`."""

    cameras: list[Camera]
    sources: list[int]
    rms: list[float]                 # per view, calibrateCamera RMS over the images used, px
    stereo_rms: list[float]          # per view i > 0, stereoCalibrate RMS against view 0, px
    images_used: list[dict]          # {"files": [...], "rms": [per view or null]}
    images_rejected: list[dict]      # {"files": [...], "reason": "..."}
    board: Board

    @property
    def baselines_mm(self) -> list[float]:
        c0 = self.cameras[0].center
        return [float(np.linalg.norm(c.center - c0)) for c in self.cameras[1:]]

    def summary(self) -> dict:
        """The JSON summary printed by `fapclone calibrate --json` (also stored as the file's info)."""
        base = self.baselines_mm
        return {
            "board": self.board.spec,
            "views": [{"name": c.name, "size": list(c.size), "fx": float(c.K[0, 0]), "fy": float(c.K[1, 1]),
                       "cx": float(c.K[0, 2]), "cy": float(c.K[1, 2]), "dist": c.dist.tolist(),
                       "roi": None if c.roi is None else list(c.roi), "flip": c.flip, "source": s}
                      for c, s in zip(self.cameras, self.sources)],
            "rms": self.rms,
            "stereo_rms": (self.stereo_rms[0] if len(self.stereo_rms) == 1 else self.stereo_rms)
            if self.stereo_rms else None,
            "baseline_mm": (base[0] if len(base) == 1 else base) if base else None,
            "baseline_squares": ([b / self.board.square_mm for b in base] if len(base) > 1 else
                                 base[0] / self.board.square_mm) if base else None,
            "images_used": self.images_used,
            "images_rejected": self.images_rejected,
        }


def _counted(what: str, items: list[str], shown: int = 3) -> str:
    """One warning line for several rejected items: `rejecting 13 outlier pairs: a (…), b (…), c (…), …`."""
    more = f", … ({len(items) - shown} more)" if len(items) > shown else ""
    return f"rejecting {len(items)} {what}{'(s)' if len(items) > 1 else ''}: {', '.join(items[:shown])}{more}"


def _warn(msg: str) -> None:
    warnings.warn(msg, stacklevel=3)


def _outliers(errors: np.ndarray, reject: float | None) -> np.ndarray:
    """Boolean mask of the images whose RMS exceeds reject × median and OUTLIER_FLOOR_PX."""
    errors = np.asarray(errors, np.float64).reshape(len(errors), -1).max(1)
    if not reject or len(errors) < 4:
        return np.zeros(len(errors), bool)
    return errors > max(reject * float(np.median(errors)), OUTLIER_FLOOR_PX)


def _f32(a, d):
    return np.ascontiguousarray(np.asarray(a, np.float32).reshape(-1, 1, d))


def calibrate_intrinsics(dets: list[Detection], size: tuple[int, int], dist_coeffs: int = 5,
                         reject: float | None = 3.0, min_images: int = 3):
    """calibrateCamera with outlier rejection.

    Args:
        dets: detections in one view.
        size: (width, height) of the view's images.
    Returns:
        (rms, K (3, 3), dist (D,), kept (indices into dets), errors (per kept image RMS, px),
         rejected {index: RMS})
    """
    if dist_coeffs not in DIST_FLAGS:
        raise CalibrationError(f"distortion coefficients must be one of {sorted(DIST_FLAGS)}, got {dist_coeffs}")
    keep = list(range(len(dets)))
    rejected: dict[int, float] = {}
    for _ in range(4):
        objs = [_f32(dets[i].object_points, 3) for i in keep]
        imgs = [_f32(dets[i].points, 2) for i in keep]
        try:
            rms, K, D, _, _, _, _, errs = cv2.calibrateCameraExtended(
                objs, imgs, tuple(size), None, None, flags=DIST_FLAGS[dist_coeffs], criteria=CALIB_CRITERIA)
        except cv2.error as e:
            raise CalibrationError(f"calibrateCamera failed: {str(e).strip().splitlines()[-1]}") from None
        errs = errs.reshape(-1)
        bad = _outliers(errs, reject)
        if not bad.any() or len(keep) - bad.sum() < min_images:
            break
        rejected.update({keep[j]: float(errs[j]) for j in np.flatnonzero(bad)})
        keep = [k for k, b in zip(keep, bad) if not b]
    D = D.reshape(-1)
    D = D[:8] if dist_coeffs == 8 else D[:5]
    return float(rms), K, D, keep, errs, rejected


def calibrate_pair(d0: list[Detection], d1: list[Detection], cam0: Camera, cam1: Camera,
                   reject: float | None = 3.0, min_pairs: int = 3):
    """stereoCalibrate of view 1 against view 0 with fixed intrinsics, on common corners.

    Returns:
        (rms, R (3, 3), T (3,), kept (indices), errors (kept, 2), rejected {index: RMS})
    """
    common = []
    for a, b in zip(d0, d1):
        ids, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
        common.append((a.object_points[ia], a.points[ia], b.points[ib]) if len(ids) >= 6 else None)
    keep = [i for i, c in enumerate(common) if c is not None]
    rejected: dict[int, float] = {}
    if len(keep) < min_pairs:
        raise CalibrationError(f"too few usable image pairs for views {cam0.name!r} and {cam1.name!r}: "
                               f"{len(keep)} (need at least {min_pairs})")
    for _ in range(4):
        obj = [_f32(common[i][0], 3) for i in keep]
        p0 = [_f32(common[i][1], 2) for i in keep]
        p1 = [_f32(common[i][2], 2) for i in keep]
        try:
            out = cv2.stereoCalibrateExtended(obj, p0, p1, cam0.K, cam0.dist, cam1.K, cam1.dist, tuple(cam0.size),
                                              None, None, flags=cv2.CALIB_FIX_INTRINSIC, criteria=CALIB_CRITERIA)
        except cv2.error as e:
            raise CalibrationError(f"stereoCalibrate failed: {str(e).strip().splitlines()[-1]}") from None
        rms, R, T, errs = out[0], out[5], out[6], out[-1].reshape(len(keep), 2)
        bad = _outliers(errs, reject)
        if not bad.any() or len(keep) - bad.sum() < min_pairs:
            break
        rejected.update({keep[j]: float(errs[j].max()) for j in np.flatnonzero(bad)})
        keep = [k for k, b in zip(keep, bad) if not b]
    return float(rms), R, T.reshape(3), keep, errs, rejected


def calibrate_rig(board: Board | str, sources: list[list[str]], views: list[ViewSpec] | None = None,
                  names: list[str] | None = None, dist_coeffs: int = 5, reject: float | None = 3.0,
                  min_pairs: int = 3, subpix_window: int | None = None,
                  warn: Callable[[str], None] = _warn) -> RigCalibration:
    """Calibrate a rig of V views from board images.

    Args:
        board: the Board or its spec string.
        sources: per source (camera), its image files (the views of one frame share a file-name number).
        views: the V views (source, roi, flip); default one whole-frame view per source.
        names: the V view names (default view0, view1, …).
        dist_coeffs: free distortion coefficients per view: 0, 2, 4, 5 or 8 (rational).
        reject: outlier factor on the per-image RMS (None: keep every image).
        min_pairs: fewest usable frames per view and per stereo pair.
        subpix_window: chessboard cornerSubPix half-size (default adaptive, see Detector).
        warn: called with one line per skipped file.
    Returns:
        RigCalibration; view 0 is the world.
    Raises:
        CalibrationError: bad arguments, or too few usable images or pairs (one line).
    """
    board = parse_board(board) if isinstance(board, str) else board
    views = views or [ViewSpec(i) for i in range(len(sources))]
    names = names or [f"view{i}" for i in range(len(views))]
    if len(names) != len(views):
        raise CalibrationError(f"{len(names)} names for {len(views)} views")
    if sorted({v.source for v in views}) != list(range(len(sources))):
        raise CalibrationError("every source must hold at least one view")
    if any(not f for f in sources):
        raise CalibrationError("a view has no images")
    detector = Detector(board, subpix_window=subpix_window)
    frames = group_frames(sources, warn)
    dets: list[list[Detection | None]] = []
    kept_frames: list[list[str]] = []
    rejected: list[dict] = []
    sizes: list[tuple[int, int] | None] = [None] * len(views)
    for files in frames:
        read = [read_image(f) for f in files]      # libjpeg's complaints captured, not printed
        images = [im for im, _ in read]
        bad = [f for f, im in zip(files, images) if im is None]
        if bad:
            warn(f"skipping unreadable image(s): {', '.join(bad)}")
            rejected.append({"files": files, "reason": "unreadable"})
            continue
        damaged = [f"{f} ({why})" for f, (_, why) in zip(files, read) if why]
        if damaged:
            warn(f"skipping damaged image(s): {', '.join(damaged)}")
            rejected.append({"files": files, "reason": "damaged"})
            continue
        row = []
        for vi, v in enumerate(views):
            img = cut_view(images[v.source], v)
            size = (img.shape[1], img.shape[0])
            if sizes[vi] is None:
                sizes[vi] = size
            elif sizes[vi] != size:
                raise CalibrationError(f"{files[v.source]}: image size {size[0]}x{size[1]} differs from "
                                       f"{sizes[vi][0]}x{sizes[vi][1]} of the view's other images")
            row.append(detector(img))
        missing = [names[vi] for vi, d in enumerate(row) if d is None]
        if missing:
            warn(f"no board found in {', '.join(files)}" +
                 (f" (view {', '.join(missing)})" if len(views) > 1 else ""))
            rejected.append({"files": files, "reason": f"no board in view {', '.join(missing)}"})
        dets.append(row)
        kept_frames.append(files)

    # per-view intrinsics on every frame where the view sees the board
    cameras, rms, per_image = [], [], [[None] * len(views) for _ in dets]
    usable = [[d[vi] is not None for d in dets] for vi in range(len(views))]
    outlier: dict[int, list[str]] = {}
    for vi, v in enumerate(views):
        idx = [i for i, ok in enumerate(usable[vi]) if ok]
        if len(idx) < min_pairs:
            raise CalibrationError(f"too few usable images for view {names[vi]!r}: {len(idx)} "
                                   f"(need at least {min_pairs})")
        r, K, D, keep, errs, rej = calibrate_intrinsics([dets[i][vi] for i in idx], sizes[vi],
                                                        dist_coeffs, reject, min_pairs)
        for j, e in zip(keep, errs):
            per_image[idx[j]][vi] = float(e)
        for j, e in rej.items():
            outlier.setdefault(idx[j], []).append(f"{e:.2f} px in view {names[vi]}")
        rms.append(r)
        cameras.append(Camera(K=K, dist=D, R=np.eye(3), t=np.zeros(3), size=sizes[vi], roi=v.roi,
                              flip=v.flip, name=names[vi]))

    for i, why in sorted(outlier.items()):
        rejected.append({"files": kept_frames[i], "reason": f"outlier ({', '.join(why)})"})
    if outlier:                          # one counted line (the details are in `rejected`)
        warn(_counted("outlier image set", [f"{', '.join(kept_frames[i])} (RMS {', '.join(why)})"
                                            for i, why in sorted(outlier.items())]))

    # extrinsics of each view against view 0
    stereo_rms = []
    used_in_stereo = set(range(len(dets))) - set(outlier)
    for vi in range(1, len(views)):
        idx = [i for i in range(len(dets)) if usable[0][i] and usable[vi][i] and i not in outlier]
        r, R, T, keep, errs, rej = calibrate_pair([dets[i][0] for i in idx], [dets[i][vi] for i in idx],
                                                  cameras[0], cameras[vi], reject, min_pairs)
        for j, e in rej.items():
            used_in_stereo.discard(idx[j])
            rejected.append({"files": kept_frames[idx[j]],
                             "reason": f"stereo outlier {names[0]}-{names[vi]} ({e:.2f} px)"})
        if rej:
            warn(_counted(f"outlier pair {names[0]}-{names[vi]}",
                          [f"{', '.join(kept_frames[idx[j]])} ({e:.2f} px stereo RMS)" for j, e in rej.items()]))
        stereo_rms.append(r)
        c = cameras[vi]
        cameras[vi] = Camera(K=c.K, dist=c.dist, R=R, t=T, size=c.size, roi=c.roi, flip=c.flip, name=c.name)
    used = [{"files": kept_frames[i], "rms": per_image[i]} for i in sorted(used_in_stereo)
            if any(e is not None for e in per_image[i])]
    return RigCalibration(cameras, [v.source for v in views], rms, stereo_rms, used, rejected, board)


# ------------------------------------------------------------------ synthetic views


@lru_cache(maxsize=8)
def _pixel_rays(cam: Camera, ss: int) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted normalised coordinates (H·ss, W·ss) ×2 at the fine pixel centres of `cam`."""
    W, H = cam.size
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pts = np.stack([uu.ravel(), vv.ravel()], -1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-9)
    xn = cv2.undistortPoints(pts, cam.K, cam.dist if np.any(cam.dist) else None, None, None, None, crit)
    # the field is smooth: interpolate it to the fine pixel centres ((i + 0.5) / ss - 0.5)
    xn = cv2.resize(xn.reshape(H, W, 2).astype(np.float32), (W * ss, H * ss), interpolation=cv2.INTER_LINEAR)
    return xn[..., 0].copy(), xn[..., 1].copy()


def render_board(board: Board, cam: Camera, R_wb: np.ndarray, t_wb: np.ndarray, supersample: int = 3,
                 px_per_mm: float | None = None) -> np.ndarray:
    """Picture of the board seen by `cam` (with its distortion), on a mid-grey background.

    Args:
        cam: the camera (its whole image; roi and flip are ignored).
        R_wb, t_wb: board → world pose, X_w = R_wb·X_b + t_wb, mm.
        supersample: rendering at this factor then area-averaging (antialiasing).
    Returns:
        (H, W) uint8 image of size cam.size.
    """
    W, H = cam.size
    ss = int(supersample)
    # board → camera
    Rc, tc = cam.R @ R_wb, cam.R @ t_wb + cam.t
    Hn = np.column_stack([Rc[:, 0], Rc[:, 1], tc])            # board (X, Y, 1) → normalised ray
    Hinv = np.linalg.inv(Hn)
    xn, yn = _pixel_rays(cam, ss)
    h = Hinv.astype(np.float32)
    w = h[2, 0] * xn + h[2, 1] * yn + h[2, 2]          # 1 / depth: > 0 in front of the camera
    with np.errstate(divide="ignore", invalid="ignore"):
        X = (h[0, 0] * xn + h[0, 1] * yn + h[0, 2]) / w
        Y = (h[1, 0] * xn + h[1, 1] * yn + h[1, 2]) / w
    # board-frame mm → board-image pixels
    s = px_per_mm or max(4.0, 2.5 * ss * cam.K[0, 0] / max(tc[2], 1.0))
    s = np.ceil(s * board.square_mm) / board.square_mm      # whole pixels per square: an exact picture
    margin = board.square_mm
    img = board.image(s, margin)
    ox, oy = board.corner_origin_mm()
    mx = ((X - ox + margin) * s - 0.5).astype(np.float32)
    my = ((Y - oy + margin) * s - 0.5).astype(np.float32)
    mx[~(w > 0)] = -1e6
    fine = cv2.remap(img, mx, my, cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=128)
    return cv2.resize(fine, (W, H), interpolation=cv2.INTER_AREA)


# ------------------------------------------------------------------ printing
def write_board_image(board: Board | str, path, dpi: float = 300.0, margin_mm: float = 10.0) -> Path:
    """Write the board at paper scale: PNG (with its dpi) or PDF (page = board + margins), atomically."""
    board = parse_board(board) if isinstance(board, str) else board
    path = Path(path)
    if not (dpi > 0 and margin_mm >= 0):
        raise CalibrationError(f"dpi must be > 0 and margin >= 0, got {dpi}, {margin_mm}")
    img = board.image(dpi / 25.4, margin_mm)
    suffix = path.suffix.lower()
    if suffix == ".png":
        atomic_write(path, lambda f: Image.fromarray(img).save(f, format="PNG", dpi=(dpi, dpi)))
    elif suffix == ".pdf":
        import matplotlib  # matplotlib: slow to import, only to plot
        matplotlib.use("Agg")
        from matplotlib.figure import Figure  # matplotlib: slow to import, only to plot
        w_mm, h_mm = (s + 2 * margin_mm for s in board.size_mm)
        fig = Figure(figsize=(w_mm / 25.4, h_mm / 25.4))
        ax = fig.add_axes((0, 0, 1, 1))
        ax.imshow(img, cmap="gray", vmin=0, vmax=255, interpolation="nearest", aspect="auto")
        ax.set_axis_off()
        atomic_write(path, lambda f: fig.savefig(f, format="pdf", dpi=dpi))
    else:
        raise CalibrationError(f"{path}: board image must be .png or .pdf")
    return path


def source_files(spec: str) -> list[str]:
    """Image files of a `--view` argument (glob or folder)."""
    files = expand_source(spec)
    if files is None:
        if Path(spec).is_file():
            return [spec]
        raise CalibrationError(f"no images match {spec}")
    return files
