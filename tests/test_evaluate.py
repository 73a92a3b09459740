"""`intercmdm eval recon | long-horizon | t2m` and `intercmdm data-check` (intercmdm_core/eval/commands.py)."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from intercmdm_core.eval import commands as E
from intercmdm_core.motion import features as F
from intercmdm_core.cli.main import main
from intercmdm_core.config import InterCMDMConfig
from intercmdm_core.pipeline import InterCMDMPipeline
from intercmdm_core.motion.skeleton import JOINT_NAMES, PARENTS, REST_OFFSETS
from intercmdm_core.timeline import Timeline, parse_timeline
from intercmdm_core.model.vae import pad_to_multiple

CMU_UNIT = 0.056444
BONES = json.loads((Path(__file__).resolve().parents[1] / "presets" / "bone_maps" / "cmu_bvh.json")
                   .read_text())["joints"]
TIMELINE = {"segments": [{"text": "walk", "seconds": 0.4},
                         {"text": "shake hands", "seconds": 0.8},
                         {"text": "squat", "seconds": 0.4, "mask": "independent"}]}


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "tiny"
    InterCMDMPipeline.from_config(InterCMDMConfig.preset("tiny"), seed=0).save(path)
    return path


@pytest.fixture(scope="module")
def pipe(tiny_ckpt):
    return InterCMDMPipeline.from_checkpoint(tiny_ckpt)


@pytest.fixture(scope="module")
def runs(pipe):
    tl = parse_timeline(TIMELINE)
    return tl, {s: E.run_strategy(pipe, s, tl, steps=2, seed=3) for s in E.STRATEGIES}


def _json(capsys):
    return json.loads(capsys.readouterr().out)


# ----------------------------------------------------------------------------- BVH written here

def write_bvh(path, frames, root_x0=0.0, yaw=0.0):
    """A BVH with the 22 SMPL joints under their CMU (MotionBuilder) names, offsets in CMU units:
    a walk along its facing with swinging legs and arms (ZYX Euler channels, degrees)."""
    names = [BONES[n][0] for n in JOINT_NAMES]
    kids = {j: [k for k in range(22) if PARENTS[k] == j] for j in range(22)}
    lines = ["HIERARCHY"]

    def emit(j, depth):
        ind = "  " * depth
        off = np.asarray(REST_OFFSETS[j]) / CMU_UNIT if j else np.zeros(3)
        lines.append(f"{ind}{'ROOT' if j == 0 else 'JOINT'} {names[j]}")
        lines.append(ind + "{")
        lines.append(f"{ind}  OFFSET {off[0]:.6f} {off[1]:.6f} {off[2]:.6f}")
        ch = "Xposition Yposition Zposition " if j == 0 else ""
        lines.append(f"{ind}  CHANNELS {6 if j == 0 else 3} {ch}Zrotation Yrotation Xrotation")
        for k in kids[j]:
            emit(k, depth + 1)
        if not kids[j]:
            lines.extend([f"{ind}  End Site", ind + "  {", f"{ind}    OFFSET 0 1 0", ind + "  }"])
        lines.append(ind + "}")

    emit(0, 0)
    t = np.arange(frames) / 30.0
    rows = np.zeros((frames, 6 + 21 * 3))
    fwd = np.array([np.sin(np.radians(yaw)), np.cos(np.radians(yaw))])
    rows[:, 0] = (root_x0 + 1.2 * t * fwd[0]) / CMU_UNIT
    rows[:, 1] = 0.95 / CMU_UNIT
    rows[:, 2] = (1.2 * t * fwd[1]) / CMU_UNIT
    rows[:, 4] = yaw
    swing = 25.0 * np.sin(2 * np.pi * t)
    for j, sign in ((1, 1), (2, -1), (16, -1), (17, 1)):         # hips and shoulders swing (X rotation)
        rows[:, 6 + (j - 1) * 3 + 2] = sign * swing
    rows[:, 6 + (4 - 1) * 3 + 2] = 20 + 15 * np.sin(2 * np.pi * t)  # left knee bends
    lines += ["MOTION", f"Frames: {frames}", "Frame Time: 0.0333333"]
    lines += [" ".join(f"{v:.5f}" for v in r) for r in rows]
    Path(path).write_text("\n".join(lines) + "\n")
    return Path(path)


class PerfectAutoencoder:
    """Stands in for a pipeline whose VAE reconstructs exactly: latents are the padded features."""
    def encode_features(self, f):
        return pad_to_multiple(torch.as_tensor(f), 4)[0]

    def decode_latents(self, lat):
        j, r = F.decode(lat.double().numpy())
        return j[..., :-1, :, :], r[..., :-1, :, :, :]


def test_reconstruct_is_frame_aligned():
    """With a perfect autoencoder the MPJPE is 0: decoded frame t is compared with input frame t."""
    rng = np.random.default_rng(0)
    j = np.cumsum(rng.normal(0, 0.01, (2, 23, 22, 3)), axis=1)
    dec = E.reconstruct(PerfectAutoencoder(), j)
    assert dec.shape == (2, 22, 22, 3)                   # T - 1 frames: the positions the features hold
    np.testing.assert_allclose(dec, j[:, :22], atol=1e-9)
    item = E.recon_item(PerfectAutoencoder(), "x", j[0])
    assert item["kind"] == "single" and item["frames"] == 22 and item["mpjpe"]["overall"] < 1e-9
    with pytest.raises(ValueError, match="joints"):
        E.reconstruct(PerfectAutoencoder(), j[0, :1])


def test_eval_recon_bvh_pair_single_and_separate(tiny_ckpt, tmp_path, capsys):
    a = write_bvh(tmp_path / "a.bvh", 40)
    b = write_bvh(tmp_path / "b.bvh", 37, root_x0=1.2, yaw=180.0)
    assert main(["eval", "recon", "--bvh", str(a), str(b), "--checkpoint", str(tiny_ckpt)]) == 0
    out = _json(capsys)
    item = out["items"][0]
    assert item["kind"] == "pair" and item["name"] == "a+b" and item["frames"] == 36   # common 37, minus 1
    m = out["mpjpe"]
    assert set(m) == {"person1", "person2", "overall"} and out["frames"] == 36
    assert all(np.isfinite(v) and v > 0 for v in m.values())
    assert m["overall"] == pytest.approx((m["person1"] + m["person2"]) / 2)
    assert out["summary"]["items"] == 1 and out["model_id"]

    assert main(["eval", "recon", "--bvh", str(a), "--checkpoint", str(tiny_ckpt)]) == 0
    single = _json(capsys)
    assert single["items"][0]["kind"] == "single" and set(single["mpjpe"]) == {"person1", "overall"}
    assert single["frames"] == 39

    assert main(["eval", "recon", "--bvh", str(a), str(b), str(a), "--separate",
                 "--checkpoint", str(tiny_ckpt)]) == 0
    sep = _json(capsys)
    assert [i["frames"] for i in sep["items"]] == [39, 36, 39] and "mpjpe" not in sep
    assert sep["summary"]["mean_mpjpe"] == pytest.approx(np.mean([i["mpjpe"]["overall"] for i in sep["items"]]))
    # errors: three files without --separate, a missing file
    assert main(["eval", "recon", "--bvh", str(a), str(b), str(a), "--checkpoint", str(tiny_ckpt)]) == 2
    assert main(["eval", "recon", "--bvh", str(tmp_path / "nope.bvh"), "--checkpoint", str(tiny_ckpt)]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_eval_recon_on_real_cmu(tiny_ckpt, shared_data, capsys):
    cmu = shared_data / "cmu"
    assert main(["eval", "recon", "--data", f"cmu:{cmu}", "--names", "20_04+21_04",
                 "--checkpoint", str(tiny_ckpt)]) == 0
    out = _json(capsys)
    assert out["items"][0]["files"] == ["20_04_30fps.bvh", "21_04_30fps.bvh"]
    assert out["frames"] == 61 and np.isfinite(out["mpjpe"]["overall"])
    assert main(["eval", "recon", "--bvh", str(cmu / "single" / "002_01.bvh"),
                 "--checkpoint", str(tiny_ckpt)]) == 0
    assert _json(capsys)["items"][0]["kind"] == "single"


# ----------------------------------------------------------------------------- long horizon

def test_long_horizon_strategies_frames_boundaries_metrics(runs):
    _, res = runs
    for s, lh in res.items():
        assert lh.strategy == s and lh.joints.shape == (2, 48, 22, 3) and lh.rotations.shape == (2, 48, 22, 3, 3)
        assert lh.boundaries == [0, 12, 36, 48]
        assert lh.captions == ["walk", "shake hands", "squat"]
        assert lh.masks == ["simultaneous", "simultaneous", "independent"]
        m = lh.metrics()
        assert np.isfinite(m["pos_disc"]) and np.isfinite(m["bnb_ratio"]) and m["within_segment_jump"] > 0
        assert np.isnan(m["skating"]) or np.isfinite(m["skating"])
        assert np.isfinite(lh.joints).all()
    # segment 0 is generated from scratch with the run's seed by every strategy
    for s in ("naive", "composition"):
        np.testing.assert_allclose(res[s].joints[:, :12], res["latent"].joints[:, :12], atol=1e-5)
    # the later segments differ (other context / seeds)
    assert not np.allclose(res["naive"].joints[:, 12:], res["latent"].joints[:, 12:])
    assert not np.allclose(res["composition"].joints[:, 12:], res["latent"].joints[:, 12:])


def test_latent_rollout_is_one_decoding_of_one_latent_sequence(pipe, runs):
    tl, res = runs
    m = pipe.generate(tl, steps=2, seed=3, cleanup=False)
    joints, _ = pipe.decode_latents(m.state.latents)   # no boundary special-casing anywhere
    np.testing.assert_allclose(res["latent"].joints, joints, atol=1e-4)


def test_naive_segments_are_independent_generations(pipe, runs):
    tl, res = runs
    for i, (a, b) in enumerate(((0, 12), (12, 36), (36, 48))):
        alone = pipe.generate(Timeline([tl.segments[i]]), steps=2, seed=3 + i, cleanup=False)
        np.testing.assert_allclose(res["naive"].joints[:, a:b], alone.joints, atol=1e-5)
        assert np.allclose(alone.joints[0, 0, 0, [0, 2]], res["naive"].joints[0, a, 0, [0, 2]], atol=1e-5)


def test_composition_prefix_reencoding(pipe, runs):
    _, res = runs
    j = res["latent"].joints
    ctx = E.reencode_prefix(pipe, j, 24)
    assert ctx.shape == (2, 6, pipe.config.dit.latent_dim)              # 24 frames = 6 latent steps
    assert E.reencode_prefix(pipe, j[:, :12], 24).shape[1] == 3           # shorter history: 1 block
    # exactly the features of the last 24 frames (+ one extrapolated frame for the last velocity)
    ext = np.concatenate([j[:, -24:], 2 * j[:, -1:] - j[:, -2:-1]], axis=1).astype(np.float64)
    ref = pipe.encode_features(F.encode(ext).astype(np.float32))
    torch.testing.assert_close(ctx, ref)
    with pytest.raises(ValueError, match="prefix_blocks"):
        E.composition(pipe, parse_timeline(TIMELINE), steps=1, prefix_blocks=0)


def test_long_horizon_needs_two_segments(pipe):
    with pytest.raises(ValueError, match="at least 2"):
        E.latent_rollout(pipe, parse_timeline([{"text": "walk", "seconds": 0.4}]))


def test_cli_long_horizon(tiny_ckpt, tmp_path, capsys):
    tl = tmp_path / "t.json"
    tl.write_text(json.dumps({"segments": TIMELINE["segments"][:2]}))
    assert main(["eval", "long-horizon", "--timeline", str(tl), "--strategy", "latent",
                 "--strategy", "naive,composition", "--steps", "1", "--seed", "1",
                 "--checkpoint", str(tiny_ckpt), "--save-dir", str(tmp_path / "new" / "dir")]) == 0
    out = _json(capsys)
    assert list(out["strategies"]) == ["latent", "naive", "composition"]
    assert out["steps"] == 1 and out["seed"] == 1 and out["segments"] == 2 and out["prefix_blocks"] == 2
    for row in out["strategies"].values():
        assert row["frames"] == 36 and row["boundaries"] == [0, 12, 36]
        assert row["pos_disc"] is not None and row["bnb_ratio"] is not None
        assert {"skating", "within_segment_jump", "seconds"} <= set(row)
    from intercmdm_core.pipeline import Motion
    assert Motion.load_npz(tmp_path / "new" / "dir" / "composition.npz").boundaries == [0, 12, 36]
    capsys.readouterr()
    assert main(["eval", "long-horizon", "--timeline", str(tl), "--checkpoint", str(tiny_ckpt),
                 "--save-dir", str(tl)]) == 2                                   # a file in the way
    assert "exists and is not a folder" in capsys.readouterr().err


def test_cli_errors(tiny_ckpt, tmp_path, capsys):
    tl = tmp_path / "t.json"
    tl.write_text(json.dumps(TIMELINE))
    with pytest.raises(SystemExit) as exc:
        main(["eval", "long-horizon", "--timeline", str(tl), "--strategy", "latent,magic"])
    assert exc.value.code == 2 and "unknown strategy magic" in capsys.readouterr().err
    one = tmp_path / "one.json"
    one.write_text(json.dumps({"segments": TIMELINE["segments"][:1]}))
    assert main(["eval", "long-horizon", "--timeline", str(one), "--checkpoint", str(tiny_ckpt)]) == 2
    assert "at least 2" in capsys.readouterr().err
    assert main(["eval", "nonsense"]) == 2
    assert main(["eval", "long-horizon", "--timeline", str(tl), "--checkpoint", str(tmp_path / "none")]) == 2
    with pytest.raises(SystemExit):
        main(["eval", "recon", "--checkpoint", str(tiny_ckpt)])               # --bvh or --data needed
    assert main(["eval", "recon", "--data", "bogus:/x", "--checkpoint", str(tiny_ckpt)]) == 2
    assert "KIND:PATH" in capsys.readouterr().err


def test_t2m_refuses_without_a_real_evaluator(tmp_path, capsys):
    assert main(["eval", "t2m", "--data", f"interhuman:{tmp_path}"]) == 2
    err = capsys.readouterr().err
    assert "--evaluator is required" in err and "InterGen" in err and "random weights" in err
    assert main(["eval", "t2m", "--evaluator", str(tmp_path / "missing.ckpt"),
                 "--data", f"interhuman:{tmp_path}"]) == 2
    assert "does not exist" in capsys.readouterr().err
    fake = tmp_path / "interclip.ckpt"
    fake.write_bytes(b"not a checkpoint")
    assert main(["eval", "t2m", "--evaluator", str(fake)]) == 2
    assert "interhuman:ROOT is required" in capsys.readouterr().err
    assert main(["eval", "t2m", "--evaluator", str(fake), "--data", f"cmu:{tmp_path}"]) == 2
    assert "must be interhuman" in capsys.readouterr().err
    assert main(["eval", "t2m", "--evaluator", str(fake), "--data", f"interhuman:{tmp_path}",
                 "--mm-repeats", "5", "--mm-times", "10"]) == 2
    assert main(["eval", "t2m", "--evaluator", str(fake), "--data", f"interhuman:{tmp_path}"]) == 2
    assert str(fake) in capsys.readouterr().err                # unreadable evaluator, named


# ----------------------------------------------------------------------------- InterHuman files

def _rest_pose():
    j = np.zeros((22, 3))
    for k in range(1, 22):
        j[k] = j[PARENTS[k]] + np.asarray(REST_OFFSETS[k])
    return j - [0, j[:, 1].min(), 0]


def _write_interhuman(root, n_ids=2, frames=40, broken=True):
    for sub in ("motions_processed/person1", "motions_processed/person2", "annots", "split"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    rest, ids = _rest_pose(), []
    for i in range(n_ids):
        ident = str(i + 1)
        for p, x in ((1, 0.0), (2, 1.0)):
            yup = np.repeat(rest[None], frames, 0) + [x, 0, 0]
            yup[:, :, 2] += np.linspace(0, 0.5, frames)[:, None]
            raw = np.zeros((frames, 492), np.float32)
            raw[:, :66] = (yup @ F.ZUP_TO_YUP).reshape(frames, 66)       # y-up -> InterHuman's z-up
            raw[:, 186:312] = np.tile([1, 0, 0, 0, 1, 0], 21)
            np.save(root / f"motions_processed/person{p}/{ident}.npy", raw)
        (root / "annots" / f"{ident}.txt").write_text(f"two people walk {i}\nanother caption\n")
        ids.append(ident)
    if broken:
        (root / "motions_processed/person1/bad.npy").write_bytes(b"\x93NUMPY garbage")
        np.save(root / "motions_processed/person2/bad.npy", np.zeros((40, 492), np.float32))
        (root / "annots" / "bad.txt").write_text("broken\n")
        ids.append("bad")
    (root / "split" / "test.txt").write_text("\n".join(ids) + "\n")
    return root


def test_t2m_inputs_from_interhuman_files(pipe, tmp_path):
    from intercmdm_core.data.interhuman import InterHumanDataset
    ds = InterHumanDataset(_write_interhuman(tmp_path / "ih"), split="test", seq_frames=32)
    assert [i for i, _ in ds.rejected] == ["bad"]
    x = E.t2m_inputs(pipe, ds, mm_texts=1, mm_repeats=2, steps=1)
    assert x["gen_features"].shape == x["gt_features"].shape == (2, 32, 2, 262)
    assert x["gen_captions"] == ["two people walk 0", "two people walk 1"]
    assert x["gen_lengths"].tolist() == [32, 32]
    assert x["mm_features"].shape == (1, 2, 32, 2, 262) and np.isfinite(x["mm_features"]).all()
    assert not np.allclose(x["mm_features"][0, 0], x["mm_features"][0, 1])      # distinct seeds


def test_t2m_command_plumbing(tiny_ckpt, tmp_path, monkeypatch, capsys):
    """The command's wiring only (no metric is computed): the evaluator loader and evaluate_t2m are
    stand-ins that record what they are given."""
    from types import SimpleNamespace

    from intercmdm_core.eval import evaluator as ev
    seen = []
    monkeypatch.setattr(ev.InterCLIPEvaluator, "from_checkpoint",
                        classmethod(lambda cls, path, **kw: SimpleNamespace(tokenizer=object(), path=path)))

    def fake_eval(evaluator, **kw):
        seen.append(kw)
        return {"generated": {"fid": float(len(seen)), "mm_dist": 1.0}, "evaluator": str(evaluator.path)}

    monkeypatch.setattr(ev, "evaluate_t2m", fake_eval)
    fake = tmp_path / "interclip.ckpt"
    fake.write_bytes(b"x")
    root = _write_interhuman(tmp_path / "ih", n_ids=3)
    assert main(["eval", "t2m", "--evaluator", str(fake), "--data", f"interhuman:{root}", "--seq-frames", "24",
                 "--batch-size", "2", "--diversity-times", "2", "--mm-texts", "1", "--mm-repeats", "2",
                 "--mm-times", "2", "--steps", "1", "--replications", "2", "--checkpoint", str(tiny_ckpt)]) == 0
    out = _json(capsys)
    assert out["sequences"] == 3 and [r["id"] for r in out["rejected"]] == ["bad"]
    assert out["replications"] == 2 and out["mean"]["fid"] == 1.5 and out["conf95"]["mm_dist"] == 0.0
    kw = seen[0]
    assert kw["gen_features"].shape == kw["gt_features"].shape == (3, 24, 2, 262)
    assert kw["mm_features"].shape == (1, 2, 24, 2, 262) and kw["batch_size"] == 2
    assert not np.allclose(seen[0]["gen_features"], seen[1]["gen_features"])    # new seeds per replication
    np.testing.assert_array_equal(seen[0]["gt_features"], seen[1]["gt_features"])
    # too few sequences for the Diversity protocol: refused before any generation
    assert main(["eval", "t2m", "--evaluator", str(fake), "--data", f"interhuman:{root}",
                 "--checkpoint", str(tiny_ckpt)]) == 2
    assert "--diversity-times" in capsys.readouterr().err


# ----------------------------------------------------------------------------- data check

def test_data_check_cli_on_real_cmu(shared_data, capsys):
    assert main(["data-check", "--data", f"cmu:{shared_data / 'cmu'}"]) == 0
    d = _json(capsys)["datasets"][0]
    assert d["dataset"] == "cmu" and d["pairs"]["sequences"] == 5 and d["singles"]["sequences"] == 57
    assert d["salsa"]["sequences"] == 13 and d["salsa"]["people"] == 26
    assert d["single_more"]["sequences"] == 15 and d["single_mp"]["sequences"] == 76
    assert d["salsa"]["skeletons"]["bone_maps"] == {"daz_bvh": 26}
    assert d["single_more"]["skeletons"]["bone_maps"] == {"daz_bvh": 13, "cmu_3dsmax_bvh": 2}
    assert d["single_mp"]["skeletons"]["tpose_frames_dropped"] == 76
    assert d["total"]["sequences"] == 5 + 13 + 57 + 15 + 76 and d["total"]["rejected"] == 0
    parts = ("pairs", "salsa", "singles", "single_more", "single_mp")
    assert d["total"]["minutes"] == pytest.approx(sum(d[k]["minutes"] for k in parts), abs=5e-3)


def test_data_check_reports_corrupt_files_never_fatal(tmp_path, capsys):
    cmu = tmp_path / "cmu"
    (cmu / "pairs").mkdir(parents=True)
    (cmu / "single").mkdir()
    write_bvh(cmu / "single" / "ok.bvh", 20)
    (cmu / "single" / "corrupt.bvh").write_bytes(b"HIERARCHY\nROOT Hips\n{\n OFFSET 0 0")
    (cmu / "single" / "CLIPS.tsv").write_text("file\tdescription\nok.bvh\twalk\ncorrupt.bvh\tbroken\n")
    ih = _write_interhuman(tmp_path / "ih")
    rc = main(["data-check", "--data", f"cmu:{cmu}", "--data", f"interhuman:{ih}"])
    assert rc == 0
    c, h = _json(capsys)["datasets"]
    assert c["singles"]["sequences"] == 1 and c["singles"]["frames"] == 20
    assert [r["file"] for r in c["singles"]["rejected"]] == ["corrupt.bvh"]
    assert c["pairs"]["rejected"][0]["file"] == "pairs"                   # no PAIRS.tsv: reported
    assert h["sequences"] == 2 and h["frames"] == 80 and h["split"] == "all"
    assert [r["id"] for r in h["rejected"]] == ["bad"] and "unreadable" in h["rejected"][0]["reason"]
    # a dataset that cannot be opened at all is reported too; the exit status says so
    rc = main(["data-check", "--data", f"interhuman:{tmp_path / 'nowhere'}", "--data", f"cmu:{cmu}"])
    out = _json(capsys)["datasets"]
    assert rc == 1 and "error" in out[0] and out[1]["singles"]["sequences"] == 1
    assert main(["data-check", "--data", str(cmu)]) == 2
    # the dataset form of recon on the same folder: every clip, or named ones
    ckpt = tmp_path / "tiny"
    InterCMDMPipeline.from_config(InterCMDMConfig.preset("tiny")).save(ckpt)
    with pytest.warns(UserWarning) as caught:
        assert main(["eval", "recon", "--data", f"cmu:{cmu}", "--checkpoint", str(ckpt)]) == 0
    said = " ".join(str(w.message) for w in caught)
    assert "corrupt.bvh" in said and "PAIRS.tsv" in said                  # skipped, and said so
    out = _json(capsys)
    assert [i["name"] for i in out["items"]] == ["ok"] and out["frames"] == 19
    with pytest.warns(UserWarning):
        assert main(["eval", "recon", "--data", f"cmu:{cmu}", "--names", "ok,no_such_take",
                     "--checkpoint", str(ckpt)]) == 2
    assert "unknown sequence(s) no_such_take" in capsys.readouterr().err


def test_cli_long_horizon_precision(tmp_path, capsys):
    """--precision picks the streaming engine's weight format: int8 gives slightly different motion."""
    import numpy as np
    from intercmdm_core.cli.bench import randomize
    live = InterCMDMPipeline.from_config(InterCMDMConfig.preset("tiny"), seed=0)
    randomize(live.dit, 0)                 # open the gates: the default init gives zero velocity
    tiny_ckpt = live.save(tmp_path / "live")
    tl = tmp_path / "t.json"
    tl.write_text(json.dumps({"segments": TIMELINE["segments"][:2]}))
    joints = {}
    for precision in ("fp32", "int8"):
        d = tmp_path / precision
        d.mkdir()
        assert main(["eval", "long-horizon", "--timeline", str(tl), "--strategy", "latent", "--steps", "2",
                     "--precision", precision, "--checkpoint", str(tiny_ckpt), "--save-dir", str(d)]) == 0
        out = _json(capsys)
        assert out["precision"] == precision and out["strategies"]["latent"]["bnb_ratio"] is not None
        joints[precision] = np.load(d / "latent.npz")["joints"]
    assert np.isfinite(joints["int8"]).all() and not np.array_equal(joints["int8"], joints["fp32"])


def test_recon_diagnosis_splits_root_pose_and_slow_error():
    """An offset of the whole body is root error, all of it slow, and no pose error; an error that
    flips sign every frame is root error too, but hardly any of it slow; a moved hand is pose only."""
    from intercmdm_core.eval.commands import recon_diagnosis
    from intercmdm_core.eval.metrics import slow_part
    rng = np.random.default_rng(0)
    T = 90
    ref = rng.normal(size=(T, 22, 3)) * 0.01 + np.linspace(0, 3, T)[:, None, None] * np.array([0, 0, 1.0])
    ref[..., 1] += 1.0
    shifted = ref + np.array([0.1, 0.0, 0.0])
    d = recon_diagnosis(ref, shifted)
    assert abs(d["root_m"] - 0.1) < 1e-9 and abs(d["root_slow_m"] - 0.1) < 1e-9 and d["pose_m"] < 1e-9
    sign = np.where(np.arange(T) % 2 == 0, 1.0, -1.0)[:, None, None]
    flip = ref + sign * np.array([0.1, 0.0, 0.0])
    d = recon_diagnosis(ref, flip)
    assert abs(d["root_m"] - 0.1) < 1e-9 and d["root_slow_m"] < 0.015 and d["pose_m"] < 1e-9
    hand = ref.copy()
    hand[:, 20, 0] += 0.22
    d = recon_diagnosis(ref, hand)
    assert d["root_m"] < 1e-9 and abs(d["pose_m"] - 0.22 / 22) < 1e-9
    # the moving average itself: a constant stays, a ramp stays away from the edges
    ramp = np.arange(50, dtype=float)[:, None] * np.ones((1, 2))
    avg = slow_part(ramp, 5)
    assert avg.shape == ramp.shape and np.allclose(avg[2:-2], ramp[2:-2])
