"""Retargeting onto real rigs (addon/retarget.py), the mannequin (addon/mannequin.py) and the bone-map
presets the add-on owns.

The quality bar of issue 4: a known motion (a real CMU pair imported with Blender's own BVH importer
and read back to 22 joints through ``cmu_bvh.json``; and a synthetic motion that needs no shared
data) is retargeted onto (a) Rigify's human metarig, (b) the armature Blender's BVH importer makes
(a fresh import of the same file, its action cleared) and (c) the bundled mannequin. Measured:

- the mean (and max) angle between each mapped bone's world direction (its joint -> its primary child
  joint) and the source's (bar: mean <= 5 degrees);
- root trajectories after scaling: the target pelvis minus ``scale *`` the source pelvis, whose
  constant part is the rigs' different pelvis placement (reported) and whose residual must be small;
- foot slide: horizontal speed of the target's foot joints on the frames where the source's are
  planted, against ``scale *`` the source's;
- ground contact: the height of the target's lowest foot joint against ``scale *`` the source's.

Run with ``pytest -s tests/test_retarget.py`` to see the numbers.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from addon import mannequin as mq  # noqa: E402
from addon import retarget as rt  # noqa: E402
from intercmdm_core.motion import bonemap  # noqa: E402
from intercmdm_core.motion import skeleton as sk  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
FPS = 30
CMU_PAIR = ("18_01_30fps.bvh", "19_01_30fps.bvh")      # walk, shake hands (ASF names)
CMU_SQUATS = "22_14_30fps.bvh"                          # alternating squats (MotionBuilder names)


# ----------------------------------------------------------------------------- scene helpers

def _fresh():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.context.scene.render.fps = FPS


def _metarig():
    from addon.scene import ensure_rigify
    ensure_rigify()
    bpy.ops.object.armature_human_metarig_add()
    return bpy.context.object


def _import_bvh(path):
    import addon_utils
    if not addon_utils.check("io_anim_bvh")[1]:
        bpy.ops.preferences.addon_enable(module="io_anim_bvh")
    scale = bonemap.find_bone_map("cmu_bvh")["units_to_m"]
    bpy.ops.import_anim.bvh(filepath=str(path), global_scale=scale)
    return bpy.context.object


def _cmu_source(path):
    """A CMU take as 22 joints, read back from Blender's own BVH import through cmu_bvh.json."""
    ob = _import_bvh(path)
    start, end = (int(round(f)) for f in ob.animation_data.action.frame_range)
    joints = rt.armature_world_joints(ob, "cmu_bvh", range(start, end + 1))
    return ob, joints


# ----------------------------------------------------------------------------- a synthetic motion

def _rot(axis, deg):
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    x, y, z = axis
    K = np.zeros(a.shape + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -z, y, -x
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = z, -y, x
    return np.eye(3) + s[..., None, None] * K + (1 - c)[..., None, None] * (K @ K)


def synthetic_motion(T=90, seed=0):
    """A walking-and-turning body with gestures, ``[T, 22, 3]`` in our frame, on proportions unlike
    the mannequin's (hips below the pelvis, raised collars): FK of sinusoidal joint rotations, the
    root driven by the lowest foot joint so that the feet are planted."""
    rng = np.random.default_rng(seed)
    off = {
        "left_hip": (0.075, -0.085, 0.01), "right_hip": (-0.075, -0.085, 0.01),
        "spine1": (0.0, 0.11, -0.02), "left_knee": (0.0, -0.40, 0.0), "right_knee": (0.0, -0.40, 0.0),
        "spine2": (0.0, 0.13, 0.0), "left_ankle": (0.0, -0.41, -0.01),
        "right_ankle": (0.0, -0.41, -0.01), "spine3": (0.0, 0.06, 0.01),
        "left_foot": (0.0, -0.05, 0.13), "right_foot": (0.0, -0.05, 0.13),
        "neck": (0.0, 0.22, -0.01), "left_collar": (0.08, 0.12, 0.0),
        "right_collar": (-0.08, 0.12, 0.0), "head": (0.0, 0.10, 0.04),
        "left_shoulder": (0.11, -0.03, 0.0), "right_shoulder": (-0.11, -0.03, 0.0),
        "left_elbow": (0.0, -0.27, 0.0), "right_elbow": (0.0, -0.27, 0.0),
        "left_wrist": (0.0, -0.25, 0.0), "right_wrist": (0.0, -0.25, 0.0),
    }
    t = np.arange(T) / FPS
    ph = 2 * np.pi * 0.9 * t
    X, Y, Z = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)
    local = {n: np.broadcast_to(np.eye(3), (T, 3, 3)) for n in sk.JOINT_NAMES}
    yaw = 40.0 * t / t[-1] - 20.0
    local["pelvis"] = _rot(Y, yaw) @ _rot(Z, 4 * np.sin(ph)) @ _rot(X, 5 + 3 * np.sin(2 * ph))
    local["spine1"] = _rot(Y, 8 * np.sin(ph))
    local["spine2"] = _rot(Y, 8 * np.sin(ph)) @ _rot(X, 6 * np.sin(0.5 * ph))
    local["spine3"] = _rot(Z, 5 * np.sin(0.7 * ph))
    local["neck"] = _rot(X, 10 * np.sin(0.8 * ph))
    for side, sgn in (("left", 1.0), ("right", -1.0)):
        p = ph if side == "left" else ph + np.pi
        local[f"{side}_hip"] = (_rot(X, -25 * np.sin(p)) @ _rot(Z, sgn * 4.0)
                                @ _rot(Y, sgn * 20 * np.sin(0.7 * ph)))        # thigh twist
        local[f"{side}_knee"] = _rot(X, 30 * (1 - np.cos(p)))
        local[f"{side}_ankle"] = _rot(X, -10 * np.sin(p))
        local[f"{side}_collar"] = _rot(Z, sgn * 8 * np.sin(0.6 * ph))
        local[f"{side}_shoulder"] = (_rot(X, 25 * np.sin(p + np.pi))
                                     @ _rot(Z, sgn * (15 + 30 * (1 + np.sin(0.5 * ph + sgn))))
                                     @ _rot(Y, sgn * 35 * np.sin(0.6 * ph)))  # upper-arm twist
        local[f"{side}_elbow"] = _rot(X, -(30 + 35 * (1 + np.sin(p))))
    G = [None] * 22
    P = np.zeros((T, 22, 3))
    for j, name in enumerate(sk.JOINT_NAMES):
        p = sk.PARENTS[j]
        if p < 0:
            G[j] = local[name]
        else:
            P[:, j] = P[:, p] + np.einsum("tij,j->ti", G[p], np.asarray(off[name]))
            G[j] = G[p] @ local[name]
    # the root moves so that the lowest foot joint stays where it is (planted feet, no sliding)
    feet = list(sk.FOOT_JOINTS)
    root = np.zeros((T, 3))
    root[0, [0, 2]] = (0.4, -0.8)
    for t in range(1, T):
        k = feet[int(np.argmin(P[t, feet, 1]))]
        root[t, [0, 2]] = root[t - 1, [0, 2]] - (P[t, k, [0, 2]] - P[t - 1, k, [0, 2]])
    root[:, 1] = 0.02 - P[:, feet, 1].min(-1)
    P = P + root[:, None]
    P += rng.normal(scale=1e-4, size=P.shape)
    return P


# ----------------------------------------------------------------------------- metrics

def _bone_pairs():
    out = []
    for j, name in enumerate(sk.JOINT_NAMES):
        c = sk.PRIMARY_CHILD[j] if name != "pelvis" else sk.JOINT_INDEX["spine1"]
        if c >= 0:
            out.append((j, c))
    return out


def direction_errors(src, tgt, eps=5e-3):
    """Angles (degrees) between the target's and the source's bone directions ``[T, bones]``, over
    the bones (joint -> primary child) that have a length in both; and the number of such bones."""
    errs = []
    for j, c in _bone_pairs():
        a, b = src[:, c] - src[:, j], tgt[:, c] - tgt[:, j]
        la, lb = np.linalg.norm(a, axis=-1), np.linalg.norm(b, axis=-1)
        if np.median(la) < eps or np.median(lb) < eps:
            continue
        cos = np.sum(a * b, -1) / np.maximum(la * lb, 1e-12)
        errs.append(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return np.stack(errs, 1)


def measure(src, tgt, scale):
    """All quality numbers of one bake (see the module docstring)."""
    e = direction_errors(src, tgt)
    d = tgt[:, 0] - scale * src[:, 0]
    offset = np.median(d, axis=0)
    resid = np.linalg.norm(d - offset, axis=-1)
    feet = list(sk.FOOT_JOINTS)
    hs, ht = scale * src[:, feet, 1], tgt[:, feet, 1]
    ground = ht.min(-1) - hs.min(-1)
    vs = np.linalg.norm(np.diff(scale * src[:, feet][..., [0, 2]], axis=0), axis=-1) * FPS
    vt = np.linalg.norm(np.diff(tgt[:, feet][..., [0, 2]], axis=0), axis=-1) * FPS
    low = hs[1:] < hs.min(0, keepdims=True) + 0.05 * scale
    planted = low & (vs < 0.15 * scale)
    facing = {}
    for label, (l, r) in (("hips", ("left_hip", "right_hip")),
                          ("shoulders", ("left_shoulder", "right_shoulder"))):
        a = src[:, sk.JOINT_INDEX[l]] - src[:, sk.JOINT_INDEX[r]]
        b = tgt[:, sk.JOINT_INDEX[l]] - tgt[:, sk.JOINT_INDEX[r]]
        yaw = np.arctan2(b[:, 2], b[:, 0]) - np.arctan2(a[:, 2], a[:, 0])
        facing[label] = float(np.degrees(np.abs(np.angle(np.exp(1j * yaw)))).mean())
    return {
        "facing_hips": facing["hips"], "facing_shoulders": facing["shoulders"],
        "bones": e.shape[1], "angle_mean": float(e.mean()), "angle_max": float(e.max()),
        "root_offset": offset, "root_resid_mean": float(resid.mean()),
        "root_resid_max": float(resid.max()),
        "ground_mean": float(np.abs(ground).mean()), "ground_max": float(np.abs(ground).max()),
        "planted": int(planted.sum()),
        "slide_src": float(vs[planted].mean()) if planted.any() else 0.0,
        "slide_tgt": float(vt[planted].mean()) if planted.any() else 0.0,
        "slide_diff": float(np.abs(vt - vs)[planted].mean()) if planted.any() else 0.0,
    }


def report(label, scale, m):
    print(f"\n[retarget] {label}: scale {scale:.3f}, {m['bones']} bones, angle mean "
          f"{m['angle_mean']:.4f} deg max {m['angle_max']:.4f} deg; facing (yaw of the hips / "
          f"shoulders line) {m['facing_hips']:.2f} / {m['facing_shoulders']:.2f} deg; root offset "
          f"{np.round(m['root_offset'], 3).tolist()} m, residual mean {m['root_resid_mean'] * 100:.2f} "
          f"cm max {m['root_resid_max'] * 100:.2f} cm; ground |dz| mean {m['ground_mean'] * 100:.2f} "
          f"cm max {m['ground_max'] * 100:.2f} cm; planted foot speed target "
          f"{m['slide_tgt']:.3f} m/s vs source*scale {m['slide_src']:.3f} m/s "
          f"(|diff| {m['slide_diff']:.3f} m/s over {m['planted']} foot-frames)")


def check_quality(m, scale):
    assert m["facing_hips"] <= 5.0 and m["facing_shoulders"] <= 5.0
    assert m["angle_mean"] <= 5.0
    assert m["angle_max"] <= 10.0
    assert m["root_resid_mean"] <= 0.03 * scale
    assert m["root_resid_max"] <= 0.08 * scale
    assert m["ground_mean"] <= 0.01 * scale
    if m["planted"]:
        assert m["slide_tgt"] <= m["slide_src"] + 0.05 * scale
        assert m["slide_diff"] <= 0.08 * scale


def bake_and_measure(label, src, target, bone_map, name="take_P1", **kw):
    session = rt.RetargetSession(target, bone_map, name, 1, **kw)
    session.append(src)
    T = len(src)
    fcurves = session.fcurves
    assert fcurves and all(len(fc.keyframe_points) == T for fc in fcurves)
    assert all(kp.interpolation == 'LINEAR' for kp in fcurves[0].keyframe_points)
    tgt = rt.armature_world_joints(target, bone_map, range(1, T + 1))
    m = measure(src, tgt, session.scale)
    report(label, session.scale, m)
    return session, tgt, m


# ----------------------------------------------------------------------------- quality: synthetic

@pytest.mark.parametrize("rig", ["mannequin", "rigify_metarig"])
def test_synthetic_motion_quality(rig):
    _fresh()
    src = synthetic_motion()
    if rig == "mannequin":
        target = mq.create_mannequin("P1")
    else:
        target = _metarig()
    session, tgt, m = bake_and_measure(f"synthetic -> {rig}", src, target, rig)
    check_quality(m, session.scale)
    assert session.action.name == "take_P1"


def _hinge_alignment(ob, bone, parent, frames, min_deg=20.0):
    """For the frames where ``bone`` is bent more than ``min_deg`` relative to ``parent``: the mean
    |cosine| between its rotation axis relative to the parent and the parent's x axis, which is the
    hinge (lateral) axis of a vertical limb bone with roll 0, as on the mannequin and the metarig."""
    scene = bpy.context.scene
    rest_rel = (ob.data.bones[parent].matrix_local.to_3x3().inverted()
                @ ob.data.bones[bone].matrix_local.to_3x3())
    vals = []
    for f in frames:
        scene.frame_set(f)
        mp = ob.pose.bones[parent].matrix.to_3x3()
        mb = ob.pose.bones[bone].matrix.to_3x3()
        # rotation of the bone, in armature space, away from where the parent alone would carry it
        q = (mb @ (mp @ rest_rel).inverted()).to_quaternion()
        if math.degrees(q.angle) < min_deg:
            continue
        vals.append(abs(q.axis.normalized().dot(mp.col[0].normalized())))
    return (float(np.mean(vals)) if vals else float("nan")), len(vals)


@pytest.mark.parametrize("rig", ["mannequin", "rigify_metarig"])
def test_knees_and_elbows_bend_as_hinges(rig):
    """The thigh/upper-arm twist comes from the knee/elbow bend, so the shin and forearm rotate about
    the limb's hinge (lateral) axis instead of an arbitrary one."""
    _fresh()
    src = synthetic_motion()
    target = mq.create_mannequin("P1") if rig == "mannequin" else _metarig()
    rt.retarget(src, target, rig, action_name="hinge")
    mp = rt.resolve_bone_map(target, rig)
    out = {}
    pairs = [("left_knee", "left_hip"), ("right_knee", "right_hip")]
    if rig == "mannequin":
        pairs += [("left_elbow", "left_shoulder"), ("right_elbow", "right_shoulder")]
    for joint, parent in pairs:
        out[joint] = _hinge_alignment(target, mp[joint], mp[parent], range(1, len(src) + 1, 3))
    print(f"\n[retarget] hinge alignment on {rig} (|cos| of the bend axis with the hinge, frames "
          f"bent > 20 deg): " + ", ".join(f"{k} {v[0]:.3f} ({v[1]})" for k, v in out.items()))
    for v, n in out.values():
        assert n > 0 and v > 0.99


# ----------------------------------------------------------------------------- quality: CMU

@pytest.mark.parametrize("take", [CMU_PAIR[0], CMU_SQUATS])
@pytest.mark.parametrize("rig", ["rigify_metarig", "cmu_bvh", "mannequin"])
def test_cmu_motion_quality(shared_data, rig, take):
    _fresh()
    path = shared_data / "cmu" / "pairs" / take
    source_ob, src = _cmu_source(path)
    if rig == "cmu_bvh":
        target = _import_bvh(path)
        target.animation_data.action = None
    elif rig == "mannequin":
        target = mq.create_mannequin("P1")
    else:
        target = _metarig()
    session, tgt, m = bake_and_measure(f"CMU {take} -> {rig}", src, target, rig)
    check_quality(m, session.scale)
    if rig == "cmu_bvh":
        assert abs(session.scale - 1.0) < 1e-6
        assert m["angle_max"] < 0.1
        # the same skeleton: the feet land exactly where the source's are
        feet = list(sk.FOOT_JOINTS)
        assert np.abs(tgt[:, feet] - src[:, feet]).max() < 0.03


def test_cmu_pair_keeps_relative_placement(shared_data):
    """The two people of a real pair (walk, shake hands) on two mannequins through retarget_pair: the
    same world transform and scaling anchor, so their facing and relative placement follow the
    source (scaled by the common leg ratio)."""
    _fresh()
    srcs = []
    for f in CMU_PAIR:
        _, j = _cmu_source(shared_data / "cmu" / "pairs" / f)
        srcs.append(j)
    T = min(len(s) for s in srcs)
    pair = np.stack([s[:T] for s in srcs])
    a = mq.create_mannequin("P1", color=mq.PERSON_COLORS[0])
    b = mq.create_mannequin("P2", color=mq.PERSON_COLORS[1])
    acts = rt.retarget_pair(pair, (a, b), ("mannequin", "mannequin"), take="handshake")
    assert [x.name for x in acts] == ["handshake_P1", "handshake_P2"]
    ta = rt.armature_world_joints(a, "mannequin", range(1, T + 1))
    tb = rt.armature_world_joints(b, "mannequin", range(1, T + 1))
    # hip-midpoint gap between the two people, target vs source (scaled by the common leg ratio)
    mid = lambda x: 0.5 * (x[:, 1] + x[:, 2])  # noqa: E731
    gap_src = np.linalg.norm((mid(pair[1]) - mid(pair[0]))[:, [0, 2]], axis=-1)
    gap_tgt = np.linalg.norm((mid(tb) - mid(ta))[:, [0, 2]], axis=-1)
    k = float(np.median(gap_tgt / gap_src))
    facing = lambda x: np.arctan2(*(np.cross(x[:, 1] - x[:, 2], [0, 1, 0])[:, [0, 2]].T))  # noqa: E731
    dyaw = [np.degrees(np.abs(np.angle(np.exp(1j * (facing(t) - facing(p))))))
            for t, p in ((ta, pair[0]), (tb, pair[1]))]
    print(f"\n[retarget] CMU pair -> two mannequins: gap ratio {k:.3f} "
          f"(gap source {gap_src.min():.2f}-{gap_src.max():.2f} m, target "
          f"{gap_tgt.min():.2f}-{gap_tgt.max():.2f} m); facing error P1 mean {dyaw[0].mean():.2f} "
          f"deg, P2 {dyaw[1].mean():.2f} deg")
    assert np.abs(gap_tgt - k * gap_src).max() < 0.06
    assert dyaw[0].mean() < 3.0 and dyaw[1].mean() < 3.0


# ----------------------------------------------------------------------------- actions

def test_root_scaling_about_anchor_without_corrections():
    """With ground contact and foot lock off, the root is exactly the source's scaled about the
    anchor: root = A + s (p - A)."""
    _fresh()
    target = mq.create_mannequin("P1")
    src = synthetic_motion(T=30)
    anchor = np.array([0.3, 0.0, -0.5])
    sess = rt.RetargetSession(target, "mannequin", "scaled", 1, root_scale=1.5, anchor=anchor,
                              ground=False, foot_lock=False)
    sess.append(src)
    tgt = rt.armature_world_joints(target, "mannequin", range(1, 31))
    np.testing.assert_allclose(tgt[:, 0], anchor + 1.5 * (src[:, 0] - anchor), atol=1e-5)
    assert direction_errors(src, tgt).max() < 0.01


def test_discard_restores_previous_action():
    _fresh()
    target = mq.create_mannequin("P1")
    user = _user_action(target)
    sess = rt.RetargetSession(target, "mannequin", "live", 1)
    sess.append(synthetic_motion(T=12))
    assert target.animation_data.action == sess.action
    sess.discard()
    assert target.animation_data.action == user and bpy.data.actions.get("live") is None
    assert not user.use_fake_user


def _user_action(ob):
    """A hand-made action of the user's on ``ob`` (keyframe_insert, the ordinary way)."""
    pb = ob.pose.bones[0]
    pb.rotation_mode = 'QUATERNION'
    for f, angle in ((1, 0.0), (10, 0.5)):
        pb.rotation_quaternion = (math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0)
        pb.keyframe_insert("rotation_quaternion", frame=f)
    act = ob.animation_data.action
    act.name = "users_walk"
    return act


def _fcurve_snapshot(action, ob):
    from bpy_extras import anim_utils
    if hasattr(action, "slots"):
        slot = action.slots[0]
        fcs = anim_utils.action_get_channelbag_for_slot(action, slot).fcurves
    else:
        fcs = action.fcurves
    return sorted((fc.data_path, fc.array_index, tuple(tuple(k.co) for k in fc.keyframe_points))
                  for fc in fcs)


def test_new_action_per_bake_and_user_action_untouched():
    _fresh()
    target = _metarig()
    user = _user_action(target)
    before = _fcurve_snapshot(user, target)
    n_actions = len(bpy.data.actions)
    src = synthetic_motion(T=30)
    a1 = rt.retarget(src, target, "rigify_metarig", action_name="take_P1", start_frame=5)
    a2 = rt.retarget(src, target, "rigify_metarig", action_name="take_P1", start_frame=5)
    assert a1 != a2 and a1.name == "take_P1" and a2.name.startswith("take_P1.")
    assert len(bpy.data.actions) == n_actions + 2
    ad = target.animation_data
    assert ad.action == a2
    if hasattr(a2, "slots"):
        assert len(a2.slots) == 1 and ad.action_slot == a2.slots[0]
        assert ad.action_slot.name_display == target.name
    # the user's action: still there, same keys, and kept alive by a fake user now that it has none
    assert bpy.data.actions.get("users_walk") == user
    assert _fcurve_snapshot(user, target) == before
    assert user.use_fake_user and user.users >= 1
    # fast bake: every channel holds exactly T keys on frames 5..34
    from bpy_extras import anim_utils
    fcs = anim_utils.action_get_channelbag_for_slot(a2, ad.action_slot).fcurves
    assert len(fcs) > 0
    for fc in fcs:
        assert len(fc.keyframe_points) == 30
        assert fc.keyframe_points[0].co[0] == 5 and fc.keyframe_points[-1].co[0] == 34
    assert tuple(a2.frame_range) == (5.0, 34.0)


def test_fast_bake_is_fast():
    """The fast path (keyframe_points.add + foreach_set): 300 frames onto the 159-bone metarig, every
    F-curve holding exactly T keys, far faster than per-key keyframe_insert could be."""
    import time
    _fresh()
    target = _metarig()
    src = synthetic_motion(T=300)
    t0 = time.perf_counter()
    session = rt.RetargetSession(target, "rigify_metarig", "long", 1)
    session.append(src)
    dt = time.perf_counter() - t0
    keys = sum(len(fc.keyframe_points) for fc in session.fcurves)
    print(f"\n[retarget] bake of 300 frames onto the metarig: {len(session.fcurves)} F-curves, "
          f"{keys} keys in {dt * 1000:.0f} ms ({dt / keys * 1e6:.1f} us per key)")
    assert all(len(fc.keyframe_points) == 300 for fc in session.fcurves)
    assert dt / keys < 20e-6


def test_streaming_session_matches_one_shot():
    _fresh()
    src = synthetic_motion(T=48)
    a = mq.create_mannequin("A")
    b = mq.create_mannequin("B")
    rt.retarget(src, a, "mannequin", action_name="whole", root_scale=1.0)
    sess = rt.RetargetSession(b, "mannequin", "stream", 1, root_scale=1.0)
    for i in range(0, 48, 12):
        frames = sess.append(src[i:i + 12])
        assert list(frames) == list(range(1 + i, 13 + i))
    assert sess.frames_written == 48 and sess.next_frame == 49
    assert all(len(fc.keyframe_points) == 48 for fc in sess.fcurves)
    ja = rt.armature_world_joints(a, "mannequin", range(1, 49))
    jb = rt.armature_world_joints(b, "mannequin", range(1, 49))
    assert np.abs(ja - jb).max() < 1e-4


def test_euler_target_and_object_transform():
    """A rig whose bones use Euler rotation modes and whose object is moved, turned and scaled: the
    joints still land on the source's world positions (the object transform is compensated)."""
    _fresh()
    target = mq.create_mannequin("P1")
    for i, pb in enumerate(target.pose.bones):
        pb.rotation_mode = ("XYZ", "ZYX", "YXZ", "AXIS_ANGLE")[i % 4]
    target.location = (3.0, -1.0, 0.5)
    target.rotation_euler = (0.0, 0.0, 1.1)
    target.scale = (1.3, 1.3, 1.3)
    src = synthetic_motion(T=40)
    session, tgt, m = bake_and_measure("synthetic -> moved Euler mannequin", src, target,
                                       "mannequin")
    check_quality(m, session.scale)


def _odd_rig(seed=1):
    """A T-pose rig with arbitrary bone axes: every bone's tail points in a random direction (not at
    its child), random rolls, a root bone that the pelvis is connected to (so the root carries the
    translation), an unmapped bone between spine3 and the neck, and mixed rotation modes."""
    rng = np.random.default_rng(seed)
    joints = mq.mannequin_rest_joints().copy()
    idx = sk.JOINT_INDEX
    for side, sx in (("left", 1.0), ("right", -1.0)):
        c = joints[idx[f"{side}_collar"]]
        joints[idx[f"{side}_shoulder"]] = c + (sx * 0.12, 0.0, 0.0)
        joints[idx[f"{side}_elbow"]] = c + (sx * 0.38, 0.0, 0.0)
        joints[idx[f"{side}_wrist"]] = c + (sx * 0.64, 0.0, 0.0)
    arm = bpy.data.armatures.new("Odd")
    ob = bpy.data.objects.new("Odd", arm)
    bpy.context.scene.collection.objects.link(ob)
    bpy.context.view_layer.objects.active = ob
    bpy.ops.object.mode_set(mode='EDIT')
    root = arm.edit_bones.new("Root")
    root.head, root.tail = (0.0, 0.0, 0.0), tuple(joints[0])
    ebs = {}
    for j, name in enumerate(sk.JOINT_NAMES):
        eb = arm.edit_bones.new("odd_" + name)
        eb.head = tuple(joints[j])
        d = rng.normal(size=3)
        eb.tail = tuple(joints[j] + 0.1 * d / np.linalg.norm(d))
        eb.roll = float(rng.uniform(-np.pi, np.pi))
        ebs[name] = eb
    ebs["pelvis"].parent = root
    ebs["pelvis"].use_connect = True
    spine3 = ebs["spine3"]
    mid = arm.edit_bones.new("neck_base")
    mid.head = tuple(joints[idx["spine3"]])
    mid.tail = tuple(0.5 * (joints[idx["spine3"]] + joints[idx["neck"]]) + (0.0, 0.05, 0.0))
    mid.parent = spine3
    for j, name in enumerate(sk.JOINT_NAMES):
        p = sk.PARENTS[j]
        if p >= 0:
            ebs[name].parent = mid if name == "neck" else ebs[sk.JOINT_NAMES[p]]
    bpy.ops.object.mode_set(mode='OBJECT')
    modes = ("QUATERNION", "XYZ", "ZXY", "AXIS_ANGLE")
    for i, pb in enumerate(ob.pose.bones):
        pb.rotation_mode = modes[i % 4]
    return ob, {j: "odd_" + j for j in sk.JOINT_NAMES}


def test_any_bone_axes_roll_and_rest_pose():
    """Rotations are solved against the rig's own rest pose whatever its bone axes and rolls: the
    mapped directions still match the source's, the torso keeps its facing."""
    _fresh()
    ob, mapping = _odd_rig()
    src = synthetic_motion()
    session, tgt, m = bake_and_measure("synthetic -> odd T-pose rig (random bone axes)", src, ob,
                                       mapping)
    check_quality(m, session.scale)
    assert session.rig.names[session.rig.translation_bone] == "Root"
    # the unmapped intermediate bone keeps its rest pose relative to spine3
    q = np.array([c.fc.evaluate(10) for c in session._curves["neck_base"][1]])
    mode = ob.pose.bones["neck_base"].rotation_mode
    ident = {"QUATERNION": [1, 0, 0, 0], "AXIS_ANGLE": [0, 0, 1, 0]}.get(mode, [0, 0, 0])
    np.testing.assert_allclose(q, ident, atol=1e-5)


def test_unmappable_armature_raises():
    _fresh()
    arm = bpy.data.armatures.new("Stick")
    ob = bpy.data.objects.new("Stick", arm)
    bpy.context.scene.collection.objects.link(ob)
    bpy.context.view_layer.objects.active = ob
    bpy.ops.object.mode_set(mode='EDIT')
    for name in ("pelvis", "left_hip", "left_knee"):
        eb = arm.edit_bones.new(name)
        eb.head, eb.tail = (0, 0, 1), (0, 0, 1.1)
    bpy.ops.object.mode_set(mode='OBJECT')
    src = synthetic_motion(T=5)
    n = len(bpy.data.actions)
    with pytest.raises(ValueError) as e:
        rt.retarget(src, ob, "mannequin", action_name="x")
    msg = str(e.value)
    assert "Stick" in msg and "right_hip" in msg and "left_wrist" in msg and "pelvis (" not in msg
    assert len(bpy.data.actions) == n
    with pytest.raises(ValueError, match="right_knee"):
        rt.retarget(src, ob, {j: j for j in sk.JOINT_NAMES}, action_name="x")
    with pytest.raises(ValueError, match="not an armature"):
        rt.retarget(src, None, "mannequin", action_name="x")
    target = mq.create_mannequin("P1")
    with pytest.raises(ValueError, match=r"\[T, 22, 3\]"):
        rt.retarget(src[:, :20], target, "mannequin", action_name="x")
    assert len(bpy.data.actions) == n


def test_auto_detect_and_readback_roundtrip():
    """bone_map=None auto-detects the preset; a baked mannequin read back equals the posed joints."""
    _fresh()
    target = _metarig()
    src = synthetic_motion(T=20)
    sess = rt.RetargetSession(target, None, "auto", 1)
    assert sess.mapping["pelvis"] == "spine" and sess.mapping["head"] == "spine.006"
    sess.append(src)
    back = rt.armature_world_joints(target, None, range(1, 21))
    assert back.shape == (20, 22, 3)
    assert direction_errors(src, back).mean() < 0.1


# ----------------------------------------------------------------------------- mannequin

def test_mannequin_armature_and_body():
    _fresh()
    coll = bpy.data.collections.new("People")
    bpy.context.scene.collection.children.link(coll)
    a = mq.create_mannequin("P1", coll, color=mq.PERSON_COLORS[0])
    b = mq.create_mannequin("P2", coll, color=mq.PERSON_COLORS[1], location=(1.0, 0.0, 0.0))
    for ob in (a, b):
        assert ob.type == 'ARMATURE'
        assert sorted(bn.name for bn in ob.data.bones) == sorted(sk.JOINT_NAMES)
        assert all((bn.parent.name if bn.parent else None)
                   == (sk.JOINT_NAMES[sk.PARENTS[sk.JOINT_INDEX[bn.name]]]
                       if bn.name != "pelvis" else None) for bn in ob.data.bones)
        assert rt.resolve_bone_map(ob, "mannequin") == {j: j for j in sk.JOINT_NAMES}
        assert bonemap.auto_detect([bn.name for bn in ob.data.bones])[0] == "mannequin"
        body = [c for c in ob.children if c.type == 'MESH']
        assert len(body) == 1 and body[0].name in coll.objects
        me = body[0]
        assert [g.name for g in me.vertex_groups] == list(sk.JOINT_NAMES)
        assert any(m.type == 'ARMATURE' and m.object == ob for m in me.modifiers)
        assert len(me.data.vertices) > 1000
    # rest pose = REST_OFFSETS in Blender axes (x, y, z) -> (x, -z, y)
    rest = sk.rest_joints()
    heads = np.array([tuple(a.data.bones[n].head_local) for n in sk.JOINT_NAMES])
    np.testing.assert_allclose(heads - heads[0], rt.to_blender(rest - rest[0]), atol=1e-5)
    feet = heads[[sk.JOINT_INDEX["left_ankle"], sk.JOINT_INDEX["right_ankle"]], 2]
    assert abs(feet.min() - mq.ANKLE_HEIGHT) < 1e-5 and feet.max() < mq.ANKLE_HEIGHT + 0.02
    ca = a.children[0].data.materials[0].diffuse_color[:]
    cb = b.children[0].data.materials[0].diffuse_color[:]
    assert np.abs(np.subtract(ca, cb)).max() > 0.3
    # the body's lowest point is on the floor (ground contact is visible)
    zs = np.array([v.co.z for v in a.children[0].data.vertices])
    assert -0.01 < zs.min() < 0.02


def test_mannequin_renders_workbench(tmp_path):
    """Workbench draws the body (render engines do not draw armatures)."""
    _fresh()
    scene = bpy.context.scene
    a = mq.create_mannequin("P1")
    cam_data = bpy.data.cameras.new("cam")
    cam = bpy.data.objects.new("cam", cam_data)
    scene.collection.objects.link(cam)
    cam.location = (0.0, -4.0, 1.0)
    cam.rotation_euler = (math.radians(90), 0.0, 0.0)
    scene.camera = cam
    scene.render.engine = 'BLENDER_WORKBENCH'
    scene.render.resolution_x, scene.render.resolution_y = 64, 64
    scene.render.filepath = str(tmp_path / "m.png")
    bpy.ops.render.render(write_still=True)
    img = bpy.data.images.load(str(tmp_path / "m.png"))
    px = np.array(img.pixels[:]).reshape(64, 64, 4)
    centre, corner = px[20:44, 28:36, :3].mean((0, 1)), px[:6, :6, :3].mean((0, 1))
    assert np.abs(centre - corner).max() > 0.1
    del a


# ----------------------------------------------------------------------------- presets

@pytest.mark.parametrize("name", ["mannequin", "rigify_metarig", "rigify_rig", "mixamo",
                                  "ue_mannequin"])
def test_bone_map_presets_load(name):
    bm = bonemap.find_bone_map(name)
    assert bm["name"] == name and set(bm["joints"]) == set(sk.JOINT_NAMES)


@pytest.mark.parametrize("names,expected", [
    (["mixamorig:" + n for n in (
        "Hips LeftUpLeg RightUpLeg Spine LeftLeg RightLeg Spine1 LeftFoot RightFoot Spine2 "
        "LeftToeBase RightToeBase Neck LeftShoulder RightShoulder Head LeftArm RightArm "
        "LeftForeArm RightForeArm LeftHand RightHand HeadTop_End").split()], "mixamo"),
    ("Hips LeftUpLeg RightUpLeg Spine LeftLeg RightLeg Spine1 LeftFoot RightFoot Spine2 "
     "LeftToeBase RightToeBase Neck LeftShoulder RightShoulder Head LeftArm RightArm "
     "LeftForeArm RightForeArm LeftHand RightHand".split(), "mixamo"),
    ("root pelvis spine_01 spine_02 spine_03 clavicle_l upperarm_l lowerarm_l hand_l clavicle_r "
     "upperarm_r lowerarm_r hand_r neck_01 head thigh_l calf_l foot_l ball_l thigh_r calf_r foot_r "
     "ball_r ik_foot_root".split(), "ue_mannequin"),
    ("root pelvis spine_01 spine_02 spine_03 spine_04 spine_05 clavicle_l upperarm_l lowerarm_l "
     "hand_l clavicle_r upperarm_r lowerarm_r hand_r neck_01 neck_02 head thigh_l calf_l foot_l "
     "ball_l thigh_r calf_r foot_r ball_r".split(), "ue_mannequin"),
    (["root", "torso"] + ["ORG-" + b for b in (
        "spine spine.001 spine.002 spine.003 spine.004 spine.005 spine.006 thigh.L shin.L foot.L "
        "toe.L thigh.R shin.R foot.R toe.R shoulder.L upper_arm.L forearm.L hand.L shoulder.R "
        "upper_arm.R forearm.R hand.R").split()] + ["DEF-spine", "DEF-thigh.L"], "rigify_rig"),
])
def test_bone_map_auto_detect(names, expected):
    best, score = bonemap.auto_detect(names)
    assert best == expected and score >= 0.99
    got = bonemap.resolve(expected, names)
    assert len(set(got.values())) == 22


def test_ue5_spine_mapping():
    names = ("root pelvis spine_01 spine_02 spine_03 spine_04 spine_05 clavicle_l upperarm_l "
             "lowerarm_l hand_l clavicle_r upperarm_r lowerarm_r hand_r neck_01 neck_02 head "
             "thigh_l calf_l foot_l ball_l thigh_r calf_r foot_r ball_r").split()
    got = bonemap.resolve("ue_mannequin", names)
    assert (got["spine1"], got["spine2"], got["spine3"]) == ("spine_01", "spine_02", "spine_05")
    ue4 = [n for n in names if n not in ("spine_04", "spine_05", "neck_02")]
    got = bonemap.resolve("ue_mannequin", ue4)
    assert got["spine3"] == "spine_03"


def test_metarig_map_fits_blenders_metarig():
    _fresh()
    ob = _metarig()
    names = [b.name for b in ob.data.bones]
    assert bonemap.auto_detect(names)[0] == "rigify_metarig"
    mapping = bonemap.resolve("rigify_metarig", names)
    assert len(set(mapping.values())) == 22


def test_cmu_bvh_map_fits_blenders_bvh_importer(shared_data):
    """Blender's BVH importer keeps the BVH joint names, so cmu_bvh.json serves its armatures, in
    both CMU naming schemes (ASF names in 18_01, MotionBuilder names in 22_14)."""
    for take in (CMU_PAIR[0], CMU_SQUATS):
        _fresh()
        ob = _import_bvh(shared_data / "cmu" / "pairs" / take)
        names = [b.name for b in ob.data.bones]
        assert bonemap.auto_detect(names) == ("cmu_bvh", 1.0)
        assert len(set(bonemap.resolve("cmu_bvh", names).values())) == 22


# ----------------------------------------------------------------------------- no torch

def test_addon_modules_do_not_import_torch():
    code = ("import sys, bpy\n"
            "import addon.retarget, addon.mannequin\n"
            "assert 'torch' not in sys.modules, 'torch was imported'\n")
    env = dict(os.environ, PYTHONPATH=str(REPO))
    r = subprocess.run([sys.executable, "-c", code], cwd=str(REPO), env=env, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]


def test_daz_friendly_rig_auto_detects_and_follows_the_limbs(shared_data):
    """A Daz-friendly BVH rig (Blender's own BVH import of a salsa file) is detected as daz_bvh, whose
    virtual joints (spine1 = 'hip~abdomen', the toes = 'lFoot@end') play their first bone; a bake
    onto it puts thighs, shins, upper arms and forearms along the source's directions."""
    import addon_utils
    _fresh()
    if not addon_utils.check("io_anim_bvh")[1]:
        bpy.ops.preferences.addon_enable(module="io_anim_bvh")
    bpy.ops.import_anim.bvh(filepath=str(shared_data / "cmu" / "salsa" / "60_12.bvh"),
                            global_scale=bonemap.find_bone_map("daz_bvh")["units_to_m"])
    target = bpy.context.object
    target.animation_data.action = None
    names = [b.name for b in target.data.bones]
    assert bonemap.auto_detect(names) == ("daz_bvh", 1.0)
    mapping = rt.resolve_bone_map(target)
    assert mapping["spine1"] == "hip" and mapping["left_foot"] == "lFoot" and mapping["spine2"] == "abdomen"
    src = synthetic_motion()
    session = rt.RetargetSession(target, None, "take_daz", 1)
    session.append(src)
    tgt = rt.armature_world_joints(target, None, range(1, len(src) + 1))
    limbs = [("left_hip", "left_knee"), ("left_knee", "left_ankle"), ("right_hip", "right_knee"),
             ("right_knee", "right_ankle"), ("left_shoulder", "left_elbow"), ("left_elbow", "left_wrist"),
             ("right_shoulder", "right_elbow"), ("right_elbow", "right_wrist")]
    errs = []
    for a, b in limbs:
        u = src[:, sk.JOINT_INDEX[b]] - src[:, sk.JOINT_INDEX[a]]
        v = tgt[:, sk.JOINT_INDEX[b]] - tgt[:, sk.JOINT_INDEX[a]]
        cos = np.sum(u * v, -1) / (np.linalg.norm(u, axis=-1) * np.linalg.norm(v, axis=-1))
        errs.append(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    errs = np.concatenate(errs)
    assert errs.mean() < 5.0 and np.percentile(errs, 95) < 10.0, (errs.mean(), np.percentile(errs, 95))
