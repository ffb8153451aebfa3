import numpy as np
import pytest

from common.errors import FormatError
from common.gestures import GESTURES, gesture_pose
from common.hand import (BUCHHOLZ_RATIOS, HandShape, euler_to_matrices, forward_kinematics,
                         matrix_to_euler)
from common.pose import (DOF_NAMES, HARD_LOWER, HARD_UPPER, KEYPOINT_NAMES, SOFT_LOWER, SOFT_UPPER,
                         soft_penalty_residuals)


def random_poses(rng, n):
    lo = np.where(np.isfinite(SOFT_LOWER), SOFT_LOWER, -10)
    hi = np.where(np.isfinite(SOFT_UPPER), SOFT_UPPER, 10)
    return rng.uniform(lo, hi, size=(n, 27))


def test_names_and_order():
    assert len(DOF_NAMES) == 27 and len(set(DOF_NAMES)) == 27
    assert DOF_NAMES[20] == "palm_fold" and DOF_NAMES[24:] == ("pos_x", "pos_y", "pos_z")
    assert KEYPOINT_NAMES[:4] == ("thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip")
    assert KEYPOINT_NAMES[4:8] == ("index_mcp", "index_pip", "index_dip", "index_tip")
    assert KEYPOINT_NAMES[20:] == ("wrist_radial", "wrist_ulnar")


def test_hard_bounds_are_twenty_degrees_more_lax():
    np.testing.assert_allclose(HARD_LOWER[:21], SOFT_LOWER[:21] - 20)
    np.testing.assert_allclose(HARD_UPPER[:21], SOFT_UPPER[:21] + 20)
    # Table 3.1 rows as printed
    assert (SOFT_LOWER[4], SOFT_UPPER[4]) == (-40, 130)
    assert (SOFT_LOWER[20], SOFT_UPPER[20]) == (-45, 20)


def test_soft_penalty_eq_3_3():
    p = np.zeros(27)
    p[1] = 95.0  # 10 above 85
    p[4] = -50.0  # 10 below -40
    r = soft_penalty_residuals(p)
    assert np.isclose(np.sum(r ** 2), (0.01 * 10) ** 2 * 2)
    p[1] = 50.0
    p[4] = 0.0
    assert np.all(soft_penalty_residuals(p) == 0)


def test_default_shape_follows_buchholz():
    shape = HandShape.default()
    assert np.isclose(shape.lengths[1, 0], 5.0)  # the seed's scale
    np.testing.assert_allclose(shape.lengths / shape.hand_length, BUCHHOLZ_RATIOS[:, 1:])
    big = HandShape.default(hand_length=25.0)
    np.testing.assert_allclose(big.lengths, BUCHHOLZ_RATIOS[:, 1:] * 25.0)


def test_segment_lengths_preserved_for_any_pose():
    shape = HandShape.default()
    rng = np.random.default_rng(0)
    skel = forward_kinematics(random_poses(rng, 50), shape)
    lengths = np.linalg.norm(skel.segments[:, :, 1] - skel.segments[:, :, 0], axis=-1)
    np.testing.assert_allclose(lengths, np.broadcast_to(shape.lengths.reshape(15), lengths.shape), atol=1e-9)
    # segments chain: each digit's segment starts where the previous ended, at its keypoints
    kp = skel.keypoints
    for d in range(5):
        np.testing.assert_allclose(skel.segments[:, 3 * d, 0], kp[:, 4 * d])
        np.testing.assert_allclose(skel.segments[:, 3 * d + 2, 1], kp[:, 4 * d + 3])


def test_global_pose_is_a_rigid_motion():
    shape = HandShape.default()
    rng = np.random.default_rng(1)
    p = random_poses(rng, 1)[0]
    local = p.copy()
    local[21:] = 0
    kl = forward_kinematics(local, shape).keypoints[0]
    kw = forward_kinematics(p, shape).keypoints[0]
    R = euler_to_matrices(p[None, 21:24])[0]
    np.testing.assert_allclose(kw, kl @ R.T + p[24:27], atol=1e-9)


def test_euler_round_trip():
    rng = np.random.default_rng(2)
    for _ in range(20):
        e = rng.uniform([-180, -80, -180], [180, 80, 180])
        np.testing.assert_allclose(matrix_to_euler(euler_to_matrices(e[None])[0]), e, atol=1e-7)


def test_flexion_curls_towards_the_palm_and_zero_pose_is_flat():
    shape = HandShape.default()
    flat = forward_kinematics(np.zeros(27), shape).keypoints[0]
    # at rest the middle finger runs straight along +y, in the palm plane
    mid = flat[8:12]
    assert np.allclose(mid[:, 2], 0) and np.all(np.diff(mid[:, 1]) > 0)
    p = np.zeros(27)
    p[8] = 60.0  # middle MCP flexion
    bent = forward_kinematics(p, shape).keypoints[0]
    assert bent[11, 2] > 3.0  # the tip moves to the palm side (+z)
    np.testing.assert_allclose(bent[:8], flat[:8])  # other digits untouched


def test_palm_fold_moves_only_middle_ring_little():
    shape = HandShape.default()
    p = np.zeros(27)
    p[20] = 15.0
    flat = forward_kinematics(np.zeros(27), shape).keypoints[0]
    folded = forward_kinematics(p, shape).keypoints[0]
    moved = np.linalg.norm(folded - flat, axis=1) > 1e-9
    assert not moved[:8].any() and not moved[20:].any()
    assert moved[8:20].all()


def test_gestures_within_soft_bounds_and_distinct():
    poses = np.stack([gesture_pose(g) for g in GESTURES])
    assert np.all(soft_penalty_residuals(poses) == 0)
    d = np.linalg.norm(poses[:, None] - poses[None], axis=-1)
    assert d[np.triu_indices(3, 1)].min() > 50


def test_shape_toml_round_trip(tmp_path):
    shape = HandShape.default(hand_length=19.0, hand_width=8.0)
    shape.lengths[2, 1] += 0.3
    shape.save(tmp_path / "hand.toml")
    back = HandShape.load(tmp_path / "hand.toml")
    for name in ("lengths", "bases", "wrist", "rest_rotation", "axes", "radii", "fold_axis"):
        np.testing.assert_allclose(getattr(back, name), getattr(shape, name))
    p = gesture_pose("scissors")
    np.testing.assert_allclose(forward_kinematics(p, back).keypoints, forward_kinematics(p, shape).keypoints)


def test_tip_insets_stop_the_distal_capsules_short_of_the_tips(tmp_path):
    shape = HandShape.default()
    inset = np.array([0.4, 0.3, 0.5, 0.2, 0.35])
    shape.tip_inset = inset
    shape.save(tmp_path / "hand.toml")
    back = HandShape.load(tmp_path / "hand.toml")
    np.testing.assert_allclose(back.tip_inset, inset)
    poses = np.stack([gesture_pose(g) for g in GESTURES])
    sk, seed = forward_kinematics(poses, back), forward_kinematics(poses, HandShape.default())
    np.testing.assert_allclose(sk.keypoints, seed.keypoints)  # the keypoints stay at the phalanges' ends
    seg = sk.segments.reshape(len(poses), 5, 3, 2, 3)
    ref = seed.segments.reshape(len(poses), 5, 3, 2, 3)
    np.testing.assert_allclose(seg[:, :, :2], ref[:, :, :2])
    np.testing.assert_allclose(seg[:, :, 2, 0], ref[:, :, 2, 0])
    # each distal axis ends inset short of its tip, along the phalanx
    tip = sk.keypoints[:, 3::4][:, :5]
    along = (ref[:, :, 2, 1] - ref[:, :, 2, 0]) / back.lengths[None, :, 2, None]
    np.testing.assert_allclose(seg[:, :, 2, 1], tip - inset[None, :, None] * along, atol=1e-12)
    # a hand file from before the insets: the seed's capsules
    d = back.to_dict()
    for name in ("thumb", "index", "middle", "ring", "little"):
        d[name].pop("tip_inset")
    assert not HandShape.from_dict(d).tip_inset.any()


def test_palm_insets_move_each_quad_edge_inwards_by_its_inset(tmp_path):
    shape = HandShape.default()
    shape.palm_inset, shape.knuckle_inset, shape.triangle_radius = 0.5, 0.7, 0.45
    shape.save(tmp_path / "hand.toml")
    back = HandShape.load(tmp_path / "hand.toml")
    assert (back.palm_inset, back.knuckle_inset, back.triangle_radius) == (0.5, 0.7, 0.45)
    poses = np.stack([gesture_pose(g) for g in GESTURES])
    poses[:, 20] = [-15.0, 0.0, 10.0]  # the fold turns the little MCP's corner out of the plane
    sk, seed = forward_kinematics(poses, back), forward_kinematics(poses, HandShape.default())
    np.testing.assert_allclose(sk.keypoints, seed.keypoints)
    np.testing.assert_allclose(sk.polygons[:, 1], seed.polygons[:, 1])  # the thumb's triangle stays
    quad, ref = sk.polygons[:, 0], seed.polygons[:, 0]
    # each inset edge is parallel to its keypoints' edge, its inset inside it: the knuckle line
    # (index to little MCP) 0.7, the others 0.5 (a folded quad is not planar: there within 1%)
    normal = np.cross(ref[:, 2] - ref[:, 0], ref[:, 3] - ref[:, 1])
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    centre = ref.mean(axis=1)
    for j in range(4):
        a, b = ref[:, j], ref[:, (j + 1) % 4]
        e = (b - a) / np.linalg.norm(b - a, axis=-1, keepdims=True)
        inward = np.cross(normal, e)
        inward /= np.linalg.norm(inward, axis=-1, keepdims=True)
        assert (np.sum((centre - a) * inward, axis=-1) > 0).all()
        for corner in (quad[:, j], quad[:, (j + 1) % 4]):
            depth = np.sum((corner - a) * inward, axis=-1)
            assert depth[1] == pytest.approx([0.5, 0.7, 0.5, 0.5][j], abs=1e-9)  # unfolded
            np.testing.assert_allclose(depth, [0.5, 0.7, 0.5, 0.5][j], atol=7e-3)
    np.testing.assert_allclose(sk.palm_radii, [back.palm_radius, 0.45])
    # a hand file from before them: the seed's palm, one radius
    d = back.to_dict()
    for k in ("palm_inset", "knuckle_inset", "triangle_radius"):
        d.pop(k)
    old = HandShape.from_dict(d)
    assert old.palm_inset == old.knuckle_inset == 0.0 and old.triangle_radius == old.palm_radius


def test_palm_offset_moves_both_polygons_along_the_palms_normal(tmp_path):
    """``palm_offset``: every corner of both palm polygons moves that far along
    the quad's normal, which points palmar (the side fingers flex to); the
    insets then act in the moved plane, and the keypoints stay."""
    shape = HandShape.default()
    shape.palm_offset, shape.palm_inset = 0.35, 0.4
    shape.save(tmp_path / "hand.toml")
    back = HandShape.load(tmp_path / "hand.toml")
    assert back.palm_offset == 0.35
    poses = np.stack([gesture_pose(g) for g in GESTURES])
    poses[:, 20] = [-15.0, 0.0, 10.0]
    inset_only = HandShape.default()
    inset_only.palm_inset = 0.4
    sk, ref, seed = (forward_kinematics(poses, h) for h in (back, inset_only, HandShape.default()))
    np.testing.assert_allclose(sk.keypoints, seed.keypoints)
    q = seed.polygons[:, 0]
    normal = np.cross(q[:, 2] - q[:, 0], q[:, 3] - q[:, 1])
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    np.testing.assert_allclose(sk.polygons, ref.polygons + 0.35 * normal[:, None, None, :], atol=1e-12)
    # palmar: towards where a curled index fingertip goes (the hand frame's +z at rest)
    fist = forward_kinematics(gesture_pose("rock")[None], HandShape.default())
    flat = forward_kinematics(gesture_pose("paper")[None], HandShape.default())
    towards_tip = fist.keypoints[0, 7] - flat.keypoints[0, 4]
    assert np.dot(towards_tip, np.cross(flat.polygons[0, 0, 2] - flat.polygons[0, 0, 0],
                                        flat.polygons[0, 0, 3] - flat.polygons[0, 0, 1])) > 0
    d = back.to_dict()
    d.pop("palm_offset")
    assert HandShape.from_dict(d).palm_offset == 0.0  # a hand file from before it: the seed's palm


def test_a_scaled_hand_is_the_same_hand_larger():
    """``HandShape.scaled``: every keypoint, capsule and palm corner of a pose at
    the origin s times as far out, every radius s times, and a palm offset as
    large as its radius still allowed when the hand shrinks."""
    shape = HandShape.default()
    shape.tip_inset = np.full(5, 0.2)
    shape.palm_inset, shape.knuckle_inset, shape.triangle_radius = 0.3, 0.4, 0.5
    shape.palm_offset = shape.palm_radius
    poses = np.stack([gesture_pose(g) for g in GESTURES])
    poses[:, 24:27] = 0.0
    for s in (0.8, 1.25):
        small = shape.scaled(s)
        a, b = forward_kinematics(poses, shape), forward_kinematics(poses, small)
        for name in ("keypoints", "segments", "polygons", "radii", "palm_radii"):
            np.testing.assert_allclose(getattr(b, name), s * getattr(a, name), atol=1e-12)
        assert small.fold == shape.fold and np.array_equal(small.axes, shape.axes)


@pytest.mark.parametrize("edit, field", [
    (lambda d: d["index"].pop("lengths"), "index.lengths"),
    (lambda d: d.__setitem__("palm_offset", 5.0), "palm_offset"),
    (lambda d: d.__setitem__("palm_offset", -5.0), "palm_offset"),
    (lambda d: d.__setitem__("palm_inset", -0.2), "palm_inset"),
    (lambda d: d.__setitem__("palm_inset", 3.0), "palm_inset"),
    (lambda d: d.__setitem__("knuckle_inset", -1.0), "knuckle_inset"),
    (lambda d: d.__setitem__("triangle_radius", 0.0), "triangle_radius"),
    (lambda d: d["ring"].__setitem__("tip_inset", -0.1), "tip_inset"),
    (lambda d: d["ring"].__setitem__("tip_inset", 5.0), "tip_inset"),
    (lambda d: d["ring"].__setitem__("tip_inset", "far"), "ring.tip_inset"),
    (lambda d: d["ring"].__setitem__("axes", [[1, 0, 0]] * 3), "ring.axes"),
    (lambda d: d.pop("palm_radius"), "palm_radius"),
    (lambda d: d["thumb"].__setitem__("radii", [1, -1, 1]), "radii"),
    (lambda d: d.pop("little"), "little"),
])
def test_shape_toml_errors_name_file_and_field(tmp_path, edit, field):
    import tomli_w

    d = HandShape.default().to_dict()
    edit(d)
    path = tmp_path / "bad_hand.toml"
    path.write_text(tomli_w.dumps(d))
    with pytest.raises(FormatError) as e:
        HandShape.load(path)
    assert "bad_hand.toml" in str(e.value) and field in str(e.value)


def test_a_hand_without_the_fold_joint_ignores_the_pose_fold(tmp_path):
    """fold = false (seed 4.6): no pose value 20 moves any keypoint; the thumb, index and wrist
    are where the folding hand puts them, the folded digits where it puts them unfolded."""
    rng = np.random.default_rng(3)
    folding = HandShape.default()
    rigid = HandShape(folding.lengths, folding.bases, folding.wrist, folding.rest_rotation, folding.axes,
                      folding.radii, folding.palm_radius, folding.fold_axis, folding.hand_length,
                      folding.hand_width, fold=False)
    p = random_poses(rng, 6)
    p[:, 20] = rng.uniform(10, 30, 6)  # folded well away from 0
    flat = p.copy()
    flat[:, 20] = 0.0
    kp = forward_kinematics(p, rigid).keypoints
    np.testing.assert_allclose(kp, forward_kinematics(flat, rigid).keypoints)
    np.testing.assert_allclose(kp, forward_kinematics(flat, folding).keypoints)
    folded = forward_kinematics(p, folding).keypoints
    np.testing.assert_allclose(kp[:, :8], folded[:, :8])
    np.testing.assert_allclose(kp[:, 20:], folded[:, 20:])
    assert np.linalg.norm(kp[:, 8:20] - folded[:, 8:20], axis=-1).min() > 0.05
    # the file says fold = false, and only then
    rigid.save(tmp_path / "rigid.toml")
    folding.save(tmp_path / "folding.toml")
    assert "fold = false" in (tmp_path / "rigid.toml").read_text()
    assert "fold =" not in (tmp_path / "folding.toml").read_text()
    assert HandShape.load(tmp_path / "rigid.toml").fold is False
    assert HandShape.load(tmp_path / "folding.toml").fold is True
    (tmp_path / "bad.toml").write_text((tmp_path / "rigid.toml").read_text().replace("fold = false", "fold = 0"))
    with pytest.raises(FormatError) as e:
        HandShape.load(tmp_path / "bad.toml")
    assert e.value.field == "fold"


@pytest.mark.parametrize("fold", [True, False])
def test_batched_chains_equal_one_pose_one_joint_at_a_time(fold):
    """The five digits' chains computed side by side, held to each pose's chain
    built joint by joint with scipy's rotations (eq. 2.1's product of joint
    rotations along each digit)."""
    from scipy.spatial.transform import Rotation

    shape = HandShape.default()
    shape.fold = fold
    rng = np.random.default_rng(4)
    poses = rng.uniform(-60, 60, (6, 27))
    poses[:, 24:] = rng.normal(0, 10, (6, 3))
    got = forward_kinematics(poses, shape).keypoints

    def turn(axis, deg):
        a = np.asarray(axis, dtype=float)
        return Rotation.from_rotvec(np.radians(deg) * a / np.linalg.norm(a)).as_matrix()

    for p, kp in zip(poses, got):
        R_hand = Rotation.from_euler("ZYX", p[[23, 22, 21]], degrees=True).as_matrix()
        fold_R = turn(shape.fold_axis, p[20] if fold else 0.0)
        for d in range(5):
            rv = np.radians(shape.rest_rotation[d])
            R = Rotation.from_rotvec(rv).as_matrix() if np.linalg.norm(rv) > 1e-12 else np.eye(3)
            base = shape.bases[d].astype(float)
            if d >= 2:
                base = fold_R @ (base - shape.bases[0]) + shape.bases[0]
                R = fold_R @ R
            q = p[4 * d:4 * d + 4]
            R = R @ turn(shape.axes[d, 3], q[3]) @ turn(shape.axes[d, 0], q[0])
            joint = base
            expected = [joint]
            for s in range(3):
                if s:
                    R = R @ turn(shape.axes[d, s], q[s])
                joint = joint + R[:, 1] * shape.lengths[d, s]
                expected.append(joint)
            world = np.stack(expected) @ R_hand.T + p[24:27]
            np.testing.assert_allclose(kp[4 * d:4 * d + 4], world, atol=1e-9)
        np.testing.assert_allclose(kp[20:22], shape.wrist @ R_hand.T + p[24:27], atol=1e-9)
