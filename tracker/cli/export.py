"""`fapclone export-anim`: a clone animated by a track or a FAP stream, as glTF 2.0 (.glb).

    fapclone export-anim --clone C (--track T.npz | --fap F.fap | --fba F.fba) -o talk.glb
                         [--calib calib.json | --video V [--fov-deg F]] [--fps R]

One mesh (R0 as the base, the 6 modes as morph targets named in mesh.extras.targetNames), one
animation (weights = P(t), the head pose as the node's rotation and translation), metres, +Y up;
see render/gltf.py and docs/viewer.md.
"""
from __future__ import annotations

from dataclasses import asdict

from tracker.cli.util import FPS, input_file, input_path, output_path, print_json, real


def register(commands, bench) -> None:
    p = commands.add_parser("export-anim", help="a clone animated by a track or a FAP stream, as glTF 2.0 (.glb)")
    p.add_argument("--clone", default="default", type=input_path, help="default, other or a clone .npz")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--track", type=input_path, help="track.npz (P, head pose, fps)")
    src.add_argument("--fap", type=input_path, help="a .fap stream (interpreted by the clone, eq. 2)")
    src.add_argument("--fba", type=input_path, help="a .fba bitstream (decoded, then interpreted)")
    cam = p.add_mutually_exclusive_group()
    cam.add_argument("--calib", type=input_path, help="calibration of the tracked views: camera 0 joins the scene")
    cam.add_argument("--video", type=input_path,
                     help="the tracked single video: its pinhole camera (--fov-deg) joins the scene")
    p.add_argument("--fov-deg", type=real(1, 170), default=None,
                   help="horizontal field of view of --video's camera (default: the tracker's, 30)")
    p.add_argument("--fps", type=FPS, default=None, help="frame rate in (0, 1000] (default: the file's)")
    p.add_argument("-o", "--output", required=True, type=output_path, help="output .glb")
    p.set_defaults(func=cmd_export_anim)


def cmd_export_anim(args) -> int:
    from render.errors import FapcloneError
    from render.gltf import CameraInfo

    from tracker.clones.speakers import get_clone
    from tracker.export_anim import export_animation

    if not str(args.output).lower().endswith(".glb"):
        raise FapcloneError(f"-o {args.output}: the output must be a .glb file")
    if args.fov_deg is not None and args.video is None:
        raise FapcloneError("--fov-deg needs --video")
    clone = get_clone(args.clone)
    kind = "track" if args.track else ("fap" if args.fap else "fba")
    source = input_file(args.track or args.fap or args.fba, kind)
    camera = None
    if args.calib is not None:
        from tracker.rig.calibration import load_calibration
        c0 = load_calibration(input_file(args.calib, "calibration"))[0]
        camera = CameraInfo(c0.K, c0.size)
    elif args.video is not None:
        from tracker.rig.calibration import DEFAULT_FOV_DEG
        from tracker.rig.video import video_calibration
        fov = DEFAULT_FOV_DEG if args.fov_deg is None else args.fov_deg
        c0 = video_calibration(input_file(args.video, "video"), fov).cameras[0]
        camera = CameraInfo(c0.K, c0.size)
    summary = export_animation(clone, source, args.output, kind=kind, camera=camera, fps=args.fps)
    print_json(asdict(summary))
    return 0
