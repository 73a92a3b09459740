"""Draw selection (sampling/start.py): each segment drawn from a few noises, the first clean draw kept;
exact against the sampler, wired through the pipeline (every segment, Extend included), the CLI and the
worker."""
import json

import numpy as np
import pytest
import torch

from intercmdm_core.cli.main import main
from intercmdm_core.config import InterCMDMConfig, SamplerConfig
from intercmdm_core.motion.bodies import joint_in_torso
from intercmdm_core.sampling.rollout import RolloutState, text_condition
from intercmdm_core.sampling.sampler import Denoiser, SegmentSpec, block_noise, sample_segment, uncond_text
from intercmdm_core.sampling.start import choose_draw
from intercmdm_core.timeline import parse_timeline

SEGS = [{"text": "walk, shake hands", "seconds": 0.8}, {"text": "wave", "seconds": 0.4}]


@pytest.fixture(scope="module")
def pipe(open_pipe):          # conftest: the tiny config, random weights everywhere
    # the plain runs these tests compare with keep the first block in the pyramid, as the selection
    # does, so that "the same take" means bit for bit (the first block alone: test_sampler.py)
    sc = open_pipe.config.sampler
    was, sc.first_block_alone = sc.first_block_alone, False
    yield open_pipe
    sc.first_block_alone = was


class Scores:
    """A score function that answers from a list, one value per call (then `rest`), and counts the calls."""

    def __init__(self, values, rest=None):
        self.values, self.rest, self.calls, self.seen, self.states = list(values), rest, 0, [], []

    def __call__(self, latents, decoder_state=None):
        assert latents.shape[0] == 2 and latents.shape[1] % 3 == 0    # whole blocks of both people
        self.calls += 1
        self.seen.append(latents.clone())
        self.states.append(decoder_state)
        if self.calls > len(self.values) and self.rest is not None:
            return self.rest
        return self.values[self.calls - 1]


def gen(pipe, segs=SEGS, **kw):
    return pipe.generate(parse_timeline({"segments": segs}), seed=3, steps=3, cleanup=False, **kw)


def test_block_noise_variants():
    a = block_noise(5, 0, (2, 3, 4))
    assert torch.equal(block_noise(5, 0, (2, 3, 4), variant=0), a)       # variant 0: the block's own
    others = [block_noise(5, 0, (2, 3, 4), variant=v) for v in (1, 2, 3)]
    assert all((o - a).abs().max() > 0.1 for o in others)
    assert (others[0] - others[1]).abs().max() > 0.1
    assert torch.equal(block_noise(5, 0, (2, 3, 4), variant=2), others[1])   # deterministic


def test_choose_start_keeps_the_first_clean_variant(pipe):
    """Each candidate is the segment's own run, probed as each of its first blocks becomes clean: a run
    clean over them runs on and is returned (drawn once), a run is abandoned at the first block that
    scores above 0 without delivering a block; with no clean run the one whose bodies met latest is
    kept (the last candidate runs on when it is that one, otherwise it is run again)."""
    tl = parse_timeline({"segments": SEGS[:1]})
    cond = text_condition(pipe.encode_text, tl.segments[0])
    spec = SegmentSpec(0, 4)
    kw = dict(block_size=3, latent_dim=pipe.dit.cfg.latent_dim, steps=3, stagger=1, window_blocks=6, seed=3)

    def full(v):
        return sample_segment(Denoiser(pipe.dit, cond, uncond_text(*cond), 2.0), torch.zeros(2, 0, kw["latent_dim"]),
                              spec, variant=v, **kw)

    want = {v: full(v) for v in range(4)}
    # per candidate, the scores of its first 1 or 2 blocks
    cases = (([[0.0, 0.0]], 0, 1),
             ([[2.0], [0.0, 0.0]], 1, 2),
             ([[0.0, 3.0], [1.0], [0.0, 0.0]], 2, 3),
             ([[1.0], [0.0, 2.0], [3.0], [0.0, 1.0]], 1, 5),      # none clean; 1 met latest, run again
             ([[1.0], [2.0], [1.0], [0.0, 5.0]], 3, 4))            # none clean; the last met latest: kept
    for per_candidate, best, runs in cases:
        values = [v for c in per_candidate for v in c]
        s, calls, delivered, counts = Scores(values), [], [], []

        def run(v, probe, step):
            calls.append(v)
            got = []
            delivered.append(got)
            return sample_segment(Denoiser(pipe.dit, cond, uncond_text(*cond), 2.0),
                                  torch.zeros(2, 0, kw["latent_dim"]), spec, variant=v, probe=probe,
                                  on_block=lambda b, z: got.append(b), on_step=lambda i, _n: step(i), **kw)

        variant, scores, looked, z = choose_draw(run, spec, s, 4, blocks=2, steps=3, stagger=1,
                                                  on_step=counts.append)
        assert variant == best and s.calls == len(values)
        assert scores == [c[-1] for c in per_candidate] and looked == [len(c) for c in per_candidate]
        assert len(calls) == runs and calls[-1] == best
        assert torch.equal(z, want[best])                       # the kept run is the plain run of its variant
        assert delivered == [[]] * (runs - 1) + [[0, 1, 2, 3]]  # abandoned runs delivered nothing
        i = 0
        for v, c in enumerate(per_candidate):                   # each scored its own first blocks
            for k in range(1, len(c) + 1):
                assert torch.equal(s.seen[i], want[v][:, :3 * k])
                i += 1
        per = (2 - 1) * 1 + 3                                   # iterations until 2 blocks are clean
        assert counts == sorted(counts) and counts[-1] == 4 * per + (4 - 1) * 1 + 3
    with pytest.raises(ValueError, match="start_candidates"):
        choose_draw(run, spec, Scores([0.0]), 0, blocks=2, steps=3, stagger=1)
    with pytest.raises(ValueError, match="start_blocks"):
        choose_draw(run, spec, Scores([0.0]), 2, blocks=0, steps=3, stagger=1)


@pytest.mark.parametrize("cached", [False, True], ids=["uncached", "engine"])
def test_the_chosen_first_block_is_the_takes_own(pipe, monkeypatch, cached):
    """A start that scores clean keeps the take bit for bit; a rejected one is replaced by the take
    drawn with the next variant (its first segment equals the plain run of that variant), and Extend
    continues the chosen take exactly."""
    plain = gen(pipe, start_candidates=1, cached=cached)
    assert "start" not in plain.state.meta
    monkeypatch.setattr(pipe, "start_score", Scores([], rest=0.0))
    kept = gen(pipe, start_candidates=4, cached=cached)
    assert np.array_equal(kept.joints, plain.joints)
    # the 0.8 s segment has 2 blocks (fewer than start_blocks): both were scored
    assert kept.state.meta["start"] == {"variant": 0, "scores": [0.0], "blocks": [2]}
    monkeypatch.setattr(pipe, "start_score", Scores([0.0, 5.0], rest=0.0))     # met in the second block
    moved = gen(pipe, start_candidates=4, cached=cached)
    assert moved.state.meta["start"] == {"variant": 1, "scores": [5.0, 0.0], "blocks": [2, 2]}
    assert np.abs(moved.joints - plain.joints).max() > 1e-3
    cond = text_condition(pipe.encode_text, parse_timeline({"segments": SEGS[:1]}).segments[0])
    alone = sample_segment(Denoiser(pipe.dit, cond, uncond_text(*cond), pipe.config.sampler.cfg_scale),
                           torch.zeros(2, 0, pipe.dit.cfg.latent_dim), SegmentSpec(0, 2), block_size=3,
                           latent_dim=pipe.dit.cfg.latent_dim, steps=3, stagger=pipe.config.sampler.stagger,
                           window_blocks=6, seed=3, variant=1)
    assert torch.allclose(moved.state.latents[:, :6], alone, atol=1e-5)
    # Extend selects its segments too, scored after the take's frames, and continues the chosen take
    # exactly as the take in one call
    monkeypatch.setattr(pipe, "start_score", Scores([5.0], rest=0.0))           # met in the first block
    first = gen(pipe, SEGS[:1], start_candidates=4, cached=cached)
    assert first.state.meta["start"] == {"variant": 1, "scores": [5.0, 0.0], "blocks": [1, 2]}
    s = Scores([], rest=0.0)
    monkeypatch.setattr(pipe, "start_score", s)
    rest = pipe.generate(parse_timeline({"segments": SEGS[1:]}), steps=3, cleanup=False, cached=cached,
                         state=RolloutState.from_bytes(first.state.to_bytes()), start_candidates=4)
    assert s.calls == 1 and s.states[0] is not None and int(s.states[0]["steps"]) == 6
    assert rest.state.meta["draws"][-1] == {"segment": 1, "variant": 0, "scores": [0.0], "blocks": [1]}
    assert rest.state.meta["start"] == first.state.meta["start"]
    assert moved.state.meta["draws"] == [{"segment": 0, "variant": 1, "scores": [5.0, 0.0], "blocks": [2, 2]},
                                         {"segment": 1, "variant": 0, "scores": [0.0], "blocks": [1]}]
    assert np.allclose(np.concatenate([first.joints, rest.joints], 1), moved.joints, atol=1e-5)


@pytest.mark.parametrize("mask", ["simultaneous", "leader_follower", "reactive"])
def test_the_score_sees_the_takes_own_first_blocks(pipe, monkeypatch, mask):
    """Under every mask (the follower and the reactor see blocks in flight beside them) the blocks scored
    are exactly the take's first blocks: the kept candidate is the take's own run."""
    seg = {"text": "lead and follow", "seconds": 3.0, "mask": mask}
    if mask == "leader_follower":
        seg["delta"] = 2
    s = Scores([5.0], rest=0.0)
    monkeypatch.setattr(pipe, "start_score", s)
    m = gen(pipe, [seg], start_candidates=3)
    sb = pipe.config.sampler.start_blocks
    assert m.state.meta["start"] == {"variant": 1, "scores": [5.0, 0.0], "blocks": [1, sb]}
    assert 3 * sb < m.state.latents.shape[1]
    for k, seen in enumerate(s.seen[1:], start=1):          # the kept run's first 1 .. sb blocks
        assert torch.equal(seen, m.state.latents[:, :3 * k])


def test_progress_counts_the_selection(pipe, monkeypatch):
    seen = []
    monkeypatch.setattr(pipe, "start_score", Scores([1.0], rest=0.0))
    gen(pipe, start_candidates=3, on_progress=lambda d, t: seen.append((d, t)))
    totals = {t for _, t in seen}
    assert len(totals) == 1
    total = totals.pop()
    done = [d for d, _ in seen]
    assert done == sorted(done) and done[-1] == total
    plain = []
    gen(pipe, start_candidates=1, on_progress=lambda d, t: plain.append(t))
    # per segment, 3 candidates x the pyramid of its scored blocks: (2 - 1) x stagger 1 + 3 steps for
    # the first (2 blocks), 3 steps for the second (1 block)
    assert total == plain[0] + 3 * (1 + 3) + 3 * 3


def test_cancel_during_the_selection_delivers_nothing(pipe, monkeypatch):
    """Cancelled while a rejected draw runs or while the kept one is still being probed: the generation
    stops with GenerationCancelled and no block of any draw has reached on_block."""
    from intercmdm_core.pipeline import GenerationCancelled
    seg = [{"text": "walk, shake hands", "seconds": 3.0}]             # 8 blocks, 6 of them scored
    # 3 steps, stagger 1: draw 0 is rejected at its first block (3 iterations), draw 1 is probed over
    # 6 blocks (8 iterations); cancel in draw 0, and in draw 1 before its probe has passed
    for stop_after in (1, 6):
        monkeypatch.setattr(pipe, "start_score", Scores([7.0], rest=0.0))
        steps, blocks = [0], []

        def cancel(steps=steps, stop_after=stop_after):
            steps[0] += 1
            return steps[0] > stop_after

        with pytest.raises(GenerationCancelled):
            gen(pipe, seg, start_candidates=4, should_cancel=cancel, on_block=lambda *a: blocks.append(a))
        assert blocks == []


def test_cancel_during_a_later_segments_selection(pipe, monkeypatch):
    """Cancelled while the second segment's second draw runs (its first was rejected): the first
    segment's frames have all been delivered, none of the second's (GenerationCancelled)."""
    from intercmdm_core.pipeline import GenerationCancelled
    # 3 steps, stagger 1: segment 1 (2 blocks) takes 4 iterations and passes its probe; segment 2's
    # first draw is rejected at its first block (iterations 5-7); cancelled in its second draw
    monkeypatch.setattr(pipe, "start_score", Scores([0.0, 0.0, 9.0], rest=0.0))
    steps, frames = [0], []

    def cancel():
        steps[0] += 1
        return steps[0] > 8

    s = pipe.start_score
    with pytest.raises(GenerationCancelled):
        gen(pipe, start_candidates=3, should_cancel=cancel, on_block=lambda f0, j: frames.append((f0, j.shape[1])))
    assert sum(n for _, n in frames) == 24 and frames[0][0] == 0       # segment 1's 2 blocks, no more
    assert s.calls == 3                                                # segment 2's first draw was scored


def test_no_selection_in_reaction_mode_and_bad_values(pipe, monkeypatch):
    s = Scores([])
    monkeypatch.setattr(pipe, "start_score", s)
    obs = np.zeros((40, 22, 3))
    obs[:, :, 1] = np.linspace(0, 1.6, 22)
    m = pipe.generate(parse_timeline({"segments": SEGS[:1]}), seed=0, steps=2, observed=obs, cleanup=False,
                      start_candidates=4)
    assert s.calls == 0 and "start" not in m.state.meta
    for bad in (0, 65, 2.0, True):
        with pytest.raises(ValueError, match="start_candidates"):
            gen(pipe, start_candidates=bad)
    cfg = InterCMDMConfig.preset("tiny").to_dict()
    del cfg["sampler"]["start_candidates"]                 # a checkpoint from before the option
    assert InterCMDMConfig.from_dict(cfg).sampler.start_candidates == SamplerConfig().start_candidates == 8
    cfg["sampler"]["start_candidates"] = 0
    with pytest.raises(ValueError, match="start_candidates"):
        InterCMDMConfig.from_dict(cfg)
    cfg["sampler"]["start_candidates"] = 4
    for bad in (0, 251, 1.5):
        cfg["sampler"]["start_blocks"] = bad
        with pytest.raises(ValueError, match="start_blocks"):
            InterCMDMConfig.from_dict(cfg)


def test_the_default_score_counts_frames_with_a_body_inside_the_other(pipe, monkeypatch):
    body = np.zeros((12, 22, 3))
    body[:, :, 1] = np.linspace(0.0, 1.7, 22)          # a column of joints
    apart = np.stack([body, body + [1.0, 0, 0]])
    inside = np.stack([body, body + [0.05, 0, 0]])
    inside[1, :4] += [1.0, 0, 0]                         # the first 4 frames apart, 8 inside
    z = torch.zeros(2, 3, pipe.dit.cfg.latent_dim)
    for joints, want in ((apart, 0.0), (inside, 8.0)):
        monkeypatch.setattr(pipe, "decode_latents", lambda _z, j=joints: (j, None))
        assert pipe.start_score(z) == want == float(joint_in_torso(joints).sum())


def test_a_later_segment_that_meets_is_drawn_again(pipe, monkeypatch):
    """The second segment's first draw meets in its first block: it is drawn again with variant 1 after
    the same context (its latents are the plain run of that variant), the first segment is untouched,
    and the score looked at the second segment's blocks only."""
    plain = gen(pipe, start_candidates=1)
    s = Scores([0.0, 0.0, 4.0], rest=0.0)              # segment 1: clean over 2 blocks; segment 2: meets
    monkeypatch.setattr(pipe, "start_score", s)
    m = gen(pipe, start_candidates=3)
    assert m.state.meta["draws"] == [{"segment": 0, "variant": 0, "scores": [0.0], "blocks": [2]},
                                     {"segment": 1, "variant": 1, "scores": [4.0, 0.0], "blocks": [1, 1]}]
    assert torch.equal(m.state.latents[:, :6], plain.state.latents[:, :6])
    assert np.array_equal(m.joints[:, :24], plain.joints[:, :24])
    assert np.abs(m.joints[:, 24:] - plain.joints[:, 24:]).max() > 1e-3
    assert [z.shape[1] for z in s.seen] == [3, 6, 3, 3] and s.states[:2] == [None, None]
    assert all(int(st["steps"]) == 6 for st in s.states[2:])      # after the first segment's 6 latents
    cond = text_condition(pipe.encode_text, parse_timeline({"segments": SEGS[1:]}).segments[0])
    alone = sample_segment(Denoiser(pipe.dit, cond, uncond_text(*cond), pipe.config.sampler.cfg_scale),
                           m.state.latents[:, :6], SegmentSpec(2, 1), block_size=3,
                           latent_dim=pipe.dit.cfg.latent_dim, steps=3, stagger=pipe.config.sampler.stagger,
                           window_blocks=6, seed=3, variant=1)
    assert torch.allclose(m.state.latents[:, 6:], alone, atol=1e-5)


def test_a_later_segments_score_decodes_after_the_take(pipe, monkeypatch):
    """With the take's decoder state, the score sees the frames the take's decoder makes of the
    segment's blocks (the full decode of context + segment, cut to the segment)."""
    import intercmdm_core.pipeline as pl
    z = torch.randn(2, 12, pipe.dit.cfg.latent_dim, generator=torch.Generator().manual_seed(1))
    dec = pipe.vae.streaming_decoder(batch=2, device=pipe.device)
    dec.push(z[:, :6] * pipe.latent_scale)
    seen = []
    monkeypatch.setattr(pl, "joint_in_torso", lambda j: (seen.append(j), np.ones(j.shape[:2]))[1])
    assert pipe.start_score(z[:, 6:], dec.state_dict()) == 2 * 24
    full, _ = pipe.decode_latents(z)
    assert seen[0].shape == (2, 24, 22, 3)
    assert np.abs(seen[0] - full[:, 24:]).max() < 1e-4
    assert int(dec.state_dict()["steps"]) == 6                  # the take's decoder is not moved


def test_cli_takes_the_option(pipe, tmp_path, capsys):
    ckpt = tmp_path / "tiny"
    pipe.save(ckpt)
    tl = tmp_path / "t.json"
    tl.write_text(json.dumps({"segments": SEGS[:1]}))
    st = tmp_path / "s.bin"
    assert main(["generate", "--timeline", str(tl), "--out", str(tmp_path / "a.npz"), "--checkpoint", str(ckpt),
                 "--steps", "2", "--start-candidates", "1", "--state-out", str(st)]) == 0
    assert "start" not in RolloutState.load(st).meta
    assert main(["generate", "--timeline", str(tl), "--out", str(tmp_path / "a.npz"), "--checkpoint", str(ckpt),
                 "--steps", "2", "--start-candidates", "3", "--state-out", str(st)]) == 0
    start = RolloutState.load(st).meta["start"]
    assert 0 <= start["variant"] < 3 and 1 <= len(start["scores"]) <= 3
    with pytest.raises(SystemExit) as exc:
        main(["generate", "--timeline", str(tl), "--out", str(tmp_path / "a.npz"), "--checkpoint", str(ckpt),
              "--start-candidates", "0"])
    assert exc.value.code == 2
    assert "--start-candidates" in capsys.readouterr().err

