"""Reference renderer, chamfer distances and their Warp kernel."""
from __future__ import annotations

import types

import cv2
import numpy as np
import pytest
import warp as wp
from scipy import ndimage

from common.render import (
    METRICS,
    ChamferSettings,
    camera_distance_transform,
    distance_from_sdf,
    empty_penalty,
    reference_distances,
    render_sdf,
)

DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() > 0 else [])


def hand_primitives(
    rng: np.random.Generator,
    size: tuple[int, int],
    scale: float = 1.0,
    margin: float = 0.0,
    thickness: float = 1.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A hand-like primitive set: a palm quad, a palm triangle, five 3-capsule digits.

    The quad gets a dented edge (non-convex) and the triangle repeats its last
    vertex, the layout the renderer must accept.
    """
    width, height = size
    centre = np.array([width / 2, height / 2]) + rng.uniform(-margin, margin, 2)
    half = 0.12 * scale * min(width, height)
    quad = centre + half * np.array([[-1.0, -1.0], [1.0, -1.1], [0.9, 1.0], [0.0, 0.3]])
    quad += rng.uniform(-0.1, 0.1, quad.shape) * half
    tri = centre + half * np.array([[-1.0, -1.0], [0.0, 0.3], [-1.2, 0.8], [-1.2, 0.8]])
    caps = []
    for digit in range(5):
        angle = -np.pi / 2 + (digit - 2) * 0.35 + rng.uniform(-0.15, 0.15)
        direction = np.array([np.cos(angle), np.sin(angle)])
        start = centre + 1.2 * half * direction
        for _ in range(3):
            end = start + half * rng.uniform(0.4, 0.7) * direction
            caps.append([*start, *end, thickness * scale * rng.uniform(1.5, 2.5)])
            start = end
            direction = direction + rng.uniform(-0.2, 0.2, 2)
            direction /= np.linalg.norm(direction)
    polys = np.stack([quad, tri])
    poly_r = thickness * scale * rng.uniform(1.0, 2.5, 2)
    return (
        np.asarray(caps, dtype=np.float32),
        polys.astype(np.float32),
        poly_r.astype(np.float32),
    )


def random_primitives(
    rng: np.random.Generator, size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unstructured primitives anywhere in the image, some crossing its border."""
    width, height = size
    lo = np.array([-4.0, -4.0])
    hi = np.array([width + 4.0, height + 4.0])
    ends = rng.uniform(np.tile(lo, 2), np.tile(hi, 2), (15, 4))
    # short segments keep the hand from covering the whole image
    ends[:, 2:] = ends[:, :2] + rng.uniform(-8, 8, (15, 2))
    caps = np.concatenate([ends, rng.uniform(0.5, 3.0, (15, 1))], axis=1)
    polys = rng.uniform(lo, hi, (2, 4, 2))
    polys[1, 3] = polys[1, 2]
    return caps.astype(np.float32), polys.astype(np.float32), rng.uniform(0, 2, 2).astype(np.float32)


def batch(
    sets: list[tuple[np.ndarray, np.ndarray, np.ndarray]], num_cameras: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stack primitive sets into (P, C, ...) arrays, rotating sets across cameras."""
    num_candidates = len(sets)
    pick = [[sets[(p + c) % num_candidates] for c in range(num_cameras)] for p in range(num_candidates)]
    return tuple(
        np.array([[cam[k] for cam in row] for row in pick], dtype=np.float32) for k in range(3)
    )


def test_outside_sdf_is_distance_to_rendered_silhouette() -> None:
    size = (48, 40)
    rng = np.random.default_rng(0)
    for trial in range(4):
        caps, polys, poly_r = hand_primitives(rng, size, margin=2.0, thickness=1.5)
        if trial == 3:
            # a zero-area triangle: the polygon term reduces to a rounded segment
            polys[1] = [[10, 10], [20, 15], [30, 20], [30, 20]]
        sdf = render_sdf(caps, polys, poly_r, size)
        inside = sdf < 0
        assert inside.any() and not inside.all()
        edt = ndimage.distance_transform_edt(~inside)
        outside = ~inside
        # pixel centres inside the shape are never closer than the shape itself,
        # and a shape at least ~4 px thick has one within a pixel of its boundary
        gap = edt[outside] - sdf[outside]
        assert gap.min() >= -1e-9
        assert gap.max() <= 1.0


def test_camera_distance_transform_is_exact_and_repeats_to_the_bit() -> None:
    rng = np.random.default_rng(3)
    cases = [ndimage.binary_opening(rng.random((40, 57)) < 0.6, iterations=1)]
    for size in ((48, 40), (97, 64)):
        caps, polys, poly_r = hand_primitives(rng, size)
        cases.append(render_sdf(caps, polys, poly_r, size) < 0)
    single = np.zeros((33, 70), dtype=bool)
    single[31, 2] = True  # the far corner is 68 px away: no chamfer-mask approximation survives
    cases.append(single)
    for sil in cases:
        assert sil.any() and not sil.all()
        got = camera_distance_transform(sil)
        assert got.dtype == np.float32 and got.shape == sil.shape
        # exact: brute force over every silhouette pixel
        v, u = np.nonzero(sil)
        yy, xx = np.mgrid[: sil.shape[0], : sil.shape[1]]
        brute = np.sqrt(((yy[..., None] - v) ** 2 + (xx[..., None] - u) ** 2).min(axis=-1))
        np.testing.assert_allclose(got, brute, rtol=1e-7, atol=0)
        # and the same bits every call (a threaded transform once broke same-seed runs)
        for _ in range(5):
            np.testing.assert_array_equal(camera_distance_transform(sil), got)
    empty = camera_distance_transform(np.zeros((10, 20), dtype=bool), penalty=7.5)
    np.testing.assert_array_equal(empty, np.full((10, 20), 7.5, dtype=np.float32))


def test_capsule_distance_matches_dense_sampling() -> None:
    size = (48, 40)
    rng = np.random.default_rng(1)
    far = np.float32(1e4)
    for trial in range(3):
        caps = np.full((15, 5), far, dtype=np.float32)
        caps[:, 4] = 0
        a = rng.uniform(0, 48, 2)
        b = a if trial == 0 else rng.uniform(0, 48, 2)
        r = rng.uniform(0.5, 5.0)
        caps[0] = [*a, *b, r]
        polys = np.full((2, 4, 2), far, dtype=np.float32)
        sdf = render_sdf(caps, polys, np.zeros(2, np.float32), size)

        t = np.linspace(0.0, 1.0, 2001)
        a64, b64 = caps[0, :2].astype(np.float64), caps[0, 2:4].astype(np.float64)
        samples = a64 + t[:, None] * (b64 - a64)
        y, x = np.mgrid[0 : size[1], 0 : size[0]]
        pixels = np.stack([x.ravel(), y.ravel()], axis=1).astype(np.float64)
        nearest = np.min(np.linalg.norm(pixels[:, None, :] - samples[None], axis=2), axis=1)
        brute = nearest.reshape(size[1], size[0]) - float(caps[0, 4])
        step = np.linalg.norm(b64 - a64) / 2000
        np.testing.assert_allclose(sdf, brute, atol=step / 2 + 1e-9)
        assert np.all(sdf <= brute + 1e-9)


def test_polygon_sign_and_distance_match_opencv() -> None:
    size = (48, 40)
    rng = np.random.default_rng(2)
    far = np.float32(1e4)
    caps = np.full((15, 5), far, dtype=np.float32)
    caps[:, 4] = 0
    polygons = [
        np.array([[5, 5], [40, 8], [30, 35], [20, 15]], np.float32),  # non-convex dart
        np.array([[8, 30], [25, 4], [44, 33], [44, 33]], np.float32),  # triangle, repeated vertex
        rng.uniform(2, 46, (4, 2)).astype(np.float32),  # may self-intersect
    ]
    y, x = np.mgrid[0 : size[1], 0 : size[0]]
    for vertices in polygons:
        polys = np.stack([vertices, np.full((4, 2), far, np.float32)])
        sdf = render_sdf(caps, polys, np.zeros(2, np.float32), size)
        contour = vertices.reshape(-1, 1, 2)
        expected = np.array(
            [-cv2.pointPolygonTest(contour, (float(u), float(v)), True) for u, v in zip(x.ravel(), y.ravel())]
        ).reshape(sdf.shape)
        np.testing.assert_allclose(np.abs(sdf), np.abs(expected), atol=1e-4)
        decided = np.abs(expected) > 1e-3
        simple = vertices is not polygons[2]
        if simple:
            # OpenCV's sign is the winding rule; it agrees with even-odd on simple polygons
            np.testing.assert_array_equal(np.sign(sdf[decided]), np.sign(expected[decided]))


def warp_distances(caps: np.ndarray, polys: np.ndarray, poly_r: np.ndarray, sils: np.ndarray,
                   settings: ChamferSettings | None = None, device: str = "cpu",
                   layout: str = "sweep-raster-mask") -> np.ndarray:
    """(C, P) float32 of ``layout``'s chamfer kernel given primitives (not poses):
    their records, the frame's tables and one launch, as ``WarpPoseChamfer``
    makes them (a block layout on the CPU with ``enable_cpu_blocks``)."""
    from test_pixel_bounds import records_of
    from test_pose_chamfer import cpu_blocks
    from worker.frame_tables import SilhouetteFrame
    from worker.kernel_config import KernelConfig
    from worker.pose_chamfer import LAYOUTS, layout_kernel

    settings = settings or ChamferSettings()
    num_cameras, height, width = np.shape(sils)
    num_p = len(caps)
    spec = LAYOUTS[layout]
    config = KernelConfig.from_dict({"layout": layout}, device, (width, height))
    penalty = settings.penalty_for((width, height))
    prims = records_of(types.SimpleNamespace(caps=caps, polys=polys, poly_r=poly_r), device)
    prims.scratch = wp.zeros(num_p * num_cameras * spec.band[0], dtype=wp.uint32, device=device)
    prims.scratch_words, prims.row_words = spec.band
    frame = SilhouetteFrame((width, height), num_cameras, penalty, device, config.coarse, patches=spec.patches)
    frame.upload(sils)
    out = wp.zeros((num_cameras, num_p), dtype=wp.float32, device=device)
    inputs = [prims, frame.tables, METRICS.index(settings.metric), float(settings.w1), float(settings.w2),
              float(penalty)]
    with cpu_blocks(spec.blocks):
        if spec.blocks:
            wp.launch_tiled(layout_kernel(config, device=device), dim=(num_p, num_cameras), inputs=inputs,
                            outputs=[out], block_dim=config.block_dim, device=device)
        else:
            wp.launch(layout_kernel(config, device=device), dim=(num_p, num_cameras, 1), inputs=inputs,
                      outputs=[out], device=device)
    return out.numpy()


def _frame_and_batch(
    seed: int, size: tuple[int, int], num_cameras: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    sets = [hand_primitives(rng, size, margin=6.0) for _ in range(3)]
    sets += [random_primitives(rng, size) for _ in range(2)]
    # an empty rendering: everything off-image
    off = hand_primitives(rng, size)
    sets.append((off[0] + np.float32([500, 0, 500, 0, 0]), off[1] - 500, off[2]))
    caps, polys, poly_r = batch(sets, num_cameras)
    width, height = size
    sils = np.zeros((num_cameras, height, width), dtype=bool)
    # camera 0 sees a rendered hand, camera 1 a random blob, the last nothing
    sils[0] = render_sdf(*hand_primitives(rng, size, margin=4.0), size) < 0
    sils[1] = ndimage.binary_opening(rng.random((height, width)) < 0.55, iterations=1)
    return caps, polys, poly_r, sils


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize(("metric", "layout"), [(metric, "sweep-raster-mask") for metric in METRICS]
                         + [("chamfer", "sweep-raster-patch"), ("ssd", "sweep-raster-sil")])
@pytest.mark.parametrize("size", [(48, 40), (64, 64)])
def test_warp_matches_reference(device: str, metric: str, layout: str, size: tuple[int, int]) -> None:
    """Hands and random primitives (not from poses) through each kernel."""
    settings = ChamferSettings(metric=metric, w1=1.0, w2=0.5 if metric == "chamfer" else 1.0)
    caps, polys, poly_r, sils = _frame_and_batch(3, size, num_cameras=3)
    assert not sils[2].any()
    expected = reference_distances(caps, polys, poly_r, sils, settings)
    got = warp_distances(caps, polys, poly_r, sils, settings, device, layout)
    assert got.shape == expected.shape == (3, len(caps))
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("device", DEVICES)
def test_warp_empty_cases_use_penalty(device: str) -> None:
    size = (48, 40)
    caps, polys, poly_r, sils = _frame_and_batch(4, size, num_cameras=3)
    got = warp_distances(caps, polys, poly_r, sils, ChamferSettings(), device=device)
    diagonal = empty_penalty(size)
    # off-image candidate (last): first term is the penalty
    assert got[0, -1] >= diagonal
    # empty silhouette: D is the penalty everywhere, second term is 0
    rendered = got[2, :-1]
    np.testing.assert_allclose(rendered, diagonal, rtol=1e-6)


@pytest.mark.parametrize("device", DEVICES)
def test_chamfer_zero_on_self_and_grows_with_translation(device: str) -> None:
    size = (64, 64)
    rng = np.random.default_rng(5)
    # small enough that the moved fingertip stays on the image
    caps, polys, poly_r = hand_primitives(rng, size, scale=0.7)
    sil = render_sdf(caps, polys, poly_r, size) < 0
    dist_camera = camera_distance_transform(sil)
    settings = ChamferSettings()
    assert distance_from_sdf(render_sdf(caps, polys, poly_r, size), dist_camera, sil, settings) == 0.0

    # move the middle fingertip outwards, along its own axis
    tip = 8
    axis = caps[tip, 2:4] - caps[tip, 0:2]
    axis /= np.linalg.norm(axis)
    moved = []
    for step in range(7):
        shifted = caps.copy()
        shifted[tip, :4] += np.float32(2.0 * step) * np.tile(axis, 2)
        moved.append((shifted, polys, poly_r))
    reference = np.array(
        [distance_from_sdf(render_sdf(*m, size), dist_camera, sil, settings) for m in moved]
    )
    assert reference[0] == 0.0
    assert np.all(np.diff(reference) > 0)

    batch_caps, batch_polys, batch_r = batch(moved, 1)
    # batch() rotates sets across cameras; with one camera row p is step p
    got = warp_distances(batch_caps, batch_polys, batch_r, sil[None], settings, device=device)[0]
    np.testing.assert_allclose(got, reference, rtol=1e-4, atol=1e-3)


def test_settings_validation_and_round_trip() -> None:
    with pytest.raises(ValueError, match="metric"):
        ChamferSettings(metric="hausdorff")
    with pytest.raises(ValueError, match="w1"):
        ChamferSettings(w1=-1.0)
    with pytest.raises(ValueError, match="w2"):
        ChamferSettings(w2=float("nan"))
    with pytest.raises(ValueError, match="empty_penalty"):
        ChamferSettings(empty_penalty=0.0)
    with pytest.raises(ValueError, match="unknown"):
        ChamferSettings.from_dict({"metric": "ssd", "gamma": 0.5})
    settings = ChamferSettings(metric="half_camera", w1=2.0, w2=0.25, empty_penalty=99.0)
    assert ChamferSettings.from_dict(settings.to_dict()) == settings


def test_shape_errors_name_expected_and_actual() -> None:
    size = (48, 40)
    caps, polys, poly_r = hand_primitives(np.random.default_rng(6), size)
    with pytest.raises(ValueError, match=r"caps: expected shape \(15, 5\), got \(14, 5\)"):
        render_sdf(caps[:14], polys, poly_r, size)
    bc, bp, br = batch([(caps, polys, poly_r)], 2)
    sils = np.zeros((3, 40, 48), dtype=bool)
    with pytest.raises(ValueError, match="sils: expected shape"):
        reference_distances(bc, bp, br, sils)
    with pytest.raises(ValueError, match="polys: expected shape"):
        reference_distances(bc, bp[:, :, :1], br, sils[:2])
