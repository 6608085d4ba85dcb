"""`method: filters` as a compiled kernel: the same backward differences and low-pass filters as
`cdr_rt.estimation.Differentiator` (which stays the numpy reference; tests/test_estimation.py
holds the two to 1e-12), one call per sample for all joints instead of ~15 numpy calls.

qd = LPF_v((q_k - q_{k-1}) / dt), qdd = LPF_a((qd_k - qd_{k-1}) / dt); across a gap longer than
max_gap the joint restarts at the mean velocity over the gap with qdd = 0 and its filters at
steady state there.
"""

from __future__ import annotations

import math

import numpy as np

from cdr_rt.estimation.base import KernelEstimator

# state rows: previous sample, previous qd, velocity filter y z1 z2, acceleration filter y z1 z2
ROWS = 8
# parameter rows per filter (velocity at 0, acceleration at 7): order, alpha, b0, b1, b2, a1, a2
PR = 7


def _lp_coeffs(cfg, period: float) -> list[float]:
    """The coefficients of estimation.LowPass for this FilterConfig (order 0, 1 or 2)."""
    if cfg.order == 1:
        return [1.0, 1.0 - math.exp(-2.0 * math.pi * cfg.cutoff_hz * period), 0, 0, 0, 0, 0]
    if cfg.order == 2:
        wc = 2.0 / period * math.tan(math.pi * cfg.cutoff_hz * period)
        k = 2.0 / period
        z = cfg.damping
        a0 = k * k + 2 * z * wc * k + wc * wc
        return [2.0, 0.0, wc * wc / a0, 2 * wc * wc / a0, wc * wc / a0, (2 * wc * wc - 2 * k * k) / a0,
                (k * k - 2 * z * wc * k + wc * wc) / a0]
    return [0.0] * PR


def filters_step(z, p, q, dt, u_model, u_pair, out, period, max_gap):
    for i in range(q.shape[0]):
        h = dt[i]
        if not (h > 0.0) or not math.isfinite(h):
            h = period
        y = q[i]
        if h > max_gap:
            qd = (y - z[0, i]) / h
            qdd = 0.0
            for base, x, row in ((0, qd, 2), (PR, qdd, 5)):      # filters to steady state there
                z[row, i] = x
                z[row + 1, i] = x * (1.0 - p[base + 2, i])
                z[row + 2, i] = x * (p[base + 4, i] - p[base + 6, i])
        else:
            inv = 1.0 / h
            x = (y - z[0, i]) * inv
            order = p[0, i]
            if order == 1.0:
                qd = z[2, i] + p[1, i] * (x - z[2, i])
                z[2, i] = qd
            elif order == 2.0:
                qd = p[2, i] * x + z[3, i]
                z[3, i] = p[3, i] * x - p[5, i] * qd + z[4, i]
                z[4, i] = p[4, i] * x - p[6, i] * qd
                z[2, i] = qd
            else:
                qd = x
            xa = (qd - z[1, i]) * inv
            order = p[PR, i]
            if order == 1.0:
                qdd = z[5, i] + p[PR + 1, i] * (xa - z[5, i])
                z[5, i] = qdd
            elif order == 2.0:
                qdd = p[PR + 2, i] * xa + z[6, i]
                z[6, i] = p[PR + 3, i] * xa - p[PR + 5, i] * qdd + z[7, i]
                z[7, i] = p[PR + 4, i] * xa - p[PR + 6, i] * qdd
                z[5, i] = qdd
            else:
                qdd = xa
        z[0, i] = y
        z[1, i] = qd
        out[0, i] = qd
        out[1, i] = qdd


class FilterKernel(KernelEstimator):
    """Differentiator's math, compiled (numba); chosen by make_estimator where numba is installed."""

    METHOD = "filters"
    ROWS = ROWS
    STEP = staticmethod(filters_step)

    def __init__(self, cfg, period: float, max_gap_periods: float = 10.0):
        self.fcfg = cfg
        self._coeffs = _lp_coeffs(cfg.velocity_filter, period) + _lp_coeffs(cfg.acceleration_filter, period)
        super().__init__(period, max_gap_periods, 0, None)

    def _params(self, shape, b0):
        n = int(np.prod(shape))
        return np.repeat(np.array(self._coeffs, dtype=float)[:, None], n, axis=1)

    def _seed(self, z, p, q, qd, qdd):
        z[0], z[1] = q, qd
        for base, x, row in ((0, qd, 2), (PR, qdd, 5)):
            z[row] = x
            z[row + 1] = x * (1.0 - p[base + 2])
            z[row + 2] = x * (p[base + 4] - p[base + 6])

    @property
    def q(self):
        return None if self._z is None else self._z[0].reshape(self._shape).copy()
