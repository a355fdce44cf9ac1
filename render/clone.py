"""The clone: a linear articulatory face model R = R0 + M·P with its mesh, textures and feature points.

Conventions (MPEG-4 neutral-face frame): millimetres, +x the face's own left, +y up, +z forward.
R0 (V, 3) is the neutral posture (P = 0), M (3V, p) has rows x1 y1 z1 … xV yV zV (eq. 1 of the
paper), static vertices (skull, ears, upper teeth) have zero rows. P is dimensionless: each
parameter has unit standard deviation over the capture it was built from.

The file is one `.npz` (`save` / `load`): arrays under fixed names plus a JSON `meta` string with a
format version; `load` validates everything and raises `CloneFileError` with one clear line.
"""
from __future__ import annotations

import json
import os
import sys
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, NamedTuple

import numba
import numpy as np
from PIL import Image

from .errors import FapcloneError
from .files import Outputs, atomic_write, read_npz

FORMAT_VERSION = 1
FORMAT_NAME = "fapclone-clone"

#: Vertex part labels (`Clone.part`). "skull": scalp, back of the head and ears of a clone built
#: from video, static and textured by assumption (never part of a photometric fit).
PARTS = ("skin", "upper_teeth", "lower_teeth", "mouth_cavity", "eye", "skull")


class CloneFileError(FapcloneError):
    """A clone file that cannot be used (missing, corrupted, wrong version, invalid arrays)."""


#: `Clone.feature_points`' basis per clone (a clone is immutable; weakly held, not in its fields).
_FP_BASIS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


@dataclass(frozen=True, eq=False)
class Clone:
    """A speaker's clone.

    Attributes:
        name: speaker name.
        R0: (V, 3) float64 neutral vertex positions, mm.
        M: (3V, p) float64 articulatory basis, rows x1 y1 z1 … (mm per unit parameter).
        faces: (T, 3) int32 triangles, counter-clockwise seen from outside.
        uv: (V, 2) float64 texture coordinates in [0, 1]; texel (x, y) = (u·W − 0.5, v·H − 0.5),
            v grows downwards (image rows).
        part: (V,) int8 index into PARTS.
        mobile: (V,) bool, vertices moved by the model (non-zero rows of M).
        textures: (K, H, W, 3) uint8 RGB key textures.
        key_postures: (K, p) float64, the posture P_k of each texture.
        texture_names: K names, e.g. ("a", "afa", "upu").
        blend_sigma: decay length of the blend law, in parameter units (see `blend_weights`).
        param_names / param_meanings: p short names and one-line meanings.
        param_ranges: (p, 2) float64 [min, max] of each parameter over the capture.
        fp_labels: F MPEG-4 feature-point labels ("8.3").
        fp_vertices: (F, 3) int64 vertex indices of the triangle holding each feature point.
        fp_weights: (F, 3) float64 barycentric weights (rows sum to 1; a vertex FP is (1, 0, 0)).
        info: free JSON metadata (variance explained, build report, speaker morphology…).
        param_std: (p,) float64 > 0, each parameter's standard deviation over the capture, the unit
            of the fit's priors and of P errors (default ones: P is in capture std units). Given as
            None, it is taken from an older `info["param_std"]` when there (then removed from info).
        visemes: label → (p,) float64 posture of each capture viseme ("sil": neutral), driving the
            synthetic speech and the re-initialisation of tracking (default none). Given as None,
            taken from an older `info["visemes"]` when there (then removed from info).
    """

    name: str
    R0: np.ndarray
    M: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    part: np.ndarray
    mobile: np.ndarray
    textures: np.ndarray
    key_postures: np.ndarray
    texture_names: tuple[str, ...]
    blend_sigma: float
    param_names: tuple[str, ...]
    param_meanings: tuple[str, ...]
    param_ranges: np.ndarray
    fp_labels: tuple[str, ...]
    fp_vertices: np.ndarray
    fp_weights: np.ndarray
    info: dict = field(default_factory=dict)
    param_std: np.ndarray | None = None
    visemes: Mapping[str, np.ndarray] | None = None

    def __post_init__(self):
        info = dict(self.info)
        std, vis = info.pop("param_std", None), info.pop("visemes", None)   # older clones kept them in info
        std = self.param_std if self.param_std is not None else std
        vis = self.visemes if self.visemes is not None else vis
        p = self.M.shape[1] if self.M.ndim == 2 else 0
        try:
            std = np.ones(p) if std is None else np.asarray(std, np.float64).reshape(-1)
            if not isinstance(vis or {}, Mapping):
                raise TypeError("visemes must map labels to postures")
            vis = {str(k): np.asarray(v, np.float64).reshape(-1) for k, v in (vis or {}).items()}
        except (TypeError, ValueError) as e:
            _fail(f"clone param_std / visemes must be numbers ({e})")
        object.__setattr__(self, "info", info)
        object.__setattr__(self, "param_std", std)
        object.__setattr__(self, "visemes", vis)
        validate(self)

    # ----------------------------------------------------------------- sizes
    @property
    def n_vertices(self) -> int:
        return self.R0.shape[0]

    @property
    def n_params(self) -> int:
        return self.M.shape[1]

    @property
    def M3(self) -> np.ndarray:
        """(V, 3, p) view of M."""
        return self.M.reshape(self.n_vertices, 3, self.n_params)

    # ------------------------------------------------------------- geometry
    def vertices(self, P: np.ndarray) -> np.ndarray:
        """Vertex positions R0 + M·P.

        Args:
            P: (p,) or (N, p) parameters.
        Returns:
            (V, 3) or (N, V, 3) positions, mm.
        """
        P = check_params(self, P)
        R = self.R0.reshape(-1) + P @ self.M.T
        return R.reshape(*P.shape[:-1], self.n_vertices, 3)

    def fp_index(self, label: str) -> int:
        """Row of feature point `label` ("8.3") in fp_labels; FapcloneError if the clone lacks it."""
        try:
            return self.fp_labels.index(label)
        except ValueError:
            raise FapcloneError(f"clone {self.name!r} has no feature point {label}") from None

    def fp_basis(self) -> tuple[np.ndarray, np.ndarray]:
        """The model restricted to the feature points.

        Returns:
            F0: (F, 3) neutral feature-point positions; MF: (F, 3, p) basis, so FP(P) = F0 + MF·P.
        """
        F0 = np.einsum("fk,fkc->fc", self.fp_weights, self.R0[self.fp_vertices])
        MF = np.einsum("fk,fkcp->fcp", self.fp_weights, self.M3[self.fp_vertices])
        return F0, MF

    def feature_points(self, P: np.ndarray) -> np.ndarray:
        """Feature-point positions at P: (p,) → (F, 3), (N, p) → (N, F, 3)."""
        P = check_params(self, P)
        fb = _FP_BASIS.get(self)                          # the tracker asks every frame: computed once
        if fb is None:
            fb = self.fp_basis()
            for a in fb:
                a.setflags(write=False)
            _FP_BASIS[self] = fb
        F0, MF = fb
        return F0 + np.einsum("fcp,...p->...fc", MF, P)

    def fapu(self) -> dict[str, float]:
        """MPEG-4 FAPU of the neutral face (mm, or rad for AU), each distance divided by 1024.

        IRISD = 3.1.y − 3.3.y, ES = 3.5.x − 3.6.x, ENS = 3.5.y − 9.15.y, MNS = 9.15.y − 2.2.y,
        MW = 8.3.x − 8.4.x (left is +x), AU = 1e-5 rad.
        """
        F0, _ = self.fp_basis()
        fp = lambda label: F0[self.fp_index(label)]  # noqa: E731
        return {
            "IRISD": (fp("3.1")[1] - fp("3.3")[1]) / 1024.0,
            "ES": (fp("3.5")[0] - fp("3.6")[0]) / 1024.0,
            "ENS": (fp("3.5")[1] - fp("9.15")[1]) / 1024.0,
            "MNS": (fp("9.15")[1] - fp("2.2")[1]) / 1024.0,
            "MW": (fp("8.3")[0] - fp("8.4")[0]) / 1024.0,
            "AU": 1e-5,
        }

    def vertex_normals(self, P: np.ndarray | None = None) -> np.ndarray:
        """(V, 3) unit area-weighted vertex normals at P (neutral if None)."""
        X = self.R0 if P is None else self.vertices(P)
        return vertex_normals(X, self.faces)

    # ------------------------------------------------------------- textures
    def blend_weights(self, P):
        """Texture weights w_k(P) = exp(−‖P − P_k‖/σ) / Σ_j exp(−‖P − P_j‖/σ).

        Args:
            P: (..., p) numpy array or torch tensor (differentiable).
        Returns:
            (..., K) weights summing to 1, same array type as P.
        """
        torch = sys.modules.get("torch")          # a tensor implies torch is imported: never import it here
        if torch is not None and isinstance(P, torch.Tensor):
            keys = torch.as_tensor(self.key_postures, dtype=P.dtype, device=P.device)
            d = torch.sqrt(((P[..., None, :] - keys) ** 2).sum(-1) + 1e-12)
            return torch.softmax(-d / self.blend_sigma, dim=-1)
        P = np.asarray(P, dtype=np.float64)
        d = np.sqrt(((P[..., None, :] - self.key_postures) ** 2).sum(-1) + 1e-12)
        z = -d / self.blend_sigma
        z = np.exp(z - z.max(-1, keepdims=True))
        return z / z.sum(-1, keepdims=True)

    def blended_texture(self, P: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 texture blended for posture P (p,)."""
        w = self.blend_weights(check_params(self, P))
        tex = np.tensordot(w, self.textures.astype(np.float32), axes=(0, 0))
        return np.clip(tex + 0.5, 0, 255).astype(np.uint8)

    # --------------------------------------------------------------- export
    def to_trimesh(self, P: np.ndarray | None = None, texture: str | int | None = None):
        """A textured trimesh.Trimesh of the posture P (neutral if None).

        texture: a texture name/index, or None for the blend at P.
        """
        import trimesh  # trimesh: slow to import, only to export meshes

        P = np.zeros(self.n_params) if P is None else check_params(self, P)
        if texture is None:
            img = self.blended_texture(P)
        else:
            k = self.texture_names.index(texture) if isinstance(texture, str) else int(texture)
            img = self.textures[k]
        uv = self.uv.copy()
        uv[:, 1] = 1.0 - uv[:, 1]  # trimesh/OBJ: v grows upwards
        visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(img))
        return trimesh.Trimesh(self.vertices(P), self.faces, visual=visual, process=False)


#: Mesh formats of `export_mesh` (trimesh exporters).
MESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".stl", ".off")


def export_mesh(clone: Clone, path: str | os.PathLike, P: np.ndarray | None = None) -> list[Path]:
    """Write the textured posture P (neutral if None) as a mesh, format by suffix (MESH_SUFFIXES).

    .obj and .gltf carry companion files (material, texture, buffers); they are written beside the
    mesh as `STEM_<name>` (`STEM.mtl` for the material), the references inside rewritten, and every
    file is published together (`render.files.Outputs`; the folder is created). Returns the paths.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise FapcloneError(f"unsupported mesh format {suffix!r} (use {', '.join(MESH_SUFFIXES)})")
    mesh = clone.to_trimesh(P)
    if suffix == ".obj":
        from trimesh.exchange.obj import export_obj  # trimesh: slow to import, only to export meshes
        mtl = f"{path.stem}.mtl"
        text, files = export_obj(mesh, include_texture=True, return_texture=True, mtl_name=mtl)
        main, files = _rename_companions(text.encode(), files, path.stem, keep=(mtl,), refer_in=(mtl,))
    else:
        data = mesh.export(file_type=suffix[1:])
        if isinstance(data, dict):                          # gltf: model.gltf + buffers
            main_name = next(k for k in data if k.endswith(suffix))
            main, files = _rename_companions(data.pop(main_name), data, path.stem)
        else:
            main, files = (data if isinstance(data, bytes) else data.encode()), {}
    with Outputs() as out:
        written = [out.write(path, lambda f: f.write(main))]
        for name, blob in files.items():
            written.append(out.write(path.parent / name, lambda f, b=blob: f.write(b)))
    return written


def _rename_companions(main: bytes, files: dict, stem: str, keep=(), refer_in=()):
    """Companion files named `STEM_<name>` (but `keep`), references rewritten in `main` and in
    the companions named in `refer_in`."""
    new = {k: (k if k in keep else f"{stem}_{k}") for k in files}
    def rewrite(b):
        b = b if isinstance(b, bytes) else str(b).encode()
        for k, v in new.items():
            if k != v:
                b = b.replace(k.encode(), v.encode())
        return b
    main = rewrite(main)
    out = {new[k]: (rewrite(v) if k in refer_in else (v if isinstance(v, bytes) else str(v).encode()))
           for k, v in files.items()}
    return main, out


# ---------------------------------------------------------------------- checks
def face_box(clone: Clone) -> tuple[np.ndarray, np.ndarray]:
    """(3,) centre and (3,) size of the neutral feature points' box (whole vertex set if none),
    mm in the model frame: where a rig frames the face and a tracker starts looking for it."""
    F0, _ = clone.fp_basis()
    pts = F0 if len(F0) >= 4 else clone.R0
    if len(F0) >= 4:   # the top of the skull (11.4) is not face
        keep = [i for i, s in enumerate(clone.fp_labels) if s != "11.4"]
        pts = F0[keep]
    lo, hi = pts.min(0), pts.max(0)
    return (lo + hi) / 2, hi - lo


def check_params(clone: Clone, P) -> np.ndarray:
    """P as float64 (p,) or (N, p); FapcloneError on wrong length or non-finite values."""
    P = np.asarray(P, dtype=np.float64)
    if P.ndim not in (1, 2) or P.shape[-1] != clone.n_params:
        raise FapcloneError(
            f"P must have shape ({clone.n_params},) or (N, {clone.n_params}), got {P.shape}"
        )
    if not np.all(np.isfinite(P)):
        raise FapcloneError("P contains NaN or infinite values")
    return P


def _fail(msg: str):
    raise CloneFileError(msg)


def validate(c: Clone) -> None:
    """Check shapes, dtypes, finiteness and index ranges; raise CloneFileError naming the problem."""
    def finite(name, a):
        if not np.all(np.isfinite(a)):
            _fail(f"clone {name} contains NaN or infinite values")

    V = c.R0.shape[0] if c.R0.ndim == 2 else -1
    if c.R0.ndim != 2 or c.R0.shape[1] != 3 or V < 4:
        _fail(f"clone R0 must be (V, 3) with V >= 4, got {c.R0.shape}")
    if c.M.ndim != 2 or c.M.shape[0] != 3 * V or c.M.shape[1] < 1:
        _fail(f"clone M must be ({3 * V}, p), got {c.M.shape}")
    p = c.M.shape[1]
    finite("R0", c.R0)
    finite("M", c.M)
    if c.faces.ndim != 2 or c.faces.shape[1] != 3 or len(c.faces) == 0:
        _fail(f"clone faces must be (T, 3), got {c.faces.shape}")
    if c.faces.min() < 0 or c.faces.max() >= V:
        _fail(f"clone faces index vertices outside 0..{V - 1}")
    if c.uv.shape != (V, 2):
        _fail(f"clone uv must be ({V}, 2), got {c.uv.shape}")
    finite("uv", c.uv)
    if c.part.shape != (V,) or c.part.min() < 0 or c.part.max() >= len(PARTS):
        _fail("clone part labels must be (V,) indices into PARTS")
    if c.mobile.shape != (V,):
        _fail(f"clone mobile mask must be ({V},), got {c.mobile.shape}")
    if c.textures.ndim != 4 or c.textures.shape[-1] != 3 or c.textures.dtype != np.uint8:
        _fail(f"clone textures must be (K, H, W, 3) uint8, got {c.textures.shape} {c.textures.dtype}")
    K = c.textures.shape[0]
    if c.key_postures.shape != (K, p):
        _fail(f"clone key_postures must be ({K}, {p}), got {c.key_postures.shape}")
    finite("key_postures", c.key_postures)
    if len(c.texture_names) != K:
        _fail(f"clone needs {K} texture names, got {len(c.texture_names)}")
    if not (np.isfinite(c.blend_sigma) and c.blend_sigma > 0):
        _fail("clone blend_sigma must be a positive number")
    if len(c.param_names) != p or len(c.param_meanings) != p:
        _fail(f"clone needs {p} parameter names and meanings")
    if c.param_ranges.shape != (p, 2) or np.any(c.param_ranges[:, 0] > c.param_ranges[:, 1]):
        _fail(f"clone param_ranges must be ({p}, 2) with min <= max")
    finite("param_ranges", c.param_ranges)
    F = len(c.fp_labels)
    if c.fp_vertices.shape != (F, 3) or c.fp_weights.shape != (F, 3):
        _fail(f"clone feature points need ({F}, 3) vertices and weights")
    if F and (c.fp_vertices.min() < 0 or c.fp_vertices.max() >= V):
        _fail(f"clone feature points index vertices outside 0..{V - 1}")
    finite("fp_weights", c.fp_weights)
    if F and not np.allclose(c.fp_weights.sum(1), 1.0, atol=1e-6):
        _fail("clone feature-point weights must sum to 1")
    if len(set(c.fp_labels)) != F:
        _fail("clone feature-point labels must be unique")
    if c.param_std.shape != (p,) or not np.all(np.isfinite(c.param_std)) or np.any(c.param_std <= 0):
        _fail(f"clone param_std must be ({p},) positive numbers, got shape {c.param_std.shape}")
    for label, v in c.visemes.items():
        if v.shape != (p,) or not np.all(np.isfinite(v)):
            _fail(f"clone viseme {label!r} must be ({p},) finite numbers, got shape {v.shape}")


class FaceGeometry(NamedTuple):
    """Per-triangle geometry of a posed mesh, computed once and shared by the views.

    normals: (T, 3) unnormalised face normals (b − a) × (c − a) (length twice the area);
    corner_sums: (T, 3) a + b + c (3 × the centroid).
    """

    normals: np.ndarray
    corner_sums: np.ndarray


@numba.njit(cache=True, nogil=True)
def _face_geometry_kernel(X, faces, fn, csum):  # pragma: no cover - compiled
    for t in range(faces.shape[0]):
        i, j, k = faces[t, 0], faces[t, 1], faces[t, 2]
        u0, u1, u2 = X[j, 0] - X[i, 0], X[j, 1] - X[i, 1], X[j, 2] - X[i, 2]
        v0, v1, v2 = X[k, 0] - X[i, 0], X[k, 1] - X[i, 1], X[k, 2] - X[i, 2]
        fn[t, 0] = u1 * v2 - u2 * v1
        fn[t, 1] = u2 * v0 - u0 * v2
        fn[t, 2] = u0 * v1 - u1 * v0
        for d in range(3):
            csum[t, d] = X[i, d] + X[j, d] + X[k, d]


@numba.njit(cache=True, nogil=True)
def _vertex_normals_kernel(faces, fn, out):  # pragma: no cover - compiled
    out[:] = 0.0
    for t in range(faces.shape[0]):
        for c in range(3):
            v = faces[t, c]
            for d in range(3):
                out[v, d] += fn[t, d]
    for v in range(out.shape[0]):
        s = 1.0 / max(np.sqrt(out[v, 0] ** 2 + out[v, 1] ** 2 + out[v, 2] ** 2), 1e-12)
        for d in range(3):
            out[v, d] *= s


def face_geometry(X: np.ndarray, faces: np.ndarray) -> FaceGeometry:
    """Face normals and corner sums of the mesh X (V, 3), faces (T, 3) (a compiled loop: the
    fitting loop's visibility pass calls it every level)."""
    X = np.ascontiguousarray(X, np.float64)
    faces = np.ascontiguousarray(faces, np.int64)
    fn, csum = np.empty((len(faces), 3)), np.empty((len(faces), 3))
    _face_geometry_kernel(X, faces, fn, csum)
    return FaceGeometry(fn, csum)


def vertex_normals(X: np.ndarray, faces: np.ndarray, face_normals: np.ndarray | None = None) -> np.ndarray:
    """(V, 3) unit area-weighted vertex normals of the mesh (X (V, 3), faces (T, 3)).

    face_normals: the (T, 3) `FaceGeometry.normals` when already computed.
    """
    if face_normals is None:
        face_normals = face_geometry(X, faces).normals
    out = np.empty((len(X), 3))
    _vertex_normals_kernel(np.ascontiguousarray(faces, np.int64), np.ascontiguousarray(face_normals, np.float64), out)
    return out


def unit_rows(x: np.ndarray) -> np.ndarray:
    """(N, 3) rows of x (N, 3) scaled to unit length (zero rows stay zero)."""
    return x / np.maximum(np.sqrt(np.einsum("ij,ij->i", x, x)), 1e-12)[:, None]


# ------------------------------------------------------------------------ file
_ARRAYS = ("R0", "M", "faces", "uv", "part", "mobile", "textures", "key_postures",
           "param_ranges", "fp_vertices", "fp_weights")
_DTYPES = {"faces": np.int32, "part": np.int8, "mobile": bool, "textures": np.uint8,
           "fp_vertices": np.int64}


def save(clone: Clone, path: str | os.PathLike) -> Path:
    """Write the clone to `path` (.npz) atomically (temporary file in the folder, then rename)."""
    path = Path(path)
    meta = {
        "format": FORMAT_NAME, "version": FORMAT_VERSION, "name": clone.name,
        "param_names": list(clone.param_names), "param_meanings": list(clone.param_meanings),
        "texture_names": list(clone.texture_names),
        "blend_law": {"kind": "normalised_decreasing_exponential", "sigma": clone.blend_sigma},
        "fp_labels": list(clone.fp_labels), "info": clone.info,
        "viseme_names": list(clone.visemes),
    }
    arrays = {k: getattr(clone, k) for k in _ARRAYS}
    arrays["param_std"] = clone.param_std
    arrays["viseme_postures"] = np.array(list(clone.visemes.values()), np.float64).reshape(-1, clone.n_params)
    atomic_write(path, lambda f: np.savez_compressed(f, meta=np.array(json.dumps(meta)), **arrays))
    return path


def _numeric(a, name: str) -> np.ndarray:
    if a.dtype.kind not in "biuf":
        _fail(f"clone array {name} has non-numeric dtype {a.dtype}")
    return a.astype(np.float64)


def load(path: str | os.PathLike) -> Clone:
    """Read and validate a clone file; CloneFileError (one line) on any problem."""
    path = Path(path)
    data = read_npz(path, "clone", CloneFileError)
    if "meta" not in data:
        _fail(f"{path}: not a clone file (no 'meta' entry)")
    try:
        meta = json.loads(str(data["meta"]))
    except (json.JSONDecodeError, TypeError):
        _fail(f"{path}: clone metadata is not valid JSON")
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
        _fail(f"{path}: not a fapclone clone file")
    if meta.get("version") != FORMAT_VERSION:
        _fail(f"{path}: clone format version {meta.get('version')!r} is not supported "
              f"(this fapclone reads version {FORMAT_VERSION})")
    missing = [k for k in _ARRAYS if k not in data]
    if missing:
        _fail(f"{path}: clone file lacks arrays {', '.join(missing)}")
    try:
        arrays = {}
        for k in _ARRAYS:
            a = data[k]
            if a.dtype.kind not in "biuf":
                _fail(f"{path}: clone array {k} has non-numeric dtype {a.dtype}")
            dtype = np.dtype(_DTYPES.get(k, np.float64))
            if dtype.kind in "biu" and not np.all((a == np.round(a)) & (np.abs(a) < 2 ** 31)):
                _fail(f"{path}: clone array {k} must hold integers")
            arrays[k] = a.astype(dtype)
        # param_std and the visemes: arrays since they are fields; older files keep them in info
        extra = {}
        if "param_std" in data:
            extra["param_std"] = _numeric(data["param_std"], "param_std")
        if "viseme_postures" in data:
            names = [str(s) for s in meta.get("viseme_names", [])]
            postures = _numeric(data["viseme_postures"], "viseme_postures")
            if postures.ndim != 2 or len(postures) != len(names):
                _fail(f"clone viseme_postures must be ({len(names)}, p), got {postures.shape}")
            extra["visemes"] = dict(zip(names, postures))
        return Clone(
            name=str(meta["name"]),
            texture_names=tuple(str(s) for s in meta["texture_names"]),
            blend_sigma=float(meta["blend_law"]["sigma"]),
            param_names=tuple(str(s) for s in meta["param_names"]),
            param_meanings=tuple(str(s) for s in meta["param_meanings"]),
            fp_labels=tuple(str(s) for s in meta["fp_labels"]),
            info=dict(meta.get("info", {})),
            **arrays, **extra,
        )
    except CloneFileError as e:
        _fail(f"{path}: {e}")
    except (KeyError, TypeError, ValueError) as e:
        _fail(f"{path}: invalid clone metadata ({type(e).__name__}: {e})")
