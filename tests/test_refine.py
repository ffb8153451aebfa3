"""The local search about each frame's estimate (coordinator/filter/refine.py), on
real renderings and the Warp CPU kernel, and against distances of known minimum."""
import numpy as np
import pytest

from common.camera import load_calibration
from common.hand import HandShape, forward_kinematics
from common.pose import DOF_NAMES, PALM_FOLD, SOFT_LOWER, SOFT_UPPER
from common.sequence import Sequence
from common.tracks import load_tracks
from coordinator.evaluation.metrics import max_keypoint_distance
from coordinator.filter.dynamics import MotionModel, make_dynamics
from coordinator.filter.refine import (GROUPS, LIMIT_SPREAD, PRIOR_WEIGHT, ROUNDS, SAMPLES, GesturePrior,
                                      gesture_prior, jump_prototypes, refine, search_limits)
from coordinator.filter.sir import FilterSettings, ParticleFilter
from coordinator.synthesis.synth import SynthSettings, make_truth, synthesize
from coordinator.track import TrackSettings, run_track
from worker.evaluators import LocalEvaluator

QUIET = dict(progress=False, log=lambda m: None)
INDEX = [DOF_NAMES.index(n) for n in ("index_mcp_flex", "index_pip_flex", "index_dip_flex")]


@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("refine") / "seq"
    synthesize(out, SynthSettings(transitions=6, frames_per_transition=6, num_cameras=4, image_size=64,
                                  seed=31), progress=False)
    return out


def _evaluator(seq_dir, frame):
    seq = Sequence.open(seq_dir)
    shape = HandShape.load(seq_dir / "hand.toml")
    ev = LocalEvaluator(shape, load_calibration(seq.calibration_path))
    ev.set_frame(frame, seq.read_silhouettes(frame))
    return ev, shape, seq.truth()


def test_a_bent_finger_and_a_shifted_hand_are_found_again(seq_dir):
    frame = 5
    ev, shape, truth = _evaluator(seq_dir, frame)
    true = truth.poses[frame].astype(np.float64)
    start = true.copy()
    start[INDEX] += 25.0  # the index finger bent further than it is
    start[24:27] += [0.4, -0.3, 0.2]
    used = np.ones(4, dtype=bool)
    r = refine(ev.evaluate, start, used, np.random.default_rng(0))
    assert r.after < 0.4 * r.before
    # what it reports is the kernel's distance of the pose it returns
    np.testing.assert_allclose(r.distances, ev.evaluate(r.pose[None].astype(np.float32))[:, 0], rtol=1e-6)
    assert r.after == pytest.approx(r.distances.sum(), rel=1e-9)

    def tip_error(pose):
        kp = forward_kinematics(pose, shape).keypoints[0]
        return np.linalg.norm(kp - truth.keypoints3d[frame], axis=1).max()

    assert tip_error(r.pose) < 0.5 * tip_error(start)


def test_a_finger_left_in_a_fist_jumps_open_where_small_steps_do_not(seq_dir):
    """The index finger held curled as in a fist where the hand shows it open: 90
    degrees away, out of reach of the steps (12 degrees, halved each round); the
    first round's jumps to the gestures' digits reach it."""
    truth = Sequence.open(seq_dir).truth()
    frame = int(np.argmin(truth.poses[:, INDEX].sum(axis=1)))  # the most open index finger
    ev, shape, truth = _evaluator(seq_dir, frame)
    true = truth.poses[frame].astype(np.float64)
    assert true[INDEX].max() < 25.0
    start = true.copy()
    start[INDEX] = [80.0, 95.0, 55.0]  # common/gestures.py's curled finger
    used = np.ones(4, dtype=bool)

    def tip_error(pose):
        kp = forward_kinematics(pose, shape).keypoints[0]
        return np.linalg.norm(kp - truth.keypoints3d[frame], axis=1).max()

    stepped = refine(ev.evaluate, start, used, np.random.default_rng(0))
    jumped = refine(ev.evaluate, start, used, np.random.default_rng(0), prototypes=jump_prototypes())
    assert tip_error(start) > 3.0
    assert tip_error(stepped.pose) > 2.0  # the steps alone leave it curled
    assert tip_error(jumped.pose) < 1.0 and jumped.after < 0.3 * stepped.after
    np.testing.assert_allclose(jumped.distances, ev.evaluate(jumped.pose[None].astype(np.float32))[:, 0],
                               rtol=1e-6)


def test_jumps_are_the_gestures_and_the_motion_models_centres(seq_dir):
    from common.gestures import GESTURES, gesture_pose

    seeds = jump_prototypes()
    np.testing.assert_array_equal(seeds, np.stack([gesture_pose(g) for g in GESTURES]))
    poses = Sequence.open(seq_dir).truth().poses.astype(np.float64)
    model = MotionModel(n_clusters=2).fit([poses])
    both = jump_prototypes(make_dynamics("constrained", sigma=0.1))
    np.testing.assert_array_equal(both, seeds)  # a model without centres adds none
    np.testing.assert_array_equal(jump_prototypes(model)[3:], model.centers_)


def test_the_search_box_is_the_training_poses_range_within_the_soft_limits(seq_dir):
    lower, upper = search_limits(make_dynamics("constrained", sigma=0.1))
    np.testing.assert_array_equal(lower, SOFT_LOWER[:21])
    np.testing.assert_array_equal(upper, SOFT_UPPER[:21])
    poses = Sequence.open(seq_dir).truth().poses.astype(np.float64)
    model = MotionModel(n_clusters=3).fit([poses])
    lower, upper = search_limits(model)
    sd = np.sqrt(model.pose_variance_[:21])
    c = model.centers_[:, :21]
    np.testing.assert_allclose(lower, np.clip(c.min(0) - LIMIT_SPREAD * sd, SOFT_LOWER[:21], SOFT_UPPER[:21]))
    np.testing.assert_allclose(upper, np.clip(c.max(0) + LIMIT_SPREAD * sd, SOFT_LOWER[:21], SOFT_UPPER[:21]))
    assert np.all(lower <= upper)
    # narrower than the soft limits where the take's fingers keep to a range
    assert np.any(upper < SOFT_UPPER[:21] - 10) or np.any(lower > SOFT_LOWER[:21] + 10)
    # the training poses' own angles lie in it
    inside = (poses[:, :21] >= lower - 1e-9) & (poses[:, :21] <= upper + 1e-9)
    assert inside.mean() > 0.95


def test_the_gesture_prior_is_the_nearest_centres_weighted_distance(seq_dir):
    assert gesture_prior(make_dynamics("constrained", sigma=0.1)) is None
    poses = Sequence.open(seq_dir).truth().poses.astype(np.float64)
    model = MotionModel(n_clusters=3).fit([poses])
    prior = gesture_prior(model)
    assert prior.weight == PRIOR_WEIGHT
    rng = np.random.default_rng(4)
    x = poses[rng.choice(len(poses), 5)] + rng.normal(0, 10, (5, 27))
    # brute force: every centre, every angle
    expected = [PRIOR_WEIGHT * min(sum((p[j] - c[j]) ** 2 / model.pose_variance_[j] for j in range(20))
                                   for c in model.centers_) for p in x]
    np.testing.assert_allclose(prior(x), expected, rtol=1e-12)
    # zero at a centre, whatever its global pose and palm fold
    at = model.centers_[1].copy()
    at[20:] += 30.0
    assert prior(at[None])[0] == 0.0


def test_the_prior_settles_what_the_distances_cannot_see():
    """Distances blind to the ring finger (as to a fingertip inside a fist): without the
    prior the search leaves it where it is, with it the finger goes towards the centre."""
    ring = list(GROUPS[3])
    target = np.zeros(27)
    bowl = _bowl(target, cameras=2)

    def blind(poses):
        p = np.array(poses, dtype=np.float64)
        p[:, ring] = 0.0
        return bowl(p)

    centre = np.zeros((1, 20))
    centre[0, ring] = [80.0, 90.0, 60.0, 10.0]
    prior = GesturePrior(centre, np.full(20, 1 / 30.0 ** 2))
    start = np.full(27, 2.0)
    used = np.ones(2, dtype=bool)
    plain = refine(blind, start, used, np.random.default_rng(0))
    pulled = refine(blind, start, used, np.random.default_rng(0), prior=prior)
    np.testing.assert_array_equal(plain.pose[ring], start[ring])
    assert np.abs(pulled.pose[ring] - centre[0, ring]).sum() < np.abs(start[ring] - centre[0, ring]).sum() - 20
    # the other angles still go to the distances' minimum
    rest = [i for i in range(20) if i not in ring]
    assert np.abs(pulled.pose[rest]).sum() < np.abs(start[rest]).sum()
    # before / after are the objective: distances and prior
    assert pulled.before == pytest.approx(blind(start[None].astype(np.float32)).sum() + prior(start[None])[0])
    assert pulled.after == pytest.approx(pulled.distances.sum() + prior(pulled.pose[None])[0])


def test_the_search_keeps_to_its_box():
    target = np.zeros(27)
    target[:20] = 50.0  # the minimum outside the box
    lower, upper = np.full(21, -10.0), np.full(21, 20.0)
    start = np.zeros(27)
    r = refine(_bowl(target), start, np.ones(3, dtype=bool), np.random.default_rng(0), limits=(lower, upper))
    assert r.after < r.before
    assert np.all(r.pose[:21] >= lower) and np.all(r.pose[:21] <= upper)
    assert np.any(r.pose[:20] > 10.0)  # it moved towards the minimum, up to the box


def test_the_first_round_adds_each_digits_jumps_and_the_whole_hands():
    calls = []
    bowl = _bowl(np.zeros(27), cameras=2)

    def evaluate(poses):
        calls.append(poses.copy())
        return bowl(poses)

    start = np.full(27, 3.0)
    protos = np.stack([np.full(27, 10.0), np.full(27, 20.0)])
    refine(evaluate, start, np.ones(2, dtype=bool), np.random.default_rng(1), rounds=2, prototypes=protos)
    batch = len(GROUPS) * SAMPLES
    first = calls[1]
    # five digits' jumps, three pairs of neighbouring fingers', and the whole hands
    assert len(first) == batch + 9 * len(protos)
    jumps = first[batch:]
    for g, dofs in enumerate(GROUPS[:5]):
        for k in range(len(protos)):
            row = jumps[g * len(protos) + k]
            np.testing.assert_array_equal(row[list(dofs)], protos[k, list(dofs)])
            rest = np.setdiff1d(np.arange(27), dofs)
            np.testing.assert_array_equal(row[rest], start[rest].astype(np.float32))
    for p, fingers in enumerate(((1, 2), (2, 3), (3, 4))):
        dofs = [i for g in fingers for i in GROUPS[g]]
        rows = jumps[(5 + p) * len(protos):(6 + p) * len(protos)]
        np.testing.assert_array_equal(rows[:, dofs], protos[:, dofs])
        rest = np.setdiff1d(np.arange(27), dofs)
        np.testing.assert_array_equal(rows[:, rest], np.tile(start[rest].astype(np.float32), (len(protos), 1)))
    np.testing.assert_array_equal(jumps[-2:, :20], protos[:, :20])
    assert len(calls[3]) == batch  # later rounds: the steps alone


def _bowl(target, cameras=3):
    """C distances, each a weighted L1 distance to ``target``: the minimum is known."""
    w = np.linspace(1.0, 2.0, cameras)[:, None]
    scale = np.r_[np.full(24, 0.05), np.full(3, 1.0)]

    def evaluate(poses):
        return w * (np.abs(poses.astype(np.float64) - target) * scale).sum(axis=1)[None]
    return evaluate


@pytest.mark.parametrize("seed", range(6))
def test_it_never_makes_the_pose_worse_and_keeps_the_fold_and_the_limits(seed):
    rng = np.random.default_rng(seed)
    target = np.r_[rng.uniform(SOFT_LOWER[:21], SOFT_UPPER[:21]), rng.uniform(-90, 90, 3), rng.normal(0, 5, 3)]
    start = target + np.r_[rng.normal(0, 10, 24), rng.normal(0, 1, 3)]
    start[PALM_FOLD] = 7.0
    evaluate = _bowl(target)
    used = np.array([True, False, True])
    r = refine(evaluate, start, used, np.random.default_rng(seed))
    assert r.after <= r.before
    assert r.before == pytest.approx(evaluate(start.astype(np.float32)[None])[used].sum(), rel=1e-6)
    assert r.after < r.before  # a bowl always has a better step near
    assert r.pose[PALM_FOLD] == 7.0
    moved = np.flatnonzero(r.pose[:21] != start[:21])
    assert np.all(r.pose[moved] >= SOFT_LOWER[moved]) and np.all(r.pose[moved] <= SOFT_UPPER[moved])
    # closer to the known minimum, in the distance it was searched by
    assert np.abs(r.pose - target).sum() < np.abs(start - target).sum()


def test_each_round_is_one_batch_of_every_group_and_one_check():
    calls = []
    target = np.zeros(27)
    bowl = _bowl(target, cameras=2)

    def evaluate(poses):
        calls.append(len(poses))
        return bowl(poses)

    start = np.full(27, 3.0)
    refine(evaluate, start, np.ones(2, dtype=bool), np.random.default_rng(1), rounds=2)
    batch = len(GROUPS) * SAMPLES
    # the pose's own distances, then a round: its candidates, and the groups' steps together
    assert calls[:4] == [1, batch, 1, batch] and len(calls) <= 5
    calls.clear()
    refine(evaluate, start, np.ones(2, dtype=bool), np.random.default_rng(1), rounds=1,
           distances=bowl(start[None].astype(np.float32))[:, 0])
    assert calls == [batch, 1]


def test_a_camera_that_did_not_answer_leaves_the_pose_as_it_is():
    target = np.zeros(27)
    bowl = _bowl(target, cameras=2)

    def evaluate(poses):
        d = bowl(poses)
        d[1] = np.nan
        return d

    start = np.full(27, 2.0)
    r = refine(evaluate, start, np.ones(2, dtype=bool), np.random.default_rng(0))
    np.testing.assert_array_equal(r.pose, start)
    assert r.before == np.inf and r.after == np.inf
    # the camera left out of the sums does not stop it
    r = refine(evaluate, start, np.array([True, False]), np.random.default_rng(0))
    assert r.after < r.before


def test_injected_pose_takes_every_fourth_particle():
    dyn = make_dynamics("constrained", sigma=0.1)
    pf = ParticleFilter(FilterSettings(particles=10, repeat=1), dyn, evaluator=None, rng=np.random.default_rng(0))
    pf.initialize(np.zeros(27), spread=np.ones(27))
    before = pf.particles
    pose = np.full(27, 5.0)
    pf.inject(pose, 0.25)
    after = pf.particles
    np.testing.assert_array_equal(after[::4], np.tile(pose, (3, 1)))
    keep = np.setdiff1d(np.arange(10), np.arange(0, 10, 4))
    np.testing.assert_array_equal(after[keep], before[keep])
    with pytest.raises(ValueError, match="share"):
        pf.inject(pose, 0.0)
    with pytest.raises(ValueError, match="pose"):
        pf.inject(np.full(27, np.nan), 0.25)


def test_refined_tracking_beats_the_seeds_filter_alone(seq_dir, tmp_path):
    """A coarse filter (48 particles, two iterations a frame) lags the fingers; the
    search about its estimate brings the track back to the hand."""
    poses, _, _ = make_truth(SynthSettings(transitions=12, frames_per_transition=14, seed=32))
    motion = tmp_path / "motion.npz"
    MotionModel(n_clusters=3).fit([poses]).save(motion)
    truth = Sequence.open(seq_dir).truth()
    err = {}
    for rounds in (0, ROUNDS):
        s = TrackSettings(model="motion", motion_model=str(motion), particles=48, repeat=2, gamma=6.0,
                          init="truth", seed=3, refine=rounds)
        run_track(seq_dir, tmp_path / f"r{rounds}.npz", s, **QUIET)
        t = load_tracks(tmp_path / f"r{rounds}.npz")
        assert t.settings["refine"] == rounds
        err[rounds] = max_keypoint_distance(t.keypoints3d, truth.keypoints3d)
    assert err[ROUNDS].mean() < 0.7 * err[0].mean()
    assert np.mean(err[ROUNDS] < 2.5) > np.mean(err[0] < 2.5)


@pytest.mark.parametrize("bad", [-1, True, 1.5])
def test_refine_setting_is_a_number_of_rounds(bad):
    with pytest.raises(ValueError, match="refine"):
        TrackSettings(model="constrained", refine=bad)


@pytest.mark.parametrize("command", ["track", "live", "pipeline"])
def test_the_commands_default_is_the_modules(command):
    import click

    from coordinator.cli import main

    cmd = main.get_command(click.Context(main), command)
    option = next(p for p in cmd.params if p.name == "refine")
    assert option.default == ROUNDS == TrackSettings(model="constrained").refine


def test_the_pipelines_default_is_the_modules():
    import inspect

    from coordinator.pipeline import run_pipeline

    assert inspect.signature(run_pipeline).parameters["refine"].default == ROUNDS
