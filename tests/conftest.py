import contextlib
import os
from pathlib import Path

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


def _set_threads():
    try:
        import torch
        torch.set_num_threads(1)
    except ImportError:
        pass


_set_threads()


@pytest.fixture(scope="module")
def open_pipe():
    """The tiny config with random weights everywhere (the default init closes every gate)."""
    import torch

    from intercmdm_core.config import InterCMDMConfig
    from intercmdm_core.pipeline import InterCMDMPipeline
    pipe = InterCMDMPipeline.from_config(InterCMDMConfig.preset("tiny"), seed=0)
    with torch.no_grad():
        for p in pipe.dit.parameters():
            p.normal_(0, 0.1)
    return pipe


@pytest.fixture
def bench_script():
    """Load a script of bench/ as a module: `bench_script("quality/compare.py")`."""
    import importlib.util

    def load(rel: str):
        path = Path(__file__).resolve().parents[1] / "bench" / rel
        spec = importlib.util.spec_from_file_location(path.stem, path)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod
    return load


@pytest.fixture
def shared_data():
    """Path to ../shared/data; tests that need it are skipped on a user's clone without it."""
    if not (SHARED_DATA / "cmu").is_dir():
        pytest.skip("../shared/data is not present (it is in CI)")
    return SHARED_DATA


@pytest.fixture(autouse=True, scope="session")
def _hermetic_user_bone_maps(tmp_path_factory):
    """A developer's own bone-map presets (~/.config/intercmdm/bone_maps) must not change results."""
    mp = pytest.MonkeyPatch()
    mp.setenv("INTERCMDM_BONE_MAPS", str(tmp_path_factory.mktemp("user_bone_maps")))
    yield
    mp.undo()


@contextlib.contextmanager
def installed_extension(tmp_path_factory, repo_name: str):
    """Build the extension zip with Blender's own tool, install it into a fresh local repository and
    enable it, as a user would; yields the add-on module, then disables it and removes the repository."""
    import subprocess
    import sys

    bpy = pytest.importorskip("bpy")
    import addon_utils
    blender_ext = Path(bpy.utils.system_resource("SCRIPTS")) / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"
    out = tmp_path_factory.mktemp("build")
    subprocess.run([sys.executable, str(blender_ext), "build", "--source-dir", str(REPO), "--output-dir",
                    str(out)], check=True, capture_output=True, timeout=300)
    zips = list(out.glob("intercmdm-*.zip"))
    assert len(zips) == 1
    repo_dir = str(tmp_path_factory.mktemp("repo"))
    bpy.ops.preferences.extension_repo_add(name=repo_name, type="LOCAL", use_custom_directory=True,
                                           custom_directory=repo_dir)
    repo = next(r for r in bpy.context.preferences.extensions.repos if r.directory == repo_dir)
    module = repo.module
    bpy.ops.extensions.package_install_files(filepath=str(zips[0]), repo=module, enable_on_install=True)
    name = f"bl_ext.{module}.intercmdm"
    assert name in bpy.context.preferences.addons, list(bpy.context.preferences.addons.keys())
    try:
        yield sys.modules[name]
    finally:
        addon_utils.disable(name)
        for i, r in enumerate(bpy.context.preferences.extensions.repos):
            if r.module == module:
                bpy.ops.preferences.extension_repo_remove(index=i, remove_files=True)
                break


@pytest.fixture(scope="session")
def install_extension():
    """`installed_extension` for the test modules (conftest is not importable by name here)."""
    return installed_extension
