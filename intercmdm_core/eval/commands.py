"""Evaluation commands: `intercmdm eval recon | long-horizon | t2m | physics | captions` and
`intercmdm data-check`.

Every command prints one JSON object on stdout (progress and warnings go to stderr). The metric
math lives in `metrics.py` (MPJPE, Pos Disc, B/NB, skating, FID, R-precision, ...) and the InterCLIP
evaluator in `evaluator.py`; this module only produces the motions and feeds them in. The exact
definitions are in docs/EVALUATION.md.

    intercmdm eval recon --bvh A.bvh [B.bvh] [--separate] [--checkpoint C]
    intercmdm eval recon --data cmu:PATH [--names a,b,...] [--physics] [--checkpoint C]
    intercmdm eval long-horizon --timeline T.json [--strategy latent|naive|composition ...]
                                [--steps N] [--cfg W] [--seed S] [--prefix-blocks 2] [--precision P]
                                [--checkpoint C]
    intercmdm eval t2m --evaluator interclip.ckpt --data interhuman:ROOT [--split test] [--checkpoint C]
    intercmdm eval physics --motion M.npz [M2.npz ...] | --bvh A.bvh [B.bvh]  [--cleanup]
                           | --generate --timeline T.json [--seeds N] [--seed S] [--no-cleanup] [--checkpoint C]
    intercmdm eval captions [--seed S] [--no-cleanup] [--only squats,salsa,...] [--checkpoint C]
    intercmdm data-check --data cmu:PATH [--data interhuman:ROOT] [--data interx:ROOT]

Long-horizon strategies (paper Table 3), each a plain function returning a `LongHorizonMotion`
(joints `[2, T, 22, 3]` in the generation's canonical frame, boundaries `[S + 1]` in frames):

- `latent_rollout`: `pipeline.generate` over the whole timeline: clean latents stay as context and
  the caption switches at the boundaries (no decode-encode cycle).
- `naive_concat`: every segment generated from scratch on its own (seed `seed + i`), the decoded
  motions concatenated as they are.
- `composition`: segment 0 from scratch; for segment i > 0 the motion generated so far is decoded,
  its last `prefix_blocks` blocks (24 frames by default) are re-encoded with the VAE (features of
  those frames in the canonical frame as generated) and used as the clean context of a
  `RolloutState`; the segment (seed `seed + i`) is decoded together with that prefix and the prefix
  frames are dropped; the segments are concatenated.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import metrics as M
from ..cli.main import _positive_int, command, resolve_device

STRATEGIES = ("latent", "naive", "composition")
DATA_KINDS = ("cmu", "interhuman", "interx")
DEFAULT_PREFIX_BLOCKS = 2          # composition: 2 blocks = 24 frames of re-encoded context


# ================================================================================================
# helpers
# ================================================================================================
def _clean(x):
    """JSON-safe: numpy scalars/arrays to Python, NaN and inf to None (strict JSON has neither)."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        x = float(x)
        return x if math.isfinite(x) else None
    return x


def _print_json(obj) -> None:
    print(json.dumps(_clean(obj), indent=2, allow_nan=False))


def parse_data_spec(spec: str) -> tuple[str, Path]:
    """`"cmu:PATH"` -> `("cmu", Path(PATH))`; the kind is one of `DATA_KINDS`."""
    kind, sep, path = str(spec).partition(":")
    kind = kind.strip().lower()
    if not sep or kind not in DATA_KINDS or not path.strip():
        raise ValueError(f"--data {spec!r}: expected KIND:PATH with KIND one of {', '.join(DATA_KINDS)} "
                         "(e.g. cmu:../shared/data/cmu)")
    return kind, Path(path.strip())


def _load_pipeline(checkpoint, device: str):
    from ..pipeline import InterCMDMPipeline
    return InterCMDMPipeline.from_checkpoint(checkpoint, device=resolve_device(device))


def load_vae_pipeline(checkpoint, device: str = "cpu"):
    """A pipeline holding only the checkpoint's VAE (and its normaliser and latent scale): enough for
    `encode_features` / `decode_latents`, so `eval recon` also takes a VAE-only checkpoint written
    by `train-vae`, and never loads the text encoder. Generation is not available from it."""
    from torch import nn

    from ..checkpoint import load_checkpoint, load_module_state, model_id
    from ..pipeline import InterCMDMPipeline
    from ..model.vae import TemporalVAE
    config, tensors, extra, folder = load_checkpoint(checkpoint)
    vae = TemporalVAE(config.vae)
    load_module_state(vae, tensors, "vae", folder)
    return InterCMDMPipeline(config, vae, nn.Identity(), None, latent_scale=float(extra.get("latent_scale", 1.0)),
                             model_id=model_id(folder), device=resolve_device(device), source=str(folder))


def _model_info(pipe) -> dict:
    return {"checkpoint": pipe.source, "model_id": pipe.model_id,
            "start_candidates": pipe.config.sampler.start_candidates}


# ================================================================================================
# VAE reconstruction
# ================================================================================================
def reconstruct(pipe, joints, features=None) -> np.ndarray:
    """VAE round trip of one person `[T, 22, 3]` or a pair `[2, T, 22, 3]` (canonical frame, metres).

    The features (`features.encode(joints)`, or the given ones, `[..., T-1, 262]`: frame t holds the
    positions of joint frame t) are normalised with the checkpoint's `vae.normalizer`, padded to a
    multiple of 4 frames (`vae.pad_to_multiple`, last frame repeated), encoded to the posterior mean
    and decoded (`pipeline.encode_features` / `decode_latents`). Returns the decoded joints of the
    `T - 1` frames whose positions the features hold, `[..., T-1, 22, 3]` (frame t = input frame t;
    the last input frame exists in the features only as a velocity, and the padding is cut off).
    """
    from ..motion import features as feat
    j = np.asarray(joints, dtype=np.float64)
    if j.ndim not in (3, 4) or j.shape[-2:] != (22, 3) or j.shape[-3] < 2:
        raise ValueError(f"joints: expected [T, 22, 3] or [2, T, 22, 3] with T >= 2, got {j.shape}")
    f = feat.encode(j) if features is None else np.asarray(features, dtype=np.float32)
    n = j.shape[-3] - 1
    if f.shape[:-1] != j.shape[:-3] + (n,):
        raise ValueError(f"features: expected shape {j.shape[:-3] + (n, 262)}, got {f.shape}")
    dec, _ = pipe.decode_latents(pipe.encode_features(f))
    return np.asarray(dec[..., :n, :, :], dtype=np.float64)


#: the statistics of `eval physics` that `eval recon --physics` compares between data and round trip
DIAGNOSIS_KEYS = ("jitter_m_s2", "skating_m_s", "limb_length_variation", "limb_length_variation_max",
                  "floor_penetration_share", "joint_in_torso_share", "pelvis_gap_min_m", "step_share",
                  "pelvis_sway_m_s2")


def recon_diagnosis(ref, dec) -> dict:
    """Where the round-trip error comes from: the root trajectory (`root_m`, MPJPE of the pelvis), how
    much of it is slow (`root_slow_m`: the mean size of the pelvis error's `metrics.SLOW_FRAMES`-frame moving
    average; near `root_m` when the error is an offset or a drift, near 0 when it flips from frame to
    frame), the pose relative to the root (`pose_m`), and the `DIAGNOSIS_KEYS` statistics of
    `eval physics` on the data (`real`) and on the round trip (`recon`)."""
    from .physics import physics_stats
    ref, dec = np.asarray(ref, np.float64), np.asarray(dec, np.float64)
    rel = lambda x: x - x[..., :1, :]                                       # noqa: E731
    stats = {k: physics_stats(x) for k, x in (("real", ref), ("recon", dec))}
    slow = float(np.linalg.norm(M.slow_part(dec[..., 0, :] - ref[..., 0, :]), axis=-1).mean())
    return {"root_m": M.mpjpe(dec[..., :1, :], ref[..., :1, :]), "root_slow_m": slow,
            "pose_m": M.mpjpe(rel(dec), rel(ref)),
            **{k: {key: v[key] for key in DIAGNOSIS_KEYS} for k, v in stats.items()}}


def recon_item(pipe, name: str, joints, features=None, *, kind: str | None = None, files=None,
               physics: bool = False) -> dict:
    """MPJPE (metres, `metrics.mpjpe`) of the VAE round trip, per person and overall; with `physics`
    also `recon_diagnosis`."""
    j = np.asarray(joints, dtype=np.float64)
    dec = reconstruct(pipe, j, features)
    ref = j[..., :dec.shape[-3], :, :]
    out = {"name": name, "kind": kind or ("pair" if j.ndim == 4 else "single"),
           "frames": int(dec.shape[-3])}
    if files:
        out["files"] = [str(f) for f in files]
    if j.ndim == 4:
        per = {f"person{p + 1}": M.mpjpe(dec[p], ref[p]) for p in range(j.shape[0])}
    else:
        per = {"person1": M.mpjpe(dec, ref)}
    out["mpjpe"] = {**per, "overall": M.mpjpe(dec, ref)}
    if physics:
        out["diagnosis"] = recon_diagnosis(ref, dec)
    return out


def _recon_summary(items: list) -> dict:
    def agg(rows):
        frames = sum(r["frames"] for r in rows)
        return {"items": len(rows), "frames": frames,
                "mean_mpjpe": float(np.mean([r["mpjpe"]["overall"] for r in rows])),
                "frame_weighted_mpjpe": float(sum(r["mpjpe"]["overall"] * r["frames"] for r in rows) / frames)}
    out = agg(items)
    kinds = sorted({r["kind"] for r in items})
    if len(kinds) > 1:
        out["by_kind"] = {k: agg([r for r in items if r["kind"] == k]) for k in kinds}
    return out


def recon_bvh(pipe, files, separate: bool = False, physics: bool = False) -> list:
    """Recon items for BVH files: two files = one pair canonicalised together (their shared world
    frame, cropped to the common frames), unless `separate`; otherwise every file on its own."""
    from ..data.bvh import load_bvh_joints
    from ..motion.features import canonicalize_pair, canonicalize_single
    files = [Path(f) for f in files]
    if len(files) > 2 and not separate:
        raise ValueError(f"--bvh: {len(files)} files; give 1 (single), 2 (a pair) or add --separate "
                         "to evaluate each file on its own")
    loaded = []
    for f in files:
        if not f.is_file():
            raise FileNotFoundError(f"--bvh: {f} does not exist")
        loaded.append(load_bvh_joints(f)[0])
    if len(files) == 2 and not separate:
        t = min(len(loaded[0]), len(loaded[1]))
        j1, j2, _ = canonicalize_pair(loaded[0][:t], loaded[1][:t])
        name = f"{files[0].stem}+{files[1].stem}"
        return [recon_item(pipe, name, np.stack([j1, j2]), kind="pair", files=[f.name for f in files],
                           physics=physics)]
    return [recon_item(pipe, f.stem, canonicalize_single(j)[0], kind="single", files=[f.name], physics=physics)
            for f, j in zip(files, loaded)]


def _dataset(kind: str, root: Path, split: str | None, smplx_model=None, seq_frames: int | None = None):
    if kind == "interhuman":
        from ..data.interhuman import InterHumanDataset
        return InterHumanDataset(root, split=split, **({"seq_frames": seq_frames} if seq_frames else {}))
    if kind == "interx":
        from ..data.interx import InterXDataset
        return InterXDataset(root, split=split, smplx_model_path=smplx_model,
                             **({"seq_frames": seq_frames} if seq_frames else {}))
    raise ValueError(f"unknown dataset kind {kind!r}")


def recon_dataset(pipe, kind: str, root: Path, names=None, split: str | None = None,
                  smplx_model=None, physics: bool = False) -> list:
    """Recon items for the named sequences (all when `names` is None) of a dataset. CMU: pair names
    as `18_01+19_01`, single clips as `002_01`; InterHuman / Inter-X: sequence ids (of `split`)."""
    wanted = None if not names else list(dict.fromkeys(names))
    items, available = [], []
    if kind == "cmu":
        from ..data import cmu
        records, errors = [], []
        for what, loader in (("pairs", cmu.load_cmu_pairs), ("salsa", cmu.load_cmu_salsa),
                             ("singles", cmu.load_cmu_singles)):
            if what != "pairs" and wanted is not None and all(n in available for n in wanted):
                break                                  # every named take is found: skip the rest
            try:
                part = loader(root)
            except ValueError as exc:                  # e.g. no PAIRS.tsv: the other half may do
                errors.append(str(exc))
                warnings.warn(f"{what}: {exc}", stacklevel=2)
                continue
            records += part
            available += [r["name"] for r in part]
        if len(errors) == 3:
            raise ValueError(f"--data cmu:{root}: " + "; ".join(errors))
        _check_names(wanted, available)
        for r in records:
            if wanted is None or r["name"] in wanted:
                items.append(recon_item(pipe, r["name"], r["joints"], r["features"], kind=r["kind"],
                                        files=r["files"], physics=physics))
    else:
        ds = _dataset(kind, root, split, smplx_model)
        available = ds.ids
        _check_names(wanted, available)
        for i, ident in enumerate(available):
            if wanted is not None and ident not in wanted:
                continue
            try:
                seq = ds.sequence(i)
            except ValueError as exc:
                if wanted is not None:
                    raise
                warnings.warn(f"skipped {ident}: {exc}", stacklevel=2)   # a broken file is not fatal
                continue
            items.append(recon_item(pipe, ident, seq.joints, seq.features, kind="pair", physics=physics))
    if wanted is not None:
        order = {n: k for k, n in enumerate(wanted)}
        items.sort(key=lambda r: order[r["name"]])
    if not items:
        raise ValueError(f"--data {kind}:{root}: no sequences to evaluate")
    return items


def _check_names(wanted, available) -> None:
    if wanted is None:
        return
    missing = [n for n in wanted if n not in available]
    if missing:
        shown = ", ".join(available[:12]) + (" ..." if len(available) > 12 else "")
        raise ValueError(f"--names: unknown sequence(s) {', '.join(missing)}; available: {shown}")


# ================================================================================================
# Long horizon (paper Table 3)
# ================================================================================================
@dataclass
class LongHorizonMotion:
    """A whole take made by one strategy: joints `[2, T, 22, 3]` (metres, y-up, 30 fps, the canonical
    frame of the generation), local rotations `[2, T, 22, 3, 3]`, `boundaries` (start frame of every
    segment, then T), and the wall time in seconds."""
    strategy: str
    joints: np.ndarray
    rotations: np.ndarray
    boundaries: list
    captions: list = field(default_factory=list)
    masks: list = field(default_factory=list)
    seconds: float = 0.0

    @property
    def num_frames(self) -> int:
        return int(self.joints.shape[1])

    def metrics(self) -> dict:
        """`metrics.long_horizon_metrics` (Pos Disc, B/NB, within-segment jump, skating)."""
        return M.long_horizon_metrics(self.joints, self.boundaries)

    def save_npz(self, path) -> None:
        from ..pipeline import Motion
        Motion(joints=self.joints, rotations=self.rotations, boundaries=list(self.boundaries),
               captions=list(self.captions), masks=list(self.masks)).save_npz(path)


def _gen_kwargs(steps, cfg_scale, mask, delta, reactor) -> dict:
    # the long-horizon strategies measure the model: no clean-up pass (eval physics measures that)
    return {"steps": steps, "cfg_scale": cfg_scale, "mask": mask, "delta": delta, "reactor": reactor,
            "cleanup": False}


def _check_timeline(timeline) -> None:
    if len(timeline.segments) < 2:
        raise ValueError(f"timeline: {len(timeline.segments)} segment(s); the long-horizon metrics "
                         "need at least 2 (they measure the boundaries between segments)")


def latent_rollout(pipe, timeline, *, steps=None, cfg_scale=None, seed: int = 0, mask=None, delta=None,
                   reactor=None) -> LongHorizonMotion:
    """Latent rollout: one `pipeline.generate` over the whole timeline (the seed's block noise is
    indexed by the absolute block)."""
    _check_timeline(timeline)
    t0 = time.perf_counter()
    m = pipe.generate(timeline, seed=seed, **_gen_kwargs(steps, cfg_scale, mask, delta, reactor))
    return LongHorizonMotion("latent", m.joints, m.rotations, list(m.boundaries), list(m.captions),
                             list(m.masks), time.perf_counter() - t0)


def _one(timeline, i):
    from ..timeline import Timeline
    return Timeline([timeline.segments[i]])


def _stitch(strategy, parts, t0) -> LongHorizonMotion:
    bounds, n = [0], 0
    for m in parts:
        n += m.joints.shape[1]
        bounds.append(n)
    return LongHorizonMotion(strategy, np.concatenate([m.joints for m in parts], axis=1),
                             np.concatenate([m.rotations for m in parts], axis=1), bounds,
                             [c for m in parts for c in m.captions], [k for m in parts for k in m.masks],
                             time.perf_counter() - t0)


def naive_concat(pipe, timeline, *, steps=None, cfg_scale=None, seed: int = 0, mask=None, delta=None,
                 reactor=None) -> LongHorizonMotion:
    """Naive baseline: segment i generated alone from scratch with seed `seed + i` (its own canonical
    frame: person 1 starts at the origin facing +Z), the motions concatenated unchanged."""
    _check_timeline(timeline)
    t0 = time.perf_counter()
    kw = _gen_kwargs(steps, cfg_scale, mask, delta, reactor)
    parts = [pipe.generate(_one(timeline, i), seed=seed + i, **kw) for i in range(len(timeline.segments))]
    return _stitch("naive", parts, t0)


def reencode_prefix(pipe, joints, prefix_frames: int):
    """The composition prefix: the last `prefix_frames` frames of `joints [2, T, 22, 3]` (fewer when
    T is shorter; a whole number of blocks), re-encoded to DiT-space latents `[2, n/4, d_z]`.

    The features are computed from the decoded joints in the canonical frame as generated (no
    re-canonicalisation). The velocity of the last prefix frame needs the frame after it, which does
    not exist yet: it is extrapolated at constant velocity (`2 x[T-1] - x[T-2]`), so the n feature
    frames describe exactly joint frames T-n .. T-1 and the new segment continues at frame T."""
    from ..motion import features as feat
    bf = pipe.block_frames
    j = np.asarray(joints, dtype=np.float64)
    n = (min(int(prefix_frames), j.shape[1]) // bf) * bf
    if n < 2:
        raise ValueError(f"composition prefix: {j.shape[1]} frame(s) so far, need at least one block ({bf})")
    seg = j[:, -n:]
    ext = 2.0 * seg[:, -1:] - seg[:, -2:-1]
    f = feat.encode(np.concatenate([seg, ext], axis=1))               # [2, n, 262]
    return pipe.encode_features(f.astype(np.float32))


def composition(pipe, timeline, *, steps=None, cfg_scale=None, seed: int = 0, mask=None, delta=None,
                reactor=None, prefix_blocks: int = DEFAULT_PREFIX_BLOCKS) -> LongHorizonMotion:
    """Composition baseline ("decode, build a prefix, re-encode"). Segment 0 is generated from scratch
    (seed `seed`). For segment i > 0: the motion so far (decoded joints) gives its last
    `prefix_blocks` blocks, re-encoded by `reencode_prefix`; a `RolloutState` holding those latents
    as clean context (seed `seed + i`) is extended by the segment; the prefix and the segment's latents
    are decoded together (`decode_latents`, so the causal decoder sees the prefix) and the prefix frames
    are dropped."""
    from ..sampling.rollout import RolloutState
    _check_timeline(timeline)
    if isinstance(prefix_blocks, bool) or not isinstance(prefix_blocks, int) or prefix_blocks < 1:
        raise ValueError(f"prefix_blocks: must be an integer >= 1, got {prefix_blocks!r}")
    t0 = time.perf_counter()
    kw = _gen_kwargs(steps, cfg_scale, mask, delta, reactor)
    bs = pipe.config.dit.block_size
    parts = []
    for i in range(len(timeline.segments)):
        if i == 0:
            parts.append(pipe.generate(_one(timeline, 0), seed=seed, **kw))
            continue
        so_far = np.concatenate([m.joints for m in parts], axis=1)
        ctx = reencode_prefix(pipe, so_far, prefix_blocks * pipe.block_frames)
        state = RolloutState(latents=ctx, seed=seed + i, block_size=bs,
                             boundaries=[0, ctx.shape[1] // bs], model_id=pipe.model_id)
        m = pipe.generate(_one(timeline, i), **kw, state=state)
        joints, rots = pipe.decode_latents(m.state.latents)
        skip = ctx.shape[1] * 4
        m.joints = np.asarray(joints[:, skip:], dtype=np.float32)
        m.rotations = np.asarray(rots[:, skip:], dtype=np.float32)
        m.captions, m.masks = m.captions[-1:], m.masks[-1:]
        parts.append(m)
    return _stitch("composition", parts, t0)


def run_strategy(pipe, strategy: str, timeline, *, prefix_blocks: int = DEFAULT_PREFIX_BLOCKS, **kw):
    if strategy == "latent":
        return latent_rollout(pipe, timeline, **kw)
    if strategy == "naive":
        return naive_concat(pipe, timeline, **kw)
    if strategy == "composition":
        return composition(pipe, timeline, prefix_blocks=prefix_blocks, **kw)
    raise ValueError(f"unknown strategy {strategy!r}; choose from {', '.join(STRATEGIES)}")


def long_horizon_report(pipe, timeline, strategies, *, seed: int = 0, steps=None, cfg_scale=None,
                        mask=None, prefix_blocks: int = DEFAULT_PREFIX_BLOCKS, save_dir=None) -> dict:
    """Run every strategy on `timeline`; `{"strategies": {name: metrics + frames/boundaries/seconds}}`."""
    sc = pipe.config.sampler
    out = {**_model_info(pipe), "segments": len(timeline.segments),
           "steps": sc.steps if steps is None else steps,
           "cfg_scale": sc.cfg_scale if cfg_scale is None else cfg_scale, "seed": seed,
           "prefix_blocks": prefix_blocks, "strategies": {}}
    for s in strategies:
        lh = run_strategy(pipe, s, timeline, seed=seed, steps=steps, cfg_scale=cfg_scale, mask=mask,
                          prefix_blocks=prefix_blocks)
        row = lh.metrics()
        row.update({"frames": lh.num_frames, "boundaries": lh.boundaries, "seconds": round(lh.seconds, 3)})
        if save_dir is not None:
            path = Path(save_dir) / f"{s}.npz"
            lh.save_npz(path)
            row["npz"] = str(path)
        out["strategies"][s] = row
    return out


# ================================================================================================
# Text-to-motion (InterGen protocol, user-supplied InterCLIP evaluator)
# ================================================================================================
def generated_features(pipe, caption: str, frames: int, *, seed: int, steps=None, cfg_scale=None) -> np.ndarray:
    """Generate `frames` (rounded up to whole blocks, then cut) of a two-person motion for `caption`
    and return the model's decoded InterHuman features, de-normalised, `[frames, 2, 262]` (what
    InterGen feeds its evaluator: the decoder's own features, not recomputed from joints)."""
    import torch

    from ..timeline import Segment, Timeline
    bf = pipe.block_frames
    blocks = max(1, -(-int(frames) // bf))
    m = pipe.generate(Timeline([Segment(caption, blocks * bf / 30.0)]), seed=seed, steps=steps,
                      cfg_scale=cfg_scale, cleanup=False)
    with torch.no_grad():
        lat = m.state.latents.to(pipe.device) * pipe.latent_scale
        f = pipe.vae.normalizer.denormalize(pipe.vae.decode(lat))          # [2, 4T', 262]
    return f[:, :frames].transpose(0, 1).cpu().numpy().astype(np.float32)


def t2m_inputs(pipe, dataset, *, limit=None, mm_texts: int = 100, mm_repeats: int = 30, seed: int = 0,
               steps=None, cfg_scale=None, progress=None) -> dict:
    """The arrays `evaluator.evaluate_t2m` takes: ground truth from `dataset` (a `PairDataset`, items
    `[2, seq, 262]`), one generation per ground-truth caption and length (seed `seed + i`), and
    `mm_repeats` generations for `mm_texts` captions drawn with `seed` (MultiModality)."""
    from ..data.interhuman import fit_length
    n = len(dataset) if limit is None else min(int(limit), len(dataset))
    if n == 0:
        raise ValueError("dataset: no usable sequences")
    seq = dataset.seq_frames
    gt, gt_len, caps = [], [], []
    for i in range(n):
        item = dataset.get(i)
        gt.append(item["features"].numpy().transpose(1, 0, 2))
        gt_len.append(int(item["length"]))
        caps.append(item["caption"])
    total = n + mm_texts * mm_repeats
    done = 0

    def gen(cap, length, s):
        nonlocal done
        f = generated_features(pipe, cap, length, seed=s, steps=steps, cfg_scale=cfg_scale)
        f, _ = fit_length(f.transpose(1, 0, 2), seq)
        done += 1
        if progress:
            progress(done, total)
        return f.transpose(1, 0, 2)

    gen_f = np.stack([gen(caps[i], gt_len[i], seed + i) for i in range(n)])
    out = {"gen_features": gen_f, "gen_lengths": np.asarray(gt_len), "gen_captions": caps,
           "gt_features": np.stack(gt), "gt_lengths": np.asarray(gt_len), "gt_captions": caps}
    if mm_texts > 0:
        pick = np.random.default_rng(seed).choice(n, size=mm_texts, replace=False)
        mm = [[gen(caps[k], gt_len[k], seed + 1_000_003 * (r + 1) + int(k)) for r in range(mm_repeats)]
              for k in pick]
        out["mm_features"] = np.asarray(mm, dtype=np.float32)
        out["mm_lengths"] = np.asarray([gt_len[k] for k in pick])
        out["mm_indices"] = pick.tolist()
    return out


REPLICATION_SEED_STRIDE = 100_000_000     # replication r generates with seeds from seed + r * stride


def replication_summary(runs: list) -> dict:
    """Mean and 95% confidence interval (`1.96 * std / sqrt(R)`, population std, as InterGen's
    `get_metric_statistics`) of every generated-motion metric over R replications."""
    keys = list(runs[0]["generated"])
    vals = {k: np.array([r["generated"][k] for r in runs], dtype=np.float64) for k in keys}
    return {"replications": len(runs),
            "mean": {k: float(v.mean()) for k, v in vals.items()},
            "conf95": {k: float(1.96 * v.std() / np.sqrt(len(v))) for k, v in vals.items()},
            "runs": [r["generated"] for r in runs]}


# ================================================================================================
# data check
# ================================================================================================
def data_check_report(specs, *, split: str | None = None, smplx_model=None) -> dict:
    """Per dataset spec (`cmu:PATH`, `interhuman:ROOT`, `interx:ROOT`): sequences, frames (30 fps),
    minutes and the rejected files with reasons. A broken file is listed under `rejected`; a dataset
    that cannot be opened at all gets an `error` entry; nothing raises."""
    out = []
    for spec in specs:
        kind, root = parse_data_spec(spec)
        row = {"data": spec, "dataset": kind, "root": str(root)}
        try:
            if kind == "cmu":
                from ..data import cmu
                rep = cmu.data_check(root)
                row["root"] = rep.pop("root")
                row.update(rep)
                parts = [v for v in rep.values() if isinstance(v, dict) and "frames" in v]
                frames = sum(p["frames"] for p in parts)
                row["total"] = {"sequences": sum(p["sequences"] for p in parts),
                                "people": sum(p["people"] for p in parts), "frames": frames,
                                "minutes": round(frames / 30.0 / 60.0, 3),
                                "rejected": sum(len(p["rejected"]) for p in parts)}
            else:
                ds = _dataset(kind, root, split, smplx_model)
                rep = ds.check()
                rep["minutes"] = round(rep["minutes"], 3)
                rep["split"] = split or "all"
                rep.pop("dataset", None)
                row.update(rep)
        except Exception as exc:                                       # noqa: BLE001 - reported
            row["error"] = f"{type(exc).__name__}: {exc}"
        out.append(row)
    return {"datasets": out}


# ================================================================================================
# CLI
# ================================================================================================
_EVAL_SUB = {}


def _sub(name, help_text):
    def deco(fn):
        _EVAL_SUB[name] = (fn, help_text)
        return fn
    return deco


def _strategy(text: str) -> list:
    names = [t.strip() for t in text.split(",") if t.strip()]
    bad = [t for t in names if t not in STRATEGIES]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"unknown strategy {', '.join(bad) or repr(text)}; "
                                         f"choose from {', '.join(STRATEGIES)}")
    return names


def _names(text: str) -> list:
    return [t.strip() for t in text.split(",") if t.strip()]


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", default=None, help="checkpoint folder (default: the bundled demo)")
    p.add_argument("--device", default="cpu", help="cpu, cuda, or auto")


@command("eval", "evaluate a checkpoint or motion: recon | long-horizon | t2m | physics | captions (prints JSON)")
def cmd_eval(argv):
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: intercmdm eval <recon|long-horizon|t2m|physics|captions> [options]\n\nevaluations:")
        for name, (_, h) in _EVAL_SUB.items():
            print(f"  {name:14s} {h}")
        return 0 if argv else 2
    if argv[0] not in _EVAL_SUB:
        raise ValueError(f"eval: unknown evaluation {argv[0]!r}; choose from {', '.join(_EVAL_SUB)}")
    return _EVAL_SUB[argv[0]][0](argv[1:])


def _save_dir(path) -> None:
    """--save-dir: made if missing (with its parents); an existing file there is an error."""
    if path is None:
        return
    if Path(path).exists() and not Path(path).is_dir():
        raise ValueError(f"--save-dir: {path} exists and is not a folder")
    Path(path).mkdir(parents=True, exist_ok=True)


@_sub("recon", "VAE reconstruction MPJPE (m) on BVH files or a dataset")
def cmd_recon(argv):
    p = argparse.ArgumentParser(prog="intercmdm eval recon",
                                description="VAE reconstruction MPJPE in metres (encode -> decode).")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--bvh", nargs="+", metavar="FILE",
                     help="one BVH (single person) or two (a pair in one world frame)")
    src.add_argument("--data", metavar="KIND:PATH", help="cmu:PATH, interhuman:ROOT or interx:ROOT")
    p.add_argument("--separate", action="store_true", help="--bvh: evaluate every file on its own")
    p.add_argument("--names", type=_names, default=None, help="--data: comma-separated sequence names")
    p.add_argument("--split", default=None, help="--data interhuman/interx: split (default: every id)")
    p.add_argument("--smplx-model", default=None, help="--data interx: SMPL-X model folder or file")
    p.add_argument("--physics", action="store_true",
                   help="also split the error into root and pose, and compare eval physics statistics "
                        "of the data and the round trip")
    _common(p)
    a = p.parse_args(argv)
    if a.bvh is None and a.separate:
        raise ValueError("--separate only applies to --bvh")
    if a.data is None and (a.names or a.split):
        raise ValueError("--names and --split only apply to --data")
    kind = root = None
    if a.data is not None:
        kind, root = parse_data_spec(a.data)
    pipe = load_vae_pipeline(a.checkpoint, a.device)
    if a.bvh is not None:
        items = recon_bvh(pipe, a.bvh, a.separate, physics=a.physics)
    else:
        items = recon_dataset(pipe, kind, root, a.names, a.split, a.smplx_model, physics=a.physics)
    out = {**_model_info(pipe), "items": items, "summary": _recon_summary(items)}
    if len(items) == 1:
        out["frames"] = items[0]["frames"]
        out["mpjpe"] = items[0]["mpjpe"]
    _print_json(out)
    return 0


def _set_window_hop(pipe, hop) -> None:
    """--window-hop: override the checkpoint's sampler.window_hop (validated against its window)."""
    if hop is not None:
        pipe.config.sampler.window_hop = int(hop)
        pipe.config.validate()


def _positive_float(text: str) -> float:
    v = float(text)
    if not v > 0 or v != v or v == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return v


def _set_shift(pipe, shift) -> None:
    """--shift: override the checkpoint's sampler.shift, the time-shift of the flow schedule
    (`sampling.sampler.flow_schedule`: 1 = uniform steps, above 1 more of them at high noise)."""
    if shift is not None:
        pipe.config.sampler.shift = float(shift)


def _add_shift(p, prefix: str = "") -> None:
    p.add_argument("--shift", type=_positive_float, default=None,
                   help=prefix + "time-shift of the flow schedule (default: the checkpoint's; 1 = uniform steps, "
                   "above 1 more steps at high noise)")


def _set_start_candidates(pipe, n) -> None:
    """--start-candidates: override the checkpoint's sampler.start_candidates (1 = no draw selection)."""
    if n is not None:
        pipe.config.sampler.start_candidates = int(n)
        pipe.config.validate()


@_sub("long-horizon", "Pos Disc, B/NB ratio and skating: latent rollout vs naive vs composition")
def cmd_long_horizon(argv):
    from ..sampling.engine import PRECISIONS
    from ..model.masks import MASK_KINDS
    p = argparse.ArgumentParser(prog="intercmdm eval long-horizon",
                                description="Long-horizon metrics (paper Table 3) per strategy.")
    p.add_argument("--timeline", required=True, help="timeline JSON with at least 2 segments")
    p.add_argument("--strategy", type=_strategy, action="append", default=None,
                   help=f"{' | '.join(STRATEGIES)}; repeat or comma-separate (default: all three)")
    p.add_argument("--steps", type=_positive_int, default=None, help="denoising steps per block")
    p.add_argument("--cfg", type=float, default=None, help="classifier-free guidance scale")
    _add_shift(p)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mask", choices=MASK_KINDS, default=None, help="mask for segments that set none")
    p.add_argument("--prefix-blocks", type=_positive_int, default=DEFAULT_PREFIX_BLOCKS,
                   help="composition: re-encoded prefix length in 12-frame blocks (default 2 = 24 frames)")
    p.add_argument("--save-dir", default=None, help="also write <strategy>.npz motions to this folder")
    p.add_argument("--precision", choices=PRECISIONS, default="fp32",
                   help="the streaming engine's weight format (fp32 exact; bf16, fp16, int8 reduced)")
    p.add_argument("--window-hop", type=_positive_int, default=None,
                   help="the sampler's window_hop in blocks (default: the checkpoint's; 1 = hard crop)")
    p.add_argument("--start-candidates", type=_positive_int, default=None,
                   help="draw each segment from up to N noises, keep the first draw whose bodies stand "
                   "clear (default: the checkpoint's, 8; 1 = off)")
    _common(p)
    a = p.parse_args(argv)
    from ..timeline import load_timeline
    timeline = load_timeline(a.timeline)
    _check_timeline(timeline)
    _save_dir(a.save_dir)
    strategies = list(dict.fromkeys(s for group in (a.strategy or [list(STRATEGIES)]) for s in group))
    pipe = _load_pipeline(a.checkpoint, a.device)
    pipe.precision = a.precision
    _set_window_hop(pipe, a.window_hop)
    _set_start_candidates(pipe, a.start_candidates)
    _set_shift(pipe, a.shift)
    out = long_horizon_report(pipe, timeline, strategies, seed=a.seed, steps=a.steps, cfg_scale=a.cfg,
                              mask=a.mask, prefix_blocks=a.prefix_blocks, save_dir=a.save_dir)
    out["timeline"] = str(a.timeline)
    out["precision"] = a.precision
    out["window_hop"] = pipe.config.sampler.window_hop
    _print_json(out)
    return 0


@_sub("t2m", "FID, R-precision, MM Dist, Diversity, MultiModality with InterGen's evaluator")
def cmd_t2m(argv):
    from . import evaluator as ev
    p = argparse.ArgumentParser(prog="intercmdm eval t2m",
                                description="Text-to-motion metrics with InterGen's released InterCLIP "
                                            "evaluator (InterHuman test protocol).")
    p.add_argument("--evaluator", default=None, help="InterGen's interclip.ckpt (required; see docs)")
    p.add_argument("--data", default=None, metavar="interhuman:ROOT", help="the InterHuman dataset")
    p.add_argument("--split", default="test")
    p.add_argument("--limit", type=_positive_int, default=None, help="only the first N test sequences")
    p.add_argument("--seq-frames", type=_positive_int, default=300)
    p.add_argument("--batch-size", type=_positive_int, default=96,
                   help="R-precision batch (96 as InterGen's and InterMask's eval scripts)")
    p.add_argument("--diversity-times", type=_positive_int, default=300)
    p.add_argument("--mm-texts", type=int, default=100, help="captions for MultiModality (0: skip it)")
    p.add_argument("--mm-repeats", type=_positive_int, default=30, help="generations per MM caption")
    p.add_argument("--mm-times", type=_positive_int, default=10)
    p.add_argument("--steps", type=_positive_int, default=None)
    p.add_argument("--cfg", type=float, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--replications", type=_positive_int, default=1,
                   help="repeat generation + evaluation N times (the papers use 20) and report mean and "
                        "95%% confidence interval")
    p.add_argument("--bpe", default=None, help="CLIP's bpe_simple_vocab_16e6.txt.gz (if not found)")
    p.add_argument("--allow-pickle", action="store_true",
                   help="let torch.load unpickle the evaluator file (only for a file you trust)")
    p.add_argument("--out", default=None, help="also write the JSON here")
    _common(p)
    a = p.parse_args(argv)
    if not a.evaluator:
        raise ValueError("eval t2m: --evaluator is required. FID, R-precision, MM Dist, Diversity and "
                         "MultiModality are only meaningful in the embedding space of InterGen's released "
                         "InterCLIP evaluator; nothing is computed with random weights. "
                         + ev.GET_CHECKPOINT_HELP)
    if not Path(a.evaluator).is_file():
        raise FileNotFoundError(f"--evaluator: {a.evaluator} does not exist. {ev.GET_CHECKPOINT_HELP}")
    if not a.data:
        raise ValueError("eval t2m: --data interhuman:ROOT is required (the InterHuman test split is the "
                         "reference set)")
    kind, root = parse_data_spec(a.data)
    if kind != "interhuman":
        raise ValueError(f"eval t2m: --data must be interhuman:ROOT (InterGen's evaluator is trained on "
                         f"InterHuman's features), got {kind}")
    if a.mm_texts < 0:
        raise ValueError(f"--mm-texts: must be >= 0, got {a.mm_texts}")
    if a.mm_texts and a.mm_repeats < a.mm_times:
        raise ValueError(f"--mm-repeats {a.mm_repeats} < --mm-times {a.mm_times}")
    if a.out and not Path(a.out).resolve().parent.is_dir():
        raise ValueError(f"--out: folder {Path(a.out).parent} does not exist")
    device = resolve_device(a.device)
    evaluator = ev.InterCLIPEvaluator.from_checkpoint(a.evaluator, bpe_path=a.bpe, device=device,
                                                      allow_pickle=a.allow_pickle)
    if evaluator.tokenizer is None:
        raise ValueError("eval t2m: CLIP's BPE vocabulary (bpe_simple_vocab_16e6.txt.gz) was not found; "
                         "install the 'clip' or 'open_clip_torch' package, or pass --bpe / set "
                         "INTERCMDM_CLIP_BPE")
    ds = _dataset("interhuman", root, a.split, seq_frames=a.seq_frames)
    ds.check()                                # load everything once; broken files are rejected, not fatal
    n = len(ds) if a.limit is None else min(a.limit, len(ds))
    if n <= a.diversity_times:
        raise ValueError(f"eval t2m: {n} sequences; Diversity needs more than --diversity-times "
                         f"{a.diversity_times}")
    if n < a.batch_size:
        raise ValueError(f"eval t2m: {n} sequences is fewer than --batch-size {a.batch_size}")
    if a.mm_texts > n:
        raise ValueError(f"--mm-texts {a.mm_texts} exceeds the {n} sequences")
    pipe = _load_pipeline(a.checkpoint, device)

    def progress(done, total):
        print(f"\rgenerated {done}/{total}", end="", file=sys.stderr, flush=True)

    runs = []
    for r in range(a.replications):
        seed = a.seed + REPLICATION_SEED_STRIDE * r
        inputs = t2m_inputs(pipe, ds, limit=n, mm_texts=a.mm_texts, mm_repeats=a.mm_repeats, seed=seed,
                            steps=a.steps, cfg_scale=a.cfg, progress=progress)
        print(file=sys.stderr)
        inputs.pop("mm_indices", None)
        runs.append(ev.evaluate_t2m(evaluator, **inputs, batch_size=a.batch_size,
                                    diversity_times=a.diversity_times, mm_times=a.mm_times, seed=seed,
                                    device=device))
    out = {**_model_info(pipe), "data": a.data, "split": a.split, "sequences": n,
           "rejected": [{"id": i, "reason": why} for i, why in ds.rejected], **runs[0]}
    if a.replications > 1:
        out.update(replication_summary(runs))
    if a.out:
        Path(a.out).write_text(json.dumps(_clean(out), indent=2, allow_nan=False))
    _print_json(out)
    return 0


# ================================================================================================
# Physical plausibility (eval/physics.py)
# ================================================================================================
def physics_bvh_take(files) -> tuple:
    """`(name, joints [P, T, 22, 3])` for one BVH (one person) or two (a pair in one world frame, cut
    to their common frames), loaded by `data.bvh.load_bvh_joints` (bone map auto-detected, 30 fps,
    metres) and canonicalised as `eval recon` does (each person floored on its own lowest joint)."""
    from ..data.bvh import load_bvh_joints
    from ..motion.features import canonicalize_pair, canonicalize_single
    files = [Path(f) for f in files]
    if len(files) not in (1, 2):
        raise ValueError(f"--bvh: give one file (one person) or two (a pair), got {len(files)}")
    for f in files:
        if not f.is_file():
            raise FileNotFoundError(f"--bvh: {f} does not exist")
    loaded = [load_bvh_joints(f)[0] for f in files]
    if len(files) == 1:
        return files[0].stem, canonicalize_single(loaded[0])[0][None]
    t = min(len(loaded[0]), len(loaded[1]))
    j1, j2, _ = canonicalize_pair(loaded[0][:t], loaded[1][:t])
    return f"{files[0].stem}+{files[1].stem}", np.stack([j1, j2])


def physics_take(name: str, joints, *, fps: float = 30.0, extra: dict | None = None,
                 boundaries=None, captions=()) -> dict:
    """One take's row of `eval physics`: `{"name", **physics_stats(joints), **extra}`; a take of more
    than one segment (``boundaries``: start frames, then the end) also gets ``segments``, the
    statistics of each segment on its own frames (`physics.segment_stats`)."""
    from .physics import physics_stats, segment_stats
    row = {"name": name, **physics_stats(joints, fps=fps), **(extra or {})}
    if boundaries is not None and len(boundaries) > 2:
        row["segments"] = segment_stats(joints, boundaries, captions, fps=fps)
    return row


def physics_cleaned(joints, fixed=()) -> tuple:
    """Run the clean-up pass (`motion.cleanup.cleanup_motion`, the config defaults, no model contact
    features) over a whole take; returns `(cleaned, {"mean_change_m", "max_change_m", "ms_per_frame"})`
    where the change is the distance every joint moved, over people, frames and joints."""
    from ..motion.cleanup import cleanup_motion
    j = np.asarray(joints, dtype=np.float64)
    out, cu = cleanup_motion(j, fixed=fixed, return_pass=True)
    moved = np.linalg.norm(out - j, axis=-1)
    return out, {"mean_change_m": float(moved.mean()), "max_change_m": float(moved.max()),
                 "ms_per_frame": cu.ms_per_frame}


def physics_report(takes: list) -> dict:
    """`{"takes", "summary"}`; where the takes have segments, `summary.segments` holds their
    statistics per segment over the takes (`physics.summarize_segments`)."""
    from .physics import summarize, summarize_segments
    summary = summarize(takes)
    segments = summarize_segments(takes)
    if segments:
        summary["segments"] = segments
    return {"takes": takes, "summary": summary}


@_sub("physics", "foot skating, floor, floating, limb lengths, jitter, step share, pelvis sway, "
              "inter-person penetration, pelvis gap")
def cmd_physics(argv):
    p = argparse.ArgumentParser(prog="intercmdm eval physics",
                                description="Physical plausibility statistics of motion (docs/EVALUATION.md).")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--motion", nargs="+", metavar="NPZ", help="motion .npz files from 'intercmdm generate'")
    src.add_argument("--bvh", nargs="+", metavar="FILE", help="one BVH (one person) or two (a pair)")
    src.add_argument("--generate", action="store_true", help="generate takes from --timeline and measure them")
    p.add_argument("--timeline", default=None, help="--generate: the timeline JSON")
    p.add_argument("--seeds", type=_positive_int, default=1, help="--generate: takes with seeds S .. S+N-1")
    p.add_argument("--seed", type=int, default=0, help="--generate: first seed")
    p.add_argument("--steps", type=_positive_int, default=None, help="--generate: denoising steps per block")
    p.add_argument("--cfg", type=float, default=None, help="--generate: classifier-free guidance scale")
    _add_shift(p, "--generate: ")
    p.add_argument("--save-dir", default=None, help="--generate: also write every take's .npz here")
    p.add_argument("--no-cleanup", action="store_true", help="--generate: measure the raw model (no clean-up pass)")
    p.add_argument("--cleanup", action="store_true",
                   help="--motion/--bvh: run the clean-up pass first, and report how far it moved the joints")
    p.add_argument("--window-hop", type=_positive_int, default=None,
                   help="--generate: the sampler's window_hop in blocks (default: the checkpoint's)")
    p.add_argument("--start-candidates", type=_positive_int, default=None,
                   help="--generate: draw each segment from up to N noises, keep the first draw whose "
                   "bodies stand clear (default: the checkpoint's, 8; 1 = off)")
    _common(p)
    a = p.parse_args(argv)
    if not a.generate and (a.timeline or a.save_dir or a.no_cleanup):
        raise ValueError("--timeline, --save-dir and --no-cleanup only apply to --generate")
    if a.generate and a.cleanup:
        raise ValueError("--cleanup applies to --motion/--bvh; --generate cleans by default (--no-cleanup: raw)")
    if a.generate and not a.timeline:
        raise ValueError("--generate needs --timeline T.json")
    _save_dir(a.save_dir)
    takes, info = [], {}
    if a.motion:
        from ..pipeline import Motion
        for f in a.motion:
            if not Path(f).is_file():
                raise FileNotFoundError(f"--motion: {f} does not exist")
            m = Motion.load_npz(f)
            joints, extra = m.joints, {"file": str(f)}
            if a.cleanup:
                joints, extra["cleanup"] = physics_cleaned(joints)
            takes.append(physics_take(Path(f).stem, joints, fps=m.fps, extra=extra,
                                      boundaries=m.boundaries, captions=m.captions))
    elif a.bvh:
        name, joints = physics_bvh_take(a.bvh)
        extra = {"files": [Path(f).name for f in a.bvh]}
        if a.cleanup:
            joints, extra["cleanup"] = physics_cleaned(joints)
        takes.append(physics_take(name, joints, extra=extra))
    else:
        from ..timeline import load_timeline
        timeline = load_timeline(a.timeline)
        pipe = _load_pipeline(a.checkpoint, a.device)
        _set_window_hop(pipe, a.window_hop)
        _set_start_candidates(pipe, a.start_candidates)
        _set_shift(pipe, a.shift)
        info = {**_model_info(pipe), "timeline": str(a.timeline), "cleanup": not a.no_cleanup,
                "window_hop": pipe.config.sampler.window_hop, "shift": pipe.config.sampler.shift}
        for seed in range(a.seed, a.seed + a.seeds):
            m = pipe.generate(timeline, seed=seed, steps=a.steps, cfg_scale=a.cfg, cleanup=not a.no_cleanup)
            name = f"{Path(a.timeline).stem}_s{seed}"
            extra = {"seed": seed}
            if "start" in m.state.meta:
                extra["start_variant"] = m.state.meta["start"]["variant"]
            if m.cleanup:
                extra["cleanup"] = {"ms_per_frame": m.cleanup["ms_per_frame"]}
            if a.save_dir is not None:
                path = Path(a.save_dir) / f"{name}.npz"
                m.save_npz(path)
                extra["npz"] = str(path)
            takes.append(physics_take(name, m.joints, fps=m.fps, extra=extra,
                                      boundaries=m.boundaries, captions=m.captions))
    out = {**info, **physics_report(takes)}
    costs = [t["cleanup"]["ms_per_frame"] for t in takes if "cleanup" in t]
    if costs:
        out["summary"]["cleanup_ms_per_frame"] = float(np.mean(costs))
        if "mean_change_m" in takes[0].get("cleanup", {}):
            out["summary"]["cleanup_mean_change_m"] = float(np.average(
                [t["cleanup"]["mean_change_m"] for t in takes], weights=[t["frames"] for t in takes]))
    _print_json(out)
    return 0


@_sub("captions", "caption following: squats, side-by-side walk, pull-up, salsa, leader-follower, per-person captions")
def cmd_captions(argv):
    p = argparse.ArgumentParser(prog="intercmdm eval captions",
                                description="Generate the caption suite (6 s each) and measure whether each "
                                            "take does what its caption says (docs/EVALUATION.md).")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=_positive_int, default=None, help="denoising steps per block")
    p.add_argument("--cfg", type=float, default=None, help="classifier-free guidance scale")
    _add_shift(p)
    p.add_argument("--no-cleanup", action="store_true", help="measure the raw model (no clean-up pass)")
    p.add_argument("--only", default=None, help="comma-separated suite names (default: all)")
    p.add_argument("--save-dir", default=None, help="also write every take's .npz here")
    p.add_argument("--start-candidates", type=_positive_int, default=None,
                   help="draw each segment from up to N noises, keep the first draw whose bodies stand "
                   "clear (default: the checkpoint's, 8; 1 = off)")
    _common(p)
    a = p.parse_args(argv)
    from .captions import CAPTION_SUITE, SUITE_SECONDS, caption_stats, run_checks
    from ..timeline import parse_timeline
    names = [e["name"] for e in CAPTION_SUITE]
    only = names if not a.only else [n.strip() for n in a.only.split(",") if n.strip()]
    unknown = [n for n in only if n not in names]
    if unknown:
        raise ValueError(f"--only: unknown suite name(s) {', '.join(unknown)}; choose from {', '.join(names)}")
    _save_dir(a.save_dir)
    pipe = _load_pipeline(a.checkpoint, a.device)
    _set_start_candidates(pipe, a.start_candidates)
    _set_shift(pipe, a.shift)
    takes = []
    for entry in CAPTION_SUITE:
        if entry["name"] not in only:
            continue
        timeline = parse_timeline({"segments": [{**entry["segment"], "seconds": SUITE_SECONDS}]})
        m = pipe.generate(timeline, seed=a.seed, steps=a.steps, cfg_scale=a.cfg, cleanup=not a.no_cleanup)
        stats = caption_stats(m.joints, fps=m.fps)
        checks = run_checks(stats, entry["checks"])
        row = {"name": entry["name"], "segment": entry["segment"], "seed": a.seed, "stats": stats,
               "checks": checks, "pass": all(c["pass"] for c in checks)}
        if a.save_dir is not None:
            path = Path(a.save_dir) / f"captions_{entry['name']}_s{a.seed}.npz"
            m.save_npz(path)
            row["npz"] = str(path)
        takes.append(row)
    _print_json({**_model_info(pipe), "cleanup": not a.no_cleanup, "takes": takes,
                 "passed": sum(t["pass"] for t in takes), "of": len(takes)})
    return 0


@command("data-check", "per dataset: sequences, minutes, frames and rejected files (prints JSON)")
def cmd_data_check(argv):
    p = argparse.ArgumentParser(prog="intercmdm data-check",
                                description="Load every file of each dataset and report what is usable.")
    p.add_argument("--data", action="append", required=True, metavar="KIND:PATH",
                   help="cmu:PATH, interhuman:ROOT or interx:ROOT; repeat for several")
    p.add_argument("--split", default=None, help="interhuman/interx: only this split (default: every id)")
    p.add_argument("--smplx-model", default=None, help="interx: SMPL-X model folder or file")
    a = p.parse_args(argv)
    for spec in a.data:
        parse_data_spec(spec)                 # bad syntax is a usage error, before any loading
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")       # the rejected files are in the report
        rep = data_check_report(a.data, split=a.split, smplx_model=a.smplx_model)
    _print_json(rep)
    return 1 if any("error" in d for d in rep["datasets"]) else 0


__all__ = ["STRATEGIES", "LongHorizonMotion", "latent_rollout", "naive_concat", "composition",
           "reencode_prefix", "run_strategy", "long_horizon_report", "reconstruct", "recon_item",
           "recon_bvh", "recon_dataset", "load_vae_pipeline", "generated_features", "t2m_inputs",
           "replication_summary", "data_check_report", "parse_data_spec", "physics_take", "physics_bvh_take",
           "physics_report", "physics_cleaned"]
