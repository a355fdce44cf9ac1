"""Overlays (OpenCV drawing): the model projected through a Camera over video frames, and a
side-by-side compositor (the paper's Fig. 4: wireframe, feature points and lip contours of the fitted
clone over the front and profile views).

Images are (H, W, 3) uint8 RGB (colours are RGB triples; float images are read as 0..1, grey ones
are repeated to RGB); every function returns a new image.
Coordinates are drawn with 1/16-pixel precision (cv2 `shift` = 4), pixel (0, 0) being the centre of
the top-left pixel as in `render.camera`. The head pose maps model → world:
X_w = exp([rotation]×)·X + translation.
"""
from __future__ import annotations

import cv2
import numpy as np

from .camera import Camera, so3_exp
from .clone import PARTS, Clone
from .errors import FapcloneError

SHIFT = 4
_SCALE = 1 << SHIFT

#: Lip contours as MPEG-4 feature points: (upper lip, lower lip) of the outer and inner contours,
#: each drawn corner to corner, ordered by the neutral x coordinate.
OUTER_LIP = (("8.3", "8.4", "8.1", "8.5", "8.6", "8.9", "8.10"), ("8.3", "8.4", "8.2", "8.7", "8.8"))
INNER_LIP = (("2.4", "2.5", "2.2", "2.6", "2.7"), ("2.4", "2.5", "2.3", "2.8", "2.9"))


class OverlayError(FapcloneError):
    """Invalid overlay input (image, points)."""


# ----------------------------------------------------------------- geometry
def posed_vertices(clone: Clone, P, rotation, translation) -> np.ndarray:
    """(V, 3) world positions of the clone's vertices at posture P (p,) and head pose."""
    return pose_points(clone.vertices(P), rotation, translation)


def pose_points(X: np.ndarray, rotation, translation) -> np.ndarray:
    """Model points (..., 3) → world (..., 3) under the head pose (axis-angle (3,), mm (3,))."""
    rotation = np.asarray(rotation, dtype=np.float64).reshape(-1)
    translation = np.asarray(translation, dtype=np.float64).reshape(-1)
    if rotation.shape != (3,) or translation.shape != (3,):
        raise OverlayError(f"head pose needs a (3,) rotation and a (3,) translation, got "
                           f"{rotation.shape} and {translation.shape}")
    return np.asarray(X, dtype=np.float64) @ so3_exp(rotation).T + translation


def project_feature_points(clone: Clone, camera: Camera, P, rotation, translation) -> np.ndarray:
    """(F, 2) pixels of the clone's feature points (order of clone.fp_labels) in `camera`."""
    return camera.project(pose_points(clone.feature_points(P), rotation, translation))


# ------------------------------------------------------------------ drawing
def _check_image(image) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] != 3:
        raise OverlayError(f"image must be (H, W, 3) or (H, W), got {img.shape}")
    if img.dtype != np.uint8:
        img = (np.clip(np.asarray(img, dtype=np.float32), 0, 1) * 255 + 0.5).astype(np.uint8)
    return np.ascontiguousarray(img).copy()


def _fixed(uv: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(uv, dtype=np.float64) * _SCALE).astype(np.int32)


def draw_points(image, uv, color=(255, 220, 0), radius: float = 1.5, labels=None,
                font_scale: float = 0.3) -> np.ndarray:
    """Filled antialiased discs centred on the pixels uv (N, 2) (NaN rows are skipped).

    labels: optional N strings written beside the points.
    """
    img = _check_image(image)
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    r = max(int(round(radius * _SCALE)), 1)
    for i, p in enumerate(uv):
        if not np.all(np.isfinite(p)):
            continue
        c = tuple(int(v) for v in _fixed(p))
        cv2.circle(img, c, r, color, -1, cv2.LINE_AA, SHIFT)
        if labels is not None:
            cv2.putText(img, str(labels[i]), (int(p[0] + radius + 1), int(p[1] - radius)),
                        cv2.FONT_HERSHEY_SIMPLEX, font_scale, color, 1, cv2.LINE_AA)
    return img


def draw_polylines(image, lines, color=(255, 0, 0), thickness: int = 1, closed: bool = False) -> np.ndarray:
    """Antialiased polylines: `lines` is a list of (n_i, 2) pixel arrays (rows with NaN dropped)."""
    img = _check_image(image)
    pts = [_fixed(ln[np.all(np.isfinite(ln), 1)]).reshape(-1, 1, 2) for ln in
           (np.asarray(ln, dtype=np.float64).reshape(-1, 2) for ln in lines)]
    pts = [p for p in pts if len(p) >= 2]
    if pts:
        cv2.polylines(img, pts, closed, color, thickness, cv2.LINE_AA, SHIFT)
    return img


def front_faces(clone: Clone, camera: Camera, Xw: np.ndarray, parts=("skin",)) -> np.ndarray:
    """(T',) indices of the triangles of `parts` that face the camera (back faces culled)."""
    keep = np.isin(clone.part, [PARTS.index(p) for p in parts])
    tri = np.flatnonzero(keep[clone.faces].all(1))
    Xc = camera.to_camera(Xw)
    a, b, c = (Xc[clone.faces[tri, k]] for k in range(3))
    n = np.cross(b - a, c - a)
    return tri[(n * a).sum(1) < 0]


def draw_wireframe(image, clone: Clone, camera: Camera, P, rotation, translation,
                   color=(0, 255, 120), thickness: int = 1, parts=("skin",)) -> np.ndarray:
    """The mesh edges of the front-facing triangles of `parts` (no occlusion test)."""
    Xw = posed_vertices(clone, P, rotation, translation)
    tri = clone.faces[front_faces(clone, camera, Xw, parts)]
    edges = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), 1)
    edges = np.unique(edges, axis=0)
    uv = camera.project(Xw)
    return draw_polylines(image, list(uv[edges]), color, thickness)


def lip_contours(clone: Clone) -> list[list[int]]:
    """Feature-point rows of the lip contours the clone has: outer and inner, upper and lower lip
    each as a corner-to-corner chain ordered by the neutral x coordinate."""
    F0, _ = clone.fp_basis()
    chains = []
    for labels in (*OUTER_LIP, *INNER_LIP):
        rows = [clone.fp_labels.index(s) for s in labels if s in clone.fp_labels]
        if len(rows) >= 2:
            chains.append(sorted(rows, key=lambda i: F0[i, 0]))
    return chains


def draw_lip_contours(image, clone: Clone, camera: Camera, P, rotation, translation,
                      color=(255, 60, 60), thickness: int = 1) -> np.ndarray:
    """The outer and inner lip contours through the projected lip feature points."""
    uv = project_feature_points(clone, camera, P, rotation, translation)
    return draw_polylines(image, [uv[c] for c in lip_contours(clone)], color, thickness)


def draw_feature_points(image, clone: Clone, camera: Camera, P, rotation, translation,
                        color=(255, 220, 0), radius: float = 1.5, labels: bool = False) -> np.ndarray:
    """The clone's feature points projected into `camera` (optionally labelled "8.3")."""
    uv = project_feature_points(clone, camera, P, rotation, translation)
    return draw_points(image, uv, color, radius, clone.fp_labels if labels else None)


def draw_model(image, clone: Clone, camera: Camera, P, rotation, translation, wireframe: bool = True,
               points: bool = True, lips: bool = True) -> np.ndarray:
    """Fig. 4 overlay: wireframe, then lip contours, then feature points."""
    img = _check_image(image)
    if wireframe:
        img = draw_wireframe(img, clone, camera, P, rotation, translation)
    if lips:
        img = draw_lip_contours(img, clone, camera, P, rotation, translation)
    if points:
        img = draw_feature_points(img, clone, camera, P, rotation, translation)
    return img


# --------------------------------------------------------------- composing
def side_by_side(images, labels=None, height: int | None = None, gap: int = 2,
                 gap_color=(0, 0, 0), font_scale: float = 0.45) -> np.ndarray:
    """Images (each (H_i, W_i, 3) or (H_i, W_i)) resized to a common height and put in a row.

    Args:
        images: N images.
        labels: optional N captions written at each panel's top-left on a dark band.
        height: common height (default: the largest).
        gap: pixels between panels.
    Returns:
        (height, ΣW_i' + gap·(N − 1), 3) uint8 RGB.
    """
    imgs = [_check_image(im) for im in images]
    if not imgs:
        raise OverlayError("side_by_side needs at least one image")
    if labels is not None and len(labels) != len(imgs):
        raise OverlayError(f"side_by_side: {len(labels)} labels for {len(imgs)} images")
    H = int(height or max(im.shape[0] for im in imgs))
    panels = []
    for i, im in enumerate(imgs):
        if im.shape[0] != H:
            w = max(1, int(round(im.shape[1] * H / im.shape[0])))
            im = cv2.resize(im, (w, H), interpolation=cv2.INTER_AREA if im.shape[0] > H else cv2.INTER_LINEAR)
        if labels is not None and labels[i]:
            (tw, th), base = cv2.getTextSize(str(labels[i]), cv2.FONT_HERSHEY_SIMPLEX, font_scale, 1)
            band = im[: th + base + 4, : tw + 6]
            band[:] = (band * 0.4).astype(np.uint8)
            cv2.putText(im, str(labels[i]), (3, th + 2), cv2.FONT_HERSHEY_SIMPLEX, font_scale,
                        (255, 255, 255), 1, cv2.LINE_AA)
        panels.append(im)
        if gap and i < len(imgs) - 1:
            panels.append(np.full((H, gap, 3), gap_color, np.uint8))
    return np.concatenate(panels, axis=1)


def overlay_frame(image, clone, camera, P, rotation, translation, alpha: float = 0.35) -> np.ndarray:
    """(H, W, 3) uint8 RGB: the fitted wireframe blended at `alpha` over the image, then the lip
    contours and feature points drawn opaque (render.overlay)."""
    wire = draw_wireframe(image, clone, camera, P, rotation, translation)
    img = (image * (1 - alpha) + wire * alpha + 0.5).astype(np.uint8)
    img = draw_lip_contours(img, clone, camera, P, rotation, translation)
    return draw_feature_points(img, clone, camera, P, rotation, translation)
