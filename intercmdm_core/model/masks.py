"""The four multi-task block attention masks of supplement A.4.

Tokens are (p, b, t): person p in {1, 2}, block b in {1..N_B}, position t in {1..B}; the within-stream
index is tau(b, t) = (b - 1) B + t. The concatenated sequence holds person 1's N_B*B tokens first, then
person 2's. Masks are boolean, True = may attend (the convention of `scaled_dot_product_attention`).

- block-causal self-attention (b_j <= b_i) in every stream unless stated otherwise, full inside a block;
- simultaneous: every token may attend to every token of either person with b_j <= b_i;
- reactive (reactor r, observed o = 3 - r): the reactor attends to all observed tokens and to its own
  with b_j <= b_i; the observed stream has full self-attention; observed -> reactor is block-causal
  (default) or disabled (`one_way=True`, Reactive*);
- leader_follower (person 1 leads): both self-attentions block-causal, the leader never attends to the
  follower, follower token tau_i may attend to leader token tau_j iff
  max(1, tau_i - delta + 1) <= tau_j <= min(N_B B, tau_i + delta - 1);
- independent: no cross-stream attention.
"""
from __future__ import annotations

import torch

MASK_KINDS = ("simultaneous", "reactive", "leader_follower", "independent")


def validate_mask_args(kind: str, *, delta=None, reactor=2) -> None:
    """Raise ValueError, naming the argument, for anything `build_mask` cannot build."""
    if kind not in MASK_KINDS:
        raise ValueError(f"kind: unknown mask kind {kind!r}; choose one of {', '.join(MASK_KINDS)}")
    if kind == "leader_follower":
        if delta is None:
            raise ValueError("delta: leader_follower needs delta (the window, in latent tokens)")
        if isinstance(delta, bool) or not isinstance(delta, int) or delta < 1:
            raise ValueError(f"delta: must be an integer >= 1, got {delta!r}")
    elif delta is not None and (isinstance(delta, bool) or not isinstance(delta, int) or delta < 1):
        raise ValueError(f"delta: must be an integer >= 1, got {delta!r}")
    if reactor not in (1, 2) or isinstance(reactor, bool):
        raise ValueError(f"reactor: must be 1 or 2, got {reactor!r}")


def build_mask(kind: str, num_blocks: int, block_size: int = 3, *, delta: int | None = None,
               reactor: int = 2, one_way: bool = False, device=None) -> torch.Tensor:
    """Boolean attention mask [2*N_B*B, 2*N_B*B] for `kind` (True = may attend), person 1 first."""
    validate_mask_args(kind, delta=delta, reactor=reactor)
    if isinstance(num_blocks, bool) or not isinstance(num_blocks, int) or num_blocks < 1:
        raise ValueError(f"num_blocks: must be an integer >= 1, got {num_blocks!r}")
    if isinstance(block_size, bool) or not isinstance(block_size, int) or block_size < 1:
        raise ValueError(f"block_size: must be an integer >= 1, got {block_size!r}")
    n = num_blocks * block_size
    block = torch.arange(n, device=device) // block_size
    causal = block[None, :] <= block[:, None]                 # [query, key]: b_j <= b_i
    full = torch.ones(n, n, dtype=torch.bool, device=device)
    none = torch.zeros(n, n, dtype=torch.bool, device=device)

    # quadrants: q11 (1 -> 1), q12 (person 1 queries, person 2 keys), q21, q22
    if kind == "simultaneous":
        q11, q12, q21, q22 = causal, causal, causal, causal
    elif kind == "independent":
        q11, q12, q21, q22 = causal, none, none, causal
    elif kind == "leader_follower":
        tau = torch.arange(n, device=device)
        lo = torch.clamp(tau - delta + 1, min=0)
        hi = torch.clamp(tau + delta - 1, max=n - 1)
        window = (tau[None, :] >= lo[:, None]) & (tau[None, :] <= hi[:, None])
        q11, q12, q21, q22 = causal, none, window, causal
    else:  # reactive
        obs_to_reactor = none if one_way else causal
        if reactor == 2:
            q11, q12, q21, q22 = full, obs_to_reactor, full, causal
        else:
            q11, q12, q21, q22 = causal, full, obs_to_reactor, full
    top = torch.cat([q11, q12], dim=1)
    bottom = torch.cat([q21, q22], dim=1)
    return torch.cat([top, bottom], dim=0)



def block_graph(mask: torch.Tensor, num_blocks: int, block_size: int) -> torch.Tensor:
    """The mask at block level: [2N, 2N] bool, node p * N + b (person-major), True where some token of
    the query block may attend to some token of the key block."""
    n = num_blocks
    return mask.view(2, n, block_size, 2, n, block_size).any(dim=5).any(dim=2).reshape(2 * n, 2 * n)


def block_reach(adj: torch.Tensor, hops: int) -> torch.Tensor:
    """What each node of a block graph depends on through at most `hops` attention layers (itself
    included): the reflexive closure of `adj` in `hops` steps, [M, M] bool."""
    eye = torch.eye(adj.shape[0], dtype=torch.bool)
    r = eye | adj if hops >= 1 else eye
    a = adj.float()
    for _ in range(max(0, hops - 1)):
        nxt = r | ((r.float() @ a) > 0)
        if torch.equal(nxt, r):
            break
        r = nxt
    return r


def first_block_is_causal(kind: str, block_size: int = 3, *, delta: int | None = None, reactor: int = 2,
                          one_way: bool = False) -> bool:
    """Whether a segment's first block (both people) depends, through any number of layers, on
    nothing but itself and the blocks below it: then its whole denoising trajectory can be run before
    any later block's (`sampler.sample_segment(first_alone=True)`). True for the simultaneous and
    independent masks; false where a stream attends ahead (leader-follower with delta > 1, reactive).
    Decided on a view of one context block, the first block, and enough blocks above it for the
    leader-follower window to show."""
    validate_mask_args(kind, delta=delta, reactor=reactor)
    ahead = -(-int(delta or 0) // block_size)
    nv = 3 + ahead
    reach = block_reach(block_graph(build_mask(kind, nv, block_size, delta=delta, reactor=reactor,
                                               one_way=one_way), nv, block_size), 2 * nv)
    rows = [1, nv + 1]
    later = [p * nv + b for p in range(2) for b in range(2, nv)]
    return not bool(reach[rows][:, later].any())
