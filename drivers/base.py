"""The driver interface: SI joint units in and out, feedback freshness, one fault type.

A driver knows frames and units, never control laws. The loop sees drivers only
through this interface; a protocol's bytes live in its own module (and its codec is
shared with the simulated firmware twin in sim_bus.firmware).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, Iterable

import can

from cdr_rt.config import DriverConfig


class ProtocolError(ValueError):
    """A frame that does not decode: names the frame id and its bytes."""

    def __init__(self, msg: str, arbitration_id: int | None = None, data: bytes | None = None):
        where = ""
        if arbitration_id is not None:
            where = f" (frame 0x{arbitration_id:03X} [{len(data or b'')}] {bytes(data or b'').hex(' ')})"
        super().__init__(msg + where)
        self.arbitration_id = arbitration_id
        self.data = bytes(data or b"")


@dataclass(frozen=True)
class DriverFault:
    """A fault a drive reported (or the driver detected), with a readable reason."""

    joint: str
    protocol: str
    node_id: int
    code: int
    reason: str

    def __str__(self) -> str:
        return f"{self.joint} ({self.protocol} node {self.node_id}): {self.reason} [code 0x{self.code:X}]"


@dataclass
class Feedback:
    """Newest decoded state of one joint, in SI joint units."""

    position: float = math.nan      # rad
    velocity: float = math.nan      # rad/s (nan if the protocol does not report it)
    torque: float = math.nan        # N m at the joint (nan if not reported)
    stamp: float = -math.inf        # clock time of the newest position frame
    sample_time: float = -math.inf  # the frame's own timestamp (bus receive time), for differentiation
    frames: int = 0                 # position frames received


class Units:
    """Joint <-> motor conversions: motor = direction * gear * (joint - zero_offset)."""

    def __init__(self, cfg: DriverConfig):
        self.gear = cfg.gear_ratio
        self.sign = cfg.direction
        self.zero = cfg.zero_offset

    def motor_angle(self, q: float) -> float:
        return self.sign * self.gear * (q - self.zero)

    def joint_angle(self, motor: float) -> float:
        return self.sign * motor / self.gear + self.zero

    def motor_velocity(self, qd: float) -> float:
        return self.sign * self.gear * qd

    def joint_velocity(self, motor: float) -> float:
        return self.sign * motor / self.gear

    def motor_torque(self, tau: float) -> float:
        return self.sign * tau / self.gear

    def joint_torque(self, motor: float) -> float:
        return self.sign * motor * self.gear


class Driver:
    """One joint's drive on one bus. Subclasses implement the protocol.

    Cyclic path (never blocks): `pre_read_frames()` (e.g. nothing; SYNC is per bus),
    `handle(msg, now)` for each received frame it owns, `command(tau)` -> frames.
    Bring-up and shutdown are sequences of frames and expected replies driven by
    `drivers.session.Session` outside the control cycle.
    """

    protocol: ClassVar[str] = ""
    # Cycles between the instant a reported position was sampled and the cycle that reads it.
    feedback_delay: ClassVar[int] = 0

    def __init__(self, joint: str, cfg: DriverConfig, period: float):
        self.joint = joint
        self.cfg = cfg
        self.node_id = cfg.node_id
        self.units = Units(cfg)
        self.period = period
        self.feedback = Feedback()
        self.fault: DriverFault | None = None
        self.enabled = False
        self.frames_rejected = 0
        self.out_of_order = 0

    # -- dispatch
    def owns(self, msg: can.Message) -> bool:  # pragma: no cover - abstract
        raise NotImplementedError

    def handle(self, msg: can.Message, now: float) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def supervise(self, now: float) -> None:
        """Time-based checks (heartbeat loss); called once per cycle, never blocks."""

    # -- cyclic
    def command(self, tau: float) -> list[can.Message]:  # pragma: no cover - abstract
        raise NotImplementedError

    def safe_frames(self) -> list[can.Message]:
        """Frames that put the drive in its safe state (torque off / disabled)."""
        raise NotImplementedError  # pragma: no cover

    def frames_per_cycle(self) -> list[int]:
        """Data lengths of the frames one control cycle puts on the bus (both directions)."""
        raise NotImplementedError  # pragma: no cover

    def _fault(self, code: int, reason: str) -> None:
        if self.fault is None:
            self.fault = DriverFault(self.joint, self.protocol, self.node_id, code, reason)

    def clear_fault(self) -> None:
        self.fault = None


def finite_or_error(value: float, what: str, msg: can.Message) -> float:
    if not math.isfinite(value):
        raise ProtocolError(f"{what} decodes to {value}", msg.arbitration_id, msg.data)
    return value


def message(arb_id: int, data: Iterable[int] | bytes = b"") -> can.Message:
    return can.Message(arbitration_id=arb_id, data=bytes(data), is_extended_id=False)
