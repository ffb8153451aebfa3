"""In-process evaluators: the `Evaluator` interface of DESIGN.md section 2 without sockets.

``evaluate(poses)`` runs forward kinematics and projection, then the
render-and-chamfer of every (candidate, camera): on Warp (default; the worker's
kernel on the CPU or a GPU) or on the numpy reference.  Both give the same
numbers; the remote evaluator must give them too.
"""
from __future__ import annotations

import numpy as np

from common.camera import Camera
from common.hand import HandShape
from common.primitives import pose_primitives
from common.render import ChamferSettings, reference_distances

BACKENDS = ("warp", "numpy")


class LocalEvaluator:
    def __init__(self, shape: HandShape, cameras: list[Camera], settings: ChamferSettings | None = None,
                 backend: str = "warp", device: str = "cpu") -> None:
        if backend not in BACKENDS:
            raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")
        if not cameras:
            raise ValueError("cameras: at least one camera is needed")
        sizes = {c.size for c in cameras}
        if len(sizes) != 1:
            raise ValueError(f"cameras: all cameras must share one image size, got {sorted(sizes)}")
        self.shape = shape
        self.cameras = list(cameras)
        self.image_size = cameras[0].size
        self.settings = settings or ChamferSettings()
        self.backend = backend
        self.device = device
        self._sils: np.ndarray | None = None
        self._warp = None
        if backend == "warp":
            from worker.render_warp import WarpChamfer

            self._warp = WarpChamfer(self.image_size, self.settings, device=device,
                                     num_cameras=len(cameras))
        self.comparisons = 0

    @property
    def num_cameras(self) -> int:
        return len(self.cameras)

    def set_frame(self, frame: int, silhouettes: np.ndarray) -> None:
        sils = np.asarray(silhouettes, dtype=bool)
        W, H = self.image_size
        if sils.shape != (len(self.cameras), H, W):
            raise ValueError(f"frame {frame}: silhouettes: expected shape "
                             f"({len(self.cameras)}, {H}, {W}), got {sils.shape}")
        self._sils = sils
        if self._warp is not None:
            self._warp.set_frame(sils)

    def evaluate(self, poses: np.ndarray) -> np.ndarray:
        if self._sils is None:
            raise RuntimeError("LocalEvaluator: set_frame() must come before evaluate()")
        prims = pose_primitives(np.asarray(poses, dtype=np.float64), self.shape, self.cameras)
        self.comparisons += prims.caps.shape[0] * prims.caps.shape[1]
        if self._warp is not None:
            return self._warp.evaluate(prims.caps, prims.polys, prims.poly_r)
        return reference_distances(prims.caps, prims.polys, prims.poly_r, self._sils, self.settings)

    def close(self) -> None:
        self._warp = None
