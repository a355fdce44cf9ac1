"""The MediaPipe 478-landmark topology: named indices, loops, the rigid set, MPEG-4 feature points,
and the canonical face mesh read from the model bundle (`face_landmarker.task`).

The canonical mesh (468 vertices, 898 triangles, UVs) is the `GeometryPipelineMetadata` protobuf
inside the bundle (a stored zip); it is parsed here with a small wire-format reader, so nothing but
the model file the landmarker needs anyway is read. The 10 iris points (468–477) are not in it:
their canonical positions are MediaPipe's `face_model_with_iris.obj` values (centres
(±31.82, 26.36, 38.26) mm, rings 6 mm around them).

The mesh is a disc (its only boundary is the 36-vertex face oval): the mouth is closed by 18
triangles on the inner-lip loop and each eye by 14 on its lid loop (`MOUTH_TRIANGLES`,
`EYE_TRIANGLES`); a clone deletes them to open the mouth and the eyes.
"""
from __future__ import annotations

import functools
import struct
import zipfile
import zlib
from dataclasses import dataclass

import numpy as np

from render.errors import FapcloneError

N_LANDMARKS = 478
N_MESH = 468

# ---------------------------------------------------------------- loops (face's own left/right)
#: Inner-lip contour, right corner → left corner (upper; lower).
INNER_LIP_UPPER = (78, 191, 80, 81, 82, 13, 312, 311, 310, 415, 308)
INNER_LIP_LOWER = (78, 95, 88, 178, 87, 14, 317, 402, 318, 324, 308)
#: Outer-lip contour, right corner → left corner.
OUTER_LIP_UPPER = (61, 185, 40, 39, 37, 0, 267, 269, 270, 409, 291)
OUTER_LIP_LOWER = (61, 146, 91, 181, 84, 17, 314, 405, 321, 375, 291)
#: The mesh boundary, clockwise from the forehead top (10) seen from the front.
FACE_OVAL = (10, 338, 297, 332, 284, 251, 389, 356, 454, 323, 361, 288, 397, 365, 379, 378, 400, 377,
             152, 148, 176, 149, 150, 136, 172, 58, 132, 93, 234, 127, 162, 21, 54, 103, 67, 109)
#: Lid margins, outer corner → inner corner.
RIGHT_EYE_UPPER = (33, 246, 161, 160, 159, 158, 157, 173, 133)
RIGHT_EYE_LOWER = (33, 7, 163, 144, 145, 153, 154, 155, 133)
LEFT_EYE_UPPER = (263, 466, 388, 387, 386, 385, 384, 398, 362)
LEFT_EYE_LOWER = (263, 249, 390, 373, 374, 380, 381, 382, 362)
RIGHT_IRIS, LEFT_IRIS = 468, 473

#: Triangles (indices into the canonical triangle list) closing the mouth and the eyes.
MOUTH_TRIANGLES = (4, 5, *range(882, 898))
EYE_TRIANGLES = {"right": (0, 1, 39, 41, 527, 529, 575, 577, 591, 593, 611, 613, 627, 629),
                 "left": (2, 3, 38, 40, 526, 528, 574, 576, 590, 592, 610, 612, 626, 628)}

#: Points that do not move in speech, for the per-frame rigid (similarity) alignment: forehead, nose
#: bridge, eye corners, temples and lateral brow ridge, infra-orbital rim. No lips, jaw, lower
#: cheeks, nose wings or tip, eyelid margins or brows (measured: 0.33–0.52 mm temporal std on GRID).
STATIC = (10, 151, 9, 8, 168, 6, 197, 195, 109, 338, 67, 297, 108, 337, 69, 299,
          33, 263, 133, 362, 130, 359, 243, 463, 71, 301, 21, 251, 162, 389, 139, 368,
          143, 372, 116, 345, 111, 340, 31, 261)

#: Landmarks of the speech articulators, for the guided analysis (`tracker.clones.from_video`).
LIPS = tuple(sorted(set(INNER_LIP_UPPER + INNER_LIP_LOWER + OUTER_LIP_UPPER + OUTER_LIP_LOWER
                        + (185, 40, 39, 37, 267, 269, 270, 409, 146, 91, 181, 84, 314, 405, 321, 375,
                           191, 80, 81, 82, 312, 311, 310, 415, 95, 88, 178, 87, 317, 402, 318, 324,
                           76, 62, 183, 42, 41, 38, 12, 268, 271, 272, 407, 292, 306, 77, 96, 89, 90,
                           179, 180, 85, 86, 15, 16, 316, 315, 403, 404, 319, 320, 325, 307))))
UPPER_LIP = tuple(sorted(set(INNER_LIP_UPPER[1:-1] + OUTER_LIP_UPPER[1:-1]
                             + (183, 42, 41, 38, 12, 268, 271, 272, 407))))
LOWER_LIP = tuple(sorted(set(INNER_LIP_LOWER[1:-1] + OUTER_LIP_LOWER[1:-1]
                             + (96, 89, 179, 86, 15, 316, 403, 319, 325, 90, 180, 85, 16, 315, 404, 320))))
CHIN = 152

#: MPEG-4 feature point → [(landmark, weight)] (weights sum to 1). The inner/outer lip midpoints
#: (2.6–2.9, 8.5–8.8) interpolate the contour at half the corner's |x| on the canonical mesh; brows
#: average MediaPipe's upper and lower brow rows. Ears (10.x), tongue (6.x), teeth (9.8–9.11) and the
#: skull top (11.4–11.6) have no landmark. Checked on GRID frames and the canonical mesh.
FEATURE_POINTS: dict[str, tuple[tuple[int, float], ...]] = {
    "2.1": ((152, 1.0),), "2.2": ((13, 1.0),), "2.3": ((14, 1.0),), "2.4": ((308, 1.0),),
    "2.5": ((78, 1.0),),
    "2.6": ((311, 0.883), (310, 0.117)), "2.7": ((81, 0.883), (80, 0.117)),
    "2.8": ((317, 0.043), (402, 0.957)), "2.9": ((87, 0.043), (178, 0.957)),
    "2.10": ((199, 1.0),), "2.11": ((400, 1.0),), "2.12": ((176, 1.0),), "2.13": ((397, 1.0),),
    "2.14": ((172, 1.0),),
    "3.1": ((386, 1.0),), "3.2": ((159, 1.0),), "3.3": ((374, 1.0),), "3.4": ((145, 1.0),),
    "3.5": ((473, 1.0),), "3.6": ((468, 1.0),), "3.7": ((263, 1.0),), "3.8": ((133, 1.0),),
    "3.9": ((253, 1.0),), "3.10": ((23, 1.0),), "3.11": ((362, 1.0),), "3.12": ((33, 1.0),),
    "3.13": ((257, 1.0),), "3.14": ((27, 1.0),),
    "4.1": ((336, 0.5), (285, 0.5)), "4.2": ((107, 0.5), (55, 0.5)),
    "4.3": ((334, 0.5), (282, 0.5)), "4.4": ((105, 0.5), (52, 0.5)),
    "4.5": ((300, 0.5), (276, 0.5)), "4.6": ((70, 0.5), (46, 0.5)),
    "5.1": ((425, 1.0),), "5.2": ((205, 1.0),), "5.3": ((347, 1.0),), "5.4": ((118, 1.0),),
    "8.1": ((0, 1.0),), "8.2": ((17, 1.0),), "8.3": ((291, 1.0),), "8.4": ((61, 1.0),),
    "8.5": ((267, 0.283), (269, 0.717)), "8.6": ((37, 0.283), (39, 0.717)),
    "8.7": ((314, 0.155), (405, 0.845)), "8.8": ((84, 0.155), (181, 0.845)),
    "8.9": ((37, 1.0),), "8.10": ((267, 1.0),),
    "9.1": ((331, 1.0),), "9.2": ((102, 1.0),), "9.3": ((4, 1.0),), "9.4": ((98, 1.0),),
    "9.5": ((327, 1.0),), "9.6": ((122, 1.0),), "9.7": ((351, 1.0),), "9.12": ((195, 1.0),),
    "9.13": ((343, 1.0),), "9.14": ((114, 1.0),), "9.15": ((2, 1.0),),
    "11.1": ((10, 1.0),), "11.2": ((103, 1.0),), "11.3": ((332, 1.0),),
}

#: Feature points compared with the detector, by region (`landmark_nme`, honest status).
NME_REGIONS: dict[str, tuple[str, ...]] = {
    "lips": ("2.2", "2.3", "2.4", "2.5", "8.1", "8.2", "8.3", "8.4"),
    "eyes": ("3.7", "3.8", "3.11", "3.12"),
    "nose": ("9.3", "9.15"),
    "chin": ("2.1", "2.10"),
}


def fp_weights_matrix(labels) -> np.ndarray:
    """(F, 478) matrix W with FP = W @ landmarks for the given feature-point labels (read-only:
    built once per label list, the tracker asks every frame)."""
    return _fp_weights_matrix(tuple(labels))


@functools.lru_cache(maxsize=64)
def _fp_weights_matrix(labels: tuple) -> np.ndarray:
    W = np.zeros((len(labels), N_LANDMARKS))
    for i, lab in enumerate(labels):
        for k, w in FEATURE_POINTS[lab]:
            W[i, k] += w
    W.setflags(write=False)
    return W


def interocular_px(points: np.ndarray) -> np.ndarray:
    """(...,) inter-ocular distance (outer eye corners 33–263, image plane) of (..., 478, ≥2) points."""
    p = np.asarray(points)
    return np.linalg.norm(p[..., 263, :2] - p[..., 33, :2], axis=-1)


def lip_aperture(points: np.ndarray) -> np.ndarray:
    """(...,) the detector's lip aperture: the inner-lip midpoints' gap (13–14) over the
    inter-ocular distance, image plane, of (..., 478, ≥2) landmarks (≤ 0.015 at a /p/ on GRID)."""
    p = np.asarray(points, np.float64)
    gap = np.linalg.norm(p[..., INNER_LIP_UPPER[5], :2] - p[..., INNER_LIP_LOWER[5], :2], axis=-1)
    return gap / interocular_px(p)


# ------------------------------------------------------------- canonical mesh
@dataclass(frozen=True)
class CanonicalFace:
    """MediaPipe's canonical face (MPEG-4 head frame, mm).

    vertices: (478, 3) with the iris points; uv: (468, 2) texture coordinates, v down (image rows);
    triangles: (898, 3) int64 over the 468 mesh vertices, counter-clockwise seen from +z;
    procrustes_ids / procrustes_weights: MediaPipe's own rigid basis (it includes jaw points).
    """

    vertices: np.ndarray
    uv: np.ndarray
    triangles: np.ndarray
    procrustes_ids: np.ndarray
    procrustes_weights: np.ndarray


_METADATA = "geometry_pipeline_metadata_landmarks.binarypb"
_IRIS_MM = np.array([[-31.82, 26.36, 38.26], [-25.82, 26.36, 38.24], [-31.82, 32.36, 38.77],
                     [-37.82, 26.36, 36.80], [-31.82, 20.36, 37.76], [31.82, 26.36, 38.26],
                     [37.82, 26.36, 36.80], [31.82, 32.36, 38.77], [25.82, 26.36, 38.24],
                     [31.82, 20.36, 37.76]])


def canonical_face(model_path) -> CanonicalFace:
    """The canonical mesh inside the landmarker bundle; FapcloneError if it is not readable."""
    try:
        with zipfile.ZipFile(model_path) as z:
            buf = z.read(_METADATA)
        return _parse_metadata(buf)
    except (OSError, KeyError, zipfile.BadZipFile, ValueError, struct.error, zlib.error, EOFError,
            NotImplementedError, RuntimeError) as e:    # zipfile: unknown compression / "encrypted" flag
        raise FapcloneError(f"{model_path}: no readable canonical face mesh in the landmarker model "
                            f"({type(e).__name__}: {e})") from None


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = result = 0
    while True:
        if i >= len(buf):
            raise ValueError("truncated varint")
        b = buf[i]
        i += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, i
        shift += 7
        if shift > 63:
            raise ValueError("varint too long")


def _fields(buf: bytes):
    """(field number, wire type, value) of a protobuf message: int for varints, bytes otherwise."""
    i, n = 0, len(buf)
    while i < n:
        key, i = _varint(buf, i)
        field, wt = key >> 3, key & 7
        if wt == 0:
            v, i = _varint(buf, i)
        elif wt in (1, 5):
            size = 8 if wt == 1 else 4
            v, i = buf[i:i + size], i + size
        elif wt == 2:
            ln, i = _varint(buf, i)
            v, i = buf[i:i + ln], i + ln
        else:
            raise ValueError(f"unsupported wire type {wt}")
        if i > n:
            raise ValueError("truncated message")
        yield field, wt, v


def _parse_metadata(buf: bytes) -> CanonicalFace:
    mesh, basis = None, []
    for f, wt, v in _fields(buf):
        if f == 1 and wt == 2:
            mesh = v
        elif f == 2 and wt == 2:
            lid, w = 0, 0.0
            for f2, wt2, v2 in _fields(v):
                if f2 == 1 and wt2 == 0:
                    lid = v2
                elif f2 == 2 and wt2 == 5:
                    w = struct.unpack("<f", v2)[0]
            basis.append((lid, w))
    if mesh is None:
        raise ValueError("no canonical mesh")
    vb: list[float] = []
    ib: list[int] = []
    for f, wt, v in _fields(mesh):
        if f == 3:
            if wt == 5:
                vb.append(struct.unpack("<f", v)[0])
            elif wt == 2:
                vb.extend(struct.unpack(f"<{len(v) // 4}f", v[:len(v) // 4 * 4]))
            else:
                raise ValueError(f"vertex buffer with wire type {wt}")
        elif f == 4:
            if wt == 0:
                ib.append(v)
            elif wt != 2:
                raise ValueError(f"index buffer with wire type {wt}")
            else:
                j = 0
                while j < len(v):
                    x, j = _varint(v, j)
                    ib.append(x)
    vbuf = np.asarray(vb, np.float64).reshape(-1, 5)
    tri = np.asarray(ib, np.int64).reshape(-1, 3)
    if len(vbuf) != N_MESH or tri.min() < 0 or tri.max() >= N_MESH:
        raise ValueError(f"unexpected canonical mesh ({len(vbuf)} vertices)")
    return CanonicalFace(vertices=np.vstack([vbuf[:, :3] * 10.0, _IRIS_MM]), uv=vbuf[:, 3:5].copy(),
                         triangles=tri, procrustes_ids=np.array([b[0] for b in basis], np.int64),
                         procrustes_weights=np.array([b[1] for b in basis], np.float64))
