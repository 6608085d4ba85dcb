"""The schedule stage: when each cycle runs, on what it is anchored, and the clocks' relation.

Owns the pacer (cdr_rt.rt.pacing: absolute deadlines, overruns), the SYNC producer's start, the
phase of a timer the loop does not run (a drive's own, a socketcand server's SYNC), the
realignment of a cycle whose read found a later SYNC's samples, and the offset between the
frames' stamp clock and the loop's clock.

Ports (of the CycleRecord): `wait` writes k, t, deadline, woke, late, wake_delay, missed;
`realign` reads the read's samples (Reader.sync_ahead) and rewrites the same fields.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from cdr_rt.config import LoopConfig
from cdr_rt.rt.interfaces import Clock
from cdr_rt.rt.pacing import OverrunMonitor, Pacer
from cdr_rt.rt.read import POLL_S, Reader
from cdr_rt.rt.record import CycleRecord
from cdr_rt.rt.timing import LoopStats

log = logging.getLogger("cdr_rt.rt.loop")


class Schedule:
    """Pacing, the SYNC phase and the realignment; one per loop."""

    PHASE_PERIODS = 8      # feedback arrivals watched for the phase of a drive's (or a server's) timer

    def __init__(self, cfg: LoopConfig, buses: dict, drivers: list, clock: Clock, stats: LoopStats):
        self.cfg = cfg
        self.T = cfg.period
        self.buses = buses
        self.clock = clock
        self.overruns = OverrunMonitor(cfg.overrun_warn_rate, cfg.overrun_warn_streak)
        self.pacer = Pacer(clock, self.T, cfg.overrun_policy, stats, self.overruns,
                           read_offset=cfg.read_offset * self.T)
        self.sync_align = cfg.sync_align
        self.drive_timed = any(d.feedback_on_drive_timer for d in drivers)
        self.sync_start: float | None = None
        self.remote_sync: list = []             # buses whose SYNC producer runs on a clock of its own
        # frames carry stamps of a clock of their own (python-can's: the epoch) where the loop's clock
        # is the monotonic one: stamp = loop clock + stamp_offset
        self.stamp_offset_of: Callable[[], float] | None = getattr(clock, "stamp_offset", None)
        self.stamp_offset = 0.0
        self.anchors = 0                        # begins so far (the loop's clock starts at the first)
        # Whether a read may wait (bounded) for feedback just about due: read_offset after a SYNC,
        # or a drive's own timer whose phase may sit at the deadline (without a wait every other cycle
        # would find nothing fresh and the next one two samples). A reply to last cycle's command
        # (MIT) that is not there now will not be there in a fraction of a period. Set at each anchor.
        self.feedback_due = self.drive_timed
        self.aligns = False                     # whether a read may find a later SYNC's samples (realign)
        self.wait = self.pacer.wait             # the wait stage: writes the record's k, t and wake timing
        self.resume = self.pacer.resume         # continue at cycle k from now (after a blocking call)

    @property
    def name(self) -> str:
        """What times the cycle: a periodic SYNC, a drive's own feedback timer, or the loop itself."""
        if not self.pacer.synced:
            return "loop"
        return "periodic" if self.sync_start is not None or self.remote_sync else "drive timer"

    def start_sync(self) -> None:
        """The SYNC producer (loop.sync: periodic), independent of the control thread; its first SYNC
        anchors the schedule. Where it runs on a clock of its own (socketcand's broadcast manager
        in the server), the drives' feedback does. loop.sync: loop sends one SYNC per cycle after
        the commands."""
        if self.cfg.sync != "periodic":
            return
        now = self.clock.now()
        started = [io for io in self.buses.values() if io.sync_task is None]
        starts = [s for s in (io.start_sync(self.T, now) for io in started) if s is not None]
        if starts:
            self.sync_start = min(starts)
        self.remote_sync = [io for io in self.buses.values() if io.sync_task is not None and not io.sync_phase_known]

    def find_start(self, now: float) -> tuple[float | None, float]:
        """What cycle 0 of a begin is anchored to: a SYNC the loop produces, the phase of a timer it
        does not run (watched now, for a few periods), or nothing (None: the host's clock); and the
        clock's now after any watching."""
        start = self.sync_start
        if start is None and (self.drive_timed or self.remote_sync):
            start = self.feedback_phase()
            now = self.clock.now()
        return start, now

    def anchor(self, now: float, start: float | None, k: int) -> None:
        """Schedule cycle k at now, or read_offset after the first SYNC (of `start`'s grid) after now."""
        self.pacer.anchor(now, start, k)
        self.anchors += 1
        self.feedback_due = self.pacer.synced or self.drive_timed
        self.aligns = self.sync_align and self.pacer.synced

    def feedback_phase(self) -> float | None:
        """Feedback on a timer the loop neither runs nor knows (ODrive's encoder estimates on the
        drive's own timer; CiA 402 TPDOs after a SYNC produced by a socketcand server): the
        host-clock phase of its frames' arrival, the earliest over PHASE_PERIODS periods (a frame
        delayed in transit or a late poll only ever makes an arrival later). The schedule is
        anchored read_offset after that phase, as after a SYNC: each read then finds the newest
        sample a fixed fraction of a period old. Unanchored (a host-timed schedule at an arbitrary
        phase), the deadline can sit on the drive's timer, and the wake's jitter decides from cycle
        to cycle whether this period's sample or the last one's is read (measured: docs/realtime.md).
        The drive's crystal is not the host's: its phase drifts, which the bounded read wait and the
        SYNC-count realignment absorb without re-anchoring (docs/realtime.md, tests/rt/test_timing_emulation.py)."""
        remote = {id(io) for io in self.remote_sync}
        found = next(((io, d) for io in self.buses.values() for d in io.drivers
                      if d.feedback_on_drive_timer or id(io) in remote), None)
        if found is None:
            return None
        io, d = found
        seen = d.feedback.frames
        clock, T = self.clock, self.T
        until = clock.now() + 3 * T
        first: float | None = None
        phase = 0.0
        while clock.now() < until:
            io.receive(POLL_S, clock.now())
            if d.feedback.frames == seen:
                continue
            seen = d.feedback.frames
            t = clock.now()
            if first is None:
                first, phase = t, t
                until = t + self.PHASE_PERIODS * T
            else:                 # the same instant of the timer's period, one or more periods on
                phase = min(phase, t - round((t - first) / T) * T)
        if first is None:
            log.warning("no feedback frame from %s within 3 periods: the schedule is not anchored to its timer",
                        d.joint)
            return None
        return phase

    def realign(self, rec: CycleRecord, reader: Reader) -> None:
        """A read that found the samples of a later SYNC makes this cycle that SYNC's (where the
        schedule `aligns`: the loop calls this only then)."""
        ahead = reader.sync_ahead(rec, self.T)
        if ahead:
            self.pacer.realign(rec, ahead)

    def t_clock(self, rec: CycleRecord) -> float:
        """The loop clock's instant of the cycle's time rec.t (at which the reference is sampled):
        its deadline, or on a schedule anchored to a SYNC or a drive's timer, that SYNC (the
        deadline is read_offset after it)."""
        return rec.deadline - (self.pacer.read_offset if self.pacer.synced else 0.0)

    def refresh_offset(self) -> None:
        """The frames' stamp clock against the loop's (a stepped system time moves it)."""
        if self.stamp_offset_of is not None:
            self.stamp_offset = self.stamp_offset_of()

    def stop_sync(self) -> None:
        for io in self.buses.values():
            io.stop_sync()


__all__ = ["Schedule"]
