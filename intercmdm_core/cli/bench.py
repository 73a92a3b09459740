"""`intercmdm bench`: streaming benchmark of the cached engine (issues 5 and 13, docs/ENGINE.md).

    intercmdm bench [--preset base,demo] [--json] [--out FILE] [--threads auto|N] [--device cpu|cuda]
                    [--steps 20] [--quick] [--profile] [--no-bf16] [--no-int8] [--skip-scaling]
                    [--window-hop H]

For every preset (random weights; speed does not depend on their values): 20 steps, CFG on (the
preset's scale), block size 3 (12 frames), the pyramid schedule with the preset's stagger and
window. The text tokens are computed once up front with the preset's text encoder (DistilBERT
architecture with random weights for Base, MiniLM for demo when installed, else the random encoder)
and its time is reported separately, so it does not dominate; the encoder stays loaded, so the RSS
includes it. Reported:

- the machine: CPU flags that decide the fast precision (AMX, AVX-512-BF16, AVX-512-VNNI, AVX2),
  measured matmul peaks per precision (fp32, bf16, int8 = torch's dynamic int8 Linear; fp16 on a GPU)
  at the physical cores and at one thread, and the memory read bandwidth;
- the quality of every reduced precision on trained weights (the bundled demo checkpoint): max joint
  difference vs fp32 on the same seed (the engine's output, clean-up off; the cleaned difference
  beside it) and the long-horizon B/NB (`trained_quality`);
- per preset: threads decided by measurement (1 vs the physical cores, `--threads auto`); every
  precision's latency runs, and the default precision = the fastest whose joints stay within 1 cm of
  fp32's (random weights and trained weights) and whose B/NB stays within 5 %;
- first-block latency (text tokens precomputed; the text-encoder time for one caption beside it),
  steady-state FPS (frames after the second block / time after it), totals for 90 and 300 frames;
- the roofline: first block against its memory floor (steps x the engine's weight bytes / bandwidth)
  and its compute floor (its FLOPs / the precision's peak); steady state as a share of that peak;
- cached-vs-naive at 300 frames in the same process (naive = the uncached sampler), against the
  FLOP cap (the FLOP ratio of the two);
- in a fresh process holding one engine: per-frame cost and peak RSS at 300, 1200 and 3840 frames at
  EQUAL caption density (a caption every 120 frames), and apart from it the caption density at a
  fixed length (600 frames with 1, 2, 5 captions) with the cost of one caption change;
- on a GPU (`--device cuda`): peak GPU memory and the paper's A100 lines;
- with --profile: the top operators of a cached run.

Timings are wall clock (and CPU time of this process, which a shared machine disturbs less); every
latency figure is the best of `--repeat` runs. The load average is recorded with the numbers.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time

from ..config import FPS
from ..resources import PRESETS_DIR
from .main import command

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


CPU_FLAGS = ("amx_bf16", "amx_tile", "amx_int8", "avx512_bf16", "avx512_vnni", "avx_vnni", "avx512f", "avx2")


def first_cpu_info() -> dict:
    """The first processor's block of /proc/cpuinfo as ``{key: value}`` (``{}`` where it is unreadable)."""
    info = {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if not line.strip():
                    if info:
                        break
                    continue
                key, _, val = line.partition(":")
                info.setdefault(key.strip(), val.strip())
    except OSError:
        pass
    return info


def cpu_flags(info: dict | None = None) -> dict:
    """The CPU flags that decide the fast precision: AMX, AVX-512-BF16, AVX-512-VNNI, AVX2 (/proc/cpuinfo)."""
    flags = set((first_cpu_info() if info is None else info).get("flags", "").split())
    return {k: k in flags for k in CPU_FLAGS}


def machine_info() -> dict:
    import torch

    from ..sampling.engine import physical_cores
    info = first_cpu_info()
    try:
        cap = torch.backends.cpu.get_cpu_capability()
    except Exception:  # older torch
        cap = "unknown"
    flags = cpu_flags(info)
    # a model name such as "AMD EPYC" covers several generations: family / model / stepping tell them
    # apart (family 23 = Zen 1/2, 25 = Zen 3/4 on AMD; 6 on Intel)
    out = {"cpu": info.get("model name") or platform.processor(),
           "cpu_id": {k.replace(" ", "_"): info[k] for k in ("vendor_id", "cpu family", "model", "stepping")
                      if k in info},
           "logical_cpus": os.cpu_count(),
           "physical_cores": physical_cores(), "torch_threads": torch.get_num_threads(),
           "torch": torch.__version__, "capability": cap, "flags": flags,
           "amx_bf16": flags["amx_bf16"], "avx512_bf16": flags["avx512_bf16"],
           "quantized_engine": torch.backends.quantized.engine, "loadavg": list(os.getloadavg()),
           "python": platform.python_version()}
    if torch.cuda.is_available():
        out["gpu"] = torch.cuda.get_device_name(0)
    return out


def _best_rate(fn, work: float, seconds: float, sync=None) -> float:
    """Best-of rate (work per second) of fn() over about `seconds`."""
    fn()
    if sync:
        sync()
    best, t_end = 0.0, time.perf_counter() + seconds
    while time.perf_counter() < t_end:
        t = time.perf_counter()
        for _ in range(5):
            fn()
        if sync:
            sync()
        best = max(best, work * 5 / (time.perf_counter() - t))
    return best


def matmul_peak(threads: int, seconds: float = 0.6, device: str = "cpu") -> dict:
    """Measured matmul peaks in GFLOP/s per precision -- a large square GEMM (`*_square_1024`) and the
    engine's steady-state shape (2 people x 60 rows x 512 -> 1536) -- and the memory read bandwidth
    (GB/s, a 256 MB reduction: what streaming the weights needs). int8 is torch's dynamic int8 Linear
    (the engine's int8 format), activation quantization included; fp32_onednn is oneDNN's fp32 Linear
    (the engine's fp32 path on the CPU). `precision_peak` takes the better fp32 of the two."""
    import torch

    from ..sampling.engine import _can_int8, _can_onednn_fp32, _int8_linear
    torch.set_num_threads(threads)
    dev = torch.device(device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else None
    out = {}
    dts = [("fp32", torch.float32), ("bf16", torch.bfloat16)] + ([("fp16", torch.float16)] if dev.type == "cuda" else [])
    shapes = (("square_1024", (1, 1024, 1024, 1024)), ("engine_2x60x512x1536", (2, 60, 512, 1536)))
    for name, dt in dts:
        for label, (b, m, k, n) in shapes:
            x, w = torch.randn(b, m, k, dtype=dt, device=dev), torch.randn(b, k, n, dtype=dt, device=dev)
            out[f"{name}_{label}"] = round(_best_rate(lambda: torch.bmm(x, w), 2.0 * b * m * k * n, seconds, sync) / 1e9, 1)
    if dev.type == "cpu" and _can_onednn_fp32():
        # the engine's fp32 path: oneDNN's Linear on [dout, din] views (its BLAS can differ from bmm's)
        lin = torch.ops.mkldnn._linear_pointwise
        for label, (b, m, k, n) in shapes:
            xs, ws = [torch.randn(m, k) for _ in range(b)], [torch.randn(k, n).t() for _ in range(b)]
            out[f"fp32_onednn_{label}"] = round(_best_rate(lambda: [lin(x, w, None, "none", [], "") for x, w in zip(xs, ws)],
                                                           2.0 * b * m * k * n, seconds) / 1e9, 1)
    if dev.type == "cpu" and _can_int8():
        for label, (b, m, k, n) in shapes:
            lins = [_int8_linear(torch.randn(k, n) / k ** 0.5, torch.zeros(n)) for _ in range(b)]
            xs = [torch.randn(m, k) for _ in range(b)]
            out[f"int8_{label}"] = round(_best_rate(lambda: [lin(x) for lin, x in zip(lins, xs)],
                                                    2.0 * b * m * k * n, seconds) / 1e9, 1)
    big = torch.ones(64 * 2 ** 20, device=dev)           # 256 MB
    out["memory_read_gbps"] = round(_best_rate(lambda: big.sum(), big.numel() * 4, min(seconds, 0.5), sync) / 1e9, 2)
    del big
    return out


def precision_peak(peaks: dict, precision: str) -> float | None:
    """The square-GEMM peak of a precision: for fp32 the better of the batched matmul and oneDNN's
    Linear (the engine uses oneDNN's on the CPU; a ratio to the slower would flatter it)."""
    vals = [peaks.get(f"{precision}_square_1024"), peaks.get(f"{precision}_onednn_square_1024")]
    vals = [v for v in vals if v]
    return max(vals) if vals else None


def merge_peaks(a: dict, b: dict) -> dict:
    """The better of two peak measurements, per figure: contention on a shared machine only ever
    lowers a measured peak, so the larger is the better estimate of what the machine can do."""
    return {k: max(a.get(k, 0.0), b.get(k, 0.0)) for k in {**a, **b}}


def refresh_peaks(a) -> None:
    """Measure the peaks once more (after the latency runs, so minutes after the first measurement)
    and keep the better of the two per figure (`merge_peaks`)."""
    import torch
    if not a.peaks:
        return
    secs = 0.2 if a.quick else 0.6
    same = a.peaks_1 is a.peaks                     # one thread: the same measurement
    a.peaks = merge_peaks(a.peaks, matmul_peak(a.threads_n, secs, a.device))
    a.peaks_1 = a.peaks if same else merge_peaks(a.peaks_1, matmul_peak(1, secs, a.device))
    torch.set_num_threads(a.threads_n)
    a.peak_measurements += 1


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
    from ..model.text import DistilBertEncoder, MiniLMEncoder, RandomTextEncoder
    if not quick:
        try:
            if cfg.text.kind == "distilbert":
                return DistilBertEncoder.random_for_tests(max_tokens=cfg.text.max_tokens), "distilbert (random weights)"
            if cfg.text.kind == "minilm":
                return MiniLMEncoder(max_tokens=cfg.text.max_tokens), "minilm"
        except Exception as exc:  # tokenizers / model files missing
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
    from ..timeline import parse_timeline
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


def timed_generate(pipe, timeline, *, steps, engine, seed=0, repeat=1, start_candidates=1):
    """Best-of-`repeat` run: dict with first-block latency, total, CPU time, steady FPS, peak RSS, and
    (for the engine) its FLOP count at the first and second blocks and in all, forwards, slides,
    segments. steady_fps: the frames after the second block over the time after it, the rate once
    the start-up is done whatever its order (with the first block alone the pyramid's first forwards
    come after the first block; `steady_fps_after_first_block` is the rate after the first block).
    playback_start_s: the earliest start of real-time playback (30 fps) that never waits for a block,
    max over blocks of (ready time - start frame / 30): what a user watching the stream waits."""
    import torch
    cuda = pipe.device.type == "cuda"
    best = None
    for _ in range(repeat):
        first, second = [None, 0.0], [None, 0.0]
        peak = [rss_mb()]
        t0 = [0.0]
        lead = [0.0]         # playback_start_s: the latest (ready time - the block's play time)

        def on_block(start_frame, _j):
            lead[0] = max(lead[0], time.perf_counter() - t0[0] - start_frame / FPS)
            for mark in (first, second):
                if mark[0] is None:
                    mark[0] = time.perf_counter() - t0[0]
                    mark[1] = engine.stats["flops"] if hasattr(engine, "stats") else 0.0
                    break
            peak[0] = max(peak[0], rss_mb())

        if hasattr(engine, "reset_stats"):
            engine.reset_stats()
        if cuda:
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
        c0 = time.process_time()
        t0[0] = time.perf_counter()
        # the engine alone by default: the draw selection (sampling/start.py) costs what
        # `start_selection_cost` measures, depending on the seed
        motion = pipe.generate(timeline, steps=steps, seed=seed, engine=engine, on_block=on_block,
                               start_candidates=start_candidates)
        if cuda:
            torch.cuda.synchronize()
        total = time.perf_counter() - t0[0]
        cpu = time.process_time() - c0
        frames, bf = motion.num_frames, pipe.config.block_frames
        r = {"frames": frames, "captions": len(timeline.segments), "total_s": round(total, 4),
             "cpu_s": round(cpu, 4), "first_block_s": round(first[0], 4),
             "second_block_s": round(second[0], 4) if second[0] is not None else None,
             "steady_fps": round((frames - 2 * bf) / max(1e-9, total - second[0]), 2) if frames > 2 * bf else None,
             "steady_fps_after_first_block": (round((frames - bf) / max(1e-9, total - first[0]), 2)
                                              if frames > bf else None),
             "playback_start_s": round(lead[0], 4),
             "fps": round(frames / total, 2), "ms_per_frame": round(1000 * total / frames, 3),
             "cpu_ms_per_frame": round(1000 * cpu / frames, 3), "peak_rss_mb": round(peak[0], 1)}
        if cuda:
            r["peak_gpu_mb"] = round(torch.cuda.max_memory_allocated() / 2 ** 20, 1)
        if hasattr(engine, "stats"):
            st = engine.stats
            r.update(gflop=round(st["flops"] / 1e9, 2), first_gflop=round(first[1] / 1e9, 2),
                     second_gflop=round(second[1] / 1e9, 2),
                     gflops=round(st["flops"] / 1e9 / total, 2),
                     cache_mb_peak=round(st["cache_bytes_peak"] / 2 ** 20, 2),
                     cache_tokens_peak=st["cache_tokens_peak"], forwards=st["calls"], slides=st["slides"],
                     segments=st["segments"], context_tokens=st["context_tokens"],
                     computed_tokens=st["computed_tokens"])
        if best is None or r["total_s"] < best["total_s"]:
            best = dict(r, joints=motion.joints, latents=motion.state.latents.clone())
    return best


class _ForcedScores:
    """A start score that answers from a list, one value per call (random weights draw no meaningful
    bodies to score)."""

    def __init__(self, values):
        self.values = list(values)

    def __call__(self, _latents, _decoder_state=None):
        return self.values.pop(0)


def start_selection_cost(pipe, timeline, *, steps, engine, plain: dict, rejected=(0, 1, 3)) -> dict:
    """What the draw selection adds to a new take: the take with its first draw clean (a decode per
    scored block, and the first block held back until the first `start_blocks` blocks are clean), with
    n draws rejected at their last scored block before a clean one (the most a rejected draw costs), and
    with one draw rejected at its first block (the least). The scores are forced. `plain`: the same take
    without the selection (timed_generate's row)."""
    m = min(pipe.config.sampler.start_blocks, -(-plain["frames"] // pipe.config.block_frames))
    out = {"frames": plain["frames"], "blocks_scored": m,
           "plain_total_s": plain["total_s"], "plain_first_block_s": plain["first_block_s"]}
    runs = [(f"rejected_{n}", n, [0.0] * (m - 1) + [1.0]) for n in rejected] + [("rejected_1_at_first_block", 1, [1.0])]
    for key, n, draw in runs:
        # shadows the method for this run; one candidate to spare (start_candidates 1 turns it off)
        pipe.start_score = _ForcedScores(draw * n + [0.0] * m)
        try:
            r = timed_generate(pipe, timeline, steps=steps, engine=engine, repeat=1, start_candidates=n + 2)
        finally:
            del pipe.start_score
        out[key] = {"total_s": r["total_s"], "first_block_s": r["first_block_s"],
                    "extra_s": round(r["total_s"] - plain["total_s"], 4)}
    n_max = max(rejected)
    out["per_rejected_draw_s"] = round((out[f"rejected_{n_max}"]["total_s"] - out["rejected_0"]["total_s"])
                                       / max(1, n_max), 4)
    return out


def _naive_factory(pipe, counter):
    """The uncached reference Denoiser, counting its matmul FLOPs per call."""
    from ..sampling.engine import model_flops_per_token
    from ..sampling.sampler import Denoiser
    cfg = pipe.dit.cfg

    def make(cond, unc, w):
        den = Denoiser(pipe.dit, cond, unc, w)
        nb = 1 if unc is None or w == 1.0 else 2

        def call(z, k, mask, positions):
            tokens = 2 * z.shape[2]
            # modulation Linear(d -> 6d) per token and layer too: the reference computes it per token
            per = model_flops_per_token(cfg, tokens, cond[0].shape[-2] + 1) + 2 * cfg.layers * 6 * cfg.hidden ** 2
            counter[0] += nb * tokens * per
            return den(z, k, mask, positions)
        return call
    return make


QUALITY_M = 0.01          # a reduced precision is used only if its joints stay within 1 cm of fp32's


LONG_TIMELINE = "presets/timelines/cmu_long.json"     # eight captions, 612 frames, every mask


def trained_quality(a, precisions: list) -> dict:
    """The quality cost of each reduced precision on TRAINED weights (the bundled demo checkpoint; the
    bench's random weights hide how much a trained model amplifies rounding): max joint difference vs
    fp32 on the same seed over the first block and over 96 frames of the engine's own output (the
    clean-up pass off: its contact and separation decisions are thresholds, and a millimetre upstream
    can flip one and move a joint by centimetres, whatever made the millimetre; the cleaned difference
    is reported beside it), and the long-horizon B/NB of a latent rollout of
    presets/timelines/cmu_long.json as a user gets it (within 5 % of fp32's to pass)."""
    import torch

    from ..pipeline import InterCMDMPipeline
    from ..timeline import load_timeline
    try:
        pipe = InterCMDMPipeline.from_checkpoint(device=a.device)
    except Exception as exc:  # checkpoint or its text encoder missing
        return {"skipped": f"demo checkpoint unavailable: {exc}"}
    frames, steps = (24, min(a.steps, 4)) if a.quick else (96, None)
    tl = _timeline(frames, None)
    long_tl = load_timeline(PRESETS_DIR.parent / LONG_TIMELINE)
    if a.quick:
        from ..timeline import Timeline
        long_tl = Timeline(long_tl.segments[:2])
    out, ref = {"checkpoint": pipe.model_id, "frames": frames, "long_timeline": LONG_TIMELINE}, {}
    # one thread: this is about quality, not speed (the result does not depend on it), and a second
    # thread on a busy machine can make it ten times slower
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        _trained_runs(pipe, precisions, tl, long_tl, steps, out, ref)
    finally:
        torch.set_num_threads(threads)
    return out


def _trained_runs(pipe, precisions, tl, long_tl, steps, out, ref):
    import numpy as np

    from ..eval.metrics import bnb_ratio
    for p in precisions:
        eng = pipe.engine(p)
        j = pipe.generate(tl, steps=steps, seed=0, engine=eng, start_candidates=1, cleanup=False).joints
        jc = pipe.generate(tl, steps=steps, seed=0, engine=eng, start_candidates=1).joints
        lm = pipe.generate(long_tl, steps=steps, seed=0, engine=eng, start_candidates=1)
        row = {"bnb_ratio": round(float(bnb_ratio(lm.joints, lm.boundaries)), 4)}
        if p == "fp32":
            ref.update(j=j, jc=jc, bnb=row["bnb_ratio"])
        else:
            d = np.abs(j - ref["j"]).max(axis=(0, 2, 3))
            row["max_joint_diff_first_block_m"] = round(float(d[:12].max()), 5)
            row["max_joint_diff_vs_fp32_m"] = round(float(d.max()), 5)
            row["max_joint_diff_vs_fp32_cleaned_m"] = round(float(np.abs(jc - ref["jc"]).max()), 5)
            row["bnb_change"] = round(row["bnb_ratio"] / ref["bnb"] - 1.0, 4)
            row["passes_quality"] = bool(row["max_joint_diff_vs_fp32_m"] <= QUALITY_M and abs(row["bnb_change"]) <= 0.05)
        out[p] = row


def _precisions(a) -> list:
    from ..sampling.engine import _can_int8
    if a.device != "cpu":
        return ["fp32", "bf16", "fp16"] if a.bf16 else ["fp32", "fp16"]
    out = ["fp32"] + (["bf16"] if a.bf16 else [])
    if a.int8 and _can_int8():
        out.append("int8")
    return out


def choose_threads(pipe, engine, steps: int, frames: int = 60, repeat: int = 2) -> dict:
    """Threads decided by measurement: the same short generate with 1 thread and with every physical
    core, alternated `repeat` times; the faster wins (on a shared machine the second thread can cost
    more than it brings)."""
    import torch

    from ..sampling.engine import physical_cores
    cands = sorted({1, physical_cores()})
    times = {t: [] for t in cands}
    for _ in range(repeat):
        for t in cands:
            torch.set_num_threads(t)
            r = timed_generate(pipe, _timeline(frames, None), steps=steps, engine=engine)
            times[t].append(r["total_s"])
    best = min(cands, key=lambda t: min(times[t]))
    torch.set_num_threads(best)
    engine.threads = best
    return {"chosen": best, "measured_total_s": {str(t): min(v) for t, v in times.items()}, "frames": frames}


def roofline(run: dict, weight_bytes: int, peaks: dict, precision: str, steps: int, block_frames: int = 12) -> dict:
    """A run against its floors. First block: `steps` forwards, each reading the engine's weights once
    (both CFG branches share the read), so the memory floor is steps x weight bytes / bandwidth; its
    compute floor is its FLOPs / the precision's square-GEMM peak. Steady state (after the second
    block, as `timed_generate`'s steady_fps): its FLOPs / peak."""
    bw = peaks.get("memory_read_gbps")
    peak = precision_peak(peaks, precision)
    out = {"precision": precision, "weight_mb": round(weight_bytes / 2 ** 20, 1), "passes": steps,
           "bandwidth_gbps": bw, "peak_gflops": peak}
    if bw:
        mem = steps * weight_bytes / (bw * 1e9)
        out["first_block_memory_floor_s"] = round(mem, 4)
        out["first_block_vs_memory_floor"] = round(run["first_block_s"] / mem, 2)
    if peak:
        comp = run["first_gflop"] / peak
        out["first_block_compute_floor_s"] = round(comp, 4)
        floor = max(comp, out.get("first_block_memory_floor_s", 0.0))
        out["first_block_vs_floor"] = round(run["first_block_s"] / floor, 2) if floor else None
        steady_gflop = run["gflop"] - run.get("second_gflop", 0.0)
        steady_s = run["total_s"] - (run.get("second_block_s") or 0.0)
        if steady_gflop > 0 and steady_s > 0:
            out["steady_gflops"] = round(steady_gflop / steady_s, 1)
            out["steady_share_of_peak"] = round(steady_gflop / steady_s / peak, 3)
            out["steady_fps_at_peak"] = round((run["frames"] - 2 * block_frames) / (steady_gflop / peak), 1)
    return out


def bench_preset(name: str, a) -> dict:
    import numpy as np
    import torch

    from ..config import InterCMDMConfig
    from ..sampling.engine import StreamEngine
    from ..pipeline import InterCMDMPipeline

    cfg = InterCMDMConfig.preset(name)
    if a.window_hop is not None:
        cfg.sampler.window_hop = a.window_hop
        cfg.validate()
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
    pipe = InterCMDMPipeline.from_config(cfg, seed=0, text_encoder=text, device=a.device)
    randomize(pipe.dit, 0)
    res = {"preset": name, "device": a.device, "dit_params_m": round(pipe.dit.num_parameters() / 1e6, 2),
           "vae_params_m": round(sum(p.numel() for p in pipe.vae.parameters()) / 1e6, 2),
           "text_encoder": enc_name, "text_encoder_s_per_caption": round(text.seconds_per_caption, 4),
           "steps": steps, "cfg_scale": cfg.sampler.cfg_scale, "stagger": cfg.sampler.stagger,
           "window_blocks": cfg.sampler.window_blocks, "window_hop": cfg.sampler.window_hop,
           "block_frames": cfg.block_frames,
           "rss_after_load_mb": round(rss_mb(), 1), "rss_before_load_mb": round(rss0, 1)}
    # share_weights=False: the naive (uncached) runs below read the model's own contiguous weights; the
    # scaling child shares them as a user's pipeline does (one copy, the deployment RSS)
    engines = {p: StreamEngine(pipe.dit, precision=p, threads=a.threads_n, share_weights=False)
               for p in _precisions(a)}
    res["rss_with_engines_mb"] = round(rss_mb(), 1)
    res["bf16_prepacked"] = bool(engines["bf16"].prepacked) if "bf16" in engines else None
    # warm-up (levels, RoPE tables, allocator)
    for eng in engines.values():
        pipe.generate(_timeline(24, None), steps=min(steps, 4), engine=eng, start_candidates=1)
    if a.threads == "auto" and a.device == "cpu":
        _log(f"  {name}: threads by measurement (1 vs {a.threads_n})")
        res["threads"] = choose_threads(pipe, engines["fp32"], steps, frames=24 if quick else 60,
                                        repeat=1 if quick else 2)
    else:
        res["threads"] = {"chosen": torch.get_num_threads(), "measured_total_s": None}
    threads = res["threads"]["chosen"]
    for eng in engines.values():
        eng.threads = threads

    # -- latency and totals, one caption --------------------------------------------------------
    res["total_s"], res["runs"] = {}, {}
    ref, joints = {}, {}
    for f in lat_frames:
        for label, eng in engines.items():
            _log(f"  {name}: {f} frames, cached {label}")
            r = timed_generate(pipe, _timeline(f, None), steps=steps, engine=eng, repeat=a.repeat)
            row = {k: v for k, v in r.items() if k not in ("joints", "latents")}
            joints[label, f] = r["joints"]
            if label == "fp32":
                ref[f] = (r["joints"], r["latents"])
            else:
                row["max_joint_diff_vs_fp32_m"] = float(np.abs(r["joints"] - ref[f][0]).max())
                lat = ref[f][1]
                row["max_latent_rel_diff_vs_fp32"] = float((r["latents"] - lat).abs().max() / lat.abs().max())
            res["runs"][f"cached_{label}_{f}"] = row
    res["precisions"] = {}
    for label in engines:
        rows = [res["runs"][f"cached_{label}_{f}"] for f in lat_frames]
        diff = max(rw.get("max_joint_diff_vs_fp32_m", 0.0) for rw in rows)
        res["precisions"][label] = {"total_s": rows[-1]["total_s"], "first_block_s": min(rw["first_block_s"] for rw in rows),
                                    "steady_fps": rows[-1]["steady_fps"], "max_joint_diff_vs_fp32_m": diff,
                                    "passes_quality": bool(diff <= QUALITY_M),
                                    "weight_mb": round(engines[label].weight_bytes() / 2 ** 20, 1)}
    tq = a.trained_quality
    for label, v in res["precisions"].items():
        t = tq.get(label, {})
        v["random_weights_pass"] = v["passes_quality"]
        if "passes_quality" in t:                 # trained weights decide too (see trained_quality)
            v["trained_weights_pass"] = t["passes_quality"]
            v["passes_quality"] = v["passes_quality"] and t["passes_quality"]
    ok = [p for p, v in res["precisions"].items() if v["passes_quality"]]
    best_label = min(ok, key=lambda p: res["precisions"][p]["total_s"])
    res["default_precision"] = best_label
    res["quality_limit_m"] = QUALITY_M
    for f in lat_frames:
        res["total_s"][str(f)] = res["runs"][f"cached_{best_label}_{f}"]["total_s"]
    main_run = res["runs"][f"cached_{best_label}_{lat_frames[-1]}"]
    # the first block is the same work in every run of one precision: the best of them
    first_run = min((res["runs"][f"cached_{best_label}_{f}"] for f in lat_frames), key=lambda r: r["first_block_s"])
    res["first_block_s"] = first_run["first_block_s"]
    res["first_block_with_text_s"] = round(res["first_block_s"] + text.seconds_per_caption, 4)
    res["steady_fps"] = main_run["steady_fps"]
    res["gflops"] = main_run["gflops"]
    if "peak_gpu_mb" in main_run:
        res["peak_gpu_mb"] = main_run["peak_gpu_mb"]
    refresh_peaks(a)
    torch.set_num_threads(threads)
    res["roofline"] = {}
    for label, eng in engines.items():
        run = dict(res["runs"][f"cached_{label}_{lat_frames[-1]}"])
        fr = min((res["runs"][f"cached_{label}_{f}"] for f in lat_frames), key=lambda r: r["first_block_s"])
        run["first_block_s"], run["first_gflop"] = fr["first_block_s"], fr["first_gflop"]
        res["roofline"][label] = roofline(run, eng.weight_bytes(), a.peaks_1 if threads == 1 else a.peaks,
                                          label, steps, cfg.block_frames)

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
                                               np.abs(naive["joints"] - ref[f][0]).max()))
    flop_ratio = naive_flops / max(1.0, fp["gflop"] * 1e9)
    res["cached_vs_naive"] = {
        "frames": f, "fp32_wall": round(naive["total_s"] / fp["total_s"], 2),
        "fp32_cpu": round(naive["cpu_s"] / fp["cpu_s"], 2), "flop_ratio": round(flop_ratio, 2),
        "fp32_wall_vs_flop_cap": round(naive["total_s"] / fp["total_s"] / flop_ratio, 3),
        f"{best_label}_wall": round(naive["total_s"] / main_run["total_s"], 2)}

    # -- the draw selection's cost on a new take (not in the figures above) -------------------------
    _log(f"  {name}: {f} frames, cached {best_label}, with the draw selection (forced scores)")
    res["start_selection"] = start_selection_cost(pipe, _timeline(f, None), steps=steps, engine=engines[best_label],
                                                  plain=main_run)

    # -- the first block alone (sampler.first_block_alone, on in the runs above) against the pyramid --
    sc = pipe.config.sampler
    if sc.first_block_alone:
        _log(f"  {name}: {'/'.join(map(str, lat_frames))} frames, cached {best_label}, the first block in the pyramid")
        sc.first_block_alone = False
        try:
            pyr = {fr: timed_generate(pipe, _timeline(fr, None), steps=steps, engine=engines[best_label],
                                      repeat=a.repeat) for fr in lat_frames}
        finally:
            sc.first_block_alone = True
        res["first_block_alone"] = {
            "first_block_s": res["first_block_s"],
            "pyramid_first_block_s": min(r["first_block_s"] for r in pyr.values()),
            "total_s": {str(fr): res["runs"][f"cached_{best_label}_{fr}"]["total_s"] for fr in lat_frames},
            "pyramid_total_s": {str(fr): r["total_s"] for fr, r in pyr.items()},
            "steady_fps": main_run["steady_fps"], "pyramid_steady_fps": pyr[lat_frames[-1]]["steady_fps"],
            "steady_fps_after_first_block": main_run["steady_fps_after_first_block"],
            "pyramid_steady_fps_after_first_block": pyr[lat_frames[-1]]["steady_fps_after_first_block"],
            "second_block_s": main_run["second_block_s"],
            "pyramid_second_block_s": pyr[lat_frames[-1]]["second_block_s"],
            "playback_start_s": {str(fr): res["runs"][f"cached_{best_label}_{fr}"]["playback_start_s"]
                                 for fr in lat_frames},
            "pyramid_playback_start_s": {str(fr): r["playback_start_s"] for fr, r in pyr.items()},
            "max_joint_diff_m": max(float(np.abs(pyr[fr]["joints"] - joints[best_label, fr]).max())
                                    for fr in lat_frames)}

    def fp32_beside(what: str, ours: str, theirs: str, **engine_kw) -> dict:
        """The default fp32 engine's runs beside another fp32 engine's (`engine_kw`), same timelines."""
        _log(f"  {name}: {'/'.join(map(str, lat_frames))} frames, cached fp32, {what}")
        other = StreamEngine(pipe.dit, precision="fp32", threads=threads, share_weights=False, **engine_kw)
        pipe.generate(_timeline(24, None), steps=min(steps, 4), engine=other, start_candidates=1)
        runs = {fr: timed_generate(pipe, _timeline(fr, None), steps=steps, engine=other, repeat=a.repeat)
                for fr in lat_frames}
        return {
            f"{ours}_first_block_s": res["precisions"]["fp32"]["first_block_s"],
            f"{theirs}_first_block_s": min(r["first_block_s"] for r in runs.values()),
            f"{ours}_total_s": {str(fr): res["runs"][f"cached_fp32_{fr}"]["total_s"] for fr in lat_frames},
            f"{theirs}_total_s": {str(fr): r["total_s"] for fr, r in runs.items()},
            f"{ours}_steady_fps": res["precisions"]["fp32"]["steady_fps"],
            f"{theirs}_steady_fps": runs[lat_frames[-1]]["steady_fps"],
            "max_joint_diff_m": max(float(np.abs(runs[fr]["joints"] - joints["fp32", fr]).max())
                                    for fr in lat_frames)}

    # -- fp32's matmul: oneDNN's Linear (the engine's CPU default) against the batched one ------------
    if engines["fp32"].onednn:
        res["fp32_matmul"] = fp32_beside("the batched matmul", "onednn", "batched", onednn=False)
    # -- fp32 on oneDNN: the default's prepacked weights against views of the stacks only --------------
    if engines["fp32"].prepack_fp32:
        res["fp32_prepack"] = {"prepacked": list(engines["fp32"].prepack_fp32),
                               **fp32_beside("no prepacked weights", "prepacked", "views", prepack=())}

    # -- timeline length and caption density: in a fresh process that holds only the chosen engine,
    #    so that its peak RSS is what a user's process needs (text encoder included) ------------------
    res["engine_weight_mb"] = round(engines[best_label].weight_bytes() / 2 ** 20, 1)
    if not a.skip_scaling:
        child = _run_scaling_child(name, a, best_label, threads)
        res["scaling"], res["caption_density"] = child["scaling"], child["caption_density"]
        base = res["scaling"][str(scale_frames[0])]["ms_per_frame"]
        res["scaling_spread"] = {k: round(v["ms_per_frame"] / base - 1.0, 3) for k, v in res["scaling"].items()}
        # the same per forward: a short take pays the pyramid's fill and drain over fewer blocks (more
        # forwards per frame), so its per-frame cost is higher though no forward costs more
        per_fwd = {k: v["total_s"] / v["forwards"] for k, v in res["scaling"].items() if v.get("forwards")}
        if str(scale_frames[0]) in per_fwd:
            f0 = per_fwd[str(scale_frames[0])]
            res["scaling_spread_per_forward"] = {k: round(v / f0 - 1.0, 3) for k, v in per_fwd.items()}
            res["scaling_forwards_per_block"] = {
                k: round(v["forwards"] * res["block_frames"] / int(k), 2) for k, v in res["scaling"].items()}
        res["caption_change_s"] = child["caption_change_s"]
    res["peak_rss_process_mb"] = round(peak_rss_mb(), 1)
    # the deployment figure: the peak of the one-engine process, else this (multi-engine) process's
    res["peak_rss_mb"] = (max(v["peak_rss_process_mb"] for v in res["scaling"].values()) if "scaling" in res
                          else res["peak_rss_process_mb"])
    res["peak_rss_gb_decimal"] = round(res["peak_rss_mb"] * 2 ** 20 / 1e9, 3)
    if a.device == "cuda":
        res["vs_paper_a100"] = vs_paper(res)

    # -- profile ------------------------------------------------------------------------------------
    if a.profile:
        from torch.profiler import profile
        eng = engines[best_label]
        with profile() as prof:
            pipe.generate(_timeline(lat_frames[0], None), steps=steps, engine=eng, start_candidates=1)
        rows = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)[:12]
        tot = sum(e.self_cpu_time_total for e in prof.key_averages())
        res["profile_top_ops"] = [{"op": e.key, "self_ms": round(e.self_cpu_time_total / 1000, 1),
                                   "share": round(e.self_cpu_time_total / max(1, tot), 3), "calls": e.count}
                                  for e in rows]
    return res


PAPER_A100 = {"total_90_s": 1.014, "first_block_s": 0.662, "ms_per_block": 50.3, "peak_gpu_mb": 566.0}


def vs_paper(res: dict) -> dict:
    """GPU run against the paper's A100 figures (lower is better on every line)."""
    ours = {"total_90_s": res["total_s"].get("90"), "first_block_s": res["first_block_s"],
            "ms_per_block": round(1000 * res["block_frames"] / res["steady_fps"], 2) if res.get("steady_fps") else None,
            "peak_gpu_mb": res.get("peak_gpu_mb")}
    return {k: {"ours": ours[k], "paper": v, "ahead": (ours[k] is not None and ours[k] < v)}
            for k, v in PAPER_A100.items()}


def _run_scaling_child(name: str, a, precision: str, threads: int) -> dict:
    import subprocess
    cmd = [sys.executable, "-m", "intercmdm_core", "bench", "--preset", name, "--scaling-only",
           "--precision", precision, "--threads", str(threads), "--steps", str(a.steps),
           "--device", a.device, "--json"]
    if a.quick:
        cmd.append("--quick")
    if a.window_hop is not None:
        cmd += ["--window-hop", str(a.window_hop)]
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env = dict(os.environ, PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"scaling child failed ({out.returncode}): {out.stderr[-2000:]}")
    return json.loads(out.stdout)["configs"][0]


_KEEP = ("captions", "total_s", "cpu_s", "ms_per_frame", "cpu_ms_per_frame", "peak_rss_mb", "cache_mb_peak",
         "cache_tokens_peak", "gflops", "steady_fps", "forwards", "slides", "segments", "context_tokens",
         "computed_tokens")


def _scaling_child(name: str, a, cfg, scale_frames, seg) -> dict:
    """In this (fresh) process, one engine: per-frame cost and peak RSS at each timeline length at equal
    caption density (a caption every `seg` frames), then the caption density at a fixed length (1, 2
    and 5 captions over `5 * seg` frames) and the cost of one caption change (least-squares slope of
    the total time over the number of changes)."""
    import numpy as np
    import torch

    from ..sampling.engine import StreamEngine
    from ..pipeline import InterCMDMPipeline
    enc, enc_name = _text_encoder(cfg, a.quick)
    text = PrecomputedText(enc, _captions(a.quick, seg))
    pipe = InterCMDMPipeline.from_config(cfg, seed=0, text_encoder=text, device=a.device)
    randomize(pipe.dit, 0)
    torch.set_num_threads(a.threads_n)
    eng = StreamEngine(pipe.dit, threads=a.threads_n, precision=a.precision)
    pipe.generate(_timeline(24, None), steps=min(a.steps, 4), engine=eng, start_candidates=1)
    scaling = {}
    for f in scale_frames:
        _log(f"  {name}: {f} frames in segments of {seg}, cached {a.precision} (own process)")
        r = timed_generate(pipe, _timeline(f, seg), steps=a.steps, engine=eng, repeat=1)
        scaling[str(f)] = {k: r[k] for k in _KEEP}
        scaling[str(f)]["peak_rss_process_mb"] = round(peak_rss_mb(), 1)
    density, frames = {}, 5 * seg
    for n in (1, 2, 5):
        _log(f"  {name}: {frames} frames, {n} caption(s), cached {a.precision} (own process)")
        r = timed_generate(pipe, _timeline(frames, frames // n), steps=a.steps, engine=eng, repeat=1)
        density[str(n)] = {k: r[k] for k in _KEEP}
    x = np.array([v["captions"] - 1 for v in density.values()], dtype=float)
    y = np.array([v["total_s"] for v in density.values()])
    slope = float(np.polyfit(x, y, 1)[0])
    return {"preset": name, "text_encoder": enc_name, "precision": a.precision,
            "window_hop": cfg.sampler.window_hop, "scaling": scaling,
            "caption_density": {"frames": frames, "runs": density}, "caption_change_s": round(slope, 4)}


def targets(res: dict, machine: dict) -> dict:
    """The issue's targets, as pass/miss with the value and the margin: the per-CPU-kind ratios, and
    the absolute figures of the machine kind (AMX or not)."""
    out = {}

    def add(name, value, goal, higher):
        if value is None:
            return
        ok = value >= goal if higher else value <= goal
        out[name] = {"value": value, "target": goal, "met": bool(ok),
                     "ratio": round(value / goal, 3) if goal else None}
    roof = res.get("roofline", {}).get(res.get("default_precision"), {})
    add("steady_share_of_peak>=0.60", roof.get("steady_share_of_peak"), 0.60, True)
    add("first_block_vs_memory_floor<=1.5", roof.get("first_block_vs_memory_floor"), 1.5, False)
    add("cached_vs_naive_vs_flop_cap>=0.90", res.get("cached_vs_naive", {}).get("fp32_wall_vs_flop_cap"), 0.90, True)
    add("peak_rss_gb<=1.2", res.get("peak_rss_gb_decimal"), 1.2, False)
    spread = res.get("scaling_spread")
    if spread:
        add("per_frame_spread_equal_density<=0.15", max(abs(v) for v in spread.values()), 0.15, False)
    if res.get("device", "cpu") == "cpu":
        amx = machine.get("flags", {}).get("amx_bf16", False)
        add(f"steady_fps>={120 if amx else 80}", res.get("steady_fps"), 120.0 if amx else 80.0, True)
        add(f"first_block_s<={0.30 if amx else 0.6}", res.get("first_block_s"), 0.30 if amx else 0.6, False)
    return out


def table(report: dict) -> str:
    m = report["machine"]
    flags = ",".join(k for k, v in m.get("flags", {}).items() if v) or "none"
    lines = [f"machine: {m['cpu']} | {m['physical_cores']} physical cores, {m['logical_cpus']} logical | "
             f"torch {m['torch']} capability={m['capability']} flags={flags} | load average {m['loadavg']}",
             f"matmul peak (GFLOP/s) and bandwidth: {report['matmul_peak']}"]
    for r in report["configs"]:
        lines.append(f"\n== {r['preset']} (DiT {r['dit_params_m']}M, {r['steps']} steps, CFG {r['cfg_scale']}, "
                     f"stagger {r['stagger']}, window {r['window_blocks']} blocks; text encoder {r['text_encoder']} "
                     f"{1000 * r['text_encoder_s_per_caption']:.1f} ms/caption; threads {r['threads']}) ==")
        lines.append(f"{'run':28s} {'total s':>9s} {'cpu s':>8s} {'first s':>8s} {'steady fps':>10s} "
                     f"{'ms/frame':>9s} {'GFLOP/s':>8s} {'RSS MB':>8s}")
        for k, v in r["runs"].items():
            lines.append(f"{k:28s} {v['total_s']:9.3f} {v['cpu_s']:8.3f} {v['first_block_s']:8.3f} "
                         f"{(v['steady_fps'] or 0):10.1f} {v['ms_per_frame']:9.2f} {v.get('gflops', 0):8.1f} "
                         f"{v['peak_rss_mb']:8.0f}")
        lines.append(f"precisions: {r['precisions']}; default {r['default_precision']}")
        lines.append(f"roofline: {r['roofline'][r['default_precision']]}")
        c = r["cached_vs_naive"]
        lines.append(f"cached vs naive at {c['frames']} frames: wall x{c['fp32_wall']} (fp32), cpu x{c['fp32_cpu']}, "
                     f"FLOPs x{c['flop_ratio']} ({c['fp32_wall_vs_flop_cap']} of the cap)")
        if "start_selection" in r:
            ss = r["start_selection"]
            lines.append(f"draw selection at {ss['frames']} frames ({ss['blocks_scored']} blocks scored): first draw "
                         f"clean {ss['rejected_0']['total_s']:.3f} s (first block {ss['rejected_0']['first_block_s']:.3f} s) "
                         f"against {ss['plain_total_s']:.3f} s ({ss['plain_first_block_s']:.3f} s) without; "
                         f"+{ss['per_rejected_draw_s']:.3f} s per draw rejected at its last scored block, "
                         f"+{ss['rejected_1_at_first_block']['extra_s'] - ss['rejected_0']['extra_s']:.3f} s "
                         f"for one rejected at its first")
        if "first_block_alone" in r:
            fa = r["first_block_alone"]
            lines.append(f"first block alone: first block {fa['first_block_s']:.3f} s against "
                         f"{fa['pyramid_first_block_s']:.3f} s in the pyramid; totals {fa['total_s']} against "
                         f"{fa['pyramid_total_s']}; second block {fa['second_block_s']} against "
                         f"{fa['pyramid_second_block_s']} s; steady {fa['steady_fps']} against "
                         f"{fa['pyramid_steady_fps']} FPS (after the first block: {fa['steady_fps_after_first_block']} "
                         f"against {fa['pyramid_steady_fps_after_first_block']}); playback start "
                         f"{fa['playback_start_s']} against {fa['pyramid_playback_start_s']} s; "
                         f"max joint difference {fa['max_joint_diff_m']} m")
        for key, title, ours, theirs, other in (
                ("fp32_matmul", "fp32 matmul: oneDNN's Linear", "onednn", "batched", "the batched matmul"),
                ("fp32_prepack", "fp32 prepacked ({})", "prepacked", "views", "views only")):
            if key in r:            # `fp32_beside`'s figures: the default engine, then the other
                b = r[key]
                lines.append(f"{title.format(', '.join(b.get('prepacked', [])))}: first block "
                             f"{b[ours + '_first_block_s']} s, totals {b[ours + '_total_s']}, steady "
                             f"{b[ours + '_steady_fps']} FPS against {other}: {b[theirs + '_first_block_s']} s, "
                             f"{b[theirs + '_total_s']}, {b[theirs + '_steady_fps']} FPS; "
                             f"max joint difference {b['max_joint_diff_m']:.1e} m")
        if "scaling" in r:
            for f, v in r["scaling"].items():
                lines.append(f"  {f:>5s} frames, {v['captions']} captions: {v['ms_per_frame']:.2f} ms/frame "
                             f"(cpu {v['cpu_ms_per_frame']:.2f}), {v['slides']} slides, peak RSS "
                             f"{v['peak_rss_mb']:.0f} MB, cache {v['cache_mb_peak']:.1f} MB")
            lines.append(f"  per-frame spread vs the shortest (equal caption density): {r['scaling_spread']}; "
                         f"per forward {r.get('scaling_spread_per_forward')}, forwards per block "
                         f"{r.get('scaling_forwards_per_block')}")
            cd = r["caption_density"]
            lines.append(f"  caption density at {cd['frames']} frames: " + ", ".join(
                f"{n} captions {v['ms_per_frame']:.2f} ms/frame" for n, v in cd["runs"].items())
                + f"; one caption change costs {r['caption_change_s']:.3f} s")
        if "vs_paper_a100" in r:
            lines.append(f"vs the paper's A100: {r['vs_paper_a100']}")
        if "profile_top_ops" in r:
            ops = r["profile_top_ops"][:8]
            lines.append("top ops: " + ", ".join(f"{o['op']} {100 * o['share']:.0f}%" for o in ops))
        if r.get("targets"):
            lines.append("targets: " + ", ".join(f"{k}: {v['value']} ({'met' if v['met'] else 'MISSED'})"
                                                 for k, v in r["targets"].items()))
    return "\n".join(lines)


def _threads_arg(text: str) -> str:
    if text != "auto" and not (text.isdigit() and int(text) >= 1):
        raise argparse.ArgumentTypeError(f"--threads: 'auto' or a whole number >= 1, got {text!r}")
    return text


@command("bench", "benchmark the cached streaming engine (speed, latency, memory)")
def cmd_bench(argv):
    from ..sampling.engine import PRECISIONS, physical_cores
    p = argparse.ArgumentParser(prog="intercmdm bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="base,demo", help="comma-separated presets (base, demo, tiny)")
    p.add_argument("--json", action="store_true", help="print the report as JSON (else a table)")
    p.add_argument("--out", default=None, help="also write the JSON report to this file")
    p.add_argument("--threads", type=_threads_arg, default="auto",
                   help="torch threads, or 'auto' (default): 1 vs the physical cores, by measurement")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--repeat", type=int, default=2, help="best of N for the latency runs")
    p.add_argument("--quick", action="store_true", help="tiny frame counts (a smoke test)")
    p.add_argument("--profile", action="store_true", help="also profile the top operators")
    p.add_argument("--no-bf16", dest="bf16", action="store_false", help="skip the bf16 engine")
    p.add_argument("--no-int8", dest="int8", action="store_false", help="skip the int8 engine")
    p.add_argument("--skip-scaling", action="store_true", help="skip the length and caption-density runs")
    p.add_argument("--window-hop", type=int, default=None,
                   help="the sampler's window_hop (default: the preset's; 1 = the hard-crop window)")
    p.add_argument("--scaling-only", action="store_true", help=argparse.SUPPRESS)   # the child process
    p.add_argument("--precision", choices=PRECISIONS, default="fp32", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.steps < 1 or a.repeat < 1:
        raise ValueError("--steps and --repeat must be >= 1")
    if a.device not in ("cpu", "cuda"):
        raise ValueError(f"--device: cpu or cuda, got {a.device!r}")
    import torch
    if a.device == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: this torch build sees no CUDA GPU")
    if a.quick:
        a.steps = min(a.steps, 4)
        a.repeat = 1
    a.threads_n = physical_cores() if a.threads == "auto" else int(a.threads)
    torch.set_num_threads(a.threads_n)
    a.peaks = {} if a.scaling_only else matmul_peak(a.threads_n, 0.2 if a.quick else 0.6, a.device)
    # the peaks at one thread too, for runs that measure faster with one (the roofline uses the
    # peaks of the thread count a run used)
    a.peaks_1 = (matmul_peak(1, 0.2 if a.quick else 0.6, a.device)
                 if a.threads_n > 1 and not a.scaling_only and a.device == "cpu" else a.peaks)
    torch.set_num_threads(a.threads_n)
    a.peak_measurements = 1
    a.trained_quality = {}
    if not a.scaling_only:
        _log("quality of the reduced precisions on trained weights (demo checkpoint) ...")
        a.trained_quality = trained_quality(a, _precisions(a))
    report = {"machine": machine_info(), "matmul_peak": a.peaks, "matmul_peak_1_thread": a.peaks_1,
              "quality_trained": a.trained_quality,
              "note": "wall-clock timings on the machine as found; see machine.loadavg for contention",
              "configs": []}
    if a.scaling_only:
        report["configs"] = [bench_preset(a.preset, a)]
        print(json.dumps(report))
        return 0
    for name in [s.strip() for s in a.preset.split(",") if s.strip()]:
        _log(f"bench {name} ...")
        r = bench_preset(name, a)
        r["targets"] = targets(r, report["machine"]) if name == "base" else {}
        peak = precision_peak(a.peaks_1 if r["threads"]["chosen"] == 1 else a.peaks, r["default_precision"])
        r["gflops_vs_peak"] = round(r["gflops"] / peak, 3) if peak else None
        report["configs"].append(r)
    report["machine"]["loadavg_end"] = list(os.getloadavg())
    # the peaks as refreshed during the runs (the best of the measurements, per figure)
    report["matmul_peak"], report["matmul_peak_1_thread"] = a.peaks, a.peaks_1
    report["matmul_peak_measurements"] = a.peak_measurements
    text = json.dumps(report, indent=2)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text)
    print(text if a.json else table(report))
    return 0
