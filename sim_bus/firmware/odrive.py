"""A simulated ODrive axis speaking CANSimple (0.6.x): states, watchdog, cyclic estimates, heartbeat.

Like the firmware (ODrive CANSimple, can_simple.cpp), it reads the signal bytes a command needs
and ignores the rest: a frame is accepted when its length holds its signals (the DBC's 8-byte
Set_Axis_State and Set_Input_Torque as well as the 4 signal bytes alone), and ignored when it is
too short for them (stricter than the 0.5 firmware, which never checks the length and would read
whatever the receive buffer held).

Watchdog (axis.cpp, watchdog_check): with enable_watchdog and a timeout, an axis in closed loop
that hears no frame addressed to it for watchdog_timeout gets WATCHDOG_TIMER_EXPIRED and goes
idle. Its stored configuration is what the robot file implies: set with odrivetool
(`odrive.watchdog_timeout`) when the driver cannot set it, factory default (off) when the robot
file gives the endpoint ids, through which the driver writes it (RxSdo / TxSdo, 0.6).

Set_Absolute_Position (0x019, f32 position [rev]; odrive-cansimple-0.6.10.dbc): the position
estimate reads that value at the present position from then on (axis.set_abs_pos), in any axis
state; it is kept in RAM, so a reboot loses it.
"""

from __future__ import annotations

import math
import struct

import can

from cdr_rt.config.drives import parse_version
from drivers import odrive as protocol
from drivers.base import message

from .base import Twin

SIM_FIRMWARE = (0, 6, 10)       # what Get_Version reports unless the robot file names a version
SIM_HARDWARE = (4, 4, 58)


class OdriveTwin(Twin):
    protocol = "odrive"

    @property
    def torque_enabled(self) -> bool:
        return self.state == protocol.AXIS_CLOSED_LOOP


    def state_parts(self) -> list[str]:
        return [f"state {self.state}"]

    def __init__(self, joint, send):
        super().__init__(joint, send)
        o = self.cfg.odrive
        over_can = bool(o.watchdog_timeout_endpoint and o.enable_watchdog_endpoint)
        self.watchdog = 0.0 if over_can else o.watchdog_timeout             # axis.config.watchdog_timeout
        self.enable_watchdog = not over_can and o.watchdog_timeout > 0      # axis.config.enable_watchdog
        # this firmware build's endpoint table (flat_endpoints.json): id -> (attribute, struct format)
        self.endpoints: dict[int, tuple[str, str]] = {}
        if over_can:
            self.endpoints = {o.watchdog_timeout_endpoint: ("watchdog", "<f"),
                              o.enable_watchdog_endpoint: ("enable_watchdog", "<?")}
        self.firmware = parse_version(o.firmware_version) or SIM_FIRMWARE
        self.encoder_period = o.encoder_rate_ms / 1000.0
        self.heartbeat_period = o.heartbeat_ms / 1000.0
        self.state = protocol.AXIS_IDLE
        self.error = 0
        self.control_mode = 3      # position control at power-up (ODrive default)
        self.input_mode = 1
        self.input_torque = 0.0
        self._fed = -math.inf
        self._last_hb = -math.inf
        self._last_enc = -math.inf
        self.ignored = 0           # command frames too short for their signals
        self.position_offset = 0.0  # [rev] subtracted from the encoder: Set_Absolute_Position
        self.own_clock = False      # the estimates on a timer of the drive's own crystal (start_own_clock)

    def power_on(self, t: float) -> None:
        self.state = protocol.AXIS_IDLE
        self._last_hb = -math.inf

    def reboot(self, t: float) -> None:
        self.position_offset = 0.0
        super().reboot(t)

    def inject_fault(self, t: float, code: int = 0x20) -> None:
        self._error(code)

    def _error(self, code: int) -> None:
        self.error |= code
        self.state = protocol.AXIS_IDLE
        self.torque_motor = 0.0

    def last_command_rx(self) -> float | None:
        """The axis watchdog is fed by any frame addressed to the axis."""
        return self._fed if math.isfinite(self._fed) else None

    def receive(self, msg: can.Message, t: float) -> None:
        if self.deaf or msg.is_extended_id:
            return
        node, cmd = protocol.split_id(msg.arbitration_id)
        if node != self.node_id:
            return
        self.frames_in += 1
        self.last_rx = t
        self._fed = t                          # any frame addressed to the axis feeds the watchdog
        d = bytes(msg.data)
        request = msg.is_remote_frame or not d
        if cmd == protocol.SET_AXIS_STATE and len(d) >= 4:
            req = protocol.decode_axis_state(d)
            if req == protocol.AXIS_CLOSED_LOOP:
                if not self.error:
                    self.state = protocol.AXIS_CLOSED_LOOP
            elif req == protocol.AXIS_IDLE:
                self.state = protocol.AXIS_IDLE
                self.torque_motor = 0.0
        elif cmd == protocol.SET_CONTROLLER_MODE and len(d) >= 8:
            self.control_mode, self.input_mode = struct.unpack_from("<II", d)
        elif cmd == protocol.SET_INPUT_TORQUE and len(d) >= 4:
            self.input_torque = protocol.decode_input_torque(d)
        elif cmd == protocol.SET_ABSOLUTE_POSITION and len(d) >= 4:
            self.position_offset = self.motor_angle() / (2 * math.pi) - protocol.decode_absolute_position(d)
        elif cmd == protocol.CLEAR_ERRORS:
            self.error = 0
        elif cmd == protocol.ESTOP:
            self._error(protocol.ESTOP_REQUESTED)
        elif cmd == protocol.RX_SDO and len(d) >= 8:
            self._sdo(d)
        elif cmd == protocol.GET_VERSION and request:
            self.send(message(msg.arbitration_id, protocol.encode_version(self.firmware, SIM_HARDWARE)))
        elif cmd == protocol.GET_ENCODER_ESTIMATES and request:
            self._send_estimates()
        elif cmd == protocol.GET_ERROR and request:
            self.send(message(msg.arbitration_id, struct.pack("<II", self.error, self.error)))
        elif cmd in (protocol.SET_AXIS_STATE, protocol.SET_CONTROLLER_MODE, protocol.SET_INPUT_TORQUE,
                     protocol.RX_SDO, protocol.SET_ABSOLUTE_POSITION):
            self.ignored += 1
        self._apply()

    def _sdo(self, d: bytes) -> None:
        opcode, endpoint, raw = protocol.decode_sdo(d[:8])
        if endpoint not in self.endpoints:
            return                             # an endpoint this build does not have: no answer
        attr, fmt = self.endpoints[endpoint]
        if opcode == protocol.OPCODE_WRITE:
            (value,) = struct.unpack_from(fmt, raw)
            setattr(self, attr, value)
        elif opcode == protocol.OPCODE_READ:
            value = struct.pack(fmt, getattr(self, attr))
            self.send(message(protocol.arb_id(self.node_id, protocol.TX_SDO),
                              protocol.encode_sdo(0, endpoint, value)))

    def _apply(self) -> None:
        if self.state == protocol.AXIS_CLOSED_LOOP and self.control_mode == protocol.CONTROL_TORQUE and \
                math.isfinite(self.input_torque):
            self.torque_motor = self.input_torque
        else:
            self.torque_motor = 0.0

    def _send_estimates(self) -> None:
        turns = self.motor_angle() / (2 * math.pi) - self.position_offset
        self.send(message(protocol.arb_id(self.node_id, protocol.GET_ENCODER_ESTIMATES),
                          protocol.encode_f32x2(turns, self.motor_velocity() / (2 * math.pi))))

    def start_own_clock(self, ppm: float) -> float:
        """The encoder estimates on the drive's own crystal, `ppm` fast against the host's: the
        world calls on_own_timer every returned period (host time) instead of on its period grid."""
        self.own_clock = True
        return self.encoder_period / (1.0 + ppm * 1e-6)

    def on_own_timer(self, t: float) -> None:
        self._last_enc = t
        self._send_estimates()

    def tick(self, t: float, q: float, qd: float) -> None:
        super().tick(t, q, qd)
        if self.state == protocol.AXIS_CLOSED_LOOP and self.enable_watchdog and self.watchdog > 0 and \
                t - self._fed > self.watchdog + 1e-9:
            self._error(protocol.WATCHDOG_TIMER_EXPIRED)
        if not self.own_clock and t - self._last_enc >= self.encoder_period - 1e-9:
            self._last_enc = t
            self._send_estimates()
        if t - self._last_hb >= self.heartbeat_period - 1e-9:
            self._last_hb = t
            self.send(message(protocol.arb_id(self.node_id, protocol.HEARTBEAT),
                              protocol.encode_heartbeat(self.error, self.state)))

    # ------------------------------------------------------------ what fault injection needs to know
    def feedback_ids(self) -> frozenset[int]:
        return frozenset({protocol.arb_id(self.node_id, protocol.GET_ENCODER_ESTIMATES)})

    def garbage_payload(self, data: bytes) -> bytes:
        return b"\x00\x00\xc0\x7f" + data[4:]                          # position NaN

    def position_step(self) -> float:
        return 2 * math.pi / 16384 / self.cfg.gear_ratio                # an ODrive's 14-bit encoder, for scale

