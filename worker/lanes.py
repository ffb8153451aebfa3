"""Who runs a chamfer block's walk: the lanes of a CUDA block, or one serial lane.

The walks of ``tiles``, ``raster``, ``chamfer_cuda`` and ``chamfer_cpu`` take
either and overload their cooperative steps (reductions, barriers, shared
tiles) on its type: on Warp's CPU device a block is one lane, and the same
walk then runs without tile operations.
"""
from __future__ import annotations

import warp as wp

# forward-only kernels: no adjoint code to generate and compile
wp.set_module_options({"enable_backward": False})


@wp.struct
class BlockLanes:
    """The lanes of a CUDA block (or of a CPU block with ``enable_cpu_blocks``)."""

    lane: int
    count: int


@wp.struct
class SerialLane:
    """A block of one lane (Warp's CPU device): reductions are the identity."""

    lane: int
    count: int


@wp.func
def block_lanes(lane: int) -> BlockLanes:
    lanes = BlockLanes()
    lanes.lane = lane
    lanes.count = wp.block_dim()
    return lanes


@wp.func
def serial_lane() -> SerialLane:
    lanes = SerialLane()
    lanes.lane = 0
    lanes.count = 1
    return lanes
