"""Start selection: a take's first block drawn from a few noises, the first one whose bodies stand clear.

The first block of a take is the only block drawn without any context, so it alone decides where the
two people start. Trained on pairs that stand on either side of each other, the model must choose a
side from noise, and for some noises its velocity field ends between the two, with person 2 on top
of person 1 (the demo model's card, "Why the raw bodies meet"). The bodies separate within a second
or two, but the take starts inside each other.

A start can also be clean for its first 12 frames and bring the two together within the next second
(two people that start 0.5 m apart and close in), so the score looks at the first `start_blocks`
blocks (default 6 = 72 frames, 2.4 s). `choose_start` draws those blocks alone for noise variants
0, 1, 2, ... of block 0 (`sampler.block_noise`; variant 0 is the seed's own noise; later blocks keep
their own noise), scores each (`score`: the pipeline decodes them and counts the frames where a joint of
one person is inside the other's torso, `pipeline.start_score`), and keeps the first variant that
scores 0, else the lowest score (the earliest on ties). So a seed whose own start is clean keeps it, and
its take is bit for bit what it was without the selection; the other seeds start from the first clean
variant.

Under the simultaneous and independent masks a block attends to nothing after it, so the blocks drawn
alone, with the take's schedule, are exactly the take's first blocks. Under leader-follower (the
follower sees the leader up to Delta - 1 tokens ahead) and reactive (the observed person attends to its
own future) they also see blocks that are in flight beside them, and the score is that of the blocks
drawn alone: a close estimate. Reaction mode with a given observed motion and Extend never select (the
first block is given or already made).
"""
from __future__ import annotations

from typing import Callable

import torch

from .sampler import SegmentSpec, sample_segment


def selection_iterations(candidates: int, spec: SegmentSpec, blocks: int, steps: int, stagger: int) -> int:
    """The denoising iterations of `choose_start` at most (every candidate tried)."""
    n = min(blocks, spec.num_blocks)
    return candidates * ((n - 1) * stagger + steps)


def choose_start(make_denoiser: Callable, spec: SegmentSpec, score: Callable, candidates: int, *,
                 blocks: int, block_size: int, latent_dim: int, steps: int, stagger: int, window_blocks: int,
                 seed: int, shift: float = 1.0, device=None, on_step: Callable | None = None,
                 should_cancel: Callable | None = None) -> tuple[int, list[float]]:
    """The noise variant for the take's first block, and the scores of the variants tried.

    Each candidate draws the segment's first `blocks` blocks alone (fewer if the segment is shorter),
    with the take's own schedule (steps, stagger, shift): under the simultaneous and independent masks
    those blocks see nothing after them, so they are exactly the take's first blocks. Only block 0's
    noise changes between candidates; the others keep their own.

    make_denoiser() -> a fresh denoiser (the segment's condition and CFG; the same kind as the take's);
    spec: the first segment's (its mask; start_block must be 0); score(latents [2, n*B, d_z]) -> float,
    0 = clean, lower is better; candidates: how many variants at most (>= 1). on_step(done, total)
    after each denoising iteration, over `selection_iterations` (the candidates not needed are
    skipped, and the count jumps past them).
    """
    if isinstance(candidates, bool) or not isinstance(candidates, int) or candidates < 1:
        raise ValueError(f"start_candidates: must be a whole number >= 1, got {candidates!r}")
    if isinstance(blocks, bool) or not isinstance(blocks, int) or blocks < 1:
        raise ValueError(f"start_blocks: must be a whole number >= 1, got {blocks!r}")
    if spec.start_block != 0:
        raise ValueError("choose_start: only a take's first block (start_block 0) is chosen")
    head = SegmentSpec(0, min(blocks, spec.num_blocks), spec.kind, spec.delta, spec.reactor, spec.one_way)
    per = (head.num_blocks - 1) * stagger + steps
    total = candidates * per
    context = torch.zeros(2, 0, latent_dim, device=device)
    scores: list[float] = []
    for c in range(candidates):
        def step_cb(i, _n, base=c * per):
            if on_step is not None:
                on_step(base + i, total)
        z = sample_segment(make_denoiser(), context, head, block_size=block_size, latent_dim=latent_dim,
                           steps=steps, stagger=stagger, window_blocks=window_blocks, seed=seed, shift=shift,
                           on_step=step_cb, should_cancel=should_cancel, start_variant=c)
        scores.append(float(score(z)))
        if scores[-1] <= 0:
            break
    if on_step is not None:
        on_step(total, total)
    best = min(range(len(scores)), key=lambda i: (scores[i], i))
    return best, scores
