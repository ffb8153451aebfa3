"""Poses in, distances out: forward kinematics, projection, render and chamfer on the device.

``WarpPoseChamfer`` computes what ``LocalEvaluator(backend="numpy")`` computes
(``pose_primitives`` then ``reference_distances``), with the hand shape and the
cameras resident on the device, so an iteration uploads only the poses
(P x 27 float64) and downloads only the distances (C x P float32).  Two
launches a batch: the records of every (candidate, camera)
(``kinematics.records_kernel``), then the chamfer kernel that ``KernelConfig``
names (``LAYOUTS``: its walk in ``chamfer_cuda`` or ``chamfer_cpu``, its
shell in ``chamfer``).

On CUDA, upload + launches + download are captured once per batch size as a
CUDA graph and replayed; the frame tables keep their device memory across
frames (``frame_tables``), so a graph stays valid from frame to frame.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

import numpy as np
import warp as wp

from common.camera import Camera, rig_image_size
from common.hand import HandShape, unfolded
from common.pose import NUM_DOF
from common.primitives import Primitives
from common.render import METRICS, ChamferSettings, capsule_records, check_shape
from common.wrist import forearm_capsules

from .chamfer import chamfer_kernel
from .frame_tables import MAX_IMAGE_SIDE, TILE_SIZE, SilhouetteFrame
from .kernel_config import MAX_CPU_WIDTH, KernelConfig
from .kinematics import camera_rig, hand_model, prims_kernel, record_buffers, records_kernel

# a band of the rendered half's bitmask (``raster``): scratch words a
# (candidate, camera), at most so many words a row
RASTER_SCRATCH_WORDS = 256
RASTER_ROW_WORDS = 8
# the CPU kernel's band (``chamfer_cpu.masked_chamfer``)
MASK_BAND_WORDS = 512


@dataclass(frozen=True)
class Layout:
    """A kernel: the module of its walk (``WALKS``, for ``chamfer.chamfer_kernel``),
    whether a block's lanes run it together, whether it reads the frame's
    silhouette patches, and its band (scratch words, words a row)."""

    module: str
    blocks: bool
    patches: bool
    band: tuple[int, int]


LAYOUTS = {
    "sweep-raster-patch": Layout("chamfer_cuda", True, True, (RASTER_SCRATCH_WORDS, RASTER_ROW_WORDS)),
    "sweep-raster-sil": Layout("chamfer_cuda", True, False, (RASTER_SCRATCH_WORDS, RASTER_ROW_WORDS)),
    "sweep-raster-mask": Layout("chamfer_cpu", False, False, (MASK_BAND_WORDS, 0)),
}
# one kernel a (layout, compile options, forearm), made on first use: a process compiles only the kernels it
# launches
_KERNELS: dict[tuple, wp.Kernel] = {}


def layout_kernel(config: KernelConfig, forearm: bool = False, device: Any = None) -> wp.Kernel:
    """The chamfer kernel of ``config``'s layout, compiled with its options
    (those that ``device`` compiles, ``KernelConfig.compiled_on``; None: all).
    ``forearm``: the candidates' forearms enter the camera half
    (``ChamferSettings.forearm_on``); the CPU kernel reads them at run time
    (``CompactPrims.forearm_on``), the CUDA kernels have a variant of their own
    (``chamfer_cuda.FOREARM_WALKS``), so that the one without keeps its code."""
    if device is not None:
        config = config.compiled_on(device)
    module = importlib.import_module(f"{__package__}.{LAYOUTS[config.layout].module}")
    # a module without FOREARM_WALKS (the CPU kernel's) has one kernel for both
    forearm = bool(forearm) and hasattr(module, "FOREARM_WALKS")
    key = (config.layout, tuple(sorted(config.module_options().items())), config.max_registers, forearm)
    if key not in _KERNELS:
        walk, tile = (module.FOREARM_WALKS if forearm else module.WALKS)[config.layout]
        name = f"chamfer_{config.layout.replace('-', '_')}{'_forearm' if forearm else ''}"
        _KERNELS[key] = chamfer_kernel(walk, name, tile, config.module_options(), config.max_registers)
    return _KERNELS[key]


def row_stride(words: int) -> int:
    """The words a band row takes for ``words`` words of pixels: the power of two
    at or above them (``frame_tables.span_shift`` on the device)."""
    return 1 << max(0, int(np.ceil(np.log2(max(int(words), 1)))))


def mask_band_rows(width: int, words: int = MASK_BAND_WORDS) -> int:
    """The rows of a CPU-kernel band of ``words`` words for an image ``width`` px
    wide (the row stride of its 32 px columns)."""
    return int(words) // row_stride(-(-int(width) // 32))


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
    ``config`` is the kernel and its compile options; None takes the device's
    measured one for the rig's image size (``KernelConfig.default``).
    ``use_graphs`` None means: on CUDA devices only.  A block layout runs on
    Warp's CPU device only with ``wp.config.enable_cpu_blocks`` (the tests
    check the GPU's path so).
    """

    def __init__(
        self,
        shape: HandShape,
        cameras: list[Camera],
        settings: ChamferSettings | None = None,
        device: str = "cpu",
        config: KernelConfig | None = None,
        use_graphs: bool | None = None,
    ) -> None:
        self.image_size = rig_image_size(cameras)
        self.shape = shape
        self.cameras = list(cameras)
        self.settings = ChamferSettings() if settings is None else settings
        self.device = wp.get_device(device)
        self.config = KernelConfig.default(self.device, self.image_size) if config is None else config
        self._layout = LAYOUTS[self.config.layout]
        self.band = self._layout.band
        self._check_device_and_image()
        self.use_graphs = self.device.is_cuda if use_graphs is None else bool(use_graphs and self.device.is_cuda)
        self.penalty = self.settings.penalty_for(self.image_size)
        self.metric = METRICS.index(self.settings.metric)
        self.forearm = self.settings.forearm_on
        with wp.ScopedDevice(self.device):
            self._hand = hand_model(shape, self.device)
            self._rig = camera_rig(self.cameras, self.device)
        self._kernel = layout_kernel(self.config, self.forearm, self.device)
        # the records kernel shares nothing within a block: on the CPU one thread a
        # block always, so that the CUDA layouts run there (``enable_cpu_blocks``)
        # read the same compiled module instead of one of 256-thread blocks
        self._records_block_dim = 1 if self.device.is_cpu else None
        self.frame = SilhouetteFrame(self.image_size, len(self.cameras), self.penalty, self.device, self.coarse,
                                     patches=self._layout.patches)
        for name in self._BATCH_STATE:
            setattr(self, name, None)
        self._kept_batches: dict[int, dict] = {}

    @property
    def layout(self) -> str:
        return self.config.layout

    @property
    def block_dim(self) -> int:
        return self.config.block_dim

    @property
    def coarse(self) -> int:
        return self.config.coarse

    @property
    def num_cameras(self) -> int:
        return len(self.cameras)

    def _check_device_and_image(self) -> None:
        """What the config cannot check alone: the device runs the layout, the image fits its tables."""
        width, height = self.image_size
        if self._layout.blocks and not self.device.is_cuda and not wp.config.enable_cpu_blocks:
            raise ValueError(f"layout: {self.layout} runs blocks of lanes, on the CPU only with "
                             f"wp.config.enable_cpu_blocks; the CPU's kernel is sweep-raster-mask")
        if max(width, height) > MAX_IMAGE_SIDE:
            # a decision packs a tile's origin as u0 | v0 << 16 in an int32
            raise ValueError(f"image size: the {self.layout} layout takes up to {MAX_IMAGE_SIDE} px a side, "
                             f"got {width}x{height}")
        self._check_band()

    def _check_band(self) -> None:
        """The band of the rendered half's bitmask: at least one row of the
        block layouts' ``band[1]`` words; for the CPU kernel a whole number of
        tile rows of the widest box (the image's width)."""
        scratch_words, row_words = self.band
        if self._layout.blocks:
            if row_words < 1 or scratch_words < row_stride(row_words):
                raise ValueError(f"band: {scratch_words} words hold no row of {row_words} words")
            return
        if not 0 < scratch_words <= MASK_BAND_WORDS:
            raise ValueError(f"band: expected 1 to {MASK_BAND_WORDS} words, got {scratch_words}")
        rows = mask_band_rows(self.image_size[0], scratch_words)
        span = TILE_SIZE * self.coarse
        if rows < span:
            hint = (f"use coarse {1 << int(np.log2(rows // TILE_SIZE))} or less" if rows >= TILE_SIZE else
                    f"the CPU kernel takes images up to {MAX_CPU_WIDTH} px wide; use a CUDA device")
            raise ValueError(f"image size: the {self.layout} layout's band of {scratch_words} words holds "
                             f"{rows} rows of a {self.image_size[0]} px wide image, fewer than its {span} px "
                             f"tiles; {hint}")

    def load(self) -> None:
        """Compile (or read from the kernel cache) and load the records' and the
        chamfer kernel's modules now rather than at the first launch, so that
        instances launching from several threads find them loaded."""
        wp.load_module(records_kernel.module, device=self.device, block_dim=self._records_block_dim)
        wp.load_module(self._kernel.module, device=self.device,
                       block_dim=self.block_dim if self._layout.blocks else None)

    def set_shape(self, shape: HandShape) -> None:
        """Render ``shape`` from the next evaluation on: only the hand model is
        uploaded again; the frame, the batch buffers and the compiled kernel stay
        (a shape fit scores hundreds of shapes on the same frames).  A captured
        graph names the model it read in its key, so none is replayed with the old one."""
        with wp.ScopedDevice(self.device):
            self._hand = hand_model(shape, self.device)
        self.shape = shape

    def set_frame(self, sils: np.ndarray, rendered_to: np.ndarray | None = None) -> None:
        """Upload one frame: sils (C, H, W) bool, one silhouette per camera;
        ``rendered_to``: those the rendered half measures to, where they differ
        (``SilhouetteFrame.upload``)."""
        self.frame.upload(sils, rendered_to)

    def adopt_frame(self, other: "WarpPoseChamfer") -> None:
        """Read the frame tables ``other`` uploaded (same device and rig; the kernel
        only reads them), so several instances can split one batch over threads."""
        if other.device != self.device or other.image_size != self.image_size \
                or other.num_cameras != self.num_cameras or other.coarse != self.coarse \
                or (self._layout.patches and not other.frame.patches):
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
        # the kernel always turns by the fold: a hand without the joint gets it at 0
        poses = unfolded(poses, self.shape)
        num_poses = len(poses)
        if num_poses == 0:
            return np.zeros((self.num_cameras, 0), dtype=np.float32)
        self._ensure_buffers(num_poses)
        if self.forearm:
            caps = forearm_capsules(poses, self.shape, self.cameras, float(self.settings.forearm))
            self._prims.forearm.assign(capsule_records(caps).reshape(-1, 8))
        if not self.use_graphs:
            self._poses.assign(np.asarray(poses, dtype=np.float64))
            self.launch()
            # on the CPU numpy() is a view of the buffer the next launch overwrites
            return self._out.numpy().copy()
        self._host_poses.numpy()[...] = poses  # converted to float64 in the copy
        # the frame and hand model objects themselves, not their ids: the key keeps
        # them alive, so a later one can never reuse an address and match a graph
        # captured on another (a graph holds the arrays it read)
        key = (num_poses, self.frame, self._hand)
        if self._graph_key != key:
            self._capture(key)
        wp.capture_launch(self._graph)
        wp.synchronize_device(self.device)
        return self._host_out.numpy().copy()

    def primitives(self, poses: np.ndarray) -> Primitives:
        """The pixel primitives the kernel renders for poses (P, 27), as
        ``common.primitives.pose_primitives`` returns them (for tests and overlays)."""
        check_shape("poses", poses, (None, NUM_DOF))
        # the kernel always turns by the fold: a hand without the joint gets it at 0
        poses = unfolded(poses, self.shape)
        num_poses, num_cameras = len(poses), self.num_cameras
        with wp.ScopedDevice(self.device):
            poses_dev = wp.array(np.asarray(poses, dtype=np.float64), dtype=wp.float64)
            caps = wp.zeros((num_poses, num_cameras, 15, 5), dtype=wp.float32)
            polys = wp.zeros((num_poses, num_cameras, 8, 2), dtype=wp.float32)
            poly_r = wp.zeros((num_poses, num_cameras, 2), dtype=wp.float32)
            wp.launch(prims_kernel, dim=(num_poses, num_cameras),
                      inputs=[poses_dev, self._hand, self._rig], outputs=[caps, polys, poly_r])
        return Primitives(caps.numpy(), polys.numpy().reshape(num_poses, num_cameras, 2, 4, 2), poly_r.numpy())

    # what belongs to one batch size; a tracker alternates between its particle
    # batch and the single pose of each frame's estimate, so the last few sizes
    # keep their buffers and captured graphs instead of re-making them each time
    _BATCH_STATE = ("_poses", "_out", "_prims", "_host_poses", "_host_out", "_graph", "_graph_key")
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
        self._check_band()
        scratch_words, row_words = self.band
        if num_poses * self.num_cameras * scratch_words >= 2 ** 31:
            # the kernels index the scratch with int32
            raise ValueError(f"batch: {num_poses} poses x {self.num_cameras} cameras x {scratch_words} scratch "
                             f"words exceed the {self.layout} layout's 2^31 words; split the batch")
        with wp.ScopedDevice(self.device):
            self._poses = wp.zeros((num_poses, NUM_DOF), dtype=wp.float64)
            self._out = wp.zeros((self.num_cameras, num_poses), dtype=wp.float32)
            self._prims = record_buffers(num_poses, self.num_cameras, self.device, scratch_words, row_words,
                                         forearm=self.forearm)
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
        """Run the records and the chamfer kernel on the poses already on the device (no host transfer)."""
        dim = (self._poses.shape[0], self.num_cameras)
        wp.launch(records_kernel, dim=dim, inputs=[self._poses, self._hand, self._rig, self._prims],
                  device=self.device, block_dim=self._records_block_dim)
        inputs = [self._prims, self.frame.tables, self.metric, float(self.settings.w1), float(self.settings.w2),
                  float(self.penalty)]
        if self._layout.blocks:
            wp.launch_tiled(self._kernel, dim=dim, inputs=inputs, outputs=[self._out], block_dim=self.block_dim,
                            device=self.device)
        else:
            # a thread a (candidate, camera): the shell's third index is 0
            wp.launch(self._kernel, dim=(*dim, 1), inputs=inputs, outputs=[self._out], device=self.device)
