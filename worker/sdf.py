"""The 2D hand of one (candidate, camera) on the device, and its implicit distance R.

``HandPrims`` holds the 15 capsules and 2 rounded polygons of
``common.render`` (same layout, pixel coordinates, float32) by value: what the
forward kinematics (``kinematics.pose_prims``) produces.  ``CompactPrims`` is
the batch's buffer of records made from them once a (candidate, camera)
(``write_records``), which the chamfer kernels read; the distance functions
below mirror ``common.render`` term for term (the reference computes in
float64, these in float32).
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

vec15f = wp.types.vector(length=NUM_CAPSULES, dtype=wp.float32)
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




# The same 2D hand as a device buffer of records, with what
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
    # the bitmask bands of the rendered half (``raster``): scratch_words zeros a
    # (candidate, camera) from (p * num_cameras + c) * scratch_words on, at most
    # row_words words a row
    scratch: wp.array(dtype=wp.uint32)
    scratch_words: int
    row_words: int
    # each (candidate, camera)'s forearm as a capsule record, row p * num_cameras
    # + c (``common.wrist.forearm_capsules``), read where forearm_on is 1 (the
    # camera half: the CPU kernel tests forearm_on, the CUDA kernels are built
    # with or without the test, ``chamfer_cuda.camera_walks``; ChamferSettings.forearm)
    forearm: wp.array(dtype=vec8f)
    forearm_on: int


@wp.func
def record(prims: CompactPrims, p: int, c: int, i: int) -> vec8f:
    return prims.recs[(p * prims.num_cameras + c) * RECORDS + i]


@wp.func
def record(prims: Any, p: int, c: int, i: int) -> vec8f:
    """Record i of a shared-memory tile that holds one (candidate, camera)'s
    RECORDS records (``chamfer_cuda.shared_records`` loads it once a block; p and c unused).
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
    """Implicit distance of capsule record q at (px, py), as ``common.render`` computes a capsule's."""
    return wp.sqrt(nearest_offset2(q[0], q[1], q[2], q[3], q[4], px, py)) - q[5]


@wp.func
def forearm_covers(prims: CompactPrims, p: int, c: int, px: float, py: float) -> bool:
    """Whether the forearm of (p, c) (its record in ``prims.forearm``, a
    capsule's layout) covers (px, py), as ``common.render.forearm_covers``
    tests it: within r of the segment and not before its start a, so that the
    forearm ends flat across the arm where it starts instead of reaching a
    radius back into the palm."""
    q = prims.forearm[p * prims.num_cameras + c]
    dx = px - q[0]
    dy = py - q[1]
    s = (dx * q[2] + dy * q[3]) * q[4]
    if s < 0.0:
        return False
    t = wp.min(s, 1.0)
    fx = dx - t * q[2]
    fy = dy - t * q[3]
    return wp.sqrt(fx * fx + fy * fy) - q[5] < 0.0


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
    """Implicit distance of polygon k, as ``common.render`` computes a rounded polygon's."""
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


@wp.func
def box_of(h: Any, p: int, c: int) -> wp.vec4:
    """(xmin, ymin, xmax, ymax) of the hand, radii included, from its records:
    the CompactPrims buffer at (p, c), or a shared tile of them."""
    q = record(h, p, c, RECORDS - 1)
    return wp.vec4(q[2], q[3], q[4], q[5])
