"""The final stage between the controller and the drivers; no controller can bypass it.

Every limit comes from config. A fault latches: motion never resumes by itself, only
after an explicit reset. Pure logic: no CAN, no clock (times are arguments).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cdr_rt.controllers import Controller, Reference
from cdr_rt.controllers.lean import HAVE_NUMBA, LeanController, njit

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
    def __init__(self, joints: Sequence, cfg, period: float, fast: bool = True):
        self.names = [j.name for j in joints]
        lim = [j.limits for j in joints]
        self.tau_max = np.array([l.torque for l in lim])
        self._neg_tau_max = -self.tau_max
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
        # the lean path's guards: one compiled test each for the common case (cdr_rt.rt.loop)
        self.fast = fast and HAVE_NUMBA
        self._tau_out = np.zeros(len(joints))
        self._fast_counts = np.zeros((2, len(joints)), dtype=np.int64)
        if self.fast:
            self._warm()

    def _warm(self) -> None:
        """Compile (or load from numba's cache) the guards now, not in the first control cycle."""
        z = np.zeros(len(self.names))
        self.state_ok(z, z, Reference(z, z, z))
        out, st = np.zeros((len(self.names), 2)), np.zeros((len(self.names), 1))
        _torque_ok(z, out, st, np.zeros(0, dtype=np.int64), np.zeros((0, len(self.names))),
                   np.zeros((0, len(self.names))), self.tau_fault, self.tau_max, self.dtau_max, False,
                   z.copy(), z.copy(), np.zeros((2, len(self.names)), dtype=np.int64))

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
        q = np.minimum(np.maximum(ref.q, self.soft_min), self.soft_max)
        if np.any(q != ref.q):
            hit = q != ref.q
            self.ref_clamped += hit
            return Reference(q, np.where(hit, 0.0, ref.dq), np.where(hit, 0.0, ref.ddq))
        return ref

    def state_ok(self, q: np.ndarray, qd: np.ndarray, ref: Reference) -> bool:
        """The common case of clamp_reference + check_state in one compiled test: the reference
        inside the soft limits, the state inside the hard ones. False: run those two (they clamp,
        count and diagnose); nothing is changed here either way."""
        return _state_ok(q, qd, ref.q, self.soft_min, self.soft_max, self.q_min, self.q_max, self.qd_max,
                         self.e_max)

    def torque_ok(self, ctrl: LeanController, tau: np.ndarray) -> np.ndarray | None:
        """The common case of check_controller + limit_torque for a lean controller, in one
        compiled call: every gain inside its bounds, every internal and torque finite and in range;
        then the clamp and the rate limit, with their counters. None: run those two instead (the
        controller's state is untouched, so they find and diagnose the same thing)."""
        b = ctrl.gain_guard
        n = _torque_ok(tau, ctrl.kernel_out, ctrl.kernel_state, b[0], b[1], b[2], self.tau_fault, self.tau_max,
                       self.dtau_max, self._rate_limits, self.last_tau, self._tau_out, self._fast_counts)
        if n < 0:
            return None
        if n:
            c = self._fast_counts
            self.clamped += c[0]
            self.rate_limited += c[1]
            self.clamped_total += int(c[0].sum())
        return self._tau_out

    def check_state(self, q: np.ndarray, qd: np.ndarray, ref: Reference, cycle: int, t: float) -> None:
        if self.fault is not None:
            return
        # one fused test for the common case (all fine); the diagnosis below only on a hit
        if ((q >= self.q_min) & (q <= self.q_max) & (np.abs(qd) <= self.qd_max)
                & (np.abs(ref.q - q) <= self.e_max)).all():
            return
        if not np.isfinite(q).all():
            j = int(np.argmin(np.isfinite(q)))
            self.trip(BAD_FEEDBACK, j, f"position is {q[j]}", cycle, t, q=q)
            return
        out = (q < self.q_min) | (q > self.q_max)
        if np.any(out):
            j = int(np.argmax(out))
            self.trip(POSITION_LIMIT, j, f"position {math.degrees(q[j]):.2f} deg outside the hard limits "
                      f"[{math.degrees(self.q_min[j]):.1f}, {math.degrees(self.q_max[j]):.1f}] deg", cycle, t, q=q)
            return
        fast = np.abs(qd) > self.qd_max
        if np.any(fast):
            j = int(np.argmax(fast))
            self.trip(VELOCITY_LIMIT, j, f"velocity {math.degrees(qd[j]):.1f} deg/s above "
                      f"{math.degrees(self.qd_max[j]):.1f} deg/s", cycle, t, qd=qd)
            return
        e = np.abs(ref.q - q)
        far = e > self.e_max
        if np.any(far):
            j = int(np.argmax(far))
            self.trip(TRACKING_ERROR, j, f"tracking error {math.degrees(e[j]):.2f} deg above "
                      f"{math.degrees(self.e_max[j]):.1f} deg", cycle, t, e=e)

    def check_io(self, buses, drivers, rec, timeout_cycles: int) -> None:
        """The watchdogs of the read stage: a bus that failed, a frame that does not decode, a drive
        that reports a fault, a joint without a fresh sample for more than `timeout_cycles`."""
        if self.fault is not None:
            return
        k, t = rec.k, rec.t
        for io in buses:
            if io.broken:
                self.trip(BUS_ERROR, None, f"bus {io.name} lost: {io.last_error}", k, t)
                return
            if io.protocol_errors:
                d, exc = io.protocol_errors[0]
                io.protocol_errors.clear()
                self.trip(BAD_FEEDBACK, d.joint, str(exc), k, t)
                return
        for i, d in enumerate(drivers):
            if d.fault is not None:
                self.trip(DRIVER_FAULT, i, str(d.fault), k, t, code=d.fault.code)
                return
        stale = rec.stale
        if stale.max() > timeout_cycles:
            j = int(np.argmax(stale))
            self.trip(STALE_FEEDBACK, j, f"no fresh frame for {stale[j]} cycles (limit {timeout_cycles})", k, t)

    def check_timing(self, streak: int, fault_after: int, rec) -> None:
        """The overrun watchdog (loop.overrun_policy: fault)."""
        if self.fault is None and streak >= fault_after:
            self.trip(OVERRUN, None, f"{streak} consecutive overruns (policy: fault after {fault_after})",
                      rec.k, rec.t)

    def check_controller(self, ctrl: Controller | LeanController, cycle: int, t: float) -> None:
        if self.fault is not None:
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
        if (np.abs(tau) <= self.tau_fault).all():      # finite and in range: the common case, one test
            out = np.minimum(np.maximum(tau, self._neg_tau_max), self.tau_max)
            clamped = out != tau
            if clamped.any():
                self.clamped += clamped
                self.clamped_total += int(clamped.sum())
            return self._rate_limit(out)
        if not np.isfinite(tau).all():
            j = int(np.argmin(np.isfinite(tau)))
            self.trip(NONFINITE_TORQUE, j, f"controller torque is {tau[j]}", cycle, t, tau=tau)
            return np.zeros_like(self.last_tau)
        j = int(np.argmax(np.abs(tau) > self.tau_fault))      # finite, so out of range
        self.trip(TORQUE_RANGE, j, f"controller torque {tau[j]:.1f} N m beyond {self.tau_fault[j]:.1f} N m "
                  f"({self.cfg.torque_fault_ratio:g} x the limit)", cycle, t, tau=tau)
        return np.zeros_like(self.last_tau)

    def _rate_limit(self, out: np.ndarray) -> np.ndarray:
        if self._rate_limits:
            lo, hi = self.last_tau - self.dtau_max, self.last_tau + self.dtau_max
            limited = np.minimum(np.maximum(out, lo), hi)
            self.rate_limited += limited != out
            out = limited
        self.last_tau[:] = out              # in place: the compiled guard (torque_ok) writes it too
        return out

    def counters(self) -> dict[str, list[int]]:
        return {"torque_clamped": self.clamped.tolist(), "torque_rate_limited": self.rate_limited.tolist(),
                "reference_clamped": self.ref_clamped.tolist()}


@njit(cache=True)
def _state_ok(q, qd, rq, soft_min, soft_max, q_min, q_max, qd_max, e_max):
    for j in range(q.shape[0]):
        r = rq[j]
        if not (soft_min[j] <= r <= soft_max[j]):       # also False for a NaN
            return False
        x = q[j]
        if not (q_min[j] <= x <= q_max[j] and abs(qd[j]) <= qd_max[j] and abs(r - x) <= e_max[j]):
            return False
    return True


@njit(cache=True)
def _torque_ok(tau, out, st, cols, lo, hi, tau_fault, tau_max, dtau_max, rate, last_tau, tau_out, counts):
    """-1: a gain out of bounds, an internal (out) not finite, a torque not finite or beyond the
    fault ratio (the caller diagnoses; nothing changed). Else: tau clamped and rate-limited into
    tau_out and last_tau, the clamps and rate limits per joint in counts, their number returned."""
    n = tau.shape[0]
    total = 0.0
    for j in range(n):
        for c in range(out.shape[1]):
            total += out[j, c]
        for g in range(cols.shape[0]):
            v = st[j, cols[g]]
            if v < lo[g, j] or v > hi[g, j]:
                return -1
        if not abs(tau[j]) <= tau_fault[j]:
            return -1
    if not math.isfinite(total):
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
