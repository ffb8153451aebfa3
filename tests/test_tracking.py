"""The tracker end to end in one process, on small synthetic sequences (real files)."""
import numpy as np
import pytest

from common.camera import load_calibration
from common.hand import HandShape
from common.sequence import Sequence
from common.tracks import load_tracks
from coordinator.filter.dynamics import MotionModel
from coordinator.evaluation.metrics import max_keypoint_distance
from worker.evaluators import LocalEvaluator
from coordinator.synthesis.synth import SynthSettings, make_truth, synthesize
from coordinator.track import TrackSettings, run_track

QUIET = dict(progress=False, log=lambda m: None)


@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("track") / "seq"
    synthesize(out, SynthSettings(transitions=6, frames_per_transition=14, num_cameras=4, image_size=64,
                                  seed=21), progress=False)
    return out


@pytest.fixture(scope="module")
def motion_file(tmp_path_factory):
    poses, _, _ = make_truth(SynthSettings(transitions=24, frames_per_transition=14, seed=22))
    path = tmp_path_factory.mktemp("mm") / "motion.npz"
    MotionModel(n_clusters=3).fit([poses]).save(path)
    return path


def test_warp_and_numpy_evaluators_agree(seq_dir):
    seq = Sequence.open(seq_dir)
    cams = load_calibration(seq.calibration_path)
    shape = HandShape.load(seq_dir / "hand.toml")
    truth = seq.truth()
    rng = np.random.default_rng(0)
    poses = truth.poses[10] + rng.normal(0, 4, (12, 27))
    out = []
    for backend in ("warp", "numpy"):
        ev = LocalEvaluator(shape, cams, backend=backend)
        ev.set_frame(10, seq.read_silhouettes(10))
        out.append(ev.evaluate(poses.astype(np.float32)))
    assert out[0].shape == (4, 12)
    np.testing.assert_allclose(out[0], out[1], rtol=1e-4, atol=1e-3)


def test_motion_tracker_follows_the_hand(seq_dir, motion_file, tmp_path):
    s = TrackSettings(model="motion", motion_model=str(motion_file), particles=32, repeat=2,
                      gamma=6.0, init="truth", seed=5)
    summary = run_track(seq_dir, tmp_path / "tracks.npz", s, **QUIET)
    tracks = load_tracks(tmp_path / "tracks.npz")
    truth = Sequence.open(seq_dir).truth()
    assert tracks.complete and summary.frames == len(truth.frames)
    # the summary's steady rate leaves the first frame (its first launches) out
    assert 0.0 < summary.first_frame_seconds < summary.seconds
    rest = summary.seconds - summary.first_frame_seconds
    assert summary.steady_frames_per_second == pytest.approx((summary.frames - 1) / rest)
    assert f"{summary.steady_frames_per_second:.2f} after the first frame, which took" in summary.line()
    # one latency a frame, each within the run, the first with the first launches
    lat = np.asarray(summary.latencies)
    assert len(lat) == summary.frames and np.all(lat > 0) and np.all(lat < summary.seconds)
    assert lat[0] >= summary.first_frame_seconds * 0.5
    assert f"latency p50 {summary.latency_ms(50):.1f} ms" in summary.line()
    np.testing.assert_array_equal(tracks.frames, truth.frames)
    err = max_keypoint_distance(tracks.keypoints3d, truth.keypoints3d)
    # a frozen initial pose as the baseline the tracker must beat by far
    frozen = max_keypoint_distance(np.broadcast_to(truth.keypoints3d[0], truth.keypoints3d.shape),
                                   truth.keypoints3d)
    # (64-pixel images, 32 particles and 2 iterations: far coarser than the defaults; the median
    # comes to 0.05-0.06 of the frozen pose's over seeds 5-8, and every frame under 4 cm)
    assert np.median(err) < 0.25 * np.median(frozen)
    assert np.mean(err < 4.0) > 0.7
    assert tracks.cameras_used.all() and np.all(tracks.ess >= 1) and np.all(tracks.chamfer >= 0)


def test_same_seed_same_track_other_seed_other_track(seq_dir, tmp_path):
    kw = dict(model="constrained", particles=32, repeat=2, init="truth", max_frames=4)
    run_track(seq_dir, tmp_path / "a.npz", TrackSettings(seed=1, **kw), **QUIET)
    run_track(seq_dir, tmp_path / "b.npz", TrackSettings(seed=1, **kw), **QUIET)
    run_track(seq_dir, tmp_path / "c.npz", TrackSettings(seed=2, **kw), **QUIET)
    a, b, c = (load_tracks(tmp_path / f"{n}.npz") for n in "abc")
    np.testing.assert_array_equal(a.poses, b.poses)
    assert not np.allclose(a.poses, c.poses)
    assert a.settings["seed"] == 1 and a.settings["particles"] == 32


def test_stride_and_camera_subset(seq_dir, tmp_path):
    s = TrackSettings(model="constrained", particles=16, repeat=1, init="truth", stride=5,
                      cameras=["cam_0", "cam_2"], max_frames=3)
    run_track(seq_dir, tmp_path / "t.npz", s, **QUIET)
    t = load_tracks(tmp_path / "t.npz")
    np.testing.assert_array_equal(t.frames, [0, 5, 10])
    assert t.camera_names == ("cam_0", "cam_2") and t.cameras_used.shape == (3, 2)


def test_init_from_keypoints_is_close_to_truth(seq_dir, tmp_path):
    from coordinator.track import initial_pose
    from common.hand import forward_kinematics

    seq = Sequence.open(seq_dir)
    cams = load_calibration(seq.calibration_path)
    shape = HandShape.load(seq_dir / "hand.toml")
    pose = initial_pose(seq, 0, "keypoints", shape, cams, log=lambda m: None)
    kp = forward_kinematics(pose, shape).keypoints[0]
    assert np.linalg.norm(kp - seq.truth().keypoints3d[0], axis=1).max() < 1.0
    with pytest.raises(ValueError, match="no keypoints2d.json labels"):
        initial_pose(seq, 3, "keypoints", shape, cams, log=lambda m: None)


def test_motion_model_required_for_motion(seq_dir):
    with pytest.raises(ValueError, match="motion-model"):
        TrackSettings(model="motion")


def test_a_bad_frame_keeps_every_frame_tracked_before_it(tmp_path):
    """The I/O thread records a frame once the next one is set; a frame that
    cannot be read still leaves every frame before it in the tracks file."""
    import shutil

    seq = tmp_path / "seq"
    synthesize(seq, SynthSettings(frames=8, num_cameras=2, image_size=32, seed=5), progress=False)
    bad = sorted((seq / "cam_1").glob("*.png"))[5]
    bad.write_bytes(b"not a png")
    out = tmp_path / "tracks.npz"
    with pytest.raises(Exception, match=bad.name):
        run_track(seq, out, TrackSettings(model="constrained", particles=16, repeat=1, init="truth", seed=1),
                  progress=False, log=lambda m: None)
    tracks = load_tracks(out)
    assert not tracks.complete
    np.testing.assert_array_equal(tracks.frames, Sequence.open(seq).frames[:5])
    shutil.rmtree(seq)


def test_summary_line_gives_the_rate_after_the_first_frame():
    from coordinator.track import TrackSummary

    summary = TrackSummary(frames=11, seconds=1.5, comparisons=30_000, out="t.npz", first_frame_seconds=0.5)
    assert summary.steady_frames_per_second == pytest.approx(10.0)
    assert summary.line() == ("tracked 11 frames in 1.5 s (7.33 frames/s; 10.00 after the first frame, which took "
                              "0.50 s, 20,000 comparisons/s) -> t.npz")
    timed = TrackSummary(frames=4, seconds=1.2, comparisons=400, out="t.npz", first_frame_seconds=1.0,
                         latencies=[1.0, 0.010, 0.030, 0.020])
    # percentiles of the frames after the first: 10, 20, 30 ms
    assert timed.latency_ms(50) == pytest.approx(20.0) and timed.latency_ms(99) == pytest.approx(29.8)
    assert "latency p50 20.0 ms, p99 29.8 ms" in timed.line()
    one = TrackSummary(frames=1, seconds=0.4, comparisons=100, out="t.npz", first_frame_seconds=0.4)
    assert np.isnan(one.steady_frames_per_second) and "after the first frame" not in one.line()
    assert np.isnan(one.latency_ms(50)) and "latency" not in one.line()
