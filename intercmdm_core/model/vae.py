"""Causal temporal motion VAE (supplement A.1) and its streaming decoder.

Shapes and conventions
----------------------
- Features are the 262-d InterHuman features (see `motion/features.py`), **normalised** with a
  `FeatureNormalizer` before they reach the VAE. Motion tensors are `[..., T, D]` (frames at 30 fps,
  `D = config.in_dim`); latents are `[..., T', d_z]` with `T' = T / 4` (one latent step = 4 frames).
  Any leading dimensions are treated as batch, so `[batch, 2, T, D]` (both people) works directly:
  the VAE is shared by both people and runs per person.
- Causality. Every convolution is a `CausalConv1d`: it pads on the left only, with
  `kernel - stride` zeros, so it never looks ahead and a stride-2 convolution sees its whole 2-frame
  window. Consequently
  - latent step `tau` depends only on frames `<= 4 * tau + 3` (its own 4-frame window and the past);
  - decoded frame `t` depends only on latent steps `<= t // 4`.
- Architecture (per side: seven causal convolutions and two causal ResNet blocks, kernel 3, ReLU):

  encoder: conv(D->w) relu conv relu conv | ResDown | conv relu conv | ResDown | conv relu conv(w->2 d_z)
  decoder: conv(d_z->w) relu conv | ResUp | conv relu conv | ResUp | conv relu conv relu conv(w->D)

  `ResDown`: `avgpool2(x) + conv(relu(conv_stride2(relu(x))))` (time / 2);
  `ResUp`: `u = nearest_x2(x); u + conv(relu(conv(relu(u))))` (time x 2).
- Streaming. The decoder contains only stride-1 causal convolutions, ReLUs and nearest upsampling, so
  it can run block by block: every convolution keeps its last `kernel - 1` inputs as state
  (`StreamingDecoder`). The state is bounded (a few frames per layer) and its result equals the
  whole-sequence `decode` of the same latents.
"""
from __future__ import annotations

import math
from typing import Iterable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..config import FRAMES_PER_LATENT, VAEConfig
# `body_terms`' sway term smooths the pelvis's ground path with `eval physics`' own kernel and width
from ..eval.physics import SWAY_SIGMA_FRAMES, gaussian_kernel
from ..motion.features import CONTACT
from ..motion.skeleton import FOOT_JOINTS, PARENTS

__all__ = [
    "CausalConv1d", "CausalResDown", "CausalResUp", "CausalStack", "TemporalVAE",
    "StreamingDecoder", "StreamingEncoder", "FeatureNormalizer", "pad_to_multiple", "kl_divergence", "sway_error",
]

LOGVAR_MIN, LOGVAR_MAX = -30.0, 20.0
_FEET = list(FOOT_JOINTS)   # the joints of the contact features, in their order
TRAVEL_FRAMES = 8           # the horizon of `body_terms`' pelvis travel term (0.27 s at 30 fps)


# --------------------------------------------------------------------------------------------------
# building blocks
# --------------------------------------------------------------------------------------------------

class CausalConv1d(nn.Conv1d):
    """1D convolution that pads on the left only and never looks ahead.

    Input and output are channels-first, `[B, C, T]`. The left padding is `kernel_size - stride`
    zeros, so output `j` reads inputs `j*stride - pad .. j*stride + stride - 1`: it depends only on
    inputs `<= (j + 1) * stride - 1`, and a stride-`s` convolution sees its whole `s`-frame window.
    For `T` a multiple of `stride` the output has `T / stride` steps.

    `stream(x, state)` runs the same convolution on a chunk, with `state` the last `pad` inputs of the
    previous chunks (`[B, C_in, pad]`, zeros at the start, see `init_state`).
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1):
        if kernel_size < stride:
            raise ValueError(f"CausalConv1d: kernel_size={kernel_size} must be >= stride={stride}")
        super().__init__(in_channels, out_channels, kernel_size, stride=stride, padding=0)
        self.pad = kernel_size - stride

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(F.pad(x, (self.pad, 0)))

    def init_state(self, batch: int, device=None, dtype=None) -> torch.Tensor:
        """Zero state `[batch, C_in, pad]`: what the left padding of `forward` feeds."""
        return torch.zeros(batch, self.in_channels, self.pad, device=device, dtype=dtype)

    def stream(self, x: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One chunk `x [B, C_in, n]` (n a multiple of stride) -> `(y [B, C_out, n / stride], new_state)`."""
        if x.shape[-1] % self.stride[0]:
            raise ValueError(f"CausalConv1d.stream: chunk length {x.shape[-1]} is not a multiple of "
                             f"stride {self.stride[0]}")
        xx = torch.cat([state.to(dtype=x.dtype), x], dim=-1)
        y = F.conv1d(xx, self.weight, self.bias, stride=self.stride)
        return y, xx[..., xx.shape[-1] - self.pad:]


def _stream(module: nn.Module, x: torch.Tensor, state: dict, name: str) -> torch.Tensor:
    """Run `module` on a chunk, reading/updating the conv states in `state` (keys = module names)."""
    if isinstance(module, CausalConv1d):
        y, state[name] = module.stream(x, state[name])
        return y
    if hasattr(module, "stream"):
        return module.stream(x, state, name)
    return module(x)   # stateless: ReLU


def _child(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


class CausalResDown(nn.Module):
    """Causal ResNet block that halves time: `avgpool2(x) + conv(relu(conv_s2(relu(x))))`.

    `[B, C, T] -> [B, C, T / 2]` (T even). Output `j` depends on inputs `<= 2 j + 1`.
    """

    def __init__(self, channels: int, kernel_size: int = 3):
        super().__init__()
        self.conv1 = CausalConv1d(channels, channels, kernel_size, stride=2)
        self.conv2 = CausalConv1d(channels, channels, kernel_size)

    def _skip(self, x: torch.Tensor) -> torch.Tensor:
        return 0.5 * (x[..., 0::2] + x[..., 1::2])   # mean of each 2-frame window

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self._skip(x) + self.conv2(F.relu(self.conv1(F.relu(x))))

    def stream(self, x: torch.Tensor, state: dict, prefix: str) -> torch.Tensor:
        h = _stream(self.conv1, F.relu(x), state, _child(prefix, "conv1"))
        h = _stream(self.conv2, F.relu(h), state, _child(prefix, "conv2"))
        return self._skip(x) + h


class CausalResUp(nn.Module):
    """Causal ResNet block that doubles time: `u = nearest_x2(x); u + conv(relu(conv(relu(u))))`.

    `[B, C, T] -> [B, C, 2 T]`. Output `s` depends on inputs `<= s // 2`.
    """

    def __init__(self, channels: int, kernel_size: int = 3):
        super().__init__()
        self.conv1 = CausalConv1d(channels, channels, kernel_size)
        self.conv2 = CausalConv1d(channels, channels, kernel_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        u = torch.repeat_interleave(x, 2, dim=-1)
        return u + self.conv2(F.relu(self.conv1(F.relu(u))))

    def stream(self, x: torch.Tensor, state: dict, prefix: str) -> torch.Tensor:
        u = torch.repeat_interleave(x, 2, dim=-1)
        h = _stream(self.conv1, F.relu(u), state, _child(prefix, "conv1"))
        h = _stream(self.conv2, F.relu(h), state, _child(prefix, "conv2"))
        return u + h


class CausalStack(nn.Module):
    """A sequence of causal layers (channels-first) that can also run chunk by chunk."""

    def __init__(self, layers: Sequence[nn.Module]):
        super().__init__()
        self.layers = nn.ModuleList(layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.layers:
            x = layer(x)
        return x

    def stream(self, x: torch.Tensor, state: dict, prefix: str = "") -> torch.Tensor:
        for i, layer in enumerate(self.layers):
            x = _stream(layer, x, state, _child(prefix, f"layers.{i}"))
        return x

    def init_state(self, batch: int, device=None, dtype=None) -> dict[str, torch.Tensor]:
        """Zero state of every causal conv, keyed by its module name (`layers.3.conv1`, ...)."""
        return {name: m.init_state(batch, device, dtype)
                for name, m in self.named_modules() if isinstance(m, CausalConv1d)}

    @property
    def time_factor(self) -> float:
        f = 1.0
        for m in self.modules():
            if isinstance(m, CausalResDown):
                f /= 2
            elif isinstance(m, CausalResUp):
                f *= 2
        return f


# --------------------------------------------------------------------------------------------------
# normalisation
# --------------------------------------------------------------------------------------------------

class FeatureNormalizer(nn.Module):
    """Per-feature mean/std normalisation, `x_n = (x - mean) / std`, stored as buffers.

    `mean`, `std`: `[D]` (feature units: metres, metres per frame, 6D, 0/1 contacts). The buffers are
    part of `state_dict()`, so they travel with any checkpoint of the module that owns them
    (`TemporalVAE.normalizer`). Use `fit` to compute them from training data; `std` is floored at
    `min_std` (default 1e-2) so contacts and constant features cannot blow up.
    """

    def __init__(self, mean, std, min_std: float = 1e-2, root_relative: bool = False):
        super().__init__()
        self.root_relative = bool(root_relative)
        mean = torch.as_tensor(np.asarray(mean, dtype=np.float32) if not torch.is_tensor(mean) else mean,
                               dtype=torch.float32).reshape(-1)
        std = torch.as_tensor(np.asarray(std, dtype=np.float32) if not torch.is_tensor(std) else std,
                              dtype=torch.float32).reshape(-1)
        if mean.shape != std.shape:
            raise ValueError(f"FeatureNormalizer: mean {tuple(mean.shape)} and std {tuple(std.shape)} differ")
        if not (torch.isfinite(mean).all() and torch.isfinite(std).all()):
            raise ValueError("FeatureNormalizer: mean/std contain NaN or inf")
        self.min_std = float(min_std)
        self.register_buffer("mean", mean.clone())
        self.register_buffer("std", std.clamp_min(self.min_std).clone())

    @property
    def dim(self) -> int:
        return int(self.mean.shape[0])

    @classmethod
    def identity(cls, dim: int, root_relative: bool = False) -> "FeatureNormalizer":
        """mean 0, std 1 (a placeholder until `fit` statistics are loaded)."""
        return cls(torch.zeros(dim), torch.ones(dim), root_relative=root_relative)

    @staticmethod
    def relative(x, sign: float = -1.0):
        """Root-relative change of basis of 262-d features (numpy or torch, same kind out): the
        positions and velocities of joints 1..21 minus (`sign=-1`) or plus (`sign=+1`, the inverse)
        those of the root, joint 0. The root itself, the 6D part and the contacts are unchanged."""
        torch_in = torch.is_tensor(x)
        out = x.clone() if torch_in else np.array(x, copy=True)
        for a in (0, 66):   # positions, velocities
            block = x[..., a:a + 66].reshape(tuple(x.shape[:-1]) + (22, 3))
            moved = block[..., 1:, :] + sign * block[..., :1, :]
            out[..., a + 3:a + 66] = moved.reshape(tuple(x.shape[:-1]) + (63,))
        return out

    @classmethod
    def fit(cls, features_list: Iterable, min_std: float = 1e-2, root_relative: bool = False) -> "FeatureNormalizer":
        """Statistics over every frame of every sequence.

        `features_list`: iterable of arrays/tensors `[..., T, D]` (e.g. `[T, 262]` per person or
        `[2, T, 262]` per pair), without padding frames. Computed in float64. With `root_relative`
        (262-d features only) the statistics are those of `relative(features)`, and `normalize` /
        `denormalize` apply that change of basis and its inverse.
        """
        total = None
        sq = None
        count = 0
        dim = None
        for i, f in enumerate(features_list):
            a = f.detach().cpu().double().numpy() if torch.is_tensor(f) else np.asarray(f, dtype=np.float64)
            if a.ndim < 1 or a.size == 0:
                continue
            if dim is None:
                dim = a.shape[-1]
            elif a.shape[-1] != dim:
                raise ValueError(f"FeatureNormalizer.fit: features_list[{i}] has {a.shape[-1]} features, "
                                 f"expected {dim}")
            a = a.reshape(-1, dim)
            if root_relative:
                a = cls.relative(a)
            if not np.isfinite(a).all():
                raise ValueError(f"FeatureNormalizer.fit: features_list[{i}] contains NaN or inf")
            total = a.sum(0) if total is None else total + a.sum(0)
            sq = (a * a).sum(0) if sq is None else sq + (a * a).sum(0)
            count += a.shape[0]
        if count == 0:
            raise ValueError("FeatureNormalizer.fit: features_list holds no frames")
        mean = total / count
        var = np.maximum(sq / count - mean * mean, 0.0)
        return cls(mean, np.sqrt(var), min_std=min_std, root_relative=root_relative)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """`[..., D]` raw features -> normalised."""
        self._check(x)
        if self.root_relative:
            x = self.relative(x, -1.0)
        return (x - self.mean.to(x)) / self.std.to(x)

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        """`[..., D]` normalised -> raw features."""
        self._check(x)
        x = x * self.std.to(x) + self.mean.to(x)
        return self.relative(x, 1.0) if self.root_relative else x

    forward = normalize

    def _check(self, x: torch.Tensor) -> None:
        if x.shape[-1] != self.dim:
            raise ValueError(f"FeatureNormalizer: last dimension is {x.shape[-1]}, expected {self.dim}")
        if self.root_relative and self.dim < 132:
            raise ValueError("FeatureNormalizer: root_relative needs the 262-d feature layout")


# --------------------------------------------------------------------------------------------------
# VAE
# --------------------------------------------------------------------------------------------------

def sway_error(e: torch.Tensor) -> tuple[torch.Tensor, int]:
    """`body_terms`' sway: for a ground-path error `e [..., T, 2]` (cm), the squared norm of the second
    difference of `e` smoothed by a Gaussian of `SWAY_SIGMA_FRAMES` (radius 3 sigma, no padding), one
    value per frame with the whole stencil inside, `[..., T - 2 - 2r]`; and the radius r."""
    k = torch.as_tensor(gaussian_kernel(SWAY_SIGMA_FRAMES), device=e.device, dtype=e.dtype)
    r = len(k) // 2
    if e.shape[-2] < 2 * r + 3:
        return e.new_zeros(*e.shape[:-2], 0), r
    win = e.unfold(-2, 2 * r + 1, 1)                                    # [..., T-2r, 2, 2r+1]
    sm = (win * k).sum(-1)                                              # [..., T-2r, 2]
    return (sm[..., 2:, :] - 2 * sm[..., 1:-1, :] + sm[..., :-2, :]).pow(2).sum(-1), r


def _bone_lengths(pos: torch.Tensor) -> torch.Tensor:
    """Joints `[..., 22, 3]` -> the 21 bone lengths (joint k to its parent, k = 1..21) `[..., 21]`."""
    return (pos[..., 1:, :] - pos[..., list(PARENTS[1:]), :]).norm(dim=-1)


def pad_to_multiple(x: torch.Tensor, multiple: int = FRAMES_PER_LATENT) -> tuple[torch.Tensor, int]:
    """Pad `x [..., T, D]` at the end by repeating its last frame up to a multiple of `multiple`.

    Returns `(x_padded, T)`; crop a decode back with `recon[..., :T, :]`.
    """
    if x.dim() < 2 or x.shape[-2] == 0:
        raise ValueError(f"pad_to_multiple: x must be [..., T, D] with T >= 1, got {tuple(x.shape)}")
    t = x.shape[-2]
    extra = (-t) % multiple
    if extra:
        x = torch.cat([x, x[..., -1:, :].expand(*x.shape[:-2], extra, x.shape[-1])], dim=-2)
    return x, t


def kl_divergence(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """Element-wise KL(N(mu, exp(logvar)) || N(0, 1)), same shape as `mu`."""
    return 0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar)


class TemporalVAE(nn.Module):
    """Causal temporal motion VAE (supplement A.1), shared by both people.

    - `encode(x [..., T, D]) -> (mu, logvar)`, each `[..., T/4, d_z]`; T must be a multiple of 4
      (use `pad_to_multiple`).
    - `decode(z [..., T', d_z]) -> x [..., 4 T', D]`.
    - `forward(x) -> (recon, mu, logvar)`; samples `z` in training mode, uses `mu` in eval mode.
    - `loss(x, recon, mu, logvar)`: `rec_weight * MSE + kl_weight * KL`.
    - `streaming_decoder(batch)`: block-by-block decoding equal to `decode`.

    Inputs are normalised features; `self.normalizer` (a `FeatureNormalizer`, identity until set)
    is stored in `state_dict()` so the statistics travel with the VAE's checkpoint.
    """

    def __init__(self, config: VAEConfig | None = None):
        super().__init__()
        c = config or VAEConfig()
        if c.downsample != FRAMES_PER_LATENT:
            raise ValueError(f"TemporalVAE: config.downsample={c.downsample}; only 4 (two stride-2 stages) "
                             "is supported")
        if c.kernel_size < 2:
            raise ValueError(f"TemporalVAE: config.kernel_size={c.kernel_size} must be >= 2")
        for name in ("in_dim", "latent_dim", "width"):
            if getattr(c, name) < 1:
                raise ValueError(f"TemporalVAE: config.{name} must be positive")
        if c.rigid_latents < 0:
            raise ValueError(f"TemporalVAE: config.rigid_latents={c.rigid_latents} must be >= 0")
        if c.rigid_latents and c.in_dim != 262:
            raise ValueError("TemporalVAE: config.rigid_latents needs the 262-d feature layout")
        self.config = c
        w, k, d, dz = c.width, c.kernel_size, c.in_dim, c.latent_dim
        relu = nn.ReLU
        self.encoder = CausalStack([
            CausalConv1d(d, w, k), relu(), CausalConv1d(w, w, k), relu(), CausalConv1d(w, w, k),
            CausalResDown(w, k),
            CausalConv1d(w, w, k), relu(), CausalConv1d(w, w, k),
            CausalResDown(w, k),
            CausalConv1d(w, w, k), relu(), CausalConv1d(w, 2 * dz, k),
        ])
        self.decoder = CausalStack([
            CausalConv1d(dz, w, k), relu(), CausalConv1d(w, w, k),
            CausalResUp(w, k),
            CausalConv1d(w, w, k), relu(), CausalConv1d(w, w, k),
            CausalResUp(w, k),
            CausalConv1d(w, w, k), relu(), CausalConv1d(w, w, k), relu(), CausalConv1d(w, d, k),
        ])
        self.normalizer = FeatureNormalizer.identity(d, root_relative=c.root_relative)

    # -- helpers ----------------------------------------------------------------------------------
    @property
    def latent_dim(self) -> int:
        return self.config.latent_dim

    @property
    def in_dim(self) -> int:
        return self.config.in_dim

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def set_normalizer(self, normalizer: FeatureNormalizer) -> None:
        """Copy `normalizer`'s statistics into `self.normalizer` (so they are saved with the VAE)."""
        if normalizer.dim != self.in_dim:
            raise ValueError(f"set_normalizer: normalizer has {normalizer.dim} features, VAE expects {self.in_dim}")
        if normalizer.root_relative != self.normalizer.root_relative:
            raise ValueError(f"set_normalizer: normalizer.root_relative={normalizer.root_relative}, but the VAE's "
                             f"config.root_relative={self.normalizer.root_relative}")
        self.normalizer.mean.copy_(normalizer.mean)
        self.normalizer.std.copy_(normalizer.std)

    @staticmethod
    def _flatten(x: torch.Tensor, dim: int, what: str) -> tuple[torch.Tensor, tuple]:
        if x.dim() < 2 or x.shape[-1] != dim:
            raise ValueError(f"TemporalVAE.{what}: expected [..., T, {dim}], got {tuple(x.shape)}")
        lead = tuple(x.shape[:-2])
        return x.reshape(-1, x.shape[-2], dim).transpose(1, 2), lead

    # -- model ------------------------------------------------------------------------------------
    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised features `[..., T, D]` -> `(mu, logvar)` `[..., T/4, d_z]`."""
        if x.dim() >= 2 and x.shape[-2] % FRAMES_PER_LATENT:
            raise ValueError(f"TemporalVAE.encode: T={x.shape[-2]} frames is not a multiple of "
                             f"{FRAMES_PER_LATENT}; pad with vae.pad_to_multiple(x) first")
        h, lead = self._flatten(x, self.in_dim, "encode")
        if h.shape[-1] == 0:
            raise ValueError("TemporalVAE.encode: x has no frames")
        out = self.encoder(h).transpose(1, 2)                       # [N, T', 2 dz]
        mu, logvar = out.chunk(2, dim=-1)
        logvar = logvar.clamp(LOGVAR_MIN, LOGVAR_MAX)
        return mu.reshape(*lead, -1, self.latent_dim), logvar.reshape(*lead, -1, self.latent_dim)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Latents `[..., T', d_z]` -> normalised features `[..., 4 T', D]` (with `rigid_latents`, joints
        on fixed bone lengths: see `rigid_bones`)."""
        h, lead = self._flatten(z, self.latent_dim, "decode")
        if h.shape[-1] == 0:
            raise ValueError("TemporalVAE.decode: z has no latent steps")
        y, _ = self.rigid_bones(self.decoder(h).transpose(1, 2))
        return y.reshape(*lead, -1, self.in_dim)

    def rigid_bones(self, y: torch.Tensor, lengths_sum: torch.Tensor | None = None, first_latent: int = 0
                    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The decoder's last stage when `config.rigid_latents = R > 0`: the 22 joints of normalised
        features `y [N, T, D]` (T a multiple of 4) move onto fixed bone lengths; everything else is
        unchanged. With `R = 0` it returns `y` as it is.

        - Lengths: bone `k` (joint `k` to its parent) gets the mean of its decoded lengths over the
          frames of latent steps `0 .. min(i, R - 1)` for a frame of latent step `i`. So a take's body is
          fixed from its `R`-th latent step (frame `4 R`) on, and every frame depends only on latent
          steps up to its own: the decoder stays causal and streams exactly.
        - Directions: the decoded ones. Walking the tree from the root, joint `k` is placed at its
          parent's new position plus its length along the decoded direction parent -> `k`.
        - `lengths_sum [N, 21]` (metres, summed over frames) and `first_latent` carry the state between
          calls for streaming (`StreamingDecoder`); returns `(y_rigid, lengths_sum)`.
        """
        r = self.config.rigid_latents
        if r <= 0:
            return y, lengths_sum
        n, t = y.shape[0], y.shape[1]
        f = self.normalizer.denormalize(y)
        pos = f[..., :66].reshape(n, t, 22, 3)
        if lengths_sum is None:
            lengths_sum = pos.new_zeros(n, 21)
        rows = []
        steps = t // FRAMES_PER_LATENT
        fresh = max(0, min(steps, r - first_latent))      # latent steps that still add to the lengths
        if fresh:
            lens = _bone_lengths(pos[:, :4 * fresh])                                     # [N, 4 fresh, 21]
            for i in range(fresh):
                lengths_sum = lengths_sum + lens[:, 4 * i:4 * i + 4].sum(1)
                done = FRAMES_PER_LATENT * (first_latent + i + 1)
                rows.append((lengths_sum / done)[:, None].expand(n, FRAMES_PER_LATENT, 21))
        if t > 4 * fresh:
            rows.append((lengths_sum / (FRAMES_PER_LATENT * r))[:, None].expand(n, t - 4 * fresh, 21))
        length = torch.cat(rows, dim=1)                                                  # [N, T, 21]
        out = [pos[:, :, 0]]
        for k in range(1, 22):
            p = PARENTS[k]
            d = pos[:, :, k] - pos[:, :, p]
            d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-6)
            out.append(out[p] + length[:, :, k - 1, None] * d)
        f = torch.cat([torch.stack(out, dim=2).reshape(n, t, 66), f[..., 66:]], dim=-1)
        return self.normalizer.normalize(f), lengths_sum

    @staticmethod
    def reparameterize(mu: torch.Tensor, logvar: torch.Tensor, generator: torch.Generator | None = None):
        eps = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
        return mu + eps * torch.exp(0.5 * logvar)

    def forward(self, x: torch.Tensor, sample: bool | None = None):
        """`x [..., T, D]` -> `(recon [..., T, D], mu, logvar)`; `sample` defaults to `self.training`."""
        mu, logvar = self.encode(x)
        if sample is None:
            sample = self.training
        z = self.reparameterize(mu, logvar) if sample else mu
        return self.decode(z), mu, logvar

    def loss_terms(self, x: torch.Tensor, recon: torch.Tensor, mu: torch.Tensor, logvar: torch.Tensor,
                   mask: torch.Tensor | None = None, rec_weight: float = 1.0,
                   feature_weights: torch.Tensor | None = None,
                   vel_weight: float = 0.0) -> dict[str, torch.Tensor]:
        """Loss of eq. (1) and its parts.

        - `x`, `recon`: `[N, T, D]` (people already flattened into the batch) or `[B, P, T, D]`;
          `mu`, `logvar`: the matching `[..., T/4, d_z]`.
        - `rec` is the squared error averaged over frames and features, `kl` the KL averaged over
          latent steps and dimensions; both are averaged over the batch and **summed over people**
          when a person axis is present (`[B, P, ...]`), as eq. (1) sums over both people.
        - `mask` (optional, bool `[..., T]`, True = real frame) drops padded frames from `rec` and
          latent steps whose 4-frame window is entirely padding from `kl`.

        - `feature_weights` (optional, `[D]`, non-negative): `rec` becomes the weighted mean over
          features, `sum_d w_d (x_d - x̂_d)^2 / sum_d w_d` (all ones = the plain mean).

        - `vel_weight` (optional, >= 0): adds `vel_weight * vel`, where `vel` is the same weighted squared
          error of the frame-to-frame *change* of the error, `(x̂_t - x_t) - (x̂_{t-1} - x_{t-1})`, over
          pairs of real frames. An error that is constant over time costs nothing there; one that flips
          from frame to frame (decoder jitter) costs up to four times its size.

        Returns `{"loss", "rec", "kl", "vel"}`;
        `loss = rec_weight * rec + config.kl_weight * kl + vel_weight * vel`.
        """
        if x.shape != recon.shape:
            raise ValueError(f"TemporalVAE.loss: x {tuple(x.shape)} and recon {tuple(recon.shape)} differ")
        if mu.shape != logvar.shape or mu.shape[:-2] != x.shape[:-2]:
            raise ValueError(f"TemporalVAE.loss: mu {tuple(mu.shape)} / logvar {tuple(logvar.shape)} do not "
                             f"match x {tuple(x.shape)}")
        people = x.shape[1] if x.dim() == 4 else 1
        if vel_weight < 0:
            raise ValueError(f"TemporalVAE.loss: vel_weight must be >= 0, got {vel_weight}")
        if feature_weights is None:
            w = None
        else:
            w = torch.as_tensor(feature_weights, dtype=x.dtype, device=x.device).reshape(-1)
            if w.shape[0] != x.shape[-1] or bool((w < 0).any()) or float(w.sum()) <= 0:
                raise ValueError(f"TemporalVAE.loss: feature_weights must be {x.shape[-1]} non-negative "
                                 "numbers, not all zero")

        def wmean(e):
            return e.pow(2).mean(-1) if w is None else (e.pow(2) * w).sum(-1) / w.sum()

        err = recon - x
        se = wmean(err)                                             # [..., T]
        dse = wmean(err[..., 1:, :] - err[..., :-1, :]) if vel_weight > 0 else None   # [..., T-1]
        kl = kl_divergence(mu, logvar).mean(-1)                     # [..., T']
        vel_v = se.new_zeros(())
        if mask is None:
            rec_v, kl_v = se.mean(), kl.mean()
            if dse is not None:
                vel_v = dse.mean()
        else:
            mask = mask.to(device=x.device, dtype=torch.bool)
            if mask.shape != se.shape:
                raise ValueError(f"TemporalVAE.loss: mask {tuple(mask.shape)} must be {tuple(se.shape)}")
            lat_mask = mask.reshape(*mask.shape[:-1], -1, FRAMES_PER_LATENT).any(-1)
            m = mask.to(se.dtype)
            lm = lat_mask.to(kl.dtype)
            rec_v = (se * m).sum() / m.sum().clamp_min(1.0)
            kl_v = (kl * lm).sum() / lm.sum().clamp_min(1.0)
            if dse is not None:
                dm = (mask[..., 1:] & mask[..., :-1]).to(se.dtype)
                vel_v = (dse * dm).sum() / dm.sum().clamp_min(1.0)
        rec_v, kl_v, vel_v = rec_v * people, kl_v * people, vel_v * people
        loss = rec_weight * rec_v + self.config.kl_weight * kl_v + vel_weight * vel_v
        return {"loss": loss, "rec": rec_v, "kl": kl_v, "vel": vel_v}

    def body_terms(self, x: torch.Tensor, recon: torch.Tensor, mask: torch.Tensor | None = None
                   ) -> dict[str, torch.Tensor]:
        """Seven errors of the decoded *joints* (262-d features only), in cm², from normalised `x`, `recon`
        `[N, T, D]` (denormalised here with `self.normalizer`):

        - `bone`: the squared error of the 21 bone lengths (joint to parent) of every frame, averaged
          over bones and real frames. Limb stretch is what it measures.
        - `acc`: the squared norm of the second difference of the position error,
          `e_{t+1} - 2 e_t + e_{t-1}` with `e = joints(recon) - joints(x)`, averaged over joints and
          triples of real frames. A smooth error (an offset, a drift, a lag) costs nearly nothing; an
          error that changes direction from frame to frame (jitter) costs up to 16 times its size.
        - `joint`: the squared position error `|e|²` itself, averaged over joints and real frames: the
          metric error MPJPE measures. The normalised reconstruction term weighs each axis by the inverse
          variance of the data's *absolute* positions, so a centimetre of height counts some 35 times a
          centimetre along the walking direction; this term weighs all three alike.
        - `floor`: the squared depth of decoded joints under the floor plane (y = 0) where the data's
          joint is not, `relu(min(y_data, 0) - y)²`, averaged over joints and real frames. A rigid leg
          that the decoder makes a little long reaches under the floor; this is its cost.
        - `foot`: the squared error of the frame-to-frame motion of the foot joints (ankles, toes) where
          the data's foot contact feature says the foot is planted, `|Δp̂ - Δp|²` over the steps t -> t+1
          of planted joints, averaged over them (0 when no foot is planted). A decoder whose planted feet
          move along with the body makes a walk glide instead of step; this is its cost.
        - `travel`: the squared error of the pelvis's ground travel (x, z) over `TRAVEL_FRAMES` frames,
          `|(p̂_{t+K} - p̂_t) - (p_{t+K} - p_t)|²` of joint 0, averaged over the real (t, t+K) pairs. An
          offset costs nothing; a body that travels less (or more) than the data does, or drifts, costs
          it. The foot term alone can be met by moving the body less; this term keeps the travel.
        - `sway`: the squared error of the pelvis's slow ground acceleration (x, z; cm per frame²): the
          second difference of its ground path smoothed by a Gaussian of `SWAY_SIGMA_FRAMES` (as `eval
          physics`' `pelvis_sway_m_s2`; no padding, so only frames with the whole kernel inside count),
          averaged over those frames. A body that rocks or wanders while the data stands, or stands
          while the data rocks, costs it; the frame-to-frame noise that `acc` weighs hardly does.

        `mask` (optional, bool `[N, T]`, True = real frame) leaves padded frames out.
        """
        if x.shape[-1] != 262:
            raise ValueError(f"TemporalVAE.body_terms: needs the 262-d features, got {x.shape[-1]}")
        n = self.normalizer
        xd = n.denormalize(x)
        px = xd[..., :66].reshape(*x.shape[:-1], 22, 3) * 100.0                     # cm
        pr = n.denormalize(recon)[..., :66].reshape(*x.shape[:-1], 22, 3) * 100.0
        bone = (_bone_lengths(pr) - _bone_lengths(px)).pow(2).mean(-1)                                             # [..., T]
        e = pr - px
        acc = (e[..., 2:, :, :] - 2 * e[..., 1:-1, :, :] + e[..., :-2, :, :]).pow(2).sum(-1).mean(-1)
        joint = e.pow(2).sum(-1).mean(-1)                                                # [..., T]
        floor = torch.relu(px[..., 1].clamp_max(0.0) - pr[..., 1]).pow(2).mean(-1)          # [..., T]
        planted = (xd[..., :-1, CONTACT] > 0.5).to(pr.dtype)                         # [..., T-1, 4]
        dfoot = (pr[..., 1:, _FEET, :] - pr[..., :-1, _FEET, :]) - \
            (px[..., 1:, _FEET, :] - px[..., :-1, _FEET, :])
        foot = dfoot.pow(2).sum(-1) * planted                                            # [..., T-1, 4]
        k = min(TRAVEL_FRAMES, x.shape[-2] - 1)
        travel = ((pr[..., k:, 0, ::2] - pr[..., :-k, 0, ::2]) - (px[..., k:, 0, ::2] - px[..., :-k, 0, ::2])
                  ).pow(2).sum(-1) if k > 0 else pr.new_zeros(*x.shape[:-2], 0)            # [..., T-k]
        sway, r = sway_error(e[..., 0, ::2])                                            # [..., T-2-2r]
        if mask is None:
            return {"bone": bone.mean(), "acc": acc.mean(), "joint": joint.mean(), "floor": floor.mean(),
                    "foot": foot.sum() / planted.sum().clamp_min(1.0),
                    "travel": travel.sum() / max(1, travel.numel()),
                    "sway": sway.sum() / max(1, sway.numel())}
        m = mask.to(device=x.device, dtype=torch.bool)
        m3 = (m[..., 2:] & m[..., 1:-1] & m[..., :-2]).to(acc.dtype)
        m2 = (m[..., 1:] & m[..., :-1]).to(foot.dtype)[..., None]
        mf = m.to(bone.dtype)
        mk = (m[..., k:] & m[..., :-k]).to(travel.dtype) if k > 0 else travel
        w = 2 * r + 3                                   # the frames that one sway value reaches
        ms = (m.to(torch.float32).unfold(-1, w, 1).amin(-1) > 0).to(sway.dtype) if m.shape[-1] >= w \
            else sway.new_zeros(*m.shape[:-1], 0)
        return {"bone": (bone * mf).sum() / mf.sum().clamp_min(1.0),
                "acc": (acc * m3).sum() / m3.sum().clamp_min(1.0),
                "joint": (joint * mf).sum() / mf.sum().clamp_min(1.0),
                "floor": (floor * mf).sum() / mf.sum().clamp_min(1.0),
                "foot": (foot * m2).sum() / (planted * m2).sum().clamp_min(1.0),
                "travel": (travel * mk).sum() / mk.sum().clamp_min(1.0),
                "sway": (sway * ms).sum() / ms.sum().clamp_min(1.0)}

    def loss(self, x, recon, mu, logvar, mask=None, rec_weight: float = 1.0) -> torch.Tensor:
        """Scalar `rec_weight * MSE + kl_weight * KL` (see `loss_terms`)."""
        return self.loss_terms(x, recon, mu, logvar, mask=mask, rec_weight=rec_weight)["loss"]

    # -- streaming --------------------------------------------------------------------------------
    def streaming_decoder(self, batch=1, device=None, dtype=None) -> "StreamingDecoder":
        """A `StreamingDecoder` for latents with leading shape `batch` (an int or a tuple like (B, 2))."""
        return StreamingDecoder(self, batch, device=device, dtype=dtype)

    def streaming_encoder(self, batch=1, device=None, dtype=None) -> "StreamingEncoder":
        """A `StreamingEncoder` for frames with leading shape `batch` (pushes of a multiple of 4 frames)."""
        return StreamingEncoder(self, batch, device=device, dtype=dtype)


class _Streamer:
    """Shared machinery: a `CausalStack` run chunk by chunk with a bounded per-conv state."""

    _kind = "stream"

    def __init__(self, vae: TemporalVAE, stack: CausalStack, batch, in_dim: int, device, dtype):
        self.vae = vae
        self.stack = stack
        self.lead = (int(batch),) if isinstance(batch, (int, np.integer)) else tuple(int(b) for b in batch)
        if any(b < 1 for b in self.lead):
            raise ValueError(f"{type(self).__name__}: batch {batch!r} must be positive")
        self.n = int(math.prod(self.lead))
        self.in_dim = in_dim
        p = next(vae.parameters())
        self.device = torch.device(device) if device is not None else p.device
        self.dtype = dtype if dtype is not None else p.dtype
        self.reset()

    def reset(self) -> None:
        """Back to the start of a sequence (zero state)."""
        self._state = self.stack.init_state(self.n, self.device, self.dtype)
        self.steps = 0

    def _run(self, x: torch.Tensor, multiple: int) -> torch.Tensor:
        name = type(self).__name__
        if x.shape[:-2] != self.lead or x.shape[-1] != self.in_dim:
            raise ValueError(f"{name}.push: expected [{', '.join(map(str, self.lead))}, n, {self.in_dim}], "
                             f"got {tuple(x.shape)}")
        n = x.shape[-2]
        if n == 0 or n % multiple:
            raise ValueError(f"{name}.push: chunk of {n} steps; it must be a positive multiple of {multiple}")
        h = x.to(self.device, self.dtype).reshape(self.n, n, self.in_dim).transpose(1, 2)
        y = self.stack.stream(h, self._state)
        self._state = {k: v.detach() for k, v in self._state.items()}
        self.steps += n
        return y.transpose(1, 2)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Copy of the streaming state: one `[N, C, kernel - stride]` tensor per causal conv, plus
        `steps` (int64 scalar, how many input steps were pushed). Feed it to `load_state_dict`."""
        out = {k: v.clone() for k, v in self._state.items()}
        out["steps"] = torch.tensor(self.steps, dtype=torch.int64)
        return out

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Resume from `state_dict()`; raises ValueError naming the bad key."""
        name = type(self).__name__
        expected = set(self._state) | {"steps"}
        if set(state) != expected:
            missing, extra = sorted(expected - set(state)), sorted(set(state) - expected)
            raise ValueError(f"{name}.load_state_dict: missing keys {missing}, unexpected keys {extra}")
        new = {}
        for k, ref in self._state.items():
            v = torch.as_tensor(state[k])
            if tuple(v.shape) != tuple(ref.shape):
                raise ValueError(f"{name}.load_state_dict: {k!r} has shape {tuple(v.shape)}, "
                                 f"expected {tuple(ref.shape)}")
            new[k] = v.to(self.device, self.dtype).clone()
        self._state = new
        self.steps = int(torch.as_tensor(state["steps"]).item())

    def state_numel(self) -> int:
        """Number of numbers held in the state (constant: it never grows with the sequence)."""
        return sum(v.numel() for v in self._state.values())


class StreamingDecoder(_Streamer):
    """Decode latents block by block: `frames = dec.push(z [*batch, n, d_z])` -> `[*batch, 4 n, D]`.

    Keeps only the last `kernel - 1` inputs of every decoder convolution (a bounded state), and gives
    the same frames as `TemporalVAE.decode` of all latents pushed so far (up to float rounding:
    <= 1e-6 in fp32). The state is detached: streaming is for inference. `state_dict()` /
    `load_state_dict()` save and restore it so a rollout can resume decoding.
    """

    def __init__(self, vae: TemporalVAE, batch=1, device=None, dtype=None):
        super().__init__(vae, vae.decoder, batch, vae.latent_dim, device, dtype)

    def reset(self) -> None:
        super().reset()
        if self.vae.config.rigid_latents:   # the bone lengths summed so far (TemporalVAE.rigid_bones)
            self._state["rigid_lengths_sum"] = torch.zeros(self.n, 21, device=self.device, dtype=self.dtype)

    def push(self, z: torch.Tensor) -> torch.Tensor:
        first = self.steps
        y = self._run(z, 1)
        if self.vae.config.rigid_latents:
            y, s = self.vae.rigid_bones(y, self._state["rigid_lengths_sum"], first)
            self._state["rigid_lengths_sum"] = s.detach()
        return y.reshape(*self.lead, -1, self.vae.in_dim)

    @property
    def frames_out(self) -> int:
        return self.steps * FRAMES_PER_LATENT


class StreamingEncoder(_Streamer):
    """Encode frames chunk by chunk: `mu, logvar = enc.push(x [*batch, 4 m, D])`, each `[*batch, m, d_z]`.

    Equal to `TemporalVAE.encode` of all frames pushed so far (the encoder is causal). Chunks must be
    a multiple of 4 frames.
    """

    def __init__(self, vae: TemporalVAE, batch=1, device=None, dtype=None):
        super().__init__(vae, vae.encoder, batch, vae.in_dim, device, dtype)

    def push(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        y = self._run(x, FRAMES_PER_LATENT)
        mu, logvar = y.chunk(2, dim=-1)
        dz = self.vae.latent_dim
        return (mu.reshape(*self.lead, -1, dz),
                logvar.clamp(LOGVAR_MIN, LOGVAR_MAX).reshape(*self.lead, -1, dz))
