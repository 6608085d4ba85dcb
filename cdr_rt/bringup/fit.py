"""Least-squares fit of one joint's equation of motion from a recorded motion (pure math, numpy).

Per joint, with the other joints held still, the torque at the joint is

    tau = J qdd + B qd + Fc sgn(qd) + K (q - q0) + c

J the effective inertia (cdr_rt.bringup.model), B the viscous damping (motor Dm plus link Fv),
Fc the Coulomb friction, K the local slope of gravity at the pose and c the torque that holds
the pose (gravity at q0).

The derivatives. Offline, so the filter is non-causal: both sides of the (linear) equation are
convolved with the same smooth kernel phi, and qd, qdd are central differences of the smoothed
position, i.e. the position convolved with phi' and phi'' (to O(T^2)): the modulating-function
method (Shinbrot, "On the analysis of linear and nonlinear systems", Trans. ASME 79, 1957;
Preisig & Rippin, "Theory and application of the modulating function method", Comput. Chem. Eng.
17(1), 1993), in which the derivatives fall on the kernel, not on the samples. Every term is
filtered alike, so none is biased. The kernel is a Hann window (a raised cosine): it and its
slope vanish at its ends, so phi'' has no edge spikes and an encoder's quantisation (a 17-bit
step is 48 urad, 48 rad/s^2 in a raw second difference at 1 kHz) is averaged away instead of
differentiated. A Savitzky-Golay smoother (a polynomial fitted over the window) does not do
this: its kernel jumps at its ends, the second difference of that jump passes the quantisation
noise into the acceleration regressor, and least squares with a noisy regressor underestimates
its coefficient (the errors-in-variables attenuation): the inertia came out 13-34 % low on the
shipped 17-bit encoder. The window (WINDOW_S, 81 ms: -3 dB at 8.8 Hz) passes the jog's motion
and most of identify's chirp (its 10 Hz top at -4 dB: less information there, no bias); a wider
one lets the friction and damping terms drift, a narrower one passes more quantisation (docs/
bringup.md has the comparison). The fit reports the width and its -3 dB frequency.

The torque the loop sends acts later than the sample it was computed from (the drive applies it
at the next SYNC, or when the command arrives): the fit tries delays of a fraction of a period
up to a few periods and keeps the one with the smallest residual. Samples near zero velocity
are left out (friction there is anywhere in the stiction band, not Fc sgn(qd)). Friction is
nonlinear: its regressor is the sign of the raw velocity, smoothed like the torque (a filter
does not commute with a switch).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

WINDOW_S = 0.081                # [s]: the smoothing kernel's width
WINDOW = 81                     # its samples at 1 kHz (window_samples)
STILL = 0.005                   # [rad/s]: slower than this, friction is not Fc sgn(qd)
PARAMS = ("inertia", "damping", "coulomb", "stiffness", "offset")


def window_samples(period: float) -> int:
    """The kernel's width in samples at this period (odd, at least 7)."""
    return max(7, int(round(WINDOW_S / period)) | 1)


def kernel(window: int = WINDOW) -> np.ndarray:
    """The smoothing kernel: a Hann window of `window` samples (its zero end points left out), unit gain."""
    if window % 2 == 0 or window < 3:
        raise ValueError(f"window must be odd and at least 3 samples, got {window}")
    k = np.hanning(window + 2)[1:-1]
    return k / k.sum()


def bandwidth_hz(window: int, period: float) -> float:
    """The kernel's -3 dB frequency [Hz] (what a fit with it sees of the motion)."""
    f = np.fft.rfftfreq(1 << 16, period)
    gain = np.abs(np.fft.rfft(kernel(window), 1 << 16))
    return float(f[np.argmax(gain < 1 / math.sqrt(2))])


def derivatives(x: np.ndarray, period: float, window: int = WINDOW) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x smoothed (the kernel), and that smoothed signal's first and second central differences, at
    samples h+1..K-h-2 (h = window // 2): x convolved with the kernel and (to O(T^2)) its derivatives."""
    xs = smooth(x, window)
    return (xs[1:-1], (xs[2:] - xs[:-2]) / (2 * period), (xs[2:] - 2 * xs[1:-1] + xs[:-2]) / period ** 2)


def smooth(x: np.ndarray, window: int = WINDOW) -> np.ndarray:
    return np.correlate(np.asarray(x, dtype=float), kernel(window), "valid")


def delayed(x: np.ndarray, lag: float) -> np.ndarray:
    """x shifted later by `lag` samples (linear interpolation; the first value held before the start)."""
    i = np.arange(len(x), dtype=float)
    return np.interp(i - lag, i, np.asarray(x, dtype=float))


@dataclass(frozen=True)
class JointFit:
    """The fitted parameters of one joint, with their standard errors and the fit's quality."""

    inertia: float          # J [kg m^2]
    damping: float          # B [N m s/rad]
    coulomb: float          # Fc [N m]
    stiffness: float        # K [N m/rad] (gravity's slope at the pose, plus any spring)
    offset: float           # c [N m] (the torque that holds the pose)
    stderr: tuple[float, ...]
    lag: float              # periods between the torque sent and the torque acting
    r2: float               # share of the torque's variance the model explains
    samples: int
    window: int = WINDOW    # the smoothing kernel's width [samples]
    bandwidth_hz: float = math.nan   # its -3 dB frequency: the fit sees the motion below it

    def se(self, name: str) -> float:
        return self.stderr[PARAMS.index(name)]

    def as_dict(self) -> dict:
        d = {p: getattr(self, p) for p in PARAMS}
        d.update({f"{p}_stderr": s for p, s in zip(PARAMS, self.stderr, strict=True)})
        d.update(lag_periods=self.lag, r2=self.r2, samples=self.samples, window_samples=self.window,
                 bandwidth_hz=self.bandwidth_hz)
        return d


def fit_joint(q: np.ndarray, tau: np.ndarray, period: float, q0: float, valid: np.ndarray | None = None,
              lags: np.ndarray | None = None, window: int | None = None, friction_scale: float = 0.0,
              still: float = STILL, drift: int = 2) -> JointFit:
    """Fit tau = J qdd + B qd + Fc sgn(qd) + K (q - q0) + c to one joint's samples (one per period).

    friction_scale > 0 takes the Coulomb term as Fc tanh(qd / friction_scale) (the robot file's
    friction model) instead of the sign, which matters where the largest accelerations come at
    velocity reversals (a jog). `drift` adds a polynomial in time of that degree beyond the constant
    (nuisance terms, not reported): a torque that varies slowly over the record, such as an external
    disturbance or the other joints' slow settling, is not mistaken for friction or damping.
    window: the kernel's width in samples (default: WINDOW_S at this period)."""
    window = window_samples(period) if window is None else window
    q = np.asarray(q, dtype=float)
    tau = np.asarray(tau, dtype=float)
    if len(q) != len(tau) or len(q) < 3 * window:
        raise ValueError(f"need at least {3 * window} samples of position and torque, got {len(q)} and {len(tau)}")
    qs, qd, qdd = derivatives(q, period, window)
    ok = np.abs(qd) > still
    if valid is not None:
        # a sample is usable only if its whole window is (a repeated or missing sample spoils it)
        bad = np.convolve(~np.asarray(valid, dtype=bool), np.ones(window + 2), "valid") > 0
        ok &= ~bad
    if ok.sum() < 20:
        raise ValueError(f"only {int(ok.sum())} usable samples (the joint hardly moved): excite it more")
    # friction switches at each reversal faster than the smoother: the regressor is the smoothed
    # switching of the raw velocity's sign (the filter of the torque applied to it), not the switching
    # of the smoothed velocity
    v = np.gradient(q, period)
    coulomb = smooth(np.tanh(v / friction_scale) if friction_scale > 0 else np.sign(v), window)[1:-1]
    # Legendre polynomials of time (zero mean over the record, so the constant keeps its meaning)
    slow = np.polynomial.legendre.legvander(np.linspace(-1.0, 1.0, len(qs)), drift)[:, 1:]
    x = np.column_stack([qdd, qd, coulomb, qs - q0, np.ones_like(qs), slow])[ok]
    best = None
    for lag in (np.arange(0.0, 3.01, 0.25) if lags is None else lags):
        y = smooth(delayed(tau, float(lag)), window)[1:-1][ok]
        theta, *_ = np.linalg.lstsq(x, y, rcond=None)
        rss = float(np.sum((y - x @ theta) ** 2))
        if best is None or rss < best[0]:
            best = (rss, float(lag), theta, y)
    assert best is not None
    rss, lag, theta, y = best
    n, p = x.shape
    var = rss / max(n - p, 1)
    cov = var * np.linalg.pinv(x.T @ x)
    se = tuple(float(s) for s in np.sqrt(np.maximum(np.diag(cov), 0.0)))
    tss = float(np.sum((y - y.mean()) ** 2))
    j, b, fc, k, c = (float(v) for v in theta[:5])
    return JointFit(j, b, fc, k, c, stderr=se[:5], lag=lag, r2=1.0 - rss / tss if tss > 0 else 0.0, samples=int(n),
                    window=window, bandwidth_hz=bandwidth_hz(window, period))


__all__ = ["JointFit", "PARAMS", "STILL", "WINDOW", "WINDOW_S", "bandwidth_hz", "delayed", "derivatives", "fit_joint",
           "kernel", "smooth", "window_samples"]
