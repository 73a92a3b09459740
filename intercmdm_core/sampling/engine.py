"""Cached streaming engine for the DS-Causal-DiT (issue 5; see docs/ENGINE.md).

`StreamEngine(model)` is a `denoiser_factory` for `rollout` (and `InterCMDMPipeline.generate(...,
engine=...)`): for every segment it makes a `CachedDenoiser` with the interface of the uncached
`sampler.Denoiser` -- `denoiser(z, k, mask, positions) -> v` -- and the same result (to float
rounding, ~1e-7 relative in fp32), for every mask, per-segment mask changes and reaction mode.

What it caches, and when a cached state may be reused (SPEC section 1, "When a cached state is final"):

- Per layer, the self-attention keys and values of every person-block (one person's B tokens of one
  block) whose state is *final*, for both CFG branches (which run as one batch of 2). A forward then
  covers only the person-blocks that are not cached (the blocks in flight plus whatever must be
  recomputed), attending to the cache plus themselves under the sampler's mask.
- Finality is derived from the mask, not assumed: a person-block is final once every token it reaches
  through the L-1 layers (the transitive closure of the mask's block graph over the view) is clean
  (k = 0). That gives the SPEC rules -- simultaneous / independent: final when clean; leader-follower:
  the follower's block b only once the leader blocks up to the one holding index b*B + Delta - 1 are
  clean; default reactive: no state of a view with a block in flight is final (the observed person's
  states move with the reactor), so everything is recomputed every iteration; Reactive* (one-way) is
  causal for the reactor: with the observed person given (reaction mode) the clean blocks of both are
  cached; with both people generated the observed stream's full self-attention reaches its own blocks
  in flight, so nothing is final there either.
- A state whose reach touches the block just above the view (the view still grows) is reused only while
  the view's top stays where it was; a move of the view's bottom `lo` (the sliding window: once per
  `window_hop` blocks, `sampler.view_bottom`) or a new segment (new text) drops the cache, because
  every state above layer 0 attends down to `lo` and cross-attends to the text. Inputs are checked: a clean block whose latents changed clears the cache.
- Captions per person (text [1, 2, L, d_text]): each person cross-attends to its own caption's keys,
  values and padding mask. Captions change only at segment boundaries, and each segment gets a fresh
  `CachedDenoiser`, so a change of either person's caption (or both) starts with an empty cache: the
  clean context is recomputed under the new captions, exactly as the uncached sampler sees it. (Keeping
  the unchanged person's states would be exact only where that person cannot reach the other, i.e.
  under the independent mask; it is not done.)
- The text keys/values of every layer are computed once per segment; the AdaLN modulations and the
  time embedding once per distinct noise level (a pyramid run has `steps + 1` of them), then gathered
  per token; the RoPE table once.

The forward re-expresses `DualStreamLayer.qkv` / `finish` with both persons' weights stacked (fused
q|k|v, one batched matmul for the two people when they compute about as many tokens, each person apart
otherwise); the tests hold it equal to the reference model.

Memory: the cache only ever holds person-blocks inside the sampler's view, which the sampler bounds by
`window_blocks` (25 blocks = 300 frames, the trained context) plus the blocks in flight, so it does not
grow with the timeline (`engine.stats["cache_bytes_peak"]`). The stacked weights are a copy of the
per-iteration transformer weights (Base: fp32 160 MiB, bf16 / fp16 80 MiB, int8 40 MiB); an fp32
engine shares them with the model instead (built layer by layer, so the transient is one layer's).

Options: `precision` is the format of the stacked matmul weights (norms, softmax, RoPE, modulations
and the residual stream stay fp32): "fp32" (exact, default), "bf16" (bf16 matmuls with fp32
accumulation, oneDNN-prepacked on the CPU: fast with AMX / AVX-512-BF16), "fp16" (GPUs), "int8"
(CPU: PyTorch's dynamic quantization, `torch.ao.quantization.quantize_dynamic`, int8 weights per
output channel, activations quantized per call); `bf16=True` is the old spelling of "bf16". fp32 on
the CPU runs oneDNN's Linear per person on views of the stacks (`onednn`, on where the op works:
1.6-2.5x the batched matmul's speed on a Zen 5 EPYC, whose MKL runs AVX2 kernels). On a GPU
bf16 / fp16 run one batched matmul for both people (no prepacking); that code is tested on the CPU.
The measured quality cost of each format is in docs/ENGINE.md. (`torch.compile` of the layer pieces
was measured and dropped: no gain over the prepacked bf16 path beyond the noise, and a ~30 s first
call.) `threads` sets torch's intra-op threads (default: the physical cores). `finality="clean"` is a
deliberately WRONG mode, for tests and demonstrations only: it treats every clean block as final
(frozen), which breaks the leader-follower and reactive masks.
"""
from __future__ import annotations

import os

import torch
import torch.nn.functional as F

from ..runtime import return_freed_memory
from ..model.dit import apply_rope, person_text_bias
from ..model.masks import block_graph, block_reach, build_mask

__all__ = ["StreamEngine", "CachedDenoiser", "physical_cores", "model_flops_per_token", "PRECISIONS"]

# the engine's weight formats: fp32 (exact), bf16 (CPU with AVX-512-BF16/AMX, or GPU), fp16 (GPU),
# int8 (CPU: torch's dynamic int8 Linear, weights per output channel, activations per call)
PRECISIONS = ("fp32", "bf16", "fp16", "int8")


def physical_cores() -> int:
    """Physical CPU cores (hyper-threads not counted), from /proc/cpuinfo where it is readable."""
    try:
        cores, cur = set(), {}
        with open("/proc/cpuinfo") as f:
            for line in f:
                if not line.strip():
                    if cur:
                        cores.add((cur.get("physical id"), cur.get("core id", cur.get("processor"))))
                    cur = {}
                    continue
                key, _, val = line.partition(":")
                cur[key.strip()] = val.strip()
        if cur:
            cores.add((cur.get("physical id"), cur.get("core id", cur.get("processor"))))
        n = len(cores)
        if n >= 1:
            try:
                return min(n, len(os.sched_getaffinity(0)))
            except AttributeError:
                return n
    except OSError:
        pass
    return max(1, (os.cpu_count() or 2) // 2)


def model_flops_per_token(cfg, keys: int, text_tokens: int) -> float:
    """Matmul FLOPs of one token of one person of one CFG branch through all layers (modulations
    excluded: the engine computes them once per noise level), attending to `keys` self-attention keys
    and `text_tokens` text keys (null token included)."""
    d = cfg.hidden
    linear = (4 + 2) * d * d + 2 * d * (cfg.ffn_mult * d)       # q k v o, cq co, FFN
    attn = 2 * keys * d + 2 * text_tokens * d                    # QK^T and AV, self and cross
    return 2.0 * cfg.layers * (linear + attn)


class StreamEngine:
    """Cached denoisers for the pyramid sampler. Pass the engine itself as `denoiser_factory`."""

    def __init__(self, model, *, bf16: bool = False, precision: str | None = None, threads: int | None = None,
                 finality: str = "exact", share_weights: bool = True, onednn: bool | None = None,
                 prepack: tuple[str, ...] | str | None = None):
        if finality not in ("exact", "clean"):
            raise ValueError(f"finality: must be 'exact' or 'clean', got {finality!r}")
        precision = precision or ("bf16" if bf16 else "fp32")
        if precision not in PRECISIONS:
            raise ValueError(f"precision: must be one of {', '.join(PRECISIONS)}, got {precision!r}")
        model.eval()
        self.model = model
        self.cfg = model.cfg
        self.device = next(model.parameters()).device
        if precision == "int8" and self.device.type != "cpu":
            raise ValueError("precision 'int8' (torch's dynamic int8 Linear) runs on the CPU only; "
                             "use precision 'bf16' or 'fp16' on a GPU")
        if precision == "int8" and not _can_int8():
            raise ValueError("precision 'int8': this torch build has no working quantized CPU engine "
                             f"(supported: {torch.backends.quantized.supported_engines}); use 'fp32' or 'bf16'")
        self.precision, self.finality = precision, finality
        self.bf16 = precision == "bf16"
        # the matmul input dtype; int8 quantizes fp32 activations inside torch's dynamic Linear
        self.cdt = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16,
                    "int8": torch.float32}[precision]
        self.threads = int(threads) if threads else physical_cores()
        torch.set_num_threads(self.threads)
        eps = {mod.eps for layer in model.layers for p in layer.persons
               for mod in (p.norm1, p.norm_q, p.norm_k, p.norm_cross, p.norm_cq, p.norm2)}
        if len(eps) != 1:
            raise ValueError("the engine assumes one epsilon for every norm of the DiT")
        self.eps = float(eps.pop())
        # bf16: oneDNN-prepacked per-person weights where available (measured ~15-20% faster here than
        # the batched bf16 matmul); fp32 / fp16: the stacked weights and one batched matmul for both
        # people; int8: one dynamic-quantized Linear per person (weights int8 per output channel)
        self.prepacked = bool(self.bf16 and self.device.type == "cpu" and _can_prepack())
        # fp32 on the CPU: oneDNN's Linear on per-person views of the stacks (no copy, the same fp32
        # math, another summation order) instead of the batched matmul, whose BLAS can be far from the
        # CPU's vector width (MKL on AMD runs AVX2 kernels: 1.6-2.5x slower than oneDNN's AVX-512 ones
        # at the engine's shapes on a Zen 5 EPYC; 20-30 % at 6-30 rows on a Zen 3). onednn=False keeps
        # the batched matmul (the GPU's path)
        if onednn and (precision != "fp32" or self.device.type != "cpu"):
            raise ValueError("onednn: the oneDNN fp32 path is for precision 'fp32' on the CPU")
        self.onednn = bool(precision == "fp32" and self.device.type == "cpu"
                           and onednn is not False and _can_onednn_fp32())
        # fp32 on oneDNN: these matmul weights ("wqkv", "wo", "wcq", "wco", "wf1", "wf2") also in oneDNN's
        # prepacked layout, a copy of their own (the model keeps its weights; the same results to the
        # bit). None: every one but q|k|v (PREPACK_DEFAULT), "all": all six, (): none
        can_prepack = self.onednn and _can_prepack(torch.float32)
        if prepack is None:
            prepack = PREPACK_DEFAULT if can_prepack else ()
        elif prepack == "all":
            prepack = _MATMULS
        elif isinstance(prepack, str):
            raise ValueError(f"prepack: a tuple of matmul weight names, 'all' or None, got {prepack!r}")
        prepack = tuple(prepack)
        unknown = sorted(set(prepack) - set(_MATMULS))
        if unknown:
            raise ValueError(f"prepack: unknown matmul weight(s) {', '.join(unknown)}; choose from {', '.join(_MATMULS)}")
        if prepack and not can_prepack:
            raise ValueError("prepack: prepacked fp32 weights need the oneDNN fp32 path (precision 'fp32' on the CPU)")
        self.prepack_fp32 = prepack
        # fp32 over an fp32 model: the model's matmul weights become views of the stacks (one copy)
        self.shares_weights = (precision == "fp32" and share_weights
                               and model.layers[0].persons[0].q.weight.dtype == torch.float32)
        self._graphs: dict = {}
        self.rebuilds = -1                              # builds after the first
        self._build()
        self.reset_stats()

    def _weights_changed(self) -> bool:
        # the parameters the last build read (the model's own, and the views of this engine's stacks
        # it shares), each against its in-place write count then; a later engine that re-points the
        # model's weights to its own stacks leaves these as they were, so two engines do not rebuild
        # each other
        return any(t._version != v for t, v in self._seen)

    def _build(self) -> None:
        """The engine's copy of the model: stacked (and converted) weights, and empty tables of
        modulations per noise level. Run again by a segment that finds the model's weights changed
        (load_state_dict, an optimizer step), so the engine computes with the model's weights; with
        several engines over one model, every engine follows writes into the weights it reads (the
        last-made one's shared stacks, and the model's unshared parameters)."""
        precision, share = self.precision, self.shares_weights
        self.rebuilds += 1
        self.stack = []
        with torch.no_grad():
            for layer in self.model.layers:
                # layer by layer, so that the model's old weights of a layer are freed before the next
                # layer is stacked: the transient is one layer's weights (Base: 20 MiB), not all of
                # them (160 MiB, which set the peak RSS of a generating process)
                W = _stack_layer(layer, self.cdt)
                if self.prepacked:
                    W = _prepack(W)
                elif precision == "int8":
                    W = _quantize(W)
                if share:
                    _share(layer, W)
                    return_freed_memory()
                if self.onednn:
                    W = _onednn_views(W)
                    for name in self.prepack_fp32:
                        W[name] = _prepacked(W[name])
                self.stack.append(_views(W))
        self._levels: dict[float, int] = {}
        self._mods: torch.Tensor | None = None          # [L, 6, 2, n_levels, d]
        self._temb: torch.Tensor | None = None          # [n_levels, d]
        self._rope = (None, None)
        self._seen = [(t, t._version) for t in self.model.parameters()]

    def weight_bytes(self) -> int:
        """Bytes of the engine's own (stacked) copy of the transformer weights."""
        def size(t):
            if isinstance(t, tuple):
                return sum(size(u) for u in t)
            if t is None:
                return 0
            if isinstance(t, torch.nn.Module):     # int8 Linear: int8 weight, fp32 scale and bias per row
                return t.in_features * t.out_features + 8 * t.out_features
            try:
                return t.numel() * t.element_size()
            except RuntimeError:    # an opaque oneDNN tensor: count its logical size
                return t.numel() * (torch.finfo(t.dtype).bits // 8)
        return sum(size(t) for W in self.stack for t in W[(0, 1)].values())

    def __call__(self, cond, uncond, cfg_scale) -> "CachedDenoiser":
        self.stats["segments"] += 1
        if self._weights_changed():
            self._build()
        return CachedDenoiser(self, cond, uncond, cfg_scale)

    def reset_stats(self) -> None:
        self.stats = {"calls": 0, "computed_tokens": 0, "cached_tokens": 0, "cache_bytes": 0,
                      "cache_bytes_peak": 0, "cache_tokens_peak": 0, "flops": 0.0, "clears": 0,
                      "slides": 0, "segments": 0, "context_tokens": 0}
        # calls: forwards; computed/cached_tokens: query tokens computed / keys read from the cache;
        # clears: cache drops within a segment (slides: the view's bottom moved); segments: denoisers
        # made (one per segment: a fresh cache under the segment's text); context_tokens: clean tokens
        # recomputed (the context after a slide or a segment start, or not yet final)

    # -- per-level and per-position tables ----------------------------------------------------------
    def level_index(self, values: list[float]) -> list[int]:
        """Indices into the modulation tables for noise levels `values`, computing new levels once."""
        new = [v for v in dict.fromkeys(values) if v not in self._levels]
        if new:
            m = self.model
            with torch.no_grad():
                lv = torch.tensor(new, dtype=torch.float32, device=self.device)
                temb = m.time_embedding(lv)                                    # [n, d]
                d = self.cfg.hidden
                mods = [torch.stack([layer.persons[p].modulation(temb).view(-1, 6, d).transpose(0, 1)
                                     for p in range(2)], dim=1) for layer in m.layers]   # [6, 2, n, d]
            mods = torch.stack(mods)                                                # [L, 6, 2, n, d]
            if self._mods is None:
                self._mods, self._temb = mods.contiguous(), temb
            else:
                self._mods = torch.cat([self._mods, mods], dim=3)
                self._temb = torch.cat([self._temb, temb], dim=0)
            for v in new:
                self._levels[v] = len(self._levels)
        return [self._levels[v] for v in values]

    def rope(self, positions: torch.Tensor):
        need = int(positions.max()) + 1 if positions.numel() else 0
        cos, sin = self._rope
        if cos is None or cos.shape[0] < need:
            n = max(need, 2 * (cos.shape[0] if cos is not None else 256))
            cos, sin = self.model.rope(torch.arange(n, device=self.device))
            self._rope = (cos, sin)
        flat = positions.reshape(-1)
        shape = tuple(positions.shape) + (cos.shape[-1],)
        return cos.index_select(0, flat).view(shape), sin.index_select(0, flat).view(shape)

    def graphs(self, spec, nv: int):
        """Block-level reach of the mask over a view of nv blocks plus one block above it: (reach in
        L-1 hops [2(nv+1), 2(nv+1)] -- what a state at any layer depends on -- and reach in L hops
        restricted to the view -- what an output needs). Nodes are person-major: p * (nv + 1) + i."""
        key = (spec.kind, spec.delta, spec.reactor, spec.one_way, nv)
        hit = self._graphs.get(key)
        if hit is not None:
            return hit
        bs, L = self.cfg.block_size, self.cfg.layers
        ext = build_mask(spec.kind, nv + 1, bs, delta=spec.delta, reactor=spec.reactor, one_way=spec.one_way)
        adj = block_graph(ext, nv + 1, bs)
        r_fin, r_need = block_reach(adj, L - 1), None
        view_nodes = torch.tensor([p * (nv + 1) + i for p in range(2) for i in range(nv)])
        a_view = adj[view_nodes][:, view_nodes]
        r_need = block_reach(a_view, L)
        view_mask = build_mask(spec.kind, nv, bs, delta=spec.delta, reactor=spec.reactor, one_way=spec.one_way)
        out = (r_fin, r_need, view_mask)
        if len(self._graphs) > 256:
            self._graphs.clear()
        self._graphs[key] = out
        return out

    def _account_cache(self, nbytes: int, tokens: int) -> None:
        self.stats["cache_bytes"] = nbytes
        self.stats["cache_bytes_peak"] = max(self.stats["cache_bytes_peak"], nbytes)
        self.stats["cache_tokens_peak"] = max(self.stats["cache_tokens_peak"], tokens)


def _groups(n: list[int]) -> list[tuple[int, ...]]:
    """Persons computed together (one batched matmul over both persons' weights) or apart."""
    live = [p for p in range(2) if n[p] > 0]
    if len(live) == 2 and abs(n[0] - n[1]) <= max(n) // 4:
        return [(0, 1)]
    return [(p,) for p in live]


def _gather_mods(table: torch.Tensor, persons: torch.Tensor, levels: torch.Tensor) -> torch.Tensor:
    """table [L, 6, 2, n, d], persons [P], levels [P, T] -> modulations [L, 6, P, 1, T, d]."""
    L, six, _, n, d = table.shape
    flat = (persons[:, None] * n + levels).reshape(-1)
    out = table.view(L, six, 2 * n, d).index_select(2, flat)
    return out.view(L, six, levels.shape[0], 1, levels.shape[1], d)


def _additive(mask: torch.Tensor) -> torch.Tensor:
    """Boolean mask (True = may attend) -> additive float mask, built once and used by every layer."""
    return torch.zeros(mask.shape, dtype=torch.float32, device=mask.device).masked_fill_(~mask, float("-inf"))


def _gelu_tanh(x: torch.Tensor) -> torch.Tensor:
    """GELU, tanh approximation (nn.GELU(approximate="tanh")), written as x * sigmoid(2 z): the same
    function, about twice as fast on this CPU as the fused kernel."""
    z = torch.addcmul(x, x * x, x, value=0.044715)
    return x * torch.sigmoid(z * (2.0 * 0.7978845608028654))


def _pad(rows: list[int], n: int) -> list[int]:
    """Pad a row list to n by repeating its last row (padded rows are computed, never used as keys)."""
    return rows + [rows[-1]] * (n - len(rows))


def _mm(x, w, b, cdt):
    """x [P, nb, T, din] @ w + b, the matmul in dtype cdt, result fp32. w is either stacked
    [P, din, dout] (one batched matmul, bias [P, 1, dout]), a tuple of P oneDNN weights (prepacked
    bf16 or fp32 [dout, din] views; one oneDNN Linear per person, bias a tuple of [dout]) or a tuple
    of P dynamic int8 Linears
    (torch.ao; the bias lives inside, b is a tuple of None)."""
    P, nb, t, din = x.shape
    x2 = x.reshape(P, nb * t, din)
    if cdt != torch.float32:
        x2 = x2.to(cdt)
    if isinstance(w, tuple):
        if isinstance(w[0], torch.nn.Module):
            outs = [w[p](x2[p]) for p in range(P)]
        else:
            outs = [torch.ops.mkldnn._linear_pointwise(x2[p], w[p], b[p], "none", [], "") for p in range(P)]
        out = outs[0][None] if P == 1 else torch.stack(outs)
    else:
        out = torch.baddbmm(b, x2, w)
    return out.float().view(P, nb, t, -1)


def _int8_linear(w: torch.Tensor, b: torch.Tensor) -> torch.nn.Module:
    """A Linear with weight w [din, dout] and bias b [dout], through torch's own dynamic quantization
    (`torch.ao.quantization.quantize_dynamic`, int8 weights per output channel; activations are
    quantized per call and the result is fp32)."""
    import warnings
    lin = torch.nn.Linear(w.shape[0], w.shape[1])
    with torch.no_grad():
        lin.weight.copy_(w.t().float())
        lin.bias.copy_(b.reshape(-1).float())
    with warnings.catch_warnings():
        # torch 2.13 warns that quantized tensors are deprecated (in favour of torchao); they work
        warnings.filterwarnings("ignore", message=".*quantiz.*deprecated.*")
        q = torch.ao.quantization.quantize_dynamic(
            torch.nn.Sequential(lin), {torch.nn.Linear: torch.ao.quantization.per_channel_dynamic_qconfig},
            dtype=torch.qint8)
    return q[0].eval()


def _can_int8() -> bool:
    """Whether torch's dynamic int8 Linear runs here (a quantized CPU engine is present)."""
    try:
        g = torch.Generator().manual_seed(0)
        w, b, x = torch.randn(16, 24, generator=g), torch.randn(24, generator=g), torch.randn(5, 16, generator=g)
        y = _int8_linear(w, b)(x)
        return bool(torch.allclose(y, x @ w + b, atol=0.1, rtol=0.05))
    except Exception:  # no quantized engine in this build
        return False


def _per_person(W: dict, convert) -> dict:
    """Each stacked matmul weight w [P, din, dout] and its bias b [P, 1, dout] -> tuples of P
    per-person (weight, bias) = convert(w[p], b[p]), in place (the tuple form `_mm` runs per person)."""
    for name in list(W):
        if name.startswith("w"):
            w, b = W[name], W["b" + name[1:]]
            pairs = [convert(w[p], b[p]) for p in range(w.shape[0])]
            W[name], W["b" + name[1:]] = tuple(q for q, _ in pairs), tuple(c for _, c in pairs)
    return W


def _quantize(W: dict) -> dict:
    """Stacked fp32 matmul weights -> per-person dynamic int8 Linears (tuples; the bias lives inside)."""
    return _per_person(W, lambda w, b: (_int8_linear(w, b), None))


def _can_prepack(dtype=torch.bfloat16) -> bool:
    """Whether oneDNN's prepacked Linear (the one torch.compile's CPU backend uses) works here in dtype."""
    try:
        mk = torch.ops.mkldnn
        g = torch.Generator().manual_seed(0)
        w = torch.randn(24, 16, generator=g).to(dtype)
        b = torch.randn(24, generator=g).to(dtype)
        x = torch.randn(5, 16, generator=g).to(dtype)
        y = mk._linear_pointwise(x, mk._reorder_linear_weight(w, 5), b, "none", [], "")
        tol = (1e-5, 1e-5) if dtype == torch.float32 else (0.05, 0.02)
        return bool(y.dtype == dtype and torch.allclose(y.float(), F.linear(x, w, b).float(), atol=tol[0], rtol=tol[1]))
    except Exception:  # op missing in this build, or oneDNN refuses the CPU
        return False


def _can_onednn_fp32() -> bool:
    """Whether oneDNN's Linear runs fp32 on strided weight views here, to fp32 accuracy."""
    try:
        g = torch.Generator().manual_seed(0)
        w, b, x = torch.randn(16, 24, generator=g), torch.randn(24, generator=g), torch.randn(5, 16, generator=g)
        y = torch.ops.mkldnn._linear_pointwise(x, w.t(), b, "none", [], "")
        return bool(y.dtype == torch.float32 and torch.allclose(y, torch.addmm(b, x, w), atol=1e-5, rtol=1e-5))
    except Exception:  # op missing in this build, or oneDNN refuses the CPU
        return False


def _onednn_views(W: dict) -> dict:
    """Stacked fp32 matmul weights [P, din, dout] -> per-person [dout, din] views (tuples) for oneDNN's
    Linear, biases -> per-person [dout] views; the same storage (the model's too where it shares)."""
    return _per_person(W, lambda w, b: (w.t(), b[0]))


_MATMULS = ("wqkv", "wo", "wcq", "wco", "wf1", "wf2")
# the fp32 weights prepacked by default: all but q|k|v, 70 % of the matmul bytes (Base: +112 MiB, which
# keeps a generating process under 1.2 GB; all six: +160 MiB, at the line). Zen 5 EPYC, Base, joints
# equal to the bit: first block -25 %, 300 frames -8 % (all six: -28 %, -10 %); docs/ENGINE.md
PREPACK_DEFAULT = ("wo", "wcq", "wco", "wf1", "wf2")


def _prepack(W: dict, rows_hint: int = 64) -> dict:
    """Stacked bf16 matmul weights -> per-person prepacked oneDNN weights (tuples), in place."""
    reorder = torch.ops.mkldnn._reorder_linear_weight
    return _per_person(W, lambda w, b: (reorder(w.t().contiguous(), rows_hint), b[0].contiguous()))


def _prepacked(ws: tuple, rows_hint: int = 64) -> tuple:
    """Per-person [dout, din] weights (views) -> oneDNN's prepacked layout, each a copy of its own."""
    reorder = torch.ops.mkldnn._reorder_linear_weight
    return tuple(reorder(w.contiguous(), rows_hint) for w in ws)


def _rms(x, w, eps: float):
    """dit.RMSNorm, same arithmetic (w broadcast per person)."""
    return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + eps) * w


def _pre(x, shift, scale, wqkv, bqkv, nq, nk, cos, sin, heads: int, eps: float, cdt):
    """DualStreamLayer.qkv for P persons at once: x [P, nb, T, d] -> q, k, v [P, nb, h, T, hd]."""
    P, nb, t, d = x.shape
    y = F.layer_norm(x, (d,), eps=eps) * (1 + scale) + shift
    q, k, v = _mm(y, wqkv, bqkv, cdt).split(d, dim=-1)
    hd = d // heads
    q = _rms(q, nq, eps).reshape(P, nb, t, heads, hd).transpose(2, 3)
    k = _rms(k, nk, eps).reshape(P, nb, t, heads, hd).transpose(2, 3)
    v = v.reshape(P, nb, t, heads, hd).transpose(2, 3)
    return apply_rope(q, cos, sin), apply_rope(k, cos, sin), v


def _post(x, att, gate1, shift2, scale2, gate2, wo, bo, ncw, ncb, wcq, bcq, ncq, wco, bco, wf1, bf1, wf2, bf2,
          tk, tv, tbias, heads: int, eps: float, cdt):
    """DualStreamLayer.finish for P persons at once: x, att [P, nb, T, d] -> x [P, nb, T, d]."""
    P, nb, t, d = x.shape
    hd = d // heads
    x = x + gate1 * _mm(att, wo, bo, cdt)
    c = F.layer_norm(x, (d,), eps=eps) * ncw + ncb
    cq = _rms(_mm(c, wcq, bcq, cdt), ncq, eps).reshape(P * nb, t, heads, hd).transpose(1, 2)
    cross = F.scaled_dot_product_attention(cq, tk, tv, attn_mask=tbias)
    cross = cross.transpose(1, 2).reshape(P, nb, t, d)
    x = x + _mm(cross, wco, bco, cdt)
    y = F.layer_norm(x, (d,), eps=eps) * (1 + scale2) + shift2
    f = _gelu_tanh(_mm(y, wf1, bf1, cdt))
    return x + gate2 * _mm(f, wf2, bf2, cdt)


_POST_KEYS = ("wo", "bo", "ncw", "ncb", "wcq", "bcq", "ncq", "wco", "bco", "wf1", "bf1", "wf2", "bf2")


def _post_w(w: dict):
    return [w[k] for k in _POST_KEYS]


def _stack_layer(layer, cdt) -> dict:
    """Both persons' weights of one layer, stacked [2, ...] (matmul weights transposed, in cdt)."""
    ps = layer.persons

    def mat(*names):      # Linear(s) -> [2, din, sum(dout)] in cdt, bias [2, 1, sum(dout)] in cdt
        w = torch.stack([torch.cat([_get(p, n).weight for n in names], dim=0).t() for p in ps])
        b = torch.stack([torch.cat([_get(p, n).bias for n in names], dim=0)[None] for p in ps])
        return w.to(cdt).contiguous(), b.to(cdt).contiguous()

    def vec(fn):          # per-person vector [2, 1, 1, d] fp32 (broadcast over [P, nb, T, d])
        return torch.stack([fn(p).detach().float() for p in ps])[:, None, None, :].contiguous()

    out = {}
    out["wqkv"], out["bqkv"] = mat("q", "k", "v")
    out["wo"], out["bo"] = mat("o")
    out["wcq"], out["bcq"] = mat("cq")
    out["wco"], out["bco"] = mat("co")
    out["wf1"], out["bf1"] = mat("ffn.0")
    out["wf2"], out["bf2"] = mat("ffn.2")
    out["nq"] = vec(lambda p: p.norm_q.weight)
    out["nk"] = vec(lambda p: p.norm_k.weight)
    out["ncq"] = vec(lambda p: p.norm_cq.weight)
    out["ncw"] = vec(lambda p: p.norm_cross.weight)
    out["ncb"] = vec(lambda p: p.norm_cross.bias)
    # the qkv weights are read as [P, d, 3d]; the norms of q and k are applied per part
    return out


_MATS = {"wqkv": ("q", "k", "v"), "wo": ("o",), "wcq": ("cq",), "wco": ("co",), "wf1": ("ffn.0",),
         "wf2": ("ffn.2",)}


def _share(layer, W: dict) -> None:
    """Make the layer's matmul Linears views into the engine's fp32 stacks (same values), so that the
    model and the engine hold one copy of those weights instead of two. The model keeps working as
    before (its weights are transposed, strided views; saving copies them out), and weights loaded into
    the model later land in the engine's stacks too."""
    for key, names in _MATS.items():
        w, b = W[key], W["b" + key[1:]]
        done = set()
        for p, person in enumerate(layer.persons):
            if id(person) in done:            # shared person weights: one module, already pointed
                continue
            done.add(id(person))
            o = 0
            for n in names:
                lin = _get(person, n)
                dout = lin.weight.shape[0]
                lin.weight = torch.nn.Parameter(w[p, :, o:o + dout].t(), requires_grad=lin.weight.requires_grad)
                lin.bias = torch.nn.Parameter(b[p, 0, o:o + dout], requires_grad=lin.bias.requires_grad)
                o += dout


def _get(module, dotted: str):
    for part in dotted.split("."):
        module = module[int(part)] if part.isdigit() else getattr(module, part)
    return module


def _views(W: dict) -> dict:
    """{(0, 1): W, (0,): person 0's slices, (1,): person 1's slices} (views, no copies)."""
    return {(0, 1): W, (0,): {k: v[0:1] for k, v in W.items()}, (1,): {k: v[1:2] for k, v in W.items()}}


class CachedDenoiser:
    """One segment's cached denoiser: same call and result as `sampler.Denoiser`.

    The sampler calls `begin_segment(spec)` once and then passes `in_flight` (absolute indices of the
    blocks it will update) with every call; without them the denoiser is still exact, only more
    conservative (entries are then reused only while the whole view stays the same, and every block
    not at k = 0 is treated as an output). The returned velocity is exact for the in-flight blocks
    (for the generated person) and zero elsewhere; the sampler reads nothing else.
    """

    def __init__(self, engine: StreamEngine, cond: tuple, uncond: tuple | None, cfg_scale: float):
        self.e = engine
        m = engine.model
        self.cfg_scale = float(cfg_scale)
        self.guided = uncond is not None and self.cfg_scale != 1.0
        text, tmask = cond
        if self.guided:
            text = torch.cat([cond[0], uncond[0]], dim=0)
            tmask = torch.cat([cond[1], uncond[1]], dim=0)
        with torch.no_grad():
            tokens, self.text_bias = m.prepare_text(text.to(engine.device), tmask.to(engine.device))
            self.text_kv = m.text_kv(tokens)          # cached for the whole segment
        self.nb = text.shape[0]
        self.text_len = tokens.shape[-2]          # text [nb, L, d] or, a caption per person, [nb, 2, L, d]
        self._tkv = None
        self.spec = None
        self._clear()
        self._prev = None          # (lo, nv, z [2, T, dz], fixed [2, nv]) of the last call
        self._last_mask = None

    # -- sampler hook ---------------------------------------------------------------------------
    def begin_segment(self, spec) -> None:
        self.spec = spec
        self._clear()
        return_freed_memory()           # the last segment's cache and temporaries

    def prepare_levels(self, levels: torch.Tensor) -> None:
        """The sampler's noise levels of this segment (float32, as its k): their modulation and time
        tables are computed in one batch now rather than one level per forward as they first appear."""
        self.e.level_index([float(v) for v in levels.float().tolist()])

    # -- cache ----------------------------------------------------------------------------------
    def _clear(self):
        L = self.e.cfg.layers
        self.order: list[tuple[int, int]] = []          # (person, absolute block) per cached block
        self.meta: list[tuple[int, bool]] = []          # (view top when computed, depends on the top)
        self.K: list[torch.Tensor | None] = [None] * L
        self.V: list[torch.Tensor | None] = [None] * L
        self.lo = None

    def _keep(self, keep: list[bool]):
        if all(keep):
            return
        idx = torch.tensor([j for j, ok in enumerate(keep) if ok], dtype=torch.long)
        bs = self.e.cfg.block_size
        tok = (idx[:, None] * bs + torch.arange(bs)[None]).reshape(-1).to(self.e.device)
        self.order = [o for o, ok in zip(self.order, keep) if ok]
        self.meta = [o for o, ok in zip(self.meta, keep) if ok]
        if not self.order:
            self._clear_kv()
            return
        self.K = [k.index_select(2, tok) for k in self.K]
        self.V = [v.index_select(2, tok) for v in self.V]

    def _clear_kv(self):
        L = self.e.cfg.layers
        self.K, self.V = [None] * L, [None] * L

    def _append(self, items, ks, vs):
        """items: [(person, abs block, view top, depends on top)], ks/vs per layer [nb, h, n*B, hd]."""
        self.order += [(p, b) for p, b, _, _ in items]
        self.meta += [(hi, dep) for _, _, hi, dep in items]
        for l in range(len(self.K)):
            self.K[l] = ks[l] if self.K[l] is None else torch.cat([self.K[l], ks[l]], dim=2)
            self.V[l] = vs[l] if self.V[l] is None else torch.cat([self.V[l], vs[l]], dim=2)

    def _stacked_text_kv(self):
        """Per layer: {persons: (text keys, values [P*nb, h, L+1, hd], bias [P*nb, 1, 1, L+1])}. With a
        caption per person each person has its own keys, values and padding mask."""
        if self._tkv is None:
            out = []
            bias = [person_text_bias(self.text_bias, p) for p in range(2)]
            for per in self.text_kv:
                both = (torch.cat([per[0][0], per[1][0]]), torch.cat([per[0][1], per[1][1]]),
                        torch.cat([bias[0], bias[1]]))
                out.append({(0, 1): both, (0,): (per[0][0], per[0][1], bias[0]),
                            (1,): (per[1][0], per[1][1], bias[1])})
            self._tkv = out
        return self._tkv

    def _finish(self, att, groups, W, tkv):
        """Split the joint attention output [nb, h, sum P*Tg, hd] back into the groups and run the rest
        of the layer (out-projection, text cross-attention, FFN) for each."""
        e = self.e
        nb, heads, d = self.nb, e.cfg.heads, e.cfg.hidden
        o = 0
        for g in groups:
            P, tg = len(g["ps"]), g["tg"]
            a = att[:, :, o:o + P * tg].reshape(nb, heads, P, tg, d // heads).permute(2, 0, 3, 1, 4)
            o += P * tg
            mods = g["mods"]
            g["x"] = _post(g["x"], a.reshape(P, nb, tg, d), mods[2], mods[3], mods[4], mods[5],
                          *_post_w(W[g["ps"]]), *tkv[g["ps"]], heads, e.eps, e.cdt)

    def cache_bytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in self.K + self.V if t is not None)

    # -- the call -------------------------------------------------------------------------------
    @torch.no_grad()
    def __call__(self, z, k, mask, positions, in_flight=None):
        e, m = self.e, self.e.model
        bs, L = e.cfg.block_size, e.cfg.layers
        dev = e.device
        if z.dim() != 4 or z.shape[0] != 1 or z.shape[1] != 2:
            raise ValueError(f"z: the cached engine takes one view [1, 2, T', d_z], got {tuple(z.shape)}")
        T = z.shape[2]
        nv = T // bs
        if nv * bs != T:
            raise ValueError(f"z: {T} latent steps are not whole blocks of {bs}")
        lo = int(positions[0]) // bs
        hi = lo + nv - 1
        if int(positions[0]) != lo * bs or not torch.equal(
                positions.cpu(), torch.arange(lo * bs, (hi + 1) * bs)):
            raise ValueError("positions: the cached engine needs a contiguous view of whole blocks")
        kb = k[0] if k.dim() == 3 else k[0][None].expand(2, -1)
        kb = kb.float()
        fixed = (kb == 0).cpu()                                  # [2, nv]
        zc = z[0]

        # ---- invalidation: window moved, inputs changed, mask changed ----
        if self.lo is not None and lo != self.lo:
            self._clear()
            e.stats["clears"] += 1
            e.stats["slides"] += 1
        self.lo = lo
        prev = self._prev
        if prev is not None and self.order:
            plo, pnv, pz, pfix = prev
            a, b = max(lo, plo), min(hi, plo + pnv - 1)
            if a <= b:
                was = pfix[:, a - plo:b - plo + 1]
                now = fixed[:, a - lo:b - lo + 1]
                zp = pz[:, (a - plo) * bs:(b - plo + 1) * bs].reshape(2, b - a + 1, bs, -1)
                zn = zc[:, (a - lo) * bs:(b - lo + 1) * bs].reshape(2, b - a + 1, bs, -1)
                same = (zp == zn).flatten(2).all(-1).cpu()
                if bool((was & ~(now & same)).any()):
                    self._clear()
                    self.lo = lo
                    e.stats["clears"] += 1
        self._prev = (lo, nv, zc, fixed)

        spec = self.spec
        if spec is not None:
            r_fin, r_need, view_mask = e.graphs(spec, nv)
            if mask is not None and not torch.equal(mask.cpu(), view_mask):
                spec = None                                        # not the mask we were told: be safe
        if spec is None:
            if self._last_mask is not None and (self._last_mask.shape != mask.shape
                                                or not torch.equal(self._last_mask, mask.cpu())):
                self._clear()
                self.lo = lo
            self._last_mask = mask.cpu().clone()
            adj = block_graph(mask.cpu(), nv, bs)
            r_need = block_reach(adj, L)
            r_v = block_reach(adj, L - 1)
            # no knowledge beyond the view: every entry depends on the view's top
            r_fin = torch.zeros(2 * (nv + 1), 2 * (nv + 1), dtype=torch.bool)
            vn = torch.tensor([p * (nv + 1) + i for p in range(2) for i in range(nv)])
            r_fin[vn[:, None], vn[None, :]] = r_v
            r_fin[vn, nv] = True

        # ---- which person-blocks are cached, needed, computed, stored ----
        keep = []
        for (p, b), (thi, dep) in zip(self.order, self.meta):
            ok = lo <= b <= hi and bool(fixed[p, b - lo]) and ((hi == thi) if dep else (hi >= thi))
            keep.append(ok)
        self._keep(keep)
        cached = torch.zeros(2, nv, dtype=torch.bool)
        for p, b in self.order:
            cached[p, b - lo] = True

        if in_flight is not None:
            act = torch.zeros(2, nv, dtype=torch.bool)
            rel = [b - lo for b in in_flight if lo <= b <= hi]
            act[:, rel] = True
            out_blocks = act & ~fixed
        else:
            out_blocks = ~fixed
        ob = out_blocks.reshape(-1)
        need = r_need[ob].any(0).view(2, nv) if bool(ob.any()) else torch.zeros(2, nv, dtype=torch.bool)
        compute = need & ~cached

        vnodes = torch.tensor([p * (nv + 1) + i for p in range(2) for i in range(nv)])
        rf = r_fin[vnodes]                                        # [2nv, 2(nv+1)]
        rf_view = rf[:, vnodes]                                   # [2nv, 2nv]
        top = torch.tensor([nv, 2 * nv + 1])
        dep_top = rf[:, top].any(1).view(2, nv)
        fixed_f = fixed.reshape(-1)
        present = (compute | cached).reshape(-1)
        if e.finality == "exact":
            all_fixed = ~(rf_view & ~fixed_f[None, :]).any(1)
            all_present = ~(rf_view & ~present[None, :]).any(1)
            final = (fixed_f & all_fixed & all_present).view(2, nv) & compute
        else:                                                      # "clean": WRONG on purpose
            final = fixed & compute
            dep_top = torch.zeros_like(dep_top)

        # ---- the forward over the computed person-blocks ----
        v_full = torch.zeros_like(z)
        sel = [compute[p].nonzero().flatten().tolist() for p in range(2)]
        if not sel[0] and not sel[1]:
            return v_full
        nb, heads = self.nb, e.cfg.heads
        tok = [[i * bs + t for i in sel[p] for t in range(bs)] for p in range(2)]
        levels = kb.cpu().tolist()
        lidx = [e.level_index([levels[p][i] for i in sel[p] for _ in range(bs)]) for p in range(2)]
        outsel = [[j * bs + t for j, i in enumerate(sel[p]) if bool(out_blocks[p, i]) for t in range(bs)]
                  for p in range(2)]
        store = [[j * bs + t for j, i in enumerate(sel[p]) if bool(final[p, i]) for t in range(bs)]
                 for p in range(2)]
        groups = _groups([len(tok[0]), len(tok[1])])
        G = []          # per group: persons, padded rows per person (indices into tok[p]), tensors
        for ps in groups:
            tg = max(len(tok[p]) for p in ps)
            rows = [_pad(list(range(len(tok[p]))), tg) for p in ps]
            pos = torch.tensor([[tok[p][r] for r in rr] for p, rr in zip(ps, rows)], dtype=torch.long, device=dev)
            li = torch.tensor([[lidx[p][r] for r in rr] for p, rr in zip(ps, rows)], dtype=torch.long, device=dev)
            pt = torch.tensor(ps, dtype=torch.long, device=dev)
            cos, sin = e.rope(pos + lo * bs)
            x = torch.stack([m._person(m.embed, p)(zc[p].index_select(0, pos[j])) for j, p in enumerate(ps)])
            G.append({"ps": ps, "pt": pt, "rows": rows, "pos": pos, "li": li, "tg": tg,
                      "mods_all": _gather_mods(e._mods, pt, li),
                      "cos": cos[:, None, None], "sin": sin[:, None, None],
                      "x": x[:, None].expand(-1, nb, -1, -1).contiguous()})
        # mask rows (queries, padded) and columns (cache, then the real computed tokens, person-major)
        qrow = torch.cat([g["pos"][j] + p * T for g in G for j, p in enumerate(g["ps"])])
        crow = [p * T + (b - lo) * bs + t for p, b in self.order for t in range(bs)]
        key_p = [p for g in G for p in g["ps"]]
        kcol = torch.cat([torch.tensor(crow, dtype=torch.long, device=dev)]
                         + [torch.tensor(tok[p], dtype=torch.long, device=dev) + p * T for p in key_p])
        msub = _additive(mask.index_select(0, qrow).index_select(1, kcol))
        # last layer: only the output rows are queried
        LG = []
        for ps in _groups([len(outsel[0]), len(outsel[1])]):
            tg = max(len(outsel[p]) for p in ps)
            LG.append({"ps": ps, "pt": torch.tensor(ps, dtype=torch.long, device=dev),
                       "rows": [_pad(outsel[p], tg) for p in ps], "tg": tg})
        qrow_last = torch.cat([torch.tensor([tok[p][r] for r in rr], dtype=torch.long, device=dev) + p * T
                               for g in LG for p, rr in zip(g["ps"], g["rows"])]) if LG else None
        msub_last = _additive(mask.index_select(0, qrow_last).index_select(1, kcol)) if LG else None
        tkv = self._stacked_text_kv()
        new_k, new_v = [], []
        for l in range(L):
            W = e.stack[l]
            last = l == L - 1
            qs, ks, vs, real = [], [], [], {}
            for g in G:
                mods = g["mods_all"][l]                                  # [6, P, 1, Tg, d]
                g["mods"] = mods
                w = W[g["ps"]]
                q, kk, vv = _pre(g["x"], mods[0], mods[1], w["wqkv"], w["bqkv"], w["nq"], w["nk"],
                                g["cos"], g["sin"], heads, e.eps, e.cdt)
                for j, p in enumerate(g["ps"]):
                    n = len(tok[p])
                    qs.append(q[j])
                    ks.append(kk[j, :, :, :n])
                    vs.append(vv[j, :, :, :n])
                    real[p] = (kk[j, :, :, :n], vv[j, :, :, :n])
            if any(store):
                si = [torch.tensor(store[p], dtype=torch.long, device=dev) for p in range(2)]
                new_k.append(torch.cat([real[p][0].index_select(2, si[p]) for p in range(2) if store[p]], dim=2))
                new_v.append(torch.cat([real[p][1].index_select(2, si[p]) for p in range(2) if store[p]], dim=2))
            kk = torch.cat(([self.K[l]] if self.K[l] is not None else []) + ks, dim=2)
            vv = torch.cat(([self.V[l]] if self.V[l] is not None else []) + vs, dim=2)
            if not last:
                att = F.scaled_dot_product_attention(torch.cat(qs, dim=2), kk, vv, attn_mask=msub)
                self._finish(att, G, W, tkv[l])
            elif LG:
                # gather the output rows of every person (from the group layout) into the last groups
                where = {p: (g, j) for g in G for j, p in enumerate(g["ps"])}
                order = [p for g in G for p in g["ps"]]
                qsel = []
                for lg in LG:
                    xs, ms = [], []
                    for p, rr in zip(lg["ps"], lg["rows"]):
                        g, j = where[p]
                        ri = torch.tensor(rr, dtype=torch.long, device=dev)
                        xs.append(g["x"][j].index_select(1, ri))
                        ms.append(g["mods"][:, j].index_select(2, ri))
                        qsel.append(qs[order.index(p)].index_select(2, ri))
                    lg["x"] = torch.stack(xs)
                    lg["mods"] = torch.stack(ms, dim=1)
                att = F.scaled_dot_product_attention(torch.cat(qsel, dim=2), kk, vv, attn_mask=msub_last)
                self._finish(att, LG, W, tkv[l])

        # ---- output head (the arithmetic of DSCausalDiT.output) and CFG ----
        for lg in LG:
            for j, p in enumerate(lg["ps"]):
                n = len(outsel[p])
                h = lg["x"][j][:, :n]                                   # [nb, n, d]
                mod = m.head_modulation[p if m.head_modulation.shape[0] > 1 else 0]
                temb = e._temb.index_select(0, torch.tensor([lidx[p][r] for r in outsel[p]], device=dev))
                y = m.head_norm(h) * (1 + (mod[1] + temb)) + (mod[0] + temb)
                out = m._person(m.head, p)(y)
                if self.guided:
                    out = out[1] + self.cfg_scale * (out[0] - out[1])
                else:
                    out = out[0]
                dst = torch.tensor([tok[p][r] for r in outsel[p]], dtype=torch.long, device=dev)
                v_full[0, p].index_copy_(0, dst, out.to(v_full.dtype))

        # ---- store the newly final person-blocks ----
        if any(store):
            items = [(p, lo + sel[p][j], hi, bool(dep_top[p, sel[p][j]]))
                     for p in range(2) for j in range(len(sel[p])) if bool(final[p, sel[p][j]])]
            self._append(items, new_k, new_v)

        # ---- bookkeeping ----
        st = e.stats
        nq = len(tok[0]) + len(tok[1])
        st["calls"] += 1
        st["computed_tokens"] += nq
        st["context_tokens"] += bs * int((compute & fixed).sum())
        st["cached_tokens"] += len(crow)
        e._account_cache(self.cache_bytes(), len(self.order) * bs)
        keys = len(crow) + nq
        st["flops"] += self.nb * nq * model_flops_per_token(e.cfg, keys, self.text_len)
        return v_full
