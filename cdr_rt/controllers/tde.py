"""Time-delay estimation (TDE) of the lumped dynamics, eq (18): the model-free part of every TDE law.

The arithmetic is kernel.tde, run inside each TDE law's kernel; this class holds its
configuration (Mbar, the delay L, the torque lag, the Nhat filter's coefficients), starts its
columns of a law's state, and on its own runs eq (18) over rows (tests, studies of the estimate).
Its inputs are the estimated acceleration and the torque that acted; the estimation module
provides the first, the loop the second.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from cdr_rt.controllers.kernel import IN, TDE_PARAMS, TDE_STATE, TP, TS, layout, row_kernel, tde
from cdr_rt.estimation import FilterConfig
from cdr_rt.estimation.filters import lowpass_coeffs


def lowpass_coefficients(cfg: FilterConfig, period: float) -> dict[str, float]:
    """The Nhat filter's coefficients by parameter column (estimation.filters.lowpass_coeffs: order 1
    exact pole, order 2 the bilinear transform with frequency prewarping)."""
    order, alpha, b0, b1, b2, a1, a2 = lowpass_coeffs(cfg, period)
    if order == 1.0:
        return {"falpha": alpha}
    if order == 2.0:
        return {"fb0": b0, "fb1": b1, "fb2": b2, "fa1": a1, "fa2": a2}
    return {}


# eq (18) on its own: the shared columns, and Nhat out
_S = layout("TdeOnly", *TDE_STATE)
_O = layout("TdeOut", "nhat")


@row_kernel
def step_tde(p, st, inp, out, T):
    for j in range(inp.shape[0]):
        out[j, 0] = tde(p, st, j, inp[j, IN.qdd], inp[j, IN.tau], inp[j, IN.hold], len(_S))   # (18)


class TimeDelayEstimator:
    """Nhat(t) = tau(t-L) - Mbar * qdd(t-L), eq (18), with L a whole number of periods.

    `qdd` passed in at call k is the estimate from the newest sample (a backward second
    difference is the acceleration one sample back); `tau_last` is the torque commanded at the
    previous call. For L = 1 and no lag: Nhat_k = tau_{k-1} - Mbar * qdd_k, the usual form.

    `torque_lag`: how many calls older the torque must be to act at the instant the
    acceleration describes. A drive whose sample is one call old when it is read (CiA 402 read
    after its SYNC, MIT replying to the command) shows the effect of a torque one call later,
    so its torque is paired with the acceleration of the same instant by lagging the torque by
    one more call, instead of delaying both (which pairs an acceleration with the torque that
    followed it).
    """

    def __init__(self, mbar: np.ndarray, delay: int, nhat_filter: FilterConfig, period: float,
                 torque_lag: int = 0):
        self.mbar = mbar
        self.delay = int(delay)
        self.torque_lag = int(torque_lag)
        self.order = nhat_filter.order
        self.coefficients = lowpass_coefficients(nhat_filter, period)
        # history lengths: at call k the pair uses qdd from L-1 calls ago and tau from L-1+lag calls ago
        self.dt = self.delay - 1 + self.torque_lag
        self.dq = self.delay - 1
        self.period = float(period)
        self.held = 0            # calls Nhat was held instead of updated (across feedback gaps)
        self._st: np.ndarray | None = None

    # ---- as a part of a law's kernel
    def write_params(self, p: np.ndarray, rows_of: Callable[[Any], np.ndarray]) -> None:
        """Its parameter columns (kernel.TDE_PARAMS) of a law's rows."""
        p[:, TP.mbar] = rows_of(self.mbar)
        p[:, TP.ford] = self.order
        for name, v in self.coefficients.items():
            p[:, getattr(TP, name)] = v
        p[:, TP.dt], p[:, TP.dq] = self.dt, self.dq

    def reset_rows(self, st: np.ndarray, h0: int, tau: np.ndarray, qdd: np.ndarray) -> None:
        """Start its state columns of a law's rows (tau, qdd shaped as the law's batch): histories
        full of (tau, qdd), Nhat = tau - Mbar qdd, the filter at steady state on Nhat (no start-up
        transient; direct form II transposed states for a constant input). h0: where the
        histories start."""
        tau = np.asarray(tau, dtype=float)
        nhat = (tau - self.mbar * np.asarray(qdd, dtype=float)).reshape(-1)
        tau_rows = tau.reshape(-1)
        qdd_rows = np.broadcast_to(qdd, tau.shape).reshape(-1)
        st[:, TS.nhat] = nhat
        if self.order == 1:
            st[:, TS.fy] = nhat
        elif self.order == 2:
            c = self.coefficients
            st[:, TS.fy] = nhat
            st[:, TS.fz1] = nhat * (1.0 - c["fb0"])
            st[:, TS.fz2] = nhat * (c["fb2"] - c["fa2"])
        for i in range(self.dt):
            st[:, h0 + i] = tau_rows
        for i in range(self.dq):
            st[:, h0 + self.dt + i] = qdd_rows

    # ---- on its own
    def reset(self, tau: np.ndarray, qdd: np.ndarray) -> None:
        tau = np.asarray(tau, dtype=float)
        shape = np.broadcast_shapes(tau.shape, np.shape(qdd), np.shape(self.mbar))
        tau = np.broadcast_to(tau, shape)
        rows = math.prod(shape)
        self._shape = shape
        self._p = np.zeros((rows, len(TDE_PARAMS)))
        self.write_params(self._p, lambda v: np.broadcast_to(np.asarray(v, dtype=float), shape).reshape(-1))
        self._st = np.zeros((rows, len(_S) + self.dt + self.dq))
        self._inp = np.zeros((rows, len(IN)))
        self._out = np.zeros((rows, len(_O)))
        self.reset_rows(self._st, len(_S), tau, qdd)

    def update(self, qdd: np.ndarray, tau_last: np.ndarray, hold: np.ndarray | bool = False) -> np.ndarray:
        """hold: the newest acceleration spans a gap in the feedback (a stalled host, lost frames):
        pairing it with a torque is meaningless, so Nhat keeps its last value and the histories
        move on (the next pairs are consistent again)."""
        if self._st is None:
            raise RuntimeError("TimeDelayEstimator: update() before reset()")
        inp = self._inp
        for col, x in ((IN.qdd, qdd), (IN.tau, tau_last), (IN.hold, hold)):
            inp[:, col] = np.broadcast_to(x, self._shape).reshape(-1)
        if np.any(hold):
            self.held += 1
        step_tde(self._p, self._st, inp, self._out, self.period)
        return self._out[:, 0].reshape(self._shape).copy()

    @property
    def nhat(self) -> np.ndarray | None:
        return None if self._st is None else self._st[:, TS.nhat].reshape(self._shape)
