"""The state estimate (qd, qdd) the laws use, from the encoder and the applied torque.

Pure math on arrays shaped (..., n_joints); the period is a parameter, never a clock (each
sample's own dt is an argument). `make_estimator` builds the one the configuration names:

- `filters` (default): backward differences, each optionally low-passed (`Differentiator`). The
  TDE estimate Nhat (eq 18) uses the encoder's second difference, which multiplies quantization
  by 1/T^2 (a 17-bit encoder at 1 kHz gives steps of ~48 rad/s^2); the paper notes a small Mbar
  or a low-pass filter suppress it, and where the filter sits (on qd/qdd, or on Nhat as a whole)
  matters, so both are offered.
- `kalman`, `eso`, `levant`: a Kalman filter, a linear extended-state observer, Levant's robust
  exact differentiator (cdr_rt.estimation, each with its literature); the first two can take the
  applied torque as a known input (tau = Mbar qdd + N, eq 4).
- `motor_encoder.fuse` (any method): the position the method runs on is the joint and motor
  encoders' complementary fusion (cdr_rt.estimation.fused), where the drive reports both.

Every method re-seeds rather than differentiates across a long gap (dt > max_gap_periods T):
position at the new sample, velocity the mean over the gap, acceleration zero (a torque-driven
observer keeps its estimate of N); see cdr_rt/estimation/base.py.
"""

from __future__ import annotations

import importlib.util
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from cdr_rt.estimation.base import KernelEstimator
from cdr_rt.estimation.eso import ESOConfig, ExtendedStateObserver
from cdr_rt.estimation.filters import FilterKernel
from cdr_rt.estimation.fused import MotorEncoderConfig, MotorFusion
from cdr_rt.estimation.kalman import KalmanConfig, KalmanFilter
from cdr_rt.estimation.levant import LevantConfig, LevantDifferentiator
from cdr_rt.schema import in_range, positive, spec

METHODS = ("filters", "kalman", "eso", "levant")
HAVE_NUMBA = importlib.util.find_spec("numba") is not None   # the `sim` extra: compiled estimators


@dataclass(frozen=True)
class FilterConfig:
    """A low-pass filter: order 0 (off), 1 (first order) or 2 (Butterworth biquad)."""

    order: Literal[0, 1, 2] = spec(0, doc="0 = no filter, 1 = first order, 2 = second order")
    cutoff_hz: float = spec(100.0, positive(), doc="-3 dB frequency in Hz (below Nyquist)")
    damping: float = spec(math.sqrt(0.5), in_range(0, None),
                          doc="second-order damping ratio (0.707 = Butterworth)")


@dataclass(frozen=True)
class EstimationConfig:
    """The controller file's `estimation:` section: how qd and qdd are estimated, and the TDE's options."""

    method: Literal["filters", "kalman", "eso", "levant"] = spec(
        "filters", doc="filters = backward differences + low-pass filters; kalman = Kalman filter; "
                       "eso = extended-state observer; levant = Levant's robust exact differentiator")
    velocity_filter: FilterConfig = spec(FilterConfig(), doc="low-pass on the velocity difference (method: filters)")
    acceleration_filter: FilterConfig = spec(FilterConfig(),
                                             doc="low-pass on the acceleration difference (method: filters)")
    nhat_filter: FilterConfig = spec(FilterConfig(), doc="low-pass on the TDE estimate Nhat as a whole")
    tde_delay: int = spec(1, (lambda v: v >= 1, "must be >= 1 period"),
                          doc="TDE delay L in control periods (eq 18)")
    kalman: KalmanConfig = spec(KalmanConfig(), doc="options of method: kalman")
    eso: ESOConfig = spec(ESOConfig(), doc="options of method: eso")
    levant: LevantConfig = spec(LevantConfig(), doc="options of method: levant")
    max_gap_periods: float = spec(10.0, (lambda v: v >= 1.0, "must be >= 1 period"),
                                  doc="a sample later than this many periods re-seeds the estimate instead of "
                                      "differentiating across the gap")
    torque_delay: int = spec(0, (lambda v: v >= 0, "must be >= 0"),
                             doc="samples by which the position lags the torque passed with it (a delayed sensor, "
                                 "drive feedback one cycle old): a torque-driven observer delays its input by this")
    motor_encoder: MotorEncoderConfig = spec(MotorEncoderConfig(),
                                             doc="fuse the drive's motor encoder into the position the method runs "
                                                 "on (cdr_rt.estimation.fused, a complementary filter)")
    predict: bool = spec(False, doc="feed the law the state and reference at the instant its torque acts (the "
                                    "drives' known sample-to-torque delay), predicted from the estimate "
                                    "(cdr_rt.estimation.predict); false = the state of the sample")

    def check(self, err) -> None:
        if self.method != "filters":
            for name in ("velocity_filter", "acceleration_filter"):
                if getattr(self, name).order:
                    err(f"{name}.order", f"applies to method: filters only, the method is {self.method!r}")

    def check_period(self, period: float, err) -> None:
        nyq = 0.5 / period
        if self.motor_encoder.fuse and max(np.atleast_1d(self.motor_encoder.crossover_hz)) >= nyq:
            err("motor_encoder.crossover_hz", f"must be below the Nyquist frequency {nyq:g} Hz of the {period:g} s "
                                              f"period, got {self.motor_encoder.crossover_hz}")
        for name in ("velocity_filter", "acceleration_filter", "nhat_filter"):
            f: FilterConfig = getattr(self, name)
            if f.order and f.cutoff_hz >= nyq:
                err(f"{name}.cutoff_hz",
                    f"must be below the Nyquist frequency {nyq:g} Hz of the {period:g} s period, got {f.cutoff_hz:g}")
        for name in ("kalman", "eso"):
            bw = getattr(self, name).bandwidth_hz
            if self.method == name and max(bw) >= nyq:
                err(f"{name}.bandwidth_hz",
                    f"must be below the Nyquist frequency {nyq:g} Hz of the {period:g} s period, got {max(bw):g}")


class LowPass:
    """Discrete low-pass filter, state per element; order 1 exact-pole, order 2 bilinear biquad."""

    def __init__(self, cfg: FilterConfig, period: float):
        self.order = cfg.order
        self._y: np.ndarray | None = None
        if cfg.order == 1:
            self.alpha = 1.0 - math.exp(-2.0 * math.pi * cfg.cutoff_hz * period)
        elif cfg.order == 2:
            # Bilinear transform with frequency prewarping, so the cutoff is where configured.
            wc = 2.0 / period * math.tan(math.pi * cfg.cutoff_hz * period)
            k = 2.0 / period
            z = cfg.damping
            a0 = k * k + 2 * z * wc * k + wc * wc
            self.b = np.array([wc * wc, 2 * wc * wc, wc * wc]) / a0
            self.a1 = (2 * wc * wc - 2 * k * k) / a0
            self.a2 = (k * k - 2 * z * wc * k + wc * wc) / a0

    def reset(self, x: np.ndarray) -> None:
        """Start at steady state on x (no start-up transient)."""
        x = np.asarray(x, dtype=float)
        if self.order == 1:
            self._y = x.copy()
        elif self.order == 2:
            # Direct form II transposed states at steady state for constant input x.
            b0, b1, b2 = self.b
            self._y = x.copy()
            self._z1 = x * (1.0 - b0)
            self._z2 = x * (b2 - self.a2)

    def state(self) -> dict:
        """The filter's state, for a dry run that must leave no trace (bumpless starts)."""
        return {k: (v.copy() if isinstance(v, np.ndarray) else v)
                for k, v in vars(self).items() if k in ("_y", "_z1", "_z2")}

    def restore(self, st: dict) -> None:
        for k, v in st.items():
            setattr(self, k, v)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if self.order == 0:
            return x
        if self._y is None:
            self.reset(x)
            assert self._y is not None
            return self._y.copy()
        if self.order == 1:
            y = self._y
            y += self.alpha * (x - y)
            return y.copy()
        b0, b1, b2 = self.b
        y = b0 * x + self._z1
        self._z1 = b1 * x - self.a1 * y + self._z2
        self._z2 = b2 * x - self.a2 * y
        self._y = y
        return y


class Differentiator:
    """`method: filters`: backward differences of the encoder position, each optionally low-passed.

    qd = LPF_v((q_k - q_{k-1}) / dt) and qdd = LPF_a((qd_k - qd_{k-1}) / dt). With both
    filters off, qdd is the paper's (q(t) - 2 q(t-T) + q(t-2T)) / T^2 of eq (18). Across a long
    gap (dt > max_gap_periods T) a joint is re-seeded: qd = (q_k - q_{k-1}) / dt, the mean over
    the gap, qdd = 0, its filters reset there (a difference across the gap is not an acceleration).
    """

    fuses_motor = False

    def observe_motor(self, q_motor, fresh=None) -> None:
        """Only a fusing estimator (fuses_motor) takes the motor encoder."""
        raise TypeError(f"{type(self).__name__} does not fuse a motor encoder")

    def __init__(self, cfg: EstimationConfig, period: float):
        self.period = period
        self.max_gap = cfg.max_gap_periods * period
        self.vel_filter = LowPass(cfg.velocity_filter, period)
        self.acc_filter = LowPass(cfg.acceleration_filter, period)
        self._q: np.ndarray | None = None
        self._qd: np.ndarray | None = None
        self.q: np.ndarray | None = None        # the position estimate: here, the last sample

    def reset(self, q: np.ndarray, qd: np.ndarray | None = None, qdd: np.ndarray | None = None) -> None:
        """Start from a known state (e.g. a measured hold), so the first differences are not steps."""
        q = np.array(q, dtype=float)
        qd = np.zeros_like(q) if qd is None else np.array(qd, dtype=float) + 0 * q
        qdd = np.zeros_like(q) if qdd is None else np.array(qdd, dtype=float) + 0 * q
        self._q = q.copy()
        self._qd = qd.copy()
        self.q = self._q
        self.vel_filter.reset(qd)
        self.acc_filter.reset(qdd)
        self.qd, self.qdd = qd, qdd

    def update(self, q: np.ndarray, dt: np.ndarray | float | None = None,
               tau: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """dt: the measured time since the last sample (per joint), where it differs from T.
        tau: the torque applied over the last interval (unused here; torque-driven observers use it)."""
        if self._q is None:
            self.reset(q)
            return self.qd, self.qdd
        inv_t: float | np.ndarray
        if dt is None:
            inv_t = 1.0 / self.period
        else:
            dt = np.asarray(dt, dtype=float)
            dt = np.where((dt > 0) & np.isfinite(dt), dt, self.period)
            if np.any(dt > self.max_gap):
                return self._reseed(np.array(q, dtype=float), dt)
            inv_t = 1.0 / dt
        qd = self.vel_filter((q - self._q) * inv_t)
        qdd = self.acc_filter((qd - self._qd) * inv_t)
        self._q = self.q = np.array(q, dtype=float)
        self._qd = qd
        self.qd, self.qdd = qd, qdd
        return qd, qdd

    def _reseed(self, q: np.ndarray, dt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Some joints' samples come after a long gap: those restart, the others step as usual."""
        gap = np.broadcast_to(dt > self.max_gap, q.shape)
        inv_t = 1.0 / np.broadcast_to(np.where(dt > self.max_gap, self.period, dt), q.shape)
        qd = self.vel_filter((q - self._q) * inv_t)
        qdd = self.acc_filter((qd - self._qd) * inv_t)
        qd_gap = (q - self._q) / np.broadcast_to(dt, q.shape)
        qd = np.where(gap, qd_gap, qd)
        qdd = np.where(gap, 0.0, qdd)
        # restart the gap joints' filters at the re-seeded values, keep the others' new state
        for f, x in ((self.vel_filter, qd), (self.acc_filter, qdd)):
            if f.order:
                new = f.state()
                f.reset(x)
                seeded = f.state()
                f.restore({k: np.where(gap, seeded[k], new[k]) for k in new})
        self._q = self.q = q
        self._qd = qd
        self.qd, self.qdd = qd, qdd
        return qd, qdd


Estimator = Differentiator | KernelEstimator | MotorFusion


def make_estimator(cfg: EstimationConfig, period: float, mbar: np.ndarray | None = None) -> Estimator:
    """The state estimator the configuration names (the loop and the study build it here).

    mbar: the controller's TDE inertia gain per joint (..., n), for estimators that use the
    applied torque as an input (tau = Mbar qdd + N, eq 4); None where the law has no Mbar
    (a torque-driven observer then refuses to start, naming the key).
    Every estimator: reset(q, qd=None, qdd=None); update(q, dt=None, tau=None) -> (qd, qdd);
    .qd, .qdd the last estimate; .q its position estimate at the current instant (the last sample
    for `filters`; the filtered sample carried over `torque_delay` intervals for the others);
    .fuses_motor True where it takes the motor encoder beside the sample (`motor_encoder.fuse`:
    then observe_motor(q_motor, fresh) before each update).
    """
    est = _make(cfg, period, mbar)
    if cfg.motor_encoder.fuse:
        return MotorFusion(est, cfg.motor_encoder, period)
    return est


def _make(cfg: EstimationConfig, period: float, mbar: np.ndarray | None) -> Estimator:
    gap, delay = cfg.max_gap_periods, cfg.torque_delay
    if cfg.method == "kalman":
        return KalmanFilter(cfg.kalman, period, gap, delay, mbar)
    if cfg.method == "eso":
        return ExtendedStateObserver(cfg.eso, period, gap, delay, mbar)
    if cfg.method == "levant":
        return LevantDifferentiator(cfg.levant, period, gap, delay, mbar)
    if HAVE_NUMBA:                      # the same math, one compiled call (estimators.filters)
        return FilterKernel(cfg, period, gap)
    return Differentiator(cfg, period)
