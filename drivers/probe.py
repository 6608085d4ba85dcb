"""`cdr-rt probe`: which drives answer on a bus, and what state they are in; and per joint of a robot
file, what its drive says about itself against what the robot file says (`cdr-rt inspect`).

Passive first: CiA 402 heartbeats / boot-ups and ODrive heartbeats are listened for;
each CANopen node found is asked its identity (SDO 0x1018) and statusword. MIT motors
only answer when spoken to, and their ids overlap ODrive node 0's command ids, so they
are queried (with the harmless exit-motor-mode frame) only for the ids given.

`probe_joint` reads one configured joint's drive through its driver and the session's link
(bring-up, nothing enabled): identity, firmware, state, errors, encoder resolution and rated
torque where the protocol can tell, each read-back checked against the robot file. What a
protocol cannot report over CAN (an MIT motor's firmware, an ODrive's encoder resolution) is
said to be unknown, never assumed.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from typing import Any

import can

from . import cia402, mit, odrive
from . import cia402_states as states
from .base import BringupError, Driver, Link


@dataclass
class Found:
    protocol: str
    node_id: int
    state: str
    errors: str = "none"
    details: dict = field(default_factory=dict)

    def __str__(self) -> str:
        extra = " ".join(f"{k}={v}" for k, v in self.details.items())
        line = f"{self.protocol:7s} node {self.node_id:3d}  state {self.state:26s} errors {self.errors}  {extra}"
        return line.rstrip()

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _collect(bus: can.BusABC, seconds: float, sleep=None) -> list[can.Message]:
    out = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        msg = bus.recv(0.01)
        if msg is not None:
            out.append(msg)
        elif sleep is not None:
            sleep()
    return out


def asked_ids(drivers: Iterable[Driver]) -> list[int]:
    """The node ids among a bus's drivers that `probe` must ask (`mit_ids`): an MIT motor sends
    nothing until it is spoken to."""
    return sorted(d.node_id for d in drivers if isinstance(d, mit.MitDriver))


def probe(bus: can.BusABC, listen: float = 0.5, mit_ids: list[int] | None = None,
          mit_ranges: mit.Ranges | None = None) -> list[Found]:
    found: dict[tuple[str, int], Found] = {}
    for msg in _collect(bus, listen):
        arb, d = msg.arbitration_id, bytes(msg.data)
        if msg.is_extended_id:
            continue
        if cia402.HEARTBEAT < arb <= cia402.HEARTBEAT + 0x7F and len(d) == 1:
            node = arb - cia402.HEARTBEAT
            found[("cia402", node)] = Found("cia402", node, "NMT " + cia402.NMT_STATES.get(d[0] & 0x7F, hex(d[0])))
        elif arb & 0x1F == odrive.HEARTBEAT and len(d) == 8 and arb >> 5 <= 0x3F:
            err, st = odrive.decode_heartbeat(d)
            found[("odrive", arb >> 5)] = Found("odrive", arb >> 5, odrive.AXIS_STATES.get(st, str(st)),
                                                odrive.error_names(err))
    for (proto, node), f in list(found.items()):
        if proto != "cia402":
            continue
        for index, sub, key in ((0x1018, 1, "vendor"), (0x1018, 2, "product"), (0x1018, 3, "revision"),
                                (0x1018, 4, "serial"), (0x6041, 0, "statusword"), (0x603F, 0, "error_code")):
            bus.send(cia402.sdo_upload(node, index, sub))
            for msg in _collect(bus, 0.1):
                if msg.arbitration_id == cia402.SDO_TX + node and len(msg.data) == 8:
                    kind, i, s, val = cia402.decode_sdo_response(bytes(msg.data))
                    if (i, s) == (index, sub) and kind == "upload":
                        f.details[key] = f"0x{val:X}"
                        break
        if "statusword" in f.details:
            sw = int(f.details["statusword"], 16)
            f.state += ", " + cia402.sw_state(sw)
        if f.details.get("error_code", "0x0") != "0x0":
            f.errors = cia402.emcy_reason(int(f.details["error_code"], 16))
    r = mit_ranges or mit.Ranges(12.5, 50.0, 18.0)
    for mid in mit_ids or []:
        bus.send(can.Message(arbitration_id=mid, data=mit.EXIT, is_extended_id=False))
        for msg in _collect(bus, 0.1):
            d = bytes(msg.data)
            if len(d) in (6, 8) and d[0] == mid:
                _, p, _, _, _, error = mit.unpack_reply(d, r)
                found[("mit", mid)] = Found("mit", mid, "replied (motor mode off)",
                                            mit.ERRORS.get(error, str(error)) if error else "none",
                                            {"position_rad": round(p, 4), "reply_bytes": len(d)})
                break
    return sorted(found.values(), key=lambda f: (f.protocol, f.node_id))


# ---------------------------------------------------------------- one configured joint

@dataclass
class Check:
    """One read-back against the robot file (ok None: the drive cannot report it)."""

    what: str
    ok: bool | None
    detail: str


@dataclass
class JointReport:
    """What one joint's drive says about itself, against the robot file."""

    joint: str
    protocol: str
    node_id: int
    bus: str
    answered: bool = False
    identity: dict[str, str] = field(default_factory=dict)
    firmware: str = "unknown"
    state: str = "no answer"
    errors: str = "unknown"
    position_deg: float | None = None          # joint angle as the robot file (and calibration) maps it
    # each encoder the drive reports, as a joint angle [deg] (CiA 402 with a joint encoder: both, and
    # their difference, the transmission's deflection since the drive's zero)
    encoders_deg: dict[str, float] = field(default_factory=dict)
    checks: list[Check] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """Answered, no error, and no read-back that disagrees with the robot file."""
        return self.answered and self.errors == "none" and all(c.ok is not False for c in self.checks)

    def problems(self) -> list[str]:
        out = []
        if not self.answered:
            out.append(f"{self.joint}: {self.protocol} node {self.node_id} on bus {self.bus} does not answer")
            return out
        if self.errors != "none":
            out.append(f"{self.joint}: drive reports errors: {self.errors} (cdr-rt clear-errors)")
        out += [f"{self.joint}: {c.what}: {c.detail}" for c in self.checks if c.ok is False]
        return out

    def text(self) -> str:
        """The one-page report of this joint."""
        mark = {True: "ok", False: "MISMATCH", None: "--"}
        lines = [f"joint {self.joint}: {self.protocol} node {self.node_id} on bus {self.bus}: "
                 f"{'OK' if self.ok else 'NOT OK'}",
                 f"  identity:  {', '.join(f'{k} {v}' for k, v in self.identity.items()) or 'unknown'}",
                 f"  firmware:  {self.firmware}",
                 f"  state:     {self.state}",
                 f"  errors:    {self.errors}",
                 f"  position:  {'unknown' if self.position_deg is None else f'{self.position_deg:.4f} deg'}"]
        if self.encoders_deg:
            lines.append("  encoders:  " + ", ".join(f"{k} {v:.4f} deg" for k, v in self.encoders_deg.items()))
        lines += [f"  {c.what + ':':26s} {mark[c.ok]:8s} {c.detail}" for c in self.checks]
        return "\n".join(lines)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["ok"] = self.ok
        return d


def _try(fn, *args):
    try:
        return fn(*args)
    except BringupError:
        return None


def probe_joint(driver: Driver, link: Link, bus: str = "") -> JointReport:
    """Read one joint's drive (nothing enabled, nothing moved) into a JointReport."""
    rep = JointReport(driver.joint, driver.protocol, driver.node_id, bus)
    if isinstance(driver, cia402.Cia402Driver):
        _probe_cia402(driver, link, rep)
    elif isinstance(driver, mit.MitDriver):
        _probe_mit(driver, link, rep)
    elif isinstance(driver, odrive.OdriveDriver):
        _probe_odrive(driver, link, rep)
    return rep


def _probe_cia402(d: cia402.Cia402Driver, link: Link, rep: JointReport) -> None:
    o = d.cfg.cia402
    _try(link.wait, lambda: d.last_heartbeat > -math.inf, f"{d.joint}: heartbeat", None,
         max(3 * o.heartbeat_ms / 1000.0, 0.3))
    device = _try(d.sdo, link, 0x1000, 0)            # every CANopen node has it: does it answer at all?
    if device is None:
        return
    rep.answered = True

    def read(index: int, sub: int = 0) -> int | None:
        return _try(d.sdo, link, index, sub)
    ident = {k: read(0x1018, s) for k, s in (("vendor", 1), ("product", 2), ("revision", 3), ("serial", 4))}
    rep.identity = {k: f"0x{v:08X}" for k, v in ident.items() if v is not None}
    rep.identity["device type"] = f"0x{device:08X}"
    rev = ident.get("revision")
    rep.firmware = "unknown" if rev is None else f"revision {rev >> 16}.{rev & 0xFFFF} (0x1018:3)"
    sw = read(0x6041)
    rep.state = f"NMT {d.nmt_state}" + ("" if sw is None else f", {states.sw_state(sw)} (statusword 0x{sw:04X})")
    code = read(0x603F)
    register = read(0x1001)
    if code:
        rep.errors = f"error code 0x{code:04X}: {cia402.emcy_reason(code)} (error register 0x{register or 0:02X})"
    elif sw is not None and states.sw_state(sw) in states.FAULT_STATES:
        rep.errors = f"{states.sw_state(sw)} (statusword 0x{sw:04X})"
    else:
        rep.errors = "none"
    rated = read(0x6076)
    want = int(round(o.rated_torque * 1000))
    rep.checks.append(Check("rated torque 0x6076", None if rated is None else rated == want,
                            f"drive {'?' if rated is None else rated} mN m, robot file {want} mN m "
                            f"(driver.cia402.rated_torque {o.rated_torque:g} N m)"))
    inc, revs = read(0x608F, 1), read(0x608F, 2)
    if inc is None or not revs:
        rep.checks.append(Check("encoder resolution 0x608F", None, f"not readable; robot file {o.counts_per_rev} "
                                                                    f"increments per motor revolution"))
    else:
        per_rev = inc / revs
        rep.checks.append(Check("encoder resolution 0x608F", per_rev == o.counts_per_rev,
                                f"drive {inc}/{revs} = {per_rev:g} increments per motor revolution, robot file "
                                f"{o.counts_per_rev} (driver.cia402.counts_per_rev)"))
    res = math.degrees(d.position_resolution())
    rep.checks.append(Check("joint resolution", None, f"{res:.3g} deg per increment "
                                                       f"(counts_per_rev x gear_ratio {d.cfg.gear_ratio:g})"))
    modes = read(0x6502)
    if modes is not None:
        has = [name for bit, name in ((5, "homing"), (9, "CST")) if modes >> bit & 1]
        rep.checks.append(Check("supported modes 0x6502", bool(modes >> 9 & 1),
                                f"0x{modes:08X}: {', '.join(has) or 'neither CST nor homing'} (CST is needed)"))
    q = _try(d.read_position, link)
    rep.position_deg = None if q is None else math.degrees(q)
    _encoders(d, link, rep)


def _encoders(d: cia402.Cia402Driver, link: Link, rep: JointReport) -> None:
    """Both encoders where the drive has a joint encoder (0x60E4:1), and what the position is taken from."""
    both = _try(d.read_encoders, link)
    if both is None:
        return
    joint, motor = both
    source = f"{d.cfg.cia402.position_source} ({'0x6064' if d.position_is_motor else '0x60E4:1'})"
    if joint is None:
        rep.checks.append(Check("encoders", None, f"motor encoder 0x6064 only (no 0x60E4:1); position from {source}"))
        return
    rep.encoders_deg = {"joint encoder 0x60E4:1": math.degrees(joint), "motor encoder 0x6064": math.degrees(motor),
                        "motor - joint": math.degrees(motor - joint)}
    rep.checks.append(Check("encoders", None, f"joint {math.degrees(joint):.4f} deg, motor/gear "
                                              f"{math.degrees(motor):.4f} deg: motor - joint "
                                              f"{math.degrees(motor - joint) * 3600:.1f} arcsec (the transmission's "
                                              f"deflection since the drive's zero); position from {source}"))


def _probe_mit(d: mit.MitDriver, link: Link, rep: JointReport) -> None:
    q = _try(d.read_position, link)
    if q is None:
        return
    rep.answered = True
    rep.identity = {"motor id": str(d.node_id), "reply bytes": "8" if d.temperature is not None else "6"}
    rep.firmware = "not readable over CAN (MIT mode)"
    rep.state = "replied to a zero command (motor mode not entered)"
    rep.errors = d.fault.reason if d.fault else "none"
    rep.position_deg = math.degrees(q)
    o = d.cfg.mit
    res = math.degrees(d.position_resolution())
    rep.checks.append(Check("encoder resolution", None,
                            f"16-bit position over +-{o.p_max:g} rad at the motor: {res:.3g} deg at the joint"))
    joint_max = o.t_max * d.cfg.gear_ratio
    rep.checks.append(Check("rated torque", None, f"not readable over CAN; robot file T_MAX {o.t_max:g} N m at the "
                                                   f"motor, x gear {d.cfg.gear_ratio:g} = {joint_max:g} N m at the "
                                                   f"joint"))
    if d.temperature is not None:
        rep.identity["temperature byte"] = str(d.temperature)


def _probe_odrive(d: odrive.OdriveDriver, link: Link, rep: JointReport) -> None:
    o = d.cfg.odrive
    if _try(link.wait, lambda: d.heartbeats > 0, f"{d.joint}: heartbeat", None,
            max(5 * o.heartbeat_ms / 1000.0, 0.3)) is None and d.heartbeats == 0:
        return
    rep.answered = True
    rep.state = odrive.AXIS_STATES.get(d.axis_state, str(d.axis_state))
    rep.errors = odrive.error_names(d.axis_error)
    d.version = None
    ids = d.ids
    d.ids = ids | {odrive.arb_id(d.node_id, odrive.GET_VERSION)}
    try:
        link.send(d.request(odrive.GET_VERSION))
        _try(link.wait, lambda: d.version is not None, f"{d.joint}: Get_Version", None, 0.3)
    finally:
        d.ids = ids
    if d.version is not None:
        fw, hw = d.version
        rep.firmware = ".".join(map(str, fw))
        rep.identity = {"node": str(d.node_id), "hardware": ".".join(map(str, hw))}
        if o.firmware_version:
            rep.checks.append(Check("firmware version", rep.firmware == o.firmware_version,
                                    f"drive {rep.firmware}, robot file {o.firmware_version}"))
    else:
        rep.identity = {"node": str(d.node_id)}
    q = _try(d.read_position, link)
    rep.position_deg = None if q is None else math.degrees(q)
    rep.checks.append(Check("encoder resolution", None, "not readable over CANSimple (float estimates, turns)"))
    rep.checks.append(Check("rated torque", None, f"not readable over CANSimple; robot file torque constant "
                                                   f"{o.torque_constant:g} N m/A"))
