"""References commanded while the robot runs: joint setpoints and trajectories of timed waypoints.

The sources are pure (no clock, no I/O): time comes from `sample(t)`, as the loop calls it once
per cycle, and a setpoint from another thread is a single reference swap the next `sample` takes.
Every reference they produce goes through one `Shaper`, so none is ever sent raw: position inside
the soft limits, |velocity| <= the rate limit, |acceleration| <= the acceleration limit
(cdr_rt.config.setpoints.SetpointConfig). The safety stage clamps it again, as every reference.

The control-socket commands `setpoint` and `trajectory` (`SetpointCommands`) parse a request,
check it against the robot, and hand the loop a source (`loop.set_reference`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cdr_rt.config.setpoints import SetpointConfig, TrajectoryConfig
from cdr_rt.controllers import Reference
from cdr_rt.rt.requests import Request
from cdr_rt.schema import ConfigError, Ctx, build, load_yaml

# ------------------------------------------------------------------ the limiter


@dataclass(frozen=True)
class Limits:
    """Per-joint bounds of a commanded reference [rad, rad/s, rad/s^2]."""

    q_min: np.ndarray
    q_max: np.ndarray
    v_max: np.ndarray
    a_max: np.ndarray
    gain: float                 # [1/s]: the linear approach near the target

    @classmethod
    def of(cls, joints: Sequence, cfg: SetpointConfig) -> Limits:
        """The robot file's soft position limits and velocity limits, and the setpoint section's."""
        lim = [j.limits for j in joints]
        margin = np.radians([x.soft_margin_deg for x in lim])
        q_min = np.radians([x.lower_deg for x in lim]) + margin
        q_max = np.radians([x.upper_deg for x in lim]) - margin
        v_max = np.minimum(np.radians(cfg.velocity_deg_s), np.radians([x.velocity_deg_s for x in lim]))
        return cls(q_min, q_max, v_max, np.radians(np.asarray(cfg.acceleration_deg_s2, dtype=float)),
                   float(cfg.approach_gain))


class Shaper:
    """A second-order limiter: the reference (q, v) chases a goal (position and velocity
    feed-forward) with bounded velocity and acceleration.

    The velocity it aims for is the goal's plus a correction toward the goal position that one can
    still stop from at the acceleration limit: `gain * e` near the goal (an exponential approach,
    no chattering about the target), `sqrt(2 a (|e| - e1/2))` beyond e1 = a / gain^2 (where the two
    meet with equal value and slope). Each step moves the velocity toward that aim by at most a dt
    and integrates exactly (constant acceleration over the step), so q, v, a are consistent: v is
    the derivative of q, a that of v.
    """

    def __init__(self, limits: Limits):
        self.lim = limits
        n = len(limits.q_min)
        self.q = np.zeros(n)
        self.v = np.zeros(n)
        self.a = np.zeros(n)

    def start(self, q: np.ndarray, v: np.ndarray) -> None:
        """Start from a reference state (bumpless: a velocity above the limit is braked, not cut)."""
        self.q = np.clip(np.asarray(q, dtype=float), self.lim.q_min, self.lim.q_max)
        self.v = np.where(np.isfinite(v), np.asarray(v, dtype=float), 0.0)
        self.a = np.zeros_like(self.q)

    def step(self, dt: float, goal_q: np.ndarray, goal_v: np.ndarray | float = 0.0) -> Reference:
        lim = self.lim
        q, v = self.q, self.v
        a_max, v_max = lim.a_max, lim.v_max
        k = min(lim.gain, 0.5 / dt)
        e = np.clip(goal_q, lim.q_min, lim.q_max) - q
        ae = np.abs(e)
        e1 = a_max / (k * k)
        reach = np.where(ae <= e1, k * ae, np.sqrt(2.0 * a_max * np.maximum(ae - 0.5 * e1, 0.0)))
        aim = np.clip(goal_v + np.sign(e) * reach, -v_max, v_max)
        # never aim faster toward a soft limit than one can stop before it
        aim = np.minimum(aim, np.sqrt(2.0 * a_max * np.maximum(lim.q_max - q, 0.0)))
        aim = np.maximum(aim, -np.sqrt(2.0 * a_max * np.maximum(q - lim.q_min, 0.0)))
        dv = np.clip(aim - v, -a_max * dt, a_max * dt)
        v_new = v + dv
        q_new = q + (v + 0.5 * dv) * dt
        out = (q_new < lim.q_min) | (q_new > lim.q_max)
        if out.any():                      # a discrete step past the bound: stop on it
            q_new = np.clip(q_new, lim.q_min, lim.q_max)
            v_new = np.where(out, 0.0, v_new)
            dv = np.where(out, -v, dv)
        self.q, self.v, self.a = q_new, v_new, dv / dt
        return Reference(q_new.copy(), v_new.copy(), self.a.copy())


class _Shaped:
    """What both sources share: the shaper, its start from the loop's present reference, the step."""

    def __init__(self, limits: Limits, period: float):
        self.limits = limits
        self.period = period
        self.shaper = Shaper(limits)
        self._t_prev: float | None = None
        self._rec = None
        self.started = False

    def start(self, rec) -> None:
        """The loop switches to this source: start from the reference it follows now (bumpless)."""
        self._rec = rec
        self.shaper.start(rec.ref.q, rec.ref.dq)
        self._t_prev = rec.t
        self.started = True

    def _dt(self, t: float) -> float:
        prev, self._t_prev = self._t_prev, t
        return t - prev if prev is not None and t > prev else self.period

    def _restart_at_rest(self) -> np.ndarray:
        """After a fault reset the robot is where it stopped: start again from the measured position
        and velocity (the cycle record holds them by then; the shaper brakes the velocity) and hold."""
        rec = self._rec
        q = np.asarray(rec.q, dtype=float).copy() if rec is not None else self.shaper.q.copy()
        v = np.asarray(rec.qd, dtype=float).copy() if rec is not None else np.zeros_like(q)
        self.shaper.start(q, v)
        self._t_prev = None
        return self.shaper.q.copy()


# ------------------------------------------------------------------ setpoints


@dataclass(frozen=True)
class Setpoint:
    """One command: targets [rad] for the joints in `mask` (the others keep theirs), and optional
    velocity [rad/s] and acceleration [rad/s^2] feed-forward."""

    q: np.ndarray
    mask: np.ndarray
    dq: np.ndarray | None = None
    ddq: np.ndarray | None = None
    seq: int = 0


class SetpointSource(_Shaped):
    """Joint targets sent while running. Between setpoints the target is held, never extrapolated;
    a setpoint's feed-forward (dq + ddq * age) is the goal velocity only while the setpoint is
    younger than `timeout_s`: a stream that stops goes to its last target and holds it there."""

    def __init__(self, limits: Limits, period: float, timeout_s: float):
        super().__init__(limits, period)
        self.timeout_s = timeout_s
        n = len(limits.q_min)
        self.target = np.zeros(n)
        self._ff_v = np.zeros(n)
        self._ff_a = np.zeros(n)
        self._t_set: float | None = None
        self._inbox: Setpoint | None = None   # the newest setpoint; written by another thread
        self._seq = 0                          # the last setpoint given (push)
        self._taken = 0                        # the last one sample() applied
        self.stale = True

    def push(self, q: np.ndarray, mask: np.ndarray | None = None, dq: np.ndarray | None = None,
             ddq: np.ndarray | None = None) -> int:
        """Queue a setpoint (any thread); the next `sample` applies it. Returns its number."""
        n = len(self.target)
        mask = np.ones(n, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        self._seq += 1
        self._inbox = Setpoint(np.asarray(q, dtype=float), mask,
                               None if dq is None else np.asarray(dq, dtype=float),
                               None if ddq is None else np.asarray(ddq, dtype=float), self._seq)
        return self._seq

    def start(self, rec) -> None:
        super().start(rec)
        self.target = self.shaper.q.copy()
        self._ff_v[:] = self._ff_a[:] = 0.0
        self._t_set = None

    def reset(self) -> None:
        """A fault reset: hold where the robot is; a setpoint sent before it is dropped."""
        self.target = self._restart_at_rest()
        self._ff_v[:] = self._ff_a[:] = 0.0
        self._t_set = None
        sp = self._inbox
        if sp is not None:
            self._taken = sp.seq

    def sample(self, t: float) -> Reference:
        sp = self._inbox
        if sp is not None and sp.seq != self._taken:
            self._taken = sp.seq
            m = sp.mask
            self.target = np.where(m, np.clip(sp.q, self.limits.q_min, self.limits.q_max), self.target)
            self._ff_v = np.where(m, sp.dq, 0.0) if sp.dq is not None else np.zeros_like(self.target)
            self._ff_a = np.where(m, sp.ddq, 0.0) if sp.ddq is not None else np.zeros_like(self.target)
            self._t_set = t
        dt = self._dt(t)
        age = math.inf if self._t_set is None else t - self._t_set
        self.stale = age > self.timeout_s
        goal_v = 0.0 if self.stale else self._ff_v + self._ff_a * age
        return self.shaper.step(dt, self.target, goal_v)

    def status(self) -> dict[str, Any]:
        return {"source": "setpoint", "target_deg": np.degrees(self.target).tolist(), "stale": self.stale,
                "setpoints": self._taken}


# ------------------------------------------------------------------ trajectories


def quintic(q0: np.ndarray, v0: np.ndarray, a0: np.ndarray, q1: np.ndarray, v1: np.ndarray, a1: np.ndarray,
            h: float) -> np.ndarray:
    """Coefficients c[0..5] (per joint, in columns) of the quintic from (q0, v0, a0) at 0 to
    (q1, v1, a1) at h: the minimum-jerk-style segment with both ends' states matched."""
    d = q1 - q0
    c3 = (20 * d - (8 * v1 + 12 * v0) * h - (3 * a0 - a1) * h * h) / (2 * h**3)
    c4 = (-30 * d + (14 * v1 + 16 * v0) * h + (3 * a0 - 2 * a1) * h * h) / (2 * h**4)
    c5 = (12 * d - 6 * (v1 + v0) * h + (a1 - a0) * h * h) / (2 * h**5)
    return np.stack([q0, v0, a0 / 2, c3, c4, c5])


def knot_velocities(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Velocities at interior waypoints for a smooth pass (Fritsch-Butland weighted harmonic mean of
    the neighbouring slopes, as PCHIP): 0 where the path turns, so no segment overshoots a turn; 0 at
    the last waypoint (it ends at rest). q is (waypoints, joints)."""
    v = np.zeros_like(q)
    if len(t) < 3:
        return v
    h = np.diff(t)[:, None]
    s = np.diff(q, axis=0) / h
    sl, sr, hl, hr = s[:-1], s[1:], h[:-1], h[1:]
    w1, w2 = 2 * hr + hl, hr + 2 * hl
    same = sl * sr > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        mean = (w1 + w2) / (w1 / sl + w2 / sr)
    v[1:-1] = np.where(same, mean, 0.0)
    return v


class QuinticPath:
    """A piecewise-quintic path through (t, q, v) knots, with zero acceleration at every knot;
    before the first knot it is at the first, after the last at the last (at rest)."""

    def __init__(self, t: np.ndarray, q: np.ndarray, v: np.ndarray, a0: np.ndarray | None = None):
        self.t, self.q = t, q
        n = q.shape[1]
        a = np.zeros_like(q)
        if a0 is not None:
            a[0] = a0
        self.coef = [quintic(q[i], v[i], a[i], q[i + 1], v[i + 1], a[i + 1], t[i + 1] - t[i])
                     for i in range(len(t) - 1)]
        self.n = n

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def at(self, tau: float) -> tuple[np.ndarray, np.ndarray]:
        t = self.t
        if tau <= t[0] or len(t) == 1:
            return self.q[0].copy(), np.zeros(self.n)
        if tau >= t[-1]:
            return self.q[-1].copy(), np.zeros(self.n)
        i = int(np.searchsorted(t, tau, side="right")) - 1
        c = self.coef[i]
        x = tau - t[i]
        q = c[0] + x * (c[1] + x * (c[2] + x * (c[3] + x * (c[4] + x * c[5]))))
        v = c[1] + x * (2 * c[2] + x * (3 * c[3] + x * (4 * c[4] + x * 5 * c[5])))
        return q, v


@dataclass(frozen=True)
class Waypoints:
    """Timed waypoints in loop units: t [s] after the start, q [rad], v [rad/s] (nan: choose)."""

    t: np.ndarray
    q: np.ndarray
    v: np.ndarray
    source: str = "<request>"

    @classmethod
    def of(cls, cfg: TrajectoryConfig, source: str = "<request>") -> Waypoints:
        t = np.array([w.t for w in cfg.waypoints], dtype=float)
        q = np.radians(np.array([w.q_deg for w in cfg.waypoints], dtype=float))
        v = np.array([np.radians(w.dq_deg_s) if w.dq_deg_s is not None else np.full(q.shape[1], np.nan)
                      for w in cfg.waypoints])
        return cls(t, q, v, source)


class TrajectorySource(_Shaped):
    """Follows waypoints from the moment the loop switches to it; the path (quintic segments) is the
    shaper's goal, with its velocity as feed-forward: a file within the limits comes out as written
    (one step behind), one beyond them is slowed to them and catches up. Holds the last waypoint."""

    def __init__(self, waypoints: Waypoints, limits: Limits, period: float):
        super().__init__(limits, period)
        self.waypoints = waypoints
        self.path: QuinticPath | None = None
        self._t0 = 0.0
        self.done = False

    def start(self, rec) -> None:
        super().start(rec)
        w = self.waypoints
        t, q, v = w.t, w.q, w.v
        a0 = None
        if t[0] > 0.0:       # from where the reference is now, at its velocity and acceleration
            t = np.concatenate([[0.0], t])
            q = np.vstack([self.shaper.q, q])
            v = np.vstack([self.shaper.v, v])
            a0 = np.where(np.isfinite(rec.ref.ddq), rec.ref.ddq, 0.0)
        chosen = knot_velocities(t, q)
        chosen[0] = np.where(np.isnan(v[0]), 0.0, v[0])
        v = np.where(np.isnan(v), chosen, v)
        v[-1] = np.where(np.isnan(w.v[-1]), 0.0, v[-1])
        self.path = QuinticPath(t, q, v, a0)
        self._t0 = rec.t

    def reset(self) -> None:
        """A fault reset ends the trajectory: hold where the robot is."""
        q = self._restart_at_rest()
        self.path = QuinticPath(np.array([0.0]), q[None, :], np.zeros((1, len(q))))
        self._t0 = 0.0
        self.done = True

    def sample(self, t: float) -> Reference:
        dt = self._dt(t)
        if self.path is None:      # sampled before the switch (never by the loop): hold
            return self.shaper.step(dt, self.shaper.q)
        tau = t - self._t0
        goal_q, goal_v = self.path.at(tau)
        self.done = tau >= self.path.duration
        return self.shaper.step(dt, goal_q, goal_v)

    def status(self) -> dict[str, Any]:
        return {"source": "trajectory", "file": self.waypoints.source, "waypoints": len(self.waypoints.t),
                "duration_s": None if self.path is None else self.path.duration, "done": self.done}


def load_trajectory(path: str | Path, n_joints: int | None = None) -> Waypoints:
    """A trajectory file (cdr_rt.config.setpoints.TrajectoryConfig); errors name file, line and key."""
    data, lines = load_yaml(path)
    return Waypoints.of(_build(data, Ctx(str(path), lines, (), "", n_joints)), str(path))


def trajectory_from_data(data: Any, n_joints: int, where: str = "<request>") -> Waypoints:
    return Waypoints.of(_build(data, Ctx(where, {}, (), "", n_joints)), where)


def _build(data: Any, ctx: Ctx) -> TrajectoryConfig:
    cfg = build(TrajectoryConfig, data, ctx)
    if not ctx.issues:
        for i, msg in cfg.out_of_order():
            ctx.child("waypoints").child(i).child("t").error(msg)
    if ctx.issues:
        raise ConfigError(ctx.issues)
    return cfg


# ------------------------------------------------------------------ control-socket commands


class SetpointCommands:
    """`setpoint` and `trajectory` on the daemon's control socket (daemon.commands):

        {"cmd": "setpoint", "q_deg": {"shoulder": 30} | [30, -20], "dq_deg_s": ..., "ddq_deg_s2": ...}
        {"cmd": "trajectory", "file": "/abs/path.yaml"}   or   {"cmd": "trajectory", "waypoints": [...]}

    Joints are named as in the robot file (or by index); positions in degrees. A target outside
    the soft limits is clamped to them and the reply says so."""

    def __init__(self, run):
        self.run = run
        self.names = [j.name for j in run.robot.joints]
        self.limits = Limits.of(run.robot.joints, run.setpoints)
        self.setpoints: SetpointSource | None = None

    def install(self, daemon) -> None:
        daemon.commands["setpoint"] = self.setpoint
        daemon.commands["trajectory"] = self.trajectory

    # -------------------------------------------------------------- parsing
    def _vector(self, value: Any, key: str, unit: float) -> tuple[np.ndarray, np.ndarray]:
        n = len(self.names)
        out, mask = np.zeros(n), np.zeros(n, dtype=bool)
        if isinstance(value, list):
            if len(value) != n:
                raise ValueError(f"{key}: expected one value per joint ({n}: {', '.join(self.names)}), "
                                 f"got {len(value)}")
            items = list(enumerate(value))
        elif isinstance(value, dict):
            items = []
            for name, v in value.items():
                items.append((self._joint(name, key), v))
        else:
            raise ValueError(f'{key}: expected {{"joint": value, ...}} or a list of one value per joint, '
                             f"got {value!r}")
        for i, v in items:
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise ValueError(f"{key}.{self.names[i]}: expected a finite number, got {v!r}")
            out[i], mask[i] = float(v) * unit, True
        return out, mask

    def _joint(self, name: Any, key: str) -> int:
        if isinstance(name, str) and name in self.names:
            return self.names.index(name)
        if isinstance(name, str) and name.isdigit() and int(name) < len(self.names):
            return int(name)
        raise ValueError(f"{key}: unknown joint {name!r}; the robot's joints: {', '.join(self.names)}")

    def _refuse_if_faulted(self, loop) -> str | None:
        f = loop.safety.fault
        if f is not None:
            return f"the robot is faulted ({f.cause}); `cdr-rt reset-fault` first"
        if loop.state.value != "running":
            return f"the loop is {loop.state.value}, not running"
        return None

    # -------------------------------------------------------------- commands
    def setpoint(self, daemon, req: dict) -> dict:
        loop = daemon.loop
        if "q_deg" not in req:
            return {"ok": False, "error": 'setpoint needs "q_deg": {"joint": degrees, ...}'}
        try:
            q, mask = self._vector(req["q_deg"], "q_deg", math.pi / 180)
            dq = ddq = None
            if req.get("dq_deg_s") is not None:
                dq, m = self._vector(req["dq_deg_s"], "dq_deg_s", math.pi / 180)
                if (m & ~mask).any():
                    raise ValueError("dq_deg_s: names a joint that q_deg does not")
            if req.get("ddq_deg_s2") is not None:
                ddq, m = self._vector(req["ddq_deg_s2"], "ddq_deg_s2", math.pi / 180)
                if (m & ~mask).any():
                    raise ValueError("ddq_deg_s2: names a joint that q_deg does not")
        except ValueError as exc:
            return {"ok": False, "error": str(exc)}
        why = self._refuse_if_faulted(loop)
        if why:
            return {"ok": False, "error": why}
        lim = self.limits
        clamped = [self.names[i] for i in range(len(q)) if mask[i] and not lim.q_min[i] <= q[i] <= lim.q_max[i]]
        src = self.setpoints
        what = "setpoint " + ", ".join(f"{self.names[i]}={math.degrees(q[i]):.3f}" for i in range(len(q)) if mask[i])
        if src is None or loop.reference.traj is not src:
            src = SetpointSource(lim, loop.T, self.run.setpoints.timeout_s)
            src.push(q, mask, dq, ddq)
            # joints not named keep the present reference: the source starts its target there
            done = daemon.answer(loop.set_reference(src, what=f"follow setpoints: {what}"), 2.0)
            if not done.applied:
                return done.answer()
            self.setpoints = src
        else:   # into the source the loop follows, in the control thread at the next cycle boundary
            done = daemon.answer(loop.submit(Request("setpoint", lambda rec: {"setpoint": src.push(q, mask, dq, ddq)},
                                                    what)), 2.0)
            if not done.applied:
                return done.answer()
        target = {self.names[i]: math.degrees(float(np.clip(q[i], lim.q_min[i], lim.q_max[i])))
                  for i in range(len(q)) if mask[i]}
        return {"ok": True, "applied": True, "cycle": done.cycle, "target_deg": target, "clamped": clamped,
                "joints": self.names, "limits": self._limits_reply()}

    def trajectory(self, daemon, req: dict) -> dict:
        loop = daemon.loop
        try:
            if isinstance(req.get("file"), str) and req["file"]:
                w = load_trajectory(req["file"], len(self.names))
            elif "waypoints" in req:
                w = trajectory_from_data({"waypoints": req["waypoints"]}, len(self.names))
            else:
                return {"ok": False, "error": 'trajectory needs {"file": "path.yaml"} or {"waypoints": [...]}'}
        except ConfigError as exc:
            return {"ok": False, "error": "; ".join(str(i) for i in exc.issues)}
        why = self._refuse_if_faulted(loop)
        if why:
            return {"ok": False, "error": why}
        src = TrajectorySource(w, self.limits, loop.T)
        done = daemon.answer(loop.set_reference(src, what=f"follow the trajectory {w.source}"), 2.0)
        if not done.applied:
            return done.answer()
        self.setpoints = None
        assert src.path is not None              # the loop started it at the switch
        return {"ok": True, "applied": True, "cycle": done.cycle, "file": w.source, "waypoints": len(w.t),
                "duration_s": src.path.duration, "limits": self._limits_reply()}

    def _limits_reply(self) -> dict:
        lim = self.limits
        return {"velocity_deg_s": np.degrees(lim.v_max).tolist(), "acceleration_deg_s2": np.degrees(lim.a_max).tolist()}


__all__ = ["Limits", "Shaper", "Setpoint", "SetpointSource", "TrajectorySource", "Waypoints", "load_trajectory",
           "SetpointCommands", "QuinticPath", "quintic", "knot_velocities"]
