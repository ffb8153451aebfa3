"""The filter's buffered, vectorised step against a plain reference, to the bit.

The reference below is the straightforward form of Algorithm 3 with the three
system models, eq. 2.11 and Algorithm 2: a fresh array for every result, a
boolean mask a cluster, the hard constraints from the bounds at every call, a
new normal block drawn in the filter's order.  The fast path (preallocated
buffers, particles sorted by cluster, the estimate's trigonometry on helper
threads) must give the same particles, weights, estimates and statistics for
the same seed, exactly.
"""
from __future__ import annotations

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from common.pose import ANGLE_MASK, HARD_LOWER, HARD_UPPER, NUM_DOF, POS_SLICE, ROT_SLICE, WRAP_MASK
from coordinator.filter.dynamics import ConstrainedModel, MotionModel, SimpleModel
from coordinator.filter.sir import FilterSettings, ParticleFilter

# -- the reference ----------------------------------------------------------------


def _wrap_rotations(x):
    r = x[:, ROT_SLICE]
    outside = (r < -180.0) | (r >= 180.0)
    if outside.any():
        r[outside] = (r[outside] + 180.0) % 360.0 - 180.0


def _ref_constrain(x, position_bounds):
    b = np.full((3, 2), [-np.inf, np.inf]) if position_bounds is None else np.array(position_bounds, float)
    lower, upper = np.full(NUM_DOF, -np.inf), np.full(NUM_DOF, np.inf)
    lower[:21], upper[:21] = HARD_LOWER[:21], HARD_UPPER[:21]
    lower[POS_SLICE], upper[POS_SLICE] = b[:, 0], b[:, 1]
    np.maximum(x, lower, out=x)
    np.minimum(x, upper, out=x)
    _wrap_rotations(x)
    return x


def _ref_nearest(x, centres):
    f = x.copy()
    _wrap_rotations(f)
    return np.argmin(np.einsum("ij,ij->i", centres, centres)[None, :] - 2.0 * (f @ centres.T), axis=1)


def _ref_propagate(model, x, v):
    if isinstance(model, MotionModel):
        c = _ref_nearest(x, model.centers_)
        m = np.empty_like(x)
        # one BLAS thread: OpenBLAS splits a product of more than ~360 such rows
        # over its threads, and the rows at a split meet its edge kernels, whose
        # sums round differently (the fast path's blocks never split)
        with threadpool_limits(limits=1, user_api="blas"):
            for j in range(model.cholesky_.shape[0]):
                rows = c == j
                if rows.any():
                    m[rows] = v[rows] @ model.cholesky_[j].T
        m *= np.sqrt(model.sigma)
        m += x
        return _ref_constrain(m, model.position_bounds)
    y = v * np.sqrt(model.sigma * model.variance)
    y += x
    if isinstance(model, ConstrainedModel):
        _ref_constrain(y, model.position_bounds)
    return y


def _ref_weights(d, gamma):
    summed = d.sum(axis=0)
    finite = np.isfinite(summed)
    n = summed.shape[0]
    if not finite.any():
        return np.full(n, 1.0 / n), summed
    w = np.zeros(n)
    w[finite] = np.exp(-gamma * (summed[finite] - summed[finite].min()))
    w /= w.sum()
    return w, summed


def _ref_resample(w, rng, how):
    w = w / w.sum()
    c = np.cumsum(w)
    np.minimum(c, 1.0, out=c)
    c[-1] = 1.0
    n = c.shape[0]
    if how == "multinomial":
        u = rng.random(n)
    else:
        u = (np.arange(n) + rng.random()) / n
        np.minimum(u, np.nextafter(1.0, 0.0), out=u)
    return np.searchsorted(c, u, side="right")


def _ref_estimate(p, w):
    w = w / w.sum()
    mean = w @ p
    angles = p[:, ANGLE_MASK]  # a copy, laid out as the boolean index lays it out
    out = (angles < -180.0) | (angles >= 180.0)
    angles[out] = (angles[out] + 180.0) % 360.0 - 180.0
    rad = np.deg2rad(angles)
    circ = np.rad2deg(np.arctan2(w @ np.sin(rad), w @ np.cos(rad)))
    unwrapped = circ + 360.0 * np.round((w @ angles - circ) / 360.0)
    mean[ANGLE_MASK] = np.where(WRAP_MASK[ANGLE_MASK], (circ + 180.0) % 360.0 - 180.0, unwrapped)
    return mean


def _ref_run(model, evaluator, seed, settings, pose0, frames):
    """Algorithm 3 as plainly as it goes; what each frame left behind."""
    rng = np.random.default_rng(seed)
    noise = np.random.default_rng(rng.integers(0, 2**63))
    n = settings.particles
    x = np.tile(pose0, (n, 1))
    out = []
    for _ in range(frames):
        mins = []
        for r in range(settings.repeat):
            x = _ref_propagate(model, x, noise.standard_normal((n, NUM_DOF)))
            d = np.asarray(evaluator.evaluate(x.astype(np.float32)), dtype=np.float64)
            w, summed = _ref_weights(d, settings.gamma)
            finite = np.isfinite(summed)
            mins.append(summed[finite].min() if finite.any() else np.inf)
            last_x, last_w = x, w
            x = x[_ref_resample(w, rng, settings.resampling)]
        cam_mean = d.sum(axis=1) / n
        out.append(dict(estimate=_ref_estimate(last_x, last_w), weights=last_w, particles=x,
                        last_particles=last_x, mins=np.array(mins), cam_mean=cam_mean,
                        ess=1.0 / np.sum((last_w / last_w.sum()) ** 2)))
    return out


# -- the cases --------------------------------------------------------------------


class Bowl:
    """Distances that pull the cloud toward a target (3 cameras), in a chosen dtype."""

    def __init__(self, target, dtype=np.float32, scale=6.0):
        self.target, self.dtype, self.scale = target, dtype, scale

    def set_frame(self, frame, silhouettes):
        pass

    def evaluate(self, poses):
        diff = poses.astype(np.float64) - self.target
        diff[:, ROT_SLICE] = (diff[:, ROT_SLICE] + 180.0) % 360.0 - 180.0
        sq = (diff / self.scale) ** 2
        return np.stack([sq[:, :9].sum(1), sq[:, 9:18].sum(1), sq[:, 18:].sum(1)]).astype(self.dtype)


def _target():
    t = np.zeros(NUM_DOF)
    t[:21] = 0.5 * (HARD_LOWER[:21] + HARD_UPPER[:21]) + 5.0
    t[ROT_SLICE] = [170.0, -175.0, 20.0]  # near the wrap, so rotations do wrap
    t[POS_SLICE] = [3.0, -2.0, 30.0]
    return t


@pytest.fixture(scope="module")
def motion_models():
    """Two fitted models: 3 clusters, and 5 clusters whose sizes in a cloud are odd."""
    rng = np.random.default_rng(7)
    t = _target()
    seqs = []
    for k in range(5):
        start = t + rng.normal(0, 1, NUM_DOF)
        start[:20] += 12.0 * (k - 2)
        steps = rng.normal(0, 1.5, (200, NUM_DOF)) @ np.diag(rng.uniform(0.5, 2.0, NUM_DOF))
        seqs.append(start + np.cumsum(steps, axis=0))
    return {3: MotionModel(n_clusters=3, random_state=0).fit(seqs),
            5: MotionModel(n_clusters=5, sigma=0.6, random_state=0, position_bounds=[[-60, 60]] * 3).fit(seqs)}


def _models(motion_models):
    bounds = np.array([[-40.0, 40.0], [-40.0, 40.0], [0.0, 80.0]])
    return {
        "simple": SimpleModel(sigma=0.3),
        "constrained": ConstrainedModel(sigma=0.5, position_bounds=bounds),
        "constrained-unbounded": ConstrainedModel(sigma=0.5),
        "motion-3": motion_models[3],
        "motion-5": motion_models[5],
    }


@pytest.mark.parametrize("model_name", ["simple", "constrained", "constrained-unbounded", "motion-3", "motion-5"])
@pytest.mark.parametrize("seed,resampling,dtype,particles", [
    (0, "multinomial", np.float32, 300),
    (1, "systematic", np.float64, 257),
    (2, "multinomial", np.float64, 1024),
    (3, "systematic", np.float32, 700),
])
def test_fast_step_equals_the_reference_to_the_bit(motion_models, model_name, seed, resampling, dtype, particles):
    model = _models(motion_models)[model_name]
    settings = FilterSettings(particles=particles, repeat=3, gamma=0.4, resampling=resampling)
    pose0 = _target() + 4.0
    pose0[21] = 200.0  # a start outside [-180, 180): the first nearest-centre lookup wraps a copy
    ref = _ref_run(model, Bowl(_target(), dtype), seed, settings, pose0, frames=4)
    pf = ParticleFilter(settings, model, Bowl(_target(), dtype), np.random.default_rng(seed))
    pf.initialize(pose0)
    try:
        for f, want in enumerate(ref):
            got = pf.step(f, None)
            np.testing.assert_array_equal(pf.last_particles, want["last_particles"])
            np.testing.assert_array_equal(pf.last_weights, want["weights"])
            np.testing.assert_array_equal(pf.particles, want["particles"])
            np.testing.assert_array_equal(got.estimate, want["estimate"])
            np.testing.assert_array_equal(got.min_summed_distance, want["mins"])
            np.testing.assert_array_equal(got.camera_mean_distance, want["cam_mean"])
            assert got.ess == want["ess"]
    finally:
        pf.close()


@pytest.mark.parametrize("sizes", [(1024, 0, 0), (300, 1, 723), (257, 511, 256), (5, 9, 1010)])
def test_motion_propagate_by_cluster_equals_the_mask_loop(motion_models, sizes):
    """Clusters of every size (one alone, above and below the product's 256-row
    blocks, odd remainders): the grouped products are the masked ones."""
    model = motion_models[3]
    rng = np.random.default_rng(sum(sizes))
    rows = []
    for j, k in enumerate(sizes):
        rows.append(model.centers_[j] + rng.normal(0, 0.5, (k, NUM_DOF)))
    x = np.vstack(rows)[rng.permutation(sum(sizes))]
    np.testing.assert_array_equal(np.bincount(model.predict_cluster(x), minlength=3), sizes)
    v = rng.standard_normal(x.shape)
    want = _ref_propagate(model, x, v)
    out = np.empty_like(x)
    assert model.propagate(x, rng, normals=v, out=out) is out
    np.testing.assert_array_equal(out, want)
    np.testing.assert_array_equal(model.propagate(x, rng, normals=v), want)
    # and whatever the BLAS thread count
    with threadpool_limits(limits=1, user_api="blas"):
        np.testing.assert_array_equal(model.propagate(x, rng, normals=v), want)


def test_bounds_changed_in_place_are_seen():
    model = ConstrainedModel(position_bounds=[[-10, 10]] * 3)
    x = np.zeros((50, NUM_DOF))
    x[:, POS_SLICE] = 8.0
    v = np.zeros_like(x)
    assert np.all(model.propagate(x, np.random.default_rng(0), normals=v)[:, POS_SLICE] == 8.0)
    model.position_bounds[:, 1] = 5.0  # the array the model holds, changed in place
    assert np.all(model.propagate(x, np.random.default_rng(0), normals=v)[:, POS_SLICE] == 5.0)
    mm = MotionModel(position_bounds=[[-10, 10] for _ in range(3)])
    mm.centers_ = np.zeros((1, NUM_DOF))
    mm.cholesky_ = np.eye(NUM_DOF)[None]
    assert np.all(mm.propagate(x, np.random.default_rng(0), normals=v)[:, 24] == 8.0)
    mm.position_bounds[0][1] = 2  # a list, changed in place
    got = mm.propagate(x, np.random.default_rng(0), normals=v)
    assert np.all(got[:, 24] == 2.0) and np.all(got[:, 25:27] == 8.0)


def test_propagate_out_must_not_overlap():
    model = SimpleModel()
    x = np.zeros((8, NUM_DOF))
    with pytest.raises(ValueError, match="out"):
        model.propagate(x, np.random.default_rng(0), out=x)
    with pytest.raises(ValueError, match="out"):
        model.propagate(x, np.random.default_rng(0), out=np.empty((8, NUM_DOF), dtype=np.float32))


def test_a_camera_that_did_not_answer_takes_the_general_path():
    """A row of NaN (a lost worker) leaves the buffered path for compute_weights';
    the frame still matches a run whose evaluator never had that camera."""

    class Lossy(Bowl):
        def evaluate(self, poses):
            d = super().evaluate(poses).astype(np.float64)
            return np.vstack([d, np.full((1, d.shape[1]), np.nan)])

    settings = FilterSettings(particles=200, repeat=3)
    runs = []
    for ev in (Bowl(_target(), np.float64), Lossy(_target(), np.float64)):
        pf = ParticleFilter(settings, ConstrainedModel(sigma=0.5), ev, np.random.default_rng(4))
        pf.initialize(_target())
        try:
            runs.append([pf.step(f, None) for f in range(3)])
        finally:
            pf.close()
    for a, b in zip(*runs):
        np.testing.assert_array_equal(a.estimate, b.estimate)
        np.testing.assert_array_equal(a.min_summed_distance, b.min_summed_distance)
        assert b.cameras_used == (0, 1, 2) and b.comparisons == a.comparisons


def test_infinite_sums_get_weight_zero_on_the_buffered_path():
    """A particle whose distance is +inf (a pose no camera sees) stays on the
    buffered path, with weight exp(-inf) = 0 as compute_weights gives it."""

    class Blind(Bowl):
        def evaluate(self, poses):
            d = super().evaluate(poses)
            d[1, ::7] = np.inf
            return d

    settings = FilterSettings(particles=300, repeat=3, gamma=0.4)
    model = ConstrainedModel(sigma=0.5)
    ref = _ref_run(model, Blind(_target()), 5, settings, _target(), frames=3)
    pf = ParticleFilter(settings, model, Blind(_target()), np.random.default_rng(5))
    pf.initialize(_target())
    try:
        for f, want in enumerate(ref):
            got = pf.step(f, None)
            assert np.all(pf.last_weights[::7] == 0.0)
            np.testing.assert_array_equal(pf.last_weights, want["weights"])
            np.testing.assert_array_equal(pf.particles, want["particles"])
            np.testing.assert_array_equal(got.estimate, want["estimate"])
            np.testing.assert_array_equal(got.min_summed_distance, want["mins"])
    finally:
        pf.close()
