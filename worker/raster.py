"""The rendered half of the chamfer from a coverage bitmask of the hand's rows.

The rendered half needs, over the pixels the hand covers, their count and the
sum of the camera distance D.  A row of pixels meets each primitive in at
most a few runs: a capsule (convex) in one, a rounded polygon in the runs of
its interior by the even-odd rule (the crossings of its edges with the row,
two or four, in order) together with one run for each edge grown by the
rounding radius (R_poly < 0 exactly where a pixel is inside the polygon or
within the radius of its outline).  The runs are exact for the per-pixel
test (``sdf.prim_covers``, R < 0): a capsule's (or grown edge's) run comes
from the closed form of its chord on the row with a slightly larger radius,
then each end moves in to where the pixel test itself holds (a step at most,
as a rule); the interior runs use the crossing test's own expression, whose
sign at a whole pixel is its ``ceil``.

The block's lanes take a (piece, row) pair each.  The pieces are the 15
capsules, the 8 polygon edges grown by their polygon's rounding radius and
the 2 polygon interiors (``ITEMS``); each has a range of rows it can reach, and
the block numbers every (piece, row) pair of a band of rows in turn, so that
every lane computes a run (at most two for an interior) and none waits on a
row whose primitives differ from its neighbours' (a lane a row ran every
primitive that any of its warp's 32 rows meets, and sorted its runs in local
memory).

Runs meet in a bitmask of the band, a bit a pixel, in a per-block scratch
region of global memory (``CompactPrims.scratch``): ``atomic_or`` takes the
runs in any order, overlaps included, so the union needs no sort.  After a
barrier a lane a (row, word) reads its word back with ``atomic_exch``, which
also clears it for the next band (and the next launch), and adds the word's
pixels: its count, and the sum of D over each run of set bits from the
summed-area table.

A band is at most ``scratch_words`` words: a row of the power of two at or
above the words of the box's columns (at most ``row_words`` of them; wider
boxes go in column chunks) times as many rows as fit.  Words align with the
image's 32-pixel columns.

One known exception to the runs' exactness: a polygon with no rounding (r =
0) counts a pixel exactly on its outline by the crossings, where the pixel's
own R is -0 - 0, not below zero (the hand's polygons are rounded).
On Warp's CPU device (one lane, ``SerialLane``) the lane walks the pairs in
order; the bitmask and the sums are the same.
"""
from __future__ import annotations

from typing import Any

import warp as wp

from .frame_tables import FrameTables, span_shift, tile_box_sum
from .lanes import BlockLanes, SerialLane
from .sdf import FAR, NUM_CAPS, NUM_POLYS, POLY_VERTS, CompactPrims, edge_of, nearest_offset2, record, rounding_of

# forward-only kernels: no adjoint code to generate and compile
wp.set_module_options({"enable_backward": False})

# the pieces: capsules, then the polygons' edges (grown by the rounding), then their interiors
EDGES = wp.constant(NUM_CAPS)
INTERIORS = wp.constant(NUM_CAPS + NUM_POLYS * POLY_VERTS)
ITEMS = wp.constant(NUM_CAPS + NUM_POLYS * POLY_VERTS + NUM_POLYS)
# a shared tile of the pieces' offsets: one lane a piece, so blocks of at least ITEMS lanes
PIECE_SLOTS = wp.constant(32)
WORD_BITS = wp.constant(32)
ALL_BITS = wp.constant(wp.uint32(0xFFFFFFFF))
# scratch words a block (the default band) and at most this many words a row
SCRATCH_WORDS = 256
ROW_WORDS = 8
# how much larger a radius the closed form of a run takes (pixels): far above
# its float32 rounding, so the pixel test alone decides a run's ends
SLACK = wp.constant(1.0e-2)


@wp.func
def trailing_zeros(x: wp.uint32) -> int:
    """The index of the lowest set bit of x (32 for x = 0)."""
    return wp.bit_count((x & (~x + wp.uint32(1))) - wp.uint32(1))


@wp.func
def bits_between(lo: int, hi: int) -> wp.uint32:
    """Bits lo..hi set (0 <= lo <= hi <= 31)."""
    return (ALL_BITS >> wp.uint32(31 - (hi - lo))) << wp.uint32(lo)


@wp.func
def or_word(scratch: wp.array(dtype=wp.uint32), index: int, bits: wp.uint32):
    wp.atomic_or(scratch, index, bits)


@wp.func
def take_word(scratch: wp.array(dtype=wp.uint32), index: int) -> wp.uint32:
    return wp.atomic_exch(scratch, index, wp.uint32(0))


@wp.func
def covers_at(ax: float, ay: float, ex: float, ey: float, inv: float, r: float, x: int, y: float) -> bool:
    """The per-pixel test of a capsule (or grown edge): its R below 0, computed as
    ``sdf.capsule_distance`` (and a polygon's outside its outline) does."""
    return wp.sqrt(nearest_offset2(ax, ay, ex, ey, inv, float(x), y)) - r < 0.0


@wp.func
def chord(ax: float, ay: float, ex: float, ey: float, r: float, y: float) -> wp.vec2:
    """(lo, hi): the x where the capsule a to a + e of radius r meets row y, in
    closed form (lo > hi where it does not): the union of its end discs and
    its straight part, one interval since the capsule is convex."""
    lo = float(FAR)
    hi = float(-FAR)
    r2 = r * r
    dy = y - ay
    if dy * dy < r2:
        w = wp.sqrt(r2 - dy * dy)
        lo = wp.min(lo, ax - w)
        hi = wp.max(hi, ax + w)
    dyb = y - (ay + ey)
    if dyb * dyb < r2:
        w = wp.sqrt(r2 - dyb * dyb)
        lo = wp.min(lo, ax + ex - w)
        hi = wp.max(hi, ax + ex + w)
    length2 = ex * ex + ey * ey
    if length2 > 0.0:
        # 0 <= (x - ax) ex + dy ey <= |e|^2 and |ex dy - ey (x - ax)| < r |e|
        s0 = float(-FAR)
        s1 = float(FAR)
        along = dy * ey
        if ex != 0.0:
            t0 = -along / ex
            t1 = (length2 - along) / ex
            s0 = wp.max(s0, wp.min(t0, t1))
            s1 = wp.min(s1, wp.max(t0, t1))
        elif along < 0.0 or along > length2:
            s1 = float(-FAR)
        reach = r * wp.sqrt(length2)
        across = ex * dy
        if ey != 0.0:
            t0 = (across - reach) / ey
            t1 = (across + reach) / ey
            s0 = wp.max(s0, wp.min(t0, t1))
            s1 = wp.min(s1, wp.max(t0, t1))
        elif wp.abs(across) >= reach:
            s1 = float(-FAR)
        if s0 <= s1:
            lo = wp.min(lo, ax + s0)
            hi = wp.max(hi, ax + s1)
    return wp.vec2(lo, hi)


@wp.func
def capsule_run(ax: float, ay: float, ex: float, ey: float, inv: float, r: float, y: float, x0: int,
                x1: int) -> wp.vec2i:
    """The whole pixels of [x0, x1] on row y that the capsule covers by the
    per-pixel test, as (first, last); first > last for none.  The closed form
    takes the radius a little larger (``SLACK``), so that a pixel the test
    covers is never outside it; each end then moves to the test's own edge."""
    c = chord(ax, ay, ex, ey, r + SLACK, y)
    if c[0] > c[1]:
        return wp.vec2i(1, 0)
    first = int(wp.clamp(wp.floor(c[0]), float(x0), float(x1) + 1.0))
    last = int(wp.clamp(wp.ceil(c[1]), float(x0) - 1.0, float(x1)))
    while first <= last and not covers_at(ax, ay, ex, ey, inv, r, first, y):
        first += 1
    while last >= first and not covers_at(ax, ay, ex, ey, inv, r, last, y):
        last -= 1
    return wp.vec2i(first, last)


@wp.func
def piece_reach(prims: Any, p: int, c: int, i: int) -> wp.vec2:
    """(lo, hi): the rows where piece i can have a pixel (none: lo > hi), ends
    included: its vertical reach, grown by SLACK."""
    if i < EDGES:
        q = record(prims, p, c, i)
        mid = q[1] + 0.5 * q[3]
        half = 0.5 * wp.abs(q[3]) + q[5] + SLACK
        return wp.vec2(mid - half, mid + half)
    if i < INTERIORS:
        e = i - EDGES
        k = e // POLY_VERTS
        r = rounding_of(prims, p, c, k)
        if r <= 0.0:
            return wp.vec2(1.0, 0.0)
        q = edge_of(prims, p, c, k, e % POLY_VERTS)
        mid = 0.5 * (q[1] + q[3])
        half = 0.5 * wp.abs(q[3] - q[1]) + r + SLACK
        return wp.vec2(mid - half, mid + half)
    k = i - INTERIORS
    lo = float(FAR)
    hi = float(-FAR)
    for j in range(POLY_VERTS):
        y = edge_of(prims, p, c, k, j)[1]
        lo = wp.min(lo, y)
        hi = wp.max(hi, y)
    return wp.vec2(lo, hi)


@wp.func
def piece_rows(prims: Any, p: int, c: int, i: int, y0: int, y1: int) -> wp.vec2i:
    """(first, last): the rows of [y0, y1] piece i can reach (first > last: none)."""
    reach = piece_reach(prims, p, c, i)
    if reach[0] > reach[1]:
        return wp.vec2i(1, 0)
    first = int(wp.ceil(wp.clamp(reach[0], float(y0) - 1.0, float(y1) + 1.0)))
    last = int(wp.floor(wp.clamp(reach[1], float(y0) - 1.0, float(y1) + 1.0)))
    return wp.vec2i(wp.max(first, y0), wp.min(last, y1))


@wp.func
def swap_up(v: wp.vec4, a: int, b: int) -> wp.vec4:
    """v with v[a] <= v[b] (a compare-and-swap of a sorting network)."""
    lo = wp.min(v[a], v[b])
    hi = wp.max(v[a], v[b])
    v[a] = lo
    v[b] = hi
    return v


@wp.func
def interior_runs(prims: Any, p: int, c: int, k: int, y: int, x0: int, x1: int) -> wp.vec4i:
    """The pixels of [x0, x1] on row y inside polygon k by the even-odd rule, as
    two runs (first, last, first, last): its edges' crossings with the row, by
    the crossing test's own expression (``sdf.edge_crosses``), sorted by a
    network of fixed indices."""
    py = float(y)
    xs = wp.vec4(FAR, FAR, FAR, FAR)
    m = int(0)
    for j in range(POLY_VERTS):
        q = edge_of(prims, p, c, k, j)
        if (q[1] > py) != (q[3] > py):
            xs[j] = q[0] + (py - q[1]) * q[5]
            m += 1
    xs = swap_up(xs, 0, 1)
    xs = swap_up(xs, 2, 3)
    xs = swap_up(xs, 0, 2)
    xs = swap_up(xs, 1, 3)
    xs = swap_up(xs, 1, 2)
    runs = wp.vec4i(1, 0, 1, 0)
    if m >= 2:
        runs[0] = int(wp.clamp(wp.ceil(xs[0]), float(x0), float(x1) + 1.0))
        runs[1] = int(wp.clamp(wp.ceil(xs[1]) - 1.0, float(x0) - 1.0, float(x1)))
    if m >= 4:
        runs[2] = int(wp.clamp(wp.ceil(xs[2]), float(x0), float(x1) + 1.0))
        runs[3] = int(wp.clamp(wp.ceil(xs[3]) - 1.0, float(x0) - 1.0, float(x1)))
    return runs


@wp.func
def piece_runs(prims: Any, p: int, c: int, i: int, y: int, x0: int, x1: int) -> wp.vec4i:
    """Piece i's pixels of [x0, x1] on row y as two runs (first, last, first,
    last; first > last for none), exact for the per-pixel test."""
    py = float(y)
    if i < EDGES:
        q = record(prims, p, c, i)
        run = capsule_run(q[0], q[1], q[2], q[3], q[4], q[5], py, x0, x1)
        return wp.vec4i(run[0], run[1], 1, 0)
    if i < INTERIORS:
        e = i - EDGES
        k = e // POLY_VERTS
        q = edge_of(prims, p, c, k, e % POLY_VERTS)
        run = capsule_run(q[0], q[1], q[2] - q[0], q[3] - q[1], q[4], rounding_of(prims, p, c, k), py, x0, x1)
        return wp.vec4i(run[0], run[1], 1, 0)
    return interior_runs(prims, p, c, i - INTERIORS, y, x0, x1)


@wp.func
def mark_run(scratch: Any, row: int, word0: int, first: int, last: int):
    """Set the bits of pixels first..last in the band row whose first word is
    ``row`` (its word 0 holds the image's columns 32 ``word0`` on)."""
    if first > last:
        return
    for w in range((first >> 5) - word0, (last >> 5) - word0 + 1):
        left = (w + word0) * WORD_BITS
        or_word(scratch, row + w, bits_between(wp.max(first - left, 0), wp.min(last - left, 31)))


@wp.func
def mark_piece(prims: Any, p: int, c: int, i: int, y: int, x0: int, x1: int, scratch: Any, row: int, word0: int):
    runs = piece_runs(prims, p, c, i, y, x0, x1)
    mark_run(scratch, row, word0, runs[0], runs[1])
    mark_run(scratch, row, word0, runs[2], runs[3])


@wp.func
def mark_band(prims: Any, p: int, c: int, lanes: BlockLanes, y0: int, y1: int, x0: int, x1: int,
              scratch: Any, base: int, shift: int, word0: int, starts: Any, origins: Any):
    """Every (piece, row) pair of rows y0..y1 marked, a lane a pair: lane i
    first counts piece i's rows, a scan numbers the pairs (``starts``: each
    piece's end in that numbering, ``origins``: its first row less its first
    number, two shared tiles of PIECE_SLOTS), then pair k goes to lane k mod
    the block.  Every lane of the block must call it."""
    rows = wp.vec2i(1, 0)
    if lanes.lane < ITEMS:
        rows = piece_rows(prims, p, c, lanes.lane, y0, y1)
    count = wp.max(rows[1] - rows[0] + 1, 0)
    ends = wp.untile(wp.tile_scan_inclusive(wp.tile(count)))
    wp.tile_scatter_masked(origins, lanes.lane, rows[0] - (ends - count), lanes.lane < PIECE_SLOTS)
    wp.tile_scatter_masked(starts, lanes.lane, ends, lanes.lane < PIECE_SLOTS)
    total = starts[ITEMS - 1]
    for k in range(lanes.lane, total, lanes.count):
        # the first piece whose end is past k
        lo = int(0)
        hi = int(ITEMS - 1)
        while lo < hi:
            mid = (lo + hi) >> 1
            if starts[mid] > k:
                hi = mid
            else:
                lo = mid + 1
        y = origins[lo] + k
        mark_piece(prims, p, c, lo, y, x0, x1, scratch, base + ((y - y0) << shift), word0)
    # every pair marked before any word is read
    wp.tile_scatter_masked(starts, 0, 0, False)


@wp.func
def mark_band(prims: Any, p: int, c: int, lanes: SerialLane, y0: int, y1: int, x0: int, x1: int,
              scratch: wp.array(dtype=wp.uint32), base: int, shift: int, word0: int, starts: Any, origins: Any):
    """The one lane's walk: piece by piece, row by row."""
    for i in range(ITEMS):
        rows = piece_rows(prims, p, c, i, y0, y1)
        for y in range(rows[0], rows[1] + 1):
            mark_piece(prims, p, c, i, y, x0, x1, scratch, base + ((y - y0) << shift), word0)


@wp.func
def band_done(lanes: BlockLanes, starts: Any):
    """A barrier: every word read (and cleared) before the next band marks any."""
    wp.tile_scatter_masked(starts, 0, 0, False)


@wp.func
def band_done(lanes: SerialLane, starts: Any):
    return


@wp.func
def word_sums(sat: wp.array3d(dtype=wp.float64), c: int, y: int, left: int, bits: wp.uint32) -> wp.vec2d:
    """(sum of D, count) over the pixels of row y whose bits are set, bit b the
    pixel left + b: a run of set bits at a time from the summed-area table."""
    total = wp.float64(0.0)
    count = wp.bit_count(bits)
    rest = bits
    while rest != wp.uint32(0):
        s = trailing_zeros(rest)
        e = trailing_zeros(~(rest >> wp.uint32(s)))  # the run's length, 1..32 - s
        total += tile_box_sum(sat, c, left + s, y, left + s + e - 1, y)
        if s + e >= WORD_BITS:
            rest = wp.uint32(0)
        else:
            rest = (rest >> wp.uint32(s + e)) << wp.uint32(s + e)
    return wp.vec2d(total, wp.float64(count))


@wp.func
def raster_sums(prims: Any, p: int, c: int, lanes: Any, frame: FrameTables, box: wp.vec4i,
                scratch: Any, base: int, scratch_words: int, row_words: int,
                starts: Any, origins: Any) -> wp.vec4d:
    """This lane's (rendered sum, rendered count, 0, 0) over the hand's pixel box
    (x0, y0, x1, y1; empty x0 > x1), band by band, column chunk by column chunk;
    ``scratch`` holds ``scratch_words`` zeros from ``base`` on, and does again
    after.  Every lane of the block must call it."""
    acc = wp.vec4d()
    if box[0] > box[2] or box[1] > box[3]:
        return acc
    first_word = box[0] >> 5
    last_word = box[2] >> 5
    for word0 in range(first_word, last_word + 1, row_words):
        words = wp.min(row_words, last_word - word0 + 1)
        shift = span_shift(words)
        x0 = wp.max(box[0], word0 * WORD_BITS)
        x1 = wp.min(box[2], (word0 + words) * WORD_BITS - 1)
        band = scratch_words >> shift
        for y0 in range(box[1], box[3] + 1, band):
            y1 = wp.min(y0 + band - 1, box[3])
            mark_band(prims, p, c, lanes, y0, y1, x0, x1, scratch, base, shift, word0, starts, origins)
            for j in range(lanes.lane, (y1 - y0 + 1) << shift, lanes.count):
                w = j & ((1 << shift) - 1)
                if w < words:
                    bits = take_word(scratch, base + j)
                    if bits != wp.uint32(0):
                        s = word_sums(frame.sat, c, y0 + (j >> shift), (word0 + w) * WORD_BITS, bits)
                        acc[0] += s[0]
                        acc[1] += s[1]
            band_done(lanes, starts)
    return acc


@wp.func
def scratch_base(store: CompactPrims, p: int, c: int) -> int:
    """The first word of (p, c)'s scratch band."""
    return (p * store.num_cameras + c) * store.scratch_words


@wp.func
def raster_half(prims: Any, p: int, c: int, lanes: BlockLanes, frame: FrameTables, box: wp.vec4i,
                store: CompactPrims) -> wp.vec4d:
    """``raster_sums`` of a block, its two shared tiles of piece offsets made here,
    in (p, c)'s region of ``store.scratch``."""
    starts = wp.tile_zeros(shape=PIECE_SLOTS, dtype=int, storage="shared")
    origins = wp.tile_zeros(shape=PIECE_SLOTS, dtype=int, storage="shared")
    return raster_sums(prims, p, c, lanes, frame, box, store.scratch, scratch_base(store, p, c),
                       store.scratch_words, store.row_words, starts, origins)

