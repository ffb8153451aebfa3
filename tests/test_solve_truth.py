"""Ground truth from sparse keypoints (seed 3.5, eq. 3.6) and the whole pipeline (issue 5, items 5-6)."""
from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from common.hand import HandShape, forward_kinematics
from common.sequence import Truth
from coordinator.synthesis.synth import SynthSettings, synthesize


def _synth(path, frames, keypoints_every, seed, kind="silhouette", size=64):
    synthesize(path, SynthSettings(num_cameras=3, image_size=size, frames=frames, transitions=6,
                                   frames_per_transition=6, keypoints_every=keypoints_every, seed=seed,
                                   kind=kind, name=path.name), progress=False)


@pytest.fixture(scope="module")
def solved(tmp_path_factory):
    from coordinator.calibration.truth import solve_truth_detailed

    root = tmp_path_factory.mktemp("solve_truth")
    seq = root / "seq"
    _synth(seq, 20, 6, seed=3)
    # the solver must not see the answer
    (seq / "truth.npz").rename(root / "hidden_truth.npz")
    hand = HandShape.load(seq / "hand.toml")
    logs: list[str] = []
    # a forward and a backward pass: a third improved 1-2 of the 20 frames and moved the
    # solved keypoints' mean error by 0.01 cm at most (solver seeds 0-2)
    res = solve_truth_detailed(seq, hand, root / "out.npz", particles=48, iterations=20, max_passes=2,
                               seed=0, log=logs.append, threads=4)
    return root, seq, hand, res, logs


def test_solve_truth_beats_interpolated_labels(solved):
    root, seq, hand, res, _ = solved
    true = Truth.from_npz(root / "hidden_truth.npz")
    assert not (seq / "truth.npz").exists()
    written = Truth.from_npz(root / "out.npz")
    np.testing.assert_array_equal(written.frames, true.frames)
    np.testing.assert_allclose(written.poses, res.truth.poses)
    start_kp = forward_kinematics(res.start_poses, hand).keypoints
    e_start = np.linalg.norm(start_kp - true.keypoints3d, axis=-1).mean()
    e_solved = np.linalg.norm(written.keypoints3d - true.keypoints3d, axis=-1).mean()
    assert e_solved < e_start, (e_solved, e_start)
    assert res.labelled_frames == [0, 6, 12, 18]


def test_solve_truth_objective_never_increases(solved):
    _, _, _, res, logs = solved
    totals = np.asarray(res.pass_totals)
    assert len(totals) >= 2
    assert np.all(np.diff(totals) <= 1e-6 * np.abs(totals[:-1])), totals
    assert res.accepted, "no frame was improved"
    for _, _, old, new in res.accepted:
        assert new < old  # a frame keeps a result only when it scores better
    assert any(m.startswith("pass 1 (forward): objective total") for m in logs)


def test_solve_truth_needs_labels(tmp_path):
    from coordinator.calibration.truth import initial_poses

    with pytest.raises(ValueError, match="keypoint labels"):
        initial_poses([], {}, HandShape.default(), np.arange(3))


def test_solve_truth_cli(tmp_path):
    from coordinator.cli.calibrate import solve_truth as solve_truth_cmd

    seq = tmp_path / "seq"
    _synth(seq, 6, 3, seed=5)
    out = tmp_path / "t.npz"
    r = CliRunner().invoke(solve_truth_cmd, [str(seq), "--hand", str(seq / "hand.toml"), "--out", str(out),
                                             "--particles", "8", "--iterations", "3", "--passes", "1"])
    assert r.exit_code == 0, r.output
    assert "pass 1" in r.output and "frames improved" in r.output
    assert len(Truth.from_npz(out).frames) == 6
    # every candidate's forearm enters the solver's images: the same seed solves other poses
    out_arm = tmp_path / "arm.npz"
    r = CliRunner().invoke(solve_truth_cmd, [str(seq), "--hand", str(seq / "hand.toml"), "--out", str(out_arm),
                                             "--particles", "8", "--iterations", "3", "--passes", "1",
                                             "--forearm", "1.5"])
    assert r.exit_code == 0, r.output
    assert not np.allclose(Truth.from_npz(out_arm).poses, Truth.from_npz(out).poses)


def test_pipeline_end_to_end_and_resume(tmp_path):
    from coordinator.cli.calibrate import pipeline as pipeline_cmd

    train, test, out = tmp_path / "train", tmp_path / "test", tmp_path / "out"
    _synth(train, 24, 6, seed=11, kind="rgb")
    (train / "truth.npz").unlink()  # the pipeline solves its own
    _synth(test, 10, 1000, seed=12, kind="rgb")  # keypoints on the first frame only
    args = [str(train), str(test), "--out", str(out), "--particles", "16", "--repeat", "1",
            "--truth-particles", "12", "--truth-passes", "1", "--shape-frames", "3",
            "--device", "cpu"]
    r = CliRunner().invoke(pipeline_cmd, args)
    assert r.exit_code == 0, r.output
    from common.tracks import load_tracks

    assert load_tracks(out / "tracks.npz").settings["device"] == "cpu"
    # the defaults: the forearm cut out of the silhouettes, and every candidate's own in tracking
    assert load_tracks(out / "tracks.npz").settings["forearm"] == 1.5
    assert load_tracks(out / "tracks.npz").settings["wrist_cut"] == 1.5
    assert "smoothed over time (Gaussian, sigma 2 frames)" in r.output
    for name in ("segmenter.npz", "hand_keypoints.toml", "truth_train.npz", "hand.toml", "shape_report.json",
                 "motion.npz", "classifier.npz", "tracks.npz", "report.json", "summary.md", "overlays.png"):
        assert (out / name).exists(), name
    # by default the tracked hand's widths are fitted to the training silhouettes: the chamfer at the solved poses falls
    shape = json.loads((out / "shape_report.json").read_text())
    assert shape["cost_after"] < shape["cost_before"]
    keypoint_hand, hand = HandShape.load(out / "hand_keypoints.toml"), HandShape.load(out / "hand.toml")
    np.testing.assert_array_equal(hand.lengths, keypoint_hand.lengths)
    assert not np.allclose(hand.radii, keypoint_hand.radii)
    report = json.loads((out / "report.json").read_text())
    assert report["n_frames"] == 10
    assert "classification" in report
    assert "phalanx pipeline" in (out / "summary.md").read_text()
    r2 = CliRunner().invoke(pipeline_cmd, args)
    assert r2.exit_code == 0, r2.output
    for step in ("segmenter", "hand", "truth", "shape", "motion", "classifier", "track", "report"):
        assert f"skip {step}" in r2.output, r2.output
    assert "step " not in r2.output


def test_pipeline_refuses_an_unknown_device_before_any_step(tmp_path):
    from coordinator.cli.calibrate import pipeline as pipeline_cmd

    train, out = tmp_path / "train", tmp_path / "out"
    _synth(train, 6, 6, seed=11)
    r = CliRunner().invoke(pipeline_cmd, [str(train), str(train), "--out", str(out), "--device", "gpu0"])
    assert r.exit_code == 2 and "--device" in r.output and "cuda:N" in r.output, r.output
    assert not out.exists()


def test_smooth_poses_removes_sampler_noise_and_respects_the_rotation_seam():
    from coordinator.calibration.truth import smooth_poses

    rng = np.random.default_rng(4)
    t = np.arange(120)
    truth = np.zeros((120, 27))
    truth[:, :20] = 30.0 * np.sin(t / 12.0)[:, None] * rng.uniform(0.5, 1.0, 20)
    # a global rotation that turns through the +-180 seam
    truth[:, 21] = ((170.0 + 0.5 * t) + 180.0) % 360.0 - 180.0
    truth[:, 24:] = 0.05 * t[:, None]
    noisy = truth + rng.normal(0.0, 3.0, truth.shape)
    noisy[:, 21] = (noisy[:, 21] + 180.0) % 360.0 - 180.0
    smoothed = smooth_poses(noisy, 2.0)

    def err(a):
        d = a - truth
        d[:, 21] = (d[:, 21] + 180.0) % 360.0 - 180.0
        return np.abs(d).mean(axis=0)

    # every DoF closer to the truth, the seam included (a filter across it would
    # average +179 and -179 to about 0: 180 degrees off)
    assert np.all(err(smoothed) < 0.7 * err(noisy))
    assert np.all(np.abs(smoothed[:, 21]) <= 180.0)
    np.testing.assert_array_equal(smooth_poses(noisy, 0.0), noisy)


def test_solve_truth_with_the_wrist_cut_sees_cut_silhouettes(tmp_path):
    """The solver's images are the silhouettes less the forearm at each frame's current pose."""
    from coordinator.calibration import truth as truth_module
    from coordinator.cli.calibrate import solve_truth as solve_truth_cmd

    seq = tmp_path / "seq"
    _synth(seq, 4, 2, seed=7)
    seen = []
    real = truth_module.cut_beyond_wrist

    def spy(sils, pose, shape, cameras, margin):
        out = real(sils, pose, shape, cameras, margin)
        seen.append((margin, int(sils.sum()), int(out.sum())))
        return out

    truth_module.cut_beyond_wrist = spy
    try:
        out = tmp_path / "t.npz"
        r = CliRunner().invoke(solve_truth_cmd, [str(seq), "--hand", str(seq / "hand.toml"), "--out", str(out),
                                                 "--particles", "8", "--iterations", "2", "--passes", "1",
                                                 "--wrist-cut", "2.5"])
    finally:
        truth_module.cut_beyond_wrist = real
    assert r.exit_code == 0, r.output
    assert seen and all(m == 2.5 and after <= before for m, before, after in seen)
    assert len(Truth.from_npz(out).frames) == 4


def test_the_wrist_cut_keeps_a_foreign_hands_solved_truth_on_its_keypoints(tmp_path):
    """On a hand with a forearm stub that the model does not have (the foreign
    renderer), the silhouettes' forearm pulls the solved poses along the arm;
    cut at each frame's pose, the solved keypoints are nearer the truth."""
    from common.camera import load_calibration, select_cameras
    from common.sequence import Sequence
    from coordinator.calibration.hand import calibrate_hand
    from coordinator.calibration.truth import solve_truth_detailed
    from coordinator.synthesis.foreign import ForeignSettings, synthesize_foreign

    root = tmp_path / "seq"
    synthesize_foreign(root, ForeignSettings(num_cameras=3, image_size=64, frames=12, transitions=6,
                                             keypoints_every=5, seed=11), progress=False)
    seq = Sequence.open(root)
    names = list(seq.info.cameras)
    cams = select_cameras(load_calibration(seq.calibration_path), names)
    kp = seq.keypoints2d()
    hand = calibrate_hand(cams, {int(f): kp.stack(int(f), names) for f in kp.frames}).shape
    truth = seq.truth()

    def error(cut):
        r = solve_truth_detailed(root, hand, None, particles=32, iterations=10, max_passes=2, seed=0,
                                 progress=False, wrist_cut=cut)
        return float(np.linalg.norm(r.truth.keypoints3d - truth.keypoints3d, axis=-1).mean())

    uncut, cut = error(None), error(1.5)
    assert cut < 0.85 * uncut, (cut, uncut)
