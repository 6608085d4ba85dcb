"""MIT mode: byte-exact vectors, reply dispatch and unwrap, and the firmware's CAN timeout."""

import dataclasses

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import mit as M
from drivers.mit import MitDriver
from sim_bus.firmware.mit import MitTwin

from drives_helpers import decode_fuzzed, robot
from helpers import examples

AK80_9 = M.Ranges(12.5, 50.0, 18.0, 500.0, 5.0)


# ---------------------------------------------------------------- byte vectors (unchanged)
def test_mit_all_zero_command_ak80_9():
    assert M.pack_command(0, 0, 0, 0, 0, AK80_9).hex(" ") == "7f ff 7f f0 00 00 07 ff"


def test_mit_magic_frames():
    assert M.ENTER.hex() == "fffffffffffffffc"
    assert M.EXIT.hex() == "fffffffffffffffd"
    assert M.ZERO.hex() == "fffffffffffffffe"


@settings(max_examples=examples(300))
@given(*(st.floats(-1e6, 1e6, allow_nan=False) for _ in range(5)))
def test_mit_saturated_commands_never_alias_magic(p, v, kp, kd, t):
    data = M.pack_command(p, v, kp, kd, t, AK80_9)
    assert data not in M.MAGIC
    assert data[:2] != b"\xff\xff"


def test_mit_full_saturation_is_not_magic():
    data = M.pack_command(1e9, 1e9, 1e9, 1e9, 1e9, AK80_9)
    assert data not in M.MAGIC and data.hex() == "fffeffffffffffff"


def test_mit_truncation_like_firmware():
    # u = int((x - min) * 4095 / (max - min)): 1 N m on +-18 -> int(19 * 4095 / 36) = 2161
    assert M.float_to_uint(1.0, -18, 18, 12) == 2161
    assert M.float_to_uint(-100, -18, 18, 12) == 0


def test_mit_reply_roundtrip_6_and_8_bytes():
    d6 = M.pack_reply(3, 1.25, -2.0, 4.0, AK80_9)
    assert len(d6) == 6 and d6[0] == 3
    mid, p, v, t, temp, err = M.unpack_reply(d6, AK80_9)
    assert (mid, temp, err) == (3, None, None)
    assert p == pytest.approx(1.25, abs=25 / 65535) and v == pytest.approx(-2.0, abs=100 / 4095)
    assert t == pytest.approx(4.0, abs=36 / 4095)
    d8 = M.pack_reply(3, 1.25, -2.0, 4.0, AK80_9, temperature=70, error=2)
    assert M.unpack_reply(d8, AK80_9)[4:] == (70, 2)


def _mit_driver(i=0):
    j = robot("mit").joints[i]
    return MitDriver("j", j.driver, 0.001)


def test_mit_unwraps_across_p_max():
    d = _mit_driver()
    r = d.r
    positions = [12.0, 12.4, -12.3, -11.9, 12.45, 11.0]  # wraps up, then down again
    for p in positions:
        d.handle(can.Message(arbitration_id=0, data=M.pack_reply(d.node_id, p, 0, 0, r)), 0.0)
    seen = d.units.motor_angle(d.feedback.position)
    assert seen == pytest.approx(11.0, abs=1e-3)
    d.handle(can.Message(arbitration_id=0, data=M.pack_reply(d.node_id, 12.4, 0, 0, r)), 0.0)
    d.handle(can.Message(arbitration_id=0, data=M.pack_reply(d.node_id, -12.4, 0, 0, r)), 0.0)
    assert d.units.motor_angle(d.feedback.position) == pytest.approx(25.0 - 12.4, abs=1e-3)


def test_mit_dispatch_on_data0_not_arbitration_id():
    d = _mit_driver()
    other = can.Message(arbitration_id=0, data=M.pack_reply(d.node_id + 1, 0, 0, 0, d.r), is_extended_id=False)
    mine = can.Message(arbitration_id=0, data=M.pack_reply(d.node_id, 0, 0, 0, d.r), is_extended_id=False)
    moved = can.Message(arbitration_id=5, data=M.pack_reply(d.node_id, 0, 0, 0, d.r), is_extended_id=False)
    assert not d.owns(other) and d.owns(mine) and not d.owns(moved)


def test_mit_error_byte_is_a_fault():
    d = _mit_driver()
    d.handle(can.Message(arbitration_id=0, data=M.pack_reply(d.node_id, 0, 0, 0, d.r, 50, 2)), 0.0)
    assert d.fault is not None and "over-current" in d.fault.reason


# ---------------------------------------------------------------- the firmware's CAN timeout
def _twin(timeout):
    j = robot("mit").joints[0]
    j = dataclasses.replace(j, driver=dataclasses.replace(j.driver, mit=dataclasses.replace(j.driver.mit,
                                                                                           firmware_timeout=timeout)))
    tw = MitTwin(j, lambda m: None)
    tw.power_on(0.0)
    return tw


def _frame(data):
    return can.Message(arbitration_id=1, data=data, is_extended_id=False)


def test_firmware_timeout_zeroes_the_command_and_keeps_motor_mode():
    tw = _twin(0.05)
    tw.on_frame(_frame(M.ENTER), 0.0)
    cmd = M.pack_command(0, 0, 0, 0, 10.0, tw.r)
    t = 0.0
    for _ in range(10):
        t = round(t + 0.001, 9)
        tw.on_frame(_frame(cmd), t)
        tw.on_period(t, 0.0, 0.0)
    assert tw.torque_motor == pytest.approx(10.0, abs=0.02)
    last = t
    for _ in range(49):                      # magic frames do not feed it (firmware: only commands)
        t = round(t + 0.001, 9)
        tw.on_frame(_frame(M.ZERO), t)
        tw.on_period(t, 0.0, 0.0)
    assert tw.torque_motor != 0.0            # 49 ms: not yet
    while tw.torque_motor != 0.0 and t < 1.0:
        t = round(t + 0.001, 9)
        tw.on_period(t, 0.0, 0.0)
    assert 0.05 < t - last <= 0.051 and tw.timed_out and tw.motor_mode
    tw.on_frame(_frame(cmd), t)              # the next command applies again
    assert tw.torque_motor == pytest.approx(10.0, abs=0.02) and not tw.timed_out


def test_no_firmware_timeout_keeps_the_last_command_forever():
    tw = _twin(0.0)
    tw.on_frame(_frame(M.ENTER), 0.0)
    tw.on_frame(_frame(M.pack_command(0, 0, 0, 0, 10.0, tw.r)), 0.0)
    for k in range(1, 1001):
        tw.on_period(k * 0.001, 0.0, 0.0)
    assert tw.torque_motor == pytest.approx(10.0, abs=0.02)     # the hazard `cdr-rt check` warns about


def test_drive_timeout_reasons():
    t = _mit_driver().drive_timeout()
    assert t.seconds is None and "MIT firmware timeout not configured" in t.warning and "joint j" in t.warning


# ---------------------------------------------------------------- the driver's decoder, fuzzed
@settings(max_examples=examples(300), deadline=None)
@given(st.one_of(st.just(0x000), st.integers(0, 0x7FF)), st.binary(min_size=0, max_size=8))
def test_decoder_never_raises_foreign_errors_or_nonfinite(arb, data):
    decode_fuzzed(_mit_driver(), arb, data)


def test_a_reply_is_decoded_at_its_codes_centre_so_the_mean_error_is_not_half_a_step():
    """The firmware truncates: a value decoded at the bottom of its code reads low by half a step
    on average, which the loop would track as a standing error."""
    step = 2 * AK80_9.p / 65535
    xs = np.linspace(-1.0, 1.0, 2001) + 0.3 * step
    errs = np.array([M.unpack_reply(M.pack_reply(1, x, 0.0, 0.0, AK80_9), AK80_9)[1] - x for x in xs])
    assert np.abs(errs).max() <= 0.5 * step + 1e-12
    assert abs(errs.mean()) < 0.05 * step
    top = M.unpack_reply(M.pack_reply(1, 1e9, 0.0, 0.0, AK80_9), AK80_9)[1]
    assert top == AK80_9.p                      # the top code stays inside the range
