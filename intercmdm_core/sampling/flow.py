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

from ..config import TrainConfig
from ..model.masks import MASK_KINDS, build_mask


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


def draw_randomness(gen: torch.Generator, batch: int, num_blocks: int, latent_shape, train: TrainConfig, *,
                    cond_dropout: float, forced_kind: str | None = None) -> dict:
    """Everything random in one training step, drawn for the whole (global) batch so that data-parallel
    ranks can each take their slice and agree with a single-process run: the mask (one per step),
    per-example swap and caption dropout, per-block levels and the noise."""
    swap = torch.rand(batch, generator=gen) < train.swap_prob
    choice = sample_mask_choice(gen, train, forced_kind)
    levels = torch.rand(batch, num_blocks, generator=gen)
    noise = torch.randn((batch, *latent_shape), generator=gen)
    drop = torch.rand(batch, generator=gen) < cond_dropout
    return {"mask": choice, "swap": swap, "levels": levels, "noise": noise, "dropped": drop}


def blockwise_fm_loss(model, z0: torch.Tensor, text: torch.Tensor, text_mask: torch.Tensor,
                      gen: torch.Generator, train: TrainConfig, *, cond_dropout: float,
                      token_mask: torch.Tensor | None = None, forced_kind: str | None = None,
                      return_info: bool = False, global_batch: int | None = None,
                      rank_slice: slice | None = None, reduction: str = "mean",
                      ordered: torch.Tensor | None = None, z0_swapped: torch.Tensor | None = None):
    """One training loss of the block-wise objective.

    z0: clean latents [b, 2, T', d_z] (T' a multiple of the block size); text [b, L, d_text] and
    text_mask [b, L] (one caption for both), or [b, 2, L, d_text] and [b, 2, L] (a caption per
    person, swapped along with the people); token_mask optional bool [b, T'] (False = padding,
    excluded from the loss); ordered optional bool [b]: examples whose person 1 is the real leader
    (salsa's lead), never swapped when the leader-follower mask is drawn; z0_swapped optional, like z0:
    the latents of each swapped pair (person 2 as person 1), used instead of `z0.flip(1)` where a swap
    is drawn (`train.canonical_side`: the swapped pair is mirrored to keep its side).
    One mask is drawn per step (masks are [2T', 2T'], shared by the batch). With `global_batch` and
    `rank_slice`, the randomness is drawn for the global batch and this call uses its slice (z0 and
    the rest are the local slice). reduction="mean" returns the mean squared velocity error;
    "sum" returns (sum, count) for an exact mean across ranks.
    """
    b, _, t, _ = z0.shape
    bs = model.cfg.block_size
    if t % bs:
        raise ValueError(f"z0: {t} latent steps is not a multiple of the block size {bs}")
    nb = t // bs
    dev = z0.device
    rand = draw_randomness(gen, global_batch or b, nb, z0.shape[1:], train, cond_dropout=cond_dropout,
                           forced_kind=forced_kind)
    if rank_slice is not None:
        rand = {k: (v[rank_slice] if torch.is_tensor(v) else v) for k, v in rand.items()}
    swap, levels = rand["swap"].to(dev), rand["levels"].to(dev)
    noise, drop = rand["noise"].to(dev), rand["dropped"].to(dev)
    if swap.shape[0] != b:
        raise ValueError(f"rank_slice: selects {swap.shape[0]} examples but z0 holds {b}")
    if ordered is not None and rand["mask"].kind == "leader_follower":
        swap = swap & ~ordered.to(dev)
    if z0_swapped is not None and z0_swapped.shape != z0.shape:
        raise ValueError(f"z0_swapped: shape {tuple(z0_swapped.shape)} differs from z0's {tuple(z0.shape)}")
    flipped = z0.flip(1) if z0_swapped is None else z0_swapped
    z0 = torch.where(swap[:, None, None, None], flipped, z0)          # random swap of the two people
    if text.dim() == 4:
        text = torch.where(swap[:, None, None, None], text.flip(1), text)
        text_mask = torch.where(swap[:, None, None], text_mask.flip(1), text_mask)
    mask = rand["mask"].build(nb, bs, device=dev)
    zt, target = noise_blocks(z0, levels, bs, noise)
    text_mask = text_mask & ~drop.view(-1, *([1] * (text_mask.dim() - 1)))
    pred = model(zt, levels, text, text_mask, mask)
    if return_info:   # what an extra term on the prediction needs (train.torso_intrusion)
        rand = {**rand, "z0": z0, "zt": zt, "pred": pred, "levels_used": levels}
    err = (pred - target).pow(2).mean(-1)          # [b, 2, T']
    if token_mask is not None:
        # token masks are per example and shared by both people, so the swap leaves them valid
        w = token_mask.to(err.dtype)[:, None, :].expand_as(err)
    else:
        w = torch.ones_like(err)
    total, count = (err * w).sum(), w.sum()
    if reduction == "sum":
        out = (total, count)
    else:
        out = total / count.clamp_min(1.0)
    if return_info:
        return out, rand
    return out
