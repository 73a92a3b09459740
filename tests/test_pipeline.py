"""Pipeline, checkpoints, timeline JSON and the `intercmdm generate` command."""
import json

import numpy as np
import pytest
import torch

from intercmdm_core.checkpoint import CheckpointError
from intercmdm_core.cli.main import main
from intercmdm_core.config import InterCMDMConfig, SamplerConfig
from intercmdm_core.pipeline import InterCMDMPipeline, Motion
from intercmdm_core.sampling.rollout import RolloutState
from intercmdm_core.timeline import TimelineError, load_timeline, loads_timeline, parse_timeline

TL = {"segments": [{"text": "two people walk", "seconds": 0.8},
                   {"text": "they shake hands", "seconds": 1.2, "mask": "leader_follower", "delta": 5},
                   {"text": "one waves", "seconds": 0.4, "mask": "independent"}]}


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "tiny"
    pipe = InterCMDMPipeline.from_config(InterCMDMConfig.preset("tiny"), seed=0)
    pipe.latent_scale = 0.7
    pipe.save(path)
    return path


def test_config_json_round_trip():
    for name in ("base", "demo", "tiny"):
        cfg = InterCMDMConfig.preset(name)
        assert InterCMDMConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(ValueError, match="unknown keys"):
        InterCMDMConfig.from_dict({"dit": {"wings": 2}})


def test_checkpoint_round_trip(tiny_ckpt):
    pipe = InterCMDMPipeline.from_checkpoint(tiny_ckpt)
    ref = InterCMDMPipeline.from_config(InterCMDMConfig.preset("tiny"), seed=0)
    assert pipe.latent_scale == pytest.approx(0.7)
    for (k, a), (_, b) in zip(pipe.dit.state_dict().items(), ref.dit.state_dict().items()):
        assert torch.equal(a, b), k
    cfg = json.loads((tiny_ckpt / "config.json").read_text())["config"]
    assert InterCMDMConfig.from_dict(cfg) == InterCMDMConfig.preset("tiny")


def test_model_id_covers_every_weight(tmp_path):
    from safetensors.torch import save_file
    from intercmdm_core.checkpoint import model_id
    ids = []
    for i, last in enumerate((0.0, 1.0)):
        d = tmp_path / f"c{i}"
        d.mkdir()
        (d / "config.json").write_text('{"config": {}}')
        # a first tensor far larger than any header, and a last one that differs: a decoder fine-tune
        save_file({"a.first": torch.zeros(100_000), "z.last": torch.full((4,), last)}, str(d / "model.safetensors"))
        ids.append(model_id(d))
    assert ids[0] != ids[1]
    assert model_id(tmp_path / "c0") == ids[0]                        # stable


def _copy(src, dst):
    dst.mkdir()
    for f in src.iterdir():
        (dst / f.name).write_bytes(f.read_bytes())
    return dst


def test_checkpoint_errors_name_the_file(tiny_ckpt, tmp_path):
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        InterCMDMPipeline.from_checkpoint(tmp_path / "nope")
    trunc = _copy(tiny_ckpt, tmp_path / "trunc")
    data = (trunc / "model.safetensors").read_bytes()
    (trunc / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated") as e:
        InterCMDMPipeline.from_checkpoint(trunc)
    assert "model.safetensors" in str(e.value)
    garbage = _copy(tiny_ckpt, tmp_path / "garbage")
    (garbage / "model.safetensors").write_bytes(b"\x00" * 3)
    with pytest.raises(CheckpointError, match="model.safetensors"):
        InterCMDMPipeline.from_checkpoint(garbage)
    badcfg = _copy(tiny_ckpt, tmp_path / "badcfg")
    (badcfg / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="config.json"):
        InterCMDMPipeline.from_checkpoint(badcfg)
    mismatch = _copy(tiny_ckpt, tmp_path / "mismatch")
    payload = json.loads((mismatch / "config.json").read_text())
    payload["config"]["dit"]["hidden"] = 64
    (mismatch / "config.json").write_text(json.dumps(payload))
    with pytest.raises(CheckpointError, match="does not match"):
        InterCMDMPipeline.from_checkpoint(mismatch)
    # the sampler's settings are inference defaults: config.json may retune them, the weights unchanged
    retuned = _copy(tiny_ckpt, tmp_path / "retuned")
    payload = json.loads((retuned / "config.json").read_text())
    payload["config"]["sampler"]["steps"] += 3
    payload["config"]["sampler"]["cfg_scale"] = 1.25
    (retuned / "config.json").write_text(json.dumps(payload))
    sc = InterCMDMPipeline.from_checkpoint(retuned).config.sampler
    assert (sc.steps, sc.cfg_scale) == (payload["config"]["sampler"]["steps"], 1.25)
    nocfg = _copy(tiny_ckpt, tmp_path / "nocfg")
    (nocfg / "config.json").unlink()
    with pytest.raises(CheckpointError, match="missing config.json"):
        InterCMDMPipeline.from_checkpoint(nocfg)


@pytest.mark.parametrize("bad,word", [
    ({"segments": []}, "empty"),
    ({"segments": [{"text": "", "seconds": 1}]}, "text"),
    ({"segments": [{"text": "   ", "seconds": 1}]}, "text"),
    ({"segments": [{"text": "a", "seconds": 0}]}, "positive"),
    ({"segments": [{"text": "a", "seconds": -2}]}, "positive"),
    ({"segments": [{"text": "a", "seconds": 1e9}]}, "absurd"),
    ({"segments": [{"text": "a", "seconds": "4"}]}, "number"),
    ({"segments": [{"text": "a", "seconds": 1, "mask": "dance"}]}, "mask"),
    ({"segments": [{"text": "a", "seconds": 1, "delta": 0}]}, "delta"),
    ({"segments": [{"text": "a", "seconds": 1, "reactor": 3}]}, "reactor"),
    ({"segments": [{"text": "a"}]}, "seconds"),
    ({"segs": []}, "segments"),
    ({"segments": [{"text": "a", "seconds": 1, "colour": "red"}]}, "unknown field"),
])
def test_malformed_timelines(bad, word):
    with pytest.raises(TimelineError, match=word):
        parse_timeline(bad)


def test_invalid_json_and_unreadable_file(tmp_path):
    with pytest.raises(TimelineError, match="invalid JSON"):
        loads_timeline("{ oops")
    with pytest.raises(TimelineError, match="cannot read"):
        load_timeline(tmp_path / "missing.json")


def test_generate_extend_and_npz(tiny_ckpt, tmp_path):
    pipe = InterCMDMPipeline.from_checkpoint(tiny_ckpt)
    blocks = []
    whole = pipe.generate(parse_timeline(TL), seed=3, on_block=lambda f, j: blocks.append((f, j.shape)))
    assert whole.joints.shape == (2, 72, 22, 3) and whole.rotations.shape == (2, 72, 22, 3, 3)
    assert whole.boundaries == [0, 24, 60, 72]
    # the clean-up pass holds the last L frames of each block back until the next one is decoded: the
    # streamed chunks start where the last one ended and cover the take (8, 12, ..., 12, 4 frames)
    L = pipe.config.cleanup.lookahead_frames
    starts, sizes = [f for f, _ in blocks], [s[1] for _, s in blocks]
    assert L == 4 and starts == [0] + list(np.cumsum(sizes)[:-1]) and sum(sizes) == 72
    assert sizes == [12 - L] + [12] * 5 + [L] and all(s[0] == 2 and s[2:] == (22, 3) for _, s in blocks)
    raw_blocks = []
    pipe.generate(parse_timeline(TL), seed=3, cleanup=False, on_block=lambda f, j: raw_blocks.append((f, j.shape)))
    assert [f for f, _ in raw_blocks] == list(range(0, 72, 12)) and all(s == (2, 12, 22, 3) for _, s in raw_blocks)
    for kw in ({"cleanup": False}, {}):
        first = pipe.generate(parse_timeline({"segments": TL["segments"][:2]}), seed=3, **kw)
        state = RolloutState.from_bytes(first.state.to_bytes())
        rest = pipe.generate(parse_timeline({"segments": TL["segments"][2:]}), state=state, **kw)
        assert rest.start_frame == 60 and first.num_frames == 60 and rest.num_frames == 12
        one = whole.joints if kw == {} else pipe.generate(parse_timeline(TL), seed=3, **kw).joints
        diff = np.abs(np.concatenate([first.joints, rest.joints], 1) - one)
        # the model: exactly one run; the pass: the same up to the frames the first call flushed
        # without look-ahead, then it blends into what the extension cleans (a few cm at most)
        assert diff.max() < 1e-5 if kw else (diff[:, :60 - L].max() < 1e-5 and diff.max() < 0.05)
    path = tmp_path / "m.npz"
    whole.save_npz(path)
    back = Motion.load_npz(path)
    assert back.boundaries == whole.boundaries and back.captions == [s["text"] for s in TL["segments"]]


def test_reaction_mode_generates_only_the_reactor(tiny_ckpt):
    pipe = InterCMDMPipeline.from_checkpoint(tiny_ckpt)
    tl = parse_timeline({"segments": [{"text": "react", "seconds": 0.8}]})
    obs = pipe.generate(tl, seed=0).joints[0]
    a = pipe.generate(tl, seed=1, observed=obs)
    b = pipe.generate(tl, seed=2, observed=obs)
    assert a.masks == ["reactive"]
    assert np.abs(a.joints[0] - b.joints[0]).max() < 1e-5       # observed person is fixed
    assert np.abs(a.joints[1] - b.joints[1]).max() > 1e-4       # the reactor is generated
    with pytest.raises(ValueError, match="observed"):
        pipe.generate(parse_timeline({"segments": [{"text": "x", "seconds": 9}]}), observed=obs)


def test_cli_generate(tiny_ckpt, tmp_path, capsys):
    tl = tmp_path / "t.json"
    tl.write_text(json.dumps(TL))
    out = tmp_path / "out.npz"
    rc = main(["generate", "--timeline", str(tl), "--out", str(out), "--checkpoint", str(tiny_ckpt),
               "--steps", "3", "--cfg", "1.5", "--seed", "4", "--state-out", str(tmp_path / "s.st")])
    assert rc == 0
    with np.load(out) as d:
        assert d["joints"].shape == (2, 72, 22, 3) and d["joints"].dtype == np.float32
        assert d["rotations"].shape == (2, 72, 22, 3, 3) and int(d["fps"]) == 30
        assert list(d["boundaries"]) == [0, 24, 60, 72]
    rc = main(["generate", "--timeline", str(tl), "--out", str(tmp_path / "r.npz"), "--checkpoint",
               str(tiny_ckpt), "--observed", str(out), "--steps", "2"])
    assert rc == 0
    rc = main(["generate", "--timeline", str(tl), "--out", str(tmp_path / "q.npz"), "--checkpoint",
               str(tiny_ckpt), "--steps", "2", "--precision", "int8"])
    assert rc == 0 and np.load(tmp_path / "q.npz")["joints"].shape == (2, 72, 22, 3)
    with pytest.raises(SystemExit):
        main(["generate", "--timeline", str(tl), "--out", str(out), "--precision", "int4"])
    bad = tmp_path / "bad.json"
    bad.write_text('{"segments": [{"text": "a", "seconds": -1}]}')
    assert main(["generate", "--timeline", str(bad), "--out", str(out), "--checkpoint", str(tiny_ckpt)]) == 2
    assert "positive" in capsys.readouterr().err
    assert main(["generate", "--timeline", str(tl), "--out", str(out), "--checkpoint", str(tmp_path / "x")]) == 2
    assert "no such checkpoint" in capsys.readouterr().err


# ------------------------------------------------------------------ a caption per person

@pytest.mark.parametrize("bad,words", [
    ({"text": "a", "seconds": 1, "text1": ""}, ["segment 2", "'text1'", "empty"]),
    ({"text": "a", "seconds": 1, "text2": "   "}, ["segment 2", "'text2'", "empty"]),
    ({"text": "a", "seconds": 1, "text1": 3}, ["segment 2", "'text1'", "string", "int"]),
    ({"text": "a", "seconds": 1, "text2": ["x"]}, ["segment 2", "'text2'", "string", "list"]),
    ({"text1": "squat", "seconds": 1}, ["segment 2", "'text' is missing", "person 2"]),
    ({"text2": "walk", "seconds": 1}, ["segment 2", "'text' is missing", "person 1"]),
    ({"seconds": 1}, ["segment 2", "'text' is missing", "person 1 and person 2"]),
    ({"text": "", "text1": "a", "text2": "b", "seconds": 1}, ["segment 2", "'text'", "non-empty"]),
    ({"text": 5, "text1": "a", "text2": "b", "seconds": 1}, ["segment 2", "'text'"]),
])
def test_malformed_per_person_captions(bad, words):
    with pytest.raises(TimelineError) as e:
        parse_timeline({"segments": [{"text": "fine", "seconds": 1}, bad]})
    for w in words:
        assert w in str(e.value), (w, str(e.value))


def test_per_person_caption_rules_and_json_round_trip(tmp_path):
    tl = parse_timeline({"segments": [
        {"text": "walk", "seconds": 1},
        {"text": " two people meet ", "text1": " one waves ", "seconds": 1, "text2": None},
        {"text1": "one person squats", "text2": "the other walks forward", "seconds": 1}]})
    a, b, c = tl.segments
    assert a.captions == ("walk", "walk") and a.label == "walk"
    assert b.captions == ("one waves", "two people meet") and b.label == "two people meet"
    assert c.text is None and c.captions == ("one person squats", "the other walks forward")
    assert c.label == "one person squats | the other walks forward"
    d = tl.to_dict()
    assert d["segments"][0] == {"text": "walk", "seconds": 1.0}                  # the old form, unchanged
    assert d["segments"][2] == {"seconds": 1.0, "text1": "one person squats", "text2": "the other walks forward"}
    tl.save(tmp_path / "t.json")
    assert load_timeline(tmp_path / "t.json") == tl
    assert c.resolved("independent").captions == c.captions
    from pathlib import Path
    own = load_timeline(Path(__file__).resolve().parents[1] / "presets" / "timelines" / "own_captions.json")
    assert [s.captions[0] != s.captions[1] for s in own.segments] == [False, True, True]


def raw_generate(pipe, timeline, **kw):
    """The pipeline's raw output (the decoded model output, nothing done after it). A post-processing
    pass added to `generate` later must be switched off here (e.g. `cleanup=False`): the exact
    independence tests below are about the model, not about a pass that looks at both people."""
    return pipe.generate(timeline, **RAW_OUTPUT, **kw)


RAW_OUTPUT: dict = {"cleanup": False}   # options of `generate` that give its raw output



@pytest.mark.parametrize("cached", [False, True], ids=["uncached", "engine"])
def test_own_caption_only_under_the_independent_mask(open_pipe, cached):
    """Person 1's output does not change, to the bit, when only person 2's caption changes; it does when
    its own changes (and person 2's then stays). Pipeline end to end: text, sampler or engine, VAE."""
    segs = [{"text": "two people stand", "seconds": 0.8, "mask": "independent"},
            {"text1": "one person squats", "text2": "the other walks forward", "seconds": 1.2,
             "mask": "independent"}]

    def run(**second):
        tl = parse_timeline({"segments": [segs[0], dict(segs[1], **second)]})
        return raw_generate(open_pipe, tl, seed=2, steps=3, cfg_scale=2.0, cached=cached).joints

    base = run()
    other2 = run(text2="the other waves")
    other1 = run(text1="one person jumps")
    first = slice(0, 24)                                     # the first segment shares every caption
    assert np.array_equal(other2[0], base[0])
    assert np.abs(other2[1] - base[1]).max() > 1e-3
    assert np.array_equal(other2[1][first], base[1][first])
    assert np.abs(other1[0] - base[0]).max() > 1e-3
    assert np.array_equal(other1[1], base[1])
    # under a mask where the two people see each other, person 2's caption does reach person 1 (the
    # equality above is the mask's doing; the random tiny model's cross-person effect is small)
    inter = parse_timeline({"segments": [dict(segs[1], mask="simultaneous")]})
    inter2 = parse_timeline({"segments": [dict(segs[1], mask="simultaneous", text2="the other waves")]})
    a = raw_generate(open_pipe, inter, seed=2, steps=3, cfg_scale=2.0, cached=cached).joints
    b = raw_generate(open_pipe, inter2, seed=2, steps=3, cfg_scale=2.0, cached=cached).joints
    assert np.abs(a[0] - b[0]).max() > 1e-5


def test_caption_per_person_in_motion_npz_and_extend(open_pipe, tmp_path):
    segs = [{"text": "walk", "seconds": 0.4}, {"text1": "squat", "text2": "wave", "seconds": 0.4}]
    # the model's output (the clean-up pass flushes at the end of a call, so its Extend is not bit-exact)
    whole = raw_generate(open_pipe, parse_timeline({"segments": segs}), seed=1, steps=2)
    assert whole.captions == ["walk", "squat | wave"]
    assert whole.captions1 == ["walk", "squat"] and whole.captions2 == ["walk", "wave"]
    first = raw_generate(open_pipe, parse_timeline({"segments": segs[:1]}), seed=1, steps=2)
    rest = raw_generate(open_pipe, parse_timeline({"segments": segs[1:]}), steps=2,
                        state=RolloutState.from_bytes(first.state.to_bytes()))
    assert np.array_equal(np.concatenate([first.joints, rest.joints], 1), whole.joints)
    assert rest.captions1 == ["walk", "squat"] and rest.captions2 == ["walk", "wave"]
    whole.save_npz(tmp_path / "m.npz")
    back = Motion.load_npz(tmp_path / "m.npz")
    assert (back.captions, back.captions1, back.captions2) == (whole.captions, whole.captions1, whole.captions2)


def test_cli_generate_with_a_caption_per_person(tiny_ckpt, tmp_path, capsys):
    tl = tmp_path / "t.json"
    tl.write_text(json.dumps({"segments": [{"text1": "one person squats", "text2": "the other walks forward",
                                            "seconds": 0.4, "mask": "independent"}]}))
    out = tmp_path / "out.npz"
    assert main(["generate", "--timeline", str(tl), "--out", str(out), "--checkpoint", str(tiny_ckpt),
                 "--steps", "2"]) == 0
    with np.load(out) as d:
        assert list(d["captions1"]) == ["one person squats"] and list(d["captions2"]) == ["the other walks forward"]
        assert list(d["captions"]) == ["one person squats | the other walks forward"]
    tl.write_text(json.dumps({"segments": [{"text": "walk", "text1": "", "seconds": 0.4}]}))
    assert main(["generate", "--timeline", str(tl), "--out", str(out), "--checkpoint", str(tiny_ckpt)]) == 2
    err = capsys.readouterr().err
    assert "segment 1" in err and "'text1'" in err and "empty" in err


def test_window_hop_in_the_config_and_through_generate(open_pipe):
    # a config without the field (every checkpoint saved before it existed) gets the code's default
    cfg = InterCMDMConfig.preset("demo").to_dict()
    del cfg["sampler"]["window_hop"]
    assert InterCMDMConfig.from_dict(cfg).sampler.window_hop == SamplerConfig().window_hop
    for bad in (0, 26, 2.5, True):
        cfg["sampler"]["window_hop"] = bad
        with pytest.raises(ValueError, match="window_hop"):
            InterCMDMConfig.from_dict(cfg)
    # the pipeline passes it to the sampler: a 12-block take past the tiny window of 6 blocks
    sc = open_pipe.config.sampler
    old = sc.window_hop
    segs = [{"text": "walk", "seconds": 2.4}, {"text": "wave", "seconds": 2.4}]
    try:
        out = {}
        for hop in (1, 3):
            sc.window_hop = hop
            out[hop] = open_pipe.generate(parse_timeline({"segments": segs}), seed=1, cleanup=False)
        assert np.abs(out[1].joints - out[3].joints).max() > 1e-4
        ref = open_pipe.generate(parse_timeline({"segments": segs}), seed=1, cleanup=False, cached=False)
        assert np.abs(ref.joints - out[3].joints).max() < 1e-4            # engine == uncached sampler
        first = open_pipe.generate(parse_timeline({"segments": segs[:1]}), seed=1, cleanup=False)
        rest = open_pipe.generate(parse_timeline({"segments": segs[1:]}),
                                  state=RolloutState.from_bytes(first.state.to_bytes()), cleanup=False)
        assert np.abs(np.concatenate([first.joints, rest.joints], 1) - out[3].joints).max() < 1e-5
        # a take continues with its own window whatever the config says now; a state from before the
        # option (no window_hop in its meta) was made with the hard crop and continues with it
        assert first.state.meta["window_hop"] == 3
        sc.window_hop = 1
        rest = open_pipe.generate(parse_timeline({"segments": segs[1:]}),
                                  state=RolloutState.from_bytes(first.state.to_bytes()), cleanup=False)
        assert np.abs(np.concatenate([first.joints, rest.joints], 1) - out[3].joints).max() < 1e-5
        sc.window_hop = 1
        first = open_pipe.generate(parse_timeline({"segments": segs[:1]}), seed=1, cleanup=False)
        del first.state.meta["window_hop"]
        sc.window_hop = 3
        rest = open_pipe.generate(parse_timeline({"segments": segs[1:]}),
                                  state=RolloutState.from_bytes(first.state.to_bytes()), cleanup=False)
        assert rest.state.meta["window_hop"] == 1
        assert np.abs(np.concatenate([first.joints, rest.joints], 1) - out[1].joints).max() < 1e-5
    finally:
        sc.window_hop = old


def test_the_first_block_alone_by_default_without_the_selection(open_pipe):
    """sampler.first_block_alone (default on): with one draw the take's first segment runs its first
    block alone first (its progress count has `steps` iterations more), the same motion to float
    rounding; with the draw selection, or the option off, the plain pyramid."""
    assert SamplerConfig().first_block_alone and InterCMDMConfig.preset("demo").sampler.first_block_alone
    segs = [{"text": "walk, shake hands", "seconds": 0.8}, {"text": "wave", "seconds": 0.4}]
    tl = parse_timeline({"segments": segs})
    sc = open_pipe.config.sampler
    runs = {}
    was = sc.first_block_alone
    try:
        for alone in (True, False):
            sc.first_block_alone = alone
            for draws in (1, 2):
                seen = []
                m = raw_generate(open_pipe, tl, seed=4, steps=3, start_candidates=draws,
                                 on_progress=lambda d, t: seen.append(t))
                runs[alone, draws] = (m.joints, seen[-1])
    finally:
        sc.first_block_alone = was
    steps = 3
    assert runs[True, 1][1] == runs[False, 1][1] + steps              # only the first segment
    assert runs[True, 2][1] == runs[False, 2][1]                      # the selection: the pyramid
    assert np.abs(runs[True, 1][0] - runs[False, 1][0]).max() < 1e-5
