"""System models p(x_k | x_{k-1}) of the seed (Section 4.3, eq. 4.1-4.11).

Three models, each with ``propagate(particles (N,27) float64, rng, normals=None) -> (N,27)``;
each draws one (N, 27) block of standard normal deviates a call, or takes it as
``normals`` (the filter draws the next block ahead, while the evaluator works).
The simple and constrained models' noise does not depend on the particles:
``scale_normals`` makes it from the block ahead too, and ``propagate(noise=...)``
adds it:

- ``SimpleModel``      eq. 4.1-4.3: x + v, v ~ N(0, sigma * Sigma_global)
- ``ConstrainedModel`` eq. 4.4-4.6: K(x + v), K clamps joints to the hard bounds
- ``MotionModel``      eq. 4.7-4.11: K(x + sqrt(sigma) L_c v), L_c the Cholesky
                       factor of the frame-difference covariance of the k-means
                       cluster nearest to x

K (``apply_hard_constraints``) clamps entries 0-20 to ``HARD_LOWER``/``HARD_UPPER``
of ``common.pose`` (Table 3.1 widened by 20 degrees, docs/architecture.md, "The model"), wraps
the global rotations 21-23 to [-180, 180) and clamps the position 24-26 to the
rig's working volume when one is given.

``MotionModel.save``/``load`` use a plain ``.npz`` (no pickle), versioned by
``MOTION_MODEL_FORMAT_VERSION``.
"""
from __future__ import annotations

import copy
import math
import os
import threading
import zipfile
from typing import Iterable, Protocol, Sequence, runtime_checkable

import numpy as np

from common.file_kinds import describe_npz, wrong_kind
from common.pose import (
    DOF_NAMES,
    HARD_LOWER,
    HARD_UPPER,
    NUM_DOF,
    POS_SLICE,
    ROT_SLICE,
    WRAP_MASK,
    check_poses,
    outside_wrap_range,
    wrap_degrees,
    wrap_in_place,
)

__all__ = [
    "DEFAULT_VARIANCE",
    "MOTION_MODEL_FORMAT_VERSION",
    "MIN_CLUSTER_SAMPLES",
    "Dynamics",
    "apply_hard_constraints",
    "check_position_bounds",
    "SimpleModel",
    "ConstrainedModel",
    "MotionModel",
    "NoiseProducts",
    "PinnedDofs",
    "DYNAMICS_NAMES",
    "make_dynamics",
]

# Sigma_global of eq. 4.3 when no training set is at hand: the spread a
# rock/paper/scissors session shows (world units ~ 1 cm, docs/architecture.md, "The model").
DEFAULT_VARIANCE = np.empty(NUM_DOF, dtype=np.float64)
DEFAULT_VARIANCE[:20] = 25.0**2  # finger joint angles
DEFAULT_VARIANCE[20] = 10.0**2  # palm fold
DEFAULT_VARIANCE[21:24] = 15.0**2  # global rotation
DEFAULT_VARIANCE[24:27] = 3.0**2  # global position
DEFAULT_VARIANCE.setflags(write=False)

MOTION_MODEL_FORMAT_VERSION = 1
MOTION_MODEL_KIND = describe_npz((), "phalanx.motion_model")
# A full 27x27 covariance needs at least 28 samples (ddof = 1) to have full rank.
MIN_CLUSTER_SAMPLES = NUM_DOF + 1

# the columns K clamps (eq. 4.6): every joint angle, not the rotations or the position
_JOINTS = slice(0, ROT_SLICE.start)
assert not WRAP_MASK[_JOINTS].any() and WRAP_MASK[ROT_SLICE].all() and ROT_SLICE.stop == POS_SLICE.start


@runtime_checkable
class Dynamics(Protocol):
    """What the particle filter needs from a system model."""

    def propagate(self, particles: np.ndarray, rng: np.random.Generator,
                  normals: np.ndarray | None = None, out: np.ndarray | None = None) -> np.ndarray: ...


# Rows of one BLAS product of the motion model: OpenBLAS runs a product of
# m n k <= 262144 (here m <= 256 rows of 27 x 27) on the calling thread, where
# a larger one wakes its other threads, which on a loaded 2-core machine costs
# milliseconds against the product's tens of microseconds.  A multiple of every
# kernel's row unroll, so that each row meets the same kernel as in one product
# of all the rows (tests/test_filter_reference.py holds the two equal).
_PRODUCT_ROWS = 256


def _edge_rows(n: int) -> int:
    """How many of n rows (the last ones) ``_product``'s last block takes with
    BLAS's edge kernels: n mod the block, and a whole block more where that
    would leave one row alone (a product of one row would be a vector-matrix one)."""
    tail = n % _PRODUCT_ROWS
    return tail + _PRODUCT_ROWS if tail == 1 and n > 1 else tail


def _output(out: np.ndarray | None, x: np.ndarray) -> np.ndarray:
    """Where a propagate writes: ``out`` (checked) or a new array like ``x``."""
    if out is None:
        return np.empty_like(x)
    if out.shape != x.shape or out.dtype != np.float64 or not out.flags.c_contiguous:
        raise ValueError(f"out: expected a C-contiguous float64 array of shape {x.shape}, "
                         f"got {out.dtype} {out.shape}")
    if np.may_share_memory(out, x):
        raise ValueError("out: must not overlap the particles")
    return out


def _tiled(row: np.ndarray, n: int, cache: dict) -> np.ndarray:
    """``row`` (27,) repeated to (n, 27), kept in ``cache`` for the next call: a
    ufunc between an (n, 27) array and a (27,) row runs an inner loop of 27 a row,
    three to four times slower than between two contiguous (n, 27) arrays."""
    t = cache.get(n)
    if t is None:
        t = np.tile(row, (n, 1))
        t.setflags(write=False)
        cache.clear()
        cache[n] = t
    return t


_MIN, _MAX = np.minimum.reduce, np.maximum.reduce


def _rotations_in_range(x: np.ndarray) -> bool:
    """True when every rotation of x (N, 27) lies in [-180, 180) (False with a NaN):
    a min and a max a column, where the (N, 3) comparisons of ``outside_wrap_range``
    run an inner loop of 3 a row."""
    for j in range(ROT_SLICE.start, ROT_SLICE.stop):
        col = x[:, j]
        if not (_MIN(col) >= -180.0 and _MAX(col) < 180.0):
            return False
    return True


def _standard_normals(n: int, rng: np.random.Generator, normals: np.ndarray | None) -> np.ndarray:
    """The (n, 27) standard normal deviates of one propagate: ``normals`` when given, else drawn."""
    if normals is None:
        return rng.standard_normal((n, NUM_DOF))
    z = np.asarray(normals, dtype=np.float64)
    if z.shape != (n, NUM_DOF):
        raise ValueError(f"normals: expected shape ({n}, {NUM_DOF}), got {z.shape}")
    return z


def _check_particles(particles: np.ndarray) -> np.ndarray:
    p = np.asarray(particles, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != NUM_DOF:
        raise ValueError(f"particles: expected shape (N, {NUM_DOF}), got {p.shape}")
    return p


def _check_rng(rng: np.random.Generator) -> None:
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng: expected numpy.random.Generator, got {type(rng).__name__}")


def _check_sigma(sigma: float) -> float:
    s = float(sigma)
    if not np.isfinite(s) or s < 0:
        raise ValueError(f"sigma: expected a finite value >= 0, got {sigma!r}")
    return s


def check_position_bounds(position_bounds: np.ndarray | Sequence | None) -> np.ndarray:
    """Return the (3, 2) [lower, upper] box of the working volume (unbounded if None)."""
    if position_bounds is None:
        b = np.empty((3, 2), dtype=np.float64)
        b[:, 0] = -np.inf
        b[:, 1] = np.inf
        return b
    b = np.array(position_bounds, dtype=np.float64)
    if b.shape != (3, 2):
        raise ValueError(f"position_bounds: expected shape (3, 2), got {b.shape}")
    if np.any(np.isnan(b)):
        raise ValueError("position_bounds: contains NaN")
    if np.any(b[:, 0] > b[:, 1]):
        raise ValueError(f"position_bounds: lower bound above upper bound in {b.tolist()}")
    return b


def _check_variance(variance: np.ndarray | Sequence | None) -> np.ndarray:
    if variance is None:
        return DEFAULT_VARIANCE.copy()
    v = np.array(variance, dtype=np.float64)
    if v.shape != (NUM_DOF,):
        raise ValueError(f"variance: expected shape ({NUM_DOF},), got {v.shape}")
    if not np.all(np.isfinite(v)) or np.any(v < 0):
        raise ValueError("variance: expected finite values >= 0")
    return v


def apply_hard_constraints(
    poses: np.ndarray, position_bounds: np.ndarray | None = None
) -> np.ndarray:
    """K(x) of eq. 4.5-4.6 for every row of ``poses`` (returns a new array)."""
    x = np.array(poses, dtype=np.float64)
    if x.shape[-1:] != (NUM_DOF,):
        raise ValueError(f"poses: expected shape (..., {NUM_DOF}), got {x.shape}")
    return _constrain_in_place(x, check_position_bounds(position_bounds))


# K's per-column bounds, the position's filled in per call
_CLAMP_LOWER = np.full(NUM_DOF, -np.inf)
_CLAMP_UPPER = np.full(NUM_DOF, np.inf)
_CLAMP_LOWER[_JOINTS], _CLAMP_UPPER[_JOINTS] = HARD_LOWER[_JOINTS], HARD_UPPER[_JOINTS]


def _constrain_in_place(x: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """K applied to x (..., 27) float64 in place; ``bounds`` already checked
    (the filter calls this for every particle of every iteration)."""
    # K_j(x_j) = min(max(x_j, l_j), h_j) for the joints (eq. 4.6) and the
    # position (the working volume), in one pass over the whole array: the
    # rotations' bounds are infinite here
    lower, upper = _CLAMP_LOWER.copy(), _CLAMP_UPPER.copy()
    lower[POS_SLICE], upper[POS_SLICE] = bounds[:, 0], bounds[:, 1]
    np.maximum(x, lower, out=x)
    np.minimum(x, upper, out=x)
    # rotations are periodic: clamping would pin a spinning hand at +-180;
    # only the few a step's noise took outside [-180, 180) are wrapped
    wrap_in_place(x[..., ROT_SLICE])
    return x


class _Constraint:
    """K for one working volume, with its per-column bounds built once (and tiled to
    the particle count) rather than in every propagate.

    ``serves(source)``: whether this was built from ``source`` as it is now (the
    same object with the same values, since an array can change in place).
    """

    def __init__(self, source: np.ndarray | Sequence | None):
        b = check_position_bounds(source)
        self.source = source
        self.snapshot = self._values(source)
        self.lower, self.upper = _CLAMP_LOWER.copy(), _CLAMP_UPPER.copy()
        self.lower[POS_SLICE], self.upper[POS_SLICE] = b[:, 0], b[:, 1]
        self._lower_tiles: dict = {}
        self._upper_tiles: dict = {}

    @staticmethod
    def _values(source):
        if source is None:
            return None
        if isinstance(source, np.ndarray):
            return source.tobytes()
        return copy.deepcopy(source)  # a nested list or tuple, compared with ==

    def serves(self, source) -> bool:
        if source is not self.source:
            return False
        if source is None:
            return True
        if isinstance(source, np.ndarray):
            return source.tobytes() == self.snapshot
        try:
            return bool(source == self.snapshot)
        except (TypeError, ValueError):  # elements that do not compare to one truth value
            return False

    def apply(self, x: np.ndarray) -> np.ndarray:
        """K applied to x (N, 27) float64 in place (as ``_constrain_in_place``)."""
        n = x.shape[0]
        # K_j(x_j) = min(max(x_j, l_j), h_j)                          (eq. 4.6)
        np.maximum(x, _tiled(self.lower, n, self._lower_tiles), out=x)
        np.minimum(x, _tiled(self.upper, n, self._upper_tiles), out=x)
        if not _rotations_in_range(x):
            wrap_in_place(x[:, ROT_SLICE])
        return x


def _constraint_for(model) -> _Constraint:
    """The model's K for its current ``position_bounds`` (rebuilt when they change)."""
    k = model.__dict__.get("_constraint")
    if k is None or not k.serves(model.position_bounds):
        k = model._constraint = _Constraint(model.position_bounds)
    return k


def _bounds_to_dict(b: np.ndarray) -> list[list[float | None]]:
    # JSON has no infinity; None stands for "unbounded"
    return [[None if not np.isfinite(v) else float(v) for v in row] for row in b]


class SimpleModel:
    """Constant-position model, eq. 4.1-4.3: x_k = x_{k-1} + v, v ~ N(0, sigma Sigma_global)."""

    name = "simple"

    def __init__(self, sigma: float = 0.1, variance: np.ndarray | Sequence | None = None):
        self.sigma = _check_sigma(sigma)
        self.variance = _check_variance(variance)
        # Sigma_global is diagonal, so its square root is elementwise
        self._std = np.sqrt(self.sigma * self.variance)
        self._std_tiles: dict = {}

    @classmethod
    def from_training(
        cls,
        poses: np.ndarray | Iterable[np.ndarray],
        sigma: float = 0.1,
        min_variance: float = 1e-6,
        **kwargs,
    ) -> "SimpleModel":
        """Sigma_global = per-DoF variance of training poses (one array or a list of sequences).

        Rotations are measured as wrapped deviations from their circular mean,
        so a hand hovering around +-180 degrees does not look like it spins.
        ``min_variance`` keeps a DoF that never moved in training from being
        frozen for good.
        """
        p = _stack_poses(poses)
        if p.shape[0] < 2:
            raise ValueError(f"poses: need at least 2 training poses, got {p.shape[0]}")
        dev = p - p.mean(axis=0)
        rad = np.deg2rad(p[:, WRAP_MASK])
        circ_mean = np.rad2deg(np.arctan2(np.sin(rad).mean(axis=0), np.cos(rad).mean(axis=0)))
        dev[:, WRAP_MASK] = wrap_degrees(p[:, WRAP_MASK] - circ_mean)
        variance = np.maximum(np.var(dev, axis=0, ddof=1), float(min_variance))
        return cls(sigma=sigma, variance=variance, **kwargs)

    def _noise_into(self, n: int, rng: np.random.Generator, normals: np.ndarray | None,
                    out: np.ndarray) -> np.ndarray:
        # v ~ N(0, sigma * Sigma_global)                       (eq. 4.3)
        return np.multiply(_standard_normals(n, rng, normals), _tiled(self._std, n, self._std_tiles), out=out)

    def scale_normals(self, normals: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """v = sqrt(sigma Sigma_global) z of standard normal deviates z (N, 27) (eq. 4.3),
        into ``out`` (which may be ``normals`` itself): the noise ``propagate(noise=v)``
        adds, made ahead of it (the filter scales each block on the helper thread that
        draws it, while the evaluator works)."""
        z = np.asarray(normals, dtype=np.float64)
        if z.ndim != 2 or z.shape[1] != NUM_DOF:
            raise ValueError(f"normals: expected shape (N, {NUM_DOF}), got {z.shape}")
        return np.multiply(z, _tiled(self._std, z.shape[0], self._std_tiles), out=out)

    def _moved(self, x: np.ndarray, rng: np.random.Generator, normals: np.ndarray | None,
               out: np.ndarray | None, noise: np.ndarray | None) -> np.ndarray:
        """x + v into ``out`` (or a new array), v from ``noise`` or from ``normals``/``rng``."""
        o = _output(out, x)
        if noise is None:
            v = self._noise_into(x.shape[0], rng, normals, o)
            v += x
            return v
        if normals is not None:
            raise ValueError("give either normals or noise, not both")
        v = np.asarray(noise, dtype=np.float64)
        if v.shape != x.shape:
            raise ValueError(f"noise: expected shape {x.shape}, got {v.shape}")
        # the same sum as v += x above (a + b is b + a, bit for bit)
        return np.add(v, x, out=o)

    def propagate(self, particles: np.ndarray, rng: np.random.Generator,
                  normals: np.ndarray | None = None, out: np.ndarray | None = None,
                  noise: np.ndarray | None = None) -> np.ndarray:
        """x_{k-1} (N, 27) -> x_k, into ``out`` when given (not overlapping the particles).

        ``noise``: v itself, as ``scale_normals`` made it, instead of ``normals``.
        """
        x = _check_particles(particles)
        _check_rng(rng)
        # x_k = x_{k-1} + v_{k-1}                               (eq. 4.2)
        return self._moved(x, rng, normals, out, noise)

    def to_dict(self) -> dict:
        return {"name": self.name, "sigma": self.sigma, "variance": self.variance.tolist()}


class ConstrainedModel(SimpleModel):
    """Eq. 4.4-4.6: x_k = K(x_{k-1} + v), the simple model followed by the hard constraints."""

    name = "constrained"

    def __init__(
        self,
        sigma: float = 0.1,
        variance: np.ndarray | Sequence | None = None,
        position_bounds: np.ndarray | Sequence | None = None,
    ):
        super().__init__(sigma=sigma, variance=variance)
        self.position_bounds = check_position_bounds(position_bounds)

    def propagate(self, particles: np.ndarray, rng: np.random.Generator,
                  normals: np.ndarray | None = None, out: np.ndarray | None = None,
                  noise: np.ndarray | None = None) -> np.ndarray:
        x = _check_particles(particles)
        _check_rng(rng)
        # x_k = K(x_{k-1} + v_{k-1})                            (eq. 4.4)
        return _constraint_for(self).apply(self._moved(x, rng, normals, out, noise))

    def to_dict(self) -> dict:
        d = super().to_dict()
        d["position_bounds"] = _bounds_to_dict(self.position_bounds)
        return d


def _stack_poses(poses: np.ndarray | Iterable[np.ndarray]) -> np.ndarray:
    if isinstance(poses, np.ndarray):
        seqs = [poses]
    else:
        seqs = list(poses)
    arrays = []
    for i, s in enumerate(seqs):
        a = check_poses(np.asarray(s, dtype=np.float64), what=f"poses[{i}]")
        arrays.append(a.reshape(-1, NUM_DOF))
    if not arrays:
        raise ValueError("poses: no training poses given")
    return np.concatenate(arrays, axis=0)


def _frame_differences(seq: np.ndarray) -> np.ndarray:
    # p^{f+1} - p^f within one sequence                       (eq. 4.9)
    d = np.diff(seq, axis=0)
    # a rotation going 179 -> -179 moved 2 degrees, not -358
    d[:, WRAP_MASK] = wrap_degrees(d[:, WRAP_MASK])
    return d


def _cluster_features(poses: np.ndarray) -> np.ndarray:
    # Particles carry wrapped rotations (K wraps them), so clustering and the
    # nearest-centre lookup both see rotations in [-180, 180).
    f = np.asarray(poses, dtype=np.float64)
    if outside_wrap_range(f[..., ROT_SLICE]).any():  # ROT_SLICE: WRAP_MASK's entries
        f = f.copy()
        wrap_in_place(f[..., ROT_SLICE])
    return f


def _cholesky_with_ridge(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Cholesky factor of ``cov``, adding the smallest ridge (of a ladder) that makes it PD.

    Returns (covariance actually factored, its lower factor, ridge added).
    """
    cov = 0.5 * (cov + cov.T)
    try:
        return cov, np.linalg.cholesky(cov), 0.0
    except np.linalg.LinAlgError:
        pass
    scale = max(float(np.trace(cov)) / cov.shape[0], 1e-6)
    for exponent in range(-10, 1):
        ridge = scale * 10.0**exponent
        c = cov + ridge * np.eye(cov.shape[0])
        try:
            return c, np.linalg.cholesky(c), ridge
        except np.linalg.LinAlgError:
            continue
    raise ValueError("covariance: could not be made positive definite")  # pragma: no cover


class MotionModel:
    """Cluster-conditioned motion model, eq. 4.7-4.11 (scikit-learn estimator style).

    ``fit`` partitions the training poses by k-means (eq. 4.8) and estimates
    for each cluster the full covariance of the frame-to-frame differences that
    start in it (eq. 4.9).  ``propagate`` looks up the nearest centre of every
    particle and adds ``sqrt(sigma) * L_c v`` with v ~ N(0, I) (eq. 4.10), then
    applies the hard constraints K (eq. 4.11).

    Small clusters: a cluster with fewer than ``MIN_CLUSTER_SAMPLES`` (28)
    differences cannot give a full-rank 27x27 covariance.  Its covariance is
    shrunk toward the pooled covariance of all differences,
    ``S_c = a S_cluster + (1 - a) S_pooled`` with ``a = (n_c - 1) / 27`` (0 for
    n_c <= 1), so it leans on the pooled estimate exactly as much as it lacks
    samples.  Any covariance still not positive definite (e.g. a DoF that never
    moved in training) gets the smallest ridge from a ladder of multiples of
    its mean variance; ``ridges_`` records what was added and
    ``covariances_`` is the matrix actually factored.

    Fitted attributes: ``centers_ (k,27)``, ``covariances_ (k,27,27)``,
    ``cholesky_ (k,27,27)`` lower-triangular, ``counts_ (k,)`` differences per
    cluster, ``shrinkage_ (k,)`` the weight ``a`` used (1 = own estimate),
    ``ridges_ (k,)``.
    """

    name = "motion"

    def __init__(
        self,
        n_clusters: int = 3,
        sigma: float = 1.0,
        random_state: int | None = 0,
        position_bounds: np.ndarray | Sequence | None = None,
    ):
        self.n_clusters = n_clusters
        self.sigma = sigma
        self.random_state = random_state
        self.position_bounds = position_bounds

    # -- fitting ----------------------------------------------------------
    def fit(self, sequences: Sequence[np.ndarray]) -> "MotionModel":
        if isinstance(sequences, np.ndarray):
            raise ValueError(
                "sequences: expected a list of (T_i, 27) pose arrays, got a single array "
                f"of shape {sequences.shape}; wrap it in a list"
            )
        k = int(self.n_clusters)
        if k < 1:
            raise ValueError(f"n_clusters: expected >= 1, got {self.n_clusters!r}")
        _check_sigma(self.sigma)
        check_position_bounds(self.position_bounds)
        seqs = []
        for i, s in enumerate(sequences):
            a = check_poses(np.asarray(s, dtype=np.float64), what=f"sequences[{i}]")
            if a.ndim != 2:
                raise ValueError(f"sequences[{i}]: expected shape (T, {NUM_DOF}), got {a.shape}")
            seqs.append(a)
        if not seqs:
            raise ValueError("sequences: no training sequences given")
        poses = np.concatenate(seqs, axis=0)
        if poses.shape[0] < k:
            raise ValueError(f"sequences: {poses.shape[0]} poses cannot form {k} clusters")

        # c_1..c_k by k-means on all poses                        (eq. 4.8); scikit-learn
        # imported here, not with the module: only fitting needs it (1.4 s a process)
        from sklearn.cluster import KMeans

        km = KMeans(n_clusters=k, n_init=10, random_state=self.random_state)
        km.fit(_cluster_features(poses))
        centers = km.cluster_centers_.astype(np.float64)

        diffs, owners = [], []
        for s in seqs:
            if s.shape[0] < 2:
                continue
            feats = _cluster_features(s[:-1])
            # f in F_i iff argmin_j ||p^f - c_j|| = i                 (eq. 4.8)
            owners.append(_nearest(feats, centers))
            diffs.append(_frame_differences(s))
        if not diffs or sum(d.shape[0] for d in diffs) < 2:
            raise ValueError("sequences: need at least 2 frame-to-frame differences in total")
        diffs_all = np.concatenate(diffs, axis=0)
        owners_all = np.concatenate(owners, axis=0)
        pooled = np.cov(diffs_all, rowvar=False)

        counts = np.bincount(owners_all, minlength=k)
        covs = np.empty((k, NUM_DOF, NUM_DOF))
        chol = np.empty_like(covs)
        shrink = np.empty(k)
        ridges = np.empty(k)
        for c in range(k):
            dc = diffs_all[owners_all == c]
            n_c = dc.shape[0]
            if n_c >= MIN_CLUSTER_SAMPLES:
                a = 1.0
                # Sigma_c = cov{p^{f+1} - p^f : f in F_c}          (eq. 4.9)
                sc = np.cov(dc, rowvar=False)
            else:
                a = max(n_c - 1, 0) / float(NUM_DOF)
                sc = pooled if n_c < 2 else a * np.cov(dc, rowvar=False) + (1.0 - a) * pooled
            covs[c], chol[c], ridges[c] = _cholesky_with_ridge(sc)
            shrink[c] = a

        self.centers_ = centers
        self.covariances_ = covs
        self.cholesky_ = chol
        self.counts_ = counts.astype(np.int64)
        self.shrinkage_ = shrink
        self.ridges_ = ridges
        # Sigma_global of eq. 4.3, so the simple and constrained models can use the
        # same training statistics as the seed does
        self.pose_variance_ = SimpleModel.from_training(seqs).variance.copy()
        return self

    def _check_fitted(self) -> None:
        if not hasattr(self, "cholesky_"):
            raise RuntimeError("MotionModel is not fitted: call fit() or MotionModel.load()")

    # -- tracking ---------------------------------------------------------
    def predict_cluster(self, poses: np.ndarray) -> np.ndarray:
        """Index of the nearest centre for every pose (eq. 4.10's argmin)."""
        self._check_fitted()
        p = np.asarray(poses, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != NUM_DOF:
            raise ValueError(f"poses: expected shape (N, {NUM_DOF}), got {p.shape}")
        return _nearest(_cluster_features(p), self.centers_)

    def _centre_terms(self) -> tuple[np.ndarray, np.ndarray]:
        """(||c_j||^2 (k,), c^T (27, k)) of ``_nearest``, kept while ``centers_`` stays as it is."""
        c = self.centers_
        cached = self.__dict__.get("_centres")
        if cached is None or cached[0] is not c or cached[1] != c.tobytes():
            c64 = np.asarray(c, dtype=np.float64)
            cached = self._centres = (c, c.tobytes(), np.einsum("ij,ij->i", c64, c64)[None, :], c64.T)
        return cached[2], cached[3]

    def _nearest_into(self, x: np.ndarray, work: "_MotionWork") -> np.ndarray:
        """``predict_cluster(x)`` with the centre terms kept and the products in ``work``."""
        f = x if _rotations_in_range(x) else _cluster_features(x)
        return self._argmin(f, work.distances)

    def _argmin(self, f: np.ndarray, d: np.ndarray) -> np.ndarray:
        """argmin_j ||c_j||^2 - 2 f.c_j of every row of the features f, the products
        into d (as many rows), in blocks of ``_PRODUCT_ROWS`` (each on this thread)."""
        norms, centres_t = self._centre_terms()
        # ||c_j||^2 - 2 x.c_j, argmin over j                 (as _nearest)
        _product(f, centres_t, d)
        d *= 2.0
        np.subtract(norms, d, out=d)
        return d.argmin(axis=1)

    def cluster_labels(self, particles: np.ndarray) -> np.ndarray:
        """``predict_cluster`` of every row, with every row's products taken by the
        matrix product's main kernel (the rows padded to whole blocks of
        ``_PRODUCT_ROWS``): each row's label is then the one propagate's own lookup
        finds for it at any place in a batch but the last few, whatever resampling
        does to the rows (``moved_labels``).  The filter takes them on a helper
        thread while the evaluator works: they do not depend on the weights."""
        self._check_fitted()
        x = _check_particles(particles)
        n, k = x.shape[0], self.centers_.shape[0]
        f, d = _label_work(n, k)
        f[:n] = x
        rot = f[:n, ROT_SLICE]
        if not _rotations_in_range(f[:n]):  # the features _cluster_features gives
            wrap_in_place(rot)
        return self._argmin(f, d)[:n]

    def moved_labels(self, labels: np.ndarray, rows: np.ndarray, particles: np.ndarray) -> np.ndarray:
        """The labels propagate's lookup finds for ``particles`` = source[rows] (N, 27),
        given ``labels = cluster_labels(source)``: each row's own, but for the batch's
        last N % 256 rows (257 where that is 1).  One product of N rows takes those
        last rows with its edge kernels, whose sums may round otherwise; they are
        looked up again, in a product of their own, whose edge rows are the same
        rows.  A new array."""
        self._check_fitted()
        x = _check_particles(particles)
        n = x.shape[0]
        c = np.asarray(labels).take(rows)
        if c.shape != (n,):
            raise ValueError(f"rows: expected {n} indices, got shape {c.shape}")
        tail = _edge_rows(n)
        if tail:
            work = _motion_work(n, self.centers_.shape[0])
            end = x[n - tail:]
            f = end if _rotations_in_range(end) else _cluster_features(end)
            c[n - tail:] = self._argmin(f, work.distances[:tail])
        return c

    def _noise_into(self, c: np.ndarray, v: np.ndarray, m: np.ndarray, work: "_MotionWork") -> None:
        """m_i = L_{c_i} v_i for every particle (eq. 4.10 before sqrt(sigma))."""
        chol = self.cholesky_
        k, n = chol.shape[0], c.shape[0]
        if n == 0:
            return
        counts = np.bincount(c, minlength=k)
        first = c[0]
        if counts[first] == n:  # the whole cloud near one centre
            _product(v, chol[first].T, m)
            return
        # the particles grouped by cluster, in their own order within each
        # (a stable sort: the rows of v[c == j], as one product a cluster sees them)
        order = np.argsort(c.astype(np.uint8) if k <= 256 else c, kind="stable")
        # mode "clip": a permutation is in range, and "raise" with ``out`` takes
        # into a temporary array and copies it over
        vs = np.take(v, order, axis=0, out=work.sorted_normals, mode="clip")
        ms = work.sorted_noise
        start = 0
        for j in np.flatnonzero(counts):
            stop = start + int(counts[j])
            # rows v_i L_j^T of the particles nearest c_j          (eq. 4.10)
            _product(vs[start:stop], chol[j].T, ms[start:stop])
            start = stop
        # m[order] = ms, as a take through the inverse permutation: a fancy-index
        # assignment of rows costs twice a take of them
        inverse = work.inverse
        inverse[order] = work.rows
        np.take(ms, inverse, axis=0, out=m, mode="clip")

    def noise_products(self, normals: np.ndarray, into: "NoiseProducts | None" = None) -> "NoiseProducts":
        """sqrt(sigma) v L_j^T for every cluster j of standard normal deviates v (N, 27)
        (eq. 4.10 for every factor), into ``into`` when it is for as many rows and
        clusters: what ``propagate(normals=v, products=...)`` reads its noise from.

        They do not depend on the particles, so the filter makes them on the thread
        that draws v, while the evaluator works.  The rows are padded to whole blocks
        of ``_PRODUCT_ROWS``, so every row meets the product's main kernel, as it
        does in its cluster's product but for that product's last block, which
        ``propagate`` takes again."""
        self._check_fitted()
        z = np.asarray(normals, dtype=np.float64)
        if z.ndim != 2 or z.shape[1] != NUM_DOF:
            raise ValueError(f"normals: expected shape (N, {NUM_DOF}), got {z.shape}")
        chol = self.cholesky_
        sigma = _check_sigma(self.sigma)
        k, n = chol.shape[0], z.shape[0]
        p = into if isinstance(into, NoiseProducts) and into.shape == (k, n) else NoiseProducts(k, n)
        src = z
        if p.padded is not None:  # the padding rows stay zero
            p.padded[:n] = z
            src = p.padded
        for j in range(k):
            _product(src, chol[j].T, p.products[j])
            if sigma != 1.0:  # as propagate scales the assembled noise
                p.products[j] *= math.sqrt(sigma)
        p.normals = z
        p.key = (chol.tobytes(), sigma)
        return p

    def _moved_by_products(self, c: np.ndarray, v: np.ndarray, x: np.ndarray, m: np.ndarray,
                           products: "NoiseProducts", sigma: float) -> None:
        """m = x + sqrt(sigma) L_{c_i} v_i for every row from ``products``, as
        ``_noise_into`` and propagate's scaling and sum make it, bit for bit.

        ``_noise_into`` takes a cluster's rows in blocks of ``_PRODUCT_ROWS``: each
        row of a whole block meets the main kernel, as in ``products``; the rows of
        the last block, which may meet the edge kernels, are taken again in that
        same block."""
        chol = self.cholesky_
        k, n = chol.shape[0], c.shape[0]
        if n == 0:
            return
        counts = np.bincount(c, minlength=k)
        major = int(counts.argmax())
        p = products.products
        # every row as the largest cluster's, then the others' rows and the last
        # blocks put right
        np.add(p[major, :n], x, out=m)
        scale = math.sqrt(sigma) if sigma != 1.0 else None
        order = None
        start = 0
        for j in np.flatnonzero(counts):
            j = int(j)
            count = int(counts[j])
            stop = start + count
            # where _product's edge rows of the cluster's rows start (none: the main kernel for each row)
            last = count - _edge_rows(count)
            if j == major and last == count:
                start = stop
                continue
            if count == n:
                rows = None
            else:
                if order is None:  # the rows grouped by cluster, each in its own order
                    order = np.argsort(c.astype(np.uint8) if k <= 256 else c, kind="stable")
                rows = order[start:stop]
            start = stop
            if j != major and last:
                whole = rows[:last]
                m[whole] = np.add(p[j].take(whole, axis=0), x.take(whole, axis=0))
            if last < count:
                tail = np.arange(last, n) if rows is None else rows[last:]
                t = _product(v.take(tail, axis=0), chol[j].T, np.empty((count - last, NUM_DOF)))
                if scale is not None:
                    t *= scale
                t += x.take(tail, axis=0)
                m[tail] = t

    def propagate(self, particles: np.ndarray, rng: np.random.Generator,
                  normals: np.ndarray | None = None, out: np.ndarray | None = None,
                  clusters: np.ndarray | None = None,
                  products: "NoiseProducts | None" = None) -> np.ndarray:
        """x_{k-1} (N, 27) -> x_k, into ``out`` when given (not overlapping the particles).

        ``clusters``: the particles' nearest centres as ``moved_labels`` gives
        them (the lookup propagate would make), instead of looking them up here.
        ``products``: ``noise_products(normals)`` of these very ``normals``, left
        as they were (ignored when the model's factors or sigma changed since).
        """
        self._check_fitted()
        x = _check_particles(particles)
        _check_rng(rng)
        sigma = _check_sigma(self.sigma)
        k = self.centers_.shape[0]
        work = _motion_work(x.shape[0], k)
        if clusters is None:
            c = self._nearest_into(x, work)
        else:
            c = np.asarray(clusters)
            if c.shape != (x.shape[0],) or c.dtype.kind not in "iu" or \
                    (c.size and not (_MIN(c) >= 0 and _MAX(c) < k)):
                raise ValueError(f"clusters: expected {x.shape[0]} cluster indices in [0, {k}), "
                                 f"got {c.dtype} {c.shape}")
        v = _standard_normals(x.shape[0], rng, normals)
        m = _output(out, x)
        if products is not None and products.fits(v, self.cholesky_, sigma):
            self._moved_by_products(c, v, x, m, products, sigma)
        else:
            # m(x, v) = sqrt(sigma) * L_{argmin_j ||x - c_j||} v           (eq. 4.10),
            # a product a cluster (rows v L_j^T) rather than a factor gathered for
            # every particle (an (N, 27, 27) copy)
            self._noise_into(c, v, m, work)
            if sigma != 1.0:  # x * 1.0 is x, bit for bit
                m *= math.sqrt(sigma)
            m += x
        # x_k = K(x_{k-1} + m(x_{k-1}, v_{k-1}))                        (eq. 4.11)
        return _constraint_for(self).apply(m)

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "n_clusters": int(self.n_clusters),
            "sigma": float(self.sigma),
            "random_state": self.random_state,
            "position_bounds": _bounds_to_dict(check_position_bounds(self.position_bounds)),
        }

    # -- persistence ------------------------------------------------------
    def save(self, path: str | os.PathLike) -> None:
        """Write a plain ``.npz`` (no object arrays) to exactly ``path``."""
        self._check_fitted()
        rs = self.random_state
        if rs is not None and not isinstance(rs, (int, np.integer)):
            rs = None  # a RandomState instance cannot be stored; the fit is kept anyway
        from common.atomic import atomic_write_bytes, npz_bytes

        atomic_write_bytes(path, npz_bytes(dict(
                format_version=np.int64(MOTION_MODEL_FORMAT_VERSION),
                kind=np.str_("phalanx.motion_model"),
                n_clusters=np.int64(self.n_clusters),
                sigma=np.float64(self.sigma),
                random_state=np.int64(-1 if rs is None else rs),
                position_bounds=check_position_bounds(self.position_bounds),
                centers=self.centers_,
                covariances=self.covariances_,
                cholesky=self.cholesky_,
                counts=self.counts_,
                shrinkage=self.shrinkage_,
                ridges=self.ridges_,
                pose_variance=self.pose_variance_,
                dof_names=np.array(DOF_NAMES, dtype=f"<U{max(map(len, DOF_NAMES))}"),
            )))

    @classmethod
    def load(cls, path: str | os.PathLike) -> "MotionModel":
        """Read a file written by ``save``; raise ValueError naming the file and bad field."""
        fields = _read_npz(path)
        other = wrong_kind(fields, MOTION_MODEL_KIND)
        if other is not None:
            raise ValueError(f"{os.fspath(path)}: {other}, not {MOTION_MODEL_KIND}")

        def fail(field: str, why: str):
            raise ValueError(f"{os.fspath(path)}: field {field!r}: {why}")

        def get(field: str) -> np.ndarray:
            if field not in fields:
                fail(field, "missing")
            return fields[field]

        def scalar(field: str, kind: str) -> np.ndarray:
            a = get(field)
            if a.shape != () or a.dtype.kind not in kind:
                fail(field, f"expected a scalar of kind {kind!r}, got dtype {a.dtype} shape {a.shape}")
            return a[()]

        def array(field: str, shape: tuple, kind: str = "f") -> np.ndarray:
            a = get(field)
            if a.shape != shape:
                fail(field, f"expected shape {shape}, got {a.shape}")
            if a.dtype.kind not in kind:
                fail(field, f"expected dtype kind {kind!r}, got {a.dtype}")
            return a

        kind = get("kind")
        if kind.dtype.kind != "U" or kind.shape != () or str(kind) != "phalanx.motion_model":
            fail("kind", f"expected 'phalanx.motion_model', got {kind!r}")
        version = int(scalar("format_version", "iu"))
        if version != MOTION_MODEL_FORMAT_VERSION:
            fail("format_version", f"unsupported version {version} (expected {MOTION_MODEL_FORMAT_VERSION})")
        k = int(scalar("n_clusters", "iu"))
        if k < 1:
            fail("n_clusters", f"expected >= 1, got {k}")
        sigma = float(scalar("sigma", "f"))
        if not np.isfinite(sigma) or sigma < 0:
            fail("sigma", f"expected a finite value >= 0, got {sigma}")
        rs = int(scalar("random_state", "iu"))
        bounds = array("position_bounds", (3, 2))
        if np.any(np.isnan(bounds)) or np.any(bounds[:, 0] > bounds[:, 1]):
            fail("position_bounds", "NaN or lower bound above upper bound")
        names = array("dof_names", (NUM_DOF,), "U")
        if tuple(names.tolist()) != DOF_NAMES:
            fail("dof_names", "do not match common.pose.DOF_NAMES (pose layout changed?)")
        centers = array("centers", (k, NUM_DOF))
        covs = array("covariances", (k, NUM_DOF, NUM_DOF))
        chol = array("cholesky", (k, NUM_DOF, NUM_DOF))
        counts = array("counts", (k,), "iu")
        shrink = array("shrinkage", (k,))
        ridges = array("ridges", (k,))
        pose_var = array("pose_variance", (NUM_DOF,))
        if np.any(pose_var <= 0):
            fail("pose_variance", "variances must be positive")
        for name, a in (("centers", centers), ("covariances", covs), ("cholesky", chol),
                        ("shrinkage", shrink), ("ridges", ridges), ("pose_variance", pose_var)):
            if not np.all(np.isfinite(a)):
                fail(name, "contains non-finite values")
        if np.any(np.triu(chol, k=1) != 0) or np.any(np.diagonal(chol, axis1=1, axis2=2) <= 0):
            fail("cholesky", "not lower-triangular with a positive diagonal")
        recon = chol @ np.swapaxes(chol, 1, 2)
        if not np.allclose(recon, covs, rtol=1e-6, atol=1e-9 * max(1.0, float(np.abs(covs).max()))):
            fail("cholesky", "L L^T does not reproduce 'covariances'")

        model = cls(
            n_clusters=k,
            sigma=sigma,
            random_state=None if rs == -1 else rs,
            position_bounds=None if np.all(np.isinf(bounds)) else bounds,
        )
        model.centers_ = centers.astype(np.float64)
        model.covariances_ = covs.astype(np.float64)
        model.cholesky_ = chol.astype(np.float64)
        model.counts_ = counts.astype(np.int64)
        model.shrinkage_ = shrink.astype(np.float64)
        model.ridges_ = ridges.astype(np.float64)
        model.pose_variance_ = pose_var.astype(np.float64)
        return model


class NoiseProducts:
    """``MotionModel.noise_products`` of one block of deviates: ``products[j]`` the
    block's rows times sqrt(sigma) L_j^T, padded to whole blocks of ``_PRODUCT_ROWS``."""

    def __init__(self, k: int, n: int):
        self.shape = (k, n)
        rows = -(-n // _PRODUCT_ROWS) * _PRODUCT_ROWS
        self.padded = np.zeros((rows, NUM_DOF)) if rows != n else None
        self.products = np.empty((k, rows, NUM_DOF))
        self.normals: np.ndarray | None = None  # the block they were made of
        self.key: tuple | None = None  # the factors and sigma they were made with

    def fits(self, normals: np.ndarray, cholesky: np.ndarray, sigma: float) -> bool:
        """Whether these are the products of ``normals`` with these factors and sigma."""
        return (normals is self.normals and self.shape == (cholesky.shape[0], normals.shape[0])
                and self.key == (cholesky.tobytes(), sigma))


class _MotionWork:
    """One thread's scratch arrays of ``MotionModel.propagate`` for n particles, k clusters."""

    def __init__(self, n: int, k: int):
        self.key = (n, k)
        self.distances = np.empty((n, k))
        self.sorted_normals = np.empty((n, NUM_DOF))
        self.sorted_noise = np.empty((n, NUM_DOF))
        self.inverse = np.empty(n, dtype=np.intp)  # the inverse of the cluster sort's order
        self.rows = np.arange(n, dtype=np.intp)


_WORK = threading.local()


def _motion_work(n: int, k: int) -> _MotionWork:
    w = getattr(_WORK, "motion", None)
    if w is None or w.key != (n, k):
        w = _WORK.motion = _MotionWork(n, k)
    return w


def _label_work(n: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """This thread's (features, distances) of ``cluster_labels``: n rows padded
    to whole blocks of ``_PRODUCT_ROWS`` (the padding rows zero)."""
    w = getattr(_WORK, "labels", None)
    if w is None or w[0] != (n, k):
        rows = -(-n // _PRODUCT_ROWS) * _PRODUCT_ROWS
        w = _WORK.labels = ((n, k), np.zeros((rows, NUM_DOF)), np.empty((rows, k)))
    return w[1], w[2]


def _product(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> np.ndarray:
    """out = a @ b, in blocks of ``_PRODUCT_ROWS`` rows (each on the calling thread).

    A block of one row would be a vector-matrix product (NumPy calls gemv, whose
    sums run in another order), so a last row left alone joins the block before.
    """
    m = a.shape[0]
    s = 0
    while s < m:
        e = s + _PRODUCT_ROWS
        if e >= m - 1:
            e = m
        np.matmul(a[s:e], b, out=out[s:e])
        s = e
    return out


def _nearest(features: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """argmin_j ||x - c_j||^2 for every row, as argmin_j ||c_j||^2 - 2 x.c_j
    (||x||^2 is the same for every j): one matrix product, a tenth of the
    time of an (N, k, 27) array of differences at the filter's 1024 x 3; poses
    are within a few thousand units of the origin, where the expansion loses
    nothing an argmin sees."""
    f = np.asarray(features, dtype=np.float64)
    c = np.asarray(centers, dtype=np.float64)
    return np.argmin(np.einsum("ij,ij->i", c, c)[None, :] - 2.0 * (f @ c.T), axis=1)


def _read_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {name: z[name] for name in z.files}
    except FileNotFoundError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as exc:
        # ValueError here is also what allow_pickle=False raises on object arrays
        raise ValueError(f"{os.fspath(path)}: not a readable .npz file ({exc})") from exc


class PinnedDofs:
    """A system model with some pose values held fixed: ``inner``'s step, then
    those columns set to ``values``.  A hand without the palm-fold joint (seed
    4.6) is tracked as ``PinnedDofs(model, [PALM_FOLD])``: the fold is no longer part of
    the search.  The noise is drawn as ``inner`` draws it (its deviates for the
    pinned columns are dropped), so a run shares its random numbers with the
    same run of ``inner``."""

    def __init__(self, inner, dofs: Sequence[int], values: Sequence[float] | float = 0.0):
        idx = np.asarray(dofs, dtype=np.intp)
        if idx.ndim != 1 or not idx.size or np.any((idx < 0) | (idx >= NUM_DOF)) or len(set(idx.tolist())) != idx.size:
            raise ValueError(f"dofs: expected distinct pose indices in [0, {NUM_DOF}), got {list(dofs)!r}")
        v = np.broadcast_to(np.asarray(values, dtype=np.float64), idx.shape).copy()
        if not np.all(np.isfinite(v)):
            raise ValueError("values: expected finite numbers")
        self.inner, self.dofs, self.values = inner, idx, v
        self.name = getattr(inner, "name", "model")

    def __getattr__(self, attr):  # sigma, position_bounds, ... are the inner model's
        if attr == "inner":
            raise AttributeError(attr)
        return getattr(self.inner, attr)

    def propagate(self, particles: np.ndarray, rng: np.random.Generator,
                  normals: np.ndarray | None = None, out: np.ndarray | None = None) -> np.ndarray:
        kw = {}
        if normals is not None:
            kw["normals"] = normals
        if out is not None:
            kw["out"] = out
        x = self.inner.propagate(particles, rng, **kw)
        x[:, self.dofs] = self.values
        return x

    def to_dict(self) -> dict:
        d = dict(self.inner.to_dict())
        d["pinned"] = {DOF_NAMES[i]: float(v) for i, v in zip(self.dofs, self.values)}
        return d


DYNAMICS_NAMES = ("simple", "constrained", "motion")
_DEFAULT_SIGMA = {"simple": 0.1, "constrained": 0.1, "motion": 1.0}


def make_dynamics(
    name: str,
    sigma: float | None = None,
    motion_model_path: str | os.PathLike | None = None,
    variance: np.ndarray | Sequence | None = None,
    position_bounds: np.ndarray | Sequence | None = None,
) -> SimpleModel | ConstrainedModel | MotionModel:
    """Build a system model by name.

    ``sigma`` defaults to the seed's values (0.1 for simple/constrained,
    Figures 4.4/4.6; 1.0 for the motion model, Table 4.2); for the motion model
    a given ``sigma`` or ``position_bounds`` overrides what the file holds.
    """
    if name not in DYNAMICS_NAMES:
        raise ValueError(f"dynamics: unknown model {name!r}; expected one of {', '.join(DYNAMICS_NAMES)}")
    if name == "motion":
        if motion_model_path is None:
            raise ValueError(
                "dynamics 'motion' needs a trained motion model file (motion_model_path); "
                "train one with `phalanx train motion`"
            )
        if variance is not None:
            raise ValueError("variance: not used by the motion model (its covariances come from the file)")
        model = MotionModel.load(motion_model_path)
        if sigma is not None:
            model.sigma = _check_sigma(sigma)
        if position_bounds is not None:
            model.position_bounds = check_position_bounds(position_bounds)
        return model
    if motion_model_path is not None:
        # the simple and constrained models take Sigma_global, the training poses'
        # variance (eq. 4.3), from a motion model file when one is given
        if variance is not None:
            raise ValueError("variance: give either a variance or a motion model file, not both")
        variance = MotionModel.load(motion_model_path).pose_variance_
    s = _DEFAULT_SIGMA[name] if sigma is None else sigma
    if name == "simple":
        if position_bounds is not None:
            raise ValueError("position_bounds: the simple model applies no constraints; use 'constrained'")
        return SimpleModel(sigma=s, variance=variance)
    return ConstrainedModel(sigma=s, variance=variance, position_bounds=position_bounds)
