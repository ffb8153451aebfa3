"""WarpPoseChamfer (forward kinematics + projection + render + chamfer on the device) against the numpy reference."""
from __future__ import annotations

from contextlib import contextmanager

import numpy as np
import pytest
import warp as wp

from common.camera import Camera
from common.gestures import GESTURES, gesture_pose
from common.hand import HandShape
from common.primitives import pose_primitives
from common.render import METRICS, ChamferSettings, empty_penalty, render_sdf
from common.rig import default_rig
from worker.evaluators import LocalEvaluator
from worker.frame_tables import SilhouetteFrame
from worker.kernel_config import KernelConfig
from worker.pose_chamfer import WarpPoseChamfer
from worker.sdf import bit_index

DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() > 0 else [])
# the tests' kernels run forward only: no adjoints to compile
wp.set_module_options({"enable_backward": False})
SIZE = (56, 44)  # not square, so a swapped width and height cannot pass


def odd_rig(size: tuple[int, int] = SIZE) -> list[Camera]:
    """Three cameras that exercise every term of the projection: strong radial
    and tangential distortion, skew and an off-centre principal point, and a
    camera close enough that depth varies a lot across the hand."""
    cams = default_rig(3, size)
    cams[0].distortions = np.array([-0.25, 0.08, 0.004, -0.003, 0.02])
    cams[1].matrix[0, 1] = 0.8
    cams[1].matrix[0, 2] += 3.5
    cams[1].matrix[1, 2] -= 2.25
    cams[2] = Camera.look_at("near", size, 40.0, (10.0, 12.0, 32.0), (0.0, 9.0, 0.0), up=(0, 1, 0))
    cams[2].distortions = np.array([0.1, -0.02, 0.0, 0.001, 0.0])
    return cams


@contextmanager
def cpu_blocks(enabled: bool):
    """Warp's CPU device runs blocks of several lanes (the GPU's path) while inside."""
    saved = wp.config.enable_cpu_blocks
    wp.config.enable_cpu_blocks = bool(enabled)
    try:
        yield
    finally:
        wp.config.enable_cpu_blocks = saved


def random_poses(rng: np.random.Generator, count: int) -> np.ndarray:
    """Gestures with large joint noise, palm folds over the whole hard range,
    any global rotation about the rig's view and a shifted position."""
    base = np.stack([gesture_pose(GESTURES[i % 3]) for i in range(count)])
    noise = rng.normal(0.0, 15.0, (count, 27))
    noise[:, 20] = 0.0
    noise[:, 24:27] = rng.normal(0.0, 2.0, (count, 3))
    poses = base + noise
    poses[:, 20] = rng.uniform(-65.0, 40.0, count)
    poses[:, 21:24] = rng.uniform(-40.0, 40.0, (count, 3))
    return poses


def frame_silhouettes(rng: np.random.Generator, shape: HandShape, cams: list[Camera]) -> np.ndarray:
    """Camera 0 sees a nearby pose, camera 1 a random blob, camera 2 nothing."""
    from scipy import ndimage

    width, height = cams[0].size
    near = gesture_pose("paper") + rng.normal(0.0, 3.0, 27) * np.r_[np.ones(24), np.zeros(3)]
    prims = pose_primitives(near[None], shape, cams)
    sils = np.zeros((len(cams), height, width), dtype=bool)
    sils[0] = render_sdf(prims.caps[0, 0], prims.polys[0, 0], prims.poly_r[0, 0], (width, height)) < 0
    sils[1] = ndimage.binary_opening(rng.random((height, width)) < 0.55, iterations=1)
    assert sils[0].any() and sils[1].any()
    return sils


def scene(seed: int, count: int) -> tuple[HandShape, list[Camera], np.ndarray, np.ndarray]:
    """The default hand, the odd rig, a frame of its silhouettes and ``count`` poses, from ``seed``."""
    rng = np.random.default_rng(seed)
    shape = HandShape.default()
    cams = odd_rig()
    sils = frame_silhouettes(rng, shape, cams)
    return shape, cams, sils, random_poses(rng, count)


def test_primitives_equal_numpy_forward_kinematics() -> None:
    rng = np.random.default_rng(11)
    shape = HandShape.default(hand_length=19.0, hand_width=9.5)
    cams = odd_rig()
    poses = random_poses(rng, 24)
    chamfer = WarpPoseChamfer(shape, cams)
    got = chamfer.primitives(poses)
    expected = pose_primitives(poses, shape, cams)
    # float64 geometry on both sides, rounded to float32 at the end: a last-bit
    # difference at most, never a different pixel
    np.testing.assert_allclose(got.caps, expected.caps, rtol=1e-6, atol=1e-4)
    np.testing.assert_allclose(got.polys, expected.polys, rtol=1e-6, atol=1e-4)
    np.testing.assert_allclose(got.poly_r, expected.poly_r, rtol=1e-6)


def test_fingertip_insets_shorten_only_the_distal_capsules_on_both_sides() -> None:
    """Distal capsules that stop short of their tip keypoints (``tip_inset``):
    the kernel's capsules equal the numpy reference's, and differ from the
    seed's capsules only at the five distal ends, by the inset projected."""
    rng = np.random.default_rng(12)
    shape = HandShape.default(hand_length=19.0, hand_width=9.5)
    shape.tip_inset = np.array([0.3, 0.5, 0.2, 0.6, 0.4])
    cams = odd_rig()
    poses = random_poses(rng, 12)
    got = WarpPoseChamfer(shape, cams).primitives(poses)
    expected = pose_primitives(poses, shape, cams)
    np.testing.assert_allclose(got.caps, expected.caps, rtol=1e-6, atol=1e-4)
    np.testing.assert_allclose(got.polys, expected.polys, rtol=1e-6, atol=1e-4)
    seed = pose_primitives(poses, HandShape.default(hand_length=19.0, hand_width=9.5), cams)
    moved = np.abs(got.caps - seed.caps) > 1e-3  # (N, C, 15, 5): ax, ay, bx, by, r
    distal = np.arange(15) % 3 == 2
    assert not moved[:, :, ~distal].any() and not moved[..., [0, 1]].any()
    assert moved[:, :, distal][..., [2, 3]].any(axis=-1).all()


def test_palm_insets_move_only_the_quads_corners_on_both_sides() -> None:
    """A palm quad whose edges sit inside its keypoints (``palm_inset``,
    ``knuckle_inset``) and a triangle of its own radius: the kernel's polygons
    and radii equal the numpy reference's, folded or not; the triangle's
    corners and the capsules stay the seed's."""
    rng = np.random.default_rng(13)
    shape = HandShape.default(hand_length=19.0, hand_width=9.5)
    shape.palm_inset, shape.knuckle_inset, shape.triangle_radius = 0.6, 0.9, 0.5
    cams = odd_rig()
    poses = random_poses(rng, 12)
    got = WarpPoseChamfer(shape, cams).primitives(poses)
    expected = pose_primitives(poses, shape, cams)
    np.testing.assert_allclose(got.polys, expected.polys, rtol=1e-6, atol=1e-4)
    np.testing.assert_allclose(got.poly_r, expected.poly_r, rtol=1e-6)
    seed = pose_primitives(poses, HandShape.default(hand_length=19.0, hand_width=9.5), cams)
    np.testing.assert_allclose(got.caps, seed.caps, rtol=1e-6, atol=1e-4)
    np.testing.assert_allclose(got.polys[:, :, 1], seed.polys[:, :, 1], rtol=1e-6, atol=1e-4)
    np.testing.assert_allclose(got.poly_r[..., 1], seed.poly_r[..., 1] * 0.5 / shape.palm_radius, rtol=1e-5)
    assert (np.abs(got.polys[:, :, 0] - seed.polys[:, :, 0]).max(axis=(-2, -1)) > 0.05).all()


def test_palm_offset_moves_the_polygons_alike_on_both_sides() -> None:
    """Both palm polygons moved along the palm's normal (``palm_offset``), with
    and without insets: the kernel's polygons equal the numpy reference's, the
    capsules stay the seed's, and the polygons move."""
    rng = np.random.default_rng(14)
    cams = odd_rig()
    poses = random_poses(rng, 12)
    seed = pose_primitives(poses, HandShape.default(hand_length=19.0, hand_width=9.5), cams)
    for offset, inset in ((0.4, 0.0), (-0.3, 0.5)):
        shape = HandShape.default(hand_length=19.0, hand_width=9.5)
        shape.palm_offset, shape.palm_inset = offset, inset
        got = WarpPoseChamfer(shape, cams).primitives(poses)
        expected = pose_primitives(poses, shape, cams)
        np.testing.assert_allclose(got.polys, expected.polys, rtol=1e-6, atol=1e-4)
        np.testing.assert_allclose(got.poly_r, expected.poly_r, rtol=1e-6)
        np.testing.assert_allclose(got.caps, seed.caps, rtol=1e-6, atol=1e-4)
        assert (np.abs(got.polys - seed.polys).max(axis=(-2, -1)) > 0.05).all()


@pytest.mark.parametrize("device", DEVICES)
def test_the_rendered_half_can_measure_to_other_silhouettes(device) -> None:
    """``rendered_to``: the rendered half's distances measured to one set of
    silhouettes, the camera half's pixels from another (a silhouette with the
    forearm cut out, and the whole one): the kernel equals the numpy reference,
    which equals the two halves taken from the two chamfers by brute force."""
    from common.render import reference_distances

    rng = np.random.default_rng(15)
    shape = HandShape.default()
    cams = default_rig(3, SIZE)
    poses = random_poses(rng, 6)
    ref = pose_primitives(gesture_pose("paper")[None], shape, cams)
    whole = np.stack([render_sdf(ref.caps[0, c], ref.polys[0, c], ref.poly_r[0, c], SIZE) < 0 for c in range(3)])
    assert whole[:, SIZE[1] // 2:].any() and whole[:, :SIZE[1] // 2].any()
    cut = whole.copy()
    cut[:, SIZE[1] // 2:, :] = False  # the lower half taken out
    prims = pose_primitives(poses, shape, cams)
    split = reference_distances(prims.caps, prims.polys, prims.poly_r, cut, rendered_to=whole)
    rendered_whole = reference_distances(prims.caps, prims.polys, prims.poly_r, whole,
                                         ChamferSettings(metric="half_rendered"))
    camera_cut = reference_distances(prims.caps, prims.polys, prims.poly_r, cut, ChamferSettings(metric="half_camera"))
    np.testing.assert_allclose(split, rendered_whole + camera_cut, rtol=1e-12)
    plain = reference_distances(prims.caps, prims.polys, prims.poly_r, cut)
    assert (np.abs(split - plain) > 1e-3).any()
    # on CUDA the frame's distance transform is the device's (SilhouetteFrame.on_device)
    ev = LocalEvaluator(shape, cams, device=device, threads=1)
    ev.set_frame(0, cut, rendered_to=whole)
    np.testing.assert_allclose(ev.evaluate(poses), split, rtol=1e-4, atol=1e-3)
    ev.set_frame(1, cut)
    np.testing.assert_allclose(ev.evaluate(poses), plain, rtol=1e-4, atol=1e-3)


def test_palm_fold_moves_only_the_ulnar_digits() -> None:
    # a guard on the test above: if the fold were ignored, both sides would
    # have to be wrong the same way for it to pass
    shape = HandShape.default()
    cams = default_rig(1, SIZE)
    chamfer = WarpPoseChamfer(shape, cams)
    flat = gesture_pose("paper")
    folded = flat.copy()
    folded[20] = -40.0
    a, b = chamfer.primitives(np.stack([flat, folded])).caps[:, 0]
    moved = np.any(np.abs(a - b) > 1e-3, axis=1).reshape(5, 3)
    assert not moved[:2].any()  # thumb and index stay
    assert moved[2:].all()  # middle, ring and little turn with the fold


def test_a_hand_without_the_fold_joint_renders_unfolded() -> None:
    """fold = false: the kernel's primitives and distances are those of the numpy reference, which
    ignores pose value 20, for poses folded over the whole range; the folding hand's are not."""
    shape, cams, sils, poses = scene(14, 8)
    rigid = HandShape.default()
    rigid.fold = False
    flat = poses.copy()
    flat[:, 20] = 0.0
    chamfer = WarpPoseChamfer(rigid, cams)
    got = chamfer.primitives(poses)
    expected = pose_primitives(flat, shape, cams)  # the folding hand, unfolded
    np.testing.assert_allclose(got.caps, expected.caps, rtol=1e-6, atol=1e-4)
    chamfer.set_frame(sils)
    reference = LocalEvaluator(rigid, cams, backend="numpy")
    reference.set_frame(0, sils)
    d = chamfer.evaluate_poses(poses)
    np.testing.assert_allclose(d, reference.evaluate(poses), rtol=1e-4, atol=1e-3)
    np.testing.assert_array_equal(d, chamfer.evaluate_poses(flat))
    folding = WarpPoseChamfer(shape, cams)
    folding.set_frame(sils)
    assert np.abs(folding.evaluate_poses(poses) - d).max() > 1.0
    assert poses[:, 20].std() > 10  # the caller's poses are left as they were


@pytest.mark.parametrize("device", DEVICES)
def test_a_kernel_given_a_new_shape_answers_as_one_made_for_it(device: str) -> None:
    """``set_shape`` on a kernel that has evaluated: the distances of a kernel made
    for that shape, bit for bit, at each batch size it keeps (on CUDA, where each
    size has a captured graph, every graph is captured again), and back again."""
    shape, cams, sils, poses = scene(21, 12)
    kept = WarpPoseChamfer(shape, cams, device=device)
    kept.set_frame(sils)
    before = kept.evaluate_poses(poses)
    kept.evaluate_poses(poses[:5])
    for other in [HandShape.default(hand_length=19.0, hand_width=9.5), shape.scaled(1.1), shape]:
        kept.set_shape(other)
        fresh = WarpPoseChamfer(other, cams, device=device)
        fresh.set_frame(sils)
        for n in (12, 5, 1):
            np.testing.assert_array_equal(kept.evaluate_poses(poses[:n]), fresh.evaluate_poses(poses[:n]))
        if other is not shape:  # a shape the frame tells apart
            assert np.abs(kept.evaluate_poses(poses) - before).max() > 0.1
    np.testing.assert_array_equal(kept.evaluate_poses(poses), before)


def layout_config(device: str, layout: str, blocks: str = "", coarse: int | None = None) -> KernelConfig:
    """``layout``'s config on ``device`` (its own defaults), with blocks of
    ``blocks`` lanes and ``coarse`` where given."""
    values = {"layout": layout}
    if blocks:
        values["block_dim"] = int(blocks)
    if coarse is not None:
        values["coarse"] = coarse
    return KernelConfig.from_dict(values, device=device, image_size=SIZE)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("metric", METRICS)
@pytest.mark.parametrize("layout", ["sweep-raster-mask", "sweep-raster-patch/32", "sweep-raster-patch/64",
                                    "sweep-raster-sil/32", "sweep-raster-sil/64"])
def test_pose_kernel_matches_numpy_evaluator(device: str, metric: str, layout: str) -> None:
    """Every kernel against the numpy reference; "/32", "/64": blocks of that
    many lanes, on the CPU too (``enable_cpu_blocks``: the GPU's path)."""
    layout, _, blocks = layout.partition("/")
    settings = ChamferSettings(metric=metric, w1=1.0, w2=0.5 if metric == "chamfer" else 1.0)
    shape, cams, sils, poses = scene(12, 10)
    # an empty rendering in every camera: the hand far off to the side
    poses[-1, 24] = 5000.0
    reference = LocalEvaluator(shape, cams, settings, backend="numpy")
    reference.set_frame(0, sils)
    expected = reference.evaluate(poses)
    with cpu_blocks(bool(blocks)):
        chamfer = WarpPoseChamfer(shape, cams, settings, device=device, config=layout_config(device, layout, blocks))
        chamfer.set_frame(sils)
        got = chamfer.evaluate_poses(poses)
    assert got.shape == (3, 10) and got.dtype == np.float32
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-3)
    if metric == "half_rendered":
        np.testing.assert_allclose(got[:, -1], empty_penalty(SIZE), rtol=1e-6)
    # replaying (a CUDA graph on CUDA) must not accumulate state
    with cpu_blocks(bool(blocks)):
        np.testing.assert_array_equal(chamfer.evaluate_poses(poses), got)


@pytest.mark.parametrize("device", DEVICES)
def test_new_frame_reuses_buffers_and_changes_the_answer(device: str) -> None:
    rng = np.random.default_rng(13)
    shape = HandShape.default()
    cams = odd_rig()
    poses = random_poses(rng, 6)
    first = frame_silhouettes(rng, shape, cams)
    second = first[[1, 0, 2]].copy()
    chamfer = WarpPoseChamfer(shape, cams, device=device)
    chamfer.set_frame(first)
    before = chamfer.evaluate_poses(poses)
    chamfer.set_frame(second)
    after = chamfer.evaluate_poses(poses)
    fresh = WarpPoseChamfer(shape, cams, device=device)
    fresh.set_frame(second)
    np.testing.assert_allclose(after, fresh.evaluate_poses(poses), rtol=1e-6)
    assert not np.allclose(before[:2], after[:2])
    # an empty silhouette (camera 2): D is the penalty everywhere, the second term 0
    rendered = after[2][after[2] < 1e3]
    np.testing.assert_allclose(rendered, empty_penalty(SIZE), rtol=1e-6)


@pytest.mark.parametrize(("layout", "coarse", "blocks"), [
    ("sweep-raster-mask", 2, ""), ("sweep-raster-mask", 4, ""), ("sweep-raster-patch", 2, "32"),
    ("sweep-raster-patch", 4, "32"), ("sweep-raster-sil", 1, "32"), ("sweep-raster-sil", 2, "32"),
    ("sweep-raster-sil", 4, "32"),
])
def test_tilings_agree(layout: str, coarse: int, blocks: str) -> None:
    """Every tile size gives the default's numbers; the block layouts on the CPU
    with ``enable_cpu_blocks``: the lanes-stride-and-reduce path a GPU takes,
    checked here without one."""
    shape, cams, sils, poses = scene(14, 8)
    default = WarpPoseChamfer(shape, cams)
    default.set_frame(sils)
    expected = default.evaluate_poses(poses)
    with cpu_blocks(bool(blocks)):
        chamfer = WarpPoseChamfer(shape, cams, config=layout_config("cpu", layout, blocks, coarse))
        chamfer.set_frame(sils)
        got = chamfer.evaluate_poses(poses)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("metric", METRICS)
def test_silhouette_lists_hold_a_camera_that_sees_the_hand_everywhere(metric: str) -> None:
    """sweep-raster-sil walks every pixel of such a camera from its lists, and a
    hand far off to the side leaves its box empty: the reference's numbers still."""
    settings = ChamferSettings(metric=metric)
    shape, cams, sils, poses = scene(5, 6)
    sils = sils.copy()
    sils[1] = True
    poses[0, 24] = 5000.0
    reference = LocalEvaluator(shape, cams, settings, backend="numpy")
    reference.set_frame(0, sils)
    with cpu_blocks(True):
        chamfer = WarpPoseChamfer(shape, cams, settings, config=layout_config("cpu", "sweep-raster-sil", "32", 4))
        chamfer.set_frame(sils)
        got = chamfer.evaluate_poses(poses)
    np.testing.assert_allclose(got, reference.evaluate(poses), rtol=1e-4, atol=1e-3)


def test_adopted_frame_and_threaded_evaluator_match_one_instance() -> None:
    rng = np.random.default_rng(15)
    shape = HandShape.default()
    cams = odd_rig()
    sils = frame_silhouettes(rng, shape, cams)
    poses = random_poses(rng, 12).astype(np.float32)
    single = WarpPoseChamfer(shape, cams)
    single.set_frame(sils)
    expected = single.evaluate_poses(poses)
    other = WarpPoseChamfer(shape, cams)
    other.adopt_frame(single)
    np.testing.assert_array_equal(other.evaluate_poses(poses), expected)
    threaded = LocalEvaluator(shape, cams, threads=3)
    threaded.set_frame(0, sils)
    np.testing.assert_array_equal(threaded.evaluate(poses), expected)
    threaded.close()


def test_checked_poses_keep_their_type_and_refuse_non_finite_values() -> None:
    """A batch is checked as it comes (float32, float64, integers or nested
    lists), converted only by the copy into the batch's buffer, and a NaN or an
    infinity anywhere is refused before any buffer is made: a refused batch of
    a new size leaves the kept ones as they were."""
    from worker.pose_chamfer import checked_poses

    rng = np.random.default_rng(4)
    poses = rng.normal(0.0, 30.0, (5, 27))
    for given, dtype in ((poses.astype(np.float32), np.float32), (poses, np.float64), (poses.astype(np.int64), np.int64),
                         (poses.astype(np.float32).tolist(), np.float64)):
        got = checked_poses(given)
        assert got.dtype == dtype
        np.testing.assert_array_equal(got, np.asarray(given))
    for bad in (np.nan, np.inf, -np.inf):
        given = poses.astype(np.float32)
        given[3, 26] = bad
        with pytest.raises(ValueError, match="poses: contains non-finite values"):
            checked_poses(given)
    shape, cams, sils, batch = scene(22, 4)
    chamfer = WarpPoseChamfer(shape, cams)
    chamfer.set_frame(sils)
    expected = chamfer.evaluate_poses(batch)
    bad = np.zeros((9, 27))
    bad[4, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        chamfer.evaluate_poses(bad)
    assert chamfer._poses.shape[0] == 4 and not chamfer._kept_batches
    np.testing.assert_array_equal(chamfer.evaluate_poses(batch), expected)


def test_pose_chamfer_rejects_bad_input() -> None:
    shape = HandShape.default()
    cams = odd_rig()
    chamfer = WarpPoseChamfer(shape, cams)
    with pytest.raises(RuntimeError, match="before set_frame"):
        chamfer.evaluate_poses(np.zeros((2, 27)))
    with pytest.raises(ValueError, match=r"sils: expected shape \(3, 44, 56\)"):
        chamfer.set_frame(np.zeros((3, 56, 44), dtype=bool))
    chamfer.set_frame(np.zeros((3, 44, 56), dtype=bool))
    with pytest.raises(ValueError, match=r"poses: expected shape \(\*, 27\), got \(2, 26\)"):
        chamfer.evaluate_poses(np.zeros((2, 26)))
    with pytest.raises(ValueError, match="non-finite"):
        chamfer.evaluate_poses(np.full((1, 27), np.nan))
    assert chamfer.evaluate_poses(np.zeros((0, 27))).shape == (3, 0)
    with pytest.raises(ValueError, match="image size"):
        WarpPoseChamfer(shape, [cams[0], default_rig(1, (32, 32))[0]])
    with pytest.raises(ValueError, match="tiling"):
        WarpPoseChamfer(shape, cams, config=layout_config("cpu", "sweep-raster-mask", coarse=chamfer.coarse * 2)
                        ).adopt_frame(chamfer)
    with pytest.raises(ValueError, match="image size: the sweep-raster-mask layout takes up to 32767 px a side, "
                                         "got 8x40000"):
        WarpPoseChamfer(shape, default_rig(1, (8, 40000)))
    with pytest.raises(ValueError, match="image size: the silhouette tables take up to 32767 px a side, got 40000x8"):
        SilhouetteFrame((40000, 8), 1, 1.0, "cpu")
    with pytest.raises(ValueError, match="sweep-raster-patch runs blocks of lanes, on the CPU only with "
                                         "wp.config.enable_cpu_blocks"):
        WarpPoseChamfer(shape, cams, config=layout_config("cpu", "sweep-raster-patch"))
    # wider than 4096 px: no tile fits the CPU kernel's band
    with pytest.raises(ValueError, match="takes images up to 4096 px wide; use a CUDA device"):
        WarpPoseChamfer(shape, default_rig(1, (4100, 8)))


def test_summed_area_table_sums_any_box() -> None:
    from worker.frame_tables import summed_area_table

    rng = np.random.default_rng(17)
    dist = (rng.random((37, 51)) * 300.0).astype(np.float32)
    sat = summed_area_table(dist)
    assert sat.shape == (38, 52) and sat.dtype == np.float64
    for _ in range(20):
        v0, v1 = sorted(rng.integers(0, 37, 2))
        u0, u1 = sorted(rng.integers(0, 51, 2))
        box = sat[v1 + 1, u1 + 1] - sat[v0, u1 + 1] - sat[v1 + 1, u0] + sat[v0, u0]
        assert box == pytest.approx(dist[v0:v1 + 1, u0:u1 + 1].sum(dtype=np.float64), rel=1e-12, abs=1e-9)


@pytest.mark.parametrize("coarse", [1, 2, 4])
def test_silhouette_tiles_list_pixels_in_walking_order(coarse: int) -> None:
    from worker.frame_tables import silhouette_tiles

    rng = np.random.default_rng(coarse)
    for density in (0.3, 0.02, 1.0):
        sil = rng.random((37, 53)) < density  # sizes that are no multiple of any tile
        sil[:, 40:] = False  # and empty tiles
        _check_walk_order(sil, coarse)
    empty = silhouette_tiles(np.zeros((9, 9), dtype=bool), coarse)
    assert [a.shape for a in empty] == [(0, 2), (0, 4), (0, 4)]
    one = silhouette_tiles(np.ones((1, 1), dtype=bool), coarse)
    assert [a.tolist() for a in one] == [[[0, 0]], [[0, 0, 0, 1]], [[0, 0, 0, 1]]]


@pytest.mark.parametrize("coarse", [1, 2, 4])
def test_coarse_tile_index_finds_each_tiles_silhouette_list(coarse: int) -> None:
    """``sil_coarse_at`` names, for every coarse tile of the image, its entry in
    ``sil_coarse`` (-1 where the tile holds no silhouette pixel), for every
    camera of a frame, and a later frame's index replaces the earlier one's."""
    from worker.frame_tables import TILE_SIZE, SilhouetteFrame

    rng = np.random.default_rng(40 + coarse)
    height, width = 37, 53  # no multiple of any tile
    span = TILE_SIZE * coarse
    frame = SilhouetteFrame((width, height), 2, 99.0, "cpu", coarse=coarse)
    for density in (0.05, 0.4):
        sils = rng.random((2, height, width)) < density
        sils[1, :, 30:] = False
        frame.upload(sils)
        at = frame.tables.sil_coarse_at.numpy()
        coarse_tiles = frame.tables.sil_coarse.numpy()
        across = -(-width // span)
        assert frame.tables.coarse_across == across and at.shape == (2, across * -(-height // span))
        for c in range(2):
            for cell in range(at.shape[1]):
                tx, ty = cell % across, cell // across
                holds = sils[c, ty * span:(ty + 1) * span, tx * span:(tx + 1) * span].any()
                if not holds:
                    assert at[c, cell] == -1
                else:
                    assert tuple(coarse_tiles[c, at[c, cell], :2]) == (tx * span, ty * span)


def _check_walk_order(sil: np.ndarray, coarse: int) -> None:
    from worker.frame_tables import TILE_SIZE, silhouette_tiles

    span = TILE_SIZE * coarse
    height, width = sil.shape
    # the walk written out: coarse tiles row by row, their fine tiles row by row,
    # their pixels row by row
    want_px, want_fine, want_coarse = [], [], []
    for cv in range(0, height, span):
        for cu in range(0, width, span):
            first = len(want_fine)
            for fv in range(cv, min(cv + span, height), TILE_SIZE):
                for fu in range(cu, min(cu + span, width), TILE_SIZE):
                    px = [(u, v) for v in range(fv, min(fv + TILE_SIZE, height))
                          for u in range(fu, min(fu + TILE_SIZE, width)) if sil[v, u]]
                    if px:
                        want_fine.append((fu, fv, len(want_px), len(px)))
                        want_px += px
            if len(want_fine) > first:
                want_coarse.append((cu, cv, first, len(want_fine) - first))
    pixels, fine, tiles = silhouette_tiles(sil, coarse)
    np.testing.assert_array_equal(pixels, np.array(want_px, dtype=np.int32).reshape(-1, 2))
    np.testing.assert_array_equal(fine, np.array(want_fine, dtype=np.int32).reshape(-1, 4))
    np.testing.assert_array_equal(tiles, np.array(want_coarse, dtype=np.int32).reshape(-1, 4))


def test_device_distance_transform_and_sat_equal_the_host_tables() -> None:
    """The tables a CUDA device builds itself (run here on Warp's CPU device) equal
    the host's: the distance transform to the bit, the summed-area table to float64
    rounding; an empty camera gets the penalty everywhere."""
    from worker.frame_tables import SilhouetteFrame

    rng = np.random.default_rng(21)
    shape = HandShape.default()
    cams = odd_rig()
    sils = frame_silhouettes(rng, shape, cams)  # camera 2 is empty
    host = SilhouetteFrame(SIZE, 3, 77.0, "cpu", coarse=2, on_device=False)
    dev = SilhouetteFrame(SIZE, 3, 77.0, "cpu", coarse=2, on_device=True)
    host.upload(sils)
    dev.upload(sils)
    np.testing.assert_array_equal(dev.tables.dist.numpy(), host.tables.dist.numpy())
    np.testing.assert_allclose(dev.tables.sat.numpy(), host.tables.sat.numpy(), rtol=1e-12, atol=1e-9)
    assert np.all(dev.tables.dist.numpy()[2] == np.float32(77.0))
    for name in ("sil_pixels", "sil_count", "sil_tiles", "sil_coarse", "sil_coarse_count"):
        np.testing.assert_array_equal(getattr(dev.tables, name).numpy(), getattr(host.tables, name).numpy())
    # each camera's list holds its silhouette's pixels once each, packed u | v << 16
    for c in range(3):
        codes = dev.tables.sil_pixels.numpy()[c, : dev.tables.sil_count.numpy()[c]]
        v, u = np.nonzero(sils[c])
        assert sorted((codes & 0xFFFF).astype(int) + 100_000 * (codes >> 16)) == sorted(u + 100_000 * v)
    # a second frame into the same buffers: no state left from the first
    sils2 = sils[[1, 0, 2]]
    host.upload(sils2)
    dev.upload(sils2)
    np.testing.assert_array_equal(dev.tables.dist.numpy(), host.tables.dist.numpy())


@wp.kernel
def _bit_index_kernel(out: wp.array(dtype=int)):
    i = wp.tid()
    from_low = int(1) << i
    out[i] = bit_index(from_low)


def test_bit_index_finds_every_bit_a_mask_can_hold() -> None:
    """The kernels' set-bit loops index primitives by it."""
    out = wp.zeros(31, dtype=int, device="cpu")
    wp.launch(_bit_index_kernel, dim=31, outputs=[out], device="cpu")
    np.testing.assert_array_equal(out.numpy(), np.arange(31))


def test_alternating_batch_sizes_keep_their_buffers_and_answers() -> None:
    """A tracker alternates its particle batch with one estimate a frame: each size
    keeps its buffers (and on CUDA its graph), and the answers stay those of a
    fresh instance, also after a new frame."""
    rng = np.random.default_rng(17)
    shape = HandShape.default()
    cams = odd_rig()
    sils = frame_silhouettes(rng, shape, cams)
    batch, single = random_poses(rng, 9), random_poses(rng, 1)
    chamfer = WarpPoseChamfer(shape, cams)
    chamfer.set_frame(sils)
    first = chamfer.evaluate_poses(batch)
    buffers = chamfer._poses
    one = chamfer.evaluate_poses(single)
    np.testing.assert_array_equal(chamfer.evaluate_poses(batch), first)
    assert chamfer._poses is buffers  # kept, not re-made
    chamfer.set_frame(sils[[1, 0, 2]])
    fresh = WarpPoseChamfer(shape, cams)
    fresh.set_frame(sils[[1, 0, 2]])
    np.testing.assert_array_equal(chamfer.evaluate_poses(single), fresh.evaluate_poses(single))
    np.testing.assert_array_equal(chamfer.evaluate_poses(batch), fresh.evaluate_poses(batch))
    assert not np.array_equal(one, chamfer.evaluate_poses(single))
    for size in range(2, 2 + WarpPoseChamfer.BATCH_SIZES_KEPT + 1):
        chamfer.evaluate_poses(random_poses(rng, size))
    assert len(chamfer._kept_batches) == WarpPoseChamfer.BATCH_SIZES_KEPT


