"""Shape from silhouettes (coordinator.calibration.shape): a take drawn from a hand
whose widths are known, calibrated from the default widths with the true poses."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from common.camera import load_calibration, save_calibration
from common.errors import FormatError
from common.hand import HandShape, forward_kinematics
from common.sequence import Sequence, Truth

from coordinator.calibration.shape import (
    FrameScorer,
    calibrate_shape,
    calibrate_shape_files,
    palm_spread,
    pattern_search,
    refine_poses,
    width_scaled,
)
from coordinator.synthesis.synth import SynthSettings, synthesize

# per-segment radius factors of the drawn hand against the default: 15-25% either
# way, thicker and thinner segments mixed within a digit
RADIUS_FACTORS = np.array([[1.25, 1.15, 0.80],
                           [0.80, 0.85, 1.20],
                           [1.20, 1.25, 0.85],
                           [0.78, 1.20, 1.15],
                           [1.25, 0.80, 0.82]])
PALM_FACTOR = 1.3
WIDTH_FACTOR = 1.2  # the knuckles' spread
WRIST_FACTOR = 0.85  # the wrist's, narrower


def true_hand() -> HandShape:
    h = width_scaled(HandShape.default(), WIDTH_FACTOR, WRIST_FACTOR)
    h.radii = HandShape.default().radii * RADIUS_FACTORS
    h.palm_radius = HandShape.default().palm_radius * PALM_FACTOR
    return h


@pytest.fixture(scope="module")
def take(tmp_path_factory):
    """8 frames, 4 cameras, 80 px, drawn by phalanx's renderer from ``true_hand``."""
    root = tmp_path_factory.mktemp("shape")
    seq = root / "seq"
    synthesize(seq, SynthSettings(num_cameras=4, image_size=80, transitions=6, frames=8, seed=3),
               shape=true_hand(), progress=False)
    start = root / "start.toml"
    HandShape.default().save(start)
    return seq, start


def test_width_scaled_spreads_the_palm_and_keeps_lengths():
    h = HandShape.default()
    w = width_scaled(h, 1.2)
    np.testing.assert_allclose(w.lengths, h.lengths)
    np.testing.assert_allclose(w.bases[:, 1:], h.bases[:, 1:])
    np.testing.assert_allclose(w.bases[:, 0], 1.2 * h.bases[:, 0])
    np.testing.assert_allclose(w.wrist[:, 0], 1.2 * h.wrist[:, 0])
    assert palm_spread(w) == pytest.approx(1.2 * palm_spread(h))
    assert w.hand_width == pytest.approx(1.2 * h.hand_width)
    np.testing.assert_allclose(width_scaled(h, 1.2, 0.9).wrist[:, 0], 0.9 * h.wrist[:, 0])
    # the fold axis still runs from the thumb base towards the index MCP
    d = w.bases[1] - w.bases[0]
    np.testing.assert_allclose(w.fold_axis, d / np.linalg.norm(d), atol=1e-12)
    # a flat pose's phalanges keep their lengths
    sk = forward_kinematics(np.zeros(27), w)
    seg = np.linalg.norm(sk.segments[0, :, 1] - sk.segments[0, :, 0], axis=-1)
    np.testing.assert_allclose(seg, h.lengths.ravel())


def test_pattern_search_finds_an_asymmetric_kink():
    # flat on one side of the optimum and steep on the other, as the chamfer is
    target = np.array([0.3, -0.2, 0.1])

    def f(x):
        d = x - target
        return float(np.sum(np.where(d > 0, 5.0 * d, -0.2 * d)))

    x, fx, n, _ = pattern_search(f, np.zeros(3), 0.16, 0.005, 2000, 1.0)
    np.testing.assert_allclose(x, target, atol=0.01)
    assert n < 2000


def test_recovers_radii_palm_thickness_and_width(take, tmp_path):
    seq, start = take
    out = tmp_path / "hand.toml"
    lines: list[str] = []
    # the true poses: nothing for the pose search to mend
    report = calibrate_shape_files(seq, start, seq / "truth.npz", out, min_step=0.02, pose_rounds=0,
                                   report_out=tmp_path / "shape.json", log=lines.append)
    print("\n".join(lines))
    fitted = HandShape.load(out)
    truth = true_hand()
    default = HandShape.default()
    # the start is 15-30% off in every width; the fit must come within 10% of each
    assert np.abs(truth.radii / default.radii - 1).min() > 0.149
    assert np.abs(default.radii / truth.radii - 1).min() > 0.13
    err = np.abs(fitted.radii / truth.radii - 1)
    print("radius errors per segment\n", np.round(err, 3))
    assert err.max() < 0.10, f"radius errors per segment:\n{np.round(err, 3)}"
    assert fitted.palm_radius == pytest.approx(truth.palm_radius, rel=0.10)
    assert palm_spread(fitted) == pytest.approx(palm_spread(truth), rel=0.10)
    assert fitted.hand_width == pytest.approx(truth.hand_width, rel=0.10)
    wrist = abs(fitted.wrist[0, 0] - fitted.wrist[1, 0])
    assert wrist == pytest.approx(abs(truth.wrist[0, 0] - truth.wrist[1, 0]), rel=0.10)
    # the keypoint shape (eq. 3.5) is not touched
    np.testing.assert_allclose(fitted.lengths, default.lengths)
    np.testing.assert_allclose(fitted.axes, default.axes)
    np.testing.assert_allclose(fitted.bases[:, 1:], default.bases[:, 1:])
    # every camera's residual falls to a small part of the start's
    assert set(report.residual_after) == set(Sequence.open(seq).info.cameras)
    for cam, before in report.residual_before.items():
        assert before > 0.02
        assert report.residual_after[cam] < 0.25 * before, (cam, before, report.residual_after[cam])
    assert report.residual_given_poses == report.residual_after  # no pose search
    assert report.fitted["palm_radius"] == pytest.approx(fitted.palm_radius)
    saved = json.loads((tmp_path / "shape.json").read_text())
    assert saved["residual_after"] == pytest.approx(report.residual_after)
    assert len(saved["poses"]) == len(saved["frames"]) == 8
    assert any("cam_0: chamfer" in line for line in lines) and any("wrote" in line for line in lines)


def test_frames_missing_from_the_truth_name_the_file(take, tmp_path):
    seq, start = take
    truth = Truth.from_npz(seq / "truth.npz")
    short = tmp_path / "short.npz"
    Truth(truth.frames[:3], truth.poses[:3], truth.keypoints3d[:3]).to_npz(short)
    with pytest.raises(FormatError, match=r"short\.npz.*field 'frames'.*have no pose") as e:
        calibrate_shape_files(seq, start, short, tmp_path / "out.toml", frames=[int(truth.frames[5])])
    assert e.value.field == "frames"
    assert not (tmp_path / "out.toml").exists()


def test_mismatched_cameras_name_the_calibration(take, tmp_path):
    seq, start = take
    cams = load_calibration(seq / "calibration.toml")
    fewer = tmp_path / "fewer.toml"
    save_calibration(fewer, cams[:2])
    with pytest.raises(FormatError, match=r"fewer\.toml.*field 'cameras'.*cam_2"):
        calibrate_shape(seq, HandShape.default(), Truth.from_npz(seq / "truth.npz"), calibration=fewer)
    # a calibration for another image size than the sequence's
    resized = [dataclasses.replace(c, size=(2 * c.size[0], 2 * c.size[1])) for c in cams]
    other = tmp_path / "other.toml"
    save_calibration(other, resized)
    with pytest.raises(FormatError, match=r"other\.toml.*field 'image_size'"):
        calibrate_shape(seq, HandShape.default(), Truth.from_npz(seq / "truth.npz"), calibration=other)


def test_pose_search_mends_poses_solved_with_noise(take):
    # poses off by a few degrees: the search against the true widths brings the
    # keypoints nearer the truth and lowers every frame's chamfer
    seq, _ = take
    with Sequence.open(seq) as s:
        truth = s.truth()
        cams = [c for c in load_calibration(s.calibration_path)]
        frames = [int(f) for f in truth.frames[:4]]
        sils = [s.read_silhouettes(f) for f in frames]
    rng = np.random.default_rng(5)
    exact = truth.poses[:4]
    noisy = exact.copy()
    noisy[:, :21] += rng.normal(0, 4.0, (4, 21))
    noisy[:, 21:24] += rng.normal(0, 1.5, (4, 3))
    hand = true_hand()
    scorer = FrameScorer(cams, sils)
    try:
        before = scorer.distances(hand, noisy).sum(axis=1)
        mended = refine_poses(scorer, hand, noisy, rounds=3)
        after = scorer.distances(hand, mended).sum(axis=1)
    finally:
        scorer.close()
    assert np.all(after < 0.7 * before), (before, after)
    kp = lambda p: forward_kinematics(p, hand).keypoints  # noqa: E731
    err_before = np.linalg.norm(kp(noisy) - kp(exact), axis=-1).mean()
    err_after = np.linalg.norm(kp(mended) - kp(exact), axis=-1).mean()
    assert err_after < 0.7 * err_before, (err_before, err_after)


def test_scorer_gives_each_frame_its_own_silhouettes_on_both_backends(take):
    # the Warp scorer's kernel for a new shape reads each frame's uploaded tables;
    # the numpy reference renders from scratch: the two must agree frame by frame
    seq, _ = take
    with Sequence.open(seq) as s:
        truth = s.truth()
        cams = load_calibration(s.calibration_path)
        sils = [s.read_silhouettes(int(f)) for f in truth.frames[:3]]
    poses = truth.poses[:3]
    hand = true_hand()
    thick = HandShape.default()
    warp = FrameScorer(cams, sils)
    ref = FrameScorer(cams, sils, backend="numpy")
    try:
        d_warp = warp.distances(thick, poses)
        np.testing.assert_allclose(d_warp, ref.distances(thick, poses), rtol=1e-4, atol=1e-4)
        assert d_warp.shape == (3, len(cams)) and np.all(d_warp > 0)
        # the true hand in its own frames scores zero, and in a neighbour's frame it does not
        assert np.all(warp.distances(hand, poses) == 0)
        assert np.all(warp.distances(hand, poses[[1, 2, 0]]).sum(axis=1) > 0)
    finally:
        warp.close()


@pytest.fixture(scope="module")
def foreign_fit(tmp_path_factory):
    """A foreign take (the mesh hand of coordinator.synthesis.foreign, not
    phalanx's capsules, with round digits: a circular section has one true
    radius; 36 frames, 5 cameras, 192 px), its hand's lengths from six frames'
    keypoints (eq. 3.5), each other frame's pose from its keypoints (eq. 3.2),
    then the widths from 18 frames' silhouettes.  Both fits stop short of their
    defaults' ends: eq. 3.5 after 20 evaluations (the lengths then lie within
    0.003 cm of 50's), the widths at steps of 0.02 (2%) rather than 0.01; the
    fitted widths are as near the foreign hand's either way (seeds 21-23)."""
    from coordinator.calibration.hand import calibrate_hand
    from coordinator.calibration.keypoint_pose import fit_pose
    from coordinator.synthesis.foreign import ForeignSettings, synthesize_foreign

    seq = tmp_path_factory.mktemp("foreign_shape") / "seq"
    synthesize_foreign(seq, ForeignSettings(transitions=6, frames_per_transition=6, num_cameras=5, image_size=192,
                                            seed=21, keypoints_every=1, finger_flatness=0.0), progress=False)
    with Sequence.open(seq) as s:
        cams = load_calibration(s.calibration_path)
        labels = s.keypoints2d()
    names = [c.name for c in cams]
    frames = sorted(labels.frames)
    start = calibrate_hand(cams, {f: labels.stack(f, names) for f in frames[::6]}, max_nfev=20).shape
    poses = {f: fit_pose(cams, labels.stack(f, names), start).pose for f in frames[::2]}
    fitted, report = calibrate_shape(seq, start, poses, num_frames=18, wrist_cut=1.5, pose_rounds=0, min_step=0.02)
    return start, fitted, report


def test_recovers_a_foreign_hands_widths(foreign_fit):
    from coordinator.calibration.shape import tip_reach
    from coordinator.synthesis.foreign import TIP_CAP, ForeignHand

    start, fitted, report = foreign_fit
    true = ForeignHand(finger_flatness=0.0)
    dims = true.dimensions()
    print("\n".join(report.lines()))
    # every capsule radius within 10% of the digit's (the start, the default
    # widths scaled with the lengths, is more than 20% off somewhere)
    assert np.abs(start.radii / dims.segment_radius - 1).max() > 0.2
    err = np.abs(fitted.radii / dims.segment_radius - 1)
    print("radius errors per segment\n", np.round(err, 3))
    assert err.max() < 0.10, np.round(err, 3)
    # each fingertip's skin closes within 1.5 mm (under a pixel) of where the foreign one
    # does; the seed's capsules, a radius past the tip keypoint, would close 2.5 mm or more beyond it
    np.testing.assert_allclose(tip_reach(fitted), TIP_CAP * true.scale, atol=0.15)
    assert (fitted.radii[:, 2] - TIP_CAP * true.scale > 0.25).all() and fitted.tip_inset.min() > 0.2
    # the palm as broad as the foreign one at the knuckles, its knuckle line inside the MCPs
    breadth = palm_spread(fitted) + 2 * (fitted.palm_radius - fitted.palm_inset)
    assert breadth == pytest.approx(dims.palm_breadth, rel=0.05)
    assert fitted.knuckle_inset > 0.3
    # ... and as thick as the foreign palm mid-palm (2.9 cm), the start's being under 0.6 of it:
    # its middle lies palmar of the keypoints, and the fitted palm moves there (without the
    # offset the fit took 0.87 of the thickness); the forearm is cut out of the camera half
    # only (with the rendered half measured to the cut silhouette too, 0.89)
    assert 2 * start.palm_radius < 0.6 * dims.palm_thickness
    assert 2 * fitted.palm_radius == pytest.approx(dims.palm_thickness, rel=0.10)
    assert 0.05 < fitted.palm_offset < 0.4
    assert fitted.triangle_radius < 0.85 * fitted.palm_radius  # the thumb's web is thin
    assert all(report.residual_after[c] < 0.7 * report.residual_before[c] for c in report.residual_before)
