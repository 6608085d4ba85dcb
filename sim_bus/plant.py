"""The simulated cable-driven robot: motor (1), cable compliance (3), rigid links (2).

Pure math: no CAN, no clock; time is an argument. Batched over a leading axis B
(many parameter sets or disturbances at once) with the same code as a single run.
Control torque is held over each period (zero-order hold) and integrated with
fixed-step RK4 at `substeps` per period (sim_bus.kernels). The rigid part is chosen by
`links.model`: planar_2r (the paper's substitute), single, or planar_chain (a vertical planar
chain of n links; its convention and algorithms are in sim_bus.kernels._chain_terms).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cdr_rt.config import DisturbanceConfig, PlantConfig

from . import kernels
from .kernels import CHAIN_HEAD, MODEL_2R, MODEL_CHAIN, MODEL_SINGLE

MODELS = {"planar_2r": MODEL_2R, "single": MODEL_SINGLE, "planar_chain": MODEL_CHAIN}


@dataclass
class PlantParams:
    """Plant parameters as arrays with a leading batch axis."""

    joint: np.ndarray   # (B, 6, n): I, Dm, KP, KD, Fv, Fc
    link: np.ndarray    # (B, 6) [a, b, d, G1, G2, friction velocity scale]; chain: (B, 6 + 4n), see kernels
    model: int
    n: int

    @classmethod
    def from_configs(cls, cfgs: Sequence[PlantConfig], n: int) -> PlantParams:
        models = {c.links.model for c in cfgs}
        if len(models) != 1:
            raise ValueError(f"a batch needs one link model, got {sorted(models)}")
        model = MODELS[models.pop()]
        joint = np.empty((len(cfgs), 6, n))
        link = np.zeros((len(cfgs), CHAIN_HEAD + 4 * n if model == MODEL_CHAIN else 6))
        for i, c in enumerate(cfgs):
            joint[i] = [c.motor.inertia, c.motor.damping, c.cable.stiffness, c.cable.damping,
                        c.friction.viscous, c.friction.coulomb]
            link[i] = _link_params(c, model, n)
        return cls(joint, link, model, n)


def _link_params(c: PlantConfig, model: int, n: int) -> list[float]:
    lk = c.links
    if model == MODEL_CHAIN:
        try:
            m, l, frac = (np.broadcast_to(np.asarray(v, dtype=float), (n,)) for v in
                          (lk.masses, lk.lengths, lk.com_fraction))
            inertia = (np.broadcast_to(np.asarray(lk.inertia, dtype=float), (n,)) if lk.inertia is not None
                       else m * l * l / 12.0)
        except ValueError:
            raise ValueError(f"planar_chain of {n} links needs one mass, length, com_fraction and inertia "
                             f"per link, got {lk.masses}, {lk.lengths}, {lk.com_fraction}, {lk.inertia}") from None
        return [lk.gravity, 0.0, 0.0, 0.0, 0.0, c.friction.velocity_scale, *m, *l, *(l * frac), *inertia]
    m = np.asarray(lk.masses, dtype=float)
    l = np.asarray(lk.lengths, dtype=float)
    lc = l * np.asarray(lk.com_fraction, dtype=float)
    inertia = np.asarray(lk.inertia, dtype=float) if lk.inertia is not None else m * l * l / 12.0
    g0 = lk.gravity
    vs = c.friction.velocity_scale
    if model == MODEL_2R:
        a = inertia[0] + inertia[1] + m[0] * lc[0] ** 2 + m[1] * (l[0] ** 2 + lc[1] ** 2)
        b = m[1] * l[0] * lc[1]
        d = inertia[1] + m[1] * lc[1] ** 2
        return [a, b, d, (m[0] * lc[0] + m[1] * l[0]) * g0, m[1] * lc[1] * g0, vs]
    return [inertia[0] + m[0] * lc[0] ** 2, 0.0, 0.0, m[0] * lc[0] * g0, 0.0, vs]


class Plant:
    """Batched plant state x (B, 4n) = [phi, phid, q, qd] with sensor and actuator models."""

    def __init__(self, params: PlantParams, period: float, substeps: int = 5,
                 sensors: Sequence | None = None, actuators: Sequence | None = None, seed: int = 0):
        self.p = params
        self.n = params.n
        self.B = params.joint.shape[0]
        self.period = float(period)
        self.substeps = int(substeps)
        self.h = self.period / self.substeps
        self.x = np.zeros((self.B, 4 * self.n))
        self.t = 0.0
        self.tau = np.zeros((self.B, self.n))          # torque applied over the last period (after actuator)
        self.dist = np.zeros((self.B, 3, self.n))       # disturbance A, omega, phase
        self._acc = np.zeros((self.B, 2 * self.n))
        self.seeds = [seed] * self.B
        self._set_sensor_actuator(sensors, actuators)
        self._noise_buf: np.ndarray | None = None
        self._noise_i: int

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_config(cls, cfg: PlantConfig, n: int, period: float, seed: int = 0) -> Plant:
        return cls.from_configs([cfg], n, period, seed)

    @classmethod
    def from_configs(cls, cfgs: Sequence[PlantConfig], n: int, period: float, seed: int = 0) -> Plant:
        subs = {c.substeps for c in cfgs}
        if len(subs) != 1:
            raise ValueError("a batch needs one substeps value")
        return cls(PlantParams.from_configs(cfgs, n), period, subs.pop(),
                   [c.sensor for c in cfgs], [c.actuator for c in cfgs], seed)

    def _set_sensor_actuator(self, sensors, actuators) -> None:
        n, B = self.n, self.B
        self.sensor_motor = np.zeros(B, dtype=bool)
        self.resolution = np.zeros((B, 1))              # rad per count, 0 = ideal
        self.noise = np.zeros((B, n))
        self.delay = 0
        self.tau_limit = np.full((B, n), np.inf)
        self.tau_quant = np.zeros((B, n))
        for i, s in enumerate(sensors or []):
            self.sensor_motor[i] = s.location == "motor"
            self.resolution[i] = (s.resolution_rad if s.resolution_rad is not None
                                  else 0.0 if s.bits is None else 2 * math.pi / 2**s.bits)
            self.noise[i] = s.noise_std
            self.delay = max(self.delay, s.delay_periods)
        for i, a in enumerate(actuators or []):
            if a.torque_limit is not None:
                self.tau_limit[i] = a.torque_limit
            self.tau_quant[i] = a.quantization
        self._meas_hist: list[np.ndarray] = []
        # Decided once, so the per-period path does only the work that is configured.
        self._any_motor = bool(np.any(self.sensor_motor))
        self._any_noise = bool(np.any(self.noise > 0))
        self._any_res = bool(np.any(self.resolution > 0))
        self._res_safe = np.where(self.resolution > 0, self.resolution, 1.0)
        self._any_quant = bool(np.any(self.tau_quant > 0))
        self._any_limit = bool(np.any(np.isfinite(self.tau_limit)))

    def set_seeds(self, seeds: Sequence[int]) -> None:
        """One noise stream per batch row, so a row's noise depends on its seed only."""
        self.seeds = list(seeds)
        self._noise_buf = None

    _CHUNK = 1024

    def _next_noise(self) -> np.ndarray:
        if self._noise_buf is None or self._noise_i >= self._CHUNK:
            if self._noise_buf is None:
                self._rngs = [np.random.default_rng(s) for s in self.seeds]
            self._noise_buf = np.stack([r.standard_normal((self._CHUNK, self.n)) for r in self._rngs], axis=1)
            self._noise_i = 0
        out = self._noise_buf[self._noise_i]
        self._noise_i += 1
        return out

    def set_disturbance(self, cfgs: DisturbanceConfig | Sequence[DisturbanceConfig]) -> None:
        cfgs = [cfgs] * self.B if isinstance(cfgs, DisturbanceConfig) else list(cfgs)
        for i, d in enumerate(cfgs):
            self.dist[i, 0] = d.amplitude
            self.dist[i, 1] = 2 * math.pi * d.frequency_hz
            self.dist[i, 2] = np.radians(d.phase_deg)

    # ------------------------------------------------------------------ state
    def reset(self, q, qd, phi=None, phid=None, t: float = 0.0) -> None:
        """Set the state; phi='equilibrium' deflects the cable to hold q against gravity."""
        n = self.n
        q = np.broadcast_to(np.asarray(q, dtype=float), (self.B, n))
        qd = np.broadcast_to(np.asarray(qd, dtype=float), (self.B, n))
        if isinstance(phi, str) and phi == "equilibrium":
            phi = q + self.gravity(q) / self.p.joint[:, 2]
        phi = q * 0 if phi is None else np.broadcast_to(np.asarray(phi, dtype=float), (self.B, n))
        phid = qd * 0 if phid is None else np.broadcast_to(np.asarray(phid, dtype=float), (self.B, n))
        self.x[:, 0:n], self.x[:, n:2 * n], self.x[:, 2 * n:3 * n], self.x[:, 3 * n:] = phi, phid, q, qd
        self.t = float(t)
        self.tau[:] = 0.0
        self._meas_hist = []
        self._noise_buf = None

    @property
    def phi(self) -> np.ndarray:
        return self.x[:, 0:self.n]

    @property
    def phid(self) -> np.ndarray:
        return self.x[:, self.n:2 * self.n]

    @property
    def q(self) -> np.ndarray:
        return self.x[:, 2 * self.n:3 * self.n]

    @property
    def qd(self) -> np.ndarray:
        return self.x[:, 3 * self.n:]

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """g(q) of eq (2), batched."""
        lk = self.p.link
        q = np.asarray(q, dtype=float)
        if self.p.model == MODEL_CHAIN:
            q = np.ascontiguousarray(np.broadcast_to(q, (self.B, self.n)))
            out = np.empty((self.B, self.n))
            kernels.chain_bias(q, np.zeros_like(q), lk, out)
            return out
        if self.p.model == MODEL_2R:
            c12 = np.cos(q[:, 0] + q[:, 1])
            return np.stack([lk[:, 3] * np.cos(q[:, 0]) + lk[:, 4] * c12, lk[:, 4] * c12], axis=1)
        return lk[:, 3:4] * np.cos(q)

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """M(q) of eq (2), batched: (B, n, n)."""
        lk = self.p.link
        if self.p.model == MODEL_CHAIN:
            q = np.ascontiguousarray(np.broadcast_to(np.asarray(q, dtype=float), (self.B, self.n)))
            out = np.empty((self.B, self.n, self.n))
            kernels.chain_mass_matrix(q, lk, out)
            return out
        if self.p.model == MODEL_2R:
            c2 = np.cos(q[:, 1])
            m00 = lk[:, 0] + 2 * lk[:, 1] * c2
            m01 = lk[:, 2] + lk[:, 1] * c2
            return np.stack([np.stack([m00, m01], -1), np.stack([m01, lk[:, 2] + 0 * c2], -1)], -2)
        return lk[:, 0].reshape(-1, 1, 1)

    def energy(self) -> np.ndarray:
        """Motor kinetic + link kinetic + gravity potential + cable spring energy (per batch)."""
        jp, lk = self.p.joint, self.p.link
        ke_m = 0.5 * np.sum(jp[:, 0] * self.phid ** 2, axis=1)
        spring = 0.5 * np.sum(jp[:, 2] * (self.phi - self.q) ** 2, axis=1)
        if self.p.model == MODEL_CHAIN:
            return ke_m + self._chain_link_energy() + spring
        M = self.mass_matrix(self.q)
        ke_l = 0.5 * np.einsum("bi,bij,bj->b", self.qd, M, self.qd)
        if self.p.model == MODEL_2R:
            pot = lk[:, 3] * np.sin(self.q[:, 0]) + lk[:, 4] * np.sin(self.q[:, 0] + self.q[:, 1])
        else:
            pot = lk[:, 3] * np.sin(self.q[:, 0])
        return ke_m + ke_l + pot + spring

    def _chain_link_energy(self) -> np.ndarray:
        """Kinetic + potential energy of the chain's links from their COM velocities and heights.

        Written from the kinematics alone (sum of m |v_c|^2 / 2 + J w^2 / 2 + m g0 y_c), not from
        M(q) and g(q), so that an energy test checks the kernel's dynamics independently.
        """
        n, lk = self.n, self.p.link
        h = CHAIN_HEAD
        m, l, lc, J = (lk[:, h + k * n:h + (k + 1) * n] for k in range(4))
        th = np.cumsum(self.q, axis=1)
        om = np.cumsum(self.qd, axis=1)
        c, s = np.cos(th), np.sin(th)
        zero = np.zeros((self.B, 1))
        py = np.concatenate([zero, np.cumsum(l * s, axis=1)[:, :-1]], axis=1)      # joint heights
        vpx = np.concatenate([zero, np.cumsum(-l * om * s, axis=1)[:, :-1]], axis=1)  # joint velocities
        vpy = np.concatenate([zero, np.cumsum(l * om * c, axis=1)[:, :-1]], axis=1)
        vcx, vcy = vpx - lc * om * s, vpy + lc * om * c
        ke = 0.5 * np.sum(m * (vcx ** 2 + vcy ** 2) + J * om ** 2, axis=1)
        return ke + np.sum(m * lk[:, 0:1] * (py + lc * s), axis=1)

    # ------------------------------------------------------------------ stepping
    def actuate(self, tau: np.ndarray) -> np.ndarray:
        """Actuator model: saturation, then quantization."""
        if self._any_limit:
            tau = np.minimum(np.maximum(tau, -self.tau_limit), self.tau_limit)
        if self._any_quant:
            q = self.tau_quant
            tau = np.where(q > 0, np.round(tau / np.where(q > 0, q, 1.0)) * q, tau)
        return tau

    def step(self, tau: np.ndarray) -> None:
        """Advance one control period holding tau (after the actuator model)."""
        self.apply(tau)
        self.advance()

    def apply(self, tau: np.ndarray) -> None:
        """Set the torque held over the next period (after the actuator model)."""
        self.tau[:] = self.actuate(tau)

    def advance_by(self, dt: float) -> None:
        """Integrate exactly dt (real time: catch up to 'now', not to the sub-step grid)."""
        m = max(1, int(math.ceil(dt / self.h - 1e-9)))
        kernels.rk4_period(self.x, self.tau, self.dist, self.t, dt / m, m, self.p.joint, self.p.link, self.p.model)
        self.t += dt

    def advance(self) -> None:
        """Integrate one period under the held torque."""
        kernels.rk4_period(self.x, self.tau, self.dist, self.t, self.h, self.substeps,
                           self.p.joint, self.p.link, self.p.model)
        self.t += self.period

    def accelerations(self) -> tuple[np.ndarray, np.ndarray]:
        """(phidd, qdd) at the current state under the current torque."""
        kernels.accelerations(self.x, self.tau, self.dist, self.t, self.p.joint, self.p.link,
                              self.p.model, self._acc)
        return self._acc[:, :self.n].copy(), self._acc[:, self.n:].copy()

    def lumped_n(self, mbar: np.ndarray) -> np.ndarray:
        """True N of eq (5) at the current state: N = tau - Mbar*qdd (eq 4), tau the held torque."""
        _, qdd = self.accelerations()
        return self.tau - mbar * qdd

    def measure(self) -> np.ndarray:
        """Sensor model: joint or motor side, encoder quantization, noise, delay in periods."""
        pos = np.where(self.sensor_motor[:, None], self.phi, self.q) if self._any_motor else self.q.copy()
        if self._any_noise:
            pos = pos + self.noise * self._next_noise()
        if self._any_res:
            res = self.resolution
            pos = np.where(res > 0, np.floor(pos / self._res_safe) * res, pos)
        if self.delay:
            self._meas_hist.append(pos)
            if len(self._meas_hist) > self.delay + 1:
                self._meas_hist.pop(0)
            return self._meas_hist[0]
        return pos
