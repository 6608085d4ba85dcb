"""The loop's tracking metric judges each sample against the reference at the sample's own instant
(cdr_rt.rt.metrics.Tracking.judge): an MIT reply carries the state of the previous command's arrival,
a CiA 402 TPDO the state at its SYNC. "After 1 s" is one rule for the loop and the study (settled)."""

import math

import numpy as np
import pytest

from cdr_rt.rt.metrics import _judge, settle_cycles, settled
from cdr_rt.service.launch import launch

from helpers import lockstep_run

T = 0.001
N = 2


def _call(q, stamps, base, triggered, ref, prev, back, fresh=None):
    e = np.zeros(N)
    acc = [np.zeros(N), np.zeros(N), np.zeros(N, dtype=np.int64), np.zeros(N), np.zeros(N),
           np.zeros(N, dtype=np.int64)]
    worst = _judge(np.asarray(q, float), np.asarray(stamps, float), base, triggered, ref[0], ref[1], ref[2],
                   prev, back, np.ones(N, dtype=np.bool_) if fresh is None else fresh, True, True, e, *acc)
    return e, worst, acc


def _quadratic(t):
    """A reference q = 0.3 + 0.5 t + 0.7 t^2 (exact to second order) and its derivatives at t."""
    return np.array([np.full(N, 0.3 + 0.5 * t + 0.7 * t * t), np.full(N, 0.5 + 1.4 * t), np.full(N, 1.4)])


def test_a_sample_stamped_off_the_cycles_instant_is_judged_at_its_own_instant():
    """An MIT-like sample taken 0.7 T before the cycle's time, exactly on the reference then: no
    error at its own instant, 0.7 T of the reference's motion at the cycle's."""
    t, t_clock = 2.0, 50.0                      # the cycle's loop time and its instant on the stamps' clock
    s = 2.0 - 0.7 * T
    q = _quadratic(s)[0]
    prev = _quadratic(t - T)
    e, worst, acc = _call(q, np.full(N, t_clock - 0.7 * T), t_clock, True, _quadratic(t), prev.copy(), T)
    np.testing.assert_allclose(e, 0.0, atol=1e-12)
    assert worst < 1e-12 and np.all(acc[2] == 1)
    nominal, _, _ = _call(q, np.full(N, t_clock - 0.7 * T), t_clock, False, _quadratic(t), prev.copy(), T)
    np.testing.assert_allclose(nominal, _quadratic(t)[0] - q, rtol=1e-12)
    assert np.all(nominal > 0.5 * 0.7 * T * 0.5)


def test_the_reference_comes_from_the_nearer_cycle_and_only_fresh_samples_count():
    """A reference that stepped between the cycles (a setpoint): a sample from before the step is
    judged against the last cycle's reference. A joint without a fresh sample is not counted."""
    before = np.array([np.full(N, 1.0), np.zeros(N), np.zeros(N)])
    after = np.array([np.full(N, 2.0), np.zeros(N), np.zeros(N)])
    fresh = np.array([True, False])
    e, worst, acc = _call(np.full(N, 0.9), np.full(N, 10.0 - 0.9 * T), 10.0, True, after, before.copy(), T,
                          fresh)
    np.testing.assert_allclose(e, 0.1, rtol=1e-9)
    assert acc[2].tolist() == [1, 0] and math.isclose(worst, 0.1, rel_tol=1e-9)


def test_at_the_cycles_instant_the_error_is_the_reference_minus_the_sample_exactly():
    ref = _quadratic(1.0)
    q = np.array([0.1, -0.2])
    e, _, _ = _call(q, np.full(N, 7.0), 7.0, True, ref, _quadratic(1.0 - T), T)
    assert np.array_equal(e, ref[0] - q)


def _mit_cycles(timing: dict, cycles: int):
    """Per cycle of a lockstep MIT run: the cycle's time, the loop's error, the sample, its instant in
    loop time (from its stamp and the cycle's deadline) and the cycle's reference."""
    L = launch(lockstep_run("mit", **{"loop.timing": timing}))
    try:
        loop = L.loop
        loop.start()
        loop.begin()
        rows = []
        for _ in range(cycles):
            loop.cycle()
            rec = loop.rec
            assert rec.fresh.all() or rec.k == 1          # the first reply answers the first command
            rows.append((rec.t, loop._e.copy(), rec.q.copy(), rec.t + rec.stamp - rec.deadline, rec.ref.q.copy(),
                         loop.ref_t0))
        return loop, rows
    finally:
        L.loop.stop()
        L.close()


@pytest.fixture(scope="module")
def mit_jitter():
    """1 s of MIT with the wall clock's compute time drawn over 0.15-0.4 ms (no late wakes, no stalls)."""
    return _mit_cycles({"kind": "random", "seed": 0, "compute_ms": [0.15, 0.4], "late_fraction": 0.0,
                        "stall_fraction": 0.0}, 1000)


def test_an_mit_reply_is_judged_at_the_previous_commands_arrival(mit_jitter):
    """The reply read at cycle k was sampled when cycle k-1's command arrived, its compute time after
    that cycle's deadline: the loop's error is the reference there (the case's own formula) minus
    the sample, not the reference at the cycle's time."""
    loop, rows = mit_jitter
    traj = loop.motion
    offsets = np.array([r[3] - r[0] for r in rows[100:]])
    assert np.all((offsets > -0.86 * T) & (offsets < -0.59 * T)), (offsets.min(), offsets.max())
    worst_own = worst_nominal = 0.0
    for _, e, q, tau, ref_q, ref_t0 in rows[100:]:
        at = np.array([traj.raw(tau[j] - ref_t0)[0][j] for j in range(N)])
        worst_own = max(worst_own, float(np.abs(e - (at - q)).max()))
        worst_nominal = max(worst_nominal, float(np.abs(e - (ref_q - q)).max()))
    assert worst_own < 1e-9, worst_own                       # the case's reference at the sample's instant
    assert worst_nominal > 1e-4, worst_nominal               # not at the cycle's time (0.6 T at up to 0.55 rad/s)


@pytest.mark.parametrize("period", [0.001, 0.0005, 0.002, 0.00125, 0.0003])
def test_after_1s_is_one_rule_for_the_study_and_the_loop(period):
    """The study counts from cycle settle_cycles(T) (t = k T from 0), the loop from the sample whose
    time since the motion's start passes `settled`: the same cycle, whichever way its time is formed
    (k T, or a difference of two cycles' times that float rounding puts just under 1 s)."""
    k1 = settle_cycles(period)
    assert k1 == round(1.0 / period)          # the rule the study used before
    assert settled(k1 * period, period) and not settled((k1 - 1) * period, period)
    for k0 in (0, 1, 7, 12345, 10 ** 6 + 3):  # the loop's motion started at cycle k0
        t0 = k0 * period
        counted = [k for k in range(k0 + k1 - 3, k0 + k1 + 3) if settled(k * period - t0, period)]
        assert counted[0] == k0 + k1, (k0, counted)

