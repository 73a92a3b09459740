"""Causal temporal motion VAE: shapes, causality, streaming == full decode, training, normaliser."""
import math

import numpy as np
import pytest
import torch

from intercmdm_core.config import FEATURE_DIM, VAEConfig
from intercmdm_core.model.vae import (CausalConv1d, FeatureNormalizer, StreamingDecoder, TemporalVAE,
                                pad_to_multiple)

torch.set_num_threads(1)


def _randomized(seed=0, dtype=torch.float64, config=None):
    """Tiny VAE whose every weight and bias is redrawn (nothing zero, nothing hidden)."""
    torch.manual_seed(seed)
    vae = TemporalVAE(config or VAEConfig.tiny()).to(dtype).eval()
    with torch.no_grad():
        for name, p in vae.named_parameters():
            if p.dim() > 1:
                fan_in = p.shape[1] * p.shape[2]
                p.normal_(0.0, 1.2 / math.sqrt(fan_in))
            else:
                p.normal_(0.0, 0.2)
            assert (p != 0).all(), name
    return vae


# ---------------------------------------------------------------------------------------------- shapes

def test_shapes_and_leading_dims():
    vae = _randomized(dtype=torch.float32)
    x = torch.randn(3, 2, 20, FEATURE_DIM)
    mu, logvar = vae.encode(x)
    assert mu.shape == logvar.shape == (3, 2, 5, 16)
    recon, mu2, _ = vae(x)
    assert recon.shape == x.shape and torch.equal(mu, mu2)      # eval mode: z = mu
    assert vae.decode(torch.randn(4, 7, 16)).shape == (4, 28, FEATURE_DIM)
    # the person axis is only a batch axis
    torch.testing.assert_close(vae.encode(x[:, 1])[0], mu[:, 1])


def test_bad_lengths_and_padding_helper():
    vae = _randomized(dtype=torch.float32)
    with pytest.raises(ValueError, match="multiple of 4"):
        vae.encode(torch.randn(1, 10, FEATURE_DIM))
    with pytest.raises(ValueError, match="encode"):
        vae.encode(torch.randn(1, 8, 5))
    with pytest.raises(ValueError, match="decode"):
        vae.decode(torch.randn(1, 2, 3))
    x = torch.randn(2, 10, FEATURE_DIM)
    xp, t = pad_to_multiple(x)
    assert t == 10 and xp.shape == (2, 12, FEATURE_DIM)
    assert torch.equal(xp[:, :10], x) and torch.equal(xp[:, 10], x[:, 9]) and torch.equal(xp[:, 11], x[:, 9])
    assert vae.encode(xp)[0].shape == (2, 3, 16)
    assert pad_to_multiple(xp)[0].shape == xp.shape               # already a multiple: unchanged


def test_causal_conv_never_looks_ahead_and_sees_its_window():
    torch.manual_seed(0)
    for stride in (1, 2):
        conv = CausalConv1d(3, 4, 3, stride=stride).double()
        x = torch.randn(1, 3, 12, dtype=torch.float64)
        y = conv(x)
        assert y.shape[-1] == 12 // stride
        for t in range(12):
            x2 = x.clone()
            x2[..., t] += 1.0
            d = (conv(x2) - y).abs().amax(1)[0]
            j = t // stride                                       # the output whose window holds t
            assert torch.all(d[:j] == 0), (stride, t)
            assert d[j] > 1e-6, (stride, t)


def test_parameter_counts():
    base = TemporalVAE(VAEConfig.base()).num_parameters()
    demo = TemporalVAE(VAEConfig.demo()).num_parameters()
    tiny = TemporalVAE(VAEConfig.tiny()).num_parameters()
    # 7 convs + 2 ResNet blocks (2 convs each) per side at width 512: 15.27M (the paper: 76.29M)
    assert 14e6 < base < 17e6
    assert demo * 4 < 12e6          # a few MB in fp32
    assert tiny < 200_000
    assert base > demo > tiny


# ------------------------------------------------------------------------------------------- causality

@pytest.mark.parametrize("seed", [0, 1])
def test_encoder_and_decoder_causality(seed):
    vae = _randomized(seed)
    g = torch.Generator().manual_seed(100 + seed)
    T = 32
    x = torch.randn(2, T, FEATURE_DIM, generator=g, dtype=torch.float64)
    with torch.no_grad():
        mu, logvar = vae.encode(x)
        rec = vae.decode(mu)
        for t in (0, 3, 5, 13, 18, 26, 31):
            x2 = x.clone()
            x2[:, t] += torch.randn(2, FEATURE_DIM, generator=g, dtype=torch.float64)
            mu2, logvar2 = vae.encode(x2)
            rec2 = vae.decode(mu2)
            w = t // 4                                            # latent step / window of frame t
            # no latent of an earlier window changes ...
            assert torch.allclose(mu2[:, :w], mu[:, :w], rtol=0, atol=1e-12), t
            assert torch.allclose(logvar2[:, :w], logvar[:, :w], rtol=0, atol=1e-12), t
            # ... nor any decoded frame of an earlier window
            assert torch.allclose(rec2[:, :4 * w], rec[:, :4 * w], rtol=0, atol=1e-12), t
            # but the own window's latent and frames do change (the test can fail)
            assert (mu2[:, w] - mu[:, w]).abs().max() > 1e-6, t
            assert (rec2[:, 4 * w:4 * w + 4] - rec[:, 4 * w:4 * w + 4]).abs().amax(-1).min() > 1e-9, t


def test_decoder_frame_depends_only_on_latents_up_to_its_window():
    vae = _randomized(3)
    g = torch.Generator().manual_seed(7)
    z = torch.randn(1, 8, 16, generator=g, dtype=torch.float64)
    with torch.no_grad():
        rec = vae.decode(z)
        for tau in range(8):
            z2 = z.clone()
            z2[:, tau] += 1.0
            d = (vae.decode(z2) - rec).abs().amax(-1)[0]         # [32]
            assert torch.all(d[:4 * tau] <= 1e-12), tau
            assert torch.all(d[4 * tau:4 * tau + 4] > 1e-9), tau


# ------------------------------------------------------------------------------------------- streaming

CHUNKS = [1, 2, 3, 1, 4, 1]                   # 12 latent steps in uneven blocks


def _stream_all(dec, z, chunks):
    out, i = [], 0
    for n in chunks:
        out.append(dec.push(z[..., i:i + n, :]))
        i += n
    return torch.cat(out, dim=-2)


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-6), (torch.float64, 1e-12)])
def test_streaming_decoder_equals_full_decode(dtype, tol):
    vae = _randomized(5, dtype=dtype)
    g = torch.Generator().manual_seed(11)
    z = torch.randn(2, 2, sum(CHUNKS), 16, generator=g).to(dtype)
    with torch.no_grad():
        full = vae.decode(z)
        dec = vae.streaming_decoder((2, 2))
        sizes = []
        out = []
        i = 0
        for n in CHUNKS:
            frames = dec.push(z[..., i:i + n, :])
            assert frames.shape == (2, 2, 4 * n, FEATURE_DIM)
            out.append(frames)
            sizes.append(dec.state_numel())
            i += n
        streamed = torch.cat(out, dim=-2)
    assert streamed.shape == full.shape
    assert (streamed - full).abs().max().item() <= tol
    assert len(set(sizes)) == 1                   # bounded state: it never grows
    assert dec.frames_out == 4 * sum(CHUNKS)
    # and the test can fail: latents pushed in another order give other frames
    with torch.no_grad():
        other = _stream_all(vae.streaming_decoder((2, 2)), z.flip(-2), CHUNKS)
    assert (other - full).abs().max() > 1e-3


def test_streaming_decoder_state_save_and_resume():
    vae = _randomized(6)
    z = torch.randn(3, 10, 16, dtype=torch.float64)
    with torch.no_grad():
        full = vae.decode(z)
        dec = vae.streaming_decoder(3)
        first = dec.push(z[:, :4])
        saved = dec.state_dict()
        assert all(torch.is_tensor(v) for v in saved.values())
        dec.push(z[:, 4:6] * 5.0)                 # the original streamer moves on with other latents
        resumed = StreamingDecoder(vae, 3)
        resumed.load_state_dict(saved)
        rest = resumed.push(z[:, 4:])
    assert (torch.cat([first, rest], 1) - full).abs().max() <= 1e-12
    assert resumed.frames_out == 40
    bad = dict(saved)
    key = next(k for k in bad if k != "steps")
    bad[key] = bad[key][:1]
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        resumed.load_state_dict(bad)
    with pytest.raises(ValueError, match="missing"):
        resumed.load_state_dict({"steps": saved["steps"]})
    with pytest.raises(ValueError, match="push"):
        resumed.push(torch.randn(2, 1, 16, dtype=torch.float64))     # wrong batch


def test_streaming_encoder_equals_full_encode():
    vae = _randomized(8)
    x = torch.randn(2, 24, FEATURE_DIM, dtype=torch.float64)
    with torch.no_grad():
        mu, logvar = vae.encode(x)
        enc = vae.streaming_encoder(2)
        parts = [enc.push(x[:, a:b]) for a, b in ((0, 4), (4, 12), (12, 24))]
    assert (torch.cat([p[0] for p in parts], 1) - mu).abs().max() <= 1e-12
    assert (torch.cat([p[1] for p in parts], 1) - logvar).abs().max() <= 1e-12
    with pytest.raises(ValueError, match="multiple of 4"):
        enc.push(x[:, :6])


# ------------------------------------------------------------------------------------------ objective

def test_loss_sums_people_and_respects_mask():
    vae = _randomized(9, dtype=torch.float32)
    x = torch.randn(2, 2, 8, FEATURE_DIM)
    recon, mu, logvar = vae(x)
    both = vae.loss_terms(x, recon, mu, logvar)
    p1 = vae.loss_terms(x[:, 0], recon[:, 0], mu[:, 0], logvar[:, 0])
    p2 = vae.loss_terms(x[:, 1], recon[:, 1], mu[:, 1], logvar[:, 1])
    for k in ("loss", "rec", "kl"):
        torch.testing.assert_close(both[k], p1[k] + p2[k])
    torch.testing.assert_close(both["loss"], both["rec"] + vae.config.kl_weight * both["kl"])
    # padded frames do not count
    mask = torch.ones(2, 2, 8, dtype=torch.bool)
    mask[..., 4:] = False
    garbage = recon.clone()
    garbage[..., 4:, :] += 100.0
    masked = vae.loss_terms(x, garbage, mu, logvar, mask=mask)
    ref = vae.loss_terms(x[..., :4, :], recon[..., :4, :], mu[..., :1, :], logvar[..., :1, :])
    torch.testing.assert_close(masked["rec"], ref["rec"])
    torch.testing.assert_close(masked["kl"], ref["kl"])
    with pytest.raises(ValueError, match="recon"):
        vae.loss(x, recon[..., :4, :], mu, logvar)


def test_loss_decreases_in_30_steps():
    torch.manual_seed(0)
    vae = TemporalVAE(VAEConfig.tiny())
    # low-rank smooth motion: 4 sinusoids per person mixed into 262 features
    t = torch.arange(32, dtype=torch.float32) / 30.0
    freq = torch.rand(8, 2, 1, 4) * 2 + 0.5
    phase = torch.rand(8, 2, 1, 4) * 6.28
    signals = torch.sin(2 * math.pi * freq * t[None, None, :, None] + phase)      # [8, 2, 32, 4]
    x = signals @ torch.randn(4, FEATURE_DIM) * 0.5
    opt = torch.optim.AdamW(vae.parameters(), lr=3e-3)
    losses = []
    vae.train()
    for _ in range(30):
        recon, mu, logvar = vae(x)
        loss = vae.loss(x, recon, mu, logvar)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(vae.parameters(), 1.0)
        opt.step()
        losses.append(loss.item())
    assert all(math.isfinite(v) for v in losses)
    # the tiny deep conv stack starts slowly (from ~0.9, the data variance summed over 2 people);
    # 30 steps give about -10%; a broken gradient path (or a wrong sign) gives no decrease
    assert losses[-1] < 0.93 * losses[0], losses
    assert np.mean(losses[-5:]) < np.mean(losses[:5])
    vae.eval()
    with torch.no_grad():
        recon, mu, logvar = vae(x)
    assert vae.loss_terms(x, recon, mu, logvar)["rec"] < 0.93 * losses[0]


# ------------------------------------------------------------------------------------------ normaliser

def test_feature_normalizer_fit_and_round_trip():
    rng = np.random.default_rng(0)
    seqs = []
    for n in (17, 30, 5):
        f = rng.normal(2.0, 3.0, size=(2, n, FEATURE_DIM)).astype(np.float32)
        f[..., 10] = 1.5                                          # constant feature
        f[..., 258:262] = (rng.random((2, n, 4)) < 0.02)          # rare contacts
        f[..., 258] = 0.0                                         # a contact that never fires
        seqs.append(f)
    norm = FeatureNormalizer.fit(seqs)
    allf = np.concatenate([s.reshape(-1, FEATURE_DIM) for s in seqs])
    np.testing.assert_allclose(norm.mean.numpy(), allf.mean(0), rtol=1e-5, atol=1e-5)
    assert norm.std[10].item() == pytest.approx(1e-2) and norm.std[258].item() == pytest.approx(1e-2)
    assert torch.all(norm.std >= 1e-2)
    x = torch.from_numpy(seqs[1])
    xn = norm.normalize(x)
    assert torch.isfinite(xn).all() and xn[..., 10].abs().max() < 1e-3
    torch.testing.assert_close(norm.denormalize(xn), x, rtol=0, atol=1e-5)
    z = norm.normalize(torch.from_numpy(allf))[:, :10]
    assert z.mean(0).abs().max() < 1e-4 and (z.std(0) - 1).abs().max() < 1e-2
    # the statistics travel with the VAE's state_dict
    vae = TemporalVAE(VAEConfig.tiny())
    vae.set_normalizer(norm)
    other = TemporalVAE(VAEConfig.tiny())
    other.load_state_dict(vae.state_dict())
    assert torch.equal(other.normalizer.std, norm.std) and torch.equal(other.normalizer.mean, norm.mean)
    with pytest.raises(ValueError, match=r"features_list\[1\]"):
        FeatureNormalizer.fit([np.zeros((4, 262)), np.zeros((4, 5))])
    with pytest.raises(ValueError, match="no frames"):
        FeatureNormalizer.fit([])
    with pytest.raises(ValueError, match="expected 262"):
        norm.normalize(torch.zeros(3, 5))


def test_loss_feature_weights():
    vae = TemporalVAE(VAEConfig.tiny())
    torch.manual_seed(0)
    x = torch.randn(2, 8, vae.in_dim)
    recon = torch.randn(2, 8, vae.in_dim)
    mu = torch.zeros(2, 2, vae.latent_dim)
    plain = vae.loss_terms(x, recon, mu, mu)["rec"]
    ones = vae.loss_terms(x, recon, mu, mu, feature_weights=torch.ones(vae.in_dim))["rec"]
    assert torch.allclose(plain, ones)
    w = torch.zeros(vae.in_dim)
    w[5] = 2.0
    only5 = vae.loss_terms(x, recon, mu, mu, feature_weights=w)["rec"]
    assert torch.allclose(only5, (recon[..., 5] - x[..., 5]).pow(2).mean())
    with pytest.raises(ValueError, match="feature_weights"):
        vae.loss_terms(x, recon, mu, mu, feature_weights=torch.zeros(vae.in_dim))


def test_root_relative_normalizer():
    rng = np.random.default_rng(1)
    f = rng.normal(size=(2, 12, FEATURE_DIM))
    rel = FeatureNormalizer.relative(f)
    for a in (0, 66):   # joint 5 minus the root, for positions and velocities; the root is kept
        np.testing.assert_allclose(rel[..., a + 15:a + 18], f[..., a + 15:a + 18] - f[..., a:a + 3])
        np.testing.assert_array_equal(rel[..., a:a + 3], f[..., a:a + 3])
    np.testing.assert_array_equal(rel[..., 132:], f[..., 132:])
    np.testing.assert_allclose(FeatureNormalizer.relative(rel, 1.0), f, atol=1e-12)
    norm = FeatureNormalizer.fit([f], root_relative=True)
    x = torch.as_tensor(f, dtype=torch.float32)
    z = norm.normalize(x)
    assert z.reshape(-1, FEATURE_DIM).mean(0).abs().max() < 1e-5          # statistics of the relative basis
    torch.testing.assert_close(norm.denormalize(z), x, rtol=0, atol=1e-5)
    plain = FeatureNormalizer.fit([f])
    assert not torch.allclose(plain.std, norm.std)
    # the flag is part of the VAE's config and must agree with the normaliser given to it
    vae = TemporalVAE(VAEConfig(width=32, latent_dim=16, root_relative=True))
    vae.set_normalizer(norm)
    assert vae.normalizer.root_relative
    with pytest.raises(ValueError, match="root_relative"):
        vae.set_normalizer(plain)
    with pytest.raises(ValueError, match="root_relative"):
        TemporalVAE(VAEConfig.tiny()).set_normalizer(norm)


def test_velocity_term_charges_jitter_not_a_constant_offset():
    """vel_weight adds the squared frame-to-frame change of the error: zero for a constant error, four
    times the squared size for an error that flips sign every frame; it is part of `loss`."""
    import torch as _t
    from intercmdm_core.config import VAEConfig as _C
    from intercmdm_core.model.vae import TemporalVAE as _V
    vae = _V(_C.tiny())
    x = _t.zeros(2, 8, 262)
    mu = logvar = _t.zeros(2, 2, 16)
    const = vae.loss_terms(x, x + 0.5, mu, logvar, vel_weight=1.0)
    assert float(const["vel"]) == 0.0 and float(const["rec"]) == pytest.approx(0.25)
    sign = _t.tensor([(-1.0) ** t for t in range(8)])[None, :, None]
    flip = vae.loss_terms(x, x + 0.5 * sign, mu, logvar, vel_weight=2.0)
    assert float(flip["rec"]) == pytest.approx(0.25) and float(flip["vel"]) == pytest.approx(1.0)
    assert float(flip["loss"]) == pytest.approx(float(flip["rec"]) + 2.0 * 1.0 + vae.config.kl_weight * float(flip["kl"]))
    with pytest.raises(ValueError, match="vel_weight"):
        vae.loss_terms(x, x, mu, logvar, vel_weight=-1.0)


def test_body_terms_measure_bone_stretch_and_jitter_in_cm2():
    """bone: the squared bone-length error in cm²; acc: the squared second difference of the joint
    error, zero for a constant offset or a steady drift, 16 a² for an error flipping ±a every frame;
    joint: the squared position error in cm², the same for every axis."""
    import torch as _t
    from intercmdm_core.config import VAEConfig as _C
    from intercmdm_core.motion.features import encode
    from intercmdm_core.motion.skeleton import REST_OFFSETS, PARENTS
    from intercmdm_core.model.vae import TemporalVAE as _V
    vae = _V(_C(width=16, latent_dim=8))
    rest = np.zeros((22, 3))
    for k in range(1, 22):
        rest[k] = rest[PARENTS[k]] + np.asarray(REST_OFFSETS)[k]
    j = np.repeat(rest[None], 9, 0) + np.linspace(0, 0.5, 9)[:, None, None] * np.array([0, 0, 1.0])
    x = _t.as_tensor(encode(j), dtype=_t.float32)[None]                       # [1, 8, 262]
    none = vae.body_terms(x, x)
    assert float(none["bone"]) == 0.0 and float(none["acc"]) == 0.0 and float(none["joint"]) == 0.0
    moved = x.clone()
    moved[..., 0:66] += 0.01                                                   # 1 cm offset of every joint
    assert float(vae.body_terms(x, moved)["joint"]) == pytest.approx(3.0, rel=1e-4)   # 1² cm² on 3 axes
    for axis in range(3):                                                      # 2 cm along one axis: 4 cm²
        one = x.clone()
        one[..., axis:66:3] += 0.02
        assert float(vae.body_terms(x, one)["joint"]) == pytest.approx(4.0, rel=1e-4)
    drift = x.clone()
    drift[..., 0:66] += 0.01 * _t.arange(8.0)[None, :, None]                   # a steady drift
    for y in (moved, drift):
        t = vae.body_terms(x, y)
        assert float(t["bone"]) == pytest.approx(0.0, abs=1e-6) and float(t["acc"]) == pytest.approx(0.0, abs=1e-4)
    flip = x.clone()
    sign = _t.tensor([(-1.0) ** t for t in range(8)])[None, :, None]
    flip[..., 0:3] += 0.02 * sign * _t.tensor([1.0, 0, 0])                     # the root jitters ±2 cm in x
    t = vae.body_terms(x, flip)
    assert float(t["acc"]) == pytest.approx(16 * 2.0 ** 2 / 22, rel=1e-4)      # one joint of 22
    assert float(t["joint"]) == pytest.approx(2.0 ** 2 / 22, rel=1e-4)
    assert float(t["floor"]) == 0.0                                            # nothing under the floor
    # (the data's own joints here are under y = 0, as deep as the decoded ones: no cost, as `none` shows)
    lifted = j.copy()
    lifted[..., 1] += 0.01 - lifted[..., 1].min()                              # the lowest joint 1 cm up
    xl = _t.as_tensor(encode(lifted), dtype=_t.float32)[None]
    sunk = xl.clone()
    sunk[..., 1:66:3] -= 0.04                                                  # 4 cm down: the feet 3 cm under
    depth = np.clip(0.04 - lifted[:8, :, 1], 0, None) * 100.0                   # cm under y = 0
    t = vae.body_terms(xl, sunk)
    assert float(t["floor"]) == pytest.approx(float((depth ** 2).mean()), rel=1e-4) and float(t["floor"]) > 0
    stretch = x.clone().reshape(1, 8, 262)
    p = stretch[..., 0:66].reshape(1, 8, 22, 3)
    p[..., 4, :] += (p[..., 4, :] - p[..., 1, :]) * 0.1                        # left knee: thigh +10 %
    t = vae.body_terms(x, stretch)
    thigh = float(np.linalg.norm(rest[4] - rest[1])) * 100.0
    mask = _t.ones(1, 8, dtype=_t.bool)
    assert float(t["bone"]) > 0 and float(vae.body_terms(x, stretch, mask)["bone"]) == pytest.approx(float(t["bone"]))
    # the thigh is 10 % longer; the shin changes too (its upper end moved); other bones are unchanged
    assert float(t["bone"]) <= ((0.1 * thigh) ** 2 + (0.1 * thigh) ** 2 + 1e-3) / 21
    assert float(t["bone"]) >= (0.1 * thigh) ** 2 / 21 - 1e-3
    with pytest.raises(ValueError, match="262"):
        _V(_C(width=8, latent_dim=4, in_dim=10)).body_terms(_t.zeros(1, 8, 10), _t.zeros(1, 8, 10))


# ---------------------------------------------------------------------------------------------- rigid bones


def test_body_terms_foot_costs_planted_feet_that_glide():
    """foot: the squared error of the planted foot joints' motion per frame, in cm², averaged over the
    planted (joint, step) pairs; a body that moves as a whole costs it only where the data's foot is
    planted, an offset costs nothing, and no planted foot means no cost."""
    import torch as _t
    from intercmdm_core.config import VAEConfig as _C
    from intercmdm_core.motion.features import CONTACT, encode
    from intercmdm_core.motion.skeleton import REST_OFFSETS, PARENTS
    from intercmdm_core.model.vae import TemporalVAE as _V
    vae = _V(_C(width=16, latent_dim=8))
    rest = np.zeros((22, 3))
    for k in range(1, 22):
        rest[k] = rest[PARENTS[k]] + np.asarray(REST_OFFSETS)[k]
    rest[:, 1] -= rest[:, 1].min()                                             # feet on the floor
    j = np.repeat(rest[None], 9, 0)                                            # standing still: feet planted
    x = _t.as_tensor(encode(j), dtype=_t.float32)[None]                       # [1, 8, 262]
    assert float(x[0, :, CONTACT].min()) == 1.0
    assert float(vae.body_terms(x, x)["foot"]) == 0.0
    shifted = x.clone()
    shifted[..., 0:66:3] += 0.05                                               # 5 cm offset in x: no motion error
    assert float(vae.body_terms(x, shifted)["foot"]) == pytest.approx(0.0, abs=1e-6)
    glide = x.clone()
    glide[..., 2:66:3] += 0.01 * _t.arange(8.0)[None, :, None]                 # the whole body glides 1 cm/frame
    t = vae.body_terms(x, glide)
    assert float(t["foot"]) == pytest.approx(1.0, rel=1e-4)                    # 1 cm² per planted step
    mask = _t.tensor([[True] * 5 + [False] * 3])
    assert float(vae.body_terms(x, glide, mask)["foot"]) == pytest.approx(1.0, rel=1e-4)
    # a body that walks (its feet not planted: the contact features are 0) costs nothing for the same glide
    walk = j + np.linspace(0, 0.8, 9)[:, None, None] * np.array([0, 0, 1.0])   # 10 cm/frame: no contact
    xw = _t.as_tensor(encode(walk), dtype=_t.float32)[None]
    assert float(xw[0, :, CONTACT].max()) == 0.0
    gw = xw.clone()
    gw[..., 2:66:3] += 0.01 * _t.arange(8.0)[None, :, None]
    assert float(vae.body_terms(xw, gw)["foot"]) == 0.0
def _bone_lengths(vae, y):
    from intercmdm_core.motion.skeleton import PARENTS
    pos = vae.normalizer.denormalize(y)[..., :66].reshape(*y.shape[:-1], 22, 3)
    return (pos[..., 1:, :] - pos[..., list(PARENTS[1:]), :]).norm(dim=-1)


@pytest.mark.parametrize("rigid", [1, 3])
def test_rigid_bones_fixes_lengths_and_streams_exactly(rigid):
    vae = _randomized(21, config=VAEConfig(width=32, latent_dim=16, rigid_latents=rigid))
    plain = _randomized(21, config=VAEConfig.tiny())         # same weights, no rigid stage
    z = torch.randn(2, 2, sum(CHUNKS), 16, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        full = vae.decode(z)
        raw = plain.decode(z)
        streamed = _stream_all(vae.streaming_decoder((2, 2)), z, CHUNKS)
    assert (streamed - full).abs().max().item() <= 1e-12
    lens, raw_lens = _bone_lengths(vae, full), _bone_lengths(plain, raw)
    fixed = lens[..., 4 * rigid:, :]
    assert (fixed - fixed[..., :1, :]).abs().max().item() <= 1e-9          # constant from latent R on
    assert (raw_lens[..., 4 * rigid:, :].std(-2) > 1e-3).all()             # the raw decoder's are not
    # the fixed lengths are the mean over the first R latents' frames of the raw decoded lengths
    assert torch.allclose(fixed[..., 0, :], raw_lens[..., :4 * rigid, :].mean(-2), atol=1e-9)
    # directions and the root are the decoder's own; the other features are untouched
    from intercmdm_core.motion.skeleton import PARENTS
    def dirs(v, y):
        pos = v.normalizer.denormalize(y)[..., :66].reshape(*y.shape[:-1], 22, 3)
        d = pos[..., 1:, :] - pos[..., list(PARENTS[1:]), :]
        return d / d.norm(dim=-1, keepdim=True), pos[..., 0, :]
    (d1, r1), (d2, r2) = dirs(vae, full), dirs(plain, raw)
    assert (d1 - d2).abs().max().item() <= 1e-9 and (r1 - r2).abs().max().item() <= 1e-9
    assert (full[..., 66:] - raw[..., 66:]).abs().max().item() <= 1e-9
    # resume from a saved state in the middle of the first R latents
    with torch.no_grad():
        dec = vae.streaming_decoder((2, 2))
        a = dec.push(z[..., :1, :])
        again = vae.streaming_decoder((2, 2))
        again.load_state_dict(dec.state_dict())
        b = again.push(z[..., 1:, :])
    assert (torch.cat([a, b], -2) - full).abs().max().item() <= 1e-12


def test_rigid_bones_config_is_checked():
    with pytest.raises(ValueError, match="rigid_latents"):
        TemporalVAE(VAEConfig(width=32, latent_dim=16, rigid_latents=-1))
    with pytest.raises(ValueError, match="262"):
        TemporalVAE(VAEConfig(in_dim=10, width=32, latent_dim=16, rigid_latents=1))


def test_body_terms_travel_costs_a_pelvis_that_travels_less_than_the_data():
    """travel: the squared error of the pelvis's ground travel (x, z) over TRAVEL_FRAMES frames, in cm²,
    averaged over the real (t, t + K) pairs; an offset or a change of height costs nothing, a body that
    covers 8 cm less per 8 frames costs 64 cm², and a padded frame is left out."""
    from intercmdm_core.motion.features import encode
    from intercmdm_core.motion.skeleton import REST_OFFSETS, PARENTS
    from intercmdm_core.model.vae import TRAVEL_FRAMES
    assert TRAVEL_FRAMES == 8
    vae = TemporalVAE(VAEConfig(width=16, latent_dim=8))
    rest = np.zeros((22, 3))
    for k in range(1, 22):
        rest[k] = rest[PARENTS[k]] + np.asarray(REST_OFFSETS)[k]
    rest[:, 1] -= rest[:, 1].min()
    walk = rest[None] + np.linspace(0, 0.6, 13)[:, None, None] * np.array([0, 0, 1.0])   # 5 cm/frame
    x = torch.as_tensor(encode(walk), dtype=torch.float32)[None]                     # [1, 12, 262]
    assert float(vae.body_terms(x, x)["travel"]) == 0.0
    moved = x.clone()
    moved[..., 0:66:3] += 0.05                                                 # 5 cm offset in x
    moved[..., 1:66:3] += 0.02                                                 # and 2 cm up: no travel error
    assert float(vae.body_terms(x, moved)["travel"]) == pytest.approx(0.0, abs=1e-5)
    slow = x.clone()
    slow[..., 2:66:3] -= 0.01 * torch.arange(12.0)[None, :, None]                 # 1 cm/frame less forward
    assert float(vae.body_terms(x, slow)["travel"]) == pytest.approx(64.0, rel=1e-4)
    # only the pelvis counts: the arms alone lagging cost nothing
    arms = x.clone()
    arms[..., 3 * 20 + 2] -= 0.01 * torch.arange(12.0)[None, :]                   # the left wrist lags
    assert float(vae.body_terms(x, arms)["travel"]) == pytest.approx(0.0, abs=1e-5)
    # a padded tail: the pairs that reach into it are left out (the mean is unchanged for this error)
    mask = torch.tensor([[True] * 10 + [False] * 2])
    assert float(vae.body_terms(x, slow, mask)["travel"]) == pytest.approx(64.0, rel=1e-4)
    wild = slow.clone()
    wild[:, 10:, 2:66:3] += 5.0                                                # garbage in the padding
    assert float(vae.body_terms(x, wild, mask)["travel"]) == pytest.approx(64.0, rel=1e-4)
    assert float(vae.body_terms(x, wild)["travel"]) > 1000.0


def test_body_terms_sway_costs_slow_ground_rocking_not_offsets_noise_or_height():
    """sway: the squared error of the pelvis's ground path smoothed by a Gaussian of SWAY_SIGMA_FRAMES and
    differenced twice (cm per frame²), over the frames whose whole stencil is real; a constant offset,
    a constant lag of speed and a change of height cost nothing, slow rocking costs what the smoothed
    second difference says, one-frame noise far less, and padded frames are left out."""
    from intercmdm_core.motion.features import encode
    from intercmdm_core.motion.skeleton import rest_joints
    from intercmdm_core.model.vae import SWAY_SIGMA_FRAMES
    from intercmdm_core.eval.physics import gaussian_smooth
    assert SWAY_SIGMA_FRAMES == 2.0
    vae = TemporalVAE(VAEConfig(width=16, latent_dim=8))
    rest = rest_joints()
    rest[:, 1] -= rest[:, 1].min()
    T = 41
    walk = rest[None] + np.linspace(0, 2.0, T)[:, None, None] * np.array([0, 0, 1.0])
    x = torch.as_tensor(encode(walk), dtype=torch.float32)[None]                     # [1, 40, 262]
    assert float(vae.body_terms(x, x)["sway"]) == 0.0
    same = x.clone()
    same[..., 0:66:3] += 0.05                                                  # an offset in x
    same[..., 1:66:3] += 0.1 * torch.sin(torch.arange(40.0) / 3)[None, :, None]   # and bobbing up and down
    same[..., 2:66:3] -= 0.01 * torch.arange(40.0)[None, :, None]                 # and 1 cm/frame slower
    assert float(vae.body_terms(x, same)["sway"]) == pytest.approx(0.0, abs=1e-4)
    t = np.arange(40.0)
    rock = 2.0 * np.sin(2 * np.pi * t / 20.0)                                  # cm, 1.5 Hz, sideways
    rocked = x.clone()
    rocked[..., 0:66:3] += torch.as_tensor(rock / 100.0, dtype=torch.float32)[None, :, None]
    sm = gaussian_smooth(rock, SWAY_SIGMA_FRAMES, axis=0)[6:-6]                # the frames with the whole kernel
    expect = float(np.mean((sm[2:] - 2 * sm[1:-1] + sm[:-2]) ** 2))
    assert float(vae.body_terms(x, rocked)["sway"]) == pytest.approx(expect, rel=1e-3)
    noisy = x.clone()                                                          # 2 cm of one-frame noise
    noisy[..., 0:66:3] += torch.as_tensor(0.02 * (-1.0) ** t, dtype=torch.float32)[None, :, None]
    b = vae.body_terms(x, noisy)
    assert float(b["sway"]) < 1e-3 * float(b["acc"])
    mask = torch.tensor([[True] * 30 + [False] * 10])
    wild = rocked.clone()
    wild[:, 30:, 0:66:3] += 5.0                                                # garbage in the padding
    k = np.exp(-0.5 * (np.arange(-6, 7) / 2.0) ** 2); k /= k.sum()
    sm30 = np.array([np.dot(k, rock[i:i + 13]) for i in range(30 - 12)])
    expect30 = float(np.mean((sm30[2:] - 2 * sm30[1:-1] + sm30[:-2]) ** 2))
    assert float(vae.body_terms(x, wild, mask)["sway"]) == pytest.approx(expect30, rel=1e-3)
    assert float(vae.body_terms(x, wild)["sway"]) > 100.0
    short = x[:, :10]                                                          # too short for the stencil: 0
    assert float(vae.body_terms(short, short + 1.0)["sway"]) == 0.0
