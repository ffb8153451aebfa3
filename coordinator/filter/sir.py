"""The SIR particle filter of the seed's Algorithm 3 (Section 2.5), as pure state.

Rendering and chamfer distances come from an ``Evaluator`` (in-process or over
the network: docs/architecture.md, "The Evaluator interface"); the filter
itself owns only the particles, the random generator and the arithmetic, so
one seed reproduces a run exactly.

Per frame: ``set_frame`` once, then ``repeat`` times
propagate (dynamics) -> evaluate d[c, i] -> weights (eq. 2.11) -> resample
(Algorithm 2). The estimate is the weighted mean of the last iteration's
particles, taken before they are resampled.

The system noise of the next propagate does not depend on this iteration's
weights, so its standard normal deviates are drawn on a helper thread while
the evaluator works (NumPy releases the GIL while it fills them); a model
whose noise does not depend on the particles either (``scale_normals``: the
simple and constrained models) has them scaled there too. They come
from their own stream, seeded from the filter's generator when the filter is
made, so a seed still reproduces a run exactly, whatever the threads do.  In
the same way the sines and cosines of the estimate (``weighted_mean_pose``'s
circular means, the most costly part of a frame's arithmetic) are taken on two
helper threads while the last iteration's particles are evaluated: they do not
depend on the weights.  The sines' helper wraps the angles and takes their
radians once and hands them to the cosines'.  The next frame's first noise
block is drawn with the last iteration's, during the evaluation before the
last, so that the last evaluation's wait is the trigonometry's alone.

The multinomial resampler's uniform draws are made just before each evaluation
rather than after it (nothing draws from the filter's generator between the
two, so the stream is the same; a step that fails puts the generator back) and
sorted on a helper thread while the evaluator works: a binary search costs a
third as much for sorted keys as for random ones.  A model whose noise is a
product a cluster of the deviates (``noise_products``: the motion model) has
each block's products with every cluster's factor made on the noise helper
too, and its propagate picks each particle's row of them.

The arrays of an iteration (particles before and after propagate, distances,
weights, the resampler's) are made once per particle count and reused; only
the float32 poses handed to the evaluator are new each iteration (it may keep
them: a remote evaluator sends them zero-copy).
"""
from __future__ import annotations

import dataclasses
import inspect
import math
import queue
import threading
import time
import weakref
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

from common.pose import ANGLE_MASK, NUM_DOF, WRAP_MASK, wrap_degrees, wrap_in_place
from coordinator.filter.dynamics import Dynamics
from coordinator.filter.resampling import (
    RESAMPLERS,
    ResampleWork,
    effective_sample_size,
    multinomial_resample,
    sort_draws,
)

__all__ = [
    "Evaluator",
    "FilterSettings",
    "FrameResult",
    "ParticleFilter",
    "compute_weights",
    "weighted_mean_pose",
]


@runtime_checkable
class Evaluator(Protocol):
    """Where candidate poses get rendered and compared (one distance per camera and pose)."""

    def set_frame(self, frame: int, silhouettes: Any) -> None: ...

    def evaluate(self, poses: np.ndarray) -> np.ndarray:
        """poses (N, 27) float32 -> distances (C, N), C = number of cameras."""
        ...


@dataclass(slots=True)
class FilterSettings:
    """Algorithm 3's parameters: state_size (particles), repeat, gamma (eq. 2.11)."""

    particles: int = 256
    repeat: int = 5
    gamma: float = 0.5
    resampling: str = "multinomial"

    def __post_init__(self) -> None:
        for name in ("particles", "repeat"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name}: expected an integer >= 1, got {v!r}")
            setattr(self, name, int(v))
        g = self.gamma
        if isinstance(g, bool) or not isinstance(g, (int, float, np.integer, np.floating)):
            raise ValueError(f"gamma: expected a positive number, got {g!r}")
        if not math.isfinite(float(g)) or float(g) <= 0:
            raise ValueError(f"gamma: expected a finite value > 0, got {g!r}")
        self.gamma = float(g)
        if self.resampling not in RESAMPLERS:
            raise ValueError(
                f"resampling: expected one of {', '.join(RESAMPLERS)}, got {self.resampling!r}"
            )

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "FilterSettings":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"filter settings: unknown field(s) {', '.join(unknown)}; expected {sorted(known)}")
        return cls(**dict(d))


def _finite_or_none(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


@dataclass(slots=True)
class FrameResult:
    """What one frame of Algorithm 3 produced.

    ``camera_mean_distance[c]`` is the mean over the last iteration's particles
    of their finite distances in camera c (NaN if none was finite).
    ``min_summed_distance[r]`` is the smallest summed distance of iteration r
    (inf if none was finite).  ``uniform_iterations`` lists the iterations in
    which every summed distance was non-finite, so the weights stayed uniform.
    """

    frame: int
    estimate: np.ndarray
    ess: float
    camera_mean_distance: np.ndarray
    min_summed_distance: np.ndarray
    comparisons: int
    cameras_used: tuple[int, ...]
    uniform_iterations: tuple[int, ...] = field(default_factory=tuple)

    def to_dict(self) -> dict:
        return {
            "frame": int(self.frame),
            "estimate": [float(v) for v in self.estimate],
            "ess": float(self.ess),
            "camera_mean_distance": [_finite_or_none(float(v)) for v in self.camera_mean_distance],
            "min_summed_distance": [_finite_or_none(float(v)) for v in self.min_summed_distance],
            "comparisons": int(self.comparisons),
            "cameras_used": [int(c) for c in self.cameras_used],
            "uniform_iterations": [int(r) for r in self.uniform_iterations],
        }


def compute_weights(
    distances: np.ndarray, gamma: float, cameras_mask: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, bool]:
    """Normalised weights of eq. 2.11 from distances (C, N).

    Returns (weights (N,), summed distances (N,), all_nonfinite).  A particle
    whose summed distance is not finite gets weight 0; if none is finite the
    weights are uniform and ``all_nonfinite`` is True.
    """
    d = np.asarray(distances, dtype=np.float64)
    if d.ndim != 2 or d.shape[0] < 1 or d.shape[1] < 1:
        raise ValueError(f"distances: expected shape (C, N) with C, N >= 1, got {d.shape}")
    if cameras_mask is not None:
        m = np.asarray(cameras_mask, dtype=bool)
        if m.shape != (d.shape[0],):
            raise ValueError(f"cameras_mask: expected shape ({d.shape[0]},), got {m.shape}")
        if not m.any():
            raise ValueError("cameras_mask: selects no camera")
        d = d[m]
    # s_i = sum_c d_{c,i}                                           (eq. 2.11)
    with np.errstate(invalid="ignore", over="ignore"):
        summed = d.sum(axis=0)
    finite = np.isfinite(summed)
    n = summed.shape[0]
    if not finite.any():
        return np.full(n, 1.0 / n), summed, True
    # w_i = exp(-gamma s_i) / sum_j exp(-gamma s_j); shifting by min_j s_j
    # cancels in the ratio and keeps the best particle at exp(0) = 1, so large
    # chamfer sums cannot underflow every weight to 0   (Algorithm 3, lines 16-19)
    s_min = summed[finite].min()
    w = np.zeros(n)
    w[finite] = np.exp(-gamma * (summed[finite] - s_min))
    w /= w.sum()
    return w, summed, False


def weighted_mean_pose(particles: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Weighted mean pose with circular means for the angles (docs/architecture.md, "The model").

    Every angle entry is averaged as atan2(sum w sin, sum w cos), so 179 and
    -179 average to 180, not 0.  The wrapping rotations are returned in
    [-180, 180).  Joint angles are not periodic in the model (a finger at 110
    degrees is not at -250), so their circular mean is moved by a multiple of
    360 to the branch nearest the linear mean of the values wrapped to
    [-180, 180).  Positions get the plain weighted mean.
    """
    p = np.asarray(particles, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != NUM_DOF:
        raise ValueError(f"particles: expected shape (N, {NUM_DOF}), got {p.shape}")
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (p.shape[0],):
        raise ValueError(f"weights: expected shape ({p.shape[0]},), got {w.shape}")
    return _weighted_mean_of_terms(p, w, _angle_terms(p))


def _angle_terms(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The weight-free part of ``weighted_mean_pose``: the angles wrapped to
    [-180, 180) and their sines and cosines, (N, 24) each."""
    angles, rad = _angles(p)
    return angles, np.sin(rad), np.cos(rad)


def _angles(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    angles = wrap_in_place(p[:, ANGLE_MASK])  # a copy (boolean index), in [-180, 180)
    return angles, np.deg2rad(angles)


# ANGLE_MASK's columns, a leading run of them: a slice copies them faster than the mask
_ANGLES = int(ANGLE_MASK.sum())
_ANGLES_LEAD = bool(ANGLE_MASK[:_ANGLES].all())


class _Trig:
    """The estimate's angle terms of n particles, made on two helper threads into
    arrays reused from frame to frame: the angles wrapped to [-180, 180) and their
    radians (once, by the sines' helper, which hands the radians to the cosines'),
    their sines and their cosines, (n, 24) each, laid out as the boolean index
    ``p[:, ANGLE_MASK]`` lays out its copy (column-major, in NumPy 2): the
    estimate's products with them then run the same BLAS kernel, which sums in
    the same order."""

    def __init__(self, n: int):
        self.n = n
        like = np.empty((n, NUM_DOF))[:, ANGLE_MASK]
        self.angles, self.rad, self.sin, self.cos = (np.empty_like(like) for _ in range(4))
        self.handoff: queue.SimpleQueue = queue.SimpleQueue()
        self.round = 0  # which submission a handed-over array belongs to

    def submit(self, p: np.ndarray, sines: "_Helper", cosines: "_Helper") -> None:
        self.round += 1
        sines.submit(_sines, p, self, self.round)
        cosines.submit(_cosines, self, self.round)


def _sines(p: np.ndarray, t: _Trig, token: int) -> tuple[np.ndarray, np.ndarray]:
    """(angles, sines) of ``_angle_terms(p)``, the same values, into ``t``; hands the
    radians to ``_cosines`` (or None, when they could not be had)."""
    rad = None
    try:
        angles = t.angles
        if _ANGLES_LEAD:
            np.copyto(angles, p[:, :_ANGLES])
        else:
            angles[...] = p[:, ANGLE_MASK]
        # in range already (the constrained models wrap the rotations and clamp
        # the joints): two reductions, not wrap_in_place's comparisons an entry;
        # a NaN fails both and takes wrap_in_place, which leaves it
        if not (np.minimum.reduce(angles, axis=None) >= -180.0 and np.maximum.reduce(angles, axis=None) < 180.0):
            wrap_in_place(angles)
        rad = np.deg2rad(angles, out=t.rad)
    finally:
        t.handoff.put((token, rad))
    return angles, np.sin(rad, out=t.sin)


def _cosines(t: _Trig, token: int) -> np.ndarray:
    """The cosines of the radians ``_sines`` hands over for the same ``token``, into ``t``
    (what an earlier submission left, after a step that failed, is passed over)."""
    while True:
        got, rad = t.handoff.get()
        if got == token:
            break
    if rad is None:
        raise RuntimeError("the estimate's angles could not be taken (see the sines' error)")
    return np.cos(rad, out=t.cos)


# which of the angle entries are periodic (the global rotations)
_WRAP_SEL = WRAP_MASK[ANGLE_MASK]


def _weighted_mean_of_terms(p: np.ndarray, w: np.ndarray,
                            terms: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
    total = np.add.reduce(w)  # w.sum() without its Python wrapper
    # non-negative (a NaN fails the comparison) with a positive sum: a minimum and
    # the sum; the elementwise check only where the sum is not finite
    if not (w.shape[0] and np.minimum.reduce(w) >= 0.0 and total > 0
            and (math.isfinite(total) or np.isfinite(w).all())):
        raise ValueError("weights: expected finite, non-negative values with a positive sum")
    w = w / total
    angles, sin, cos = terms

    # linear mean: x_bar = sum_i w_i x_i
    mean = w @ p
    # theta_bar = atan2(sum_i w_i sin theta_i, sum_i w_i cos theta_i)
    circ = np.rad2deg(np.arctan2(w @ sin, w @ cos))
    lin_wrapped = w @ angles
    # theta_bar + 360 round((lin - theta_bar) / 360): the branch nearest lin
    unwrapped = circ + 360.0 * np.rint((lin_wrapped - circ) / 360.0)
    circ = np.where(_WRAP_SEL, wrap_degrees(circ), unwrapped)
    if _ANGLES_LEAD:
        mean[:_ANGLES] = circ
    else:
        mean[ANGLE_MASK] = circ
    return mean


class _Buffers:
    """The arrays a frame's iterations write into, made once for n particles.

    The last iteration's particles and weights are kept by swapping buffers, not
    copying: the propagated buffer becomes ``last_particles`` and the old one the
    next propagate's target (a copy of 221 kB costs as much as an iteration's
    weights).
    """

    def __init__(self, n: int):
        self.n = n
        self.propagated = np.empty((n, NUM_DOF))  # x_k after the system model
        self.resampled = np.empty((n, NUM_DOF))  # x_k after resampling: the next propagate's input
        self.spare_particles = np.empty((n, NUM_DOF))
        self.summed = np.empty(n)
        self.weights = np.empty(n)
        self.spare_weights = np.empty(n)
        self.resample = ResampleWork(n)
        self.trig = _Trig(n)
        self.distances: np.ndarray | None = None  # (C, n) float64, made at the first evaluation

    def keep_last(self, x: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(particles, weights) of the last iteration, kept until the next frame's last."""
        if x is self.propagated:
            self.propagated, self.spare_particles = self.spare_particles, x
        else:
            x = x.copy()
        if w is self.weights:
            self.weights, self.spare_weights = self.spare_weights, w
        else:
            w = w.copy()
        return x, w


class _Helper:
    """One thread that runs ``fn(*args)`` jobs in order, handing results back through
    C-level queues (lighter on the tracking thread than an executor's futures).
    It ends with ``close`` or when its owner is collected."""

    def __init__(self, name: str):
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._results: queue.SimpleQueue = queue.SimpleQueue()
        self.pending = 0
        self._thread = threading.Thread(target=_serve, args=(self._jobs, self._results), name=name, daemon=True)
        self._thread.start()

    def submit(self, fn: Callable, *args) -> None:
        self.pending += 1
        self._jobs.put((fn, args))

    def result(self):
        """The oldest pending job's result (its exception raised here)."""
        self.pending -= 1
        ok, value = self._results.get()
        if not ok:
            raise value
        return value

    def drain(self) -> None:
        """Forget the results of the jobs still pending (after a step that failed)."""
        while self.pending:
            self.pending -= 1
            self._results.get()

    def close(self) -> None:
        self._jobs.put(None)
        self._thread.join()


def _serve(jobs: queue.SimpleQueue, results: queue.SimpleQueue) -> None:
    while (job := jobs.get()) is not None:
        fn, args = job
        try:
            results.put((True, fn(*args)))
        except BaseException as e:  # handed to the tracking thread, raised there
            results.put((False, e))
        del job, fn, args


def _takes(fn: Callable, name: str) -> bool:
    try:
        return name in inspect.signature(fn).parameters
    except (TypeError, ValueError):  # a callable without a signature to read
        return False


class ParticleFilter:
    """Algorithm 3: SIR with ``repeat`` iterations per frame and resampling after each."""

    def __init__(
        self,
        settings: FilterSettings,
        dynamics: Dynamics,
        evaluator: Evaluator,
        rng: np.random.Generator,
    ):
        if not isinstance(settings, FilterSettings):
            raise TypeError(f"settings: expected FilterSettings, got {type(settings).__name__}")
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng: expected numpy.random.Generator, got {type(rng).__name__}")
        self.settings = settings
        self.dynamics = dynamics
        self.evaluator = evaluator
        self.rng = rng
        self._resample = RESAMPLERS[settings.resampling]
        self._particles: np.ndarray | None = None
        self._last_particles: np.ndarray | None = None
        self._last_weights: np.ndarray | None = None
        # the system noise's own stream (drawn ahead, see the module's docstring);
        # a model without ``normals`` draws from ``rng`` inside propagate instead
        self._takes_normals = _takes(dynamics.propagate, "normals")
        self._takes_out = _takes(dynamics.propagate, "out")
        # a model whose noise does not depend on the particles scales each block
        # where it is drawn, and propagate adds it as it is
        self._scales = (self._takes_normals and _takes(dynamics.propagate, "noise")
                        and callable(getattr(dynamics, "scale_normals", None)))
        self._noise_kw = "noise" if self._scales else "normals"
        # a model whose noise is a product a cluster of the deviates (the motion
        # model) has each block's products with every cluster's factor made where
        # the block is drawn, and propagate picks each particle's
        self._products = (self._takes_normals and not self._scales and _takes(dynamics.propagate, "products")
                          and callable(getattr(dynamics, "noise_products", None)))
        # a model that looks up a label a particle (the motion model's nearest
        # centre) has the propagated particles' looked up on a helper thread while
        # they are evaluated, and the resampled ones' taken from them
        self._labels_ahead = (_takes(dynamics.propagate, "clusters")
                              and callable(getattr(dynamics, "cluster_labels", None))
                              and callable(getattr(dynamics, "moved_labels", None)))
        self._labels: np.ndarray | None = None  # self._particles' labels, when known
        # the multinomial resampler's uniform draws are made before each evaluation
        # rather than after it (nothing draws from ``rng`` between the two, so the
        # stream is the same) and sorted on a helper thread while it runs
        self._draws_ahead = self._resample is multinomial_resample
        self._noise_rng = np.random.default_rng(rng.integers(0, 2**63)) if self._takes_normals else None
        self._helpers: dict[str, _Helper] = {}
        self._buffers: _Buffers | None = None
        self._free_blocks: list[np.ndarray] = []  # noise blocks propagate is done with
        self._free_products: list = []  # and their products, for the model that makes them
        # seconds of the filter's own arithmetic on the tracking thread (propagate,
        # weights, resample; the estimate), for benchmarks
        self.arithmetic_seconds = 0.0

    @property
    def initialized(self) -> bool:
        return self._particles is not None

    @property
    def particles(self) -> np.ndarray:
        """Current (resampled, equally weighted) particles, a copy (N, 27)."""
        if self._particles is None:
            raise RuntimeError("ParticleFilter: call initialize() first")
        return self._particles.copy()

    @property
    def last_weights(self) -> np.ndarray | None:
        """Weights of the last iteration, before resampling (None before the first step)."""
        return None if self._last_weights is None else self._last_weights.copy()

    @property
    def last_particles(self) -> np.ndarray | None:
        """The particles ``last_weights`` belong to."""
        return None if self._last_particles is None else self._last_particles.copy()

    def _block(self) -> np.ndarray:
        """An array for the next block: one propagate is done with, or a new one (at
        most two blocks are ahead and one in use, so three are ever made)."""
        if self._free_blocks:
            return self._free_blocks.pop()
        return np.empty((self.settings.particles, NUM_DOF))

    def _draw_normals(self, out: np.ndarray | None = None, products=None):
        """A block of deviates (or the noise made of them), with its products for a
        model that makes them: (block, products)."""
        # filling ``out`` draws what standard_normal((N, 27)) would
        z = self._noise_rng.standard_normal(out=self._block() if out is None else out)
        if self._scales:  # the model's noise v, made here rather than in propagate
            self.dynamics.scale_normals(z, out=z)
        if self._products:
            if products is None and self._free_products:
                products = self._free_products.pop()
            return z, self.dynamics.noise_products(z, into=products)
        return z

    def _helper(self, name: str) -> _Helper:
        h = self._helpers.get(name)
        if h is None:
            h = self._helpers[name] = _Helper(f"phalanx-{name}")
            weakref.finalize(self, h._jobs.put, None)
        return h

    def _take_normals(self) -> np.ndarray | None:
        """This propagate's deviates (or the noise made of them, for a model that
        scales them): the block drawn ahead, or drawn now."""
        if not self._takes_normals:
            return None
        h = self._helpers.get("noise")
        return h.result() if h is not None and h.pending else self._draw_normals()

    def _draw_ahead(self, blocks: int = 1) -> None:
        """Start the next ``blocks`` blocks on the helper thread (called as the evaluator
        starts: the helper then works while this thread waits, not beside its arithmetic)."""
        if self._takes_normals:
            h = self._helper("noise")
            # never more than two ahead (after a step that failed, some may be)
            for _ in range(min(blocks, 2 - h.pending)):
                h.submit(self._draw_normals, self._block(),
                         self._free_products.pop() if self._free_products else None)

    def close(self) -> None:
        """Stop the helper threads (they also end with the filter)."""
        helpers, self._helpers = self._helpers, {}
        for h in helpers.values():
            h.close()

    def initialize(self, pose0: np.ndarray, spread: np.ndarray | None = None) -> None:
        """Algorithm 3, lines 1-4: x^i <- x_0 for every particle; with ``spread``
        (27,) standard deviations, x_0 plus Gaussian noise of those (from the
        filter's generator), x_0 itself kept as the first particle."""
        x0 = np.asarray(pose0, dtype=np.float64)
        if x0.shape != (NUM_DOF,):
            raise ValueError(f"pose0: expected shape ({NUM_DOF},), got {x0.shape}")
        if not np.all(np.isfinite(x0)):
            raise ValueError("pose0: contains non-finite values")
        self._particles = np.tile(x0, (self.settings.particles, 1))
        if spread is not None:
            s = np.asarray(spread, dtype=np.float64)
            if s.shape != (NUM_DOF,) or not np.all(np.isfinite(s)) or np.any(s < 0):
                raise ValueError(f"spread: expected {NUM_DOF} finite standard deviations >= 0, got {s!r}")
            self._particles[1:] += self.rng.normal(0.0, 1.0, (self.settings.particles - 1, NUM_DOF)) * s
        self._last_particles = None
        self._last_weights = None
        self._labels = None

    def inject(self, pose: np.ndarray, share: float) -> None:
        """``pose`` (27,) in place of ``share`` of the (equally weighted) particles,
        every ``round(1 / share)``-th from the first: a refined estimate
        (refine.py) that the next frame's cloud starts from."""
        if self._particles is None:
            raise RuntimeError("ParticleFilter: call initialize() first")
        x = np.asarray(pose, dtype=np.float64)
        if x.shape != (NUM_DOF,) or not np.all(np.isfinite(x)):
            raise ValueError(f"pose: expected {NUM_DOF} finite values, got shape {x.shape}")
        if not 0.0 < share <= 1.0:
            raise ValueError(f"share: expected a fraction in (0, 1], got {share!r}")
        self._particles[::max(1, int(round(1.0 / share)))] = x
        # the motion model's nearest centres are looked up again by the next propagate
        self._labels = None

    def step(
        self, frame: int, silhouettes: Any, cameras_mask: Sequence[bool] | np.ndarray | None = None,
        after_set_frame: Callable[[], None] | None = None,
    ) -> FrameResult:
        """Algorithm 3, lines 6-21, for one frame.

        ``cameras_mask`` (C,) selects the cameras whose distances enter the
        weights (e.g. leaving out a camera whose worker failed); all by default.
        ``after_set_frame`` is called once the evaluator has the frame, before
        the first iteration: work started there (the tracker's I/O) runs while
        this thread waits on the evaluator, not beside ``set_frame``'s own.
        """
        if self._particles is None:
            raise RuntimeError("ParticleFilter: call initialize() before step()")
        n = self.settings.particles
        repeat = self.settings.repeat
        gamma = self.settings.gamma
        if self._buffers is None or self._buffers.n != n:
            self._buffers = _Buffers(n)
        buf = self._buffers
        dynamics, rng, resample = self.dynamics, self.rng, self._resample
        add_reduce, min_reduce = np.add.reduce, np.minimum.reduce
        isfinite = math.isfinite

        self.evaluator.set_frame(frame, silhouettes)  # line 6: acquire images
        if after_set_frame is not None:
            after_set_frame()
        x = self._particles
        mins = np.empty(repeat)
        uniform: list[int] = []
        comparisons = 0
        mask: np.ndarray | None = None
        every_camera = False
        used: np.ndarray | None = None
        # the estimate's sines and cosines, one helper each
        sines, cosines = self._helper("sin"), self._helper("cos")
        sines.drain()
        cosines.drain()
        labels = self._labels
        if labels is not None and labels.shape[0] != x.shape[0]:
            labels = None
        labeller = self._helper("labels") if self._labels_ahead else None
        if labeller is not None:
            labeller.drain()
        sorter = self._helper("draws") if self._draws_ahead else None
        if sorter is not None:
            sorter.drain()
        # the generator as it was before draws made ahead and not yet resampled with:
        # a step that fails puts it back, so that the stream goes on as it would have
        before_draws = None
        n_used = 0
        t_arith = time.perf_counter()
        try:
            for r in range(repeat):
                last = r == repeat - 1
                # x_k^i ~ p(x_k | x_{k-1}^i)                        (lines 8-10)
                kw: dict = {}
                z = self._take_normals()
                products = None
                if z is not None:
                    if self._products:
                        z, products = z
                        kw["products"] = products
                    kw[self._noise_kw] = z
                if self._takes_out and x is not buf.propagated:
                    kw["out"] = buf.propagated
                if labels is not None:
                    kw["clusters"] = labels
                x = np.asarray(dynamics.propagate(x, rng, **kw), dtype=np.float64)
                if z is not None:
                    self._free_blocks.append(z)  # the next draws may fill it
                    if products is not None:
                        self._free_products.append(products)
                if x.shape != (n, NUM_DOF):
                    raise ValueError(f"dynamics.propagate: expected shape ({n}, {NUM_DOF}), got {x.shape}")
                # d_{c,i} = d_cfr(r_c(x^i), c_c)                     (lines 11-15)
                poses = x.astype(np.float32)
                if sorter is not None:
                    # r ~ U[0, 1) of this iteration's resample   (Algorithm 2, line 6)
                    before_draws = rng.bit_generator.state
                    rng.random(out=buf.resample.uniform)
                self.arithmetic_seconds += time.perf_counter() - t_arith
                if last:
                    # the estimate's sines and cosines of these particles, while they are evaluated
                    buf.trig.submit(x, sines, cosines)
                # the next frame's first block comes with the last iteration's, so that
                # the estimate's sines and cosines have the helpers' time to themselves
                self._draw_ahead(1 if repeat == 1 else 2 if r == repeat - 2 else 0 if last else 1)
                if labeller is not None:
                    labeller.submit(dynamics.cluster_labels, x)
                if sorter is not None:
                    sorter.submit(sort_draws, buf.resample)
                raw = np.asarray(self.evaluator.evaluate(poses))
                t_arith = time.perf_counter()
                if raw.ndim != 2 or raw.shape[1] != n or raw.shape[0] < 1:
                    raise ValueError(f"evaluator.evaluate: expected shape (C, {n}), got {raw.shape}")
                if mask is None:
                    mask = _camera_mask(cameras_mask, raw.shape[0])
                    every_camera = bool(mask.all())
                elif raw.shape[0] != mask.shape[0]:
                    raise ValueError(
                        f"evaluator.evaluate: camera count changed within frame {frame}: "
                        f"{mask.shape[0]} then {raw.shape[0]}"
                    )
                w = None
                if every_camera and raw.dtype.kind == "f" and raw.flags.c_contiguous:
                    # as compute_weights with every camera selected, into the buffers
                    if raw.dtype == np.float64:
                        d = raw
                        # s_i = sum_c d_{c,i}                               (eq. 2.11)
                        summed = add_reduce(d, axis=0, out=buf.summed)
                    elif last:  # the frame's statistics read this iteration's distances
                        if buf.distances is None or buf.distances.shape != raw.shape:
                            buf.distances = np.empty(raw.shape)
                        d = buf.distances
                        d[...] = raw
                        summed = add_reduce(d, axis=0, out=buf.summed)
                    else:  # the same sums, cast to float64 as they are read
                        summed = add_reduce(raw, axis=0, dtype=np.float64, out=buf.summed)
                    s_min = min_reduce(summed)
                    # no NaN (the minimum would be NaN: a camera's row of NaN, one
                    # that did not answer, makes every sum NaN) and not every sum
                    # infinite; a sum of +inf gets weight exp(-inf) = 0, as it does
                    # in compute_weights
                    if isfinite(s_min):
                        answered = mask
                        # w_i = exp(-gamma (s_i - min_j s_j)) / sum_j exp(...)  (lines 16-19)
                        w = np.subtract(summed, s_min, out=buf.weights)
                        np.multiply(w, -gamma, out=w)
                        np.exp(w, out=w)
                        total = add_reduce(w)
                        if total != 1.0:  # w / 1 is w: no pass
                            np.divide(w, total, out=w)
                        mins[r] = s_min
                if w is None:
                    d = np.asarray(raw, dtype=np.float64)
                    # a row of NaN is a camera that did not answer (a remote worker lost,
                    # docs/distributed.md, "Failure handling"): it leaves this iteration's
                    # weights, and the frame records only the cameras that entered every iteration
                    answered = mask & ~np.all(np.isnan(d), axis=1)
                    if not answered.any():
                        raise RuntimeError(f"frame {frame}, iteration {r}: no selected camera answered")
                    # w_i ∝ exp(-gamma sum_c d_{c,i}), normalised         (lines 16-19)
                    w, summed, all_bad = compute_weights(d, gamma, answered)
                    finite = np.isfinite(summed)
                    mins[r] = summed[finite].min() if finite.any() else np.inf
                    if all_bad:
                        uniform.append(r)
                if answered is not used:
                    used = answered if used is None else used & answered
                    n_used = int(answered.sum())
                comparisons += n * n_used
                # resample (Algorithm 2)                                  (line 20)
                # (the weights of either path are finite and non-negative with a positive sum)
                if sorter is None:
                    idx = resample(w, rng, buf.resample, checked=True)
                else:
                    sorter.result()
                    idx = resample(w, rng, buf.resample, checked=True, drawn=True)
                    before_draws = None
                if last:
                    # the estimate uses the weighted particles before resampling
                    # throws the weights away
                    self._last_particles, self._last_weights = buf.keep_last(x, w)
                if x is buf.resampled or np.may_share_memory(x, buf.resampled):
                    x = x.take(idx, axis=0)
                else:
                    # mode "clip": every index is in range (the resamplers' searches
                    # stay below N), and "raise" with ``out`` takes into a temporary
                    # array first and copies it over (NumPy keeps the input whole for
                    # the error it might raise): twice the time of the take itself
                    x = x.take(idx, axis=0, out=buf.resampled, mode="clip")
                if labeller is not None:
                    labels = dynamics.moved_labels(labeller.result(), idx, x)
        except BaseException:
            if before_draws is not None:  # drawn for a resample that did not come
                rng.bit_generator.state = before_draws
            raise
        self._particles = x
        self._labels = labels

        angles, sin = sines.result()
        estimate = _weighted_mean_of_terms(self._last_particles, self._last_weights, (angles, sin, cosines.result()))
        if d.flags.c_contiguous and np.isfinite(d).all():
            # the mean of each camera's distances, all of them finite
            cam_mean = add_reduce(d, axis=1) / n
        else:
            with np.errstate(invalid="ignore"):
                finite_d = np.where(np.isfinite(d), d, np.nan)
                count = np.isfinite(finite_d).sum(axis=1)
                cam_mean = np.where(count > 0, np.nansum(finite_d, axis=1) / np.maximum(count, 1), np.nan)
        self.arithmetic_seconds += time.perf_counter() - t_arith
        return FrameResult(
            frame=int(frame),
            estimate=estimate,
            ess=effective_sample_size(self._last_weights),
            camera_mean_distance=cam_mean,
            min_summed_distance=mins,
            comparisons=comparisons,
            cameras_used=tuple(int(c) for c in np.flatnonzero(used)),
            uniform_iterations=tuple(uniform),
        )


def _camera_mask(cameras_mask: Sequence[bool] | np.ndarray | None, n_cameras: int) -> np.ndarray:
    if cameras_mask is None:
        return np.ones(n_cameras, dtype=bool)
    m = np.asarray(cameras_mask)
    if m.dtype != bool:
        raise ValueError(f"cameras_mask: expected booleans, got dtype {m.dtype}")
    if m.shape != (n_cameras,):
        raise ValueError(f"cameras_mask: expected shape ({n_cameras},), got {m.shape}")
    if not m.any():
        raise ValueError("cameras_mask: selects no camera")
    return m
