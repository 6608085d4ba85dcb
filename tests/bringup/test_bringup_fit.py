"""The least-squares fit of one joint's equation of motion (pure math): it recovers a rigid joint's
parameters, whatever they are, from a chirp; its filters bias no term."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cdr_rt.bringup.fit import delayed, derivatives, fit_joint, smooth
from cdr_rt.bringup.identify import chirp
from cdr_rt.bringup.rig import MotionLog

from helpers import examples

T = 0.001


def _rigid(J, B, Fc, K, c, vs=0.01, seconds=2.0, amp=5.0):
    """A rigid joint J x'' + B x' + Fc tanh(x'/vs) + K x + c = tau, tau a chirp held over each period
    (RK4, 10 sub-steps), sampled at the start of each period."""
    t = np.arange(int(seconds / T)) * T
    tau = chirp(seconds, (2.0, 10.0), amp, T) + c + 0.5 * amp * np.sin(2 * math.pi * 0.7 * t)
    x, v = 0.0, 0.0
    xs = np.empty(len(tau))
    h = T / 10

    def acc(x, v, u):
        return (u - B * v - Fc * math.tanh(v / vs) - K * x - c) / J
    for k, u in enumerate(tau):
        xs[k] = x
        for _ in range(10):
            k1x, k1v = v, acc(x, v, u)
            k2x, k2v = v + 0.5 * h * k1v, acc(x + 0.5 * h * k1x, v + 0.5 * h * k1v, u)
            k3x, k3v = v + 0.5 * h * k2v, acc(x + 0.5 * h * k2x, v + 0.5 * h * k2v, u)
            k4x, k4v = v + h * k3v, acc(x + h * k3x, v + h * k3v, u)
            x += h / 6 * (k1x + 2 * k2x + 2 * k3x + k4x)
            v += h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
    return xs, tau


@settings(max_examples=examples(8), deadline=None)
@given(st.floats(0.05, 2.0), st.floats(0.0, 3.0), st.floats(0.0, 1.5), st.floats(-20.0, 20.0), st.floats(-10, 10))
def test_the_fit_recovers_a_rigid_joints_parameters(J, B, Fc, K, c):
    x, tau = _rigid(J, B, Fc, K, c, amp=20 * J)
    f = fit_joint(x, tau, T, 0.0, friction_scale=0.01)
    assert abs(f.inertia / J - 1) < 0.01 and abs(f.damping - B) < 0.02 * (1 + B)
    assert abs(f.coulomb - Fc) < 0.02 * (1 + Fc) and abs(f.stiffness - K) < 0.05 * (1 + abs(K))
    assert abs(f.offset - c) < 0.02 * (1 + abs(c)) and f.lag == 0.5 and f.r2 > 0.999


@pytest.mark.parametrize("J,B,Fc,K,c,amp", [(0.9, 0.6, 1.0, 200.0, 9.0, 10.0), (0.23, 0.32, 0.5, 50.0, 1.3, 5.0)])
def test_the_fit_is_unbiased_on_a_17_bit_encoder(J, B, Fc, K, c, amp):
    """The same rigid joint read through a 17-bit encoder (2^17 counts per turn), moving 8-15 deg like an
    identification: the Hann kernel's derivatives average the quantisation away (measured: J within 0.1 %;
    a Savitzky-Golay smoother of the same width gave J 17 % low on such a record)."""
    x, tau = _rigid(J, B, Fc, K, c, seconds=1.5, amp=amp)
    step = 2 * math.pi / 2 ** 17
    f = fit_joint(np.round(x / step) * step, tau, T, 0.0, friction_scale=0.01)
    assert abs(f.inertia / J - 1) < 0.01 and abs(f.damping / B - 1) < 0.05, f
    assert abs(f.coulomb / Fc - 1) < 0.05 and abs(f.stiffness / K - 1) < 0.01, f
    assert f.window == 81 and abs(f.bandwidth_hz - 8.8) < 0.1


def test_filters_commute_with_differentiation_so_no_term_is_biased():
    """The smoothed torque is fitted against derivatives of the smoothed position: for a sine both carry the
    same gain, so the ratio of qdd to position is -w^2 exactly (derivative kernels of another shape than
    the smoother's would give a different gain: a biased inertia)."""
    for f_hz in (2.0, 10.0):
        w = 2 * math.pi * f_hz
        t = np.arange(3000) * T
        q = np.sin(w * t)
        qs, qd, qdd = derivatives(q, T)
        s = smooth(q)[1:-1]
        assert np.allclose(qdd, -w * w * s * (2 - 2 * math.cos(w * T)) / (w * T) ** 2, atol=1e-6 * w * w)
        assert np.allclose(qs, s)
    x = np.arange(10.0)
    assert np.allclose(delayed(x, 1.5)[3:], x[3:] - 1.5)


def test_a_late_or_skipped_cycle_leaves_a_gap_not_a_shifted_time_base():
    """On the wall clock cycles come late or are skipped: each position goes where its own stamp says,
    a missing one is a gap the fit leaves out, a repeated (stale) one is not a new sample."""
    k = np.array([0, 1, 2, 4, 5, 6])                           # cycle 3 skipped
    stamps = 100.0 + np.array([0, 1, 2, 4, 4, 6]) * T          # cycle 5 read the same sample as cycle 4
    q = (stamps - 100.0)[:, None] * np.array([1.0, 2.0])
    fresh = np.array([1, 1, 1, 1, 0, 1], dtype=bool)[:, None].repeat(2, 1)
    log = MotionLog(T, k, q, stamps[:, None].repeat(2, 1), fresh, q, k[:, None] * np.ones(2), np.zeros(2), None,
                    np.array([True, False]))
    qs, tau, valid = log.series(1)
    assert np.allclose(qs, 2 * np.arange(7) * T)                # placed by stamp, the gaps interpolated
    assert valid.tolist() == [True, True, True, False, True, False, True]
    assert np.allclose(tau, [0, 1, 2, 3, 4, 5, 6])
