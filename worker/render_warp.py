"""Batched 2D render + chamfer in Warp: one thread per (candidate, camera).

Reproduces ``common.render.reference_distances`` without ever drawing a full
image.  The work per thread scales with the pixels that can matter
(DESIGN.md section 5):

- d_half(rendered, camera) walks only the candidate's bounding box, in 4x4
  tiles.  R is 1-Lipschitz, so with the tile's half-diagonal h the value at
  the tile centre decides whole tiles (R(c) < -h: all inside, every primitive
  further than h from c: all outside); only boundary tiles are tested per
  pixel, and then only against primitives that can reach the tile.
- d_half(camera, rendered) walks only the camera's silhouette pixels, grouped
  by 4x4 image tile in ``set_frame``: a tile deep inside the rendering adds
  nothing, elsewhere each pixel is tested against the primitives that can be
  nearest in that tile (d_i(c) <= R(c) + 2h), stopping at the first that
  covers it (max(R, 0) is then 0).

The same kernel source runs on Warp's CPU device and on CUDA.
"""
from __future__ import annotations

import numpy as np
import warp as wp

from common.render import (
    METRICS,
    NUM_CAPSULES,
    NUM_POLYGONS,
    POLYGON_VERTICES,
    ChamferSettings,
    check_shape,
    camera_distance_transform,
    check_primitives,
)

TILE = wp.constant(4)
# margin on the Lipschitz tile tests so float32 rounding at the tile centre can
# never decide a tile that a per-pixel test would decide differently
TILE_EPS = wp.constant(1.0e-3)

METRIC_CHAMFER = wp.constant(METRICS.index("chamfer"))
METRIC_HALF_RENDERED = wp.constant(METRICS.index("half_rendered"))
METRIC_HALF_CAMERA = wp.constant(METRICS.index("half_camera"))
METRIC_SSD = wp.constant(METRICS.index("ssd"))
NUM_CAPS = wp.constant(NUM_CAPSULES)
NUM_POLYS = wp.constant(NUM_POLYGONS)
POLY_VERTS = wp.constant(POLYGON_VERTICES)
NUM_PRIMS = wp.constant(NUM_CAPSULES + NUM_POLYGONS)
ALL_PRIMS = wp.constant((1 << (NUM_CAPSULES + NUM_POLYGONS)) - 1)


@wp.func
def segment_distance(px: float, py: float, ax: float, ay: float, bx: float, by: float) -> float:
    """Distance of (px, py) to segment a-b; a == b is a point."""
    abx = bx - ax
    aby = by - ay
    length2 = abx * abx + aby * aby
    t = float(0.0)
    if length2 > 0.0:
        t = wp.clamp(((px - ax) * abx + (py - ay) * aby) / length2, 0.0, 1.0)
    dx = px - (ax + t * abx)
    dy = py - (ay + t * aby)
    return wp.sqrt(dx * dx + dy * dy)


@wp.func
def polygon_signed_distance(
    polys: wp.array4d(dtype=wp.float32), p: int, c: int, k: int, px: float, py: float
) -> float:
    """Signed distance to polygon k of (p, c), negative inside (even-odd rule)."""
    best = float(1.0e30)
    inside = int(0)
    base = k * POLY_VERTS
    for i in range(POLY_VERTS):
        j = (i + 1) % POLY_VERTS
        ax = polys[p, c, base + i, 0]
        ay = polys[p, c, base + i, 1]
        bx = polys[p, c, base + j, 0]
        by = polys[p, c, base + j, 1]
        best = wp.min(best, segment_distance(px, py, ax, ay, bx, by))
        # half-open straddle test: zero-length and horizontal edges never cross
        if (ay > py) != (by > py):
            x_cross = ax + (py - ay) * (bx - ax) / (by - ay)
            if px < x_cross:
                inside = 1 - inside
    if inside == 1:
        return -best
    return best


@wp.func
def primitive_sdf(
    caps: wp.array4d(dtype=wp.float32),
    polys: wp.array4d(dtype=wp.float32),
    poly_r: wp.array3d(dtype=wp.float32),
    p: int,
    c: int,
    i: int,
    px: float,
    py: float,
) -> float:
    """Implicit distance of primitive i (capsules first, then polygons)."""
    if i < NUM_CAPS:
        d = segment_distance(px, py, caps[p, c, i, 0], caps[p, c, i, 1], caps[p, c, i, 2], caps[p, c, i, 3])
        return d - caps[p, c, i, 4]
    k = i - NUM_CAPS
    return polygon_signed_distance(polys, p, c, k, px, py) - poly_r[p, c, k]


@wp.func
def hand_sdf(
    caps: wp.array4d(dtype=wp.float32),
    polys: wp.array4d(dtype=wp.float32),
    poly_r: wp.array3d(dtype=wp.float32),
    p: int,
    c: int,
    mask: int,
    px: float,
    py: float,
    stop_below: float,
) -> float:
    """R at (px, py) over the primitives in mask, returning early once R < stop_below."""
    best = float(1.0e30)
    for i in range(NUM_PRIMS):
        if ((mask >> i) & 1) == 1:
            best = wp.min(best, primitive_sdf(caps, polys, poly_r, p, c, i, px, py))
            if best < stop_below:
                return best
    return best


@wp.func
def reaching_mask(
    caps: wp.array4d(dtype=wp.float32),
    polys: wp.array4d(dtype=wp.float32),
    poly_r: wp.array3d(dtype=wp.float32),
    p: int,
    c: int,
    px: float,
    py: float,
    reach: float,
) -> int:
    """Bit i set where primitive i is within `reach` of (px, py) (1-Lipschitz)."""
    mask = int(0)
    for i in range(NUM_PRIMS):
        if primitive_sdf(caps, polys, poly_r, p, c, i, px, py) <= reach:
            mask = mask | (1 << i)
    return mask


@wp.func
def bbox_edge(value: float, lower: float, upper: float) -> float:
    return wp.min(wp.max(value, lower), upper)


@wp.kernel
def chamfer_kernel(
    caps: wp.array4d(dtype=wp.float32),
    polys: wp.array4d(dtype=wp.float32),
    poly_r: wp.array3d(dtype=wp.float32),
    dist_camera: wp.array3d(dtype=wp.float32),
    sil_pixels: wp.array3d(dtype=wp.int32),
    sil_count: wp.array(dtype=wp.int32),
    sil_tiles: wp.array3d(dtype=wp.int32),
    sil_tile_count: wp.array(dtype=wp.int32),
    metric: int,
    w1: float,
    w2: float,
    empty_penalty: float,
    out: wp.array2d(dtype=wp.float32),
):
    p, c = wp.tid()
    height = dist_camera.shape[1]
    width = dist_camera.shape[2]

    # bounding box of every primitive grown by its radius; outside it R >= 0
    xmin = float(1.0e30)
    ymin = float(1.0e30)
    xmax = float(-1.0e30)
    ymax = float(-1.0e30)
    for i in range(NUM_CAPS):
        r = caps[p, c, i, 4]
        xmin = wp.min(xmin, wp.min(caps[p, c, i, 0], caps[p, c, i, 2]) - r)
        xmax = wp.max(xmax, wp.max(caps[p, c, i, 0], caps[p, c, i, 2]) + r)
        ymin = wp.min(ymin, wp.min(caps[p, c, i, 1], caps[p, c, i, 3]) - r)
        ymax = wp.max(ymax, wp.max(caps[p, c, i, 1], caps[p, c, i, 3]) + r)
    for k in range(NUM_POLYS):
        r = poly_r[p, c, k]
        for j in range(POLY_VERTS):
            x = polys[p, c, k * POLY_VERTS + j, 0]
            y = polys[p, c, k * POLY_VERTS + j, 1]
            xmin = wp.min(xmin, x - r)
            xmax = wp.max(xmax, x + r)
            ymin = wp.min(ymin, y - r)
            ymax = wp.max(ymax, y + r)
    # clip in float first so off-image or huge coordinates cannot overflow int()
    fx0 = bbox_edge(wp.ceil(xmin), 0.0, float(width))
    fx1 = bbox_edge(wp.floor(xmax), -1.0, float(width - 1))
    fy0 = bbox_edge(wp.ceil(ymin), 0.0, float(height))
    fy1 = bbox_edge(wp.floor(ymax), -1.0, float(height - 1))

    want_rendered = metric != METRIC_HALF_CAMERA
    want_camera = metric != METRIC_HALF_RENDERED

    rendered_count = int(0)
    rendered_sum = wp.float64(0.0)
    if want_rendered and fx0 <= fx1 and fy0 <= fy1:
        x0 = int(fx0)
        x1 = int(fx1)
        y0 = int(fy0)
        y1 = int(fy1)
        for ty in range(y0, y1 + 1, TILE):
            ty1 = wp.min(ty + TILE - 1, y1)
            for tx in range(x0, x1 + 1, TILE):
                tx1 = wp.min(tx + TILE - 1, x1)
                cx = 0.5 * float(tx + tx1)
                cy = 0.5 * float(ty + ty1)
                hx = 0.5 * float(tx1 - tx)
                hy = 0.5 * float(ty1 - ty)
                h = wp.sqrt(hx * hx + hy * hy)
                # early exit once R(c) < -h: interior tiles cost a primitive or two
                centre = hand_sdf(caps, polys, poly_r, p, c, ALL_PRIMS, cx, cy, -h - TILE_EPS)
                if centre < -h - TILE_EPS:
                    for v in range(ty, ty1 + 1):
                        for u in range(tx, tx1 + 1):
                            rendered_sum += wp.float64(dist_camera[c, v, u])
                    rendered_count += (tx1 - tx + 1) * (ty1 - ty + 1)
                elif centre <= h + TILE_EPS:
                    mask = reaching_mask(caps, polys, poly_r, p, c, cx, cy, h + TILE_EPS)
                    for v in range(ty, ty1 + 1):
                        for u in range(tx, tx1 + 1):
                            if hand_sdf(caps, polys, poly_r, p, c, mask, float(u), float(v), 0.0) < 0.0:
                                rendered_count += 1
                                rendered_sum += wp.float64(dist_camera[c, v, u])

    # silhouette pixels, tile by tile: sum of max(R, 0), and how many are rendered
    camera_sum = wp.float64(0.0)
    both_count = int(0)
    n_sil = sil_count[c]
    if want_camera:
        for t in range(sil_tile_count[c]):
            tx = sil_tiles[c, t, 0]
            ty = sil_tiles[c, t, 1]
            start = sil_tiles[c, t, 2]
            count = sil_tiles[c, t, 3]
            tx1 = wp.min(tx + TILE - 1, width - 1)
            ty1 = wp.min(ty + TILE - 1, height - 1)
            cx = 0.5 * float(tx + tx1)
            cy = 0.5 * float(ty + ty1)
            hx = 0.5 * float(tx1 - tx)
            hy = 0.5 * float(ty1 - ty)
            h = wp.sqrt(hx * hx + hy * hy)
            # exact min unless it is already below -h (then the tile is inside)
            centre = hand_sdf(caps, polys, poly_r, p, c, ALL_PRIMS, cx, cy, -h - TILE_EPS)
            if centre < -h - TILE_EPS:
                both_count += count
            else:
                # a primitive further than R(c) + 2h from c is beaten everywhere in the tile
                mask = reaching_mask(caps, polys, poly_r, p, c, cx, cy, centre + 2.0 * h + TILE_EPS)
                for s in range(start, start + count):
                    px = float(sil_pixels[c, s, 0])
                    py = float(sil_pixels[c, s, 1])
                    sdf = hand_sdf(caps, polys, poly_r, p, c, mask, px, py, 0.0)
                    if sdf < 0.0:
                        both_count += 1
                    else:
                        camera_sum += wp.float64(sdf)

    term_rendered = wp.float64(empty_penalty)
    if rendered_count > 0:
        term_rendered = rendered_sum / wp.float64(rendered_count)
    term_camera = wp.float64(0.0)
    if n_sil > 0:
        term_camera = camera_sum / wp.float64(n_sil)

    result = wp.float64(0.0)
    if metric == METRIC_SSD:
        # |rendered XOR sil| = |rendered| + |sil| - 2 |rendered AND sil|
        result = wp.float64(rendered_count + n_sil - 2 * both_count)
    elif metric == METRIC_HALF_RENDERED:
        result = wp.float64(w1) * term_rendered
    elif metric == METRIC_HALF_CAMERA:
        result = wp.float64(w2) * term_camera
    else:
        result = wp.float64(w1) * term_rendered + wp.float64(w2) * term_camera
    out[c, p] = wp.float32(result)


def silhouette_tiles(sil: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Silhouette pixels grouped by TILE x TILE image tile.

    Returns pixels (N, 2) int32 ``(u, v)`` ordered tile by tile, and tiles
    (T, 4) int32 ``(u0, v0, start, count)``: the tile's first pixel and its
    slice of ``pixels``.
    """
    v, u = np.nonzero(sil)
    tiles_across = -(-sil.shape[1] // TILE)
    tile_id = (v // TILE) * tiles_across + (u // TILE)
    order = np.argsort(tile_id, kind="stable")
    pixels = np.stack([u[order], v[order]], axis=1).astype(np.int32)
    ids, start, count = np.unique(tile_id[order], return_index=True, return_counts=True)
    tiles = np.stack(
        [(ids % tiles_across) * TILE, (ids // tiles_across) * TILE, start, count], axis=1
    ).astype(np.int32)
    return pixels.reshape(-1, 2), tiles.reshape(-1, 4)


class WarpChamfer:
    """Distances of batches of rendered candidates to one frame's silhouettes.

    ``set_frame`` once per frame (camera distance transforms and silhouette
    pixel lists), then ``evaluate`` once per filter iteration.  Buffers are
    kept between calls and only grow.
    """

    def __init__(
        self,
        image_size: tuple[int, int],
        settings: ChamferSettings | None = None,
        device: str = "cpu",
        max_candidates: int = 256,
        num_cameras: int = 1,
    ) -> None:
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.settings = ChamferSettings() if settings is None else settings
        self.device = wp.get_device(device)
        self.penalty = self.settings.penalty_for(self.image_size)
        self.metric = METRICS.index(self.settings.metric)
        self.num_cameras_ = 0
        width, height = self.image_size
        with wp.ScopedDevice(self.device):
            self._dist = wp.full((num_cameras, height, width), self.penalty, dtype=wp.float32)
            self._sil_pixels = wp.zeros((num_cameras, 1, 2), dtype=wp.int32)
            self._sil_count = wp.zeros(num_cameras, dtype=wp.int32)
            self._sil_tiles = wp.zeros((num_cameras, 1, 4), dtype=wp.int32)
            self._sil_tile_count = wp.zeros(num_cameras, dtype=wp.int32)
            self._allocate_batch(max_candidates, num_cameras)

    def _allocate_batch(self, num_candidates: int, num_cameras: int) -> None:
        self._caps = wp.zeros((num_candidates, num_cameras, NUM_CAPSULES, 5), dtype=wp.float32)
        self._polys = wp.zeros(
            (num_candidates, num_cameras, NUM_POLYGONS * POLYGON_VERTICES, 2), dtype=wp.float32
        )
        self._poly_r = wp.zeros((num_candidates, num_cameras, NUM_POLYGONS), dtype=wp.float32)
        self._out = wp.zeros((num_cameras, num_candidates), dtype=wp.float32)

    def set_frame(self, sils: np.ndarray) -> None:
        """Upload one frame: sils (C, H, W) bool, one silhouette per camera."""
        width, height = self.image_size
        check_shape("sils", sils, (None, height, width))
        sils = np.asarray(sils, dtype=bool)
        num_cameras = sils.shape[0]
        dist = np.stack([camera_distance_transform(s, self.penalty) for s in sils])
        lists = [silhouette_tiles(s) for s in sils]
        counts = np.array([len(px) for px, _ in lists], dtype=np.int32)
        tile_counts = np.array([len(t) for _, t in lists], dtype=np.int32)
        pixels = np.zeros((num_cameras, max(1, int(counts.max(initial=0))), 2), dtype=np.int32)
        tiles = np.zeros((num_cameras, max(1, int(tile_counts.max(initial=0))), 4), dtype=np.int32)
        for c, (px, t) in enumerate(lists):
            pixels[c, : len(px)] = px
            tiles[c, : len(t)] = t
        with wp.ScopedDevice(self.device):
            self._dist = wp.array(dist, dtype=wp.float32)
            self._sil_pixels = wp.array(pixels, dtype=wp.int32)
            self._sil_count = wp.array(counts, dtype=wp.int32)
            self._sil_tiles = wp.array(tiles, dtype=wp.int32)
            self._sil_tile_count = wp.array(tile_counts, dtype=wp.int32)
        self.num_cameras_ = num_cameras

    def adopt_frame(self, other: "WarpChamfer") -> None:
        """Use the frame ``other`` uploaded (same device, read-only in the kernel),
        so several instances can evaluate slices of one batch in parallel threads."""
        if other.device != self.device or other.image_size != self.image_size:
            raise ValueError("adopt_frame: instances differ in device or image size")
        self._dist, self._sil_pixels, self._sil_count = other._dist, other._sil_pixels, other._sil_count
        self._sil_tiles, self._sil_tile_count = other._sil_tiles, other._sil_tile_count
        self.num_cameras_ = other.num_cameras_

    def evaluate(self, caps: np.ndarray, polys: np.ndarray, poly_r: np.ndarray) -> np.ndarray:
        """Distances (C, P) float32 of P candidates' primitives to the frame."""
        if self.num_cameras_ == 0:
            raise RuntimeError("WarpChamfer.evaluate called before set_frame")
        num_candidates, num_cameras = check_primitives(caps, polys, poly_r)
        if num_cameras != self.num_cameras_:
            raise ValueError(
                f"caps: expected {self.num_cameras_} cameras (from set_frame), got {num_cameras}"
            )
        with wp.ScopedDevice(self.device):
            if self._caps.shape[:2] != (num_candidates, num_cameras):
                self._allocate_batch(num_candidates, num_cameras)
            self._caps.assign(np.ascontiguousarray(caps, dtype=np.float32))
            self._polys.assign(
                np.ascontiguousarray(polys, dtype=np.float32).reshape(self._polys.shape)
            )
            self._poly_r.assign(np.ascontiguousarray(poly_r, dtype=np.float32))
            self.launch()
            return self._out.numpy()

    def launch(self) -> None:
        """Run the kernel on the buffers already uploaded (no host transfer)."""
        num_candidates, num_cameras = self._caps.shape[:2]
        wp.launch(
            chamfer_kernel,
            dim=(num_candidates, num_cameras),
            inputs=[
                self._caps,
                self._polys,
                self._poly_r,
                self._dist,
                self._sil_pixels,
                self._sil_count,
                self._sil_tiles,
                self._sil_tile_count,
                self.metric,
                float(self.settings.w1),
                float(self.settings.w2),
                float(self.penalty),
            ],
            outputs=[self._out],
            device=self.device,
        )


def warp_distances(
    caps: np.ndarray,
    polys: np.ndarray,
    poly_r: np.ndarray,
    sils: np.ndarray,
    settings: ChamferSettings | None = None,
    device: str = "cpu",
) -> np.ndarray:
    """One-shot Warp counterpart of ``common.render.reference_distances``: (C, P) float32."""
    check_shape("sils", sils, (None, None, None))
    height, width = np.shape(sils)[1:]
    num_candidates, num_cameras = check_primitives(caps, polys, poly_r)
    chamfer = WarpChamfer((width, height), settings, device, num_candidates, num_cameras)
    chamfer.set_frame(sils)
    return chamfer.evaluate(caps, polys, poly_r)
