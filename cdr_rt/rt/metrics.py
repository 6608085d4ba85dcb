"""Tracking metrics: the error of each fresh sample against the reference at its own instant,
its RMS and maximum per joint, over the whole run and after the first second of the motion.

"After 1 s" is one rule (`settled`), used by the control loop (the record stage) and the
lockstep study (cdr_rt.study.runner) alike.

Ports (of the CycleRecord): reads q, stamp (through the estimate stage's last_stamp), fresh, t,
k, ref, wake_delay; writes nothing of it (the error per joint is `Tracking.e`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from cdr_rt.estimation import compiled
from cdr_rt.rt.record import CycleRecord

SETTLE_S = 1.0       # the "after 1 s" metrics leave out the motion's first second (its transient)


def settled(elapsed_s: float, period: float) -> bool:
    """Whether a sample `elapsed_s` after the motion's start counts in the "after 1 s" metrics:
    from the cycle at 1 s on. Half a period of slack, so the float rounding of a sum or difference
    of cycle times neither adds nor drops the cycle at exactly 1 s."""
    return elapsed_s >= SETTLE_S - 0.5 * period


def settle_cycles(period: float) -> int:
    """The first cycle (from the motion's start, cycle 0 at t = 0) that `settled` counts."""
    k = max(int(SETTLE_S / period) - 1, 0)
    while not settled(k * period, period):
        k += 1
    return k


class Tracking:
    """Running sums per joint; the largest error in the second after the longest wake delay."""

    def __init__(self, n: int, period: float):
        self.T = period
        self.sum2, self.sum2_after = np.zeros(n), np.zeros(n)
        self.max, self.max_after = np.zeros(n), np.zeros(n)
        self.count, self.count_after = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
        self.e = np.zeros(n)                     # this cycle's error per joint
        self._prev_ref = np.zeros((3, n))        # the last cycle's reference (q, dq, ddq) and its time
        self._prev_t = -math.inf
        # (wake delay [s], max |e| over the next second [rad], t)
        self.longest_wake_error: tuple[float, float, float] | None = None
        self._after_stall: tuple[float, float, int] | None = None
        self._judge = _judge
        ref = np.zeros(n)
        self._judge(ref, ref, 0.0, False, ref, ref, ref, self._prev_ref.copy(), math.inf,
                    np.zeros(n, dtype=np.bool_), False, False, self.e, self.sum2.copy(), self.max.copy(),
                    self.count.copy(), self.sum2.copy(), self.max.copy(), self.count.copy())  # compile it now

    def restart(self) -> None:
        """The reference's history restarts (a begin): the next sample is judged at its cycle."""
        self._prev_t = -math.inf

    def judge(self, rec: CycleRecord, stamps: np.ndarray, base: float, stamped: bool, running: bool,
              after: bool) -> np.ndarray:
        """The cycle's error (each sample against the reference at its own instant) and, where
        `running` (and `after`: settled), the metrics of the fresh samples.

        A sample of the periodic SYNC the schedule is anchored to (CiA 402) belongs to its SYNC's
        cycle (Reader.sync_ahead relabels a read that ran past the next one), exactly; its frame's
        receive stamp is later by the transit. Every other sample is as old as its stamp says
        (`stamped`: its instant is `stamps[j] - base` from the cycle's time): an MIT reply holds the
        state when the previous command arrived; a drive's timer (ODrive) drifts on its own crystal.
        Judged at the cycle's time, the wall clock's jitter in that instant would count as tracking
        error. The reference at the sample's instant is carried from the nearer of this cycle's and
        the last cycle's reference by its own derivatives (second order:
        cdr_rt.estimation.predict.lead_step's rule), so no reference source is asked for
        another instant."""
        ref = rec.ref
        worst = self._judge(rec.q, stamps, base, stamped, ref.q, ref.dq, ref.ddq, self._prev_ref,
                            rec.t - self._prev_t, rec.fresh, running, after, self.e,
                            self.sum2, self.max, self.count, self.sum2_after, self.max_after, self.count_after)
        self._prev_t = rec.t
        if running:
            self._stall_error(rec, worst)
        return self.e

    def _stall_error(self, rec: CycleRecord, worst_now: float) -> None:
        # the error a long wake delay caused: the largest |e| in the second after it
        if rec.wake_delay > 2 * self.T and (self.longest_wake_error is None
                                             or rec.wake_delay > self.longest_wake_error[0]):
            self._after_stall = (rec.wake_delay, 0.0, rec.k)
        if self._after_stall is not None:
            late, worst, k0 = self._after_stall
            worst = max(worst, worst_now)
            self._after_stall = (late, worst, k0)
            if self.longest_wake_error is None or late >= self.longest_wake_error[0]:
                self.longest_wake_error = (late, worst, k0 * self.T)
            if rec.k - k0 > int(1.0 / self.T):
                self._after_stall = None

    def summary(self) -> dict[str, Any]:
        deg = 180.0 / math.pi
        out: dict[str, Any] = {
            "rms_deg": (np.sqrt(self.sum2 / np.maximum(self.count, 1)) * deg).tolist(),
            "max_deg": (self.max * deg).tolist(),
            "rms_deg_after_1s": (np.sqrt(self.sum2_after / np.maximum(self.count_after, 1)) * deg).tolist(),
            "max_deg_after_1s": (self.max_after * deg).tolist()}
        w = self.longest_wake_error
        out["longest_wake"] = None if w is None else {"delay_s": w[0], "max_error_deg_after": w[1] * deg,
                                                      "at_s": w[2]}
        return out


@compiled
def _judge(q, stamps, base, stamped, ref_q, ref_dq, ref_ddq, prev, back, fresh, count, after, e,
           sum2, mx, cnt, sum2_after, mx_after, cnt_after):
    """Tracking.judge, per joint, in one call: e = reference at the sample's instant - sample,
    the instant `stamps[j] - base` seconds from the cycle's time where `stamped` (else the cycle's
    time); the reference from this cycle's (ref_*) or, nearer, the last cycle's (`prev`, `back`
    seconds before). Accumulates the fresh samples' squares and maxima where `count` (and `after`);
    returns the largest |e| among them. Then `prev` holds this cycle's reference."""
    worst = 0.0
    for j in range(q.shape[0]):
        h = stamps[j] - base if stamped else 0.0
        if h == 0.0:
            r = ref_q[j]
        elif h < -0.5 * back:
            d = h + back
            r = prev[0, j] + d * prev[1, j] + 0.5 * d * d * prev[2, j]
        else:
            r = ref_q[j] + h * ref_dq[j] + 0.5 * h * h * ref_ddq[j]
        ej = r - q[j]
        e[j] = ej
        if count and fresh[j]:
            a = abs(ej)
            sum2[j] += ej * ej
            cnt[j] += 1
            if a > mx[j]:
                mx[j] = a
            if after:
                sum2_after[j] += ej * ej
                cnt_after[j] += 1
                if a > mx_after[j]:
                    mx_after[j] = a
            if a > worst:
                worst = a
    for j in range(q.shape[0]):
        prev[0, j] = ref_q[j]
        prev[1, j] = ref_dq[j]
        prev[2, j] = ref_ddq[j]
    return worst


__all__ = ["SETTLE_S", "Tracking", "settle_cycles", "settled"]
