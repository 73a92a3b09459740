"""InterCMDM add-on: registration and UI (3D Viewport sidebar, tab "InterCMDM").

Like Blender's io_anim_bvh: the UI and the registration are here, the logic in plain modules: the
operators by concern (`generation`: Generate / Extend / Cancel and the job behind them; `ops_timeline`,
`ops_bonemap`, `ops_io`, `ops_deps`; `common`: what they share) and `timeline_io`, `deps`,
`worker_client`, `retarget`, `mannequin`. Nothing here imports torch; generation runs in a worker
process.
"""
from __future__ import annotations

import bpy
from bpy.app.handlers import persistent
from bpy.types import Menu, Panel, UIList

from . import deps, generation, ops_bonemap, ops_deps, ops_io, ops_timeline, properties, timeline_io

MASK_ICONS = {"simultaneous": "LINKED", "reactive": "FORWARD", "leader_follower": "TRACKING",
              "independent": "UNLINKED"}
MASK_SHORT = {"simultaneous": "Sim", "reactive": "React", "leader_follower": "Lead", "independent": "Indep"}


# -- helpers -------------------------------------------------------------------------------------------
def _python_problem(context) -> str:
    """Why no worker can start, in one sentence, or "" (cheap checks only: safe while drawing)."""
    try:
        res = deps.resolve(deps.preferences(context))
    except Exception as exc:  # noqa: BLE001 - drawing must never raise
        return f"Cannot check the Python for the worker: {exc}"
    return "" if res.ok else res.message


def _wrap(layout, text: str, width: int = 40, icon: str = "NONE") -> None:
    words, line, first = text.split(), "", True
    col = layout.column(align=True)
    for w in words:
        if line and len(line) + 1 + len(w) > width:
            col.label(text=line, icon=icon if first else "BLANK1")
            line, first = w, False
        else:
            line = f"{line} {w}".strip()
    if line:
        col.label(text=line, icon=icon if first else "BLANK1")


def _progress(layout, factor: float, text: str) -> None:
    if hasattr(layout, "progress"):
        layout.progress(factor=factor, type="BAR", text=text)
    else:
        layout.label(text=f"{text} ({int(factor * 100)}%)")


# -- the list of segments ------------------------------------------------------------------------------
def _own_captions(item) -> bool:
    """Whether a segment gives either person a caption of its own."""
    return bool(item.text1.strip() or item.text2.strip())


def _caption_field(layout, item, name: str, text: str, placeholder: str) -> None:
    try:                                  # `placeholder` is a newer UILayout.prop argument
        layout.prop(item, name, text=text, placeholder=placeholder)
    except TypeError:
        layout.prop(item, name, text=text)


class INTERCMDM_UL_segments(UIList):
    bl_idname = "INTERCMDM_UL_segments"

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index=0, flt_flag=0):
        take = data.take
        done = take.valid and index < take.segments_done
        row = layout.row(align=True)
        row.label(text="", icon="CHECKMARK" if done else MASK_ICONS.get(item.mask, "DOT"))
        sub = row.row(align=True)
        own = _own_captions(item)
        sub.alert = timeline_io.check_segment(index, timeline_io.item_to_dict(item)) is not None
        if item.text.strip() or not own:
            sub.prop(item, "text", text="", emboss=False)
        else:
            sub.label(text=timeline_io.segment_label(timeline_io.item_to_dict(item)))
        if own:
            row.label(text="", icon="COMMUNITY")           # this segment gives a person a caption of its own
        row.prop(item, "seconds", text="")
        row.label(text=MASK_SHORT.get(item.mask, item.mask))
        if item.mask == "leader_follower":
            row.label(text=f"\u0394{item.delta}")
        if item.mask in ("reactive", "leader_follower"):
            row.label(text=f"R{item.reactor}")


class INTERCMDM_UL_bone_map(UIList):
    """The bone-map editor: one row per SMPL joint, its bone picked from the armature's bones."""
    bl_idname = "INTERCMDM_UL_bone_map"

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index=0, flt_flag=0):
        obj = data.bone_map_edit_object
        arm = obj.data if obj is not None and obj.type == "ARMATURE" else None
        ok = bool(item.bone) and arm is not None and item.bone in arm.bones
        split = layout.split(factor=0.42)
        split.label(text=item.joint, icon="BONE_DATA" if ok else "ERROR")
        sub = split.row(align=True)
        sub.alert = not ok
        if arm is not None:
            sub.prop_search(item, "bone", arm, "bones", text="")
        else:
            sub.prop(item, "bone", text="")


def _bone_map_row(layout, props, who: str) -> None:
    """The Bone map field of an armature, with the button that opens it in the bone-map editor."""
    row = layout.row(align=True)
    row.prop(props, f"{who}_map", text="Bone map", icon="BONE_DATA")
    editing = len(props.bone_map_edit) > 0 and props.bone_map_edit_who == who
    row.operator("intercmdm.bone_map_edit", text="", icon="GREASEPENCIL", depress=editing).who = who


class INTERCMDM_MT_timeline_presets(Menu):
    bl_idname = "INTERCMDM_MT_timeline_presets"
    bl_label = "Example Timelines"

    def draw(self, context):
        layout = self.layout
        items = timeline_io.presets()
        if not items:
            layout.label(text="No example timelines shipped")
        for label, path in items:
            op = layout.operator("intercmdm.timeline_load", text=label)
            op.preset = path.stem


# -- panels --------------------------------------------------------------------------------------------
class _Base:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "InterCMDM"


class INTERCMDM_PT_main(_Base, Panel):
    bl_idname = "INTERCMDM_PT_main"
    bl_label = "InterCMDM"

    def draw(self, context):
        layout = self.layout
        props = context.scene.intercmdm
        rt = context.window_manager.intercmdm_run
        problem = _python_problem(context)
        if problem:
            box = layout.box()
            box.alert = True
            _wrap(box, problem, icon="ERROR")
            row = box.row(align=True)
            row.operator("preferences.addon_show", text="Open Preferences", icon="PREFERENCES").module = \
                deps.ADDON_PACKAGE
            row.operator("intercmdm.install_dependencies", icon="IMPORT")
        job = generation.current_job()
        if job is not None and not job.finished:
            col = layout.column(align=True)
            what = "Extending" if job.plan.kind == "extend" else "Generating"
            _progress(col, job.progress, f"{what} {job.plan.take}: {job.status}")
            row = col.row(align=True)
            row.enabled = not job.cancelling
            row.operator("intercmdm.cancel", text="Cancelling..." if job.cancelling else "Cancel", icon="CANCEL")
        else:
            row = layout.row(align=True)
            row.scale_y = 1.4
            row.enabled = not problem
            row.operator("intercmdm.generate", icon="PLAY")
            sub = row.row(align=True)
            take = props.take
            sub.enabled = take.valid and len(props.segments) > take.segments_done
            sub.operator("intercmdm.extend", icon="TRACKING_FORWARDS")
        if rt.last_message and (job is None or job.finished):
            box = layout.box()
            box.alert = not rt.last_ok
            _wrap(box, rt.last_message, icon="INFO" if rt.last_ok else "ERROR")
        take = props.take
        if take.valid:
            layout.label(text=f"Take {take.name}: {take.frames / timeline_io.FPS:.2f} s from frame "
                              f"{take.start_frame} at {take.fps:g} fps, {take.segments_done} segments", icon="ACTION")
            if take.start_variant > 0:
                layout.label(text=f"Start: draw {take.start_variant + 1} of its first segment (the seed's own "
                                  "put one body inside the other)", icon="INFO")
        warnings = [w for w in take.warnings.splitlines() if w.strip()] if take.name else []
        if warnings:
            box = layout.box()
            box.label(text=f"{len(warnings)} warning(s) about take {take.name}", icon="ERROR")
            for w in warnings[:6]:
                _wrap(box, w, icon="DOT")
            if len(warnings) > 6:
                box.label(text=f"... and {len(warnings) - 6} more (scene.intercmdm.take.warnings)")


class INTERCMDM_PT_people(_Base, Panel):
    bl_idname = "INTERCMDM_PT_people"
    bl_label = "People"
    bl_parent_id = "INTERCMDM_PT_main"

    def draw(self, context):
        layout = self.layout
        props = context.scene.intercmdm
        for p in (1, 2):
            col = layout.column(align=True)
            col.prop(props, f"person{p}", icon="ARMATURE_DATA")
            if getattr(props, f"person{p}") is not None:
                _bone_map_row(col, props, f"person{p}")
        if props.person1 is not None and props.person1 == props.person2:
            layout.label(text="Choose two different armatures", icon="ERROR")
        layout.operator("intercmdm.add_mannequins", icon="OUTLINER_OB_ARMATURE")


class INTERCMDM_PT_bone_map(_Base, Panel):
    """The bone-map editor (shown while a bone map is being edited): fix a joint the detection missed,
    then save the map as a preset."""
    bl_idname = "INTERCMDM_PT_bone_map"
    bl_label = "Bone Map Editor"
    bl_parent_id = "INTERCMDM_PT_people"

    @classmethod
    def poll(cls, context):
        props = getattr(context.scene, "intercmdm", None)
        return props is not None and len(props.bone_map_edit) > 0

    def draw(self, context):
        layout = self.layout
        props = context.scene.intercmdm
        items = props.bone_map_edit
        if len(items) == 0:
            layout.label(text="Press the pencil next to a Bone map to edit it", icon="INFO")
            return
        obj = props.bone_map_edit_object
        who = dict((i[0], i[1]) for i in properties.WHO_ITEMS)[props.bone_map_edit_who]
        layout.label(text=f"{who}: {obj.name if obj is not None else '(armature deleted)'}",
                     icon="ARMATURE_DATA" if obj is not None else "ERROR")
        base = props.bone_map_edit_base
        layout.label(text=f"From preset {base}" if base else "No preset matched: pick every bone", icon="PRESET")
        layout.template_list("INTERCMDM_UL_bone_map", "", props, "bone_map_edit", props, "bone_map_edit_index",
                             rows=8)
        bones = obj.data.bones if obj is not None and obj.type == "ARMATURE" else None
        bad = [e.joint for e in items if not e.bone or bones is None or e.bone not in bones]
        if bad:
            box = layout.box()
            box.alert = True
            _wrap(box, f"{len(bad)} joint(s) need a bone: {', '.join(bad)}", icon="ERROR")
        row = layout.row(align=True)
        row.operator("intercmdm.bone_map_save", text="Save as Preset", icon="FILE_TICK")
        row.operator("intercmdm.bone_map_discard", text="", icon="X")


class INTERCMDM_PT_timeline(_Base, Panel):
    bl_idname = "INTERCMDM_PT_timeline"
    bl_label = "Timeline"
    bl_parent_id = "INTERCMDM_PT_main"

    def draw(self, context):
        layout = self.layout
        props = context.scene.intercmdm
        row = layout.row()
        row.template_list("INTERCMDM_UL_segments", "", props, "segments", props, "segment_index", rows=4)
        col = row.column(align=True)
        col.operator("intercmdm.segment_add", text="", icon="ADD")
        col.operator("intercmdm.segment_remove", text="", icon="REMOVE")
        col.operator("intercmdm.segment_duplicate", text="", icon="DUPLICATE")
        col.separator()
        col.operator("intercmdm.segment_move", text="", icon="TRIA_UP").direction = "UP"
        col.operator("intercmdm.segment_move", text="", icon="TRIA_DOWN").direction = "DOWN"

        segs = props.segments
        if 0 <= props.segment_index < len(segs):
            item = segs[props.segment_index]
            box = layout.box()
            both_own = bool(item.text1.strip() and item.text2.strip())
            _caption_field(box, item, "text", "", "optional: both people have their own" if both_own
                           else "what the two people do")
            col = box.column(align=True)
            _caption_field(col, item, "text1", "Person 1", "uses the caption")
            _caption_field(col, item, "text2", "Person 2", "uses the caption")
            row = box.row(align=True)
            row.prop(item, "seconds")
            row.label(text=f"= {item.frames} frames")
            box.prop(item, "mask")
            if item.mask == "leader_follower":
                row = box.row(align=True)
                row.prop(item, "delta")
                row.label(text=f"= {timeline_io.delta_frames(item.delta)} frames = "
                               f"{timeline_io.delta_seconds(item.delta):.2f} s")
            if item.mask in ("reactive", "leader_follower"):
                box.prop(item, "reactor", text="Reactor" if item.mask == "reactive" else "Follower")
            if item.mask == "reactive":
                box.prop(item, "one_way")
        total = timeline_io.total_frames([s for s in segs if s.seconds > 0])
        layout.label(text=f"{len(segs)} segments, {total} frames ({total / timeline_io.FPS:.1f} s)")
        row = layout.row(align=True)
        row.operator("intercmdm.timeline_load", text="Load", icon="FILEBROWSER").preset = ""
        row.operator("intercmdm.timeline_save", text="Save", icon="FILE_TICK")
        row.menu("INTERCMDM_MT_timeline_presets", text="Examples", icon="PRESET")


class INTERCMDM_PT_reaction(_Base, Panel):
    bl_idname = "INTERCMDM_PT_reaction"
    bl_label = "Reaction Mode"
    bl_parent_id = "INTERCMDM_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        props = context.scene.intercmdm
        layout.prop(props, "observed", icon="ARMATURE_DATA")
        if props.observed is not None:
            _bone_map_row(layout, props, "observed")
            if len(props.bone_map_edit) and props.bone_map_edit_who == "observed":
                layout.label(text="Its bone map is open in People > Bone Map Editor", icon="INFO")
            layout.prop(props, "observed_person", expand=True)
            layout.prop(props, "observed_scale")
            q = 3 - int(props.observed_person)
            tgt = getattr(props, f"person{q}")
            layout.label(text=f"Generates Person {q}: {tgt.name if tgt else '(choose in People)'}",
                         icon="INFO")
        else:
            layout.label(text="Pick an animated armature to generate only the other person")


class INTERCMDM_PT_settings(_Base, Panel):
    bl_idname = "INTERCMDM_PT_settings"
    bl_label = "Settings"
    bl_parent_id = "INTERCMDM_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        props = context.scene.intercmdm
        layout.prop(props, "steps")
        layout.prop(props, "cfg_scale")
        row = layout.row(align=True, heading="Seed")
        sub = row.row(align=True)
        sub.enabled = not props.random_seed
        sub.prop(props, "seed", text="")
        row.prop(props, "random_seed", toggle=True)
        layout.prop(props, "start_candidates")
        layout.prop(props, "checkpoint")
        if not props.checkpoint:
            layout.label(text="Empty: the bundled demo checkpoint", icon="INFO")
        layout.prop(props, "start_frame")
        layout.prop(props, "take_name")
        col = layout.column(heading="Options")
        col.prop(props, "cleanup")
        col.prop(props, "live_preview")
        col.prop(props, "keep_partial")
        col.prop(props, "set_frame_range")
        col.prop(props, "add_markers")


class INTERCMDM_PT_export(_Base, Panel):
    bl_idname = "INTERCMDM_PT_export"
    bl_label = "Export"
    bl_parent_id = "INTERCMDM_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        row = layout.row(align=True)
        for p in (1, 2):
            row.operator("intercmdm.export_bvh", text=f"BVH Person {p}", icon="EXPORT").person = p
        layout.operator("intercmdm.apply_motion", text="Apply Motion npz...", icon="IMPORT")
        layout.label(text="FBX / glTF: File > Export (Blender's exporters)")


# -- preferences and status bar ------------------------------------------------------------------------
def draw_preferences(prefs, context) -> None:
    layout = prefs.layout
    rt = context.window_manager.intercmdm_run
    layout.prop(prefs, "interpreter")
    if prefs.interpreter in ("AUTO", "CUSTOM"):
        layout.prop(prefs, "python_path")
    row = layout.row(align=True)
    row.prop(prefs, "device")
    row.prop(prefs, "threads")
    layout.prop(prefs, "keep_worker")
    res = deps.resolve(prefs)
    box = layout.box()
    if res.ok:
        info = deps.cached_probe(res.interpreter)
        text = f"Worker Python: {res.interpreter.label} ({res.interpreter.python})"
        box.label(text=text, icon="CHECKMARK")
        if info is not None:
            box.label(text=deps.probe_summary(info), icon="CHECKMARK" if info.get("ok") else "ERROR")
    else:
        box.alert = True
        _wrap(box, res.message, width=90, icon="ERROR")
    if rt.python_status:
        _wrap(box, rt.python_status, width=90, icon="INFO")
    box.operator("intercmdm.check_python", icon="VIEWZOOM")

    box = layout.box()
    box.label(text="Install dependencies (torch, numpy, safetensors, tqdm, tokenizers, MiniLM)", icon="IMPORT")
    box.label(text=f"Into: {deps.deps_dir()}")
    box.prop(prefs, "torch_index_url")
    box.prop(prefs, "pip_find_links")
    if not bpy.app.online_access and not prefs.pip_find_links:
        sub = box.column()
        sub.alert = True
        _wrap(sub, "Online access is off: enable it in Preferences > System > Network to install",
              width=90, icon="ERROR")
    row = box.row()
    row.enabled = not rt.installing and (bpy.app.online_access or bool(prefs.pip_find_links))
    row.operator("intercmdm.install_dependencies", text="Installing..." if rt.installing else
                 "Install Dependencies", icon="IMPORT")
    if rt.install_status:
        _wrap(box, rt.install_status, width=90, icon="INFO")


def draw_status_bar(self, context) -> None:
    job = generation.current_job()
    if job is None or job.finished:
        return
    what = "Extending" if job.plan.kind == "extend" else "Generating"
    row = self.layout.row(align=True)
    _progress(row, job.progress, f"InterCMDM {what}: {job.status}")
    row.operator("intercmdm.cancel", text="", icon="CANCEL")


@persistent
def _on_load_pre(*_args):
    generation.abort_running_job("A file was loaded during the generation; the worker was stopped")


@persistent
def _on_load_post(*_args):
    try:
        rt = bpy.context.window_manager.intercmdm_run
        rt.running = rt.cancelling = rt.installing = False
        rt.status = ""
    except AttributeError:
        pass


ui_classes = (INTERCMDM_UL_segments, INTERCMDM_UL_bone_map, INTERCMDM_MT_timeline_presets, INTERCMDM_PT_main,
              INTERCMDM_PT_people, INTERCMDM_PT_bone_map, INTERCMDM_PT_timeline, INTERCMDM_PT_reaction,
              INTERCMDM_PT_settings, INTERCMDM_PT_export)


def _all_classes():
    operator_classes = tuple(c for m in (generation, ops_io, ops_bonemap, ops_timeline, ops_deps) for c in m.classes)
    return tuple(properties.classes) + operator_classes + ui_classes


def register():
    for cls in _all_classes():
        bpy.utils.register_class(cls)
    properties.register_props()
    bpy.types.STATUSBAR_HT_header.append(draw_status_bar)
    if _on_load_pre not in bpy.app.handlers.load_pre:
        bpy.app.handlers.load_pre.append(_on_load_pre)
    if _on_load_post not in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.append(_on_load_post)


def unregister():
    generation.abort_running_job("The add-on was disabled during the generation; the worker was stopped")
    generation.release_worker()
    if bpy.app.timers.is_registered(generation._idle_check):
        bpy.app.timers.unregister(generation._idle_check)
    for handlers, fn in ((bpy.app.handlers.load_pre, _on_load_pre), (bpy.app.handlers.load_post, _on_load_post)):
        while fn in handlers:
            handlers.remove(fn)
    try:
        bpy.types.STATUSBAR_HT_header.remove(draw_status_bar)
    except ValueError:
        pass
    properties.unregister_props()
    for cls in reversed(_all_classes()):
        try:
            bpy.utils.unregister_class(cls)
        except RuntimeError:
            pass
