"""The fault table: every scenario `cdr-rt faults` runs, its kind, its expected outcome and what it
changes of the shipped run. Kinds are the injectors' (sim_bus.faults), plus the harness's own
(HARNESS_KINDS: done to the loop's clock) and the real-time ones (REALTIME_KINDS)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from cdr_rt.protocols import PROTOCOLS, protocol
from cdr_rt.rt.safety import BUS_ERROR, DRIVER_FAULT, STALE_FEEDBACK
from cdr_rt.rt.supervision import (
    BUS_ERROR_RATE,
    BUS_OFF,
    BUS_OVERLOAD,
    HOST_STALL,
    POSITION_VELOCITY_MISMATCH,
    SECOND_MASTER,
    TORQUE_MISMATCH,
)
from drivers import cia402

RIDE, SAFE, EITHER = "ride through", "safe state", "either, torque within limit"
RIDE_ANY = "ride through, no RMS bound"   # RMS is bounded for loss, duplicates and jitter only
SAFE_DRIVE = "safe state (drive-side timeout)"   # our frames cannot reach the drives: their own timeouts act
REALTIME_KINDS = ("bus_vanish", "host_death")
HARNESS_KINDS = ("cpu_hog", "none", "host_freeze")    # done to the clock by the runner, not by an injector

JOINTS = (0, 1)      # the shipped robots' joints
# CiA 402 drives report a velocity only with 0x606C mapped (TPDO2)
CIA_VELOCITY = {f"robot.joints.{j}.driver.cia402.velocity_mapped": True for j in JOINTS}
SKIP = {"loop.overrun_policy": "skip"}     # what the daemon runs with: a stall skips the periods it lost


def _flat(prefix: str, tree: Any) -> dict[str, Any]:
    if not isinstance(tree, Mapping):
        return {prefix: tree}
    out: dict[str, Any] = {}
    for k, v in tree.items():
        out.update(_flat(f"{prefix}.{k}", v))
    return out


def drive_timeout_overrides(name: str) -> dict[str, Any]:
    """The run-config overrides that give every joint of protocol `name` a drive-side timeout, for the
    rows where only the drives' own timeouts can stop them (the protocol bundle's fault_table_driver:
    the MIT motors' firmware timeout, which the shipped robot leaves unset and `cdr-rt check` warns of)."""
    out: dict[str, Any] = {}
    for j in JOINTS:
        out.update(_flat(f"robot.joints.{j}.driver", protocol(name).fault_table_driver))
    return out


@dataclass(frozen=True)
class Scenario:
    name: str
    kind: str
    expected: str
    params: dict
    overrides: dict | None = None       # run-config changes the scenario needs
    causes: tuple[str, ...] | None = None   # the fault causes that count as detecting it (None: any)
    duration: float = 3.0               # simulated run [s]
    start: float = 1.5                  # the fault begins [s]
    reset_at: float | None = None       # an explicit reset at this time [s] (after the fault cleared)
    needs_drive_timeouts: bool = False  # only the drives' own timeouts can stop them: give every drive one

    @property
    def protocols(self) -> tuple[str, ...]:
        """The protocols the scenario runs on: those whose bundle does not skip its kind."""
        return tuple(p.name for p in PROTOCOLS.values() if self.kind not in p.fault_table.skips)

    def expect(self, name: str) -> str:
        return protocol(name).fault_table.expected.get(self.kind, self.expected)

    def params_for(self, name: str) -> dict:
        return {**self.params, **protocol(name).fault_table.params.get(self.kind, {})}

    def overrides_for(self, protocol: str) -> dict:
        return {**(drive_timeout_overrides(protocol) if self.needs_drive_timeouts else {}), **(self.overrides or {})}


SCENARIOS = (
    Scenario("isolated frame loss", "loss_random", RIDE, {"rate": 0.01}),
    Scenario("duplicated frames", "duplicate", RIDE, {"rate": 1.0}),
    Scenario("jitter of one period", "jitter", RIDE, {"rate": 0.02}),
    # drivers drop a frame older than the newest accepted (its timestamp): a reorder is a lost frame
    Scenario("reordered frames", "reorder", RIDE_ANY, {"rate": 0.02}),
    Scenario("loss past the watchdog", "loss_burst", SAFE, {"duration": 0.02}),
    # MIT replies of the wrong length are not the driver's (dispatch needs 6 or 8 bytes): a lost frame
    Scenario("wrong DLC", "corrupt_dlc", SAFE, {}),
    Scenario("wrong id", "corrupt_id", RIDE, {}),
    Scenario("garbage payload (non-finite / out of range)", "corrupt_payload", SAFE, {}),
    Scenario("stuck encoder", "stuck_encoder", SAFE, {}),
    Scenario("encoder spike", "encoder_spike", EITHER, {"counts": 2000}),
    # a robot file whose travel crosses +-P_MAX is refused (cdr-rt check: the reply's position is
    # ambiguous there at a start); at run time, the drive's zero moved under a valid file (the vendor
    # tool re-zeroed it): the reply jumps to just below +P_MAX, and case 1 drives it across
    Scenario("drive's zero moved to +-P_MAX", "encoder_wrap", SAFE, {}),
    Scenario("drive fault", "drive_fault", SAFE, {}),
    Scenario("drive stops answering", "silent_drive", SAFE, {}),
    Scenario("drive reboots", "reboot", SAFE, {}),
    Scenario("CPU hog (overrun streak)", "cpu_hog", SAFE, {}),
    # ---- the host and the bus fail under the loop
    Scenario("host frozen 300 ms (past the drive timeouts)", "host_freeze", SAFE_DRIVE, {"stall": 0.3},
             overrides=SKIP, needs_drive_timeouts=True, causes=(HOST_STALL, DRIVER_FAULT), duration=1.2, start=0.5),
    Scenario("host stalls 50 ms (within the drive timeouts)", "host_freeze", RIDE_ANY, {"stall": 0.05},
             overrides=SKIP, needs_drive_timeouts=True, duration=1.2, start=0.5),
    Scenario("isolated error frames", "error_frames", RIDE_ANY, {"count": 3, "interval": 0.1},
             duration=1.2, start=0.5),
    Scenario("error-frame burst (2000/s)", "error_frames", SAFE, {"interval": 0.0005}, causes=(BUS_ERROR_RATE,),
             duration=1.0, start=0.5),
    Scenario("interface error-passive for 0.3 s", "error_passive", RIDE_ANY, {"duration": 0.3},
             duration=1.2, start=0.5),
    # bus-off: nothing of ours reaches the drives (their timeouts stop them); the interface restarts
    # after 0.3 s (restart-ms): still no motion until the explicit reset at 1.2 s
    Scenario("interface bus-off, restarts, reset", "bus_off", SAFE_DRIVE, {"duration": 0.3},
             needs_drive_timeouts=True, causes=(BUS_OFF, BUS_ERROR), duration=1.8, start=0.5, reset_at=1.2),
    # a babbling node above every id of ours (MIT motors listen on 0x001: there it takes 0x000)
    Scenario("babbling node at the full bus rate", "babble", SAFE_DRIVE, {"load": 1.0, "data": bytes(8)},
             needs_drive_timeouts=True,
             causes=(STALE_FEEDBACK, BUS_OVERLOAD), duration=1.0, start=0.5),
    # ... that stops after 0.3 s: no motion until the explicit reset at 1.2 s, which resumes
    Scenario("babbling node stops, reset", "babble", SAFE_DRIVE, {"load": 1.0, "data": bytes(8), "duration": 0.3},
             needs_drive_timeouts=True,
             causes=(STALE_FEEDBACK, BUS_OVERLOAD), duration=1.8, start=0.5, reset_at=1.2),
    Scenario("babbling node at 35 % of the bus", "babble", SAFE, {"load": 0.35, "data": bytes(8)},
             causes=(BUS_OVERLOAD,), duration=1.0, start=0.5),
    # ---- a second master
    Scenario("second master's SYNC", "foreign_frames", SAFE,
             {"frame_id": cia402.SYNC_ID, "data": b"", "interval": 0.001},
             causes=(SECOND_MASTER,), duration=1.0, start=0.5005),
    Scenario("second master's NMT (start all nodes)", "foreign_frames", SAFE,
             {"frame_id": cia402.NMT, "data": bytes([cia402.NMT_START, 0]), "count": 1},
             causes=(SECOND_MASTER,), duration=1.0, start=0.5),
    Scenario("second master sends our commands", "second_master", SAFE, {}, causes=(SECOND_MASTER,),
             duration=1.0, start=0.5),
    # ---- numbers from a drive that still talks
    Scenario("position frozen, velocity live", "position_frozen", SAFE, {}, overrides=CIA_VELOCITY,
             causes=(POSITION_VELOCITY_MISMATCH,), duration=1.0, start=0.5),
    # ODrive's cyclic frames carry no torque: the mismatch cannot be seen there (docs/reliability.md)
    Scenario("drive in current limit (3 N m)", "current_limit", SAFE, {"limit": 3.0},
             causes=(TORQUE_MISMATCH,), duration=1.0, start=0.5),
    # the drive's velocity from its motor encoder, its position from the joint's: the motor runs, the link falls
    Scenario("cable goes slack (motor-side velocity)", "cable_slack", SAFE, {"factor": 0.0}, overrides=CIA_VELOCITY,
             causes=(POSITION_VELOCITY_MISMATCH,), duration=1.0, start=0.5),
)
