"""DS-Causal-DiT: the dual-stream causal diffusion transformer (section 3.3, supplement A.2-A.3).

Per layer and per person i (separate weights unless `separate_weights=False`):
  1. self-attention: Q_i, K_i, V_i from person i's own projections (RMSNorm on q and k, RoPE with
     per-stream positions), both people concatenated along the sequence (length 2T'), ONE masked
     scaled-dot-product attention under the mask M, split back, person i's own output projection,
     gated residual (eq. 2);
  2. text cross-attention over word-level tokens with a padding mask, residual (eq. 3);
  3. FFN d -> 2d -> d, gated residual (eq. 4).
AdaLN: every token is modulated (shift/scale/gate for the attention and FFN sub-layers, a
Linear(d -> 6d) per person and layer) by the embedding of its own block's noise level k_b.

The text tokens are projected to d once, before the layers, and a learned null token is always
appended to the keys, so a dropped (unconditional) caption attends to it instead of to nothing.

Public forward: `forward(z, k, text, text_mask, attn_mask)` with z [batch, 2, T', d_z], k [batch, N_B]
(or [batch, 2, N_B] when one person is held clean), text [batch, L, d_text] (one caption for both
people) or [batch, 2, L, d_text] (a caption per person: person p cross-attends to text[:, p] only),
text_mask bool [batch, L] or [batch, 2, L], attn_mask bool [2T', 2T'] (True = may attend). Returns the
velocity [batch, 2, T', d_z].
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..config import DiTConfig


class RMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x):
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight


def timestep_embedding(k: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding of noise levels k in [0, 1] (scaled by 1000), any shape -> [..., dim]."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=k.device, dtype=torch.float32) / half)
    args = (k.float() * 1000.0)[..., None] * freqs
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


def rope_tables(positions: torch.Tensor, head_dim: int, base: float):
    """cos/sin tables [T, head_dim] for rotate-half RoPE at integer `positions` [T]."""
    inv = 1.0 / (base ** (torch.arange(0, head_dim, 2, device=positions.device, dtype=torch.float32) / head_dim))
    ang = positions.float()[:, None] * inv[None, :]
    ang = torch.cat([ang, ang], dim=-1)
    return ang.cos(), ang.sin()


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """x [..., T, head_dim]; cos/sin [T, head_dim]."""
    x1, x2 = x.chunk(2, dim=-1)
    rotated = torch.cat([-x2, x1], dim=-1)
    return x * cos + rotated * sin


class PersonLayer(nn.Module):
    """The weights one person owns in one dual-stream layer."""

    def __init__(self, d: int, ffn_mult: int):
        super().__init__()
        self.modulation = nn.Linear(d, 6 * d)
        self.norm1 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.q, self.k, self.v, self.o = (nn.Linear(d, d) for _ in range(4))
        self.norm_q, self.norm_k = RMSNorm(d), RMSNorm(d)
        self.norm_cross = nn.LayerNorm(d, eps=1e-6)
        self.cq, self.ck, self.cv, self.co = (nn.Linear(d, d) for _ in range(4))
        self.norm_cq, self.norm_ck = RMSNorm(d), RMSNorm(d)
        self.norm2 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.ffn = nn.Sequential(nn.Linear(d, ffn_mult * d), nn.GELU(approximate="tanh"),
                                 nn.Linear(ffn_mult * d, d))


class DualStreamLayer(nn.Module):
    def __init__(self, cfg: DiTConfig):
        super().__init__()
        self.heads = cfg.heads
        self.head_dim = cfg.hidden // cfg.heads
        first = PersonLayer(cfg.hidden, cfg.ffn_mult)
        second = PersonLayer(cfg.hidden, cfg.ffn_mult) if cfg.separate_weights else first
        self.persons = nn.ModuleList([first, second])

    def _heads(self, x):  # [b, T, d] -> [b, h, T, hd]
        b, t, _ = x.shape
        return x.view(b, t, self.heads, self.head_dim).transpose(1, 2)

    def _merge(self, x):  # [b, h, T, hd] -> [b, T, d]
        b, h, t, hd = x.shape
        return x.transpose(1, 2).reshape(b, t, h * hd)

    def modulations(self, temb: torch.Tensor):
        """temb [b, 2, T, d] (already SiLU-ed) -> per person a tuple of six [b, T, d]."""
        return [self.persons[p].modulation(temb[:, p]).chunk(6, dim=-1) for p in range(2)]

    def qkv(self, p: int, x: torch.Tensor, mods, cos, sin):
        """Self-attention q, k, v of person p's tokens x [b, T, d] -> each [b, h, T, hd], RoPE applied."""
        w = self.persons[p]
        shift, scale = mods[0], mods[1]
        y = w.norm1(x) * (1 + scale) + shift
        q = apply_rope(self._heads(w.norm_q(w.q(y))), cos, sin)
        k = apply_rope(self._heads(w.norm_k(w.k(y))), cos, sin)
        v = self._heads(w.v(y))
        return q, k, v

    def text_kv(self, p: int, text: torch.Tensor):
        """Cross-attention keys/values of person p for projected text [b, L+1, d]."""
        w = self.persons[p]
        return self._heads(w.norm_ck(w.ck(text))), self._heads(w.cv(text))

    def finish(self, p: int, x: torch.Tensor, attn_out: torch.Tensor, mods, text_k, text_v, text_bias):
        """Everything after the joint attention for person p: out-proj, gated residual, text
        cross-attention, FFN. x [b, T, d], attn_out [b, h, T, hd]."""
        w = self.persons[p]
        x = x + mods[2] * w.o(self._merge(attn_out))
        cq = self._heads(w.norm_cq(w.cq(w.norm_cross(x))))
        cross = F.scaled_dot_product_attention(cq, text_k, text_v, attn_mask=text_bias)
        x = x + w.co(self._merge(cross))
        y = w.norm2(x) * (1 + mods[4]) + mods[3]
        return x + mods[5] * w.ffn(y)

    def forward(self, h, temb, text_kv, text_bias, cos, sin, attn_mask):
        """h [b, 2, T, d]; text_kv per person (k, v); attn_mask bool [2T, 2T]."""
        t = h.shape[2]
        mods = self.modulations(temb)
        parts = [self.qkv(p, h[:, p], mods[p], cos, sin) for p in range(2)]
        q = torch.cat([parts[0][0], parts[1][0]], dim=2)
        k = torch.cat([parts[0][1], parts[1][1]], dim=2)
        v = torch.cat([parts[0][2], parts[1][2]], dim=2)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)
        outs = [self.finish(p, h[:, p], out[:, :, p * t:(p + 1) * t], mods[p], *text_kv[p],
                            person_text_bias(text_bias, p))
                for p in range(2)]
        return torch.stack(outs, dim=1)


def person_text_bias(text_bias: torch.Tensor, p: int) -> torch.Tensor:
    """Person p's cross-attention mask from `prepare_text`: [b, 1, 1, L+1] (shared caption) or
    [b, 2, 1, 1, L+1] (a caption per person)."""
    return text_bias[:, p] if text_bias.dim() == 5 else text_bias


class DSCausalDiT(nn.Module):
    def __init__(self, cfg: DiTConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.hidden
        n_people = 2 if cfg.separate_weights else 1
        self.embed = nn.ModuleList([nn.Linear(cfg.latent_dim, d) for _ in range(n_people)])
        self.text_proj = nn.Linear(cfg.text_dim, d)
        self.null_text = nn.Parameter(torch.randn(d) * 0.02)
        self.time_mlp = nn.Sequential(nn.Linear(cfg.freq_dim, d), nn.SiLU(), nn.Linear(d, d))
        self.layers = nn.ModuleList([DualStreamLayer(cfg) for _ in range(cfg.layers)])
        self.head_norm = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.head_modulation = nn.Parameter(torch.randn(n_people, 2, d) / math.sqrt(d))
        self.head = nn.ModuleList([nn.Linear(d, cfg.latent_dim) for _ in range(n_people)])
        self.reset_parameters()

    # -- initialisation -------------------------------------------------------------------------
    def reset_parameters(self):
        """DiT-style: Xavier linears, zero AdaLN modulation and output head (gates start closed)."""
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        for layer in self.layers:
            for person in layer.persons:
                nn.init.zeros_(person.modulation.weight)
                nn.init.zeros_(person.modulation.bias)
        for head in self.head:
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def _person(self, modules, p):
        return modules[p if len(modules) > 1 else 0]

    # -- pieces shared with the cached engine ---------------------------------------------------
    def token_levels(self, k: torch.Tensor, num_tokens: int) -> torch.Tensor:
        """Per-block noise levels [b, N_B] or [b, 2, N_B] -> per-token levels [b, 2, T']."""
        if k.dim() == 2:
            k = k[:, None, :].expand(-1, 2, -1)
        if k.dim() != 3 or k.shape[1] != 2:
            raise ValueError(f"k: expected [batch, N_B] or [batch, 2, N_B], got {tuple(k.shape)}")
        bs = self.cfg.block_size
        if k.shape[2] * bs != num_tokens:
            raise ValueError(f"k: {k.shape[2]} blocks of {bs} do not cover {num_tokens} latent steps")
        return k.repeat_interleave(bs, dim=2)

    def time_embedding(self, levels: torch.Tensor) -> torch.Tensor:
        """Per-token levels [...] -> SiLU(MLP(sinusoid)) [..., d]."""
        emb = timestep_embedding(levels, self.cfg.freq_dim).to(self.time_mlp[0].weight.dtype)
        return F.silu(self.time_mlp(emb))

    def prepare_text(self, text: torch.Tensor, text_mask: torch.Tensor):
        """Project the text once and append the null token.

        One caption for both (text [b, L, d_text], mask [b, L]): ([b, L+1, d], bool mask [b, 1, 1, L+1]).
        A caption per person (text [b, 2, L, d_text], mask [b, 2, L]): ([b, 2, L+1, d], bool mask
        [b, 2, 1, 1, L+1]); `person_text_bias` picks person p's mask and `text_kv` its tokens."""
        if text.dim() not in (3, 4) or text.shape[-1] != self.cfg.text_dim or (
                text.dim() == 4 and text.shape[1] != 2):
            raise ValueError(f"text: expected [batch, L, {self.cfg.text_dim}] or "
                             f"[batch, 2, L, {self.cfg.text_dim}], got {tuple(text.shape)}")
        if text_mask.shape != text.shape[:-1]:
            raise ValueError(f"text_mask: expected {tuple(text.shape[:-1])}, got {tuple(text_mask.shape)}")
        lead = text.shape[:-2]
        proj = self.text_proj(text)
        proj = torch.cat([proj, self.null_text.expand(*lead, 1, -1)], dim=-2)
        ones = torch.ones(*lead, 1, dtype=torch.bool, device=text.device)
        mask = torch.cat([text_mask.bool(), ones], dim=-1)
        return proj, mask[..., None, None, :]

    def text_kv(self, text_tokens: torch.Tensor):
        """Per layer, per person, the cross-attention keys and values; text_tokens [b, L+1, d] (shared)
        or [b, 2, L+1, d] (person p uses text_tokens[:, p])."""
        per = text_tokens.dim() == 4
        return [[layer.text_kv(p, text_tokens[:, p] if per else text_tokens) for p in range(2)]
                for layer in self.layers]

    def embed_latents(self, z: torch.Tensor) -> torch.Tensor:
        return torch.stack([self._person(self.embed, p)(z[:, p]) for p in range(2)], dim=1)

    def output(self, h: torch.Tensor, temb: torch.Tensor) -> torch.Tensor:
        """h [b, 2, T, d], temb [b, 2, T, d] -> velocity [b, 2, T, d_z]."""
        outs = []
        for p in range(2):
            mod = self.head_modulation[p if self.head_modulation.shape[0] > 1 else 0]
            shift, scale = mod[0] + temb[:, p], mod[1] + temb[:, p]
            y = self.head_norm(h[:, p]) * (1 + scale) + shift
            outs.append(self._person(self.head, p)(y))
        return torch.stack(outs, dim=1)

    def rope(self, positions: torch.Tensor):
        cos, sin = rope_tables(positions, self.cfg.hidden // self.cfg.heads, self.cfg.rope_base)
        dtype = self.text_proj.weight.dtype
        return cos.to(dtype), sin.to(dtype)

    # -- forward --------------------------------------------------------------------------------
    def forward(self, z, k, text, text_mask, attn_mask, *, positions=None):
        if z.dim() != 4 or z.shape[1] != 2 or z.shape[-1] != self.cfg.latent_dim:
            raise ValueError(f"z: expected [batch, 2, T', {self.cfg.latent_dim}], got {tuple(z.shape)}")
        b, _, t, _ = z.shape
        if attn_mask.shape != (2 * t, 2 * t) or attn_mask.dtype != torch.bool:
            raise ValueError(f"attn_mask: expected bool [{2 * t}, {2 * t}], got {attn_mask.dtype} {tuple(attn_mask.shape)}")
        if positions is None:
            positions = torch.arange(t, device=z.device)
        cos, sin = self.rope(positions)
        temb = self.time_embedding(self.token_levels(k, t))
        tokens, text_bias = self.prepare_text(text, text_mask)
        kv = self.text_kv(tokens)
        h = self.embed_latents(z)
        for layer, layer_kv in zip(self.layers, kv):
            h = layer(h, temb, layer_kv, text_bias, cos, sin, attn_mask)
        return self.output(h, temb)
