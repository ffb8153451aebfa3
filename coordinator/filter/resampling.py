"""Resampling for the SIR particle filter (seed Section 2.5, Algorithm 2).

Every function takes normalised or unnormalised non-negative weights and an
explicit ``np.random.Generator`` and returns the indices of the particles to
keep, so the filter stays reproducible from one seed.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = [
    "check_weights",
    "cumulative_weights",
    "multinomial_resample",
    "systematic_resample",
    "effective_sample_size",
    "RESAMPLERS",
    "ResampleWork",
    "sort_draws",
]


class ResampleWork:
    """Arrays a resampler of n particles reuses from call to call (the filter keeps one)."""

    def __init__(self, n: int):
        self.n = n
        self.normalised = np.empty(n)
        self.cumulative = np.empty(n)
        self.uniform = np.empty(n)
        self.steps = np.arange(n, dtype=np.float64)
        # ``sort_draws``: the draws in ``uniform`` in increasing order, and each one's place there
        self.sorted_uniform = np.empty(n)
        self.rank = np.empty(n, dtype=np.intp)
        self.places = np.arange(n, dtype=np.intp)

    def fits(self, n: int) -> bool:
        return self.n == n


_SUM = np.add.reduce  # w.sum() without its Python wrapper


def _usable(work: ResampleWork | None, weights) -> ResampleWork | None:
    """``work`` when it is for as many particles as ``weights`` has."""
    if work is None:
        return None
    try:
        return work if work.n == len(weights) else None
    except TypeError:  # a scalar: check_weights names the fault
        return None


def check_weights(weights: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Return ``weights`` as a normalised float64 vector (into ``out`` when given), or raise ValueError."""
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 1 or w.shape[0] == 0:
        raise ValueError(f"weights: expected shape (N,) with N >= 1, got {w.shape}")
    total = np.add.reduce(w)  # w.sum() without its Python wrapper
    # finite, non-negative, a positive finite sum: two reductions; the
    # elementwise checks below only name what is wrong
    if not (np.minimum.reduce(w) >= 0.0 and math.isfinite(total) and total > 0):
        if not np.all(np.isfinite(w)):
            raise ValueError("weights: contains non-finite values")
        if np.any(w < 0):
            raise ValueError("weights: contains negative values")
        if total <= 0:
            raise ValueError("weights: sum to zero")
    # w_i / sum_j w_j
    if out is not None and total == 1.0:
        return w  # w / 1 is w, bit for bit: no pass
    return np.divide(w, total, out=out)


def cumulative_weights(weights: np.ndarray, work: ResampleWork | None = None) -> np.ndarray:
    """c_i = sum_{j<=i} w_j, with c_N forced to exactly 1.

    Rounding can leave the sum at 1 - 1e-16; a uniform draw in that gap would
    then index past the end, so the last entry is pinned (as filterpy does).
    ``work`` (for len(weights) particles): the arrays to write into.
    """
    return _cumulative(weights, _usable(work, weights))


def _cumulative(weights: np.ndarray, work: ResampleWork | None, checked: bool = False) -> np.ndarray:
    if checked and work is not None:
        # weights the caller made finite and non-negative with a positive sum (the
        # filter's eq. 2.11): check_weights's normalisation without its checks
        w = weights
        total = _SUM(w)
        if total != 1.0:  # w / 1 is w, bit for bit: no pass
            w = np.divide(w, total, out=work.normalised)
    else:
        w = check_weights(weights, None if work is None else work.normalised)
    # c_i = c_{i-1} + w_i          (Algorithm 2, lines 2-4)
    c = w.cumsum(out=None if work is None else work.cumulative)
    # c_N = 1                      (Algorithm 2, comment after line 4);
    # the clip keeps c monotone when an earlier partial sum rounds above 1
    # (a sum of non-negative terms never decreases, so c_{N-1} is the largest
    # of the others: no pass over c when it is not above 1)
    if c.shape[0] > 1 and not c[-2] <= 1.0:
        np.minimum(c, 1.0, out=c)
    c[-1] = 1.0
    return c


def sort_draws(work: ResampleWork) -> ResampleWork:
    """Sort the draws in ``work.uniform`` for ``multinomial_resample(drawn=True)``:
    into ``work.sorted_uniform``, each draw's place among them into ``work.rank``.
    They do not depend on the weights, so the filter sorts them while it waits."""
    u = work.uniform
    order = u.argsort()
    np.take(u, order, out=work.sorted_uniform, mode="clip")  # "raise" with out takes via a temporary
    work.rank[order] = work.places
    return work


def multinomial_resample(weights: np.ndarray, rng: np.random.Generator,
                         work: ResampleWork | None = None, checked: bool = False,
                         drawn: bool = False) -> np.ndarray:
    """Algorithm 2: N independent draws from the discrete distribution ``weights``.

    ``checked``: the caller vouches that ``weights`` is a float64 vector of finite,
    non-negative values with a positive sum (the filter's weights): with ``work``
    they are normalised without being checked again.  ``drawn``: the draws were
    made already, by ``rng.random(out=work.uniform)`` (the stream's next numbers,
    as here), and sorted by ``sort_draws``; ``rng`` is then not drawn from.
    """
    work = _usable(work, weights)
    if drawn and work is None:
        raise ValueError("drawn: the draws are read from work, which must be for len(weights) particles")
    c = _cumulative(weights, work, checked)
    n = c.shape[0]
    if drawn:
        # the s_j of the search below, each draw's own, found in increasing order
        # of the draws: a binary search mispredicts about half its branches for
        # random keys and few for sorted ones (a third of the time); ``rank`` puts
        # them back in the order they were drawn
        return c.searchsorted(work.sorted_uniform, side="right").take(work.rank)
    # r ~ U[0, 1)                  (Algorithm 2, line 6); the same stream as rng.random(n)
    r = rng.random(n) if work is None else rng.random(out=work.uniform)
    # s such that c_{s-1} <= r < c_s  (binary search, Algorithm 2, line 7);
    # side="right" gives exactly that half-open interval, so zero-weight
    # particles (c_{s-1} == c_s) are never picked.
    return c.searchsorted(r, side="right").astype(np.intp, copy=False)


def systematic_resample(weights: np.ndarray, rng: np.random.Generator,
                        work: ResampleWork | None = None, checked: bool = False) -> np.ndarray:
    """Systematic resampling: one uniform offset, N evenly spaced positions.

    Lower variance than multinomial: particle i is kept floor(N w_i) or
    ceil(N w_i) times.  ``checked``: as for ``multinomial_resample``.
    """
    work = _usable(work, weights)
    c = _cumulative(weights, work, checked)
    n = c.shape[0]
    # u_j = (j + u) / N, u ~ U[0, 1)
    if work is None:
        positions = (np.arange(n) + rng.random()) / n
    else:
        positions = np.add(work.steps, rng.random(), out=work.uniform)
        np.divide(positions, n, out=positions)
    # (N - 1 + u) / N rounds to exactly 1.0 for u just below 1; keep it inside [0, 1)
    np.minimum(positions, np.nextafter(1.0, 0.0), out=positions)
    return c.searchsorted(positions, side="right").astype(np.intp, copy=False)


def effective_sample_size(weights: np.ndarray) -> float:
    """N_eff = 1 / sum_i w_i^2 of the normalised weights (Arulampalam et al.)."""
    w = check_weights(weights)
    return float(1.0 / np.sum(w * w))


RESAMPLERS = {
    "multinomial": multinomial_resample,
    "systematic": systematic_resample,
}
