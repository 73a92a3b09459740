"""Body capsules of the 22-joint skeleton and the geometry shared by `eval physics` and the clean-up.

A capsule is the set of points within ``radius`` of the segment between two joints. The radii are
those of an average adult (metres); ``docs/EVALUATION.md`` lists them. Numpy only (no torch).
"""
from __future__ import annotations

import numpy as np

# (name, joint a, joint b, radius in metres); a == b is a sphere around the joint
CAPSULES = (
    ("hips", 1, 2, 0.10),
    ("lower_torso", 0, 6, 0.13),
    ("upper_torso", 6, 12, 0.13),
    ("shoulders", 16, 17, 0.06),
    ("head", 12, 15, 0.10),
    ("left_thigh", 1, 4, 0.075),
    ("right_thigh", 2, 5, 0.075),
    ("left_shin", 4, 7, 0.055),
    ("right_shin", 5, 8, 0.055),
    ("left_foot", 7, 10, 0.045),
    ("right_foot", 8, 11, 0.045),
    ("left_upper_arm", 16, 18, 0.05),
    ("right_upper_arm", 17, 19, 0.05),
    ("left_forearm", 18, 20, 0.04),
    ("right_forearm", 19, 21, 0.04),
    ("left_hand", 20, 20, 0.05),
    ("right_hand", 21, 21, 0.05),
)
CAPSULE_NAMES = tuple(c[0] for c in CAPSULES)
CAPSULE_A = np.array([c[1] for c in CAPSULES])
CAPSULE_B = np.array([c[2] for c in CAPSULES])
CAPSULE_RADII = np.array([c[3] for c in CAPSULES])
HAND_CAPSULES = tuple(i for i, c in enumerate(CAPSULES) if c[0].endswith("_hand"))
# capsules that make up the body proper (every capsule but the hands): hands touch on purpose
BODY_CAPSULES = tuple(i for i in range(len(CAPSULES)) if i not in HAND_CAPSULES)
CORE_CAPSULES = tuple(i for i, c in enumerate(CAPSULES)
                      if c[0] in ("hips", "lower_torso", "upper_torso", "head"))

TORSO_JOINTS = (0, 3, 6, 9, 12)      # pelvis, spine1, spine2, spine3, neck
TORSO_NEAR_M = 0.10                  # a joint closer than this to the other's torso joint is "inside"


def joint_in_torso(j: np.ndarray, near: float = TORSO_NEAR_M) -> np.ndarray:
    """Per frame, whether any joint of one person is within ``near`` (0.10 m) of a torso joint (0, 3,
    6, 9, 12) of the other, bool ``[T]``, for joints ``[2, T, 22, 3]`` (metres). The statistic of
    `eval physics` and the score of the sampler's draw selection (`pipeline.start_score`)."""
    out = np.zeros(j.shape[1], dtype=bool)
    for p in (0, 1):
        d = np.linalg.norm(j[p][:, :, None, :] - j[1 - p][:, None, list(TORSO_JOINTS), :], axis=-1)
        out |= (d < near).any(axis=(1, 2))
    return out


def closest_points(p1, q1, p2, q2, eps: float = 1e-12):
    """Closest points between segments ``p1-q1`` and ``p2-q2`` (``[..., 3]`` each, broadcasting).

    Returns ``(s, t)``: the parameters in [0, 1] of the closest points ``p1 + s (q1 - p1)`` and
    ``p2 + t (q2 - p2)``. Degenerate segments (points) are handled. Vectorised form of the textbook
    clamped solution (Ericson, Real-Time Collision Detection, 5.1.9)."""
    d1 = q1 - p1
    d2 = q2 - p2
    r = p1 - p2
    a = np.sum(d1 * d1, -1)
    e = np.sum(d2 * d2, -1)
    f = np.sum(d2 * r, -1)
    c = np.sum(d1 * r, -1)
    b = np.sum(d1 * d2, -1)
    a_ok, e_ok = a > eps, e > eps
    a_s = np.where(a_ok, a, 1.0)
    e_s = np.where(e_ok, e, 1.0)
    denom = a * e - b * b
    s = np.where(denom > eps, np.clip((b * f - c * e) / np.where(denom > eps, denom, 1.0), 0.0, 1.0), 0.0)
    t = (b * s + f) / e_s
    s = np.where(t < 0, np.clip(-c / a_s, 0.0, 1.0), np.where(t > 1, np.clip((b - c) / a_s, 0.0, 1.0), s))
    t = np.clip(t, 0.0, 1.0)
    # one or both segments are points
    s = np.where(a_ok, s, 0.0)
    t = np.where(a_ok, t, np.clip(f / e_s, 0.0, 1.0))
    s = np.where(a_ok & ~e_ok, np.clip(-c / a_s, 0.0, 1.0), s)
    t = np.where(e_ok, t, 0.0)
    return s, t


def segment_distance(p1, q1, p2, q2) -> np.ndarray:
    """Shortest distance between segments ``p1-q1`` and ``p2-q2`` (``[..., 3]``, broadcasting)."""
    s, t = closest_points(p1, q1, p2, q2)
    c1 = p1 + s[..., None] * (q1 - p1)
    c2 = p2 + t[..., None] * (q2 - p2)
    return np.linalg.norm(c1 - c2, axis=-1)


def capsule_overlaps(ja, jb, caps_a=None, caps_b=None):
    """Overlap depths between the capsules of two people.

    ``ja``, ``jb``: joints ``[..., 22, 3]`` (the same leading shape). ``caps_a``/``caps_b``: capsule
    indices into ``CAPSULES`` (default all). Returns ``depth [..., Na, Nb]`` = ``r_a + r_b - distance``
    (positive where the capsules overlap) and the closest points ``(ca, cb)`` ``[..., Na, Nb, 3]``."""
    ia = np.arange(len(CAPSULES)) if caps_a is None else np.asarray(caps_a)
    ib = np.arange(len(CAPSULES)) if caps_b is None else np.asarray(caps_b)
    pa, qa = ja[..., CAPSULE_A[ia], :][..., :, None, :], ja[..., CAPSULE_B[ia], :][..., :, None, :]
    pb, qb = jb[..., CAPSULE_A[ib], :][..., None, :, :], jb[..., CAPSULE_B[ib], :][..., None, :, :]
    s, t = closest_points(pa, qa, pb, qb)
    ca = pa + s[..., None] * (qa - pa)
    cb = pb + t[..., None] * (qb - pb)
    dist = np.linalg.norm(ca - cb, axis=-1)
    depth = CAPSULE_RADII[ia][:, None] + CAPSULE_RADII[ib][None, :] - dist
    return depth, ca, cb
