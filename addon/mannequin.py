"""The bundled SMPL-22 mannequin: an armature with a simple skinned body, so renders show the people.

``create_mannequin(name, collection=None, color=None)`` builds

- an armature whose 22 bones are named after the SMPL joints (``skeleton.JOINT_NAMES``: ``pelvis``,
  ``left_hip``, ...), parented as ``skeleton.PARENTS``, with its rest pose taken from
  ``skeleton.REST_OFFSETS`` converted to Blender axes with the project's world transform
  ``(x, y, z) -> (x, -z, y)`` (y-up facing +Z becomes z-up facing -Y, left stays +X). Each bone's
  head is its joint; its tail is its primary child joint (``skeleton.PRIMARY_CHILD``; the pelvis
  points at spine1), and leaves (head, wrists, toes) continue their parent's direction. The body is
  lifted so that the ankles stand ``ANKLE_HEIGHT`` above the floor (``z = 0``). Note that this rest
  pose is HumanML3D's canonical one (arms hanging straight down from the collars); the retargeter
  copes with any rest pose, and animated the mannequin takes the source's proportions of directions.
- one mesh child ``<name>_body`` made of rounded pieces (ellipsoids) per bone segment plus a head,
  hands and feet, rigidly skinned to the bones (vertex groups named as the bones, an Armature
  modifier), with a material whose viewport colour (Workbench) and base colour (Eevee/Cycles) is
  ``color``. ``PERSON_COLORS`` gives two distinct colours for person 1 and person 2.

The bone map for it is the preset ``mannequin`` (identity names). Imports bpy/bmesh/numpy only.
"""
from __future__ import annotations

import numpy as np

import bmesh
import bpy
import mathutils

try:  # inside the installed extension
    from ..intercmdm_core.motion import skeleton as _sk
except ImportError:  # tests / scripts with the repository root on sys.path
    from intercmdm_core.motion import skeleton as _sk

__all__ = ["PERSON_COLORS", "ANKLE_HEIGHT", "BONE_MAP", "create_mannequin", "mannequin_rest_joints"]

#: RGBA of person 1 (blue) and person 2 (orange)
PERSON_COLORS = ((0.16, 0.42, 0.90, 1.0), (0.95, 0.45, 0.12, 1.0))
#: height of the ankle joints above the floor in the rest pose (metres)
ANKLE_HEIGHT = 0.08
#: name of the bone-map preset for the mannequin
BONE_MAP = "mannequin"

_C = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])   # ours -> Blender

# segment parent(j) -> j: (lateral radius, depth radius, extra half-length at each end), weighted
# to the parent's bone
_SEGMENT_SHAPE = {
    "left_hip": (0.085, 0.075, 0.03), "right_hip": (0.085, 0.075, 0.03),
    "spine1": (0.135, 0.095, 0.03), "spine2": (0.14, 0.10, 0.03), "spine3": (0.15, 0.10, 0.05),
    "left_knee": (0.075, 0.075, 0.03), "right_knee": (0.075, 0.075, 0.03),
    "left_ankle": (0.055, 0.055, 0.02), "right_ankle": (0.055, 0.055, 0.02),
    "neck": (0.06, 0.06, 0.02), "left_collar": (0.055, 0.055, 0.02),
    "right_collar": (0.055, 0.055, 0.02), "head": (0.05, 0.05, 0.02),
    "left_shoulder": (0.05, 0.05, 0.02), "right_shoulder": (0.05, 0.05, 0.02),
    "left_elbow": (0.048, 0.048, 0.025), "right_elbow": (0.048, 0.048, 0.025),
    "left_wrist": (0.04, 0.04, 0.02), "right_wrist": (0.04, 0.04, 0.02),
}
_LEAF_LENGTH = {"head": 0.2, "left_wrist": 0.08, "right_wrist": 0.08, "left_foot": 0.05,
                "right_foot": 0.05}


def mannequin_rest_joints():
    """Rest joints of the mannequin in Blender coordinates, float64 ``[22, 3]`` (armature space)."""
    rest = np.asarray(_sk.rest_joints(), dtype=np.float64)
    ankles = rest[[_sk.JOINT_INDEX["left_ankle"], _sk.JOINT_INDEX["right_ankle"]], 1]
    rest[:, 1] += ANKLE_HEIGHT - ankles.min()
    return rest @ _C.T


def _bone_tails(joints):
    names = _sk.JOINT_NAMES
    tails = np.empty_like(joints)
    for j, name in enumerate(names):
        c = _sk.PRIMARY_CHILD[j]
        if name == "pelvis":
            c = _sk.JOINT_INDEX["spine1"]
        if c >= 0:
            tails[j] = joints[c]
            continue
        p = _sk.PARENTS[j]
        if name == "head":
            d = np.array([0.0, 0.0, 1.0])
        else:
            d = joints[j] - joints[p]
            d = d / np.linalg.norm(d)
        tails[j] = joints[j] + _LEAF_LENGTH[name] * d
    return tails


def _frame_along(z, lateral=np.array([1.0, 0.0, 0.0])):
    """A rotation whose z axis is ``z`` and whose x axis is as close as possible to ``lateral``."""
    z = z / np.linalg.norm(z)
    x = lateral - np.dot(lateral, z) * z
    if np.linalg.norm(x) < 1e-3:
        x = np.array([0.0, 1.0, 0.0]) - z[1] * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], 1)


def _ellipsoid(bm, deform, group, center, rot, radii, segments=(16, 10)):
    M = np.eye(4)
    M[:3, :3] = rot @ np.diag(radii)
    M[:3, 3] = center
    res = bmesh.ops.create_uvsphere(bm, u_segments=segments[0], v_segments=segments[1], radius=1.0,
                                    matrix=mathutils.Matrix(M.tolist()))
    for v in res["verts"]:
        v[deform][group] = 1.0


def _build_body(mesh, joints):
    names = _sk.JOINT_NAMES
    idx = _sk.JOINT_INDEX
    bm = bmesh.new()
    deform = bm.verts.layers.deform.verify()
    for j, name in enumerate(names):
        p = _sk.PARENTS[j]
        if p < 0 or name in ("left_foot", "right_foot"):
            continue
        a, b = joints[p], joints[j]
        seg = b - a
        L = float(np.linalg.norm(seg))
        rx, ry, extra = _SEGMENT_SHAPE[name]
        half = 0.5 * L + extra
        _ellipsoid(bm, deform, p, 0.5 * (a + b), _frame_along(seg), (rx, ry, half))
    # head
    h = joints[idx["head"]]
    _ellipsoid(bm, deform, idx["head"], h + np.array([0.0, -0.02, 0.08]), np.eye(3),
               (0.085, 0.10, 0.11))
    # hands: along the forearm, past the wrist
    for side in ("left", "right"):
        w, e = joints[idx[f"{side}_wrist"]], joints[idx[f"{side}_elbow"]]
        d = (w - e) / np.linalg.norm(w - e)
        _ellipsoid(bm, deform, idx[f"{side}_wrist"], w + 0.07 * d, _frame_along(d),
                   (0.045, 0.025, 0.085))
    # feet: from behind the ankle to past the toe, sole on the floor
    for side in ("left", "right"):
        an, toe = joints[idx[f"{side}_ankle"]], joints[idx[f"{side}_foot"]]
        d = toe - an
        d[2] = 0.0
        d /= np.linalg.norm(d)
        back, front = an - 0.06 * d, toe + 0.05 * d
        center = 0.5 * (back + front)
        center[2] = 0.045
        _ellipsoid(bm, deform, idx[f"{side}_ankle"], center, _frame_along(d),
                   (0.05, 0.045, 0.5 * float(np.linalg.norm(front - back))))
    bm.to_mesh(mesh)
    bm.free()
    if hasattr(mesh, "shade_smooth"):
        mesh.shade_smooth()
    else:  # pragma: no cover - Blender < 4.1
        mesh.polygons.foreach_set("use_smooth", [True] * len(mesh.polygons))
    mesh.update()


def _material(name, color):
    mat = bpy.data.materials.new(name)
    mat.diffuse_color = color
    mat.roughness = 0.6
    try:
        if not mat.node_tree and hasattr(mat, "use_nodes"):
            mat.use_nodes = True
        bsdf = mat.node_tree.nodes.get("Principled BSDF") if mat.node_tree else None
        if bsdf is not None:
            bsdf.inputs["Base Color"].default_value = color
    except (AttributeError, KeyError, TypeError):  # pragma: no cover - older node layouts
        pass
    return mat


def create_mannequin(name: str = "Mannequin", collection=None, color=None, *, location=(0.0, 0.0, 0.0),
                     with_body: bool = True):
    """Add an SMPL-22 mannequin (armature + skinned body mesh) and return the armature object.

    ``collection``: where to link both objects (default: the scene's master collection).
    ``color``: RGB or RGBA of the body (default ``PERSON_COLORS[0]``; use ``PERSON_COLORS[1]`` for
    person 2). ``location``: the armature object's location. The active object and mode are
    restored afterwards.
    """
    if color is None:
        color = PERSON_COLORS[0]
    color = tuple(float(c) for c in color)
    if len(color) == 3:
        color = color + (1.0,)
    if len(color) != 4:
        raise ValueError(f"color must be RGB or RGBA, got {color!r}")
    scene = bpy.context.scene
    if collection is None:
        collection = scene.collection
    view_layer = bpy.context.view_layer

    prev_active = view_layer.objects.active
    prev_mode = prev_active.mode if prev_active is not None else 'OBJECT'
    if prev_mode != 'OBJECT':
        bpy.ops.object.mode_set(mode='OBJECT')

    arm = bpy.data.armatures.new(name)
    arm.display_type = 'OCTAHEDRAL'
    obj = bpy.data.objects.new(name, arm)
    obj.location = location
    obj.show_in_front = True
    collection.objects.link(obj)
    view_layer.update()

    joints = mannequin_rest_joints()
    tails = _bone_tails(joints)
    view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode='EDIT')
    try:
        ebs = []
        for j, jname in enumerate(_sk.JOINT_NAMES):
            eb = arm.edit_bones.new(jname)
            eb.head = joints[j].tolist()
            eb.tail = tails[j].tolist()
            eb.roll = 0.0
            p = _sk.PARENTS[j]
            if p >= 0:
                eb.parent = ebs[p]
                eb.use_connect = False
            ebs.append(eb)
    finally:
        bpy.ops.object.mode_set(mode='OBJECT')
    for pb in obj.pose.bones:
        pb.rotation_mode = 'QUATERNION'
    obj["intercmdm_mannequin"] = True
    obj["intercmdm_bone_map"] = BONE_MAP

    if with_body:
        mesh = bpy.data.meshes.new(f"{name}_body")
        _build_body(mesh, joints)
        body = bpy.data.objects.new(f"{name}_body", mesh)
        for jname in _sk.JOINT_NAMES:
            body.vertex_groups.new(name=jname)
        body.parent = obj
        mod = body.modifiers.new("Armature", 'ARMATURE')
        mod.object = obj
        mat = _material(f"{name}_material", color)
        mesh.materials.append(mat)
        body.color = color
        collection.objects.link(body)

    if prev_active is not None:
        view_layer.objects.active = prev_active
        if prev_mode != 'OBJECT':
            try:
                bpy.ops.object.mode_set(mode=prev_mode)
            except (RuntimeError, TypeError):  # pragma: no cover - a mode the object cannot re-enter
                pass
    return obj
