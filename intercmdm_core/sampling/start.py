"""Start selection: a take's first block drawn from a few noises, the first one whose bodies stand clear.

The first block of a take is the only block drawn without any context, so it alone decides where the
two people start. Trained on pairs that stand on either side of each other, the model must choose a
side from noise, and for some noises its velocity field ends between the two, with person 2 on top
of person 1 (the demo model's card, "Why the raw bodies meet"). The bodies separate within a second
or two, but the take starts inside each other.

A start can also be clean for its first 12 frames and bring the two together within the next second
(two people that start 0.5 m apart and close in), so the score looks at the first `start_blocks`
blocks (default 6 = 72 frames, 2.4 s). `choose_start` runs the take's first segment for noise variants
0, 1, 2, ... of block 0 (`sampler.block_noise`; variant 0 is the seed's own noise; later blocks keep
their own noise). Each run is probed as each of its first `start_blocks` blocks becomes clean (`score`:
the pipeline decodes the clean blocks so far and counts the frames where a joint of one person is
inside the other's torso, `pipeline.start_score`; the decoder is causal, so a frame's count never
changes once its block is clean). A run is abandoned at the first block that scores above 0; a run
whose first `start_blocks` blocks all score 0 goes on and is the take's first segment (nothing is drawn
twice). So the first clean variant is kept; if none is, the one whose bodies met latest (the earliest on
ties: the last candidate goes on when it is that one, otherwise it is run again). A seed whose own start
is clean keeps it at the cost of its decodes: its take is bit for bit what it is without the
selection. The scored blocks are the take's own under every mask (the blocks in flight beside them
included), and nothing reaches `on_block` before a run has passed.
"""
from __future__ import annotations

from typing import Callable

from .sampler import SegmentSpec, StartRejected, pyramid_iterations


def probe_iterations(num_blocks: int, blocks: int, steps: int, stagger: int) -> int:
    """The iterations of a first segment of `num_blocks` blocks after which its first `blocks` blocks
    are clean."""
    return pyramid_iterations(min(blocks, num_blocks), steps, stagger)


def selection_iterations(candidates: int, num_blocks: int, blocks: int, steps: int, stagger: int) -> int:
    """The progress count set aside for the selection: every candidate run up to its probe. The first
    segment's own iterations come after it (a run that passes jumps the count there)."""
    return candidates * probe_iterations(num_blocks, blocks, steps, stagger)


def choose_start(run: Callable, spec: SegmentSpec, score: Callable, candidates: int, *, blocks: int,
                 steps: int, stagger: int, on_step: Callable | None = None):
    """The noise variant of the take's first block, what was scored of each variant tried, and the first
    segment's latents drawn with that variant.

    run(variant, probe, step) -> the first segment's clean latents [2, n*B, d_z]: `sample_segment` of the
    first segment with start_variant=variant, probe=probe (None: no probe) and step(i) after its i-th
    iteration. spec: the first segment's (start_block must be 0); score(latents [2, k*B, d_z]) -> float,
    0 = clean; candidates: how many variants at most (>= 1); blocks: how many blocks are scored.
    Returns (variant, scores, blocks_scored, latents): per variant tried, the score where its run stopped
    being looked at and how many blocks that covered. on_step(done) counts over `selection_iterations` +
    the segment's iterations: candidate c counts from c x (its probe's iterations), and the run that is
    kept jumps to the selection's end.
    """
    if isinstance(candidates, bool) or not isinstance(candidates, int) or candidates < 1:
        raise ValueError(f"start_candidates: must be a whole number >= 1, got {candidates!r}")
    if isinstance(blocks, bool) or not isinstance(blocks, int) or blocks < 1:
        raise ValueError(f"start_blocks: must be a whole number >= 1, got {blocks!r}")
    if spec.start_block != 0:
        raise ValueError("choose_start: only a take's first block (start_block 0) is chosen")
    m = min(blocks, spec.num_blocks)
    per = probe_iterations(spec.num_blocks, blocks, steps, stagger)
    pre = candidates * per
    scores: list[float] = []
    looked: list[int] = []          # blocks scored per candidate (the first one that met, or m)

    def report(done):
        if on_step is not None:
            on_step(done)

    for c in range(candidates):
        passed = [False]
        seen = [0]

        def check(z, c=c, passed=passed, seen=seen):
            seen[0] += 1
            s = float(score(z))
            if s <= 0 and seen[0] < m:
                return False                     # clean so far: look at the next block
            latest_before = max(looked, default=0)
            scores.append(s)
            looked.append(seen[0])
            if s > 0 and not (c == candidates - 1 and seen[0] > latest_before):
                raise StartRejected
            passed[0] = True                     # clean over m blocks, or the last and latest to meet
            return True

        def step(i, c=c, passed=passed):
            report(pre + i if passed[0] else c * per + i)

        try:
            return c, scores, looked, run(c, (blocks, check), step)
        except StartRejected:
            continue
    best = max(range(len(looked)), key=lambda i: (looked[i], -i))
    return best, scores, looked, run(best, None, lambda i: report(pre + i))
