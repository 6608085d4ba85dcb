"""Worst-case bus load (Davis et al. 2007 bit stuffing) of the robot files, and the refusal."""

import dataclasses

import pytest

from drivers.busload import BusLoadError, bus_loads, check_bus_load, frame_bits

from drives_helpers import robot


def test_frame_bits():
    assert frame_bits(8) == 135 and frame_bits(8, worst=False) == 111 and frame_bits(0) == 55


def test_bus_load_of_paper_robots_and_refusal():
    for protocol in ("cia402", "mit", "odrive"):
        (load,) = bus_loads(robot(protocol), 0.001)
        assert 0.2 < load.load < 0.8
    with pytest.raises(BusLoadError) as exc:
        check_bus_load(robot("cia402"), 0.0002)     # 5 kHz does not fit
    assert "%" in str(exc.value) and "frames" in str(exc.value)


def _with_joints(r, n):
    """The robot with n joints of its first joint's kind on its one bus (node ids 1..n)."""
    j = r.joints[0]
    joints = tuple(dataclasses.replace(j, name=f"j{i}", driver=dataclasses.replace(j.driver, node_id=i))
                   for i in range(1, n + 1))
    return dataclasses.replace(r, joints=joints)


def test_odrive_dbc_frame_lengths_cost():
    """Per joint and cycle: Set_Input_Torque (8 bytes, the DBC's length) 135 bits + encoder
    estimates 135 bits worst case; the 4-byte frame it replaces was 95 bits."""
    (two,) = bus_loads(robot("odrive"), 0.001)
    assert two.bits == 2 * (135 + 135) and two.load == pytest.approx(0.54)       # 46 % with 4-byte frames
    (three,) = bus_loads(_with_joints(robot("odrive"), 3), 0.001)
    assert three.load == pytest.approx(0.81)                                      # 69 % with 4-byte frames
    with pytest.raises(BusLoadError):
        check_bus_load(_with_joints(robot("odrive"), 3), 0.001)                    # over the 80 % default
    check_bus_load(_with_joints(robot("odrive"), 3), 0.00125)                      # 800 Hz fits (64.8 %)


def test_cia402_load_counts_one_sync_and_its_counter_byte():
    (load,) = bus_loads(robot("cia402"), 0.001)
    assert load.bits == 2 * (95 + 135) + 55 and load.frames == 5
    r = robot("cia402")
    counted = dataclasses.replace(r, joints=tuple(
        dataclasses.replace(j, driver=dataclasses.replace(j.driver, cia402=dataclasses.replace(
            j.driver.cia402, sync_counter=10))) for j in r.joints))
    (load,) = bus_loads(counted, 0.001)
    assert load.bits == 2 * (95 + 135) + frame_bits(1)
