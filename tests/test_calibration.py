"""Camera calibration (seed eq. 3.1) and hand-shape calibration (eq. 3.5) against known answers."""
from __future__ import annotations

import math

import numpy as np
import pytest
from click.testing import CliRunner

from common.camera import Camera, load_calibration
from common.gestures import GESTURES, gesture_pose
from common.hand import HandShape, axis_angle_matrices, forward_kinematics
from common.rig import default_rig
from coordinator.calibration.cameras import CalibrationError, calibrate_cameras
from coordinator.calibration.hand import calibrate_hand
from coordinator.cli.calibrate import cameras as calibrate_cameras_cmd, hand as calibrate_hand_cmd
from coordinator.calibration.keypoint_pose import fit_pose

SIZE = (384, 384)


def varied_poses(n: int, rng: np.random.Generator) -> np.ndarray:
    """Gestures with jittered joints at varied global rotations and places."""
    out = []
    for i in range(n):
        p = gesture_pose(GESTURES[i % 3], rng.uniform(-30, 30, 3), rng.uniform(-6, 6, 3))
        p[:21] += rng.normal(0, 6, 21)
        out.append(p)
    return np.stack(out)


def make_labels(cams: list[Camera], keypoints: np.ndarray, noise_px: float,
                rng: np.random.Generator) -> dict[int, np.ndarray]:
    return {f: np.stack([np.c_[c.project(kp) + rng.normal(0, noise_px, (22, 2)), np.ones(22)] for c in cams])
            for f, kp in enumerate(keypoints)}


def relative_to_camera0(cams: list[Camera]) -> list[tuple[np.ndarray, np.ndarray]]:
    """(R_c0, t_c0) per camera: the extrinsics in camera 0's frame."""
    R0, t0 = cams[0].R_cam_from_world, cams[0].translation
    out = []
    for c in cams:
        R = c.R_cam_from_world @ R0.T
        out.append((R, c.translation - R @ t0))
    return out


def rotation_error_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(Ra @ Rb.T) - 1) / 2, -1, 1)))


@pytest.fixture(scope="module")
def rig_labels():
    rng = np.random.default_rng(11)
    cams = default_rig(5, SIZE)
    kp = forward_kinematics(varied_poses(6, rng), HandShape.default()).keypoints
    return cams, make_labels(cams, kp, 1.0, rng)


# --------------------------------------------------------------------------- cameras

def test_camera_calibration_recovers_extrinsics(rig_labels):
    cams, labels = rig_labels
    res = calibrate_cameras(labels, [c.name for c in cams], SIZE)
    rel = relative_to_camera0(cams)[1:]
    for (R_true, _), cam in zip(rel, res.cameras[1:]):
        assert rotation_error_deg(R_true, cam.R_cam_from_world) < 1.0
    # the default hand's index proximal phalanx is 5 units, so the true scale is the
    # solver's up to the noise of six measured segments; align it, then compare
    T = np.stack([t for _, t in rel])
    S = np.stack([cam.translation for cam in res.cameras[1:]])
    s = float(np.sum(T * S) / np.sum(S * S))
    assert s == pytest.approx(1.0, abs=0.03)
    assert np.all(np.linalg.norm(s * S - T, axis=1) / np.linalg.norm(T, axis=1) < 0.01)
    assert np.allclose(res.cameras[0].rotation, 0) and np.allclose(res.cameras[0].translation, 0)
    assert all(0.5 < r < 2.0 for r in res.rms_px.values())  # about the label noise
    assert np.mean(res.scale_lengths) == pytest.approx(5.0)


def test_camera_calibration_solves_fov_from_wrong_start(rig_labels):
    cams, labels = rig_labels
    res = calibrate_cameras(labels, [c.name for c in cams], SIZE, fov_deg=24.0, solve_fov=True)
    for cam, true in zip(res.cameras, cams):
        assert cam.focal == pytest.approx(true.focal, rel=0.05)
    assert res.max_rms_px < 2.0


def test_camera_calibration_fails_with_almost_no_labels(rig_labels):
    cams, labels = rig_labels
    few = {f: l.copy() for f, l in labels.items()}
    for l in few.values():
        l[3, 2:, 2] = 0  # camera 3 labels two keypoints a frame
    with pytest.raises(CalibrationError, match="cam_3"):
        calibrate_cameras(few, [c.name for c in cams], SIZE)


def test_camera_calibration_fails_on_degenerate_points(rig_labels):
    cams, labels = rig_labels
    same = {f: l.copy() for f, l in labels.items()}
    for l in same.values():
        l[:, :, :2] = l[:, :1, :2]  # every keypoint clicked on the same pixel
    with pytest.raises(CalibrationError, match="degenerate"):
        calibrate_cameras(same, [c.name for c in cams], SIZE)


def test_camera_calibration_fails_on_coplanar_points():
    rng = np.random.default_rng(3)
    cams = default_rig(5, SIZE)
    flat = np.c_[rng.uniform(-8, 8, (6, 22, 1)), rng.uniform(0, 18, (6, 22, 1)), np.zeros((6, 22, 1))]
    # the essential matrices' start is wrong for a plane, and then so is the fit: the error says why
    with pytest.raises(CalibrationError, match="coplanar"):
        calibrate_cameras(make_labels(cams, flat, 0.5, rng), [c.name for c in cams], SIZE)


def test_camera_calibration_fails_on_inconsistent_labels(rig_labels):
    cams, labels = rig_labels
    rng = np.random.default_rng(5)
    mixed = {f: l.copy() for f, l in labels.items()}
    for l in mixed.values():
        l[2, :, :2] = rng.uniform(0, SIZE[0], (22, 2))  # camera 2's clicks belong to nothing
    with pytest.raises(CalibrationError, match="consistent") as refused:
        calibrate_cameras(mixed, [c.name for c in cams], SIZE)
    assert "coplanar" not in str(refused.value)  # a hand's keypoints, one camera's clicks wrong


# --------------------------------------------------------------------------- hand

def other_hand(rng: np.random.Generator) -> HandShape:
    """A hand unlike Buchholz's: 10% longer with per-segment variation, narrower,
    moved knuckles, tilted joint axes (within the seed's K_shape family)."""
    d = HandShape.default()
    h = HandShape.default(d.hand_length * 1.1, d.hand_width * 0.92)
    h.lengths = h.lengths * rng.uniform(0.92, 1.08, (5, 3))
    h.bases = h.bases + rng.normal(0, 0.3, (5, 3))
    h.bases[2, 2] = 0.0
    y = np.array([0.0, 1.0, 0.0])
    for dg in range(5):
        for s in (1, 2):
            h.axes[dg, s] = axis_angle_matrices(y, [rng.uniform(-10, 10)])[0] @ h.axes[dg, s]
        if dg:
            h.axes[dg, 3] = axis_angle_matrices(y, [rng.uniform(-10, 10)])[0] @ h.axes[dg, 3]
    h.rest_rotation = h.rest_rotation + rng.normal(0, 4, (5, 3))
    return HandShape(h.lengths, h.bases, h.wrist, h.rest_rotation, h.axes, h.radii, h.palm_radius,
                     h.bases[1] - h.bases[0], h.hand_length, h.hand_width)


def test_hand_calibration_recovers_keypoints_of_another_hand():
    rng = np.random.default_rng(7)
    cams = default_rig(5, SIZE)
    truth = other_hand(rng)
    poses = varied_poses(8, rng)
    kp = forward_kinematics(poses, truth).keypoints
    res = calibrate_hand(cams, make_labels(cams, kp, 0.5, rng), max_nfev=20)
    solved = forward_kinematics(np.stack([res.poses[f] for f in range(8)]), res.shape).keypoints
    assert np.linalg.norm(solved - kp, axis=-1).max() < 0.5
    assert np.abs(res.shape.lengths - truth.lengths).max() < 0.3
    assert res.max_rms_px < 1.0 < max(res.rms_px_start.values())
    # the calibrated hand, not the labelled poses, is what must carry to a new frame
    new = varied_poses(1, rng)[0]
    k = forward_kinematics(new, truth).keypoints[0]
    lab = np.stack([np.c_[c.project(k), np.ones(22)] for c in cams])
    for shape, bound in ((res.shape, 0.5), (HandShape.default(), None)):
        fit = fit_pose(cams, lab, shape)
        err = np.linalg.norm(forward_kinematics(fit.pose, shape).keypoints[0] - k, axis=-1).max()
        if bound is not None:
            assert err < bound
        else:
            assert err > 0.5  # the default hand cannot fit it: the test is not trivial


def test_hand_calibration_fails_on_inconsistent_cameras():
    rng = np.random.default_rng(8)
    cams = default_rig(5, SIZE)
    kp = forward_kinematics(varied_poses(3, rng), HandShape.default()).keypoints
    labels = make_labels(cams, kp, 0.5, rng)
    # the labels of two cameras swapped: no hand projects like that
    for l in labels.values():
        l[[1, 3]] = l[[3, 1]]
    with pytest.raises(CalibrationError, match="RMS"):
        calibrate_hand(cams, labels, max_nfev=5)


def test_hand_calibration_needs_frames():
    cams = default_rig(5, SIZE)
    with pytest.raises(CalibrationError, match="frames"):
        calibrate_hand(cams, {0: np.zeros((5, 22, 3))})


# --------------------------------------------------------------------------- CLI

def test_calibrate_commands_on_a_synthetic_sequence(tmp_path):
    from coordinator.synthesis.synth import SynthSettings, synthesize

    seq = tmp_path / "seq"
    synthesize(seq, SynthSettings(transitions=6, frames_per_transition=3, image_size=192, keypoints_every=4,
                                  keypoint_noise=0.5, seed=2), progress=False)
    runner = CliRunner()
    out = tmp_path / "calibration.toml"
    r = runner.invoke(calibrate_cameras_cmd, [str(seq), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "cam_4: RMS" in r.output
    solved = load_calibration(out)
    true = load_calibration(seq / "calibration.toml")
    for (R_true, _), cam in zip(relative_to_camera0(true), solved):
        assert rotation_error_deg(R_true, cam.R_cam_from_world) < 1.0

    hand = tmp_path / "hand.toml"
    r = runner.invoke(calibrate_hand_cmd, [str(seq), "--out", str(hand), "--frames", "0,4,8,12"])
    assert r.exit_code == 0, r.output
    assert "model keypoints to truth" in r.output
    HandShape.load(hand)

    r = runner.invoke(calibrate_cameras_cmd, [str(seq), "--frames", "0,1", "--out", str(out)])
    assert r.exit_code != 0 and "no keypoint labels" in r.output
