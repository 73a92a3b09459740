"""Block-wise flow-matching objective (section 3.4, eq. 5-7) with multi-task mask sampling.

Parameterisation (rectified flow, used everywhere in this project):
    z_t = (1 - t) z_0 + t eps,   t in [0, 1] (t = 1 is pure noise),   target velocity v = eps - z_0.
Every block b draws its own level t_b (both people share it); the DiT sees the per-block levels
and predicts v for every token at once, under a mask drawn 60/20/10/10 from
simultaneous / reactive / leader_follower / independent, with the reactor uniform in {1, 2} and
delta uniform in [delta_min, delta_max]. The two people are swapped at random, and the caption is
dropped with probability `cond_dropout` (classifier-free guidance).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .config import TrainConfig
from .masks import MASK_KINDS, build_mask


@dataclass
class MaskChoice:
    kind: str
    delta: int | None = None
    reactor: int = 2

    def build(self, num_blocks: int, block_size: int, device=None) -> torch.Tensor:
        return build_mask(self.kind, num_blocks, block_size, delta=self.delta, reactor=self.reactor,
                          device=device)


def sample_mask_choice(gen: torch.Generator, train: TrainConfig, forced_kind: str | None = None) -> MaskChoice:
    """Draw a mask kind with `train.mask_probs`, a reactor uniform in {1, 2} and delta uniform in
    [delta_min, delta_max]. `forced_kind` (e.g. "independent" for two unrelated single clips) skips
    the draw of the kind."""
    if forced_kind is not None:
        kind = forced_kind
    else:
        probs = torch.tensor(train.mask_probs, dtype=torch.float64)
        kind = MASK_KINDS[int(torch.multinomial(probs, 1, generator=gen))]
    reactor = int(torch.randint(1, 3, (1,), generator=gen))
    delta = int(torch.randint(train.delta_min, train.delta_max + 1, (1,), generator=gen))
    return MaskChoice(kind, delta if kind == "leader_follower" else None, reactor)


def noise_blocks(z0: torch.Tensor, levels: torch.Tensor, block_size: int, noise: torch.Tensor):
    """z0 [b, 2, T', d], levels [b, N_B] (shared) or [b, 2, N_B] -> z_t, target velocity."""
    if levels.dim() == 2:
        levels = levels[:, None, :].expand(-1, 2, -1)
    t = levels.repeat_interleave(block_size, dim=2)[..., None]
    return (1 - t) * z0 + t * noise, noise - z0


def blockwise_fm_loss(model, z0: torch.Tensor, text: torch.Tensor, text_mask: torch.Tensor,
                      gen: torch.Generator, train: TrainConfig, *, cond_dropout: float,
                      token_mask: torch.Tensor | None = None, forced_kind: str | None = None,
                      return_info: bool = False):
    """One training loss of the block-wise objective.

    z0: clean latents [b, 2, T', d_z] (T' a multiple of the block size); text [b, L, d_text];
    text_mask [b, L]; token_mask optional bool [b, T'] (False = padding, excluded from the loss).
    One mask is drawn for the whole batch (masks are [2T', 2T'], shared by the batch).
    Returns the mean squared velocity error (and a dict with what was drawn).
    """
    b, _, t, _ = z0.shape
    bs = model.cfg.block_size
    if t % bs:
        raise ValueError(f"z0: {t} latent steps is not a multiple of the block size {bs}")
    nb = t // bs
    dev = z0.device
    # random swap of the two people (per example)
    swap = torch.rand(b, generator=gen) < train.swap_prob
    if swap.any():
        z0 = torch.where(swap.to(dev)[:, None, None, None], z0.flip(1), z0)
    choice = sample_mask_choice(gen, train, forced_kind)
    mask = choice.build(nb, bs, device=dev)
    levels = torch.rand(b, nb, generator=gen).to(dev)
    noise = torch.randn(z0.shape, generator=gen).to(dev)
    zt, target = noise_blocks(z0, levels, bs, noise)
    drop = (torch.rand(b, generator=gen) < cond_dropout).to(dev)
    text_mask = text_mask & ~drop[:, None]
    pred = model(zt, levels, text, text_mask, mask)
    err = (pred - target).pow(2).mean(-1)          # [b, 2, T']
    if token_mask is not None:
        # token masks are per example and shared by both people, so the swap leaves them valid
        w = token_mask.to(err.dtype)[:, None, :].expand_as(err)
        loss = (err * w).sum() / w.sum().clamp_min(1.0)
    else:
        loss = err.mean()
    if return_info:
        return loss, {"mask": choice, "swap": swap, "levels": levels, "dropped": drop}
    return loss
