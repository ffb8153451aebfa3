"""The 2D hand of one (candidate, camera) as Warp values, and its implicit distance R.

``HandPrims`` holds the 15 capsules and 2 rounded polygons of
``common.render`` (same layout, pixel coordinates, float32) by value, so a
kernel thread keeps them in registers instead of re-reading global memory for
every pixel.  Every function here mirrors ``common.render`` term for term; the
reference computes in float64, these in float32.
"""
from __future__ import annotations

from typing import Any

import warp as wp

from common.render import NUM_CAPSULES, NUM_POLYGONS, POLYGON_VERTICES

# forward-only kernels: no adjoint code to generate and compile
wp.set_module_options({"enable_backward": False})

NUM_CAPS = wp.constant(NUM_CAPSULES)
NUM_POLYS = wp.constant(NUM_POLYGONS)
POLY_VERTS = wp.constant(POLYGON_VERTICES)
NUM_PRIMS = wp.constant(NUM_CAPSULES + NUM_POLYGONS)
ALL_PRIMS = wp.constant((1 << (NUM_CAPSULES + NUM_POLYGONS)) - 1)

vec15f = wp.types.vector(length=NUM_CAPSULES, dtype=wp.float32)
vec17f = wp.types.vector(length=NUM_CAPSULES + NUM_POLYGONS, dtype=wp.float32)
# a polygon pair's 8 vertex coordinates (HandPrims), or one compact record
vec8f = wp.types.vector(length=8, dtype=wp.float32)
assert NUM_POLYGONS * POLYGON_VERTICES == 8
# "no primitive here": larger than any distance on any image
FAR = wp.constant(1.0e30)


@wp.struct
class HandPrims:
    """Capsule i: segment (ax[i], ay[i])-(bx[i], by[i]) of radius r[i]; polygon k:
    vertices (px[4k + j], py[4k + j]) rounded by pr[k]."""

    ax: vec15f
    ay: vec15f
    bx: vec15f
    by: vec15f
    r: vec15f
    px: vec8f
    py: vec8f
    pr: wp.vec2


@wp.func
def segment_distance(px: float, py: float, ax: float, ay: float, bx: float, by: float) -> float:
    """Distance of (px, py) to segment a-b; a == b is a point."""
    abx = bx - ax
    aby = by - ay
    length2 = abx * abx + aby * aby
    t = float(0.0)
    if length2 > 0.0:
        t = wp.clamp(((px - ax) * abx + (py - ay) * aby) / length2, 0.0, 1.0)
    dx = px - (ax + t * abx)
    dy = py - (ay + t * aby)
    return wp.sqrt(dx * dx + dy * dy)


@wp.func
def polygon_signed_distance(h: HandPrims, k: int, px: float, py: float) -> float:
    """Signed distance to polygon k, negative inside (even-odd rule)."""
    best = float(FAR)
    inside = int(0)
    base = k * POLY_VERTS
    for i in range(POLY_VERTS):
        j = (i + 1) % POLY_VERTS
        ax = h.px[base + i]
        ay = h.py[base + i]
        bx = h.px[base + j]
        by = h.py[base + j]
        best = wp.min(best, segment_distance(px, py, ax, ay, bx, by))
        # half-open straddle test: zero-length and horizontal edges never cross
        if (ay > py) != (by > py):
            x_cross = ax + (py - ay) * (bx - ax) / (by - ay)
            if px < x_cross:
                inside = 1 - inside
    if inside == 1:
        return -best
    return best


@wp.func
def capsule_sdf(h: HandPrims, i: int, px: float, py: float) -> float:
    return segment_distance(px, py, h.ax[i], h.ay[i], h.bx[i], h.by[i]) - h.r[i]


@wp.func
def polygon_sdf(h: HandPrims, k: int, px: float, py: float) -> float:
    return polygon_signed_distance(h, k, px, py) - h.pr[k]


# Loops run over capsules (15) and polygons (2) separately: each stays under
# Warp's unroll limit, so primitive indices are constants and the primitives
# stay in registers instead of being indexed through memory.


@wp.func
def hand_sdf(h: HandPrims, mask: int, px: float, py: float, stop_below: float) -> float:
    """R at (px, py) over the primitives in mask, returning early once R < stop_below."""
    best = float(FAR)
    for i in range(NUM_CAPS):
        if ((mask >> i) & 1) == 1:
            best = wp.min(best, capsule_sdf(h, i, px, py))
            if best < stop_below:
                return best
    for k in range(NUM_POLYS):
        if ((mask >> (NUM_CAPS + k)) & 1) == 1:
            best = wp.min(best, polygon_sdf(h, k, px, py))
    return best


@wp.func
def prim_distances(h: HandPrims, mask: int, px: float, py: float) -> vec17f:
    """Implicit distance of every primitive in mask at (px, py); FAR for the others."""
    d = vec17f(FAR)
    for i in range(NUM_CAPS):
        if ((mask >> i) & 1) == 1:
            d[i] = capsule_sdf(h, i, px, py)
    for k in range(NUM_POLYS):
        if ((mask >> (NUM_CAPS + k)) & 1) == 1:
            d[NUM_CAPS + k] = polygon_sdf(h, k, px, py)
    return d


@wp.func
def mask_within(d: vec17f, reach: float) -> int:
    """Bit i set where primitive i is within `reach` (d from prim_distances)."""
    mask = int(0)
    for i in range(NUM_PRIMS):
        if d[i] <= reach:
            mask = mask | (1 << i)
    return mask


@wp.func
def hand_bbox(h: HandPrims) -> wp.vec4:
    """(xmin, ymin, xmax, ymax) of every primitive grown by its radius; outside it R >= 0."""
    xmin = float(1.0e30)
    ymin = float(1.0e30)
    xmax = float(-1.0e30)
    ymax = float(-1.0e30)
    for i in range(NUM_CAPS):
        r = h.r[i]
        xmin = wp.min(xmin, wp.min(h.ax[i], h.bx[i]) - r)
        xmax = wp.max(xmax, wp.max(h.ax[i], h.bx[i]) + r)
        ymin = wp.min(ymin, wp.min(h.ay[i], h.by[i]) - r)
        ymax = wp.max(ymax, wp.max(h.ay[i], h.by[i]) + r)
    for j in range(NUM_POLYS * POLY_VERTS):
        r = h.pr[j // POLY_VERTS]
        xmin = wp.min(xmin, h.px[j] - r)
        xmax = wp.max(xmax, h.px[j] + r)
        ymin = wp.min(ymin, h.py[j] - r)
        ymax = wp.max(ymax, h.py[j] + r)
    return wp.vec4(xmin, ymin, xmax, ymax)


@wp.func
def load_prims(
    caps: wp.array4d(dtype=wp.float32),
    polys: wp.array4d(dtype=wp.float32),
    poly_r: wp.array3d(dtype=wp.float32),
    p: int,
    c: int,
) -> HandPrims:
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


# The same 2D hand read from a device buffer (``compact_chamfer``), with what
# every pixel would otherwise divide by computed once: capsule record (vec8)
# ax, ay, bx - ax, by - ay, 1 / |b - a|^2 (0 for a point), r, r^2, 0; polygon
# edge record (vec8) ax, ay, bx, by, 1 / |b - a|^2 (0 for a point), (bx - ax)
# / (by - ay) (0 for a horizontal edge), 0, 0, four a polygon, its rounding
# radius in ``poly_r``.  Loops over these primitives run to a bound known only
# at run time.


RECORDS = wp.constant(NUM_CAPSULES + NUM_POLYGONS * POLYGON_VERTICES + 1)


@wp.struct
class CompactPrims:
    """One row of RECORDS vec8 records a (candidate, camera), row p * num_cameras
    + c: the 15 capsules, the 8 polygon edges (polygon k's are 4k .. 4k + 3) and
    (rounding radius of polygon 0, of polygon 1, xmin, ymin, xmax, ymax of the
    hand with radii, 0, 0)."""

    recs: wp.array(dtype=vec8f)
    num_cameras: int
    num_caps: int  # 15, passed at run time so that loops over primitives stay rolled
    num_polys: int  # 2
    # the raster layouts' bitmask bands (``raster_rows``): scratch_words zeros a
    # (candidate, camera) from (p * num_cameras + c) * scratch_words on, at most
    # row_words words a row; an empty array for the other layouts
    scratch: wp.array(dtype=wp.uint32)
    scratch_words: int
    row_words: int


@wp.func
def record(prims: CompactPrims, p: int, c: int, i: int) -> vec8f:
    return prims.recs[(p * prims.num_cameras + c) * RECORDS + i]


@wp.func
def record(prims: Any, p: int, c: int, i: int) -> vec8f:
    """Record i of a shared-memory tile that holds one (candidate, camera)'s
    RECORDS records (``sweep_chamfer`` loads it once a block; p and c unused).
    Warp 1.19 has no public tile type to annotate with, so this overload takes
    whatever indexes like a tile: a bare array would be read from its first
    row on, whatever p and c say; pass a CompactPrims for the whole buffer."""
    return prims[i]


@wp.func
def caps_of(prims: CompactPrims) -> int:
    return prims.num_caps


@wp.func
def caps_of(prims: Any) -> int:
    return NUM_CAPS


@wp.func
def prims_of(prims: CompactPrims) -> int:
    """How many primitives, capsules first (a run-time bound keeps their loops rolled)."""
    return prims.num_caps + prims.num_polys


@wp.func
def prims_of(prims: Any) -> int:
    return NUM_PRIMS


@wp.func
def edge_of(prims: Any, p: int, c: int, k: int, j: int) -> vec8f:
    return record(prims, p, c, NUM_CAPS + k * POLY_VERTS + j)


@wp.func
def write_records(recs: wp.array(dtype=vec8f), row: int, h: HandPrims):
    """The RECORDS records of one (candidate, camera) from its primitives, from ``row`` on."""
    for i in range(NUM_CAPS):
        recs[row + i] = capsule_record(h.ax[i], h.ay[i], h.bx[i], h.by[i], h.r[i])
    for k in range(NUM_POLYS):
        for j in range(POLY_VERTS):
            a = k * POLY_VERTS + j
            b = k * POLY_VERTS + (j + 1) % POLY_VERTS
            recs[row + NUM_CAPS + a] = edge_record(h.px[a], h.py[a], h.px[b], h.py[b])
    box = hand_bbox(h)
    recs[row + RECORDS - 1] = vec8f(h.pr[0], h.pr[1], box[0], box[1], box[2], box[3], 0.0, 0.0)


@wp.func
def rounding_of(prims: Any, p: int, c: int, k: int) -> float:
    return record(prims, p, c, RECORDS - 1)[k]


@wp.func
def inverse_length2(ex: float, ey: float) -> float:
    """1 / |e|^2, or 0 for a zero vector (a segment that is a point)."""
    length2 = ex * ex + ey * ey
    if length2 > 0.0:
        return 1.0 / length2
    return 0.0


@wp.func
def capsule_record(ax: float, ay: float, bx: float, by: float, r: float) -> vec8f:
    return vec8f(ax, ay, bx - ax, by - ay, inverse_length2(bx - ax, by - ay), r, r * r, 0.0)


@wp.func
def edge_record(ax: float, ay: float, bx: float, by: float) -> vec8f:
    slope = float(0.0)
    if by != ay:
        slope = (bx - ax) / (by - ay)
    return vec8f(ax, ay, bx, by, inverse_length2(bx - ax, by - ay), slope, 0.0, 0.0)


@wp.func
def nearest_offset2(ax: float, ay: float, ex: float, ey: float, inv: float, px: float, py: float) -> float:
    """Squared distance of (px, py) to the segment a to a + e (inv = 1 / |e|^2, or 0)."""
    dx = px - ax
    dy = py - ay
    t = wp.clamp((dx * ex + dy * ey) * inv, 0.0, 1.0)
    fx = dx - t * ex
    fy = dy - t * ey
    return fx * fx + fy * fy


@wp.func
def capsule_distance(q: vec8f, px: float, py: float) -> float:
    """Implicit distance of capsule record q at (px, py), as ``warp_sdf.capsule_sdf``."""
    return wp.sqrt(nearest_offset2(q[0], q[1], q[2], q[3], q[4], px, py)) - q[5]


@wp.func
def edge_crosses(q: vec8f, px: float, py: float) -> int:
    """1 where edge q crosses the ray from (px, py) to +x (the reference's half-open test)."""
    # without branches: 5% more comparisons a second on an H100 (docs/benchmarks.md)
    return int((q[1] > py) != (q[3] > py)) & int(px < q[0] + (py - q[1]) * q[5])


@wp.func
def polygon_parts(prims: Any, p: int, c: int, k: int, px: float, py: float) -> wp.vec2:
    """(squared distance to polygon k's outline, 1.0 inside it by the even-odd rule, else 0.0)."""
    best2 = float(FAR)
    inside = int(0)
    for j in range(POLY_VERTS):
        q = edge_of(prims, p, c, k, j)
        best2 = wp.min(best2, nearest_offset2(q[0], q[1], q[2] - q[0], q[3] - q[1], q[4], px, py))
        inside = inside ^ edge_crosses(q, px, py)
    return wp.vec2(best2, float(inside))


@wp.func
def polygon_distance(prims: Any, p: int, c: int, k: int, px: float, py: float) -> float:
    """Implicit distance of polygon k, as ``warp_sdf.polygon_sdf``."""
    parts = polygon_parts(prims, p, c, k, px, py)
    best = wp.sqrt(parts[0])
    if parts[1] > 0.0:
        best = -best
    return best - rounding_of(prims, p, c, k)


@wp.func
def prim_covers(prims: Any, p: int, c: int, i: int, px: float, py: float) -> bool:
    """Whether primitive i has R < 0 at (px, py), R as ``prim_distance`` computes
    it: the one test for a pixel's coverage and a silhouette pixel's overlap, so
    that a pixel within rounding of the outline is rendered and overlapping, or
    neither, whichever path takes it (squared distances against r^2, without
    the square root, disagreed in the last bit there)."""
    return prim_distance(prims, p, c, i, px, py) < 0.0


@wp.func
def bit_index(low: int) -> int:
    """The index of the one set bit of ``low`` (a power of two below 2^31): the
    count of the bits below it (one population count on CUDA)."""
    return wp.bit_count(low - 1)


@wp.func
def prim_distance(prims: Any, p: int, c: int, i: int, px: float, py: float) -> float:
    """Primitive i (capsules first, then polygons) at (px, py)."""
    if i < caps_of(prims):
        return capsule_distance(record(prims, p, c, i), px, py)
    return polygon_distance(prims, p, c, i - caps_of(prims), px, py)


@wp.func
def centre_test(prims: CompactPrims, p: int, c: int, px: float, py: float, reach: float) -> wp.vec2:
    """(R at (px, py), mask of the primitives within ``reach`` there, as a float-cast int)."""
    best = float(FAR)
    mask = int(0)
    for i in range(prims.num_caps + prims.num_polys):
        d = prim_distance(prims, p, c, i, px, py)
        best = wp.min(best, d)
        if d <= reach:
            mask = mask | (1 << i)
    return wp.vec2(best, float(mask))


@wp.func
def mask_below(prims: CompactPrims, p: int, c: int, px: float, py: float, reach: float) -> int:
    mask = int(0)
    for i in range(prims.num_caps + prims.num_polys):
        if prim_distance(prims, p, c, i, px, py) <= reach:
            mask = mask | (1 << i)
    return mask


@wp.func
def masked_sdf(prims: Any, p: int, c: int, mask: int, px: float, py: float, stop_below: float) -> float:
    """R at (px, py) over the primitives in mask, returning once R < stop_below."""
    best = float(FAR)
    rest = mask
    while rest != 0:
        low = rest & (-rest)
        rest = rest ^ low
        best = wp.min(best, prim_distance(prims, p, c, bit_index(low), px, py))
        if best < stop_below:
            return best
    return best



# What the tile walk of ``block_chamfer`` asks of a hand, for both forms: a
# HandPrims by value (p and c unused) or the CompactPrims buffer at (p, c).


@wp.func
def centre_within(h: HandPrims, p: int, c: int, px: float, py: float, reach: float) -> wp.vec2:
    """(R at (px, py), mask of the primitives within ``reach`` of it, as a float)."""
    d = prim_distances(h, ALL_PRIMS, px, py)
    return wp.vec2(wp.min(d), float(mask_within(d, reach)))


@wp.func
def centre_within(h: CompactPrims, p: int, c: int, px: float, py: float, reach: float) -> wp.vec2:
    return centre_test(h, p, c, px, py, reach)


@wp.func
def centre_nearest(h: HandPrims, p: int, c: int, px: float, py: float, slack: float) -> wp.vec2:
    """(R at (px, py), mask of the primitives within R + ``slack`` there, as a float)."""
    d = prim_distances(h, ALL_PRIMS, px, py)
    centre = wp.min(d)
    return wp.vec2(centre, float(mask_within(d, centre + slack)))


@wp.func
def centre_nearest(h: CompactPrims, p: int, c: int, px: float, py: float, slack: float) -> wp.vec2:
    centre = centre_test(h, p, c, px, py, -FAR)[0]
    return wp.vec2(centre, float(mask_below(h, p, c, px, py, centre + slack)))


@wp.func
def sdf_in(h: HandPrims, p: int, c: int, mask: int, px: float, py: float, stop_below: float) -> float:
    """R at (px, py) over the primitives in mask, returning once R < stop_below."""
    return hand_sdf(h, mask, px, py, stop_below)


@wp.func
def sdf_in(h: CompactPrims, p: int, c: int, mask: int, px: float, py: float, stop_below: float) -> float:
    return masked_sdf(h, p, c, mask, px, py, stop_below)


@wp.func
def box_of(h: HandPrims, p: int, c: int) -> wp.vec4:
    """(xmin, ymin, xmax, ymax) of the hand, radii included."""
    return hand_bbox(h)


@wp.func
def box_of(h: Any, p: int, c: int) -> wp.vec4:
    """The box of the records: the CompactPrims buffer at (p, c), or a shared tile of them."""
    q = record(h, p, c, RECORDS - 1)
    return wp.vec4(q[2], q[3], q[4], q[5])
