"""The CPU kernel ("sweep-raster-mask"): one thread a (candidate, camera), both halves from the raster's bitmask.

The rendered half comes from a bitmask of the hand's rows (``raster``), band
by band: bands of rows aligned to the silhouette's tile rows, kept in the
(candidate, camera)'s scratch band while the band's silhouette tiles are
walked.  A silhouette pixel whose bit is set counts as overlap with no
primitive evaluated; the others, the ones the camera half sums R over, get R
from the primitives of their tile's mask with the pixels' bounds
(``tiles.bounded_sdf``), the tile decided at its centre (``tiles.tile_decision``)
when its first uncovered pixel comes: a tile the hand covers needs no
decision.  Tiles above or below the hand's box have no bit set.

Measured against the other CPU layouts in docs/benchmarks.md (its one serial
lane 1.28 times as fast as the row-by-row layout at 128 px, 1.12 at 384).
A band is ``pose_chamfer.MASK_BAND_WORDS`` words, a whole number of tile
rows of the widest box (the image's width): ``pose_chamfer.mask_band_rows``
says how many, and ``KernelConfig.default`` picks a tile size that fits.
"""
from __future__ import annotations

from typing import Any

import warp as wp

from .chamfer import METRIC_HALF_CAMERA, METRIC_HALF_RENDERED
from .frame_tables import PIXEL_MASK, PIXEL_SHIFT, TILE, FrameTables, span_shift
from .lanes import SerialLane
from .raster import WORD_BITS, mark_band, scratch_base, word_sums
from .sdf import CompactPrims, forearm_covers
from .tiles import FIRST, bounded_sdf, pixel_reach, tile_corner, tile_decision, walk_box

@wp.func
def band_bit(scratch: wp.array(dtype=wp.uint32), base: int, y0: int, rows: int, word0: int, shift: int, u: int,
             v: int) -> int:
    """1 where pixel (u, v) is covered: its bit in the scratch band (0 outside
    the band and its words)."""
    i = band_word(y0, rows, word0, shift, u, v)
    if i < 0:
        return 0
    return int((scratch[base + i] >> wp.uint32(u & 31)) & wp.uint32(1))


@wp.func
def band_words(frame: FrameTables, c: int, scratch: wp.array(dtype=wp.uint32), base: int, shift: int, word0: int,
               y0: int, marked: int, rendered_on: int) -> wp.vec2d:
    """(sum of D, count) over the words of the band's first ``marked`` rows,
    left in the scratch band for the walk (``band_clear``)."""
    acc = wp.vec2d()
    for j in range(marked << shift):
        word = scratch[base + j]
        if word != wp.uint32(0) and rendered_on == 1:
            acc += word_sums(frame.sat, c, y0 + (j >> shift), (word0 + (j & ((1 << shift) - 1))) * WORD_BITS, word)
    return acc


@wp.func
def band_clear(scratch: wp.array(dtype=wp.uint32), base: int, n: int):
    for j in range(n):
        scratch[base + j] = wp.uint32(0)


@wp.func
def band_word(y0: int, rows: int, word0: int, shift: int, u: int, v: int) -> int:
    """The index in the band of ``rows`` rows from y0 of the word that holds pixel
    (u, v); -1 outside the band and its words."""
    r = v - y0
    w = (u >> 5) - word0
    if r < 0 or r >= rows or w < 0 or w >= (1 << shift):
        return -1
    return (r << shift) + w


@wp.func
def queued_sums(prims: Any, p: int, c: int, lanes: Any, centres: Any, plan: wp.vec4, packed: int) -> wp.vec2:
    """(R, 0) at a silhouette pixel the bitmask leaves uncovered (packed u | v <<
    16), or (0, 1), an overlap, where R < 0 after all (a float32 edge where the
    bitmask and the pixel's own test part, as the pixel's own test counts it) or
    where the tile was decided fully inside (no mask ``near``, nor bounds: R <
    0 at every pixel there by the bound); ``plan`` the tile's (``tile_plan``)."""
    near = int(plan[1])
    if near == 0:
        return wp.vec2(0.0, 1.0)
    u = float(packed & PIXEL_MASK)
    v = float(packed >> PIXEL_SHIFT)
    if prims.forearm_on == 1:
        # the candidate's forearm explains it: 0 to the camera half, no overlap
        if forearm_covers(prims, p, c, u, v):
            return wp.vec2(0.0, 0.0)
    r = bounded_sdf(prims, p, c, lanes, centres, int(plan[0]), near, u, v, pixel_reach(u, v, plan[2], plan[3]))
    if r < 0.0:
        return wp.vec2(0.0, 1.0)
    return wp.vec2(r, 0.0)


@wp.func
def tile_plan(prims: Any, p: int, c: int, lanes: Any, frame: FrameTables, tile: wp.vec4i, shift_t: int,
              centres: Any) -> wp.vec4:
    """(first primitive, mask near, centre x, centre y) of silhouette tile ``tile``
    from its decision (``tiles.tile_decision``)."""
    d = tile_decision(prims, p, c, lanes, frame, tile[0], tile[1], shift_t, 0, 1, centres)
    corner = tile_corner(tile[0], tile[1], shift_t, frame)
    return wp.vec4(float(d[1] >> FIRST), float(d[3]), 0.5 * float(tile[0] + corner[0]),
                   0.5 * float(tile[1] + corner[1]))


@wp.func
def tile_pixels(frame: FrameTables, c: int, tile: wp.vec4i) -> wp.vec2i:
    """(start, end): the slice of ``sil_pixels`` that silhouette tile ``tile`` (a
    ``sil_coarse`` entry, a slice of the fine tiles) holds."""
    last = frame.sil_tiles[c, tile[2] + tile[3] - 1]
    return wp.vec2i(frame.sil_tiles[c, tile[2]][2], last[2] + last[3])


@wp.func
def masked_tile(prims: Any, p: int, c: int, lanes: SerialLane, frame: FrameTables, t: int, shift_t: int,
                scratch: wp.array(dtype=wp.uint32), base: int, y0: int, rows: int, word0: int,
                shift: int) -> wp.vec4d:
    """(0, 0, camera sum, overlap) over silhouette tile t, its coverage from the
    band of ``rows`` rows from y0 (none: rows 0): the covered pixels counted,
    each other evaluated at once, the tile decided (its masks) when the first
    of those comes."""
    tile = frame.sil_coarse[c, t]
    pixels = tile_pixels(frame, c, tile)
    start = pixels[0]
    end = pixels[1]
    plan = wp.vec4(-1.0, 0.0, 0.0, 0.0)
    tally = wp.vec2()  # (camera sum, overlap)
    for s in range(start, end):
        packed = frame.sil_pixels[c, s]
        if band_bit(scratch, base, y0, rows, word0, shift, packed & PIXEL_MASK, packed >> PIXEL_SHIFT) == 1:
            tally[1] += 1.0
        else:
            if plan[0] < 0.0:
                plan = tile_plan(prims, p, c, lanes, frame, tile, shift_t, 0)
            tally += queued_sums(prims, p, c, lanes, 0, plan, packed)
    return wp.vec4d(wp.float64(0.0), wp.float64(0.0), wp.float64(tally[0]), wp.float64(tally[1]))


@wp.func
def masked_chamfer(prims: CompactPrims, p: int, c: int, lanes: SerialLane, frame: FrameTables, metric: int,
                   store: CompactPrims, tile: int) -> wp.vec4d:
    """This lane's (rendered sum, rendered count, camera sum, overlap count): the
    silhouette tiles above the hand's box, then band by band the box's bitmask
    (marked, its words read) and the band's silhouette tiles, then the tiles
    below.  ``prims.scratch_words`` words a band: a power of two of words a row
    and a whole number of tile rows (``WarpPoseChamfer`` checks).  ``store``
    is ``prims`` and ``tile`` 0 (``chamfer.chamfer_kernel``'s serial walk)."""
    rendered_on = int(metric != METRIC_HALF_CAMERA)
    camera_on = int(metric != METRIC_HALF_RENDERED)
    shift_t = span_shift(TILE * frame.coarse)
    base = scratch_base(prims, p, c)
    box = walk_box(prims, p, c, frame, 1)
    tiles = int(0)
    if camera_on == 1:
        tiles = frame.sil_coarse_count[c]
    acc = wp.vec4d()
    t = int(0)
    if box[0] <= box[2]:
        word0 = box[0] >> 5
        words = (box[2] >> 5) - word0 + 1
        shift = span_shift(words)
        band = ((prims.scratch_words >> shift) >> shift_t) << shift_t
        top = (box[1] >> shift_t) << shift_t
        while t < tiles and frame.sil_coarse[c, t][1] < top:
            acc += masked_tile(prims, p, c, lanes, frame, t, shift_t, prims.scratch, base, 0, 0, 0, 0)
            t += 1
        for y0 in range(top, box[3] + 1, band):
            first_row = wp.max(y0, box[1])
            mark_band(prims, p, c, lanes, first_row, wp.min(y0 + band - 1, box[3]), box[0], box[2], prims.scratch,
                      base + ((first_row - y0) << shift), shift, word0, 0, 0)
            sums = band_words(frame, c, prims.scratch, base, shift, word0, y0,
                              wp.min(y0 + band - 1, box[3]) - y0 + 1, rendered_on)
            acc[0] += sums[0]
            acc[1] += sums[1]
            while t < tiles and frame.sil_coarse[c, t][1] < y0 + band:
                acc += masked_tile(prims, p, c, lanes, frame, t, shift_t, prims.scratch, base, y0, band, word0,
                                   shift)
                t += 1
            band_clear(prims.scratch, base, band << shift)
    while t < tiles:
        acc += masked_tile(prims, p, c, lanes, frame, t, shift_t, prims.scratch, base, 0, 0, 0, 0)
        t += 1
    return acc


# the walk of ``chamfer.chamfer_kernel``: one thread, no shared tile
WALKS = {"sweep-raster-mask": (masked_chamfer, None)}
