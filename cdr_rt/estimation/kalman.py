"""Kalman filter on a position-velocity-acceleration model, each sample with its own time step.

The model is the continuous Wiener-process-acceleration model of tracking [Bar-Shalom et al.
2001, sec. 6.2.3]: x = (q, qd, a), a driven by white noise of spectral density qc, discretised
exactly over the sample's dt:

    Phi = [[1, dt, dt^2/2], [0, 1, dt], [0, 0, 1]]
    Q   = qc [[dt^5/20, dt^4/8, dt^3/6], [dt^4/8, dt^3/3, dt^2/2], [dt^3/6, dt^2/2, dt]]

and the encoder is y = q + v with v white of variance r (a quantiser of step D adds D^2/12
[Widrow & Kollar 2008]). At a constant dt the covariance converges to a steady state whose gain
is the alpha-beta-gamma tracker [Kalata 1984]; the filter starts there (no start-up transient)
and runs the covariance recursion on every sample, so a late or early sample gets the gain its
own dt calls for: non-uniform sampling is in the model, not patched around.

Only the ratio qc / r sets the gains. We set it from a bandwidth: for the continuous-time
(Kalman-Bucy) filter of a triple integrator with measurement density r T, the poles lie on a
Butterworth circle of radius (qc / (r T))^(1/6) (the symmetric root locus of optimal filtering,
[Anderson & Moore 1979, ch. 4]); so qc = r T (2 pi f)^6 puts them at f. r is normalised to 1.

With the torque as input the same filter estimates (q, qd, f) for qdd = b0 tau + f with
b0 = 1/Mbar: f = -N/Mbar is then the slowly varying state (a random walk) and N the TDE's lumped
dynamics (tau = Mbar qdd + N, eq 4), a Kalman filter with tau/Mbar as input.

[Bar-Shalom et al. 2001] Y. Bar-Shalom, X. R. Li, T. Kirubarajan, "Estimation with Applications
    to Tracking and Navigation", Wiley, 2001.
[Kalata 1984] P. R. Kalata, "The tracking index: a generalized parameter for alpha-beta and
    alpha-beta-gamma target trackers", IEEE Trans. Aerosp. Electron. Syst. 20(2):174-182, 1984.
[Widrow & Kollar 2008] B. Widrow, I. Kollar, "Quantization Noise", Cambridge Univ. Press, 2008.
[Anderson & Moore 1979] B. D. O. Anderson, J. B. Moore, "Optimal Filtering", Prentice-Hall, 1979.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cdr_rt.estimation.base import ModelEstimator, compiled, interval, per_joint, reseed
from cdr_rt.schema import Vec, positive, spec

# z rows: 0 q, 1 qd, 2 a (or f), 3 last sample, 4..9 covariance (p00 p01 p02 p11 p12 p22)
# p rows: 0 b0, 1 qc (r = 1), 2..7 the steady-state covariance at the nominal period


@dataclass(frozen=True)
class KalmanConfig:
    """Options of `method: kalman`."""

    bandwidth_hz: Vec = spec(60.0, positive(),
                             doc="sets the process noise qc = r T (2 pi f)^6: the Butterworth radius of the filter's "
                                 "poles [Hz]")
    torque_input: bool = spec(False, doc="use the applied torque as a known input, qdd = tau/J + f, f a random walk; "
                                         "false = white-noise jerk model")
    inertia: Vec | None = spec(None, positive(), doc="the model's inertia J per joint [kg m^2]; null = the law's Mbar")


def kalman_step(z, p, q, dt, u_model, u_pair, qd_out, qdd_out, period, max_gap):
    """One predict-correct cycle per joint with Phi(dt), Q(dt) of the sample's own dt."""
    for i in range(q.shape[0]):
        h = interval(dt[i], period)
        y = q[i]
        b0 = p[0, i]
        if h > max_gap:
            reseed(z, i, y, h, b0)
            for k in range(6):
                z[4 + k, i] = p[2 + k, i]
        else:
            qc = p[1, i]
            a00, a01, a02, a11, a12, a22 = z[4, i], z[5, i], z[6, i], z[7, i], z[8, i], z[9, i]
            h2 = 0.5 * h * h
            # Phi P Phi^T + Q
            r0 = (a00 + h * a01 + h2 * a02, a01 + h * a11 + h2 * a12, a02 + h * a12 + h2 * a22)
            r1 = (a01 + h * a02, a11 + h * a12, a12 + h * a22)
            m00 = r0[0] + h * r0[1] + h2 * r0[2] + qc * h ** 5 / 20.0
            m01 = r0[1] + h * r0[2] + qc * h ** 4 / 8.0
            m02 = r0[2] + qc * h ** 3 / 6.0
            m11 = r1[1] + h * r1[2] + qc * h ** 3 / 3.0
            m12 = r1[2] + qc * h2
            m22 = a22 + qc * h
            acc = z[2, i] + b0 * u_model[i]
            x0 = z[0, i] + h * z[1, i] + h2 * acc
            x1 = z[1, i] + h * acc
            s = m00 + 1.0
            k0, k1, k2 = m00 / s, m01 / s, m02 / s
            e = y - x0
            z[0, i] = x0 + k0 * e
            z[1, i] = x1 + k1 * e
            z[2, i] = z[2, i] + k2 * e
            z[4, i] = m00 - k0 * m00
            z[5, i] = m01 - k0 * m01
            z[6, i] = m02 - k0 * m02
            z[7, i] = m11 - k1 * m01
            z[8, i] = m12 - k1 * m02
            z[9, i] = m22 - k2 * m02
        z[3, i] = y
        qd_out[i] = z[1, i]
        qdd_out[i] = z[2, i] + b0 * u_pair[i]


def steady_covariance(qc: np.ndarray, period: float, iterations: int = 20000) -> np.ndarray:
    """The covariance the recursion converges to at a constant period (6 rows, one column per joint)."""
    m = qc.size
    p = np.zeros((8, m))
    p[1] = qc
    z = np.zeros((10, m))
    z[4], z[7], z[9] = 1.0, 1.0 / period ** 2, 1.0 / period ** 4   # any positive start converges
    step = compiled(kalman_step)
    v = np.zeros(m)
    dts = np.full(m, period)
    out = np.empty((2, m))
    prev = z[4:].copy()
    for k in range(iterations):
        step(z, p, v, dts, v, v, out[0], out[1], period, math.inf)
        if k % 50 == 49:
            if np.all(np.abs(z[4:] - prev) <= 1e-13 * np.abs(z[4:]) + 1e-300):
                break
            prev = z[4:].copy()
    return z[4:].copy()


class KalmanFilter(ModelEstimator):
    """`method: kalman`: a Kalman filter on (q, qd, qdd), or on (q, qd, -N/Mbar) with the torque as input."""

    METHOD = "kalman"
    ROWS = 10
    STEP = staticmethod(kalman_step)

    def __init__(self, cfg: KalmanConfig, period: float, max_gap_periods: float = 10.0, torque_delay: int = 0,
                 mbar: np.ndarray | None = None):
        self._steady: dict[float, np.ndarray] = {}      # before the base's warm-up builds the parameters
        super().__init__(cfg, period, max_gap_periods, torque_delay, mbar)

    def _params(self, shape, b0):
        w = 2.0 * math.pi * per_joint(self.cfg.bandwidth_hz, shape, "kalman.bandwidth_hz")
        qc = self.period * w ** 6
        p = np.empty((8, qc.size))
        p[0], p[1] = b0, qc
        # one steady state per distinct bandwidth (a batch of 1000 rows has two of them)
        uniq, inv = np.unique(qc, return_inverse=True)
        todo = [u for u in uniq if float(u) not in self._steady]
        if todo:
            ss = steady_covariance(np.array(todo), self.period)
            for j, u in enumerate(todo):
                self._steady[float(u)] = ss[:, j]
        p[2:] = np.stack([self._steady[float(u)] for u in uniq], axis=1)[:, inv.reshape(-1)]
        return p

    def _seed(self, z, p, q, qd, qdd):
        z[0], z[1], z[2], z[3] = q, qd, qdd, q
        z[4:] = p[2:]

    @property
    def gains(self) -> np.ndarray:
        """The steady-state gain K = (alpha, beta/T, gamma/T^2) per joint (with r = 1 it is P's first row)."""
        return self._p[2:5].copy()
