"""Robots with many joints: the 6- and 12-joint arms (planar_chain) in the study and the CAN loop.

Tracking bound, every joint, RMS of the error after the first second: 0.2 deg, 1 % of the 20 deg
reference amplitude. Measured (arm*_case1, 3 s): study 0.037-0.042 deg, CAN loop in lockstep
(12 joints on 4 buses) 0.039-0.068 deg, so the bound has a margin of 3x or more; an Mbar detuned to
half of the chosen values gives 0.62 deg on the 12-joint arm, 0.25 deg on the 6-joint one (20 s
study), and a diverging run is infinite: both fail it.
"""

import copy

import numpy as np
import pytest

from cdr_rt.cli import main
from cdr_rt.config import load_run, load_section
from cdr_rt.schema import ConfigError, load_yaml
from cdr_rt.service.launch import launch
from cdr_rt.study.runner import simulate, with_overrides
from drivers.busload import BusLoadError, check_bus_load

from helpers import CONFIGS

BOUND_DEG = 0.2
ARMS = {"arm6": ("arm6_2bus", 6, 2), "arm12": ("arm12_4bus", 12, 4)}


@pytest.mark.parametrize("path", ["robots/arm12_4bus.yaml", "runs/arm12.yaml", "robots/arm6_2bus.yaml",
                                  "runs/arm6.yaml"])
def test_arm_files_pass_check(path, capsys):
    assert main(["check", str(CONFIGS / path)]) == 0
    assert "valid" in capsys.readouterr().out


@pytest.mark.parametrize("arm", ARMS)
def test_bus_load_admits_three_drives_per_bus_and_refuses_four(arm):
    """At 1 kHz each bus carries 3 CiA 402 drives under its 80 % limit; a 4th on one bus is refused."""
    robot_file, n, n_buses = ARMS[arm]
    robot = load_section("robot", CONFIGS / "robots" / f"{robot_file}.yaml")
    assert robot.n_joints == n and len(robot.buses) == n_buses
    loads = check_bus_load(robot, 0.001)
    assert len(loads) == n_buses
    for b in loads:
        assert 0.5 < b.load <= b.limit == 0.8, str(b)
    data, _ = load_yaml(CONFIGS / "robots" / f"{robot_file}.yaml")
    crowded = copy.deepcopy(data)
    crowded["joints"][3]["bus"] = crowded["joints"][0]["bus"]       # joint 4 joins joints 1-3
    with pytest.raises(BusLoadError, match="bus a"):
        check_bus_load(load_section("robot", "<crowded>", data=crowded, lines={}), 0.001)


def test_planar_chain_joint_count_is_checked():
    """planar_chain takes 1..12 joints: a 13th is a clear error at plant.links.model."""
    data, _ = load_yaml(CONFIGS / "robots" / "arm12_4bus.yaml")
    data = copy.deepcopy(data)
    extra = copy.deepcopy(data["joints"][-1])
    extra.update(name="j13", bus="d")
    extra["driver"]["node_id"] = 13
    data["joints"].append(extra)
    data["plant"] = {"motor": {"inertia": 0.1, "damping": 0.01}, "cable": {"stiffness": 1e3, "damping": 1.0},
                     "links": {"model": "planar_chain", "masses": 0.1, "lengths": 0.1},
                     "friction": {"viscous": 0.01, "coulomb": 0.01}}
    with pytest.raises(ConfigError) as exc:
        load_section("robot", "<13 joints>", data=data, lines={})
    assert any(i.path == "plant.links.model" and "1 to 12 joints" in i.message for i in exc.value.issues), exc.value


@pytest.mark.parametrize("arm", ARMS)
def test_study_tracks_every_joint(arm):
    run = load_run(CONFIGS / "runs" / f"{arm}.yaml", {"loop.clock": "lockstep", "case.duration": 3.0})
    assert run.robot.plant.links.model == "planar_chain" and run.n_joints == ARMS[arm][1]
    m = simulate(run, record=False).metrics[0]
    assert not m["diverged"]
    rms = np.array(m["rms_deg_after_1s"])
    assert rms.shape == (run.n_joints,) and np.all(rms < BOUND_DEG), rms
    limits = np.array([j.limits.torque for j in run.robot.joints])
    assert np.all(np.array(m["tau_max"]) < limits), (m["tau_max"], limits)   # never needs a clamp


def test_study_detuned_mbar_fails_the_bound():
    """The bound separates tuned from detuned: half the chosen Mbar on the 12-joint arm misses it."""
    run = load_run(CONFIGS / "runs" / "arm12.yaml", {"loop.clock": "lockstep", "case.duration": 3.0})
    half = (0.5 * np.array(run.controller.gains.mbar)).tolist()
    m = simulate(with_overrides(run, {"controller.gains.mbar": half}), record=False).metrics[0]
    assert max(m["rms_deg_after_1s"]) > BOUND_DEG, m["rms_deg_after_1s"]


def test_can_loop_tracks_twelve_joints_on_four_buses():
    """The CAN loop in lockstep (CiA 402 on 4 simulated buses) tracks arm12_case1 on every joint."""
    L = launch(load_run(CONFIGS / "runs" / "arm12.yaml", {"loop.clock": "lockstep"}))
    try:
        assert len(L.buses) == 4 and len(L.loop.drivers) == 12
        L.loop.start()
        L.loop.run(duration=2.5)
        assert L.loop.k == 2500
        assert L.loop.safety.fault is None, L.loop.safety.fault
        assert not any(L.loop.safety.counters()["torque_clamped"])
        for name, io in L.loop.buses.items():
            assert io.received >= 3 * 2500, (name, io.received)            # 3 drives' feedback per cycle
        assert all(d.feedback.frames >= 2500 for d in L.loop.drivers)
        rms = np.array(L.loop.tracking()["rms_deg_after_1s"])
        assert rms.shape == (12,) and np.all(rms < BOUND_DEG), rms
        # and the simulated arm really followed: its true joint angles are near the reference
        assert np.max(np.abs(np.degrees(L.sims[0].q - L.loop.ref.q))) < 1.0
    finally:
        L.loop.stop()
        L.close()
