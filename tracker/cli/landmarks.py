"""`fapclone landmarks VIDEO -o lm.npz [--json]`: MediaPipe face landmarks of every frame
(tracker.landmarks.detect)."""
from __future__ import annotations

import sys

from tracker.cli.util import input_path, output_path, print_json, progress_callback


def add_landmarker_arg(p) -> None:
    p.add_argument("--landmarker", default=None, metavar="PATH", type=input_path,
                   help="face_landmarker.task (default: $FAPCLONE_LANDMARKER, then "
                        "~/.cache/fapclone/face_landmarker.task, downloaded once)")


def register(commands, bench) -> None:
    p = commands.add_parser("landmarks", help="MediaPipe face landmarks, blendshapes and head transform per frame")
    p.add_argument("video", type=input_path, help="video file (or image glob)")
    p.add_argument("-o", "--output", required=True, type=output_path, help="landmark track .npz")
    add_landmarker_arg(p)
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_landmarks)


def cmd_landmarks(args) -> int:
    import time

    from tracker.landmarks.detect import detect_landmarks, save_landmarks

    t0 = time.perf_counter()
    with progress_callback("landmarks", disable=args.quiet) as bar:
        track = detect_landmarks(args.video, model=args.landmarker, on_frame=bar)
    seconds = time.perf_counter() - t0
    save_landmarks(args.output, track)
    s = track.summary()
    s.update(output=args.output, frames_per_s=round(track.n_frames / max(seconds, 1e-9), 1))
    if track.multi_face_frames:
        print(f"fapclone: warning: {args.video}: several faces in {track.multi_face_frames} frame(s); "
              f"the largest was kept", file=sys.stderr)
    if s["missing"]:
        print(f"fapclone: warning: {args.video}: no face in {s['missing']} of {s['frames']} frames",
              file=sys.stderr)
    if args.json:
        print_json(s)
    else:
        print(f"{s['frames']} frames, {s['detected']} with a face, {s['frames_per_s']} frames/s; wrote {args.output}")
    return 0
