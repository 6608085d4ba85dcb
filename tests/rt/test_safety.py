"""The safety stage on its own: pure logic, no simulator, no CAN (cdr_rt.rt.safety)."""

import math

import numpy as np
import pytest

from cdr_rt.controllers import Measurement, Reference, make_controller
from cdr_rt.rt import safety as S
from cdr_rt.rt.reactions import Disable, Hold, reaction_for
from cdr_rt.rt.record import CycleRecord

from helpers import lockstep_run

T = 0.001


@pytest.fixture
def run():
    return lockstep_run("cia402", **{"robot.joints.1.limits.torque_rate": 1000.0})


@pytest.fixture
def safety(run):
    return S.Safety(run.robot.joints, run.safety, T)


def ref(q):
    q = np.asarray(q, dtype=float)
    return Reference(q, np.zeros_like(q), np.zeros_like(q))


def test_torque_is_clamped_then_rate_limited_and_counted(safety):
    out = safety.limit_torque(np.array([500.0, 5.0]), 0, 0.0)       # 500 < 3 x 200: a clamp, not a fault
    assert out[0] == 200.0 and out[1] == pytest.approx(1.0)          # joint 1: 1000 N m/s = 1 N m per cycle
    assert safety.fault is None and safety.clamped.tolist() == [1, 0] and safety.rate_limited.tolist() == [0, 1]


@pytest.mark.parametrize("tau,cause", [([math.nan, 0.0], S.NONFINITE_TORQUE), ([0.0, 700.0], S.TORQUE_RANGE)])
def test_torque_that_is_not_a_number_or_far_out_of_range_is_a_latched_fault(safety, tau, cause):
    out = safety.limit_torque(np.array(tau), 7, 0.007)
    assert out.tolist() == [0.0, 0.0]
    assert safety.fault.cause == cause and safety.fault.cycle == 7
    safety.limit_torque(np.array([0.0, 0.0]), 8, 0.008)
    assert safety.fault.cycle == 7                                   # latched: the first cause stays


@pytest.mark.parametrize("q,qd,r,cause,joint", [
    ([0.0, math.radians(160)], [0.0, 0.0], [0.0, 0.0], S.POSITION_LIMIT, "elbow"),
    ([0.0, 0.0], [math.radians(800), 0.0], [0.0, 0.0], S.VELOCITY_LIMIT, "shoulder"),
    ([0.0, 0.0], [0.0, 0.0], [math.radians(25), 0.0], S.TRACKING_ERROR, "shoulder"),
    ([math.nan, 0.0], [0.0, 0.0], [0.0, 0.0], S.BAD_FEEDBACK, "shoulder"),
])
def test_state_limits_name_the_joint(safety, q, qd, r, cause, joint):
    safety.check_state(np.array(q), np.array(qd), ref(r), 3, 0.003)
    assert safety.fault.cause == cause and safety.fault.joint == joint


def test_the_reference_is_kept_inside_the_soft_limits(safety):
    out = safety.clamp_reference(ref([math.radians(200), 0.1]))
    assert math.degrees(out.q[0]) == pytest.approx(115.0) and out.dq[0] == 0.0 and out.q[1] == 0.1
    assert safety.ref_clamped.tolist() == [1, 0]


class _Bus:
    def __init__(self, broken=False, errors=()):
        self.name, self.broken, self.last_error, self.protocol_errors = "can0", broken, "gone", list(errors)


class _Drive:
    def __init__(self, fault=None):
        self.fault, self.joint = fault, "shoulder"


def test_io_watchdogs_bus_errors_driver_faults_and_stale_feedback(safety):
    rec = CycleRecord(2, T)
    safety.check_io([_Bus(broken=True)], [_Drive(), _Drive()], rec, 5)
    assert safety.fault.cause == S.BUS_ERROR and "can0 lost: gone" in safety.fault.detail
    safety.reset()
    rec.stale[:] = [0, 6]
    safety.check_io([_Bus()], [_Drive(), _Drive()], rec, 5)
    assert safety.fault.cause == S.STALE_FEEDBACK and safety.fault.joint == "elbow"
    safety.reset()
    rec.stale[:] = [0, 5]                                            # at the limit: not yet
    safety.check_io([_Bus()], [_Drive(), _Drive()], rec, 5)
    assert safety.fault is None


def test_an_adaptive_gain_outside_its_bounds_is_a_fault(run, safety):
    ctrl = make_controller(run.controller, T)
    z = np.zeros(2)
    ctrl.reset(Measurement(z, z, z, z), ref(z), z)
    safety.check_controller(ctrl, 1, 0.001)
    assert safety.fault is None
    ctrl.k3hat = np.array([25.0, 1.0])
    safety.check_controller(ctrl, 2, 0.002)
    assert safety.fault.cause == S.GAIN_BOUNDS and "k3hat" in safety.fault.detail


def test_feedback_faults_make_hold_escalate_to_disable():
    assert isinstance(reaction_for("hold", S.TRACKING_ERROR, True), Hold)
    for cause in (S.STALE_FEEDBACK, S.BAD_FEEDBACK, S.BUS_ERROR, S.DRIVER_FAULT, S.INTERNAL_ERROR):
        assert isinstance(reaction_for("hold", cause, True), Disable)
    assert isinstance(reaction_for("hold", S.TRACKING_ERROR, False), Disable)   # non-finite feedback


def test_limits_that_bind_clamp_count_and_a_corrupted_law_faults(launched):
    """3000 lockstep cycles with limits that bind (a torque clamp on the shoulder, a rate limit on the
    elbow, a soft limit the shoulder's reference runs into: case 1 rises to 40 deg), then a corrupted
    law state: clamped torques within the limits, every clamp counted, and the law's fault."""
    L = launched("cia402")
    s = L.loop.safety
    s.tau_max[0] = 25.0
    s.dtau_max[1], s._rate_limits = 0.3, True
    s.soft_max[0], s.q_max[0] = np.radians(30.0), np.radians(35.0)
    L.loop.start()
    L.loop.begin()
    taus = []
    for _ in range(3000):
        L.loop.cycle()
        taus.append(L.loop.rec.tau.copy())
    assert s.fault is None
    taus = np.array(taus)
    assert np.abs(taus[:, 0]).max() <= 25.0 and np.abs(np.diff(taus[:, 1])).max() <= 0.3 + 1e-12
    c = s.counters()
    assert c["torque_clamped"][0] > 0 and c["torque_rate_limited"][1] > 0 and c["reference_clamped"][0] > 0, c
    L.loop.slot.ctrl.int_s = np.array([np.nan, 0.0])   # as if a bug had corrupted the law's state
    L.loop.cycle()
    assert s.fault is not None and s.fault.cause == "nonfinite_internal"
    L.loop.stop()
    L.close()


def test_a_gain_out_of_bounds_is_diagnosed_by_name_and_value(run, safety):
    ctrl = make_controller(run.controller, T)
    z = np.zeros(2)
    ctrl.reset(Measurement(z, z, z, z), Reference(z, z, z), z)
    ctrl.update(Measurement(z, z, z, z, np.zeros(2, dtype=bool)), Reference(z, z, z))
    safety.check_controller(ctrl, 6, 0.006)
    assert safety.fault is None
    ctrl.k3hat = np.array([1e3, 1.0])
    safety.check_controller(ctrl, 7, 0.007)
    assert safety.fault is not None and safety.fault.cause == S.GAIN_BOUNDS
    assert safety.fault.detail == "pid_nftsm.k3hat = [1000.    1.] outside its configured bounds"
