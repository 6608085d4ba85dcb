"""Model-based state estimators behind `make_estimator` (cdr_rt.estimation): Kalman, ESO, Levant;
and the joint and motor encoders' fusion ahead of any of them (.fused).

The "filters" method (backward differences and low-pass filters) lives in cdr_rt.estimation, and,
compiled, in .filters.
"""

from .base import KernelEstimator, compiled
from .eso import ESOConfig, ExtendedStateObserver
from .filters import FilterKernel
from .fused import MotorEncoderConfig, MotorFusion
from .kalman import KalmanConfig, KalmanFilter
from .levant import LevantConfig, LevantDifferentiator

__all__ = ["ESOConfig", "ExtendedStateObserver", "FilterKernel", "KalmanConfig", "KalmanFilter", "KernelEstimator",
           "LevantConfig", "LevantDifferentiator", "MotorEncoderConfig", "MotorFusion", "compiled"]
