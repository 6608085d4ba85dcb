"""M. Van's PID-NFTSM in the paper's model-free form, eqs (20)-(25), with (23) or (26).

With the anti-windup of the proposed law (pid_nftsm's docstring, base.limit_direction): the
integrals of (21) and (22) integrate conditionally and k4hat (23)/(26) does not grow while a limit
binds the applied torque.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from cdr_rt.controllers.base import Controller
from cdr_rt.controllers.kernel import (
    IN,
    TDE_PARAMS,
    TDE_STATE,
    TP,
    integrate,
    layout,
    limit_direction,
    offset,
    row_kernel,
    sgn,
    tde,
)
from cdr_rt.schema import Vec, in_range, nonneg, positive, spec


@dataclass(frozen=True)
class VanPidNftsmGains:
    th1: Vec = spec(1.2, positive(), doc="theta1 > theta2 (eq 20)")
    th2: Vec = spec(1.0 / 0.9, in_range(1, 2), doc="1 < theta2 < 2 (eq 20); paper: 1/rho1")
    mu1: Vec = spec(1.0, positive(), doc="mu1 (eq 20)")
    mu2: Vec = spec(1.0, positive(), doc="mu2 (eq 20)")
    k1p: Vec = spec(80.0, positive(), doc="k1P (eq 21)")
    k1i: Vec = spec(6.0, positive(), doc="k1I (eq 21)")
    k1d: Vec = spec(1.0, positive(), doc="k1D (eq 21)")
    c: Vec = spec((0.2, 0.15), positive(), doc="adaptation divisor c (eq 23)")
    a: Vec = spec(0.5, positive(), doc="switching margin a (eq 22)")
    k4_init: Vec = spec(1.0, nonneg(), doc="k4hat(0); paper: k3min")
    k4_max: Vec | None = spec(None, positive(),
                              doc="upper bound of k4hat (a projection on eq 23/26); paper: none (null), k4hat only "
                                  "grows")
    adaptation: Literal["eq23", "eq26"] = spec("eq23", doc="eq23: always grows; eq26: frozen while |s1PID| < xi")
    xi: Vec = spec(0.05, positive(), doc="Xi, the dead band of eq (26)")
    ed_floor: Vec = spec(1e-6, positive(),
                         doc="|ed| floor [rad/s] that keeps |ed|^(1-th2) of eq (25) finite at ed = 0")
    mbar: Vec = spec(0.15, positive(), doc="Mbar [kg m^2]")
    anti_windup: bool = spec(True, doc="conditional integration of (21), (22) and no growth of k4hat while the "
                                       "applied torque differs from the command (a limit binds)")
    windup_band: Vec = spec(1e-9, nonneg(), doc="excess of command over applied torque [N m] below which the "
                                                 "output counts as unlimited")

    def check(self, err) -> None:
        t1, t2 = self.th1, self.th2
        n = max(len(t1), len(t2))
        t1 = t1 * n if len(t1) == 1 else t1
        t2 = t2 * n if len(t2) == 1 else t2
        if any(a <= b for a, b in zip(t1, t2)):
            err("th1", f"must be greater than th2 (th1 > th2), got th1={self.th1}, th2={self.th2}")
        if self.k4_max is not None and np.any(np.asarray(self.k4_init, float) > np.asarray(self.k4_max, float)):
            err("k4_init", f"must not exceed k4_max, got k4_init={self.k4_init}, k4_max={self.k4_max}")


P = layout("VanPidNftsmParams", *TDE_PARAMS, "th1", "th2", "mu1", "mu2", "k1p", "k1i", "k1d", "c", "a", "xi",
           "ed_floor", "eq26", "k4_max", "anti_windup", "windup_band")
S = layout("VanPidNftsmState", *TDE_STATE, "int_s1", "int_sw", "k4hat", "tau_cmd")
O = layout("VanPidNftsmOut", "tau", "e", "ed", "s1", "s1_pid", "k4hat", "u_hat", "ed_singular", "nhat")


@row_kernel
def step(p, st, inp, out, T):
    for j in range(inp.shape[0]):
        th1, th2, mu1, mu2 = p[j, P.th1], p[j, P.th2], p[j, P.mu1], p[j, P.mu2]
        k1p, k1i, k1d = p[j, P.k1p], p[j, P.k1i], p[j, P.k1d]
        lim = limit_direction(p[j, P.anti_windup], st[j, S.tau_cmd], inp[j, IN.tau], p[j, P.windup_band])
        e = inp[j, IN.rq] - inp[j, IN.q]
        ed = inp[j, IN.rdq] - inp[j, IN.qd]
        edd = inp[j, IN.rddq] - inp[j, IN.qdd]
        ae, aed = abs(e), abs(ed)
        aed_f = max(aed, p[j, P.ed_floor])
        ge = ((ae if ae > 0.0 else 1.0) ** (th1 - 1.0)) * (1.0 if ae > 0.0 else 0.0)   # |e|^(th1-1), th1 > 1
        ged = aed ** (th2 - 1.0)                                            # |ed|^(th2-1), 0 at ed = 0
        s1 = e + mu1 * ge * e + mu2 * aed ** th2 * sgn(ed)                  # (20)
        s1d = ed + mu1 * th1 * ge * ed + mu2 * th2 * ged * edd              # (21)
        int_s1 = integrate(st[j, S.int_s1], T * s1, lim)
        s1_pid = k1p * s1 + k1i * int_s1 + k1d * s1d                        # (21)
        rate = abs(s1_pid) / p[j, P.c]                                      # (23)
        if p[j, P.eq26] > 0.5 and abs(s1_pid) < p[j, P.xi]:                 # (26)
            rate = 0.0
        if lim != 0.0:                                                      # frozen while limited
            rate = 0.0
        k4 = min(st[j, S.k4hat] + T * rate, p[j, P.k4_max])
        int_sw = integrate(st[j, S.int_sw], T * (k4 + p[j, P.a]) * sgn(s1_pid), lim)   # (22)
        sing = aed_f ** (1.0 - th2)                                         # |ed|^(1-th2)
        u_hat = sing / (mu2 * th2 * k1d) * (k1p * s1 + k1i * int_s1 + int_sw)
        u1 = inp[j, IN.rddq] + (1.0 + mu1 * th1 * ge) * aed ** (2.0 - th2) * sgn(ed) / (mu2 * th2) + u_hat   # (25)
        nhat = tde(p, st, j, inp[j, IN.qdd], inp[j, IN.tau], inp[j, IN.hold], len(S))   # (18)
        tau = offset(p, st, j, p[j, TP.mbar] * u1 + nhat)                   # (24)
        st[j, S.int_s1], st[j, S.int_sw], st[j, S.k4hat], st[j, S.tau_cmd] = int_s1, int_sw, k4, tau
        out[j, O.tau], out[j, O.e], out[j, O.ed], out[j, O.s1], out[j, O.s1_pid] = tau, e, ed, s1, s1_pid
        out[j, O.k4hat], out[j, O.u_hat], out[j, O.ed_singular], out[j, O.nhat] = k4, u_hat, sing, nhat


class VanPidNftsm(Controller):
    """tau1 = Mbar*u1 + Nhat (24) with u1 of (25); u_hat is the singular |ed|^(1-th2) term."""

    name = "van_pid_nftsm"
    label = "PID-NFTSM (M. Van)"
    adaptive_gain = "k4hat"
    gain_bounds = {"k4hat": (None, "k4_max")}
    sliding_variable = "s1_pid"
    Gains = VanPidNftsmGains
    tracks_command = True
    kernel = step
    P, S, O = P, S, O
    int_s1: np.ndarray
    int_sw: np.ndarray
    k4hat: np.ndarray
    tau_cmd: np.ndarray

    def param(self, name):
        if name == "eq26":
            return 1.0 if self.p.get("adaptation") == "eq26" else 0.0
        if name == "k4_max" and self.p["k4_max"] is None:      # the paper's: unbounded
            return np.inf
        return self.p[name]

    def _init(self, shape):
        self.k4hat = self.p["k4_init"]
