"""The VAE basis experiment (`bench/vae_basis/basis_ab.py`): each basis gives the positions back exactly,
and the ones that should not need the take's start from outside do not."""
import pytest
import torch


@pytest.mark.parametrize("basis,dim", [("absolute", 262), ("trajectory", 262), ("hybrid", 264)])
def test_every_basis_gives_the_positions_back(bench_script, basis, dim):
    m = bench_script("vae_basis/basis_ab.py")
    gen = torch.Generator().manual_seed(0)
    f = torch.randn(3, 20, 262, generator=gen, dtype=torch.float64)
    g, start = m.to_basis(f, basis)
    assert g.shape == (3, 20, dim)
    back = m.from_basis(g, start, basis)
    assert torch.allclose(back, f[..., :66].reshape(3, 20, 22, 3), atol=1e-12)
    if basis == "trajectory":      # the ground steps start at 0: the start comes from outside
        assert torch.equal(g[:, 0, 1:3], torch.zeros(3, 2, dtype=f.dtype))
        assert not torch.allclose(m.from_basis(g, start + 1.0, basis), back)
    else:                          # nothing from outside
        assert torch.allclose(m.from_basis(g, start + 1.0, basis), back)
    if basis != "absolute":        # joints 1..21 relative to the root
        pos = f[..., :66].reshape(3, 20, 22, 3)
        assert torch.allclose(g[..., 3:66].reshape(3, 20, 21, 3), pos[:, :, 1:] - pos[:, :, :1])
