"""The record stage: the cycle's timing into the statistics, its tracking error into the metrics,
one telemetry row into the ring, the black box's window (frozen in the cycle that latched a fault).

Ports (of the CycleRecord): reads everything a cycle wrote (timing, q, qd, stamp, fresh, ref,
tau_cmd, tau, wake_delay); writes read_s, compute_s, write_s, cycle_s, sim_s.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from cdr_rt.rt.blackbox import BlackBox
from cdr_rt.rt.estimate import EstimateStage
from cdr_rt.rt.metrics import Tracking, settled
from cdr_rt.rt.record import CycleRecord
from cdr_rt.rt.reference_stage import ReferenceStage
from cdr_rt.rt.safety import Fault, Safety
from cdr_rt.rt.schedule import Schedule
from cdr_rt.rt.slot import ControllerSlot
from cdr_rt.rt.telemetry import Ring
from cdr_rt.rt.timing import LoopStats


class RecordStage:
    def __init__(self, n: int, period: float, buses: dict, drivers: list, stats: LoopStats, blackbox: BlackBox,
                 ring: Ring, stages: tuple[Schedule, EstimateStage, ReferenceStage, ControllerSlot, Safety],
                 event: Callable[[str, str, dict | None], None]):
        self.T = period
        self.ios = list(buses.values())
        self.drivers = drivers
        self.stats = stats
        self.tracking = Tracking(n, period)
        self.ring = ring
        self.blackbox = blackbox
        self.black_boxes: list[tuple[Fault, np.ndarray]] = []     # one frozen window per fault (the last 10)
        self.freeze = False                      # set in the cycle that latched a fault: keep its window
        self.schedule, self.estimate, self.reference, self.slot, self.safety = stages
        self.event = event
        self._names: tuple = (None, None, None, None)
        self._nan = np.full(n, np.nan)
        # simulated robots that do work in this thread when it reads (sim_bus's in-process pump):
        # that work is the drives' and the plant's, not the host's, and the statistics keep it apart
        sims = (getattr(io.bus, "simulator", None) for io in self.ios)
        self.sims = list({id(s): s for s in sims if s is not None and hasattr(s, "pumped_s")}.values())
        self._sim0 = 0.0

    def started(self) -> float:
        """The cycle's work starts (after the wait): its clock, and the simulators' count so far."""
        sims = self.sims
        self._sim0 = sum(s.pumped_s for s in sims) if sims else 0.0
        return time.perf_counter()

    def record(self, rec: CycleRecord, t_read: float, t_est: float, t_write: float, running: bool) -> None:
        t_end = time.perf_counter()
        rec.read_s, rec.compute_s, rec.write_s, rec.cycle_s = t_est - t_read, t_write - t_est, t_end - t_write, \
            t_end - t_read
        sims = self.sims
        rec.sim_s = sum(s.pumped_s for s in sims) - self._sim0 if sims else 0.0
        st = self.stats
        st.add_cycle(rec.read_s, rec.compute_s, rec.write_s, rec.cycle_s, rec.sim_s)
        st.cycles += 1
        e = self.error(rec, running)
        self.telemetry(rec, e)
        bb = self.blackbox
        for b, io in enumerate(self.ios):
            bb.received[b] = io.received
        handled = bb.handled
        for j, d in enumerate(self.drivers):
            handled[j] = d.feedback.stamp
        bb.write(rec)
        if self.freeze:
            self.freeze = False
            f = self.safety.fault
            if f is not None:
                self.black_boxes = [*self.black_boxes[-9:], (f, self.blackbox.freeze())]
                self.event("black_box", str(f), {"cause": f.cause})

    def error(self, rec: CycleRecord, running: bool) -> np.ndarray:
        """The tracking error of the cycle's samples (cdr_rt.rt.metrics.Tracking.judge): a sample
        stamped on its own clock is judged at its stamp's instant, one of the SYNC the schedule is
        anchored to at its cycle's time."""
        sched = self.schedule
        stamped = not self.estimate.acts_at_sync
        base = sched.t_clock(rec) + sched.stamp_offset if stamped else 0.0
        e = self.tracking.judge(rec, self.estimate.last_stamp, base, stamped, running,
                                running and settled(rec.t - self.reference.t_begin, self.T))
        if not rec.k & 1023:                    # a stepped system time, once a second
            sched.refresh_offset()
        return e

    def telemetry(self, rec: CycleRecord, e: np.ndarray) -> None:
        """One row of the ring (cdr_rt.rt.telemetry.columns: the order of the values here)."""
        n = len(e)
        row = self.ring.row()
        c = self.slot.ctrl
        if self._names[0] is not c:             # the controller's declared internals, once per controller
            self._names = (c, c.sliding_variable, c.adaptive_gain, c.tde_estimate)
        _, s_name, g_name, n_name = self._names
        internals = c.internals
        nan = self._nan
        np.concatenate((rec.q, rec.qd, rec.ref.q, e, rec.tau_cmd, rec.tau,
                        internals.get(s_name, nan) if s_name else nan,
                        internals.get(g_name, nan) if g_name else nan,
                        internals.get(n_name, nan) if n_name else nan), out=row[2:2 + 9 * n])
        b = 2 + 9 * n
        row[0], row[1] = rec.t, rec.k
        foreign = 0
        for io in self.ios:
            foreign += io.foreign
        safety = self.safety
        row[b:b + 8] = (rec.wake_delay, rec.read_s, rec.compute_s, rec.write_s, rec.cycle_s,
                        0.0 if safety.fault is None else 1.0, float(safety.clamped_total), float(foreign))
        self.ring.commit()


__all__ = ["RecordStage"]
