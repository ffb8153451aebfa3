"""Poses in, distances out: forward kinematics, projection, render and chamfer in one launch.

``WarpPoseChamfer`` computes what ``LocalEvaluator(backend="numpy")`` computes
(``pose_primitives`` then ``reference_distances``), with the hand shape and the
cameras resident on the device, so an iteration uploads only the poses
(P x 27 float64) and downloads only the distances (C x P float32).

On CUDA, upload + launch + download are captured once per batch size as a CUDA
graph and replayed; the frame tables keep their device memory across frames
(``frame_tables``), so a graph stays valid from frame to frame.
"""
from __future__ import annotations

import os

import numpy as np
import warp as wp

from common.camera import Camera, rig_image_size
from common.hand import HandShape
from common.pose import NUM_DOF
from common.primitives import Primitives
from common.render import METRICS, ChamferSettings, check_shape

from .block_chamfer import (
    default_block_dim,
    default_coarse,
    default_layout,
    launch_chamfer,
    mask_band_rows,
    row_stride,
    pose_chamfer_kernel,
    pixels_chamfer_kernel,
    pose_chamfer_serial_kernel,
    prims_chamfer_kernel,
    prims_chamfer_serial_kernel,
    sums_finish_kernel,
    uses_blocks,
)
from .compact_chamfer import compact_buffers, compact_chamfer_kernel, compact_chamfer_serial_kernel, \
    compact_prims_kernel, joint_records_kernel, launch_compact_split
from .frame_tables import MAX_IMAGE_SIDE, TILE_SIZE, SilhouetteFrame
from .raster_rows import ITEMS, ROW_WORDS, SCRATCH_WORDS, SHARED_BAND
from .patch_walk import PATCH_BLOCK_KERNELS, PATCH_CAMERA_KERNELS, patch_serial_kernel
from .split_halves import launch_raster_halves, sil_camera_kernel
from .raster_walk import BAND_WORDS, QUEUE, masked_block_kernel, masked_serial_kernel, vote_block_kernel
from .sweep_chamfer import AHEAD, LISTS, PLAIN, RASTER, SPANS, SWEEP_BLOCK_KERNELS, sweep_ahead_kernel, \
    sweep_chamfer_serial_kernel, sweep_part_kernel, sweep_part_serial_kernel
from .warp_kinematics import NUM_JOINTS, CameraRig, HandModel, camera_rig, digit_joints_kernel, hand_model, pose_prims

# forward-only kernels: no adjoint code to generate and compile
wp.set_module_options({"enable_backward": False})

# the sweep's tiles decided a lane each, AHEAD at a time (``sweep_ahead_kernel``)
AHEAD_LAYOUTS = ("sweep-ahead", "sweep-lists")
# the sweep's walk (``sweep_chamfer_kernel``) and its modes: "-sil" takes a
# tile's silhouette pixels from their lists, "-spans" the rendered half by rows
SWEEP_LAYOUTS = {"sweep": 0, "sweep-sil": int(LISTS), "sweep-spans": int(SPANS),
                 "sweep-spans-sil": int(SPANS) | int(LISTS), "sweep-raster": int(RASTER),
                 "sweep-raster-sil": int(RASTER) | int(LISTS),
                 "sweep-raster-sil-plain": int(RASTER) | int(LISTS) | int(PLAIN)}
# the layouts whose rendered half is a bitmask of the rows (``raster_rows``);
# "-mask" keeps it for the camera half too (``raster_walk``)
MASK_LAYOUT = "sweep-raster-mask"
# the same with the queue in a warp's registers, by votes and shuffles (CUDA, one warp a block)
VOTE_LAYOUT = "sweep-raster-vote"
MASK_LAYOUTS = (MASK_LAYOUT, VOTE_LAYOUT)
# the camera half by the silhouette's 8 x 4 patches, each decided by one lane
# (``patch_walk``): their pixels a patch at a time, or a round of patches' at a
# time (the walk: 0 or 1), in one launch or each half in its own ("-split")
PATCH_LAYOUTS = {"sweep-raster-patch": 0, "sweep-raster-patch-pixels": 1,
                 "sweep-raster-patch-split": 0, "sweep-raster-patch-pixels-split": 1}
# the raster layouts whose halves are launches of their own (``split_halves``): their camera half's kernel
SPLIT_CAMERA_KERNELS = {"sweep-raster-sil-split": sil_camera_kernel,
                        "sweep-raster-patch-split": PATCH_CAMERA_KERNELS[0],
                        "sweep-raster-patch-pixels-split": PATCH_CAMERA_KERNELS[1]}
SIL_SPLIT_LAYOUT = "sweep-raster-sil-split"
RASTER_LAYOUTS = ("sweep-raster", "sweep-raster-sil", "sweep-raster-sil-plain", SIL_SPLIT_LAYOUT, *MASK_LAYOUTS,
                  *PATCH_LAYOUTS)
LAYOUTS = ("tiles", "pixels", "compact", "compact-split", *SWEEP_LAYOUTS, SIL_SPLIT_LAYOUT, *MASK_LAYOUTS,
           *PATCH_LAYOUTS, *AHEAD_LAYOUTS)
# the records' kinematics (``WarpPoseChamfer.records``)
RECORDS_PATHS = ("pose", "joints")


@wp.kernel
def pose_prims_kernel(
    poses: wp.array2d(dtype=wp.float64),
    hand: HandModel,
    rig: CameraRig,
    caps: wp.array4d(dtype=wp.float32),
    polys: wp.array4d(dtype=wp.float32),
    poly_r: wp.array3d(dtype=wp.float32),
):
    p, c = wp.tid()
    h = pose_prims(poses, p, hand, rig, c)
    for i in range(15):
        caps[p, c, i, 0] = h.ax[i]
        caps[p, c, i, 1] = h.ay[i]
        caps[p, c, i, 2] = h.bx[i]
        caps[p, c, i, 3] = h.by[i]
        caps[p, c, i, 4] = h.r[i]
    for j in range(8):
        polys[p, c, j, 0] = h.px[j]
        polys[p, c, j, 1] = h.py[j]
    poly_r[p, c, 0] = h.pr[0]
    poly_r[p, c, 1] = h.pr[1]


def checked_poses(poses) -> np.ndarray:
    """``poses`` as a numeric array (float32 stays float32: the one conversion to
    float64 is the copy into the batch's buffer), refused if a value is not
    finite.  (4096 float32 poses: about 30 us on the 2-core machine with that
    copy, against 78 for a converted copy, its check and a second copy.)"""
    poses = np.asarray(poses)
    if poses.dtype.kind not in "fiu":
        poses = np.asarray(poses, dtype=np.float64)
    if not np.isfinite(poses).all():
        raise ValueError("poses: contains non-finite values")
    return poses


class WarpPoseChamfer:
    """Distances (C, P) of batches of poses to one frame's silhouettes.

    ``set_frame`` once per frame, ``evaluate_poses`` once per filter iteration.
    ``block_dim`` is the threads per (candidate, camera) and ``coarse`` the fine
    tiles per side of a thread's work unit; None picks the device's default
    (``block_chamfer``).  ``use_graphs`` None means: on CUDA devices only.
    ``fused`` False splits the launch in two, forward kinematics once per
    (candidate, camera) into a device buffer, then the block kernel reading
    it, instead of every lane of a block projecting the hand itself; None
    reads ``PHALANX_FUSED`` (default 1), so a GPU session can compare both.
    ``layout`` is how a block's lanes share the work: ``tiles`` (a lane walks
    whole tiles), ``pixels`` (lanes in groups of ``group_width``, a group
    decides a coarse tile together and shares its pixels; always two
    launches) or ``compact`` (the pixels split with the primitives read from
    a device buffer and rolled loops, ``compact_chamfer``) or
    ``compact-split`` (the same with each chamfer half in a launch of its
    own) or ``sweep`` (a block decides each tile with a lane per primitive
    and shares its pixels, ``sweep_chamfer``) or ``sweep-ahead`` (the same
    tiles and pixels, each lane deciding a tile of its own, up to 32 at a
    time, at most 32 lanes; on the CPU without blocks the sweep itself) or
    ``sweep-lists`` (sweep-ahead with each tile's silhouette pixels taken from
    their list, a lane each, and fully inside tiles from the summed-area
    table) or ``sweep-raster``, ``sweep-raster-sil`` (the rendered half from a
    bitmask of the rows, ``raster_rows``) or ``sweep-raster-mask`` (the bitmask
    kept for the camera half too, ``raster_walk``) or ``sweep-raster-patch``
    (the camera half by the silhouette's patches, ``patch_walk``; with its
    variants in PATCH_LAYOUTS, and the "-split" layouts each half a launch of
    its own, ``split_halves``); None picks the device's default
    (``block_chamfer.default_layout``: sweep-raster-mask on the CPU; on CUDA
    sweep-raster-patch up to 256 px a side, sweep-raster-sil above;
    ``PHALANX_LAYOUT`` overrides it).
    """

    def __init__(
        self,
        shape: HandShape,
        cameras: list[Camera],
        settings: ChamferSettings | None = None,
        device: str = "cpu",
        block_dim: int | None = None,
        use_graphs: bool | None = None,
        coarse: int | None = None,
        fused: bool | None = None,
        layout: str | None = None,
        group_width: int | None = None,
        parts: int | None = None,
    ) -> None:
        self.image_size = rig_image_size(cameras)
        self.shape = shape
        self.cameras = list(cameras)
        self.settings = ChamferSettings() if settings is None else settings
        self.device = wp.get_device(device)
        self.layout = default_layout(self.device, self.image_size) if layout is None else str(layout)
        if self.layout not in LAYOUTS:
            raise ValueError(f"layout: expected one of {LAYOUTS}, got {self.layout!r}")
        self.block_dim = default_block_dim(self.device, self.layout) if block_dim is None else int(block_dim)
        if self.block_dim < 1:
            raise ValueError(f"block_dim: expected at least 1, got {self.block_dim}")
        self.use_graphs = self.device.is_cuda if use_graphs is None else bool(use_graphs and self.device.is_cuda)
        self.penalty = self.settings.penalty_for(self.image_size)
        self.metric = METRICS.index(self.settings.metric)
        with wp.ScopedDevice(self.device):
            self._hand = hand_model(shape, self.device)
            self._rig = camera_rig(self.cameras, self.device)
        self.coarse = default_coarse(self.device, self.layout, self.image_size) if coarse is None else int(coarse)
        # the environment's split applies to the sweep layout only; an explicit one must fit the layout
        self.parts = (int(os.environ.get("PHALANX_PARTS", "1")) if self.layout == "sweep" else 1) \
            if parts is None else int(parts)
        if self.parts < 1 or (self.parts > 1 and self.layout != "sweep"):
            raise ValueError(f"parts: expected 1, or at least 1 with the sweep layout, got {self.parts}")
        if self.layout.startswith("sweep") and (self.coarse < 1 or self.coarse & (self.coarse - 1)):
            raise ValueError(f"coarse: the {self.layout} layout needs a power of two, got {self.coarse}")
        if self.layout.startswith("sweep") and max(self.image_size) > MAX_IMAGE_SIDE:
            # a decision packs a tile's origin as u0 | v0 << 16 in an int32
            raise ValueError(f"image size: the {self.layout} layout takes up to {MAX_IMAGE_SIDE} px a side, "
                             f"got {self.image_size[0]}x{self.image_size[1]}")
        if self.layout in AHEAD_LAYOUTS and self.block_dim > int(AHEAD):
            raise ValueError(f"block_dim: the {self.layout} layout takes at most {int(AHEAD)} lanes, "
                             f"got {self.block_dim}")
        if self.layout in RASTER_LAYOUTS and self.block_dim < int(ITEMS) \
                and (self.block_dim > 1 or self.device.is_cuda):
            # a lane counts each piece's rows (``raster_rows.mark_band``); refused
            # on the CPU too, where cpu blocks may be turned on after this
            raise ValueError(f"block_dim: the {self.layout} layout takes blocks of one lane or of at least "
                             f"{int(ITEMS)}, got {self.block_dim}")
        if self.layout in MASK_LAYOUTS:
            self._check_mask_band()
        if self.layout == VOTE_LAYOUT and uses_blocks(self.device, self.block_dim) and self.block_dim != 32:
            # the votes and shuffles of one warp (``raster_walk.vote_tile``); a CPU block cannot vote
            raise ValueError(f"block_dim: the {self.layout} layout takes one lane, or a warp of 32 lanes on CUDA, "
                             f"got {self.block_dim}")
        if self.layout == VOTE_LAYOUT and uses_blocks(self.device, self.block_dim) and not self.device.is_cuda:
            raise ValueError(f"block_dim: the {self.layout} layout's warp votes run on CUDA only; on the CPU it "
                             f"takes one lane, got {self.block_dim}")
        # the records' kinematics: a thread a (candidate, camera) all through
        # ("pose"), or the joints a thread a (candidate, digit) first, then the
        # projection a (candidate, camera) ("joints"): an A/B for the GPU
        self.records = os.environ.get("PHALANX_RECORDS", "pose")
        if self.records not in RECORDS_PATHS:
            raise ValueError(f"PHALANX_RECORDS: expected one of {RECORDS_PATHS}, got {self.records!r}")
        self.fused = os.environ.get("PHALANX_FUSED", "1") != "0" if fused is None else bool(fused)
        if self.layout != "tiles":
            self.fused = False
        self.group_width = min(self.block_dim, int(os.environ.get("PHALANX_GROUP", "32"))) \
            if group_width is None else int(group_width)
        if self.group_width < 1 or self.block_dim % self.group_width:
            raise ValueError(f"group_width: expected a divisor of block_dim {self.block_dim}, got {self.group_width}")
        self._prims = None
        self._compact = None
        self._joints = None
        self.frame = SilhouetteFrame(self.image_size, len(self.cameras), self.penalty, self.device, self.coarse,
                                     patches=self.layout in PATCH_LAYOUTS)
        self._poses = None
        self._out = None
        self._host_poses = None
        self._host_out = None
        self._graph = None
        self._graph_key = None
        self._sums = None
        self._kept_batches: dict[int, dict] = {}

    @property
    def num_cameras(self) -> int:
        return len(self.cameras)

    def set_frame(self, sils: np.ndarray) -> None:
        """Upload one frame: sils (C, H, W) bool, one silhouette per camera."""
        self.frame.upload(sils)

    def adopt_frame(self, other: "WarpPoseChamfer") -> None:
        """Read the frame tables ``other`` uploaded (same device and rig; the kernel
        only reads them), so several instances can split one batch over threads."""
        if other.device != self.device or other.image_size != self.image_size \
                or other.num_cameras != self.num_cameras or other.coarse != self.coarse \
                or (self.layout in PATCH_LAYOUTS and not other.frame.patches):
            raise ValueError("adopt_frame: instances differ in device, image size, camera count or tiling, or "
                             "the frame has no silhouette patches for this layout")
        self.frame = other.frame

    def evaluate_poses(self, poses: np.ndarray) -> np.ndarray:
        """Distances (C, P) float32 of poses (P, 27) to the current frame."""
        if not self.frame.loaded:
            raise RuntimeError("WarpPoseChamfer.evaluate_poses called before set_frame")
        check_shape("poses", poses, (None, NUM_DOF))
        # checked before any buffer is made or written: a refused batch leaves the kept ones as they were
        poses = checked_poses(poses)
        num_poses = len(poses)
        if num_poses == 0:
            return np.zeros((self.num_cameras, 0), dtype=np.float32)
        self._ensure_buffers(num_poses)
        if not self.use_graphs:
            self._poses.assign(np.asarray(poses, dtype=np.float64))
            self.launch()
            # on the CPU numpy() is a view of the buffer the next launch overwrites
            return self._out.numpy().copy()
        self._host_poses.numpy()[...] = poses  # converted to float64 in the copy
        # the frame object itself, not its id: the key keeps it alive, so a later
        # frame can never reuse its address and match a graph captured on it
        key = (num_poses, self.frame)
        if self._graph_key != key:
            self._capture(key)
        wp.capture_launch(self._graph)
        wp.synchronize_device(self.device)
        return self._host_out.numpy().copy()

    def primitives(self, poses: np.ndarray) -> Primitives:
        """The pixel primitives the kernel renders for poses (P, 27), as
        ``common.primitives.pose_primitives`` returns them (for tests and overlays)."""
        check_shape("poses", poses, (None, NUM_DOF))
        num_poses, num_cameras = len(poses), self.num_cameras
        with wp.ScopedDevice(self.device):
            poses_dev = wp.array(np.asarray(poses, dtype=np.float64), dtype=wp.float64)
            caps = wp.zeros((num_poses, num_cameras, 15, 5), dtype=wp.float32)
            polys = wp.zeros((num_poses, num_cameras, 8, 2), dtype=wp.float32)
            poly_r = wp.zeros((num_poses, num_cameras, 2), dtype=wp.float32)
            wp.launch(pose_prims_kernel, dim=(num_poses, num_cameras),
                      inputs=[poses_dev, self._hand, self._rig], outputs=[caps, polys, poly_r])
        return Primitives(caps.numpy(), polys.numpy().reshape(num_poses, num_cameras, 2, 4, 2), poly_r.numpy())

    # the raster layouts' band: scratch words a (candidate, camera), at most so
    # many words a row (``raster_rows``; a test narrows them to reach the band
    # and column-chunk loops on small images)
    raster_words = (SCRATCH_WORDS, ROW_WORDS)
    # the mask layout's band (``raster_walk``): words of the scratch band and of
    # its shared copy, a whole number of silhouette tile rows (a test narrows it)
    mask_words = int(BAND_WORDS)

    def _scratch_words(self) -> tuple[int, int]:
        """(scratch words a (candidate, camera), at most so many words a row) of
        this layout's band, checked: (0, 0) where the layout keeps no bitmask."""
        if self.layout in MASK_LAYOUTS:
            self._check_mask_band()
            return self.mask_words, 0
        if self.layout in RASTER_LAYOUTS:
            self._check_raster_band()
            return self.raster_words
        return 0, 0

    def _check_raster_band(self) -> None:
        """The raster layouts' band: at least one row of ``row_words`` words (a
        row takes the power of two at or above them)."""
        scratch_words, row_words = self.raster_words
        if row_words < 1 or scratch_words < row_stride(row_words):
            raise ValueError(f"raster_words: a band of {scratch_words} words holds no row of {row_words} words")
        if SHARED_BAND and scratch_words > SCRATCH_WORDS:
            # PHALANX_BAND=shared: a block's band is a shared array of SCRATCH_WORDS words
            raise ValueError(f"raster_words: PHALANX_BAND=shared holds at most {SCRATCH_WORDS} words, "
                             f"got {scratch_words}")

    def _check_mask_band(self) -> None:
        """The mask layout's limits: a band of whole tile rows of the widest box
        (the image's width) in ``mask_words``, and a queue of two blocks."""
        blocks = uses_blocks(self.device, self.block_dim)
        if blocks and self.block_dim > int(QUEUE) // 2:
            raise ValueError(f"block_dim: the {self.layout} layout takes at most {int(QUEUE) // 2} lanes, "
                             f"got {self.block_dim}")
        if not 0 < self.mask_words <= int(BAND_WORDS):
            raise ValueError(f"mask_words: expected 1 to {int(BAND_WORDS)}, got {self.mask_words}")
        rows = mask_band_rows(self.image_size[0], self.mask_words)
        span = TILE_SIZE * self.coarse
        if rows < span:
            raise ValueError(f"image size: the {self.layout} layout's band of {self.mask_words} words holds "
                             f"{rows} rows of a {self.image_size[0]} px wide image, fewer than its {span} px tiles; "
                             f"{self._coarser_hint(rows)}")

    @staticmethod
    def _coarser_hint(rows: int) -> str:
        """What to do where a band holds fewer rows than a tile: the largest
        power-of-two coarse whose tiles fit, or another layout."""
        if rows < TILE_SIZE:
            return "the image is too wide for this layout: use sweep-raster-sil"
        return f"use coarse {1 << int(np.log2(rows // TILE_SIZE))} or less"

    # what belongs to one batch size; a tracker alternates between its particle
    # batch and the single pose of each frame's estimate, so the last few sizes
    # keep their buffers and captured graphs instead of re-making them each time
    _BATCH_STATE = ("_poses", "_out", "_compact", "_joints", "_sums", "_prims", "_host_poses", "_host_out", "_graph",
                    "_graph_key")
    BATCH_SIZES_KEPT = 4

    def _ensure_buffers(self, num_poses: int) -> None:
        if self._poses is not None and self._poses.shape[0] == num_poses:
            return
        kept = self._kept_batches
        if self._poses is not None:
            kept[self._poses.shape[0]] = {name: getattr(self, name, None) for name in self._BATCH_STATE}
            while len(kept) > self.BATCH_SIZES_KEPT:
                kept.pop(next(iter(kept)))
        if num_poses in kept:
            for name, value in kept.pop(num_poses).items():
                setattr(self, name, value)
            return
        with wp.ScopedDevice(self.device):
            self._poses = wp.zeros((num_poses, NUM_DOF), dtype=wp.float64)
            self._out = wp.zeros((self.num_cameras, num_poses), dtype=wp.float32)
            if self.layout.startswith("compact") or self.layout.startswith("sweep"):
                words = self._scratch_words()
                if num_poses * self.num_cameras * words[0] >= 2 ** 31:
                    # the kernels index the scratch with int32
                    raise ValueError(f"batch: {num_poses} poses x {self.num_cameras} cameras x {words[0]} scratch "
                                     f"words exceed the {self.layout} layout's 2^31 words; split the batch")
                self._compact = compact_buffers(num_poses, self.num_cameras, self.device, *words)
                self._joints = wp.zeros((num_poses, int(NUM_JOINTS)) if self.records == "joints" else (1, 1),
                                        dtype=wp.vec3d)
                # zeros: a half the metric leaves out adds nothing
                self._sums = wp.zeros((self.num_cameras, num_poses, self.parts, 4), dtype=wp.float64)
            elif not self.fused:
                self._prims = (
                    wp.zeros((num_poses, self.num_cameras, 15, 5), dtype=wp.float32),
                    wp.zeros((num_poses, self.num_cameras, 8, 2), dtype=wp.float32),
                    wp.zeros((num_poses, self.num_cameras, 2), dtype=wp.float32),
                )
        if self.use_graphs:
            # page-locked host buffers: the only host memory a graph may copy
            self._host_poses = wp.zeros((num_poses, NUM_DOF), dtype=wp.float64, device="cpu", pinned=True)
            self._host_out = wp.zeros((self.num_cameras, num_poses), dtype=wp.float32, device="cpu", pinned=True)
        self._graph_key = None

    def _capture(self, key) -> None:
        # an eager run first loads the module, which a capture cannot do
        wp.copy(self._poses, self._host_poses)
        self.launch()
        with wp.ScopedCapture(device=self.device) as capture:
            wp.copy(self._poses, self._host_poses)
            self.launch()
            wp.copy(self._host_out, self._out)
        self._graph = capture.graph
        self._graph_key = key

    def launch(self) -> None:
        """Run the kernel on the poses already on the device (no host transfer)."""
        frame_inputs = [self.frame.tables, self.metric, float(self.settings.w1), float(self.settings.w2),
                        float(self.penalty)]
        dim = (self._poses.shape[0], self.num_cameras)
        if self.fused:
            launch_chamfer(pose_chamfer_kernel, pose_chamfer_serial_kernel, dim,
                           [self._poses, self._hand, self._rig, *frame_inputs], self._out,
                           self.block_dim, self.device)
            return
        blocks = uses_blocks(self.device, self.block_dim)
        if self._compact is not None and self.records == "joints":
            wp.launch(digit_joints_kernel, dim=(dim[0], 5), inputs=[self._poses, self._hand], outputs=[self._joints],
                      device=self.device)
            wp.launch(joint_records_kernel, dim=dim,
                      inputs=[self._poses, self._joints, self._hand, self._rig, self._compact], device=self.device)
        elif self._compact is not None:
            wp.launch(compact_prims_kernel, dim=dim, inputs=[self._poses, self._hand, self._rig, self._compact],
                      device=self.device)
        if self.layout in AHEAD_LAYOUTS and blocks:
            wp.launch_tiled(sweep_ahead_kernel, dim=dim,
                            inputs=[self._compact, *frame_inputs, int(self.layout == "sweep-lists")],
                            outputs=[self._out], block_dim=self.block_dim, device=self.device)
        elif self.layout in AHEAD_LAYOUTS:
            # one-lane blocks (the CPU): deciding ahead is the sweep itself
            wp.launch(sweep_chamfer_serial_kernel, dim=dim, inputs=[self._compact, *frame_inputs, 0],
                      outputs=[self._out], device=self.device)
        elif self.layout in MASK_LAYOUTS:
            launch_chamfer(vote_block_kernel if self.layout == VOTE_LAYOUT else masked_block_kernel,
                           masked_serial_kernel, dim, [self._compact, *frame_inputs, 0], self._out, self.block_dim,
                           self.device)
        elif blocks and self.layout in SPLIT_CAMERA_KERNELS:
            launch_raster_halves(SPLIT_CAMERA_KERNELS[self.layout], self._compact, self.frame.tables, self.metric,
                                 (float(self.settings.w1), float(self.settings.w2)), float(self.penalty), self._sums,
                                 self._out, self.block_dim, self.device)
        elif self.layout == SIL_SPLIT_LAYOUT:
            # one-lane blocks (the CPU): one walk does both halves
            wp.launch(sweep_chamfer_serial_kernel, dim=dim,
                      inputs=[self._compact, *frame_inputs, SWEEP_LAYOUTS["sweep-raster-sil"]], outputs=[self._out],
                      device=self.device)
        elif self.layout in PATCH_LAYOUTS:
            launch_chamfer(PATCH_BLOCK_KERNELS[PATCH_LAYOUTS[self.layout]], patch_serial_kernel, dim,
                           [self._compact, *frame_inputs, 0], self._out, self.block_dim, self.device)
        elif self.layout in SWEEP_LAYOUTS and self.parts == 1:
            launch_chamfer(SWEEP_BLOCK_KERNELS[SWEEP_LAYOUTS[self.layout]], sweep_chamfer_serial_kernel, dim,
                           [self._compact, *frame_inputs, SWEEP_LAYOUTS[self.layout]], self._out, self.block_dim,
                           self.device)
        elif self.layout in SWEEP_LAYOUTS:
            launch_chamfer(sweep_part_kernel, sweep_part_serial_kernel, (*dim, self.parts),
                           [self._compact, self.frame.tables, self.metric, self.parts, SWEEP_LAYOUTS[self.layout]],
                           self._sums, self.block_dim, self.device)
            wp.launch(sums_finish_kernel, dim=dim, inputs=[self._sums, *frame_inputs], outputs=[self._out],
                      device=self.device)
        elif blocks and self.layout == "compact-split":
            launch_compact_split(self._compact, self.frame.tables, self.metric,
                                 (float(self.settings.w1), float(self.settings.w2)), float(self.penalty),
                                 self.group_width, self._sums, self._out, self.block_dim, self.device)
        elif self.layout.startswith("compact"):
            launch_chamfer(compact_chamfer_kernel, compact_chamfer_serial_kernel, dim,
                           [self._compact, *frame_inputs, self.group_width], self._out, self.block_dim,
                           self.device)
        else:
            # tiles (not fused) and pixels: every lane holds the primitives, read from a buffer
            wp.launch(pose_prims_kernel, dim=dim, inputs=[self._poses, self._hand, self._rig],
                      outputs=list(self._prims), device=self.device)
            if self.layout == "pixels" and blocks:
                wp.launch_tiled(pixels_chamfer_kernel, dim=dim,
                                inputs=[*self._prims, *frame_inputs, self.group_width], outputs=[self._out],
                                block_dim=self.block_dim, device=self.device)
            else:
                launch_chamfer(prims_chamfer_kernel, prims_chamfer_serial_kernel, dim,
                               [*self._prims, *frame_inputs], self._out, self.block_dim, self.device)
