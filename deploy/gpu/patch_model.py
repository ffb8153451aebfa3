"""A count of the patch layout's camera-half work on the bench scene, no GPU needed.

Rebuilds, in float64 with numpy, what ``worker/chamfer_cuda.py`` decides for
each (candidate, camera) of ``coordinator.bench.scene`` (the silhouette's
patches from ``frame_tables.frame_patches``, each decided at its centre by
the rule R_i(o) < R(o) + 2 (rho + 1e-3), covered where R(o) < -(rho + 1e-3)),
and counts what a warp of 32 lanes runs: the decisions (two passes over all
17 primitives, a round of 32 patches at a time), and the pixels, either a
patch at a time (``sweep-raster-patch``: a pass of the lanes a patch, the warp
as slow as its slowest lane) or, for comparison, the round's pixels a lane
each (every pixel with its own patch's mask, the covered patches' pixels
included).  A pixel tests its patch's first
primitive, returns if it covers the pixel, else every other of the mask.
Work is in capsule evaluations, a polygon counted as ``--polygon`` of them
(four edges and their crossings).  A model, not a profile: it says where the
work is, not what the GPU takes for it.

    python deploy/gpu/patch_model.py --size 128 --width 8 --candidates 48
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..")))

from common.primitives import pose_primitives  # noqa: E402
from common.render import primitive_sdfs  # noqa: E402
from coordinator.bench.scene import bench_scene  # noqa: E402
from worker.frame_tables import PIXEL_MASK, PIXEL_SHIFT, TilingOrder, frame_patches  # noqa: E402

LANES = 32
MARGIN = 1.0e-3  # tiles.TILE_EPS


def primitive_distances(prims, p: int, c: int, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """R_i (17, N) of candidate p in camera c at the points (x, y), float64."""
    return primitive_sdfs(prims.caps[p, c], prims.polys[p, c], prims.poly_r[p, c], x, y)


def patch_decisions(centre: np.ndarray, discs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each patch's decision from its primitives' distances ``centre`` (17, G)
    at its centre: (masks (G, 17) bool, all False where covered; the first, the
    primitive nearest the centre; the limit R(o) + 2 reach the masks compare with)."""
    reach = discs[:, 2].astype(np.float64) + MARGIN
    best = centre.min(axis=0)
    limit = best + 2.0 * reach
    masks = (centre < limit).T & (best >= -reach)[:, None]
    return masks, centre.argmin(axis=0), limit


def camera_counts(prims, p: int, c: int, packed: np.ndarray, ranges: np.ndarray, discs: np.ndarray,
                  cost: np.ndarray, tight: bool = False) -> dict:
    """The counts of one (candidate, camera); with ``tight`` also the masks'
    sizes under the tightest bounds a patch has (``mask_tight``)."""
    u = (packed & PIXEL_MASK).astype(np.float64)
    v = (packed >> PIXEL_SHIFT).astype(np.float64)
    centre = primitive_distances(prims, p, c, discs[:, 0].astype(np.float64), discs[:, 1].astype(np.float64))
    at_pixel = primitive_distances(prims, p, c, u, v)
    masks, firsts, _ = patch_decisions(centre, discs)
    rounds = -(-len(ranges) // LANES)
    counts = {"pixels": len(u), "patches": len(ranges), "covered": 0, "live_pixels": 0, "lane_slots": 0,
              "mask": 0, "mask_tight": 0, "decide": 2.0 * cost.sum() * rounds, "patch_walk": 0.0, "pixel_walk": 0.0}
    pixel_cost = np.zeros(len(u))
    for g, (start, n) in enumerate(ranges):
        mask, first = masks[g], int(firsts[g])
        if not mask.any():
            counts["covered"] += 1
            continue
        if tight:
            # the patch's exact upper bound of R (the largest R_i over its box's
            # corners, exact for a capsule, whose distance is convex; a polygon's
            # R_i(o) + reach) and the exact least R_i over its pixels
            pu, pv = u[start:start + n], v[start:start + n]
            corners = primitive_distances(prims, p, c, np.array([pu.min(), pu.max(), pu.min(), pu.max()]),
                                          np.array([pv.min(), pv.min(), pv.max(), pv.max()]))
            reach = float(discs[g, 2]) + MARGIN
            capsules = np.arange(len(cost)) < prims.caps.shape[2]
            upper = np.where(capsules, corners.max(axis=1), centre[:, g] + reach).min()
            counts["mask_tight"] += int((at_pixel[:, start:start + n].min(axis=1) < upper).sum())
        others = [i for i in np.flatnonzero(mask) if i != first]
        covered_first = at_pixel[first, start:start + n] < 0.0
        per = np.where(covered_first, cost[first], cost[first] + cost[others].sum())
        pixel_cost[start:start + n] = per
        counts["live_pixels"] += int(n)
        counts["lane_slots"] += LANES * -(-int(n) // LANES)
        counts["mask"] += int(mask.sum())
        counts["patch_walk"] += sum(per[j:j + LANES].max() for j in range(0, len(per), LANES))
    counts["pixel_walk"] = sum(pixel_cost[j:j + LANES].max() for j in range(0, len(u), LANES))
    return counts


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=128, help="image side, px")
    ap.add_argument("--width", type=int, default=8, help="patch width, px (the kernel's: 8)")
    ap.add_argument("--candidates", type=int, default=48, help="candidates of the bench scene")
    ap.add_argument("--cameras", type=int, default=5)
    ap.add_argument("--polygon", type=float, default=4.5, help="a polygon's cost in capsule evaluations")
    ap.add_argument("--tight", action="store_true", help="also the masks under the tightest bounds of a patch")
    args = ap.parse_args()
    scene = bench_scene(args.size, args.candidates, args.cameras)
    prims = pose_primitives(scene.poses, scene.shape, scene.cameras)
    cost = np.array([1.0] * prims.caps.shape[2] + [args.polygon] * prims.polys.shape[2])
    order = TilingOrder(args.size, args.size, 1)
    totals: dict[str, float] = {}
    for c in range(args.cameras):
        packed, fine, _ = order.tiles(scene.sils[c])
        (ranges, discs), = frame_patches([(packed, fine)], args.width)
        for p in range(args.candidates):
            for key, value in camera_counts(prims, p, c, packed, ranges, discs, cost, args.tight).items():
                totals[key] = totals.get(key, 0.0) + value
    n = args.candidates * args.cameras
    mean = {key: value / n for key, value in totals.items()}
    live = max(mean["patches"] - mean["covered"], 1e-9)
    print(f"{args.size} px, {args.width} x 4 patches, {args.candidates} candidates x {args.cameras} cameras "
          f"(a polygon = {args.polygon} capsules); a (candidate, camera) on average:")
    print(f"  silhouette pixels {mean['pixels']:.0f}, patches {mean['patches']:.1f} ({mean['covered']:.1f} covered), "
          f"decision rounds {mean['decide'] / (2.0 * cost.sum()):.1f}")
    print(f"  live patches' pixels {mean['live_pixels']:.0f} ({mean['live_pixels'] / live:.1f} a patch, lanes busy "
          f"{mean['live_pixels'] / max(mean['lane_slots'], 1e-9):.0%} a patch at a time), primitives a live patch "
          f"{mean['mask'] / live:.2f}")
    print(f"  warp work, capsule evaluations: decisions {mean['decide']:.0f}, pixels a patch at a time "
          f"{mean['patch_walk']:.0f} (sweep-raster-patch: {mean['decide'] + mean['patch_walk']:.0f}), the round's "
          f"pixels a lane each {mean['pixel_walk']:.0f} (with the decisions: "
          f"{mean['decide'] + mean['pixel_walk']:.0f})")
    if args.tight:
        print(f"  primitives a live patch under the tightest bounds (its corners' largest capsule R_i, each R_i's "
              f"least over its pixels): {mean['mask_tight'] / live:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
