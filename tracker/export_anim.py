"""Animation sources for the glTF export: a track, or a FAP stream interpreted by the clone.

`load_animation` reads P(t) and the head pose from a track (`.npz`: `tracker.tracking.track.load_track`
or any `.npz` with `P`, `rotation`, `translation`, `fps`) or from a `.fap`/`.fba` stream, which goes
through model-based interpretation (eq. 2, `tracker.fap.interpret.Interpreter`), so any clone plays any
stream; the stream's head rotation (FAPs 48-50, when transmitted) becomes the pose, it has no translation.
`export_animation` writes the glb (`render.gltf`) and returns a summary.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from render.errors import FapcloneError
from render.gltf import Animation, CameraInfo, write_glb

from tracker.fap.interpret import Interpreter
from tracker.fap.io import read_stream
from tracker.fap.params import head_rotation
from tracker.playback import load_sequence


@dataclass(frozen=True)
class ExportSummary:
    """What `export_animation` wrote: frames, fps, seconds, source kind, whether the pose is animated."""

    output: str
    frames: int
    fps: float
    seconds: float
    source: str
    rotation: bool
    translation: bool
    camera: bool
    bytes: int


def load_animation(clone, source, kind: str | None = None, fps: float | None = None) -> tuple[Animation, str]:
    """(Animation, kind) of a track `.npz` or a `.fap`/`.fba` stream, for `clone`.

    Args:
        clone: the clone that plays it (a stream is interpreted with it).
        source: path of the file.
        kind: "track", "fap" or "fba" (None: by suffix; a .npz is a track).
        fps: overrides the file's frame rate.
    """
    p = Path(source)
    if not p.is_file():
        raise FapcloneError(f"animation source not found: {source}")
    kind = kind or {".fap": "fap", ".fba": "fba"}.get(p.suffix.lower(), "track")
    if kind == "track":
        seq = load_sequence(p, clone)
        return Animation(seq.P, fps or seq.fps, seq.rotation, seq.translation, name=p.stem), kind

    stream, notes = read_stream(p)
    for note in notes:
        warnings.warn(f"{p.name}: {note}")
    if stream.n_frames == 0:
        raise FapcloneError(f"{source}: the stream has no frames")
    P = Interpreter(clone).params(stream.values, stream.masks)
    head = stream.masks[:, 47:50]
    rotation = head_rotation(np.where(head, stream.values[:, 47:50], 0)) if head.any() else None
    rate = fps or float(stream.fps)
    frames = stream.frames - stream.frames[0]
    times = frames / rate if np.all(np.diff(frames) > 0) else None
    return Animation(P, rate, rotation, None, name=p.stem, times=times), kind


def export_animation(clone, source, output, kind: str | None = None, camera: CameraInfo | None = None,
                     fps: float | None = None) -> ExportSummary:
    """Write `clone` animated by `source` (see `load_animation`) as a glb at `output`."""
    anim, kind = load_animation(clone, source, kind, fps)
    size = write_glb(Path(output), clone, anim, camera)
    F = len(anim.P)
    seconds = float(anim.times[-1]) if anim.times is not None else (F - 1) / anim.fps
    return ExportSummary(str(output), F, float(anim.fps), round(seconds, 4), kind,
                         anim.rotation is not None, anim.translation is not None, camera is not None, size)
