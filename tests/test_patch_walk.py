"""The patch layout's camera half (``worker.chamfer_cuda``): the silhouette's
patches must hold every silhouette pixel once, each in its 8 x 4 block with a
disc that holds it; a patch's decision must keep every primitive that is the
nearest at one of its pixels and call a patch covered only where the hand
covers all of it; and the layout must give the reference's numbers on
silhouettes of many rounds of patches."""
from __future__ import annotations

import numpy as np
import pytest
import warp as wp
from scipy import ndimage

from common.hand import HandShape
from common.primitives import pose_primitives
from common.render import METRICS, ChamferSettings, _pixel_grid, primitive_sdfs
from worker.evaluators import LocalEvaluator
from test_pixel_bounds import records_of
from test_pose_chamfer import cpu_blocks, layout_config, odd_rig, random_poses, scene
from test_raster import framed
from worker.frame_tables import PATCH_PIXELS, PATCH_WIDTH, TILE_SIZE, FrameTables, SilhouetteFrame, TilingOrder, \
    frame_patches, silhouette_patches
from worker.chamfer_cuda import patch_decision
from worker.pose_chamfer import WarpPoseChamfer
from worker.sdf import CompactPrims

DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() > 0 else [])
# the tests' kernels run forward only: no adjoints to compile
wp.set_module_options({"enable_backward": False})


def blob(rng: np.random.Generator, width: int, height: int, fill: float = 0.55) -> np.ndarray:
    return ndimage.binary_opening(rng.random((height, width)) < fill, iterations=1)


@pytest.mark.parametrize("patch", [PATCH_WIDTH, 16])
@pytest.mark.parametrize("coarse", [1, 2, 4, 8])
@pytest.mark.parametrize(("width", "height"), [(37, 29), (56, 44), (130, 70)])
def test_patches_hold_every_silhouette_pixel_once(width: int, height: int, coarse: int, patch: int) -> None:
    """Patches of the default width and twice it; where the coarse tiles are
    narrower than a patch (and not the fine tiles), a block's pixels are not one
    slice of the walk, and it may come in several patches."""
    rng = np.random.default_rng(width * coarse)
    sil = blob(rng, width, height)
    packed, fine, _ = TilingOrder(width, height, coarse).tiles(sil)
    ranges, discs = silhouette_patches(packed, fine, patch)
    split = 1 < coarse and TILE_SIZE * coarse < patch
    u = packed & 0xFFFF
    v = packed >> 16
    # the slices follow each other and cover the list
    assert ranges[0, 0] == 0 and np.all(ranges[1:, 0] == ranges[:-1, 0] + ranges[:-1, 1])
    assert ranges[-1, 0] + ranges[-1, 1] == len(packed) == sil.sum()
    assert np.all((ranges[:, 1] >= 1) & (ranges[:, 1] <= patch * TILE_SIZE))
    assert PATCH_PIXELS == PATCH_WIDTH * TILE_SIZE == 32
    blocks = set()
    for (start, count), (cx, cy, radius, _) in zip(ranges, discs):
        pu, pv = u[start:start + count], v[start:start + count]
        # one block of the image, and no other patch of it unless split
        block = (int(pu[0]) // patch, int(pv[0]) // TILE_SIZE)
        assert np.all(pu // patch == block[0]) and np.all(pv // TILE_SIZE == block[1])
        assert split or block not in blocks
        blocks.add(block)
        assert cx == 0.5 * (pu.min() + pu.max()) and cy == 0.5 * (pv.min() + pv.max())
        exact = np.sqrt(((pu - cx) ** 2 + (pv - cy) ** 2).max())
        # rounded up to float32, no further
        assert np.float64(radius) >= exact and np.float64(np.nextafter(radius, np.float32(0.0))) < exact \
            or radius == exact == 0.0
    if patch != PATCH_WIDTH:
        return
    # the device tables (of the default width): the same patches, and each pixel's own
    frame = SilhouetteFrame((width, height), 2, 100.0, "cpu", coarse, patches=True)
    frame.upload(np.stack([sil, np.zeros_like(sil)]))
    t = frame.tables
    assert t.sil_patch_count.numpy().tolist() == [len(ranges), 0]
    np.testing.assert_array_equal(t.sil_patch_ranges.numpy()[0, :len(ranges)], ranges)
    np.testing.assert_array_equal(t.sil_patch_discs.numpy()[0, :len(ranges)], discs)
    owner = np.repeat(np.arange(len(ranges)), ranges[:, 1])
    np.testing.assert_array_equal(t.sil_pixel_patch.numpy()[0, :len(packed)], owner)


def test_a_frames_patches_in_one_pass_are_each_cameras_own() -> None:
    """``frame_patches`` over cameras with empty silhouettes first, between and
    last gives each camera the patches of a pass over it alone."""
    rng = np.random.default_rng(5)
    order = TilingOrder(37, 29, 2)
    empty = np.zeros((29, 37), dtype=bool)
    corner = empty.copy()
    corner[0, 0] = True
    # two cameras in a row whose last and first patches lie at the same place (the corner)
    sils = [empty, blob(rng, 37, 29), empty, np.ones((29, 37), dtype=bool), blob(rng, 37, 29, 0.3), corner, corner,
            empty]
    lists = [order.tiles(sil)[:2] for sil in sils]
    together = frame_patches(lists)
    for (packed, fine), (ranges, discs) in zip(lists, together):
        alone = frame_patches([(packed, fine)])[0]
        np.testing.assert_array_equal(ranges, alone[0])
        np.testing.assert_array_equal(discs, alone[1])
    assert [len(together[i][0]) for i in (0, 2, 7)] == [0, 0, 0] and len(together[3][0]) == 5 * 8  # 37 x 29 whole
    for c in (5, 6):
        np.testing.assert_array_equal(together[c][0], [[0, 1]])
        np.testing.assert_array_equal(together[c][1], [[0.0, 0.0, 0.0, 0.0]])


def test_no_silhouette_has_no_patches_and_widths_are_checked() -> None:
    packed, fine, _ = TilingOrder(20, 12, 2).tiles(np.zeros((12, 20), dtype=bool))
    ranges, discs = silhouette_patches(packed, fine)
    assert ranges.shape == (0, 2) and discs.shape == (0, 4)
    packed, fine, _ = TilingOrder(20, 12, 2).tiles(np.ones((12, 20), dtype=bool))
    for width in (0, 2, 6, 12):
        with pytest.raises(ValueError, match="patch width: expected a power of two"):
            silhouette_patches(packed, fine, width)


@wp.kernel
def patch_decisions_kernel(prims: CompactPrims, frame: FrameTables, out: wp.array3d(dtype=wp.vec2i)):
    """Each patch's decision."""
    p, c, g = wp.tid()
    if g < frame.sil_patch_count[c]:
        out[p, c, g] = patch_decision(prims, p, c, frame.sil_patch_discs[c, g])


def primitive_distances(prims, p: int, c: int, size: tuple[int, int]) -> np.ndarray:
    """R_i (17, H, W) of every primitive of (candidate p, camera c), float64 as the reference."""
    return primitive_sdfs(prims.caps[p, c], prims.polys[p, c], prims.poly_r[p, c], *_pixel_grid(size))


def distances_at(prims, p: int, c: int, x: float, y: float) -> np.ndarray:
    """R_i (17,) of every primitive of (candidate p, camera c) at one point, float64."""
    return primitive_sdfs(prims.caps[p, c], prims.polys[p, c], prims.poly_r[p, c], np.array([x]), np.array([y]))[:, 0]


ODD_SIZE = (53, 42)  # neither side a multiple of a patch's 8 x 4: the border patches are clipped


@pytest.mark.parametrize("device", DEVICES)
def test_a_patch_keeps_every_primitive_nearest_at_its_pixels(device: str) -> None:
    """For random hands over silhouettes that fill most of the odd rig's images
    (of a size that clips the border patches): at each pixel of a patch, R over
    the patch's mask is R over all primitives (outside the hand) or below zero
    with it (inside); the patch's first primitive is in its mask; a patch called
    covered is covered everywhere; and the mask is the rule's own, rebuilt in
    float64 at the patch's centre (R_i(o) < R(o) + 2 (rho + 1e-3)), wherever a
    distance is not within rounding of the limit."""
    rng = np.random.default_rng(3)
    shape = HandShape.default()
    cams = odd_rig(ODD_SIZE)
    width, height = ODD_SIZE
    poses = random_poses(rng, 6)
    prims_np = pose_primitives(poses, shape, cams)
    sils = np.stack([blob(rng, width, height, 0.8) for _ in cams])
    frame = SilhouetteFrame((width, height), len(cams), 100.0, device, 2, patches=True)
    frame.upload(sils)
    t = frame.tables
    count = int(t.sil_patch_count.numpy().max())
    out = wp.zeros((len(poses), len(cams), count), dtype=wp.vec2i, device=device)
    wp.launch(patch_decisions_kernel, dim=out.shape, inputs=[records_of(prims_np, device), t, out], device=device)
    decisions = out.numpy()
    ranges = t.sil_patch_ranges.numpy()
    discs = t.sil_patch_discs.numpy()
    packed = t.sil_pixels.numpy()
    covered_patches = dropped = 0
    for c in range(len(cams)):
        for p in range(len(poses)):
            dist = primitive_distances(prims_np, p, c, (width, height))
            for g in range(int(t.sil_patch_count.numpy()[c])):
                mask, first = (int(x) for x in decisions[p, c, g])
                start, n = ranges[c, g]
                pu = packed[c, start:start + n] & 0xFFFF
                pv = packed[c, start:start + n] >> 16
                every = dist[:, pv, pu].min(axis=0)
                cx, cy, radius = (float(x) for x in discs[c, g, :3])
                centre = distances_at(prims_np, p, c, cx, cy)
                reach = radius + 1e-3
                if mask == 0:
                    covered_patches += 1
                    assert np.all(every < 0.0), (p, c, g)
                    assert centre.min() < -reach + 1e-4
                    continue
                assert centre.min() > -reach - 1e-4
                assert (mask >> first) & 1
                chosen = [i for i in range(17) if (mask >> i) & 1]
                dropped += 17 - len(chosen)
                own = dist[chosen][:, pv, pu].min(axis=0)
                outside = every >= 1e-3
                np.testing.assert_allclose(own[outside], every[outside], rtol=1e-6, atol=1e-4)
                assert np.all(own[every <= -1e-3] < 0.0)
                limit = centre.min() + 2.0 * reach
                clear = np.abs(centre - limit) > 1e-4
                bits = np.array([(mask >> i) & 1 for i in range(17)], dtype=bool)
                np.testing.assert_array_equal(bits[clear], (centre < limit)[clear])
    # the scene decides both ways: neither check is empty
    assert covered_patches > 20 and dropped > 1000


def rounds_scene(seed: int, count: int) -> tuple:
    """The odd rig at ODD_SIZE: a camera whose silhouette is the whole image, one
    of a random blob and one empty; ``count`` poses, the first far off to the side."""
    rng = np.random.default_rng(seed)
    shape = HandShape.default()
    cams = odd_rig(ODD_SIZE)
    width, height = ODD_SIZE
    sils = np.stack([np.ones((height, width), dtype=bool), blob(rng, width, height), np.zeros((height, width), bool)])
    poses = random_poses(rng, count)
    poses[0, 24] = 5000.0
    return shape, cams, sils, poses


# 25 lanes: rounds of fewer decisions than PATCH_ROUND; 64: lanes beyond a
# round's, which decide nothing (any count above 32 takes that path, and
# each count is a CPU compile of its own)
ROUND_LAYOUTS = [("sweep-raster-patch", 32), ("sweep-raster-patch", 64), ("sweep-raster-patch", 25)]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize(("layout", "lanes"), ROUND_LAYOUTS)
@pytest.mark.parametrize("metric", METRICS)
def test_many_rounds_of_patches_give_the_reference(metric: str, layout: str, lanes: int, device: str) -> None:
    """A camera whose silhouette is the whole image (three rounds of 32
    decisions, the last part-full, clipped patches along two borders), one of a
    random blob and one empty, with a hand far off to the side among the
    candidates, blocks of 25 to 64 lanes: the reference's numbers."""
    settings = ChamferSettings(metric=metric, w1=1.0, w2=0.5)
    shape, cams, sils, poses = rounds_scene(7, 5)
    reference = LocalEvaluator(shape, cams, settings, backend="numpy")
    reference.set_frame(0, sils)
    with cpu_blocks(lanes > 1):
        chamfer = framed(shape, cams, sils, settings, device, layout, lanes)
        patches = int(chamfer.frame.tables.sil_patch_count.numpy()[0])
        assert 2 * 32 < patches < 3 * 32
        got = chamfer.evaluate_poses(poses)
    np.testing.assert_allclose(got, reference.evaluate(poses), rtol=1e-4, atol=1e-3)


def test_only_the_patch_layouts_build_patches_and_adopt_frames_with_them() -> None:
    """Other layouts leave the patches out of a frame (their host time); a patch
    layout refuses to read such a frame and reads a patch layout's."""
    shape, cams, sils, poses = scene(9, 4)
    with cpu_blocks(True):
        sil = framed(shape, cams, sils, ChamferSettings(), "cpu", "sweep-raster-sil", 32)
        assert not sil.frame.patches and sil.frame.tables.sil_patch_count.numpy().tolist() == [0, 0, 0]
        config = layout_config("cpu", "sweep-raster-patch")
        patch = WarpPoseChamfer(shape, cams, config=config)
        with pytest.raises(ValueError, match="no silhouette patches"):
            patch.adopt_frame(sil)
        patch.set_frame(sils)
        assert patch.frame.patches and patch.frame.tables.sil_patch_count.numpy()[0] > 0
        other = WarpPoseChamfer(shape, cams, config=config)
        other.adopt_frame(patch)
        np.testing.assert_array_equal(other.evaluate_poses(poses), patch.evaluate_poses(poses))
