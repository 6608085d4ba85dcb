"""Linear extended-state observer (ESO): position, velocity and the "total disturbance" of a joint.

Han's active disturbance rejection control models a joint as qdd = b0 u + f, with f everything
the model leaves out (an extended state), and estimates (q, qd, f) with an observer [Han 2009].
Gao's bandwidth parametrisation places all the observer's poles at one frequency, so a single
number tunes it [Gao 2003]. Discretely we use the "current" ESO (the sample of this cycle is in
this cycle's estimate) with its poles at beta = exp(-w_o dt) [Miklosovic, Radke, Gao 2006]:

    predict   x- = Phi(dt) x + Gamma(dt) b0 u,   Phi = [[1, dt, dt^2/2], [0, 1, dt], [0, 0, 1]]
    correct   x  = x- + L (q - x-_0),  L = [1 - beta^3, 3 (1-beta)^2 (1+beta) / (2 dt), (1-beta)^3 / dt^2]

which places the triple eigenvalue of (I - L H) Phi at beta (a test checks it). The gains are
recomputed from each sample's own dt, so non-uniform sampling is in the model. With b0 = 0 the
model is a double integrator driven by an unknown acceleration f (an ESO used as a
differentiator; it equals a critically damped alpha-beta-gamma tracker, Morrison's fading-memory
filter of degree 2). With the torque as input, b0 = 1/Mbar and f = -N/Mbar, the TDE's own
structure tau = Mbar qdd + N (eq 4), so the observer's disturbance estimate is Nhat (eq 18).

[Han 2009] J. Han, "From PID to active disturbance rejection control", IEEE Trans. Ind.
    Electron. 56(3):900-906, 2009.
[Gao 2003] Z. Gao, "Scaling and bandwidth-parameterization based controller tuning",
    Proc. American Control Conference, 2003, pp. 4989-4996.
[Miklosovic, Radke, Gao 2006] R. Miklosovic, A. Radke, Z. Gao, "Discrete implementation and
    generalization of the extended state observer", Proc. American Control Conference, 2006.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cdr_rt.estimation.base import ModelEstimator, interval, per_joint, reseed
from cdr_rt.schema import Vec, positive, spec


@dataclass(frozen=True)
class ESOConfig:
    """Options of `method: eso`."""

    bandwidth_hz: Vec = spec(100.0, positive(),
                             doc="observer bandwidth w_o / (2 pi) [Hz]: all three poles at exp(-w_o dt) (Gao 2003)")
    torque_input: bool = spec(False, doc="use the applied torque as the model's input, b0 = 1/inertia; false = a pure "
                                         "differentiator (b0 = 0)")
    inertia: Vec | None = spec(None, positive(), doc="the model's inertia J per joint [kg m^2] (b0 = 1/J, Han's "
                                                     "b0); null = the law's Mbar")


def eso_gains(w, h):
    """The current ESO's gains with all three poles at beta = exp(-w h) (Miklosovic, Radke, Gao 2006)."""
    beta = np.exp(-w * h)
    c = 1.0 - beta
    return 1.0 - beta * beta * beta, 1.5 * c * c * (1.0 + beta) / h, c * c * c / (h * h)


def eso_step(z, p, q, dt, u_model, u_pair, qd_out, qdd_out, period, max_gap):
    """One sample of the current discrete ESO per joint. z rows: q, qd, f, last sample;
    p rows: b0, w_o, and the three gains at the nominal period."""
    for i in range(q.shape[0]):
        h = interval(dt[i], period)
        y = q[i]
        b0 = p[0, i]
        if h > max_gap:
            reseed(z, i, y, h, b0)
        else:
            if h == period:         # the gains of the nominal period, computed once
                g1, g2, g3 = p[2, i], p[3, i], p[4, i]
            else:                   # eso_gains(w_o, h), inline so that numba compiles it into the loop
                beta = math.exp(-p[1, i] * h)
                c = 1.0 - beta
                g1, g2, g3 = 1.0 - beta * beta * beta, 1.5 * c * c * (1.0 + beta) / h, c * c * c / (h * h)
            a = z[2, i] + b0 * u_model[i]
            x0 = z[0, i] + h * z[1, i] + 0.5 * h * h * a
            x1 = z[1, i] + h * a
            e = y - x0
            z[0, i] = x0 + g1 * e
            z[1, i] = x1 + g2 * e
            z[2, i] = z[2, i] + g3 * e
        z[3, i] = y
        qd_out[i] = z[1, i]
        qdd_out[i] = z[2, i] + b0 * u_pair[i]


class ExtendedStateObserver(ModelEstimator):
    """`method: eso`: the linear ESO of Han, Gao's bandwidth, Miklosovic-Radke-Gao's current discrete form."""

    METHOD = "eso"
    STEP = staticmethod(eso_step)

    def _params(self, shape, b0):
        w = 2.0 * math.pi * per_joint(self.cfg.bandwidth_hz, shape, "eso.bandwidth_hz")
        return np.stack([b0, w, *eso_gains(w, self.period)])
