"""Joint and motor encoder in one position, ahead of any estimator: a complementary filter.

A cable-driven joint has two encoders (drivers.cia402: 0x60E4:1 after the cable, 0x6064 before
it): the joint encoder q_j measures the joint itself but coarsely (17 bits per joint turn), the
motor encoder q_m = phi (at the joint side, motor / gear) is gear times finer but differs from the
joint by the cable's deflection d = phi - q, which follows the torque (tau / KP at rest; the paper's
robot, eq 1: 0.5 mrad under gravity). Their difference q_j - q_m = -d + the joint encoder's
quantisation: low-passed, it keeps the deflection (slow: it follows the torque and the motion) and
drops most of the quantisation (white, up to Nyquist). So

    q_f = q_m + LPF(q_j - q_m)

is the joint encoder below the crossover frequency (absolute, no deflection) and the motor
encoder's increments above it, the complementary filter of two sensors with complementary noise
(LPF + HPF = 1; [Higgins 1975] shows it is the steady-state Kalman filter for a random-walk
difference between the sensors). The estimator the configuration names (filters, kalman, ...)
then runs on q_f instead of q_j: its velocity and acceleration get the motor encoder's resolution
at high frequency. What is not modelled: the deflection's own fast part (the cable's oscillation,
the motor moving ahead of the joint under a torque step; for the two-mass model of an elastic
joint see [De Luca & Book 2016]) passes into q_f above the crossover as if it were the joint's
motion. A first-order LPF per joint, exact-pole at each sample's own dt, one compiled step per
sample (as the estimators').

Where no motor encoder reading is there (nan: the drive does not report one, a robot without
`driver.cia402.other_encoder_mapped`), a joint runs on its joint encoder alone; it starts fusing at
its first reading, its LPF seeded at the difference then (no transient).

[Higgins 1975] W. T. Higgins, "A comparison of complementary and Kalman filtering", IEEE Trans.
    Aerosp. Electron. Syst. AES-11(3):321-325, 1975.
[De Luca & Book 2016] A. De Luca, W. Book, "Robots with flexible elements", in Springer Handbook of
    Robotics, 2nd ed., B. Siciliano, O. Khatib (eds.), ch. 11, Springer, 2016.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from cdr_rt.estimation.base import KernelEstimator, compiled, per_joint
from cdr_rt.schema import Vec, positive, spec

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MotorEncoderConfig:
    """The estimation section's `motor_encoder:`: fuse the motor encoder into the position."""

    fuse: bool = spec(False, doc="fuse the motor encoder (CycleRecord.q_motor, the drive's other encoder) into "
                                 "the position the estimator runs on: q = q_m + LPF(q_joint - q_m); needs the drive "
                                 "to report it (CiA 402: driver.cia402.other_encoder_mapped: true)")
    crossover_hz: Vec = spec(20.0, positive(),
                             doc="crossover of the complementary filter per joint [Hz]: the joint encoder below, the "
                                 "motor encoder's increments above (the deflection's changes faster than this pass "
                                 "as joint motion)")


def _flat(a, shape: tuple[int, ...], dtype) -> np.ndarray:
    """a as a flat, C-contiguous, writable array of dtype over `shape`: the kernel's one signature (a
    read-only broadcast view would make numba compile a second one, in the middle of a run)."""
    if type(a) is np.ndarray and a.dtype == dtype and a.shape == shape and a.flags.c_contiguous and a.flags.writeable:
        return a.reshape(-1)
    return np.array(np.broadcast_to(np.asarray(a, dtype=dtype), shape), dtype=dtype).reshape(-1)


def fuse_step(z, corr, w, q, qm, fresh, dt, period, max_gap, out):
    """One sample of the complementary filter per joint (flat arrays): z = LPF(q - qm) at the sample's
    own dt, seeded at the first reading and after a gap; out = qm + z, or q + the last correction."""
    for i in range(q.shape[0]):
        h = dt[i]
        if not (h > 0.0 and h < math.inf):
            h = period
        if fresh[i] and math.isfinite(qm[i]):
            d = q[i] - qm[i]
            if math.isnan(z[i]) or h > max_gap:
                z[i] = d
            else:
                z[i] += (1.0 - math.exp(-w[i] * h)) * (d - z[i])
            out[i] = qm[i] + z[i]
        else:
            out[i] = q[i] + corr[i]
        corr[i] = out[i] - q[i]


class MotorFusion:
    """A state estimator (cdr_rt.estimation.make_estimator's interface) whose input position is
    the joint and motor encoders' complementary fusion; `inner` does the rest.

    The motor encoder comes beside the sample: `observe_motor(q_motor, fresh)` before each
    `update` (the estimate stage passes the cycle record's q_motor and fresh flags)."""

    fuses_motor = True
    # the predictor advances the stage's sample over the whole horizon, whatever the inner estimator
    predict_from_sample = True
    CHECK_UPDATES = 100          # updates after which a joint that never had a motor reading is warned about

    def __init__(self, inner: KernelEstimator, cfg: MotorEncoderConfig, period: float):
        self.inner = inner
        self.cfg = cfg
        self.period = float(period)
        self.max_gap = inner.max_gap
        self._w = 2.0 * math.pi * np.asarray(cfg.crossover_hz, dtype=float)
        self._qm: np.ndarray | None = None       # the motor encoder with the coming sample (nan: none)
        self._fresh: np.ndarray | None = None
        self._z: np.ndarray | None = None        # LPF(q_joint - q_motor) per joint (nan: not fusing yet)
        self._corr: np.ndarray = np.zeros(0)     # the last q_f - q_joint per joint
        self._w_flat: np.ndarray = np.zeros(0)
        self._nominal = np.zeros(0)
        self._all = np.zeros(0, dtype=np.bool_)
        self._step = compiled(fuse_step)
        one, flag = np.zeros(1), np.ones(1, dtype=np.bool_)     # compile (or load) it now, not in the first cycle
        self._step(one.copy(), one.copy(), one + 1.0, one, one, flag, one + self.period, self.period, 1.0, one.copy())
        self._checks = 0
        self._seen = np.zeros(0, dtype=bool)

    # what the loop and the predictor read of an estimator
    @property
    def torque_delay(self) -> int:
        return self.inner.torque_delay

    @property
    def qd(self) -> np.ndarray:
        return self.inner.qd

    @property
    def qdd(self) -> np.ndarray:
        return self.inner.qdd

    @property
    def q(self) -> np.ndarray | None:
        return self.inner.q

    @property
    def position(self) -> np.ndarray | None:
        return self.inner.position

    def observe_motor(self, q_motor: np.ndarray, fresh: np.ndarray | None = None) -> None:
        """The motor encoder [rad, joint side] that comes with the next sample; `fresh`: which joints
        have a new sample this cycle (a stale joint's motor reading is not new either)."""
        self._qm = q_motor
        self._fresh = fresh

    def reset(self, q, qd=None, qdd=None) -> None:
        q = np.array(q, dtype=float)
        self._z = None                           # re-seeded at the next motor reading: q_f = q_joint there
        self.inner.reset(q, qd, qdd)

    def fuse(self, q: np.ndarray, dt) -> np.ndarray:
        """The fused position for joint sample q (dt: its spacing from the previous one, None = T).
        A joint without a new motor reading (none reported, or no fresh sample: the estimate stage
        extrapolated q) keeps the last correction q_f - q_j."""
        q = np.asarray(q, dtype=float)
        shape = q.shape
        if self._z is None or self._z.size != q.size:
            self._z = np.full(q.size, math.nan)
            self._corr = np.zeros(q.size)
            self._w_flat = per_joint(self._w, shape, "motor_encoder.crossover_hz")
            self._nominal = np.full(q.size, self.period)
            self._all = np.ones(q.size, dtype=np.bool_)
        if self._qm is None:
            return q
        qf = _flat(q, shape, np.float64)
        qm = _flat(self._qm, shape, np.float64)
        fresh = self._all if self._fresh is None else _flat(self._fresh, shape, np.bool_)
        dtf = self._nominal if dt is None else _flat(dt, shape, np.float64)
        out = np.empty(qf.size)
        self._step(self._z, self._corr, self._w_flat, qf, qm, fresh, dtf, self.period, self.max_gap, out)
        return out.reshape(shape)

    def update(self, q, dt=None, tau=None) -> tuple[np.ndarray, np.ndarray]:
        return self.inner.update(self._fused(q, dt), dt, tau)

    def advance(self, q: np.ndarray, dt: np.ndarray, tau: np.ndarray, qd_out: np.ndarray,
                qdd_out: np.ndarray) -> None:
        """`update` on flat float64 arrays into qd_out, qdd_out (KernelEstimator.advance)."""
        self.inner.advance(self._fused(q, dt), dt, tau, qd_out, qdd_out)

    def _fused(self, q, dt) -> np.ndarray:
        """`fuse`, once the motor encoder has been observed (refused before), warning once about a
        joint that never reports one."""
        if self._qm is None:
            # tuned for the fused position, the inner estimator on the joint encoder alone can be far
            # off its best (docs/accuracy.md): refuse rather than run it so
            raise RuntimeError("estimation.motor_encoder.fuse: no motor encoder reached the estimator (the estimate "
                               "stage must call observe_motor(rec.q_motor, rec.fresh) before each update; the "
                               "batched studies of cdr_rt.study.runner (margin, tune, compare) do not yet)")
        if self._checks < self.CHECK_UPDATES:          # a joint with no motor reading in its first updates
            self._checks += 1
            seen = np.isfinite(np.asarray(self._qm, dtype=float))
            self._seen = seen if self._seen.shape != seen.shape else self._seen | seen
            if self._checks == self.CHECK_UPDATES and not np.all(self._seen):
                missing = [int(i) for i in np.flatnonzero(~self._seen.reshape(-1))]
                log.warning("estimation.motor_encoder.fuse: joint(s) %s report no motor encoder (CiA 402: "
                            "driver.cia402.other_encoder_mapped: true; MIT, ODrive: none): the joint encoder alone "
                            "there", missing)
        return self.fuse(q, dt)


__all__ = ["MotorEncoderConfig", "MotorFusion"]
