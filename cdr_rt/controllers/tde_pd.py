"""Classic TDE with PD error dynamics: tau = Mbar*(qdd_d + Kd ed + Kp e) + Nhat (the usual fallback)."""

from __future__ import annotations

from dataclasses import dataclass

from cdr_rt.controllers.base import Controller, Measurement, Reference
from cdr_rt.schema import Vec, positive, spec


@dataclass(frozen=True)
class TdePdGains:
    kp: Vec = spec(400.0, positive(), doc="error dynamics stiffness [1/s^2]")
    kd: Vec = spec(40.0, positive(), doc="error dynamics damping [1/s]")
    mbar: Vec = spec(0.15, positive(), doc="Mbar [kg m^2]")


class TdePd(Controller):
    name = "tde_pd"
    label = "TDE-PD"
    Gains = TdePdGains

    def _update(self, m: Measurement, r: Reference):
        p = self.p
        e = r.q - m.q
        ed = r.dq - m.qd
        assert self.tde is not None           # uses_tde: made in __init__
        nhat = self.tde.update(m.qdd, m.tau_last, m.hold)
        self._internals = {"e": e, "ed": ed, "nhat": nhat}
        return p["mbar"] * (r.ddq + p["kd"] * ed + p["kp"] * e) + nhat
