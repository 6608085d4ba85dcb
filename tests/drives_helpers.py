"""Helpers for the drive tests: configs, raw driver cycles, a bus spy, bare twins behind a
python-can virtual channel (for third-party masters), waiting for a condition with a deadline."""

from __future__ import annotations

import contextlib
import functools
import itertools
import math
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path

import can
import canopen

from cdr_rt.config import load_section
from cdr_rt.protocols import PROTOCOLS
from drivers import ProtocolError, host_heartbeats
from sim_bus.firmware import TWINS
from sim_bus.firmware.cia402 import object_dictionary

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"
_channels = itertools.count()


@functools.cache
def robot(protocol: str):
    """The shipped 2-DOF robot on that protocol's drives (a frozen config: safe to share)."""
    return load_section("robot", PROTOCOLS[protocol].robot_file())


def wait_for(pred: Callable[[], bool], what: str, timeout: float = 5.0) -> None:
    """Wall-clock wait for a condition another thread brings about; fails naming it after `timeout`."""
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.001)


def cycles(L, n: int, tau: float | None = None, commands: bool = True, sync: bool = True,
           heartbeats: bool = True, before: Callable[[], None] | None = None) -> None:
    """Run n raw driver cycles (no controller) on a launched lockstep run: advance one period,
    read, then (each optional, for master-failure scenarios) the torque commands, the SYNC and
    the master's heartbeats the drives consume."""
    loop = L.loop
    for _ in range(n):
        loop.clock.sleep_until(loop.clock.now() + loop.T)
        now = loop.clock.now()
        for io in loop.buses.values():
            io.drain(now)
            if before is not None:
                before()
            if commands:
                io.send([m for d in io.drivers for m in d.command(0.0 if tau is None else tau)])
            if sync:
                io.sync()           # nothing, where a periodic producer runs (loop.sync: periodic)
            else:
                io.stop_sync()      # a master that died takes its producer with it (its socket closes)
            if heartbeats:
                L.loop.session.send_heartbeats()


class BusSpy:
    """Wraps a BusIO's python-can bus: records every frame sent and received through it (and,
    given a clock, when each was sent)."""

    def __init__(self, io, clock=None):
        self.io = io
        self.inner = io.bus
        self.clock = clock
        self.sent: list[can.Message] = []
        self.sent_at: list[float] = []
        self.received: list[can.Message] = []
        io.bus = self

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)
        self.sent_at.append(self.clock.now() if self.clock is not None else 0.0)
        self.inner.send(msg, timeout)

    def last_sent(self, pred: Callable[[can.Message], bool]) -> float:
        """When the newest frame matching pred was sent (clock time)."""
        return max(t for t, m in zip(self.sent_at, self.sent) if pred(m))

    def recv(self, timeout: float | None = None) -> can.Message | None:
        msg = self.inner.recv(timeout)
        if msg is not None:
            self.received.append(msg)
        return msg

    def __getattr__(self, name):
        return getattr(self.inner, name)


class TwinHost:
    """Bare twins (no plant, no world) behind a python-can virtual channel, in simulated time.

    A third-party master (canopen, odrive-can) connects to `channel`; a pump thread hands each
    frame to the twins at the host's time `t`, and `advance(dt)` runs the twins' periodic timers
    (heartbeats, event timers, watchdogs) one period at a time, so time-based behaviour is
    measured in simulated time while the master's requests are answered at once.
    """

    def __init__(self, joints, period: float = 0.001, q: float = 0.0):
        self.channel = f"drives-test-{os.getpid()}-{next(_channels)}"
        self.bus = can.Bus(interface="virtual", channel=self.channel)
        self.period = period
        self.t = 0.0
        self.q = q
        self.qd = 0.0
        self.motion: Callable[[float], float] | None = None     # q(t), if the joint moves
        self.lock = threading.RLock()
        self.sent: list[tuple[float, can.Message]] = []
        self.twins = [TWINS[j.driver.protocol](j, self._send) for j in joints]
        for tw in self.twins:
            tw.on_period(0.0, q, 0.0)
            tw.power_on(0.0)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._pump, name="twin-host", daemon=True)
        self._thread.start()

    def _send(self, msg: can.Message) -> None:
        msg.timestamp = self.t
        self.sent.append((self.t, msg))
        self.bus.send(msg)

    def _pump(self) -> None:
        while not self._stop.is_set():
            with self.lock:            # taking a frame and handling it is one step (see settle)
                msg = self.bus.recv(0.0)
                if msg is not None:
                    for tw in self.twins:
                        tw.on_frame(msg, self.t)
            if msg is None:
                time.sleep(0.0002)

    def settle(self, timeout: float = 5.0) -> None:
        """Wait until every frame sent to the twins so far has been handled."""
        def done() -> bool:
            with self.lock:
                return self.bus.queue.empty()
        wait_for(done, "the twins to handle their frames", timeout)

    def advance(self, dt: float) -> None:
        """Simulated time passes: the twins' period timers run at every period boundary."""
        self.settle()
        steps = int(round(dt / self.period))
        with self.lock:
            for _ in range(steps):
                self.t = round(self.t + self.period, 9)
                if self.motion is not None:
                    self.q = self.motion(self.t)
                for tw in self.twins:
                    tw.on_period(self.t, self.q, self.qd)

    def sent_ids(self, arb: int, since: float = -1.0) -> list[can.Message]:
        return [m for t, m in self.sent if m.arbitration_id == arb and t > since]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.bus.shutdown()


__all__ = ["CONFIGS", "ROOT", "BusSpy", "TwinHost", "cycles", "host_heartbeats", "robot", "wait_for"]


def decode_fuzzed(d, arb: int, data: bytes, velocity_reported: bool = True) -> None:
    """One fuzzed frame through a driver's decoder: either a ProtocolError naming the frame's id,
    or finite feedback (position, and velocity where the protocol reports one), never another
    exception or an infinite torque or velocity."""
    msg = can.Message(arbitration_id=arb, data=data, is_extended_id=False)
    if not d.owns(msg):
        return
    try:
        d.handle(msg, 1.0)
    except ProtocolError as exc:
        assert f"0x{arb:03X}" in str(exc)     # names the frame id and its bytes
        return
    if d.feedback.frames:
        assert math.isfinite(d.feedback.position)
        assert math.isfinite(d.feedback.velocity) or not velocity_reported
    assert not math.isinf(d.feedback.torque) and not math.isinf(d.feedback.velocity)


@contextlib.contextmanager
def cia402_master(q: float = 0.3):
    """One simulated CiA 402 drive (node 1, the joint at q rad) and a canopen master on its virtual
    channel: (host, the master's RemoteNode, the twin)."""
    host = TwinHost([robot("cia402").joints[0]], q=q)
    net = canopen.Network()
    net.NOTIFIER_CYCLE = 0.02
    net.connect(interface="virtual", channel=host.channel)
    node = canopen.RemoteNode(1, object_dictionary(1, 10000))
    net.add_node(node)
    try:
        yield host, node, host.twins[0]
    finally:
        net.disconnect()
        host.close()
