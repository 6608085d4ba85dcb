"""The bring-up tools on the simulated robot, where the truth is known: the probe gate, the deep
probe, clear-errors, SDO, zeroing, the jog's direction / gear-ratio check (the simulator built from
the true robot file, the tools from a wrong one) and the identification's inertia and Mbar."""

from __future__ import annotations

import dataclasses
import json
import math

import can
import numpy as np
import pytest

from cdr_rt.bringup import model
from cdr_rt.bringup.identify import RECOMMEND, identify
from cdr_rt.bringup.jog import jog
from cdr_rt.bringup.probe import clear_errors, inspect
from cdr_rt.bringup.rig import BringupRefused, PoseReference, Rig, hold_estimation
from cdr_rt.bringup.sdo import transfer
from cdr_rt.bringup.zero import zero
from cdr_rt.cli import main
from cdr_rt.config import load_run, load_section, to_plain
from cdr_rt.service.calibration import calibration_path, load_calibration
from cdr_rt.service.launch import launch
from cdr_rt.study.margin import margin, study_equivalent
from cdr_rt.study.runner import with_overrides
from drivers.base import Units

from bringup_helpers import degrees, robot_file, run_file, true_robot, variant
from drives_helpers import TwinHost
from drives_helpers import robot as shipped_robot
from helpers import CONFIGS


def _frames(sim) -> list:
    seen: list = []
    sim.frame_hooks.append(lambda channel, msg: (seen.append(msg), msg)[1])
    return seen


# ------------------------------------------------------------------ the probe gate

def test_nothing_moves_before_the_probe_passes(tmp_path):
    true = robot_file(tmp_path)
    wrong = variant(true, "wrong", (("cia402: {rated_torque: 10.0", "cia402: {rated_torque: 12.0"),))
    with true_robot(true) as sim, Rig.open(wrong, lockstep=True) as rig:
        frames = _frames(sim)
        for tool in (lambda: zero(rig), lambda: jog(rig, "shoulder"), lambda: identify(rig, duration=1.0)):
            with pytest.raises(BringupRefused, match="the probe did not pass, nothing moved: shoulder: rated "
                                                     "torque 0x6076: drive 10000 mN m, robot file 12000 mN m"):
                tool()
        assert frames and not any(m.arbitration_id in (0x201, 0x202) for m in frames)    # not one RPDO
        assert not calibration_path(wrong).exists()


def test_inspect_reads_every_joint_against_the_robot_file_and_finds_strangers(tmp_path, capsys):
    true = robot_file(tmp_path)
    wrong = variant(true, "wrong", (("node_id: 2", "node_id: 5"), ("counts_per_rev: 131072}", "counts_per_rev: 4096}")))
    with true_robot(true):
        with Rig.open(wrong, lockstep=True) as rig:
            rep = inspect(rig, listen=0.05)
        assert main(["inspect", str(wrong), "--lockstep", "--no-scan", "--json", str(tmp_path / "i.json")]) == 1
    shoulder, elbow = rep.joints
    assert shoulder.answered and shoulder.errors == "none" and shoulder.identity["product"] == "0x0000C402"
    enc = next(c for c in shoulder.checks if c.what.startswith("encoder resolution"))
    assert enc.ok is False and "drive 131072/1 = 131072 increments per motor revolution, robot file 4096" in enc.detail
    assert next(c for c in shoulder.checks if c.what.startswith("rated torque")).ok is True
    assert abs(shoulder.position_deg * 4096 / 131072 - 10.0) < 0.01   # 10 deg, read through the wrong resolution
    assert not elbow.answered and not rep.ok
    assert rep.strangers == ["bus sim0: cia402 node 2"]
    saved = json.loads((tmp_path / "i.json").read_text())
    assert saved["ok"] is False and saved["joints"][1]["answered"] is False
    assert "problem: elbow: cia402 node 5 on bus sim0 does not answer" in capsys.readouterr().out


@pytest.mark.parametrize("protocol", ["cia402", "mit", "odrive"])
def test_clear_errors_resets_a_latched_drive_fault(tmp_path, protocol):
    path = robot_file(tmp_path, protocol)
    with true_robot(path) as sim, Rig.open(path, lockstep=True) as rig:
        sim.twins[1].inject_fault(sim.t)
        sim.step(30)
        before = rig.probe()
        assert before[0].ok and not before[1].ok and before[1].errors != "none"
        with pytest.raises(BringupRefused, match="elbow: drive reports errors"):
            rig.require()
        cleared = clear_errors(rig)
        assert [c.after for c in cleared] == ["none", "none"] and cleared[1].before == before[1].errors
        assert all(r.ok for r in rig.probe())


def test_sdo_through_canopen_and_through_our_own_client(tmp_path):
    host = TwinHost(shipped_robot("cia402").joints)
    bus = can.Bus(interface="virtual", channel=host.channel)
    try:
        r = transfer(bus, 1, 0x6041, client="canopen")
        assert (r.value, r.client, len(r.data)) == (0x0250, "canopen", 2) and "via canopen" in r.text()
        assert transfer(bus, 1, 0x1017, 0, 50, size=2, client="canopen").data == b"\x32\x00"
        assert transfer(bus, 1, 0x1017, client="canopen").value == 50
        with pytest.raises(BringupRefused, match="0x6099:0 refused: .*0x06020000"):
            transfer(bus, 1, 0x6099, client="canopen")
    finally:
        bus.shutdown()
        host.close()
    path = robot_file(tmp_path)
    with true_robot(path), Rig.open(path, lockstep=True) as rig:
        io = rig.buses["sim0"]
        r = transfer(io.bus, 2, 0x6076, client="cdr-rt", clock=rig.clock)
        assert (r.value, r.client, len(r.data)) == (10000, "cdr-rt", 4)
        transfer(io.bus, 2, 0x607C, 0, -7, size=4, client="cdr-rt", clock=rig.clock)
        assert transfer(io.bus, 2, 0x607C, client="cdr-rt", clock=rig.clock).signed == -7
        with pytest.raises(BringupRefused, match=r"0x6041:0 refused: read-only object \(0x06010002\)"):
            transfer(io.bus, 2, 0x6041, 0, 1, size=2, client="cdr-rt", clock=rig.clock)


# ------------------------------------------------------------------ zero

@pytest.mark.parametrize("protocol,method", [("cia402", "drive"), ("mit", "drive"), ("odrive", "drive"),
                                             ("cia402", "offset"), ("mit", "offset")])
def test_after_zeroing_the_reported_angle_is_the_plants(tmp_path, protocol, method):
    """The encoders are mounted 0.2 / -0.3 rad away from the robot file's zero; the user holds the robot
    at a pose whose angles are known (here: the plant's) and zeroes. A new run (the calibration loaded)
    then reads the plant's angle, through the loop's cyclic feedback as through the drive."""
    path = robot_file(tmp_path, protocol)
    with true_robot(path, pose_deg=(12.0, -25.0), zero_offsets=(0.2, -0.3)) as sim:
        with Rig.open(path, lockstep=True) as rig:
            assert np.allclose(rig.positions() - sim.q, [-0.2, 0.3], atol=1e-3)       # wrong before
            res = zero(rig, degrees(sim.q), method)
            step = [d.position_resolution() for d in rig.drivers]
        assert res.path == calibration_path(path) and load_calibration(res.path).joints["elbow"].method == method
        if method == "drive":      # the drive's own position reads 0 at the pose now
            assert all(abs(j.zero_offset - math.radians(j.pose_deg)) < 2 * s + 1e-6
                       for j, s in zip(res.joints, step, strict=True))
        changed = {"cia402": lambda tw: tw.position_origin, "mit": lambda tw: tw.zero,
                   "odrive": lambda tw: tw.position_offset}[protocol]
        assert all((changed(tw) != 0) == (method == "drive") for tw in sim.twins)
        with Rig.open(path, lockstep=True) as rig:
            tol = 2 * max(step) + 2 * math.pi / 2 ** 17 + 1e-6          # the drive's step, the 17-bit encoder's
            assert np.allclose(rig.positions(), sim.q, atol=tol)
            log = rig.move([], PoseReference, 0.05, rig.hold_controller("pid"))      # nothing enabled
            assert log.fault is None and np.allclose(log.q[-1], sim.q, atol=tol)


def test_zero_cli_writes_the_calibration_check_shows(tmp_path, capsys):
    path = robot_file(tmp_path, "odrive")
    assert main(["zero", str(path), "--lockstep", "--method", "offset", "--pose-deg", "5,-5"]) == 0
    out = capsys.readouterr().out
    assert f"calibration written: {calibration_path(path)}" in out and "reads 5.0000 deg now" in out
    assert main(["check", str(path)]) == 0
    assert "elbow: zero_offset" in capsys.readouterr().out
    assert main(["zero", str(path), "--lockstep", "--pose-deg", "1,2,3"]) == 1
    assert "give one angle per joint (2: shoulder, elbow), got 3" in capsys.readouterr().err


# ------------------------------------------------------------------ jog

JOG_CASES = {
    "right": (),
    "direction": (("node_id: 1\n", "node_id: 1\n      direction: -1\n"),),
    "gear_ratio": (("gear_ratio: 10.0", "gear_ratio: 5.0"),),
}


@pytest.mark.parametrize("protocol,case", [("cia402", "right"), ("cia402", "direction"), ("cia402", "gear_ratio"),
                                           ("mit", "direction"), ("odrive", "gear_ratio")])
def test_jog_catches_a_wrong_direction_or_gear_ratio(tmp_path, protocol, case):
    """The simulator keeps the true robot (the shipped one: a 17-bit joint encoder); the tool runs from a
    robot file with the shoulder's direction reversed or its gear ratio halved. Besides the verdicts, the
    fit itself against the plant's true values, in the loop's frame (a gear ratio r times the file's
    shows the inertia J / r^2 and the Coulomb friction Fc / r): inertia within 5 % (measured 1.7-2.6 %),
    Coulomb friction within 15 % (measured 0-8 %)."""
    true = robot_file(tmp_path, protocol)
    edits = JOG_CASES[case]
    if protocol == "mit":
        edits = tuple((a.replace("10.0", "4.0"), b.replace("5.0", "2.0")) for a, b in edits)
    if protocol == "odrive" and case == "gear_ratio":     # the wrong file must still be valid: its drive
        edits += (("current_limit: 70.0", "current_limit: 140.0"),)   # gives the torque limit at half the gear
    if protocol == "cia402" and case == "gear_ratio":    # and its 0x6072 (300 N m at gear 10) still gives it
        edits += (("torque: 200.0", "torque: 140.0"),)
    wrong = variant(true, case, edits)
    with true_robot(true) as sim, Rig.open(wrong, lockstep=True) as rig:
        enabled: list = []
        sim.frame_hooks.append(lambda ch, m: (enabled.append([tw.torque_enabled for tw in sim.twins]), m)[1])
        res = jog(rig, "shoulder", 5.0)
    assert res.fault is None and res.positive_motion is True, res.text()
    assert any(e[0] for e in enabled) and not any(e[1] for e in enabled)        # the elbow never enabled
    shoulder = load_section("robot", wrong).joints[0]
    assert 0 < res.max_torque <= res.torque_limit == pytest.approx(0.2 * shoulder.limits.torque)  # a fifth of it
    cfg = shoulder.driver
    r = 2.0 if case == "gear_ratio" else 1.0
    true_plant = load_section("robot", true).plant
    assert abs(res.fit.inertia * r ** 2 / res.model_inertia - 1) < 0.05, res.text()   # the file's model is the truth's
    assert abs(res.fit.coulomb * r / true_plant.friction.coulomb[0] - 1) < 0.15, res.text()
    assert res.fit.window == 81 and 5.0 < res.fit.bandwidth_hz < 15.0 and "smoothed over 81 samples" in res.text()
    if case == "right":
        assert res.ok and res.fixes == [] and res.sign == 1 and abs(res.ratio - 1) < 0.03, res.text()
        assert abs(res.fit.offset / res.model_gravity - 1) < 0.05, res.text()          # the holding torque
    elif case == "direction":
        assert res.sign == -1 and not res.ok
        assert res.fixes == ["driver.direction of joint shoulder: -1 -> 1 (the joint moves against its positive "
                             "direction: the holding torque has the opposite sign of the model's gravity)"]
    else:
        assert res.sign == 1 and abs(res.ratio - 2.0) < 0.06 and len(res.fixes) == 1, res.text()
        fix = res.fixes[0]
        assert fix.startswith(f"driver.gear_ratio of joint shoulder: {cfg.gear_ratio:g} -> ")
        assert abs(float(fix.split(" -> ")[1].split()[0]) / (2 * cfg.gear_ratio) - 1) < 0.05


def test_a_drive_that_pushes_against_its_torque_is_stopped_and_named(tmp_path):
    """A drive whose torque polarity disagrees with its position (a drive setting no robot file value
    fixes): the hold runs away, the safety stage stops it, the jog says so. The hold estimates without
    a torque model (the filters): a torque-driven observer assumes the very polarity the jog checks."""
    path = robot_file(tmp_path)
    run = run_file(path, controller="pid_nftsm_robot_filters")

    class Reversed(Units):
        def motor_torque(self, tau: float) -> float:
            return -super().motor_torque(tau)

    with true_robot(path) as sim, Rig.open(run, lockstep=True) as rig:
        rig.drivers[0].units = Reversed(rig.drivers[0].cfg)
        res = jog(rig, "shoulder", 5.0)
        assert not any(tw.torque_enabled for tw in sim.twins)                   # the safe state
    assert res.fault and ("velocity_limit" in res.fault or "tracking_error" in res.fault), res.text()
    assert res.positive_motion is False and res.fit.inertia < 0 and not res.ok
    assert "positive torque gives positive motion: NO: the drive's torque and position polarities" in res.text()
    assert res.fixes[0].startswith("the drive turns the joint against the torque it is told")


# ------------------------------------------------------------------ identify

def _case1_rms(run, mbars: list[list[float]], seconds: float) -> list[dict]:
    pipe = study_equivalent(run, seconds)
    rows = [with_overrides(pipe.run, {"controller.gains.mbar": m}) for m in mbars]
    return pipe.simulate(rows, record=False).metrics


def test_identify_finds_the_plants_inertia_and_an_mbar_that_runs_case_1(tmp_path):
    """The robot file's motor inertias are half the truth (a guess); identification on the simulator of
    the shipped robot (a 17-bit joint encoder) finds, against the plant's true values: the effective
    inertia I + M_ii(q) within 5 % (measured -2.7 / -0.4 %), the viscous damping Dm + Fv within 10 %
    (2 / 5 %), the Coulomb friction within 10 % (2 / 2 %), the motor inertia of the corrected model
    within 10 % (-4.8 / -0.5 %), and an Mbar within 10 % of the one the same margin rule gives on the
    true plant (-5.7 / 0 %). Its recommended Mbar runs case 1 through the CAN loop in lockstep with the
    robot's estimation pipeline, with RMS within 2x of the best Mbar of a sweep."""
    true = robot_file(tmp_path)
    wrong = variant(true, "wrong", (("inertia: [0.5, 0.2]", "inertia: [0.25, 0.1]"),))
    plant = load_section("robot", true).plant
    out = tmp_path / "tuned.yaml"
    with true_robot(true) as sim, Rig.open(run_file(wrong)) as rig:
        res = identify(rig, duration=1.5, margin_duration=3.0, out=out, model_out=tmp_path / "model.yaml")
        q = sim.q
    assert not res.aborted and res.recommended is not None, res.text()
    truth = model.effective_inertia(plant, 2, q)
    got = np.array([j.fit.inertia for j in res.joints])
    assert np.all(np.abs(got / truth - 1) < 0.05), (got, truth)
    damping = np.array([j.fit.damping for j in res.joints])
    assert np.all(np.abs(damping / model.damping(plant) - 1) < 0.10), (damping, model.damping(plant))
    coulomb = np.array([j.fit.coulomb for j in res.joints])
    assert np.all(np.abs(coulomb / np.array(plant.friction.coulomb) - 1) < 0.10), (coulomb, plant.friction.coulomb)
    assert np.allclose(res.model_run.robot.plant.motor.inertia, plant.motor.inertia, rtol=0.10)
    on_truth = margin(dataclasses.replace(res.model_run, robot=dataclasses.replace(res.model_run.robot, plant=plant)),
                      duration=3.0, delays=False)
    true_mbar = RECOMMEND * np.array([m.mbar_max for m in on_truth.joints])
    assert np.all(np.abs(np.array(res.recommended) / true_mbar - 1) < 0.10), (res.recommended, true_mbar)
    for j in res.joints:                                # the band stays below a fifth of the cable resonance
        assert j.band_hz[1] <= 0.2 * j.cable_hz + 1e-9 and j.fit.r2 > 0.99
    tuned = load_section("controller", out, 2)
    assert np.allclose(tuned.gains.mbar, res.recommended, rtol=1e-3)
    assert tuned.purpose == "robot"                          # identified on the robot: for the robot
    identified = load_run(tmp_path / "model.yaml")          # the model for `cdr-rt tune` / `cdr-rt margin`
    assert identified.robot.plant.motor == res.model_run.robot.plant.motor
    assert identified.controller.gains.mbar == tuned.gains.mbar
    # the recommended Mbar on the true robot: the CAN loop in lockstep, then a sweep in the study mapping
    run = load_run(run_file(true, "true_run"), {"controller.gains.mbar": list(tuned.gains.mbar)})
    L = launch(run)
    try:
        L.loop.start()
        L.loop.begin()
        for _ in range(3000):
            L.loop.cycle()
        assert L.loop.safety.fault is None
        can_rms = L.loop.tracking()["rms_deg_after_1s"]
    finally:
        L.loop.stop()
        L.close()
    grid = [0.1, 0.25, 0.5, 0.75, 0.95]
    limits = [m.mbar_max for m in res.margin.joints]
    sweep = [[a * limits[0], b * limits[1]] for a in grid for b in grid]
    metrics = _case1_rms(run, sweep + [list(tuned.gains.mbar)], 3.0)
    mine, rest = metrics[-1], [m for m in metrics[:-1] if not m["diverged"]]
    assert not mine["diverged"] and np.all(np.isfinite(can_rms))
    best = np.min([m["rms_deg_after_1s"] for m in rest], axis=0)
    assert np.all(np.array(mine["rms_deg_after_1s"]) <= 2 * best), (mine["rms_deg_after_1s"], best)
    assert np.all(np.array(can_rms) <= 2 * best), (can_rms, best)


def test_an_excitation_that_goes_too_far_is_stopped_by_the_safety_stage(tmp_path):
    path = robot_file(tmp_path)
    with true_robot(path) as sim, Rig.open(path, lockstep=True) as rig:
        res = identify(rig, amplitude=20.0, duration=1.0, joints=["elbow"], max_deviation_deg=0.5)
        assert not any(tw.torque_enabled for tw in sim.twins)
    assert res.aborted and res.recommended is None
    assert "tracking_error joint elbow" in res.joints[0].fault and "ABORTED by the safety stage" in res.text()
    assert res.joints[0].moved_deg < 1.0


def test_identify_refuses_what_is_not_low_amplitude(tmp_path):
    path = robot_file(tmp_path)
    with true_robot(path), Rig.open(path, lockstep=True) as rig:
        with pytest.raises(BringupRefused, match="at most half the joint's torque limit"):
            identify(rig, amplitude=150.0)


def test_a_hold_does_not_trust_a_torque_driven_observer_on_an_unchecked_drive():
    kalman = {"tde_delay": 1, "method": "kalman", "kalman": {"bandwidth_hz": 70.0, "torque_input": True}}
    held = hold_estimation(kalman)
    assert held["method"] == "filters" and held["tde_delay"] == 1 and held["velocity_filter"]["cutoff_hz"] > 0
    no_input = {"method": "kalman", "kalman": {"torque_input": False}}
    assert hold_estimation(no_input) is no_input                       # the run's own, where it assumes no torque
    filters = load_section("controller", CONFIGS / "controllers" / "pid_nftsm_robot_filters.yaml", 2)
    assert hold_estimation(to_plain(filters.estimation)) == to_plain(filters.estimation)


def test_sdo_by_robot_file_needs_a_joint_with_an_sdo_server(tmp_path, capsys):
    """`cdr-rt sdo --config` finds the node among the joints whose drive has an SDO server (CiA 402)."""
    path = robot_file(tmp_path, "mit")
    with true_robot(path):
        code = main(["sdo", "read", "1", "0x6041", "--config", str(path), "--lockstep"])
    assert code != 0 and f"{path}: no CiA 402 joint with node id 1" in capsys.readouterr().err
