"""The simulated world's shortcuts that keep it cheap enough for 12 joints in real time.

Each one must change only what it says it changes: a passive host frame (no integration up to
it) leaves the physics as it was, buses' SYNCs share one timer grid, the world's thread defers
to a reader that pumps it, a push wakes a waiting reader, and a CiA 402 drive's cyclic fast paths
(one struct per PDO mapping, the steady controlword) give the same frames as the general ones.
"""

import copy
import math
import threading
import time

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cdr_rt.config import load_run
from cdr_rt.service.launch import launch
from drivers import cia402_states as S
from sim_bus import world
from sim_bus.firmware.cia402 import Cia402Twin

from helpers import CONFIGS


def _lockstep(name: str, **over):
    return launch(load_run(CONFIGS / "runs" / f"{name}.yaml",
                           {"loop.clock": "lockstep", "case.duration": 1e6, **over}))


@pytest.fixture(scope="module")
def enabled_arm6():
    """The 6-joint arm on two buses, brought up and running in lockstep (drives OPERATIONAL,
    OPERATION ENABLED)."""
    L = _lockstep("arm6")
    L.loop.start()
    L.loop.begin()
    for _ in range(50):
        L.loop.cycle()
    yield L
    L.loop.stop()
    L.close()


def _frame(arb: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=arb, data=data, is_extended_id=False)


@settings(max_examples=300, deadline=None)
@given(arb=st.one_of(st.integers(0, 0x7FF), st.sampled_from([0x0, 0x80, 0x201, 0x202, 0x203, 0x181, 0x301,
                                                              0x601, 0x701, 0x77F])),
       data=st.binary(min_size=0, max_size=8))
def test_a_frame_the_twin_calls_passive_neither_reads_the_encoder_nor_changes_the_torque(enabled_arm6, arb, data):
    """passive() is what lets the world skip integrating up to a frame: if it says so, on_frame
    must not look at the joint (a NaN position would make _update_actuals raise) nor move the
    torque, the state or the statusword."""
    sim = enabled_arm6.sims[0]
    tw = copy.deepcopy(sim.twins[0])
    tw._send = lambda msg: None
    assert isinstance(tw, Cia402Twin) and tw.state == S.OPERATION_ENABLED
    msg = _frame(arb, data)
    if not tw.passive(msg):
        return
    tw.q = tw.qd = math.nan
    before = (tw.torque_motor, tw.state, tw.nmt, tw.od[(0x6041, 0)][0], tw.od[(0x6064, 0)][0])
    tw.on_frame(msg, 1.0)
    assert (tw.torque_motor, tw.state, tw.nmt, tw.od[(0x6041, 0)][0], tw.od[(0x6064, 0)][0]) == before


def test_passive_covers_the_synchronous_rpdo_and_not_what_acts_at_once(enabled_arm6):
    tw = enabled_arm6.sims[0].twins[0]
    n = tw.node_id
    assert tw.passive(_frame(0x200 + n, b"\x0f\x00\x10\x00"))          # latched until the SYNC
    assert tw.passive(_frame(0x200 + n + 1, b"\x0f\x00\x10\x00"))      # another node's command
    assert tw.passive(_frame(0x180 + n + 1, bytes(8)))                 # another node's feedback
    assert not tw.passive(_frame(0x200 + n, b"\x0f\x00\x10"))          # wrong length: the drive faults
    assert not tw.passive(_frame(0x80, b""))                            # SYNC: samples and applies
    assert not tw.passive(_frame(0x000, bytes([0x80, n])))              # NMT
    assert not tw.passive(_frame(0x600 + n, bytes(8)))                  # SDO


def test_passive_host_frames_leave_the_physics_as_it_was(monkeypatch):
    """Host frames that are events (sent 0.3 ms after the period's start, as the emulated compute
    time does): with the passive shortcut the plant is integrated in fewer pieces, to the same
    state. Open loop (a fixed torque pattern), so a difference is the world's, not a feedback's;
    RK4's step partition differs, so not bit for bit."""

    def run(shortcut: bool):
        L = _lockstep("default")
        sim = L.sims[0]
        if not shortcut:
            monkeypatch.setattr(sim, "_passive", lambda ev: False)
        calls = {"n": 0}
        orig = sim._integrate_to

        def counted(t):
            if t - sim.t > 1e-12:
                calls["n"] += 1
            orig(t)
        monkeypatch.setattr(sim, "_integrate_to", counted)
        L.loop.start()
        L.loop.begin()
        sim.host_delay = 0.0003
        T = L.loop.T
        t0 = sim.t
        for k in range(1500):
            L.loop._write(np.array([2.0 * math.sin(0.01 * k), -1.5 * math.cos(0.013 * k)]))
            sim.advance_to(t0 + (k + 1) * T)
        out = sim.plant.x.copy(), calls["n"], [tw.torque_motor for tw in sim.twins]
        L.loop.stop()
        L.close()
        return out

    x_fast, n_fast, tq_fast = run(True)
    x_slow, n_slow, tq_slow = run(False)
    assert n_slow - n_fast >= 1400                  # the RPDOs no longer split a period's integration
    assert tq_fast == tq_slow and any(tq_fast)
    assert np.abs(x_fast).max() > 0.01              # it moved
    assert np.allclose(x_fast, x_slow, rtol=0, atol=1e-9)


def test_syncs_of_a_robots_buses_share_one_timer_grid():
    run = load_run(CONFIGS / "runs" / "arm6.yaml", {"loop.clock": "lockstep"})
    sim = world.SimRobot(run.robot, run.case, run.loop.period)
    a, b = list(sim.channels.values())
    sync = _frame(0x80, b"")
    sim.advance_to(0.01)
    first = sim.send_periodic(a, [sync], 0.001, sender=None)
    sim.advance_to(0.0113)
    second = sim.send_periodic(b, [sync], 0.001, sender=None)
    assert first.start_time == pytest.approx(0.01)
    assert second.start_time == pytest.approx(0.012)                    # the next instant of the grid
    other = sim.send_periodic(b, [sync], 0.002, sender=None)            # another period: its own start
    assert other.start_time == pytest.approx(0.0113)
    given_start = sim.send_periodic(a, [sync], 0.001, sender=None, start=0.01234)
    assert given_start.start_time == pytest.approx(0.01234)
    seen = []
    sim.frame_hooks.append(lambda ch, m: (seen.append((ch, round(sim.t, 6))), m)[1])
    for task in (other, given_start):
        task.stop()
    sim.advance_to(0.0145)
    assert [t for ch, t in seen if ch == a] == [t for ch, t in seen if ch == b] == [0.012, 0.013, 0.014]


def test_the_worlds_thread_defers_to_a_reader_that_pumps():
    run = load_run(CONFIGS / "runs" / "default.yaml")
    sim = world.SimRobot(run.robot, run.case, run.loop.period, realtime=True)
    # the wait runs to an event 50 ms ahead (the calls themselves take some of it)
    assert 0.0 < sim._thread_wait(sim.now() + 0.05) <= 0.05
    sim.pump()
    assert sim.pumped_s > 0.0
    assert sim.defer < sim._thread_wait(sim.now() + 0.05) <= 0.05 + sim.defer
    ch = next(iter(sim.channels.values()))
    other = type("SocketcandLikeClient", (), {"receive_own_messages": False, "pumps": False,
                                              "_push": lambda self, m: None})()
    sim.attach(ch, other)                                               # an endpoint that does not pump
    assert 0.0 < sim._thread_wait(sim.now() + 0.05) <= 0.05
    sim.detach(ch, other)
    assert sim.defer < sim._thread_wait(sim.now() + 0.05)
    sim._last_pump -= 2 * sim.defer                                        # no pump for a while: on time again
    assert 0.0 < sim._thread_wait(sim.now() + 0.05) <= 0.05


def test_the_worlds_thread_defers_only_while_the_worlds_work_is_heavy():
    run = load_run(CONFIGS / "runs" / "default.yaml")
    sim = world.SimRobot(run.robot, run.case, run.loop.period, realtime=True)
    assert sim.deferring                                                # from the start
    t0 = time.monotonic()

    def second(work: float) -> None:                                    # one second with this much work
        nonlocal t0
        sim._load_at = (t0, sim.work_s)
        sim.work_s += work
        t0 += 1.0
        sim._judge_load(t0)
    second(0.15)
    assert sim.load == pytest.approx(0.15) and sim.deferring           # hysteresis: still above 0.12
    second(0.08)
    assert not sim.deferring                                            # light: on time
    sim.pump()
    assert 0.0 < sim._thread_wait(sim.now() + 0.05) <= 0.05             # a pump does not make it defer
    second(0.15)
    assert not sim.deferring                                            # below 0.2: stays on time
    second(0.3)
    assert sim.deferring
    sim.pump()
    assert sim.defer < sim._thread_wait(sim.now() + 0.05)


def test_a_push_wakes_a_reader_waiting_on_the_bus():
    """_push takes no lock and notifies only a counted waiter: the count must be in place before
    the reader looks at the queue, or a frame pushed in between would wait out the timeout."""
    run = load_run(CONFIGS / "runs" / "default.yaml")
    sim = world.SimRobot(run.robot, run.case, run.loop.period, realtime=True).register()
    try:
        bus = can.Bus(interface="cdr_sim", channel=next(iter(sim.channels.values())))
        woke = []

        def reader():
            t0 = time.monotonic()
            bus._wait(30.0)
            woke.append(time.monotonic() - t0)
        for _ in range(20):
            bus._rx.clear()
            woke.clear()
            th = threading.Thread(target=reader)
            th.start()
            deadline = time.monotonic() + 10.0
            while bus._waiting == 0 and time.monotonic() < deadline:
                time.sleep(0.0005)
            bus._push(_frame(0x123, b"x"))
            th.join(10.0)
            assert not th.is_alive() and woke and woke[0] < 10.0
        bus.shutdown()
    finally:
        sim.unregister()


def test_the_pdo_fast_paths_saturate_as_the_general_path_does(enabled_arm6):
    """A value outside its mapped type's range is saturated (the struct path falls back), and the
    struct path gives the general path's bytes."""
    tw = enabled_arm6.sims[0].twins[0]
    cfg = tw._sync_tpdos[0]
    assert cfg.packer is not None
    pos = cfg.mapped[1][0]               # TPDO1's position (0x60E4:1 on the shipped robots)
    assert pos is tw.od[(0x60E4, 1)]
    saved = pos[0]
    try:
        for value in (12345, -(1 << 31), (1 << 31) - 1, 1 << 40, -(1 << 40)):
            pos[0] = value
            assert tw._pack(cfg.mapped, cfg.packer) == tw._pack(cfg.mapped)
        pos[0] = 1 << 40
        assert tw._pack(cfg.mapped, cfg.packer)[2:6] == ((1 << 31) - 1).to_bytes(4, "little", signed=True)
    finally:
        pos[0] = saved


def test_the_steady_controlword_shortcut_still_sees_what_changes_the_state(enabled_arm6):
    """Enable operation again and again changes nothing; a fault in between (the state moved
    under the same controlword) is still seen, and a fault reset edge still acts."""
    tw = copy.deepcopy(enabled_arm6.sims[0].twins[0])
    tw._send = lambda msg: None
    tw._controlword(0x0F)
    tw._controlword(0x0F)
    assert tw.state == S.OPERATION_ENABLED and tw._steady is not None
    tw.inject_fault(1.0)
    assert tw.state == S.FAULT and tw.torque_motor == 0.0
    tw._controlword(0x0F)
    assert tw.state == S.FAULT and tw.od[(0x6041, 0)][0] & 0x08      # statusword: fault
    tw._controlword(0x8F)                                               # fault reset: a rising edge
    assert tw.state == S.SWITCH_ON_DISABLED


@pytest.mark.realtime
def test_the_loop_keeps_the_in_process_simulators_work_apart_from_the_hosts():
    """On the wall clock the loop's reads pump the in-process simulator: the drives' and the
    plant's work is then in the cycle, and the statistics give the host's side apart from it."""
    L = launch(load_run(CONFIGS / "runs" / "default.yaml", {"case.duration": 1e6}))
    try:
        L.loop.run(duration=1.5)
        st = L.loop.stats
        sim, host, cycle = st.hist["sim"], st.hist["host_cycle"], st.hist["cycle"]
        assert sim.n == host.n == cycle.n == st.cycles > 1000
        assert 0.0 < sim.total <= L.sims[0].pumped_s
        assert host.total == pytest.approx(cycle.total - sim.total, rel=1e-9, abs=1e-9)
        summary = st.summary()
        assert summary["host_cycle_s"]["p50"] < summary["cycle_s"]["p50"]
    finally:
        L.loop.stop()
        L.close()
