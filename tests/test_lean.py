"""The lean path (one compiled call per cycle) equals the numpy path the studies use, to 1e-12."""

import numpy as np
import pytest

from cdr_rt.config import load_run
from cdr_rt.controllers import Measurement, Reference, make_controller
from cdr_rt.controllers.lean import HAVE_NUMBA, LeanController, lean
from cdr_rt.estimation import make_estimator
from cdr_rt.reference.trajectory import Trajectory
from cdr_rt.rt.safety import GAIN_BOUNDS, Safety
from sim_bus.plant import Plant

from helpers import CONFIGS, lockstep_run

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="the lean path needs numba (the 'sim' extra)")

CONTROLLERS = ("pid_nftsm_robot", "pid_nftsm", "wang_nftsm", "van_pid_nftsm", "van_pid_nftsm_robot", "tde_pd", "pid")


@pytest.mark.parametrize("name", CONTROLLERS)
def test_lean_and_numpy_paths_give_the_same_torques_over_a_whole_case1_run(name):
    """Closed loop on the plant, 20 s of case 1, driven by the numpy controller; the lean one is fed
    the same measurement every period (with the TDE lag a CiA 402 drive needs, and now and then a
    'hold' as across a feedback gap). The applied torque is rate-limited to 2 N m per period, which
    binds in the start transient, so the anti-windup's branches run on both paths. Every torque and
    every internal agrees to 1e-12."""
    run = load_run(CONFIGS / "runs" / "study_case1.yaml", {"controller": f"../controllers/{name}.yaml"})
    assert run.controller.type == name.removesuffix("_robot")
    T, n = run.loop.period, run.n_joints
    ref_ctrl = make_controller(run.controller, T, torque_lag=1)
    fast = lean(make_controller(run.controller, T, torque_lag=1), n)
    assert isinstance(fast, LeanController)
    plant = Plant.from_config(run.robot.plant, n, T)
    plant.set_disturbance(run.case.disturbance)
    init = run.case.initial
    plant.reset(np.radians(init.q_deg), np.radians(init.qd_deg_s), np.radians(init.motor_deg))
    traj = Trajectory(run.case.reference, n, T)
    est = make_estimator(run.controller.estimation, T, mbar=ref_ctrl.p.get("mbar"))
    q = plant.measure()[0]
    est.reset(q, np.radians(init.qd_deg_s))
    tau = np.zeros(n)
    m0 = Measurement(q, est.qd, est.qdd, tau)
    ref_ctrl.reset(m0, traj.sample(0.0), tau)
    fast.reset(m0, traj.sample(0.0), tau)
    worst, worst_int = 0.0, 0.0
    limited = 0
    for k in range(int(run.case.duration / T)):
        if k:
            q = plant.measure()[0]
            est.update(q, None, tau)
        hold = np.array([k % 997 == 0, k % 1499 == 0])
        m = Measurement(q, est.qd, est.qdd, tau, hold)
        r = traj.sample(k * T)
        tau_ref = ref_ctrl.update(m, r)
        tau_fast = fast.update(m, r)
        worst = max(worst, float(np.abs(tau_ref - tau_fast).max()))
        for key, v in fast.internals.items():
            worst_int = max(worst_int, float(np.abs(np.asarray(ref_ctrl.internals[key]) - v).max()))
        tau = np.clip(tau_ref, tau - 2.0, tau + 2.0)     # the torque applied (what tau_last says next)
        limited += int(np.any(tau != tau_ref))
        plant.apply(tau)
        plant.advance()
    assert worst <= 1e-12 and worst_int <= 1e-12, (worst, worst_int)
    assert limited > 0
    assert np.all(np.abs(np.degrees(traj.sample(k * T).q - plant.q[0])) < 5.0)     # it really tracked


def test_the_loop_runs_the_lean_path_and_it_tracks_as_the_numpy_path(launched):
    runs = {}
    for flag in (True, False):
        L = launched("cia402", **{"loop.lean": flag})
        L.loop.start()
        L.loop.run(duration=3.0)
        runs[flag] = np.array(L.loop.tracking()["rms_deg_after_1s"])
        assert isinstance(L.loop.ctrl, LeanController) == flag
        L.loop.stop()
        L.close()
    assert np.allclose(runs[True], runs[False], rtol=1e-6, atol=1e-9), runs


def test_state_writes_reach_the_kernel_and_bounds_are_watched():
    run = lockstep_run("cia402")
    fast = lean(make_controller(run.controller, 0.001), 2)
    m = Measurement(np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2))

    r = Reference(np.zeros(2), np.zeros(2), np.zeros(2))
    fast.reset(m, r, np.zeros(2))
    assert fast.gains_out_of_bounds() == []
    fast.k3hat = np.array([1e3, 1.0])                 # as if a bug pushed it out
    assert fast.gains_out_of_bounds() == ["k3hat"]
    assert fast.adaptive_gain == "k3hat" and fast.label == "proposed"   # the declarations pass through


def _guarded_run(launched, fast: bool) -> tuple[np.ndarray, dict, int, tuple]:
    """3000 lockstep cycles with limits that bind, then a corrupted state."""
    L = launched("cia402")
    s = L.loop.safety
    s.fast = fast
    # a torque clamp on the shoulder, a rate limit on the elbow and a soft limit the shoulder's
    # reference runs into (case 1 rises to 40 deg)
    s.tau_max[0], s._neg_tau_max[0] = 25.0, -25.0
    s.dtau_max[1], s._rate_limits = 0.3, True
    s.soft_max[0], s.q_max[0] = np.radians(30.0), np.radians(35.0)
    L.loop.start()
    L.loop.begin()
    taus = []
    for _ in range(3000):
        L.loop.cycle()
        taus.append(L.loop.rec.tau.copy())
    assert s.fault is None
    counters, total = s.counters(), s.clamped_total
    L.loop.ctrl.int_s = np.array([np.nan, 0.0])   # as if a bug had corrupted the law's state
    L.loop.cycle()
    f = s.fault
    assert f is not None
    L.loop.stop()
    L.close()
    return np.array(taus), counters, total, (f.cause, f.detail, f.cycle)


def test_the_compiled_safety_guards_clamp_count_and_fault_as_the_numpy_stages(launched):
    """Safety.state_ok / .torque_ok (the lean path's common case in one compiled call each) and the
    numpy stages give the same torque every cycle, the same counters, and the same fault."""
    fast, slow = _guarded_run(launched, True), _guarded_run(launched, False)
    assert np.array_equal(fast[0], slow[0])
    c = fast[1]
    assert c["torque_clamped"][0] > 0 and c["torque_rate_limited"][1] > 0 and c["reference_clamped"][0] > 0, c
    assert fast[1:] == slow[1:] and fast[3][0] == "nonfinite_internal"


def test_the_compiled_torque_guard_leaves_a_gain_out_of_bounds_to_the_diagnosis():
    run = lockstep_run("cia402")
    safety = Safety(run.robot.joints, run.safety, 0.001)
    ctrl = lean(make_controller(run.controller, 0.001), 2)
    z = np.zeros(2)
    ctrl.reset(Measurement(z, z, z, z), Reference(z, z, z), z)
    ctrl.update(Measurement(z, z, z, z, np.zeros(2, dtype=bool)), Reference(z, z, z))
    tau = ctrl.kernel_out[:, 0].copy()
    assert safety.torque_ok(ctrl, tau) is not None
    ctrl.k3hat = np.array([1e3, 1.0])
    last = safety.last_tau.copy()
    assert safety.torque_ok(ctrl, tau) is None and np.array_equal(safety.last_tau, last)   # nothing changed
    safety.check_controller(ctrl, 7, 0.007)
    assert safety.fault is not None and safety.fault.cause == GAIN_BOUNDS
