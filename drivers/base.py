"""The driver interface: SI joint units in and out, feedback freshness, one fault type, a lifecycle.

A driver knows frames and units, never control laws. The loop sees drivers only through
this interface; a protocol's bytes live in its own module (and its codec is shared with the
simulated firmware twin in sim_bus.firmware).

Like python-can's BusABC, `Driver` is an abstract base: a protocol overrides the abstract
methods (dispatch, decode, the cyclic command, the safe state) and the lifecycle hooks
(`configure`, `enable`, `enable_done`, `disable_steps`). `drivers.session.Session` runs the
lifecycle on a clock and names no protocol: it only calls these hooks, and a `Link` gives
each hook its bus and the session's bounded waits.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol

import can

from cdr_rt.config import DriverConfig


class ProtocolError(ValueError):
    """A frame that does not decode: names the frame id and its bytes."""

    def __init__(self, msg: str, arbitration_id: int | None = None, data: bytes | bytearray | None = None):
        where = ""
        if arbitration_id is not None:
            where = f" (frame 0x{arbitration_id:03X} [{len(data or b'')}] {bytes(data or b'').hex(' ')})"
        super().__init__(msg + where)
        self.arbitration_id = arbitration_id
        self.data = bytes(data or b"")


class BringupError(RuntimeError):
    """Bring-up or shutdown could not complete: names the joint and what did not answer."""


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


@dataclass(frozen=True)
class DriveTimeout:
    """What stops a joint's drive on its own when the master dies (frozen, killed, unplugged).

    `seconds` is the worst time from the master's last frame to the drive's safe state, or
    None when nothing on the drive side protects the joint (`reason` says why). `verified`
    is False when the value is the robot file's word for a setting the driver cannot read back.
    """

    joint: str
    protocol: str
    seconds: float | None
    mechanism: str
    reason: str = ""
    verified: bool = True

    @property
    def warning(self) -> str | None:
        """A line for `cdr-rt check`, or None if the joint is protected by a verified timeout."""
        if self.seconds is None:
            return f"joint {self.joint} ({self.protocol}): no drive-side timeout: {self.reason}"
        if not self.verified:
            return (f"joint {self.joint} ({self.protocol}): drive-side timeout {self.seconds:g} s "
                    f"({self.mechanism}) is not verified over CAN: {self.reason}")
        return None


@dataclass(frozen=True)
class HostHeartbeat:
    """A frame the master must send at least every `period` seconds from its control thread,
    so that a frozen control thread stops it (and the drives' consumers time out)."""

    frame: can.Message
    period: float


@dataclass(slots=True)
class Feedback:
    """Newest decoded state of one joint, in SI joint units (slots: written and read every cycle)."""

    position: float = math.nan      # rad
    velocity: float = math.nan      # rad/s (nan if the protocol does not report it)
    torque: float = math.nan        # N m at the joint (nan if not reported)
    # the motor encoder at the joint side (motor angle / gear, through direction and zero_offset)
    # where the drive reports it besides (or as) the position; it differs from the joint's
    # position by the transmission's deflection (a cable's tau / KP); nan if not reported
    motor_position: float = math.nan
    motor_stamp: float = -math.inf  # the motor_position frame's own timestamp (its sample goes with the
    #                                 position's when it is at or after sample_time)
    motor_expected: bool = False    # the drive sends the motor encoder in a frame of its own (CiA 402 TPDO3)
    stamp: float = -math.inf        # clock time of the newest position frame
    sample_time: float = -math.inf  # the frame's own timestamp (bus receive time), for differentiation
    frames: int = 0                 # position frames received


class Units:
    """Joint <-> motor conversions: motor = direction * gear * (joint - zero_offset)."""

    __slots__ = ("gear", "sign", "zero")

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


class Link(Protocol):
    """What a driver's lifecycle hook sees of the session: its bus, and waits on the session's clock."""

    def send(self, frames: Iterable[can.Message]) -> bool: ...

    def sync(self) -> None: ...

    def wait(self, pred: Callable[[], bool], what: str, repeat: Callable[[], None] | None = None,
             timeout: float | None = None) -> None: ...


class Driver(ABC):
    """One joint's drive on one bus. Subclasses implement the protocol.

    Cyclic path (never blocks): `handle(msg, now)` for each received frame it `owns`,
    `supervise(now)` once per cycle, `command(tau)` -> frames (SYNC, where `needs_sync`, is
    per bus). Lifecycle, driven by `drivers.session.Session` outside the control cycle:
    `configure(link)` (bring-up without torque), `enable()` + `enable_done()`, and
    `disable_steps()` (the safe state).
    """

    protocol: ClassVar[str] = ""
    # Cycles between the instant a reported position was sampled and the cycle that reads it.
    feedback_delay: ClassVar[int] = 0
    # Does the bus need a SYNC frame per cycle for this drive to apply its command and reply?
    needs_sync: ClassVar[bool] = False
    # Is the feedback sent on the drive's own timer (not in answer to the host)? Its frames then
    # come at a phase of the drive's choosing, which may sit at the loop's deadline: the read
    # waits (bounded, loop.read_wait) for a sample that is not there yet.
    feedback_on_drive_timer: ClassVar[bool] = False
    # The joint's torque clamp [N m] (robot file `limits.torque`), set by `make_driver`: a drive whose
    # own limit is lower refuses the bring-up rather than clip what the safety stage believes it sends.
    torque_limit: float | None = None
    # The protocol's name in prose ("CiA 402"), for error messages.
    title: ClassVar[str] = ""
    # What one step of `position_resolution` is called, for the bring-up tools' reports.
    position_step_name: ClassVar[str] = "steps"
    # Does the drive have an SDO server (CiA 301) that `sdo` reads and writes at bring-up?
    sdo_server: ClassVar[bool] = False
    # Keys of the driver's config block (`driver.<protocol>`) that every drive of this protocol on one
    # bus must give the same value: settings of a frame they all share (the SYNC, the master's heartbeat).
    bus_shared_options: ClassVar[tuple[str, ...]] = ()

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
        self.armed = False          # the drive expects a command every cycle from now on (see keepalive)

    # -- configuration (the robot file's `driver` block, checked where it is loaded)
    @classmethod  # noqa: B027 - an optional hook
    def check_config(cls, cfg: DriverConfig, err: Callable[[str, str], None]) -> None:
        """Report (key under `driver`, message) through `err` for what this protocol refuses in a
        joint's driver block (node id range, options that only make sense together)."""

    @classmethod
    def limit_issues(cls, cfg: DriverConfig, lim: Any) -> list[tuple[str, str]]:
        """(key, message) for each joint limit (a cdr_rt.config.JointLimits) past what the protocol
        can encode or the drive can give, through the gear: a limit past them would saturate in the
        command encoder where the safety stage believes it has room."""
        return []

    # -- dispatch
    @abstractmethod
    def owns(self, msg: can.Message) -> bool:
        """Is this frame one this driver decodes (cheap; called for every received frame)?"""

    @abstractmethod
    def handle(self, msg: can.Message, now: float) -> None:
        """Decode a frame it owns; raises ProtocolError naming the frame id and bytes."""

    def supervise(self, now: float) -> None:  # noqa: B027 - an optional hook
        """Time-based checks (heartbeat loss); called once per cycle, never blocks."""

    @abstractmethod
    def feedback_ids(self) -> frozenset[int]:
        """Arbitration ids of the cyclic feedback frame(s) that carry this joint's position."""

    # -- cyclic
    @abstractmethod
    def command(self, tau: float) -> list[can.Message]:
        """The frames of one cycle's torque command [N m at the joint]."""

    @abstractmethod
    def frames_per_cycle(self) -> list[int]:
        """Data lengths of the frames one control cycle puts on the bus (both directions)."""

    @abstractmethod
    def position_resolution(self) -> float:
        """Position step at the joint [rad] that the protocol can carry (0: finer than any encoder)."""

    @abstractmethod
    def torque_resolution(self) -> float:
        """Torque step at the joint [N m] that the protocol can carry (0: float)."""

    def commanded_torque(self, msg: can.Message) -> float | None:
        """The joint torque [N m] a torque command frame of this driver carries (`msg` as `command`
        sends it), or None where `msg` is not one; inf where the frame commands more than a torque
        (position gains on). For an observer of the bus that checks what reaches the drives."""
        return None

    def encoder_note(self, link: Link, zeroed: bool) -> str:
        """Bring-up tools: what a zero at the present pose (`zeroed`: the drive's own, else an offset)
        means for an encoder the drive reports besides the joint's position; "" where it has one."""
        return ""

    # -- lifecycle (ros2_control's on_configure / on_activate / on_deactivate)
    def configure(self, link: Link) -> None:  # noqa: B027 - an optional hook
        """Bring the drive to 'ready, no torque' (brakes engaged), with its drive-side timeout set."""

    @abstractmethod
    def enable(self) -> list[can.Message]:
        """Frames that switch torque on (sent for every drive of a bus in the same cycle)."""

    @abstractmethod
    def enable_done(self) -> bool:
        """Has the drive confirmed the enable (and reports no fault)?"""

    @abstractmethod
    def disable_steps(self) -> list[list[can.Message]]:
        """The safe state as steps; the bus sends a SYNC after each step (where it needs one)."""

    def keepalive(self) -> list[can.Message]:
        """What the drive must keep receiving while the session waits on something else (its own
        watchdog must not expire while another drive comes up): a zero command once armed."""
        return self.command(0.0) if self.armed else []

    def sdo(self, link: Link, index: int, sub: int, value: int | None = None, size: int = 4) -> int | None:
        """An SDO read (value None) or write, answered on the link (drives with `sdo_server`)."""
        raise BringupError(f"{self.joint}: a {self.protocol} drive has no SDO server")

    def state_text(self) -> str:
        """The drive's state in a few words, for bring-up errors."""
        return "?"

    # -- drive-side supervision (what stops the drive when the master dies)
    @abstractmethod
    def drive_timeout(self) -> DriveTimeout:
        """The drive-side timeout that protects this joint, as configured (see DriveTimeout)."""

    def host_heartbeat(self) -> HostHeartbeat | None:
        """A heartbeat the drive expects from the master (CiA 402 heartbeat consumer), if configured."""
        return None

    def sync_counter(self) -> int:
        """The SYNC counter overflow the drive expects (CiA 301 0x1019; 0 = the empty SYNC).
        Asked only of drives that `needs_sync`."""
        return 0

    # -- faults
    def _fault(self, code: int, reason: str) -> None:
        if self.fault is None:
            self.fault = DriverFault(self.joint, self.protocol, self.node_id, code, reason)

    def clear_fault(self) -> None:
        self.fault = None


def message(arb_id: int, data: Iterable[int] | bytes = b"") -> can.Message:
    """A standard-id data frame. Always a new Message: a CAN log keeps each frame it is handed
    (drivers.bus_io.BusIO.taps) while the next cycle's is built. Every command frame is built here,
    so the constructor gets its cheapest call: the arguments by position (python-can's order:
    timestamp, arbitration_id, is_extended_id, is_remote_frame, is_error_frame, channel, dlc, data;
    tests/drivers/test_codec_reference.py holds it to the keyword form), the data as the bytearray
    the Message keeps (anything else it converts)."""
    return can.Message(0.0, arb_id, False, False, False, None, None, bytearray(data))


def torque_issue(lim: Any, most: float, why: str) -> list[tuple[str, str]]:
    """`limits.torque` past `most` [N m at the joint] (`why` says where that comes from)."""
    if lim.torque > most * (1 + 1e-9):
        return [("limits.torque", f"{lim.torque:g} N m is more than this joint's drive can give: {why} = "
                                  f"{most:g} N m at the joint")]
    return []


def position_issues(cfg: DriverConfig, lim: Any, span_deg: float, why: str) -> list[tuple[str, str]]:
    """Position limits outside +-`span_deg` about the joint's zero_offset, which the protocol's
    position can encode (`why` says where the span comes from); a continuous joint cannot be."""
    zero = math.degrees(cfg.zero_offset)
    lo, hi = zero - span_deg, zero + span_deg
    if lim.continuous:
        return [("limits.continuous", f"the {cfg.protocol} position cannot encode a continuous joint: {why} "
                                      f"is [{lo:g}, {hi:g}] deg at the joint")]
    out = []
    for key, value in (("position_min_deg", lim.position_min_deg), ("position_max_deg", lim.position_max_deg)):
        if value is not None and not lo <= value <= hi:
            out.append((f"limits.{key}", f"{value:g} deg is past what the {cfg.protocol} position can encode: "
                                         f"{why} is [{lo:.6g}, {hi:.6g}] deg at the joint"))
    return out
