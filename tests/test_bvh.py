"""BVH parser and forward kinematics, bone maps, and the CMU loaders (on ../shared/data when present)."""
import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from intercmdm_core.motion import bonemap
from intercmdm_core.motion import features as F
from intercmdm_core.data import bvh as B
from intercmdm_core.data import cmu
from intercmdm_core.motion.skeleton import JOINT_INDEX, JOINT_NAMES

CMU_UNIT = 0.056444
ROT = ("Zrotation", "Yrotation", "Xrotation")
POS_ROT = ("Xposition", "Yposition", "Zposition") + ROT


def write_bvh(path, joints, frames, frame_time=1 / 30):
    """joints: [(name, parent_name or None, offset, channels, end_site or None)], depth-first."""
    children = {}
    for j in joints:
        children.setdefault(j[1], []).append(j)
    lines = ["HIERARCHY"]

    def emit(j, depth):
        name, parent, off, chans, end = j
        ind = "\t" * depth
        lines.append(f"{ind}{'ROOT' if parent is None else 'JOINT'} {name}")
        lines.append(ind + "{")
        lines.append(f"{ind}\tOFFSET {off[0]:.6f} {off[1]:.6f} {off[2]:.6f}")
        lines.append(f"{ind}\tCHANNELS {len(chans)} {' '.join(chans)}")
        for c in children.get(name, []):
            emit(c, depth + 1)
        if end is not None:
            lines.extend([f"{ind}\tEnd Site", ind + "\t{",
                          f"{ind}\t\tOFFSET {end[0]:.6f} {end[1]:.6f} {end[2]:.6f}", ind + "\t}"])
        lines.append(ind + "}")

    emit(children[None][0], 0)
    frames = np.atleast_2d(frames)
    lines += ["MOTION", f"Frames: {len(frames)}", f"Frame Time: {frame_time:.7f}"]
    lines += [" ".join(f"{v:.6f}" for v in row) for row in frames]
    Path(path).write_text("\n".join(lines) + "\n")
    return Path(path)


def cmu_like_skeleton():
    """A CMU-style 25-joint skeleton with MotionBuilder names, offsets in CMU units (as in the
    cgspeed files), T-pose at zero rotations, left at +X, facing +Z."""
    sk = [("Hips", None, (0, 0, 0), POS_ROT, None)]
    for side, s in (("Left", 1), ("Right", -1)):
        L = side[0]
        sk += [(f"{L}HipJoint", "Hips", (0, 0, 0), ROT, None),
               (f"{side}UpLeg", f"{L}HipJoint", (1.38 * s, -1.79, 0.87), ROT, None),
               (f"{side}Leg", f"{side}UpLeg", (2.55 * s, -7.0, 0), ROT, None),
               (f"{side}Foot", f"{side}Leg", (2.6 * s, -7.14, 0), ROT, None),
               (f"{side}ToeBase", f"{side}Foot", (0.18 * s, -0.51, 1.96), ROT, (0, 0, 1.02))]
    sk += [("LowerBack", "Hips", (0, 0, 0), ROT, None),
           ("Spine", "LowerBack", (-0.02, 2.24, -0.19), ROT, None),
           ("Spine1", "Spine", (0.08, 2.25, -0.04), ROT, None),
           ("Neck", "Spine1", (0, 0, 0), ROT, None),
           ("Neck1", "Neck", (-0.12, 1.56, 0.25), ROT, None),
           ("Head", "Neck1", (0.07, 1.6, -0.17), ROT, (0.03, 1.61, -0.09))]
    for side, s in (("Left", 1), ("Right", -1)):
        sk += [(f"{side}Shoulder", "Spine1", (0, 0, 0), ROT, None),
               (f"{side}Arm", f"{side}Shoulder", (3.48 * s, 0.56, -0.72), ROT, None),
               (f"{side}ForeArm", f"{side}Arm", (5.38 * s, 0, 0), ROT, None),
               (f"{side}Hand", f"{side}ForeArm", (3.33 * s, 0, 0), ROT, (0.7 * s, 0, 0))]
    return sk


def rest_positions(skeleton):
    pos = {}
    for name, parent, off, _, _ in skeleton:
        pos[name] = (np.zeros(3) if parent is None else pos[parent]) + np.asarray(off, float)
    return pos


def cmu_like_frames(n, root_x=None):
    """n frames of the CMU-like skeleton: zero rotations, root at (x, 17, 0) units."""
    nch = 6 + 3 * (len(cmu_like_skeleton()) - 1)
    fr = np.zeros((n, nch))
    fr[:, 1] = 17.0
    fr[:, 0] = np.arange(n) * 0.5 if root_x is None else root_x
    return fr


# ----------------------------------------------------------------------------- parser and FK

def test_fk_on_a_hand_checkable_file(tmp_path):
    sk = [("root", None, (0, 0, 0), POS_ROT, None),
          ("A", "root", (0, 10, 0), ("Zrotation", "Xrotation", "Yrotation"), None),
          ("B", "A", (0, 0, 5), (), (0, 0, 1))]
    frames = np.array([
        [1, 2, 3, 0, 0, 0, 0, 0, 0],
        [1, 2, 3, 90, 0, 0, 0, 90, 0],     # root Rz(90); A: Rz(0) Rx(90) Ry(0)
        [0, 0, 0, 0, 0, 0, 90, 90, 0],     # A: Rz(90) @ Rx(90): order matters
        [0, 0, 0, 0, 90, 0, 0, 0, 0],      # root Ry(90) (root order Z, Y, X)
    ], dtype=float)
    b = B.read_bvh(write_bvh(tmp_path / "tiny.bvh", sk, frames))
    assert b.names == ["root", "A", "B"] and list(b.parents) == [-1, 0, 1]
    assert b.channels[1] == ("Zrotation", "Xrotation", "Yrotation") and b.channels[2] == ()
    assert b.fps == 30.0 and b.num_frames == 4
    pos, ends = B.forward_kinematics(b, with_end_sites=True)
    expect = np.array([
        [[1, 2, 3], [1, 12, 3], [1, 12, 8]],
        [[1, 2, 3], [-9, 2, 3], [-4, 2, 3]],      # A = root + Rz90 (0,10,0); B = A + Rz90 Rx90 (0,0,5)
        [[0, 0, 0], [0, 10, 0], [5, 10, 0]],      # Rz90 Rx90 (0,0,5) = Rz90 (0,-5,0) = (5,0,0)
        [[0, 0, 0], [0, 10, 0], [5, 10, 0]],      # Ry90 (0,0,5) = (5,0,0)
    ], dtype=float)
    np.testing.assert_allclose(pos, expect, atol=1e-9)
    np.testing.assert_allclose(ends[2][:, 0], [[1, 12, 9], [-3, 2, 3], [6, 10, 0], [6, 10, 0]],
                               atol=1e-9)


def test_load_bvh_joints_units_bone_map_and_rest_pose(tmp_path):
    sk = cmu_like_skeleton()
    path = write_bvh(tmp_path / "t.bvh", sk, cmu_like_frames(3))
    joints, info = B.load_bvh_joints(path)
    assert info["bone_map"] == "cmu_bvh" and info["bone_map_score"] == 1.0
    assert info["units_to_m"] == CMU_UNIT and info["frames"] == 3 and info["source_fps"] == 30.0
    assert joints.shape == (3, 22, 3)
    rest = rest_positions(sk)
    bones = bonemap.resolve("cmu_bvh", [s[0] for s in sk])
    assert bones["neck"] == "Neck1" and bones["spine3"] == "Spine1" and bones["left_foot"] == "LeftToeBase"
    for k, name in enumerate(JOINT_NAMES):
        want = (rest[bones[name]] + [0, 17.0, 0]) * CMU_UNIT
        np.testing.assert_allclose(joints[0, k], want, atol=1e-9)
    np.testing.assert_allclose(joints[2, 0], [1.0 * CMU_UNIT, 17 * CMU_UNIT, 0], atol=1e-9)
    # a T-pose with left at +X faces +Z
    np.testing.assert_allclose(F.facing_direction(joints[0]), [0, 0, 1], atol=1e-9)
    # overrides: units, dropping the first frame, an explicit bone-map dict
    j2, info2 = B.load_bvh_joints(path, bone_map=bonemap.find_bone_map("cmu_bvh"),
                                  units_to_m=0.01, drop_first_frame=True)
    assert info2["frames"] == 2 and info2["dropped_first_frame"]
    np.testing.assert_allclose(j2[0, 0], [0.005, 0.17, 0.0], atol=1e-12)


def test_resampling_60_to_30_and_non_integer_ratios(tmp_path):
    n = 121
    x = np.arange(n) * 0.25                                          # root moves 0.25 units / frame
    path = write_bvh(tmp_path / "s60.bvh", cmu_like_skeleton(), cmu_like_frames(n, x), 1 / 60)
    joints, info = B.load_bvh_joints(path, target_fps=30)
    assert info["source_fps"] == 60.0 and info["fps"] == 30.0
    assert joints.shape[0] == 61 and info["frames"] == 61 and info["source_frames"] == 121
    np.testing.assert_allclose(joints[:, 0, 0], np.arange(61) * 0.5 * CMU_UNIT, atol=1e-9)
    # 50 -> 30 fps interpolates linearly between source frames
    y = np.sin(np.arange(11))[:, None]
    r = B.resample(y, 50, 30)
    assert r.shape == (7, 1)                                         # floor(10 * 0.6) + 1
    u = np.arange(7) * 50 / 30
    np.testing.assert_allclose(r[:, 0], np.interp(u, np.arange(11), y[:, 0]), atol=1e-12)
    np.testing.assert_array_equal(B.resample(y, 30, 30), y)
    with pytest.raises(ValueError, match="fps"):
        B.resample(y, 0, 30)


BROKEN = {
    "no_motion.bvh": "HIERARCHY\nROOT a\n{\n OFFSET 0 0 0\n CHANNELS 3 Xrotation Yrotation Zrotation\n}\n",
    "bad_start.bvh": "hello world\nMOTION\nFrames: 1\nFrame Time: 0.1\n0 0 0\n",
    "truncated.bvh": ("HIERARCHY\nROOT a\n{\n OFFSET 0 0 0\n CHANNELS 3 Xrotation Yrotation Zrotation\n}\n"
                      "MOTION\nFrames: 3\nFrame Time: 0.0333\n0 0 0\n1 1 1\n"),
    "bad_number.bvh": ("HIERARCHY\nROOT a\n{\n OFFSET 0 0 0\n CHANNELS 3 Xrotation Yrotation Zrotation\n}\n"
                       "MOTION\nFrames: 2\nFrame Time: 0.0333\n0 0 0\n1 nan? 1\n"),
    "bad_channel.bvh": ("HIERARCHY\nROOT a\n{\n OFFSET 0 0 0\n CHANNELS 3 Xrotation Wrotation Zrotation\n}\n"
                        "MOTION\nFrames: 1\nFrame Time: 0.0333\n0 0 0\n"),
    "unclosed.bvh": "HIERARCHY\nROOT a\n{\n OFFSET 0 0 0\n CHANNELS 3 Xrotation Yrotation Zrotation\n",
    "zero_time.bvh": ("HIERARCHY\nROOT a\n{\n OFFSET 0 0 0\n CHANNELS 3 Xrotation Yrotation Zrotation\n}\n"
                      "MOTION\nFrames: 1\nFrame Time: 0\n0 0 0\n"),
    "empty.bvh": "",
}


@pytest.mark.parametrize("name", sorted(BROKEN))
def test_broken_files_raise_value_error_naming_the_file(tmp_path, name):
    p = tmp_path / name
    p.write_text(BROKEN[name])
    with pytest.raises(ValueError, match=name.replace(".", r"\.")):
        B.read_bvh(p)


def test_unreadable_or_unknown_files_raise_value_error(tmp_path):
    with pytest.raises(ValueError, match="missing.bvh"):
        B.read_bvh(tmp_path / "missing.bvh")
    (tmp_path / "bin.bvh").write_bytes(b"\x00\x01\x02HIERARCHY")
    with pytest.raises(ValueError, match="binary"):
        B.read_bvh(tmp_path / "bin.bvh")
    sk = [("root", None, (0, 0, 0), POS_ROT, None), ("thing", "root", (0, 1, 0), ROT, (0, 1, 0))]
    p = write_bvh(tmp_path / "robot.bvh", sk, np.zeros((2, 9)))
    with pytest.raises(ValueError, match="robot.bvh"):
        B.load_bvh_joints(p)
    one = write_bvh(tmp_path / "one.bvh", cmu_like_skeleton(), cmu_like_frames(1))
    with pytest.raises(ValueError, match="usable frame"):
        B.load_bvh_joints(one)


# ----------------------------------------------------------------------------- bone maps

def test_bone_map_presets_validate_and_detect():
    assert {"cmu_bvh", "cc_base"} <= set(bonemap.list_bone_maps())
    for name in ("cmu_bvh", "cc_base"):
        bm = bonemap.find_bone_map(name)
        assert bm["name"] == name and set(bm["joints"]) == set(JOINT_NAMES)
        assert all(isinstance(v, list) and v for v in bm["joints"].values())
    assert bonemap.find_bone_map("cmu_bvh")["units_to_m"] == CMU_UNIT
    assert bonemap.find_bone_map("cc_base")["drop_first_frame"] is True
    mb = [s[0] for s in cmu_like_skeleton()]
    assert bonemap.auto_detect(mb) == ("cmu_bvh", 1.0)
    asf = ["hip", "lhipjoint", "lfemur", "ltibia", "lfoot", "ltoes", "rhipjoint", "rfemur", "rtibia",
           "rfoot", "rtoes", "lowerback", "upperback", "thorax", "lowerneck", "upperneck", "head",
           "lclavicle", "lhumerus", "lradius", "lwrist", "rclavicle", "rhumerus", "rradius", "rwrist"]
    assert bonemap.auto_detect(asf) == ("cmu_bvh", 1.0)
    assert bonemap.resolve("cmu_bvh", asf)["spine2"] == "upperback"
    cc = list(bonemap.find_bone_map("cc_base")["joints"].values())
    cc_names = [v[0] for v in cc] + ["CC_Base_L_ToeBaseShareBone", "RL_BoneRoot"]
    assert bonemap.auto_detect(cc_names) == ("cc_base", 1.0)
    assert bonemap.auto_detect(["foo", "bar"]) == (None, 0.0)
    # case and namespace differences still resolve, at a slightly lower score
    ns = ["mixamorig:" + n.lower() for n in mb]
    name, score = bonemap.auto_detect(ns)
    assert name == "cmu_bvh" and score == pytest.approx(0.99)
    assert bonemap.resolve("cmu_bvh", ns)["pelvis"] == "mixamorig:hips"


def test_bone_map_errors_name_the_problem(tmp_path):
    bm = json.loads((bonemap.BONE_MAP_DIR / "cmu_bvh.json").read_text())
    names = [s[0] for s in cmu_like_skeleton() if s[0] not in ("LeftHand", "Neck1")]
    with pytest.raises(ValueError, match=r"neck .*left_wrist|left_wrist.*neck"):
        bonemap.resolve(bm, names)
    bad = dict(bm, joints={k: v for k, v in bm["joints"].items() if k != "head"})
    with pytest.raises(ValueError, match="head"):
        bonemap.validate_bone_map(bad)
    with pytest.raises(ValueError, match="elbow_left"):
        bonemap.validate_bone_map(dict(bm, joints=dict(bm["joints"], elbow_left="x")))
    with pytest.raises(ValueError, match="joints.pelvis"):
        bonemap.validate_bone_map(dict(bm, joints=dict(bm["joints"], pelvis=[])))
    with pytest.raises(ValueError, match="units_to_m"):
        bonemap.validate_bone_map(dict(bm, units_to_m=-1.0))
    with pytest.raises(ValueError, match="no_such_map"):
        bonemap.find_bone_map("no_such_map")
    (tmp_path / "broken.json").write_text("{not json")
    with pytest.raises(ValueError, match="broken.json"):
        bonemap.find_bone_map("broken", path=tmp_path)
    # a custom directory is searched instead of presets/, and broken presets are skipped
    (tmp_path / "mine.json").write_text(json.dumps(dict(bm, name="mine")))
    assert bonemap.list_bone_maps(tmp_path) == ["broken", "mine"]
    assert bonemap.auto_detect([s[0] for s in cmu_like_skeleton()], path=tmp_path) == ("mine", 1.0)
    assert bonemap.find_bone_map(str(tmp_path / "mine.json"))["name"] == "mine"


def test_bonemap_imports_without_numpy_or_torch():
    code = ("import sys; import intercmdm_core.motion.bonemap as b; "
            "assert 'numpy' not in sys.modules and 'torch' not in sys.modules, sorted(sys.modules); "
            "print(len(b.list_bone_maps()))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0, out.stderr
    assert int(out.stdout) >= 2


# ----------------------------------------------------------------------------- CMU loaders, synthetic

def _fake_cmu(tmp_path):
    root = tmp_path / "cmu"
    (root / "pairs").mkdir(parents=True)
    (root / "single").mkdir()
    sk = cmu_like_skeleton()
    write_bvh(root / "pairs" / "a.bvh", sk, cmu_like_frames(10))
    fb = cmu_like_frames(10)
    fb[:, 0] += 20.0                                     # person B 20 units (1.13 m) to the side
    fb[:, 4] = 180.0                                     # turned around (Yrotation of the root)
    write_bvh(root / "pairs" / "b.bvh", sk, fb)
    (root / "pairs" / "bad.bvh").write_text(BROKEN["truncated.bvh"])
    (root / "pairs" / "PAIRS.tsv").write_text(
        "trial\tdescription\tfile_A\tfile_B\n01\tface each other\ta.bvh\tb.bvh\n"
        "02\tbroken\ta.bvh\tbad.bvh\n")
    for i, n in enumerate((30, 50)):
        write_bvh(root / "single" / f"s{i}.bvh", sk, cmu_like_frames(n), 1 / 60)
    (root / "single" / "bad.bvh").write_bytes(b"\x00garbage")
    (root / "single" / "unlisted.bvh").write_text(BROKEN["empty.bvh"])
    (root / "single" / "CLIPS.tsv").write_text(
        "file\tsubject\ttrial\tdescription\tframes\tfps\tseconds\n"
        "s0.bvh\t1\t1\twalk\t30\t60\t0.5\ns1.bvh\t1\t2\tjump\t50\t60\t0.8\n"
        "bad.bvh\t1\t3\tbroken\t1\t60\t0\nmissing.bvh\t1\t4\tgone\t1\t60\t0\n")
    return root


def test_data_check_reports_and_skips_broken_files(tmp_path):
    root = _fake_cmu(tmp_path)
    rep = cmu.data_check(tmp_path)                       # the parent of cmu/ works too
    assert rep["pairs"]["sequences"] == 1 and rep["pairs"]["frames"] == 10
    assert [r["file"] for r in rep["pairs"]["rejected"]] == ["bad.bvh"]
    assert "truncated" in rep["pairs"]["rejected"][0]["reason"]
    s = rep["singles"]
    assert s["sequences"] == 2 and s["frames"] == 15 + 25 and s["minutes"] == round(40 / 1800, 3)
    reasons = {r["file"]: r["reason"] for r in s["rejected"]}
    assert set(reasons) == {"bad.bvh", "missing.bvh", "unlisted.bvh"}
    assert "binary" in reasons["bad.bvh"] and "cannot read" in reasons["missing.bvh"]
    assert "not listed" in reasons["unlisted.bvh"]
    with pytest.warns(UserWarning, match="bad.bvh"):
        pairs = cmu.load_cmu_pairs(root)
    p = pairs[0]
    assert p["joints"].shape == (2, 10, 22, 3) and p["features"].shape == (2, 9, 262)
    assert p["caption"] == "face each other" and p["mask"] is None and p["kind"] == "pair"
    # canonical pair: A at the origin facing +Z, B 1.13 m to its left (+X), turned to face -Z
    np.testing.assert_allclose(p["joints"][0, 0, 0, [0, 2]], [0, 0], atol=1e-6)
    np.testing.assert_allclose(F.facing_direction(p["joints"][0, 0].astype(float)), [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(F.facing_direction(p["joints"][1, 0].astype(float)), [0, 0, -1], atol=1e-6)
    np.testing.assert_allclose(p["joints"][1, 0, 0, [0, 2]], [20 * CMU_UNIT, 0], atol=1e-5)


def test_independent_pairs(tmp_path):
    root = _fake_cmu(tmp_path)
    with pytest.warns(UserWarning):
        singles = cmu.load_cmu_singles(root)
    assert [s["frames"] for s in singles] == [15, 25]
    rng = np.random.default_rng(0)
    out = cmu.independent_pairs(singles, rng, 6, max_frames=12)
    assert len(out) == 6
    for r in out:
        assert r["mask"] == "independent" and r["kind"] == "independent"
        assert r["joints"].shape == (2, 12, 22, 3) and r["features"].shape == (2, 11, 262)
        assert r["caption"] in ("one person walk; the other person jump",
                                "one person jump; the other person walk")
        j = r["joints"].astype(float)
        np.testing.assert_allclose(j[0, 0, 0, [0, 2]], [0, 0], atol=1e-6)
        assert abs(j[1, 0, 0, 0]) == pytest.approx(1.5, abs=1e-6) and abs(j[1, 0, 0, 2]) < 1e-6
        for person in (0, 1):
            np.testing.assert_allclose(F.facing_direction(j[person, 0]), [0, 0, 1], atol=1e-6)
    yawed = cmu.independent_pairs(singles, 1, 4, random_yaw=True)
    turns = [F.facing_direction(r["joints"][1, 0].astype(float))[2] for r in yawed]
    assert min(turns) < 0.999                              # person 2 is turned at least once
    with pytest.raises(ValueError, match="singles"):
        cmu.independent_pairs(singles[:1], rng, 1)


def _walker(heading, speed, frames, caption, name):
    """A column of 22 joints walking straight at `speed` m/s along `heading` (radians from +Z to +X)."""
    body = np.zeros((22, 3))
    body[:, 1] = np.linspace(0.05, 1.7, 22)
    body[:, 0] = np.linspace(-0.1, 0.1, 22)
    d = np.array([np.sin(heading), 0.0, np.cos(heading)])
    t = np.arange(frames)[:, None, None] / 30.0
    return {"joints": body[None] + t * speed * d + np.array([2.0, 0.3, -1.0]), "caption": caption,
            "name": name, "files": [name + ".bvh"]}


def test_side_walk_pairs():
    """Two straight walks of about the same speed, each turned to walk along +Z from the origin, the
    second set 0.7-0.9 m to a side; clips that are not straight walks, or too slow or fast for any
    mate, are not used; captions are the synchronized walk's phrasings in turn."""
    circle = _walker(0.0, 1.0, 90, "walk", "circle")
    ang = np.linspace(0, 2 * np.pi, 90)
    circle["joints"] = circle["joints"] * 0 + np.stack([np.sin(ang), 0 * ang, np.cos(ang)], 1)[:, None] \
        + np.linspace(0, 1.7, 22)[None, :, None] * np.array([0, 1, 0])
    singles = [_walker(0.7, 1.0, 80, "walk", "a"), _walker(-2.0, 1.1, 95, "slow walk", "b"),
               _walker(0.3, 2.5, 80, "brisk walk", "fast"), _walker(1.0, 1.0, 80, "jump", "jump"),
               _walker(0.0, 1.0, 40, "walk", "short"), circle]
    out = cmu.side_walk_pairs(singles, 0, 8, max_frames=70)
    shared, own1, own2 = cmu.PAIR_CAPTIONS["synchronized walk"]
    assert len(out) == 8
    for i, r in enumerate(out):
        assert set(r["name"][len("walk2:"):].split("+")) == {"a", "b"}
        assert r["mask"] is None and r["kind"] == "composed" and r["group"] == "pairs"
        assert r["joints"].shape == (2, 70, 22, 3) and r["features"].shape == (2, 69, 262)
        assert r["captions"] == [shared[i % 4]] and r["captions1"] == [own1[i % 2]] == r["captions2"]
        j = r["joints"].astype(float)
        np.testing.assert_allclose(j[0, 0, 0, [0, 2]], [0, 0], atol=1e-5)
        assert 0.7 <= abs(j[1, 0, 0, 0]) <= 0.9 and abs(j[1, 0, 0, 2]) < 1e-5
        for person in (0, 1):
            net = j[person, -1, 0] - j[person, 0, 0]
            assert abs(net[0]) < 1e-4 and net[2] > 2.0                 # straight ahead along +Z
            assert j[person, ..., 1].min() == pytest.approx(0.0, abs=1e-6)
    assert cmu.side_walk_pairs(singles[2:], 0, 3) == []              # no two qualifying walks
    with pytest.raises(ValueError, match="n must"):
        cmu.side_walk_pairs(singles, 0, -1)


# ----------------------------------------------------------------------------- the real CMU data

def _tsv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh, delimiter="\t"))


def test_real_cmu_pairs(shared_data):
    root = shared_data / "cmu"
    rows = _tsv(root / "pairs" / "PAIRS.tsv")
    pairs = cmu.load_cmu_pairs(root)
    assert len(pairs) == len(rows) == 5
    for p, row in zip(pairs, rows):
        j = p["joints"].astype(np.float64)
        T = int(row["frames"])
        assert j.shape == (2, T, 22, 3) and p["features"].shape == (2, T - 1, 262)
        assert p["caption"] == row["description"]
        for info in p["info"]:
            assert info["bone_map"] == "cmu_bvh" and info["source_fps"] == 30.0
        # person 1 faces +Z at frame 0, root at XZ = 0; each person on its own floor
        np.testing.assert_allclose(F.facing_direction(j[0, 0]), [0, 0, 1], atol=1e-5)
        np.testing.assert_allclose(j[0, 0, 0, [0, 2]], [0, 0], atol=1e-5)
        for person in (0, 1):
            assert j[person, ..., 1].min() == pytest.approx(0.0, abs=1e-6)
            feet = j[person][:, [7, 8, 10, 11], 1].min(axis=1)
            assert np.median(feet) < 0.05                                 # feet near the floor
            head = j[person, :, JOINT_INDEX["head"], 1].max()
            assert 1.3 < head < 1.9, head                                 # CMU head joint, metres
            leg = (np.linalg.norm(j[person, :, 1] - j[person, :, 4], axis=-1)
                   + np.linalg.norm(j[person, :, 4] - j[person, :, 7], axis=-1)).mean()
            assert 0.75 < leg < 1.0, leg
        # both people in one shared frame, in metres: root XZ gaps as PAIRS.tsv measured them
        gap = np.linalg.norm((j[0, :, 0] - j[1, :, 0])[:, [0, 2]], axis=-1)
        assert gap.min() == pytest.approx(float(row["root_gap_m_min"]), abs=0.01)
        assert gap.max() == pytest.approx(float(row["root_gap_m_max"]), abs=0.01)
    # the handshake: right hands meet, min 0.38 m at 1.0 s (PAIRS.tsv)
    hs = pairs[0]["joints"].astype(np.float64)
    d = np.linalg.norm(hs[0, :, 21] - hs[1, :, 21], axis=-1)
    assert d.min() == pytest.approx(0.38, abs=0.02) and abs(d.argmin() / 30 - 1.0) < 0.1
    # synchronized walk 20_05: person 1 walks forward (+Z) at about 1.22 m/s
    w = pairs[2]["joints"].astype(np.float64)
    speed = (w[0, -1, 0, 2] - w[0, 0, 0, 2]) / ((len(w[0]) - 1) / 30)
    assert speed == pytest.approx(1.22, abs=0.1)


def test_real_cmu_singles(shared_data):
    root = shared_data / "cmu" / "single"
    rows = {r["file"]: r for r in _tsv(root / "CLIPS.tsv")}
    for f in ("002_01.bvh", "006_06.bvh", "007_04.bvh", "005_02.bvh"):
        j, info = B.load_bvh_joints(root / f)
        src = int(rows[f]["frames"])
        assert info["bone_map"] == "cc_base" and info["source_fps"] == 60.0
        assert info["source_frames"] == src and info["dropped_first_frame"]
        assert j.shape == ((src - 2) // 2 + 1, 22, 3)                     # T-pose dropped, 60 -> 30
        jc, _ = F.canonicalize_single(j)
        np.testing.assert_allclose(F.facing_direction(jc[0]), [0, 0, 1], atol=1e-9)
        assert np.median(jc[:, [7, 8, 10, 11], 1].min(axis=1)) < 0.05
        assert 1.4 < jc[:, JOINT_INDEX["head"], 1].max() < 2.0
        # no jump between frames (subject 7's converter T-pose frame is gone)
        assert np.linalg.norm(np.diff(jc, axis=0), axis=-1).max() < 0.3
        disp = jc[-1, 0] - jc[0, 0]
        if f == "002_01.bvh":                                             # walk: forward, +Z
            assert disp[2] > 3.0 and abs(disp[0]) < 1.0
        if f == "006_06.bvh":                                             # backward dribble: -Z
            assert disp[2] < -3.0
    raw = B.forward_kinematics(B.read_bvh(root / "007_04.bvh"))
    assert np.linalg.norm(raw[1] - raw[0], axis=-1).max() * 0.01 > 1.0    # the T-pose jump is real


def test_real_data_check(shared_data):
    rep = cmu.data_check(shared_data / "cmu")
    assert rep["pairs"]["sequences"] == 5 and rep["pairs"]["people"] == 10
    assert rep["pairs"]["frames"] == 76 + 62 + 58 + 196 + 177
    assert rep["pairs"]["rejected"] == [] and rep["singles"]["rejected"] == []
    # SOURCES.md says 58 single clips; the folder and CLIPS.tsv hold 57
    assert rep["singles"]["sequences"] == 57
    assert rep["singles"]["minutes"] == pytest.approx(6.77, abs=0.02)
    assert rep["pairs"]["max_joint_step_m"] < 0.2 and rep["pairs"]["suspect"] == []
    # source glitches are reported, not dropped: 003_02's right wrist jumps 0.69 m in one frame
    suspect = {s["name"]: s for s in rep["singles"]["suspect"]}
    assert suspect["003_02"]["max_joint_step_m"] == pytest.approx(0.69, abs=0.02)
    assert "002_01" not in suspect


# ----------------------------------------------------------------------------- new skeletons

def test_virtual_bone_map_entries(tmp_path):
    """'a~b' is the midpoint of two joints, 'a@end' a joint's End Site; both resolve only when their
    bones exist, with the skeleton's own spelling."""
    sk = [("hip", None, (0, 0, 0), POS_ROT, None),
          ("abdomen", "hip", (0, 20, 0), ROT, None),
          ("lFoot", "hip", (10, -80, 0), ROT, (0, -4, 12))]
    frames = np.zeros((2, 12))
    frames[:, 1] = 90.0
    frames[1, 9] = 90.0          # lFoot turned 90 degrees about its local z on frame 1 (order Z Y X)
    bvh = B.read_bvh(write_bvh(tmp_path / "v.bvh", sk, frames))
    bones = {n: "hip" for n in JOINT_NAMES}
    bones.update(spine1="hip~abdomen", left_foot="lFoot@end", left_ankle="lFoot")
    j = B._mapped_joints(bvh, bones)
    np.testing.assert_allclose(j[:, JOINT_INDEX["spine1"]], [[0, 100, 0]] * 2, atol=1e-9)
    np.testing.assert_allclose(j[0, JOINT_INDEX["left_foot"]], [10, 6, 12], atol=1e-9)
    # Rz(90) maps (0, -4, 12) to (4, 0, 12)
    np.testing.assert_allclose(j[1, JOINT_INDEX["left_foot"]], [14, 10, 12], atol=1e-9)
    assert bonemap.virtual_parts("hip~abdomen") == ("mid", ["hip", "abdomen"])
    assert bonemap.virtual_parts("lFoot@end") == ("end", ["lFoot"])
    assert bonemap.virtual_parts("Spine") == ("bone", ["Spine"])
    assert bonemap._match(["HIP~Abdomen"], ["hip", "abdomen"]) == ("hip~abdomen", False)
    assert bonemap._match(["hip~chest"], ["hip", "abdomen"]) == (None, False)
    bad = dict(bones, left_foot="abdomen@end")
    with pytest.raises(ValueError, match="no End Site"):
        B._mapped_joints(bvh, bad)


def test_converter_tpose_lead_in_is_detected_and_dropped(tmp_path):
    """A T-pose frame and a fast blend out of it are dropped under "auto"; a clean start is kept."""
    sk = cmu_like_skeleton()
    clean = cmu_like_frames(40)
    tpose = clean.copy()
    tpose[0, 1] += 20.0               # frame 0 far away (a converter's T-pose)
    tpose[1, 1] += 10.0               # ... and one blend frame still moving fast
    f_clean = write_bvh(tmp_path / "clean.bvh", sk, clean, frame_time=1 / 120)
    f_t = write_bvh(tmp_path / "t.bvh", sk, tpose, frame_time=1 / 120)
    j, info = B.load_bvh_joints(f_clean, "cmu_bvh", target_fps=120)
    assert info["dropped_lead_in_frames"] == 0 and len(j) == 40
    j, info = B.load_bvh_joints(f_t, "cmu_bvh", target_fps=120)
    assert info["dropped_lead_in_frames"] == 2 and len(j) == 38 and info["dropped_first_frame"]
    j, info = B.load_bvh_joints(f_t, "cmu_bvh", target_fps=120, drop_first_frame=False)
    assert info["dropped_lead_in_frames"] == 0 and len(j) == 40
    with pytest.raises(ValueError, match="drop_first_frame"):
        bonemap.validate_bone_map(dict(bonemap.find_bone_map("cmu_bvh"), drop_first_frame="yes"))


def test_scaled_skeleton_scales_each_body_part(tmp_path):
    """Legs x1.2 lengthen thigh and shin by 20 % and lift the root with them; arms and torso keep
    their lengths when their factor is 1; rotations are the captured ones."""
    sk = cmu_like_skeleton()
    frames = cmu_like_frames(3)
    f = write_bvh(tmp_path / "s.bvh", sk, frames)
    j0, _ = B.load_bvh_joints(f, "cmu_bvh")
    j1, _ = B.load_bvh_joints(f, "cmu_bvh", bone_scales={"legs": 1.2})

    def length(j, a, b):
        return np.linalg.norm(j[:, JOINT_INDEX[a]] - j[:, JOINT_INDEX[b]], axis=-1)

    np.testing.assert_allclose(length(j1, "left_hip", "left_knee"), 1.2 * length(j0, "left_hip", "left_knee"))
    np.testing.assert_allclose(length(j1, "left_knee", "left_ankle"), 1.2 * length(j0, "left_knee", "left_ankle"))
    np.testing.assert_allclose(length(j1, "left_shoulder", "left_elbow"), length(j0, "left_shoulder", "left_elbow"))
    np.testing.assert_allclose(length(j1, "pelvis", "left_hip"), length(j0, "pelvis", "left_hip"))
    np.testing.assert_allclose(j1[:, 0], 1.2 * j0[:, 0])
    j2, _ = B.load_bvh_joints(f, "cmu_bvh", bone_scales={"arms": 0.9})
    np.testing.assert_allclose(length(j2, "left_elbow", "left_wrist"), 0.9 * length(j0, "left_elbow", "left_wrist"))
    with pytest.raises(ValueError, match="bone_scales"):
        B.load_bvh_joints(f, "cmu_bvh", bone_scales={"tail": 2.0})


def test_clip_captions_from_descriptions():
    assert cmu.clip_caption("walking; CMU subject unknown") == "walking"
    assert cmu.clip_caption("martial arts walks (subject #135): Empi") == "martial arts walks: Empi"
    assert cmu.clip_caption('indian dance (subject #94); trial description "Unknown" in CMU index') == "indian dance"
    assert cmu.clip_caption("kick soccer ball (CMU subjects 10/11)") == "kick soccer ball"


FIVE_SKELETONS = {                     # one file per real skeleton in shared/data, and its preset
    "pairs/18_01_30fps.bvh": "cmu_bvh",          # CMU ASF names
    "pairs/22_14_30fps.bvh": "cmu_bvh",          # MotionBuilder-friendly names
    "single/002_03.bvh": "cc_base",
    "salsa/60_12.bvh": "daz_bvh",
    "single_more/131_01.bvh": "cmu_3dsmax_bvh",
}


def test_real_skeletons_are_detected_with_human_proportions(shared_data):
    """All five real skeletons load without being told which they are, at a human scale: leg
    (thigh + shin) 0.7-1.0 m, standing hip height 0.75-1.1 m, feet on the floor after the lead-in."""
    for rel, preset in FIVE_SKELETONS.items():
        j, info = B.load_bvh_joints(shared_data / "cmu" / rel)
        assert info["bone_map"] == preset and info["bone_map_score"] == 1.0, rel
        leg = (np.linalg.norm(j[:, 1] - j[:, 4], axis=-1) + np.linalg.norm(j[:, 4] - j[:, 7], axis=-1)).mean()
        assert 0.7 < leg < 1.0, (rel, leg)
        step = np.linalg.norm(np.diff(j, axis=0), axis=-1).max(axis=1)
        assert step[:3].max() < 0.2, (rel, step[:3])       # no T-pose jump left at the start


def test_real_salsa_and_new_single_folders(shared_data):
    salsa = cmu.load_cmu_salsa(shared_data / "cmu", with_features=False)
    assert len(salsa) == 13 and all(r["leader"] == 1 and r["group"] == "salsa" for r in salsa)
    r = next(r for r in salsa if r["name"] == "60_01+61_01")
    assert r["files"] == ["60_01.bvh", "61_01.bvh"] and r["joints"].shape[0] == 2
    assert r["captions1"] and r["captions2"] and r["captions1"] != r["captions2"]
    gap = np.linalg.norm(r["joints"][0, :, 0, [0, 2]] - r["joints"][1, :, 0, [0, 2]], axis=0)
    assert 0.1 < np.median(gap) < 1.2                    # a couple dancing close together
    # both on the floor: the lowest foot joint sits near y = 0 on most frames
    low = r["joints"][:, :, [7, 8, 10, 11], 1].min(axis=-1)
    assert np.median(np.abs(low)) < 0.08           # the follow dances on her toes: about 5 cm
    singles = cmu.load_cmu_singles(shared_data / "cmu", with_features=False, folders=("single_more", "single_mp"))
    groups = {s["group"] for s in singles}
    assert groups == {"single_more", "single_mp"} and len(singles) == 15 + 76
    assert all(";" not in s["caption"] and "subject" not in s["caption"] for s in singles)


def test_every_cmu_pair_has_a_caption_per_person(shared_data):
    """Each person of each CMU pair gets captions of their own: the pull-up's A and B say different
    things; where both do the same (the handshake, the synchronized walks, the squats) the phrasings
    are the same for both, and none of them speaks of two people."""
    pairs = cmu.load_cmu_pairs(shared_data / "cmu", with_features=False)
    assert len(pairs) == 5
    for r in pairs:
        assert r["captions1"] and r["captions2"], r["name"]
        assert not any("two people" in c for c in r["captions1"] + r["captions2"]), r["name"]
    by_caption = {r["caption"]: r for r in pairs}
    pull = by_caption["pull up (B sits, A pulls B up)"]
    assert set(pull["captions1"]).isdisjoint(pull["captions2"])
    squats = by_caption["alternating squats"]
    assert squats["captions1"] == squats["captions2"] and all("squat" in c for c in squats["captions1"])
