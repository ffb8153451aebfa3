"""The pixels' bounds (``worker.tiles.bounded_sdf`` and ``bounded_covers``): a pixel starts from the primitive nearest its tile's
centre and skips every other whose bound R_i(centre) - |pixel - centre| cannot
beat the nearest so far.  At every pixel of many tiles, of hands in every
camera of the odd rig, they must give what the plain loops over the same masks
give (``sdf.masked_sdf`` and ``masked_covers`` here): the same R wherever it is
not negative, the same side of zero everywhere, the same coverage.  The tiles
are decided as the kernels decide them (their margin ``TILE_EPS``), at spans of 4
to 32 pixels, their corners where the bound is weakest."""
from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from common.hand import HandShape
from common.primitives import pose_primitives
from common.render import METRICS
from test_pose_chamfer import cpu_blocks, layout_config, odd_rig, random_poses
from worker.frame_tables import SilhouetteFrame
from worker.lanes import BlockLanes
from worker.pose_chamfer import LAYOUTS, layout_kernel
from worker.sdf import FAR, NUM_CAPS, NUM_POLYS, POLY_VERTS, RECORDS, CompactPrims, HandPrims, bit_index, \
    masked_sdf, prim_covers, prim_distance, vec8f, write_records
from worker.tiles import CENTRES, TILE_EPS, bounded_covers, bounded_sdf

DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() > 0 else [])
# the tests' kernels run forward only: no adjoints to compile
wp.set_module_options({"enable_backward": False})
NUM_PRIMS = 17


@wp.func
def masked_covers(prims: CompactPrims, p: int, c: int, mask: int, px: float, py: float) -> bool:
    """The plain coverage loop: whether a primitive in mask covers (px, py), every set bit in turn."""
    rest = mask
    while rest != 0:
        low = rest & (-rest)
        rest = rest ^ low
        if prim_covers(prims, p, c, bit_index(low), px, py):
            return True
    return False


@wp.func
def load_prims(caps: wp.array4d(dtype=wp.float32), polys: wp.array4d(dtype=wp.float32),
               poly_r: wp.array3d(dtype=wp.float32), p: int, c: int) -> HandPrims:
    """The primitives of (p, c) from the batched arrays of ``common.render``."""
    h = HandPrims()
    for i in range(NUM_CAPS):
        h.ax[i] = caps[p, c, i, 0]
        h.ay[i] = caps[p, c, i, 1]
        h.bx[i] = caps[p, c, i, 2]
        h.by[i] = caps[p, c, i, 3]
        h.r[i] = caps[p, c, i, 4]
    for j in range(NUM_POLYS * POLY_VERTS):
        h.px[j] = polys[p, c, j, 0]
        h.py[j] = polys[p, c, j, 1]
    h.pr = wp.vec2(poly_r[p, c, 0], poly_r[p, c, 1])
    return h


@wp.kernel
def records_kernel(caps: wp.array4d(dtype=wp.float32), polys: wp.array4d(dtype=wp.float32),
                   poly_r: wp.array3d(dtype=wp.float32), recs: wp.array(dtype=vec8f)):
    p, c = wp.tid()
    write_records(recs, (p * caps.shape[1] + c) * RECORDS, load_prims(caps, polys, poly_r, p, c))


def records_of(prims_np, device: str) -> CompactPrims:
    """The compact records (``CompactPrims``) of ``common.primitives.Primitives``, on ``device``."""
    num_p, num_c = prims_np.caps.shape[:2]
    prims = CompactPrims()
    prims.recs = wp.zeros(num_p * num_c * int(RECORDS), dtype=vec8f, device=device)
    prims.num_cameras, prims.num_caps, prims.num_polys = num_c, 15, 2
    wp.launch(records_kernel, dim=(num_p, num_c), device=device, inputs=[
        wp.array(prims_np.caps.astype(np.float32), device=device),
        wp.array(prims_np.polys.reshape(num_p, num_c, -1, 2).astype(np.float32), device=device),
        wp.array(prims_np.poly_r.astype(np.float32), device=device), prims.recs])
    return prims


@wp.kernel
def decide_kernel(prims: CompactPrims, tiles: wp.array(dtype=wp.vec4i), centres: wp.array2d(dtype=float),
                  masks: wp.array(dtype=wp.vec3i)):
    """Tile t = (candidate, camera, u0 | v0 << 16, span): R_i at its centre, the
    masks within h and within R + 2h, and the lowest primitive nearest there."""
    t = wp.tid()
    tile = tiles[t]
    u0 = tile[2] & 0xFFFF
    v0 = tile[2] >> 16
    half = 0.5 * wp.sqrt(2.0) * float(tile[3] - 1)
    cx = float(u0) + 0.5 * float(tile[3] - 1)
    cy = float(v0) + 0.5 * float(tile[3] - 1)
    centre = float(FAR)
    for i in range(NUM_PRIMS):
        d = prim_distance(prims, tile[0], tile[1], i, cx, cy)
        centres[t, i] = d
        centre = wp.min(centre, d)
    cover = int(0)
    near = int(0)
    first = int(-1)
    for i in range(NUM_PRIMS):
        d = centres[t, i]
        if d <= half + TILE_EPS:
            cover = cover | (1 << i)
        if d <= centre + 2.0 * half + TILE_EPS:
            near = near | (1 << i)
        if d == centre and first < 0:
            first = i
    masks[t] = wp.vec3i(cover, near, first)


@wp.kernel
def pixels_kernel(prims: CompactPrims, tiles: wp.array(dtype=wp.vec4i), centres: wp.array2d(dtype=float),
                  masks: wp.array(dtype=wp.vec3i), out: wp.array2d(dtype=wp.vec4)):
    """Pixel k of tile t: (bounded R, plain R, bounded coverage, plain coverage)."""
    t, k = wp.tid()
    tile = tiles[t]
    span = tile[3]
    if k >= span * span:
        return
    u0 = tile[2] & 0xFFFF
    v0 = tile[2] >> 16
    px = float(u0 + k % span)
    py = float(v0 + k // span)
    cx = float(u0) + 0.5 * float(span - 1)
    cy = float(v0) + 0.5 * float(span - 1)
    reach = wp.sqrt((px - cx) * (px - cx) + (py - cy) * (py - cy)) + TILE_EPS
    lanes = BlockLanes()
    lanes.lane = 0
    lanes.count = CENTRES
    m = masks[t]
    p = tile[0]
    c = tile[1]
    row = centres[t]
    out[t, k] = wp.vec4(bounded_sdf(prims, p, c, lanes, row, m[2], m[1], px, py, reach),
                        masked_sdf(prims, p, c, m[1], px, py, 0.0),
                        float(int(bounded_covers(prims, p, c, lanes, row, m[2], m[0], px, py, reach))),
                        float(int(masked_covers(prims, p, c, m[0], px, py))))


@pytest.mark.parametrize("device", DEVICES)
def test_bounded_pixels_give_the_plain_loops_answers(device: str) -> None:
    rng = np.random.default_rng(41)
    shape = HandShape.default()
    cams = odd_rig()
    poses = random_poses(rng, 12)
    prims_np = pose_primitives(poses.astype(np.float64), shape, cams)
    num_p, num_c = prims_np.caps.shape[:2]
    prims = records_of(prims_np, device)
    # tiles over each hand's box (the sweep's grid and the silhouette tiles near it)
    width, height = cams[0].size
    tiles = []
    for p in range(num_p):
        for c in range(num_c):
            xy = np.concatenate([prims_np.caps[p, c, :, :2], prims_np.caps[p, c, :, 2:4],
                                 prims_np.polys[p, c].reshape(-1, 2)])
            lo = np.clip(xy.min(0) - 8, 0, None).astype(int)
            hi = np.minimum(xy.max(0) + 8, [width - 1, height - 1]).astype(int)
            for span in (4, 8, 16, 32):
                for _ in range(6):
                    u0 = int(rng.integers(lo[0], max(lo[0] + 1, hi[0] - span)))
                    v0 = int(rng.integers(lo[1], max(lo[1] + 1, hi[1] - span)))
                    tiles.append((p, c, u0 | (v0 << 16), span))
    tiles_wp = wp.array(np.array(tiles, np.int32), dtype=wp.vec4i, device=device)
    centres = wp.zeros((len(tiles), CENTRES), dtype=float, device=device)
    masks = wp.zeros(len(tiles), dtype=wp.vec3i, device=device)
    wp.launch(decide_kernel, dim=len(tiles), inputs=[prims, tiles_wp, centres, masks], device=device)
    out = wp.zeros((len(tiles), 32 * 32), dtype=wp.vec4, device=device)
    wp.launch(pixels_kernel, dim=(len(tiles), 32 * 32), inputs=[prims, tiles_wp, centres, masks, out],
              device=device)
    got = out.numpy()
    spans = np.array([t[3] for t in tiles])
    valid = np.arange(32 * 32)[None, :] < (spans ** 2)[:, None]
    bounded, plain, bounded_cover, plain_cover = (got[..., i][valid] for i in range(4))
    # R < 0 at a pixel: both stop at a covering primitive, their values may differ
    np.testing.assert_array_equal(bounded < 0.0, plain < 0.0)
    outside = plain >= 0.0
    np.testing.assert_array_equal(bounded[outside], plain[outside])
    np.testing.assert_array_equal(bounded_cover, plain_cover)
    # the cases that matter are there: pixels inside and outside, covered and not
    assert 0.05 < np.mean(outside) < 0.95 and 0.05 < np.mean(plain_cover) < 0.95


@pytest.mark.parametrize("coarse", [1, 2])
def test_coverage_and_overlap_are_one_test(coarse: int) -> None:
    """A silhouette pixel whose squared distance to a capsule is below r^2 while
    the capsule's R there (sqrt(d^2) - r in float32) is not below 0: every
    kernel must count it the same way for the rendered half (coverage, the
    raster's runs) and for the overlap (R < 0), whatever path takes it, so the
    SSD and the rendered half agree across kernels."""
    f = np.float32
    rng = np.random.default_rng(1)
    pixel = 20
    ax, ay = (rng.uniform(pixel - 6, pixel + 6, 100000).astype(f) for _ in range(2))
    d2 = ((f(pixel) - ax) ** 2 + (f(pixel) - ay) ** 2).astype(f)
    r = np.sqrt(d2).astype(f)
    band = (d2 < (r * r).astype(f)) & (np.sqrt(d2).astype(f) - r >= 0) & (r > 1.5)
    assert band.any()
    i = int(np.argmax(band))
    caps = np.tile(np.array([50, 50, 51, 50, 0.5], f), (1, 1, 15, 1))
    caps[0, 0, 0] = [ax[i], ay[i], ax[i], ay[i], r[i]]
    polys = np.full((1, 1, 8, 2), 50.0, f)
    polys[0, 0, :, 0] += np.arange(8) % 2
    polys[0, 0, :, 1] += (np.arange(8) // 2) % 2
    prims = CompactPrims()
    prims.recs = wp.zeros(int(RECORDS), dtype=vec8f, device="cpu")
    prims.num_cameras, prims.num_caps, prims.num_polys = 1, 15, 2
    wp.launch(records_kernel, dim=(1, 1), inputs=[wp.array(caps), wp.array(polys), wp.array(np.full((1, 1, 2), 0.5, f)),
                                                  prims.recs], device="cpu")
    frame = SilhouetteFrame((64, 64), 1, 100.0, "cpu", coarse=coarse, patches=True)
    sil = np.zeros((1, 64, 64), bool)
    sil[0, pixel, pixel:pixel + 2] = True
    frame.upload(sil)
    for metric in ("ssd", "half_rendered", "chamfer"):
        got = []
        for layout, spec in LAYOUTS.items():
            config = layout_config("cpu", layout, "32" if spec.blocks else "", coarse)
            prims.scratch = wp.zeros(spec.band[0], dtype=wp.uint32, device="cpu")
            prims.scratch_words, prims.row_words = spec.band
            out = wp.zeros((1, 1), dtype=float, device="cpu")
            inputs = [prims, frame.tables, METRICS.index(metric), 1.0, 1.0, 100.0]
            with cpu_blocks(spec.blocks):
                if spec.blocks:
                    wp.launch_tiled(layout_kernel(config, device="cpu"), dim=(1, 1), inputs=inputs, outputs=[out],
                                    block_dim=32, device="cpu")
                else:
                    wp.launch(layout_kernel(config, device="cpu"), dim=(1, 1, 1), inputs=inputs, outputs=[out],
                              device="cpu")
            got.append(float(out.numpy()[0, 0]))
        if metric == "ssd":
            assert len(set(got)) == 1, got
        else:
            np.testing.assert_allclose(got, got[0], rtol=1e-6)
