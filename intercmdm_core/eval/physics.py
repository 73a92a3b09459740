"""Physical plausibility statistics of two-person motion (`intercmdm eval physics`). Numpy only.

    from intercmdm_core.eval.physics import physics_stats
    stats = physics_stats(joints, fps=30)        # joints [2, T, 22, 3] or [T, 22, 3], metres, y-up

Every statistic is defined in docs/EVALUATION.md, section "eval physics". The floor is the plane
y = ``floor`` (0 in the canonical frame of generated motion and of BVH pairs loaded by
``eval physics``). Statistics that need two people are ``None`` for one person. Share statistics
count frames of the take (a frame counts when either person meets the condition).
"""
from __future__ import annotations

import numpy as np

from ..motion.bodies import BODY_CAPSULES, capsule_overlaps, joint_in_torso
from ..motion.cleanup import soft_lowest_weights
from ..motion.skeleton import FOOT_JOINTS, NUM_JOINTS, PARENTS

FPS = 30
# a foot joint is in ground contact while it is this low (metres above the floor): ankles, toes
SKATE_HEIGHT = {7: 0.12, 8: 0.12, 10: 0.05, 11: 0.05}
FLOOR_DEPTH_M = 0.02          # "under the floor": a joint more than 2 cm below it
FLOAT_HEIGHT_M = 0.10         # "floating": the lowest joint more than 10 cm above the floor
PENETRATION_SHARE_M = 0.02    # a frame counts as inter-penetrating when an overlap is deeper than this
STEP_FOOT_TAU_M = 0.02        # step share: the planted foot is a soft minimum of the foot heights, this soft
STEP_MOVING_M_S = 0.3         # ... over the frames where the pelvis moves faster than this on the ground
STEP_MIN_FRAMES = 15          # ... and at least this many of them (else None: the take stands still)
SWAY_SIGMA_S = 1.0 / 15.0     # pelvis sway: the ground path is smoothed by a Gaussian of this width (2 frames at 30 fps)
SWAY_SIGMA_FRAMES = SWAY_SIGMA_S * FPS
BONES = tuple(range(1, NUM_JOINTS))

# statistics and whether larger is worse (for the "worst" of a summary)
STAT_KEYS = {
    "skating_m_s": True, "floor_penetration_max_m": True, "floor_penetration_mean_m": True,
    "floor_penetration_share": True, "floating_mean_m": True, "floating_share": True,
    "limb_length_variation": True, "limb_length_variation_max": True, "jitter_m_s2": True,
    "penetration_max_m": True, "penetration_mean_m": True, "penetration_share": True,
    "joint_in_torso_share": True, "pelvis_gap_min_m": False, "pelvis_gap_median_m": False,
    "step_share": False, "pelvis_sway_m_s2": True,
}


def _joints(joints) -> np.ndarray:
    j = np.asarray(joints, dtype=np.float64)
    if j.ndim == 3:
        j = j[None]
    if j.ndim != 4 or j.shape[0] not in (1, 2) or j.shape[2:] != (NUM_JOINTS, 3):
        raise ValueError(f"joints: expected [T, 22, 3] or [2, T, 22, 3], got {np.shape(joints)}")
    if j.shape[1] < 3:
        raise ValueError(f"joints: need at least 3 frames, got {j.shape[1]}")
    if not np.isfinite(j).all():
        raise ValueError("joints: contain NaN or infinite values")
    return j


def skating(j: np.ndarray, fps: float = FPS, floor: float = 0.0) -> float:
    """Mean horizontal speed (m/s) of the foot joints 7, 8, 10, 11 over the transitions t -> t+1
    where the joint is low at both frames (below 0.12 m for ankles, 0.05 m for toes). NaN when no
    foot is ever low."""
    feet = j[:, :, list(FOOT_JOINTS)]                                  # [P, T, 4, 3]
    h = feet[..., 1] - floor
    lim = np.array([SKATE_HEIGHT[k] for k in FOOT_JOINTS])
    low = (h[:, 1:] < lim) & (h[:, :-1] < lim)
    if not low.any():
        return float("nan")
    speed = np.linalg.norm(feet[:, 1:, :, [0, 2]] - feet[:, :-1, :, [0, 2]], axis=-1) * fps
    return float(speed[low].mean())


def step_share(j: np.ndarray, fps: float = FPS) -> float | None:
    """How much of the body's travel its steps make: over the transitions t -> t+1 where a pelvis moves
    faster than 0.3 m/s on the ground, the pelvis's ground velocity minus that of the planted foot (the
    foot joints 7, 8, 10, 11 weighted by a soft minimum of their heights, 2 cm soft), projected on the
    pelvis's direction of travel, summed, over the pelvis's ground path there. 1: the planted foot
    stays put while the body moves over it (walking); 0: the feet move along with the body (a glide).
    Pooled over people; None with fewer than 15 such transitions (a take that stands still)."""
    feet = j[:, :, list(FOOT_JOINTS)]                                  # [P, T, 4, 3]
    w = soft_lowest_weights(feet[..., 1], STEP_FOOT_TAU_M)
    w = 0.5 * (w[:, 1:] + w[:, :-1])                                   # [P, T-1, 4]
    foot_v = (w[..., None] * (feet[:, 1:, :, [0, 2]] - feet[:, :-1, :, [0, 2]])).sum(2) * fps   # [P, T-1, 2]
    pel_v = (j[:, 1:, 0, [0, 2]] - j[:, :-1, 0, [0, 2]]) * fps        # [P, T-1, 2]
    speed = np.linalg.norm(pel_v, axis=-1)
    moving = speed > STEP_MOVING_M_S
    if int(moving.sum()) < STEP_MIN_FRAMES:
        return None
    along = ((pel_v - foot_v)[moving] * pel_v[moving]).sum(-1) / speed[moving]
    return float(along.sum() / speed[moving].sum())


def bone_lengths(j: np.ndarray) -> np.ndarray:
    """Lengths of the 21 bones (joint k to its parent, k = 1..21), ``[..., 21]``."""
    par = [PARENTS[k] for k in BONES]
    return np.linalg.norm(j[..., list(BONES), :] - j[..., par, :], axis=-1)


def limb_length_variation(j: np.ndarray) -> tuple:
    """Per person and bone, the coefficient of variation (std / mean) of its length over the take;
    returns (mean over bones and people, max)."""
    L = bone_lengths(j)                                               # [P, T, 21]
    cv = L.std(axis=1) / np.maximum(L.mean(axis=1), 1e-9)
    return float(cv.mean()), float(cv.max())


def jitter(j: np.ndarray, fps: float = FPS) -> float:
    """Mean joint acceleration magnitude (m/s^2): ``|x[t+1] - 2 x[t] + x[t-1]| * fps^2`` averaged over
    people, interior frames and joints."""
    acc = j[:, 2:] - 2.0 * j[:, 1:-1] + j[:, :-2]
    return float(np.linalg.norm(acc, axis=-1).mean() * fps * fps)


def gaussian_kernel(sigma: float) -> np.ndarray:
    """The normalised Gaussian of ``sigma`` samples, radius ``ceil(3 sigma)``: ``[2 r + 1]`` weights summing
    to 1. The one kernel of the pelvis sway, here (`gaussian_smooth`) and in the VAE's sway term."""
    if not sigma > 0:
        raise ValueError(f"sigma: must be positive, got {sigma!r}")
    r = int(np.ceil(3.0 * sigma))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    return k / k.sum()


def gaussian_smooth(x: np.ndarray, sigma: float, axis: int) -> np.ndarray:
    """``x`` smoothed along ``axis`` by `gaussian_kernel` (``sigma`` samples, radius 3 sigma), same
    shape. The ends are extended by point reflection (``2 x[0] - x[i]``; in a straight line where ``x`` is
    too short for that), so a straight line at constant speed passes unchanged, ends included."""
    k = gaussian_kernel(sigma)
    r = len(k) // 2
    x = np.moveaxis(np.asarray(x, dtype=np.float64), axis, 0)
    n = x.shape[0]
    if n > r:
        left, right = 2.0 * x[:1] - x[r:0:-1], 2.0 * x[-1:] - x[-2:-r - 2:-1]
    else:           # too short to reflect: the end steps continued in a straight line
        i = np.arange(r, 0, -1).reshape((-1,) + (1,) * (x.ndim - 1))
        d0, d1 = (x[1:2] - x[:1], x[-1:] - x[-2:-1]) if n > 1 else (0.0 * x[:1], 0.0 * x[:1])
        left, right = x[:1] - i * d0, x[-1:] + i[::-1] * d1
    pad = np.concatenate([left, x, right], axis=0)
    out = sum(w * pad[i:i + x.shape[0]] for i, w in enumerate(k))
    return np.moveaxis(out, 0, axis)


def pelvis_sway(j: np.ndarray, fps: float = FPS) -> float:
    """Mean horizontal acceleration (m/s²) of the pelvis's ground path once smoothed by a Gaussian of
    `SWAY_SIGMA_S`: the body's slow wobble and drift, with the frame-to-frame noise that `jitter`
    measures taken out. Real (`--bvh`): the CMU pairs 0.36 (alternating squats) to 1.11, salsa 4.2-4.7.
    NaN for fewer than 3 frames."""
    if j.shape[1] < 3:
        return float("nan")
    p = gaussian_smooth(j[:, :, 0][..., [0, 2]], SWAY_SIGMA_S * fps, axis=1)      # [P, T, 2]
    acc = p[:, 2:] - 2.0 * p[:, 1:-1] + p[:, :-2]
    return float(np.linalg.norm(acc, axis=-1).mean() * fps * fps)


def body_overlap_depth(j: np.ndarray) -> np.ndarray:
    """Per frame, the deepest overlap (m, >= 0) between a body capsule of one person and one of the
    other (hands excluded), ``[T]``."""
    depth, _, _ = capsule_overlaps(j[0], j[1], BODY_CAPSULES, BODY_CAPSULES)
    return np.maximum(depth.reshape(depth.shape[0], -1).max(-1), 0.0)


def physics_stats(joints, fps: float = FPS, floor: float = 0.0) -> dict:
    """All statistics of `eval physics` for one take: ``joints [2, T, 22, 3]`` (or one person,
    ``[T, 22, 3]``), metres, y-up, at ``fps``. Returns a dict of floats (``None`` where a statistic
    needs two people, NaN for skating without any low foot); definitions in docs/EVALUATION.md."""
    if not (isinstance(fps, (int, float)) and not isinstance(fps, bool) and fps > 0):
        raise ValueError(f"fps: must be a positive number, got {fps!r}")
    j = _joints(joints)
    P, T = j.shape[:2]
    y = j[..., 1] - floor                                             # [P, T, 22]
    low = y.min(axis=2)                                               # [P, T] lowest joint
    depth = np.maximum(-low, 0.0)
    var_mean, var_max = limb_length_variation(j)
    out = {
        "frames": int(T), "people": int(P),
        "skating_m_s": skating(j, fps, floor),
        "floor_penetration_max_m": float(depth.max()),
        "floor_penetration_mean_m": float(depth.mean()),
        "floor_penetration_share": float((depth > FLOOR_DEPTH_M).any(axis=0).mean()),
        "floating_mean_m": float(np.maximum(low, 0.0).mean()),
        "floating_share": float((low > FLOAT_HEIGHT_M).any(axis=0).mean()),
        "limb_length_variation": var_mean,
        "limb_length_variation_max": var_max,
        "jitter_m_s2": jitter(j, fps),
        "step_share": step_share(j, fps),
        "pelvis_sway_m_s2": pelvis_sway(j, fps),
        "penetration_max_m": None, "penetration_mean_m": None, "penetration_share": None,
        "joint_in_torso_share": None, "pelvis_gap_min_m": None, "pelvis_gap_median_m": None,
    }
    if P == 2:
        pen = body_overlap_depth(j)
        gap = np.linalg.norm(j[0, :, 0] - j[1, :, 0], axis=-1)
        out.update({
            "penetration_max_m": float(pen.max()),
            "penetration_mean_m": float(pen.mean()),
            "penetration_share": float((pen > PENETRATION_SHARE_M).mean()),
            "joint_in_torso_share": float(joint_in_torso(j).mean()),
            "pelvis_gap_min_m": float(gap.min()),
            "pelvis_gap_median_m": float(np.median(gap)),
        })
    return out


def summarize(takes: list) -> dict:
    """Aggregate per-take statistics (dicts of `physics_stats`, each with a ``name``): the
    frame-weighted ``mean`` of every statistic, and the ``worst`` value with the take it comes from
    (largest, or smallest for the pelvis gaps). Missing values (None/NaN) are skipped."""
    mean, worst, worst_take = {}, {}, {}
    for key, larger_is_worse in STAT_KEYS.items():
        rows = [(t[key], t["frames"], t.get("name")) for t in takes
                if t.get(key) is not None and np.isfinite(t[key])]
        if not rows:
            mean[key] = worst[key] = worst_take[key] = None
            continue
        v = np.array([r[0] for r in rows])
        w = np.array([r[1] for r in rows], dtype=np.float64)
        mean[key] = float((v * w).sum() / w.sum())
        k = int(np.argmax(v) if larger_is_worse else np.argmin(v))
        worst[key], worst_take[key] = float(v[k]), rows[k][2]
    return {"takes": len(takes), "frames": int(sum(t["frames"] for t in takes)),
            "mean": mean, "worst": worst, "worst_take": worst_take}


# the statistics reported per segment of a multi-segment take (`segment_stats`)
SEGMENT_KEYS = ("jitter_m_s2", "skating_m_s", "step_share", "pelvis_sway_m_s2", "joint_in_torso_share",
                "pelvis_gap_min_m", "pelvis_gap_median_m", "floor_penetration_share", "limb_length_variation_max")


def segment_stats(joints, boundaries, captions=(), fps: float = FPS, floor: float = 0.0) -> list:
    """`physics_stats` of every segment of a take on its own frames, so that a take that mixes kinds
    of motion (a greeting, then salsa) is compared with real motion of each kind: one dict per
    segment, ``{"segment": i, "caption", "start", "frames", **SEGMENT_KEYS}``. ``boundaries`` are the
    segments' start frames followed by the take's end (`Motion.boundaries`). A segment of fewer than 3
    frames (too short for an acceleration) gets its ``start`` and ``frames`` only."""
    j = _joints(joints)
    b = [int(x) for x in np.asarray(boundaries).reshape(-1)]
    if len(b) < 2 or b[0] != 0 or b[-1] != j.shape[1] or any(x >= y for x, y in zip(b, b[1:])):
        raise ValueError(f"boundaries: expected increasing start frames from 0 and the take's end "
                         f"({j.shape[1]}), got {b}")
    caps = list(captions)
    out = []
    for i, (lo, hi) in enumerate(zip(b, b[1:])):
        row = {"segment": i, "caption": caps[i] if i < len(caps) else None, "start": lo, "frames": hi - lo}
        if hi - lo >= 3:
            st = physics_stats(j[:, lo:hi], fps=fps, floor=floor)
            row.update({k: st[k] for k in SEGMENT_KEYS})
        out.append(row)
    return out


def summarize_segments(takes: list) -> list:
    """Per segment index over takes that carry ``segments`` (`segment_stats`; takes of one timeline,
    so segment i is the same caption in each): ``{"segment", "caption", "takes", "mean", "worst"}``
    for every key of SEGMENT_KEYS, mean weighted by frames, worst as in `summarize`."""
    rows = [t["segments"] for t in takes if t.get("segments")]
    if not rows:
        return []
    out = []
    for i in range(max(len(r) for r in rows)):
        segs = [dict(r[i], name=f"s{i}") for r in rows if i < len(r) and "jitter_m_s2" in r[i]]
        if not segs:
            continue
        s = summarize(segs)
        out.append({"segment": i, "caption": segs[0]["caption"], "takes": len(segs),
                    "mean": {k: s["mean"][k] for k in SEGMENT_KEYS},
                    "worst": {k: s["worst"][k] for k in SEGMENT_KEYS}})
    return out


__all__ = ["physics_stats", "summarize", "segment_stats", "summarize_segments", "SEGMENT_KEYS", "skating",
           "step_share", "limb_length_variation", "jitter", "body_overlap_depth", "joint_in_torso", "bone_lengths",
           "STAT_KEYS", "pelvis_sway", "gaussian_kernel", "gaussian_smooth"]
