"""The TDE stability margin of a pipeline: the largest stable Mbar per joint, and the extra delay it tolerates.

TDE (eq 18) feeds the torque back through the measured acceleration; its loop gain grows with
Mbar against the inertia the drive really moves, and delay and filter lag eat its phase. Above
a limit the loop oscillates and grows. The limit depends on the whole pipeline (robot, drives,
estimation, the loop's sample-to-torque delay), so it is measured, not assumed: batched lockstep
runs of the pipeline with Mbar of one joint varied (the others at their configured values),
bisected to the boundary between rows that track and rows that do not.

The pipeline runs through `cdr_rt.study.runner.simulate` with the loop's own timing mapped onto the
plant's sensor and actuator (`study_equivalent`): the drive's position resolution, its torque
resolution, the torque clamp of the safety stage, and the loop's sample-to-torque delay as a
sensor delay. `tests/study/test_margin.py` shows the mapping matches the CAN loop in lockstep:
an Mbar the tool calls stable runs there, and one it calls unstable faults there.

The warning threshold (WARN_FRACTION, 50 %) leaves room for the wall-clock timing a general-purpose
kernel adds to the lockstep pipeline; the runs behind it are in docs/realtime.md.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cdr_rt.config import RunConfig
from cdr_rt.study.runner import simulate, with_overrides
from drivers import make_driver

WARN_FRACTION = 0.5
# "not tracking" is 10x the configured pipeline's own worst error after 1 s, and never less than this
# [deg]: a TDE loop past its limit can settle into a bounded oscillation (friction holds it) far below
# a degree and 10x the accuracy of a 17-bit pipeline, which a 1-deg floor called stable.
UNSTABLE_FLOOR_DEG = 0.1


@dataclass(frozen=True)
class Pipeline:
    """The control loop's pipeline as a lockstep study: a run plus the loop's own delays."""

    run: RunConfig
    command_delay: int = 0       # periods from the sample to the torque taking effect, beyond the study's

    def simulate(self, runs=None, **kw):
        return simulate(self.run if runs is None else runs, command_delay=self.command_delay, **kw)

    def with_overrides(self, overrides: dict) -> RunConfig:
        return with_overrides(self.run, overrides)


def loop_delays(run: RunConfig) -> tuple[int, int]:
    """(sensor delay, command delay) in periods that the control loop's timing amounts to.

    CiA 402 on a periodic SYNC: the loop reads the SYNC's sample and its torque acts at the next
    SYNC (a command delay). On a SYNC the loop sends, and MIT (the reply samples at the command):
    the sample read is one period old when the torque acts (a sensor delay). ODrive: neither.
    """

    drivers = [make_driver(j, run.loop.period) for j in run.robot.joints]
    delay = max((d.feedback_delay for d in drivers), default=0)
    periodic = run.loop.sync == "periodic" and any(d.needs_sync for d in drivers)
    return (0, delay) if periodic else (delay, 0)


def study_equivalent(run: RunConfig, duration: float | None = None) -> Pipeline:
    """The control loop's pipeline as a lockstep study configuration (no CAN, batchable)."""

    if run.robot.plant is None:
        raise ValueError(f"robot {run.robot.name!r} has no plant section: the margin is measured on the simulated "
                         f"robot (identify one with `cdr-rt identify`, or add the plant the robot file describes)")
    drivers = [make_driver(j, run.loop.period) for j in run.robot.joints]
    delay, command_delay = loop_delays(run)
    res = [d.position_resolution() for d in drivers]
    tq = [d.torque_resolution() for d in drivers]
    sensor = run.robot.plant.sensor
    over: dict[str, Any] = {
        "loop.clock": "lockstep",
        "robot.plant.sensor.delay_periods": sensor.delay_periods + delay,
        "robot.plant.actuator.torque_limit": [j.limits.torque for j in run.robot.joints],
    }
    # the coarser of the encoder's step and the wire's (MIT's 16-bit position is coarser than a 17-bit encoder)
    encoder = (sensor.resolution_rad if sensor.resolution_rad is not None
               else 0.0 if sensor.bits is None else 2 * math.pi / 2**sensor.bits)
    if max(res) > encoder:
        over["robot.plant.sensor.resolution_rad"] = max(res)
    if max(tq) > 0:
        over["robot.plant.actuator.quantization"] = tq
    if duration is not None:
        over["case.duration"] = duration
    return Pipeline(with_overrides(run, over), command_delay)


@dataclass
class JointMargin:
    joint: str
    mbar: float                    # configured
    mbar_max: float                # largest stable Mbar found (others at their configured values)
    first_unstable: float | None   # smallest unstable Mbar found (None: none up to the search cap)
    delay_max: int | None          # extra periods of delay tolerated at the configured Mbar (None: not measured)

    @property
    def fraction(self) -> float:
        return self.mbar / self.mbar_max if self.mbar_max > 0 else math.inf

    def as_dict(self) -> dict[str, Any]:
        return {"joint": self.joint, "mbar": self.mbar, "mbar_max": self.mbar_max,
                "first_unstable": self.first_unstable, "fraction": self.fraction, "delay_max": self.delay_max}


@dataclass
class MarginReport:
    controller: str
    joints: list[JointMargin]
    criterion: str
    runs: int
    notes: list[str] = field(default_factory=list)
    bound_deg: float = math.nan    # the criterion's error bound

    def warnings(self, threshold: float = WARN_FRACTION) -> list[str]:
        return [f"joint {m.joint}: Mbar {m.mbar:g} is {100 * m.fraction:.0f} % of its stability limit "
                f"{m.mbar_max:.3g} (warn above {100 * threshold:.0f} %): lower it, e.g. to {threshold * m.mbar_max:.3g}"
                for m in self.joints if m.fraction > threshold]

    def table(self) -> str:
        head = (f"{'joint':<12} {'Mbar':>8} {'largest stable':>15} {'first unstable':>15} {'fraction':>9} "
                f"{'extra delay':>12}")
        lines = [head, "-" * len(head)]
        for m in self.joints:
            fu = "-" if m.first_unstable is None else f"{m.first_unstable:.4g}"
            dl = "-" if m.delay_max is None else f"{m.delay_max} periods"
            lines.append(f"{m.joint:<12} {m.mbar:>8.4g} {m.mbar_max:>15.4g} {fu:>15} {100 * m.fraction:>8.0f}% "
                         f"{dl:>12}")
        return "\n".join(lines)

    def as_dict(self) -> dict[str, Any]:
        return {"controller": self.controller, "criterion": self.criterion, "runs": self.runs,
                "joints": [m.as_dict() for m in self.joints], "warnings": self.warnings(), "notes": self.notes}


def _unstable(metrics: dict, bound_deg: float) -> bool:
    return bool(metrics["diverged"]) or max(metrics["max_deg_after_1s"]) > bound_deg


def _bracket(mbar0: np.ndarray, vals: list[tuple[int, float]], res: list[dict], bound_deg: float
             ) -> tuple[np.ndarray, np.ndarray]:
    """Each joint's (largest stable, smallest unstable) Mbar on the grid `vals` (joint, value) run as
    `res`, around the configured `mbar0`: the upper limit is the one sought (too little Mbar tracks
    poorly, too much oscillates); hi is nan where no grid point above is unstable."""
    n = len(mbar0)
    lo = np.zeros(n)
    hi = np.full(n, np.nan)
    for j in range(n):
        mine = sorted((v, _unstable(m, bound_deg)) for (jj, v), m in zip(vals, res) if jj == j)
        stable_at_cfg = not next(bad for v, bad in mine if v == mbar0[j])
        if stable_at_cfg:
            above = [v for v, bad in mine if v > mbar0[j] and bad]
            hi[j] = min(above) if above else np.nan
            lo[j] = max(v for v, bad in mine if not bad and v >= mbar0[j] and (np.isnan(hi[j]) or v < hi[j]))
        else:
            hi[j] = mbar0[j]
            below = [v for v, bad in mine if v < mbar0[j] and not bad]
            lo[j] = max(below) if below else 0.0
            if below:
                hi[j] = min(v for v, bad in mine if bad and v > lo[j])
    return lo, hi


def _extra_delay(pipe: Pipeline, bound_deg: float, out: list[JointMargin]) -> int:
    """Set each joint's `delay_max`: the periods of feedback delay the law does not know of (late
    frames, a slower bus; the TDE keeps pairing across the known delay only) that the configured Mbar
    still tracks with, on every joint at once. Returns the runs it took."""
    base = pipe.run
    assert base.robot.plant is not None      # study_equivalent refused a robot without one
    known = base.robot.plant.sensor.delay_periods
    runs = 0
    for d in range(1, 9):
        m = pipe.simulate(with_overrides(base, {"robot.plant.sensor.delay_periods": known + d}), record=False,
                          torque_lag=known + pipe.command_delay).metrics[0]
        runs += 1
        if _unstable(m, bound_deg):
            break
        for jm in out:
            jm.delay_max = d
    for jm in out:
        if jm.delay_max is None:
            jm.delay_max = 0
    return runs


def margin(run: RunConfig, duration: float = 8.0, iterations: int = 5, grid: int = 8, cap: float = 8.0,
           delays: bool = True, bound_deg: float | None = None) -> MarginReport:
    """Largest stable Mbar per joint (bisection over batched lockstep runs of the pipeline)."""
    if "mbar" not in dataclasses.asdict(run.controller.gains):
        raise ValueError(f"controller {run.controller.type!r} has no Mbar: no TDE margin to compute")
    pipe = study_equivalent(run, duration)
    base = pipe.run
    n = run.n_joints
    names = [j.name for j in run.robot.joints]
    mbar0 = np.array(run.controller.gains.mbar, dtype=float) * np.ones(n)
    runs = 0
    # the configured pipeline's own tracking sets the scale of "not tracking"
    ref = pipe.simulate(record=False).metrics[0]
    runs += 1
    if bound_deg is None:
        bound_deg = max(10.0 * max(ref["max_deg_after_1s"]), UNSTABLE_FLOOR_DEG) if not ref["diverged"] else 1.0
    criterion = (f"unstable = diverged, or max tracking error after 1 s above {bound_deg:.3g} deg, "
                 f"case {run.case.name} for {duration:g} s")

    def rows_for(values: list[tuple[int, float]]) -> list[dict]:
        nonlocal runs
        cfgs = []
        for j, v in values:
            m = mbar0.copy()
            m[j] = v
            cfgs.append(with_overrides(base, {"controller.gains.mbar": m.tolist()}))
        runs += 1
        return pipe.simulate(cfgs, record=False).metrics

    # bracket, all joints in one batch: a geometric grid from 0.1x to `cap`x the configured value
    factors = np.geomspace(0.1, cap, grid)
    vals = [(j, float(mbar0[j] * f)) for j in range(n) for f in np.append(factors, 1.0)]
    lo, hi = _bracket(mbar0, vals, rows_for(vals), bound_deg)
    # bisect each joint's bracket, all joints in one batch per step
    for _ in range(iterations):
        todo = [j for j in range(n) if not np.isnan(hi[j]) and lo[j] > 0]
        if not todo:
            break
        mids = [(j, float(math.sqrt(lo[j] * hi[j]))) for j in todo]
        for (j, v), m in zip(mids, rows_for(mids)):
            if _unstable(m, bound_deg):
                hi[j] = v
            else:
                lo[j] = v
    out = [JointMargin(names[j], float(mbar0[j]), float(lo[j]), None if np.isnan(hi[j]) else float(hi[j]), None)
           for j in range(n)]
    notes = []
    if any(np.isnan(hi)):
        notes.append(f"no instability found up to {cap:g}x the configured Mbar for "
                     f"{', '.join(names[j] for j in range(n) if np.isnan(hi[j]))}")
    if delays:
        runs += _extra_delay(pipe, bound_deg, out)
        notes.append("extra delay: periods of feedback delay the law does not know of, on every joint at once, "
                     "at the configured Mbar")
    return MarginReport(run.controller.type, out, criterion, runs, notes, bound_deg)
