"""Cameras: OpenCV pinhole + distortion, world→camera extrinsics, rotations.

Camera frame: x right, y down, z forward. Extrinsics map world → camera: X_c = R·X_w + t; camera 0
defines the world. Pixel (0, 0) is the centre of the top-left pixel. Distortion follows OpenCV
(k1 k2 p1 p2 [k3 [k4 k5 k6]]).

A view may be a region of interest cut out of a larger frame (a mirror view): `roi` = (x, y, w, h)
in the source frame and `flip` = the crop is mirrored left-right before use (a mirror reflects the
scene, flipping it makes the virtual camera a proper right-handed pinhole). K, dist and `size`
always describe the view's own image, after cropping and flipping.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .errors import FapcloneError


class CameraError(FapcloneError):
    """Invalid camera parameters."""


# ------------------------------------------------------------------ rotations
def hat(w: np.ndarray) -> np.ndarray:
    """Skew matrix [w]× of w (..., 3) → (..., 3, 3)."""
    w = np.asarray(w, dtype=np.float64)
    if w.shape == (3,):                       # one vector (the fitting loop's steps): no stacking
        x, y, z = float(w[0]), float(w[1]), float(w[2])
        return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    z = np.zeros(w.shape[:-1])
    return np.stack([np.stack([z, -w[..., 2], w[..., 1]], -1),
                     np.stack([w[..., 2], z, -w[..., 0]], -1),
                     np.stack([-w[..., 1], w[..., 0], z], -1)], -2)


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues: axis-angle (..., 3) → rotation (..., 3, 3); Taylor series for small angles."""
    w = np.asarray(w, dtype=np.float64)
    if w.shape == (3,) and np.isfinite(w).all():
        return _so3_exp_one(float(w[0]), float(w[1]), float(w[2]))
    th2 = (w * w).sum(-1)[..., None, None]
    th = np.sqrt(th2)
    small = th2 < 1e-8
    safe = np.where(small, 1.0, th)
    a = np.where(small, 1 - th2 / 6 + th2 ** 2 / 120, np.sin(safe) / safe)
    b = np.where(small, 0.5 - th2 / 24 + th2 ** 2 / 720, (1 - np.cos(safe)) / safe ** 2)
    W = hat(w)
    return np.eye(3) + a * W + b * (W @ W)


def _so3_exp_one(x: float, y: float, z: float) -> np.ndarray:
    """`so3_exp` of one vector in scalar arithmetic (the same formula: I + a·W + b·W², W = [w]×,
    W² = w wᵀ − θ² I; a few Python operations instead of some thirty numpy calls)."""
    th2 = x * x + y * y + z * z
    if th2 < 1e-8:
        a, b = 1 - th2 / 6 + th2 ** 2 / 120, 0.5 - th2 / 24 + th2 ** 2 / 720
    else:
        th = math.sqrt(th2)
        a, b = math.sin(th) / th, (1 - math.cos(th)) / (th * th)
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    return np.array([[1.0 - b * (yy + zz), -a * z + b * xy, a * y + b * xz],
                     [a * z + b * xy, 1.0 - b * (xx + zz), -a * x + b * yz],
                     [-a * y + b * xz, a * x + b * yz, 1.0 - b * (xx + yy)]])


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation (..., 3, 3) → axis-angle (..., 3), angle in [0, π].

    θ = atan2(‖v‖/2, (tr R − 1)/2) with v the antisymmetric part (accurate at every angle); near π
    the axis comes from the symmetric part (R + Rᵀ)/2 − cos θ·I = (1 − cos θ)·a·aᵀ, signed by v.
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape == (3, 3):                     # one rotation away from π: scalar arithmetic
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
        v0, v1, v2 = r21 - r12, r02 - r20, r10 - r01
        sn = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2) / 2
        th = math.atan2(sn, (r00 + r11 + r22 - 1) / 2)
        if th <= np.pi - 1e-3:                # (NaN goes on to the general path)
            f = 0.5 + th ** 2 / 12 if th < 1e-6 else th / (2 * sn)
            return np.array([f * v0, f * v1, f * v2])
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                  R[..., 1, 0] - R[..., 0, 1]], -1)
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1) / 2
    sin = np.linalg.norm(v, axis=-1) / 2
    th = np.arctan2(sin, cos)
    small, near_pi = th < 1e-6, th > np.pi - 1e-3
    factor = np.where(small, 0.5 + th ** 2 / 12, th / (2 * np.where(small | near_pi, 1.0, sin)))
    w = factor[..., None] * v
    if np.any(near_pi):
        Rp, vp, cp, tp = R[near_pi], v[near_pi], cos[near_pi], th[near_pi]
        B = (Rp + np.swapaxes(Rp, -1, -2)) / 2 - cp[..., None, None] * np.eye(3)
        j = np.argmax(np.diagonal(B, axis1=-2, axis2=-1), axis=-1)
        a = np.take_along_axis(B, j[..., None, None].repeat(3, -1), axis=-1)[..., 0]
        a = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-300)
        sgn = np.where((a * vp).sum(-1) < 0, -1.0, 1.0)
        w[near_pi] = (sgn * tp)[..., None] * a
    return w


def so3_log_continuous(R: np.ndarray) -> np.ndarray:
    """(F, 3, 3) rotations → (F, 3) axis-angle vectors continuous in time: each frame takes, of ω
    and its equivalent ω·(1 − 2π/|ω|), the one nearer the previous frame's (a head facing camera 0
    sits near a half-turn, where plain logs jump between ±π)."""
    w = so3_log(R)
    for n in range(1, len(w)):
        th = np.linalg.norm(w[n])
        if th > 1e-9:
            alt = w[n] * (1 - 2 * np.pi / th)
            if np.linalg.norm(alt - w[n - 1]) < np.linalg.norm(w[n] - w[n - 1]):
                w[n] = alt
    return w


# -------------------------------------------------------------------- camera
@dataclass(frozen=True, eq=False)
class Camera:
    """One calibrated view.

    Attributes:
        K: (3, 3) intrinsics [[fx, s, cx], [0, fy, cy], [0, 0, 1]], pixels.
        dist: (D,) OpenCV distortion, D in {0, 4, 5, 8, 12, 14}.
        R: (3, 3) world → camera rotation.
        t: (3,) world → camera translation, mm.
        size: (width, height) of the view's image, pixels.
        roi: optional (x, y, w, h) crop of a source frame holding this view.
        flip: whether the crop is mirrored left-right (mirror view).
        name: label of the view.
    """

    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    size: tuple[int, int]
    roi: tuple[int, int, int, int] | None = None
    flip: bool = False
    name: str = ""

    def __post_init__(self):
        K = np.asarray(self.K, dtype=np.float64)
        dist = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        R = np.asarray(self.R, dtype=np.float64)
        t = np.asarray(self.t, dtype=np.float64).reshape(-1)
        if K.shape != (3, 3):
            raise CameraError(f"camera {self.name!r}: K must be 3x3, got {K.shape}")
        if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise CameraError(f"camera {self.name!r}: focal lengths must be positive and finite")
        if not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
            raise CameraError(f"camera {self.name!r}: K must be upper triangular with K[2] = (0, 0, 1)")
        if dist.size not in (0, 4, 5, 8, 12, 14) or not np.all(np.isfinite(dist)):
            raise CameraError(f"camera {self.name!r}: distortion must have 0, 4, 5, 8, 12 or 14 finite "
                              f"coefficients, got {dist.size}")
        if R.shape != (3, 3) or not np.all(np.isfinite(R)) or \
                not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise CameraError(f"camera {self.name!r}: R must be a 3x3 rotation matrix")
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise CameraError(f"camera {self.name!r}: t must have 3 finite values, got {t.shape}")
        size = tuple(int(s) for s in self.size)
        if len(size) != 2 or min(size) <= 0:
            raise CameraError(f"camera {self.name!r}: size must be (width, height) > 0, got {self.size}")
        if self.roi is not None:
            roi = tuple(int(v) for v in self.roi)
            if len(roi) != 4 or roi[2] <= 0 or roi[3] <= 0 or roi[0] < 0 or roi[1] < 0:
                raise CameraError(f"camera {self.name!r}: roi must be (x, y, w, h) with w, h > 0")
            if (roi[2], roi[3]) != size:
                raise CameraError(f"camera {self.name!r}: roi size {roi[2:]} differs from image size {size}")
            object.__setattr__(self, "roi", roi)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "size", size)
        object.__setattr__(self, "flip", bool(self.flip))

    @property
    def width(self) -> int:
        return self.size[0]

    @property
    def height(self) -> int:
        return self.size[1]

    @cached_property
    def _coefficients(self) -> tuple[float, ...]:
        """fx, skew, cx, fy, cy, then k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4 (zero-padded), as floats
        converted once rather than on every projection of the fitting loop (on its small tensors
        the conversion is a measurable share of a projection)."""
        d = np.zeros(14)
        d[: self.dist.size] = self.dist
        if np.any(d[12:]):
            raise CameraError("tilted-sensor distortion (tauX, tauY) is not supported")
        K = self.K
        return tuple(float(v) for v in (K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2], *d[:12]))

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in world coordinates, −Rᵀt."""
        return -self.R.T @ self.t

    def to_camera(self, Xw: np.ndarray) -> np.ndarray:
        """World points (..., 3) → camera frame (..., 3)."""
        return np.asarray(Xw, dtype=np.float64) @ self.R.T + self.t

    def project(self, Xw: np.ndarray) -> np.ndarray:
        """World points (..., 3) → pixels (..., 2), with distortion (OpenCV's projectPoints)."""
        return project_camera_points(self, self.to_camera(Xw))


def distort(cam: Camera, xn: np.ndarray) -> np.ndarray:
    """Normalised image points (..., 2) → distorted normalised points (..., 2), OpenCV model."""
    xn = np.asarray(xn, dtype=np.float64)
    xd, yd, _, _ = distortion_terms(xn[..., 0], xn[..., 1], cam._coefficients[5:])
    return np.stack([xd, yd], -1)


def project_camera_points(cam: Camera, Xc: np.ndarray) -> np.ndarray:
    """Camera-frame points (..., 3) → pixels (..., 2). Points behind the camera give NaN."""
    Xc = np.asarray(Xc, dtype=np.float64)
    z = Xc[..., 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        xn = np.where(z > 1e-9, Xc[..., :2] / z, np.nan)
    xd = distort(cam, xn)
    K = cam.K
    u = K[0, 0] * xd[..., 0] + K[0, 1] * xd[..., 1] + K[0, 2]
    v = K[1, 1] * xd[..., 1] + K[1, 2]
    return np.stack([u, v], -1)


def look_at(eye, target, up=(0.0, 1.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """World → camera (R, t) for a camera at `eye` looking at `target`, image-up along world `up`."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, -up)
    if np.linalg.norm(x) < 1e-9:
        raise CameraError("look_at: viewing direction parallel to up")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ eye


# ------------------------------------------------- projection Jacobian, pyramid
# The lens model is written once: `distortion_terms`/`distortion_jacobian` are plain arithmetic,
# run on numpy arrays here, compiled on scalars by the fitting loop's kernels (render.shading), and
# on torch tensors by the tests' autograd references (tests/torch_refs.py).
def distortion_terms(x, y, c):
    """OpenCV distortion of normalised points: xd, yd and the radial factor and its derivative.

    The one formula of the lens model, plain arithmetic so that it runs on numpy arrays, the
    tests' torch tensors and, compiled (`numba.njit(distortion_terms)`), on the scalars of the fitting loop's
    kernels. Terms with zero coefficients are skipped: the common 5-coefficient model costs half.

    Args:
        x, y: normalised coordinates (any shape, or scalars).
        c: the 12 coefficients k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4 (`Camera._coefficients[5:]`).
    Returns:
        xd, yd, radial, drad (d radial / d r², both for `distortion_jacobian`).
    """
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7], c[8], c[9], c[10], c[11]
    xx, yy, xy = x * x, y * y, x * y
    r2 = xx + yy
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    drad = k1 + r2 * (2 * k2 + 3 * k3 * r2)                   # d radial / d r2
    if k4 != 0 or k5 != 0 or k6 != 0:
        den = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
        dden = k4 + r2 * (2 * k5 + 3 * k6 * r2)
        drad = (drad * den - radial * dden) / (den * den)
        radial = radial / den
    xd, yd = x * radial, y * radial
    if p1 != 0 or p2 != 0:
        xd = xd + 2 * p1 * xy + p2 * (r2 + 2 * xx)
        yd = yd + p1 * (r2 + 2 * yy) + 2 * p2 * xy
    if s1 != 0 or s2 != 0 or s3 != 0 or s4 != 0:
        xd = xd + s1 * r2 + s2 * r2 * r2
        yd = yd + s3 * r2 + s4 * r2 * r2
    return xd, yd, radial, drad


def distortion_jacobian(x, y, radial, drad, c):
    """(j_xx, j_xy, j_yx, j_yy) = d(xd, yd)/d(x, y) from `distortion_terms`' radial, drad (same
    array types; compiled alike)."""
    p1, p2, s1, s2, s3, s4 = c[2], c[3], c[8], c[9], c[10], c[11]
    xx, yy, xy = x * x, y * y, x * y
    r2 = xx + yy
    j_xx, j_yy = radial + 2 * xx * drad, radial + 2 * yy * drad
    j_xy = 2 * xy * drad
    if p1 != 0 or p2 != 0:
        j_xx = j_xx + 2 * p1 * y + 6 * p2 * x
        j_yy = j_yy + 6 * p1 * y + 2 * p2 * x
        j_xy = j_xy + 2 * p1 * x + 2 * p2 * y
    j_yx = j_xy
    if s1 != 0 or s2 != 0 or s3 != 0 or s4 != 0:
        dpr, dpr_y = 2 * (s1 + 2 * s2 * r2), 2 * (s3 + 2 * s4 * r2)   # 2 d(prism)/d r2
        j_xx, j_xy = j_xx + dpr * x, j_xy + dpr * y
        j_yx, j_yy = j_yx + dpr_y * x, j_yy + dpr_y * y
    return j_xx, j_xy, j_yx, j_yy


def _distortion(cam: Camera, x, y):
    """Distorted (xd, yd) of normalised x, y, and a function giving the Jacobian entries
    (j_xx, j_xy, j_yx, j_yy) (computed only when called)."""
    c = cam._coefficients[5:]
    xd, yd, radial, drad = distortion_terms(x, y, c)
    return xd, yd, lambda: distortion_jacobian(x, y, radial, drad, c)


def project_jacobian(cam: Camera, Xc):
    """Pixels of camera-frame points and the projection Jacobian, with distortion.

    Args:
        Xc: (..., 3) camera-frame points (z > 0).
    Returns:
        uv: (..., 2) pixels (as `project_camera_points`, no NaN masking: the caller masks z <= 0);
        J: (..., 2, 3) d uv / d Xc.
    """
    iz = 1.0 / Xc[..., 2]
    x, y = Xc[..., 0] * iz, Xc[..., 1] * iz
    xd, yd, jacobian = _distortion(cam, x, y)
    j_xx, j_xy, j_yx, j_yy = jacobian()
    fx, s, cx, fy, cy = cam._coefficients[:5]
    u = fx * xd + s * yd + cx
    v = fy * yd + cy
    # d uv / d xn = Kp · Jd, Kp = [[fx, s], [0, fy]]; d xn / d Xc = [[iz, 0, −x iz], [0, iz, −y iz]]
    a00, a01 = (fx * j_xx + s * j_yx) * iz, (fx * j_xy + s * j_yy) * iz
    a10, a11 = fy * j_yx * iz, fy * j_yy * iz
    J = np.stack([a00, a01, -(a00 * x + a01 * y), a10, a11, -(a10 * x + a11 * y)], -1)
    return np.stack([u, v], -1), J.reshape(*J.shape[:-1], 2, 3)


def project_vjp(cam: Camera, Xc):
    """Pixels of camera-frame points and the vector-Jacobian product of the projection.

    The fitting loop's chain rule: g · d uv / d Xc without forming the (N, 2, 3) Jacobian of
    `project_jacobian` (the same derivative, fewer operations).

    Args:
        Xc: (N, 3) camera-frame points (z > 0).
    Returns:
        uv: (N, 2) pixels (as `project_jacobian`);
        vjp: a function g (..., N, 2) (d/du, d/dv of a function of the pixel; leading dimensions
        broadcast) → (..., N, 3) its derivative with respect to Xc.
    """
    iz = 1.0 / Xc[:, 2]
    x, y = Xc[:, 0] * iz, Xc[:, 1] * iz
    xd, yd, jacobian = _distortion(cam, x, y)
    fx, s, cx, fy, cy = cam._coefficients[:5]

    def vjp(g):
        j_xx, j_xy, j_yx, j_yy = jacobian()
        gx, gy = g[..., 0], g[..., 1]
        hx, hy = gx * fx, gx * s + gy * fy                             # g · Kp
        bx = (hx * j_xx + hy * j_yx) * iz
        by = (hx * j_xy + hy * j_yy) * iz
        return np.stack([bx, by, -(bx * x + by * y)], -1)

    return np.stack([fx * xd + s * yd + cx, fy * yd + cy], -1), vjp


def scaled_camera(cam: Camera, scale: float) -> Camera:
    """The camera of a pyramid level: the image resized by `scale` (0.5 = one level down).

    Pixel centres stay at integer coordinates: u' = scale·(u + 0.5) − 0.5, so fx, fy, skew scale and
    cx' = scale·(cx + 0.5) − 0.5. The size is rounded (cv2.resize / cv2.pyrDown sizes); the ROI of
    a mirror view is dropped (the level image is already cut out).
    """
    if not (np.isfinite(scale) and scale > 0):
        raise CameraError(f"pyramid scale must be a positive number, got {scale}")
    K = cam.K.copy()
    K[0, :2] *= scale
    K[1, 1] *= scale
    K[0, 2] = scale * (cam.K[0, 2] + 0.5) - 0.5
    K[1, 2] = scale * (cam.K[1, 2] + 0.5) - 0.5
    size = (max(1, int(round(cam.width * scale))), max(1, int(round(cam.height * scale))))
    return Camera(K=K, dist=cam.dist, R=cam.R, t=cam.t, size=size, flip=cam.flip, name=cam.name)


def cropped_camera(cam: Camera, box: tuple[int, int, int, int]) -> Camera:
    """The camera of the window `box` = (x, y, w, h) (integer pixels, inside `cam`'s image) of its
    image: the principal point moved by (−x, −y), the size (w, h); pixel (i, j) of the window is
    pixel (x + i, y + j) of the image. The ROI is dropped (the window is already cut out)."""
    x, y, w, h = (int(v) for v in box)
    if w <= 0 or h <= 0 or x < 0 or y < 0 or x + w > cam.width or y + h > cam.height:
        raise CameraError(f"camera {cam.name!r}: window {box} is not inside its {cam.width}x{cam.height} image")
    K = cam.K.copy()
    K[0, 2] -= x
    K[1, 2] -= y
    return Camera(K=K, dist=cam.dist, R=cam.R, t=cam.t, size=(w, h), flip=cam.flip, name=cam.name)


def sample_grid(cam: Camera, stride: int = 1) -> Camera:
    """The camera whose pixel grid is the sample grid of the fitting loop.

    Its pixel (i, j) is the point (stride·i + 0.5, stride·j + 0.5) of `cam`'s image: samples sit at
    the centres of the bilinear interpolation cells, where the interpolated image is smooth (at
    pixel centres its derivative jumps). Size: the points that stay inside [0, W − 1] × [0, H − 1].
    """
    s = int(stride)
    if s < 1:
        raise CameraError(f"sample stride must be an integer >= 1, got {stride}")
    K = cam.K.copy()
    K[0, :2] /= s
    K[1, 1] /= s
    K[0, 2] = (cam.K[0, 2] - 0.5) / s
    K[1, 2] = (cam.K[1, 2] - 0.5) / s
    size = ((cam.width - 2) // s + 1, (cam.height - 2) // s + 1)
    if min(size) < 1 or cam.width < 2 or cam.height < 2:
        raise CameraError(f"camera {cam.name!r}: image too small for a sample grid")
    return Camera(K=K, dist=cam.dist, R=cam.R, t=cam.t, size=size, flip=cam.flip, name=cam.name)


def grid_to_image(pix, stride: int = 1):
    """Sample-grid pixels (..., 2) of `sample_grid(cam, stride)` → positions in cam's image."""
    return np.asarray(pix, dtype=np.float64) * int(stride) + 0.5
