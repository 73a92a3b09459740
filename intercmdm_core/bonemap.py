"""Bone maps: which bone of a skeleton plays each of the 22 SMPL-style joints.

One JSON file per skeleton in ``<repo>/presets/bone_maps/<name>.json``, read by the BVH loader
(skeleton -> 22 joints) and by the Blender retargeter (22 joints -> armature)::

    {
      "name": "cmu_bvh",
      "description": "CMU 31-joint skeleton (ASF and MotionBuilder names)",
      "units_to_m": 0.056444,          # optional: metres per file unit (default 0.01, cm)
      "drop_first_frame": false,       # optional: the first frame is a converter's T-pose
      "joints": {"pelvis": ["Hips", "hip"], "left_hip": ["LeftUpLeg", "lfemur"], ...}
    }

``joints`` maps every SMPL-22 joint name to a bone name or a list of alternatives (the first one
present wins). The joint's position is the head of the mapped bone (the BVH joint's origin).
Other keys are allowed and kept.

Pure Python on purpose (no numpy, no torch at import): the Blender add-on imports it too.
"""
from __future__ import annotations

import json
from pathlib import Path

from .skeleton import JOINT_NAMES

BONE_MAP_DIR = Path(__file__).resolve().parents[1] / "presets" / "bone_maps"


def _dir(path) -> Path:
    return BONE_MAP_DIR if path is None else Path(path)


def validate_bone_map(data, source: str = "<bone map>") -> dict:
    """Check a bone-map dict and return a copy whose ``joints`` values are all lists of names.

    Raises ``ValueError`` naming ``source`` and the offending key: not a dict, no ``joints`` dict, a
    missing or unknown SMPL joint, or an entry that is not a non-empty string / list of strings.
    """
    if not isinstance(data, dict):
        raise ValueError(f"{source}: a bone map must be a JSON object, got {type(data).__name__}")
    joints = data.get("joints")
    if not isinstance(joints, dict):
        raise ValueError(f"{source}: a bone map needs a 'joints' object mapping SMPL-22 names to "
                         f"bone names")
    missing = [n for n in JOINT_NAMES if n not in joints]
    if missing:
        raise ValueError(f"{source}: 'joints' lacks {', '.join(missing)}")
    unknown = [n for n in joints if n not in JOINT_NAMES]
    if unknown:
        raise ValueError(f"{source}: 'joints' has unknown SMPL joint names {', '.join(unknown)}")
    out_joints = {}
    for n in JOINT_NAMES:
        v = joints[n]
        alts = [v] if isinstance(v, str) else v
        if (not isinstance(alts, (list, tuple)) or not alts
                or not all(isinstance(a, str) and a for a in alts)):
            raise ValueError(f"{source}: joints.{n} must be a bone name or a non-empty list of "
                             f"bone names, got {v!r}")
        out_joints[n] = list(alts)
    for key, kind in (("units_to_m", (int, float)), ("drop_first_frame", bool),
                      ("name", str), ("description", str)):
        if key in data and not isinstance(data[key], kind):
            raise ValueError(f"{source}: '{key}' has the wrong type ({type(data[key]).__name__})")
    if "units_to_m" in data and not data["units_to_m"] > 0:
        raise ValueError(f"{source}: 'units_to_m' must be positive, got {data['units_to_m']}")
    out = dict(data)
    out["joints"] = out_joints
    return out


def load_bone_map(path) -> dict:
    """Read and validate the bone-map JSON file at ``path``; ``name`` defaults to the file stem."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except OSError as e:
        raise ValueError(f"{p}: cannot read bone map ({e.strerror or e})") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{p}: invalid JSON in bone map ({e})") from None
    bm = validate_bone_map(data, source=str(p))
    bm.setdefault("name", p.stem)
    return bm


def list_bone_maps(path=None) -> list:
    """Names of the bone-map presets in ``path`` (default ``presets/bone_maps``), sorted."""
    d = _dir(path)
    return sorted(p.stem for p in d.glob("*.json")) if d.is_dir() else []


def find_bone_map(name: str, path=None) -> dict:
    """The preset ``name`` from ``path`` (default ``presets/bone_maps``), or the bone-map JSON file
    ``name`` itself when it is a path to one. Raises ``ValueError`` listing the presets."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"name must be a bone-map name or path, got {name!r}")
    as_path = Path(name)
    if as_path.suffix == ".json" and as_path.is_file():
        return load_bone_map(as_path)
    f = _dir(path) / f"{name}.json"
    if not f.is_file():
        raise ValueError(f"unknown bone map {name!r}; presets in {_dir(path)}: "
                         f"{', '.join(list_bone_maps(path)) or '(none)'}")
    return load_bone_map(f)


def _strip_ns(name: str) -> str:
    for sep in (":", "|"):
        if sep in name:
            name = name.rsplit(sep, 1)[1]
    return name


def _match(alternatives, available: list):
    """The available bone for the first alternative present, trying every alternative by its exact
    name first, then case-insensitively, then ignoring a namespace prefix such as ``mixamorig:``.
    Returns ``(bone, exact)`` or ``(None, False)``."""
    exact = set(available)
    lower, stripped = {}, {}
    for b in available:
        lower.setdefault(b.lower(), b)
        stripped.setdefault(_strip_ns(b).lower(), b)
    for alt in alternatives:
        if alt in exact:
            return alt, True
    for alt in alternatives:
        if alt.lower() in lower:
            return lower[alt.lower()], False
    for alt in alternatives:
        if _strip_ns(alt).lower() in stripped:
            return stripped[_strip_ns(alt).lower()], False
    return None, False


def _as_map(bone_map) -> dict:
    if isinstance(bone_map, str):
        return find_bone_map(bone_map)
    return validate_bone_map(bone_map)


def resolve(bone_map, available_bone_names) -> dict:
    """``{smpl_name: bone_name}`` for all 22 joints, choosing for each joint the first alternative
    present in ``available_bone_names``. ``bone_map`` is a bone-map dict or a preset name.
    Raises ``ValueError`` naming the bone map and every joint that has no bone."""
    bm = _as_map(bone_map)
    available = list(available_bone_names)
    out, missing = {}, []
    for n in JOINT_NAMES:
        bone, _ = _match(bm["joints"][n], available)
        if bone is None:
            missing.append(f"{n} ({' / '.join(bm['joints'][n])})")
        else:
            out[n] = bone
    if missing:
        raise ValueError(f"bone map {bm.get('name', '?')!r}: no bone for {len(missing)} joint(s): "
                         f"{', '.join(missing)}")
    return out


def match_score(bone_map, available_bone_names) -> float:
    """How well a bone map fits a skeleton: the fraction of the 22 joints it can resolve, with
    inexact (case or namespace) matches counting 0.99. 1.0 = every joint by its exact name."""
    bm = _as_map(bone_map)
    available = list(available_bone_names)
    total = 0.0
    for n in JOINT_NAMES:
        bone, exact = _match(bm["joints"][n], available)
        if bone is not None:
            total += 1.0 if exact else 0.99
    return total / len(JOINT_NAMES)


def auto_detect(bone_names, path=None):
    """The preset in ``path`` (default ``presets/bone_maps``) that fits ``bone_names`` best.

    Returns ``(name, score)`` with ``score`` from ``match_score``; ``(None, 0.0)`` when no preset
    resolves any joint. A score below 1 means some joints are missing (``resolve`` will say which).
    Unreadable preset files are skipped.
    """
    names = list(bone_names)
    best, best_score = None, 0.0
    for preset in list_bone_maps(path):
        try:
            bm = find_bone_map(preset, path)
        except ValueError:
            continue
        s = match_score(bm, names)
        if s > best_score:
            best, best_score = preset, s
    return best, best_score
