"""CiA 402: byte-exact vectors, the state-machine table, and the simulated drive against canopen
as the master (PDO configuration through its pdo API, transmission types, NMT reset, SYNC
counter, heartbeat consumer, RPDO deadline), and the driver's bring-up of those options."""

import dataclasses

import canopen
import pytest
from canopen.sdo.exceptions import SdoAbortedError
from hypothesis import given, settings
from hypothesis import strategies as st

from cdr_rt.config import load_run
from cdr_rt.schema import ConfigError
from drivers import BringupError, ProtocolError, host_heartbeats, make_driver
from drivers import cia402 as C
from drivers import cia402_states as S
from drivers.bus_io import BusIO
from drivers.cia402 import Cia402Driver, SyncProducer
from drivers.watchdogs import sync_producer
from sim_bus.firmware.cia402 import STATUS, object_dictionary

from drives_helpers import BusSpy, TwinHost, cycles, decode_fuzzed, robot
from helpers import CONFIGS, examples


# ---------------------------------------------------------------- byte vectors (unchanged)
@pytest.mark.parametrize("mask,value,name", C.SW_STATES, ids=[s[2] for s in C.SW_STATES])
def test_every_statusword_state(mask, value, name):
    assert C.sw_state(value) == name
    assert C.sw_state(value | 0x0200 | 0x0010 * (name != "SWITCH ON DISABLED")) == name  # remote, voltage bits
    assert C.sw_state(STATUS[name]) == name      # the twin's statusword, with vendor bits set


def test_statusword_unknown():
    assert C.sw_state(0x0001) == "UNKNOWN"


def test_cia402_pdo_bytes():
    assert C.encode_rpdo1(0x0F, 500).hex(" ") == "0f 00 f4 01"
    assert C.encode_rpdo1(0x0F, -1).hex(" ") == "0f 00 ff ff"
    assert C.encode_tpdo1(0x0237, -2, 1000).hex(" ") == "37 02 fe ff ff ff e8 03"
    assert C.decode_tpdo1(bytes.fromhex("3702feffffffe803")) == (0x0237, -2, 1000)
    with pytest.raises(ProtocolError):
        C.decode_tpdo1(b"\x37\x02")


def test_cia402_sdo_and_nmt_bytes():
    m = C.sdo_download(1, 0x6060, 0, 10, 1)
    assert m.arbitration_id == 0x601 and bytes(m.data).hex(" ") == "2f 60 60 00 0a 00 00 00"
    m = C.sdo_download(5, 0x1600, 1, 0x60400010, 4)
    assert m.arbitration_id == 0x605 and bytes(m.data).hex(" ") == "23 00 16 01 10 00 40 60"
    m = C.sdo_upload(2, 0x1018, 1)
    assert m.arbitration_id == 0x602 and bytes(m.data).hex(" ") == "40 18 10 01 00 00 00 00"
    assert C.decode_sdo_response(bytes.fromhex("4b76600000100000")) == ("upload", 0x6076, 0, 0x1000)
    assert C.decode_sdo_response(bytes.fromhex("8060600000000206"))[0] == "abort"
    n = C.nmt_message(C.NMT_START, 3)
    assert n.arbitration_id == 0 and bytes(n.data) == b"\x01\x03"
    assert C.sync_message().arbitration_id == 0x080 and len(C.sync_message().data) == 0


def test_cia402_emcy_reasons():
    assert "RPDO timeout" in C.emcy_reason(0x8250)
    assert "heartbeat" in C.emcy_reason(0x8130)
    assert "temperature" in C.emcy_reason(0x4321)


def test_master_heartbeat_and_sync_counter_bytes():
    hb = C.master_heartbeat(0x7F)
    assert hb.arbitration_id == 0x77F and bytes(hb.data) == b"\x05"
    producer = SyncProducer(3)
    assert [bytes(producer.frame().data) for _ in range(7)] == [b"\x01", b"\x02", b"\x03", b"\x01", b"\x02",
                                                                 b"\x03", b"\x01"]
    assert bytes(SyncProducer(0).frame().data) == b""
    with pytest.raises(ValueError):
        SyncProducer(1)


# ---------------------------------------------------------------- the state machine as a table
def test_driver_and_drive_read_the_same_transition_table():
    """Every transition the driver can command (command_to) is the one the drive takes (next_state)."""
    for (src, cmd), (dst, number) in S.TRANSITIONS.items():
        if cmd not in S.COMMAND_WORDS:
            continue                           # automatic transitions (1, 14)
        word = S.command_to(src, dst)
        previous = 0x00 if cmd == S.FAULT_RESET else word
        assert S.next_state(src, S.decode_command(word, previous)) == dst, (src, cmd, number)
    with pytest.raises(ValueError):
        S.command_to(S.SWITCH_ON_DISABLED, S.OPERATION_ENABLED)     # no single step


def test_state_machine_vectors():
    # the bring-up path, the safe state, fault reset only on a rising edge of bit 7
    path = [(S.SWITCH_ON_DISABLED, 0x06, S.READY), (S.READY, 0x07, S.SWITCHED_ON),
            (S.SWITCHED_ON, 0x0F, S.OPERATION_ENABLED), (S.OPERATION_ENABLED, 0x02, S.QUICK_STOP_ACTIVE),
            (S.QUICK_STOP_ACTIVE, 0x00, S.SWITCH_ON_DISABLED), (S.OPERATION_ENABLED, 0x07, S.SWITCHED_ON),
            (S.OPERATION_ENABLED, 0x06, S.READY), (S.READY, 0x0F, S.OPERATION_ENABLED),
            (S.FAULT, 0x06, S.FAULT), (S.QUICK_STOP_ACTIVE, 0x0F, S.OPERATION_ENABLED),
            (S.SWITCHED_ON, 0x0B, S.SWITCH_ON_DISABLED)]
    for src, cw, dst in path:
        assert S.next_state(src, S.decode_command(cw)) == dst, (src, hex(cw))
    assert S.next_state(S.FAULT, S.decode_command(0x80, 0x00)) == S.SWITCH_ON_DISABLED
    assert S.next_state(S.FAULT, S.decode_command(0x80, 0x80)) == S.FAULT        # held, not a new edge


# ---------------------------------------------------------------- the driver's decoder, fuzzed
@settings(max_examples=examples(300), deadline=None)
@given(st.one_of(st.sampled_from([0x181, 0x281, 0x081, 0x701, 0x581]), st.integers(0, 0x7FF)),
       st.binary(min_size=0, max_size=8))
def test_decoder_never_raises_foreign_errors_or_nonfinite(arb, data):
    j = robot("cia402").joints[0]
    decode_fuzzed(Cia402Driver(j.name, j.driver, 0.001), arb, data, velocity_reported=j.driver.cia402.velocity_mapped)


# ---------------------------------------------------------------- the twin, mastered by canopen
@pytest.fixture
def drive():
    """One simulated CiA 402 drive (node 1) and a canopen master on the same virtual channel."""
    host = TwinHost([robot("cia402").joints[0]])
    net = canopen.Network()
    net.NOTIFIER_CYCLE = 0.02                          # its reader thread stops within this at disconnect
    net.connect(interface="virtual", channel=host.channel)
    node = canopen.RemoteNode(1, object_dictionary(1, 10000))
    net.add_node(node)
    try:
        yield host, net, node, host.twins[0]
    finally:
        net.disconnect()
        host.close()


def _barrier(host, node):
    """Everything the drive sent so far has reached canopen (an SDO answer comes after it)."""
    host.settle()
    assert node.sdo[0x1000].raw == 0x00020192


def _emcy_codes(host, node):
    _barrier(host, node)
    return [e.code for e in node.emcy.log]


def _tpdo_count(host, since=-1.0):
    return len(host.sent_ids(0x181, since))


@pytest.mark.parametrize("n,syncs", [(1, 42), (2, 42), (3, 42), (240, 480)])
def test_tpdo_every_nth_sync_configured_through_canopen_pdo_api(drive, n, syncs):
    host, net, node, tw = drive
    node.tpdo.read()                                   # the mapping, read over SDO
    tp = node.tpdo[1]
    assert [v.name for v in tp.map] == ["Statusword", "Position actual value", "Torque actual value"]
    tp.trans_type = n
    tp.save()
    assert tw.od[(0x1800, 2)][0] == n
    node.nmt.state = "OPERATIONAL"
    received = []
    tp.add_callback(lambda m: received.append(m["Position actual value"].raw))
    first = None
    for k in range(1, syncs + 1):
        net.sync.transmit()
        host.settle()
        if first is None and _tpdo_count(host):
            first = k
    _barrier(host, node)
    assert tw.syncs == syncs
    assert first == n                                  # the n-th SYNC is the first to carry it
    assert _tpdo_count(host) == syncs // n == len(received)


def test_tpdo_sync_start_value_with_the_sync_counter(drive):
    host, net, node, tw = drive
    node.sdo[0x1019].raw = 10                          # SYNC counter 1..10
    node.tpdo.read()
    tp = node.tpdo[1]
    tp.trans_type = 3
    tp.sync_start_value = 2
    tp.save()
    assert tw.od[(0x1800, 6)][0] == 2
    node.nmt.state = "OPERATIONAL"
    at = []
    for k in range(20):
        before = _tpdo_count(host)
        net.sync.transmit(k % 10 + 1)
        host.settle()
        if _tpdo_count(host) > before:
            at.append(tw.sync_counter)
    assert at == [2, 5, 8, 1, 4, 7, 10]                # from the start value on, every 3rd SYNC
    # a SYNC without its counter byte is not processed, and says so (CiA 301: EMCY 0x8240)
    n0 = tw.syncs
    net.sync.transmit()
    host.settle()
    assert tw.syncs == n0
    assert _emcy_codes(host, node)[-1] == 0x8240


def test_tpdo_type_0_sends_after_a_change_only(drive):
    host, net, node, tw = drive
    node.tpdo.read()
    node.tpdo[1].trans_type = 0
    node.tpdo[1].save()
    node.nmt.state = "OPERATIONAL"
    for _ in range(5):
        net.sync.transmit()
    host.settle()
    assert _tpdo_count(host) == 1                      # nothing changed after the first
    host.q = 0.1
    host.advance(0.001)                                # the joint moved: the next SYNC carries it
    for _ in range(3):
        net.sync.transmit()
    host.settle()
    assert _tpdo_count(host) == 2


@pytest.mark.parametrize("kind", [254, 255])
def test_event_driven_tpdo_with_inhibit_time_and_event_timer(drive, kind):
    host, net, node, tw = drive
    node.tpdo.read()
    tp = node.tpdo[1]
    tp.trans_type = kind
    tp.inhibit_time = 50                               # 5 ms, in 100 us units
    tp.event_timer = 20                                # ms
    tp.save()
    assert (tw.od[(0x1800, 3)][0], tw.od[(0x1800, 5)][0]) == (50, 20)
    node.nmt.state = "OPERATIONAL"
    received = []
    tp.add_callback(lambda m: received.append(m))
    host.advance(0.1)                                  # at rest: only the event timer sends
    times = [t for t, m in host.sent if m.arbitration_id == 0x181]
    assert times[0] == pytest.approx(0.001)
    assert [round(b - a, 6) for a, b in zip(times, times[1:])] == [0.02] * 4
    host.motion = lambda t: t                          # moving: every change, but the inhibit time holds it back
    t0 = host.t
    host.advance(0.03)
    moving = [t for t, m in host.sent if m.arbitration_id == 0x181 and t > t0]
    assert len(moving) >= 5 and all(round(b - a, 6) == 0.005 for a, b in zip(moving, moving[1:]))
    _barrier(host, node)
    assert len(received) == len(times) + len(moving)
    assert received[-1]["Position actual value"].raw > 0


def test_rpdo_types_synchronous_and_event_driven(drive):
    host, net, node, tw = drive
    node.sdo[0x6060].raw = 10
    node.rpdo.read()
    rp = node.rpdo[1]
    node.nmt.state = "OPERATIONAL"
    rp["Controlword"].raw = 0x06
    rp.transmit()
    host.settle()
    assert tw.state == S.SWITCH_ON_DISABLED            # type 1: latched until the SYNC
    net.sync.transmit()
    host.settle()
    assert tw.state == S.READY
    node.nmt.state = "PRE-OPERATIONAL"
    rp.trans_type = 255
    rp.save()
    node.nmt.state = "OPERATIONAL"
    rp["Controlword"].raw = 0x07
    rp.transmit()
    host.settle()
    assert tw.state == S.SWITCHED_ON                   # type 255: applied on arrival


def test_nmt_reset_communication_restores_the_communication_area(drive):
    host, net, node, tw = drive
    node.sdo[0x1017].raw = 50
    node.sdo[0x6060].raw = 10                          # device profile area: kept
    node.tpdo.read()
    node.tpdo[1].trans_type = 2
    node.tpdo[1].save()
    assert (node.sdo[0x1017].raw, node.sdo[0x1800][2].raw) == (50, 2)
    node.nmt.state = "RESET COMMUNICATION"
    host.settle()
    assert host.sent_ids(0x701)[-1].data == bytearray([0])       # boot-up
    assert node.sdo[0x1017].raw == 100 and node.sdo[0x1800][2].raw == 1
    assert node.sdo[0x6060].raw == 10
    t0 = host.t
    host.advance(0.25)
    beats = [t for t, m in host.sent if m.arbitration_id == 0x701 and t > t0]
    assert [round(b - a, 6) for a, b in zip(beats, beats[1:])] == [0.1]     # 100 ms again
    node.nmt.state = "RESET"                           # reset node: everything back to power-on
    host.settle()
    assert node.sdo[0x6060].raw == 0


@pytest.mark.parametrize("write,code", [
    (lambda n: setattr(n.sdo[0x1A00][1], "raw", 0x60640020), 0x06010000),    # mapping of a valid PDO
    (lambda n: setattr(n.sdo[0x1800][1], "raw", 0x185), 0x06090030),          # COB-ID of a valid PDO
    (lambda n: setattr(n.sdo[0x1800][2], "raw", 250), 0x06090030),            # reserved transmission type
    (lambda n: setattr(n.sdo[0x1800][3], "raw", 10), 0x06090030),             # inhibit time of a valid PDO
    (lambda n: setattr(n.sdo[0x1019], "raw", 1), 0x06090030),                 # counter overflow 1
    (lambda n: setattr(n.sdo[0x1016][2], "raw", (0x7F << 16) | 10), 0x06040043),  # a second entry, same producer
], ids=["mapping-valid", "cob-id-valid", "type-250", "inhibit-valid", "overflow-1", "consumer-twice"])
def test_sdo_writes_follow_the_cia301_rules(drive, write, code):
    host, net, node, tw = drive
    node.sdo[0x1016][1].raw = (0x7F << 16) | 50
    before = {k: v[0] for k, v in tw.od.items()}
    with pytest.raises(SdoAbortedError) as exc:
        write(node)
    assert exc.value.code == code
    assert {k: v[0] for k, v in tw.od.items()} == before          # a refused write changes nothing


def test_pdo_mapping_rules(drive):
    host, net, node, tw = drive
    node.sdo[0x1800][1].raw = 0x80000181               # invalid: may be remapped
    with pytest.raises(SdoAbortedError) as exc:
        node.sdo[0x1A00][1].raw = 0x60640020
    assert exc.value.code == 0x06010000                # sub 0 to 0 first
    node.sdo[0x1A00][0].raw = 0
    with pytest.raises(SdoAbortedError) as exc:
        node.sdo[0x1A00][1].raw = 0x60640010           # position actual is 32 bits, not 16
    assert exc.value.code == 0x06040041
    node.sdo[0x1A00][1].raw = 0x60640020
    node.sdo[0x1A00][0].raw = 1
    node.sdo[0x1400][1].raw = 0x80000201
    node.sdo[0x1600][0].raw = 0
    with pytest.raises(SdoAbortedError) as exc:
        node.sdo[0x1600][1].raw = 0x60410010           # the statusword is read-only: not in an RPDO
    assert exc.value.code == 0x06040041
    node.sdo[0x1800][1].raw = 0x181
    node.nmt.state = "OPERATIONAL"
    net.sync.transmit()
    host.settle()
    assert len(host.sent_ids(0x181)[-1].data) == 4     # the new mapping: position actual alone


def _enable_over_sdo(node, net, host):
    node.sdo[0x6060].raw = 10
    node.nmt.state = "OPERATIONAL"
    for cw in (0x06, 0x07, 0x0F):
        node.sdo[0x6040].raw = cw
    host.settle()


def test_heartbeat_consumer_faults_the_drive_when_the_master_goes_quiet(drive):
    host, net, node, tw = drive
    node.sdo[0x1016][1].raw = (0x7F << 16) | 50        # consumer: master node 127, 50 ms
    _enable_over_sdo(node, net, host)
    assert tw.state == S.OPERATION_ENABLED
    host.advance(0.2)                                  # no heartbeat yet: not monitored
    assert tw.state == S.OPERATION_ENABLED
    for _ in range(10):
        net.send_message(0x77F, [0x05])
        host.advance(0.02)
    assert tw.state == S.OPERATION_ENABLED
    net.send_message(0x77F, [0x05])
    host.settle()
    last = host.t
    while tw.state == S.OPERATION_ENABLED and host.t < last + 1.0:
        host.advance(0.001)
    assert tw.state == S.FAULT and tw.joint_torque() == 0.0
    assert 0.05 < host.t - last <= 0.051
    assert _emcy_codes(host, node)[-1] == 0x8130
    assert host.sent_ids(0x701)[-1].data == bytearray([0x7F])   # 0x1029:1 = 0: to PRE-OPERATIONAL


def test_rpdo_deadline_faults_the_drive_when_rpdos_stop(drive):
    host, net, node, tw = drive
    node.rpdo.read()
    rp = node.rpdo[1]
    rp.event_timer = 20
    rp.save()
    assert tw.od[(0x1400, 5)][0] == 20
    _enable_over_sdo(node, net, host)
    rp["Controlword"].raw = 0x0F
    rp["Target torque"].raw = 100
    for _ in range(10):                                # SYNC keeps coming; RPDOs stop after these
        rp.transmit()
        net.sync.transmit()
        host.advance(0.001)
    assert tw.state == S.OPERATION_ENABLED and tw.joint_torque() == pytest.approx(10.0)   # 10 % of 10 N m x 10
    last = host.t - 0.001
    while tw.state == S.OPERATION_ENABLED and host.t < last + 1.0:
        net.sync.transmit()
        host.advance(0.001)
    assert tw.state == S.FAULT and tw.joint_torque() == 0.0
    assert 0.02 < host.t - last <= 0.021
    assert _emcy_codes(host, node)[-1] == 0x8250


@pytest.mark.parametrize("reaction,state", [(2, S.SWITCH_ON_DISABLED), (3, S.QUICK_STOP_ACTIVE)])
def test_comm_error_reaction_0x6007(drive, reaction, state):
    host, net, node, tw = drive
    node.sdo[0x6007].raw = reaction
    node.rpdo.read()
    node.rpdo[1].event_timer = 10
    node.rpdo[1].save()
    _enable_over_sdo(node, net, host)
    node.rpdo[1]["Controlword"].raw = 0x0F
    node.rpdo[1].transmit()
    host.advance(0.05)
    assert tw.state == state and tw.joint_torque() == 0.0


# ---------------------------------------------------------------- the driver's bring-up of those options
def test_bringup_writes_the_drive_side_timeouts(launched):
    L = launched("cia402", **{"robot.joints.0.driver.cia402.heartbeat_consumer_ms": 80,
                              "robot.joints.1.driver.cia402.comm_error_reaction": "quick_stop"})
    L.loop.start()
    tw0, tw1 = L.sims[0].twins
    assert tw0.od[(0x1016, 1)][0] == (0x7F << 16) | 80 and tw0.od[(0x1400, 5)][0] == 100
    assert tw0.od[(0x6007, 0)][0] == 1 and tw1.od[(0x6007, 0)][0] == 3
    assert tw1.od[(0x1016, 1)][0] == 0                 # not configured: not written
    (hb,) = host_heartbeats(L.loop.drivers)
    assert hb.frame.arbitration_id == 0x77F and bytes(hb.frame.data) == b"\x05" and hb.period == 0.02
    cycles(L, 300)                                     # heartbeats from the cycle: nobody times out
    assert tw0.state == S.OPERATION_ENABLED and not any(d.fault for d in L.loop.drivers)


class _CountingSyncIO(BusIO):
    """The bus layer's side of the SYNC counter option (drivers.sync_producer), as BusIO will do it."""

    def __init__(self, io: BusIO):
        super().__init__(io.name, io.bus, io.drivers, io.opener)
        self.producer = sync_producer(self.drivers)

    def sync(self) -> None:
        if self.producer is not None:
            self.send([self.producer.frame()])


def test_sync_counter_option_end_to_end(launched):
    L = launched("cia402", **{"robot.joints.0.driver.cia402.sync_counter": 7,
                              "robot.joints.1.driver.cia402.sync_counter": 7})
    io = _CountingSyncIO(L.loop.buses["sim0"])
    L.loop.buses["sim0"] = L.loop.session.buses["sim0"] = io
    spy = BusSpy(io)
    L.loop.start()
    cycles(L, 20)
    tw = L.sims[0].twins[0]
    assert tw.od[(0x1019, 0)][0] == 7 and tw.sync_counter in range(1, 8)
    counters = [m.data[0] for m in spy.sent if m.arbitration_id == 0x080]
    assert len(counters) > 14 and all(b == a % 7 + 1 for a, b in zip(counters, counters[1:]))
    assert all(d.enabled and d.state == S.OPERATION_ENABLED for d in L.loop.drivers)


def test_sync_counter_without_the_bus_producer_refuses_to_come_up(launched):
    L = launched("cia402", **{f"robot.joints.{i}.driver.cia402.sync_counter": 7 for i in (0, 1)})
    L.loop.buses["sim0"].sync_source = SyncProducer(0)     # a producer that sends the empty SYNC
    with pytest.raises(BringupError) as exc:
        L.loop.start()          # the drive ignores every empty SYNC now (EMCY 0x8240): no TPDO
    assert "shoulder" in str(exc.value)
    assert not any(tw.torque_enabled for tw in L.sims[0].twins)


def test_drives_on_one_bus_must_agree_on_the_sync_counter():
    with pytest.raises(ConfigError) as exc:
        load_run(CONFIGS / "runs" / "default.yaml", {"robot.joints.1.driver.cia402.sync_counter": 5})
    assert "joints[1].driver.cia402.sync_counter" in str(exc.value) and "bus 'sim0'" in str(exc.value)


def test_sync_producer_refuses_disagreeing_drives():
    r = robot("cia402")
    j0 = r.joints[0]
    j1 = dataclasses.replace(r.joints[1], driver=dataclasses.replace(
        r.joints[1].driver, cia402=dataclasses.replace(r.joints[1].driver.cia402, sync_counter=5)))
    with pytest.raises(ValueError, match="SYNC counter"):
        sync_producer([make_driver(j0, 0.001), make_driver(j1, 0.001)])
    assert sync_producer([make_driver(j0, 0.001)]).overflow == 0
