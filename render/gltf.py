"""glTF 2.0 binary (.glb) of a clone: R0 as the base mesh, the modes of M as morph targets, P(t) as
the weights animation and the head pose as the node's animated rotation and translation.

R = R0 + M·P is exactly a glTF morphed mesh: POSITION = R0, target i's POSITION = column i of M
(reshaped (V, 3)), the node's weights = P. Written with numpy, struct and json only (trimesh does
not write morph targets or animations).

Units and axes (glTF: metres, +Y up, a model's front faces +Z):
- the mesh (node-local) frame is the clone's head frame (MPEG-4 neutral-face frame: +x the face's own
  left, +y up, +z forward, out of the face), which already is glTF's; millimetres become metres
  (× 0.001). A clone at P = 0 with an identity node faces +Z, the glTF default.
- the scene (world) frame is camera 0's frame turned to OpenGL axes: x right, y up, z towards the
  viewer (OpenCV's camera frame x right, y down, z forward, times C = diag(1, −1, −1)). The node's
  transform is C·(R_h, t_h), so a glTF camera at the origin with identity orientation (it looks down
  −Z) sees what camera 0 saw. A head facing camera 0 (`render.gl.FACING_ROTATION`) has the identity
  rotation. When a `CameraInfo` is given the scene holds that camera (`camera0` node, perspective,
  yfov from fy, the principal point and pixel size in the camera's extras).

Textures: the material's base colour is the texture at the neutral posture (the clone's blend law
at P = 0, `Clone.blended_texture`); the key textures ([a], [afa], [upu]) are carried as materials
of the standard `KHR_materials_variants` extension (variants `neutral`, `a`, `afa`, `upu`), which
three.js, Blender and Babylon read, and the blend law (key postures, sigma) is in the mesh extras
so a viewer can blend them itself. UV: glTF's (0, 0) is the image's top-left corner with v down,
as the clone's uv is, so texcoords are the clone's uv as they are.

Extras (`mesh.extras`): `targetNames` (the parameter names, the convention three.js, Blender and
Babylon read), `fapclone` = {param_names, param_meanings, texture_names, key_postures, blend_sigma,
feature_points {labels, vertices, weights}, units}.
"""
from __future__ import annotations

import json
import struct
from dataclasses import dataclass

import cv2
import numpy as np

from .camera import so3_exp
from .clone import Clone, check_params, vertex_normals
from .errors import FapcloneError
from .files import Outputs

#: Model/world millimetres → glTF metres.
MM_TO_M = 1e-3
#: OpenCV camera axes → OpenGL/glTF axes (x right, y up, z towards the viewer).
CV_TO_GL = np.diag([1.0, -1.0, -1.0])

_GLB_MAGIC = 0x46546C67
_CHUNK_JSON = 0x4E4F534A
_CHUNK_BIN = 0x004E4942
_FLOAT, _UINT16, _UINT32 = 5126, 5123, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963


class GltfError(FapcloneError):
    """Invalid input for a glTF export."""


@dataclass(frozen=True)
class Animation:
    """A posture and head-pose sequence at a constant frame rate.

    Attributes:
        P: (F, p) parameters per frame.
        fps: frames per second (> 0); frame n is at time n / fps seconds.
        rotation: (F, 3) axis-angle model → world (camera 0, OpenCV axes), or None (not animated).
        translation: (F, 3) mm, model origin in camera 0's frame, or None (not animated).
        name: the glTF animation's name.
        times: optional (F,) increasing key times in seconds (a stream's frame numbers / fps);
            None: n / fps.
    """

    P: np.ndarray
    fps: float
    rotation: np.ndarray | None = None
    translation: np.ndarray | None = None
    name: str = "talk"
    times: np.ndarray | None = None


@dataclass(frozen=True)
class CameraInfo:
    """The pinhole camera the head pose refers to (camera 0): K (3, 3) pixels, size (width, height)."""

    K: np.ndarray
    size: tuple[int, int]
    znear: float = 0.01
    zfar: float = 100.0


def pose_to_gltf(rotation: np.ndarray, translation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Head poses (camera 0, OpenCV axes, mm) → glTF node rotations and translations.

    Args:
        rotation: (F, 3) axis-angle model → world; translation: (F, 3) mm.
    Returns:
        quaternions (F, 4) as glTF stores them (x, y, z, w), unit, signs made continuous so that
        interpolation takes the short way; translations (F, 3) metres. Node rotation = C·R_h,
        translation = C·t_h / 1000, C = diag(1, −1, −1).
    """
    R = CV_TO_GL @ so3_exp(np.asarray(rotation, np.float64))
    q = rotation_to_quaternion(R)
    for n in range(1, len(q)):
        if np.dot(q[n], q[n - 1]) < 0:
            q[n] = -q[n]
    t = np.asarray(translation, np.float64) @ CV_TO_GL.T * MM_TO_M
    return q, t


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) → unit quaternions (..., 4) in glTF order (x, y, z, w)."""
    R = np.asarray(R, np.float64)
    m = R.reshape(-1, 3, 3)
    out = np.empty((len(m), 4))
    for i, r in enumerate(m):
        tr = np.trace(r)
        if tr > 0:
            s = 2.0 * np.sqrt(tr + 1.0)
            q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s]
        else:
            k = int(np.argmax(np.diag(r)))
            a, b = (k + 1) % 3, (k + 2) % 3
            s = 2.0 * np.sqrt(1.0 + r[k, k] - r[a, a] - r[b, b])
            q = [0.0, 0.0, 0.0, (r[b, a] - r[a, b]) / s]
            q[k] = 0.25 * s
            q[a] = (r[a, k] + r[k, a]) / s
            q[b] = (r[b, k] + r[k, b]) / s
        out[i] = q
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    return out.reshape(*R.shape[:-2], 4)


class _Builder:
    """Accumulates the binary buffer, buffer views and accessors of one glb."""

    def __init__(self):
        self.blob = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def view(self, data: bytes, target: int | None = None) -> int:
        while len(self.blob) % 4:
            self.blob.append(0)
        v = {"buffer": 0, "byteOffset": len(self.blob), "byteLength": len(data)}
        if target is not None:
            v["target"] = target
        self.blob.extend(data)
        self.views.append(v)
        return len(self.views) - 1

    def accessor(self, a: np.ndarray, kind: str, target: int | None = None, minmax: bool = False) -> int:
        if a.dtype.kind == "f":
            a, ctype = np.ascontiguousarray(a, np.float32), _FLOAT
        elif a.max(initial=0) < 65536:
            a, ctype = np.ascontiguousarray(a, np.uint16), _UINT16
        else:
            a, ctype = np.ascontiguousarray(a, np.uint32), _UINT32
        acc = {"bufferView": self.view(a.tobytes(), target), "componentType": ctype,
               "count": int(a.shape[0]), "type": kind}
        if minmax:
            flat = a.reshape(len(a), -1)
            acc["min"] = [float(v) if ctype == _FLOAT else int(v) for v in flat.min(0)]
            acc["max"] = [float(v) if ctype == _FLOAT else int(v) for v in flat.max(0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1


def _encode_image(rgb: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:                                       # pragma: no cover - cv2 encodes any uint8 RGB
        raise GltfError("could not encode a texture as JPEG")
    return buf.tobytes()


def clone_gltf(clone: Clone, animation: Animation | None = None, camera: CameraInfo | None = None,
               jpeg_quality: int = 92) -> tuple[dict, bytes]:
    """The glTF document (JSON dict) and binary buffer of a clone, optionally animated.

    Args:
        clone: the clone (its R0, M, faces, uv, textures, feature points).
        animation: P(t) and the head pose; None writes the mesh alone (node at the identity).
        camera: the camera the pose refers to, added to the scene as `camera0` (see module doc).
        jpeg_quality: quality of the embedded JPEG textures (1..100).
    Returns:
        (gltf, bin): the JSON document and its BIN chunk (see `glb_bytes`).
    """
    p = clone.n_params
    b = _Builder()
    X0 = clone.R0 * MM_TO_M
    N0 = vertex_normals(clone.R0, clone.faces)
    # glTF needs unit normals: a degenerate vertex (no area) gets +Z
    bad = ~(np.abs(np.linalg.norm(N0, axis=1) - 1) < 1e-3)
    N0[bad] = (0.0, 0.0, 1.0)
    attributes = {
        "POSITION": b.accessor(X0, "VEC3", _ARRAY_BUFFER, minmax=True),
        "NORMAL": b.accessor(N0, "VEC3", _ARRAY_BUFFER),
        "TEXCOORD_0": b.accessor(clone.uv, "VEC2", _ARRAY_BUFFER),
    }
    targets = []
    M3 = clone.M3
    for i in range(p):
        # normals are not linear in P: their derivative at P = 0 (a unit step) rides along
        e = np.zeros(p)
        e[i] = 1.0
        dN = vertex_normals(clone.vertices(e), clone.faces) - N0
        dN[bad] = 0.0
        targets.append({"POSITION": b.accessor(M3[:, :, i] * MM_TO_M, "VEC3", _ARRAY_BUFFER, minmax=True),
                        "NORMAL": b.accessor(dN, "VEC3", _ARRAY_BUFFER)})
    indices = b.accessor(clone.faces.reshape(-1), "SCALAR", _ELEMENT_ARRAY_BUFFER)

    # textures: the neutral blend (default material), then the key textures (variants)
    names = ["neutral", *clone.texture_names]
    images = [clone.blended_texture(np.zeros(p)), *clone.textures]
    materials, image_views = [], []
    for k, (name, img) in enumerate(zip(names, images)):
        image_views.append(b.view(_encode_image(img, jpeg_quality)))
        materials.append({"name": name, "pbrMetallicRoughness": {
            "baseColorTexture": {"index": k}, "metallicFactor": 0.0, "roughnessFactor": 1.0}})
    gltf: dict = {
        "asset": {"version": "2.0", "generator": "fapclone render.gltf",
                  "extras": {"units": "metres", "up": "+Y",
                             "frame": "node: the clone's head frame (+x face's left, +y up, +z forward); "
                                      "scene: camera 0 in OpenGL axes (x right, y up, z towards the viewer)"}},
        "extensionsUsed": ["KHR_materials_variants"],
        "extensions": {"KHR_materials_variants": {"variants": [{"name": n} for n in names]}},
        "scene": 0,
        "scenes": [{"name": clone.name, "nodes": [0]}],
        "nodes": [{"name": clone.name, "mesh": 0}],
        "images": [{"bufferView": v, "mimeType": "image/jpeg"} for v in image_views],
        "samplers": [{"magFilter": 9729, "minFilter": 9987, "wrapS": 33071, "wrapT": 33071}],
        "textures": [{"sampler": 0, "source": k} for k in range(len(images))],
        "materials": materials,
    }
    F0 = clone.fp_basis()[0]
    gltf["meshes"] = [{
        "name": clone.name,
        "primitives": [{"attributes": attributes, "indices": indices, "material": 0, "mode": 4,
                        "targets": targets,
                        "extensions": {"KHR_materials_variants": {"mappings": [
                            {"material": k, "variants": [k]} for k in range(len(names))]}}}],
        "weights": [0.0] * p,
        "extras": {
            "targetNames": list(clone.param_names),
            "fapclone": {
                "param_names": list(clone.param_names), "param_meanings": list(clone.param_meanings),
                "param_ranges": clone.param_ranges.tolist(),
                "texture_names": list(clone.texture_names), "key_postures": clone.key_postures.tolist(),
                "blend_sigma": float(clone.blend_sigma),
                "feature_points": {"labels": list(clone.fp_labels),
                                   "vertices": clone.fp_vertices.tolist(),
                                   "weights": clone.fp_weights.tolist(),
                                   "neutral_m": (F0 * MM_TO_M).tolist()},
                "units": "POSITION and morph targets in metres (the clone's mm × 0.001); weights = P",
            },
        },
    }]
    if camera is not None:
        K = np.asarray(camera.K, np.float64)
        W, H = (int(v) for v in camera.size)
        gltf["cameras"] = [{"name": "camera0", "type": "perspective", "perspective": {
            "yfov": float(2 * np.arctan2(H / 2.0, K[1, 1])), "aspectRatio": W / H,
            "znear": float(camera.znear), "zfar": float(camera.zfar)},
            "extras": {"K": K.tolist(), "size": [W, H],
                       "note": "OpenCV pixels: (0, 0) is the top-left pixel's centre"}}]
        gltf["nodes"].append({"name": "camera0", "camera": 0})
        gltf["scenes"][0]["nodes"].append(1)
    if animation is not None:
        _add_animation(gltf, b, clone, animation)
    gltf["accessors"] = b.accessors
    gltf["bufferViews"] = b.views
    gltf["buffers"] = [{"byteLength": len(b.blob)}]
    return gltf, bytes(b.blob)


def _add_animation(gltf: dict, b: _Builder, clone: Clone, a: Animation) -> None:
    P = check_params(clone, a.P)
    if P.ndim != 2 or len(P) == 0:
        raise GltfError(f"an animation needs P of shape (F, {clone.n_params}) with F >= 1, got {P.shape}")
    F = len(P)
    if not (np.isfinite(a.fps) and a.fps > 0):
        raise GltfError(f"the frame rate must be a positive number, got {a.fps!r}")
    t = np.arange(F, dtype=np.float64) / a.fps if a.times is None else np.asarray(a.times, np.float64)
    if t.shape != (F,) or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0) or t[0] < 0:
        raise GltfError(f"the animation's times must be ({F},) increasing seconds >= 0")
    times = b.accessor(t, "SCALAR", minmax=True)
    samplers = [{"input": times, "output": b.accessor(P.reshape(-1), "SCALAR"), "interpolation": "LINEAR"}]
    channels = [{"sampler": 0, "target": {"node": 0, "path": "weights"}}]
    node = gltf["nodes"][0]
    rot = _pose_array(a.rotation, F, "rotation")
    trans = _pose_array(a.translation, F, "translation")
    if rot is not None or trans is not None:
        q, t = pose_to_gltf(rot if rot is not None else np.zeros((F, 3)) + [np.pi, 0, 0],
                            trans if trans is not None else np.zeros((F, 3)))
        if rot is not None:
            node["rotation"] = [float(v) for v in q[0]]
            samplers.append({"input": times, "output": b.accessor(q, "VEC4"), "interpolation": "LINEAR"})
            channels.append({"sampler": len(samplers) - 1, "target": {"node": 0, "path": "rotation"}})
        if trans is not None:
            node["translation"] = [float(v) for v in t[0]]
            samplers.append({"input": times, "output": b.accessor(t, "VEC3"), "interpolation": "LINEAR"})
            channels.append({"sampler": len(samplers) - 1, "target": {"node": 0, "path": "translation"}})
    gltf["animations"] = [{"name": a.name, "samplers": samplers, "channels": channels,
                           "extras": {"fps": float(a.fps), "frames": F}}]


def _pose_array(x, F: int, name: str) -> np.ndarray | None:
    if x is None:
        return None
    x = np.asarray(x, np.float64)
    if x.shape != (F, 3) or not np.all(np.isfinite(x)):
        raise GltfError(f"the animation's {name} must be a finite ({F}, 3) array, got {x.shape}")
    return x


def glb_bytes(gltf: dict, bin_chunk: bytes) -> bytes:
    """A glTF document and its binary buffer as one .glb (header, JSON chunk padded with spaces,
    BIN chunk padded with zeros, both to 4 bytes)."""
    js = json.dumps(gltf, separators=(",", ":"), allow_nan=False).encode()
    js += b" " * (-len(js) % 4)
    bn = bytes(bin_chunk) + b"\0" * (-len(bin_chunk) % 4)
    total = 12 + 8 + len(js) + 8 + len(bn)
    return (struct.pack("<III", _GLB_MAGIC, 2, total) + struct.pack("<II", len(js), _CHUNK_JSON) + js
            + struct.pack("<II", len(bn), _CHUNK_BIN) + bn)


def read_glb(data: bytes) -> tuple[dict, bytes]:
    """(gltf, bin) of a .glb's bytes; GltfError when it is not one."""
    if len(data) < 20 or struct.unpack_from("<I", data)[0] != _GLB_MAGIC:
        raise GltfError("not a glb file (bad magic)")
    _, version, total = struct.unpack_from("<III", data)
    if version != 2 or total != len(data):
        raise GltfError(f"glb version {version}, length {total} for {len(data)} bytes")
    n, kind = struct.unpack_from("<II", data, 12)
    if kind != _CHUNK_JSON:
        raise GltfError("glb lacks its JSON chunk")
    gltf = json.loads(data[20:20 + n])
    rest = 20 + n
    bin_chunk = b""
    if rest < len(data):
        m, kind = struct.unpack_from("<II", data, rest)
        if kind == _CHUNK_BIN:
            bin_chunk = data[rest + 8:rest + 8 + m]
    return gltf, bin_chunk


def write_glb(path, clone: Clone, animation: Animation | None = None, camera: CameraInfo | None = None) -> int:
    """Write `clone_gltf`'s glb to `path` atomically (`render.files.Outputs`); returns its size in bytes."""
    data = glb_bytes(*clone_gltf(clone, animation, camera))
    with Outputs() as out:
        out.write(path, lambda f: f.write(data))
    return len(data)
