import cv2
import numpy as np

from common.gestures import gesture_pose
from common.hand import HandShape
from common.primitives import pose_primitives
from common.rig import default_rig
from coordinator.evaluation.overlay import contact_sheet, overlay
from coordinator.synthesis.synth import rasterize


def _coloured(img):
    # the silhouette is drawn in grey levels; the skeleton in colours
    return (img.max(axis=2).astype(int) - img.min(axis=2)) > 60


def test_overlay_draws_the_pose_where_its_silhouette_is():
    shape = HandShape.default()
    cams = default_rig(2, (96, 96))
    pose = gesture_pose("paper")
    pr = pose_primitives(pose[None], shape, cams)
    for c, cam in enumerate(cams):
        sil = rasterize(pr.caps[0, c], pr.polys[0, c], pr.poly_r[0, c], cam.size)
        img = overlay(sil, pose, shape, cam, scale=2)
        assert img.shape == (192, 192, 3)
        col = _coloured(img)
        big = cv2.resize(sil.astype(np.uint8), (192, 192), interpolation=cv2.INTER_NEAREST)
        near = cv2.dilate(big, np.ones((5, 5), np.uint8)) > 0
        assert col.sum() > 100
        assert np.mean(near[col]) > 0.95
        # a pose moved far away is drawn away from the silhouette
        moved = pose.copy()
        moved[24] += 12
        col2 = _coloured(overlay(sil, moved, shape, cam, scale=2))
        assert np.mean(near[col2]) < 0.6


def test_contact_sheet_png(tmp_path):
    shape = HandShape.default()
    cams = default_rig(3, (64, 64))
    sils = np.zeros((3, 64, 64), bool)
    rows = [(f, sils, gesture_pose(g)) for f, g in ((0, "rock"), (5, "paper"))]
    p = contact_sheet(tmp_path / "sheet.png", rows, shape, cams, scale=2, caption="test")
    img = cv2.imread(str(p))
    assert img.shape == (22 + 2 * 128, 3 * 128, 3)
    assert not list(tmp_path.glob(".*tmp*"))
