"""State estimation: differences and filters, Kalman filter, ESO, Levant's differentiator (eq 18's qdd).

Error bounds on synthetic signals are stated from each estimator's own theory, not fitted:
- Kalman / ESO (3 states, poles of radius w): for a constant jerk j the steady-state errors are
  e_qd = (l1/l3) j and e_qdd = (l2/l3) j of the characteristic polynomial s^3 + l1 s^2 + l2 s + l3:
  ESO (s + w)^3 gives 3 j/w^2 and 3 j/w; the Kalman filter's Butterworth (s + w)(s^2 + w s + w^2)
  gives 2 j/w^2 and 2 j/w. A quantiser of step D adds noise of order D w^(k+1/2) sqrt(T) to the
  k-th derivative (white noise of variance ~D^2 through a filter of bandwidth w). The bound is the
  sum, with the signal's max jerk for j.
- Levant (L >= |q'''|): errors of order L tau^(3-k) from sampling and L^(k/3) eps^((3-k)/3) from
  noise of amplitude eps (Levant 2003; Livne & Levant 2014); their constants are not published as
  numbers, so the bound is 10x their sum.
Told the nominal period instead of the jittered samples' own dt, every estimator's error at least doubles.
"""

import math

import numpy as np
import pytest

from cdr_rt.config import load_run, load_section
from cdr_rt.estimation import (
    Differentiator,
    ESOConfig,
    EstimationConfig,
    ExtendedStateObserver,
    FilterConfig,
    KalmanConfig,
    KalmanFilter,
    KernelEstimator,
    LevantConfig,
    LevantDifferentiator,
    LowPass,
    MotorEncoderConfig,
    MotorFusion,
    compiled,
    make_estimator,
)
from cdr_rt.estimation.eso import eso_gains, eso_step
from cdr_rt.estimation.kalman import kalman_step
from cdr_rt.estimation.levant import levant_step
from cdr_rt.schema import ConfigError

from estimation_signals import (
    STEP17,
    T,
    case1,
    chirp,
    quantise,
    rms,
    run,
    sample_times,
    sine,
)
from helpers import CONFIGS

SIGNALS = [sine(), chirp(), case1()]
W = 2 * math.pi * 30.0          # bandwidth of the linear estimators in the synthetic tests


def test_unfiltered_second_difference_is_the_papers():
    d = Differentiator(EstimationConfig(), T)
    qs = [0.1, 0.13, 0.19, 0.2]
    d.reset(np.array([qs[0]]))
    d.update(np.array([qs[1]]))
    for i in range(2, 4):
        qd, qdd = d.update(np.array([qs[i]]))
        assert qd[0] == pytest.approx((qs[i] - qs[i - 1]) / T)
        assert qdd[0] == pytest.approx((qs[i] - 2 * qs[i - 1] + qs[i - 2]) / T**2)


@pytest.mark.parametrize("order", [1, 2])
def test_lowpass_dc_gain_and_cutoff(order):
    fc = 50.0
    f = LowPass(FilterConfig(order=order, cutoff_hz=fc), T)
    f.reset(np.array([0.0]))
    y = [f(np.array([1.0]))[0] for _ in range(2000)]
    assert y[-1] == pytest.approx(1.0, abs=1e-6)
    # amplitude at the cutoff: -3 dB
    f.reset(np.array([0.0]))
    t = np.arange(20000) * T
    out = np.array([f(np.array([math.sin(2 * math.pi * fc * tk)]))[0] for tk in t])
    amp = np.max(np.abs(out[10000:]))
    assert amp == pytest.approx(1 / math.sqrt(2), abs=0.03)
    # well above the cutoff it attenuates strongly
    f.reset(np.array([0.0]))
    out = np.array([f(np.array([math.sin(2 * math.pi * 400 * tk)]))[0] for tk in t[:4000]])
    assert np.max(np.abs(out[2000:])) < (0.2 if order == 1 else 0.05)


def test_filter_reset_has_no_startup_transient():
    f = LowPass(FilterConfig(order=2, cutoff_hz=30), T)
    f.reset(np.array([3.0]))
    assert all(abs(f(np.array([3.0]))[0] - 3.0) < 1e-12 for _ in range(50))


# ------------------------------------------------------------------ the model-based estimators

def _linear(method: str, torque: bool = False, bw: float = 30.0, inertia=None):
    if method == "kalman":
        return KalmanFilter(KalmanConfig(bandwidth_hz=(bw,), torque_input=torque, inertia=inertia), T,
                            mbar=np.array([0.15]))
    return ExtendedStateObserver(ESOConfig(bandwidth_hz=(bw,), torque_input=torque, inertia=inertia), T,
                                 mbar=np.array([0.15]))


LAG = {"kalman": 2.0, "eso": 3.0}     # l1/l3 * w^2 = l2/l3 * w of the characteristic polynomial
NU = 10.0   # Levant's constants (nu_i, mu_i of the asymptotics) are not published as numbers: allow 10


def _levant_L(sig) -> float:
    return max(2000.0, 1.5 * sig.jerk_max)


@pytest.mark.parametrize("sig", SIGNALS, ids=lambda s: s.name)
@pytest.mark.parametrize("step", [None, STEP17], ids=["ideal", "17bit"])
@pytest.mark.parametrize("jitter", [0.0, 0.3])
@pytest.mark.parametrize("method", ["kalman", "eso", "levant"])
def test_estimates_within_stated_bounds(method, sig, step, jitter):
    t = sample_times(3000, jitter, seed=1)
    q = quantise(sig.q(t), step)[:, None]
    if method == "levant":
        L = _levant_L(sig)
        est = LevantDifferentiator(LevantConfig(lipschitz=(L,)), T)
        tau, eps = T * (1 + jitter), step or 0.0
        bound_v = NU * (L * tau ** 2 + L ** (1 / 3) * eps ** (2 / 3))
        bound_a = NU * (L * tau + L ** (2 / 3) * eps ** (1 / 3))
    else:
        est = _linear(method)
        d = step or 0.0
        bound_v = LAG[method] * sig.jerk_max / W ** 2 + d * W ** 1.5 * math.sqrt(T)
        bound_a = LAG[method] * sig.jerk_max / W + d * W ** 2.5 * math.sqrt(T)
    V, A = run(est, t, q, qd0=sig.qd(t[:1]), qdd0=sig.qdd(t[:1]))
    s = slice(500, None)      # after the estimators' settling (0.5 s >> their time constants)
    err_v = rms(V[s, 0] - sig.qd(t[s]))
    assert err_v < bound_v
    assert rms(A[s, 0] - sig.qdd(t[s])) < bound_a
    if jitter:
        # the same samples with the nominal period instead of their own dt: the error at least doubles
        V2, _ = run(est, t, q, qd0=sig.qd(t[:1]), qdd0=sig.qdd(t[:1]), tell_dt=False)
        assert rms(V2[s, 0] - sig.qd(t[s])) > 2 * err_v


@pytest.mark.parametrize("method", ["kalman", "eso", "levant"])
def test_reset_has_no_transient_on_a_parabola(method):
    """Started at the true state of a constant-acceleration motion, the estimate has no transient: the
    linear models are exact on it; Levant's discrete sign chatters at its sampling accuracy L tau^(3-i)."""
    t = np.arange(200) * T
    q = (0.3 + 0.5 * t + 0.5 * 2.0 * t * t)[:, None]
    L = 10.0
    est = _linear(method) if method != "levant" else LevantDifferentiator(LevantConfig(lipschitz=(L,)), T)
    V, A = run(est, t, q, qd0=np.array([0.5]), qdd0=np.array([2.0]))
    tol_v, tol_a = (1e-9, 1e-6) if method != "levant" else (NU * L * T ** 2, NU * L * T)
    assert np.allclose(V[:, 0], 0.5 + 2.0 * t, rtol=0, atol=tol_v)
    assert np.allclose(A[:, 0], 2.0, rtol=0, atol=tol_a)


def _plant(sig, t, inertia=0.15):
    """Torques that move a pure inertia J along sig against N(t) = 2 + sin(pi t) (tau = J qdd + N, eq 4)."""
    qd = sig.qd(t)
    dt = np.diff(t, prepend=t[0] - T)
    n = 2.0 + np.sin(math.pi * (t - 0.5 * dt))
    tau = np.empty_like(t)
    tau[1:] = inertia * (qd[1:] - qd[:-1]) / dt[1:] + n[1:]     # the torque over (t_k-1, t_k]
    tau[0] = 0.0
    return tau[:, None], n


@pytest.mark.parametrize("step", [None, STEP17], ids=["ideal", "17bit"])
@pytest.mark.parametrize("method", ["kalman", "eso"])
def test_torque_input_explains_the_motion(method, step):
    """With the applied torque as input the observer's acceleration error is a fraction of the pure one's,
    and its disturbance estimate is the lumped N (bounded by the lag on dN/dt: c (dN/dt / J) / w)."""
    sig = sine()
    t = sample_times(3000, 0.3, seed=2)
    q = quantise(sig.q(t), step)[:, None]
    tau, n = _plant(sig, t)
    _, Ap = run(_linear(method), t, q, tau, qd0=sig.qd(t[:1]), qdd0=sig.qdd(t[:1]))
    _, At = run(_linear(method, torque=True), t, q, tau, qd0=sig.qd(t[:1]), qdd0=sig.qdd(t[:1]))
    s = slice(500, None)
    # the interval's mean acceleration is what the torque explains (and what TDE pairs with it)
    a_mean = np.diff(sig.qd(t), prepend=np.nan) / np.diff(t, prepend=np.nan)
    assert rms(At[s, 0] - a_mean[s]) < 0.2 * rms(Ap[s, 0] - a_mean[s])
    nhat = tau[:, 0] - 0.15 * At[:, 0]                              # eq (18) with this qdd
    bound_n = 0.15 * (LAG[method] * (math.pi / 0.15) / W + (step or 0.0) * W ** 2.5 * math.sqrt(T))
    assert rms(nhat[s] - n[s]) < bound_n


@pytest.mark.parametrize("method", ["kalman", "eso", "levant"])
def test_torque_delay_pairs_a_late_sample_with_its_torque(method):
    """A sample d periods old with torque_delay d gives the undelayed observer's estimate of d samples ago."""
    sig = sine()
    t = np.arange(600) * T
    q = quantise(sig.q(t), STEP17)[:, None]
    tau, _ = _plant(sig, t)
    d = 2

    def make(delay):
        if method == "levant":
            return LevantDifferentiator(LevantConfig(torque_input=True, current=True), T, torque_delay=delay,
                                        mbar=np.array([0.15]))
        cls, cfg = ((KalmanFilter, KalmanConfig) if method == "kalman" else (ExtendedStateObserver, ESOConfig))
        return cls(cfg(torque_input=True), T, torque_delay=delay, mbar=np.array([0.15]))

    ref, late = make(0), make(d)
    ref.reset(q[0])
    late.reset(q[0])
    f_ref = []
    for k in range(1, len(t)):
        ref.update(q[k], None, tau[k])
        f_ref.append(ref._z[:3, 0].copy())
        late.update(q[max(k - d, 0)] if k > d else q[0], None, tau[k])
        if k > 2 * d:
            assert np.allclose(late._z[:3, 0], f_ref[k - 1 - d], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("method", ["kalman", "eso"])
def test_a_late_sample_is_carried_to_now_through_the_model(method):
    """With torque_delay d, qd and q refer to the current instant, not the sample's: through the model
    with the d torques since, they track the truth far better than the d-samples-old measurement."""
    sig = sine()
    t = np.arange(3000) * T
    q = quantise(sig.q(t), STEP17)[:, None]
    tau, _ = _plant(sig, t)
    d = 2
    cls, cfg = ((KalmanFilter, KalmanConfig) if method == "kalman" else (ExtendedStateObserver, ESOConfig))
    est = cls(cfg(bandwidth_hz=(30.0,), torque_input=True), T, torque_delay=d, mbar=np.array([0.15]))
    est.reset(q[0], sig.qd(t[:1]), sig.qdd(t[:1]))
    qs, vs = [], []
    for k in range(1, len(t)):
        est.update(q[max(k - d, 0)], None, tau[k])
        qs.append(est.q[0])
        vs.append(est.qd[0])
    s = slice(500, None)
    q_true, v_true = sig.q(t[1:]), sig.qd(t[1:])
    late_q = q[np.maximum(np.arange(1, len(t)) - d, 0), 0]
    late_v = sig.qd(t[np.maximum(np.arange(1, len(t)) - d, 0)])
    assert rms((np.array(qs) - q_true)[s]) < 0.1 * rms((late_q - q_true)[s])
    assert rms((np.array(vs) - v_true)[s]) < 0.25 * rms((late_v - v_true)[s])


def _extract_linear_map(est, dt: float) -> np.ndarray:
    """The matrix A of x+ = A x (zero sample, zero torque), read off the kernel itself."""
    est.reset(np.zeros(1))
    z_seed = est._z.copy()
    cols = []
    for i in range(3):
        est._z = z_seed.copy()
        est._z[:3, 0] = 0.0
        est._z[i, 0] = 1.0
        est._z[3, 0] = 0.0
        est.update(np.zeros(1), dt)
        cols.append(est._z[:3, 0].copy())
    return np.array(cols).T


@pytest.mark.parametrize("dt_periods", [0.5, 1.0, 3.0])
def test_eso_poles_sit_at_exp_minus_w_dt(dt_periods):
    """Miklosovic-Radke-Gao's current ESO: (I - L H) Phi has the triple eigenvalue exp(-w_o dt)."""
    est = _linear("eso", bw=80.0)
    dt = dt_periods * T
    lam = np.linalg.eigvals(_extract_linear_map(est, dt))
    beta = math.exp(-2 * math.pi * 80.0 * dt)
    # a triple root moves by ~cbrt(rounding) under perturbation: 1e-5 is tight for it
    assert np.allclose(lam, beta, atol=2e-5)


@pytest.mark.parametrize("hz", [20.0, 60.0, 150.0])
def test_kalman_steady_state_is_a_fixed_point_with_butterworth_poles(hz):
    """The seeded covariance is the recursion's fixed point at the period, and the discrete poles are
    exp(s T) with s on the Butterworth circle of radius 2 pi hz (the bandwidth parametrisation)."""
    est = _linear("kalman", bw=hz)
    est.reset(np.zeros(1))
    p0 = est._z[4:].copy()
    est.update(np.zeros(1))
    assert np.allclose(est._z[4:], p0, rtol=1e-10)
    s = np.log(np.linalg.eigvals(_extract_linear_map(est, T)).astype(complex)) / T
    w = 2 * math.pi * hz
    assert np.allclose(np.abs(s), w, rtol=1e-4)
    assert sorted(np.round(np.degrees(np.abs(np.angle(s))), 2)) == [120.0, 120.0, 180.0]
    assert np.all((est.gains > 0) & np.isfinite(est.gains))


def test_kalman_gain_follows_the_samples_own_dt():
    """A late sample is trusted more (its prediction is older): the covariance recursion, not a fixed gain."""
    est = _linear("kalman", bw=60.0)
    est.reset(np.zeros(1))
    k_nominal = est.gains[0, 0]
    est.update(np.zeros(1), 3 * T)
    p00_late = est._z[4, 0]
    assert p00_late > k_nominal * 1.05           # P00+ = K0 (r = 1)
    for _ in range(300):
        est.update(np.zeros(1))
    assert est._z[4, 0] == pytest.approx(k_nominal, rel=1e-9)


# ------------------------------------------------------------------ long gaps, batches, compiled code

def _every_estimator(torque: bool = False, n: int = 1):
    mbar = np.full(n, 0.15)
    yield "filters", Differentiator(EstimationConfig(velocity_filter=FilterConfig(order=2, cutoff_hz=70.0)), T)
    yield "kalman", KalmanFilter(KalmanConfig(torque_input=torque), T, mbar=mbar)
    yield "eso", ExtendedStateObserver(ESOConfig(torque_input=torque), T, mbar=mbar)
    yield "levant", LevantDifferentiator(LevantConfig(torque_input=torque), T, mbar=mbar)


@pytest.mark.parametrize("torque", [False, True], ids=["pure", "torque"])
def test_a_50ms_gap_reseeds_instead_of_differentiating(torque):
    sig = case1()
    t = sample_times(2000, 0.1, seed=3, gap=(1000, 0.050))
    q = quantise(sig.q(t), STEP17)[:, None]
    tau, _ = _plant(sig, t)
    for name, est in _every_estimator(torque):
        if torque and name == "filters":
            continue
        V, A = run(est, t, q, tau if torque else None, qd0=sig.qd(t[:1]), qdd0=sig.qdd(t[:1]))
        assert np.all(np.isfinite(V)) and np.all(np.isfinite(A)), name
        k = 1000
        mean_v = (q[k, 0] - q[k - 1, 0]) / (t[k] - t[k - 1])
        assert V[k, 0] == pytest.approx(mean_v, rel=1e-12), name            # the mean over the gap
        if torque:
            b0 = 1 / 0.15
            # the disturbance estimate (qdd - b0 tau) is carried across the gap unchanged
            assert A[k, 0] - b0 * tau[k, 0] == pytest.approx(A[k - 1, 0] - b0 * tau[k - 1, 0], abs=1e-9), name
        else:
            assert A[k, 0] == 0.0, name
        # and the estimate recovers: back near the truth 0.3 s later
        s = slice(k + 300, None)
        assert rms(V[s, 0] - sig.qd(t[s])) < 0.02, name


def test_gap_handling_is_per_joint_for_filters():
    est = Differentiator(EstimationConfig(), T)
    est.reset(np.zeros(2))
    est.update(np.array([1e-3, 1e-3]))
    qd, qdd = est.update(np.array([2e-3, 0.05]), np.array([T, 0.05]))
    assert qd == pytest.approx([1.0, (0.05 - 1e-3) / 0.05])
    assert qdd[0] == pytest.approx(0.0, abs=1e-9) and qdd[1] == 0.0


@pytest.mark.parametrize("name", ["filters", "kalman", "eso", "levant", "kalman+tau", "eso+tau", "levant+tau"])
def test_batch_equals_single_row_by_row(name):
    rng = np.random.default_rng(7)
    B, n, K = 3, 2, 300
    mbar = np.array([[0.15, 0.2], [0.1, 0.3], [0.25, 0.15]])
    method, _, torque = name.partition("+")
    opts = {"torque_input": bool(torque)} if method != "filters" else {}
    if method in ("kalman", "eso"):
        opts["bandwidth_hz"] = (40.0, 90.0)
    cfg = EstimationConfig(method=method, **({method: {"kalman": KalmanConfig, "eso": ESOConfig,
                                                        "levant": LevantConfig}[method](**opts)}
                                             if method != "filters" else
                                             {"velocity_filter": FilterConfig(order=2, cutoff_hz=60.0),
                                              "acceleration_filter": FilterConfig(order=1, cutoff_hz=80.0)}))
    t = np.arange(K) * T
    q = quantise(0.3 * np.sin(2 * np.pi * rng.uniform(0.5, 3, (B, n)) * t[:, None, None]), STEP17)
    dt = T * (1 + rng.uniform(-0.3, 0.3, (K, B, n)))
    dt[150, 1, 0] = 0.05                            # one row's joint stalls
    tau = rng.normal(0, 5, (K, B, n))
    batch = make_estimator(cfg, T, mbar=mbar)
    batch.reset(q[0])
    singles = [make_estimator(cfg, T, mbar=mbar[b]) for b in range(B)]
    for b, s in enumerate(singles):
        s.reset(q[0, b])
    for k in range(1, K):
        qd, qdd = batch.update(q[k], dt[k], tau[k])
        for b, s in enumerate(singles):
            qd1, qdd1 = s.update(q[k, b], dt[k, b], tau[k, b])
            assert np.array_equal(qd[b], qd1) and np.array_equal(qdd[b], qdd1), (k, b)


@pytest.mark.parametrize("step", [eso_step, kalman_step, levant_step], ids=lambda f: f.__name__)
def test_compiled_kernel_equals_plain_python(step):
    """With numba the kernel is compiled; without it the same Python runs: same numbers either way."""
    fast = compiled(step)
    plain = getattr(fast, "py_func", step)
    rng = np.random.default_rng(5)
    m = 6
    rows = {eso_step: 4, kalman_step: 10, levant_step: 4}[step]
    z0 = rng.normal(0, 1, (rows, m))
    if step is kalman_step:
        est = KalmanFilter(KalmanConfig(bandwidth_hz=(30.0, 60.0), torque_input=True), T, mbar=np.full(2, 0.2))
        est.reset(np.zeros((3, 2)))
        p, z0 = est._p, est._z.copy()
        z0[:4] = rng.normal(0, 1, (4, m))
    elif step is eso_step:
        w = rng.uniform(50, 500, m)
        p = np.stack([rng.uniform(0, 5, m), w, *eso_gains(w, T)])
    else:
        lip = rng.uniform(100, 5000, m)
        p = np.stack([lip, (rng.uniform(size=m) > 0.5) * 1.0, rng.uniform(0, 5, m),
                      2 * lip ** (1 / 3), 2.12 * lip ** (2 / 3), 1.1 * lip])
    za, zb = z0.copy(), z0.copy()
    for _ in range(50):
        q, u = rng.normal(0, 1, m), rng.normal(0, 1, m)
        dt = T * rng.uniform(0.5, 20, m)
        dt[:2] = T                                  # the nominal period's cached gains too
        oa, ob = np.empty((2, m)), np.empty((2, m))
        fast(za, p, q, dt, u, u, oa[0], oa[1], T, 10 * T)
        plain(zb, p, q, dt, u, u, ob[0], ob[1], T, 10 * T)
        assert np.allclose(oa, ob, rtol=1e-12, atol=1e-12) and np.allclose(za, zb, rtol=1e-12, atol=1e-12)


def test_non_positive_dt_reads_as_the_nominal_period():
    for name, est in _every_estimator():
        other = next(e for nm, e in _every_estimator() if nm == name)
        for e in (est, other):
            e.reset(np.zeros(1))
            e.update(np.array([1e-4]))
        a = est.update(np.array([3e-4]), np.array([0.0]))
        b = other.update(np.array([3e-4]), None)
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]), name


# ------------------------------------------------------------------ configuration

GOOD = (CONFIGS / "controllers" / "pid_nftsm.yaml").read_text()


def _ctrl(tmp_path, estimation: str, typ: str = "pid_nftsm"):
    p = tmp_path / "c.yaml"
    text = GOOD.replace("type: pid_nftsm", f"type: {typ}").replace("estimation:\n  tde_delay: 1\n",
                                                                     "estimation:\n" + estimation)
    p.write_text(text)
    return p


@pytest.mark.parametrize("est,key,phrase", [
    ("  method: kalmann\n", "estimation.method", "did you mean 'kalman'"),
    ("  method: eso\n  eso: {bandwidth_hz: -3}\n", "estimation.eso.bandwidth_hz", "must be > 0"),
    ("  method: eso\n  eso: {bandwdith_hz: 3}\n", "estimation.eso.bandwdith_hz", "did you mean 'bandwidth_hz'"),
    ("  method: kalman\n  kalman: {inertia: [0.5, 0.2, 0.1]}\n", "estimation.kalman.inertia", "one value per joint"),
    ("  method: kalman\n  velocity_filter: {order: 2}\n", "estimation.velocity_filter.order",
     "applies to method: filters only"),
    ("  method: levant\n  levant: {lipschitz: 0}\n", "estimation.levant.lipschitz", "must be > 0"),
    ("  max_gap_periods: 0.5\n", "estimation.max_gap_periods", ">= 1 period"),
    ("  torque_delay: -1\n", "estimation.torque_delay", ">= 0"),
])
def test_config_errors_name_file_line_and_key(tmp_path, est, key, phrase):
    p = _ctrl(tmp_path, est)
    with pytest.raises(ConfigError) as exc:
        load_section("controller", p, 2)
    issue = [i for i in exc.value.issues if i.path == key]
    assert issue and phrase in issue[0].message, str(exc.value)
    assert issue[0].file == str(p) and issue[0].line is not None
    assert f"{p}:{issue[0].line}: {key}:" in str(exc.value)


def test_a_valid_method_section_loads_and_builds_its_estimator(tmp_path):
    p = _ctrl(tmp_path, "  method: kalman\n  kalman: {bandwidth_hz: 70, torque_input: true, inertia: [0.75, 0.4]}\n")
    c = load_section("controller", p, 2)
    assert c.estimation.method == "kalman" and c.estimation.kalman.inertia == (0.75, 0.4)
    est = make_estimator(c.estimation, T, mbar=np.array(c.gains.mbar))
    assert isinstance(est, KalmanFilter) and est.torque_input


def test_observer_bandwidth_above_nyquist_is_refused(tmp_path):
    run = tmp_path / "run.yaml"
    run.write_text(f"robot: {CONFIGS / 'robots' / 'paper_2dof.yaml'}\n"
                   "controller:\n  type: tde_pd\n  estimation:\n    method: eso\n    eso: {bandwidth_hz: 600}\n"
                   f"case: {CONFIGS / 'cases' / 'case1.yaml'}\nloop: {{period: 0.001}}\n")
    with pytest.raises(ConfigError) as exc:
        load_run(run)
    assert any("Nyquist" in i.message and i.path == "estimation.eso.bandwidth_hz" for i in exc.value.issues)


def test_a_torque_observer_without_mbar_says_which_key():
    cfg = EstimationConfig(method="kalman", kalman=KalmanConfig(torque_input=True))
    with pytest.raises(ValueError, match="estimation.kalman.torque_input"):
        make_estimator(cfg, T, mbar=None)
    # with its own inertia it needs no Mbar (a PID law has none)
    cfg = EstimationConfig(method="kalman", kalman=KalmanConfig(torque_input=True, inertia=(0.5, 0.2)))
    assert make_estimator(cfg, T, mbar=None).torque_input


def test_a_shape_mismatch_is_a_clear_error():
    est = make_estimator(EstimationConfig(method="eso"), T)
    est.reset(np.zeros(2))
    with pytest.raises(ValueError, match=r"q shaped \(3,\)"):
        est.update(np.zeros(3))


def test_the_filters_step_is_the_tested_lowpass_on_the_differences():
    """`filters`' compiled step low-passes the backward differences with the filters whose DC gain,
    cutoff and start-up are tested above (LowPass, the same coefficients): to 1e-12 on jittered,
    quantised samples, and a joint after a long gap restarts at the mean velocity with qdd = 0."""
    for vel, acc in ((FilterConfig(order=2, cutoff_hz=70.0), FilterConfig()),
                     (FilterConfig(order=1, cutoff_hz=50.0), FilterConfig(order=2, cutoff_hz=100.0))):
        cfg = EstimationConfig(velocity_filter=vel, acceleration_filter=acc)
        est = Differentiator(cfg, T)
        lp_v, lp_a = LowPass(vel, T), LowPass(acc, T)
        rng = np.random.default_rng(1)
        q_prev, qd_prev = 0.1, 0.5
        est.reset(np.array([q_prev]), np.array([qd_prev]))
        lp_v.reset(np.array([qd_prev]))
        lp_a.reset(np.array([0.0]))
        t, worst = 0.0, 0.0
        for _ in range(3000):
            dt = T * (1 + 0.3 * rng.uniform(-1, 1))
            t += dt
            q = math.floor(math.sin(3 * t) / 1e-5) * 1e-5
            qd, qdd = est.update(np.array([q]), np.array([dt]))
            ref_qd = lp_v(np.array([(q - q_prev) / dt]))
            ref_qdd = lp_a((ref_qd - qd_prev) / dt)
            q_prev, qd_prev = q, float(ref_qd[0])
            worst = max(worst, abs(qd[0] - ref_qd[0]), abs(qdd[0] - ref_qdd[0]) / 1e3)
        assert worst <= 1e-12, (vel, acc, worst)     # qdd: 1e-12 of its ~1e3 rad/s^2 scale
        qd, qdd = est.update(np.array([q_prev + 0.01]), np.array([0.05]))
        assert qd[0] == pytest.approx(0.01 / 0.05, rel=1e-12) and qdd[0] == 0.0
        # and its filters restart at steady state there: a constant velocity afterwards passes unchanged
        for k in range(1, 20):
            qd, qdd = est.update(np.array([q_prev + 0.01 + 0.2 * k * T]))
        assert qd[0] == pytest.approx(0.2, rel=1e-9) and qdd[0] == pytest.approx(0.0, abs=1e-6)


def test_one_registry_builds_every_method_on_the_one_base():
    """make_estimator builds each method's one class (with or without numba), the fusion around any of them."""
    for method, cls in (("filters", Differentiator), ("kalman", KalmanFilter), ("eso", ExtendedStateObserver),
                        ("levant", LevantDifferentiator)):
        est = make_estimator(EstimationConfig(method=method, max_gap_periods=4.0), T)
        assert type(est) is cls and isinstance(est, KernelEstimator) and est.METHOD == method
        assert est.max_gap == pytest.approx(4.0 * T) and est.torque_delay == 0
        assert est.predict_from_sample == (method == "filters")     # only the differences carry nothing
    fused = make_estimator(EstimationConfig(method="eso", torque_delay=2, eso=ESOConfig(torque_input=True),
                                            motor_encoder=MotorEncoderConfig(fuse=True)), T, mbar=np.array([0.15]))
    assert isinstance(fused, MotorFusion) and type(fused.inner) is ExtendedStateObserver
    assert fused.max_gap == fused.inner.max_gap and fused.torque_delay == 2


@pytest.mark.parametrize("delay", [0, 2])
def test_the_loops_in_place_advance_is_update(delay):
    """`advance` (the control loop's: flat arrays, the estimate written into the record's) gives what
    `update` returns, bit for bit, and the same position estimate, over irregular spacings and gaps."""
    rng = np.random.default_rng(11)
    cfgs = [("kalman", KalmanConfig(torque_input=True)), ("eso", ESOConfig(torque_input=True)),
            ("levant", LevantConfig(torque_input=True, current=True))]
    for name, cfg in cfgs:
        a, b = (make_estimator(EstimationConfig(method=name, torque_delay=delay, **{name: cfg}), T,
                               mbar=np.array([0.15, 0.09])) for _ in range(2))
        a.reset(np.zeros(2))
        b.reset(np.zeros(2))
        qd_out, qdd_out = np.empty(2), np.empty(2)
        for k in range(300):
            q, tau = rng.normal(0, 1e-3, 2), rng.normal(0, 1, 2)
            dt = T * rng.choice([0.5, 1.0, 1.3, 40.0], 2)
            qd, qdd = a.update(q, dt, tau)
            b.advance(q, dt, tau, qd_out, qdd_out)
            assert np.array_equal(qd, qd_out) and np.array_equal(qdd, qdd_out), (name, k)
            assert np.array_equal(a.position, b.position) and np.array_equal(a.q, b.q), (name, k)
