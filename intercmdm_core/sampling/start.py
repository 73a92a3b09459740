"""Draw selection: each new segment drawn from a few noises, the first draw whose bodies stand clear.

The first block of a take is the only block drawn without any context, so it decides where the two
people start. Trained on pairs that stand on either side of each other, the model must choose a side
from noise, and for some noises its velocity field ends between the two, with person 2 on top of
person 1 (the demo model's card, "Why the raw bodies meet"). Later segments start from the take's
clean context, but a new caption can still walk the two into each other (a salsa after a handshake,
a pull-up after squats): over 8 seeds of the demo and the long-horizon timelines, takes whose first
segment was chosen clean had joints inside the other's torso in up to 28 % of their frames, all in
later segments.

So every segment of a new take, of an Extend included, is drawn for noise variants 0, 1, 2, ... of
its blocks (`sampler.block_noise`; variant 0 is the seed's own noise) until one is clean over its
first `start_blocks` blocks (default 15 = 180 frames, 6 s: a start that is clean for its first 2.4 s
and meets later is common). Each run is probed as each of those blocks becomes clean (`score`: the
pipeline decodes the segment's clean blocks so far after the take's decoded frames and counts the
frames where a joint of one person is inside the other's torso, `pipeline.start_score`; the decoder is
causal, so a frame's count never changes once its block is clean). A run is abandoned at the first
block that scores above 0; a run whose scored blocks all score 0 goes on and is the segment (nothing
is drawn twice). So the first clean variant is kept; if none is, the one whose bodies met latest (the
earliest on ties: the last candidate goes on when it is that one, otherwise it is run again). A seed
whose own draw is clean keeps it at the cost of its decodes: its take is bit for bit what it is
without the selection with the first block in the pyramid (`sampler.first_block_alone` off; with it
on, which only a run without the selection uses, to float rounding). The scored blocks are the segment's own under every mask (the blocks in
flight beside them included), and nothing reaches `on_block` before a run has passed. Reaction mode
draws without selection (the observed person is given).
"""
from __future__ import annotations

from typing import Callable

from .sampler import SegmentSpec, StartRejected, pyramid_iterations


def probe_iterations(num_blocks: int, blocks: int, steps: int, stagger: int) -> int:
    """The iterations of a segment of `num_blocks` blocks after which its first `blocks` blocks are
    clean."""
    return pyramid_iterations(min(blocks, num_blocks), steps, stagger)


def selection_iterations(candidates: int, num_blocks: int, blocks: int, steps: int, stagger: int) -> int:
    """The progress count set aside for the selection: every candidate run up to its probe. The first
    segment's own iterations come after it (a run that passes jumps the count there)."""
    return candidates * probe_iterations(num_blocks, blocks, steps, stagger)


def choose_draw(run: Callable, spec: SegmentSpec, score: Callable, candidates: int, *, blocks: int,
                steps: int, stagger: int, on_step: Callable | None = None):
    """The noise variant of a segment's blocks, what was scored of each variant tried, and the segment's
    latents drawn with that variant.

    run(variant, probe, step) -> the segment's clean latents [2, n*B, d_z]: `sample_segment` of the
    segment with variant=variant, probe=probe (None: no probe) and step(i) after its i-th iteration.
    spec: the segment's; score(latents [2, k*B, d_z], the segment's clean blocks so far) -> float,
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
