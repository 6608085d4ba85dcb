"""Common parts of the simulated drives: units, the torque they put on the plant, fault hooks.

A twin declares what the fault injector (sim_bus.faults) needs to know of its protocol: which
frames carry its feedback, a payload that decodes to a non-finite or out-of-range value, one
position step, so the injector names no protocol.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable

import can

from drivers.base import Units


class Twin(ABC):
    """A simulated drive on one bus. The world calls on_frame for every frame on its bus (at the
    frame's time) and on_period at every control-period boundary with the joint's measured
    position and velocity; the twin's timers (heartbeats, cyclic frames, watchdogs) run there."""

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
    @abstractmethod
    def torque_enabled(self) -> bool:
        """True while the drive produces torque (its holding brake, if any, is released)."""

    def joint_torque(self) -> float:
        return self.units.joint_torque(self.torque_motor)

    def last_command_rx(self) -> float | None:
        """When the drive last heard a frame that feeds its own command timeout (None: it has none,
        or heard none yet). A bus carries other frames too (SYNC from another thread, other nodes'
        commands); the timeout runs from this one."""
        return None

    def motor_angle(self) -> float:
        return self.units.motor_angle(self.q)

    def motor_velocity(self) -> float:
        return self.units.motor_velocity(self.qd)

    @abstractmethod
    def on_frame(self, msg: can.Message, t: float) -> None:
        """A frame on the twin's bus at time t (every frame, its own excepted)."""

    def passive(self, msg: can.Message) -> bool:
        """Would on_frame(msg) now leave the plant alone: neither read the encoder nor change the
        torque? (Then the world need not integrate up to the frame's instant.) False unless a
        protocol knows better."""
        return False

    def on_period(self, t: float, q: float, qd: float) -> None:
        self.q, self.qd = q, qd

    def power_on(self, t: float) -> None:  # noqa: B027 - an optional hook
        """Boot: announce on the bus the way the real drive does."""

    def reboot(self, t: float) -> None:
        """A drive that resets mid-run (brown-out, its own watchdog): state lost, torque off."""
        self.torque_motor = 0.0
        self.power_on(t)

    @abstractmethod
    def inject_fault(self, t: float) -> None:
        """The drive detects a fault of its own (over-current, ...) and reacts as the firmware does."""

    # ------------------------------------------------------------ what fault injection needs to know
    @abstractmethod
    def feedback_ids(self) -> frozenset[int]:
        """Arbitration ids of the frames that carry this drive's position feedback."""

    def is_feedback(self, msg: can.Message) -> bool:
        """Is `msg` this drive's feedback (ids can be shared: MIT replies carry the motor in data[0])?"""
        return msg.arbitration_id in self.feedback_ids()

    @abstractmethod
    def garbage_payload(self, data: bytes) -> bytes:
        """`data` (a feedback payload) altered to decode to a non-finite or far out-of-range position."""

    @abstractmethod
    def position_step(self) -> float:
        """One step of the position the drive reports, at the joint [rad]."""

    def wrap_encoder(self) -> bool:
        """Move the reported position close to where the protocol wraps it; False if it never wraps."""
        return False
