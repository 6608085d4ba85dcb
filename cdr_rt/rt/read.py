"""The read stage: drain every bus, wait (bounded) for each joint's fresh sample, supervise the drives.

It fills the cycle record's raw samples (position, its own timestamp, the torque the drive
reports, the motor encoder where the drive reports one besides the position) and their
freshness; what to do about a bus, a drive or a frame that went wrong is
the safety stage's call. Every read of a bus goes through drivers.bus_io.BusIO, which turns a
failing bus into a flag instead of an exception.

Ports (of the CycleRecord): reads k, t, deadline (the wait's bound); writes q_raw, stamp,
tau_meas, q_motor, fresh, stale. `sync_ahead` reads fresh, stamp, k.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from cdr_rt.estimation import compiled
from cdr_rt.rt.record import CycleRecord

POLL_S = 0.0001        # one bus poll while waiting for fresh feedback (the wait itself is bounded)


class Reader:
    def __init__(self, buses: dict, drivers: Sequence, clock, read_wait: float):
        self.buses = buses
        self.ios = list(buses.values())
        self.drivers = list(drivers)
        self.clock = clock
        self.read_wait = read_wait            # [s] after the deadline
        self.frames_seen = [0] * len(self.drivers)        # each joint's Feedback.frames at its last fresh sample
        self._joints = [(i, d, d.feedback) for i, d in enumerate(self.drivers)]
        # drivers whose motor encoder comes in a frame of its own, after the position's (CiA 402's TPDO3:
        # on the wire behind every joint's TPDO1 by its higher COB-ID): a fresh sample waits for it too
        self._motor_frames = [(i, d.feedback) for i, d in enumerate(self.drivers) if d.feedback.motor_expected]
        self.waited = 0                       # cycles that waited for feedback
        self.wait_timeouts = 0                # cycles whose wait ended without every sample
        # drive-timed schedules: which SYNC each joint's newest sample belongs to, counted from the
        # samples' own stamps (their spacing in periods), so it survives lost and late frames
        n = len(self.drivers)
        self._sample_k = np.full(n, -1, dtype=np.int64)
        self._sample_stamp = np.zeros(n)
        self._votes = np.zeros((n, 5), dtype=np.int64)     # sample index - cycle index, -2..2
        self._settled = np.zeros(n, dtype=np.bool_)
        self._relabels = np.zeros(1, dtype=np.int64)
        self.ahead = 0                        # cycles whose read found the next SYNC's samples
        _sync_ahead(0, 1.0, np.zeros(n, dtype=np.bool_), np.zeros(n), self._sample_k.copy(),
                    self._sample_stamp.copy(), self._votes.copy(), self._settled.copy(), self._relabels.copy(),
                    self.VOTE_WINDOW)         # compile (or load) it now, not in the first cycle

    @property
    def relabelled(self) -> int:
        """Corrections of a joint's count (Reader.sync_ahead)."""
        return int(self._relabels[0])

    def reset(self) -> None:
        self.frames_seen[:] = [d.feedback.frames for d in self.drivers]
        self._sample_k[:] = -1
        self._votes[:] = 0
        self._settled[:] = False

    VOTE_WINDOW = 200      # fresh samples per joint that settle (and later re-check) its count

    def sync_ahead(self, rec: CycleRecord, T: float) -> int:
        """Drive-timed schedules: by how many SYNCs the newest fresh sample is ahead of this cycle.

        A read that ran past the next SYNC (a late wake, a long drain) finds that SYNC's samples as
        well and keeps the newest. Labelled with this cycle's time, they would put the state one
        period ahead of the reference, and the next cycle would find nothing fresh (the sample it
        was due was already taken): a jolt to the sliding variable and a stale cycle, neither of
        which lockstep timing emulation shows because there a read takes no time. Measured on the
        wall clock (the default run, 60 s): RMS after 1 s 0.075-0.096 deg with the samples
        labelled by the cycle that read them, 0.039 deg (the lockstep figure) labelled by their SYNC.
        The loop makes such a cycle the cycle of its samples instead (Pacer.realign): skipped,
        like an overrun.

        Each joint's count starts at the cycle of its first fresh sample and moves on by the
        samples' stamp spacing in periods. The start may be off by one (a late first read takes
        the next SYNC's sample; a frame still on its way belongs to the SYNC before), so the count
        is settled by a vote: over VOTE_WINDOW fresh samples, most reads find their own SYNC's
        sample, and a count whose most common offset from the cycle is not 0 is corrected by it.
        No realignment before a joint's count is settled; the vote repeats every window."""
        ahead = _sync_ahead(rec.k, T, rec.fresh, rec.stamp, self._sample_k, self._sample_stamp, self._votes,
                            self._settled, self._relabels, self.VOTE_WINDOW)
        if ahead:
            self.ahead += 1
        return ahead

    def _all_fresh(self) -> bool:
        seen = self.frames_seen
        for i, _, fb in self._joints:
            if fb.frames == seen[i]:
                return False
        for _, fb in self._motor_frames:
            if fb.motor_stamp < fb.sample_time:
                return False
        return True

    def read(self, rec: CycleRecord, wait: bool = True) -> None:
        now = rec.woke
        for io in self.ios:
            io.drain(now)
        if wait and self.read_wait > 0.0 and not self._all_fresh():
            self.waited += 1
            until = rec.deadline + self.read_wait
            clock = self.clock
            while not self._all_fresh():
                if clock.now() >= until or any(io.broken for io in self.ios):
                    self.wait_timeouts += 1
                    break
                for io in self.ios:
                    io.receive(POLL_S, clock.now())
            now = clock.now()
        # The drives' time-based checks (heartbeat loss) judge the time since a frame was last
        # dispatched; right after the host itself stalled, frames sent meanwhile may still be on
        # their way into the process (a pipe's reader thread, a socket): judge next cycle instead.
        if rec.wake_delay <= rec.period:
            for d in self.drivers:
                d.supervise(now)
        self._take(rec)

    def _take(self, rec: CycleRecord) -> None:
        """Each joint's newest sample into the record, where one came since the last cycle."""
        seen = self.frames_seen
        fresh, stale = rec.fresh, rec.stale
        for i, _, fb in self._joints:
            frames = fb.frames
            if frames != seen[i]:
                seen[i] = frames
                fresh[i] = True
                stale[i] = 0
                rec.q_raw[i] = fb.position
                rec.stamp[i] = t = fb.sample_time
                rec.tau_meas[i] = fb.torque
                # the motor encoder only with its own sample (at or after the position's): else none this cycle
                rec.q_motor[i] = fb.motor_position if fb.motor_stamp >= t else math.nan
            else:
                fresh[i] = False
                stale[i] += 1


@compiled
def _sync_ahead(k, T, fresh, stamps, sk, st, votes, settled, relabels, window):
    """Reader.sync_ahead's counting, per joint (compiled: it runs every cycle)."""
    ahead = 0
    for i in range(fresh.shape[0]):
        if not fresh[i]:
            continue
        if sk[i] < 0:
            sk[i] = k
        else:
            step = round((stamps[i] - st[i]) / T)
            if step > 0:
                sk[i] += step
        st[i] = stamps[i]
        d = sk[i] - k
        v = min(max(d, -2), 2) + 2
        votes[i, v] += 1
        total = 0
        best = 0
        for c in range(5):
            total += votes[i, c]
            if votes[i, c] > votes[i, best]:
                best = c
        if total >= window:
            mode = best - 2
            if mode != 0:
                sk[i] -= mode
                d -= mode
                relabels[0] += 1
            for c in range(5):
                votes[i, c] = 0
            settled[i] = True
        if d > ahead and settled[i]:
            ahead = d
    return ahead
