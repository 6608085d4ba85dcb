"""Controllers: bounded adaptive gain, Van's singular term and drift, batching, independence, bumpless reset."""

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cdr_rt.config import load_section
from cdr_rt.controllers import REGISTRY, Measurement, Reference, make_controller
from cdr_rt.controllers.base import params_as_arrays
from cdr_rt.schema import ConfigError

from helpers import CONTROLLERS, controller_cfg, examples

T = 0.001


def ctrl(name, n=2):
    return make_controller(controller_cfg(name, n), T)


def meas(q, qd=None, qdd=None, tau=None):
    q = np.asarray(q, float)
    z = np.zeros_like(q)
    return Measurement(q, z if qd is None else np.asarray(qd, float), z if qdd is None else np.asarray(qdd, float),
                       z if tau is None else np.asarray(tau, float))


def ref(q, dq=None, ddq=None):
    q = np.asarray(q, float)
    z = np.zeros_like(q)
    return Reference(q, z if dq is None else np.asarray(dq, float), z if ddq is None else np.asarray(ddq, float))


# ----------------------------------------------------------------- eq (14)
@settings(max_examples=examples(200), deadline=None)
@given(st.lists(st.floats(min_value=-1e6, max_value=1e6, allow_nan=False), min_size=1, max_size=300),
       st.floats(min_value=1.0, max_value=20.0))
def test_k3hat_never_leaves_bounds(seq, k0):
    c = ctrl("pid_nftsm")
    c.reset(meas([0.0, 0.0]), ref([0.0, 0.0]))
    k3 = np.array([k0, k0])
    for s in seq:
        k3 = c._adapt(k3, np.abs(np.array([s, -s])))
        assert np.all(k3 >= c.p["k3min"]) and np.all(k3 <= c.p["k3max"])


def test_k3hat_regimes():
    c = ctrl("pid_nftsm")
    c.reset(meas([0.0, 0.0]), ref([0.0, 0.0]))
    theta = c.p["theta"][0]
    mid = np.array([10.0, 10.0])
    assert np.all(c._adapt(mid, np.array([2 * theta] * 2)) > mid)        # above Theta: grows
    assert np.all(c._adapt(mid, np.array([0.5 * theta] * 2)) < mid)      # below Theta: shrinks
    assert np.all(c._adapt(mid, np.array([theta] * 2)) == mid)          # at Theta: sgn(0) = 0
    up = c._adapt(mid, np.array([2 * theta] * 2)) - mid
    assert up == pytest.approx(T * c.p["eps"] * 2 * theta)              # eps*|sPID|
    down = mid - c._adapt(mid, np.array([0.0] * 2))
    assert down == pytest.approx(T * c.p["eps"] / c.p["varphi"])        # eps/(0 + varphi)
    top = c.p["k3max"].copy()
    assert np.all(c._adapt(top, np.array([5.0] * 2)) < top)              # at k3max: pushed inside
    bottom = c.p["k3min"].copy()
    assert np.all(c._adapt(bottom, np.array([0.01] * 2)) > bottom)       # at k3min: pushed inside


def test_k3hat_rises_when_error_grows_and_falls_back():
    c = ctrl("pid_nftsm")
    c.reset(meas([0.0, 0.0]), ref([0.0, 0.0]))
    tau = np.zeros(2)
    for _ in range(200):                  # tau_last: the torque applied, i.e. the last command (no limit)
        tau = c.update(meas([-0.05, -0.05], tau=tau), ref([0.0, 0.0]))
    high = c.internals["k3hat"].copy()
    assert np.all(high > c.p["k3min"] + 0.1)
    for _ in range(3000):
        c.update(meas([0.0, 0.0], tau=c.update(meas([0.0, 0.0]), ref([0.0, 0.0]))), ref([0.0, 0.0]))
    assert np.all(c.internals["k3hat"] < high)


# ----------------------------------------------------------------- Van, eqs (20)-(26)
def test_van_u_hat_grows_as_ed_vanishes_and_stays_finite():
    vals = []
    sing = []
    for ed in (1e-2, 1e-3, 1e-5, 1e-8, 0.0):
        c = ctrl("van_pid_nftsm")
        c.reset(meas([0.0, 0.0]), ref([0.0, 0.0]))
        # a position error of 0.1 rad dominates s1, so u_hat follows |ed|^(1-th2)
        c.update(meas([-0.1, -0.1], qd=[-ed, -ed]), ref([0.0, 0.0]))
        vals.append(abs(c.internals["u_hat"][0]))
        sing.append(c.internals["ed_singular"][0])
        assert np.all(np.isfinite(c.internals["u_hat"]))
    assert all(b > a for a, b in zip(sing[:-1], sing[1:-1]))
    assert all(b > a for a, b in zip(vals[:-2], vals[1:-1]))
    assert vals[-1] >= vals[-2] * 0.99  # at ed = 0 the floor keeps it finite and largest


@settings(max_examples=examples(60), deadline=None)
@given(st.lists(st.tuples(st.floats(-0.5, 0.5), st.floats(-5, 5), st.floats(-50, 50)), min_size=2, max_size=80))
def test_van_k4hat_never_decreases(samples):
    c = ctrl("van_pid_nftsm")
    c.reset(meas([0.0, 0.0]), ref([0.0, 0.0]))
    prev = c.k4hat.copy()
    for q, qd, qdd in samples:
        c.update(meas([q, -q], [qd, -qd], [qdd, -qdd]), ref([0.0, 0.0]))
        assert np.all(c.k4hat >= prev)
        prev = c.k4hat.copy()


def test_van_eq26_freezes_inside_dead_band():
    cfg = controller_cfg("van_pid_nftsm")

    gains = dataclasses.replace(cfg.gains, adaptation="eq26", xi=(1e3, 1e3))
    c = REGISTRY["van_pid_nftsm"](params_as_arrays(gains), T, cfg.estimation)
    c.reset(meas([0.0, 0.0]), ref([0.0, 0.0]))
    k0 = c.k4hat.copy()
    c.update(meas([-0.01, -0.01], [0.1, 0.1]), ref([0.0, 0.0]))
    assert np.all(c.k4hat == k0)


def test_van_k4_max_stops_the_drift_at_its_bound_and_the_watchdog_sees_a_gain_above_it():
    """The robot form's projection: k4hat grows by eq (23) up to k4_max and stays there; the
    paper's form (k4_max null) passes the same bound. A k4hat above its bound (a bug writing it)
    is what the safety stage's adaptive-gain watchdog reports."""
    cfg = controller_cfg("van_pid_nftsm")
    bounded = REGISTRY["van_pid_nftsm"](params_as_arrays(dataclasses.replace(cfg.gains, k4_max=(3.0, 5.0))), T,
                                        cfg.estimation)
    free = REGISTRY["van_pid_nftsm"](params_as_arrays(cfg.gains), T, cfg.estimation)
    for c in (bounded, free):
        c.reset(meas([0.0, 0.0]), ref([0.0, 0.0]))
        tau = np.zeros(2)
        for _ in range(400):                  # tau_last: the last command, applied (no limit binds)
            tau = c.update(meas([-0.2, -0.2], [1.0, 1.0], tau=tau), ref([0.0, 0.0]))
    assert np.array_equal(bounded.k4hat, [3.0, 5.0])
    assert np.all(free.k4hat > [3.0, 5.0])
    assert bounded.gains_out_of_bounds() == [] and free.gains_out_of_bounds() == []
    bounded.k4hat = np.array([3.0, 5.5])
    assert bounded.gains_out_of_bounds() == ["k4hat"]


def test_van_k4_init_above_k4_max_is_a_config_error(tmp_path):
    path = tmp_path / "van.yaml"
    path.write_text("type: van_pid_nftsm\ngains: {k4_init: 30.0, k4_max: [20.0, 40.0]}\n")
    with pytest.raises(ConfigError, match="k4_init: must not exceed k4_max"):
        load_section("controller", path)


# ----------------------------------------------------------------- batching, independence, bumpless
def _random_inputs(rng, shape):
    return (meas(rng.normal(0, 0.1, shape), rng.normal(0, 1, shape), rng.normal(0, 10, shape), rng.normal(0, 5, shape)),
            ref(rng.normal(0, 0.1, shape), rng.normal(0, 1, shape), rng.normal(0, 10, shape)))


@pytest.mark.parametrize("name", CONTROLLERS)
def test_batched_update_equals_one_at_a_time(name):
    base = controller_cfg(name)
    rng = np.random.default_rng(1)
    # three parameter sets differing in Mbar (or kp for PID)
    key = "mbar" if hasattr(base.gains, "mbar") else "kp"
    cfgs = [dataclasses.replace(base, gains=dataclasses.replace(base.gains, **{key: (v, v * 1.5)}))
            for v in (0.1, 0.2, 0.3)] if key == "mbar" else \
        [dataclasses.replace(base, gains=dataclasses.replace(base.gains, kp=(v, v))) for v in (100., 200., 300.)]
    batched = make_controller(cfgs, T)
    singles = [make_controller(c, T) for c in cfgs]
    m0, r0 = _random_inputs(rng, (3, 2))
    batched.reset(m0, r0)
    for i, s in enumerate(singles):
        s.reset(Measurement(m0.q[i], m0.qd[i], m0.qdd[i], m0.tau_last[i]), Reference(r0.q[i], r0.dq[i], r0.ddq[i]))
    for _ in range(50):
        m, r = _random_inputs(rng, (3, 2))
        tb = batched.update(m, r)
        for i, s in enumerate(singles):
            ts = s.update(Measurement(m.q[i], m.qd[i], m.qdd[i], m.tau_last[i]), Reference(r.q[i], r.dq[i], r.ddq[i]))
            np.testing.assert_array_equal(tb[i], ts)          # one kernel: a batch is its rows


@pytest.mark.parametrize("name", CONTROLLERS)
def test_joints_are_independent(name):
    rng = np.random.default_rng(2)
    a, b = ctrl(name), ctrl(name)
    m0, r0 = _random_inputs(rng, (2,))
    a.reset(m0, r0)
    b.reset(m0, r0)
    for _ in range(30):
        m, r = _random_inputs(rng, (2,))
        ta = a.update(m, r)
        m.q = m.q + np.array([0.05, 0.0])     # perturb joint 1 only
        m.qd = m.qd + np.array([0.3, 0.0])
        tb = b.update(m, r)
        assert ta[1] == tb[1]
        assert ta[0] != tb[0]


@pytest.mark.parametrize("name", CONTROLLERS)
def test_reset_is_bumpless(name):
    rng = np.random.default_rng(3)
    c = ctrl(name)
    m, r = _random_inputs(rng, (2,))
    tau0 = np.array([7.5, -3.25])
    m.tau_last = tau0          # at a start or swap, the last applied torque is tau0
    c.reset(m, r, tau0)
    np.testing.assert_allclose(c.update(m, r), tau0, atol=1e-9)


def test_registry_names_match_classes():
    assert set(REGISTRY) == {"pid_nftsm", "wang_nftsm", "van_pid_nftsm", "tde_pd", "pid"}
    for name, cls in REGISTRY.items():
        assert cls.name == name


def test_pid_anti_windup_limits_integral():
    c = ctrl("pid")
    c.reset(meas([0.0, 0.0]), ref([0.0, 0.0]))
    for _ in range(5000):
        tau = c.update(meas([0.0, 0.0]), ref([1.0, 1.0]))  # 1 rad error: saturates
    assert np.all(np.abs(tau) <= c.p["tau_limit"])
    # integral stopped growing once saturated: far less than 5 s worth of 1 rad
    assert np.all(c.integral < 4.9)
    # and recovers quickly when the error reverses (no long windup)
    for _ in range(100):
        tau = c.update(meas([0.0, 0.0]), ref([-0.1, -0.1]))
    assert np.all(tau < 0)
