"""The chamfer block with the primitives in memory and loops left rolled ("compact" layout).

What an H200 profile of the register layout (``block_chamfer``) showed: 255
registers a thread (12.5% occupancy) and, above all, most stall cycles spent
waiting for instructions: every primitive loop unrolled 17 times in every one
of its inlined copies made the kernel's code larger than the instruction
cache, and running both chamfer halves in one launch took 2.3 times as long
as the two halves alone.  This layout keeps the same arithmetic and the same
tile tests (``block_chamfer``'s docstring) but

- reads the primitives of (candidate, camera) from a small device buffer,
  written once by ``compact_prims_kernel`` (forward kinematics, projection,
  segment vectors, bounding box): every lane of a group reads the same
  address, one broadcast load from L1;
- loops over primitives with a bound known only at run time, so the loop body
  is compiled once (module option ``max_unroll`` 4: only the 4-vertex polygon
  loops unroll);
- gives the lanes of a group one coarse tile at a time, its pixels shared one
  a lane (the ``pixels`` layout).

Capsule record (vec8): ax, ay, bx - ax, by - ay, |b - a|^2, r, 0, 0.  Polygon
record (vec8): x0, y0, ..., x3, y3; its rounding radius in ``poly_r``.
"""
from __future__ import annotations

import warp as wp

from .block_chamfer import (
    METRIC_HALF_CAMERA,
    METRIC_HALF_RENDERED,
    TILE_EPS,
    bbox_edge,
    finish_distance,
    half_diagonal,
    tile_box_sum,
)
from .frame_tables import TILE, FrameTables
from .warp_kinematics import CameraRig, HandModel, pose_prims
from .warp_sdf import FAR, NUM_CAPS, NUM_POLYS, POLY_VERTS, hand_bbox, segment_distance

wp.set_module_options({"enable_backward": False, "max_unroll": 4})

vec8f = wp.types.vector(length=8, dtype=wp.float32)



@wp.struct
class CompactPrims:
    caps: wp.array3d(dtype=vec8f)  # (P, C, 15)
    polys: wp.array3d(dtype=vec8f)  # (P, C, 2)
    poly_r: wp.array3d(dtype=wp.float32)  # (P, C, 2)
    bbox: wp.array2d(dtype=wp.vec4)  # (P, C): xmin, ymin, xmax, ymax, radii included
    num_caps: int  # 15, passed at run time so that loops over primitives stay rolled
    num_polys: int  # 2


@wp.kernel
def compact_prims_kernel(
    poses: wp.array2d(dtype=wp.float64), hand: HandModel, rig: CameraRig, prims: CompactPrims
):
    p, c = wp.tid()
    h = pose_prims(poses, p, hand, rig, c)
    for i in range(NUM_CAPS):
        abx = h.bx[i] - h.ax[i]
        aby = h.by[i] - h.ay[i]
        prims.caps[p, c, i] = vec8f(h.ax[i], h.ay[i], abx, aby, abx * abx + aby * aby, h.r[i], 0.0, 0.0)
    for k in range(NUM_POLYS):
        b = k * POLY_VERTS
        prims.polys[p, c, k] = vec8f(h.px[b], h.py[b], h.px[b + 1], h.py[b + 1],
                                     h.px[b + 2], h.py[b + 2], h.px[b + 3], h.py[b + 3])
        prims.poly_r[p, c, k] = h.pr[k]
    prims.bbox[p, c] = hand_bbox(h)


@wp.func
def capsule_distance(q: vec8f, px: float, py: float) -> float:
    """Implicit distance of capsule record q at (px, py), as ``warp_sdf.capsule_sdf``."""
    dx = px - q[0]
    dy = py - q[1]
    t = float(0.0)
    if q[4] > 0.0:
        t = wp.clamp((dx * q[2] + dy * q[3]) / q[4], 0.0, 1.0)
    ex = px - (q[0] + t * q[2])
    ey = py - (q[1] + t * q[3])
    return wp.sqrt(ex * ex + ey * ey) - q[5]


@wp.func
def polygon_distance(q: vec8f, radius: float, px: float, py: float) -> float:
    """Implicit distance of polygon record q rounded by radius, as ``warp_sdf.polygon_sdf``."""
    best = float(FAR)
    inside = int(0)
    for i in range(POLY_VERTS):
        j = (i + 1) % POLY_VERTS
        ax = q[2 * i]
        ay = q[2 * i + 1]
        bx = q[2 * j]
        by = q[2 * j + 1]
        best = wp.min(best, segment_distance(px, py, ax, ay, bx, by))
        if (ay > py) != (by > py):
            x_cross = ax + (py - ay) * (bx - ax) / (by - ay)
            if px < x_cross:
                inside = 1 - inside
    if inside == 1:
        best = -best
    return best - radius


@wp.func
def prim_distance(prims: CompactPrims, p: int, c: int, i: int, px: float, py: float) -> float:
    """Primitive i (capsules first, then polygons) at (px, py)."""
    if i < prims.num_caps:
        return capsule_distance(prims.caps[p, c, i], px, py)
    k = i - prims.num_caps
    return polygon_distance(prims.polys[p, c, k], prims.poly_r[p, c, k], px, py)


@wp.func
def centre_test(prims: CompactPrims, p: int, c: int, px: float, py: float, reach: float) -> wp.vec2:
    """(R at (px, py), mask of the primitives within ``reach`` there, as a float-cast int)."""
    best = float(FAR)
    mask = int(0)
    for i in range(prims.num_caps + prims.num_polys):
        d = prim_distance(prims, p, c, i, px, py)
        best = wp.min(best, d)
        if d <= reach:
            mask = mask | (1 << i)
    return wp.vec2(best, float(mask))


@wp.func
def mask_below(prims: CompactPrims, p: int, c: int, px: float, py: float, reach: float) -> int:
    mask = int(0)
    for i in range(prims.num_caps + prims.num_polys):
        if prim_distance(prims, p, c, i, px, py) <= reach:
            mask = mask | (1 << i)
    return mask


@wp.func
def masked_sdf(prims: CompactPrims, p: int, c: int, mask: int, px: float, py: float, stop_below: float) -> float:
    """R at (px, py) over the primitives in mask, returning once R < stop_below."""
    best = float(FAR)
    for i in range(prims.num_caps + prims.num_polys):
        if ((mask >> i) & 1) == 1:
            best = wp.min(best, prim_distance(prims, p, c, i, px, py))
            if best < stop_below:
                return best
    return best


@wp.func
def rendered_sums(prims: CompactPrims, p: int, c: int, frame: FrameTables, group: int, groups: int, sub: int,
                  width: int) -> wp.vec2d:
    """(sum of D, count) over the rendered pixels of this group's coarse bbox tiles."""
    box = prims.bbox[p, c]
    fx0 = bbox_edge(wp.ceil(box[0]), 0.0, float(frame.width))
    fx1 = bbox_edge(wp.floor(box[2]), -1.0, float(frame.width - 1))
    fy0 = bbox_edge(wp.ceil(box[1]), 0.0, float(frame.height))
    fy1 = bbox_edge(wp.floor(box[3]), -1.0, float(frame.height - 1))
    acc = wp.vec2d()
    if fx0 <= fx1 and fy0 <= fy1:
        x0 = int(fx0)
        x1 = int(fx1)
        y0 = int(fy0)
        y1 = int(fy1)
        span = TILE * frame.coarse
        tiles_x = (x1 - x0) // span + 1
        tiles = tiles_x * ((y1 - y0) // span + 1)
        for t in range(group, tiles, groups):
            u0 = x0 + (t % tiles_x) * span
            v0 = y0 + (t // tiles_x) * span
            u1 = wp.min(u0 + span - 1, x1)
            v1 = wp.min(v0 + span - 1, y1)
            half = half_diagonal(u0, v0, u1, v1)
            test = centre_test(prims, p, c, 0.5 * float(u0 + u1), 0.5 * float(v0 + v1), half + TILE_EPS)
            centre = test[0]
            if centre < -half - TILE_EPS:
                if sub == 0:
                    acc += wp.vec2d(tile_box_sum(frame.sat, c, u0, v0, u1, v1),
                                    wp.float64((u1 - u0 + 1) * (v1 - v0 + 1)))
            elif centre <= half + TILE_EPS:
                near = int(test[1])
                tw = u1 - u0 + 1
                for k in range(sub, tw * (v1 - v0 + 1), width):
                    u = u0 + k % tw
                    v = v0 + k // tw
                    if masked_sdf(prims, p, c, near, float(u), float(v), 0.0) < 0.0:
                        acc += wp.vec2d(wp.float64(frame.dist[c, v, u]), wp.float64(1.0))
    return acc


@wp.func
def camera_sums(prims: CompactPrims, p: int, c: int, frame: FrameTables, group: int, groups: int, sub: int,
                width: int) -> wp.vec2d:
    """(sum of max(R, 0), count with R < 0) over the silhouette pixels of this group's coarse tiles."""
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
        cu = 0.5 * float(u0 + u1)
        cv = 0.5 * float(v0 + v1)
        centre = centre_test(prims, p, c, cu, cv, -FAR)[0]
        if centre < -half - TILE_EPS:
            if sub == 0:
                acc += wp.vec2d(wp.float64(0.0), wp.float64(end - start))
        else:
            # a primitive further than R(c) + 2h from the centre is beaten everywhere in the tile
            near = mask_below(prims, p, c, cu, cv, centre + 2.0 * half + TILE_EPS)
            for s in range(start + sub, end, width):
                packed = frame.sil_pixels[c, s]
                sdf = masked_sdf(prims, p, c, near, float(packed % frame.width), float(packed // frame.width), 0.0)
                if sdf < 0.0:
                    acc += wp.vec2d(wp.float64(0.0), wp.float64(1.0))
                else:
                    acc += wp.vec2d(wp.float64(sdf), wp.float64(0.0))
    return acc


@wp.func
def lane_sums(prims: CompactPrims, p: int, c: int, frame: FrameTables, metric: int, lane: int, lanes: int,
              width: int) -> wp.vec4d:
    group = lane // width
    sub = lane % width
    groups = lanes // width
    part = wp.vec4d()
    if metric != METRIC_HALF_CAMERA:
        r = rendered_sums(prims, p, c, frame, group, groups, sub, width)
        part[0] = r[0]
        part[1] = r[1]
    if metric != METRIC_HALF_RENDERED:
        s = camera_sums(prims, p, c, frame, group, groups, sub, width)
        part[2] = s[0]
        part[3] = s[1]
    return part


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
    part = lane_sums(prims, p, c, frame, metric, lane, wp.block_dim(), group_width)
    sums = wp.tile_extract(wp.tile_sum(wp.tile(part, preserve_type=True)), 0)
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
    part = lane_sums(prims, p, c, frame, metric, 0, 1, 1)
    out[c, p] = finish_distance(part, frame, c, metric, w1, w2, empty_penalty)


# The two halves in launches of their own ("compact-split"): each kernel holds
# one pass's code only, and the four sums meet in a (C, P, 4) buffer that a
# thread per (candidate, camera) turns into the distance.


@wp.kernel
def compact_rendered_kernel(prims: CompactPrims, frame: FrameTables, group_width: int,
                            sums: wp.array3d(dtype=wp.float64)):
    p, c, lane = wp.tid()
    lanes = wp.block_dim()
    part = rendered_sums(prims, p, c, frame, lane // group_width, lanes // group_width, lane % group_width,
                         group_width)
    total = wp.tile_extract(wp.tile_sum(wp.tile(part, preserve_type=True)), 0)
    if lane == 0:
        sums[c, p, 0] = total[0]
        sums[c, p, 1] = total[1]


@wp.kernel
def compact_camera_kernel(prims: CompactPrims, frame: FrameTables, group_width: int,
                          sums: wp.array3d(dtype=wp.float64)):
    p, c, lane = wp.tid()
    lanes = wp.block_dim()
    part = camera_sums(prims, p, c, frame, lane // group_width, lanes // group_width, lane % group_width,
                       group_width)
    total = wp.tile_extract(wp.tile_sum(wp.tile(part, preserve_type=True)), 0)
    if lane == 0:
        sums[c, p, 2] = total[0]
        sums[c, p, 3] = total[1]


@wp.kernel
def compact_finish_kernel(sums: wp.array3d(dtype=wp.float64), frame: FrameTables, metric: int, w1: float,
                          w2: float, empty_penalty: float, out: wp.array2d(dtype=wp.float32)):
    p, c = wp.tid()
    s = wp.vec4d(sums[c, p, 0], sums[c, p, 1], sums[c, p, 2], sums[c, p, 3])
    out[c, p] = finish_distance(s, frame, c, metric, w1, w2, empty_penalty)


def launch_compact_split(prims: CompactPrims, frame: FrameTables, metric: int, weights: tuple[float, float],
                         empty_penalty: float, group_width: int, sums, out, block_dim: int, device) -> None:
    """Both halves as launches of their own (only the one a half metric needs), then the finish."""
    dim = (out.shape[1], out.shape[0])
    if metric != int(METRIC_HALF_CAMERA):
        wp.launch_tiled(compact_rendered_kernel, dim=dim, inputs=[prims, frame, group_width], outputs=[sums],
                        block_dim=block_dim, device=device)
    if metric != int(METRIC_HALF_RENDERED):
        wp.launch_tiled(compact_camera_kernel, dim=dim, inputs=[prims, frame, group_width], outputs=[sums],
                        block_dim=block_dim, device=device)
    wp.launch(compact_finish_kernel, dim=dim, inputs=[sums, frame, metric, weights[0], weights[1], empty_penalty],
              outputs=[out], device=device)


def compact_buffers(num_poses: int, num_cameras: int, device) -> CompactPrims:
    prims = CompactPrims()
    with wp.ScopedDevice(device):
        prims.caps = wp.zeros((num_poses, num_cameras, 15), dtype=vec8f)
        prims.polys = wp.zeros((num_poses, num_cameras, 2), dtype=vec8f)
        prims.poly_r = wp.zeros((num_poses, num_cameras, 2), dtype=wp.float32)
        prims.bbox = wp.zeros((num_poses, num_cameras), dtype=wp.vec4)
    prims.num_caps = 15
    prims.num_polys = 2
    return prims
