"""Synthetic recordings: a clone speaking (speech-like P trajectory) and moving its head, filmed by
two calibrated views (front + profile) and rendered by the lit OpenGL path (`render.gl`), never by
the tracker's own shading code, so tracking tests do not reward an inverse crime.

Trajectory: random phone sequences drawn from the clone's capture visemes (`Clone.visemes`,
label → P) at 10–15 phones/s. Each phone is a knot of a monotone cubic (PCHIP) per parameter, at
its centre; coarticulation pulls each non-bilabial target towards its neighbours (undershoot).
Bilabials (labels containing p, b or m) are real closures: P is exactly the captured posture for
2–3 consecutive frames. Short pauses ("sil", the neutral closed-lips posture P = 0) occur now and
then, and the sequence starts and ends on one.

Head motion: smooth sums of low-frequency sinusoids, rotation offsets (model frame, about the
model origin) within ±8° and translation offsets within ±15 mm, around a base pose facing camera 0:
rotation_n = log(R_base·exp([δω_n]×)) made continuous in time (the base pose is a half-turn about x,
so successive axis-angle vectors are unwrapped instead of being folded into |ω| ≤ π),
translation_n = t_base + δt_n.

Rig: camera 0 (front) is the world; camera 1 looks at the same face centre from `profile_deg`
(default 75°) on the face's own left (+x), at the same distance. Focal length from the clone's
feature-point box so that the face fills most of the frame with room for the head motion. Small
off-centre principal points and mild lens distortion make the calibration matter.

Output folder: view0.mp4, view1.mp4, calib.json (`tracker.rig.calibration.save_calibration`) and
groundtruth.npz (see `write_groundtruth`).
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from render.camera import Camera, look_at, so3_exp, so3_log_continuous
from render.clone import Clone, face_box  # noqa: F401 - face_box: re-exported for older callers
from render.errors import FapcloneError
from render.files import Outputs, atomic_write
from render.overlay import pose_points, side_by_side

from tracker.rig.calibration import save_calibration
from tracker.rig.video import VideoWriter

#: Letters that make a viseme label a bilabial (held closure).
BILABIAL_LETTERS = ("p", "b", "m")
#: groundtruth.npz stores `points` only under this many float32 values.
MAX_POINT_VALUES = 64_000_000 // 4
#: Upper bounds of the options, so that no input makes the tool run for days: an hour of video,
#: 4096-pixel frames, a blur of 50 pixels (a larger kernel only costs time), 240 fps.
MAX_SECONDS = 3600.0
MAX_EDGE = 4096
MAX_BLUR = 50.0
MAX_FPS = 240.0


class SynthError(FapcloneError):
    """Invalid synthesis options."""


@dataclass(frozen=True)
class SynthOptions:
    """What `synthesize` makes.

    Attributes:
        seconds, fps: duration and frame rate.
        seed: random seed (trajectory, head motion, noise).
        width, height: image size of both views.
        noise: std of additive Gaussian noise, fraction of full scale (2/255 ≈ 0.008).
        blur: Gaussian blur sigma in pixels (0: none).
        light_drift: G, relative lighting gain going smoothly from 1 − G to 1 + G.
        blackout: (start, count) frames replaced by black in every view, or None.
        profile_deg: azimuth of the profile camera (60–90).
        distance: camera-to-face distance, mm.
        rate: (min, max) phones per second.
        rotation_deg, translation_mm: head-motion bounds.
        texture_size: the key textures are resized once to this edge (GL mipmaps make a
            1024² and a 512² texture render alike at 320×240; None keeps the clone's).
    """

    seconds: float = 2.0
    fps: float = 25.0
    seed: int = 0
    width: int = 320
    height: int = 240
    noise: float = 0.0
    blur: float = 0.0
    light_drift: float = 0.0
    blackout: tuple[int, int] | None = None
    profile_deg: float = 75.0
    distance: float = 600.0
    rate: tuple[float, float] = (10.0, 15.0)
    rotation_deg: float = 8.0
    translation_mm: float = 15.0
    texture_size: int | None = 512

    def __post_init__(self):
        checks = [
            (np.isfinite(self.seconds) and 0 < self.seconds <= MAX_SECONDS,
             f"seconds must be in (0, {MAX_SECONDS:g}], got {self.seconds}"),
            (np.isfinite(self.fps) and 1 <= self.fps <= MAX_FPS, f"fps must be in 1..{MAX_FPS:g}, got {self.fps}"),
            (16 <= self.width <= MAX_EDGE and 16 <= self.height <= MAX_EDGE,
             f"image size must be 16..{MAX_EDGE} pixels a side, got {self.width}x{self.height}"),
            (np.isfinite(self.noise) and 0 <= self.noise < 1, f"noise must be in [0, 1), got {self.noise}"),
            (np.isfinite(self.blur) and 0 <= self.blur <= MAX_BLUR,
             f"blur must be in [0, {MAX_BLUR:g}] pixels, got {self.blur}"),
            (np.isfinite(self.light_drift) and 0 <= self.light_drift < 1,
             f"light drift must be in [0, 1), got {self.light_drift}"),
            (np.isfinite(self.profile_deg) and 0 < self.profile_deg <= 120,
             f"profile angle must be in (0, 120] degrees, got {self.profile_deg}"),
            (np.isfinite(self.distance) and 100 < self.distance <= 1e5,
             f"camera distance must be in (100, 1e5] mm, got {self.distance}"),
            (np.all(np.isfinite(self.rate)) and 0 < self.rate[0] <= self.rate[1] <= 100,
             f"phone rate must be 0 < min <= max <= 100, got {self.rate}"),
            (0 <= self.seed < 2 ** 63, f"seed must be in 0..2^63-1, got {self.seed}"),
        ]
        for ok, msg in checks:
            if not ok:
                raise SynthError(msg)
        if self.blackout is not None:
            s, c = (int(v) for v in self.blackout)
            if s < 0 or c < 1:
                raise SynthError(f"blackout needs START >= 0 and COUNT >= 1, got {s}:{c}")
            object.__setattr__(self, "blackout", (s, c))

    @property
    def n_frames(self) -> int:
        return max(1, int(round(self.seconds * self.fps)))


# -------------------------------------------------------------- trajectory
def is_bilabial(label: str) -> bool:
    return any(ch in label for ch in BILABIAL_LETTERS)


def capture_visemes(clone: Clone) -> dict[str, np.ndarray]:
    """label → (p,) posture of the clone's capture visemes; SynthError when the clone has none."""
    if not clone.visemes:
        raise SynthError(f"clone {clone.name!r} has no capture visemes (Clone.visemes)")
    return {k: v.copy() for k, v in clone.visemes.items()}          # validated (p,) by Clone


def speech_trajectory(clone: Clone, n_frames: int, fps: float, rng: np.random.Generator,
                      rate=(10.0, 15.0), coarticulation: float = 0.2, pause_prob: float = 0.06):
    """A speech-like P trajectory.

    Returns:
        P: (n_frames, p) float64; phones: list of (label, first_frame, last_frame) of each phone's
        target (bilabials: the held closure frames, others: the frame nearest the target).
    """
    visemes = capture_visemes(clone)
    neutral = visemes.get("sil", np.zeros(clone.n_params))
    labels = [k for k in visemes if k != "sil"]
    if not labels:
        raise SynthError(f"clone {clone.name!r} has no speech visemes besides 'sil'")
    T = (n_frames - 1) / fps
    knots: list[tuple[float, np.ndarray, bool]] = [(0.0, neutral, True)]
    phones: list[tuple[str, int, int]] = [("sil", 0, 0)]
    t = 0.5 / rng.uniform(*rate)
    while True:
        label = str(rng.choice(labels)) if rng.random() > pause_prob else "sil"
        d = 1.0 / rng.uniform(*rate) if label != "sil" else rng.uniform(0.12, 0.3)
        centre = t + d / 2
        if centre > T - 0.05:
            break
        last = knots[-1][0]
        if is_bilabial(label):
            hold = int(rng.integers(2, 4))
            n0 = max(int(np.ceil(centre * fps - (hold - 1) / 2)), int(np.floor(last * fps + 1e-9)) + 1)
            n1 = n0 + hold - 1
            if n1 / fps > T - 0.05:
                break
            knots += [(n0 / fps, visemes[label], True), (n1 / fps, visemes[label], True)]
            phones.append((label, n0, n1))
            t = n1 / fps + d / 2
        else:
            centre = max(centre, last + 0.5 / fps)
            knots.append((centre, visemes[label], label == "sil"))
            n = int(round(centre * fps))
            phones.append((label, n, n))
            t = centre + d / 2
    knots.append((T, neutral, True))
    phones.append(("sil", n_frames - 1, n_frames - 1))
    times = np.array([k[0] for k in knots])
    vals = np.array([k[1] for k in knots])
    exact = np.array([k[2] for k in knots])
    # coarticulation: undershoot non-exact targets towards the mean of their neighbours
    co = vals.copy()
    inner = np.flatnonzero(~exact)
    co[inner] = (1 - coarticulation) * vals[inner] + coarticulation * 0.5 * (vals[inner - 1] + vals[inner + 1])
    if len(times) < 2 or n_frames == 1:
        return np.repeat(neutral[None], n_frames, 0), phones
    from scipy.interpolate import PchipInterpolator   # scipy only when speech is synthesised

    P = PchipInterpolator(times, co, axis=0)(np.arange(n_frames) / fps)
    for label, n0, n1 in phones:   # exact at held closures (PCHIP is flat there, snap the rounding)
        if is_bilabial(label) or label == "sil":
            P[n0:n1 + 1] = visemes.get(label, neutral)
    return P, phones


def smooth_motion(n_frames: int, fps: float, rng: np.random.Generator, bound: float, dims: int = 3,
                  freqs=(0.08, 0.6)) -> np.ndarray:
    """(n_frames, dims) smooth random signals (sums of 3 sinusoids), each peaking at 60–100 % of
    `bound` in absolute value over the sequence."""
    t = np.arange(n_frames) / fps
    out = np.zeros((n_frames, dims))
    for d in range(dims):
        f = rng.uniform(*freqs, 3)
        a = rng.uniform(0.3, 1.0, 3)
        ph = rng.uniform(0, 2 * np.pi, 3)
        out[:, d] = (a * np.sin(2 * np.pi * f * t[:, None] + ph)).sum(1)
        peak = np.abs(out[:, d]).max()
        if peak > 1e-12:
            out[:, d] *= bound * rng.uniform(0.6, 1.0) / peak
    return out


# --------------------------------------------------------------------- rig
def rig(clone: Clone, width: int = 320, height: int = 240, distance: float = 600.0,
        profile_deg: float = 75.0, margin_mm: float = 20.0, lens: bool = True):
    """Two cameras (front = world, profile) framing the clone, and the base head pose.

    Returns:
        cameras: [front, profile]; rotation: (3,) base axis-angle model → world (facing camera 0);
        translation: (3,) base translation putting the face-box centre at (0, 0, distance).
    """
    from render.gl import FACING_ROTATION  # OpenGL (pyrender): loaded only to render

    centre, size = face_box(clone)
    f = min(width * distance / (size[0] + 2 * margin_mm), height * distance / (size[1] + 2 * margin_mm),
            width * distance / (size[2] + 2 * margin_mm))
    rotation = FACING_ROTATION.copy()
    target = np.array([0.0, 0.0, distance])
    translation = target - so3_exp(rotation) @ centre
    a = np.radians(profile_deg)
    eye1 = target + distance * np.array([np.sin(a), 0.0, -np.cos(a)])
    R1, t1 = look_at(eye1, target, up=(0.0, 1.0, 0.0))
    views = [(np.eye(3), np.zeros(3), (0.6, -0.4), (-0.05, 0.02, 0.0005, -0.0004, 0.0)),
             (R1, t1, (-0.7, 0.5), (-0.04, 0.015, -0.0003, 0.0005, 0.0))]
    cams = []
    for i, (R, t, (dx, dy), dist) in enumerate(views):
        K = np.array([[f, 0, (width - 1) / 2 + dx * lens * width / 100],
                      [0, f * (1 + 0.002 * lens), (height - 1) / 2 + dy * lens * height / 100],
                      [0, 0, 1]])
        cams.append(Camera(K, dist if lens else (), R, t, (width, height), name=("front", "profile")[i]))
    return cams, rotation, translation


# --------------------------------------------------------------- recording
def light_gains(n_frames: int, drift: float) -> np.ndarray:
    """(n_frames,) lighting gain going smoothly from 1 − drift to 1 + drift."""
    s = np.linspace(0.0, 1.0, n_frames) if n_frames > 1 else np.zeros(1)
    return 1.0 - drift * np.cos(np.pi * s)


def degrade(img: np.ndarray, rng: np.random.Generator, noise: float = 0.0, blur: float = 0.0) -> np.ndarray:
    """Camera effects on an (H, W, 3) uint8 image: Gaussian blur (sigma px), then additive noise."""
    if blur > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur)
    if noise > 0:
        n = rng.standard_normal(img.shape, dtype=np.float32) * np.float32(noise * 255.0)
        img = np.clip(img + n + 0.5, 0, 255).astype(np.uint8)
    return img


@dataclass
class Recording:
    """A synthetic recording's ground truth (before rendering)."""
    cameras: list
    P: np.ndarray            # (F, p)
    rotation: np.ndarray     # (F, 3)
    translation: np.ndarray  # (F, 3)
    gain: np.ndarray         # (F,)
    blackout: np.ndarray     # (F,) bool
    phones: list


def plan(clone: Clone, opt: SynthOptions) -> Recording:
    """Draw the trajectory, head motion, lighting and blackout of a recording (no rendering)."""
    rng = np.random.default_rng(opt.seed)
    F = opt.n_frames
    P, phones = speech_trajectory(clone, F, opt.fps, rng, opt.rate)
    cams, rot0, trans0 = rig(clone, opt.width, opt.height, opt.distance, opt.profile_deg)
    dw = smooth_motion(F, opt.fps, rng, np.radians(opt.rotation_deg))
    dt = smooth_motion(F, opt.fps, rng, opt.translation_mm)
    R = so3_exp(rot0) @ so3_exp(dw)
    black = np.zeros(F, bool)
    if opt.blackout is not None:
        s, c = opt.blackout
        if s >= F:
            raise SynthError(f"blackout starts at frame {s} but the recording has {F} frames")
        black[s:s + c] = True
    return Recording(cams, P, so3_log_continuous(R), trans0 + dt, light_gains(F, opt.light_drift),
                     black, phones)


def write_groundtruth(path: Path, clone: Clone, rec: Recording, opt: SynthOptions, speaker: str) -> Path:
    """groundtruth.npz: `P` (F, p), `rotation` (F, 3) axis-angle model → world, `translation`
    (F, 3) mm, `fps` (), `gain` (F,) lighting gain, `blackout` (F,) bool, `phones` (N,) labels with
    `phone_frames` (N, 2) first/last frame, `points` (F, Vm, 3) float32 world positions of the
    mobile vertices `point_index` (Vm,) (omitted above MAX_POINT_VALUES values: they are
    pose(clone.vertices(P)) anyway), and `meta` (JSON: speaker, clone name, options)."""
    idx = np.flatnonzero(clone.mobile)
    arrays = dict(P=rec.P, rotation=rec.rotation, translation=rec.translation, fps=np.float64(opt.fps),
                  gain=rec.gain, blackout=rec.blackout,
                  phones=np.array([p[0] for p in rec.phones]),
                  phone_frames=np.array([p[1:] for p in rec.phones], np.int64).reshape(-1, 2),
                  point_index=idx,
                  meta=np.array(json.dumps({"speaker": speaker, "clone": clone.name,
                                            "options": asdict(opt)})))
    if len(rec.P) * len(idx) * 3 <= MAX_POINT_VALUES:
        X = clone.vertices(rec.P)[:, idx]
        Rm = so3_exp(rec.rotation)
        arrays["points"] = (np.einsum("fij,fvj->fvi", Rm, X) + rec.translation[:, None]).astype(np.float32)
        assert np.allclose(arrays["points"][0], pose_points(X[0], rec.rotation[0], rec.translation[0]),
                           atol=1e-3)
    atomic_write(path, lambda f: np.savez_compressed(f, **arrays))
    return path


def synthesize(clone: Clone, out_dir, opt: SynthOptions, speaker: str = "", on_frame=None) -> dict:
    """Render a synthetic two-view recording into `out_dir` (see the module docstring).

    The four files are published together when everything is written (`render.files.Outputs`):
    an exception or a signal leaves `out_dir` as it was.

    Args:
        on_frame: optional callable(done, total) called after each frame.
    Returns:
        a summary dict (frames, fps, seconds_spent, frames_per_second, files).
    """
    from render.gl import Renderer  # OpenGL (pyrender): loaded only to render

    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise SynthError(f"output {out} exists and is not a folder")
    rec = plan(clone, opt)
    rng = np.random.default_rng([opt.seed, 1])
    t0 = time.perf_counter()
    with Outputs():
        with VideoWriter(out / "view0.mp4", opt.fps, (opt.width, opt.height)) as w0, \
                VideoWriter(out / "view1.mp4", opt.fps, (opt.width, opt.height)) as w1, \
                Renderer(clone, texture_size=opt.texture_size) as renderer:
            for n in range(len(rec.P)):
                for cam, w in zip(rec.cameras, (w0, w1)):
                    if rec.blackout[n]:
                        img = np.zeros((opt.height, opt.width, 3), np.uint8)
                    else:
                        img = renderer.render(cam, rec.P[n], rec.rotation[n], rec.translation[n],
                                              gain=rec.gain[n])
                        img = degrade(img, rng, opt.noise, opt.blur)
                    w.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
                if on_frame is not None:
                    on_frame(n + 1, opt.n_frames)
        spent = time.perf_counter() - t0
        save_calibration(out / "calib.json", rec.cameras,
                         {"synthetic": True, "speaker": speaker, "clone": clone.name, "seed": opt.seed})
        write_groundtruth(out / "groundtruth.npz", clone, rec, opt, speaker)
    return {"frames": len(rec.P), "fps": opt.fps, "width": opt.width, "height": opt.height,
            "seconds_spent": round(spent, 3), "frames_per_second": round(len(rec.P) / spent, 2),
            "out": str(out), "files": ["view0.mp4", "view1.mp4", "calib.json", "groundtruth.npz"]}


def preview(clone: Clone, P=None, width: int = 320, height: int = 240, labels: bool = True) -> np.ndarray:
    """(height, 2·width + 2, 3) uint8 RGB: lit renders of the clone at P (neutral if None) in the
    synthetic rig's front and profile views, side by side."""
    from render.gl import Renderer  # OpenGL (pyrender): loaded only to render

    P = np.zeros(clone.n_params) if P is None else P
    cams, rot, trans = rig(clone, width, height)
    with Renderer(clone) as r:
        imgs = [r.render(cam, P, rot, trans) for cam in cams]
    return side_by_side(imgs, labels=[c.name for c in cams] if labels else None)
