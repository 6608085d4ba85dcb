"""Levant's robust exact differentiator of second order: q, qd and qdd from the encoder alone.

Continuous form [Levant 2003], for a signal whose third derivative is bounded by L, written
non-recursively [Levant 2005]:

    z0' = -l2 L^(1/3) |z0 - q|^(2/3) sgn(z0 - q) + z1
    z1' = -l1 L^(2/3) |z0 - q|^(1/3) sgn(z0 - q) + z2
    z2' = -l0 L sgn(z0 - q)

with (l0, l1, l2) = (1.1, 1.5 * sqrt(2), 2), the non-recursive equivalents of Levant's recursive
parameters (1.1, 1.5, 2) for n = 2. It is exact on signals with |q'''| <= L after a finite time,
and with measurement noise of amplitude eps its errors are of the order L^(i/3) eps^((3-i)/3)
(the best possible asymptotics), with a sampling step tau of the order L tau^(3-i).

Discretely we use Livne and Levant's "proper" discretisation [Livne & Levant 2014], which adds
the Taylor terms of the chain of integrators so that the discrete differentiator keeps those
asymptotics (the plain Euler step does not for n >= 2):

    z0(t+dt) = z0 + dt z0' + dt^2/2 z2
    z1(t+dt) = z1 + dt z1'
    z2(t+dt) = z2 + dt z2'

Every step uses its own dt. The differentiator is explicit: the estimate at t_k is propagated
from the sample at t_(k-1) (it has not seen q_k yet), the form whose stability and accuracy the
paper proves; `current: true` reads the innovation of this cycle's sample instead (predict by the
Taylor terms, then correct with q_k), a variant without that sample of lag and without the proof.

[Levant 2003] A. Levant, "Higher-order sliding modes, differentiation and output-feedback
    control", Int. J. Control 76(9-10):924-941, 2003.
[Levant 2005] A. Levant, "Homogeneity approach to high-order sliding mode design",
    Automatica 41(5):823-830, 2005.
[Livne & Levant 2014] M. Livne, A. Levant, "Proper discretization of homogeneous
    differentiators", Automatica 50(8):2007-2014, 2014.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cdr_rt.estimation.base import ModelEstimator, interval, per_joint, reseed
from cdr_rt.schema import Vec, positive, spec

L0, L1, L2 = 1.1, 1.5 * math.sqrt(2.0), 2.0


@dataclass(frozen=True)
class LevantConfig:
    """Options of `method: levant`."""

    lipschitz: Vec = spec(2000.0, positive(), doc="L, a bound on |q'''| [rad/s^3]: larger converges faster and "
                                                  "chatters more (errors ~ L^(i/3) eps^((3-i)/3))")
    current: bool = spec(False, doc="correct with this cycle's sample (no sample of lag; not the published form)")
    torque_input: bool = spec(False, doc="feed the applied torque forward, z1' = b0 tau + z2 + ..., so z2 estimates "
                                         "the unknown part f = qdd - tau/J and L bounds |f'|")
    inertia: Vec | None = spec(None, positive(), doc="the model's inertia J per joint [kg m^2]; null = the law's Mbar")


def levant_step(z, p, q, dt, u_model, u_pair, qd_out, qdd_out, period, max_gap):
    """One discrete step per joint. z rows: z0, z1, z2, last sample; p rows: L, current (0/1), b0,
    l2 L^(1/3), l1 L^(2/3), l0 L (the gains, precomputed: a power costs more than the rest of the step)."""
    for i in range(q.shape[0]):
        h = interval(dt[i], period)
        y = q[i]
        b0 = p[2, i]
        if h > max_gap:
            reseed(z, i, y, h, b0)
        else:
            a = b0 * u_model[i]
            if p[1, i] != 0.0:      # current: predict, then correct with this sample
                z0 = z[0, i] + h * z[1, i] + 0.5 * h * h * (z[2, i] + a)
                z1 = z[1, i] + h * (z[2, i] + a)
                z2 = z[2, i]
                e = z0 - y
            else:                   # Livne-Levant: from the previous sample to this instant
                z0, z1, z2 = z[0, i], z[1, i], z[2, i]
                e = z0 - z[3, i]
            s = 1.0 if e > 0.0 else (-1.0 if e < 0.0 else 0.0)
            r = abs(e) ** (1.0 / 3.0)
            c1 = p[3, i] * r * r * s
            c2 = p[4, i] * r * s
            c3 = p[5, i] * s
            if p[1, i] != 0.0:
                z[0, i] = z0 - h * c1
                z[1, i] = z1 - h * c2
                z[2, i] = z2 - h * c3
            else:
                z[0, i] = z0 + h * (z1 - c1) + 0.5 * h * h * (z2 + a)
                z[1, i] = z1 + h * (z2 + a - c2)
                z[2, i] = z2 - h * c3
        z[3, i] = y
        qd_out[i] = z[1, i]
        qdd_out[i] = z[2, i] + b0 * u_pair[i]


class LevantDifferentiator(ModelEstimator):
    """`method: levant`: Levant's second-order robust exact differentiator, Livne-Levant discretisation."""

    METHOD = "levant"
    STEP = staticmethod(levant_step)

    def _params(self, shape, b0):
        lip = per_joint(self.cfg.lipschitz, shape, "levant.lipschitz")
        return np.stack([lip, np.full(lip.size, 1.0 if self.cfg.current else 0.0), b0,
                         L2 * lip ** (1.0 / 3.0), L1 * lip ** (2.0 / 3.0), L0 * lip])
