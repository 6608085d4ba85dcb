"""python-can interface plugin `cdr_sim`: a bus with the simulated robot behind it.

    bus = can.Bus(interface="cdr_sim", channel="paper-2dof")            # attach to a running robot
    bus = can.Bus(interface="cdr_sim", channel="paper-2dof",
                  config="configs/runs/default.yaml", realtime=True)    # or start one from a config

Registered under the `can.interface` entry point group, so the service opens hardware and
simulation the same way.
"""

from __future__ import annotations

import collections
import threading
from typing import Any

import can


class SimBus(can.BusABC):
    def __init__(self, channel: Any = None, can_filters=None, receive_own_messages: bool = False,
                 config: str | None = None, realtime: bool = False, process: bool = False, **kwargs):
        from . import world
        from .proc import SimProcess

        if channel is None:
            raise can.CanInitializationError("cdr_sim needs a channel (the simulated robot's bus channel)")
        self.channel = str(channel)
        self.channel_info = f"cdr_sim channel {self.channel}"
        self.receive_own_messages = receive_own_messages
        self._rx: collections.deque = collections.deque()
        self._cv = threading.Condition()
        self._owned = None
        robot = world.lookup(self.channel) or SimProcess.lookup(self.channel)
        if robot is None:
            if config is None:
                raise can.CanInitializationError(
                    f"no simulated robot on channel {self.channel!r}: start one (cdr-rt run, cdr-sim serve) or pass "
                    f"config=PATH")
            from cdr_rt.config import load_run

            run = load_run(config)
            robot = world.SimRobot(run.robot, run.case, run.loop.period, realtime=realtime).register()
            if realtime:
                robot.start()
            self._owned = robot
        self.robot = robot
        robot.attach(self.channel, self)
        self.rx_dropped = 0
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    def _push(self, msg: can.Message) -> None:
        with self._cv:
            if len(self._rx) >= 100_000:     # a reader that stopped reading: drop oldest, count it
                self._rx.popleft()
                self.rx_dropped += 1
            self._rx.append(msg)
            self._cv.notify()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.robot.deliver(self.channel, msg, self)

    def _recv_internal(self, timeout: float | None):
        with self._cv:
            if not self._rx and timeout != 0 and self.robot.realtime:
                self._cv.wait(timeout)
            if self._rx:
                return self._rx.popleft(), False
        return None, False

    def pending(self) -> int:
        return len(self._rx)

    def shutdown(self) -> None:
        self.robot.detach(self.channel, self)
        if self._owned is not None:
            self._owned.unregister()
        super().shutdown()
