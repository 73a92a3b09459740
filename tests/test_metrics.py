"""Metric math on cases with known answers, and the InterCLIP evaluator's loading and refusals."""
import gzip
import math

import numpy as np
import pytest
import torch

from intercmdm_core.eval import metrics as M
from intercmdm_core.eval.evaluator import ClipBPETokenizer, InterCLIPEvaluator, evaluate_t2m


# ================================================================================================
# FID
# ================================================================================================
def test_fid_identical_sets_is_zero():
    emb = np.random.default_rng(0).normal(size=(300, 16))
    assert abs(M.fid(emb, emb)) < 1e-6
    assert abs(M.fid(emb, emb, scale=6.0)) < 1e-6


def test_fid_shifted_set_is_squared_shift():
    emb = np.random.default_rng(1).normal(size=(200, 5))
    shift = np.array([0.5, -1.0, 0.0, 2.0, 0.1])
    assert M.fid(emb, emb + shift) == pytest.approx(float(shift @ shift), abs=1e-8)
    assert M.fid(emb, emb + shift, scale=6.0) == pytest.approx(36.0 * float(shift @ shift), abs=1e-6)


def test_frechet_distance_closed_forms():
    # diagonal (commuting) covariances: |dmu|^2 + sum (sqrt a - sqrt b)^2
    a, b = np.array([1.0, 4.0, 9.0]), np.array([4.0, 1.0, 0.25])
    mu1, mu2 = np.zeros(3), np.array([1.0, 2.0, 2.0])
    expect = 9.0 + float(((np.sqrt(a) - np.sqrt(b)) ** 2).sum())
    assert M.frechet_distance(mu1, np.diag(a), mu2, np.diag(b)) == pytest.approx(expect, abs=1e-10)
    # non-commuting 2x2: tr sqrt(S1 S2) = sqrt(tr(S1 S2) + 2 sqrt(det(S1 S2)))
    s1 = np.array([[2.0, 0.8], [0.8, 1.0]])
    s2 = np.array([[0.5, -0.3], [-0.3, 3.0]])
    p = s1 @ s2
    tr_sqrt = math.sqrt(np.trace(p) + 2.0 * math.sqrt(np.linalg.det(p)))
    expect = 0.25 + np.trace(s1) + np.trace(s2) - 2.0 * tr_sqrt
    assert M.frechet_distance([0.0, 0.0], s1, [0.5, 0.0], s2) == pytest.approx(expect, abs=1e-10)
    # 1-D Gaussians: (mu1-mu2)^2 + (s1-s2)^2
    assert M.frechet_distance([1.0], [[4.0]], [3.0], [[9.0]]) == pytest.approx(4.0 + 1.0)


def test_fid_of_sampled_gaussians_near_closed_form():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(20000, 3))
    b = rng.normal(size=(20000, 3)) * 2.0 + 1.0        # N(1, 4 I)
    assert M.fid(a, b) == pytest.approx(3 * 1.0 + 3 * (2.0 - 1.0) ** 2, rel=0.05)


def test_fid_rejects_bad_input():
    with pytest.raises(ValueError, match="emb_a and emb_b"):
        M.fid(np.zeros((5, 3)), np.zeros((5, 4)))
    with pytest.raises(ValueError, match="emb"):
        M.fid(np.zeros((1, 3)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="sigma1"):
        M.frechet_distance(np.zeros(2), np.eye(3), np.zeros(2), np.eye(2))


# ================================================================================================
# R-precision and MM Dist
# ================================================================================================
TEXT = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [5.0, 5.0], [-3.0, 0.0]])
MOTION = np.array([[0.9, 0.0], [1.2, 0.0], [0.0, 1.0], [4.0, 4.0], [0.95, 0.3]])
# hand-ranked (see the distances in the comments):
#  text 0: m0 .90 < m4 .996 < m2 1.0 < m1 1.2          -> own motion rank 0
#  text 1: m0 .10 < m1 .20 < ...                       -> rank 1
#  text 2: m2 0                                        -> rank 0
#  text 3: m3 1.41                                     -> rank 0
#  text 4: m2 3.16 < m0 3.90 < m4 3.96                 -> rank 2
#  motion 0: t1 .10 < t0 .90                           -> rank 1
#  motion 1: t1 .20                                    -> rank 0
#  motion 2: t2 0, motion 3: t3 1.41                   -> rank 0, 0
#  motion 4: t1 .30 < t0 .996 < t2 1.18 < t4 3.96      -> rank 3
OWN = [0.9, 0.2, 0.0, math.sqrt(2.0), math.hypot(3.95, 0.3)]


def test_r_precision_hand_computed_text_query():
    out = M.matching_metrics(TEXT, MOTION, batch_size=5)
    assert out["r_precision"] == pytest.approx([3 / 5, 4 / 5, 5 / 5])
    assert out["mm_dist"] == pytest.approx(sum(OWN) / 5)
    assert out["num_pairs"] == 5


def test_r_precision_hand_computed_motion_query():
    r = M.r_precision(TEXT, MOTION, batch_size=5, query="motion")
    assert r == pytest.approx([3 / 5, 4 / 5, 4 / 5])
    assert M.r_precision(TEXT, MOTION, batch_size=5, top_k=4, query="motion")[3] == pytest.approx(1.0)


def test_r_precision_batches_and_drop_last():
    # two batches of the same constellation far apart, plus 3 pairs that fill no batch
    far = np.array([100.0, -100.0])
    t = np.concatenate([TEXT, TEXT + far, np.zeros((3, 2))])
    m = np.concatenate([MOTION, MOTION + far, np.ones((3, 2)) * 7])
    out = M.matching_metrics(t, m, batch_size=5)
    assert out["num_pairs"] == 10
    assert out["r_precision"] == pytest.approx([3 / 5, 4 / 5, 1.0])
    assert out["mm_dist"] == pytest.approx(sum(OWN) / 5)
    perfect = np.random.default_rng(0).normal(size=(64, 8))
    assert M.r_precision(perfect, perfect, batch_size=32, seed=3) == pytest.approx([1.0, 1.0, 1.0])
    assert M.mm_dist(TEXT, MOTION) == pytest.approx(sum(OWN) / 5)
    with pytest.raises(ValueError, match="batch_size"):
        M.matching_metrics(TEXT, MOTION, batch_size=32)
    with pytest.raises(ValueError, match="text_emb and motion_emb"):
        M.matching_metrics(TEXT, MOTION[:4], batch_size=4)
    with pytest.raises(ValueError, match="query"):
        M.matching_metrics(TEXT, MOTION, batch_size=5, query="both")


def test_euclidean_distance_matrix():
    d = M.euclidean_distance_matrix(TEXT, MOTION)
    brute = np.linalg.norm(TEXT[:, None] - MOTION[None], axis=-1)
    assert np.allclose(d, brute, atol=1e-12)


# ================================================================================================
# Diversity and MultiModality
# ================================================================================================
def _simplex(n, side):
    """n points with all pairwise distances `side` (scaled unit vectors)."""
    return np.eye(n) * side / math.sqrt(2.0)


def test_diversity_known_answers():
    assert M.diversity(np.ones((400, 4)), times=300) == 0.0
    side, times = 2.0, 300
    d = M.diversity(_simplex(1000, side), times=times, seed=5)
    # every pair is at distance `side` unless it happens to be (i, i): d = side * k / times
    k = d * times / side
    assert abs(k - round(k)) < 1e-6 and times - 5 <= round(k) <= times
    assert M.diversity(_simplex(1000, side), times=times, seed=5) == d          # seeded
    assert M.diversity(_simplex(1000, side), times=times, seed=5, scale=6, divide_by=2) == pytest.approx(3 * d)
    with pytest.raises(ValueError, match="times=300"):
        M.diversity(np.zeros((300, 4)), times=300)


def test_multimodality_known_answers():
    n_gen, times = 12, 10
    same = np.repeat(np.arange(4.0)[:, None, None], n_gen, axis=1) * np.ones((4, n_gen, 3))
    assert M.multimodality(same, times=times) == 0.0
    sides = np.array([1.0, 2.0, 3.0, 6.0])
    base = np.stack([_simplex(n_gen, 1.0)] * 4)                 # [4, n_gen, n_gen]
    ref = M.multimodality(base, times=times, seed=1)
    scaled = base * sides[:, None, None]
    # the same index pairs are used for every text -> mean scales with the mean side
    assert M.multimodality(scaled, times=times, seed=1) == pytest.approx(ref * sides.mean())
    k = ref * times
    assert abs(k - round(k)) < 1e-6 and 0 < round(k) <= times
    assert M.multimodality(scaled, times=times, seed=1, scale=6, divide_by=2) == \
        pytest.approx(3 * ref * sides.mean())
    with pytest.raises(ValueError, match="mm_emb"):
        M.multimodality(np.zeros((2, 5, 3)), times=10)


def test_t2m_metrics_dict():
    rng = np.random.default_rng(0)
    gt = rng.normal(size=(64, 6))
    out = M.t2m_metrics(gt, gt, gt, rng.normal(size=(3, 10, 6)), gt_text_emb=gt, batch_size=32,
                        diversity_times=20, mm_times=5)
    g = out["generated"]
    assert abs(g["fid"]) < 1e-6 and g["r_precision_top1"] == 1.0 and g["mm_dist"] == 0.0
    assert set(g) == {"fid", "r_precision_top1", "r_precision_top2", "r_precision_top3", "mm_dist",
                      "diversity", "multimodality"}
    assert out["ground_truth"]["diversity"] == g["diversity"]
    assert out["settings"]["emb_scale"] == 6.0


# ================================================================================================
# Long-horizon metrics
# ================================================================================================
def _const_velocity(t=60, v=(0.0, 0.0, 0.01)):
    rng = np.random.default_rng(0)
    base = rng.normal(size=(2, 1, 22, 3)) + np.array([0.0, 1.0, 0.0])
    return base + np.arange(t)[None, :, None, None] * np.array(v)


def test_constant_velocity_bnb_is_one():
    j = _const_velocity()
    assert M.pos_disc(j, [0, 20, 40, 60]) == pytest.approx(0.01)
    assert M.bnb_ratio(j, [0, 20, 40, 60]) == pytest.approx(1.0)
    assert M.bnb_ratio(j, [30]) == pytest.approx(1.0)


def test_half_metre_jump_at_boundary():
    j = _const_velocity()
    j[:, 30:, :, 0] += 0.5                                   # both people jump 0.5 m in x at frame 30
    jump = math.hypot(0.5, 0.01)
    assert M.pos_disc(j, [0, 30, 60]) == pytest.approx(jump)
    assert M.within_segment_jump(j, [0, 30, 60]) == pytest.approx(0.01)
    assert M.bnb_ratio(j, [0, 30, 60]) == pytest.approx(jump / 0.01)
    # only person 2 jumps: the mean over people halves the boundary jump's excess
    k = _const_velocity()
    k[1, 30:, :, 0] += 0.5
    assert M.pos_disc(k, [30]) == pytest.approx((jump + 0.01) / 2)
    out = M.long_horizon_metrics(k, [0, 30, 60])
    assert out["bnb_ratio"] == pytest.approx((jump + 0.01) / 2 / 0.01)


def test_static_motion_ratio_and_boundary_errors():
    j = np.zeros((2, 10, 22, 3))
    assert math.isnan(M.bnb_ratio(j, [5]))
    j[:, 5:] += 1.0
    assert M.bnb_ratio(j, [5]) == math.inf
    with pytest.raises(ValueError, match="boundaries"):
        M.pos_disc(j, [0, 10])                                # no internal boundary
    with pytest.raises(ValueError, match="boundaries"):
        M.pos_disc(j, [6, 3])
    with pytest.raises(ValueError, match="boundaries"):
        M.pos_disc(j, [0, 11])
    with pytest.raises(ValueError, match="joints"):
        M.pos_disc(np.zeros((2, 10, 21, 3)), [5])


def _standing(t=40, y_offset=0.0):
    j = np.zeros((2, t, 22, 3))
    j[..., 1] = 1.0 + y_offset                                # body high above the floor
    j[:, :, [7, 8], 1] = 0.5 + y_offset                       # ankles lifted
    j[:, :, [10, 11], 1] = 0.5 + y_offset                     # toes lifted
    j[1, :, :, 0] += 2.0                                      # person 2 stands 2 m away
    return j


def test_skating_planted_feet_is_zero():
    j = _standing()
    j[:, :, [7, 8], 1] = 0.08                                 # ankles 8 cm above the toes' floor
    j[:, :, [10, 11], 1] = 0.0
    assert M.foot_contacts(j).all()
    assert M.skating(j) == 0.0


def test_skating_sliding_planted_foot_known_speed():
    for y_off in (0.0, -0.7):                                 # the floor is the lowest y, anywhere
        j = _standing(y_offset=y_off)
        j[0, :, 10, 1] = y_off                                # person 1's left toe on the floor ...
        j[0, :, 10, 0] = np.arange(40) * 0.3 / 30             # ... sliding 0.3 m/s along x
        assert M.skating(j) == pytest.approx(0.3)
        # flooring each person alone puts person 2's lifted feet (0.5 m) on their own floor:
        # 4 planted feet at speed 0 join the sliding one
        assert M.skating(j, per_person_floor=True) == pytest.approx(0.3 / 5)
        j[1, :, 11, 1] = y_off + 0.01                         # person 2's right toe planted
        assert M.skating(j) == pytest.approx(0.15)           # equal contact counts: mean of 0.3, 0
    fast = _standing()
    fast[0, :, 10, 1] = 0.0
    fast[0, :, 10, 0] = np.arange(40) * 3.0 / 30              # 0.1 m/frame: too fast to be contact
    assert math.isnan(M.skating(fast))
    with pytest.raises(ValueError, match="fps"):
        M.skating(fast, fps=0)


def test_mpjpe():
    a = np.random.default_rng(0).normal(size=(2, 10, 22, 3))
    b = a + np.array([0.03, 0.04, 0.0])
    assert M.mpjpe(a, b) == pytest.approx(0.05)
    assert M.mpjpe(torch.tensor(a), torch.tensor(a)) == 0.0
    with pytest.raises(ValueError, match="a and b"):
        M.mpjpe(a, b[:, :5])


# ================================================================================================
# InterCLIP evaluator
# ================================================================================================
TINY = dict(latent_dim=32, ff_size=64, num_layers=2, num_heads=4, embed_dim=16, pe_len=300,
            vocab_size=516, text_width=32, text_ff_size=48, text_layers=2, text_heads=8)


@pytest.fixture(scope="module")
def bpe_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("bpe") / "tiny_bpe.txt.gz"
    with gzip.open(path, "wt", encoding="utf-8") as f:
        f.write("#version: 0.2\nt h\nth e</w>\n")
    return path


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    torch.manual_seed(0)
    ev = InterCLIPEvaluator(**TINY)
    with torch.no_grad():
        ev.latent_scale.fill_(2.5)
    path = tmp_path_factory.mktemp("ckpt") / "interclip_tiny.ckpt"
    torch.save({"epoch": 3, "state_dict": {"model." + k: v for k, v in ev.state_dict().items()}}, path)
    return path, ev


def test_clip_bpe_tokenizer(bpe_file):
    tok = ClipBPETokenizer(bpe_file, context_length=8)
    assert tok.vocab_size == 516 and tok.sot == 514 and tok.eot == 515
    ids = tok(["The  a", "the the the the the the the the"])
    # "the" -> merges (t h), (th e</w>) -> id 513; "a" -> byte 'a' + </w> = 256 + (97 - 33)
    assert ids[0].tolist() == [514, 513, 256 + 64, 515, 0, 0, 0, 0]
    assert ids[1].tolist() == [514] + [513] * 6 + [515]           # truncated, EOT kept last


def test_evaluator_roundtrip_and_properties(tiny_ckpt, bpe_file):
    path, ref = tiny_ckpt
    ev = InterCLIPEvaluator.from_checkpoint(path, bpe_path=bpe_file, num_heads=4)
    assert ev.checkpoint_path == path and not ev.training
    assert all(not p.requires_grad for p in ev.parameters())
    x = torch.randn(3, 20, 2, 262)
    lens = torch.tensor([20, 12, 5])
    ref.set_tokenizer(ev.tokenizer)
    e = ev.encode_motion(x, lens, batch_size=2)
    assert e.shape == (3, 16)
    assert torch.allclose(e, ref.encode_motion(x, lens), atol=1e-5)
    assert torch.allclose(e.norm(dim=-1), torch.full((3,), 2.5), atol=1e-5)
    # padding beyond the length and the 4 contact features per person are ignored
    y = x.clone()
    y[1, 12:] = 100.0
    y[:, :, :, 258:] = -7.0
    assert torch.allclose(ev.encode_motion(y, lens), e, atol=1e-4)
    assert torch.allclose(ev.encode_motion(x.reshape(3, 20, 524), lens), e, atol=1e-6)
    t = ev.encode_text(["the the", "a", "the the"])
    assert t.shape == (3, 16) and torch.allclose(t[0], t[2]) and not torch.allclose(t[0], t[1])
    assert torch.allclose(t, ref.encode_text(["the the", "a", "the the"]), atol=1e-5)
    with pytest.raises(ValueError, match="features_pair"):
        ev.encode_motion(torch.randn(2, 10, 262))
    with pytest.raises(ValueError, match="lengths"):
        ev.encode_motion(x, torch.tensor([20, 0, 3]))


def test_evaluator_refuses_wrong_keys(tmp_path, tiny_ckpt):
    bad = tmp_path / "not_interclip.ckpt"
    torch.save({"state_dict": {"model.encoder.weight": torch.zeros(3, 3)}}, bad)
    with pytest.raises(ValueError) as err:
        InterCLIPEvaluator.from_checkpoint(bad)
    assert str(bad) in str(err.value) and "missing" in str(err.value)
    # right anchors, but an extra and a missing key
    _, ref = tiny_ckpt
    sd = dict(ref.state_dict())
    sd.pop("text_ln.weight")
    sd["motion_encoder.extra.weight"] = torch.zeros(2)
    odd = tmp_path / "odd_keys.ckpt"
    torch.save(sd, odd)
    with pytest.raises(ValueError, match=r"keys do not match.*text_ln\.weight.*motion_encoder\.extra") as err:
        InterCLIPEvaluator.from_checkpoint(odd, num_heads=4)
    assert str(odd) in str(err.value)
    # mis-shaped tensor
    sd = dict(ref.state_dict())
    sd["text_ln.bias"] = torch.zeros(5)
    shaped = tmp_path / "shaped.ckpt"
    torch.save(sd, shaped)
    with pytest.raises(ValueError, match="mis-shaped"):
        InterCLIPEvaluator.from_checkpoint(shaped, num_heads=4)


class _Opaque:
    pass


def test_evaluator_refuses_unreadable_and_missing_files(tmp_path):
    missing = tmp_path / "interclip.ckpt"
    with pytest.raises(FileNotFoundError, match="interclip.ckpt"):
        InterCLIPEvaluator.from_checkpoint(missing)
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ValueError, match="junk.ckpt"):
        InterCLIPEvaluator.from_checkpoint(junk)
    pickled = tmp_path / "pickled.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": _Opaque()}, pickled)
    with pytest.raises(ValueError, match="allow_pickle"):
        InterCLIPEvaluator.from_checkpoint(pickled)


def test_evaluate_t2m_requires_checkpoint_and_runs(tiny_ckpt, bpe_file, tmp_path):
    path, ref = tiny_ckpt
    g = torch.Generator().manual_seed(0)
    feats = torch.randn(24, 16, 2, 262, generator=g)
    caps = ["the"] * 12 + ["a the"] * 12
    kw = dict(gen_features=feats, gen_captions=caps, gt_features=feats)
    with pytest.raises(ValueError, match="checkpoint"):
        evaluate_t2m(None, **kw)
    with pytest.raises(ValueError, match="random weights"):
        evaluate_t2m(ref, **kw)
    out = evaluate_t2m(path, **kw, gt_captions=caps, mm_features=feats[:12].reshape(2, 6, 16, 2, 262),
                       batch_size=8, diversity_times=10, mm_times=5, bpe_path=bpe_file)
    assert out["evaluator"] == str(path)
    assert abs(out["generated"]["fid"]) < 1e-6                 # same motions as the reference
    assert set(out["generated"]) >= {"r_precision_top1", "mm_dist", "diversity", "multimodality"}
    # a converted safetensors file loads to the same weights
    ev = InterCLIPEvaluator.from_checkpoint(path, num_heads=4)
    st = tmp_path / "interclip.safetensors"
    ev.save_safetensors(st)
    ev2 = InterCLIPEvaluator.from_checkpoint(st, num_heads=4)
    assert torch.allclose(ev2.encode_motion(feats[:4]), ev.encode_motion(feats[:4]))
