"""Lit OpenGL playback of a clone (pyrender, headless through EGL).

`Renderer(clone)` draws the clone at any P and head pose, seen from any `render.camera.Camera`,
with ambient + directional light, the texture blended at P (`Clone.blended_texture`), the teeth,
mouth cavity and eyes (parts of the clone mesh, textured like the skin) over a background colour or
image. The renderer keeps one OpenGL context per image size and re-uploads the mesh and texture only
when P changes, so the views of one frame share one upload.

Geometry: the head pose maps model → world, X_w = R_h·X + t_h (R_h = exp([rotation]×)); the camera
maps world → camera (OpenCV, x right, y down, z forward). OpenGL looks down −z with y up, so the
pyrender camera pose is the OpenCV camera-to-world transform times diag(1, −1, −1). The projection
matrix is built from K itself (skew and a non-centred principal point included), shifted by half a
pixel because OpenCV puts pixel (0, 0)'s centre at (0, 0) where OpenGL puts its corner there. Lens
distortion is applied afterwards by remapping a pinhole render with cv2 (the map inverts the OpenCV
distortion model per output pixel), so a rendered point lands where `Camera.project` puts it.

Shading (`LAMBERT_FRAG`, swapped in for pyrender's PBR fragment shader, which costs 3x more on
llvmpipe): out = (albedo·gain^2.2·(ambient + diffuse·max(n·l, 0)))^(1/2.2), clipped, with
albedo = texel^2.2; ambient = 1 reproduces the texture, and `gain` scales the output pixels by
`gain` (until they clip). Set PYOPENGL_PLATFORM=egl before importing this module on a
machine without a display (this module sets it when it is unset).
"""
from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import pyrender  # noqa: E402

from .camera import Camera, distort, so3_exp  # noqa: E402
from .clone import Clone, check_params  # noqa: E402
from .errors import FapcloneError  # noqa: E402

#: Model → world rotation (axis-angle) of a head facing camera 0: model +y up → world −y (image
#: up), model +z forward → world −z (towards the camera), model +x (face's left) → world +x.
FACING_ROTATION = np.array([np.pi, 0.0, 0.0])

_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])

#: Fragment shader replacing pyrender's PBR one for meshes: gamma-2.2 albedo, ambient + Lambert
#: directional lights, display gamma. Same inputs and uniforms as pyrender's mesh.frag.
LAMBERT_FRAG = """#version 330 core
struct DirectionalLight { vec3 color; float intensity; vec3 direction; };
struct Material {
    vec3 emissive_factor;
    vec4 base_color_factor;
    float metallic_factor;
    float roughness_factor;
#ifdef HAS_BASE_COLOR_TEX
    sampler2D base_color_texture;
#endif
};
uniform Material material;
uniform DirectionalLight directional_lights[MAX_DIRECTIONAL_LIGHTS];
uniform int n_directional_lights;
uniform vec3 ambient_light;
in vec3 frag_position;
#ifdef NORMAL_LOC
in vec3 frag_normal;
#endif
#ifdef TEXCOORD_0_LOC
in vec2 uv_0;
#endif
out vec4 frag_color;
void main()
{
    vec4 base = material.base_color_factor;
#ifdef HAS_BASE_COLOR_TEX
    base = base * texture(material.base_color_texture, uv_0);
#endif
    vec3 albedo = pow(base.rgb, vec3(2.2));
    vec3 light = ambient_light;
#ifdef NORMAL_LOC
    vec3 n = normalize(frag_normal);
    for (int i = 0; i < n_directional_lights; i++) {
        float nl = max(dot(n, -normalize(directional_lights[i].direction)), 0.0);
        light += directional_lights[i].color * directional_lights[i].intensity * nl;
    }
#endif
    frag_color = vec4(pow(clamp(albedo * light, 0.0, 1.0), vec3(1.0 / 2.2)), base.a);
}
"""


def _lambert_path() -> str:
    """The Lambert shader as a file (pyrender compiles shaders from files), written once."""
    text = LAMBERT_FRAG.encode()
    path = Path(tempfile.gettempdir()) / f"fapclone-lambert-{hashlib.sha1(text).hexdigest()[:12]}.frag"
    if not path.is_file() or path.read_bytes() != text:
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".frag")
        with os.fdopen(fd, "wb") as f:
            f.write(text)
        os.replace(tmp, path)
    return str(path)


class _LambertCache(pyrender.shader_program.ShaderProgramCache):
    """pyrender's shader cache with the mesh fragment shader swapped for LAMBERT_FRAG."""

    def get_program(self, vertex_shader, fragment_shader, geometry_shader=None, defines=None):
        if fragment_shader == "mesh.frag":
            fragment_shader = _lambert_path()
        return super().get_program(vertex_shader, fragment_shader, geometry_shader, defines)


class RenderError(FapcloneError):
    """Invalid rendering input (pose, background, light)."""


@dataclass(frozen=True)
class Lighting:
    """Ambient + one directional light.

    Attributes:
        ambient: ambient intensity (1 = albedo as is).
        diffuse: directional intensity (Lambert factor at normal incidence).
        direction: (3,) direction the light travels, in world coordinates (camera 0's frame:
            x right, y down, z away from camera 0). The default comes from the upper left, in front.
    """

    ambient: float = 0.55
    diffuse: float = 0.6
    direction: tuple[float, float, float] = (0.35, 0.45, 1.0)


def pose_matrix(rotation, translation) -> np.ndarray:
    """(4, 4) model → world transform from an axis-angle rotation (3,) and a translation (3,) mm."""
    rotation = np.asarray(rotation, dtype=np.float64).reshape(-1)
    translation = np.asarray(translation, dtype=np.float64).reshape(-1)
    if rotation.shape != (3,) or translation.shape != (3,):
        raise RenderError(f"head pose needs a (3,) rotation and a (3,) translation, got "
                          f"{rotation.shape} and {translation.shape}")
    if not (np.all(np.isfinite(rotation)) and np.all(np.isfinite(translation))):
        raise RenderError("head pose contains NaN or infinite values")
    T = np.eye(4)
    T[:3, :3] = so3_exp(rotation)
    T[:3, 3] = translation
    return T


def camera_pose_gl(camera: Camera) -> np.ndarray:
    """(4, 4) pyrender camera pose (camera → world, OpenGL axes) of an OpenCV camera."""
    T = np.eye(4)
    T[:3, :3] = camera.R.T
    T[:3, 3] = camera.center
    return T @ _GL_FROM_CV


def projection_gl(K: np.ndarray, width: int, height: int, znear: float, zfar: float) -> np.ndarray:
    """(4, 4) OpenGL projection of pinhole K (skew allowed) for a width × height viewport.

    Window coordinates (origin at the top-left corner, rows down) equal OpenCV pixels + 0.5.
    """
    fx, s, cx = K[0]
    fy, cy = K[1, 1], K[1, 2]
    cx, cy = cx + 0.5, cy + 0.5
    P = np.zeros((4, 4))
    P[0, 0] = 2 * fx / width
    P[0, 1] = -2 * s / width
    P[0, 2] = 1 - 2 * cx / width
    P[1, 1] = 2 * fy / height
    P[1, 2] = 2 * cy / height - 1
    P[2, 2] = (zfar + znear) / (znear - zfar)
    P[2, 3] = 2 * zfar * znear / (znear - zfar)
    P[3, 2] = -1.0
    return P


def undistort_normalised(camera: Camera, uv: np.ndarray, iterations: int = 30) -> np.ndarray:
    """Pixels (N, 2) of the distorted image → undistorted normalised coordinates (N, 2).

    Inverts the OpenCV model (`render.camera.distort`) by Gauss-Newton with a numerical
    Jacobian, starting from the pinhole back-projection.
    """
    K = camera.K
    yd = (uv[:, 1] - K[1, 2]) / K[1, 1]
    xd = (uv[:, 0] - K[0, 2] - K[0, 1] * yd) / K[0, 0]
    target = np.stack([xd, yd], -1)
    x = target.copy()
    h = 1e-6
    for _ in range(iterations):
        f = distort(camera, x) - target
        if np.max(np.abs(f)) < 1e-12:
            break
        jx = (distort(camera, x + [h, 0]) - distort(camera, x - [h, 0])) / (2 * h)
        jy = (distort(camera, x + [0, h]) - distort(camera, x - [0, h])) / (2 * h)
        a, c = jx[:, 0], jx[:, 1]
        b, d = jy[:, 0], jy[:, 1]
        det = a * d - b * c
        det = np.where(np.abs(det) < 1e-12, 1e-12, det)
        x = x - np.stack([(d * f[:, 0] - b * f[:, 1]) / det, (-c * f[:, 0] + a * f[:, 1]) / det], -1)
    return x


class _Canvas:
    """A pinhole render target for one camera: size, intrinsics, and the distortion remap."""

    def __init__(self, camera: Camera, max_scale: float = 1.6):
        W, H = camera.size
        self.size = (W, H)
        self.K = camera.K.copy()
        self.maps = None
        if camera.dist.size and np.any(camera.dist):
            u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
            xn = undistort_normalised(camera, np.stack([u.ravel(), v.ravel()], -1))
            K = camera.K
            su = K[0, 0] * xn[:, 0] + K[0, 1] * xn[:, 1] + K[0, 2]
            sv = K[1, 1] * xn[:, 1] + K[1, 2]
            # enlarge the pinhole canvas to hold every source point (bounded)
            x0 = int(np.clip(np.floor(-su.min()) + 2, 0, W * (max_scale - 1) / 2))
            y0 = int(np.clip(np.floor(-sv.min()) + 2, 0, H * (max_scale - 1) / 2))
            x1 = int(np.clip(np.ceil(su.max() - (W - 1)) + 2, 0, W * (max_scale - 1) / 2))
            y1 = int(np.clip(np.ceil(sv.max() - (H - 1)) + 2, 0, H * (max_scale - 1) / 2))
            self.size = (W + x0 + x1, H + y0 + y1)
            self.K[0, 2] += x0
            self.K[1, 2] += y0
            self.maps = ((su + x0).reshape(H, W).astype(np.float32),
                         (sv + y0).reshape(H, W).astype(np.float32))

    def finish(self, img: np.ndarray, interpolation=cv2.INTER_LINEAR) -> np.ndarray:
        if self.maps is None:
            return img
        return cv2.remap(img, self.maps[0], self.maps[1], interpolation,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _light_pose(direction) -> np.ndarray:
    """Pose of a pyrender directional light shining along `direction` (its node's −z axis)."""
    d = np.asarray(direction, dtype=np.float64)
    if d.shape != (3,) or not np.all(np.isfinite(d)) or np.linalg.norm(d) < 1e-9:
        raise RenderError(f"light direction must be a non-zero 3-vector, got {direction!r}")
    z = -d / np.linalg.norm(d)
    a = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    return T


class Renderer:
    """Reusable lit renderer of one clone.

    Args:
        clone: the clone to draw.
        lighting: ambient + directional light (`Lighting`).
        background: RGB colour (3 values in 0..255) or an (H, W, 3) uint8 image (resized to each
            camera's image size).
        texture_size: optional edge length the key textures are resized to once (faster blends
            for small renders; None keeps the clone's resolution).
        znear, zfar: clipping planes, mm.

    Use as a context manager or call `close()` to free the OpenGL contexts.
    """

    def __init__(self, clone: Clone, lighting: Lighting | None = None, background=(40, 44, 52),
                 texture_size: int | None = None, znear: float = 10.0, zfar: float = 1e5):
        self._pr = pyrender
        self.clone = clone
        self.lighting = lighting or Lighting()
        self.znear, self.zfar = float(znear), float(zfar)
        self.background = _check_background(background)
        textures = clone.textures
        if texture_size is not None:
            textures = np.stack([cv2.resize(t, (int(texture_size), int(texture_size)),
                                            interpolation=cv2.INTER_AREA) for t in textures])
        self._textures = textures.astype(np.float32)
        self._texcoord = np.stack([clone.uv[:, 0], 1.0 - clone.uv[:, 1]], -1).astype(np.float32)
        self._faces = clone.faces.astype(np.uint32)
        self._scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[0.0] * 3)
        self._mesh_node = None
        self._mesh_P = None
        self._light = pyrender.DirectionalLight(color=np.ones(3), intensity=1.0)
        self._scene.add(self._light, pose=_light_pose(self.lighting.direction))
        self._target_renderer = None      # one GL context for every view size (pyrender resizes it)
        self._canvases: dict[tuple, _Canvas] = {}
        self._backgrounds: dict[tuple[int, int], np.ndarray] = {}

    # ------------------------------------------------------------ lifecycle
    def close(self) -> None:
        if self._target_renderer is not None:
            self._target_renderer.delete()
            self._target_renderer = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------- drawing
    def blended_texture(self, P: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 texture at P: `Clone.blended_texture`'s law on the (resized) keys."""
        w = self.clone.blend_weights(P)
        tex = np.tensordot(w.astype(np.float32), self._textures, axes=(0, 0))
        return np.clip(tex + 0.5, 0, 255).astype(np.uint8)

    def _set_posture(self, P: np.ndarray) -> None:
        if self._mesh_P is not None and np.array_equal(P, self._mesh_P):
            return
        pr = self._pr
        X = self.clone.vertices(P)
        normals = self.clone.vertex_normals(P)
        tex = pr.Texture(source=self.blended_texture(P), source_channels="RGB")
        material = pr.MetallicRoughnessMaterial(baseColorTexture=tex, metallicFactor=0.0,
                                                roughnessFactor=1.0, doubleSided=False)
        prim = pr.Primitive(positions=X.astype(np.float32), normals=normals.astype(np.float32),
                            texcoord_0=self._texcoord, indices=self._faces, material=material)
        pose = np.eye(4) if self._mesh_node is None else self._mesh_node.matrix
        if self._mesh_node is not None:
            self._scene.remove_node(self._mesh_node)
        self._mesh_node = self._scene.add(pr.Mesh([prim]), pose=pose)
        self._mesh_P = P.copy()

    def _target(self, size: tuple[int, int]):
        # A single context: a mesh bound in one context cannot be drawn by another, so views of
        # different sizes (distortion canvases) share one renderer resized per draw.
        if self._target_renderer is None:
            target = self._pr.OffscreenRenderer(*size)
            target._renderer._program_cache = _LambertCache()   # pyrender-maintained 1.x internals
            self._target_renderer = target
        t = self._target_renderer
        t.viewport_width, t.viewport_height = size
        return t

    def _canvas(self, camera: Camera) -> _Canvas:
        key = (camera.K.tobytes(), camera.dist.tobytes(), camera.size)
        if key not in self._canvases:
            self._canvases[key] = _Canvas(camera)
        return self._canvases[key]

    def _background(self, size: tuple[int, int]) -> np.ndarray:
        if size not in self._backgrounds:
            bg = self.background
            if bg.ndim == 1:
                img = np.broadcast_to(bg, (size[1], size[0], 3))
            else:
                img = cv2.resize(bg, size, interpolation=cv2.INTER_AREA)
            self._backgrounds[size] = np.ascontiguousarray(img, dtype=np.float32)
        return self._backgrounds[size]

    def render_rgba(self, camera: Camera, P, rotation=FACING_ROTATION, translation=(0.0, 0.0, 600.0),
                    gain: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """The clone alone: premultiplied colour and coverage, with lens distortion applied.

        Returns:
            rgb: (H, W, 3) float32 in 0..255, premultiplied by coverage; alpha: (H, W) float32 in
            0..1 (antialiased edges); H, W = camera.height, camera.width.
        """
        if not isinstance(camera, Camera):
            raise RenderError(f"expected a render.camera.Camera, got {type(camera).__name__}")
        P = check_params(self.clone, P)
        if P.ndim != 1:
            raise RenderError(f"render one posture at a time: P must be ({self.clone.n_params},)")
        if not (np.isfinite(gain) and gain >= 0):
            raise RenderError(f"lighting gain must be a finite number >= 0, got {gain!r}")
        pose = pose_matrix(rotation, translation)
        self._set_posture(P)
        self._scene.set_pose(self._mesh_node, pose)
        canvas = self._canvas(camera)
        cam = _CvCamera(canvas.K, self.znear, self.zfar)
        node = self._scene.add(cam, pose=camera_pose_gl(camera))
        light = gain ** 2.2
        self._scene.ambient_light = np.full(3, self.lighting.ambient * light)
        self._light.intensity = self.lighting.diffuse * light
        try:
            color, _ = self._target(canvas.size).render(self._scene, flags=self._pr.RenderFlags.RGBA)
        finally:
            self._scene.remove_node(node)
        color = canvas.finish(color)
        alpha = color[..., 3].astype(np.float32) / 255.0
        return color[..., :3].astype(np.float32), alpha

    def render(self, camera: Camera, P, rotation=FACING_ROTATION, translation=(0.0, 0.0, 600.0),
               gain: float = 1.0) -> np.ndarray:
        """Draw the clone at posture P and head pose (rotation, translation) seen by `camera`.

        Args:
            camera: the view (intrinsics, distortion, extrinsics, image size).
            P: (p,) parameters.
            rotation: (3,) axis-angle model → world (default: facing camera 0).
            translation: (3,) mm, model origin in world coordinates.
            gain: relative lighting gain (scales the output pixels of the clone).
        Returns:
            (H, W, 3) uint8 RGB image.
        """
        rgb, alpha = self.render_rgba(camera, P, rotation, translation, gain)
        out = rgb + (1.0 - alpha[..., None]) * self._background(camera.size)
        return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def _check_background(background) -> np.ndarray:
    bg = np.asarray(background)
    if bg.shape == (3,) and np.all(np.isfinite(bg)):
        return np.clip(bg.astype(np.float32), 0, 255)
    if bg.ndim == 3 and bg.shape[2] == 3 and bg.dtype == np.uint8 and min(bg.shape[:2]) > 0:
        return bg
    raise RenderError(f"background must be an RGB colour (3,) or an (H, W, 3) uint8 image, "
                      f"got shape {bg.shape} {bg.dtype}")


class _CvCamera(pyrender.IntrinsicsCamera):
    """pyrender camera whose projection is `projection_gl` of a full K (skew included)."""

    def __init__(self, K, znear, zfar):
        super().__init__(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], znear=znear, zfar=zfar)
        self._K = np.array(K, dtype=np.float64)

    def get_projection_matrix(self, width, height):
        return projection_gl(self._K, int(width), int(height), self.znear, self.zfar)
