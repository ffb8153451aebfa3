import numpy as np
import pytest

from common.gestures import GESTURES, gesture_pose
from common.hand import HandShape, forward_kinematics
from common.rig import default_rig
from coordinator.calibration.keypoint_pose import fit_pose, kabsch, triangulate


@pytest.fixture(scope="module")
def rig():
    return HandShape.default(), default_rig(5, (128, 128))


def labels_for(pose, shape, cams, rng, noise=0.5):
    kp = forward_kinematics(pose, shape).keypoints[0]
    return np.stack([np.c_[c.project(kp) + rng.normal(0, noise, (22, 2)), np.ones(22)] for c in cams]), kp


@pytest.mark.parametrize("gesture", GESTURES)
def test_pose_from_keypoints_recovers_known_pose(rig, gesture):
    shape, cams = rig
    rng = np.random.default_rng(GESTURES.index(gesture))
    true = gesture_pose(gesture, rotation=(12, -20, 8), position=(1.5, -2.0, 3.0))
    true[:20] += rng.normal(0, 5, 20)
    labels, kp = labels_for(true, shape, cams, rng)
    fit = fit_pose(cams, labels, shape)
    err = np.linalg.norm(forward_kinematics(fit.pose, shape).keypoints[0] - kp, axis=1)
    assert err.max() < 0.5, err.max()
    assert fit.rms_px < 1.0  # about the label noise (0.5 px per axis)


def test_occluded_labels_count_less(rig):
    shape, cams = rig
    rng = np.random.default_rng(7)
    true = gesture_pose("paper")
    labels, kp = labels_for(true, shape, cams, rng, noise=0.0)
    # one camera's index tip is badly mislabelled but marked as occluded (w = 0.1)
    labels[0, 7, :2] += 15
    labels[0, 7, 2] = 0.1
    fit = fit_pose(cams, labels, shape)
    tip = forward_kinematics(fit.pose, shape).keypoints[0, 7]
    assert np.linalg.norm(tip - kp[7]) < 0.6


def test_triangulation_and_kabsch(rig):
    shape, cams = rig
    rng = np.random.default_rng(3)
    pts = rng.normal(0, 5, (22, 3)) + [0, 9, 0]
    labels = np.stack([np.c_[c.project(pts), np.ones(22)] for c in cams])
    np.testing.assert_allclose(triangulate(cams, labels), pts, atol=1e-6)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R *= np.sign(np.linalg.det(R))
    R2, t = kabsch(pts, pts @ R.T + [1, 2, 3])
    np.testing.assert_allclose(R2, R, atol=1e-9)
    np.testing.assert_allclose(t, [1, 2, 3], atol=1e-9)


def test_unlabelled_keypoints_are_refused(rig):
    shape, cams = rig
    labels, _ = labels_for(gesture_pose("rock"), shape, cams, np.random.default_rng(0))
    labels[1:, 3, 2] = 0  # thumb tip labelled in one camera only
    with pytest.raises(ValueError, match="keypoint 3"):
        fit_pose(cams, labels, shape)
    with pytest.raises(ValueError, match="expected shape"):
        fit_pose(cams, labels[:, :10], shape)


def test_batched_jacobian_is_scipys_forward_difference(rig):
    """The 27 shifted poses in one batch give the Jacobian that 27 separate
    evaluations give, and the residuals of a batch are those of its rows."""
    from scipy.optimize._numdiff import approx_derivative

    from coordinator.calibration.keypoint_pose import _jacobian, _residuals

    shape, cams = rig
    rng = np.random.default_rng(11)
    pose = gesture_pose("scissors", rotation=(30, -10, 5), position=(1.0, 0.5, -2.0))
    pose[:20] += rng.normal(0, 8, 20)
    pose[3] = -0.0  # the sign of the step at zero
    labels, _ = labels_for(pose + rng.normal(0, 2, 27), shape, cams, rng)
    labels[1, 4:9, 2] = 0.0  # some unlabelled keypoints
    sqrt_w = np.sqrt(labels[:, :, 2])
    args = (shape, cams, labels, sqrt_w)
    batch = np.stack([pose, pose + 1.0, pose - 3.0])
    np.testing.assert_array_equal(_residuals(batch, *args)[2], _residuals(batch[2], *args))
    reference = approx_derivative(lambda p: _residuals(p, *args), pose, method="2-point")
    np.testing.assert_array_equal(_jacobian(pose, *args), reference)
