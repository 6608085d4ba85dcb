"""The simulated plant: energy conservation with RK4 order, static holding, batching."""

import dataclasses

import numpy as np

from sim_bus.plant import Plant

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
    from cdr_rt.config import LinksConfig, PlantConfig, MotorConfig, CableConfig, FrictionConfig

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
