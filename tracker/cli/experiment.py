"""`fapclone experiment rate-distortion` (Fig. 7) and `fapclone experiment cross-clone` (Fig. 6).

    fapclone experiment rate-distortion [--out DIR] [--json] [--input track.npz|groundtruth.npz]
                                        [--seconds 36] [--seed 0] [--clone default]
                                        [--intra-period 25] [--quants 1-31]
    fapclone experiment cross-clone [--out DIR] [--json] [--input groundtruth.npz] [--seconds 36]
                                    [--seed 0] [--source default] [--target other] [--quant 1]

Without --input the parameters are the ground-truth trajectory of a synthetic recording of the
clone (tracker.rig.synth.plan, nothing rendered). Outputs (in --out, default the current folder):
rate_distortion.json/.png/.csv, cross_clone.json/.png.
"""
from __future__ import annotations

import sys
from pathlib import Path

from render.errors import FapcloneError
from render.files import Outputs

from tracker.cli.util import (INTRA_PERIOD, SEED, SECONDS, input_path, integer, output_folder, print_json,
                              progress_callback)


def register(commands, bench) -> None:
    p = commands.add_parser("experiment", help="the paper's experiments: rate-distortion, cross-clone")
    sub = p.add_subparsers(dest="experiment", metavar="EXPERIMENT")
    p.set_defaults(func=lambda a: (p.print_help(sys.stderr), 2)[1])

    q = sub.add_parser("rate-distortion", help="bit rate vs FAP PSNR of coded / interpreted FAPs (Fig. 7)")
    _common(q)
    q.add_argument("--clone", default="default", type=input_path, help="clone of the parameters (default, other, .npz)")
    q.add_argument("--intra-period", type=INTRA_PERIOD, default=25, help="frames between I planes (0: first only)")
    q.add_argument("--quants", default="1-31", help="fap_quant values: A-B or a comma list (default 1-31)")
    q.set_defaults(func=cmd_rate_distortion)

    q = sub.add_parser("cross-clone", help="one clone's stream played by another: lip closures (Fig. 6)")
    _common(q)
    q.add_argument("--source", default="default", type=input_path, help="clone whose stream is coded")
    q.add_argument("--target", default="other", type=input_path, help="clone that plays it")
    q.add_argument("--quant", type=integer(1, 31), default=1, help="fap_quant of the coded stream (1..31)")
    q.set_defaults(func=cmd_cross_clone)


def _common(q) -> None:
    q.add_argument("--out", default=".", type=output_folder,
                   help="output folder (default: current); its files are published together")
    q.add_argument("--json", action="store_true", help="print the result as JSON")
    q.add_argument("--input", default=None, type=input_path, help="groundtruth.npz or track .npz (P per frame)")
    q.add_argument("--seconds", type=SECONDS, default=36.0,
                   help="synthetic trajectory length without --input, at most 3600 s")
    q.add_argument("--seed", type=SEED, default=0, help="synthetic trajectory seed")


def parse_quants(spec: str) -> list[int]:
    """'1-31' or '1,4,8' → the sorted distinct fap_quant values (a repeated value is measured once);
    FapcloneError on anything else or outside 1..31."""
    shown = spec if len(spec) <= 40 else spec[:37] + "..."
    try:
        if "-" in spec:
            a, b = (int(v) for v in spec.split("-"))
            qs = list(range(a, b + 1)) if 1 <= a <= b <= 31 else [0]
        else:
            qs = [int(v) for v in spec.split(",")]
    except ValueError:
        raise FapcloneError(f"--quants must be A-B or a comma list of integers, got {shown!r}") from None
    if not qs or any(not 1 <= q <= 31 for q in qs):
        raise FapcloneError(f"--quants must lie in 1..31, got {shown!r}")
    return sorted(set(qs))


def _out_dir(path: str) -> Path:
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise FapcloneError(f"output {out} exists and is not a folder")
    return out


def _params(args, clone) -> dict:
    from tracker.experiments import load_params, synthetic_params
    if args.input is not None:
        return load_params(args.input, clone)
    return synthetic_params(clone, args.seconds, args.seed)


def summary_lines(res: dict) -> list[str]:
    k = res["kbps_at_30db"]
    f = res["above_30db_everywhere"]
    rows = [f"rate-distortion on {res['n_measured_faps']} realised FAPs, {res['seconds']:.1f} s "
            f"({res['source']})",
            f"  regularization gain (median over fap_quant): {res['regularization_gain_db_median']:.2f} dB"]
    for n in res["curves"]:
        v = "never" if k[n] is None else (f"<= {k[n]:.3f}" if f[n] else f"{k[n]:.3f}")
        rows.append(f"  kbit/s at 30 dB, {n:<12}: {v}")
    rows.append(f"  subset8 / reference rate at 30 dB: {res['ratio_subset8_to_reference_at_30db']}")
    return rows


def cmd_rate_distortion(args) -> int:
    from tracker.clones.speakers import get_clone
    quants = parse_quants(args.quants)
    clone = get_clone(args.clone)
    params = _params(args, clone)
    out = _out_dir(args.out)
    from tracker.experiments import run_rate_distortion
    with progress_callback("rate-distortion", unit="bitstream") as bar, Outputs():   # .json/.csv/.png together
        res = run_rate_distortion(clone, params, out, args.intra_period, quants, on_progress=bar)
    if args.json:
        print_json(res)
    else:
        print("\n".join(summary_lines(res)))
        print(f"  wrote {out / 'rate_distortion.json'}, .png, .csv")
    return 0


def cmd_cross_clone(args) -> int:
    from tracker.clones.speakers import get_clone
    src, dst = get_clone(args.source), get_clone(args.target)
    params = _params(args, src)
    out = _out_dir(args.out)
    from tracker.experiments import run_cross_clone
    with Outputs():                                   # .json and .png together
        res = run_cross_clone(src, dst, params, out, args.quant)
    if args.json:
        print_json(res)
    else:
        print(f"cross-clone: {res['source']} stream at fap_quant {res['quant']} ({res['kbps']} kbit/s), "
              f"{len(res['closure_frames'])} bilabial closure frames")
        for n, c in res["clones"].items():
            print(f"  {n:<8} closure gap max {c['closure_gap_max_mm']:.2f} mm (< {res['gap_threshold_mm']} mm: "
                  f"{c['closures_preserved']}), upper-lip advance {c['advance_mm']:.1f} mm, "
                  f"mouth width {c['width_mm']:.1f} mm")
        print(f"  wrote {out / 'cross_clone.json'}, {out / 'cross_clone.png'}")
    return 0
