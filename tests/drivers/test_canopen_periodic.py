"""canopen, as its users drive a CiA 402 drive, against the simulated robot: BaseNode402's state
machine over a periodic RPDO (`node.rpdo[1].start(period)`: python-can's `send_periodic`, whose
data canopen changes through `modify_data`) with a periodic SYNC (`net.sync.start`), on the
`cdr_sim` bus in real time and over `cdr-sim serve`'s socketcand server with python-can's own
socketcand client."""

from __future__ import annotations

import time
from collections.abc import Iterator

import can
import canopen
import pytest
from canopen.profiles.p402 import BaseNode402

from cdr_rt.config import load_run
from drivers import cia402_states as S
from sim_bus.firmware.cia402 import object_dictionary
from sim_bus.socketcand import SocketcandServer
from sim_bus.world import SimRobot

from helpers import CONFIGS

CHANNEL = "paper-2dof"
PERIOD = 0.01           # canopen's SYNC and RPDO period, as its examples use


@pytest.fixture(scope="module")
def served() -> Iterator[tuple[SimRobot, SocketcandServer]]:
    run = load_run(CONFIGS / "runs" / "default.yaml")
    robot = SimRobot(run.robot, run.case, run.loop.period, realtime=True).register()
    server = SocketcandServer(robot, "127.0.0.1", 0).start()
    robot.start()
    try:
        yield robot, server
    finally:
        server.close()
        robot.unregister()


def _wait(pred, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            raise AssertionError(f"no {what} within {timeout} s")
        time.sleep(0.005)


def walk_and_set_torque(bus: can.BusABC, robot: SimRobot, node_id: int, permille: int) -> None:
    twin = robot.twins[node_id - 1]
    net = canopen.Network(bus)
    net.connect()
    node = BaseNode402(node_id, object_dictionary(node_id, 10000))
    net.add_node(node)
    try:
        node.nmt.state = "PRE-OPERATIONAL"
        node.setup_402_state_machine(read_pdos=True)      # the PDO mapping, read over SDO
        node.sdo["Modes of operation"].raw = 10           # cyclic synchronous torque
        assert node.rpdo[1].trans_type == 1 and [v.name for v in node.rpdo[1].map] == ["Controlword",
                                                                                        "Target torque"]
        net.sync.start(PERIOD)
        node.rpdo[1].start(PERIOD)
        node.nmt.state = "OPERATIONAL"
        # the drive's state known first: canopen's first change of the RPDO is then a real one
        _wait(lambda: node.state == "SWITCH ON DISABLED", 1.0, "SWITCH ON DISABLED in canopen's TPDO")
        node.state = "READY TO SWITCH ON"
        node.state = "OPERATION ENABLED"
        assert twin.state == S.OPERATION_ENABLED and node.state == "OPERATION ENABLED"
        node.rpdo[1]["Target torque"].raw = permille      # through the running periodic RPDO
        _wait(lambda: twin.od[(0x6071, 0)][0] == permille, 1.0, f"target torque {permille} in the drive")
        _wait(lambda: node.tpdo[1]["Torque actual value"].raw == permille, 1.0, "the torque back in its TPDO")
        assert twin.torque_enabled and twin.joint_torque() != 0.0
        node.state = "SWITCH ON DISABLED"
        assert not twin.torque_enabled
    finally:
        net.sync.stop()
        node.rpdo[1].stop()
        net.disconnect()


@pytest.mark.realtime
def test_canopen_walks_the_drive_with_a_periodic_rpdo_on_cdr_sim(served):
    robot, _ = served
    bus = can.Bus(interface="cdr_sim", channel=CHANNEL)
    spy = can.Bus(interface="cdr_sim", channel=CHANNEL)
    try:
        walk_and_set_torque(bus, robot, 1, 50)
        rpdo = []
        while (m := spy.recv(0)) is not None:
            if m.arbitration_id == 0x201:
                rpdo.append(m)
    finally:
        spy.shutdown()
        bus.shutdown()
    # the RPDO's changes (controlwords, the torque) went out in the task's frames without moving them:
    # one period apart on the simulated robot's clock from the first to the last
    assert {bytes(m.data) for m in rpdo} >= {bytes([0x06, 0, 0, 0]), bytes([0x0F, 0, 50, 0])}
    steps = [b.timestamp - a.timestamp for a, b in zip(rpdo, rpdo[1:])]
    assert len(steps) >= 4 and max(abs(s - PERIOD) for s in steps) < 1e-6, (min(steps), max(steps))


@pytest.mark.realtime
def test_canopen_walks_the_drive_over_socketcand(served):
    robot, server = served
    bus = can.Bus(interface="socketcand", channel=CHANNEL, host=server.host, port=server.port, tcp_tune=True)
    try:
        walk_and_set_torque(bus, robot, 2, -40)
    finally:
        bus.shutdown()
