"""`fapclone demo [--out DIR] [--quick]`: the whole system on the embedded `default` speaker.

    synthesise a two-view recording of `default` (36 s; --quick: 6 s)       recording/
      → track it (tracker.tracking.track.track_videos)                               track.npz, track.csv
      → FAP stream of the track (33 speech FAPs + head rotation 48–50)      speech.fap
      → low-delay bitstream (fap_quant --quant)                             speech.fba
      → decode → interpret (eq. 2) with `default` and with `other`          decoded.fap
      → original view | reconstructed (default) | `other` clone             side_by_side.mp4
      → fitted model drawn on both views                                    overlay.mp4
      → rate–distortion of the tracked stream (Fig. 7: the seed's five      rate_distortion.png/.csv/.json
        curves and the model-aware encoder's, MODEL_AWARE_CURVES)
      → cross-clone closures (Fig. 6)                                       cross_clone.png/.json
      → tracking accuracy, fps, bit rates, PSNRs                            summary.json (+ printed)

Playback pose: the decoded head rotation (FAPs 48–50) with the tracked translation (FAPs carry no
translation); `other` is placed by its own rig framing plus the tracked translation offset.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from render.camera import scaled_camera
from render.clone import save
from render.errors import FapcloneError
from render.files import Outputs, write_json
from render.overlay import overlay_frame, side_by_side

from tracker.batch import write_fap_files
from tracker.clones.from_video import FromVideoOptions, clone_from_video
from tracker.clones.speakers import get_clone
from tracker.experiments import CURVES, closures_of, load_params, run_cross_clone, run_rate_distortion
from tracker.fap.codec import decode
from tracker.fap.fapfile import write_fap
from tracker.fap.interpret import Interpreter
from tracker.fap.params import head_rotation, realised_faps
from tracker.fap.psnr import fap_psnr
from tracker.rig.calibration import DEFAULT_FOV_DEG, load_calibration
from tracker.rig.synth import SynthOptions, rig, synthesize
from tracker.rig.video import VideoWriter, rgb_frames, source_audio, video_calibration
from tracker.tracking.accuracy import evaluate
from tracker.tracking.agreement import agreement, face_psnr, read_transcripts
from tracker.tracking.sequence import Track, TrackRun
from tracker.tracking.status import Status
from tracker.tracking.track import TrackOptions, save_track, track_videos


class _Steps:
    """Times each step; tells `on_step(name)` when one starts."""

    def __init__(self, on_step=None):
        self.times: dict[str, float] = {}
        self.on_step = on_step

    def __call__(self, name):
        self.name = name
        if self.on_step is not None:
            self.on_step(name)
        return self

    def __enter__(self):
        self.t0 = time.perf_counter()

    def __exit__(self, *exc):
        self.times[self.name] = round(time.perf_counter() - self.t0, 2)


#: The rate–distortion curves the demo adds to the seed's five (`tracker.experiments.CURVES`,
#: Fig. 7): the model-aware encoder (`tracker.fap.model_coding`: 8 FAPs chosen by `rd_subset`,
#: skipped frames, fap_quant per 2-s segment; its uniform-fap_quant twin `best8_skip` comes with it).
MODEL_AWARE_CURVES = ("best8_rate",)

#: Largest panel height of side_by_side.mp4 (taller views are scaled down).
SIDE_BY_SIDE_MAX_HEIGHT = 720

def synth_step(clone, out: Path, seconds: float, seed: int, on_frame=None) -> dict:
    return synthesize(clone, out, SynthOptions(seconds=seconds, seed=seed), speaker="default",
                      on_frame=on_frame)


def track_step(clone, rec: Path, out: Path, on_frame=None) -> TrackRun:
    """Track the recording's two views; write track.npz/.csv; returns the TrackRun."""
    track = track_videos(clone, rec / "calib.json", [str(rec / "view0.mp4"), str(rec / "view1.mp4")],
                         on_frame=on_frame)
    save_track(out / "track.npz", track, csv=out / "track.csv")
    return track


def accuracy_step(clone, track: Track, rec: Path) -> dict:
    """Tracking accuracy against the recording's ground truth (tracker.tracking.accuracy)."""
    return evaluate(clone, track, rec / "groundtruth.npz")


def _written(out: Path) -> list[str]:
    """Names of the files written so far into the staging folder `out` (a file still held by the
    open transaction, such as a video, is there under its temporary name `.NAME.XXXX.partial.SUFFIX`)."""
    names = set()
    for p in out.iterdir():
        if p.is_file():
            n = p.name
            if n.startswith(".") and ".partial" in n:
                n = n[1:].split(".partial")[0].rsplit(".", 1)[0]
            names.add(n)
    return sorted(names)


def placed_like(src, dst, camera, translation: np.ndarray) -> np.ndarray:
    """(F, 3) translations placing clone `dst` as `src` was placed by `translation` (F, 3): dst's
    own rig framing (its face centre in front of camera 0) plus src's offset from its framing."""
    _, _, t_src = rig(src, camera.width, camera.height)
    _, _, t_dst = rig(dst, camera.width, camera.height)
    return t_dst + (np.asarray(translation) - t_src)


def _frames(path: Path):
    """The RGB frames of a video, in order (tracker.rig.video.rgb_frames)."""
    return (f for _, f in rgb_frames(path))


def videos_step(default, other, rec: Path, out: Path, track: Track, P_def, P_oth, rot_dec, fps: float,
                on_progress=None) -> None:
    """side_by_side.mp4 (view 0 | default reconstructed | other) and overlay.mp4 (model on both views)."""
    cams = load_calibration(rec / "calib.json")
    views = zip(_frames(rec / "view0.mp4"), _frames(rec / "view1.mp4"))
    write_videos(default, other, cams, views, out, track, P_def, P_oth, rot_dec, fps, on_progress=on_progress,
                 audio=source_audio(rec / "view0.mp4", fps=fps, warn=True))


def write_videos(clone, other, cams, views, out: Path, track: Track, P_self, P_oth, rot_dec, fps: float,
                 lighting=None, on_progress=None, audio=None) -> None:
    """side_by_side.mp4 (view 0 | `clone` playing the decoded stream | `other` playing it) and
    overlay.mp4 (the tracked model drawn on every view, the paper's Fig. 4).

    Args:
        cams: the V cameras; views: iterable of per-frame V-tuples of (H, W, 3) RGB images.
        P_self, P_oth: (F, p) the interpreted P of each clone; rot_dec: (F, 3) the decoded head
            rotation (FAPs 48–50), played with the tracked translation (FAPs carry none).
        lighting: `render.gl.Lighting` of `clone` (a clone built from video has its lighting in its
            textures: ambient 1, no diffuse); `other` keeps the renderer's default.
        audio: the source's sound (`tracker.rig.video.Audio`, from the first frame on) carried by
            both videos, or None (a synthetic recording has none).
    """
    from render.gl import Renderer  # OpenGL (pyrender): loaded only to render


    cam = cams[0]
    trans_o = placed_like(clone, other, cam, track.translation)
    # the side-by-side panels at most SIDE_BY_SIDE_MAX_HEIGHT high: three 1080p panels would make a
    # 5764-pixel-wide video that common players refuse (and rendering them would dominate the demo)
    scale = min(1.0, SIDE_BY_SIDE_MAX_HEIGHT / cam.height)
    if scale < 1.0:
        cam = scaled_camera(cam, scale)
    F = len(P_self)
    # one GL context at a time (pyrender's EGL platform terminates the display on delete): the
    # `other` renders come first, kept PNG-compressed in memory
    report = on_progress or (lambda stage, done, total: None)
    with Renderer(other) as ro:
        other_png = []
        for n in range(F):
            other_png.append(cv2.imencode(".png", ro.render(cam, P_oth[n], rot_dec[n], trans_o[n]))[1])
            report("render other", n + 1, F)
    labels = ["original (view 0)", f"reconstructed: {clone.name}", f"interpreted by: {other.name}"]
    view_labels = ["tracked model, view 0"] + [f"view {v}" for v in range(1, len(cams))]
    sbs = overlay = None
    try:
        with Renderer(clone, lighting=lighting) as rd:
            for n, frame in zip(range(F), views):
                a = rd.render(cam, P_self[n], rot_dec[n], track.translation[n])
                b = cv2.imdecode(other_png[n], cv2.IMREAD_UNCHANGED)
                img = side_by_side([frame[0], a, b], labels=labels, height=cam.height)
                pose = (track.P[n], track.rotation[n], track.translation[n])
                ov = side_by_side([overlay_frame(v, clone, c, *pose) for v, c in zip(frame, cams)],
                                  labels=view_labels[:len(cams)])
                if sbs is None:
                    sbs = VideoWriter(out / "side_by_side.mp4", fps, (img.shape[1], img.shape[0]), audio=audio)
                    overlay = VideoWriter(out / "overlay.mp4", fps, (ov.shape[1], ov.shape[0]), audio=audio)
                sbs.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
                overlay.write(cv2.cvtColor(ov, cv2.COLOR_RGB2BGR))
                report("videos", n + 1, F)
    except BaseException:
        for wtr in (sbs, overlay):
            if wtr is not None:
                wtr.abort()
        raise
    if sbs is None:
        raise FapcloneError("no frame could be read for the videos")
    sbs.close()
    overlay.close()


@dataclass(frozen=True)
class Coded:
    """`code_step`'s result.

    Attributes:
        stream: the FAP stream of the track (`tracker.fap.stream.FapStream`); enc: its
            `EncodeResult`; dec: the decoded stream.
        P: per interpreter name the interpreted P (F, p).
        interpreted: the first interpreter's regenerated stream; rot_dec: (F, 3) the decoded head
            rotation (FAPs 48–50); faps: the coded FAP numbers.
    """

    stream: Any
    enc: Any
    dec: Any
    P: dict
    interpreted: Any
    rot_dec: np.ndarray
    faps: list


def code_step(clone, track: Track, fps: float, out: Path, quant: int, interpreters) -> Coded:
    """speech.fap (the realised speech FAPs + head rotation 48–50), speech.fba (fap_quant `quant`,
    an I plane a second), decoded and interpreted (eq. 2) by each clone of `interpreters` (`Coded`)."""
    files = write_fap_files(clone, track.P, track.rotation, fps, out, "speech", quant)
    stream, enc, faps = files.stream, files.encoded, files.faps
    dec = decode(files.fba.read_bytes()).stream
    write_fap(dec, out / "decoded.fap")
    P, interpreted = {}, None
    for c in interpreters:
        regen, P[c.name] = Interpreter(c).interpret_stream(dec)
        interpreted = regen if interpreted is None else interpreted
    rot_dec = head_rotation(np.where(dec.masks[:, 47:50], dec.values[:, 47:50], 0))
    return Coded(stream, enc, dec, P, interpreted, rot_dec, list(faps))


def run_demo(out: Path, seconds: float, seed: int = 0, quant: int = 1, on_step=None,
             on_progress=None) -> dict:
    """Run every step into `out`; returns the summary (also written to summary.json).

    The steps read back what earlier steps wrote, so they work in a staging folder beside `out`
    (`render.files.Outputs.folder`) whose files are all published into `out` at the end: a
    failed or interrupted demo leaves `out` as it was.

    Args:
        on_step: optional callable(name) when a step starts.
        on_progress: optional callable(stage, done, total) inside the long steps.
    """
    final = Path(out)
    with Outputs() as outputs:
        return _run_demo(outputs.folder(final), final, seconds, seed, quant, on_step, on_progress)


def _run_demo(out: Path, final: Path, seconds: float, seed: int, quant: int, on_step, on_progress) -> dict:
    """run_demo's steps, writing into the staging folder `out` (`final`: the folder's name to report)."""
    step = _Steps(on_step)
    report = on_progress or (lambda stage, done, total: None)
    stage = lambda name: (lambda done, total: report(name, done, total))  # noqa: E731
    t_start = time.perf_counter()
    default, other = get_clone("default"), get_clone("other")
    rec = out / "recording"
    with step("synthesise"):
        syn = synth_step(default, rec, seconds, seed, on_frame=stage("synth"))
    with step("track"):
        run = track_step(default, rec, out, on_frame=stage("track"))
        track = run.track
    with step("accuracy"):
        acc = accuracy_step(default, track, rec)
    fps = float(syn["fps"])
    with step("FAP code / decode / interpret"):
        coded = code_step(default, track, fps, out, quant, [default, other])
        stream, enc, dec = coded.stream, coded.enc, coded.dec
        P_def, P_oth, rot_dec, faps = coded.P[default.name], coded.P[other.name], coded.rot_dec, coded.faps
        speech = realised_faps(default)
        psnr = {"decoded_db": round(fap_psnr(stream, dec, speech)[0], 3),
                "interpreted_db": round(fap_psnr(stream, coded.interpreted, speech)[0], 3),
                "decoded_head_db": round(fap_psnr(stream, dec, [48, 49, 50])[0], 3)}
    with step("videos"):
        videos_step(default, other, rec, out, track, P_def, P_oth, rot_dec, fps, on_progress=report)
    params = load_params(rec / "groundtruth.npz", default)
    # the tracked P with the ground truth's phones (closures)
    tracked = Track(P=track.P, fps=fps, phones=params.phones, source=str(final / "track.npz"))
    with step("rate-distortion"):
        rd = run_rate_distortion(default, tracked, out, on_progress=stage("rate-distortion"),
                                 curves=CURVES + MODEL_AWARE_CURVES)
    with step("cross-clone"):
        cc = run_cross_clone(default, other, tracked, out, quant) if len(closures_of(params)) else None
    summary = {
        "out": str(final), "seconds": seconds, "frames": syn["frames"], "fps": fps,
        "synth_frames_per_s": syn["frames_per_second"],
        "tracking": {"frames_per_s": round(run.stats.tracking_fps, 3),
                     "frames_ok": track.count(Status.OK), "accuracy": acc},
        "fap": {"faps": faps, "n_faps": len(faps), "quant": quant, "kbps": round(enc.kbps(fps), 4),
                "bits": enc.bits, "psnr": psnr},
        "rate_distortion": {k: rd[k] for k in ("n_measured_faps", "regularization_gain_db_median",
                                               "kbps_at_30db", "above_30db_everywhere",
                                               "ratio_subset8_to_reference_at_30db", "ratios_at_30db",
                                               "subsets", "best8_selected_on") if k in rd},
        "cross_clone": None if cc is None else {
            "closure_frames": len(cc["closure_frames"]), "lips_closed_on_all": cc["lips_closed_on_all"],
            "clones": cc["clones"]},
        "step_seconds": step.times, "total_seconds": round(time.perf_counter() - t_start, 2),
        "files": _written(out) + ["recording/"],
    }
    write_json(summary, out / "summary.json")
    return summary


# ------------------------------------------------------------------ real video
def run_real_demo(video, out: Path, quant: int = 1, fov_deg: float | None = None, landmarker=None,
                  transcripts=None, other_name: str = "other", on_step=None, on_progress=None) -> dict:
    """The whole chain on one real clip, into `out`:

        landmarks → clone from video                               speaker.npz
          → track (landmark-guided, one uncalibrated view)          track.npz, track.csv
          → FAP stream of the track, low-delay bitstream            speech.fap, speech.fba
          → decode → interpret (eq. 2) with the speaker and `other` decoded.fap
          → original | speaker's clone | other                      side_by_side.mp4
          → the tracked model on the frames (Fig. 4)                overlay.mp4
          → agreement with the detector, closures, face PSNR        real_metrics.json

    Returns the metrics (also written to real_metrics.json). Every file appears at the end, or none
    (a staging folder, as `run_demo`).
    """
    final = Path(out)
    with Outputs() as outputs:
        return _run_real_demo(video, outputs.folder(final), final, quant, fov_deg, landmarker, transcripts,
                              other_name, on_step, on_progress)


def _run_real_demo(video, out: Path, final: Path, quant, fov_deg, landmarker, transcripts, other_name,
                   on_step, on_progress) -> dict:
    """run_real_demo's steps, writing into the staging folder `out` (`final`: the name to report)."""
    from render.gl import Lighting  # OpenGL (pyrender): loaded only to render


    video = Path(video)
    fov = DEFAULT_FOV_DEG if fov_deg is None else fov_deg
    step = _Steps(on_step)
    report = on_progress or (lambda stage, done, total: None)
    stage = lambda name: (lambda done, total: report(name, done, total))  # noqa: E731
    t_start = time.perf_counter()
    other = get_clone(other_name)
    with step("clone from video"):
        clone, build = clone_from_video([video], options=FromVideoOptions(fov_deg=fov), landmarker=landmarker,
                                        on_progress=report)
        save(clone, out / "speaker.npz")
    cal = video_calibration(video, fov)
    with step("track"):
        run = track_videos(clone, cal, [str(video)], TrackOptions(landmarker=landmarker),
                           on_frame=stage("track"))
        track = run.track
        track.save(out / "track.npz", csv=out / "track.csv")
    fps = track.fps
    with step("FAP code / decode / interpret"):
        coded = code_step(clone, track, fps, out, quant, [clone, other])
        speech = realised_faps(clone)
        psnr = {"decoded_db": round(fap_psnr(coded.stream, coded.dec, speech)[0], 3),
                "interpreted_db": round(fap_psnr(coded.stream, coded.interpreted, speech)[0], 3)}
    unlit = Lighting(ambient=1.0, diffuse=0.0)
    with step("videos"):
        sound = source_audio(video, fps=fps, warn=True)
        write_videos(clone, other, cal.cameras, ((f,) for f in _frames(video)), out, track,
                     coded.P[clone.name], coded.P[other.name], coded.rot_dec, fps, lighting=unlit,
                     on_progress=report, audio=sound)
    with step("metrics"):
        if transcripts is None and (video.parent / "transcripts.csv").is_file():
            transcripts = video.parent / "transcripts.csv"
        texts = read_transcripts(transcripts) if transcripts else {}
        text = texts.get(video.name) or texts.get(video.stem)
        face = face_psnr(clone, cal.cameras[0], track, _frames(video))
        metrics = agreement(clone, cal.cameras[0], track, track.landmarks, text, face)
    metrics.update({
        "video": str(video), "out": str(final), "frames": track.n_frames, "fps": fps,
        "clone": {k: build[k] for k in ("variance_explained", "total", "noise_floor_mm", "key_frames",
                                        "seconds", "fapu_mm")},
        "tracking_fps": round(run.stats.tracking_fps, 3), "warnings": [*build.get("warnings", []), *run.warnings],
        "videos_sound": None if sound is None else str(video),
        "fap": {"faps": coded.faps, "n_faps": len(coded.faps), "quant": quant,
                "kbps": round(coded.enc.kbps(fps), 4), "bits": coded.enc.bits, "psnr": psnr},
        "step_seconds": step.times, "total_seconds": round(time.perf_counter() - t_start, 2),
    })
    metrics["files"] = _written(out) + ["real_metrics.json"]
    write_json(metrics, out / "real_metrics.json")
    return metrics
