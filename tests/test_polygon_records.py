"""The records' polygons (``worker.sdf``, the buffer the chamfer kernels
read): written by ``write_records`` and read by the distance and
coverage functions, from the device buffer or from a block's shared-memory tile
of them, they give the reference's implicit distance and coverage at every
point, for convex polygons of either turn and for the shapes a projected palm
can take besides: non-convex, self-crossing, edge on, a repeated vertex."""
from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import warp as wp

from common.render import NUM_CAPSULES, _polygon_signed_distance
from test_pixel_bounds import load_prims
from worker.sdf import FAR, RECORDS, CompactPrims, box_of, masked_sdf, polygon_distance, prim_covers, vec8f, write_records

DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() > 0 else [])
# the tests' kernels run forward only: no adjoints to compile
wp.set_module_options({"enable_backward": False})


@wp.kernel
def records_kernel(caps: wp.array4d(dtype=wp.float32), polys: wp.array4d(dtype=wp.float32),
                   poly_r: wp.array3d(dtype=wp.float32), recs: wp.array(dtype=vec8f)):
    write_records(recs, 0, load_prims(caps, polys, poly_r, 0, 0))


@wp.func
def probe_point(prims: Any, k: int, x: float, y: float) -> wp.vec4:
    """(polygon k's distance, R over polygon k alone, coverage, the box's xmin)."""
    return wp.vec4(polygon_distance(prims, 0, 0, k, x, y),
                   masked_sdf(prims, 0, 0, 1 << (NUM_CAPSULES + k), x, y, -FAR),
                   float(int(prim_covers(prims, 0, 0, NUM_CAPSULES + k, x, y))),
                   box_of(prims, 0, 0)[0])


@wp.kernel
def buffer_probe_kernel(prims: CompactPrims, k: int, points: wp.array(dtype=wp.vec2), out: wp.array(dtype=wp.vec4)):
    t = wp.tid()
    out[t] = probe_point(prims, k, points[t][0], points[t][1])


# a module of its own: its blocks of 8 compile it alone, not the file's other kernels again
@wp.kernel(module="unique", module_options={"enable_backward": False})
def tile_probe_kernel(prims: CompactPrims, k: int, points: wp.array(dtype=wp.vec2), out: wp.array(dtype=wp.vec4)):
    t, lane = wp.tid()
    # every lane loads, as in the CUDA kernels; one lane answers
    recs = wp.tile_load(prims.recs, shape=RECORDS, offset=0, storage="shared")
    if lane == 0:
        out[t] = probe_point(recs, k, points[t][0], points[t][1])


def lone_polygon(vertices: np.ndarray, r: float, k: int, device: str) -> CompactPrims:
    """The records of a hand whose polygon k is the one given, everything else far away."""
    caps = np.tile(np.array([100.0, 100.0, 101.0, 100.0, 0.5], np.float32), (1, 1, 15, 1))  # far away too
    polys = np.full((1, 1, 8, 2), 100.0, np.float32)
    polys[0, 0, 4 * k:4 * k + 4] = vertices
    polys[0, 0, 4 * (1 - k):4 * (1 - k) + 4] += np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    poly_r = np.full((1, 1, 2), 0.5, np.float32)
    poly_r[0, 0, k] = r
    prims = CompactPrims()
    prims.recs = wp.zeros(int(RECORDS), dtype=vec8f, device=device)
    prims.num_cameras, prims.num_caps, prims.num_polys = 1, 15, 2
    wp.launch(records_kernel, dim=1, inputs=[wp.array(caps, device=device), wp.array(polys, device=device),
                                             wp.array(poly_r, device=device), prims.recs], device=device)
    return prims


def probe(vertices: np.ndarray, r: float, k: int, points: np.ndarray, device: str) -> tuple[np.ndarray, np.ndarray]:
    """Polygon k of a hand whose other polygon lies far away: the probe's rows
    from the buffer and from a shared tile."""
    prims = lone_polygon(vertices, r, k, device)
    pts = wp.array(points, dtype=wp.vec2, device=device)
    buffered = wp.zeros(len(points), dtype=wp.vec4, device=device)
    wp.launch(buffer_probe_kernel, dim=len(points), inputs=[prims, k, pts, buffered], device=device)
    tiled = wp.zeros(len(points), dtype=wp.vec4, device=device)
    saved = wp.config.enable_cpu_blocks
    wp.config.enable_cpu_blocks = True
    try:
        wp.launch_tiled(tile_probe_kernel, dim=[len(points)], inputs=[prims, k, pts, tiled], block_dim=8, device=device)
    finally:
        wp.config.enable_cpu_blocks = saved
    return buffered.numpy(), tiled.numpy()


SHAPES = {
    "convex, one turn": ([[2.0, 1.0], [9.5, 2.0], [8.0, 8.5], [1.5, 7.0]], 1.0),
    "convex, the other turn": ([[1.5, 7.0], [8.0, 8.5], [9.5, 2.0], [2.0, 1.0]], 1.0),
    "thin, unrounded": ([[1.0, 4.0], [9.0, 4.2], [9.0, 4.6], [1.0, 4.5]], 0.0),
    "concave dart": ([[1.0, 1.0], [9.0, 5.0], [1.0, 9.0], [4.0, 5.0]], 0.5),
    "self-crossing": ([[1.0, 1.0], [9.0, 9.0], [9.0, 1.0], [1.0, 9.0]], 0.5),
    "edge on": ([[1.0, 1.0], [5.0, 5.0], [9.0, 9.0], [3.0, 3.0]], 1.5),
    "a repeated vertex": ([[1.0, 1.0], [9.0, 2.0], [9.0, 2.0], [2.0, 8.0]], 0.75),
}


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("k", [0, 1])
@pytest.mark.parametrize("name", list(SHAPES))
def test_polygon_records_equal_the_reference_everywhere(name: str, k: int, device: str) -> None:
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
    clear = np.abs(expected) > 1e-4  # coverage where the reference is not within rounding of zero
    buffered, tiled = probe(vertices, r, k, points, device)
    for got in (buffered, tiled):
        np.testing.assert_allclose(got[:, 0], expected, atol=2e-5 * 12)
        np.testing.assert_allclose(got[:, 1], expected, atol=2e-5 * 12)
        np.testing.assert_array_equal(got[clear, 2] == 1.0, expected[clear] < 0.0)
        # the hand's box: the smallest x of every primitive grown by its radius
        np.testing.assert_allclose(got[:, 3], min(vertices[:, 0].min() - r, 100.0 - 0.5), rtol=1e-6)
    np.testing.assert_array_equal(tiled, buffered)
