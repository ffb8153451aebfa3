"""The SIR particle filter of Algorithm 3 with a toy evaluator."""
from __future__ import annotations

import json

import numpy as np
import pytest

from common.pose import HARD_LOWER, HARD_UPPER, NUM_DOF
from coordinator.filter.dynamics import ConstrainedModel, SimpleModel
from coordinator.filter.sir import (
    Evaluator,
    FilterSettings,
    FrameResult,
    ParticleFilter,
    compute_weights,
    weighted_mean_pose,
)


def _target() -> np.ndarray:
    t = np.zeros(NUM_DOF)
    t[:21] = 0.5 * (HARD_LOWER[:21] + HARD_UPPER[:21]) + 7.0
    t[21:24] = [30.0, -60.0, 170.0]
    t[24:27] = [2.0, -3.0, 40.0]
    return t


class BowlEvaluator:
    """Two 'cameras', each seeing half the pose: d_c = sum over its entries of ((x - t) / s)^2."""

    def __init__(self, target: np.ndarray, scale: float = 4.0):
        self.target = target
        self.scale = scale
        self.frames: list[int] = []
        self.calls = 0
        self.last_poses: np.ndarray | None = None
        self.last_distances: np.ndarray | None = None

    def set_frame(self, frame, silhouettes):
        self.frames.append(frame)

    def evaluate(self, poses):
        assert poses.dtype == np.float32 and poses.shape[1] == NUM_DOF
        self.calls += 1
        diff = poses.astype(np.float64) - self.target
        diff[:, 21:24] = (diff[:, 21:24] + 180.0) % 360.0 - 180.0
        sq = (diff / self.scale) ** 2
        d = np.stack([sq[:, :14].sum(axis=1), sq[:, 14:].sum(axis=1)])
        self.last_poses = poses.copy()
        self.last_distances = d
        return d


class ConstantEvaluator:
    def __init__(self, value: float, cameras: int = 3):
        self.value = value
        self.cameras = cameras

    def set_frame(self, frame, silhouettes):
        pass

    def evaluate(self, poses):
        return np.full((self.cameras, poses.shape[0]), self.value)


def _run(seed: int, frames: int = 12, settings: FilterSettings | None = None, start=None):
    target = _target()
    ev = BowlEvaluator(target)
    settings = settings or FilterSettings(particles=256, repeat=5, gamma=0.5)
    model = ConstrainedModel(sigma=1.0, variance=np.full(NUM_DOF, 4.0))
    pf = ParticleFilter(settings, model, ev, np.random.default_rng(seed))
    x0 = target + 6.0 if start is None else start
    pf.initialize(x0)
    results = [pf.step(f, None) for f in range(frames)]
    return pf, ev, results


def test_evaluator_protocol_is_satisfied_by_toy():
    assert isinstance(BowlEvaluator(_target()), Evaluator)


def test_filter_converges_to_target():
    pf, ev, results = _run(seed=0, frames=15)
    target = _target()
    first_err = np.abs(results[0].estimate - target)
    err = np.abs(results[-1].estimate - target)
    err[21:24] = np.abs((results[-1].estimate[21:24] - target[21:24] + 180) % 360 - 180)
    # started 6 units off in every entry; the per-step noise (std 2) sets the floor
    assert err.max() < 4.0, err
    assert err.mean() < 1.5, err
    assert err.mean() < first_err.mean() / 2
    # the smallest summed distance shrinks as the cloud closes in
    assert results[-1].min_summed_distance.min() < results[0].min_summed_distance[0] / 5
    assert ev.frames == list(range(15)) and ev.calls == 15 * 5


def test_step_bookkeeping_and_estimate_before_resampling():
    pf, ev, results = _run(seed=1, frames=2, settings=FilterSettings(particles=64, repeat=3))
    r = results[-1]
    assert isinstance(r, FrameResult)
    assert r.frame == 1 and r.comparisons == 3 * 64 * 2 and r.cameras_used == (0, 1)
    assert r.min_summed_distance.shape == (3,) and r.uniform_iterations == ()
    # the weights belong to the particles that were evaluated last, not the resampled ones
    np.testing.assert_array_equal(pf.last_particles.astype(np.float32), ev.last_poses)
    w_ref, _, _ = compute_weights(ev.last_distances, 0.5)
    np.testing.assert_allclose(pf.last_weights, w_ref)
    np.testing.assert_allclose(r.estimate, weighted_mean_pose(pf.last_particles, pf.last_weights))
    assert r.ess == pytest.approx(1.0 / np.sum(w_ref**2))
    np.testing.assert_allclose(r.camera_mean_distance, ev.last_distances.mean(axis=1))
    assert r.min_summed_distance[-1] == pytest.approx(ev.last_distances.sum(axis=0).min())
    # after resampling every particle is one of the evaluated ones
    evaluated = {tuple(p) for p in pf.last_particles}
    assert all(tuple(p) in evaluated for p in pf.particles)
    json.dumps(r.to_dict())


def test_weights_match_brute_force():
    rng = np.random.default_rng(2)
    d = rng.uniform(0.0, 20.0, size=(3, 50))
    w, summed, bad = compute_weights(d, 0.5)
    brute = np.exp(-0.5 * d.sum(axis=0))
    brute /= brute.sum()
    np.testing.assert_allclose(w, brute, rtol=1e-12)
    np.testing.assert_allclose(summed, d.sum(axis=0))
    assert not bad
    # a constant offset of 1e4 underflows the naive formula but not the weights
    w_big, _, _ = compute_weights(d + 1e4, 0.5)
    assert np.all(np.exp(-0.5 * (d + 1e4).sum(axis=0)) == 0)
    np.testing.assert_allclose(w_big, brute, rtol=1e-9)


def test_weights_with_mask_and_nonfinite():
    d = np.array([[1.0, 2.0, np.nan, 0.5], [1.0, np.inf, 1.0, 0.5], [100.0, 100.0, 100.0, 0.0]])
    w, _, bad = compute_weights(d, 1.0, cameras_mask=np.array([True, True, False]))
    s = np.array([2.0, np.inf, np.nan, 1.0])
    brute = np.where(np.isfinite(s), np.exp(-np.where(np.isfinite(s), s, 0.0)), 0.0)
    brute /= brute.sum()
    np.testing.assert_allclose(w, brute)
    assert not bad and w[1] == 0 and w[2] == 0
    w_all, _, bad_all = compute_weights(np.full((2, 5), np.inf), 0.5)
    assert bad_all
    np.testing.assert_allclose(w_all, 0.2)
    with pytest.raises(ValueError, match="cameras_mask"):
        compute_weights(d, 1.0, cameras_mask=np.array([True, False]))


def test_cameras_mask_in_step():
    target = _target()
    ev = BowlEvaluator(target)
    pf = ParticleFilter(FilterSettings(particles=32, repeat=2), SimpleModel(variance=np.ones(NUM_DOF)),
                        ev, np.random.default_rng(0))
    pf.initialize(target)
    r = pf.step(0, None, cameras_mask=[False, True])
    assert r.cameras_used == (1,) and r.comparisons == 2 * 32
    w_ref, _, _ = compute_weights(ev.last_distances[1:], 0.5)
    np.testing.assert_allclose(pf.last_weights, w_ref)
    with pytest.raises(ValueError, match="cameras_mask"):
        pf.step(1, None, cameras_mask=[False, False])


def test_all_infinite_distances_keep_uniform_weights():
    pf = ParticleFilter(FilterSettings(particles=20, repeat=3), SimpleModel(),
                        ConstantEvaluator(np.inf), np.random.default_rng(0))
    pf.initialize(_target())
    r = pf.step(7, None)
    assert r.uniform_iterations == (0, 1, 2)
    assert r.ess == pytest.approx(20.0)
    assert np.all(np.isinf(r.min_summed_distance))
    assert np.all(np.isnan(r.camera_mean_distance))
    assert np.all(np.isfinite(r.estimate))
    d = r.to_dict()
    assert d["min_summed_distance"] == [None, None, None]
    json.dumps(d, allow_nan=False)


def test_same_seed_same_output_different_seed_differs():
    _, _, a = _run(seed=42, frames=3)
    _, _, b = _run(seed=42, frames=3)
    _, _, c = _run(seed=43, frames=3)
    for ra, rb in zip(a, b):
        np.testing.assert_array_equal(ra.estimate, rb.estimate)
        assert ra.ess == rb.ess
    assert not np.array_equal(a[-1].estimate, c[-1].estimate)


def test_systematic_resampling_option_runs_the_same_filter():
    pf, _, results = _run(seed=3, frames=10,
                          settings=FilterSettings(particles=256, repeat=5, resampling="systematic"))
    err = np.abs(results[-1].estimate - _target())
    err[21:24] = np.abs((err[21:24] + 180) % 360 - 180)
    assert err.max() < 4.0 and err.mean() < 1.5, err


# -- weighted mean --------------------------------------------------------

def test_weighted_mean_rotation_wraps():
    p = np.zeros((2, NUM_DOF))
    p[:, 21] = [179.0, -179.0]
    p[:, 22] = [-170.0, 150.0]
    p[:, 24] = [1.0, 3.0]
    m = weighted_mean_pose(p, np.array([0.5, 0.5]))
    assert abs(abs(m[21]) - 180.0) < 1e-9
    assert -180.0 <= m[21] < 180.0
    assert m[22] == pytest.approx(170.0)  # -170 and 150 meet at 170, not -10
    assert m[24] == pytest.approx(2.0)


def test_weighted_mean_joint_angles_stay_on_their_branch():
    p = np.zeros((3, NUM_DOF))
    p[:, 5] = [100.0, 110.0, 120.0]
    p[:, 6] = [-250.0, 110.0, 110.0]  # -250 is 110 wrapped the other way
    m = weighted_mean_pose(p, np.ones(3))
    assert m[5] == pytest.approx(110.0)
    assert m[6] == pytest.approx(110.0)


def test_weighted_mean_uses_weights():
    rng = np.random.default_rng(5)
    p = rng.uniform(-30, 30, size=(10, NUM_DOF))
    w = rng.random(10)
    m = weighted_mean_pose(p, w)
    # small spreads: circular and linear means nearly agree
    np.testing.assert_allclose(m, (w / w.sum()) @ p, atol=1.0)
    np.testing.assert_allclose(m[24:], (w / w.sum()) @ p[:, 24:], rtol=1e-12)
    hot = np.zeros(10)
    hot[3] = 1.0
    np.testing.assert_allclose(weighted_mean_pose(p, hot), p[3], atol=1e-9)


def test_weighted_mean_shape_errors():
    with pytest.raises(ValueError, match=r"\(N, 27\)"):
        weighted_mean_pose(np.zeros((4, 20)), np.ones(4))
    with pytest.raises(ValueError, match=r"\(4,\)"):
        weighted_mean_pose(np.zeros((4, NUM_DOF)), np.ones(3))


# -- settings -------------------------------------------------------------

def test_settings_validation_and_round_trip():
    s = FilterSettings(particles=128, repeat=2, gamma=0.25, resampling="systematic")
    assert FilterSettings.from_dict(s.to_dict()) == s
    json.dumps(s.to_dict())
    for kwargs, field in [({"particles": 0}, "particles"), ({"repeat": 1.5}, "repeat"),
                          ({"gamma": -1.0}, "gamma"), ({"gamma": float("nan")}, "gamma"),
                          ({"resampling": "stratified"}, "resampling"), ({"particles": True}, "particles")]:
        with pytest.raises(ValueError, match=field):
            FilterSettings(**kwargs)
    with pytest.raises(ValueError, match="bogus"):
        FilterSettings.from_dict({"particles": 8, "bogus": 1})


def test_step_before_initialize_and_bad_evaluator_shape():
    pf = ParticleFilter(FilterSettings(particles=8, repeat=1), SimpleModel(), ConstantEvaluator(1.0),
                        np.random.default_rng(0))
    with pytest.raises(RuntimeError, match="initialize"):
        pf.step(0, None)
    with pytest.raises(ValueError, match=r"\(27,\)"):
        pf.initialize(np.zeros(26))

    class WrongShape(ConstantEvaluator):
        def evaluate(self, poses):
            return np.ones(poses.shape[0])

    pf = ParticleFilter(FilterSettings(particles=8, repeat=1), SimpleModel(), WrongShape(1.0),
                        np.random.default_rng(0))
    pf.initialize(np.zeros(NUM_DOF))
    with pytest.raises(ValueError, match=r"\(C, 8\)"):
        pf.step(0, None)


def test_noise_drawn_ahead_is_its_own_stream_in_order():
    """The helper thread's deviates are the noise stream's blocks in order and the
    resampling draws stay on the filter's generator: the filter equals a plain loop
    that draws both in line."""
    target = _target()
    settings = FilterSettings(particles=64, repeat=3, gamma=0.5)
    model = ConstrainedModel(sigma=1.0, variance=np.full(NUM_DOF, 4.0))
    ev = BowlEvaluator(target)
    pf = ParticleFilter(settings, model, ev, np.random.default_rng(11))
    pf.initialize(target + 6.0)
    got = [pf.step(f, None).estimate for f in range(4)]
    pf.close()

    rng = np.random.default_rng(11)
    noise = np.random.default_rng(rng.integers(0, 2**63))
    x = np.tile(target + 6.0, (64, 1))
    ref = BowlEvaluator(target)
    expected = []
    for _ in range(4):
        for r in range(3):
            x = model.propagate(x, rng, normals=noise.standard_normal((64, NUM_DOF)))
            w, _, _ = compute_weights(ref.evaluate(x.astype(np.float32)), 0.5)
            if r == 2:
                expected.append(weighted_mean_pose(x, w))
            x = x[np.searchsorted(np.minimum(np.cumsum(w / w.sum()), 1.0), rng.random(64), side="right")]
    np.testing.assert_array_equal(np.array(got), np.array(expected))
    assert pf.arithmetic_seconds > 0


def test_a_model_without_normals_draws_from_the_filter_generator():
    class OwnNoise:
        def propagate(self, particles, rng):
            return particles + rng.standard_normal(particles.shape)

    runs = []
    for _ in range(2):
        pf = ParticleFilter(FilterSettings(particles=16, repeat=2), OwnNoise(), ConstantEvaluator(1.0),
                            np.random.default_rng(5))
        pf.initialize(_target())
        runs.append(pf.step(0, None).estimate)
        assert "noise" not in pf._helpers  # nothing drawn ahead for it
    np.testing.assert_array_equal(runs[0], runs[1])


def test_a_model_drawing_from_the_filter_generator_meets_the_resampling_draws_in_order():
    """The resampling draws made ahead of each evaluation come after the propagate
    that drew from the same generator and before the next one, as in a plain loop."""
    class OwnNoise:
        def propagate(self, particles, rng):
            return particles + rng.standard_normal(particles.shape)

    target = _target()
    pf = ParticleFilter(FilterSettings(particles=32, repeat=3), OwnNoise(), BowlEvaluator(target),
                        np.random.default_rng(8))
    pf.initialize(target + 6.0)
    got = [pf.step(f, None).estimate for f in range(3)]
    pf.close()

    rng = np.random.default_rng(8)
    x = np.tile(target + 6.0, (32, 1))
    ref = BowlEvaluator(target)
    expected = []
    for _ in range(3):
        for r in range(3):
            x = x + rng.standard_normal(x.shape)
            w, _, _ = compute_weights(ref.evaluate(x.astype(np.float32)), 0.5)
            if r == 2:
                expected.append(weighted_mean_pose(x, w))
            x = x[np.searchsorted(np.minimum(np.cumsum(w / w.sum()), 1.0), rng.random(32), side="right")]
    np.testing.assert_array_equal(np.array(got), np.array(expected))


def test_a_failed_evaluation_puts_the_resampling_draws_back():
    """The draws of a resample that does not come (its evaluation failed) are put
    back: the generator is where it would be had they been drawn after the evaluation."""
    class FailsThird(ConstantEvaluator):
        calls = 0

        def evaluate(self, poses):
            FailsThird.calls += 1
            if FailsThird.calls == 3:
                raise RuntimeError("lost")
            return super().evaluate(poses)

    pf = ParticleFilter(FilterSettings(particles=32, repeat=4), ConstrainedModel(), FailsThird(1.0),
                        np.random.default_rng(6))
    pf.initialize(_target())
    with pytest.raises(RuntimeError, match="lost"):
        pf.step(0, None)
    rng = np.random.default_rng(6)
    rng.integers(0, 2**63)  # the noise stream's seed
    for _ in range(2):  # the two resamples before the failed evaluation
        rng.random(32)
    assert pf.rng.bit_generator.state == rng.bit_generator.state
    pf.step(1, None)  # and the next step runs
    pf.close()
