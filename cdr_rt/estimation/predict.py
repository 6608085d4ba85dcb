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
from cdr_rt.estimation.base import compiled

_F8 = np.dtype(np.float64)


def _ahead(x, v, a, h):
    """x h seconds on at velocity v and acceleration a (second order: exact for a constant a)."""
    return x + h * v + (0.5 * h * h) * a


ahead = compiled(_ahead)


def _horizon(i, stamp, stamped, now, lead, max_lead):
    """Seconds from joint i's sample to the instant the torque acts: now - its stamp in [0, max_lead]
    (stamped), else the fixed lead."""
    if not stamped:
        return lead
    h = now - stamp[i]
    if h < 0.0:
        h = 0.0
    if h > max_lead:
        h = max_lead
    return h


horizon = compiled(_horizon)


def lead_step(q, qd, qdd, stamp, dt, rq, rdq, rddq, q_out, ref_out, lead, stamped, max_lead, now,
              ref_lead, ref_at_h, delay, clamp, period, max_gap):
    """The law's inputs (flat arrays): q_out the position q carried over each joint's horizon less
    the `delay` intervals an observer has carried already (its intervals the samples' spacing dt, a
    period across a gap or where dt is not positive; the rest floored at 0 where `clamp`), and the
    reference's rows (q, dq, ddq) in ref_out led by ref_lead (by the horizon where ref_at_h), with
    ddq held: the predictor over the input delay [Kwon & Pearson 1980] on TDE's model (eq 4).
    False, nothing written, where the arrays' sizes do not fit together."""
    m, r = q.shape[0], rq.shape[0]
    if (qd.shape[0] != m or qdd.shape[0] != m or stamp.shape[0] != m or dt.shape[0] != m or q_out.shape[0] != m
            or rdq.shape[0] != r or rddq.shape[0] != r or ref_out.shape[1] != r or (ref_at_h and r != m)):
        return False
    for i in range(m):
        h = horizon(i, stamp, stamped, now, lead, max_lead)
        if delay:
            c = dt[i]
            if not (c > 0.0 and c <= max_gap):
                c = period
            h = h - delay * c
            if clamp and h < 0.0:
                h = 0.0
        q_out[i] = ahead(q[i], qd[i], qdd[i], h)
    for i in range(r):
        hr = horizon(i, stamp, stamped, now, lead, max_lead) if ref_at_h else ref_lead
        ref_out[0, i] = ahead(rq[i], rdq[i], rddq[i], hr)
        ref_out[1, i] = rdq[i] + hr * rddq[i]
        ref_out[2, i] = rddq[i]
    return True


def _lane(a, shape: tuple[int, ...], name: str) -> np.ndarray:
    """a as the kernel's flat, C-contiguous, writable float64 array over `shape` (the common case as it
    is; another layout, dtype or a read-only array would make numba compile a second signature)."""
    if type(a) is np.ndarray and a.shape == shape and a.dtype == _F8 and a.flags.c_contiguous and a.flags.writeable:
        return a if len(shape) == 1 else a.reshape(-1)
    try:
        return np.array(np.broadcast_to(np.asarray(a, dtype=float), shape), dtype=float).reshape(-1)
    except ValueError:
        raise ValueError(f"predictor: {name} shaped {np.shape(a)}, expected {shape}") from None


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

    The arrays returned are the predictor's own, overwritten by its next call: the law copies them in.
    """

    def __init__(self, lead: float, on_arrival: bool = False, max_lead: float = 0.0,
                 ref_lead: float | None = None):
        self.lead = float(lead)
        self.ref_lead = self.lead if ref_lead is None else float(ref_lead)
        self.on_arrival = bool(on_arrival)
        self.max_lead = float(max_lead)
        self.active = self.on_arrival or self.lead > 0.0
        self._kernel = compiled(lead_step)
        self._fit(0, 0)
        self._warm()

    def _warm(self) -> None:
        """Compile (or load) the kernel now with the loop's types, not in the first cycle."""
        v = np.zeros(2)
        self._kernel(v, v, v, v, v, v, v, v, np.zeros(2), np.zeros((3, 2)), self.lead, self.on_arrival,
                     self.max_lead, 0.0, self.ref_lead, self.on_arrival, 1, not self.on_arrival, 1.0, 1.0)

    def _fit(self, m: int, r: int) -> None:
        """The outputs for m samples and a reference of r values."""
        self._q_out = np.zeros(m)
        self._ref_out = np.zeros((3, r))
        self._ref_law = Reference(self._ref_out[0], self._ref_out[1], self._ref_out[2])

    def __call__(self, est, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, ref: Reference,
                 dt: np.ndarray | None = None, stamp: np.ndarray | None = None,
                 now: float = 0.0, t_ref: float | None = None) -> tuple[np.ndarray, Reference]:
        """(q, ref) for the law; est: the estimator (None: none, the sample as it is)."""
        if not self.active:
            return q, ref
        shape, rshape = np.shape(q), np.shape(ref.q)
        none = np.zeros(int(np.prod(shape)))       # no stamps, no spacing (dt <= 0: a period)
        q_law, ref_law = self.flat(
            est, _lane(q, shape, "q"), _lane(qd, shape, "qd"), _lane(qdd, shape, "qdd"),
            none if dt is None else _lane(dt, shape, "dt"), stamp is not None and self.on_arrival,
            none if stamp is None else _lane(stamp, shape, "stamp"),
            Reference(*(_lane(a, rshape, "ref") for a in (ref.q, ref.dq, ref.ddq))), now, t_ref)
        if len(shape) == 1 and len(rshape) == 1:
            return q_law, ref_law
        return q_law.reshape(shape), Reference(*(a.reshape(rshape) for a in (ref_law.q, ref_law.dq, ref_law.ddq)))

    def flat(self, est, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, dt: np.ndarray, stamped: bool,
             stamp: np.ndarray, ref: Reference, now: float, t_ref: float | None) -> tuple[np.ndarray, Reference]:
        """`__call__` (active) on flat float64 arrays of one size, as the control loop's record holds
        them (stamped: the horizons from `stamp`, else the fixed lead; dt <= 0: a period), and a flat
        reference."""
        if est is None or est.predict_from_sample:     # carries nothing past the sample: all of h from it
            src, delay, period, max_gap = q, 0, 0.0, 0.0
        else:
            src, delay, period, max_gap = est.position, est.torque_delay, est.period, est.max_gap
            if src.ndim != 1:
                src = src.reshape(-1)
        if not self.on_arrival:
            h_ref, at_h = self.ref_lead, False
        elif t_ref is None:
            h_ref, at_h = 0.0, True
        else:
            h_ref, at_h = min(max(now - t_ref, 0.0), self.max_lead), False
        rq, rdq, rddq = ref.q, ref.dq, ref.ddq
        rshape = rq.shape
        if q.size != self._q_out.shape[0] or rshape[0] != self._ref_out.shape[1]:
            self._fit(q.size, rshape[0])            # the first call, or other sizes: outputs that fit them
        if not self._kernel(src, qd, qdd, stamp, dt, _lane(rq, rshape, "ref.q"), _lane(rdq, rshape, "ref.dq"),
                            _lane(rddq, rshape, "ref.ddq"), self._q_out, self._ref_out, self.lead, stamped,
                            self.max_lead, float(now), float(h_ref), at_h, delay, not self.on_arrival, period, max_gap):
            sizes = [np.size(a) for a in (q, src, qd, qdd, stamp, dt)]
            raise ValueError(f"predictor: the samples' sizes (q, estimate, qd, qdd, stamp, dt) {sizes} and the "
                             f"reference's {np.size(rq)}{' (led by their horizons)' if at_h else ''} do not fit")
        return self._q_out, self._ref_law
