"""Time-delay estimation (TDE) of the lumped dynamics, eq (18): the model-free part of every TDE law.

Pure math on arrays shaped (..., n_joints). Its inputs are the estimated acceleration and the
torque that acted; the estimation module provides the first, the loop the second.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from cdr_rt.estimation import FilterConfig, LowPass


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
        self.filter = LowPass(nhat_filter, period)
        self._tau_hist: deque = deque()
        self._qdd_hist: deque = deque()
        self.nhat: np.ndarray | None = None
        self.held = 0            # calls Nhat was held instead of updated (across feedback gaps)

    def reset(self, tau: np.ndarray, qdd: np.ndarray) -> None:
        tau = np.asarray(tau, dtype=float)
        qdd = np.asarray(qdd, dtype=float)
        # older samples: at call k the pair uses qdd from L-1 calls ago and tau from L-1+lag calls ago
        self._tau_hist = deque(tau.copy() for _ in range(self.delay - 1 + self.torque_lag))
        self._qdd_hist = deque(qdd.copy() for _ in range(self.delay - 1))
        self.nhat = tau - self.mbar * qdd
        self.filter.reset(self.nhat)

    def update(self, qdd: np.ndarray, tau_last: np.ndarray, hold: np.ndarray | bool = False) -> np.ndarray:
        """hold: the newest acceleration spans a gap in the feedback (a stalled host, lost frames):
        pairing it with a torque is meaningless, so Nhat keeps its last value and the histories
        move on (the next pairs are consistent again)."""
        tau_hist, qdd_hist = self._tau_hist, self._qdd_hist
        # copies: the caller may refill the same arrays next period (the loop's cycle record does)
        if tau_hist:
            tau_hist.append(np.array(tau_last, dtype=float))
            tau_l = tau_hist.popleft()
        else:
            tau_l = tau_last
        if qdd_hist:
            qdd_hist.append(np.array(qdd, dtype=float))
            qdd_l = qdd_hist.popleft()
        else:
            qdd_l = qdd
        if self.nhat is not None and np.any(hold):
            self.held += 1
            if np.all(hold):
                return self.nhat
            # joints without a gap move on; the filter state of a held joint is kept as it was
            st = self.filter.state()
            new = self.filter(tau_l - self.mbar * qdd_l)
            keep = np.asarray(hold, dtype=bool)
            self.filter.restore({k: np.where(keep, v, getattr(self.filter, k)) if isinstance(v, np.ndarray) else v
                                 for k, v in st.items()})
            self.nhat = np.where(keep, self.nhat, new)
            return self.nhat
        self.nhat = self.filter(tau_l - self.mbar * qdd_l)
        return self.nhat

    def state(self) -> dict:
        return {"tau_hist": [t.copy() for t in self._tau_hist],
                "qdd_hist": [q.copy() for q in self._qdd_hist],
                "nhat": None if self.nhat is None else self.nhat.copy(),
                "filter": self.filter.state()}

    def restore(self, st: dict) -> None:
        self._tau_hist = deque(st["tau_hist"])
        self._qdd_hist = deque(st["qdd_hist"])
        self.nhat = st["nhat"]
        self.filter.restore(st["filter"])
