"""The fault injectors: one small strategy class per fault kind, registered once by kind name.

Each injector sits on a SimRobot's frame hooks (every frame the drives send towards the service
passes `hook`) and around one twin (a firmware.base.TwinHook: its encoder before each period, its
frames); the bus faults act through SimBus.tx_hook / send_error and the twins' tx_queue. Protocol
knowledge comes from the twins' declarations (feedback frames, a garbage payload, one position
step, whether the encoder wraps): no injector names a protocol. Frames a scenario needs from
another node (a second master's SYNC or NMT, a babbling node's flood) come as ids and bytes in
its FaultSpec.
"""

from __future__ import annotations

import errno
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import can
import numpy as np

from cdr_rt.rt.supervision import (
    CAN_ERR_BUSERROR,
    CAN_ERR_BUSOFF,
    CAN_ERR_CNT,
    CAN_ERR_CRTL,
    CAN_ERR_CRTL_ACTIVE,
    CAN_ERR_CRTL_RX_PASSIVE,
    CAN_ERR_CRTL_TX_PASSIVE,
    CAN_ERR_PROT,
    CAN_ERR_PROT_STUFF,
    CAN_ERR_RESTARTED,
)
from drivers.busload import frame_bits

from .bus import SimBus
from .firmware.base import TwinHook

if TYPE_CHECKING:
    from .faults import FaultSpec

INJECTORS: dict[str, type[Injector]] = {}


def register(*kinds: str):
    """Class decorator: the injector of these fault kinds."""
    def deco(cls: type[Injector]) -> type[Injector]:
        for k in kinds:
            INJECTORS[k] = cls
        return cls
    return deco


def error_frame(classes: int, data: bytes = b"", timestamp: float = 0.0) -> can.Message:
    """A SocketCAN error frame as python-can reports it: the CAN_ERR_* classes in the arbitration id."""
    return can.Message(arbitration_id=classes, data=bytes(data).ljust(8, b"\0")[:8], is_error_frame=True,
                       is_extended_id=False, timestamp=timestamp)


class Injector(TwinHook):
    """One fault on one joint's drive (its bus for the bus faults), from spec.start for spec.duration.
    Counts what it dropped and injected; `events` says what it did and when (simulated time)."""

    def __init__(self, sim: Any, spec: FaultSpec) -> None:
        self.sim = sim
        self.spec = spec
        self.rng = np.random.default_rng(spec.seed)
        self.dropped = 0
        self.injected = 0
        self.events: list[dict[str, Any]] = []
        self._done = False            # a one-shot fault has fired
        self._state = "before"        # a fault with phases: before, during (its own name), after
        self._twin = sim.twins[spec.joint]
        self.channel = sim.channels[sim.robot.joints[spec.joint].bus]
        self.bitrate = sim.robot.buses[sim.robot.joints[spec.joint].bus].bitrate
        sim.frame_hooks.append(self.hook)
        self._twin.hooks.append(self)

    def active(self) -> bool:
        t = self.sim.t
        return self.spec.start <= t < self.spec.start + self.spec.duration

    def _event(self, what: str) -> None:
        if not self.events or self.events[-1]["what"] != what:
            self.events.append({"t": self.sim.t, "what": what})

    def hook(self, channel: str, msg: can.Message) -> can.Message | None:
        """A frame towards the service; None drops it."""
        if not self._twin.is_feedback(msg):
            return msg
        return self.feedback(channel, msg)

    def feedback(self, channel: str, msg: can.Message) -> can.Message | None:
        """One of this drive's feedback frames."""
        if not self.active():
            return msg
        return self.alter(channel, msg)

    def alter(self, channel: str, msg: can.Message) -> can.Message | None:
        """A feedback frame while the fault is active."""
        return msg

    def _push(self, channel: str, msg: can.Message) -> None:
        for ep in self.sim.endpoints[channel]:
            ep._push(msg)

    def _hosts(self) -> list:
        """The service's endpoints on the faulted bus (python-can buses, socketcand clients)."""
        return list(self.sim.endpoints[self.channel])

    def _sim_buses(self) -> list[SimBus]:
        """Those of them that are python-can buses of this process (a send to intercept, an interface state)."""
        return [ep for ep in self._hosts() if isinstance(ep, SimBus)]

    def _push_to_hosts(self, msg: can.Message) -> None:
        self._push(self.channel, msg)

    def _from_another_node(self, msg: can.Message, t: float) -> None:
        """`msg` on the bus at t, sent by a node that is neither the service nor one of our drives."""
        frame = can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data), is_extended_id=msg.is_extended_id,
                            dlc=msg.dlc)
        self.sim._at(t, lambda t_, m=frame: self.sim._bus_frame(self.channel, m, None, t_))


# ---------------------------------------------------------------- frames towards the service
@register("loss_random")
class RandomLoss(Injector):
    def alter(self, channel, msg):
        if self.rng.random() < self.spec.rate:
            self.dropped += 1
            return None
        return msg


@register("loss_burst")
class BurstLoss(Injector):
    def alter(self, channel, msg):
        self.dropped += 1
        self._event("burst loss")
        return None


@register("duplicate")
class Duplicate(Injector):
    def alter(self, channel, msg):
        if self.rng.random() < (self.spec.rate or 1.0):
            self.injected += 1
            self._push(channel, msg)
        return msg


class _Holding(Injector):
    """Holds a feedback frame back, to release it later."""

    def __init__(self, sim: Any, spec: FaultSpec) -> None:
        super().__init__(sim, spec)
        self.held: list[tuple[str, can.Message]] = []

    def _release(self) -> None:
        held, self.held = self.held, []
        for ch, m in held:
            self._push(ch, m)

    def _maybe_hold(self, channel: str, msg: can.Message) -> can.Message | None:
        if self.rng.random() < (self.spec.rate or 0.5):
            self.held.append((channel, msg))
            self.injected += 1
            return None
        return msg


@register("jitter")
class Jitter(_Holding):
    def feedback(self, channel, msg):
        if self.held:
            # the frame held back last period arrives now, just before this one: one cycle late
            self._release()
        return super().feedback(channel, msg)

    def alter(self, channel, msg):
        return self._maybe_hold(channel, msg)


@register("reorder")
class Reorder(_Holding):
    def alter(self, channel, msg):
        if self.held:
            # the held frame goes out after this newer one: the two arrive in the wrong order
            self._push(channel, msg)
            self._release()
            return None
        return self._maybe_hold(channel, msg)


class _Corrupt(Injector):
    """The first feedback frame of the fault, altered once."""

    def alter(self, channel, msg):
        if self._done:
            return msg
        self._done = True
        self.injected += 1
        self._event(self.spec.kind)
        return self.corrupt(msg, bytes(msg.data))

    def corrupt(self, msg: can.Message, d: bytes) -> can.Message:
        raise NotImplementedError


@register("corrupt_dlc")
class WrongDlc(_Corrupt):
    def corrupt(self, msg, d):
        return can.Message(arbitration_id=msg.arbitration_id, data=d[:-1] if len(d) > 1 else d + b"\0",
                           is_extended_id=False, timestamp=msg.timestamp)


@register("corrupt_id")
class WrongId(_Corrupt):
    def corrupt(self, msg, d):
        return can.Message(arbitration_id=(msg.arbitration_id + 0x40) & 0x7FF, data=d,
                           is_extended_id=False, timestamp=msg.timestamp)


@register("corrupt_payload")
class GarbagePayload(_Corrupt):
    def corrupt(self, msg, d):
        """A payload that decodes to a non-finite or out-of-range value for this protocol."""
        return can.Message(arbitration_id=msg.arbitration_id, data=self._twin.garbage_payload(d),
                           is_extended_id=False, timestamp=msg.timestamp)


# ---------------------------------------------------------------- encoder and drive faults
class _WhileActive(Injector):
    """A fault at the drive's period boundaries while it is active."""

    def before_period(self, twin, t, q, qd):
        return self.period(t, q, qd) if self.active() else (q, qd)

    def period(self, t: float, q: float, qd: float) -> tuple[float, float]:
        return q, qd


@register("stuck_encoder")
class StuckEncoder(_WhileActive):
    def period(self, t, q, qd):
        if self._state == "before":
            self._state = "stuck"
            self._stuck = q
            self._event("stuck encoder")
        return self._stuck, 0.0


@register("encoder_spike")
class EncoderSpike(_WhileActive):
    def period(self, t, q, qd):
        if not self._done:
            self._done = True
            self._event("encoder spike")
            q = q + self.spec.counts * self._twin.position_step()
        return q, qd


@register("encoder_wrap")
class EncoderWrap(_WhileActive):
    def period(self, t, q, qd):
        if not self._done:
            # move the drive's zero so the reported position crosses the wrap during the run
            self._done = True
            if self._twin.wrap_encoder():
                self._event("encoder wrap")
        return q, qd


class _OneShot(_WhileActive):
    def period(self, t, q, qd):
        if not self._done:
            self._done = True
            self._event(self.spec.kind)
            self.fire(t)
        return q, qd

    def fire(self, t: float) -> None:
        raise NotImplementedError


@register("drive_fault")
class DriveFault(_OneShot):
    def fire(self, t):
        self._twin.inject_fault(t)


@register("silent_drive")
class SilentDrive(_OneShot):
    def fire(self, t):
        self._twin.silent = True


@register("reboot")
class Reboot(_OneShot):
    def fire(self, t):
        self._twin.reboot(t)


# ---------------------------------------------------------------- numbers from a drive that still talks
@register("position_frozen")
class PositionFrozen(Injector):
    def before_period(self, twin, t, q, qd):
        if self.active():
            if self._state == "before":
                self._state = "frozen"
                self._frozen = q
                self._event("position frozen")
            q = self._frozen
        return q, qd

    def before_frame(self, twin, msg, t):
        """Replies sent on a command (MIT) read the twin's q at the frame's instant."""
        if self._state == "frozen" and self.active():
            twin.q = self._frozen


@register("current_limit")
class CurrentLimit(Injector):
    """The drive's current loop in its limit: every torque its firmware sets is clamped, so the plant
    gets the limited torque and the drive reports it."""

    def before_period(self, twin, t, q, qd):
        on = self.active()
        if on and self._state == "before":
            self._state = "limited"
            self._event("current limit")
            twin.torque_limit = abs(twin.units.motor_torque(self.spec.limit))
            twin.torque_motor = twin.torque_motor
        elif not on and self._state == "limited":
            self._state = "after"
            twin.torque_limit = None
        return q, qd


@register("cable_slack")
class CableSlack(Injector):
    """The cable's stiffness and damping scaled by spec.factor; this drive's velocity comes from its
    own (motor-side) encoder, its position from the joint's."""

    def before_period(self, twin, t, q, qd):
        plant, j = self.sim.plant, self.spec.joint
        on = self.active()
        if on and self._state == "before":
            self._state = "slack"
            self._event("cable slack")
            self._cable = plant.p.joint[:, 2:4, j].copy()
            plant.p.joint[:, 2:4, j] *= self.spec.factor
        elif not on and self._state == "slack":
            self._state = "after"
            plant.p.joint[:, 2:4, j] = self._cable
        return q, float(plant.phid[0, j])

    def before_frame(self, twin, msg, t):
        twin.qd = float(self.sim.plant.phid[0, self.spec.joint])


# ---------------------------------------------------------------- the bus itself
def _wrap_send(bus: SimBus, fn: Callable) -> None:
    """Put fn(msg, timeout, send) in front of the bus's send (outside any hook already there)."""
    inner = bus.tx_hook
    if inner is None:
        bus.tx_hook = fn
    else:
        bus.tx_hook = lambda m, to, send: fn(m, to, lambda m2, to2: inner(m2, to2, send))


class _BusFault(Injector):
    def __init__(self, sim: Any, spec: FaultSpec) -> None:
        super().__init__(sim, spec)
        self._next = spec.start                    # the next frame's instant
        self._sent = 0
        self._hosts_wrapped: set[int] = set()      # host endpoints whose send this injector wraps

    def before_period(self, twin, t, q, qd):
        self.bus_period(t, self.active())
        return q, qd

    def bus_period(self, t: float, on: bool) -> None:
        raise NotImplementedError

    def _wrap_hosts(self, fn: Callable) -> None:
        for ep in self._sim_buses():
            if id(ep) not in self._hosts_wrapped:
                self._hosts_wrapped.add(id(ep))
                _wrap_send(ep, fn)


@register("error_frames")
class ErrorFrames(_BusFault):
    def bus_period(self, t, on):
        s = self.spec
        while on and self._next <= t + 1e-12 and (not s.count or self._sent < s.count):
            self._event("error frames")
            self._sent += 1
            self.injected += 1
            # a bus error: a stuff error seen while transmitting, the counters climbing with it
            tec = min(255, 8 * self._sent)
            self._push_to_hosts(error_frame(CAN_ERR_PROT | CAN_ERR_BUSERROR | CAN_ERR_CNT,
                                            bytes([0, 0, CAN_ERR_PROT_STUFF, 0x0A, 0, 0, tec, 0]),
                                            self.sim.stamp(self._next)))
            self._next += s.interval


@register("error_passive")
class ErrorPassive(_BusFault):
    def bus_period(self, t, on):
        if on and self._state == "before":
            self._state = "passive"
            self._event("error-passive")
            self._push_to_hosts(error_frame(CAN_ERR_CRTL | CAN_ERR_CNT,
                                            bytes([0, CAN_ERR_CRTL_TX_PASSIVE | CAN_ERR_CRTL_RX_PASSIVE, 0, 0, 0, 0,
                                                   136, 128]), self.sim.stamp(t)))
        elif not on and self._state == "passive":
            self._state = "after"
            self._event("error-active again")
            self._push_to_hosts(error_frame(CAN_ERR_CRTL | CAN_ERR_CNT, bytes([0, CAN_ERR_CRTL_ACTIVE, 0, 0, 0, 0,
                                                                               96, 0]), self.sim.stamp(t)))


@register("bus_off")
class BusOff(_BusFault):
    """The interface goes bus-off: it hears nothing and sends nothing; it restarts after the
    duration (restart-ms)."""

    def hook(self, channel, msg):
        if self._state == "bus-off" and channel == self.channel:
            return None                    # a bus-off controller takes no part in the bus: it hears nothing
        return super().hook(channel, msg)

    def bus_period(self, t, on):
        if on and self._state == "before":
            self._push_to_hosts(error_frame(CAN_ERR_BUSOFF, b"", self.sim.stamp(t)))
            self._state = "bus-off"
            self._event("bus-off")
            self.injected += 1
        if self._state != "bus-off":
            return
        if on:
            # python-can's socketcan raises this from send() on an interface that is down
            down = can.CanOperationError("Failed to transmit: Network is down", errno.ENETDOWN)
            for ep in self._sim_buses():
                ep.send_error = down
        else:                        # the interface restarts (restart-ms): it takes part again
            self._state = "after"
            self._event("restarted")
            for ep in self._sim_buses():
                ep.send_error = None
            self._push_to_hosts(error_frame(CAN_ERR_RESTARTED, b"", self.sim.stamp(t)))


@register("babble")
class Babble(_BusFault):
    """A babbling node holding spec.load of the bus's bit rate, with a bandwidth model of arbitration:
    our frames (the service's and the drives') queue behind the flood, and are lost when they would
    wait past spec.queue."""

    def __init__(self, sim: Any, spec: FaultSpec) -> None:
        super().__init__(sim, spec)
        self._bus_free = -math.inf                 # when the bus is next free for a frame of ours
        self._babble_acc = 0.0
        self.babbled = 0
        self.delayed = 0
        for tw in sim.twins_on[self.channel]:
            tw.tx_queue = self._drive_queue

    def bus_period(self, t, on):
        s, T = self.spec, self.sim.period
        self._wrap_hosts(self._host_queue)
        if not on:
            return
        self._event("babbling node")
        self._babble_acc += min(s.load, 1.0) * self.bitrate * T / frame_bits(len(s.data))
        n = int(self._babble_acc)
        self._babble_acc -= n
        for j in range(n):
            self._push_to_hosts(can.Message(arbitration_id=s.frame_id, data=s.data, is_extended_id=False,
                                            timestamp=self.sim.stamp(t + j * T / max(n, 1))))
        self.babbled += n
        self.injected += n

    def _queued(self, n_bytes: int) -> float | None:
        """The instant a frame of ours that wants the bus now gets it, behind the flood and the frames
        of ours already waiting; None if it never does or would wait past the queue."""
        s, now = self.spec, self.sim.now()
        if not self.active():
            return now
        free = 1.0 - min(s.load, 1.0)
        if free <= 0.0:
            return None
        leave = max(now, self._bus_free) + frame_bits(n_bytes) / (self.bitrate * free)
        if leave - now > s.queue:
            return None
        self._bus_free = leave
        return leave

    def _host_queue(self, msg: can.Message, timeout: float | None, send) -> None:
        leave = self._queued(len(msg.data))
        if leave is None:
            self.dropped += 1
            # a full transmit queue: SocketCAN's ENOBUFS (python-can issue #2004)
            raise can.CanOperationError("Failed to transmit: No buffer space available", errno.ENOBUFS)
        if leave <= self.sim.now() + 1e-12:
            send(msg, timeout)
            return
        self.delayed += 1
        copy = can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data),
                           is_extended_id=msg.is_extended_id, dlc=msg.dlc)
        self.sim._at(leave, lambda t_, m=copy: send(m, timeout))

    def _drive_queue(self, msg: can.Message, transmit) -> None:
        leave = self._queued(len(msg.data))
        if leave is None:
            self.dropped += 1            # the drive's transmit buffer is overwritten: the frame is lost
            return
        if leave <= self.sim.now() + 1e-12:
            transmit(msg)
            return
        self.delayed += 1
        self.sim._at(leave, lambda t_, m=msg: transmit(m))


@register("foreign_frames")
class ForeignFrames(_BusFault):
    """Another node's frames (a second master's SYNC or NMT): spec.count of them (0: for the whole
    duration) every spec.interval."""

    def bus_period(self, t, on):
        s, T = self.spec, self.sim.period
        while on and self._next < t + T - 1e-12 and (not s.count or self._sent < s.count):
            self._event("foreign frames")
            self._sent += 1
            self.injected += 1
            self._from_another_node(can.Message(arbitration_id=s.frame_id, data=s.data, is_extended_id=False),
                                    max(self._next, t))
            self._next += s.interval


@register("second_master")
class SecondMaster(_BusFault):
    """Someone else sends every command of ours again, spec.delay later."""

    def bus_period(self, t, on):
        self._wrap_hosts(self._send_twice)

    def _send_twice(self, msg: can.Message, timeout: float | None, send) -> None:
        send(msg, timeout)
        if self.active():
            self._event("second master")
            self.injected += 1
            self._from_another_node(msg, self.sim.now() + self.spec.delay)
