"""Setpoints and trajectories while running: the shaper's limits, targets reached on the simulated robot
in lockstep, a stale stream held, trajectory files, and the daemon's `setpoint` / `trajectory` commands."""

import math
import types

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cdr_rt.cli import main
from cdr_rt.reference.setpoints import (
    Limits,
    SetpointSource,
    Shaper,
    TrajectorySource,
    Waypoints,
    load_trajectory,
    quintic,
)
from cdr_rt.schema import ConfigError
from cdr_rt.service.daemon import request
from daemon_helpers import start, status, wait_for, write_run

from helpers import CONFIGS, examples

FAST = {"setpoints.velocity_deg_s": 120.0, "setpoints.acceleration_deg_s2": 1200.0}


def started(launched, **ov):
    L = launched("cia402", **{**FAST, **ov})
    L.loop.start()
    L.loop.begin()
    for _ in range(50):                      # on the case's own reference first: the switch is mid-motion
        L.loop.cycle()
    return L


def limits_of(L):
    return Limits.of(L.loop.run_cfg.robot.joints, L.loop.run_cfg.setpoints)


def run(L, n):
    out = {"q": [], "ref": [], "dq": [], "ddq": []}
    for _ in range(n):
        L.loop.cycle()
        out["q"].append(L.loop.q.copy())
        out["ref"].append(L.loop.ref.q.copy())
        out["dq"].append(L.loop.ref.dq.copy())
        out["ddq"].append(L.loop.ref.ddq.copy())
    return {k: np.array(v) for k, v in out.items()}


def within_limits(r, lim, tol=1e-9):
    assert np.all(np.abs(r["dq"]) <= lim.v_max + tol), np.degrees(np.abs(r["dq"]).max(0))
    assert np.all(np.abs(r["ddq"]) <= lim.a_max + tol), np.degrees(np.abs(r["ddq"]).max(0))
    assert np.all((r["ref"] >= lim.q_min - tol) & (r["ref"] <= lim.q_max + tol))


# ---------------------------------------------------------------- the shaper alone (pure)
@settings(max_examples=examples(40))
@given(goals=st.lists(st.tuples(st.floats(-200, 200), st.floats(-200, 200), st.floats(-100, 100),
                                st.integers(1, 400)), min_size=1, max_size=6),
       v=st.floats(5, 200), a=st.floats(20, 2000))
def test_shaper_never_exceeds_its_limits(goals, v, a):
    """Any sequence of goals (positions beyond the soft limits, feed-forward beyond the rate limit):
    the reference stays inside the soft limits, |v| <= v_max, |a| <= a_max, and v is q's derivative."""
    lim = Limits(np.radians([-115.0, -145.0]), np.radians([115.0, 145.0]), np.radians([v, v]),
                 np.radians([a, a]), 20.0)
    sh = Shaper(lim)
    sh.start(np.zeros(2), np.zeros(2))
    dt = 0.001
    q_prev = sh.q.copy()
    for g1, g2, ff, steps in goals:
        for _ in range(steps):
            r = sh.step(dt, np.radians([g1, g2]), np.radians([ff, -ff]))
            assert np.all(np.abs(r.dq) <= lim.v_max + 1e-12) and np.all(np.abs(r.ddq) <= lim.a_max + 1e-9)
            assert np.all((r.q >= lim.q_min) & (r.q <= lim.q_max))
            assert np.all(np.abs((r.q - q_prev) / dt) <= lim.v_max + 1e-9)
            q_prev = r.q


def test_shaper_settles_on_its_target_without_overshoot():
    lim = Limits(np.radians([-100.0]), np.radians([100.0]), np.radians([60.0]), np.radians([240.0]), 20.0)
    sh = Shaper(lim)
    sh.start(np.zeros(1), np.zeros(1))
    qs = np.array([sh.step(0.001, np.radians([45.0])).q[0] for _ in range(3000)])
    assert qs.max() <= math.radians(45.0) + 1e-9               # never past the target
    assert abs(qs[-1] - math.radians(45.0)) < 1e-9
    # a trapezoid (0.25 s up, 0.5 s at 60 deg/s, down) and the exponential tail: there in about 1.5 s
    assert abs(qs[1500] - math.radians(45.0)) < math.radians(0.01)


@settings(max_examples=examples(30))
@given(st.lists(st.floats(-10, 10), min_size=6, max_size=6), st.floats(0.05, 5.0))
def test_a_quintic_segment_matches_both_ends(ends, h):
    q0, v0, a0, q1, v1, a1 = (np.array([x]) for x in ends)
    p = np.polynomial.Polynomial(quintic(q0, v0, a0, q1, v1, a1, h)[:, 0])
    got = [p(0), p.deriv()(0), p.deriv(2)(0), p(h), p.deriv()(h), p.deriv(2)(h)]
    np.testing.assert_allclose(got, ends, atol=1e-7 * (1 + max(map(abs, ends))) / min(h, 1.0) ** 2)


# ---------------------------------------------------------------- on the simulated robot, in lockstep
def test_setpoint_targets_are_reached_within_the_limits(launched):
    L = started(launched)
    lim = limits_of(L)
    src = SetpointSource(lim, L.loop.T, 0.5)
    src.push(np.radians([40.0, -30.0]))
    L.loop.set_reference(src)
    r = run(L, 1500)
    assert L.loop.traj is src and L.loop.safety.fault is None
    np.testing.assert_allclose(r["ref"][-1], np.radians([40.0, -30.0]), atol=1e-9)
    np.testing.assert_allclose(np.degrees(r["q"][-1]), [40.0, -30.0], atol=0.1)      # the robot is there
    within_limits(r, lim)
    # a target beyond the soft limits (120 deg hard, 5 deg margin) stops at 115 deg, one joint only
    src.push(np.radians([170.0, 0.0]), mask=np.array([True, False]))
    r = run(L, 1500)
    np.testing.assert_allclose(np.degrees(r["ref"][-1]), [115.0, -30.0], atol=1e-6)
    within_limits(r, lim)
    assert L.loop.safety.fault is None


def test_a_stale_stream_holds_its_last_target(launched):
    """A client streams a ramp at 30 deg/s with velocity feed-forward, then goes silent: the reference
    never runs on along the ramp; after the timeout it settles on the last target and holds it."""
    L = started(launched, **{"setpoints.timeout_s": 0.2})
    lim = limits_of(L)
    src = SetpointSource(lim, L.loop.T, 0.2)
    L.loop.set_reference(src)
    L.loop.cycle()
    q0 = L.loop.ref.q.copy()
    v = math.radians(30.0)
    refs = []
    for k in range(40):                                     # 0.4 s of setpoints every 10 ms
        last = q0 + v * (k * 0.01)
        src.push(last, dq=np.full(2, v))
        refs.append(run(L, 10)["ref"])
    during = np.vstack(refs)
    # tracking the stream: the reference follows the ramp within v / gain of it
    assert np.all(np.abs(during[-1] - last) < v / 20.0 + 1e-6)
    r = run(L, 1200)                                        # silent from here on
    overshoot = (r["ref"] - last).max(axis=0)
    assert np.all(overshoot <= v / 20.0 + 1e-6), np.degrees(overshoot)   # bounded by the feed-forward offset
    assert src.stale
    np.testing.assert_allclose(r["ref"][-1], last, atol=1e-9)            # back on the last target
    assert np.ptp(r["ref"][-300:], axis=0).max() < 1e-7                  # and held there (no drift)
    assert np.abs(r["dq"][-300:]).max() < 1e-6
    within_limits(r, lim)


def test_a_trajectory_beyond_the_limits_is_shaped_to_them(launched):
    L = started(launched)
    lim = limits_of(L)
    # 60 deg in 0.1 s: ten times the rate limit; the path is slowed to the limits and still ends there
    w = Waypoints(np.array([0.1, 0.6]), np.radians([[60.0, -40.0], [20.0, 10.0]]), np.full((2, 2), np.nan))
    src = TrajectorySource(w, lim, L.loop.T)
    L.loop.set_reference(src)
    r = run(L, 2000)
    within_limits(r, lim)
    assert np.degrees(np.abs(r["dq"]).max(0)).min() > 119.0        # it did use the rate limit
    assert src.done and L.loop.safety.fault is None
    np.testing.assert_allclose(np.degrees(r["ref"][-1]), [20.0, 10.0], atol=1e-6)
    np.testing.assert_allclose(np.degrees(r["q"][-1]), [20.0, 10.0], atol=0.1)


def test_a_trajectory_within_the_limits_passes_its_waypoints_on_time(launched):
    L = started(launched)
    lim = limits_of(L)
    w = load_trajectory(CONFIGS.parent / "docs" / "setpoints" / "wave.yaml", 2)
    src = TrajectorySource(w, lim, L.loop.T)
    L.loop.set_reference(src)
    r = run(L, 5000)
    within_limits(r, lim)
    for t, q in zip(w.t, w.q):          # cycle k of the run samples tau = k + 1 periods after the switch
        k = int(round(t / L.loop.T)) - 1
        np.testing.assert_allclose(np.degrees(r["ref"][k]), np.degrees(q), atol=0.05)
    assert np.all(np.diff(r["ref"], axis=0) != 0.0, axis=1).sum() > 4000       # it moved the whole way


def test_after_a_fault_reset_the_source_holds_where_the_robot_is():
    """The loop restarts its clock at 0 after a reset and calls reset(): the source holds the measured
    position and drops a setpoint sent while faulted (motion resumes on a new command only)."""
    lim = Limits(np.radians([-100.0] * 2), np.radians([100.0] * 2), np.radians([60.0] * 2),
                 np.radians([240.0] * 2), 20.0)
    ref = types.SimpleNamespace(q=np.zeros(2), dq=np.zeros(2), ddq=np.zeros(2))
    rec = types.SimpleNamespace(q=np.zeros(2), qd=np.zeros(2), t=5.0, ref=ref)
    src = SetpointSource(lim, 0.001, 0.5)
    src.start(rec)
    src.push(np.radians([50.0, 50.0]))
    src.sample(5.001)
    rec.q = np.radians([3.0, -2.0])           # where the robot came to rest after the fault
    src.reset()
    r = [src.sample(k * 0.001) for k in range(500)][-1]
    np.testing.assert_allclose(np.degrees(r.q), [3.0, -2.0], atol=1e-9)
    src.push(np.radians([10.0, -2.0]))         # a new command moves it again
    r = [src.sample(0.5 + k * 0.001) for k in range(2000)][-1]
    np.testing.assert_allclose(np.degrees(r.q), [10.0, -2.0], atol=1e-6)


# ---------------------------------------------------------------- trajectory files
@pytest.mark.parametrize("text,where", [
    ("waypoints:\n  - {t: 1.0, q_deg: [1, 2]}\n  - {t: 0.5, q_deg: [1, 2]}\n",
     ":3: waypoints[1].t: t = 0.5 s is not after"),
    ("waypoints:\n  - {t: 1.0, q_deg: [1, 2, 3]}\n", ":2: waypoints[0].q_deg: expected one value per joint (2)"),
    ("waypoints:\n  - {t: -1.0, q_deg: 0}\n", ":2: waypoints[0].t: must be >= 0"),
    ("waypoints:\n  - {t: 1.0, q: 0}\n", "waypoints[0].q: unknown key"),
    ("waypoints: []\n", "waypoints: give at least one waypoint"),
])
def test_a_bad_trajectory_file_names_file_line_and_key(tmp_path, text, where):
    p = tmp_path / "traj.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_trajectory(p, 2)
    assert any(where in f"{i}" for i in exc.value.issues), [str(i) for i in exc.value.issues]
    assert all(str(p) in str(i) for i in exc.value.issues)


# ---------------------------------------------------------------- the daemon's commands (wall clock)
@pytest.mark.realtime
def test_setpoint_and_trajectory_commands_on_the_daemon(tmp_path):
    run_file = write_run(tmp_path, extra="safety: {feedback_timeout_cycles: 100}\n"
                                         "setpoints: {velocity_deg_s: 120, acceleration_deg_s2: 1200}\n")
    sock = str(tmp_path / "cdr-rt.sock")
    proc = start(tmp_path, run_file)
    try:
        wait_for(lambda: (s := status(sock)) and s["state"] == "running" and s["cycle"] > 100, what="running")
        # refused, with a reason, and the loop goes on
        bad = request(sock, {"cmd": "setpoint", "q_deg": {"wrist": 10}})
        assert not bad["ok"] and "unknown joint 'wrist'" in bad["error"] and "shoulder, elbow" in bad["error"]
        assert "expected a finite number" in request(sock, {"cmd": "setpoint", "q_deg": [1, float("nan")]})["error"]
        assert not request(sock, {"cmd": "setpoint", "q_deg": [1, 2, 3]})["ok"]
        assert "needs" in request(sock, {"cmd": "trajectory"})["error"]

        def unfaulted():      # a stall of this machine may trip a watchdog: reset, as a user would
            if (status(sock) or {}).get("fault"):
                request(sock, {"cmd": "reset-fault"})
                wait_for(lambda: not status(sock)["fault"], what="reset")

        def move_to(q):
            for _ in range(3):
                unfaulted()
                r = request(sock, {"cmd": "setpoint", "q_deg": {"shoulder": q[0], "elbow": q[1]}})
                if r["ok"]:
                    try:
                        return wait_for(lambda: (s := status(sock)) and not s["fault"]
                                        and max(abs(a - b) for a, b in zip(s["q_deg"], q)) < 1.0 and s,
                                        timeout=8.0, what=f"at {q}")
                    except AssertionError:
                        continue
            raise AssertionError(f"never reached {q}: {status(sock)}")

        r0 = request(sock, {"cmd": "setpoint", "q_deg": {"shoulder": 200}})
        assert r0["ok"] and r0["clamped"] == ["shoulder"] and r0["target_deg"]["shoulder"] == pytest.approx(115.0)
        move_to([25.0, -15.0])
        # the CLI client: `cdr-rt move`, waiting until it is there
        for _ in range(3):
            unfaulted()
            if main(["move", "shoulder=-10", "1=20", "--socket", sock, "--wait", "8"]) == 0:
                break
        else:
            raise AssertionError(f"`cdr-rt move` never got there: {status(sock)}")
        assert max(abs(a - b) for a, b in zip(status(sock)["q_deg"], [-10.0, 20.0])) < 0.6
        unfaulted()
        r = request(sock, {"cmd": "trajectory", "waypoints": [{"t": 0.5, "q_deg": [5, 5]},
                                                              {"t": 1.0, "q_deg": [0, 0]}]})
        assert r["ok"] and r["waypoints"] == 2 and r["duration_s"] == pytest.approx(1.0)
        wait_for(lambda: (s := status(sock)) and max(abs(a) for a in s["q_deg"]) < 1.0, timeout=10.0,
                 what="the trajectory's end")
        bad = tmp_path / "bad.yaml"
        bad.write_text("waypoints:\n  - {t: 1.0, q_deg: [1, 2, 3]}\n")
        r = request(sock, {"cmd": "trajectory", "file": str(bad)})
        assert not r["ok"] and f"{bad}:2: waypoints[0].q_deg" in r["error"]
        request(sock, {"cmd": "stop"})
        proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0
