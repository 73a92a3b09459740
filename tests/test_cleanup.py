"""The physical clean-up pass (intercmdm_core/motion/cleanup.py): each step on synthetic motion with a
known answer, streaming and its state, the pipeline / CLI / worker wiring, and real CMU mocap."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from intercmdm_core.config import CleanupConfig, InterCMDMConfig
from intercmdm_core.eval import physics as PH
from intercmdm_core.motion import cleanup as CU
from intercmdm_core.motion.rotations import rot_y
from intercmdm_core.motion.skeleton import PARENTS, rest_joints

REPO = Path(__file__).resolve().parents[1]
FPS = 30
ONLY = dict(smooth=False, rigid=False, floor=False, separate=False, feet=False)


def standing(T=48, lift=0.0):
    j = rest_joints()
    j[:, 1] -= j[:, 1].min() - lift
    return np.repeat(j[None], T, axis=0)


def walker(T=96, speed=1.0, x=0.0, z=0.0, yaw=0.0):
    """A rigid skeleton gliding along its facing at `speed` with arms swinging (rigid, smooth)."""
    t = np.arange(T) / FPS
    j = standing(T)
    # swing both forearms and hands about the elbows (rigid: rotate the subtree about the elbow)
    for el, kids in ((18, (20,)), (19, (21,))):
        ang = 0.4 * np.sin(2 * np.pi * 1.0 * t)
        R = np.stack([np.eye(3)] * T)
        c, s = np.cos(ang), np.sin(ang)
        R[:, 1, 1], R[:, 1, 2], R[:, 2, 1], R[:, 2, 2] = c, -s, s, c
        for k in kids:
            j[:, k] = j[:, el] + np.einsum("tij,tj->ti", R, j[:, k] - j[:, el])
    j = np.einsum("ij,tkj->tki", rot_y(yaw), j)
    j[..., 0] += x
    j[..., 2] += z
    fwd = rot_y(yaw) @ np.array([0.0, 0.0, 1.0])
    return j + (speed * t)[:, None, None] * fwd


def test_imports_without_torch():
    code = ("import sys; import intercmdm_core.motion.cleanup, intercmdm_core.eval.physics; "
            "assert 'torch' not in sys.modules and 'bpy' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO, env={"PYTHONPATH": str(REPO)})


def test_two_bone_ik_reaches_and_keeps_lengths():
    rng = np.random.default_rng(1)
    root = rng.normal(size=(50, 3))
    mid = root + rng.normal(size=(50, 3))
    l1, l2 = 0.4, 0.35
    target = root + CU._unit(rng.normal(size=(50, 3)))[0] * rng.uniform(0.1, 0.7, (50, 1))
    m, e = CU.two_bone_ik(root, mid, target, l1, l2)
    assert np.allclose(np.linalg.norm(m - root, axis=-1), l1)
    assert np.allclose(np.linalg.norm(e - m, axis=-1), l2)
    assert np.allclose(e, target, atol=1e-9)
    # out of reach: the chain points at the target, fully stretched
    far = root + np.array([2.0, 0, 0])
    _, e = CU.two_bone_ik(root, mid, far, l1, l2)
    assert np.allclose(e, root + np.array([l1 + l2, 0, 0]))


def test_rigid_fit_fixes_bone_lengths_and_keeps_a_rigid_motion():
    rng = np.random.default_rng(0)
    good = walker(60)
    out = CU.cleanup_motion(good, config=CleanupConfig(**{**ONLY, "rigid": True}))
    assert np.abs(out - good).max() < 1e-9                          # a rigid motion stays exactly
    noisy = good + rng.normal(0, 0.02, good.shape)                  # lengths vary by several %
    assert PH.limb_length_variation(noisy[None])[1] > 0.05
    out = CU.cleanup_motion(noisy, config=CleanupConfig(**{**ONLY, "rigid": True}))
    assert PH.limb_length_variation(out[None])[1] < 1e-9
    assert np.linalg.norm(out - noisy, axis=-1).mean() < 0.03
    # given lengths (e.g. from a target armature) are used as they are
    L = np.linalg.norm(good[0, 1:] - good[0, list(PARENTS[1:])], axis=-1) * 1.1
    out = CU.cleanup_motion(good, config=CleanupConfig(**{**ONLY, "rigid": True}), bone_lengths=L[None])
    got = np.linalg.norm(out[:, 1:] - out[:, list(PARENTS[1:])], axis=-1)
    assert np.allclose(got, L[None], atol=1e-9)


def test_floor_raises_the_body():
    j = standing(24)
    j[6:12, :, 1] -= 0.05
    out = CU.cleanup_motion(j, config=CleanupConfig(**{**ONLY, "floor": True}))
    assert out[..., 1].min() >= -1e-12
    assert np.allclose(out[6:12], j[6:12] + [0, 0.05, 0])           # the whole body, not the feet
    assert np.allclose(out[:6], j[:6])


def test_a_sliding_planted_foot_is_locked_and_released_smoothly():
    T = 60
    j = standing(T)
    # the left foot (ankle 7, toe 10) slides forward at 0.3 m/s for half a second, on the floor
    slide = np.minimum(np.arange(T), 15) / FPS * 0.3
    j[:, [7, 10], 2] += slide[:, None]
    j[:, 4, 2] += slide / 2
    assert PH.skating(j[:16][None]) > 0.1
    cfg = CleanupConfig(**{**ONLY, "rigid": True, "feet": True})
    out = CU.cleanup_motion(j, config=cfg)
    foot = out[:, [7, 10]]
    speed = np.linalg.norm(np.diff(foot[..., [0, 2]], axis=0), axis=-1) * FPS
    assert speed.max() <= cfg.creep_speed + 1e-3                    # planted: a slide becomes a creep
    assert PH.skating(out[:16][None]) < 0.5 * PH.skating(j[:16][None])
    L = np.linalg.norm(out[:, 1:] - out[:, list(PARENTS[1:])], axis=-1)
    assert np.allclose(L, L[0], atol=1e-9)                          # the leg IK keeps the lengths
    # when the foot lifts, the lock lets go and blends back without a jump
    k = j.copy()
    k[40:, :, 1] += np.linspace(0, 0.3, T - 40)[:, None]              # a jump
    out = CU.cleanup_motion(k, config=cfg)
    step = np.linalg.norm(np.diff(out[:, 7], axis=0), axis=-1)
    assert step.max() < 0.05
    rigid_only = CU.cleanup_motion(k, config=CleanupConfig(**{**ONLY, "rigid": True}))
    assert np.linalg.norm(out[-1, 7] - rigid_only[-1, 7]) < 1e-4      # back on the motion after the blend


def test_bodies_are_pushed_apart_and_reaction_mode_never_moves_the_given_person():
    a = walker(48, speed=0.5, yaw=0.0)
    b = walker(48, speed=0.5, x=0.15, z=0.05, yaw=np.pi)              # almost inside person 1
    pair = np.stack([a, b])
    assert PH.physics_stats(pair)["pelvis_gap_min_m"] < 0.2
    cfg = CleanupConfig(**{**ONLY, "separate": True, "rigid": True})
    out = CU.cleanup_motion(pair, config=cfg)
    s = PH.physics_stats(out)
    assert s["pelvis_gap_min_m"] >= cfg.min_pelvis_gap - 1e-6
    assert s["joint_in_torso_share"] == 0.0
    moved = np.linalg.norm(out - pair, axis=-1).mean(axis=(1, 2))
    assert moved[0] > 0.02 and moved[1] > 0.02                       # both share the push
    fixed = CU.cleanup_motion(pair, config=CleanupConfig(), fixed=(0,))
    assert np.array_equal(fixed[0], pair[0])                         # the given person: bit for bit
    assert PH.physics_stats(fixed)["pelvis_gap_min_m"] >= cfg.min_pelvis_gap - 1e-6


def test_a_handshake_stays_a_handshake_when_the_bodies_are_pushed_apart():
    a = standing(36)
    b = np.einsum("ij,tkj->tki", rot_y(np.pi), standing(36)) + [0.0, 0.0, 0.38]   # facing, too close
    # right hands forward to meet in the middle (rigid: the forearm turns about the elbow)
    for p, j in ((0, a), (1, b)):
        el, wr = j[:, 19], j[:, 21]
        mid = np.array([0.0, 1.0, 0.19])
        j[:, 21] = el + CU._unit(mid - el)[0] * np.linalg.norm(wr - el, axis=-1)[:, None]
    pair = np.stack([a, b])
    d0 = np.linalg.norm(a[:, 21] - b[:, 21], axis=-1)
    assert d0.max() < 0.09
    out = CU.cleanup_motion(pair, config=CleanupConfig(**{**ONLY, "separate": True, "rigid": True}))
    gap = np.linalg.norm((out[0, :, 0] - out[1, :, 0])[:, [0, 2]], axis=-1)
    assert gap.min() >= 0.45 - 1e-6
    d1 = np.linalg.norm(out[0, :, 21] - out[1, :, 21], axis=-1)
    assert d1.max() < 0.09                                           # still holding hands


def test_an_arm_reaching_into_the_other_body_is_moved_out():
    """The push apart leaves the arms free; a wrist the motion puts into the other's belly is moved out
    of the 0.10 m zone around the other's torso joints by arm IK (bone lengths kept), the rest stays."""
    a = standing(36)
    b = np.einsum("ij,tkj->tki", rot_y(np.pi), standing(36)) + [0.0, 0.0, 0.55]   # facing, 0.55 m apart
    sh, el = a[:, 17], a[:, 19]
    target = b[:, 3] + [0.0, 0.0, 0.0]                                # person 2's spine1
    L1 = np.linalg.norm(el - sh, axis=-1)[:, None]
    L2 = np.linalg.norm(a[:, 21] - el, axis=-1)[:, None]
    a[:, 19], a[:, 21] = CU.two_bone_ik(sh, el, target, L1[:, 0], L2[:, 0])
    pair = np.stack([a, b])
    assert PH.physics_stats(pair)["joint_in_torso_share"] == 1.0
    cfg = CleanupConfig(**{**ONLY, "separate": True, "rigid": True})
    out = CU.cleanup_motion(pair, config=cfg)
    s = PH.physics_stats(out)
    assert s["joint_in_torso_share"] == 0.0 and s["limb_length_variation"] < 1e-9
    lengths = PH.bone_lengths(out[0])
    assert np.allclose(lengths, PH.bone_lengths(pair[0][:1]), atol=1e-6)
    body = [k for k in range(22) if k not in (16, 17, 18, 19, 20, 21)]
    assert np.abs(out[0][:, body] - pair[0][:, body]).max() < 0.05          # only the arm moved much
    reach = np.linalg.norm(out[0, :, 21] - out[0, :, 17], axis=-1)
    assert reach.min() > 0.2                                          # still reaching towards person 2


def _clap(T=60):
    t = np.arange(T) / FPS
    x = np.where(t < 1.0, 2.0 * (1.0 - t), 0.0)                      # 2 m/s, then the hands meet
    return np.where(t > 1.1, 2.0 * (t - 1.1), x)


def test_smoothing_takes_out_noise_but_not_a_clap():
    rng = np.random.default_rng(3)
    cfg = CleanupConfig(**{**ONLY, "smooth": True})
    j = walker(120, speed=1.0)
    noisy = j + rng.normal(0, 0.01, j.shape)
    out = CU.cleanup_motion(noisy, config=cfg)
    assert PH.jitter(out[None]) < 0.5 * PH.jitter(noisy[None])
    # only noise is smoothed: clean motion (here with a 5 Hz shake of the arms) passes as it is
    shaky = j.copy()
    shaky[:, 16:] += 0.03 * np.sin(2 * np.pi * 5 * np.arange(120) / FPS)[:, None, None]
    assert np.abs(CU.cleanup_motion(shaky, config=cfg) - shaky).max() < 1e-9
    cfg = CleanupConfig(**{**ONLY, "smooth": True, "adaptive_smoothing": False})   # the filter itself
    clap = np.zeros((60, 22, 3))
    clap[..., 0] = _clap()[:, None]
    out = CU.cleanup_motion(clap, config=cfg)[:, 0, 0]
    assert np.abs(out - clap[:, 0, 0]).max() < 0.025                # the peak is not flattened
    assert np.argmin(np.abs(out[20:45])) in range(9, 13)             # and not late (meets at 30..33)
    # a straight line and a parabola pass unchanged (no lag)
    t = np.arange(60) / FPS
    par = np.zeros((60, 22, 3))
    par[..., 1] = (1.0 + 2.0 * t - 3.0 * t * t)[:, None]
    assert np.abs(CU.cleanup_motion(par, config=cfg) - par).max() < 1e-9


def test_block_by_block_with_a_saved_state_equals_one_pass():
    rng = np.random.default_rng(5)
    a = walker(72, speed=1.0)
    b = walker(72, speed=1.0, x=0.2, z=0.1, yaw=0.3)
    pair = np.stack([a, b]) + rng.normal(0, 0.01, (2, 72, 22, 3))
    pair[:, :, [7, 10], 1] = np.minimum(pair[:, :, [7, 10], 1], 0.03)
    whole = CU.cleanup_motion(pair)
    cu = CU.Cleanup()
    first = np.concatenate([cu.push(pair[:, s:s + 12]) for s in range(0, 36, 12)], axis=1)
    state = json.loads(json.dumps(cu.state_dict()))                  # JSON round trip
    cu2 = CU.Cleanup.from_state(state)
    assert first.shape[1] == 36 - 4 and cu.held_frames == 4 and len(state["held"][0]) == 4
    rest = np.concatenate([cu2.push(pair[:, s:s + 12]) for s in range(36, 72, 12)] + [cu2.flush()], axis=1)
    assert np.abs(np.concatenate([first, rest], axis=1) - whole).max() < 1e-9
    assert cu2.held_frames == 0 and cu2.state_dict()["held"] is None and cu2.frames == 72
    with pytest.raises(ValueError, match="known version"):
        CU.Cleanup.from_state({"version": 99})
    with pytest.raises(ValueError, match="joints"):
        cu2.push(np.zeros((2, 12, 21, 3)))
    with pytest.raises(ValueError, match="people"):
        cu2.push(pair[:1, :12])


def test_look_ahead_holds_back_frames_and_flush_gives_them_all():
    rng = np.random.default_rng(7)
    pair = np.stack([walker(50), walker(50, x=0.6)]) + rng.normal(0, 0.01, (2, 50, 22, 3))
    cu = CU.Cleanup()
    assert cu.flush().shape == (0, 0, 22, 3)                         # nothing pushed yet
    outs = []
    for a, b in ((0, 3), (3, 15), (15, 16), (16, 30), (30, 50)):     # any block sizes
        outs.append(cu.push(pair[:, a:b]))
        assert cu.held_frames == min(4, b) and sum(o.shape[1] for o in outs) == max(b - 4, 0)
    assert outs[0].shape == (2, 0, 22, 3)                            # 3 frames: all held back
    outs.append(cu.flush())
    assert outs[-1].shape == (2, 4, 22, 3) and cu.held_frames == 0 and cu.frames == 50
    assert cu.flush().shape == (2, 0, 22, 3)
    out = np.concatenate(outs, axis=1)
    assert out.shape == pair.shape and np.isfinite(out).all()
    assert PH.physics_stats(out)["limb_length_variation_max"] < 1e-6
    # with a look-ahead of twice the smoothing's half window both smoothings fit every frame but the
    # last ones with their whole window, from final frames: the result does not depend on how the take
    # was cut into blocks (with 4, the default, the first smoothing does not; the second fits the end
    # of a block with provisional frames and blends; with none, every block end is fitted one-sided)
    filt = {**ONLY, "smooth": True, "adaptive_smoothing": False}
    whole = CU.cleanup_motion(pair, config=CleanupConfig(**filt, lookahead_frames=8), block=1000)
    for block in (12, 5, 1):
        assert np.abs(CU.cleanup_motion(pair, config=CleanupConfig(**filt, lookahead_frames=8), block=block)
                      - whole).max() < 1e-9
    d4, d0 = (np.abs(CU.cleanup_motion(pair, config=CleanupConfig(**filt, lookahead_frames=L)) - whole).max()
              for L in (4, 0))
    assert d4 < 5e-3 and d0 > 2 * d4


def _seam_and_interior_acceleration(out):
    acc = np.linalg.norm(out[:, 2:] - 2 * out[:, 1:-1] + out[:, :-2], axis=-1).mean(axis=(0, 2))   # frames 1..T-2
    frame = np.arange(1, out.shape[1] - 1)
    seam = np.isin(frame % 12, (11, 0))                              # the last frame of a block, the first
    return acc[seam].mean(), acc[~seam].mean()


def test_the_look_ahead_takes_the_jitter_out_of_the_block_seams():
    rng = np.random.default_rng(11)
    pair = np.stack([walker(240), walker(240, x=0.8)]) + rng.normal(0, 0.01, (2, 240, 22, 3))
    for kw, ratio in (({**ONLY, "smooth": True}, 1.5), ({}, 1.2)):   # the smoothing alone, the whole pass
        before = CU.cleanup_motion(pair, config=CleanupConfig(**kw, lookahead_frames=0))   # no look-ahead
        after = CU.cleanup_motion(pair, config=CleanupConfig(**kw))
        seam0, inner0 = _seam_and_interior_acceleration(before)
        seam, inner = _seam_and_interior_acceleration(after)
        assert seam0 > ratio * inner0                                # one-sided fits at the block ends
        assert seam < 1.05 * inner and seam < 0.75 * seam0
        assert PH.jitter(after) < PH.jitter(before)


def test_old_states_and_configs_without_the_look_ahead_load():
    rng = np.random.default_rng(5)
    pair = np.stack([walker(48), walker(48, x=0.6)]) + rng.normal(0, 0.01, (2, 48, 22, 3))
    cu = CU.Cleanup(CleanupConfig(lookahead_frames=0))
    first = np.concatenate([cu.push(pair[:, s:s + 12]) for s in range(0, 24, 12)], axis=1)
    state = json.loads(json.dumps(cu.state_dict()))
    # a version 1 state (before the look-ahead): no held frames, a config without the new settings
    for key in ("held", "held_contacts", "out_tail_emitted", "corr_tail", "corr_tail_emitted", "feet_tail",
                "feet_tail_emitted"):
        del state[key]
    for key in ("lookahead_frames", "correction_half_window"):
        del state["config"][key]
    state["version"] = 1
    cu2 = CU.Cleanup.from_state(state)
    assert cu2.config.lookahead_frames == CleanupConfig().lookahead_frames and cu2.held_frames == 0
    rest = np.concatenate([cu2.push(pair[:, s:s + 12]) for s in range(24, 48, 12)] + [cu2.flush()], axis=1)
    out = np.concatenate([first, rest], axis=1)
    assert out.shape == pair.shape and rest.shape[1] == 24
    speed = np.linalg.norm(np.diff(out, axis=1), axis=-1).mean(axis=(0, 2))
    assert speed[23] <= np.percentile(speed, 95)                     # no jump at the seam


def test_planted_root_offsets_follow_the_low_foot():
    n = 10
    heights = np.tile([0.0, 1.0, 1.0, 1.0], (n, 1))                  # only foot joint 0 is low
    err = np.zeros((n, 4, 3))
    err[:, 0] = [0.1, 0.05, 0.2]
    vert, horiz, state = CU.planted_root_offsets(heights, err, np.array([0.0, 1.0, 0.0]), 0.02, 0.0)
    assert np.allclose(vert, [0.0, 0.05, 0.0])
    assert np.allclose(horiz, [0.1, 0.0, 0.2])
    assert np.allclose(state[0], [0.1, 0.0, 0.2])


def test_config_section_defaults_and_old_configs_load():
    cfg = InterCMDMConfig.preset("tiny")
    assert cfg.cleanup == CleanupConfig() and cfg.cleanup.enabled
    old = json.loads(cfg.to_json())
    del old["cleanup"]                                               # a checkpoint from before the pass
    assert InterCMDMConfig.from_dict(old).cleanup == CleanupConfig()
    with pytest.raises(ValueError, match="unknown keys"):
        InterCMDMConfig.from_dict({"cleanup": {"wings": 1}})
    shipped = json.loads((REPO / "intercmdm_core" / "checkpoints" / "demo" / "config.json").read_text())
    assert InterCMDMConfig.from_dict(shipped).cleanup.enabled


# ----------------------------------------------------------------------------- pipeline, CLI, worker

@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    from intercmdm_core.pipeline import InterCMDMPipeline
    path = tmp_path_factory.mktemp("ckpt") / "tiny"
    InterCMDMPipeline.from_config(InterCMDMConfig.preset("tiny"), seed=0).save(path)
    return path


TL = {"segments": [{"text": "two people walk", "seconds": 0.8}, {"text": "they shake hands", "seconds": 0.8}]}


def test_pipeline_cleans_streams_and_extends_without_a_seam(tiny_ckpt):
    from intercmdm_core.pipeline import InterCMDMPipeline
    from intercmdm_core.sampling.rollout import RolloutState
    from intercmdm_core.timeline import parse_timeline
    pipe = InterCMDMPipeline.from_checkpoint(tiny_ckpt)
    blocks = []
    whole = pipe.generate(parse_timeline(TL), seed=3, on_block=lambda f, j: blocks.append(j))
    raw = pipe.generate(parse_timeline(TL), seed=3, cleanup=False)
    assert raw.cleanup is None and whole.cleanup["frames"] == 48 and whole.cleanup["ms_per_frame"] > 0
    assert np.array_equal(np.concatenate(blocks, axis=1), whole.joints)      # streamed = returned
    assert np.abs(whole.joints - raw.joints).max() > 1e-3                    # the pass did something
    assert PH.physics_stats(whole.joints)["limb_length_variation_max"] < 1e-5
    assert PH.physics_stats(raw.joints)["limb_length_variation_max"] > 1e-3
    # Extend: the state carries the pass, flushed (nothing held back); the result is one uninterrupted
    # run up to the frames the first call flushed without look-ahead, and blends back into it after
    first = pipe.generate(parse_timeline({"segments": TL["segments"][:1]}), seed=3)
    assert "cleanup" in first.state.meta and first.state.meta["cleanup"]["held"] is None
    assert first.state.meta["cleanup"]["version"] == CU.STATE_VERSION and first.num_frames == 24
    state = RolloutState.from_bytes(first.state.to_bytes())
    rest = pipe.generate(parse_timeline({"segments": TL["segments"][1:]}), state=state)
    joined = np.concatenate([first.joints, rest.joints], axis=1)
    L = pipe.config.cleanup.lookahead_frames
    assert np.abs(joined - whole.joints)[:, :24 - L].max() < 1e-4
    assert np.abs(joined - whole.joints).max() < 0.05
    speed = np.linalg.norm(np.diff(joined, axis=1), axis=-1).mean(axis=(0, 2))   # mean joint speed [T-1]
    assert speed[first.joints.shape[1] - 1] <= np.percentile(speed, 95)      # no jump at the seam


def test_pipeline_reaction_mode_keeps_the_observed_person(tiny_ckpt):
    from intercmdm_core.pipeline import InterCMDMPipeline
    from intercmdm_core.timeline import parse_timeline
    pipe = InterCMDMPipeline.from_checkpoint(tiny_ckpt)
    obs = walker(60, speed=0.8)
    tl = parse_timeline({"segments": [{"text": "react", "seconds": 0.8}]})
    on = pipe.generate(tl, seed=1, observed=obs, observed_person=1)
    off = pipe.generate(tl, seed=1, observed=obs, observed_person=1, cleanup=False)
    assert np.array_equal(on.joints[0], off.joints[0])
    assert np.abs(on.joints[1] - off.joints[1]).max() > 1e-3


def test_cli_no_cleanup_and_eval_physics_cleanup(tiny_ckpt, tmp_path, capsys):
    from intercmdm_core.cli.main import main
    from intercmdm_core.pipeline import Motion
    tl = tmp_path / "tl.json"
    tl.write_text(json.dumps(TL))
    assert main(["generate", "--timeline", str(tl), "--out", str(tmp_path / "raw.npz"),
                 "--checkpoint", str(tiny_ckpt), "--no-cleanup"]) == 0
    assert main(["generate", "--timeline", str(tl), "--out", str(tmp_path / "clean.npz"),
                 "--checkpoint", str(tiny_ckpt)]) == 0
    raw, clean = Motion.load_npz(tmp_path / "raw.npz"), Motion.load_npz(tmp_path / "clean.npz")
    assert np.abs(raw.joints - clean.joints).max() > 1e-3
    capsys.readouterr()
    assert main(["eval", "physics", "--generate", "--timeline", str(tl), "--seeds", "2", "--no-cleanup",
                 "--checkpoint", str(tiny_ckpt)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [t["name"] for t in out["takes"]] == ["tl_s0", "tl_s1"] and out["cleanup"] is False
    assert out["takes"][0]["limb_length_variation"] == pytest.approx(
        PH.physics_stats(raw.joints)["limb_length_variation"], rel=1e-4)
    assert main(["eval", "physics", "--motion", str(tmp_path / "raw.npz"), "--cleanup"]) == 0
    t = json.loads(capsys.readouterr().out)["takes"][0]
    assert t["cleanup"]["mean_change_m"] > 0 and t["limb_length_variation_max"] < 1e-5
    assert main(["eval", "physics", "--motion", str(tmp_path / "raw.npz"), "--no-cleanup"]) == 2
    assert "--generate" in capsys.readouterr().err


def test_worker_cleanup_field(tiny_ckpt):
    from intercmdm_core.worker import RequestError, _opt_bool
    assert _opt_bool({}, "cleanup") is None and _opt_bool({"cleanup": False}, "cleanup") is False
    with pytest.raises(RequestError, match="true or false"):
        _opt_bool({"cleanup": "yes"}, "cleanup")


# ----------------------------------------------------------------------------- real mocap

def test_real_cmu_pairs_barely_move(shared_data):
    from intercmdm_core.eval.commands import physics_bvh_take
    rows = [ln.split("\t") for ln in (shared_data / "cmu" / "pairs" / "PAIRS.tsv").read_text().splitlines()[1:]]
    changes = []
    for r in rows:
        _, joints = physics_bvh_take([shared_data / "cmu" / "pairs" / r[8], shared_data / "cmu" / "pairs" / r[9]])
        out = CU.cleanup_motion(joints)
        changes.append(np.linalg.norm(out - joints, axis=-1).mean())
        s = PH.physics_stats(out)
        assert s["limb_length_variation_max"] < 1e-6 and s["joint_in_torso_share"] == 0.0
    assert np.mean(changes) < 0.01 and max(changes) < 0.012          # centimetres on good motion


def test_eval_shift_reaches_the_sampler(open_pipe, tmp_path, capsys):
    """--shift (sampler.shift, the flow schedule's time shift) changes the take of a model whose
    velocity depends on t (random weights: the default init closes every gate, and a zero velocity
    would give the same take on any schedule); a bad value is a usage error."""
    from intercmdm_core.cli.main import main
    ck = tmp_path / "open"
    open_pipe.save(ck)
    tl = tmp_path / "tl.json"
    tl.write_text(json.dumps(TL))
    runs = {}
    for shift in (None, "3"):
        argv = ["eval", "physics", "--generate", "--timeline", str(tl), "--seeds", "1", "--no-cleanup",
                "--start-candidates", "1", "--checkpoint", str(ck)] + (["--shift", shift] if shift else [])
        assert main(argv) == 0
        runs[shift] = json.loads(capsys.readouterr().out)
    assert runs[None]["shift"] == 1.0 and runs["3"]["shift"] == 3.0
    assert runs["3"]["takes"][0]["jitter_m_s2"] != pytest.approx(runs[None]["takes"][0]["jitter_m_s2"], rel=1e-4)
    with pytest.raises(SystemExit):
        main(["eval", "captions", "--shift", "0", "--checkpoint", str(ck)])
