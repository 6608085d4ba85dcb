"""The NFTSM surface of eqs (6)-(9): continuity at |e| = Delta and the branch logic."""

import numpy as np
import pytest

from cdr_rt.controllers.nftsm import lambdas, surface

RHO1, RHO2, DELTA, ETA = 0.9, 1.05, 0.01, 1.0


def surf(e, ed):
    lam1, lam2 = lambdas(np.array(RHO1), np.array(RHO2), np.array(DELTA))
    return surface(np.asarray(e, float), np.asarray(ed, float), ETA, ETA, RHO1, RHO2, DELTA, lam1, lam2)


@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("ed", [0.3, -2.0, 5.0])
def test_w_and_wd_continuous_at_delta(sign, ed):
    inside, _, _ = surf(sign * DELTA * (1 - 1e-9), ed)
    outside, _, _ = surf(sign * DELTA * (1 + 1e-9), ed)
    assert inside == pytest.approx(outside, rel=1e-6)
    _, wd_in, _ = surf(sign * DELTA * (1 - 1e-9), ed)
    _, wd_out, _ = surf(sign * DELTA * (1 + 1e-9), ed)
    assert wd_in == pytest.approx(wd_out, rel=1e-6)


def test_continuity_would_fail_with_wrong_lambdas():
    # Guards the test above: a perturbed lam1 breaks continuity, so the check has teeth.
    lam1, lam2 = lambdas(np.array(RHO1), np.array(RHO2), np.array(DELTA))
    e_in, e_out = DELTA * (1 - 1e-9), DELTA * (1 + 1e-9)
    w_in, _, _ = surface(np.array(e_in), np.array(1.0), ETA, ETA, RHO1, RHO2, DELTA, lam1 * 1.01, lam2)
    w_out, _, _ = surface(np.array(e_out), np.array(1.0), ETA, ETA, RHO1, RHO2, DELTA, lam1 * 1.01, lam2)
    assert abs(w_in - w_out) > 1e-6


def test_far_branch_is_sig_rho1():
    for e in (0.02, -0.5, 1.3):
        w, wd, _ = surf(e, 0.7)
        assert w == pytest.approx(np.sign(e) * abs(e) ** RHO1)
        assert wd == pytest.approx(RHO1 * abs(e) ** (RHO1 - 1) * 0.7)


def test_near_branch_is_polynomial():
    lam1, lam2 = lambdas(np.array(RHO1), np.array(RHO2), np.array(DELTA))
    e = 0.004
    w, wd, _ = surf(e, 0.2)
    assert w == pytest.approx(lam1 * e + lam2 * e ** RHO2)
    assert wd == pytest.approx((lam1 + lam2 * RHO2 * e ** (RHO2 - 1)) * 0.2)


def test_e_zero_cases():
    # e = 0, ed != 0: sbar = ed != 0 and |e| < Delta -> near branch: w = 0, wd = lam1 ed (finite)
    lam1, _ = lambdas(np.array(RHO1), np.array(RHO2), np.array(DELTA))
    w, wd, sbar = surf(0.0, 0.5)
    assert sbar == 0.5 and w == 0.0 and wd == pytest.approx(lam1 * 0.5)
    # e = 0, ed = 0: sbar = 0 -> far branch, and wd is defined as 0 where e = 0 (no 0 * inf)
    w, wd, sbar = surf(0.0, 0.0)
    assert sbar == 0.0 and w == 0.0 and wd == 0.0 and np.isfinite(wd)


def test_sbar_zero_inside_band_takes_far_branch():
    # Choose ed so that sbar = ed + e + sig(e)^rho1 = 0 with |e| < Delta.
    e = 0.005
    ed = -(e + e ** RHO1)
    w, wd, sbar = surf(e, ed)
    assert sbar == pytest.approx(0.0, abs=1e-15)
    assert w == pytest.approx(e ** RHO1)


def test_lambdas_zero_in_tuning_step_one():
    lam1, lam2 = lambdas(np.array(1.0), np.array(1.0), np.array(0.0))
    assert lam1 == 0.0 and lam2 == 0.0
