"""Playback: parameter sequences rendered to video, and tracks drawn over their videos.

- `load_sequence`: P (F, p) and the head pose per frame, from a track, a ground truth or any `.npz`
  with a `P` array, or from a `.fap` stream interpreted by a clone (eq. 2, `load_fap_sequence`);
- `play_video`: a sequence rendered by the lit OpenGL renderer (`render.gl`) to an `.mp4`;
- `overlay_video`: the fitted model drawn over every view of a recording, side by side (Fig. 4).
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from render.errors import FapcloneError
from render.overlay import draw_model, draw_points, draw_wireframe, side_by_side

from tracker.fap.params import head_rotation
from tracker.fap.fapfile import read_fap
from tracker.fap.interpret import Interpreter
from tracker.rig.video import VideoWriter, open_views, source_audio
from tracker.tracking.sequence import MAX_FPS, Track

__all__ = ["load_fap_sequence", "load_sequence", "play_video", "overlay_video", "MAX_FPS"]


def load_fap_sequence(path, clone) -> Track:
    """A .fap file interpreted by the clone (eq. 2, `tracker.fap.interpret.Interpreter`) → Track:
    P (F, p), head rotation from FAPs 48-50 when transmitted (else None), no translation, the
    file's fps."""
    stream = read_fap(path)
    if stream.n_frames == 0:
        raise FapcloneError(f"{path}: the stream has no frames")
    P = Interpreter(clone).params(stream.values, stream.masks)
    head = stream.masks[:, 47:50]
    rotation = head_rotation(np.where(head, stream.values[:, 47:50], 0)) if head.any() else None
    return Track(P=P, rotation=rotation, fps=float(stream.fps), clone=clone.name, source=str(path))


def load_sequence(path, clone) -> Track:
    """A P sequence of the clone → Track (rotation / translation None when absent; fps 25 when
    absent): an .npz file with a `P` array (a track, a ground truth, any P file: `Track.load`) or a
    .fap file (`load_fap_sequence`)."""
    p = Path(path)
    if not p.is_file():
        raise FapcloneError(f"params file not found: {path}")
    if p.suffix.lower() == ".fap":
        return load_fap_sequence(p, clone)
    seq = Track.load(p, require=("P",), what="params")
    if seq.n_params != clone.n_params:
        raise FapcloneError(f"{path}: P must be (F, {clone.n_params}) for clone {clone.name!r}, got {seq.P.shape}")
    return seq


def play_video(clone, seq: Track, camera, output, fps: float, base_pose, on_frame=None, audio=None) -> int:
    """Render `seq` (a Track: P, rotation | None, translation | None) through `camera` into `output` (.mp4).

    `base_pose` (rotation (3,), translation (3,)) stands in for a missing rotation/translation.
    `audio`: a `tracker.rig.video.Audio` heard from the first frame on (`source_audio(FILE,
    offset=S)` for `fapclone play --audio FILE --audio-offset S`), or None: silent.
    Returns the number of frames written.
    """
    from render.gl import Renderer        # OpenGL: loaded only to render

    F = seq.n_frames
    rot = seq.rotation if seq.rotation is not None else np.repeat(np.asarray(base_pose[0])[None], F, 0)
    trans = seq.translation if seq.translation is not None else np.repeat(np.asarray(base_pose[1])[None], F, 0)
    with Renderer(clone) as renderer, VideoWriter(Path(output), fps, camera.size, audio=audio) as writer:
        for n in range(F):
            img = renderer.render(camera, seq.P[n], rot[n], trans[n])
            writer.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            if on_frame is not None:
                on_frame(n + 1, F)
    return F


def overlay_video(clone, calibration, videos, track: Track, output, alpha: float = 0.35,
                  wireframe: bool = True, on_frame=None, landmarks=None, audio: bool = True) -> int:
    """Draw `track` (a Track with a pose: `load_track`) over its videos, the views side by side, into `output` (.mp4).

    `landmarks`: optional (F, 478, ≥2) detector landmarks drawn on view 0 (small yellow dots).
    `audio`: carry the sound of the first video that has one, in sync with the frames (False: silent).

    Returns the number of frames written. FapcloneError when the track does not fit the clone or the
    videos (before anything is written).
    """
    if track.n_params != clone.n_params or (track.clone and track.clone != clone.name):
        raise FapcloneError(f"the track was made with clone {track.clone or '?'!r} "
                            f"({track.n_params} parameters), not {clone.name!r}")
    if not track.has_pose:
        raise FapcloneError(f"{track.source or 'the track'}: no head pose to draw")
    F = track.n_frames
    sound = None
    with open_views(videos, calibration) as mv:
        for v in (videos if audio else []):
            sound = source_audio(v, fps=mv.fps, warn=True)
            if sound is not None:
                break
        if mv.frame_count and mv.frame_count != F:
            raise FapcloneError(f"track has {F} frames, the videos {mv.frame_count}")
        writer = None
        n = -1
        try:
            for n, views in enumerate(mv):
                if n >= F:
                    break
                panels = []
                pose = (track.P[n], track.rotation[n], track.translation[n])
                for v, (cam, bgr) in enumerate(zip(mv.cameras, views)):
                    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                    if wireframe:   # a translucent mesh, so the video shows through
                        wire = draw_wireframe(rgb.copy(), clone, cam, *pose)
                        rgb = cv2.addWeighted(rgb, 1 - alpha, wire, alpha, 0)
                    rgb = draw_model(rgb, clone, cam, *pose, wireframe=False)
                    if v == 0 and landmarks is not None and n < len(landmarks):
                        rgb = draw_points(rgb, np.asarray(landmarks[n])[:, :2], color=(0, 255, 255), radius=0.6)
                    panels.append(rgb)
                frame = side_by_side(panels, labels=[f"{c.name} {n}" for c in mv.cameras])
                if writer is None:
                    writer = VideoWriter(output, mv.fps, (frame.shape[1], frame.shape[0]), audio=sound)
                writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
                if on_frame is not None:
                    on_frame(n + 1, F)
        except BaseException:
            if writer is not None:
                writer.abort()
            raise
        if writer is None:
            raise FapcloneError("the videos have no frames")
        writer.close()
    return min(n + 1, F)
