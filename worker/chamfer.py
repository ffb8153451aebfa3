"""The chamfer kernels' shell: one (candidate, camera) a block, its distance from the block's four sums.

Every chamfer kernel has the same parameters and the same end: a walk
(``chamfer_cuda``, ``chamfer_cpu``) gives each lane of the block its part of
(rendered sum, rendered count, camera sum, overlap count) over the pixels of
one (candidate, camera), the block adds them (``block_total``) and lane 0
turns them into the distance (``finish_distance``).  ``chamfer_kernel``
writes that shell once for any walk, with the walk's compile options: each
kernel is a module of its own (``module="unique"``), so a device compiles only
the kernel it launches, with the options its ``KernelConfig`` names.

On Warp's CPU device a block is one thread (``lanes.SerialLane``): the kernel
is then free of tile operations.  On x86-64 Warp keeps the CPU's emulated
shared memory behind one static pointer a module, so host threads launching
a tile kernel at once use each other's (even dead) stack memory for their
reductions (a crash seen in testing); a block of one thread needs no
reduction, so the serial kernel is as safe to launch from several threads
(``LocalEvaluator`` does) as any Warp CPU kernel.

A thread's partial sums are float64; counts stay exact far beyond any image size.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import warp as wp

from common.render import METRICS

from .frame_tables import FrameTables
from .lanes import block_lanes, serial_lane
from .sdf import RECORDS, CompactPrims

METRIC_HALF_RENDERED = wp.constant(METRICS.index("half_rendered"))
METRIC_HALF_CAMERA = wp.constant(METRICS.index("half_camera"))
METRIC_SSD = wp.constant(METRICS.index("ssd"))


@wp.func
def finish_distance(
    sums: wp.vec4d, frame: FrameTables, c: int, metric: int, w1: float, w2: float, empty_penalty: float
) -> float:
    """The chamfer (or SSD) of one (candidate, camera) from its block's sums."""
    rendered_count = sums[1]
    n_sil = wp.float64(frame.sil_count[c])
    term_rendered = wp.float64(empty_penalty)
    if rendered_count > wp.float64(0.0):
        term_rendered = sums[0] / rendered_count
    term_camera = wp.float64(0.0)
    if n_sil > wp.float64(0.0):
        term_camera = sums[2] / n_sil
    result = wp.float64(0.0)
    if metric == METRIC_SSD:
        # |rendered XOR sil| = |rendered| + |sil| - 2 |rendered AND sil|
        result = rendered_count + n_sil - wp.float64(2.0) * sums[3]
    elif metric == METRIC_HALF_RENDERED:
        result = wp.float64(w1) * term_rendered
    elif metric == METRIC_HALF_CAMERA:
        result = wp.float64(w2) * term_camera
    else:
        result = wp.float64(w1) * term_rendered + wp.float64(w2) * term_camera
    return wp.float32(result)


@wp.func
def block_total(part: wp.vec4d) -> wp.vec4d:
    """The sum over the block of every lane's part; every lane of the block must call it."""
    return wp.tile_extract(wp.tile_sum(wp.tile(part, preserve_type=True)), 0)


@wp.func
def shared_records(prims: CompactPrims, p: int, c: int):
    """(p, c)'s records in a shared-memory tile, loaded by the whole block: a
    walk reads a record for every primitive of every pixel it tests, and a
    shared-memory read at a fixed offset costs one instruction where a global
    one took the 64-bit address arithmetic of a Warp array."""
    return wp.tile_load(prims.recs, shape=RECORDS, offset=(p * prims.num_cameras + c) * RECORDS, storage="shared")


@dataclass(frozen=True)
class SharedTile:
    """The shared tile a block walk takes besides its records: ``shape`` values
    of ``dtype``, each ``fill`` (None: zeros)."""

    shape: int
    dtype: Any
    fill: Any = None


def chamfer_kernel(walk, name: str, tile: SharedTile | None, module_options: dict, max_registers: int | None = None):
    """The kernel of ``walk``, a ``wp.func`` (records, p, c, lanes, frame,
    metric, prims, tile) -> this lane's four sums, in a module of its own
    compiled with ``module_options`` (and at most ``max_registers`` registers
    a thread on CUDA; None: the compiler's choice).

    ``tile`` given: a block walk, launched with ``wp.launch_tiled``: the
    block's lanes (``lanes.BlockLanes``) walk together, over the records in
    shared memory (``shared_records``) and ``tile``, made here.  None: a
    thread a (candidate, camera) (``lanes.SerialLane``) over the records in
    the batch's buffer, launched over (P, C, 1) so that both take the same
    ``wp.tid()``.  The tile is made in the kernel's body and the walk called
    from it directly: either through a function of its own changed the patch
    kernel's code (sm_90 SASS: 3864 and 3784 instructions against 3800)."""
    blocks = tile is not None
    zeros = blocks and tile.fill is None
    shape, dtype, fill = (tile.shape, tile.dtype, tile.fill) if blocks else (1, int, None)

    @wp.kernel(name=name, module="unique", module_options=module_options, cuda_max_registers=max_registers)
    def kernel(
        prims: CompactPrims,
        frame: FrameTables,
        metric: int,
        w1: float,
        w2: float,
        empty_penalty: float,
        out: wp.array2d(dtype=wp.float32),
    ):
        p, c, lane = wp.tid()
        if wp.static(zeros):
            shared = wp.tile_zeros(shape=shape, dtype=dtype, storage="shared")
            sums = block_total(walk(shared_records(prims, p, c), p, c, block_lanes(lane), frame, metric, prims,
                                    shared))
        elif wp.static(blocks):
            shared = wp.tile_full(shape=shape, value=fill, dtype=dtype, storage="shared")
            sums = block_total(walk(shared_records(prims, p, c), p, c, block_lanes(lane), frame, metric, prims,
                                    shared))
        else:
            sums = walk(prims, p, c, serial_lane(), frame, metric, prims, 0)
        if lane == 0:
            out[c, p] = finish_distance(sums, frame, c, metric, w1, w2, empty_penalty)

    return kernel
