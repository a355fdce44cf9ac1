"""`fapclone demo [--out DIR] [--quick]`: the whole system on the embedded `default` speaker
(`tracker.demo.run_demo`; its steps are listed there)."""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from render.errors import FapcloneError

from tracker.cli.util import FOV_DEG, SEED, StageBars, input_path, integer, output_folder, print_json, real


def register(commands, bench) -> None:
    p = commands.add_parser("demo", help="synthesise, track, code, decode, interpret, play back (the whole paper)")
    p.add_argument("--out", default="demo", type=output_folder,
                   help="output folder (default: ./demo); every file is published at the end, or none")
    p.add_argument("--quick", action="store_true", help="6 s instead of 36 s (≤ 3 min)")
    p.add_argument("--seconds", type=real(0, 600, lo_open=True), default=None,
                   help="recording length, at most 600 s (overrides --quick)")
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument("--quant", type=integer(1, 31), default=1, help="fap_quant of speech.fba (1..31, default 1)")
    p.add_argument("--json", action="store_true", help="print summary.json instead of the text summary")
    p.add_argument("--real", default=None, metavar="VIDEO", type=input_path,
                   help="run the real-video recipe on this clip instead (clone from video, track, FAPs, "
                        "interpretation, videos, real_metrics.json)")
    p.add_argument("--fov-deg", type=FOV_DEG, default=None, help="with --real: the clip's horizontal field of "
                                                               "view (default 30)")
    p.add_argument("--transcripts", default=None, type=input_path, help="with --real: transcripts CSV (default: "
                                                       "transcripts.csv beside the clip)")
    from tracker.cli.landmarks import add_landmarker_arg
    add_landmarker_arg(p)
    p.set_defaults(func=cmd_demo)


def num(v) -> str:
    """A figure for people: integers (and None, booleans) as they are, other numbers to 3
    significant digits (no decimals from 100 on): 0.09562894769848852 → 0.0956, 49.71 → 49.7."""
    if v is None or isinstance(v, (bool, int)):
        return str(v)
    v = float(v)
    if not math.isfinite(v):
        return str(v)
    return f"{v:.0f}" if abs(v) >= 100 else f"{v:.3g}"


def summary_text(s: dict) -> str:
    from tracker.cli.experiment import summary_lines
    rd = s["rate_distortion"]
    acc = s["tracking"]["accuracy"]
    fap = s["fap"]
    lines = [f"fapclone demo: {num(s['seconds'])} s, {s['frames']} frames at {num(s['fps'])} fps → {s['out']}",
             f"  synthesis {num(s['synth_frames_per_s'])} frames/s; tracking "
             f"{num(s['tracking']['frames_per_s'])} frames/s",
             "  tracking accuracy: " + ", ".join(f"{k} {num(v)}" for k, v in acc.items()
                                                 if isinstance(v, (int, float)))[:300],
             f"  speech.fba: {fap['n_faps']} FAPs, fap_quant {fap['quant']}, {num(fap['kbps'])} kbit/s;"
             f" PSNR decoded {num(fap['psnr']['decoded_db'])} dB, interpreted {num(fap['psnr']['interpreted_db'])} dB"]
    lines += summary_lines({**rd, "curves": rd["kbps_at_30db"], "seconds": s["seconds"],
                            "source": "tracked stream"})[1:]
    best8 = rd.get("subsets", {}).get("best8_rate")
    if best8:
        lines.append(f"  model-aware encoder (best8_rate, best8_skip): FAPs {' '.join(map(str, best8))}, chosen on "
                     f"{rd.get('best8_selected_on', '?')}")
    if s["cross_clone"]:
        cc = s["cross_clone"]
        lines.append(f"  cross-clone: {cc['closure_frames']} closure frames, lips closed on both: "
                     f"{cc['lips_closed_on_all']} (max gap " +
                     ", ".join(f"{n} {c['closure_gap_max_mm']:.2f} mm" for n, c in cc["clones"].items()) + ")")
    lines.append(f"  total {s['total_seconds']:.0f} s; files: {', '.join(s['files'])}")
    return "\n".join(lines)


def real_summary_text(m: dict) -> str:
    c = m["clone"]
    lines = [f"fapclone demo --real: {m['video']}, {m['frames']} frames at {m['fps']:g} fps → {m['out']}",
             f"  clone: {100 * c['total']:.2f} % of the variance in 6 parameters (landmark noise floor "
             f"{c['noise_floor_mm']['jitter']:.2f} mm), built in {c['seconds']['total']:.1f} s",
             f"  tracking {num(m['tracking_fps'])} frames/s, {m['frames_ok']} frames ok; lip aperture r "
             f"{num(m['lip_aperture_r'])}, lip landmark error {num(m['landmark_nme'].get('lips'))} of the "
             f"inter-ocular distance",
             f"  closures {m['closures_found']} / {m.get('closures_expected', '?')} bilabials; face PSNR "
             f"{num(m.get('face_psnr_db'))} dB",
             f"  speech.fba: {m['fap']['n_faps']} FAPs, fap_quant {m['fap']['quant']}, {num(m['fap']['kbps'])} kbit/s; "
             f"PSNR decoded {num(m['fap']['psnr']['decoded_db'])} dB, interpreted "
             f"{num(m['fap']['psnr']['interpreted_db'])} dB"]
    lines += [f"  warning: {w}" for w in m["warnings"]]
    lines.append(f"  total {m['total_seconds']:.0f} s; files: {', '.join(m['files'])}")
    return "\n".join(lines)


def cmd_demo(args) -> int:
    if args.real is not None:
        return _cmd_real(args)
    seconds = args.seconds if args.seconds is not None else (6.0 if args.quick else 36.0)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise FapcloneError(f"output {out} exists and is not a folder")
    from tracker.demo import run_demo
    with StageBars() as bars:
        s = run_demo(out, seconds, args.seed, args.quant, on_progress=bars,
                     on_step=lambda name: print(f"fapclone demo: {name} …", file=sys.stderr, flush=True))
    print_json(s) if args.json else print(summary_text(s))
    return 0


def _cmd_real(args) -> int:
    from tracker.cli.util import input_file
    from tracker.demo import run_real_demo
    given = [f for f, v in (("--quick", args.quick), ("--seconds", args.seconds)) if v is not None and v is not False]
    if given:       # the synthetic demo's options: --real runs the whole clip
        raise FapcloneError(f"{' and '.join(given)} cannot be used with --real (the real demo runs the whole clip)")
    if args.transcripts is not None:        # checked before the work, not after it
        input_file(args.transcripts, "transcripts")
    if not 1 <= args.quant <= 31:
        raise FapcloneError(f"--quant must be in 1..31, got {args.quant}")
    if not Path(args.real).is_file():
        raise FapcloneError(f"video not found: {args.real}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise FapcloneError(f"output {out} exists and is not a folder")
    with StageBars() as bars:            # run_real_demo stages its folder (created, or removed on failure)
        m = run_real_demo(args.real, out, args.quant, args.fov_deg, args.landmarker, args.transcripts,
                          on_progress=bars,
                          on_step=lambda name: print(f"fapclone demo: {name} …", file=sys.stderr, flush=True))
    for w in m.get("warnings", []):      # also on stderr (several faces, lost frames), not only in the summary
        print(f"fapclone: warning: {w}", file=sys.stderr)
    print_json(m) if args.json else print(real_summary_text(m))
    return 0
