"""Classic TDE with PD error dynamics: tau = Mbar*(qdd_d + Kd ed + Kp e) + Nhat (the usual fallback)."""

from __future__ import annotations

from dataclasses import dataclass

from cdr_rt.controllers.base import Controller
from cdr_rt.controllers.kernel import IN, TDE_PARAMS, TDE_STATE, TP, layout, offset, row_kernel, tde
from cdr_rt.schema import Vec, positive, spec


@dataclass(frozen=True)
class TdePdGains:
    kp: Vec = spec(400.0, positive(), doc="error dynamics stiffness [1/s^2]")
    kd: Vec = spec(40.0, positive(), doc="error dynamics damping [1/s]")
    mbar: Vec = spec(0.15, positive(), doc="Mbar [kg m^2]")


P = layout("TdePdParams", *TDE_PARAMS, "kp", "kd")
S = layout("TdePdState", *TDE_STATE)
O = layout("TdePdOut", "tau", "e", "ed", "nhat")


@row_kernel
def step(p, st, inp, out, T):
    for j in range(inp.shape[0]):
        e = inp[j, IN.rq] - inp[j, IN.q]
        ed = inp[j, IN.rdq] - inp[j, IN.qd]
        nhat = tde(p, st, j, inp[j, IN.qdd], inp[j, IN.tau], inp[j, IN.hold], len(S))   # (18)
        tau = offset(p, st, j, p[j, TP.mbar] * (inp[j, IN.rddq] + p[j, P.kd] * ed + p[j, P.kp] * e) + nhat)
        out[j, O.tau], out[j, O.e], out[j, O.ed], out[j, O.nhat] = tau, e, ed, nhat


class TdePd(Controller):
    name = "tde_pd"
    label = "TDE-PD"
    Gains = TdePdGains
    kernel = step
    P, S, O = P, S, O
