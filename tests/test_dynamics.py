"""System models of seed Section 4.3: simple, constrained, motion model."""
from __future__ import annotations

import numpy as np
import pytest

from common.pose import DOF_NAMES, HARD_LOWER, HARD_UPPER, NUM_DOF
from coordinator.filter.dynamics import (
    DEFAULT_VARIANCE,
    ConstrainedModel,
    MotionModel,
    SimpleModel,
    apply_hard_constraints,
    make_dynamics,
)

JOINTS = slice(0, 21)
ROT = slice(21, 24)
POS = slice(24, 27)


def _mid_pose() -> np.ndarray:
    x = np.zeros(NUM_DOF)
    x[JOINTS] = 0.5 * (HARD_LOWER[JOINTS] + HARD_UPPER[JOINTS])
    return x


# -- simple / constrained -------------------------------------------------

def test_simple_model_covariance_is_sigma_times_variance():
    var = np.linspace(1.0, 50.0, NUM_DOF)
    model = SimpleModel(sigma=0.3, variance=var)
    x = np.tile(_mid_pose(), (100_000, 1))
    steps = model.propagate(x, np.random.default_rng(0)) - x
    cov = np.cov(steps, rowvar=False)
    np.testing.assert_allclose(np.diag(cov), 0.3 * var, rtol=0.03)
    off = cov - np.diag(np.diag(cov))
    assert np.abs(off).max() < 0.05 * (0.3 * var).max()
    np.testing.assert_allclose(steps.mean(axis=0), 0.0, atol=0.05)


def test_simple_model_default_variance_and_no_constraints():
    model = SimpleModel(sigma=100.0)
    np.testing.assert_array_equal(model.variance, DEFAULT_VARIANCE)
    x = np.tile(_mid_pose(), (2000, 1))
    out = model.propagate(x, np.random.default_rng(1))
    # eq. 4.1 is unconstrained: large sigma leaves the hard box
    assert np.any(out[:, JOINTS] > HARD_UPPER[JOINTS]) and np.any(out[:, JOINTS] < HARD_LOWER[JOINTS])


def test_simple_model_from_training_uses_pose_variance():
    rng = np.random.default_rng(2)
    std = np.linspace(1.0, 10.0, NUM_DOF)
    poses = rng.normal(0.0, std, size=(20_000, NUM_DOF))
    poses[:, 23] = 180.0 + rng.normal(0.0, 5.0, 20_000)  # straddles the wrap
    poses[:, 23] = (poses[:, 23] + 180.0) % 360.0 - 180.0
    model = SimpleModel.from_training(poses, sigma=0.1)
    expected = std**2
    expected[23] = 25.0
    np.testing.assert_allclose(model.variance, expected, rtol=0.05)


def test_constrained_model_stays_in_hard_bounds_and_wraps_rotation():
    bounds = np.array([[-10.0, 10.0], [-5.0, 5.0], [20.0, 30.0]])
    model = ConstrainedModel(sigma=50.0, position_bounds=bounds)
    x0 = _mid_pose()
    x0[JOINTS] = HARD_UPPER[JOINTS] - 1.0
    x0[ROT] = 179.0
    x0[POS] = [0.0, 0.0, 25.0]
    x = np.tile(x0, (5000, 1))
    rng = np.random.default_rng(3)
    for _ in range(3):
        x = model.propagate(x, rng)
        assert np.all(x[:, JOINTS] >= HARD_LOWER[JOINTS]) and np.all(x[:, JOINTS] <= HARD_UPPER[JOINTS])
        assert np.all(x[:, ROT] >= -180.0) and np.all(x[:, ROT] < 180.0)
        assert np.all(x[:, POS] >= bounds[:, 0]) and np.all(x[:, POS] <= bounds[:, 1])
    # the clamp was exercised, and rotations crossed +-180 rather than sticking at it
    assert np.any(x[:, JOINTS] == HARD_UPPER[JOINTS])
    assert np.any(x[:, POS] == bounds[:, 1])
    assert np.mean(x[:, 21] < 0) > 0.3


def test_apply_hard_constraints_per_joint():
    x = _mid_pose()
    x[0] = HARD_LOWER[0] - 5.0
    x[5] = HARD_UPPER[5] + 5.0
    x[21] = 190.0
    x[22] = -540.0
    x[26] = 1e6
    k = apply_hard_constraints(x)
    assert k[0] == HARD_LOWER[0] and k[5] == HARD_UPPER[5]
    assert k[21] == pytest.approx(-170.0) and k[22] == pytest.approx(-180.0)
    assert k[26] == 1e6  # no working volume given: position unbounded
    assert x[0] == HARD_LOWER[0] - 5.0, "input was modified"


def test_rotations_inside_the_range_are_left_bit_for_bit():
    rng = np.random.default_rng(11)
    x = np.tile(_mid_pose(), (4000, 1))
    x[:, ROT] = rng.uniform(-400.0, 400.0, size=(4000, 3))
    x[:7, 21] = [-180.0, 180.0, 1e-17, -1e-17, 540.0, np.nextafter(180.0, 0.0), -180.0 - 1e-13]
    k = apply_hard_constraints(x)
    inside = (x[:, ROT] >= -180.0) & (x[:, ROT] < 180.0)
    assert inside.any() and (~inside).any()
    # an angle already in [-180, 180) is not moved by the round trip through
    # +180, mod 360, -180 (which would turn 1e-17 into 0)
    np.testing.assert_array_equal(k[:, ROT][inside], x[:, ROT][inside])
    # the others are wrapped as wrap_degrees does, into [-180, 180)
    np.testing.assert_array_equal(k[:, ROT][~inside], (x[:, ROT][~inside] + 180.0) % 360.0 - 180.0)
    assert np.all(k[:, ROT] >= -180.0) and np.all(k[:, ROT] < 180.0)
    assert k[0, 21] == -180.0 and k[1, 21] == -180.0 and k[2, 21] == 1e-17 and k[4, 21] == -180.0


def test_constrained_rejects_bad_bounds_and_shapes():
    with pytest.raises(ValueError, match="position_bounds"):
        ConstrainedModel(position_bounds=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="position_bounds"):
        ConstrainedModel(position_bounds=[[1, 0], [0, 1], [0, 1]])
    with pytest.raises(ValueError, match=r"\(N, 27\).*\(4, 26\)"):
        ConstrainedModel().propagate(np.zeros((4, 26)), np.random.default_rng(0))
    with pytest.raises(ValueError, match="variance"):
        SimpleModel(variance=np.ones(5))


# -- motion model ---------------------------------------------------------

def _random_cov(rng: np.random.Generator, scale: float) -> np.ndarray:
    a = rng.normal(size=(NUM_DOF, NUM_DOF))
    return scale * (a @ a.T / NUM_DOF + 0.1 * np.eye(NUM_DOF))


def _walk(rng, start, cov, T):
    steps = rng.multivariate_normal(np.zeros(NUM_DOF), cov, size=T - 1)
    return np.vstack([start, start + np.cumsum(steps, axis=0)])


@pytest.fixture(scope="module")
def clustered():
    rng = np.random.default_rng(10)
    centres = np.zeros((3, NUM_DOF))
    centres[1, :20] = 400.0
    centres[2, :20] = -400.0
    centres[2, 24:] = 300.0
    covs = [_random_cov(rng, s) for s in (1.0, 4.0, 0.25)]
    seqs = []
    for c in range(3):
        for _ in range(2):
            seqs.append(_walk(rng, centres[c], covs[c], 600))
    return centres, covs, seqs


def test_motion_model_recovers_cluster_covariances(clustered):
    centres, covs, seqs = clustered
    model = MotionModel(n_clusters=3, random_state=0).fit(seqs)
    assert model.centers_.shape == (3, NUM_DOF)
    assert model.cholesky_.shape == (3, NUM_DOF, NUM_DOF)
    for c in range(3):
        mine = model.predict_cluster(seqs[2 * c][:1])[0]
        diffs = np.vstack([np.diff(seqs[2 * c], axis=0), np.diff(seqs[2 * c + 1], axis=0)])
        assert model.counts_[mine] == diffs.shape[0]
        np.testing.assert_allclose(model.covariances_[mine], np.cov(diffs, rowvar=False), rtol=1e-10, atol=1e-12)
        # and the estimate is near the generating covariance
        rel = np.linalg.norm(model.covariances_[mine] - covs[c]) / np.linalg.norm(covs[c])
        assert rel < 0.15
        L = model.cholesky_[mine]
        np.testing.assert_allclose(L @ L.T, model.covariances_[mine], rtol=1e-10, atol=1e-12)
        assert np.all(np.triu(L, 1) == 0)
        assert model.shrinkage_[mine] == 1.0 and model.ridges_[mine] == 0.0


def test_motion_model_propagation_follows_the_nearest_cluster(clustered):
    centres, covs, seqs = clustered
    model = MotionModel(n_clusters=3, sigma=2.0, random_state=0).fit(seqs)
    # start in cluster 1's region but inside the hard box so K does not bite
    x0 = _mid_pose()
    c = model.predict_cluster(x0[None])[0]
    x = np.tile(x0, (40_000, 1))
    steps = model.propagate(x, np.random.default_rng(4)) - x
    inside = np.all(np.abs(steps[:, :21]) < 15, axis=1)  # skip rows the clamp touched
    emp = np.cov(steps[inside][:, 24:], rowvar=False)
    np.testing.assert_allclose(emp, 2.0 * model.covariances_[c][24:, 24:], rtol=0.1, atol=0.05)


def test_motion_model_step_is_each_particles_own_cluster_factor(clustered):
    """Eq. 4.10-4.11 particle by particle, brute force: the nearest centre by
    its squared distance, K(x + sqrt(sigma) L_c v) with the given deviates."""
    centres, covs, seqs = clustered
    model = MotionModel(n_clusters=3, sigma=2.0, random_state=0).fit(seqs)
    rng = np.random.default_rng(21)
    x = np.vstack([s[rng.integers(0, len(s), 300)] for s in seqs])
    x[:3] = model.centers_  # on a centre exactly
    x[:, ROT] = rng.uniform(-179.0, 179.0, size=(len(x), 3))
    v = rng.standard_normal(x.shape)
    nearest = np.array([np.argmin([np.sum((row - cj) ** 2) for cj in model.centers_]) for row in x])
    assert set(nearest) == {0, 1, 2}
    np.testing.assert_array_equal(model.predict_cluster(x), nearest)
    want = np.array([row + np.sqrt(2.0) * (model.cholesky_[j] @ z) for row, j, z in zip(x, nearest, v)])
    got = model.propagate(x, np.random.default_rng(0), normals=v)
    np.testing.assert_allclose(got, apply_hard_constraints(want, model.position_bounds), rtol=1e-12, atol=1e-9)


def test_differences_do_not_cross_sequence_boundaries():
    rng = np.random.default_rng(11)
    cov = np.eye(NUM_DOF)
    a = _walk(rng, np.zeros(NUM_DOF), cov, 200)
    b = _walk(rng, np.full(NUM_DOF, 200.0), cov, 200)
    model = MotionModel(n_clusters=1).fit([a, b])
    within = np.vstack([np.diff(a, axis=0), np.diff(b, axis=0)])
    np.testing.assert_allclose(model.covariances_[0], np.cov(within, rowvar=False), rtol=1e-10, atol=1e-12)
    assert model.counts_[0] == 398
    joined = MotionModel(n_clusters=1).fit([np.vstack([a, b])])
    # the one ~200-unit jump would show up as extra variance if it were counted
    assert joined.covariances_[0][0, 0] > model.covariances_[0][0, 0] + 20.0


def test_rotation_differences_are_wrapped():
    rng = np.random.default_rng(12)
    seq = _walk(rng, np.zeros(NUM_DOF), np.eye(NUM_DOF), 500)
    steps = 0.5 + rng.normal(0.0, 0.1, 499)
    unwrapped = 170.0 + np.concatenate([[0.0], np.cumsum(steps)])
    seq[:, 23] = (unwrapped + 180.0) % 360.0 - 180.0  # crosses +-180 once
    assert np.any(np.abs(np.diff(seq[:, 23])) > 300)
    model = MotionModel(n_clusters=1).fit([seq])
    # the raw -360 jump would add about 360^2 / 499 = 260 deg^2
    assert model.covariances_[0][23, 23] == pytest.approx(np.var(steps, ddof=1), rel=1e-9)


def test_small_cluster_is_regularised():
    rng = np.random.default_rng(13)
    big = _walk(rng, np.zeros(NUM_DOF), np.eye(NUM_DOF), 400)
    small = _walk(rng, np.full(NUM_DOF, 500.0), 9 * np.eye(NUM_DOF), 11)  # 10 differences
    model = MotionModel(n_clusters=2).fit([big, small])
    c_small = model.predict_cluster(small[:1])[0]
    assert model.counts_[c_small] == 10
    a = model.shrinkage_[c_small]
    assert a == pytest.approx(9 / 27)
    pooled = np.cov(np.vstack([np.diff(big, axis=0), np.diff(small, axis=0)]), rowvar=False)
    own = np.cov(np.diff(small, axis=0), rowvar=False)
    np.testing.assert_allclose(model.covariances_[c_small], a * own + (1 - a) * pooled, rtol=1e-10)
    assert np.all(np.linalg.eigvalsh(model.covariances_[c_small]) > 0)
    out = model.propagate(np.tile(small[0], (8, 1)), np.random.default_rng(0))
    assert np.all(np.isfinite(out))


def test_constant_dof_gets_a_ridge():
    rng = np.random.default_rng(14)
    seq = _walk(rng, np.zeros(NUM_DOF), np.eye(NUM_DOF), 300)
    seq[:, 26] = 7.0  # never moves: singular covariance
    model = MotionModel(n_clusters=1).fit([seq])
    assert model.ridges_[0] > 0
    assert np.all(np.isfinite(model.cholesky_[0]))


def test_save_load_round_trip(tmp_path, clustered):
    _, _, seqs = clustered
    model = MotionModel(n_clusters=3, sigma=0.7, random_state=5,
                        position_bounds=[[-50, 50], [-50, 50], [-500, 500]]).fit(seqs)
    path = tmp_path / "motion.npz"
    model.save(path)
    loaded = MotionModel.load(path)
    assert loaded.sigma == 0.7 and loaded.n_clusters == 3 and loaded.random_state == 5
    x = np.tile(_mid_pose(), (64, 1)) + np.random.default_rng(1).normal(0, 5, (64, NUM_DOF))
    a = model.propagate(x, np.random.default_rng(99))
    b = loaded.propagate(x, np.random.default_rng(99))
    np.testing.assert_array_equal(a, b)
    # the deviates given as ``normals`` stand for the draw
    z = np.random.default_rng(99).standard_normal((64, NUM_DOF))
    np.testing.assert_array_equal(loaded.propagate(x, np.random.default_rng(0), normals=z), a)
    with np.load(path, allow_pickle=False) as z:
        assert tuple(z["dof_names"].tolist()) == DOF_NAMES
        assert int(z["format_version"]) == 1


def _rewrite(src, dst, drop=None, replace=None):
    with np.load(src, allow_pickle=False) as z:
        fields = {k: z[k] for k in z.files}
    if drop:
        del fields[drop]
    if replace:
        fields.update(replace)
    np.savez(dst, **fields)


@pytest.mark.parametrize(
    "drop,replace,field",
    [
        ("cholesky", None, "cholesky"),
        ("centers", None, "centers"),
        (None, {"centers": np.zeros((2, NUM_DOF))}, "centers"),
        (None, {"covariances": np.zeros((3, NUM_DOF, NUM_DOF))}, "cholesky"),
        (None, {"format_version": np.int64(99)}, "format_version"),
        (None, {"dof_names": np.array(["x"] * NUM_DOF)}, "dof_names"),
        (None, {"sigma": np.float64(np.nan)}, "sigma"),
    ],
)
def test_load_rejects_corrupted_files(tmp_path, clustered, drop, replace, field):
    _, _, seqs = clustered
    good = tmp_path / "good.npz"
    MotionModel(n_clusters=3).fit(seqs).save(good)
    bad = tmp_path / "bad.npz"
    _rewrite(good, bad, drop, replace)
    with pytest.raises(ValueError, match=rf"bad\.npz.*'{field}'"):
        MotionModel.load(bad)


def test_load_rejects_garbage_and_pickles(tmp_path):
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip file at all")
    with pytest.raises(ValueError, match="junk.npz"):
        MotionModel.load(junk)
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, centers=np.array([{"a": 1}], dtype=object))
    with pytest.raises(ValueError, match="pickled.npz"):
        MotionModel.load(pickled)


def test_unfitted_and_bad_input():
    with pytest.raises(RuntimeError, match="not fitted"):
        MotionModel().propagate(np.zeros((2, NUM_DOF)), np.random.default_rng(0))
    with pytest.raises(ValueError, match="list"):
        MotionModel().fit(np.zeros((10, NUM_DOF)))
    with pytest.raises(ValueError, match=r"sequences\[1\]"):
        MotionModel(n_clusters=1).fit([np.zeros((5, NUM_DOF)), np.zeros((5, 3))])


# -- factory --------------------------------------------------------------

def test_make_dynamics(tmp_path, clustered):
    assert isinstance(make_dynamics("simple"), SimpleModel)
    c = make_dynamics("constrained", sigma=0.2)
    assert isinstance(c, ConstrainedModel) and c.sigma == 0.2
    with pytest.raises(ValueError, match="motion_model_path"):
        make_dynamics("motion")
    with pytest.raises(ValueError, match="unknown model 'kalman'"):
        make_dynamics("kalman")
    path = tmp_path / "m.npz"
    fitted = MotionModel(n_clusters=3, sigma=1.0).fit(clustered[2])
    fitted.save(path)
    # the simple and constrained models take Sigma_global from the training poses (eq. 4.3)
    s = make_dynamics("simple", motion_model_path=path)
    expected = SimpleModel.from_training(clustered[2]).variance
    np.testing.assert_allclose(s.variance, expected)
    np.testing.assert_allclose(make_dynamics("constrained", motion_model_path=path).variance, expected)
    with pytest.raises(ValueError, match="not both"):
        make_dynamics("constrained", motion_model_path=path, variance=np.ones(NUM_DOF))
    m = make_dynamics("motion", motion_model_path=path, sigma=0.5)
    assert isinstance(m, MotionModel) and m.sigma == 0.5
    assert make_dynamics("motion", motion_model_path=path).sigma == 1.0
    with pytest.raises(FileNotFoundError):
        make_dynamics("motion", motion_model_path=tmp_path / "missing.npz")


def test_given_normals_replace_the_draw() -> None:
    x = np.zeros((5, NUM_DOF))
    z = np.random.default_rng(3).standard_normal((5, NUM_DOF))
    simple = SimpleModel(sigma=0.5)
    np.testing.assert_array_equal(simple.propagate(x, np.random.default_rng(0), normals=z), z * simple._std)
    # a drawn block is the same as that block given
    np.testing.assert_array_equal(simple.propagate(x, np.random.default_rng(3)),
                                  simple.propagate(x, np.random.default_rng(99), normals=z))
    with pytest.raises(ValueError, match=r"normals: expected shape \(5, 27\)"):
        ConstrainedModel().propagate(x, np.random.default_rng(0), normals=z[:4])


def test_pinned_dofs_hold_the_fold_and_keep_the_rest_of_the_step() -> None:
    """A hand without the fold joint (seed 4.6): the step is the model's own, written out by
    eq. 4.4 from the same deviates, with the fold at 0; the tracker builds it from the hand."""
    from common.hand import HandShape
    from coordinator.filter.dynamics import PinnedDofs
    from coordinator.track import TrackSettings, tracking_dynamics

    rng = np.random.default_rng(8)
    x = np.tile(_mid_pose(), (6, 1)) + rng.normal(0, 2, (6, NUM_DOF))
    x[:, 20] = 12.0
    z = rng.standard_normal((6, NUM_DOF))
    inner = ConstrainedModel(sigma=0.2)
    pinned = PinnedDofs(inner, [20])
    got = pinned.propagate(x, np.random.default_rng(0), normals=z, out=np.empty_like(x))
    want = np.clip(x + z * np.sqrt(0.2 * DEFAULT_VARIANCE), HARD_LOWER, HARD_UPPER)  # K(x + v), joints
    np.testing.assert_allclose(got[:, :20], want[:, :20])
    np.testing.assert_allclose(got[:, 21:24], x[:, 21:24] + z[:, 21:24] * np.sqrt(0.2 * DEFAULT_VARIANCE[21:24]))
    assert np.all(got[:, 20] == 0.0) and inner.propagate(x, np.random.default_rng(0), normals=z)[:, 20].std() > 0
    assert pinned.sigma == 0.2 and pinned.to_dict()["pinned"] == {"palm_fold": 0.0}
    with pytest.raises(ValueError, match="dofs"):
        PinnedDofs(inner, [27])
    shape = HandShape.default()
    volume = np.array([[-100.0, 100.0]] * 3)
    settings = TrackSettings(model="constrained")
    assert isinstance(tracking_dynamics(settings, volume, shape), ConstrainedModel)
    shape.fold = False
    assert isinstance(tracking_dynamics(settings, volume, shape), PinnedDofs)


@pytest.mark.parametrize("model", [SimpleModel(sigma=0.5), ConstrainedModel(sigma=2.0, position_bounds=[[-5, 5]] * 3)])
def test_noise_scaled_ahead_is_the_noise_propagate_makes(model) -> None:
    """propagate(noise=scale_normals(z)) is propagate(normals=z), bit for bit, in place or not."""
    rng = np.random.default_rng(8)
    x = _mid_pose() + rng.normal(0, 30, (40, NUM_DOF))
    z = rng.standard_normal(x.shape)
    want = model.propagate(x, np.random.default_rng(0), normals=z)
    v = model.scale_normals(z)
    np.testing.assert_array_equal(v, z * model._std)
    np.testing.assert_array_equal(model.propagate(x, np.random.default_rng(0), noise=v), want)
    zz = z.copy()
    assert model.scale_normals(zz, out=zz) is zz
    out = np.empty_like(x)
    assert model.propagate(x, np.random.default_rng(0), noise=zz, out=out) is out
    np.testing.assert_array_equal(out, want)
    with pytest.raises(ValueError, match="either normals or noise"):
        model.propagate(x, np.random.default_rng(0), normals=z, noise=v)
    with pytest.raises(ValueError, match=r"noise: expected shape \(40, 27\)"):
        model.propagate(x, np.random.default_rng(0), noise=v[:4])
    with pytest.raises(ValueError, match=r"normals: expected shape \(N, 27\)"):
        model.scale_normals(z[:, :4])


@pytest.mark.parametrize("n", [1, 2, 5, 256, 257, 300, 513, 700, 1024])
def test_labels_looked_up_ahead_are_the_lookups_of_propagate(clustered, n):
    """cluster_labels of the propagated particles, moved by the resampling's rows, are
    the labels propagate's own lookup finds for the resampled ones: the distances
    behind them are the same to the bit (every row the product's main kernel takes
    is taken alike wherever it sits; the batch's last rows are looked up again)."""
    from coordinator.filter import dynamics as D

    centres, _, _ = clustered
    model = MotionModel(n_clusters=3, random_state=0).fit(clustered[2])
    rng = np.random.default_rng(n)
    # near the boundaries between centres, with rotations to wrap
    src = 0.5 * (centres[rng.integers(0, 3, n)] + centres[rng.integers(0, 3, n)]) + rng.normal(0, 30, (n, NUM_DOF))
    src[:, ROT] = rng.uniform(-250.0, 250.0, (n, 3))
    rows = rng.integers(0, n, n)
    moved = src[rows]
    labels = model.cluster_labels(src)
    got = model.moved_labels(labels, rows, moved)
    work = D._motion_work(n, 3)
    np.testing.assert_array_equal(got, model._nearest_into(moved, work))
    np.testing.assert_array_equal(got, model.predict_cluster(moved))
    # the distances themselves
    norms, ct = model._centre_terms()
    want = norms - 2.0 * (D._cluster_features(moved) @ ct)
    f, d = D._label_work(n, 3)
    model.cluster_labels(src)
    tail = n % 256 + (256 if n % 256 == 1 and n > 1 else 0)
    np.testing.assert_array_equal(d[:n][rows][: n - tail], want[: n - tail])
    # and propagate with them is propagate without
    v = rng.standard_normal((n, NUM_DOF))
    np.testing.assert_array_equal(model.propagate(moved, rng, normals=v, clusters=got),
                                  model.propagate(moved, rng, normals=v))
    with pytest.raises(ValueError, match="clusters: expected"):
        model.propagate(moved, rng, normals=v, clusters=np.full(n, 3))


@pytest.mark.parametrize("n", [1, 2, 5, 256, 257, 258, 300, 513, 700, 1024])
@pytest.mark.parametrize("sigma", [1.0, 0.6])
def test_noise_products_made_ahead_propagate_as_the_products_a_cluster(clustered, n, sigma):
    """propagate with ``noise_products(v)`` moves the particles as propagate without:
    for one cluster and several, clusters of one row and of a block and one row,
    and products stale for another sigma (then not used)."""
    model = MotionModel(n_clusters=3, sigma=sigma, random_state=0).fit(clustered[2])
    rng = np.random.default_rng(n)
    x = rng.normal(0.0, 30.0, (n, NUM_DOF))
    v = rng.standard_normal((n, NUM_DOF))
    products = model.noise_products(v)
    compositions = [np.full(n, 1), rng.integers(0, 3, n), np.where(rng.random(n) < 0.02, 0, 2)]
    if n > 3:
        lone = np.full(n, 1)
        lone[n // 2] = 0  # a cluster of one row; the other has n - 1
        compositions.append(lone)
    for labels in compositions:
        np.testing.assert_array_equal(model.propagate(x, rng, normals=v, clusters=labels, products=products),
                                      model.propagate(x, rng, normals=v, clusters=labels))
    again = model.noise_products(v, into=products)
    assert again is products
    model.sigma = 0.25  # the products are for the old sigma: propagate makes its own
    labels = rng.integers(0, 3, n)
    np.testing.assert_array_equal(model.propagate(x, rng, normals=v, clusters=labels, products=products),
                                  model.propagate(x, rng, normals=v, clusters=labels))
