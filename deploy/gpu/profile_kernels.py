"""Where the chamfer kernel's time goes on CUDA: one launch at a time, no graphs.

Times ``WarpPoseChamfer.launch`` (poses already on the device, nothing copied)
for each kernel configuration and each chamfer metric (``half_rendered`` runs
only the rendered pass, ``half_camera`` only the silhouette pass), and the
records' kernel (forward kinematics) alone; differences between rows place
the time.  A configuration is ``default`` (the device's for the image size,
``KernelConfig.default``) or a layout with ``KernelConfig`` fields changed,
``LAYOUT[+NAME=VALUE...]``, e.g. ``sweep-raster-sil+coarse=4+max_registers=80``.
Every configuration's distances are checked against the first one's.
``--ncu`` launches each configuration once, for ``ncu`` to profile.

    python3 deploy/gpu/profile_kernels.py --sizes 128,384 --configs default,sweep-raster-sil+coarse=4 --json prof.json
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

# after PYTHONPATH, so that an A/B can put another copy of a package first
sys.path.append(os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..")))

import numpy as np  # noqa: E402
import warp as wp  # noqa: E402

from common.render import ChamferSettings  # noqa: E402
from coordinator.bench.scene import bench_scene  # noqa: E402
from worker.kernel_config import KernelConfig  # noqa: E402
from worker.kinematics import records_kernel  # noqa: E402
from worker.pose_chamfer import WarpPoseChamfer  # noqa: E402

DEFAULT_CONFIGS = "default"


def timed(fn, device, repeats: int) -> float:
    """Median seconds of fn() with the device synchronised around each call."""
    times = []
    for _ in range(repeats):
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        fn()
        wp.synchronize_device(device)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def kernel_config(spec: str, device, image_size: tuple[int, int]) -> KernelConfig:
    """``default``, or ``LAYOUT[+NAME=VALUE...]`` over that layout's defaults."""
    if spec == "default":
        return KernelConfig.default(device, image_size)
    layout, *settings = spec.split("+")
    values = {"layout": layout}
    for item in settings:
        name, _, text = item.partition("=")
        lowered = text.lower()
        values[name] = (lowered == "true") if lowered in ("true", "false") else None if lowered == "none" \
            else int(text)
    return KernelConfig.from_dict(values, device, image_size)


def chamfer(scene, metric: str, config: str, device) -> WarpPoseChamfer:
    size = scene.cameras[0].size
    k = WarpPoseChamfer(scene.shape, scene.cameras, ChamferSettings(metric=metric), device=device,
                        config=kernel_config(config, wp.get_device(device), size), use_graphs=False)
    k.set_frame(scene.sils)
    k._ensure_buffers(len(scene.poses))
    k._poses.assign(scene.poses.astype(np.float64))
    return k


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="128,384")
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--configs", default=DEFAULT_CONFIGS, help="comma list of default or LAYOUT[+NAME=VALUE...]")
    ap.add_argument("--metrics", default="chamfer,half_rendered,half_camera")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--json")
    ap.add_argument("--ncu", action="store_true", help="one launch of each configuration, 128 px")
    ap.add_argument("--ncu-metric", default="chamfer", help="the metric of the --ncu launches (a half alone)")
    args = ap.parse_args()
    wp.init()
    device = args.device
    configs = [c for c in args.configs.split(",") if c]
    if args.ncu:
        scene = bench_scene(128, args.batch)
        for config in configs:
            chamfer(scene, args.ncu_metric, config, device).launch()
            wp.synchronize_device(device)
        return 0
    rows = []
    for size in [int(s) for s in args.sizes.split(",")]:
        scene = bench_scene(size, args.batch)
        comps = args.batch * len(scene.cameras)
        reference = None
        for config in configs:
            for metric in args.metrics.split(","):
                k = chamfer(scene, metric, config, device)
                k.launch()  # compile / load
                out = k._out.numpy().copy()
                err = float("nan")
                if metric == "chamfer":
                    if reference is None:
                        reference = out
                    err = float(np.max(np.abs(out - reference) / np.maximum(1e-3, np.abs(reference))))
                sec = timed(k.launch, device, args.repeats)
                rows.append(dict(size=size, batch=args.batch, config=config, metric=metric, ms=sec * 1e3,
                                 comparisons_per_second=comps / sec, max_rel_diff=err))
                print(f"{size:4d} {config:32s} {metric:14s} {sec * 1e3:9.3f} ms {comps / sec / 1e6:8.3f} M/s"
                      f"  diff {err:.1e}", flush=True)
        # forward kinematics + projection alone, one thread per (candidate, camera)
        k = chamfer(scene, "chamfer", "default", device)

        def fk():
            wp.launch(records_kernel, dim=(args.batch, len(scene.cameras)),
                      inputs=[k._poses, k._hand, k._rig, k._prims], device=device)
        fk()
        sec = timed(fk, device, args.repeats)
        rows.append(dict(size=size, batch=args.batch, config="records_kernel", ms=sec * 1e3))
        print(f"{size:4d} records_kernel alone {sec * 1e3:9.3f} ms", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": wp.get_device(device).name, "date": time.strftime("%Y-%m-%d %H:%M UTC",
                       time.gmtime()), "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
