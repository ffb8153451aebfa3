"""The rendered half's bitmask (``worker.raster``): the bitmask a block marks, a
lane a (piece, row) pair, must hold exactly the pixels the per-pixel test
covers, whichever lanes mark it and however the image is cut into bands and
column chunks; a word's sums must be its pixels' own."""
from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from common.hand import HandShape
from common.primitives import pose_primitives
from common.render import ChamferSettings
from worker.evaluators import LocalEvaluator
from test_pixel_bounds import masked_covers, records_of
from test_polygon_records import SHAPES, lone_polygon
from test_pose_chamfer import cpu_blocks, frame_silhouettes, layout_config, odd_rig, random_poses, scene
from worker.frame_tables import SilhouetteFrame
from worker.kernel_config import KernelConfig
from worker.lanes import block_lanes, serial_lane
from worker.pose_chamfer import WarpPoseChamfer
from worker.raster import PIECE_SLOTS, mark_band, word_sums
from worker.sdf import RECORDS, CompactPrims

DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() > 0 else [])
# the tests' kernels run forward only: no adjoints to compile
wp.set_module_options({"enable_backward": False})


def framed(shape, cams, sils, settings: ChamferSettings, device: str, layout: str, lanes: int,
           coarse: int | None = None, band: tuple[int, int] | None = None) -> WarpPoseChamfer:
    """A chamfer of ``layout`` with blocks of ``lanes`` (1: the layout's own),
    its ``band`` (scratch words, words a row) set, the frame loaded; call inside
    ``cpu_blocks`` where lanes > 1 on the CPU."""
    config = layout_config(device, layout, str(lanes) if lanes > 1 else "", coarse)
    chamfer = WarpPoseChamfer(shape, cams, settings, device=device, config=config)
    if band is not None:
        chamfer.band = band
    chamfer.set_frame(sils)
    return chamfer


def reference(shape, cams, sils, settings: ChamferSettings, poses) -> np.ndarray:
    evaluator = LocalEvaluator(shape, cams, settings, backend="numpy")
    evaluator.set_frame(0, sils)
    return evaluator.evaluate(poses)


@wp.kernel
def mark_serial_kernel(prims: CompactPrims, y0: int, y1: int, x0: int, x1: int, shift: int, words: int):
    p, c = wp.tid()
    base = (p * prims.num_cameras + c) * words
    mark_band(prims, p, c, serial_lane(), y0, y1, x0, x1, prims.scratch, base, shift, x0 >> 5, 0, 0)


# a module of its own: its blocks compile it alone, not the file's other kernels again
@wp.kernel(module="unique", module_options={"enable_backward": False})
def mark_block_kernel(prims: CompactPrims, y0: int, y1: int, x0: int, x1: int, shift: int, words: int):
    p, c, lane = wp.tid()
    starts = wp.tile_zeros(shape=PIECE_SLOTS, dtype=int, storage="shared")
    origins = wp.tile_zeros(shape=PIECE_SLOTS, dtype=int, storage="shared")
    base = (p * prims.num_cameras + c) * words
    mark_band(prims, p, c, block_lanes(lane), y0, y1, x0, x1, prims.scratch, base, shift, x0 >> 5, starts, origins)


@wp.kernel
def covered_kernel(prims: CompactPrims, out: wp.array3d(dtype=wp.uint8)):
    """Each pixel's own test over every primitive."""
    pc, y, x = wp.tid()
    p = pc // prims.num_cameras
    c = pc % prims.num_cameras
    out[pc, y, x] = wp.uint8(int(masked_covers(prims, p, c, (1 << 17) - 1, float(x), float(y))))


def marked(prims: CompactPrims, size: tuple[int, int], rows: tuple[int, int], lanes: int, device: str) -> np.ndarray:
    """(P * C, y1 - y0 + 1, W) bool: the bitmask of rows y0..y1 over the whole width, read back."""
    width, _ = size
    y0, y1 = rows
    words = -(-width // 32)
    shift = int(np.ceil(np.log2(words))) if words > 1 else 0
    block = (y1 - y0 + 1) << shift
    num = len(prims.recs) // int(RECORDS)
    prims.scratch = wp.zeros(num * block, dtype=wp.uint32, device=device)
    dims = (num // prims.num_cameras, prims.num_cameras)
    args = [prims, y0, y1, 0, width - 1, shift, block]
    if lanes > 1:
        with cpu_blocks(True):
            wp.launch_tiled(mark_block_kernel, dim=dims, inputs=args, block_dim=lanes, device=device)
    else:
        wp.launch(mark_serial_kernel, dim=dims, inputs=args, device=device)
    bits = prims.scratch.numpy().reshape(num, y1 - y0 + 1, 1 << shift)
    # bit b of word w is pixel 32 w + b
    unpacked = np.unpackbits(bits.view(np.uint8).reshape(num, y1 - y0 + 1, -1), axis=2, bitorder="little")
    return unpacked[:, :, :width].astype(bool)


def covered(prims: CompactPrims, size: tuple[int, int], device: str) -> np.ndarray:
    width, height = size
    num = len(prims.recs) // int(RECORDS)
    out = wp.zeros((num, height, width), dtype=wp.uint8, device=device)
    wp.launch(covered_kernel, dim=(num, height, width), inputs=[prims, out], device=device)
    return out.numpy().astype(bool)


def hand_records(seed: int, count: int, device: str) -> tuple[CompactPrims, tuple[int, int]]:
    """The records of ``count`` random poses in every camera of the odd rig."""
    rng = np.random.default_rng(seed)
    cams = odd_rig()
    prims_np = pose_primitives(random_poses(rng, count).astype(np.float64), HandShape.default(), cams)
    return records_of(prims_np, device), cams[0].size


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("lanes", [1, 32])
def test_bitmask_marks_what_each_pixel_covers(lanes: int, device: str) -> None:
    """Random hands of the odd rig (wide and thin, near and far), the whole
    image as one band and as a band that starts and ends inside the hands."""
    prims, size = hand_records(21, 8, device)
    expected = covered(prims, size, device)
    assert expected.sum() > 2000
    got = marked(prims, size, (0, size[1] - 1), lanes, device)
    np.testing.assert_array_equal(got, expected)
    part = marked(prims, size, (13, 29), lanes, device)
    np.testing.assert_array_equal(part, expected[:, 13:30])


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("k", [0, 1])
@pytest.mark.parametrize("name", list(SHAPES))
def test_bitmask_of_every_polygon_shape(name: str, k: int, device: str) -> None:
    """Concave, self-crossing, edge-on and unrounded polygons: their interiors by
    the even-odd rule (four crossings on a row) and their rounded edges, at
    about 40 px off the pixel grid and across a word boundary."""
    vertices, r = SHAPES[name]
    prims = lone_polygon(np.array(vertices, np.float32) * 4.0 + np.float32(20.37), 4.0 * r, k, device)
    size = (70, 64)
    expected = covered(prims, size, device)
    assert expected.sum() > 20
    for lanes in (1, 32):
        np.testing.assert_array_equal(marked(prims, size, (0, size[1] - 1), lanes, device), expected)


@wp.kernel
def word_sums_kernel(sat: wp.array3d(dtype=wp.float64), words: wp.array(dtype=wp.uint32), y: int,
                     out: wp.array(dtype=wp.vec2d)):
    i = wp.tid()
    out[i] = word_sums(sat, 0, y, 3 + i % 2, words[i])


@pytest.mark.parametrize("device", DEVICES)
def test_word_sums_are_the_pixels_own(device: str) -> None:
    """Count and sum of D of a word's set bits (runs at either end, single bits,
    all and none), against the pixels' own D."""
    rng = np.random.default_rng(8)
    words = np.concatenate([rng.integers(0, 2 ** 32, 200, dtype=np.uint64),
                            [0, 1, 2 ** 31, 2 ** 32 - 1, 2 ** 31 + 1, 0x7FFFFFFE, 0xF000000F]]).astype(np.uint32)
    sil = rng.random((1, 9, 40)) < 0.2
    frame = SilhouetteFrame((40, 9), 1, 100.0, device)
    frame.upload(sil)
    out = wp.zeros(len(words), dtype=wp.vec2d, device=device)
    wp.launch(word_sums_kernel, dim=len(words), inputs=[frame.tables.sat, wp.array(words, device=device), 5, out],
              device=device)
    dist = frame.tables.dist.numpy()[0, 5]
    bits = np.unpackbits(words.view(np.uint8).reshape(-1, 4), axis=1, bitorder="little").astype(bool)
    left = 3 + np.arange(len(words)) % 2
    expected = np.array([dist[lo:lo + 32][b].sum(dtype=np.float64) for lo, b in zip(left, bits)])
    got = out.numpy()
    np.testing.assert_array_equal(got[:, 1], bits.sum(axis=1))
    np.testing.assert_allclose(got[:, 0], expected, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("band", [(8, 1), (16, 2), (12, 4), (2, 1)])
def test_bands_and_column_chunks_change_nothing(band: tuple[int, int], device: str) -> None:
    """Scratch bands of a few rows and column chunks of one or two words (the
    odd rig's boxes are up to 56 px wide): the default band's numbers, in
    blocks of 32 lanes (on the CPU with ``enable_cpu_blocks``)."""
    shape, cams, sils, poses = scene(16, 8)
    settings = ChamferSettings(metric="half_rendered")
    with cpu_blocks(True):
        expected = framed(shape, cams, sils, settings, device, "sweep-raster-sil", 32).evaluate_poses(poses)
        narrow = framed(shape, cams, sils, settings, device, "sweep-raster-sil", 32, band=band)
        got = narrow.evaluate_poses(poses)
        again = narrow.evaluate_poses(poses)
    np.testing.assert_allclose(got, expected, rtol=1e-6)
    # every band leaves its scratch cleared: the next launch starts from zeros
    np.testing.assert_array_equal(again, got)
    assert not narrow._prims.scratch.numpy().any()


def test_a_band_without_a_whole_row_is_refused() -> None:
    shape, cams, sils, poses = scene(17, 1)
    with cpu_blocks(True):
        chamfer = framed(shape, cams, sils, ChamferSettings(), "cpu", "sweep-raster-sil", 32, band=(2, 3))
        with pytest.raises(ValueError, match="band: 2 words hold no row of 3 words"):
            chamfer.evaluate_poses(poses)


def test_blocks_too_narrow_to_count_the_pieces_are_refused() -> None:
    with pytest.raises(ValueError, match="block_dim: the sweep-raster-sil layout takes blocks of at least 25 lanes"):
        KernelConfig.from_dict({"layout": "sweep-raster-sil", "block_dim": 16})
    with cpu_blocks(True):
        # the fewest lanes that count the pieces, through the patch layout's raster
        shape, cams, sils, poses = scene(17, 4)
        fewest = framed(shape, cams, sils, ChamferSettings(), "cpu", "sweep-raster-patch", 25)
        np.testing.assert_allclose(fewest.evaluate_poses(poses), reference(shape, cams, sils, ChamferSettings(), poses),
                                   rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("device", DEVICES)
def test_wide_images_and_hands_across_the_border(device: str) -> None:
    """A 600 x 180 rig (19 words a row: column chunks of 8 words, a row stride of
    32 in the mask layout, words past the box) with hands pushed across every
    border: each kernel gives the reference's numbers."""
    rng = np.random.default_rng(31)
    shape = HandShape.default()
    cams = odd_rig((600, 180))
    sils = frame_silhouettes(rng, shape, cams)
    poses = random_poses(rng, 6)
    poses[0, 24] += 14.0
    poses[1, 24] -= 14.0
    poses[2, 25] += 10.0
    poses[3, 25] -= 12.0
    for metric in ("chamfer", "ssd"):
        settings = ChamferSettings(metric=metric)
        expected = reference(shape, cams, sils, settings, poses)
        for layout, lanes, coarse in [("sweep-raster-mask", 1, 1), ("sweep-raster-mask", 1, 2),
                                      ("sweep-raster-sil", 32, 2), ("sweep-raster-patch", 32, 8)]:
            with cpu_blocks(lanes > 1):
                chamfer = framed(shape, cams, sils, settings, device, layout, lanes, coarse)
                got = chamfer.evaluate_poses(poses)
            np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-3, err_msg=f"{metric} {layout} {lanes}")
            assert not chamfer._prims.scratch.numpy().any()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize(("words", "coarse"), [(32, 4), (16, 2), (64, 1), (512, 8)])
def test_mask_bands_change_nothing(words: int, coarse: int, device: str) -> None:
    """The mask layout's bands of one or more silhouette tile rows (the odd rig's
    56 px rows take two words, so 32 words are 16 rows): every metric as the
    reference gives it, and each band's scratch left cleared."""
    shape, cams, sils, poses = scene(18, 8)
    for metric in ("chamfer", "ssd", "half_camera"):
        settings = ChamferSettings(metric=metric)
        banded = framed(shape, cams, sils, settings, device, "sweep-raster-mask", 1, coarse, band=(words, 0))
        got = banded.evaluate_poses(poses)
        np.testing.assert_allclose(got, reference(shape, cams, sils, settings, poses), rtol=1e-4, atol=1e-3)
        assert not banded._prims.scratch.numpy().any()


def test_mask_bands_too_short_for_the_tiles_are_refused() -> None:
    shape, cams, sils, poses = scene(19, 2)
    narrow = framed(shape, cams, sils, ChamferSettings(), "cpu", "sweep-raster-mask", 1, 4, band=(16, 0))
    with pytest.raises(ValueError, match="band of 16 words holds 8 rows of a 56 px wide image, fewer than its "
                                         "16 px tiles; use coarse 2 or less"):
        narrow.evaluate_poses(poses)
