"""The robot as the bring-up tools see it: buses and drives open, nothing enabled, probe first.

`Rig` opens a run the way `cdr-rt run` does (`cdr_rt.service.launch.launch`: the buses, the simulated
robot behind `cdr_sim` buses, one driver per joint, the session, the clock) but starts no
control loop. Tools ask it to `require()` the probe (every drive answers, reports no error, and
what it reads back agrees with the robot file) before anything moves, and to `move(...)` joints:
each motion is a fresh `ControlLoop` on the same buses and drivers, so it runs the loop's own
read, estimate and safety stages, with the robot file's limits tightened for the motion.

A motion enables only the joints it moves (`SelectiveSession`): the others are configured
(their feedback keeps coming, their holding brakes stay engaged) but never enabled, and their
commands are zero. Its controller is a position hold from the registry (`pid` or `tde_pd`)
with, optionally, a bounded torque added on the moved joints (`Excited`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cdr_rt.config import (
    ControllerConfig,
    PlantConfig,
    RunConfig,
    build_controller,
    detect_kind,
    load_run,
    load_run_data,
    to_plain,
)
from cdr_rt.controllers import Reference
from cdr_rt.rt.loop import ControlLoop, LoopState
from cdr_rt.rt.safety import Fault
from cdr_rt.rt.timing import apply_rt_settings, restore_rt_settings
from cdr_rt.schema import ConfigError, Ctx, Issue, load_yaml
from cdr_rt.service import paths
from cdr_rt.service.launch import Launched, StartupError, launch
from drivers.base import Driver
from drivers.probe import JointReport, probe_joint
from drivers.session import Session

# The case a robot file is opened with: the robot holds still where it is (on the simulator: at
# rest at 0, no disturbance). Identification takes case 1 for its stability margin.
HOLD_CASE = {"name": "bringup", "duration": 20.0, "reference": {"type": "hold"},
             "disturbance": {"amplitude": 0.0},
             "initial": {"q_deg": 0.0, "qd_deg_s": 0.0, "motor_deg": "equilibrium"}}
TARGET_CONTROLLER = ("controllers", "pid_nftsm_robot.yaml")    # the controller a robot file is tuned for
HOLD_TYPES = ("pid", "tde_pd")


class BringupRefused(RuntimeError):
    """A bring-up tool will not move the robot: the probe failed, or a motion would be unsafe."""


def model_plant(run: RunConfig) -> PlantConfig:
    """The robot file's plant, which the jog's and the identification's model predictions need."""
    if run.robot.plant is None:
        raise BringupRefused(f"robot {run.robot.name!r} has no plant section: the model this tool compares "
                             f"against needs one (links, motor, cable, friction)")
    return run.robot.plant


def bringup_run(path: str | Path, lockstep: bool = False, overrides: dict[str, Any] | None = None
                ) -> tuple[RunConfig, Path | None]:
    """(run, robot file) for a robot file or a run file; the robot file is None for an inline robot.

    A robot file is opened with the proposed controller's shipped robot configuration (its
    estimation filters, its Mbar as the starting point) and a case that holds still."""
    path = Path(path)
    data, _ = load_yaml(path)
    kind = detect_kind(data)
    over = dict(overrides or {})
    if lockstep:
        over["loop.clock"] = "lockstep"
    if kind == "robot":
        tree = {"robot": str(path.resolve()), "controller": str(paths.config(*TARGET_CONTROLLER)),
                "case": dict(HOLD_CASE), "loop": {"clock": "realtime"}}
        return load_run_data(tree, over), path
    if kind != "run":
        raise ConfigError([Issue(str(path), "", 1, f"a {kind or 'configuration'} file: give a robot file or a run "
                                                   f"file")])
    run = load_run(path, over)
    src = run.sources.get("robot", "")
    return run, (None if src == str(path) else Path(src))


class SelectiveSession(Session):
    """Bring-up that configures every drive but enables only the joints named in `enable`.

    The others stay 'ready, no torque' with their feedback running (CiA 402 TPDOs on SYNC, MIT
    replies to the zero commands, ODrive's cyclic estimates) and are kept alive like any armed
    drive, so their drive-side timeouts never expire."""

    def __init__(self, buses, clock, period: float, enable: set[str], timeout: float = 2.0):
        super().__init__(buses, clock, period, timeout)
        self.enable_only = set(enable)

    def bring_up(self, drivers: Iterable[Driver]) -> None:
        drivers = list(drivers)
        on = [d for d in drivers if d.joint in self.enable_only]
        for d in drivers:
            d.enabled = False
            d.armed = False
        self._armed = []
        try:
            self.send_heartbeats(force=True)
            for d in drivers:
                d.configure(self.link(d))
                self._armed.append(d)
            self._enable(on)
            self.wait(lambda: all(math.isfinite(d.feedback.position) for d in drivers), "first feedback",
                      repeat=self._sync_all)
            for d in drivers:
                d.clear_fault()
            for d in on:
                d.enabled = True
        except Exception:
            self.shutdown(drivers)
            raise


class PoseReference:
    """Hold the pose the joints were at when the motion started (a reference source of the loop)."""

    def __init__(self, q0: np.ndarray):
        self.q0 = np.array(q0, dtype=float)
        self._zero = np.zeros_like(self.q0)

    def reset(self) -> None:
        pass

    def sample(self, t: float) -> Reference:
        return Reference(self.q0.copy(), self._zero.copy(), self._zero.copy())


class Excited:
    """A hold controller whose torque on the moved joints gets `extra[k]` added (k: the loop's cycle)
    and whose torque on the other joints is zero (their drives are not enabled).

    It stands in for the loop's controller: the safety stage and the telemetry see the hold
    controller's gains, internals and Mbar through it."""

    name = "hold"
    label = "hold"
    adaptive_gain = sliding_variable = tde_estimate = None

    def __init__(self, inner, moved: np.ndarray, rec, extra: np.ndarray | None = None):
        self.inner = inner
        self.moved = np.asarray(moved, dtype=bool)
        self.rec = rec
        self.extra = extra
        self.name = f"{inner.name} hold"

    @property
    def p(self):
        return self.inner.p

    @property
    def internals(self):
        return self.inner.internals

    def gains_out_of_bounds(self) -> list[str]:
        return self.inner.gains_out_of_bounds()

    def internals_finite(self) -> bool:
        return self.inner.internals_finite()

    def healthy(self) -> bool:
        return self.inner.healthy()

    def reset(self, meas, ref, tau0=None) -> None:
        self.inner.reset(meas, ref, tau0)

    def update(self, meas, ref) -> np.ndarray:
        tau = np.asarray(self.inner.update(meas, ref), dtype=float)
        k = self.rec.k
        if self.extra is not None and 0 <= k < len(self.extra):
            tau = tau + self.extra[k]
        return np.where(self.moved, tau, 0.0)


@dataclass
class MotionLog:
    """One motion, a row per cycle: what the loop read, referenced and sent."""

    period: float
    k: np.ndarray            # (K,) cycle index
    q: np.ndarray            # (K, n) newest position per joint [rad]
    stamp: np.ndarray        # (K, n) its sample time
    fresh: np.ndarray        # (K, n) a new sample this cycle
    ref: np.ndarray          # (K, n) reference [rad]
    tau: np.ndarray          # (K, n) torque sent (after the safety stage) [N m]
    q0: np.ndarray           # (n,) the pose it started from
    fault: Fault | None
    moved: np.ndarray        # (n,) bool

    @property
    def aborted(self) -> bool:
        return self.fault is not None

    def series(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Joint i's position and sent torque on the control period's grid (index = cycle k), each position
        placed by its own sample stamp, and which grid points hold a real sample.

        On the wall clock a late wake or a skipped period (overrun policy 'skip') would otherwise shift
        every later sample against the time base the derivatives assume; here it leaves a gap, filled
        by interpolation so the filters run, and marked invalid so the fit leaves its windows out."""
        n_grid = int(self.k[-1]) + 1 if len(self.k) else 0
        tau = np.full(n_grid, np.nan)
        tau[self.k] = self.tau[:, i]
        q = np.full(n_grid, np.nan)
        use = self.fresh[:, i] & np.isfinite(self.stamp[:, i]) & np.isfinite(self.q[:, i])
        if use.any():
            st = self.stamp[use, i]
            j = np.round((st - st[0]) / self.period).astype(np.int64)
            j -= int(np.median(j - self.k[use]))              # the stamps' periods, numbered like the cycles
            inside = (j >= 0) & (j < n_grid)
            q[j[inside]] = self.q[use, i][inside]
        valid = np.isfinite(q) & np.isfinite(tau)
        grid = np.arange(n_grid)
        for x in (q, tau):
            ok = np.isfinite(x)
            if ok.any() and not ok.all():
                x[~ok] = np.interp(grid[~ok], grid[ok], x[ok])
        return q, tau, valid



def hold_estimation(est: dict[str, Any]) -> dict[str, Any]:
    """The estimation for a bring-up hold: the run's, unless its observer takes the applied torque as its
    model's input. Bring-up checks a drive whose direction or gear may be wrong, and such an observer
    would then fit the motion to a torque of the wrong sign or size; the filters (backward differences,
    low-passed) assume nothing of the torque."""
    if est.get("method") == "kalman" and (est.get("kalman") or {}).get("torque_input"):
        return {"tde_delay": est.get("tde_delay", 1), "method": "filters",
                "velocity_filter": {"order": 2, "cutoff_hz": 70.0}, "nhat_filter": {"order": 1, "cutoff_hz": 50.0}}
    return est

class Rig:
    """A robot opened for bring-up (see the module doc). Use as a context manager."""

    def __init__(self, run: RunConfig, robot_file: Path | None = None):
        self.run = run
        self.robot_file = robot_file
        try:
            self.launched: Launched = launch(run)
        except StartupError as exc:
            raise BringupRefused(str(exc)) from None
        base = self.launched.loop
        self.buses = base.buses
        self.drivers: list[Driver] = base.drivers
        self.clock = base.clock
        assert isinstance(base.session, Session)      # launch makes the drivers' Session
        self.session: Session = base.session
        self.period = run.loop.period
        self.names = [j.name for j in run.robot.joints]
        self.reports: list[JointReport] | None = None
        self._loops: list[ControlLoop] = []
        self.log: list[str] = []

    @classmethod
    def open(cls, path: str | Path, lockstep: bool = False, overrides: dict[str, Any] | None = None) -> Rig:
        run, robot_file = bringup_run(path, lockstep, overrides)
        return cls(run, robot_file)

    def __enter__(self) -> Rig:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        try:
            for loop in self._loops:
                if loop.state is not LoopState.STOPPED:
                    loop.stop()
            self.session.shutdown(self.drivers)
            for io in self.buses.values():
                io.stop_sync()
        finally:
            self.launched.close()

    # ------------------------------------------------------------------ probe
    def bus_of(self, d: Driver) -> str:
        return next(name for name, io in self.buses.items() if d in io.drivers)

    def index(self, joint: str) -> int:
        if joint not in self.names:
            raise BringupRefused(f"no joint {joint!r} in robot {self.run.robot.name!r} "
                                 f"(joints: {', '.join(self.names)})")
        return self.names.index(joint)

    def probe(self) -> list[JointReport]:
        """Every joint's drive, read (nothing enabled); kept as `reports`."""
        self.reports = [probe_joint(d, self.session.link(d), self.bus_of(d)) for d in self.drivers]
        return self.reports

    def require(self) -> list[JointReport]:
        """The probe, or BringupRefused listing why nothing will move."""
        reports = self.probe()
        problems = [p for r in reports for p in r.problems()]
        if problems:
            raise BringupRefused("the probe did not pass, nothing moved: " + "; ".join(problems))
        return reports

    def positions(self) -> np.ndarray:
        """Every joint's angle now, read from its drive (the robot file's and calibration's mapping)."""
        return np.array([d.read_position(self.session.link(d)) for d in self.drivers])  # type: ignore[attr-defined]

    # ------------------------------------------------------------------ motions
    def hold_controller(self, kind: str = "pid", gains: dict[str, Any] | None = None) -> ControllerConfig:
        """A position hold from the registry: the run's own gains if it runs that type, else the type's
        defaults (tde_pd with the run's Mbar); the run's estimation filters either way."""
        if kind not in HOLD_TYPES:
            raise BringupRefused(f"hold controller {kind!r}: use one of {', '.join(HOLD_TYPES)}")
        c = self.run.controller
        if c.type == kind:
            plain = to_plain(c.gains)
        else:
            plain = {}
            if kind == "tde_pd" and "mbar" in to_plain(c.gains):
                plain["mbar"] = list(c.gains.mbar)
        plain.update(gains or {})
        ctx = Ctx("<bring-up hold controller>", {}, (), "", self.run.n_joints)
        cfg = build_controller({"type": kind, "gains": plain, "estimation": hold_estimation(to_plain(c.estimation)),
                                "bumpless_time": c.bumpless_time}, ctx)
        ctx.raise_if_any()
        return cfg

    def limited(self, limits: dict[int, dict[str, float]]) -> RunConfig:
        """The run with some joints' limits tightened (a value above the robot file's is ignored)."""
        joints = list(self.run.robot.joints)
        for i, lim in limits.items():
            j = joints[i]
            cur = j.limits
            new: dict[str, Any] = {}
            for key, value in lim.items():
                if value is None:
                    continue
                old = getattr(cur, key)
                new[key] = value if old is None else min(old, value)
            joints[i] = dataclasses.replace(j, limits=dataclasses.replace(cur, **new))
        return dataclasses.replace(self.run, robot=dataclasses.replace(self.run.robot, joints=tuple(joints)))

    def move(self, moved: Sequence[int], reference: Callable[[np.ndarray], Any], seconds: float,
             controller: ControllerConfig, limits: dict[int, dict[str, float]] | None = None,
             extra: Callable[[np.ndarray], np.ndarray] | None = None) -> MotionLog:
        """Enable the `moved` joints only, hold or move them under `reference(q0)` (a loop reference
        source built from the pose the motion starts at) plus `extra(q0)` [(K, n) N m], for `seconds`
        or until the safety stage trips; then the safe state. Returns what the loop saw."""
        run = self.limited(limits or {})
        run = dataclasses.replace(run, controller=controller)
        mask = np.zeros(self.run.n_joints, dtype=bool)
        mask[list(moved)] = True
        session = SelectiveSession(self.buses, self.clock, self.period, {self.names[i] for i in moved})
        loop = ControlLoop(run, self.buses, self.drivers, self.clock, session)
        self._loops.append(loop)
        cycles = int(round(seconds / self.period))
        n = self.run.n_joints
        rows = {k: np.full((cycles, n), np.nan) for k in ("q", "stamp", "ref", "tau")}
        fresh = np.zeros((cycles, n), dtype=bool)
        ks = np.zeros(cycles, dtype=np.int64)
        realtime = self.run.loop.clock != "lockstep"
        reports = apply_rt_settings(self.run.loop) if realtime else []
        done = 0
        try:
            loop.start()
            q0 = np.array([d.feedback.position for d in self.drivers], dtype=float)
            loop.traj = reference(q0)
            loop.ctrl = Excited(loop.ctrl, mask, loop.rec, None if extra is None else extra(q0))  # type: ignore[assignment]
            loop.begin()
            rec = loop.rec
            for i in range(cycles):
                loop.cycle()
                ks[i] = rec.k - 1
                rows["q"][i], rows["stamp"][i], rows["ref"][i], rows["tau"][i] = rec.q_raw, rec.stamp, rec.ref.q, \
                    rec.tau
                fresh[i] = rec.fresh
                done = i + 1
                if loop.safety.fault is not None:
                    break
        finally:
            if realtime:
                restore_rt_settings(self.run.loop)
            self.log += [str(r) for r in reports]
            fault = loop.safety.fault
            loop.stop()
            # once more with the SYNC producer stopped: Session.shutdown's SYNC after each step is then
            # sent (a periodic producer makes it a no-op, and loop.stop() stops the producer right after)
            self.session.shutdown(self.drivers)
        return MotionLog(self.period, ks[:done], rows["q"][:done], rows["stamp"][:done], fresh[:done],
                         rows["ref"][:done], rows["tau"][:done], q0, fault, mask)


__all__ = ["BringupRefused", "Excited", "HOLD_CASE", "HOLD_TYPES", "MotionLog", "PoseReference", "Rig",
           "SelectiveSession", "bringup_run"]
