"""Pyramid schedule, seeds, CFG batching, reaction mode, and the latent rollout over a timeline."""
import math

import numpy as np
import pytest
import torch

from intercmdm_core.config import DiTConfig, InterCMDMConfig
from intercmdm_core.model.dit import DSCausalDiT
from intercmdm_core.sampling.rollout import RolloutState, rollout
from intercmdm_core.sampling.sampler import (Denoiser, SegmentSpec, block_noise, flow_schedule,
                                             sample_segment, uncond_text, view_bottom)
from intercmdm_core.timeline import parse_timeline

BS, D = 3, 8


class Spy:
    """A denoiser that records what it is given and returns a fixed velocity field."""

    def __init__(self):
        self.calls = []

    def __call__(self, z, k, mask, positions):
        self.calls.append((z.clone(), k.clone(), mask.clone(), positions.clone()))
        return torch.ones_like(z) * 0.5


def run_spy(n=4, steps=5, stagger=2, window=25, seed=0, context_blocks=0, observed=None, hop=1):
    spy = Spy()
    ctx = torch.randn(2, context_blocks * BS, D)
    out = sample_segment(spy, ctx, SegmentSpec(context_blocks, n), block_size=BS, latent_dim=D, steps=steps,
                         stagger=stagger, window_blocks=window, seed=seed, observed=observed, window_hop=hop)
    return spy, out, ctx


@pytest.mark.parametrize("n,steps,stagger", [(1, 3, 2), (4, 5, 2), (5, 4, 1), (3, 2, 3), (6, 50, 2)])
def test_pyramid_schedule(n, steps, stagger):
    spy, out, _ = run_spy(n, steps, stagger)
    ts = flow_schedule(steps)
    busy = [g for g in range((n - 1) * stagger + steps)
            if any(0 <= g - j * stagger < steps for j in range(n))]
    assert len(spy.calls) == len(busy)
    for j in range(n):
        levels = []
        for g, (_, k, _, pos) in zip(busy, spy.calls):
            first_block = int(pos[0]) // BS
            idx = j - first_block
            if 0 <= idx < k.shape[2]:
                levels.append((g, float(k[0, 0, idx])))
        in_flight = [(g, lv) for g, lv in levels if lv > 0]
        # block j is first seen (and starts) exactly stagger*j iterations after block 0 ...
        assert levels[0][0] == j * stagger
        # ... takes exactly `steps` updates at the levels t_0 = 1 > ... > t_{steps-1} ...
        assert [lv for _, lv in in_flight] == pytest.approx([float(t) for t in ts[:steps]])
        assert [g for g, _ in in_flight] == list(range(j * stagger, j * stagger + steps))
        # ... and is clean (k = 0) afterwards
        assert all(lv == 0 for g, lv in levels if g >= j * stagger + steps)
    # with a constant velocity 0.5, every block moves by exactly -0.5 from its noise
    for j in range(n):
        want = block_noise(0, j, (2, BS, D)) - 0.5
        assert torch.allclose(out[:, j * BS:(j + 1) * BS], want, atol=1e-6)


def test_first_block_starts_from_pure_noise():
    spy, _, _ = run_spy(3, 4, 2, seed=7)
    z, k, _, pos = spy.calls[0]
    assert z.shape[2] == BS and float(k.max()) == 1.0 and int(pos[0]) == 0
    assert torch.equal(z[0], block_noise(7, 0, (2, BS, D)))


def test_window_bounds_the_view_and_keeps_context_clean():
    spy, _, ctx = run_spy(n=6, steps=4, stagger=1, window=5, context_blocks=7)
    for z, k, mask, pos in spy.calls:
        nv = z.shape[2] // BS
        assert nv <= 5 and mask.shape == (2 * nv * BS, 2 * nv * BS)
        lo = int(pos[0]) // BS
        for i in range(nv):
            if lo + i < 7:     # context blocks are given clean, at level 0
                assert float(k[0, :, i].abs().max()) == 0.0
                assert torch.equal(z[0, :, i * BS:(i + 1) * BS], ctx[:, (lo + i) * BS:(lo + i + 1) * BS])


def test_view_bottom_hard_crop_and_hops():
    for s0 in range(0, 40, 3):
        for low in range(0, 6):
            for hi in range(s0 + low, s0 + low + 12):
                # window_hop 1 is the hard crop, exactly as before the option existed
                assert view_bottom(s0, low, hi, 7, 1) == max(0, min(s0 + low, hi - 7 + 1))
    W, H = 25, 10
    for s0 in (0, 10, 13, 40, 97):
        prev = None
        for j in range(60):                # the front advancing through a segment of 60 blocks
            hi, low = s0 + j, max(0, j - 9)
            lo = view_bottom(s0, low, hi, W, H)
            assert hi - lo + 1 <= W        # never longer than the window
            if hi - W + 1 <= 0:
                assert lo == 0             # a take shorter than the window never slides
            else:
                assert hi - lo + 1 >= W - H + 1
                assert (lo - (s0 - W)) % H == 0            # on the grid anchored at the segment start
            if prev is not None and lo != prev:
                assert lo - prev == H or prev == 0          # moves only in hops of H
            prev = lo
    assert view_bottom(40, 0, 40, W, H) == 40 - W + H      # a segment's first block: W - H + 1 blocks


@pytest.mark.parametrize("hop", [1, 2, 3])
def test_window_hop_bounds_the_view_and_moves_its_bottom_in_hops(hop):
    # 4 blocks in flight, a window of 6: hops up to 3 leave every block in flight in view
    spy, _, ctx = run_spy(n=12, steps=4, stagger=1, window=6, context_blocks=7, hop=hop)
    bottoms = []
    for z, k, mask, pos in spy.calls:
        nv = z.shape[2] // BS
        assert 6 - hop + 1 <= nv <= 6 and mask.shape == (2 * nv * BS, 2 * nv * BS)
        lo = int(pos[0]) // BS
        bottoms.append(lo)
        for i in range(nv):
            if lo + i < 7:
                assert float(k[0, :, i].abs().max()) == 0.0
                assert torch.equal(z[0, :, i * BS:(i + 1) * BS], ctx[:, (lo + i) * BS:(lo + i + 1) * BS])
    moves = [b - a for a, b in zip(bottoms, bottoms[1:]) if b != a]
    assert moves and all(m == hop for m in moves)
    with pytest.raises(ValueError, match="window_hop"):
        run_spy(n=2, window=5, hop=6)
    with pytest.raises(ValueError, match="window_hop"):
        run_spy(n=2, window=5, hop=0)


def test_same_seed_same_output_and_seed_matters():
    torch.manual_seed(0)
    m = DSCausalDiT(DiTConfig.tiny()).eval()
    for p in m.parameters():
        torch.nn.init.normal_(p, std=0.1)
    text = torch.randn(1, 4, 16)
    tm = torch.ones(1, 4, dtype=torch.bool)
    den = Denoiser(m, (text, tm), uncond_text(text, tm), 2.0)

    def go(seed):
        return sample_segment(den, torch.zeros(2, 0, 16), SegmentSpec(0, 3), block_size=3, latent_dim=16,
                              steps=4, stagger=2, window_blocks=25, seed=seed)
    a, b, c = go(1), go(1), go(2)
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)


def test_cfg_batches_both_branches_in_one_forward():
    calls = []

    class M(torch.nn.Module):
        def forward(self, z, k, text, text_mask, mask, positions=None):
            calls.append((z.shape[0], text_mask.clone()))
            return text_mask.any(-1).float()[:, None, None, None] * torch.ones_like(z)

    text, tm = torch.randn(1, 3, 4), torch.ones(1, 3, dtype=torch.bool)
    den = Denoiser(M(), (text, tm), uncond_text(text, tm), 3.0)
    v = den(torch.zeros(1, 2, 3, 2), torch.zeros(1, 2, 1), None, None)
    assert len(calls) == 1 and calls[0][0] == 2
    assert bool(calls[0][1][0].all()) and not bool(calls[0][1][1].any())
    assert torch.allclose(v, torch.full_like(v, 3.0))        # v_u + 3 (v_c - v_u) = 0 + 3 * 1
    calls.clear()
    Denoiser(M(), (text, tm), uncond_text(text, tm), 1.0)(torch.zeros(1, 2, 3, 2), torch.zeros(1, 2, 1), None, None)
    assert calls[0][0] == 1                                   # scale 1: no unconditional branch


def test_reaction_mode_holds_the_observed_person_clean():
    observed = torch.randn(8 * BS, D)
    spy, out, _ = run_spy(n=4, steps=3, stagger=1, window=6, observed=observed)
    assert torch.equal(out[0], observed[:4 * BS])             # person 1 untouched
    assert not torch.equal(out[1], observed[:4 * BS])
    for z, k, _, pos in spy.calls:
        assert float(k[0, 0].abs().max()) == 0.0              # observed at level 0
        lo = int(pos[0]) // BS
        assert torch.equal(z[0, 0], observed[lo * BS: lo * BS + z.shape[2]])
    # the view reaches ahead into the observed future: a full window from the first iteration on
    assert int(spy.calls[0][3][0]) == 0 and int(spy.calls[0][3][-1]) + 1 == 6 * BS
    assert int(spy.calls[-1][3][-1]) + 1 == 8 * BS
    with pytest.raises(ValueError, match="observed"):
        run_spy(n=9, steps=2, stagger=1, observed=observed)


# ---------------------------------------------------------------------------- rollout

@pytest.fixture(scope="module")
def tiny_model():
    torch.manual_seed(0)
    cfg = InterCMDMConfig.preset("tiny")
    m = DSCausalDiT(cfg.dit).eval()
    with torch.no_grad():
        for p in m.parameters():
            p.normal_(0, 0.2)
    return m


def encode(caption):
    g = torch.Generator().manual_seed(sum(map(ord, caption)))
    return torch.randn(1, 5, 16, generator=g), torch.ones(1, 5, dtype=torch.bool)


KW = dict(steps=4, stagger=2, cfg_scale=2.0, window_blocks=4, seed=5)
SEGS = [{"text": "walk together", "seconds": 1.2},
        {"text": "follow", "seconds": 2.0, "mask": "leader_follower", "delta": 4},
        {"text": "react", "seconds": 0.4, "mask": "reactive", "reactor": 1},
        {"text": "alone", "seconds": 1.6, "mask": "independent"}]


def test_rollout_frames_and_boundaries(tiny_model):
    tl = parse_timeline({"segments": SEGS[:3]})
    st = rollout(tiny_model, encode, tl, **KW)
    assert st.boundaries == [0, 3, 8, 9]                   # 1.2 s = 3 blocks, 2.0 s = 5, 0.4 s = 1
    assert st.latents.shape == (2, 9 * 3, 16)
    assert [s["mask"] for s in st.segments] == ["simultaneous", "leader_follower", "reactive"]


@pytest.mark.parametrize("split", [1, 2, 3])
@pytest.mark.parametrize("hop", [1, 3])
def test_stop_and_continue_equals_one_run(tiny_model, split, hop):
    kw = dict(KW, window_hop=hop)
    whole = rollout(tiny_model, encode, parse_timeline({"segments": SEGS}), **kw)
    first = rollout(tiny_model, encode, parse_timeline({"segments": SEGS[:split]}), **kw)
    saved = RolloutState.from_bytes(first.to_bytes())
    rest = rollout(tiny_model, encode, parse_timeline({"segments": SEGS[split:]}), state=saved, **kw)
    assert rest.boundaries == whole.boundaries
    assert torch.equal(rest.latents, whole.latents)


@pytest.mark.parametrize("hop", [1, 3])
def test_stop_and_continue_in_reaction_mode(tiny_model, hop):
    observed = torch.randn(12 * 3, 16)
    kw = dict(KW, observed=observed, observed_person=1, window_hop=hop)
    tl = [dict(s, mask="reactive", reactor=2) for s in SEGS[:3]]
    whole = rollout(tiny_model, encode, parse_timeline({"segments": tl}), **kw)
    first = rollout(tiny_model, encode, parse_timeline({"segments": tl[:1]}), **kw)
    rest = rollout(tiny_model, encode, parse_timeline({"segments": tl[1:]}),
                   state=RolloutState.from_bytes(first.to_bytes()), **dict(KW, window_hop=hop))
    assert torch.equal(rest.latents, whole.latents)
    assert torch.equal(whole.latents[0], observed[:whole.latents.shape[1]])


def test_rollout_state_rejects_garbage():
    with pytest.raises(ValueError, match="rollout state"):
        RolloutState.from_bytes(b"not a state at all")


def test_flow_schedule_shift_and_bounds():
    ts = flow_schedule(10, shift=3.0)
    assert float(ts[0]) == 1.0 and float(ts[-1]) == 0.0
    assert bool((ts[1:] < ts[:-1]).all())
    assert float(ts[5]) > 0.5            # a shift > 1 spends more steps at high noise
    with pytest.raises(ValueError, match="steps"):
        flow_schedule(0)
    assert math.isclose(float(flow_schedule(4)[1]), 0.75)
    assert np.allclose(flow_schedule(4).numpy(), [1, 0.75, 0.5, 0.25, 0])


# ------------------------------------------------------------------ a caption per person

def test_text_condition_forms_and_each_caption_encoded_once():
    from intercmdm_core.sampling.rollout import text_condition
    from intercmdm_core.timeline import Segment
    calls = []

    def counting(caption):
        calls.append(caption)
        return encode(caption)

    shared = text_condition(counting, Segment("walk", 1.0), {})
    t, m = encode("walk")
    assert shared[0].shape == (1, 5, 16) and torch.equal(shared[0], t) and torch.equal(shared[1], m)
    memo = {}
    per = text_condition(counting, Segment("walk", 1.0, text2="wave"), memo)
    assert per[0].shape == (1, 2, 5, 16) and per[1].shape == (1, 2, 5)
    assert torch.equal(per[0][:, 0], t) and torch.equal(per[0][:, 1], encode("wave")[0])
    # text1 == text2: still the per-person form (what person 1 computes never depends on person 2's caption)
    same = text_condition(counting, Segment(None, 1.0, text1="wave", text2="wave"), memo)
    assert same[0].shape == (1, 2, 5, 16) and torch.equal(same[0][:, 0], same[0][:, 1])
    assert calls == ["walk", "walk", "wave"]                 # the memo: "wave" once, "walk" once per memo

    def short_and_long(caption):                             # encoders whose lengths differ are padded
        n = 2 if caption == "a" else 4
        return torch.ones(1, n, 16), torch.ones(1, n, dtype=torch.bool)
    t2, m2 = text_condition(short_and_long, Segment(None, 1.0, text1="a", text2="bb"))
    assert t2.shape == (1, 2, 4, 16) and m2[0, 0].tolist() == [True, True, False, False]
    assert float(t2[0, 0, 2:].abs().max()) == 0.0 and bool(m2[0, 1].all())
    with pytest.raises(ValueError, match="person 2 has no caption"):
        text_condition(encode, Segment(None, 1.0, text1="a"))


def test_rollout_encodes_each_distinct_caption_once(tiny_model):
    calls = []

    def counting(caption):
        calls.append(caption)
        return encode(caption)

    segs = [{"text": "walk", "seconds": 0.4}, {"text": "walk", "text2": "wave", "seconds": 0.4},
            {"text1": "wave", "text2": "walk", "seconds": 0.4}, {"text": "wave", "seconds": 0.4}]
    rollout(tiny_model, counting, parse_timeline({"segments": segs}), **dict(KW, steps=1))
    assert sorted(calls) == ["walk", "wave"]


def test_cfg_drops_both_peoples_captions():
    """The unconditional branch of a per-person condition: both captions dropped, in one batch."""
    seen = {}

    class M:
        def __call__(self, z, k, text, text_mask, mask, positions=None):
            seen["text"], seen["mask"] = text.clone(), text_mask.clone()
            return torch.zeros_like(z)

    from intercmdm_core.sampling.rollout import text_condition
    from intercmdm_core.timeline import Segment
    cond = text_condition(encode, Segment("walk", 1.0, text1="squat"))
    Denoiser(M(), cond, uncond_text(*cond), 2.0)(torch.zeros(1, 2, 3, 2), torch.zeros(1, 2, 1), None, None)
    assert seen["text"].shape == (2, 2, 5, 16) and seen["mask"].shape == (2, 2, 5)
    assert bool(seen["mask"][0].all()) and not bool(seen["mask"][1].any())
    assert torch.equal(seen["text"][0], cond[0][0]) and float(seen["text"][1].abs().max()) == 0.0


def test_caption_per_person_in_the_state_and_old_states_still_extend(tiny_model):
    import json as _json

    from safetensors.torch import save as st_save
    segs = [{"text": "walk", "seconds": 0.8}, {"text1": "squat", "text2": "walk on", "seconds": 0.8}]
    whole = rollout(tiny_model, encode, parse_timeline({"segments": segs}), **KW)
    assert whole.segments[0] == {"text": "walk", "seconds": 0.8, "mask": "simultaneous", "delta": None,
                                 "reactor": 2, "one_way": False}      # no per-person keys where none is set
    assert (whole.segments[1]["text"], whole.segments[1]["text1"], whole.segments[1]["text2"]) == \
        (None, "squat", "walk on")
    # a state saved before per-person captions existed: the same metadata, without text1/text2
    first = rollout(tiny_model, encode, parse_timeline({"segments": segs[:1]}), **KW)
    meta = {"meta": {}, "version": 1, "seed": first.seed, "block_size": first.block_size,
            "segments": [{"text": "walk", "seconds": 0.8, "mask": "simultaneous", "delta": None, "reactor": 2,
                          "one_way": False}], "boundaries": first.boundaries, "observed_person": None,
            "model_id": ""}
    old = st_save({"latents": first.latents.contiguous()}, metadata={"intercmdm_state": _json.dumps(meta)})
    rest = rollout(tiny_model, encode, parse_timeline({"segments": segs[1:]}), state=RolloutState.from_bytes(old),
                   **KW)
    assert torch.equal(rest.latents, whole.latents)
    from intercmdm_core.sampling.rollout import segment_captions
    assert [segment_captions(s) for s in rest.segments] == [("walk", "walk", "walk"),
                                                           ("squat | walk on", "squat", "walk on")]


class Recorder:
    """A real model's denoiser that records the view of every call."""

    def __init__(self, model, cond):
        self.inner = Denoiser(model, cond, uncond_text(*cond), 2.0)
        self.views = []

    def __call__(self, z, k, mask, positions):
        self.views.append((int(positions[0]) // BS, int(positions[-1]) // BS, k.clone()))
        return self.inner(z, k, mask, positions)


def _segment(model, first_alone, kind="simultaneous", delta=None, context_blocks=0, n=5, steps=4, stagger=2,
             hop=1, window=4, probe=None):
    cond = encode("two people walk")
    rec = Recorder(model, cond)
    ctx = torch.randn(2, context_blocks * BS, model.cfg.latent_dim, generator=torch.Generator().manual_seed(1))
    blocks, progress = [], []
    out = sample_segment(rec, ctx, SegmentSpec(context_blocks, n, kind, delta), block_size=BS,
                         latent_dim=model.cfg.latent_dim, steps=steps, stagger=stagger, window_blocks=window,
                         seed=2, window_hop=hop, first_alone=first_alone, probe=probe,
                         on_block=lambda b, _z: blocks.append((b, len(rec.views))),
                         on_step=lambda d, t: progress.append((d, t)))
    return out, rec, blocks, progress


@pytest.mark.parametrize("kind", ["simultaneous", "independent"])
@pytest.mark.parametrize("context_blocks,hop", [(0, 1), (3, 1), (6, 2)])
def test_the_first_block_alone_is_the_pyramid(tiny_model, kind, context_blocks, hop):
    """first_alone: the first block's `steps` iterations come first, in views that end at it and start
    where the pyramid's would; then the pyramid; the latents are the pyramid's to float rounding."""
    steps, stagger, n = 4, 2, 5
    ref, rec0, blocks0, _ = _segment(tiny_model, False, kind, context_blocks=context_blocks, hop=hop)
    out, rec, blocks, progress = _segment(tiny_model, True, kind, context_blocks=context_blocks, hop=hop)
    assert rel_diff(out, ref) < 1e-5
    s0 = context_blocks
    assert [b for b, _ in blocks] == [b for b, _ in blocks0] == list(range(s0, s0 + n))
    assert blocks[0][1] == steps and blocks0[0][1] == steps                 # forwards before the first block
    first = rec.views[:steps]
    assert all(hi == s0 for _, hi, _ in first)                               # the view ends at the first block
    assert [lo for lo, _, _ in first] == [lo for lo, _, _ in rec0.views[:steps]]
    assert max(hi for _, hi, _ in rec0.views[:steps]) > s0                   # the pyramid's did not
    # then the pyramid without its first `stagger` iterations (the first block alone in flight)
    assert len(rec.views) == steps + len(rec0.views) - stagger
    assert [(lo, hi) for lo, hi, _ in rec.views[steps:]] == [(lo, hi) for lo, hi, _ in rec0.views[stagger:]]
    for (_, _, k), (_, _, k0) in zip(rec.views[steps:], rec0.views[stagger:]):
        assert torch.equal(k, k0)                      # the first block replayed at its own levels
    # the progress count: the pyramid's iterations plus the first block's own
    assert progress[-1] == (steps + (n - 1) * stagger + steps,) * 2
    assert [d for d, _ in progress] == list(range(1, progress[-1][0] + 1))


@pytest.mark.parametrize("kind,delta", [("leader_follower", 4), ("reactive", None)])
def test_the_first_block_alone_is_ignored_where_it_would_not_be_exact(tiny_model, kind, delta):
    ref, rec0, blocks0, _ = _segment(tiny_model, False, kind, delta)
    out, rec, blocks, _ = _segment(tiny_model, True, kind, delta)
    assert torch.equal(out, ref) and len(rec.views) == len(rec0.views) and blocks == blocks0


def test_the_first_block_alone_under_a_probe(tiny_model):
    """A probe looks at the first block as soon as it is clean (after `steps` forwards) and may abandon
    the run there; one that passes gets the pyramid's latents."""
    from intercmdm_core.sampling.sampler import StartRejected
    seen = []

    def reject(z):
        seen.append(z.shape[1])
        raise StartRejected

    with pytest.raises(StartRejected):
        _segment(tiny_model, True, probe=(3, reject))
    assert seen == [BS]
    ref = _segment(tiny_model, False)[0]
    out, rec, blocks, _ = _segment(tiny_model, True, probe=(3, lambda z: False))
    assert rel_diff(out, ref) < 1e-5
    assert [b for b, _ in blocks] == list(range(5)) and blocks[0][1] > 4      # held until 3 blocks passed


def rel_diff(a, b):
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-12))
