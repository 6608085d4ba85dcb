"""The control loop, its watchdogs and the safe stop, on the simulated robot."""

import dataclasses
import logging
import math
import os
import socket
import threading
import time

import can
import numpy as np
import pytest

from cdr_rt.config import LoopConfig
from cdr_rt.rt import safety as S
from cdr_rt.rt.reactions import Hold
from cdr_rt.rt.timing import Histogram, apply_rt_settings, restore_rt_settings
from cdr_rt.rt.write import RateLimitedLog
from cdr_rt.service.launch import launch
from cdr_rt.study.margin import study_equivalent
from drivers import cia402 as C
from drivers import mit as M
from drivers import odrive as O
from drivers.bus_io import BringupError, BusIO

from helpers import lockstep_run

PROTOCOLS = ("cia402", "mit", "odrive")


def started(launched, protocol="cia402", **ov):
    L = launched(protocol, **ov)
    L.loop.start()
    L.loop.begin()
    return L


def run_cycles(L, n):
    for _ in range(n):
        L.loop.cycle()


def in_safe_state(L, reaction):
    twins = L.sims[0].twins
    if reaction == "disable":
        return not any(tw.torque_enabled for tw in twins)
    return all(abs(tw.joint_torque()) < 0.2 for tw in twins)


# ---------------------------------------------------------------- scheduling
def test_lockstep_n_cycles_take_n_periods(launched):
    L = started(launched)
    t0 = L.loop.pacer.t0          # the schedule's anchor: read_offset after a SYNC of the drives' producer
    sync = L.loop.sync_start
    assert sync is not None and (t0 - sync) / L.loop.T % 1 == pytest.approx(L.loop.run_cfg.loop.read_offset)
    run_cycles(L, 1234)
    assert L.loop.k == 1234 and L.loop.stats.cycles == 1234
    # the 1234th cycle woke at t0 + 1233 T exactly: absolute deadlines, no drift
    assert L.sims[0].t == pytest.approx(t0 + 1233 * L.loop.T, abs=1e-9)
    assert L.loop.stats.overruns == 0


@pytest.mark.realtime
def test_wall_clock_two_seconds_is_2000_cycles(launched):
    run = lockstep_run("cia402", **{"loop.clock": "realtime", "controller.type": "pid",
                                    "controller.gains": {"kp": 50.0, "ki": 0.0, "kd": 2.0, "tau_limit": 50.0},
                                    "controller.estimation": {}})
    L = launch(run)
    try:
        L.loop.start()
        L.loop.run(duration=2.0)
        st = L.loop.stats
        # 2000 periods (or a few more, when the last wake skips) = the cycles run plus the periods
        # skipped after the overruns it reports
        assert 2000 <= L.loop.k <= 2000 + st.skipped and st.cycles + st.skipped == L.loop.k
        assert (st.overruns == 0) == (st.skipped == 0)
        # and the last deadline really was 1999 periods after the first: absolute, no drift
        assert L.loop.clock.now() - L.loop.pacer.t0 >= 1999 * L.loop.T
    finally:
        L.loop.stop()
        L.close()


# ---------------------------------------------------------------- watchdogs
def _spy_commands(L):
    """A bus spy: every torque command frame on the bus, decoded to joint N m."""
    seen = []
    loop = L.loop

    def hook(channel, msg):
        for d in loop.drivers:
            if d.protocol == "cia402" and msg.arbitration_id == C.RPDO1 + d.node_id and len(msg.data) == 4:
                _, tq = C.decode_rpdo1(bytes(msg.data))
                seen.append(d.units.joint_torque(tq / 1000 * d.rated))
            elif d.protocol == "mit" and msg.arbitration_id == d.node_id and len(msg.data) == 8 \
                    and bytes(msg.data) not in M.MAGIC:
                seen.append(d.units.joint_torque(M.unpack_command(bytes(msg.data), d.r)[4]))
            elif d.protocol == "odrive" and msg.arbitration_id == O.arb_id(d.node_id, O.SET_INPUT_TORQUE):
                seen.append(d.units.joint_torque(O.decode_input_torque(bytes(msg.data))))
        return msg

    L.sims[0].frame_hooks.append(hook)
    return seen


def _fault_and_settle(L, cause, cycles_after=5):
    run_cycles(L, cycles_after)
    f = L.loop.safety.fault
    assert f is not None and f.cause == cause, f
    return f


@pytest.mark.parametrize("reaction", ["disable", "zero_torque"])
def test_feedback_loss_watchdog(launched, reaction):
    L = started(launched, "cia402", **{"safety.reaction": reaction})
    run_cycles(L, 50)
    L.sims[0].twins[0].silent = True
    for _ in range(20):
        L.loop.cycle()
        if L.loop.safety.fault:
            break
    f = L.loop.safety.fault
    assert f.cause == S.STALE_FEEDBACK and f.joint == "shoulder"
    run_cycles(L, 2)
    assert in_safe_state(L, reaction) if reaction == "disable" else \
        abs(L.sims[0].twins[1].joint_torque()) < 0.2
    assert L.loop.safe_since_cycle - f.cycle <= 2


def _patch(ctrl, attr, fn):
    orig = getattr(ctrl, attr)
    setattr(ctrl, attr, lambda *a, **k: fn(orig, *a, **k))


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_nan_from_controller_never_reaches_a_driver(launched, protocol):
    L = started(launched, protocol)
    spy = _spy_commands(L)
    run_cycles(L, 30)
    calls = {"n": 0}

    def bad(orig, m, r):
        calls["n"] += 1
        tau = orig(m, r)
        return tau * np.nan if calls["n"] > 3 else tau

    _patch(L.loop.ctrl, "update", bad)
    run_cycles(L, 10)
    f = L.loop.safety.fault
    assert f.cause == S.NONFINITE_TORQUE
    assert L.loop.safe_since_cycle - f.cycle <= 2 and in_safe_state(L, "disable")
    lim = L.loop.safety.tau_max.max() + 0.2
    assert spy and all(math.isfinite(t) and abs(t) <= lim for t in spy)


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_torque_over_the_limit_is_clamped_or_faults(launched, protocol):
    L = started(launched, protocol)
    spy = _spy_commands(L)
    run_cycles(L, 20)
    lim = L.loop.safety.tau_max
    _patch(L.loop.ctrl, "update", lambda orig, m, r: orig(m, r) * 0 + lim * 1.5)   # over: clamped
    run_cycles(L, 5)
    assert L.loop.safety.fault is None and np.all(L.loop.safety.clamped >= 5)
    _patch(L.loop.ctrl, "update", lambda orig, m, r: orig(m, r) * 0 + lim * 10)     # far out of range: fault
    run_cycles(L, 5)
    assert L.loop.safety.fault.cause == S.TORQUE_RANGE
    step = max(d.torque_resolution() for d in L.loop.drivers)
    assert all(abs(t) <= lim.max() + step for t in spy)


def test_gain_out_of_bounds_is_a_fault(launched):
    L = started(launched, "cia402")
    run_cycles(L, 20)
    L.loop.ctrl.k3hat = L.loop.ctrl.k3hat * 0 + 1e3

    def keep(orig, *a):
        out = orig(*a)
        L.loop.ctrl.k3hat = L.loop.ctrl.k3hat * 0 + 1e3    # as if a bug pushed it out
        return out

    _patch(L.loop.ctrl, "update", keep)
    run_cycles(L, 3)
    f = L.loop.safety.fault
    assert f.cause == S.GAIN_BOUNDS and "k3hat" in f.detail
    run_cycles(L, 2)
    assert in_safe_state(L, "disable")


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_driver_fault_reaches_safe_state(launched, protocol):
    L = started(launched, protocol)
    run_cycles(L, 30)
    L.sims[0].twins[0].inject_fault(L.sims[0].t)
    for _ in range(40):
        L.loop.cycle()
        if L.loop.safety.fault:
            break
    f = L.loop.safety.fault
    assert f.cause == S.DRIVER_FAULT and f.joint == "shoulder"
    run_cycles(L, 2)
    assert L.loop.safe_since_cycle - f.cycle <= 2 and in_safe_state(L, "disable")


def test_overrun_streak_fault(launched):
    L = started(launched, "cia402", **{"loop.overrun_policy": "fault", "loop.overrun_fault_after": 3})
    run_cycles(L, 10)
    clock = L.loop.clock
    real = clock.sleep_until

    def late(deadline):                       # a CPU hog: every wake 1.5 periods late
        return real(deadline) + 1.5 * L.loop.T

    clock.sleep_until = late
    run_cycles(L, 3)
    assert L.loop.safety.fault.cause == S.OVERRUN and L.loop.stats.max_streak >= 3
    clock.sleep_until = real
    run_cycles(L, 2)
    assert in_safe_state(L, "disable")


def test_overrun_skip_policy_skips_missed_periods(launched):
    L = started(launched, "cia402", **{"loop.overrun_policy": "skip"})
    clock = L.loop.clock
    real = clock.sleep_until
    clock.sleep_until = lambda d: real(d) + 3.2 * L.loop.T
    L.loop.cycle()
    clock.sleep_until = real
    assert L.loop.stats.overruns == 1 and L.loop.stats.skipped == 3 and L.loop.k == 4


def test_tracking_error_and_position_limits(launched):
    L = started(launched, "cia402", **{"robot.joints.0.limits.tracking_error_deg": 0.05})
    run_cycles(L, 300)
    assert L.loop.safety.fault.cause == S.TRACKING_ERROR and L.loop.safety.fault.joint == "shoulder"
    L2 = started(launched, "odrive", **{"robot.joints.1.limits.position_min_deg": -0.1,
                                        "robot.joints.1.limits.soft_margin_deg": 0.0})
    run_cycles(L2, 50)
    assert L2.loop.safety.fault.cause == S.POSITION_LIMIT and L2.loop.safety.fault.joint == "elbow"


def test_soft_limit_clamps_the_reference(launched):
    L = started(launched, "odrive", **{"robot.joints.0.limits.position_max_deg": 15.0,
                                       "robot.joints.0.limits.soft_margin_deg": 5.0})
    run_cycles(L, 2000)        # case 1 goes to 40 deg at t = 2 s; the reference stops at 10
    assert L.loop.safety.fault is None
    assert L.loop.ref.q[0] == pytest.approx(math.radians(10.0))
    assert L.loop.safety.ref_clamped[0] > 0 and L.loop.safety.ref_clamped[1] == 0


@pytest.mark.parametrize("reaction", ["hold"])
def test_hold_reaction_holds_position(launched, reaction):
    L = started(launched, "odrive", **{"safety.reaction": "hold", "robot.joints.0.limits.tracking_error_deg": 0.02})
    run_cycles(L, 400)
    f = L.loop.safety.fault
    assert f is not None and f.cause == S.TRACKING_ERROR
    q_fault = L.sims[0].q.copy()
    run_cycles(L, 1000)
    assert isinstance(L.loop.reaction, Hold) and L.loop.reaction.ctrl.name == "tde_pd"
    assert np.max(np.abs(L.sims[0].q - q_fault)) < math.radians(2.0)   # held, not fallen
    assert all(tw.torque_enabled for tw in L.sims[0].twins)


def test_no_auto_resume_after_feedback_returns(launched):
    L = started(launched, "mit")
    run_cycles(L, 50)
    tw = L.sims[0].twins[1]
    tw.silent = True
    run_cycles(L, 15)
    assert L.loop.safety.fault.cause == S.STALE_FEEDBACK
    tw.silent = False                       # the drive comes back
    run_cycles(L, 300)
    assert L.loop.safety.fault is not None and L.loop.state == "faulted"
    assert not any(t.torque_enabled for t in L.sims[0].twins)
    assert all(t.joint_torque() == 0.0 for t in L.sims[0].twins)
    # only an explicit reset resumes motion
    assert L.loop.reset_fault().startswith("reset")
    run_cycles(L, 50)
    assert L.loop.safety.fault is None and all(t.torque_enabled for t in L.sims[0].twins)


def test_foreign_frames_are_counted_and_ignored(launched):
    L = started(launched, "cia402")
    bus = can.Bus(interface="cdr_sim", channel="paper-2dof")
    try:
        for i in range(20):
            bus.send(can.Message(arbitration_id=0x123 + i, data=b"\x01\x02", is_extended_id=False))
        run_cycles(L, 5)
        assert L.loop.buses["sim0"].foreign >= 20 and L.loop.safety.fault is None
    finally:
        bus.shutdown()


# ---------------------------------------------------------------- end to end
def _e2e_rms_after_1s(L, seconds):
    sim = L.sims[0]
    s2, n = np.zeros(2), 0
    for k in range(int(round(seconds / L.loop.T))):
        L.loop.cycle()
        if k * L.loop.T >= 1.0:
            e = L.loop.ref.q - sim.q          # the simulator's true joint position
            s2 += e * e
            n += 1
    assert L.loop.safety.fault is None
    return np.degrees(np.sqrt(s2 / n))


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_end_to_end_case1_matches_the_study(launched, protocol):
    """Case 1 through the full CAN loop vs the study runner with the same pipeline.

    The run files use pid_nftsm_robot (paper gains + velocity and Nhat filters). The study
    runner gets what the wire adds (cdr_rt.study.margin.study_equivalent, the mapping the margin tool
    relies on): the drive's sample one period old when read (CiA 402 after its SYNC, MIT
    replying to the command) as a sensor delay the TDE pairs across, and the protocol's position
    and torque steps and the torque clamp.
    """

    # woken at the SYNC itself (read_offset 0), the simulator's true position after each cycle is
    # the position at the reference's instant, as the study measures it
    L = started(launched, protocol, **{"loop.read_offset": 0.0})
    got = _e2e_rms_after_1s(L, 10.0)        # the first 10 s of case 1: 2.5 periods of its reference
    over: dict = {"case.duration": 10.0}
    res = max(d.position_resolution() for d in L.loop.drivers)
    encoder = 2 * math.pi / 2 ** L.loop.run_cfg.robot.plant.sensor.bits
    if res > encoder:        # the wire's step is the coarser: the study measures with it
        over.update({"robot.plant.sensor.bits": None, "robot.plant.sensor.resolution_rad": res})
    study = study_equivalent(lockstep_run(protocol, **over))
    want = np.array(study.simulate(record=False).metrics[0]["rms_deg_after_1s"])
    assert np.all(np.abs(got - want) <= 0.25 * want), (got, want)


def test_torque_rate_limit_is_applied_and_counted(launched):
    L = started(launched, "odrive", **{"robot.joints.0.limits.torque_rate": 1000.0})   # 1 N m per cycle
    run_cycles(L, 20)
    taus = []
    _patch(L.loop.ctrl, "update", lambda orig, m, r: orig(m, r) * 0 + np.array([100.0, 5.0]))
    for _ in range(10):
        L.loop.cycle()
        taus.append(L.loop.tau.copy())
    d = np.abs(np.diff(np.array(taus)[:, 0]))
    assert np.all(d <= 1.0 + 1e-9) and L.loop.safety.rate_limited[0] >= 9 and L.loop.safety.rate_limited[1] == 0


def test_overrun_log_is_rate_limited(caplog):
    rl = RateLimitedLog(1.0)
    with caplog.at_level(logging.WARNING, logger="cdr_rt.rt.loop"):
        for i in range(1000):
            rl("overrun", i * 0.001, logging.WARNING, "overrun at %d", i)   # 1000 in one second
        rl("overrun", 1.5, logging.WARNING, "overrun at %d", 1500)
    msgs = [r.getMessage() for r in caplog.records]
    assert len(msgs) == 2 and "999 similar suppressed" in msgs[1]


def test_real_time_settings_are_reported_never_silent():
    cfg = LoopConfig(rt_priority=10, cpu_affinity=(0,), lock_memory=False, gc="freeze")
    try:
        reports = apply_rt_settings(cfg)
    finally:
        restore_rt_settings(cfg)
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        os.sched_setaffinity(0, set(range(os.cpu_count())))
    names = {r.setting for r in reports}
    assert {"SCHED_FIFO", "cpu_affinity", "gc", "switch_interval"} <= names
    assert all(r.detail for r in reports)        # applied or refused, each with its reason


@pytest.mark.realtime
def test_simulator_in_its_own_process_runs_the_loop():
    run = lockstep_run("odrive", **{"loop.clock": "realtime", "controller.type": "pid",
                                    "controller.gains": {"kp": 50.0, "ki": 0.0, "kd": 2.0, "tau_limit": 50.0},
                                    "controller.estimation": {}, "safety.feedback_timeout_cycles": 50})
    b = run.robot.buses["sim0"]
    run = dataclasses.replace(run, robot=dataclasses.replace(
        run.robot, buses={"sim0": dataclasses.replace(b, options={"process": True})}))
    L = launch(run)
    try:
        assert type(L.sims[0]).__name__ == "SimProcess"
        L.loop.run(duration=0.5)
        assert L.loop.k >= 500 and all(d.feedback.frames > 100 for d in L.loop.drivers)
        assert L.loop.safety.fault is None, L.loop.safety.fault
    finally:
        L.loop.stop()
        L.close()


# ---------------------------------------------------------------- a bus that fails mid-cycle
class _FailingRecv:
    """Wraps a bus: recv raises like python-can's socketcand client after a reset by peer."""

    def __init__(self, bus, fail_after: int):
        self.bus, self.left = bus, fail_after

    def __getattr__(self, name):
        return getattr(self.bus, name)

    def recv(self, timeout=None):
        self.left -= 1
        if self.left < 0:
            raise can.CanOperationError("Failed to receive: [Errno 104] Connection reset by peer")
        return self.bus.recv(timeout)


@pytest.mark.parametrize("where", ["drain", "wait_fresh"])
def test_bus_error_anywhere_in_the_read_is_a_fault_not_a_dead_loop(launched, where):
    """The bus vanishing while the loop waits for fresh feedback (real time) latches bus_error and
    reaches the safe state; before, the exception escaped the cycle and killed the control thread."""
    L = started(launched)
    loop = L.loop
    run_cycles(L, 20)
    io = loop.buses["sim0"]
    if where == "wait_fresh":
        loop.read_wait = 0.3 * loop.T          # what a wall-clock run does
        for tw in L.sims[0].twins:             # the drives fall silent and nothing is waiting: drain's
            tw.silent = True                   # one recv returns None, then the bounded wait polls
        io.drain(loop.clock.now())
        loop.reader.frames_seen[:] = [d.feedback.frames for d in loop.drivers]
        io.bus = _FailingRecv(io.bus, fail_after=1)
    else:
        io.bus = _FailingRecv(io.bus, fail_after=0)
    loop.cycle()                                # must not raise
    assert loop.safety.fault is not None and loop.safety.fault.cause == S.BUS_ERROR, loop.safety.fault
    assert "Connection reset by peer" in loop.safety.fault.detail
    run_cycles(L, 3)
    assert loop.state == "faulted" and in_safe_state(L, "disable")


def test_an_exception_in_a_cycle_is_a_fault_and_the_loop_lives_on(launched):
    L = started(launched)
    loop = L.loop
    run_cycles(L, 10)

    def broken_update(meas, ref):
        raise ZeroDivisionError("a bug in a controller")

    loop.ctrl.update = broken_update
    loop.run(cycles=20)                         # must not raise, must keep cycling
    assert loop.k == 30
    assert loop.safety.fault.cause == S.INTERNAL_ERROR and "ZeroDivisionError" in loop.safety.fault.detail
    assert loop.state == "faulted" and in_safe_state(L, "disable")


@pytest.mark.realtime
def test_reopen_of_a_server_that_never_answers_is_bounded():
    """python-can's socketcand client blocks in recv() for the server's '< hi >' with no timeout:
    an explicit reset must fail with a reason within its bound, not hang the control thread."""

    srv = socket.create_server(("127.0.0.1", 0))
    port = srv.getsockname()[1]
    accepted = []
    threading.Thread(target=lambda: accepted.append(srv.accept()), daemon=True).start()

    class Gone:
        def shutdown(self):
            pass

    io = BusIO("can0", Gone(), [], opener=lambda: can.Bus(interface="socketcand", channel="can0",
                                                           host="127.0.0.1", port=port))
    io.broken = True
    t0 = time.monotonic()
    with pytest.raises(BringupError, match="did not complete within 0.5 s"):
        io.reopen(timeout=0.5)
    # the bound, with slack for this machine's stalls; unbounded, python-can would wait forever
    assert time.monotonic() - t0 < 5.0
    assert accepted and io.broken                # it did connect; the handshake never came
    srv.close()
    for conn, _ in accepted:
        conn.close()                             # the abandoned client thread ends with an error


def test_histograms_merged_read_as_one_taken_over_both_runs():
    """Runs taken in turns (the bench's interleaved real-time comparison) are judged as one."""
    rng = np.random.default_rng(1)
    a, b = rng.lognormal(-9, 0.5, 5000), rng.lognormal(-7, 0.3, 3000)
    ha, hb, hall = Histogram("a"), Histogram("b"), Histogram("all")
    for x in a:
        ha.add(float(x))
    for x in b:
        hb.add(float(x))
    for x in np.concatenate((a, b)):
        hall.add(float(x))
    ha.merge(hb)
    assert ha.n == 8000 and ha.max == hall.max and np.array_equal(ha.counts, hall.counts)
    for p in (50, 99, 99.9):
        assert ha.percentile(p) == hall.percentile(p)
    assert ha.percentile(99) > Histogram.LO * 10 and abs(ha.total - hall.total) < 1e-12
