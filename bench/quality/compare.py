"""Compare checkpoints on every motion-quality evaluation of the model card, beside real mocap.

    python bench/quality/compare.py [--checkpoint [LABEL=]DIR ...] [--out out/quality] [--jobs 2]
                                    [--only physics,timelines,captions,recon,long,real] [--dry-run]
                                    [--cfg LABEL=W] [--steps LABEL=N] [--shift LABEL=S]
                                    [--start-candidates LABEL=K] [--caption-seeds 12]

Every number comes from the `intercmdm eval` commands (the one implementation; this script only runs
them and reads their JSON), one process per evaluation, `--jobs` at a time, each on one torch thread:

- `physics`: `eval physics --generate` on the four 6 s takes of bench/physics/*.json, seeds 0-5, raw
  (`--no-cleanup`) and cleaned;
- `timelines`: the same on presets/timelines/demo.json and cmu_long.json, seeds 0-7, with the
  per-segment statistics;
- `captions`: `eval captions`, seeds 0-11 (`--caption-seeds`), raw and cleaned;
- `recon`: `eval recon --physics` on the held-out items (needs the CMU data);
- `long`: `eval long-horizon` (latent rollout) on cmu_long.json, seeds 0-2;
- `real`: `eval physics --bvh` on the real CMU pairs and salsa trials (once, not per checkpoint).

Results land in OUT/<label>/<evaluation>.json (OUT/real/ for the mocap); an evaluation whose JSON is
already there is not run again, so an interrupted comparison resumes, and a new checkpoint can be
added to an old folder. The table (markdown) is printed and written to OUT/report.md, the numbers to
OUT/report.json. About 12 minutes per checkpoint with two jobs on a 2-core CPU.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from intercmdm_core.data.cmu import DEMO_HOLDOUT, pair_files  # noqa: E402
from intercmdm_core.eval.physics import summarize  # noqa: E402

PHYSICS = ("handshake", "pullup", "side_walk", "squats")
TIMELINES = ("demo", "cmu_long")
SALSA_TRIALS = ("01", "05", "10")
KINDS = ("physics", "timelines", "captions", "recon", "long", "real")


def checkpoint_arg(text: str) -> tuple:
    label, sep, path = text.partition("=")
    if not sep:
        label, path = Path(text).name or text, text
    if not label or not Path(path).is_dir():
        raise argparse.ArgumentTypeError(f"{text!r}: expected [LABEL=]DIR, a checkpoint folder")
    return label, path


def jobs(checkpoints, kinds, cmu: Path, physics_seeds=6, timeline_seeds=8, caption_seeds=12, long_seeds=3,
         sampler=None) -> list:
    """[(output json, argv of `intercmdm ...`)] for every evaluation asked for. ``sampler``: {label:
    extra arguments of every generating evaluation} (e.g. ``["--cfg", "3.0"]``)."""
    out = []
    for label, ck in checkpoints:
        c = ["--checkpoint", str(ck), *(sampler or {}).get(label, [])]
        for kind, prefix, folder, names, seeds in (("physics", "phys", "bench/physics", PHYSICS, physics_seeds),
                                                   ("timelines", "tl", "presets/timelines", TIMELINES, timeline_seeds)):
            if kind not in kinds:
                continue
            for t in names:
                for raw in (True, False):
                    out.append((f"{label}/{prefix}_{'raw' if raw else 'clean'}_{t}.json",
                                ["eval", "physics", "--generate", "--timeline", str(ROOT / folder / f"{t}.json"),
                                 "--seeds", str(seeds), "--seed", "0", *(["--no-cleanup"] if raw else []), *c]))
        if "captions" in kinds:
            for s in range(caption_seeds):
                for raw in (True, False):
                    out.append((f"{label}/caps_{'raw' if raw else 'clean'}_{s}.json",
                                ["eval", "captions", "--seed", str(s), *(["--no-cleanup"] if raw else []), *c]))
        if "recon" in kinds and cmu.is_dir():
            out.append((f"{label}/recon.json",
                        ["eval", "recon", "--data", f"cmu:{cmu}", "--names", ",".join(DEMO_HOLDOUT), "--physics", "--checkpoint", str(ck)]))
        if "long" in kinds:
            for s in range(long_seeds):
                out.append((f"{label}/long_{s}.json",
                            ["eval", "long-horizon", "--timeline", str(ROOT / "presets/timelines/cmu_long.json"),
                             "--seed", str(s), "--strategy", "latent", *c]))
    if "real" in kinds:
        for name, a, b in real_pairs(cmu):
            out.append((f"real/{name}.json", ["eval", "physics", "--bvh", str(a), str(b)]))
    return out


def real_pairs(cmu: Path) -> list:
    """[(name, bvh A, bvh B)]: the CMU pairs of pairs/PAIRS.tsv and three salsa trials (60 leads)."""
    if not cmu.is_dir():
        return []
    files = pair_files(cmu)
    pairs = [(f"pair_{a.stem.split('_30fps')[0]}", a, b) for a, b in files["pairs"]]
    pairs += [(f"salsa_{a.stem[3:]}", a, b) for a, b in files["salsa"] if a.stem[3:] in SALSA_TRIALS]
    return pairs


def _done(path: Path) -> bool:
    try:
        json.loads(path.read_text())
        return True
    except (OSError, ValueError):
        return False


def run_jobs(todo, out: Path, n: int, log=print) -> list:
    """Run the evaluations not done yet, n at a time, one torch thread each; returns the failures."""
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    left = [(rel, argv) for rel, argv in todo if not _done(out / rel)]
    log(f"{len(todo) - len(left)} of {len(todo)} evaluations already done; running {len(left)} with {n} jobs")
    failed = []

    def one(item):
        rel, argv = item
        dst = out / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        t = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "intercmdm_core", *argv], cwd=ROOT, env=env,
                           capture_output=True, text=True)
        if r.returncode == 0 and r.stdout.strip():
            tmp = dst.with_suffix(".tmp")
            tmp.write_text(r.stdout)
            tmp.replace(dst)
            log(f"  {rel}: {time.perf_counter() - t:.0f} s")
        else:
            failed.append((rel, r.stderr.strip().splitlines()[-1:] or ["no output"]))
            log(f"  {rel}: FAILED ({failed[-1][1][0]})")

    with ThreadPoolExecutor(max_workers=max(1, n)) as ex:
        list(ex.map(one, left))
    return failed


# -- reading the results ------------------------------------------------------------------------------
def _load(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _takes(folder: Path, prefix: str, names) -> list:
    out = []
    for n in names:
        d = _load(folder / f"{prefix}_{n}.json")
        if d is None:
            return []
        out += d["takes"]
    return out


def worst_mean(takes: list) -> dict:
    """{statistic of PHYS_ROWS: (worst take, frame-weighted mean)} over takes pooled from several
    evaluations (`eval.physics.summarize`, which `eval physics` prints for each); None where no take
    has the statistic."""
    s = summarize(takes)
    return {k: None if s["worst"][k] is None else (s["worst"][k], s["mean"][k]) for k, _, _ in PHYS_ROWS}


def _wm(x, f="{:.2f}"):
    return "–" if x is None else f"{f.format(x[0])} ({f.format(x[1])})"


# (statistic, format, title); which end is worse is `eval.physics.STAT_KEYS`
PHYS_ROWS = (("jitter_m_s2", "{:.1f}", "jitter m/s²"), ("skating_m_s", "{:.2f}", "skating m/s"),
             ("step_share", "{:.2f}", "step share"), ("pelvis_sway_m_s2", "{:.2f}", "pelvis sway m/s²"),
             ("joint_in_torso_share", "{:.1%}", "joint in torso"),
             ("floor_penetration_share", "{:.1%}", "under the floor"),
             ("limb_length_variation_max", "{:.1%}", "limb variation"),
             ("pelvis_gap_min_m", "{:.2f}", "closest pelvis gap m"))


def summarize_checkpoint(folder: Path) -> dict:
    """Every figure of the table for one checkpoint's folder (missing evaluations are left out)."""
    res = {}
    for kind in ("raw", "clean"):
        takes = _takes(folder, f"phys_{kind}", PHYSICS)
        if takes:
            res[f"physics {kind}"] = worst_mean(takes)
        for t in TIMELINES:
            d = _load(folder / f"tl_{kind}_{t}.json")
            if d is None:
                continue
            row = worst_mean(d["takes"])
            row["takes_with_joint_in_torso"] = (sum(1 for x in d["takes"] if (x.get("joint_in_torso_share") or 0) > 0),
                                                len(d["takes"]))
            row["segments"] = [{"caption": s["caption"], "jitter_m_s2": (s["worst"]["jitter_m_s2"], s["mean"]["jitter_m_s2"]),
                                "skating_m_s": (s["worst"]["skating_m_s"], s["mean"]["skating_m_s"])}
                               for s in d["summary"].get("segments", []) if s["mean"]["jitter_m_s2"] is not None]
            res[f"{t} {kind}"] = row
        caps = [d for d in (_load(p) for p in sorted(folder.glob(f"caps_{kind}_*.json"))) if d]
        if caps:
            per = {}
            for d in caps:
                for tk in d["takes"]:
                    per.setdefault(tk["name"], []).append(bool(tk["pass"]))
            res[f"captions {kind}"] = {"passed": sum(d["passed"] for d in caps), "of": sum(d["of"] for d in caps),
                                       "seeds": len(caps), "per_entry": {k: (sum(v), len(v)) for k, v in per.items()}}
    d = _load(folder / "recon.json")
    if d:
        items = {it["name"]: it["mpjpe"]["overall"] for it in d["items"]}
        res["recon"] = {"mean_mpjpe_m": d["summary"]["mean_mpjpe"], "max_mpjpe_m": max(items.values()),
                        "worst_item": max(items, key=items.get)}
    longs = [d["strategies"]["latent"] for d in (_load(p) for p in sorted(folder.glob("long_*.json"))) if d]
    if longs:
        res["long"] = {"bnb_ratio": float(np.mean([x["bnb_ratio"] for x in longs])),
                       "bnb_ratios": [x["bnb_ratio"] for x in longs],
                       "pos_disc": float(np.mean([x["pos_disc"] for x in longs]))}
    return res


def summarize_real(folder: Path) -> dict:
    groups = {}
    for p in sorted(folder.glob("*.json")):
        d = _load(p)
        if d:
            groups.setdefault("salsa" if p.stem.startswith("salsa") else "cmu pairs", []).extend(d["takes"])
    return {g: worst_mean(t) for g, t in groups.items()}


def table(summaries: dict, real: dict) -> str:
    labels = list(summaries)
    head = "| | " + " | ".join(labels) + " |"
    lines = [head, "|" + "---|" * (len(labels) + 1)]

    def row(name, cells):
        lines.append(f"| {name} | " + " | ".join(cells) + " |")

    for block in ("physics raw", "physics clean", "demo raw", "demo clean", "cmu_long raw", "cmu_long clean"):
        if not any(block in s for s in summaries.values()):
            continue
        for k, f, title in PHYS_ROWS:
            row(f"{block}: {title}, worst (mean)", [_wm(s.get(block, {}).get(k), f) for s in summaries.values()])
        if not block.startswith("physics"):
            row(f"{block}: takes with a joint in a torso",
                [("{} of {}".format(*s[block]["takes_with_joint_in_torso"]) if block in s else "–") for s in summaries.values()])
            n = max((len(s.get(block, {}).get("segments", [])) for s in summaries.values()), default=0)
            for i in range(n):
                segs = [s.get(block, {}).get("segments", []) for s in summaries.values()]
                cap = next((sg[i]["caption"] for sg in segs if i < len(sg)), "")
                row(f"{block}: segment {i + 1} jitter ({cap[:40]})",
                    [_wm(sg[i]["jitter_m_s2"], "{:.1f}") if i < len(sg) else "–" for sg in segs])
    for kind in ("raw", "clean"):
        key = f"captions {kind}"
        if not any(key in s for s in summaries.values()):
            continue
        row(f"{key}: checks passed", [f"{s[key]['passed']} of {s[key]['of']}" if key in s else "–" for s in summaries.values()])
        entries = sorted({e for s in summaries.values() for e in s.get(key, {}).get("per_entry", {})})
        for e in entries:
            row(f"{key}: {e}", ["{} of {}".format(*s[key]["per_entry"][e]) if key in s and e in s[key]["per_entry"] else "–"
                                for s in summaries.values()])
    if any("recon" in s for s in summaries.values()):
        row("held-out VAE MPJPE m, mean (worst item)",
            [f"{s['recon']['mean_mpjpe_m']:.3f} ({s['recon']['max_mpjpe_m']:.3f} {s['recon']['worst_item']})"
             if "recon" in s else "–" for s in summaries.values()])
    if any("long" in s for s in summaries.values()):
        row("long horizon B/NB, mean (per seed)",
            [f"{s['long']['bnb_ratio']:.2f} ({' '.join(f'{x:.2f}' for x in s['long']['bnb_ratios'])})" if "long" in s else "–"
             for s in summaries.values()])
    out = "\n".join(lines)
    if real:
        rl = ["| real mocap | " + " | ".join(t for _, _, t in PHYS_ROWS) + " |", "|" + "---|" * (len(PHYS_ROWS) + 1)]
        for g, st in real.items():
            rl.append(f"| {g}, worst (mean) | " + " | ".join(_wm(st[k], f) for k, f, _ in PHYS_ROWS) + " |")
        out += "\n\n" + "\n".join(rl)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", action="append", type=checkpoint_arg, default=None,
                   help="[LABEL=]DIR; repeat to compare (default: the bundled demo checkpoint)")
    p.add_argument("--out", default=str(ROOT / "out" / "quality"))
    p.add_argument("--cfg", action="append", default=[], metavar="LABEL=W",
                   help="guidance scale for that checkpoint's takes (default: its config's); the same checkpoint "
                   "may be given twice under two labels to compare two scales")
    p.add_argument("--steps", action="append", default=[], metavar="LABEL=N", help="denoising steps, likewise")
    p.add_argument("--shift", action="append", default=[], metavar="LABEL=S",
                   help="time-shift of the flow schedule, likewise")
    p.add_argument("--start-candidates", action="append", default=[], metavar="LABEL=K",
                   help="draws per segment of the draw selection, likewise")
    p.add_argument("--jobs", type=int, default=2, help="evaluations at a time (one torch thread each)")
    p.add_argument("--caption-seeds", type=int, default=12, metavar="N",
                   help="eval captions on seeds 0..N-1, raw and cleaned (default 12: 4 seeds were too few "
                        "to rank checkpoints, docs/EVALUATION.md section 7)")
    p.add_argument("--only", default=",".join(KINDS), help=f"comma-separated subset of {', '.join(KINDS)}")
    p.add_argument("--cmu", default=str(ROOT.parent / "shared" / "data" / "cmu"), help="the CMU data (recon, real)")
    p.add_argument("--dry-run", action="store_true", help="print the commands and stop")
    p.add_argument("--report-only", action="store_true", help="build the table from what OUT holds")
    a = p.parse_args(argv)
    kinds = [k.strip() for k in a.only.split(",") if k.strip()]
    bad = [k for k in kinds if k not in KINDS]
    if bad:
        p.error(f"--only: unknown {', '.join(bad)}; choose from {', '.join(KINDS)}")
    cks = a.checkpoint or [("demo", str(ROOT / "intercmdm_core" / "checkpoints" / "demo"))]
    if len({lb for lb, _ in cks}) != len(cks) or any(lb == "real" for lb, _ in cks):
        p.error("--checkpoint: every label must be distinct and not 'real' (give LABEL=DIR)")
    sampler = {}
    for flag, items in (("--cfg", a.cfg), ("--steps", a.steps), ("--shift", a.shift),
                        ("--start-candidates", a.start_candidates)):
        for item in items:
            label, sep, value = item.partition("=")
            if not sep or label not in dict(cks):
                p.error(f"{flag} {item!r}: expected LABEL=VALUE for a label of --checkpoint")
            sampler.setdefault(label, []).extend([flag, value])
    out = Path(a.out)
    if a.caption_seeds < 1:
        p.error(f"--caption-seeds: must be at least 1, got {a.caption_seeds}")
    todo = jobs(cks, kinds, Path(a.cmu), caption_seeds=a.caption_seeds, sampler=sampler)
    if a.dry_run:
        for rel, argv_ in todo:
            print(f"{rel}: intercmdm {' '.join(argv_)}")
        return 0
    failed = [] if a.report_only else run_jobs(todo, out, a.jobs, log=lambda m: print(m, file=sys.stderr, flush=True))
    summaries = {lb: summarize_checkpoint(out / lb) for lb, _ in cks}
    real = summarize_real(out / "real")
    text = table(summaries, real)
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.md").write_text(text + "\n")
    (out / "report.json").write_text(json.dumps({"checkpoints": dict(cks), "summaries": summaries, "real": real}, indent=1))
    print(text)
    for rel, msg in failed:
        print(f"failed: {rel}: {msg[0]}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
