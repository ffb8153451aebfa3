"""The first frame on a hand that is not the model's own: its labelled keypoints
stay in the search's objective (coordinator/filter/refine.py, ``KeypointTerm``),
so the silhouettes of another surface cannot pull the start away from them."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from common.camera import load_calibration
from common.hand import HandShape, forward_kinematics
from common.sequence import Sequence
from common.tracks import load_tracks
from coordinator.calibration.keypoint_pose import fit_pose
from coordinator.filter.refine import MIN_LABEL_NOISE_PX, keypoint_term
from coordinator.synthesis.foreign import ForeignSettings, synthesize_foreign
from coordinator.track import (FrameTracker, TrackSettings, local_evaluator, make_filter, run_track,
                               tracking_dynamics, working_volume)
from common.segmentation import load_silhouettes

GAMMA = 6.0


@pytest.fixture(scope="module")
def take(tmp_path_factory):
    """A foreign renderer's take (5 cameras, 64 px), every frame labelled; the
    tracker's hand is the default one, not the drawn hand."""
    out = tmp_path_factory.mktemp("first") / "seq"
    synthesize_foreign(out, ForeignSettings(transitions=6, frames_per_transition=3, num_cameras=5, image_size=64,
                                            seed=7, keypoints_every=1), progress=False)
    seq = Sequence.open(out)
    cams = load_calibration(seq.calibration_path)
    labels = seq.keypoints2d().stack(0, [c.name for c in cams])
    shape = HandShape.default()
    return out, seq, cams, labels, shape, fit_pose(cams, labels, shape)


def _error(pose, shape, seq):
    return float(np.linalg.norm(forward_kinematics(pose, shape).keypoints[0] - seq.truth().keypoints3d[0],
                                axis=1).mean())


def _brute_force_cost(poses, cams, labels, shape) -> list[float]:
    """OpenCV's projection of every keypoint, weighted squared pixel errors, a pose at a time."""
    expected = []
    for p in poses:
        kp = forward_kinematics(p, shape).keypoints[0]
        total = 0.0
        for c, cam in enumerate(cams):
            uv, _ = cv2.projectPoints(kp, cam.rotation, cam.translation, cam.matrix, cam.distortions)
            total += float((labels[c, :, 2] * ((uv[:, 0] - labels[c, :, :2]) ** 2).sum(axis=1)).sum())
        expected.append(total)
    return expected


def test_the_term_is_eq_3_2s_weighted_reprojection_error(take):
    _, _, cams, labels, shape, fit = take
    rng = np.random.default_rng(0)
    poses = fit.pose + rng.normal(0, 3.0, (4, 27))
    term = keypoint_term(cams, labels, shape, fit.pose, GAMMA)
    expected = _brute_force_cost(poses, cams, labels, shape)
    np.testing.assert_allclose(term.residual(poses), expected, rtol=1e-9)
    # the labels' noise is the fit's RMS residual: scale = 1 / (2 sigma^2 gamma)
    sigma2 = term.residual(fit.pose[None])[0] / labels[:, :, 2].sum()
    assert term.scale == pytest.approx(1.0 / (2.0 * sigma2 * GAMMA))
    np.testing.assert_allclose(term(poses), term.scale * np.asarray(expected), rtol=1e-9)
    np.testing.assert_array_equal(term.pose, fit.pose)
    assert term.noise_px == pytest.approx(np.sqrt(sigma2))


def test_the_truth_solvers_keypoint_term_is_the_same_sum(take):
    from coordinator.calibration.truth import TruthObjective

    _, _, cams, labels, shape, fit = take
    poses = fit.pose + np.random.default_rng(1).normal(0, 3.0, (3, 27))
    objective = TruthObjective(None, shape, cams)
    objective._labels = np.asarray(labels, dtype=np.float64)  # set_frame's labels, without an evaluator
    np.testing.assert_allclose(objective.keypoint_terms(poses), _brute_force_cost(poses, cams, labels, shape),
                               rtol=1e-9)
    objective._labels = None
    np.testing.assert_array_equal(objective.keypoint_terms(poses), np.zeros(3))


def test_labels_the_model_reproduces_exactly_get_a_bounded_weight(take):
    _, _, cams, _, shape, fit = take
    kp = forward_kinematics(fit.pose, shape).keypoints[0]
    exact = np.stack([np.c_[cam.project(kp), np.ones(22)] for cam in cams])
    term = keypoint_term(cams, exact, shape, fit.pose, GAMMA)
    assert term.residual(fit.pose[None])[0] < 1e-12
    assert term.scale == pytest.approx(1.0 / (2.0 * MIN_LABEL_NOISE_PX ** 2 * GAMMA))


def _first_frame(take, with_labels: bool) -> np.ndarray:
    root, seq, cams, labels, shape, fit = take
    settings = TrackSettings(model="constrained", particles=256, repeat=5, gamma=GAMMA, seed=0, init="keypoints",
                             refine=3)
    ev = local_evaluator(settings, shape, cams)
    pose0 = fit.pose
    pf = make_filter(settings, tracking_dynamics(settings, working_volume(pose0), shape), ev,
                     np.random.default_rng(0), pose0)
    try:
        tracker = FrameTracker(pf, ev, settings, shape, cams, pose0, log=lambda m: None,
                               start_labels=labels if with_labels else None)
        images = load_silhouettes(seq, 0, [c.name for c in cams])
        return tracker.step(0, images).result.estimate
    finally:
        pf.close()


def test_the_silhouettes_of_another_hand_do_not_pull_the_start_from_its_labels(take):
    _, seq, _, _, shape, fit = take
    e_fit = _error(fit.pose, shape, seq)
    # the silhouettes alone: the default capsules are not the drawn hand, and the
    # estimate that fits them best is farther from the truth than the labels' fit
    alone = _error(_first_frame(take, with_labels=False), shape, seq)
    assert alone > e_fit + 0.01
    # with the labels' term the first estimate is no farther than the fit
    assert _error(_first_frame(take, with_labels=True), shape, seq) <= e_fit + 1e-9


def test_track_keeps_the_first_frame_at_least_as_near_as_the_keypoint_fit(take, tmp_path):
    root, seq, _, _, shape, fit = take
    out = tmp_path / "tracks.npz"
    lines: list[str] = []
    run_track(root, out, TrackSettings(model="constrained", particles=128, repeat=3, gamma=GAMMA, seed=1,
                                       init="keypoints", max_frames=2), progress=False, log=lines.append)
    # said once, for the first frame
    said = [line for line in lines if "keeps its labelled keypoints" in line]
    assert len(said) == 1 and said[0].startswith("frame 0:"), lines
    tr = load_tracks(out)
    first = float(np.linalg.norm(tr.keypoints3d[0] - seq.truth().keypoints3d[0], axis=1).mean())
    assert first <= _error(fit.pose, shape, seq) + 1e-9
