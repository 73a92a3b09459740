"""`intercmdm demo` (intercmdm_core/cli/demo.py, addon/scene.py, addon/export.py), headless through bpy.

- the command with random tiny weights and ``--frames-only`` (in a child process, so this process's
  bpy state stays clean), then its ``demo.blend`` opened here: two armatures with their actions, the
  take's frame range, one marker per segment at its boundary named after its caption;
- 3 frames of that scene rendered at 96x72 with Workbench are not blank: where each person's joints
  project, the pixels differ from a render of the same frames with the people hidden;
- the exported BVH files re-import with Blender's importer with the same frame count and the same
  joint directions (within 1 degree) as the armatures they came from;
- the README's demo command, copied from its ```bash block after "The main job", runs at small size
  (``--tiny --render-frames 2 --resolution 64`` appended) and writes the preview (MP4, or GIF without
  FFMPEG) and everything else the README lists; the options the README names exist;
- the Rigify rig path of the scene builder; bad input (missing timeline, bad checkpoint) is exit
  code 2 with one error line and no traceback; the GIF encoder and the contact sheet.
"""
from __future__ import annotations

import argparse
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from addon import export as ex  # noqa: E402
from addon import retarget as rt  # noqa: E402
from addon import scene as sc  # noqa: E402
from intercmdm_core.cli import demo  # noqa: E402
from intercmdm_core.motion import skeleton as sk  # noqa: E402
from intercmdm_core.cli.main import main as cli_main  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
PARENTS = np.array(sk.PARENTS)


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


def run_demo_cli(args, timeout=300):
    """`intercmdm demo ...` through ``intercmdm_core.cli.main.main`` in a child process."""
    code = "import sys; from intercmdm_core.cli.main import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", code, "demo", *args], cwd=REPO, env=_env(),
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def frames_only(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo_frames_only")
    res = run_demo_cli(["--tiny", "--frames-only", "--seed", "3", "--resolution", "96x72", "--out", str(out)])
    assert res.returncode == 0, res.stdout + res.stderr
    with np.load(out / "demo.npz") as d:
        motion = {"T": int(d["joints"].shape[1]), "boundaries": [int(b) for b in d["boundaries"]],
                  "captions": [str(c) for c in d["captions"]]}
    return out, res, motion


def _open(path):
    bpy.ops.wm.open_mainfile(filepath=str(path))
    return bpy.context.scene


def _people(scene):
    arms = sorted((o for o in scene.objects if o.type == "ARMATURE"), key=lambda o: o.name)
    assert [a.name for a in arms] == ["Person1", "Person2"]
    return arms


# ----------------------------------------------------------------------------- 1. the .blend

def test_frames_only_blend_has_two_animated_armatures_range_and_markers(frames_only):
    out, res, motion = frames_only
    for name in ("demo.blend", "demo.npz", "person1.bvh", "person2.bvh"):
        assert (out / name).is_file(), name
    assert not (out / "sheet.png").exists() and not (out / "demo.mp4").exists()
    for phase in ("generate", "scene", "save", "export", "total"):
        assert re.search(rf"^\s+{phase}\s+[0-9.]+ s", res.stdout, re.M), res.stdout
    assert "Traceback" not in res.stderr
    T = motion["T"]
    assert T == 348 and motion["boundaries"] == [0, 96, 276, 348]   # presets/timelines/demo.json

    scene = _open(out / "demo.blend")
    assert (scene.frame_start, scene.frame_end) == (1, T)
    assert scene.render.fps == 30
    for i, arm in enumerate(_people(scene), 1):
        act = arm.animation_data.action
        assert act is not None and act.name == f"demo_P{i}"
        assert tuple(round(f) for f in act.frame_range) == (1, T)
        assert [c.type for c in arm.children] == ["MESH"]          # a body the renderer draws
    markers = sorted((m.frame, m.name) for m in scene.timeline_markers)
    want = [(1 + b, c[:63]) for b, c in zip(motion["boundaries"][:-1], motion["captions"])]
    assert markers == want
    assert scene.camera is not None and "Ground" in scene.objects
    assert any(o.type == "LIGHT" for o in scene.objects)
    assert scene.render.engine == "BLENDER_WORKBENCH"


# ----------------------------------------------------------------------------- 2. renders

def test_rendered_frames_are_not_blank_where_the_people_stand(frames_only, tmp_path):
    from bpy_extras.object_utils import world_to_camera_view
    import mathutils
    out, _, motion = frames_only
    scene = _open(out / "demo.blend")
    W, H = 96, 72
    sc.setup_workbench(scene, W, H, samples="FXAA")
    frames = sc.sheet_frames(scene.frame_start, scene.frame_end, 3)
    people = _people(scene)
    shots = [sc.load_rgba(p) for p in sc.render_stills(scene, frames, tmp_path / "with")]
    for arm in people:
        for body in arm.children:
            body.hide_render = True
    empty = [sc.load_rgba(p) for p in sc.render_stills(scene, frames, tmp_path / "without")]
    for f, img, bg in zip(frames, shots, empty):
        assert img.shape == (H, W, 4)
        diff = np.abs(img[..., :3] - bg[..., :3]).max(-1)
        assert (diff > 0.05).mean() > 0.01, f"frame {f}: almost nothing drawn"
        scene.frame_set(f)                       # the camera moves: project with this frame's camera
        for arm in people:
            world = rt.to_blender(rt.armature_world_joints(arm, "mannequin", [f]))[0]
            hits = total = 0
            for p in world:
                u, v, depth = world_to_camera_view(scene, scene.camera, mathutils.Vector(p.tolist()))
                if depth <= 0 or not (0 <= u < 1 and 0 <= v < 1):
                    continue
                x, y = int(u * W), int((1 - v) * H)
                total += 1
                hits += diff[max(0, y - 1):y + 2, max(0, x - 1):x + 2].max() > 0.05
            assert total >= 11, f"frame {f}: {arm.name} is mostly out of view"
            assert hits >= 0.8 * total, f"frame {f}: {arm.name}: {hits}/{total} joints drawn"


def test_camera_tracks_both_people_and_the_default_preview_size(frames_only):
    """Through the whole take both people are in the frame and fill a good part of it (the camera
    follows their centre at the distance their spread needs); the default render is a preview size
    an animator accepts."""
    from bpy_extras.object_utils import world_to_camera_view
    import mathutils
    out, _, motion = frames_only
    scene = _open(out / "demo.blend")
    assert demo.DEFAULT_RESOLUTION[0] >= 640 and demo.DEFAULT_RESOLUTION[1] >= 360
    people = _people(scene)
    spans, where = [], []
    for f in range(scene.frame_start, scene.frame_end + 1, 7):
        scene.frame_set(f)
        uv = []
        for arm in people:
            world = rt.to_blender(rt.armature_world_joints(arm, "mannequin", [f]))[0]
            for p in world:
                u, v, depth = world_to_camera_view(scene, scene.camera, mathutils.Vector(p.tolist()))
                assert depth > 0 and 0.0 <= u <= 1.0 and 0.0 <= v <= 1.0, f"frame {f}: {arm.name} out of frame"
                uv.append((u, v))
        uv = np.array(uv)
        spans.append(np.ptp(uv, axis=0).max())
        where.append(tuple(scene.camera.matrix_world.translation))
    assert min(spans) > 0.4, f"the two people fill only {min(spans):.2f} of the frame"
    assert np.ptp(np.array(where), axis=0).max() > 0.05          # it moves with them


# ----------------------------------------------------------------------------- 3. BVH

def _directions(j):
    d = j[:, 1:] - j[:, PARENTS[1:]]
    return d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)


def test_exported_bvh_reimports_with_the_same_frames_and_directions(frames_only):
    out, _, motion = frames_only
    T = motion["T"]
    scene = _open(out / "demo.blend")
    ex.ensure_bvh_addon()
    frames = range(1, T + 1)
    for i, src in enumerate(_people(scene), 1):
        path = out / f"person{i}.bvh"
        assert re.search(rf"^Frames: {T}$", path.read_text(), re.M)
        before = set(bpy.data.objects)
        bpy.ops.import_anim.bvh(filepath=str(path), axis_forward="Y", axis_up="Z", frame_start=1,
                                global_scale=1.0)
        imp = next(o for o in bpy.data.objects if o not in before)
        assert imp.type == "ARMATURE"
        assert tuple(round(f) for f in imp.animation_data.action.frame_range) == (1, T)
        a = rt.armature_world_joints(src, "mannequin", frames)
        b = rt.armature_world_joints(imp, "mannequin", frames)      # same bone names
        cos = np.clip(np.sum(_directions(a) * _directions(b), -1), -1.0, 1.0)
        worst = float(np.degrees(np.arccos(cos)).max())
        assert worst < 1.0, f"person {i}: a joint direction differs by {worst:.3f} degrees"


def test_export_bvh_refuses_a_non_armature(tmp_path):
    sc.new_scene()
    mesh = bpy.data.objects.new("m", bpy.data.meshes.new("m"))
    bpy.context.scene.collection.objects.link(mesh)
    with pytest.raises(ValueError, match="armature"):
        ex.export_bvh(mesh, tmp_path / "x.bvh")


# ----------------------------------------------------------------------------- 4. the README

def _readme_demo_command():
    text = README.read_text(encoding="utf-8")
    at = text.index("## The main job")
    m = re.search(r"```bash\n(.*?)```", text[at:], re.S)
    assert m, "no ```bash block after 'The main job' in README.md"
    lines = [ln.strip() for ln in m.group(1).splitlines() if ln.strip() and not ln.strip().startswith("#")]
    assert len(lines) == 1, f"expected one command, got {lines}"
    prose = text[at + m.end():text.index("\n## ", at + m.end())]
    return shlex.split(lines[0]), prose


def test_readme_demo_command_runs_at_small_size(tmp_path):
    argv, prose = _readme_demo_command()
    exe, rest = argv[0], argv[1:]
    assert exe == "tools/intercmdm" and rest[:1] == ["demo"], argv
    script = REPO / exe
    assert script.is_file() and os.access(script, os.X_OK)
    out = tmp_path / "demo"
    # the wrapper with this test's Python (INTERCMDM_PYTHON): the suite never sets up a venv itself
    res = subprocess.run([str(script)] + rest + ["--tiny", "--render-frames", "2", "--resolution", "64",
                                                 "--out", str(out)],
                         cwd=REPO, env=dict(_env(), INTERCMDM_PYTHON=sys.executable), capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    video = "demo.mp4" if sc.has_ffmpeg() else "demo.gif"
    for name in ("demo.blend", "demo.npz", "person1.bvh", "person2.bvh", "sheet.png", video):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    if video == "demo.mp4":
        assert (out / video).read_bytes()[4:8] == b"ftyp"
    assert sorted(p.name for p in (out / "frames").glob("frame_*.png")) == ["frame_0001.png", "frame_0348.png"]
    sheet = sc.load_rgba(out / "sheet.png")
    assert sheet.shape == (36 + 2 * demo.SHEET_GUTTER, 2 * 64 + 3 * demo.SHEET_GUTTER, 4)
    for phase in ("generate", "scene", "save", "export", "sheet", "video" if video == "demo.mp4" else "gif"):
        assert re.search(rf"^\s+{phase}\s+[0-9.]+ s", res.stdout, re.M), (phase, res.stdout)
    # what the README says about the command holds
    p = argparse.ArgumentParser()
    demo._add_args(p)
    known = set(p._option_string_actions)
    named = set(re.findall(r"`(--[a-z-]+)", prose))
    assert {"--timeline", "--out", "--mask", "--seed", "--rig", "--frames-only"} <= named
    assert named <= known, named - known
    assert "presets/timelines/demo.json" in prose and "out/demo/demo.blend" in prose
    assert demo.DEFAULT_TIMELINE == REPO / "presets" / "timelines" / "demo.json"
    assert p.get_default("out") == "out/demo"


def _readme_block(title):
    text = README.read_text(encoding="utf-8")
    at = text.index(title)
    m = re.search(r"```bash\n(.*?)```", text[at:], re.S)
    return [ln.strip() for ln in m.group(1).splitlines() if ln.strip() and not ln.strip().startswith("#")]


def test_fresh_clone_needs_two_commands_each_setting_up_once(tmp_path):
    """The README's main-job and test commands both go through tools/env.sh, which runs tools/setup.sh
    only when .venv is missing or was set up from other requirements; .ci/run runs the test command."""
    assert _readme_block("## The main job") == ["tools/intercmdm demo"]
    assert _readme_block("## Tests") == ["tools/run-tests"]
    ci = [ln.strip() for ln in (REPO / ".ci" / "run").read_text().splitlines()
          if ln.strip() and not ln.startswith("#") and not ln.startswith(("set ", "cd "))]
    assert ci == ["tools/run-tests"]
    for cmd in ("tools/intercmdm", "tools/run-tests"):
        assert 'source "$(dirname "$0")/env.sh"' in (REPO / cmd).read_text()
    # the set-up-once decision, on a copy with a stand-in .venv (no installing here)
    root = tmp_path / "clone"
    (root / "tools").mkdir(parents=True)
    for f in ("tools/env.sh", "tools/setup.sh", "requirements.txt", "pyproject.toml"):
        (root / f).write_bytes((REPO / f).read_bytes())
    check = lambda: subprocess.run(["bash", str(root / "tools/env.sh"), "check"], capture_output=True,  # noqa: E731
                                   text=True).stdout.strip()
    assert check() == "setup needed"                                   # a fresh clone: no .venv
    (root / ".venv/bin").mkdir(parents=True)
    (root / ".venv/bin/python").symlink_to(sys.executable)
    stamp = subprocess.run("cat requirements.txt pyproject.toml tools/setup.sh | sha256sum | cut -d' ' -f1",
                           shell=True, cwd=root, capture_output=True, text=True).stdout
    (root / ".venv/.intercmdm-setup").write_text(stamp)               # what tools/setup.sh writes last
    assert check() == "up to date"
    (root / "requirements.txt").write_text((root / "requirements.txt").read_text() + "\nsomething-new\n")
    assert check() == "setup needed"                                   # new requirements: set up again
    assert "cat requirements.txt pyproject.toml tools/setup.sh | sha256sum" in (REPO / "tools/setup.sh").read_text()


# ----------------------------------------------------------------------------- the Rigify rig

def test_scene_with_rigify_metarigs(frames_only):
    out, _, motion = frames_only
    with np.load(out / "demo.npz") as d:
        joints = d["joints"][:, :48]
    sc.new_scene()
    built = sc.build_demo_scene(joints, [0, 24, 48], ["a", "b"], rig="rigify", width=96, height=72)
    assert built.bone_maps == ("rigify_metarig", "rigify_metarig")
    assert (built.frame_start, built.frame_end) == (1, 48)
    for arm, act in zip(built.people, built.actions):
        assert arm.type == "ARMATURE" and "spine.006" in arm.data.bones
        assert arm.animation_data.action == act
        (body,) = sc.bodies_of(arm)
        a, b = (sc.body_bounds(built.scene, [arm], [f]) for f in (1, 40))
        assert np.abs(a - b).max() > 1e-3            # the body follows the bones
    got = rt.armature_world_joints(built.people[0], "rigify_metarig", [10])
    assert np.isfinite(got).all()


# ----------------------------------------------------------------------------- bad input

@pytest.mark.parametrize("args, word", [
    (["--timeline", "/nonexistent/timeline.json"], "no such file"),
    (["--checkpoint", "{tmp}"], "checkpoint"),
    (["--resolution", "abc"], "WxH"),
])
def test_bad_input_is_exit_2_without_traceback(args, word, tmp_path, capsys):
    (tmp_path / "config.json").write_text("{not json")
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    try:
        rc = cli_main(["demo", "--frames-only", "--out", str(tmp_path / "o"), *args])
    except SystemExit as exc:          # argparse's own usage errors
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2
    assert word in err and "Traceback" not in err, err


# ----------------------------------------------------------------------------- image helpers

def _decode_gif(data: bytes):
    """A minimal GIF89a reader (global palette, full-frame images): [(frame [H, W, 3], delay)]."""
    assert data[:6] == b"GIF89a" and data[-1:] == b"\x3b"
    w, h = int.from_bytes(data[6:8], "little"), int.from_bytes(data[8:10], "little")
    n = 2 << (data[10] & 7)
    pal = np.frombuffer(data[13:13 + 3 * n], np.uint8).reshape(n, 3)
    pos, delay, frames = 13 + 3 * n, None, []
    while data[pos] != 0x3B:
        kind = data[pos]
        pos += 1
        if kind == 0x21:
            label = data[pos]
            pos += 1
            while data[pos]:
                if label == 0xF9:
                    delay = int.from_bytes(data[pos + 2:pos + 4], "little")
                pos += data[pos] + 1
            pos += 1
            continue
        assert kind == 0x2C
        min_size = data[pos + 9]
        pos += 10
        buf = bytearray()
        while data[pos]:
            buf += data[pos + 1:pos + 1 + data[pos]]
            pos += data[pos] + 1
        pos += 1
        frames.append((pal[np.frombuffer(_unlzw(bytes(buf), min_size), np.uint8)].reshape(h, w, 3), delay))
    return frames


def _unlzw(buf: bytes, min_size: int) -> bytes:
    clear, eoi = 1 << min_size, (1 << min_size) + 1
    bits, nbits, p = int.from_bytes(buf, "little"), 8 * len(buf), 0
    size, table, prev, out = min_size + 1, [], None, bytearray()
    while p + size <= nbits:
        code = (bits >> p) & ((1 << size) - 1)
        p += size
        if code == clear:
            table, size, prev = [bytes([i]) for i in range(clear)] + [b"", b""], min_size + 1, None
            continue
        if code == eoi:
            break
        if prev is None:
            entry = table[code]
        else:
            entry = table[code] if code < len(table) else prev + prev[:1]
            assert code <= len(table)
            table.append(prev + entry[:1])
        out += entry
        prev = entry
        if len(table) == (1 << size) and size < 12:
            size += 1
    return bytes(out)


def test_gif_encoder_round_trips():
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (90, 160, 3)).astype(np.uint8),          # fills the LZW table
              np.repeat((rng.integers(0, 3, (90, 160, 1)) * 120).astype(np.uint8), 3, 2),
              np.zeros((90, 160, 3), np.uint8)]
    got = _decode_gif(demo.encode_gif(frames, fps=10))
    assert len(got) == 3
    for f, (g, delay) in zip(frames, got):
        assert delay == 10
        np.testing.assert_array_equal(g, demo.PALETTE[demo.quantize(f)])
    ramp = np.repeat(np.arange(256, dtype=np.uint8)[None, :, None], 3, 2)
    assert np.abs(demo.PALETTE[demo.quantize(ramp)].astype(int) - ramp).max() <= 4
    colours = rng.integers(0, 256, (1000, 3))
    assert np.abs(demo.PALETTE[demo.quantize(colours)].astype(int) - colours).max() <= 26


def test_contact_sheet_and_png_round_trip(tmp_path):
    tiles = [np.full((10, 16, 3), v, np.float32) for v in (0.0, 0.25, 0.5, 1.0, 0.75)]
    sheet = demo.compose_sheet(tiles, columns=3, gutter=2)
    assert sheet.shape == (2 * 10 + 3 * 2, 3 * 16 + 4 * 2, 3)
    assert sheet[2, 2 + 16 + 2, 0] == 0.25 and sheet[2 + 10 + 2, 2, 0] == 1.0
    back = sc.load_rgba(sc.save_rgba(sheet, tmp_path / "s.png"))
    np.testing.assert_allclose(back[..., :3], sheet, atol=1.5 / 255)
    assert demo.parse_resolution("64") == (64, 36) and demo.parse_resolution("97x73") == (98, 74)
    assert sc.sheet_frames(1, 288, 2) == [1, 288] and len(sc.sheet_frames(1, 288, 8)) == 8
