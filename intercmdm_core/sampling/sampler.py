"""Block-wise flow-matching sampler with the pyramid schedule (section 3.4, supplement A.2).

One call of `sample_segment` generates the blocks of one caption segment after a clean context:

- every block takes exactly `steps` Euler updates along the flow from t = 1 (pure noise) to t = 0;
- block j of the segment starts `stagger` iterations after block j-1 (the paper: s = 2), so at any
  iteration a staircase of blocks is in flight, each at its own noise level k_b;
- the first block of a run starts from pure Gaussian noise (no ground-truth prefix);
- previous blocks (earlier segments, or finished blocks) are clean context at k = 0;
- classifier-free guidance: v = v_uncond + w (v_cond - v_uncond), both branches in one batch. The
  condition is the segment's text: one caption for both people ([1, L, d_text]) or a caption per
  person ([1, 2, L, d_text], `rollout.text_condition`); the unconditional branch drops the text of
  BOTH people at once (`uncond_text`), the condition that caption dropout in training removes, so
  per-person guidance costs no extra batch row;
- reaction mode: the observed person's latents are given, held clean (k = 0 for that person), and only
  the reactor is updated; the view then reaches ahead so that the reactor sees the observed future.

The view the model sees at each iteration is a window of at most `window_blocks` blocks (the trained
context, 25 blocks = 300 frames) ending at the front of the staircase (in reaction mode: reaching
ahead to fill the window), always including every block in flight. Blocks that have not started are
not fed, except as pure noise ahead of the front in reaction mode. The noise of block b is drawn from
a generator seeded by (seed, b), so it does not depend on how a run is split into calls.

The view's bottom `lo` (`view_bottom`): 0 while the view from block 0 fits in the window; past that,
with `window_hop` H = 1, the lowest bottom that keeps the view within `window_blocks` (it moves with
every block the front advances: a hard crop). With H > 1 it moves in hops of H blocks on a grid
anchored at the segment's start: at a segment's first block the view holds window - H + 1 blocks, it
grows with the front up to `window_blocks`, then `lo` hops by H. The view is never longer than the
window (the context ranges over window - H + 1 .. window blocks once the take is past it), the grid
depends only on absolute block positions (a take split into calls at segment boundaries is unchanged),
and a cached denoiser recomputes its context once per hop, at a segment start where it recomputes
anyway under the new caption (docs/ENGINE.md, "The window").
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from ..model.masks import build_mask, first_block_is_causal


class GenerationCancelled(RuntimeError):
    """Raised when `should_cancel()` returned True; blocks finished before that were delivered."""


class StartRejected(Exception):
    """Raised by a `sample_segment` probe to abandon the run (the draw selection, `start.py`)."""


@dataclass
class SegmentSpec:
    """What one segment asks of the sampler."""
    start_block: int            # absolute index of its first block
    num_blocks: int
    kind: str = "simultaneous"
    delta: int | None = None
    reactor: int = 2
    one_way: bool = False


def flow_schedule(steps: int, shift: float = 1.0) -> torch.Tensor:
    """Noise levels t_0 = 1 > t_1 > ... > t_steps = 0 ([steps + 1], float64 for exact bookkeeping)."""
    if steps < 1:
        raise ValueError(f"steps: must be >= 1, got {steps}")
    u = 1.0 - torch.arange(steps + 1, dtype=torch.float64) / steps
    return shift * u / (1.0 + (shift - 1.0) * u)


def block_noise(seed: int, block: int, shape, device=None, variant: int = 0) -> torch.Tensor:
    """The initial noise of absolute block `block`: [2, B, d_z], independent of the run's split.
    variant > 0: another draw for the same block (the candidate draws of a segment, `start.choose_draw`);
    variant 0 is the block's own noise."""
    key = (int(seed) * 1_000_003 + int(block) * 7_919) % (2 ** 63 - 1)
    if variant:
        key = (key + int(variant) * 2_654_435_761 * 104_729) % (2 ** 63 - 1)
    gen = torch.Generator().manual_seed(key)
    return torch.randn(shape, generator=gen).to(device)


def pyramid_iterations(num_blocks: int, steps: int, stagger: int) -> int:
    return (num_blocks - 1) * stagger + steps


def first_alone_applies(spec: "SegmentSpec", block_size: int, first_alone: bool, reaction: bool = False) -> bool:
    """Whether `sample_segment(first_alone=True)` runs the segment's first block alone: only where
    that is exact (`masks.first_block_is_causal`: the simultaneous and independent masks), outside
    reaction mode, and for a segment of more than one block."""
    return (bool(first_alone) and not reaction and spec.num_blocks > 1
            and first_block_is_causal(spec.kind, block_size, delta=spec.delta, reactor=spec.reactor,
                                      one_way=spec.one_way))


def segment_iterations(num_blocks: int, steps: int, stagger: int, first_alone: bool = False) -> int:
    """Iterations of a segment as `sample_segment` counts them (`on_step`): the pyramid's, plus the
    first block's own `steps` when it runs alone first (`first_alone_applies`)."""
    return pyramid_iterations(num_blocks, steps, stagger) + (steps if first_alone and num_blocks > 1 else 0)


def blocks_in_flight(g: int, num_blocks: int, steps: int, stagger: int) -> list[int]:
    """Relative blocks updated at iteration g (each has done g - j*stagger < steps updates)."""
    return [j for j in range(num_blocks) if 0 <= g - j * stagger < steps]


class Denoiser:
    """The model call of one iteration: velocity for a view, with CFG. The uncached reference; the
    cached engine (`engine.py`) provides the same interface."""

    def __init__(self, model, cond: tuple, uncond: tuple | None, cfg_scale: float):
        self.model = model
        self.cond, self.uncond, self.cfg_scale = cond, uncond, cfg_scale

    def __call__(self, z, k, mask, positions):
        if self.uncond is None or self.cfg_scale == 1.0:
            return self.model(z, k, *self.cond, mask, positions=positions)
        text = torch.cat([self.cond[0], self.uncond[0]], dim=0)
        text_mask = torch.cat([self.cond[1], self.uncond[1]], dim=0)
        out = self.model(torch.cat([z, z]), torch.cat([k, k]), text, text_mask, mask, positions=positions)
        v_c, v_u = out.chunk(2)
        return v_u + self.cfg_scale * (v_c - v_u)


def uncond_text(text: torch.Tensor, text_mask: torch.Tensor):
    """The dropped caption: the same shapes, nothing valid (the DiT's null token remains). For a
    caption per person (text [b, 2, L, d]) both people's captions are dropped together."""
    return torch.zeros_like(text), torch.zeros_like(text_mask, dtype=torch.bool)


def view_bottom(s0: int, low: int, hi: int, window_blocks: int, window_hop: int = 1) -> int:
    """The view's bottom block `lo` for a segment starting at absolute block s0, its lowest block in
    flight s0 + low and the view's top hi (see the module docstring). window_hop = 1: the hard crop,
    max(0, min(s0 + low, hi - window_blocks + 1))."""
    need = hi - window_blocks + 1            # the lowest bottom that keeps the view within the window
    if need <= 0:
        lo = 0
    else:                                    # the smallest point >= need of the grid s0 - window + m*H
        base = s0 - window_blocks
        lo = base + window_hop * -(-(need - base) // window_hop)
    return max(0, min(s0 + low, lo))


@torch.no_grad()
def sample_segment(denoiser: Callable, context: torch.Tensor, spec: SegmentSpec, *, block_size: int,
                   latent_dim: int, steps: int, stagger: int, window_blocks: int, seed: int,
                   shift: float = 1.0, observed: torch.Tensor | None = None, observed_person: int = 1,
                   on_block: Callable | None = None, on_step: Callable | None = None,
                   should_cancel: Callable | None = None, window_hop: int = 1,
                   variant: int = 0, probe: tuple[int, Callable] | None = None,
                   first_alone: bool = False) -> torch.Tensor:
    """Generate `spec.num_blocks` blocks after `context`.

    context: clean latents [2, start_block*B, d_z] of every earlier block (only the last
    `window_blocks` are ever read). observed: [N_total*B, d_z] latents of the observed person for the
    whole take (reaction mode), or None. Returns the new blocks' clean latents [2, n*B, d_z].
    on_block(abs_block, latents [2, B, d_z]) fires as each block becomes clean; on_step(done, total)
    after every iteration. window_hop: the view's bottom moves in hops of this many blocks
    (1 <= window_hop <= window_blocks; 1 = the hard crop; see `view_bottom`). variant: the noise
    variant of every block of the segment (`block_noise`; 0 = the blocks' own noise), the draw the
    selection chose (`start.choose_draw`).
    probe = (m, check): as each of the segment's first m blocks (min(m, n)) becomes clean, check(the
    clean latents so far [2, k*B, d_z], k = 1 .. m) runs before anything else. It raises
    `StartRejected` (or anything else) to abandon the run, returns True to pass it at once, or returns
    False to look at the next block; after the m-th block the run has passed. Until it has, on_block is
    held back, then fired for the blocks held in order, so a run that is abandoned delivers nothing.
    first_alone: where `first_alone_applies`, the first block's `steps` iterations run first, each in
    the view the pyramid would give it cut at the block's top, and the pyramid then replays its other
    blocks with the first block's recorded states: the same latents (to float rounding), the first
    block clean after `steps` narrow forwards instead of `steps` forwards over up to steps / stagger
    blocks, at the price of those `steps` forwards more in all (`segment_iterations`). Elsewhere it is
    ignored.
    """
    if stagger < 1:
        raise ValueError(f"stagger: must be >= 1, got {stagger}")
    if window_blocks < 1:
        raise ValueError(f"window_blocks: must be >= 1, got {window_blocks}")
    if not isinstance(window_hop, int) or not 1 <= window_hop <= window_blocks:
        raise ValueError(f"window_hop: must be a whole number from 1 to window_blocks ({window_blocks}), "
                         f"got {window_hop!r}")
    bs, n, s0 = block_size, spec.num_blocks, spec.start_block
    dev = context.device
    if context.shape[1] != s0 * bs:
        raise ValueError(f"context: holds {context.shape[1]} latent steps, expected {s0 * bs}")
    reaction = observed is not None
    obs_p = observed_person - 1
    total_obs_blocks = observed.shape[0] // bs if reaction else 0
    if reaction and total_obs_blocks < s0 + n:
        raise ValueError(f"observed: covers {total_obs_blocks} blocks, the timeline needs {s0 + n}")
    ts = flow_schedule(steps, shift)
    # a cached denoiser (engine.py) is told the segment's mask and, with every call, the blocks in flight
    begin = getattr(denoiser, "begin_segment", None)
    if begin is not None:
        begin(spec)
    prepare = getattr(denoiser, "prepare_levels", None)      # the engine's per-level tables, at once
    if prepare is not None:
        prepare(ts.float())
    x = [block_noise(seed, s0 + j, (2, bs, latent_dim), dev, variant=variant) for j in range(n)]
    if reaction:
        for j in range(n):
            x[j][obs_p] = observed[(s0 + j) * bs:(s0 + j + 1) * bs]
    done = [0] * n
    alone = first_alone_applies(spec, block_size, first_alone, reaction)
    pyramid = pyramid_iterations(n, steps, stagger)
    total = segment_iterations(n, steps, stagger, alone)
    history: list[torch.Tensor] = []   # the first block's state before each of its updates (alone)
    held = None                        # blocks finished before the probe has passed
    probed = 0                         # blocks the probe has looked at
    if probe is not None:
        probe_m, check = min(int(probe[0]), n), probe[1]
        if probe_m < 1:
            raise ValueError(f"probe: needs at least one block, got {probe[0]!r}")
        held = []
    # the first block alone: its `steps` iterations first, in a view that ends at it (exact: under
    # this mask nothing above it reaches it), then the pyramid with that block's recorded states
    passes = [(g, True) for g in range(steps)] if alone else []
    passes += [(g, False) for g in range(pyramid)]
    for count, (g, first_pass) in enumerate(passes, start=1):
        if should_cancel is not None and should_cancel():
            raise GenerationCancelled("generation cancelled")
        active = blocks_in_flight(g, n, steps, stagger)
        update = [0] if first_pass else [j for j in active if not (alone and j == 0)]
        if not update:          # stagger > steps leaves idle iterations between blocks
            if on_step is not None:
                on_step(count, total)
            continue
        front = min(n - 1, g // stagger)
        low = active[0]
        hi = s0 + front
        if reaction:
            hi = max(hi, min(total_obs_blocks - 1, s0 + low + window_blocks - 1))
        lo = view_bottom(s0, low, hi, window_blocks, window_hop)
        if first_pass:
            hi = s0                      # the same bottom as the pyramid's at g, the first block on top
        zs, ks = [], []
        for b in range(lo, hi + 1):
            j = b - s0
            if j < 0:
                zb = context[:, b * bs:(b + 1) * bs]
                kb = torch.zeros(2, dtype=torch.float64)
            elif alone and j == 0 and not first_pass and g < steps:
                zb = history[g]          # the first block as it was at this iteration of the pyramid
                kb = torch.full((2,), float(ts[g]), dtype=torch.float64)
            elif j < n and j * stagger <= g:
                zb = x[j]
                kb = torch.full((2,), float(ts[done[j]]), dtype=torch.float64)
            else:  # ahead of the front (reaction mode only): pure noise for the reactor
                zb = block_noise(seed, b, (2, bs, latent_dim), dev)
                kb = torch.ones(2, dtype=torch.float64)
            if reaction:
                zb = zb.clone()
                zb[obs_p] = observed[b * bs:(b + 1) * bs]
                kb[obs_p] = 0.0
            zs.append(zb)
            ks.append(kb)
        z = torch.cat(zs, dim=1)[None]
        k = torch.stack(ks, dim=1)[None].to(dev, torch.float32)     # [1, 2, nv]
        nv = hi - lo + 1
        mask = build_mask(spec.kind, nv, bs, delta=spec.delta, reactor=spec.reactor,
                          one_way=spec.one_way, device=dev)
        positions = torch.arange(lo * bs, (hi + 1) * bs, device=dev)
        if begin is not None:
            v = denoiser(z, k, mask, positions, in_flight=[s0 + j for j in update])[0]
        else:
            v = denoiser(z, k, mask, positions)[0]
        if first_pass:
            history.append(x[0])
        for j in update:
            b = s0 + j
            vb = v[:, (b - lo) * bs:(b - lo + 1) * bs]
            dt = float(ts[done[j] + 1] - ts[done[j]])
            if reaction:
                r = 1 - obs_p
                x[j][r] = x[j][r] + dt * vb[r]
            else:
                x[j] = x[j] + dt * vb
            done[j] += 1
            if done[j] == steps:
                if held is None:
                    if on_block is not None:
                        on_block(b, x[j])
                else:
                    held.append(j)          # blocks finish in order: held is 0, 1, ..., j
        if held is not None and len(held) > probed:
            probed = len(held)              # block probed - 1 has just become clean: look at it
            if check(torch.cat(x[:probed], dim=1)) or probed == probe_m:
                if on_block is not None:
                    for j in held:
                        on_block(s0 + j, x[j])
                held = None
        if on_step is not None:
            on_step(count, total)
    return torch.cat(x, dim=1)
