"""Model-free PID with anti-windup: the baseline, and the simplest fallback."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cdr_rt.controllers.base import Controller
from cdr_rt.controllers.kernel import IN, TDE_PARAMS, TDE_STATE, layout, offset, row_kernel
from cdr_rt.schema import Vec, nonneg, positive, spec


@dataclass(frozen=True)
class PidGains:
    kp: Vec = spec(300.0, nonneg(), doc="proportional gain [N m/rad]")
    ki: Vec = spec(100.0, nonneg(), doc="integral gain [N m/(rad s)]")
    kd: Vec = spec(20.0, nonneg(), doc="derivative gain [N m s/rad]")
    tau_limit: Vec = spec(40.0, positive(), doc="output saturation used for anti-windup [N m]")


# no TDE: its shared columns stay unused but for the bumpless offset
P = layout("PidParams", *TDE_PARAMS, "kp", "ki", "kd", "tau_limit")
S = layout("PidState", *TDE_STATE, "integral")
O = layout("PidOut", "tau", "e", "ed", "integral")


@row_kernel
def step(p, st, inp, out, T):
    for j in range(inp.shape[0]):
        lim = p[j, P.tau_limit]
        e = inp[j, IN.rq] - inp[j, IN.q]
        ed = inp[j, IN.rdq] - inp[j, IN.qd]
        pd = p[j, P.kp] * e + p[j, P.kd] * ed
        trial = st[j, S.integral] + T * e
        raw = pd + p[j, P.ki] * trial
        # conditional integration (clamping anti-windup): I frozen when saturated the same way
        if not ((raw > lim and e > 0.0) or (raw < -lim and e < 0.0)):
            st[j, S.integral] = trial
        integral = st[j, S.integral]
        tau = offset(p, st, j, min(max(pd + p[j, P.ki] * integral, -lim), lim))
        out[j, O.tau], out[j, O.e], out[j, O.ed], out[j, O.integral] = tau, e, ed, integral


class Pid(Controller):
    """tau = sat(Kp e + Ki*I + Kd ed); I integrates only while that does not deepen saturation."""

    name = "pid"
    label = "PID"
    Gains = PidGains
    uses_tde = False
    kernel = step
    P, S, O = P, S, O
    integral: np.ndarray

    def _absorb(self, dtau):
        ki = self.p["ki"]
        with np.errstate(divide="ignore", invalid="ignore"):
            shift = np.where(ki > 0, dtau / np.where(ki > 0, ki, 1.0), 0.0)
        self.integral = self.integral + shift
        rest = np.where(ki > 0, 0.0, dtau)
        if np.any(rest != 0):
            super()._absorb(rest)
