"""Model-free PID with anti-windup: the baseline, and the simplest fallback."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cdr_rt.controllers.base import Controller, Measurement, Reference
from cdr_rt.schema import Vec, nonneg, positive, spec


@dataclass(frozen=True)
class PidGains:
    kp: Vec = spec(300.0, nonneg(), doc="proportional gain [N m/rad]")
    ki: Vec = spec(100.0, nonneg(), doc="integral gain [N m/(rad s)]")
    kd: Vec = spec(20.0, nonneg(), doc="derivative gain [N m s/rad]")
    tau_limit: Vec = spec(40.0, positive(), doc="output saturation used for anti-windup [N m]")


class Pid(Controller):
    """tau = sat(Kp e + Ki*I + Kd ed); I integrates only while that does not deepen saturation."""

    name = "pid"
    label = "PID"
    Gains = PidGains
    uses_tde = False
    _state_names = ("integral",)
    integral: np.ndarray

    def _update(self, m: Measurement, r: Reference):
        p = self.p
        e = r.q - m.q
        ed = r.dq - m.qd
        pd = p["kp"] * e + p["kd"] * ed
        trial = self.integral + self.period * e
        raw = pd + p["ki"] * trial
        lim = p["tau_limit"]
        # Conditional integration (clamping anti-windup): freeze I when saturated the same way.
        winding = ((raw > lim) & (e > 0)) | ((raw < -lim) & (e < 0))
        self.integral = np.where(winding, self.integral, trial)
        tau = np.clip(pd + p["ki"] * self.integral, -lim, lim)
        self._internals = {"e": e, "ed": ed, "integral": self.integral}
        return tau

    def _absorb(self, dtau):
        ki = self.p["ki"]
        with np.errstate(divide="ignore", invalid="ignore"):
            shift = np.where(ki > 0, dtau / np.where(ki > 0, ki, 1.0), 0.0)
        self.integral = self.integral + shift
        rest = np.where(ki > 0, 0.0, dtau)
        if np.any(rest != 0):
            super()._absorb(rest)
