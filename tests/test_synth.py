from collections import Counter

import numpy as np
import pytest

from common.camera import load_calibration
from common.hand import HandShape
from common.primitives import pose_primitives
from common.render import ChamferSettings, reference_distances
from common.sequence import Sequence
from coordinator.synthesis.synth import SynthSettings, add_faults, gesture_order, make_truth, synthesize


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gesture_order_uses_every_ordered_transition_equally(seed):
    order = gesture_order(60, np.random.default_rng(seed))
    assert len(order) == 61
    pairs = Counter(zip(order[:-1], order[1:]))
    assert len(pairs) == 6 and set(pairs.values()) == {10}
    assert all(a != b for a, b in zip(order[:-1], order[1:]))


def test_rps_truth_labels_every_fifth_frame():
    s = SynthSettings(transitions=60, frames_per_transition=10, seed=4)
    poses, labels, _ = make_truth(s)
    assert len(poses) == s.total_frames()
    assert sorted(labels) == list(range(0, len(poses), 5))
    counts = Counter(labels.values())
    assert set(counts) == {"rock", "paper", "scissors", "transition"}
    assert counts["transition"] > 20
    # the hand also moves globally
    assert np.ptp(poses[:, 24:27], axis=0).min() > 1.0 and np.ptp(poses[:, 21:24], axis=0).min() > 5.0


@pytest.fixture(scope="module")
def small_seq(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "seq"
    s = SynthSettings(transitions=6, frames_per_transition=6, num_cameras=3, image_size=48, seed=9)
    synthesize(out, s, progress=False)
    return out, s


def test_synth_writes_a_readable_sequence(small_seq):
    out, s = small_seq
    seq = Sequence.open(out)
    assert seq.info.num_frames == s.total_frames() and len(seq.info.cameras) == 3
    truth = seq.truth()
    kp = seq.keypoints2d()
    assert sorted(kp.frames) == list(range(0, s.total_frames(), 15))
    # labelled 2D keypoints are the projections of the true 3D keypoints (plus 0.5 px noise)
    cams = load_calibration(seq.calibration_path)
    f = 15
    for c in cams:
        proj = c.project(truth.keypoints3d[f])
        assert np.abs(kp.frames[f][c.name][:, :2] - proj).max() < 3.0
        assert set(np.unique(kp.frames[f][c.name][:, 2])) <= {1.0, 0.1}


def test_synth_silhouettes_are_renderings_of_the_truth(small_seq):
    out, _ = small_seq
    seq = Sequence.open(out)
    truth = seq.truth()
    cams = load_calibration(seq.calibration_path)
    shape = HandShape.load(out / "hand.toml")
    for f in (0, 17):
        sils = seq.read_silhouettes(f)
        assert sils.any(axis=(1, 2)).all()
        prims = pose_primitives(truth.poses[f][None], shape, cams)
        d = reference_distances(prims.caps, prims.polys, prims.poly_r, sils, ChamferSettings())
        assert np.all(d < 1e-9)
        moved = truth.poses[f].copy()
        moved[25] += 2.0
        prims = pose_primitives(moved[None], shape, cams)
        assert np.all(reference_distances(prims.caps, prims.polys, prims.poly_r, sils) > 0.5)


def test_synth_refuses_a_non_empty_folder_and_leaves_nothing_half_written(small_seq, tmp_path):
    out, s = small_seq
    before = sorted(p.name for p in out.iterdir())
    with pytest.raises(FileExistsError):
        synthesize(out, s, progress=False)
    assert sorted(p.name for p in out.iterdir()) == before
    assert not list(out.parent.glob(".*partial"))


def test_faults_perturb_the_contour_only_a_little():
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:64, 0:64]
    mask = (xx - 32) ** 2 + (yy - 30) ** 2 < 15 ** 2
    faulty = add_faults(mask, rng)
    changed = np.sum(faulty != mask)
    assert 10 < changed < 0.25 * mask.sum()


def test_variants_differ():
    base = dict(transitions=6, frames_per_transition=6, seed=1)
    easy, _, _ = make_truth(SynthSettings(variant="easy", **base))
    rps, _, _ = make_truth(SynthSettings(variant="rps", **base))
    assert easy.shape == rps.shape and not np.allclose(easy, rps)
    with pytest.raises(ValueError, match="transitions"):
        SynthSettings(transitions=7)


def test_rasterize_equals_the_rendered_field_to_the_bit():
    """The silhouette drawn primitive by primitive is render_field's R < 0, pixel for pixel."""
    from common.hand import HandShape
    from common.primitives import pose_primitives
    from common.rig import default_rig
    from coordinator.synthesis.synth import SynthSettings, make_truth, rasterize, render_field

    poses, _, _ = make_truth(SynthSettings(transitions=6, seed=9))
    rng = np.random.default_rng(3)
    poses = poses[rng.choice(len(poses), 12, replace=False)]
    poses[:6, 24:27] += rng.normal(0, 25, (6, 3))  # some hands partly off the image
    for size in ((96, 96), (64, 80)):
        cams = default_rig(5, size)
        prims = pose_primitives(poses, HandShape.default(), cams)
        for p in range(len(poses)):
            for c in range(len(cams)):
                args = (prims.caps[p, c], prims.polys[p, c], prims.poly_r[p, c], size)
                np.testing.assert_array_equal(rasterize(*args), render_field(*args) < 0)
