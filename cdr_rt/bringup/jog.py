"""`cdr-rt jog`: move one joint a few degrees and back, and check its direction and gear ratio.

One joint is enabled, with a low torque limit and tight tracking-error and velocity limits,
under a position hold (`pid` or `tde_pd` from the registry); its reference goes out by the
jog's amplitude and back on a raised cosine, twice. The others stay disabled.

What the motion can and cannot tell. The robot file's `direction` and `gear_ratio` convert both
the position and the torque (drivers.base.Units), so in the loop's own frame a wrong value
cancels: the loop still sees positive torque give positive acceleration and a stable hold. What
does not cancel is physics in the joint's true frame:

- "positive torque gives positive motion": the fitted inertia's sign. Negative means the drive's
  torque and position polarities disagree (a drive setting or wiring; no robot-file value can
  fix it); the hold then runs away and the safety stage stops it.
- direction and gear ratio: with s = the true sign over the file's and r = true gear / file gear,
  the loop sees positions s r times and torques s / r times the true ones, so the torque that
  holds the pose is s g(q) / r and the inertia J / r^2. Against the robot file's model
  (cdr_rt.bringup.model: gravity g(q) and inertia J(q) at the pose) the sign of the fitted
  holding torque gives s and the fitted inertia gives r = sqrt(J_model / J_fit) (the holding
  torque's size gives r too, but the model's gravity is evaluated where the loop believes the
  joints are, which a wrong ratio or sign on any joint shifts: it is reported as a cross-check).
  A sign or ratio mismatch is reported with the fix. A joint whose model gravity is too small to
  measure (a horizontal joint) gets no direction verdict: that is left to the user's eyes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cdr_rt.bringup import model
from cdr_rt.bringup.fit import JointFit, fit_joint, window_samples
from cdr_rt.bringup.rig import BringupRefused, MotionLog, Rig, model_plant
from cdr_rt.controllers import Reference

SETTLE = 0.5                 # [s] held before and after the moves
GRAVITY_SNR = 3.0            # model gravity this many standard errors of the fitted offset: a usable test


class CosineJog:
    """Hold q0; from `start` on, joint i goes out by `amplitude` and back on a raised cosine of
    `period`, `repeats` times, then holds again (a reference source of the loop)."""

    def __init__(self, q0: np.ndarray, joint: int, amplitude: float, period: float, repeats: int, start: float):
        self.q0 = np.array(q0, dtype=float)
        self.i, self.a, self.p, self.repeats, self.start = joint, amplitude, period, repeats, start

    def reset(self) -> None:
        pass

    def sample(self, t: float) -> Reference:
        q, dq, ddq = self.q0.copy(), np.zeros_like(self.q0), np.zeros_like(self.q0)
        tt = t - self.start
        if 0.0 <= tt <= self.p * self.repeats:
            w = 2 * math.pi / self.p
            q[self.i] += 0.5 * self.a * (1 - math.cos(w * tt))
            dq[self.i] = 0.5 * self.a * w * math.sin(w * tt)
            ddq[self.i] = 0.5 * self.a * w * w * math.cos(w * tt)
        return Reference(q, dq, ddq)


def counts_per_degree(rig: Rig, i: int) -> tuple[float | None, str]:
    """Position steps per joint degree as the robot file configures them, and what the step is."""
    d = rig.drivers[i]
    res = d.position_resolution()
    if res > 0:
        return math.radians(1.0) / res, d.position_step_name
    return None, "float turns (no counts over CAN)"


@dataclass
class JogResult:
    joint: str
    amplitude_deg: float
    moved_deg: float                 # largest excursion measured
    fault: str | None
    fit: JointFit | None
    model_inertia: float
    model_gravity: float
    direction: int
    gear_ratio: float
    counts_per_deg: float | None
    counts_unit: str
    torque_limit: float = math.inf           # the jog's torque limit [N m]
    max_torque: float = 0.0                  # the largest torque sent [N m]
    positive_motion: bool | None = None      # positive torque gives positive acceleration
    sign: int | None = None                  # measured true/file sign (None: not measurable)
    ratio_gravity: float | None = None       # true/file gear ratio from the holding torque
    ratio_inertia: float | None = None       # ... from the inertia
    ratio: float | None = None
    fixes: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.fault is None and self.positive_motion is True and not self.fixes

    def text(self) -> str:
        lines = [f"joint {self.joint}: jog {self.amplitude_deg:+g} deg and back: moved {self.moved_deg:.3f} deg "
                 f"(torque up to {self.max_torque:.2f} N m, limit {self.torque_limit:g}): "
                 f"{'OK' if self.ok else 'NOT OK'}"]
        if self.fault:
            lines.append(f"  stopped by the safety stage: {self.fault}")
        if self.fit is not None:
            f = self.fit
            lines.append(f"  fit: inertia {f.inertia:.4g} kg m^2 (model {self.model_inertia:.4g}), holding torque "
                         f"{f.offset:.3f} N m (model gravity {self.model_gravity:.3f}), friction {f.coulomb:.3f} N m, "
                         f"R^2 {f.r2:.3f}, torque lag {f.lag:g} periods, smoothed over {f.window} samples "
                         f"(-3 dB at {f.bandwidth_hz:.3g} Hz)")
        pm = {True: "yes", False: "NO: the drive's torque and position polarities disagree", None: "not measured"}
        lines.append(f"  positive torque gives positive motion: {pm[self.positive_motion]}")
        if self.sign is None or self.fit is None:
            lines.append("  direction: not measured (no usable gravity at this pose): watch the joint move in its "
                         "positive direction")
        else:
            lines.append(f"  direction: {'as configured' if self.sign > 0 else 'REVERSED'} (holding torque / model "
                         f"gravity = {self.fit.offset / self.model_gravity:+.3f})")
        ratios = [f"{name} {v:.3f}" for name, v in (("gravity", self.ratio_gravity), ("inertia", self.ratio_inertia))
                  if v is not None]
        if self.ratio is not None:
            lines.append(f"  gear ratio: true / configured = {self.ratio:.3f} ({', '.join(ratios)})")
        if self.counts_per_deg is not None:
            seen = "" if self.ratio is None else f", seen {self.counts_per_deg * self.ratio:.1f}"
            lines.append(f"  {self.counts_unit} per joint degree: configured {self.counts_per_deg:.1f} "
                         f"(gear ratio {self.gear_ratio:g}){seen}")
        lines += [f"  fix: {x}" for x in self.fixes] + [f"  note: {x}" for x in self.notes]
        return "\n".join(lines)

    def as_dict(self) -> dict[str, Any]:
        d = {k: v for k, v in self.__dict__.items() if k != "fit"}
        d["fit"] = None if self.fit is None else self.fit.as_dict()
        d["ok"] = self.ok
        return d


def evaluate(rig: Rig, i: int, log: MotionLog, amplitude: float, tolerance: float,
             torque_limit: float = math.inf) -> JogResult:
    """The direction / ratio verdict from one jog's record."""
    cfg = rig.run.robot.joints[i].driver
    plant = model_plant(rig.run)
    n = rig.run.n_joints
    q0 = log.q0
    cpd, unit = counts_per_degree(rig, i)
    j_model = float(model.effective_inertia(plant, n, q0)[i])
    g_model = float(model.gravity(plant, n, q0)[i])
    moved = float(np.nanmax(np.abs(log.q[:, i] - q0[i]))) if len(log.q) else 0.0
    res = JogResult(rig.names[i], math.degrees(amplitude), math.degrees(moved),
                    None if log.fault is None else str(log.fault), None, j_model, g_model, cfg.direction,
                    cfg.gear_ratio, cpd, unit, torque_limit,
                    float(np.nanmax(np.abs(log.tau[:, i]))) if len(log.tau) else 0.0)
    # a jog the safety stage cut short (a runaway) leaves a short record: fit it with a shorter window
    window = min(window_samples(log.period), max(7, (len(log.q) // 4) | 1))
    q, tau, valid = log.series(i)
    try:
        fit = fit_joint(q, tau, log.period, q0[i], valid=valid, window=window,
                        friction_scale=plant.friction.velocity_scale, still=0.0, drift=0)
    except ValueError as exc:
        res.notes.append(f"no fit: {exc}")
        return res
    res.fit = fit
    res.positive_motion = fit.inertia > 0
    if res.fault and not res.positive_motion:
        res.notes.append("the hold ran away (positive feedback) until the safety stage stopped it")
    if not res.positive_motion:
        res.fixes.append("the drive turns the joint against the torque it is told (torque and position polarity "
                         "disagree in the drive or its wiring): fix the drive's configuration, not the robot file")
        return res
    res.ratio_inertia = res.ratio = math.sqrt(j_model / fit.inertia)
    if abs(g_model) > GRAVITY_SNR * max(fit.se("offset"), 1e-6) and abs(g_model) > 0.5 * abs(fit.coulomb):
        k = fit.offset / g_model
        res.sign = 1 if k > 0 else -1
        res.ratio_gravity = 1.0 / abs(k)
        if abs(res.ratio_gravity / res.ratio_inertia - 1) > tolerance:
            res.notes.append(f"the holding torque says {res.ratio_gravity:.3f}x, the inertia {res.ratio_inertia:.3f}x "
                             f"(the model's gravity is evaluated where the loop believes the joints are: a wrong "
                             f"ratio or direction on another joint, or the model's masses, shift it); the ratio is "
                             f"taken from the inertia")
    else:
        res.notes.append(f"the model's gravity at this pose ({g_model:.3f} N m) is too small to tell the direction")
    if res.sign is not None and res.sign < 0:
        res.fixes.append(f"driver.direction of joint {res.joint}: {cfg.direction} -> {-cfg.direction} (the joint "
                         f"moves against its positive direction: the holding torque has the opposite sign of the "
                         f"model's gravity)")
    if res.ratio is not None and abs(res.ratio - 1) > tolerance:
        new = cfg.gear_ratio * res.ratio
        seen = f" ({unit} per joint degree: configured {cpd:.1f}, seen {cpd * res.ratio:.1f})" if cpd else ""
        res.fixes.append(f"driver.gear_ratio of joint {res.joint}: {cfg.gear_ratio:g} -> {new:.4g} (measured "
                         f"{res.ratio:.3f}x the configured){seen}")
    return res


def jog(rig: Rig, joint: str, amplitude_deg: float = 5.0, period: float = 0.5, repeats: int = 3,
        torque_limit: float | None = None, hold: str = "pid", tolerance: float = 0.25) -> JogResult:
    """Jog one joint (after the probe) and judge its direction and gear ratio."""
    i = rig.index(joint)
    if amplitude_deg == 0 or abs(amplitude_deg) > 30:
        raise BringupRefused(f"amplitude {amplitude_deg:g} deg: a jog is a few degrees (0 < |amplitude| <= 30)")
    rig.require()
    lim = rig.run.robot.joints[i].limits
    tau = 0.2 * lim.torque if torque_limit is None else torque_limit
    limits = {i: {"torque": tau, "tracking_error_deg": abs(amplitude_deg) + 3.0,
                  "velocity_deg_s": max(60.0, 4 * math.pi * abs(amplitude_deg) / period)}}   # 4x the jog's peak
    a = math.radians(amplitude_deg)
    log = rig.move([i], lambda q0: CosineJog(q0, i, a, period, repeats, SETTLE), SETTLE * 2 + period * repeats,
                   rig.hold_controller(hold), limits)
    return evaluate(rig, i, log, a, tolerance, min(tau, lim.torque))


__all__ = ["CosineJog", "JogResult", "counts_per_degree", "evaluate", "jog"]
