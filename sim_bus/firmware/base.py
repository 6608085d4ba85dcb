"""Common parts of the simulated drives: units, the torque they put on the plant, fault hooks.

A twin declares what the fault injectors (sim_bus.faults) need to know of its protocol: which
frames carry its feedback, a payload that decodes to a non-finite or out-of-range value, one
position step, how its command timeout acts, so the injectors name no protocol. They act through
the hooks here (TwinHook around every frame and period, `tx_queue` on what the drive transmits,
`torque_limit` on what its current loop delivers), never by patching a twin.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable

import can

from drivers.base import Units


class TwinHook:
    """Something around a twin's frames and periods (a fault injector, a watch): `before_*` in the
    reverse order of installation (the newest is outermost), `after_*` in it."""

    def before_period(self, twin: Twin, t: float, q: float, qd: float) -> tuple[float, float]:
        """The encoder the drive reads this period (a fault may alter it)."""
        return q, qd

    def after_period(self, twin: Twin, t: float) -> None:
        """After the drive's own period (its timers)."""

    def before_frame(self, twin: Twin, msg: can.Message, t: float) -> None:
        """Before the drive takes a frame."""

    def after_frame(self, twin: Twin, msg: can.Message, t: float) -> None:
        """After it took it."""


class Twin(ABC):
    """A simulated drive on one bus. The world calls on_frame for every frame on its bus (at the
    frame's time) and on_period at every control-period boundary with the joint's measured
    position and velocity; the twin's timers (heartbeats, cyclic frames, watchdogs) run there.

    Two sensors are behind a drive: the joint encoder (`q`, `qd`: the plant's sensor model,
    `plant.sensor`, after the cable) and the motor (`phi`, `phid`: the motor's angle and velocity
    before the cable, at the joint side, i.e. motor shaft / gear, as the plant's state carries
    them; a drive quantises it with its own encoder). The world gives both at every instant a
    drive looks (`sample`). A twin with no plant behind it (bare, in a test) sees a rigid
    transmission: its motor follows the joint it is given."""

    protocol = ""
    # a firmware whose command timeout zeroes the torque and keeps its motor mode (MIT): its safe
    # state is that timeout having fired, and only a command with torque in it leaves it
    timeout_keeps_mode = False

    def __init__(self, joint, send: Callable[[can.Message], None]):
        self.joint = joint
        self.cfg = joint.driver
        self.node_id = joint.driver.node_id
        self.units = Units(joint.driver)
        self._send = send
        self.torque_limit: float | None = None   # fault injection: a current loop in its limit [N m, motor side]
        self.torque_motor = 0.0      # torque the drive applies, motor side [N m]
        self.q = 0.0                 # measured joint position [rad]
        self.qd = 0.0                # joint velocity [rad/s]
        self.phi = 0.0               # motor angle at the joint side (motor shaft / gear) [rad], true
        self.phid = 0.0              # its velocity [rad/s]
        self.compliant = False       # True once a world gives the motor's own angle (sample)
        self.silent = False          # fault injection: stops transmitting (still listens)
        self.deaf = False            # fault injection: stops listening too
        self.last_rx = 0.0
        self.frames_in = 0
        self.frames_out = 0
        self.hooks: list[TwinHook] = []
        # fault injection: a transmit queue in front of the bus, (msg, transmit) -> None
        self.tx_queue: Callable[[can.Message, Callable[[can.Message], None]], None] | None = None

    @property
    def torque_motor(self) -> float:
        return self._torque_motor

    @torque_motor.setter
    def torque_motor(self, value: float) -> None:
        lim = self.torque_limit
        self._torque_motor = value if lim is None else max(-lim, min(lim, value))

    def send(self, msg: can.Message) -> None:
        if self.tx_queue is not None:
            self.tx_queue(msg, self._put_on_bus)
        else:
            self._put_on_bus(msg)

    def _put_on_bus(self, msg: can.Message) -> None:
        if not self.silent:
            self.frames_out += 1
            self._send(msg)

    def timeout_fired(self) -> bool:
        """Has the drive's own command timeout zeroed its command (timeout_keeps_mode firmwares)?"""
        return False

    def state_parts(self) -> list[str]:
        """The drive's state in words, beyond its torque being on or off (a watch line)."""
        return []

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

    def sample(self, q: float, qd: float, phi: float, phid: float) -> None:
        """The sensors at the present instant: joint encoder (q, qd) and motor (phi, phid), joint side."""
        self.q, self.qd, self.phi, self.phid = q, qd, phi, phid
        self.compliant = True

    def motor_angle(self) -> float:
        """The joint encoder's reading at the motor side (gear x q): what a twin reports whose
        protocol carries one position (MIT, ODrive)."""
        return self.units.motor_angle(self.q)

    def motor_velocity(self) -> float:
        return self.units.motor_velocity(self.qd)

    def motor_shaft_angle(self) -> float:
        """The motor's own angle before the cable [rad, motor side], what a motor encoder sees."""
        return self.units.motor_angle(self.phi)

    def motor_shaft_velocity(self) -> float:
        return self.units.motor_velocity(self.phid)

    def on_frame(self, msg: can.Message, t: float) -> None:
        """A frame on the twin's bus at time t (every frame, its own excepted), through the hooks."""
        hooks = self.hooks
        if not hooks:
            self.receive(msg, t)
            return
        for h in reversed(hooks):
            h.before_frame(self, msg, t)
        self.receive(msg, t)
        for h in hooks:
            h.after_frame(self, msg, t)

    @abstractmethod
    def receive(self, msg: can.Message, t: float) -> None:
        """The protocol's handling of a frame (on_frame, after the hooks)."""

    def passive(self, msg: can.Message) -> bool:
        """Would on_frame(msg) now leave the plant alone: neither read the encoder nor change the
        torque? (Then the world need not integrate up to the frame's instant.) False unless a
        protocol knows better."""
        return False

    def on_period(self, t: float, q: float, qd: float) -> None:
        """A control-period boundary with the joint's measured position and velocity, through the hooks."""
        hooks = self.hooks
        if not hooks:
            self.tick(t, q, qd)
            return
        for h in reversed(hooks):
            q, qd = h.before_period(self, t, q, qd)
        self.tick(t, q, qd)
        for h in hooks:
            h.after_period(self, t)

    def tick(self, t: float, q: float, qd: float) -> None:
        """The protocol's timers at a period boundary (on_period, after the hooks)."""
        self.q, self.qd = q, qd
        if not self.compliant:       # no plant behind the twin: a rigid transmission
            self.phi, self.phid = q, qd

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
