"""python-can interface plugin `cdr_sim`: a bus with the simulated robot behind it.

    bus = can.Bus(interface="cdr_sim", channel="paper-2dof")            # attach to a running robot
    bus = can.Bus(interface="cdr_sim", channel="paper-2dof",
                  config="configs/runs/default.yaml", realtime=True)    # or start one from a config

Registered under the `can.interface` entry point group, so the service opens hardware and
simulation the same way. `send_periodic` is native: the frames go out on the simulated robot's
clock at exact instants, whatever the calling thread does (as SocketCAN's broadcast manager
does in the kernel), with python-can's whole cyclic task contract (sim_bus.periodic:
modify_data, stop and start, duration, a message edited in place, a modifier callback). On a
lockstep robot a blocking `recv(timeout)` waits in simulated time: the world runs until a frame
arrives or the timeout passes, as it would on the wall clock.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from collections.abc import Callable
from typing import Any, cast

import can

from cdr_rt.config import load_run

from . import world
from .periodic import ProcessPeriodicTask, SimPeriodicTask
from .proc import SimProcess

# A blocking recv(None) on a lockstep robot waits at most this long in simulated time.
LOCKSTEP_FOREVER = 10.0


class SimBus(can.BusABC):
    pumps = True       # its reads catch the world up (sim_bus.world.SimRobot.defer)

    def __init__(self, channel: Any = None, can_filters=None, receive_own_messages: bool = False,
                 config: str | None = None, realtime: bool = False, **kwargs):
        if channel is None:
            raise can.CanInitializationError("cdr_sim needs a channel (the simulated robot's bus channel)")
        kwargs.pop("process", None)          # chosen by whoever starts the robot (cdr_rt.service.launch)
        self.channel = str(channel)
        self.channel_info = f"cdr_sim channel {self.channel}"
        self.receive_own_messages = receive_own_messages
        self._rx: collections.deque = collections.deque()
        self._cv = threading.Condition()
        self._waiting = 0                # readers in a wait on _cv (a push notifies only then)
        self._owned = None
        robot = world.lookup(self.channel) or SimProcess.lookup(self.channel)
        if robot is None:
            if config is None:
                raise can.CanInitializationError(
                    f"no simulated robot on channel {self.channel!r}: start one (cdr-rt run, cdr-sim serve) or pass "
                    f"config=PATH")

            run = load_run(config)
            robot = world.SimRobot(run.robot, run.case, run.loop.period, realtime=realtime).register()
            if realtime:
                robot.start()
            self._owned = robot
        self.robot = robot
        robot.attach(self.channel, self)
        self.rx_dropped = 0
        self.send_error: Exception | None = None     # fault injection sets it (sim_bus.faults)
        # fault injection: what stands between a send and the bus, (msg, timeout, send) -> None
        self.tx_hook: Callable[[can.Message, float | None, Callable[[can.Message, float | None], None]], None] | None \
            = None
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    def _push(self, msg: can.Message) -> None:
        # No lock on the way in (a deque's ends are thread-safe), and a notify only with a reader
        # waiting: a reader counts itself in _waiting before it looks at the queue, so a frame
        # appended after its look finds it counted.
        rx = self._rx
        if len(rx) >= 100_000:               # a reader that stopped reading: drop oldest, count it
            rx.popleft()
            self.rx_dropped += 1
        rx.append(msg)
        if self._waiting:
            with self._cv:
                self._cv.notify()

    def _wait(self, timeout: float | None) -> None:
        with self._cv:
            self._waiting += 1
            try:
                if not self._rx:
                    self._cv.wait(timeout)
            finally:
                self._waiting -= 1

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.tx_hook is not None:
            self.tx_hook(msg, timeout, self._send_now)
        else:
            self._send_now(msg, timeout)

    def _send_now(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.send_error is not None:     # fault injection: an interface gone bus-off / down
            raise self.send_error
        self.robot.deliver(self.channel, msg, self)

    def send_many(self, msgs: list[can.Message]) -> None:
        """One cycle's frames at once (drivers.bus_io.BusIO.send): to a robot in another process
        they cross the pipe as one write, not one per frame (each write wakes the other process)."""
        many = getattr(self.robot, "deliver_many", None)
        if many is None or self.tx_hook is not None:     # in this process, or a send behind fault injection
            for msg in msgs:
                self.send(msg)
            return
        if self.send_error is not None:
            raise self.send_error
        many(self.channel, msgs, self)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """python-can's recv() re-waits for what is left of the timeout on the wall clock after an
        empty wait; in lockstep the timeout is simulated time, spent by one _recv_internal call,
        and a re-wait would advance the plant by a wall-clock-dependent amount (lockstep runs then
        differed from one run to the next)."""
        if self.robot.realtime:
            return super().recv(timeout)
        if timeout == 0:                      # the cycle's drain: no wait
            return self._pop()
        return self._recv_internal(timeout)[0]

    def _pop(self) -> can.Message | None:
        """The first frame waiting that the filters pass (lockstep: applied on receipt)."""
        rx = self._rx
        while rx:
            msg = rx.popleft()
            if self._matches_filters(msg):
                return msg
        return None

    def _recv_internal(self, timeout: float | None):
        rx = self._rx
        robot = self.robot
        if not robot.realtime:
            # lockstep: the filters are applied here and the timeout is simulated time, so a frame the
            # filters drop cannot make python-can's recv() re-wait for a wall-clock remainder (that made
            # lockstep runs differ in the plant's integration steps from one run to the next)
            lockstep = cast(world.SimRobot, robot)          # a SimProcess runs in real time
            deadline = lockstep.t + (LOCKSTEP_FOREVER if timeout is None else timeout)
            while True:
                msg = self._pop()
                if msg is not None:
                    return msg, True
                if timeout == 0 or lockstep.t >= deadline - 1e-12:
                    return None, True
                before = lockstep.t
                lockstep.advance_until(deadline, lambda: bool(rx))
                if not rx and lockstep.t <= before:   # the world cannot go further (rounding at the limit)
                    return None, True
        if rx:
            return rx.popleft(), False
        if isinstance(robot, world.SimRobot):
            # real time, in this process: the reader drives the world forward while it waits, so a
            # frame due now is here now, whoever the scheduler favours
            end = None if timeout is None else time.monotonic() + timeout
            while True:
                robot.pump()
                if rx:
                    break
                left = math.inf if end is None else end - time.monotonic()
                if left <= 0:
                    break
                nxt = robot.host_time(robot.next_event_time()) - time.monotonic()
                self._wait(max(min(left, nxt, 0.05), 0.0))
        elif timeout != 0:
            self._wait(timeout)
        if rx:
            return rx.popleft(), False
        return None, False

    def _send_periodic_internal(self, msgs, period: float, duration: float | None = None, autostart: bool = True,
                                modifier_callback=None):
        """python-can's cyclic task contract (sim_bus.periodic) on the simulated robot's clock."""
        if isinstance(self.robot, SimProcess):
            if modifier_callback is not None or duration is not None:
                # frames edited at each instant, or a limited duration: python-can's thread (the
                # robot's process sees the frames only when its task starts)
                return super()._send_periodic_internal(msgs, period, duration, autostart, modifier_callback)
            return ProcessPeriodicTask(self, msgs, period, autostart)
        return SimPeriodicTask(self, msgs, period, duration, autostart, modifier_callback)

    @property
    def simulator(self) -> Any:
        """The simulated robot behind the channel (cdr_rt.rt.loop keeps its work in this process,
        `pumped_s`, apart from the host's)."""
        return self.robot

    def pending(self) -> int:
        return len(self._rx)

    def shutdown(self) -> None:
        self.robot.detach(self.channel, self)
        if self._owned is not None:
            self._owned.unregister()
        super().shutdown()
