"""The core as `pip install .` (not editable) gives it: a wheel built by setuptools from pyproject.toml
carries every subpackage and the shipped presets (bone maps, example timelines), and the installed
package finds them (intercmdm_core/resources.py) without the repository beside it."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    pytest.importorskip("setuptools")
    src = tmp_path_factory.mktemp("src")
    # a copy of what the build reads (the checkout may hold a .venv and runs/ that setuptools need not see)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for name in ("intercmdm_core", "presets"):
        shutil.copytree(REPO / name, src / name, ignore=ignore)
    out = tmp_path_factory.mktemp("wheel")
    res = subprocess.run([sys.executable, "-c", f"from setuptools import build_meta; print(build_meta.build_wheel({str(out)!r}))"],
                         cwd=src, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    return out / res.stdout.strip().splitlines()[-1]


def test_wheel_carries_every_subpackage_and_the_presets(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    packages = sorted(p.parent.relative_to(REPO).as_posix() for p in (REPO / "intercmdm_core").rglob("__init__.py")
                      if "__pycache__" not in p.parts)
    missing = [p for p in packages if f"{p}/__init__.py" not in names]
    assert not missing, f"pyproject.toml [tool.setuptools] packages lacks {missing}"
    for kind in ("bone_maps", "timelines"):
        shipped = sorted(p.name for p in (REPO / "presets" / kind).glob("*.json"))
        assert shipped
        assert all(f"intercmdm_core/presets/{kind}/{n}" in names for n in shipped), kind
    assert "intercmdm_core/checkpoints/demo/model.safetensors" in names


def test_installed_wheel_finds_its_presets(wheel, tmp_path):
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    code = textwrap.dedent("""
        import json, sys
        sys.path.insert(0, sys.argv[1])
        import intercmdm_core
        from intercmdm_core.motion import bonemap
        from intercmdm_core.cli import demo
        print(json.dumps({"package": intercmdm_core.__file__, "bone_maps": str(bonemap.BONE_MAP_DIR),
                          "names": bonemap.list_bone_maps(path=bonemap.BONE_MAP_DIR),
                          "timeline": str(demo.DEFAULT_TIMELINE), "timeline_exists": demo.DEFAULT_TIMELINE.is_file()}))
    """)
    # run from an empty folder so that nothing of the checkout is importable by accident
    res = subprocess.run([sys.executable, "-c", code, str(site)], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    got = json.loads(res.stdout.strip().splitlines()[-1])
    assert got["package"].startswith(str(site))
    assert got["bone_maps"] == str(site / "intercmdm_core" / "presets" / "bone_maps")
    assert "cmu_bvh" in got["names"] and "mixamo" in got["names"]
    assert got["timeline_exists"] and got["timeline"].startswith(str(site))
