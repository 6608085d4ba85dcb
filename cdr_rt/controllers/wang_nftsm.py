"""Y. Wang's TDE-NFTSM, the paper's comparison controller of eq (27)."""

from __future__ import annotations

from dataclasses import dataclass

from cdr_rt.controllers.base import Controller, Measurement, Reference, sig
from cdr_rt.controllers.nftsm import lambdas, surface
from cdr_rt.schema import Vec, in_range, positive, spec


@dataclass(frozen=True)
class WangNftsmGains:
    eta1: Vec = spec(1.0, positive(), doc="linear surface gain (eq 6)")
    eta2: Vec = spec(1.0, positive(), doc="terminal surface gain (eq 6)")
    rho1: Vec = spec(0.9, in_range(0.5, 1), doc="0.5 < rho1 < 1")
    rho2: Vec = spec(1.05, in_range(1, 2), doc="1 < rho2 < 2")
    delta: Vec = spec(0.01, positive(), doc="Delta of eq (7) [rad]")
    k1: Vec = spec(1.0, positive(), doc="kbar1, linear reaching gain")
    k2: Vec = spec(1.0, positive(), doc="kbar2, power reaching gain")
    beta: Vec = spec(0.6, in_range(0, 1), doc="betabar, 0 < beta < 1")
    mbar: Vec = spec(0.15, positive(), doc="Mbar [kg m^2]")


class WangNftsm(Controller):
    """tau = Mbar*(qdd_d + eta1 ed + eta2 wd + k1 s + k2 sig(s)^beta) + Nhat, eq (27)."""

    name = "wang_nftsm"
    label = "TDE-NFTSM (Y. Wang)"
    sliding_variable = "s"
    Gains = WangNftsmGains

    def __init__(self, params, period, estimation=None, bumpless_time=0.05, torque_lag=0):
        super().__init__(params, period, estimation, bumpless_time, torque_lag)
        self.p["lam1"], self.p["lam2"] = lambdas(self.p["rho1"], self.p["rho2"], self.p["delta"])

    def _update(self, m: Measurement, r: Reference):
        p = self.p
        e = r.q - m.q
        ed = r.dq - m.qd
        w, wd, _ = surface(e, ed, p["eta1"], p["eta2"], p["rho1"], p["rho2"], p["delta"], p["lam1"], p["lam2"])
        s = ed + p["eta1"] * e + p["eta2"] * w
        u = r.ddq + p["eta1"] * ed + p["eta2"] * wd + p["k1"] * s + p["k2"] * sig(s, p["beta"])
        assert self.tde is not None           # uses_tde: made in __init__
        nhat = self.tde.update(m.qdd, m.tau_last, m.hold)
        self._internals = {"e": e, "ed": ed, "s": s, "nhat": nhat}
        return p["mbar"] * u + nhat
