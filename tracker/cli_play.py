"""`fapclone synth` (synthetic two-view recordings) and `fapclone play` (render a P/pose sequence).

    fapclone synth --speaker default|other|CLONE.npz --seconds S --seed N --out DIR
                   [--width 320 --height 240] [--fps 25] [--noise SIGMA] [--blur PX]
                   [--blackout START:COUNT] [--light-drift G] [--profile-deg 75]
    fapclone play --clone C --params P.npz|F.fap [--calib calib.json] [--view N] -o out.mp4
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from render.files import read_npz
from render.errors import FapcloneError

from .cliutil import input_file, print_json, progress


def register(commands, bench) -> None:
    p = commands.add_parser("synth", help="render a synthetic two-view recording with ground truth")
    p.add_argument("--speaker", default="default", help="default, other or a clone .npz")
    p.add_argument("--seconds", type=float, default=2.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--fps", type=float, default=25.0)
    p.add_argument("--noise", type=float, default=0.0, help="Gaussian noise std, fraction of full scale")
    p.add_argument("--blur", type=float, default=0.0, help="Gaussian blur sigma, pixels")
    p.add_argument("--blackout", default=None, metavar="START:COUNT", help="black frames")
    p.add_argument("--light-drift", type=float, default=0.0, metavar="G",
                   help="lighting gain drifting from 1-G to 1+G")
    p.add_argument("--profile-deg", type=float, default=75.0, help="profile camera azimuth (60-90)")
    p.set_defaults(func=cmd_synth)

    p = commands.add_parser("play", help="render a P/pose sequence (.npz, .fap) of a clone to a video")
    p.add_argument("--clone", default="default", help="default, other or a clone .npz")
    p.add_argument("--params", required=True, help="groundtruth.npz / track.npz (P, rotation, translation)"
                                                    " or a .fap file")
    p.add_argument("--calib", default=None, help="calibration file (default: the synthetic rig)")
    p.add_argument("--view", type=int, default=0, help="view of the calibration to render")
    p.add_argument("--width", type=int, default=320, help="image width without --calib")
    p.add_argument("--height", type=int, default=240, help="image height without --calib")
    p.add_argument("--fps", type=float, default=None, help="frame rate (default: the file's, else 25)")
    p.add_argument("-o", "--output", required=True, help="output video (.mp4)")
    p.set_defaults(func=cmd_play)


def parse_blackout(spec: str | None) -> tuple[int, int] | None:
    """'START:COUNT' → (start, count); FapcloneError on anything else."""
    if spec is None:
        return None
    try:
        s, c = (int(v) for v in spec.split(":"))
    except ValueError:
        raise FapcloneError(f"--blackout must be START:COUNT (two integers), got {spec!r}") from None
    return s, c


def cmd_synth(args) -> int:
    from .speakers import get_clone
    from .synth import SynthOptions, synthesize

    opt = SynthOptions(seconds=args.seconds, fps=args.fps, seed=args.seed, width=args.width,
                       height=args.height, noise=args.noise, blur=args.blur,
                       light_drift=args.light_drift, blackout=parse_blackout(args.blackout),
                       profile_deg=args.profile_deg)
    clone = get_clone(args.speaker)
    with progress(opt.n_frames, "synth") as bar:
        summary = synthesize(clone, args.out, opt, speaker=str(args.speaker),
                             progress=lambda n: bar.update(1))
    print_json(summary)
    return 0


def load_fap_sequence(path, clone) -> dict:
    """A .fap file interpreted by the clone (eq. 2, `tracker.fap.interpret.Interpreter`): P (F, p),
    head rotation from FAPs 48-50 when transmitted (else None), the file's fps."""
    from .fap.convert import head_rotation
    from .fap.fapfile import read_fap
    from .fap.interpret import Interpreter

    stream = read_fap(path)
    P = Interpreter(clone).params(stream.values, stream.masks)
    head = stream.masks[:, 47:50]
    rotation = head_rotation(np.where(head, stream.values[:, 47:50], 0)) if head.any() else None
    return {"P": P, "rotation": rotation, "translation": None, "fps": float(stream.fps)}


def load_sequence(path: str, clone) -> dict:
    """P (F, p), rotation (F, 3) | None, translation (F, 3) | None, fps | None from an .npz file
    (keys P, rotation, translation, fps) or a .fap file (`load_fap_sequence`)."""
    p = input_file(path, "params")
    if p.suffix.lower() == ".fap":
        return load_fap_sequence(p, clone)
    data = read_npz(p, "params", keys=("P", "rotation", "translation", "fps"))
    if "P" not in data:
        raise FapcloneError(f"{path}: no 'P' array")
    P = np.asarray(data["P"], dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != clone.n_params or len(P) == 0:
        raise FapcloneError(f"{path}: P must be (F, {clone.n_params}) for clone {clone.name!r}, "
                            f"got {P.shape}")
    if not np.all(np.isfinite(P)):
        raise FapcloneError(f"{path}: P contains NaN or infinite values")
    out = {"P": P, "rotation": None, "translation": None, "fps": None}
    for k in ("rotation", "translation"):
        if k in data:
            a = np.asarray(data[k], dtype=np.float64)
            if a.shape != (len(P), 3) or not np.all(np.isfinite(a)):
                raise FapcloneError(f"{path}: {k} must be ({len(P)}, 3) finite values, got {a.shape}")
            out[k] = a
    if "fps" in data:
        fps = float(np.asarray(data["fps"]).reshape(-1)[0])
        if np.isfinite(fps) and fps > 0:
            out["fps"] = fps
    return out


def cmd_play(args) -> int:
    from render.gl import Renderer

    from .calibration import load_calibration
    from .speakers import get_clone
    from .synth import rig
    from .video import VideoWriter

    clone = get_clone(args.clone)
    seq = load_sequence(args.params, clone)
    if args.calib is not None:
        cams = load_calibration(input_file(args.calib, "calibration"))
        if not 0 <= args.view < len(cams):
            raise FapcloneError(f"--view {args.view}: the calibration has {len(cams)} view(s)")
        cam = cams[args.view]
        _, rot0, trans0 = rig(clone, cam.width, cam.height)
    else:
        if args.width < 16 or args.height < 16:
            raise FapcloneError(f"image size must be at least 16x16, got {args.width}x{args.height}")
        cams, rot0, trans0 = rig(clone, args.width, args.height)
        if not 0 <= args.view < len(cams):
            raise FapcloneError(f"--view {args.view}: the default rig has {len(cams)} views")
        cam = cams[args.view]
    F = len(seq["P"])
    rot = seq["rotation"] if seq["rotation"] is not None else np.repeat(rot0[None], F, 0)
    trans = seq["translation"] if seq["translation"] is not None else np.repeat(trans0[None], F, 0)
    fps = args.fps or seq["fps"] or 25.0
    import cv2

    with Renderer(clone) as renderer, VideoWriter(Path(args.output), fps, cam.size) as writer, \
            progress(F, "play") as bar:
        for n in range(F):
            img = renderer.render(cam, seq["P"][n], rot[n], trans[n])
            writer.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            bar.update(1)
    print_json({"frames": F, "fps": fps, "size": list(cam.size), "output": str(args.output)})
    return 0
