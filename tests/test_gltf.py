"""glTF 2.0 animation export (render/gltf.py, tracker/export_anim.py, `fapclone export-anim`):
the file's structure and units, the Khronos glTF-Validator (0 errors, 0 warnings), and three.js in
headless Chromium against fapclone's own OpenGL render of the same postures (silhouette IoU ≥ 0.97,
feature points within 1 px)."""
from __future__ import annotations

import base64
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from render.camera import so3_exp
from render.errors import FapcloneError
from render.gl import FACING_ROTATION, Lighting, Renderer
from render.gltf import (CV_TO_GL, Animation, GltfError, clone_gltf, glb_bytes, pose_to_gltf,
                         read_glb, rotation_to_quaternion)
from cli_run import run_cli          # python -m tracker in a subprocess (tests/)

ROOT = Path(__file__).resolve().parents[1]
FPS = 25.0
F = 8
#: frames compared between three.js and render.gl (their times t = n / FPS; 5.5: between two keys,
#: where glTF's LINEAR interpolation means P and t halfway, the rotation slerped halfway)
FRAMES = (0, 3, 5.5)


def accessor(gltf: dict, blob: bytes, i: int) -> np.ndarray:
    a = gltf["accessors"][i]
    v = gltf["bufferViews"][a["bufferView"]]
    dtype = {5126: np.float32, 5123: np.uint16, 5125: np.uint32}[a["componentType"]]
    n = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}[a["type"]]
    out = np.frombuffer(blob, dtype, a["count"] * n, v["byteOffset"])
    return out.reshape(a["count"], n) if n > 1 else out


def quat_matrix(q):
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


@pytest.fixture(scope="module")
def scene(default_clone):
    """A pinhole camera 0 framing the default clone and an 8-frame sequence (P, head pose)."""
    from tracker.rig.synth import rig
    cams, rot0, trans0 = rig(default_clone, 320, 240, lens=False)
    rng = np.random.default_rng(3)
    lo, hi = default_clone.param_ranges.T
    P = rng.uniform(0.6 * lo, 0.6 * hi, size=(F, default_clone.n_params))
    P[0] = 0.0
    P[3] = 0.8 * hi              # a wide-open posture among the compared frames
    rot = rot0 + rng.normal(scale=0.12, size=(F, 3))
    trans = trans0 + rng.normal(scale=[8, 8, 20], size=(F, 3))
    return {"camera": cams[0], "P": P, "rotation": rot, "translation": trans}


@pytest.fixture(scope="module")
def exported(tmp_path_factory, scene, default_clone):
    """`fapclone export-anim` of the sequence (an .npz with P, rotation, translation, fps) and a
    calibration holding camera 0."""
    d = tmp_path_factory.mktemp("gltf")
    np.savez(d / "seq.npz", P=scene["P"], rotation=scene["rotation"], translation=scene["translation"], fps=FPS)
    from tracker.rig.calibration import save_calibration
    save_calibration(d / "calib.json", [scene["camera"]])
    r = run_cli("export-anim", "--clone", "default", "--track", d / "seq.npz", "--calib", d / "calib.json",
                "-o", d / "talk.glb")
    return d, json.loads(r.stdout)


# ------------------------------------------------------------------ units, axes, quaternions
def test_rotation_to_quaternion_round_trips_through_matrices():
    rng = np.random.default_rng(0)
    w = rng.normal(size=(200, 3)) * rng.uniform(0, np.pi, size=(200, 1)) / np.sqrt(3)
    w[:4] = [[np.pi, 0, 0], [0, np.pi, 0], [0, 0, np.pi], [0, 0, 0]]    # the trace ≤ 0 branches
    R = so3_exp(w)
    q = rotation_to_quaternion(R)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.stack([quat_matrix(x) for x in q]), R, atol=1e-10)


def test_pose_to_gltf_facing_head_is_identity_and_metres_y_up():
    q, t = pose_to_gltf(FACING_ROTATION[None], np.array([[10.0, 20.0, 600.0]]))
    np.testing.assert_allclose(np.abs(q[0]), [0, 0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(t[0], [0.010, -0.020, -0.600], atol=1e-12)   # y up, z towards the viewer
    # a continuous sign: consecutive quaternions never flip hemisphere
    w = np.array([[np.pi, 0, 0]]) + np.linspace(0, 0.5, 20)[:, None] * [0, 1, 0]
    q, _ = pose_to_gltf(w, np.zeros((20, 3)))
    assert np.all(np.sum(q[1:] * q[:-1], 1) > 0)


def test_glb_holds_r0_modes_as_morph_targets_and_p_as_weights(default_clone, scene):
    c = default_clone
    anim = Animation(scene["P"], FPS, scene["rotation"], scene["translation"])
    gltf, blob = read_glb(glb_bytes(*clone_gltf(c, anim)))
    prim = gltf["meshes"][0]["primitives"][0]
    np.testing.assert_allclose(accessor(gltf, blob, prim["attributes"]["POSITION"]), c.R0 * 1e-3, atol=1e-7)
    np.testing.assert_allclose(accessor(gltf, blob, prim["attributes"]["TEXCOORD_0"]), c.uv, atol=1e-7)
    assert len(prim["targets"]) == c.n_params == 6
    for i, t in enumerate(prim["targets"]):
        np.testing.assert_allclose(accessor(gltf, blob, t["POSITION"]), c.M3[:, :, i] * 1e-3, atol=1e-8)
    np.testing.assert_array_equal(accessor(gltf, blob, prim["indices"]).reshape(-1, 3), c.faces)
    assert gltf["meshes"][0]["extras"]["targetNames"] == list(c.param_names)
    # R0 + M·P in metres for a frame, as any glTF reader computes it
    X = accessor(gltf, blob, prim["attributes"]["POSITION"]) + sum(
        scene["P"][5, i] * accessor(gltf, blob, t["POSITION"]) for i, t in enumerate(prim["targets"]))
    np.testing.assert_allclose(X, c.vertices(scene["P"][5]) * 1e-3, atol=1e-6)
    a = gltf["animations"][0]
    paths = {ch["target"]["path"]: a["samplers"][ch["sampler"]] for ch in a["channels"]}
    assert set(paths) == {"weights", "rotation", "translation"}
    np.testing.assert_allclose(accessor(gltf, blob, paths["weights"]["input"]), np.arange(F) / FPS, atol=1e-7)
    np.testing.assert_allclose(accessor(gltf, blob, paths["weights"]["output"]).reshape(F, 6), scene["P"], atol=1e-6)
    q = accessor(gltf, blob, paths["rotation"]["output"])
    for n in range(F):
        np.testing.assert_allclose(quat_matrix(q[n]), CV_TO_GL @ so3_exp(scene["rotation"][n]), atol=1e-6)
    np.testing.assert_allclose(accessor(gltf, blob, paths["translation"]["output"]),
                               scene["translation"] @ CV_TO_GL.T * 1e-3, atol=1e-6)
    # the neutral texture is the material, the key textures are KHR_materials_variants
    assert [m["name"] for m in gltf["materials"]] == ["neutral", "a", "afa", "upu"]
    assert [v["name"] for v in gltf["extensions"]["KHR_materials_variants"]["variants"]] == ["neutral", "a", "afa", "upu"]
    assert prim["material"] == 0 and len(gltf["images"]) == 4


def test_bad_animations_are_refused(default_clone):
    with pytest.raises(FapcloneError):
        clone_gltf(default_clone, Animation(np.full((3, 6), np.nan), FPS))
    with pytest.raises(GltfError, match="frame rate"):
        clone_gltf(default_clone, Animation(np.zeros((3, 6)), 0.0))
    with pytest.raises(GltfError, match="rotation"):
        clone_gltf(default_clone, Animation(np.zeros((3, 6)), FPS, rotation=np.zeros((2, 3))))
    with pytest.raises(GltfError, match="times"):
        clone_gltf(default_clone, Animation(np.zeros((3, 6)), FPS, times=np.array([0.0, 0.2, 0.1])))


# ------------------------------------------------------------------ the command
def test_export_anim_reports_what_it_wrote(exported):
    d, summary = exported
    assert summary["frames"] == F and summary["fps"] == FPS and summary["source"] == "track"
    assert summary["rotation"] and summary["translation"] and summary["camera"]
    assert (d / "talk.glb").stat().st_size == summary["bytes"]


def test_export_anim_bad_input_is_one_line_and_no_file(tmp_path, exported):
    d, _ = exported
    for args, needle in [(("--track", tmp_path / "none.npz"), "not found"),
                         (("--track", d / "seq.npz", "--fov-deg", "40"), "--fov-deg needs --video"),
                         (("--fap", d / "calib.json"), "calib.json")]:
        out = tmp_path / "x.glb"
        r = run_cli("export-anim", "--clone", "default", *args, "-o", out, check=False)
        assert r.returncode == 2, r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("fapclone: error:") and needle in lines[0], r.stderr
        assert not out.exists()
    r = run_cli("export-anim", "--track", d / "seq.npz", "-o", tmp_path / "x.obj", check=False)
    assert r.returncode == 2 and ".glb" in r.stderr


def test_a_fap_stream_is_interpreted_so_any_clone_plays_it(tmp_path, default_clone, other_clone, scene):
    """A .fap and its .fba from `default`'s P, played by `other`: the weights are eq. 2's P."""
    from tracker.fap.codec import encode
    from tracker.fap.params import stream_from_params
    from tracker.fap.fapfile import write_fap
    from tracker.fap.interpret import Interpreter
    from tracker.fap.io import read_stream

    stream = stream_from_params(default_clone, scene["P"], scene["rotation"], fps=FPS, clamp=True)
    write_fap(stream, tmp_path / "s.fap")
    (tmp_path / "s.fba").write_bytes(encode(stream).data)
    for kind in ("fap", "fba"):
        out = tmp_path / f"{kind}.glb"
        summary = json.loads(run_cli("export-anim", "--clone", "other", f"--{kind}", tmp_path / f"s.{kind}",
                                     "-o", out).stdout)
        assert summary["source"] == kind and summary["rotation"] and not summary["translation"]
        s, _ = read_stream(tmp_path / f"s.{kind}")
        want = Interpreter(other_clone).params(s.values, s.masks)
        gltf, blob = read_glb(out.read_bytes())
        a = gltf["animations"][0]
        w = next(a["samplers"][c["sampler"]] for c in a["channels"] if c["target"]["path"] == "weights")
        np.testing.assert_allclose(accessor(gltf, blob, w["output"]).reshape(-1, 6), want, atol=1e-5)
        assert gltf["meshes"][0]["extras"]["fapclone"]["param_names"] == list(other_clone.param_names)
        assert not np.allclose(want, scene["P"], atol=0.05)     # other's own P, not default's


# ------------------------------------------------------------------ Khronos validator
def test_khronos_validator_reports_no_errors_and_no_warnings(exported, tmp_path, default_clone):
    from tracker.viewer.node import validate_gltf
    d, _ = exported
    static = tmp_path / "static.glb"
    static.write_bytes(glb_bytes(*clone_gltf(default_clone)))
    for path in (d / "talk.glb", static):
        report = validate_gltf(path)
        assert report["numErrors"] == 0 and report["numWarnings"] == 0, report["messages"]
        assert report["info"]["animationCount"] == (1 if path.name == "talk.glb" else 0)
        assert report["info"]["drawCallCount"] == 1


def test_validator_is_a_real_check(tmp_path, default_clone):
    """A broken file (a morph target whose POSITION lacks min/max, a quaternion of length 2) fails."""
    from tracker.viewer.node import validate_gltf
    gltf, blob = clone_gltf(default_clone, Animation(np.zeros((3, 6)), FPS, rotation=np.zeros((3, 3))))
    t0 = gltf["meshes"][0]["primitives"][0]["targets"][0]["POSITION"]
    del gltf["accessors"][t0]["min"]
    bad = tmp_path / "bad.glb"
    bad.write_bytes(glb_bytes(gltf, blob))
    assert validate_gltf(bad)["numErrors"] > 0


# ------------------------------------------------------------------ three.js in headless Chromium
def posture_at(scene, n: float):
    """P, rotation, translation at frame n (fractional: glTF's LINEAR interpolation of the keys)."""
    a, b = int(np.floor(n)), int(np.ceil(n))
    u = n - a
    P = (1 - u) * scene["P"][a] + u * scene["P"][b]
    trans = (1 - u) * scene["translation"][a] + u * scene["translation"][b]
    if a == b:
        return P, scene["rotation"][a], trans
    from render.camera import so3_log
    qa, qb = pose_to_gltf(scene["rotation"][[a, b]], np.zeros((2, 3)))[0]
    omega = np.arccos(np.clip(np.dot(qa, qb), -1, 1))
    q = (np.sin((1 - u) * omega) * qa + np.sin(u * omega) * qb) / np.sin(omega)
    return P, so3_log(CV_TO_GL.T @ quat_matrix(q / np.linalg.norm(q))), trans


def gl_render(clone, camera, P, rot, trans):
    """fapclone's own OpenGL silhouette (H, W) bool and feature points (F, 2) px of one posture."""
    with Renderer(clone, background=(0, 0, 0)) as r:
        _, alpha = r.render_rgba(camera, P, rot, trans)
    X = clone.feature_points(P) @ so3_exp(rot).T + trans
    return alpha > 0.5, camera.project(X)


def test_threejs_in_chromium_draws_the_postures_render_gl_draws(exported, scene, default_clone, tmp_path):
    from tracker.viewer.node import run_page
    from tracker.viewer.page import clone_page

    d, _ = exported
    cam = scene["camera"]
    W, H = cam.size
    page = tmp_path / "clone.html"
    page.write_text(clone_page((d / "talk.glb").read_bytes(), cam.K, cam.size))
    times = [n / FPS for n in FRAMES]
    expr = ("(() => { const v = fapclone.view; return %s.map((t) => { v.setTime(t); v.render(); "
            "return {mask: v.silhouette(), fp: v.featurePoints(), w: v.weights(), px: v.pixels()}; }); })()"
            % json.dumps(times))
    shots = run_page(page, expr, screenshot=tmp_path / "three.png", viewport=(W, H))
    assert len(shots) == len(FRAMES)
    for n, shot in zip(FRAMES, shots):
        P, rot, trans = posture_at(scene, n)
        mask = np.frombuffer(base64.b64decode(shot["mask"]), np.uint8).reshape(H, W).astype(bool)
        ref, fp_ref = gl_render(default_clone, cam, P, rot, trans)
        iou = (mask & ref).sum() / (mask | ref).sum()
        err = np.linalg.norm(np.asarray(shot["fp"]) - fp_ref, axis=1)
        assert ref.sum() > 0.1 * W * H
        assert iou >= 0.97, (n, iou)
        assert err.max() <= 1.0, (n, err.max())
        np.testing.assert_allclose(shot["w"], P, atol=1e-6)
        # the colours: the key textures blended at P by the clone's law, as render.gl draws them unlit
        px = np.frombuffer(base64.b64decode(shot["px"]), np.uint8).reshape(H, W, 3).astype(float)
        with Renderer(default_clone, lighting=Lighting(ambient=1.0, diffuse=0.0), background=(0, 0, 0)) as r:
            img = r.render(cam, P, rot, trans).astype(float)
        inner = cv2.erode((mask & ref).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        assert np.abs(px - img)[inner].mean() < 4.0      # 8-bit levels (JPEG textures, two samplers)
    # the check can fail: a frame drawn against another frame's posture does not match
    ref, fp_ref = gl_render(default_clone, cam, scene["P"][3], scene["rotation"][3], scene["translation"][3])
    mask0 = np.frombuffer(base64.b64decode(shots[0]["mask"]), np.uint8).reshape(H, W).astype(bool)
    assert np.linalg.norm(np.asarray(shots[0]["fp"]) - fp_ref, axis=1).max() > 1.0
    assert (mask0 & ref).sum() / (mask0 | ref).sum() < 0.97
