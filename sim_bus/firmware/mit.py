"""A simulated MIT-mode motor (Mini-Cheetah firmware / CubeMars AK-series in MIT mode).

Magic frames enter/exit motor mode and set zero; every received frame is answered with
the state, quantised and truncated as the firmware does, position wrapped at +-P_MAX.
On entering motor mode the motor replays the last command it received (as real units
do): that is why the driver sends a zero command first.

The firmware's CAN timeout (bgkatz/motorcontrol fsm.c, MOTOR_MODE): when no command (magic
frames do not count) has arrived for CAN_TIMEOUT control cycles, the commands are zeroed
(Kp = Kd = torque = 0) and the motor stays in motor mode; the next command applies again.
Here the timeout is `mit.firmware_timeout` seconds of simulated time (0 = none, as shipped
on some units), checked at every period boundary.

Set zero (`FF..FE`): the firmware answers the frame with the state it had (bgkatz/motorcontrol
packs the reply before it looks at the command), and takes the zero only out of motor mode
(fsm.c update_fsm: ZERO_CMD is a MENU_MODE input; in MOTOR_MODE it does nothing). It then writes
the zero to flash and does not answer for a while (can_protocols.md: ~1-1.5 s on CubeMars units;
`ZERO_STALL` here); frames in that time are lost.
"""

from __future__ import annotations

import can

from drivers import mit as protocol
from drivers.base import message

from .base import Twin

ZERO_COMMAND = (0.0, 0.0, 0.0, 0.0, 0.0)
ZERO_STALL = 1.0           # [s] without answers after a set-zero (the flash write)


class MitTwin(Twin):
    protocol = "mit"
    timeout_keeps_mode = True      # its CAN timeout zeroes the command; the motor mode stays

    @property
    def torque_enabled(self) -> bool:
        return self.motor_mode

    def __init__(self, joint, send, eight_byte_reply: bool = True):
        super().__init__(joint, send)
        o = self.cfg.mit
        self.r = protocol.Ranges(o.p_max, o.v_max, o.t_max, o.kp_max, o.kd_max)
        self.host_id = o.host_id
        self.motor_mode = False
        self.zero = 0.0
        self.last_cmd = ZERO_COMMAND
        self.error = 0
        self.timeout = o.firmware_timeout        # the firmware option that ships disabled on some units
        self._last_cmd_t = 0.0
        self.timed_out = False
        self.eight_byte = eight_byte_reply
        self.error_latched = False     # fault injection: an error that does not clear
        self.busy_until = -1.0         # writing a new zero to flash: deaf until then

    def timeout_fired(self) -> bool:
        return self.timed_out

    def state_parts(self) -> list[str]:
        return ["motor mode" if self.motor_mode else "not in motor mode"] + (
            ["firmware timeout: command zeroed"] if self.timed_out else [])

    def inject_fault(self, t: float, code: int = 2) -> None:
        self.error = code
        self.motor_mode = False
        self.torque_motor = 0.0

    def position(self) -> float:
        """Motor position relative to the zero, wrapped into [-P_MAX, P_MAX)."""
        p = self.motor_angle() - self.zero
        span = 2 * self.r.p
        return (p + self.r.p) % span - self.r.p

    def _reply(self) -> None:
        data = protocol.pack_reply(self.node_id, self.position(), self.motor_velocity(), self.torque_motor, self.r,
                                   temperature=65 if self.eight_byte else None,
                                   error=self.error if self.eight_byte else None)
        self.send(message(self.host_id, data))

    def receive(self, msg: can.Message, t: float) -> None:
        if self.deaf or msg.arbitration_id != self.node_id or len(msg.data) != 8 or t < self.busy_until:
            return
        self.frames_in += 1
        self.last_rx = t
        data = bytes(msg.data)
        if data == protocol.ENTER:
            if not self.error:
                self.motor_mode = True
                self._last_cmd_t = t
                self._apply(self.last_cmd)        # replays the last command
        elif data == protocol.EXIT:
            self.motor_mode = False
            self.torque_motor = 0.0
            self.error = 0 if not self.error_latched else self.error   # the fault condition has passed
        elif data == protocol.ZERO:
            self._reply()                         # the state before the command
            if not self.motor_mode:               # a menu-mode command: ignored in motor mode
                self.zero = self.motor_angle()
                self.busy_until = t + ZERO_STALL
            return
        else:
            self.last_cmd = protocol.unpack_command(data, self.r)
            self._last_cmd_t = t
            self.timed_out = False
            if self.motor_mode:
                self._apply(self.last_cmd)
        self._reply()

    def _apply(self, cmd) -> None:
        p, v, kp, kd, t = cmd
        tau = kp * (p - self.position()) + kd * (v - self.motor_velocity()) + t
        self.torque_motor = max(-self.r.t, min(self.r.t, tau)) if self.motor_mode else 0.0

    def last_command_rx(self) -> float | None:
        return self._last_cmd_t if self.frames_in else None

    def tick(self, t: float, q: float, qd: float) -> None:
        super().tick(t, q, qd)
        if self.motor_mode:
            if self.timeout and t - self._last_cmd_t > self.timeout + 1e-9:
                self.last_cmd = ZERO_COMMAND           # zero_commands(): Kp = Kd = torque = 0
                self.timed_out = True
            # the firmware's PD loop runs continuously on the latest command
            self._apply(self.last_cmd)

    # ------------------------------------------------------------ what fault injection needs to know
    def feedback_ids(self) -> frozenset[int]:
        return frozenset({self.host_id})

    def is_feedback(self, msg: can.Message) -> bool:
        return msg.arbitration_id == self.host_id and len(msg.data) > 0 and msg.data[0] == self.node_id

    def garbage_payload(self, data: bytes) -> bytes:
        return bytes([data[0], 0xFF, 0xFF]) + data[3:]                  # position at +P_MAX

    def position_step(self) -> float:
        return 2 * self.r.p / 65535 / self.cfg.gear_ratio

    def wrap_encoder(self) -> bool:
        # move the motor's zero so the reported position crosses +-P_MAX during the run
        self.zero = self.motor_angle() - (self.r.p - 0.01)
        return True
