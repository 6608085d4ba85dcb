"""Every shipped robot controller (configs/controllers/*_robot.yaml) runs the paper robot through the CAN
loop with its 17-bit encoders. The paper's study files (ideal sensor, no estimation filters, Mbar 0.15 on
the elbow) fault within 0.4 s there: swapping to one of them on a robot would lose it, which is why the
robot forms exist."""

import dataclasses

import numpy as np
import pytest

from cdr_rt.config import load_section
from cdr_rt.service.launch import launch

from helpers import CONFIGS, lockstep_run

ROBOT_CONTROLLERS = sorted(p.stem for p in (CONFIGS / "controllers").glob("*_robot.yaml"))


def _run(name: str, seconds: float):
    run = lockstep_run("cia402")
    run = dataclasses.replace(run, controller=load_section("controller", CONFIGS / "controllers" / f"{name}.yaml", 2))
    L = launch(run)
    try:
        L.loop.start()
        L.loop.run(duration=seconds)
        return L.loop.safety.fault, L.loop.tracking()
    finally:
        L.loop.stop()
        L.close()


def test_every_law_has_a_robot_form():
    assert {n.removesuffix("_robot") for n in ROBOT_CONTROLLERS} == {"pid_nftsm", "tde_pd", "wang_nftsm",
                                                                      "van_pid_nftsm"}


@pytest.mark.parametrize("name", ROBOT_CONTROLLERS)
def test_robot_controller_tracks_case_1_through_the_can_loop(name):
    fault, tr = _run(name, 4.0)
    assert fault is None, fault
    assert np.all(np.array(tr["max_deg_after_1s"]) < 2.5), tr["max_deg_after_1s"]


def test_a_study_file_on_the_robot_loses_it():
    fault, _ = _run("wang_nftsm", 1.0)
    assert fault is not None and fault.cause in ("tracking_error", "velocity_limit", "torque_out_of_range")


def test_the_default_kalman_with_its_predictor_beats_the_filters_and_needs_its_nhat_filter():
    """pid_nftsm_robot.yaml (kalman with the torque as input, the law fed the state at the instant its
    torque acts) against pid_nftsm_robot_filters.yaml (the same gains, the paper's filters): both run the
    CAN loop with the 17-bit encoder, the default tracks better; without its Nhat filter it loses the
    robot within two seconds (degrees of error, then the tracking-error fault)."""
    fault, kal = _run("pid_nftsm_robot", 4.0)
    assert fault is None, fault
    fault, filt = _run("pid_nftsm_robot_filters", 4.0)
    assert fault is None, fault
    assert np.all(np.array(kal["rms_deg_after_1s"]) < np.array(filt["rms_deg_after_1s"]))
    run = lockstep_run("cia402")
    cfg = load_section("controller", CONFIGS / "controllers" / "pid_nftsm_robot.yaml", 2)
    assert cfg.estimation.method == "kalman" and cfg.estimation.predict
    bare = dataclasses.replace(cfg, estimation=dataclasses.replace(cfg.estimation, nhat_filter=dataclasses.replace(
        cfg.estimation.nhat_filter, order=0)))
    L = launch(dataclasses.replace(run, controller=bare))
    try:
        L.loop.start()
        L.loop.run(duration=2.0)
        lost = L.loop.tracking()["max_deg"]
        assert L.loop.safety.fault is not None or max(lost) > 100 * max(kal["max_deg_after_1s"]), lost
    finally:
        L.loop.stop()
        L.close()
