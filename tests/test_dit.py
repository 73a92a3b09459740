"""DS-Causal-DiT: shapes, parameter count, and information flow through the whole network.

The weights are re-randomised (including the zero-initialised AdaLN gates and the output head) so a
closed gate cannot hide a leak. Inputs are perturbed block by block and outputs compared with a
tolerance of 1e-6 (float64); every "must not change" check is paired with a "does change" check.
"""
import math

import pytest
import torch

from intercmdm_core.config import DiTConfig
from intercmdm_core.model.dit import DSCausalDiT
from intercmdm_core.model.masks import build_mask

NB, BS = 5, 3
T = NB * BS
TOL = 1e-6


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    cfg = DiTConfig(latent_dim=8, hidden=32, layers=3, heads=2, block_size=BS, text_dim=12, freq_dim=16)
    m = DSCausalDiT(cfg).double().eval()
    with torch.no_grad():
        for p in m.parameters():
            p.copy_(torch.randn_like(p) * (1.0 / math.sqrt(max(1, p.shape[-1]))) + 0.05)
    return m


@pytest.fixture(scope="module")
def inputs():
    g = torch.Generator().manual_seed(1)
    z = torch.randn(1, 2, T, 8, generator=g, dtype=torch.float64)
    k = torch.rand(1, NB, generator=g, dtype=torch.float64)
    text = torch.randn(1, 6, 12, generator=g, dtype=torch.float64)
    tm = torch.tensor([[True, True, True, True, False, False]])
    return z, k, text, tm


def run(model, inputs, mask, z=None):
    z0, k, text, tm = inputs
    with torch.no_grad():
        return model(z0 if z is None else z, k, text, tm, mask)


def perturb(z, person, block):
    z = z.clone()
    z[0, person, block * BS:(block + 1) * BS] += 1.0
    return z


def changed(a, b, person, blocks):
    sl = torch.cat([a[0, person, bl * BS:(bl + 1) * BS] - b[0, person, bl * BS:(bl + 1) * BS] for bl in blocks])
    return float(sl.abs().max()) > TOL


def test_base_parameter_count():
    n = DSCausalDiT(DiTConfig.base()).num_parameters()
    assert abs(n - 76.54e6) / 76.54e6 < 0.05, n


def test_shapes_and_validation(model, inputs):
    out = run(model, inputs, build_mask("simultaneous", NB, BS))
    assert out.shape == (1, 2, T, 8)
    with pytest.raises(ValueError, match="attn_mask"):
        run(model, inputs, build_mask("simultaneous", NB - 1, BS))
    z, k, text, tm = inputs
    with pytest.raises(ValueError, match="k"):
        model(z, k[:, :-1], text, tm, build_mask("simultaneous", NB, BS))


def test_all_text_dropped_is_finite(model, inputs):
    z, k, text, tm = inputs
    with torch.no_grad():
        out = model(z, k, text, torch.zeros_like(tm), build_mask("simultaneous", NB, BS))
    assert torch.isfinite(out).all()


def test_text_padding_is_ignored(model, inputs):
    z, k, text, tm = inputs
    m = build_mask("simultaneous", NB, BS)
    t2 = text.clone()
    t2[0, 4:] += 5.0            # padded tokens
    t3 = text.clone()
    t3[0, 1] += 5.0             # a real token
    with torch.no_grad():
        a, b, c = model(z, k, text, tm, m), model(z, k, t2, tm, m), model(z, k, t3, tm, m)
    assert float((a - b).abs().max()) <= TOL
    assert float((a - c).abs().max()) > TOL


@pytest.mark.parametrize("kind", ["simultaneous", "independent"])
def test_block_causal_through_all_layers(model, inputs, kind):
    mask = build_mask(kind, NB, BS)
    base = run(model, inputs, mask)
    for b in range(NB - 1):
        for person in (0, 1):
            for later in range(b + 1, NB):
                out = run(model, inputs, mask, perturb(inputs[0], person, later))
                assert not changed(out, base, 0, range(b + 1)) and not changed(out, base, 1, range(b + 1))
            # ... and the block itself does react to its own block
            out = run(model, inputs, mask, perturb(inputs[0], person, b))
            assert changed(out, base, person, [b])


def test_simultaneous_crosses_people(model, inputs):
    mask = build_mask("simultaneous", NB, BS)
    base = run(model, inputs, mask)
    out = run(model, inputs, mask, perturb(inputs[0], 1, 0))
    assert changed(out, base, 0, [0])


def test_independent_people_never_meet(model, inputs):
    mask = build_mask("independent", NB, BS)
    base = run(model, inputs, mask)
    for src, dst in ((1, 0), (0, 1)):
        z = inputs[0].clone()
        z[0, src] += torch.randn_like(z[0, src])
        out = run(model, inputs, mask, z)
        assert not changed(out, base, dst, range(NB))
        assert changed(out, base, src, range(NB))


@pytest.mark.parametrize("delta", [1, 2, 4, 7, 40])
def test_leader_follower_flow(model, inputs, delta):
    mask = build_mask("leader_follower", NB, BS, delta=delta)
    base = run(model, inputs, mask)
    # the leader never changes with the follower
    z = inputs[0].clone()
    z[0, 1] += torch.randn_like(z[0, 1])
    out = run(model, inputs, mask, z)
    assert not changed(out, base, 0, range(NB))
    assert changed(out, base, 1, range(NB))
    # the leader is block-causal
    for b in range(NB - 1):
        out = run(model, inputs, mask, perturb(inputs[0], 0, b + 1))
        assert not changed(out, base, 0, range(b + 1))
    # follower block b (1-based bb) sees leader tokens up to the end of the leader block holding
    # index bb*B + delta - 1 (1-based), and nothing beyond
    for b in range(NB):
        bb = b + 1
        limit = min(NB, math.ceil((bb * BS + delta - 1) / BS)) - 1      # 0-based leader block
        for lb in range(NB):
            out = run(model, inputs, mask, perturb(inputs[0], 0, lb))
            assert changed(out, base, 1, [b]) == (lb <= limit), (delta, b, lb, limit)


@pytest.mark.parametrize("reactor", [1, 2])
def test_reactive_reactor_sees_observed_future(model, inputs, reactor):
    r, o = reactor - 1, 2 - reactor
    mask = build_mask("reactive", NB, BS, reactor=reactor)
    base = run(model, inputs, mask)
    out = run(model, inputs, mask, perturb(inputs[0], o, NB - 1))
    assert changed(out, base, r, [0])


def test_default_reactive_future_of_reactor_reaches_its_past(model, inputs):
    """SPEC section 1: under the default (cross-stream) reactive mask, the reactor's block b' feeds the
    observed tokens of blocks >= b', and the reactor attends to all observed tokens: two layers carry
    the reactor's future into its own past. So its observed hidden states cannot be cached as fixed."""
    mask = build_mask("reactive", NB, BS, reactor=2)
    base = run(model, inputs, mask)
    out = run(model, inputs, mask, perturb(inputs[0], 1, NB - 1))
    assert changed(out, base, 1, [0])          # reactor block 0 moved with reactor block NB-1
    assert changed(out, base, 0, [NB - 1])     # observed moved with the reactor


@pytest.mark.parametrize("reactor", [1, 2])
def test_one_way_reactive_is_causal_for_the_reactor(model, inputs, reactor):
    r, o = reactor - 1, 2 - reactor
    mask = build_mask("reactive", NB, BS, reactor=reactor, one_way=True)
    base = run(model, inputs, mask)
    for b in range(NB - 1):
        for later in range(b + 1, NB):
            out = run(model, inputs, mask, perturb(inputs[0], r, later))
            assert not changed(out, base, r, range(b + 1))
    z = inputs[0].clone()
    z[0, r] += torch.randn_like(z[0, r])
    out = run(model, inputs, mask, z)
    assert not changed(out, base, o, range(NB))        # observed never changes with the reactor
    out = run(model, inputs, mask, perturb(inputs[0], o, NB - 1))
    assert changed(out, base, r, [0])                  # but the reactor sees the observed future


def test_caption_per_person(model, inputs):
    """text [b, 2, L, d]: person p cross-attends to its own caption only. Under the independent mask
    person 1's output does not move when only person 2's caption changes, and does when its own does;
    two equal per-person captions give exactly the shared-caption output."""
    z, k, text, tm = inputs
    mask = build_mask("independent", NB, BS)
    shared = model(z, k, text, tm, mask)
    both = torch.stack([text, text], dim=1)
    bmask = torch.stack([tm, tm], dim=1)
    assert torch.allclose(model(z, k, both, bmask, mask), shared, atol=TOL, rtol=0)
    other = both.clone()
    other[:, 1] = torch.randn_like(other[:, 1])
    out2 = model(z, k, other, bmask, mask)
    assert torch.allclose(out2[:, 0], shared[:, 0], atol=TOL, rtol=0)
    assert (out2[:, 1] - shared[:, 1]).abs().max() > 1e-3
    own = both.clone()
    own[:, 0] = torch.randn_like(own[:, 0])
    out1 = model(z, k, own, bmask, mask)
    assert (out1[:, 0] - shared[:, 0]).abs().max() > 1e-3
    assert torch.allclose(out1[:, 1], shared[:, 1], atol=TOL, rtol=0)
    with pytest.raises(ValueError, match="text_mask"):
        model(z, k, both, tm, mask)
