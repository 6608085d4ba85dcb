"""ODrive CANSimple (firmware 0.6.x; 0.5.x heartbeats decode the same first 5 bytes).

arb_id = node_id << 5 | cmd_id, little-endian payloads. Torque control: controller mode
(1 torque, 1 passthrough), Set_Input_Torque f32 [N m], cyclic Get_Encoder_Estimates
f32 pos [rev], f32 vel [rev/s], heartbeats carrying the axis error and state.
"""

from __future__ import annotations

import math
import struct

import can

from .base import Driver, ProtocolError, message

HEARTBEAT, ESTOP, SET_AXIS_STATE, GET_ENCODER_ESTIMATES = 0x001, 0x002, 0x007, 0x009
SET_CONTROLLER_MODE, SET_INPUT_TORQUE, CLEAR_ERRORS = 0x00B, 0x00E, 0x018
AXIS_IDLE, AXIS_CLOSED_LOOP = 1, 8
CONTROL_TORQUE, INPUT_PASSTHROUGH = 1, 1
AXIS_STATES = {0: "UNDEFINED", 1: "IDLE", 2: "STARTUP_SEQUENCE", 3: "FULL_CALIBRATION_SEQUENCE",
               4: "MOTOR_CALIBRATION", 6: "ENCODER_INDEX_SEARCH", 7: "ENCODER_OFFSET_CALIBRATION",
               8: "CLOSED_LOOP_CONTROL", 9: "LOCKIN_SPIN", 10: "ENCODER_DIR_FIND", 11: "HOMING",
               12: "ENCODER_HALL_POLARITY_CALIBRATION", 13: "ENCODER_HALL_PHASE_CALIBRATION"}
ERRORS = {0x1: "INITIALIZING", 0x2: "SYSTEM_LEVEL", 0x4: "TIMING_ERROR", 0x8: "MISSING_ESTIMATE",
          0x10: "BAD_CONFIG", 0x20: "DRV_FAULT", 0x40: "MISSING_INPUT", 0x100: "DC_BUS_OVER_VOLTAGE",
          0x200: "DC_BUS_UNDER_VOLTAGE", 0x400: "DC_BUS_OVER_CURRENT", 0x800: "DC_BUS_OVER_REGEN_CURRENT",
          0x1000: "CURRENT_LIMIT_VIOLATION", 0x2000: "MOTOR_OVER_TEMP", 0x4000: "INVERTER_OVER_TEMP",
          0x8000: "VELOCITY_LIMIT_VIOLATION", 0x10000: "POSITION_LIMIT_VIOLATION",
          0x1000000: "WATCHDOG_TIMER_EXPIRED", 0x2000000: "ESTOP_REQUESTED", 0x4000000: "SPINOUT_DETECTED",
          0x8000000: "BRAKE_RESISTOR_DISARMED", 0x10000000: "THERMISTOR_DISCONNECTED",
          0x40000000: "CALIBRATION_ERROR"}
WATCHDOG_TIMER_EXPIRED = 0x1000000
ESTOP_REQUESTED = 0x2000000
TWO_PI = 2 * math.pi


def arb_id(node: int, cmd: int) -> int:
    return (node << 5) | cmd


def split_id(arb: int) -> tuple[int, int]:
    return arb >> 5, arb & 0x1F


def error_names(err: int) -> str:
    names = [name for bit, name in ERRORS.items() if err & bit]
    unknown = err & ~sum(ERRORS)
    if unknown:
        names.append(f"0x{unknown:X}")
    return "|".join(names) or "none"


def encode_heartbeat(error: int, state: int, procedure_result: int = 0, traj_done: bool = False) -> bytes:
    return struct.pack("<IBBBx", error, state, procedure_result, 1 if traj_done else 0)


def decode_heartbeat(data: bytes) -> tuple[int, int]:
    if len(data) != 8:
        raise ProtocolError(f"heartbeat must be 8 bytes, got {len(data)}")
    err, state = struct.unpack_from("<IB", data)
    return err, state


def encode_f32x2(a: float, b: float) -> bytes:
    return struct.pack("<ff", a, b)


def decode_f32x2(data: bytes, what: str) -> tuple[float, float]:
    if len(data) != 8:
        raise ProtocolError(f"{what} must be 8 bytes, got {len(data)}")
    a, b = struct.unpack("<ff", data)
    if not (math.isfinite(a) and math.isfinite(b)):
        raise ProtocolError(f"{what} is not finite ({a}, {b})")
    return a, b


class OdriveDriver(Driver):
    protocol = "odrive"

    def __init__(self, joint, cfg, period):
        super().__init__(joint, cfg, period)
        n = self.node_id
        self.ids = {arb_id(n, HEARTBEAT), arb_id(n, GET_ENCODER_ESTIMATES)}
        self.axis_error = 0
        self.axis_state = -1
        self.heartbeats = 0
        self.last_heartbeat = -math.inf
        self.hb_timeout = 5.0 * cfg.odrive.heartbeat_ms / 1000.0

    def owns(self, msg: can.Message) -> bool:
        return msg.arbitration_id in self.ids and not msg.is_extended_id

    def handle(self, msg: can.Message, now: float) -> None:
        _, cmd = split_id(msg.arbitration_id)
        data = bytes(msg.data)
        try:
            if cmd == HEARTBEAT:
                err, state = decode_heartbeat(data)
                self.axis_error, self.axis_state = err, state
                self.heartbeats += 1
                self.last_heartbeat = now
                if err:
                    self._fault(err, f"axis error 0x{err:X}: {error_names(err)}")
                elif self.enabled and state != AXIS_CLOSED_LOOP:
                    self._fault(0x100000000 | state,
                                f"axis left CLOSED_LOOP_CONTROL (state {AXIS_STATES.get(state, state)})")
            elif cmd == GET_ENCODER_ESTIMATES:
                pos, vel = decode_f32x2(data, "encoder estimates")
                if msg.timestamp and msg.timestamp < self.feedback.sample_time:
                    self.out_of_order += 1      # older than what we have (a gateway reordered): ignore
                    return
                fb = self.feedback
                fb.position = self.units.joint_angle(pos * TWO_PI)
                fb.velocity = self.units.joint_velocity(vel * TWO_PI)
                fb.stamp = now
                fb.sample_time = msg.timestamp or now
                fb.frames += 1
        except ProtocolError as exc:
            self.frames_rejected += 1
            raise ProtocolError(f"{self.joint}: {exc}", msg.arbitration_id, data) from None

    def supervise(self, now: float) -> None:
        if self.enabled and now - self.last_heartbeat > self.hb_timeout:
            self._fault(0x200000000, f"heartbeat lost (none for {now - self.last_heartbeat:.3f} s)")

    def command(self, tau: float) -> list[can.Message]:
        return [message(arb_id(self.node_id, SET_INPUT_TORQUE), struct.pack("<f", self.units.motor_torque(tau)))]

    def set_axis_state(self, state: int) -> list[can.Message]:
        return [message(arb_id(self.node_id, SET_AXIS_STATE), struct.pack("<I", state))]

    def set_controller_mode(self) -> list[can.Message]:
        return [message(arb_id(self.node_id, SET_CONTROLLER_MODE), struct.pack("<II", CONTROL_TORQUE,
                                                                               INPUT_PASSTHROUGH))]

    def clear_errors(self) -> list[can.Message]:
        return [message(arb_id(self.node_id, CLEAR_ERRORS), b"")]

    def estop(self) -> list[can.Message]:
        return [message(arb_id(self.node_id, ESTOP), b"")]

    def safe_frames(self) -> list[can.Message]:
        return self.command(0.0) + self.set_axis_state(AXIS_IDLE)

    def position_resolution(self) -> float:
        """Position step at the joint [rad] that the protocol can carry."""
        return 0.0  # float32 turns: far below any encoder here

    def torque_resolution(self) -> float:
        """Torque step at the joint [N m] that the protocol can carry."""
        return 0.0  # float32 N m

    def frames_per_cycle(self) -> list[int]:
        # torque command out; encoder estimates in at >= 1 kHz; heartbeat amortised (not per cycle)
        return [4, 8]
