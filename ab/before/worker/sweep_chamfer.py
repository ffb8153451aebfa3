"""The chamfer block that decides a tile with a lane per primitive ("sweep" layout).

A block (one per candidate and camera) sweeps a list of square tiles of
``span`` = TILE x ``coarse`` pixels (a power of two), all lanes on the same tile at a time:

1. **Decide the tile together.**  Lane i computes primitive i's implicit
   distance at the tile's centre (a block of at least 17 lanes computes each
   primitive once; fewer lanes take several); one block-wide minimum gives
   R(centre), one block-wide sum of distinct bits gives the two masks: the
   primitives within h of the centre (those that can cover a pixel of the
   tile, h its half-diagonal) and those within R(centre) + 2h (those that can
   be nearest anywhere in it).  The other layouts have every lane evaluate
   all 17 primitives for every tile it decides.
2. **Share its pixels, a lane per pixel.**  Each lane reads the camera
   distance D at its pixels; D = 0 marks a silhouette pixel.  A tile fully
   inside the hand (R(centre) < -h) adds D and a count for its pixels in the
   hand's bounding box, and an overlap for its silhouette pixels, without
   evaluating anything (nor the masks' reduction), a tile fully outside
   with no silhouette pixel (D at its centre pixel says so) costs nothing
   more; otherwise a silhouette pixel gets R over the second
   mask (it needs the nearest primitive: max(R, 0), or an overlap), and any
   other pixel of the bounding box in a tile not fully outside gets the
   inside test (R < 0) over the first mask.  Both start from the primitive
   nearest the tile's centre, skip each other whose Lipschitz bound cannot
   beat the nearest so far (``bounded_sdf``, ``bounded_covers``) and stop at
   the first primitive that covers the pixel.

A lane sums one tile's pixels in float32 (at most span^2 terms, so the
relative error stays near 1e-6; counts are exact) and the tiles' sums in
float64; float32 there took 25 of the kernel's 121 registers.

The tiles: the grid tiles over the candidate's bounding box, then the
camera's silhouette tiles outside them (``FrameTables.sil_coarse``, built
with the same span), so that every pixel either half needs is visited once.
The SPANS mode takes the rendered half by rows instead (``span_rows``) and
walks the silhouette's tiles alone.

The primitives come from the buffer of ``compact_chamfer`` (written once per
(candidate, camera) by ``compact_prims_kernel``), loops over them rolled; a
block first loads its (candidate, camera)'s 24 records into shared memory
(``shared_records``) and the walk reads them there.  On Warp's CPU device a
block is one lane (``SerialLane``): the same walk on the buffer itself, the
reductions reduced to nothing, the kernel free of tile operations (see
``block_chamfer`` on why that matters there).
"""
from __future__ import annotations

from typing import Any

import warp as wp

from .block_chamfer import (
    METRIC_HALF_CAMERA,
    METRIC_HALF_RENDERED,
    TILE_EPS,
    block_total,
    box_pixels,
    tile_box_sum,
    cuda_module_options,
    finish_distance,
    half_diagonal,
)
from .lanes import BlockLanes, SerialLane, block_lanes, serial_lane
from .frame_tables import PIXEL_MASK, PIXEL_SHIFT, TILE, FrameTables, span_shift
from .raster_rows import raster_half
from .span_rows import span_sums
from .warp_sdf import FAR, NUM_PRIMS, RECORDS, CompactPrims, bit_index, box_of, masked_sdf, prim_covers, \
    prim_distance, prims_of

# 64 registers: 7.22 M comparisons/s at 128 px against 6.87 with 80 and 6.45
# with 96 (H100, docs/benchmarks.md), some spilled to L1; fast math: 9% more
# (square roots and divisions within 2 ulp).  A pixel's coverage test compares
# squared distances and needs neither, a tile's decisions keep TILE_EPS, far
# above that; a silhouette pixel's R and the camera half's sum do take the
# approximate square root, within float32 rounding of the exact one, and the
# CUDA tests hold the numpy reference.
wp.set_module_options({"enable_backward": False, "max_unroll": 4, **cuda_module_options(64, fast_math=True)})


@wp.func
def lanes_min(lanes: BlockLanes, x: float) -> float:
    return wp.tile_extract(wp.tile_min(wp.tile(x)), 0)


@wp.func
def lanes_min(lanes: SerialLane, x: float) -> float:
    return x


@wp.func
def lanes_bits(lanes: BlockLanes, bits: wp.vec3i) -> wp.vec3i:
    """The OR over the block of disjoint bit sets (their sum)."""
    return wp.tile_extract(wp.tile_sum(wp.tile(bits, preserve_type=True)), 0)


@wp.func
def lanes_bits(lanes: SerialLane, bits: wp.vec3i) -> wp.vec3i:
    return bits


# The pixels' bounds.  Every primitive's R is 1-Lipschitz, so at a pixel q of a
# tile with centre o, R_i(q) >= R_i(o) - |q - o|: a pixel skips primitive i
# where that bound cannot beat the nearest primitive so far (or, in the
# coverage test, cannot reach below 0), and it starts from the primitive
# nearest to the centre.  The sweep's lanes keep R_i(o) in a shared tile of
# CENTRES (lane i, primitive i); a lane of several primitives (a small block)
# keeps -FAR, no bound, and so does the CPU's one lane (nothing to share).
CENTRES = wp.constant(32)


@wp.func
def keep_centres(lanes: BlockLanes, centres: Any, own: float, n: int):
    """Lane i's R_i at the tile's centre into ``centres`` (which starts as -FAR
    everywhere); every lane of the block must call it."""
    # a barrier first: every lane is done with the last tile's bounds
    wp.tile_scatter_masked(centres, 0, own, False)
    wp.tile_scatter_masked(centres, lanes.lane, own, lanes.lane < CENTRES and lanes.count >= n)


@wp.func
def keep_centres(lanes: SerialLane, centres: Any, own: float, n: int):
    return


@wp.func
def centre_of(lanes: BlockLanes, centres: Any, i: int) -> float:
    return centres[i]


@wp.func
def centre_of(lanes: SerialLane, centres: Any, i: int) -> float:
    return -FAR


@wp.func
def pixel_reach(px: float, py: float, cx: float, cy: float) -> float:
    """|q - o| for pixel q = (px, py) and centre o = (cx, cy), with the tiles'
    decision margin (the centre distances and the pixel's are float32)."""
    return wp.sqrt((px - cx) * (px - cx) + (py - cy) * (py - cy)) + TILE_EPS


@wp.func
def bounded_sdf(prims: Any, p: int, c: int, lanes: Any, centres: Any, first: int, mask: int, px: float, py: float,
                reach: float) -> float:
    """R at (px, py) over the primitives in mask, returning once R < 0 (as
    ``masked_sdf``): primitive ``first`` (in mask) first, then each other whose
    bound R_i(o) - ``reach`` (|q - o| and a margin) is below the nearest so far."""
    best = prim_distance(prims, p, c, first, px, py)
    rest = mask ^ (1 << first)
    while rest != 0 and best >= 0.0:
        low = rest & (-rest)
        rest = rest ^ low
        i = bit_index(low)
        if centre_of(lanes, centres, i) - reach < best:
            best = wp.min(best, prim_distance(prims, p, c, i, px, py))
    return best


@wp.func
def plain_sdf(prims: Any, p: int, c: int, first: int, mask: int, px: float, py: float) -> float:
    """R at (px, py) over the primitives in mask, returning once R < 0, as
    ``bounded_sdf`` without the bounds ("-plain" layouts): ``first`` first, then
    every other in turn (``warp_sdf.masked_sdf``), the same primitives for
    every lane of a tile."""
    best = prim_distance(prims, p, c, first, px, py)
    if best < 0.0:
        return best
    return wp.min(best, masked_sdf(prims, p, c, mask ^ (1 << first), px, py, 0.0))


@wp.func
def bounded_covers(prims: Any, p: int, c: int, lanes: Any, centres: Any, first: int, mask: int, px: float,
                   py: float, reach: float) -> bool:
    """Whether a primitive in mask covers (px, py) (``prim_covers``): ``first``
    first where it is in mask, then each other whose bound R_i(o) - ``reach``
    is below 0."""
    rest = mask
    if ((mask >> first) & 1) != 0:
        if prim_covers(prims, p, c, first, px, py):
            return True
        rest = rest ^ (1 << first)
    while rest != 0:
        low = rest & (-rest)
        rest = rest ^ low
        i = bit_index(low)
        if centre_of(lanes, centres, i) - reach < 0.0:
            if prim_covers(prims, p, c, i, px, py):
                return True
    return False


@wp.func
def tile_settled(centre: float, half: float, sil_possible: int) -> bool:
    """Whether R at the centre decides a tile without its masks: fully inside,
    or fully outside with no silhouette pixel."""
    return centre < -half - TILE_EPS or (centre > half + TILE_EPS and sil_possible == 0)


@wp.func
def centre_bits(d: float, i: int, centre: float, half: float) -> wp.vec3i:
    """Primitive i's bits, at distance d from the centre where R is ``centre``:
    (within half, within R + 2 half, at R)."""
    return wp.vec3i(int(d <= half + TILE_EPS) << i, int(d <= centre + 2.0 * half + TILE_EPS) << i,
                    int(d == centre) << i)


@wp.func
def tile_answer(centre: float, bits: wp.vec3i) -> wp.vec4:
    """``tile_test``'s answer from R at the centre and the bits of every primitive."""
    return wp.vec4(centre, float(bits[0]), float(bits[1]), float(bit_index(bits[2] & (-bits[2]))))


@wp.func
def tile_test(prims: Any, p: int, c: int, lanes: BlockLanes, cx: float, cy: float, half: float,
              sil_possible: int, centres: Any) -> wp.vec4:
    """(R at (cx, cy), mask within half, mask within R + 2 half, the lowest
    primitive with R there), masks as floats (17 bits are exact in float32);
    every lane of the block must call it.  A tile fully inside, or fully
    outside without a silhouette pixel (``sil_possible`` 0), needs no masks:
    they come back 0 (the primitive -1) and the second reduction is skipped (the
    branch is the same for every lane).  Otherwise each primitive's distance at
    the centre goes to ``centres`` (``keep_centres``) for the pixels' bounds."""
    n = prims_of(prims)
    own = float(FAR)
    for i in range(lanes.lane, n, lanes.count):
        own = wp.min(own, prim_distance(prims, p, c, i, cx, cy))
    centre = lanes_min(lanes, own)
    if tile_settled(centre, half, sil_possible):
        return wp.vec4(centre, 0.0, 0.0, -1.0)
    bits = wp.vec3i()
    for i in range(lanes.lane, n, lanes.count):
        d = own
        if lanes.count < n:
            # several primitives a lane (a small block): evaluate again
            d = prim_distance(prims, p, c, i, cx, cy)
        bits += centre_bits(d, i, centre, half)
    keep_centres(lanes, centres, own, n)
    return tile_answer(centre, lanes_bits(lanes, bits))


# One lane's distances at a tile's centre, kept for the masks (a lane of the
# sweep-ahead or the CPU's one lane evaluates every primitive once, not twice).
centre_distances = wp.types.vector(length=NUM_PRIMS, dtype=wp.float32)


@wp.func
def tile_test(prims: Any, p: int, c: int, lanes: SerialLane, cx: float, cy: float, half: float,
              sil_possible: int, centres: Any) -> wp.vec4:
    """``tile_test`` of one lane that decides the tile alone (keeps no bounds)."""
    n = prims_of(prims)
    ds = centre_distances()
    centre = float(FAR)
    for i in range(n):
        d = prim_distance(prims, p, c, i, cx, cy)
        ds[i] = d
        centre = wp.min(centre, d)
    if tile_settled(centre, half, sil_possible):
        return wp.vec4(centre, 0.0, 0.0, -1.0)
    bits = wp.vec3i()
    for i in range(n):
        bits += centre_bits(ds[i], i, centre, half)
    return tile_answer(centre, bits)


@wp.func
def tile_corner(u0: int, v0: int, shift: int, frame: FrameTables) -> wp.vec2i:
    """(u1, v1): the last pixel of the tile at (u0, v0), clipped to the image."""
    span = 1 << shift
    return wp.vec2i(wp.min(u0 + span - 1, frame.width - 1), wp.min(v0 + span - 1, frame.height - 1))


# A tile's decision at its centre, as a vec4i: (u0 | v0 << 16, flags and the
# primitive nearest the centre << FIRST, mask within h, mask within R(centre) +
# 2h); the sweep takes it for one tile at a time, sweep-ahead (below) for AHEAD
# tiles at once, a lane each.
VISIT = wp.constant(1)
INSIDE = wp.constant(2)
OUTSIDE = wp.constant(4)
BOX_TILE = wp.constant(8)
FIRST = wp.constant(8)


@wp.func
def tile_decision(prims: Any, p: int, c: int, lanes: Any, frame: FrameTables, u0: int, v0: int, shift: int,
                  box_tile: int, camera_on: int, centres: Any) -> wp.vec4i:
    """The decision of the tile at (u0, v0) from every primitive at its centre
    (``tile_test``, all of ``lanes`` together); VISIT unless the tile is fully
    outside with no silhouette pixel.  ``box_tile`` 1: a tile of the grid over
    the hand's box (the rendered half's), 0: a silhouette tile beside it."""
    corner = tile_corner(u0, v0, shift, frame)
    u1 = corner[0]
    v1 = corner[1]
    half = half_diagonal(u0, v0, u1, v1)
    cx = 0.5 * float(u0 + u1)
    cy = 0.5 * float(v0 + v1)
    # D is 1-Lipschitz too: at pixel q near the centre, D(q) > |q - c| + h means
    # no silhouette pixel in the tile (every lane reads the same D: no reduction)
    qu = (u0 + u1) // 2
    qv = (v0 + v1) // 2
    off = wp.sqrt((cx - float(qu)) * (cx - float(qu)) + (cy - float(qv)) * (cy - float(qv)))
    sil_possible = int(camera_on == 1 and frame.dist[c, qv, qu] <= off + half + TILE_EPS)
    test = tile_test(prims, p, c, lanes, cx, cy, half, sil_possible, centres)
    flags = box_tile * BOX_TILE | (wp.max(int(test[3]), 0) << FIRST)
    if test[0] < -half - TILE_EPS:
        flags = flags | INSIDE | VISIT
    elif test[0] > half + TILE_EPS:
        flags = flags | OUTSIDE
        if sil_possible == 1:
            flags = flags | VISIT
    else:
        flags = flags | VISIT
    return wp.vec4i(u0 | (v0 << 16), flags, int(test[1]), int(test[2]))


@wp.func
def decided_pixels(prims: Any, p: int, c: int, lanes: Any, frame: FrameTables, d: wp.vec4i, shift: int,
                   box: wp.vec4i, rendered_on: int, camera_on: int, lists: int, centres: Any) -> wp.vec4d:
    """This lane's sums over the pixels of a visited tile's decision ``d``:
    ``sweep_pixels`` or, ``lists`` 1 or 2 (``pixel_pass``), ``list_pixels``
    (2: without the pixels' bounds); ``centres`` the bounds (``keep_centres``)."""
    u0 = d[0] & 0xFFFF
    v0 = d[0] >> 16
    corner = tile_corner(u0, v0, shift, frame)
    tile_rendered = int((d[1] & BOX_TILE) != 0) * rendered_on
    inside = (d[1] & INSIDE) != 0
    outside = (d[1] & OUTSIDE) != 0
    first = d[1] >> FIRST
    if lists >= 1:
        return list_pixels(prims, p, c, lanes, frame, u0, v0, corner[0], corner[1], shift, box, tile_rendered,
                           camera_on, inside, outside, d[2], d[3], centres, first, lists == 2)
    return sweep_pixels(prims, p, c, lanes, frame, u0, v0, corner[0], corner[1], shift, box, tile_rendered,
                        camera_on, inside, outside, d[2], d[3], centres, first)


@wp.func
def sweep_tile(prims: Any, p: int, c: int, lanes: Any, frame: FrameTables, u0: int, v0: int,
               shift: int, box: wp.vec4i, rendered_on: int, camera_on: int, lists: int, centres: Any) -> wp.vec4d:
    """This lane's (rendered sum, rendered count, camera sum, overlap count) over
    its pixels of the tile at (u0, v0); ``box`` (x0, y0, x1, y1) is the hand's
    bounding box in whole pixels (empty: x0 > x1)."""
    d = tile_decision(prims, p, c, lanes, frame, u0, v0, shift, rendered_on, camera_on, centres)
    if (d[1] & VISIT) == 0:
        return wp.vec4d()
    return decided_pixels(prims, p, c, lanes, frame, d, shift, box, rendered_on, camera_on, lists, centres)


@wp.func
def sweep_pixels(prims: Any, p: int, c: int, lanes: Any, frame: FrameTables, u0: int, v0: int, u1: int, v1: int,
                 shift: int, box: wp.vec4i, rendered_on: int, camera_on: int, inside: bool, outside: bool,
                 covering: int, near: int, centres: Any, first: int) -> wp.vec4d:
    """This lane's sums over its pixels of a tile decided at its centre
    (``tile_test``: fully inside, fully outside, the two masks, the nearest
    primitive there, the bounds in ``centres``)."""
    span = 1 << shift
    cx = 0.5 * float(u0 + u1)
    cy = 0.5 * float(v0 + v1)
    rendered_sum = float(0.0)
    rendered_count = float(0.0)
    camera_sum = float(0.0)
    overlap = float(0.0)
    for k in range(lanes.lane, span * span, lanes.count):
        u = u0 + (k & (span - 1))
        v = v0 + (k >> shift)
        if u > u1 or v > v1:
            continue
        dist = frame.dist[c, v, u]
        sil = camera_on == 1 and dist == 0.0
        in_box = rendered_on == 1 and u >= box[0] and u <= box[2] and v >= box[1] and v <= box[3]
        if inside:
            if in_box:
                rendered_sum += dist
                rendered_count += 1.0
            if sil:
                overlap += 1.0
        elif sil:
            # D = 0 here: the rendered half only counts it
            r = bounded_sdf(prims, p, c, lanes, centres, first, near, float(u), float(v),
                            pixel_reach(float(u), float(v), cx, cy))
            if r < 0.0:
                overlap += 1.0
                if in_box:
                    rendered_count += 1.0
            else:
                camera_sum += r
        elif in_box and not outside:
            if bounded_covers(prims, p, c, lanes, centres, first, covering, float(u), float(v),
                              pixel_reach(float(u), float(v), cx, cy)):
                rendered_sum += dist
                rendered_count += 1.0
    return wp.vec4d(wp.float64(rendered_sum), wp.float64(rendered_count), wp.float64(camera_sum), wp.float64(overlap))


@wp.func
def walk_box(prims: Any, p: int, c: int, frame: FrameTables, rendered_on: int) -> wp.vec4i:
    """(x0, y0, x1, y1): the hand's bounding box in whole pixels, which the grid
    tiles cover; empty (1, 1, 0, 0) where the box is or only the camera half counts."""
    box = box_pixels(box_of(prims, p, c), frame.width, frame.height)
    if rendered_on == 1 and box[0] <= box[2] and box[1] <= box[3]:
        return box
    return wp.vec4i(1, 1, 0, 0)


@wp.func
def grid_count(tiles: wp.vec4i) -> int:
    """How many grid tiles ``tiles`` spans (0 for the empty (1, 1, 0, 0))."""
    return wp.max(tiles[2] - tiles[0] + 1, 0) * wp.max(tiles[3] - tiles[1] + 1, 0)


@wp.func
def walk_tiles(pixels: wp.vec4i, span: int) -> wp.vec4i:
    """(tx0, ty0, tx1, ty1): the grid tiles over ``pixels``; none (1, 1, 0, 0) for an empty box."""
    if pixels[0] > pixels[2]:
        return wp.vec4i(1, 1, 0, 0)
    return wp.vec4i(pixels[0] // span, pixels[1] // span, pixels[2] // span, pixels[3] // span)


@wp.func
def grid_origin(t: int, tiles: wp.vec4i, span: int) -> wp.vec2i:
    """(u0, v0) of grid tile t, row by row over ``tiles`` (``walk_tiles``)."""
    across = tiles[2] - tiles[0] + 1
    return wp.vec2i((tiles[0] + t % across) * span, (tiles[1] + t // across) * span)


@wp.func
def beside_grid(tile: wp.vec4i, tiles: wp.vec4i, span: int) -> bool:
    """Whether a silhouette tile lies outside the grid (inside, the grid walked it already)."""
    tx = tile[0] // span
    ty = tile[1] // span
    return tx < tiles[0] or tx > tiles[2] or ty < tiles[1] or ty > tiles[3]


# The sweep's modes (bits; ``pose_chamfer.SWEEP_LAYOUTS`` names them)
LISTS = wp.constant(1)
SPANS = wp.constant(2)
RASTER = wp.constant(4)
PLAIN = wp.constant(8)


@wp.func
def pixel_pass(mode: int) -> int:
    """How a visited tile's pixels are walked (``decided_pixels``): 0 every pixel
    a lane (``sweep_pixels``), with LISTS 1 the silhouette's from their list
    with the pixels' bounds (``list_pixels``), with LISTS and PLAIN 2 the same
    without the bounds."""
    lists = int((mode & LISTS) != 0)
    return lists + lists * int((mode & PLAIN) != 0)


@wp.func
def sweep_sums(prims: Any, p: int, c: int, lanes: Any, frame: FrameTables, metric: int, part: int,
               parts: int, mode: int, centres: Any, store: CompactPrims) -> wp.vec4d:
    """This lane's (rendered sum, rendered count, camera sum, overlap count) over
    every ``parts``-th tile of each list from the ``part``-th on (the whole walk:
    0 of 1); ``centres`` the block's shared tile of bounds (``keep_centres``).
    ``mode`` (``pose_chamfer.SWEEP_LAYOUTS`` names them): LISTS, each tile's pixels by ``list_pixels``;
    SPANS, the rendered half by rows (``span_rows``), every ``parts``-th row
    group, and the walk over the silhouette's tiles alone for the camera half;
    RASTER, the rendered half from a bitmask of the rows (``raster_rows``, in
    ``store``'s scratch; the whole walk only), the camera half as with SPANS;
    PLAIN (with LISTS), a silhouette pixel's R from every primitive of its
    tile's mask in turn (``plain_sdf``), without the pixels' bounds."""
    rendered_on = int(metric != METRIC_HALF_CAMERA)
    camera_on = int(metric != METRIC_HALF_RENDERED)
    lists = pixel_pass(mode)
    acc = wp.vec4d()
    if (mode & SPANS) != 0 and rendered_on == 1:
        acc += span_sums(prims, p, c, part * lanes.count + lanes.lane, parts * lanes.count, frame,
                         walk_box(prims, p, c, frame, 1))
        rendered_on = 0
    if (mode & RASTER) != 0 and rendered_on == 1:
        acc += raster_half(prims, p, c, lanes, frame, walk_box(prims, p, c, frame, 1), store)
        rendered_on = 0
    span = TILE * frame.coarse
    shift = span_shift(span)
    pixels = walk_box(prims, p, c, frame, rendered_on)
    tiles = walk_tiles(pixels, span)
    for t in range(part, grid_count(tiles), parts):
        origin = grid_origin(t, tiles, span)
        acc += sweep_tile(prims, p, c, lanes, frame, origin[0], origin[1], shift, pixels, rendered_on, camera_on,
                          lists, centres)
    if camera_on == 1:
        for t in range(part, frame.sil_coarse_count[c], parts):
            tile = frame.sil_coarse[c, t]
            if beside_grid(tile, tiles, span):
                acc += sweep_tile(prims, p, c, lanes, frame, tile[0], tile[1], shift, pixels, 0, 1, lists, centres)
    return acc


@wp.func
def list_pixels(prims: Any, p: int, c: int, lanes: Any, frame: FrameTables, u0: int, v0: int, u1: int, v1: int,
                shift: int, box: wp.vec4i, rendered_on: int, camera_on: int, inside: bool, outside: bool,
                covering: int, near: int, centres: Any, first: int, plain: bool) -> wp.vec4d:
    """This lane's sums over a decided tile in two passes ("sweep-lists"
    layout): the tile's silhouette pixels from their list
    (``FrameTables.sil_coarse_at``), a lane each, every lane then busy with the
    same test; then the rendered half over the tile's part of the hand's box,
    its silhouette pixels left to the first pass.  A tile fully inside adds
    sum(D) over that part from the summed-area table and counts its silhouette
    pixels from the list, without a pixel visited."""
    rendered_sum = float(0.0)
    rendered_count = float(0.0)
    camera_sum = float(0.0)
    overlap = float(0.0)
    whole = wp.vec4d()
    cx = 0.5 * float(u0 + u1)
    cy = 0.5 * float(v0 + v1)
    entry = int(-1)
    if camera_on == 1:
        entry = frame.sil_coarse_at[c, (v0 >> shift) * frame.coarse_across + (u0 >> shift)]
    if entry >= 0:
        group = frame.sil_coarse[c, entry]
        start = frame.sil_tiles[c, group[2]][2]
        last = frame.sil_tiles[c, group[2] + group[3] - 1]
        end = last[2] + last[3]
        if inside:
            if lanes.lane == 0:
                overlap = float(end - start)
        else:
            for s in range(start + lanes.lane, end, lanes.count):
                packed = frame.sil_pixels[c, s]
                u = packed & PIXEL_MASK
                v = packed >> PIXEL_SHIFT
                r = float(0.0)
                if plain:
                    r = plain_sdf(prims, p, c, first, near, float(u), float(v))
                else:
                    r = bounded_sdf(prims, p, c, lanes, centres, first, near, float(u), float(v),
                                    pixel_reach(float(u), float(v), cx, cy))
                if r < 0.0:
                    overlap += 1.0
                    if rendered_on == 1 and u >= box[0] and u <= box[2] and v >= box[1] and v <= box[3]:
                        rendered_count += 1.0
                else:
                    camera_sum += r
    x0 = wp.max(u0, box[0])
    x1 = wp.min(u1, box[2])
    y0 = wp.max(v0, box[1])
    y1 = wp.min(v1, box[3])
    if rendered_on == 1 and x0 <= x1 and y0 <= y1:
        if inside:
            if lanes.lane == 0:
                whole[0] = tile_box_sum(frame.sat, c, x0, y0, x1, y1)
                whole[1] = wp.float64((x1 - x0 + 1) * (y1 - y0 + 1))
        elif not outside:
            w = x1 - x0 + 1
            for k in range(lanes.lane, w * (y1 - y0 + 1), lanes.count):
                u = x0 + k % w
                v = y0 + k // w
                dist = frame.dist[c, v, u]
                # D = 0 marks a silhouette pixel, the first pass's where the camera half is on
                if dist != 0.0 or camera_on == 0:
                    if bounded_covers(prims, p, c, lanes, centres, first, covering, float(u), float(v),
                                      pixel_reach(float(u), float(v), cx, cy)):
                        rendered_sum += dist
                        rendered_count += 1.0
    return whole + wp.vec4d(wp.float64(rendered_sum), wp.float64(rendered_count), wp.float64(camera_sum),
                            wp.float64(overlap))


# The sweep with its tiles decided ahead ("sweep-ahead" layout): where the
# sweep decides one tile at a time with a lane per primitive (a pass over the
# primitives on 17 of its 32 lanes, the two polygons' lanes four edges long,
# then two block-wide reductions), here each lane decides a tile of its own,
# all primitives in turn, AHEAD tiles at once; the decisions meet in a shared
# tile, and the lanes then share each undecided tile's pixels as the sweep
# does.  Same tiles, same masks, same pixel pass: the same sums.
AHEAD = wp.constant(32)


@wp.func
def ahead_sums(prims: Any, p: int, c: int, lanes: BlockLanes, frame: FrameTables, metric: int,
               decisions: Any, lists: int, no_bounds: Any) -> wp.vec4d:
    """This lane's (rendered sum, rendered count, camera sum, overlap count): the
    walk of ``sweep_sums``, its tiles decided AHEAD at a time into ``decisions``
    (a shared tile of AHEAD vec4i; lanes past AHEAD decide nothing), each
    visited tile's pixels by ``decided_pixels``; a lane deciding a tile alone
    keeps no centre distances, so the pixels start from the nearest primitive
    with the bounds of ``no_bounds`` (CENTRES of -FAR)."""
    rendered_on = int(metric != METRIC_HALF_CAMERA)
    camera_on = int(metric != METRIC_HALF_RENDERED)
    span = TILE * frame.coarse
    shift = span_shift(span)
    pixels = walk_box(prims, p, c, frame, rendered_on)
    tiles = walk_tiles(pixels, span)
    grid = grid_count(tiles)
    total = grid
    if camera_on == 1:
        total += frame.sil_coarse_count[c]
    acc = wp.vec4d()
    # a round of at most AHEAD decisions (the shared tile's length), whatever the block
    rounds = wp.min(lanes.count, AHEAD)
    for start in range(0, total, rounds):
        t = start + lanes.lane
        decision = wp.vec4i()
        if t < grid and lanes.lane < AHEAD:
            origin = grid_origin(t, tiles, span)
            decision = tile_decision(prims, p, c, serial_lane(), frame, origin[0], origin[1], shift, 1, camera_on,
                                     0)
        elif t < total and lanes.lane < AHEAD:
            tile = frame.sil_coarse[c, t - grid]
            if beside_grid(tile, tiles, span):
                decision = tile_decision(prims, p, c, serial_lane(), frame, tile[0], tile[1], shift, 0,
                                         camera_on, 0)
        # a barrier first: every lane is done reading the last round's decisions
        wp.tile_scatter_masked(decisions, 0, decision, False)
        wp.tile_scatter_masked(decisions, lanes.lane, decision, lanes.lane < AHEAD)
        for j in range(wp.min(rounds, total - start)):
            d = decisions[j]
            if (d[1] & VISIT) != 0:
                acc += decided_pixels(prims, p, c, lanes, frame, d, shift, pixels, rendered_on, camera_on, lists,
                                      no_bounds)
    return acc


@wp.kernel
def sweep_ahead_kernel(
    prims: CompactPrims,
    frame: FrameTables,
    metric: int,
    w1: float,
    w2: float,
    empty_penalty: float,
    lists: int,
    out: wp.array2d(dtype=wp.float32),
):
    """``lists`` 0: the "sweep-ahead" layout; 1: "sweep-lists" (``list_pixels``)."""
    p, c, lane = wp.tid()
    decisions = wp.tile_zeros(shape=AHEAD, dtype=wp.vec4i, storage="shared")
    sums = block_total(ahead_sums(shared_records(prims, p, c), p, c, block_lanes(lane), frame, metric, decisions,
                                  lists, no_centres()))
    if lane == 0:
        out[c, p] = finish_distance(sums, frame, c, metric, w1, w2, empty_penalty)


@wp.func
def shared_records(prims: CompactPrims, p: int, c: int):
    """(p, c)'s records in a shared-memory tile, loaded by the whole block: the
    sweep reads a record for every primitive of every pixel it tests, and a
    shared-memory read at a fixed offset costs one instruction where a global
    one took the 64-bit address arithmetic of a Warp array."""
    return wp.tile_load(prims.recs, shape=RECORDS, offset=(p * prims.num_cameras + c) * RECORDS, storage="shared")


@wp.func
def no_centres():
    """A block's shared tile of CENTRES bounds, each -FAR (none) until ``keep_centres``."""
    return wp.tile_full(shape=CENTRES, value=-FAR, dtype=float, storage="shared")


def sweep_block_kernel(fixed: int):
    """The sweep's block kernel of one mode (``sweep_sums``), its walk compiled
    for that mode alone: the code of the others is not in it, nor their
    registers.  It takes ``mode`` as the serial kernel does, so that both
    launch alike; the launch passes the kernel's own."""

    @wp.kernel(name=f"sweep_chamfer_kernel_mode{fixed}")
    def kernel(
        prims: CompactPrims,
        frame: FrameTables,
        metric: int,
        w1: float,
        w2: float,
        empty_penalty: float,
        mode: int,
        out: wp.array2d(dtype=wp.float32),
    ):
        p, c, lane = wp.tid()
        sums = block_total(sweep_sums(shared_records(prims, p, c), p, c, block_lanes(lane), frame, metric, 0, 1,
                                      wp.static(fixed), no_centres(), prims))
        if lane == 0:
            out[c, p] = finish_distance(sums, frame, c, metric, w1, w2, empty_penalty)

    return kernel


# one block kernel a mode: the default sweep's kernel holds the default's code only
SWEEP_BLOCK_KERNELS = {mode: sweep_block_kernel(mode) for mode in (0, LISTS, SPANS, SPANS | LISTS, RASTER,
                                                                  RASTER | LISTS, RASTER | LISTS | PLAIN)}
sweep_chamfer_kernel = SWEEP_BLOCK_KERNELS[0]


@wp.kernel
def sweep_chamfer_serial_kernel(
    prims: CompactPrims,
    frame: FrameTables,
    metric: int,
    w1: float,
    w2: float,
    empty_penalty: float,
    mode: int,
    out: wp.array2d(dtype=wp.float32),
):
    p, c = wp.tid()
    sums = sweep_sums(prims, p, c, serial_lane(), frame, metric, 0, 1, mode, 0, prims)
    out[c, p] = finish_distance(sums, frame, c, metric, w1, w2, empty_penalty)


# A (candidate, camera) split over ``parts`` blocks, each every parts-th tile:
# more, shorter blocks for small batches (a 1024 x 5 batch is about 1.4 waves
# of resident blocks on an H100, so its last wave runs part-empty), sums in a
# (C, P, parts, 4) buffer that ``block_chamfer.sums_finish_kernel`` adds in order.


@wp.kernel
def sweep_part_kernel(prims: CompactPrims, frame: FrameTables, metric: int, parts: int, mode: int,
                      sums: wp.array4d(dtype=wp.float64)):
    """The plain sweep's walk (mode 0, the only one ``WarpPoseChamfer`` splits),
    compiled without the other modes' code; ``mode`` is taken for the serial
    kernel's signature."""
    p, c, k, lane = wp.tid()
    total = block_total(sweep_sums(shared_records(prims, p, c), p, c, block_lanes(lane), frame, metric, k, parts,
                                   0, no_centres(), prims))
    if lane == 0:
        for j in range(4):
            sums[c, p, k, j] = total[j]


@wp.kernel
def sweep_part_serial_kernel(prims: CompactPrims, frame: FrameTables, metric: int, parts: int, mode: int,
                             sums: wp.array4d(dtype=wp.float64)):
    p, c, k = wp.tid()
    total = sweep_sums(prims, p, c, serial_lane(), frame, metric, k, parts, mode, 0, prims)
    for j in range(4):
        sums[c, p, k, j] = total[j]
