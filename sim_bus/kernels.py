"""The plant's inner loop: fixed-step RK4 of motor (1) + cable (3) + rigid links (2).

One implementation, written as scalar loops over the batch, so numba (the `sim`
extra) compiles it to machine code; without numba the same functions run as plain
Python (correct, slower: a warning says so once). The stiff cable (KD over a small
link inertia, |lambda| ~ 4e3 1/s here) is why the sub-step is T/5 by default.

Link models (eq 2), chosen by `model`:
  MODEL_2R:     vertical planar 2-link arm; link params [a, b, d, G1, G2]
                M = [[a + 2b c2, d + b c2], [d + b c2, d]], C qd and g(q) of control_law.md
  MODEL_SINGLE: one joint: M = a, g = G1 cos q
"""

from __future__ import annotations

import logging
import math


try:  # pragma: no cover - exercised implicitly by which path runs
    from numba import njit, prange

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    HAVE_NUMBA = False
    prange = range

    def njit(*args, **kwargs):
        if args and callable(args[0]):
            return args[0]
        return lambda f: f

log = logging.getLogger(__name__)
if not HAVE_NUMBA:  # pragma: no cover
    log.warning("numba is not installed: the simulator runs in plain Python (install the 'sim' extra)")

MODEL_2R = 0
MODEL_SINGLE = 1


@njit(cache=True, fastmath=False)
def _deriv2(phi0, phi1, w0, w1, q0, q1, v0, v1, tau0, tau1, td0, td1, jp, lk, b):
    """Derivatives for 2 joints. jp[b, k, j]: 0 I, 1 Dm, 2 KP, 3 KD, 4 Fv, 5 Fc; lk[b]: link params."""
    tj0 = jp[b, 3, 0] * (w0 - v0) + jp[b, 2, 0] * (phi0 - q0)          # (3)
    tj1 = jp[b, 3, 1] * (w1 - v1) + jp[b, 2, 1] * (phi1 - q1)
    a0 = (tau0 - jp[b, 1, 0] * w0 - tj0) / jp[b, 0, 0]                 # (1)
    a1 = (tau1 - jp[b, 1, 1] * w1 - tj1) / jp[b, 0, 1]
    vs = lk[b, 5]
    f0 = jp[b, 4, 0] * v0 + jp[b, 5, 0] * math.tanh(v0 / vs)
    f1 = jp[b, 4, 1] * v1 + jp[b, 5, 1] * math.tanh(v1 / vs)
    A, B, D, G1, G2 = lk[b, 0], lk[b, 1], lk[b, 2], lk[b, 3], lk[b, 4]
    c2 = math.cos(q1)
    s2 = math.sin(q1)
    c12 = math.cos(q0 + q1)
    m00 = A + 2.0 * B * c2
    m01 = D + B * c2
    m11 = D
    h0 = -B * s2 * v1 * v0 - B * s2 * (v0 + v1) * v1 + (G1 * math.cos(q0) + G2 * c12)   # C qd + g
    h1 = B * s2 * v0 * v0 + G2 * c12
    r0 = tj0 - h0 - f0 - td0                                           # (2)
    r1 = tj1 - h1 - f1 - td1
    det = m00 * m11 - m01 * m01
    qa0 = (m11 * r0 - m01 * r1) / det
    qa1 = (m00 * r1 - m01 * r0) / det
    return w0, w1, a0, a1, v0, v1, qa0, qa1


@njit(cache=True, fastmath=False)
def _deriv1(phi0, w0, q0, v0, tau0, td0, jp, lk, b):
    tj0 = jp[b, 3, 0] * (w0 - v0) + jp[b, 2, 0] * (phi0 - q0)
    a0 = (tau0 - jp[b, 1, 0] * w0 - tj0) / jp[b, 0, 0]
    f0 = jp[b, 4, 0] * v0 + jp[b, 5, 0] * math.tanh(v0 / lk[b, 5])
    qa0 = (tj0 - lk[b, 3] * math.cos(q0) - f0 - td0) / lk[b, 0]
    return w0, a0, v0, qa0


@njit(cache=True, parallel=False)
def rk4_period(x, tau, dist, t0, h, nsub, jp, lk, model):
    """Advance x (B, 4n: phi, phid, q, qd) by nsub RK4 steps of h, torque held (ZOH).

    dist (B, 3, n): amplitude, angular frequency, phase of tau_d = A sin(w t + ph).
    """
    nb = x.shape[0]
    for b in prange(nb):
        t = t0
        if model == MODEL_2R:
            p0, p1, w0, w1, q0, q1, v0, v1 = x[b, 0], x[b, 1], x[b, 2], x[b, 3], x[b, 4], x[b, 5], x[b, 6], x[b, 7]
            u0, u1 = tau[b, 0], tau[b, 1]
            for _ in range(nsub):
                tm = t + 0.5 * h
                te = t + h
                d00 = dist[b, 0, 0] * math.sin(dist[b, 1, 0] * t + dist[b, 2, 0])
                d01 = dist[b, 0, 1] * math.sin(dist[b, 1, 1] * t + dist[b, 2, 1])
                d10 = dist[b, 0, 0] * math.sin(dist[b, 1, 0] * tm + dist[b, 2, 0])
                d11 = dist[b, 0, 1] * math.sin(dist[b, 1, 1] * tm + dist[b, 2, 1])
                d20 = dist[b, 0, 0] * math.sin(dist[b, 1, 0] * te + dist[b, 2, 0])
                d21 = dist[b, 0, 1] * math.sin(dist[b, 1, 1] * te + dist[b, 2, 1])
                k1 = _deriv2(p0, p1, w0, w1, q0, q1, v0, v1, u0, u1, d00, d01, jp, lk, b)
                hh = 0.5 * h
                k2 = _deriv2(p0 + hh * k1[0], p1 + hh * k1[1], w0 + hh * k1[2], w1 + hh * k1[3],
                             q0 + hh * k1[4], q1 + hh * k1[5], v0 + hh * k1[6], v1 + hh * k1[7],
                             u0, u1, d10, d11, jp, lk, b)
                k3 = _deriv2(p0 + hh * k2[0], p1 + hh * k2[1], w0 + hh * k2[2], w1 + hh * k2[3],
                             q0 + hh * k2[4], q1 + hh * k2[5], v0 + hh * k2[6], v1 + hh * k2[7],
                             u0, u1, d10, d11, jp, lk, b)
                k4 = _deriv2(p0 + h * k3[0], p1 + h * k3[1], w0 + h * k3[2], w1 + h * k3[3],
                             q0 + h * k3[4], q1 + h * k3[5], v0 + h * k3[6], v1 + h * k3[7],
                             u0, u1, d20, d21, jp, lk, b)
                s = h / 6.0
                p0 += s * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0])
                p1 += s * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
                w0 += s * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2])
                w1 += s * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3])
                q0 += s * (k1[4] + 2.0 * k2[4] + 2.0 * k3[4] + k4[4])
                q1 += s * (k1[5] + 2.0 * k2[5] + 2.0 * k3[5] + k4[5])
                v0 += s * (k1[6] + 2.0 * k2[6] + 2.0 * k3[6] + k4[6])
                v1 += s * (k1[7] + 2.0 * k2[7] + 2.0 * k3[7] + k4[7])
                t = te
            x[b, 0], x[b, 1], x[b, 2], x[b, 3], x[b, 4], x[b, 5], x[b, 6], x[b, 7] = p0, p1, w0, w1, q0, q1, v0, v1
        else:
            p0, w0, q0, v0 = x[b, 0], x[b, 1], x[b, 2], x[b, 3]
            u0 = tau[b, 0]
            for _ in range(nsub):
                tm = t + 0.5 * h
                te = t + h
                d0 = dist[b, 0, 0] * math.sin(dist[b, 1, 0] * t + dist[b, 2, 0])
                d1 = dist[b, 0, 0] * math.sin(dist[b, 1, 0] * tm + dist[b, 2, 0])
                d2 = dist[b, 0, 0] * math.sin(dist[b, 1, 0] * te + dist[b, 2, 0])
                k1 = _deriv1(p0, w0, q0, v0, u0, d0, jp, lk, b)
                hh = 0.5 * h
                k2 = _deriv1(p0 + hh * k1[0], w0 + hh * k1[1], q0 + hh * k1[2], v0 + hh * k1[3], u0, d1, jp, lk, b)
                k3 = _deriv1(p0 + hh * k2[0], w0 + hh * k2[1], q0 + hh * k2[2], v0 + hh * k2[3], u0, d1, jp, lk, b)
                k4 = _deriv1(p0 + h * k3[0], w0 + h * k3[1], q0 + h * k3[2], v0 + h * k3[3], u0, d2, jp, lk, b)
                s = h / 6.0
                p0 += s * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0])
                w0 += s * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
                q0 += s * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2])
                v0 += s * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3])
                t = te
            x[b, 0], x[b, 1], x[b, 2], x[b, 3] = p0, w0, q0, v0


@njit(cache=True)
def accelerations(x, tau, dist, t, jp, lk, model, out):
    """phidd and qdd at the current state (for the true lumped dynamics N of eq 5)."""
    for b in range(x.shape[0]):
        if model == MODEL_2R:
            td0 = dist[b, 0, 0] * math.sin(dist[b, 1, 0] * t + dist[b, 2, 0])
            td1 = dist[b, 0, 1] * math.sin(dist[b, 1, 1] * t + dist[b, 2, 1])
            k = _deriv2(x[b, 0], x[b, 1], x[b, 2], x[b, 3], x[b, 4], x[b, 5], x[b, 6], x[b, 7],
                        tau[b, 0], tau[b, 1], td0, td1, jp, lk, b)
            out[b, 0], out[b, 1], out[b, 2], out[b, 3] = k[2], k[3], k[6], k[7]
        else:
            td0 = dist[b, 0, 0] * math.sin(dist[b, 1, 0] * t + dist[b, 2, 0])
            k = _deriv1(x[b, 0], x[b, 1], x[b, 2], x[b, 3], tau[b, 0], td0, jp, lk, b)
            out[b, 0], out[b, 1] = k[1], k[3]
