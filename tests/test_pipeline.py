"""Pipeline, checkpoints, timeline JSON and the `intercmdm generate` command."""
import json

import numpy as np
import pytest
import torch

from intercmdm_core.checkpoint import CheckpointError
from intercmdm_core.cli import main
from intercmdm_core.config import InterCMDMConfig
from intercmdm_core.pipeline import InterCMDMPipeline, Motion
from intercmdm_core.rollout import RolloutState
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
    assert [f for f, _ in blocks] == list(range(0, 72, 12)) and all(s == (2, 12, 22, 3) for _, s in blocks)
    first = pipe.generate(parse_timeline({"segments": TL["segments"][:2]}), seed=3)
    state = RolloutState.from_bytes(first.state.to_bytes())
    rest = pipe.generate(parse_timeline({"segments": TL["segments"][2:]}), state=state)
    assert rest.start_frame == 60
    assert np.abs(np.concatenate([first.joints, rest.joints], 1) - whole.joints).max() < 1e-5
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
    bad = tmp_path / "bad.json"
    bad.write_text('{"segments": [{"text": "a", "seconds": -1}]}')
    assert main(["generate", "--timeline", str(bad), "--out", str(out), "--checkpoint", str(tiny_ckpt)]) == 2
    assert "positive" in capsys.readouterr().err
    assert main(["generate", "--timeline", str(tl), "--out", str(out), "--checkpoint", str(tmp_path / "x")]) == 2
    assert "no such checkpoint" in capsys.readouterr().err
