"""Attach a simulated robot's channel to any python-can bus (virtual, socketcan, ...), so
third-party masters (the canopen library, a vendor tool) talk to the twins."""

from __future__ import annotations

import threading

import can


class BusAttachment:
    """An endpoint on a SimRobot channel that bridges to an external python-can bus."""

    pumps = False      # its reads do not catch the world up (sim_bus.world.SimRobot.defer)

    def __init__(self, robot, channel: str, bus: can.BusABC):
        self.robot = robot
        self.channel = channel
        self.bus = bus
        self.receive_own_messages = False
        self._stop = threading.Event()
        robot.attach(channel, self)
        self._thread = threading.Thread(target=self._pump, name=f"attach-{channel}", daemon=True)
        self._thread.start()

    def _push(self, msg: can.Message) -> None:       # twins -> external bus
        try:
            self.bus.send(can.Message(arbitration_id=msg.arbitration_id, data=msg.data,
                                      is_extended_id=msg.is_extended_id))
        except can.CanError:
            pass

    def _pump(self) -> None:                          # external bus -> twins
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(0.05)
            except can.CanError:
                break
            if msg is not None and not msg.is_error_frame:
                self.robot.deliver(self.channel, msg, self)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self.robot.detach(self.channel, self)
