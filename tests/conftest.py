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
