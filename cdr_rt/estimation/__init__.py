"""The state estimate (qd, qdd) the laws use, from the encoders and the applied torque.

`config` holds the configuration, `registry.make_estimator` builds the estimator it names; every
estimator is a `base.KernelEstimator` (one compiled step, plain Python without numba), one module
each: backward differences and low-pass filters (`filters`), Kalman, ESO, Levant, the encoders'
fusion ahead of any of them (`fused`) and the feedback-delay predictor (`predict`).
"""

from cdr_rt.estimation.base import HAVE_NUMBA, KernelEstimator, compiled
from cdr_rt.estimation.config import METHODS, EstimationConfig, FilterConfig
from cdr_rt.estimation.eso import ESOConfig, ExtendedStateObserver
from cdr_rt.estimation.filters import Differentiator, LowPass
from cdr_rt.estimation.fused import MotorEncoderConfig, MotorFusion
from cdr_rt.estimation.kalman import KalmanConfig, KalmanFilter
from cdr_rt.estimation.levant import LevantConfig, LevantDifferentiator
from cdr_rt.estimation.registry import make_estimator

__all__ = ["HAVE_NUMBA", "METHODS", "Differentiator", "ESOConfig", "EstimationConfig", "ExtendedStateObserver",
           "FilterConfig", "KalmanConfig", "KalmanFilter", "KernelEstimator", "LevantConfig",
           "LevantDifferentiator", "LowPass", "MotorEncoderConfig", "MotorFusion", "compiled", "make_estimator"]
