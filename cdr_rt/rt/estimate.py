"""The estimate stage: from the samples the read stage found to q, qd, qdd for the control law.

What the wall clock does to samples is handled here, in one place, with each sample's own time:
- Samples are differenced over their timestamps' spacing, not the nominal period: a late frame,
  or a frame the drive sampled while the host stalled, is as far from the previous one as the
  drive says (`dt` per joint), and the estimator (cdr_rt.estimation) takes that dt.
- A joint without a fresh sample this cycle is extrapolated from its last estimate (constant
  velocity) for at most the feedback watchdog's limit; its acceleration is held.
- A gap (a sample more than `max_gap_periods` after the previous one: a stalled host, lost
  frames) re-seeds that joint's estimator at the average velocity over the gap, instead of
  differentiating across it (a 50 ms stall read as one period is a 50x velocity); the
  estimators do that themselves (cdr_rt.estimation), this stage only tells the law.
- Either way the newest acceleration does not belong to a torque the TDE could pair it with:
  `hold` tells the law to keep its last Nhat (eq 18) for this cycle.

Ports (of the CycleRecord): `update` reads q_raw, stamp, fresh, q_motor and the torque sent last;
writes q, qd, qdd, dt, hold, finite. `law_inputs` reads q, qd, qdd, ref, dt, stamp and returns
the law's (q, reference) at the instant its torque acts.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from cdr_rt.estimation import EstimationConfig, make_estimator
from cdr_rt.estimation import compiled as compiled_or_plain
from cdr_rt.estimation.predict import LawInputs
from cdr_rt.rt.record import CycleRecord


class EstimateStage:
    def __init__(self, cfg: EstimationConfig, period: float, n: int, mbar: np.ndarray | None,
                 torque_lag: int = 0, acts_at_sync: bool = True):
        self.T = period
        self.n = n
        self.torque_lag = torque_lag
        self.acts_at_sync = acts_at_sync      # the command acts at the next SYNC, not on arrival
        # a sample the loop's own frame triggers (an MIT reply, a TPDO after the SYNC the loop sends) is
        # stamped at its instant: two of them close together after a late wake are that close, and its
        # instant moves with the loop's wake and compute time. A sample on a clock of its own (a
        # periodic SYNC, a drive's timer) belongs to its cycle's time: read in a burst, such samples are
        # a period apart whatever their receive stamps say.
        self.triggered = not acts_at_sync and torque_lag > 0
        self.min_spacing = 0.05 if self.triggered else 0.5
        self.cfg = self._lagged(cfg)
        self.gap = self.cfg.max_gap_periods * period
        self.est = make_estimator(self.cfg, period, mbar=mbar)
        self.law = self._law_inputs()
        self.last_stamp = np.full(n, -np.inf)     # stamp of the last sample fed to the estimator
        self._counts = np.zeros(2, dtype=np.int64)   # joint-cycles extrapolated, joint-gaps re-seeded across
        self._dt_est = np.full(n, period)         # the spacing the estimator takes (all T where uniform)
        self._prepare = _prepare
        self._warm()

    @property
    def extrapolated(self) -> int:
        """Joint-cycles predicted instead of measured."""
        return int(self._counts[0])

    @property
    def reseeded(self) -> int:
        """Joint-gaps the estimator re-seeded across."""
        return int(self._counts[1])

    def _warm(self) -> None:
        """Compile (or load) _prepare now with the record's own types: numba compiling in the first
        cycle holds the GIL for half a second, longer than the drives' command deadline."""
        rec = CycleRecord(self.n, self.T)
        self._prepare(rec.q_raw, rec.stamp, rec.fresh, np.full(self.n, -np.inf), rec.q, rec.qd, self.T, self.gap,
                      rec.dt, np.zeros(self.n), rec.hold, np.zeros(2, dtype=np.int64), self.min_spacing)

    def _lagged(self, cfg: EstimationConfig) -> EstimationConfig:
        """A torque shows in the samples `torque_lag` periods after it is commanded (the drive's
        feedback delay): a torque-driven observer takes its input that much later."""
        return dataclasses.replace(cfg, torque_delay=cfg.torque_delay + self.torque_lag)

    def reset(self, q: np.ndarray, stamp: np.ndarray) -> None:
        """Start at rest on the measured position (bumpless starts, resets)."""
        self.est.reset(np.array(q, dtype=float))
        self.last_stamp = np.array(stamp, dtype=float)

    def rebuild(self, cfg: EstimationConfig, mbar: np.ndarray | None, rec: CycleRecord) -> None:
        """A swapped controller brings its own estimation: start it from the present estimate."""
        self.cfg = self._lagged(cfg)
        self.gap = self.cfg.max_gap_periods * self.T
        self.est = make_estimator(self.cfg, self.T, mbar=mbar)
        self.law = self._law_inputs()
        self.est.reset(rec.q.copy(), rec.qd.copy(), rec.qdd.copy())

    def _law_inputs(self) -> LawInputs:
        """The predictor over the drives' sample-to-torque delay (`estimation.predict`): a fixed lead
        where the command acts at the next SYNC, else from each sample's stamp to the command."""
        if not self.cfg.predict:
            return LawInputs(0.0)
        if self.acts_at_sync:
            return LawInputs(self.torque_lag * self.T)
        return LawInputs(0.0, on_arrival=True, max_lead=(self.torque_lag + 1) * self.T)

    def law_inputs(self, rec: CycleRecord, now: float, t_ref: float | None = None):
        """(q, reference) for the law: at the instant its torque acts where `estimation.predict` says so,
        else the sample's own (rec.q, rec.ref, which the metrics and the safety stage keep). `now` (the
        command's instant) and `t_ref` (the instant of the cycle's time rec.t, at which rec.ref is
        sampled) are on the samples' stamp clock. The predicted arrays are the predictor's own, overwritten
        next cycle: the law copies them in, nothing keeps them."""
        law = self.law
        if not law.active:
            return rec.q, rec.ref
        return law.flat(self.est, rec.q, rec.qd, rec.qdd, rec.dt, law.on_arrival, rec.stamp, rec.ref, now, t_ref)

    def update(self, rec: CycleRecord, tau_last: np.ndarray) -> None:
        finite = self._prepare(rec.q_raw, rec.stamp, rec.fresh, self.last_stamp, rec.q, rec.qd, self.T, self.gap,
                               rec.dt, self._dt_est, rec.hold, self._counts, self.min_spacing)
        rec.finite = finite
        if not finite:            # the safety stage faults on it; nothing to estimate from
            rec.q[:] = rec.q_raw
            return
        # the samples' own spacing where it differs from the period; the estimator re-seeds a joint
        # whose sample follows a gap longer than max_gap_periods (cdr_rt.estimation)
        est = self.est
        if est.fuses_motor:      # the motor encoder beside the sample (cdr_rt.estimation.fused)
            est.observe_motor(rec.q_motor, rec.fresh)
        est.advance(rec.q, self._dt_est, tau_last, rec.qd, rec.qdd)


@compiled_or_plain
def _prepare(q_raw, stamp, fresh, last_stamp, q, qd, T, gap, dt_out, dt_est, hold_out, counts, min_spacing):
    """Per joint: the sample to feed into q (a fresh one, or the prediction from the last estimate q,
    qd), its spacing dt_out from the previous one (dt_est: the same, or T for every joint where each
    is within 5 % of it), whether the TDE must hold, and the counts of extrapolated joints and gaps;
    the bookkeeping in one call. False (nothing written but hold) where a sample is not finite."""
    n = q_raw.shape[0]
    for j in range(n):
        if not math.isfinite(q_raw[j]):
            for i in range(n):
                hold_out[i] = True
            return False
    uniform = True
    for j in range(n):
        if fresh[j]:
            x = q_raw[j]
            dt = stamp[j] - last_stamp[j]
            last_stamp[j] = stamp[j]
        else:   # no fresh sample: predict from the last estimate (the feedback watchdog bounds how long)
            x = q[j] + qd[j] * T
            dt = T
            last_stamp[j] += T
            counts[0] += 1
        if not dt > min_spacing * T:    # a repeat (same stamp) or a burst: read at the nominal spacing
            dt = T
        is_gap = fresh[j] and dt > gap
        if is_gap:
            counts[1] += 1
        if abs(dt - T) > 0.05 * T:
            uniform = False
        q[j] = x
        dt_out[j] = dt
        hold_out[j] = is_gap or not fresh[j]
    for j in range(n):
        dt_est[j] = T if uniform else dt_out[j]
    return True
