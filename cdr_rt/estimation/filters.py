"""`method: filters` (the default): backward differences of the encoder position, each optionally low-passed.

qd = LPF_v((q_k - q_{k-1}) / dt) and qdd = LPF_a((qd_k - qd_{k-1}) / dt). With both filters off,
qdd is the paper's (q(t) - 2 q(t-T) + q(t-2T)) / T^2 of eq (18), which multiplies the encoder's
quantisation by 1/T^2; the paper notes a small Mbar or a low-pass filter suppress it, and where the
filter sits (on qd/qdd here, or on Nhat as a whole: `LowPass` in the TDE law) matters, so both are
offered. Across a long gap (dt > max_gap_periods T) a joint is re-seeded: qd = (q_k - q_{k-1}) / dt,
the mean over the gap, qdd = 0, its filters at steady state there (a difference across the gap is
not an acceleration).

The low-pass filters: order 1 exact-pole, order 2 a bilinear biquad with frequency prewarping (so
the cutoff is where configured), in direct form II transposed. `lowpass_coeffs` is their one
definition, shared by the compiled step here and by `LowPass` (the TDE's filter on Nhat).
"""

from __future__ import annotations

import math

import numpy as np

from cdr_rt.estimation.base import KernelEstimator, interval

# state rows: previous sample, previous qd, velocity filter y z1 z2, acceleration filter y z1 z2
ROWS = 8
# parameter rows per filter (velocity at 0, acceleration at 7): order, alpha, b0, b1, b2, a1, a2
PR = 7


def lowpass_coeffs(cfg, period: float) -> list[float]:
    """[order, alpha, b0, b1, b2, a1, a2] of the low-pass a FilterConfig names (order 0, 1 or 2)."""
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


class LowPass:
    """One discrete low-pass filter over arrays, state per element (the TDE law's filter on Nhat).

    order, alpha (order 1), b, a1, a2 (order 2) and the states _y, _z1, _z2 are read by the
    control laws' compiled kernels (cdr_rt.controllers.lean)."""

    def __init__(self, cfg, period: float):
        self.order = cfg.order
        self._y: np.ndarray | None = None
        c = lowpass_coeffs(cfg, period)
        if cfg.order == 1:
            self.alpha = c[1]
        elif cfg.order == 2:
            self.b = np.array(c[2:5])
            self.a1, self.a2 = c[5], c[6]

    def reset(self, x: np.ndarray) -> None:
        """Start at steady state on x (no start-up transient)."""
        x = np.asarray(x, dtype=float)
        if self.order == 1:
            self._y = x.copy()
        elif self.order == 2:
            # Direct form II transposed states at steady state for constant input x.
            b0, b1, b2 = self.b
            self._y = x.copy()
            self._z1 = x * (1.0 - b0)
            self._z2 = x * (b2 - self.a2)

    def state(self) -> dict:
        """The filter's state, for a dry run that must leave no trace (bumpless starts)."""
        return {k: (v.copy() if isinstance(v, np.ndarray) else v)
                for k, v in vars(self).items() if k in ("_y", "_z1", "_z2")}

    def restore(self, st: dict) -> None:
        for k, v in st.items():
            setattr(self, k, v)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if self.order == 0:
            return x
        if self._y is None:
            self.reset(x)
            assert self._y is not None
            return self._y.copy()
        if self.order == 1:
            y = self._y
            y += self.alpha * (x - y)
            return y.copy()
        b0, b1, b2 = self.b
        y = b0 * x + self._z1
        self._z1 = b1 * x - self.a1 * y + self._z2
        self._z2 = b2 * x - self.a2 * y
        self._y = y
        return y


def filters_step(z, p, q, dt, u_model, u_pair, qd_out, qdd_out, period, max_gap):
    for i in range(q.shape[0]):
        h = interval(dt[i], period)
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
        qd_out[i] = qd
        qdd_out[i] = qdd


class Differentiator(KernelEstimator):
    """`method: filters`: backward differences, low-passed as configured (one compiled step per sample)."""

    METHOD = "filters"
    ROWS = ROWS
    STEP = staticmethod(filters_step)
    predict_from_sample = True

    def __init__(self, cfg, period: float, max_gap_periods: float | None = None):
        """cfg: the EstimationConfig (its velocity_filter, acceleration_filter and, unless given,
        max_gap_periods)."""
        self.fcfg = cfg
        self._coeffs = lowpass_coeffs(cfg.velocity_filter, period) + lowpass_coeffs(cfg.acceleration_filter, period)
        super().__init__(period, cfg.max_gap_periods if max_gap_periods is None else max_gap_periods, 0, None)

    def _params(self, shape, b0):
        n = int(np.prod(shape))
        return np.repeat(np.array(self._coeffs, dtype=float)[:, None], n, axis=1)

    def _seed(self, z, p, q, qd, qdd):
        z[0], z[1] = q, qd
        for base, x, row in ((0, qd, 2), (PR, qdd, 5)):
            z[row] = x
            z[row + 1] = x * (1.0 - p[base + 2])
            z[row + 2] = x * (p[base + 4] - p[base + 6])
