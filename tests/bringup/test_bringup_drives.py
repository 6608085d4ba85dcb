"""What the twins do for zeroing, as the protocols say: CiA 402 homing on the current position mastered
by canopen (a master nobody here wrote), the MIT set-zero out of motor mode with its flash stall, the
ODrive's Set_Absolute_Position in the DBC's layout."""

from __future__ import annotations

import math
from pathlib import Path

import can
import cantools
import odrive_can
import pytest
from canopen.sdo.exceptions import SdoAbortedError

from drivers import cia402 as C
from drivers import mit as M
from drivers import odrive as O
from sim_bus.firmware.mit import ZERO_STALL, MitTwin
from sim_bus.firmware.odrive import OdriveTwin

from drives_helpers import cia402_master, robot

COUNTS_PER_RAD = 131072 / (2 * math.pi)


@pytest.fixture
def drive():
    """One simulated CiA 402 drive (node 1, joint at 0.3 rad) and a canopen master on a virtual channel."""
    with cia402_master(0.3) as parts:
        yield parts


def _enable(node, tw):
    for cw, state in ((0x06, "READY TO SWITCH ON"), (0x07, "SWITCHED ON"), (0x0F, "OPERATION ENABLED")):
        node.sdo[0x6040].raw = cw
        assert tw.state == state


@pytest.mark.parametrize("method", [37, 35])
def test_homing_on_the_current_position_as_cia402_says(drive, method):
    host, node, tw = drive
    raw = math.floor(10 * 0.3 * COUNTS_PER_RAD)                  # motor = gear x joint
    assert node.sdo[0x6064].raw == raw                          # read live over SDO (no SYNC in pre-op)
    assert node.sdo[0x6502].raw & (1 << 5 | 1 << 9) == 1 << 5 | 1 << 9      # homing and CST supported
    assert (node.sdo[0x608F][1].raw, node.sdo[0x608F][2].raw) == (131072, 1)
    with pytest.raises(SdoAbortedError) as exc:
        node.sdo[0x6098].raw = 1                                # a method that moves: not this drive's
    assert exc.value.code == 0x06090030
    node.sdo[0x6098].raw = method
    node.sdo[0x607C].raw = 100
    node.sdo[0x6060].raw = C.MODE_HOMING
    assert node.sdo[0x6061].raw == C.MODE_HOMING
    _enable(node, tw)
    sw = node.sdo[0x6041].raw
    assert sw & C.SW_TARGET_REACHED and not sw & (C.SW_HOMING_ATTAINED | C.SW_HOMING_ERROR)   # not started
    assert not tw.torque_enabled                                # enabled in homing mode: no torque, held
    node.sdo[0x6040].raw = 0x0F | C.CW_HOMING_START             # bit 4 rising edge: homing operation start
    sw = node.sdo[0x6041].raw
    assert sw & C.SW_HOMING_ATTAINED and sw & C.SW_TARGET_REACHED and not sw & C.SW_HOMING_ERROR
    assert node.sdo[0x6064].raw == -100                         # zero position = home position + home offset
    host.q = 0.31
    host.advance(0.001)
    assert node.sdo[0x6064].raw == math.floor(10 * 0.31 * COUNTS_PER_RAD) - raw - 100
    node.sdo[0x6040].raw = 0x00
    node.sdo[0x6060].raw = C.MODE_CST
    assert node.sdo[0x6041].raw == 0x0250                       # CST: the homing bits are not shown
    tw.reboot(host.t)                                           # kept in RAM: a reboot loses it
    assert tw.position_origin == 0 and tw.homing == "idle"


def test_homing_without_a_method_is_a_homing_error(drive):
    host, node, tw = drive
    node.sdo[0x6060].raw = C.MODE_HOMING
    _enable(node, tw)
    node.sdo[0x6040].raw = 0x1F
    sw = node.sdo[0x6041].raw
    assert sw & C.SW_HOMING_ERROR and not sw & C.SW_HOMING_ATTAINED and tw.position_origin == 0


def _frame(arb, data):
    return can.Message(arbitration_id=arb, data=bytes(data), is_extended_id=False)


def test_mit_set_zero_is_a_menu_command_and_stalls_the_motor_while_it_writes_flash():
    sent: list = []
    tw = MitTwin(robot("mit").joints[0], sent.append)
    tw.power_on(0.0)
    tw.on_period(0.0, 0.5, 0.0)                                  # the joint at 0.5 rad: motor at 2 rad
    tw.on_frame(_frame(1, M.ENTER), 0.0)
    tw.on_frame(_frame(1, M.ZERO), 0.001)                       # in motor mode: ignored (fsm.c: MENU_MODE only)
    assert tw.zero == 0.0 and tw.busy_until < 0
    tw.on_frame(_frame(1, M.EXIT), 0.002)
    n = len(sent)
    tw.on_frame(_frame(1, M.ZERO), 0.003)
    r = M.Ranges(12.5, 50.0, 65.0)
    assert len(sent) == n + 1 and abs(M.unpack_reply(bytes(sent[-1].data), r)[1] - 2.0) < 1e-3   # the state before
    assert tw.zero == pytest.approx(2.0)
    tw.on_frame(_frame(1, M.EXIT), 0.003 + 0.5 * ZERO_STALL)    # writing flash: no answer
    assert len(sent) == n + 1
    tw.on_frame(_frame(1, M.EXIT), 0.003 + ZERO_STALL + 0.001)
    assert len(sent) == n + 2 and abs(M.unpack_reply(bytes(sent[-1].data), r)[1]) < 1e-3       # 0 here now


def test_odrive_set_absolute_position_in_the_dbc_layout():
    dbc = cantools.database.load_file(Path(odrive_can.__file__).parent / "dbc" / "odrive-cansimple-0.6.10.dbc",
                                      strict=True)
    joint = robot("odrive").joints[0]
    d = O.OdriveDriver(joint.name, joint.driver, 0.001)
    (msg,) = d.set_absolute_position(0.25)
    spec = dbc.get_message_by_frame_id(msg.arbitration_id)
    assert spec.name == "Axis1_Set_Absolute_Position" and spec.length == len(msg.data) == 8
    assert dbc.decode_message(msg.arbitration_id, bytes(msg.data))["Position"] == 0.25
    sent: list = []
    tw = OdriveTwin(joint, sent.append)
    tw.power_on(0.0)
    tw.on_period(0.0, 0.1, 0.0)
    tw.on_frame(msg, 0.0)
    tw.on_period(0.001, 0.1, 0.0)
    est = [m for m in sent if m.arbitration_id == O.arb_id(1, O.GET_ENCODER_ESTIMATES)][-1]
    assert O.decode_f32x2(bytes(est.data), "estimates")[0] == pytest.approx(0.25)
    tw.reboot(0.002)
    assert tw.position_offset == 0.0
