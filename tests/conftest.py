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
