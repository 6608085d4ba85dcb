"""The proposed control: TDE + PID-NFTSM manifold + combined adaptive reaching law.

Wang et al. 2021, eqs (6)-(19) with the bounded adaptive gain (14), and an anti-windup the paper
(which has no actuator limit) does not need but a robot with torque and torque-rate limits does:

- TDE (18) pairs the acceleration with the torque that was applied, after the safety stage's clamp
  and rate limit (the loop passes that torque as Measurement.tau_last), as Chang & Park
  ("On improving time-delay control under certain hard nonlinearities", Mechatronics 13, 2003)
  prescribe for TDC under saturation: TDE is then incremental in the applied torque and does not
  wind up itself.
- The two integrals of (10) and (16) (of s and of the reaching law) integrate conditionally
  (Astrom & Hagglund, Advanced PID Control, 2006, sec. 3.5): while the last command was limited,
  an increment that would push the torque further into the limit is skipped.
- The adaptive gain (14) does not grow while the output is limited (it may shrink): adaptation
  frozen under input saturation, as in Karason & Annaswamy ("Adaptive control in the presence of
  input constraints", IEEE TAC 39(11), 1994); a growing k3hat would only feed the windup.

Where no limit binds, the applied torque is the command bit for bit and the law is the paper's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cdr_rt.controllers.base import Controller
from cdr_rt.controllers.kernel import (
    IN,
    TDE_PARAMS,
    TDE_STATE,
    TP,
    integrate,
    layout,
    limit_direction,
    njit,
    offset,
    row_kernel,
    sgn,
    surface,
    tde,
)
from cdr_rt.controllers.nftsm import lambdas
from cdr_rt.schema import Vec, in_range, nonneg, positive, spec


@dataclass(frozen=True)
class PidNftsmGains:
    eta1: Vec = spec(1.0, positive(), doc="linear surface gain (eq 6)")
    eta2: Vec = spec(1.0, positive(), doc="terminal surface gain (eq 6)")
    rho1: Vec = spec(0.9, in_range(0.5, 1), doc="0.5 < rho1 < 1 (eq 6)")
    rho2: Vec = spec(1.05, in_range(1, 2), doc="1 < rho2 < 2 (eq 7)")
    delta: Vec = spec(0.01, positive(), doc="Delta, the near-zero band of eq (7) [rad]")
    kp: Vec = spec(80.0, positive(), doc="PID manifold proportional gain (eq 10)")
    ki: Vec = spec(6.0, positive(), doc="PID manifold integral gain (eq 10)")
    kd: Vec = spec(1.0, positive(), doc="PID manifold derivative gain (eq 10)")
    k1: Vec = spec(1.0, positive(), doc="reaching law linear gain (eq 13)")
    k2: Vec = spec(1.0, positive(), doc="reaching law power gain (eq 13)")
    beta: Vec = spec(0.6, in_range(0, 1), doc="0 < beta < 1 (eq 13)")
    k3min: Vec = spec(1.0, positive(), doc="lower bound of k3hat (eq 14)")
    k3max: Vec = spec(20.0, positive(), doc="upper bound of k3hat (eq 14)")
    k3_init: Vec | None = spec(None, doc="k3hat(0); defaults to k3min")
    eps: Vec = spec((0.5, 0.3), positive(), doc="adaptation rate epsilon (eq 14)")
    theta: Vec = spec(0.5, positive(), doc="Theta, the band of |sPID| where k3hat shrinks (eq 14)")
    varphi: Vec = spec(0.01, positive(), doc="keeps the shrink rate finite as sPID -> 0 (eq 14)")
    mbar: Vec = spec(0.15, positive(), doc="Mbar, the TDE inertia gain (eq 15) [kg m^2]")
    anti_windup: bool = spec(True, doc="conditional integration of (10), (16) and no growth of k3hat (14) while "
                                       "the applied torque differs from the command (a limit binds)")
    windup_band: Vec = spec(1e-9, nonneg(), doc="excess of command over applied torque [N m] below which the "
                                                 "output counts as unlimited (raise it above half an actuator's "
                                                 "torque step where one rounds the torque)")

    def check(self, err) -> None:
        if any(lo >= hi for lo, hi in zip(*_bcast(self.k3min, self.k3max))):
            err("k3min", f"must be below k3max (0 < k3min < k3max), got k3min={self.k3min}, k3max={self.k3max}")
        if self.k3_init is not None and any(not (lo <= k <= hi) for k, lo, hi in
                                            zip(*_bcast(self.k3_init, self.k3min, self.k3max))):
            err("k3_init", f"must lie in [k3min, k3max], got {self.k3_init}")


def _bcast(*vecs):
    n = max(len(v) for v in vecs)
    return [v * n if len(v) == 1 else v for v in vecs]


P = layout("PidNftsmParams", *TDE_PARAMS, "eta1", "eta2", "rho1", "rho2", "delta", "kp", "ki", "kd", "k1", "k2",
           "beta", "k3min", "k3max", "k3mid", "eps", "theta", "varphi", "lam1", "lam2", "anti_windup", "windup_band")
S = layout("PidNftsmState", *TDE_STATE, "int_s", "int_reach", "k3hat", "tau_cmd")
O = layout("PidNftsmOut", "tau", "e", "ed", "s", "s_pid", "k3hat", "nhat", "int_s", "int_reach")


@njit(cache=True, inline="always")
def adapt(k3_old, a, lo, hi, mid, eps, theta, varphi, T):
    """One Euler step of eq (14), then kept inside [k3min, k3max].

    At a bound: d/dt k3hat = eps*|sPID|*sgn(k3mid - k3hat) (pushed back inside).
    Inside: eps*|st|^sgn(|sPID|-Theta)*sgn(|sPID|-Theta), i.e. grows as eps*|sPID|
    above Theta and shrinks as eps/(|sPID|+varphi) below it (0 exactly at Theta).
    """
    d = sgn(a - theta)
    if k3_old >= hi or k3_old <= lo:
        rate = eps * (a * sgn(mid - k3_old))
    else:
        rate = eps * ((a if d > 0 else -1.0 / (a + varphi)) * (1.0 if d != 0 else 0.0))
    return min(max(k3_old + T * rate, lo), hi)


@row_kernel
def step(p, st, inp, out, T):
    for j in range(inp.shape[0]):
        eta1, eta2, kp, ki, kd = p[j, P.eta1], p[j, P.eta2], p[j, P.kp], p[j, P.ki], p[j, P.kd]
        lim = limit_direction(p[j, P.anti_windup], st[j, S.tau_cmd], inp[j, IN.tau], p[j, P.windup_band])
        e = inp[j, IN.rq] - inp[j, IN.q]
        ed = inp[j, IN.rdq] - inp[j, IN.qd]
        edd = inp[j, IN.rddq] - inp[j, IN.qdd]
        w, wd, _ = surface(e, ed, eta1, eta2, p[j, P.rho1], p[j, P.rho2], p[j, P.delta], p[j, P.lam1],
                           p[j, P.lam2])
        s = ed + eta1 * e + eta2 * w                                        # (6)
        sd = edd + eta1 * ed + eta2 * wd                                    # (11)
        int_s = integrate(st[j, S.int_s], T * s, lim)
        s_pid = kp * s + ki * int_s + kd * sd                               # (10)
        sg = sgn(s_pid)
        a = abs(s_pid)
        k3_old = st[j, S.k3hat]
        k3 = adapt(k3_old, a, p[j, P.k3min], p[j, P.k3max], p[j, P.k3mid], p[j, P.eps], p[j, P.theta],
                   p[j, P.varphi], T)                                       # (14)
        if lim != 0.0:                                                      # no growth while limited
            k3 = min(k3, k3_old)
        reach = p[j, P.k1] * s_pid + p[j, P.k2] * a ** p[j, P.beta] * sg + k3 * sg   # (13)
        int_reach = integrate(st[j, S.int_reach], T * reach, lim)
        u = inp[j, IN.rddq] + eta1 * ed + eta2 * wd + (kp * s + ki * int_s + int_reach) / kd   # (16)
        nhat = tde(p, st, j, inp[j, IN.qdd], inp[j, IN.tau], inp[j, IN.hold], len(S))   # (18)
        tau = offset(p, st, j, p[j, TP.mbar] * u + nhat)                    # (15), (19)
        st[j, S.int_s], st[j, S.int_reach], st[j, S.k3hat], st[j, S.tau_cmd] = int_s, int_reach, k3, tau
        out[j, O.tau], out[j, O.e], out[j, O.ed], out[j, O.s], out[j, O.s_pid] = tau, e, ed, s, s_pid
        out[j, O.k3hat], out[j, O.nhat], out[j, O.int_s], out[j, O.int_reach] = k3, nhat, int_s, int_reach


_adapt = np.vectorize(adapt, otypes=[float])


class PidNftsm(Controller):
    """tau = Mbar*u + Nhat (15), u of (16), sPID of (10)-(11), reaching law (13), gain law (14)."""

    name = "pid_nftsm"
    label = "proposed"
    adaptive_gain = "k3hat"
    sliding_variable = "s_pid"
    Gains = PidNftsmGains
    gain_bounds = {"k3hat": ("k3min", "k3max")}
    tracks_command = True
    kernel = step
    P, S, O = P, S, O
    int_s: np.ndarray
    int_reach: np.ndarray
    k3hat: np.ndarray
    tau_cmd: np.ndarray

    def __init__(self, params, period, estimation=None, bumpless_time=0.05, torque_lag=0):
        super().__init__(params, period, estimation, bumpless_time, torque_lag)
        p = self.p
        p["lam1"], p["lam2"] = lambdas(p["rho1"], p["rho2"], p["delta"])
        p["k3mid"] = 0.5 * (p["k3min"] + p["k3max"])
        if p.get("k3_init") is None:
            p["k3_init"] = p["k3min"]

    def _init(self, shape):
        self.k3hat = self.p["k3_init"]

    def _adapt(self, k3: np.ndarray, a: np.ndarray) -> np.ndarray:
        """eq (14) (the kernel's `adapt`) on arrays."""
        p = self.p
        return _adapt(k3, a, p["k3min"], p["k3max"], p["k3mid"], p["eps"], p["theta"], p["varphi"], self.period)

    # Bumpless starts use the base class's decaying torque offset: absorbing the mismatch into
    # int_reach instead acts like an initial sPID error that the reaching law (k1 = 1/s) takes
    # about a second to remove (measured: a visible lag after every start and swap).
