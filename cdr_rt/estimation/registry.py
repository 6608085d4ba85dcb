"""The one registry of estimators: `make_estimator` builds the one a configuration names."""

from __future__ import annotations

import numpy as np

from cdr_rt.estimation.base import KernelEstimator
from cdr_rt.estimation.config import EstimationConfig
from cdr_rt.estimation.eso import ExtendedStateObserver
from cdr_rt.estimation.filters import Differentiator
from cdr_rt.estimation.fused import MotorFusion
from cdr_rt.estimation.kalman import KalmanFilter
from cdr_rt.estimation.levant import LevantDifferentiator

Estimator = KernelEstimator | MotorFusion

# method -> its class, each built as cls(section, period, max_gap_periods, torque_delay, mbar)
MODELS: dict[str, type] = {"kalman": KalmanFilter, "eso": ExtendedStateObserver, "levant": LevantDifferentiator}


def make_estimator(cfg: EstimationConfig, period: float, mbar: np.ndarray | None = None) -> Estimator:
    """The state estimator the configuration names (the loop and the study build it here).

    mbar: the controller's TDE inertia gain per joint (..., n), for estimators that use the
    applied torque as an input (tau = Mbar qdd + N, eq 4); None where the law has no Mbar
    (a torque-driven observer then refuses to start, naming the key).
    Every estimator: reset(q, qd=None, qdd=None); update(q, dt=None, tau=None) -> (qd, qdd);
    advance(q, dt, tau, qd_out, qdd_out), the same on flat float64 arrays written in place (the
    control loop's); .qd, .qdd the last estimate; .position its position estimate at the current
    instant (the last sample for `filters`; the filtered sample carried over `torque_delay`
    intervals for the others; a view until the next update), .q a copy of it;
    .fuses_motor True where it takes the motor encoder beside the sample (`motor_encoder.fuse`:
    then observe_motor(q_motor, fresh) before each update).
    """
    est: KernelEstimator
    if cfg.method in MODELS:
        est = MODELS[cfg.method](getattr(cfg, cfg.method), period, cfg.max_gap_periods, cfg.torque_delay, mbar)
    else:
        est = Differentiator(cfg, period)
    if cfg.motor_encoder.fuse:
        return MotorFusion(est, cfg.motor_encoder, period)
    return est
