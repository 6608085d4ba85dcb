"""Run-file section `supervision:`: the thresholds of cdr_rt.rt.supervision (the bus, the host, the drives' numbers).

Every detector here faults to the safe state (cdr_rt.rt.safety latches it; only an explicit reset
clears it). The defaults ride through what a healthy robot on this project's buses does (a
general-purpose kernel's 5-70 ms stalls, a stray error frame, the admitted bus load) and trip on
what the issue-18 scenarios inject (`cdr-rt faults`, docs/reliability.md says what and why).
"""

from __future__ import annotations

from dataclasses import dataclass

from cdr_rt.schema import Vec, in_range, nonneg, positive, spec


@dataclass(frozen=True)
class SupervisionConfig:
    # ---- the host: a loop that wakes after the drives gave up on it
    stall_fault: bool = spec(True, doc="latch host_stall when the loop wakes later than stall_limit_s after its "
                                       "deadline (a frozen or descheduled daemon: SIGSTOP, a VM pause, swap); the "
                                       "drives' own timeouts have stopped them by then, and a loop that simply "
                                       "went on would start them again (an MIT motor applies the next command)")
    stall_limit_s: float | None = spec(None, positive(),
                                       doc="wake delay [s] that latches host_stall; null = the shortest drive-side "
                                           "timeout of the robot's joints (drivers.drive_timeouts) less two periods, "
                                           "or 0.1 s where no joint has one")
    rate_min_fraction: float | None = spec(0.5, in_range(0, 1, True, False),
                                           doc="latch loop_rate when fewer than this fraction of the loop's periods "
                                               "ran over rate_window_s (the others skipped: a host that cannot keep "
                                               "the rate); null = off")
    rate_window_s: float = spec(0.5, positive(), doc="window of the loop-rate watchdog [s]")
    # ---- the bus: error frames (SocketCAN CAN_ERR_*), bus-off, error-passive
    error_frames_max: int | None = spec(10, (lambda v: v >= 0, "must be >= 0"),
                                        doc="latch bus_error_rate when more error frames than this arrive on one bus "
                                            "within error_window_s; null = count and report only (a bus-off always "
                                            "latches bus_off)")
    error_window_s: float = spec(0.1, positive(), doc="window of the error-frame rate [s]")
    error_passive_fault: bool = spec(False, doc="latch bus_error_passive when the interface reports error-passive "
                                                "(CAN_ERR_CRTL *_PASSIVE); otherwise it is reported in the status")
    # ---- the bus: the load it actually carries (ours and everybody's)
    load_window_s: float = spec(0.1, positive(), doc="window of the measured bus load [s]")
    load_fault: float | None = spec(None, nonneg(),
                                    doc="latch bus_overload when the measured load (frames in and out, worst-case bit "
                                        "stuffing) exceeds this fraction of the bit rate over load_window_s; null = "
                                        "the bus's max_load (the admission limit of drivers.busload); 0 = report only")
    # ---- a second master on the bus
    second_master_fault: bool = spec(True, doc="latch second_master on a frame with an id this service transmits "
                                               "(SYNC, NMT, a drive's command) that another node sent")
    echo_slack: int = spec(3, (lambda v: v >= 0, "must be >= 0"),
                           doc="frames of one of our ids that this host may loop back (SocketCAN's local echo of the "
                               "SYNC producer) beyond what we sent, before the surplus counts as another master's")
    # ---- numbers a drive that still talks gets wrong
    position_velocity_window_s: float | None = spec(
        0.05, positive(), doc="window [s] over which a joint's position change must match the integral of the "
                              "velocity its drive reports (where it reports one); null = off")
    position_velocity_tolerance_deg: Vec = spec(
        1.0, positive(), doc="largest disagreement [deg at the joint] between the position change and the "
                             "integrated velocity over the window before position_velocity_mismatch latches")
    torque_mismatch_cycles: int | None = spec(
        20, (lambda v: v >= 1, "must be >= 1"),
        doc="latch torque_mismatch when the torque a drive reports (CiA 402 0x6077, MIT) differs from the one "
            "commanded for this many consecutive fresh samples; null = off")
    torque_tolerance: Vec = spec(2.0, positive(), doc="allowed |reported - commanded| torque [N m at the joint], plus "
                                                      "torque_tolerance_ratio of the command")
    torque_tolerance_ratio: float = spec(0.1, in_range(0, 1, False, False),
                                         doc="allowed |reported - commanded| torque as a fraction of |commanded|")

    def check(self, err) -> None:
        if self.position_velocity_window_s is not None and self.position_velocity_window_s > 5.0:
            err("position_velocity_window_s", f"must be at most 5 s (a window that long lets a frozen encoder "
                                              f"drive the joint for seconds), got {self.position_velocity_window_s}")
