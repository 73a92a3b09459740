"""`intercmdm bench`: streaming benchmark of the cached engine (issue 5, docs/ENGINE.md).

    intercmdm bench [--preset base,demo] [--json] [--out FILE] [--threads N] [--steps 20]
                    [--quick] [--profile] [--no-bf16] [--skip-scaling]

For every preset (random weights; speed does not depend on their values): 20 steps, CFG on (the
preset's scale), block size 3 (12 frames), the pyramid schedule with the preset's stagger and
window. The text tokens are computed once up front with the preset's text encoder (DistilBERT
architecture with random weights for Base, MiniLM for demo when installed, else the random encoder)
and its time is reported separately, so it does not dominate; the encoder stays loaded, so the RSS
includes it. Reported, per preset:

- first-block latency: generate() call to the first 12 decoded frames (text tokens precomputed; the
  text-encoder time for one caption is given beside it);
- steady-state FPS: frames after the first block / time after the first block;
- total time for 90 and 300 frames (one caption);
- cached-vs-naive ratio at 300 frames, measured in the same process (naive = the uncached sampler,
  which recomputes the whole view at every iteration);
- per-frame cost and peak RSS at 300, 1200 and 3840 frames (segments of 120 frames: 32 x 120 = 3840);
- achieved GFLOP/s (the engine's analytic matmul FLOP count / wall time) vs a measured matmul peak;
- bf16 vs fp32: speed and the max joint difference (metres) on the same seed;
- with --profile: the top operators of a cached run.

Timings are wall clock (and CPU time of this process, which a shared machine disturbs less); every
figure is the best of `--repeat` runs. The machine (cores, torch threads, CPU capability, load
average) is printed with the numbers.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time

from .cli import command

LAT_FRAMES = (90, 300)
SCALE_FRAMES = (300, 1200, 3840)
SEG_FRAMES = 120


def _log(*a):
    print(*a, file=sys.stderr, flush=True)


def _proc_status_mb(key: str) -> float:
    """A memory line of /proc/self/status in MiB (ru_maxrss where /proc is missing)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def rss_mb() -> float:
    """This process's current RSS in MiB."""
    return _proc_status_mb("VmRSS")


def peak_rss_mb() -> float:
    """This process's peak RSS in MiB: VmHWM (per address space, so a fresh exec starts from zero;
    ru_maxrss would carry the forking parent's peak into a child)."""
    return _proc_status_mb("VmHWM")


def machine_info() -> dict:
    import torch

    from .engine import physical_cores
    model, flags = "", ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name") and not model:
                    model = line.split(":", 1)[1].strip()
                if line.startswith("flags") and not flags:
                    flags = line.split(":", 1)[1]
    except OSError:
        pass
    try:
        cap = torch.backends.cpu.get_cpu_capability()
    except Exception:  # older torch
        cap = "unknown"
    return {"cpu": model or platform.processor(), "logical_cpus": os.cpu_count(),
            "physical_cores": physical_cores(), "torch_threads": torch.get_num_threads(),
            "torch": torch.__version__, "capability": cap, "amx_bf16": "amx_bf16" in flags.split(),
            "avx512_bf16": "avx512_bf16" in flags.split(), "loadavg": list(os.getloadavg()),
            "python": platform.python_version()}


def matmul_peak(threads: int, seconds: float = 0.6) -> dict:
    """Best-of GFLOP/s of a large square GEMM and of the engine's typical batched GEMM shape."""
    import torch
    torch.set_num_threads(threads)
    out = {}
    for name, dt in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        for label, shape in (("square_1024", (1, 1024, 1024, 1024)), ("engine_2x60x512x1536", (2, 60, 512, 1536))):
            b, m, k, n = shape
            x, w = torch.randn(b, m, k, dtype=dt), torch.randn(b, k, n, dtype=dt)
            torch.bmm(x, w)
            best, t_end = 0.0, time.perf_counter() + seconds
            while time.perf_counter() < t_end:
                t = time.perf_counter()
                for _ in range(5):
                    torch.bmm(x, w)
                dt_s = (time.perf_counter() - t) / 5
                best = max(best, 2.0 * b * m * k * n / dt_s / 1e9)
            out[f"{name}_{label}"] = round(best, 1)
    big = torch.ones(64 * 2 ** 20)                       # 256 MB: read bandwidth, what weight streaming needs
    best = 0.0
    for _ in range(3):
        t = time.perf_counter()
        big.sum()
        best = max(best, big.numel() * 4 / (time.perf_counter() - t) / 1e9)
    out["memory_read_gbps"] = round(best, 2)
    del big
    return out


class PrecomputedText:
    """Text tokens computed once with the real encoder; `encode` then only looks them up."""

    def __init__(self, encoder, captions):
        self.encoder = encoder
        self.table = {}
        t = time.perf_counter()
        for c in captions:
            self.table[c] = encoder.encode([c])
        self.seconds_per_caption = (time.perf_counter() - t) / max(1, len(captions))

    def encode(self, captions):
        import torch
        toks = [self.table[c] if c in self.table else self.encoder.encode([c]) for c in captions]
        return torch.cat([t for t, _ in toks]), torch.cat([m for _, m in toks])


def _text_encoder(cfg, quick: bool):
    """The preset's encoder (random-weight DistilBERT for Base, MiniLM for demo) or the random one."""
    from .text import DistilBertEncoder, MiniLMEncoder, RandomTextEncoder
    if not quick:
        try:
            if cfg.text.kind == "distilbert":
                return DistilBertEncoder.random_for_tests(max_tokens=cfg.text.max_tokens), "distilbert (random weights)"
            if cfg.text.kind == "minilm":
                return MiniLMEncoder(max_tokens=cfg.text.max_tokens), "minilm"
        except Exception as exc:  # transformers / model files missing
            _log(f"  text encoder {cfg.text.kind} unavailable ({exc}); using the random encoder")
    return RandomTextEncoder(dim=cfg.text.dim, max_tokens=cfg.text.max_tokens), "random"


def randomize(dit, seed: int = 0):
    """Open the DiT's gates (its default init zeroes the AdaLN modulation and the head, so the
    velocity would be 0): small random modulation and head weights, everything else as initialised."""
    import torch
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for layer in dit.layers:
            for p in layer.persons:
                p.modulation.weight.copy_(torch.randn(p.modulation.weight.shape, generator=g) * 0.02)
                p.modulation.bias.copy_(torch.randn(p.modulation.bias.shape, generator=g) * 0.1)
        for head in dit.head:
            head.weight.copy_(torch.randn(head.weight.shape, generator=g) * 0.02)


def _timeline(frames: int, seg_frames: int | None):
    from .timeline import parse_timeline
    if not seg_frames:
        return parse_timeline({"segments": [{"text": "two people walk towards each other and shake hands",
                                             "seconds": frames / 30.0}]})
    segs, left, i = [], frames, 0
    while left > 0:
        f = min(seg_frames, left)
        segs.append({"text": f"caption number {i}: they keep moving together", "seconds": f / 30.0})
        left -= f
        i += 1
    return parse_timeline({"segments": segs})


def _captions(quick: bool, seg_frames: int):
    n = max(SCALE_FRAMES if not quick else (4 * seg_frames,)) // seg_frames + 1
    return (["two people walk towards each other and shake hands"]
            + [f"caption number {i}: they keep moving together" for i in range(n)])


def timed_generate(pipe, timeline, *, steps, engine, seed=0, repeat=1):
    """Best-of-`repeat` run: dict with first-block latency, total, CPU time, steady FPS, peak RSS."""
    best = None
    for _ in range(repeat):
        first = [None]
        peak = [rss_mb()]
        t0 = [0.0]

        def on_block(_f, _j):
            if first[0] is None:
                first[0] = time.perf_counter() - t0[0]
            peak[0] = max(peak[0], rss_mb())

        if hasattr(engine, "reset_stats"):
            engine.reset_stats()
        c0 = time.process_time()
        t0[0] = time.perf_counter()
        motion = pipe.generate(timeline, steps=steps, seed=seed, engine=engine, on_block=on_block)
        total = time.perf_counter() - t0[0]
        cpu = time.process_time() - c0
        frames = motion.num_frames
        r = {"frames": frames, "total_s": round(total, 4), "cpu_s": round(cpu, 4),
             "first_block_s": round(first[0], 4),
             "steady_fps": round((frames - 12) / max(1e-9, total - first[0]), 2) if frames > 12 else None,
             "fps": round(frames / total, 2), "ms_per_frame": round(1000 * total / frames, 3),
             "cpu_ms_per_frame": round(1000 * cpu / frames, 3), "peak_rss_mb": round(peak[0], 1)}
        if hasattr(engine, "stats"):
            st = engine.stats
            r.update(gflop=round(st["flops"] / 1e9, 2), gflops=round(st["flops"] / 1e9 / total, 2),
                     cache_mb_peak=round(st["cache_bytes_peak"] / 2 ** 20, 2),
                     cache_tokens_peak=st["cache_tokens_peak"])
        if best is None or r["total_s"] < best["total_s"]:
            best = dict(r, joints=motion.joints, latents=motion.state.latents.clone())
    return best


def _naive_factory(pipe, counter):
    """The uncached reference Denoiser, counting its matmul FLOPs per call."""
    from .engine import model_flops_per_token
    from .sampler import Denoiser
    cfg = pipe.dit.cfg

    def make(cond, unc, w):
        den = Denoiser(pipe.dit, cond, unc, w)
        nb = 1 if unc is None or w == 1.0 else 2

        def call(z, k, mask, positions):
            tokens = 2 * z.shape[2]
            # modulation Linear(d -> 6d) per token and layer too: the reference computes it per token
            per = model_flops_per_token(cfg, tokens, cond[0].shape[1] + 1) + 2 * cfg.layers * 6 * cfg.hidden ** 2
            counter[0] += nb * tokens * per
            return den(z, k, mask, positions)
        return call
    return make


def bench_preset(name: str, a) -> dict:
    import numpy as np
    import torch

    from .config import InterCMDMConfig
    from .engine import StreamEngine
    from .pipeline import InterCMDMPipeline

    cfg = InterCMDMConfig.preset(name)
    steps = a.steps
    quick = a.quick
    lat_frames = (24, 48) if quick else LAT_FRAMES
    scale_frames = (48, 96) if quick else SCALE_FRAMES
    seg = 24 if quick else SEG_FRAMES
    if a.scaling_only:
        return _scaling_child(name, a, cfg, scale_frames, seg)
    rss0 = rss_mb()
    enc, enc_name = _text_encoder(cfg, quick)
    text = PrecomputedText(enc, _captions(quick, seg))
    pipe = InterCMDMPipeline.from_config(cfg, seed=0, text_encoder=text)
    randomize(pipe.dit, 0)
    torch.set_num_threads(a.threads)
    res = {"preset": name, "dit_params_m": round(pipe.dit.num_parameters() / 1e6, 2),
           "vae_params_m": round(sum(p.numel() for p in pipe.vae.parameters()) / 1e6, 2),
           "text_encoder": enc_name, "text_encoder_s_per_caption": round(text.seconds_per_caption, 4),
           "steps": steps, "cfg_scale": cfg.sampler.cfg_scale, "stagger": cfg.sampler.stagger,
           "window_blocks": cfg.sampler.window_blocks, "block_frames": cfg.block_frames,
           "rss_after_load_mb": round(rss_mb(), 1), "rss_before_load_mb": round(rss0, 1)}
    engines = {"fp32": StreamEngine(pipe.dit, threads=a.threads)}
    if a.bf16:
        engines["bf16"] = StreamEngine(pipe.dit, threads=a.threads, bf16=True)
    res["rss_with_engines_mb"] = round(rss_mb(), 1)
    res["bf16_prepacked"] = bool(engines["bf16"].prepacked) if "bf16" in engines else None
    # warm-up (levels, RoPE tables, allocator)
    for eng in engines.values():
        pipe.generate(_timeline(24, None), steps=min(steps, 4), engine=eng)

    # -- latency and totals, one caption --------------------------------------------------------
    res["total_s"], res["runs"] = {}, {}
    for f in lat_frames:
        for label, eng in engines.items():
            _log(f"  {name}: {f} frames, cached {label}")
            r = timed_generate(pipe, _timeline(f, None), steps=steps, engine=eng, repeat=a.repeat)
            res["runs"][f"cached_{label}_{f}"] = {k: v for k, v in r.items() if k not in ("joints", "latents")}
            if label == "bf16" and "fp32" in engines:
                res["runs"][f"cached_{label}_{f}"]["max_joint_diff_vs_fp32_m"] = float(
                    np.abs(r["joints"] - res["_joints_fp32"]).max())
                lat = res["_latents_fp32"]
                res["runs"][f"cached_{label}_{f}"]["max_latent_rel_diff_vs_fp32"] = float(
                    (r["latents"] - lat).abs().max() / lat.abs().max())
            if label == "fp32":
                res["_joints_fp32"], res["_latents_fp32"] = r["joints"], r["latents"]
    best_label = "bf16" if a.bf16 and (res["runs"][f"cached_bf16_{lat_frames[-1]}"]["total_s"]
                                       < res["runs"][f"cached_fp32_{lat_frames[-1]}"]["total_s"]) else "fp32"
    res["default_precision"] = best_label
    for f in lat_frames:
        res["total_s"][str(f)] = res["runs"][f"cached_{best_label}_{f}"]["total_s"]
    main_run = res["runs"][f"cached_{best_label}_{lat_frames[-1]}"]
    # the first block is the same work in every run of one precision: the best of them
    res["first_block_s"] = min(res["runs"][f"cached_{best_label}_{f}"]["first_block_s"] for f in lat_frames)
    res["first_block_with_text_s"] = round(res["first_block_s"] + text.seconds_per_caption, 4)
    res["steady_fps"] = main_run["steady_fps"]
    res["gflops"] = main_run["gflops"]

    # -- cached vs naive at 300 frames, same process ---------------------------------------------
    f = lat_frames[-1]
    _log(f"  {name}: {f} frames, naive (uncached sampler) fp32")
    counter = [0.0]
    naive = timed_generate(pipe, _timeline(f, None), steps=steps, engine=_naive_factory(pipe, counter),
                           repeat=1)
    naive_flops = counter[0]
    fp = res["runs"][f"cached_fp32_{f}"]
    res["runs"][f"naive_fp32_{f}"] = dict({k: v for k, v in naive.items() if k not in ("joints", "latents")},
                                           gflop=round(naive_flops / 1e9, 2),
                                           gflops=round(naive_flops / 1e9 / naive["total_s"], 2),
                                           max_joint_diff_vs_cached_fp32_m=float(
                                               np.abs(naive["joints"] - res["_joints_fp32"]).max()))
    res["cached_vs_naive"] = {
        "frames": f, "fp32_wall": round(naive["total_s"] / fp["total_s"], 2),
        "fp32_cpu": round(naive["cpu_s"] / fp["cpu_s"], 2),
        "flop_ratio": round(naive_flops / max(1.0, fp["gflop"] * 1e9), 2),
        f"{best_label}_wall": round(naive["total_s"] / main_run["total_s"], 2)}
    res.pop("_joints_fp32", None)
    res.pop("_latents_fp32", None)

    # -- scaling with the timeline length: in a fresh process that holds only the chosen engine, so
    #    that its peak RSS is what a user's process needs (text encoder included) -------------------
    res["engine_weight_mb"] = round(engines[best_label].weight_bytes() / 2 ** 20, 1)
    if not a.skip_scaling:
        res["scaling"] = _run_scaling_child(name, a, best_label)
        base = res["scaling"][str(scale_frames[0])]["ms_per_frame"]
        res["scaling_spread"] = {k: round(v["ms_per_frame"] / base - 1.0, 3) for k, v in res["scaling"].items()}
    res["peak_rss_process_mb"] = round(peak_rss_mb(), 1)
    # the deployment figure: the peak of the one-engine process, else this (multi-engine) process's
    res["peak_rss_mb"] = (max(v["peak_rss_process_mb"] for v in res["scaling"].values()) if "scaling" in res
                          else res["peak_rss_process_mb"])

    # -- profile ------------------------------------------------------------------------------------
    if a.profile:
        from torch.profiler import profile
        eng = engines[best_label]
        with profile() as prof:
            pipe.generate(_timeline(lat_frames[0], None), steps=steps, engine=eng)
        rows = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)[:12]
        tot = sum(e.self_cpu_time_total for e in prof.key_averages())
        res["profile_top_ops"] = [{"op": e.key, "self_ms": round(e.self_cpu_time_total / 1000, 1),
                                   "share": round(e.self_cpu_time_total / max(1, tot), 3), "calls": e.count}
                                  for e in rows]
    return res


def _run_scaling_child(name: str, a, precision: str) -> dict:
    import subprocess
    cmd = [sys.executable, "-m", "intercmdm_core", "bench", "--preset", name, "--scaling-only",
           "--precision", precision, "--threads", str(a.threads), "--steps", str(a.steps), "--json"]
    if a.quick:
        cmd.append("--quick")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"scaling child failed ({out.returncode}): {out.stderr[-2000:]}")
    return json.loads(out.stdout)["configs"][0]["scaling"]


def _scaling_child(name: str, a, cfg, scale_frames, seg) -> dict:
    """Per-frame cost and peak RSS at each timeline length, in this (fresh) process, one engine."""
    import torch

    from .engine import StreamEngine
    from .pipeline import InterCMDMPipeline
    enc, enc_name = _text_encoder(cfg, a.quick)
    text = PrecomputedText(enc, _captions(a.quick, seg))
    pipe = InterCMDMPipeline.from_config(cfg, seed=0, text_encoder=text)
    randomize(pipe.dit, 0)
    torch.set_num_threads(a.threads)
    eng = StreamEngine(pipe.dit, threads=a.threads, bf16=a.precision == "bf16")
    pipe.generate(_timeline(24, None), steps=min(a.steps, 4), engine=eng)
    scaling = {}
    for f in scale_frames:
        _log(f"  {name}: {f} frames in segments of {seg}, cached {a.precision} (own process)")
        r = timed_generate(pipe, _timeline(f, seg), steps=a.steps, engine=eng, repeat=1)
        scaling[str(f)] = {k: r[k] for k in ("total_s", "cpu_s", "ms_per_frame", "cpu_ms_per_frame",
                                             "peak_rss_mb", "cache_mb_peak", "cache_tokens_peak",
                                             "gflops", "steady_fps")}
        scaling[str(f)]["peak_rss_process_mb"] = round(peak_rss_mb(), 1)
    return {"preset": name, "text_encoder": enc_name, "precision": a.precision, "scaling": scaling}


def targets(res: dict) -> dict:
    """The issue's targets for the Base preset, as pass/miss with the margin."""
    out = {}

    def add(name, value, goal, higher):
        if value is None:
            return
        ok = value >= goal if higher else value <= goal
        out[name] = {"value": value, "target": goal, "met": bool(ok),
                     "ratio": round(value / goal, 3) if goal else None}
    add("steady_fps>=120", res.get("steady_fps"), 120.0, True)
    add("first_block_s<=0.30", res.get("first_block_s"), 0.30, False)
    cvn = res.get("cached_vs_naive", {})
    add("cached_vs_naive>=5", cvn.get("fp32_wall"), 5.0, True)
    spread = res.get("scaling_spread")
    if spread:
        worst = max(abs(v) for v in spread.values())
        add("per_frame_spread<=0.25", worst, 0.25, False)
    add("peak_rss_MiB<=1229(1.2GiB)", res.get("peak_rss_mb"), 1.2 * 1024, False)
    return out


def table(report: dict) -> str:
    m = report["machine"]
    lines = [f"machine: {m['cpu']} | {m['physical_cores']} physical cores, {m['logical_cpus']} logical | "
             f"torch {m['torch']} threads={m['torch_threads']} capability={m['capability']} "
             f"amx_bf16={m['amx_bf16']} | load average {m['loadavg']}",
             f"matmul peak (GFLOP/s): {report['matmul_peak']}"]
    for r in report["configs"]:
        lines.append(f"\n== {r['preset']} (DiT {r['dit_params_m']}M, {r['steps']} steps, CFG {r['cfg_scale']}, "
                     f"stagger {r['stagger']}, window {r['window_blocks']} blocks; text encoder {r['text_encoder']} "
                     f"{1000 * r['text_encoder_s_per_caption']:.1f} ms/caption) ==")
        lines.append(f"{'run':28s} {'total s':>9s} {'cpu s':>8s} {'first s':>8s} {'steady fps':>10s} "
                     f"{'ms/frame':>9s} {'GFLOP/s':>8s} {'RSS MB':>8s}")
        for k, v in r["runs"].items():
            lines.append(f"{k:28s} {v['total_s']:9.3f} {v['cpu_s']:8.3f} {v['first_block_s']:8.3f} "
                         f"{(v['steady_fps'] or 0):10.1f} {v['ms_per_frame']:9.2f} {v.get('gflops', 0):8.1f} "
                         f"{v['peak_rss_mb']:8.0f}")
        c = r["cached_vs_naive"]
        lines.append(f"cached vs naive at {c['frames']} frames: wall x{c['fp32_wall']} (fp32), cpu x{c['fp32_cpu']}, "
                     f"FLOPs x{c['flop_ratio']}; default precision {r['default_precision']}")
        if "scaling" in r:
            for f, v in r["scaling"].items():
                lines.append(f"  {f:>5s} frames: {v['ms_per_frame']:.2f} ms/frame (cpu {v['cpu_ms_per_frame']:.2f}), "
                             f"peak RSS {v['peak_rss_mb']:.0f} MB, cache {v['cache_mb_peak']:.1f} MB")
            lines.append(f"  per-frame spread vs the shortest: {r['scaling_spread']}")
        if "profile_top_ops" in r:
            ops = r["profile_top_ops"][:8]
            lines.append("top ops: " + ", ".join(f"{o['op']} {100 * o['share']:.0f}%" for o in ops))
        if r.get("targets"):
            lines.append("targets: " + ", ".join(f"{k}: {v['value']} ({'met' if v['met'] else 'MISSED'})"
                                                 for k, v in r["targets"].items()))
    return "\n".join(lines)


@command("bench", "benchmark the cached streaming engine (speed, latency, memory)")
def cmd_bench(argv):
    from .engine import physical_cores
    p = argparse.ArgumentParser(prog="intercmdm bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="base,demo", help="comma-separated presets (base, demo, tiny)")
    p.add_argument("--json", action="store_true", help="print the report as JSON (else a table)")
    p.add_argument("--out", default=None, help="also write the JSON report to this file")
    p.add_argument("--threads", type=int, default=physical_cores(), help="torch threads (default: physical cores)")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--repeat", type=int, default=2, help="best of N for the latency runs")
    p.add_argument("--quick", action="store_true", help="tiny frame counts (a smoke test)")
    p.add_argument("--profile", action="store_true", help="also profile the top operators")
    p.add_argument("--no-bf16", dest="bf16", action="store_false", help="skip the bf16 engine")
    p.add_argument("--skip-scaling", action="store_true", help="skip the 300/1200/3840-frame runs")
    p.add_argument("--scaling-only", action="store_true", help=argparse.SUPPRESS)   # the child process
    p.add_argument("--precision", choices=("fp32", "bf16"), default="bf16", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.threads < 1 or a.steps < 1 or a.repeat < 1:
        raise ValueError("--threads, --steps and --repeat must be >= 1")
    if a.quick:
        a.steps = min(a.steps, 4)
        a.repeat = 1
    import torch
    torch.set_num_threads(a.threads)
    report = {"machine": machine_info(),
              "matmul_peak": {} if a.scaling_only else matmul_peak(a.threads, 0.2 if a.quick else 0.6),
              "note": "wall-clock timings on the machine as found; see machine.loadavg for contention",
              "configs": []}
    if a.scaling_only:
        report["configs"] = [bench_preset(a.preset, a)]
        print(json.dumps(report))
        return 0
    for name in [s.strip() for s in a.preset.split(",") if s.strip()]:
        _log(f"bench {name} ...")
        r = bench_preset(name, a)
        r["targets"] = targets(r) if name == "base" else {}
        peak = report["matmul_peak"][f"{'bf16' if r['default_precision'] == 'bf16' else 'fp32'}_square_1024"]
        r["gflops_vs_peak"] = round(r["gflops"] / peak, 3) if peak else None
        report["configs"].append(r)
    report["machine"]["loadavg_end"] = list(os.getloadavg())
    text = json.dumps(report, indent=2)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text)
    print(text if a.json else table(report))
    return 0
