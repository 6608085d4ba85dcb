"""sim_bus.injectors: one strategy per fault kind, acting through the twins' and the bus's hooks
(the whole table runs in test_faults.py; here the registry and the hooks, on a bare twin)."""

from types import SimpleNamespace

import can
import pytest

from sim_bus import faults as SF
from sim_bus import injectors as I
from sim_bus.firmware.base import TwinHook
from sim_bus.firmware.cia402 import Cia402Twin
from sim_bus.firmware.mit import MitTwin

from drives_helpers import robot


def bare_sim(twin_cls, protocol: str):
    """What an injector needs of a SimRobot, around one bare twin (no plant, no world)."""
    r = robot(protocol)
    sent: list[can.Message] = []
    tw = twin_cls(r.joints[0], sent.append)
    ch = r.buses[r.joints[0].bus].channel
    sim = SimpleNamespace(t=0.0, twins=[tw], robot=r, channels={n: b.channel for n, b in r.buses.items()},
                          frame_hooks=[], endpoints={ch: []}, twins_on={ch: [tw]}, period=0.001)
    return sim, tw, sent


def test_every_kind_has_one_strategy_and_an_unknown_kind_is_named():
    assert set(SF.INJECTORS) == set(SF.KINDS)
    assert all(issubclass(cls, I.Injector) for cls in SF.INJECTORS.values())
    sim, _, _ = bare_sim(Cia402Twin, "cia402")
    with pytest.raises(ValueError, match="unknown fault kind 'drive_falt'; known: loss_random"):
        SF.injector(sim, SF.FaultSpec("drive_falt"))


def test_current_limit_clamps_through_the_hook_and_lifts_without_touching_the_class():
    sim, tw, _ = bare_sim(Cia402Twin, "cia402")
    inj = SF.injector(sim, SF.FaultSpec("current_limit", start=0.1, duration=0.1, limit=3.0))
    assert isinstance(inj, I.CurrentLimit) and tw.hooks == [inj] and sim.frame_hooks == [inj.hook]
    lim = abs(tw.units.motor_torque(3.0))
    tw.torque_motor = 10 * lim
    tw.on_period(0.0, 0.0, 0.0)
    assert tw.torque_motor == 10 * lim                       # before the fault: not limited
    sim.t = 0.1
    tw.on_period(sim.t, 0.0, 0.0)
    assert tw.torque_motor == lim and type(tw) is Cia402Twin  # the torque it had, clamped at once
    tw.torque_motor = -10 * lim
    assert tw.torque_motor == -lim
    sim.t = 0.25
    tw.on_period(sim.t, 0.0, 0.0)
    tw.torque_motor = -10 * lim
    assert tw.torque_motor == -10 * lim and tw.torque_limit is None
    assert [e["what"] for e in inj.events] == ["current limit"]


def test_stuck_encoder_holds_the_position_the_drive_reads():
    sim, tw, _ = bare_sim(MitTwin, "mit")
    SF.injector(sim, SF.FaultSpec("stuck_encoder", start=0.1))
    tw.on_period(0.0, 0.5, 1.0)
    assert (tw.q, tw.qd) == (0.5, 1.0)
    sim.t = 0.1
    tw.on_period(sim.t, 0.7, 1.0)
    sim.t = 0.2
    tw.on_period(sim.t, 0.9, 1.0)
    assert (tw.q, tw.qd) == (0.7, 0.0)


def test_hooks_run_newest_outermost():
    sim, tw, _ = bare_sim(Cia402Twin, "cia402")
    calls = []

    class Rec(TwinHook):
        def __init__(self, name):
            self.name = name

        def before_period(self, twin, t, q, qd):
            calls.append(("before", self.name, q))
            return q + 1.0, qd

        def after_period(self, twin, t):
            calls.append(("after", self.name, twin.q))

    tw.hooks += [Rec("inner"), Rec("outer")]
    tw.on_period(0.0, 0.0, 0.0)
    assert calls == [("before", "outer", 0.0), ("before", "inner", 1.0), ("after", "inner", 2.0),
                     ("after", "outer", 2.0)]


def test_a_babbling_node_queues_the_drives_frames_through_their_transmit_hook():
    """Full load: a frame of ours never gets the bus, and is lost (the drive's buffer overwritten)."""
    sim, tw, sent = bare_sim(Cia402Twin, "cia402")
    sim.now = lambda: sim.t
    inj = SF.injector(sim, SF.FaultSpec("babble", start=0.0, load=1.0, data=bytes(8)))
    msg = can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=False)
    tw.send(msg)
    assert sent == [] and inj.dropped == 1 and tw.frames_out == 0
    tw.tx_queue = None
    tw.send(msg)
    assert sent == [msg] and tw.frames_out == 1
