"""The chamfer block with the primitives in memory and loops left rolled ("compact" layout).

What an H200 profile of the register layout (``block_chamfer``) showed: 255
registers a thread (12.5% occupancy) and, above all, most stall cycles spent
waiting for instructions: every primitive loop unrolled 17 times in every one
of its inlined copies made the kernel's code larger than the instruction
cache, and running both chamfer halves in one launch took 1.6-2.4 times as
long as the two halves alone.  This layout keeps the same arithmetic and the
same tile walk (``block_chamfer.rendered_walk`` / ``camera_walk``, written
once for both forms of the hand) but

- reads the primitives of (candidate, camera) from a small device buffer,
  written once by ``compact_prims_kernel`` (forward kinematics, projection,
  segment vectors, bounding box): every lane of a group reads the same
  address, one broadcast load from L1;
- loops over primitives with a bound known only at run time, so the loop body
  is compiled once (module option ``max_unroll`` 4: only the 4-vertex polygon
  loops unroll);
- gives the lanes of a group one coarse tile at a time, its pixels shared one
  a lane (the ``pixels`` layout).

The buffer and its distance functions are ``warp_sdf.CompactPrims`` and the
functions below it there.
"""
from __future__ import annotations

import warp as wp

from .block_chamfer import (
    METRIC_HALF_CAMERA,
    METRIC_HALF_RENDERED,
    block_total,
    cuda_module_options,
    finish_distance,
    launch_halves,
    store_half,
    walk_sums,
)
from .frame_tables import FrameTables
from .warp_kinematics import CameraRig, HandModel, joints_prims, pose_prims
from .warp_sdf import RECORDS, CompactPrims, vec8f, write_records

wp.set_module_options({"enable_backward": False, "max_unroll": 4, **cuda_module_options()})


@wp.kernel
def compact_prims_kernel(
    poses: wp.array2d(dtype=wp.float64), hand: HandModel, rig: CameraRig, prims: CompactPrims
):
    p, c = wp.tid()
    write_records(prims.recs, (p * prims.num_cameras + c) * RECORDS, pose_prims(poses, p, hand, rig, c))


@wp.kernel
def joint_records_kernel(poses: wp.array2d(dtype=wp.float64), joints: wp.array2d(dtype=wp.vec3d), hand: HandModel,
                         rig: CameraRig, prims: CompactPrims):
    """``compact_prims_kernel``'s records from the joints ``digit_joints_kernel``
    left (PHALANX_RECORDS=joints): the projection alone a (candidate, camera)."""
    p, c = wp.tid()
    write_records(prims.recs, (p * prims.num_cameras + c) * RECORDS,
                  joints_prims(joints, poses, p, hand, rig, c))


@wp.kernel
def compact_chamfer_kernel(
    prims: CompactPrims,
    frame: FrameTables,
    metric: int,
    w1: float,
    w2: float,
    empty_penalty: float,
    group_width: int,
    out: wp.array2d(dtype=wp.float32),
):
    p, c, lane = wp.tid()
    sums = block_total(walk_sums(prims, p, c, frame, metric, lane, wp.block_dim(), group_width))
    if lane == 0:
        out[c, p] = finish_distance(sums, frame, c, metric, w1, w2, empty_penalty)


@wp.kernel
def compact_chamfer_serial_kernel(
    prims: CompactPrims,
    frame: FrameTables,
    metric: int,
    w1: float,
    w2: float,
    empty_penalty: float,
    group_width: int,
    out: wp.array2d(dtype=wp.float32),
):
    # one thread per (candidate, camera), for Warp's CPU device (see block_chamfer)
    p, c = wp.tid()
    part = walk_sums(prims, p, c, frame, metric, 0, 1, 1)
    out[c, p] = finish_distance(part, frame, c, metric, w1, w2, empty_penalty)


# The two halves in launches of their own ("compact-split"): each launch runs
# one pass's code only (the walk that the half metric selects), and the four
# sums meet in a (C, P, 1, 4) buffer that ``block_chamfer.sums_finish_kernel``
# turns into the distance.


@wp.kernel
def compact_half_kernel(prims: CompactPrims, frame: FrameTables, half: int, group_width: int,
                        sums: wp.array4d(dtype=wp.float64)):
    """``half``: METRIC_HALF_RENDERED fills sums[c, p, 0, 0:2], METRIC_HALF_CAMERA sums[c, p, 0, 2:4]."""
    p, c, lane = wp.tid()
    total = block_total(walk_sums(prims, p, c, frame, half, lane, wp.block_dim(), group_width))
    if lane == 0:
        store_half(sums, c, p, 2 * int(half == METRIC_HALF_CAMERA), total)


def launch_compact_split(prims: CompactPrims, frame: FrameTables, metric: int, weights: tuple[float, float],
                         empty_penalty: float, group_width: int, sums, out, block_dim: int, device) -> None:
    """Both halves as launches of their own (only the one a half metric needs), then the finish."""
    launch_halves((compact_half_kernel, [prims, frame, int(METRIC_HALF_RENDERED), group_width]),
                  (compact_half_kernel, [prims, frame, int(METRIC_HALF_CAMERA), group_width]),
                  frame, metric, weights, empty_penalty, sums, out, block_dim, device)


def compact_buffers(num_poses: int, num_cameras: int, device, scratch_words: int = 0,
                    row_words: int = 0) -> CompactPrims:
    """The records of a batch and, for the raster layouts, ``scratch_words``
    zeroed words a (candidate, camera) for their bitmask bands (``raster_rows``)."""
    prims = CompactPrims()
    prims.recs = wp.zeros(num_poses * num_cameras * int(RECORDS), dtype=vec8f, device=device)
    prims.num_cameras = num_cameras
    prims.num_caps = 15
    prims.num_polys = 2
    prims.scratch = wp.zeros(max(num_poses * num_cameras * scratch_words, 1), dtype=wp.uint32, device=device)
    prims.scratch_words = scratch_words
    prims.row_words = row_words
    return prims
