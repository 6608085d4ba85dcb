"""Reference trajectories with analytic qd, dqd, ddqd, and a smoothing prefilter.

A real robot never gets a raw step: the triangle and square waves of cases 2-3 can go
through a critically damped third-order prefilter that yields smooth qd, dqd, ddqd.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from cdr_rt.controllers.base import Reference
from cdr_rt.estimation import compiled
from cdr_rt.schema import Vec, nonneg, positive, spec


@dataclass(frozen=True)
class PrefilterConfig:
    type: Literal["none", "crit3"] = spec("none", doc="crit3 = critically damped 3rd order w^3/(s+w)^3")
    bandwidth_hz: float = spec(2.0, positive(), doc="w / 2 pi of the triple pole")


@dataclass(frozen=True)
class ReferenceConfig:
    type: Literal["smooth", "triangle", "square", "sine", "hold", "step", "hold_measured"] = spec(
        "smooth", doc="smooth: offset + A(1 - cos(2 pi t / P)) (case 1); hold: the offset; hold_measured: the pose "
                      "the robot stands at when the loop starts, and after each reset (a run without a case)")
    amplitude_deg: Vec = spec(20.0, doc="amplitude A per joint [deg]")
    offset_deg: Vec = spec(0.0, doc="offset per joint [deg]")
    period: Vec = spec(4.0, positive(), doc="period P per joint [s]")
    phase_deg: Vec = spec(0.0, doc="phase per joint [deg of the period]")
    step_time: float = spec(0.0, nonneg(), doc="time of the step for type 'step' [s]")
    prefilter: PrefilterConfig = spec(PrefilterConfig(), doc="smoothing for non-smooth references")


def _expm(a: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring with a Taylor series (small matrices)."""
    norm = np.abs(a).sum(axis=1).max()
    k = max(0, int(math.ceil(math.log2(norm))) + 1) if norm > 0.5 else 0
    a = a / (2**k)
    out = np.eye(a.shape[0])
    term = np.eye(a.shape[0])
    for i in range(1, 18):
        term = term @ a / i
        out = out + term
    for _ in range(k):
        out = out @ out
    return out


class Trajectory:
    """Reference generator for n joints; `sample(t)` with t advancing one period at a time."""

    def __init__(self, cfg: ReferenceConfig, n_joints: int, period: float):
        self.cfg = cfg
        self.n = n_joints
        self.period = period

        def vec(v):
            return np.broadcast_to(np.asarray(v, dtype=float), (n_joints,)).copy()

        self.amp = np.radians(vec(cfg.amplitude_deg))
        self.off = np.radians(vec(cfg.offset_deg))
        self.P = vec(cfg.period)
        self.phase = vec(cfg.phase_deg) / 360.0 * self.P
        self.w = 2.0 * math.pi / self.P
        self._aw, self._aww = self.amp * self.w, self.amp * self.w * self.w
        self._filt = cfg.prefilter.type == "crit3" and cfg.type in ("triangle", "square", "step")
        if self._filt:
            wp = 2.0 * math.pi * cfg.prefilter.bandwidth_hz
            # x = [y, y', y''], y''' = w^3 (r - y) - 3 w^2 y' - 3 w y''; ZOH on r over one period.
            a = np.array([[0, 1, 0], [0, 0, 1], [-wp**3, -3 * wp**2, -3 * wp]], dtype=float)
            aug = np.zeros((4, 4))
            aug[:3, :3] = a
            aug[2, 3] = wp**3
            ead = _expm(aug * period)
            self._ad = ead[:3, :3]
            self._bd = ead[:3, 3]
        self._smooth = cfg.type == "smooth" and not self._filt      # case 1: sample is one compiled call
        self.reset()
        if cfg.type == "smooth":
            self.raw(0.0)      # compile (or load) it now, not in the first control cycle

    def reset(self) -> None:
        self._x: np.ndarray | None = None
        self._r_prev: np.ndarray
        self._k = 0

    def raw(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The unfiltered reference at time t: (q, dq, ddq)."""
        c = self.cfg.type
        tt = t + self.phase
        A, w = self.amp, self.w
        if c == "smooth":     # case 1, every cycle of the default run: one compiled call
            out = np.empty((3, self.n))
            _smooth(t, self.phase, w, self.off, A, self._aw, self._aww, out)
            return out[0], out[1], out[2]
        z = np.zeros(self.n)
        if c == "sine":
            return self.off + A * np.sin(w * tt), A * w * np.cos(w * tt), -A * w * w * np.sin(w * tt)
        if c == "triangle":
            # Starts at the offset rising: 0 -> +A at P/4 -> -A at 3P/4 -> 0 at P.
            ph = np.mod(tt / self.P + 0.25, 1.0)
            up = ph < 0.5
            q = np.where(up, -A + 4 * A * ph, 3 * A - 4 * A * ph)
            dq = np.where(up, 4 * A / self.P, -4 * A / self.P)
            return self.off + q, dq, z
        if c == "square":
            ph = np.mod(tt / self.P, 1.0)
            return self.off + np.where(ph < 0.5, A, -A), z, z
        if c == "step":
            return self.off + (A if t >= self.cfg.step_time else 0.0) + z, z, z
        return self.off + z, z, z.copy()  # hold

    def sample(self, t: float) -> Reference:
        if self._smooth:            # fresh arrays each sample: a reference is kept past its cycle
            out = np.empty((3, self.n))
            _smooth(t, self.phase, self.w, self.off, self.amp, self._aw, self._aww, out)
            return Reference(out[0], out[1], out[2])
        q, dq, ddq = self.raw(t)
        if not self._filt:
            return Reference(q, dq, ddq)
        if self._x is None:
            # Start at rest on the offset, so even a reference that opens with a step rises smoothly.
            self._x = np.stack([self.off.copy(), np.zeros(self.n), np.zeros(self.n)])
        else:
            self._x = self._ad @ self._x + np.outer(self._bd, self._r_prev)
        self._r_prev = q
        return Reference(self._x[0].copy(), self._x[1].copy(), self._x[2].copy())


@compiled
def _smooth(t, phase, w, off, A, aw, aww, out):
    """Case 1's reference offset + A (1 - cos w (t + phase)) and its derivatives into out's rows
    (q, dq, ddq; allocated by the caller: an array made here costs more to hand back than to fill)."""
    n = phase.shape[0]
    q, dq, ddq = out[0], out[1], out[2]
    for j in range(n):
        wt = w[j] * (t + phase[j])
        cs, sn = np.cos(wt), np.sin(wt)
        q[j] = off[j] + A[j] - A[j] * cs
        dq[j] = aw[j] * sn
        ddq[j] = aww[j] * cs
