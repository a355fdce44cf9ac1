"""`fapclone calibrate …`: calibrate a rig from board images, print a board, convert calibration files.

    fapclone calibrate --board chessboard:9x6:25 --view 'left*.jpg' --view 'right*.jpg' -o calib.json
    fapclone calibrate --board charuco:7x5:30:22:4X4_50 --view 'rig/*.png' \\
        --roi 0,0,640,480 --roi 640,0,640,480,flip --names front,profile -o calib.json   # mirror rig
    fapclone calibrate --board chessboard:9x6:25 --image-list stereo_calib.xml -o calib.yml
    fapclone calibrate board --board charuco:7x5:30:22:4X4_50 -o board.pdf
    fapclone calibrate convert calib.json calib.yml
    fapclone bench calibrate
"""
from __future__ import annotations

import sys
from pathlib import Path


from tracker.rig.board_calibration import ViewSpec, calibrate_rig, parse_board, parse_roi, read_image_list, source_files, \
    write_board_image
from tracker.rig.calibration import CalibrationError, read_calibration, save_calibration
from tracker.cli.util import COUNT, input_path, integer, output_path, print_json, real

#: Printing a board: resolution bounds and the largest image edge (an A0 sheet at 600 dpi).
DPI_RANGE = (10.0, 2400.0)
MAX_BOARD_PIXELS = 20_000

DEFAULT_BENCH_DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "calib" / "opencv_stereo"


def register(commands, bench) -> None:
    p = commands.add_parser("calibrate", help="calibrate cameras / a mirror rig from board images",
                            description="Calibrate a rig from chessboard or ChArUco images: per-view "
                                        "calibrateCamera, then stereoCalibrate of every view against view 0 "
                                        "(the world). Subcommands: board (print a board), convert.")
    p.add_argument("--board", help="chessboard:COLSxROWS:SQUARE_MM (inner corners) or "
                                   "charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT[:legacy] (squares)")
    p.add_argument("--view", action="append", default=[], metavar="GLOB", type=input_path,
                   help="images of one camera (glob or folder); repeat per camera; the images of one "
                        "frame share the number in their file names")
    p.add_argument("--image-list", metavar="XML", type=input_path,
                   help="OpenCV image list (stereo_calib.xml: alternating views)")
    p.add_argument("--n-views", type=integer(1, 16), default=2, help="views in --image-list, 1..16 (default 2)")
    p.add_argument("--roi", action="append", default=[], metavar="X,Y,W,H[,flip]",
                   help="region of each view in its camera's frame; with one --view and several --roi, "
                        "all views are cut out of that camera (mirror rig); add ',flip' for a mirror view")
    p.add_argument("--names", help="comma-separated view names (default view0,view1,…)")
    p.add_argument("--dist-coeffs", type=int, default=5, choices=(0, 2, 4, 5, 8),
                   help="free distortion coefficients per view (default 5: k1 k2 p1 p2 k3; 8: rational)")
    p.add_argument("--reject", type=real(1, 1e6), default=3.0,
                   help="drop images whose RMS exceeds this × the median and 1 px, >= 1 (default 3)")
    p.add_argument("--no-reject", action="store_true", help="keep every image (no outlier rejection)")
    p.add_argument("--min-pairs", type=COUNT, default=3, help="fewest usable images per view and pair (default 3)")
    p.add_argument("--subpix", type=integer(1, 64), default=None, metavar="PX",
                   help="chessboard cornerSubPix half-window, 1..64 px (default adaptive: 0.4 × corner spacing)")
    p.add_argument("-o", "--output", type=output_path,
                   help="calibration file to write (.json, or OpenCV .yml/.yaml/.xml)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=run_calibrate)
    sub = p.add_subparsers(dest="calibrate_command", metavar="SUBCOMMAND")

    b = sub.add_parser("board", help="write a board at paper scale (.png with dpi, or .pdf)")
    b.add_argument("--board", required=True, help="board spec, as for calibrate")
    b.add_argument("-o", "--output", required=True, type=output_path, help="board.png or board.pdf")
    b.add_argument("--dpi", type=real(*DPI_RANGE), default=300.0,
                   help=f"print resolution, {DPI_RANGE[0]:g}..{DPI_RANGE[1]:g} (default 300)")
    b.add_argument("--margin-mm", type=real(0, 1000), default=10.0, help="white margin, 0..1000 mm (default 10)")
    b.set_defaults(func=run_board)

    c = sub.add_parser("convert", help="convert a calibration file (JSON ↔ OpenCV YAML/XML)")
    c.add_argument("input", type=input_path, help="calibration file (.json, .yml, .yaml, .xml)")
    c.add_argument("output", type=output_path, help="output file; format by suffix")
    c.add_argument("--json", action="store_true", help="print the views as JSON")
    c.set_defaults(func=run_convert)

    bp = bench.add_parser("calibrate", help="time board detection and stereo calibration (JSON)")
    bp.add_argument("--data", default=str(DEFAULT_BENCH_DATA), type=input_path,
                    help="folder with leftNN.jpg / rightNN.jpg")
    bp.add_argument("--repeat", type=integer(1, 100), default=3)
    bp.set_defaults(func=run_bench)


def _warn(msg: str) -> None:
    print(f"fapclone: warning: {msg}", file=sys.stderr)


def _rig_inputs(args):
    """(sources, views) from --view/--image-list/--roi."""
    rois = [parse_roi(r) for r in args.roi]
    if args.image_list and args.view:
        raise CalibrationError("give either --view or --image-list, not both")
    if args.image_list:
        sources = read_image_list(args.image_list, args.n_views)
    elif args.view:
        sources = [source_files(v) for v in args.view]
    else:
        raise CalibrationError("calibrate needs --view GLOB (one per camera) or --image-list FILE")
    if not rois:
        views = [ViewSpec(i) for i in range(len(sources))]
    elif len(rois) == len(sources):
        views = [ViewSpec(i, roi, flip) for i, (roi, flip) in enumerate(rois)]
    elif len(sources) == 1:
        views = [ViewSpec(0, roi, flip) for roi, flip in rois]
    else:
        raise CalibrationError(f"{len(rois)} --roi for {len(sources)} cameras: give one per camera, "
                               f"or several for a single camera (mirror rig)")
    return sources, views


def run_calibrate(args) -> int:
    if not args.board:
        raise CalibrationError("calibrate needs --board (chessboard:COLSxROWS:SQUARE_MM or charuco:…)")
    if not args.output:
        raise CalibrationError("calibrate needs -o calib.json")
    board = parse_board(args.board)
    sources, views = _rig_inputs(args)
    names = [n.strip() for n in args.names.split(",")] if args.names else None
    result = calibrate_rig(board, sources, views, names=names, dist_coeffs=args.dist_coeffs,
                           reject=None if args.no_reject else args.reject, min_pairs=args.min_pairs,
                           subpix_window=args.subpix, warn=_warn)
    summary = result.summary()
    save_calibration(args.output, result.cameras, info=summary, sources=result.sources)
    summary["output"] = str(args.output)
    if args.json:
        print_json(summary)
        return 0
    for v, r in zip(summary["views"], summary["rms"]):
        print(f"{v['name']}: {v['size'][0]}x{v['size'][1]}  fx {v['fx']:.2f}  fy {v['fy']:.2f}  "
              f"cx {v['cx']:.2f}  cy {v['cy']:.2f}  rms {r:.3f} px")
    for i, (rs, base) in enumerate(zip(result.stereo_rms, result.baselines_mm), 1):
        print(f"{summary['views'][0]['name']}-{summary['views'][i]['name']}: stereo rms {rs:.3f} px  "
              f"baseline {base:.2f} mm ({base / board.square_mm:.3f} squares)")
    print(f"images used {len(summary['images_used'])}, rejected {len(summary['images_rejected'])}; "
          f"wrote {args.output}")
    return 0


def run_board(args) -> int:
    board = parse_board(args.board)
    edge = (max(board.size_mm) + 2 * args.margin_mm) * args.dpi / 25.4
    if edge > MAX_BOARD_PIXELS:
        raise CalibrationError(f"the board would be {edge:.0f} pixels wide at {args.dpi:g} dpi "
                               f"(at most {MAX_BOARD_PIXELS}): lower --dpi")
    path = write_board_image(board, args.output, dpi=args.dpi, margin_mm=args.margin_mm)
    w, h = board.size_mm
    print(f"wrote {path}: {board.spec}, {w:g} x {h:g} mm board + {args.margin_mm:g} mm margins "
          f"(print at 100 % scale)")
    return 0


def run_convert(args) -> int:
    cal = read_calibration(args.input)
    save_calibration(args.output, cal.cameras, info=cal.info, sources=cal.sources)
    if args.json:
        print_json({"output": args.output, "views": [
            {"name": c.name, "size": list(c.size), "K": c.K, "dist": c.dist, "R": c.R, "t": c.t,
             "roi": c.roi, "flip": c.flip, "source": s} for c, s in zip(cal.cameras, cal.sources)]})
    else:
        print(f"wrote {args.output} ({len(cal.cameras)} views)")
    return 0


def run_bench(args) -> int:
    from tracker.benchmarks import bench_calibrate
    print_json(bench_calibrate(args.data, args.repeat))
    return 0
