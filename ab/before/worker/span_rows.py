"""The rendered half of the chamfer by rows ("sweep-spans" layout).

The rendered half needs, over the pixels the hand covers, their count and the
sum of the camera distance D.  A row of pixels meets each primitive in at
most a few runs: a capsule (convex) in one, a rounded polygon in the runs of
its interior by the even-odd rule (the crossings of its edges with the row,
two or four, in order) together with one run for each edge grown by the
rounding radius (R_poly < 0 exactly where a pixel is inside the polygon or
within the radius of its outline).  The union of a row's runs, sorted and
merged, gives the row's rendered pixels, and the summed-area table gives
their sum of D, four terms a run: no pixel is visited.

The runs are exact for the per-pixel test of the other sweep layouts
(``warp_sdf.prim_covers``, R < 0; the polygon's R is -d - r inside, d - r
outside, d the distance to its outline): a capsule's (or grown edge's) run comes from the
closed form of its chord on the row with a slightly larger radius, then
each end moves in to where the pixel test itself holds (a step at most, as
a rule); the interior runs use the
crossing test's own expression, whose sign at a whole pixel is its
``ceil``.  A lane takes a row at a time.
"""
from __future__ import annotations

from typing import Any

import warp as wp

from .block_chamfer import tile_box_sum
from .frame_tables import FrameTables
from .warp_sdf import FAR, NUM_POLYS, POLY_VERTS, caps_of, edge_of, nearest_offset2, record, rounding_of

# at most 15 capsule runs, two interior and four edge runs for each of two polygons
MAX_RUNS = 32
run_list = wp.types.vector(length=MAX_RUNS, dtype=wp.int32)
crossings = wp.types.vector(length=POLY_VERTS, dtype=wp.float32)
# how much larger a radius the closed form of a run takes (pixels): far above
# its float32 rounding, so the pixel test alone decides a run's ends
SLACK = wp.constant(1.0e-2)


@wp.func
def covers_at(ax: float, ay: float, ex: float, ey: float, inv: float, r: float, x: int, y: float) -> bool:
    """The per-pixel test of a capsule (or grown edge): its R below 0, computed as
    ``warp_sdf.capsule_distance`` (and a polygon's outside its outline) does."""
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
def sorted_runs(starts: run_list, n: int) -> run_list:
    """The order of the first n runs by their first pixel (insertion sort of
    their indices; a dozen runs a row at most, most rows a few)."""
    order = run_list()
    for i in range(n):
        j = i
        while j > 0 and starts[order[j - 1]] > starts[i]:
            order[j] = order[j - 1]
            j -= 1
        order[j] = i
    return order


@wp.func
def row_sums(prims: Any, p: int, c: int, frame: FrameTables, y: int, x0: int, x1: int) -> wp.vec2d:
    """(sum of D, count) over the pixels of row y in [x0, x1] that the hand covers."""
    starts = run_list()
    ends = run_list()
    n = int(0)
    py = float(y)
    for i in range(caps_of(prims)):
        q = record(prims, p, c, i)
        # rows beyond the capsule's vertical reach skip the closed form
        if wp.abs(py - (q[1] + 0.5 * q[3])) < 0.5 * wp.abs(q[3]) + q[5] + SLACK:
            run = capsule_run(q[0], q[1], q[2], q[3], q[4], q[5], py, x0, x1)
            starts[n] = run[0]
            ends[n] = run[1]
            n += int(run[0] <= run[1])
    for k in range(NUM_POLYS):
        r = rounding_of(prims, p, c, k)
        xs = crossings()
        m = int(0)
        for j in range(POLY_VERTS):
            q = edge_of(prims, p, c, k, j)
            # the crossing test of ``warp_sdf.edge_crosses``, its x in order (two or four of them)
            if (q[1] > py) != (q[3] > py):
                x = q[0] + (py - q[1]) * q[5]
                t = m
                while t > 0 and xs[t - 1] > x:
                    xs[t] = xs[t - 1]
                    t -= 1
                xs[t] = x
                m += 1
            if r > 0.0 and wp.abs(py - 0.5 * (q[1] + q[3])) < 0.5 * wp.abs(q[3] - q[1]) + r + SLACK:
                run = capsule_run(q[0], q[1], q[2] - q[0], q[3] - q[1], q[4], r, py, x0, x1)
                starts[n] = run[0]
                ends[n] = run[1]
                n += int(run[0] <= run[1])
        # inside by the even-odd rule: a pixel at or past an odd crossing and before the next
        for h in range(0, m - 1, 2):
            first = int(wp.clamp(wp.ceil(xs[h]), float(x0), float(x1) + 1.0))
            last = int(wp.clamp(wp.ceil(xs[h + 1]) - 1.0, float(x0) - 1.0, float(x1)))
            starts[n] = first
            ends[n] = last
            n += int(first <= last)
    order = sorted_runs(starts, n)
    total = wp.float64(0.0)
    count = int(0)
    if n > 0:
        s = starts[order[0]]
        e = ends[order[0]]
        for j in range(1, n):
            i = order[j]
            if starts[i] > e + 1:
                total += tile_box_sum(frame.sat, c, s, y, e, y)
                count += e - s + 1
                s = starts[i]
                e = ends[i]
            else:
                e = wp.max(e, ends[i])
        total += tile_box_sum(frame.sat, c, s, y, e, y)
        count += e - s + 1
    return wp.vec2d(total, wp.float64(count))


@wp.func
def span_sums(prims: Any, p: int, c: int, lane: int, lanes: int, frame: FrameTables, box: wp.vec4i) -> wp.vec4d:
    """This lane's (rendered sum, rendered count, 0, 0): every ``lanes``-th row
    of the hand's pixel box (x0, y0, x1, y1) from row y0 + ``lane`` on."""
    acc = wp.vec4d()
    for y in range(box[1] + lane, box[3] + 1, lanes):
        row = row_sums(prims, p, c, frame, y, box[0], box[2])
        acc[0] += row[0]
        acc[1] += row[1]
    return acc
