"""The law's inputs at the instant its torque acts: a predictor over the loop's known delay.

A torque computed from the sample taken at t_s acts from a later instant t_a = t_s + h, fixed by
the protocol (CiA 402 in CST applies an RPDO at the next SYNC after the one that sampled the
encoder; an MIT motor samples its state at a command's arrival and replies with it, so the
reply the loop reads is one period old when the next command acts; an ODrive applies a torque
on arrival, its encoder estimate a fraction of a period old). A law fed the state of t_s and
the reference of t_s reacts h late, a phase lag inside its loop; the classical remedy is the
Smith predictor [Smith 1957], and for a state-feedback law the state predictor over the input
delay [Kwon & Pearson 1980; Artstein 1982]: feed the law x(t_a) predicted from x(t_s) through
the model with the inputs known to act in between, and the reference of t_a.

Here the model is TDE's own: qdd = tau / J + f with f (= -N / J, eq 4) slowly varying over h.
A torque-driven observer (cdr_rt.estimation.base, `torque_delay`) already carries its estimate
over the torques applied since the sample, so its `q` and `qd` are those of t_a; this module
supplies the rest: the estimate of an observer that does not (the filters: q + h qd + h^2/2 qdd)
and the reference at t_a from its own derivatives (exact to second order; case 1's reference
moves at most ~0.5 rad/s, its third-derivative term over 1 ms is below 1e-9 rad).

[Smith 1957] O. J. M. Smith, "Closer control of loops with dead time", Chem. Eng. Progress
    53(5):217-219, 1957.
[Kwon & Pearson 1980] W. H. Kwon, A. E. Pearson, "Feedback stabilization of linear systems with
    delayed control", IEEE Trans. Autom. Control 25(2):266-269, 1980.
[Artstein 1982] Z. Artstein, "Linear systems with delayed controls: a reduction", IEEE Trans.
    Autom. Control 27(4):869-879, 1982.
"""

from __future__ import annotations

import numpy as np

from cdr_rt.controllers.base import Reference


def lead_reference(ref: Reference, h: float | np.ndarray) -> Reference:
    """The reference h seconds on, from its own derivatives (second order; ddq held)."""
    return Reference(ref.q + h * ref.dq + (0.5 * h * h) * ref.ddq, ref.dq + h * ref.ddq, ref.ddq)


def predict_position(q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, h: float | np.ndarray) -> np.ndarray:
    """q h seconds on at the estimated velocity and acceleration (an observer that carries nothing)."""
    return q + h * qd + (0.5 * h * h) * qdd


class LawInputs:
    """What the law sees each cycle: the position and reference at the instant its torque acts.

    Two kinds of drive: a command that acts at the next SYNC after the sample (CiA 402 on a
    periodic SYNC): a fixed `lead` [s] from the sample; and a command that acts on arrival (MIT,
    ODrive, a SYNC the loop sends after its commands): from each joint's sample stamp to the
    command's instant `now`, capped at `max_lead` (a stale sample is the estimate's business, not
    the predictor's). lead = 0 and not on_arrival: the law sees the sample, unchanged.

    The reference is led to the same instant from the instant it was sampled at: on a periodic SYNC
    that is the sample's SYNC (the cycle's time, so `ref_lead` = `lead`); on arrival, from `t_ref`,
    the clock instant of the cycle's time. A sample the loop's own command triggers (an MIT reply)
    was taken when the previous command arrived, about a period before the cycle's time; a sample
    that reaches the law late (a study's sensor delay) was taken before the reference's instant.
    Led from the sample's instant instead, the reference would be ahead of the instant the torque
    acts by that much, and the robot would track it that much early.

    An estimator that carries its estimate over its `torque_delay` intervals (a torque-driven
    observer: cdr_rt.estimation.base) has done that much of the prediction with the torques it
    knows; the rest, and all of it for one that does not, is carried at the estimated velocity and
    acceleration from its position estimate. The observer's intervals are the samples' last
    spacing; on arrival, the instant the torque acts may come sooner (an MIT reply after a late
    command is followed by a command on time): the rest is then negative, a step back from the
    carried estimate (exact for a constant acceleration). On a periodic SYNC the spacing passes
    the fixed lead only after skipped periods; there the carried estimate is kept (stepping back
    is worse under stalls: docs/accuracy.md).
    """

    def __init__(self, lead: float, on_arrival: bool = False, max_lead: float = 0.0,
                 ref_lead: float | None = None):
        self.lead = float(lead)
        self.ref_lead = self.lead if ref_lead is None else float(ref_lead)
        self.on_arrival = bool(on_arrival)
        self.max_lead = float(max_lead)

    @property
    def active(self) -> bool:
        return self.on_arrival or self.lead > 0.0

    def horizon(self, stamp: np.ndarray, now: float) -> np.ndarray | float:
        """Seconds from each joint's sample to the instant the torque acts."""
        if not self.on_arrival:
            return self.lead
        return np.clip(now - stamp, 0.0, self.max_lead)

    def __call__(self, est, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, ref: Reference,
                 dt: np.ndarray | None = None, stamp: np.ndarray | None = None,
                 now: float = 0.0, t_ref: float | None = None) -> tuple[np.ndarray, Reference]:
        """(q, ref) for the law; est: the estimator (None: none, the sample as it is)."""
        if not self.active:
            return q, ref
        h = self.lead if stamp is None else self.horizon(stamp, now)
        if not self.on_arrival:
            h_ref: float | np.ndarray = self.ref_lead
        else:
            h_ref = h if t_ref is None else min(max(now - t_ref, 0.0), self.max_lead)
        if est is None or est.predict_from_sample:     # carries nothing past the sample: all of h from it
            return predict_position(q, qd, qdd, h), lead_reference(ref, h_ref)
        delay = est.torque_delay
        if not delay:
            return predict_position(est.q, qd, qdd, h), lead_reference(ref, h_ref)
        # the observer's intervals: the samples' spacing, a period across a gap (carry_step)
        carried = est.period if dt is None else np.where((dt > 0.0) & (dt <= est.max_gap), dt, est.period)
        rest = h - delay * carried
        if not self.on_arrival:
            rest = np.maximum(rest, 0.0)
        return predict_position(est.q, qd, qdd, rest), lead_reference(ref, h_ref)
