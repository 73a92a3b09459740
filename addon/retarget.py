"""Retargeting: 22 SMPL-style joints -> keyframes on any humanoid armature, and back.

Logic only (no UI). Imports ``bpy``, ``mathutils`` and numpy; never torch. The bone map comes from
``intercmdm_core.motion.bonemap`` (the same JSON presets the core's BVH loader reads).

Frames and axes
---------------
Our joints are y-up metres, the body facing +Z with its left at +X (``docs/ARCHITECTURE.md``).
Blender is z-up. Every person goes through the same world transform::

    world = world_matrix @ C @ p        C: (x, y, z) -> (x, -z, y)

so our +Z facing becomes Blender's -Y (a body facing +Z in our frame faces the camera of Blender's
Front view) and our floor ``y = 0`` is Blender's ``z = 0``. This is also exactly the axis conversion
Blender's BVH importer applies with its defaults (forward -Z, up Y), so a BVH imported by Blender
and read back with :func:`armature_world_joints` gives our frame directly. ``world_matrix``
(default identity) may place the pair anywhere; it must be rigid (optionally uniform scale) and
should be the same for both people. The armature object's own transform is compensated: the
joints land at their world positions whatever the object's location/rotation/scale.

Solving the rotations
---------------------
Against the target's own rest pose (any bone roll, T- or A-pose, any bone axis): for each mapped bone
``b`` (joint ``j``), its *aim* is the vector, in armature space at rest, from its head to the head of
the bone mapped to ``j``'s child joint (not the bone's own y axis). The armature-space delta rotation
``Q_b`` (posed = ``Q_b @`` rest) is built top-down:

1. ``Q_b`` starts as the parent's delta (so unmapped intermediate bones keep their rest pose relative
   to their parent, and their children follow rigidly);
2. a minimal swing turns the inherited aim onto the source joint direction (exact direction);
3. a twist about that direction fixes the remaining degree of freedom:

   - pelvis, spine1, spine2, spine3: the left-right axis, interpolated from the hips
     (``left_hip - right_hip``) at the pelvis to the shoulders at spine3, so the torso keeps its
     facing and a twisted torso is spread over the spine instead of spinning;
   - thighs and upper arms: the bend direction of the knee / elbow (its pole), so knees and elbows
     bend in their hinge plane; the rest pole is taken from the rig's rest bend when there is one,
     else knees point forward and elbows backward; the twist fades out as the limb straightens;
   - other bones (shins, forearms, feet, collars, neck): none (swing from the parent only);
   - leaves (head, wrists, toes): no direction in SMPL-22, they keep their rest pose relative to
     their parent.

Degenerate segments (a mapped child whose head coincides with the bone's, in the rig's rest or in
the source, e.g. CMU's LowerBack at the hips) are skipped: the bone aims at the next joint down the
chain instead, or just inherits.

Root and feet
-------------
``root_scale="auto"``: ``s`` = target leg length / source leg length (hip -> knee -> ankle, the
target at rest in world units, the source's median over the take): a pose-independent proxy of the
hip-height ratio. The source is scaled by ``s`` about ``anchor`` (a point on the floor, our frame,
default the origin; the same anchor for both people keeps their relative placement and facing), so
root trajectories are ``s`` times the source's. Then a per-frame root correction keeps ground
contact (``ground=True``): the target's lowest foot joint (ankles and toes, a soft minimum over the
source's foot heights) is put at the scaled source's height, so the feet stand on the floor where
the source's do. With ``foot_lock=True`` the same weights lock the feet horizontally: the root moves
so that the low (planted) foot keeps the scaled source's velocity, i.e. it does not slide when the
rig's proportions differ from the source's (a leaky accumulation, so the root never drifts more than
the proportion mismatch). The root correction is a few centimetres for human proportions, plus a
constant where the rig puts its pelvis joint elsewhere relative to its hips.

Baking
------
Each bake creates a NEW action (``bpy.data.actions.new``; Blender appends ``.001`` on a name clash),
assigns it to the armature in its own slot (Blender 4.4+ slotted actions; plain ``Action.fcurves`` on
4.2/4.3) and never edits or deletes existing actions. The new action has a fake user, so no take is
lost when a later take replaces it on the armature and the file is saved; if the action that was
assigned before would be left without users, it gets a fake user too.
Keys are written with ``keyframe_points.add`` + ``foreach_set("co", ...)``, LINEAR interpolation,
then ``fcurve.update()``. Rotation channels follow each pose bone's ``rotation_mode``
(quaternion with sign continuity, Euler with ``make_compatible``-style continuity, axis-angle).
Keyed bones: every mapped bone and every ancestor of one (unmapped ones get their rest pose, so no
stale pose from another action leaks in); locations of unconnected keyed bones (zero except the
root).

Frame rate: the motion is 30 fps (``source_fps``); a session keys at ``fps`` (default the scene's
``fps / fps_base``), resampling each block linearly (:class:`Resampler`), so a take keeps its length
in seconds in any scene.

Control rigs: when the bone-map preset has a ``control_rig`` section and the armature has its
controls (a generated Rigify rig, MHX), the mapped bones are solved over the SMPL joint tree and the
controls are keyed instead, through the rig's own mechanism (``addon/control_rig.py``).

Assumptions: bones inherit rotation from their parents as usual (``use_inherit_rotation=False`` is
handled); constraints and drivers on the mapped bones are not compensated (they are reported in
``RetargetSession.warnings``). The target is treated in Blender units as metres.
"""
from __future__ import annotations

import math

import numpy as np

import bpy
import mathutils

from . import control_rig as _control

try:  # inside the installed extension: <ext>/addon/retarget.py next to <ext>/intercmdm_core/
    from ..intercmdm_core.motion import bonemap as _bonemap
    from ..intercmdm_core.motion import skeleton as _sk
    from ..intercmdm_core.motion import cleanup as _cleanup
except ImportError:  # tests / scripts with the repository root on sys.path
    from intercmdm_core.motion import bonemap as _bonemap
    from intercmdm_core.motion import skeleton as _sk
    from intercmdm_core.motion import cleanup as _cleanup

__all__ = [
    "scene_fps", "frames_at_rate", "frame_at_rate", "Resampler", "bone_map_preset", "OUR_TO_BLENDER", "to_blender", "from_blender", "resolve_bone_map", "retarget", "retarget_pair",
    "RetargetSession", "armature_world_joints", "pair_anchor", "new_action",
]

JOINT_NAMES = _sk.JOINT_NAMES
J = _sk.JOINT_INDEX
NUM_JOINTS = _sk.NUM_JOINTS

#: our frame (y-up, facing +Z) -> Blender world (z-up, facing -Y): (x, y, z) -> (x, -z, y)
OUR_TO_BLENDER = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

# joints the solver must have as distinct bones (a bone map may give several joints one bone;
# the root-most of them then plays it, the others are skipped)
REQUIRED_JOINTS = ("pelvis", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle",
                   "right_ankle", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
                   "left_wrist", "right_wrist")

# where each joint aims: the first usable joint of its list (see module docstring)
_SPINE_UP = ("spine1", "spine2", "spine3", "neck", "head")
_AIM = {
    "pelvis": _SPINE_UP,
    "spine1": _SPINE_UP[1:],
    "spine2": _SPINE_UP[2:],
    "spine3": _SPINE_UP[3:],
    "neck": ("head",),
    "left_hip": ("left_knee",), "right_hip": ("right_knee",),
    "left_knee": ("left_ankle",), "right_knee": ("right_ankle",),
    "left_ankle": ("left_foot",), "right_ankle": ("right_foot",),
    "left_collar": ("left_shoulder",), "right_collar": ("right_shoulder",),
    "left_shoulder": ("left_elbow",), "right_shoulder": ("right_elbow",),
    "left_elbow": ("left_wrist",), "right_elbow": ("right_wrist",),
}
# torso twist: fraction of the way from the hips' left-right axis to the shoulders'
_TORSO_ALPHA = {"pelvis": 0.0, "spine1": 1.0 / 3.0, "spine2": 2.0 / 3.0, "spine3": 1.0}
# limb twist from the bend: joint -> (middle joint, end joint, default pole: +1 forward, -1 back)
_POLE = {
    "left_hip": ("left_knee", "left_ankle", 1.0), "right_hip": ("right_knee", "right_ankle", 1.0),
    "left_shoulder": ("left_elbow", "left_wrist", -1.0),
    "right_shoulder": ("right_elbow", "right_wrist", -1.0),
}
_FOOT_JOINTS = tuple(_sk.FOOT_JOINTS)      # left ankle, left toe, right ankle, right toe
_LEGS = (("left_hip", "left_knee", "left_ankle"), ("right_hip", "right_knee", "right_ankle"))

_EPS_SRC_M = 5e-3        # a source segment shorter than this (metres, median) is degenerate
_EPS_REST_REL = 5e-3     # a rest segment shorter than this fraction of the leg length is degenerate
_SIN_BEND_LO = math.sin(math.radians(5.0))    # the pole twist fades in between these bends
_SIN_BEND_HI = math.sin(math.radians(25.0))
_SIN_REST_BENT = math.sin(math.radians(8.0))  # a rest limb bent more than this gives its own pole
_FOOT_TAU_M = 0.02       # soft-minimum temperature over foot heights (metres, scaled)
_LOCK_LEAK_S = 1.0       # time constant pulling the foot-lock offset back (seconds)
_FPS = 30                # the project's frame rate (docs/ARCHITECTURE.md)


# ----------------------------------------------------------------------------- frame rates

def scene_fps(scene=None) -> float:
    """The true frame rate of ``scene`` (default: the current one): ``fps / fps_base``."""
    scene = scene or bpy.context.scene
    return float(scene.render.fps) / float(scene.render.fps_base or 1.0)


def frames_at_rate(n: int, src_fps: float = _FPS, dst_fps: float = _FPS) -> int:
    """How many frames at ``dst_fps`` a take of ``n`` frames at ``src_fps`` keys (frame 0 on frame 0,
    the last one no later than the source's last: the same length in seconds, to within a frame)."""
    if n <= 0:
        return 0
    return int(math.floor((n - 1) * dst_fps / src_fps + 1e-9)) + 1


def frame_at_rate(f: float, src_fps: float = _FPS, dst_fps: float = _FPS) -> int:
    """The ``dst_fps`` frame offset nearest to source frame offset ``f`` (the same time)."""
    return int(round(f * dst_fps / src_fps))


class Resampler:
    """Streaming linear resampling of joint frames ``[n, 22, 3]`` from ``src_fps`` to ``dst_fps``:
    output frame ``k`` is the source at time ``k / dst_fps`` (interpolated between its two nearest
    frames); ``push`` returns the output frames the frames received so far cover."""

    def __init__(self, src_fps: float, dst_fps: float):
        if not (src_fps > 0 and dst_fps > 0):
            raise ValueError(f"frame rates must be positive, got {src_fps} and {dst_fps}")
        self.ratio = float(src_fps) / float(dst_fps)
        self.received = 0
        self.emitted = 0
        self._last = None

    def push(self, P):
        P = np.asarray(P, dtype=np.float64)
        if self.ratio == 1.0:
            self.received += len(P)
            self.emitted += len(P)
            return P
        buf = P if self._last is None else np.concatenate([self._last[None], P])
        base = self.received - (0 if self._last is None else 1)
        self.received += len(P)
        kmax = int(math.floor((self.received - 1) / self.ratio + 1e-9))
        ks = np.arange(self.emitted, kmax + 1)
        s = ks * self.ratio - base
        i0 = np.clip(np.floor(s + 1e-9).astype(int), 0, len(buf) - 1)
        i1 = np.minimum(i0 + 1, len(buf) - 1)
        w = np.clip(s - i0, 0.0, 1.0)[:, None, None]
        self.emitted = kmax + 1
        self._last = P[-1]
        return buf[i0] * (1.0 - w) + buf[i1] * w


# ----------------------------------------------------------------------------- frames

def to_blender(p, world_matrix=None):
    """Our frame ``[..., 3]`` -> Blender world coordinates (see the module docstring)."""
    p = np.asarray(p, dtype=np.float64)
    out = p @ OUR_TO_BLENDER.T
    if world_matrix is not None:
        W = np.asarray(world_matrix, dtype=np.float64)
        out = out @ W[:3, :3].T + W[:3, 3]
    return out


def from_blender(P, world_matrix=None):
    """Blender world coordinates ``[..., 3]`` -> our frame (inverse of :func:`to_blender`)."""
    P = np.asarray(P, dtype=np.float64)
    if world_matrix is not None:
        Wi = np.linalg.inv(np.asarray(world_matrix, dtype=np.float64))
        P = P @ Wi[:3, :3].T + Wi[:3, 3]
    return P @ OUR_TO_BLENDER


def pair_anchor(joints_p1, joints_p2):
    """A common scaling anchor for two people: the floor point below the midpoint of their pelvises
    on the first frame (our frame). Pass it as ``anchor=`` to both bakes."""
    a = np.asarray(joints_p1, dtype=np.float64)[0, 0]
    b = np.asarray(joints_p2, dtype=np.float64)[0, 0]
    m = 0.5 * (a + b)
    return np.array([m[0], 0.0, m[2]])


# ----------------------------------------------------------------------------- small math

def _unit(v, eps=1e-12):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, eps), n[..., 0]


def _skew(v):
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1),
                     np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def _swing(a, b):
    """Minimal rotations ``[n, 3, 3]`` taking unit vectors ``a`` onto unit vectors ``b`` (``[n, 3]``)."""
    v = np.cross(a, b)
    c = np.sum(a * b, axis=-1)
    K = _skew(v)
    eye = np.broadcast_to(np.eye(3), K.shape)
    safe = c > -1.0 + 1e-6
    R = eye + K + (K @ K) / np.where(safe, 1.0 + c, 1.0)[..., None, None]
    if not np.all(safe):  # opposite vectors: half turn about any axis perpendicular to a
        e = np.eye(3)[np.argmin(np.abs(a), axis=-1)]
        u, _ = _unit(np.cross(a, e))
        half = 2.0 * u[..., :, None] * u[..., None, :] - eye
        R = np.where(safe[..., None, None], R, half)
    return R


def _axis_angle(axis, angle):
    """Rotations ``[n, 3, 3]`` about unit ``axis [n, 3]`` by ``angle [n]`` (Rodrigues)."""
    K = _skew(axis)
    s = np.sin(angle)[..., None, None]
    c = np.cos(angle)[..., None, None]
    return np.eye(3) + s * K + (1.0 - c) * (K @ K)


def _mat_to_quat(R):
    """Rotation matrices ``[n, 3, 3]`` -> unit quaternions ``[n, 4]`` (w, x, y, z)."""
    n = R.shape[0]
    q = np.empty((n, 4))
    tr = R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2]
    cases = np.stack([tr, R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]], -1).argmax(-1)
    for k in range(4):
        m = cases == k
        if not np.any(m):
            continue
        r = R[m]
        if k == 0:
            s = np.sqrt(np.maximum(1.0 + r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2], 1e-12)) * 2.0
            q[m] = np.stack([0.25 * s, (r[:, 2, 1] - r[:, 1, 2]) / s, (r[:, 0, 2] - r[:, 2, 0]) / s,
                             (r[:, 1, 0] - r[:, 0, 1]) / s], -1)
        elif k == 1:
            s = np.sqrt(np.maximum(1.0 + r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2], 1e-12)) * 2.0
            q[m] = np.stack([(r[:, 2, 1] - r[:, 1, 2]) / s, 0.25 * s, (r[:, 0, 1] + r[:, 1, 0]) / s,
                             (r[:, 0, 2] + r[:, 2, 0]) / s], -1)
        elif k == 2:
            s = np.sqrt(np.maximum(1.0 + r[:, 1, 1] - r[:, 0, 0] - r[:, 2, 2], 1e-12)) * 2.0
            q[m] = np.stack([(r[:, 0, 2] - r[:, 2, 0]) / s, (r[:, 0, 1] + r[:, 1, 0]) / s, 0.25 * s,
                             (r[:, 1, 2] + r[:, 2, 1]) / s], -1)
        else:
            s = np.sqrt(np.maximum(1.0 + r[:, 2, 2] - r[:, 0, 0] - r[:, 1, 1], 1e-12)) * 2.0
            q[m] = np.stack([(r[:, 1, 0] - r[:, 0, 1]) / s, (r[:, 0, 2] + r[:, 2, 0]) / s,
                             (r[:, 1, 2] + r[:, 2, 1]) / s, 0.25 * s], -1)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return q


def _quat_continuity(q, prev=None):
    """Flip quaternion signs so that consecutive ones have a positive dot product."""
    q = q.copy()
    last = prev
    for i in range(q.shape[0]):
        if last is not None and float(np.dot(q[i], last)) < 0.0:
            q[i] = -q[i]
        last = q[i]
    return q


def _check_joints(joints):
    P = np.asarray(joints, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] != (NUM_JOINTS, 3) or P.shape[0] < 1:
        raise ValueError(f"joints must be [T, {NUM_JOINTS}, 3] with T >= 1, got {list(P.shape)}")
    if not np.all(np.isfinite(P)):
        raise ValueError("joints contain NaN or inf")
    return P


# ----------------------------------------------------------------------------- bone maps

def resolve_bone_map(armature_obj, bone_map=None) -> dict:
    """``{smpl_joint: bone_name}`` for ``armature_obj``.

    ``bone_map``: a preset name (a user or shipped preset, see ``bonemap``), a path to a bone-map JSON, a
    bone-map dict (``{"joints": {...}}``), an already resolved ``{joint: bone}`` dict, or ``None`` to
    auto-detect the best preset from the bone names. Raises ``ValueError`` naming the armature and
    every joint that has no bone (an armature that is not mappable).
    """
    if armature_obj is None or getattr(armature_obj, "type", None) != 'ARMATURE':
        raise ValueError(f"{getattr(armature_obj, 'name', armature_obj)!r} is not an armature object")
    names = [b.name for b in armature_obj.data.bones]
    label = f"armature {armature_obj.name!r}"
    if bone_map is None:
        preset, score = _bonemap.auto_detect(names)
        if preset is None:
            raise ValueError(f"{label} is not mappable: no bone-map preset matches its bones "
                             f"(pick or make a bone map)")
        bone_map = preset
    if (isinstance(bone_map, dict) and "joints" not in bone_map
            and all(k in J for k in bone_map)):
        present = set(names)
        missing = [j for j in JOINT_NAMES
                   if not isinstance(bone_map.get(j), str) or bone_map[j] not in present]
        if missing:
            raise ValueError(f"{label} is not mappable: no bone for {len(missing)} joint(s): "
                             + ", ".join(f"{j} ({bone_map.get(j)!r})" for j in missing))
        return {j: bone_map[j] for j in JOINT_NAMES}
    if isinstance(bone_map, str):
        bone_map = _bonemap.find_bone_map(bone_map)
    try:
        resolved = _bonemap.resolve(bone_map, names)
    except ValueError as e:
        raise ValueError(f"{label} is not mappable: {e}") from None
    # a virtual entry (``a~b``, ``a@end``: a joint the rig has no bone for) plays its first bone here,
    # which it then shares with another joint: the root-most joint drives that bone (see _Rig)
    return {j: _bonemap.virtual_parts(b)[1][0] for j, b in resolved.items()}


def bone_map_preset(armature_obj, bone_map=None):
    """The preset dict behind ``bone_map`` as :func:`resolve_bone_map` reads it (a preset name or path,
    a bone-map dict, or ``None``: the preset detected from the bone names); ``None`` for an already
    resolved ``{joint: bone}`` dict or when nothing is detected."""
    if bone_map is None:
        name, _ = _bonemap.auto_detect([b.name for b in armature_obj.data.bones])
        return _bonemap.find_bone_map(name) if name else None
    if isinstance(bone_map, str):
        return _bonemap.find_bone_map(bone_map)
    if isinstance(bone_map, dict) and "joints" in bone_map:
        return bone_map
    return None


# ----------------------------------------------------------------------------- the rig

class _Rig:
    """Rest data of an armature as numpy, in parent-first order."""

    def __init__(self, obj, mapping: dict, joint_tree: bool = False):
        """``joint_tree``: solve over the mapped bones only, each the child of the bone of its SMPL
        parent joint (a control rig's followed bones, whose real parents are its mechanism)."""
        self.obj = obj
        bones = obj.data.bones
        order = []
        if joint_tree:
            for j in JOINT_NAMES:
                b = bones[mapping[j]]
                if b not in order:
                    order.append(b)
            self.names = [b.name for b in order]
            self.index = {n: i for i, n in enumerate(self.names)}
            up = {}
            for j in JOINT_NAMES:
                k = _sk.PARENTS[J[j]]
                while k >= 0 and mapping[JOINT_NAMES[k]] == mapping[j]:
                    k = _sk.PARENTS[k]
                up.setdefault(mapping[j], self.index[mapping[JOINT_NAMES[k]]] if k >= 0 else -1)
            self.parent = np.array([up[n] for n in self.names])
        else:
            stack = [b for b in bones if b.parent is None][::-1]
            while stack:
                b = stack.pop()
                order.append(b)
                stack.extend(list(b.children)[::-1])
            self.names = [b.name for b in order]
            self.index = {n: i for i, n in enumerate(self.names)}
            self.parent = np.array([self.index[b.parent.name] if b.parent else -1 for b in order])
        self.R = np.array([np.array(b.matrix_local.to_3x3()) for b in order], dtype=np.float64)
        self.h = np.array([tuple(b.head_local) for b in order], dtype=np.float64)
        self.connected = [bool(b.use_connect) and not joint_tree for b in order]
        self.inherit_rot = [bool(b.use_inherit_rotation) or joint_tree for b in order]
        self.local_loc = [bool(b.use_local_location) for b in order]
        self.M = np.array(obj.matrix_world, dtype=np.float64)
        self.Minv = np.linalg.inv(self.M)

        # joint -> bone index; a bone given to several joints plays the root-most one
        self.mapping = dict(mapping)
        self.bone_of = {}
        taken = {}
        for j in JOINT_NAMES:
            bi = self.index[mapping[j]]
            if bi in taken:
                continue
            taken[bi] = j
            self.bone_of[j] = bi
        self.joint_of = {bi: j for j, bi in self.bone_of.items()}
        lost = [j for j in REQUIRED_JOINTS if j not in self.bone_of]
        if lost:
            raise ValueError(f"armature {obj.name!r} is not mappable: joint(s) {', '.join(lost)} "
                             f"share a bone with another joint ("
                             + ", ".join(f"{j} -> {mapping[j]!r}" for j in lost) + ")")

        # ancestors-or-self of the mapped bones, in parent-first order
        rel = set()
        for bi in self.bone_of.values():
            while bi >= 0 and bi not in rel:
                rel.add(bi)
                bi = int(self.parent[bi])
        self.relevant = [i for i in range(len(order)) if i in rel]
        self.pelvis = self.bone_of["pelvis"]
        t = self.pelvis
        while self.connected[t] and self.parent[t] >= 0:
            t = int(self.parent[t])
        self.translation_bone = t
        self.pelvis_subtree = set()
        for i in self.relevant:
            k = i
            while k >= 0 and k != self.pelvis:
                k = int(self.parent[k])
            if k == self.pelvis:
                self.pelvis_subtree.add(i)

    def is_descendant(self, child_bone: int, bone: int) -> bool:
        k = int(self.parent[child_bone])
        while k >= 0:
            if k == bone:
                return True
            k = int(self.parent[k])
        return False

    def rest_joint(self, j: str):
        """Armature-space rest head of the bone mapped to joint ``j``."""
        return self.h[self.index[self.mapping[j]]]

    def leg_length_world(self) -> float:
        lin = self.M[:3, :3]
        tot = 0.0
        for hip, knee, ankle in _LEGS:
            a, b, c = (self.rest_joint(x) @ lin.T for x in (hip, knee, ankle))
            tot += np.linalg.norm(b - a) + np.linalg.norm(c - b)
        return tot / 2.0


def _leg_length(P):
    """Median over frames of the mean hip->knee->ankle length of joints ``P [n, 22, 3]``."""
    tot = 0.0
    for hip, knee, ankle in _LEGS:
        a, b, c = P[:, J[hip]], P[:, J[knee]], P[:, J[ankle]]
        tot = tot + np.linalg.norm(b - a, axis=-1) + np.linalg.norm(c - b, axis=-1)
    return float(np.median(tot / 2.0))


# ----------------------------------------------------------------------------- actions

def _channelbag_fcurves(action, slot):
    """The F-curve collection to write for ``slot`` of ``action`` (4.4+ layered, or 4.2 legacy)."""
    if slot is None:
        return action.fcurves
    try:
        from bpy_extras import anim_utils
        if hasattr(anim_utils, "action_ensure_channelbag_for_slot"):
            return anim_utils.action_ensure_channelbag_for_slot(action, slot).fcurves
    except ImportError:
        pass
    layer = action.layers[0] if len(action.layers) else action.layers.new("Layer")
    strip = layer.strips[0] if len(layer.strips) else layer.strips.new(type='KEYFRAME')
    return strip.channelbag(slot, ensure=True).fcurves


def new_action(obj, name: str):
    """Create a new action ``name`` (never reusing an existing one), assign it to ``obj`` in a slot of
    its own and return ``(action, slot, fcurves)``; ``slot`` is ``None`` on Blender < 4.4.

    The action previously assigned to ``obj`` is left untouched, except that it gets a fake user when
    it would otherwise have no user left (so it is not dropped when the file is saved)."""
    action, slot, fcurves, _ = _new_action(obj, name)
    return action, slot, fcurves


def _new_action(obj, name):
    ad = obj.animation_data or obj.animation_data_create()
    if getattr(ad, "use_tweak_mode", False):
        raise ValueError(f"{obj.name!r} is in NLA tweak mode; leave tweak mode before baking")
    prev = ad.action
    prev_slot = getattr(ad, "action_slot", None) if prev is not None else None
    faked = False
    if prev is not None and not prev.use_fake_user and prev.users <= 1:
        prev.use_fake_user = True
        faked = True
    action = bpy.data.actions.new(name)
    action["intercmdm_take"] = name
    action.use_fake_user = True        # every take survives saving, assigned or not (docs/BLENDER.md)
    slot = None
    if hasattr(action, "slots"):
        slot = action.slots.new(id_type='OBJECT', name=obj.name)
        ad.action = action
        ad.action_slot = slot
    else:
        ad.action = action
    return action, slot, _channelbag_fcurves(action, slot), (prev, prev_slot, faked)


def _restore_previous(obj, action, previous):
    """Undo :func:`_new_action`: give ``obj`` its previous action (and slot) back, drop ``action``."""
    prev, prev_slot, faked = previous
    ad = obj.animation_data
    if ad is not None and ad.action == action:
        ad.action = prev
        if prev is not None and prev_slot is not None:
            try:
                ad.action_slot = prev_slot
            except (TypeError, RuntimeError, ReferenceError):
                pass
    if prev is not None and faked:
        prev.use_fake_user = False
    bpy.data.actions.remove(action)


_LINEAR = bpy.types.Keyframe.bl_rna.properties["interpolation"].enum_items["LINEAR"].value


class _Curve:
    __slots__ = ("fc", "co")

    def __init__(self, fcurves, data_path, index, group):
        self.co = np.empty(0, dtype=np.float32)      # the keys written so far (no read-back per block)
        try:
            self.fc = fcurves.new(data_path, index=index, group_name=group)
        except TypeError:
            try:  # Blender 4.2/4.3 Action.fcurves.new
                self.fc = fcurves.new(data_path, index=index, action_group=group)
            except TypeError:
                self.fc = fcurves.new(data_path, index=index)

    def append(self, frames, values):
        kp = self.fc.keyframe_points
        n0 = len(kp)
        n = len(frames)
        kp.add(n)
        co = np.empty(2 * (n0 + n), dtype=np.float32)
        if n0:
            co[:2 * n0] = self.co if len(self.co) == 2 * n0 else np.array(
                [c for k in kp[:n0] for c in k.co], dtype=np.float32)
        co[2 * n0::2] = frames
        co[2 * n0 + 1::2] = values
        self.co = co
        kp.foreach_set("co", co)
        kp.foreach_set("interpolation", np.full(n0 + n, _LINEAR, dtype=np.int32))
        self.fc.update()


# ----------------------------------------------------------------------------- the session

class RetargetSession:
    """Incremental retargeting of one person onto one armature (live streaming or a whole take).

    ``RetargetSession(armature, bone_map, action_name, start_frame=1, *, root_scale="auto",
    anchor=None, world_matrix=None, ground=True, foot_lock=True)`` resolves the bone map (raising
    ``ValueError`` for an unmappable armature) and creates the new action and its slot.
    ``append(joints_block)`` (``[n, 22, 3]`` in our frame) solves and keys the next ``n`` frames.
    The scale, the choice of aim joints and the rotation continuity are fixed by the first block.

    Attributes: ``action``, ``slot``, ``armature``, ``mapping`` (``{joint: bone}``), ``scale``
    (``None`` until the first block), ``next_frame``, ``frames_written`` (at ``fps``), ``fps``,
    ``control`` (the :class:`addon.control_rig.ControlRig` or ``None``), ``warnings`` (bones whose
    constraints may override the keys, a control rig without its controls; also stored in
    ``action["intercmdm_warnings"]``).
    ``discard()`` removes the action and gives the armature its previous one back (cancel).
    """

    def __init__(self, armature, bone_map, action_name: str, start_frame: int = 1, *,
                 root_scale="auto", anchor=None, world_matrix=None, ground: bool = True,
                 foot_lock: bool = True, fps: float | None = None, source_fps: float = _FPS):
        self.armature = armature
        #: the rate keyed (default the scene's) and the motion's; blocks are resampled between them
        self.fps = float(fps) if fps else scene_fps()
        self.source_fps = float(source_fps)
        self._resampler = Resampler(self.source_fps, self.fps)
        self.mapping = resolve_bone_map(armature, bone_map)
        if armature.mode == 'EDIT':
            raise ValueError(f"armature {armature.name!r} is in Edit Mode; leave it before baking")
        bpy.context.view_layer.update()   # so that matrix_world is current
        self.warnings = []
        self.control = None
        preset = bone_map_preset(armature, bone_map)
        spec = (preset or {}).get("control_rig")
        if spec:
            lacking = _control.spec_problems(spec, [b.name for b in armature.data.bones])
            if lacking:
                self.warnings.append(
                    f"{armature.name!r} matches bone map {preset.get('name', '?')!r} ({spec.get('family', 'a control rig')}) "
                    f"but lacks its control bone(s) {', '.join(lacking[:6])}; the mapped bones are keyed instead, and "
                    f"the rig's constraints may override them")
                spec = None
        self.rig = _Rig(armature, self.mapping, joint_tree=bool(spec))
        if spec:
            self.control = _control.ControlRig(armature, self.rig, spec, spec.get("mode", "fk"))
            self.warnings.extend(self.control.warnings)
        if not (root_scale == "auto" or (isinstance(root_scale, (int, float))
                                         and float(root_scale) > 0)):
            raise ValueError(f"root_scale must be 'auto' or a positive number, got {root_scale!r}")
        self.root_scale = root_scale
        self.scale = None
        W = np.eye(4)
        W[:3, :3] = OUR_TO_BLENDER
        if world_matrix is not None:
            W = np.asarray(world_matrix, dtype=np.float64) @ W
        self.W = W
        a = np.zeros(3) if anchor is None else np.asarray(anchor, dtype=np.float64).reshape(-1)
        if a.shape == (2,):
            a = np.array([a[0], 0.0, a[1]])
        if a.shape != (3,):
            raise ValueError(f"anchor must be (x, z) or (x, y, z) in our frame, got {anchor!r}")
        a[1] = 0.0
        self.anchor_world = W[:3, :3] @ a + W[:3, 3]
        up = W[:3, :3] @ np.array([0.0, 1.0, 0.0])
        self.world_unit = float(np.linalg.norm(up))   # world units per metre of our frame
        self.up = up / self.world_unit
        self.ground = bool(ground)
        self.foot_lock = bool(foot_lock)
        self.start_frame = int(start_frame)
        self.next_frame = int(start_frame)
        self.frames_written = 0
        self._spec = None
        self._last = {}
        self._lock_state = None
        self._pose = None
        for j, bi in (self.rig.bone_of.items() if self.control is None else ()):
            pb = armature.pose.bones[self.rig.names[bi]]
            if any(getattr(c, "enabled", not getattr(c, "mute", False)) and c.influence > 0
                   for c in pb.constraints):
                self.warnings.append(f"bone {pb.name!r} ({j}) has constraints; they may override "
                                     f"the baked rotation")
        self.action, self.slot, fcurves, self._previous = _new_action(armature, action_name)
        if self.warnings:
            self.action["intercmdm_warnings"] = "\n".join(self.warnings)
        try:
            self._curves = self._make_curves(fcurves)
        except Exception:
            self.discard()
            raise

    # -- channels
    def _make_curves(self, fcurves):
        rig = self.rig
        curves = {}
        if self.control is not None:
            ctl = self.control
            bones = [(ctl.names[bi], ctl.driven[bi]) for bi in ctl.order if bi in ctl.driven]
            self._switch_curves = [
                (_Curve(fcurves, f'pose.bones["{bpy.utils.escape_identifier(b)}"]["{prop}"]', 0, b), value)
                for (b, prop), value in ctl.switches.items()]
        else:
            bones = [(rig.names[bi], not rig.connected[bi] or bi == rig.translation_bone) for bi in rig.relevant]
            self._switch_curves = []
        for name, keys_loc in bones:
            pb = self.armature.pose.bones[name]
            esc = bpy.utils.escape_identifier(name)
            mode = pb.rotation_mode
            if mode == 'QUATERNION':
                path, k = "rotation_quaternion", 4
            elif mode == 'AXIS_ANGLE':
                path, k = "rotation_axis_angle", 4
            else:
                path, k = "rotation_euler", 3
            rot = [_Curve(fcurves, f'pose.bones["{esc}"].{path}', i, name) for i in range(k)]
            loc = None
            if keys_loc:
                loc = [_Curve(fcurves, f'pose.bones["{esc}"].location', i, name) for i in range(3)]
            curves[name] = (mode, rot, loc)
        return curves

    # -- configuration from the first block
    def _configure(self, Pa, J0):
        rig = self.rig
        L_rest = rig.leg_length_world() / max(np.linalg.norm(rig.M[:3, 0]), 1e-12)
        eps_rest = _EPS_REST_REL * L_rest
        src_len = {}

        def src_ok(j, c):
            key = (j, c)
            if key not in src_len:
                d = np.linalg.norm(J0[:, J[c]] - J0[:, J[j]], axis=-1)
                src_len[key] = float(np.median(d))
            return src_len[key] > _EPS_SRC_M

        spec = {}
        for j, bi in rig.bone_of.items():
            aim = None
            for c in _AIM.get(j, ()):
                if c not in rig.bone_of:
                    continue
                ci = rig.bone_of[c]
                if not rig.is_descendant(ci, bi):
                    continue
                if np.linalg.norm(rig.h[ci] - rig.h[bi]) <= eps_rest or not src_ok(j, c):
                    continue
                aim = c
                break
            ref = None
            if aim is not None and j in _TORSO_ALPHA:
                ref = ("torso", _TORSO_ALPHA[j])
            elif aim is not None and j in _POLE and _POLE[j][0] == aim:
                mid, end, sign = _POLE[j]
                if end in rig.bone_of and src_ok(mid, end) and \
                        np.linalg.norm(rig.rest_joint(end) - rig.rest_joint(mid)) > eps_rest:
                    ref = ("pole", mid, end, sign)
            spec[j] = (aim, ref)
        self._spec = spec

        # rest reference vectors (armature space)
        h = rig.rest_joint
        self._hips_rest = _unit(h("left_hip") - h("right_hip"))[0]
        self._sh_rest = _unit(h("left_shoulder") - h("right_shoulder"))[0]
        up_rest = _unit(h("neck") - h("pelvis"))[0]
        fwd = np.cross(self._hips_rest, up_rest)
        self._fwd_rest = _unit(fwd)[0]

    def _torso_ref(self, alpha, Pa):
        a_src = (1 - alpha) * _unit(Pa[:, J["left_hip"]] - Pa[:, J["right_hip"]])[0] \
            + alpha * _unit(Pa[:, J["left_shoulder"]] - Pa[:, J["right_shoulder"]])[0]
        a_rest = (1 - alpha) * self._hips_rest + alpha * self._sh_rest
        return _unit(a_rest)[0], _unit(a_src)[0], np.ones(Pa.shape[0])

    def _pole_ref(self, j, mid, end, sign, Pa):
        rig = self.rig
        h = rig.rest_joint
        v = _unit(h(mid) - h(j))[0]
        lr = _unit(h(end) - h(mid))[0]
        pr = -(lr - np.dot(lr, v) * v)
        if np.linalg.norm(pr) < _SIN_REST_BENT:
            f = sign * self._fwd_rest
            pr = f - np.dot(f, v) * v
        r_rest = _unit(pr)[0]
        d = _unit(Pa[:, J[mid]] - Pa[:, J[j]])[0]
        ls = _unit(Pa[:, J[end]] - Pa[:, J[mid]])[0]
        ps = -(ls - np.sum(ls * d, -1, keepdims=True) * d)
        r_src, bend = _unit(ps)
        conf = np.clip((bend - _SIN_BEND_LO) / (_SIN_BEND_HI - _SIN_BEND_LO), 0.0, 1.0)
        conf = conf * conf * (3 - 2 * conf)
        return r_rest, r_src, conf

    # -- solving
    def solve(self, joints):
        """Solve the next block without keying it (it advances the session's continuity state, so
        call it once per block, in order; :meth:`append` calls it). Returns ``(basis, loc, world_joints)`` where ``basis`` is
        ``{bone_index: [n, 3, 3]}`` pose-bone rotations (matrix_basis), ``loc`` the location of the
        translation bone ``[n, 3]`` and ``world_joints`` the posed target joints (Blender world)."""
        P = _check_joints(joints)
        rig = self.rig
        n = P.shape[0]
        W = self.W
        Pw = P @ W[:3, :3].T + W[:3, 3]
        if self.scale is None:
            if self.root_scale == "auto":
                self.scale = rig.leg_length_world() / max(_leg_length(Pw), 1e-9)
            else:
                self.scale = float(self.root_scale)
        s = self.scale
        A = self.anchor_world
        Pws = A + s * (Pw - A)
        Minv = rig.Minv
        Pa = Pws @ Minv[:3, :3].T + Minv[:3, 3]
        if self._spec is None:
            self._configure(Pa, P)

        eye = np.broadcast_to(np.eye(3), (n, 3, 3))
        Q = {}
        for bi in rig.relevant:
            p = int(rig.parent[bi])
            Qp = Q.get(p, eye) if p >= 0 else eye
            j = rig.joint_of.get(bi)
            if j is None:
                Q[bi] = Qp if rig.inherit_rot[bi] else eye
                continue
            if not rig.inherit_rot[bi]:
                Qp = eye
            aim, ref = self._spec[j]
            if aim is None:
                Q[bi] = Qp
                continue
            ci = rig.bone_of[aim]
            v_rest = _unit(rig.h[ci] - rig.h[bi])[0]
            d, dl = _unit(Pa[:, J[aim]] - Pa[:, J[j]])
            v_inh = Qp @ v_rest
            bad = dl < 1e-9
            if np.any(bad):
                d = np.where(bad[:, None], v_inh, d)
            Qs = _swing(v_inh, d) @ Qp
            if ref is not None:
                if ref[0] == "torso":
                    r_rest, r_src, conf = self._torso_ref(ref[1], Pa)
                else:
                    r_rest, r_src, conf = self._pole_ref(j, ref[1], ref[2], ref[3], Pa)
                u = Qs @ r_rest
                u = u - np.sum(u * d, -1, keepdims=True) * d
                r = r_src - np.sum(r_src * d, -1, keepdims=True) * d
                u, ul = _unit(u)
                r, rl = _unit(r)
                w = conf * np.clip((ul - 0.1) / 0.2, 0, 1) * np.clip((rl - 0.1) / 0.2, 0, 1)
                phi = np.arctan2(np.sum(d * np.cross(u, r), -1), np.sum(u * r, -1))
                Qs = _axis_angle(d, w * phi) @ Qs
            Q[bi] = Qs

        # forward kinematics of the pelvis subtree, relative to the pelvis head (armature space)
        rel = {rig.pelvis: np.zeros((n, 3))}
        for bi in rig.relevant:
            if bi == rig.pelvis or bi not in rig.pelvis_subtree:
                continue
            p = int(rig.parent[bi])
            rel[bi] = rel[p] + Q[p] @ (rig.h[bi] - rig.h[p])

        # root: scaled source pelvis, corrected so the lowest foot lands where the source's does
        lin = rig.M[:3, :3]
        Xw = Pws[:, J["pelvis"]].copy()
        if self.ground or self.foot_lock:
            # the foot joints with a bone of their own (a rig without toe bones grounds on its ankles)
            feet = [k for k in _FOOT_JOINTS if JOINT_NAMES[k] in rig.bone_of]
            tgt = np.stack([Xw + rel[rig.bone_of[JOINT_NAMES[k]]] @ lin.T for k in feet], 1)
            vert, horiz = self._root_correction(Pws[:, feet], tgt)
            if self.ground:
                Xw += vert
            if self.foot_lock:
                Xw += horiz
        Xa = Xw @ Minv[:3, :3].T + Minv[:3, 3]

        # pose-bone basis rotations and the translation bone's location
        basis = {}
        for bi in rig.relevant:
            p = int(rig.parent[bi])
            Qp = Q[p] if (p >= 0 and rig.inherit_rot[bi]) else eye
            Rb = rig.R[bi]
            basis[bi] = Rb.T @ (np.swapaxes(Qp, -1, -2) @ Q[bi]) @ Rb
        t = rig.translation_bone
        off = Xa - rig.h[rig.pelvis]
        if rig.local_loc[t]:
            loc = off @ rig.R[t]          # R_t^T off, row-wise
        else:
            pt = int(rig.parent[t])
            loc = off @ rig.R[pt] if pt >= 0 else off
        world = {bi: (Xa + rel[bi]) @ lin.T + rig.M[:3, 3] for bi in rel}
        self._pose = (Q, {bi: Xa + r for bi, r in rel.items()})
        return basis, loc, world

    def _root_correction(self, src_feet, tgt_feet):
        """Root offsets ``(vertical, horizontal)`` ``[n, 3]`` (world) that put the target's foot
        joints ``tgt_feet [n, 4, 3]`` where the scaled source's ``src_feet`` are.

        Each foot joint is weighted by how low the source's is (a soft minimum of the heights).
        Vertical: the weighted height error itself (the lowest foot lands on the source's height).
        Horizontal: the weighted *change* of the errors is accumulated from frame to frame, so the
        low (planted) foot keeps exactly the source's (scaled) velocity and nothing jumps when the
        weight passes from one foot to the other; a leak (time constant ``_LOCK_LEAK_S``) pulls the
        accumulated offset back to the weighted error, so the root cannot drift away. The math is
        ``intercmdm_core.motion.cleanup.planted_root_offsets``, shared with the clean-up pass."""
        heights = (src_feet - self.anchor_world) @ self.up                     # [n, 4]
        tau = _FOOT_TAU_M * self.scale * self.world_unit
        vert, horiz, self._lock_state = _cleanup.planted_root_offsets(
            heights, src_feet - tgt_feet, self.up, tau, 1.0 / (_LOCK_LEAK_S * self.fps), self._lock_state)
        return vert, horiz

    def append(self, joints_block):
        """Solve and key the next frames. ``joints_block``: ``[n, 22, 3]`` in our frame (metres), at
        ``source_fps``; keyed at ``fps`` (resampled when they differ, so the take keeps its length in
        seconds). Returns the scene frame numbers keyed (``range``, empty when the block ends
        before the next frame at ``fps``)."""
        block = self._resampler.push(_check_joints(joints_block))
        if len(block) == 0:
            return range(self.next_frame, self.next_frame)
        basis, loc, _ = self.solve(block)
        n = next(iter(basis.values())).shape[0]
        frames = np.arange(self.next_frame, self.next_frame + n, dtype=np.float64)
        rig = self.rig
        if self.control is not None:
            rots, locs = self.control.bases(*self._pose)
        else:
            rots = {rig.names[bi]: b for bi, b in basis.items()}
            locs = {rig.names[rig.translation_bone]: loc}
        if self.frames_written == 0:
            for c, value in self._switch_curves:
                c.append(frames[:1], np.array([float(value)]))
        for bi, (mode, rot, locc) in self._curves.items():
            Rm = rots[bi]
            if mode == 'QUATERNION':
                vals = _quat_continuity(_mat_to_quat(Rm), self._last.get(bi))
                self._last[bi] = vals[-1]
            elif mode == 'AXIS_ANGLE':
                q = _quat_continuity(_mat_to_quat(Rm), self._last.get(bi))
                self._last[bi] = q[-1]
                ang = 2.0 * np.arccos(np.clip(q[:, 0], -1.0, 1.0))
                sn = np.sqrt(np.maximum(1.0 - q[:, 0] ** 2, 0.0))
                ax = np.where(sn[:, None] > 1e-8, q[:, 1:] / np.maximum(sn, 1e-8)[:, None],
                              np.array([0.0, 1.0, 0.0]))
                vals = np.concatenate([ang[:, None], ax], -1)
            else:
                compat = self._last.get(bi)
                out = np.empty((n, 3))
                for i in range(n):
                    m = mathutils.Matrix(Rm[i].tolist())
                    e = m.to_euler(mode, compat) if compat is not None else m.to_euler(mode)
                    out[i] = tuple(e)
                    compat = e
                self._last[bi] = compat
                vals = out
            for k, c in enumerate(rot):
                c.append(frames, vals[:, k])
            if locc is not None:
                lv = locs.get(bi)
                lv = np.zeros((n, 3)) if lv is None else lv
                for k, c in enumerate(locc):
                    c.append(frames, lv[:, k])
        self.next_frame += n
        self.frames_written += n
        return range(int(frames[0]), int(frames[-1]) + 1)

    def discard(self):
        """Remove this session's action and give the armature its previous action back (a cancelled
        or failed bake leaves the scene as it was)."""
        if self.action is not None:
            _restore_previous(self.armature, self.action, self._previous)
            self.action = None
            self.slot = None

    @property
    def fcurves(self):
        """All F-curves this session writes."""
        out = []
        for _, rot, loc in self._curves.values():
            out.extend(c.fc for c in rot)
            if loc is not None:
                out.extend(c.fc for c in loc)
        return out


# ----------------------------------------------------------------------------- one-shot API

def retarget(joints, armature_obj, bone_map, *, action_name: str, start_frame: int = 1,
             root_scale="auto", anchor=None, world_matrix=None, ground: bool = True,
             foot_lock: bool = True, fps: float | None = None):
    """Bake ``joints`` (``[T, 22, 3]``, our frame, metres) onto ``armature_obj`` as a NEW action.

    ``bone_map``: see :func:`resolve_bone_map` (a preset name such as ``"rigify_metarig"``, a path, a
    dict, or ``None`` to auto-detect). Keys frames ``start_frame .. start_frame + T - 1`` at 30 fps
    (``fps``, default the scene's rate: resampled to ``frames_at_rate(T, 30, fps)`` frames).
    ``root_scale``: ``"auto"`` (leg-length ratio) or a number. ``anchor``: scaling anchor on the floor
    (our frame; use the same one for both people, e.g. :func:`pair_anchor`). Returns the action.
    Raises ``ValueError`` for an armature that is not mappable or malformed joints.
    """
    joints = _check_joints(joints)
    session = RetargetSession(armature_obj, bone_map, action_name, start_frame,
                              root_scale=root_scale, anchor=anchor, world_matrix=world_matrix,
                              ground=ground, foot_lock=foot_lock, fps=fps)
    try:
        session.append(joints)
    except Exception:
        session.discard()
        raise
    return session.action


def retarget_pair(joints2, armatures, bone_maps, *, take: str, start_frame: int = 1,
                  root_scale="auto", anchor="pair", world_matrix=None):
    """Bake two people (``joints2 [2, T, 22, 3]``) onto two armatures as ``<take>_P1``/``<take>_P2``.
    Both go through the same world transform and, with ``anchor="pair"``, the same scaling anchor
    (:func:`pair_anchor`). Returns the two actions."""
    joints2 = np.asarray(joints2)
    if joints2.ndim != 4 or joints2.shape[0] != 2:
        raise ValueError(f"joints2 must be [2, T, 22, 3], got {list(joints2.shape)}")
    if armatures[0] is armatures[1]:
        raise ValueError("the two people need two different armatures")
    if isinstance(anchor, str) and anchor == "pair":
        anchor = pair_anchor(joints2[0], joints2[1])
    return tuple(retarget(joints2[i], armatures[i], bone_maps[i], action_name=f"{take}_P{i + 1}",
                          start_frame=start_frame, root_scale=root_scale, anchor=anchor,
                          world_matrix=world_matrix) for i in range(2))


# ----------------------------------------------------------------------------- reading back

def armature_world_joints(armature_obj, bone_map, frames, world_matrix=None, depsgraph=None):
    """Read an (animated) armature back to the 22 joints: float64 ``[T, 22, 3]`` in our frame.

    Each joint is the world-space head of its mapped bone, evaluated at each frame of ``frames``
    (an iterable of frame numbers, or an int ``T`` for frames ``1..T``), converted with the inverse of
    the world transform (see the module docstring). ``bone_map`` as in :func:`resolve_bone_map`.
    The scene's current frame is restored afterwards.
    """
    mapping = resolve_bone_map(armature_obj, bone_map)
    if isinstance(frames, int):
        frames = range(1, frames + 1)
    frames = list(frames)
    scene = bpy.context.scene
    old = (scene.frame_current, scene.frame_subframe)
    names = [mapping[j] for j in JOINT_NAMES]
    out = np.empty((len(frames), NUM_JOINTS, 3))
    try:
        for i, f in enumerate(frames):
            fi = int(math.floor(f))
            scene.frame_set(fi, subframe=float(f) - fi)
            dg = depsgraph or bpy.context.evaluated_depsgraph_get()
            ob = armature_obj.evaluated_get(dg)
            M = np.array(ob.matrix_world)
            pbs = ob.pose.bones
            heads = np.array([tuple(pbs[n].head) for n in names])
            out[i] = heads @ M[:3, :3].T + M[:3, 3]
    finally:
        scene.frame_set(old[0], subframe=old[1])
    return from_blender(out, world_matrix)
