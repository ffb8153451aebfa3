"""The compact records' polygons (``worker.warp_sdf``, the buffer of the sweep
and compact layouts): written by ``write_records``, read by the distance and
coverage functions, they give the reference's implicit distance and coverage
at every point, for convex polygons of either turn and for the shapes a
projected palm can take besides: non-convex, self-crossing, edge on, a
repeated vertex."""
from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from common.render import NUM_CAPSULES, _polygon_signed_distance
from worker.warp_sdf import (
    FAR,
    RECORDS,
    CompactPrims,
    load_prims,
    masked_sdf,
    polygon_distance,
    prim_covers,
    vec8f,
    write_records,
)

POLY_BITS = ((1 << 1) - 1) << NUM_CAPSULES  # polygon 0 only


@wp.kernel
def records_kernel(caps: wp.array4d(dtype=wp.float32), polys: wp.array4d(dtype=wp.float32),
                   poly_r: wp.array3d(dtype=wp.float32), recs: wp.array(dtype=vec8f)):
    write_records(recs, 0, load_prims(caps, polys, poly_r, 0, 0))


@wp.kernel
def probe_kernel(prims: CompactPrims, points: wp.array(dtype=wp.vec2), out: wp.array2d(dtype=float)):
    t = wp.tid()
    x = points[t][0]
    y = points[t][1]
    out[t, 0] = polygon_distance(prims, 0, 0, 0, x, y)
    out[t, 1] = masked_sdf(prims, 0, 0, POLY_BITS, x, y, -FAR)
    out[t, 2] = float(int(prim_covers(prims, 0, 0, NUM_CAPSULES, x, y)))


def probe(vertices: np.ndarray, r: float, points: np.ndarray) -> np.ndarray:
    caps = np.zeros((1, 1, 15, 5), np.float32)
    polys = np.zeros((1, 1, 8, 2), np.float32)
    polys[0, 0, :4] = vertices
    polys[0, 0, 4:] = vertices + 100.0  # polygon 1, far away and never asked
    poly_r = np.array([[[r, 0.5]]], np.float32)
    prims = CompactPrims()
    prims.recs = wp.zeros(int(RECORDS), dtype=vec8f, device="cpu")
    prims.num_cameras, prims.num_caps, prims.num_polys = 1, 15, 2
    wp.launch(records_kernel, dim=1, inputs=[wp.array(caps, device="cpu"), wp.array(polys, device="cpu"),
                                             wp.array(poly_r, device="cpu"), prims.recs], device="cpu")
    out = wp.zeros((len(points), 3), dtype=float, device="cpu")
    wp.launch(probe_kernel, dim=len(points), inputs=[prims, wp.array(points, dtype=wp.vec2, device="cpu"), out],
              device="cpu")
    return out.numpy()


SHAPES = {
    "convex, one turn": ([[2.0, 1.0], [9.5, 2.0], [8.0, 8.5], [1.5, 7.0]], 1.0),
    "convex, the other turn": ([[1.5, 7.0], [8.0, 8.5], [9.5, 2.0], [2.0, 1.0]], 1.0),
    "thin, unrounded": ([[1.0, 4.0], [9.0, 4.2], [9.0, 4.6], [1.0, 4.5]], 0.0),
    "concave dart": ([[1.0, 1.0], [9.0, 5.0], [1.0, 9.0], [4.0, 5.0]], 0.5),
    "self-crossing": ([[1.0, 1.0], [9.0, 9.0], [9.0, 1.0], [1.0, 9.0]], 0.5),
    "edge on": ([[1.0, 1.0], [5.0, 5.0], [9.0, 9.0], [3.0, 3.0]], 1.5),
    "a repeated vertex": ([[1.0, 1.0], [9.0, 2.0], [9.0, 2.0], [2.0, 8.0]], 0.75),
}


@pytest.mark.parametrize("name", list(SHAPES))
def test_polygon_records_equal_the_reference_everywhere(name: str) -> None:
    vertices, r = SHAPES[name]
    vertices = np.array(vertices, np.float32)
    rng = np.random.default_rng(3)
    # a grid through and around the polygon, points on its vertices and edges
    # (where rounding decides), and random points
    gx, gy = np.meshgrid(np.linspace(-2.0, 12.0, 57), np.linspace(-2.0, 12.0, 57))
    t = rng.random((200, 1))
    on_edges = np.concatenate([vertices[i] + t * (vertices[(i + 1) % 4] - vertices[i]) for i in range(4)])
    points = np.concatenate([np.c_[gx.ravel(), gy.ravel()], vertices, on_edges,
                             rng.uniform(-3.0, 13.0, (2000, 2))]).astype(np.float32)
    expected = _polygon_signed_distance(points[:, 0].astype(np.float64), points[:, 1].astype(np.float64),
                                        vertices.astype(np.float64)) - r
    got = probe(vertices, r, points)
    np.testing.assert_allclose(got[:, 0], expected, atol=2e-5 * 12)
    np.testing.assert_allclose(got[:, 1], expected, atol=2e-5 * 12)
    # coverage where the reference is not within rounding of zero
    clear = np.abs(expected) > 1e-4
    np.testing.assert_array_equal(got[clear, 2] == 1.0, expected[clear] < 0.0)
