"""`fapclone fap {info,encode,decode,interpret,psnr,from-params}` and `fapclone bench fap`."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from render.files import SEQUENCE_BOUNDS, Outputs, atomic_write, positive_number, read_npz, real_array
from render.errors import FapcloneError

from tracker import limits
from tracker.cli.util import (COUNT, FAP_QUANT, FPS, INTRA_PERIOD, dependent_options, input_file, input_path,
                              integer, integer_type, output_path, print_json, real)

#: The largest frame rate of a FAP stream taken from a file.
MAX_STREAM_FPS = 1000.0


def register(commands, bench) -> None:
    p = commands.add_parser("fap", help="MPEG-4 FAP streams: info, code, decode, interpret, PSNR")
    sub = p.add_subparsers(dest="fap_command", metavar="ACTION")
    p.set_defaults(func=lambda a: (p.print_help(sys.stderr), 2)[1])

    q = sub.add_parser("info", help="version, name, fps, frames, active FAPs, mask changes (.fap or .fba)")
    q.add_argument("file", type=input_path)
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=cmd_info)

    q = sub.add_parser("encode", help="code a .fap file as a low-delay .fba bitstream")
    q.add_argument("input", type=input_path)
    q.add_argument("-o", "--output", required=True, type=output_path)
    q.add_argument("--quant", type=FAP_QUANT, default=1, help="fap_quant 0..31 (0: lossless; default 1)")
    q.add_argument("--intra-period", type=INTRA_PERIOD, default=25,
                   help="frames between I planes (0: only when needed; at most 100000)")
    q.add_argument("--json", action="store_true")
    g = q.add_argument_group("model-aware encoding (the decoder's clone known to the encoder)")
    g.add_argument("--model", metavar="CLONE", type=input_path, help="clone (name or .npz) the decoder interprets with: code "
                   "the FAPs that minimise the error of the interpreted stream (eq. 2)")
    g.add_argument("--faps", type=integer(1, 68), nargs="*", default=None,
                   help="FAPs to code with --model (default: the paper's 3 14 16 17 51 52 53 54)")
    g.add_argument("--kbps", type=real(0, 1000, lo_open=True), default=None,
                   help="rate target (kbit/s) with --model: per-segment fap_quant chosen to meet it")
    g.add_argument("--max-skip", type=integer_type(limits.MAX_SKIP), default=None,
                   help="with --model: frames that may be skipped in a row, 0..14 (default 0: every frame, "
                        "low delay)")
    g.add_argument("--fill", choices=("linear", "hold"), default=None,
                   help="with --model: how the decoder fills skipped frames (default linear: look-ahead)")
    q.set_defaults(func=cmd_encode)

    q = sub.add_parser("decode", help="decode a .fba bitstream to a .fap file")
    q.add_argument("input", type=input_path)
    q.add_argument("-o", "--output", required=True, type=output_path)
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=cmd_decode)

    q = sub.add_parser("interpret", help="interpret FAPs with a clone (eq. 2) and regenerate every FAP")
    q.add_argument("input", type=input_path)
    q.add_argument("--clone", required=True, type=input_path, help="speaker name or clone .npz")
    q.add_argument("-o", "--output", required=True, type=output_path)
    q.add_argument("--params", type=output_path, help="also write the recovered P (N, p) to this .npz "
                                                      "(published together with the .fap)")
    q.add_argument("--json", action="store_true")
    q.add_argument("--temporal", choices=("none", "kalman", "smoother", "rts"), default="none",
                   help="temporal regularisation of P: kalman (causal), smoother (fixed lag, --lag "
                        "frames of look-ahead), rts (whole stream); output at every frame")
    q.add_argument("--lag", type=integer(0, 250), default=None,
                   help="look-ahead of --temporal smoother (frames, default 3)")
    q.add_argument("--fill", choices=("hold", "linear"), default=None,
                   help="fill frames the stream skips (hold: causal; linear: look-ahead); output at every frame")
    q.set_defaults(func=cmd_interpret)

    q = sub.add_parser("psnr", help="FAP PSNR of TEST against REF")
    q.add_argument("ref", type=input_path)
    q.add_argument("test", type=input_path)
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=cmd_psnr)

    q = sub.add_parser("from-params", help="FAP stream of per-frame P (and head pose) of a clone")
    q.add_argument("input", type=input_path,
                   help="track.npz (`fapclone track`), or an .npz with P (N, p) and optional "
                        "pose (N, 6) or (N, 3) axis-angle, fps")
    q.add_argument("--clone", required=True, type=input_path)
    q.add_argument("-o", "--output", required=True, type=output_path)
    q.add_argument("--fps", type=FPS, default=None, help="frame rate in (0, 1000] (default: the file's, else 25)")
    q.add_argument("--faps", type=integer(1, 68), nargs="+", help="only these FAP numbers")
    q.set_defaults(func=cmd_from_params)

    b = bench.add_parser("fap", help="codec and interpretation throughput (36 FAPs, 25 fps)")
    b.add_argument("--frames", type=COUNT, default=2000)
    b.add_argument("--quant", type=FAP_QUANT, default=20, help="fap_quant (default 20, issue 13's setting)")
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=cmd_bench)


# ---------------------------------------------------------------- helpers
def read_stream(path: str, need_frames: bool = False):
    """A FapStream from a .fap (text) or .fba (bitstream) file, with decoder warnings printed;
    FapcloneError when `need_frames` and the stream has none."""
    from tracker.fap.io import read_stream as read
    stream, warnings = read(input_file(path, "FAP"))
    for w in warnings:
        print(f"fapclone: warning: {path}: {w}", file=sys.stderr)
    if need_frames and stream.n_frames == 0:
        raise FapcloneError(f"{path}: the stream has no frames")
    return stream


def _print(args, d: dict) -> None:
    if args.json:
        print_json(d)
    else:
        for k, v in d.items():
            print(f"{k}: {v}")


def _clone(spec):
    from tracker.clones.speakers import get_clone
    return get_clone(spec)


# --------------------------------------------------------------- commands
def cmd_info(args) -> int:
    s = read_stream(args.file)
    _print(args, {"file": args.file, "version": s.version, "name": s.name, "fps": s.fps,
                  "frames": s.n_frames, "first_frame": int(s.frames[0]) if s.n_frames else None,
                  "active_faps": s.active, "mask_changes": s.mask_changes()})
    return 0


def cmd_encode(args) -> int:
    dependent_options(args, "--model", args.model is not None,
                      {"faps": "--faps", "kbps": "--kbps", "max_skip": "--max-skip", "fill": "--fill"})
    if args.model is not None:
        return cmd_encode_model(args)
    from tracker.fap.codec import encode
    s = read_stream(args.input)
    res = encode(s, args.quant, args.intra_period)
    atomic_write(Path(args.output), lambda f: f.write(res.data))
    if res.clamped:
        print(f"fapclone: warning: {args.input}: {sum(res.clamped.values())} values clamped to what "
              "the bitstream carries (" + ", ".join(f"{k}: {v}" for k, v in res.clamped.items()) + ")",
              file=sys.stderr)
    _print(args, {"frames": s.n_frames, "bits": res.bits, "kbps": round(res.kbps(s.fps), 4),
                  "i_planes": int(res.intra.sum()), "quant": args.quant, "output": args.output,
                  "clamped": sum(res.clamped.values()), "clamped_per_field": res.clamped})
    return 0


def cmd_encode_model(args) -> int:
    from tracker.fap.model_coding import ModelOptions, encode_stream
    from tracker.fap.tables import PAPER_8_FAPS
    from tracker.cli.util import progress_callback
    args.max_skip = 0 if args.max_skip is None else args.max_skip
    args.fill = "linear" if args.fill is None else args.fill
    if args.kbps is None and not 1 <= args.quant <= 31:
        raise FapcloneError(f"--quant must be 1..31 with --model, got {args.quant}")
    s = read_stream(args.input)
    clone = _clone(args.model)
    faps = list(PAPER_8_FAPS) if args.faps is None else args.faps
    opt = ModelOptions(args.quant if args.kbps is None else 20, args.intra_period, args.max_skip,
                       fill=args.fill)
    with progress_callback("model-aware rate search", unit="fap_quant") as bar:
        res, missing = encode_stream(s, clone, faps, opt, args.kbps, on_progress=bar)
    if missing:
        print(f"fapclone: warning: {args.input}: {missing} missing frame(s) interpolated in P", file=sys.stderr)
    atomic_write(Path(args.output), lambda f: f.write(res.data))
    _print(args, {"frames": res.n_frames, "sent_frames": int(len(res.frames)), "bits": res.bits,
                  "kbps": round(res.kbps, 4), "i_planes": int(res.intra.sum()),
                  "quant": res.quants if len(set(res.quants)) > 1 else res.quants[0],
                  "faps": res.faps, "model": clone.name, "max_skip": args.max_skip,
                  "fill": args.fill, "output": args.output})
    return 0


def cmd_decode(args) -> int:
    from tracker.fap.codec import decode
    from tracker.fap.fapfile import write_fap
    p = input_file(args.input, "bitstream")
    res = decode(p.read_bytes())
    for w in res.warnings:
        print(f"fapclone: warning: {p}: {w}", file=sys.stderr)
    write_fap(res.stream, args.output)
    if args.json:
        print_json({"frames": res.stream.n_frames, "warnings": res.warnings, "output": args.output,
                    "lost_frames": res.lost_frames, "estimated_frames": int(res.estimated.sum()),
                    "unconfirmed_frames": int(res.unconfirmed.sum())})
    return 0


def cmd_interpret(args) -> int:
    from tracker.fap.fapfile import write_fap
    from tracker.fap.interpret import Interpreter
    dependent_options(args, "--temporal smoother", args.temporal == "smoother", {"lag": "--lag"})
    if args.temporal != "none" or args.fill is not None:
        return cmd_interpret_temporal(args)
    s = read_stream(args.input, need_frames=True)
    it = Interpreter(_clone(args.clone))
    out, P = it.interpret_stream(s)
    with Outputs():                   # the .fap and the P file together, or neither
        write_fap(out, args.output)
        if args.params:
            atomic_write(Path(args.params), lambda f: np.savez(f, P=P, frames=out.frames, fps=out.fps))
    if args.json:
        print_json({"frames": out.n_frames, "regenerated_faps": [int(k) + 1 for k in np.flatnonzero(it.realised)],
                    "output": args.output})
    return 0


def _decoder(args):
    from tracker.fap.smoothing import Decoder
    if args.temporal == "none":
        return Decoder("eq2", fill=args.fill or "hold")
    lag = 3 if args.lag is None else args.lag
    return Decoder("kalman", lag={"kalman": 0, "smoother": lag, "rts": None}[args.temporal])


def cmd_interpret_temporal(args) -> int:
    """`fap interpret` with --temporal / --fill: P at every frame (smoothing.interpret_decoded)."""
    from tracker.fap.codec import decode
    from tracker.fap.fapfile import write_fap
    from tracker.fap.interpret import Interpreter
    from tracker.fap.io import FBA_MAGIC
    from tracker.fap.smoothing import interpret_decoded
    dec = _decoder(args)
    p = input_file(args.input, "FAP")
    intra = None
    if p.suffix.lower() == ".fba" or p.read_bytes()[:4] == FBA_MAGIC:
        res = decode(p.read_bytes())
        for w in res.warnings:
            print(f"fapclone: warning: {p}: {w}", file=sys.stderr)
        s, intra = res.stream, res.intra
    else:
        s = read_stream(args.input)
    it = Interpreter(_clone(args.clone))
    out, P = interpret_decoded(it, s, dec, intra)
    with Outputs():                   # the .fap and the P file together, or neither
        write_fap(out, args.output)
        if args.params:
            atomic_write(Path(args.params), lambda f: np.savez(f, P=P, frames=out.frames, fps=out.fps))
    if args.json:
        look = dec.lookahead(s.frames)
        print_json({"frames": out.n_frames, "received_frames": s.n_frames, "decoder": dec.name,
                    "lookahead_frames": look, "regenerated_faps": [int(k) + 1 for k in np.flatnonzero(it.realised)],
                    "output": args.output})
    return 0


def cmd_psnr(args) -> int:
    from tracker.fap.psnr import fap_psnr
    mean, per = fap_psnr(read_stream(args.ref), read_stream(args.test))
    if args.json:
        print_json({"psnr_db": mean, "per_fap": {str(k): v for k, v in per.items()}})
    else:
        print(f"psnr_db: {mean:.3f} ({len(per)} FAPs)")
    return 0


def _load_params(path: str):
    p = input_file(path, "parameter")
    d = read_npz(p, "parameter")
    if "P" not in d:
        raise FapcloneError(f"{p}: no array 'P' (N, p)")
    return d


def cmd_from_params(args) -> int:
    from tracker.fap.params import stream_from_params
    from tracker.fap.fapfile import write_fap
    d = _load_params(args.input)
    c = _clone(args.clone)
    P = d["P"][None] if np.ndim(d["P"]) == 1 else d["P"]      # one frame
    P = real_array(P, f"{args.input}: P", (None, c.n_params))
    rot = None
    if "pose" in d or "rotation" in d:          # a params file's pose (N, 6 | 3) or a track's rotation (N, 3)
        key = "pose" if "pose" in d else "rotation"
        pose = real_array(d[key], f"{args.input}: {key}", (len(P), None))
        if pose.shape[1] not in (3, 6):
            raise FapcloneError(f"{args.input}: pose must be ({len(P)}, 6) or ({len(P)}, 3), got {pose.shape}")
        rot = real_array(pose[:, :3], f"{args.input}: pose rotation",
                         bounds=(-SEQUENCE_BOUNDS["rotation"], SEQUENCE_BOUNDS["rotation"]))
    if args.fps is not None:
        fps = args.fps
    elif "fps" in d:
        fps = positive_number(d["fps"], f"{args.input}: fps", maximum=MAX_STREAM_FPS)
    else:
        fps = 25.0
    s = stream_from_params(c, P, rot, fps, args.faps, Path(args.input).stem, clamp=True)
    clamped = s.info.get("clamped_params")
    if clamped:
        print(f"fapclone: warning: {args.input}: {sum(clamped.values())} values of P outside the "
              f"clone's parameter ranges were clamped to them, as interpret does ("
              + ", ".join(f"{k}: {v}" for k, v in clamped.items()) + ")", file=sys.stderr)
    write_fap(s, args.output)
    return 0


# ------------------------------------------------------------------ bench
def cmd_bench(args) -> int:
    from tracker.benchmarks import bench_fap
    _print(args, bench_fap(args.frames, args.quant))
    return 0
