"""The cached streaming engine (sampling/engine.py): equal to the uncached sampler for every mask,
finality rules that matter, bounded cache memory, streaming, options. No test asserts a time."""
import json
import os

import numpy as np
import pytest
import torch

from intercmdm_core.config import DiTConfig, InterCMDMConfig
from intercmdm_core.model.dit import DSCausalDiT
from intercmdm_core.sampling.engine import StreamEngine, _can_onednn_fp32, physical_cores
from intercmdm_core.model.masks import build_mask
from intercmdm_core.sampling.rollout import RolloutState, rollout
from intercmdm_core.sampling.sampler import Denoiser, SegmentSpec, sample_segment, uncond_text
from intercmdm_core.timeline import parse_timeline

TOL = 1e-4          # relative, fp32


@pytest.fixture(scope="module")
def model():
    """Three layers, so that finality through several hops is exercised; random weights everywhere
    (the default init closes the gates and zeroes the head, which would hide every difference)."""
    torch.manual_seed(0)
    m = DSCausalDiT(DiTConfig(latent_dim=8, hidden=32, layers=3, heads=2, text_dim=16, freq_dim=32)).eval()
    with torch.no_grad():
        for p in m.parameters():
            p.normal_(0, 0.2)
    return m


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


def encode(caption):
    g = torch.Generator().manual_seed(sum(map(ord, caption)))
    return torch.randn(1, 5, 16, generator=g), torch.ones(1, 5, dtype=torch.bool)


KW = dict(steps=4, stagger=2, cfg_scale=2.0, window_blocks=4, seed=5)


def rel(a, b):
    return float((a - b).abs().max().detach() / b.abs().max().detach().clamp_min(1e-12))


def both(model, segs, engine_kw=None, **kw):
    """(reference latents, engine latents, engine) for a timeline."""
    tl = parse_timeline({"segments": segs})
    args = dict(KW, **kw)
    ref = rollout(model, encode, tl, **args).latents
    eng = StreamEngine(model, threads=1, **(engine_kw or {}))
    out = rollout(model, encode, tl, denoiser_factory=eng, **args).latents
    return ref, out, eng


MASKS = [dict(mask="simultaneous"), dict(mask="independent"),
         dict(mask="leader_follower", delta=1), dict(mask="leader_follower", delta=4),
         dict(mask="leader_follower", delta=8),
         dict(mask="reactive", reactor=2), dict(mask="reactive", reactor=1),
         dict(mask="reactive", reactor=2, one_way=True), dict(mask="reactive", reactor=1, one_way=True)]


@pytest.mark.parametrize("m", MASKS, ids=lambda m: "-".join(str(v) for v in m.values()))
@pytest.mark.parametrize("stagger", [1, 2])
@pytest.mark.parametrize("hop", [1, 2, 3])
def test_equal_to_uncached_for_every_mask(model, m, stagger, hop):
    # two segments of 5 and 3 blocks with a 4-block window: context, a sliding window (its bottom
    # moving by every block, or in hops of 2 or 3 blocks), a text switch
    segs = [dict(m, text="first part", seconds=2.0), dict(m, text="second part", seconds=1.2)]
    ref, out, eng = both(model, segs, stagger=stagger, window_hop=hop)
    assert rel(out, ref) < TOL
    assert eng.stats["calls"] > 0
    if hop > 1:         # the hops change what is computed: not the hard crop's result
        assert rel(out, both(model, segs, stagger=stagger)[0]) > 1e-3


def test_window_hops_recompute_the_context_less(model):
    # one long segment, block-causal mask: with the hard crop every advance of the front moves the
    # view's bottom and recomputes the context; with hops of H only every H-th does
    segs = [{"text": "a long walk", "seconds": 8.0, "mask": "simultaneous"}]        # 20 blocks
    stats = {}
    for hop in (1, 4):
        ref, out, eng = both(model, segs, window_blocks=8, window_hop=hop)
        assert rel(out, ref) < TOL
        stats[hop] = dict(eng.stats)
    assert stats[1]["slides"] == 20 - 8                # one slide per block past the window
    assert stats[4]["slides"] == -(-(20 - 8) // 4)     # one per hop
    assert stats[4]["context_tokens"] < stats[1]["context_tokens"] / 2


def test_per_segment_mask_changes(model):
    segs = [{"text": "walk together", "seconds": 1.2},
            {"text": "follow", "seconds": 2.0, "mask": "leader_follower", "delta": 4},
            {"text": "react", "seconds": 0.8, "mask": "reactive", "reactor": 1},
            {"text": "react quietly", "seconds": 0.8, "mask": "reactive", "reactor": 2, "one_way": True},
            {"text": "alone", "seconds": 1.6, "mask": "independent"},
            {"text": "together again", "seconds": 0.8}]
    ref, out, eng = both(model, segs)
    assert rel(out, ref) < TOL
    ref, out, _ = both(model, segs, window_blocks=25, stagger=1)
    assert rel(out, ref) < TOL


@pytest.mark.parametrize("observed_person,one_way", [(1, False), (2, False), (1, True), (2, True)])
@pytest.mark.parametrize("hop", [1, 3])
def test_equal_in_reaction_mode(model, observed_person, one_way, hop):
    observed = torch.randn(24 * 3, 8, generator=torch.Generator().manual_seed(3))
    r = 3 - observed_person
    segs = [{"text": "react", "seconds": 1.6, "mask": "reactive", "reactor": r, "one_way": one_way},
            {"text": "react more", "seconds": 1.2, "mask": "reactive", "reactor": r, "one_way": one_way}]
    ref, out, _ = both(model, segs, observed=observed, observed_person=observed_person, window_hop=hop)
    assert rel(out, ref) < TOL
    assert torch.equal(out[observed_person - 1], observed[:out.shape[1]])
    # near the end of the observed take the view stops reaching ahead: exercise that too
    short = observed[:7 * 3]
    ref, out, _ = both(model, segs[:1] + [dict(segs[1], seconds=0.8)], observed=short,
                       observed_person=observed_person, window_blocks=6, window_hop=hop)
    assert rel(out, ref) < TOL


def test_without_cfg_and_other_schedules(model):
    segs = [{"text": "a", "seconds": 1.6}, {"text": "b", "seconds": 0.8, "mask": "leader_follower", "delta": 3}]
    ref, out, _ = both(model, segs, cfg_scale=1.0)
    assert rel(out, ref) < TOL
    ref, out, _ = both(model, segs, steps=1, stagger=1)
    assert rel(out, ref) < TOL
    ref, out, _ = both(model, segs, steps=2, stagger=3, shift=3.0)     # idle iterations, shifted levels
    assert rel(out, ref) < TOL


@pytest.mark.parametrize("hop", [1, 3])
def test_stop_and_continue_equals_one_run(model, hop):
    segs = [{"text": "a", "seconds": 1.2}, {"text": "b", "seconds": 2.0, "mask": "leader_follower", "delta": 4},
            {"text": "c", "seconds": 1.2}]
    kw = dict(KW, window_hop=hop)
    eng = StreamEngine(model, threads=1)
    whole = rollout(model, encode, parse_timeline({"segments": segs}), denoiser_factory=eng, **kw)
    first = rollout(model, encode, parse_timeline({"segments": segs[:1]}), denoiser_factory=eng, **kw)
    rest = rollout(model, encode, parse_timeline({"segments": segs[1:]}), denoiser_factory=eng,
                   state=RolloutState.from_bytes(first.to_bytes()), **kw)
    assert torch.equal(rest.latents, whole.latents)


# ------------------------------------------------------------------ finality: the handling matters

def test_the_cache_is_used_where_states_are_final(model):
    segs = [{"text": "a", "seconds": 2.4, "mask": "simultaneous"}]
    _, _, eng = both(model, segs, window_blocks=25)
    st = eng.stats
    # each of the 6 blocks is computed `steps` times in flight and, but for the last one, once more
    # when it turns clean; from then on it comes from the cache
    assert st["computed_tokens"] == (6 * 4 + 5) * 2 * 3
    assert st["cached_tokens"] > 0


def test_default_reactive_is_recomputed_not_frozen(model):
    """Under the default reactive mask the observed person's states move with the reactor (SPEC 1):
    an engine that froze clean blocks would be wrong; the exact engine recomputes them and is right."""
    segs = [{"text": "react", "seconds": 2.4, "mask": "reactive", "reactor": 2},
            {"text": "react on", "seconds": 1.2, "mask": "reactive", "reactor": 2}]
    ref, exact, eng = both(model, segs, window_blocks=25)
    _, frozen, _ = both(model, segs, engine_kw={"finality": "clean"}, window_blocks=25)
    assert rel(exact, ref) < TOL
    assert rel(frozen, ref) > 10 * TOL
    assert eng.stats["cached_tokens"] == 0           # nothing above layer 0 is ever final here
    # reaction mode: the observed person is held clean, yet its states must not be frozen either
    observed = torch.randn(12 * 3, 8, generator=torch.Generator().manual_seed(1))
    ref, exact, _ = both(model, segs, observed=observed, observed_person=1)
    _, frozen, _ = both(model, segs, engine_kw={"finality": "clean"}, observed=observed, observed_person=1)
    assert rel(exact, ref) < TOL
    assert rel(frozen, ref) > 10 * TOL


def test_leader_follower_waits_for_the_leaders_future(model):
    segs = [{"text": "follow", "seconds": 2.8, "mask": "leader_follower", "delta": 5}]
    ref, exact, _ = both(model, segs, window_blocks=25)
    _, frozen, _ = both(model, segs, engine_kw={"finality": "clean"}, window_blocks=25)
    assert rel(exact, ref) < TOL
    assert rel(frozen, ref) > 10 * TOL
    # the follower (person 2) is what freezing breaks; the leader is block-causal and unaffected
    assert rel(frozen[0], ref[0]) < TOL


@pytest.mark.parametrize("mask", ["simultaneous", "independent"])
def test_freezing_is_right_for_block_causal_masks(model, mask):
    segs = [{"text": "a", "seconds": 2.4, "mask": mask}]
    ref, _, _ = both(model, segs, window_blocks=25)
    _, frozen, _ = both(model, segs, engine_kw={"finality": "clean"}, window_blocks=25)
    assert rel(frozen, ref) < TOL


def test_reactive_in_reaction_mode_caches_only_under_one_way(model):
    """With the observed person given, Reactive* (one-way) is causal for the reactor: its clean blocks
    and the observed person's are final (while the view stays put) and come from the cache; under the
    default reactive mask they depend on the reactor's blocks in flight and never do."""
    observed = torch.randn(16 * 3, 8, generator=torch.Generator().manual_seed(4))
    seg = {"text": "react", "seconds": 2.4, "mask": "reactive", "reactor": 2}
    ref, out, eng = both(model, [dict(seg, one_way=True)], observed=observed, observed_person=1, window_blocks=25)
    assert rel(out, ref) < TOL and eng.stats["cached_tokens"] > 0
    ref, out, eng = both(model, [seg], observed=observed, observed_person=1, window_blocks=25)
    assert rel(out, ref) < TOL and eng.stats["cached_tokens"] == 0


def test_without_the_sampler_hook_it_is_still_exact(model):
    """A denoiser called without begin_segment / in_flight falls back to conservative reuse."""
    class Plain:
        def __init__(self, inner):
            self.inner = inner

        def __call__(self, z, k, mask, positions):
            return self.inner(z, k, mask, positions)

    text, tm = encode("x")
    cond, unc = (text, tm), uncond_text(text, tm)
    ctx = torch.randn(2, 4 * 3, 8, generator=torch.Generator().manual_seed(2))
    eng = StreamEngine(model, threads=1)
    kw = dict(block_size=3, latent_dim=8, steps=4, stagger=2, window_blocks=6, seed=1)
    for spec in (SegmentSpec(4, 5, "leader_follower", 4), SegmentSpec(4, 5, "reactive", None, 1),
                 SegmentSpec(4, 5, "simultaneous")):
        ref = sample_segment(Denoiser(model, cond, unc, 2.0), ctx, spec, **kw)
        out = sample_segment(Plain(eng(cond, unc, 2.0)), ctx, spec, **kw)
        assert rel(out, ref) < TOL


def test_changed_clean_input_clears_the_cache(model):
    text, tm = encode("x")
    den = StreamEngine(model, threads=1)((text, tm), uncond_text(text, tm), 2.0)
    ref = Denoiser(model, (text, tm), uncond_text(text, tm), 2.0)
    den.begin_segment(SegmentSpec(0, 3))
    z = torch.randn(1, 2, 9, 8)
    k = torch.tensor([[[0.0, 0.0, 0.5], [0.0, 0.0, 0.5]]])
    mask, pos = build_mask("simultaneous", 3, 3), torch.arange(9)
    den(z, k, mask, pos, in_flight=[2])
    z2 = z.clone()
    z2[0, :, 0] += 1.0                                   # a "clean" block changed: must not be reused
    v = den(z2, k, mask, pos, in_flight=[2])
    assert rel(v[:, :, 6:], ref(z2, k, mask, pos)[:, :, 6:]) < TOL


# ------------------------------------------------------------------ memory, streaming, options

def test_cache_memory_does_not_grow_with_the_timeline(model):
    def peak(n_segments):
        segs = [{"text": f"part {i}", "seconds": 0.8} for i in range(n_segments)]
        eng = StreamEngine(model, threads=1)
        rollout(model, encode, parse_timeline({"segments": segs}), denoiser_factory=eng,
                **dict(KW, window_blocks=3))
        return eng.stats["cache_tokens_peak"], eng.stats["cache_bytes_peak"]
    short, long = peak(4), peak(16)
    assert long == short
    in_flight = 4 // 2 + 1                               # steps / stagger, rounded up
    assert long[0] <= 2 * 3 * (3 + in_flight)            # 2 people x B x (window + in flight)


def test_pipeline_engine_streams_the_same_blocks():
    from intercmdm_core.pipeline import InterCMDMPipeline
    pipe = InterCMDMPipeline.from_config(InterCMDMConfig.preset("tiny"), seed=0)
    with torch.no_grad():
        for p in pipe.dit.parameters():
            p.normal_(0, 0.1)
    tl = parse_timeline({"segments": [{"text": "walk", "seconds": 1.2},
                                      {"text": "follow", "seconds": 0.8, "mask": "leader_follower", "delta": 4}]})
    ref = pipe.generate(tl, seed=3)
    got = []
    out = pipe.generate(tl, seed=3, engine=StreamEngine(pipe.dit, threads=1),
                        on_block=lambda f, j: got.append((f, j.shape)))
    sizes = [s[1] for _, s in got]                     # the clean-up pass streams 8, 12, ..., 12, 4
    assert [f for f, _ in got] == [0] + list(np.cumsum(sizes)[:-1]) and sum(sizes) == out.num_frames
    assert all(s[0] == 2 and s[2:] == (22, 3) for _, s in got) and max(sizes) == 12
    assert torch.allclose(torch.as_tensor(out.joints), torch.as_tensor(ref.joints), atol=1e-4, rtol=1e-4)


def test_bf16_is_close_and_threads_are_configurable(model):
    segs = [{"text": "a", "seconds": 1.6}]
    ref, out, eng = both(model, segs, engine_kw={"bf16": True})
    assert eng.bf16 and rel(out, ref) < 0.1           # reduced precision: close, not equal
    assert torch.get_num_threads() == 1
    StreamEngine(model, threads=2)
    assert torch.get_num_threads() == 2
    assert physical_cores() >= 1
    with pytest.raises(ValueError, match="finality"):
        StreamEngine(model, finality="maybe")


def test_bench_cli_smoke(capsys, tmp_path):
    from intercmdm_core.cli.main import main
    out = tmp_path / "b.json"
    assert main(["bench", "--preset", "tiny", "--quick", "--json", "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    printed = json.loads(capsys.readouterr().out)
    assert printed["machine"]["torch_threads"] >= 1
    if os.path.exists("/proc/cpuinfo"):                 # Linux: the CPU's family and model are named
        assert {"cpu_family", "model"} <= set(printed["machine"]["cpu_id"])
    run = data["configs"][0]
    for key in ("first_block_s", "steady_fps", "total_s", "cached_vs_naive", "scaling", "gflops",
                "roofline", "precisions", "caption_density", "caption_change_s", "threads"):
        assert key in run, key
    flags = data["machine"]["flags"]
    assert {"amx_bf16", "avx512_bf16", "avx512_vnni", "avx2"} <= set(flags)
    assert all(isinstance(v, bool) for v in flags.values())
    peaks = data["matmul_peak"]
    assert peaks["fp32_square_1024"] > 0 and peaks["memory_read_gbps"] > 0
    assert data["matmul_peak_measurements"] == 2           # measured again after the latency runs
    # the roofline used the refreshed peaks, the ones the report holds
    used = data["matmul_peak_1_thread"] if run["threads"]["chosen"] == 1 else peaks
    # fp32: the better of the batched matmul and oneDNN's Linear (the engine's CPU path)
    assert run["roofline"]["fp32"]["peak_gflops"] == max(used["fp32_square_1024"], used.get("fp32_onednn_square_1024", 0))
    assert ("fp32_onednn_square_1024" in used) == _can_onednn_fp32()
    from intercmdm_core.sampling.engine import PREPACK_DEFAULT, _can_prepack
    if _can_onednn_fp32() and _can_prepack(torch.float32):     # the views-only engine measured beside it
        pp = run["fp32_prepack"]
        assert pp["prepacked"] == list(PREPACK_DEFAULT) and pp["max_joint_diff_m"] < 1e-4
        assert set(pp["views_total_s"]) == set(pp["prepacked_total_s"])
    if _can_onednn_fp32():                              # the batched matmul measured beside it
        mm = run["fp32_matmul"]
        assert mm["max_joint_diff_m"] < 1e-4 and set(mm["batched_total_s"]) == set(mm["onednn_total_s"])
        assert mm["onednn_first_block_s"] == run["precisions"]["fp32"]["first_block_s"]
    roof = run["roofline"][run["default_precision"]]
    # the memory floor is steps x the engine's weight bytes / the measured bandwidth
    assert roof["first_block_memory_floor_s"] == pytest.approx(
        roof["passes"] * roof["weight_mb"] * 2 ** 20 / (roof["bandwidth_gbps"] * 1e9), rel=0.01, abs=2e-4)
    assert run["precisions"][run["default_precision"]]["passes_quality"]
    tq = data["quality_trained"]                        # the demo checkpoint: trained weights
    assert "skipped" in tq or (tq["fp32"]["bnb_ratio"] > 0 and all(
        "passes_quality" in tq[p] and "max_joint_diff_vs_fp32_cleaned_m" in tq[p]
        for p in run["precisions"] if p != "fp32"))
    assert run["threads"]["chosen"] in (1, physical_cores())
    dens = run["caption_density"]["runs"]
    assert [v["captions"] for v in dens.values()] == [1, 2, 5]
    sc, first = run["scaling"], min(run["scaling"], key=int)
    assert run["scaling_spread_per_forward"][first] == 0.0
    for k, v in sc.items():                             # per forward: total / forwards, against the shortest
        assert run["scaling_spread_per_forward"][k] == pytest.approx(
            (v["total_s"] / v["forwards"]) / (sc[first]["total_s"] / sc[first]["forwards"]) - 1, abs=2e-3)
        assert run["scaling_forwards_per_block"][k] == pytest.approx(v["forwards"] * run["block_frames"] / int(k), abs=0.01)
    assert [v["segments"] for v in dens.values()] == [1, 2, 5]       # one fresh cache per caption
    sel = run["start_selection"]                        # a new take's start selection, forced scores
    assert sel["blocks_scored"] == 4 and sel["frames"] == run["runs"]["cached_fp32_48"]["frames"]
    assert all(sel[k]["total_s"] > 0 for k in ("rejected_0", "rejected_1", "rejected_3", "rejected_1_at_first_block"))
    assert "per_rejected_draw_s" in sel
    alone = run["first_block_alone"]                    # the default runs against the plain pyramid
    # fp32: the same latents to rounding; a reduced precision rounds the narrower views differently
    # (int8 quantizes each call's activations with one scale), within the bench's quality limit
    limit = 1e-4 if run["default_precision"] == "fp32" else run["quality_limit_m"]
    assert alone["max_joint_diff_m"] < limit and set(alone["pyramid_total_s"]) == set(alone["total_s"])
    assert alone["first_block_s"] == run["first_block_s"] and alone["pyramid_first_block_s"] > 0
    # playback start: no earlier than the first block (its start frame is 0), for both orders
    for key in ("playback_start_s", "pyramid_playback_start_s"):
        assert set(alone[key]) == set(alone["total_s"])
    for label, r in run["runs"].items():
        if "playback_start_s" in r:
            assert r["first_block_s"] - 1e-3 <= r["playback_start_s"] <= r["total_s"] + 1e-3, label
    # steady: the frames after the second block over the time after it
    r48 = run["runs"]["cached_fp32_48"]
    assert r48["second_block_s"] > r48["first_block_s"]
    assert r48["steady_fps"] == pytest.approx((r48["frames"] - 24) / (r48["total_s"] - r48["second_block_s"]),
                                              rel=0.01)


def test_trained_quality_gates_on_the_engines_own_output(monkeypatch):
    """The reduced-precision gate reads the engine's output with the clean-up pass off (its thresholds
    turn any millimetre into centimetres) and reports the cleaned difference beside it: here the
    cleaned bf16 take is moved by 0.5 m, which only the cleaned figure may see."""
    import numpy as np
    from intercmdm_core.cli.bench import LONG_TIMELINE, _timeline, _trained_runs
    from intercmdm_core.pipeline import InterCMDMPipeline
    from intercmdm_core.resources import PRESETS_DIR
    from intercmdm_core.timeline import Timeline, load_timeline
    pipe = InterCMDMPipeline.from_config(InterCMDMConfig.preset("tiny"), seed=0)
    tl = _timeline(24, None)
    long_tl = Timeline(load_timeline(PRESETS_DIR.parent / LONG_TIMELINE).segments[:2])   # as --quick
    generate, calls = pipe.generate, []

    def shifted(timeline, **kw):
        motion = generate(timeline, **kw)
        calls.append((timeline is tl, kw["engine"].precision, kw.get("cleanup")))
        if timeline is tl and kw["engine"].precision == "bf16" and kw.get("cleanup") is not False:
            motion.joints = motion.joints + 0.5
        return motion

    monkeypatch.setattr(pipe, "generate", shifted)
    out, ref = {}, {}
    _trained_runs(pipe, ["fp32", "bf16"], tl, long_tl, 3, out, ref)
    row = out["bf16"]
    assert row["max_joint_diff_vs_fp32_m"] < 0.05 and row["passes_quality"]
    assert abs(row["max_joint_diff_vs_fp32_cleaned_m"] - 0.5) < 0.05
    # each precision: the short take raw and cleaned, the long timeline as a user gets it (cleaned)
    want = [(True, p, False) for p in ("fp32", "bf16")] + [(short, p, None) for short in (True, False)
                                                             for p in ("fp32", "bf16")]
    assert sorted(map(repr, calls)) == sorted(map(repr, want))


def test_merge_peaks_keeps_the_better_measurement():
    from intercmdm_core.cli.bench import merge_peaks
    assert merge_peaks({"fp32": 100.0, "bw": 20.0}, {"fp32": 150.0, "bw": 18.0, "int8": 9.0}) == \
        {"fp32": 150.0, "bw": 20.0, "int8": 9.0}


def test_start_selection_cost_forces_the_draws(monkeypatch):
    """The bench's start-selection runs reject exactly the draws they say (every forced score is used,
    the last one clean), and leave the pipeline's own score in place afterwards."""
    from intercmdm_core.cli import bench
    from intercmdm_core.pipeline import InterCMDMPipeline
    pipe = InterCMDMPipeline.from_config(InterCMDMConfig.preset("tiny"), seed=0)
    made = []

    class Recording(bench._ForcedScores):
        def __init__(self, values):
            super().__init__(values)
            made.append(self)

    monkeypatch.setattr(bench, "_ForcedScores", Recording)
    eng = StreamEngine(pipe.dit)
    plain = bench.timed_generate(pipe, bench._timeline(48, None), steps=2, engine=eng)
    out = bench.start_selection_cost(pipe, bench._timeline(48, None), steps=2, engine=eng, plain=plain,
                                     rejected=(0, 2))
    assert set(out) >= {"rejected_0", "rejected_2", "rejected_1_at_first_block", "per_rejected_draw_s"}
    assert out["blocks_scored"] == 4                    # 48 frames: 4 blocks, fewer than start_blocks
    assert [m.values for m in made] == [[], [], []]     # every forced score used: no draw more, none fewer
    assert "start_score" not in vars(pipe)              # the method is the pipeline's own again


# ------------------------------------------------------------------ a caption per person

PER_PERSON = [{"text": "first part", "text2": "person two waits", "seconds": 2.0},
              {"text1": "person one walks", "text2": "person two waits", "seconds": 1.2},  # only person 1's changes
              {"text1": "person one walks", "text2": "person two runs", "seconds": 0.8},   # only person 2's changes
              {"text": "together", "seconds": 0.8}]                                       # back to one caption


@pytest.mark.parametrize("m", MASKS, ids=lambda m: "-".join(str(v) for v in m.values()))
def test_equal_to_uncached_with_a_caption_per_person(model, m):
    segs = [dict(s, **m) for s in PER_PERSON]
    ref, out, eng = both(model, segs)
    assert rel(out, ref) < TOL
    assert eng.stats["calls"] > 0
    # the captions are really per person: giving person 2 person 1's caption changes the result
    ref_shared, _, _ = both(model, [dict(s, text2=s.get("text1") or s.get("text")) for s in segs[:1]])
    assert rel(ref_shared, ref[:, :ref_shared.shape[1]]) > 10 * TOL


def test_equal_to_uncached_with_a_caption_per_person_in_reaction_mode(model):
    observed = torch.randn(24 * 3, 8, generator=torch.Generator().manual_seed(6))
    segs = [{"text": "react", "text2": "step back", "seconds": 1.6, "mask": "reactive", "reactor": 2},
            {"text1": "push", "text2": "fall", "seconds": 1.2, "mask": "reactive", "reactor": 2, "one_way": True}]
    ref, out, _ = both(model, segs, observed=observed, observed_person=1)
    assert rel(out, ref) < TOL
    ref, out, _ = both(model, segs, observed=observed, observed_person=1, cfg_scale=1.0)
    assert rel(out, ref) < TOL


# ------------------------------------------------------------------ weight formats

@pytest.mark.parametrize("precision,tol", [("fp16", 0.02), ("int8", 0.05)])
def test_reduced_precisions_are_close_but_not_fp32(model, precision, tol):
    segs = [{"text": "a", "seconds": 1.6}, {"text": "b", "seconds": 0.8, "mask": "leader_follower", "delta": 3}]
    ref, out, eng = both(model, segs, engine_kw={"precision": precision})
    err = rel(out, ref)
    assert eng.precision == precision
    assert 1e-6 < err < tol                            # really reduced (not silently fp32), and close
    fp32 = StreamEngine(model, threads=1).weight_bytes()
    assert eng.weight_bytes() < (0.6 if precision == "fp16" else 0.4) * fp32


def test_fp32_through_onednn_and_the_batched_matmul(model, monkeypatch):
    """fp32 on the CPU runs oneDNN's Linear on per-person views of the stacks where the op works (no
    copy of the weights); the batched matmul (onednn=False, the GPU's path) stays exact too."""
    import intercmdm_core.sampling.engine as engine_mod
    segs = [{"text": "a", "seconds": 1.6, "mask": "leader_follower", "delta": 4}, {"text": "b", "seconds": 0.8}]
    ref, out, eng = both(model, segs)
    assert eng.onednn == _can_onednn_fp32() and rel(out, ref) < TOL
    if eng.onednn:
        w = eng.stack[0][(0, 1)]["wqkv"]
        assert isinstance(w, tuple) and len(w) == 2 and w[0].dtype == torch.float32
        assert w[0].untyped_storage().data_ptr() == w[1].untyped_storage().data_ptr()   # views of one stack
    _, out2, eng2 = both(model, segs, engine_kw={"onednn": False})
    assert not eng2.onednn and isinstance(eng2.stack[0][(0, 1)]["wqkv"], torch.Tensor)
    assert rel(out2, ref) < TOL and eng2.weight_bytes() == eng.weight_bytes()
    monkeypatch.setattr(engine_mod, "_can_onednn_fp32", lambda: False)     # a build without the op
    assert not StreamEngine(model, threads=1).onednn
    with pytest.raises(ValueError, match="oneDNN fp32 path"):
        StreamEngine(model, threads=1, precision="bf16", onednn=True)


def test_fp32_prepacked_weights(model, monkeypatch):
    """fp32 on oneDNN: the default prepacks every matmul weight but q|k|v (a copy of their own, in
    oneDNN's layout); 'all' and () too; the latents equal the views' (the same kernel's math)."""
    import intercmdm_core.sampling.engine as engine_mod
    from intercmdm_core.sampling.engine import PREPACK_DEFAULT, _can_prepack
    if not (_can_onednn_fp32() and _can_prepack(torch.float32)):
        pytest.skip("this torch build has no oneDNN fp32 Linear")
    segs = [{"text": "a", "seconds": 1.6, "mask": "leader_follower", "delta": 4}, {"text": "b", "seconds": 0.8}]
    ref, views, eng0 = both(model, segs, engine_kw={"prepack": ()})
    assert eng0.prepack_fp32 == () and isinstance(eng0.stack[0][(0, 1)]["wf2"][0], torch.Tensor)
    for arg, names in ((None, PREPACK_DEFAULT), ("all", engine_mod._MATMULS)):
        _, out, eng = both(model, segs, engine_kw={"prepack": arg})
        assert eng.prepack_fp32 == tuple(names)
        w = eng.stack[0][(0, 1)]
        for name in engine_mod._MATMULS:            # a prepacked weight is oneDNN's copy; the rest are views
            assert w[name][0].is_mkldnn == (name in names), name
        assert rel(out, views) < 1e-6 and rel(out, ref) < TOL
    assert "wqkv" not in PREPACK_DEFAULT
    with pytest.raises(ValueError, match="unknown matmul"):
        StreamEngine(model, threads=1, prepack=("wq",))
    with pytest.raises(ValueError, match="'all' or None"):
        StreamEngine(model, threads=1, prepack="some")
    with pytest.raises(ValueError, match="oneDNN fp32 path"):
        StreamEngine(model, threads=1, onednn=False, prepack=("wf2",))
    assert StreamEngine(model, threads=1, onednn=False).prepack_fp32 == ()
    monkeypatch.setattr(engine_mod, "_can_prepack", lambda *dtype: False)     # a build without it
    assert StreamEngine(model, threads=1).prepack_fp32 == ()


def test_int8_uses_torch_dynamic_quantization(model):
    eng = StreamEngine(model, threads=1, precision="int8")
    w = eng.stack[0][(0, 1)]["wqkv"]
    assert len(w) == 2 and all(type(m).__name__ == "Linear" and "quantized" in type(m).__module__ for m in w)
    assert w[0].weight().dtype == torch.qint8


def test_the_gpu_matmul_path_on_cpu(model, monkeypatch):
    """On a GPU, bf16 and fp16 run the plain batched matmul (no oneDNN prepacking): the same code runs
    here with prepacking switched off and must match fp32 to reduced-precision rounding."""
    import intercmdm_core.sampling.engine as engine_mod
    monkeypatch.setattr(engine_mod, "_can_prepack", lambda *dtype: False)
    segs = [{"text": "a", "seconds": 1.6, "mask": "leader_follower", "delta": 4}, {"text": "b", "seconds": 0.8}]
    for precision, tol in (("bf16", 0.05), ("fp16", 0.02)):
        ref, out, eng = both(model, segs, engine_kw={"precision": precision})
        assert not eng.prepacked and isinstance(eng.stack[0][(0, 1)]["wqkv"], torch.Tensor)
        assert eng.stack[0][(0, 1)]["wqkv"].dtype == eng.cdt
        assert 1e-6 < rel(out, ref) < tol


def test_precision_errors(model):
    with pytest.raises(ValueError, match="precision: must be one of"):
        StreamEngine(model, precision="int4")
    meta = DSCausalDiT(DiTConfig(latent_dim=8, hidden=32, layers=1, heads=2, text_dim=16, freq_dim=32)).to("meta")
    with pytest.raises(ValueError, match="CPU only"):
        StreamEngine(meta, precision="int8")


def test_pipeline_engine_per_precision():
    from intercmdm_core.pipeline import InterCMDMPipeline
    pipe = InterCMDMPipeline.from_config(InterCMDMConfig.preset("tiny"), seed=0)
    assert pipe.precision == "fp32" and pipe.engine().precision == "fp32"
    pipe.precision = "int8"
    assert pipe.engine().precision == "int8" and pipe.engine() is pipe.engine()
    assert pipe.engine("fp32").precision == "fp32"


def test_levels_are_prepared_once_per_segment(model):
    """The sampler hands the engine its noise levels up front: every level table exists before the
    first forward (one batched modulation per layer instead of one per new level), same result."""
    eng = StreamEngine(model, threads=1)
    seen = []
    orig = eng.level_index

    def spy(values):
        seen.append(len(eng._levels))
        return orig(values)
    eng.level_index = spy
    segs = [{"text": "a", "seconds": 1.6}]
    tl = parse_timeline({"segments": segs})
    out = rollout(model, encode, tl, denoiser_factory=eng, **KW).latents
    ref = rollout(model, encode, tl, **KW).latents
    assert seen[0] == 0 and set(seen[1:]) == {KW["steps"] + 1}      # the prepare call, then lookups only
    assert rel(out, ref) < TOL


def test_fp32_engine_shares_its_weights_with_the_model(tmp_path):
    """The fp32 engine's stacked weights are the model's (one copy, not two): same storage, the
    uncached sampler unchanged, saving and loading unchanged, weights loaded later reach the engine."""
    from intercmdm_core.pipeline import InterCMDMPipeline
    torch.manual_seed(1)
    m = DSCausalDiT(DiTConfig(latent_dim=8, hidden=32, layers=2, heads=2, text_dim=16, freq_dim=32)).eval()
    with torch.no_grad():
        for p in m.parameters():
            p.normal_(0, 0.2)
    segs = [{"text": "a", "seconds": 1.6}]
    tl = parse_timeline({"segments": segs})
    before = rollout(m, encode, tl, **KW).latents
    state = {k: v.clone() for k, v in m.state_dict().items()}
    eng = StreamEngine(m, threads=1)
    assert eng.shares_weights
    q = m.layers[0].persons[1].q.weight
    wqkv = eng.stack[0][(0, 1)]["wqkv"]                # oneDNN's path: a tuple of per-person views
    wqkv = wqkv[1] if isinstance(wqkv, tuple) else wqkv
    assert q.untyped_storage().data_ptr() == wqkv.untyped_storage().data_ptr()
    assert all(torch.equal(v, state[k]) for k, v in m.state_dict().items())
    assert torch.equal(rollout(m, encode, tl, **KW).latents, before)
    assert rel(rollout(m, encode, tl, denoiser_factory=eng, **KW).latents, before) < TOL
    # weights loaded into the model later are the engine's too: the views at once, the prepacked
    # copies (oneDNN's fp32 path) at the next segment
    other = {k: v + 0.01 for k, v in state.items()}
    m.load_state_dict(other)
    wqkv = eng.stack[1][(0, 1)]["wqkv"]
    wqkv = wqkv[0] if isinstance(wqkv, tuple) else wqkv[0].t()       # [dout, din] either way
    assert torch.equal(wqkv[:32], other["layers.1.persons.0.q.weight"])
    after = rollout(m, encode, tl, **KW).latents
    assert rel(after, before) > 1e-3
    assert eng.rebuilds == 0
    assert rel(rollout(m, encode, tl, denoiser_factory=eng, **KW).latents, after) < TOL
    assert eng.rebuilds == 1                              # rebuilt once, at the first segment after the load
    # a second engine over the same model re-points its weights; neither rebuilds the other
    eng2 = StreamEngine(m, threads=1)
    for e in (eng, eng2, eng, eng2):
        assert rel(rollout(m, encode, tl, denoiser_factory=e, **KW).latents, after) < TOL
    assert (eng.rebuilds, eng2.rebuilds) == (1, 0)
    # a pipeline that holds such a model still saves and reloads the same numbers
    pipe = InterCMDMPipeline.from_config(InterCMDMConfig.preset("tiny"), seed=0)
    ref = {k: v.clone() for k, v in pipe.dit.state_dict().items()}
    pipe.engine()
    back = InterCMDMPipeline.from_checkpoint(pipe.save(tmp_path / "ck"))
    assert all(torch.equal(v, ref[k]) for k, v in back.dit.state_dict().items())
    # opting out keeps the model's own tensors
    m2 = DSCausalDiT(DiTConfig(latent_dim=8, hidden=32, layers=1, heads=2, text_dim=16, freq_dim=32))
    w = m2.layers[0].persons[0].q.weight
    assert not StreamEngine(m2, threads=1, share_weights=False).shares_weights
    assert m2.layers[0].persons[0].q.weight is w


def test_fp32_engine_shares_layer_by_layer(monkeypatch):
    """Each layer's model weights become views of its stacks before the next layer is stacked, so the
    old weights are freed one layer at a time (the build's transient is one layer's weights; all at
    once, 160 MiB for Base, it was the peak RSS of a generating process)."""
    import intercmdm_core.sampling.engine as E
    torch.manual_seed(2)
    m = DSCausalDiT(DiTConfig(latent_dim=8, hidden=32, layers=3, heads=2, text_dim=16, freq_dim=32)).eval()
    own = [lay.persons[0].q.weight.untyped_storage().data_ptr() for lay in m.layers]
    shared_when_stacked, orig = [], E._stack_layer

    def spy(layer, cdt):
        shared_when_stacked.append([lay.persons[0].q.weight.untyped_storage().data_ptr() != own[i]
                                    for i, lay in enumerate(m.layers)])
        return orig(layer, cdt)

    monkeypatch.setattr(E, "_stack_layer", spy)
    StreamEngine(m, threads=1)
    assert shared_when_stacked == [[i < n for i in range(3)] for n in range(3)]


def test_process_memory_settings():
    """The core's own processes (CLI, worker) use one malloc arena; both helpers are no-ops without glibc."""
    import ctypes
    import platform

    from intercmdm_core import runtime
    glibc = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"
    assert runtime.single_malloc_arena() is glibc
    runtime.return_freed_memory()
    if glibc:
        assert runtime._libc() is not None and isinstance(runtime._libc(), ctypes.CDLL)
    import unittest.mock as mock
    with mock.patch.object(runtime, "_libc", lambda: None):
        assert runtime.single_malloc_arena() is False
        runtime.return_freed_memory()


@pytest.mark.parametrize("m", [dict(mask="simultaneous"), dict(mask="independent")], ids=lambda m: m["mask"])
@pytest.mark.parametrize("hop", [1, 2])
def test_the_first_block_alone_equal_to_uncached(model, m, hop):
    """The first segment's first block alone (sampler first_alone): the engine gives the uncached
    sampler's latents, which are the pyramid's."""
    segs = [dict(m, text="first part", seconds=2.0), dict(m, text="second part", seconds=1.2)]
    ref, out, eng = both(model, segs, window_hop=hop, first_alone=True)
    assert rel(out, ref) < TOL
    assert rel(out, both(model, segs, window_hop=hop)[0]) < TOL
