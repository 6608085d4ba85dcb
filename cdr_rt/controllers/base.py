"""The controller interface: construct from validated gains, reset bumplessly, update.

Pure math on arrays shaped (..., n_joints): a leading batch axis in the gains or the measurements
runs many parameter sets at once. No I/O, no clock: the control period is a constructor argument.

Each law is written once, as a kernel over rows (controllers.kernel): the class declares the law
(its Gains, the layouts P, S, O of its parameter, state and output columns, what it exposes),
builds the row arrays at reset, starts bumplessly and calls the kernel in `update`. Its state lives
in the kernel's arrays: the state attributes (k3hat, the integrals) are views of their columns.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import Any, ClassVar

import numpy as np

from cdr_rt.controllers.kernel import (
    IN,
    TDE_PARAMS,
    TDE_STATE,
    TP,
    TS,
    all_finite,
    fill_inputs,
    first_out_of_bounds,
    law_healthy,
)
from cdr_rt.controllers.tde import TimeDelayEstimator
from cdr_rt.estimation import EstimationConfig


class Measurement:
    """What a controller sees each period: position, filtered derivatives, last commanded torque.

    `hold` (bool, or per joint): the newest acceleration spans a gap in the feedback (a stalled
    host, a lost frame), so a TDE law keeps its last Nhat for this period instead of pairing it.
    """

    __slots__ = ("q", "qd", "qdd", "tau_last", "hold")

    def __init__(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, tau_last: np.ndarray,
                 hold: np.ndarray | bool = False):
        self.q, self.qd, self.qdd, self.tau_last, self.hold = q, qd, qdd, tau_last, hold


class Reference:
    """Desired position and its first two derivatives (qd, dqd, ddqd in the paper)."""

    __slots__ = ("q", "dq", "ddq")

    def __init__(self, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray):
        self.q, self.dq, self.ddq = q, dq, ddq


def params_as_arrays(gains: Any) -> dict[str, np.ndarray]:
    """A gains dataclass (per-joint tuples) -> dict of float arrays, for the math."""
    out = {}
    for f in dataclasses.fields(gains):
        v = getattr(gains, f.name)
        if isinstance(v, (tuple, list, int, float)) and not isinstance(v, bool):
            out[f.name] = np.asarray(v, dtype=float)
        else:
            out[f.name] = v
    return out


def _state_view(col: int) -> property:
    def get(self: Controller) -> np.ndarray:
        return self._st[:, col].reshape(self._shape)

    def put(self: Controller, value: Any) -> None:
        self._st[:, col].reshape(self._shape)[...] = value

    return property(get, put, doc="a column of the kernel's state (a view)")


class Controller:
    """Base class. A law sets `name`, `Gains`, its `kernel` and the layouts P, S, O (parameters,
    state, outputs: kernel.layout, each starting with the shared TDE columns / the torque)."""

    name: ClassVar[str] = "base"
    label: ClassVar[str] = ""                  # readable name for tables and legends
    Gains: ClassVar[type]
    uses_tde: ClassVar[bool] = True
    # What the controller exposes, declared once: the loop, the daemon, the recorder, the figures
    # and the tests read these instead of guessing names. Each is a key of `internals`.
    adaptive_gain: ClassVar[str | None] = None      # its adaptive gain (k3hat of eq 14), if any
    sliding_variable: ClassVar[str | None] = None   # the sliding variable its reaching law drives
    tde_estimate: ClassVar[str | None] = None       # its TDE estimate Nhat (eq 18), if it uses TDE
    # The adaptive gains with the gain names of their configured bounds (the safety stage's watchdog).
    gain_bounds: ClassVar[dict[str, tuple[str | None, str | None]]] = {}
    # keeps its last output in the state `tau_cmd`, to see from the applied torque whether a limit
    # bound it (the anti-windup of its integrals and adaptive gain: kernel.limit_direction)
    tracks_command: ClassVar[bool] = False
    # the law: step(p, st, inp, out, T) over rows, and its column layouts
    kernel: ClassVar[Callable[..., None]]
    P: ClassVar[Any]
    S: ClassVar[Any]
    O: ClassVar[Any]
    _state_names: ClassVar[tuple[str, ...]] = ()     # S after the shared TDE columns
    internal_names: ClassVar[tuple[str, ...]] = ()   # O after the torque

    def __init_subclass__(cls, **kw) -> None:
        super().__init_subclass__(**kw)
        if cls.uses_tde and cls.tde_estimate is None:
            cls.tde_estimate = "nhat"
        if not cls.label:
            cls.label = cls.name
        if "S" in cls.__dict__:
            assert cls.S._fields[:len(TDE_STATE)] == TDE_STATE and cls.P._fields[:len(TDE_PARAMS)] == TDE_PARAMS
            assert cls.O._fields[0] == "tau"
            cls._state_names = cls.S._fields[len(TDE_STATE):]
            cls.internal_names = cls.O._fields[1:]
            for name in cls._state_names:
                setattr(cls, name, _state_view(getattr(cls.S, name)))

    def __init__(self, params: Mapping[str, Any], period: float,
                 estimation: EstimationConfig | None = None, bumpless_time: float = 0.05, torque_lag: int = 0):
        self.p = {k: (np.asarray(v, dtype=float) if isinstance(v, (np.ndarray, tuple, list, float, int))
                      and not isinstance(v, bool) else v) for k, v in params.items()}
        self.period = float(period)
        self.estimation = estimation or EstimationConfig()
        self.tde = (TimeDelayEstimator(self.p["mbar"], self.estimation.tde_delay,
                                       self.estimation.nhat_filter, self.period, torque_lag)
                    if self.uses_tde else None)
        # Decaying torque offset for bumpless starts of controllers without an integral state.
        self._offset_decay = math.exp(-self.period / bumpless_time) if bumpless_time > 0 else 0.0
        self._shape: tuple[int, ...] = ()
        self._internals: Mapping[str, np.ndarray] = MappingProxyType({})   # none before the first start
        self._ready = False

    # ------------------------------------------------------------- interface
    def reset(self, meas: Measurement, ref: Reference, tau0: np.ndarray | None = None) -> None:
        """Start (or take over) from the measured state so that update(meas, ref) == tau0.

        Integral states are zeroed, then whatever the law would output differently from
        tau0 is absorbed: into an integral where the law has one, otherwise into a torque
        offset that decays over `bumpless_time`. This makes starts and swaps bumpless.
        With tau0=None the controller starts cold, as in the paper's study: zero
        integrals and a TDE history of zero torque.
        """
        cold = tau0 is None
        tau0 = np.zeros_like(np.asarray(meas.q, dtype=float)) if cold else np.asarray(tau0, dtype=float)
        shape = np.broadcast_shapes(np.shape(meas.q), np.shape(tau0), *(np.shape(v) for v in self.p.values()
                                                                      if isinstance(v, np.ndarray)))
        self._alloc(shape)
        self._init(shape)
        if self.tracks_command:
            self.tau_cmd = tau0
        if self.tde is not None:
            self.tde.reset_rows(self._st, len(self.S), np.broadcast_to(tau0, shape), np.broadcast_to(meas.qdd, shape))
        self._ready = True
        if cold:
            return
        st, out = self._st.copy(), self._out.copy()
        trial = Measurement(meas.q, meas.qd, meas.qdd, np.broadcast_to(tau0, shape), meas.hold)
        tau_dry = self.update(trial, ref)
        self._st[...], self._out[...] = st, out
        self._absorb(np.broadcast_to(tau0, shape) - tau_dry)

    def update(self, meas: Measurement, ref: Reference) -> np.ndarray:
        """One control period: returns the torque to apply over the next period."""
        if not self._ready:
            raise RuntimeError(f"{self.name}: update() before reset()")
        inp = self._inp
        if self._flat:
            hold = meas.hold
            if type(hold) is bool:
                hold = self._holds[hold]
            held = fill_inputs(inp, meas.q, meas.qd, meas.qdd, meas.tau_last, hold, ref.q, ref.dq, ref.ddq)
        else:
            v = self._in_views
            for col, x in ((IN.q, meas.q), (IN.qd, meas.qd), (IN.qdd, meas.qdd), (IN.tau, meas.tau_last),
                           (IN.hold, meas.hold), (IN.rq, ref.q), (IN.rdq, ref.dq), (IN.rddq, ref.ddq)):
                np.copyto(v[col], x)
            held = bool(np.any(meas.hold))
        if held and self.tde is not None:
            self.tde.held += 1
        type(self).kernel(self._p, self._st, inp, self._out, self.period)
        return self._tau.copy()

    @property
    def internals(self) -> Mapping[str, np.ndarray]:
        """Read-only view of the last update's internals (s, sPID, k3hat, Nhat, ...)."""
        return self._internals

    def healthy(self) -> bool:
        """Adaptive gains inside their bounds and every internal finite, in one compiled call (the
        safety stage's common case; gains_out_of_bounds and internals_finite say which)."""
        cols, lo, hi = self._bounds
        return bool(law_healthy(self._st, cols, lo, hi, self._out))

    def internals_finite(self) -> bool:
        """Is every internal (and the torque) finite? Columns of one array: one sum tests them all."""
        return bool(all_finite(self._out))

    def gains_out_of_bounds(self) -> list[str]:
        """Names of adaptive gains outside their configured bounds (the safety stage faults on these)."""
        cols, lo, hi = self._bounds
        if first_out_of_bounds(self._st, cols, lo, hi) < 0:
            return []
        st = self._st
        return [name for g, name in enumerate(self.gain_bounds)
                if ((st[:, cols[g]] < lo[g]) | (st[:, cols[g]] > hi[g])).any()]

    @property
    def kernel_state(self) -> np.ndarray:
        """The kernel's state rows (rows, len(S))."""
        return self._st

    # ------------------------------------------------------------- the row arrays
    def param(self, name: str) -> Any:
        """The value of parameter column `name` (a law maps a configuration choice to a number here)."""
        return self.p[name]

    def _alloc(self, shape: tuple[int, ...]) -> None:
        rows = math.prod(shape)
        tde = self.tde
        dt, dq = (0, 0) if tde is None else (tde.dt, tde.dq)
        P, S = self.P, self.S

        def rows_of(v: Any) -> np.ndarray:
            return np.broadcast_to(np.asarray(v, dtype=float), shape).reshape(-1)

        p = np.zeros((rows, len(P)))
        if tde is not None:
            tde.write_params(p, rows_of)
        p[:, TP.dt], p[:, TP.dq], p[:, TP.decay] = dt, dq, self._offset_decay
        for name in P._fields[len(TDE_PARAMS):]:
            p[:, getattr(P, name)] = rows_of(self.param(name))
        self._p = np.ascontiguousarray(p)
        self._st = np.zeros((rows, len(S) + dt + dq))
        self._inp = np.zeros((rows, len(IN)))
        self._out = np.zeros((rows, len(self.O)))
        self._shape = tuple(shape)
        self._tau = self._out[:, 0].reshape(shape)          # the torque column, in the law's shape (a view)
        self._flat = len(shape) == 1
        self._holds = (np.zeros(rows, dtype=np.bool_), np.ones(rows, dtype=np.bool_))   # hold=False / True
        self._in_views = [self._inp[:, c].reshape(shape) for c in range(len(IN))]
        self._internals = MappingProxyType({name: self._out[:, 1 + i].reshape(shape)
                                            for i, name in enumerate(self.internal_names)})
        # the adaptive gains' columns and bounds, with a tolerance of 1e-9
        lo, hi = np.full((len(self.gain_bounds), rows), -np.inf), np.full((len(self.gain_bounds), rows), np.inf)
        for g, (pl, ph) in enumerate(self.gain_bounds.values()):
            if pl is not None:
                lo[g] = rows_of(self.param(pl)) - 1e-9
            if ph is not None:
                hi[g] = rows_of(self.param(ph)) + 1e-9
        self._bounds = (np.array([getattr(S, name) for name in self.gain_bounds], dtype=np.int64), lo, hi)

    # ------------------------------------------------------------- for subclasses
    def _init(self, shape: tuple[int, ...]) -> None:
        """The law's state at a (re)start: zero, unless a law starts a gain elsewhere."""

    def _absorb(self, dtau: np.ndarray) -> None:
        self._st[:, TS.offset] = np.asarray(dtau, dtype=float).reshape(-1)
