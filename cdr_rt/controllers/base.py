"""The controller interface: construct from validated gains, reset bumplessly, update.

Pure math on arrays shaped (..., n_joints): a leading batch axis in the gains or the
measurements runs many parameter sets at once through the same code. No I/O, no
clock: the control period is a constructor argument.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any, ClassVar

import numpy as np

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


def sig(x: np.ndarray, a: np.ndarray | float) -> np.ndarray:
    """sig(x)^a = |x|^a sgn(x) (the paper's notation)."""
    return np.abs(x) ** a * np.sign(x)


def limit_direction(tau_cmd: np.ndarray, tau_applied: np.ndarray, band: np.ndarray | float) -> np.ndarray:
    """+1 / -1 where the last period's command exceeded the torque that was applied (a limit of the
    safety stage or the actuator bound it) by more than `band`, in the excess's direction; else 0.

    The anti-windup signal of back-calculation (Astrom & Hagglund, Advanced PID Control, ISA 2006,
    sec. 3.5): the difference between the law's output and the actuator's, here from the applied
    torque the loop hands back (Measurement.tau_last), so the law needs to know no limit.
    """
    x = tau_cmd - tau_applied
    return np.where(np.abs(x) > band, np.sign(x), 0.0)


def integrate(state: np.ndarray, inc: np.ndarray, direction: np.ndarray | float) -> np.ndarray:
    """Conditional integration (Astrom & Hagglund 2006, sec. 3.5; Astrom & Rundqwist, "Integrator
    windup and how to avoid it", ACC 1989): state + inc, except where the output was limited and the
    increment (whose torque has the increment's sign) would push it further into the limit."""
    return np.where(inc * direction > 0, state, state + inc)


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


class Controller:
    """Base class. Subclasses set `name`, `Gains`, `_state_names` and implement `_init`, `_update`."""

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
    _state_names: ClassVar[tuple[str, ...]] = ()
    # keeps its last output in the state `tau_cmd`, to see from the applied torque whether a limit
    # bound it (the anti-windup of its integrals and adaptive gain: limit_direction)
    tracks_command: ClassVar[bool] = False

    def __init_subclass__(cls, **kw) -> None:
        super().__init_subclass__(**kw)
        if cls.uses_tde and cls.tde_estimate is None:
            cls.tde_estimate = "nhat"
        if not cls.label:
            cls.label = cls.name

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
        self._offset: np.ndarray | float = 0.0
        self._internals: dict[str, np.ndarray] = {}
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
        self._offset = 0.0
        self._init(shape)
        if self.tracks_command:
            self.tau_cmd = np.array(np.broadcast_to(tau0, shape), dtype=float)
        if self.tde is not None:
            self.tde.reset(np.broadcast_to(tau0, shape), np.broadcast_to(meas.qdd, shape))
        self._ready = True
        if cold:
            return
        snapshot = self._snapshot()
        trial = Measurement(meas.q, meas.qd, meas.qdd, np.broadcast_to(tau0, shape), meas.hold)
        tau_dry = self.update(trial, ref)
        self._restore(snapshot)
        self._absorb(np.broadcast_to(tau0, shape) - tau_dry)

    def update(self, meas: Measurement, ref: Reference) -> np.ndarray:
        """One control period: returns the torque to apply over the next period."""
        if not self._ready:
            raise RuntimeError(f"{self.name}: update() before reset()")
        tau = self._update(meas, ref)
        if not isinstance(self._offset, float) or self._offset != 0.0:
            tau = tau + self._offset
            self._offset = self._offset * self._offset_decay
        if self.tracks_command:
            self.tau_cmd = np.array(tau, dtype=float)
        return tau

    @property
    def internals(self) -> Mapping[str, np.ndarray]:
        """Read-only view of the last update's internals (s, sPID, k3hat, Nhat, ...)."""
        return MappingProxyType(self._internals)

    def internals_finite(self) -> bool:
        """Is every internal finite? (NaN and inf survive a sum: one test for all.)"""
        total = 0.0
        for v in self._internals.values():
            total += float(np.sum(v))
        return math.isfinite(total)

    def gains_out_of_bounds(self) -> list[str]:
        """Names of adaptive gains outside their configured bounds (the safety stage faults on these)."""
        bad = []
        for name, (lo, hi) in self.gain_bounds.items():
            g = getattr(self, name)
            tol = 1e-9
            if lo is not None and (g < self.p[lo] - tol).any():
                bad.append(name)
            elif hi is not None and (g > self.p[hi] + tol).any():
                bad.append(name)
        return bad

    # ------------------------------------------------------------- for subclasses
    def _init(self, shape: tuple[int, ...]) -> None:
        for n in self._state_names:
            setattr(self, n, np.zeros(shape))

    def _update(self, meas: Measurement, ref: Reference) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def _absorb(self, dtau: np.ndarray) -> None:
        self._offset = np.array(dtau, dtype=float)

    def _snapshot(self) -> dict:
        st: dict[str, Any] = {n: np.array(getattr(self, n), copy=True) for n in self._state_names}
        st["_offset"] = np.array(self._offset, copy=True) if isinstance(self._offset, np.ndarray) else self._offset
        st["_internals"] = dict(self._internals)
        if self.tde is not None:
            st["_tde"] = self.tde.state()
        return st

    def _restore(self, st: dict) -> None:
        for n in self._state_names:
            setattr(self, n, st[n])
        self._offset = st["_offset"]
        self._internals = st["_internals"]
        if self.tde is not None:
            self.tde.restore(st["_tde"])
