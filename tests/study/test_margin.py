"""The TDE stability margin tool: its study mapping matches the CAN loop, and the shipped gains keep a margin."""

import logging

import numpy as np
import pytest

from cdr_rt.cli import main
from cdr_rt.study.margin import WARN_FRACTION, margin, study_equivalent

from helpers import CONFIGS, lockstep_run


@pytest.fixture(scope="module")
def default_margin():
    return margin(lockstep_run("cia402"), duration=4.0, delays=False)


def test_shipped_robot_gains_keep_a_margin_on_every_joint(default_margin):
    """The elbow's limit is found (bracketed, not assumed); the shoulder (motor inertia 0.5, the
    torque-driven observer's own J in the TDE pairing) tracks up to the search cap, and the tool
    says so rather than inventing a limit."""
    elbow = next(j for j in default_margin.joints if j.joint == "elbow")
    assert elbow.first_unstable is not None, elbow
    assert elbow.mbar_max < elbow.first_unstable <= 1.05 * elbow.mbar_max + 1e-3
    for jm in default_margin.joints:
        if jm.first_unstable is None:
            assert jm.mbar_max >= 4 * jm.mbar, jm        # stable far above the configured value
            assert any(jm.joint in note and "no instability found" in note for note in default_margin.notes)
        assert jm.fraction <= WARN_FRACTION, jm           # below the warning threshold
    assert default_margin.warnings() == []


def test_an_mbar_past_half_its_limit_is_warned_about(default_margin):
    """The paper's elbow Mbar (0.15) is 30 % of the elbow's limit on the shipped pipeline (the
    predictor and the torque-driven observer moved it from ~0.2 to ~0.5); twice that is warned about."""
    elbow = next(j for j in default_margin.joints if j.joint == "elbow")
    run = lockstep_run("cia402", **{"controller.gains.mbar": [0.15, 0.6 * elbow.mbar_max]})
    rep = margin(run, duration=4.0, delays=False)
    w = rep.warnings()
    assert len(w) == 1 and "joint elbow" in w[0] and "lower it" in w[0]


def _can_loop_max_after_1s(launched, mbar, seconds=4.0):
    L = launched("cia402", **{"controller.gains.mbar": mbar})
    L.loop.start()
    L.loop.begin()
    for _ in range(int(seconds / L.loop.T)):
        L.loop.cycle()
        if L.loop.safety.fault is not None:
            return float("inf")
    return max(L.loop.tracking()["max_deg_after_1s"])


def test_the_margin_is_the_can_loops_margin(launched, default_margin):
    """The study mapping is what the tool's claim rests on: in the full CAN loop in lockstep an
    elbow Mbar 20 % below the limit it found tracks, one 20 % above it does not."""
    logging.getLogger("cdr_rt").setLevel(logging.CRITICAL)
    elbow = next(j for j in default_margin.joints if j.joint == "elbow")
    bound = default_margin.bound_deg                      # the tool's own criterion for this case
    assert 0.1 <= bound < 1.0
    below = _can_loop_max_after_1s(launched, [0.15, 0.8 * elbow.mbar_max])
    above = _can_loop_max_after_1s(launched, [0.15, 1.2 * elbow.first_unstable])
    assert below < 0.2 * bound and above > bound, (below, above)


def test_study_equivalent_maps_the_loop_timing():
    p = study_equivalent(lockstep_run("cia402"))          # periodic SYNC: the torque acts a period later
    assert p.command_delay == 1 and p.run.robot.plant.sensor.delay_periods == 0
    p = study_equivalent(lockstep_run("cia402", **{"loop.sync": "loop"}))
    assert p.command_delay == 0 and p.run.robot.plant.sensor.delay_periods == 1
    p = study_equivalent(lockstep_run("odrive"))
    assert p.command_delay == 0 and p.run.robot.plant.sensor.delay_periods == 0
    assert np.allclose(p.run.robot.plant.actuator.torque_limit, [200.0, 200.0])


def test_margin_cli_refuses_a_controller_without_mbar(tmp_path, capsys):
    run = tmp_path / "run.yaml"
    run.write_text(f"robot: {CONFIGS / 'robots' / 'paper_2dof.yaml'}\n"
                   f"controller: {CONFIGS / 'controllers' / 'pid.yaml'}\n"
                   f"case: {CONFIGS / 'cases' / 'case1.yaml'}\n")
    assert main(["margin", str(run)]) == 2
    assert "has no Mbar" in capsys.readouterr().err
