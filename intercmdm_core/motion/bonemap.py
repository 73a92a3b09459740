"""Bone maps: which bone of a skeleton plays each of the 22 SMPL-style joints.

One JSON file per skeleton in ``<repo>/presets/bone_maps/<name>.json``, read by the BVH loader
(skeleton -> 22 joints) and by the Blender retargeter (22 joints -> armature)::

    {
      "name": "cmu_bvh",
      "description": "CMU 31-joint skeleton (ASF and MotionBuilder names)",
      "units_to_m": 0.056444,          # optional: metres per file unit (default 0.01, cm)
      "drop_first_frame": "auto",      # optional: true/false/"auto" -- frame 0 is a converter's T-pose
      "joints": {"pelvis": ["Hips", "hip"], "left_hip": ["LeftUpLeg", "lfemur"], ...}
    }

``joints`` maps every SMPL-22 joint name to a bone name or a list of alternatives (the first one
present wins). The joint's position is the head of the mapped bone (the BVH joint's origin).
Two *virtual* forms serve skeletons that lack a bone SMPL has:

- ``"a~b"``: the midpoint of the heads of bones ``a`` and ``b`` (a third spine joint on a rig with
  two spine bones);
- ``"a@end"``: the end of bone ``a`` (a BVH joint's End Site, a Blender bone's tail): the toe tip of a
  rig without toe bones.

``virtual_parts(entry)`` splits an entry into its bone names; a virtual entry resolves when all of its
bones are present. Other keys are allowed and kept.

Where presets are looked up (``list_bone_maps``, ``find_bone_map``, ``auto_detect`` without an
explicit ``path``): the user preset folder first, then the shipped ``presets/bone_maps``. The user
folder is ``$INTERCMDM_BONE_MAPS`` when that is set, else ``%APPDATA%\\intercmdm\\bone_maps`` on
Windows, else ``$XDG_CONFIG_HOME/intercmdm/bone_maps`` (``~/.config/intercmdm/bone_maps``); it is read
afresh on every call, so changing the variable takes effect at once. The same folder serves the
command line and the Blender add-on, so a map saved in Blender also loads BVH files of that rig.
A user preset with the same name as a shipped one shadows it (the user file is the one used);
``save_bone_map`` refuses shipped names, so that only happens with files put there by hand or with
presets shipped after the user made theirs. ``bone_map_path(name)`` says which file a name means.

Pure Python on purpose (no numpy, no torch at import): the Blender add-on imports it too.
"""
from __future__ import annotations

import json
import os
import re
import sys
from pathlib import Path

from ..resources import PRESETS_DIR
from .skeleton import JOINT_NAMES

#: the presets shipped with the project (read-only for ``save_bone_map``)
BONE_MAP_DIR = PRESETS_DIR / "bone_maps"
#: environment variable naming the user preset folder
USER_DIR_ENV = "INTERCMDM_BONE_MAPS"

_NAME_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_-]{0,63}")
_RESERVED = {"con", "prn", "aux", "nul", *(f"com{i}" for i in range(1, 10)),
             *(f"lpt{i}" for i in range(1, 10))}        # not valid file names on Windows


class BoneMapExistsError(ValueError):
    """``save_bone_map``: a user preset of that name exists and ``overwrite`` was not given."""


def user_bone_map_dir() -> Path:
    """The user preset folder (see the module docstring); it need not exist."""
    env = os.environ.get(USER_DIR_ENV, "").strip()
    if env:
        return Path(env).expanduser()
    if sys.platform == "win32" and os.environ.get("APPDATA"):
        base = Path(os.environ["APPDATA"])
    else:
        base = Path(os.environ.get("XDG_CONFIG_HOME", "").strip() or Path.home() / ".config")
    return base / "intercmdm" / "bone_maps"


def bone_map_dirs(path=None) -> list:
    """The folders searched for presets, first one winning: ``[path]`` when given, else the user
    folder then the shipped ``presets/bone_maps``."""
    if path is not None:
        return [Path(path)]
    return [user_bone_map_dir(), BONE_MAP_DIR]


def _same_dir(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve()
    except OSError:
        return False


def _dirs_text(path) -> str:
    return " and ".join(str(d) for d in bone_map_dirs(path))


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
    if "drop_first_frame" in data and data["drop_first_frame"] not in (True, False, "auto"):
        raise ValueError(f"{source}: 'drop_first_frame' must be true, false or \"auto\", got "
                         f"{data['drop_first_frame']!r}")
    for key, kind in (("units_to_m", (int, float)),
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
    """Names of the bone-map presets, sorted: those in ``path`` when given, else the user presets and
    the shipped ones together (a name in both appears once)."""
    names = set()
    for d in bone_map_dirs(path):
        if d.is_dir():
            names.update(p.stem for p in d.glob("*.json") if p.is_file())
    return sorted(names)


def bone_map_path(name: str, path=None):
    """The file the preset ``name`` is read from (a user preset shadows a shipped one), or ``None``."""
    if not isinstance(name, str) or not name or "/" in name or "\\" in name:
        return None
    for d in bone_map_dirs(path):
        f = d / f"{name}.json"
        if f.is_file():
            return f
    return None


def is_shipped_bone_map(name: str) -> bool:
    """Whether ``name`` is one of the presets shipped in ``presets/bone_maps``."""
    return isinstance(name, str) and bool(name) and (BONE_MAP_DIR / f"{name}.json").is_file()


def find_bone_map(name: str, path=None) -> dict:
    """The preset ``name`` (from ``path`` when given, else the user presets, then the shipped ones), or
    the bone-map JSON file ``name`` itself when it is a path to one. Raises ``ValueError`` listing the
    presets."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"name must be a bone-map name or path, got {name!r}")
    as_path = Path(name)
    if as_path.suffix == ".json" and as_path.is_file():
        return load_bone_map(as_path)
    f = bone_map_path(name, path)
    if f is None:
        raise ValueError(f"unknown bone map {name!r}; presets in {_dirs_text(path)}: "
                         f"{', '.join(list_bone_maps(path)) or '(none)'}")
    return load_bone_map(f)


def check_preset_name(name) -> str:
    """``name`` stripped, if it can name a preset file: 1-64 ASCII letters, digits, ``_`` or ``-``, not
    starting with ``-``. Raises ``ValueError`` saying why not."""
    if not isinstance(name, str) or not name.strip():
        raise ValueError("a bone-map preset needs a name")
    name = name.strip()
    if not _NAME_RE.fullmatch(name) or name.lower() in _RESERVED:
        raise ValueError(f"{name!r} cannot name a bone-map preset: use 1-64 letters, digits, '_' or '-' "
                         f"(no spaces, dots or slashes), e.g. 'my_rig'")
    return name


def save_bone_map(bone_map: dict, name: str, path=None, *, overwrite: bool = False) -> Path:
    """Write ``bone_map`` as the preset ``name`` and return its file.

    ``path``: the folder (default: the user preset folder, made if missing). The map is checked with
    ``validate_bone_map`` and stored with ``"name": name``; its other keys are kept. Raises
    ``ValueError`` for a name that is not a simple identifier (``check_preset_name``), an invalid map,
    a shipped preset's name or folder (shipped presets are never replaced or shadowed by a save), or a
    write that fails; and ``BoneMapExistsError`` (a ``ValueError``) when the preset exists and
    ``overwrite`` is false.
    """
    name = check_preset_name(name)
    bm = validate_bone_map(bone_map, source=f"bone map {name!r}")
    folder = user_bone_map_dir() if path is None else Path(path).expanduser()
    if _same_dir(folder, BONE_MAP_DIR):
        raise ValueError(f"{folder} holds the shipped presets; save bone maps in the user folder "
                         f"({user_bone_map_dir()}) instead")
    if is_shipped_bone_map(name):
        raise ValueError(f"{name!r} is a shipped bone-map preset and cannot be replaced; choose another "
                         f"name")
    target = folder / f"{name}.json"
    if target.exists() and not overwrite:
        raise BoneMapExistsError(f"a bone-map preset {name!r} already exists ({target}); choose another "
                                 f"name or overwrite it")
    bm["name"] = name
    bm["joints"] = {j: (alts[0] if len(alts) == 1 else alts) for j, alts in bm["joints"].items()}
    text = json.dumps(bm, indent=2, ensure_ascii=False) + "\n"
    tmp = folder / f".{name}.json.tmp"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, target)
    except OSError as e:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise ValueError(f"cannot save bone map {name!r} to {target} ({e.strerror or e})") from None
    return target


def _strip_ns(name: str) -> str:
    for sep in (":", "|"):
        if sep in name:
            name = name.rsplit(sep, 1)[1]
    return name


END_SUFFIX = "@end"


def virtual_parts(entry: str):
    """``(kind, bones)`` of a resolved or unresolved joint entry: ``("bone", [a])``, ``("mid", [a, b])``
    for ``"a~b"`` or ``("end", [a])`` for ``"a@end"`` (see the module docstring)."""
    if entry.endswith(END_SUFFIX) and len(entry) > len(END_SUFFIX):
        return "end", [entry[:-len(END_SUFFIX)]]
    if "~" in entry:
        a, _, b = entry.partition("~")
        if a and b:
            return "mid", [a, b]
    return "bone", [entry]


def _join(kind: str, bones: list) -> str:
    return {"bone": lambda: bones[0], "mid": lambda: f"{bones[0]}~{bones[1]}",
            "end": lambda: bones[0] + END_SUFFIX}[kind]()


def _match(alternatives, available: list):
    """The available bone for the first alternative present, trying every alternative by its exact
    name first, then case-insensitively, then ignoring a namespace prefix such as ``mixamorig:``.
    A virtual alternative (``a~b``, ``a@end``) matches when each of its bones does, and comes back
    with the skeleton's own spelling of them. Returns ``(bone, exact)`` or ``(None, False)``."""
    exact = set(available)
    lower, stripped = {}, {}
    for b in available:
        lower.setdefault(b.lower(), b)
        stripped.setdefault(_strip_ns(b).lower(), b)
    lookups = ((lambda n: n if n in exact else None, True),
               (lambda n: lower.get(n.lower()), False),
               (lambda n: stripped.get(_strip_ns(n).lower()), False))
    for find, is_exact in lookups:
        for alt in alternatives:
            kind, parts = virtual_parts(alt)
            found = [find(n) for n in parts]
            if all(f is not None for f in found):
                return _join(kind, found), is_exact
    return None, False


def _as_map(bone_map) -> dict:
    if isinstance(bone_map, str):
        return find_bone_map(bone_map)
    return validate_bone_map(bone_map)


def resolve_partial(bone_map, available_bone_names) -> dict:
    """``{smpl_name: bone_name or None}`` for all 22 joints (``None``: no alternative is present), as
    ``resolve`` chooses them but without failing. ``bone_map`` is a bone-map dict or a preset name."""
    bm = _as_map(bone_map)
    available = list(available_bone_names)
    return {n: _match(bm["joints"][n], available)[0] for n in JOINT_NAMES}


def resolve(bone_map, available_bone_names) -> dict:
    """``{smpl_name: bone_name}`` for all 22 joints, choosing for each joint the first alternative
    present in ``available_bone_names``. ``bone_map`` is a bone-map dict or a preset name.
    Raises ``ValueError`` naming the bone map and every joint that has no bone."""
    bm = _as_map(bone_map)
    out, missing = {}, []
    for n, bone in resolve_partial(bm, available_bone_names).items():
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
    """The preset (in ``path`` when given, else among the user and shipped presets, a user preset
    shadowing a shipped one of the same name) that fits ``bone_names`` best; on a tie the first name
    in sorted order.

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
