"""A simulated MIT-mode motor (Mini-Cheetah firmware / CubeMars AK-series in MIT mode).

Magic frames enter/exit motor mode and set zero; every received frame is answered with
the state, quantised and truncated as the firmware does, position wrapped at +-P_MAX.
On entering motor mode the motor replays the last command it received (as real units
do): that is why the driver sends a zero command first.
"""

from __future__ import annotations

import can

from drivers import mit as P
from drivers.base import message

from .base import Twin


class MitTwin(Twin):
    protocol = "mit"

    @property
    def torque_enabled(self) -> bool:
        return self.motor_mode

    def __init__(self, joint, send, timeout_cycles: int = 0, eight_byte_reply: bool = True):
        super().__init__(joint, send)
        o = self.cfg.mit
        self.r = P.Ranges(o.p_max, o.v_max, o.t_max, o.kp_max, o.kd_max)
        self.host_id = o.host_id
        self.motor_mode = False
        self.zero = 0.0
        self.last_cmd = (0.0, 0.0, 0.0, 0.0, 0.0)
        self.error = 0
        self.timeout_cycles = timeout_cycles     # the firmware option that ships disabled on some units
        self._since_cmd = 0
        self.eight_byte = eight_byte_reply
        self.error_latched = False     # fault injection: an error that does not clear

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
        data = P.pack_reply(self.node_id, self.position(), self.motor_velocity(), self.torque_motor, self.r,
                            temperature=65 if self.eight_byte else None,
                            error=self.error if self.eight_byte else None)
        self.send(message(self.host_id, data))

    def on_frame(self, msg: can.Message, t: float) -> None:
        if self.deaf or msg.arbitration_id != self.node_id or len(msg.data) != 8:
            return
        self.frames_in += 1
        data = bytes(msg.data)
        if data == P.ENTER:
            if not self.error:
                self.motor_mode = True
                self._apply(self.last_cmd)        # replays the last command
        elif data == P.EXIT:
            self.motor_mode = False
            self.torque_motor = 0.0
            self.error = 0 if not self.error_latched else self.error   # the fault condition has passed
        elif data == P.ZERO:
            self.zero = self.motor_angle()
        else:
            self.last_cmd = P.unpack_command(data, self.r)
            self._since_cmd = 0
            if self.motor_mode:
                self._apply(self.last_cmd)
        self._reply()

    def _apply(self, cmd) -> None:
        p, v, kp, kd, t = cmd
        tau = kp * (p - self.position()) + kd * (v - self.motor_velocity()) + t
        self.torque_motor = max(-self.r.t, min(self.r.t, tau)) if self.motor_mode else 0.0
        self._cmd_active = cmd

    def on_period(self, t: float, q: float, qd: float) -> None:
        super().on_period(t, q, qd)
        if self.motor_mode:
            # the firmware's PD loop runs continuously on the latest command
            self._apply(self.last_cmd)
            self._since_cmd += 1
            if self.timeout_cycles and self._since_cmd > self.timeout_cycles:
                self.torque_motor = 0.0
                self.motor_mode = False
