"""The camera distance transform and its summed-area table on the device.

``frame_tables.SilhouetteFrame(on_device=True)`` (the default on CUDA) runs
these, so that the host sends only the silhouettes and their tile lists; on
Warp's CPU device the host's scipy and OpenCV are faster and nothing here is
compiled.  Exact, like the host's scipy transform: per column the distance to
the nearest silhouette pixel, then per pixel the minimum over its row of dx^2
+ column distance^2, the square root taken in float64 and rounded once to
float32.
"""
from __future__ import annotations

import warp as wp

# forward-only kernels: no adjoint code to generate and compile
wp.set_module_options({"enable_backward": False})


@wp.kernel
def column_distance_kernel(sils: wp.array3d(dtype=wp.uint8), far: int, col: wp.array3d(dtype=wp.int32)):
    """col[c, y, x]: rows to the nearest silhouette pixel of column x (``far`` if none)."""
    c, x = wp.tid()
    height = sils.shape[1]
    d = far
    for y in range(height):
        if sils[c, y, x] != wp.uint8(0):
            d = 0
        elif d < far:
            d += 1
        col[c, y, x] = d
    d = far
    for k in range(height):
        y = height - 1 - k
        if sils[c, y, x] != wp.uint8(0):
            d = 0
        elif d < far:
            d += 1
        col[c, y, x] = wp.min(col[c, y, x], d)


@wp.kernel
def row_distance_kernel(col: wp.array3d(dtype=wp.int32), counts: wp.array(dtype=wp.int32), penalty: float,
                        dist: wp.array3d(dtype=wp.float32)):
    c, y, x = wp.tid()
    if counts[c] == 0:
        dist[c, y, x] = penalty
        return
    # int32 holds every squared distance here: far^2 + W^2 < 2^31 up to 16384 x 16384
    best = int(-1)
    for q in range(col.shape[2]):
        g = col[c, y, q]
        dx = x - q
        d2 = dx * dx + g * g
        if best < 0 or d2 < best:
            best = d2
    dist[c, y, x] = wp.float32(wp.sqrt(wp.float64(best)))


@wp.kernel
def sat_rows_kernel(dist: wp.array3d(dtype=wp.float32), sat: wp.array3d(dtype=wp.float64)):
    """sat[c, y + 1, x + 1] = sum of dist[c, y, :x + 1] (the row pass)."""
    c, y = wp.tid()
    acc = wp.float64(0.0)
    sat[c, y + 1, 0] = wp.float64(0.0)
    for x in range(dist.shape[2]):
        acc += wp.float64(dist[c, y, x])
        sat[c, y + 1, x + 1] = acc


@wp.kernel
def sat_columns_kernel(sat: wp.array3d(dtype=wp.float64)):
    """Accumulate the row sums down each column: sat[c, y, x] = sum of dist[c, :y, :x]."""
    c, x = wp.tid()
    sat[c, 0, x] = wp.float64(0.0)
    acc = wp.float64(0.0)
    for y in range(1, sat.shape[1]):
        acc += sat[c, y, x]
        sat[c, y, x] = acc
