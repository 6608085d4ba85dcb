"""The plant's inner loop: fixed-step RK4 of motor (1) + cable (3) + rigid links (2).

One implementation, written as scalar loops over the batch, so numba (the `sim`
extra) compiles it to machine code; without numba the same functions run as plain
Python (correct, slower: a warning says so once). The stiff cable (KD over a small
link inertia, |lambda| ~ 4e3 1/s here) is why the sub-step is T/5 by default.

State x (B, 4n) = [phi, phid, q, qd]; per joint jp[b, k, j]: 0 I, 1 Dm, 2 KP, 3 KD, 4 Fv, 5 Fc.
Link models (eq 2), chosen by `model`; lk[b, 5] is the friction velocity scale in all of them:
  MODEL_2R:     vertical planar 2-link arm; lk[b] = [a, b, d, G1, G2, vs]
                M = [[a + 2b c2, d + b c2], [d + b c2, d]], C qd and g(q) of docs/control_law.md
  MODEL_SINGLE: one joint; lk[b] = [a, 0, 0, G1, 0, vs]: M = a, g = G1 cos q
  MODEL_CHAIN:  vertical planar chain of n rigid links (n >= 1), see `_chain_terms`;
                lk[b] = [g0, 0, 0, 0, 0, vs, m (n), l (n), lc (n), J (n)]
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np

try:  # pragma: no cover - exercised implicitly by which path runs
    from numba import njit, prange

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    HAVE_NUMBA = False
    prange = range  # type: ignore[misc]  # numba's prange stands in for range

    def njit(*args, **kwargs):  # type: ignore[no-redef]  # the plain-Python stand-in for numba's
        if args and callable(args[0]):
            return args[0]
        return lambda f: f

log = logging.getLogger(__name__)
if not HAVE_NUMBA:  # pragma: no cover
    log.warning("numba is not installed: the simulator runs in plain Python (install the 'sim' extra)")

MODEL_2R = 0
MODEL_SINGLE = 1
MODEL_CHAIN = 2
CHAIN_HEAD = 6   # lk[b, CHAIN_HEAD + k*n + i]: k = 0 m, 1 l, 2 lc, 3 J of link i

# The chain's helpers are inlined (at n = 2 a call with its array arguments costs more than the
# arithmetic: docs/simulator.md) and divide without numba's zero check (M is positive definite; a
# broken state becomes non-finite, which the study and the loop detect).
_CHAIN_JIT: dict[str, Any] = dict(cache=True, fastmath=False, error_model="numpy")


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


@njit(inline="always", **_CHAIN_JIT)
def _chain_terms(y, oq, oqd, lk, b, n, M, h, w, full):
    """M(q) and h = C(q, qd) qd + g(q) of eq (2) for a vertical planar chain of n rigid links.

    Convention (the same as MODEL_2R for n = 2): q[i] is the angle of link i relative to
    link i-1 (q[0]: link 0 relative to the horizontal x axis), counter-clockwise positive,
    so link i points along theta_i = q[0] + ... + q[i]; gravity g0 acts along -y; joint i
    sits at p_i = sum_{k<i} l_k u(theta_k) with u(th) = (cos th, sin th); link i has mass
    m_i, length l_i, centre of mass at p_i + lc_i u(theta_i) and inertia J_i about it.
    q = 0 is the arm stretched out horizontally (the largest gravity torques).

    h: recursive Newton-Euler with qdd = 0 (Luh, Walker & Paul 1980; Featherstone,
    "Rigid Body Dynamics Algorithms", Springer 2008, sec. 5.3 and Table 5.1), in world
    coordinates, gravity as a fictitious upward base acceleration g0 (ibid., sec. 5.3).
    Outward: a_{p,i+1} = a_{p,i} - l_i w_i^2 u_i, COM a_ci = a_{p,i} - lc_i w_i^2 u_i
    (w_i = qd[0] + ... + qd[i]). Inward, F_i = m_i a_ci + F_{i+1} (force of link i-1 on i):
    tau_i = tau_{i+1} + lc_i u_i x m_i a_ci + l_i u_i x F_{i+1}.
    M: composite-rigid-body algorithm (Walker & Orin 1982, method 3; Featherstone 2008,
    sec. 6.2 and Table 6.2) in its planar form: with the composite body j..n-1 of mass
    mc_j, first moment s_j and inertia Ic_j about joint j,
    M[i, j] = Ic_j + (p_j - p_i) . s_j for i <= j.

    q = y[oq:oq + n], qd = y[oqd:oqd + n] (offsets, not slices: a view per call costs more
    than the arithmetic at small n). Fills M's lower triangle (both triangles if `full`).
    w: scratch (>= 6, n + 1).
    """
    g0 = lk[b, 0]
    m0 = CHAIN_HEAD
    # outward: angles, joint positions, accelerations (velocity product terms + gravity)
    th = 0.0
    om = 0.0
    px = 0.0
    py = 0.0
    apx = 0.0
    apy = g0
    for i in range(n):
        l = lk[b, m0 + n + i]
        lc = lk[b, m0 + 2 * n + i]
        th += y[oq + i]
        om += y[oqd + i]
        c = math.cos(th)
        s = math.sin(th)
        w2 = om * om
        w[0, i] = c
        w[1, i] = s
        w[2, i] = px
        w[3, i] = py
        w[4, i] = apx - lc * w2 * c
        w[5, i] = apy - lc * w2 * s
        apx -= l * w2 * c
        apy -= l * w2 * s
        px += l * c
        py += l * s
    # inward: Newton-Euler torques, and the composite bodies for M
    fx = 0.0
    fy = 0.0
    tq = 0.0
    mc = 0.0
    sx = 0.0
    sy = 0.0
    ic = 0.0
    for i in range(n - 1, -1, -1):
        m = lk[b, m0 + i]
        l = lk[b, m0 + n + i]
        lc = lk[b, m0 + 2 * n + i]
        c = w[0, i]
        s = w[1, i]
        acx = w[4, i]
        acy = w[5, i]
        tq += m * lc * (c * acy - s * acx) + l * (c * fy - s * fx)
        h[i] = tq
        fx += m * acx
        fy += m * acy
        # shift the composite of links i+1.. from joint i+1 to joint i (d = l u_i), add link i
        dx = l * c
        dy = l * s
        ic += 2.0 * (dx * sx + dy * sy) + mc * l * l
        sx += mc * dx
        sy += mc * dy
        ic += lk[b, m0 + 3 * n + i] + m * lc * lc
        sx += m * lc * c
        sy += m * lc * s
        mc += m
        M[i, i] = ic
        for k in range(i):       # rows k < i of column i: (p_i - p_k) . s_i
            v = ic + (w[2, i] - w[2, k]) * sx + (w[3, i] - w[3, k]) * sy
            M[i, k] = v
            if full:
                M[k, i] = v


@njit(inline="always", **_CHAIN_JIT)
def _chain_deriv(y, tau, td, r, jp, lk, b, n, out, M, h, w):
    """d/dt of y = [phi, phid, q, qd] (4n) for MODEL_CHAIN: eqs (1), (3), and (2) solved for qdd
    by an L D L^T factorisation of M (symmetric positive definite). tau[b], td[r]: torque, tau_d.
    w: scratch (7, n + 1)."""
    _chain_terms(y, 2 * n, 3 * n, lk, b, n, M, h, w, False)
    vs = lk[b, 5]
    for i in range(n):
        phi = y[i]
        wm = y[n + i]
        q = y[2 * n + i]
        v = y[3 * n + i]
        tj = jp[b, 3, i] * (wm - v) + jp[b, 2, i] * (phi - q)              # (3)
        out[i] = wm
        out[n + i] = (tau[b, i] - jp[b, 1, i] * wm - tj) / jp[b, 0, i]     # (1)
        out[2 * n + i] = v
        f = jp[b, 4, i] * v + jp[b, 5, i] * math.tanh(v / vs)
        h[i] = tj - h[i] - f - td[r, i]                                    # (2): M qdd = h
    # M = L D L^T in place (unit lower L below the diagonal, D on it; w[6] = 1/D), then
    # L z = h, D L^T qdd = z: one division per joint and no square root
    for j in range(n):
        d = M[j, j]
        for k in range(j):
            d -= M[j, k] * M[j, k] * M[k, k]
        M[j, j] = d
        dinv = 1.0 / d
        w[6, j] = dinv
        for i in range(j + 1, n):
            a = M[i, j]
            for k in range(j):
                a -= M[i, k] * M[j, k] * M[k, k]
            M[i, j] = a * dinv
    for i in range(n):
        a = h[i]
        for k in range(i):
            a -= M[i, k] * h[k]
        h[i] = a
    for i in range(n - 1, -1, -1):
        a = h[i] * w[6, i]
        for k in range(i + 1, n):
            a -= M[k, i] * out[3 * n + k]
        out[3 * n + i] = a


@njit(**_CHAIN_JIT)
def rk4_chain(x, tau, dist, t0, h, nsub, jp, lk):
    """rk4_period for MODEL_CHAIN: the same RK4 steps as MODEL_2R, on arrays of any n."""
    nb = x.shape[0]
    N = x.shape[1]
    n = N // 4
    y = np.empty(N)
    yt = np.empty(N)
    k1 = np.empty(N)
    k2 = np.empty(N)
    k3 = np.empty(N)
    k4 = np.empty(N)
    M = np.empty((n, n))
    hv = np.empty(n)
    w = np.empty((7, n + 1))
    td = np.empty((3, n))
    hh = 0.5 * h
    s6 = h / 6.0
    for b in range(nb):
        for i in range(N):
            y[i] = x[b, i]
        t = t0
        for _ in range(nsub):
            tm = t + 0.5 * h
            te = t + h
            for i in range(n):
                td[0, i] = dist[b, 0, i] * math.sin(dist[b, 1, i] * t + dist[b, 2, i])
                td[1, i] = dist[b, 0, i] * math.sin(dist[b, 1, i] * tm + dist[b, 2, i])
                td[2, i] = dist[b, 0, i] * math.sin(dist[b, 1, i] * te + dist[b, 2, i])
            _chain_deriv(y, tau, td, 0, jp, lk, b, n, k1, M, hv, w)
            for i in range(N):
                yt[i] = y[i] + hh * k1[i]
            _chain_deriv(yt, tau, td, 1, jp, lk, b, n, k2, M, hv, w)
            for i in range(N):
                yt[i] = y[i] + hh * k2[i]
            _chain_deriv(yt, tau, td, 1, jp, lk, b, n, k3, M, hv, w)
            for i in range(N):
                yt[i] = y[i] + h * k3[i]
            _chain_deriv(yt, tau, td, 2, jp, lk, b, n, k4, M, hv, w)
            for i in range(N):
                y[i] += s6 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
            t = te
        for i in range(N):
            x[b, i] = y[i]


@njit(**_CHAIN_JIT)
def chain_accelerations(x, tau, dist, t, jp, lk, out):
    """accelerations() for MODEL_CHAIN."""
    n = x.shape[1] // 4
    y = np.empty(4 * n)
    k = np.empty(4 * n)
    M = np.empty((n, n))
    hv = np.empty(n)
    w = np.empty((7, n + 1))
    td = np.empty((1, n))
    for b in range(x.shape[0]):
        for i in range(4 * n):
            y[i] = x[b, i]
        for i in range(n):
            td[0, i] = dist[b, 0, i] * math.sin(dist[b, 1, i] * t + dist[b, 2, i])
        _chain_deriv(y, tau, td, 0, jp, lk, b, n, k, M, hv, w)
        for i in range(n):
            out[b, i] = k[n + i]
            out[b, n + i] = k[3 * n + i]


@njit(**_CHAIN_JIT)
def chain_mass_matrix(q, lk, out):
    """M(q) (B, n, n) of MODEL_CHAIN at q (B, n), both triangles (Plant.mass_matrix)."""
    n = q.shape[1]
    y = np.zeros(2 * n)
    M = np.empty((n, n))
    h = np.empty(n)
    w = np.empty((7, n + 1))
    for b in range(q.shape[0]):
        for i in range(n):
            y[i] = q[b, i]
        _chain_terms(y, 0, n, lk, b, n, M, h, w, True)
        for i in range(n):
            for k in range(n):
                out[b, i, k] = M[i, k]


@njit(**_CHAIN_JIT)
def chain_bias(q, qd, lk, out):
    """C(q, qd) qd + g(q) (B, n) of MODEL_CHAIN; with qd = 0 it is g(q) (Plant.gravity)."""
    n = q.shape[1]
    y = np.empty(2 * n)
    M = np.empty((n, n))
    h = np.empty(n)
    w = np.empty((7, n + 1))
    for b in range(q.shape[0]):
        for i in range(n):
            y[i] = q[b, i]
            y[n + i] = qd[b, i]
        _chain_terms(y, 0, n, lk, b, n, M, h, w, False)
        for i in range(n):
            out[b, i] = h[i]


def rk4_period(x, tau, dist, t0, h, nsub, jp, lk, model):
    """Advance x (B, 4n: phi, phid, q, qd) by nsub RK4 steps of h, torque held (ZOH).

    dist (B, 3, n): amplitude, angular frequency, phase of tau_d = A sin(w t + ph).
    The chain has its own compiled kernel, so a 2-joint run never pays for compiling it.
    """
    if model == MODEL_CHAIN:
        rk4_chain(x, tau, dist, t0, h, nsub, jp, lk)
    else:
        _rk4_fixed(x, tau, dist, t0, h, nsub, jp, lk, model)


def accelerations(x, tau, dist, t, jp, lk, model, out):
    """phidd and qdd (out[:, :n], out[:, n:]) at the current state (for the true lumped N of eq 5)."""
    if model == MODEL_CHAIN:
        chain_accelerations(x, tau, dist, t, jp, lk, out)
    else:
        _accelerations_fixed(x, tau, dist, t, jp, lk, model, out)


@njit(cache=True, parallel=False)
def _rk4_fixed(x, tau, dist, t0, h, nsub, jp, lk, model):
    """rk4_period for MODEL_2R and MODEL_SINGLE (scalar code, one state variable per register)."""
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
def _accelerations_fixed(x, tau, dist, t, jp, lk, model, out):
    """accelerations for MODEL_2R and MODEL_SINGLE."""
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
