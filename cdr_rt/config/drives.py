"""Drive options per joint: protocol, node, units, and each protocol's own settings.

What a protocol refuses in these blocks (node id ranges, limits past what it can encode) is its
driver's to say (`Driver.check_config`, `Driver.limit_issues`); this module only holds the keys."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

from cdr_rt.protocols import protocol
from cdr_rt.schema import REQUIRED, in_range, nonneg, positive, spec

if TYPE_CHECKING:
    from drivers.base import Driver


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

    @property
    def driver_class(self) -> type[Driver]:
        """The driver of this block's protocol (drivers/, found through cdr_rt.protocols)."""
        return protocol(self.protocol).driver

    def check(self, err) -> None:
        self.driver_class.check_config(self, err)


def parse_version(text: str) -> tuple[int, int, int] | None:
    """'0.6.10' -> (0, 6, 10); None if it is not three dot-separated numbers."""
    parts = text.split(".")
    if len(parts) != 3 or not all(p.isdigit() for p in parts):
        return None
    major, minor, revision = (int(p) for p in parts)
    return major, minor, revision
