"""Time-delay estimation, eq (18): delays, and the lumped dynamics of a known system."""

import numpy as np
import pytest

from cdr_rt.controllers.tde import TimeDelayEstimator
from cdr_rt.estimation import FilterConfig

T = 0.001


def test_tde_delay_one_and_two():
    mbar = np.array([0.2])
    tde = TimeDelayEstimator(mbar, 1, FilterConfig(), T)
    tde.reset(np.array([0.0]), np.array([0.0]))
    assert tde.update(np.array([10.0]), np.array([3.0]))[0] == pytest.approx(3.0 - 0.2 * 10.0)
    tde2 = TimeDelayEstimator(mbar, 2, FilterConfig(), T)
    tde2.reset(np.array([1.0]), np.array([5.0]))
    # first update uses the (reset) samples one step older
    assert tde2.update(np.array([10.0]), np.array([3.0]))[0] == pytest.approx(1.0 - 0.2 * 5.0)
    assert tde2.update(np.array([20.0]), np.array([4.0]))[0] == pytest.approx(3.0 - 0.2 * 10.0)


def test_tde_recovers_lumped_dynamics_of_a_known_system():
    # Mbar*qdd + N = tau with constant N: the estimate converges to N exactly.
    mbar, n_true = 0.15, 4.0
    tde = TimeDelayEstimator(np.array([mbar]), 1, FilterConfig(), T)
    tde.reset(np.array([0.0]), np.array([0.0]))
    tau = 0.0
    for k in range(5):
        qdd = (tau - n_true) / mbar
        nhat = tde.update(np.array([qdd]), np.array([tau]))
        tau = 1.0 + k
    assert nhat[0] == pytest.approx(n_true)


def test_tde_history_does_not_alias_the_callers_arrays():
    """The loop refills one cycle record in place every period: the TDE must keep copies, or the
    'delayed' torque it pairs is the newest one (measured: the elbow oscillates)."""
    mbar = np.array([0.2])
    tde = TimeDelayEstimator(mbar, 1, FilterConfig(), T, torque_lag=1)
    tau, qdd = np.array([0.0]), np.array([0.0])
    tde.reset(tau, qdd)
    out = []
    for k in range(1, 5):
        tau[:] = 10.0 * k              # the same array object, new contents
        qdd[:] = float(k)
        out.append(float(tde.update(qdd, tau)[0]))
    # with a one-call torque lag: Nhat_k = tau_{k-1} - Mbar * qdd_k
    assert out == pytest.approx([0.0 - 0.2 * 1, 10.0 - 0.2 * 2, 20.0 - 0.2 * 3, 30.0 - 0.2 * 4])


def test_tde_holds_nhat_across_a_gap_per_joint():
    mbar = np.array([0.2, 0.2])
    tde = TimeDelayEstimator(mbar, 1, FilterConfig(order=1, cutoff_hz=50.0), T)
    tde.reset(np.zeros(2), np.zeros(2))
    a = tde.update(np.array([1.0, 1.0]), np.array([5.0, 5.0])).copy()
    b = tde.update(np.array([100.0, 100.0]), np.array([5.0, 5.0]), hold=np.array([True, False]))
    assert b[0] == a[0] and b[1] != a[1] and tde.held == 1
