"""Comparisons per second of each render-and-compare backend on one bench scene.

A comparison is one candidate rendered in one camera and compared with that
camera's silhouette; every backend starts from poses (forward kinematics and
projection included), as the filter calls it.

- ``numpy``: ``common.render.reference_distances``, the obviously-correct one;
- ``opencv``: ``coordinator.bench.opencv_pipeline``, rasterise + distance transform
  per candidate, single-threaded;
- ``warp-cpu``: the fused Warp kernel on Warp's CPU device, one thread;
- ``warp-cpu-threads``: the same split over every core (``LocalEvaluator``);
- ``warp-cuda``: the fused kernel on ``cuda:0`` (CUDA graph replay).

numpy and OpenCV cost the same per candidate at any batch size (a Python loop
over candidates), so they are timed on a sub-batch and their rate is reported
as measured on it (``evaluated`` says how many candidates were timed).
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np

from common.primitives import pose_primitives
from common.render import reference_distances

from coordinator.bench.scene import BenchScene
from coordinator.bench.opencv_pipeline import opencv_distances

BACKENDS = ("numpy", "opencv", "warp-cpu", "warp-cpu-threads", "warp-cuda")


@dataclass
class Measurement:
    backend: str
    device: str
    device_name: str
    size: int
    batch: int
    cameras: int
    evaluated: int  # candidates actually timed per repeat (a sub-batch for numpy and OpenCV)
    repeats: int
    seconds: list[float]  # wall time of each repeat
    cpu_seconds: list[float]  # CPU time of this process in each repeat (the machine may be shared)
    command: str
    details: dict = field(default_factory=dict)

    @property
    def comparisons(self) -> int:
        return self.evaluated * self.cameras

    @property
    def comparisons_per_second(self) -> float:
        """From the median repeat: robust to one repeat disturbed by other jobs."""
        return self.comparisons / float(np.median(self.seconds))

    @property
    def comparisons_per_cpu_second(self) -> float:
        return self.comparisons / max(float(np.median(self.cpu_seconds)), 1e-9)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["comparisons_per_second"] = self.comparisons_per_second
        d["comparisons_per_cpu_second"] = self.comparisons_per_cpu_second
        return d


def _time(fn, repeats: int) -> tuple[list[float], list[float]]:
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return wall, cpu


def primitives_fn(distances, scene: BenchScene, count: int):
    """The first ``count`` candidates through the kinematics, then ``distances``
    (the numpy reference or the OpenCV pipeline) on the scene's silhouettes."""
    poses = scene.poses[:count]

    def run():
        prims = pose_primitives(poses.astype(np.float64), scene.shape, scene.cameras)
        return distances(prims.caps, prims.polys, prims.poly_r, scene.sils)

    return run


def measure(backend: str, scene: BenchScene, *, repeats: int, sub_batch: int, command: str,
            threads: int | None = None, kernel: dict | None = None) -> Measurement:
    """Time ``backend`` on ``scene`` (after one untimed warm-up call); ``kernel``:
    KernelConfig fields of the Warp backends (``--kernel``)."""
    import warp as wp

    batch = len(scene.poses)
    size = scene.image_size[0]
    details: dict = {}
    if backend in ("numpy", "opencv"):
        count = min(sub_batch, batch)
        fn = primitives_fn(reference_distances if backend == "numpy" else opencv_distances, scene, count)
        device, name = "cpu", _cpu_name()
        if backend == "opencv":
            import cv2

            # one core, like warp-cpu: the naive pipeline as docs/benchmarks.md measures it
            details["opencv_threads"] = 1
            details["opencv_version"] = cv2.__version__
    elif backend in ("warp-cpu", "warp-cpu-threads", "warp-cuda"):
        count = batch
        device = "cuda:0" if backend == "warp-cuda" else "cpu"
        name = wp.get_device(device).name
        if backend == "warp-cpu-threads":
            from worker.evaluators import LocalEvaluator

            ev = LocalEvaluator(scene.shape, scene.cameras, threads=threads, kernel=kernel)
            ev.set_frame(0, scene.sils)
            details["threads"] = len(ev.kernels)
            chamfer = ev.kernels[0]

            def fn():
                return ev.evaluate(scene.poses)
        else:
            from worker.kernel_config import KernelConfig
            from worker.pose_chamfer import WarpPoseChamfer

            config = KernelConfig.from_dict(kernel or {}, device, scene.image_size)
            chamfer = WarpPoseChamfer(scene.shape, scene.cameras, device=device, config=config)
            chamfer.set_frame(scene.sils)

            def fn():
                return chamfer.evaluate_poses(scene.poses)
        details.update(chamfer.config.to_dict(), cuda_graphs=chamfer.use_graphs)
    else:
        raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")
    fn()  # warm-up: kernel load, buffer allocation, graph capture
    if backend == "opencv":
        import cv2

        saved = cv2.getNumThreads()
        cv2.setNumThreads(1)
        try:
            wall, cpu = _time(fn, repeats)
        finally:
            cv2.setNumThreads(saved)
    else:
        wall, cpu = _time(fn, repeats)
    if backend == "warp-cpu-threads":
        ev.close()
    return Measurement(backend, device, name, size, batch, len(scene.cameras), count, repeats,
                       wall, cpu, command, details)


def _cpu_name() -> str:
    from coordinator.bench.env import cpu_model

    return cpu_model()
