"""The silhouette cut beyond the wrist (common/wrist.py) against brute-force ray casting."""
import numpy as np
import pytest

from common.camera import Camera
from common.gestures import gesture_pose
from common.hand import HandShape, keypoints3d
from common.primitives import pose_primitives
from common.rig import default_rig
from common.render import render_sdf
from common.wrist import FOREARM_LENGTH, FOREARM_RADIUS, KEEP_PX, cut_beyond_wrist

SIZE = (64, 64)


def _rays_hit_cylinder(cam: Camera, a: np.ndarray, b: np.ndarray, radius: float) -> np.ndarray:
    """(H, W) bool: whether the ray through each pixel centre meets the solid
    cylinder from a to b, by sampling each ray densely (brute force)."""
    v, u = np.mgrid[0:SIZE[1], 0:SIZE[0]]
    pix = np.stack([u.ravel(), v.ravel()], axis=1).astype(float)
    K = cam.matrix
    d_cam = np.stack([(pix[:, 0] - K[0, 2]) / K[0, 0], (pix[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(pix))], axis=1)
    R = cam.R_cam_from_world
    d_world = d_cam @ R  # R^T d
    centre = cam.center_world
    axis = (b - a) / np.linalg.norm(b - a)
    hit = np.zeros(len(pix), dtype=bool)
    for s in np.linspace(10.0, 130.0, 1200):
        x = centre + s * d_world
        t = (x - a) @ axis
        lateral = np.linalg.norm((x - a) - t[:, None] * axis, axis=1)
        hit |= (t >= 0) & (t <= np.linalg.norm(b - a)) & (lateral <= radius)
    return hit.reshape(SIZE[1], SIZE[0])


@pytest.mark.parametrize("gesture,rotation", [("paper", (0, 0, 0)), ("rock", (20, -15, 30))])
def test_the_cut_is_the_forearm_cylinders_image(gesture, rotation):
    shape = HandShape.default()
    pose = gesture_pose(gesture, rotation)
    cams = default_rig(3, SIZE)
    kp = keypoints3d(pose, shape)
    wrist = kp[[20, 21]].mean(axis=0)
    axis = kp[[4, 8, 12, 16]].mean(axis=0) - wrist
    axis /= np.linalg.norm(axis)
    radius = FOREARM_RADIUS * 0.5 * np.linalg.norm(kp[20] - kp[21])
    full = np.ones((len(cams), SIZE[1], SIZE[0]), dtype=bool)
    cut = cut_beyond_wrist(full, pose, shape, cams, margin=1.5)
    prims = pose_primitives(pose[None], shape, cams)
    for c, cam in enumerate(cams):
        truth = _rays_hit_cylinder(cam, wrist - 1.5 * axis, wrist - (1.5 + FOREARM_LENGTH) * axis, radius)
        field = render_sdf(prims.caps[0, c], prims.polys[0, c], prims.poly_r[0, c], SIZE)
        hand = field < 0
        # the removed pixels are those whose rays meet the cylinder, less the
        # estimate's own pixels (within KEEP_PX), up to the outline's pixels
        expected = truth & (field > KEEP_PX)
        removed = ~cut[c]
        assert (removed != expected).sum() <= 0.02 * expected.sum() + 4 * np.sqrt(expected.sum())
        assert expected.sum() > 50
        # the model's own hand is always kept
        assert np.all(cut[c][hand])


def test_a_forearm_behind_the_camera_cuts_nothing():
    shape = HandShape.default()
    pose = gesture_pose("paper")
    kp = keypoints3d(pose, shape)
    wrist = kp[[20, 21]].mean(axis=0)
    axis = kp[[4, 8, 12, 16]].mean(axis=0) - wrist
    # a camera in front of the fingers, looking back along the hand away from the forearm
    eye = wrist + 30 * axis / np.linalg.norm(axis)
    cam = Camera.look_at("ahead", SIZE, 28.0, eye=eye, target=eye + axis, up=kp[20] - kp[21])
    sils = np.ones((1, SIZE[1], SIZE[0]), dtype=bool)
    np.testing.assert_array_equal(cut_beyond_wrist(sils, pose, shape, [cam], 1.5), sils)


def test_bad_arguments_are_refused():
    shape = HandShape.default()
    cams = default_rig(2, SIZE)
    with pytest.raises(ValueError, match="silhouettes"):
        cut_beyond_wrist(np.zeros((3, 64, 64), bool), gesture_pose("paper"), shape, cams, 1.0)
    with pytest.raises(ValueError, match="margin"):
        cut_beyond_wrist(np.zeros((2, 64, 64), bool), gesture_pose("paper"), shape, cams, -1.0)
