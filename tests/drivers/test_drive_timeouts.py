"""When the master dies, every drive stops on its own, within the timeout the robot file configures.

Full stack in lockstep: our drivers bring the simulated drives up and command torque; then the
master fails three ways, and the time from the last frame that fed each drive's timer to the
drive's safe state is measured in simulated time against what `drivers.drive_timeouts` reports
(what `cdr-rt check` will print):
- silent: no frame at all (a killed daemon, a frozen one with no help from the kernel);
- chatter: the master's other frames continue (SYNC, its heartbeat, frames to other nodes) but
  the torque commands stop (a control thread stuck while other threads run);
- kernel SYNC: a SYNC producer outside the daemon (a SocketCAN broadcast-manager job) keeps
  sending SYNC after the daemon froze; nothing else comes.
"""

import can
import pytest

from drivers import cia402 as C
from drivers import drive_timeouts
from drivers import mit as M
from drivers import odrive as O

from drives_helpers import BusSpy, cycles, robot

PERIOD = 0.001
# robot-file variants: (protocol, overrides, which sent frames feed the drive-side timer)
RPDO = lambda m, node: m.arbitration_id == C.RPDO1 + node                          # noqa: E731
ADDRESSED = lambda m, node: m.arbitration_id >> 5 == node                         # noqa: E731
COMMAND = lambda m, node: m.arbitration_id == node and bytes(m.data) not in M.MAGIC   # noqa: E731
MASTER_HEARTBEAT = lambda m, node: m.arbitration_id == 0x77F                      # noqa: E731
VARIANTS = {
    "cia402-rpdo-deadline": ("cia402", {}, RPDO),
    "cia402-rpdo-and-heartbeat": ("cia402", {"robot.joints.0.driver.cia402.heartbeat_consumer_ms": 50,
                                             "robot.joints.1.driver.cia402.heartbeat_consumer_ms": 50}, RPDO),
    "cia402-rpdo-deadline-20ms": ("cia402", {"robot.joints.0.driver.cia402.rpdo_timeout_ms": 20,
                                             "robot.joints.1.driver.cia402.rpdo_timeout_ms": 30}, RPDO),
    "odrive-watchdog-odrivetool": ("odrive", {}, ADDRESSED),
    "odrive-watchdog-over-can": ("odrive", {"robot.joints.0.driver.odrive.watchdog_timeout_endpoint": 0x1A1,
                                            "robot.joints.0.driver.odrive.enable_watchdog_endpoint": 0x1A2,
                                            "robot.joints.0.driver.odrive.firmware_version": "0.6.10"}, ADDRESSED),
    "mit-firmware-timeout": ("mit", {"robot.joints.0.driver.mit.firmware_timeout": 0.05,
                                     "robot.joints.1.driver.mit.firmware_timeout": 0.03}, COMMAND),
}
FOREIGN = can.Message(arbitration_id=0x7E0, data=bytes(8), is_extended_id=False)   # to nobody on these buses
FAILURES = {
    # name: what still goes out each cycle after the master's failure
    "silent": dict(commands=False, sync=False, heartbeats=False),
    "chatter": dict(commands=False, sync=True, heartbeats=True, extra=[FOREIGN]),
    "kernel-sync": dict(commands=False, sync=False, heartbeats=False, extra=[C.sync_message()]),
}


def _safe(tw) -> bool:
    """The drive's own safe state: no torque (CiA 402 FAULT, ODrive IDLE; MIT zero command)."""
    return tw.joint_torque() == 0.0


def _master_fails(L, spy, failure, feeds, limit=1.0):
    """Run the failure until every drive is safe (or `limit` s); -> {joint index: seconds from the
    last frame that fed its timer to its safe state}."""
    extra = failure.get("extra", [])
    io = L.loop.buses["sim0"]
    kw = {k: v for k, v in failure.items() if k != "extra"}
    t_end = L.loop.clock.now() + limit
    safe_at: dict[int, float] = {}
    twins = L.sims[0].twins
    while len(safe_at) < len(twins) and L.loop.clock.now() < t_end:
        cycles(L, 1, before=lambda: io.send(extra), **kw)
        for i, tw in enumerate(twins):
            if i not in safe_at and _safe(tw):
                safe_at[i] = L.loop.clock.now()
    node = {i: d.node_id for i, d in enumerate(L.loop.drivers)}
    return {i: t - spy.last_sent(lambda m, n=node[i]: feeds(m, n)) for i, t in safe_at.items()}


@pytest.mark.parametrize("failure", FAILURES)
@pytest.mark.parametrize("variant", VARIANTS)
def test_every_drive_reaches_its_safe_state_within_its_configured_timeout(launched, variant, failure):
    protocol, overrides, feeds = VARIANTS[variant]
    L = launched(protocol, **overrides)
    spy = BusSpy(L.loop.buses["sim0"], L.loop.clock)
    L.loop.start()
    cycles(L, 60, tau=5.0)
    assert all(abs(tw.joint_torque()) > 1.0 for tw in L.sims[0].twins)      # producing torque
    timeouts = drive_timeouts(L.loop.run_cfg.robot, PERIOD)
    if variant == "cia402-rpdo-and-heartbeat" and failure != "chatter":
        # the master's heartbeat stopped too: the consumer (50 ms) fires before the RPDO deadline
        feeds, consumer = MASTER_HEARTBEAT, 0.05
    delays = _master_fails(L, spy, FAILURES[failure], feeds)
    for i, expected in enumerate(timeouts):
        assert i in delays, f"{expected.joint}: still producing torque after 1 s ({failure})"
        limit = consumer if feeds is MASTER_HEARTBEAT else expected.seconds
        assert limit < delays[i] <= limit + PERIOD + 1e-6, (expected.joint, delays[i], expected)
        assert delays[i] <= expected.seconds + PERIOD + 1e-6        # never later than `check` promises
    if protocol == "cia402":
        assert all(tw.state == "FAULT" for tw in L.sims[0].twins)
    if protocol == "odrive":
        assert all(tw.state == O.AXIS_IDLE and tw.error & O.WATCHDOG_TIMER_EXPIRED for tw in L.sims[0].twins)


def test_heartbeat_consumer_alone_misses_a_stuck_control_thread_whose_heartbeat_goes_on(launched):
    """Why RPDO deadline monitoring is on by default: a heartbeat sent by another thread (or a SYNC
    producer) keeps a heartbeat consumer content while the commands have stopped."""
    L = launched("cia402", **{f"robot.joints.{i}.driver.cia402.{k}": v for i in (0, 1)
                             for k, v in (("rpdo_timeout_ms", 0), ("heartbeat_consumer_ms", 50))})
    spy = BusSpy(L.loop.buses["sim0"], L.loop.clock)
    L.loop.start()
    cycles(L, 60, tau=5.0)
    assert _master_fails(L, spy, FAILURES["chatter"], RPDO, limit=0.5) == {}
    assert all(tw.joint_torque() == pytest.approx(5.0, abs=0.15) for tw in L.sims[0].twins)
    delays = _master_fails(L, spy, FAILURES["silent"], MASTER_HEARTBEAT)
    assert all(0.05 < d <= 0.051 + 1e-6 for d in delays.values()) and len(delays) == 2


@pytest.mark.parametrize("protocol,overrides", [
    ("cia402", {}), ("odrive", {}), ("mit", {"robot.joints.0.driver.mit.firmware_timeout": 0.05,
                                             "robot.joints.1.driver.mit.firmware_timeout": 0.05})])
def test_a_master_that_wakes_up_again(launched, protocol, overrides):
    """After the drive-side timeout, a master that resumes commanding (SIGCONT) finds CiA 402 and
    ODrive latched until an explicit bring-up; an MIT motor applies the next command again (its
    firmware does): only the loop's own latch keeps it still."""
    L = launched(protocol, **overrides)
    spy = BusSpy(L.loop.buses["sim0"], L.loop.clock)
    L.loop.start()
    cycles(L, 60, tau=5.0)
    _master_fails(L, spy, FAILURES["silent"], lambda m, node: True)
    cycles(L, 20, tau=5.0)
    resumed = [tw.joint_torque() != 0.0 for tw in L.sims[0].twins]
    assert resumed == [protocol == "mit"] * 2
    L.loop.session.bring_up(L.loop.drivers)           # the explicit way back: from the safe state, no jump
    for tw, d in zip(L.sims[0].twins, L.loop.drivers):
        assert tw.torque_enabled and abs(tw.joint_torque()) <= d.torque_resolution()   # MIT: zero, quantised


def test_drive_timeouts_of_the_shipped_robots():
    """What `cdr-rt check` can print per joint."""
    for protocol, expect in (("cia402", (0.1, True)), ("odrive", (0.1, False)), ("mit", (None, True))):
        for t in drive_timeouts(robot(protocol), PERIOD):
            assert (t.seconds, t.verified) == expect, t
            assert (t.warning is None) == (protocol == "cia402")
            if t.warning:
                assert f"joint {t.joint} ({protocol})" in t.warning
    mit = drive_timeouts(robot("mit"), PERIOD)[0]
    assert "MIT firmware timeout not configured" in mit.reason
