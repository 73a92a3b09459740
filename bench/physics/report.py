"""Before/after report of the physical clean-up pass (issue 10's targets), as docs/EVALUATION.md shows it.

    OMP_NUM_THREADS=1 python bench/physics/report.py [--seeds 2] [--cmu ../shared/data/cmu] [--out DIR]

For each timeline in bench/physics/*.json (6 s: a handshake greeting, alternating squats, a pull-up
from sitting, a side-by-side walk) and seeds 0..N-1 it generates the take with the bundled checkpoint
twice, without and with the pass (`intercmdm eval physics --generate [--no-cleanup]` does the same),
and measures both with `eval/physics.py`. The real CMU pairs and salsa pairs are measured as they
are and after the pass (`eval physics --bvh A B --cleanup`), with the mean distance the pass moved
their joints. It also extends a take (3 s + 3 s) and compares the joint speed at the seam with the
take's 95th percentile. Prints a markdown report on stdout and writes report.json to --out.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

from intercmdm_core.eval.physics import physics_stats, summarize  # noqa: E402
from intercmdm_core.eval.commands import _clean, physics_bvh_take, physics_cleaned  # noqa: E402
from intercmdm_core.data.cmu import pair_files  # noqa: E402

SHOWN = [("skating_m_s", "skating m/s", "{:.2f}"), ("floor_penetration_share", "under floor (2 cm)", "{:.1%}"),
         ("limb_length_variation", "limb variation", "{:.1%}"), ("jitter_m_s2", "jitter m/s²", "{:.1f}"),
         ("penetration_share", "capsule overlap > 2 cm", "{:.1%}"), ("joint_in_torso_share", "joint in torso", "{:.1%}"),
         ("pelvis_gap_min_m", "closest pelvis gap m", "{:.2f}"), ("pelvis_gap_median_m", "median pelvis gap m", "{:.2f}")]


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def fmt(v, f):
    return "–" if v is None else f.format(v)


def table(rows: dict) -> str:
    head = "| | " + " | ".join(h for _, h, _ in SHOWN) + " |"
    out = [head, "|" + "---|" * (len(SHOWN) + 1)]
    for name, s in rows.items():
        out.append(f"| {name} | " + " | ".join(fmt(s.get(k), f) for k, _, f in SHOWN) + " |")
    return "\n".join(out)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--cmu", default=str(HERE.parents[2] / "shared" / "data" / "cmu"))
    p.add_argument("--out", default="out/physics_report")
    a = p.parse_args()
    out_dir = Path(a.out)
    out_dir.mkdir(parents=True, exist_ok=True)

    from intercmdm_core.pipeline import InterCMDMPipeline
    from intercmdm_core.sampling.rollout import RolloutState
    from intercmdm_core.timeline import Segment, Timeline, load_timeline
    pipe = InterCMDMPipeline.from_checkpoint()
    raw_takes, clean_takes, cost = [], [], []
    for tl_path in sorted(HERE.glob("*.json")):
        tl = load_timeline(tl_path)
        for seed in range(a.seeds):
            name = f"{tl_path.stem}_s{seed}"
            raw = pipe.generate(tl, seed=seed, cleanup=False)
            clean = pipe.generate(tl, seed=seed)
            raw_takes.append({"name": name, **physics_stats(raw.joints)})
            clean_takes.append({"name": name, **physics_stats(clean.joints),
                                "mean_change_m": float(np.linalg.norm(clean.joints - raw.joints, axis=-1).mean())})
            cost.append(clean.cleanup["ms_per_frame"])
            print(f"{name}: done", file=sys.stderr)

    # Extend: 3 s, then 3 more from the saved state
    tl = load_timeline(HERE / "side_walk.json")
    half = Timeline([Segment(s.text, s.seconds / 2, s.mask) for s in tl.segments])
    first = pipe.generate(half, seed=0)
    rest = pipe.generate(half, state=RolloutState.from_bytes(first.state.to_bytes()))
    joined = np.concatenate([first.joints, rest.joints], axis=1)
    whole = pipe.generate(Timeline(half.segments * 2), seed=0)             # the same take in one call
    speed = np.linalg.norm(np.diff(joined, axis=1), axis=-1).mean(axis=(0, 2)) * 30.0   # mean joint speed
    k = first.num_frames - 1                                              # transition into the seam frame
    seam = {"seam_frame": int(first.num_frames), "seam_mean_joint_speed_m_s": float(speed[k]),
            "take_p95_mean_joint_speed_m_s": float(np.percentile(speed, 95)),
            "max_difference_to_one_call_m": float(np.abs(joined - whole.joints).max())}

    real = {}
    cmu = Path(a.cmu)
    files = pair_files(cmu) if cmu.is_dir() else {"pairs": [], "salsa": []}
    for group, pairs in (("cmu_pairs", files["pairs"]), ("salsa", files["salsa"])):
        rows = []
        for fa, fb in pairs:
            name, joints = physics_bvh_take([fa, fb])
            cleaned, info = physics_cleaned(joints)
            rows.append({"name": name, "raw": {"name": name, **physics_stats(joints)},
                         "cleaned": {"name": name, **physics_stats(cleaned)}, **info})
            print(f"{name}: done", file=sys.stderr)
        if rows:
            w = np.array([r["raw"]["frames"] for r in rows], dtype=np.float64)
            real[group] = {"takes": rows, "raw": summarize([r["raw"] for r in rows]),
                           "cleaned": summarize([r["cleaned"] for r in rows]),
                           "mean_change_m": float(np.average([r["mean_change_m"] for r in rows], weights=w)),
                           "max_take_change_m": float(max(r["mean_change_m"] for r in rows)),
                           "ms_per_frame": float(np.mean([r["ms_per_frame"] for r in rows]))}

    report = {"checkpoint": pipe.source, "model_id": pipe.model_id, "cpu": cpu_name(),
              "generated": {"raw": summarize(raw_takes), "cleaned": summarize(clean_takes),
                            "takes_raw": raw_takes, "takes_cleaned": clean_takes,
                            "cleanup_ms_per_frame_mean": float(np.mean(cost)),
                            "cleanup_ms_per_frame_max": float(np.max(cost))},
              "extend": seam, "real": real, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    (out_dir / "report.json").write_text(json.dumps(_clean(report), indent=2))

    g = report["generated"]
    rows = {"generated, raw (worst take)": g["raw"]["worst"], "generated, cleaned (worst take)": g["cleaned"]["worst"],
            "generated, raw (mean)": g["raw"]["mean"], "generated, cleaned (mean)": g["cleaned"]["mean"]}
    for group, r in real.items():
        rows[f"{group}, as captured (worst)"] = r["raw"]["worst"]
        rows[f"{group}, cleaned (worst)"] = r["cleaned"]["worst"]
    print(f"## Physical clean-up report ({report['date']}, {report['cpu']})\n")
    print(table(rows))
    print("\nPer take, cleaned:\n")
    print(table({t["name"]: t for t in clean_takes}))
    print(f"\nClean-up cost: {g['cleanup_ms_per_frame_mean']:.2f} ms per frame for both people on average "
          f"(worst take {g['cleanup_ms_per_frame_max']:.2f} ms).")
    for group, r in real.items():
        print(f"{group}: the pass moves joints by {100 * r['mean_change_m']:.2f} cm on average "
              f"(worst take {100 * r['max_take_change_m']:.2f} cm), {r['ms_per_frame']:.2f} ms per frame.")
    print(f"Extend seam (frame {seam['seam_frame']}): mean joint speed {seam['seam_mean_joint_speed_m_s']:.2f} m/s "
          f"there, the take's 95th percentile {seam['take_p95_mean_joint_speed_m_s']:.2f} m/s; generate + extend "
          f"differs from one call by at most {100 * seam['max_difference_to_one_call_m']:.3f} cm.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
