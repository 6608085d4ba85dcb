"""CANopen CiA 402, Cyclic Synchronous Torque (Maxon EPOS4, Elmo and the like).

Cyclic exchange, paced by SYNC: RPDO1 (0x200+id) = controlword u16 + target torque
0x6071 i16 (per-mille of rated torque 0x6076), applied by the drive at the next SYNC;
TPDO1 (0x180+id) = statusword u16 + position actual 0x6064 i32 + torque actual 0x6077
i16, sent on each SYNC; TPDO2 (0x280+id) = velocity actual 0x606C i32 if mapped.
Bring-up (SDO, NMT, the 402 state machine) runs outside the cycle (drivers.session).
"""

from __future__ import annotations

import math
import struct

import can

from .base import Driver, ProtocolError, message

# ---------------------------------------------------------------- COB-IDs and objects
NMT, SYNC_ID = 0x000, 0x080
EMCY_BASE, TPDO1, TPDO2, RPDO1, RPDO2 = 0x080, 0x180, 0x280, 0x200, 0x300
SDO_TX, SDO_RX, HEARTBEAT = 0x580, 0x600, 0x700

NMT_START, NMT_STOP, NMT_PREOP, NMT_RESET_NODE, NMT_RESET_COMM = 0x01, 0x02, 0x80, 0x81, 0x82
NMT_STATES = {0x00: "BOOT-UP", 0x04: "STOPPED", 0x05: "OPERATIONAL", 0x7F: "PRE-OPERATIONAL"}

CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE, CW_DISABLE_VOLTAGE, CW_QUICK_STOP, CW_FAULT_RESET = \
    0x06, 0x07, 0x0F, 0x00, 0x02, 0x80
MODE_CST = 10

# (mask, value) -> state, from CiA 402 (can_protocols.md)
SW_STATES = (
    (0x4F, 0x00, "NOT READY TO SWITCH ON"),
    (0x4F, 0x40, "SWITCH ON DISABLED"),
    (0x6F, 0x21, "READY TO SWITCH ON"),
    (0x6F, 0x23, "SWITCHED ON"),
    (0x6F, 0x27, "OPERATION ENABLED"),
    (0x6F, 0x07, "QUICK STOP ACTIVE"),
    (0x4F, 0x0F, "FAULT REACTION ACTIVE"),
    (0x4F, 0x08, "FAULT"),
)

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


def sw_state(statusword: int) -> str:
    for mask, value, name in SW_STATES:
        if statusword & mask == value:
            return name
    return "UNKNOWN"


def emcy_reason(code: int) -> str:
    if code in EMCY_CODES:
        return EMCY_CODES[code]
    return EMCY_CLASSES.get(code >> 8, EMCY_CLASSES.get((code >> 12) << 4, "unknown")) + f" (0x{code:04X})"


# ---------------------------------------------------------------- codec (shared with the twin)

def encode_rpdo1(controlword: int, torque_permille: int) -> bytes:
    return struct.pack("<Hh", controlword & 0xFFFF, max(-32768, min(32767, int(torque_permille))))


def decode_rpdo1(data: bytes) -> tuple[int, int]:
    if len(data) != 4:
        raise ProtocolError(f"RPDO1 must be 4 bytes, got {len(data)}")
    return struct.unpack("<Hh", data)


def encode_tpdo1(statusword: int, position: int, torque_permille: int) -> bytes:
    pos = max(-(1 << 31), min((1 << 31) - 1, int(position)))
    return struct.pack("<Hih", statusword & 0xFFFF, pos, max(-32768, min(32767, int(torque_permille))))


def decode_tpdo1(data: bytes) -> tuple[int, int, int]:
    if len(data) != 8:
        raise ProtocolError(f"TPDO1 must be 8 bytes, got {len(data)}")
    return struct.unpack("<Hih", data)


def encode_emcy(code: int, register: int, vendor: bytes = b"\0" * 5) -> bytes:
    return struct.pack("<HB", code, register) + bytes(vendor[:5]).ljust(5, b"\0")


def sdo_download(node: int, index: int, sub: int, value: int, size: int) -> can.Message:
    """Expedited SDO download (write) of a 1, 2 or 4 byte value."""
    cmd = {1: 0x2F, 2: 0x2B, 3: 0x27, 4: 0x23}[size]
    data = struct.pack("<BHB", cmd, index, sub) + int(value).to_bytes(4, "little", signed=value < 0)[:size].ljust(4, b"\0")
    return message(SDO_RX + node, data)


def sdo_upload(node: int, index: int, sub: int) -> can.Message:
    return message(SDO_RX + node, struct.pack("<BHB", 0x40, index, sub) + b"\0\0\0\0")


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


# ---------------------------------------------------------------- the driver

class Cia402Driver(Driver):
    protocol = "cia402"
    feedback_delay = 1  # sampled at the SYNC / command that applies the torque, read next cycle

    def __init__(self, joint, cfg, period):
        super().__init__(joint, cfg, period)
        o = cfg.cia402
        self.rated = o.rated_torque
        self.rad_per_count = 2 * math.pi / o.counts_per_rev
        self.vel_mapped = o.velocity_mapped
        self.vel_scale = (2 * math.pi / 60.0) / o.velocity_units_per_rpm  # vendor units -> rad/s (motor)
        self.hb_timeout = 3.0 * o.heartbeat_ms / 1000.0
        n = self.node_id
        self.ids = {TPDO1 + n, TPDO2 + n, EMCY_BASE + n, HEARTBEAT + n, SDO_TX + n}
        self.statusword = 0
        self.state = "UNKNOWN"
        self.nmt_state = "UNKNOWN"
        self.last_heartbeat = -math.inf
        self.controlword = CW_DISABLE_VOLTAGE
        self.sdo_replies: list[tuple[str, int, int, int | None]] = []
        self.booted = False

    def owns(self, msg: can.Message) -> bool:
        return msg.arbitration_id in self.ids and not msg.is_extended_id

    def handle(self, msg: can.Message, now: float) -> None:
        cob = msg.arbitration_id - self.node_id
        data = bytes(msg.data)
        try:
            if cob == TPDO1:
                sw, pos, trq = decode_tpdo1(data)
                if msg.timestamp and msg.timestamp < self.feedback.sample_time:
                    self.out_of_order += 1      # older than what we have (a gateway reordered): ignore
                    return
                self._status(sw)
                fb = self.feedback
                fb.position = self.units.joint_angle(pos * self.rad_per_count)
                fb.torque = self.units.joint_torque(trq / 1000.0 * self.rated)
                fb.stamp = now
                fb.sample_time = msg.timestamp or now
                fb.frames += 1
            elif cob == TPDO2:
                if len(data) != 4:
                    raise ProtocolError(f"TPDO2 must be 4 bytes, got {len(data)}")
                (vel,) = struct.unpack("<i", data)
                self.feedback.velocity = self.units.joint_velocity(vel * self.vel_scale)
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
                self.sdo_replies.append(decode_sdo_response(data))
        except ProtocolError as exc:
            self.frames_rejected += 1
            raise ProtocolError(f"{self.joint}: {exc}", msg.arbitration_id, data) from None

    def _status(self, sw: int) -> None:
        self.statusword = sw
        self.state = sw_state(sw)
        if self.state in ("FAULT", "FAULT REACTION ACTIVE"):
            self._fault(0x20000 | sw, f"statusword 0x{sw:04X}: {self.state}")
        elif self.enabled and self.state != "OPERATION ENABLED":
            self._fault(0x30000 | sw, f"drive left OPERATION ENABLED (statusword 0x{sw:04X}: {self.state})")

    def supervise(self, now: float) -> None:
        if self.enabled and now - self.last_heartbeat > self.hb_timeout:
            self._fault(0x8130, f"heartbeat lost (none for {now - self.last_heartbeat:.3f} s, "
                                f"limit {self.hb_timeout:.3f} s)")

    def torque_permille(self, tau: float) -> int:
        return int(round(self.units.motor_torque(tau) / self.rated * 1000.0))

    def command(self, tau: float) -> list[can.Message]:
        return [message(RPDO1 + self.node_id, encode_rpdo1(self.controlword, self.torque_permille(tau)))]

    def control(self, controlword: int) -> list[can.Message]:
        self.controlword = controlword
        return [message(RPDO1 + self.node_id, encode_rpdo1(controlword, 0))]

    def safe_frames(self) -> list[can.Message]:
        # Quick stop, then disable voltage; each is applied at a SYNC (sent by the bus).
        return self.control(CW_QUICK_STOP) + self.control(CW_DISABLE_VOLTAGE)

    def position_resolution(self) -> float:
        """Position step at the joint [rad] that the protocol can carry."""
        return 2 * math.pi / (self.cfg.cia402.counts_per_rev * self.cfg.gear_ratio)

    def torque_resolution(self) -> float:
        """Torque step at the joint [N m] that the protocol can carry."""
        return self.rated / 1000.0 * self.cfg.gear_ratio

    def frames_per_cycle(self) -> list[int]:
        out = [4, 8]  # RPDO1 out, TPDO1 in
        if self.vel_mapped:
            out.append(4)
        return out

    # SDO configuration written at bring-up: (index, sub, value, size)
    def configuration(self) -> list[tuple[int, int, int, int]]:
        n = self.node_id
        cfg = [(0x6060, 0, MODE_CST, 1), (0x1017, 0, self.cfg.cia402.heartbeat_ms, 2)]
        # RPDO1: controlword + target torque, synchronous
        cfg += [(0x1400, 1, 0x80000000 | (RPDO1 + n), 4), (0x1600, 0, 0, 1), (0x1600, 1, 0x60400010, 4),
                (0x1600, 2, 0x60710010, 4), (0x1600, 0, 2, 1), (0x1400, 2, 1, 1), (0x1400, 1, RPDO1 + n, 4)]
        # TPDO1: statusword + position actual + torque actual, on every SYNC
        cfg += [(0x1800, 1, 0x80000000 | (TPDO1 + n), 4), (0x1A00, 0, 0, 1), (0x1A00, 1, 0x60410010, 4),
                (0x1A00, 2, 0x60640020, 4), (0x1A00, 3, 0x60770010, 4), (0x1A00, 0, 3, 1), (0x1800, 2, 1, 1),
                (0x1800, 1, TPDO1 + n, 4)]
        if self.vel_mapped:
            cfg += [(0x1801, 1, 0x80000000 | (TPDO2 + n), 4), (0x1A01, 0, 0, 1), (0x1A01, 1, 0x606C0020, 4),
                    (0x1A01, 0, 1, 1), (0x1801, 2, 1, 1), (0x1801, 1, TPDO2 + n, 4)]
        return cfg


def sync_message() -> can.Message:
    return message(SYNC_ID, b"")


def nmt_message(command: int, node: int) -> can.Message:
    return message(NMT, bytes([command, node]))
