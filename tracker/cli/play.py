"""`fapclone synth` (synthetic two-view recordings) and `fapclone play` (render a P/pose sequence).

    fapclone synth --speaker default|other|CLONE.npz --seconds S --seed N --out DIR
                   [--width 320 --height 240] [--fps 25] [--noise SIGMA] [--blur PX]
                   [--blackout START:COUNT] [--light-drift G] [--profile-deg 75]
    fapclone play --clone C --params P.npz|F.fap [--calib calib.json] [--view N] -o out.mp4
"""
from __future__ import annotations



from render.errors import FapcloneError

from tracker.cli.util import input_file, print_json, progress_callback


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
    from tracker.clones.speakers import get_clone
    from tracker.rig.synth import SynthOptions, synthesize

    opt = SynthOptions(seconds=args.seconds, fps=args.fps, seed=args.seed, width=args.width,
                       height=args.height, noise=args.noise, blur=args.blur,
                       light_drift=args.light_drift, blackout=parse_blackout(args.blackout),
                       profile_deg=args.profile_deg)
    clone = get_clone(args.speaker)
    with progress_callback("synth") as bar:
        summary = synthesize(clone, args.out, opt, speaker=str(args.speaker), on_frame=bar)
    print_json(summary)
    return 0


def cmd_play(args) -> int:
    from tracker.clones.speakers import get_clone
    from tracker.playback import load_sequence, play_video
    from tracker.rig.calibration import load_calibration
    from tracker.rig.synth import rig

    clone = get_clone(args.clone)
    seq = load_sequence(input_file(args.params, "params"), clone)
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
    fps = args.fps or seq["fps"] or 25.0
    with progress_callback("play") as bar:
        F = play_video(clone, seq, cam, args.output, fps, (rot0, trans0), on_frame=bar)
    print_json({"frames": F, "fps": fps, "size": list(cam.size), "output": str(args.output)})
    return 0
