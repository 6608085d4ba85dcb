"""Drive options per joint: protocol, node, units, and each protocol's own settings."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

from cdr_rt.schema import REQUIRED, in_range, nonneg, positive, spec


@dataclass(frozen=True)
class Cia402Options:
    rated_torque: float = spec(1.0, positive(), doc="0x6076 rated torque, motor side [N m]")
    counts_per_rev: int = spec(4096, (lambda v: v > 0, "must be > 0"),
                               doc="position increments per motor revolution (0x608F); 0x6064 and 0x60E4:1 are "
                                   "read in these increments")
    position_source: Literal["motor_encoder", "joint_encoder"] = spec(
        "motor_encoder", doc="which encoder is the joint's position (TPDO1, read_position, homing): motor_encoder = "
                             "position actual 0x6064 (the motor's encoder, every CiA 402 drive has it; the joint's "
                             "position only up to the cable's deflection tau/KP), joint_encoder = additional "
                             "position actual value 0x60E4:1 (an encoder on the joint, after the cable, in 0x6064's "
                             "increments: counts_per_rev x gear_ratio per joint turn; the drive must have one)")
    other_encoder_mapped: bool = spec(False, doc="map the other encoder (0x6064 or 0x60E4:1) into TPDO3 (0x380 + node "
                                                 "id) on every SYNC, for an observer that uses both; 4 bytes more per "
                                                 "joint and cycle on the bus")
    velocity_mapped: bool = spec(False, doc="map 0x606C velocity actual (the motor's) into the TPDO")
    velocity_units_per_rpm: float = spec(1.0, positive(), doc="0x606C units per motor rpm (vendor dependent)")
    heartbeat_ms: int = spec(100, (lambda v: v > 0, "must be > 0"), doc="producer heartbeat 0x1017 [ms]")
    rpdo_timeout_ms: int = spec(100, in_range(0, 0xFFFF, False, False),
                                doc="RPDO deadline monitoring: event timer 0x1400:5 written at bring-up [ms]; the "
                                    "drive reacts (0x6007) when no RPDO arrives for this long (EMCY 0x8250); 0 = "
                                    "off. 100 rides through the 5-70 ms stalls of a general-purpose kernel; on "
                                    "PREEMPT_RT 10-20 ms stop the robot sooner")
    heartbeat_consumer_ms: int = spec(0, in_range(0, 0xFFFF, False, False),
                                      doc="heartbeat consumer 0x1016 for the master's heartbeat, written at bring-up "
                                          "[ms]; the drive reacts (0x6007) when it stops (EMCY 0x8130); 0 = off. The "
                                          "master then sends drivers.host_heartbeats() from its control thread")
    master_node_id: int = spec(0x7F, in_range(1, 0x7F, False, False),
                               doc="node id of the master's heartbeat (0x700 + id) that the drive's consumer watches")
    comm_error_reaction: Literal["fault", "quick_stop", "disable_voltage"] = spec(
        "fault", doc="0x6007 abort connection option: what the drive does on a heartbeat or RPDO timeout while "
                     "enabled; written when a drive-side timeout is configured")
    sync_counter: int = spec(0, (lambda v: v == 0 or 2 <= v <= 240, "must be 0 or 2..240"),
                             doc="SYNC counter overflow 0x1019 written at bring-up: SYNC frames then carry a counter "
                                 "byte (1..value); 0 = no counter (the empty SYNC)")


@dataclass(frozen=True)
class MitOptions:
    p_max: float = spec(12.5, positive(), doc="position range +-P_MAX [rad, motor side]")
    v_max: float = spec(50.0, positive(), doc="velocity range +-V_MAX [rad/s]")
    t_max: float = spec(18.0, positive(), doc="torque range +-T_MAX [N m] (AK80-9: 18)")
    kp_max: float = spec(500.0, positive(), doc="Kp range 0..KP_MAX")
    kd_max: float = spec(5.0, positive(), doc="Kd range 0..KD_MAX")
    host_id: int = spec(0, in_range(0, 0x7FF, False, False), doc="id the replies carry on the bus")
    firmware_timeout: float = spec(0.0, nonneg(),
                                   doc="the CAN timeout the motor's firmware is set to [s] (its serial menu; it counts "
                                       "control cycles: seconds = cycles / loop rate); it cannot be set or read over "
                                       "CAN on most units, so this documents it; 0 = none")


@dataclass(frozen=True)
class OdriveOptions:
    torque_constant: float = spec(0.0827, positive(), doc="the motor's torque constant Kt [N m/A, motor side]")
    current_limit: float = spec(10.0, positive(),
                                doc="the axis's motor current limit axis.motor.config.current_lim [A] as set with "
                                    "odrivetool (ODrive's default: 10 A): the drive gives at most current_limit x "
                                    "torque_constant at the motor, whatever Set_Input_Torque asks")
    watchdog_timeout: float = spec(0.1, nonneg(),
                                   doc="axis watchdog axis.config.watchdog_timeout [s], 0 = off; the driver sets it "
                                       "over CAN (RxSdo) when the endpoint ids below are given, otherwise it must be "
                                       "set with odrivetool (with enable_watchdog = True)")
    watchdog_timeout_endpoint: int = spec(0, in_range(0, 0xFFFF, False, False),
                                          doc="endpoint id of axis0.config.watchdog_timeout in the drive's "
                                              "flat_endpoints.json (firmware 0.6); 0 = unknown")
    enable_watchdog_endpoint: int = spec(0, in_range(0, 0xFFFF, False, False),
                                         doc="endpoint id of axis0.config.enable_watchdog in the same file; "
                                             "0 = unknown")
    firmware_version: str = spec("", doc="fw_version of that flat_endpoints.json (e.g. 0.6.10), checked with "
                                         "Get_Version before any endpoint write; required with the endpoint ids")
    encoder_rate_ms: int = spec(1, (lambda v: v > 0, "must be > 0"), doc="cyclic encoder estimate period [ms]")
    heartbeat_ms: int = spec(100, (lambda v: v > 0, "must be > 0"), doc="axis heartbeat period [ms]")


@dataclass(frozen=True)
class DriverConfig:
    protocol: Literal["cia402", "mit", "odrive"] = spec(REQUIRED, doc="wire protocol of this joint's drive")
    node_id: int = spec(REQUIRED, in_range(0, 0x7F, False, False), doc="CANopen node / MIT motor / ODrive node id")
    gear_ratio: float = spec(1.0, positive(), doc="motor revolutions per joint revolution")
    direction: Literal[1, -1] = spec(1, doc="+1 or -1: sign between motor and joint")
    zero_offset: float = spec(0.0, doc="joint angle at motor position 0 [rad]")
    cia402: Cia402Options = spec(Cia402Options())
    mit: MitOptions = spec(MitOptions())
    odrive: OdriveOptions = spec(OdriveOptions())

    def check(self, err) -> None:
        if self.protocol == "odrive" and self.node_id > 0x3F:
            err("node_id", f"ODrive node ids are 0..63, got {self.node_id}")
        if self.protocol == "cia402" and self.node_id < 1:
            err("node_id", f"CANopen node ids are 1..127, got {self.node_id}")
        if self.protocol == "cia402" and self.cia402.heartbeat_consumer_ms and \
                self.cia402.master_node_id == self.node_id:
            err("cia402.master_node_id", f"the master's heartbeat id would be the drive's own ({self.node_id})")
        o = self.odrive
        if self.protocol == "odrive" and bool(o.watchdog_timeout_endpoint) != bool(o.enable_watchdog_endpoint):
            err("odrive", "give both watchdog_timeout_endpoint and enable_watchdog_endpoint, or neither")
        if self.protocol == "odrive" and o.watchdog_timeout_endpoint and not parse_version(o.firmware_version):
            err("odrive.firmware_version", "the endpoint ids belong to one firmware version: give it as "
                                           f"major.minor.revision (e.g. 0.6.10), got {o.firmware_version!r}")


CIA402_TORQUE_PERMILLE = 32767      # 0x6071 target torque: INTEGER16 per mille of the rated torque 0x6076
CIA402_COUNTS = 2**31                 # 0x6064 / 0x607A: INTEGER32 position increments


def protocol_range_issues(d: DriverConfig, lim: Any) -> list[tuple[str, str]]:
    """(key, message) for each joint limit (a cdr_rt.config.JointLimits) past what the joint's
    protocol can encode or its drive can give, through the gear: torque, position, velocity."""
    g, zero = d.gear_ratio, math.degrees(d.zero_offset)
    out: list[tuple[str, str]] = []

    def torque(most: float, why: str) -> None:
        if lim.torque > most * (1 + 1e-9):
            out.append(("limits.torque", f"{lim.torque:g} N m is more than this joint's drive can give: {why} = "
                                         f"{most:g} N m at the joint"))

    def positions(span_deg: float, why: str) -> None:
        lo, hi = zero - span_deg, zero + span_deg
        if lim.continuous:
            out.append(("limits.continuous", f"the {d.protocol} position cannot encode a continuous joint: {why} "
                                             f"is [{lo:g}, {hi:g}] deg at the joint"))
            return
        for key, value in (("position_min_deg", lim.position_min_deg), ("position_max_deg", lim.position_max_deg)):
            if value is not None and not lo <= value <= hi:
                out.append((f"limits.{key}", f"{value:g} deg is past what the {d.protocol} position can encode: {why} "
                                             f"is [{lo:.6g}, {hi:.6g}] deg at the joint"))

    if d.protocol == "mit":
        m = d.mit
        torque(m.t_max * g, f"T_MAX {m.t_max:g} N m x gear {g:g}")
        positions(math.degrees(m.p_max / g), f"+-P_MAX {m.p_max:g} rad / gear {g:g} about zero_offset")
        vmax = math.degrees(m.v_max / g)
        if lim.velocity_deg_s > vmax * (1 + 1e-9):
            out.append(("limits.velocity_deg_s", f"{lim.velocity_deg_s:g} deg/s is past what the mit velocity can "
                                                 f"encode: V_MAX {m.v_max:g} rad/s / gear {g:g} = {vmax:.6g} deg/s "
                                                 f"at the joint (the velocity limit has a default of 720 deg/s: "
                                                 f"state one)"))
    elif d.protocol == "cia402":
        c = d.cia402
        torque(c.rated_torque * g * CIA402_TORQUE_PERMILLE / 1000,
               f"0x6071 (INTEGER16 per mille of the rated torque {c.rated_torque:g} N m) x gear {g:g}")
        positions(360.0 * CIA402_COUNTS / (c.counts_per_rev * g),
                  f"0x607A/0x6064 (INTEGER32 at {c.counts_per_rev} counts per motor turn) / gear {g:g}")
    elif d.protocol == "odrive":
        o = d.odrive
        torque(o.current_limit * o.torque_constant * g,
               f"current_limit {o.current_limit:g} A x torque_constant {o.torque_constant:g} N m/A x gear {g:g}")
    return out


def parse_version(text: str) -> tuple[int, int, int] | None:
    """'0.6.10' -> (0, 6, 10); None if it is not three dot-separated numbers."""
    parts = text.split(".")
    if len(parts) != 3 or not all(p.isdigit() for p in parts):
        return None
    major, minor, revision = (int(p) for p in parts)
    return major, minor, revision
