"""Property groups: `scene.intercmdm` (what the user authors, saved in the .blend, undone with it),
`scene.intercmdm.take` (the last generated take, with its rollout state, so Extend works after reopening
the file) and `window_manager.intercmdm_run` (progress of the running job; never undone).

See README "scene.intercmdm" for the list; the names here are the scripting API.
"""
from __future__ import annotations

import bpy
from bpy.props import (BoolProperty, CollectionProperty, EnumProperty, FloatProperty, FloatVectorProperty,
                       IntProperty, PointerProperty, StringProperty)
from bpy.types import AddonPreferences, PropertyGroup

from . import deps, timeline_io

MASK_ITEMS = [
    ("simultaneous", "Simultaneous", "Both people see each other's past and present (block-causal)"),
    ("reactive", "Reactive", "The reactor sees all of the other person's motion, including its future"),
    ("leader_follower", "Leader-follower", "The follower sees the leader within a window of \u0394 tokens; "
     "the leader never sees the follower"),
    ("independent", "Independent", "No attention between the two people"),
]
PERSON_ITEMS = [("1", "Person 1", "Person 1"), ("2", "Person 2", "Person 2")]
#: whose bone map the editor holds: the name of the armature field (its preset field is "<who>_map")
WHO_ITEMS = [("person1", "Person 1", "Person 1's armature"), ("person2", "Person 2", "Person 2's armature"),
             ("observed", "Observed", "The observed armature of reaction mode")]


def _is_armature(_self, obj) -> bool:
    return obj is not None and obj.type == "ARMATURE"


def _bone_map_search(_self, _context, edit_text):
    """Search callback for the bone-map fields: the presets' names (the user's and the shipped ones)."""
    try:
        from . import common
        names = common.bone_map_presets()
    except Exception:  # noqa: BLE001 - a search popup must never raise
        names = []
    edit_text = (edit_text or "").lower()
    return [n for n in names if edit_text in n.lower()]


def _forget_stale_map(who: str):
    """Update callback of an armature field: clear its Bone map field when the preset there does not fit
    the newly chosen armature (so its error never names the previous armature's map)."""
    def update(self, _context):
        preset, obj = getattr(self, f"{who}_map"), getattr(self, who)
        if not preset or obj is None or obj.type != "ARMATURE":
            return
        try:
            from . import common
            common.bonemap_module().resolve(preset, [b.name for b in obj.data.bones])
        except ValueError:
            setattr(self, f"{who}_map", "")
    return update


# -- segments -----------------------------------------------------------------------------------------
def _frames_get(self) -> int:
    return timeline_io.segment_frames(self.seconds) if self.seconds > 0 else 0


class INTERCMDM_PG_segment(PropertyGroup):
    text: StringProperty(name="Caption", description="What the two people do in this segment (may be "
                         "left empty when both people have their own caption)",
                         default="two people greet each other")
    text1: StringProperty(name="Person 1", default="",
                          description="Person 1's own caption (optional; empty: person 1 uses the caption)")
    text2: StringProperty(name="Person 2", default="",
                          description="Person 2's own caption (optional; empty: person 2 uses the caption)")
    seconds: FloatProperty(name="Seconds", description="Duration, rounded to whole 12-frame blocks (0.4 s)",
                           default=4.0, min=0.0, soft_min=0.4, soft_max=60.0, max=600.0, step=40,
                           precision=1, unit="NONE")
    mask: EnumProperty(name="Mask", items=MASK_ITEMS, default="simultaneous",
                       description="How the two people attend to each other in this segment")
    delta: IntProperty(name="\u0394", description="Leader-follower window in latent tokens "
                       "(1 token = 4 frames = 0.133 s)", default=timeline_io.DEFAULT_DELTA, min=1, max=75)
    reactor: EnumProperty(name="Reactor", items=PERSON_ITEMS, default="2",
                          description="Reactive: the person who reacts. Leader-follower: the follower")
    one_way: BoolProperty(name="One-way", default=False,
                          description="Reactive*: the observed person never attends to the reactor")
    frames: IntProperty(name="Frames", get=_frames_get, description="Frames this segment really lasts")


# -- the bone-map editor -------------------------------------------------------------------------------
class INTERCMDM_PG_bone_map_entry(PropertyGroup):
    joint: StringProperty(name="Joint", description="SMPL-22 joint")
    bone: StringProperty(name="Bone", default="",
                         description="Bone of the armature that plays this joint (empty: none yet)")


# -- the last take (saved in the .blend; what Extend continues) ---------------------------------------
class INTERCMDM_PG_take(PropertyGroup):
    name: StringProperty(name="Take", description="Name of the last generated take (its actions and markers)")
    valid: BoolProperty(name="Valid", default=False, description="A take exists that Extend can continue")
    state_text: PointerProperty(name="Rollout state", type=bpy.types.Text,
                                description="Text datablock holding the base64 rollout state")
    start_frame: IntProperty(name="Start frame", description="Scene frame of the take's first frame")
    frames: IntProperty(name="Frames", description="Frames generated so far")
    segments_done: IntProperty(name="Segments done", description="Timeline entries already generated")
    person1: PointerProperty(name="Person 1", type=bpy.types.Object)
    person2: PointerProperty(name="Person 2", type=bpy.types.Object)
    action1: PointerProperty(name="Action 1", type=bpy.types.Action)
    action2: PointerProperty(name="Action 2", type=bpy.types.Action)
    map1: StringProperty(name="Bone map 1")
    map2: StringProperty(name="Bone map 2")
    observed_person: IntProperty(name="Observed person", default=0, min=0, max=2,
                                 description="Reaction mode: the person who was given (0: none)")
    observed_frames: IntProperty(name="Observed frames", description="Reaction mode: frames of the observed "
                                 "motion the take holds (how far Extend can go)")
    checkpoint: StringProperty(name="Checkpoint")
    seed: IntProperty(name="Seed")
    start_variant: IntProperty(name="Start draw", default=-1, min=-1,
                               description="The draw selection's choice for this take's first segment: 0 = "
                               "the seed's own draw, k = its k-th other draw (the seed's own put a body inside "
                               "the other); -1: not selected (Draws 1). Extend keeps it")
    joints: PointerProperty(name="Joints", type=bpy.types.Text,
                            description="Text datablock holding the take's joints (zlib + base64 float32 "
                            "[2, T, 22, 3])")
    anchor: FloatVectorProperty(name="Anchor", size=3, description="Scaling anchor of the bake (our frame)")
    scale1: FloatProperty(name="Scale 1", description="Root scale of person 1's bake (0: not baked)")
    scale2: FloatProperty(name="Scale 2", description="Root scale of person 2's bake (0: not baked)")
    fps: FloatProperty(name="Frame rate", default=30.0,
                       description="The scene's frame rate the take was keyed at (the 30 fps motion is resampled)")
    warnings: StringProperty(name="Warnings", default="",
                             description="What the last run said about this take, one line each (shown in the panel)")


# -- scene.intercmdm ---------------------------------------------------------------------------------
class INTERCMDM_PG_scene(PropertyGroup):
    person1: PointerProperty(name="Person 1", type=bpy.types.Object, poll=_is_armature,
                             update=_forget_stale_map("person1"), description="Armature that plays person 1")
    person2: PointerProperty(name="Person 2", type=bpy.types.Object, poll=_is_armature,
                             update=_forget_stale_map("person2"), description="Armature that plays person 2")
    person1_map: StringProperty(name="Bone map", search=_bone_map_search, default="",
                                description="Bone-map preset for person 1 (empty: detect from bone names)")
    person2_map: StringProperty(name="Bone map", search=_bone_map_search, default="",
                                description="Bone-map preset for person 2 (empty: detect from bone names)")

    segments: CollectionProperty(type=INTERCMDM_PG_segment, name="Segments")
    segment_index: IntProperty(name="Active segment", default=0, min=0)

    steps: IntProperty(name="Steps", description="Denoising steps per block (10: the bundled model's setting, "
                       "which followed the captions better than 20 or 50 there, at half the time of 20; 20: the "
                       "paper's timing; 50: the paper's tables)", default=10, min=1, max=500, soft_max=100)
    cfg_scale: FloatProperty(name="CFG scale", description="Classifier-free guidance scale (1: none; 2.5: the "
                             "bundled model's setting, with 10 steps)", default=2.5, min=0.0, soft_max=6.0, max=20.0)
    seed: IntProperty(name="Seed", description="Random seed of the noise", default=0, min=0)
    start_candidates: IntProperty(name="Draws", default=8, min=1, max=16,
                                  description="Each segment (of a new take or an Extend) is drawn up to this "
                                  "many times, and the first draw where neither body is inside the other over "
                                  "its first 6 s is kept; the viewport shows a segment once its draw is kept (1: the seed's own "
                                  "draw, always, and the first frames as soon as they are made)")
    random_seed: BoolProperty(name="Random", default=False,
                              description="Draw a new seed for every Generate (the seed used is kept with the take)")
    checkpoint: StringProperty(name="Checkpoint", subtype="DIR_PATH", default="",
                               description="Checkpoint folder (or its model.safetensors); empty: the bundled "
                               "demo checkpoint")
    start_frame: IntProperty(name="Start frame", default=1, description="Scene frame where the take starts")
    take_name: StringProperty(name="Take", default="Take",
                              description="Name of the next take: its actions are '<take>_P1' and '<take>_P2'")

    observed: PointerProperty(name="Observed", type=bpy.types.Object, poll=_is_armature,
                              update=_forget_stale_map("observed"),
                              description="Reaction mode: an animated armature whose motion is given; only "
                              "the other person is generated")
    observed_map: StringProperty(name="Bone map", search=_bone_map_search, default="",
                                 description="Bone-map preset of the observed armature (empty: detect)")
    observed_person: EnumProperty(name="Plays", items=PERSON_ITEMS, default="1",
                                  description="Which person the observed armature plays")
    observed_scale: FloatProperty(name="Scale", default=1.0, min=1e-4, max=1e4, soft_min=0.001, soft_max=100.0,
                                  precision=4, description="Scale factor of the observed motion (metres per "
                                  "Blender unit), for an armature imported at the wrong scale")

    keep_partial: BoolProperty(name="Keep blocks on cancel", default=False,
                               description="On cancel or failure keep the blocks already shown, instead of "
                               "restoring the scene as it was")
    live_preview: BoolProperty(name="Live preview", default=True,
                               description="Keyframe each block as it arrives")
    cleanup: BoolProperty(name="Physical clean-up", default=True,
                          description="Plant the feet, keep them on the floor, keep limb lengths fixed, keep the "
                          "two bodies out of each other and smooth jitter (the generated motion, block by block)")
    set_frame_range: BoolProperty(name="Set frame range", default=True,
                                  description="Set the scene's frame range to the take")
    add_markers: BoolProperty(name="Markers", default=True,
                              description="Put a timeline marker at every caption boundary")

    take: PointerProperty(type=INTERCMDM_PG_take)

    # the bone-map editor (Edit bone map fills it, Save as preset writes it; empty: not editing)
    bone_map_edit: CollectionProperty(type=INTERCMDM_PG_bone_map_entry, name="Bone map being edited",
                                      description="One entry per SMPL-22 joint: the bone that plays it")
    bone_map_edit_index: IntProperty(name="Active joint", default=0, min=0)
    bone_map_edit_who: EnumProperty(name="Editing", items=WHO_ITEMS, default="person1",
                                    description="Whose bone map is being edited")
    bone_map_edit_object: PointerProperty(name="Armature", type=bpy.types.Object, poll=_is_armature,
                                          description="The armature whose bones the edited map names")
    bone_map_edit_base: StringProperty(name="Based on", default="",
                                       description="The preset the edited map started from (empty: none "
                                       "matched)")

    show_people: BoolProperty(default=True)
    show_timeline: BoolProperty(default=True)
    show_settings: BoolProperty(default=False)
    show_reaction: BoolProperty(default=False)


# -- window_manager.intercmdm_run (runtime, never saved meaningfully, never undone) ------------------
class INTERCMDM_PG_runtime(PropertyGroup):
    running: BoolProperty(default=False)
    cancelling: BoolProperty(default=False)
    kind: StringProperty(default="")
    progress: FloatProperty(default=0.0, min=0.0, max=1.0, subtype="FACTOR")
    status: StringProperty(default="")
    last_message: StringProperty(default="")
    last_ok: BoolProperty(default=True)
    installing: BoolProperty(default=False)
    install_status: StringProperty(default="")
    python_status: StringProperty(default="")


# -- add-on preferences --------------------------------------------------------------------------------
class INTERCMDM_AP_preferences(AddonPreferences):
    bl_idname = deps.ADDON_PACKAGE

    interpreter: EnumProperty(name="Python", items=deps.INTERPRETER_ITEMS, default="AUTO",
                              description="Which Python runs the generation worker")
    python_path: StringProperty(name="Python path", subtype="FILE_PATH", default="",
                                description="A Python interpreter with torch (a venv's bin/python, a conda env)")
    device: EnumProperty(name="Device", default="auto", items=[
        ("auto", "Automatic", "CUDA or Apple MPS if torch sees one, else the CPU"),
        ("cpu", "CPU", "Always the CPU"),
        ("cuda", "CUDA", "An NVIDIA GPU"),
        ("mps", "Apple MPS", "Apple silicon GPU")])
    threads: IntProperty(name="CPU threads", default=0, min=0, max=256,
                         description="torch CPU threads in the worker (0: torch's default)")
    keep_worker: BoolProperty(name="Keep worker loaded", default=True,
                              description="Keep the worker and its model in memory for 10 minutes after a run, "
                              "so the next Generate or Extend starts at once")
    pip_find_links: StringProperty(name="Local wheels", subtype="DIR_PATH", default="",
                                   description="A folder of wheel files to install from without network "
                                   "(pip --no-index --find-links); works while online access is off")
    torch_index_url: StringProperty(name="Extra index URL", default="",
                                    description="Extra package index for torch, e.g. "
                                    "https://download.pytorch.org/whl/cpu for a small CPU-only build")

    def draw(self, context):
        from . import draw_preferences
        draw_preferences(self, context)


classes = (INTERCMDM_PG_segment, INTERCMDM_PG_bone_map_entry, INTERCMDM_PG_take, INTERCMDM_PG_scene,
           INTERCMDM_PG_runtime, INTERCMDM_AP_preferences)


def register_props():
    bpy.types.Scene.intercmdm = PointerProperty(type=INTERCMDM_PG_scene)
    bpy.types.WindowManager.intercmdm_run = PointerProperty(type=INTERCMDM_PG_runtime)


def unregister_props():
    for owner, name in ((bpy.types.Scene, "intercmdm"), (bpy.types.WindowManager, "intercmdm_run")):
        if hasattr(owner, name):
            delattr(owner, name)
