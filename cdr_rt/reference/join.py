"""Starting from where the robot stands: a shaped transition from the measured state to the motion.

A fresh daemon, or a reset after a fault, finds the robot wherever it is (moved by hand, dropped
while disabled, stopped by an E-stop), not at the case's start pose. The reference the loop
tracks therefore begins at the measured position and velocity, and joins the run's motion over
a quintic (position, velocity and acceleration continuous at both ends) within the joints'
velocity and acceleration limits; when the robot is already within `join_tolerance` of the
motion's start, the motion starts at once, as in a lockstep study.

The motion's clock restarts at the join (its t = 0 is the end of the transition): a case is
defined from its start state (case 1 starts at rest, its acceleration at its peak), so joining
it at another phase would mean chasing a moving target from an arbitrary instant; restarting
makes every start and every reset run the same motion as the study, with a transition whose
end matches the motion's first reference exactly. Pure: no clock, no I/O (times are arguments).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from cdr_rt.controllers import Reference
from cdr_rt.reference.setpoints import Limits, quintic
from cdr_rt.rt.interfaces import ReferenceSource

H_MAX = 120.0          # the longest transition planned [s]; beyond it the start is refused
_GRID = np.linspace(0.0, 1.0, 65)


def _profile(coef: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """q, v, a of the quintic c[0..5] (per joint, in columns) at 65 points over [0, h]."""
    x = (_GRID * h)[:, None]
    c0, c1, c2, c3, c4, c5 = coef
    q = c0 + x * (c1 + x * (c2 + x * (c3 + x * (c4 + x * c5))))
    v = c1 + x * (2 * c2 + x * (3 * c3 + x * (4 * c4 + x * 5 * c5)))
    a = 2 * c2 + x * (6 * c3 + x * (12 * c4 + x * 20 * c5))
    return q, v, a


def plan_duration(q0: np.ndarray, v0: np.ndarray, q1: np.ndarray, v1: np.ndarray, a1: np.ndarray,
                  lim: Limits, h_min: float) -> float | None:
    """The shortest duration (on a 5 % grid) of the quintic from (q0, v0, 0) to (q1, v1, a1) whose
    velocity and acceleration stay within the limits and whose position stays inside the soft
    limits (or no further out than where it starts). None: no such duration up to H_MAX."""
    d = np.abs(q1 - q0)
    # the rest-to-rest quintic's peaks are 1.875 d / h and 5.774 d / h^2: nothing shorter can do
    h = max(h_min, float(np.max(1.875 * d / lim.v_max)), float(np.max(np.sqrt(5.774 * d / lim.a_max))))
    lo, hi = np.minimum(lim.q_min, q0), np.maximum(lim.q_max, q0)
    v_ok = np.maximum(lim.v_max, np.abs(v0)) * (1 + 1e-9)
    while h <= H_MAX:
        q, v, a = _profile(quintic(q0, v0, np.zeros_like(q0), q1, v1, a1, h), h)
        if (np.abs(v) <= v_ok).all() and (np.abs(a) <= lim.a_max * (1 + 1e-9)).all() \
                and (q >= lo - 1e-12).all() and (q <= hi + 1e-12).all():
            return h
        h *= 1.05
    return None


class Joined:
    """Reference source: the transition from the measured state, then `motion` on its own clock.

    `start(t, q, qd)` plans it at loop time t; `sample(t)` follows the loop's clock."""

    def __init__(self, motion: ReferenceSource, limits: Limits, period: float, tolerance: tuple[float, float],
                 name: str = "case"):
        self.motion = motion
        self.lim = limits
        self.T = period
        self.tol_q, self.tol_v = tolerance          # [rad], [rad/s]
        self.name = name
        self.t0 = self.t_join = 0.0
        self.coef: np.ndarray | None = None
        self.q_from = self.q_to = np.zeros(len(limits.q_min))
        self.joined = True

    def start(self, t: float, q: np.ndarray, qd: np.ndarray) -> dict[str, Any]:
        """Plan the transition from (q, qd) at loop time t; returns what it planned (for the event).
        Raises ValueError when no transition within the limits exists (the caller faults)."""
        q = np.asarray(q, dtype=float)
        v0 = np.where(np.isfinite(qd), np.clip(qd, -self.lim.v_max, self.lim.v_max), 0.0)
        self.motion.reset()
        first = self.motion.sample(0.0)     # the motion's reference at its t = 0
        self.motion.reset()
        q1, v1, a1 = (np.asarray(x, dtype=float) for x in (first.q, first.dq, first.ddq))
        q1 = np.clip(q1, self.lim.q_min, self.lim.q_max)
        self.t0, self.q_from, self.q_to = t, q.copy(), q1.copy()
        if (np.abs(q1 - q) <= self.tol_q).all() and (np.abs(v1 - v0) <= self.tol_v).all():
            self.coef, self.t_join, self.joined = None, t, True
            return {"transition": False, "from_deg": np.degrees(q).tolist(), "to_deg": np.degrees(q1).tolist(),
                    "duration_s": 0.0}
        h = plan_duration(q, v0, q1, v1, a1, self.lim, 10 * self.T)
        if h is None:                       # e.g. a joint moving fast toward a soft limit: brake first
            v0 = np.zeros_like(v0)
            h = plan_duration(q, v0, q1, v1, a1, self.lim, 10 * self.T)
        if h is None:
            raise ValueError(f"no transition from {np.round(np.degrees(q), 2).tolist()} deg to the {self.name}'s "
                             f"start {np.round(np.degrees(q1), 2).tolist()} deg within the limits in {H_MAX:g} s")
        # whole periods, so the motion's samples fall on the loop's grid
        h = math.ceil(h / self.T - 1e-9) * self.T
        self.coef = quintic(q, v0, np.zeros_like(q), q1, v1, a1, h)
        self.t_join, self.joined = t + h, False
        return {"transition": True, "from_deg": np.degrees(q).tolist(), "from_deg_s": np.degrees(v0).tolist(),
                "to_deg": np.degrees(q1).tolist(), "duration_s": h}

    def reset(self) -> None:
        self.motion.reset()

    def sample(self, t: float) -> Reference:
        if self.coef is not None and t < self.t_join - 0.5 * self.T:
            x = t - self.t0
            c0, c1, c2, c3, c4, c5 = self.coef
            q = c0 + x * (c1 + x * (c2 + x * (c3 + x * (c4 + x * c5))))
            v = c1 + x * (2 * c2 + x * (3 * c3 + x * (4 * c4 + x * 5 * c5)))
            a = 2 * c2 + x * (6 * c3 + x * (12 * c4 + x * 20 * c5))
            return Reference(q, v, a)
        self.joined = True
        return self.motion.sample(max(t - self.t_join, 0.0))

    @property
    def joining(self) -> bool:
        return not self.joined

    def status(self, t: float) -> dict[str, Any]:
        out: dict[str, Any] = {"source": self.name, "joining": self.joining,
                               "motion_time_s": max(t - self.t_join, 0.0)}
        if self.joining:
            out.update(transition_from_deg=np.degrees(self.q_from).tolist(),
                       transition_to_deg=np.degrees(self.q_to).tolist(), joins_in_s=self.t_join - t)
        sub = getattr(self.motion, "status", None)
        if sub is not None:
            out.update({k: v for k, v in sub().items() if k != "source"})
        return out


class HoldMeasured:
    """The run names no motion: hold the pose the robot stands at (from each start and reset)."""

    def __init__(self, n: int):
        self.q = np.zeros(n)
        self._z = np.zeros(n)

    def hold(self, q: np.ndarray) -> None:
        self.q = np.array(q, dtype=float)

    def reset(self) -> None:
        pass

    def sample(self, t: float) -> Reference:
        return Reference(self.q.copy(), self._z.copy(), self._z.copy())

    def status(self) -> dict[str, Any]:
        return {"source": "hold", "hold_deg": np.degrees(self.q).tolist()}


__all__ = ["H_MAX", "HoldMeasured", "Joined", "plan_duration"]
