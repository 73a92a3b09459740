"""The bone-map editor: fill the editor list from a preset (or the detected one), check it against the
armature's bones and save it as a user preset (`intercmdm_core.motion.bonemap.save_bone_map`)."""
from __future__ import annotations

import re

import bpy
from bpy.props import BoolProperty, EnumProperty, StringProperty
from bpy.types import Operator

from .common import UserError, bonemap_module, props_of

# -- bone-map editor -------------------------------------------------------------------------------------
WHO_LABELS = {"person1": "Person 1", "person2": "Person 2", "observed": "the observed armature"}
_WHO_ENUM = [("person1", "Person 1", ""), ("person2", "Person 2", ""), ("observed", "Observed", "")]


def _armature_of(props, who: str):
    label = WHO_LABELS[who]
    obj = getattr(props, who)
    if obj is None:
        if who == "observed":
            raise UserError("Choose the observed armature in the Reaction Mode panel first")
        raise UserError(f"Choose an armature for {label} in the People panel first")
    if obj.type != "ARMATURE":
        raise UserError(f"{label[0].upper() + label[1:]}: {obj.name!r} is a {obj.type.lower()}, not an "
                        f"armature")
    return obj


def bone_map_for_editing(obj, preset: str) -> tuple[str, dict]:
    """``(base, {joint: bone or ""})``: the mapping ``preset`` gives ``obj`` (empty preset: the
    auto-detected one; ``base`` is the preset used, "" when none matched), joints without a bone left
    empty. UserError for an unknown preset."""
    bm = bonemap_module()
    names = [b.name for b in obj.data.bones]
    if preset:
        base = preset
    else:
        base, _score = bm.auto_detect(names)
    if not base:
        return "", {j: "" for j in bm.JOINT_NAMES}
    try:
        partial = bm.resolve_partial(base, names)
    except ValueError as exc:
        raise UserError(f"{exc}. Clear the Bone map field to start from the auto-detected map") from None
    return base, {j: (b or "") for j, b in partial.items()}


def bone_map_from_editor(props) -> tuple[object, dict]:
    """``(armature, bone-map dict)`` from the editor list, checked against the armature's bones.
    UserError naming every joint without a bone and every bone that does not exist."""
    obj = props.bone_map_edit_object
    if len(props.bone_map_edit) == 0:
        raise UserError("Nothing to save: press Edit (the pencil next to a Bone map field) first")
    if obj is None or obj.type != "ARMATURE" or obj.name not in bpy.data.objects:
        raise UserError("The armature of the edited bone map is gone; edit the bone map again")
    joint_names = bonemap_module().JOINT_NAMES
    entries = {e.joint: e.bone for e in props.bone_map_edit}
    unknown = [j for j in entries if j not in joint_names]
    if unknown:
        raise UserError(f"The edited bone map has unknown joint(s) {', '.join(unknown)}; edit the bone map "
                        f"again")
    missing = [j for j in joint_names if not entries.get(j)]
    if missing:
        raise UserError(f"Pick a bone for {len(missing)} joint(s) first: {', '.join(missing)}")
    bones = obj.data.bones
    absent = [f"{j} -> {entries[j]!r}" for j in joint_names if entries[j] not in bones]
    if absent:
        raise UserError(f"Armature {obj.name!r} has no bone(s) {', '.join(absent)}; pick existing bones")
    data = {"description": f"Made in Blender for armature {obj.name!r}"
            + (f" from preset {props.bone_map_edit_base!r}" if props.bone_map_edit_base else ""),
            "joints": {j: entries[j] for j in joint_names}}
    base = props.bone_map_edit_base
    if base:                     # keep what the BVH loader needs from the preset it started from
        try:
            src = bonemap_module().find_bone_map(base)
        except ValueError:
            src = {}
        for key in ("units_to_m", "drop_first_frame"):
            if key in src:
                data[key] = src[key]
    return obj, data


def suggest_preset_name(obj_name: str) -> str:
    """A preset name made from an object's name: 'Rig.001' -> 'rig_001' (letters, digits, '_', '-')."""
    name = re.sub(r"[^A-Za-z0-9_-]+", "_", obj_name).strip("_-")[:64].lower()
    return name or "my_rig"


def _shared_bones(joints: dict) -> list[str]:
    by_bone: dict[str, list] = {}
    for j, b in joints.items():
        by_bone.setdefault(b, []).append(j)
    return [f"{b!r} ({', '.join(js)})" for b, js in by_bone.items() if len(js) > 1]


class INTERCMDM_OT_bone_map_edit(Operator):
    """Edit the bone map of this armature: fill the bone-map list below from its preset (or the detected
    one); joints without a bone stay empty and are highlighted"""
    bl_idname = "intercmdm.bone_map_edit"
    bl_label = "Edit Bone Map"
    bl_options = {"REGISTER", "UNDO"}

    who: EnumProperty(name="Armature", items=_WHO_ENUM,
                      default="person1", description="Whose bone map to edit")

    def execute(self, context):
        props = props_of(context)
        label = WHO_LABELS[self.who]
        try:
            obj = _armature_of(props, self.who)
            preset = getattr(props, f"{self.who}_map").strip()
            base, mapping = bone_map_for_editing(obj, preset)
        except UserError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        props.bone_map_edit.clear()
        for j, bone in mapping.items():
            item = props.bone_map_edit.add()
            item.name, item.joint, item.bone = j, j, bone       # name: the list's filter matches joints
        props.bone_map_edit_who = self.who
        props.bone_map_edit_object = obj
        props.bone_map_edit_base = base
        missing = [j for j, b in mapping.items() if not b]
        props.bone_map_edit_index = list(mapping).index(missing[0]) if missing else 0
        origin = (f"preset {base!r}" if preset else f"detected preset {base!r}") if base else \
            "an empty map (no preset matches its bones)"
        msg = f"Editing the bone map of {label} ({obj.name!r}) from {origin}: " \
              f"{len(mapping) - len(missing)} of {len(mapping)} joints have a bone"
        if missing:
            self.report({"WARNING"}, f"{msg}; pick bones for {', '.join(missing)}")
        else:
            self.report({"INFO"}, msg)
        return {"FINISHED"}


class INTERCMDM_OT_bone_map_save(Operator):
    """Save the edited bone map as a new preset (in the user preset folder) and use it for this armature"""
    bl_idname = "intercmdm.bone_map_save"
    bl_label = "Save Bone Map as Preset"
    bl_options = {"REGISTER", "UNDO"}

    name: StringProperty(name="Name", default="", options={"SKIP_SAVE"},
                         description="Name of the new preset: letters, digits, '_' or '-' (e.g. my_rig)")
    overwrite: BoolProperty(name="Overwrite", default=False, options={"SKIP_SAVE"},
                            description="Replace a user preset of the same name (shipped presets are never "
                            "replaced)")

    @classmethod
    def poll(cls, context):
        return len(context.scene.intercmdm.bone_map_edit) > 0

    def invoke(self, context, event):
        props = props_of(context)
        if not self.name.strip() and props.bone_map_edit_object is not None:
            self.name = suggest_preset_name(props.bone_map_edit_object.name)
        return context.window_manager.invoke_props_dialog(self)

    def draw(self, context):
        layout = self.layout
        layout.prop(self, "name")
        layout.prop(self, "overwrite")
        layout.label(text=f"Into {bonemap_module().user_bone_map_dir()}", icon="FILE_FOLDER")

    def execute(self, context):
        props = props_of(context)
        bm = bonemap_module()
        name = self.name.strip()
        who, label = props.bone_map_edit_who, WHO_LABELS[props.bone_map_edit_who]
        try:
            if not name:
                raise UserError("Give the new bone-map preset a name (letters, digits, '_' or '-')")
            obj, data = bone_map_from_editor(props)
            path = bm.save_bone_map(data, name, overwrite=self.overwrite)
        except UserError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        except bm.BoneMapExistsError as exc:
            self.report({"ERROR"}, f"Cannot save the bone map: {exc} (tick Overwrite)")
            return {"CANCELLED"}
        except ValueError as exc:
            self.report({"ERROR"}, f"Cannot save the bone map: {exc}")
            return {"CANCELLED"}
        props.bone_map_edit_base = name
        msg = f"Saved bone map {name!r} to {path}"
        if getattr(props, who) == obj:
            setattr(props, f"{who}_map", name)
            msg += f"; {label} ({obj.name!r}) now uses it"
        else:
            msg += f"; {label} is no longer {obj.name!r}, so its Bone map field was left as it was"
        shared = _shared_bones(data["joints"])
        if shared:
            self.report({"WARNING"}, f"{msg}. Note: one bone plays several joints: {'; '.join(shared)}")
        else:
            self.report({"INFO"}, msg)
        return {"FINISHED"}


class INTERCMDM_OT_bone_map_discard(Operator):
    """Close the bone-map editor without saving"""
    bl_idname = "intercmdm.bone_map_discard"
    bl_label = "Discard Bone Map Edit"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        props = props_of(context)
        props.bone_map_edit.clear()
        props.bone_map_edit_index = 0
        props.bone_map_edit_object = None
        props.bone_map_edit_base = ""
        return {"FINISHED"}


classes = (INTERCMDM_OT_bone_map_edit, INTERCMDM_OT_bone_map_save, INTERCMDM_OT_bone_map_discard)
