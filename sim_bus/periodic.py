"""python-can's cyclic task contract on the simulated robot's clock (the `cdr_sim` bus's native
`send_periodic`).

A user of python-can expects of `bus.send_periodic(...)` what its thread-based task does
(`can.broadcastmanager.ThreadBasedCyclicSendTask`): `modify_data` replaces the frames without
moving their instants, `stop` and `start` stop and restart the task (a restart begins at once,
with the first frame), `duration` ends it, a `modifier_callback` edits each frame before it goes
out, and a message the caller edits in place is the one sent next (the task sends the caller's
own objects: canopen's `PeriodicMessageTask.update` relies on it or on `modify_data`). Here the
frames go out at exact instants of the simulated robot's clock, as SocketCAN's broadcast manager
sends them on a kernel timer, whatever the calling thread does.

`SimPeriodicTask` runs in the robot's world (this process); `ProcessPeriodicTask` wraps a task
run by a robot in its own process (`sim_bus.proc`), where the frames are copied across the pipe
when the task starts and each frame is echoed back as it goes out: there `modify_data` sends the
new frames across (their instants kept), and an in-place edit is not seen (call `modify_data`, as
canopen's `PeriodicMessageTask.update` does when the bytes differ).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, cast

import can
from can.broadcastmanager import (
    LimitedDurationCyclicSendTaskABC,
    ModifiableCyclicTaskABC,
    RestartableCyclicTaskABC,
)

if TYPE_CHECKING:
    from .bus import SimBus
    from .world import PeriodicFrames, SimRobot

Messages = can.Message | Sequence[can.Message]


class SimPeriodicTask(LimitedDurationCyclicSendTaskABC, ModifiableCyclicTaskABC, RestartableCyclicTaskABC):
    """python-can's cyclic task (modifiable, restartable, limited in duration) whose frames the
    simulated world sends at exact instants of its clock."""

    def __init__(self, bus: SimBus, messages: Messages, period: float, duration: float | None = None,
                 autostart: bool = True, modifier_callback: Callable[[can.Message], None] | None = None):
        super().__init__(messages, period, duration)
        if period <= 0.0:
            raise ValueError(f"a cyclic task needs a period above 0, got {period!r} s")
        self.bus = bus
        self.modifier_callback = modifier_callback
        # observers of each frame as it goes on the bus, stamped with its instant (the CAN log: a
        # frame the world sends for this task never passes the sender's own taps)
        self.on_sent: list[Callable[[can.Message], None]] = []
        self._frames: PeriodicFrames | None = None
        if autostart:
            self.start()

    @property
    def stopped(self) -> bool:
        return self._frames is None or self._frames.stopped

    @property
    def start_time(self) -> float | None:
        """The first frame's instant on the host's clock (time.monotonic, or lockstep time)."""
        if self._frames is None:
            return None
        return self._robot.host_time(self._frames.start_time)

    @property
    def _robot(self) -> SimRobot:
        return cast("SimRobot", self.bus.robot)      # in this process (a SimProcess: ProcessPeriodicTask)

    def _next(self, n: int) -> can.Message:
        msg = self.messages[n % len(self.messages)]     # the caller's own object: edits in place are sent
        if self.modifier_callback is not None:
            self.modifier_callback(msg)
        return msg

    def _sent(self, msg: can.Message) -> None:
        for fn in self.on_sent:
            fn(msg)

    def start(self) -> None:
        """Start, or restart a stopped task: its first frame now, the rest every period after it."""
        if not self.stopped:
            return
        robot = self._robot
        frames = robot.send_periodic(self.bus.channel, list(self.messages), self.period, self.bus,
                                     self.duration, source=self._next)
        frames.on_sent = self._sent
        self._frames = frames
        self.end_time = None if self.duration is None else robot.host_time(frames.start_time) + self.duration

    def stop(self) -> None:
        if self._frames is not None:
            self._frames.stop()


class ProcessPeriodicTask(LimitedDurationCyclicSendTaskABC, ModifiableCyclicTaskABC, RestartableCyclicTaskABC):
    """The same contract for a robot in its own process (sim_bus.proc.SimProcess): the child sends
    the frames on its clock and echoes each one back (the parent's other endpoints and `on_sent`,
    the CAN log, see it); `modify_data` sends the new frames, their instants kept. An in-place edit
    is not seen across the pipe (see the module's docstring)."""

    def __init__(self, bus: SimBus, messages: Messages, period: float, autostart: bool = True):
        super().__init__(messages, period, None)
        self.bus = bus
        self.on_sent: list[Callable[[can.Message], None]] = []
        self._task: Any = None
        if autostart:
            self.start()

    @property
    def stopped(self) -> bool:
        return self._task is None

    @property
    def start_time(self) -> float | None:
        return None if self._task is None else self._task.start_time

    def _sent(self, msg: can.Message) -> None:
        for fn in self.on_sent:
            fn(msg)

    def start(self) -> None:
        if self._task is None:
            self._task = self.bus.robot.send_periodic(self.bus.channel, list(self.messages), self.period, self.bus)
            self._task.on_sent = self._sent

    def stop(self) -> None:
        if self._task is not None:
            self._task.stop()
            self._task = None

    def modify_data(self, messages: Messages) -> None:
        super().modify_data(messages)
        if self._task is not None:
            self._task.modify(list(self.messages))


__all__ = ["ProcessPeriodicTask", "SimPeriodicTask"]
