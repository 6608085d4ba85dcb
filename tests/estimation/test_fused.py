"""The joint and motor encoders fused into one position (cdr_rt.estimation.fused): the math on
synthetic encoders, and the CAN loop on the paper's robot in lockstep against its true joint angle."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from cdr_rt.config import ConfigError, load_run
from cdr_rt.estimation import EstimationConfig, make_estimator
from cdr_rt.estimation.fused import MotorEncoderConfig, MotorFusion
from cdr_rt.service.launch import launch

from helpers import CONFIGS

T = 0.001
JOINT_STEP = 2 * math.pi / 2**17            # the 17-bit joint encoder [rad]
MOTOR_STEP = JOINT_STEP / 10                 # the 17-bit motor encoder behind a 10:1 gear, at the joint


def _encoders(n: int = 3000):
    """A joint moving at 1 Hz, its cable deflected by a slowly varying 0.5 mrad (the motor leads)."""
    t = np.arange(n) * T
    q = 0.2 * np.sin(2 * math.pi * t)
    deflection = 5e-4 * (1 + 0.2 * np.sin(2 * math.pi * 0.5 * t))
    return t, q, np.floor(q / JOINT_STEP) * JOINT_STEP, np.floor((q + deflection) / MOTOR_STEP) * MOTOR_STEP


def _fused(crossover=20.0):
    cfg = EstimationConfig(motor_encoder=MotorEncoderConfig(fuse=True, crossover_hz=crossover))
    est = make_estimator(cfg, T)
    assert isinstance(est, MotorFusion) and est.fuses_motor
    return est


def test_the_fused_position_is_the_joints_without_the_deflection_and_with_the_motors_resolution():
    _, q, qj, qm = _encoders()
    est = _fused()
    est.reset(qj[:1])
    fused = []
    for k in range(len(q)):
        est.observe_motor(qm[k:k + 1], np.ones(1, dtype=bool))
        fused.append(est.fuse(qj[k:k + 1], None)[0])
    err = (np.array(fused) - q)[500:]
    joint_err = (qj - q)[500:]
    # absolute: the joint encoder's reading (its floor's half-step bias included), not the deflection (10 steps)
    assert abs(err.mean() - joint_err.mean()) < 0.2 * JOINT_STEP
    assert np.std(err) < 0.35 * np.std(joint_err)         # most of the joint encoder's quantisation is gone
    # the velocity a backward difference makes of it: the joint encoder's steps are 48 mrad/s at 1 kHz
    assert np.std(np.diff(fused)[500:] / T - np.diff(q)[500:] / T) < 0.2 * np.std(np.diff(qj)[500:] / T
                                                                                   - np.diff(q)[500:] / T)


def test_without_a_motor_reading_a_joint_runs_on_its_joint_encoder_and_a_stale_one_keeps_its_correction(caplog):
    est = _fused()
    est.reset(np.zeros(2))
    qm = np.array([0.0105, math.nan])                    # joint 1's drive reports no motor encoder
    est.observe_motor(qm, np.ones(2, dtype=bool))
    with caplog.at_level(logging.WARNING, logger="cdr_rt.estimation.fused"):
        for _ in range(MotorFusion.CHECK_UPDATES):
            est.update(np.array([0.01, 0.02]))
    assert "joint(s) [1] report no motor encoder" in caplog.text
    assert est.fuse(np.array([0.01, 0.02]), None)[1] == 0.02            # the joint encoder's, as it came
    corr = est.fuse(np.array([0.01, 0.02]), None)[0] - 0.01
    est.observe_motor(qm, np.array([False, True]))       # joint 0 stale: its q extrapolated, the motor's old
    assert est.fuse(np.array([0.011, 0.02]), None)[0] == pytest.approx(0.011 + corr, abs=1e-15)


def test_an_estimate_stage_that_passes_no_motor_encoder_is_refused_not_run_on_the_joint_encoder():
    est = _fused()
    est.reset(np.zeros(2))
    with pytest.raises(RuntimeError, match="observe_motor"):
        est.update(np.zeros(2))


def test_the_crossover_must_be_below_nyquist():
    with pytest.raises(ConfigError, match="motor_encoder.crossover_hz: must be below the Nyquist"):
        load_run(CONFIGS / "runs" / "default.yaml", {"controller.estimation.motor_encoder.fuse": True,
                                                     "controller.estimation.motor_encoder.crossover_hz": 600.0})


# ------------------------------------------------------------------ the CAN loop, lockstep

def _true_error(run, duration: float) -> np.ndarray:
    """Reference minus the plant's joint angle at each sample's instant, after 1 s [deg]."""
    L = launch(run)
    truth = {}
    try:
        L.loop.start()
        sim = L.sims[0]
        tw = sim.twins[0]
        sync = tw._sync

        def spy(data, t):
            truth[round(sim.stamp(t) * 1e7)] = sim.plant.q[0].copy()
            sync(data, t)
        tw._sync = spy
        L.loop.begin()
        out = []
        for _ in range(int(round(duration / L.loop.T))):
            L.loop.cycle()
            rec = L.loop.rec
            assert L.loop.safety.fault is None
            key = round(rec.stamp[0] * 1e7)
            if rec.t - L.loop.t_begin >= 1.0 and key in truth:
                out.append(rec.ref.q - truth[key])
    finally:
        L.loop.stop()
        L.close()
    return np.degrees(np.array(out))


def test_fused_beats_the_joint_encoder_alone_on_every_joint_against_the_true_angle():
    over = {"loop.clock": "lockstep"}
    default = load_run(CONFIGS / "runs" / "default.yaml", over)
    fused = load_run(CONFIGS / "runs" / "default.yaml", {
        **over, "robot": str(CONFIGS / "robots" / "paper_2dof_two_encoders.yaml"),
        "controller": str(CONFIGS / "controllers" / "pid_nftsm_robot_fused.yaml")})
    e_joint, e_fused = _true_error(default, 3.0), _true_error(fused, 3.0)
    rms = lambda e: np.sqrt((e ** 2).mean(0))  # noqa: E731
    assert np.all(rms(e_fused) < 0.95 * rms(e_joint)), (rms(e_fused), rms(e_joint))
    assert np.all(np.abs(e_fused).max(0) < np.abs(e_joint).max(0))


def test_the_compiled_step_keeps_its_one_signature_whatever_arrays_the_stage_passes():
    """A second numba signature compiles in the middle of a run (half a second under the GIL: the
    drives' RPDO deadline trips): non-uniform dt, read-only views and lists all take the warm one."""
    pytest.importorskip("numba")
    est = _fused()
    est.reset(np.zeros(2))
    qm = np.broadcast_to(np.array([0.001, 0.002]), (2,))           # read-only
    for dt, fresh in ((None, None), (np.full(2, 0.0011), np.ones(2, dtype=bool)), ([0.001, 0.0009], [True, False])):
        est.observe_motor(qm, fresh)
        est.update(np.array([0.0, 0.001]), dt, np.zeros(2))
    assert len(est._step.signatures) == 1
