"""Helpers every operator of the panel shares: the user-facing error type, the lazy imports of the
numpy-only modules, the property accessors, bone-map resolution, checkpoints, take names, the Text
datablocks a take is stored in, action assignment and timeline markers.

No torch anywhere: the model runs in the worker process (`intercmdm_core/worker.py`, docs/WORKER.md).
"""
from __future__ import annotations

import base64
import zlib
from pathlib import Path

import bpy

from .worker_client import EXT_ROOT

TINY_CHECKPOINT = "builtin:tiny"
BUNDLED_DEMO = EXT_ROOT / "intercmdm_core" / "checkpoints" / "demo"
STATE_PREFIX = ".InterCMDM state "
JOINTS_PREFIX = ".InterCMDM joints "


class UserError(Exception):
    """A problem the user can fix; reported as one sentence, never a traceback."""


# -- helpers ------------------------------------------------------------------------------------------
def retarget_module():
    """`addon.retarget` (imported on first use: it imports numpy and mathutils)."""
    from . import retarget
    return retarget


def np_module():
    import numpy
    return numpy


def bonemap_module():
    try:
        from ..intercmdm_core.motion import bonemap
    except ImportError:  # repository root on sys.path (development)
        from intercmdm_core.motion import bonemap
    return bonemap


def bone_map_presets() -> list[str]:
    """Names of the bone-map presets: the user's (``bonemap.user_bone_map_dir()``) and the shipped ones."""
    return bonemap_module().list_bone_maps()


def props_of(context):
    return context.scene.intercmdm


def runtime(context=None):
    wm = (context or bpy.context).window_manager
    return wm.intercmdm_run


def redraw_ui() -> None:
    wm = bpy.context.window_manager
    for window in getattr(wm, "windows", []):
        screen = window.screen
        if screen is None:
            continue
        for area in screen.areas:
            if area.type in {"VIEW_3D", "STATUSBAR", "PREFERENCES", "DOPESHEET_EDITOR", "TIMELINE"}:
                area.tag_redraw()


def resolve_mapping(obj, preset: str, who: str) -> dict:
    """{joint: bone} for an armature, or a UserError that says what to do."""
    if obj is None:
        raise UserError(f"Choose an armature for {who} in the People panel")
    if obj.type != "ARMATURE":
        raise UserError(f"{who}: {obj.name!r} is a {obj.type.lower()}, not an armature")
    try:
        return retarget_module().resolve_bone_map(obj, preset or None)
    except ValueError as exc:
        raise UserError(f"{who}: {exc}. Choose a bone-map preset for it, or edit one and save it as a "
                        f"new preset") from None


def checkpoint_for_worker(path: str) -> str | None:
    """The checkpoint to send: None for the bundled demo, or an absolute path. UserError if missing."""
    path = (path or "").strip()
    if path == TINY_CHECKPOINT:
        return path
    if not path:
        if not (BUNDLED_DEMO / "model.safetensors").is_file():
            raise UserError(f"The bundled demo checkpoint is missing from this installation ({BUNDLED_DEMO}); "
                            f"set a checkpoint folder in Settings")
        return None
    p = Path(bpy.path.abspath(path)).expanduser()
    if not p.exists():
        raise UserError(f"Checkpoint not found: {p}. Pick a checkpoint folder (with model.safetensors and "
                        f"config.json) in Settings, or clear the field to use the bundled demo")
    if p.is_dir() and not (p / "model.safetensors").is_file():
        raise UserError(f"Checkpoint folder {p} has no model.safetensors")
    return str(p)


def unique_take_name(base: str) -> str:
    base = (base or "Take").strip() or "Take"
    name, i = base, 0
    while any(f"{name}_P{k}" in bpy.data.actions for k in (1, 2)):
        i += 1
        name = f"{base}.{i:03d}"
    return name


def encode_array(arr) -> str:
    np = np_module()
    arr = np.ascontiguousarray(arr, dtype=np.float32)
    header = ",".join(str(s) for s in arr.shape)
    payload = base64.encodebytes(zlib.compress(arr.tobytes(), 6)).decode("ascii")
    return f"float32 {header}\n{payload}"


def decode_array(text: str):
    np = np_module()
    head, _, payload = text.partition("\n")
    kind, _, shape = head.partition(" ")
    if kind != "float32":
        raise ValueError("unknown array encoding")
    shape = tuple(int(s) for s in shape.split(",") if s)
    data = zlib.decompress(base64.b64decode("".join(payload.split())))
    return np.frombuffer(data, dtype=np.float32).reshape(shape).copy()


def write_text(name: str, content: str):
    text = bpy.data.texts.get(name) or bpy.data.texts.new(name)
    text.clear()
    text.write(content)
    return text


def text_content(text) -> str:
    return text.as_string() if text is not None else ""


def slot_of(ad):
    return getattr(ad, "action_slot", None) if ad is not None else None


def assign_action(obj, action, slot) -> None:
    ad = obj.animation_data or obj.animation_data_create()
    ad.action = action
    if action is not None and slot is not None and hasattr(ad, "action_slot"):
        try:
            ad.action_slot = slot
        except (TypeError, RuntimeError, ReferenceError):
            pass


def add_timeline_markers(scene, frames_and_names) -> list[tuple[str, int]]:
    """Add markers that are not there yet; return the (name, frame) of those added."""
    added = []
    existing = {(m.name, m.frame) for m in scene.timeline_markers}
    for frame, name in frames_and_names:
        name = (name or "segment")[:63]
        if (name, frame) in existing:
            continue
        scene.timeline_markers.new(name, frame=int(frame))
        existing.add((name, frame))
        added.append((name, int(frame)))
    return added


def remove_timeline_markers(scene, added) -> None:
    todo = set(added)
    for m in list(scene.timeline_markers):
        key = (m.name, m.frame)
        if key in todo:
            scene.timeline_markers.remove(m)
            todo.discard(key)
