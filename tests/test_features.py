"""Skeleton constants, rotation helpers and the 262-d InterHuman feature codec."""
import numpy as np
import pytest
import torch

from intercmdm_core.motion import features as F
from intercmdm_core.motion import rotations as R
from intercmdm_core.motion import skeleton as S


def random_rotations(rng, n, max_angle):
    axis = R.normalize(rng.normal(size=(n, 3)))
    ang = rng.uniform(-max_angle, max_angle, size=(n, 1))
    return R.quat_to_matrix(np.concatenate([np.cos(ang / 2), axis * np.sin(ang / 2)], -1))


def synthetic_motion(rng, T=40, yaw=None, spine_free=True):
    """A plausible body: FK of random local rotations on the rest skeleton, moving root."""
    loc = random_rotations(rng, T * 22, 0.6).reshape(T, 22, 3, 3)
    yaw = rng.uniform(-np.pi, np.pi) if yaw is None else yaw
    loc[:, 0] = R.rot_y(yaw + 0.1 * np.sin(np.arange(T) / 5))
    if not spine_free:
        for k in (3, 6, 9, 13, 14):
            loc[:, k] = np.eye(3)
    root = np.stack([np.linspace(0, 1, T) + 2.0, 0.95 + 0.02 * np.sin(np.arange(T)),
                     np.linspace(0, 0.5, T) - 1.0], -1)
    return F.local_rotations_to_joints(loc, root), loc, root


# ----------------------------------------------------------------------------- skeleton

def test_skeleton_constants_match_the_json_numbers():
    assert len(S.JOINT_NAMES) == 22 and S.JOINT_NAMES[15] == "head" and S.JOINT_NAMES[11] == "right_foot"
    assert S.PARENTS == (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19)
    raw = np.asarray(S.RAW_OFFSETS, float)
    rest = np.asarray(S.REST_OFFSETS)
    np.testing.assert_allclose(rest, raw * np.asarray(S.BONE_LENGTHS)[:, None], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(raw[1:], axis=1), 1.0)
    assert S.BONE_LENGTHS[7] == 0.43243 and S.REST_OFFSETS[14] == (-0.14338, 0.0, 0.0)
    j = S.rest_joints()
    assert j.shape == (22, 3)
    np.testing.assert_allclose(j[15], [0, 0.13157 + 0.14319 + 0.05736 + 0.21936, 0.10304], atol=1e-12)
    # the rest body's left is +X and it faces +Z
    assert j[S.JOINT_INDEX["left_hip"], 0] > 0 and j[S.JOINT_INDEX["right_shoulder"], 0] < 0
    np.testing.assert_allclose(F.facing_direction(j), [0, 0, 1], atol=1e-12)


def test_left_right_permutation_is_a_mirror_involution():
    lr = np.asarray(S.LEFT_RIGHT)
    assert (lr[lr] == np.arange(22)).all()
    for i, name in enumerate(S.JOINT_NAMES):
        other = S.JOINT_NAMES[lr[i]]
        assert other == name.replace("left", "#").replace("right", "left").replace("#", "right")
    # the rest pose is symmetric in direction: mirrored raw offsets equal the raw offsets
    raw = np.asarray(S.RAW_OFFSETS, float)
    np.testing.assert_array_equal(raw[lr] * [-1, 1, 1], raw)
    assert S.children(9) == (12, 13, 14)
    with pytest.raises(ValueError, match="joint"):
        S.children(22)


# ----------------------------------------------------------------------------- rotations

def test_quaternion_and_matrix_helpers_agree():
    rng = np.random.default_rng(1)
    m = random_rotations(rng, 200, np.pi)
    q = R.matrix_to_quat(m)
    np.testing.assert_allclose(R.quat_to_matrix(q), m, atol=1e-12)
    v = rng.normal(size=(200, 3))
    np.testing.assert_allclose(R.qrot(q, v), np.einsum("nij,nj->ni", m, v), atol=1e-12)
    q2 = R.matrix_to_quat(random_rotations(rng, 200, np.pi))
    np.testing.assert_allclose(R.quat_to_matrix(R.qmul(q, q2)),
                               m @ R.quat_to_matrix(q2), atol=1e-12)
    np.testing.assert_allclose(R.qmul(q, R.qinv(q)), np.tile([1.0, 0, 0, 0], (200, 1)), atol=1e-12)
    # 180-degree rotations (trace = -1) survive the round trip too
    flip = R.quat_to_matrix(np.array([[0.0, 0.0, 1.0, 0.0], [0.0, 0.6, 0.0, 0.8]]))
    np.testing.assert_allclose(R.quat_to_matrix(R.matrix_to_quat(flip)), flip, atol=1e-12)


def test_qbetween_including_opposite_directions():
    u = np.array([[1.0, 0, 0], [0, 2.0, 0], [0, 0, 1.0], [0.3, -0.2, 0.9]])
    v = np.array([[0, 1.0, 0], [0, -5.0, 0], [0, 0, 3.0], [-0.3, 0.2, -0.9]])
    q = R.qbetween(u, v)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0)
    np.testing.assert_allclose(R.qrot(q, R.normalize(u)), R.normalize(v), atol=1e-12)
    np.testing.assert_allclose(q[2], [1, 0, 0, 0], atol=1e-12)          # same direction: identity
    np.testing.assert_allclose(q[0], [np.sqrt(0.5), 0, 0, np.sqrt(0.5)], atol=1e-12)


def test_rot6d_round_trip_and_gram_schmidt():
    rng = np.random.default_rng(2)
    m = random_rotations(rng, 500, np.pi).reshape(25, 20, 3, 3)
    d6 = R.matrix_to_rot6d(m)
    assert d6.shape == (25, 20, 6)
    np.testing.assert_array_equal(d6[..., :3], m[..., :, 0])        # first column first
    np.testing.assert_allclose(R.rot6d_to_matrix(d6), m, atol=1e-12)
    # an un-normalised, non-orthogonal 6D still decodes to the rotation of its Gram-Schmidt frame
    noisy = d6 * 3.0 + np.concatenate([np.zeros((25, 20, 3)), 0.5 * d6[..., :3]], -1)
    out = R.rot6d_to_matrix(noisy)
    np.testing.assert_allclose(out, m, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R.rot6d_to_matrix(rng.normal(size=(100, 6)))), 1.0)
    with pytest.raises(ValueError, match="d6"):
        R.rot6d_to_matrix(np.zeros((3, 5)))


def test_euler_order_and_rot_y():
    m = R.euler_to_matrix([90.0, 90.0], "ZX")
    np.testing.assert_allclose(m @ [0, 0, 5.0], [5.0, 0, 0], atol=1e-12)     # Rz @ Rx
    np.testing.assert_allclose(R.euler_to_matrix([90.0, 90.0], "XZ") @ [0, 0, 5.0], [0, -5.0, 0],
                               atol=1e-12)
    np.testing.assert_allclose(R.rot_y(np.pi / 2) @ [0, 0, 1.0], [1.0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(R.quat_to_matrix(R.quat_y(0.7)), R.rot_y(0.7), atol=1e-12)
    assert R.yaw_of_direction(np.array([1.0, 0, 0])) == pytest.approx(np.pi / 2)
    with pytest.raises(ValueError, match="order"):
        R.euler_to_matrix([1.0, 2.0], "XQ")


# ----------------------------------------------------------------------------- frames

def test_zup_to_yup():
    z_up = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [2.0, 0.0, 0.0]])
    np.testing.assert_array_equal(F.zup_to_yup(z_up), [[0, 1, 0], [0, 0, -1], [2, 0, 0]])
    np.testing.assert_array_equal(F.ZUP_TO_YUP, [[1, 0, 0], [0, 0, 1], [0, -1, 0]])


@pytest.mark.parametrize("yaw", [0.0, 0.5, np.pi / 2, -2.0, np.pi])
def test_canonicalize_turns_a_known_yaw_to_face_plus_z(yaw):
    rest = S.rest_joints()
    body = rest @ R.rot_y(yaw).T + np.array([3.0, 1.2, -4.0])
    motion = np.stack([body, body + [0.1, 0.0, 0.0]])                   # [2, 22, 3]
    np.testing.assert_allclose(F.facing_direction(body), [np.sin(yaw), 0, np.cos(yaw)], atol=1e-12)
    jc, tr = F.canonicalize_single(motion)
    np.testing.assert_allclose(F.facing_direction(jc[0]), [0, 0, 1], atol=1e-9)
    np.testing.assert_allclose(jc[0, 0, [0, 2]], [0, 0], atol=1e-12)    # root at XZ = 0
    assert jc[..., 1].min() == pytest.approx(0.0, abs=1e-12)            # on the floor
    # the canonical body is the rest body (up to the floor shift)
    np.testing.assert_allclose(jc[0] - jc[0, 0] * [1, 0, 1], rest - [0, rest[:, 1].min(), 0], atol=1e-9)
    assert np.cos(tr.yaw + yaw) == pytest.approx(1.0)
    np.testing.assert_allclose(tr.invert(jc, 0), motion, atol=1e-12)


def test_canonicalize_pair_gives_person2_the_same_rigid_transform():
    rng = np.random.default_rng(3)
    j1, _, _ = synthetic_motion(rng, T=30, yaw=0.8)
    j2, _, _ = synthetic_motion(rng, T=30, yaw=-2.5)
    j2 = j2 + np.array([1.5, 0.3, 0.7])                                  # person 2 stands higher
    c1, c2, tr = F.canonicalize_pair(j1, j2)
    yaw1 = R.yaw_of_direction(F.facing_direction(j1[0]))
    rot = R.rot_y(-yaw1)
    origin = np.array([j1[0, 0, 0], 0.0, j1[0, 0, 2]])
    floor1, floor2 = j1[..., 1].min(), j2[..., 1].min()
    np.testing.assert_allclose(c1, (j1 - origin - [0, floor1, 0]) @ rot.T, atol=1e-12)
    np.testing.assert_allclose(c2, (j2 - origin - [0, floor2, 0]) @ rot.T, atol=1e-12)
    np.testing.assert_allclose(tr.rotation, rot, atol=1e-12)
    assert tr.floors == pytest.approx((floor1, floor2))
    np.testing.assert_allclose(F.facing_direction(c1[0]), [0, 0, 1], atol=1e-9)
    # horizontal distances between the two people are kept
    d_world = np.linalg.norm((j1[:, 0] - j2[:, 0])[:, [0, 2]], axis=-1)
    d_canon = np.linalg.norm((c1[:, 0] - c2[:, 0])[:, [0, 2]], axis=-1)
    np.testing.assert_allclose(d_canon, d_world, atol=1e-12)
    assert c2[..., 1].min() == pytest.approx(0.0, abs=1e-12)


# ----------------------------------------------------------------------------- contacts

def test_foot_contacts_planted_and_moving_feet():
    T = 6
    j = np.tile(S.rest_joints(), (T, 1, 1))
    j[..., 1] += 0.5                                      # everything else well above the floor
    t = np.arange(T)[:, None]
    # left foot planted: ankle at 0.08 m, toe at 0.02 m, drifting 0.03 m/frame (0.0009 < 0.001)
    j[:, 7] = np.hstack([0.03 * t, np.full((T, 1), 0.08), np.zeros((T, 1))])
    j[:, 10] = j[:, 7] + [0, -0.06, 0.1]
    # right ankle moves 0.033 m/frame (0.00109 > 0.001); right toe still but 0.06 m high (> 0.05)
    j[:, 8] = np.hstack([np.full((T, 1), -0.1), np.full((T, 1), 0.05), 0.033 * t])
    j[:, 11] = [-0.1, 0.06, 0.2]
    c = F.foot_contacts(j)
    assert c.shape == (T - 1, 4)
    np.testing.assert_array_equal(c, np.tile([1.0, 1.0, 0.0, 0.0], (T - 1, 1)))
    # the right toe lowered to 0.04 m makes contact; the ankle lifted to 0.13 m loses it
    j[:, 11, 1] = 0.04
    j[:, 7, 1] = 0.13
    np.testing.assert_array_equal(F.foot_contacts(j)[0], [0.0, 1.0, 0.0, 1.0])


# ----------------------------------------------------------------------------- IK / FK

def test_inverse_kinematics_reproduces_bone_directions():
    rng = np.random.default_rng(4)
    j, loc, root = synthetic_motion(rng, T=25, spine_free=False)
    ik = F.joints_to_local_rotations(j)
    assert ik.shape == (25, 22, 3, 3)
    np.testing.assert_allclose(ik @ np.swapaxes(ik, -1, -2), np.broadcast_to(np.eye(3), ik.shape),
                               atol=1e-12)
    np.testing.assert_allclose(ik[:, 0], loc[:, 0], atol=1e-12)          # root yaw from the facing
    np.testing.assert_allclose(F.local_rotations_to_joints(ik, root), j, atol=1e-12)
    for leaf in (10, 11, 15, 20, 21):
        np.testing.assert_allclose(ik[:, leaf], np.broadcast_to(np.eye(3), (25, 3, 3)))
    # with a free spine, every bone direction of every kinematic chain is still reproduced
    j2, _, root2 = synthetic_motion(rng, T=10)
    fk = F.local_rotations_to_joints(F.joints_to_local_rotations(j2), root2)
    for chain in S.KINEMATIC_CHAIN:
        for a, b in zip(chain[1:-1], chain[2:]):
            np.testing.assert_allclose(R.normalize(fk[:, b] - fk[:, a]),
                                       R.normalize(j2[:, b] - j2[:, a]), atol=1e-9)
    # the rest pose has identity rotations everywhere
    rest_ik = F.joints_to_local_rotations(S.rest_joints()[None])
    np.testing.assert_allclose(rest_ik, np.broadcast_to(np.eye(3), (1, 22, 3, 3)), atol=1e-12)


# ----------------------------------------------------------------------------- encode / decode

def test_encode_layout_and_length():
    rng = np.random.default_rng(5)
    j, _, _ = synthetic_motion(rng, T=17)
    f = F.encode(j)
    assert f.shape == (16, 262) and F.FEATURE_DIM == 262
    np.testing.assert_array_equal(f[:, 0:66], j[:-1].reshape(16, 66))
    np.testing.assert_allclose(f[:, 66:132], (j[1:] - j[:-1]).reshape(16, 66), atol=1e-15)
    ik = F.joints_to_local_rotations(j)
    np.testing.assert_allclose(f[:, 132:258].reshape(16, 21, 6), R.matrix_to_rot6d(ik[:-1, 1:]),
                               atol=1e-15)
    np.testing.assert_array_equal(f[:, 258:262], F.foot_contacts(j))
    # given rotations are used as they are, [T, 126] or [T, 21, 6]
    given = rng.normal(size=(17, 21, 6))
    np.testing.assert_array_equal(F.encode(j, rot6d=given)[:, 132:258], given[:-1].reshape(16, 126))
    np.testing.assert_array_equal(F.encode(j, rot6d=given.reshape(17, 126)), F.encode(j, rot6d=given))
    with pytest.raises(ValueError, match="rot6d"):
        F.encode(j, rot6d=given[:-1])
    with pytest.raises(ValueError, match="joints"):
        F.encode(j[:, :21])
    with pytest.raises(ValueError, match="at least 2 frames"):
        F.encode(j[:1])
    # batched: [2, T, 22, 3] -> [2, T-1, 262], each person as alone
    pair = np.stack([j, j[::-1]])
    np.testing.assert_allclose(F.encode(pair)[1], F.encode(j[::-1]), atol=1e-15)


def test_decode_recovers_positions_to_1e5_m():
    rng = np.random.default_rng(6)
    j, _, _ = synthetic_motion(rng, T=64)
    jc, _ = F.canonicalize_single(j)
    f = F.encode(jc)
    joints, rots = F.decode(f)
    assert joints.shape == (64, 22, 3) and rots.shape == (64, 22, 3, 3)
    assert np.abs(joints - jc).max() < 1e-5
    # float32 features (what the models see) still round-trip to 1e-5 m
    joints32, _ = F.decode(f.astype(np.float32))
    assert np.abs(joints32 - jc).max() < 1e-5
    ik = F.joints_to_local_rotations(jc)
    np.testing.assert_allclose(rots[:-1], ik[:-1], atol=1e-9)
    np.testing.assert_allclose(rots[-1, 1:], ik[-2, 1:], atol=1e-9)     # last frame repeats
    np.testing.assert_allclose(rots[:, 0], F.root_rotation(jc), atol=1e-9)
    with pytest.raises(ValueError, match="features"):
        F.decode(np.zeros((5, 261)))


def test_decode_accepts_torch_and_decode_positions_is_differentiable():
    rng = np.random.default_rng(7)
    j, _, _ = synthetic_motion(rng, T=12)
    f = F.encode(j)
    ft = torch.tensor(np.stack([f, f]), dtype=torch.float32, requires_grad=True)
    joints, rots = F.decode(ft)
    assert isinstance(joints, torch.Tensor) and joints.dtype == torch.float32
    assert joints.shape == (2, 12, 22, 3) and rots.shape == (2, 12, 22, 3, 3)
    assert (joints[1].double().numpy() - j).__abs__().max() < 1e-5
    pos = F.decode_positions(ft)
    assert pos.shape == (2, 12, 22, 3)
    pos[:, -1].sum().backward()
    g = ft.grad[0, -1]
    assert float(g[0:66].sum()) == 66.0 and float(g[66:132].sum()) == 66.0
    assert float(g[132:].abs().sum()) == 0.0
    np.testing.assert_allclose(F.decode_positions(f), j, atol=1e-12)


def test_mirroring():
    rng = np.random.default_rng(8)
    j, _, _ = synthetic_motion(rng, T=20)
    jc, _ = F.canonicalize_single(j)
    f = F.encode(jc)
    m = F.mirror_features(f)
    np.testing.assert_array_equal(F.mirror_features(m), f)
    np.testing.assert_array_equal(F.mirror_joints(F.mirror_joints(jc)), jc)
    # mirroring the features = encoding the mirrored joints (positions, velocities, 6D, contacts)
    mj = F.mirror_joints(jc)
    np.testing.assert_allclose(m, F.encode(mj), atol=1e-12)
    np.testing.assert_array_equal(mj[:, 1, 0], -jc[:, 2, 0])               # left hip <- right hip
    np.testing.assert_array_equal(m[:, 258:260], f[:, 260:262])            # contacts swap sides
    np.testing.assert_allclose(F.facing_direction(mj[0]), [0, 0, 1], atol=1e-9)
    # torch path gives the same numbers
    mt = F.mirror_features(torch.tensor(f))
    np.testing.assert_allclose(mt.numpy(), m, atol=1e-15)
    np.testing.assert_allclose(F.mirror_joints(torch.tensor(jc)).numpy(), mj, atol=1e-15)


def test_turn_features_equals_encoding_the_turned_and_moved_joints():
    rng = np.random.default_rng(3)
    joints, _, _ = synthetic_motion(rng)
    f = F.encode(joints)
    yaw, shift = 0.9, np.array([1.5, -2.0])
    moved = joints @ R.rot_y(yaw).T + np.array([shift[0], 0.0, shift[1]])
    assert np.abs(F.turn_features(f, yaw, shift) - F.encode(moved)).max() < 1e-9
    assert np.abs(F.turn_features(f, yaw) - F.encode(joints @ R.rot_y(yaw).T)).max() < 1e-9
    # torch, one angle and one shift per batch item; the second item is left as it is
    ft = torch.as_tensor(np.stack([f, f]))
    out = F.turn_features(ft, torch.tensor([yaw, 0.0], dtype=ft.dtype),
                          torch.tensor(np.stack([shift, np.zeros(2)]), dtype=ft.dtype))
    assert torch.is_tensor(out)
    assert np.abs(out[0].numpy() - F.encode(moved)).max() < 1e-9
    assert torch.equal(out[1], ft[1])
    assert np.array_equal(f, F.encode(joints))    # the input is not modified
