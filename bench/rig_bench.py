"""Retargeting quality and bake cost per rig family: prints one JSON object.

    OMP_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python bench/rig_bench.py [--frames 300] [--out bench/rig_bench.json]

Rigs (all built here, headless, from Blender's own tools): Rigify's human metarig; the rig Rigify
generates from it, animated through its FK controls (``rigify_rig``) and in IK (``rigify_rig_ik``); an
MHX-named stand-in (``mhx``, tests/test_control_rigs.py); a Mixamo-named rig with the FBX importer's
90-degree object rotation and centimetre scale (``mixamo``); a CMU BVH imported with Blender's BVH
importer (``cmu_bvh``, needs ../shared/data, else left out).

Per rig, for a synthetic walk-and-gesture motion (tests/test_retarget.py ``synthetic_motion``) read back
from the bones a character deforms with (the DEF- bones of a generated Rigify rig, the mapped bones
otherwise):
- limb-direction error (degrees, mean and 95th percentile over bones and frames);
- hand and foot position error (cm, mean and max over wrists and ankles): against the scaled source
  after removing the constant root offset (the rig's proportions differ from the source's, so this
  is mostly the proportion mismatch); for the rigs built on the metarig's rest pose, against the
  metarig's own bake (the same proportions: what the control rig or the object transform costs); for
  the IK bake also against the FK bake;
- bake time for the frames (seconds): in one go (live preview off); keying every 12-frame block as it
  arrives (the old live preview); and as the live preview now does (the blocks received, at most every
  ``addon.generation.LIVE_BAKE_INTERVAL_S``, blocks arriving every 50 ms as in the paper's timing).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "tests")]

import bpy  # noqa: E402

from addon import retarget as rt  # noqa: E402
from addon.generation import LIVE_BAKE_INTERVAL_S  # noqa: E402
from intercmdm_core.motion import bonemap  # noqa: E402
from test_control_rigs import DEF_MAP, generated_rigify_rig, mhx_stand_in  # noqa: E402
from test_retarget import _fresh, _metarig, direction_errors, synthetic_motion  # noqa: E402

ENDS = [20, 21, 7, 8]            # wrists, ankles
BLOCK = 12
ARRIVAL_S = 0.05


def mixamo_rig():
    """Rigify's metarig renamed to Mixamo's names, stored like Mixamo's FBX import: the object turned 90
    degrees about X and scaled 0.01, the bones in centimetres (the same rest pose in the world)."""
    import mathutils
    meta = _metarig()
    mapping = bonemap.resolve("rigify_metarig", [b.name for b in meta.data.bones])
    names = {bone: bonemap.find_bone_map("mixamo")["joints"][j][0] for j, bone in mapping.items()}
    M = mathutils.Matrix.Rotation(math.radians(90.0), 4, "X") @ mathutils.Matrix.Scale(0.01, 4)
    bpy.ops.object.mode_set(mode="EDIT")
    inv = M.inverted()
    ebs = meta.data.edit_bones
    new = {eb.name: (inv @ eb.head, inv @ eb.tail, inv.to_3x3() @ eb.z_axis) for eb in ebs}
    for eb in ebs:                     # all at once: a connected child's head moves with its parent's tail
        eb.use_connect = False
    for eb in ebs:
        eb.head, eb.tail = new[eb.name][0], new[eb.name][1]
        eb.align_roll(new[eb.name][2])
    for eb in ebs:
        if eb.name in names:
            eb.name = names[eb.name]
    bpy.ops.object.mode_set(mode="OBJECT")
    meta.matrix_world = M
    return meta


def bvh_rig():
    from test_retarget import _import_bvh
    path = REPO.parent / "shared" / "data" / "cmu" / "pairs" / "18_01_30fps.bvh"
    if not path.is_file():
        path = Path("/work/shared/data/cmu/pairs/18_01_30fps.bvh")
    if not path.is_file():
        return None
    ob = _import_bvh(path)
    ob.animation_data.action = None
    for pb in ob.pose.bones:
        pb.matrix_basis.identity()
    return ob


def bake_times(obj, preset, src):
    """(one go, every block, throttled) seconds for baking ``src`` onto ``obj``."""
    out = []
    for mode in ("whole", "every_block", "throttled"):
        s = rt.RetargetSession(obj, preset, f"bench_{mode}", 1)
        t0 = time.perf_counter()
        if mode == "whole":
            s.append(src)
        elif mode == "every_block":
            for i in range(0, len(src), BLOCK):
                s.append(src[i:i + BLOCK])
        else:
            pending, last = [], None
            for k, i in enumerate(range(0, len(src), BLOCK)):
                pending.append(src[i:i + BLOCK])
                now = k * ARRIVAL_S                      # the clock of a worker sending a block per 50 ms
                if last is None or now - last >= LIVE_BAKE_INTERVAL_S:
                    s.append(np.concatenate(pending))
                    pending, last = [], now
            if pending:
                s.append(np.concatenate(pending))
        out.append(time.perf_counter() - t0)
        bpy.data.actions.remove(s.action)
    return out


def measure(label, obj, preset, src, read_map, fk_ref=None, same_as=None):
    T = len(src)
    s = rt.RetargetSession(obj, preset, f"take_{label}", 1)
    s.append(src)
    got = rt.armature_world_joints(obj, read_map, range(1, T + 1))
    e = direction_errors(src, got)
    scaled = s.scale * src
    off = np.median(got[:, 0] - scaled[:, 0], axis=0)
    pos = np.linalg.norm(got[:, ENDS] - scaled[:, ENDS] - off, axis=-1) * 100
    row = {"rig": label, "preset": preset or bonemap.auto_detect([b.name for b in obj.data.bones])[0],
           "control_rig": s.control.mode if s.control is not None else None, "warnings": len(s.warnings),
           "dir_mean_deg": round(float(e.mean()), 4), "dir_p95_deg": round(float(np.percentile(e, 95)), 4),
           "hands_feet_vs_source_cm_mean": round(float(pos.mean()), 3),
           "hands_feet_vs_source_cm_max": round(float(pos.max()), 3)}
    if same_as is not None:            # the metarig's bake: the same proportions, so the same positions
        d = np.linalg.norm(got[:, ENDS] - same_as[:, ENDS], axis=-1) * 100
        row["hands_feet_vs_metarig_cm_mean"] = round(float(d.mean()), 4)
        row["hands_feet_vs_metarig_cm_max"] = round(float(d.max()), 4)
    if fk_ref is not None:
        d = np.linalg.norm(got[:, ENDS] - fk_ref[:, ENDS], axis=-1) * 100
        row["hands_feet_vs_fk_cm_mean"] = round(float(d.mean()), 4)
        row["hands_feet_vs_fk_cm_max"] = round(float(d.max()), 4)
    whole, every, throttled = bake_times(obj, preset, src)
    row.update(bake_s=round(whole, 3), bake_live_every_block_s=round(every, 3),
               bake_live_throttled_s=round(throttled, 3))
    bpy.data.actions.remove(s.action)
    return row, got


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--out", default="")
    a = ap.parse_args(argv)
    src = synthetic_motion(a.frames)
    rows = []
    _fresh()
    row, ref = measure("metarig", _metarig(), "rigify_metarig", src, "rigify_metarig")
    rows.append(row)
    rig = generated_rigify_rig()
    row, fk = measure("rigify_generated_fk", rig, "rigify_rig", src, DEF_MAP, same_as=ref)
    rows.append(row)
    rows.append(measure("rigify_generated_ik", rig, "rigify_rig_ik", src, DEF_MAP, fk_ref=fk, same_as=ref)[0])
    rows.append(measure("mhx_stand_in", mhx_stand_in(), "mhx", src, "mhx", same_as=ref)[0])
    _fresh()
    rows.append(measure("mixamo_fbx_style", mixamo_rig(), "mixamo", src, "mixamo", same_as=ref)[0])
    _fresh()
    ob = bvh_rig()
    if ob is not None:
        rows.append(measure("cmu_bvh_import", ob, "cmu_bvh", src, "cmu_bvh")[0])
    out = {"frames": a.frames, "fps": 30, "live_bake_interval_s": LIVE_BAKE_INTERVAL_S, "rigs": rows}
    text = json.dumps(out, indent=1)
    if a.out:
        Path(a.out).write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
