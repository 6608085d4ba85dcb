"""ODrive CANSimple (firmware 0.6.x; 0.5.x heartbeats decode the same first 5 bytes).

arb_id = node_id << 5 | cmd_id, little-endian payloads. Torque control: controller mode
(1 torque, 1 passthrough), Set_Input_Torque f32 [N m], cyclic Get_Encoder_Estimates
f32 pos [rev], f32 vel [rev/s], heartbeats carrying the axis error and state.

Frame lengths are the DBC's (odrive-cansimple-0.6.10.dbc, shipped by odrive-can): 8 bytes for
Set_Axis_State and Set_Input_Torque (the signal, then zero padding), 1 for Clear_Errors, so a
strict decoder or a vendor bus analyser accepts every frame the driver sends.

Drive-side timeout: the axis watchdog (axis.config.watchdog_timeout, enable_watchdog; expiry
sets WATCHDOG_TIMER_EXPIRED and disarms, ODrive firmware axis.cpp). CANSimple 0.5 has no way to
set it; 0.6 reaches any property through RxSdo / TxSdo (cmd 0x04 / 0x05: opcode, endpoint id,
value), with endpoint ids that belong to one firmware build (its flat_endpoints.json). Given
those ids the driver checks the firmware version (Get_Version), writes both and reads them back.

Bring-up tools (outside the cycle): `set_zero` sends Set_Absolute_Position (0x019, f32 position
[rev], 8 bytes in the 0.6.10 DBC) with 0 and waits for an encoder estimate that reads it;
`read_position` waits for a fresh cyclic estimate; `reset_errors` sends Clear_Errors and waits
for the next heartbeat.
"""

from __future__ import annotations

import math
import struct

import can

from cdr_rt.config import DriverConfig
from cdr_rt.config.drives import parse_version

from .base import BringupError, Driver, DriveTimeout, Link, ProtocolError, message, torque_issue

GET_VERSION, HEARTBEAT, ESTOP, GET_ERROR, RX_SDO, TX_SDO = 0x000, 0x001, 0x002, 0x003, 0x004, 0x005
SET_AXIS_STATE, GET_ENCODER_ESTIMATES = 0x007, 0x009
SET_CONTROLLER_MODE, SET_INPUT_TORQUE, CLEAR_ERRORS = 0x00B, 0x00E, 0x018
SET_ABSOLUTE_POSITION = 0x019
OPCODE_READ, OPCODE_WRITE = 0x00, 0x01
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
# DBC data lengths of the frames the master sends (odrive-cansimple-0.6.10.dbc)
DBC_LENGTH = {ESTOP: 0, RX_SDO: 8, SET_AXIS_STATE: 8, SET_CONTROLLER_MODE: 8, SET_INPUT_TORQUE: 8, CLEAR_ERRORS: 1,
              SET_ABSOLUTE_POSITION: 8}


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


# ---------------------------------------------------------------- codec (shared with the twin)

def encode_heartbeat(error: int, state: int, procedure_result: int = 0, traj_done: bool = False) -> bytes:
    return struct.pack("<IBBBx", error, state, procedure_result, 1 if traj_done else 0)


def decode_heartbeat(data: bytes | bytearray) -> tuple[int, int]:
    if len(data) != 8:
        raise ProtocolError(f"heartbeat must be 8 bytes, got {len(data)}")
    err, state = struct.unpack_from("<IB", data)
    return err, state


_F32X2 = struct.Struct("<ff")
_TORQUE = struct.Struct("<f4x")           # Set_Input_Torque: the f32, zero-padded to its DBC length 8


def encode_f32x2(a: float, b: float) -> bytes:
    return _F32X2.pack(a, b)


def decode_f32x2(data: bytes | bytearray, what: str) -> tuple[float, float]:
    if len(data) != 8:
        raise ProtocolError(f"{what} must be 8 bytes, got {len(data)}")
    a, b = _F32X2.unpack(data)
    if not (math.isfinite(a) and math.isfinite(b)):
        raise ProtocolError(f"{what} is not finite ({a}, {b})")
    return a, b


def pad(data: bytes, cmd: int) -> bytes:
    """The signal bytes, zero-padded to the DBC length of the command."""
    return data.ljust(DBC_LENGTH[cmd], b"\0")


def encode_input_torque(torque: float) -> bytes:
    return _TORQUE.pack(torque)


def decode_input_torque(data: bytes) -> float:
    """Input_Torque [N m] from a Set_Input_Torque payload of any length that holds it (the firmware
    reads the signal bytes and ignores the rest)."""
    if len(data) < 4:
        raise ProtocolError(f"Set_Input_Torque needs 4 signal bytes, got {len(data)}")
    return struct.unpack_from("<f", data)[0]


def encode_absolute_position(turns: float) -> bytes:
    return pad(struct.pack("<f", turns), SET_ABSOLUTE_POSITION)


def decode_absolute_position(data: bytes) -> float:
    if len(data) < 4:
        raise ProtocolError(f"Set_Absolute_Position needs 4 signal bytes, got {len(data)}")
    return struct.unpack_from("<f", data)[0]


def encode_axis_state(state: int) -> bytes:
    return pad(struct.pack("<I", state), SET_AXIS_STATE)


def decode_axis_state(data: bytes) -> int:
    if len(data) < 4:
        raise ProtocolError(f"Set_Axis_State needs 4 signal bytes, got {len(data)}")
    return struct.unpack_from("<I", data)[0]


def encode_sdo(opcode: int, endpoint: int, value: bytes = b"") -> bytes:
    """RxSdo / TxSdo payload: opcode (TxSdo: reserved), endpoint id u16, reserved, value (4 bytes)."""
    return struct.pack("<BHB", opcode, endpoint, 0) + bytes(value).ljust(4, b"\0")[:4]


def decode_sdo(data: bytes) -> tuple[int, int, bytes]:
    """-> (opcode or reserved byte, endpoint id, the 4 value bytes)."""
    if len(data) != 8:
        raise ProtocolError(f"SDO frame must be 8 bytes, got {len(data)}")
    opcode, endpoint, _ = struct.unpack_from("<BHB", data)
    return opcode, endpoint, data[4:8]


def encode_version(fw: tuple[int, int, int], hw: tuple[int, int, int] = (0, 0, 0), protocol: int = 2) -> bytes:
    return bytes([protocol, *hw, *fw, 0])


def decode_version(data: bytes) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
    """Get_Version -> ((fw major, minor, revision), (hw major, minor, variant))."""
    if len(data) != 8:
        raise ProtocolError(f"Get_Version must be 8 bytes, got {len(data)}")
    return (data[4], data[5], data[6]), (data[1], data[2], data[3])


# ---------------------------------------------------------------- the driver

class OdriveDriver(Driver):
    protocol = "odrive"
    title = "ODrive"
    feedback_on_drive_timer = True   # Get_Encoder_Estimates on the axis's encoder_msg_rate_ms timer

    @classmethod
    def check_config(cls, cfg: DriverConfig, err) -> None:
        if cfg.node_id > 0x3F:
            err("node_id", f"ODrive node ids are 0..63, got {cfg.node_id}")
        o = cfg.odrive
        if bool(o.watchdog_timeout_endpoint) != bool(o.enable_watchdog_endpoint):
            err("odrive", "give both watchdog_timeout_endpoint and enable_watchdog_endpoint, or neither")
        if o.watchdog_timeout_endpoint and not parse_version(o.firmware_version):
            err("odrive.firmware_version", "the endpoint ids belong to one firmware version: give it as "
                                           f"major.minor.revision (e.g. 0.6.10), got {o.firmware_version!r}")

    @classmethod
    def limit_issues(cls, cfg: DriverConfig, lim) -> list[tuple[str, str]]:
        o, g = cfg.odrive, cfg.gear_ratio
        return torque_issue(lim, o.current_limit * o.torque_constant * g,
                            f"current_limit {o.current_limit:g} A x torque_constant {o.torque_constant:g} N m/A x "
                            f"gear {g:g}")

    def __init__(self, joint: str, cfg: DriverConfig, period: float):
        super().__init__(joint, cfg, period)
        n = self.node_id
        o = cfg.odrive
        self.opts = o
        self.ids = {arb_id(n, HEARTBEAT), arb_id(n, GET_ENCODER_ESTIMATES)}
        self.endpoints = o.watchdog_timeout_endpoint and o.enable_watchdog_endpoint
        if self.endpoints:
            self.ids |= {arb_id(n, GET_VERSION), arb_id(n, TX_SDO)}
        self.axis_error = 0
        self.axis_state = -1
        self.heartbeats = 0
        self.configured = False        # configure ran before: a reset's reconfigure
        self.last_heartbeat = -math.inf
        self.hb_timeout = 5.0 * o.heartbeat_ms / 1000.0
        self.version: tuple[tuple[int, int, int], tuple[int, int, int]] | None = None
        self.sdo_values: dict[int, bytes] = {}

    def feedback_ids(self) -> frozenset[int]:
        return frozenset({arb_id(self.node_id, GET_ENCODER_ESTIMATES)})

    def owns(self, msg: can.Message) -> bool:
        return msg.arbitration_id in self.ids and not msg.is_extended_id and not msg.is_remote_frame

    def handle(self, msg: can.Message, now: float) -> None:
        cmd = msg.arbitration_id & 0x1F               # split_id's command
        data = msg.data
        try:
            if cmd == GET_ENCODER_ESTIMATES:
                pos, vel = decode_f32x2(data, "encoder estimates")
                ts = msg.timestamp
                fb = self.feedback
                if ts and ts < fb.sample_time:
                    self.out_of_order += 1      # older than what we have (a gateway reordered): ignore
                    return
                u = self.units
                fb.position = u.joint_angle(pos * TWO_PI)
                fb.velocity = u.joint_velocity(vel * TWO_PI)
                fb.stamp = now
                fb.sample_time = ts or now
                fb.frames += 1
            elif cmd == HEARTBEAT:
                err, state = decode_heartbeat(data)
                self.axis_error, self.axis_state = err, state
                self.heartbeats += 1
                self.last_heartbeat = now
                if err:
                    self._fault(err, f"axis error 0x{err:X}: {error_names(err)}")
                elif self.enabled and state != AXIS_CLOSED_LOOP:
                    self._fault(0x100000000 | state,
                                f"axis left CLOSED_LOOP_CONTROL (state {AXIS_STATES.get(state, state)})")
            elif cmd == TX_SDO:
                _, endpoint, value = decode_sdo(bytes(data))
                self.sdo_values[endpoint] = value
            elif cmd == GET_VERSION:
                self.version = decode_version(bytes(data))
        except ProtocolError as exc:
            self.frames_rejected += 1
            raise ProtocolError(f"{self.joint}: {exc}", msg.arbitration_id, data) from None

    def supervise(self, now: float) -> None:
        if self.enabled and now - self.last_heartbeat > self.hb_timeout:
            self._fault(0x200000000, f"heartbeat lost (none for {now - self.last_heartbeat:.3f} s)")

    # ---------------------------------------------------------------- frames
    def command(self, tau: float) -> list[can.Message]:
        return [message(arb_id(self.node_id, SET_INPUT_TORQUE), encode_input_torque(self.units.motor_torque(tau)))]

    def set_axis_state(self, state: int) -> list[can.Message]:
        return [message(arb_id(self.node_id, SET_AXIS_STATE), encode_axis_state(state))]

    def set_controller_mode(self) -> list[can.Message]:
        return [message(arb_id(self.node_id, SET_CONTROLLER_MODE), struct.pack("<II", CONTROL_TORQUE,
                                                                               INPUT_PASSTHROUGH))]

    def clear_errors(self) -> list[can.Message]:
        return [message(arb_id(self.node_id, CLEAR_ERRORS), pad(b"", CLEAR_ERRORS))]    # Identify = 0

    def request(self, cmd: int) -> list[can.Message]:
        """A request for a message the axis sends (Get_Version, ...): an empty data frame, as ODrive's
        own CAN examples send it (an RTR does not cross every gateway, socketcand among them)."""
        return [message(arb_id(self.node_id, cmd), b"")]

    def write_endpoint(self, endpoint: int, value: bytes) -> list[can.Message]:
        return [message(arb_id(self.node_id, RX_SDO), encode_sdo(OPCODE_WRITE, endpoint, value))]

    def read_endpoint(self, endpoint: int) -> list[can.Message]:
        return [message(arb_id(self.node_id, RX_SDO), encode_sdo(OPCODE_READ, endpoint))]

    def position_resolution(self) -> float:
        return 0.0  # float32 turns: far below any encoder here

    def torque_resolution(self) -> float:
        return 0.0  # float32 N m

    def commanded_torque(self, msg: can.Message) -> float | None:
        if msg.arbitration_id != arb_id(self.node_id, SET_INPUT_TORQUE) or len(msg.data) < 4:
            return None
        return self.units.joint_torque(decode_input_torque(bytes(msg.data)))

    def frames_per_cycle(self) -> list[int]:
        # torque command out; encoder estimates in at >= 1 kHz; heartbeat amortised (not per cycle)
        return [DBC_LENGTH[SET_INPUT_TORQUE], 8]

    # ---------------------------------------------------------------- lifecycle
    def configure(self, link: Link) -> None:
        # on a reconfigure (a reset after a bus-off), a heartbeat sent from now on: one from before
        # says nothing of the drive now, and its stamp would trip the heartbeat watchdog as soon as
        # the drive is enabled (the first configure takes any since the bus was opened)
        seen = self.heartbeats if self.configured else 0
        self.configured = True
        link.wait(lambda: self.heartbeats > seen, f"{self.joint}: ODrive node {self.node_id} heartbeat")
        if self.endpoints:
            self._set_watchdog(link)
        had = self.axis_error
        n0 = self.heartbeats
        link.send(self.clear_errors() + self.set_controller_mode() + self.command(0.0))
        if had:
            # an error latched before this master started (WATCHDOG_TIMER_EXPIRED after the last
            # master died, as it must): cleared by the Clear_Errors above, which a heartbeat taken
            # after it confirms; an error that survives it is the drive's own, and stops the bring-up
            # (heartbeats queued before the clear may still carry it: wait for one without, in time)
            try:
                link.wait(lambda: self.heartbeats > n0 and self.axis_error == 0,
                          f"{self.joint}: ODrive node {self.node_id} heartbeat without axis errors after Clear_Errors")
            except BringupError:
                raise BringupError(f"{self.joint}: ODrive node {self.node_id} still reports axis error "
                                   f"0x{self.axis_error:X} ({error_names(self.axis_error)}) after Clear_Errors "
                                   f"(it had {error_names(had)}): check the drive (odrivetool dump_errors)") from None
        self.clear_fault()

    def _set_watchdog(self, link: Link) -> None:
        o = self.opts
        self.version = None
        link.send(self.request(GET_VERSION))
        link.wait(lambda: self.version is not None, f"{self.joint}: ODrive node {self.node_id} Get_Version")
        assert self.version is not None
        fw = self.version[0]
        if fw != parse_version(o.firmware_version):
            raise BringupError(f"{self.joint}: ODrive node {self.node_id} runs firmware {'.'.join(map(str, fw))}, the "
                               f"endpoint ids in the robot file belong to {o.firmware_version} "
                               f"(driver.odrive.firmware_version): not writing them")
        for endpoint, raw, what in (
                (o.watchdog_timeout_endpoint, struct.pack("<f", o.watchdog_timeout), "watchdog_timeout"),
                (o.enable_watchdog_endpoint, struct.pack("<?", o.watchdog_timeout > 0), "enable_watchdog")):
            link.send(self.write_endpoint(endpoint, raw))
            self.sdo_values.pop(endpoint, None)
            link.send(self.read_endpoint(endpoint))
            link.wait(lambda e=endpoint: e in self.sdo_values,
                      f"{self.joint}: ODrive node {self.node_id} TxSdo for axis0.config.{what} (endpoint {endpoint})")
            got = self.sdo_values[endpoint][:len(raw)]
            if got != raw:
                raise BringupError(f"{self.joint}: ODrive node {self.node_id} axis0.config.{what} reads back "
                                   f"{got.hex(' ')} after writing {raw.hex(' ')} (endpoint {endpoint})")

    def enable(self) -> list[can.Message]:
        self.armed = True               # in closed loop the axis watchdog runs
        return self.set_axis_state(AXIS_CLOSED_LOOP)

    def enable_done(self) -> bool:
        return self.axis_state == AXIS_CLOSED_LOOP and self.axis_error == 0

    def disable_steps(self) -> list[list[can.Message]]:
        return [self.command(0.0) + self.set_axis_state(AXIS_IDLE)]

    def state_text(self) -> str:
        return f"{AXIS_STATES.get(self.axis_state, self.axis_state)}, errors {error_names(self.axis_error)}"

    # ---------------------------------------------------------------- bring-up tools (outside the cycle)
    def set_absolute_position(self, turns: float) -> list[can.Message]:
        return [message(arb_id(self.node_id, SET_ABSOLUTE_POSITION), encode_absolute_position(turns))]

    def _fresh_estimate(self, link: Link, what: str) -> None:
        n0 = self.feedback.frames
        link.wait(lambda: self.feedback.frames > n0 + 1, f"{self.joint}: ODrive node {self.node_id} {what}")

    def read_position(self, link: Link) -> float:
        """The joint angle [rad] from the next cyclic encoder estimate."""
        self._fresh_estimate(link, "encoder estimate")
        return self.feedback.position

    def reset_errors(self, link: Link) -> str:
        """Clear_Errors, then the next heartbeat's axis error, as text ('none')."""
        n0 = self.heartbeats
        self.clear_fault()
        link.send(self.clear_errors())
        link.wait(lambda: self.heartbeats > n0 + 1, f"{self.joint}: ODrive node {self.node_id} heartbeat")
        return error_names(self.axis_error)

    def set_zero(self, link: Link) -> str:
        """Set_Absolute_Position 0: the axis' position estimate reads 0 here (until it reboots)."""
        link.send(self.set_absolute_position(0.0))
        self._fresh_estimate(link, "encoder estimate after Set_Absolute_Position")
        p = self.units.motor_angle(self.feedback.position)
        if abs(p) > 1e-4:
            raise BringupError(f"{self.joint}: ODrive node {self.node_id} reads {p:.5f} rad after "
                               f"Set_Absolute_Position 0")
        return "ODrive Set_Absolute_Position 0 (0x019)"

    # ---------------------------------------------------------------- drive-side supervision
    def drive_timeout(self) -> DriveTimeout:
        t = self.opts.watchdog_timeout
        if not t:
            return DriveTimeout(self.joint, self.protocol, None, "none",
                                "ODrive axis watchdog off (driver.odrive.watchdog_timeout = 0): a frozen master "
                                "leaves the axis applying its last torque")
        if self.endpoints:
            return DriveTimeout(self.joint, self.protocol, t, f"axis watchdog {t:g} s (WATCHDOG_TIMER_EXPIRED, "
                                "idle), set and read back over CAN at bring-up")
        return DriveTimeout(self.joint, self.protocol, t, f"axis watchdog {t:g} s (WATCHDOG_TIMER_EXPIRED, idle)",
                            f"the driver cannot set it without the firmware's endpoint ids "
                            f"(driver.odrive.watchdog_timeout_endpoint, enable_watchdog_endpoint): set "
                            f"axis0.config.watchdog_timeout = {t:g} and enable_watchdog = True with odrivetool",
                            verified=False)
