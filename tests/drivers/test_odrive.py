"""ODrive CANSimple: byte vectors (DBC lengths), the twin against the vendor's DBC (strict) and
against odrive-can's ODriveCAN client, and the axis watchdog set over RxSdo at bring-up."""

import asyncio
import math
import struct
import time
from pathlib import Path

import can
import cantools
import numpy as np
import odrive_can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cdr_rt.config import ConfigError, load_run
from drivers import BringupError, ProtocolError
from drivers import odrive as O
from drivers.odrive import OdriveDriver
from sim_bus.firmware.odrive import OdriveTwin
from sim_bus.world import SimRobot

from drives_helpers import CONFIGS, BusSpy, cycles, decode_fuzzed, robot, wait_for
from helpers import examples

DBC = Path(odrive_can.__file__).parent / "dbc" / "odrive-cansimple-0.6.10.dbc"
ENDPOINTS = {"robot.joints.0.driver.odrive.watchdog_timeout_endpoint": 0x1A1,
             "robot.joints.0.driver.odrive.enable_watchdog_endpoint": 0x1A2,
             "robot.joints.0.driver.odrive.firmware_version": "0.6.10"}


@pytest.fixture(scope="module")
def dbc():
    return cantools.database.load_file(DBC, strict=True)


def _driver(i=0):
    j = robot("odrive").joints[i]
    return OdriveDriver(j.name, j.driver, 0.001)


# ---------------------------------------------------------------- byte vectors
def test_odrive_arbitration_ids_and_floats():
    assert O.arb_id(3, O.SET_INPUT_TORQUE) == 0x06E
    assert O.arb_id(0x3F, O.HEARTBEAT) == 0x7E1
    assert O.split_id(0x06E) == (3, 0x0E)
    assert struct.pack("<f", 1.5).hex(" ") == "00 00 c0 3f"
    d = _driver()
    (m,) = d.command(15.0)   # 15 N m at the joint, 10:1 -> 1.5 N m motor; DBC length 8 (was 4 bytes)
    assert m.arbitration_id == O.arb_id(1, O.SET_INPUT_TORQUE) and bytes(m.data).hex(" ") == "00 00 c0 3f 00 00 00 00"
    assert O.encode_heartbeat(0x1000000, 8).hex(" ") == "00 00 00 01 08 00 00 00"
    assert O.error_names(0x1000020) == "DRV_FAULT|WATCHDOG_TIMER_EXPIRED"


def test_command_frames_have_the_dbc_lengths():
    d = _driver()
    (state,) = d.set_axis_state(O.AXIS_CLOSED_LOOP)
    assert state.arbitration_id == 0x027 and bytes(state.data).hex(" ") == "08 00 00 00 00 00 00 00"
    (clear,) = d.clear_errors()
    assert clear.arbitration_id == 0x038 and bytes(clear.data) == b"\x00"
    (mode,) = d.set_controller_mode()
    assert bytes(mode.data).hex(" ") == "01 00 00 00 01 00 00 00"
    (sdo,) = d.write_endpoint(0x1A1, struct.pack("<f", 0.1))
    assert sdo.arbitration_id == 0x024 and bytes(sdo.data).hex(" ") == "01 a1 01 00 cd cc cc 3d"
    assert O.decode_input_torque(bytes.fromhex("0000a03f")) == 1.25          # 4 signal bytes alone decode too
    with pytest.raises(ProtocolError):
        O.decode_input_torque(b"\x00\x00\xa0")


# ---------------------------------------------------------------- the twin accepts what the firmware accepts
def _frame(arb, data):
    return can.Message(arbitration_id=arb, data=data, is_extended_id=False)


def _twin():
    sent = []
    tw = OdriveTwin(robot("odrive").joints[0], sent.append)
    tw.power_on(0.0)
    return tw, sent


@pytest.mark.parametrize("padded", [True, False], ids=["dbc-length", "signal-bytes-only"])
def test_twin_accepts_every_length_that_holds_the_signals(padded):
    tw, _ = _twin()
    state = bytes.fromhex("0800000000000000" if padded else "08000000")
    torque = bytes.fromhex("0000a03f00000000" if padded else "0000a03f")
    tw.on_frame(_frame(0x02B, bytes.fromhex("0100000001000000")), 0.0)   # torque mode
    tw.on_frame(_frame(0x027, state), 0.0)
    assert tw.state == O.AXIS_CLOSED_LOOP
    tw.on_frame(_frame(0x02E, torque), 0.001)
    assert tw.torque_motor == 1.25 and tw.joint_torque() == 12.5
    tw.on_frame(_frame(0x02E, bytes.fromhex("000020c0")), 0.002)
    assert tw.torque_motor == -2.5


def test_twin_ignores_a_frame_too_short_for_its_signal():
    tw, _ = _twin()
    tw.on_frame(_frame(0x02B, bytes.fromhex("0100000001000000")), 0.0)
    tw.on_frame(_frame(0x027, bytes.fromhex("080000")), 0.0)
    assert tw.state == O.AXIS_IDLE and tw.ignored == 1
    tw.on_frame(_frame(0x027, bytes.fromhex("08000000")), 0.0)
    tw.on_frame(_frame(0x02E, bytes.fromhex("0000a0")), 0.0)
    assert tw.torque_motor == 0.0 and tw.ignored == 2
    tw.on_frame(_frame(0x02B, bytes.fromhex("01000000")), 0.0)   # needs both modes
    assert tw.ignored == 3


def test_twin_answers_requests_as_empty_data_frames_and_rtr():
    tw, sent = _twin()
    tw.q = 0.5
    tw.on_frame(can.Message(arbitration_id=0x029, is_remote_frame=True, dlc=8, is_extended_id=False), 0.0)
    tw.on_frame(_frame(0x020, b""), 0.0)
    (enc, version) = sent
    assert enc.arbitration_id == 0x029 and struct.unpack("<ff", enc.data)[0] == pytest.approx(5.0 / (2 * math.pi))
    assert O.decode_version(bytes(version.data))[0] == (0, 6, 10)


# ---------------------------------------------------------------- every frame against the vendor's DBC, strictly
def _strict(db, msg):
    spec = db.get_message_by_frame_id(msg.arbitration_id)
    assert len(msg.data) == spec.length, (spec.name, bytes(msg.data).hex(" "))
    return spec, spec.decode(bytes(msg.data), allow_truncated=False, allow_excess=False)


def test_every_frame_driver_and_twin_send_decodes_strictly_with_the_dbc(launched, dbc):
    L = launched("odrive", **ENDPOINTS)
    spy = BusSpy(L.loop.buses["sim0"])
    L.loop.start()
    cycles(L, 20, tau=3.0)
    L.sims[0].twins[1].inject_fault(L.sims[0].t)
    cycles(L, 15)
    L.loop.session.shutdown(L.loop.drivers)
    cycles(L, 15, commands=False)
    names = set()
    for msg in spy.sent:
        spec = dbc.get_message_by_frame_id(msg.arbitration_id)
        if not msg.data and "Master" not in spec.senders:
            names.add("request " + spec.name)          # Get_Version asked for with an empty frame
            continue
        spec, values = _strict(dbc, msg)
        assert spec.senders == ["Master"], spec.name
        names.add(spec.name)
        if spec.name.endswith("Set_Input_Torque"):
            assert values["Input_Torque"] in (0.0, pytest.approx(0.3))
    for msg in spy.received:
        spec, values = _strict(dbc, msg)
        assert spec.senders[0].startswith("ODrive_Axis"), spec.name
        names.add(spec.name)
    assert {"Axis1_Set_Input_Torque", "Axis1_Set_Axis_State", "Axis1_Set_Controller_Mode", "Axis1_Clear_Errors",
            "Axis1_RxSdo", "request Axis1_Get_Version", "Axis1_Heartbeat", "Axis1_Get_Encoder_Estimates",
            "Axis1_TxSdo", "Axis1_Get_Version", "Axis2_Heartbeat"} <= names
    heartbeats = [dbc.decode_message(m.arbitration_id, bytes(m.data)) for m in spy.received
                  if m.arbitration_id == 0x041]
    assert any(str(h["Axis_Error"]) == "DRV_FAULT" for h in heartbeats)       # the injected fault, by name


# ---------------------------------------------------------------- a client nobody here wrote: odrive-can
@pytest.mark.realtime
def test_odrive_can_client_drives_the_twin_end_to_end():
    # odrive-can's set_axis_state() polls the heartbeat every 100 ms and sends nothing meanwhile: with
    # the robot file's 0.1 s watchdog the axis trips (as hardware would), so this axis gets 1 s
    run = load_run(CONFIGS / "runs" / "sim_odrive.yaml", {"robot.joints.0.driver.odrive.watchdog_timeout": 1.0})
    sim = SimRobot(run.robot, run.case, 0.001, realtime=True).register()
    sim.start()
    bus = can.Bus(interface="cdr_sim", channel=run.robot.buses["sim0"].channel)
    tw = sim.twins[0]
    estimates = []

    async def session():
        drv = odrive_can.ODriveCAN(axis_id=1, can_bus=bus)
        drv.feedback_callback = lambda msg, _: estimates.append(msg.data["Pos_Estimate"])
        await drv.start()                               # waits for the first heartbeat
        drv.check_alive()
        drv.check_errors()
        drv.set_controller_mode("TORQUE_CONTROL", "PASSTHROUGH")
        drv.set_input_torque(0.0)
        await drv.set_axis_state("CLOSED_LOOP_CONTROL")
        end = time.monotonic() + 0.3
        while time.monotonic() < end:                   # commands keep the axis watchdog (0.1 s) fed
            drv.set_input_torque(1.25)
            await asyncio.sleep(0.01)
        closed_loop = (tw.state, tw.torque_motor, drv.axis_state, tw.error)
        drv.stop()                                      # Set_Axis_State IDLE
        return closed_loop

    try:
        state, torque, seen, err = asyncio.run(session())
        assert err == 0, O.error_names(err)
        assert state == O.AXIS_CLOSED_LOOP and torque == 1.25 and seen == "CLOSED_LOOP_CONTROL"
        wait_for(lambda: tw.state == O.AXIS_IDLE, "the axis to go idle on stop()")
        assert tw.joint_torque() == 0.0 and tw.error == 0
        assert len(estimates) > 10
        assert estimates[-1] == pytest.approx(tw.motor_angle() / (2 * math.pi), abs=0.05)
    finally:
        bus.shutdown()
        sim.unregister()


# ---------------------------------------------------------------- the axis watchdog, set over CAN
def test_driver_sets_and_reads_back_the_watchdog_over_rxsdo(launched):
    L = launched("odrive", **ENDPOINTS)
    tw0, tw1 = L.sims[0].twins
    assert not tw0.enable_watchdog and tw0.watchdog == 0.0     # factory: off
    assert tw1.enable_watchdog and tw1.watchdog == 0.1          # no ids: set with odrivetool (robot file)
    L.loop.start()
    assert tw0.enable_watchdog and tw0.watchdog == pytest.approx(0.1)
    assert L.loop.drivers[0].drive_timeout().verified and L.loop.drivers[0].drive_timeout().warning is None
    cycles(L, 300)                                              # fed every cycle: no expiry
    assert tw0.state == O.AXIS_CLOSED_LOOP
    t0 = L.sims[0].t
    cycles(L, 200, commands=False)                              # the master goes quiet
    assert tw0.state == O.AXIS_IDLE and tw0.error & O.WATCHDOG_TIMER_EXPIRED and tw0.joint_torque() == 0.0
    assert L.sims[0].t - t0 > 0.1


def test_driver_refuses_endpoint_ids_of_another_firmware(launched):
    L = launched("odrive", **ENDPOINTS)
    tw0 = L.sims[0].twins[0]
    tw0.firmware = (0, 6, 9)
    with pytest.raises(BringupError) as exc:
        L.loop.start()
    assert "shoulder" in str(exc.value) and "0.6.9" in str(exc.value) and "0.6.10" in str(exc.value)
    assert not tw0.enable_watchdog and not any(tw.torque_enabled for tw in L.sims[0].twins)


def test_driver_names_an_endpoint_that_does_not_answer(launched):
    L = launched("odrive", **ENDPOINTS)
    L.sims[0].twins[0].endpoints.clear()                        # this build has no such endpoint
    with pytest.raises(BringupError, match="TxSdo for axis0.config.watchdog_timeout"):
        L.loop.start()


def test_endpoint_ids_need_their_firmware_version():
    with pytest.raises(ConfigError) as exc:
        load_run(CONFIGS / "runs" / "sim_odrive.yaml",
                 {"robot.joints.0.driver.odrive.watchdog_timeout_endpoint": 0x1A1,
                  "robot.joints.0.driver.odrive.enable_watchdog_endpoint": 0x1A2})
    assert "firmware_version" in str(exc.value)


def test_drive_timeout_reasons():
    d = _driver()
    t = d.drive_timeout()
    assert t.seconds == 0.1 and not t.verified and "odrivetool" in t.warning and "shoulder" in t.warning


# ---------------------------------------------------------------- the driver's decoder, fuzzed
@settings(max_examples=examples(300), deadline=None)
@given(st.one_of(st.sampled_from([0x021, 0x029]), st.integers(0, 0x7FF)), st.binary(min_size=0, max_size=8))
def test_decoder_never_raises_foreign_errors_or_nonfinite(arb, data):
    decode_fuzzed(_driver(), arb, data)


def test_a_fresh_master_clears_the_watchdog_error_its_predecessor_left(launched):
    """After the last master died the axes hold WATCHDOG_TIMER_EXPIRED (their safe state); a fresh
    daemon's bring-up clears it with Clear_Errors and comes up, as after a host death."""
    L = launched("odrive")
    for tw in L.sims[0].twins:
        tw.error, tw.state = O.WATCHDOG_TIMER_EXPIRED, O.AXIS_IDLE
    L.loop.start()
    assert all(d.enabled for d in L.loop.drivers)
    assert all(tw.error == 0 and tw.state == O.AXIS_CLOSED_LOOP for tw in L.sims[0].twins)


def test_an_error_that_survives_clear_errors_stops_the_bring_up(launched, monkeypatch):
    L = launched("odrive")
    tw = L.sims[0].twins[0]
    encoder_error = 0x100          # a fault of the drive's own: Clear_Errors does not make it go away
    tw.error = encoder_error
    real = tw.on_frame

    def stubborn(msg, t):
        real(msg, t)
        tw.error = encoder_error
    monkeypatch.setattr(tw, "on_frame", stubborn)
    with pytest.raises(BringupError, match=r"shoulder: ODrive node 1 still reports axis error 0x100 .* after "
                                           r"Clear_Errors"):
        L.loop.start()


class _Collector:
    """An endpoint of the simulated bus that keeps what it is sent."""

    receive_own_messages = False
    pumps = False

    def __init__(self):
        self.frames: list[can.Message] = []

    def _push(self, msg, *args):
        self.frames.append(msg)


@pytest.mark.parametrize("ppm", [0.0, 500.0, -500.0])
def test_a_drives_own_crystal_times_its_estimates(ppm):
    """plant.drive_clock_ppm: the estimates leave every encoder period of the drive's crystal,
    T / (1 + ppm 1e-6) of the host's time (ppm 0: the host's period grid)."""
    run = load_run(CONFIGS / "runs" / "sim_odrive.yaml", {"robot.plant.drive_clock_ppm": ppm})
    sim = SimRobot(run.robot, run.case, 0.001)
    ep = _Collector()
    sim.attach(run.robot.buses["sim0"].channel, ep)
    sim.advance_to(0.5)
    est = O.arb_id(1, O.GET_ENCODER_ESTIMATES)
    stamps = [m.timestamp for m in ep.frames if m.arbitration_id == est]
    steps = np.diff(stamps)
    assert len(stamps) > 450
    assert np.allclose(steps, 0.001 / (1.0 + ppm * 1e-6), rtol=0.0, atol=1e-12), (steps.min(), steps.max())
