"""The extension as a user gets it: validated and built with Blender's own tool (blender_ext.py, shipped
inside the bpy wheel), installed from the zip with `bpy.ops.extensions.package_install_files` into
`user_default`, enabled, and used. The install runs in a child process with a temporary HOME, so the
developer's Blender configuration is never touched."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import tomllib
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _blender_ext() -> Path:
    spec = __import__("importlib.util").util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("the bpy module is not installed")
    root = Path(list(spec.submodule_search_locations)[0])
    found = sorted(root.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not found:
        pytest.skip("blender_ext.py not found in the bpy wheel")
    return found[-1]


def run_ext(*args, cwd=REPO):
    return subprocess.run([sys.executable, str(_blender_ext()), *args], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    out = tmp_path_factory.mktemp("dist")
    res = run_ext("build", "--source-dir", str(REPO), "--output-dir", str(out))
    assert res.returncode == 0, res.stdout + res.stderr
    zips = list(out.glob("*.zip"))
    assert [z.name for z in zips] == ["intercmdm-0.1.0.zip"], res.stdout
    return zips[0]


def test_manifest_fields():
    m = tomllib.loads((REPO / "blender_manifest.toml").read_text())
    assert m["id"] == "intercmdm" and m["type"] == "add-on"
    assert tuple(int(x) for x in m["blender_version_min"].split(".")) >= (4, 2, 0)
    assert set(m["permissions"]) == {"files", "network"}
    assert "worker" in m["permissions"]["files"]
    excl = m["build"]["paths_exclude_pattern"]
    for pattern in ("/tests/", "/.venv/", "/bench/", "/tools/", "/.ci/", "/.git/", "/docs/images/", "__pycache__/"):
        assert pattern in excl, pattern


def test_generated_files_stay_out_of_the_zip(tmp_path):
    """What the README's commands and the add-on write (a motion npz in the root, a saved take, BVH,
    renders, a saved timeline) is not packed, wherever it lands; the shipped files still are."""
    import subprocess as sp
    src = tmp_path / "src"
    files = sp.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True).stdout.split()
    for f in files:
        if (REPO / f).is_file():
            (src / f).parent.mkdir(parents=True, exist_ok=True)
            (src / f).write_bytes((REPO / f).read_bytes())
    junk = ["motion.npz", "take.blend", "person1.bvh", "demo.mp4", "demo.gif", "sheet.png", "timeline.json",
            "intercmdm_core/observed.npy", "presets/take.fbx", "addon/scene.glb", "out/demo/demo.npz"]
    for j in junk:
        (src / j).parent.mkdir(parents=True, exist_ok=True)
        (src / j).write_bytes(b"0" * 64)
    out = tmp_path / "dist"
    out.mkdir()
    res = run_ext("build", "--source-dir", str(src), "--output-dir", str(out))
    assert res.returncode == 0, res.stdout + res.stderr
    names = set(zipfile.ZipFile(next(out.glob("*.zip"))).namelist())
    assert not [j for j in junk if j in names], sorted(set(junk) & names)
    assert {"presets/timelines/demo.json", "intercmdm_core/checkpoints/demo/config.json",
            "presets/bone_maps/rigify_rig_ik.json", "addon/control_rig.py"} <= names


def test_validate():
    res = run_ext("validate", str(REPO))
    assert res.returncode == 0, res.stdout + res.stderr
    assert "Success" in res.stdout


def test_schema_has_no_child_process_permission(tmp_path):
    """Why the manifest names the worker under "files": the schema has no key for child processes."""
    text = (REPO / "blender_manifest.toml").read_text()
    (tmp_path / "__init__.py").write_text("")
    (tmp_path / "blender_manifest.toml").write_text(
        text.replace("[permissions]", '[permissions]\nchild_processes = "Run the generation worker"'))
    res = run_ext("validate", str(tmp_path))
    assert res.returncode != 0 and "permissions" in (res.stdout + res.stderr)


def test_zip_contents(built):
    names = zipfile.ZipFile(built).namelist()
    for must in ("blender_manifest.toml", "__init__.py", "addon/__init__.py", "addon/generation.py",
                 "addon/properties.py", "addon/worker_client.py", "addon/deps.py", "addon/timeline_io.py",
                 "addon/retarget.py", "addon/mannequin.py", "intercmdm_core/worker.py",
                 "intercmdm_core/pipeline.py", "intercmdm_core/motion/bonemap.py",
                 "intercmdm_core/motion/skeleton.py", "intercmdm_core/sampling/engine.py",
                 "intercmdm_core/cli/main.py", "presets/timelines/greeting.json",
                 "presets/timelines/cmu_long.json", "presets/bone_maps/mannequin.json"):
        assert must in names, must
    for n in names:
        top = n.split("/")[0]
        assert top not in ("tests", ".venv", "bench", "tools", ".ci", ".git", "build", "dist", "runs"), n
        assert "__pycache__" not in n and not n.endswith((".pyc", ".blend1")), n
        assert not n.startswith("docs/images/"), n
    # The root __init__ only re-exports the add-on; imports inside the extension are relative.
    init = zipfile.ZipFile(built).read("__init__.py").decode()
    assert "from .addon import register, unregister" in init
    for n in names:
        if n.startswith("addon/") and n.endswith(".py"):
            src = zipfile.ZipFile(built).read(n).decode()
            for line in src.splitlines():
                if line.startswith(("import intercmdm_core", "from intercmdm_core")):
                    pytest.fail(f"{n}: absolute import at module level: {line}")


INSTALL_SCRIPT = textwrap.dedent(r"""
    import json, os, sys, time
    import bpy, addon_utils
    zip_path, out_path = sys.argv[1], sys.argv[2]
    res = {"ext_dir": bpy.utils.user_resource("EXTENSIONS")}
    r = bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
    name = "bl_ext.user_default.intercmdm"
    res["install"] = sorted(r)
    res["enabled"] = name in bpy.context.preferences.addons
    res["installed_at"] = os.path.dirname(sys.modules[name].__file__)
    cycles = []
    for _ in range(2):
        addon_utils.disable(name)
        off = hasattr(bpy.types.Scene, "intercmdm") or hasattr(bpy.types, "INTERCMDM_PT_main")
        addon_utils.enable(name)
        on = hasattr(bpy.types.Scene, "intercmdm") and hasattr(bpy.types, "INTERCMDM_PT_main")
        cycles.append([off, on])
    res["cycles"] = cycles
    ops = sys.modules[name + ".addon.generation"]
    res["worker_root"] = str(sys.modules[name + ".addon.worker_client"].EXT_ROOT)
    # Use it: two mannequins, the greeting example, a tiny model, generate to completion.
    bpy.ops.intercmdm.add_mannequins()
    bpy.ops.intercmdm.timeline_load(preset="greeting")
    p = bpy.context.scene.intercmdm
    p.checkpoint, p.steps = "builtin:tiny", 2
    for s in p.segments:
        s.seconds = 0.4
    t = time.time()
    res["generate"] = sorted(bpy.ops.intercmdm.generate())
    res["generate_s"] = round(time.time() - t, 2)
    res["frames"] = p.take.frames
    res["actions"] = sorted(a.name for a in bpy.data.actions)
    res["markers"] = sorted(m.name for m in bpy.context.scene.timeline_markers)
    res["torch_in_blender"] = sorted(m for m in sys.modules if m == "torch" or m.startswith("torch."))[:3]
    pid = ops.warm_worker_pid()
    addon_utils.disable(name)
    res["worker_stopped"] = pid is None or not os.path.exists(f"/proc/{pid}") or \
        open(f"/proc/{pid}/stat").read().split()[2] == "Z"
    json.dump(res, open(out_path, "w"))
""")


def test_install_enable_and_use_from_the_zip(built, tmp_path):
    home = tmp_path / "home"
    home.mkdir()
    env = {**os.environ, "HOME": str(home), "XDG_CONFIG_HOME": str(home / ".config")}
    env.pop("PYTHONPATH", None)            # the installed copy must find intercmdm_core on its own
    script = tmp_path / "install.py"
    script.write_text(INSTALL_SCRIPT)
    out = tmp_path / "result.json"
    proc = subprocess.run([sys.executable, str(script), str(built), str(out)], env=env, cwd=str(tmp_path),
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0 and out.is_file(), proc.stdout[-3000:] + proc.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["ext_dir"].startswith(str(home))
    assert res["install"] == ["FINISHED"] and res["enabled"]
    assert res["installed_at"].startswith(str(home)) and res["worker_root"] == res["installed_at"]
    assert res["cycles"] == [[False, True], [False, True]]
    assert res["generate"] == ["FINISHED"], proc.stdout[-2000:]
    assert res["frames"] == 36
    assert {"Take_P1", "Take_P2"} <= set(res["actions"])
    assert len(res["markers"]) == 3
    assert res["worker_stopped"]
    assert res["torch_in_blender"] == []           # torch only ever runs in the worker process
