"""InterHuman and Inter-X loaders on tiny files written in each dataset's published layout."""
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from intercmdm_core.data.interhuman import (InterHumanDataset, fit_length, read_captions, read_split)
from intercmdm_core.data.interx import InterXDataset, axis_angle_to_rot6d, load_interx_person
from intercmdm_core.motion.features import FEATURE_DIM, VEL, ZUP_TO_YUP
from intercmdm_core.motion.rotations import matrix_to_rot6d
from intercmdm_core.motion.skeleton import JOINT_INDEX, rest_joints

torch.set_num_threads(1)

HEAD, PELVIS = JOINT_INDEX["head"], JOINT_INDEX["pelvis"]
L_HIP, R_HIP = JOINT_INDEX["left_hip"], JOINT_INDEX["right_hip"]
ID6 = np.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])


def _rot_y(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _walk(T, start, yaw, speed=0.02, seed=0):
    """A standing body (y-up, metres) at `start`, turned by `yaw` about +y, walking forward with a
    little sway so nothing is constant. `[T, 22, 3]`."""
    rng = np.random.default_rng(seed)
    rest = rest_joints()
    rest = rest - np.array([0.0, rest[:, 1].min(), 0.0])          # feet on y = 0
    R = _rot_y(yaw)
    t = np.arange(T)[:, None, None]
    body = rest[None] @ R.T
    fwd = R @ np.array([0.0, 0.0, 1.0])
    sway = 0.01 * np.sin(t * 0.3) * np.array([1.0, 0.5, 0.0])
    return body + np.asarray(start)[None, None] + speed * t * fwd + sway + rng.normal(0, 1e-3, (T, 22, 3))


# ------------------------------------------------------------------------------------------ InterHuman

def _write_interhuman_person(path, joints_yup, rot6d=None):
    T = len(joints_yup)
    raw = np.zeros((T, 62 * 3 + 52 * 6), dtype=np.float32)
    zup = joints_yup @ ZUP_TO_YUP                                   # y = M z  =>  z = M^T y
    raw[:, :66] = zup.reshape(T, 66)
    raw[:, 66:186] = np.random.default_rng(1).normal(0, 1, (T, 120))   # the other 40 joints: unused
    raw[:, 186:186 + 126] = np.tile(ID6, 21) if rot6d is None else rot6d
    np.save(path, raw)


def _interhuman_root(tmp_path):
    root = tmp_path / "InterHuman"
    for d in ("motions_processed/person1", "motions_processed/person2", "annots", "split"):
        (root / d).mkdir(parents=True)
    mp = root / "motions_processed"
    lengths = {"1": 350, "2": 40, "3": 60, "6": 50}
    for ident, T in lengths.items():
        a = _walk(T, (1.0, 0.0, -2.0), yaw=0.7, seed=int(ident))
        b = _walk(T, (1.0 + 1.5 * math.sin(0.7), 0.0, -2.0 + 1.5 * math.cos(0.7)), yaw=0.7 + math.pi,
                  seed=10 + int(ident))
        _write_interhuman_person(mp / "person1" / f"{ident}.npy", a)
        _write_interhuman_person(mp / "person2" / f"{ident}.npy", b)
        (root / "annots" / f"{ident}.txt").write_text(f"two people greet, take {ident}.\n\n"
                                                       f"they shake hands {ident}.\n")
    # 6: a NaN in the middle (the header is fine: only a full read finds it)
    bad = np.load(mp / "person1" / "6.npy")
    bad[20, 5] = np.nan
    np.save(mp / "person1" / "6.npy", bad)
    # 4: a corrupt file; 5: person 2 missing; 7: wrong width; 8: no caption
    (mp / "person1" / "4.npy").write_bytes(b"\x93NUMPY garbage, not an array")
    _write_interhuman_person(mp / "person2" / "4.npy", _walk(40, (0, 0, 0), 0.0))
    _write_interhuman_person(mp / "person1" / "5.npy", _walk(40, (0, 0, 0), 0.0))
    np.save(mp / "person1" / "7.npy", np.zeros((40, 70), np.float32))
    np.save(mp / "person2" / "7.npy", np.zeros((40, 70), np.float32))
    _write_interhuman_person(mp / "person1" / "8.npy", _walk(40, (0, 0, 0), 0.0))
    _write_interhuman_person(mp / "person2" / "8.npy", _walk(40, (0, 0, 0), 0.0))
    for ident in ("4", "5", "7"):
        (root / "annots" / f"{ident}.txt").write_text("a caption\n")
    (root / "split" / "train.txt").write_text("1\n2\n\n4\n5\n6\n7\n8\n")
    (root / "split" / "test.txt").write_text("3\n")
    return root


def test_interhuman_shapes_captions_splits_and_rejections(tmp_path):
    root = _interhuman_root(tmp_path)
    ds = InterHumanDataset(root, "train")
    assert ds.ids == ["1", "2", "6"]
    reasons = dict(ds.rejected)
    assert set(reasons) == {"4", "5", "7", "8"}
    assert "person1/4.npy" in reasons["4"] and "person2/5.npy" in reasons["5"]
    assert "(40, 70)" in reasons["7"] and "caption" in reasons["8"]

    item = ds[0]
    assert item["id"] == "1" and item["caption"] == "two people greet, take 1."
    assert item["features"].shape == (2, 300, FEATURE_DIM) and item["features"].dtype == torch.float32
    assert item["length"] == 300 and bool(item["mask"].all())
    assert read_captions(root / "annots" / "1.txt") == ["two people greet, take 1.", "they shake hands 1."]

    short = ds[1]                                                   # 40 raw frames -> 39 feature frames
    assert short["features"].shape == (2, 300, FEATURE_DIM) and short["length"] == 39
    assert short["mask"][:39].all() and not short["mask"][39:].any()
    f = short["features"].numpy()
    assert np.all(f[:, 39:, VEL] == 0)                              # held pose, no motion
    assert np.allclose(f[:, 39:, :66], f[:, 38:39, :66])

    test = InterHumanDataset(root, "test", seq_frames=48)
    assert test.ids == ["3"] and test[0]["features"].shape == (2, 48, FEATURE_DIM) and test[0]["length"] == 48


def test_interhuman_bad_file_found_late_is_skipped_not_fatal(tmp_path):
    ds = InterHumanDataset(_interhuman_root(tmp_path), "train")
    item = ds[2]                                                    # "6" holds a NaN
    assert item["id"] == "1"                                        # the next good sequence is served
    assert "6" in dict(ds.rejected) and "NaN" in dict(ds.rejected)["6"]
    assert len(ds) == 3 and ds[1]["id"] == "2"                      # length stays stable for workers
    summary = ds.check()
    assert summary["sequences"] == 2 and ds.ids == ["1", "2"]
    assert summary["frames"] == 350 + 40
    assert summary["minutes"] == pytest.approx(390 / 30 / 60)
    assert {r["id"] for r in summary["rejected"]} == {"4", "5", "6", "7", "8"}
    assert [s.id for s in ds.sequences()] == ["1", "2"]


def test_interhuman_yup_canonical_frame(tmp_path):
    ds = InterHumanDataset(_interhuman_root(tmp_path), "train")
    seq = ds.sequence(0)
    assert seq.features.shape == (2, 349, FEATURE_DIM) and seq.joints.shape == (2, 350, 22, 3)
    j = seq.joints
    # z-up raw -> y-up: the standing bodies have their heads above their pelvises, in y
    assert np.all(j[:, :, HEAD, 1] > j[:, :, PELVIS, 1] + 0.4)
    assert abs(j[..., 1].min()) < 1e-5                              # floored
    # person 1 starts at XZ = 0 facing +Z (its left hip at +X)
    assert np.allclose(j[0, 0, PELVIS, [0, 2]], 0.0, atol=1e-5)
    assert j[0, 0, L_HIP, 0] > j[0, 0, R_HIP, 0] + 0.15
    # person 2 moved rigidly with person 1: still 1.5 m in front of it, facing it
    assert np.linalg.norm(j[1, 0, PELVIS, [0, 2]]) == pytest.approx(1.5, abs=0.01)
    assert j[1, 0, PELVIS, 2] > 1.4 and j[1, 0, L_HIP, 0] < j[1, 0, R_HIP, 0]
    # features agree with the joints: positions, velocities, the files' 6D rotations
    np.testing.assert_allclose(seq.features[:, :, :66], j[:, :-1].reshape(2, 349, 66), atol=1e-6)
    np.testing.assert_allclose(seq.features[:, :, 66:132], (j[:, 1:] - j[:, :-1]).reshape(2, 349, 66),
                               atol=1e-6)
    np.testing.assert_allclose(seq.features[:, :, 132:138], np.broadcast_to(ID6, (2, 349, 6)), atol=1e-6)
    assert set(np.unique(seq.features[:, :, 258:262])) <= {0.0, 1.0}
    # recomputed rotations are used when asked: the bent rest pose is no identity
    own = InterHumanDataset(ds.root, "train", file_rotations=False).sequence(0)
    assert np.abs(own.features[:, :, 132:258] - seq.features[:, :, 132:258]).max() > 0.1


def test_interhuman_random_crop_and_captions(tmp_path):
    ds = InterHumanDataset(_interhuman_root(tmp_path), "train", seq_frames=100, crop="random",
                           caption="random")
    torch.manual_seed(0)
    items = [ds[0] for _ in range(6)]
    assert all(it["length"] == 100 for it in items)
    starts = {round(float(it["features"][1, 0, 2]), 4) for it in items}   # person 2's z shifts with the crop
    assert len(starts) > 1
    assert {it["caption"] for it in items} == {"two people greet, take 1.", "they shake hands 1."}
    # every crop is canonicalised on its own first frame
    assert all(torch.allclose(it["features"][0, 0, [0, 2]], torch.zeros(2), atol=1e-5) for it in items)


def test_interhuman_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="motions_processed"):
        InterHumanDataset(tmp_path, "train")
    root = _interhuman_root(tmp_path)
    with pytest.raises(ValueError, match="val.txt"):
        InterHumanDataset(root, "val")
    with pytest.raises(ValueError, match="crop"):
        InterHumanDataset(root, "train", crop="middle")
    with pytest.raises(ValueError, match="seq_frames"):
        InterHumanDataset(root, "train", seq_frames=0)


def test_read_split_and_fit_length(tmp_path):
    (tmp_path / "splits").mkdir()
    (tmp_path / "splits" / "train.txt").write_text(" a1 \n\nb2.npy\na1\nc3\n")
    assert read_split(tmp_path, "train") == ["a1", "b2", "c3"]
    f = np.random.default_rng(0).normal(size=(2, 5, FEATURE_DIM)).astype(np.float32)
    out, n = fit_length(f, 8)
    assert out.shape == (2, 8, FEATURE_DIM) and n == 5 and np.array_equal(out[:, :5], f)
    assert np.all(out[:, 5:, VEL] == 0) and np.array_equal(out[:, 7, :66], f[:, 4, :66])
    z, _ = fit_length(f, 8, pad="zero")
    assert np.all(z[:, 5:] == 0)
    c, n = fit_length(f, 3)
    assert n == 3 and np.array_equal(c, f[:, :3])


# ---------------------------------------------------------------------------------------------- Inter-X

def _interx_root(tmp_path):
    root = tmp_path / "Inter-X_Dataset"
    (root / "splits").mkdir(parents=True)
    (root / "texts").mkdir()
    specs = {"G001T000A000R000": 700, "G001T000A001R000": 200, "G002T000A000R000": 300}
    for k, (ident, T) in enumerate(specs.items()):
        folder = root / "motions" / ident
        folder.mkdir(parents=True)
        for p, (start, yaw) in enumerate((((0.5, 0.0, 0.3), 0.4), ((0.5, 0.0, 1.6), 0.4 + math.pi))):
            joints = np.concatenate([_walk(T, start, yaw, speed=0.005, seed=k * 2 + p),
                                     np.zeros((T, 33, 3))], axis=1)          # 55 SMPL-X joints
            pose_body = np.zeros((T, 21, 3))
            pose_body[:, 0] = [0.0, 0.0, math.pi / 2]                         # left hip: 90 deg about z
            np.savez(folder / f"P{p + 1}.npz", joints=joints.astype(np.float32), pose_body=pose_body,
                     gender=np.array("neutral"))
        (root / "texts" / f"{ident}.txt").write_text(f"one person waves {k}.\nthe other waves back {k}.\n")
    # a corrupt npz
    bad = root / "motions" / "G003T000A000R000"
    bad.mkdir()
    (bad / "P1.npz").write_bytes(b"PK\x03\x04 truncated")
    (bad / "P2.npz").write_bytes(b"PK\x03\x04 truncated")
    (root / "texts" / "G003T000A000R000.txt").write_text("broken\n")
    (root / "splits" / "train.txt").write_text("G001T000A000R000\nG001T000A001R000\nG003T000A000R000\n")
    (root / "splits" / "test.txt").write_text("G002T000A000R000\n")
    return root


def test_interx_shapes_fps_captions_splits(tmp_path):
    root = _interx_root(tmp_path)
    ds = InterXDataset(root, "train")
    assert ds.ids == ["G001T000A000R000", "G001T000A001R000"]
    assert dict(ds.rejected).keys() == {"G003T000A000R000"}
    assert "P1.npz" in ds.rejected[0][1]
    item = ds[0]
    assert item["features"].shape == (2, 156, FEATURE_DIM) and item["length"] == 156
    assert item["caption"] == "one person waves 0."
    short = ds[1]                                                   # 200 raw frames at 120 fps -> 50 -> 49
    assert short["length"] == 49 and short["features"].shape == (2, 156, FEATURE_DIM)
    assert ds.summary()["frames"] == 175 + 50
    seq = ds.sequence(0)
    assert seq.joints.shape == (2, 175, 22, 3)
    # 120 -> 30 fps: 100 frames cover 400 raw frames of 0.005 m each
    walked = np.linalg.norm(seq.joints[0, 100, PELVIS, [0, 2]] - seq.joints[0, 0, PELVIS, [0, 2]])
    assert walked == pytest.approx(400 * 0.005, abs=0.03)
    # already y-up: heads above pelvises; canonical: person 1 at the origin, facing +Z
    assert np.all(seq.joints[:, :, HEAD, 1] > seq.joints[:, :, PELVIS, 1] + 0.4)
    assert np.allclose(seq.joints[0, 0, PELVIS, [0, 2]], 0, atol=1e-5)
    assert seq.joints[0, 0, L_HIP, 0] > seq.joints[0, 0, R_HIP, 0]
    assert np.linalg.norm(seq.joints[1, 0, PELVIS, [0, 2]]) == pytest.approx(1.3, abs=0.01)
    # pose_body gives the 6D part: joint 1 (left hip) turned 90 degrees about z
    rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(seq.features[0, 0, 132:138], matrix_to_rot6d(rz), atol=1e-6)
    np.testing.assert_allclose(seq.features[0, 0, 138:144], ID6, atol=1e-6)
    test = InterXDataset(root, "test")
    assert test.ids == ["G002T000A000R000"] and test[0]["length"] == 74


def test_axis_angle_to_rot6d():
    rng = np.random.default_rng(0)
    aa = rng.normal(size=(10, 3))
    aa[0] = 0.0
    aa[1] = [1e-10, 0, 0]
    d6 = axis_angle_to_rot6d(aa)
    for a, d in zip(aa, d6):
        th = np.linalg.norm(a)
        k = a / th if th > 0 else np.zeros(3)
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        R = np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K      # Rodrigues
        np.testing.assert_allclose(d, matrix_to_rot6d(R), atol=1e-9)


def test_interx_smplx_parameters_need_model(tmp_path):
    root = tmp_path / "ix"
    folder = root / "motions" / "G001T000A000R000"
    folder.mkdir(parents=True)
    (root / "texts").mkdir()
    (root / "splits").mkdir()
    T = 200
    for p in (1, 2):
        np.savez(folder / f"P{p}.npz", root_orient=np.zeros((T, 3)), pose_body=np.zeros((T, 63)),
                 pose_lhand=np.zeros((T, 45)), pose_rhand=np.zeros((T, 45)), trans=np.zeros((T, 3)),
                 betas=np.zeros((1, 10)), gender=np.array("male"))
    (root / "texts" / "G001T000A000R000.txt").write_text("hug\n")
    (root / "splits" / "all.txt").write_text("G001T000A000R000\n")
    with pytest.raises(ValueError, match="smplx_model_path.*smpl-x.is.tue.mpg.de"):
        InterXDataset(root, "all")
    with pytest.raises(ValueError, match="SMPLX_NEUTRAL"):
        InterXDataset(root, "all", smplx_model_path=tmp_path / "nowhere")
    with pytest.raises(ValueError, match="P1.npz.*smplx_model_path"):
        load_interx_person(folder / "P1.npz")
    try:
        import smplx  # noqa: F401
    except ImportError:
        models = tmp_path / "models" / "smplx"
        models.mkdir(parents=True)
        (models / "SMPLX_NEUTRAL.npz").write_bytes(b"placeholder")
        ds = InterXDataset(root, "all", smplx_model_path=tmp_path / "models")
        with pytest.raises(ImportError, match="pip install smplx"):
            ds[0]                                                   # a missing package is fatal, not a skip


def test_interx_bad_root(tmp_path):
    (tmp_path / "motions.zip").write_bytes(b"")
    with pytest.raises(ValueError, match="unzip motions.zip"):
        InterXDataset(tmp_path, "train")


def test_pair_files_reads_both_listings(tmp_path):
    from intercmdm_core.data.cmu import pair_files
    (tmp_path / "pairs").mkdir()
    (tmp_path / "pairs" / "PAIRS.tsv").write_text("trial\tdescription\tfile_A\tfile_B\n01\twalk\ta_30fps.bvh\tb_30fps.bvh\n")
    got = pair_files(tmp_path)
    assert got == {"pairs": [(tmp_path / "pairs" / "a_30fps.bvh", tmp_path / "pairs" / "b_30fps.bvh")], "salsa": []}
    (tmp_path / "salsa").mkdir()
    (tmp_path / "salsa" / "PAIRS.tsv").write_text("trial\tfile_lead\tfile_follow\n01\t60_01.bvh\t61_01.bvh\n")
    assert pair_files(tmp_path)["salsa"] == [(tmp_path / "salsa" / "60_01.bvh", tmp_path / "salsa" / "61_01.bvh")]
    (tmp_path / "salsa" / "PAIRS.tsv").write_text("trial\tlead\n01\t60_01.bvh\n")
    with pytest.raises(ValueError, match="file_lead"):
        pair_files(tmp_path)
