"""Block-wise flow-matching objective: noising, mask sampling frequencies, swaps and CFG dropout."""
import collections

import pytest
import torch

from intercmdm_core.config import DiTConfig, TrainConfig
from intercmdm_core.model.dit import DSCausalDiT
from intercmdm_core.sampling.flow import blockwise_fm_loss, noise_blocks, sample_mask_choice


def test_noise_blocks_per_block_levels_shared_by_both_people():
    z0 = torch.randn(1, 2, 6, 4)
    eps = torch.randn(1, 2, 6, 4)
    lv = torch.tensor([[0.0, 1.0]])
    zt, v = noise_blocks(z0, lv, 3, eps)
    assert torch.equal(zt[:, :, :3], z0[:, :, :3])          # level 0: clean
    assert torch.equal(zt[:, :, 3:], eps[:, :, 3:])         # level 1: pure noise, both people
    assert torch.equal(v, eps - z0)


def test_mask_frequencies_reactor_and_delta():
    g = torch.Generator().manual_seed(0)
    cfg = TrainConfig()
    draws = [sample_mask_choice(g, cfg) for _ in range(6000)]
    freq = collections.Counter(d.kind for d in draws)
    for kind, p in zip(("simultaneous", "reactive", "leader_follower", "independent"), cfg.mask_probs):
        assert abs(freq[kind] / len(draws) - p) < 0.025, (kind, freq[kind])
    reactors = collections.Counter(d.reactor for d in draws if d.kind == "reactive")
    assert set(reactors) == {1, 2} and abs(reactors[1] / sum(reactors.values()) - 0.5) < 0.06
    deltas = [d.delta for d in draws if d.kind == "leader_follower"]
    assert min(deltas) == 10 and max(deltas) == 30
    assert all(d.delta is None for d in draws if d.kind != "leader_follower")
    narrow = TrainConfig(delta_min=2, delta_max=3)
    assert {sample_mask_choice(g, narrow, "leader_follower").delta for _ in range(50)} == {2, 3}
    assert all(sample_mask_choice(g, cfg, "independent").kind == "independent" for _ in range(20))


def _model():
    torch.manual_seed(0)
    return DSCausalDiT(DiTConfig.tiny())


def test_loss_runs_and_records_what_was_drawn():
    m = _model()
    g = torch.Generator().manual_seed(3)
    z0 = torch.randn(8, 2, 12, 16)
    text, tm = torch.randn(8, 4, 16), torch.ones(8, 4, dtype=torch.bool)
    loss, info = blockwise_fm_loss(m, z0, text, tm, g, TrainConfig(), cond_dropout=0.5, return_info=True)
    assert loss.ndim == 0 and torch.isfinite(loss)
    assert info["levels"].shape == (8, 4)
    assert 0 < int(info["dropped"].sum()) < 8 and 0 < int(info["swap"].sum()) < 8
    loss.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in m.parameters())


def test_swap_exchanges_the_people():
    """With every example swapped and the model seeing z_t, the target becomes the flipped one."""
    seen = {}

    class Probe(torch.nn.Module):
        cfg = DiTConfig.tiny()

        def forward(self, z, k, text, tm, mask):
            seen["z"] = z
            return torch.zeros_like(z)

    z0 = torch.zeros(2, 2, 3, 16)
    z0[:, 0] = 1.0
    train = TrainConfig(swap_prob=1.0)
    g = torch.Generator().manual_seed(0)
    blockwise_fm_loss(Probe(), z0, torch.zeros(2, 1, 16), torch.ones(2, 1, dtype=torch.bool), g, train,
                      cond_dropout=0.0)
    # person 2's stream now carries what was person 1's: its noised values are pulled towards 1
    assert float(seen["z"][:, 1].mean()) > float(seen["z"][:, 0].mean())


def test_swap_uses_the_given_swapped_pair():
    """z0_swapped (train.canonical_side): a drawn swap takes the given pair instead of z0.flip(1)."""
    m = _model()
    z0, other = torch.randn(4, 2, 6, 16), torch.randn(4, 2, 6, 16)
    text, tm = torch.randn(4, 4, 16), torch.ones(4, 4, dtype=torch.bool)
    for p, want in ((1.0, other), (0.0, z0)):
        g = torch.Generator().manual_seed(0)
        _, info = blockwise_fm_loss(m, z0, text, tm, g, TrainConfig(swap_prob=p), cond_dropout=0.0,
                                    return_info=True, z0_swapped=other)
        assert torch.equal(info["z0"], want)
    with pytest.raises(ValueError, match="z0_swapped"):
        blockwise_fm_loss(m, z0, text, tm, torch.Generator().manual_seed(0), TrainConfig(), cond_dropout=0.0,
                          z0_swapped=other[:, :, :3])


def test_padding_tokens_do_not_count():
    m = _model()
    z0 = torch.randn(2, 2, 6, 16)
    text, tm = torch.randn(2, 3, 16), torch.ones(2, 3, dtype=torch.bool)
    keep = torch.tensor([[True] * 3 + [False] * 3] * 2)
    g1, g2 = torch.Generator().manual_seed(9), torch.Generator().manual_seed(9)
    a = blockwise_fm_loss(m, z0, text, tm, g1, TrainConfig(), cond_dropout=0.0, token_mask=keep)
    b = blockwise_fm_loss(m, z0, text, tm, g2, TrainConfig(), cond_dropout=0.0)
    assert not torch.isclose(a, b)


def test_rejects_partial_blocks():
    with pytest.raises(ValueError, match="block size"):
        blockwise_fm_loss(_model(), torch.randn(1, 2, 7, 16), torch.randn(1, 2, 16),
                          torch.ones(1, 2, dtype=torch.bool), torch.Generator(), TrainConfig(), cond_dropout=0.0)


class _TextProbe(torch.nn.Module):
    """Records what the loss feeds the model."""
    cfg = DiTConfig.tiny()

    def __init__(self):
        super().__init__()
        self.seen = {}

    def forward(self, z, k, text, tm, mask):
        self.seen.update(z=z, text=text, tm=tm, mask=mask)
        return torch.zeros_like(z)


def test_per_person_captions_swap_with_the_people_and_drop_together():
    z0 = torch.zeros(4, 2, 3, 16)
    z0[:, 0] = 1.0
    text = torch.stack([torch.full((4, 2, 16), 1.0), torch.full((4, 2, 16), 2.0)], dim=1)   # [b, 2, L, d]
    tm = torch.ones(4, 2, 2, dtype=torch.bool)
    probe = _TextProbe()
    blockwise_fm_loss(probe, z0, text, tm, torch.Generator().manual_seed(0), TrainConfig(swap_prob=1.0),
                      cond_dropout=0.0)
    assert bool((probe.seen["text"][:, 0] == 2.0).all()) and bool((probe.seen["text"][:, 1] == 1.0).all())
    probe = _TextProbe()
    blockwise_fm_loss(probe, z0, text, tm, torch.Generator().manual_seed(0), TrainConfig(swap_prob=0.0),
                      cond_dropout=1.0)
    assert probe.seen["tm"].shape == (4, 2, 2) and not bool(probe.seen["tm"].any())


def test_ordered_examples_keep_their_leader_under_leader_follower():
    """An example flagged `ordered` (salsa's lead as person 1) is never swapped when the
    leader-follower mask is drawn, and is swapped as usual under the other masks."""
    z0 = torch.zeros(2, 2, 3, 16)
    z0[:, 0] = 1.0
    text, tm = torch.zeros(2, 1, 16), torch.ones(2, 1, dtype=torch.bool)
    ordered = torch.tensor([True, False])
    for kind, expect_first in (("leader_follower", [True, False]), ("simultaneous", [False, False])):
        train = TrainConfig(swap_prob=1.0, mask_probs=tuple(float(k == kind) for k in
                                                            ("simultaneous", "reactive", "leader_follower",
                                                             "independent")))
        probe = _TextProbe()
        _, info = blockwise_fm_loss(probe, z0, text, tm, torch.Generator().manual_seed(0), train,
                                    cond_dropout=0.0, ordered=ordered, return_info=True)
        assert info["mask"].kind == kind
        # person 1 kept its stream where the values are pulled towards 1 in stream 0
        first = [bool(probe.seen["z"][i, 0].mean() > probe.seen["z"][i, 1].mean()) for i in range(2)]
        assert first == expect_first, kind
