"""A simulated ODrive axis speaking CANSimple (0.6.x): states, watchdog, cyclic estimates, heartbeat."""

from __future__ import annotations

import math
import struct

import can

from drivers import odrive as P
from drivers.base import message

from .base import Twin



class OdriveTwin(Twin):
    protocol = "odrive"

    @property
    def torque_enabled(self) -> bool:
        return self.state == P.AXIS_CLOSED_LOOP

    def __init__(self, joint, send):
        super().__init__(joint, send)
        o = self.cfg.odrive
        self.watchdog = o.watchdog_timeout
        self.encoder_period = o.encoder_rate_ms / 1000.0
        self.heartbeat_period = o.heartbeat_ms / 1000.0
        self.state = P.AXIS_IDLE
        self.error = 0
        self.control_mode = 3      # position control at power-up (ODrive default)
        self.input_mode = 1
        self.input_torque = 0.0
        self._fed = -math.inf
        self._last_hb = -math.inf
        self._last_enc = -math.inf

    def power_on(self, t: float) -> None:
        self.state = P.AXIS_IDLE
        self._last_hb = -math.inf

    def inject_fault(self, t: float, code: int = 0x20) -> None:
        self._error(code)

    def _error(self, code: int) -> None:
        self.error |= code
        self.state = P.AXIS_IDLE
        self.torque_motor = 0.0

    def on_frame(self, msg: can.Message, t: float) -> None:
        if self.deaf or msg.is_extended_id:
            return
        node, cmd = P.split_id(msg.arbitration_id)
        if node != self.node_id:
            return
        self.frames_in += 1
        self._fed = t                          # any frame addressed to the axis feeds the watchdog
        d = bytes(msg.data)
        if cmd == P.SET_AXIS_STATE and len(d) == 4:
            (req,) = struct.unpack("<I", d)
            if req == P.AXIS_CLOSED_LOOP:
                if not self.error:
                    self.state = P.AXIS_CLOSED_LOOP
            elif req == P.AXIS_IDLE:
                self.state = P.AXIS_IDLE
                self.torque_motor = 0.0
        elif cmd == P.SET_CONTROLLER_MODE and len(d) == 8:
            self.control_mode, self.input_mode = struct.unpack("<II", d)
        elif cmd == P.SET_INPUT_TORQUE and len(d) == 4:
            (self.input_torque,) = struct.unpack("<f", d)
        elif cmd == P.CLEAR_ERRORS:
            self.error = 0
        elif cmd == P.ESTOP:
            self._error(P.ESTOP_REQUESTED)
        self._apply()

    def _apply(self) -> None:
        if self.state == P.AXIS_CLOSED_LOOP and self.control_mode == P.CONTROL_TORQUE and \
                math.isfinite(self.input_torque):
            self.torque_motor = self.input_torque
        else:
            self.torque_motor = 0.0

    def on_period(self, t: float, q: float, qd: float) -> None:
        super().on_period(t, q, qd)
        if self.state == P.AXIS_CLOSED_LOOP and self.watchdog > 0 and t - self._fed > self.watchdog:
            self._error(P.WATCHDOG_TIMER_EXPIRED)
        if t - self._last_enc >= self.encoder_period - 1e-9:
            self._last_enc = t
            turns = self.motor_angle() / (2 * math.pi)
            self.send(message(P.arb_id(self.node_id, P.GET_ENCODER_ESTIMATES),
                              P.encode_f32x2(turns, self.motor_velocity() / (2 * math.pi))))
        if t - self._last_hb >= self.heartbeat_period - 1e-9:
            self._last_hb = t
            self.send(message(P.arb_id(self.node_id, P.HEARTBEAT), P.encode_heartbeat(self.error, self.state)))
