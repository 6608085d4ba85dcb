"""The predictor that feeds the law the state and reference at the instant its torque acts
(cdr_rt.estimation.predict, estimation.predict)."""

import dataclasses

import numpy as np
import pytest

from cdr_rt.controllers.base import Reference
from cdr_rt.estimation import EstimationConfig, KalmanConfig, compiled, make_estimator
from cdr_rt.estimation.base import carry_delayed
from cdr_rt.estimation.predict import LawInputs, lead_step
from cdr_rt.rt.estimate import EstimateStage
from cdr_rt.rt.record import CycleRecord
from cdr_rt.service.launch import launch

from helpers import controller_cfg, lockstep_run

T = 0.001


def test_a_quadratic_reference_and_a_constant_acceleration_are_carried_exactly():
    a, v, p = np.array([2.0, -1.0]), np.array([0.3, 0.1]), np.array([0.5, -0.2])
    h = 0.0017
    q_law, ref = LawInputs(h)(None, p, v, a, Reference(p, v, a))
    np.testing.assert_allclose(ref.q, p + v * h + 0.5 * a * h * h, rtol=0, atol=1e-15)
    np.testing.assert_allclose(ref.dq, v + a * h, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(ref.ddq, a)
    np.testing.assert_allclose(q_law, ref.q, rtol=0, atol=1e-15)


def test_without_a_lead_the_law_sees_the_sample_itself():
    q, qd, qdd = np.array([0.1, 0.2]), np.ones(2), np.zeros(2)
    ref = Reference(np.zeros(2), np.zeros(2), np.zeros(2))
    law = LawInputs(0.0)
    assert not law.active
    q_law, ref_law = law(None, q, qd, qdd, ref)
    assert q_law is q and ref_law is ref


def test_on_arrival_the_horizon_runs_from_each_stamp_to_the_command_and_is_capped():
    law = LawInputs(0.0, on_arrival=True, max_lead=2 * T)
    q, qd, qdd, ref = np.zeros(2), np.ones(2), np.zeros(2), Reference(np.zeros(2), np.ones(2), np.zeros(2))
    stamp = np.array([1.0 - 0.25 * T, 1.0 - 5 * T])      # a fresh sample, and a stale one
    q_law, ref_law = law(None, q, qd, qdd, ref, None, stamp, 1.0)
    np.testing.assert_allclose(q_law, [0.25 * T, 2 * T])          # at unit velocity: the horizon itself
    np.testing.assert_allclose(ref_law.q, [0.25 * T, 2 * T])      # no t_ref: the reference over the same
    q_law, _ = law(None, q, qd, qdd, ref, None, np.array([1.1, 1.1]), 1.0)
    assert np.all(q_law == 0.0)                                   # a stamp after now: no lead


def test_the_compiled_predictor_equals_plain_python_and_keeps_its_one_signature():
    """The kernel compiled or not: the same numbers, on random horizons, spacings (gaps, non-positive)
    and both kinds of drive; a batch (2-D) and read-only or integer inputs take the warm signature."""
    fast = compiled(lead_step)
    plain = getattr(fast, "py_func", lead_step)
    rng = np.random.default_rng(3)
    m = 6
    for k in range(40):
        x = [rng.normal(0, 1, m) for _ in range(6)]
        stamp = 1.0 - T * rng.uniform(-0.5, 3.0, m)
        dt = T * rng.uniform(-1.0, 15.0, m)
        on_arrival, delay = bool(k % 2), k % 3
        args = (x[0], x[1], x[2], stamp, dt, x[3], x[4], x[5])
        outs = [(np.empty(m), np.empty((3, m))) for _ in range(2)]
        for fn, (qo, ro) in zip((fast, plain), outs):
            fn(*args, qo, ro, 0.0 if on_arrival else T, on_arrival, 2 * T, 1.0, 0.4 * T, k % 4 == 1, delay,
               not on_arrival, T, 10 * T)
        assert np.array_equal(outs[0][0], outs[1][0]) and np.array_equal(outs[0][1], outs[1][1]), k
    law = LawInputs(0.0, on_arrival=True, max_lead=2 * T)
    est = _kalman(1)
    est.reset(np.zeros((3, 2)))
    q = np.broadcast_to(np.array([0.1, 0.2]), (3, 2))              # read-only, a batch
    q_law, ref_law = law(est, q, np.zeros((3, 2)), np.ones((3, 2)), Reference(np.zeros(2), [1, 2], np.zeros(2)),
                         np.full((3, 2), T), np.full((3, 2), 1.0 - T), 1.0, 1.0)
    assert q_law.shape == (3, 2) and ref_law.q.shape == (2,)
    if hasattr(law._kernel, "signatures"):
        assert len(law._kernel.signatures) == 1


def _kalman(delay: int):
    cfg = EstimationConfig(method="kalman", torque_delay=delay,
                           kalman=KalmanConfig(bandwidth_hz=(70.0,), torque_input=True, inertia=(0.5, 0.2)))
    return make_estimator(cfg, T)


def test_a_torque_driven_observer_carries_its_own_part_and_the_predictor_only_the_rest():
    """A free joint under a known torque: the observer with torque_delay 1 has carried its estimate
    one interval with the torque it knows; the law's position over one interval is that estimate,
    over 1.5 intervals that estimate carried half an interval more."""
    est = _kalman(1)
    J, tau = np.array([0.5, 0.2]), np.array([0.1, -0.05])
    est.reset(np.zeros(2))
    q, v = np.zeros(2), np.zeros(2)
    hist = [np.zeros(2)]
    for _ in range(300):                        # the sample lags the torque by one interval
        applied = hist.pop(0)
        q = q + v * T + 0.5 * applied / J * T * T
        v = v + applied / J * T
        hist.append(tau)
        qd, qdd = est.update(q, None, tau)
    ref = Reference(np.zeros(2), np.zeros(2), np.zeros(2))
    q1, _ = LawInputs(T)(est, q, qd, qdd, ref)
    np.testing.assert_allclose(q1, est.q, rtol=0, atol=1e-15)
    q_true_next = q + v * T + 0.5 * tau / J * T * T
    assert np.all(np.abs(q1 - q_true_next) < 1e-7)      # the state where the next torque acts
    q15, _ = LawInputs(1.5 * T)(est, q, qd, qdd, ref)
    np.testing.assert_allclose(q15, est.q + 0.5 * T * qd + 0.125 * T * T * qdd, rtol=0, atol=1e-15)
    # on arrival, the torque acting sooner than the observer's interval: a step back from its
    # carried estimate; on a periodic SYNC the carried estimate
    on_arrival = LawInputs(0.0, on_arrival=True, max_lead=2 * T)
    q05, _ = on_arrival(est, q, qd, qdd, ref, np.full(2, T), np.full(2, 1.0 - 0.5 * T), 1.0)
    np.testing.assert_allclose(q05, est.q - 0.5 * T * qd + 0.125 * T * T * qdd, rtol=0, atol=1e-15)
    q05, _ = LawInputs(0.5 * T)(est, q, qd, qdd, ref)
    np.testing.assert_array_equal(q05, est.q)
    # across a gap the observer carried one period, not the gap
    q_gap, _ = on_arrival(est, q, qd, qdd, ref, np.full(2, 50 * T), np.full(2, 1.0 - 1.5 * T), 1.0)
    np.testing.assert_allclose(q_gap, est.q + 0.5 * T * qd + 0.125 * T * T * qdd, rtol=0, atol=1e-15)


def test_the_reference_is_led_from_its_own_instant_not_the_samples():
    """A sample 0.6 T old (an MIT reply: the state when the previous command arrived) and a reference
    sampled 0.1 T before the command (the cycle's time): the state is carried 0.6 T, the reference
    0.1 T, to the same instant. A study's sensor delay: the reference (sampled now) is not led."""
    law = LawInputs(0.0, on_arrival=True, max_lead=2 * T)
    q, qd, qdd = np.zeros(2), np.ones(2), np.zeros(2)
    ref = Reference(np.zeros(2), np.full(2, 2.0), np.zeros(2))
    q_law, ref_law = law(None, q, qd, qdd, ref, None, np.full(2, 1.0 - 0.6 * T), 1.0, 1.0 - 0.1 * T)
    np.testing.assert_allclose(q_law, 0.6 * T, rtol=1e-9)
    np.testing.assert_allclose(ref_law.q, 2.0 * 0.1 * T, rtol=1e-9)
    _, ref_study = LawInputs(T, ref_lead=0.0)(None, q, qd, qdd, ref)
    np.testing.assert_array_equal(ref_study.q, ref.q)


@pytest.mark.parametrize("at_sync", [True, False])
def test_the_estimate_stage_leads_by_the_protocols_delay(at_sync):
    """CiA 402 on a periodic SYNC: a fixed lead of the feedback delay; a command that acts on
    arrival: the state from the sample's stamp to now, the reference from the cycle's instant to
    now. `predict: false`: the sample and its reference."""
    cfg = controller_cfg("pid_nftsm_robot").estimation
    assert cfg.predict
    stage = EstimateStage(cfg, T, 2, np.array([0.15, 0.09]), torque_lag=1, acts_at_sync=at_sync)
    rec = CycleRecord(2, T)
    rec.q[:], rec.qd[:], rec.qdd[:] = 0.1, 0.5, 0.0
    rec.stamp[:] = 2.0 - 0.6 * T
    stage.est.reset(rec.q.copy(), rec.qd.copy())
    rec.ref = Reference(np.zeros(2), np.full(2, 1.0), np.zeros(2))
    _, ref = stage.law_inputs(rec, 2.0, 2.0 - 0.2 * T)
    np.testing.assert_allclose(ref.q, np.full(2, T if at_sync else 0.2 * T))
    off = EstimateStage(dataclasses.replace(cfg, predict=False), T, 2, np.array([0.15, 0.09]), torque_lag=1)
    q, ref = off.law_inputs(rec, 2.0)
    assert q is rec.q and ref is rec.ref


@pytest.mark.parametrize("at_sync", [True, False])
def test_samples_close_together_keep_their_spacing_only_where_the_loop_triggers_them(at_sync):
    """Two samples 0.1 T apart: MIT's replies (triggered by the loop's commands, stamped at their
    instant) are that far apart; TPDOs of a periodic SYNC read in a burst are a period apart
    whatever their receive stamps say."""
    cfg = controller_cfg("pid_nftsm_robot").estimation
    stage = EstimateStage(cfg, T, 2, np.array([0.15, 0.09]), torque_lag=1, acts_at_sync=at_sync)
    rec = CycleRecord(2, T)
    stage.reset(np.zeros(2), np.full(2, 1.0))
    rec.q_raw[:], rec.stamp[:], rec.fresh[:] = 1e-4, 1.0 + 0.1 * T, True
    stage.update(rec, np.zeros(2))
    np.testing.assert_allclose(rec.dt, T if at_sync else 0.1 * T)


def _odrive_torques(shift: float, offset_known: bool, cycles: int = 300) -> np.ndarray:
    """Torques of a lockstep ODrive run (its sample a fraction of a period old when the torque acts)
    whose frames carry stamps `shift` seconds off the loop's clock (python-can's epoch stamps against
    the monotonic clock, on a real bus), the loop told the offset or not."""
    L = launch(lockstep_run("odrive"))
    try:
        def restamp(channel, msg):
            msg.timestamp += shift
            return msg
        L.sims[0].frame_hooks.append(restamp)
        L.loop._stamp_offset_of = (lambda: shift) if offset_known else None
        L.loop.start()
        L.loop.begin()
        out = []
        for _ in range(cycles):
            L.loop.cycle()
            out.append(L.loop.rec.tau.copy())
        assert L.loop.safety.fault is None
        return np.array(out)
    finally:
        L.loop.stop()
        L.close()


def test_the_horizon_is_measured_on_the_stamps_clock():
    """A command's instant and a sample's stamp are compared on one clock: the same run with its
    frames stamped on a clock 1000 s off gives the same torques when the loop knows the offset,
    and others (no prediction: the horizon clipped to 0) when it does not."""
    same = _odrive_torques(0.0, False)
    np.testing.assert_allclose(_odrive_torques(1000.0, True), same, rtol=0, atol=1e-6)
    assert np.abs(_odrive_torques(1000.0, False) - same).max() > 1e-3


def test_a_lockstep_run_keeps_one_signature_of_every_estimation_kernel():
    """MIT (a torque-driven Kalman filter carried over one interval, the predictor on arrival): the
    arrays the loop passes are those the kernels were compiled for at construction."""
    pytest.importorskip("numba")
    L = launch(lockstep_run("mit"))
    try:
        L.loop.start()
        L.loop.begin()
        for _ in range(200):
            L.loop.cycle()
        stage = L.loop.estimate
        assert stage.est.torque_delay == 1 and stage.law.on_arrival and L.loop.safety.fault is None
        for kernel in (stage._prepare, stage.est._step, carry_delayed, stage.law._kernel):
            assert len(kernel.signatures) == 1, kernel
    finally:
        L.loop.stop()
        L.close()


def test_arrays_that_do_not_fit_together_are_refused_not_read_past():
    """The kernel reads and writes by index: a mis-sized input is an error naming the sizes (not a read
    past an array's end), and a reference led by the samples' horizons must have their size."""
    law = LawInputs(0.0, on_arrival=True, max_lead=2 * T)
    ref = Reference(np.zeros(2), np.zeros(2), np.zeros(2))
    with pytest.raises(ValueError, match="do not fit"):
        law.flat(None, np.zeros(2), np.zeros(1), np.zeros(2), np.zeros(2), True, np.zeros(2), ref, 1.0, 1.0)
    with pytest.raises(ValueError, match="led by their horizons"):
        law.flat(None, np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), True, np.zeros(3), ref, 1.0, None)
    q_law, _ = law.flat(None, np.zeros(3), np.ones(3), np.zeros(3), np.zeros(3), True, np.full(3, 1.0 - T), ref,
                        1.0, 1.0)
    np.testing.assert_allclose(q_law, T)                  # other sizes, then fitting ones: outputs refitted
