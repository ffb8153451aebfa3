"""Resampling (Algorithm 2 and systematic) and the effective sample size."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from coordinator.filter.resampling import (
    cumulative_weights,
    effective_sample_size,
    multinomial_resample,
    systematic_resample,
)


@pytest.mark.parametrize("resample", [multinomial_resample, systematic_resample])
def test_frequencies_converge_to_weights(resample):
    rng = np.random.default_rng(1234)
    w = np.array([0.05, 0.4, 0.0, 0.15, 0.3, 0.1])
    counts = np.zeros(w.size)
    draws = 4000
    for _ in range(draws):
        counts += np.bincount(resample(w, rng), minlength=w.size)
    total = counts.sum()
    assert counts[2] == 0, "a zero-weight particle was selected"
    nz = w > 0
    expected = total * w[nz]
    chi2 = float(np.sum((counts[nz] - expected) ** 2 / expected))
    # multinomial counts follow chi^2 with k-1 dof; systematic has far less
    # variance, so the same bound holds for it a fortiori
    assert chi2 < stats.chi2.ppf(0.999, df=nz.sum() - 1)
    np.testing.assert_allclose(counts / total, w, atol=0.005)


def test_multinomial_depends_on_the_generator_only():
    w = np.random.default_rng(0).random(50)
    a = multinomial_resample(w, np.random.default_rng(7))
    b = multinomial_resample(w, np.random.default_rng(7))
    c = multinomial_resample(w, np.random.default_rng(8))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_systematic_counts_are_floor_or_ceil():
    rng = np.random.default_rng(5)
    for trial in range(200):
        n = int(rng.integers(2, 60))
        w = rng.random(n) ** 3
        w /= w.sum()
        counts = np.bincount(systematic_resample(w, rng), minlength=n)
        assert counts.sum() == n
        nw = n * w
        assert np.all(counts >= np.floor(nw) - 1e-9), (trial, counts, nw)
        assert np.all(counts <= np.ceil(nw) + 1e-9), (trial, counts, nw)


@pytest.mark.parametrize("resample", [multinomial_resample, systematic_resample])
@pytest.mark.parametrize("hot", [0, 3, 9])
def test_one_hot_weights_return_that_index(resample, hot):
    w = np.zeros(10)
    w[hot] = 1.0
    idx = resample(w, np.random.default_rng(0))
    assert idx.shape == (10,)
    assert np.all(idx == hot)


def test_cumulative_sum_ends_at_exactly_one():
    # 0.1 summed ten times is 0.9999999999999999 in float64
    w = np.full(10, 0.1)
    assert np.cumsum(w)[-1] != 1.0
    c = cumulative_weights(w)
    assert c[-1] == 1.0
    assert np.all(np.diff(c) >= 0)


def test_draw_just_below_one_stays_in_range():
    class AlmostOne:
        """A generator stand-in whose draws sit in the gap a short cumsum leaves."""

        def random(self, size=None):
            return np.full(size, np.nextafter(1.0, 0.0)) if size is not None else np.nextafter(1.0, 0.0)

    w = np.full(10, 0.1)
    idx = multinomial_resample(w, AlmostOne())
    assert np.all(idx == 9)
    idx = systematic_resample(w, AlmostOne())
    assert idx.max() == 9


def test_unnormalised_weights_are_normalised():
    w = np.array([2.0, 6.0, 2.0])
    rng = np.random.default_rng(3)
    counts = np.bincount(multinomial_resample(w, rng), minlength=3)
    for _ in range(2000):
        counts += np.bincount(multinomial_resample(w, rng), minlength=3)
    np.testing.assert_allclose(counts / counts.sum(), [0.2, 0.6, 0.2], atol=0.02)


def test_effective_sample_size():
    assert effective_sample_size(np.full(64, 1 / 64)) == pytest.approx(64.0)
    one_hot = np.zeros(64)
    one_hot[5] = 1.0
    assert effective_sample_size(one_hot) == pytest.approx(1.0)
    # two equal particles among zeros: N_eff = 2
    w = np.zeros(8)
    w[[1, 4]] = 3.0
    assert effective_sample_size(w) == pytest.approx(2.0)


@pytest.mark.parametrize("bad", [np.array([]), np.array([0.0, 0.0]), np.array([0.5, -0.1]),
                                 np.array([np.nan, 1.0]), np.ones((2, 2))])
def test_invalid_weights_raise(bad):
    with pytest.raises(ValueError, match="weights"):
        multinomial_resample(bad, np.random.default_rng(0))


@pytest.mark.parametrize("resample", [multinomial_resample, systematic_resample])
def test_checked_weights_draw_what_checked_ones_draw(resample):
    """``checked`` skips the checks, not the normalisation: the same indices, and the
    same random stream after them."""
    from coordinator.filter.resampling import ResampleWork

    w = np.random.default_rng(3).random(300) ** 4
    for weights in (w, w / w.sum()):
        a, b = np.random.default_rng(9), np.random.default_rng(9)
        work = ResampleWork(300)
        np.testing.assert_array_equal(resample(weights, a, ResampleWork(300)), resample(weights, b, work, checked=True))
        assert a.random() == b.random()


def test_draws_made_ahead_and_sorted_resample_as_drawn_ones():
    """``drawn``: the draws made by ``rng.random(out=work.uniform)`` and sorted by
    ``sort_draws`` give the indices the resampler's own draws give, for flat,
    peaked and mostly-zero weights; the generator is not drawn from again."""
    from coordinator.filter.resampling import ResampleWork, sort_draws

    n = 500
    rng = np.random.default_rng(11)
    sparse = rng.random(n) * (rng.random(n) < 0.2)
    sparse[3] += 1e-3
    for w in (rng.random(n) + 0.5, np.exp(-0.5 * (100.0 + 25.0 * rng.random(n))), sparse):
        a, b = np.random.default_rng(2), np.random.default_rng(2)
        work = ResampleWork(n)
        b.random(out=work.uniform)
        sort_draws(work)
        after = b.bit_generator.state
        np.testing.assert_array_equal(multinomial_resample(w, b, work, drawn=True),
                                      multinomial_resample(w, a, ResampleWork(n)))
        assert b.bit_generator.state == after == a.bit_generator.state
    with pytest.raises(ValueError, match="drawn"):
        multinomial_resample(np.ones(3), rng, ResampleWork(4), drawn=True)
