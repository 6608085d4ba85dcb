"""The wait stage: absolute deadlines, overrun accounting, the overrun policy, and what to log.

Deadlines are absolute (t0 + k T), so N cycles take N periods without drift. Where the drives
sample on a SYNC the loop does not produce itself (a periodic transmit: the kernel's broadcast
manager on SocketCAN, the simulated robot's clock on `cdr_sim`), the schedule is anchored to that
SYNC: the loop wakes `read_offset` after each SYNC, reads that SYNC's feedback, and its commands
must leave before the next SYNC. A wake after the next SYNC has missed it: that is the overrun.

Overruns on a shared machine are routine; a WARNING every second buries the ones that matter.
They are counted (total, per second over the last minute, worst streak, longest wake delay),
shown in the status, and logged as a WARNING only when a configured rate or streak is passed
(ros2_control's throttled "Overrun detected" got a process killed by its log volume: #2236).
"""

from __future__ import annotations

import collections
import logging
import math

from cdr_rt.rt.record import CycleRecord
from cdr_rt.rt.timing import LoopStats

log = logging.getLogger("cdr_rt.rt.loop")


class OverrunMonitor:
    """Rates and streaks of overruns; decides when an overrun is worth a WARNING."""

    def __init__(self, warn_rate: float, warn_streak: int, quiet_s: float = 10.0):
        self.warn_rate = warn_rate            # overruns per second over the last second
        self.warn_streak = warn_streak        # consecutive overrunning cycles
        self.quiet_s = quiet_s                # at most one WARNING per this many seconds
        self.per_second: collections.deque = collections.deque(maxlen=60)
        self._sec_start: float | None = None
        self._sec_count = 0
        self._last_warn = -math.inf
        self.warnings = 0
        self.longest = 0.0                    # longest wake delay seen [s]
        self.longest_at: float | None = None  # loop time of it

    def add(self, now: float, late: float, overrun: bool, streak: int, t: float) -> None:
        if late > self.longest:
            self.longest, self.longest_at = late, t
        if self._sec_start is None:
            self._sec_start = now
        while now - self._sec_start >= 1.0:
            self.per_second.append(self._sec_count)
            self._sec_count = 0
            self._sec_start += 1.0
        if overrun:
            self._sec_count += 1
            rate = self._sec_count
            if (rate >= self.warn_rate or streak >= self.warn_streak) and now - self._last_warn >= self.quiet_s:
                self._last_warn = now
                self.warnings += 1
                log.warning("overruns: %d in the last second, streak %d, this wake %.2f ms late at t=%.3f s "
                            "(warns above %g/s or a streak of %d; counts in the status)",
                            rate, streak, late * 1e3, t, self.warn_rate, self.warn_streak)

    def summary(self) -> dict:
        rates = list(self.per_second)
        return {"per_second_last": rates[-1] if rates else self._sec_count,
                "per_second_max_last_minute": max(rates, default=self._sec_count),
                "per_second_mean_last_minute": (sum(rates) / len(rates)) if rates else float(self._sec_count),
                "warnings": self.warnings, "longest_wake_s": self.longest, "longest_wake_at_s": self.longest_at}


class Pacer:
    """Sleeps to each cycle's deadline and accounts for how late it woke."""

    def __init__(self, clock, period: float, policy: str, stats: LoopStats, monitor: OverrunMonitor,
                 read_offset: float = 0.0):
        self.clock = clock
        self.T = period
        self.policy = policy
        self.stats = stats
        self.monitor = monitor
        self.read_offset = read_offset        # after the SYNC [s] (drive-timed schedules only)
        self.t0 = 0.0
        self.synced = False                   # anchored to a SYNC the loop does not produce

    def anchor(self, now: float, sync_start: float | None = None, k: int = 0) -> float:
        """Schedule cycle k (0 at the first start; the cycle reached, after a reset) at now, or at
        the first SYNC after now plus the read offset. Returns when cycle k is due."""
        if sync_start is None:
            self.synced = False
            first = now
        else:
            self.synced = True
            n = max(0, math.ceil((now - sync_start - self.read_offset) / self.T - 1e-9))
            first = sync_start + n * self.T + self.read_offset
        self.t0 = first - k * self.T
        return first

    def resume(self, k: int) -> None:
        """Continue the schedule at cycle k from now (after a blocking request in the loop thread)."""
        now = self.clock.now()
        behind = now - (self.t0 + k * self.T)
        if behind <= 0:
            return
        if self.synced:
            self.t0 += math.ceil(behind / self.T - 1e-9) * self.T
        else:
            self.t0 = now - k * self.T

    def realign(self, rec: CycleRecord, ahead: int) -> None:
        """The read found the samples of a SYNC `ahead` periods after this cycle's (Reader.sync_ahead):
        this becomes that SYNC's cycle; the periods in between are skipped, and it counts as an
        overrun (this cycle's own SYNC went by without a command computed from its sample)."""
        st = self.stats
        st.overruns += 1
        st.skipped += ahead
        rec.missed += ahead
        rec.k += ahead
        rec.deadline += ahead * self.T
        rec.t = rec.k * self.T
        rec.late = rec.woke - rec.deadline

    def wait(self, rec: CycleRecord) -> None:
        T, st = self.T, self.stats
        deadline = self.t0 + rec.k * T
        woke = self.clock.sleep_until(deadline)
        late = woke - deadline
        st.hist["wake"].add(late if late > 0.0 else 0.0)
        # a drive-timed cycle overruns when it wakes after the next SYNC (its command misses it);
        # a host-timed one when it wakes a whole period late
        budget = T - self.read_offset if self.synced else T
        overrun = late > budget
        rec.missed = 0
        if overrun:
            st.overruns += 1
            st.streak += 1
            if st.streak > st.max_streak:
                st.max_streak = st.streak
            if self.policy == "skip":
                rec.missed = int((late - budget) / T) + 1 if self.synced else int(late / T)
                st.skipped += rec.missed
                rec.k += rec.missed
                deadline += rec.missed * T
                late = woke - deadline
        else:
            st.streak = 0
        delay = woke - (deadline - rec.missed * T)          # how late it woke for the cycle it was due
        self.monitor.add(woke, delay, overrun, st.streak, rec.k * T)
        rec.deadline, rec.woke, rec.late, rec.wake_delay, rec.t = deadline, woke, late, delay, rec.k * T
