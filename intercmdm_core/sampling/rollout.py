"""Latent rollout over a caption timeline (section 3.4 "Autoregressive Inference", Table 3).

Generate -> latent -> generate: segments are sampled one after another in latent space, with every
earlier block kept as clean context (no decode-encode cycle). The caption (and, our addition, the
mask and delta) switch at segment boundaries. A segment's first block starts only once the previous
segment is clean, so a run can stop after any segment and continue later from a `RolloutState`
with exactly the result of one uninterrupted run, for every mask. The attended context is bounded
by `window_blocks` (the trained 300 frames); its bottom moves in hops of `window_hop` blocks
(`sampler.view_bottom`).

Captions per person: a segment with the shared `text` alone (the old form) is conditioned with text
[1, L, d_text], exactly as before; a segment that sets `text1` or `text2` is conditioned with text
[1, 2, L, d_text] (person p cross-attends to its own caption only,
`model/dit.py`). Each distinct caption is encoded once per call (`text_condition`). Classifier-free guidance
drops both people's captions in its unconditional branch (`sampler.uncond_text`).
"""
from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from typing import Callable

import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from ..checkpoint import read_header
from .sampler import Denoiser, SegmentSpec, first_alone_applies, sample_segment, segment_iterations, uncond_text
from .start import choose_draw, selection_iterations
from ..timeline import Segment, Timeline, caption_label

STATE_VERSION = 1


@dataclass
class RolloutState:
    """Everything needed to continue a rollout: the clean latents so far (DiT space, [2, N*B, d_z]),
    the seed (the noise of every block derives from it), the position, and what was generated."""
    latents: torch.Tensor
    seed: int
    block_size: int
    segments: list[dict] = field(default_factory=list)   # resolved segments generated so far
    boundaries: list[int] = field(default_factory=list)  # start block of each segment, then the end
    observed: torch.Tensor | None = None                 # reaction mode: [N_obs*B, d_z]
    observed_person: int | None = None
    model_id: str = ""
    meta: dict = field(default_factory=dict)              # the pipeline's own JSON-able bookkeeping
    decoder_state: dict = field(default_factory=dict)     # streaming VAE decoder state (tensors)

    @property
    def next_block(self) -> int:
        return self.latents.shape[1] // self.block_size

    def to_bytes(self) -> bytes:
        tensors = {"latents": self.latents.detach().cpu().float().contiguous()}
        if self.observed is not None:
            tensors["observed"] = self.observed.detach().cpu().float().contiguous()
        for k, v in self.decoder_state.items():
            tensors["dec." + k] = v.detach().cpu().float().contiguous()
        meta = {"meta": self.meta, "version": STATE_VERSION, "seed": self.seed, "block_size": self.block_size,
                "segments": self.segments, "boundaries": self.boundaries,
                "observed_person": self.observed_person, "model_id": self.model_id}
        return st_save(tensors, metadata={"intercmdm_state": json.dumps(meta)})

    @classmethod
    def from_bytes(cls, data: bytes) -> "RolloutState":
        try:
            tensors = st_load(data)
            meta = _read_metadata(data)
        except Exception as exc:  # safetensors raises several error types on corrupt bytes
            raise ValueError(f"rollout state: unreadable ({exc})") from None
        if meta.get("version") != STATE_VERSION or "latents" not in tensors:
            raise ValueError("rollout state: not an InterCMDM rollout state of a known version")
        return cls(latents=tensors["latents"], seed=int(meta["seed"]), block_size=int(meta["block_size"]),
                   segments=list(meta["segments"]), boundaries=list(meta["boundaries"]),
                   observed=tensors.get("observed"), observed_person=meta.get("observed_person"),
                   model_id=meta.get("model_id", ""), meta=meta.get("meta", {}),
                   decoder_state={k[4:]: v for k, v in tensors.items() if k.startswith("dec.")})

    def save(self, path) -> None:
        with open(path, "wb") as f:
            f.write(self.to_bytes())

    @classmethod
    def load(cls, path) -> "RolloutState":
        with open(path, "rb") as f:
            return cls.from_bytes(f.read())


def _read_metadata(data: bytes) -> dict:
    header, _ = read_header(io.BytesIO(data), "rollout state")
    return json.loads(header["__metadata__"]["intercmdm_state"])


def _check_captions(segment: Segment) -> tuple[str, str]:
    c1, c2 = segment.captions
    for p, c in ((1, c1), (2, c2)):
        if not isinstance(c, str) or not c.strip():
            raise ValueError(f"segment {segment.label!r}: person {p} has no caption (set 'text', or "
                             f"'text{p}')")
    return c1, c2


def text_condition(encode_text: Callable, segment: Segment, memo: dict | None = None):
    """The text condition of one segment: (tokens, mask).

    encode_text(caption) -> (tokens [1, L, d_text], mask [1, L]). A segment with neither `text1` nor
    `text2` gets encode_text(text) itself (the shared form, bit for bit what a one-caption segment
    always got). A segment that sets either gets the per-person form, tokens [1, 2, L, d_text] and
    mask [1, 2, L], person 1's caption first (the shorter padded with zeros / False if the encoder's
    lengths differ) -- even where both captions happen to be equal, so that what person 1 computes
    never depends on what person 2's caption is. `memo` (caption -> encoding) makes every distinct
    caption be encoded once across calls.
    """
    c1, c2 = _check_captions(segment)

    def enc(c):
        if memo is None:
            return encode_text(c)
        if c not in memo:
            memo[c] = encode_text(c)
        return memo[c]

    if segment.text1 is None and segment.text2 is None:
        return enc(c1)
    (t1, m1), (t2, m2) = enc(c1), enc(c2)
    n = max(t1.shape[1], t2.shape[1])
    t1, t2 = (torch.nn.functional.pad(t, (0, 0, 0, n - t.shape[1])) for t in (t1, t2))
    m1, m2 = (torch.nn.functional.pad(m.bool(), (0, n - m.shape[1])) for m in (m1, m2))
    return torch.stack([t1, t2.to(t1.device)], dim=1), torch.stack([m1, m2.to(m1.device)], dim=1)


def rollout(model, encode_text: Callable, timeline: Timeline, *, steps: int, stagger: int,
            cfg_scale: float, window_blocks: int, seed: int, shift: float = 1.0,
            mask: str | None = None, delta: int | None = None, reactor: int | None = None,
            state: RolloutState | None = None, observed: torch.Tensor | None = None,
            observed_person: int = 1, model_id: str = "", denoiser_factory: Callable | None = None,
            on_block: Callable | None = None, on_step: Callable | None = None,
            should_cancel: Callable | None = None, window_hop: int = 1, start_candidates: int = 1,
            score_start: Callable | None = None, start_blocks: int = 6,
            first_alone: bool = False) -> RolloutState:
    """Run every segment of `timeline` after `state` (or from scratch) and return the new state.

    encode_text(caption) -> (tokens [1, L, d_text], mask [1, L]), called once per distinct caption
    (a segment's per-person captions are combined by `text_condition`). observed: reaction mode, the given
    person's latents for the whole take [N*B, d_z] (DiT space); from a state, the state's own.
    on_block(abs_block, latents [2, B, d_z]) fires in order as blocks become clean; on_step(done,
    total) counts iterations over the whole call. window_hop: the view's bottom moves in hops of this
    many blocks (`sampler.view_bottom`; 1 = the hard crop). The state is updated segment by segment, so after a
    cancel it holds every completed segment.
    start_candidates > 1 with score_start(latents [2, k*B, d_z]) -> float (the segment's clean blocks
    so far, scored after everything already in the take): every segment (of a new take or an Extend;
    not in reaction mode) is drawn from up to that many noise variants, and the first whose first
    `start_blocks` blocks score clean is kept (`start.choose_draw`: each candidate is the segment, run
    while those blocks become clean and abandoned at the first that scores above 0; the one kept runs
    on, nothing is drawn twice). Per segment, the variant, the scores and the blocks each candidate
    covered go to `state.meta["draws"]` (a list, one entry per segment that was selected, with its
    index in `state.segments`); a new take's first segment's also to `state.meta["start"]`. The
    progress count includes the selection's iterations.
    first_alone: the call's first segment (a new take's start, or an Extend's first new segment: the
    frames a user waits for) runs its first block alone first where that is exact
    (`sampler.sample_segment(first_alone=True)`) and no draw selection holds its blocks back: the
    same latents, the first block sooner, about `steps` narrow forwards more. Later segments are made
    while the earlier ones play.
    """
    bs = model.cfg.block_size
    d = model.cfg.latent_dim
    dev = next(model.parameters()).device
    fresh = state is None
    if state is None:
        state = RolloutState(latents=torch.zeros(2, 0, d, device=dev), seed=int(seed), block_size=bs,
                             boundaries=[0], model_id=model_id,
                             observed=observed, observed_person=observed_person if observed is not None else None)
    else:
        if state.block_size != bs or state.latents.shape[-1] != d:
            raise ValueError("state: was made by a model with another block size or latent width")
        if model_id and state.model_id and state.model_id != model_id:
            raise ValueError("state: was made with another checkpoint; extend with the same checkpoint")
        if observed is not None and state.observed is None:
            raise ValueError("observed: cannot switch a rollout into reaction mode when extending it")
        state.latents = state.latents.to(dev)
    obs = state.observed.to(dev) if state.observed is not None else None
    resolved = [seg.resolved(mask, delta, reactor) for seg in timeline.segments]
    counts = [s.num_blocks(bs * 4) for s in resolved]
    select = obs is None and score_start is not None and start_candidates != 1
    # the first block alone only where blocks stream as they come: the selection holds them back
    # until its scored blocks are clean, which a first block alone would only delay
    alones = [i == 0 and not select and first_alone_applies(
        SegmentSpec(0, c, s.mask, s.delta, s.reactor, s.one_way), bs, first_alone, obs is not None)
        for i, (s, c) in enumerate(zip(resolved, counts))]
    iters = [segment_iterations(c, steps, stagger, a) for c, a in zip(counts, alones)]
    pres = [selection_iterations(start_candidates, c, start_blocks, steps, stagger) if select else 0
            for c in counts]
    total, done_before = sum(iters) + sum(pres), 0
    make = denoiser_factory or (lambda cond, unc, w: Denoiser(model, cond, unc, w))
    memo: dict = {}
    for seg in resolved:                   # refuse a caption-less segment before generating anything
        _check_captions(seg)

    def condition(seg):
        cond = text_condition(encode_text, seg, memo)
        cond = (cond[0].to(dev), cond[1].to(dev))
        return cond, (uncond_text(*cond) if cfg_scale != 1.0 else None)

    for n_seg, (seg, count, it, pre, alone) in enumerate(zip(resolved, counts, iters, pres, alones)):
        cond, unc = condition(seg)
        spec = SegmentSpec(state.next_block, count, seg.mask, seg.delta, seg.reactor, seg.one_way)

        def run(v=0, probe=None, step=None, cond=cond, unc=unc, spec=spec, base=done_before + pre, alone=alone):
            def step_cb(i, _n):
                if step is not None:                       # the selection counts its candidates
                    step(i)
                elif on_step is not None:
                    on_step(base + i, total)
            return sample_segment(make(cond, unc, cfg_scale), state.latents, spec, block_size=bs, latent_dim=d,
                                  steps=steps, stagger=stagger, window_blocks=window_blocks, seed=state.seed,
                                  shift=shift, observed=obs, observed_person=state.observed_person or 1,
                                  on_block=on_block, on_step=step_cb, should_cancel=should_cancel,
                                  window_hop=window_hop, variant=v, probe=probe, first_alone=alone)

        if select:
            # run per candidate until the segment's first blocks are scored (start.py)
            variant, scores, looked, new = choose_draw(
                run, spec, score_start,
                start_candidates, blocks=start_blocks, steps=steps, stagger=stagger,
                on_step=(lambda i, b=done_before: on_step(b + i, total)) if on_step is not None else None)
            entry = {"variant": variant, "scores": scores, "blocks": looked}
            state.meta.setdefault("draws", []).append({"segment": len(state.segments), **entry})
            if fresh and n_seg == 0:
                state.meta["start"] = entry
        else:
            new = run()
        state.latents = torch.cat([state.latents, new], dim=1)
        state.segments.append(_segment_dict(seg))
        state.boundaries.append(state.next_block)
        done_before += pre + it
    return state


def _segment_dict(seg: Segment) -> dict:
    """A generated segment as the state keeps it; `text1`/`text2` only where set, so a shared-caption
    take's state is what it always was (and states saved before per-person captions load as is)."""
    d = {"text": seg.text, "seconds": seg.seconds, "mask": seg.mask, "delta": seg.delta,
         "reactor": seg.reactor, "one_way": seg.one_way}
    for key in ("text1", "text2"):
        if getattr(seg, key) is not None:
            d[key] = getattr(seg, key)
    return d


def segment_captions(d: dict) -> tuple[str, str, str]:
    """(label, person 1's caption, person 2's caption) of a segment dict of `RolloutState.segments`
    (old states hold only "text")."""
    text = d.get("text")
    t1, t2 = d.get("text1"), d.get("text2")
    return (caption_label(text, t1, t2), t1 if t1 is not None else text, t2 if t2 is not None else text)

