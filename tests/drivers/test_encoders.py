"""Two encoders on the simulated CiA 402 drives: the motor's (0x6064) before the cable, the joint's
(0x60E4:1) after it; the driver takes the joint's position from the one the robot file names."""

from __future__ import annotations

import dataclasses
import math
import re
import struct

import can
import numpy as np
import pytest
from canopen.sdo.exceptions import SdoAbortedError

import sim_bus.firmware.cia402 as twin
from cdr_rt.bringup.probe import inspect
from cdr_rt.bringup.rig import Rig
from cdr_rt.bringup.zero import zero
from cdr_rt.config import ConfigError
from cdr_rt.rt.read import Reader
from cdr_rt.rt.record import CycleRecord
from cdr_rt.service.launch import launch
from drivers import cia402 as C
from drivers.base import BringupError

from bringup_helpers import robot_file, true_robot
from drives_helpers import cia402_master, robot
from helpers import lockstep_run

CPR = 131072
COUNTS_PER_RAD = CPR / (2 * math.pi)
JOINT_STEP = 2 * math.pi / 2**17            # the shipped 17-bit joint encoder [rad per joint count]


@pytest.fixture
def drive():
    """One bare simulated drive (node 1) and a canopen master; its motor ahead of the joint by 1 mrad."""
    with cia402_master(0.3) as (host, node, tw):
        tw.sample(0.3, 0.0, 0.301, 0.5)
        yield host, node, tw


def test_0x6064_is_the_motor_behind_the_cable_and_0x60E4_the_joint_in_the_same_increments(drive):
    host, node, tw = drive
    motor, joint = math.floor(10 * 0.301 * COUNTS_PER_RAD), math.floor(10 * 0.3 * COUNTS_PER_RAD)
    assert node.sdo[0x6064].raw == motor
    assert node.sdo[0x60E4][0].raw == 1
    assert node.sdo[0x60E4][1].raw == joint
    assert node.sdo[0x606C].raw == round(10 * 0.5 * 60 / (2 * math.pi))      # the motor's velocity [rpm]
    with pytest.raises(SdoAbortedError):
        node.sdo[0x60E4][1].raw = 0                                         # read-only
    # homing on the current position zeroes both encoders: each reads -home offset here
    node.sdo[0x6098].raw = 37
    node.sdo[0x607C].raw = 7
    node.sdo[0x6060].raw = C.MODE_HOMING
    for cw in (0x06, 0x07, 0x0F, 0x1F):
        node.sdo[0x6040].raw = cw
    assert node.sdo[0x6041].raw & C.SW_HOMING_ATTAINED
    assert (node.sdo[0x6064].raw, node.sdo[0x60E4][1].raw) == (-7, -7)
    tw.sample(0.31, 0.0, 0.3105, 0.0)
    assert node.sdo[0x6064].raw == math.floor(10 * 0.3105 * COUNTS_PER_RAD) - motor - 7
    assert node.sdo[0x60E4][1].raw == math.floor(10 * 0.31 * COUNTS_PER_RAD) - joint - 7
    tw.reboot(host.t)
    assert tw.position_origin == tw.joint_origin == 0


def _driver(source: str, other: bool = False) -> C.Cia402Driver:
    j = robot("cia402").joints[0]
    cfg = dataclasses.replace(j.driver, cia402=dataclasses.replace(j.driver.cia402, position_source=source,
                                                                   other_encoder_mapped=other))
    return C.Cia402Driver(j.name, cfg, 0.001)


@pytest.mark.parametrize("source,tpdo1,tpdo3", [("joint_encoder", 0x60E40120, 0x60640020),
                                               ("motor_encoder", 0x60640020, 0x60E40120)])
def test_the_joints_position_object_is_mapped_into_tpdo1_and_the_other_only_if_asked(source, tpdo1, tpdo3):
    plain = _driver(source).configuration()
    assert (0x1A00, 2, tpdo1, 4) in plain
    assert not any(index in (0x1802, 0x1A02) for index, *_ in plain)          # the default's bus load
    assert _driver(source).frames_per_cycle() == [4, 8]
    both = _driver(source, other=True)
    cfg = both.configuration()
    assert (0x1A02, 1, tpdo3, 4) in cfg and (0x1802, 1, C.TPDO3 + 1, 4) == cfg[cfg.index((0x1A02, 0, 1, 1)) + 2]
    assert both.frames_per_cycle() == [4, 8, 4]


def test_tpdo3_carries_the_motor_encoder_into_the_feedback():
    d = _driver("joint_encoder", other=True)
    d.handle(_frame(C.TPDO1 + 1, C.encode_tpdo1(0x0237, 30000, 0)), 1.0)
    d.handle(_frame(C.TPDO3 + 1, struct.pack("<i", 30010)), 1.0)
    assert d.feedback.position == pytest.approx(30000 / COUNTS_PER_RAD / 10, abs=1e-15)
    assert d.feedback.motor_position == pytest.approx(30010 / COUNTS_PER_RAD / 10, abs=1e-15)
    with pytest.raises(C.ProtocolError, match="TPDO3 must be 4 bytes"):
        d.handle(_frame(C.TPDO3 + 1, b"\0\0\0"), 1.0)
    m = _driver("motor_encoder")
    m.handle(_frame(C.TPDO1 + 1, C.encode_tpdo1(0x0237, 30010, 0)), 1.0)
    assert m.feedback.motor_position == m.feedback.position
    assert math.isnan(_driver("joint_encoder").feedback.motor_position)


def _frame(arb, data):
    return can.Message(arbitration_id=arb, data=bytes(data), is_extended_id=False)


SRC = "robot.joints.{}.driver.cia402.{}"


@pytest.fixture(scope="module")
def both_encoders():
    """The default run, the joint's position from the joint encoder and the motor's in TPDO3, enabled."""
    run = lockstep_run("cia402", **{SRC.format(i, "other_encoder_mapped"): True for i in (0, 1)})
    L = launch(run)
    try:
        L.loop.start()
        L.loop.begin()
        for _ in range(300):
            L.loop.cycle()
        yield L
    finally:
        L.loop.stop()
        L.close()


def test_the_loop_gets_the_joint_encoder_and_the_motor_encoder_differs_by_the_cables_deflection(both_encoders):
    L = both_encoders
    plant = L.sims[0].plant
    fb = [d.feedback for d in L.loop.drivers]
    q = np.array([f.position for f in fb])
    qm = np.array([f.motor_position for f in fb])
    # one SYNC old at the read; the robot holds its start pose against gravity at this point of case 1
    deflection = plant.phi[0] - plant.q[0]
    assert np.all(np.abs(deflection) > 4 * JOINT_STEP)          # the cable deflects under gravity and motion
    assert np.abs(q - plant.q[0]).max() < 3 * JOINT_STEP + 1e-3 * np.abs(plant.qd[0]).max()
    assert np.abs((qm - q) - deflection).max() < 3 * JOINT_STEP + 1e-3 * np.abs(plant.qd[0] - plant.phid[0]).max()
    # the joint's position is the 17-bit joint encoder's: 0x60E4:1 moves in steps of gear = 10 increments
    # (floor of gear x the encoder's angle in 0x6064's increments: a multiple of 10 or one below it)
    counts = np.round(q * 10 * COUNTS_PER_RAD).astype(int)
    assert set((counts % 10).tolist()) <= {0, 9}


def test_read_position_reads_the_position_source_and_read_encoders_both(both_encoders):
    L = both_encoders
    d = L.loop.drivers[0]
    link = L.loop.session.link(d)
    joint, motor = d.read_encoders(link)
    assert d.read_position(link) == joint
    assert motor is not None and motor - joint == pytest.approx(L.sims[0].plant.phi[0, 0] - L.sims[0].plant.q[0, 0],
                                                                abs=3 * JOINT_STEP)


def test_a_drive_without_a_joint_encoder_input_is_refused_at_bring_up_naming_the_key(monkeypatch):
    factory = twin.od_table
    monkeypatch.setattr(twin, "od_table", lambda *a: {k: v for k, v in factory(*a).items() if k[0] != 0x60E4})
    L = launch(lockstep_run("cia402", **{"robot.buses.sim0.channel": "no-joint-encoder"}))   # a world of its own
    try:
        with pytest.raises(BringupError, match="0x60E4:1.*position_source: motor_encoder"):
            L.loop.start()
    finally:
        L.loop.stop()
        L.close()


def test_a_wrong_position_source_names_the_file_line_and_key():
    key = r"joints\[0\].driver.cia402.position_source"
    with pytest.raises(ConfigError, match=rf"paper_2dof.yaml:\d+: {key}: must be one"):
        lockstep_run("cia402", **{SRC.format(0, "position_source"): "joint"})


# ------------------------------------------------------------------ bring-up tools


def test_inspect_shows_both_encoders_and_zero_homes_the_one_the_position_comes_from(tmp_path):
    path = robot_file(tmp_path)                         # joint encoder as the position
    with true_robot(path, pose_deg=(12.0, -25.0), zero_offsets=(0.2, -0.3)) as sim:
        deflection = np.degrees(sim.plant.phi[0] - sim.plant.q[0])      # the cable holds the arm up
        assert np.all(np.abs(deflection) > 0.005)
        with Rig.open(path, lockstep=True) as rig:
            before = inspect(rig, listen=0.05, scan=False)
            res = zero(rig, np.degrees(sim.q), "drive")
        with Rig.open(path, lockstep=True) as rig:                   # the calibration loaded
            after = inspect(rig, listen=0.05, scan=False)
        step = math.degrees(2 * math.pi / (CPR * 10))
        both = 2 * step + math.degrees(JOINT_STEP)          # each encoder's quantisation (a 17-bit joint encoder)
        for i, rep in enumerate(before.joints):
            enc = rep.encoders_deg
            assert enc["motor - joint"] == pytest.approx(deflection[i], abs=both)
            assert rep.position_deg == enc["joint encoder 0x60E4:1"]
            check = next(c.detail for c in rep.checks if c.what == "encoders")
            assert "position from joint_encoder (0x60E4:1)" in check
        for j, rep in zip(res.joints, after.joints, strict=True):
            assert "the motor encoder 0x6064 was zeroed at the same pose" in j.how
            assert abs(rep.encoders_deg["motor - joint"]) < 2 * step        # both zeroed at the pose
            assert rep.position_deg == pytest.approx(j.pose_deg, abs=2 * step)
        assert all(tw.joint_origin != 0 and tw.position_origin != 0 for tw in sim.twins)


def test_an_offset_zero_on_the_motor_encoder_leaves_the_joint_encoder_and_says_so(tmp_path):
    path = robot_file(tmp_path, edits=(("position_source: joint_encoder", "position_source: motor_encoder"),
                                       ("position_source: joint_encoder", "position_source: motor_encoder")))
    with true_robot(path, pose_deg=(12.0, -25.0)) as sim:
        deflection = np.degrees(sim.plant.phi[0] - sim.plant.q[0])
        with Rig.open(path, lockstep=True) as rig:
            motor = np.degrees(rig.positions())
            assert motor == pytest.approx(np.degrees(sim.q) + deflection, abs=1e-3)   # the motor's, not the joint's
            res = zero(rig, np.degrees(sim.q), "offset")
        with Rig.open(path, lockstep=True) as rig:                   # the calibration loaded
            assert np.degrees(rig.positions()) == pytest.approx(np.degrees(sim.q), abs=1e-3)
        for j, d in zip(res.joints, deflection, strict=True):
            assert "position from the motor encoder 0x6064; the joint encoder 0x60E4:1 keeps the drive's zero" in j.how
            said = float(re.search(r"motor - joint (-?[0-9.]+) deg here", j.how).group(1))
            assert said == pytest.approx(d, abs=2e-4 + math.degrees(JOINT_STEP))    # both encoders' quantisation
        assert all(tw.joint_origin == tw.position_origin == 0 for tw in sim.twins)


def test_the_reader_pairs_the_motor_encoder_with_its_own_sample_and_waits_for_it():
    """TPDO3 follows every joint's TPDO1 on the wire (a higher COB-ID loses arbitration): a read that
    finds the position without its motor reading waits for it, and never pairs it with the last one."""
    d = _driver("joint_encoder", other=True)
    reader = Reader({}, [d], None, 0.0)
    rec = CycleRecord(1, 0.001)

    def frame(arb, data, t):
        m = _frame(arb, data)
        m.timestamp = t
        d.handle(m, t)
    frame(C.TPDO1 + 1, C.encode_tpdo1(0x0237, 30000, 0), 1.0)
    frame(C.TPDO3 + 1, struct.pack("<i", 30010), 1.0002)
    frame(C.TPDO1 + 1, C.encode_tpdo1(0x0237, 30100, 0), 1.001)       # the next SYNC's, its TPDO3 not yet in
    assert not reader._all_fresh()
    reader.read(rec, wait=False)
    assert rec.fresh[0] and rec.q_raw[0] == d.feedback.position and math.isnan(rec.q_motor[0])
    frame(C.TPDO1 + 1, C.encode_tpdo1(0x0237, 30200, 0), 1.002)
    frame(C.TPDO3 + 1, struct.pack("<i", 30215), 1.0022)
    assert reader._all_fresh()
    reader.read(rec, wait=False)
    assert rec.q_motor[0] == pytest.approx(30215 / COUNTS_PER_RAD / 10, abs=1e-15)
