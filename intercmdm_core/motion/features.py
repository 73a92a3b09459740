"""The 262-d InterHuman per-person features, as InterGen processes its data (SPEC section 2).

Layout of one feature frame (``FEATURE_DIM = 262``), for frames ``t = 0 .. T-2`` of a motion of ``T``
frames:

- ``[0:66]``    positions of the 22 joints at frame t, metres, joint-major (x, y, z);
- ``[66:132]``  velocities ``pos[t+1] - pos[t]`` (per frame, not per second), metres;
- ``[132:258]`` 6D rotations (first two matrix columns) of the local rotations of joints 1..21;
- ``[258:262]`` foot contacts (0/1) of joints 7, 10 (left ankle, left toe) then 8, 11 (right).

All motion is 30 fps, metres, y-up, facing +Z, left +X (docs/ARCHITECTURE.md).

Rotations. Our own rotations (``joints_to_local_rotations``) follow the usual skeleton convention
used by SMPL, BVH and Blender: the local rotation of joint ``j`` turns the rest offsets of ``j``'s
children (``skeleton.RAW_OFFSETS``) in ``j``'s parent frame; the global rotation is
``G_j = G_parent(j) @ R_j``. Joint 0 holds the global root rotation, a rotation about +y taken from the
facing (as HumanML3D does). The other joints get the shortest-arc *swing* that points their rest
direction at their child (no twist); joints without a child in the 22-joint tree (feet, head, wrists)
get the identity. (HumanML3D's own IK stores each swing at the *child's* index; we store it at the
joint that turns, which is what SMPL's pose parameters, InterHuman's 6D and a Blender pose bone mean.)
InterHuman files carry SMPL's own 6D rotations; pass them to ``encode(rot6d=...)``.
As in InterGen, the 6D part is not rotated into the canonical frame (it is local, joints 1..21 only),
so take the heading from positions, never from the 6D part.

``decode`` accepts numpy arrays or torch tensors and returns the same kind; ``decode_positions`` is a
differentiable torch/numpy version for batches that only needs positions.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import rotations as rot
from .skeleton import (FACE_JOINTS, LEFT_FOOT, LEFT_RIGHT, NUM_JOINTS, PARENTS, PRIMARY_CHILD,
                       RAW_OFFSETS, RIGHT_FOOT)

FEATURE_DIM = 262
POS = slice(0, 66)
VEL = slice(66, 132)
ROT = slice(132, 258)
CONTACT = slice(258, 262)

FEET_THRESHOLD = 0.001          # squared per-frame displacement, m^2 (InterGen's feet_thre)
FOOT_HEIGHTS = (0.12, 0.05)     # ankle, toe height limits, metres

# InterHuman's raw files are z-up: y_up = ZUP_TO_YUP @ z_up
ZUP_TO_YUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

_UP = np.array([0.0, 1.0, 0.0])
_RAW = np.asarray(RAW_OFFSETS, dtype=np.float64)


# ----------------------------------------------------------------------------- helpers

def _is_torch(x) -> bool:
    return type(x).__module__.split(".")[0] == "torch"


def _joints_array(joints, name: str = "joints", min_frames: int = 1) -> np.ndarray:
    j = np.asarray(joints, dtype=np.float64)
    if j.ndim < 3 or j.shape[-2:] != (NUM_JOINTS, 3):
        raise ValueError(f"{name} must have shape [..., T, {NUM_JOINTS}, 3], got {j.shape}")
    if j.shape[-3] < min_frames:
        raise ValueError(f"{name} needs at least {min_frames} frames, got {j.shape[-3]}")
    if not np.all(np.isfinite(j)):
        raise ValueError(f"{name} contains NaN or inf")
    return j


def facing_direction(joints) -> np.ndarray:
    """Unit facing direction on the XZ plane, ``[..., 3]`` for joints ``[..., 22, 3]``.

    ``across = (right_hip - left_hip) + (right_shoulder - left_shoulder)`` (joints 2, 1, 17, 16),
    ``forward = cross(up, across)``: a body whose left is at +X faces +Z. A degenerate pose (across
    parallel to up) gives +Z.
    """
    j = np.asarray(joints, dtype=np.float64)
    r_hip, l_hip, r_sdr, l_sdr = FACE_JOINTS
    across = (j[..., r_hip, :] - j[..., l_hip, :]) + (j[..., r_sdr, :] - j[..., l_sdr, :])
    fwd = np.cross(_UP, across)
    fwd[..., 1] = 0.0
    n = np.linalg.norm(fwd, axis=-1, keepdims=True)
    return np.where(n > 1e-9, fwd / np.maximum(n, 1e-12), np.array([0.0, 0.0, 1.0]))


def zup_to_yup(joints) -> np.ndarray:
    """Convert z-up positions ``[..., 3]`` (InterHuman raw) to y-up: ``(x, y, z) -> (x, z, -y)``,
    i.e. multiply by ``[[1,0,0],[0,0,1],[0,-1,0]]``."""
    j = np.asarray(joints, dtype=np.float64)
    if j.shape[-1] != 3:
        raise ValueError(f"joints must have shape [..., 3], got {j.shape}")
    return j @ ZUP_TO_YUP.T


# ----------------------------------------------------------------------------- canonical frame

@dataclass
class CanonicalTransform:
    """The rigid transform of ``canonicalize_pair`` / ``canonicalize_single``.

    ``canonical = rotation @ (world - [origin_x, floor_p, origin_z])`` for person ``p``, where
    ``rotation`` ``[3, 3]`` turns about +y by ``yaw`` radians, ``origin`` ``[3]`` is person 1's
    first-frame root on the floor plane (y = 0) and ``floors`` holds each person's floor height (its own
    lowest y over all frames and joints), metres.
    """
    rotation: np.ndarray
    origin: np.ndarray
    floors: tuple = field(default_factory=tuple)

    @property
    def yaw(self) -> float:
        """Angle (radians) about +y of ``rotation``."""
        return float(np.arctan2(self.rotation[0, 2], self.rotation[0, 0]))

    def apply(self, joints, person: int = 0) -> np.ndarray:
        """World -> canonical for ``joints [..., 3]`` of ``person`` (0 or 1)."""
        shift = self.origin + np.array([0.0, self.floors[person], 0.0])
        return (np.asarray(joints, dtype=np.float64) - shift) @ self.rotation.T

    def invert(self, joints, person: int = 0) -> np.ndarray:
        """Canonical -> world for ``joints [..., 3]`` of ``person`` (0 or 1)."""
        shift = self.origin + np.array([0.0, self.floors[person], 0.0])
        return np.asarray(joints, dtype=np.float64) @ self.rotation + shift


def _canonical_transform(j1: np.ndarray, floors: tuple) -> CanonicalTransform:
    root0 = j1[0, 0]
    origin = np.array([root0[0], 0.0, root0[2]])
    fwd = facing_direction(j1[0])
    # rotate the facing onto +Z: rotation about y by -heading
    rotation = rot.rot_y(-rot.yaw_of_direction(fwd))
    return CanonicalTransform(rotation=rotation, origin=origin, floors=floors)


def canonicalize_pair(j1, j2):
    """Put a pair into InterGen's canonical frame.

    ``j1``, ``j2``: ``[T, 22, 3]`` metres, y-up, in one shared world frame. Each person is floored at
    its own lowest y; person 1's first-frame root goes to XZ = 0 and person 1 is turned to face +Z
    (facing from joints 2, 1, 17, 16); person 2 gets the same rotation and XZ shift.
    Returns ``(j1c, j2c, transform)`` with a ``CanonicalTransform``.
    """
    a = _joints_array(j1, "j1")
    b = _joints_array(j2, "j2")
    if a.ndim != 3 or b.ndim != 3:
        raise ValueError(f"j1 and j2 must be [T, 22, 3], got {a.shape} and {b.shape}")
    floors = (float(a[..., 1].min()), float(b[..., 1].min()))
    tr = _canonical_transform(a, floors)
    return tr.apply(a, 0), tr.apply(b, 1), tr


def canonicalize_single(joints):
    """``canonicalize_pair`` for one person: ``joints [T, 22, 3]`` -> ``(joints_c, transform)``."""
    a = _joints_array(joints)
    if a.ndim != 3:
        raise ValueError(f"joints must be [T, 22, 3], got {a.shape}")
    tr = _canonical_transform(a, (float(a[..., 1].min()),))
    return tr.apply(a, 0), tr


# ----------------------------------------------------------------------------- contacts

def foot_contacts(joints, threshold: float = FEET_THRESHOLD, heights=FOOT_HEIGHTS) -> np.ndarray:
    """InterGen's foot contacts, float ``[..., T-1, 4]`` (0 or 1) for joints ``[..., T, 22, 3]``.

    Contact at frame t for foot joint f: ``|pos[t+1, f] - pos[t, f]|^2 < threshold`` (m^2) and
    ``pos[t, f].y < height`` (0.12 m for ankles, 0.05 m for toes). Order: joints 7, 10, 8, 11.
    """
    j = _joints_array(joints, min_frames=2)
    fid = list(LEFT_FOOT) + list(RIGHT_FOOT)
    feet = j[..., fid, :]
    disp2 = np.sum((feet[..., 1:, :, :] - feet[..., :-1, :, :]) ** 2, axis=-1)
    h = np.array(list(heights) * 2)
    return ((disp2 < threshold) & (feet[..., :-1, :, 1] < h)).astype(np.float64)


# ----------------------------------------------------------------------------- inverse kinematics

def root_rotation(joints) -> np.ndarray:
    """Global root rotation ``[..., 3, 3]``: the rotation about +y that turns +Z onto the facing of
    joints ``[..., 22, 3]``."""
    return rot.rot_y(rot.yaw_of_direction(facing_direction(joints)))


def joints_to_local_rotations(joints) -> np.ndarray:
    """HumanML3D-style inverse kinematics: local rotation matrices ``[..., T, 22, 3, 3]`` for joints
    ``[..., T, 22, 3]`` (metres).

    Joint 0: the global root rotation about +y from the facing. Joint j > 0: the shortest-arc swing,
    in j's parent frame, that turns the rest direction of j's primary child (``skeleton.RAW_OFFSETS``,
    ``skeleton.PRIMARY_CHILD``) onto the observed bone direction; identity for joints without a child
    and for zero-length bones. FK with ``local_rotations_to_joints`` reproduces the direction of every
    bone from a joint to its primary child; the bones that leave the pelvis (to the hips and spine1)
    and spine3 (to the collars) follow the rotation of their multi-child parent instead (swing-only
    IK has no twist).
    """
    j = _joints_array(joints)
    lead = j.shape[:-2]
    local = np.broadcast_to(np.eye(3), lead + (NUM_JOINTS, 3, 3)).copy()
    glob = np.empty_like(local)
    local[..., 0, :, :] = root_rotation(j)
    glob[..., 0, :, :] = local[..., 0, :, :]
    for k in range(1, NUM_JOINTS):
        gp = glob[..., PARENTS[k], :, :]
        c = PRIMARY_CHILD[k]
        if c >= 0:
            v = j[..., c, :] - j[..., k, :]
            v_local = np.einsum("...ji,...j->...i", gp, v)          # parent^T @ v
            ok = np.linalg.norm(v, axis=-1) > 1e-8
            q = rot.qbetween(np.broadcast_to(_RAW[c], v_local.shape), v_local)
            m = rot.quat_to_matrix(q)
            local[..., k, :, :] = np.where(ok[..., None, None], m, np.eye(3))
        glob[..., k, :, :] = gp @ local[..., k, :, :]
    return local


def local_rotations_to_joints(local_rotations, root_positions, offsets=None) -> np.ndarray:
    """Forward kinematics: joints ``[..., T, 22, 3]`` from local rotations ``[..., T, 22, 3, 3]``,
    root positions ``[..., T, 3]`` and rest offsets ``[22, 3]`` or ``[..., 22, 3]`` (metres; default
    ``skeleton.REST_OFFSETS``). ``p_j = p_parent + G_parent @ offset_j``, ``G_j = G_parent @ R_j``."""
    from .skeleton import REST_OFFSETS

    r = np.asarray(local_rotations, dtype=np.float64)
    if r.ndim < 3 or r.shape[-3:] != (NUM_JOINTS, 3, 3):
        raise ValueError(f"local_rotations must have shape [..., 22, 3, 3], got {r.shape}")
    off = np.asarray(REST_OFFSETS if offsets is None else offsets, dtype=np.float64)
    if off.shape[-2:] != (NUM_JOINTS, 3):
        raise ValueError(f"offsets must have shape [..., 22, 3], got {off.shape}")
    root = np.asarray(root_positions, dtype=np.float64)
    out = np.zeros(r.shape[:-2] + (3,))
    glob = np.empty_like(r)
    out[..., 0, :] = root
    glob[..., 0, :, :] = r[..., 0, :, :]
    for k in range(1, NUM_JOINTS):
        p = PARENTS[k]
        out[..., k, :] = out[..., p, :] + np.einsum("...ij,...j->...i", glob[..., p, :, :],
                                                     off[..., k, :])
        glob[..., k, :, :] = glob[..., p, :, :] @ r[..., k, :, :]
    return out


# ----------------------------------------------------------------------------- encode / decode

def encode(joints, rot6d=None) -> np.ndarray:
    """Joints ``[..., T, 22, 3]`` (metres, y-up, normally canonical) -> features ``[..., T-1, 262]``
    float64.

    ``rot6d``: optional given rotations of joints 1..21, ``[..., T, 126]`` or ``[..., T, 21, 6]``
    (InterHuman files carry their own); by default ``joints_to_local_rotations`` supplies them.
    Frame t of the result holds positions and contacts of frame t and the velocity to frame t+1.
    """
    j = _joints_array(joints, min_frames=2)
    T = j.shape[-3]
    lead = j.shape[:-3]
    if rot6d is None:
        d6 = rot.matrix_to_rot6d(joints_to_local_rotations(j)[..., 1:, :, :])
    else:
        d6 = np.asarray(rot6d, dtype=np.float64)
        if d6.shape[-1] == 6 and d6.shape[-2] == NUM_JOINTS - 1:
            d6 = d6.reshape(d6.shape[:-2] + (126,))
        if d6.shape != lead + (T, 126):
            raise ValueError(f"rot6d must have shape {lead + (T, 126)} or "
                             f"{lead + (T, 21, 6)}, got {np.shape(rot6d)}")
    d6 = d6.reshape(lead + (T, 126))
    pos = j.reshape(lead + (T, 66))
    return np.concatenate([pos[..., :-1, :], pos[..., 1:, :] - pos[..., :-1, :], d6[..., :-1, :],
                           foot_contacts(j)], axis=-1)


def _check_features(f, name: str = "features"):
    if f.ndim < 2 or f.shape[-1] != FEATURE_DIM:
        raise ValueError(f"{name} must have shape [..., T, {FEATURE_DIM}], got {tuple(f.shape)}")
    if f.shape[-2] < 1:
        raise ValueError(f"{name} needs at least one frame, got shape {tuple(f.shape)}")


def decode_positions(features):
    """Joint positions ``[..., T+1, 22, 3]`` from features ``[..., T, 262]``: positions of frames
    0..T-1 and frame T = last position + last velocity. Differentiable for torch tensors; numpy in,
    numpy out."""
    _check_features(features)
    pos = features[..., :, 0:66]
    last = features[..., -1:, 0:66] + features[..., -1:, 66:132]
    if _is_torch(features):
        import torch
        out = torch.cat([pos, last], dim=-2)
    else:
        out = np.concatenate([np.asarray(pos), np.asarray(last)], axis=-2)
    return out.reshape(tuple(out.shape[:-1]) + (NUM_JOINTS, 3))


def decode(features):
    """Features ``[..., T-1, 262]`` -> ``(joints [..., T, 22, 3], local_rotations [..., T, 22, 3, 3])``.

    Joints as ``decode_positions``. Rotations: joints 1..21 from the 6D part (Gram-Schmidt), the last
    frame repeating frame T-2; joint 0 the rotation about +y from the decoded facing. Numpy in ->
    numpy float64 out; a torch tensor in -> torch tensors out (same dtype and device; rotations are
    computed in numpy, not differentiable: use ``decode_positions`` for gradients).
    """
    if _is_torch(features):
        import torch
        f = features.detach().cpu().double().numpy()
        joints, rots = decode(f)
        return (torch.as_tensor(joints, dtype=features.dtype, device=features.device),
                torch.as_tensor(rots, dtype=features.dtype, device=features.device))
    f = np.asarray(features, dtype=np.float64)
    _check_features(f)
    joints = decode_positions(f)
    d6 = f[..., ROT].reshape(f.shape[:-1] + (NUM_JOINTS - 1, 6))
    d6 = np.concatenate([d6, d6[..., -1:, :, :]], axis=-3)
    mats = rot.rot6d_to_matrix(d6)
    rots = np.concatenate([root_rotation(joints)[..., None, :, :], mats], axis=-3)
    return joints, rots


# ----------------------------------------------------------------------------- mirroring

_MIRROR_SIGN3 = np.array([-1.0, 1.0, 1.0])
# reflecting x (S = diag(-1, 1, 1)) turns a rotation R into S R S; its 6D (col0, col1) becomes
# (-S col0, S col1) = (a, -b, -c, -d, e, f)
_MIRROR_SIGN6 = np.array([1.0, -1.0, -1.0, -1.0, 1.0, 1.0])


def _mirror_index_and_sign():
    idx, sign = [], []
    for base in (0, 66):                         # positions, velocities
        for j in range(NUM_JOINTS):
            src = LEFT_RIGHT[j]
            idx += [base + 3 * src + k for k in range(3)]
            sign += list(_MIRROR_SIGN3)
    for j in range(1, NUM_JOINTS):               # 6D of joints 1..21
        src = LEFT_RIGHT[j]
        idx += [132 + 6 * (src - 1) + k for k in range(6)]
        sign += list(_MIRROR_SIGN6)
    idx += [260, 261, 258, 259]                  # contacts: left <-> right
    sign += [1.0] * 4
    return np.array(idx), np.array(sign)


MIRROR_INDEX, MIRROR_SIGN = _mirror_index_and_sign()


def mirror_joints(joints):
    """Mirror positions ``[..., 22, 3]`` through the x = 0 plane and swap left/right joints (numpy or
    torch, same kind out)."""
    if _is_torch(joints):
        import torch
        sign = torch.as_tensor(_MIRROR_SIGN3, dtype=joints.dtype, device=joints.device)
        return joints[..., list(LEFT_RIGHT), :] * sign
    j = np.asarray(joints)
    if j.ndim < 2 or j.shape[-2:] != (NUM_JOINTS, 3):
        raise ValueError(f"joints must have shape [..., 22, 3], got {j.shape}")
    return j[..., list(LEFT_RIGHT), :] * _MIRROR_SIGN3


def mirror_features(features):
    """The features of the mirrored motion, ``[..., T, 262]`` -> same shape (numpy or torch).

    Equal to ``encode(mirror_joints(joints))`` for our own rotations; a pure index/sign operation, so
    it also works on normalised-back or network-made features. Mirroring twice is the identity.
    """
    _check_features(features)
    if _is_torch(features):
        import torch
        idx = torch.as_tensor(MIRROR_INDEX, device=features.device)
        sign = torch.as_tensor(MIRROR_SIGN, dtype=features.dtype, device=features.device)
        return features.index_select(-1, idx) * sign
    f = np.asarray(features)
    return f[..., MIRROR_INDEX] * MIRROR_SIGN


# ----------------------------------------------------------------------------- turning and moving

def turn_features(features, yaw, shift=None):
    """The features of the same motion turned about +y by ``yaw`` radians (about the origin) and then
    moved on the ground by ``shift`` = (dx, dz) metres. Numpy or torch, same kind out.

    ``features``: ``[..., T, 262]``; ``yaw``: a number or an array ``[...]`` (one angle per leading
    index); ``shift``: None, ``(2,)`` or ``[..., 2]``. Positions turn and move, velocities only turn;
    the 6D part (local rotations of joints 1..21) and the contacts do not change. Exact: it equals
    ``encode`` of the turned and moved joints.
    """
    _check_features(features)
    torch_in = _is_torch(features)
    if torch_in:
        import torch
        lib, f = torch, features
        yaw = torch.as_tensor(yaw, dtype=f.dtype, device=f.device)
    else:
        lib, f = np, np.asarray(features)
        yaw = np.asarray(yaw, dtype=f.dtype)
    lead = tuple(f.shape[:-2])
    c, s = lib.cos(yaw), lib.sin(yaw)
    c = c.reshape(tuple(c.shape) + (1, 1))
    s = s.reshape(tuple(s.shape) + (1, 1))
    out = f.clone() if torch_in else f.copy()
    for sl in (POS, VEL):
        xyz = f[..., sl].reshape(lead + (f.shape[-2], NUM_JOINTS, 3))
        x, z = xyz[..., 0], xyz[..., 2]
        nx, nz = c * x + s * z, -s * x + c * z          # rot_y(yaw) @ (x, y, z)
        if sl is POS and shift is not None:
            sh = lib.as_tensor(shift, dtype=f.dtype, device=f.device) if torch_in else np.asarray(shift, f.dtype)
            sh = sh.reshape(tuple(sh.shape[:-1]) + (1, 1, 2))
            nx, nz = nx + sh[..., 0], nz + sh[..., 1]
        new = lib.stack([nx, xyz[..., 1], nz], -1)
        out[..., sl] = new.reshape(lead + (f.shape[-2], 66))
    return out
