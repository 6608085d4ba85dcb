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

from cdr_rt.controllers.base import Controller, Measurement, Reference, integrate, limit_direction
from cdr_rt.controllers.nftsm import lambdas, surface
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


class PidNftsm(Controller):
    """tau = Mbar*u + Nhat (15), u of (16), sPID of (10)-(11), reaching law (13), gain law (14)."""

    name = "pid_nftsm"
    label = "proposed"
    adaptive_gain = "k3hat"
    sliding_variable = "s_pid"
    Gains = PidNftsmGains
    gain_bounds = {"k3hat": ("k3min", "k3max")}
    _state_names = ("int_s", "int_reach", "k3hat", "tau_cmd")
    tracks_command = True
    int_s: np.ndarray
    int_reach: np.ndarray
    tau_cmd: np.ndarray

    def __init__(self, params, period, estimation=None, bumpless_time=0.05, torque_lag=0):
        super().__init__(params, period, estimation, bumpless_time, torque_lag)
        p = self.p
        p["lam1"], p["lam2"] = lambdas(p["rho1"], p["rho2"], p["delta"])
        p["k3mid"] = 0.5 * (p["k3min"] + p["k3max"])
        if p.get("k3_init") is None:
            p["k3_init"] = p["k3min"]

    def _init(self, shape):
        super()._init(shape)
        self.k3hat = np.broadcast_to(self.p["k3_init"], shape).astype(float)

    def _update(self, m: Measurement, r: Reference) -> np.ndarray:
        p = self.p
        T = self.period
        e = r.q - m.q
        ed = r.dq - m.qd
        edd = r.ddq - m.qdd
        w, wd, _ = surface(e, ed, p["eta1"], p["eta2"], p["rho1"], p["rho2"], p["delta"], p["lam1"], p["lam2"])
        s = ed + p["eta1"] * e + p["eta2"] * w                                    # (6)
        sd = edd + p["eta1"] * ed + p["eta2"] * wd                                # (11)
        lim = limit_direction(self.tau_cmd, m.tau_last, p["windup_band"]) if p["anti_windup"] else 0.0
        self.int_s = integrate(self.int_s, T * s, lim)
        s_pid = p["kp"] * s + p["ki"] * self.int_s + p["kd"] * sd                 # (10)
        sgn = np.sign(s_pid)
        a = np.abs(s_pid)
        k3 = self._adapt(self.k3hat, a)                                           # (14)
        self.k3hat = np.where(lim != 0, np.minimum(k3, self.k3hat), k3)
        reach = p["k1"] * s_pid + p["k2"] * a ** p["beta"] * sgn + self.k3hat * sgn  # (13)
        self.int_reach = integrate(self.int_reach, T * reach, lim)
        u = r.ddq + p["eta1"] * ed + p["eta2"] * wd + (p["kp"] * s + p["ki"] * self.int_s
                                                       + self.int_reach) / p["kd"]  # (16)
        assert self.tde is not None           # uses_tde: made in __init__
        nhat = self.tde.update(m.qdd, m.tau_last, m.hold)                                 # (18)
        tau = p["mbar"] * u + nhat                                                # (15), (19)
        self._internals = {"e": e, "ed": ed, "s": s, "s_pid": s_pid, "k3hat": self.k3hat,
                           "nhat": nhat, "int_s": self.int_s, "int_reach": self.int_reach}
        return tau

    def _adapt(self, k3: np.ndarray, a: np.ndarray) -> np.ndarray:
        """One Euler step of eq (14), then kept inside [k3min, k3max].

        At a bound: d/dt k3hat = eps*|sPID|*sgn(k3mid - k3hat) (pushed back inside).
        Inside: eps*|st|^sgn(|sPID|-Theta)*sgn(|sPID|-Theta), i.e. grows as eps*|sPID|
        above Theta and shrinks as eps/(|sPID|+varphi) below it (0 exactly at Theta).
        """
        p = self.p
        lo, hi = p["k3min"], p["k3max"]
        at_bound = (k3 >= hi) | (k3 <= lo)
        d = np.sign(a - p["theta"])
        inside = np.where(d > 0, a, -1.0 / (a + p["varphi"])) * (d != 0)
        rate = p["eps"] * np.where(at_bound, a * np.sign(p["k3mid"] - k3), inside)
        return np.clip(k3 + self.period * rate, lo, hi)

    # Bumpless starts use the base class's decaying torque offset: absorbing the mismatch into
    # int_reach instead acts like an initial sPID error that the reaching law (k1 = 1/s) takes
    # about a second to remove (measured: a visible lag after every start and swap).
