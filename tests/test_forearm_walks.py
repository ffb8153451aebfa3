"""The CUDA kernels' walks with the candidates' forearms (ChamferSettings.forearm)
against the numpy reference, on Warp's CPU device with ``enable_cpu_blocks``
(the GPU's path) and on a GPU where there is one."""
from __future__ import annotations

import numpy as np
import pytest

from common.gestures import gesture_pose
from common.hand import HandShape
from common.primitives import pose_primitives
from common.render import (ChamferSettings, capsule_records, forearm_covers, primitive_sdfs, reference_distances,
                           render_sdf)
from common.rig import default_rig
from common.wrist import forearm_capsules
from test_pose_chamfer import DEVICES, cpu_blocks, layout_config
from worker import pose_chamfer
from worker.evaluators import LocalEvaluator
from worker.frame_tables import TilingOrder, silhouette_patches
from worker.pose_chamfer import WarpPoseChamfer

SIZE = (64, 64)
# the block walks and the tilings that decide their tiles differently: patches
# (their own 8 x 4 px), fine 4 px tiles and the default 32 px ones
WALKS = [("sweep-raster-patch", None), ("sweep-raster-sil", 1), ("sweep-raster-sil", 8)]


def forearm_scene():
    """The default hand, three cameras, silhouettes of one pose's hand and its
    forearm, six candidates (the pose, then five about it) and each one's
    forearm (P, C, 5): 0 the pose's own (every silhouette pixel explained), 1
    and 2 their own (part of the forearm's pixels), 3 off every image and 4
    behind the camera (r < 0, as ``forearm_capsules`` gives it; nothing), 5 a
    capsule across the middle of its hand (the hand covers part of it, the
    rest explains silhouette pixels on either side)."""
    shape = HandShape.default()
    cams = default_rig(3, SIZE)
    pose = gesture_pose("paper", (10, -5, 15))
    own = forearm_capsules(pose, shape, cams, 1.5)[0]
    prims = pose_primitives(pose[None], shape, cams)
    v, u = np.mgrid[0:SIZE[1], 0:SIZE[0]]
    sils = np.stack([(render_sdf(prims.caps[0, c], prims.polys[0, c], prims.poly_r[0, c], SIZE) < 0)
                     | forearm_covers(capsule_records(own[c]), u, v) for c in range(len(cams))])
    rng = np.random.default_rng(21)
    poses = np.vstack([pose, pose + rng.normal(0.0, 4.0, (5, 27)) * np.r_[np.ones(24), 0.3 * np.ones(3)]])
    arms = forearm_capsules(poses, shape, cams, 1.5)
    arms[0] = own
    arms[3] = (-500.0, -500.0, -400.0, -520.0, 6.0)
    arms[4, :, 4] = -1.0
    hand = pose_primitives(poses[5:], shape, cams)
    for c in range(len(cams)):
        # through the hand's deepest pixel, where the walks decide patches and tiles covered
        r = render_sdf(hand.caps[0, c], hand.polys[0, c], hand.poly_r[0, c], SIZE)
        deepest = np.array(np.unravel_index(np.argmin(r), r.shape)[::-1], dtype=float)
        arms[5, c] = (*(deepest - (40.0, 10.0)), *(deepest + (40.0, 10.0)), 6.0)
    return shape, cams, sils, poses, arms


def expected_distances(shape, cams, sils, poses, arms, settings):
    prims = pose_primitives(poses, shape, cams)
    forearm = capsule_records(arms) if settings.forearm_on else None
    return reference_distances(prims.caps, prims.polys, prims.poly_r, sils, settings, forearm)


def decided_covered(prims, p: int, c: int, sil: np.ndarray, arm: np.ndarray) -> tuple[int, int]:
    """(patches, 4 px tiles) of silhouette ``sil`` that the walks decide covered
    by candidate p's hand at their centres and that hold a pixel of ``arm``
    (``chamfer_cuda.patch_decision``, ``tiles.tile_settled``, with TILE_EPS)."""
    def centre_r(x, y):
        return primitive_sdfs(prims.caps[p, c], prims.polys[p, c], prims.poly_r[p, c], x, y).min(axis=0)

    packed, fine, _ = TilingOrder(*SIZE, 8).tiles(sil)
    ranges, discs = silhouette_patches(packed, fine)
    u, v = packed & 0xFFFF, packed >> 16
    covered = centre_r(discs[:, 0], discs[:, 1]) < -(discs[:, 2] + 1e-3)
    patches = sum(arm[v[s:s + n], u[s:s + n]].any() for (s, n), hit in zip(ranges, covered) if hit)
    v0, u0 = (a.ravel() for a in np.mgrid[0:SIZE[1]:4, 0:SIZE[0]:4])
    inside = centre_r(u0 + 1.5, v0 + 1.5) < -np.hypot(1.5, 1.5) - 1e-3
    tiles = sum((sil & arm)[b:b + 4, a:a + 4].any() for a, b, hit in zip(u0, v0, inside) if hit)
    return int(patches), int(tiles)


def test_the_scene_has_every_case() -> None:
    """What the walks' test below relies on: silhouette pixels the candidates'
    forearms cover and the hand leaves (R >= 0); candidate 5's forearm over
    patches and 4 px tiles the walks decide covered without a pixel tested;
    forearms 3 and 4 that cover none."""
    shape, cams, sils, poses, arms = forearm_scene()
    prims = pose_primitives(poses, shape, cams)
    v, u = np.mgrid[0:SIZE[1], 0:SIZE[0]]
    explained, decided = np.zeros((6, 3), int), np.zeros((3, 2), int)
    for p in range(6):
        for c in range(3):
            r = render_sdf(prims.caps[p, c], prims.polys[p, c], prims.poly_r[p, c], SIZE)
            arm = forearm_covers(capsule_records(arms[p, c]), u, v)
            explained[p, c] = np.count_nonzero(sils[c] & arm & (r >= 0))
            if p == 5:
                decided[c] = decided_covered(prims, p, c, sils[c], arm)
    assert np.all(explained[[0, 1, 2, 5]] > 10), explained
    assert np.all(explained[[3, 4]] == 0), explained
    assert np.all(decided.sum(axis=0) >= 2), decided


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("metric", ["chamfer", "half_camera"])
@pytest.mark.parametrize(("layout", "coarse"), WALKS)
def test_block_walks_take_the_candidates_forearms(monkeypatch, device: str, metric: str, layout: str,
                                                  coarse: int | None) -> None:
    """Both CUDA walks give the numpy reference's numbers with each candidate's
    forearm, on a GPU or on the CPU's blocks, and with forearms off the same
    scene's other numbers: forearms that cover nothing change nothing, the
    others lower the camera half; candidate 5's over the hand, where patches and
    tiles are decided covered, counts as the reference does."""
    shape, cams, sils, poses, arms = forearm_scene()
    # the kernel's forearms are the scene's, whatever the poses' own
    monkeypatch.setattr(pose_chamfer, "forearm_capsules", lambda *_: arms)
    got = {}
    for name, forearm in (("on", 1.5), ("off", None)):
        settings = ChamferSettings(metric=metric, forearm=forearm)
        with cpu_blocks(True):
            chamfer = WarpPoseChamfer(shape, cams, settings, device=device,
                                      config=layout_config(device, layout, "32", coarse))
            chamfer.set_frame(sils)
            got[name] = chamfer.evaluate_poses(poses)
        np.testing.assert_allclose(got[name], expected_distances(shape, cams, sils, poses, arms, settings),
                                   rtol=1e-4, atol=1e-3)
    if metric == "half_camera":
        np.testing.assert_allclose(got["on"][:, 0], 0.0, atol=1e-6)
    np.testing.assert_array_equal(got["on"][:, [3, 4]], got["off"][:, [3, 4]])
    assert np.all(got["on"][:, [0, 1, 2, 5]] < got["off"][:, [0, 1, 2, 5]] - 0.02), got


@pytest.mark.parametrize("layout", ["sweep-raster-patch", "sweep-raster-sil"])
def test_the_evaluator_takes_forearms_on_a_cuda_layout(layout: str) -> None:
    """The evaluator on a CUDA layout (on the CPU with ``enable_cpu_blocks``)
    with ChamferSettings.forearm: the numpy evaluator's numbers, not those
    without forearms."""
    shape, cams, sils, poses, _ = forearm_scene()
    out = {}
    for name, settings in (("on", ChamferSettings(forearm=1.5)), ("off", ChamferSettings())):
        reference = LocalEvaluator(shape, cams, settings, backend="numpy")
        reference.set_frame(0, sils)
        out[name, "numpy"] = reference.evaluate(poses)
        with cpu_blocks(True):
            # one thread: a block kernel on Warp's CPU device is not for several at once (worker/chamfer.py)
            ev = LocalEvaluator(shape, cams, settings, kernel={"layout": layout, "block_dim": 32}, threads=1)
            assert ev.kernel_config.layout == layout
            ev.set_frame(0, sils)
            out[name, "warp"] = ev.evaluate(poses)
    np.testing.assert_allclose(out["on", "warp"], out["on", "numpy"], rtol=1e-4, atol=1e-3)
    assert np.all(out["on", "numpy"][:, 0] == 0.0) and np.all(out["off", "warp"][:, 0] > 0.5)
