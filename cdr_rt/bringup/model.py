"""What the robot file's model says about a joint at a pose: effective inertia, gravity, cable resonance.

Pure math on the robot file's `plant` section (control_law.md section 1), the same equations
the simulator integrates (sim_bus.plant), evaluated at one pose. On hardware the plant section
is the user's model of the robot; the bring-up tools measure against it and correct it.

Effective inertia at a cable-driven joint. A torque tau at motor i moves the motor (inertia I_i
of eq 1, referred to the joint) and, through the cable of eq 3, the links (eq 2). With the
other joints held (braked or position-controlled) and below the cable's resonance, motor and
link move together (phi_i ~ q_i), and the torque the joint's acceleration costs is

    J_i(q) = I_i + M_ii(q)          (the diagonal entry of the link mass matrix at the pose)

Exactly, for one joint with stiffness KP and the damping terms left out, tau/(s^2 q) =
(I + M) + I M s^2 / KP: at angular frequency w the apparent inertia is (I + M) - I M w^2 / KP,
lower by the fraction (w / w_c)^2 with w_c^2 = KP (I + M) / (I M), the cable's resonance. An
excitation band below w_c / 5 sees J_i within 4 %; above the resonance the torque sees the motor
alone (I_i) and the link lags. The identification keeps its band below `BAND_FRACTION` of the
model's resonance.
"""

from __future__ import annotations

import math

import numpy as np

from cdr_rt.config import PlantConfig
from sim_bus.plant import Plant

BAND_FRACTION = 0.2          # the excitation stays below this fraction of the cable resonance


def _plant(cfg: PlantConfig, n: int) -> Plant:
    return Plant.from_config(cfg, n, 0.001)


def link_inertia(cfg: PlantConfig, n: int, q: np.ndarray) -> np.ndarray:
    """M_ii(q): the links' inertia about each joint with the other joints held [kg m^2]."""
    m = _plant(cfg, n).mass_matrix(np.asarray(q, dtype=float)[None])[0]
    return np.diag(m).copy()


def effective_inertia(cfg: PlantConfig, n: int, q: np.ndarray) -> np.ndarray:
    """J_i(q) = I_i + M_ii(q), the inertia a joint's torque sees below the cable resonance."""
    return np.asarray(cfg.motor.inertia, dtype=float) + link_inertia(cfg, n, q)


def damping(cfg: PlantConfig) -> np.ndarray:
    """Dm_i + Fv_i: the viscous damping a joint's torque sees when motor and link move together."""
    return np.asarray(cfg.motor.damping, dtype=float) + np.asarray(cfg.friction.viscous, dtype=float)


def gravity(cfg: PlantConfig, n: int, q: np.ndarray) -> np.ndarray:
    """g(q) of eq 2: the torque each joint needs to hold the pose [N m]."""
    return _plant(cfg, n).gravity(np.asarray(q, dtype=float)[None])[0].copy()


def cable_resonance_hz(cfg: PlantConfig, n: int, q: np.ndarray) -> np.ndarray:
    """f_c = w_c / 2 pi, w_c^2 = KP (1/I + 1/M_ii): where motor and link stop moving together."""
    m = link_inertia(cfg, n, q)
    inertia = np.asarray(cfg.motor.inertia, dtype=float)
    kp = np.asarray(cfg.cable.stiffness, dtype=float)
    return np.sqrt(kp * (1.0 / inertia + 1.0 / m)) / (2 * math.pi)


__all__ = ["BAND_FRACTION", "cable_resonance_hz", "damping", "effective_inertia", "gravity", "link_inertia"]
