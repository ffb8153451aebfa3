"""The raster layouts' rendered half (``worker.raster_rows``): the bitmask a
block marks, a lane a (piece, row) pair, must hold exactly the pixels the
per-pixel test covers, whichever lanes mark it and however the image is cut
into bands and column chunks; a word's sums must be its pixels' own."""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
import warp as wp

from common.hand import HandShape
from common.primitives import pose_primitives
from common.render import ChamferSettings
from tests.test_pixel_bounds import masked_covers, records_of
from tests.test_polygon_records import SHAPES, lone_polygon
from tests.test_pose_chamfer import cpu_blocks, frame_silhouettes, odd_rig, random_poses, scene
from worker.frame_tables import FrameTables, SilhouetteFrame
from worker.lanes import block_lanes, serial_lane
from worker.pose_chamfer import WarpPoseChamfer
from worker.block_chamfer import block_total
from worker.raster_rows import PIECE_SLOTS, ROW_WORDS, SCRATCH_WORDS, SHARED_BAND, mark_band, raster_sums, \
    scratch_base, shared_band_sums, word_sums
from worker.sweep_chamfer import walk_box
from worker.raster_walk import nth_set_bit
from worker.warp_sdf import RECORDS, CompactPrims

DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() > 0 else [])


def lanes_on(device: str, lanes: int) -> int:
    """A block of ``lanes``, or on CUDA (whose blocks always run as blocks) of 32 for one."""
    return 32 if device != "cpu" and lanes == 1 else lanes


def framed(shape, cams, sils, settings: ChamferSettings, device: str, layout: str, lanes: int,
           coarse: int | None = None, **band) -> WarpPoseChamfer:
    """A chamfer of ``layout`` with blocks of ``lanes`` (``lanes_on``), its band
    attributes (``raster_words``, ``mask_words``) set, the frame loaded; call
    inside ``cpu_blocks`` where lanes > 1 on the CPU."""
    chamfer = WarpPoseChamfer(shape, cams, settings, device=device, layout=layout, block_dim=lanes_on(device, lanes),
                              coarse=coarse)
    for name, value in band.items():
        setattr(chamfer, name, value)
    chamfer.set_frame(sils)
    return chamfer


@wp.kernel
def mark_serial_kernel(prims: CompactPrims, y0: int, y1: int, x0: int, x1: int, shift: int, words: int):
    p, c = wp.tid()
    base = (p * prims.num_cameras + c) * words
    mark_band(prims, p, c, serial_lane(), y0, y1, x0, x1, prims.scratch, base, shift, x0 >> 5, 0, 0)


@wp.kernel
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
@pytest.mark.parametrize("lanes", [1, 32])
@pytest.mark.parametrize("band", [(8, 1), (16, 2), (12, 4), (2, 1)])
def test_bands_and_column_chunks_change_nothing(band: tuple[int, int], lanes: int, device: str) -> None:
    """Scratch bands of a few rows and column chunks of one or two words (the
    odd rig's boxes are up to 56 px wide): the default band's numbers (on
    CUDA, where a block has 32 lanes, both runs take the GPU's path)."""
    shape, cams, sils, poses = scene(16, 8)
    settings = ChamferSettings(metric="half_rendered")
    with cpu_blocks(lanes > 1):
        expected = framed(shape, cams, sils, settings, device, "sweep-raster", lanes).evaluate_poses(poses)
        narrow = framed(shape, cams, sils, settings, device, "sweep-raster", lanes, raster_words=band)
        got = narrow.evaluate_poses(poses)
        again = narrow.evaluate_poses(poses)
    np.testing.assert_allclose(got, expected, rtol=1e-6)
    # every band leaves its scratch cleared: the next launch starts from zeros
    np.testing.assert_array_equal(again, got)
    assert not narrow._compact.scratch.numpy().any()


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.skipif(not SHARED_BAND, reason="PHALANX_BAND=shared only (test_the_shared_band_gives_the_reference)")
def test_a_band_wider_than_the_shared_one_is_refused() -> None:
    shape, cams, sils, poses = scene(17, 1)
    chamfer = WarpPoseChamfer(shape, cams, layout="sweep-raster")
    chamfer.raster_words = (2 * SCRATCH_WORDS, ROW_WORDS)
    chamfer.set_frame(sils)
    with pytest.raises(ValueError, match=f"PHALANX_BAND=shared holds at most {SCRATCH_WORDS} words, got "
                                         f"{2 * SCRATCH_WORDS}"):
        chamfer.evaluate_poses(poses)


@wp.kernel
def band_sums_kernel(prims: CompactPrims, frame: FrameTables, shared: int, out: wp.array2d(dtype=wp.vec2d)):
    """A block's (rendered sum, rendered count) through its band in shared memory
    (``shared`` 1, ``shared_band_sums``) or its region of the global scratch (0)."""
    p, c, lane = wp.tid()
    lanes = block_lanes(lane)
    starts = wp.tile_zeros(shape=PIECE_SLOTS, dtype=int, storage="shared")
    origins = wp.tile_zeros(shape=PIECE_SLOTS, dtype=int, storage="shared")
    box = walk_box(prims, p, c, frame, 1)
    acc = wp.vec4d()
    if shared == 1:
        acc = shared_band_sums(prims, p, c, lanes, frame, box, prims, starts, origins)
    else:
        acc = raster_sums(prims, p, c, lanes, frame, box, prims.scratch, scratch_base(prims, p, c),
                          prims.scratch_words, prims.row_words, starts, origins)
    total = block_total(acc)
    if lane == 0:
        out[p, c] = wp.vec2d(total[0], total[1])


@pytest.mark.parametrize("band", [(SCRATCH_WORDS, ROW_WORDS), (12, 4)])
def test_a_shared_band_sums_the_global_ones_pixels(band: tuple[int, int]) -> None:
    """The band in shared memory (PHALANX_BAND=shared's sums, here called
    directly) on the CPU's blocks of 32 lanes: the global band's sums and
    counts to the bit, block after block and launch after launch (the CPU's
    shared band starts all ones, so a band not cleared first fails), at the
    default band and at a narrow one that takes several bands and column
    chunks; the global scratch left cleared."""
    shape, cams, sils, poses = scene(16, 8)
    settings = ChamferSettings(metric="half_rendered")
    with cpu_blocks(True):
        chamfer = framed(shape, cams, sils, settings, "cpu", "sweep-raster", 32, raster_words=band)
        reference = chamfer.evaluate_poses(poses)  # the records and the scratch of the batch
        sums = []
        for shared in (0, 1, 1, 0):
            out = wp.zeros((len(poses), len(cams)), dtype=wp.vec2d, device="cpu")
            wp.launch_tiled(band_sums_kernel, dim=out.shape, inputs=[chamfer._compact, chamfer.frame.tables, shared,
                                                                     out], block_dim=32, device="cpu")
            sums.append(out.numpy())
    assert np.all(sums[0][..., 1] > 0) and np.isfinite(reference).all()
    for other in sums[1:]:
        np.testing.assert_array_equal(other, sums[0])
    assert not chamfer._compact.scratch.numpy().any()


@pytest.mark.slow
def test_the_shared_band_gives_the_reference() -> None:
    """PHALANX_BAND=shared (read at import: a block's band in shared memory,
    whose words start undefined, all ones on the CPU) in a process of its own:
    the numpy reference's distances through blocks of 32 and 64 lanes for the
    raster and patch layouts, a split layout's halves the one launch's, narrow
    bands and column chunks the default band's, a band wider than the shared
    array refused.  Slow (about 40 s from a cold kernel cache: every raster
    module compiled again); ``test_a_shared_band_sums_the_global_ones_pixels``
    tests the shared band's sums in this process."""
    cases = ["test_raster_rows.py::test_bands_and_column_chunks_change_nothing[band0-32-cpu]",
             "test_raster_rows.py::test_bands_and_column_chunks_change_nothing[band2-32-cpu]",
             "test_raster_rows.py::test_a_band_wider_than_the_shared_one_is_refused",
             "test_pose_chamfer.py::test_pose_kernel_matches_numpy_evaluator[sweep-raster-sil/32-chamfer-cpu]",
             "test_pose_chamfer.py::test_pose_kernel_matches_numpy_evaluator[sweep-raster-patch/64-ssd-cpu]",
             "test_patch_walk.py::test_many_rounds_of_patches_give_the_reference[chamfer-sweep-raster-patch-32-cpu]",
             "test_patch_walk.py::test_halves_in_two_launches_give_the_one_launchs_numbers"
             "[sweep-raster-sil-sweep-raster-sil-split-chamfer-cpu]"]
    run = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *(f"tests/{case}" for case in cases)],
        env={**os.environ, "PHALANX_BAND": "shared"}, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert f"{len(cases)} passed" in run.stdout, run.stdout[-3000:]


def test_an_unknown_band_is_refused_at_import() -> None:
    run = subprocess.run([sys.executable, "-c", "import worker.raster_rows"],
                         env={**os.environ, "PHALANX_BAND": "texture"}, capture_output=True, text=True, timeout=120,
                         cwd=ROOT)
    assert run.returncode != 0
    assert "PHALANX_BAND: expected global or shared, got 'texture'" in run.stderr


def test_a_band_without_a_whole_row_is_refused() -> None:
    shape, cams, sils, poses = scene(17, 1)
    chamfer = WarpPoseChamfer(shape, cams, layout="sweep-raster")
    chamfer.raster_words = (2, 3)
    chamfer.set_frame(sils)
    with pytest.raises(ValueError, match="raster_words: a band of 2 words holds no row of 3 words"):
        chamfer.evaluate_poses(poses)


def test_blocks_too_narrow_to_count_the_pieces_are_refused() -> None:
    shape, cams, _, _ = scene(17, 1)
    with cpu_blocks(True):
        with pytest.raises(ValueError, match="block_dim: the sweep-raster layout takes blocks of one lane or of at "
                                             "least 25, got 16"):
            WarpPoseChamfer(shape, cams, layout="sweep-raster", block_dim=16)
    # refused whether or not the CPU runs blocks when it is made
    with pytest.raises(ValueError, match="at least 25, got 16"):
        WarpPoseChamfer(shape, cams, layout="sweep-raster", block_dim=16)
    with cpu_blocks(True):
        # the fewest lanes that count the pieces, through the patch layout's raster
        # (its kernels at 25 lanes are test_patch_walk's too: one compile)
        shape, cams, sils, poses = scene(17, 4)
        fewest = WarpPoseChamfer(shape, cams, layout="sweep-raster-patch", block_dim=25)
        fewest.set_frame(sils)
        serial = WarpPoseChamfer(shape, cams, layout="sweep-raster-patch", block_dim=1)
        serial.set_frame(sils)
        np.testing.assert_allclose(fewest.evaluate_poses(poses), serial.evaluate_poses(poses), rtol=1e-6)


@pytest.mark.parametrize("device", DEVICES)
def test_wide_images_and_hands_across_the_border(device: str) -> None:
    """A 600 x 180 rig (19 words a row: column chunks of 8 words, a row stride of
    32 in the mask layout, words past the box) with hands pushed across every
    border: each raster layout at one and 32 lanes gives ``sweep-sil``'s numbers."""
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
        reference = WarpPoseChamfer(shape, cams, settings, device=device, layout="sweep-sil")
        reference.set_frame(sils)
        expected = reference.evaluate_poses(poses)
        for layout, lanes, coarse in [("sweep-raster", 1, 1), ("sweep-raster-sil", 32, 2), ("sweep-raster-mask", 1, 1),
                                      ("sweep-raster-mask", 32, 2)]:
            with cpu_blocks(lanes > 1):
                chamfer = framed(shape, cams, sils, settings, device, layout, lanes, coarse)
                got = chamfer.evaluate_poses(poses)
            np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5, err_msg=f"{metric} {layout} {lanes}")
            assert not chamfer._compact.scratch.numpy().any()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("lanes", [1, 32])
@pytest.mark.parametrize(("words", "coarse"), [(32, 4), (16, 2), (64, 1), (512, 8)])
def test_mask_bands_change_nothing(words: int, coarse: int, lanes: int, device: str) -> None:
    """The mask layout's bands of one or more silhouette tile rows (the odd rig's
    56 px rows take two words, so 32 words are 16 rows): every metric as
    ``sweep-spans-sil`` gives it (its own rows and tile walk), and each band's
    scratch left cleared."""
    shape, cams, sils, poses = scene(18, 8)
    for metric in ("chamfer", "ssd", "half_camera"):
        settings = ChamferSettings(metric=metric)
        with cpu_blocks(lanes > 1):
            expected = framed(shape, cams, sils, settings, device, "sweep-spans-sil", lanes).evaluate_poses(poses)
            banded = framed(shape, cams, sils, settings, device, "sweep-raster-mask", lanes, coarse, mask_words=words)
            got = banded.evaluate_poses(poses)
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
        assert not banded._compact.scratch.numpy().any()


def test_mask_bands_too_short_for_the_tiles_are_refused() -> None:
    shape, cams, sils, poses = scene(19, 2)
    narrow = WarpPoseChamfer(shape, cams, layout="sweep-raster-mask", coarse=4)
    narrow.mask_words = 16
    narrow.set_frame(sils)
    with pytest.raises(ValueError, match="band of 16 words holds 8 rows of a 56 px wide image, fewer than its "
                                         "16 px tiles; use coarse 2 or less"):
        narrow.evaluate_poses(poses)
    with cpu_blocks(True):
        with pytest.raises(ValueError, match="takes at most 64 lanes, got 96"):
            WarpPoseChamfer(shape, cams, layout="sweep-raster-mask", block_dim=96)


@pytest.mark.parametrize("device", DEVICES)
def test_plain_masks_give_the_bounds_numbers(device: str) -> None:
    """``sweep-raster-sil-plain`` evaluates every primitive of a tile's mask where
    the pixels' bounds skip the ones that cannot be nearest: the same minimum,
    so the same distances to the bit, for every metric."""
    shape, cams, sils, poses = scene(20, 10)
    for metric in ("chamfer", "ssd", "half_camera"):
        settings = ChamferSettings(metric=metric)
        with cpu_blocks(True):
            bounded = framed(shape, cams, sils, settings, device, "sweep-raster-sil", 32)
            plain = framed(shape, cams, sils, settings, device, "sweep-raster-sil-plain", 32)
            np.testing.assert_array_equal(plain.evaluate_poses(poses), bounded.evaluate_poses(poses))


@wp.kernel
def nth_set_bit_kernel(masks: wp.array(dtype=wp.uint32), out: wp.array2d(dtype=wp.int32)):
    i, n = wp.tid()
    if n < wp.bit_count(masks[i]):
        out[i, n] = nth_set_bit(masks[i], n)


def test_nth_set_bit_is_the_ranks_inverse() -> None:
    """The vote layout's pull: the n-th set bit of a ballot, for every n below
    its count, against numpy's list of the set bits."""
    rng = np.random.default_rng(9)
    masks = np.concatenate([rng.integers(0, 2 ** 32, 300, dtype=np.uint64),
                            [1, 2 ** 31, 2 ** 32 - 1, 0x80000001, 0x55555555]]).astype(np.uint32)
    out = wp.full((len(masks), 32), -1, dtype=wp.int32, device="cpu")
    wp.launch(nth_set_bit_kernel, dim=(len(masks), 32), inputs=[wp.array(masks, device="cpu"), out], device="cpu")
    got = out.numpy()
    for mask, row in zip(masks, got):
        expected = [b for b in range(32) if (int(mask) >> b) & 1]
        assert list(row[: len(expected)]) == expected and (row[len(expected):] == -1).all()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize(("words", "coarse"), [(32, 4), (64, 1), (512, 8)])
def test_warp_votes_give_the_shared_queues_numbers(words: int, coarse: int, device: str) -> None:
    """``sweep-raster-vote`` (the uncovered pixels queued in a warp's registers by
    ballots and shuffles, CUDA's one-warp blocks) against ``sweep-raster-mask``
    (the shared queue), every metric, over one and several bands; on the CPU
    both take the one-lane walk, and the vote layout refuses CPU blocks."""
    shape, cams, sils, poses = scene(22, 9)
    for metric in ("chamfer", "ssd", "half_camera"):
        settings = ChamferSettings(metric=metric)
        expected = None
        for layout in ("sweep-raster-mask", "sweep-raster-vote"):
            chamfer = framed(shape, cams, sils, settings, device, layout, 1, coarse,
                             mask_words=words)
            got = chamfer.evaluate_poses(poses)
            expected = got if expected is None else expected
            np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-6, err_msg=f"{metric} {layout}")
            assert not chamfer._compact.scratch.numpy().any()
    with cpu_blocks(True):
        with pytest.raises(ValueError, match="warp votes run on CUDA only"):
            WarpPoseChamfer(shape, cams, layout="sweep-raster-vote", block_dim=32)
    if device != "cpu":
        with pytest.raises(ValueError, match="one lane, or a warp of 32 lanes on CUDA, got 64"):
            WarpPoseChamfer(shape, cams, device=device, layout="sweep-raster-vote", block_dim=64)
