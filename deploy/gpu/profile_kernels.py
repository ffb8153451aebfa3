"""Where the chamfer kernel's time goes on CUDA: one launch at a time, no graphs.

Times ``WarpPoseChamfer.launch`` (poses already on the device, nothing copied)
for the fused and the split launch, several block sizes and the three chamfer
metrics (``half_rendered`` runs only the rendered pass, ``half_camera`` only
the silhouette pass), and the forward-kinematics kernel alone; differences
between rows place the time.  ``--ncu`` launches each kernel kind once, for
``ncu`` to profile.

    python3 deploy/gpu/profile_kernels.py --sizes 128,384 --batch 4096 --json prof.json
    ncu --clock-control none -k regex:chamfer --section LaunchStats ... python3 deploy/gpu/profile_kernels.py --ncu
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..")))

import numpy as np  # noqa: E402
import warp as wp  # noqa: E402

from common.render import ChamferSettings  # noqa: E402
from coordinator.bench_scene import bench_scene  # noqa: E402
from worker.pose_chamfer import WarpPoseChamfer, pose_prims_kernel  # noqa: E402

DEVICE = "cuda:0"


def timed(fn, repeats: int) -> float:
    """Median seconds of fn() with the device synchronised around each call."""
    times = []
    for _ in range(repeats):
        wp.synchronize_device(DEVICE)
        t0 = time.perf_counter()
        fn()
        wp.synchronize_device(DEVICE)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def chamfer(scene, metric: str, fused: bool, block_dim: int, variant: str | None = None) -> WarpPoseChamfer:
    """variant "LAYOUT:COARSE" (e.g. "pixels:4") picks the layout and the coarse tile; None the defaults."""
    kwargs = {}
    if variant:
        layout, coarse = variant.split(":")
        kwargs = {"layout": layout, "coarse": int(coarse)}
    k = WarpPoseChamfer(scene.shape, scene.cameras, ChamferSettings(metric=metric), device=DEVICE,
                        block_dim=block_dim, use_graphs=False, fused=fused, **kwargs)
    k.set_frame(scene.sils)
    k._ensure_buffers(len(scene.poses))
    k._poses.assign(scene.poses.astype(np.float64))
    return k


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="128,384")
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--block-dims", default="32,64,128")
    ap.add_argument("--variants", default="", help="comma list of LAYOUT:COARSE:BLOCK_DIM to add, e.g. pixels:4:32")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--json")
    ap.add_argument("--ncu", action="store_true", help="one launch of each kernel kind, 128 px")
    ap.add_argument("--device", default="cuda:0")
    args = ap.parse_args()
    global DEVICE
    DEVICE = args.device
    wp.init()
    rows = []
    if args.ncu:
        scene = bench_scene(128, args.batch)
        for fused in (True, False):
            k = chamfer(scene, "chamfer", fused, 64)
            k.launch()
            wp.synchronize_device(DEVICE)
        for spec in filter(None, args.variants.split(",")):
            variant, bd = spec.rsplit(":", 1)
            k = chamfer(scene, "chamfer", False, int(bd), variant)
            k.launch()
            wp.synchronize_device(DEVICE)
        return 0
    for size in [int(s) for s in args.sizes.split(",")]:
        scene = bench_scene(size, args.batch)
        comps = args.batch * len(scene.cameras)
        configs = [(f, bd, None) for f in (True, False) for bd in [int(b) for b in args.block_dims.split(",")]]
        # variants "LAYOUT:COARSE:BLOCK_DIM", e.g. "pixels:4:32"
        configs += [(False, int(v.rsplit(":", 1)[1]), v.rsplit(":", 1)[0])
                    for v in filter(None, args.variants.split(","))]
        reference = None
        for fused, bd, variant in configs:
            for metric in ("chamfer", "half_rendered", "half_camera"):
                k = chamfer(scene, metric, fused, bd, variant)
                k.launch()  # compile / load
                out = k._out.numpy().copy()
                if metric == "chamfer":
                    if reference is None:
                        reference = out
                    err = float(np.max(np.abs(out - reference) / np.maximum(1e-3, np.abs(reference))))
                else:
                    err = float("nan")
                sec = timed(k.launch, args.repeats)
                row = dict(size=size, batch=args.batch, fused=fused, block_dim=bd, variant=variant or "",
                           metric=metric, ms=sec * 1e3, comparisons_per_second=comps / sec, max_rel_diff=err)
                rows.append(row)
                print(f"{size:4d} fused={int(fused)} bd={bd:3d} {variant or '-':>10s} {metric:14s} "
                      f"{sec * 1e3:9.3f} ms {comps / sec / 1e6:8.3f} M/s  diff {err:.2e}", flush=True)
        # forward kinematics + projection alone, one thread per (candidate, camera)
        k = chamfer(scene, "chamfer", False, 64)
        def fk():
            wp.launch(pose_prims_kernel, dim=(args.batch, len(scene.cameras)),
                      inputs=[k._poses, k._hand, k._rig], outputs=list(k._prims), device=DEVICE)
        fk()
        sec = timed(fk, args.repeats)
        rows.append(dict(size=size, batch=args.batch, kernel="pose_prims_kernel", ms=sec * 1e3))
        print(f"{size:4d} pose_prims_kernel alone {sec * 1e3:9.3f} ms", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": wp.get_device(DEVICE).name, "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
