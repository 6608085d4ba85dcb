"""Y. Wang's TDE-NFTSM, the paper's comparison controller of eq (27)."""

from __future__ import annotations

from dataclasses import dataclass

from cdr_rt.controllers.base import Controller
from cdr_rt.controllers.kernel import IN, TDE_PARAMS, TDE_STATE, TP, layout, offset, row_kernel, sig, surface, tde
from cdr_rt.controllers.nftsm import lambdas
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


P = layout("WangNftsmParams", *TDE_PARAMS, "eta1", "eta2", "rho1", "rho2", "delta", "k1", "k2", "beta", "lam1",
           "lam2")
S = layout("WangNftsmState", *TDE_STATE)
O = layout("WangNftsmOut", "tau", "e", "ed", "s", "nhat")


@row_kernel
def step(p, st, inp, out, T):
    for j in range(inp.shape[0]):
        eta1, eta2 = p[j, P.eta1], p[j, P.eta2]
        e = inp[j, IN.rq] - inp[j, IN.q]
        ed = inp[j, IN.rdq] - inp[j, IN.qd]
        w, wd, _ = surface(e, ed, eta1, eta2, p[j, P.rho1], p[j, P.rho2], p[j, P.delta], p[j, P.lam1],
                           p[j, P.lam2])
        s = ed + eta1 * e + eta2 * w                                        # (6)
        u = inp[j, IN.rddq] + eta1 * ed + eta2 * wd + p[j, P.k1] * s + p[j, P.k2] * sig(s, p[j, P.beta])
        nhat = tde(p, st, j, inp[j, IN.qdd], inp[j, IN.tau], inp[j, IN.hold], len(S))   # (18)
        tau = offset(p, st, j, p[j, TP.mbar] * u + nhat)                    # (27)
        out[j, O.tau], out[j, O.e], out[j, O.ed], out[j, O.s], out[j, O.nhat] = tau, e, ed, s, nhat


class WangNftsm(Controller):
    """tau = Mbar*(qdd_d + eta1 ed + eta2 wd + k1 s + k2 sig(s)^beta) + Nhat, eq (27)."""

    name = "wang_nftsm"
    label = "TDE-NFTSM (Y. Wang)"
    sliding_variable = "s"
    Gains = WangNftsmGains
    kernel = step
    P, S, O = P, S, O

    def __init__(self, params, period, estimation=None, bumpless_time=0.05, torque_lag=0):
        super().__init__(params, period, estimation, bumpless_time, torque_lag)
        self.p["lam1"], self.p["lam2"] = lambdas(self.p["rho1"], self.p["rho2"], self.p["delta"])
