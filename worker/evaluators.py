"""In-process evaluators: the `Evaluator` interface (docs/architecture.md) without sockets.

``evaluate(poses)`` runs forward kinematics and projection, then the
render-and-chamfer of every (candidate, camera): on Warp (default; one fused
launch, ``worker.pose_chamfer``, on the CPU or a GPU) or on the numpy
reference.  Both give the same numbers; the remote evaluator must give them too.
"""
from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from common.camera import Camera, rig_image_size
from common.hand import HandShape
from common.primitives import pose_primitives
from common.render import ChamferSettings, capsule_records, reference_distances
from common.wrist import forearm_capsules

BACKENDS = ("warp", "numpy")


class LocalEvaluator:
    def __init__(self, shape: HandShape, cameras: list[Camera], settings: ChamferSettings | None = None,
                 backend: str = "warp", device: str = "cpu", threads: int | None = None,
                 kernel: dict | None = None) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")
        if kernel and backend != "warp":
            raise ValueError(f"kernel: the {backend} backend runs no Warp kernel to configure")
        self.image_size = rig_image_size(cameras)
        self.shape = shape
        self.cameras = list(cameras)
        self.settings = settings or ChamferSettings()
        self.backend = backend
        self.device = device
        self._sils: np.ndarray | None = None
        self._rendered_to: np.ndarray | None = None
        self._warp: list = []
        self._pool = None
        # the kernel and its compile options: the device's measured default for
        # the rig's image size, with the fields ``kernel`` names (``--kernel``)
        self.kernel_config = None
        if backend == "warp":
            from worker.kernel_config import KernelConfig
            from worker.pose_chamfer import WarpPoseChamfer

            self.kernel_config = KernelConfig.from_dict(kernel or {}, device, self.image_size)

            # Warp's CPU device runs a launch on the calling thread with the GIL
            # released, so one instance per thread uses every core
            if threads is None:
                threads = min(os.cpu_count() or 1, 8) if str(device).startswith("cpu") else 1
            if threads < 1:
                raise ValueError(f"threads: expected at least 1, got {threads}")
            self._warp = [WarpPoseChamfer(shape, self.cameras, self.settings, device=device,
                                          config=self.kernel_config) for _ in range(threads)]
            if threads > 1:
                # the kernels loaded once here: from a cold kernel cache each
                # thread's first launch would compile the same modules at once
                self._warp[0].load()
                self._pool = ThreadPoolExecutor(threads, thread_name_prefix="phalanx-eval")
        self.comparisons = 0
        self._kernel_seconds = 0.0

    def phase_seconds(self) -> dict[str, float]:
        """Cumulative wall seconds inside ``evaluate`` by phase, for benchmarks
        (``coordinator.bench.e2e``): "kernel" is the Warp launches with their
        pose upload and distance download, threads running at once counted once."""
        return {"kernel": self._kernel_seconds}

    @property
    def num_cameras(self) -> int:
        return len(self.cameras)

    @property
    def kernels(self) -> tuple:
        """The Warp instances (one per thread) behind ``evaluate``; empty for numpy."""
        return tuple(self._warp)

    def set_frame(self, frame: int, silhouettes: np.ndarray, rendered_to: np.ndarray | None = None) -> None:
        """``rendered_to``: the silhouettes the rendered half's distances are
        measured to, where they are not ``silhouettes`` (those before a cut,
        ``worker.frame_tables.SilhouetteFrame.upload``)."""
        sils = np.asarray(silhouettes, dtype=bool)
        W, H = self.image_size
        for name, s in (("silhouettes", sils), ("rendered_to", rendered_to)):
            if s is not None and np.shape(s) != (len(self.cameras), H, W):
                raise ValueError(f"frame {frame}: {name}: expected shape "
                                 f"({len(self.cameras)}, {H}, {W}), got {np.shape(s)}")
        self._sils = sils
        self._rendered_to = None if rendered_to is None else np.asarray(rendered_to, dtype=bool)
        if self._warp:
            self._warp[0].set_frame(sils, self._rendered_to)
            for w in self._warp[1:]:
                w.adopt_frame(self._warp[0])

    def evaluate(self, poses: np.ndarray) -> np.ndarray:
        if self._sils is None:
            raise RuntimeError("LocalEvaluator: set_frame() must come before evaluate()")
        poses = np.asarray(poses, dtype=np.float64)
        self.comparisons += len(poses) * len(self.cameras)
        if not self._warp:
            prims = pose_primitives(poses, self.shape, self.cameras)
            forearm = None
            if self.settings.forearm_on:
                forearm = capsule_records(forearm_capsules(poses, self.shape, self.cameras, self.settings.forearm))
            return reference_distances(prims.caps, prims.polys, prims.poly_r, self._sils, self.settings, forearm,
                                       self._rendered_to)
        if self._pool is None or len(poses) < 2 * len(self._warp):
            t0 = time.perf_counter()
            out = self._slice(self._warp[0], poses)
            self._kernel_seconds += time.perf_counter() - t0
            return out
        chunks = np.array_split(poses, len(self._warp))
        t0 = time.perf_counter()
        parts = list(self._pool.map(self._slice, self._warp, chunks))
        self._kernel_seconds += time.perf_counter() - t0
        return np.concatenate(parts, axis=1)

    def _slice(self, warp, poses: np.ndarray) -> np.ndarray:
        return warp.evaluate_poses(poses)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
        self._warp = []
