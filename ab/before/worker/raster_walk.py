"""Both chamfer halves band by band from the raster's bitmask ("sweep-raster-mask" layout).

``sweep-raster-sil`` takes the rendered half from a bitmask of the rows
(``raster_rows``) and then walks the silhouette's tiles as ``sweep-sil`` does,
every silhouette pixel getting R from the primitives (returning at the first
that covers it).  Here the walk keeps the bitmask: bands of rows aligned to the
silhouette's tile rows, and after a band's words are read (the rendered sums,
as before) they stay in a shared tile while the band's silhouette tiles are
walked.  A silhouette pixel whose bit is set counts as overlap with no
primitive evaluated; the others, the ones the camera half sums R over, go
into a shared queue (a scan of the lanes' flags numbers them) and are taken a
block-wide round at a time, so that the lanes evaluating R are all busy
rather than waiting on the covered pixels of their round.  A silhouette tile
is decided at its centre (the masks and the bounds of ``sweep_chamfer``)
when its first pixel is queued: a tile the hand covers needs no decision.

Tiles above or below the hand's box have no bit set: every pixel there goes
to the queue.  On Warp's CPU device (one lane) the bitmask stays in the
scratch band instead, each uncovered pixel evaluated at once.
"""
from __future__ import annotations

from typing import Any

import warp as wp

from .block_chamfer import MASK_BAND_WORDS, METRIC_HALF_CAMERA, METRIC_HALF_RENDERED, block_total, \
    cuda_module_options, finish_distance
from .frame_tables import PIXEL_MASK, PIXEL_SHIFT, TILE, FrameTables, span_shift
from .lanes import BlockLanes, SerialLane, block_lanes, serial_lane
from .raster_rows import PIECE_SLOTS, WORD_BITS, bits_between, mark_band, scratch_base, word_sums
from .sweep_chamfer import FIRST, bounded_sdf, no_centres, pixel_reach, shared_records, \
    tile_corner, tile_decision, walk_box
from .warp_sdf import CompactPrims

# the sweep's options (docs/benchmarks.md): 64 registers, fast math, short unrolls
wp.set_module_options({"enable_backward": False, "max_unroll": 4, **cuda_module_options(64, fast_math=True)})

# a band's words (the shared tile and the scratch band) and the queue's length:
# a round adds at most a block of pixels to fewer than a block, so blocks of at
# most QUEUE / 2 lanes
BAND_WORDS = wp.constant(MASK_BAND_WORDS)
QUEUE = wp.constant(128)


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
def band_bit(lanes: BlockLanes, bits: Any, scratch: wp.array(dtype=wp.uint32), base: int, y0: int, rows: int,
             word0: int, shift: int, u: int, v: int) -> int:
    """1 where pixel (u, v) is covered: its bit in the band's shared copy (0
    outside the band and its words)."""
    i = band_word(y0, rows, word0, shift, u, v)
    if i < 0:
        return 0
    return int((bits[i] >> wp.uint32(u & 31)) & wp.uint32(1))


@wp.func
def band_bit(lanes: SerialLane, bits: Any, scratch: wp.array(dtype=wp.uint32), base: int, y0: int, rows: int,
             word0: int, shift: int, u: int, v: int) -> int:
    """The same from the scratch band itself (one lane: no shared copy)."""
    i = band_word(y0, rows, word0, shift, u, v)
    if i < 0:
        return 0
    return int((scratch[base + i] >> wp.uint32(u & 31)) & wp.uint32(1))


@wp.func
def round_pixel(lanes: Any, frame: FrameTables, c: int, s: int, end: int, bits: Any,
                scratch: wp.array(dtype=wp.uint32), base: int, y0: int, rows: int, word0: int,
                shift: int) -> wp.vec3i:
    """(packed u | v << 16, uncovered, covered) of silhouette pixel s of a tile
    whose pixels end at ``end`` (past it: (0, 0, 0)), its coverage the band's bit."""
    if s >= end:
        return wp.vec3i(0, 0, 0)
    packed = frame.sil_pixels[c, s]
    covered = band_bit(lanes, bits, scratch, base, y0, rows, word0, shift, packed & PIXEL_MASK, packed >> PIXEL_SHIFT)
    return wp.vec3i(packed, 1 - covered, covered)


@wp.func
def band_words(lanes: BlockLanes, frame: FrameTables, c: int, scratch: wp.array(dtype=wp.uint32), base: int, n: int,
               words: int, shift: int, word0: int, y0: int, marked: int, rendered_on: int, bits: Any) -> wp.vec2d:
    """This lane's (sum of D, count) over its words of the band's n, each read
    back (and cleared) from the scratch band into ``bits``: the words of the
    band's first ``marked`` rows (to the box's last; rows above the box's first
    are read, never marked, so zero), zeros for the rest; every lane of the
    block must call it."""
    acc = wp.vec2d()
    for j0 in range(0, n, lanes.count):
        j = j0 + lanes.lane
        w = j & ((1 << shift) - 1)
        word = wp.uint32(0)
        if j < (marked << shift) and w < words:
            word = wp.atomic_exch(scratch, base + j, wp.uint32(0))
            if word != wp.uint32(0) and rendered_on == 1:
                acc += word_sums(frame.sat, c, y0 + (j >> shift), (word0 + w) * WORD_BITS, word)
        wp.tile_scatter_masked(bits, j, word, j < n)
    return acc


@wp.func
def band_words(lanes: SerialLane, frame: FrameTables, c: int, scratch: wp.array(dtype=wp.uint32), base: int, n: int,
               words: int, shift: int, word0: int, y0: int, marked: int, rendered_on: int, bits: Any) -> wp.vec2d:
    """The one lane's words, left in the scratch band for the walk (``band_clear``)."""
    acc = wp.vec2d()
    for j in range(marked << shift):
        word = scratch[base + j]
        if word != wp.uint32(0) and rendered_on == 1:
            acc += word_sums(frame.sat, c, y0 + (j >> shift), (word0 + (j & ((1 << shift) - 1))) * WORD_BITS, word)
    return acc


@wp.func
def band_clear(lanes: BlockLanes, scratch: wp.array(dtype=wp.uint32), base: int, n: int):
    return


@wp.func
def band_clear(lanes: SerialLane, scratch: wp.array(dtype=wp.uint32), base: int, n: int):
    for j in range(n):
        scratch[base + j] = wp.uint32(0)


@wp.func
def queued_sums(prims: Any, p: int, c: int, lanes: Any, centres: Any, plan: wp.vec4, packed: int) -> wp.vec2:
    """(R, 0) at a silhouette pixel the bitmask leaves uncovered (packed u | v <<
    16), or (0, 1), an overlap, where R < 0 after all (a float32 edge where the
    bitmask and the pixel's own test part, as ``sweep-sil`` would count it) or
    where the tile was decided fully inside (no mask ``near``, nor bounds: R <
    0 at every pixel there by the bound); ``plan`` the tile's (``tile_plan``)."""
    near = int(plan[1])
    if near == 0:
        return wp.vec2(0.0, 1.0)
    u = float(packed & PIXEL_MASK)
    v = float(packed >> PIXEL_SHIFT)
    r = bounded_sdf(prims, p, c, lanes, centres, int(plan[0]), near, u, v, pixel_reach(u, v, plan[2], plan[3]))
    if r < 0.0:
        return wp.vec2(0.0, 1.0)
    return wp.vec2(r, 0.0)


@wp.func
def tile_plan(prims: Any, p: int, c: int, lanes: Any, frame: FrameTables, tile: wp.vec4i, shift_t: int,
              centres: Any) -> wp.vec4:
    """(first primitive, mask near, centre x, centre y) of silhouette tile ``tile``
    from its decision (``sweep_chamfer.tile_decision``, the bounds into
    ``centres``); all of ``lanes`` together."""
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


# Warp votes and shuffles (``vote_tile``): CUDA intrinsics of one warp, all 32
# lanes together; the CPU's stand-ins only compile (the layout refuses CPU
# blocks of several lanes, and its one-lane walk never calls them).
@wp.func_native("""
#if defined(__CUDA_ARCH__)
return __ballot_sync(0xFFFFFFFFu, flag != 0);
#else
return flag != 0 ? 1u : 0u;
#endif
""")
def warp_ballot(flag: int) -> wp.uint32: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return __shfl_sync(0xFFFFFFFFu, value, src);
#else
return value;
#endif
""")
def warp_shuffle(value: int, src: int) -> int: ...


@wp.func
def nth_set_bit(mask: wp.uint32, n: int) -> int:
    """The index of the n-th (from 0) set bit of mask, n below its count: the
    lowest m with more than n bits set in mask's bits 0..m (five halvings)."""
    lo = int(0)
    hi = int(31)
    while lo < hi:
        mid = (lo + hi) >> 1
        if wp.bit_count(mask & bits_between(0, mid)) > n:
            hi = mid
        else:
            lo = mid + 1
    return lo


@wp.func
def vote_tile(prims: Any, p: int, c: int, lanes: BlockLanes, frame: FrameTables, t: int, shift_t: int,
              centres: Any, bits: Any, scratch: wp.array(dtype=wp.uint32), base: int, y0: int, rows: int,
              word0: int, shift: int) -> wp.vec4d:
    """``masked_tile`` for a block of one warp, its queue in registers: lane k
    holds the k-th queued pixel.  A round's uncovered pixels are numbered by
    a ballot (their rank: the set bits below their lane) and each queue lane
    pulls its pixel from the lane that holds it with a shuffle; a full warp of
    queued pixels is evaluated at once and the round's overflow becomes the
    next queue.  No shared memory and no barrier but the tile's decision."""
    tile = frame.sil_coarse[c, t]
    pixels = tile_pixels(frame, c, tile)
    plan = wp.vec4(-1.0, 0.0, 0.0, 0.0)
    tally = wp.vec2()  # (camera sum, overlap)
    queued = int(0)
    held = int(0)
    for s0 in range(pixels[0], pixels[1], WORD_BITS):
        pixel = round_pixel(lanes, frame, c, s0 + lanes.lane, pixels[1], bits, scratch, base, y0, rows, word0, shift)
        packed = pixel[0]
        uncovered = pixel[1]
        tally[1] += float(pixel[2])
        ballot = warp_ballot(uncovered)
        count = wp.bit_count(ballot)
        if count > 0:
            if plan[0] < 0.0:
                plan = tile_plan(prims, p, c, lanes, frame, tile, shift_t, centres)
            # lanes queued .. queued + count - 1 (those below 32) take the round's pixels in rank order
            rank = lanes.lane - queued
            pulled = warp_shuffle(packed, nth_set_bit(ballot, wp.clamp(rank, 0, count - 1)))
            if rank >= 0 and rank < count:
                held = pulled
            if queued + count >= WORD_BITS:
                tally += queued_sums(prims, p, c, lanes, centres, plan, held)
                # the ranks past the warp start the next queue
                rank = WORD_BITS - queued + lanes.lane
                pulled = warp_shuffle(packed, nth_set_bit(ballot, wp.min(rank, count - 1)))
                if rank < count:
                    held = pulled
                queued = queued + count - WORD_BITS
            else:
                queued = queued + count
    if lanes.lane < queued:
        tally += queued_sums(prims, p, c, lanes, centres, plan, held)
    return wp.vec4d(wp.float64(0.0), wp.float64(0.0), wp.float64(tally[0]), wp.float64(tally[1]))


@wp.func
def masked_tile(prims: Any, p: int, c: int, lanes: BlockLanes, frame: FrameTables, t: int, shift_t: int,
                centres: Any, queue: Any, bits: Any, scratch: wp.array(dtype=wp.uint32), base: int, y0: int,
                rows: int, word0: int, shift: int, vote: int) -> wp.vec4d:
    """This lane's (0, 0, camera sum, overlap) over silhouette tile t, its
    coverage from the band of ``rows`` rows from y0 (none: rows 0): the
    covered pixels counted, the others queued and taken a block at a time; the
    tile decided (its masks and bounds) when the first pixel is queued, so a
    tile whose pixels are all covered needs none.  Every lane of the block must
    call it."""
    if vote == 1:
        return vote_tile(prims, p, c, lanes, frame, t, shift_t, centres, bits, scratch, base, y0, rows, word0, shift)
    tile = frame.sil_coarse[c, t]
    pixels = tile_pixels(frame, c, tile)
    start = pixels[0]
    end = pixels[1]
    plan = wp.vec4(-1.0, 0.0, 0.0, 0.0)
    tally = wp.vec2()  # (camera sum, overlap)
    queued = int(0)
    for s0 in range(start, end, lanes.count):
        pixel = round_pixel(lanes, frame, c, s0 + lanes.lane, end, bits, scratch, base, y0, rows, word0, shift)
        packed = pixel[0]
        uncovered = pixel[1]
        tally[1] += float(pixel[2])
        ahead = wp.tile_scan_inclusive(wp.tile(uncovered))
        wp.tile_scatter_masked(queue, queued + wp.untile(ahead) - 1, packed, uncovered == 1)
        queued += wp.tile_extract(ahead, lanes.count - 1)
        if queued > 0 and plan[0] < 0.0:
            plan = tile_plan(prims, p, c, lanes, frame, tile, shift_t, centres)
        if queued >= lanes.count:
            queued -= lanes.count
            mine = queue[queued + lanes.lane]
            # every lane has its pixel before the next round queues over it
            wp.tile_scatter_masked(queue, 0, 0, False)
            tally += queued_sums(prims, p, c, lanes, centres, plan, mine)
    if queued > 0:
        mine = int(0)
        if lanes.lane < queued:
            mine = queue[lanes.lane]
        wp.tile_scatter_masked(queue, 0, 0, False)
        if lanes.lane < queued:
            tally += queued_sums(prims, p, c, lanes, centres, plan, mine)
    return wp.vec4d(wp.float64(0.0), wp.float64(0.0), wp.float64(tally[0]), wp.float64(tally[1]))


@wp.func
def masked_tile(prims: Any, p: int, c: int, lanes: SerialLane, frame: FrameTables, t: int, shift_t: int,
                centres: Any, queue: Any, bits: Any, scratch: wp.array(dtype=wp.uint32), base: int, y0: int,
                rows: int, word0: int, shift: int, vote: int) -> wp.vec4d:
    """The one lane's tile: each uncovered pixel evaluated at once."""
    tile = frame.sil_coarse[c, t]
    pixels = tile_pixels(frame, c, tile)
    start = pixels[0]
    end = pixels[1]
    plan = wp.vec4(-1.0, 0.0, 0.0, 0.0)
    tally = wp.vec2()  # (camera sum, overlap)
    # the bit test inline: through ``round_pixel`` this loop ran 1.3-1.5x slower on the CPU
    for s in range(start, end):
        packed = frame.sil_pixels[c, s]
        if band_bit(lanes, bits, scratch, base, y0, rows, word0, shift, packed & PIXEL_MASK,
                    packed >> PIXEL_SHIFT) == 1:
            tally[1] += 1.0
        else:
            if plan[0] < 0.0:
                plan = tile_plan(prims, p, c, lanes, frame, tile, shift_t, centres)
            tally += queued_sums(prims, p, c, lanes, centres, plan, packed)
    return wp.vec4d(wp.float64(0.0), wp.float64(0.0), wp.float64(tally[0]), wp.float64(tally[1]))


@wp.func
def masked_sums(prims: Any, p: int, c: int, lanes: Any, frame: FrameTables, metric: int, centres: Any,
                store: CompactPrims, bits: Any, queue: Any, starts: Any, origins: Any, vote: int) -> wp.vec4d:
    """This lane's (rendered sum, rendered count, camera sum, overlap count): the
    silhouette tiles above the hand's box, then band by band the box's bitmask
    (marked, its words read) and the band's silhouette tiles, then the tiles
    below.  ``store.scratch_words`` words a band: a power of two of words a row
    and a whole number of tile rows (``WarpPoseChamfer`` checks).  ``vote`` 1:
    a block of one warp queues its uncovered pixels by warp votes
    (``vote_tile``) instead of the shared queue."""
    rendered_on = int(metric != METRIC_HALF_CAMERA)
    camera_on = int(metric != METRIC_HALF_RENDERED)
    shift_t = span_shift(TILE * frame.coarse)
    base = scratch_base(store, p, c)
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
        band = ((store.scratch_words >> shift) >> shift_t) << shift_t
        top = (box[1] >> shift_t) << shift_t
        while t < tiles and frame.sil_coarse[c, t][1] < top:
            acc += masked_tile(prims, p, c, lanes, frame, t, shift_t, centres, queue, bits, store.scratch, base, 0, 0,
                               0, 0, vote)
            t += 1
        for y0 in range(top, box[3] + 1, band):
            first_row = wp.max(y0, box[1])
            mark_band(prims, p, c, lanes, first_row, wp.min(y0 + band - 1, box[3]), box[0], box[2], store.scratch,
                      base + ((first_row - y0) << shift), shift, word0, starts, origins)
            sums = band_words(lanes, frame, c, store.scratch, base, band << shift, words, shift, word0, y0,
                              wp.min(y0 + band - 1, box[3]) - y0 + 1, rendered_on, bits)
            acc[0] += sums[0]
            acc[1] += sums[1]
            while t < tiles and frame.sil_coarse[c, t][1] < y0 + band:
                acc += masked_tile(prims, p, c, lanes, frame, t, shift_t, centres, queue, bits, store.scratch, base,
                                   y0, band, word0, shift, vote)
                t += 1
            band_clear(lanes, store.scratch, base, band << shift)
    while t < tiles:
        acc += masked_tile(prims, p, c, lanes, frame, t, shift_t, centres, queue, bits, store.scratch, base, 0, 0, 0, 0,
                           vote)
        t += 1
    return acc


def masked_kernel(vote: int):
    """The mask layout's block kernel: ``vote`` 0 the shared queue
    (``sweep-raster-mask``), 1 the warp's votes (``sweep-raster-vote``, blocks of
    one warp on CUDA), the other's code not in it."""

    @wp.kernel(name=f"masked_block_kernel_vote{vote}")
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
        """``mode`` is taken for the sweep kernels' signature."""
        p, c, lane = wp.tid()
        starts = wp.tile_zeros(shape=PIECE_SLOTS, dtype=int, storage="shared")
        origins = wp.tile_zeros(shape=PIECE_SLOTS, dtype=int, storage="shared")
        bits = wp.tile_zeros(shape=BAND_WORDS, dtype=wp.uint32, storage="shared")
        queue = wp.tile_zeros(shape=QUEUE, dtype=int, storage="shared")
        sums = block_total(masked_sums(shared_records(prims, p, c), p, c, block_lanes(lane), frame, metric,
                                       no_centres(), prims, bits, queue, starts, origins, wp.static(vote)))
        if lane == 0:
            out[c, p] = finish_distance(sums, frame, c, metric, w1, w2, empty_penalty)

    return kernel


masked_block_kernel = masked_kernel(0)
vote_block_kernel = masked_kernel(1)


@wp.kernel
def masked_serial_kernel(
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
    sums = masked_sums(prims, p, c, serial_lane(), frame, metric, 0, prims, 0, 0, 0, 0, 0)
    out[c, p] = finish_distance(sums, frame, c, metric, w1, w2, empty_penalty)
