"""deploy/gpu/patch_model.py: its decisions are the kernel's, its counts add up."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import warp as wp
from gpu_tools import ROOT, load

from common.primitives import pose_primitives
from coordinator.bench.scene import bench_scene
from test_patch_walk import patch_decisions_kernel
from test_pixel_bounds import records_of
from worker.frame_tables import PATCH_WIDTH, SilhouetteFrame, TilingOrder, frame_patches

model = load("patch_model")


def test_the_models_decisions_are_the_kernels() -> None:
    """On the bench scene at 128 px: every patch the CPU kernel's decision
    (``chamfer_cuda.patch_decision``) calls covered, the model does, and every
    live patch has the kernel's mask and first primitive, wherever no
    distance lies within float32 rounding of the rule's limit."""
    size, count = 128, 6
    scene = bench_scene(size, count)
    prims = pose_primitives(scene.poses, scene.shape, scene.cameras)
    frame = SilhouetteFrame((size, size), len(scene.cameras), 100.0, "cpu", 1, patches=True)
    frame.upload(scene.sils)
    patches = int(frame.tables.sil_patch_count.numpy().max())
    out = wp.zeros((count, len(scene.cameras), patches), dtype=wp.vec2i, device="cpu")
    wp.launch(patch_decisions_kernel, dim=out.shape, inputs=[records_of(prims, "cpu"), frame.tables, out],
              device="cpu")
    kernel = out.numpy()
    order = TilingOrder(size, size, 1)
    compared = covered = 0
    for c in range(len(scene.cameras)):
        packed, fine, _ = order.tiles(scene.sils[c])
        (ranges, discs), = frame_patches([(packed, fine)], PATCH_WIDTH)
        assert len(ranges) == int(frame.tables.sil_patch_count.numpy()[c])
        np.testing.assert_array_equal(discs, frame.tables.sil_patch_discs.numpy()[c, :len(ranges)])
        for p in range(count):
            centre = model.primitive_distances(prims, p, c, discs[:, 0].astype(np.float64),
                                               discs[:, 1].astype(np.float64))
            masks, firsts, limit = model.patch_decisions(centre, discs)
            for g in range(len(ranges)):
                mask, first = (int(x) for x in kernel[p, c, g])
                reach = float(discs[g, 2]) + model.MARGIN
                if abs(centre[:, g].min() + reach) < 1e-4 or np.any(np.abs(centre[:, g] - limit[g]) < 1e-4):
                    continue
                compared += 1
                if mask == 0:
                    covered += 1
                    assert not masks[g].any(), (p, c, g)
                    continue
                assert masks[g].any() and first == int(firsts[g]), (p, c, g)
                assert mask == int(sum(1 << i for i in np.flatnonzero(masks[g]))), (p, c, g)
    assert compared > 0.95 * count * int(frame.tables.sil_patch_count.numpy().sum()) and covered > 0


def test_the_counts_add_up() -> None:
    """Every silhouette pixel is in one patch; a live patch keeps one to 17
    primitives, fewer or as many under the tightest bounds; a walk costs at
    least one evaluation a live patch (a patch at a time) or a round of 32
    live pixels (a lane each)."""
    size, count = 96, 3
    scene = bench_scene(size, count, 2)
    prims = pose_primitives(scene.poses, scene.shape, scene.cameras)
    cost = np.array([1.0] * 15 + [4.5] * 2)
    packed, fine, _ = TilingOrder(size, size, 1).tiles(scene.sils[0])
    (ranges, discs), = frame_patches([(packed, fine)], 8)
    assert ranges[:, 1].sum() == len(packed) == int(scene.sils[0].sum())
    for p in range(count):
        counts = model.camera_counts(prims, p, 0, packed, ranges, discs, cost, tight=True)
        assert counts["pixels"] == len(packed) and counts["patches"] == len(ranges)
        assert counts["live_pixels"] <= counts["lane_slots"] <= counts["live_pixels"] + 31 * counts["patches"]
        live = counts["patches"] - counts["covered"]
        assert 0 < live and live <= counts["mask"] <= 17 * live
        # the tightest bounds keep a subset of the rule's mask, never empty
        assert live <= counts["mask_tight"] <= counts["mask"]
        assert counts["decide"] == 2 * cost.sum() * -(-len(ranges) // 32)
        assert counts["patch_walk"] >= live and counts["pixel_walk"] >= counts["live_pixels"] / 32


def test_the_model_prints_its_counts() -> None:
    run = subprocess.run([sys.executable, str(ROOT / "deploy" / "gpu" / "patch_model.py"), "--size", "64",
                          "--candidates", "2", "--cameras", "2"], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert "64 px, 8 x 4 patches, 2 candidates x 2 cameras" in run.stdout
    assert "sweep-raster-patch:" in run.stdout and "with the decisions:" in run.stdout
