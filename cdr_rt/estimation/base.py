"""The one base of every estimator: shapes, time steps, long gaps, the torque input.

Each estimator's arithmetic is one scalar step function (a loop over the flattened joints),
written so that numba (the optional `sim` extra) compiles it to machine code; without numba the
same function runs as plain Python: the same numbers, slower. The control loop calls `advance`
once per cycle on 2 joints (its record's arrays, written in place), a study `update` once per
period on a (batch, joints) array; both go through the same step, so a batch row equals the same
run done alone.

Conventions (one per estimator, shared here):
- `q` is the sample of this cycle; `dt` the time since the previous one (scalar or per joint;
  None = the nominal period; a non-positive or non-finite dt also reads as the nominal period,
  like the loop's repeated frames).
- A long gap (dt > max_gap_periods * T, e.g. a stalled host) is not differentiated across: the
  joint is re-seeded at the new sample, its velocity set to the mean velocity over the gap
  ((q - q_prev) / dt, accurate because the baseline is long), its acceleration to zero; a
  torque-driven observer keeps its estimate of the lumped dynamics N (a slowly varying state by
  its model, and the gap says nothing against it). Kalman covariances restart at steady state.
- `tau` is the torque that acted over the last interval. A torque-driven observer uses it as the
  known input of its model, delayed by `torque_delay` samples where the measurement lags the
  torque (a delayed sensor, a drive that reports the position sampled when the last command was
  applied), and reports qdd = b0 * tau + f, the acceleration that pairs with this very torque in
  the TDE (eq 18): Nhat = tau - Mbar qdd = -Mbar f, its own estimate of N, for any TDE delay L.
"""

from __future__ import annotations

import importlib.util
import logging
import math
from collections.abc import Callable
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

HAVE_NUMBA = importlib.util.find_spec("numba") is not None   # the `sim` extra: compiled estimators
_JIT: dict[Callable, Callable] = {}
_WARNED = False


def compiled(fn: Callable) -> Callable:
    """fn compiled by numba (cached on disk), or fn itself where numba is not installed."""
    global _WARNED
    if fn in _JIT:
        return _JIT[fn]
    try:
        from numba import njit  # noqa: PLC0415 - the optional `sim` extra
    except ImportError:  # pragma: no cover - exercised only without the extra
        if not _WARNED:
            log.warning("numba is not installed: estimators run in plain Python (install the 'sim' extra)")
            _WARNED = True
        out = fn
    else:
        out = njit(cache=True, fastmath=False)(fn)
    _JIT[fn] = out
    return out


def _interval(h, period):
    """A sample's interval: its own dt where that is a positive finite number, else the period."""
    return h if h > 0.0 and math.isfinite(h) else period


interval = compiled(_interval)


def _reseed(z, i, y, h, b0):
    """After a gap longer than max_gap, joint i's state restarts from the sample y: the velocity
    from the last sample h ago, f (z row 2) kept where it is the model's disturbance (b0 != 0)."""
    z[1, i] = (y - z[3, i]) / h
    z[0, i] = y
    if b0 == 0.0:
        z[2, i] = 0.0


reseed = compiled(_reseed)


def per_joint(values, shape: tuple[int, ...], name: str) -> np.ndarray:
    """A config value (scalar or one per joint) as a flat array over a (..., n) shape."""
    a = np.asarray(values, dtype=float)
    while a.ndim > len(shape) and a.shape[0] == 1:   # (1, n) for a single run's (n,)
        a = a[0]
    try:
        return np.ascontiguousarray(np.broadcast_to(a, shape)).reshape(-1).copy()
    except ValueError:
        raise ValueError(f"{name}: {a.size} values do not fit joints shaped {shape}") from None


def _carry_step(z, qd_out, qdd_out, u, b0, tau_j, dt, period, max_gap, q_now, first):
    """One interval of the carry over torque_delay (q_now, qd_out advanced under tau_j with the
    model's f = qdd_out - b0 u held); first: start from the estimate at the sample (z[0], z[1])."""
    for i in range(u.shape[0]):
        h = dt[i]
        if not (h > 0.0 and h <= max_gap):
            h = period
        if first:
            q_now[i] = z[0, i]
            qd_out[i] = z[1, i]
        a = qdd_out[i] - b0[i] * u[i] + b0[i] * tau_j[i]
        v = qd_out[i]
        q_now[i] += h * v + 0.5 * h * h * a
        qd_out[i] = v + h * a


carry_step = compiled(_carry_step)


def _carry_delayed(z, qd_out, qdd_out, u, b0, hist, dt, period, max_gap, q_now):
    """After a step whose model input was hist[0] (the torque of torque_delay intervals ago): push u
    into the shift register hist (oldest row first) and carry (q, qd) from the sample over the
    torques that acted since, oldest first (exact for the model's constant f)."""
    d = hist.shape[0]
    for k in range(d - 1):
        for i in range(u.shape[0]):
            hist[k, i] = hist[k + 1, i]
    for i in range(u.shape[0]):
        hist[d - 1, i] = u[i]
    for k in range(d):
        carry_step(z, qd_out, qdd_out, u, b0, hist[k], dt, period, max_gap, q_now, k == 0)


carry_delayed = compiled(_carry_delayed)


class KernelEstimator:
    """Common state handling for an estimator whose step is a compiled kernel.

    Subclasses set ROWS (state rows per joint), build `self._p` (parameter rows, flat over the
    joints) in `_params`, seed the state in `_seed`, and name their step function in STEP with
    signature step(z, p, q, dt, u_model, u_pair, qd_out, qdd_out, period, max_gap).
    """

    METHOD = ""
    ROWS = 4
    fuses_motor = False            # takes no motor encoder beside the sample (cdr_rt.estimation.fused does)
    # the predictor (cdr_rt.estimation.predict) advances the stage's sample over the whole horizon: the
    # estimate carries nothing past the sample (False: it starts from .position, carried over torque_delay)
    predict_from_sample = False
    cfg: Any = None
    inertia: Any = None            # the model's inertia J per joint (b0 = 1/J); None = the law's Mbar
    STEP: Callable = staticmethod(lambda *a: None)
    torque_input = False

    def observe_motor(self, q_motor, fresh=None) -> None:
        """Only a fusing estimator (fuses_motor) takes the motor encoder."""
        raise TypeError(f"{type(self).__name__} does not fuse a motor encoder")

    def __init__(self, period: float, max_gap_periods: float = 10.0, torque_delay: int = 0,
                 mbar: np.ndarray | None = None):
        self.period = float(period)
        self.max_gap = float(max_gap_periods) * self.period
        self.torque_delay = int(torque_delay)
        self.mbar = None if mbar is None else np.asarray(mbar, dtype=float)
        if self.torque_input and self.mbar is None and self.inertia is None:
            raise ValueError(f"estimation.{self.METHOD}.torque_input: true needs estimation.{self.METHOD}.inertia or "
                             "the law's Mbar (tau = Mbar qdd + N, eq 4); this controller has no Mbar")
        if self.torque_input and self.mbar is not None and not np.all(self.mbar > 0):
            raise ValueError(f"estimation.method {self.METHOD!r}: Mbar must be > 0, got {self.mbar}")
        self._step = compiled(type(self).STEP)
        self._carry = carry_delayed
        self._z: np.ndarray | None = None
        self._shape: tuple[int, ...] = ()
        # the torques of the last torque_delay intervals, oldest row first (a shift register)
        self._hist = np.zeros((self.torque_delay, 0))
        self._q_now = np.zeros(0)
        self.qd: np.ndarray = np.zeros(0)      # the last estimate (empty before the first reset)
        self.qdd: np.ndarray = np.zeros(0)
        # the position estimate at the current instant (a view, valid until the next update; None before
        # the first reset): the filtered sample, carried over torque_delay intervals
        self.position: np.ndarray | None = None
        self._warm()

    # ---------------------------------------------------------------- subclass hooks
    def _params(self, shape: tuple[int, ...], b0: np.ndarray) -> np.ndarray:
        """Parameter rows (rows, joints) for joints shaped `shape`; b0 = 1/Mbar or 0, flat."""
        raise NotImplementedError

    def _seed(self, z: np.ndarray, p: np.ndarray, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> None:
        z[0], z[1], z[2], z[3] = q, qd, qdd, q

    # ---------------------------------------------------------------- interface
    def reset(self, q, qd=None, qdd=None) -> None:
        """Start at a known state (q, qd, qdd), no start-up transient; the torque before it is taken as 0."""
        q = np.array(q, dtype=float)
        shape = q.shape
        qf = q.reshape(-1)
        qdf = np.zeros_like(qf) if qd is None else per_joint(qd, shape, "qd")
        qddf = np.zeros_like(qf) if qdd is None else per_joint(qdd, shape, "qdd")
        if shape != self._shape or self._z is None:
            self._shape = shape
            self._b0flat = self._b0(shape)
            self._p = self._params(shape, self._b0flat)
            self._nominal = np.full(qf.size, self.period)
            self._zero = np.zeros(qf.size)
            self._q_now = np.zeros(qf.size)
        z = np.zeros((self.ROWS, qf.size))
        self._seed(z, self._p, qf, qdf, qddf)
        self._z = z
        self._hist = np.zeros((self.torque_delay, qf.size))
        self._u_model = self._hist[0] if self.torque_delay else None
        self.position = z[0].reshape(shape)
        self.qd, self.qdd = qdf.reshape(shape), qddf.reshape(shape)

    def update(self, q, dt=None, tau=None) -> tuple[np.ndarray, np.ndarray]:
        """Advance by one sample q taken dt after the previous one; tau = the torque of the last interval."""
        if self._z is None:
            self.reset(q)
            return self.qd, self.qdd
        shape = self._shape
        qf = self._flat(q, "q")
        if dt is None:
            dtf = self._nominal
        elif np.ndim(dt) == 0:
            dtf = np.full(qf.size, float(dt))
        else:
            dtf = self._flat(dt, "dt")   # (a read-only broadcast view would make numba compile a 2nd signature)
        u = self._zero if tau is None else self._flat(tau, "tau")
        out = np.empty((2, qf.size))
        self.advance(qf, dtf, u, out[0], out[1])
        if len(shape) != 1:
            self.qd, self.qdd = out[0].reshape(shape), out[1].reshape(shape)
        return self.qd, self.qdd

    def advance(self, q: np.ndarray, dt: np.ndarray, tau: np.ndarray, qd_out: np.ndarray,
                qdd_out: np.ndarray) -> None:
        """`update` on flat float64 arrays of the reset size (dt per joint, tau the torque of the last
        interval), writing the estimate into qd_out and qdd_out: the control loop's lean path."""
        z = self._z
        if z is None:
            self.reset(q)
            qd_out[:], qdd_out[:] = self.qd, self.qdd
            return
        d = self.torque_delay
        self._step(z, self._p, q, dt, self._u_model if d else tau, tau, qd_out, qdd_out, self.period, self.max_gap)
        if d:
            # the sample is torque_delay intervals old: carry (q, qd) over them through the model with the
            # torques that acted since
            self._carry(z, qd_out, qdd_out, tau, self._b0flat, self._hist, dt, self.period, self.max_gap,
                        self._q_now)
            self.position = self._q_now.reshape(self._shape) if len(self._shape) != 1 else self._q_now
        self.qd, self.qdd = qd_out, qdd_out

    @property
    def q(self) -> np.ndarray | None:
        """A copy of `position` (the law uses the raw sample today; with a delayed sensor this one is not late)."""
        return None if self.position is None else self.position.copy()

    # ---------------------------------------------------------------- helpers
    def _flat(self, a, name: str) -> np.ndarray:
        """a as the kernels' flat, C-contiguous, writable float64 array over the reset shape (a read-only
        or strided view would make numba compile a second signature)."""
        if type(a) is not np.ndarray or a.dtype != np.float64 or not (a.flags.c_contiguous and a.flags.writeable):
            a = np.array(a, dtype=np.float64)
        if a.shape != self._shape:
            try:
                a = np.array(np.broadcast_to(a, self._shape))
            except ValueError:
                raise ValueError(f"{name} shaped {a.shape}, the estimator was reset with {self._shape}") from None
        return a.reshape(-1)

    def _b0(self, shape: tuple[int, ...]) -> np.ndarray:
        """b0 = 1/J per joint, J the configured inertia or the law's Mbar (tau = Mbar qdd + N, eq 4); 0 without
        torque."""
        if not self.torque_input:
            return np.zeros(int(np.prod(shape)))
        if self.inertia is not None:
            return 1.0 / per_joint(self.inertia, shape, f"{self.METHOD}.inertia")
        return 1.0 / per_joint(self.mbar, shape, "mbar")

    def _warm(self) -> None:
        """Compile (or load) the kernels now, not in the first cycle of a real-time run."""
        cfg = self.cfg
        n = max([len(v) for v in vars(cfg).values() if isinstance(v, tuple)] + [1]) if cfg is not None else 1
        p = self._params((n,), np.full(n, 1.0 if self.torque_input else 0.0))
        m = p.shape[1]
        z = np.zeros((self.ROWS, m))
        self._seed(z, p, np.zeros(m), np.zeros(m), np.zeros(m))
        v, out = np.zeros(m), np.zeros((2, m))
        self._step(z, p, v, np.full(m, self.period), v, v, out[0], out[1], self.period, self.max_gap)
        self._carry(z, out[0], out[1], v, v, np.zeros((max(self.torque_delay, 1), m)), np.full(m, self.period),
                    self.period, self.max_gap, np.zeros(m))


class ModelEstimator(KernelEstimator):
    """A kernel estimator with a model of the joint (ESO, Levant, Kalman): its configuration section,
    and the applied torque as a known input where that section says so."""

    def __init__(self, cfg: Any, period: float, max_gap_periods: float = 10.0, torque_delay: int = 0,
                 mbar: np.ndarray | None = None):
        self.cfg = cfg
        self.torque_input = cfg.torque_input
        self.inertia = cfg.inertia
        super().__init__(period, max_gap_periods, torque_delay, mbar)
