"""A simulated CiA 402 drive in Cyclic Synchronous Torque mode (the EPOS4/Elmo side of the wire).

CiA 301 communication: NMT states with boot-up, reset node (whole dictionary) and reset
communication (the 0x1000-0x1FFF area back to its power-on values); expedited SDO over a
small object dictionary with the CiA 301 rules for changing PDOs (a valid PDO's COB-ID,
mapping and timing are locked; mapping sub 0 first); four RPDOs and four TPDOs read from
that dictionary. RPDO transmission types 0-240 latch the data until the next SYNC, 254/255
apply it at once; RPDO deadline monitoring by the event timer (0x1400:5, EMCY 0x8250).
TPDO types 0 (on the SYNC after a change), 1-240 (every n-th SYNC, from the SYNC whose counter
equals the sync start value 0x1800:6 when 0x1019 is set, as CANopenNode does), 254/255 (on a
change of the mapped data, no more often than the inhibit time 0x1800:3, and at least every
event timer 0x1800:5). SYNC with the optional counter (0x1019; a SYNC of the wrong length is
not processed, EMCY 0x8240). Heartbeat producer (0x1017) and consumer (0x1016, EMCY 0x8130,
then the NMT reaction 0x1029:1). A communication error while enabled triggers the reaction
0x6007 (1 fault, 2 disable voltage, 3 quick stop). The 402 state machine is
drivers.cia402_states' table. canopen's BaseNode402 and its pdo API can master it.

Homing mode (CiA 402-2 / IEC 61800-7-201 section "Homing mode"; modes of operation 0x6060 = 6)
with the methods that do not move, 35 and 37 "homing on the current position" (35 is DSP 402
v2's number, 37 the later one): with 0x6098 set, in OPERATION ENABLED, a rising edge of
controlword bit 4 ("homing operation start") takes the present position as the home position;
the zero position is the home position plus the home offset 0x607C, so position actual 0x6064
reads -home offset there. Statusword bits 10 (target reached), 12 (homing attained) and 13
(homing error) follow the standard's table: 10 alone = not started, 10 + 12 = completed, 13 =
error. The drive holds the motor while enabled in homing mode (here: its brake stays engaged)
and produces torque in CST only. A reboot loses the home position (kept in RAM). SDO reads of
the actual values (0x6064, 0x606C, 0x6077) return the present values, as a drive does, also in
PRE-OPERATIONAL where no SYNC refreshes them. 0x608F position encoder resolution (increments per
motor revolution) and 0x6502 supported drive modes (homing, CST) describe it to a master.

Two encoders, as on a drive with a load-side (dual-loop) encoder input: position actual 0x6064 is
the motor encoder (the motor's angle before the cable, floor-quantised at 0x608F increments per
motor turn) and velocity actual 0x606C the motor's velocity; the joint encoder after the cable
(the plant's sensor model: its resolution is the plant's `sensor.bits` per joint turn) is the
first additional position actual value 0x60E4:1 (IEC 61800-7-201 / CiA 402 "Additional position
actual value", an ARRAY of INTEGER32, mappable). 0x60E4:1 is in the same increments as 0x6064
(0x608F increments per motor turn, i.e. 0x608F x gear per joint turn), as a dual-loop drive scales
its second encoder into the user position units through its gear factors; both then read in
motor increments and their difference is the cable's deflection x gear (a 17-bit joint encoder
behind a 10:1 gear moves 0x60E4:1 in steps of 10). Homing sets the zero of both at the present
pose: both read -home offset there.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import can

from drivers import cia402 as protocol
from drivers import cia402_states as states
from drivers.base import message

from .base import Twin

BOOT, PREOP, OPERATIONAL, STOPPED = 0x00, 0x7F, 0x05, 0x04
STATUS = {states.NOT_READY: 0x0000, states.SWITCH_ON_DISABLED: 0x0250, states.READY: 0x0231,
          states.SWITCHED_ON: 0x0233, states.OPERATION_ENABLED: 0x0237, states.QUICK_STOP_ACTIVE: 0x0217,
          states.FAULT_REACTION_ACTIVE: 0x021F, states.FAULT: 0x0218}
COMM_AREA = (0x1000, 0x2000)          # reset communication restores these indices
ABORT_MAPPING_LOCKED = 0x06010000     # unsupported access (CANopenNode's answer for a locked mapping)
ABORT_NOT_MAPPABLE, ABORT_PDO_TOO_LONG, ABORT_INCOMPATIBLE = 0x06040041, 0x06040042, 0x06040043
ABORT_RANGE, ABORT_STATE = 0x06090030, 0x08000022
ERR_GENERIC, ERR_COMMUNICATION = 0x01, 0x10    # error register 0x1001 bits
SUPPORTED_MODES = (protocol.MODE_HOMING, protocol.MODE_CST)
HOMING_CURRENT_POSITION = (35, 37)             # the homing methods that take the present position
ACTUALS = (0x6064, 0x606C, 0x6077, 0x60E4)     # read live over SDO
PDO_IDS = range(0x180, 0x580)                  # the default TPDO1-4 and RPDO1-4 COB-IDs of every node


def _pdo_types_ok(value: int) -> bool:
    return 0 <= value <= 240 or value in (254, 255)


def od_table(node: int, rated_mnm: int, counts_per_rev: int = 4096) -> dict[tuple[int, int], list]:
    """(index, sub) -> [value, size, signed, writable]. The drive's object dictionary at power-on."""
    od = _device_objects(node, rated_mnm, counts_per_rev)
    for s in range(1, 5):
        od[(0x1016, s)] = [0, 4, False, True]             # node id << 16 | time [ms]
    od.update(_pdo_objects(node))
    # factory mapping: RPDO1 = controlword + target torque, TPDO1 = statusword + position + torque
    od[(0x1600, 0)][0], od[(0x1600, 1)][0], od[(0x1600, 2)][0] = 2, 0x60400010, 0x60710010
    for s, value in enumerate((3, 0x60410010, 0x60640020, 0x60770010)):
        od[(0x1A00, s)][0] = value
    return od


def _device_objects(node: int, rated_mnm: int, counts_per_rev: int) -> dict[tuple[int, int], list]:
    """The communication profile's single objects and the drive profile's (CiA 301, CiA 402)."""
    return {
        (0x1000, 0): [0x00020192, 4, False, False],       # device type: CiA 402 servo
        (0x1001, 0): [0, 1, False, False],                # error register
        (0x1005, 0): [0x80, 4, False, True],              # COB-ID SYNC
        (0x1006, 0): [0, 4, False, True],                 # communication cycle period [us]
        (0x1014, 0): [0x80 + node, 4, False, False],      # COB-ID EMCY
        (0x1016, 0): [4, 1, False, False],                # consumer heartbeat time: entries
        (0x1017, 0): [100, 2, False, True],               # producer heartbeat time [ms]
        (0x1018, 0): [4, 1, False, False],
        (0x1018, 1): [0x000000FB, 4, False, False],       # vendor id (simulated)
        (0x1018, 2): [0x0000C402, 4, False, False],       # product code
        (0x1018, 3): [0x00010000, 4, False, False],       # revision
        (0x1018, 4): [0x00000000 + node, 4, False, False],  # serial
        (0x1019, 0): [0, 1, False, True],                 # synchronous counter overflow value
        (0x1029, 0): [1, 1, False, False],                # error behaviour: entries
        (0x1029, 1): [0, 1, False, True],                 # communication error: 0 pre-op, 1 no change, 2 stopped
        (0x603F, 0): [0, 2, False, False],                # error code
        (0x6007, 0): [1, 2, True, True],                  # abort connection option code: 1 fault
        (0x6040, 0): [0, 2, False, True],                 # controlword
        (0x6041, 0): [0, 2, False, False],                # statusword
        (0x6060, 0): [0, 1, True, True],                  # modes of operation
        (0x6061, 0): [0, 1, True, False],                 # modes of operation display
        (0x6064, 0): [0, 4, True, False],                 # position actual: the motor encoder
        (0x606C, 0): [0, 4, True, False],                 # velocity actual
        (0x6071, 0): [0, 2, True, True],                  # target torque [per mille]
        (0x6072, 0): [3000, 2, False, True],              # max torque [per mille]
        (0x6076, 0): [rated_mnm, 4, False, False],        # rated torque [mN m]
        (0x6077, 0): [0, 2, True, False],                 # torque actual [per mille]
        (0x607C, 0): [0, 4, True, True],                  # home offset [increments]
        (0x608F, 0): [2, 1, False, False],                # position encoder resolution: entries
        (0x608F, 1): [counts_per_rev, 4, False, False],   # encoder increments
        (0x608F, 2): [1, 4, False, False],                # per motor revolutions
        (0x6098, 0): [0, 1, True, True],                  # homing method (0: none)
        (0x60E4, 0): [1, 1, False, False],                # additional position actual value: entries
        (0x60E4, 1): [0, 4, True, False],                 # the joint encoder [0x6064's increments]
        (0x6502, 0): [(1 << 5) | (1 << 9), 4, False, False],   # supported drive modes: homing, CST
    }


def _pdo_objects(node: int) -> dict[tuple[int, int], list]:
    """Four RPDOs and four TPDOs: communication parameters and (empty) mappings; PDO1 enabled."""
    od: dict[tuple[int, int], list] = {}
    for i in range(4):
        od[(0x1400 + i, 0)] = [5, 1, False, False]
        od[(0x1400 + i, 1)] = [(0x200 + 0x100 * i + node) | (0 if i == 0 else 0x80000000), 4, False, True]
        od[(0x1400 + i, 2)] = [1, 1, False, True]         # transmission type
        od[(0x1400 + i, 5)] = [0, 2, False, True]         # event timer: deadline monitoring [ms]
        od[(0x1800 + i, 0)] = [6, 1, False, False]
        od[(0x1800 + i, 1)] = [(0x180 + 0x100 * i + node) | (0 if i == 0 else 0x80000000), 4, False, True]
        od[(0x1800 + i, 2)] = [1, 1, False, True]         # transmission type
        od[(0x1800 + i, 3)] = [0, 2, False, True]         # inhibit time [100 us]
        od[(0x1800 + i, 5)] = [0, 2, False, True]         # event timer [ms]
        od[(0x1800 + i, 6)] = [0, 1, False, True]         # SYNC start value
        od[(0x1600 + i, 0)] = [0, 1, False, True]
        od[(0x1A00 + i, 0)] = [0, 1, False, True]
        for s in range(1, 9):
            od[(0x1600 + i, s)] = [0, 4, False, True]
            od[(0x1A00 + i, s)] = [0, 4, False, True]
    return od


# One mapped object of a PDO: (its dictionary entry or None, size [bytes], signed, lo, hi)
Mapped = tuple[list | None, int, bool, int, int]
_FORMATS = {(1, False): "B", (2, False): "H", (4, False): "I", (1, True): "b", (2, True): "h", (4, True): "i"}


def _packer(mapped: tuple[Mapped, ...]) -> str | None:
    """A PDO's mapping as one little-endian struct format, so the cyclic path packs and unpacks it
    in one call (struct caches the compiled format; a format string, unlike a Struct, keeps the
    twin copyable); None when a dummy entry or an odd size needs the general path."""
    if any(entry is None or (size, signed) not in _FORMATS for entry, size, signed, _, _ in mapped):
        return None
    return "<" + "".join(_FORMATS[(size, signed)] for _, size, signed, _, _ in mapped)


@dataclass(frozen=True)
class _TpdoConfig:
    """A valid TPDO as its communication and mapping parameters say (cached, see _derive)."""

    i: int
    cob: int
    kind: int                        # transmission type
    start: int                       # SYNC start value
    inhibit: float                   # [s]
    timer: float                     # event timer [s]
    mapped: tuple[Mapped, ...]
    packer: str | None               # the mapping as one struct format (None: a dummy entry in it)


@dataclass
class _TpdoState:
    """Run-time state of one TPDO (reset when it becomes valid, on NMT start and at power-on)."""

    count: int = 255                 # CANopenNode's syncCounter: 255 not started, 254 waiting for the start value
    last: bytes | None = None        # the data last sent (change detection)
    last_tx: float = -math.inf       # when it was last sent (inhibit time, event timer)


@dataclass
class _RpdoState:
    latched: bytes | None = None     # synchronous data waiting for the next SYNC
    last_rx: float | None = None     # deadline monitoring starts with the first RPDO
    timed_out: bool = False


class Cia402Twin(Twin):
    protocol = "cia402"

    @property
    def torque_enabled(self) -> bool:
        # torque in CST only: enabled in homing mode the drive holds the motor still
        return self.state in states.TORQUE_STATES and self._e_mode[0] == protocol.MODE_CST


    def state_parts(self) -> list[str]:
        return [f"state {self.state}"]

    def __init__(self, joint, send):
        super().__init__(joint, send)
        o = self.cfg.cia402
        self.rated = o.rated_torque
        self.counts_per_rad = o.counts_per_rev / (2 * math.pi)
        self.vel_per_rad_s = 60.0 / (2 * math.pi) * o.velocity_units_per_rpm
        self.od = self._factory()
        self.nmt = BOOT
        self.state = states.NOT_READY
        self._cw_prev = 0
        self._last_hb = -math.inf
        self.position_origin = 0      # increments subtracted from the motor encoder: set by homing
        self.joint_origin = 0         # and from the joint encoder (0x60E4:1)
        self.homing = "idle"          # idle, attained, error
        self._reset_comm_state()
        self._derive()

    def _factory(self) -> dict[tuple[int, int], list]:
        return od_table(self.node_id, int(round(self.rated * 1000)), self.cfg.cia402.counts_per_rev)

    def _reset_comm_state(self) -> None:
        self._tpdo = [_TpdoState() for _ in range(4)]
        self._rpdo = [_RpdoState() for _ in range(4)]
        self._hb_seen: dict[int, float] = {}          # consumer: producer node -> last heartbeat
        self._hb_lost: set[int] = set()
        self._sync_error = False
        self.sync_counter: int | None = None          # counter byte of the last SYNC (None: no counter)
        self.syncs = 0

    # ------------------------------------------------------------ object dictionary
    def _get(self, index: int, sub: int) -> int:
        return self.od[(index, sub)][0]

    def _derive(self) -> None:
        """Cache what every frame needs from the communication area (SYNC id, PDO ids, mappings,
        timers, heartbeat consumers); redone after each write to it and each reset, so the cyclic
        path reads no dictionary entry it does not move."""
        g = self._get
        self._sync_cob = g(0x1005, 0) & 0x7FF
        self._overflow = g(0x1019, 0)
        self._rpdo_of_cob = {g(0x1400 + i, 1) & 0x7FF: i for i in range(4) if not g(0x1400 + i, 1) >> 31}
        self._rpdo_mapped = [self._mapped(0x1600 + i) for i in range(4)]
        self._rpdo_len = [sum(m[1] for m in mapped) for mapped in self._rpdo_mapped]
        self._rpdo_struct = [_packer(mapped) for mapped in self._rpdo_mapped]
        self._rpdo_sync = [g(0x1400 + i, 2) <= 240 for i in range(4)]
        self._rpdo_timers = [(i, g(0x1400 + i, 5) / 1000.0) for i in range(4) if g(0x1400 + i, 5)]
        tpdos = [_TpdoConfig(i, g(0x1800 + i, 1) & 0x7FF, g(0x1800 + i, 2), g(0x1800 + i, 6),
                             g(0x1800 + i, 3) * 100e-6, g(0x1800 + i, 5) / 1000.0, mapped, _packer(mapped))
                 for i in range(4) if not g(0x1800 + i, 1) >> 31 for mapped in (self._mapped(0x1A00 + i),)]
        self._sync_tpdos = [p for p in tpdos if p.kind <= 240]
        self._event_tpdos_cfg = [p for p in tpdos if p.kind >= 254]
        self._consumers = [((v >> 16) & 0x7F, (v & 0xFFFF) / 1000.0)
                           for v in (g(0x1016, s) for s in range(1, 5)) if (v >> 16) & 0x7F and v & 0xFFFF]
        self._timed = bool(self._rpdo_timers or self._consumers)
        od = self.od
        self._controlword_entry = od[(0x6040, 0)]
        # the manufacturer and device profile entries the cyclic path moves (replaced only by a reboot)
        self._e_mode = od[(0x6061, 0)]
        self._e_status = od[(0x6041, 0)]
        self._e_target, self._e_max = od[(0x6071, 0)], od[(0x6072, 0)]
        self._e_pos, self._e_vel, self._e_tq = od[(0x6064, 0)], od[(0x606C, 0)], od[(0x6077, 0)]
        self._e_joint = od.get((0x60E4, 1), [0, 4, True, False])    # a drive without the input: nowhere
        self._e_hb = od[(0x1017, 0)]
        self._steady: tuple[int, str, int, str] | None = None   # see _controlword

    def _mapped(self, map_index: int) -> tuple[Mapped, ...]:
        out = []
        for s in range(1, self._get(map_index, 0) + 1):
            m = self._get(map_index, s)
            size = (m & 0xFF) // 8
            entry = self.od.get((m >> 16, (m >> 8) & 0xFF))
            signed = bool(entry and entry[2])
            lo, hi = (-(1 << (8 * size - 1)), (1 << (8 * size - 1)) - 1) if signed else (0, (1 << 8 * size) - 1)
            out.append((entry, size, signed, lo, hi))
        return tuple(out)

    def _set_status(self, state: str) -> None:
        self.state = state
        sw = STATUS[state]
        if self._e_mode[0] == protocol.MODE_HOMING:     # the homing mode's own bits
            sw |= {"idle": protocol.SW_TARGET_REACHED, "error": protocol.SW_HOMING_ERROR | protocol.SW_TARGET_REACHED,
                   "attained": protocol.SW_TARGET_REACHED | protocol.SW_HOMING_ATTAINED}[self.homing]
        self._e_status[0] = sw

    def power_on(self, t: float) -> None:
        """Boot-up frame, then PRE-OPERATIONAL; the 402 machine goes to SWITCH ON DISABLED."""
        self.nmt = BOOT
        self.send(message(protocol.HEARTBEAT + self.node_id, [BOOT]))
        self.nmt = PREOP
        self._set_status(states.next_state(states.NOT_READY, "automatic"))
        self.torque_motor = 0.0
        self._reset_comm_state()
        self._last_hb = t

    def reboot(self, t: float) -> None:
        """A drive that resets (brown-out, watchdog): boot-up mid-run, torque off, its RAM configuration lost."""
        self.od = self._factory()
        self.position_origin = self.joint_origin = 0
        self.homing = "idle"
        self._derive()
        self.power_on(t)

    def inject_fault(self, t: float, code: int = 0x2310) -> None:
        self._enter_fault(code)

    def _enter_fault(self, code: int, register: int = ERR_GENERIC) -> None:
        if self.state == states.FAULT:
            return
        self.torque_motor = 0.0
        self._set_status(states.next_state(states.FAULT_REACTION_ACTIVE, "automatic"))
        self.od[(0x603F, 0)][0] = code
        self.od[(0x1001, 0)][0] |= register
        self._emcy(code)

    def _emcy(self, code: int) -> None:
        if self.nmt in (PREOP, OPERATIONAL):
            self.send(message(self.od[(0x1014, 0)][0] & 0x7FF, protocol.encode_emcy(code, self.od[(0x1001, 0)][0])))

    def _comm_error(self, code: int) -> None:
        """A heartbeat or RPDO timeout: EMCY, and while the drive produces torque the 0x6007 reaction."""
        if not self.torque_enabled:
            self.od[(0x1001, 0)][0] |= ERR_COMMUNICATION
            self._emcy(code)
            return
        reaction = self._get(0x6007, 0)
        if reaction == 1:
            self._enter_fault(code, ERR_GENERIC | ERR_COMMUNICATION)
            return
        self.od[(0x1001, 0)][0] |= ERR_COMMUNICATION
        self._emcy(code)
        if reaction == 2:
            self._set_status(states.next_state(self.state, states.DISABLE_VOLTAGE))
        elif reaction == 3:
            self._set_status(states.next_state(self.state, states.QUICK_STOP))
        self._apply_torque()

    def last_command_rx(self) -> float | None:
        """The RPDO deadline (0x1400:5) runs from each RPDO's last reception."""
        seen = [st.last_rx for st in self._rpdo if st.last_rx is not None]
        return max(seen) if seen else None

    # ------------------------------------------------------------ frames
    def receive(self, msg: can.Message, t: float) -> None:
        if self.deaf or msg.is_extended_id or msg.is_remote_frame:
            return
        arb, n = msg.arbitration_id, self.node_id
        self.last_rx = t
        if arb == self._sync_cob:
            self.frames_in += 1
            self._sync(bytes(msg.data), t)
            return
        rpdo = self._rpdo_of_cob.get(arb)
        if rpdo is not None:
            if self.nmt == OPERATIONAL:
                self.frames_in += 1
                self._rpdo_received(rpdo, bytes(msg.data), t)
            return
        if arb in PDO_IDS:
            return                                    # another node's PDO (the bulk of a bus's frames)
        data = bytes(msg.data)
        if arb == protocol.NMT:
            self.frames_in += 1
            if len(data) == 2 and data[1] in (0, n):
                self._nmt(data[0], t)
        elif arb == protocol.SDO_RX + n:
            self.frames_in += 1
            self._sdo(data)
        elif protocol.HEARTBEAT < arb <= protocol.HEARTBEAT + 0x7F and len(data) == 1:
            producer = arb - protocol.HEARTBEAT
            self._hb_seen[producer] = t              # a consumer watches it from its first heartbeat
            self._hb_lost.discard(producer)

    def passive(self, msg: can.Message) -> bool:
        """on_frame's branches that touch neither the encoder nor the torque: a synchronous RPDO
        of the right length (latched until the SYNC), another node's PDO, a heartbeat, a frame not
        heard."""
        if self.deaf or msg.is_extended_id or msg.is_remote_frame:
            return True
        arb = msg.arbitration_id
        if arb == self._sync_cob:
            return False
        rpdo = self._rpdo_of_cob.get(arb)
        if rpdo is not None:
            return self.nmt != OPERATIONAL or (self._rpdo_sync[rpdo] and len(msg.data) == self._rpdo_len[rpdo])
        if arb in PDO_IDS:
            return True
        return protocol.HEARTBEAT < arb <= protocol.HEARTBEAT + 0x7F and len(msg.data) == 1

    def _nmt(self, cmd: int, t: float) -> None:
        if cmd == protocol.NMT_START:
            if self.nmt != OPERATIONAL:
                self._tpdo = [_TpdoState() for _ in range(4)]
                self._rpdo = [_RpdoState() for _ in range(4)]
            self.nmt = OPERATIONAL
        elif cmd == protocol.NMT_STOP:
            self.nmt = STOPPED
        elif cmd == protocol.NMT_PREOP:
            self.nmt = PREOP
        elif cmd == protocol.NMT_RESET_NODE:
            self.reboot(t)
            return
        elif cmd == protocol.NMT_RESET_COMM:
            self._reset_communication(t)
            return
        if self.nmt != OPERATIONAL:
            self.torque_motor = 0.0
        self.send(message(protocol.HEARTBEAT + self.node_id, [self.nmt]))

    def _reset_communication(self, t: float) -> None:
        """CiA 301: the communication area (0x1000-0x1FFF) returns to its power-on values, then boot-up."""
        factory = self._factory()
        for key, entry in factory.items():
            if COMM_AREA[0] <= key[0] < COMM_AREA[1]:
                self.od[key] = entry
        self._derive()
        if self.torque_enabled:
            self._comm_error(0x8100)          # 0x6007 lists reset communication among its events
        self.nmt = BOOT
        self.send(message(protocol.HEARTBEAT + self.node_id, [BOOT]))
        self.nmt = PREOP
        self.torque_motor = 0.0
        self._reset_comm_state()
        self._last_hb = t

    # ------------------------------------------------------------ SDO server (expedited)
    def _sdo(self, data: bytes) -> None:
        n = self.node_id
        if len(data) != 8 or self.nmt not in (PREOP, OPERATIONAL):
            return
        cmd, index, sub = struct.unpack_from("<BHB", data)
        ccs = cmd >> 5

        def abort(code: int) -> None:
            self.send(message(protocol.SDO_TX + n, struct.pack("<BHBI", 0x80, index, sub, code)))

        if (index, sub) not in self.od:
            abort(0x06090011 if any(k[0] == index for k in self.od) else 0x06020000)
            return
        entry = self.od[(index, sub)]
        if ccs == 2:       # upload (read)
            if index in ACTUALS:
                self._update_actuals()
            value, size, signed, _ = entry
            raw = int(value).to_bytes(size, "little", signed=signed and value < 0)
            self.send(message(protocol.SDO_TX + n, struct.pack("<BHB", 0x43 | ((4 - size) << 2), index, sub)
                              + raw.ljust(4, b"\0")))
        elif ccs == 1:     # download (write), expedited only
            if not cmd & 0x02:
                abort(0x05040001)
                return
            size = 4 - ((cmd >> 2) & 0x3) if cmd & 0x01 else entry[1]
            if not entry[3]:
                abort(0x06010002)
                return
            if size != entry[1]:
                abort(0x06070010)
                return
            value = int.from_bytes(data[4:4 + size], "little", signed=entry[2])
            refused = self._write(index, sub, value)
            if refused:
                abort(refused)
                return
            if COMM_AREA[0] <= index < COMM_AREA[1]:
                self._derive()
            self.send(message(protocol.SDO_TX + n, struct.pack("<BHB", 0x60, index, sub) + b"\0\0\0\0"))
        else:
            abort(0x05040001)

    def _write(self, index: int, sub: int, value: int) -> int:
        """Store an SDO write, or refuse it with an abort code (CiA 301 rules for PDOs, SYNC, heartbeat)."""
        entry = self.od[(index, sub)]
        if 0x1400 <= index <= 0x1403 or 0x1800 <= index <= 0x1803:
            valid = not self._get(index, 1) >> 31
            if sub == 1 and valid and not value >> 31 and (value & 0x7FF) != (self._get(index, 1) & 0x7FF):
                return ABORT_RANGE                    # a valid PDO's COB-ID cannot change
            if sub == 2 and not _pdo_types_ok(value):
                return ABORT_RANGE
            if sub in (3, 6) and valid and index >= 0x1800:
                return ABORT_RANGE                    # inhibit time, sync start: only while invalid
            if sub == 6 and value > 240:
                return ABORT_RANGE
            entry[0] = value
            if sub == 1 and valid != (not value >> 31):     # becomes valid (or invalid): start over
                if index >= 0x1800:
                    self._tpdo[index - 0x1800] = _TpdoState()
                else:
                    self._rpdo[index - 0x1400] = _RpdoState()
            return 0
        if 0x1600 <= index <= 0x1603 or 0x1A00 <= index <= 0x1A03:
            return self._write_mapping(index, sub, value)
        if index == 0x1019:
            if self._get(0x1006, 0):
                return ABORT_STATE                    # only with no communication cycle period
            if value == 1 or value > 240:
                return ABORT_RANGE
        elif index == 0x1016:
            node, ms = (value >> 16) & 0x7F, value & 0xFFFF
            for s in range(1, 5):
                other = self._get(0x1016, s)
                if s != sub and node and ms and (other >> 16) & 0x7F == node and other & 0xFFFF:
                    return ABORT_INCOMPATIBLE         # one producer, one entry
            self._hb_seen.pop((entry[0] >> 16) & 0x7F, None)     # monitoring restarts at its next heartbeat
            self._hb_seen.pop(node, None)
        elif index == 0x6007 and not -1 <= value <= 3:
            return ABORT_RANGE
        elif index == 0x6098 and value not in (0, *HOMING_CURRENT_POSITION):
            return ABORT_RANGE                        # a method this drive does not implement
        elif index == 0x1029 and value > 2:
            return ABORT_RANGE
        if index == 0x6040:
            self._controlword(value)
        elif index == 0x6060:
            entry[0] = value
            if value in SUPPORTED_MODES:
                self.od[(0x6061, 0)][0] = value
                self._set_status(self.state)
        else:
            entry[0] = value
        return 0

    def _write_mapping(self, index: int, sub: int, value: int) -> int:
        comm = index - 0x200                         # 0x1600 -> 0x1400, 0x1A00 -> 0x1800
        if not self._get(comm, 1) >> 31:
            return ABORT_MAPPING_LOCKED              # the PDO must be invalid to change its mapping
        if sub == 0:
            if value > 8:
                return ABORT_RANGE
            bits = sum(self._get(index, s) & 0xFF for s in range(1, value + 1))
            if bits > 64:
                return ABORT_PDO_TOO_LONG
            self.od[(index, 0)][0] = value
            return 0
        if self._get(index, 0):
            return ABORT_MAPPING_LOCKED              # sub 0 goes to 0 first (CiA 301)
        obj = self.od.get((value >> 16, (value >> 8) & 0xFF))
        if value and (obj is None or obj[1] * 8 != value & 0xFF or (index < 0x1A00 and not obj[3])):
            return ABORT_NOT_MAPPABLE
        self.od[(index, sub)][0] = value
        return 0

    # ------------------------------------------------------------ PDOs
    def _rpdo_received(self, i: int, data: bytes, t: float) -> None:
        need = self._rpdo_len[i]
        if len(data) < need:
            self._enter_fault(0x8210)                 # PDO not processed due to length error
            return
        if len(data) > need:
            self._enter_fault(0x8220)                 # PDO length exceeded
            return
        st = self._rpdo[i]
        st.last_rx, st.timed_out = t, False
        if self._rpdo_sync[i]:
            st.latched = data                         # synchronous: applied at the next SYNC
        else:
            self._apply_rpdo(i, data)

    def _sync(self, data: bytes, t: float) -> None:
        overflow = self._overflow
        if len(data) != (1 if overflow else 0):
            if not self._sync_error and self.nmt in (PREOP, OPERATIONAL):
                self._emcy(0x8240)                    # unexpected SYNC data length: not processed
            self._sync_error = True
            return
        self._sync_error = False
        self.syncs += 1
        self.sync_counter = data[0] if overflow else None
        if self.nmt != OPERATIONAL:
            return
        for i, st in enumerate(self._rpdo):
            if st.latched is not None:
                self._apply_rpdo(i, st.latched)
                st.latched = None
        if not self._sync_tpdos:
            return
        self._update_actuals()
        for cfg in self._sync_tpdos:
            tp = self._tpdo[cfg.i]
            if cfg.kind == 0:
                packed = self._pack(cfg.mapped, cfg.packer)
                if packed != tp.last:                 # synchronous acyclic: after a change
                    self._transmit(cfg, packed, t)
                continue
            if tp.count == 255:
                tp.count = 254 if overflow and cfg.start else cfg.kind
            if tp.count == 254:
                if self.sync_counter == cfg.start:
                    tp.count = cfg.kind
                    self._transmit(cfg, self._pack(cfg.mapped, cfg.packer), t)
            else:
                tp.count -= 1
                if tp.count == 0:
                    tp.count = cfg.kind
                    self._transmit(cfg, self._pack(cfg.mapped, cfg.packer), t)

    def _transmit(self, cfg: _TpdoConfig, packed: bytes, t: float) -> None:
        tp = self._tpdo[cfg.i]
        tp.last, tp.last_tx = packed, t
        self.send(message(cfg.cob, packed))

    def _event_tpdos(self, t: float) -> None:
        """Types 254/255: sent on a change of the mapped data (inhibit time permitting) or by the event timer."""
        if self.nmt != OPERATIONAL:
            return
        for cfg in self._event_tpdos_cfg:
            tp = self._tpdo[cfg.i]
            packed = self._pack(cfg.mapped, cfg.packer)
            due = packed != tp.last or (cfg.timer > 0 and t - tp.last_tx >= cfg.timer - 1e-9)
            if due and t - tp.last_tx >= cfg.inhibit - 1e-9:
                self._transmit(cfg, packed, t)

    def _apply_rpdo(self, i: int, data: bytes) -> None:
        packer = self._rpdo_struct[i]
        if packer is not None:                        # the length was checked on reception
            cw_entry = self._controlword_entry
            for (entry, _, _, _, _), value in zip(self._rpdo_mapped[i], struct.unpack(packer, data), strict=True):
                if entry is cw_entry:
                    self._controlword(value)
                else:
                    entry[0] = value                  # type: ignore[index]  # no dummy entry (_packer)
            self._apply_torque()
            return
        offset = 0
        for entry, size, signed, _, _ in self._rpdo_mapped[i]:
            chunk = data[offset:offset + size]
            offset += size
            if entry is None:
                continue
            value = int.from_bytes(chunk, "little", signed=signed)
            if entry is self._controlword_entry:
                self._controlword(value)
            else:
                entry[0] = value
        self._apply_torque()

    @staticmethod
    def _pack(mapped: tuple[Mapped, ...], packer: str | None = None) -> bytes:
        if packer is not None:
            try:
                return struct.pack(packer, *[entry[0] for entry, _, _, _, _ in mapped])   # type: ignore[index]
            except struct.error:
                pass                                  # a value out of its type's range: saturated below
        out = bytearray()
        for entry, size, signed, lo, hi in mapped:
            value = entry[0] if entry is not None else 0
            out += min(max(value, lo), hi).to_bytes(size, "little", signed=signed)
        return bytes(out)

    def _encoders(self) -> tuple[int, int]:
        """(motor encoder, joint encoder) in increments of 0x608F per motor turn, before the home."""
        cpr = self.counts_per_rad
        return (int(math.floor(self.motor_shaft_angle() * cpr)), int(math.floor(self.motor_angle() * cpr)))

    def _update_actuals(self) -> None:
        motor, joint = self._encoders()
        self._e_pos[0] = motor - self.position_origin
        self._e_joint[0] = joint - self.joint_origin
        self._e_vel[0] = int(round(self.motor_shaft_velocity() * self.vel_per_rad_s))
        self._e_tq[0] = int(round(self.torque_motor / self.rated * 1000.0))

    # ------------------------------------------------------------ the 402 state machine
    def _controlword(self, cw: int) -> None:
        mode = self._e_mode[0]
        if cw == self._cw_prev and self._steady == (cw, self.state, mode, self.homing):
            self._apply_torque()   # the same command again in the state it left unchanged: nothing else changes
            return
        self._controlword_entry[0] = cw
        previous = self._cw_prev
        command = states.decode_command(cw, previous)
        self._cw_prev = cw
        before = self.state
        new = states.next_state(before, command)
        if new == states.OPERATION_ENABLED and self.state != new and mode not in SUPPORTED_MODES:
            new = self.state                          # this drive runs CST and homing only
        if self.state == states.FAULT and new != states.FAULT:
            self.od[(0x603F, 0)][0] = 0
            self.od[(0x1001, 0)][0] = 0
            self._emcy(0)                             # error reset
        self.state = new
        if mode == protocol.MODE_HOMING and new == states.OPERATION_ENABLED and cw & protocol.CW_HOMING_START \
                and not previous & protocol.CW_HOMING_START:
            self._home()
        self._set_status(new)
        self._apply_torque()
        # decode_command(cw, cw) has no edges: applied again it is the same command
        self._steady = (cw, new, mode, self.homing) if cw == previous and new == before else None

    def _home(self) -> None:
        """Homing operation start: methods 35/37 take the present position as the home position."""
        if self._get(0x6098, 0) not in HOMING_CURRENT_POSITION:
            self.homing = "error"
            return
        motor, joint = self._encoders()
        offset = self._get(0x607C, 0)                 # zero position = home position + home offset
        self.position_origin, self.joint_origin = motor + offset, joint + offset
        self.homing = "attained"
        self._update_actuals()

    def _apply_torque(self) -> None:
        if self.torque_enabled:
            lim = self._e_max[0]
            tq = max(-lim, min(lim, self._e_target[0]))
            self.torque_motor = tq / 1000.0 * self.rated
        else:
            self.torque_motor = 0.0                   # quick stop / disabled: torque off

    # ------------------------------------------------------------ time
    def _timers(self, t: float) -> None:
        """Deadline monitoring (RPDO event timer) and the heartbeat consumer, at a period boundary t
        (so a timeout is seen at most one control period late)."""
        if self.nmt == OPERATIONAL:
            for i, timer in self._rpdo_timers:
                st = self._rpdo[i]
                if st.last_rx is not None and not st.timed_out and t - st.last_rx > timer + 1e-9:
                    st.timed_out = True
                    self._comm_error(0x8250)          # RPDO timeout
        if self.nmt in (PREOP, OPERATIONAL, STOPPED):
            for node, timer in self._consumers:
                seen = self._hb_seen.get(node)
                if seen is not None and node not in self._hb_lost and t - seen > timer + 1e-9:
                    self._hb_lost.add(node)
                    self._comm_error(0x8130)          # heartbeat consumer: the master is gone
                    behaviour = self._get(0x1029, 1)
                    if behaviour == 0 and self.nmt == OPERATIONAL:
                        self._nmt(protocol.NMT_PREOP, t)
                    elif behaviour == 2:
                        self._nmt(protocol.NMT_STOP, t)

    def tick(self, t: float, q: float, qd: float) -> None:
        super().tick(t, q, qd)
        if self._timed:
            self._timers(t)
        if self._event_tpdos_cfg:
            self._update_actuals()
            self._event_tpdos(t)
        hb = self._e_hb[0] / 1000.0
        if hb > 0 and self.nmt != BOOT and t - self._last_hb >= hb - 1e-9:
            self._last_hb = t
            self.send(message(protocol.HEARTBEAT + self.node_id, [self.nmt]))

    # ------------------------------------------------------------ what fault injection needs to know
    def feedback_ids(self) -> frozenset[int]:
        return frozenset({self.od[(0x1800, 1)][0] & 0x7FF})

    def garbage_payload(self, data: bytes) -> bytes:
        return data[:2] + (0x7FFFFFFF).to_bytes(4, "little", signed=True) + data[6:]   # position at +i32 max

    def position_step(self) -> float:
        return 2 * math.pi / (self.cfg.cia402.counts_per_rev * self.cfg.gear_ratio)


NAMES = {0x6040: "Controlword", 0x6041: "Statusword", 0x6060: "Modes of operation",
         0x6061: "Modes of operation display", 0x6064: "Position actual value", 0x606C: "Velocity actual value",
         0x6071: "Target torque", 0x6072: "Max torque", 0x6076: "Motor rated torque", 0x6077: "Torque actual value",
         0x1000: "Device type", 0x1001: "Error register", 0x1005: "COB-ID SYNC message",
         0x1006: "Communication cycle period", 0x1014: "COB-ID EMCY", 0x1016: "Consumer heartbeat time",
         0x1017: "Producer heartbeat time", 0x1019: "Synchronous counter overflow value", 0x1029: "Error behavior",
         0x603F: "Error code", 0x6007: "Abort connection option code", 0x607C: "Home offset",
         0x60E4: "Additional position actual value",
         0x608F: "Position encoder resolution", 0x6098: "Homing method", 0x6502: "Supported drive modes"}


def object_dictionary(node: int, rated_mnm: int = 1000):
    """A canopen ObjectDictionary matching the twin, for third-party masters (tests, bench)."""
    import canopen  # noqa: PLC0415 - an optional extra (bench, tests)
    from canopen.objectdictionary import ODRecord, ODVariable, datatypes  # noqa: PLC0415

    types = {(1, False): datatypes.UNSIGNED8, (2, False): datatypes.UNSIGNED16, (4, False): datatypes.UNSIGNED32,
             (1, True): datatypes.INTEGER8, (2, True): datatypes.INTEGER16, (4, True): datatypes.INTEGER32}
    od = canopen.ObjectDictionary()
    table = od_table(node, rated_mnm)
    by_index: dict[int, list[int]] = {}
    for (i, s) in table:
        by_index.setdefault(i, []).append(s)
    for index, subs in sorted(by_index.items()):
        if subs == [0]:
            value, size, signed, writable = table[(index, 0)]
            var = ODVariable(NAMES.get(index, f"Object {index:04X}"), index, 0)
            var.data_type = types[(size, signed)]
            var.access_type = "rw" if writable else "ro"
            var.default = value
            od.add_object(var)
            continue
        rec = ODRecord(NAMES.get(index, f"Object {index:04X}"), index)
        for s in sorted(subs):
            value, size, signed, writable = table[(index, s)]
            var = ODVariable(f"Sub {s}" if s else "Number of entries", index, s)
            var.data_type = types[(size, signed)]
            var.access_type = "rw" if writable else "ro"
            var.default = value
            rec.add_member(var)
        od.add_object(rec)
    return od
