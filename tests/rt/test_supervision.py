"""cdr_rt.rt.supervision's monitors on frames and records made here (no simulator), its configuration,
the bus spy, the simulated faults' building blocks (sim_bus.faults), and the socketcand server's
never-blocking push."""

import collections
import json
import math
import socket
import threading

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cdr_rt.config import load_run
from cdr_rt.config.supervision import SupervisionConfig
from cdr_rt.faults import TorqueSpy
from cdr_rt.rt import supervision as S
from cdr_rt.rt.reactions import reaction_for
from cdr_rt.rt.record import CycleRecord
from cdr_rt.schema import ConfigError, Ctx, build
from cdr_rt.service.launch import launch
from drivers import cia402, make_driver, mit, odrive
from drivers.bus_io import BusIO
from drivers.busload import frame_bits
from sim_bus import socketcand as SC

from helpers import CONFIGS, examples, lockstep_run

T = 0.001


class FakeBus:
    """A python-can bus stand-in for BusIO: sends succeed, nothing arrives by itself."""

    def __init__(self):
        self.sent = []

    def send(self, msg, timeout=None):
        self.sent.append(msg)

    def recv(self, timeout=None):
        return None

    def shutdown(self):
        pass


def bus_io(drivers=(), name="can0"):
    return BusIO(name, FakeBus(), list(drivers))


def record(n=2, k=0, woke=0.0, wake_delay=0.0):
    rec = CycleRecord(n, T)
    rec.k, rec.woke, rec.wake_delay = k, woke, wake_delay
    return rec


def err(classes, data=b""):
    return can.Message(arbitration_id=classes, data=bytes(data).ljust(8, b"\0"), is_error_frame=True)


# ------------------------------------------------------------------ error frames

def test_bus_off_latches_and_a_restart_clears_the_state():
    io = bus_io()
    tap = S.BusTap(io, 1_000_000)
    io.taps.append(tap)
    mon = S.BusErrors([tap], SupervisionConfig(), T)
    assert mon.check(record()) == []
    io.dispatch(err(S.CAN_ERR_BUSOFF), 0.0)
    (cause, joint, detail, values), = mon.check(record(k=1, woke=T))
    assert cause == S.BUS_OFF and "bus-off" in detail and values["bus"] == "can0"
    assert io.error_frames == 1 and io.foreign == 0        # counted as an error frame, nobody's frame
    io.dispatch(err(S.CAN_ERR_RESTARTED), 0.0)
    assert mon.check(record(k=2, woke=2 * T)) == []
    st = mon.status()["can0"]
    assert st["bus_offs"] == 1 and st["restarts"] == 1 and st["state"] == "error-active"
    assert st["by_class"] == {"bus_off": 1, "restarted": 1}


def test_error_rate_over_the_window_latches_a_slower_rate_does_not():
    cfg = SupervisionConfig(error_frames_max=10, error_window_s=0.1)
    for spacing, expect in ((0.005, S.BUS_ERROR_RATE), (0.02, None)):
        io = bus_io()
        tap = S.BusTap(io, 1_000_000)
        io.taps.append(tap)
        mon = S.BusErrors([tap], cfg, T)
        got = None
        for k in range(400):
            t = k * T
            if abs(t / spacing - round(t / spacing)) < 1e-9:
                io.dispatch(err(S.CAN_ERR_PROT | S.CAN_ERR_BUSERROR, bytes([0, 0, S.CAN_ERR_PROT_STUFF])), t)
            out = mon.check(record(k=k, woke=t))
            if out:
                got = out[0]
                break
        assert (got and got[0]) == expect, (spacing, got)
        if expect:      # 11 frames 5 ms apart span 50 ms: inside one 100 ms window
            assert got[3]["error_frames"] == 11 and "protocol stuff" in got[2]


@pytest.mark.parametrize("reset", [True, False])
def test_a_reset_starts_the_error_window_afresh_though_the_cycle_count_goes_on(reset):
    """The loop's cycle counter goes on across a reset-fault: the window restarts only because the
    loop says so (Monitor.reset from ControlLoop.begin)."""
    cfg = SupervisionConfig(error_frames_max=10, error_window_s=0.1)
    io = bus_io()
    tap = S.BusTap(io, 1_000_000)
    io.taps.append(tap)
    mon = S.BusErrors([tap], cfg, T)
    stuff = err(S.CAN_ERR_PROT | S.CAN_ERR_BUSERROR, bytes([0, 0, S.CAN_ERR_PROT_STUFF]))
    k = 0
    for _ in range(8):                         # 8 error frames before the fault: within the limit
        io.dispatch(stuff, k * T)
        assert mon.check(record(k=k, woke=k * T)) == []
        k += 1
    if reset:
        mon.reset()
    out = []
    for _ in range(4):                         # 4 more just after the reset, within the same 100 ms
        io.dispatch(stuff, k * T)
        out += mon.check(record(k=k, woke=k * T))
        k += 1
    assert bool(out) is not reset              # 12 in one window only if the old frames still count


def test_begin_resets_every_monitor(launched):
    loop = launched(**{"case.duration": 0.2}).loop
    calls = []

    class Spy(S.Monitor):
        def check(self, rec):
            return []

        def reset(self):
            calls.append(loop.k)
    loop.monitors.append(Spy())
    loop.start()
    loop.begin()
    for _ in range(20):
        loop.cycle()
    loop.safety.trip(S.BUS_OFF, None, "test", loop.k, loop.k * loop.T)
    loop.cycle()
    loop.reset_fault()
    assert len(calls) == 2 and calls[1] > calls[0] == 0      # at the start and at the reset, k going on


def test_error_passive_is_reported_and_latches_only_when_configured():
    frame = err(S.CAN_ERR_CRTL | S.CAN_ERR_CNT, bytes([0, S.CAN_ERR_CRTL_TX_PASSIVE, 0, 0, 0, 0, 136, 4]))
    for fault in (False, True):
        io = bus_io()
        tap = S.BusTap(io, 1_000_000)
        io.taps.append(tap)
        mon = S.BusErrors([tap], SupervisionConfig(error_passive_fault=fault), T)
        io.dispatch(frame, 0.0)
        out = mon.check(record())
        assert [c for c, *_ in out] == ([S.BUS_ERROR_PASSIVE] if fault else [])
        st = mon.status()["can0"]
        assert st["state"] == "error-passive" and st["tx_rx_error_counters"] == [136, 4]
        assert "tx passive" in st["last"] and "tx errors 136" in st["last"]
    io.dispatch(err(S.CAN_ERR_CRTL, bytes([0, S.CAN_ERR_CRTL_ACTIVE])), 0.0)
    assert tap.state == "error-active"


def test_a_reopened_bus_is_not_in_the_old_ones_bus_off_state():
    io = bus_io()
    tap = S.BusTap(io, 1_000_000)
    io.taps.append(tap)
    io.dispatch(err(S.CAN_ERR_BUSOFF), 0.0)
    assert tap.bus_off
    io.bus = FakeBus()           # what BusIO.reopen does after an explicit reset
    mon = S.BusErrors([tap], SupervisionConfig(), T)
    assert mon.check(record()) == [] and not tap.bus_off


# ------------------------------------------------------------------ the load the bus carries

@settings(max_examples=examples(25))
@given(st.integers(1, 6), st.lists(st.integers(0, 8), min_size=1, max_size=4), st.booleans())
def test_measured_load_is_the_frames_bits_over_the_window(per_cycle, lengths, received):
    io = bus_io()
    tap = S.BusTap(io, 1_000_000)
    io.taps.append(tap)
    mon = S.BusLoad([tap], {}, SupervisionConfig(load_fault=0.0), T)
    for k in range(150):
        for j in range(per_cycle):
            msg = can.Message(arbitration_id=0x300, data=bytes(lengths[j % len(lengths)]), is_extended_id=False)
            if received:
                io.dispatch(msg, k * T)
            else:
                io.send([msg])
        mon.check(record(k=k, woke=k * T))
    bits = sum(frame_bits(lengths[j % len(lengths)]) for j in range(per_cycle))
    got = mon.status()["can0"]
    assert got["load"] == pytest.approx(bits / T / 1e6, rel=0.02)
    assert got["frames_per_s"] == pytest.approx(per_cycle / T, rel=0.02)


def test_overload_latches_and_frames_queued_behind_a_stall_are_not_a_burst():
    drivers = [make_driver(j, T) for j in lockstep_run("cia402").robot.joints]
    io = bus_io(drivers, "sim0")
    tap = S.BusTap(io, 1_000_000)
    io.taps.append(tap)
    mon = S.BusLoad([tap], {}, SupervisionConfig(), T)      # limit: 0.8 (the robot file's max_load)
    msg = can.Message(arbitration_id=0x001, data=bytes(8), is_extended_id=False)   # 135 bits worst case
    k, t = 0, 0.0
    for _ in range(200):                    # 4 frames per ms: 54 %
        for _ in range(4):
            io.dispatch(msg, t)
        assert mon.check(record(k=k, woke=t)) == []
        k, t = k + 1, t + T
    # a 60 ms stall: its 240 frames arrive together; the window spans the stall, the load stays 54 %
    for _ in range(240):
        io.dispatch(msg, t)
    t += 0.06
    assert mon.check(record(k=k, woke=t)) == []
    assert mon.status()["sim0"]["load"] == pytest.approx(0.54, rel=0.05)
    out = []
    for _ in range(200):                    # 7 frames per ms: 94 %
        for _ in range(7):
            io.dispatch(msg, t)
        k, t = k + 1, t + T
        out = mon.check(record(k=k, woke=t))
        if out:
            break
    assert out and out[0][0] == S.BUS_OVERLOAD and out[0][3]["load"] > 0.8


def _load_across_a_delivery_stall(stamped: bool) -> tuple[list, float]:
    """4 frames per ms (54 %) on the wire; for 60 ms none reaches the host (an adapter, a socket or a
    simulator that holds them), then all 240 at once, while the host checks every ms throughout."""
    drivers = [make_driver(j, T) for j in lockstep_run("cia402").robot.joints]
    io = bus_io(drivers, "sim0")
    tap = S.BusTap(io, 1_000_000)
    io.taps.append(tap)
    mon = S.BusLoad([tap], {}, SupervisionConfig(), T)      # limit 0.8
    held: list[can.Message] = []
    faults: list = []
    for k in range(400):
        t = k * T
        for _ in range(4):
            msg = can.Message(arbitration_id=0x001, data=bytes(8), is_extended_id=False,
                              timestamp=1.7e9 + t if stamped else 0.0)
            held.append(msg)
        if not 150 <= k < 210:           # the 60 ms the frames are held
            for msg in held:
                io.dispatch(msg, t)
            held.clear()
        faults += mon.check(record(k=k, woke=t))
    return faults, mon.status()["sim0"]["peak_load"]


def test_frames_that_queued_before_the_host_are_measured_over_their_own_stamps():
    """Counted on arrival, the held frames look like a burst once the window no longer spans the
    hold (81 % here); over the span of their own timestamps the load is what it was on the wire."""
    faults, peak = _load_across_a_delivery_stall(stamped=True)
    assert faults == [] and peak == pytest.approx(0.54, rel=0.05)
    faults, peak = _load_across_a_delivery_stall(stamped=False)      # an interface that does not stamp
    assert faults and faults[0][0] == S.BUS_OVERLOAD and peak > 0.8


# ------------------------------------------------------------------ a second master

def cia_io():
    drivers = [make_driver(j, T) for j in lockstep_run("cia402").robot.joints]
    io = bus_io(drivers, "sim0")
    tap = S.BusTap(io, 1_000_000)
    io.taps.append(tap)
    return io, tap, drivers


def test_a_sync_from_another_node_latches_at_once():
    io, tap, _ = cia_io()
    mon = S.SecondMaster([tap], SupervisionConfig())
    assert mon.check(record()) == []
    io.dispatch(cia402.sync_message(), 0.0)              # is_rx True: from the wire
    (cause, _, detail, _), = mon.check(record(k=1, woke=T))
    assert cause == S.SECOND_MASTER and "0x080" in detail


def test_our_own_syncs_echoed_by_this_host_are_not_another_master_twice_as_many_are():
    for rate, expect in ((1, []), (2, [S.SECOND_MASTER])):
        io, tap, _ = cia_io()
        io.sync_task, io.sync_period = object(), T          # a periodic producer runs (SocketCAN's BCM)
        mon = S.SecondMaster([tap], SupervisionConfig())
        got = []
        for k in range(300):
            for _ in range(rate):
                echo = cia402.sync_message()
                echo.is_rx = False                           # MSG_DONTROUTE: sent by this host
                io.dispatch(echo, k * T)
            got = [c for c, *_ in mon.check(record(k=k, woke=k * T))]
            if got:
                break
        assert got == expect, rate


def test_an_endpoints_sync_on_its_own_crystal_is_recounted_a_second_master_beside_it_is_not_missed():
    """socketcand's broadcast manager runs our SYNC on the server host's crystal, and its frames
    come back received. One that runs 0.2 % fast (40x a real crystal's error) would pass any fixed
    slack within a minute: the count restarts every second. Twice the rate still latches."""
    for rate, expect in ((1.002, []), (2.0, [S.SECOND_MASTER])):
        io, tap, _ = cia_io()
        io.sync_task, io.sync_period, io.sync_phase_known = object(), T, False   # run by the endpoint
        mon = S.SecondMaster([tap], SupervisionConfig())
        got, sent = [], 0.0
        for k in range(60_000):                              # a minute
            sent += rate
            while sent >= 1.0:
                io.dispatch(cia402.sync_message(), k * T)    # is_rx True: from the server
                sent -= 1.0
            got = [c for c, *_ in mon.check(record(k=k, woke=k * T))]
            if got:
                break
        assert got == expect, rate
        if expect:
            assert k < 100 and "from the endpoint" in mon.detected and "on the bus" in mon.detected


def test_our_commands_from_someone_else_latch_a_drives_answer_does_not():
    io, tap, drivers = cia_io()
    mon = S.SecondMaster([tap], SupervisionConfig())
    io.send(drivers[0].command(1.0))                      # we command node 1 (RPDO1 0x201)
    mon.check(record())
    io.dispatch(drivers[0].command(5.0)[0], 0.0)            # ... and so does someone else
    (cause, *_), = mon.check(record(k=1, woke=T))
    assert cause == S.SECOND_MASTER
    # ODrive answers Get_Version on the id of the request: an answer, not a second master
    od = [make_driver(j, T) for j in lockstep_run("odrive").robot.joints]
    od[0].ids.add(odrive.arb_id(od[0].node_id, odrive.GET_VERSION))
    io2 = bus_io(od, "sim0")
    tap2 = S.BusTap(io2, 1_000_000)
    io2.taps.append(tap2)
    mon2 = S.SecondMaster([tap2], SupervisionConfig())
    io2.send(od[0].request(odrive.GET_VERSION))
    io2.dispatch(cia402.message(odrive.arb_id(od[0].node_id, odrive.GET_VERSION),
                                odrive.encode_version((0, 6, 10))), 0.0)
    assert mon2.check(record()) == [] and tap2.foreign == 0


# ------------------------------------------------------------------ the host

def test_a_wake_past_the_drive_timeouts_latches_host_stall():
    run = lockstep_run("cia402")
    limit, why = S.stall_limit(run, SupervisionConfig())
    assert limit == pytest.approx(0.1 - 2 * T) and "100 ms" in why      # RPDO deadline 0x1400:5
    mon = S.HostStall(limit, why)
    assert mon.check(record(wake_delay=0.07)) == []                    # a stall this machine has
    (cause, _, detail, values), = mon.check(record(wake_delay=0.3))
    assert cause == S.HOST_STALL and values["wake_delay_s"] == 0.3 and "300 ms" in detail
    mit_run = lockstep_run("mit")                                       # shipped MIT: no firmware timeout
    assert S.stall_limit(mit_run, SupervisionConfig()) == (0.1, "no joint has a drive-side timeout; the default")
    assert S.stall_limit(run, SupervisionConfig(stall_limit_s=0.5))[0] == 0.5


# ------------------------------------------------------------------ numbers from a drive that still talks

class Drv:
    def __init__(self, name="j"):
        self.joint = name
        self.feedback = type("F", (), {"velocity": math.nan})()


def feed(mon, drivers, samples, tau_sent=None, tau_meas=None):
    """samples: per cycle a list of (q, v) per joint; returns the first fault."""
    n = len(drivers)
    rec = CycleRecord(n, T)
    for k, row in enumerate(samples):
        rec.k, rec.woke = k, k * T
        rec.fresh[:] = True
        for i, (q, v) in enumerate(row):
            rec.q_raw[i], rec.stamp[i] = q, k * T
            drivers[i].feedback.velocity = v
        rec.tau_meas[:] = np.nan if tau_meas is None else tau_meas(k)
        rec.tau[:] = 0.0 if tau_sent is None else tau_sent(k - 1)     # what the previous cycle sent
        out = mon.check(rec)
        if out:
            return k, out[0]
    return None


def test_position_and_velocity_that_agree_pass_a_frozen_position_latches_within_the_window():
    d = [Drv("a"), Drv("b")]
    mon = S.DriveNumbers(d, SupervisionConfig(), T)
    v = 0.5                                            # rad/s: 29 deg/s, a case-1 speed
    assert feed(mon, d, [[(v * k * T, v), (0.1, 0.0)] for k in range(300)]) is None
    mon = S.DriveNumbers(d, SupervisionConfig(), T)
    frozen = [[(v * min(k, 100) * T, v), (0.1, 0.0)] for k in range(300)]
    k, (cause, joint, detail, values) = feed(mon, d, frozen)
    # 1 deg of disagreement at 0.5 rad/s takes 35 ms
    assert cause == S.POSITION_VELOCITY_MISMATCH and joint == 0 and 100 + 30 <= k <= 100 + 40
    assert values["integrated_deg"] > values["moved_deg"] + 1.0


def test_a_joint_without_a_reported_velocity_is_not_judged_by_it():
    d = [Drv()]
    mon = S.DriveNumbers(d, SupervisionConfig(), T)
    assert feed(mon, d, [[(0.0 if k > 50 else k * 1e-3, math.nan)] for k in range(300)]) is None


def test_a_gap_in_the_samples_restarts_the_comparison():
    d = [Drv()]
    mon = S.DriveNumbers(d, SupervisionConfig(), T)
    rec = CycleRecord(1, T)
    v = 0.5
    for k, t in enumerate([i * T for i in range(60)] + [0.2 + i * T for i in range(60)]):
        rec.k, rec.woke, rec.fresh[:] = k, t, True
        # across the 140 ms gap the joint was decelerated to rest at another place: no judgement there
        q = v * t if t < 0.1 else 0.3
        d[0].feedback.velocity = v if t < 0.1 else 0.0
        rec.q_raw[0], rec.stamp[0] = q, t
        assert mon.check(rec) == [], k


def test_torque_that_follows_the_command_one_sample_late_passes_a_clamped_one_latches():
    d = [Drv()]
    cmd = lambda k: 10.0 * math.sin(k * 0.01)          # noqa: E731
    mon = S.DriveNumbers(d, SupervisionConfig(position_velocity_window_s=None), T)
    assert feed(mon, d, [[(0.0, 0.0)]] * 500, cmd, lambda k: cmd(k - 1)) is None
    # a drive whose command missed its SYNC reports the one before: still agreement
    assert feed(S.DriveNumbers(d, SupervisionConfig(position_velocity_window_s=None), T), d, [[(0.0, 0.0)]] * 500,
                cmd, lambda k: cmd(k - 2)) is None
    mon = S.DriveNumbers(d, SupervisionConfig(position_velocity_window_s=None), T)
    high = lambda k: 20.0                              # noqa: E731
    k, (cause, joint, detail, values) = feed(mon, d, [[(0.0, 0.0)]] * 500, high, lambda k: 3.0)
    assert cause == S.TORQUE_MISMATCH and values["samples"] == 20 and k == 20
    # 19 mismatched samples and one good one: no fault
    flaky = lambda k: 3.0 if k % 20 else 20.0          # noqa: E731
    assert feed(S.DriveNumbers(d, SupervisionConfig(position_velocity_window_s=None), T), d, [[(0.0, 0.0)]] * 500,
                high, flaky) is None


class _DequeDriveNumbers:
    """DriveNumbers as it was written before its compiled verdict (a deque per joint of the samples in
    the window): the oracle the verdict must agree with, finding for finding and number for number."""

    def __init__(self, n, cfg):
        self.cfg, self.W, self.tq_cycles = cfg, cfg.position_velocity_window_s, cfg.torque_mismatch_cycles
        self.pv_tol = np.radians(np.broadcast_to(np.asarray(cfg.position_velocity_tolerance_deg, float), (n,))).tolist()
        self.tq_tol = np.broadcast_to(np.asarray(cfg.torque_tolerance, float), (n,)).tolist()
        self.pv_worst, self.tq_worst = [0.0] * n, [0.0] * n
        self.reset()

    def reset(self):
        n = len(self.pv_tol)
        self.hist, self.integral, self.last = [collections.deque() for _ in range(n)], [0.0] * n, [None] * n
        self.streak, self.tau_prev = [0] * n, [0.0] * n

    def check(self, rec, vel):
        out = self._pv(rec, vel) if self.W is not None else []
        if not out and self.tq_cycles is not None:
            out = self._torque(rec)
        self.tau_prev = rec.tau.tolist()
        return out

    def _pv(self, rec, vel):
        W = self.W
        for i, (fresh, q, t) in enumerate(zip(rec.fresh.tolist(), rec.q_raw.tolist(), rec.stamp.tolist())):
            v = vel[i]
            if not fresh or not (math.isfinite(v) and math.isfinite(q) and math.isfinite(t)):
                continue
            last, h = self.last[i], self.hist[i]
            if last is not None:
                dt = t - last[0]
                if dt > W or dt < 0:
                    h.clear()
                    self.integral[i] = 0.0
                elif dt > 0:
                    self.integral[i] += 0.5 * (v + last[2]) * dt
            self.last[i] = (t, q, v)
            h.append((t, q, self.integral[i]))
            while len(h) > 2 and t - h[1][0] >= W:
                h.popleft()
            t0, q0, i0 = h[0]
            if t - t0 < W * (1 - 1e-9):
                continue
            moved, integrated = q - q0, self.integral[i] - i0
            err = abs(moved - integrated)
            self.pv_worst[i] = max(self.pv_worst[i], err)
            if err > self.pv_tol[i]:
                return [(S.POSITION_VELOCITY_MISMATCH, i,
                         f"position moved {math.degrees(moved):.2f} deg in {(t - t0) * 1e3:.0f} ms while the drive's "
                         f"velocity integrates to {math.degrees(integrated):.2f} deg (tolerance "
                         f"{math.degrees(self.pv_tol[i]):.2f} deg): a frozen encoder or position register, or (with "
                         f"a motor-side velocity) a cable that went slack",
                         {"moved_deg": math.degrees(moved), "integrated_deg": math.degrees(integrated),
                          "window_s": t - t0})]
        return []

    def _torque(self, rec):
        fresh, meas, sent, prev = rec.fresh.tolist(), rec.tau_meas.tolist(), rec.tau.tolist(), self.tau_prev
        for i, m in enumerate(meas):
            if not fresh[i] or not math.isfinite(m):
                continue
            err = min(abs(m - sent[i]), abs(m - prev[i]))
            tol = self.tq_tol[i] + self.cfg.torque_tolerance_ratio * max(abs(sent[i]), abs(prev[i]))
            self.tq_worst[i] = max(self.tq_worst[i], err)
            if err <= tol:
                self.streak[i] = 0
                continue
            self.streak[i] += 1
            if self.streak[i] >= self.tq_cycles:
                return [(S.TORQUE_MISMATCH, i,
                         f"the drive reports {m:.2f} N m for {self.streak[i]} samples while {sent[i]:.2f} N m is "
                         f"commanded (tolerance {tol:.2f} N m): a drive in current limit, or one that does not "
                         f"follow its commands", {"reported": m, "commanded": sent[i], "samples": self.streak[i]})]
        return []


def _samples(seed, cycles):
    """Per cycle and joint: fresh?, the stamp's step (a period, a repeat, backwards, a gap, jitter), the
    velocity (or not a number), a slip of the position beside what the velocity moves it (or a position
    that is not a number), the torque reported (or none) and the one sent; runs of each, as faults come."""
    rng = np.random.default_rng(seed)
    steps = np.array([T, 0.0, -T, 0.02, 0.4 * T, 1.7 * T])
    slips = np.array([0.0, 0.004, -0.004, 0.02, math.nan])
    run = lambda p, size: np.repeat(rng.choice(len(p), size, p=p), 8)[:cycles]   # noqa: E731 - runs of 8
    step = steps[run([0.8, 0.06, 0.02, 0.02, 0.05, 0.05], (cycles + 7) // 8)]
    slip = slips[run([0.85, 0.05, 0.05, 0.02, 0.03], (cycles + 7) // 8)]
    v = np.where(rng.random(cycles) < 0.05, math.nan, np.cumsum(rng.normal(0, 0.3, cycles)))
    sent = 5 * np.sin(np.arange(cycles) * 0.01) + rng.normal(0, 0.5, cycles)
    meas = np.where(rng.random(cycles) < 0.05, math.nan, np.roll(sent, 1) + rng.normal(0, 1.5, cycles))
    return zip(rng.random(cycles) < 0.9, step, v, slip, meas, sent)


@pytest.mark.parametrize("plain", [False, True], ids=["compiled", "plain"])
@pytest.mark.parametrize("seed", range(4))
def test_the_compiled_drive_numbers_find_what_the_deque_window_found(plain, seed, monkeypatch):
    """Gaps, repeated and backward stamps, numbers that are not numbers, resets: the same findings, the
    same worst values and streaks (the window semantics: a gap clears it, the tolerance, the streak)."""
    if plain and hasattr(S._drive_numbers, "py_func"):
        monkeypatch.setattr(S, "_drive_numbers", S._drive_numbers.py_func)
    cfg = SupervisionConfig(position_velocity_window_s=None if seed == 3 else 0.01,
                            position_velocity_tolerance_deg=(0.5, 1.0), torque_mismatch_cycles=None if seed == 2 else 3,
                            torque_tolerance=1.0)
    d = [Drv("a"), Drv("b")]
    mon, ref = S.DriveNumbers(d, cfg, T), _DequeDriveNumbers(2, cfg)
    rec, stamp, q = CycleRecord(2, T), [0.0, 0.0], [0.0, 0.0]
    found, grown = 0, mon._ring.shape[1]
    for k, row in enumerate(zip(*(_samples(100 * seed + i, 3000) for i in range(2)))):
        if k % 997 == 500:
            mon.reset()
            ref.reset()
        for i, (fresh, step, v, slip, meas, sent) in enumerate(row):
            stamp[i] += step
            q[i] += (v * step if math.isfinite(v) else 0.0) + (slip if math.isfinite(slip) else 0.0)
            rec.fresh[i], rec.q_raw[i], rec.stamp[i] = fresh, q[i] + slip - slip, stamp[i]
            rec.tau_meas[i], rec.tau[i] = meas, sent
            d[i].feedback.velocity = v
        got = mon.check(rec)
        assert got == ref.check(rec, [x.feedback.velocity for x in d]), k
        assert (mon.pv_worst, mon.tq_worst, mon.streak) == (ref.pv_worst, ref.tq_worst, ref.streak), k
        found += bool(got)
    assert found > 20                                  # the comparison saw findings of its kind
    assert seed == 3 or mon._ring.shape[1] > grown     # and windows of more samples than the ring first held


# ------------------------------------------------------------------ configuration

def build_cfg(data):
    ctx = Ctx("run.yaml", {}, (), "supervision", 2)
    out = build(SupervisionConfig, data, ctx)
    ctx.raise_if_any()
    return out


def test_the_supervision_section_validates_with_key_paths():
    cfg = build_cfg({"error_frames_max": 20, "position_velocity_tolerance_deg": [0.5, 2.0], "load_fault": 0.9})
    assert cfg.error_frames_max == 20 and cfg.position_velocity_tolerance_deg == (0.5, 2.0)
    assert build_cfg({}).torque_tolerance == (2.0, 2.0)          # a scalar default broadcasts to the joints
    for data, words in (({"error_frames_max": -1}, "supervision.error_frames_max: must be >= 0"),
                        ({"position_velocity_window_s": 10.0}, "at most 5 s"),
                        ({"torque_tolerance": [1.0]}, "one value per joint (2)"),
                        ({"torque_tolerance_ratio": 1.5}, "must be in [0, 1]"),
                        ({"load_faul": 0.9}, "did you mean 'load_fault'")):
        with pytest.raises(ConfigError) as exc:
            build_cfg(data)
        assert words in str(exc.value), (data, str(exc.value))


def test_make_monitors_taps_every_bus_and_its_status_is_json():
    L = launch(lockstep_run("cia402"))
    try:
        loop = L.loop
        taps = S.taps_of(loop.buses.values())
        assert len(taps) == len(loop.buses) == 1
        assert {type(m).__name__ for m in loop.monitors} == {"HostStall", "LoopRate", "BusErrors", "BusLoad",
                                                            "SecondMaster", "DriveNumbers"}
        loop.start()
        loop.begin()
        for _ in range(200):
            loop.cycle()
        st = loop.status()["monitors"]
        json.dumps(st)
        assert st["BusLoad"]["sim0"]["load"] == pytest.approx(st["BusLoad"]["sim0"]["admitted_load"], rel=0.05)
        assert loop.safety.fault is None
    finally:
        loop.stop()
        L.close()


def test_every_new_cause_is_one_the_hold_reaction_must_not_trust():
    assert S.NO_FEEDBACK_CAUSES == set(S.CAUSES) and len(set(S.CAUSES)) == len(S.CAUSES)


# ------------------------------------------------------------------ the bus spy

def test_the_spy_flags_over_limit_torque_frames_of_every_protocol():
    for protocol in ("cia402", "mit", "odrive"):
        run = lockstep_run(protocol)
        drivers = [make_driver(j, T) for j in run.robot.joints]
        spy = TorqueSpy(drivers, [j.limits.torque for j in run.robot.joints])
        for tau in (0.0, 150.0, -199.9):
            for m in drivers[1].command(tau):
                spy(m)
        assert spy.frames == 3 and not spy.bad and spy.max_abs[1] == pytest.approx(199.9, abs=0.2)
        for m in drivers[0].command(260.0):          # beyond the 200 N m limit (the codec can carry it)
            spy(m)
        if protocol == "odrive":
            spy(can.Message(arbitration_id=odrive.arb_id(drivers[0].node_id, odrive.SET_INPUT_TORQUE),
                            is_extended_id=False, data=odrive.encode_input_torque(math.nan)))
        assert len(spy.bad) == (2 if protocol == "odrive" else 1), (protocol, spy.bad)
        if protocol == "mit":                        # magic frames are not torque commands
            spy(can.Message(arbitration_id=drivers[0].node_id, data=mit.ENTER, is_extended_id=False))
            assert spy.frames == 4


# ------------------------------------------------------------------ the socketcand server never blocks

def test_a_client_that_stops_reading_never_blocks_the_world_and_the_stream_stays_whole():
    a, b = socket.socketpair()
    a.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
    client = SC._Client(None, a, "test")
    writer = threading.Thread(target=client._writer, daemon=True)
    writer.start()
    msg = can.Message(arbitration_id=0x181, data=bytes(range(8)), timestamp=1.0, is_extended_id=False)
    frame = SC.format_frame(msg)
    n = SC.MAX_BACKLOG // len(frame) + 5000
    pushed = threading.Event()

    def push():
        for _ in range(n):
            client._push(msg)
        pushed.set()

    threading.Thread(target=push, daemon=True).start()
    assert pushed.wait(30), "_push blocked on a client that does not read"
    assert client.dropped > 0
    # the reader comes back: what was not dropped arrives, whole frames only, in order
    expected = (n - client.dropped) * len(frame)
    b.settimeout(10)
    got = b""
    while len(got) < expected:
        chunk = b.recv(1 << 16)
        assert chunk, "the stream ended early"
        got += chunk
    assert got == frame * (n - client.dropped)
    client.open = False
    client._wake.set()
    writer.join(5)
    a.close()
    b.close()


def test_error_frames_read_in_words():
    text = S.describe_error_frame(err(S.CAN_ERR_PROT | S.CAN_ERR_BUSERROR | S.CAN_ERR_CNT,
                                      bytes([0, 0, S.CAN_ERR_PROT_STUFF | S.CAN_ERR_PROT_TX, 0, 0, 0, 97, 3])))
    assert text.startswith("error frame protocol+bus_error+counters") and "stuff (tx)" in text
    assert "tx errors 97, rx errors 3" in text


def test_the_shipped_robot_files_load_with_the_supervision_defaults():
    for name in ("default", "sim_mit", "sim_odrive"):
        run = load_run(CONFIGS / "runs" / f"{name}.yaml")
        limit, _ = S.stall_limit(run, SupervisionConfig())
        assert 0 < limit <= 0.1


# ------------------------------------------------------------------ the run file's supervision section
def test_the_run_files_supervision_section_reaches_the_monitors(tmp_path):
    run = load_run(CONFIGS / "runs" / "default.yaml",
                   {"loop.clock": "lockstep", "supervision.torque_mismatch_cycles": 7,
                    "supervision.stall_limit_s": 0.25})
    assert run.supervision.torque_mismatch_cycles == 7
    L = launch(run)
    try:
        mons = {type(m).__name__: m for m in L.loop.monitors}
        assert mons["HostStall"].status()["limit_s"] == 0.25
        assert mons["DriveNumbers"].cfg.torque_mismatch_cycles == 7
    finally:
        L.close()
    text = (CONFIGS / "runs" / "default.yaml").read_text().replace("../", str(CONFIGS) + "/")
    bad = tmp_path / "run.yaml"
    bad.write_text(text + "supervision:\n  torque_mismatch_cycle: 5\n")
    with pytest.raises(ConfigError, match=r"supervision.torque_mismatch_cycle: unknown key.*torque_mismatch_cycles"):
        load_run(bad)


@pytest.mark.parametrize("cause", S.CAUSES)
def test_hold_escalates_to_disable_on_every_supervision_fault(cause):
    assert reaction_for("hold", cause, feedback_ok=True).name == "disable"
    assert reaction_for("hold", "tracking_error", feedback_ok=True).name == "hold"
