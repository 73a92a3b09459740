"""Control rigs: Blender's own generated Rigify rig (human metarig -> ``rigify_generate``, built here),
driven through its FK controls, or in IK with hands, feet and poles baked from the FK result; the
MHX control names on a stand-in rig; takes resampled to the scene's frame rate.

Quality is measured on the DEF (deforming) bones, the ones a skinned character follows.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from addon import retarget as rt  # noqa: E402
from intercmdm_core.motion import bonemap  # noqa: E402
sys.path.insert(0, str(Path(__file__).resolve().parent))     # --import-mode=importlib: the helpers by name
from test_retarget import FPS, _fresh, direction_errors, synthetic_motion  # noqa: E402

#: the DEF bones of a generated Rigify rig that play the 22 joints (the first segment of each limb)
DEF_MAP = {"pelvis": "DEF-spine", "spine1": "DEF-spine.001", "spine2": "DEF-spine.002",
           "spine3": "DEF-spine.003", "neck": "DEF-spine.004", "head": "DEF-spine.006"}
for _s, _side in (("L", "left"), ("R", "right")):
    DEF_MAP.update({f"{_side}_hip": f"DEF-thigh.{_s}", f"{_side}_knee": f"DEF-shin.{_s}",
                    f"{_side}_ankle": f"DEF-foot.{_s}", f"{_side}_foot": f"DEF-toe.{_s}",
                    f"{_side}_collar": f"DEF-shoulder.{_s}", f"{_side}_shoulder": f"DEF-upper_arm.{_s}",
                    f"{_side}_elbow": f"DEF-forearm.{_s}", f"{_side}_wrist": f"DEF-hand.{_s}"})
HANDS_FEET = [20, 21, 7, 8]          # left/right wrist, left/right ankle
LIMBS = ("upper_arm_parent.L", "upper_arm_parent.R", "thigh_parent.L", "thigh_parent.R")


def generated_rigify_rig():
    """Rigify's human metarig, generated into its control rig; returns the generated rig object."""
    from addon.scene import ensure_rigify
    _fresh()
    ensure_rigify()
    bpy.ops.object.armature_human_metarig_add()
    meta = bpy.context.active_object
    bpy.ops.pose.rigify_generate()
    rig = next(o for o in bpy.data.objects if o.type == "ARMATURE" and o != meta)
    meta.hide_set(True)
    return rig


def constraints_of(obj):
    return [(pb.name, c.name, c.type, getattr(c, "subtarget", ""), round(c.influence, 6), c.mute)
            for pb in obj.pose.bones for c in pb.constraints]


def keyed_paths(action):
    from bpy_extras import anim_utils
    slot = action.slots[0] if hasattr(action, "slots") and len(action.slots) else None
    fcs = anim_utils.action_get_channelbag_for_slot(action, slot).fcurves if slot is not None else action.fcurves
    return {fc.data_path: fc for fc in fcs}


_CACHE: dict = {}


@pytest.fixture
def rigify():
    """The generated rig, made once and made again when a test started a new scene."""
    obj = _CACHE.get("rig")
    try:
        alive = obj is not None and obj.name in bpy.data.objects
    except ReferenceError:
        alive = False
    if not alive:
        _CACHE["rig"] = generated_rigify_rig()
    return _CACHE["rig"]


def test_generated_rig_is_detected_and_its_fk_controls_drive_the_def_bones(rigify):
    rig = rigify
    names = [b.name for b in rig.data.bones]
    assert bonemap.auto_detect(names)[0] == "rigify_rig"
    before = constraints_of(rig)
    src = synthetic_motion(60)
    s = rt.RetargetSession(rig, None, "fk_take", 1)                     # auto-detected
    s.append(src)
    assert s.control is not None and s.control.mode == "fk" and s.warnings == []
    paths = keyed_paths(s.action)
    for ctrl in ("torso", "spine_fk.001", "neck", "head", "upper_arm_fk.L", "forearm_fk.R", "hand_fk.L",
                 "thigh_fk.R", "shin_fk.L", "foot_fk.R", "toe_fk.L"):
        assert f'pose.bones["{ctrl}"].rotation_quaternion' in paths, ctrl
    assert 'pose.bones["torso"].location' in paths                          # the root motion
    assert not [p for p in paths if '"ORG-' in p or '"DEF-' in p or '"MCH-' in p]
    for limb in LIMBS:                                                     # switched to FK, in the take
        assert paths[f'pose.bones["{limb}"]["IK_FK"]'].evaluate(1) == 1.0
    assert constraints_of(rig) == before                                   # Rigify's constraints as made
    got = rt.armature_world_joints(rig, DEF_MAP, range(1, 61))
    e = direction_errors(src, got)
    print(f"\n[rigify FK] DEF direction error mean {e.mean():.4f} p95 {np.percentile(e, 95):.4f} deg")
    assert e.mean() < 5.0 and np.percentile(e, 95) < 10.0
    rest = rt.armature_world_joints(rig, DEF_MAP, [1])                     # the DEF bones really moved
    rig.animation_data.action = None
    for pb in rig.pose.bones:
        pb.matrix_basis.identity()
    still = rt.armature_world_joints(rig, DEF_MAP, [1])
    assert np.abs(rest - still).max() > 0.05


def test_ik_bake_puts_hands_and_feet_where_fk_does(rigify):
    rig = rigify
    src = synthetic_motion(60)
    fk = rt.RetargetSession(rig, "rigify_rig", "fk", 1)
    fk.append(src)
    fk_joints = rt.armature_world_joints(rig, DEF_MAP, range(1, 61))
    ik = rt.RetargetSession(rig, "rigify_rig_ik", "ik", 1)
    ik.append(src)
    assert ik.control.mode == "ik" and ik.warnings == []
    paths = keyed_paths(ik.action)
    for ctrl in ("hand_ik.L", "hand_ik.R", "foot_ik.L", "foot_ik.R"):
        assert f'pose.bones["{ctrl}"].location' in paths
    for pole in ("upper_arm_ik_target.L", "thigh_ik_target.R"):
        assert f'pose.bones["{pole}"].location' in paths
    for limb in LIMBS:
        assert paths[f'pose.bones["{limb}"]["IK_FK"]'].evaluate(1) == 0.0
    ik_joints = rt.armature_world_joints(rig, DEF_MAP, range(1, 61))
    assert rig.pose.bones["thigh_parent.L"]["IK_FK"] == 0.0                 # really evaluated in IK
    d = np.linalg.norm(ik_joints[:, HANDS_FEET] - fk_joints[:, HANDS_FEET], axis=-1)
    print(f"\n[rigify IK] hands/feet vs FK: mean {d.mean() * 100:.3f} cm, max {d.max() * 100:.3f} cm")
    assert d.max() < 0.01
    e = direction_errors(src, ik_joints)
    assert e.mean() < 5.0


def test_take_keeps_its_seconds_in_a_24_fps_scene(rigify):
    scene = bpy.context.scene
    old = (scene.render.fps, scene.render.fps_base)
    scene.render.fps, scene.render.fps_base = 24, 1.0
    try:
        src = synthetic_motion(75)                                    # 2.5 s at 30 fps
        s = rt.RetargetSession(rigify, "rigify_rig", "24fps", 1)
        for i in range(0, 75, 12):                                    # streamed like the live preview
            s.append(src[i:i + 12])
        assert s.frames_written == 60 and tuple(round(f) for f in s.action.frame_range) == (1, 60)
        seconds = (s.frames_written - 1) / rt.scene_fps(scene)
        assert math.isclose(seconds, (75 - 1) / FPS, abs_tol=1.0 / 24)
        # frame 41 (1 + 40) at 24 fps is t = 40 / 24 s = source frame 50: the same pose
        got = rt.armature_world_joints(rigify, "rigify_rig", [41])
        ref = rt.RetargetSession(rigify, "rigify_rig", "30fps", 1, fps=30)
        ref.append(src)
        want = rt.armature_world_joints(rigify, "rigify_rig", [51])
        assert np.abs(got - want).max() < 0.02
    finally:
        scene.render.fps, scene.render.fps_base = old


def test_a_generated_rig_without_its_controls_says_so():
    _fresh()
    from addon.scene import ensure_rigify
    ensure_rigify()
    bpy.ops.object.armature_human_metarig_add()
    meta = bpy.context.active_object
    bpy.ops.object.mode_set(mode="EDIT")
    for b in meta.data.edit_bones:                 # a rig with the ORG- names but none of the controls
        b.name = "ORG-" + b.name
    bpy.ops.object.mode_set(mode="OBJECT")
    s = rt.RetargetSession(meta, "rigify_rig", "t", 1)
    assert s.control is None
    assert s.warnings and "lacks its control bone" in s.warnings[0] and "torso" in s.warnings[0]


# ----------------------------------------------------------------------------- MHX names

def mhx_stand_in(spine=("spine", "spine-1", "chest", "chest-1")):
    """An armature with the MHX rig's control names and the shape of its FK hierarchy (master -> hip ->
    pelvis -> legs, hip -> spine chain -> neck -> head, the last spine bone -> clavicles -> arms), on the
    rest pose of Rigify's metarig, the clavicles under a mechanism bone that half follows the master
    (a Copy Rotation the solver has to evaluate). A stand-in: it checks the preset's names and the
    control solver, not MHX's own constraints."""
    from addon.scene import ensure_rigify
    _fresh()
    ensure_rigify()
    bpy.ops.object.armature_human_metarig_add()
    meta = bpy.context.active_object
    src = {"hip": "spine", "pelvis": "spine", spine[0]: "spine.001", spine[-1]: "spine.003",
           "neck": "spine.004", "head": "spine.006"}
    if len(spine) > 2:
        src[spine[1]] = "spine.002"
    if len(spine) > 3:
        src[spine[2]] = "spine.002"
    parent = {"hip": "master", "pelvis": "hip", spine[0]: "hip", "neck": spine[-1], "head": "neck"}
    for a, b in zip(spine[:-1], spine[1:]):
        parent[b] = a
    for s_, S in (("L", "L"), ("R", "R")):
        for ctrl, m, par in ((f"MCH-clavicle.{S}", f"shoulder.{S}", spine[-1]), (f"clavicle.{S}", f"shoulder.{S}", f"MCH-clavicle.{S}"),
                             (f"upper_arm.fk.{S}", f"upper_arm.{S}", f"clavicle.{S}"),
                             (f"forearm.fk.{S}", f"forearm.{S}", f"upper_arm.fk.{S}"),
                             (f"hand.fk.{S}", f"hand.{S}", f"forearm.fk.{S}"), (f"thigh.fk.{S}", f"thigh.{S}", "pelvis"),
                             (f"shin.fk.{S}", f"shin.{S}", f"thigh.fk.{S}"), (f"foot.fk.{S}", f"foot.{S}", f"shin.fk.{S}"),
                             (f"toe.fk.{S}", f"toe.{S}", f"foot.fk.{S}")):
            src[ctrl], parent[ctrl] = m, par
    mb = {b.name: (b.head_local.copy(), b.tail_local.copy(), b.z_axis.copy()) for b in meta.data.bones}
    arm = bpy.data.armatures.new("MHX")
    obj = bpy.data.objects.new("MHX_rig", arm)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    eb = arm.edit_bones
    m = eb.new("master")
    m.head, m.tail = (0.0, 0.0, 0.0), (0.0, 0.4, 0.0)
    for name, mname in src.items():
        e = eb.new(name)
        h, t, z = mb[mname]
        e.head, e.tail = h, t
        e.align_roll(z)
    eb["hip"].tail = eb["hip"].head + (eb["hip"].tail - eb["hip"].head) * 0.5
    for name, p in parent.items():
        eb[name].parent = eb[p]
    bpy.ops.object.mode_set(mode="OBJECT")
    for S in ("L", "R"):
        c = obj.pose.bones[f"MCH-clavicle.{S}"].constraints.new("COPY_ROTATION")
        c.target, c.subtarget, c.influence = obj, "master", 0.5
    bpy.data.objects.remove(meta)
    return obj


@pytest.mark.parametrize("spine", [("spine", "spine-1", "chest", "chest-1"), ("spine", "spine-1", "chest")])
def test_mhx_names_drive_the_fk_controls(spine):
    data = bonemap.find_bone_map("mhx")
    assert data["control_rig"]["family"].startswith("MHX")
    obj = mhx_stand_in(spine)
    assert bonemap.auto_detect([b.name for b in obj.data.bones])[0] == "mhx"
    src = synthetic_motion(60)
    s = rt.RetargetSession(obj, None, "mhx", 1)
    s.append(src)
    assert s.control is not None and s.warnings == []
    paths = keyed_paths(s.action)
    assert {'pose.bones["hip"].location', 'pose.bones["upper_arm.fk.L"].rotation_quaternion',
            'pose.bones["toe.fk.R"].rotation_quaternion', 'pose.bones["clavicle.L"].rotation_quaternion'} <= set(paths)
    assert not [p for p in paths if "MCH-" in p]
    got = rt.armature_world_joints(obj, "mhx", range(1, 61))
    e = direction_errors(src, got)
    print(f"\n[mhx stand-in, {len(spine)} spine bones] direction error mean {e.mean():.4f} "
          f"p95 {np.percentile(e, 95):.4f} deg")
    assert e.mean() < 5.0 and np.percentile(e, 95) < 10.0


# ----------------------------------------------------------------------------- frame rates

def test_resampler_is_linear_and_streams():
    T = 75
    ramp = np.broadcast_to(np.arange(T, dtype=float)[:, None, None], (T, 22, 3))
    whole = rt.Resampler(30, 24).push(ramp)
    assert len(whole) == rt.frames_at_rate(T, 30, 24) == 60
    np.testing.assert_allclose(whole[:, 0, 0], np.arange(60) * 30 / 24)      # time k / 24 s
    r = rt.Resampler(30, 24)
    parts = [r.push(ramp[i:i + 12]) for i in range(0, T, 12)]
    np.testing.assert_allclose(np.concatenate(parts), whole)
    assert rt.frames_at_rate(75, 30, 60) == 149 and rt.frame_at_rate(24, 30, 24) == 19
