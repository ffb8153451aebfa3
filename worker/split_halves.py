"""The raster layouts' two halves in launches of their own (the "-split" layouts).

Compiled into one kernel, the halves share one register allocation, made for
the raster's band walk (``raster_rows``), and the camera half's loops reload
what it spilled: at 128 px ncu counted 25.5 M local-memory requests in the
patches' camera half alone (L2 80% busy), five times the tiles' walk.  Each
half compiled alone fits 64 registers without a spill for the camera side
(ptxas for sm_90 through ``deploy/gpu/registers.py``: 32 bytes of stack, no
spill stores, for the patches' walk and for ``sweep-raster-sil``'s tile walk
alike).  Here the rendered half (the raster's, ``rendered_half``: a module of
its own for its own register cap) and a layout's camera half
each write their two sums of a (C, P, 1, 4) buffer (``store_half``), and
``block_chamfer.launch_halves`` launches the halves a metric needs and the
finish that turns them into the distance.
"""
from __future__ import annotations

import warp as wp

from .block_chamfer import METRIC_HALF_CAMERA, block_total, cuda_module_options, launch_halves, store_half
from .frame_tables import FrameTables
from .lanes import block_lanes
from .rendered_half import raster_rendered_kernel
from .sweep_chamfer import LISTS, RASTER, no_centres, shared_records, sweep_sums
from .warp_sdf import CompactPrims

# the sweep's options (docs/benchmarks.md): 64 registers, fast math, short unrolls
wp.set_module_options({"enable_backward": False, "max_unroll": 4, **cuda_module_options(64, fast_math=True)})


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
        store_half(sums, c, p, 2, total)


def launch_raster_halves(camera_kernel, prims: CompactPrims, frame: FrameTables, metric: int,
                         weights: tuple[float, float], empty_penalty: float, sums, out, block_dim: int, device) -> None:
    """The raster's rendered half and ``camera_kernel``'s camera half, each a
    launch of its own (``block_chamfer.launch_halves``), then the finish."""
    launch_halves((raster_rendered_kernel, [prims, frame]), (camera_kernel, [prims, frame]), frame, metric, weights,
                  empty_penalty, sums, out, block_dim, device)
