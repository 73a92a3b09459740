"""A/B of the VAE's position basis, trained from scratch at equal steps (an experiment for the model
card: docs/NOTES.md, ninth session).

    OMP_NUM_THREADS=1 python bench/vae_basis/basis_ab.py --basis absolute|trajectory|hybrid --steps 1000 --out FILE

- `absolute`: the 262-d features as the shipped VAE sees them (every joint's absolute position).
- `trajectory`: joints 1..21 (positions and velocities) relative to the root, the root's height as it
  is and its ground position as a per-frame step (`p[t] - p[t-1]`, 0 at a window's first frame), so
  the decoder integrates the trajectory and a take's start on the ground is given back from outside.
- `hybrid`: `trajectory` plus the root's absolute ground position (2 more features, 264 in all); the
  decoded ground trajectory is a complementary filter of the two, `r[t] = b (r[t-1] + step[t]) +
  (1 - b) abs[t]` (b = `--blend`, 0.9), so the steps carry the detail and the absolute positions
  pull the drift back; nothing is given from outside.
Both arms: the same data (every training person of `../shared/data/cmu`, mirrored, body-proportion
copies ±10 %), windows of 64 frames, per-dimension statistics of their own basis, `VAEConfig.demo()`,
the normalised reconstruction (positions x16) + 1e-4 KL + the metric joint term 0.002 (cm²), AdamW
2e-4 with x0.1 at 80 %, seed 0. Prints JSON: held-out MPJPE per item (the model card's held-out set,
each person on its own, started where the data starts) and on four training clips.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from intercmdm_core.config import VAEConfig  # noqa: E402
from intercmdm_core.model.vae import TemporalVAE  # noqa: E402
from intercmdm_core.motion.features import mirror_features  # noqa: E402
from intercmdm_core.train import load_examples, vae_windows  # noqa: E402
from intercmdm_core.data.cmu import DEMO_HOLDOUT as HOLDOUT  # noqa: E402

TRAIN_PROBES = ["18_01+19_01", "60_10+61_10", "002_08", "007_02"]


BLEND = 0.9


def to_basis(f: torch.Tensor, basis: str) -> tuple[torch.Tensor, torch.Tensor]:
    """[N, T, 262] features -> (the basis [N, T, 262 or 264], the ground start [N, 2] it needs back)."""
    start = f[:, 0, [0, 2]].clone()
    if basis == "absolute":
        return f, start
    n, t = f.shape[:2]
    pos = f[..., :66].reshape(n, t, 22, 3)
    vel = f[..., 66:132].reshape(n, t, 22, 3)
    root = pos[:, :, 0]
    step = torch.zeros(n, t, 2, dtype=f.dtype)
    step[:, 1:] = root[:, 1:, [0, 2]] - root[:, :-1, [0, 2]]
    rel = (pos[:, :, 1:] - pos[:, :, :1]).reshape(n, t, 63)
    vrel = (vel[:, :, 1:] - vel[:, :, :1]).reshape(n, t, 63)
    g = torch.cat([root[..., 1:2], step, rel, vel[:, :, 0], vrel, f[..., 132:]], -1)
    if basis == "hybrid":
        g = torch.cat([g, root[..., [0, 2]]], -1)
    return g, start


def from_basis(g: torch.Tensor, start: torch.Tensor, basis: str) -> torch.Tensor:
    """The inverse of `to_basis`: positions [N, T, 22, 3] (what MPJPE and the joint term see)."""
    n, t = g.shape[:2]
    if basis == "absolute":
        return g[..., :66].reshape(n, t, 22, 3)
    if basis == "hybrid":                            # the complementary filter: no start from outside
        absolute, rows = g[..., 262:264], []
        r = absolute[:, 0]
        for k in range(t):
            r = absolute[:, 0] if k == 0 else BLEND * (r + g[:, k, 1:3]) + (1 - BLEND) * absolute[:, k]
            rows.append(r)
        xz = torch.stack(rows, 1)
    else:
        xz = start[:, None, :] + torch.cumsum(g[..., 1:3], 1)
    root = torch.stack([xz[..., 0], g[..., 0], xz[..., 1]], -1)                 # [N, T, 3]
    rel = g[..., 3:66].reshape(n, t, 21, 3) + root[:, :, None]
    return torch.cat([root[:, :, None], rel], 2)


def main() -> int:
    global BLEND
    p = argparse.ArgumentParser()
    p.add_argument("--basis", choices=("absolute", "trajectory", "hybrid"), required=True)
    p.add_argument("--blend", type=float, default=BLEND)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--data", default="cmu:../shared/data/cmu")
    p.add_argument("--out", default=None)
    a = p.parse_args()
    BLEND = a.blend
    torch.manual_seed(0)
    t0 = time.time()
    pairs, singles = load_examples([a.data], holdout=set(HOLDOUT), bone_aug=0.1)
    seqs = [f for ex in pairs for f in ex.features] + [ex.features for ex in singles]
    seqs = seqs + [mirror_features(s).astype(np.float32) for s in seqs]
    x_all, m_all = vae_windows(seqs, 64, 10)
    g_fit, _ = to_basis(x_all[torch.randperm(len(x_all))[:4000]], a.basis)
    dim = g_fit.shape[-1]
    mean = g_fit.reshape(-1, dim).mean(0)
    std = g_fit.reshape(-1, dim).std(0).clamp_min(1e-2)
    w = torch.ones(dim)
    w[0:66] = 16.0                                   # the positions' part of either basis
    w[262:] = 16.0                                   # (hybrid) the absolute ground position
    vae = TemporalVAE(VAEConfig(width=192, in_dim=dim))
    opt = torch.optim.AdamW(vae.parameters(), lr=2e-4)
    gen = torch.Generator().manual_seed(0)
    log = []
    for step in range(a.steps):
        for g in opt.param_groups:
            g["lr"] = 2e-4 * (0.1 if step >= 0.8 * a.steps else 1.0)
        idx = torch.randint(0, len(x_all), (64,), generator=gen)
        gb, start = to_basis(x_all[idx], a.basis)
        mask = m_all[idx]
        x = (gb - mean) / std
        mu, logvar = vae.encode(x)
        z = vae.reparameterize(mu, logvar)
        rec = vae.decode(z)
        mf = mask.float()[..., None]
        rec_t = (((rec - x) ** 2 * w).sum(-1, keepdim=True) / w.sum() * mf).sum() / mf.sum()
        kl = (-0.5 * (1 + logvar - mu ** 2 - logvar.exp())).mean()
        pr = from_basis(rec * std + mean, start, a.basis) * 100.0
        px = from_basis(gb, start, a.basis) * 100.0
        joint = (((pr - px) ** 2).sum(-1).mean(-1) * mask.float()).sum() / mask.float().sum()
        loss = rec_t + 1e-4 * kl + 0.002 * joint
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(vae.parameters(), 1.0)
        opt.step()
        if step % 50 == 0 or step == a.steps - 1:
            log.append({"step": step, "rec": float(rec_t), "joint_cm2": float(joint), "time": round(time.time() - t0)})
            print(json.dumps(log[-1]), file=sys.stderr, flush=True)
    vae.eval()
    from intercmdm_core.data import cmu
    root = Path(a.data.split(":", 1)[1])
    recs = {r["name"]: r for r in cmu.load_cmu_pairs(root) + cmu.load_cmu_salsa(root) + cmu.load_cmu_singles(root)}

    @torch.no_grad()
    def mpjpe(name):
        f = torch.as_tensor(np.asarray(recs[name]["features"]), dtype=torch.float32)
        f = f.reshape(-1, *f.shape[-2:])                                     # people as the batch
        n = f.shape[1]
        pad = (-n) % 4
        fp = torch.cat([f, f[:, -1:].repeat(1, pad, 1)], 1) if pad else f
        g, start = to_basis(fp, a.basis)
        mu, _ = vae.encode((g - mean) / std)
        dec = from_basis(vae.decode(mu) * std + mean, start, a.basis)[:, :n]
        ref = f[..., :66].reshape(f.shape[0], n, 22, 3)
        return float((dec - ref).norm(dim=-1).mean())

    held = {n: mpjpe(n) for n in HOLDOUT}
    probes = {n: mpjpe(n) for n in TRAIN_PROBES if n in recs}
    out = {"basis": a.basis, "blend": a.blend if a.basis == "hybrid" else None, "steps": a.steps, "held_out": held, "held_out_mean": float(np.mean(list(held.values()))),
           "training_probes": probes, "log": log, "wall_s": round(time.time() - t0)}
    print(json.dumps(out, indent=1))
    if a.out:
        Path(a.out).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
