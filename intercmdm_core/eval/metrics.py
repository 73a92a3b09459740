"""Evaluation metrics: text-to-motion (InterGen / InterMask protocol) and long horizon (paper Table 3).

Pure numpy math, no model loading (embeddings come from `evaluator.py`). Arrays may be numpy arrays or
torch tensors; results are Python floats (or numpy arrays for R-precision).

Text-to-motion metrics, on evaluator embeddings (`[N, D]`, row i of the text and motion arrays is a
matched pair):

- `fid`: Frechet distance between Gaussian fits of two embedding sets,
  `||mu1 - mu2||^2 + tr(S1 + S2 - 2 (S1 S2)^{1/2})` with the unbiased covariance (`np.cov`).
- `r_precision` / `matching_metrics`: R-precision top-1/2/3 and MM Dist in batches of `batch_size`.
- `mm_dist`: mean Euclidean distance between matched text and motion embeddings.
- `diversity`: mean distance of `times` (300) random pairs of motion embeddings.
- `multimodality`: per text, mean distance of `times` (10) random pairs of its generations.

Scale conventions of the published InterHuman numbers (InterGen `utils/metrics.py`, InterMask
`eval.py`): the embeddings are multiplied by `emb_scale = 6` before FID, Diversity and (InterMask)
MultiModality, and Diversity / MultiModality distances are divided by `divide_by = 2`; R-precision and
MM Dist use the raw embeddings. The functions here default to no scaling (scale 1, divide_by 1);
`t2m_metrics` applies `INTERHUMAN_EMB_SCALE` and `INTERHUMAN_DIVIDE_BY` by default so that its
numbers are comparable with the papers'.

Long-horizon metrics, on joint positions `[2, T, 22, 3]` (metres, y-up, 30 fps) with segment
boundaries in frames (see `pos_disc`, `bnb_ratio`, `skating`, `long_horizon_metrics`).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

FPS = 30
INTERHUMAN_EMB_SCALE = 6.0     # InterGen / InterMask: embeddings x6 before FID, Diversity, MModality
INTERHUMAN_DIVIDE_BY = 2.0     # ... and Diversity / MModality distances / 2
FOOT_JOINTS = (7, 8, 10, 11)   # left_ankle, right_ankle, left_foot (toe), right_foot (toe)
CONTACT_HEIGHT = {7: 0.12, 8: 0.12, 10: 0.05, 11: 0.05}   # metres above the floor (SPEC section 2)
CONTACT_SQ_DISP = 0.001        # squared frame-to-frame displacement threshold, m^2 (SPEC section 2)


def _np(x, name: str, ndim: int | None = None) -> np.ndarray:
    try:
        import torch
        if isinstance(x, torch.Tensor):
            x = x.detach().cpu().double().numpy()
    except ImportError:  # pragma: no cover
        pass
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a numeric array, got {type(x).__name__}") from exc
    if ndim is not None and a.ndim != ndim:
        raise ValueError(f"{name}: expected {ndim} dimensions, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: contains NaN or inf")
    return a


def _pos_int(v, name: str, minimum: int = 1) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {v!r}")
    return int(v)


# ================================================================================================
# Text-to-motion metrics
# ================================================================================================
def euclidean_distance_matrix(a, b) -> np.ndarray:
    """Pairwise Euclidean distances. a: `[N1, D]`, b: `[N2, D]` -> `[N1, N2]`, `d[i, j] = |a_i - b_j|`.

    Computed from the differences directly (exact) for moderate sizes, else with the expansion
    `|a|^2 + |b|^2 - 2 a.b` that InterGen uses."""
    a = _np(a, "a", 2)
    b = _np(b, "b", 2)
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"a and b: embedding widths differ ({a.shape[1]} vs {b.shape[1]})")
    if a.shape[0] * b.shape[0] * a.shape[1] <= 20_000_000:
        return np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
    return np.sqrt(np.maximum(d2, 0.0))


def activation_statistics(emb, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Mean `[D]` and unbiased covariance `[D, D]` of `scale * emb` (`emb`: `[N, D]`, N >= 2)."""
    e = _np(emb, "emb", 2) * float(scale)
    if e.shape[0] < 2:
        raise ValueError(f"emb: need at least 2 embeddings for a covariance, got {e.shape[0]}")
    return e.mean(0), np.cov(e, rowvar=False).reshape(e.shape[1], e.shape[1])


def _psd_sqrt(s: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh((s + s.T) / 2.0)
    return (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T


def frechet_distance(mu1, sigma1, mu2, sigma2) -> float:
    """Frechet distance between N(mu1, sigma1) and N(mu2, sigma2).

    `d = ||mu1 - mu2||^2 + tr(sigma1) + tr(sigma2) - 2 tr((sigma1 sigma2)^{1/2})`.
    The trace term is computed without scipy: `tr((S1 S2)^{1/2}) = sum_i sqrt(l_i)` where `l_i` are
    the eigenvalues of the symmetric PSD matrix `S1^{1/2} S2 S1^{1/2}` (similar to `S1 S2`), with
    `S1^{1/2}` from an eigen-decomposition; tiny negative eigenvalues from round-off are clipped to 0.
    All in float64. mu: `[D]`, sigma: `[D, D]` (symmetric positive semi-definite).
    """
    mu1 = np.atleast_1d(_np(mu1, "mu1"))
    mu2 = np.atleast_1d(_np(mu2, "mu2"))
    s1 = np.atleast_2d(_np(sigma1, "sigma1"))
    s2 = np.atleast_2d(_np(sigma2, "sigma2"))
    d = mu1.shape[0]
    if mu1.ndim != 1 or mu2.shape != mu1.shape:
        raise ValueError(f"mu1 and mu2: expected equal [D] vectors, got {mu1.shape} and {mu2.shape}")
    if s1.shape != (d, d) or s2.shape != (d, d):
        raise ValueError(f"sigma1 and sigma2: expected [{d}, {d}], got {s1.shape} and {s2.shape}")
    r1 = _psd_sqrt(s1)
    m = r1 @ s2 @ r1
    lam = np.linalg.eigvalsh((m + m.T) / 2.0)
    tr_covmean = float(np.sqrt(np.clip(lam, 0.0, None)).sum())
    diff = mu1 - mu2
    return float(diff @ diff + np.trace(s1) + np.trace(s2) - 2.0 * tr_covmean)


def fid(emb_a, emb_b, scale: float = 1.0) -> float:
    """FID between two embedding sets `[Na, D]`, `[Nb, D]` (Gaussian fits of `scale * emb`)."""
    mu1, s1 = activation_statistics(emb_a, scale)
    mu2, s2 = activation_statistics(emb_b, scale)
    if mu1.shape != mu2.shape:
        raise ValueError(f"emb_a and emb_b: embedding widths differ ({mu1.shape[0]} vs {mu2.shape[0]})")
    return frechet_distance(mu1, s1, mu2, s2)


def _matched(text_emb, motion_emb) -> tuple[np.ndarray, np.ndarray]:
    t = _np(text_emb, "text_emb", 2)
    m = _np(motion_emb, "motion_emb", 2)
    if t.shape != m.shape:
        raise ValueError(f"text_emb and motion_emb: shapes differ ({t.shape} vs {m.shape}); row i of "
                         "both must be a matched pair")
    return t, m


def matching_metrics(text_emb, motion_emb, batch_size: int = 32, top_k: int = 3,
                     query: str = "text", seed: int | None = None) -> dict:
    """R-precision top-1..top_k and MM Dist, InterGen protocol.

    The N matched pairs are cut, in order (or after a permutation drawn from `seed`), into
    `N // batch_size` full batches; an incomplete last batch is dropped, as InterGen's loaders do
    (`drop_last=True`). Within a batch, the Euclidean distance matrix `d[i, j] = |text_i - motion_j|`
    is computed. With `query="text"` (InterGen's and InterMask's code, `np.argsort(dist_mat, axis=1)`)
    each text ranks the batch's motions; with `query="motion"` each motion ranks the batch's texts
    (its own text against the `batch_size - 1` others, the wording of the papers). Pair i counts as
    top-k correct when its partner is among the k nearest (ties broken by a stable sort, lower
    index first). MM Dist is the mean of `d[i, i]` over the kept pairs.

    Note on the batch size: the default 32 is the HumanML3D-style protocol. The public InterHuman
    scripts rank in larger batches: InterMask's `eval.py` sets `opt.batch_size = 96`, and InterGen's
    `tools/eval.py` sets `batch_size = 96` and builds its loaders with `batch_size * 3`. Pass the
    `batch_size` of the numbers you compare against (R-precision falls as the batch grows).

    Args:
        text_emb, motion_emb: `[N, D]`, row i matched, N >= batch_size.
    Returns:
        `{"r_precision": float64 [top_k] (top-1, top-2, ...), "mm_dist": float, "num_pairs": int}`.
    """
    t, m = _matched(text_emb, motion_emb)
    batch_size = _pos_int(batch_size, "batch_size", 2)
    top_k = _pos_int(top_k, "top_k")
    if top_k > batch_size:
        raise ValueError(f"top_k={top_k} exceeds batch_size={batch_size}")
    if query not in ("text", "motion"):
        raise ValueError(f"query must be 'text' or 'motion', got {query!r}")
    n = t.shape[0]
    if n < batch_size:
        raise ValueError(f"text_emb: {n} pairs is fewer than batch_size={batch_size}")
    if seed is not None:
        perm = np.random.default_rng(seed).permutation(n)
        t, m = t[perm], m[perm]
    nb = n // batch_size
    counts = np.zeros(top_k)
    dist_sum = 0.0
    for b in range(nb):
        sl = slice(b * batch_size, (b + 1) * batch_size)
        d = euclidean_distance_matrix(t[sl], m[sl])
        if query == "motion":
            d = d.T
        dist_sum += float(np.linalg.norm(t[sl] - m[sl], axis=1).sum())
        order = np.argsort(d, axis=1, kind="stable")
        rank = np.argmax(order == np.arange(batch_size)[:, None], axis=1)   # 0 = nearest
        counts += (rank[:, None] < np.arange(1, top_k + 1)[None, :]).sum(0)
    kept = nb * batch_size
    return {"r_precision": counts / kept, "mm_dist": dist_sum / kept, "num_pairs": kept}


def r_precision(text_emb, motion_emb, batch_size: int = 32, top_k: int = 3, query: str = "text",
                seed: int | None = None) -> np.ndarray:
    """R-precision `[top_k]` (top-1, top-2, top-3 by default); see `matching_metrics`."""
    return matching_metrics(text_emb, motion_emb, batch_size, top_k, query, seed)["r_precision"]


def mm_dist(text_emb, motion_emb) -> float:
    """MM Dist over all pairs: mean `|text_i - motion_i|` (`[N, D]` each, row i matched)."""
    t, m = _matched(text_emb, motion_emb)
    return float(np.linalg.norm(t - m, axis=1).mean())


def diversity(motion_emb, times: int = 300, seed: int = 0, scale: float = 1.0,
              divide_by: float = 1.0) -> float:
    """Diversity: mean `|scale*(e_a - e_b)| / divide_by` over `times` random pairs (a, b).

    As in InterGen: the first and the second indices are each `times` draws without replacement from
    the N embeddings (independently, so a pair may rarely be (i, i)), here from
    `np.random.default_rng(seed)`. Needs N > times. motion_emb: `[N, D]`.
    """
    e = _np(motion_emb, "motion_emb", 2)
    times = _pos_int(times, "times")
    n = e.shape[0]
    if n <= times:
        raise ValueError(f"motion_emb: diversity with times={times} needs more than {times} "
                         f"embeddings, got {n}")
    rng = np.random.default_rng(seed)
    first = rng.choice(n, times, replace=False)
    second = rng.choice(n, times, replace=False)
    return float(np.linalg.norm(float(scale) * (e[first] - e[second]) / float(divide_by), axis=1).mean())


def multimodality(mm_emb, times: int = 10, seed: int = 0, scale: float = 1.0,
                  divide_by: float = 1.0) -> float:
    """MultiModality: per text, mean distance of `times` random pairs of its generations.

    mm_emb: `[n_texts, n_gen, D]`, the embeddings of `n_gen` generations for each of `n_texts`
    captions. As in InterGen, one pair of index sets (`times` draws without replacement from
    `range(n_gen)` each, from `np.random.default_rng(seed)`) is used for every text; the result is the
    mean of `|scale*(e[t, a] - e[t, b])| / divide_by` over texts and pairs. Needs n_gen >= times
    (InterGen generates 30 per text for 100 texts and uses times = 10).
    """
    e = _np(mm_emb, "mm_emb", 3)
    times = _pos_int(times, "times")
    if e.shape[1] < times:
        raise ValueError(f"mm_emb: multimodality with times={times} needs at least {times} "
                         f"generations per text, got {e.shape[1]}")
    rng = np.random.default_rng(seed)
    first = rng.choice(e.shape[1], times, replace=False)
    second = rng.choice(e.shape[1], times, replace=False)
    diff = float(scale) * (e[:, first] - e[:, second]) / float(divide_by)
    return float(np.linalg.norm(diff, axis=2).mean())


def t2m_metrics(text_emb, gen_motion_emb, gt_motion_emb, mm_emb=None, *, gt_text_emb=None,
                batch_size: int = 32, diversity_times: int = 300, mm_times: int = 10, seed: int = 0,
                emb_scale: float = INTERHUMAN_EMB_SCALE, divide_by: float = INTERHUMAN_DIVIDE_BY,
                query: str = "text") -> dict:
    """All text-to-motion metrics from evaluator embeddings.

    Args:
        text_emb: `[N, D]` caption embeddings, row i = caption of generated motion i.
        gen_motion_emb: `[N, D]` embeddings of the generated motions.
        gt_motion_emb: `[M, D]` embeddings of the ground-truth test motions (FID reference).
        mm_emb: optional `[n_texts, n_gen, D]` embeddings of repeated generations (MultiModality).
        gt_text_emb: optional `[M, D]` captions of the ground-truth motions: adds the ground-truth
            rows (R-precision, MM Dist, Diversity of real data; no FID, it is 0 by definition)
            under "ground_truth".
        emb_scale, divide_by: InterHuman conventions (see the module docstring); R-precision and
            MM Dist are unscaled.
    Returns:
        `{"generated": {"fid", "r_precision_top1", "r_precision_top2", "r_precision_top3", "mm_dist",
        "diversity", ["multimodality"]}, ["ground_truth": {...}], "settings": {...}}`.
    """
    def rows(t, m, with_fid: bool) -> dict:
        mm = matching_metrics(t, m, batch_size=batch_size, top_k=3, query=query, seed=seed)
        out = {}
        if with_fid:
            out["fid"] = fid(gt_motion_emb, m, scale=emb_scale)
        out.update({f"r_precision_top{k + 1}": float(mm["r_precision"][k]) for k in range(3)})
        out["mm_dist"] = mm["mm_dist"]
        out["diversity"] = diversity(m, diversity_times, seed=seed, scale=emb_scale, divide_by=divide_by)
        return out

    result = {"generated": rows(text_emb, gen_motion_emb, True)}
    if mm_emb is not None:
        result["generated"]["multimodality"] = multimodality(mm_emb, mm_times, seed=seed,
                                                             scale=emb_scale, divide_by=divide_by)
    if gt_text_emb is not None:
        result["ground_truth"] = rows(gt_text_emb, gt_motion_emb, False)
    result["settings"] = {"batch_size": batch_size, "diversity_times": diversity_times,
                          "mm_times": mm_times, "seed": seed, "emb_scale": emb_scale,
                          "divide_by": divide_by, "query": query}
    return result


# ================================================================================================
# Long-horizon metrics (paper Table 3)
# ================================================================================================
def _joints(joints) -> np.ndarray:
    j = _np(joints, "joints")
    if j.ndim == 3:
        j = j[None]
    if j.ndim != 4 or j.shape[2:] != (22, 3):
        raise ValueError(f"joints: expected [2, T, 22, 3] (or [T, 22, 3]), got shape {j.shape}")
    if j.shape[1] < 2:
        raise ValueError(f"joints: need at least 2 frames, got {j.shape[1]}")
    return j


def _boundaries(boundaries, num_frames: int) -> np.ndarray:
    """Internal segment boundaries (first frames of segments 2..S) from start frames [+ total]."""
    try:
        b = np.asarray(boundaries, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"boundaries: expected a list of frame indices, got {boundaries!r}") from exc
    if b.ndim != 1 or not np.all(np.isfinite(b)) or not np.all(np.mod(b, 1) == 0):
        raise ValueError(f"boundaries: expected a 1-D list of integer frame indices, got {boundaries!r}")
    b = b.astype(np.int64)
    if np.any(b < 0) or np.any(b > num_frames):
        raise ValueError(f"boundaries: frame indices must lie in [0, {num_frames}], got {b.tolist()}")
    if np.any(np.diff(b) <= 0):
        raise ValueError(f"boundaries: must be strictly increasing, got {b.tolist()}")
    return b[(b > 0) & (b < num_frames)]


def _frame_jumps(j: np.ndarray) -> np.ndarray:
    """Per-joint jumps |x[t+1] - x[t]|, `[P, T-1, 22]` (transition t goes from frame t to t+1)."""
    return np.linalg.norm(j[:, 1:] - j[:, :-1], axis=-1)


def pos_disc(joints, boundaries: Sequence[int]) -> float:
    """Pos Disc (paper Table 3): mean per-joint position jump at segment boundaries, metres.

    For each internal boundary b (the first frame of a segment, `0 < b < T`), the jump of joint k of
    person p is `|x[p, b, k] - x[p, b-1, k]|`: last frame of one segment to the first of the next.
    Pos Disc is the mean over people, boundaries and the 22 joints.

    Args:
        joints: `[2, T, 22, 3]` (or one person `[T, 22, 3]`), metres.
        boundaries: segment start frames, optionally with the total frame count (the npz
            `boundaries` `[S + 1]`); entries 0 and T are ignored. Needs at least one internal one.
    """
    j = _joints(joints)
    inner = _boundaries(boundaries, j.shape[1])
    if inner.size == 0:
        raise ValueError(f"boundaries: no boundary strictly inside the {j.shape[1]} frames")
    return float(_frame_jumps(j)[:, inner - 1].mean())


def within_segment_jump(joints, boundaries: Sequence[int]) -> float:
    """Mean per-joint frame-to-frame jump inside segments, metres: the mean of
    `|x[p, t+1, k] - x[p, t, k]|` over people, joints and all transitions t -> t+1 that do not cross
    a boundary (t + 1 not an internal boundary)."""
    j = _joints(joints)
    inner = _boundaries(boundaries, j.shape[1])
    keep = np.ones(j.shape[1] - 1, dtype=bool)
    keep[inner - 1] = False
    if not keep.any():
        raise ValueError("boundaries: every frame transition is a boundary; no segment interior left")
    return float(_frame_jumps(j)[:, keep].mean())


def bnb_ratio(joints, boundaries: Sequence[int]) -> float:
    """B/NB ratio (paper Table 3): `pos_disc / within_segment_jump`; 1.0 = the boundary is as smooth
    as the motion inside segments (constant-velocity motion gives exactly 1). Returns `inf` when the
    motion is static inside segments but jumps at a boundary, `nan` when both are 0."""
    b = pos_disc(joints, boundaries)
    nb = within_segment_jump(joints, boundaries)
    if nb == 0.0:
        return float("nan") if b == 0.0 else float("inf")
    return b / nb


def foot_contacts(joints, per_person_floor: bool = False) -> np.ndarray:
    """Ground contacts of the foot joints (7, 8, 10, 11), the rule of SPEC section 2 (InterGen).

    The motion is first floored: the lowest y over all joints and frames of *both* people (they
    share one world and one floor) becomes 0; `per_person_floor=True` floors each person on their own
    lowest y instead, as InterGen's per-person preprocessing does. Foot joint k of person p is in
    contact over transition t (frame t -> t+1) when the squared displacement
    `|x[t+1] - x[t]|^2 < 0.001` m^2 and the height at frame t is below 0.12 m (ankles 7, 8) or
    0.05 m (toes 10, 11). Returns bool `[P, T-1, 4]`, foot order (7, 8, 10, 11).
    """
    j = _joints(joints).copy()
    axes = (1, 2) if per_person_floor else (0, 1, 2)
    j[..., 1] -= j[..., 1].min(axis=axes, keepdims=True)
    feet = j[:, :, list(FOOT_JOINTS)]                                    # [P, T, 4, 3]
    sq = ((feet[:, 1:] - feet[:, :-1]) ** 2).sum(-1)                      # [P, T-1, 4]
    h = feet[:, :-1, :, 1]
    thr = np.array([CONTACT_HEIGHT[k] for k in FOOT_JOINTS])
    return (sq < CONTACT_SQ_DISP) & (h < thr)


def skating(joints, fps: float = FPS, per_person_floor: bool = False) -> float:
    """Foot skating (paper Table 3): mean horizontal foot speed in m/s while in ground contact.

    Over all people, foot joints (7, 8, 10, 11) and transitions t -> t+1 where `foot_contacts` is
    True, the mean of `|(x, z)[t+1] - (x, z)[t]| * fps` (pooled: every contact transition counts
    once). Planted feet give 0. Returns `nan` when no foot is ever in contact. Note that the contact
    rule's displacement threshold (sqrt(0.001) m per frame) caps the measured speeds at about
    0.95 m/s at 30 fps.

    Args:
        joints: `[2, T, 22, 3]` (or `[T, 22, 3]`), metres, y-up.
        fps: frames per second (30).
        per_person_floor: see `foot_contacts`.
    """
    if not (isinstance(fps, (int, float)) and not isinstance(fps, bool) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps!r}")
    j = _joints(joints)
    contact = foot_contacts(j, per_person_floor)
    if not contact.any():
        return float("nan")
    feet = j[:, :, list(FOOT_JOINTS)][..., [0, 2]]
    speed = np.linalg.norm(feet[:, 1:] - feet[:, :-1], axis=-1) * float(fps)
    return float(speed[contact].mean())


def long_horizon_metrics(joints, boundaries: Sequence[int], fps: float = FPS) -> dict:
    """`{"pos_disc", "bnb_ratio", "within_segment_jump", "skating"}` (metres, ratio, metres, m/s)."""
    return {"pos_disc": pos_disc(joints, boundaries), "bnb_ratio": bnb_ratio(joints, boundaries),
            "within_segment_jump": within_segment_jump(joints, boundaries),
            "skating": skating(joints, fps)}


def mpjpe(a, b) -> float:
    """Mean per-joint position error in metres: the mean of `|a - b|` over the last axis (xyz) and
    all leading axes. a, b: equal shapes `[..., J, 3]` in metres."""
    a = _np(a, "a")
    b = _np(b, "b")
    if a.shape != b.shape:
        raise ValueError(f"a and b: shapes differ ({a.shape} vs {b.shape})")
    if a.ndim < 2 or a.shape[-1] != 3:
        raise ValueError(f"a: expected [..., J, 3], got shape {a.shape}")
    return float(np.linalg.norm(a - b, axis=-1).mean())


#: frames of the moving average that `slow_part` takes by default (`eval recon`'s `root_slow_m`)
SLOW_FRAMES = 31


def slow_part(x, frames: int = SLOW_FRAMES) -> np.ndarray:
    """The centred moving average of `x [..., T, C]` over `frames` frames along T (edges repeated)."""
    x = np.asarray(x, np.float64)
    h = frames // 2
    pad = [(0, 0)] * (x.ndim - 2) + [(h, h), (0, 0)]
    c = np.cumsum(np.pad(x, pad, mode="edge"), axis=-2)
    c = np.concatenate([np.zeros_like(c[..., :1, :]), c], axis=-2)
    return (c[..., 2 * h + 1:, :] - c[..., :-2 * h - 1, :]) / (2 * h + 1)
