"""The codecs' fast paths against the reference formulas they replaced, value for value.

Each reference below is the code the cyclic path ran before its codec was packed into fewer
operations (copied verbatim). The grids hold the edges: each range's ends and a step past
them, +-inf, NaN (the reference raises on it; so must the codec, with the same exception type),
-0.0, signed zeros of the ranges, every code of each decoded field, and ranges given as ints.
"""

import dataclasses
import math
import struct

import can
import numpy as np
import pytest

from drivers import cia402 as C
from drivers import mit as M
from drivers import odrive as O
from drivers.base import message
from drivers.cia402 import Cia402Driver
from drivers.mit import MitDriver
from drivers.odrive import OdriveDriver

from drives_helpers import robot


# ---------------------------------------------------------------- the references (as they were)
def ref_float_to_uint(x, lo, hi, bits):
    x = min(max(x, lo), hi)
    return int((x - lo) * ((1 << bits) - 1) / (hi - lo))


def ref_uint_to_float(u, lo, hi, bits):
    return u * (hi - lo) / ((1 << bits) - 1) + lo


def ref_code_centre(u, lo, hi, bits):
    return min(ref_uint_to_float(u + 0.5, lo, hi, bits), hi)


def ref_pack_command(p, v, kp, kd, t, r):
    pu = min(ref_float_to_uint(p, -r.p, r.p, 16), 0xFFFE)
    vu = ref_float_to_uint(v, -r.v, r.v, 12)
    kpu = ref_float_to_uint(kp, 0.0, r.kp, 12)
    kdu = ref_float_to_uint(kd, 0.0, r.kd, 12)
    tu = ref_float_to_uint(t, -r.t, r.t, 12)
    return bytes([pu >> 8, pu & 0xFF, vu >> 4, ((vu & 0xF) << 4) | (kpu >> 8), kpu & 0xFF,
                  kdu >> 4, ((kdu & 0xF) << 4) | (tu >> 8), tu & 0xFF])


def ref_unpack_command(data, r):
    d = data
    pu = (d[0] << 8) | d[1]
    vu = (d[2] << 4) | (d[3] >> 4)
    kpu = ((d[3] & 0xF) << 8) | d[4]
    kdu = (d[5] << 4) | (d[6] >> 4)
    tu = ((d[6] & 0xF) << 8) | d[7]
    return (ref_uint_to_float(pu, -r.p, r.p, 16), ref_uint_to_float(vu, -r.v, r.v, 12),
            ref_uint_to_float(kpu, 0, r.kp, 12), ref_uint_to_float(kdu, 0, r.kd, 12),
            ref_uint_to_float(tu, -r.t, r.t, 12))


def ref_pack_reply(motor_id, p, v, t, r, temperature=None, error=None):
    pu = ref_float_to_uint(p, -r.p, r.p, 16)
    vu = ref_float_to_uint(v, -r.v, r.v, 12)
    tu = ref_float_to_uint(t, -r.t, r.t, 12)
    out = bytes([motor_id & 0xFF, pu >> 8, pu & 0xFF, vu >> 4, ((vu & 0xF) << 4) | (tu >> 8), tu & 0xFF])
    if error is not None:
        out += bytes([(temperature if temperature is not None else 40) & 0xFF, error & 0xFF])
    return out


def ref_unpack_reply(data, r):
    d = data
    pu = (d[1] << 8) | d[2]
    vu = (d[3] << 4) | (d[4] >> 4)
    tu = ((d[4] & 0xF) << 8) | d[5]
    temp = d[6] if len(d) == 8 else None
    err = d[7] if len(d) == 8 else None
    return (d[0], ref_code_centre(pu, -r.p, r.p, 16), ref_code_centre(vu, -r.v, r.v, 12),
            ref_code_centre(tu, -r.t, r.t, 12), temp, err)


def outcome(fn, *args):
    """What a call gives: its value, or the type of what it raised."""
    try:
        return fn(*args)
    except Exception as exc:        # the comparison is of the exception's type
        return type(exc)


def same(a, b):
    """Equal to the bit (floats by their repr: -0.0 is not 0.0), tuples element by element."""
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) or isinstance(b, float):
        return type(a) is type(b) and (a == b and math.copysign(1, a) == math.copysign(1, b)
                                       or (math.isnan(a) and math.isnan(b)))
    return type(a) is type(b) and a == b


RANGES = [M.Ranges(12.5, 50.0, 18.0, 500.0, 5.0), M.Ranges(12.5, 50.0, 65.0), M.Ranges(12, 50, 18, 500, 5),
          M.Ranges(4 * math.pi, 30.0, 0.7, 1e-3, 123.456)]


def grid(lo, hi):
    """Values about a field's range [lo, hi]: its ends, a hair and a step either side, zero, the
    specials, and a dense sweep across it (truncation boundaries included)."""
    step = (hi - lo) / 4095
    edges = [lo, hi, math.nextafter(lo, -math.inf), math.nextafter(lo, math.inf), math.nextafter(hi, -math.inf),
             math.nextafter(hi, math.inf), lo - step, hi + step, 0.0, -0.0, 1e-300, -1e-300, 1e300, -1e300,
             math.inf, -math.inf, math.nan, 0, 1, -1]
    sweep = np.linspace(lo - 2 * step, hi + 2 * step, 3001).tolist()
    codes = [lo + k * (hi - lo) / 4095 for k in range(0, 4096, 7)]
    return edges + sweep + codes


# ---------------------------------------------------------------- MIT
@pytest.mark.parametrize("r", RANGES, ids=range(len(RANGES)))
def test_mit_float_to_uint_is_the_firmwares_formula(r):
    for lo, hi, bits in ((-r.p, r.p, 16), (-r.t, r.t, 12), (0.0, r.kp, 12)):
        for x in grid(lo, hi):
            assert same(outcome(M.float_to_uint, x, lo, hi, bits), outcome(ref_float_to_uint, x, lo, hi, bits)), x


@pytest.mark.parametrize("r", RANGES, ids=range(len(RANGES)))
def test_mit_pack_command_field_by_field(r):
    base = (0.0, 0.0, 0.0, 0.0, 0.0)
    for i, (lo, hi) in enumerate(((-r.p, r.p), (-r.v, r.v), (0.0, r.kp), (0.0, r.kd), (-r.t, r.t))):
        for x in grid(lo, hi):
            args = (*base[:i], x, *base[i + 1:], r)
            assert same(outcome(M.pack_command, *args), outcome(ref_pack_command, *args)), (i, x)
    rng = np.random.default_rng(1)
    for _ in range(2000):       # every field at once
        args = (*(rng.uniform(-1.2, 1.2) * m for m in (r.p, r.v, r.kp, r.kd, r.t)), r)
        assert M.pack_command(*args) == ref_pack_command(*args)


@pytest.mark.parametrize("r", RANGES, ids=range(len(RANGES)))
def test_mit_pack_reply_field_by_field(r):
    for i, (lo, hi) in enumerate(((-r.p, r.p), (-r.v, r.v), (-r.t, r.t))):
        for x in grid(lo, hi):
            pvt = [0.5, -0.5, 0.25]
            pvt[i] = x
            for extra in ((), (70, 2), (None, 0), (300, 257)):
                args = (7, *pvt, r, *extra)
                assert same(outcome(M.pack_reply, *args), outcome(ref_pack_reply, *args)), (i, x, extra)


@pytest.mark.parametrize("r", RANGES, ids=range(len(RANGES)))
def test_mit_unpack_reply_every_code(r):
    def check(data):
        assert same(M.unpack_reply(data, r), ref_unpack_reply(data, r)), data.hex()
        assert same(M.unpack_reply(bytearray(data), r), ref_unpack_reply(data, r)), data.hex()
    for pu in range(0x10000):
        check(bytes([3, pu >> 8, pu & 0xFF, 0x80, 0x08, 0x00]))
    for c in range(0x1000):
        check(bytes([3, 0x7F, 0xFF, c >> 4, (c & 0xF) << 4 | 0x8, 0x00, 65, 0]))     # velocity
        check(bytes([3, 0x7F, 0xFF, 0x80, 0x00 | c >> 8, c & 0xFF]))                # torque
    for n in (0, 1, 5, 7, 9):
        with pytest.raises(M.ProtocolError, match=f"6 or 8 bytes, got {n}"):
            M.unpack_reply(bytes(n), r)


@pytest.mark.parametrize("r", RANGES, ids=range(len(RANGES)))
def test_mit_unpack_command_every_code(r):
    for pu in range(0, 0x10000, 3):
        data = bytes([pu >> 8, pu & 0xFF, 0x12, 0x34, 0x56, 0x78, 0x9A, 0xBC])
        assert same(M.unpack_command(data, r), ref_unpack_command(data, r)), data.hex()
    for c in range(0x1000):
        for data in (bytes([0x7F, 0xFF, c >> 4, (c & 0xF) << 4 | c >> 8, c & 0xFF, c >> 4, (c & 0xF) << 4 | c >> 8,
                            c & 0xFF]),):
            assert same(M.unpack_command(data, r), ref_unpack_command(data, r)), data.hex()


def _taus(limit):
    return grid(-limit, limit)


def _frames_equal(a: list[can.Message], b: list[can.Message]) -> bool:
    return len(a) == len(b) and all(
        x.arbitration_id == y.arbitration_id and bytes(x.data) == bytes(y.data) and x.dlc == y.dlc
        and x.is_extended_id == y.is_extended_id and x.is_remote_frame == y.is_remote_frame
        and type(x.data) is type(y.data) is bytearray for x, y in zip(a, b, strict=True))


def _assert_commands(d, reference, taus):
    """d.command(tau) is reference(d, tau) for every tau: the same frames, or the same exception type."""
    for tau in taus:
        want = outcome(reference, d, tau)
        got = outcome(d.command, tau)
        assert got is want if isinstance(want, type) else _frames_equal(got, want), tau


def ref_mit_command(d, tau):
    return [message(d.node_id, ref_pack_command(0.0, 0.0, 0.0, 0.0, d.units.motor_torque(tau), d.r))]


def test_mit_driver_command_is_pack_command_of_the_motor_torque():
    for cfg in _variants("mit"):
        d = MitDriver("j", cfg, 0.001)
        _assert_commands(d, ref_mit_command, _taus(d.r.t * cfg.gear_ratio))


def test_message_is_the_keyword_built_frame():
    """drivers.base.message passes python-can's arguments by position: the same Message as by keyword."""
    for aid, data in ((0x201, b"\x0f\x00\x10\x00"), (0x000, [1, 2]), (0x7FF, b""), (0x2E, bytes(8)), (5, bytearray(3))):
        got = message(aid, data)
        want = can.Message(arbitration_id=aid, data=bytes(data), is_extended_id=False)
        assert got.equals(want, timestamp_delta=None, check_channel=True, check_direction=True)
        assert type(got.data) is bytearray and got.dlc == len(want.data) and got.timestamp == 0.0
        assert (got.is_fd, got.bitrate_switch, got.error_state_indicator, got.is_error_frame) == (False,) * 4


# ---------------------------------------------------------------- CiA 402
def ref_encode_rpdo1(controlword, torque_permille):
    return struct.pack("<Hh", controlword & 0xFFFF, max(-32768, min(32767, int(torque_permille))))


def ref_sw_state(statusword):
    for mask, value, name in C.SW_STATES:
        if statusword & mask == value:
            return name
    return C.states.UNKNOWN


def _variants(protocol):
    """The shipped joints, and each with its direction reversed, a gear and a zero offset."""
    for j in robot(protocol).joints:
        yield j.driver
        yield dataclasses.replace(j.driver, direction=-j.driver.direction, gear_ratio=7.3, zero_offset=0.3)


def test_cia402_sw_state_every_statusword():
    for sw in range(0x10000):
        assert C.sw_state(sw) == ref_sw_state(sw), hex(sw)
    assert C.sw_state(-1) == ref_sw_state(-1) and C.sw_state(1 << 20 | 0x27) == ref_sw_state(1 << 20 | 0x27)


def test_cia402_encode_rpdo1_about_the_int16_ends():
    for cw in (0, 0x0F, 0x1234F, -1):
        for v in [*range(-33000, -32000), *range(-5, 6), *range(32000, 33000), 10**9, -10**9, 1.7, -1.7, 32767.9,
                  -32768.9, True, math.inf, math.nan]:
            assert same(outcome(C.encode_rpdo1, cw, v), outcome(ref_encode_rpdo1, cw, v)), (cw, v)


def ref_cia402_command(d, tau):
    return [message(C.RPDO1 + d.node_id, ref_encode_rpdo1(d.controlword,
                                                          int(round(d.units.motor_torque(tau) / d.rated * 1000.0))))]


def test_cia402_driver_command_is_the_rpdo1_of_the_rounded_per_mille():
    for cfg in _variants("cia402"):
        d = Cia402Driver("j", cfg, 0.001)
        d.controlword = 0x0F
        _assert_commands(d, ref_cia402_command, _taus(40 * d.rated * cfg.gear_ratio))


# ---------------------------------------------------------------- ODrive
def ref_encode_input_torque(torque):
    return struct.pack("<f", torque).ljust(8, b"\0")


def test_odrive_encode_input_torque_about_the_f32_ends():
    f32max = struct.unpack("<f", b"\xff\xff\x7f\x7f")[0]
    for x in [*grid(-f32max, f32max), *grid(-3.0, 3.0), 3.4028235677973366e38, 3.402823669e38, 1e39, -1e39, 1e-46,
              5e-324, 7]:
        assert same(outcome(O.encode_input_torque, x), outcome(ref_encode_input_torque, x)), x


def ref_odrive_command(d, tau):
    return [message(O.arb_id(d.node_id, O.SET_INPUT_TORQUE), ref_encode_input_torque(d.units.motor_torque(tau)))]


def test_odrive_driver_command_is_set_input_torque_of_the_motor_torque():
    for cfg in _variants("odrive"):
        _assert_commands(OdriveDriver("j", cfg, 0.001), ref_odrive_command, _taus(100.0))


# ---------------------------------------------------------------- every driver's feedback, as the formulas say
def test_the_drivers_feedback_is_the_units_formula_of_the_decoded_values():
    rng = np.random.default_rng(2)
    for cfg in _variants("mit"):
        d = MitDriver("j", cfg, 0.001)
        for k, data in enumerate(bytes([cfg.node_id, *rng.integers(0, 256, 5).tolist(), 40, 0]) for _ in range(300)):
            d.reset_unwrap()
            d.handle(can.Message(timestamp=k + 1.0, arbitration_id=d.host_id, data=data, is_extended_id=False), k)
            _, p, v, t, _, _ = ref_unpack_reply(data, d.r)
            fb = d.feedback
            assert (fb.position, fb.velocity, fb.torque, fb.sample_time) == (
                d.units.joint_angle(p), d.units.joint_velocity(v), d.units.joint_torque(t), k + 1.0)
    for cfg in _variants("cia402"):
        d = Cia402Driver("j", cfg, 0.001)
        for k in range(300):
            sw, pos, trq = 0x27, int(rng.integers(-2**31, 2**31)), int(rng.integers(-2**15, 2**15))
            d.handle(can.Message(timestamp=k + 1.0, arbitration_id=C.TPDO1 + d.node_id, is_extended_id=False,
                                 data=struct.pack("<Hih", sw, pos, trq)), k)
            fb = d.feedback
            assert (fb.position, fb.torque, fb.sample_time, d.state) == (
                d.units.joint_angle(pos * d.rad_per_count), d.units.joint_torque(trq / 1000.0 * d.rated), k + 1.0,
                C.states.OPERATION_ENABLED)
    for cfg in _variants("odrive"):
        d = OdriveDriver("j", cfg, 0.001)
        for k in range(300):
            pos, vel = struct.unpack("<ff", struct.pack("<ff", *rng.uniform(-1e3, 1e3, 2)))
            d.handle(can.Message(timestamp=k + 1.0, arbitration_id=O.arb_id(d.node_id, O.GET_ENCODER_ESTIMATES),
                                 is_extended_id=False, data=struct.pack("<ff", pos, vel)), k)
            fb = d.feedback
            assert (fb.position, fb.velocity, fb.sample_time) == (
                d.units.joint_angle(pos * O.TWO_PI), d.units.joint_velocity(vel * O.TWO_PI), k + 1.0)
