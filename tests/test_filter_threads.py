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


@pytest.mark.parametrize("repeat", [1, 2, 4])
def test_no_noise_block_is_drawn_during_the_last_evaluation(repeat):
    """Blocks ahead while each batch is evaluated: one, two in the evaluation before
    the last (the last iteration's and the next frame's first), none in the last,
    where the estimate's trigonometry runs; one a batch when repeat is 1."""
    from coordinator.filter.dynamics import ConstrainedModel

    seen = []

    class Watch:
        def set_frame(self, frame, silhouettes):
            pass

        def evaluate(self, poses):
            seen.append(pf._helpers["noise"].pending)
            return np.ones((2, poses.shape[0]))

    pf = sir.ParticleFilter(sir.FilterSettings(particles=16, repeat=repeat), ConstrainedModel(), Watch(),
                            np.random.default_rng(0))
    pf.initialize(np.zeros(NUM_DOF))
    try:
        for f in range(3):
            pf.step(f, None)
    finally:
        pf.close()
    # pending counts the blocks submitted and not yet taken, drawn or not
    want = [1] if repeat == 1 else [1] * (repeat - 2) + [2, 1]
    assert seen == want * 3


def test_noise_blocks_stay_in_order_and_whole_after_failed_steps():
    """Steps that fail in the evaluation before the last (where two blocks are drawn
    ahead) leave blocks behind: the next steps take them in order, none is written
    over while it waits, and no more than two are ever ahead."""
    from coordinator.filter.dynamics import ConstrainedModel

    seen = []

    class Recording(ConstrainedModel):
        def propagate(self, particles, rng, normals=None, out=None, noise=None):
            seen.append(noise.copy())
            return super().propagate(particles, rng, normals=normals, out=out, noise=noise)

    class Flaky:
        failures = 0

        def set_frame(self, frame, silhouettes):
            pass

        def evaluate(self, poses):
            pending = pf._helpers["noise"].pending
            assert pending <= 2
            if pending == 2 and Flaky.failures < 3:  # the evaluation before the last, three frames running
                Flaky.failures += 1
                raise RuntimeError("lost")
            return np.ones((2, poses.shape[0]))

    model = Recording(sigma=0.5)
    pf = sir.ParticleFilter(sir.FilterSettings(particles=32, repeat=3), model, Flaky(), np.random.default_rng(4))
    pf.initialize(np.zeros(NUM_DOF))
    try:
        for f in range(8):
            try:
                pf.step(f, None)
            except RuntimeError:
                pass
    finally:
        pf.close()
    rng = np.random.default_rng(4)
    stream = np.random.default_rng(rng.integers(0, 2**63))
    for got in seen:
        np.testing.assert_array_equal(got, model.scale_normals(stream.standard_normal((32, NUM_DOF))))
    assert Flaky.failures == 3 and len(seen) > 15
