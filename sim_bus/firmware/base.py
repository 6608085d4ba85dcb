"""Common parts of the simulated drives: units, the torque they put on the plant, fault hooks."""

from __future__ import annotations

from typing import Callable

import can

from drivers.base import Units


class Twin:
    """A simulated drive on one bus. The world calls on_frame for every frame on its bus and
    on_period at every period boundary with the joint's measured position and velocity."""

    protocol = ""

    def __init__(self, joint, send: Callable[[can.Message], None]):
        self.joint = joint
        self.cfg = joint.driver
        self.node_id = joint.driver.node_id
        self.units = Units(joint.driver)
        self._send = send
        self.torque_motor = 0.0      # torque the drive applies, motor side [N m]
        self.q = 0.0                 # measured joint position [rad]
        self.qd = 0.0                # joint velocity [rad/s]
        self.silent = False          # fault injection: stops transmitting (still listens)
        self.deaf = False            # fault injection: stops listening too
        self.last_rx = 0.0
        self.frames_in = 0
        self.frames_out = 0

    def send(self, msg: can.Message) -> None:
        if not self.silent:
            self.frames_out += 1
            self._send(msg)

    @property
    def torque_enabled(self) -> bool:
        """True while the drive produces torque (its holding brake, if any, is released)."""
        raise NotImplementedError  # pragma: no cover

    def joint_torque(self) -> float:
        return self.units.joint_torque(self.torque_motor)

    def motor_angle(self) -> float:
        return self.units.motor_angle(self.q)

    def motor_velocity(self) -> float:
        return self.units.motor_velocity(self.qd)

    def on_frame(self, msg: can.Message, t: float) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def on_period(self, t: float, q: float, qd: float) -> None:
        self.q, self.qd = q, qd

    def power_on(self, t: float) -> None:
        """Boot: announce on the bus the way the real drive does."""

    def inject_fault(self, t: float) -> None:  # pragma: no cover - abstract
        raise NotImplementedError
