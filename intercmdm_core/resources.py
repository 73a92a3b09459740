"""Where the project's shipped data files are: the presets (bone maps, example timelines).

In a checkout and in the Blender extension they sit at the repository root, ``<root>/presets``, beside
``intercmdm_core/``. A wheel (``pip install .``, not editable) carries the same files inside the package
as ``intercmdm_core/presets`` (``pyproject.toml`` maps the folder there). ``PRESETS_DIR`` is the one that
exists, the package's own copy first. No third-party imports: the add-on reads this inside Blender.
"""
from __future__ import annotations

from pathlib import Path

_PACKAGE = Path(__file__).resolve().parent

#: the shipped presets folder (``bone_maps/``, ``timelines/``)
PRESETS_DIR = next((p for p in (_PACKAGE / "presets", _PACKAGE.parent / "presets") if p.is_dir()),
                   _PACKAGE.parent / "presets")
