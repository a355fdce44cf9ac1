"""`fapclone clone {info,export,build,capture}`: inspect, export, build and simulate clones."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from render.files import atomic_write
from render.errors import FapcloneError
from tracker.cli.util import IOD_MM, FOV_DEG, input_path, integer, output_path, print_json, real


def register(commands, bench) -> None:
    p = commands.add_parser("clone", help="inspect, export, build clones and simulated captures")
    sub = p.add_subparsers(dest="clone_command", metavar="ACTION")
    p.set_defaults(func=lambda a: (p.print_help(sys.stderr), 2)[1])

    q = sub.add_parser("info", help="vertices, triangles, parameters, textures, feature points, FAPU")
    q.add_argument("clone", type=input_path, help="speaker name (default, other) or clone .npz")
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=cmd_info)

    q = sub.add_parser("export", help="write the clone (.npz) or a posture mesh (.obj/.ply/.glb)")
    q.add_argument("clone", type=input_path)
    q.add_argument("-o", "--output", required=True, type=output_path,
                   help=".npz, or a mesh: .obj (with NAME.mtl and NAME_*.png beside it, published "
                        "together), .ply, .glb, .gltf, .stl, .off")
    q.add_argument("--params", type=real(-1e3, 1e3), nargs="+", metavar="P",
                   help="posture to export, one value per parameter, each in [-1000, 1000] (default neutral)")
    q.add_argument("--viseme", help="export the posture of this capture viseme (e.g. a, upu)")
    q.set_defaults(func=cmd_export)

    q = sub.add_parser("build", help="guided PCA of a viseme capture → clone .npz")
    q.add_argument("capture", type=input_path, help="capture .npz (points, labels, subsets)")
    q.add_argument("-o", "--output", required=True, type=output_path)
    q.add_argument("--name", help="clone name (default: the capture's speaker or file stem)")
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=cmd_build)

    q = sub.add_parser("from-video", help="build the clone of a real speaker from video (landmarks → "
                                          "capture → guided PCA → mesh → textures)")
    q.add_argument("videos", nargs="+", type=input_path, help="video(s) of the speaker, one view each")
    q.add_argument("-o", "--output", required=True, type=output_path, help="clone .npz")
    q.add_argument("--name", help="clone name (default: the first video's stem)")
    q.add_argument("--fov-deg", type=FOV_DEG, default=None,
                   help="horizontal field of view of the videos (default 30, see the README)")
    q.add_argument("--iod-mm", type=IOD_MM, default=None,
                   help="the speaker's pupil distance in mm (default: MediaPipe's canonical 63.6 mm)")
    q.add_argument("--frames", default=None, metavar="START:STOP", help="use only frames START..STOP-1 of each video (STOP exclusive, as a Python slice)")
    q.add_argument("--texture-size", type=integer(128, 4096), default=None,
                   help="texture atlas side (default: about 3 texels per video pixel across the face, 256-2048)")
    q.add_argument("--no-lip-weights", dest="lip_weights", action="store_false",
                   help="believe the detector's inner lips on every frame (default: frames whose pixels "
                        "overrule them are rebuilt from the photometric fit's lips; docs/real_video.md)")
    from tracker.cli.landmarks import add_landmarker_arg
    add_landmarker_arg(q)
    q.add_argument("--json", action="store_true", help="print the build report as JSON")
    q.set_defaults(func=cmd_from_video)

    q = sub.add_parser("capture", help="write the simulated viseme capture of a speaker")
    q.add_argument("speaker", help="default, other, or ict (the ICT FaceKit mixtures)")
    q.add_argument("-o", "--output", required=True, type=output_path)
    q.add_argument("--ict-file", default=None, type=input_path, help="ICT FaceKit .npz (for speaker 'ict')")
    q.set_defaults(func=cmd_capture)


def _clone(spec):
    from tracker.clones.speakers import get_clone
    return get_clone(spec)


def clone_summary(c) -> dict:
    return {
        "name": c.name, "vertices": c.n_vertices, "mobile_vertices": int(c.mobile.sum()),
        "triangles": int(len(c.faces)), "parameters": list(c.param_names),
        "meanings": list(c.param_meanings), "ranges": c.param_ranges.tolist(),
        "textures": {"names": list(c.texture_names), "size": list(c.textures.shape[1:3]),
                     "key_postures": c.key_postures.tolist(), "blend_sigma": c.blend_sigma},
        "feature_points": list(c.fp_labels),
        "fapu_mm": {k: v * 1024 for k, v in c.fapu().items() if k != "AU"},
        "variance_explained": c.info.get("variance_explained"),
    }


def cmd_info(a) -> int:
    s = clone_summary(_clone(a.clone))
    if a.json:
        print_json(s)
        return 0
    print(f"clone {s['name']}: {s['vertices']} vertices ({s['mobile_vertices']} mobile), "
          f"{s['triangles']} triangles")
    for n, m, r in zip(s["parameters"], s["meanings"], s["ranges"]):
        print(f"  {n:16s} [{r[0]:+6.2f}, {r[1]:+6.2f}]  {m}")
    t = s["textures"]
    print(f"textures {', '.join(t['names'])} at {t['size'][1]}x{t['size'][0]}, blend sigma {t['blend_sigma']:.2f}")
    print(f"{len(s['feature_points'])} feature points: {' '.join(s['feature_points'])}")
    print("FAPU (mm x 1024): " + ", ".join(f"{k} {v:.2f}" for k, v in s["fapu_mm"].items()))
    ve = s["variance_explained"]
    if ve:
        print("variance explained: " + ", ".join(f"{k} {100 * v:.2f}%" for k, v in ve["variance_explained"].items())
              + f"; total {100 * ve['total']:.2f}%")
    return 0


def cmd_export(a) -> int:
    from render.clone import MESH_SUFFIXES, export_mesh, save
    c = _clone(a.clone)
    out = Path(a.output)
    P = np.zeros(c.n_params)
    if a.params is not None:
        if len(a.params) != c.n_params:
            raise FapcloneError(f"--params needs {c.n_params} values for clone {c.name!r} "
                                f"({', '.join(c.param_names)}), got {len(a.params)}")
        P = np.asarray(a.params, dtype=np.float64)
    if a.viseme:
        vis = c.visemes
        if a.viseme not in vis:
            raise FapcloneError(f"clone {c.name!r} has no viseme {a.viseme!r} (known: {', '.join(vis)})")
        P = np.asarray(vis[a.viseme])
    if out.suffix.lower() == ".npz":
        save(c, out)
    elif out.suffix.lower() in MESH_SUFFIXES:
        export_mesh(c, out, P)
    else:
        raise FapcloneError(f"unsupported export format {out.suffix.lower()!r} (use .npz, "
                            f"{', '.join(MESH_SUFFIXES)})")
    print(f"wrote {out}")                 # the report, on stdout like every command's
    return 0


def cmd_build(a) -> int:
    from render.clone import save
    from tracker.clones.build import capture_extras, guided_pca, load_capture
    path = Path(a.capture)
    points, labels, subsets, neutral = load_capture(path)
    speaker, faces = capture_extras(path, points.shape[1])
    model = guided_pca(points, labels, subsets, neutral=neutral)
    from tracker.clones.speakers import SPEAKERS, generic_clone, speaker_clone
    if speaker in SPEAKERS:
        c = speaker_clone(speaker, model)
    else:
        c = generic_clone(a.name or path.stem, model, faces)
    save(c, a.output)
    rep = model.report()
    if a.json:
        print_json(rep)
    else:
        print(f"{'parameter':18s} variance explained")
        for k, v in rep["variance_explained"].items():
            print(f"{k:18s} {100 * v:7.2f} %")
        print(f"{'total':18s} {100 * rep['total']:7.2f} %")
    return 0


def cmd_capture(a) -> int:
    if a.speaker == "ict":
        from tracker.clones.ict import ict_capture
        from tracker.clones.ict import DEFAULT_ICT_FILE
        cap = ict_capture(a.ict_file or DEFAULT_ICT_FILE)
    else:
        from tracker.clones.speakers import make_capture
        cap = make_capture(a.speaker)
    atomic_write(Path(a.output), lambda f: np.savez_compressed(f, **cap))
    print(f"wrote {a.output}: {cap['points'].shape[0]} postures of {cap['points'].shape[1]} points",
          file=sys.stderr)
    return 0


def parse_frames(spec: str | None):
    """'START:STOP' → (start, stop); FapcloneError otherwise."""
    if spec is None:
        return None
    try:
        a, b = (int(v) for v in spec.split(":"))
    except ValueError:
        raise FapcloneError(f"--frames must be START:STOP (two integers), got {spec!r}") from None
    if a < 0 or b <= a:
        raise FapcloneError(f"--frames needs 0 <= START < STOP, got {spec!r}")
    return a, b


def cmd_from_video(a) -> int:
    from render.clone import save
    from tracker.clones.from_video import FromVideoOptions, clone_from_video
    from tracker.cli.util import StageBars
    from tracker.rig.calibration import DEFAULT_FOV_DEG

    for v in a.videos:
        if not Path(v).exists() and not any(ch in v for ch in "*?["):
            raise FapcloneError(f"video not found: {v}")
    opt = FromVideoOptions(fov_deg=DEFAULT_FOV_DEG if a.fov_deg is None else a.fov_deg, iod_mm=a.iod_mm,
                           texture_size=a.texture_size, frames=parse_frames(a.frames), lip_weights=a.lip_weights)
    with StageBars() as bars:
        clone, rep = clone_from_video(a.videos, a.name, opt, landmarker=a.landmarker, on_progress=bars)
    save(clone, a.output)
    rep["output"] = a.output
    for w in rep["warnings"]:
        print(f"fapclone: warning: {w}", file=sys.stderr)
    if rep["multi_face_frames"]:
        print(f"fapclone: warning: several faces in {rep['multi_face_frames']} frame(s): the largest was used",
              file=sys.stderr)
    if a.json:
        print_json(rep)
        return 0
    print(f"clone {rep['name']}: {rep['frames']} frames of {len(rep['videos'])} video(s), "
          f"{rep['vertices']} vertices, {rep['triangles']} triangles; wrote {a.output}")
    for k, v in rep["variance_explained"].items():
        print(f"  {k:18s} {100 * v:7.2f} %")
    print(f"  {'total':18s} {100 * rep['total']:7.2f} %  (landmark noise floor {rep['noise_floor_mm']['jitter']:.2f} mm)")
    print("  key frames: " + ", ".join(f"[{k}] {v['frame']}" for k, v in rep["key_frames"].items()))
    return 0
