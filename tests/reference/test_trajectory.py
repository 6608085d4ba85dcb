"""References: analytic derivatives, and the prefilter."""

import numpy as np
import pytest

from cdr_rt.reference.trajectory import PrefilterConfig, ReferenceConfig, Trajectory

T = 0.001


@pytest.mark.parametrize("typ", ["smooth", "sine", "triangle"])
def test_analytic_derivatives_match_differences(typ):
    tr = Trajectory(ReferenceConfig(type=typ, amplitude_deg=(20.0, 10.0), offset_deg=(0.0, 5.0),
                                    period=(4.0, 3.0), phase_deg=(0.0, 0.0)), 2, T)
    for t in (0.3, 1.7, 2.9):
        q0, dq0, ddq0 = tr.raw(t)
        q1, dq1, _ = tr.raw(t + 1e-6)
        np.testing.assert_allclose((q1 - q0) / 1e-6, dq0, rtol=1e-4, atol=1e-6)
        if typ != "triangle":
            np.testing.assert_allclose((dq1 - dq0) / 1e-6, ddq0, rtol=1e-3, atol=1e-4)


def test_case1_starts_at_rest():
    tr = Trajectory(ReferenceConfig(), 2, T)
    q, dq, ddq = tr.raw(0.0)
    assert np.all(q == 0) and np.all(dq == 0)
    assert tr.raw(2.0)[0] == pytest.approx(np.radians([40.0, 40.0]))


def test_square_and_triangle_levels():
    sq = Trajectory(ReferenceConfig(type="square", amplitude_deg=(20.0,), period=(4.0,), offset_deg=(0.0,),
                                    phase_deg=(0.0,)), 1, T)
    assert sq.raw(1.0)[0][0] == pytest.approx(np.radians(20)) and sq.raw(3.0)[0][0] == pytest.approx(np.radians(-20))
    tri = Trajectory(ReferenceConfig(type="triangle", amplitude_deg=(20.0,), period=(4.0,), offset_deg=(0.0,),
                                     phase_deg=(0.0,)), 1, T)
    assert tri.raw(0.0)[0][0] == pytest.approx(0.0, abs=1e-12)
    assert tri.raw(1.0)[0][0] == pytest.approx(np.radians(20))
    assert tri.raw(3.0)[0][0] == pytest.approx(np.radians(-20))


def test_prefilter_smooths_square_wave():
    cfg = ReferenceConfig(type="square", amplitude_deg=(20.0,), period=(4.0,), offset_deg=(0.0,), phase_deg=(0.0,),
                          prefilter=PrefilterConfig(type="crit3", bandwidth_hz=2.0))
    tr = Trajectory(cfg, 1, T)
    qs = np.array([tr.sample(k * T).q[0] for k in range(4000)])
    dqs = np.diff(qs) / T
    assert qs[0] == pytest.approx(0.0)
    assert np.max(np.abs(np.diff(qs))) < np.radians(20) * 0.01   # no step
    assert qs[1999] == pytest.approx(np.radians(20), rel=1e-3)   # settles before the next edge
    assert np.max(np.abs(np.diff(dqs))) / T < 1e4                 # bounded acceleration
    # its own derivative outputs agree with the differences of its position output
    tr.reset()
    refs = [tr.sample(k * T) for k in range(1000)]
    dq_num = np.diff([r.q[0] for r in refs]) / T
    np.testing.assert_allclose(dq_num[100:], [r.dq[0] for r in refs][100:-1], atol=0.02)
