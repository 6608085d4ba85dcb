"""CANopen CiA 402, Cyclic Synchronous Torque (Maxon EPOS4, Elmo and the like).

Cyclic exchange, paced by SYNC: RPDO1 (0x200+id) = controlword u16 + target torque
0x6071 i16 (per-mille of rated torque 0x6076), applied by the drive at the next SYNC;
TPDO1 (0x180+id) = statusword u16 + the joint's position i32 + torque actual 0x6077
i16, sent on each SYNC; TPDO2 (0x280+id) = velocity actual 0x606C i32 if mapped.

Two encoders: the joint's position is position actual 0x6064 (the motor encoder, before the
transmission) or, with `cia402.position_source: joint_encoder`, the additional position actual
value 0x60E4:1 (an encoder after it, on the joint), both in 0x6064's increments (0x608F per motor
turn). A motor-encoder position is the joint's only up to the transmission's deflection (a
cable's tau / KP: 10 N m on 2e4 N m/rad is 0.03 deg). With `other_encoder_mapped` the other one
is TPDO3 (0x380+id, i32) on every SYNC; `Feedback.motor_position` carries the motor encoder at the
joint side whenever it is reported (TPDO1 or TPDO3).
Bring-up (SDO, NMT, the 402 state machine of drivers.cia402_states) runs outside the cycle,
in `Cia402Driver.configure` driven by drivers.session. Drive-side timeouts written at
bring-up: RPDO deadline monitoring (event timer 0x1400:5, EMCY 0x8250) and the heartbeat
consumer 0x1016 for the master's heartbeat (EMCY 0x8130), with the reaction 0x6007.

Bring-up tools (outside the cycle, on the session's link): `home_here` sets the drive's position
to 0 at the present pose by homing mode 6 with method 37 (35 on DSP 402 v2 drives), "homing on
the current position", driven by SDO writes of the controlword (CiA 402-2 homing mode:
controlword bit 4 starts it, statusword bit 12 "homing attained" with bit 10 "target reached"
ends it, bit 13 is a homing error; the drive zeroes both encoders there); `read_position` reads the
joint's position object (0x6064 or 0x60E4:1) by SDO (it needs no PDOs, so it works in
PRE-OPERATIONAL), `read_encoders` both; `reset_errors` is the fault reset (rising edge of
controlword bit 7) by SDO.
"""

from __future__ import annotations

import math
import struct

import can

from cdr_rt.config import DriverConfig

from . import cia402_states as states
from .base import (
    BringupError,
    Driver,
    DriveTimeout,
    HostHeartbeat,
    Link,
    ProtocolError,
    message,
    position_issues,
    torque_issue,
)
from .cia402_states import SW_STATES, sw_state  # noqa: F401  (re-exported: the codec's public names)

# ---------------------------------------------------------------- COB-IDs and objects
NMT, SYNC_ID = 0x000, 0x080
EMCY_BASE, TPDO1, TPDO2, TPDO3, RPDO1, RPDO2 = 0x080, 0x180, 0x280, 0x380, 0x200, 0x300
SDO_TX, SDO_RX, HEARTBEAT = 0x580, 0x600, 0x700

NMT_START, NMT_STOP, NMT_PREOP, NMT_RESET_NODE, NMT_RESET_COMM = 0x01, 0x02, 0x80, 0x81, 0x82
NMT_STATES = {0x00: "BOOT-UP", 0x04: "STOPPED", 0x05: "OPERATIONAL", 0x7F: "PRE-OPERATIONAL"}

CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE, CW_DISABLE_VOLTAGE, CW_QUICK_STOP, CW_FAULT_RESET = \
    0x06, 0x07, 0x0F, 0x00, 0x02, 0x80
MODE_CST, MODE_HOMING = 10, 6
HOMING_CURRENT_POSITION = (37, 35)        # CiA 402-2 method 37; 35 is its number in DSP 402 v2
CW_HOMING_START = 0x10                    # controlword bit 4 in homing mode: homing operation start
SW_TARGET_REACHED, SW_HOMING_ATTAINED, SW_HOMING_ERROR = 0x0400, 0x1000, 0x2000   # statusword bits 10, 12, 13
MASTER_OPERATIONAL = 0x05                 # the state byte of the master's own heartbeat
# the encoders a drive reports: position actual (the motor's), additional position actual value 1 (the joint's)
ENCODER_OBJECTS = {"motor_encoder": (0x6064, 0), "joint_encoder": (0x60E4, 1)}
TORQUE_PERMILLE_MAX = 32767             # 0x6071 target torque: INTEGER16 per mille of the rated torque 0x6076
POSITION_COUNTS = 2**31                  # 0x6064 / 0x607A: INTEGER32 position increments
# 0x6007 abort connection option code: what the drive does on a communication error
# (heartbeat or RPDO timeout) while it produces torque (CiA 402 6.5.1)
COMM_ERROR_REACTIONS = {"fault": 1, "disable_voltage": 2, "quick_stop": 3}

EMCY_CLASSES = {
    0x00: "error reset / no error", 0x10: "generic error", 0x20: "current", 0x21: "current, device input side",
    0x22: "current inside the device", 0x23: "current, device output side", 0x30: "voltage",
    0x31: "mains voltage", 0x32: "voltage inside the device", 0x33: "output voltage", 0x40: "temperature",
    0x41: "ambient temperature", 0x42: "device temperature", 0x50: "device hardware", 0x60: "device software",
    0x61: "internal software", 0x62: "user software", 0x63: "data set", 0x70: "additional modules",
    0x80: "monitoring", 0x81: "communication", 0x82: "protocol error", 0x84: "velocity/speed",
    0x86: "position control", 0x90: "external error", 0xF0: "additional functions", 0xFF: "device specific",
}
EMCY_CODES = {
    0x8110: "CAN overrun (objects lost)", 0x8120: "CAN in error passive mode", 0x8130: "life guard or heartbeat error",
    0x8140: "recovered from bus off", 0x8150: "CAN-ID collision", 0x8210: "PDO not processed due to length error",
    0x8220: "PDO length exceeded", 0x8240: "unexpected SYNC data length", 0x8250: "RPDO timeout",
    0x2310: "continuous over current", 0x3210: "DC link over-voltage", 0x3220: "DC link under-voltage",
    0x4210: "excess temperature device", 0x5530: "EEPROM error", 0x7300: "sensor error",
    0x7320: "position sensor error", 0x8611: "following error", 0x8612: "reference limit",
}

SDO_ABORTS = {
    0x05040000: "SDO protocol timed out", 0x05040001: "command specifier not valid",
    0x06010000: "unsupported access", 0x06010001: "write-only object", 0x06010002: "read-only object",
    0x06020000: "object does not exist", 0x06040041: "object cannot be mapped to the PDO",
    0x06070010: "data type does not match (length)", 0x06090011: "sub-index does not exist",
    0x06090030: "value range exceeded", 0x08000020: "data cannot be stored",
    0x08000022: "data cannot be transferred in the present device state",
}


def emcy_reason(code: int) -> str:
    if code in EMCY_CODES:
        return EMCY_CODES[code]
    return EMCY_CLASSES.get(code >> 8, EMCY_CLASSES.get((code >> 12) << 4, "unknown")) + f" (0x{code:04X})"


# ---------------------------------------------------------------- codec (shared with the twin)

_RPDO1 = struct.Struct("<Hh")             # controlword, target torque
_TPDO1 = struct.Struct("<Hih")            # statusword, position, torque actual
_I32 = struct.Struct("<i")                # TPDO2's velocity, TPDO3's other encoder


def encode_rpdo1(controlword: int, torque_permille: int) -> bytes:
    """The torque clamped to INTEGER16 (max(-32768, min(32767, v)), written out: it runs every cycle)."""
    v = int(torque_permille)
    v = v if v < 32767 else 32767
    return _RPDO1.pack(controlword & 0xFFFF, v if v > -32768 else -32768)


def decode_rpdo1(data: bytes | bytearray) -> tuple[int, int]:
    if len(data) != 4:
        raise ProtocolError(f"RPDO1 must be 4 bytes, got {len(data)}")
    return _RPDO1.unpack(data)


def encode_tpdo1(statusword: int, position: int, torque_permille: int) -> bytes:
    pos = max(-(1 << 31), min((1 << 31) - 1, int(position)))
    return _TPDO1.pack(statusword & 0xFFFF, pos, max(-32768, min(32767, int(torque_permille))))


def decode_tpdo1(data: bytes | bytearray) -> tuple[int, int, int]:
    if len(data) != 8:
        raise ProtocolError(f"TPDO1 must be 8 bytes, got {len(data)}")
    return _TPDO1.unpack(data)


def _mapping(obj: tuple[int, int], bits: int) -> int:
    """A PDO mapping entry (CiA 301): index << 16 | sub << 8 | length in bits."""
    return obj[0] << 16 | obj[1] << 8 | bits


def encode_emcy(code: int, register: int, vendor: bytes = b"\0" * 5) -> bytes:
    return struct.pack("<HB", code, register) + bytes(vendor[:5]).ljust(5, b"\0")


def sdo_download(node: int, index: int, sub: int, value: int, size: int) -> can.Message:
    """Expedited SDO download (write) of a 1, 2 or 4 byte value."""
    cmd = {1: 0x2F, 2: 0x2B, 3: 0x27, 4: 0x23}[size]
    raw = int(value).to_bytes(4, "little", signed=value < 0)[:size]
    data = struct.pack("<BHB", cmd, index, sub) + raw.ljust(4, b"\0")
    return message(SDO_RX + node, data)


def sdo_upload(node: int, index: int, sub: int) -> can.Message:
    return message(SDO_RX + node, struct.pack("<BHB", 0x40, index, sub) + b"\0\0\0\0")


def expedited_size(data: bytes) -> int:
    """Bytes of data an expedited upload response carries (4 when its size bit is not set)."""
    cmd = data[0]
    return 4 - ((cmd >> 2) & 0x3) if cmd & 0x01 else 4


def decode_sdo_response(data: bytes) -> tuple[str, int, int, int | None]:
    """-> (kind, index, sub, value): kind 'upload', 'download' or 'abort' (value = abort code)."""
    if len(data) != 8:
        raise ProtocolError(f"SDO response must be 8 bytes, got {len(data)}")
    cmd, index, sub = struct.unpack_from("<BHB", data)
    scs = cmd >> 5
    if cmd == 0x80:
        return "abort", index, sub, struct.unpack_from("<I", data, 4)[0]
    if scs == 3:
        return "download", index, sub, None
    if scs == 2 and cmd & 0x02:  # expedited upload
        n = 4 - ((cmd >> 2) & 0x3) if cmd & 0x01 else 4
        return "upload", index, sub, int.from_bytes(data[4:4 + n], "little")
    raise ProtocolError(f"unsupported SDO response command 0x{cmd:02X} (segmented transfers are not used)")


# ---------------------------------------------------------------- SYNC and the master's heartbeat

def sync_message() -> can.Message:
    return message(SYNC_ID, b"")


class SyncProducer:
    """SYNC frames with the optional counter byte (CiA 301 7.2.5; 0x1019 = overflow, 2..240).

    Without a counter (overflow 0) every frame is the empty SYNC. With one, the counter runs
    1, 2, ..., overflow, 1, ... and the drives (0x1019 written at bring-up) check the frame length."""

    def __init__(self, overflow: int = 0):
        if overflow and not 2 <= overflow <= 240:
            raise ValueError(f"SYNC counter overflow must be 0 or 2..240, got {overflow}")
        self.overflow = overflow
        self.counter = 0

    def frame(self) -> can.Message:
        if not self.overflow:
            return sync_message()
        self.counter = self.counter % self.overflow + 1
        return message(SYNC_ID, [self.counter])


def master_heartbeat(node_id: int, state: int = MASTER_OPERATIONAL) -> can.Message:
    """The master's own heartbeat (0x700 + its node id, one state byte) that the drives'
    heartbeat consumers (0x1016) watch: send it from the control thread, so a frozen or
    killed control thread stops it."""
    return message(HEARTBEAT + node_id, [state])


def nmt_message(command: int, node: int) -> can.Message:
    return message(NMT, bytes([command, node]))


# ---------------------------------------------------------------- the driver

class Cia402Driver(Driver):
    protocol = "cia402"
    title = "CiA 402"
    feedback_delay = 1  # sampled at the SYNC / command that applies the torque, read next cycle
    needs_sync = True
    position_step_name = "encoder increments"
    sdo_server = True
    bus_shared_options = ("sync_counter", "master_node_id")     # the one SYNC frame, the one master heartbeat

    @classmethod
    def check_config(cls, cfg: DriverConfig, err) -> None:
        if cfg.node_id < 1:
            err("node_id", f"CANopen node ids are 1..127, got {cfg.node_id}")
        if cfg.cia402.heartbeat_consumer_ms and cfg.cia402.master_node_id == cfg.node_id:
            err("cia402.master_node_id", f"the master's heartbeat id would be the drive's own ({cfg.node_id})")

    @classmethod
    def limit_issues(cls, cfg: DriverConfig, lim) -> list[tuple[str, str]]:
        c, g = cfg.cia402, cfg.gear_ratio
        return (torque_issue(lim, c.rated_torque * g * TORQUE_PERMILLE_MAX / 1000,
                             f"0x6071 (INTEGER16 per mille of the rated torque {c.rated_torque:g} N m) x gear {g:g}")
                + position_issues(cfg, lim, 360.0 * POSITION_COUNTS / (c.counts_per_rev * g),
                                  f"0x607A/0x6064 (INTEGER32 at {c.counts_per_rev} counts per motor turn) / gear "
                                  f"{g:g}"))

    def __init__(self, joint: str, cfg: DriverConfig, period: float):
        super().__init__(joint, cfg, period)
        o = cfg.cia402
        self.opts = o
        self.rated = o.rated_torque
        self.rad_per_count = 2 * math.pi / o.counts_per_rev
        self.vel_mapped = o.velocity_mapped
        self.position_object = ENCODER_OBJECTS[o.position_source]
        self.other_mapped = o.other_encoder_mapped
        self.other_object = next(v for k, v in ENCODER_OBJECTS.items() if k != o.position_source)
        self.position_is_motor = o.position_source == "motor_encoder"
        self.feedback.motor_expected = self.other_mapped and not self.position_is_motor
        self.vel_scale = (2 * math.pi / 60.0) / o.velocity_units_per_rpm  # vendor units -> rad/s (motor)
        self.hb_timeout = 3.0 * o.heartbeat_ms / 1000.0
        n = self.node_id
        self.ids = {TPDO1 + n, TPDO2 + n, EMCY_BASE + n, HEARTBEAT + n, SDO_TX + n}
        if self.other_mapped:
            self.ids.add(TPDO3 + n)
        self.statusword = 0
        self.state = states.UNKNOWN
        self.nmt_state = "UNKNOWN"
        self.last_heartbeat = -math.inf
        self.controlword = CW_DISABLE_VOLTAGE
        self.sdo_replies: list[tuple[str, int, int, int | None]] = []
        self.sdo_last: bytes = b""          # the newest SDO response frame's data, as it came (its size bits)
        self.booted = False

    def feedback_ids(self) -> frozenset[int]:
        return frozenset({TPDO1 + self.node_id})

    def owns(self, msg: can.Message) -> bool:
        return msg.arbitration_id in self.ids and not msg.is_extended_id

    def handle(self, msg: can.Message, now: float) -> None:
        cob = msg.arbitration_id - self.node_id
        data = msg.data
        try:
            if cob == TPDO1:
                sw, pos, trq = decode_tpdo1(data)
                ts = msg.timestamp
                fb = self.feedback
                if ts and ts < fb.sample_time:
                    self.out_of_order += 1      # older than what we have (a gateway reordered): ignore
                    return
                self._status(sw)
                u = self.units
                fb.position = u.joint_angle(pos * self.rad_per_count)
                if self.position_is_motor:
                    fb.motor_position = fb.position
                    fb.motor_stamp = fb.sample_time
                fb.torque = u.joint_torque(trq / 1000.0 * self.rated)
                fb.stamp = now
                fb.sample_time = ts or now
                fb.frames += 1
            elif cob == TPDO2:
                if len(data) != 4:
                    raise ProtocolError(f"TPDO2 must be 4 bytes, got {len(data)}")
                (vel,) = _I32.unpack(data)
                self.feedback.velocity = self.units.joint_velocity(vel * self.vel_scale)
            elif cob == TPDO3 and self.other_mapped:
                if len(data) != 4:
                    raise ProtocolError(f"TPDO3 must be 4 bytes, got {len(data)}")
                (other,) = _I32.unpack(data)
                if not self.position_is_motor:        # the joint's position is TPDO1's; this is the motor's
                    fb = self.feedback
                    fb.motor_position = self.units.joint_angle(other * self.rad_per_count)
                    fb.motor_stamp = msg.timestamp or now
            elif cob == EMCY_BASE:
                if len(data) != 8:
                    raise ProtocolError(f"EMCY must be 8 bytes, got {len(data)}")
                code, reg = struct.unpack_from("<HB", data)
                if code != 0:
                    self._fault(code, f"EMCY 0x{code:04X}: {emcy_reason(code)} (error register 0x{reg:02X})")
            elif cob == HEARTBEAT:
                if len(data) != 1:
                    raise ProtocolError(f"heartbeat must be 1 byte, got {len(data)}")
                st = data[0] & 0x7F
                if st not in NMT_STATES:
                    raise ProtocolError(f"unknown NMT state 0x{st:02X}")
                self.last_heartbeat = now
                self.nmt_state = NMT_STATES[st]
                if st == 0x00:
                    if self.enabled:
                        self._fault(0x10000, "drive rebooted (boot-up frame while enabled)")
                    self.booted = True
                elif self.enabled and st != 0x05:
                    self._fault(0x10001, f"drive left OPERATIONAL (NMT state {self.nmt_state})")
            elif cob == SDO_TX:
                self.sdo_replies.append(decode_sdo_response(bytes(data)))
                self.sdo_last = bytes(data)
        except ProtocolError as exc:
            self.frames_rejected += 1
            raise ProtocolError(f"{self.joint}: {exc}", msg.arbitration_id, data) from None

    def _status(self, sw: int) -> None:
        self.statusword = sw
        self.state = sw_state(sw)
        if self.state in states.FAULT_STATES:
            self._fault(0x20000 | sw, f"statusword 0x{sw:04X}: {self.state}")
        elif self.enabled and self.state != states.OPERATION_ENABLED:
            self._fault(0x30000 | sw, f"drive left OPERATION ENABLED (statusword 0x{sw:04X}: {self.state})")

    def supervise(self, now: float) -> None:
        if self.enabled and now - self.last_heartbeat > self.hb_timeout:
            self._fault(0x8130, f"heartbeat lost (none for {now - self.last_heartbeat:.3f} s, "
                                f"limit {self.hb_timeout:.3f} s)")

    # ---------------------------------------------------------------- cyclic
    def torque_permille(self, tau: float) -> int:
        return int(round(self.units.motor_torque(tau) / self.rated * 1000.0))

    def command(self, tau: float) -> list[can.Message]:
        return [message(RPDO1 + self.node_id, encode_rpdo1(self.controlword, self.torque_permille(tau)))]

    def control(self, controlword: int) -> list[can.Message]:
        self.controlword = controlword
        return [message(RPDO1 + self.node_id, encode_rpdo1(controlword, 0))]

    def position_resolution(self) -> float:
        return 2 * math.pi / (self.cfg.cia402.counts_per_rev * self.cfg.gear_ratio)

    def torque_resolution(self) -> float:
        return self.rated / 1000.0 * self.cfg.gear_ratio

    def commanded_torque(self, msg: can.Message) -> float | None:
        if msg.arbitration_id != RPDO1 + self.node_id or len(msg.data) != 4:
            return None
        _, permille = decode_rpdo1(bytes(msg.data))
        return self.units.joint_torque(permille / 1000.0 * self.rated)

    def frames_per_cycle(self) -> list[int]:
        out = [4, 8]  # RPDO1 out, TPDO1 in (the bus adds one SYNC per cycle: needs_sync)
        if self.vel_mapped:
            out.append(4)
        if self.other_mapped:
            out.append(4)
        return out

    # ---------------------------------------------------------------- lifecycle
    def sdo(self, link: Link, index: int, sub: int, value: int | None = None, size: int = 4) -> int | None:
        """Expedited SDO read (value None) or write, waiting for the drive's answer on the link."""
        self.sdo_replies.clear()
        link.send([sdo_upload(self.node_id, index, sub) if value is None
                   else sdo_download(self.node_id, index, sub, value, size)])
        what = f"{self.joint}: SDO {'read' if value is None else 'write'} 0x{index:04X}:{sub}"
        link.wait(lambda: any(r[1] == index and r[2] == sub for r in self.sdo_replies), what)
        kind, _, _, val = next(r for r in self.sdo_replies if r[1] == index and r[2] == sub)
        if kind == "abort":
            code = val or 0
            raise BringupError(f"{what} refused: {SDO_ABORTS.get(code, 'abort')} (0x{code:08X})")
        return val

    def configure(self, link: Link) -> None:
        n = self.node_id
        # what the drive said before (a reset after a bus-off: OPERATION ENABLED, OPERATIONAL) is
        # not its state now: every wait below is on a frame it sends from here on
        self.statusword, self.state, self.nmt_state = 0, states.UNKNOWN, "UNKNOWN"
        link.send([nmt_message(NMT_PREOP, n)])
        link.wait(lambda: self.nmt_state in ("PRE-OPERATIONAL", "OPERATIONAL"), f"{self.joint}: NMT pre-operational")
        rated = self.sdo(link, 0x6076, 0)
        if rated != int(round(self.rated * 1000)):
            raise BringupError(f"{self.joint}: drive reports rated torque 0x6076 = {rated} mN m, the robot config "
                               f"says {self.rated * 1000:g} mN m (driver.cia402.rated_torque)")
        self.check_max_torque(self.sdo(link, 0x6072, 0))
        for index, sub, value, size in self.configuration():
            try:
                self.sdo(link, index, sub, value, size)
            except BringupError as exc:
                if index in (0x1A00, 0x1A02) and value >> 16 == 0x60E4:
                    raise BringupError(f"{exc}: the drive has no additional position actual value 0x60E4:1 (a "
                                       f"joint encoder input) to map; set driver.cia402.position_source: "
                                       f"motor_encoder and other_encoder_mapped: false for this joint") from None
                raise
        mode = self.sdo(link, 0x6061, 0)
        if mode != MODE_CST:
            raise BringupError(f"{self.joint}: drive did not switch to CST (0x6061 = {mode})")
        link.send([nmt_message(NMT_START, n)])
        link.wait(lambda: self.nmt_state == "OPERATIONAL", f"{self.joint}: NMT operational")
        self._step(link, CW_FAULT_RESET, None)
        self._step(link, states.command_to(states.SWITCH_ON_DISABLED, states.READY), states.READY)
        self._step(link, states.command_to(states.READY, states.SWITCHED_ON), states.SWITCHED_ON)
        # From here the RPDO deadline runs: the session keeps sending this controlword.
        self.armed = True

    def check_max_torque(self, permille: int | None) -> None:
        """Refuse a joint torque clamp above the drive's own limit 0x6072 (per mille of 0x6076):
        the drive would clip torques the safety stage believes it sends."""
        if self.torque_limit is None or permille is None:
            return
        drive_max = permille / 1000.0 * self.rated * self.cfg.gear_ratio
        if self.torque_limit > drive_max * (1 + 1e-9):
            raise BringupError(
                f"{self.joint}: limits.torque {self.torque_limit:g} N m is above what the drive gives: max torque "
                f"0x6072 = {permille} per mille of the rated {self.rated:g} N m x gear {self.cfg.gear_ratio:g} "
                f"= {drive_max:g} N m at the joint (lower limits.torque or raise 0x6072 on the drive)")

    def _step(self, link: Link, cw: int, target: str | None) -> None:
        def step() -> None:
            link.send(self.control(cw))
            link.sync()
        step()
        if target:
            link.wait(lambda: self.state == target, f"{self.joint}: 402 state {target} "
                      f"(statusword 0x{self.statusword:04X})", repeat=step)
        else:
            link.wait(lambda: self.state not in (states.FAULT, states.UNKNOWN), f"{self.joint}: fault reset",
                      repeat=step)
            self.clear_fault()

    def keepalive(self) -> list[can.Message]:
        # an RPDO per period keeps the deadline monitoring (0x1400:5) fed while the session waits
        return self.command(0.0) if self.armed else []

    def enable(self) -> list[can.Message]:
        return self.control(states.command_to(states.SWITCHED_ON, states.OPERATION_ENABLED))

    def enable_done(self) -> bool:
        return self.state == states.OPERATION_ENABLED

    def disable_steps(self) -> list[list[can.Message]]:
        # Quick stop, then disable voltage; each is applied at a SYNC (sent by the bus after the step).
        return [self.control(states.command_to(states.OPERATION_ENABLED, states.QUICK_STOP_ACTIVE)),
                self.control(states.command_to(states.QUICK_STOP_ACTIVE, states.SWITCH_ON_DISABLED))]

    def state_text(self) -> str:
        return f"{self.state} (statusword 0x{self.statusword:04X}, NMT {self.nmt_state})"

    # ---------------------------------------------------------------- bring-up tools (outside the cycle)
    def read_position(self, link: Link) -> float:
        """The joint angle [rad] from the joint's position object (position_source: 0x6064 or
        0x60E4:1) read by SDO (no PDOs needed)."""
        return self._read_encoder(link, self.position_object)

    def read_encoders(self, link: Link) -> tuple[float | None, float]:
        """(joint encoder, motor encoder) as joint angles [rad], read by SDO; the joint encoder is None
        where the drive has none (position_source: motor_encoder and no 0x60E4:1 answers)."""
        motor = self._read_encoder(link, ENCODER_OBJECTS["motor_encoder"])
        try:
            joint: float | None = self._read_encoder(link, ENCODER_OBJECTS["joint_encoder"])
        except BringupError:
            if not self.position_is_motor:
                raise
            joint = None
        return joint, motor

    def encoder_note(self, link: Link, zeroed: bool) -> str:
        """The other encoder after a zero: homing zeroes both (their difference then is the
        transmission's deflection relative to this pose); an offset leaves the drive's zeros alone."""
        joint, motor = self.read_encoders(link)
        if joint is None:
            return ""
        diff = math.degrees(motor - joint)
        other = "motor encoder 0x6064" if not self.position_is_motor else "joint encoder 0x60E4:1"
        mine = "joint encoder 0x60E4:1" if not self.position_is_motor else "motor encoder 0x6064"
        if zeroed:
            return (f"position from the {mine}; the {other} was zeroed at the same pose (motor - joint {diff:.4f} deg "
                    f"now: the deflection relative to this pose)")
        return (f"position from the {mine}; the {other} keeps the drive's zero: motor - joint {diff:.4f} deg here "
                f"(the transmission's deflection plus the two encoders' zero difference)")

    def _read_encoder(self, link: Link, obj: tuple[int, int]) -> float:
        counts = self.sdo(link, *obj)
        assert counts is not None
        counts = counts - (1 << 32) if counts >= 1 << 31 else counts        # INTEGER32
        return self.units.joint_angle(counts * self.rad_per_count)

    def _cw_by_sdo(self, link: Link, cw: int, target: str | None) -> int:
        self.sdo(link, 0x6040, 0, cw, 2)
        sw = self.sdo(link, 0x6041, 0) or 0
        if target is not None and states.sw_state(sw) != target:
            raise BringupError(f"{self.joint}: controlword 0x{cw:04X} left the drive in {states.sw_state(sw)} "
                               f"(statusword 0x{sw:04X}), not {target}")
        return sw

    def reset_errors(self, link: Link) -> str:
        """Fault reset (a rising edge of controlword bit 7) by SDO; returns the error code left, as text."""
        self._cw_by_sdo(link, CW_DISABLE_VOLTAGE, None)
        sw = self._cw_by_sdo(link, CW_FAULT_RESET, None)
        self._cw_by_sdo(link, CW_DISABLE_VOLTAGE, None)
        code = self.sdo(link, 0x603F, 0) or 0
        self.clear_fault()
        if states.sw_state(sw) in states.FAULT_STATES:
            return (f"still in {states.sw_state(sw)} (statusword 0x{sw:04X}), error code 0x{code:04X}: "
                    f"{emcy_reason(code)}")
        return "none" if not code else f"error code 0x{code:04X} ({emcy_reason(code)}) kept after the reset"

    def home_here(self, link: Link, home_offset: int = 0) -> str:
        """Homing on the current position: afterwards the joint's position object reads -home_offset
        here (a drive with a joint encoder homes both: see the zero tool for what that means).

        Pre-operational (no PDOs, no RPDO deadline), the power state machine by SDO writes of the
        controlword, mode 6, method 37 or else 35, bit 4 to start, statusword bit 12 to finish; the
        drive is left disabled (switch on disabled) in CST, as bring-up expects it."""
        n = self.node_id
        link.send([nmt_message(NMT_PREOP, n)])
        link.wait(lambda: self.nmt_state in ("PRE-OPERATIONAL", "OPERATIONAL"), f"{self.joint}: NMT pre-operational")
        refused = []
        for method in HOMING_CURRENT_POSITION:
            try:
                self.sdo(link, 0x6098, 0, method, 1)
                break
            except BringupError as exc:
                refused.append(str(exc))
        else:
            raise BringupError(f"{self.joint}: the drive takes neither homing method 37 nor 35 (homing on the current "
                               f"position): {'; '.join(refused)}")
        self.sdo(link, 0x607C, 0, home_offset, 4)
        self.sdo(link, 0x6060, 0, MODE_HOMING, 1)
        if self.sdo(link, 0x6061, 0) != MODE_HOMING:
            raise BringupError(f"{self.joint}: the drive did not switch to homing mode (0x6061 != 6)")
        try:
            self._cw_by_sdo(link, CW_DISABLE_VOLTAGE, None)
            self._cw_by_sdo(link, CW_FAULT_RESET, None)
            for cw, target in ((states.command_to(states.SWITCH_ON_DISABLED, states.READY), states.READY),
                               (states.command_to(states.READY, states.SWITCHED_ON), states.SWITCHED_ON),
                               (CW_ENABLE, states.OPERATION_ENABLED)):
                self._cw_by_sdo(link, cw, target)
            self.sdo(link, 0x6040, 0, CW_ENABLE | CW_HOMING_START, 2)
            self.sdo_replies.clear()

            def done() -> bool:
                return any(r[1] == 0x6041 and r[0] == "upload" and (r[3] or 0) & (SW_HOMING_ATTAINED | SW_HOMING_ERROR)
                           for r in self.sdo_replies)
            def ask() -> None:
                link.send([sdo_upload(n, 0x6041, 0)])
            ask()
            link.wait(done, f"{self.joint}: homing attained (statusword bit 12)", repeat=ask)
            sw = next(r[3] or 0 for r in self.sdo_replies if r[1] == 0x6041 and r[0] == "upload"
                      and (r[3] or 0) & (SW_HOMING_ATTAINED | SW_HOMING_ERROR))
            if sw & SW_HOMING_ERROR or not sw & SW_HOMING_ATTAINED:
                raise BringupError(f"{self.joint}: homing error (statusword 0x{sw:04X})")
        finally:
            try:                        # best effort: a drive that stopped answering has its own error above
                self.sdo(link, 0x6040, 0, CW_DISABLE_VOLTAGE, 2)
                self.sdo(link, 0x6060, 0, MODE_CST, 1)
            except BringupError:
                pass
        return f"CiA 402 homing mode 6, method {method} (current position), home offset {home_offset}"

    def set_zero(self, link: Link) -> str:
        """The drive's position reads 0 at the present pose (homing on the current position)."""
        return self.home_here(link)

    # SDO configuration written at bring-up: (index, sub, value, size)
    def configuration(self) -> list[tuple[int, int, int, int]]:
        n, o = self.node_id, self.opts
        cfg = [(0x6060, 0, MODE_CST, 1), (0x1017, 0, o.heartbeat_ms, 2)]
        if o.sync_counter:
            cfg += [(0x1019, 0, o.sync_counter, 1)]
        # RPDO1: controlword + target torque, synchronous; deadline monitoring by its event timer
        cfg += [(0x1400, 1, 0x80000000 | (RPDO1 + n), 4), (0x1600, 0, 0, 1), (0x1600, 1, 0x60400010, 4),
                (0x1600, 2, 0x60710010, 4), (0x1600, 0, 2, 1), (0x1400, 2, 1, 1)]
        if o.rpdo_timeout_ms:
            cfg += [(0x1400, 5, o.rpdo_timeout_ms, 2)]
        cfg += [(0x1400, 1, RPDO1 + n, 4)]
        # TPDO1: statusword + the joint's position (0x6064 or 0x60E4:1) + torque actual, on every SYNC
        cfg += [(0x1800, 1, 0x80000000 | (TPDO1 + n), 4), (0x1A00, 0, 0, 1), (0x1A00, 1, 0x60410010, 4),
                (0x1A00, 2, _mapping(self.position_object, 32), 4), (0x1A00, 3, 0x60770010, 4), (0x1A00, 0, 3, 1),
                (0x1800, 2, 1, 1), (0x1800, 1, TPDO1 + n, 4)]
        if self.vel_mapped:
            cfg += [(0x1801, 1, 0x80000000 | (TPDO2 + n), 4), (0x1A01, 0, 0, 1), (0x1A01, 1, 0x606C0020, 4),
                    (0x1A01, 0, 1, 1), (0x1801, 2, 1, 1), (0x1801, 1, TPDO2 + n, 4)]
        if self.other_mapped:
            cfg += [(0x1802, 1, 0x80000000 | (TPDO3 + n), 4), (0x1A02, 0, 0, 1),
                    (0x1A02, 1, _mapping(self.other_object, 32), 4), (0x1A02, 0, 1, 1), (0x1802, 2, 1, 1),
                    (0x1802, 1, TPDO3 + n, 4)]
        if o.heartbeat_consumer_ms:
            cfg += [(0x1016, 1, (o.master_node_id << 16) | o.heartbeat_consumer_ms, 4)]
        if o.rpdo_timeout_ms or o.heartbeat_consumer_ms:
            cfg += [(0x6007, 0, COMM_ERROR_REACTIONS[o.comm_error_reaction], 2)]
        return cfg

    # ---------------------------------------------------------------- drive-side supervision
    def drive_timeout(self) -> DriveTimeout:
        o = self.opts
        parts = []
        if o.rpdo_timeout_ms:
            parts.append(f"RPDO deadline 0x1400:5 = {o.rpdo_timeout_ms} ms (EMCY 0x8250)")
        if o.heartbeat_consumer_ms:
            parts.append(f"heartbeat consumer 0x1016 = {o.heartbeat_consumer_ms} ms for master node "
                         f"{o.master_node_id} (EMCY 0x8130)")
        if not parts:
            return DriveTimeout(self.joint, self.protocol, None, "none",
                                "neither RPDO deadline monitoring (driver.cia402.rpdo_timeout_ms) nor a heartbeat "
                                "consumer (driver.cia402.heartbeat_consumer_ms) is configured: a frozen master leaves "
                                "the drive applying its last torque")
        # the RPDO deadline covers every way the commands stop; a consumer only a silent master
        ms = o.rpdo_timeout_ms or o.heartbeat_consumer_ms
        return DriveTimeout(self.joint, self.protocol, ms / 1000.0,
                            " and ".join(parts) + f", then 0x6007 = {o.comm_error_reaction}",
                            "" if o.rpdo_timeout_ms else
                            "heartbeat consumer only: it protects only while the master's heartbeat is sent from "
                            "the control thread (a SYNC or heartbeat producer that outlives it defeats it)")

    def host_heartbeat(self) -> HostHeartbeat | None:
        o = self.opts
        if not o.heartbeat_consumer_ms:
            return None
        return HostHeartbeat(master_heartbeat(o.master_node_id), max(o.heartbeat_consumer_ms / 4000.0, self.period))

    def sync_counter(self) -> int:
        return self.opts.sync_counter
