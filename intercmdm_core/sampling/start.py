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
their own noise). Each run is probed as soon as its first `start_blocks` blocks are clean (`score`:
the pipeline decodes them and counts the frames where a joint of one person is inside the other's
torso, `pipeline.start_score`): a clean run goes on and is the take's first segment (nothing is drawn
twice), a dirty one is abandoned there. So the first variant that scores 0 is kept, else the lowest
score (the earliest on ties; the last candidate goes on when it is the best so far, and otherwise the
best is run again). A seed whose own start is clean keeps it at no cost: its take is bit for bit what
it is without the selection. The scored blocks are the take's own under every mask (the blocks in
flight beside them included), and nothing reaches `on_block` before a run has passed.
"""
from __future__ import annotations

from typing import Callable

from .sampler import SegmentSpec, StartRejected, pyramid_iterations


def probe_iterations(spec: SegmentSpec, blocks: int, steps: int, stagger: int) -> int:
    """The iterations of the first segment after which its first `blocks` blocks are clean."""
    return pyramid_iterations(min(blocks, spec.num_blocks), steps, stagger)


def selection_iterations(candidates: int, spec: SegmentSpec, blocks: int, steps: int, stagger: int) -> int:
    """The progress count set aside for the selection: every candidate run up to its probe. The first
    segment's own iterations come after it (a run that passes jumps the count there)."""
    return candidates * probe_iterations(spec, blocks, steps, stagger)


def choose_start(run: Callable, spec: SegmentSpec, score: Callable, candidates: int, *, blocks: int,
                 steps: int, stagger: int, on_step: Callable | None = None):
    """The noise variant of the take's first block, the scores of the variants tried, and the first
    segment's latents drawn with that variant.

    run(variant, probe, step) -> the first segment's clean latents [2, n*B, d_z]: `sample_segment` of the
    first segment with start_variant=variant, probe=probe (None: no probe) and step(i) after its i-th
    iteration. spec: the first segment's (start_block must be 0); score(latents [2, m*B, d_z]) -> float,
    0 = clean, lower is better; candidates: how many variants at most (>= 1); blocks: how many blocks
    are scored. on_step(done) counts over `selection_iterations` + the segment's iterations: candidate c
    counts from c x (its probe's iterations), and the run that is kept jumps to the selection's end.
    """
    if isinstance(candidates, bool) or not isinstance(candidates, int) or candidates < 1:
        raise ValueError(f"start_candidates: must be a whole number >= 1, got {candidates!r}")
    if isinstance(blocks, bool) or not isinstance(blocks, int) or blocks < 1:
        raise ValueError(f"start_blocks: must be a whole number >= 1, got {blocks!r}")
    if spec.start_block != 0:
        raise ValueError("choose_start: only a take's first block (start_block 0) is chosen")
    per = probe_iterations(spec, blocks, steps, stagger)
    pre = candidates * per
    scores: list[float] = []

    def report(done):
        if on_step is not None:
            on_step(done)

    for c in range(candidates):
        passed = [False]

        def check(z, c=c, passed=passed):
            s = float(score(z))
            best_before = min(scores, default=float("inf"))
            scores.append(s)
            if s > 0 and not (c == candidates - 1 and s < best_before):
                raise StartRejected
            passed[0] = True

        def step(i, c=c, passed=passed):
            report(pre + i if passed[0] else c * per + i)

        try:
            return c, scores, run(c, (blocks, check), step)
        except StartRejected:
            continue
    best = min(range(len(scores)), key=lambda i: (scores[i], i))
    return best, scores, run(best, None, lambda i: report(pre + i))
