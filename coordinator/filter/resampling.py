"""Resampling for the SIR particle filter (seed Section 2.5, Algorithm 2).

Every function takes normalised or unnormalised non-negative weights and an
explicit ``np.random.Generator`` and returns the indices of the particles to
keep, so the filter stays reproducible from one seed.
"""
from __future__ import annotations

import numpy as np

__all__ = [
    "check_weights",
    "cumulative_weights",
    "multinomial_resample",
    "systematic_resample",
    "effective_sample_size",
    "RESAMPLERS",
]


def check_weights(weights: np.ndarray) -> np.ndarray:
    """Return ``weights`` as a normalised float64 vector, or raise ValueError."""
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 1 or w.shape[0] == 0:
        raise ValueError(f"weights: expected shape (N,) with N >= 1, got {w.shape}")
    if not np.all(np.isfinite(w)):
        raise ValueError("weights: contains non-finite values")
    if np.any(w < 0):
        raise ValueError("weights: contains negative values")
    total = w.sum()
    if total <= 0:
        raise ValueError("weights: sum to zero")
    return w / total


def cumulative_weights(weights: np.ndarray) -> np.ndarray:
    """c_i = sum_{j<=i} w_j, with c_N forced to exactly 1.

    Rounding can leave the sum at 1 - 1e-16; a uniform draw in that gap would
    then index past the end, so the last entry is pinned (as filterpy does).
    """
    w = check_weights(weights)
    # c_i = c_{i-1} + w_i          (Algorithm 2, lines 2-4)
    c = np.cumsum(w)
    # c_N = 1                      (Algorithm 2, comment after line 4);
    # the clip keeps c monotone when an earlier partial sum rounds above 1.
    np.minimum(c, 1.0, out=c)
    c[-1] = 1.0
    return c


def multinomial_resample(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Algorithm 2: N independent draws from the discrete distribution ``weights``."""
    c = cumulative_weights(weights)
    n = c.shape[0]
    # r ~ U[0, 1)                  (Algorithm 2, line 6)
    r = rng.random(n)
    # s such that c_{s-1} <= r < c_s  (binary search, Algorithm 2, line 7);
    # side="right" gives exactly that half-open interval, so zero-weight
    # particles (c_{s-1} == c_s) are never picked.
    return np.searchsorted(c, r, side="right").astype(np.intp)


def systematic_resample(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Systematic resampling: one uniform offset, N evenly spaced positions.

    Lower variance than multinomial: particle i is kept floor(N w_i) or
    ceil(N w_i) times.
    """
    c = cumulative_weights(weights)
    n = c.shape[0]
    # u_j = (j + u) / N, u ~ U[0, 1)
    positions = (np.arange(n) + rng.random()) / n
    # (N - 1 + u) / N rounds to exactly 1.0 for u just below 1; keep it inside [0, 1)
    np.minimum(positions, np.nextafter(1.0, 0.0), out=positions)
    return np.searchsorted(c, positions, side="right").astype(np.intp)


def effective_sample_size(weights: np.ndarray) -> float:
    """N_eff = 1 / sum_i w_i^2 of the normalised weights (Arulampalam et al.)."""
    w = check_weights(weights)
    return float(1.0 / np.sum(w * w))


RESAMPLERS = {
    "multinomial": multinomial_resample,
    "systematic": systematic_resample,
}
