"""Anti-windup of the integral laws under the safety stage's torque limits (controllers.base.integrate,
limit_direction): a limit that binds in the start transient leaves no wound-up integral or adaptive
gain behind, and where no limit binds the law is the paper's, bit for bit."""

import dataclasses

import numpy as np
import pytest

from cdr_rt.controllers import REGISTRY, Measurement, Reference
from cdr_rt.controllers.base import params_as_arrays
from cdr_rt.service.launch import launch

from helpers import controller_cfg, lockstep_run

T = 0.001
DURATION = 1.5          # s; the clamp stops binding before 0.9 s
SETTLED_FROM = 1.0      # s
SETTLED_DEG = 0.05      # the accuracy goal's max after 1 s (docs/accuracy.md)
# The shoulder needs up to ~12.5 N m in the first second of case 1 and ~85 N m at the very start: a
# 12 N m clamp binds for the first ~0.6 s, then tracking is possible again. The elbow's rate limit of
# 0.2 N m per period binds in the start transient (the law asks up to 6 N m per period there). The
# start asks ~7x the clamp: the fault ratio (a torque far beyond the limit is a fault) is raised.
LIMITS = {"robot.joints.0.limits.torque": 12.0, "robot.joints.1.limits.torque_rate": 200.0,
          "safety.torque_fault_ratio": 10.0}


def _run(**overrides) -> dict:
    L = launch(lockstep_run("cia402", **LIMITS, **overrides))
    try:
        loop = L.loop
        loop.start()
        loop.begin()
        e, k3, clamped_at = [], [], None
        for k in range(int(round(DURATION / loop.T))):
            loop.cycle()
            assert loop.safety.fault is None, loop.safety.fault
            e.append(np.degrees(loop.rec.ref.q - loop.rec.q))
            k3.append(np.array(loop.ctrl.k3hat))
            if k == int(round(SETTLED_FROM / loop.T)):
                clamped_at = loop.safety.counters()
        return {"e": np.abs(np.array(e)), "k3": np.array(k3), "at_1s": clamped_at, "end": loop.safety.counters()}
    finally:
        L.loop.stop()
        L.close()


@pytest.fixture(scope="module")
def runs():
    return {"fixed": _run(), "without": _run(**{"controller.gains.anti_windup": False})}


def _settles(r: dict) -> bool:
    """Tracking within the goal's max from 1 s on, and the adaptive gain not wound up (the start
    transient without limits takes k3hat to ~3)."""
    after = r["e"][int(SETTLED_FROM / T):]
    return bool(after.max() <= SETTLED_DEG and r["k3"].max() <= 4.0)


def test_a_torque_clamp_and_rate_limit_binding_at_the_start_leave_the_default_law_settled(runs):
    r = runs["fixed"]
    assert r["end"]["torque_clamped"][0] > 100 and r["end"]["torque_rate_limited"][1] > 10, r["end"]
    assert r["end"]["torque_clamped"] == r["at_1s"]["torque_clamped"]      # the clamp let go before 1 s
    assert _settles(r), (r["e"][int(SETTLED_FROM / T):].max(axis=0), r["k3"].max(axis=0))


def test_without_the_anti_windup_the_same_run_winds_up(runs):
    """The same run with `anti_windup: false`: int_reach and k3hat wind up while the shoulder is
    clamped, and the error overshoots long after the clamp lets go (measured: 0.47 deg in 1-2 s,
    k3hat 15; with the fix 0.009 deg, k3hat 1.7)."""
    r = runs["without"]
    assert r["end"]["torque_clamped"][0] > 100
    assert not _settles(r)
    assert r["e"][int(SETTLED_FROM / T):, 0].max() > 4 * SETTLED_DEG


def _closed_loop(c, steps: int, limit: float | None):
    """A unit-inertia joint pair under the law, the applied torque clamped to +-limit."""
    q, qd = np.zeros(2), np.zeros(2)
    tau_applied = np.zeros(2)
    c.reset(Measurement(q, qd, np.zeros(2), tau_applied), Reference(q, qd, qd), tau_applied)
    out = []
    for k in range(steps):
        t = k * T
        r = Reference(np.full(2, 0.3 * (1 - np.cos(np.pi * t))), np.full(2, 0.3 * np.pi * np.sin(np.pi * t)),
                      np.full(2, 0.3 * np.pi ** 2 * np.cos(np.pi * t)))
        qdd = tau_applied / 0.5 - 2.0
        tau = c.update(Measurement(q.copy(), qd.copy(), qdd, tau_applied.copy()), r)
        tau_applied = tau if limit is None else np.clip(tau, -limit, limit)
        qd = qd + T * (tau_applied / 0.5 - 2.0)
        q = q + T * qd
        out.append((np.array(tau, copy=True), np.array(c.internals["int_reach"] if "int_reach" in c.internals
                                                       else c.internals["k4hat"], copy=True)))
    return out


@pytest.mark.parametrize("name", ("pid_nftsm", "van_pid_nftsm"))
def test_where_no_limit_binds_the_anti_windup_changes_nothing(name):
    cfg = controller_cfg(name)
    make = REGISTRY[name]
    on = _closed_loop(make(params_as_arrays(cfg.gains), T, cfg.estimation), 800, None)
    off = _closed_loop(make(params_as_arrays(dataclasses.replace(cfg.gains, anti_windup=False)), T,
                            cfg.estimation), 800, None)
    assert all(np.array_equal(a[0], b[0]) for a, b in zip(on, off))


@pytest.mark.parametrize("name", ("pid_nftsm", "van_pid_nftsm"))
def test_under_a_clamp_the_integrals_stop_growing_into_it(name):
    """Clamped to 1.5 N m (gravity alone takes 1 N m), the law asks for more than it gets: with the
    anti-windup its reaching integral (int_reach) or adaptive gain (k4hat) stays far below the
    unprotected law's."""
    cfg = controller_cfg(name)
    make = REGISTRY[name]
    on = _closed_loop(make(params_as_arrays(cfg.gains), T, cfg.estimation), 800, 1.5)
    off = _closed_loop(make(params_as_arrays(dataclasses.replace(cfg.gains, anti_windup=False)), T,
                            cfg.estimation), 800, 1.5)
    assert np.abs(off[-1][0]).max() > 1.5                           # the limit binds
    assert np.abs(on[-1][1]).max() < 0.5 * np.abs(off[-1][1]).max()
