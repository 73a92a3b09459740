"""build_mask against an independent, element-by-element transcription of supplement A.4."""
import itertools

import pytest
import torch

from intercmdm_core.model.masks import MASK_KINDS, build_mask


def reference_allowed(kind, nb, bs, delta, reactor, one_way, pi, bi, ti, pj, bj, tj):
    """Literal A.4, 1-based (p, b, t) indices."""
    tau_i, tau_j = (bi - 1) * bs + ti, (bj - 1) * bs + tj
    causal = bj <= bi
    if kind == "simultaneous":
        return causal
    if kind == "independent":
        return pi == pj and causal
    if kind == "leader_follower":
        if pi == pj:
            return causal
        if pi == 1:           # the leader never attends to the follower
            return False
        return max(1, tau_i - delta + 1) <= tau_j <= min(nb * bs, tau_i + delta - 1)
    # reactive
    r, o = reactor, 3 - reactor
    if pi == r and pj == o:
        return True           # reactor sees the whole observed stream
    if pi == r and pj == r:
        return causal
    if pi == o and pj == o:
        return True           # observed: full self-attention
    return (not one_way) and causal  # observed -> reactor


def reference_mask(kind, nb, bs, delta=None, reactor=2, one_way=False):
    tokens = [(p, b, t) for p in (1, 2) for b in range(1, nb + 1) for t in range(1, bs + 1)]
    n = len(tokens)
    m = torch.zeros(n, n, dtype=torch.bool)
    for i, (pi, bi, ti) in enumerate(tokens):
        for j, (pj, bj, tj) in enumerate(tokens):
            m[i, j] = reference_allowed(kind, nb, bs, delta, reactor, one_way, pi, bi, ti, pj, bj, tj)
    return m


CASES = []
for nb, bs in [(1, 1), (1, 3), (2, 3), (4, 3), (5, 1), (3, 5), (6, 2)]:
    n = nb * bs
    CASES.append(("simultaneous", nb, bs, None, 2, False))
    CASES.append(("independent", nb, bs, None, 2, False))
    for reactor, one_way in itertools.product((1, 2), (False, True)):
        CASES.append(("reactive", nb, bs, None, reactor, one_way))
    for delta in sorted({1, 2, 3, max(1, n // 2), n, n + 7}):   # delta larger than the sequence included
        CASES.append(("leader_follower", nb, bs, delta, 2, False))


@pytest.mark.parametrize("kind,nb,bs,delta,reactor,one_way", CASES)
def test_build_mask_equals_a4(kind, nb, bs, delta, reactor, one_way):
    got = build_mask(kind, nb, bs, delta=delta, reactor=reactor, one_way=one_way)
    want = reference_mask(kind, nb, bs, delta, reactor, one_way)
    assert got.dtype == torch.bool and got.shape == (2 * nb * bs, 2 * nb * bs)
    assert torch.equal(got, want)


def test_masks_differ_from_each_other():
    ms = {k: build_mask(k, 4, 3, delta=4) for k in MASK_KINDS}
    for a, b in itertools.combinations(MASK_KINDS, 2):
        assert not torch.equal(ms[a], ms[b]), (a, b)


def test_every_token_attends_to_itself():
    for k in MASK_KINDS:
        m = build_mask(k, 3, 3, delta=2, reactor=1, one_way=True)
        assert bool(m.diagonal().all())


@pytest.mark.parametrize("kwargs,word", [
    (dict(kind="sideways", num_blocks=2), "kind"),
    (dict(kind="leader_follower", num_blocks=2), "delta"),
    (dict(kind="leader_follower", num_blocks=2, delta=0), "delta"),
    (dict(kind="leader_follower", num_blocks=2, delta=-3), "delta"),
    (dict(kind="reactive", num_blocks=2, reactor=3), "reactor"),
    (dict(kind="reactive", num_blocks=2, reactor=0), "reactor"),
    (dict(kind="simultaneous", num_blocks=0), "num_blocks"),
    (dict(kind="simultaneous", num_blocks=2, block_size=0), "block_size"),
])
def test_bad_arguments_name_the_argument(kwargs, word):
    kind = kwargs.pop("kind")
    nb = kwargs.pop("num_blocks")
    with pytest.raises(ValueError, match=word):
        build_mask(kind, nb, **kwargs)


def test_first_block_is_causal_where_nothing_above_reaches_it():
    """The first block alone (sampler.first_alone_applies) is exact where the block graph's closure from
    a segment's first block stays at or below it: simultaneous, independent, and leader-follower with
    delta 1 (the follower sees only the leader's same token); not where a stream attends ahead."""
    from intercmdm_core.model.masks import block_graph, block_reach, first_block_is_causal
    assert first_block_is_causal("simultaneous") and first_block_is_causal("independent")
    assert first_block_is_causal("leader_follower", delta=1)
    for delta in (2, 3, 4, 12, 30):
        assert not first_block_is_causal("leader_follower", delta=delta)
    for reactor in (1, 2):
        for one_way in (False, True):
            assert not first_block_is_causal("reactive", reactor=reactor, one_way=one_way)
    # the closure itself: a chain 0 <- 1 <- 2 reaches 2 -> 0 in two hops, not in one
    adj = torch.tensor([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=torch.bool)
    assert not block_reach(adj, 1)[2, 0] and block_reach(adj, 2)[2, 0] and block_reach(adj, 1)[2, 1]
    g = block_graph(build_mask("independent", 2, 3), 2, 3)
    assert g.tolist() == [[True, False, False, False], [True, True, False, False],
                          [False, False, True, False], [False, False, True, True]]
