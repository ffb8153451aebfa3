"""The raster layouts' two halves in launches of their own (the "-split" layouts).

Compiled into one kernel, the halves share one register allocation, made for
the raster's band walk (``raster_rows``), and the camera half's loops reload
what it spilled: at 128 px ncu counted 25.5 M local-memory requests in the
patches' camera half alone (L2 80% busy), five times the tiles' walk.  Each
half compiled alone fits 64 registers without a spill for the camera side
(ptxas for sm_90 through ``deploy/gpu/registers.py``: 32 bytes of stack, no
spill stores, for the patches' walk and for ``sweep-raster-sil``'s tile walk
alike).  Here the rendered half (the raster's) and a layout's camera half
each write their two sums of a (C, P, 1, 4) buffer, and
``block_chamfer.sums_finish_kernel`` turns them into the distance; a metric
that needs one half launches that one only (the other's sums stay zero).
"""
from __future__ import annotations

import warp as wp

from .block_chamfer import METRIC_HALF_CAMERA, METRIC_HALF_RENDERED, block_total, cuda_module_options, \
    sums_finish_kernel
from .frame_tables import FrameTables
from .lanes import block_lanes
from .raster_rows import raster_half
from .sweep_chamfer import LISTS, RASTER, no_centres, shared_records, sweep_sums, walk_box
from .warp_sdf import CompactPrims

# the sweep's options (docs/benchmarks.md): 64 registers, fast math, short unrolls
wp.set_module_options({"enable_backward": False, "max_unroll": 4, **cuda_module_options(64, fast_math=True)})


@wp.kernel
def raster_rendered_kernel(prims: CompactPrims, frame: FrameTables, sums: wp.array4d(dtype=wp.float64)):
    """The raster's rendered half into sums[c, p, 0, 0:2]."""
    p, c, lane = wp.tid()
    recs = shared_records(prims, p, c)
    total = block_total(raster_half(recs, p, c, block_lanes(lane), frame, walk_box(recs, p, c, frame, 1), prims))
    if lane == 0:
        sums[c, p, 0, 0] = total[0]
        sums[c, p, 0, 1] = total[1]


@wp.kernel
def sil_camera_kernel(prims: CompactPrims, frame: FrameTables, sums: wp.array4d(dtype=wp.float64)):
    """``sweep-raster-sil``'s camera half (the silhouette's tiles, their pixels
    from the lists) into sums[c, p, 0, 2:4]: the sweep's walk with the metric
    fixed at compile time, so that the raster's code is not in it."""
    p, c, lane = wp.tid()
    total = block_total(sweep_sums(shared_records(prims, p, c), p, c, block_lanes(lane), frame,
                                   wp.static(int(METRIC_HALF_CAMERA)), 0, 1, wp.static(int(RASTER) | int(LISTS)),
                                   no_centres(), prims))
    if lane == 0:
        sums[c, p, 0, 2] = total[2]
        sums[c, p, 0, 3] = total[3]


def launch_halves(camera_kernel, prims: CompactPrims, frame: FrameTables, metric: int, weights: tuple[float, float],
                  empty_penalty: float, sums, out, block_dim: int, device) -> None:
    """The halves a metric needs as launches of their own (the raster's rendered
    half, ``camera_kernel``'s camera half), then the finish."""
    dim = (out.shape[1], out.shape[0])
    if metric != int(METRIC_HALF_CAMERA):
        wp.launch_tiled(raster_rendered_kernel, dim=dim, inputs=[prims, frame], outputs=[sums],
                        block_dim=block_dim, device=device)
    if metric != int(METRIC_HALF_RENDERED):
        wp.launch_tiled(camera_kernel, dim=dim, inputs=[prims, frame], outputs=[sums], block_dim=block_dim,
                        device=device)
    wp.launch(sums_finish_kernel, dim=dim, inputs=[sums, frame, metric, weights[0], weights[1], empty_penalty],
              outputs=[out], device=device)
