"""A robot that comes back safely: requests with one answer, a start and a reset from where the robot
stands, and the loop's clock across a reset (lockstep, every protocol)."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from cdr_rt.config import load_section
from cdr_rt.reference.join import Joined, plan_duration
from cdr_rt.reference.setpoints import Limits, SetpointCommands, SetpointSource
from cdr_rt.reference.trajectory import ReferenceConfig, Trajectory
from cdr_rt.rt.requests import Inbox, Request, State
from cdr_rt.service.daemon import Daemon

from helpers import CONFIGS, started

PROTOCOLS = ("cia402", "mit", "odrive")
TDE_PD = str(CONFIGS / "controllers" / "tde_pd_robot.yaml")


def cycles(L, n: int) -> None:
    for _ in range(n):
        L.loop.cycle()


def trip(L, why: str = "a test fault") -> None:
    """Latch a fault as a watchdog would, and run the cycle that reacts to it."""
    L.loop.safety.trip("stale_feedback", 0, why, L.loop.k, L.loop.rec.t)
    cycles(L, 1)


# ------------------------------------------------------------------ requests: one answer each

def test_a_request_is_applied_once_or_dropped_never_both():
    rec = type("Rec", (), {"k": 7})()
    applied = []
    req = Request("swap", lambda r: applied.append(r.k) or {"x": 1})
    assert req.run(rec) and req.state is State.APPLIED and req.cycle == 7 and applied == [7]
    assert not req.drop("too late") and not req.run(rec) and applied == [7]
    assert req.answer() == {"ok": True, "applied": True, "cycle": 7, "x": 1}
    late = Request("swap", lambda r: applied.append(r.k))
    assert late.wait(0.01, lambda: "the loop is faulted") is State.DROPPED
    assert not late.run(rec) and applied == [7]                    # withdrawn: the loop never applies it
    assert late.answer() == {"ok": False, "applied": False, "error": "not applied: the loop is faulted"}
    failing = Request("swap", lambda r: 1 / 0)
    assert not failing.run(rec) and failing.state is State.DROPPED and "ZeroDivisionError" in failing.reason


def test_a_withdrawal_racing_the_control_thread_has_one_winner():
    """Whatever the interleaving, the requester's answer says what the loop did."""
    rec = type("Rec", (), {"k": 1})()
    for _ in range(200):
        ran: list[int] = []
        req = Request("setpoint", ran.append)
        t = threading.Thread(target=req.run, args=(rec,))
        t.start()
        state = req.wait(0.0)
        t.join()
        assert (state is State.APPLIED) == bool(ran) and req.state is state


def test_the_inbox_supersedes_swaps_and_queues_setpoints():
    box = Inbox()
    a, b = Request("swap", lambda r: None), Request("swap", lambda r: None)
    s1, s2 = Request("setpoint", lambda r: None), Request("setpoint", lambda r: None)
    box.put(a, supersede=True)
    box.put(s1)
    box.put(b, supersede=True)
    box.put(s2)
    assert a.state is State.DROPPED and "superseded" in a.reason
    assert box.take(("setpoint",)) == [s1, s2] and box.take(("swap",)) == [b] and not box.pending
    box.put(Request("swap", lambda r: None))
    assert [r.state for r in box.drop_all("stopped")] == [State.DROPPED] and not box.pending


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_a_swap_refused_while_faulted_is_not_applied_after_the_reset(launched, protocol):
    L = started(launched, protocol)
    loop = L.loop
    cycles(L, 200)
    trip(L)
    d = Daemon(None, loop.run_cfg)
    d.loop = loop
    before = (loop.controller_cfg.type, loop.swaps)
    reply = d.swap(TDE_PD)
    assert reply["ok"] is False and reply["applied"] is False and "faulted" in reply["error"]
    assert "reset" in loop.reset_fault()
    cycles(L, 300)
    assert (loop.controller_cfg.type, loop.swaps) == before and loop.safety.fault is None
    assert d.swap_log == []


@pytest.mark.parametrize("kind", ["swap", "reference"])
def test_a_request_pending_when_a_fault_latches_is_dropped(launched, kind):
    """Accepted into the inbox, then the fault comes before the cycle boundary: it is dropped, with why."""
    L = started(launched)
    loop = L.loop
    cycles(L, 100)
    before = (loop.controller_cfg.type, loop.swaps, loop.traj)
    if kind == "swap":
        req = loop.request_swap(load_section("controller", TDE_PD, 2))
    else:
        req = loop.set_reference(SetpointSource(Limits.of(loop.run_cfg.robot.joints, loop.run_cfg.setpoints),
                                                loop.T, 0.5))
    assert req.state is State.PENDING
    trip(L)
    assert req.state is State.DROPPED and "faulted (stale_feedback)" in req.reason
    loop.reset_fault()
    cycles(L, 100)
    assert (loop.controller_cfg.type, loop.swaps) == before[:2]
    assert not isinstance(loop.traj, SetpointSource)


def test_setpoints_refused_while_faulted_are_not_applied_after_the_reset(launched):
    L = started(launched)
    loop = L.loop
    cycles(L, 100)
    d = Daemon(None, loop.run_cfg)
    d.loop = loop
    cmds = SetpointCommands(loop.run_cfg)
    trip(L)
    reply = cmds.setpoint(d, {"cmd": "setpoint", "q_deg": {"shoulder": 30.0}})
    assert reply["ok"] is False and "faulted" in reply["error"]
    reply = cmds.trajectory(d, {"cmd": "trajectory", "waypoints": [{"t": 1.0, "q_deg": [10.0, 10.0]}]})
    assert reply["ok"] is False and "faulted" in reply["error"]
    loop.reset_fault()
    cycles(L, 500)
    assert not isinstance(loop.traj, SetpointSource) and cmds.setpoints is None


def test_a_cancelled_call_is_never_run(launched):
    """A reset whose caller gave up (the daemon's deadline) is withdrawn, not run later."""
    L = started(launched)
    ran = []
    fut = L.loop.call_in_loop(lambda: ran.append(1))
    assert fut.cancel()
    cycles(L, 3)
    assert ran == []
    fut = L.loop.call_in_loop(lambda: ran.append(2) or "done")
    cycles(L, 1)
    assert ran == [2] and fut.result() == "done"


# ------------------------------------------------------------------ the start from where the robot stands

def test_the_planned_transition_keeps_every_limit():
    lim = Limits(np.radians([-115.0, -145.0]), np.radians([115.0, 145.0]), np.radians([60.0, 60.0]),
                 np.radians([240.0, 240.0]), 20.0)
    q0, v0 = np.radians([30.0, -20.0]), np.radians([-20.0, 5.0])
    q1, v1, a1 = np.zeros(2), np.zeros(2), np.radians([49.3, 49.3])
    h = plan_duration(q0, v0, q1, v1, a1, lim, 0.01)
    assert h is not None
    ref = Trajectory(ReferenceConfig(amplitude_deg=0.0), 2, 0.001)     # a motion that stays at 0
    j = Joined(ref, lim, 0.001, (math.radians(1.0), math.radians(30.0)))
    plan = j.start(0.0, q0, v0)
    assert plan["transition"] and abs(plan["duration_s"] - math.ceil(h / 0.001) * 0.001) < 1e-12
    t = np.arange(0.0, plan["duration_s"] + 1e-9, 0.001)
    refs = [j.sample(x) for x in t]
    q = np.array([r.q for r in refs])
    v = np.array([r.dq for r in refs])
    a = np.array([r.ddq for r in refs])
    np.testing.assert_allclose(q[0], q0, atol=1e-12)
    np.testing.assert_allclose(v[0], v0, atol=1e-12)
    assert (np.abs(v) <= lim.v_max * (1 + 1e-6)).all() and (np.abs(a) <= lim.a_max * (1 + 1e-6)).all()
    np.testing.assert_allclose(q[-1], q1, atol=1e-9)
    # velocity is the derivative of position, acceleration that of velocity
    np.testing.assert_allclose(np.diff(q, axis=0) / 0.001, 0.5 * (v[1:] + v[:-1]), atol=2e-4)


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_a_fresh_start_away_from_the_case_joins_it_without_a_fault(launched, protocol):
    """The simulated robot stands at 30/-20 deg; the case starts at 0/0: the reference starts where it
    stands, the case's clock starts at the join, and the loop tracks it all within bounds."""
    L = started(launched, protocol, **{"case.initial.q_deg": [30.0, -20.0], "case.initial.qd_deg_s": 0.0,
                                       "case.initial.motor_deg": "equilibrium"})
    loop = L.loop
    events = list(loop.events)
    plan = next(e for e in events if e[0] == "transition")[2]
    assert plan["duration_s"] > 0.3 and abs(plan["from_deg"][0] - 30.0) < 2.0
    assert np.degrees(np.abs(loop.rec.ref.q - loop.rec.q)).max() < 1e-9     # starts where it stands
    assert loop.reference_status()["joining"] is True
    worst = 0.0
    for _ in range(int(round((plan["duration_s"] + 3.0) / loop.T))):
        loop.cycle()
        worst = max(worst, float(np.degrees(np.abs(loop.rec.ref.q - loop.rec.q)).max()))
    assert loop.safety.fault is None, loop.safety.fault
    assert worst < 1.0, worst
    st = loop.reference_status()
    assert st["joining"] is False and abs(st["motion_time_s"] - (loop.rec.t - plan["duration_s"])) < 1e-9
    assert any(e[0] == "joined" for e in loop.events)
    # after the join the loop follows case 1 on its own clock
    case = Trajectory(loop.run_cfg.case.reference, 2, loop.T)
    np.testing.assert_allclose(loop.rec.ref.q, case.sample(st["motion_time_s"]).q, atol=1e-12)
    assert max(loop.tracking()["max_deg_after_1s"]) < 0.2


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_a_reset_away_from_the_case_start_starts_where_the_robot_stands(launched, protocol):
    """A fault at t = 1.5 s of case 1 (34 deg), the drives disabled (held by their brakes) for 1.5 s,
    then a reset: the reference starts at the measured pose, not at the case's 0 deg (the old restart
    latched tracking_error at cycle 0: 34 deg above 20)."""
    L = started(launched, protocol)
    loop = L.loop
    cycles(L, 1500)
    trip(L)
    cycles(L, 1500)
    start = Trajectory(loop.run_cfg.case.reference, 2, loop.T).sample(0.0).q
    away = np.degrees(np.abs(loop.rec.q_raw - start)).max()
    assert away > loop.run_cfg.robot.joints[0].limits.tracking_error_deg, away
    k = loop.k
    assert "reset" in loop.reset_fault()
    assert loop.k == k                           # the run's clock goes on
    assert any(e[0] == "transition" for e in loop.events)
    worst = 0.0
    for _ in range(6000):
        loop.cycle()
        worst = max(worst, float(np.degrees(np.abs(loop.rec.ref.q - loop.rec.q)).max()))
        assert loop.safety.fault is None, loop.safety.fault
    assert worst < 0.5, worst
    assert not loop.reference_status()["joining"]


def test_a_robot_that_fell_past_its_hard_limits_is_not_moved(launched):
    """Without brakes the disabled arm falls past the shoulder's -120 deg: a reset refuses to move it
    (position_limit at once), it does not plan a path back (the operator moves it by hand first)."""
    L = started(launched, **{"robot.plant.brakes": False})
    loop = L.loop
    cycles(L, 1500)
    trip(L)
    cycles(L, 1500)
    assert np.degrees(loop.rec.q_raw[0]) < -120.0
    loop.reset_fault()
    cycles(L, 2)
    assert loop.safety.fault is not None and loop.safety.fault.cause == "position_limit"


def test_a_run_without_a_case_holds_the_measured_pose(launched):
    """No case named: the reference is where the robot stands, at every start and reset."""
    L = started(launched, **{"case.reference.type": "hold_measured", "case.initial.q_deg": [12.0, -7.0],
                             "case.initial.qd_deg_s": 0.0, "case.initial.motor_deg": "equilibrium"})
    loop = L.loop
    held = loop.rec.ref.q.copy()
    np.testing.assert_allclose(np.degrees(held), [12.0, -7.0], atol=0.5)
    cycles(L, 2000)
    assert loop.safety.fault is None and loop.reference_status()["source"] == "hold"
    np.testing.assert_allclose(loop.rec.ref.q, held, atol=0)
    assert np.degrees(np.abs(loop.rec.q - held)).max() < 0.1
