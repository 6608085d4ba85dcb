"""MIT mode (Mini-Cheetah firmware, CubeMars AK-series).

Command (id = motor id, 8 bytes, MSB first): p 16 bit, v 12, kp 12, kd 12, t 12.
Reply (6 bytes, newer CubeMars firmware 8: + temperature, + error code), dispatched on
data[0] = motor id: p 16, v 12, i (torque) 12. For torque control Kp = Kd = 0 and the
feed-forward torque carries the command. Ranges are per motor model, from config.

Drive-side timeout: the firmware's CAN timeout (bgkatz/motorcontrol fsm.c: in motor mode,
after CAN_TIMEOUT control cycles without a command it zeroes Kp, Kd and the torque) is set in
the motor's serial menu and cannot be set over CAN on most units; `mit.firmware_timeout`
documents what the motor is set to (0 = none) so that `cdr-rt check` can warn.

Bring-up tools (outside the cycle): `set_zero` sends the set-zero frame out of motor mode (the
firmware ignores it in motor mode) and waits out the flash write, during which the motor does
not answer; `read_position` asks with a zero command (out of motor mode it moves nothing); `reset_errors`
is the exit-motor-mode frame (leaving motor mode clears a fault whose condition has passed).
"""

from __future__ import annotations

import math

import can

from cdr_rt.config import DriverConfig

from .base import BringupError, Driver, DriveTimeout, Link, ProtocolError, message, position_issues, torque_issue

ENTER = bytes([0xFF] * 7 + [0xFC])
EXIT = bytes([0xFF] * 7 + [0xFD])
ZERO = bytes([0xFF] * 7 + [0xFE])
MAGIC = {ENTER: "enter motor mode", EXIT: "exit motor mode", ZERO: "set zero"}
ZERO_TIMEOUT = 3.0          # [s] for the motor to answer again after a set-zero (flash write ~1-1.5 s)

ERRORS = {0: "no fault", 1: "motor over-temperature", 2: "over-current", 3: "over-voltage", 4: "under-voltage",
          5: "encoder fault", 6: "MOSFET over-temperature", 7: "motor locked"}


def _code(x: float, lo: float, hi: float, span: float, full: int) -> int:
    """float_to_uint with its range's constants at hand (span = hi - lo, full = 2^bits - 1). The
    clamp is min(max(x, lo), hi) written out, which is the same for every x, NaN included (it
    stays NaN, and int() refuses it)."""
    x = lo if lo > x else x
    x = hi if hi < x else x
    return int((x - lo) * full / span)


def float_to_uint(x: float, lo: float, hi: float, bits: int) -> int:
    """The firmware's encoding: truncation of (x - lo) * (2^bits - 1) / (hi - lo); clamped here.
    A NaN raises ValueError (int of NaN): no frame carries one."""
    return _code(x, lo, hi, hi - lo, (1 << bits) - 1)


def uint_to_float(u: float, lo: float, hi: float, bits: int) -> float:
    return u * (hi - lo) / ((1 << bits) - 1) + lo


def code_centre(u: int, lo: float, hi: float, bits: int) -> float:
    """The middle of the interval a truncated code stands for (what the motor measured is anywhere
    in [u, u + 1) steps): decoding at its bottom would leave the loop half a step off on average."""
    return min(uint_to_float(u + 0.5, lo, hi, bits), hi)


class Ranges:
    """A motor model's ranges, with each field's low end and span (hi - lo) worked out once for the
    codec: the numbers float_to_uint and uint_to_float compute from lo and hi on every call."""

    __slots__ = ("p", "v", "t", "kp", "kd", "p_lo", "v_lo", "t_lo", "p_span", "v_span", "t_span", "kp_span",
                 "kd_span")

    def __init__(self, p_max: float, v_max: float, t_max: float, kp_max: float = 500.0, kd_max: float = 5.0):
        self.p, self.v, self.t, self.kp, self.kd = p_max, v_max, t_max, kp_max, kd_max
        self.p_lo, self.v_lo, self.t_lo = -p_max, -v_max, -t_max
        self.p_span, self.v_span, self.t_span = p_max - -p_max, v_max - -v_max, t_max - -t_max
        self.kp_span, self.kd_span = kp_max - 0.0, kd_max - 0.0      # Kp and Kd run from 0


def pack_command(p: float, v: float, kp: float, kd: float, t: float, r: Ranges) -> bytes:
    """Encode a command; the position code is capped at 0xFFFE so no command aliases a magic frame."""
    pu = min(_code(p, r.p_lo, r.p, r.p_span, 0xFFFF), 0xFFFE)
    vu = _code(v, r.v_lo, r.v, r.v_span, 0xFFF)
    kpu = _code(kp, 0.0, r.kp, r.kp_span, 0xFFF)
    kdu = _code(kd, 0.0, r.kd, r.kd_span, 0xFFF)
    tu = _code(t, r.t_lo, r.t, r.t_span, 0xFFF)
    return (pu << 48 | vu << 36 | kpu << 24 | kdu << 12 | tu).to_bytes(8, "big")


def unpack_command(data: bytes, r: Ranges) -> tuple[float, float, float, float, float]:
    if len(data) != 8:
        raise ProtocolError(f"MIT command must be 8 bytes, got {len(data)}")
    d = data
    return ((d[0] << 8 | d[1]) * r.p_span / 0xFFFF + r.p_lo, (d[2] << 4 | d[3] >> 4) * r.v_span / 0xFFF + r.v_lo,
            ((d[3] & 0xF) << 8 | d[4]) * r.kp_span / 0xFFF + 0.0, (d[5] << 4 | d[6] >> 4) * r.kd_span / 0xFFF + 0.0,
            ((d[6] & 0xF) << 8 | d[7]) * r.t_span / 0xFFF + r.t_lo)


def pack_reply(motor_id: int, p: float, v: float, t: float, r: Ranges, temperature: int | None = None,
               error: int | None = None) -> bytes:
    w = ((motor_id & 0xFF) << 40 | _code(p, r.p_lo, r.p, r.p_span, 0xFFFF) << 24
         | _code(v, r.v_lo, r.v, r.v_span, 0xFFF) << 12 | _code(t, r.t_lo, r.t, r.t_span, 0xFFF))
    if error is None:
        return w.to_bytes(6, "big")
    return (w << 16 | ((temperature if temperature is not None else 40) & 0xFF) << 8 | error & 0xFF).to_bytes(8, "big")


def unpack_reply(data: bytes | bytearray, r: Ranges) -> tuple[int, float, float, float, int | None, int | None]:
    """-> (motor id, position, velocity, torque, temperature byte or None, error code or None).

    The firmware truncates each value to its code; each is decoded at its code's centre (code_centre,
    with its min(x, hi) written out as `hi if hi < x else x`, which is the same for every x)."""
    d = data
    n = len(d)
    temp: int | None
    err: int | None
    if n == 8:
        temp, err = d[6], d[7]
    elif n == 6:
        temp = err = None
    else:
        raise ProtocolError(f"MIT reply must be 6 or 8 bytes, got {n}")
    p = ((d[1] << 8 | d[2]) + 0.5) * r.p_span / 0xFFFF + r.p_lo
    v = ((d[3] << 4 | d[4] >> 4) + 0.5) * r.v_span / 0xFFF + r.v_lo
    t = (((d[4] & 0xF) << 8 | d[5]) + 0.5) * r.t_span / 0xFFF + r.t_lo
    return (d[0], r.p if r.p < p else p, r.v if r.v < v else v, r.t if r.t < t else t, temp, err)


class MitDriver(Driver):
    protocol = "mit"
    title = "MIT"
    feedback_delay = 1  # sampled at the SYNC / command that applies the torque, read next cycle
    position_step_name = "16-bit position codes"

    @classmethod
    def limit_issues(cls, cfg: DriverConfig, lim) -> list[tuple[str, str]]:
        m, g = cfg.mit, cfg.gear_ratio
        out = (torque_issue(lim, m.t_max * g, f"T_MAX {m.t_max:g} N m x gear {g:g}")
               + position_issues(cfg, lim, math.degrees(m.p_max / g),
                                 f"+-P_MAX {m.p_max:g} rad / gear {g:g} about zero_offset"))
        vmax = math.degrees(m.v_max / g)
        if lim.velocity_deg_s > vmax * (1 + 1e-9):
            out.append(("limits.velocity_deg_s", f"{lim.velocity_deg_s:g} deg/s is past what the mit velocity can "
                                                 f"encode: V_MAX {m.v_max:g} rad/s / gear {g:g} = {vmax:.6g} deg/s "
                                                 f"at the joint (the velocity limit has a default of 720 deg/s: "
                                                 f"state one)"))
        return out

    def __init__(self, joint: str, cfg: DriverConfig, period: float):
        super().__init__(joint, cfg, period)
        o = cfg.mit
        self.r = Ranges(o.p_max, o.v_max, o.t_max, o.kp_max, o.kd_max)
        self.host_id = o.host_id
        # the cyclic torque command: p = v = Kp = Kd = 0, so only the torque's 12 bits change
        self._command_head = int.from_bytes(pack_command(0.0, 0.0, 0.0, 0.0, 0.0, self.r), "big") & ~0xFFF
        self._raw_last: float | None = None
        self._turns = 0
        self.replies = 0
        self.temperature: int | None = None
        self._replies_at_enable = 0

    def feedback_ids(self) -> frozenset[int]:
        return frozenset({self.host_id})

    def owns(self, msg: can.Message) -> bool:
        return (msg.arbitration_id == self.host_id and not msg.is_extended_id and len(msg.data) in (6, 8)
                and msg.data[0] == self.node_id)

    def handle(self, msg: can.Message, now: float) -> None:
        ts = msg.timestamp
        fb = self.feedback
        if ts and ts < fb.sample_time:
            self.out_of_order += 1      # older than what we have (a gateway reordered): ignore
            return
        try:
            _, p, v, t, temp, err = unpack_reply(msg.data, self.r)
        except ProtocolError as exc:
            self.frames_rejected += 1
            raise ProtocolError(f"{self.joint}: {exc}", msg.arbitration_id, msg.data) from None
        # Unwrap across +-P_MAX: a jump of more than P_MAX between replies is a wrap.
        p_max = self.r.p
        if self._raw_last is not None:
            d = p - self._raw_last
            if d > p_max:
                self._turns -= 1
            elif d < -p_max:
                self._turns += 1
        self._raw_last = p
        motor = p + self._turns * 2 * p_max
        u = self.units
        fb.position = u.joint_angle(motor)
        fb.velocity = u.joint_velocity(v)
        fb.torque = u.joint_torque(t)
        fb.stamp = now
        fb.sample_time = ts or now
        fb.frames += 1
        self.replies += 1
        self.temperature = temp
        if err:
            self._fault(err, f"error byte {err}: {ERRORS.get(err, 'unknown error')}")

    def command(self, tau: float) -> list[can.Message]:
        """pack_command(0, 0, 0, 0, motor torque), its constant fields packed once."""
        r = self.r
        tu = _code(self.units.motor_torque(tau), r.t_lo, r.t, r.t_span, 0xFFF)
        return [message(self.node_id, (self._command_head | tu).to_bytes(8, "big"))]

    def zero_command(self) -> list[can.Message]:
        return [message(self.node_id, pack_command(0.0, 0.0, 0.0, 0.0, 0.0, self.r))]

    def enter(self) -> list[can.Message]:
        return [message(self.node_id, ENTER)]

    def exit(self) -> list[can.Message]:
        return [message(self.node_id, EXIT)]

    def position_resolution(self) -> float:
        return 2 * self.r.p / 65535 / self.cfg.gear_ratio

    def torque_resolution(self) -> float:
        return 2 * self.r.t / 4095 * self.cfg.gear_ratio

    def commanded_torque(self, msg: can.Message) -> float | None:
        if msg.arbitration_id != self.node_id or len(msg.data) != 8 or bytes(msg.data) in MAGIC:
            return None
        _, _, kp, kd, t = unpack_command(bytes(msg.data), self.r)
        if kp or kd:            # position gains on: the torque is not the command alone
            return math.inf
        return self.units.joint_torque(t)

    def frames_per_cycle(self) -> list[int]:
        return [8, 8]  # command out, reply in (8 covers the newer firmware)

    def reset_unwrap(self) -> None:
        self._raw_last = None
        self._turns = 0

    # ---------------------------------------------------------------- lifecycle
    def configure(self, link: Link) -> None:
        n0 = self.replies
        link.send(self.exit())          # a known state; leaving motor mode clears a latched error
        link.wait(lambda: self.replies > n0, f"{self.joint}: MIT motor {self.node_id} reply to exit motor mode")
        self.clear_fault()
        n0 = self.replies
        link.send(self.zero_command())  # a zero command first: the motor replays its last one on enable
        link.wait(lambda: self.replies > n0, f"{self.joint}: MIT motor {self.node_id} reply to a zero command")
        if self.fault:
            raise BringupError(f"{self.joint}: {self.fault.reason}")

    def enable(self) -> list[can.Message]:
        self._replies_at_enable = self.replies
        self.armed = True               # in motor mode the firmware timeout (if any) runs
        return self.enter()

    def enable_done(self) -> bool:
        return self.replies > self._replies_at_enable and self.fault is None   # answered the enter frame

    def disable_steps(self) -> list[list[can.Message]]:
        return [self.zero_command() + self.exit()]

    def state_text(self) -> str:
        return f"{self.replies} replies" + (f", {self.fault.reason}" if self.fault else "")

    # ---------------------------------------------------------------- bring-up tools (outside the cycle)
    def _ask(self, link: Link, what: str, timeout: float | None = None, frames=None) -> None:
        """Send `frames` (default: exit motor mode) and wait for the reply; repeated every 20 ms while waiting."""
        n0 = self.replies
        ticks = [0]
        make = frames or self.exit

        def again() -> None:
            ticks[0] += 1
            if ticks[0] % 20 == 0:
                link.send(make())
        link.send(make())
        link.wait(lambda: self.replies > n0, f"{self.joint}: MIT motor {self.node_id} {what}", repeat=again,
                  timeout=timeout)

    def read_position(self, link: Link) -> float:
        """The joint angle [rad] from the motor's reply to a zero command (out of motor mode it moves nothing,
        and unlike exit-motor-mode it leaves a latched error to be seen)."""
        self._ask(link, "reply to a zero command", frames=self.zero_command)
        return self.feedback.position

    def reset_errors(self, link: Link) -> str:
        """Leave motor mode: the firmware clears a fault whose condition has passed."""
        self.clear_fault()
        self._ask(link, "reply to exit motor mode")
        if self.fault is not None:
            return self.fault.reason
        return "none"

    def set_zero(self, link: Link) -> str:
        """Set the motor's zero at the present position (the firmware keeps it in flash)."""
        self._ask(link, "reply to exit motor mode")          # out of motor mode: set zero is ignored in it
        n0 = self.replies
        link.send([message(self.node_id, ZERO)])
        link.wait(lambda: self.replies > n0, f"{self.joint}: MIT motor {self.node_id} reply to set zero")
        self.reset_unwrap()
        # the flash write: no answer for about a second; then the position reads 0 here
        n1 = self.replies
        self._ask(link, "answer after the set-zero flash write", timeout=ZERO_TIMEOUT)
        self.reset_unwrap()
        self._ask(link, "position after set zero")
        p = self.units.motor_angle(self.feedback.position)
        if self.replies <= n1 or abs(p) > 4 * 2 * self.r.p / 65535:
            raise BringupError(f"{self.joint}: MIT motor {self.node_id} reads {p:.5f} rad after set zero, not 0")
        return "MIT set zero (FF FF FF FF FF FF FF FE, out of motor mode)"

    # ---------------------------------------------------------------- drive-side supervision
    def drive_timeout(self) -> DriveTimeout:
        t = self.cfg.mit.firmware_timeout
        if not t:
            return DriveTimeout(self.joint, self.protocol, None, "none",
                                "MIT firmware timeout not configured (driver.mit.firmware_timeout = 0): a frozen "
                                "master leaves the motor applying its last command; set CAN_TIMEOUT in the motor's "
                                "serial menu and document it here")
        return DriveTimeout(self.joint, self.protocol, t, f"firmware CAN timeout {t:g} s (zero command, motor mode "
                            "kept)", "set in the motor's serial menu; it cannot be read back over CAN", verified=False)
