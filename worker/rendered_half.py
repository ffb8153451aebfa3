"""The raster's rendered half alone (the "-split" layouts' first launch, ``split_halves``).

A module of its own for its own register cap: compiled alone at the sweep's
64 registers the raster's band walk spills (ptxas for sm_90: 220 bytes of
spill stores), at 96 it spills nothing (``deploy/gpu/registers.py
worker.rendered_half``), while the camera halves, in their own modules, stay
at 64 registers without a spill and so keep 32 one-warp blocks on a
multiprocessor.
``PHALANX_RENDERED_REGISTERS`` sets the cap for a GPU session's A/B (default
64, as the other sweep modules; ``PHALANX_MAX_REGISTERS`` still overrides
every module).  Read once, when the module is imported.
"""
from __future__ import annotations

import os

import warp as wp

from .block_chamfer import block_total, cuda_module_options, store_half
from .frame_tables import FrameTables
from .lanes import block_lanes
from .raster_rows import raster_half
from .sweep_chamfer import shared_records, walk_box
from .warp_sdf import CompactPrims

RENDERED_REGISTERS = int(os.environ.get("PHALANX_RENDERED_REGISTERS", "64"))

# the sweep's options (docs/benchmarks.md): fast math, short unrolls
wp.set_module_options({"enable_backward": False, "max_unroll": 4,
                       **cuda_module_options(RENDERED_REGISTERS, fast_math=True)})


@wp.kernel
def raster_rendered_kernel(prims: CompactPrims, frame: FrameTables, sums: wp.array4d(dtype=wp.float64)):
    """The raster's rendered half into sums[c, p, 0, 0:2]."""
    p, c, lane = wp.tid()
    recs = shared_records(prims, p, c)
    total = block_total(raster_half(recs, p, c, block_lanes(lane), frame, walk_box(recs, p, c, frame, 1), prims))
    if lane == 0:
        store_half(sums, c, p, 0, total)
