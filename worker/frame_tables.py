"""Per-frame lookup tables of the camera silhouettes, built on the host once per frame.

- ``dist``: the camera distance transform D (C, H, W) float32, as the reference.
- ``sat``: its summed-area table (C, H + 1, W + 1) in float64, so that a tile
  fully inside a rendering adds sum(D) over the tile with four reads; float64
  keeps the difference of two large prefix sums exact to ~1e-8 px.
- silhouette pixels in a two-level tiling: ``sil_pixels`` (C, N) int32
  packed as ``u | v << 16`` (``PIXEL_SHIFT``: a shift and a mask to unpack on
  the device, where ``v * W + u`` took an integer division by the width),
  ordered by coarse tile, then by TILE x TILE fine
  tile; ``sil_tiles`` (C, T) of fine tiles ``(u0, v0, start, count)`` (a slice
  of the pixels) and ``sil_coarse`` (C, K) of coarse tiles ``(u0, v0, first,
  count)`` (a slice of the fine tiles).  A coarse tile is ``coarse`` x
  ``coarse`` fine tiles; coarse = 1 makes the two levels one.
- ``sil_coarse_at`` (C, rows x ``coarse_across``) int32: for every coarse tile
  of the image, row by row, its index in ``sil_coarse``, -1 where it holds no
  silhouette pixel.
- patches of the silhouette (``silhouette_patches``): the pixels of a
  PATCH_WIDTH x TILE block (two fine tiles side by side, at most a warp's
  PATCH_PIXELS), a slice of ``sil_pixels``; ``sil_patch_ranges`` (C, G) ``(start, count)``,
  ``sil_patch_discs`` (C, G) ``(cx, cy, radius, 0)``: the centre of the
  pixels' bounding box and the largest distance of a pixel from it (the
  camera half of ``chamfer_cuda``'s patch layout decides a patch at that centre);
  ``sil_pixel_patch`` (C, N) int32: each silhouette pixel's patch.

Buffers have fixed capacity (every pixel could be a silhouette pixel), so a new
frame is copied into the same device memory and a captured CUDA graph that
reads them stays valid across frames.
"""
from __future__ import annotations

import cv2
import numpy as np
import warp as wp

from common.render import camera_distance_transform, check_shape

from . import distance_transform

# a silhouette pixel in ``sil_pixels``: u | v << PIXEL_SHIFT in an int32, so
# images up to MAX_IMAGE_SIDE px a side (the sweep packs its tiles' origins so too)
PIXEL_SHIFT = wp.constant(16)
PIXEL_MASK = wp.constant(0xFFFF)
MAX_IMAGE_SIDE = 32767

TILE_SIZE = 4
TILE = wp.constant(TILE_SIZE)
# a patch: two fine tiles side by side, at most one warp's worth of pixels (the default width)
PATCH_WIDTH = 2 * TILE_SIZE
PATCH_PIXELS = PATCH_WIDTH * TILE_SIZE


@wp.struct
class FrameTables:
    dist: wp.array3d(dtype=wp.float32)
    sat: wp.array3d(dtype=wp.float64)
    sil_pixels: wp.array2d(dtype=wp.int32)
    sil_count: wp.array(dtype=wp.int32)
    sil_tiles: wp.array2d(dtype=wp.vec4i)
    sil_coarse: wp.array2d(dtype=wp.vec4i)
    sil_coarse_count: wp.array(dtype=wp.int32)
    sil_coarse_at: wp.array2d(dtype=wp.int32)
    sil_patch_ranges: wp.array2d(dtype=wp.vec2i)
    sil_patch_discs: wp.array2d(dtype=wp.vec4)
    sil_patch_count: wp.array(dtype=wp.int32)
    sil_pixel_patch: wp.array2d(dtype=wp.int32)
    coarse: int  # fine tiles per coarse tile side
    coarse_across: int  # coarse tiles per image row
    width: int
    height: int


@wp.func
def tile_box_sum(sat: wp.array3d(dtype=wp.float64), c: int, u0: int, v0: int, u1: int, v1: int) -> wp.float64:
    """sum of D over pixels [u0, u1] x [v0, v1] from the summed-area table."""
    return sat[c, v1 + 1, u1 + 1] - sat[c, v0, u1 + 1] - sat[c, v1 + 1, u0] + sat[c, v0, u0]


@wp.func
def span_shift(span: int) -> int:
    """The least shift with 1 << shift >= span: log2 of a tile span (a power of
    two: ``WarpPoseChamfer`` checks), or of the power of two at or above a
    row's words in the raster layouts' bands."""
    shift = int(0)
    while (1 << shift) < span:
        shift += 1
    return shift


class TilingOrder:
    """The walk order of every pixel of a W x H image: coarse tile by coarse
    tile, fine tile by fine tile within one, row by row within a fine tile.
    Fixed by the image size and ``coarse``, so a frame's tile lists are a
    gather of its silhouette in this order (no sort per frame)."""

    def __init__(self, width: int, height: int, coarse: int = 1) -> None:
        self.width, self.height, self.coarse = int(width), int(height), int(coarse)
        self.span = TILE_SIZE * self.coarse
        self.fine_across = -(-self.width // TILE_SIZE)
        self.coarse_across = -(-self.width // self.span)
        v, u = np.divmod(np.arange(self.width * self.height), self.width)
        fine_id = (v // TILE_SIZE) * self.fine_across + (u // TILE_SIZE)
        coarse_id = (v // self.span) * self.coarse_across + (u // self.span)
        order = np.lexsort((fine_id, coarse_id))  # stable: raster order within a fine tile
        # v * W + u of each pixel in walk order, as the platform's index type: a
        # gather with int32 indices converts them first, and took twice as long
        self.packed = order.astype(np.intp)
        self.codes = (u[order] | (v[order] << PIXEL_SHIFT)).astype(np.int32)  # u | v << 16, the same order
        self.fine_id = fine_id[order].astype(np.int32)

    def tiles(self, sil: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(pixels (N,) int32 packed ``u | v << 16``, fine tiles (T, 4), coarse tiles
        (K, 4)) of ``sil`` (H, W) bool, as ``silhouette_tiles`` describes them."""
        keep = np.take(np.asarray(sil, dtype=bool).ravel(), self.packed)
        packed = self.codes[keep]
        fine = self.fine_id[keep]
        starts = _run_starts(fine)
        ids = fine[starts].astype(np.int64)
        fu, fv = ids % self.fine_across, ids // self.fine_across
        fine_tiles = np.stack([fu * TILE_SIZE, fv * TILE_SIZE,
                               starts, np.diff(np.append(starts, len(fine)))], axis=1).astype(np.int32)
        # each fine tile's coarse tile, from its own position (not a second gather of every pixel)
        fine_coarse = (fv // self.coarse) * self.coarse_across + fu // self.coarse
        first = _run_starts(fine_coarse)
        cids = fine_coarse[first]
        coarse_tiles = np.stack([(cids % self.coarse_across) * self.span, (cids // self.coarse_across) * self.span,
                                 first, np.diff(np.append(first, len(starts)))], axis=1).astype(np.int32)
        return packed, fine_tiles.reshape(-1, 4), coarse_tiles.reshape(-1, 4)


def _run_starts(ids: np.ndarray) -> np.ndarray:
    """Indices where a run of equal values in ``ids`` begins."""
    if len(ids) == 0:
        return np.zeros(0, dtype=np.int64)
    return np.flatnonzero(np.concatenate(([True], ids[1:] != ids[:-1])))


def check_patch_width(width: int) -> int:
    """A patch's width: a power of two of at least TILE px (so that a coarse tile
    of at least its width holds whole patches)."""
    width = int(width)
    if width < TILE_SIZE or width & (width - 1):
        raise ValueError(f"patch width: expected a power of two of at least {TILE_SIZE} px, got {width}")
    return width


def silhouette_patches(packed: np.ndarray, fine_tiles: np.ndarray, width: int = PATCH_WIDTH,
                       ) -> tuple[np.ndarray, np.ndarray]:
    """The silhouette's patches from its tile lists (``TilingOrder.tiles``):
    ranges (G, 2) int32 ``(start, count)`` of ``packed`` and discs (G, 4)
    float32 ``(cx, cy, radius, 0)``.  A patch is the fine tiles of one
    ``width`` x TILE block of the image (``check_patch_width``) that follow
    each other in the walk order: all of the block's where the coarse tiles
    are at least ``width`` wide (their span and ``width`` are powers of two, so
    the block lies in one coarse tile) or are the fine tiles themselves (the
    order is then row by row), so its pixels are one slice.  The radius is
    exact for the pixels' integer coordinates (float64, then rounded up to
    float32).  (``frame_patches``: the same for many cameras in one pass.)"""
    return frame_patches([(packed, fine_tiles)], width)[0]


def frame_patches(lists: list[tuple[np.ndarray, np.ndarray]], width: int = PATCH_WIDTH,
                  ) -> list[tuple[np.ndarray, np.ndarray]]:
    """``silhouette_patches`` of each camera's (pixels, fine tiles) in ``lists``,
    computed over all of them at once (a frame's numpy calls once, not once a
    camera: 5 cameras of 128 px took 0.66 ms camera by camera, 0.26 in one pass on the 2-core machine)."""
    check_patch_width(width)
    fines = [np.asarray(fine).reshape(-1, 4).astype(np.int64) for _, fine in lists]
    sizes = np.array([len(packed) for packed, _ in lists], dtype=np.int64)
    base = np.concatenate(([0], np.cumsum(sizes)[:-1]))
    empty = (np.zeros((0, 2), dtype=np.int32), np.zeros((0, 4), dtype=np.float32))
    if sum(len(f) for f in fines) == 0:
        return [empty for _ in lists]
    # one run of fine tiles a patch, never across two cameras
    key = np.concatenate([(f[:, 1] // TILE_SIZE) * (MAX_IMAGE_SIDE + 1) + f[:, 0] // width
                          + c * (MAX_IMAGE_SIDE + 1) ** 2 for c, f in enumerate(fines)])
    tile_start = np.concatenate([f[:, 2] + base[c] for c, f in enumerate(fines)])
    first = _run_starts(key)
    start = tile_start[first]
    end = np.append(start[1:], base[-1] + sizes[-1])
    packed = np.concatenate([np.asarray(p) for p, _ in lists])
    u = (packed & PIXEL_MASK).astype(np.float64)
    v = (packed >> PIXEL_SHIFT).astype(np.float64)
    count = end - start
    cx = 0.5 * (np.minimum.reduceat(u, start) + np.maximum.reduceat(u, start))
    cy = 0.5 * (np.minimum.reduceat(v, start) + np.maximum.reduceat(v, start))
    offset2 = (u - np.repeat(cx, count)) ** 2 + (v - np.repeat(cy, count)) ** 2
    exact = np.sqrt(np.maximum.reduceat(offset2, start))
    radius = exact.astype(np.float32)
    radius = np.where(radius < exact, np.nextafter(radius, np.float32(np.inf)), radius)
    discs = np.stack([cx, cy, radius, np.zeros_like(cx)], axis=1).astype(np.float32)
    # each camera's patches: those whose first tile is one of its tiles
    camera_of = np.repeat(np.arange(len(lists)), [len(f) for f in fines])[first]
    out = []
    for c in range(len(lists)):
        mine = camera_of == c
        out.append((np.stack([start[mine] - base[c], count[mine]], axis=1).astype(np.int32).reshape(-1, 2),
                    discs[mine].reshape(-1, 4)))
    return out


def silhouette_tiles(sil: np.ndarray, coarse: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Silhouette pixels grouped by TILE x TILE fine tile within coarse tiles.

    Returns pixels (N, 2) int32 ``(u, v)`` ordered coarse tile by coarse tile
    and, within one, fine tile by fine tile; fine tiles (T, 4) int32 ``(u0,
    v0, start, count)``: the tile's first pixel and its slice of ``pixels``;
    coarse tiles (K, 4) int32 ``(u0, v0, first, count)``: their slice of the
    fine tiles.  (``TilingOrder`` gives the same for many frames of one size.)
    """
    height, width = np.shape(sil)
    packed, fine, coarse_tiles = TilingOrder(width, height, coarse).tiles(sil)
    pixels = np.stack([packed & PIXEL_MASK, packed >> PIXEL_SHIFT], axis=1).astype(np.int32).reshape(-1, 2)
    return pixels, fine, coarse_tiles


def summed_area_table(dist: np.ndarray) -> np.ndarray:
    """S (H + 1, W + 1) float64 with S[y, x] = sum of dist[:y, :x] (accumulated in
    double by cv2.integral, ~5x faster than two numpy cumsums)."""
    return cv2.integral(np.ascontiguousarray(dist, dtype=np.float32), sdepth=cv2.CV_64F)


class SilhouetteFrame:
    """Device buffers of ``FrameTables`` for C cameras of one image size.

    ``on_device``: compute the distance transform and the summed-area table
    with the kernels of ``distance_transform`` instead of on the host; None means on CUDA devices
    only (on Warp's CPU device the host's scipy and OpenCV are faster).
    ``patches``: build the silhouette's patches too (the patch layouts read
    them; 0.26 ms a frame of 5 cameras at 128 px on the host, 1.1 at 384); without, their
    tables hold one entry a camera and no patch.
    """

    def __init__(
        self, image_size: tuple[int, int], num_cameras: int, penalty: float, device, coarse: int = 1,
        on_device: bool | None = None, patches: bool = False,
    ) -> None:
        width, height = int(image_size[0]), int(image_size[1])
        self.image_size = (width, height)
        self.num_cameras = int(num_cameras)
        self.penalty = float(penalty)
        self.device = wp.get_device(device)
        self.coarse = int(coarse)
        self.patches = bool(patches)
        if self.coarse < 1:
            raise ValueError(f"coarse: expected at least 1, got {coarse}")
        if max(width, height) > MAX_IMAGE_SIDE:
            raise ValueError(f"image size: the silhouette tables take up to {MAX_IMAGE_SIDE} px a side, "
                             f"got {width}x{height}")
        tiles = -(-width // TILE_SIZE) * -(-height // TILE_SIZE)
        t = FrameTables()
        with wp.ScopedDevice(self.device):
            t.dist = wp.full((num_cameras, height, width), self.penalty, dtype=wp.float32)
            t.sat = wp.zeros((num_cameras, height + 1, width + 1), dtype=wp.float64)
            t.sil_pixels = wp.zeros((num_cameras, width * height), dtype=wp.int32)
            t.sil_count = wp.zeros(num_cameras, dtype=wp.int32)
            t.sil_tiles = wp.zeros((num_cameras, tiles), dtype=wp.vec4i)
            t.sil_coarse = wp.zeros((num_cameras, tiles), dtype=wp.vec4i)
            t.sil_coarse_count = wp.zeros(num_cameras, dtype=wp.int32)
            # at most one patch a fine tile
            patch_slots = tiles if self.patches else 1
            t.sil_patch_ranges = wp.zeros((num_cameras, patch_slots), dtype=wp.vec2i)
            t.sil_patch_discs = wp.zeros((num_cameras, patch_slots), dtype=wp.vec4)
            t.sil_patch_count = wp.zeros(num_cameras, dtype=wp.int32)
            t.sil_pixel_patch = wp.zeros((num_cameras, width * height if self.patches else 1), dtype=wp.int32)
        self._order = TilingOrder(width, height, self.coarse)
        cells = self._order.coarse_across * -(-height // self._order.span)
        with wp.ScopedDevice(self.device):
            t.sil_coarse_at = wp.full((num_cameras, cells), -1, dtype=wp.int32)
        self._host_at = np.full((num_cameras, cells), -1, dtype=np.int32)
        self._host_lists = (np.zeros(t.sil_pixels.shape, dtype=np.int32),
                            np.zeros((*t.sil_tiles.shape, 4), dtype=np.int32),
                            np.zeros((*t.sil_coarse.shape, 4), dtype=np.int32))
        self._host_patches = (np.zeros((*t.sil_patch_ranges.shape, 2), dtype=np.int32),
                              np.zeros((*t.sil_patch_discs.shape, 4), dtype=np.float32),
                              np.zeros(t.sil_pixel_patch.shape, dtype=np.int32))
        t.coarse = self.coarse
        t.coarse_across = self._order.coarse_across
        t.width = width
        t.height = height
        self.tables = t
        fits = max(width, height) <= 16384  # the int32 squared distances of row_distance_kernel
        self.on_device = (self.device.is_cuda and fits) if on_device is None else bool(on_device)
        if self.on_device and not fits:
            raise ValueError(f"on_device: images up to 16384 px a side, got {width}x{height}")
        if self.on_device:
            with wp.ScopedDevice(self.device):
                self._sils = wp.zeros((num_cameras, height, width), dtype=wp.uint8)
                self._col = wp.zeros((num_cameras, height, width), dtype=wp.int32)
        self.loaded = False

    def upload(self, sils: np.ndarray, rendered_to: np.ndarray | None = None) -> None:
        """Copy one frame's silhouettes (C, H, W) bool into the device tables.

        ``rendered_to``: the silhouettes (C, H, W) that the rendered half's
        distances are measured to, where they are not ``sils`` (the camera
        half's pixels): a silhouette before pixels that no model explains were
        taken out of it (``common.wrist.cut_beyond_wrist``), so that the model
        drawn over them is not counted off the silhouette."""
        width, height = self.image_size
        check_shape("sils", sils, (self.num_cameras, height, width))
        sils = np.asarray(sils, dtype=bool)
        # the silhouettes of the distance transform (the rendered half's)
        measured = sils
        if rendered_to is not None:
            check_shape("rendered_to", rendered_to, (self.num_cameras, height, width))
            measured = np.asarray(rendered_to, dtype=bool)
        t = self.tables
        # the kernels read only the listed prefix of each camera's rows, so the
        # host copies are reused as they are, not cleared
        pixels, tiles, coarse = self._host_lists
        counts = np.zeros(self.num_cameras, dtype=np.int32)
        coarse_counts = np.zeros(self.num_cameras, dtype=np.int32)
        patch_counts = np.zeros(self.num_cameras, dtype=np.int32)
        ranges, discs, pixel_patch = self._host_patches
        at = self._host_at
        at.fill(-1)
        span = self._order.span
        lists = []
        for c, sil in enumerate(sils):
            px, fine, tl = self._order.tiles(sil)
            pixels[c, : len(px)] = px
            tiles[c, : len(fine)] = fine
            coarse[c, : len(tl)] = tl
            counts[c], coarse_counts[c] = len(px), len(tl)
            lists.append((px, fine))
            at[c, (tl[:, 1] // span) * self._order.coarse_across + tl[:, 0] // span] = np.arange(len(tl))
        if self.patches:
            for c, (patch_ranges, patch_discs) in enumerate(frame_patches(lists)):
                ranges[c, : len(patch_ranges)] = patch_ranges
                discs[c, : len(patch_discs)] = patch_discs
                patch_counts[c] = len(patch_ranges)
                pixel_patch[c, : counts[c]] = np.repeat(np.arange(len(patch_ranges), dtype=np.int32),
                                                        patch_ranges[:, 1])
            t.sil_patch_ranges.assign(ranges)
            t.sil_patch_discs.assign(discs)
            t.sil_patch_count.assign(patch_counts)
            t.sil_pixel_patch.assign(pixel_patch)
        # every host -> device copy before the distance kernels are queued: a
        # copy from pageable memory waits for the work queued before it
        t.sil_count.assign(counts)
        t.sil_pixels.assign(pixels)
        t.sil_tiles.assign(tiles)
        t.sil_coarse.assign(coarse)
        t.sil_coarse_count.assign(coarse_counts)
        t.sil_coarse_at.assign(at)
        if self.on_device:
            counts_to = t.sil_count
            if measured is not sils:
                counts_to = wp.array(measured.reshape(self.num_cameras, -1).sum(axis=1).astype(np.int32),
                                     dtype=wp.int32, device=self.device)
            self._sils.assign(measured.astype(np.uint8))
            C = self.num_cameras
            far = width + height  # beyond any real distance: far^2 > W^2 + H^2
            wp.launch(distance_transform.column_distance_kernel, dim=(C, width), inputs=[self._sils, far], outputs=[self._col],
                      device=self.device)
            wp.launch(distance_transform.row_distance_kernel, dim=(C, height, width), inputs=[self._col, counts_to, self.penalty],
                      outputs=[t.dist], device=self.device)
            wp.launch(distance_transform.sat_rows_kernel, dim=(C, height), inputs=[t.dist], outputs=[t.sat], device=self.device)
            wp.launch(distance_transform.sat_columns_kernel, dim=(C, width + 1), inputs=[t.sat], device=self.device)
        else:
            dist = np.stack([camera_distance_transform(s, self.penalty) for s in measured])
            t.dist.assign(dist)
            t.sat.assign(np.stack([summed_area_table(d) for d in dist]))
        self.loaded = True
