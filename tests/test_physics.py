"""`intercmdm eval physics` (intercmdm_core/eval/physics.py, motion/bodies.py): every statistic on
synthetic motion with a known answer, the CLI, and real CMU pairs."""
import json

import numpy as np
import pytest

from intercmdm_core.cli.main import main
from intercmdm_core.eval import physics as PH
from intercmdm_core.motion import bodies as B
from intercmdm_core.motion.rotations import rot_y
from intercmdm_core.motion.skeleton import rest_joints

FPS = 30


def standing(T=30, lift=0.01):
    """The rest skeleton standing with its lowest joint `lift` m above the floor, `[T, 22, 3]`."""
    j = rest_joints()
    j[:, 1] -= j[:, 1].min() - lift
    return np.repeat(j[None], T, axis=0)


def test_foot_sliding_at_one_metre_per_second():
    j = standing()
    j[..., 0] += np.arange(len(j))[:, None] / FPS * 1.0          # the whole body slides along x at 1 m/s
    assert PH.skating(j[None]) == pytest.approx(1.0, abs=1e-9)
    assert PH.physics_stats(j)["skating_m_s"] == pytest.approx(1.0, abs=1e-9)
    assert PH.physics_stats(standing())["skating_m_s"] == pytest.approx(0.0, abs=1e-12)
    high = standing(lift=0.5)                                      # feet far above the floor: no contact
    assert np.isnan(PH.physics_stats(high)["skating_m_s"])


def _walker(T=61, speed=1.0, glide=0.0):
    """A schematic walk along +z at `speed` m/s: the pelvis moves steadily; each foot is planted for
    half a 1 s cycle and swings forward (lifted at once, up to 10 cm) in the other half, so a planted
    foot stays put. With
    `glide` the planted foot slides along with the body at that share of its speed."""
    j = standing(T)
    t = np.arange(T) / FPS
    j[..., 2] += speed * t[:, None]
    for side, (ank, toe) in enumerate(((7, 10), (8, 11))):
        phase = (t + 0.5 * side) % 1.0
        stance = phase < 0.5
        # the foot's own offset from the body along z: planted, it moves back at the body's speed
        # (times 1 - glide); swinging, it comes forward again
        back = np.where(stance, -(1 - glide) * speed * (phase - 0.25),
                        (1 - glide) * speed * (phase - 0.75))
        lift = np.where(stance, 0.0, 0.1 * np.sqrt(np.abs(np.sin(np.pi * (phase - 0.5) / 0.5))))
        for k in (ank, toe):
            j[:, k, 2] += back
            j[:, k, 1] += lift
    return j


def test_step_share_tells_steps_from_a_glide():
    walk = _walker()
    # planted feet stay put: nearly all the travel is steps (the frames where a swing starts or ends,
    # both feet on the floor, share the soft minimum with the swinging foot)
    assert 0.8 < PH.step_share(walk[None]) <= 1.0
    assert PH.physics_stats(walk)["step_share"] == pytest.approx(PH.step_share(walk[None]))
    slide = standing(61)
    slide[..., 2] += np.arange(61)[:, None] / FPS * 1.0                    # the whole body glides at 1 m/s
    assert PH.step_share(slide[None]) == pytest.approx(0.0, abs=1e-9)
    half = _walker(glide=0.5)                                              # planted feet slide at half speed
    assert 0.35 < PH.step_share(half[None]) < 0.65
    assert PH.step_share(standing()[None]) is None                        # standing still: no travel
    assert PH.physics_stats(standing())["step_share"] is None
    # a summary's worst step share is the smallest
    s = PH.summarize([{**PH.physics_stats(walk), "name": "walk"}, {**PH.physics_stats(slide), "name": "slide"}])
    assert s["worst_take"]["step_share"] == "slide" and s["worst"]["step_share"] == pytest.approx(0.0, abs=1e-9)


def test_rigid_skeleton_has_zero_limb_variation_and_a_stretched_bone_has_its_own():
    T = 40
    base = rest_joints()
    ang = np.linspace(0, 3, T)
    j = np.einsum("tij,kj->tki", rot_y(ang), base) + np.linspace(0, 2, T)[:, None, None]
    m, mx = PH.limb_length_variation(j[None])
    assert m == pytest.approx(0.0, abs=1e-12) and mx == pytest.approx(0.0, abs=1e-12)
    # shin of the left leg (knee 4 -> ankle 7, and its subtree) alternately 10 % longer and shorter
    s = np.where(np.arange(T) % 2 == 0, 1.1, 0.9)
    k = j.copy()
    d = k[:, 7] - k[:, 4]
    shift = d * (s[:, None] - 1.0)
    k[:, [7, 10]] += shift[:, None, :]
    _, mx = PH.limb_length_variation(k[None])
    assert mx == pytest.approx(0.1, rel=1e-9)                      # std / mean of 1.1, 0.9, ... = 0.1


def test_jitter_is_the_acceleration():
    T, a = 30, 2.0
    t = np.arange(T) / FPS
    j = standing(T)
    assert PH.jitter(j[None]) == pytest.approx(0.0, abs=1e-9)
    j[..., 2] += 0.5 * a * t[:, None] ** 2                          # constant acceleration 2 m/s^2
    assert PH.jitter(j[None]) == pytest.approx(a, rel=1e-6)


def test_gaussian_smooth_keeps_straight_lines_and_damps_fast_wobble():
    for n in (1, 2, 5, 40):                                          # shorter and longer than the kernel
        t = np.arange(float(n))
        line = np.stack([0.03 * t + 1.0, -t], axis=1)
        assert np.allclose(PH.gaussian_smooth(line, 2.0, axis=0), line, atol=1e-12)
    t = np.arange(200.0)
    wobble = np.sin(2 * np.pi * t / 6.0)                             # 5 Hz at 30 fps: the Gaussian's gain exp(-2 pi^2 s^2 f^2)
    gain = np.exp(-2 * np.pi ** 2 * 4.0 / 36.0)
    mid = PH.gaussian_smooth(wobble, 2.0, axis=0)[30:-30]
    assert mid.std() / wobble[30:-30].std() == pytest.approx(gain, rel=0.02)
    with pytest.raises(ValueError, match="sigma"):
        PH.gaussian_smooth(wobble, 0.0, axis=0)


def test_pelvis_sway_is_slow_ground_acceleration_not_noise_or_a_straight_walk():
    T = 181                                                          # 6 s: the rocking below ends where it starts
    t = np.arange(T) / FPS
    j = standing(T)
    j[..., 2] += 1.2 * t[:, None]                                    # a straight walk at 1.2 m/s: no sway
    assert PH.pelvis_sway(j[None]) == pytest.approx(0.0, abs=1e-9)
    sway = j.copy()                                                  # the body rocks sideways, 0.05 m at 1 Hz
    sway[..., 0] += 0.05 * np.sin(2 * np.pi * t)[:, None]
    gain = np.exp(-2 * np.pi ** 2 * 2.0 ** 2 / 30.0 ** 2)            # the Gaussian's (2 frames) at 1 Hz: 0.92
    expect = 0.05 * (2 * np.pi) ** 2 * 2 / np.pi * gain              # mean |a| of a sine
    assert PH.pelvis_sway(sway[None]) == pytest.approx(expect, rel=0.03)
    noisy = j.copy()                                                  # frame-to-frame noise: jitter sees it, sway hardly
    noisy[:, 0, :] += np.random.default_rng(0).normal(0.0, 0.003, size=(T, 3))
    assert PH.jitter(noisy[None, :, :1]) > 5.0 and PH.pelvis_sway(noisy[None]) < 0.1 * PH.jitter(noisy[None, :, :1])
    up = j.copy()
    up[..., 1] += 0.3 * np.sin(2 * np.pi * t / 2.5)[:, None]         # squatting up and down is not sway
    assert PH.pelvis_sway(up[None]) == pytest.approx(0.0, abs=1e-9)
    assert np.isnan(PH.pelvis_sway(j[None, :2]))
    assert PH.physics_stats(sway)["pelvis_sway_m_s2"] == pytest.approx(PH.pelvis_sway(sway[None]))


def test_floor_penetration_and_floating():
    j = standing(10, lift=0.0)
    j[2:6, :, 1] -= 0.05                                            # 4 of 10 frames 5 cm under the floor
    s = PH.physics_stats(j)
    assert s["floor_penetration_max_m"] == pytest.approx(0.05)
    assert s["floor_penetration_share"] == pytest.approx(0.4)
    assert s["floor_penetration_mean_m"] == pytest.approx(0.05 * 0.4)
    f = standing(10, lift=0.0)
    f[:3, :, 1] += 0.3                                              # 3 of 10 frames 30 cm up
    s = PH.physics_stats(f)
    assert s["floating_share"] == pytest.approx(0.3)
    assert s["floating_mean_m"] == pytest.approx(0.09)
    assert s["floor_penetration_max_m"] == 0.0


def test_two_capsules_at_a_known_overlap_give_that_depth():
    # two parallel vertical segments 0.20 m apart, radii r_a + r_b: depth = r_a + r_b - 0.20
    p1, q1 = np.array([0.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    p2, q2 = np.array([0.2, 0.5, 0.0]), np.array([0.2, 2.0, 0.0])
    assert B.segment_distance(p1, q1, p2, q2) == pytest.approx(0.2)
    # crossing segments at a known distance, end point against a segment, two points
    assert B.segment_distance(np.array([-1.0, 0, 0]), np.array([1.0, 0, 0]),
                              np.array([0.3, 0.07, -1]), np.array([0.3, 0.07, 1])) == pytest.approx(0.07)
    assert B.segment_distance(np.array([0.0, 0, 0]), np.array([1.0, 0, 0]),
                              np.array([1.5, 0.0, 0]), np.array([1.5, 0.0, 0])) == pytest.approx(0.5)
    assert B.segment_distance(np.array([0.0, 0, 0]), np.array([0.0, 0, 0]),
                              np.array([0.0, 0.3, 0.4]), np.array([0.0, 0.3, 0.4])) == pytest.approx(0.5)
    # the same with the capsules of two people: person 2's torso 0.20 m from person 1's
    ja, jb = np.zeros((22, 3)), np.zeros((22, 3))
    ja[[0, 6, 12]] = [[0, 1, 0], [0, 1.3, 0], [0, 1.5, 0]]
    jb[[0, 6, 12]] = [[0.2, 1, 0], [0.2, 1.3, 0], [0.2, 1.5, 0]]
    lo = B.CAPSULE_NAMES.index("lower_torso")
    depth, _, _ = B.capsule_overlaps(ja, jb, [lo], [lo])
    assert depth[0, 0] == pytest.approx(2 * B.CAPSULE_RADII[lo] - 0.2)


def _brute_depth(ja, jb, n=400):
    """Deepest body-capsule overlap from densely sampled capsule axes (an independent reference)."""
    u = np.linspace(0, 1, n)[:, None]
    best = -np.inf
    for a in B.BODY_CAPSULES:
        pa = ja[B.CAPSULE_A[a]] + u * (ja[B.CAPSULE_B[a]] - ja[B.CAPSULE_A[a]])
        for b in B.BODY_CAPSULES:
            pb = jb[B.CAPSULE_A[b]] + u * (jb[B.CAPSULE_B[b]] - jb[B.CAPSULE_A[b]])
            d = np.sqrt(((pa[:, None] - pb[None]) ** 2).sum(-1)).min()
            best = max(best, B.CAPSULE_RADII[a] + B.CAPSULE_RADII[b] - d)
    return max(best, 0.0)


def test_body_overlap_matches_a_sampled_reference():
    rng = np.random.default_rng(0)
    a = standing(3)
    b = np.einsum("ij,tkj->tki", rot_y(np.pi), standing(3))        # facing person 1
    b[0] += [0.05, 0.0, 0.25]
    b[1] += [0.05, 0.1, 0.2]
    b[2] += [0.0, 0.0, 3.0]                                           # far apart: no overlap
    b += rng.normal(0, 0.02, b.shape)
    got = PH.body_overlap_depth(np.stack([a, b]))
    ref = [_brute_depth(a[t], b[t]) for t in range(3)]
    assert got == pytest.approx(ref, abs=2e-3)
    assert got[0] > 0.05 and got[2] == 0.0


def test_joint_in_torso_and_pelvis_gap():
    T = 10
    a = standing(T)
    b = standing(T)
    b[..., 2] += 1.5                                                  # 1.5 m in front
    s = PH.physics_stats(np.stack([a, b]))
    assert s["joint_in_torso_share"] == 0.0
    assert s["pelvis_gap_min_m"] == pytest.approx(1.5) and s["pelvis_gap_median_m"] == pytest.approx(1.5)
    assert s["penetration_max_m"] == 0.0 and s["penetration_share"] == 0.0
    b[3:6, 21] = a[3:6, 6] + [0.0, 0.0, 0.05]                         # person 2's wrist 5 cm from spine2
    b[8, 0] = a[8, 0] + [0.0, 0.0, 0.4]                              # one frame with the pelvises 0.4 m apart
    s = PH.physics_stats(np.stack([a, b]))
    assert s["joint_in_torso_share"] == pytest.approx(0.3)
    assert s["pelvis_gap_min_m"] == pytest.approx(0.4)


def test_single_person_and_bad_input():
    s = PH.physics_stats(standing())
    assert s["people"] == 1 and s["penetration_max_m"] is None and s["pelvis_gap_min_m"] is None
    with pytest.raises(ValueError, match="joints"):
        PH.physics_stats(np.zeros((5, 21, 3)))
    with pytest.raises(ValueError, match="NaN"):
        PH.physics_stats(np.full((5, 22, 3), np.nan))
    with pytest.raises(ValueError, match="fps"):
        PH.physics_stats(standing(), fps=0)


def test_summary_mean_and_worst():
    rows = [{"name": "a", "frames": 10, **{k: 1.0 for k in PH.STAT_KEYS}},
            {"name": "b", "frames": 30, **{k: 3.0 for k in PH.STAT_KEYS}}]
    s = PH.summarize(rows)
    assert s["mean"]["jitter_m_s2"] == pytest.approx(2.5)             # frame-weighted
    assert s["worst"]["jitter_m_s2"] == 3.0 and s["worst_take"]["jitter_m_s2"] == "b"
    assert s["worst"]["pelvis_gap_min_m"] == 1.0 and s["worst_take"]["pelvis_gap_min_m"] == "a"


def test_segment_stats_are_the_statistics_of_each_segments_frames():
    T = 40
    a, b = standing(T), standing(T)
    b[..., 0] += 1.0
    t = np.arange(T) / FPS
    b[20:, :, 2] += 0.5 * 3.0 * (t[20:, None] - t[20]) ** 2      # person 2 accelerates in segment 2 only
    j = np.stack([a, b])
    segs = PH.segment_stats(j, [0, 20, T], ["stand", "run off"])
    assert [(s["segment"], s["caption"], s["start"], s["frames"]) for s in segs] == [
        (0, "stand", 0, 20), (1, "run off", 20, 20)]
    assert segs[0]["jitter_m_s2"] == pytest.approx(0.0, abs=1e-9)
    assert segs[1]["jitter_m_s2"] == pytest.approx(PH.physics_stats(j[:, 20:])["jitter_m_s2"], rel=1e-12)
    assert segs[1]["jitter_m_s2"] == pytest.approx(3.0 / 2, rel=1e-6)    # one of the two people moves
    assert set(PH.SEGMENT_KEYS) <= set(segs[1])
    summ = PH.summarize_segments([{"segments": segs}, {"segments": PH.segment_stats(j[:, ::-1], [0, 20, T])}])
    assert [s["takes"] for s in summ] == [2, 2] and summ[0]["caption"] == "stand"
    assert summ[0]["worst"]["jitter_m_s2"] == pytest.approx(3.0 / 2, rel=1e-6)   # reversed: the run first
    for bad in ([0, T], [0, 20, T + 1], [5, 20, T], [0, 30, 20, T]):
        if len(bad) == 2:
            assert len(PH.segment_stats(j, bad)) == 1
            continue
        with pytest.raises(ValueError, match="boundaries"):
            PH.segment_stats(j, bad)


def _write_motion(path, joints):
    np.savez_compressed(path, joints=joints.astype(np.float32), fps=np.int32(30))


def test_cli_physics_on_motion_files(tmp_path, capsys):
    a = standing(20)
    b = standing(20)
    b[..., 0] += 1.0
    b[..., 2] += np.arange(20)[:, None] / FPS * 1.0
    _write_motion(tmp_path / "m.npz", np.stack([a, b]))
    _write_motion(tmp_path / "still.npz", np.stack([a, a + [0.0, 0.0, 2.0]]))
    assert main(["eval", "physics", "--motion", str(tmp_path / "m.npz"), str(tmp_path / "still.npz")]) == 0
    out = json.loads(capsys.readouterr().out)
    t0, t1 = out["takes"]
    assert t0["name"] == "m" and t0["skating_m_s"] == pytest.approx(0.5, abs=1e-5)   # one of two moves
    assert t1["skating_m_s"] == pytest.approx(0.0, abs=1e-6)
    assert out["summary"]["worst"]["skating_m_s"] == pytest.approx(0.5, abs=1e-5)
    assert out["summary"]["worst_take"]["pelvis_gap_min_m"] == "m"


def test_cli_physics_reports_each_segment_of_a_take(tmp_path, capsys):
    a, b = standing(30), standing(30)
    b[..., 0] += 1.0
    b[15:, :, 2] += np.arange(15)[:, None] / FPS * 1.0            # person 2 walks off in segment 2
    np.savez_compressed(tmp_path / "two.npz", joints=np.stack([a, b]).astype(np.float32), fps=np.int32(30),
                        boundaries=np.array([0, 15, 30], dtype=np.int32), captions=np.array(["stand", "walk"]))
    _write_motion(tmp_path / "one.npz", np.stack([a, b]))
    assert main(["eval", "physics", "--motion", str(tmp_path / "two.npz"), str(tmp_path / "one.npz")]) == 0
    out = json.loads(capsys.readouterr().out)
    two, one = out["takes"]
    assert "segments" not in one                                  # one segment: the take's own row says it all
    assert [s["caption"] for s in two["segments"]] == ["stand", "walk"]
    assert two["segments"][0]["skating_m_s"] == pytest.approx(0.0, abs=1e-6)
    assert two["segments"][1]["skating_m_s"] == pytest.approx(0.5, abs=1e-5)   # one of two people slides
    assert [s["segment"] for s in out["summary"]["segments"]] == [0, 1]
    assert out["summary"]["segments"][1]["worst"]["skating_m_s"] == pytest.approx(0.5, abs=1e-5)


def test_cli_physics_errors(tmp_path, capsys):
    assert main(["eval", "physics", "--generate"]) == 2
    assert "--timeline" in capsys.readouterr().err
    assert main(["eval", "physics", "--motion", str(tmp_path / "nope.npz")]) == 2
    assert main(["eval", "physics", "--bvh", "a.bvh", "b.bvh", "c.bvh"]) == 2
    assert "one file" in capsys.readouterr().err


def test_real_cmu_pairs_are_clean(shared_data, capsys):
    pairs = shared_data / "cmu" / "pairs"
    assert main(["eval", "physics", "--bvh", str(pairs / "22_14_30fps.bvh"), str(pairs / "23_14_30fps.bvh")]) == 0
    s = json.loads(capsys.readouterr().out)["takes"][0]
    assert s["people"] == 2 and s["frames"] > 150
    assert s["limb_length_variation_max"] < 1e-6                     # a BVH skeleton is rigid
    assert s["floor_penetration_share"] == 0.0 and s["joint_in_torso_share"] == 0.0
    assert s["penetration_max_m"] == 0.0
    assert 1.0 < s["pelvis_gap_min_m"] < 1.4                         # PAIRS.tsv: root gap 1.20 - 1.25 m
    assert s["jitter_m_s2"] < 8.0 and s["skating_m_s"] < 0.4
    assert s["step_share"] is None                                    # squats in place: no travel
    assert s["pelvis_sway_m_s2"] < 0.6                                # ... and hardly any sway (0.36)
