"""A tile's decision at its centre and the Lipschitz bounds of its pixels.

R is 1-Lipschitz, so with a tile's half-diagonal h the value R(c) at its
centre decides it: R(c) < -h, fully inside; R(c) > h, fully outside (and
nothing more to do where no silhouette pixel lies in it); otherwise two
masks of the primitives decide its pixels, those within h of the centre (the
ones that can cover a pixel of the tile) and those within R(c) + 2h (the ones
that can be nearest anywhere in it).  The lanes of a block decide a tile
together, a lane per primitive (one block-wide minimum for R(c), one sum of
distinct bits for the masks, ``tile_test``); on Warp's CPU device a block is
one lane (``SerialLane``), which evaluates every primitive once.

A decided tile's silhouette pixels come from their list
(``FrameTables.sil_coarse_at``), a lane each, and the rendered half's pixels
of the tile after them (``list_pixels``): each pixel starts from the
primitive nearest the tile's centre and skips every other whose bound cannot
beat the nearest so far (``bounded_sdf``, ``bounded_covers``).

A lane sums one tile's pixels in float32 (at most span^2 terms, so the
relative error stays near 1e-6; counts are exact) and the tiles' sums in
float64; float32 there took 25 of the kernel's 121 registers.
"""
from __future__ import annotations

import functools
from typing import Any

import warp as wp

from .frame_tables import PIXEL_MASK, PIXEL_SHIFT, FrameTables, tile_box_sum
from .lanes import BlockLanes, SerialLane
from .sdf import (FAR, NUM_PRIMS, CompactPrims, bit_index, box_of, forearm_covers, masked_sdf, prim_covers,
                  prim_distance, prims_of)

# forward-only kernels: no adjoint code to generate and compile
wp.set_module_options({"enable_backward": False})

# margin on the Lipschitz tile tests so float32 rounding at the tile centre can
# never decide a tile that a per-pixel test would decide differently
TILE_EPS = wp.constant(1.0e-3)


@wp.func
def bbox_edge(value: float, lower: float, upper: float) -> float:
    return wp.min(wp.max(value, lower), upper)


@wp.func
def box_pixels(box: wp.vec4, width: int, height: int) -> wp.vec4i:
    """(x0, y0, x1, y1): the whole pixels of the image inside box (xmin, ymin,
    xmax, ymax); empty (x0 > x1 or y0 > y1) when none.  Clipped in float first,
    so off-image or huge coordinates cannot overflow int()."""
    return wp.vec4i(int(bbox_edge(wp.ceil(box[0]), 0.0, float(width))),
                    int(bbox_edge(wp.ceil(box[1]), 0.0, float(height))),
                    int(bbox_edge(wp.floor(box[2]), -1.0, float(width - 1))),
                    int(bbox_edge(wp.floor(box[3]), -1.0, float(height - 1))))


@wp.func
def half_diagonal(u0: int, v0: int, u1: int, v1: int) -> float:
    hx = 0.5 * float(u1 - u0)
    hy = 0.5 * float(v1 - v0)
    return wp.sqrt(hx * hx + hy * hy)





@wp.func
def lanes_min(lanes: BlockLanes, x: float) -> float:
    return wp.tile_extract(wp.tile_min(wp.tile(x)), 0)


@wp.func
def lanes_bits(lanes: BlockLanes, bits: wp.vec3i) -> wp.vec3i:
    """The OR over the block of disjoint bit sets (their sum)."""
    return wp.tile_extract(wp.tile_sum(wp.tile(bits, preserve_type=True)), 0)


# The pixels' bounds.  Every primitive's R is 1-Lipschitz, so at a pixel q of a
# tile with centre o, R_i(q) >= R_i(o) - |q - o|: a pixel skips primitive i
# where that bound cannot beat the nearest primitive so far (or, in the
# coverage test, cannot reach below 0), and it starts from the primitive
# nearest to the centre.  A block's lanes keep R_i(o) in a shared tile of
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
    ``bounded_sdf`` without the bounds (the patches' few primitives need
    none): ``first`` first, then every other in turn (``sdf.masked_sdf``), the same primitives for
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


# One lane's distances at a tile's centre, kept for the masks (the CPU's one
# lane evaluates every primitive once, not twice).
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
# 2h).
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
def walk_box(prims: Any, p: int, c: int, frame: FrameTables, rendered_on: int) -> wp.vec4i:
    """(x0, y0, x1, y1): the hand's bounding box in whole pixels, which the grid
    tiles cover; empty (1, 1, 0, 0) where the box is or only the camera half counts."""
    box = box_pixels(box_of(prims, p, c), frame.width, frame.height)
    if rendered_on == 1 and box[0] <= box[2] and box[1] <= box[3]:
        return box
    return wp.vec4i(1, 1, 0, 0)


@functools.cache
def tile_sweep(forearm: bool):
    """(``list_pixels``, ``decided_pixels``, ``sweep_tile``) of a tile walk; with
    ``forearm``, a silhouette pixel the hand leaves uncovered (R >= 0) adds 0
    to the camera sum where the candidate's forearm covers it
    (``sdf.forearm_covers``; ``store`` the batch's records).  A switch at
    compile time (``wp.static``): without it the walk has no forearm test."""

    @wp.func
    def list_pixels(prims: Any, p: int, c: int, lanes: Any, frame: FrameTables, u0: int, v0: int, u1: int,
                    v1: int, shift: int, box: wp.vec4i, rendered_on: int, camera_on: int, inside: bool,
                    outside: bool, covering: int, near: int, centres: Any, first: int,
                    store: CompactPrims) -> wp.vec4d:
        """This lane's sums over a decided tile in two passes: the tile's silhouette
        pixels from their list (``FrameTables.sil_coarse_at``), a lane each, every lane then busy with the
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
                    r = bounded_sdf(prims, p, c, lanes, centres, first, near, float(u), float(v),
                                    pixel_reach(float(u), float(v), cx, cy))
                    if r < 0.0:
                        overlap += 1.0
                        if rendered_on == 1 and u >= box[0] and u <= box[2] and v >= box[1] and v <= box[3]:
                            rendered_count += 1.0
                    elif wp.static(forearm):
                        # R first: a pixel the hand covers stays an overlap (and rendered, in a
                        # tile of the rendered half); one it leaves inside the forearm adds 0
                        if not forearm_covers(store, p, c, float(u), float(v)):
                            camera_sum += r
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

    @wp.func
    def decided_pixels(prims: Any, p: int, c: int, lanes: Any, frame: FrameTables, d: wp.vec4i, shift: int,
                       box: wp.vec4i, rendered_on: int, camera_on: int, centres: Any,
                       store: CompactPrims) -> wp.vec4d:
        """This lane's sums over the pixels of a visited tile's decision ``d``
        (``list_pixels``); ``centres`` the bounds (``keep_centres``)."""
        u0 = d[0] & 0xFFFF
        v0 = d[0] >> 16
        corner = tile_corner(u0, v0, shift, frame)
        tile_rendered = int((d[1] & BOX_TILE) != 0) * rendered_on
        inside = (d[1] & INSIDE) != 0
        outside = (d[1] & OUTSIDE) != 0
        first = d[1] >> FIRST
        return list_pixels(prims, p, c, lanes, frame, u0, v0, corner[0], corner[1], shift, box, tile_rendered,
                           camera_on, inside, outside, d[2], d[3], centres, first, store)

    @wp.func
    def sweep_tile(prims: Any, p: int, c: int, lanes: Any, frame: FrameTables, u0: int, v0: int,
                   shift: int, box: wp.vec4i, rendered_on: int, camera_on: int, centres: Any,
                   store: CompactPrims) -> wp.vec4d:
        """This lane's (rendered sum, rendered count, camera sum, overlap count) over
        its pixels of the tile at (u0, v0); ``box`` (x0, y0, x1, y1) is the hand's
        bounding box in whole pixels (empty: x0 > x1)."""
        d = tile_decision(prims, p, c, lanes, frame, u0, v0, shift, rendered_on, camera_on, centres)
        if (d[1] & VISIT) == 0:
            return wp.vec4d()
        return decided_pixels(prims, p, c, lanes, frame, d, shift, box, rendered_on, camera_on, centres, store)

    return list_pixels, decided_pixels, sweep_tile


# the walk without forearms (``chamfer_cuda.camera_walks``'s)
list_pixels, decided_pixels, sweep_tile = tile_sweep(False)
