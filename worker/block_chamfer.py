"""Render + chamfer of one (candidate, camera) by one thread block (DESIGN.md section 5).

The threads of a block stride over two lists of tiles and meet once, in a
``tile_sum``; no global atomics.  R is 1-Lipschitz, so with a tile's
half-diagonal h the value R(c) at its centre decides whole tiles:

- d_half(rendered, camera), over the tiles of the candidate's bounding box:
  R(c) < -h, fully inside: the tile adds sum(D) from the summed-area table and
  its pixel count; R(c) > h, fully outside: nothing; otherwise each pixel is
  tested, with only the primitives within h of c.
- d_half(camera, rendered), over the camera's silhouette tiles: fully inside
  adds only to the overlap count; otherwise each silhouette pixel gets
  max(R, 0) from the primitives that can be nearest there (d_i(c) <= R(c) + 2h).

Tiles come in two levels: a lane's work unit is a coarse tile of ``coarse`` x
``coarse`` fine TILE x TILE tiles.  A coarse tile decided at its centre costs
one evaluation of the 17 primitives; otherwise its fine tiles are decided the
same way with only the primitives the coarse test kept.  Each evaluation at a
centre computes every kept primitive once and derives both the decision and
the reaching mask from those values.

A thread's partial sums are (rendered sum, rendered count, camera sum, overlap
count) in float64; counts stay exact far beyond any image size.

The kernels share this body: ``pose_chamfer_kernel`` computes the primitives
from poses inside the launch (forward kinematics and projection fused), and
``prims_chamfer_kernel`` reads precomputed primitives.  On Warp's CPU device a
block is one thread, which walks every tile; the ``*_serial_kernel`` twins are
those one-thread blocks without the (then empty) tile reduction.
"""
from __future__ import annotations

import os
from typing import Any

import numpy as np
import warp as wp

from common.render import METRICS

from .frame_tables import PIXEL_MASK, PIXEL_SHIFT, TILE, FrameTables
from .warp_kinematics import CameraRig, HandModel, pose_prims
from .warp_sdf import (
    ALL_PRIMS,
    HandPrims,
    box_of,
    centre_nearest,
    centre_within,
    hand_bbox,
    hand_sdf,
    load_prims,
    mask_within,
    prim_distances,
    sdf_in,
)

# forward-only kernels: no adjoint code to generate and compile
wp.set_module_options({"enable_backward": False})

# margin on the Lipschitz tile tests so float32 rounding at the tile centre can
# never decide a tile that a per-pixel test would decide differently
TILE_EPS = wp.constant(1.0e-3)

METRIC_HALF_RENDERED = wp.constant(METRICS.index("half_rendered"))
METRIC_HALF_CAMERA = wp.constant(METRICS.index("half_camera"))
METRIC_SSD = wp.constant(METRICS.index("ssd"))


def cuda_module_options(max_registers: int | None = None, fast_math: bool = False) -> dict:
    """Compiler options of a chamfer module on CUDA: at most ``max_registers``
    registers a thread (more blocks resident on a multiprocessor; None: the
    compiler's choice), approximate division and square root with
    ``fast_math`` (CUDA only in Warp) and, from the environment, so that a GPU
    session can sweep them without editing code, ``PHALANX_MAX_REGISTERS`` (0:
    the compiler's choice), ``PHALANX_FAST_MATH`` (1 or 0, over ``fast_math``)
    and ``PHALANX_LINEINFO=1`` (line information, so that a profiler
    attributes each instruction to its Python line).  Read once, when the
    module is imported."""
    options = {}
    limit = os.environ.get("PHALANX_MAX_REGISTERS")
    limit = max_registers if limit is None or limit == "" else int(limit)
    if limit:
        options["cuda_max_registers"] = int(limit)
    if os.environ.get("PHALANX_FAST_MATH", "1" if fast_math else "0") != "0":
        options["fast_math"] = True
    if os.environ.get("PHALANX_LINEINFO", "0") != "0":
        options["lineinfo"] = True
    return options


@wp.func
def bbox_edge(value: float, lower: float, upper: float) -> float:
    return wp.min(wp.max(value, lower), upper)


@wp.func
def box_pixels(box: wp.vec4, width: int, height: int) -> wp.vec4i:
    """(x0, y0, x1, y1): the whole pixels of the image inside box (xmin, ymin,
    xmax, ymax); empty (x0 > x1 or y0 > y1) when none.  Clipped in float first,
    so off-image or huge coordinates cannot overflow int()."""
    return wp.vec4i(int(bbox_edge(wp.ceil(box[0]), 0.0, float(width))),
                    int(bbox_edge(wp.ceil(box[1]), 0.0, float(height))),
                    int(bbox_edge(wp.floor(box[2]), -1.0, float(width - 1))),
                    int(bbox_edge(wp.floor(box[3]), -1.0, float(height - 1))))


@wp.func
def tile_box_sum(sat: wp.array3d(dtype=wp.float64), c: int, u0: int, v0: int, u1: int, v1: int) -> wp.float64:
    """sum of D over pixels [u0, u1] x [v0, v1] from the summed-area table."""
    return sat[c, v1 + 1, u1 + 1] - sat[c, v0, u1 + 1] - sat[c, v1 + 1, u0] + sat[c, v0, u0]


@wp.func
def half_diagonal(u0: int, v0: int, u1: int, v1: int) -> float:
    hx = 0.5 * float(u1 - u0)
    hy = 0.5 * float(v1 - v0)
    return wp.sqrt(hx * hx + hy * hy)


@wp.func
def rendered_fine(
    h: HandPrims, mask: int, frame: FrameTables, c: int, u0: int, v0: int, u1: int, v1: int
) -> wp.vec2d:
    """(sum of D, count) over the rendered pixels of one fine tile; mask holds
    every primitive that can cover a pixel of it."""
    half = half_diagonal(u0, v0, u1, v1)
    d = prim_distances(h, mask, 0.5 * float(u0 + u1), 0.5 * float(v0 + v1))
    centre = wp.min(d)
    total = wp.float64(0.0)
    count = int(0)
    if centre < -half - TILE_EPS:
        total = tile_box_sum(frame.sat, c, u0, v0, u1, v1)
        count = (u1 - u0 + 1) * (v1 - v0 + 1)
    elif centre <= half + TILE_EPS:
        near = mask_within(d, half + TILE_EPS)
        for v in range(v0, v1 + 1):
            for u in range(u0, u1 + 1):
                if hand_sdf(h, near, float(u), float(v), 0.0) < 0.0:
                    count += 1
                    total += wp.float64(frame.dist[c, v, u])
    return wp.vec2d(total, wp.float64(count))


@wp.func
def rendered_partial(h: HandPrims, frame: FrameTables, c: int, lane: int, stride: int) -> wp.vec2d:
    """(sum of D, count) over the rendered pixels of this thread's coarse bbox tiles."""
    px = box_pixels(hand_bbox(h), frame.width, frame.height)
    acc = wp.vec2d()
    if px[0] <= px[2] and px[1] <= px[3]:
        x0 = px[0]
        x1 = px[2]
        y0 = px[1]
        y1 = px[3]
        span = TILE * frame.coarse
        tiles_x = (x1 - x0) // span + 1
        tiles = tiles_x * ((y1 - y0) // span + 1)
        for t in range(lane, tiles, stride):
            u0 = x0 + (t % tiles_x) * span
            v0 = y0 + (t // tiles_x) * span
            u1 = wp.min(u0 + span - 1, x1)
            v1 = wp.min(v0 + span - 1, y1)
            if frame.coarse == 1:
                acc += rendered_fine(h, ALL_PRIMS, frame, c, u0, v0, u1, v1)
            else:
                half = half_diagonal(u0, v0, u1, v1)
                d = prim_distances(h, ALL_PRIMS, 0.5 * float(u0 + u1), 0.5 * float(v0 + v1))
                centre = wp.min(d)
                if centre < -half - TILE_EPS:
                    acc += wp.vec2d(tile_box_sum(frame.sat, c, u0, v0, u1, v1),
                                    wp.float64((u1 - u0 + 1) * (v1 - v0 + 1)))
                elif centre <= half + TILE_EPS:
                    # only primitives within h of the centre can cover a pixel of the tile
                    near = mask_within(d, half + TILE_EPS)
                    for fv in range(v0, v1 + 1, TILE):
                        for fu in range(u0, u1 + 1, TILE):
                            acc += rendered_fine(h, near, frame, c, fu, fv,
                                                 wp.min(fu + TILE - 1, x1), wp.min(fv + TILE - 1, y1))
    return acc


@wp.func
def camera_fine(h: HandPrims, mask: int, frame: FrameTables, c: int, tile: wp.vec4i) -> wp.vec2d:
    """(sum of max(R, 0), count with R < 0) over the silhouette pixels of one
    fine tile; mask holds every primitive that can be nearest in it."""
    u0 = tile[0]
    v0 = tile[1]
    u1 = wp.min(u0 + TILE - 1, frame.width - 1)
    v1 = wp.min(v0 + TILE - 1, frame.height - 1)
    half = half_diagonal(u0, v0, u1, v1)
    d = prim_distances(h, mask, 0.5 * float(u0 + u1), 0.5 * float(v0 + v1))
    centre = wp.min(d)
    total = wp.float64(0.0)
    both = int(0)
    if centre < -half - TILE_EPS:
        both = tile[3]
    else:
        # a primitive further than R(c) + 2h from c is beaten everywhere in the tile
        near = mask_within(d, centre + 2.0 * half + TILE_EPS)
        for s in range(tile[2], tile[2] + tile[3]):
            packed = frame.sil_pixels[c, s]
            sdf = hand_sdf(h, near, float(packed & PIXEL_MASK), float(packed >> PIXEL_SHIFT), 0.0)
            if sdf < 0.0:
                both += 1
            else:
                total += wp.float64(sdf)
    return wp.vec2d(total, wp.float64(both))


@wp.func
def camera_partial(h: HandPrims, frame: FrameTables, c: int, lane: int, stride: int) -> wp.vec2d:
    """(sum of max(R, 0), count with R < 0) over this thread's coarse silhouette tiles."""
    acc = wp.vec2d()
    for t in range(lane, frame.sil_coarse_count[c], stride):
        group = frame.sil_coarse[c, t]
        first = group[2]
        last = first + group[3] - 1
        if frame.coarse == 1:
            acc += camera_fine(h, ALL_PRIMS, frame, c, frame.sil_tiles[c, first])
        else:
            span = TILE * frame.coarse
            u0 = group[0]
            v0 = group[1]
            u1 = wp.min(u0 + span - 1, frame.width - 1)
            v1 = wp.min(v0 + span - 1, frame.height - 1)
            half = half_diagonal(u0, v0, u1, v1)
            d = prim_distances(h, ALL_PRIMS, 0.5 * float(u0 + u1), 0.5 * float(v0 + v1))
            centre = wp.min(d)
            if centre < -half - TILE_EPS:
                end = frame.sil_tiles[c, last]
                acc += wp.vec2d(wp.float64(0.0), wp.float64(end[2] + end[3] - frame.sil_tiles[c, first][2]))
            else:
                # the nearest primitive anywhere in the coarse tile is within R(c) + 2h of c
                near = mask_within(d, centre + 2.0 * half + TILE_EPS)
                for f in range(first, last + 1):
                    acc += camera_fine(h, near, frame, c, frame.sil_tiles[c, f])
    return acc


@wp.func
def partial_sums(h: HandPrims, frame: FrameTables, c: int, metric: int, lane: int, stride: int) -> wp.vec4d:
    """This thread's (rendered sum, rendered count, camera sum, overlap count)."""
    part = wp.vec4d()
    if metric != METRIC_HALF_CAMERA:
        r = rendered_partial(h, frame, c, lane, stride)
        part[0] = r[0]
        part[1] = r[1]
    if metric != METRIC_HALF_RENDERED:
        s = camera_partial(h, frame, c, lane, stride)
        part[2] = s[0]
        part[3] = s[1]
    return part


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


@wp.kernel
def sums_finish_kernel(sums: wp.array4d(dtype=wp.float64), frame: FrameTables, metric: int, w1: float,
                       w2: float, empty_penalty: float, out: wp.array2d(dtype=wp.float32)):
    """The distance of each (candidate, camera) from partial sums (C, P, K, 4)
    that K launches or blocks left, added in order (split layouts)."""
    p, c = wp.tid()
    total = wp.vec4d()
    for k in range(sums.shape[2]):
        total += wp.vec4d(sums[c, p, k, 0], sums[c, p, k, 1], sums[c, p, k, 2], sums[c, p, k, 3])
    out[c, p] = finish_distance(total, frame, c, metric, w1, w2, empty_penalty)


@wp.func
def store_half(sums: wp.array4d(dtype=wp.float64), c: int, p: int, k: int, total: wp.vec4d):
    """A half's two sums of a split layout into sums[c, p, 0, k:k + 2] (k 0: the
    rendered half's, 2: the camera half's) for ``sums_finish_kernel``."""
    sums[c, p, 0, k] = total[k]
    sums[c, p, 0, k + 1] = total[k + 1]


def launch_halves(rendered: tuple, camera: tuple, frame: FrameTables, metric: int, weights: tuple[float, float],
                  empty_penalty: float, sums, out, block_dim: int, device) -> None:
    """The halves a metric needs as launches of their own, then the finish:
    ``rendered`` and ``camera`` are each half's (block kernel, inputs), the
    kernel writing its sums with ``store_half``; the half a metric leaves out
    keeps its zeros."""
    dim = (out.shape[1], out.shape[0])
    for (kernel, inputs), skip in ((rendered, METRIC_HALF_CAMERA), (camera, METRIC_HALF_RENDERED)):
        if metric != int(skip):
            wp.launch_tiled(kernel, dim=dim, inputs=inputs, outputs=[sums], block_dim=block_dim, device=device)
    wp.launch(sums_finish_kernel, dim=dim, inputs=[sums, frame, metric, weights[0], weights[1], empty_penalty],
              outputs=[out], device=device)


@wp.func
def block_total(part: wp.vec4d) -> wp.vec4d:
    """The sum over the block of every lane's part; every lane of the block must call it."""
    return wp.tile_extract(wp.tile_sum(wp.tile(part, preserve_type=True)), 0)


# Lane-per-pixel split ("pixels" layout): a block's lanes form groups of
# ``group_width`` (a warp on CUDA); a group takes one coarse tile at a time and
# its lanes decide the tile together (each computes the same centre test, so
# the group never diverges there) and then share the tile's pixels, one lane
# per pixel, instead of one lane walking a whole tile while the others wait.


@wp.func
def rendered_walk(h: Any, p: int, c: int, frame: FrameTables, group: int, groups: int, sub: int,
                  width: int) -> wp.vec2d:
    """(sum of D, count) over the rendered pixels of this group's coarse bbox tiles,
    the pixels of a tile shared among the group's lanes.  ``h``: a HandPrims or
    the CompactPrims buffer, read at (p, c) (``warp_sdf``)."""
    px = box_pixels(box_of(h, p, c), frame.width, frame.height)
    acc = wp.vec2d()
    if px[0] <= px[2] and px[1] <= px[3]:
        x0 = px[0]
        x1 = px[2]
        y0 = px[1]
        y1 = px[3]
        span = TILE * frame.coarse
        tiles_x = (x1 - x0) // span + 1
        tiles = tiles_x * ((y1 - y0) // span + 1)
        for t in range(group, tiles, groups):
            u0 = x0 + (t % tiles_x) * span
            v0 = y0 + (t // tiles_x) * span
            u1 = wp.min(u0 + span - 1, x1)
            v1 = wp.min(v0 + span - 1, y1)
            half = half_diagonal(u0, v0, u1, v1)
            test = centre_within(h, p, c, 0.5 * float(u0 + u1), 0.5 * float(v0 + v1), half + TILE_EPS)
            centre = test[0]
            if centre < -half - TILE_EPS:
                if sub == 0:
                    acc += wp.vec2d(tile_box_sum(frame.sat, c, u0, v0, u1, v1),
                                    wp.float64((u1 - u0 + 1) * (v1 - v0 + 1)))
            elif centre <= half + TILE_EPS:
                # only primitives within h of the centre can cover a pixel of the tile
                near = int(test[1])
                tw = u1 - u0 + 1
                for k in range(sub, tw * (v1 - v0 + 1), width):
                    u = u0 + k % tw
                    v = v0 + k // tw
                    if sdf_in(h, p, c, near, float(u), float(v), 0.0) < 0.0:
                        acc += wp.vec2d(wp.float64(frame.dist[c, v, u]), wp.float64(1.0))
    return acc


@wp.func
def camera_walk(h: Any, p: int, c: int, frame: FrameTables, group: int, groups: int, sub: int,
                width: int) -> wp.vec2d:
    """(sum of max(R, 0), count with R < 0) over the silhouette pixels of this
    group's coarse tiles, the pixels of a tile shared among the group's lanes."""
    acc = wp.vec2d()
    span = TILE * frame.coarse
    for t in range(group, frame.sil_coarse_count[c], groups):
        tile = frame.sil_coarse[c, t]
        start = frame.sil_tiles[c, tile[2]][2]
        end_tile = frame.sil_tiles[c, tile[2] + tile[3] - 1]
        end = end_tile[2] + end_tile[3]
        u0 = tile[0]
        v0 = tile[1]
        u1 = wp.min(u0 + span - 1, frame.width - 1)
        v1 = wp.min(v0 + span - 1, frame.height - 1)
        half = half_diagonal(u0, v0, u1, v1)
        # a primitive further than R(c) + 2h from the centre is beaten everywhere in the tile
        test = centre_nearest(h, p, c, 0.5 * float(u0 + u1), 0.5 * float(v0 + v1), 2.0 * half + TILE_EPS)
        if test[0] < -half - TILE_EPS:
            if sub == 0:
                acc += wp.vec2d(wp.float64(0.0), wp.float64(end - start))
        else:
            near = int(test[1])
            for s in range(start + sub, end, width):
                packed = frame.sil_pixels[c, s]
                sdf = sdf_in(h, p, c, near, float(packed & PIXEL_MASK), float(packed >> PIXEL_SHIFT), 0.0)
                if sdf < 0.0:
                    acc += wp.vec2d(wp.float64(0.0), wp.float64(1.0))
                else:
                    acc += wp.vec2d(wp.float64(sdf), wp.float64(0.0))
    return acc


@wp.func
def walk_sums(h: Any, p: int, c: int, frame: FrameTables, metric: int, lane: int, lanes: int,
              width: int) -> wp.vec4d:
    """This lane's (rendered sum, rendered count, camera sum, overlap count) in the pixels split."""
    group = lane // width
    sub = lane % width
    groups = lanes // width
    part = wp.vec4d()
    if metric != METRIC_HALF_CAMERA:
        r = rendered_walk(h, p, c, frame, group, groups, sub, width)
        part[0] = r[0]
        part[1] = r[1]
    if metric != METRIC_HALF_RENDERED:
        s = camera_walk(h, p, c, frame, group, groups, sub, width)
        part[2] = s[0]
        part[3] = s[1]
    return part


@wp.kernel
def pixels_chamfer_kernel(
    caps: wp.array4d(dtype=wp.float32),
    polys: wp.array4d(dtype=wp.float32),
    poly_r: wp.array3d(dtype=wp.float32),
    frame: FrameTables,
    metric: int,
    w1: float,
    w2: float,
    empty_penalty: float,
    group_width: int,
    out: wp.array2d(dtype=wp.float32),
):
    p, c, lane = wp.tid()
    h = load_prims(caps, polys, poly_r, p, c)
    sums = block_total(walk_sums(h, p, c, frame, metric, lane, wp.block_dim(), group_width))
    if lane == 0:
        out[c, p] = finish_distance(sums, frame, c, metric, w1, w2, empty_penalty)


@wp.func
def block_sums(h: HandPrims, frame: FrameTables, c: int, metric: int, lane: int) -> wp.vec4d:
    """Every thread of the block must call this: it ends in a block-wide reduction."""
    return block_total(partial_sums(h, frame, c, metric, lane, wp.block_dim()))


@wp.kernel
def pose_chamfer_kernel(
    poses: wp.array2d(dtype=wp.float64),
    hand: HandModel,
    rig: CameraRig,
    frame: FrameTables,
    metric: int,
    w1: float,
    w2: float,
    empty_penalty: float,
    out: wp.array2d(dtype=wp.float32),
):
    p, c, lane = wp.tid()
    # every thread projects the hand itself: a few thousand flops, against
    # the latency of sharing it through memory and a barrier
    h = pose_prims(poses, p, hand, rig, c)
    sums = block_sums(h, frame, c, metric, lane)
    if lane == 0:
        out[c, p] = finish_distance(sums, frame, c, metric, w1, w2, empty_penalty)


@wp.kernel
def prims_chamfer_kernel(
    caps: wp.array4d(dtype=wp.float32),
    polys: wp.array4d(dtype=wp.float32),
    poly_r: wp.array3d(dtype=wp.float32),
    frame: FrameTables,
    metric: int,
    w1: float,
    w2: float,
    empty_penalty: float,
    out: wp.array2d(dtype=wp.float32),
):
    p, c, lane = wp.tid()
    h = load_prims(caps, polys, poly_r, p, c)
    sums = block_sums(h, frame, c, metric, lane)
    if lane == 0:
        out[c, p] = finish_distance(sums, frame, c, metric, w1, w2, empty_penalty)


# One-thread blocks without tile operations, for Warp's CPU device.  On x86-64
# Warp 1.19 keeps the CPU's emulated shared memory behind one static pointer
# per module, so host threads launching a tile kernel at once use each other's
# (even dead) stack memory for their reductions: a crash seen in testing.  A
# block of one thread needs no reduction; these kernels touch that pointer only
# in the prologue Warp emits for every CPU kernel, so they are exactly as safe
# to launch from several threads (LocalEvaluator does) as any Warp CPU kernel.


@wp.kernel
def pose_chamfer_serial_kernel(
    poses: wp.array2d(dtype=wp.float64),
    hand: HandModel,
    rig: CameraRig,
    frame: FrameTables,
    metric: int,
    w1: float,
    w2: float,
    empty_penalty: float,
    out: wp.array2d(dtype=wp.float32),
):
    p, c = wp.tid()
    h = pose_prims(poses, p, hand, rig, c)
    sums = partial_sums(h, frame, c, metric, 0, 1)
    out[c, p] = finish_distance(sums, frame, c, metric, w1, w2, empty_penalty)


@wp.kernel
def prims_chamfer_serial_kernel(
    caps: wp.array4d(dtype=wp.float32),
    polys: wp.array4d(dtype=wp.float32),
    poly_r: wp.array3d(dtype=wp.float32),
    frame: FrameTables,
    metric: int,
    w1: float,
    w2: float,
    empty_penalty: float,
    out: wp.array2d(dtype=wp.float32),
):
    p, c = wp.tid()
    h = load_prims(caps, polys, poly_r, p, c)
    sums = partial_sums(h, frame, c, metric, 0, 1)
    out[c, p] = finish_distance(sums, frame, c, metric, w1, w2, empty_penalty)


def uses_blocks(device, block_dim: int) -> bool:
    """Whether a launch on ``device`` runs blocks of ``block_dim`` lanes: always on
    CUDA; on the CPU only with ``wp.config.enable_cpu_blocks`` (to test the GPU's
    path), else the one-thread serial kernels."""
    return wp.get_device(device).is_cuda or (block_dim > 1 and wp.config.enable_cpu_blocks)


def launch_chamfer(block_kernel, serial_kernel, dim: tuple[int, int], inputs: list, out, block_dim: int, device) -> None:
    """Launch one block per (candidate, camera): ``block_kernel`` with ``block_dim``
    lanes on CUDA (or on the CPU with ``wp.config.enable_cpu_blocks``, to test
    the GPU's path), else the thread-safe one-thread ``serial_kernel``."""
    device = wp.get_device(device)
    if uses_blocks(device, block_dim):
        wp.launch_tiled(block_kernel, dim=dim, inputs=inputs, outputs=[out], block_dim=block_dim, device=device)
    else:
        wp.launch(serial_kernel, dim=dim, inputs=inputs, outputs=[out], device=device)


def default_layout(device, image_size: tuple[int, int] | None = None) -> str:
    """How a block's lanes share the work (``pose_chamfer.LAYOUTS``).

    CPU: ``sweep-raster-mask`` (its one serial lane 1.28 times as fast as
    ``sweep-spans``, the previous default, at 128 px and 1.12 times at 384 px in
    one ``phalanx bench`` run each on the 2-core machine: docs/benchmarks.md),
    ``sweep-spans`` for images too wide for its band (``mask_band_rows``).
    CUDA: ``sweep-raster-patch`` up to 256 px a side, 15.1 M comparisons/s at
    128 px against 12.2 for ``sweep-raster-sil`` in one H100 run
    (docs/benchmarks.md, 2026-12-14 05:41); ``sweep-raster-sil`` above, 3.31 M
    at 384 px against the patches' 3.07 there (and 12.0-12.5 M at 128 px
    against 8.6-8.9 for ``sweep-sil``, the default before it, on an H200 at
    04:10).  ``PHALANX_LAYOUT`` overrides both.
    """
    layout = os.environ.get("PHALANX_LAYOUT")
    if layout:
        return layout
    if not wp.get_device(device).is_cuda:
        # the widest images' band would hold fewer rows than the CPU's 8 px tiles
        wide = image_size is not None and mask_band_rows(image_size[0]) < 8
        return "sweep-spans" if wide else "sweep-raster-mask"
    return "sweep-raster-patch" if small_image(image_size) else "sweep-raster-sil"


# the words of the mask layout's band (``raster_walk``): its scratch band and its shared copy
MASK_BAND_WORDS = 512


def row_stride(words: int) -> int:
    """The words a band row takes for ``words`` words of pixels: the power of two
    at or above them (``frame_tables.span_shift`` on the device)."""
    return 1 << max(0, int(np.ceil(np.log2(max(int(words), 1)))))


def mask_band_rows(width: int, words: int = MASK_BAND_WORDS) -> int:
    """The rows of a mask-layout band of ``words`` words for an image ``width`` px
    wide (the row stride of its 32 px columns)."""
    return int(words) // row_stride(-(-int(width) // 32))


def small_image(image_size: tuple[int, int] | None) -> bool:
    """Up to 256 px a side (or no size given), where the device defaults pick
    the small images' layout and tiles."""
    return image_size is None or max(image_size) <= 256


def default_block_dim(device, layout: str = "tiles") -> int:
    """Threads per (candidate, camera) block.

    CPU: 1; Warp runs a CPU block serially, so more lanes only add the
    reduction's overhead.  CUDA: 64 (two warps) in the tiles layout, for the
    20-200 tiles of a hand's bounding box; 32 (one warp) in the others, whose
    lanes share a tile's pixels (sweep: a lane per primitive, then per pixel).
    ``PHALANX_BLOCK_DIM`` overrides it on CUDA, so a GPU session can sweep it
    without editing code.
    """
    if not wp.get_device(device).is_cuda:
        return 1
    return int(os.environ.get("PHALANX_BLOCK_DIM", "64" if layout == "tiles" else "32"))


def default_coarse(device, layout: str = "tiles", image_size: tuple[int, int] | None = None) -> int:
    """Fine tiles per coarse tile side (the work unit a thread, or in the
    pixels and sweep layouts the whole group of lanes, takes).

    CPU: 4 (16 x 16 pixels): one serial thread decides empty and interior
    regions 16 tiles at a time; in the sweep layouts 1 (4 x 4 pixels) up to
    256 px a side and 2 above, where their serial lane was fastest (the
    pixels' bounds keep small tiles cheap).  CUDA: 1 in the tiles layout, so a block's
    lanes have a tile each even at 128 x 128; 8 in the pixels layout (32 x 32
    pixels a warp decides at once, the fastest of the H200 sweep: 2, 4, 8); 4
    in the compact layouts; in the raster layouts 8 (32 x 32 pixels) at any
    size, the fastest of 4, 8 and 16 for ``sweep-raster-sil`` at 128 and 384 px
    on an H200 (docs/benchmarks.md, 2026-12-14 04:10); in the other sweep
    layouts 4 (16 x 16 pixels) for images up to 256 px a side, and above 8 (32
    x 32) in those that take the rendered half by rows, 4 in the others: the
    fastest of 2, 4 and 8 at 128 and at 384 px on an H100 (docs/benchmarks.md,
    2026-12-14).  ``PHALANX_COARSE`` overrides it on CUDA.
    """
    small = small_image(image_size)
    if not wp.get_device(device).is_cuda:
        return (1 if small else 2) if layout.startswith("sweep") else 4
    if layout.startswith("sweep-raster"):
        default = "8"
    elif layout.startswith("sweep"):
        default = "4" if small or not layout.startswith("sweep-spans") else "8"
    else:
        default = {"tiles": "1", "pixels": "8"}.get(layout, "4")
    return int(os.environ.get("PHALANX_COARSE", default))
