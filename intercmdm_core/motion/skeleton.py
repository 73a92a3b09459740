"""The 22-joint SMPL-style skeleton every motion in this project uses.

Numbers copied from ``shared/data/smpl22_skeleton.json`` (HumanML3D's ``paramUtil.py``, MIT, and bone
lengths measured on HumanML3D sample 012314). Frame: y-up, the body faces +Z, its left is +X.

The constants are plain Python tuples so that this module (and ``bonemap.py``, which imports it) loads
without numpy or torch, e.g. inside Blender. Wrap them with ``np.asarray`` where an array is needed;
``rest_joints()`` returns one.
"""
from __future__ import annotations

NUM_JOINTS = 22

JOINT_NAMES = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist",
)
JOINT_INDEX = {name: i for i, name in enumerate(JOINT_NAMES)}

# parent of each joint (-1 for the root); every parent index is smaller than its child's
PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19)

# HumanML3D's t2m_kinematic_chain: right leg, left leg, spine+head, right arm, left arm
KINEMATIC_CHAIN = (
    (0, 2, 5, 8, 11),
    (0, 1, 4, 7, 10),
    (0, 3, 6, 9, 12, 15),
    (9, 14, 17, 19, 21),
    (9, 13, 16, 18, 20),
)

# unit direction of each joint from its parent in the rest pose (HumanML3D t2m_raw_offsets)
RAW_OFFSETS = (
    (0, 0, 0), (1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, -1, 0), (0, 1, 0), (0, -1, 0),
    (0, -1, 0), (0, 1, 0), (0, 0, 1), (0, 0, 1), (0, 1, 0), (1, 0, 0), (-1, 0, 0), (0, 0, 1),
    (0, -1, 0), (0, -1, 0), (0, -1, 0), (0, -1, 0), (0, -1, 0), (0, -1, 0),
)

# length of the bone from each joint's parent to the joint, metres
BONE_LENGTHS = (
    0.0, 0.10307, 0.10988, 0.13157, 0.39362, 0.39019, 0.14319, 0.43243, 0.42564, 0.05736,
    0.14338, 0.14942, 0.21936, 0.13749, 0.14338, 0.10304, 0.13161, 0.12298, 0.25684, 0.26309,
    0.26601, 0.26988,
)

# RAW_OFFSETS * BONE_LENGTHS: offset of each joint from its parent in the rest pose, metres
REST_OFFSETS = (
    (0.0, 0.0, 0.0), (0.10307, 0.0, 0.0), (-0.10988, 0.0, 0.0), (0.0, 0.13157, 0.0),
    (0.0, -0.39362, 0.0), (0.0, -0.39019, 0.0), (0.0, 0.14319, 0.0), (0.0, -0.43243, 0.0),
    (0.0, -0.42564, 0.0), (0.0, 0.05736, 0.0), (0.0, 0.0, 0.14338), (0.0, 0.0, 0.14942),
    (0.0, 0.21936, 0.0), (0.13749, 0.0, 0.0), (-0.14338, 0.0, 0.0), (0.0, 0.0, 0.10304),
    (0.0, -0.13161, 0.0), (0.0, -0.12298, 0.0), (0.0, -0.25684, 0.0), (0.0, -0.26309, 0.0),
    (0.0, -0.26601, 0.0), (0.0, -0.26988, 0.0),
)

# mirror permutation: joint i of a mirrored body is joint LEFT_RIGHT[i] of the original (x negated)
LEFT_RIGHT = (0, 2, 1, 3, 5, 4, 6, 8, 7, 9, 11, 10, 12, 14, 13, 15, 17, 16, 19, 18, 21, 20)

# feet: (ankle, toe) per side, as InterGen's foot contacts use them
LEFT_FOOT = (7, 10)
RIGHT_FOOT = (8, 11)
FOOT_JOINTS = LEFT_FOOT + RIGHT_FOOT          # the order of the 4 contact features
# joints that give the facing: right hip, left hip, right shoulder, left shoulder
FACE_JOINTS = (2, 1, 17, 16)

# the child whose direction fixes each joint's swing rotation in inverse kinematics (-1: none).
# The root's rotation comes from the facing instead; leaves (feet, head, wrists) get identity.
PRIMARY_CHILD = (-1, 4, 5, 6, 7, 8, 9, 10, 11, 12, -1, -1, 15, 16, 17, -1, 18, 19, 20, 21, -1, -1)


def rest_joints():
    """Rest-pose joint positions, numpy float64 ``[22, 3]`` metres: root at the origin, FK of
    ``REST_OFFSETS`` down the parent tree (y-up, facing +Z, left +X)."""
    import numpy as np

    offsets = np.asarray(REST_OFFSETS, dtype=np.float64)
    out = np.zeros((NUM_JOINTS, 3))
    for j in range(1, NUM_JOINTS):
        out[j] = out[PARENTS[j]] + offsets[j]
    return out


def children(joint: int) -> tuple:
    """Indices of the children of ``joint``."""
    if not 0 <= int(joint) < NUM_JOINTS:
        raise ValueError(f"joint must be in 0..{NUM_JOINTS - 1}, got {joint!r}")
    return tuple(i for i, p in enumerate(PARENTS) if p == joint)
