"""The per-cycle record: everything one cycle knows, passed from stage to stage.

Preallocated once per loop and overwritten every cycle, so no stage allocates to hand its
result to the next: schedule -> read -> supervise -> estimate -> reference -> control (the
slot) -> safety -> write -> record (cdr_rt.rt.loop.ControlLoop.cycle). Each stage's docstring
lists the fields it reads and writes (its ports).
"""

from __future__ import annotations

import math

import numpy as np

from cdr_rt.controllers import Reference


class CycleRecord:
    """One cycle's samples, stamps, freshness, estimate, reference and torques (n joints)."""

    def __init__(self, n: int, period: float):
        self.n = n
        self.period = period
        # wait
        self.k = 0                     # cycle index (periods since the schedule's anchor)
        self.t = 0.0                   # loop time k*T: the reference is sampled here
        self.deadline = 0.0            # clock time the cycle was due
        self.woke = 0.0                # clock time it woke
        self.late = 0.0                # woke - deadline (of the cycle it became, after skipping)
        self.wake_delay = 0.0          # woke - the deadline it was due at (what the host's stall was)
        self.missed = 0                # periods skipped before this cycle (overrun policy 'skip')
        # read
        self.q_raw = np.full(n, math.nan)       # newest position per joint [rad]
        self.stamp = np.full(n, -math.inf)      # its sample time (the frame's own timestamp)
        self.tau_meas = np.full(n, math.nan)    # torque the drive reports with it (nan: not reported)
        # the motor encoder at the joint side (motor angle / gear) with the sample, where the drive
        # reports one besides the joint's position (Feedback.motor_position; nan: not reported); it
        # differs from the joint's position by the transmission's deflection (a cable's tau / KP)
        self.q_motor = np.full(n, math.nan)
        self.fresh = np.zeros(n, dtype=bool)    # a new sample arrived this cycle
        self.stale = np.zeros(n, dtype=np.int64)  # consecutive cycles without one
        # estimate
        self.q = np.zeros(n)
        self.qd = np.zeros(n)
        self.qdd = np.zeros(n)
        self.dt = np.full(n, period)            # the newest sample's spacing from the previous one
        self.hold = np.zeros(n, dtype=bool)     # the acceleration spans a gap: TDE holds Nhat
        self.finite = True
        # control / safety
        self.ref = Reference(np.zeros(n), np.zeros(n), np.zeros(n))
        self.tau_cmd = np.zeros(n)              # what the controller asked for
        self.tau = np.zeros(n)                  # what the safety stage let through (sent)
        # timing of the stages [s], for the histograms and telemetry
        self.read_s = self.compute_s = self.write_s = self.cycle_s = 0.0
        self.sim_s = 0.0                        # the simulated robot's work in this thread (sim_bus)
