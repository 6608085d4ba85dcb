"""The final stage between the controller and the drivers; no controller can bypass it.

Every limit comes from config. A fault latches: motion never resumes by itself, only
after an explicit reset. Pure logic: no CAN, no clock (times are arguments).

Each check is written once, as a compiled verdict over the joints (numba, the `sim` extra; plain
Python without it): the common case (all within limits) costs one call, and only a hit is
diagnosed here into a Fault with its message.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cdr_rt.controllers import Controller, Reference
from cdr_rt.controllers.kernel import HAVE_NUMBA, row_kernel

log = logging.getLogger(__name__)

# Fault causes (stable strings: tests, telemetry and the control socket use them)
NONFINITE_TORQUE = "nonfinite_torque"
TORQUE_RANGE = "torque_out_of_range"
NONFINITE_INTERNAL = "nonfinite_internal"
GAIN_BOUNDS = "gain_out_of_bounds"
STALE_FEEDBACK = "stale_feedback"
BAD_FEEDBACK = "bad_feedback"
POSITION_LIMIT = "position_limit"
VELOCITY_LIMIT = "velocity_limit"
TRACKING_ERROR = "tracking_error"
DRIVER_FAULT = "driver_fault"
OVERRUN = "overrun_streak"
BUS_ERROR = "bus_error"
INTERNAL_ERROR = "internal_error"       # the control cycle itself raised
# Faults after which the measured state cannot be trusted: 'hold' escalates to 'disable'.
NO_FEEDBACK = {STALE_FEEDBACK, BAD_FEEDBACK, DRIVER_FAULT, BUS_ERROR, INTERNAL_ERROR}


@dataclass(frozen=True)
class Fault:
    cause: str
    joint: str | None
    detail: str
    cycle: int
    time: float
    values: dict[str, Any] = field(default_factory=dict)

    def __str__(self) -> str:
        j = f" joint {self.joint}" if self.joint else ""
        return f"FAULT {self.cause}{j} at cycle {self.cycle} (t={self.time:.3f} s): {self.detail}"

    def as_dict(self) -> dict[str, Any]:
        return {"cause": self.cause, "joint": self.joint, "detail": self.detail, "cycle": self.cycle,
                "time": self.time, "values": self.values}


class Safety:
    def __init__(self, joints: Sequence, cfg, period: float):
        self.names = [j.name for j in joints]
        lim = [j.limits for j in joints]
        self.tau_max = np.array([l.torque for l in lim])
        self.tau_fault = self.tau_max * cfg.torque_fault_ratio
        rate = [l.torque_rate if l.torque_rate is not None else math.inf for l in lim]
        self.dtau_max = np.array(rate) * period
        self._rate_limits = bool(np.isfinite(self.dtau_max).any())
        self.q_min = np.radians([l.lower_deg for l in lim])
        self.q_max = np.radians([l.upper_deg for l in lim])
        margin = np.radians([l.soft_margin_deg for l in lim])
        self.soft_min, self.soft_max = self.q_min + margin, self.q_max - margin
        self.qd_max = np.radians([l.velocity_deg_s for l in lim])
        self.e_max = np.radians([l.tracking_error_deg for l in lim])
        self.cfg = cfg
        self.period = period
        self.fault: Fault | None = None
        self.clamped = np.zeros(len(joints), dtype=np.int64)       # cycles a joint's torque was clamped
        self.clamped_total = 0                                       # their sum (the telemetry row's)
        self.rate_limited = np.zeros(len(joints), dtype=np.int64)
        self.ref_clamped = np.zeros(len(joints), dtype=np.int64)
        self.last_tau = np.zeros(len(joints))
        self.faults_seen: list[Fault] = []
        self._tau_out = np.zeros(len(joints))
        self._counts = np.zeros((2, len(joints)), dtype=np.int64)
        if HAVE_NUMBA:
            self._warm()

    def _warm(self) -> None:
        """Compile (or load from numba's cache) the checks now, not in the first control cycle."""
        z = np.zeros(len(self.names))
        _ref_inside(z, self.soft_min, self.soft_max)
        _state_ok(z, z, z, self.soft_min, self.soft_max, self.q_min, self.q_max, self.qd_max, self.e_max)
        _state_code(z, z, z, self.q_min, self.q_max, self.qd_max, self.e_max)
        _limit(z, self.tau_fault, self.tau_max, self.dtau_max, False, z.copy(), z.copy(), self._counts.copy())

    # ------------------------------------------------------------------ latch
    def trip(self, cause: str, joint: int | str | None, detail: str, cycle: int, t: float, **values) -> Fault:
        if self.fault is None:
            name = self.names[joint] if isinstance(joint, (int, np.integer)) else joint
            self.fault = Fault(cause, name, detail, cycle, t, {k: _plain(v) for k, v in values.items()})
            self.faults_seen.append(self.fault)
            log.error("%s", self.fault)      # once, with its cause, the joint and the values
        return self.fault

    def reset(self) -> None:
        self.fault = None
        self.last_tau[:] = 0.0

    # ------------------------------------------------------------------ stages
    def clamp_reference(self, ref: Reference) -> Reference:
        """Soft position limits: the reference is kept inside the hard limits by the margin."""
        if _ref_inside(ref.q, self.soft_min, self.soft_max):
            return ref
        q = np.minimum(np.maximum(ref.q, self.soft_min), self.soft_max)
        if np.any(q != ref.q):
            hit = q != ref.q
            self.ref_clamped += hit
            return Reference(q, np.where(hit, 0.0, ref.dq), np.where(hit, 0.0, ref.ddq))
        return ref

    def check_reference(self, q: np.ndarray, qd: np.ndarray, ref: Reference, cycle: int, t: float) -> Reference:
        """clamp_reference, then check_state: the reference the law gets. The common case (the
        reference inside the soft limits, the state inside the hard ones) is one compiled verdict
        of the same two checks; anything else clamps, counts and diagnoses."""
        if _state_ok(q, qd, ref.q, self.soft_min, self.soft_max, self.q_min, self.q_max, self.qd_max, self.e_max):
            return ref
        ref = self.clamp_reference(ref)
        self.check_state(q, qd, ref, cycle, t)
        return ref

    def check_state(self, q: np.ndarray, qd: np.ndarray, ref: Reference, cycle: int, t: float) -> None:
        if self.fault is not None:
            return
        code, j = _state_code(q, qd, ref.q, self.q_min, self.q_max, self.qd_max, self.e_max)
        if code == _OK:
            return
        if code == _BAD:
            self.trip(BAD_FEEDBACK, j, f"position is {q[j]}", cycle, t, q=q)
        elif code == _POSITION:
            self.trip(POSITION_LIMIT, j, f"position {math.degrees(q[j]):.2f} deg outside the hard limits "
                      f"[{math.degrees(self.q_min[j]):.1f}, {math.degrees(self.q_max[j]):.1f}] deg", cycle, t, q=q)
        elif code == _VELOCITY:
            self.trip(VELOCITY_LIMIT, j, f"velocity {math.degrees(qd[j]):.1f} deg/s above "
                      f"{math.degrees(self.qd_max[j]):.1f} deg/s", cycle, t, qd=qd)
        else:
            e = np.abs(ref.q - q)
            self.trip(TRACKING_ERROR, j, f"tracking error {math.degrees(e[j]):.2f} deg above "
                      f"{math.degrees(self.e_max[j]):.1f} deg", cycle, t, e=e)

    def check_io(self, buses, drivers, rec, timeout_cycles: int) -> None:
        """The watchdogs of the read stage: a bus that failed, a frame that does not decode, a drive
        that reports a fault, a joint without a fresh sample for more than `timeout_cycles`."""
        if self.fault is not None:
            return
        for io in buses:
            if io.broken or io.protocol_errors:
                self._bus_fault(io, rec)
                return
        for d in drivers:
            if d.fault is not None:
                self.trip(DRIVER_FAULT, list(drivers).index(d), str(d.fault), rec.k, rec.t, code=d.fault.code)
                return
        stale = rec.stale
        if max(stale.tolist()) > timeout_cycles:       # (for a few joints, cheaper than stale.max())
            j = int(np.argmax(stale))
            self.trip(STALE_FEEDBACK, j, f"no fresh frame for {stale[j]} cycles (limit {timeout_cycles})",
                      rec.k, rec.t)

    def _bus_fault(self, io, rec) -> None:
        if io.broken:
            self.trip(BUS_ERROR, None, f"bus {io.name} lost: {io.last_error}", rec.k, rec.t)
            return
        d, exc = io.protocol_errors[0]
        io.protocol_errors.clear()
        self.trip(BAD_FEEDBACK, d.joint, str(exc), rec.k, rec.t)

    def check_timing(self, streak: int, fault_after: int, rec) -> None:
        """The overrun watchdog (loop.overrun_policy: fault)."""
        if self.fault is None and streak >= fault_after:
            self.trip(OVERRUN, None, f"{streak} consecutive overruns (policy: fault after {fault_after})",
                      rec.k, rec.t)

    def check_controller(self, ctrl: Controller, cycle: int, t: float) -> None:
        if self.fault is not None or ctrl.healthy():
            return
        bad = ctrl.gains_out_of_bounds()
        if bad:
            name = bad[0]
            self.trip(GAIN_BOUNDS, None, f"{ctrl.name}.{name} = {getattr(ctrl, name)} outside its configured "
                      f"bounds", cycle, t, gain=getattr(ctrl, name))
            return
        if ctrl.internals_finite():
            return
        for k, v in ctrl.internals.items():
            if not np.isfinite(v).all():
                self.trip(NONFINITE_INTERNAL, None, f"{ctrl.name} internal {k} = {v}", cycle, t, value=v)
                return

    def limit_torque(self, tau: np.ndarray, cycle: int, t: float) -> np.ndarray:
        """Clamp and rate-limit; non-finite or far out-of-range torque is a fault (and becomes 0)."""
        out = self._limited(tau)
        if out is not None:
            return out
        if not np.isfinite(tau).all():
            j = int(np.argmin(np.isfinite(tau)))
            self.trip(NONFINITE_TORQUE, j, f"controller torque is {tau[j]}", cycle, t, tau=tau)
            return np.zeros_like(self.last_tau)
        j = int(np.argmax(np.abs(tau) > self.tau_fault))      # finite, so out of range
        self.trip(TORQUE_RANGE, j, f"controller torque {tau[j]:.1f} N m beyond {self.tau_fault[j]:.1f} N m "
                  f"({self.cfg.torque_fault_ratio:g} x the limit)", cycle, t, tau=tau)
        return np.zeros_like(self.last_tau)

    def _limited(self, tau: np.ndarray) -> np.ndarray | None:
        """The clamp and the rate limit with their counters (into last_tau and a buffer reused each
        cycle); None, with nothing changed, where a torque is not finite or beyond the fault ratio."""
        n = _limit(tau, self.tau_fault, self.tau_max, self.dtau_max, self._rate_limits, self.last_tau,
                   self._tau_out, self._counts)
        if n < 0:
            return None
        if n:
            c = self._counts
            self.clamped += c[0]
            self.rate_limited += c[1]
            self.clamped_total += int(c[0].sum())
        return self._tau_out

    def counters(self) -> dict[str, list[int]]:
        return {"torque_clamped": self.clamped.tolist(), "torque_rate_limited": self.rate_limited.tolist(),
                "reference_clamped": self.ref_clamped.tolist()}


_OK, _BAD, _POSITION, _VELOCITY, _TRACKING = range(5)

# each compiled verdict below allocates nothing: compiled as a law's kernel is (controllers.kernel.row_kernel)


@row_kernel
def _state_code(q, qd, rq, q_min, q_max, qd_max, e_max):
    """(verdict, joint): _OK, or the first cause in the order bad feedback (a position not finite),
    position, velocity, tracking error, each at its first joint."""
    n = q.shape[0]
    for j in range(n):
        x = q[j]
        if not (q_min[j] <= x <= q_max[j] and abs(qd[j]) <= qd_max[j] and abs(rq[j] - x) <= e_max[j]):
            break
    else:
        return _OK, -1
    for j in range(n):
        if not math.isfinite(q[j]):
            return _BAD, j
    for j in range(n):
        if q[j] < q_min[j] or q[j] > q_max[j]:
            return _POSITION, j
    for j in range(n):
        if abs(qd[j]) > qd_max[j]:
            return _VELOCITY, j
    for j in range(n):
        if abs(rq[j] - q[j]) > e_max[j]:
            return _TRACKING, j
    return _OK, -1                      # a velocity or reference that is not a number: no verdict here


@row_kernel
def _ref_inside(rq, soft_min, soft_max):
    for j in range(rq.shape[0]):
        if not (soft_min[j] <= rq[j] <= soft_max[j]):       # also False for a NaN
            return False
    return True


@row_kernel
def _state_ok(q, qd, rq, soft_min, soft_max, q_min, q_max, qd_max, e_max):
    return _ref_inside(rq, soft_min, soft_max) and _state_code(q, qd, rq, q_min, q_max, qd_max, e_max)[0] == _OK


@row_kernel
def _limit(tau, tau_fault, tau_max, dtau_max, rate, last_tau, tau_out, counts):
    """-1 where a torque is not finite or beyond the fault ratio (nothing changed). Else tau clamped
    to +-tau_max and (rate) kept within dtau_max of last_tau, into tau_out and last_tau; the clamps
    and rate limits per joint in counts, their number returned."""
    n = tau.shape[0]
    for j in range(n):
        if not abs(tau[j]) <= tau_fault[j]:
            return -1
    hits = 0
    for j in range(n):
        x = tau[j]
        c0 = 0
        if x > tau_max[j]:
            x = tau_max[j]
            c0 = 1
        elif x < -tau_max[j]:
            x = -tau_max[j]
            c0 = 1
        c1 = 0
        if rate:
            top, bottom = last_tau[j] + dtau_max[j], last_tau[j] - dtau_max[j]
            if x > top:
                x, c1 = top, 1
            elif x < bottom:
                x, c1 = bottom, 1
        counts[0, j], counts[1, j] = c0, c1
        hits += c0 + c1
        tau_out[j] = x
        last_tau[j] = x
    return hits


def _plain(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return [float(x) for x in v.ravel()]
    if isinstance(v, (np.floating, np.integer)):
        return float(v)
    return v
