"""Lockstep study runner: controller against the simulated plant, no CAN, batched.

Config in, time series and metrics out; deterministic for a given seed. A batch is a
list of run configurations that differ in gains, plant, disturbance, sensor or
initial state (same controller type, joints, period, reference and duration); each
row's result equals the same run done alone.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np

from cdr_rt.config import PlantConfig, RunConfig, load_run_data, run_to_plain
from cdr_rt.controllers import REGISTRY, Measurement, make_controller
from cdr_rt.estimation import make_estimator
from cdr_rt.estimation.predict import LawInputs
from cdr_rt.reference.trajectory import Trajectory
from cdr_rt.rt.metrics import settle_cycles
from sim_bus.plant import Plant  # the study drives the simulator; the loop never imports it

# Signals kept per period when recording (name -> shape per row).
SERIES = ("q", "qd", "ref", "dref", "e", "tau", "nhat", "n_true", "gain", "u_hat", "ed", "ed_singular")


@dataclass
class StudyResult:
    t: np.ndarray                                   # (K,)
    metrics: list[dict[str, Any]]                   # one per batch row
    series: dict[str, np.ndarray] = field(default_factory=dict)   # name -> (K, B, n)
    controller: str = ""
    gain_name: str | None = None

    def row(self, i: int) -> dict[str, np.ndarray]:
        return {k: v[:, i] for k, v in self.series.items()}


def simulate(runs: RunConfig | Sequence[RunConfig], record: bool = True, seeds: Sequence[int] | None = None,
             diverge_deg: float = 90.0, torque_lag: int | None = None, command_delay: int = 0) -> StudyResult:
    """Run the closed loop for one run configuration, or a batch of them, in lockstep.

    command_delay: periods between computing a torque and the drive applying it (a CiA 402 drive
    on a periodic SYNC applies at the next SYNC what the loop computed from this one's sample).
    torque_lag: the delay the TDE pairs across (None: the sensor's delay plus the command delay,
    as the control loop knows its drives'); a smaller value leaves part of it unknown to the law.
    """
    runs = [runs] if isinstance(runs, RunConfig) else list(runs)
    K = _batch_cycles(runs)
    plant, qd0 = _plant(runs, seeds)
    return _StudyLoop(runs, plant, record, torque_lag, command_delay).run(K, qd0, math.radians(diverge_deg))


def _batch_cycles(runs: list[RunConfig]) -> int:
    """The batch's cycle count; a batch shares joints, period, duration and reference."""
    r0 = runs[0]
    for r in runs[1:]:
        if r.n_joints != r0.n_joints or r.loop.period != r0.loop.period or r.case.duration != r0.case.duration \
                or r.case.reference != r0.case.reference:
            raise ValueError("a batch needs one joint count, period, duration and reference")
    missing = sorted({r.robot.name for r in runs if r.robot.plant is None})
    if missing:
        raise ValueError(f"robot {', '.join(missing)} has no plant section: a study simulates the robot, so its "
                         f"robot file needs one (see configs/robots/paper_2dof.yaml)")
    return int(round(r0.case.duration / r0.loop.period))


def _plant(runs: list[RunConfig], seeds: Sequence[int] | None) -> tuple[Plant, np.ndarray]:
    """The batch's plant at its initial state; and the initial joint velocity (B, n) [rad/s]."""
    n, T = runs[0].n_joints, runs[0].loop.period
    plant = Plant.from_configs([cast(PlantConfig, r.robot.plant) for r in runs], n, T)   # (checked before)
    plant.set_seeds(list(seeds) if seeds is not None else [r.case.seed for r in runs])
    plant.set_disturbance([r.case.disturbance for r in runs])
    q0 = np.radians([r.case.initial.q_deg for r in runs])
    qd0 = np.radians([r.case.initial.qd_deg_s for r in runs])
    motor = [r.case.initial.motor_deg for r in runs]
    if all(isinstance(m, str) for m in motor):
        phi0: Any = "equilibrium"
    elif any(isinstance(m, str) for m in motor):
        raise ValueError("a batch needs one kind of initial motor position")
    else:
        phi0 = np.radians(motor)
    plant.reset(q0, qd0, phi0, np.radians([r.case.initial.motor_deg_s for r in runs]))
    return plant, qd0


class _StudyLoop:
    """The batch's law, estimator and reference around the plant, as the control loop wires them."""

    def __init__(self, runs: list[RunConfig], plant: Plant, record: bool, torque_lag: int | None,
                 command_delay: int):
        r0 = runs[0]
        self.B, self.n, self.T = len(runs), r0.n_joints, r0.loop.period
        B, n, T = self.B, self.n, self.T
        self.plant, self.record, self.controller = plant, record, r0.controller.type
        # a sensor delay shifts when a torque shows in the samples: the TDE pairs across it
        self.ctrl = make_controller([r.controller for r in runs] if B > 1 else r0.controller, T,
                                    torque_lag=plant.delay + command_delay if torque_lag is None else torque_lag)
        self.pending = collections.deque(np.zeros((B, n)) for _ in range(command_delay))
        self.traj = Trajectory(r0.case.reference, n, T)
        self.mbar = np.broadcast_to(self.ctrl.p.get("mbar", np.zeros(n)), (B, n))
        # a torque-driven observer takes the torque as late as the samples show it (as the loop does)
        est = r0.controller.estimation
        est_cfg = dataclasses.replace(est, torque_delay=est.torque_delay + plant.delay + command_delay)
        self.diff = make_estimator(est_cfg, T, mbar=self.mbar if "mbar" in self.ctrl.p else None)
        # the law at the instant its torque acts (estimation.predict), as the loop feeds it: the sample
        # led over the sensor and command delays, the reference (sampled now) over the command delay
        self.law = LawInputs((plant.delay + command_delay) * T if est_cfg.predict else 0.0,
                             ref_lead=command_delay * T if est_cfg.predict else 0.0)
        self.gain_name = REGISTRY[r0.controller.type].adaptive_gain
        # A single run works on (n,) arrays: mixed (1, n) x (n,) broadcasting costs ~20 % per numpy call.
        self.view = (lambda a: a[0]) if B == 1 else (lambda a: a)

    def run(self, K: int, qd0: np.ndarray, lim: float) -> StudyResult:
        B, n, T = self.B, self.n, self.T
        plant, ctrl, diff, traj, law, view, pending = \
            self.plant, self.ctrl, self.diff, self.traj, self.law, self.view, self.pending
        # NaN where nothing was recorded: the steps after every row of the batch diverged
        series = {k: np.full((K, B, n), np.nan) for k in SERIES} if self.record else {}
        acc = _Metrics(B, n, K, T)
        q_meas = view(plant.measure())
        diff.reset(q_meas, view(qd0))
        ref = traj.sample(0.0)
        qd, qdd = diff.qd, diff.qdd
        tau_last = view(np.zeros((B, n)))
        ctrl.reset(Measurement(q_meas, qd, qdd, tau_last), ref)
        alive = np.ones(B, dtype=bool)
        for k in range(K):
            if k:
                q_meas = view(plant.measure())
                qd, qdd = diff.update(q_meas, None, tau_last)
                ref = traj.sample(k * T)
            q_law, ref_law = law(diff, q_meas, qd, qdd, ref)
            tau = ctrl.update(Measurement(q_law, qd, qdd, tau_last), ref_law)
            if not np.isfinite(tau).all():
                bad = ~np.all(np.isfinite(tau.reshape(B, n)), axis=-1)
                alive &= ~bad
                tau = np.where(bad[:, None], 0.0, tau.reshape(B, n))
            if pending:
                pending.append(np.reshape(tau, (B, n)))
                plant.apply(pending.popleft())
                tau_last = view(plant.actuate(np.reshape(tau, (B, n))))
            else:
                plant.apply(tau)
                tau_last = view(plant.tau).copy()
            e_true = ref.q - plant.q
            self._account(k, acc, series, ref, e_true, tau_last)
            plant.advance()
            if np.isfinite(plant.x).all() and np.abs(e_true).max() <= lim:
                continue
            if not self._diverged(e_true, lim, alive):
                acc.truncate(k + 1)
                break
        return StudyResult(np.arange(K) * T, acc.finish(alive), series, self.controller, self.gain_name)

    def _account(self, k: int, acc: _Metrics, series: dict[str, np.ndarray], ref, e_true: np.ndarray,
                 tau_last: np.ndarray) -> None:
        """The step's metrics, and its row of the series where recording."""
        plant = self.plant
        internals = self.ctrl.internals
        gain = internals.get(self.gain_name) if self.gain_name else None
        acc.add(k, e_true, tau_last, gain, internals.get("u_hat"))
        n_true = plant.lumped_n(self.mbar) if (self.record or "nhat" in internals) else None
        if self.record:
            s = series
            s["q"][k], s["qd"][k] = plant.q, plant.qd
            s["ref"][k], s["dref"][k] = ref.q, ref.dq
            s["e"][k], s["tau"][k] = e_true, tau_last
            s["nhat"][k] = internals.get("nhat", np.nan)
            s["n_true"][k] = n_true
            s["gain"][k] = np.nan if gain is None else gain
            s["u_hat"][k] = internals.get("u_hat", np.nan)
            s["ed"][k] = internals.get("ed", np.nan)
            s["ed_singular"][k] = internals.get("ed_singular", np.nan)
        if "nhat" in internals:
            acc.add_nerr(n_true - internals["nhat"])

    def _diverged(self, e_true: np.ndarray, lim: float, alive: np.ndarray) -> bool:
        """Rows that left the finite or the error bound stop counting; False when none is left."""
        plant = self.plant
        big = np.any(~np.isfinite(plant.x), axis=1) | np.any(np.abs(e_true) > lim, axis=1)
        alive &= ~big
        if not np.any(alive):
            return False
        if np.any(big):
            # Keep diverged rows finite so they cannot poison the batch's arithmetic.
            plant.x[big] = np.nan_to_num(plant.x[big], nan=0.0, posinf=0.0, neginf=0.0)
        return True


class _Metrics:
    """Streaming metrics, so batched sweeps need no time series in memory."""

    def __init__(self, B: int, n: int, K: int, T: float):
        self.k1 = settle_cycles(T)
        self.sum2 = np.zeros((B, n))
        self.sum2_after = np.zeros((B, n))
        self.maxe = np.zeros((B, n))
        self.maxe_after = np.zeros((B, n))
        self.taumax = np.zeros((B, n))
        self.gmax = np.full((B, n), -np.inf)
        self.gfinal = np.full((B, n), np.nan)
        self.uhat = np.zeros((B, n))
        self.nerr = np.zeros((B, n))
        self.count = K
        self.has_gain = self.has_uhat = self.has_nerr = False

    def add(self, k, e, tau, gain, u_hat):
        shape = self.sum2.shape
        tau = tau.reshape(shape)
        gain = None if gain is None else gain.reshape(shape)
        u_hat = None if u_hat is None else u_hat.reshape(shape)
        ae = np.abs(e)
        self.sum2 += e * e
        np.maximum(self.maxe, ae, out=self.maxe)
        if k >= self.k1:
            self.sum2_after += e * e
            np.maximum(self.maxe_after, ae, out=self.maxe_after)
        np.maximum(self.taumax, np.abs(tau), out=self.taumax)
        if gain is not None:
            self.has_gain = True
            np.maximum(self.gmax, gain, out=self.gmax)
            self.gfinal = np.array(gain, copy=True)
        if u_hat is not None:
            self.has_uhat = True
            np.maximum(self.uhat, np.abs(u_hat), out=self.uhat)

    def add_nerr(self, d):
        self.has_nerr = True
        np.maximum(self.nerr, np.abs(d).reshape(self.nerr.shape), out=self.nerr)

    def truncate(self, k):
        self.count = k

    def finish(self, alive) -> list[dict[str, Any]]:
        K = max(self.count, 1)
        Ka = max(self.count - self.k1, 1)
        deg = 180.0 / math.pi
        out = []
        for b in range(self.sum2.shape[0]):
            div = not bool(alive[b])
            m = {
                "rms_deg": (np.sqrt(self.sum2[b] / K) * deg).tolist(),
                "max_deg": (self.maxe[b] * deg).tolist(),
                "rms_deg_after_1s": (np.sqrt(self.sum2_after[b] / Ka) * deg).tolist(),
                "max_deg_after_1s": (self.maxe_after[b] * deg).tolist(),
                "tau_max": self.taumax[b].tolist(),
                "gain_final": self.gfinal[b].tolist() if self.has_gain else None,
                "gain_max": self.gmax[b].tolist() if self.has_gain else None,
                "u_hat_max": self.uhat[b].tolist() if self.has_uhat else None,
                "n_err_max": self.nerr[b].tolist() if self.has_nerr else None,
                "diverged": div,
            }
            if div:
                for key in ("rms_deg", "max_deg", "rms_deg_after_1s", "max_deg_after_1s"):
                    m[key] = [math.inf] * len(m[key])
            out.append(m)
        return out


def with_overrides(run: RunConfig, overrides: dict[str, Any]) -> RunConfig:
    """A copy of `run` with dotted keys replaced (robot.plant.cable.stiffness, controller.gains.kp, ...).

    Values are re-validated through the same builders as files, so a sweep can never run
    a configuration that `cdr-rt check` would refuse.
    """

    return load_run_data(run_to_plain(run), overrides, sources=run.sources)
