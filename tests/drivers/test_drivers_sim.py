"""Each driver against its simulated twin: bring-up, run, fault, fault reset; third-party masters."""

import dataclasses
import os
import socket
import subprocess
import sys
import time

import can
import canopen
import numpy as np
import pytest

from cdr_rt.config import BusConfig, load_run, load_section
from cdr_rt.service.launch import launch
from drivers import cia402 as C
from drivers import make_driver
from drivers.probe import asked_ids, probe
from drivers.session import BringupError
from sim_bus.attach import BusAttachment
from sim_bus.firmware.cia402 import object_dictionary
from sim_bus.world import SimRobot

from drives_helpers import CONFIGS, ROOT, cycles
from drives_helpers import robot as shipped_robot

PROTOCOLS = ("cia402", "mit", "odrive")


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_bringup_run_fault_reset(launched, protocol):
    L = launched(protocol)
    sim = L.sims[0]
    drivers = L.loop.drivers
    assert not any(tw.torque_enabled for tw in sim.twins)          # nothing enabled before start
    L.loop.start()
    assert all(d.enabled for d in drivers) and all(tw.torque_enabled for tw in sim.twins)
    # run: a torque command reaches the plant in SI joint units (within the protocol's quantisation)
    cycles(L, 5, tau=5.0)
    for tw in sim.twins:
        assert tw.joint_torque() == pytest.approx(5.0, abs=0.15)
    for d in drivers:
        assert d.feedback.position == pytest.approx(sim.q[drivers.index(d)], abs=2e-3)
    # fault: the drive faults; the driver decodes it into one fault type with a readable reason
    sim.twins[1].inject_fault(sim.t)
    cycles(L, 12)      # ODrive reports errors in its heartbeat (every 10 ms in this robot's config)
    assert drivers[1].fault is not None and drivers[0].fault is None
    reason = drivers[1].fault.reason
    assert {"cia402": "EMCY 0x2310", "mit": "over-current", "odrive": "DRV_FAULT"}[protocol] in reason
    assert sim.twins[1].joint_torque() == 0.0
    # fault reset: bring-up again clears it and re-enables
    L.loop.session.bring_up(drivers)
    assert drivers[1].fault is None and sim.twins[1].torque_enabled
    # safe shutdown: every protocol's safe state
    L.loop.session.shutdown(drivers)
    cycles(L, 2)
    assert not any(tw.torque_enabled for tw in sim.twins)
    assert all(tw.joint_torque() == 0.0 for tw in sim.twins)


def test_cia402_quick_stop_then_disable(launched):
    L = launched("cia402")
    L.loop.start()
    tw = L.sims[0].twins[0]
    d = L.loop.drivers[0]
    io = L.loop.session.io_of(d)
    period = L.loop.T

    def next_sync():            # the RPDO is latched: the periodic SYNC producer applies it
        L.loop.clock.sleep_until(L.loop.clock.now() + period)

    io.send(d.control(C.CW_QUICK_STOP))
    next_sync()
    assert tw.state == "QUICK STOP ACTIVE" and tw.joint_torque() == 0.0
    io.send(d.control(C.CW_DISABLE_VOLTAGE))
    next_sync()
    assert tw.state == "SWITCH ON DISABLED"


def test_cia402_rpdo_timeout(launched):
    L = launched("cia402")
    L.loop.start()
    d0, d1 = L.loop.drivers
    io = L.loop.session.io_of(d0)
    for _ in range(110):   # SYNC without RPDOs: the drive's RPDO deadline (0x1400:5, 100 ms) trips
        L.loop.clock.sleep_until(L.loop.clock.now() + 0.001)
        io.sync()
        io.drain(L.loop.clock.now())
    assert d0.fault is not None and "RPDO timeout" in d0.fault.reason


def test_cia402_heartbeat_loss(launched):
    L = launched("cia402")
    L.loop.start()
    sim = L.sims[0]
    d0, d1 = L.loop.drivers
    sim.twins[1].silent = True
    for _ in range(400):
        cycles(L, 1)
        d0.supervise(L.loop.clock.now())
        d1.supervise(L.loop.clock.now())
    assert d0.fault is None
    assert d1.fault is not None and "heartbeat lost" in d1.fault.reason


def test_cia402_reboot_mid_run_is_a_fault(launched):
    L = launched("cia402")
    L.loop.start()
    L.sims[0].twins[0].reboot(L.sims[0].t)
    L.loop.session.poll()
    assert L.loop.drivers[0].fault is not None and "rebooted" in L.loop.drivers[0].fault.reason


def test_mit_zero_command_before_enable(launched):
    L = launched("mit")
    tw = L.sims[0].twins[0]
    # a stale command left in the motor from an earlier session
    tw.last_cmd = (0.0, 0.0, 0.0, 0.0, 10.0)
    L.loop.start()
    assert tw.motor_mode and abs(tw.joint_torque()) < 0.2     # replayed the zero command, not 10 N m


def test_odrive_watchdog(launched):
    L = launched("odrive")
    L.loop.start()
    L.loop.clock.sleep_until(L.loop.clock.now() + 0.2)        # nobody feeds the axis
    L.loop.session.poll()
    d = L.loop.drivers[0]
    assert d.fault is not None and "WATCHDOG_TIMER_EXPIRED" in d.fault.reason


def test_bringup_refuses_wrong_rated_torque(launched):
    L = launched("cia402", **{"robot.joints.0.driver.cia402.rated_torque": 5.0})
    L.sims[0].twins[0].od[(0x6076, 0)][0] = 10000      # the drive says 10 N m
    with pytest.raises(BringupError) as exc:
        L.loop.start()
    assert "0x6076" in str(exc.value) and "rated_torque" in str(exc.value)
    assert not any(tw.torque_enabled for tw in L.sims[0].twins)      # left disabled


def test_silent_drive_startup_error(launched):
    L = launched("odrive")
    L.sims[0].twins[1].silent = True
    with pytest.raises(BringupError) as exc:
        L.loop.start()
    assert "elbow" in str(exc.value) and "heartbeat" in str(exc.value)
    assert not any(tw.torque_enabled for tw in L.sims[0].twins)


@pytest.mark.realtime
# ---------------------------------------------------------------- a master nobody here wrote
def test_canopen_basenode402_enables_the_twin():
    robot = load_section("robot", CONFIGS / "robots" / "paper_2dof.yaml")
    sim = SimRobot(robot, None, 0.001, realtime=True)
    channel = f"cdr-test-{os.getpid()}"
    drive_side = can.Bus(interface="virtual", channel=channel)
    att = BusAttachment(sim, "paper-2dof", drive_side)
    sim.start()
    net = canopen.Network()
    net.connect(interface="virtual", channel=channel)
    try:
        node = canopen.BaseNode402(1, object_dictionary(1, 10000))
        net.add_node(node)
        node.nmt.state = "PRE-OPERATIONAL"
        node.setup_402_state_machine()
        node.sdo[0x6060].raw = 10
        node.nmt.state = "OPERATIONAL"
        node.rpdo[1].start(0.01)
        net.sync.start(0.01)
        node.state = "OPERATION ENABLED"
        assert node.state == "OPERATION ENABLED"
        assert sim.twins[0].state == "OPERATION ENABLED"
        deadline = time.monotonic() + 5.0         # TPDOs at every 10 ms SYNC: wait for the first
        while node.tpdo_values.get(0x6064) is None and time.monotonic() < deadline:
            time.sleep(0.01)
        counts = node.tpdo_values.get(0x6064)      # position actual, through the TPDO
        expected = int(np.floor(sim.twins[0].motor_angle() * 131072 / (2 * np.pi)))
        assert counts is not None and abs(counts - expected) < 2000
    finally:
        net.sync.stop()
        net.disconnect()
        att.close()
        drive_side.shutdown()
        sim.unregister()


# ---------------------------------------------------------------- socketcand across processes
def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def served():
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "sim_bus.cli", "serve", str(CONFIGS / "runs" / "default.yaml"),
                             "--port", str(port)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=ROOT)
    line = proc.stdout.readline()
    assert "socketcand 127.0.0.1" in line, proc.stderr.read()
    yield port
    proc.terminate()
    proc.wait(timeout=10)


@pytest.mark.realtime
def test_socketcand_roundtrip_and_enable(served):
    bus = can.Bus(interface="socketcand", channel="paper-2dof", host="127.0.0.1", port=served, tcp_tune=True)
    try:
        bus.send(C.sdo_upload(1, 0x1018, 2))
        deadline = time.monotonic() + 2.0
        reply = None
        while time.monotonic() < deadline:
            m = bus.recv(0.1)
            if m is not None and m.arbitration_id == 0x581:
                reply = C.decode_sdo_response(bytes(m.data))
                break
        assert reply == ("upload", 0x1018, 2, 0xC402)
    finally:
        bus.shutdown()
    run = load_run(CONFIGS / "runs" / "default.yaml")
    buses = {"sim0": BusConfig(interface="socketcand", channel="paper-2dof",
                               options={"host": "127.0.0.1", "port": served, "tcp_tune": True})}
    run = dataclasses.replace(run, robot=dataclasses.replace(run.robot, buses=buses))
    L = launch(run)
    try:
        L.loop.start()
        assert all(d.enabled and d.state == "OPERATION ENABLED" for d in L.loop.drivers)
        io = L.loop.buses["sim0"]
        n0 = [d.feedback.frames for d in L.loop.drivers]
        for _ in range(50):
            io.send([m for d in io.drivers for m in d.command(2.0)])
            io.sync()
            time.sleep(0.002)
            io.drain(time.monotonic())
        assert all(d.feedback.frames > n for d, n in zip(L.loop.drivers, n0))
        assert all(abs(d.feedback.torque - 2.0) < 0.2 for d in L.loop.drivers)   # torque actual 0x6077
    finally:
        L.loop.stop()
        L.close()


def test_cia402_deaf_drive_stops_by_its_rpdo_deadline(launched):
    L = launched("cia402")
    L.loop.start()
    tw = L.sims[0].twins[0]
    tw.deaf = True                      # hears nothing more from the master
    cycles(L, 110, tau=5.0)
    assert tw.state == "FAULT" and tw.joint_torque() == 0.0 and tw.od[(0x603F, 0)][0] == 0x8250


@pytest.mark.realtime
@pytest.mark.parametrize("run_name,protocol,mit_ids", [("default", "cia402", []), ("sim_mit", "mit", [1, 2, 5]),
                                                        ("sim_odrive", "odrive", [])])
def test_probe_finds_the_twins(run_name, protocol, mit_ids):
    run = load_run(CONFIGS / "runs" / f"{run_name}.yaml")
    sim = SimRobot(run.robot, run.case, 0.001, realtime=True).register()
    sim.start()
    bus = can.Bus(interface="cdr_sim", channel=run.robot.buses["sim0"].channel)
    try:
        found = probe(bus, listen=0.3, mit_ids=mit_ids)
    finally:
        bus.shutdown()
        sim.unregister()
    assert [(f.protocol, f.node_id) for f in found] == [(protocol, 1), (protocol, 2)]   # not id 5
    if protocol == "cia402":
        assert found[0].details["product"] == "0xC402" and "SWITCH ON DISABLED" in found[0].state
    if protocol == "odrive":
        assert found[0].state == "IDLE" and found[0].errors == "none"


def test_bringup_refuses_a_torque_clamp_above_the_drives_max_torque(launched):
    L = launched("cia402")
    L.sims[0].twins[1].od[(0x6072, 0)][0] = 1500       # 1.5 x 10 N m x gear 10 = 150 N m < the clamp 200 N m
    with pytest.raises(BringupError) as exc:
        L.loop.start()
    msg = str(exc.value)
    assert msg.startswith("elbow:") and "limits.torque 200 N m" in msg and "0x6072 = 1500" in msg and "150 N m" in msg
    assert not any(tw.torque_enabled for tw in L.sims[0].twins)


def test_bringup_accepts_a_clamp_at_the_drives_max_torque(launched):
    L = launched("cia402")
    for tw in L.sims[0].twins:
        tw.od[(0x6072, 0)][0] = 2000                   # exactly the 200 N m clamp at the joint
    L.loop.start()
    assert all(d.armed for d in L.loop.drivers)


def test_probe_asks_only_the_drives_that_send_nothing_unasked():
    """`inspect` scans a bus by listening; an MIT motor answers only when spoken to, so only its ids are asked."""
    for protocol, ids in (("cia402", []), ("mit", [1, 2]), ("odrive", [])):
        assert asked_ids(make_driver(j, 0.001) for j in shipped_robot(protocol).joints) == ids, protocol
