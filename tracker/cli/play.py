"""`fapclone synth` (synthetic two-view recordings) and `fapclone play` (render a P/pose sequence).

    fapclone synth --speaker default|other|CLONE.npz --seconds S --seed N --out DIR
                   [--width 320 --height 240] [--fps 25] [--noise SIGMA] [--blur PX]
                   [--blackout START:COUNT] [--light-drift G] [--profile-deg 75]
    fapclone play --clone C --params P.npz|F.fap [--calib calib.json] [--view N]
                  [--audio FILE|VIDEO [--audio-offset S]] -o out.mp4
"""
from __future__ import annotations



from render.errors import FapcloneError

from tracker.cli.util import (FPS, IMAGE_EDGE, SEED, SECONDS, input_file, input_path, integer, output_folder,
                              output_path, print_json, progress_callback, real)

#: The largest frame number a --blackout may name (an hour at 240 fps).
MAX_FRAME = 3600 * 240


def register(commands, bench) -> None:
    from tracker.rig.synth import MAX_BLUR, MAX_FPS
    p = commands.add_parser("synth", help="render a synthetic two-view recording with ground truth")
    p.add_argument("--speaker", default="default", type=input_path, help="default, other or a clone .npz")
    p.add_argument("--seconds", type=SECONDS, default=2.0, help="length, at most 3600 s (default 2)")
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument("--out", required=True, type=output_folder,
                   help="output folder (its four files are published together)")
    p.add_argument("--width", type=IMAGE_EDGE, default=320, help="16..4096 (default 320)")
    p.add_argument("--height", type=IMAGE_EDGE, default=240, help="16..4096 (default 240)")
    p.add_argument("--fps", type=real(1, MAX_FPS), default=25.0, help=f"1..{MAX_FPS:g} (default 25)")
    p.add_argument("--noise", type=real(0, 1, hi_open=True), default=0.0,
                   help="Gaussian noise std, fraction of full scale, [0, 1)")
    p.add_argument("--blur", type=real(0, MAX_BLUR), default=0.0, help=f"Gaussian blur sigma, 0..{MAX_BLUR:g} pixels")
    p.add_argument("--blackout", default=None, metavar="START:COUNT", help="black frames")
    p.add_argument("--light-drift", type=real(0, 1, hi_open=True), default=0.0, metavar="G",
                   help="lighting gain drifting from 1-G to 1+G, [0, 1)")
    p.add_argument("--profile-deg", type=real(0, 120, lo_open=True), default=75.0,
                   help="profile camera azimuth, (0, 120] (default 75)")
    p.set_defaults(func=cmd_synth)

    p = commands.add_parser("play", help="render a P/pose sequence (.npz, .fap) of a clone to a video")
    p.add_argument("--clone", default="default", type=input_path, help="default, other or a clone .npz")
    p.add_argument("--params", required=True, type=input_path,
                   help="groundtruth.npz / track.npz (P, rotation, translation) or a .fap file")
    p.add_argument("--calib", default=None, type=input_path, help="calibration file (default: the synthetic rig)")
    p.add_argument("--view", type=integer(0, 255), default=0, help="view of the calibration to render")
    p.add_argument("--width", type=IMAGE_EDGE, default=320, help="image width without --calib (16..4096)")
    p.add_argument("--height", type=IMAGE_EDGE, default=240, help="image height without --calib (16..4096)")
    p.add_argument("--fps", type=FPS, default=None, help="frame rate in (0, 1000] (default: the file's, else 25)")
    p.add_argument("--audio", default=None, type=input_path, metavar="FILE|VIDEO",
                   help="carry this sound (a sound file, or the audio of a video such as the tracked clip)")
    p.add_argument("--audio-offset", type=real(-3600, 3600), default=0.0, metavar="S",
                   help="delay the sound by S seconds (negative: earlier; default 0)")
    p.add_argument("-o", "--output", required=True, type=output_path, help="output video (.mp4)")
    p.set_defaults(func=cmd_play)


def parse_blackout(spec: str | None) -> tuple[int, int] | None:
    """'START:COUNT' → (start, count); FapcloneError on anything else."""
    if spec is None:
        return None
    try:
        s, c = (int(v) for v in spec.split(":"))
    except ValueError:
        s = c = -1
    if not (0 <= s <= MAX_FRAME and 1 <= c <= MAX_FRAME):
        raise FapcloneError(f"--blackout must be START:COUNT, integers with 0 <= START and 1 <= COUNT "
                            f"(each at most {MAX_FRAME}), got {spec[:40]!r}")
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
    audio = None
    if args.audio is None and args.audio_offset != 0:
        raise FapcloneError("--audio-offset needs --audio FILE|VIDEO")
    if args.audio is not None:
        from tracker.rig.video import source_audio
        audio = source_audio(input_file(args.audio, "audio"), offset=args.audio_offset)
        if audio is None:
            raise FapcloneError(f"--audio {args.audio}: no audio stream")
    if args.calib is not None:
        cams = load_calibration(input_file(args.calib, "calibration"))
        if not 0 <= args.view < len(cams):
            raise FapcloneError(f"--view {args.view}: the calibration has {len(cams)} view(s)")
        cam = cams[args.view]
        _, rot0, trans0 = rig(clone, cam.width, cam.height)
    else:
        cams, rot0, trans0 = rig(clone, args.width, args.height)
        if not 0 <= args.view < len(cams):
            raise FapcloneError(f"--view {args.view}: the default rig has {len(cams)} views")
        cam = cams[args.view]
    fps = args.fps if args.fps is not None else seq.fps
    with progress_callback("play") as bar:
        F = play_video(clone, seq, cam, args.output, fps, (rot0, trans0), on_frame=bar, audio=audio)
    print_json({"frames": F, "fps": fps, "size": list(cam.size), "output": str(args.output),
                "audio": None if audio is None else {"source": str(audio.path), "start_s": round(audio.start, 6)}})
    return 0
