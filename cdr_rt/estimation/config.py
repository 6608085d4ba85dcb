"""The controller file's `estimation:` section: which estimator, its filters and options.

Pure data (the estimators are `cdr_rt.estimation.registry.make_estimator`'s): `method` names one
of `filters` (backward differences, each optionally low-passed, cdr_rt.estimation.filters),
`kalman`, `eso`, `levant` (each with its literature in its module; the first two can take the
applied torque as a known input, tau = Mbar qdd + N, eq 4); `motor_encoder.fuse` puts the joint and
motor encoders' complementary fusion ahead of any of them (cdr_rt.estimation.fused); `predict`
feeds the law the state at the instant its torque acts (cdr_rt.estimation.predict). Every method
re-seeds rather than differentiates across a long gap (dt > max_gap_periods T): see
cdr_rt/estimation/base.py.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from cdr_rt.estimation.eso import ESOConfig
from cdr_rt.estimation.fused import MotorEncoderConfig
from cdr_rt.estimation.kalman import KalmanConfig
from cdr_rt.estimation.levant import LevantConfig
from cdr_rt.schema import in_range, positive, spec

METHODS = ("filters", "kalman", "eso", "levant")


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
