"""The two procedural speakers shipped with fapclone, `default` and `other`, and clone lookup.

A speaker = a morphology (head shape), an articulation style (nonlinear ground truth) and a seed.
Its clone is what the paper's pipeline gives: a simulated capture of the viseme corpus analysed by
the guided PCA builder, plus three painted key textures. Clones are deterministic and cached in
`$FAPCLONE_CACHE` (default `~/.cache/fapclone`), keyed by the hash of the generating code.
"""
from __future__ import annotations

import hashlib
import os
from dataclasses import asdict
from pathlib import Path

import numpy as np

from render import clone as clone_file
from render.clone import Clone
from render.errors import FapcloneError

from tracker.clones.articulation import Articulator, Style, capture_session
from tracker.clones.build import PARAM_MEANINGS, PARAM_NAMES, Model, guided_pca
from tracker.clones.head import SKIN, HeadMesh, Morphology, build_head
from tracker.clones.paint import KEYS, _noise, paint_textures

SPEAKER_VERSION = 1
#: Norm (mm per unit of every parameter) above which a row of M is articulation, not noise.
MOBILE_MM = 0.3

SPEAKERS: dict[str, dict] = {
    "default": {"morphology": Morphology(), "style": Style(), "seed": 1},
    "other": {
        "morphology": Morphology(half_width=79.0, half_height=122.0, half_depth=99.0, eye_x=33.5,
                                 nose_length=30.0, nose_width=19.0, subnasal_y=-18.0, lip_y=-45.0,
                                 mouth_half_width=27.0, upper_lip_height=6.5, lower_lip_height=11.5,
                                 lip_thickness=8.5, upper_lip_advance=2.5, chin_y=-108.0,
                                 jaw_taper=0.78, ear_size=1.1),
        "style": Style(jaw_gain=1.15, protrusion_mm=7.0, rounding=0.26, spread_mm=6.0,
                       upper_lip_mm=3.0, lower_lip_mm=6.0, condyle=(0.0, -10.0, 0.0)),
        "seed": 2,
    },
}


def cache_dir() -> Path:
    return Path(os.environ.get("FAPCLONE_CACHE", Path.home() / ".cache" / "fapclone"))


def _code_key() -> str:
    """Hash of the modules that generate a speaker: a cached clone is rebuilt when they change."""
    here = Path(__file__).resolve().parent
    h = hashlib.sha1()
    for name in ("head.py", "articulation.py", "paint.py", "build.py", "speakers.py"):
        h.update((here / name).read_bytes())
    return h.hexdigest()[:10]


def speaker_parts(name: str) -> tuple[HeadMesh, Morphology, Articulator, int]:
    if name not in SPEAKERS:
        raise FapcloneError(f"unknown speaker {name!r} (known: {', '.join(SPEAKERS)})")
    spec = SPEAKERS[name]
    head = build_head(spec["morphology"])
    return head, spec["morphology"], Articulator(head, spec["morphology"], spec["style"]), spec["seed"]


def capture_subsets(head: HeadMesh, art: Articulator) -> dict[str, np.ndarray]:
    """Named point subsets of a speaker's capture (indices into the vertices)."""
    skin = head.part == SKIN
    moving = (art.w_jaw > 1e-3) | (art.w_up > 1e-3) | (art.w_lo > 1e-3) | (art.w_peri > 1e-3)
    static = np.flatnonzero(skin & ~moving & (head.X[:, 1] > head.X[:, 1].min() + 10))
    lips = np.flatnonzero(skin & ((art.w_up > 0.3) | (art.w_lo > 0.3)))
    return {
        "lower_teeth": np.array([head.lower_teeth_point]),
        "static": static,
        "jaw": np.flatnonzero(art.w_jaw > 0.5),
        "lips": lips,
        "upper_lip": np.flatnonzero(skin & (art.w_up > 0.3)),
        "lower_lip": np.flatnonzero(skin & (art.w_lo > 0.3)),
    }


def make_capture(name: str) -> dict:
    """The simulated viseme capture of speaker `name` (arrays as in a capture .npz file)."""
    head, m, art, seed = speaker_parts(name)
    cap = capture_session(art, seed)
    out = {"points": cap["points"], "labels": cap["labels"], "neutral": np.array("sil"),
           "speaker": np.array(name),
           "true_controls": cap["controls"], "faces": head.faces, **capture_subsets(head, art)}
    return out


def clone_from_model(name: str, model: Model, head: HeadMesh, textures: np.ndarray,
                     info: dict) -> Clone:
    """Assemble a Clone from a built model, the head mesh and key textures."""
    V = head.X.shape[0]
    M = model.M.copy()
    # a point is mobile when the model moves it by more than the marker noise can explain
    moving = np.linalg.norm(M.reshape(V, 3, -1), axis=(1, 2)) > MOBILE_MM
    moving |= moving[mirror_partners(head.X)]             # the speakers are left/right symmetric
    # static parts carry no motion: noise on the skull is not articulation
    M.reshape(V, 3, -1)[~moving] = 0.0
    labels = list(model.labels)
    key_post = np.stack([model.scores[labels.index(k)] for k in KEYS])
    d = np.linalg.norm(key_post[:, None] - key_post[None], axis=-1)
    sigma = 0.5 * float(np.median(d[np.triu_indices(len(KEYS), 1)]))
    lo, hi = model.scores.min(0), model.scores.max(0)
    pad = 0.15 * (hi - lo)
    info = dict(info)
    info.update({"variance_explained": model.report()})
    return Clone(
        name=name, R0=model.R0, M=M, faces=head.faces.astype(np.int32), uv=head.uv,
        part=head.part, mobile=moving, textures=textures, key_postures=key_post,
        texture_names=KEYS, blend_sigma=sigma, param_names=PARAM_NAMES,
        param_meanings=PARAM_MEANINGS, param_ranges=np.stack([lo - pad, hi + pad], 1),
        fp_labels=head.fp_labels, fp_vertices=head.fp_vertices, fp_weights=head.fp_weights,
        info=info, param_std=model.scores.std(0), visemes=dict(zip(labels, model.scores)),
    )


def mirror_partners(X: np.ndarray) -> np.ndarray:
    """(V,) index of each vertex's mirror image (x → −x) in a symmetric mesh (itself if none)."""
    from scipy.spatial import cKDTree  # scipy's subpackages: slow to import, only here
    d, j = cKDTree(X).query(X * np.array([-1.0, 1.0, 1.0]))
    return np.where(d < 1e-6, j, np.arange(len(X)))


def generate_clone(name: str) -> Clone:
    """Build speaker `name` from scratch: capture → guided PCA → textures → Clone."""
    head, m, art, seed = speaker_parts(name)
    cap = capture_session(art, seed)
    model = guided_pca(cap["points"], cap["labels"], capture_subsets(head, art))
    return speaker_clone(name, model)


def speaker_clone(name: str, model: Model) -> Clone:
    """The clone of procedural speaker `name` from a model built on its capture."""
    head, m, art, seed = speaker_parts(name)
    if model.R0.shape != head.X.shape:
        raise FapcloneError(f"model has {model.R0.shape[0]} points, speaker {name!r} has {head.X.shape[0]}")
    textures = paint_textures(head, m, seed)
    spec = SPEAKERS[name]
    info = {"speaker_version": SPEAKER_VERSION, "morphology": asdict(spec["morphology"]),
            "style": asdict(spec["style"]), "lower_teeth_point": head.lower_teeth_point,
            "procedural": True}
    return clone_from_model(name, model, head, textures, info)


def get_clone(spec: str | os.PathLike) -> Clone:
    """A clone by speaker name ("default", "other": generated once, then cached) or by file path."""
    spec = str(spec)
    if spec in SPEAKERS:
        path = cache_dir() / f"{spec}-v{SPEAKER_VERSION}-f{clone_file.FORMAT_VERSION}-{_code_key()}.npz"
        if path.is_file():
            try:
                return clone_file.load(path)
            except FapcloneError:
                pass                                   # stale or damaged cache: rebuild
        c = generate_clone(spec)
        try:
            clone_file.save(c, path)
        except OSError:
            pass                                       # read-only cache: still usable
        return c
    if not (spec.endswith(".npz") or os.path.sep in spec or Path(spec).exists()):
        raise FapcloneError(f"unknown speaker {spec!r}: use {', '.join(SPEAKERS)} or a clone .npz path")
    return clone_file.load(spec)


def generic_clone(name: str, model: Model, faces: np.ndarray | None) -> Clone:
    """A clone of a capture that is not a procedural speaker (e.g. the ICT FaceKit mixtures).

    The mesh is the capture's `faces` (or a Delaunay triangulation of the frontal projection), the
    texture map a frontal planar projection with a neutral painted skin, no feature points.
    """
    from scipy.spatial import Delaunay  # scipy's subpackages: slow to import, only here

    X = model.R0
    if faces is None:
        faces = Delaunay(X[:, :2]).simplices
    faces = np.asarray(faces, dtype=np.int32)
    lo, hi = X[:, :2].min(0), X[:, :2].max(0)
    uv = np.stack([(X[:, 0] - lo[0]) / (hi[0] - lo[0]), (hi[1] - X[:, 1]) / (hi[1] - lo[1])], 1)
    rng = np.random.default_rng(0)
    base = np.empty((512, 512, 3), np.float32)
    base[:] = (206, 158, 136)
    base += (12 * _noise(rng, 512, (1, 4, 16), (1.0, 0.6, 0.5)))[..., None]
    textures = np.repeat(np.clip(base, 0, 255).astype(np.uint8)[None], 3, axis=0)
    labels = list(model.labels)
    keys = [k for k in KEYS if k in labels] or labels[1:4]
    keys = (keys + labels[1:4])[:3] if len(keys) < 3 else keys
    key_post = np.stack([model.scores[labels.index(k)] for k in keys])
    V = X.shape[0]
    mobile = np.linalg.norm(model.M.reshape(V, 3, -1), axis=(1, 2)) > MOBILE_MM
    lo_p, hi_p = model.scores.min(0), model.scores.max(0)
    pad = 0.15 * (hi_p - lo_p)
    return Clone(
        name=name, R0=X, M=model.M, faces=faces, uv=uv, part=np.zeros(V, np.int8), mobile=mobile,
        textures=textures, key_postures=key_post, texture_names=tuple(keys), blend_sigma=1.0,
        param_names=PARAM_NAMES, param_meanings=PARAM_MEANINGS,
        param_ranges=np.stack([lo_p - pad, hi_p + pad], 1), fp_labels=(),
        fp_vertices=np.zeros((0, 3), np.int64), fp_weights=np.zeros((0, 3)),
        info={"variance_explained": model.report()},
        param_std=model.scores.std(0), visemes=dict(zip(labels, model.scores)),
    )
