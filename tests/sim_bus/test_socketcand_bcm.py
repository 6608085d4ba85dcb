"""SYNC from the socketcand server's broadcast manager (drivers/cyclic.py, sim_bus/socketcand.py).

python-can's socketcand client sends a periodic frame from a thread of the control process: each
SYNC then moves with that process's scheduling and the TCP hop. A BCM session's cyclic job runs in
the server (on the simulated robot's clock here, in the server host's kernel with the real
socketcand), so the drives sample at exact instants whatever the client does."""

import dataclasses
import logging
import socket
import time

import can
import pytest

from cdr_rt.config import BusConfig, load_run
from cdr_rt.service.launch import launch
from drivers.bus_io import BusIO
from drivers.cia402 import SYNC_ID, sync_message
from drivers.cyclic import SocketcandCyclicTask, socketcand_cyclic
from sim_bus.socketcand import SocketcandServer
from sim_bus.world import SimRobot

from drives_helpers import CONFIGS

CHANNEL = "paper-2dof"


@pytest.fixture
def server():
    run = load_run(CONFIGS / "runs" / "default.yaml")
    robot = SimRobot(run.robot, run.case, 0.001, realtime=True).register()
    srv = SocketcandServer(robot, "127.0.0.1", 0).start()
    robot.start()
    yield srv
    srv.close()
    robot.unregister()


def _raw(srv) -> can.BusABC:
    return can.Bus(interface="socketcand", channel=CHANNEL, host=srv.host, port=srv.port)


def _sync_stamps(bus: can.BusABC, seconds: float) -> list[float]:
    out, until = [], time.monotonic() + seconds
    while time.monotonic() < until:
        m = bus.recv(0.05)
        if m is not None and m.arbitration_id == SYNC_ID:
            out.append(m.timestamp)
    return out


def _bcm_session(srv) -> socket.socket:
    s = socket.create_connection((srv.host, srv.port), 2.0)
    assert s.recv(64) == b"< hi >"
    s.sendall(f"< open {CHANNEL} >".encode())
    assert s.recv(64) == b"< ok >"
    return s


@pytest.mark.realtime
def test_a_bcm_job_runs_on_the_servers_clock_and_stops_when_deleted(server):
    bus = _raw(server)
    try:
        task = SocketcandCyclicTask(server.host, server.port, CHANNEL, sync_message(), 0.001)
        assert task.start_time is None                     # the server's phase: not known to the client
        stamps = _sync_stamps(bus, 0.4)
        task.stop()
        time.sleep(0.05)
        _sync_stamps(bus, 0.05)                            # what was on its way before the delete
        after = _sync_stamps(bus, 0.1)
    finally:
        bus.shutdown()
    assert len(stamps) > 200
    steps = [b - a for a, b in zip(stamps, stamps[1:])]
    # stamped at the instants the job sent them (microsecond text): every step one period, none
    # moved by either process's scheduling
    assert max(abs(s - 0.001) for s in steps) < 3e-6, (min(steps), max(steps))
    assert after == []


@pytest.mark.realtime
def test_closing_a_bcm_session_removes_its_jobs(server):
    bus = _raw(server)
    try:
        s = _bcm_session(server)
        s.sendall(b"< add 0 2000 080 0 >")
        assert len(_sync_stamps(bus, 0.2)) > 50
        s.close()
        time.sleep(0.05)
        _sync_stamps(bus, 0.05)
        assert _sync_stamps(bus, 0.1) == []
    finally:
        bus.shutdown()


@pytest.mark.realtime
def test_a_bad_bcm_command_is_refused_with_what_is_wrong(server):
    s = _bcm_session(server)
    try:
        s.sendall(b"< add 0 0 080 0 >")
        assert b"interval above 0" in s.recv(256)
        s.sendall(b"< add 0 1000 080 2 01 >")
        assert b"DLC 2 does not match 1 data bytes" in s.recv(256)
        s.sendall(b"< delete 123 >")
        assert b"no cyclic job for id 123" in s.recv(256)
    finally:
        s.close()
    with pytest.raises(ValueError, match="period above 0"):
        SocketcandCyclicTask(server.host, server.port, CHANNEL, sync_message(), 0.0)
    with pytest.raises(can.CanInitializationError, match="expected '< ok >'"):
        SocketcandCyclicTask(server.host, server.port, "no-such-channel", sync_message(), 0.001)


class _Sync:
    needs_sync = True

    def __init__(self, counter: int):
        self.counter = counter

    def sync_counter(self) -> int:
        return self.counter


@pytest.mark.realtime
def test_bus_io_runs_sync_in_the_server_and_falls_back_to_a_thread_for_a_counter(server, caplog):
    opts = {"host": server.host, "port": server.port}
    bus = _raw(server)
    try:
        io = BusIO("sim0", bus, [_Sync(0)], periodic=socketcand_cyclic(opts, CHANNEL))
        assert io.start_sync(0.001, 123.0) is None and not io.sync_phase_known
        assert isinstance(io.sync_task, SocketcandCyclicTask)
        io.stop_sync()
        io = BusIO("sim0", bus, [_Sync(4)], periodic=socketcand_cyclic(opts, CHANNEL))
        with caplog.at_level(logging.WARNING, logger="drivers.bus_io"):
            assert io.start_sync(0.001, 123.0) == 123.0 and io.sync_phase_known
        assert not isinstance(io.sync_task, SocketcandCyclicTask)       # python-can's thread
        assert "repeats one frame; a SYNC counter cycles through 4" in caplog.text
        io.stop_sync()
    finally:
        bus.shutdown()


def _launch_on(server):
    run = load_run(CONFIGS / "runs" / "default.yaml")
    buses = {"sim0": BusConfig(interface="socketcand", channel=CHANNEL,
                               options={"host": server.host, "port": server.port, "tcp_tune": True})}
    return launch(dataclasses.replace(run, robot=dataclasses.replace(run.robot, buses=buses)))


@pytest.mark.realtime
def test_the_loop_over_socketcand_samples_on_the_servers_sync(server):
    """The daemon's side: the schedule is anchored on the TPDOs, and every sample the loop reads was
    taken at an instant of the server's SYNC (stamp steps whole periods), so the TDE's
    differences see no jitter of the client's."""
    L = _launch_on(server)
    stamps: list[list[float]] = [[], []]
    try:
        L.loop.start()
        L.loop.begin()
        assert L.loop.schedule == "periodic" and L.loop.sync_start is None and L.loop.pacer.synced
        for _ in range(600):
            L.loop.cycle()
            for i in range(2):
                if L.loop.rec.fresh[i]:
                    stamps[i].append(float(L.loop.rec.stamp[i]))
        assert L.loop.safety.fault is None
    finally:
        L.loop.stop()
        L.close()
    for s in stamps:
        assert len(s) > 400
        steps = [(b - a) / 0.001 for a, b in zip(s, s[1:])]
        assert max(abs(x - round(x)) for x in steps) < 3e-3


@pytest.mark.realtime
def test_a_second_masters_sync_is_still_seen_beside_the_servers(server):
    """Our SYNC comes back from the server as a received frame; another client's SYNC at the same
    rate doubles the count and latches second_master."""
    L = _launch_on(server)
    other = _raw(server)
    try:
        L.loop.start()
        L.loop.begin()
        for _ in range(200):
            L.loop.cycle()
        assert L.loop.safety.fault is None
        rogue = other.send_periodic(sync_message(), 0.001)
        for _ in range(300):
            L.loop.cycle()
            if L.loop.safety.fault is not None:
                break
        rogue.stop()
        assert L.loop.safety.fault is not None and L.loop.safety.fault.cause == "second_master"
        assert "0x080" in L.loop.safety.fault.detail
    finally:
        other.shutdown()
        L.loop.stop()
        L.close()
