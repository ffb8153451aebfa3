"""The camera half by patches of the silhouette ("sweep-raster-patch" layout).

``sweep-raster-sil`` walks the silhouette's 32 px tiles: a tile is decided at
its centre (a lane per primitive, two block-wide reductions) and its
silhouette pixels, a lane each, then test the primitives of the tile's mask
each with its own bound.  Within a round of 32 pixels the lanes run different
primitives, so the warp runs nearly every primitive of the mask for every
round (docs/benchmarks.md, "What is left at 128 px").

Here the silhouette comes in patches (``frame_tables.silhouette_patches``):
the pixels of one 8 x 4 block of the image, at most a warp's worth, with the
centre o of their bounding box and their largest distance rho from it.  A
patch is decided at o by one lane, all primitives in turn: with c_i the
primitive R_i at o and c its least, every R_i is 1-Lipschitz, so at a pixel q
of the patch R(q) <= c + rho and R_i(q) >= c_i - rho: a primitive with c_i >=
c + 2 rho can never be the nearest at any pixel of the patch, and where c +
rho < 0 every pixel is covered (an overlap, nothing evaluated).  The lanes
decide a round of patches at once, a patch each, into a shared tile, and then
take each decided patch's pixels together, a lane a pixel, all testing the
patch's few primitives (2-4 at 128 px against the 14 of a 32 px tile's mask),
the one nearest the centre first, each lane returning at the first that
covers its pixel.  The patches' centres and radii depend on the frame only
(the host computes them with the tile lists), so a decision costs no
reduction and no barrier beyond the round's.

Beside it, for the GPU's A/B (docs/benchmarks.md; none timed yet):
"sweep-raster-patch-pixels" takes the round's pixels a lane each instead,
every pixel with its own patch's primitives (no lane idle on a patch of fewer
than 32 pixels; the lanes differ in which capsule they evaluate, not in the
code they run); the "-split" layouts launch each half alone
(``split_halves``, with this module's camera kernels); PHALANX_PATCH_KEEP=1
keeps a deciding lane's distances between its two passes, and
PHALANX_PATCH_WIDTH=16 makes the patches 16 x 4 (``SilhouetteFrame``).

The rendered half is the raster's (``raster_rows``).  On Warp's CPU device the
one lane decides each patch and walks its pixels in turn (the same walk for
every patch layout).
"""
from __future__ import annotations

import os
from typing import Any

import warp as wp

from .block_chamfer import METRIC_HALF_CAMERA, METRIC_HALF_RENDERED, TILE_EPS, block_total, cuda_module_options, \
    finish_distance, store_half
from .frame_tables import PIXEL_MASK, PIXEL_SHIFT, FrameTables
from .lanes import BlockLanes, SerialLane, block_lanes, serial_lane
from .raster_rows import raster_half
from .sweep_chamfer import centre_distances, plain_sdf, shared_records, walk_box
from .warp_sdf import FAR, NUM_CAPS, CompactPrims, prim_distance, prims_of

# the sweep's options (docs/benchmarks.md): 64 registers, fast math, short unrolls
wp.set_module_options({"enable_backward": False, "max_unroll": 4, **cuda_module_options(64, fast_math=True)})

# patches decided a round (the shared tile's length)
PATCH_ROUND = wp.constant(32)
# an A/B switch for a GPU session (it compiles its own module): a deciding
# lane's distances kept between its two passes: all 17 in a local array
# (PHALANX_PATCH_KEEP=1) or the two polygons' alone, the dearest, in two
# registers (2); 0 evaluates every one again
KEEP_DISTANCES = int(os.environ.get("PHALANX_PATCH_KEEP", "0"))
if KEEP_DISTANCES not in (0, 1, 2):
    raise ValueError(f"PHALANX_PATCH_KEEP: expected 0, 1 or 2, got {os.environ['PHALANX_PATCH_KEEP']!r}")


@wp.func
def keep_distance(kept: int, i: int, d: float) -> int:
    return kept


@wp.func
def keep_distance(kept: centre_distances, i: int, d: float) -> centre_distances:
    kept[i] = d
    return kept


@wp.func
def keep_distance(kept: wp.vec2, i: int, d: float) -> wp.vec2:
    # constant indices: the two stay in registers
    if i == NUM_CAPS:
        kept[0] = d
    elif i == NUM_CAPS + 1:
        kept[1] = d
    return kept


@wp.func
def kept_distance(kept: int, prims: Any, p: int, c: int, i: int, x: float, y: float) -> float:
    return prim_distance(prims, p, c, i, x, y)


@wp.func
def kept_distance(kept: centre_distances, prims: Any, p: int, c: int, i: int, x: float, y: float) -> float:
    return kept[i]


@wp.func
def kept_distance(kept: wp.vec2, prims: Any, p: int, c: int, i: int, x: float, y: float) -> float:
    if i == NUM_CAPS:
        return kept[0]
    if i == NUM_CAPS + 1:
        return kept[1]
    return prim_distance(prims, p, c, i, x, y)


@wp.func
def patch_decision(prims: Any, p: int, c: int, disc: wp.vec4, kept: Any) -> wp.vec2i:
    """(mask of the primitives that can be nearest at a pixel of the patch, the
    one nearest its centre) for the patch of ``disc`` (centre x, y, radius);
    mask 0 where every pixel of the patch is covered.  Two passes over the
    primitives (the mask needs the least R first): the second evaluates them
    again (``kept`` 0: one lane's 17 distances in an array would go to local
    memory) or reads them from ``kept``, a lane's ``centre_distances`` the first
    pass filled (PHALANX_PATCH_KEEP=1), or the polygons' from ``kept``, a
    ``wp.vec2``, and the capsules' again (2; A/Bs on the GPU): the same
    distances, so the same decision.  The margin TILE_EPS
    (1e-3 px, on rho) covers the float32 rounding of the distances at the image
    sizes a rig has (its error grows with the coordinates: some 1e-4 px at a
    few thousand), as the tiles' decisions do."""
    n = prims_of(prims)
    reach = disc[2] + TILE_EPS
    best = float(FAR)
    first = int(0)
    for i in range(n):
        d = prim_distance(prims, p, c, i, disc[0], disc[1])
        # a vector argument is a copy: the filled one comes back
        kept = keep_distance(kept, i, d)
        if d < best:
            best = d
            first = i
    if best < -reach:
        return wp.vec2i(0, first)
    limit = best + 2.0 * reach
    mask = int(1) << first
    for i in range(n):
        if kept_distance(kept, prims, p, c, i, disc[0], disc[1]) < limit:
            mask = mask | (1 << i)
    return wp.vec2i(mask, first)


@wp.func
def patch_r(prims: Any, p: int, c: int, frame: FrameTables, k: int, d: wp.vec2i) -> float:
    """R at camera c's silhouette pixel k from its patch's decision ``d`` (over
    the patch's mask, returning at the first primitive that covers it); -1 in
    a patch the decision calls covered."""
    if d[0] == 0:
        return -1.0
    packed = frame.sil_pixels[c, k]
    return plain_sdf(prims, p, c, d[1], d[0], float(packed & PIXEL_MASK), float(packed >> PIXEL_SHIFT))


@wp.func
def patch_pixels(prims: Any, p: int, c: int, lanes: Any, frame: FrameTables, g: int, d: wp.vec2i) -> wp.vec2d:
    """This lane's (camera sum, overlap count) over its pixels of patch g, decided as ``d``."""
    span = frame.sil_patch_ranges[c, g]
    if d[0] == 0:
        if lanes.lane == 0:
            return wp.vec2d(wp.float64(0.0), wp.float64(span[1]))
        return wp.vec2d()
    camera_sum = float(0.0)
    overlap = int(0)
    for k in range(span[0] + lanes.lane, span[0] + span[1], lanes.count):
        r = patch_r(prims, p, c, frame, k, d)
        if r < 0.0:
            overlap += 1
        else:
            camera_sum += r
    return wp.vec2d(wp.float64(camera_sum), wp.float64(overlap))


@wp.func
def patch_round(prims: Any, p: int, c: int, lanes: BlockLanes, frame: FrameTables, decisions: Any, kept: Any,
                start: int, total: int, rounds: int):
    """Patches ``start`` on, a lane each (lanes from ``rounds`` on decide
    nothing), decided into ``decisions``; every lane of the block must call it."""
    g = start + lanes.lane
    d = wp.vec2i()
    if g < total and lanes.lane < rounds:
        d = patch_decision(prims, p, c, frame.sil_patch_discs[c, g], kept)
    # a barrier first: every lane is done reading the last round's decisions
    wp.tile_scatter_masked(decisions, 0, d, False)
    wp.tile_scatter_masked(decisions, lanes.lane, d, lanes.lane < rounds)


@wp.func
def patch_walk(prims: Any, p: int, c: int, lanes: BlockLanes, frame: FrameTables, decisions: Any,
               kept: Any, pixel_walk: int) -> wp.vec2d:
    """This lane's (camera sum, overlap count) over camera c's patches, decided a
    round at a time (``patch_round``), then (``pixel_walk`` 0) each decided
    patch's pixels shared by the lanes, all testing the patch's primitives, or
    (1) the round's pixels a lane each, every pixel with its own patch's
    decision; every lane of the block must call it."""
    total = frame.sil_patch_count[c]
    rounds = wp.min(lanes.count, PATCH_ROUND)
    acc = wp.vec2d()
    for start in range(0, total, rounds):
        patch_round(prims, p, c, lanes, frame, decisions, kept, start, total, rounds)
        if pixel_walk == 0:
            for j in range(wp.min(rounds, total - start)):
                acc += patch_pixels(prims, p, c, lanes, frame, start + j, decisions[j])
        else:
            acc += round_pixels(prims, p, c, lanes, frame, decisions, start, wp.min(start + rounds, total))
    return acc


@wp.func
def round_pixels(prims: Any, p: int, c: int, lanes: BlockLanes, frame: FrameTables, decisions: Any, start: int,
                 end: int) -> wp.vec2d:
    """This lane's (camera sum, overlap count) over the pixels of patches
    ``start`` to ``end`` - 1 (decided in ``decisions`` from ``start`` on), a lane a pixel."""
    last = frame.sil_patch_ranges[c, end - 1]
    camera_sum = float(0.0)
    overlap = int(0)
    for k in range(frame.sil_patch_ranges[c, start][0] + lanes.lane, last[0] + last[1], lanes.count):
        r = patch_r(prims, p, c, frame, k, decisions[frame.sil_pixel_patch[c, k] - start])
        if r < 0.0:
            overlap += 1
        else:
            camera_sum += r
    return wp.vec2d(wp.float64(camera_sum), wp.float64(overlap))


@wp.func
def patch_walk(prims: Any, p: int, c: int, lanes: SerialLane, frame: FrameTables, decisions: Any,
               kept: Any, pixel_walk: int) -> wp.vec2d:
    acc = wp.vec2d()
    for g in range(frame.sil_patch_count[c]):
        acc += patch_pixels(prims, p, c, lanes, frame, g,
                            patch_decision(prims, p, c, frame.sil_patch_discs[c, g], 0))
    return acc


@wp.func
def patch_distances():
    """Where a deciding lane keeps its distances between the two passes
    (``patch_decision``): a local array with PHALANX_PATCH_KEEP=1, the
    polygons' two in a vector with 2, else nowhere (evaluated twice)."""
    if wp.static(KEEP_DISTANCES == 1):
        return centre_distances()
    elif wp.static(KEEP_DISTANCES == 2):
        return wp.vec2()
    else:
        return 0


@wp.func
def patch_sums(prims: Any, p: int, c: int, lanes: Any, frame: FrameTables, metric: int, store: CompactPrims,
               decisions: Any, kept: Any, pixel_walk: int) -> wp.vec4d:
    """This lane's (rendered sum, rendered count, camera sum, overlap count): the
    raster's rendered half, the patches' camera half (``patch_walk``)."""
    acc = wp.vec4d()
    if metric != METRIC_HALF_CAMERA:
        acc += raster_half(prims, p, c, lanes, frame, walk_box(prims, p, c, frame, 1), store)
    if metric != METRIC_HALF_RENDERED:
        camera = patch_walk(prims, p, c, lanes, frame, decisions, kept, pixel_walk)
        acc[2] += camera[0]
        acc[3] += camera[1]
    return acc


def patch_kernel(pixel_walk: int):
    """The patch layouts' block kernel: ``pixel_walk`` 0 a patch's pixels at a
    time ("sweep-raster-patch"), 1 the round's ("sweep-raster-patch-pixels"),
    the other's code not in it."""

    @wp.kernel(name=f"patch_block_kernel_pixels{pixel_walk}")
    def kernel(
        prims: CompactPrims,
        frame: FrameTables,
        metric: int,
        w1: float,
        w2: float,
        empty_penalty: float,
        mode: int,
        out: wp.array2d(dtype=wp.float32),
    ):
        """``mode`` is taken for the sweep kernels' signature."""
        p, c, lane = wp.tid()
        decisions = wp.tile_zeros(shape=PATCH_ROUND, dtype=wp.vec2i, storage="shared")
        sums = block_total(patch_sums(shared_records(prims, p, c), p, c, block_lanes(lane), frame, metric, prims,
                                      decisions, patch_distances(), wp.static(pixel_walk)))
        if lane == 0:
            out[c, p] = finish_distance(sums, frame, c, metric, w1, w2, empty_penalty)

    return kernel


PATCH_BLOCK_KERNELS = (patch_kernel(0), patch_kernel(1))


# The camera half alone, for the "-split" layouts (``split_halves``).


def patch_camera_kernel(pixel_walk: int):
    """The patches' camera half into sums[c, p, 0, 2:4] (``patch_walk``'s ``pixel_walk``)."""

    @wp.kernel(name=f"patch_camera_kernel_pixels{pixel_walk}")
    def kernel(prims: CompactPrims, frame: FrameTables, sums: wp.array4d(dtype=wp.float64)):
        p, c, lane = wp.tid()
        decisions = wp.tile_zeros(shape=PATCH_ROUND, dtype=wp.vec2i, storage="shared")
        camera = patch_walk(shared_records(prims, p, c), p, c, block_lanes(lane), frame, decisions,
                            patch_distances(), wp.static(pixel_walk))
        total = block_total(wp.vec4d(wp.float64(0.0), wp.float64(0.0), camera[0], camera[1]))
        if lane == 0:
            store_half(sums, c, p, 2, total)

    return kernel


PATCH_CAMERA_KERNELS = (patch_camera_kernel(0), patch_camera_kernel(1))


@wp.kernel
def patch_serial_kernel(
    prims: CompactPrims,
    frame: FrameTables,
    metric: int,
    w1: float,
    w2: float,
    empty_penalty: float,
    mode: int,
    out: wp.array2d(dtype=wp.float32),
):
    p, c = wp.tid()
    sums = patch_sums(prims, p, c, serial_lane(), frame, metric, prims, 0, 0, 0)
    out[c, p] = finish_distance(sums, frame, c, metric, w1, w2, empty_penalty)
