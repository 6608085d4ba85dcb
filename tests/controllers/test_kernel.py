"""Each law is one kernel over rows (cdr_rt.controllers.kernel): its layouts come from the declared
names, a batch runs the same code as one robot bit for bit, the kernel's state is the controller's,
and without numba the same kernel runs as plain Python with the same numbers."""

import dataclasses

import numpy as np
import pytest

from cdr_rt.config import load_run
from cdr_rt.controllers import REGISTRY, Measurement, Reference, make_controller
from cdr_rt.controllers.kernel import HAVE_NUMBA, TDE_PARAMS, TDE_STATE
from cdr_rt.estimation import make_estimator
from cdr_rt.reference.trajectory import Trajectory
from sim_bus.plant import Plant

from helpers import CONFIGS, controller_cfg, lockstep_run

CONTROLLERS = ("pid_nftsm_robot", "pid_nftsm", "wang_nftsm", "van_pid_nftsm", "van_pid_nftsm_robot", "tde_pd", "pid")


def test_the_layouts_are_the_declarations():
    """Columns 0.. in declared order, the shared TDE columns first; the state names and internals
    the rest of the code reads are the layouts' names; every adaptive gain is a state column."""
    for name, cls in REGISTRY.items():
        for lay in (cls.P, cls.S, cls.O):
            assert tuple(lay) == tuple(range(len(lay))), name
        assert cls.P._fields[:len(TDE_PARAMS)] == TDE_PARAMS and cls.S._fields[:len(TDE_STATE)] == TDE_STATE
        assert cls._state_names == cls.S._fields[len(TDE_STATE):] and cls.internal_names == cls.O._fields[1:]
        assert set(cls.gain_bounds) <= set(cls._state_names) and (cls.adaptive_gain in (None, *cls.internal_names))
        assert cls.tde_estimate in (None, *cls.internal_names) and cls.sliding_variable in (None, *cls.internal_names)


def _case1(name, seconds, ctrls):
    """Closed loop on the plant, case 1, driven by ctrls[0]; every controller is fed the same
    measurement (the TDE lag of a CiA 402 drive, now and then a 'hold' as across a feedback gap),
    the applied torque rate-limited to 2 N m per period (binds in the start transient, so the
    anti-windup's branches run). Returns per controller the torques and internals of every period."""
    run = load_run(CONFIGS / "runs" / "study_case1.yaml", {"controller": f"../controllers/{name}.yaml"})
    T, n = run.loop.period, run.n_joints
    plant = Plant.from_config(run.robot.plant, n, T)
    plant.set_disturbance(run.case.disturbance)
    init = run.case.initial
    plant.reset(np.radians(init.q_deg), np.radians(init.qd_deg_s), np.radians(init.motor_deg))
    traj = Trajectory(run.case.reference, n, T)
    est = make_estimator(run.controller.estimation, T, mbar=ctrls[0].p.get("mbar"))
    q = plant.measure()[0]
    est.reset(q, np.radians(init.qd_deg_s))
    tau = np.zeros(n)
    for c in ctrls:
        c.reset(Measurement(q, est.qd, est.qdd, tau), traj.sample(0.0), tau)
    seen: list[list] = [[] for _ in ctrls]
    limited = 0
    for k in range(int(seconds / T)):
        if k:
            q = plant.measure()[0]
            est.update(q, None, tau)
        m = Measurement(q, est.qd, est.qdd, tau, np.array([k % 997 == 0, k % 1499 == 0]))
        r = traj.sample(k * T)
        outs = [c.update(m, r) for c in ctrls]
        for s, c, t in zip(seen, ctrls, outs):
            s.append(np.concatenate([t, *(np.asarray(v) for v in c.internals.values())]))
        tau = np.clip(outs[0], tau - 2.0, tau + 2.0)
        limited += int(np.any(tau != outs[0]))
        plant.apply(tau)
        plant.advance()
    assert limited > 0
    return [np.array(s) for s in seen], run


@pytest.mark.skipif(not HAVE_NUMBA, reason="compares the compiled kernel with its plain-Python run")
@pytest.mark.parametrize("name", CONTROLLERS)
def test_the_kernel_as_plain_python_gives_the_compiled_numbers(name, monkeypatch):
    """What runs without numba: the same kernel's Python function (py_func), 1 s of case 1."""
    run = load_run(CONFIGS / "runs" / "study_case1.yaml", {"controller": f"../controllers/{name}.yaml"})
    compiled = make_controller(run.controller, run.loop.period, torque_lag=1)
    cls = type(compiled)
    plain_cls = type("Plain" + cls.__name__, (cls,), {"kernel": staticmethod(cls.kernel.py_func)})
    plain = plain_cls(compiled.p, compiled.period, compiled.estimation, torque_lag=1)
    (a, b), _ = _case1(name, 1.0, [compiled, plain])
    assert np.array_equal(a, b)


@pytest.mark.parametrize("name", ("pid_nftsm", "van_pid_nftsm", "pid"))
def test_a_batch_is_its_robots_bit_for_bit_through_the_loop(name):
    """Three parameter sets in one batch (B, n) against three single robots, 2 s of case 1."""
    base = controller_cfg(name)
    key = "kp" if name == "pid" else "mbar"
    cfgs = [dataclasses.replace(base, gains=dataclasses.replace(base.gains, **{key: (v, v * 1.5)}))
            for v in ((100.0, 200.0, 300.0) if key == "kp" else (0.1, 0.15, 0.2))]
    singles = [make_controller(c, 0.001) for c in cfgs]
    batch = make_controller(cfgs, 0.001)
    rng = np.random.default_rng(4)
    z = np.zeros((3, 2))
    m0 = Measurement(rng.normal(0, 0.1, (3, 2)), z, z, z)
    r0 = Reference(z, z, z)
    batch.reset(m0, r0, z + 1.0)
    for i, s in enumerate(singles):
        s.reset(Measurement(m0.q[i], z[i], z[i], z[i]), Reference(z[i], z[i], z[i]), z[i] + 1.0)
    for k in range(300):
        q, qd, qdd, tau = (rng.normal(0, s, (3, 2)) for s in (0.1, 1.0, 10.0, 5.0))
        hold = np.array([[k % 7 == 0, False]] * 3)
        r = Reference(rng.normal(0, 0.1, 2), rng.normal(0, 1, 2), rng.normal(0, 10, 2))   # one reference, broadcast
        tb = batch.update(Measurement(q, qd, qdd, tau, hold), r)
        for i, s in enumerate(singles):
            ts = s.update(Measurement(q[i], qd[i], qdd[i], tau[i], hold[i]), r)
            assert np.array_equal(tb[i], ts)
            assert all(np.array_equal(batch.internals[key][i], v) for key, v in s.internals.items())


def test_state_writes_reach_the_kernel_and_bounds_are_watched():
    run = lockstep_run("cia402")
    c = make_controller(run.controller, 0.001)
    z = np.zeros(2)
    c.reset(Measurement(z, z, z, z), Reference(z, z, z), z)
    assert c.gains_out_of_bounds() == []
    c.k3hat = np.array([1e3, 1.0])                 # as if a bug pushed it out
    assert c.gains_out_of_bounds() == ["k3hat"] and c.kernel_state[0, c.S.k3hat] == 1e3
    c.update(Measurement(z, z, z, z), Reference(z, z, z))
    assert c.internals["k3hat"][0] <= c.p["k3max"][0]      # the kernel read the written state (eq 14 pushes it in)
    c.int_s = np.array([np.nan, 0.0])
    c.update(Measurement(z, z, z, z), Reference(z, z, z))
    assert not c.internals_finite()


def test_the_loop_key_lean_is_still_accepted_and_runs_the_same_law(launched):
    runs = {}
    for flag in (True, False):
        L = launched("cia402", **{"loop.lean": flag})
        L.loop.start()
        L.loop.run(duration=1.5)
        runs[flag] = np.array(L.loop.tracking()["rms_deg_after_1s"])
        L.loop.stop()
        L.close()
    assert np.array_equal(runs[True], runs[False]), runs
