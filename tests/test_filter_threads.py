"""The filter's helper-thread work: the estimate's angle terms and the noise drawn ahead."""
from __future__ import annotations

import numpy as np
import pytest

from common.pose import NUM_DOF
from coordinator.filter import sir


@pytest.mark.parametrize("spread", [60.0, 400.0])
def test_trig_terms_are_the_estimates_own(spread):
    """The sines' helper and the cosines' give _angle_terms's values, in its layout
    (the estimate's BLAS products then sum in the same order), frame after frame."""
    rng = np.random.default_rng(1)
    t = sir._Trig(300)
    for _ in range(3):
        p = rng.normal(0, spread, (300, NUM_DOF))
        p[7, 3] = np.nan
        t.round += 1
        angles, sin = sir._sines(p, t, t.round)
        cos = sir._cosines(t, t.round)
        want = sir._angle_terms(p)
        for got, ref in zip((angles, sin, cos), want):
            np.testing.assert_array_equal(got, ref)
            assert got.strides == ref.strides
        q = np.nan_to_num(p)
        t.round += 1
        angles, sin = sir._sines(q, t, t.round)
        w = rng.random(300)
        np.testing.assert_array_equal(sir._weighted_mean_of_terms(q, w, (angles, sin, sir._cosines(t, t.round))),
                                      sir.weighted_mean_pose(q, w))


def test_a_failed_round_leaves_nothing_for_the_next():
    t = sir._Trig(20)
    sines, cosines = sir._Helper("test-sin"), sir._Helper("test-cos")
    try:
        t.submit(np.zeros((20, 5)), sines, cosines)  # the wrong shape: the sines' job fails
        with pytest.raises(ValueError):
            sines.result()
        with pytest.raises(RuntimeError, match="could not be taken"):
            cosines.result()
        p = np.random.default_rng(2).normal(0, 90, (20, NUM_DOF))
        t.submit(p, sines, cosines)
        angles, sin = sines.result()
        np.testing.assert_array_equal(cosines.result(), sir._angle_terms(p)[2])
        # a round whose sines were taken but whose cosines' job never ran leaves
        # its radians behind: the next round's cosines pass over them
        t.round += 1
        sir._sines(p, t, t.round)
        q = p + 1.0
        t.submit(q, sines, cosines)
        sines.result()
        np.testing.assert_array_equal(cosines.result(), sir._angle_terms(q)[2])
    finally:
        sines.close()
        cosines.close()
