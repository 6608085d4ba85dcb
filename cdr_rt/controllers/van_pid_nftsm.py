"""M. Van's PID-NFTSM in the paper's model-free form, eqs (20)-(25), with (23) or (26).

With the anti-windup of the proposed law (pid_nftsm's docstring, base.limit_direction): the
integrals of (21) and (22) integrate conditionally and k4hat (23)/(26) does not grow while a limit
binds the applied torque.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from cdr_rt.controllers.base import Controller, Measurement, Reference, integrate, limit_direction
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


class VanPidNftsm(Controller):
    """tau1 = Mbar*u1 + Nhat (24) with u1 of (25); u_hat is the singular |ed|^(1-th2) term."""

    name = "van_pid_nftsm"
    label = "PID-NFTSM (M. Van)"
    adaptive_gain = "k4hat"
    gain_bounds = {"k4hat": (None, "k4_max")}
    sliding_variable = "s1_pid"
    Gains = VanPidNftsmGains
    _state_names = ("int_s1", "int_sw", "k4hat", "tau_cmd")
    tracks_command = True
    int_s1: np.ndarray
    int_sw: np.ndarray
    tau_cmd: np.ndarray

    def _init(self, shape):
        super()._init(shape)
        self.k4hat = np.broadcast_to(self.p["k4_init"], shape).astype(float)
        if self.p["k4_max"] is None:          # the paper's: unbounded (both paths read a number)
            self.p["k4_max"] = np.array(np.inf)

    def _update(self, m: Measurement, r: Reference):
        p = self.p
        T = self.period
        e = r.q - m.q
        ed = r.dq - m.qd
        edd = r.ddq - m.qdd
        ae, aed = np.abs(e), np.abs(ed)
        aed_f = np.maximum(aed, p["ed_floor"])
        ge = np.where(ae > 0, ae, 1.0) ** (p["th1"] - 1.0) * (ae > 0)      # |e|^(th1-1), th1 > 1
        ged = aed ** (p["th2"] - 1.0)                                      # |ed|^(th2-1), 0 at ed = 0
        s1 = e + p["mu1"] * ge * e + p["mu2"] * aed ** p["th2"] * np.sign(ed)          # (20)
        s1d = ed + p["mu1"] * p["th1"] * ge * ed + p["mu2"] * p["th2"] * ged * edd     # (21)
        lim = limit_direction(self.tau_cmd, m.tau_last, p["windup_band"]) if p["anti_windup"] else 0.0
        self.int_s1 = integrate(self.int_s1, T * s1, lim)
        s1_pid = p["k1p"] * s1 + p["k1i"] * self.int_s1 + p["k1d"] * s1d               # (21)
        rate = np.abs(s1_pid) / p["c"]                                                 # (23)
        if p["adaptation"] == "eq26":
            rate = np.where(np.abs(s1_pid) < p["xi"], 0.0, rate)                       # (26)
        rate = np.where(lim != 0, 0.0, rate)                                           # frozen while limited
        self.k4hat = np.minimum(self.k4hat + T * rate, p["k4_max"])
        self.int_sw = integrate(self.int_sw, T * (self.k4hat + p["a"]) * np.sign(s1_pid), lim)  # (22)
        sing = aed_f ** (1.0 - p["th2"])                                               # |ed|^(1-th2)
        u_hat = sing / (p["mu2"] * p["th2"] * p["k1d"]) * (p["k1p"] * s1 + p["k1i"] * self.int_s1
                                                          + self.int_sw)
        u1 = (r.ddq + (1.0 + p["mu1"] * p["th1"] * ge) * aed ** (2.0 - p["th2"]) * np.sign(ed)
              / (p["mu2"] * p["th2"]) + u_hat)                                         # (25)
        assert self.tde is not None           # uses_tde: made in __init__
        nhat = self.tde.update(m.qdd, m.tau_last, m.hold)
        self._internals = {"e": e, "ed": ed, "s1": s1, "s1_pid": s1_pid, "k4hat": self.k4hat,
                           "u_hat": u_hat, "ed_singular": sing, "nhat": nhat}
        return p["mbar"] * u1 + nhat                                                   # (24)

    def _absorb(self, dtau):
        # tau is linear in int_sw with slope Mbar*|ed|^(1-th2)/(mu2 th2 k1D); that slope is
        # state dependent, so the decaying offset of the base class is the safe choice.
        super()._absorb(dtau)
