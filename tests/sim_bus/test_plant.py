"""The simulated plant: energy conservation with RK4 order, static holding, batching; the n-link chain."""

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cdr_rt.config import (
    CableConfig,
    DisturbanceConfig,
    FrictionConfig,
    LinksConfig,
    MotorConfig,
    PlantConfig,
    load_run,
)
from cdr_rt.study.runner import simulate, with_overrides
from sim_bus import kernels
from sim_bus.plant import Plant

from helpers import CONFIGS, examples

T = 0.001


def conservative(cfg):
    """The paper plant with every dissipative term removed."""
    return dataclasses.replace(
        cfg,
        motor=dataclasses.replace(cfg.motor, damping=(0.0, 0.0)),
        cable=dataclasses.replace(cfg.cable, damping=(0.0, 0.0)),
        friction=dataclasses.replace(cfg.friction, viscous=(0.0, 0.0), coulomb=(0.0, 0.0)))


def energy_drift(cfg, substeps):
    p = Plant.from_config(dataclasses.replace(cfg, substeps=substeps), 2, T)
    p.reset(np.radians([10.0, -20.0]), np.radians([30.0, -40.0]), phi=np.radians([10.5, -19.0]))
    e0 = p.energy()[0]
    for _ in range(1000):  # 1 s, zero torque, no disturbance
        p.step(np.zeros(2))
    return abs(p.energy()[0] - e0) / abs(e0)


def test_energy_conserved_and_rk4_fourth_order(run_cfg):
    """1e-6 relative over 1 s at 20 sub-steps (h = 50 us); halving h shrinks the drift >= 2^4.

    Measured: 7.4e-7 at h = 50 us, ratio 31.9 per halving (RK4's energy error on an
    oscillator is O(h^6) per step, so the drift shows fifth order; the state error is fourth).
    """
    cfg = conservative(run_cfg.robot.plant)
    d10 = energy_drift(cfg, 10)     # h = 0.1 ms
    d20 = energy_drift(cfg, 20)     # h = 0.05 ms
    assert d20 < 1e-6
    assert d10 / d20 >= 16, d10 / d20


def _final_state(cfg, substeps):
    p = Plant.from_config(dataclasses.replace(cfg, substeps=substeps), 2, T)
    p.reset(np.radians([10.0, -20.0]), np.radians([30.0, -40.0]), phi=np.radians([10.5, -19.0]))
    for _ in range(200):
        p.step(np.array([2.0, -1.0]))
    return p.x[0].copy()


def test_state_error_is_fourth_order(run_cfg):
    """Global state error ~h^4 (measured ratio ~20 per halving at 5 -> 10 sub-steps).

    Coulomb friction is removed here: tanh(qd / 0.01) is nearly a step at zero velocity,
    and through it the error is not a smooth function of h (measured: non-monotonic).
    """
    cfg = run_cfg.robot.plant
    cfg = dataclasses.replace(cfg, friction=dataclasses.replace(cfg.friction, coulomb=(0.0, 0.0)))
    ref = _final_state(cfg, 160)
    e5 = np.max(np.abs(_final_state(cfg, 5) - ref))
    e10 = np.max(np.abs(_final_state(cfg, 10) - ref))
    assert 12 < e5 / e10 < 24, e5 / e10


def test_static_holding(run_cfg):
    cfg = run_cfg.robot.plant
    p = Plant.from_config(cfg, 2, T)
    q0 = np.radians([30.0, -45.0])
    p.reset(q0, np.zeros(2), phi="equilibrium")
    hold = p.gravity(q0[None, :])[0]          # tau = g(q) holds; the cable deflection carries it
    for _ in range(2000):
        p.step(hold)
    np.testing.assert_allclose(p.q[0], q0, atol=1e-9)
    np.testing.assert_allclose(p.qd[0], 0.0, atol=1e-7)
    # and without the holding torque the arm falls
    p.reset(q0, np.zeros(2), phi="equilibrium")
    for _ in range(200):
        p.step(np.zeros(2))
    assert np.max(np.abs(p.q[0] - q0)) > 1e-3


def test_batched_equals_single(run_cfg):
    base = run_cfg.robot.plant
    cfgs = [dataclasses.replace(base, cable=dataclasses.replace(base.cable, stiffness=(k, k / 2)))
            for k in (1e4, 2e4, 3e4)]
    batch = Plant.from_configs(cfgs, 2, T)
    singles = [Plant.from_config(c, 2, T) for c in cfgs]
    q0, qd0 = np.radians([5.0, 5.0]), np.radians([-5.0, 3.0])
    batch.reset(q0, qd0)
    for s in singles:
        s.reset(q0, qd0)
    rng = np.random.default_rng(0)
    for _ in range(300):
        tau = rng.normal(0, 5, (3, 2))
        batch.step(tau)
        for i, s in enumerate(singles):
            s.step(tau[i])
    for i, s in enumerate(singles):
        np.testing.assert_array_equal(batch.x[i], s.x[0])


def test_single_joint_model(run_cfg):
    cfg = PlantConfig(motor=MotorConfig((0.5,), (0.0,)), cable=CableConfig((2e4,), (0.0,)),
                      links=LinksConfig(model="single", masses=(1.0,), lengths=(0.5,), com_fraction=(0.5,),
                                        inertia=None, gravity=9.81),
                      friction=FrictionConfig((0.0,), (0.0,), 0.01))
    p = Plant.from_config(cfg, 1, T)
    p.reset([0.3], [0.0], phi=[0.3])
    e0 = p.energy()[0]
    for _ in range(500):
        p.step(np.zeros(1))
    assert abs(p.energy()[0] - e0) / abs(e0) < 1e-6
    assert p.q[0, 0] < 0.3  # gravity pulls a horizontal-ish pendulum down


def test_encoder_quantization_and_motor_side(run_cfg):
    cfg = dataclasses.replace(run_cfg.robot.plant,
                              sensor=dataclasses.replace(run_cfg.robot.plant.sensor, bits=12))
    p = Plant.from_config(cfg, 2, T)
    p.reset(np.array([0.1234567, -0.7654321]), np.zeros(2))
    res = 2 * np.pi / 4096
    m = p.measure()[0]
    assert np.all(np.abs(m - p.q[0]) < res) and np.allclose(m / res, np.round(m / res))
    motor = dataclasses.replace(cfg, sensor=dataclasses.replace(cfg.sensor, location="motor", bits=None))
    p = Plant.from_config(motor, 2, T)
    p.reset(np.array([0.1, 0.2]), np.zeros(2), phi=np.array([0.15, 0.25]))
    np.testing.assert_allclose(p.measure()[0], [0.15, 0.25])


def test_measurement_delay_and_actuator_saturation(run_cfg):
    cfg = dataclasses.replace(run_cfg.robot.plant,
                              sensor=dataclasses.replace(run_cfg.robot.plant.sensor, delay_periods=2),
                              actuator=dataclasses.replace(run_cfg.robot.plant.actuator, torque_limit=(5.0, 5.0),
                                                           quantization=(0.5, 0.5)))
    p = Plant.from_config(cfg, 2, T)
    p.reset(np.zeros(2), np.zeros(2))
    seen = []
    for _ in range(5):
        seen.append(p.measure()[0].copy())
        p.step(np.array([100.0, 1.26]))
        assert p.tau[0].tolist() == [5.0, 1.5]
    p2 = Plant.from_config(dataclasses.replace(cfg, sensor=run_cfg.robot.plant.sensor), 2, T)
    p2.reset(np.zeros(2), np.zeros(2))
    truths = []
    for _ in range(5):
        truths.append(p2.measure()[0].copy())
        p2.step(np.array([100.0, 1.26]))
    np.testing.assert_allclose(seen[4], truths[2])


def test_true_lumped_dynamics(run_cfg):
    """N of eq (5) computed term by term equals tau - Mbar*qdd."""
    p = Plant.from_config(run_cfg.robot.plant, 2, T)
    p.reset(np.radians([10.0, 20.0]), np.radians([5.0, -7.0]), phi=np.radians([10.2, 20.1]),
            phid=np.radians([4.0, -6.0]))
    p.set_disturbance(run_cfg.case.disturbance)
    for _ in range(3):
        p.step(np.array([3.0, 1.0]))
    mbar = np.array([0.15, 0.15])
    p.apply(np.array([2.0, -1.0]))
    n = p.lumped_n(mbar)[0]
    phidd, qdd = (a[0] for a in p.accelerations())
    jp = p.p.joint[0]
    M = p.mass_matrix(p.q)[0]
    q, qd, phid = p.q[0], p.qd[0], p.phid[0]
    lk = p.p.link[0]
    b = lk[1]
    C = np.array([[-b * np.sin(q[1]) * qd[1], -b * np.sin(q[1]) * (qd[0] + qd[1])], [b * np.sin(q[1]) * qd[0], 0]])
    g = p.gravity(p.q)[0]
    f = jp[4] * qd + jp[5] * np.tanh(qd / lk[5])
    td = p.dist[0, 0] * np.sin(p.dist[0, 1] * p.t + p.dist[0, 2])
    n_terms = (M - np.diag(mbar)) @ qdd + C @ qd + g + f + jp[0] * phidd + jp[1] * phid + td
    np.testing.assert_allclose(n, n_terms, rtol=1e-9, atol=1e-9)


# ---------------------------------------------------------------- planar_chain: n links


def chain_cfg(n, substeps=5, dissipative=True):
    """A planar_chain of n links getting lighter, shorter and softer towards the tip."""
    i = np.arange(n)
    z = (0.0,) * n
    return PlantConfig(
        motor=MotorConfig(tuple(0.05 * 0.7 ** i), tuple(0.01 * 0.7 ** i) if dissipative else z),
        cable=CableConfig(tuple(2e3 * 0.6 ** i), tuple(2.0 * 0.6 ** i) if dissipative else z),
        links=LinksConfig(model="planar_chain", masses=tuple(0.8 ** i), lengths=tuple(0.25 * 0.9 ** i),
                          com_fraction=tuple(0.4 + 0.02 * i), inertia=None, gravity=9.81),
        friction=FrictionConfig(tuple(0.05 * 0.7 ** i) if dissipative else z,
                                tuple(0.02 * 0.7 ** i) if dissipative else z, 0.01),
        substeps=substeps)


def _as_chain(cfg):
    return dataclasses.replace(cfg, links=dataclasses.replace(cfg.links, model="planar_chain"))


def test_chain_of_two_links_is_planar_2r_over_case1():
    """The n-link kernel with n = 2 reproduces the hand-written planar_2r kernel over the whole
    20 s case-1 study run (same initial state, the controller closing the loop on each).

    Measured: positions agree to 3e-13 rad, velocities to 4e-12 rad/s, torques to 5e-10 of
    224 N m. The two kernels round differently (M by composite bodies in world coordinates, qdd by
    L D L^T instead of the explicit 2x2 inverse), ~1e-16 per evaluation; the TDE differentiates
    twice (1/T^2) and so feeds that back into the torque, which is why the torque and velocity
    bounds are relative to their peaks. Open loop the same torques diverge (the arm is unstable
    under gravity: 1e-14 grows to 5e-4 in 20 s), so a replay is no test of the kernel.
    """
    run = load_run(CONFIGS / "runs" / "study_case1.yaml")
    assert run.robot.plant.links.model == "planar_2r"
    ref = simulate(run, record=True)
    new = simulate(with_overrides(run, {"robot.plant.links.model": "planar_chain"}), record=True)
    assert ref.series["q"].shape == new.series["q"].shape == (20000, 1, 2)
    assert np.max(np.abs(new.series["q"] - ref.series["q"])) <= 1e-12
    for key in ("qd", "tau", "n_true"):
        scale = np.max(np.abs(ref.series[key]))
        assert np.max(np.abs(new.series[key] - ref.series[key])) <= 1e-11 * scale, key
    np.testing.assert_allclose(new.metrics[0]["rms_deg_after_1s"], ref.metrics[0]["rms_deg_after_1s"], rtol=1e-9)


@settings(max_examples=examples(40), deadline=None)
@given(st.lists(st.floats(-3.0, 3.0), min_size=10, max_size=10))
def test_chain_of_two_links_has_the_planar_2r_terms(run_cfg, v):
    """M(q), g(q) and (phidd, qdd) of the chain with n = 2 equal planar_2r's to 1e-12 anywhere."""
    base = run_cfg.robot.plant
    p2, pc = Plant.from_config(base, 2, T), Plant.from_config(_as_chain(base), 2, T)
    q, qd = np.array(v[0:2]), np.array(v[2:4]) * 3
    phi, phid, tau = q + np.array(v[4:6]) * 1e-3, qd + np.array(v[6:8]), np.array(v[8:10]) * 50
    for p in (p2, pc):
        p.reset(q, qd, phi, phid)
        p.set_disturbance(run_cfg.case.disturbance)
        p.apply(tau)
    np.testing.assert_allclose(pc.mass_matrix(q[None]), p2.mass_matrix(q[None]), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(pc.gravity(q[None]), p2.gravity(q[None]), rtol=1e-12, atol=1e-12)
    for a2, ac in zip(p2.accelerations(), pc.accelerations()):
        np.testing.assert_allclose(ac, a2, rtol=1e-12, atol=1e-12 * np.max(np.abs(a2)))
    np.testing.assert_allclose(pc.energy(), p2.energy(), rtol=1e-12, atol=1e-12)


def _chain_energy_drift(n, substeps):
    p = Plant.from_config(chain_cfg(n, substeps, dissipative=False), n, T)
    rng = np.random.default_rng(n)
    q0 = np.r_[1.0, rng.uniform(-0.3, 0.3, n - 1)]          # lifted: the arm swings through
    p.reset(q0, rng.uniform(-1, 1, n), phi=q0 + rng.uniform(-0.02, 0.02, n))
    e0 = p.energy()[0]
    for _ in range(1000):  # 1 s, zero torque, no disturbance
        p.step(np.zeros(n))
    assert np.max(np.abs(p.q[0] - q0)) > 1.0                 # it swings through (measured: > 4 rad)
    return abs(p.energy()[0] - e0) / abs(e0)


@pytest.mark.parametrize("n", [3, 6, 12])
def test_chain_conserves_energy_with_rk4_order(n):
    """Torque, damping and friction off: energy (written from the links' kinematics, not from M and
    g) is conserved to 1e-7 over 1 s at h = 50 us, and the drift shrinks >= 2^4 per halving of h.

    Measured: 9e-9, 2e-8, 3e-9 (n = 3, 6, 12) at h = 50 us; 32 per halving (fifth order, as the
    two-link test). A wrong Coriolis or gravity term of the kernel breaks both.
    """
    d10 = _chain_energy_drift(n, 10)
    d20 = _chain_energy_drift(n, 20)
    assert d20 < 1e-7, d20
    assert d10 / d20 >= 16, d10 / d20


def _lagrange_terms(q, lk, n):
    """M(q) and g(q) of a planar chain from its COM Jacobians (independent of the kernel)."""
    h = kernels.CHAIN_HEAD
    m, l, lc, J = (lk[h + k * n:h + (k + 1) * n] for k in range(4))
    th = np.cumsum(q)
    perp = np.stack([-np.sin(th), np.cos(th)], axis=1)          # d u(theta) / d theta
    M = np.zeros((n, n))
    g = np.zeros(n)
    for i in range(n):
        Jv = np.zeros((2, n))
        for j in range(i + 1):                                  # joint j moves link i's COM
            Jv[:, j] = sum(l[k] * perp[k] for k in range(j, i)) + lc[i] * perp[i]
        Jw = (np.arange(n) <= i).astype(float)
        M += m[i] * Jv.T @ Jv + J[i] * np.outer(Jw, Jw)
        g += m[i] * lk[0] * Jv[1]                               # dV/dq, V = sum m g0 y_c
    return M, g


@settings(max_examples=examples(20), deadline=None)
@given(st.sampled_from([1, 3, 7]), st.integers(0, 2**32 - 1))
def test_chain_dynamics_are_the_lagrangian_ones(n, seed):
    """Kernel M (composite bodies) and C qd + g (Newton-Euler) against Lagrange's equations:
    M = sum m J_v^T J_v + J J_w^T J_w, g = dV/dq, C qd with Christoffel symbols of M (central
    differences, so 1e-7)."""
    rng = np.random.default_rng(seed)
    p = Plant.from_config(chain_cfg(n), n, T)
    lk = p.p.link[0]
    q, qd = rng.uniform(-2, 2, n), rng.uniform(-3, 3, n)
    M, g = _lagrange_terms(q, lk, n)
    np.testing.assert_allclose(p.mass_matrix(q[None])[0], M, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(p.gravity(q[None])[0], g, rtol=1e-12, atol=1e-12)
    eps = 1e-6
    dM = np.stack([(_lagrange_terms(q + eps * e, lk, n)[0] - _lagrange_terms(q - eps * e, lk, n)[0]) / (2 * eps)
                   for e in np.eye(n)])                         # dM[i] = dM / dq_i
    gamma = 0.5 * (np.einsum("ikj->kij", dM) + np.einsum("jki->kij", dM) - dM)   # Gamma[k, i, j]
    cqd = np.einsum("kij,i,j->k", gamma, qd, qd)
    bias = np.empty((1, n))
    kernels.chain_bias(q[None], qd[None], p.p.link, bias)
    np.testing.assert_allclose(bias[0] - g, cqd, rtol=1e-7, atol=1e-7 * (np.max(np.abs(cqd)) + np.max(np.abs(g))))


def test_chain_batched_equals_single():
    """Rows with different cables and masses, one kernel call: each row equals its run alone."""
    n = 6
    base = chain_cfg(n)
    cfgs = [dataclasses.replace(base,
                                cable=dataclasses.replace(base.cable,
                                                          stiffness=tuple(k * np.array(base.cable.stiffness))),
                                links=dataclasses.replace(base.links, masses=tuple(s * np.array(base.links.masses))))
            for k, s in ((1.0, 1.0), (0.5, 1.3), (2.0, 0.7))]
    batch = Plant.from_configs(cfgs, n, T)
    singles = [Plant.from_config(c, n, T) for c in cfgs]
    q0, qd0 = np.radians(np.linspace(-10, 10, n)), np.radians(np.linspace(5, -5, n))
    dist = [DisturbanceConfig(tuple(a * 0.5 ** np.arange(n)), 0.25, (0.0,) * n) for a in (0.0, 1.0, 2.0)]
    batch.reset(q0, qd0, phi="equilibrium")
    batch.set_disturbance(dist)
    for s, d in zip(singles, dist):
        s.reset(q0, qd0, phi="equilibrium")
        s.set_disturbance(d)
    rng = np.random.default_rng(0)
    for _ in range(300):
        tau = rng.normal(0, 2, (3, n))
        batch.step(tau)
        for i, s in enumerate(singles):
            s.step(tau[i])
    for i, s in enumerate(singles):
        np.testing.assert_array_equal(batch.x[i], s.x[0])
        np.testing.assert_array_equal(batch.accelerations()[1][i], s.accelerations()[1][0])
    assert np.max(np.abs(batch.x[0] - batch.x[1])) > 1e-3      # the rows really differ


def test_chain_static_holding():
    """tau = g(q) with the cables deflected to carry it holds a 12-link arm; without it, it falls."""
    n = 12
    p = Plant.from_config(chain_cfg(n), n, T)
    q0 = np.radians(np.linspace(30, -30, n))
    p.reset(q0, np.zeros(n), phi="equilibrium")
    hold = p.gravity(q0[None])[0]
    for _ in range(2000):
        p.step(hold)
    np.testing.assert_allclose(p.q[0], q0, atol=1e-9)
    np.testing.assert_allclose(p.qd[0], 0.0, atol=1e-7)
    p.reset(q0, np.zeros(n), phi="equilibrium")
    for _ in range(200):
        p.step(np.zeros(n))
    assert np.max(np.abs(p.q[0] - q0)) > 1e-3


def test_chain_true_lumped_dynamics():
    """N of eq (5) for the chain, term by term, equals tau - Mbar*qdd."""
    n = 5
    p = Plant.from_config(chain_cfg(n), n, T)
    p.set_disturbance(DisturbanceConfig((1.0,) * n, 0.25, tuple(np.linspace(0, 90, n))))
    rng = np.random.default_rng(3)
    q = rng.uniform(-1, 1, n)
    p.reset(q, rng.uniform(-1, 1, n), phi=q + 1e-3, phid=rng.uniform(-1, 1, n))
    for _ in range(3):
        p.step(rng.normal(0, 1, n))
    mbar = np.full(n, 0.01)
    p.apply(rng.normal(0, 1, n))
    N = p.lumped_n(mbar)[0]
    phidd, qdd = (a[0] for a in p.accelerations())
    jp, lk = p.p.joint[0], p.p.link[0]
    M = p.mass_matrix(p.q)[0]
    bias = np.empty((1, n))
    kernels.chain_bias(p.q, p.qd, p.p.link, bias)
    qd, phid = p.qd[0], p.phid[0]
    f = jp[4] * qd + jp[5] * np.tanh(qd / lk[5])
    td = p.dist[0, 0] * np.sin(p.dist[0, 1] * p.t + p.dist[0, 2])
    n_terms = (M - np.diag(mbar)) @ qdd + bias[0] + f + jp[0] * phidd + jp[1] * phid + td
    np.testing.assert_allclose(N, n_terms, rtol=1e-9, atol=1e-9)
