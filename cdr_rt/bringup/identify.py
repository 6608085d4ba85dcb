"""`cdr-rt identify`: a bounded excitation per joint, a least-squares fit, and an Mbar with a margin.

Per joint, with the others disabled and braked: a position hold (`pid` by default) keeps the
joint at the pose it is at, and a low-amplitude linear chirp of torque over a band is added to
the hold's output (faded in and out over 0.1 s), under the safety stage with the robot file's
torque limit and a tracking-error limit of `max_deviation` degrees: a joint that moves further
stops the excitation and the drives go to their safe state. The recorded positions and the
torque actually sent give, by least squares (cdr_rt.bringup.fit), the effective inertia J and
viscous damping B seen at the joint, with Coulomb friction, gravity's slope and the holding
torque as the nuisance terms.

Which inertia that is: with the other joints held and the band below the cable's resonance, the
motor and its link move together and J = I_motor + M_ii(q) at the pose (cdr_rt.bringup.model
derives it and the small correction -I M w^2 / KP the finite cable stiffness makes). The band's
top is therefore `model.BAND_FRACTION` (1/5) of the robot file's cable resonance at the pose,
and at most 10 Hz; its bottom, 2 Hz, keeps the inertial torque a good part of the total against
the hold's stiffness and friction.

From the fit to an Mbar. The TDE stability limit depends on the whole pipeline (cdr_rt.study.margin):
the robot file's plant is corrected to the identified values (the motor-side inertia I_i takes
the difference J - M_ii of the link model, the motor damping takes B - Fv: the reflected rotor
and gearbox inertia is the part of a new robot's model least known, the links' masses and
lengths come from its drawings), `margin()` bisects the largest stable Mbar per joint on that
model in batched lockstep runs of case 1 through the loop's own delays and filters, and the
recommended Mbar is `RECOMMEND` = 0.9 x `WARN_FRACTION` = 45 % of it: more than a factor 2
below the limit, the margin under which the wall-clock timing of a shared machine did not lose
the robot (cdr_rt.study.margin), and 10 % clear of the margin tool's own warning, so that re-measuring
the margin of the written file (the bisection resolves the limit to about 2 %) does not warn. The
controller file written is the run's controller with that Mbar.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from cdr_rt.bringup import model
from cdr_rt.bringup.fit import JointFit, fit_joint
from cdr_rt.bringup.rig import HOLD_CASE, BringupRefused, PoseReference, Rig, model_plant
from cdr_rt.config import ControllerConfig, RunConfig, load_run, load_section, run_to_plain, to_plain, write_controller
from cdr_rt.service import paths
from cdr_rt.study.margin import WARN_FRACTION, MarginReport, margin

SETTLE = 0.5                 # [s] held before the excitation
TAIL = 0.2                   # [s] held after it
FADE = 0.1                   # [s] raised-cosine fade in and out
BAND_LOW_HZ = 2.0
BAND_HIGH_HZ = 10.0
RECOMMEND = 0.9 * WARN_FRACTION      # of the largest stable Mbar: clear of the margin tool's warning


def chirp(duration: float, band: tuple[float, float], amplitude: float, period: float, fade: float = FADE
          ) -> np.ndarray:
    """A linear chirp from band[0] to band[1] Hz over `duration`, amplitude faded in and out."""
    t = np.arange(int(round(duration / period))) * period
    f0, f1 = band
    phase = 2 * math.pi * (f0 * t + 0.5 * (f1 - f0) / duration * t * t)
    w = np.ones_like(t)
    if fade > 0:
        ramp = t < fade
        w[ramp] = 0.5 * (1 - np.cos(math.pi * t[ramp] / fade))
        end = t > duration - fade
        w[end] = 0.5 * (1 - np.cos(math.pi * (duration - t[end]) / fade))
    return amplitude * w * np.sin(phase)


@dataclass
class JointIdentification:
    joint: str
    pose_deg: list[float]                  # every joint's angle at the excitation
    band_hz: tuple[float, float]
    amplitude: float
    duration: float
    fit: JointFit | None
    model_inertia: float                   # the robot file's I + M_ii at the pose
    model_damping: float                   # its Dm + Fv
    link_inertia: float                    # its M_ii
    cable_hz: float                        # its cable resonance at the pose
    fault: str | None = None
    moved_deg: float = 0.0

    def text(self) -> str:
        head = (f"joint {self.joint}: chirp {self.band_hz[0]:.3g}-{self.band_hz[1]:.3g} Hz, {self.amplitude:g} N m, "
                f"{self.duration:g} s at pose {', '.join(f'{p:.2f}' for p in self.pose_deg)} deg; moved up to "
                f"{self.moved_deg:.3f} deg")
        if self.fault:
            return head + f"\n  ABORTED by the safety stage: {self.fault}"
        f = self.fit
        assert f is not None
        return "\n".join([
            head,
            f"  effective inertia J = {f.inertia:.4g} +- {f.se('inertia'):.2g} kg m^2   (robot file: I + M_ii = "
            f"{self.model_inertia:.4g}; {100 * (f.inertia / self.model_inertia - 1):+.1f} %)",
            f"  viscous damping   B = {f.damping:.4g} +- {f.se('damping'):.2g} N m s/rad (robot file: Dm + Fv = "
            f"{self.model_damping:.4g})",
            f"  Coulomb friction  {f.coulomb:.3g} N m, holding torque {f.offset:.3g} N m, gravity slope "
            f"{f.stiffness:.3g} N m/rad",
            f"  fit: R^2 {f.r2:.4f} over {f.samples} samples, torque acting {f.lag:g} periods after it is sent; band "
            f"top {self.band_hz[1]:.3g} Hz vs the model's cable resonance {self.cable_hz:.1f} Hz; both sides "
            f"smoothed over {f.window} samples (-3 dB at {f.bandwidth_hz:.3g} Hz)"])

    def as_dict(self) -> dict[str, Any]:
        d = {k: v for k, v in self.__dict__.items() if k != "fit"}
        d["fit"] = None if self.fit is None else self.fit.as_dict()
        return d


@dataclass
class Identification:
    joints: list[JointIdentification]
    model_run: RunConfig | None = None             # the robot file's plant corrected to the fit
    margin: MarginReport | None = None
    recommended: list[float] | None = None
    controller_file: Path | None = None
    model_file: Path | None = None                  # a run file: the identified model with the recommended Mbar
    notes: list[str] = field(default_factory=list)

    @property
    def aborted(self) -> bool:
        return any(j.fault for j in self.joints)

    def text(self) -> str:
        lines = [j.text() for j in self.joints]
        if self.model_run is not None:
            m = model_plant(self.model_run).motor
            lines.append(f"identified model: motor inertia [{', '.join(f'{v:.4g}' for v in m.inertia)}] kg m^2, motor "
                         f"damping [{', '.join(f'{v:.4g}' for v in m.damping)}] N m s/rad (the rest is the robot "
                         f"file's)")
        if self.margin is not None and self.recommended is not None:
            lines.append(f"TDE stability margin on the identified model ({self.margin.criterion}; "
                         f"{self.margin.runs} batched lockstep runs):")
            lines.append(self.margin.table())
            for jm, rec in zip(self.margin.joints, self.recommended, strict=True):
                fu = "none found" if jm.first_unstable is None else f"{jm.first_unstable:.4g}"
                lines.append(f"recommended Mbar {jm.joint}: {rec:.4g} = {100 * RECOMMEND:.0f} % of the largest "
                             f"stable {jm.mbar_max:.4g} (first unstable {fu}): a factor {1 / RECOMMEND:.2g} margin, "
                             f"below the margin tool's warning at {100 * WARN_FRACTION:.0f} %")
        if self.controller_file is not None:
            lines.append(f"controller written: {self.controller_file}")
        if self.model_file is not None:
            lines.append(f"identified model written: {self.model_file} (a run file for `cdr-rt margin` and "
                         f"`cdr-rt tune`)")
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)

    def as_dict(self) -> dict[str, Any]:
        return {"joints": [j.as_dict() for j in self.joints],
                "model": None if self.model_run is None else to_plain(self.model_run.robot.plant),
                "margin": None if self.margin is None else self.margin.as_dict(),
                "recommended_mbar": self.recommended,
                "controller_file": None if self.controller_file is None else str(self.controller_file),
                "model_file": None if self.model_file is None else str(self.model_file),
                "notes": self.notes, "aborted": self.aborted}


def default_band(rig: Rig, i: int, q0: np.ndarray) -> tuple[float, float]:
    n = rig.run.n_joints
    fc = float(model.cable_resonance_hz(model_plant(rig.run), n, q0)[i])
    top = min(BAND_HIGH_HZ, model.BAND_FRACTION * fc, 0.1 / rig.period)
    return (min(BAND_LOW_HZ, 0.5 * top), top)


def excite(rig: Rig, i: int, amplitude: float, duration: float, band: tuple[float, float] | None = None,
           hold: str = "pid", max_deviation_deg: float = 10.0) -> JointIdentification:
    """One joint's excitation and fit (the probe must have passed)."""
    n = rig.run.n_joints
    plant = model_plant(rig.run)
    q_now = rig.positions()
    bands = band or default_band(rig, i, q_now)
    wave = chirp(duration, bands, amplitude, rig.period)
    k0 = int(round(SETTLE / rig.period))
    total = SETTLE + duration + TAIL

    def extra(q0: np.ndarray) -> np.ndarray:
        out = np.zeros((int(round(total / rig.period)), n))
        out[k0:k0 + len(wave), i] = wave
        return out
    limits = {i: {"tracking_error_deg": max_deviation_deg, "velocity_deg_s": 180.0}}
    log = rig.move([i], PoseReference, total, rig.hold_controller(hold), limits, extra)
    q0 = log.q0
    res = JointIdentification(rig.names[i], [math.degrees(v) for v in q0], bands, amplitude, duration, None,
                              float(model.effective_inertia(plant, n, q0)[i]), float(model.damping(plant)[i]),
                              float(model.link_inertia(plant, n, q0)[i]),
                              float(model.cable_resonance_hz(plant, n, q0)[i]))
    res.moved_deg = float(np.degrees(np.nanmax(np.abs(log.q[:, i] - q0[i])))) if len(log.q) else 0.0
    if log.aborted:
        res.fault = str(log.fault)
        return res
    q, tau, valid = log.series(i)
    sel = slice(max(k0 - int(0.05 / rig.period), 0), k0 + len(wave) + int(0.1 / rig.period))
    res.fit = fit_joint(q[sel], tau[sel], rig.period, q0[i], valid=valid[sel],
                        friction_scale=plant.friction.velocity_scale)
    return res


def corrected_plant(run: RunConfig, found: Sequence[JointIdentification], notes: list[str]):
    """The robot file's plant with each identified joint's motor inertia and damping set to what the fit says
    beyond the link model (I = J - M_ii, Dm = B - Fv)."""
    plant = model_plant(run)
    inertia = list(plant.motor.inertia)
    damp = list(plant.motor.damping)
    names = [j.name for j in run.robot.joints]
    for ji in found:
        if ji.fit is None:
            continue
        i = names.index(ji.joint)
        motor = ji.fit.inertia - ji.link_inertia
        if motor < 0.05 * ji.fit.inertia:
            notes.append(f"{ji.joint}: the identified inertia {ji.fit.inertia:.4g} is at or below the link model's "
                         f"{ji.link_inertia:.4g}: the links are lighter than the robot file says; motor inertia kept "
                         f"at 5 % of the identified value")
            motor = 0.05 * ji.fit.inertia
        inertia[i] = motor
        damp[i] = max(ji.fit.damping - plant.friction.viscous[i], 0.0)
    new = dataclasses.replace(plant, motor=dataclasses.replace(plant.motor, inertia=tuple(inertia),
                                                               damping=tuple(damp)))
    return dataclasses.replace(run, robot=dataclasses.replace(run.robot, plant=new))


def write_model(path: Path, run: RunConfig, mbar: Sequence[float], header: str) -> Path:
    """The identified model as a self-contained run file (robot, controller with `mbar`, case, lockstep loop)."""
    plain = run_to_plain(run)
    plain["controller"]["gains"]["mbar"] = [float(f"{m:.4g}") for m in mbar]
    plain["loop"]["clock"] = "lockstep"
    keep = {k: plain[k] for k in ("robot", "controller", "case", "loop", "safety")}
    text = "".join(f"# {line}\n" for line in header.splitlines()) + yaml.safe_dump(keep, sort_keys=False,
                                                                                 default_flow_style=None)
    path.write_text(text)
    load_run(path)                                       # what is written must load
    return path


def _write_recommended(path: Path, controller: ControllerConfig, run: RunConfig, result: Identification,
                       margin_duration: float) -> Path:
    """`controller` with the recommended Mbar as a robot controller file, its header saying where the
    Mbar comes from (the fits, the margin on the identified model `run`)."""
    assert result.margin is not None and result.recommended is not None
    header = "\n".join([
        f"{run.controller.type} with the Mbar `cdr-rt identify` recommends for robot {run.robot.name}:",
        *(f"{j.joint}: J = {j.fit.inertia:.4g} kg m^2, B = {j.fit.damping:.4g} N m s/rad identified "
          f"({j.band_hz[0]:.3g}-{j.band_hz[1]:.3g} Hz chirp at {', '.join(f'{p:.1f}' for p in j.pose_deg)} deg)"
          for j in result.joints if j.fit is not None),
        *(f"Mbar {m.joint} = {r:.4g}: {100 * RECOMMEND:.0f} % of the largest stable {m.mbar_max:.4g} on the "
          f"identified model (case {run.case.name}, {margin_duration:g} s)"
          for m, r in zip(result.margin.joints, result.recommended, strict=True))])
    mbar = [float(f"{m:.4g}") for m in result.recommended]
    return write_controller(path, controller, header, len(mbar), purpose="robot",
                            gains={**to_plain(controller.gains), "mbar": mbar}, bumpless_time=controller.bumpless_time)


def identify(rig: Rig, amplitude: float | Sequence[float] | None = None, duration: float = 2.0,
             band: tuple[float, float] | None = None, hold: str = "pid", max_deviation_deg: float = 10.0,
             joints: Sequence[str] | None = None, case: str | Path | None = None, margin_duration: float = 4.0,
             out: Path | None = None, model_out: Path | None = None) -> Identification:
    """Excite and fit each joint (all, or those named), then recommend an Mbar and write it (`out`: the
    controller file; `model_out`: a run file of the identified model, for `cdr-rt margin` and `cdr-rt tune`)."""
    n = rig.run.n_joints
    chosen = [rig.index(j) for j in joints] if joints else list(range(n))
    limits = np.array([j.limits.torque for j in rig.run.robot.joints])
    amp = 0.05 * limits if amplitude is None else np.broadcast_to(np.asarray(amplitude, dtype=float), (n,))
    if np.any(amp <= 0) or np.any(amp > 0.5 * limits):
        raise BringupRefused(f"amplitude {list(amp)} N m: must be > 0 and at most half the joint's torque limit "
                             f"({list(limits)} N m)")
    if duration <= 4 * FADE:
        raise BringupRefused(f"duration {duration:g} s: at least {4 * FADE:g} s")
    rig.require()
    found = [excite(rig, i, float(amp[i]), duration, band, hold, max_deviation_deg) for i in chosen]
    result = Identification(found)
    if result.aborted:
        result.notes.append("an excitation was stopped by the safety stage: no recommendation (lower --amplitude, "
                            "or raise --max-deviation within the robot's room)")
        return result
    if "mbar" not in to_plain(rig.run.controller.gains):
        result.notes.append(f"controller {rig.run.controller.type!r} has no Mbar: no recommendation")
        return result
    run = corrected_plant(rig.run, found, result.notes)
    if case is not None:
        case_cfg = load_section("case", case, n)
    elif rig.run.case.name == HOLD_CASE["name"]:
        case_cfg = load_section("case", paths.config("cases", "case1.yaml"), n)
    else:
        case_cfg = rig.run.case
    run = dataclasses.replace(run, case=case_cfg, loop=dataclasses.replace(run.loop, clock="lockstep"))
    result.model_run = run
    rep = margin(run, duration=margin_duration, delays=False)
    result.margin = rep
    if any(m.mbar_max <= 0 for m in rep.joints):
        result.notes.append("no stable Mbar found on the identified model for "
                            + ", ".join(m.joint for m in rep.joints if m.mbar_max <= 0))
        return result
    result.recommended = [RECOMMEND * m.mbar_max for m in rep.joints]
    if out is not None:
        result.controller_file = _write_recommended(out, rig.run.controller, run, result, margin_duration)
    if model_out is not None:
        note = (f"the robot file's model with the inertia and damping `cdr-rt identify` found on robot "
                f"{run.robot.name}\n(motor inertia and damping per joint; the rest as in the robot file), its "
                f"controller with the recommended Mbar")
        result.model_file = write_model(model_out, run, result.recommended, note)
    return result


__all__ = ["Identification", "JointIdentification", "chirp", "corrected_plant", "default_band", "excite", "identify"]
