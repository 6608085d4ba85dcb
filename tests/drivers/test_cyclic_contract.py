"""What a python-can user expects of a bus, written from the ideas of python-can's own back-to-back
tests (test/back2back_test.py) and of its cyclic task (broadcastmanager.ThreadBasedCyclicSendTask),
against the two transports of the simulated robot: the `cdr_sim` bus (lockstep: simulated time,
exact) and `cdr-sim serve`'s socketcand server with python-can's socketcand client (real time).

Frames of every kind come back unchanged, with direction, stamps and filters as python-can has
them; no frame of the sender's comes back to it unless asked; writes from many threads all arrive,
each thread's in order; `send_periodic` keeps its rate, `modify_data` changes the frames without
moving their instants, a message edited in place is what is sent, `duration`, `stop` and `start`.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import can
import pytest
from can.broadcastmanager import ModifiableCyclicTaskABC, RestartableCyclicTaskABC

from cdr_rt.config import load_run
from cdr_rt.service.launch import launch
from drivers.cyclic import SocketcandCyclicTask
from sim_bus.socketcand import SocketcandServer
from sim_bus.world import SimRobot

from helpers import CONFIGS, lockstep_run

CHANNEL = "paper-2dof"
# ids no drive of the robot acts on or sends (its drives are CiA 402 nodes 1 and 2)
STD, EXT = (0x123, 0x124, 0x7F0), (0x1ABCDE01, 0x18FF50E5)
OURS = set(STD) | set(EXT)


@dataclass
class Transport:
    name: str
    robot: SimRobot
    server: SocketcandServer | None = None

    @property
    def lockstep(self) -> bool:
        return self.server is None

    def bus(self, **kw: Any) -> can.BusABC:
        if self.server is None:
            return can.Bus(interface="cdr_sim", channel=CHANNEL, **kw)
        return can.Bus(interface="socketcand", channel=CHANNEL, host=self.server.host, port=self.server.port,
                       tcp_tune=True, **kw)

    def now(self) -> float:
        """The clock of the frames' stamps: world time in lockstep, the epoch's seconds otherwise."""
        return self.robot.t if self.lockstep else time.time()


@pytest.fixture(scope="module", params=["cdr_sim", pytest.param("socketcand", marks=pytest.mark.realtime)])
def transport(request) -> Iterator[Transport]:
    run = load_run(CONFIGS / "runs" / "default.yaml")
    realtime = request.param == "socketcand"
    robot = SimRobot(run.robot, run.case, run.loop.period, realtime=realtime).register()
    server = None
    if realtime:
        server = SocketcandServer(robot, "127.0.0.1", 0).start()
        robot.start()
    try:
        yield Transport(request.param, robot, server)
    finally:
        if server is not None:
            server.close()
        robot.unregister()


@pytest.fixture
def pair(transport) -> Iterator[tuple[can.BusABC, can.BusABC]]:
    a, b = transport.bus(), transport.bus()
    try:
        yield a, b
    finally:
        a.shutdown()
        b.shutdown()


def collect(bus: can.BusABC, seconds: float, ids=OURS, want: int | None = None) -> list[can.Message]:
    """Our frames `bus` receives for `seconds` of its clock (simulated in lockstep), or until `want`."""
    out: list[can.Message] = []
    robot = getattr(bus, "robot", None)
    lockstep = robot is not None and not robot.realtime
    clock = (lambda: robot.t) if lockstep else time.monotonic
    end = clock() + seconds
    while clock() < end - 1e-9 and (want is None or len(out) < want):
        m = bus.recv(min(0.05, max(end - clock(), 0.0)))
        if m is not None and m.arbitration_id in ids:
            out.append(m)
    return out


def frames(transport: Transport) -> list[can.Message]:
    out = [can.Message(arbitration_id=i, data=bytes(range(0xA0, 0xA0 + n)), is_extended_id=False)
           for i in STD[:1] for n in range(9)]
    out += [can.Message(arbitration_id=i, data=b"\x01\x02\x03", is_extended_id=True) for i in EXT]
    out.append(can.Message(arbitration_id=STD[2], data=bytes(8), is_extended_id=False))
    if transport.lockstep:      # socketcand's text protocol carries data frames only
        out.append(can.Message(arbitration_id=STD[1], is_remote_frame=True, dlc=4, is_extended_id=False))
    return out


def test_frames_of_every_kind_arrive_unchanged(transport, pair):
    a, b = pair
    sent = frames(transport)
    t0 = transport.now()
    for m in sent:
        a.send(m)
    got = collect(b, 1.0, want=len(sent))
    assert [(m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.dlc, bytes(m.data)) for m in got] == \
        [(m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.dlc, bytes(m.data)) for m in sent]
    assert all(g is not s for g, s in zip(got, sent, strict=True))      # a frame of its own, not the sender's
    assert all(m.is_rx and not m.is_error_frame and not m.is_fd for m in got)
    assert all(m.channel == CHANNEL for m in got)
    # stamped on the bus's clock at the instant it was on the bus, in order
    ts = [m.timestamp for m in got]
    assert ts == sorted(ts)
    assert t0 - 1e-6 <= ts[0] and ts[-1] <= transport.now() + 1e-6
    assert collect(a, 0.05) == []                    # the sender hears nothing of its own by default


def test_filters_pass_only_what_they_match(transport):
    a = transport.bus()
    b = transport.bus(can_filters=[{"can_id": STD[0], "can_mask": 0x7FF, "extended": False}])
    try:
        for i in (*STD, *EXT):
            a.send(can.Message(arbitration_id=i, data=b"\x11", is_extended_id=i in EXT))
        assert [m.arbitration_id for m in collect(b, 0.3)] == [STD[0]]
        b.set_filters([{"can_id": 0x18000000, "can_mask": 0x1F000000, "extended": True}])
        for i in (*STD, *EXT):
            a.send(can.Message(arbitration_id=i, data=b"\x22", is_extended_id=i in EXT))
        assert [m.arbitration_id for m in collect(b, 0.3)] == [EXT[1]]
    finally:
        a.shutdown()
        b.shutdown()


@pytest.mark.parametrize("transport", ["cdr_sim"], indirect=True)    # python-can's socketcand client has none
def test_own_messages_come_back_only_when_asked(transport):
    a = transport.bus(receive_own_messages=True)
    try:
        msg = can.Message(arbitration_id=STD[0], data=b"\x05\x06", is_extended_id=False)
        a.send(msg)
        got = collect(a, 0.1)
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(STD[0], b"\x05\x06")]
        assert got[0] is not msg and not got[0].is_rx          # its own frame, marked sent
    finally:
        a.shutdown()


def test_writes_from_many_threads_all_arrive_in_each_threads_order(transport, pair):
    a, b = pair
    n_threads, n_each = 4, 50
    barrier = threading.Barrier(n_threads)

    def writer(k: int) -> None:
        barrier.wait()
        for i in range(n_each):
            a.send(can.Message(arbitration_id=STD[0], data=bytes([k, i]), is_extended_id=False))

    threads = [threading.Thread(target=writer, args=(k,)) for k in range(n_threads)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(10)
    got = collect(b, 2.0, want=n_threads * n_each)
    assert len(got) == n_threads * n_each
    for k in range(n_threads):
        assert [m.data[1] for m in got if m.data[0] == k] == list(range(n_each))


def test_send_periodic_rate_modify_data_and_in_place_edits(transport, pair):
    a, b = pair
    msg = can.Message(arbitration_id=STD[0], data=bytearray(b"\x01\x00"), is_extended_id=False)
    task = a.send_periodic(msg, 0.01)
    try:
        assert isinstance(task, ModifiableCyclicTaskABC) and isinstance(task, RestartableCyclicTaskABC)
        first = collect(b, 0.2)
        task.modify_data(can.Message(arbitration_id=STD[0], data=b"\x02\x00", is_extended_id=False))
        second = collect(b, 0.2)
        with pytest.raises(ValueError, match="arbitration ID"):
            task.modify_data(can.Message(arbitration_id=STD[1], data=b"\x03", is_extended_id=False))
        edited = task.messages[0]
        edited.data[1] = 0x55            # the task's own message edited in place: sent from then on
        third = collect(b, 0.2)
    finally:
        task.stop()
    for part in (first, second, third):
        assert 15 <= len(part) <= 25, len(part)
    assert {bytes(m.data) for m in first} == {b"\x01\x00"}
    assert bytes(second[-1].data) == b"\x02\x00" and b"\x01\x00" not in {bytes(m.data) for m in second[2:]}
    assert bytes(third[-1].data) == b"\x02\x55"
    stamps = [m.timestamp for m in first + second + third]
    steps = [y - x for x, y in zip(stamps, stamps[1:])]
    if transport.lockstep:      # on the world's clock: every step one period, through both changes
        assert max(abs(s - 0.01) for s in steps) < 1e-9
    else:                       # python-can's thread in this process, on a loaded machine
        assert sum(steps) / len(steps) == pytest.approx(0.01, rel=0.2)


def test_send_periodic_duration_stop_and_restart(transport, pair):
    a, b = pair
    msg = can.Message(arbitration_id=STD[2], data=b"\x09", is_extended_id=False)
    task = a.send_periodic(msg, 0.01, duration=0.1)
    got = collect(b, 0.3)
    if transport.lockstep:
        assert len(got) == 10
    else:
        assert 7 <= len(got) <= 11
    task.stop()                    # stopping a task that ended is allowed
    assert collect(b, 0.05) == []
    task.start()                   # restarted: from its first frame, for its duration again
    again = collect(b, 0.3)
    task.stop()
    assert (len(again) == 10) if transport.lockstep else (7 <= len(again) <= 11)
    if transport.lockstep:
        assert again[0].timestamp > got[-1].timestamp + 0.1


@pytest.mark.realtime
@pytest.mark.parametrize("transport", ["socketcand"], indirect=True)
def test_a_bcm_job_updated_keeps_its_timer(transport):
    """socketcand's BCM mode (the server's clock): `modify_data` is `< update >`, no new phase."""
    assert transport.server is not None
    rx = transport.bus()
    task = SocketcandCyclicTask(transport.server.host, transport.server.port, CHANNEL,
                                can.Message(arbitration_id=STD[1], data=b"\x01", is_extended_id=False), 0.005)
    try:
        before = collect(rx, 0.15, ids={STD[1]})
        task.modify_data(can.Message(arbitration_id=STD[1], data=b"\x02", is_extended_id=False))
        after = collect(rx, 0.15, ids={STD[1]})
    finally:
        task.stop()
        rx.shutdown()
    stamps = [m.timestamp for m in before + after]
    assert bytes(after[-1].data) == b"\x02"
    # stamped by the server at the job's instants: one period apart across the update
    assert max(abs((y - x) - 0.005) for x, y in zip(stamps, stamps[1:])) < 3e-6


@pytest.mark.realtime
def test_a_robot_in_its_own_process_keeps_the_contract_and_echoes_its_periodic_frames():
    """`process: true`: the child sends a parent's periodic frames on its clock; the parent's other
    endpoints and the task's observers see each one, and modify_data keeps the task's instants."""
    run = lockstep_run("cia402", **{"loop.clock": "realtime"})
    b = run.robot.buses["sim0"]
    run = dataclasses.replace(run, robot=dataclasses.replace(
        run.robot, buses={"sim0": dataclasses.replace(b, channel="proc-contract", options={"process": True})}))
    L = launch(run)
    tx = can.Bus(interface="cdr_sim", channel="proc-contract")
    rx = can.Bus(interface="cdr_sim", channel="proc-contract", can_filters=[{"can_id": 0x123, "can_mask": 0x7FF}])
    try:
        assert type(L.sims[0]).__name__ == "SimProcess"
        task = tx.send_periodic(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False), 0.01)
        assert isinstance(task, ModifiableCyclicTaskABC)
        seen: list[can.Message] = []
        task.on_sent.append(seen.append)
        got: list[can.Message] = []
        deadline = time.monotonic() + 5.0
        while len(got) < 10 and time.monotonic() < deadline:
            m = rx.recv(0.1)
            if m is not None:
                got.append(m)
        assert len(got) == 10 and all(bytes(m.data) == b"\x01" for m in got)
        task.modify_data(can.Message(arbitration_id=0x123, data=b"\x02", is_extended_id=False))
        while time.monotonic() < deadline and not (got and bytes(got[-1].data) == b"\x02" and len(got) > 14):
            m = rx.recv(0.1)
            if m is not None:
                got.append(m)
        task.stop()
        new = [m for m in got if bytes(m.data) == b"\x02"]
        assert len(new) >= 3, [bytes(m.data) for m in got]
        # one grid through the change: every frame's instant a whole number of periods after the first
        t0 = got[0].timestamp
        assert all(abs((m.timestamp - t0) / 0.01 - round((m.timestamp - t0) / 0.01)) < 0.05 for m in got)
        assert len(seen) >= len(got) - 1 and {bytes(m.data) for m in seen} >= {b"\x01", b"\x02"}
    finally:
        tx.shutdown()
        rx.shutdown()
        L.close()
