"""Batched 2D render + chamfer in Warp from precomputed primitives.

``WarpChamfer`` takes the pixel primitives of ``common.primitives`` and
reproduces ``common.render.reference_distances`` without ever drawing a full
image, one thread block per (candidate, camera) (``worker.block_chamfer``
explains the tiling).  ``worker.pose_chamfer.WarpPoseChamfer`` is the same
kernel with forward kinematics and projection fused into the launch.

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
    check_primitives,
    check_shape,
)

from .block_chamfer import default_block_dim, default_coarse, launch_chamfer, prims_chamfer_kernel, prims_chamfer_serial_kernel
from .frame_tables import SilhouetteFrame, silhouette_tiles

# forward-only kernels: no adjoint code to generate and compile
wp.set_module_options({"enable_backward": False})

__all__ = ["WarpChamfer", "warp_distances", "silhouette_tiles"]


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
        block_dim: int | None = None,
        coarse: int | None = None,
    ) -> None:
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.settings = ChamferSettings() if settings is None else settings
        self.device = wp.get_device(device)
        self.block_dim = default_block_dim(self.device) if block_dim is None else int(block_dim)
        self.coarse = default_coarse(self.device) if coarse is None else int(coarse)
        self.penalty = self.settings.penalty_for(self.image_size)
        self.metric = METRICS.index(self.settings.metric)
        self.num_cameras_ = 0
        self.frame = SilhouetteFrame(self.image_size, num_cameras, self.penalty, self.device, self.coarse)
        with wp.ScopedDevice(self.device):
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
        num_cameras = np.shape(sils)[0]
        if num_cameras != self.frame.num_cameras:
            self.frame = SilhouetteFrame(self.image_size, num_cameras, self.penalty, self.device, self.coarse)
        self.frame.upload(sils)
        self.num_cameras_ = num_cameras

    def adopt_frame(self, other: "WarpChamfer") -> None:
        """Use the frame ``other`` uploaded (same device, read-only in the kernel),
        so several instances can evaluate slices of one batch in parallel threads."""
        if other.device != self.device or other.image_size != self.image_size or other.coarse != self.coarse:
            raise ValueError("adopt_frame: instances differ in device, image size or tiling")
        self.frame = other.frame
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
            # on the CPU numpy() is a view of the buffer the next launch overwrites
            return self._out.numpy().copy()

    def launch(self) -> None:
        """Run the kernel on the buffers already uploaded (no host transfer)."""
        num_candidates, num_cameras = self._caps.shape[:2]
        launch_chamfer(
            prims_chamfer_kernel,
            prims_chamfer_serial_kernel,
            (num_candidates, num_cameras),
            [self._caps, self._polys, self._poly_r, self.frame.tables, self.metric,
             float(self.settings.w1), float(self.settings.w2), float(self.penalty)],
            self._out,
            self.block_dim,
            self.device,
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
