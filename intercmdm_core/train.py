"""Training: `intercmdm train-vae` and `intercmdm train-dit` (plain PyTorch, no framework).

Defaults are the paper's (SPEC section 1, `TrainConfig`): VAE on 64-frame clips with a 10-frame
stride, AdamW 2e-4, batch 256, lr x0.1 twice, grad-norm clip 1.0; DiT with AdamW 1e-4, batch 64,
sequences clipped or padded to 300 frames, masks 60/20/10/10. Every setting can be overridden with
`--set section.key=value` or a JSON config file (`--config`).

Data (`--data KIND:PATH`, repeatable): `cmu:<shared>/data/cmu`, `interhuman:<root>`, `interx:<root>`
(Inter-X also needs `--smplx-model` unless the files carry joints).

Runs write `<out>/log.jsonl` (one JSON object per logged step), checkpoints `<out>/last/` (a usable
checkpoint plus `trainer.safetensors` / `trainer.json`: optimizer, RNG, step) every `--ckpt-every`
steps, and `<out>/final/`. `--resume` continues bit for bit from `<out>/last/`.

Several GPUs or machines: run the same command under `torchrun --nproc_per_node N`; the global batch
is split across ranks (DistributedDataParallel; gloo on CPU, nccl on CUDA), and all randomness is
drawn for the global batch, so the loss equals a single-process run on the same global batch.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from .checkpoint import (CheckpointError, load_checkpoint, load_module_state, prefixed,
                         save_checkpoint)
from .cli.main import command, resolve_device
from .config import FRAMES_PER_LATENT, InterCMDMConfig
from .model.dit import DSCausalDiT
from .motion.features import POS, facing_direction, mirror_features, turn_features
from .sampling.flow import blockwise_fm_loss
from .model.vae import FeatureNormalizer, TemporalVAE, sway_error
from .motion.bodies import TORSO_JOINTS, TORSO_NEAR_M

# ----------------------------------------------------------------------------- config overrides


def apply_overrides(cfg: InterCMDMConfig, pairs: list[str]) -> InterCMDMConfig:
    """`section.key=value` overrides (value parsed as JSON when it can be)."""
    data = cfg.to_dict()
    for item in pairs or []:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise ValueError(f"--set: expected section.key=value, got {item!r}")
        key, raw = item.split("=", 1)
        section, name = key.split(".", 1)
        if section not in data or name not in data[section]:
            raise ValueError(f"--set: unknown setting {key!r}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        data[section][name] = value
    return InterCMDMConfig.from_dict(data)


def load_config(preset: str, path: str | None, overrides: list[str]) -> InterCMDMConfig:
    if path:
        try:
            cfg = InterCMDMConfig.load(path)
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"--config: cannot read {path} ({exc})") from None
    else:
        cfg = InterCMDMConfig.preset(preset)
    return apply_overrides(cfg, overrides)


# ----------------------------------------------------------------------------- data


@dataclass
class Example:
    features: np.ndarray          # [2, F, 262] (or [F, 262] for VAE-only single clips)
    caption: str
    forced_kind: str | None = None  # "independent" for two unrelated single clips
    name: str = ""
    caption1: str | None = None   # person 1's own caption (None: the shared one)
    caption2: str | None = None   # person 2's own caption
    group: str = ""               # data source, for balancing ("pairs", "salsa", "independent", ...)
    leader: int | None = None     # 1: person 1 leads (not swapped under the leader-follower mask)


def _record_examples(r: dict, forced_kind: str | None = None, symmetric_own: bool = True) -> list:
    """One Example per phrasing of a CMU record's caption; per-person captions cycle along. Without
    `symmetric_own`, per-person captions that are the same for both people are left out (the shared
    caption then serves both, as for a record without per-person captions)."""
    shared = r.get("captions") or [r["caption"]]
    c1, c2 = r.get("captions1"), r.get("captions2")
    if not symmetric_own and c1 and c2 and list(c1) == list(c2):
        c1 = c2 = None
    return [Example(r["features"], cap, forced_kind, r["name"],
                    c1[i % len(c1)] if c1 else None, c2[i % len(c2)] if c2 else None,
                    r.get("group", ""), r.get("leader"))
            for i, cap in enumerate(shared)]


def _bone_scales(rng: np.random.Generator, spread: float) -> dict:
    return {part: float(rng.uniform(1.0 - spread, 1.0 + spread)) for part in ("legs", "arms", "torso")}


def load_examples(specs: list[str], *, holdout: set[str] = frozenset(), independent_pairs: int = 0,
                  seed: int = 0, seq_frames: int = 300, smplx_model: str | None = None,
                  bone_aug: float = 0.0, symmetric_own_captions: bool = False, side_walk_pairs: int = 0):
    """Parse `--data` specs into (pairs, singles) lists of Example. Held-out names are dropped.

    CMU: the real pairs and the salsa trials (one Example per phrasing of the caption, with the
    per-person captions), the single clips of every single folder, and `independent_pairs` pairs of
    two unrelated single clips. The pairs' per-person captions that are the same for both people (the
    symmetric pairs) are used only with `symmetric_own_captions` (`train.symmetric_own_captions`).
    `side_walk_pairs` > 0 adds that many pairs composed of two straight single walks side by side
    (`data.cmu.side_walk_pairs`, `train.side_walk_pairs`). `bone_aug` > 0 adds, for every CMU person,
    one copy loaded with its legs, arms and torso scaled by factors drawn within 1 +- bone_aug
    (`bvh.scaled_skeleton`), as extra single-person sequences (for the VAE)."""
    pairs, singles = [], []
    for spec in specs:
        if ":" not in spec:
            raise ValueError(f"--data: expected KIND:PATH (cmu, interhuman, interx), got {spec!r}")
        kind, path = spec.split(":", 1)
        if kind == "cmu":
            from .data.cmu import independent_pairs as make_indep
            from .data.cmu import load_cmu_pairs, load_cmu_salsa, load_cmu_singles, side_walk_pairs as make_walks
            for r in load_cmu_pairs(path) + load_cmu_salsa(path):
                if r["name"] not in holdout:
                    pairs += _record_examples(r, symmetric_own=symmetric_own_captions)
            single_recs = [r for r in load_cmu_singles(path) if r["name"] not in holdout]
            singles += [Example(r["features"], r["caption"], None, r["name"], group=r.get("group", ""))
                        for r in single_recs]
            if bone_aug > 0:
                rng = np.random.default_rng(seed + 7)
                for r in load_cmu_salsa(path, bone_scales=lambda: _bone_scales(rng, bone_aug)):
                    if r["name"] not in holdout:
                        singles += [Example(f, r["caption"], None, r["name"] + ":bones", group="bones")
                                    for f in r["features"]]
                for r in load_cmu_singles(path, bone_scales=lambda: _bone_scales(rng, bone_aug)):
                    if r["name"] not in holdout:
                        singles.append(Example(r["features"], r["caption"], None, r["name"] + ":bones",
                                               group="bones"))
            if side_walk_pairs:
                for r in make_walks(single_recs, seed + 11, side_walk_pairs, max_frames=seq_frames + 1):
                    pairs += _record_examples(r)
            if independent_pairs and len(single_recs) >= 2:
                for r in make_indep(single_recs, seed, independent_pairs, max_frames=seq_frames + 1):
                    pairs += _record_examples(r, "independent")
        elif kind == "interhuman":
            from .data.interhuman import InterHumanDataset
            ds = InterHumanDataset(path, split="train", seq_frames=seq_frames)
            pairs += [ex for seq in ds.sequences() for ex in _examples_from_sequence(seq)]
        elif kind == "interx":
            from .data.interx import InterXDataset
            ds = InterXDataset(path, split="train", seq_frames=seq_frames, smplx_model_path=smplx_model)
            pairs += [ex for seq in ds.sequences() for ex in _examples_from_sequence(seq)]
        else:
            raise ValueError(f"--data: unknown dataset kind {kind!r}; use cmu, interhuman or interx")
    return pairs, singles


def _examples_from_sequence(seq) -> list[Example]:
    """One Example per caption of a loaded InterHuman / Inter-X sequence (they share the features)."""
    f = np.asarray(seq.features, np.float32)
    return [Example(f, str(c), None, str(seq.id)) for c in (seq.captions or [""])]


def vae_feature_weights(cfg: InterCMDMConfig) -> torch.Tensor:
    """Per-feature weights `[in_dim]` of the VAE's reconstruction term: 1, the 66 positions
    `train.vae_pos_weight`, and the root's 3 positions `train.vae_root_weight` when that is > 0."""
    tc = cfg.train
    if tc.vae_pos_weight < 0 or tc.vae_root_weight < 0:
        raise ValueError("train.vae_pos_weight and train.vae_root_weight must not be negative")
    w = torch.ones(cfg.vae.in_dim)
    w[POS] = tc.vae_pos_weight
    if tc.vae_root_weight > 0:
        w[0:3] = tc.vae_root_weight
    return w


def draw_turns(n: int, tc, gen: torch.Generator):
    """`n` random turns and ground moves for `turn_features`, as `TrainConfig` asks: yaw `[n]` uniform in
    [0, 2 pi) (zeros without `vae_turn_aug`) and shift `[n, 2]` uniform over a disc of radius
    `vae_shift_aug` metres."""
    u = torch.rand(n, 3, generator=gen)
    yaw = u[:, 0] * (2 * math.pi) if tc.vae_turn_aug else torch.zeros(n)
    r = tc.vae_shift_aug * u[:, 1].sqrt()
    a = u[:, 2] * (2 * math.pi)
    return yaw, torch.stack([r * a.cos(), r * a.sin()], -1)


def vae_windows(seqs: list[np.ndarray], clip: int, stride: int):
    """Per-person feature sequences [F, 262] -> windows [N, clip, 262] and masks [N, clip]
    (short sequences are edge-padded and masked)."""
    xs, ms = [], []
    for f in seqs:
        n = len(f)
        if n < clip:
            pad = np.concatenate([f, np.repeat(f[-1:], clip - n, 0)], 0)
            xs.append(pad)
            ms.append(np.arange(clip) < n)
            continue
        for s in range(0, n - clip + 1, stride):
            xs.append(f[s:s + clip])
            ms.append(np.ones(clip, bool))
    return torch.as_tensor(np.stack(xs), dtype=torch.float32), torch.as_tensor(np.stack(ms))


# ----------------------------------------------------------------------------- distributed


class Dist:
    def __init__(self, device: str):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.enabled = self.world > 1
        if self.enabled and not dist.is_initialized():
            dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
        if self.enabled and device.startswith("cuda"):
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))

    @property
    def main(self) -> bool:
        return self.rank == 0

    def local_slice(self, n: int) -> slice:
        if n % self.world:
            raise ValueError(f"batch size {n} must be divisible by the {self.world} processes")
        k = n // self.world
        return slice(self.rank * k, (self.rank + 1) * k)

    def all_sum(self, t: torch.Tensor) -> torch.Tensor:
        if self.enabled:
            t = t.clone()
            dist.all_reduce(t)
        return t

    def wrap(self, model):
        if not self.enabled:
            return model
        from torch.nn.parallel import DistributedDataParallel
        return DistributedDataParallel(model)

    def barrier(self):
        if self.enabled:
            dist.barrier()


# ----------------------------------------------------------------------------- trainer state


def _optimizer_tensors(opt: torch.optim.Optimizer):
    sd = opt.state_dict()
    tensors, meta = {}, {"param_groups": sd["param_groups"], "state": {}}
    for idx, st in sd["state"].items():
        meta["state"][str(idx)] = []
        for k, v in st.items():
            if torch.is_tensor(v):
                tensors[f"opt.{idx}.{k}"] = v
                meta["state"][str(idx)].append(k)
    return tensors, meta


def _load_optimizer(opt, tensors, meta):
    state = {int(i): {k: tensors[f"opt.{i}.{k}"] for k in keys} for i, keys in meta["state"].items()}
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})


def save_trainer(folder: Path, opt, gen: torch.Generator, step: int, extra: dict):
    from safetensors.torch import save_file
    tensors, meta = _optimizer_tensors(opt)
    tensors["rng"] = gen.get_state()
    tensors["torch_rng"] = torch.get_rng_state()      # the VAE's reparameterisation noise
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(folder / "trainer.safetensors"))
    (folder / "trainer.json").write_text(json.dumps({"step": step, "optimizer": meta, **extra}))


def load_trainer(folder: Path, opt, gen: torch.Generator) -> dict:
    from safetensors.torch import load_file
    f = folder / "trainer.safetensors"
    if not f.is_file():
        raise CheckpointError(f"{folder}: no trainer state to resume from (trainer.safetensors)")
    tensors = load_file(str(f))
    meta = json.loads((folder / "trainer.json").read_text())
    _load_optimizer(opt, tensors, meta["optimizer"])
    gen.set_state(tensors["rng"])
    if "torch_rng" in tensors:
        torch.set_rng_state(tensors["torch_rng"])
    return meta


def lr_at(step: int, total: int, base: float, milestones=(0.5, 0.75), warmup: int = 0) -> float:
    """Step decay x0.1 at each milestone fraction (the paper: twice), optional linear warm-up."""
    lr = base * (0.1 ** sum(step >= int(m * total) for m in milestones))
    if warmup and step < warmup:
        lr *= (step + 1) / warmup
    return lr


class RunLog:
    def __init__(self, out: Path, enabled: bool, resume: bool):
        self.enabled = enabled
        self.path = out / "log.jsonl"
        if enabled:
            out.mkdir(parents=True, exist_ok=True)
            if not resume and self.path.exists():
                self.path.unlink()

    def write(self, **row):
        if self.enabled:
            with open(self.path, "a") as f:
                f.write(json.dumps(row) + "\n")


def start_run(module: torch.nn.Module, prefix: str, lr: float, out: Path, dd: Dist, *, seed: int, resume: bool):
    """Optimizer, the run's generator, the first step and the log; with `resume`, everything restored
    from `<out>/last` (weights of `prefix`, optimizer, RNG, step)."""
    opt = torch.optim.AdamW([p for p in module.parameters() if p.requires_grad], lr=lr)
    gen = torch.Generator().manual_seed(seed)
    step = 0
    log = RunLog(out, dd.main, resume)
    if resume:
        _, tensors, _, folder = load_checkpoint(out / "last")
        load_module_state(module, tensors, prefix, folder)
        step = load_trainer(folder, opt, gen)["step"]
    return opt, gen, step, log


# ----------------------------------------------------------------------------- VAE


def train_vae(cfg: InterCMDMConfig, seqs: list[np.ndarray], out: Path, *, steps: int, device: str = "cpu",
              seed: int = 0, resume: bool = False, ckpt_every: int = 500, log_every: int = 10,
              progress: bool = True, mirror: bool = True, stop_after: int | None = None,
              init: str | None = None) -> dict:
    """Train the VAE on per-person feature sequences; returns the final losses. Writes <out>/final."""
    from tqdm import tqdm
    tc = cfg.train
    dd = Dist(device)
    torch.manual_seed(seed)
    if mirror:
        seqs = list(seqs) + [mirror_features(s).astype(np.float32) for s in seqs]
    vae = TemporalVAE(cfg.vae)
    augment = tc.vae_turn_aug or tc.vae_shift_aug > 0
    init_extra = {}
    if init:   # start from another VAE checkpoint's weights, its normaliser included (fine-tuning); the
        # optimizer starts fresh
        _, itensors, init_extra, ifolder = load_checkpoint(init)
        load_module_state(vae, itensors, "vae", ifolder)
    elif tc.vae_decoder_only:
        raise ValueError("train.vae_decoder_only: needs --init, the VAE whose encoder (and latents) to keep")
    else:
        if augment:   # statistics of the data as the VAE sees it: 8 random turns/moves of every sequence
            gfit = torch.Generator().manual_seed(seed + 1)
            fit_seqs = []
            for s in seqs:
                yaw, shift = draw_turns(8, tc, gfit)
                fit_seqs += [turn_features(s, float(yaw[k]), shift[k].numpy()) for k in range(8)]
        else:
            fit_seqs = seqs
        vae.set_normalizer(FeatureNormalizer.fit(fit_seqs, root_relative=cfg.vae.root_relative))
    x_all, m_all = vae_windows(seqs, tc.vae_clip_frames, tc.vae_clip_stride)
    # the weights of `TemporalVAE.body_terms`, by the name of the term
    body_weights = {k: getattr(tc, f"vae_{k}_weight") for k in ("bone", "acc", "joint", "floor", "foot", "travel", "sway")}
    for name, value in [*((f"vae_{k}_weight", w) for k, w in body_weights.items()),
                        ("vae_latent_noise", tc.vae_latent_noise), ("vae_warmup_steps", tc.vae_warmup_steps)]:
        if value < 0:
            raise ValueError(f"train.{name} must not be negative")
    vae = vae.to(device)
    weights = vae_feature_weights(cfg).to(device)
    noise = 0.0
    if tc.vae_decoder_only:   # the encoder (and the normaliser) stay as --init made them
        vae.encoder.requires_grad_(False)
        keep_scale = float(init_extra.get("latent_scale") or latent_scale(vae, seqs, device))
        noise = tc.vae_latent_noise * keep_scale
        model = dd.wrap(_DecodeOnly(vae))
    elif tc.vae_latent_noise > 0:
        raise ValueError("train.vae_latent_noise: only with train.vae_decoder_only (the decoder's robustness "
                         "to the latents the DiT makes)")
    else:
        model = dd.wrap(vae)
    opt, gen, step, log = start_run(vae, "vae", tc.vae_lr, out, dd, seed=seed, resume=resume)
    batch = min(tc.vae_batch_size, len(x_all))
    batch -= batch % dd.world
    sl = dd.local_slice(batch)
    bar = tqdm(total=steps, initial=step, desc="train-vae", disable=not (progress and dd.main), dynamic_ncols=True)
    t0, last = time.time(), {}
    while step < min(steps, stop_after or steps):
        idx = torch.randint(0, len(x_all), (batch,), generator=gen)
        xb = x_all[idx]
        if augment:   # drawn for the global batch, so every DDP rank sees its part of the same batch
            yaw, shift = draw_turns(batch, tc, gen)
            xb = turn_features(xb, yaw, shift)
        x = vae.normalizer.normalize(xb[sl].to(device))
        mask = m_all[idx[sl]].to(device)
        for g in opt.param_groups:
            g["lr"] = lr_at(step, steps, tc.vae_lr, tc.lr_milestones, warmup=tc.vae_warmup_steps)
        recon, mu, logvar = model(x, noise) if tc.vae_decoder_only else model(x)
        terms = vae.loss_terms(x, recon, mu, logvar, mask=mask, feature_weights=weights,
                               vel_weight=tc.vae_vel_weight)
        if any(w > 0 for w in body_weights.values()):
            body = vae.body_terms(x, recon, mask)
            terms.update(body)
            terms["loss"] = terms["loss"] + sum(w * body[k] for k, w in body_weights.items())
        loss = terms["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_([p for p in vae.parameters() if p.requires_grad], tc.grad_clip)
        opt.step()
        step += 1
        last = {k: float(v.detach()) for k, v in terms.items()}
        bar.set_postfix(loss=f"{last['loss']:.4f}")
        bar.update(1)
        if step % log_every == 0 or step == steps:
            log.write(step=step, lr=opt.param_groups[0]["lr"], time=round(time.time() - t0, 2), **last)
        if dd.main and (step % ckpt_every == 0 or step == steps):
            folder = save_checkpoint(out / "last", cfg, prefixed(vae, "vae"), {"kind": "vae", "step": step})
            save_trainer(folder, opt, gen, step, {})
    bar.close()
    if dd.main and step == steps:
        scale = keep_scale if tc.vae_decoder_only else latent_scale(vae, seqs, device)
        save_checkpoint(out / "final", cfg, prefixed(vae, "vae"),
                        {"kind": "vae", "step": step, "latent_scale": scale, "final_losses": last})
    dd.barrier()
    return last


class _DecodeOnly(torch.nn.Module):
    """The VAE's forward for decoder-only fine-tuning: the (frozen) encoder without gradients, then
    the decoder on `mu + noise * N(0, 1)` (the posterior sample, as in training, plus extra noise:
    the DiT's latents are never exactly the encoder's)."""

    def __init__(self, vae: TemporalVAE):
        super().__init__()
        self.vae = vae

    def forward(self, x, noise: float = 0.0):
        with torch.no_grad():
            mu, logvar = self.vae.encode(x)
            z = self.vae.reparameterize(mu, logvar)
            if noise > 0:
                z = z + noise * torch.randn_like(z)
        return self.vae.decode(z), mu, logvar


@torch.no_grad()
def latent_scale(vae: TemporalVAE, seqs: list[np.ndarray], device: str) -> float:
    """Std of the VAE means over the data: the DiT works on mu / scale (unit variance)."""
    vals = []
    for f in seqs:
        n = len(f) - len(f) % FRAMES_PER_LATENT
        if n < FRAMES_PER_LATENT:
            continue
        x = vae.normalizer.normalize(torch.as_tensor(f[:n], dtype=torch.float32, device=device))
        vals.append(vae.encode(x[None])[0][0])
    return float(torch.cat(vals).std()) if vals else 1.0


# ----------------------------------------------------------------------------- DiT


def partner_side(crop: np.ndarray) -> float:
    """Where person 2 stands beside person 1 at the first frame of `crop` ([2, F, 262] features): the
    offset of person 2's pelvis along person 1's left (metres; > 0: on person 1's left, < 0: right)."""
    j = np.asarray(crop[:, 0, POS], dtype=np.float64).reshape(2, 22, 3)
    f = facing_direction(j[0])
    d = j[1, 0] - j[0, 0]
    return float(d[0] * f[2] - d[2] * f[0])        # a body whose left is at +X faces +Z


def side_canonical(crop: np.ndarray) -> np.ndarray:
    """`crop` with person 2 on person 1's left at its first frame: the mirror image where it was on the
    right (`train.canonical_side`). Mirroring is a symmetry of the data, so this loses nothing; what it
    removes is the choice of side, which the first block of a take must otherwise make from noise."""
    return mirror_features(crop).astype(crop.dtype) if partner_side(crop) < 0 else crop


@torch.no_grad()
def encode_examples(vae: TemporalVAE, examples: list[Example], scale: float, seq_frames: int,
                    block_frames: int, device: str, *, yaws: int = 1, mirror: bool = False, seed: int = 0,
                    canonical_side: bool = False):
    """VAE-encode every example (and its augmented copies) once: latents [N, 2, T', d_z] (DiT space),
    token masks [N, T'] (False = padding), captions, forced kinds, the Example of each latent, and the
    latents of the swapped pair (person 2 as person 1), or None.

    canonical_side (`train.canonical_side`): every crop is put with person 2 on person 1's left at its
    first frame (`side_canonical`), and so is its swapped pair, which the loss then uses instead of
    flipping the latents (a swap of a side-by-side pair changes the side). Mirrored copies are then
    the same crops again, so `mirror` adds nothing and is skipped."""
    rng = np.random.default_rng(seed)
    frames = (seq_frames // block_frames) * block_frames
    lats, masks, caps, kinds, meta, swapped = [], [], [], [], [], []

    def encode(crop):
        x = vae.normalizer.normalize(torch.as_tensor(np.ascontiguousarray(crop), dtype=torch.float32, device=device))
        return (vae.encode(x)[0] / scale).cpu()
    for ex in examples:
        variants = [ex.features]
        if mirror and not canonical_side:
            variants.append(mirror_features(ex.features).astype(np.float32))
        aug = []
        for v in variants:
            aug.append(v)
            aug += [turn_features(v, float(rng.uniform(-np.pi, np.pi))) for _ in range(yaws - 1)]
        for f in aug:
            n = f.shape[1]
            starts = [0] if n <= frames else list(range(0, n - frames + 1, max(block_frames, (n - frames) // 3 or 1)))
            for s in starts:
                crop = f[:, s:s + frames]
                valid = crop.shape[1]
                if valid < frames:
                    crop = np.concatenate([crop, np.repeat(crop[:, -1:], frames - valid, 1)], 1)
                if canonical_side:
                    lats.append(encode(side_canonical(crop)))
                    swapped.append(encode(side_canonical(crop[::-1])))
                else:
                    lats.append(encode(crop))
                tm = torch.zeros(frames // FRAMES_PER_LATENT, dtype=torch.bool)
                tm[: math.ceil(valid / FRAMES_PER_LATENT)] = True
                masks.append(tm)
                caps.append(ex.caption)
                kinds.append(ex.forced_kind)
                meta.append(ex)
    return (torch.stack(lats), torch.stack(masks), caps, kinds, meta,
            torch.stack(swapped) if canonical_side else None)


def decode_implied(vae: TemporalVAE, info: dict, scale: float, block_size: int) -> tuple:
    """Both people's joints of the clean latents a training step's prediction implies, and of the truth.

    From `blockwise_fm_loss(..., return_info=True)`'s `info`: `z0_hat = z_t - t * v_hat` (per block
    level t) and the true `z0` are decoded by the (frozen) VAE into joints `[b, 2, F, 22, 3]` (metres,
    both people in one canonical frame); the prediction's keep their graph (gradients reach the DiT
    only), the truth's do not. Also returns every frame's noise level `[b, F]`. The terms below share
    one decode."""
    z0, zt, pred, lv = info["z0"], info["zt"], info["pred"], info["levels_used"]
    if lv.dim() == 2:
        lv = lv[:, None, :].expand(-1, 2, -1)
    t = lv.repeat_interleave(block_size, dim=2)[..., None]               # [b, 2, T', 1]
    z_hat = zt - t * pred
    b, _, tl, _ = z0.shape
    frames = FRAMES_PER_LATENT * tl

    def joints(z):
        f = vae.normalizer.denormalize(vae.decode(z * scale))           # [b, 2, F, 262]
        return f[..., POS].reshape(b, 2, frames, 22, 3)
    jh = joints(z_hat)
    with torch.no_grad():
        jr = joints(z0)
    return jh, jr, lv[:, 0].repeat_interleave(block_size * FRAMES_PER_LATENT, dim=1)


def _frame_weights(levels: torch.Tensor, max_level: float, token_mask: torch.Tensor | None) -> torch.Tensor:
    """`(1 - t / max_level)^2` per frame (0 above `max_level`), 0 on padded frames: `[b, F]`."""
    w = (1 - levels / max_level).clamp_min(0).pow(2)
    if token_mask is not None:
        w = w * token_mask.to(w.dtype).repeat_interleave(FRAMES_PER_LATENT, dim=1)
    return w


def torso_intrusion(vae: TemporalVAE, info: dict, scale: float, block_size: int,
                    token_mask: torch.Tensor | None = None, near: float = TORSO_NEAR_M,
                    max_level: float = 1.0, decoded: tuple | None = None) -> torch.Tensor:
    """The torso-intrusion term of a training step (`train.intrusion_weight`), in cm².

    On the joints of `decode_implied` (pass them as `decoded` to share one decode): for every joint j
    of one person and every torso joint k (0, 3, 6, 9, 12) of the other, with distances `d_hat`
    (prediction) and `d` (truth): `relu(min(d, near) - d_hat)²`, summed over j, k and both people,
    averaged over real frames with weight `(1 - t / max_level)²` (0 above `max_level`). So a joint may
    come no closer to the other's torso than it does in the truth, nor than `near` (0.10 m, the
    `joint_in_torso` statistic); the truth itself costs nothing, and nearly-clean predictions, whose
    decoded bodies are sharp, count most (at high noise the prediction is a blurred mean of where the
    other may be, which the term must not push around: with `max_level` 1 and weight 0.1 the velocity
    loss rose from 0.25 to 0.35 in 200 steps).
    """
    jh, jr, lv = decoded if decoded is not None else decode_implied(vae, info, scale, block_size)
    tj = list(TORSO_JOINTS)
    total = jh.new_zeros(jh.shape[0], jh.shape[2])
    for p in (0, 1):
        dh = ((jh[:, p, :, :, None] - jh[:, 1 - p, :, None, tj]).pow(2).sum(-1) + 1e-8).sqrt()   # [b, F, 22, 5]
        dr = (jr[:, p, :, :, None] - jr[:, 1 - p, :, None, tj]).norm(dim=-1)
        total = total + (100.0 * (dr.clamp(max=near) - dh).clamp_min(0)).pow(2).sum((-1, -2))
    w = _frame_weights(lv, max_level, token_mask)
    return (total * w).sum() / w.sum().clamp_min(1e-6)


def pair_distance_term(vae: TemporalVAE, info: dict, scale: float, block_size: int,
                       token_mask: torch.Tensor | None = None, far: float = 1.0,
                       max_level: float = 1.0, decoded: tuple | None = None) -> torch.Tensor:
    """The pair-distance term of a training step (`train.distance_weight`), in cm² per joint pair.

    InterGen's joint-distance-map loss on the joints of `decode_implied`: for every joint of person 1
    and every joint of person 2 (22 x 22 pairs) whose distance in the truth is below `far` (1 m), the
    squared difference between the prediction's distance and the truth's, averaged over those pairs
    with the frame weights of `torso_intrusion`. It is two-sided: it asks the two bodies to be as close
    as the truth, no closer (bodies inside each other) and no farther (a couple that should hold hands),
    where the one-sided intrusion term alone, made strong, keeps people apart that belong together.
    """
    jh, jr, lv = decoded if decoded is not None else decode_implied(vae, info, scale, block_size)
    def dist(j):                                      # [b, F, 22, 22]; the epsilon keeps the gradient finite
        return ((j[:, 0, :, :, None] - j[:, 1, :, None, :]).pow(2).sum(-1) + 1e-8).sqrt()
    dh, dr = dist(jh), dist(jr)
    near = (dr < far).to(dh.dtype)
    err = (100.0 * (dh - dr)).pow(2) * near
    w = _frame_weights(lv, max_level, token_mask)
    return (err.sum((-1, -2)) * w).sum() / (near.sum((-1, -2)) * w).sum().clamp_min(1e-6)


def pelvis_sway_term(vae: TemporalVAE, info: dict, scale: float, block_size: int,
                     token_mask: torch.Tensor | None = None, max_level: float = 1.0,
                     decoded: tuple | None = None) -> torch.Tensor:
    """The sway term of a training step (`train.sway_weight`), in (cm per frame²)².

    On the joints of `decode_implied`: each person's pelvis ground-path error (prediction minus truth,
    x and z of joint 0) through `model.vae.sway_error` (smoothed by a Gaussian of `SWAY_SIGMA_FRAMES`,
    differenced twice: `eval physics`' `pelvis_sway_m_s2` as an error), averaged over both people and
    the stencils, each weighted by the smallest frame weight of `torso_intrusion` inside it (so padded
    frames and noisy blocks count for nothing). A DiT whose bodies rock or wander on the ground where
    the data stands pays it."""
    jh, jr, lv = decoded if decoded is not None else decode_implied(vae, info, scale, block_size)
    err, r = sway_error(100.0 * (jh[..., 0, ::2] - jr[..., 0, ::2]))                 # [b, 2, F - 2 - 2r]
    if err.shape[-1] == 0:
        return jh.new_zeros(())
    w = _frame_weights(lv, max_level, token_mask).unfold(-1, 2 * r + 3, 1).amin(-1)   # [b, F - 2 - 2r]
    return (err * w[:, None]).sum() / (2.0 * w.sum()).clamp_min(1e-6)


def source_weights(sources: list, pairs_weight: float = 1.0) -> torch.Tensor:
    """Sampling weights of the real pool's examples, one per entry of `sources` (each example's data
    source, `Example.group`): every source weighs the same in all, whatever its length (salsa's 13 trials
    against the 5 CMU pairs), and the source "pairs" `pairs_weight` times as much (`train.pairs_weight`).
    Float64, summing to the sum of the sources' weights."""
    counts = {g: sources.count(g) for g in set(sources)}
    return torch.tensor([(pairs_weight if g == "pairs" else 1.0) / counts[g] for g in sources], dtype=torch.float64)


def train_dit(cfg: InterCMDMConfig, vae_ckpt: str | None, examples: list[Example], out: Path, *, steps: int,
              device: str = "cpu", seed: int = 0, resume: bool = False, ckpt_every: int = 500,
              log_every: int = 10, progress: bool = True, yaws: int = 1, mirror: bool = False,
              text_encoder=None, vae: TemporalVAE | None = None, scale: float | None = None,
              independent_fraction: float | None = None, stop_after: int | None = None,
              init: str | None = None) -> dict:
    """Train the DS-Causal-DiT on VAE latents of `examples`. Writes <out>/final (a full checkpoint)."""
    from tqdm import tqdm

    from .model.text import build_text_encoder
    tc = cfg.train
    dd = Dist(device)
    torch.manual_seed(seed)
    if vae is None:
        vcfg, vtensors, vextra, vfolder = load_checkpoint(vae_ckpt)
        if vcfg.vae != cfg.vae:
            raise CheckpointError(f"{vfolder}: its VAE config differs from the DiT run's vae section")
        vae = TemporalVAE(cfg.vae)
        load_module_state(vae, vtensors, "vae", vfolder)
        scale = float(vextra.get("latent_scale", 1.0))
    vae = vae.to(device).eval().requires_grad_(False)
    scale = 1.0 if scale is None else scale
    if tc.intrusion_weight < 0:
        raise ValueError(f"train.intrusion_weight must not be negative, got {tc.intrusion_weight}")
    if not 0 < tc.intrusion_max_level <= 1:
        raise ValueError(f"train.intrusion_max_level must be in (0, 1], got {tc.intrusion_max_level}")
    if not tc.pairs_weight > 0:
        raise ValueError(f"train.pairs_weight must be positive, got {tc.pairs_weight}")
    if tc.sway_weight < 0:
        raise ValueError(f"train.sway_weight must not be negative, got {tc.sway_weight}")
    if tc.distance_weight < 0:
        raise ValueError(f"train.distance_weight must not be negative, got {tc.distance_weight}")
    if not tc.distance_far > 0:
        raise ValueError(f"train.distance_far must be positive, got {tc.distance_far}")
    lat, tmask, caps, kinds, meta, lat_swapped = encode_examples(
        vae, examples, scale, tc.seq_frames, cfg.block_frames, device, yaws=yaws, mirror=mirror, seed=seed,
        canonical_side=tc.canonical_side)
    enc = text_encoder or build_text_encoder(cfg.text)
    # captions: the shared one, and each person's own (the shared one where the data says nothing)
    own1 = [ex.caption1 or c for ex, c in zip(meta, caps)]
    own2 = [ex.caption2 or c for ex, c in zip(meta, caps)]
    uniq = sorted(set(caps) | set(own1) | set(own2))
    tok, tmk = enc.encode(uniq)
    where = {c: i for i, c in enumerate(uniq)}
    cap_index = torch.tensor([where[c] for c in caps])
    own_index = torch.tensor([[where[a], where[b]] for a, b in zip(own1, own2)])
    has_own = torch.tensor([ex.caption1 is not None or ex.caption2 is not None for ex in meta])
    ordered = torch.tensor([ex.leader == 1 for ex in meta])
    groups = {"real": torch.tensor([i for i, k in enumerate(kinds) if k is None], dtype=torch.long),
              "independent": torch.tensor([i for i, k in enumerate(kinds) if k == "independent"], dtype=torch.long)}
    sources = [meta[int(i)].group for i in groups["real"]]
    real_weights = source_weights(sources, tc.pairs_weight)
    several_sources = len(set(sources)) > 1
    if independent_fraction is None:
        independent_fraction = len(groups["independent"]) / max(1, len(kinds))
    dit = DSCausalDiT(cfg.dit)
    if init:   # start from another full checkpoint's DiT weights (fine-tuning); the optimizer starts fresh
        _, itensors, _, ifolder = load_checkpoint(init)
        load_module_state(dit, itensors, "dit", ifolder)
    dit = dit.to(device)
    # the loss reads `model.cfg`; under DDP it calls the wrapper through a proxy that exposes it
    model = _DDPProxy(dd.wrap(dit), dit) if dd.enabled else dit
    opt, gen, step, log = start_run(dit, "dit", tc.lr, out, dd, seed=seed, resume=resume)
    batch = tc.batch_size - tc.batch_size % dd.world
    sl = dd.local_slice(batch)
    bar = tqdm(total=steps, initial=step, desc="train-dit", disable=not (progress and dd.main), dynamic_ncols=True)
    t0, last = time.time(), {}
    while step < min(steps, stop_after or steps):
        # the sampler of training examples: a step is either real pairs under the multi-task masks,
        # or (never mixed) two unrelated single clips under the independent mask only
        use_indep = len(groups["independent"]) > 0 and (
            len(groups["real"]) == 0 or float(torch.rand(1, generator=gen)) < independent_fraction)
        if use_indep:
            pool = groups["independent"]
            gidx = pool[torch.randint(0, len(pool), (batch,), generator=gen)]
        elif several_sources:
            gidx = groups["real"][torch.multinomial(real_weights, batch, replacement=True, generator=gen)]
        else:
            pool = groups["real"]
            gidx = pool[torch.randint(0, len(pool), (batch,), generator=gen)]
        # a caption per person for examples that have them, `own_caption_prob` of the time (else the
        # shared one); nothing is drawn for data without per-person captions
        per_person = has_own[gidx]
        if bool(per_person.any()):
            per_person &= torch.rand(batch, generator=gen) < tc.own_caption_prob
        idx = gidx[sl]
        z0 = lat[idx].to(device)
        ci = torch.where(per_person[sl, None], own_index[idx], cap_index[idx][:, None].expand(-1, 2))
        for g in opt.param_groups:
            g["lr"] = lr_at(step, steps, tc.lr, tc.lr_milestones, warmup=min(200, steps // 10))
        (total, count), info = blockwise_fm_loss(model, z0,
                                                 tok[ci].to(device), tmk[ci].to(device), gen, tc,
                                                 cond_dropout=cfg.dit.cond_dropout, token_mask=tmask[idx].to(device),
                                                 forced_kind="independent" if use_indep else None,
                                                 global_batch=batch, rank_slice=sl, reduction="sum",
                                                 ordered=ordered[idx].to(device), return_info=True,
                                                 z0_swapped=None if lat_swapped is None else lat_swapped[idx].to(device))
        n_all = dd.all_sum(count.detach())
        loss = total * dd.world / n_all
        intrusion = distance = sway = None
        if tc.intrusion_weight > 0 or tc.distance_weight > 0 or tc.sway_weight > 0:
            decoded = decode_implied(vae, info, scale, cfg.dit.block_size)
            if tc.intrusion_weight > 0:
                intrusion = torso_intrusion(vae, info, scale, cfg.dit.block_size, tmask[idx].to(device),
                                            max_level=tc.intrusion_max_level, decoded=decoded)
                loss = loss + tc.intrusion_weight * intrusion
            if tc.distance_weight > 0:
                distance = pair_distance_term(vae, info, scale, cfg.dit.block_size, tmask[idx].to(device),
                                              far=tc.distance_far, max_level=tc.intrusion_max_level,
                                              decoded=decoded)
                loss = loss + tc.distance_weight * distance
            if tc.sway_weight > 0:
                sway = pelvis_sway_term(vae, info, scale, cfg.dit.block_size, tmask[idx].to(device),
                                        max_level=tc.intrusion_max_level, decoded=decoded)
                loss = loss + tc.sway_weight * sway
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(dit.parameters(), tc.grad_clip)
        opt.step()
        step += 1
        mean = float(dd.all_sum(total.detach()) / n_all)
        last = {"loss": mean}
        if intrusion is not None:
            last["intrusion"] = float(intrusion.detach())
        if distance is not None:
            last["distance"] = float(distance.detach())
        if sway is not None:
            last["sway"] = float(sway.detach())
        bar.set_postfix(loss=f"{mean:.4f}")
        bar.update(1)
        if step % log_every == 0 or step == steps:
            log.write(step=step, lr=opt.param_groups[0]["lr"], time=round(time.time() - t0, 2),
                      independent=bool(use_indep), **last)
        if dd.main and (step % ckpt_every == 0 or step == steps):
            tensors = {**prefixed(vae, "vae"), **prefixed(dit, "dit")}
            folder = save_checkpoint(out / "last", cfg, tensors, {"kind": "full", "step": step, "latent_scale": scale})
            save_trainer(folder, opt, gen, step, {})
    bar.close()
    if dd.main and step == steps:
        save_checkpoint(out / "final", cfg, {**prefixed(vae, "vae"), **prefixed(dit, "dit")},
                        {"kind": "full", "step": step, "latent_scale": scale, "final_losses": last,
                         "examples": len(lat)})
    dd.barrier()
    return last


class _DDPProxy(torch.nn.Module):
    """Calls the DDP-wrapped module but exposes the inner model's `cfg` (the loss reads it)."""

    def __init__(self, ddp, inner):
        super().__init__()
        self.ddp = ddp
        self.cfg = inner.cfg

    def forward(self, *args, **kwargs):
        return self.ddp(*args, **kwargs)


# ----------------------------------------------------------------------------- CLI


def _common(p: argparse.ArgumentParser):
    p.add_argument("--data", action="append", required=True, help="KIND:PATH (cmu, interhuman, interx); repeatable")
    p.add_argument("--out", required=True, help="run folder (log.jsonl, last/, final/)")
    p.add_argument("--preset", default="base", choices=("base", "demo", "tiny"))
    p.add_argument("--config", default=None, help="JSON config file (InterCMDMConfig)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override a setting")
    p.add_argument("--steps", type=int, default=None, help="optimizer steps (default: from the epochs)")
    p.add_argument("--device", default="auto")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resume", action="store_true", help="continue from <out>/last bit for bit")
    p.add_argument("--stop-after", type=int, default=None, metavar="N",
                   help="stop after step N of the --steps schedule (the lr schedule stays that of --steps; "
                        "<out>/last holds step N when --ckpt-every divides it)")
    p.add_argument("--ckpt-every", type=int, default=500)
    p.add_argument("--log-every", type=int, default=10)
    p.add_argument("--holdout", default="", help="comma-separated example names to keep out of training")
    p.add_argument("--smplx-model", default=None, help="SMPL-X model folder (Inter-X)")


def _run_summary(out: Path, steps: int, stop_after: int | None, last: dict) -> dict:
    """The JSON line a training command prints at its end: the final checkpoint, or, for a run stopped
    early with --stop-after, the step it stopped at and `<out>/last` (no final/ is written then)."""
    if stop_after and stop_after < steps:          # as the training loops read it: 0 / None = no stop
        return {"stopped_at": stop_after, "last": str(out / "last"), "steps": steps, **last}
    return {"final": str(out / "final"), "steps": steps, **last}


def _steps_from_epochs(n_items: int, batch: int, epochs: int) -> int:
    return max(1, math.ceil(n_items / batch) * epochs)


@command("train-vae", "train the causal temporal motion VAE")
def cmd_train_vae(argv):
    p = argparse.ArgumentParser(prog="intercmdm train-vae")
    _common(p)
    p.add_argument("--init", default=None, help="start from this VAE checkpoint's weights")
    a = p.parse_args(argv)
    cfg = load_config(a.preset, a.config, a.set)
    holdout = {h for h in a.holdout.split(",") if h}
    pairs, singles = load_examples(a.data, holdout=holdout, smplx_model=a.smplx_model, seed=a.seed,
                                   bone_aug=cfg.train.vae_bone_aug)
    seqs = [f for ex in pairs for f in ex.features] + [ex.features for ex in singles]
    if not seqs:
        raise ValueError("--data: no training sequences found")
    n_windows = len(vae_windows(seqs, cfg.train.vae_clip_frames, cfg.train.vae_clip_stride)[0])
    steps = a.steps or _steps_from_epochs(n_windows, cfg.train.vae_batch_size, cfg.train.vae_epochs)
    last = train_vae(cfg, seqs, Path(a.out), steps=steps, device=resolve_device(a.device), seed=a.seed,
                     resume=a.resume, ckpt_every=a.ckpt_every, log_every=a.log_every, init=a.init,
                     stop_after=a.stop_after)
    print(json.dumps(_run_summary(Path(a.out), steps, a.stop_after, last)))
    return 0


@command("train-dit", "train the DS-Causal-DiT on VAE latents")
def cmd_train_dit(argv):
    p = argparse.ArgumentParser(prog="intercmdm train-dit")
    _common(p)
    p.add_argument("--vae", required=True, help="VAE checkpoint (the final/ folder of train-vae)")
    p.add_argument("--independent-pairs", type=int, default=0,
                   help="CMU: this many pairs of two unrelated single clips (independent mask only)")
    p.add_argument("--mirror", action="store_true", help="augment with left/right mirroring")
    p.add_argument("--yaws", type=int, default=1, help="augment with this many random vertical-axis turns")
    p.add_argument("--init", default=None, help="start from this full checkpoint's DiT weights")
    p.add_argument("--independent-fraction", type=float, default=None,
                   help="share of steps drawn from the independent-only pairs (default: their share of the data)")
    a = p.parse_args(argv)
    if a.independent_fraction is not None and not 0.0 <= a.independent_fraction <= 1.0:
        raise ValueError("--independent-fraction: must be between 0 and 1")
    cfg = load_config(a.preset, a.config, a.set)
    holdout = {h for h in a.holdout.split(",") if h}
    pairs, _ = load_examples(a.data, holdout=holdout, independent_pairs=a.independent_pairs, seed=a.seed,
                             seq_frames=cfg.train.seq_frames, smplx_model=a.smplx_model,
                             symmetric_own_captions=cfg.train.symmetric_own_captions,
                             side_walk_pairs=cfg.train.side_walk_pairs)
    if not pairs:
        raise ValueError("--data: no two-person training examples found")
    steps = a.steps or _steps_from_epochs(len(pairs), cfg.train.batch_size, cfg.train.epochs)
    last = train_dit(cfg, a.vae, pairs, Path(a.out), steps=steps, device=resolve_device(a.device), seed=a.seed,
                     resume=a.resume, ckpt_every=a.ckpt_every, log_every=a.log_every, yaws=a.yaws,
                     mirror=a.mirror, independent_fraction=a.independent_fraction, init=a.init,
                     stop_after=a.stop_after)
    print(json.dumps(_run_summary(Path(a.out), steps, a.stop_after, last)))
    return 0
