"""The checkpoint comparison (`bench/quality/compare.py`): which evaluations it runs, that it runs them
through the CLI and resumes, and that its table reads the numbers the evaluations wrote."""
import json

import numpy as np
import pytest

from intercmdm_core.eval.commands import physics_report, physics_take


def _standing(T, dx=0.0, speed=0.0):
    from intercmdm_core.motion.skeleton import rest_joints
    j = rest_joints()
    j[:, 1] -= j[:, 1].min() - 0.01
    j = np.repeat(j[None], T, axis=0)
    j[..., 0] += dx
    j[..., 2] += np.arange(T)[:, None] / 30.0 * speed
    return j


def test_the_jobs_cover_every_evaluation(bench_script, tmp_path):
    m = bench_script("quality/compare.py")
    ck = [("a", str(tmp_path)), ("b", str(tmp_path))]
    todo = m.jobs(ck, m.KINDS, tmp_path / "no_cmu")
    names = [rel for rel, _ in todo]
    assert len(names) == len(set(names))
    per = 2 * len(m.PHYSICS) + 2 * len(m.TIMELINES) + 2 * 12 + 3         # no recon without the data
    assert len(todo) == 2 * per and not any("recon" in n or n.startswith("real/") for n in names)
    raw = dict(todo)["a/phys_raw_squats.json"]
    assert raw[:3] == ["eval", "physics", "--generate"] and "--no-cleanup" in raw and raw[-2:] == ["--checkpoint", str(tmp_path)]
    assert "--no-cleanup" not in dict(todo)["b/tl_clean_demo.json"]
    assert dict(todo)["a/caps_raw_11.json"][:4] == ["eval", "captions", "--seed", "11"]
    assert [r for r, _ in m.jobs(ck[:1], ["captions"], tmp_path, caption_seeds=1)] == ["a/caps_raw_0.json",
                                                                                       "a/caps_clean_0.json"]
    assert [r for r, _ in m.jobs(ck[:1], ["long"], tmp_path)] == ["a/long_0.json", "a/long_1.json", "a/long_2.json"]
    with pytest.raises(Exception, match="LABEL"):
        m.checkpoint_arg(str(tmp_path / "missing"))
    assert m.checkpoint_arg(f"v5={tmp_path}") == ("v5", str(tmp_path))
    cfg = dict(m.jobs(ck, ["captions", "recon"], tmp_path, sampler={"b": ["--cfg", "3.0"]}))
    assert cfg["b/caps_raw_0.json"][-2:] == ["--cfg", "3.0"] and "--cfg" not in cfg["a/caps_raw_0.json"]
    assert "--cfg" not in cfg["b/recon.json"]                     # the VAE round trip does not sample
    sh = dict(m.jobs(ck, ["captions", "long"], tmp_path, sampler={"a": ["--shift", "2.0"]}))
    assert sh["a/caps_clean_0.json"][-2:] == ["--shift", "2.0"] and sh["a/long_0.json"][-2:] == ["--shift", "2.0"]
    assert "--shift" not in sh["b/long_0.json"]
    # the flags reach the commands through main() (dry run): LABEL=VALUE per flag, for that label only
    import contextlib
    import io
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert m.main(["--checkpoint", f"a={tmp_path}", "--checkpoint", f"b={tmp_path}", "--only", "long",
                       "--start-candidates", "b=16", "--shift", "b=2", "--dry-run"]) == 0
    lines = dict(ln.split(": ", 1) for ln in buf.getvalue().splitlines())
    assert lines["b/long_0.json"].endswith("--shift 2 --start-candidates 16") or \
        lines["b/long_0.json"].endswith("--start-candidates 16 --shift 2")
    assert "--start-candidates" not in lines["a/long_0.json"]


def test_runs_through_the_cli_resumes_and_reports_failures(bench_script, tmp_path):
    m = bench_script("quality/compare.py")
    np.savez_compressed(tmp_path / "take.npz", joints=np.stack([_standing(20), _standing(20, 1.0, 1.0)]).astype(np.float32),
                        fps=np.int32(30))
    todo = [("x/tl_raw_demo.json", ["eval", "physics", "--motion", str(tmp_path / "take.npz")]),
            ("x/broken.json", ["eval", "physics", "--motion", str(tmp_path / "nope.npz")])]
    out = tmp_path / "out"
    logs = []
    failed = m.run_jobs(todo, out, 2, log=logs.append)
    assert [rel for rel, _ in failed] == ["x/broken.json"]
    d = json.loads((out / "x/tl_raw_demo.json").read_text())
    assert d["takes"][0]["skating_m_s"] == pytest.approx(0.5, abs=1e-5)     # what the CLI measured
    assert m.run_jobs(todo[:1], out, 1, log=logs.append) == [] and "1 of 1 evaluations already done" in logs[-1]


def test_the_table_shows_what_the_evaluations_wrote(bench_script, tmp_path):
    m = bench_script("quality/compare.py")
    folder = tmp_path / "a"
    folder.mkdir()
    for kind, speed in (("raw", 1.0), ("clean", 0.0)):
        for t in m.PHYSICS:
            takes = [physics_take(f"{t}_s{s}", np.stack([_standing(30), _standing(30, 1.0, speed * (s + 1))]))
                     for s in range(2)]
            (folder / f"phys_{kind}_{t}.json").write_text(json.dumps(physics_report(takes)))
    segs = np.stack([_standing(30), _standing(30, 1.0, 1.0)])
    take = physics_take("demo_s0", segs, boundaries=[0, 15, 30], captions=["greet", "salsa"])
    (folder / "tl_clean_demo.json").write_text(json.dumps(physics_report([take])))
    caps = {"passed": 4, "of": 6, "takes": [{"name": "squats", "pass": True}, {"name": "salsa", "pass": False}]}
    (folder / "caps_raw_0.json").write_text(json.dumps(caps))
    (folder / "caps_raw_1.json").write_text(json.dumps(dict(caps, passed=5)))
    for i, r in enumerate((1.25, 1.05)):
        (folder / f"long_{i}.json").write_text(json.dumps({"strategies": {"latent": {"bnb_ratio": r, "pos_disc": 0.02}}}))
    s = m.summarize_checkpoint(folder)
    assert s["physics raw"]["skating_m_s"][0] == pytest.approx(1.0, abs=1e-5)     # seed 1 slides at 2 m/s, one person
    assert s["physics clean"]["skating_m_s"][0] == pytest.approx(0.0, abs=1e-6)
    assert s["captions raw"]["passed"] == 9 and s["captions raw"]["per_entry"]["salsa"] == (0, 2)
    assert [g["caption"] for g in s["demo clean"]["segments"]] == ["greet", "salsa"]
    text = m.table({"a": s}, {})
    assert "| captions raw: checks passed | 9 of 12 |" in text
    assert "| long horizon B/NB, mean (per seed) | 1.15 (1.25 1.05) |" in text
    assert "| physics raw: skating m/s, worst (mean) | 1.00 (0.75) |" in text
    assert "demo clean: segment 2 jitter (salsa)" in text


def test_real_mocap_reference(bench_script, shared_data, tmp_path):
    m = bench_script("quality/compare.py")
    pairs = m.real_pairs(shared_data / "cmu")
    names = [n for n, _, _ in pairs]
    assert "pair_22_14" in names and "salsa_01" in names and all(a.is_file() and b.is_file() for _, a, b in pairs)
    name, a, b = next(p for p in pairs if p[0] == "pair_22_14")
    assert m.run_jobs([(f"real/{name}.json", ["eval", "physics", "--bvh", str(a), str(b)])], tmp_path, 1,
                      log=lambda _: None) == []
    real = m.summarize_real(tmp_path / "real")
    assert real["cmu pairs"]["joint_in_torso_share"][0] == 0.0 and real["cmu pairs"]["jitter_m_s2"][1] < 6.0


def test_the_held_out_items_are_the_recipes():
    """compare.py's recon and the VAE basis bench read data.cmu.DEMO_HOLDOUT; tools/train_demo.sh keeps
    its own (bash) copies of it and of DEMO_DIT_HOLDOUT, which must name the same items."""
    from pathlib import Path
    from intercmdm_core.data.cmu import DEMO_HOLDOUT
    script = (Path(__file__).resolve().parents[1] / "tools" / "train_demo.sh").read_text()
    line = next(ln for ln in script.splitlines() if ln.startswith("HOLDOUT="))
    assert line == f'HOLDOUT="{",".join(DEMO_HOLDOUT)}"'
    # the last DiT stage's hold-out: the same items without the synchronized walk, and nothing else
    from intercmdm_core.data.cmu import DEMO_DIT_HOLDOUT
    line = next(ln for ln in script.splitlines() if ln.startswith("DIT_HOLDOUT="))
    assert line == f'DIT_HOLDOUT="{",".join(DEMO_DIT_HOLDOUT)}"'
    assert set(DEMO_HOLDOUT) - set(DEMO_DIT_HOLDOUT) == {"20_05+21_05"}
