"""The CUDA kernels: a block of one warp a (candidate, camera), its lanes walking together.

Both take the rendered half from the raster's bitmask of the hand's rows
(``raster``), a lane a (piece, row) pair.  They differ in the camera half:

- ``sweep-raster-sil`` (the default above 256 px a side) walks the
  silhouette's coarse tiles (32 px at the default ``coarse``): the block decides a tile at its
  centre together, a lane per primitive (``tiles.tile_decision``), then its
  silhouette pixels, a lane each, test the primitives of the tile's mask,
  each with its own Lipschitz bound (``tiles.list_pixels``).
- ``sweep-raster-patch`` (the default up to 256 px a side) takes the
  silhouette in patches (``frame_tables.silhouette_patches``): the pixels of
  one 8 x 4 block of the image, at most a warp's worth, with the centre o of
  their bounding box and their largest distance rho from it.  A patch is
  decided at o by one lane, all primitives in turn: with c_i the primitive
  R_i at o and c its least, every R_i is 1-Lipschitz, so at a pixel q of the
  patch R(q) <= c + rho and R_i(q) >= c_i - rho: a primitive with c_i >= c +
  2 rho can never be the nearest at any pixel of the patch, and where c + rho
  < 0 every pixel is covered (an overlap, nothing evaluated).  The lanes
  decide a round of patches at once, a patch each, into a shared tile, and
  then take each decided patch's pixels together, a lane a pixel, all
  testing the patch's few primitives (2-4 at 128 px against the 14 of a 32
  px tile's mask), the one nearest the centre first, each lane returning at
  the first that covers its pixel.  The patches' centres and radii depend on
  the frame only (the host computes them with the tile lists), so a decision
  costs no reduction and no barrier beyond the round's.

With ``ChamferSettings.forearm`` (each candidate's forearm explains the
silhouette pixels it covers, ``common.wrist.forearm_capsules``) each walk has a
variant of its own, a kernel of its own (``camera_walks``): the forearm test is
compiled in or out, never tested at run time.

Measured against each other and their predecessors in docs/benchmarks.md.  A
block first loads its (candidate, camera)'s records into shared memory
(``chamfer.shared_records``) and the walk reads them there.  Compile options
(registers, fast math) come from ``KernelConfig``: 64 registers and fast math
by default (square roots and divisions within 2 ulp; a pixel's coverage test
compares squared distances and needs neither, a tile's decisions keep
TILE_EPS, far above that; a silhouette pixel's R and the camera half's sum do
take the approximate square root, within float32 rounding of the exact one,
and the CUDA tests hold the numpy reference).  The kernels run on Warp's CPU
device too with ``wp.config.enable_cpu_blocks`` (the tests check the GPU's
path so).
"""
from __future__ import annotations

import functools
from typing import Any

import warp as wp

from .chamfer import METRIC_HALF_CAMERA, METRIC_HALF_RENDERED, SharedTile
from .frame_tables import PIXEL_MASK, PIXEL_SHIFT, TILE, FrameTables, span_shift
from .lanes import BlockLanes
from .raster import raster_half
from .sdf import FAR, CompactPrims, forearm_covers, prim_distance, prims_of
from .tiles import CENTRES, TILE_EPS, plain_sdf, tile_sweep, walk_box

# patches decided a round (the shared tile's length)
PATCH_ROUND = wp.constant(32)


@wp.func
def patch_decision(prims: Any, p: int, c: int, disc: wp.vec4) -> wp.vec2i:
    """(mask of the primitives that can be nearest at a pixel of the patch, the
    one nearest its centre) for the patch of ``disc`` (centre x, y, radius);
    mask 0 where every pixel of the patch is covered.  Two passes over the
    primitives (the mask needs the least R first), the second evaluating them
    again: one lane's 17 distances in an array would go to local memory.  The
    margin TILE_EPS (1e-3 px, on rho) covers the float32 rounding of the
    distances at the image sizes a rig has (its error grows with the coordinates: some 1e-4 px at a
    few thousand), as the tiles' decisions do."""
    n = prims_of(prims)
    reach = disc[2] + TILE_EPS
    best = float(FAR)
    first = int(0)
    for i in range(n):
        d = prim_distance(prims, p, c, i, disc[0], disc[1])
        if d < best:
            best = d
            first = i
    if best < -reach:
        return wp.vec2i(0, first)
    limit = best + 2.0 * reach
    mask = int(1) << first
    for i in range(n):
        if prim_distance(prims, p, c, i, disc[0], disc[1]) < limit:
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
def patch_round(prims: Any, p: int, c: int, lanes: BlockLanes, frame: FrameTables, decisions: Any,
                start: int, total: int, rounds: int):
    """Patches ``start`` on, a lane each (lanes from ``rounds`` on decide
    nothing), decided into ``decisions``; every lane of the block must call it."""
    g = start + lanes.lane
    d = wp.vec2i()
    if g < total and lanes.lane < rounds:
        d = patch_decision(prims, p, c, frame.sil_patch_discs[c, g])
    # a barrier first: every lane is done reading the last round's decisions
    wp.tile_scatter_masked(decisions, 0, d, False)
    wp.tile_scatter_masked(decisions, lanes.lane, d, lanes.lane < rounds)



@functools.cache
def camera_walks(forearm: bool) -> dict:
    """The walks of ``chamfer.chamfer_kernel`` and the shared tile each takes, by
    layout.  With ``forearm`` the camera half leaves out what the candidate's
    forearm explains (``ChamferSettings.forearm``): a silhouette pixel the hand
    leaves uncovered (R >= 0) adds 0 where the forearm's capsule record
    (``sdf.forearm_covers``) covers it, as the CPU kernel and
    ``common.render.reference_distances`` count it.  A switch at compile time
    (``wp.static``), so that a kernel without forearms has no forearm test in
    its code; the two are separate kernels (``pose_chamfer.layout_kernel``)."""
    list_pixels, decided_pixels, sweep_tile = tile_sweep(forearm)

    @wp.func
    def sil_sums(prims: Any, p: int, c: int, lanes: BlockLanes, frame: FrameTables, metric: int,
                 store: CompactPrims, centres: Any) -> wp.vec4d:
        """This lane's (rendered sum, rendered count, camera sum, overlap count) in
        ``sweep-raster-sil``: the raster's rendered half (in ``store``'s scratch),
        then the silhouette's coarse tiles (``FrameTables.sil_coarse``), each
        decided and its pixels walked (``tiles.sweep_tile``; ``centres`` the
        block's shared tile of bounds, -FAR until ``tiles.keep_centres``)."""
        acc = wp.vec4d()
        if metric != METRIC_HALF_CAMERA:
            acc += raster_half(prims, p, c, lanes, frame, walk_box(prims, p, c, frame, 1), store)
        if metric != METRIC_HALF_RENDERED:
            shift = span_shift(TILE * frame.coarse)
            for t in range(frame.sil_coarse_count[c]):
                tile = frame.sil_coarse[c, t]
                acc += sweep_tile(prims, p, c, lanes, frame, tile[0], tile[1], shift, wp.vec4i(1, 1, 0, 0), 0, 1,
                                  centres, store)
        return acc

    @wp.func
    def patch_pixels(prims: Any, p: int, c: int, lanes: Any, frame: FrameTables, g: int, d: wp.vec2i,
                     store: CompactPrims) -> wp.vec2d:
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
            elif wp.static(forearm):
                # R first, as ``tiles.list_pixels``: a pixel the hand covers stays an
                # overlap; one it leaves inside the forearm adds 0
                packed = frame.sil_pixels[c, k]
                if not forearm_covers(store, p, c, float(packed & PIXEL_MASK), float(packed >> PIXEL_SHIFT)):
                    camera_sum += r
            else:
                camera_sum += r
        return wp.vec2d(wp.float64(camera_sum), wp.float64(overlap))

    @wp.func
    def patch_walk(prims: Any, p: int, c: int, lanes: BlockLanes, frame: FrameTables, decisions: Any,
                   store: CompactPrims) -> wp.vec2d:
        """This lane's (camera sum, overlap count) over camera c's patches, decided a
        round at a time (``patch_round``), then each decided patch's pixels shared
        by the lanes, all testing the patch's primitives; every lane of the block
        must call it."""
        total = frame.sil_patch_count[c]
        rounds = wp.min(lanes.count, PATCH_ROUND)
        acc = wp.vec2d()
        for start in range(0, total, rounds):
            patch_round(prims, p, c, lanes, frame, decisions, start, total, rounds)
            for j in range(wp.min(rounds, total - start)):
                acc += patch_pixels(prims, p, c, lanes, frame, start + j, decisions[j], store)
        return acc

    @wp.func
    def patch_sums(prims: Any, p: int, c: int, lanes: BlockLanes, frame: FrameTables, metric: int,
                   store: CompactPrims, decisions: Any) -> wp.vec4d:
        """This lane's (rendered sum, rendered count, camera sum, overlap count) in
        ``sweep-raster-patch``: the raster's rendered half (in ``store``'s
        scratch), the patches' camera half (``patch_walk``, the round's decisions
        in the shared tile ``decisions``)."""
        acc = wp.vec4d()
        if metric != METRIC_HALF_CAMERA:
            acc += raster_half(prims, p, c, lanes, frame, walk_box(prims, p, c, frame, 1), store)
        if metric != METRIC_HALF_RENDERED:
            camera = patch_walk(prims, p, c, lanes, frame, decisions, store)
            acc[2] += camera[0]
            acc[3] += camera[1]
        return acc

    return {
        "sweep-raster-patch": (patch_sums, SharedTile(int(PATCH_ROUND), wp.vec2i)),
        "sweep-raster-sil": (sil_sums, SharedTile(int(CENTRES), float, -float(FAR))),
    }


# the walks of ``chamfer.chamfer_kernel`` and the shared tile each takes, without
# and with the candidates' forearms
WALKS = camera_walks(False)
FOREARM_WALKS = camera_walks(True)
