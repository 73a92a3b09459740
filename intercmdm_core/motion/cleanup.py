"""The physical clean-up pass: rigid bodies, planted feet, the floor, no body inside the other, jitter.

Numpy only (the Blender add-on imports this module inside Blender, where torch may be missing).

    from intercmdm_core.motion.cleanup import Cleanup, cleanup_motion
    clean = cleanup_motion(joints)                     # a whole take, [2, T, 22, 3] (or [T, 22, 3])
    cu = Cleanup(config)                               # streaming: block by block
    for block in blocks:                               # [2, n, 22, 3] each, in order
        out = cu.push(block, contacts=None)            # the frames cleaned now (see below)
    out = cu.flush()                                   # the end of the take: the frames held back
    state = cu.state_dict()                            # JSON-able; Cleanup.from_state(state, config)

**Look-ahead.** The pass holds back the last ``lookahead_frames`` (L, default 4) frames of every block
and cleans them with the next block, once the frames after them are known: ``push`` returns the L
frames held from before, then the block but its last L (the first block of a take gives n - L frames);
``flush`` cleans what is held without look-ahead (one-sided, the end of a take or of a generate call)
and returns it. So every frame but the last L of a take is smoothed with ``smooth_half_window``
frames on both sides; there are no one-sided fits at the block seams. ``cleanup_motion`` is the
same pushes (12-frame blocks) and one flush. The state carries everything the next block needs
(the held frames, the last raw frames, the skeleton, the foot locks, the separation), so a take
cleaned in one go (``cleanup_motion``) or pushed block by block (the same 12-frame blocks, then a
flush) gives the same frames; a take generated and extended later is the
same up to the frames the first call flushed, and blends from them (the seam).

Steps, per emitted chunk (docs/DESIGN.md, "Physical clean-up", gives every number):

1. **Jitter.** A local quadratic least-squares fit (Savitzky-Golay) over ``smooth_half_window``
   frames each side (at most L of them ahead); a parabola passes unchanged (no lag), a clap keeps its
   peak. It is applied as strongly as the motion is noisy (a per-person estimate from third vs
   second differences), so captured motion passes unsmoothed. A chunk starts where the previous one
   ended: the previous last frame is refitted with the new frames and the difference blended out
   over ``seam_blend_frames`` (after a flush, or when the noise weight changed).
2. **Rigid bodies.** The bone lengths (and the shape of the pelvis and the chest, the joints with
   several children) are fixed from the first block of the take, or given (``bone_lengths``, e.g.
   from the target armature). Each frame is then rebuilt by forward kinematics: the pelvis and spine3
   turn as rigid bodies (the rotation that best fits their children, Kabsch), every other bone turns
   to aim at the joint's observed position. Limb lengths never change.
3. **Floor.** Where a joint is below the floor, the whole body (its root height) is raised; where
   the fixed skeleton left it floating above where the motion stood, it is lowered.
4. **No body inside the other.** The roots are moved apart on the ground, smoothly over time, until
   the body capsules (``motion/bodies.py``, all but the arms) of the two people overlap by at most
   ``overlap_tolerance``, no joint but the arms comes within 0.10 m of the other's torso joints, and
   the pelvises are ``min_pelvis_gap`` apart. Hand-hand and hand-body contacts the motion had before
   the push are kept by two-bone arm IK: the hand follows the body (or hand) it touched. An elbow or
   wrist the motion puts within 0.10 m of the other's torso joints is moved out by arm IK.
5. **Feet.** A foot joint (ankle, toe) is planted while it is low (``contact_heights``) and slow
   (``contact_speed``, or ``model_contact_speed`` when the model's contact feature says so). A
   planted joint is locked on the ground where it landed, creeping after the motion at most at
   ``creep_speed``; a lock blends out over ``lock_blend_frames`` and lets go when the foot rises, moves
   fast, drifts away or the leg would over-stretch. A fast foot clears the floor. Two-bone leg IK
   (hip-knee-ankle, the knee keeping its bending plane) places the leg; feet stay above the floor.
6. **Second smoothing.** The corrections (steps 2-5) follow the noisy motion, so they add jitter of
   their own, also to clean motion: they are smoothed fully, whatever the noise estimate (the body's,
   steps 2-4, over ``correction_half_window`` frames each side; the feet's over
   ``smooth_half_window``, so a planted foot stays planted), and the motion once more as strongly as
   it is noisy. For the frames near the end of a chunk this needs the held frames corrected: they
   go through steps 2-5 provisionally (the state is put back) and are cleaned for good with the
   next block. Then the rigid fit and the floor once more.

In reaction mode pass ``fixed=(o,)`` (0-based person index): that person is never changed, and all
separation is done by the other.
"""
from __future__ import annotations

import copy
import time
from dataclasses import asdict

import numpy as np

from ..config import CleanupConfig
from .skeleton import NUM_JOINTS, PARENTS
from .bodies import (CAPSULE_A, CAPSULE_B, CAPSULE_NAMES, CAPSULE_RADII, HAND_CAPSULES,
                     TORSO_JOINTS, TORSO_NEAR_M, capsule_overlaps, closest_points)

FPS = 30
BLOCK_FRAMES = 12
STATE_VERSION = 2                # 2: frames held back for the look-ahead (``held``); 1 still loads
# what the corrections change: kept aside while the look-ahead frames go through them provisionally
# the arrays of the state (``state_dict``), all None until first needed
_ARRAYS = ("raw_tail", "raw_tail_emitted", "out_tail", "out_tail_emitted", "corr_tail", "corr_tail_emitted",
           "feet_tail", "feet_tail_emitted", "noise_hist", "noise_weight", "prev_out", "prev_body", "lock_on",
           "lock_pos", "off", "blend_from", "blend_i", "prev_tgt", "sep", "sep_dir", "hand_w", "held",
           "held_contacts")
_SPECULATIVE = ("prev_body", "lock_on", "lock_pos", "off", "blend_from", "blend_i", "prev_tgt", "sep",
                "sep_dir", "hand_w")
# joints whose children move with them as one rigid body: pelvis (hips, spine1), spine3 (neck, collars)
_MULTI = {0: (1, 2, 3), 9: (12, 13, 14)}
_LEGS = ((1, 4, 7, 10), (2, 5, 8, 11))     # hip, knee, ankle, toe; left then right
_ARMS = ((16, 18, 20), (17, 19, 21))       # shoulder, elbow, wrist
_TORSO_CAPS = tuple(CAPSULE_NAMES.index(n) for n in ("lower_torso", "upper_torso"))
# the capsules the roots are pushed apart for: all but the arms (which reach, touch and hold)
_PUSH_CAPSULES = tuple(i for i, c in enumerate(CAPSULE_NAMES) if not c.endswith(("_hand", "_forearm", "_upper_arm")))
_BODY_JOINTS = list(range(16))           # every joint but the arms (shoulders, elbows, wrists)
_BODY_NO_HANDS = tuple(i for i in range(len(CAPSULE_NAMES)) if i not in HAND_CAPSULES)
_HAND_MARGIN = 0.02                        # a wrist pushed out of a torso stops this far outside it


# ----------------------------------------------------------------------------- small helpers

def _unit(v, eps=1e-9):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, eps), n[..., 0]


def _surface_distance(points, joints, caps):
    """Distance from ``points [n, 3]`` to the surface of the capsules ``caps`` of ``joints [n, 22, 3]``
    (negative inside), ``[n, K]``."""
    a, b = joints[:, CAPSULE_A[list(caps)]], joints[:, CAPSULE_B[list(caps)]]
    pt = points[:, None, :]
    s, _ = closest_points(a, b, pt, pt)
    c = a + s[..., None] * (b - a)
    return np.linalg.norm(pt - c, axis=-1) - CAPSULE_RADII[list(caps)]


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def kabsch(rest, obs):
    """Rotations ``R [..., 3, 3]`` with ``obs ~ R @ rest`` in the least-squares sense, for point sets
    ``rest``, ``obs`` ``[..., K, 3]`` (vectors from the joint to its children)."""
    H = np.einsum("...ki,...kj->...ij", rest, obs)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.ones(U.shape[:-1])
    D[..., -1] = np.where(d == 0, 1.0, d)
    return np.einsum("...ji,...j,...kj->...ik", Vt, D, U)


def quadratic_weights(n_past: int, n: int, half: int) -> np.ndarray:
    """Weights ``[n, n_past + n]``: output frame i (the i-th of the block, which follows ``n_past``
    earlier frames) is the value at i of the least-squares parabola through the frames
    ``i - half .. i + half`` that exist (earlier frames, the block). Rows sum to 1."""
    m = n_past + n
    W = np.zeros((n, m))
    for i in range(n):
        c = n_past + i
        lo, hi = max(0, c - half), min(m - 1, c + half)
        o = np.arange(lo, hi + 1) - c
        deg = min(2, len(o) - 1)
        A = np.vander(o.astype(np.float64), deg + 1, increasing=True)
        W[i, lo:hi + 1] = np.linalg.pinv(A)[0]
    return W


def two_bone_ik(root, mid, target, l1, l2, reach: float = 1.0 - 1e-9):
    """Positions of the middle and end joints of a two-bone chain (hip-knee-ankle, shoulder-elbow-
    wrist) with bone lengths ``l1``, ``l2`` whose end reaches ``target`` (as near as the lengths
    allow), bending in the plane of the current middle joint ``mid``. ``[..., 3]`` each."""
    l1 = np.asarray(l1, dtype=np.float64)
    l2 = np.asarray(l2, dtype=np.float64)
    u, d = _unit(target - root)
    d = np.clip(d, np.abs(l1 - l2) + 1e-6, (l1 + l2) * reach)
    end = root + u * d[..., None]
    pole = (mid - root) - np.sum((mid - root) * u, -1, keepdims=True) * u
    pole, pl = _unit(pole)
    # a straight limb has no bending plane: bend forward-ish (any perpendicular) keeps it defined
    alt = np.cross(u, np.array([1.0, 0.0, 0.0]))
    alt = np.where(np.linalg.norm(alt, axis=-1, keepdims=True) < 1e-6, np.cross(u, [0.0, 0.0, 1.0]), alt)
    pole = np.where((pl < 1e-6)[..., None], _unit(alt)[0], pole)
    cos_a = np.clip((l1 * l1 + d * d - l2 * l2) / (2.0 * l1 * d), -1.0, 1.0)
    sin_a = np.sqrt(1.0 - cos_a * cos_a)
    new_mid = root + (l1 * cos_a)[..., None] * u + (l1 * sin_a)[..., None] * pole
    return new_mid, end


# ----------------------------------------------------------------------------- the pass

class Cleanup:
    """Streaming clean-up of one take for one or two people (see the module docstring).

    ``config``: a ``CleanupConfig`` (the ``cleanup`` section of the model config). ``fixed``: 0-based
    indices of people never to change (reaction mode: the given person). ``floor``: the floor height
    (y) of the frame the joints are in. ``bone_lengths``: optional ``[P, 21]`` lengths (metres) of the
    bones to joints 1..21, e.g. from the target armature; default: measured on the first block.
    """

    def __init__(self, config: CleanupConfig | None = None, *, fixed=(), floor: float = 0.0,
                 bone_lengths=None, fps: float = FPS):
        self.config = config or CleanupConfig()
        self.fixed = tuple(int(p) for p in fixed)
        self.floor = float(floor)
        self.fps = float(fps)
        self.frames = 0
        self.seconds = 0.0
        self.lengths = None if bone_lengths is None else np.asarray(bone_lengths, dtype=np.float64)
        self.rest = None               # {joint: [P, K, 3]} child offsets of the rigid multi-child joints
        # the smoothings: the last frames each one fitted (h + 1 of them) and the fit it emitted last
        self.raw_tail = None           # [P, <=h+1, 22, 3] last raw frames cleaned (first smoothing)
        self.raw_tail_emitted = None   # [P, 22, 3] the last frame of the first smoothing (the seam)
        self.out_tail = None           # [P, <=h+1, 22, 3] ... of the first smoothing (second smoothing)
        self.out_tail_emitted = None
        self.corr_tail = None          # ... of the body corrections (rigid fit, floor, push apart)
        self.corr_tail_emitted = None
        self.feet_tail = None          # ... of the feet corrections
        self.feet_tail_emitted = None
        self.noise_hist = None         # [P, <=noise_blocks] noise estimate of the last blocks (mm)
        self.noise_weight = None       # [P] how strongly each person is smoothed (0..1)
        self.prev_out = None           # [P, 22, 3] the last cleaned frame
        self.prev_body = None          # [P, 22, 3] the last frame before the foot locks (speed test)
        self.lock_on = None            # [P, 2, 2] bool: side (left, right) x joint (ankle, toe) planted
        self.lock_pos = None           # [P, 2, 2, 3] where it is planted
        self.off = None                # [P, 2, 2, 3] applied foot offsets (target - body)
        self.blend_from = None         # [P, 2, 2, 3] offset when the last switch happened
        self.blend_i = None            # [P, 2, 2] frames since the last switch
        self.prev_tgt = None           # [P, 2, 2, 3] the feet of the previous frame (clearance speed)
        self.sep = None                # [1] separation distance of the previous frame
        self.sep_dir = None            # [3] horizontal direction person 2 -> person 1
        self.hand_w = None             # [2, 2] weight of each hand's kept contact (person, side)
        self.held = None               # [P, <=lookahead, 22, 3] raw frames pushed, not yet cleaned
        self.held_contacts = None      # [P, <=lookahead, 4] their model contacts (None: none given)
        self._wcache = {}

    # -- state ----------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """A JSON-able dict with everything needed to continue (``from_state``)."""
        def lst(x):
            return None if x is None else np.asarray(x, dtype=np.float64).tolist()
        return {"version": STATE_VERSION, "fixed": list(self.fixed), "floor": self.floor, "fps": self.fps,
                "frames": self.frames, "lengths": lst(self.lengths),
                "rest": None if self.rest is None else {str(k): lst(v) for k, v in self.rest.items()},
                **{k: lst(getattr(self, k)) for k in _ARRAYS}, "config": asdict(self.config)}

    @classmethod
    def from_state(cls, state: dict, config: CleanupConfig | None = None) -> "Cleanup":
        """Continue a pass from ``state_dict()``. ``config`` defaults to the one stored in the state (a
        setting it lacks takes the code's default). A version 1 state (before the look-ahead) holds no
        frames; its second smoothing kept other frames than this one does, so that smoothing starts
        afresh (the first smoothing, which carries the seam, continues)."""
        version = state.get("version") if isinstance(state, dict) else None
        if version not in (1, STATE_VERSION):
            raise ValueError("cleanup state: not a clean-up state of a known version")
        if config is None:
            config = CleanupConfig(**{k: (tuple(v) if isinstance(v, list) else v)
                                      for k, v in state.get("config", {}).items()})
        cu = cls(config, fixed=state.get("fixed", ()), floor=state.get("floor", 0.0), fps=state.get("fps", FPS))
        cu.frames = int(state.get("frames", 0))

        def arr(key, dtype=np.float64):
            v = state.get(key)
            return None if v is None else np.asarray(v, dtype=dtype)
        cu.lengths = arr("lengths")
        cu.rest = None if state.get("rest") is None else {int(k): np.asarray(v) for k, v in state["rest"].items()}
        for key in _ARRAYS:
            setattr(cu, key, arr(key, bool if key == "lock_on" else np.int64 if key == "blend_i" else np.float64))
        if version == 1:
            cu.out_tail = None
        return cu

    # -- the steps ------------------------------------------------------------------------------
    def _smooth(self, x, stage: str = "raw_tail", future=None, weight=None, half=None):
        """The quadratic fit of the frames ``x [P, n, 22, 3]`` (those emitted now), from the previous
        frames (``stage``: the tail of this smoothing) and the look-ahead frames ``future [P, f, 22, 3]``
        (held back: fitted too, but only provisionally, and not added to the tail). Returns
        ``[P, n + f, 22, 3]``; the first n rows are final."""
        h = int(self.config.smooth_half_window) if half is None else int(half)
        tail = getattr(self, stage)
        tail = tail if tail is not None else x[:, :0]
        future = x[:, :0] if future is None else future
        # h + 1 frames: the fit of the next frames needs h, the refit of the last one (the seam) h + 1
        setattr(self, stage, np.concatenate([tail, x], axis=1)[:, -(h + 1):] if h > 0 else x[:, :0])
        seq = np.concatenate([x, future], axis=1)
        if h <= 0 or not self.config.smooth:
            return seq
        key = (tail.shape[1], seq.shape[1], h)
        if key not in self._wcache:
            self._wcache[key] = quadratic_weights(tail.shape[1], seq.shape[1], h)
        seq = np.concatenate([tail, seq], axis=1)
        y = np.einsum("im,pmjk->pijk", self._wcache[key], seq)
        w = self.noise_weight if self.noise_weight is not None else np.ones(x.shape[0])
        if weight is not None:
            w = np.full(x.shape[0], float(weight))
        y = seq[:, tail.shape[1]:] + w[:, None, None, None] * (y - seq[:, tail.shape[1]:])
        # the seam: the frame emitted last may have been fitted with fewer frames after it than are
        # known now (the end of a generate call, flushed one-sided; or the look-ahead frames of the
        # second smoothing, corrected provisionally) or with another noise weight. Start from what was
        # emitted, and blend the difference out.
        last = getattr(self, stage + "_emitted")
        k = int(self.config.seam_blend_frames)
        if last is not None and k > 0 and tail.shape[1] >= 1:
            key2 = ("last", tail.shape[1], seq.shape[1], h)
            if key2 not in self._wcache:
                self._wcache[key2] = quadratic_weights(tail.shape[1] - 1, seq.shape[1] - tail.shape[1] + 1, h)[0]
            refit = np.einsum("m,pmjk->pjk", self._wcache[key2], seq)
            refit = tail[:, -1] + w[:, None, None] * (refit - tail[:, -1])
            err = last - refit
            i = np.arange(1, y.shape[1] + 1, dtype=np.float64)
            fade = (1.0 - _smoothstep(i / k))[None, :, None, None]
            y = y + fade * err[:, None]
        if x.shape[1]:
            setattr(self, stage + "_emitted", y[:, x.shape[1] - 1].copy())
        return y

    def _measure_noise(self, x):
        """How much of each person's motion is noise: per block, the median size of the third
        difference minus that of the second (mm per frame): smooth motion, fast or slow, has third
        differences no larger than its second ones, white noise has ~1.8 times larger ones. The mean
        over the last ``noise_blocks`` blocks sets the smoothing weight (0 below ``noise_low``, 1 above
        ``noise_high``), which changes by at most a third per block."""
        cfg = self.config
        # the raw frames just before this block (those already cleaned, then those held back)
        before = [t for t in (self.raw_tail, self.held) if t is not None]
        before = np.concatenate(before, axis=1) if before else x[:, :0]
        h = int(cfg.smooth_half_window)
        seq = np.concatenate([before[:, before.shape[1] - min(h, before.shape[1]):], x], axis=1)
        P = x.shape[0]
        if seq.shape[1] >= 4:
            d3 = np.median(np.linalg.norm(np.diff(seq, 3, axis=1), axis=-1).reshape(P, -1), axis=1)
            d2 = np.median(np.linalg.norm(np.diff(seq, 2, axis=1), axis=-1).reshape(P, -1), axis=1)
            est = (d3 - d2) * 1000.0
            hist = est[:, None] if self.noise_hist is None else np.concatenate([self.noise_hist, est[:, None]], 1)
            self.noise_hist = hist[:, -int(cfg.noise_blocks):]
        if self.noise_hist is None:
            return
        if not cfg.adaptive_smoothing:
            self.noise_weight = np.ones(P)
            return
        target = _smoothstep((self.noise_hist.mean(1) - cfg.noise_low) / (cfg.noise_high - cfg.noise_low))
        if self.noise_weight is None:
            self.noise_weight = target
        else:
            self.noise_weight = self.noise_weight + np.clip(target - self.noise_weight, -1 / 3, 1 / 3)

    def _measure_skeleton(self, x):
        P = x.shape[0]
        par = list(PARENTS[1:])
        if self.lengths is None:
            self.lengths = np.median(np.linalg.norm(x[:, :, 1:] - x[:, :, par], axis=-1), axis=1)
        if self.lengths.shape != (P, NUM_JOINTS - 1):
            raise ValueError(f"bone_lengths: expected [{P}, {NUM_JOINTS - 1}], got {self.lengths.shape}")
        self.rest = {}
        for m, kids in _MULTI.items():
            obs = x[:, :, list(kids)] - x[:, :, m:m + 1]                       # [P, n, K, 3]
            R = kabsch(obs[:, :1], obs)                                        # frame 0 -> frame t
            rest = np.einsum("ptji,ptkj->ptki", R, obs).mean(axis=1)            # back into frame 0
            # the rigid body keeps its children at the measured bone lengths
            rest = _unit(rest)[0] * self.lengths[:, [k - 1 for k in kids], None]
            self.rest[m] = rest

    def _rigid(self, x):
        out = np.empty_like(x)
        out[:, :, 0] = x[:, :, 0]
        for k in range(1, NUM_JOINTS):
            p = PARENTS[k]
            if p in _MULTI:
                kids = _MULTI[p]
                if k == kids[0]:
                    rest = self.rest[p]
                    R = kabsch(rest[:, None], x[:, :, list(kids)] - out[:, :, p:p + 1])
                    out[:, :, list(kids)] = out[:, :, p:p + 1] + np.einsum("ptij,pkj->ptki", R, rest)
                continue
            d = _unit(x[:, :, k] - out[:, :, p])[0]
            out[:, :, k] = out[:, :, p] + self.lengths[:, None, k - 1, None] * d
        return out

    def _floor(self, x, ref=None):
        """Raise the whole body where a joint is below the floor. With ``ref`` (the motion before the
        rigid fit), also move it down where the fixed skeleton left it higher above the floor than the
        motion was (shorter legs than the motion had there): the lowest joint stays at the motion's
        height, but never below the floor."""
        low = x[..., 1].min(axis=-1)                                            # [P, n]
        if ref is None:
            lift = np.maximum(self.floor - low, 0.0)
        else:
            lift = np.maximum(ref[..., 1].min(axis=-1), self.floor) - low
        x = x.copy()
        x[..., 1] += lift[..., None]
        return x

    def _free(self, P):
        return [p for p in range(P) if p not in self.fixed]

    def _separate(self, x):
        """Move the roots apart (on the ground), then keep the hand contacts.

        The push distance s(t) along the horizontal direction u(t) (person 2 -> person 1; it turns
        slowly while the pelvises are close, quickly once they are apart) is what keeps the pelvises
        ``min_pelvis_gap`` apart, the body capsules (all but the arms) from overlapping by more than
        ``overlap_tolerance`` and the non-arm joints 0.10 m from the other's torso joints, plus a
        margin; it may grow at ``separation_attack`` and relax at ``separation_release`` (m/s). A
        second pass adds whatever overlap is left after the first push."""
        cfg = self.config
        n = x.shape[1]
        free = self._free(2)
        if not free:
            return x
        d = x[0, :, 0] - x[1, :, 0]
        d[:, 1] = 0.0
        gap = np.linalg.norm(d, axis=-1)
        if self.sep is None:
            first = np.flatnonzero(gap > 0.05)
            self.sep_dir = d[first[0]] / gap[first[0]] if len(first) else np.array([1.0, 0.0, 0.0])
        share = np.array((0.5, 0.5) if len(free) == 2 else ((1.0, 0.0) if free == [0] else (0.0, 1.0)))
        sign = np.array([1.0, -1.0])[:, None, None]
        u = np.empty((n, 3))
        u_prev = self.sep_dir
        for t in range(n):
            if gap[t] > 0.05:
                cand = d[t] / gap[t]
                # the direction follows the pair (quickly once they are clearly apart: dancers turn
                # about each other), but never flips through a near-zero gap
                clear = float(np.clip((gap[t] - 0.05) / 0.25, 0.0, 1.0))
                if np.dot(cand, u_prev) < 0 and clear >= 1.0:
                    u_prev = cand
                else:
                    rate = self.config.separation_turn + self.config.separation_turn_apart * clear
                    if np.dot(cand, u_prev) < 0:
                        rate /= 5
                    u_prev = _unit(u_prev + (cand - u_prev) * rate)[0]
            u[t] = u_prev
        du = np.sum(d * u, -1)
        G = cfg.min_pelvis_gap
        need = np.maximum(0.0, -du + np.sqrt(np.maximum(du * du - gap ** 2 + G * G, 0.0)))   # |d + s u| = G
        need = np.maximum(need, self._overlap(x))
        s1 = self._rate_limit(need)
        pushed = x + (sign * share[:, None, None] * s1[None, :, None] * u[None])[:, :, None, :]
        rest = self._overlap(pushed)
        s = self._rate_limit(np.where(rest > 0, s1 + rest, need), commit=True)
        self.sep_dir = u[-1]
        offs = sign * share[:, None, None] * s[None, :, None] * u[None]                # [2, n, 3]
        if not np.any(offs):
            return self._arms_out(self._hands_out(x, x, offs))
        return self._arms_out(self._hands_out(x, x + offs[:, :, None, :], offs))

    def _arms_out(self, x):
        """No elbow or wrist within 0.10 m of the other's torso joints. The push apart leaves the arms
        free (they reach, touch and hold), and a kept contact fades out before it gets that close; an
        arm the motion itself puts into the other's body is moved out here, frame by frame: the elbow
        and then the wrist go radially out of the nearest torso joint to ``_HAND_MARGIN`` past 0.10 m,
        the wrist by two-bone arm IK (the bone lengths stay), the elbow by turning the upper arm (the
        forearm follows). The second smoothing then smooths the correction like any other."""
        free = self._free(2)
        torso = list(TORSO_JOINTS)
        reach = TORSO_NEAR_M + _HAND_MARGIN
        out = None
        n = x.shape[1]
        rows = np.arange(n)
        for p in free:
            q = 1 - p
            for sh, el, wr in _ARMS:
                for j in (el, wr, el, wr):      # twice: out of one torso joint may be near the next
                    src = x if out is None else out
                    T = src[q][:, torso]                                          # [n, 5, 3]
                    pos = src[p, :, j]
                    d = pos[:, None] - T
                    dist = np.linalg.norm(d, axis=-1)
                    k = dist.argmin(-1)
                    dk = dist[rows, k]
                    inside = dk < reach
                    if not inside.any():
                        continue
                    # away from the torso joint; a joint right on it goes out along the line between
                    # the two pelvises
                    away = src[p, :, 0] - src[q, :, 0]
                    away[:, 1] = 0.0
                    dirv = np.where((dk > 1e-6)[:, None], d[rows, k] / np.maximum(dk, 1e-9)[:, None],
                                    _unit(away)[0])
                    tgt = np.where(inside[:, None], T[rows, k] + dirv * reach, pos)
                    if out is None:
                        out = x.copy()
                    L1, L2 = self.lengths[p, el - 1], self.lengths[p, wr - 1]
                    if j == wr:
                        e, w = two_bone_ik(out[p, :, sh], out[p, :, el], tgt, L1, L2)
                        out[p, inside, el], out[p, inside, wr] = e[inside], w[inside]
                    else:
                        e = out[p, :, sh] + L1 * _unit(tgt - out[p, :, sh])[0]
                        fore = out[p, :, wr] - out[p, :, el]
                        out[p, inside, el] = e[inside]
                        out[p, inside, wr] = e[inside] + fore[inside]
        return x if out is None else out

    def _overlap(self, x):
        """Per frame, how far the bodies are inside each other (m, >= 0): the deepest overlap of the
        pushed capsules, and how much closer than ``TORSO_NEAR_M`` a joint comes to the other's torso
        joints."""
        tol = self.config.overlap_tolerance
        depth, _, _ = capsule_overlaps(x[0], x[1], _PUSH_CAPSULES, _PUSH_CAPSULES)
        deep = depth.reshape(x.shape[1], -1).max(-1) - tol
        torso = list(TORSO_JOINTS)
        for p in (0, 1):
            d = np.linalg.norm(x[p][:, _BODY_JOINTS, None, :] - x[1 - p][:, None, torso, :], axis=-1)
            deep = np.maximum(deep, TORSO_NEAR_M - d.reshape(x.shape[1], -1).min(-1))
        return np.maximum(deep, 0.0)

    def _rate_limit(self, need, commit: bool = False):
        cfg = self.config
        release = cfg.separation_release / self.fps
        attack = cfg.separation_attack / self.fps
        # the first frame of a take starts where it must
        s_prev = float(self.sep[0]) if self.sep is not None else float(need[0] + cfg.separation_margin
                                                                         if need[0] > 0 else 0.0)
        out = np.empty(len(need))
        for t, v in enumerate(need):
            target = v + cfg.separation_margin if v > 0 else 0.0
            s_prev = s_prev + float(np.clip(target - s_prev, -release, attack))
            out[t] = s_prev
        if commit:
            self.sep = np.array([s_prev])
        return out

    def _hands_out(self, before, after, offs):
        """Keep the hand contacts the motion had before the push (two-bone arm IK).

        A wrist within ``hand_contact`` of the other's hand stays with it (both move by the mean
        push); a wrist near the surface of the other's body moves with that body. A contact fades out
        where keeping it would over-stretch the arm (past 90 % of its length) or bring the wrist within
        0.10 m of the other's torso joints, and its weight changes by at most 1/``lock_blend_frames``
        per frame, so a contact blends in and out."""
        cfg = self.config
        n = after.shape[1]
        out = after.copy()
        free = self._free(2)
        first = self.hand_w is None
        if first:
            self.hand_w = np.zeros((2, 2))
        step = 1.0 / max(int(cfg.lock_blend_frames), 1)
        torso = list(TORSO_JOINTS)
        for p in free:
            q = 1 - p
            for side, (sh, el, wr) in enumerate(_ARMS):
                w0 = before[p, :, wr]
                # hand-hand: the hand stays with the other person's hand
                dh = np.linalg.norm(before[q, :, [20, 21]] - w0[None], axis=-1).min(0)
                wh = 1.0 - _smoothstep((dh - cfg.hand_contact) / cfg.hand_contact)
                mean_off = (offs[p] + offs[q]) / 2.0 if q in free else offs[q]
                # hand-body: a hand on the other's surface moves with that body (deep inside is a
                # penetration, not a contact)
                db = _surface_distance(w0, before[q], _BODY_NO_HANDS).min(-1)
                wb = (1.0 - _smoothstep((db - cfg.hand_contact) / cfg.hand_contact)) \
                    * _smoothstep((db + cfg.hand_contact) / cfg.hand_contact) * (1.0 - wh)
                wsum = wh + wb
                tgt = w0 + (wh[:, None] * mean_off + wb[:, None] * offs[q]) / np.maximum(wsum, 1e-9)[:, None]
                L1, L2 = self.lengths[p, el - 1], self.lengths[p, wr - 1]
                arm = np.linalg.norm(tgt - out[p, :, sh], axis=-1) / (L1 + L2)
                near = np.linalg.norm(tgt[:, None] - out[q][:, torso], axis=-1).min(-1)
                w = np.minimum(wsum, 1.0) * (1.0 - _smoothstep((arm - 0.9) / 0.1)) \
                    * _smoothstep((near - TORSO_NEAR_M) / 0.05)
                prev = float(w[0]) if first else self.hand_w[p, side]     # a take starts where it is
                for t in range(n):
                    prev = float(np.clip(w[t], prev - step, prev + step))
                    w[t] = prev
                self.hand_w[p, side] = prev
                if not np.any(w > 0):
                    continue
                target = out[p, :, wr] + w[:, None] * (tgt - out[p, :, wr])
                out[p, :, el], out[p, :, wr] = two_bone_ik(out[p, :, sh], out[p, :, el], target, L1, L2)
        return out

    def _feet(self, x, contacts, detect=None):
        """Plant feet: contact detection, locks with blending, two-bone leg IK, feet above the floor."""
        cfg = self.config
        P, n = x.shape[:2]
        feet_idx = np.array([[7, 10], [8, 11]])
        body_feet = x[:, :, feet_idx]                                             # [P, n, 2, 2, 3]
        # contacts are detected on the motion before the separation push (a pushed body's planted
        # foot stays planted)
        det = (x if detect is None else detect)[:, :, feet_idx]
        prev = self.prev_body[:, feet_idx] if self.prev_body is not None else det[:, 0]
        seq = np.concatenate([prev[:, None], det], axis=1)
        vel = np.linalg.norm((seq[:, 1:] - seq[:, :-1])[..., [0, 2]], axis=-1) * self.fps   # [P, n, 2, 2]
        h = body_feet[..., 1] - self.floor
        lim_h = np.array(cfg.contact_heights)                                     # ankle, toe
        low = h < lim_h
        stay_low = h < lim_h + cfg.contact_hysteresis
        slow = vel < cfg.contact_speed
        if contacts is not None:
            c = np.asarray(contacts, dtype=np.float64).reshape(P, n, 2, 2) > 0.5
            slow = slow | (c & (vel < cfg.model_contact_speed))
        enter = low & slow
        if self.lock_on is None:
            self.lock_on = np.zeros((P, 2, 2), dtype=bool)
            self.lock_pos = np.zeros((P, 2, 2, 3))
            self.off = np.zeros((P, 2, 2, 3))
            self.blend_from = np.zeros((P, 2, 2, 3))
            self.blend_i = np.full((P, 2, 2), 10 ** 6, dtype=np.int64)
            self.prev_tgt = body_feet[:, 0].copy()
        nb = max(int(cfg.lock_blend_frames), 1)
        fixed = np.array([p in self.fixed for p in range(P)])
        out = x.copy()
        L = self.lengths
        flat = np.array([1.0, 0.0, 1.0])
        ank_t = np.empty((P, n, 2, 3))
        toe_t = np.empty((P, n, 2, 3))
        for t in range(n):
            cur = body_feet[:, t]                                                 # [P, 2, 2, 3]
            # a lock holds while the joint stays low; it lets go when the leg would over-stretch or
            # the motion has moved too far away from it
            hip = x[:, t, [1, 2]]                                                 # [P, 2, 3]
            reach = (L[:, [3, 4]] + L[:, [6, 7]]) * cfg.release_stretch         # [P, 2]
            d_lock = np.linalg.norm(self.lock_pos[:, :, 0] - hip, axis=-1)
            too_far = (d_lock > reach) & (d_lock > np.linalg.norm(cur[:, :, 0] - hip, axis=-1) + 0.02)
            drift = np.linalg.norm((self.lock_pos - cur) * flat, axis=-1)
            hold = stay_low[:, t] & ~too_far[..., None] & (drift < cfg.max_lock_drift) & (vel[:, t] < cfg.release_speed)
            on = np.where(self.lock_on, hold, enter[:, t]) & ~fixed[:, None, None]
            start = on & ~self.lock_on
            applied = cur + self.off
            self.lock_pos = np.where(start[..., None], applied, self.lock_pos)
            # a planted joint may creep after the motion at up to creep_speed: slow real drift (a
            # rolling foot, a squat's ankle) is kept, a fast slide is cut down to that speed
            gap_h = (cur - self.lock_pos) * flat
            g = np.linalg.norm(gap_h, axis=-1, keepdims=True)
            creep = cfg.creep_speed / self.fps
            self.lock_pos = np.where((on & ~start)[..., None],
                                     self.lock_pos + gap_h * np.minimum(1.0, creep / np.maximum(g, 1e-12)),
                                     self.lock_pos)
            switched = on != self.lock_on
            self.blend_from = np.where(switched[..., None], self.off, self.blend_from)
            # a lock takes hold at once (it starts where the foot is); a release blends out
            self.blend_i = np.where(start, 10 ** 6, np.where(switched, 0, np.minimum(self.blend_i + 1, 10 ** 6)))
            self.lock_on = on
            desired = np.where(on[..., None], (self.lock_pos - cur) * flat, 0.0)   # on the ground only
            w = _smoothstep((self.blend_i + 1) / nb)[..., None]
            self.off = self.blend_from + (desired - self.blend_from) * w
            tgt = cur + self.off                                                  # [P, 2, 2, 3]
            # clearance: a foot joint that moves fast is swinging, not planted; it clears the floor
            # (rises smoothly to the contact height) instead of sliding along it
            if cfg.swing_clearance:
                v_out = np.linalg.norm((tgt - self.prev_tgt) * flat, axis=-1) * self.fps
                self.prev_tgt = tgt.copy()
                wc = _smoothstep((v_out - cfg.swing_speed) / cfg.swing_speed)
                tgt[..., 1] = np.maximum(tgt[..., 1], self.floor + wc * (lim_h + cfg.swing_margin))
            # the foot is one rigid bone: pivot on the planted joint
            ank, toe = tgt[:, :, 0], tgt[:, :, 1]
            lf = L[:, [9, 10]][..., None]                                         # ankle -> toe lengths
            toe_locked = on[:, :, 1] & ~on[:, :, 0]
            ank_from_toe = toe - lf * _unit(toe - ank)[0]
            toe_from_ank = ank + lf * _unit(toe - ank)[0]
            ank = np.where(toe_locked[..., None], ank_from_toe, ank)
            toe = np.where(toe_locked[..., None], toe, toe_from_ank)
            # at or above the floor
            lift = np.maximum(self.floor - np.minimum(ank[..., 1], toe[..., 1]), 0.0)[..., None]
            ank = ank + lift * np.array([0.0, 1.0, 0.0])
            toe = toe + lift * np.array([0.0, 1.0, 0.0])
            ank_t[:, t], toe_t[:, t] = ank, toe
        # two-bone leg IK for every frame and both legs at once
        for side, (hp, kn, an, to) in enumerate(_LEGS):
            mid, end = two_bone_ik(x[:, :, hp], x[:, :, kn], ank_t[:, :, side], L[:, kn - 1, None],
                                   L[:, an - 1, None])
            keep = fixed[:, None, None]
            out[:, :, kn] = np.where(keep, x[:, :, kn], mid)
            out[:, :, an] = np.where(keep, x[:, :, an], end)
            out[:, :, to] = np.where(keep, x[:, :, to], end + (toe_t[:, :, side] - ank_t[:, :, side]))
        self.prev_body = (x if detect is None else detect)[:, -1].copy()
        return out

    # -- public ---------------------------------------------------------------------------------
    def push(self, joints, contacts=None) -> np.ndarray:
        """Take the next block: ``joints [P, n, 22, 3]`` (P = 1 or 2, metres, y-up, at ``fps``),
        ``contacts`` optional ``[P, n, 4]`` model foot contacts (order 7, 10, 8, 11). Returns the frames
        cleaned now (float64): those held back from the previous block, then this block's but its last
        ``lookahead_frames``, which wait for the next block (or ``flush``). People in ``fixed`` come
        back unchanged."""
        t0 = time.perf_counter()
        raw = np.asarray(joints, dtype=np.float64)
        if raw.ndim != 4 or raw.shape[0] not in (1, 2) or raw.shape[2:] != (NUM_JOINTS, 3):
            raise ValueError(f"joints: expected [P, n, 22, 3] with P = 1 or 2, got {raw.shape}")
        if not np.isfinite(raw).all():
            raise ValueError("joints: contain NaN or infinite values")
        if contacts is not None and np.shape(contacts) != raw.shape[:2] + (4,):
            raise ValueError(f"contacts: expected {raw.shape[:2] + (4,)}, got {np.shape(contacts)}")
        people = self.prev_out if self.prev_out is not None else self.held
        if people is not None and people.shape[0] != raw.shape[0]:
            raise ValueError(f"joints: {raw.shape[0]} people, but this pass started with {people.shape[0]}")
        if raw.shape[1] == 0:
            return raw.copy()
        if self.config.smooth:
            self._measure_noise(raw)
        held = self.held if self.held is not None else raw[:, :0]
        seq = np.concatenate([held, raw], axis=1)
        cont = None
        if contacts is not None or self.held_contacts is not None:
            hc = self.held_contacts if self.held_contacts is not None else np.zeros(held.shape[:2] + (4,))
            c = np.zeros(raw.shape[:2] + (4,)) if contacts is None else np.asarray(contacts, dtype=np.float64)
            cont = np.concatenate([hc, c], axis=1)
        n = max(seq.shape[1] - max(int(self.config.lookahead_frames), 0), 0)
        self.held = seq[:, n:]
        self.held_contacts = None if cont is None else cont[:, n:]
        out = self._clean(seq[:, :n], None if cont is None else cont[:, :n], self.held, self.held_contacts)
        self.seconds += time.perf_counter() - t0
        return out

    def flush(self) -> np.ndarray:
        """Clean the frames held back (their fit sees no frames after them: the end of a take or of a
        generate call) and return them, ``[P, k, 22, 3]`` (k <= ``lookahead_frames``; ``[0, 0, 22, 3]``
        before anything was pushed). Afterwards nothing is held; a later ``push`` continues the take."""
        if self.held is None:
            return np.zeros((0 if self.prev_out is None else self.prev_out.shape[0], 0, NUM_JOINTS, 3))
        t0 = time.perf_counter()
        held, cont = self.held, self.held_contacts
        self.held, self.held_contacts = None, None
        out = self._clean(held, cont)
        self.seconds += time.perf_counter() - t0
        return out

    @property
    def held_frames(self) -> int:
        """How many frames were pushed but not yet returned."""
        return 0 if self.held is None else int(self.held.shape[1])

    def _corrections(self, x, contacts):
        """Rigid fit, floor, separation and feet of the first-smoothed frames ``x``; returns the
        result and the result before the feet."""
        cfg = self.config
        if cfg.rigid:
            smoothed, x = x, self._rigid(x)
        else:
            smoothed = None
        if cfg.floor:
            x = self._floor(x, smoothed)
        before_push = x
        if cfg.separate and x.shape[0] == 2:
            x = self._separate(x)
        body = x
        if cfg.feet:
            x = self._feet(x, contacts, before_push)
        return x, body

    def _clean(self, raw, contacts, future=None, future_contacts=None):
        """Clean the frames ``raw [P, n, 22, 3]`` for good, looking ahead at ``future`` (the frames held
        back): both smoothings fit the frames near the end of ``raw`` with the frames after them. The
        second smoothing needs those frames corrected: they go through the corrections provisionally,
        and the state is put back afterwards (they are cleaned for good with the next block)."""
        cfg = self.config
        n = raw.shape[1]
        if n == 0:
            return raw.copy()
        future = raw[:, :0] if future is None else future
        x_all = self._smooth(raw, future=future)
        if self.rest is None:
            self._measure_skeleton(x_all)
        smoothed = x_all[:, :n]
        x, body = self._corrections(smoothed, contacts)
        if cfg.smooth:
            # the corrections are smooth but not noise-free (a foot lock, the push apart and the rigid
            # fit all follow the noisy motion). The second smoothing takes that out: the corrections
            # are smoothed fully (the body's over correction_half_window frames, the feet's over
            # smooth_half_window, so a planted foot stays planted), the motion once more as strongly as
            # it is noisy; then the rigid skeleton again (limb lengths stay exact) and the floor.
            s1a = body_a = x_a = None
            if future.shape[1] and int(cfg.smooth_half_window) > 0:
                saved = {k: copy.deepcopy(getattr(self, k)) for k in _SPECULATIVE}
                s1a = x_all[:, n:]
                x_a, body_a = self._corrections(s1a, future_contacts)
                for k, v in saved.items():
                    setattr(self, k, v)
            y = self._smooth(smoothed, "out_tail", future=s1a)
            y = y + self._smooth(body - smoothed, "corr_tail", None if s1a is None else body_a - s1a, weight=1.0,
                                 half=cfg.correction_half_window)
            y = y + self._smooth(x - body, "feet_tail", None if s1a is None else x_a - body_a, weight=1.0)
            x = y[:, :n]
            if cfg.rigid:
                x = self._rigid(x)
            if cfg.floor:
                x = self._floor(x)
            if cfg.separate and x.shape[0] == 2:
                x = self._arms_out(x)     # what the smoothing let back in (a few frames at most)
        for p in self.fixed:
            if p < x.shape[0]:
                x[p] = raw[p]
        self.prev_out = x[:, -1].copy()
        self.frames += n
        return x

    @property
    def ms_per_frame(self) -> float:
        """Mean wall time of the pass per frame (both people), milliseconds."""
        return 1000.0 * self.seconds / self.frames if self.frames else float("nan")


def soft_lowest_weights(heights, tau: float) -> np.ndarray:
    """Weights over the last axis of ``heights`` (e.g. ``[..., 4]`` foot joints) that pick the lowest
    softly: ``exp(-(h - min h) / tau)``, normalised to sum 1. The planted foot of the retarget's root
    offsets and of `eval physics`' step share."""
    h = np.asarray(heights)
    w = np.exp(-(h - h.min(-1, keepdims=True)) / tau)
    return w / w.sum(-1, keepdims=True)


def planted_root_offsets(heights, errors, up, tau: float, leak: float, state=None):
    """Root offsets that keep a retargeted character's feet where the source's are (the Blender
    retarget's ground contact and foot lock; one implementation, here).

    ``heights [n, 4]``: the source's foot-joint heights above the floor; ``errors [n, 4, 3]``: source
    foot joint minus the character's (world units); ``up [3]``: the unit up vector; ``tau``: the
    soft-minimum temperature (same units as ``heights``); ``leak``: the share per frame by which the
    horizontal offset is pulled back to the weighted error; ``state``: ``None`` or the ``(offset,
    previous horizontal errors)`` returned by the previous call.

    Each foot joint is weighted by how low the source's is (a soft minimum of the heights). Vertical:
    the weighted height error, so the lowest foot lands on the source's height. Horizontal: the
    weighted *change* of the errors is accumulated from frame to frame, so the low (planted) foot keeps
    exactly the source's velocity and nothing jumps when the weight passes from one foot to the other;
    the leak keeps the root from drifting. Returns ``(vertical [n, 3], horizontal [n, 3], state)``."""
    heights = np.asarray(heights, dtype=np.float64)
    e = np.asarray(errors, dtype=np.float64)
    up = np.asarray(up, dtype=np.float64)
    w = soft_lowest_weights(heights, tau)
    err = np.sum(w[..., None] * e, 1)                                          # [n, 3]
    vert = (err @ up)[:, None] * up
    e_h = e - (e @ up)[..., None] * up
    absolute = err - vert
    horiz = np.empty_like(absolute)
    c, e_prev = (absolute[0], e_h[0]) if state is None else state
    for t in range(e_h.shape[0]):
        c = c + np.sum(w[t][:, None] * (e_h[t] - e_prev), 0)
        c = c + leak * (absolute[t] - c)
        horiz[t] = c
        e_prev = e_h[t]
    return vert, horiz, (c, e_prev)


def cleanup_motion(joints, contacts=None, config: CleanupConfig | None = None, *, fixed=(),
                   floor: float = 0.0, bone_lengths=None, block: int = BLOCK_FRAMES, fps: float = FPS,
                   return_pass: bool = False):
    """Clean a whole take block by block, then flush (exactly what streaming gives): ``joints
    [2, T, 22, 3]`` or ``[T, 22, 3]``; returns the same shape (float64), and with ``return_pass`` also
    the ``Cleanup`` (its state, nothing held, and timing). See ``Cleanup`` for the arguments."""
    j = np.asarray(joints, dtype=np.float64)
    single = j.ndim == 3
    if single:
        j = j[None]
        contacts = None if contacts is None else np.asarray(contacts)[None]
    cu = Cleanup(config, fixed=fixed, floor=floor, bone_lengths=bone_lengths, fps=fps)
    out = [cu.push(j[:, s:s + block], None if contacts is None else contacts[:, s:s + block])
           for s in range(0, j.shape[1], block)]
    out.append(cu.flush())
    res = np.concatenate(out, axis=1) if out else j.copy()
    res = res[0] if single else res
    return (res, cu) if return_pass else res


__all__ = ["Cleanup", "cleanup_motion", "planted_root_offsets", "soft_lowest_weights", "two_bone_ik", "kabsch", "quadratic_weights", "BLOCK_FRAMES"]
