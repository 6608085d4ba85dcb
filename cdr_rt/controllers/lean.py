"""The lean path: a controller's per-cycle update for one robot as one compiled call.

The numpy classes work on arrays (..., n): right for batched studies, but a 2-joint update then
costs what numpy's per-call overhead costs (~40 us for ~60 calls), not what the arithmetic
costs. Here each law is written once more as a scalar loop over the joints, compiled by numba
(the `sim` extra); `LeanController` wraps a numpy controller, keeps its state in two flat
arrays and calls the kernel. Everything but `update` (reset, bumpless starts, declarations)
is the numpy controller's, so a start or a swap is the same code on both paths. Without numba
the loop keeps the numpy path (it says so at start-up). tests/test_lean.py holds both paths to
1e-12 over a whole case-1 run, for every controller.

Equations as in the numpy classes (Wang et al. 2021): surface (6)-(9), PID manifold (10)-(11),
reaching law (13) with the gain law (14), control (15)-(16), TDE (18)-(19); Y. Wang's law (27);
M. Van's (20)-(26); the anti-windup of the integral laws (base.limit_direction, base.integrate).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from types import MappingProxyType
from typing import Any

import numpy as np

from cdr_rt.controllers.base import Controller, Measurement, Reference

log = logging.getLogger(__name__)

try:  # the optional `sim` extra
    from numba import njit

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only without the extra
    HAVE_NUMBA = False

    def njit(*a, **k):  # type: ignore[no-redef]  # the plain-Python stand-in for numba's
        return (lambda f: f) if not (a and callable(a[0])) else a[0]

# inputs per joint
IQ, IQD, IQDD, ITAU, IHOLD, IRQ, IRDQ, IRDDQ = range(8)
N_IN = 8
# TDE block at the start of every TDE law's state: nhat, filter y/z1/z2, offset, then the
# torque history (length DT) and the acceleration history (length DQ)
S_NHAT, S_FY, S_FZ1, S_FZ2, S_OFF = range(5)
TDE_HEAD = 5
# TDE parameters at the start of every TDE law's parameters: mbar, filter order, alpha, b0, b1, b2,
# a1, a2, DT, DQ, offset decay
P_MBAR, P_FORD, P_FALPHA, P_FB0, P_FB1, P_FB2, P_FA1, P_FA2, P_DT, P_DQ, P_DECAY = range(11)
TDE_P = 11


@njit(cache=True, inline="always")
def _sgn(x):
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


@njit(cache=True, inline="always")
def _sig(x, a):
    return abs(x) ** a * _sgn(x)


@njit(cache=True, inline="always")
def _tde(p, st, j, qdd, tau_last, hold, base):
    """Eq (18) with the histories and the Nhat filter of controllers.tde; returns Nhat."""
    dt = int(p[j, P_DT])
    dq = int(p[j, P_DQ])
    h0 = base + TDE_HEAD
    # torque delayed by DT calls, acceleration by DQ (shift registers; DT, DQ are a few at most)
    if dt > 0:
        tau_l = st[j, h0]
        for i in range(dt - 1):
            st[j, h0 + i] = st[j, h0 + i + 1]
        st[j, h0 + dt - 1] = tau_last
    else:
        tau_l = tau_last
    q0 = h0 + dt
    if dq > 0:
        qdd_l = st[j, q0]
        for i in range(dq - 1):
            st[j, q0 + i] = st[j, q0 + i + 1]
        st[j, q0 + dq - 1] = qdd
    else:
        qdd_l = qdd
    if hold > 0.5:
        return st[j, base + S_NHAT]
    x = tau_l - p[j, P_MBAR] * qdd_l
    order = p[j, P_FORD]
    if order == 1.0:
        y = st[j, base + S_FY]
        y += p[j, P_FALPHA] * (x - y)
        st[j, base + S_FY] = y
    elif order == 2.0:
        y = p[j, P_FB0] * x + st[j, base + S_FZ1]
        st[j, base + S_FZ1] = p[j, P_FB1] * x - p[j, P_FA1] * y + st[j, base + S_FZ2]
        st[j, base + S_FZ2] = p[j, P_FB2] * x - p[j, P_FA2] * y
        st[j, base + S_FY] = y
    else:
        y = x
    st[j, base + S_NHAT] = y
    return y


@njit(cache=True, inline="always")
def _limit_direction(on, cmd, applied, band):
    """base.limit_direction for one joint: the sign of the last command's excess over the applied
    torque where a limit bound it (more than band), else 0; 0 with the anti-windup off."""
    x = cmd - applied
    return _sgn(x) if on > 0.5 and abs(x) > band else 0.0


@njit(cache=True, inline="always")
def _integrate(state, inc, direction):
    """base.integrate for one joint (conditional integration)."""
    return state if inc * direction > 0.0 else state + inc


@njit(cache=True, inline="always")
def _offset(p, st, j, tau):
    """The base class's decaying bumpless offset."""
    off = st[j, S_OFF]
    if off != 0.0:
        tau += off
        st[j, S_OFF] = off * p[j, P_DECAY]
    return tau


@njit(cache=True, inline="always")
def _surface(e, ed, eta1, eta2, rho1, rho2, delta, lam1, lam2):
    """nftsm.surface for one joint: (w, wd)."""
    ae = abs(e)
    nz = 1.0 if ae > 0.0 else 0.0
    ae_safe = ae + (1.0 - nz)
    pow1 = ae_safe ** rho1
    sig1 = pow1 * _sgn(e)
    sbar = ed + eta1 * e + eta2 * sig1
    pow2 = ae ** (rho2 - 1.0)
    if ae < delta and sbar != 0.0:
        return e * (lam1 + lam2 * pow2), (lam1 + lam2 * rho2 * pow2) * ed
    return sig1, rho1 * pow1 / ae_safe * nz * ed


@njit(cache=True)
def _inputs(inp, q, qd, qdd, tau, hold, rq, rdq, rddq):
    """The kernels' input rows (IQ..IRDDQ per joint); True if any joint holds its TDE."""
    held = False
    for j in range(inp.shape[0]):
        inp[j, IQ], inp[j, IQD], inp[j, IQDD], inp[j, ITAU] = q[j], qd[j], qdd[j], tau[j]
        h = 1.0 if hold[j] else 0.0
        held = held or h > 0.0
        inp[j, IHOLD], inp[j, IRQ], inp[j, IRDQ], inp[j, IRDDQ] = h, rq[j], rdq[j], rddq[j]
    return held


# ---------------------------------------------------------------- pid_nftsm
# params after the TDE block:
#   eta1 eta2 rho1 rho2 delta kp ki kd k1 k2 beta k3min k3max k3mid eps theta varphi lam1 lam2
#   anti_windup windup_band
PN = ("eta1", "eta2", "rho1", "rho2", "delta", "kp", "ki", "kd", "k1", "k2", "beta", "k3min", "k3max", "k3mid",
      "eps", "theta", "varphi", "lam1", "lam2", "anti_windup", "windup_band")
PN_STATE = ("int_s", "int_reach", "k3hat", "tau_cmd")
PN_OUT = ("e", "ed", "s", "s_pid", "k3hat", "nhat", "int_s", "int_reach")


@njit(cache=True)
def step_pid_nftsm(p, st, inp, out, T):
    n = inp.shape[0]
    b = TDE_P
    for j in range(n):
        eta1, eta2, rho1, rho2, delta = p[j, b], p[j, b + 1], p[j, b + 2], p[j, b + 3], p[j, b + 4]
        kp, ki, kd, k1, k2, beta = p[j, b + 5], p[j, b + 6], p[j, b + 7], p[j, b + 8], p[j, b + 9], p[j, b + 10]
        lo, hi, mid, eps, theta, varphi = p[j, b + 11], p[j, b + 12], p[j, b + 13], p[j, b + 14], p[j, b + 15], \
            p[j, b + 16]
        lam1, lam2 = p[j, b + 17], p[j, b + 18]
        s0 = TDE_HEAD + int(p[j, P_DT]) + int(p[j, P_DQ])
        lim = _limit_direction(p[j, b + 19], st[j, s0 + 3], inp[j, ITAU], p[j, b + 20])   # anti-windup
        e = inp[j, IRQ] - inp[j, IQ]
        ed = inp[j, IRDQ] - inp[j, IQD]
        edd = inp[j, IRDDQ] - inp[j, IQDD]
        w, wd = _surface(e, ed, eta1, eta2, rho1, rho2, delta, lam1, lam2)
        s = ed + eta1 * e + eta2 * w                                        # (6)
        sd = edd + eta1 * ed + eta2 * wd                                    # (11)
        int_s = _integrate(st[j, s0], T * s, lim)
        s_pid = kp * s + ki * int_s + kd * sd                               # (10)
        sgn = _sgn(s_pid)
        a = abs(s_pid)
        k3_old = st[j, s0 + 2]                                              # (14)
        d = _sgn(a - theta)
        if k3_old >= hi or k3_old <= lo:
            rate = eps * (a * _sgn(mid - k3_old))
        else:
            rate = eps * ((a if d > 0 else -1.0 / (a + varphi)) * (1.0 if d != 0 else 0.0))
        k3 = min(max(k3_old + T * rate, lo), hi)
        if lim != 0.0:                                                      # no growth while limited
            k3 = min(k3, k3_old)
        reach = k1 * s_pid + k2 * a ** beta * sgn + k3 * sgn                # (13)
        int_reach = _integrate(st[j, s0 + 1], T * reach, lim)
        u = inp[j, IRDDQ] + eta1 * ed + eta2 * wd + (kp * s + ki * int_s + int_reach) / kd   # (16)
        nhat = _tde(p, st, j, inp[j, IQDD], inp[j, ITAU], inp[j, IHOLD], 0)   # (18)
        tau = _offset(p, st, j, p[j, P_MBAR] * u + nhat)                    # (15)
        st[j, s0], st[j, s0 + 1], st[j, s0 + 2], st[j, s0 + 3] = int_s, int_reach, k3, tau
        out[j, 0], out[j, 1], out[j, 2], out[j, 3], out[j, 4] = tau, e, ed, s, s_pid
        out[j, 5], out[j, 6], out[j, 7], out[j, 8] = k3, nhat, int_s, int_reach


# ---------------------------------------------------------------- wang_nftsm (27)
WN = ("eta1", "eta2", "rho1", "rho2", "delta", "k1", "k2", "beta", "lam1", "lam2")
WN_STATE: tuple[str, ...] = ()
WN_OUT = ("e", "ed", "s", "nhat")


@njit(cache=True)
def step_wang_nftsm(p, st, inp, out, T):
    n = inp.shape[0]
    b = TDE_P
    for j in range(n):
        eta1, eta2, rho1, rho2, delta = p[j, b], p[j, b + 1], p[j, b + 2], p[j, b + 3], p[j, b + 4]
        k1, k2, beta, lam1, lam2 = p[j, b + 5], p[j, b + 6], p[j, b + 7], p[j, b + 8], p[j, b + 9]
        e = inp[j, IRQ] - inp[j, IQ]
        ed = inp[j, IRDQ] - inp[j, IQD]
        w, wd = _surface(e, ed, eta1, eta2, rho1, rho2, delta, lam1, lam2)
        s = ed + eta1 * e + eta2 * w
        u = inp[j, IRDDQ] + eta1 * ed + eta2 * wd + k1 * s + k2 * _sig(s, beta)
        nhat = _tde(p, st, j, inp[j, IQDD], inp[j, ITAU], inp[j, IHOLD], 0)
        tau = _offset(p, st, j, p[j, P_MBAR] * u + nhat)
        out[j, 0], out[j, 1], out[j, 2], out[j, 3], out[j, 4] = tau, e, ed, s, nhat


# ---------------------------------------------------------------- van_pid_nftsm (20)-(26)
VN = ("th1", "th2", "mu1", "mu2", "k1p", "k1i", "k1d", "c", "a", "xi", "ed_floor", "eq26", "k4_max",
      "anti_windup", "windup_band")
VN_STATE = ("int_s1", "int_sw", "k4hat", "tau_cmd")
VN_OUT = ("e", "ed", "s1", "s1_pid", "k4hat", "u_hat", "ed_singular", "nhat")


@njit(cache=True)
def step_van_pid_nftsm(p, st, inp, out, T):
    n = inp.shape[0]
    b = TDE_P
    for j in range(n):
        th1, th2, mu1, mu2, k1p, k1i = p[j, b], p[j, b + 1], p[j, b + 2], p[j, b + 3], p[j, b + 4], p[j, b + 5]
        k1d, c, a_, xi, ed_floor, eq26 = p[j, b + 6], p[j, b + 7], p[j, b + 8], p[j, b + 9], p[j, b + 10], \
            p[j, b + 11]
        s0 = TDE_HEAD + int(p[j, P_DT]) + int(p[j, P_DQ])
        lim = _limit_direction(p[j, b + 13], st[j, s0 + 3], inp[j, ITAU], p[j, b + 14])   # anti-windup
        e = inp[j, IRQ] - inp[j, IQ]
        ed = inp[j, IRDQ] - inp[j, IQD]
        edd = inp[j, IRDDQ] - inp[j, IQDD]
        ae, aed = abs(e), abs(ed)
        aed_f = max(aed, ed_floor)
        ge = ((ae if ae > 0.0 else 1.0) ** (th1 - 1.0)) * (1.0 if ae > 0.0 else 0.0)
        ged = aed ** (th2 - 1.0)
        s1 = e + mu1 * ge * e + mu2 * aed ** th2 * _sgn(ed)                 # (20)
        s1d = ed + mu1 * th1 * ge * ed + mu2 * th2 * ged * edd              # (21)
        int_s1 = _integrate(st[j, s0], T * s1, lim)
        s1_pid = k1p * s1 + k1i * int_s1 + k1d * s1d                        # (21)
        rate = abs(s1_pid) / c                                              # (23)
        if eq26 > 0.5 and abs(s1_pid) < xi:                                 # (26)
            rate = 0.0
        if lim != 0.0:                                                      # frozen while limited
            rate = 0.0
        k4 = min(st[j, s0 + 2] + T * rate, p[j, b + 12])
        int_sw = _integrate(st[j, s0 + 1], T * (k4 + a_) * _sgn(s1_pid), lim)   # (22)
        sing = aed_f ** (1.0 - th2)
        u_hat = sing / (mu2 * th2 * k1d) * (k1p * s1 + k1i * int_s1 + int_sw)
        u1 = inp[j, IRDDQ] + (1.0 + mu1 * th1 * ge) * aed ** (2.0 - th2) * _sgn(ed) / (mu2 * th2) + u_hat   # (25)
        nhat = _tde(p, st, j, inp[j, IQDD], inp[j, ITAU], inp[j, IHOLD], 0)
        tau = _offset(p, st, j, p[j, P_MBAR] * u1 + nhat)                   # (24)
        st[j, s0], st[j, s0 + 1], st[j, s0 + 2], st[j, s0 + 3] = int_s1, int_sw, k4, tau
        out[j, 0], out[j, 1], out[j, 2], out[j, 3], out[j, 4] = tau, e, ed, s1, s1_pid
        out[j, 5], out[j, 6], out[j, 7], out[j, 8] = k4, u_hat, sing, nhat


# ---------------------------------------------------------------- tde_pd
TP = ("kp", "kd")
TP_STATE: tuple[str, ...] = ()
TP_OUT = ("e", "ed", "nhat")


@njit(cache=True)
def step_tde_pd(p, st, inp, out, T):
    n = inp.shape[0]
    b = TDE_P
    for j in range(n):
        e = inp[j, IRQ] - inp[j, IQ]
        ed = inp[j, IRDQ] - inp[j, IQD]
        nhat = _tde(p, st, j, inp[j, IQDD], inp[j, ITAU], inp[j, IHOLD], 0)
        tau = _offset(p, st, j, p[j, P_MBAR] * (inp[j, IRDDQ] + p[j, b + 1] * ed + p[j, b] * e) + nhat)
        out[j, 0], out[j, 1], out[j, 2], out[j, 3] = tau, e, ed, nhat


# ---------------------------------------------------------------- pid (no TDE: offset only)
PI = ("kp", "ki", "kd", "tau_limit")
PI_STATE = ("integral",)
PI_OUT = ("e", "ed", "integral")


@njit(cache=True)
def step_pid(p, st, inp, out, T):
    n = inp.shape[0]
    b = TDE_P
    for j in range(n):
        kp, ki, kd, lim = p[j, b], p[j, b + 1], p[j, b + 2], p[j, b + 3]
        s0 = TDE_HEAD
        e = inp[j, IRQ] - inp[j, IQ]
        ed = inp[j, IRDQ] - inp[j, IQD]
        pd = kp * e + kd * ed
        trial = st[j, s0] + T * e
        raw = pd + ki * trial
        if not ((raw > lim and e > 0.0) or (raw < -lim and e < 0.0)):   # clamping anti-windup
            st[j, s0] = trial
        integral = st[j, s0]
        tau = _offset(p, st, j, min(max(pd + ki * integral, -lim), lim))
        out[j, 0], out[j, 1], out[j, 2], out[j, 3] = tau, e, ed, integral


# name -> (kernel, parameter names after the TDE block, state names, internals in output order)
KERNELS: dict[str, tuple[Callable, tuple[str, ...], tuple[str, ...], tuple[str, ...]]] = {
    "pid_nftsm": (step_pid_nftsm, PN, PN_STATE, PN_OUT),
    "wang_nftsm": (step_wang_nftsm, WN, WN_STATE, WN_OUT),
    "van_pid_nftsm": (step_van_pid_nftsm, VN, VN_STATE, VN_OUT),
    "tde_pd": (step_tde_pd, TP, TP_STATE, TP_OUT),
    "pid": (step_pid, PI, PI_STATE, PI_OUT),
}


class LeanController:
    """A single robot's numpy controller whose per-cycle update runs as one compiled call.

    Attribute reads and writes other than `update` and `internals` go to the numpy controller,
    except its state variables (k3hat, the integrals), which live in the lean state array:
    `lean.k3hat` reads and writes that array, as a bug (or a test) writing `ctrl.k3hat` would.
    """

    def __init__(self, ctrl: Controller, n: int):
        object.__setattr__(self, "_c", ctrl)
        kernel, pnames, snames, onames = KERNELS[ctrl.name]
        tde = ctrl.tde
        # the TDE's history lengths (controllers.tde: torque L-1+lag calls, acceleration L-1)
        dt = 0 if tde is None else tde.delay - 1 + tde.torque_lag
        dq = 0 if tde is None else tde.delay - 1
        p = np.zeros((n, TDE_P + len(pnames)))
        if tde is not None:
            f = tde.filter
            p[:, P_MBAR] = np.broadcast_to(tde.mbar, (n,))
            p[:, P_FORD] = f.order
            if f.order == 1:
                p[:, P_FALPHA] = f.alpha
            elif f.order == 2:
                p[:, P_FB0], p[:, P_FB1], p[:, P_FB2] = f.b
                p[:, P_FA1], p[:, P_FA2] = f.a1, f.a2
        p[:, P_DT], p[:, P_DQ] = dt, dq
        p[:, P_DECAY] = ctrl._offset_decay
        for i, name in enumerate(pnames):
            v = 1.0 if name == "eq26" and ctrl.p.get("adaptation") == "eq26" else \
                (0.0 if name == "eq26" else ctrl.p[name])
            p[:, TDE_P + i] = np.broadcast_to(np.asarray(v, dtype=float), (n,))
        st = np.zeros((n, TDE_HEAD + dt + dq + len(snames)))
        cols = {name: TDE_HEAD + dt + dq + i for i, name in enumerate(snames)}
        d = object.__setattr__
        d(self, "_kernel", kernel)
        d(self, "_p", np.ascontiguousarray(p))
        d(self, "_st", st)
        d(self, "_cols", cols)
        d(self, "_dt", dt)
        d(self, "_dq", dq)
        d(self, "_inp", np.zeros((n, N_IN)))
        d(self, "_holds", (np.zeros(n, dtype=np.bool_), np.ones(n, dtype=np.bool_)))   # hold=False / True
        d(self, "_out", np.zeros((n, 1 + len(onames))))
        d(self, "_onames", onames)
        d(self, "_T", float(ctrl.period))
        d(self, "_n", n)
        # the adaptive gains' columns and bounds (with gains_out_of_bounds' tolerance), for the
        # safety stage's compiled guard (Safety.torque_ok)
        bounds = type(ctrl).gain_bounds
        lo, hi = np.full((len(bounds), n), -np.inf), np.full((len(bounds), n), np.inf)
        for g, (pl, ph) in enumerate(bounds.values()):
            if pl is not None:
                lo[g] = np.broadcast_to(np.asarray(ctrl.p[pl], dtype=float), (n,)) - 1e-9
            if ph is not None:
                hi[g] = np.broadcast_to(np.asarray(ctrl.p[ph], dtype=float), (n,)) + 1e-9
        d(self, "_bounds", (np.array([cols[name] for name in bounds], dtype=np.int64), lo, hi))
        views = {name: self._out[:, 1 + i] for i, name in enumerate(onames)}
        d(self, "_internals", MappingProxyType(views))
        if ctrl._ready:
            self._pull()

    # ---- the numpy controller's state <-> the lean arrays
    def _pull(self) -> None:
        """Copy the numpy controller's state in (after its reset: bumpless starts, swaps)."""
        c, st, n = self._c, self._st, self._n
        tde = c.tde
        if tde is not None:
            st[:, S_NHAT] = np.broadcast_to(tde.nhat if tde.nhat is not None else 0.0, (n,))
            f = tde.filter
            st[:, S_FY] = np.broadcast_to(f._y if getattr(f, "_y", None) is not None else 0.0, (n,))
            if f.order == 2 and getattr(f, "_y", None) is not None:
                st[:, S_FZ1] = np.broadcast_to(f._z1, (n,))
                st[:, S_FZ2] = np.broadcast_to(f._z2, (n,))
            for i, v in enumerate(tde._tau_hist):
                st[:, TDE_HEAD + i] = np.broadcast_to(v, (n,))
            for i, v in enumerate(tde._qdd_hist):
                st[:, TDE_HEAD + self._dt + i] = np.broadcast_to(v, (n,))
        st[:, S_OFF] = np.broadcast_to(c._offset, (n,))
        for name, col in self._cols.items():
            st[:, col] = np.broadcast_to(getattr(c, name), (n,))

    def reset(self, meas: Measurement, ref: Reference, tau0=None) -> None:
        self._c.reset(meas, ref, tau0)
        self._pull()

    def update(self, m: Measurement, r: Reference) -> np.ndarray:
        inp = self._inp
        hold = m.hold
        if type(hold) is bool:
            hold = self._holds[hold]
        # one compiled copy: column by column, numpy's per-call cost was more than the control law's
        held = _inputs(inp, m.q, m.qd, m.qdd, m.tau_last, hold, r.q, r.dq, r.ddq)
        if held and self._c.tde is not None:
            self._c.tde.held += 1
        self._kernel(self._p, self._st, inp, self._out, self._T)
        return self._out[:, 0].copy()

    @property
    def internals(self):
        return self._internals

    @property
    def kernel_out(self) -> np.ndarray:
        """The kernel's output: torque, then the internals (n, 1 + internals)."""
        return self._out

    @property
    def kernel_state(self) -> np.ndarray:
        return self._st

    @property
    def gain_guard(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(state columns of the adaptive gains, lower bounds, upper bounds (gains, n))."""
        return self._bounds

    def internals_finite(self) -> bool:
        """Every internal is a column of one output array: one sum tests them all (and the torque)."""
        return math.isfinite(float(self._out.sum()))

    def gains_out_of_bounds(self) -> list[str]:
        """The same bounds as the compiled guard's (gain_guard)."""
        cols, lo, hi = self._bounds
        return [name for g, name in enumerate(type(self._c).gain_bounds)
                if ((self._st[:, cols[g]] < lo[g]) | (self._st[:, cols[g]] > hi[g])).any()]

    # ---- everything else is the numpy controller's
    def __getattr__(self, name: str) -> Any:
        cols = object.__getattribute__(self, "_cols")
        if name in cols:
            return self._st[:, cols[name]]
        return getattr(object.__getattribute__(self, "_c"), name)

    def __setattr__(self, name: str, value: Any) -> None:
        if name in self._cols:
            self._st[:, self._cols[name]] = value
        elif hasattr(type(self), name):          # its own methods (a test may wrap update)
            object.__setattr__(self, name, value)
        else:
            setattr(self._c, name, value)


def lean(ctrl: Controller, n: int) -> Controller | LeanController:
    """The lean form of a single robot's controller (n joints) where one is compiled, else the
    controller itself (numba not installed, a controller without a kernel, a batch)."""
    if not HAVE_NUMBA or ctrl.name not in KERNELS or any(np.ndim(v) > 1 for v in ctrl.p.values()):
        return ctrl
    return LeanController(ctrl, n)


def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel now, not in the first control cycle."""
    if not HAVE_NUMBA:
        return
    for kernel, pnames, snames, onames in KERNELS.values():
        p = np.zeros((1, TDE_P + len(pnames)))
        p[:, TDE_P:] = 0.5
        st = np.zeros((1, TDE_HEAD + 2 + len(snames)))
        p[:, P_DT], p[:, P_DQ] = 1, 1
        kernel(p, st, np.zeros((1, N_IN)), np.zeros((1, 1 + len(onames))), 0.001)
    z = np.zeros(1)
    _inputs(np.zeros((1, N_IN)), z, z, z, z, np.zeros(1, dtype=np.bool_), z, z, z)
