"""The pieces every law's kernel is built from: the column layouts and the per-row math they share.

Each law is one kernel `step(p, st, inp, out, T)` over rows: every law is per joint independent, so
one robot's n joints are n rows and a study's batch (B, n) is B*n rows, through the same code. A
row's parameters, state, inputs and outputs are columns of four float arrays; which column holds
what is generated here from the declared names (`layout`), never written by hand. Compiled by
numba (the `sim` extra); without it the same functions run as plain Python.

Shared math (Wang et al. 2021): the surface (7), (9) (`surface`), the TDE of eq (18) with its
Nhat filter (`tde`), the anti-windup signal and conditional integration of the integral laws
(`limit_direction`, `integrate`, Astrom & Hagglund, Advanced PID Control, ISA 2006, sec. 3.5), and
the decaying bumpless offset (`offset`).
"""

from __future__ import annotations

import math
from collections import namedtuple
from typing import Any

try:  # the optional `sim` extra
    from numba import njit

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only without the extra
    HAVE_NUMBA = False

    def njit(*a, **k):  # type: ignore[no-redef]  # the plain-Python stand-in for numba's
        return (lambda f: f) if not (a and callable(a[0])) else a[0]


def row_kernel(f: Any) -> Any:
    """A kernel that allocates nothing (a law's, a safety check's), compiled and cached without
    reference counting: counting the arrays it hands on would cost more than its arithmetic (a
    law's batch of 2000 rows ~20x slower, a safety check's call twice as long)."""
    return njit(cache=True, _nrt=False)(f)  # type: ignore[call-overload]  # numba: no counting


def layout(name: str, *names: str) -> Any:
    """Column numbers by name (a namedtuple of 0, 1, ...): numba reads a global one as constants,
    so `p[j, P.kp]` costs what `p[j, 5]` does. len(layout) is the number of columns."""
    return namedtuple(name, names)(*range(len(names)))


# the kernels' inputs per row
IN = layout("Inputs", "q", "qd", "qdd", "tau", "hold", "rq", "rdq", "rddq")
# the parameter columns every law starts with: the TDE's (Mbar, the Nhat filter's order and
# coefficients, the lengths DT, DQ of its torque and acceleration histories) and the offset's decay
TDE_PARAMS = ("mbar", "ford", "falpha", "fb0", "fb1", "fb2", "fa1", "fa2", "dt", "dq", "decay")
# the state columns every law starts with: Nhat, the filter's y, z1, z2, the bumpless offset; the
# TDE's histories (DT torques, then DQ accelerations) follow the law's own state at the end of a row
TDE_STATE = ("nhat", "fy", "fz1", "fz2", "offset")
TP = layout("TdeParams", *TDE_PARAMS)
TS = layout("TdeState", *TDE_STATE)


@njit(cache=True, inline="always")
def sgn(x):
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


@njit(cache=True, inline="always")
def sig(x, a):
    """sig(x)^a = |x|^a sgn(x) (the paper's notation)."""
    return abs(x) ** a * sgn(x)


@njit(cache=True, inline="always")
def delayed(st, j, c0, n, x):
    """A shift register of n values in row j from column c0: pushes x, returns x of n calls ago
    (x itself for n = 0)."""
    if n == 0:
        return x
    old = st[j, c0]
    for i in range(n - 1):
        st[j, c0 + i] = st[j, c0 + i + 1]
    st[j, c0 + n - 1] = x
    return old


@njit(cache=True, inline="always")
def tde(p, st, j, qdd, tau_last, hold, h0):
    """Eq (18), Nhat(t) = tau(t-L) - Mbar qdd(t-L), then the Nhat low-pass; returns Nhat.

    The torque is delayed by DT calls and the acceleration by DQ (shift registers from column h0
    of the state; DT = L-1+lag, DQ = L-1, a few at most: controllers.tde). hold: the newest
    acceleration spans a feedback gap, so Nhat and the filter keep their values (the histories
    move on)."""
    dt = int(p[j, TP.dt])
    tau_l = delayed(st, j, h0, dt, tau_last)
    qdd_l = delayed(st, j, h0 + dt, int(p[j, TP.dq]), qdd)
    if hold > 0.5:
        return st[j, TS.nhat]
    x = tau_l - p[j, TP.mbar] * qdd_l
    order = p[j, TP.ford]
    if order == 1.0:                    # exact-pole first order
        y = st[j, TS.fy]
        y += p[j, TP.falpha] * (x - y)
        st[j, TS.fy] = y
    elif order == 2.0:                  # bilinear biquad, direct form II transposed
        y = p[j, TP.fb0] * x + st[j, TS.fz1]
        st[j, TS.fz1] = p[j, TP.fb1] * x - p[j, TP.fa1] * y + st[j, TS.fz2]
        st[j, TS.fz2] = p[j, TP.fb2] * x - p[j, TP.fa2] * y
        st[j, TS.fy] = y
    else:
        y = x
    st[j, TS.nhat] = y
    return y


@njit(cache=True, inline="always")
def limit_direction(on, cmd, applied, band):
    """+1 / -1 where the last command exceeded the torque that was applied (a limit of the safety
    stage or the actuator bound it) by more than band, in the excess's direction; else 0, and 0
    with the anti-windup off. The anti-windup signal of back-calculation (Astrom & Hagglund 2006,
    sec. 3.5), from the applied torque the loop hands back, so the law needs to know no limit."""
    x = cmd - applied
    return sgn(x) if on > 0.5 and abs(x) > band else 0.0


@njit(cache=True, inline="always")
def integrate(state, inc, direction):
    """Conditional integration (Astrom & Rundqwist, "Integrator windup and how to avoid it", ACC
    1989): state + inc, except where the output was limited and the increment would push it further
    into the limit."""
    return state if inc * direction > 0.0 else state + inc


@njit(cache=True, inline="always")
def offset(p, st, j, tau):
    """The decaying torque offset of bumpless starts (Controller.reset)."""
    off = st[j, TS.offset]
    if off != 0.0:
        tau += off
        st[j, TS.offset] = off * p[j, TP.decay]
    return tau


@njit(cache=True, inline="always")
def surface(e, ed, eta1, eta2, rho1, rho2, delta, lam1, lam2):
    """w(e) of eq (7) and wd of eq (9): (w, wd, sbar).

    Near branch (sbar != 0 and |e| < Delta): w = lam1 e + lam2 sig(e)^rho2, a smooth polynomial
    that avoids the singular |e|^(rho1-1) of the far branch near e = 0. Far branch: w =
    sig(e)^rho1, wd = rho1 |e|^(rho1-1) ed (0 where e = 0)."""
    ae = abs(e)
    nz = 1.0 if ae > 0.0 else 0.0
    ae_safe = ae + (1.0 - nz)           # 1 where e = 0, so no 0**negative
    pow1 = ae_safe ** rho1
    sig1 = pow1 * sgn(e)                # sig(e)^rho1, 0 at e = 0
    sbar = ed + eta1 * e + eta2 * sig1
    pow2 = ae ** (rho2 - 1.0)
    if ae < delta and sbar != 0.0:
        return e * (lam1 + lam2 * pow2), (lam1 + lam2 * rho2 * pow2) * ed, sbar
    return sig1, rho1 * pow1 / ae_safe * nz * ed, sbar


@njit(cache=True)
def fill_inputs(inp, q, qd, qdd, tau, hold, rq, rdq, rddq):
    """One robot's measurement and reference into the input rows; True if any row holds its TDE
    (one compiled copy: column by column, numpy's per-call cost is more than the law's)."""
    held = False
    for j in range(inp.shape[0]):
        inp[j, IN.q], inp[j, IN.qd], inp[j, IN.qdd], inp[j, IN.tau] = q[j], qd[j], qdd[j], tau[j]
        h = 1.0 if hold[j] else 0.0
        held = held or h > 0.0
        inp[j, IN.hold], inp[j, IN.rq], inp[j, IN.rdq], inp[j, IN.rddq] = h, rq[j], rdq[j], rddq[j]
    return held


@njit(cache=True)
def first_out_of_bounds(st, cols, lo, hi):
    """The first adaptive gain (index into cols) whose state column leaves [lo, hi] in any row
    (NaN counts as inside: the finiteness test sees it), else -1."""
    for g in range(cols.shape[0]):
        for j in range(st.shape[0]):
            v = st[j, cols[g]]
            if v < lo[g, j] or v > hi[g, j]:
                return g
    return -1


@njit(cache=True)
def law_healthy(st, cols, lo, hi, out):
    """The safety stage's verdict on a law: every adaptive gain inside its bounds and every
    output (torque and internals) finite."""
    return first_out_of_bounds(st, cols, lo, hi) < 0 and all_finite(out)


@njit(cache=True)
def all_finite(a):
    """Is every element of a 2-D array finite? (NaN and inf survive a sum: one pass.)"""
    total = 0.0
    for j in range(a.shape[0]):
        for c in range(a.shape[1]):
            total += a[j, c]
    return math.isfinite(total)
