"""Session runs what drivers describe and names no protocol: a drive type defined here, with a
responder standing in for its firmware, comes up, runs and shuts down without touching session.py."""

import can
import pytest

from drivers import BringupError, Driver, DriveTimeout
from drivers.base import Link, message
from drivers.bus_io import BusIO
from drivers.session import Session

from drives_helpers import robot

HELLO, READY, ENABLE, ENABLED, STOP, OFF = 0x10, 0x11, 0x12, 0x13, 0x14, 0x15


class ToyDriver(Driver):
    """A made-up protocol: id 0x600 + node; byte 0 says what it is."""

    protocol = "toy"

    def __init__(self, joint, cfg, period):
        super().__init__(joint, cfg, period)
        self.heard: list[int] = []

    def owns(self, msg):
        return msg.arbitration_id == 0x680 + self.node_id

    def handle(self, msg, now):
        self.heard.append(msg.data[0])
        if msg.data[0] == ENABLED:
            self.feedback.position, self.feedback.frames = 0.0, self.feedback.frames + 1

    def feedback_ids(self):
        return frozenset({0x680 + self.node_id})

    def _frame(self, what):
        return [message(0x600 + self.node_id, [what])]

    def command(self, tau):
        return self._frame(0x20)

    def frames_per_cycle(self):
        return [1, 1]

    def position_resolution(self):
        return 0.0

    def torque_resolution(self):
        return 0.0

    def configure(self, link: Link):
        link.send(self._frame(HELLO))
        link.wait(lambda: READY in self.heard, f"{self.joint}: toy hello")

    def enable(self):
        return self._frame(ENABLE)

    def enable_done(self):
        return ENABLED in self.heard

    def disable_steps(self):
        return [self._frame(STOP), self._frame(OFF)]

    def drive_timeout(self):
        return DriveTimeout(self.joint, self.protocol, None, "none", "toys have none")


class Responder:
    """The toy firmware on the other end of a virtual channel; answers when time passes."""

    def __init__(self, channel, mute=()):
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.mute = set(mute)
        self.log: list[tuple[float, int, int]] = []

    def pump(self, t):
        while (msg := self.bus.recv(0.0)) is not None:
            node, what = msg.arbitration_id - 0x600, msg.data[0]
            self.log.append((t, node, what))
            reply = {HELLO: READY, ENABLE: ENABLED}.get(what)
            if reply and node not in self.mute:
                self.bus.send(can.Message(arbitration_id=0x680 + node, data=[reply], is_extended_id=False))


class Clock:
    def __init__(self, responder):
        self.t = 0.0
        self.responder = responder

    def now(self):
        return self.t

    def sleep_until(self, t):
        self.t = max(self.t, t)
        self.responder.pump(self.t)
        return self.t


@pytest.fixture
def toy(request):
    channel = f"toy-{request.node.name}"
    made = []

    def make(mute=()):
        responder = Responder(channel, mute)
        bus = can.Bus(interface="virtual", channel=channel)
        cfg = robot("cia402").joints[0].driver
        drivers = [ToyDriver(name, cfg, 0.001) for name in ("a", "b")]
        drivers[1].node_id = 2
        io = BusIO("toy", bus, drivers)
        made.extend([responder.bus, bus])
        return Session({"toy": io}, Clock(responder), 0.001, timeout=0.05), drivers, responder

    yield make
    for b in made:
        b.shutdown()


def test_a_new_drive_type_needs_no_change_to_the_session(toy):
    session, drivers, responder = toy()
    session.bring_up(drivers)
    assert all(d.enabled for d in drivers)
    sent = [(node, what) for _, node, what in responder.log]
    assert sent[:2] == [(1, HELLO), (2, HELLO)]                # configured one after the other
    enables = [t for t, _, what in responder.log if what == ENABLE]
    assert len(enables) == 2 and enables[0] == enables[1]      # enabled in the same cycle
    session.shutdown(drivers)
    session.poll()
    responder.pump(session.clock.now())
    tail = [(node, what) for _, node, what in responder.log][-4:]
    assert tail == [(1, STOP), (1, OFF), (2, STOP), (2, OFF)]  # each drive's steps in order
    assert not any(d.enabled for d in drivers)


def test_bring_up_failure_names_the_joint_and_leaves_every_drive_off(toy):
    session, drivers, responder = toy(mute={2})
    with pytest.raises(BringupError, match="b: toy hello: no answer within 0.05 s"):
        session.bring_up(drivers)
    responder.pump(session.clock.now())
    tail = [(node, what) for _, node, what in responder.log][-4:]
    assert tail == [(1, STOP), (1, OFF), (2, STOP), (2, OFF)]
    assert not any(d.enabled for d in drivers)


def test_sdo_on_a_drive_without_one_is_a_clear_error(toy):
    session, drivers, _ = toy()
    with pytest.raises(BringupError, match="a: a toy drive has no SDO server"):
        session.sdo(drivers[0], 0x1000, 0)
