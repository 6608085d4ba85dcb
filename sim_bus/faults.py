"""Fault injection in the simulated bus: seeded, per run, counted; and the drives' truth, watched.

A FaultInjector sits on a SimRobot's frame hooks (every frame the drives send towards the
service passes it) and on the twins (encoder and drive faults). Each scenario starts at a
given simulated time. Protocol knowledge comes from the twins' declarations (feedback
frames, a garbage payload, one position step, whether the encoder wraps): this module names no
protocol. Frames a scenario needs from another node (a second master's SYNC or NMT, a babbling
node's flood) are given to it as ids and bytes by whoever runs the scenario (cdr_rt.faults).

Faults of the bus itself (issue 18): SocketCAN error frames and an interface that goes
error-passive or bus-off (SimBus.send_error, as python-can's socketcan raises on a downed
interface); a babbling node with a bandwidth model of arbitration (our frames queue behind
the flood at the bus's bit rate, and are lost when the queue overflows); a second master (foreign
frames, or every command of ours sent again by someone else). Faults of a drive that still
talks: a position that freezes while its velocity moves, a drive in current limit, a cable
that goes slack.

A DriveWatch records what every simulated drive did and when (its safe state, its re-enable,
the motion in the second after it): the truth a scenario is judged by, since the service's
own view may be the very thing that failed (`cdr-sim serve --watch` prints it).
"""

from __future__ import annotations

import collections
import errno
import math
from dataclasses import dataclass
from typing import Any

import can
import numpy as np

from cdr_rt.config import FAULT_KINDS, FaultConfig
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

# Issue-18 kinds: the bus, another node, a drive that reports wrong numbers (the run file's `faults:`
# section accepts them once cdr_rt.config.FAULT_KINDS lists them)
BUS_KINDS = ("error_frames", "error_passive", "bus_off", "babble", "foreign_frames", "second_master")
DRIVE_KINDS = ("position_frozen", "current_limit", "cable_slack")
KINDS = tuple(FAULT_KINDS) + tuple(k for k in BUS_KINDS + DRIVE_KINDS if k not in FAULT_KINDS)


@dataclass
class FaultSpec:
    kind: str                   # see KINDS
    start: float = 1.0          # simulated time the fault begins [s]
    duration: float = math.inf  # how long it lasts [s]
    joint: int = 0              # which joint's drive (where it applies); its bus for bus faults
    rate: float = 0.0           # probability per frame (random loss, duplicates, jitter)
    cycles: int = 0             # burst length, in control periods
    counts: int = 0             # encoder spike size, in the protocol's position steps
    seed: int = 0
    count: int = 0              # error_frames / foreign_frames: how many (0: for the whole duration)
    interval: float = 0.001     # error_frames / foreign_frames: spacing [s]
    load: float = 1.0           # babble: fraction of the bus's bit rate the babbling node holds
    frame_id: int = 0x001       # babble / foreign_frames: the id it sends
    data: bytes = b""           # babble / foreign_frames: the payload
    queue: float = 0.01         # babble: a frame of ours that would wait longer than this [s] is lost
    delay: float = 0.0005       # second_master: its copy of each of our frames goes out this much later [s]
    limit: float = 0.0          # current_limit: the most torque the drive delivers [N m at the joint]
    factor: float = 0.0         # cable_slack: the cable's stiffness and damping are multiplied by this


def from_config(sim, cfg: FaultConfig) -> FaultInjector:
    return FaultInjector(sim, FaultSpec(cfg.kind, cfg.start, math.inf if cfg.duration is None else cfg.duration,
                                        cfg.joint, cfg.rate, 0, cfg.counts, cfg.seed))


def error_frame(classes: int, data: bytes = b"", timestamp: float = 0.0) -> can.Message:
    """A SocketCAN error frame as python-can reports it: the CAN_ERR_* classes in the arbitration id."""
    return can.Message(arbitration_id=classes, data=bytes(data).ljust(8, b"\0")[:8], is_error_frame=True,
                       is_extended_id=False, timestamp=timestamp)


def is_safe(twin) -> bool:
    """A drive in its safe state: no torque (disabled, faulted, idle), or, for a firmware whose timeout
    zeroes the command and keeps the motor mode (MIT), that timeout fired."""
    return not twin.torque_enabled or bool(getattr(twin, "timed_out", False))


def state_text(twin) -> str:
    parts = ["torque on" if twin.torque_enabled else "torque off"]
    if hasattr(twin, "state"):
        parts.append(f"state {twin.state}")
    if hasattr(twin, "motor_mode"):
        parts.append("motor mode" if twin.motor_mode else "not in motor mode")
    if getattr(twin, "timed_out", False):
        parts.append("firmware timeout: command zeroed")
    return ", ".join(parts)


def _limit_torque(twin, motor_limit: float) -> type:
    """Put a drive in current limit: every torque its firmware sets is clamped, so the plant gets the
    limited torque and the drive reports it, as a real drive's current loop does. Returns the twin's
    own class (assign it back to lift the limit)."""
    cls = type(twin)

    def get(self):
        return self.__dict__["torque_motor"]

    def put(self, value):
        self.__dict__["torque_motor"] = max(-motor_limit, min(motor_limit, value))

    twin.__class__ = type(f"CurrentLimited{cls.__name__}", (cls,), {"torque_motor": property(get, put)})
    twin.torque_motor = twin.__dict__["torque_motor"]
    return cls


class FaultInjector:
    def __init__(self, sim, spec: FaultSpec):
        if spec.kind not in KINDS:
            raise ValueError(f"unknown fault kind {spec.kind!r}; known: {', '.join(KINDS)}")
        self.sim = sim
        self.spec = spec
        self.rng = np.random.default_rng(spec.seed)
        self.dropped = 0
        self.injected = 0
        self.held: list[tuple[str, can.Message]] = []
        self._done = False
        self._twin = sim.twins[spec.joint]
        sim.frame_hooks.append(self.hook)
        self._orig_on_period = self._twin.on_period
        self._twin.on_period = self._on_period
        self.events: list[dict[str, Any]] = []
        self.channel = sim.channels[sim.robot.joints[spec.joint].bus]
        self.bitrate = sim.robot.buses[sim.robot.joints[spec.joint].bus].bitrate
        self._next = spec.start                    # error_frames / foreign_frames: the next instant
        self._sent = 0
        self._state = "before"                     # bus_off / error_passive / current_limit / cable_slack
        self._hosts_wrapped: set[int] = set()      # host endpoints whose send this injector wraps
        self._bus_free = -math.inf                 # babble: when the bus is next free for a frame of ours
        self._babble_acc = 0.0
        self.babbled = 0
        self.delayed = 0
        k = spec.kind
        if k in ("position_frozen", "cable_slack"):
            self._orig_on_frame = self._twin.on_frame
            self._twin.on_frame = self._on_frame
        if k == "babble":
            for tw in sim.twins_on[self.channel]:
                tw.send = self._drive_sender(tw.send)

    def _mine(self, msg: can.Message) -> bool:
        return self._twin.is_feedback(msg)

    def active(self) -> bool:
        t = self.sim.t
        return self.spec.start <= t < self.spec.start + self.spec.duration

    def _event(self, what: str) -> None:
        if not self.events or self.events[-1]["what"] != what:
            self.events.append({"t": self.sim.t, "what": what})

    # ------------------------------------------------------------ frames towards the service
    def hook(self, channel: str, msg: can.Message) -> can.Message | None:
        if self._state == "bus-off" and channel == self.channel:
            return None                    # a bus-off controller takes no part in the bus: it hears nothing
        if not self._mine(msg):
            return msg
        if self.held and self.spec.kind == "jitter":
            # the frame held back last period arrives now, just before this one: one cycle late
            self._release()
        if not self.active():
            return msg
        k, s = self.spec.kind, self.spec
        if k == "loss_random" and self.rng.random() < s.rate:
            self.dropped += 1
            return None
        if k == "loss_burst":
            self.dropped += 1
            self._event("burst loss")
            return None
        if k == "duplicate" and self.rng.random() < (s.rate or 1.0):
            self.injected += 1
            for ep in self.sim.endpoints[channel]:
                ep._push(msg)
            return msg
        if k == "reorder" and self.held:
            # the held frame goes out after this newer one: the two arrive in the wrong order
            for ep in self.sim.endpoints[channel]:
                ep._push(msg)
            self._release()
            return None
        if k in ("jitter", "reorder") and self.rng.random() < (s.rate or 0.5):
            self.held.append((channel, msg))
            self.injected += 1
            return None
        if not self._done and k.startswith("corrupt"):
            self._done = True
            self.injected += 1
            self._event(k)
            d = bytes(msg.data)
            if k == "corrupt_dlc":
                return can.Message(arbitration_id=msg.arbitration_id, data=d[:-1] if len(d) > 1 else d + b"\0",
                                   is_extended_id=False, timestamp=msg.timestamp)
            if k == "corrupt_id":
                return can.Message(arbitration_id=(msg.arbitration_id + 0x40) & 0x7FF, data=d,
                                   is_extended_id=False, timestamp=msg.timestamp)
            garbage = self._garbage(d)
            return can.Message(arbitration_id=msg.arbitration_id, data=garbage, is_extended_id=False,
                               timestamp=msg.timestamp)
        return msg

    def _release(self) -> None:
        held, self.held = self.held, []
        for ch, m in held:
            for ep in self.sim.endpoints[ch]:
                ep._push(m)

    def _garbage(self, d: bytes) -> bytes:
        """A payload that decodes to a non-finite or out-of-range value for this protocol."""
        return self._twin.garbage_payload(d)

    # ------------------------------------------------------------ encoder and drive faults
    def _on_period(self, t: float, q: float, qd: float) -> None:
        k, s, tw = self.spec.kind, self.spec, self._twin
        if k in BUS_KINDS:
            self._bus_period(t)
        elif k in DRIVE_KINDS:
            q, qd = self._drive_period(t, q, qd)
        elif self.active():
            if k == "stuck_encoder":
                if not hasattr(self, "_stuck"):
                    self._stuck = q
                    self._event("stuck encoder")
                q, qd = self._stuck, 0.0
            elif k == "encoder_spike" and not self._done:
                self._done = True
                self._event("encoder spike")
                q = q + s.counts * self._step()
            elif k == "encoder_wrap" and not hasattr(self, "_wrapped"):
                # move the drive's zero so the reported position crosses the wrap during the run
                self._wrapped = True
                if tw.wrap_encoder():
                    self._event("encoder wrap")
            elif not self._done and k in ("drive_fault", "silent_drive", "reboot"):
                self._done = True
                self._event(k)
                if k == "drive_fault":
                    tw.inject_fault(t)
                elif k == "silent_drive":
                    tw.silent = True
                else:
                    tw.reboot(t)
        self._orig_on_period(t, q, qd)

    def _step(self) -> float:
        return self._twin.position_step()

    # ------------------------------------------------------------ the bus itself (issue 18)
    def _hosts(self) -> list:
        """The service's endpoints on the faulted bus (python-can buses, socketcand clients)."""
        return list(self.sim.endpoints[self.channel])

    def _push_to_hosts(self, msg: can.Message) -> None:
        for ep in self._hosts():
            ep._push(msg)

    def _from_another_node(self, msg: can.Message, t: float) -> None:
        """`msg` on the bus at t, sent by a node that is neither the service nor one of our drives."""
        frame = can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data), is_extended_id=msg.is_extended_id,
                            dlc=msg.dlc)
        self.sim._at(t, lambda t_, m=frame: self.sim._bus_frame(self.channel, m, None, t_))

    def _bus_period(self, t: float) -> None:
        k, s, T = self.spec.kind, self.spec, self.sim.period
        on = self.active()
        if k == "error_frames":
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
        elif k == "error_passive":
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
        elif k == "bus_off":
            if on and self._state == "before":
                self._push_to_hosts(error_frame(CAN_ERR_BUSOFF, b"", self.sim.stamp(t)))
                self._state = "bus-off"
                self._event("bus-off")
                self.injected += 1
            if self._state == "bus-off":
                if on:
                    # python-can's socketcan raises this from send() on an interface that is down
                    down = can.CanOperationError("Failed to transmit: Network is down", errno.ENETDOWN)
                    for ep in self._hosts():
                        if hasattr(ep, "send_error"):
                            ep.send_error = down
                else:                        # the interface restarts (restart-ms): it takes part again
                    self._state = "after"
                    self._event("restarted")
                    for ep in self._hosts():
                        if hasattr(ep, "send_error"):
                            ep.send_error = None
                    self._push_to_hosts(error_frame(CAN_ERR_RESTARTED, b"", self.sim.stamp(t)))
        elif k == "babble":
            self._wrap_hosts(self._host_sender)
            if on:
                self._event("babbling node")
                bits = frame_bits(len(s.data))
                self._babble_acc += min(s.load, 1.0) * self.bitrate * T / bits
                n = int(self._babble_acc)
                self._babble_acc -= n
                for j in range(n):
                    self._push_to_hosts(can.Message(arbitration_id=s.frame_id, data=s.data, is_extended_id=False,
                                                    timestamp=self.sim.stamp(t + j * T / max(n, 1))))
                self.babbled += n
                self.injected += n
        elif k == "foreign_frames":
            while on and self._next < t + T - 1e-12 and (not s.count or self._sent < s.count):
                self._event("foreign frames")
                self._sent += 1
                self.injected += 1
                self._from_another_node(can.Message(arbitration_id=s.frame_id, data=s.data, is_extended_id=False),
                                        max(self._next, t))
                self._next += s.interval
        elif k == "second_master":
            self._wrap_hosts(self._replaying_sender)

    def _wrap_hosts(self, make) -> None:
        for ep in self._hosts():
            if id(ep) not in self._hosts_wrapped and hasattr(ep, "send_error"):     # python-can buses (SimBus)
                self._hosts_wrapped.add(id(ep))
                ep.send = make(ep.send)

    def _queued(self, n_bytes: int) -> float | None:
        """Babble: the instant a frame of ours that wants the bus now gets it, behind the flood and
        the frames of ours already waiting; None if it never does or would wait past the queue."""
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

    def _host_sender(self, send):
        def queued_send(msg: can.Message, timeout: float | None = None) -> None:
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
        return queued_send

    def _drive_sender(self, send):
        def queued_send(msg: can.Message) -> None:
            leave = self._queued(len(msg.data))
            if leave is None:
                self.dropped += 1            # the drive's transmit buffer is overwritten: the frame is lost
                return
            if leave <= self.sim.now() + 1e-12:
                send(msg)
                return
            self.delayed += 1
            self.sim._at(leave, lambda t_, m=msg: send(m))
        return queued_send

    def _replaying_sender(self, send):
        def send_twice(msg: can.Message, timeout: float | None = None) -> None:
            send(msg, timeout)
            if self.active():
                self._event("second master")
                self.injected += 1
                self._from_another_node(msg, self.sim.now() + self.spec.delay)
        return send_twice

    # ------------------------------------------------------------ numbers from a drive that still talks
    def _drive_period(self, t: float, q: float, qd: float) -> tuple[float, float]:
        k, s, tw, plant = self.spec.kind, self.spec, self._twin, self.sim.plant
        j = self.spec.joint
        on = self.active()
        if k == "position_frozen":
            if on:
                if self._state == "before":
                    self._state = "frozen"
                    self._frozen = q
                    self._event("position frozen")
                q = self._frozen
        elif k == "current_limit":
            if on and self._state == "before":
                self._state = "limited"
                self._event("current limit")
                self._own_class = _limit_torque(tw, abs(tw.units.motor_torque(s.limit)))
            elif not on and self._state == "limited":
                self._state = "after"
                tw.__class__ = self._own_class
        elif k == "cable_slack":
            if on and self._state == "before":
                self._state = "slack"
                self._event("cable slack")
                self._cable = plant.p.joint[:, 2:4, j].copy()
                plant.p.joint[:, 2:4, j] *= s.factor
            elif not on and self._state == "slack":
                self._state = "after"
                plant.p.joint[:, 2:4, j] = self._cable
            # this drive's velocity comes from its own (motor-side) encoder, its position from the joint's
            qd = float(plant.phid[0, j])
        return q, qd

    def _on_frame(self, msg: can.Message, t: float) -> None:
        """Replies sent on a command (MIT) read the twin's q and qd at the frame's instant."""
        tw = self._twin
        if self.spec.kind == "position_frozen" and self._state == "frozen" and self.active():
            tw.q = self._frozen
        elif self.spec.kind == "cable_slack":
            tw.qd = float(self.sim.plant.phid[0, self.spec.joint])
        self._orig_on_frame(msg, t)


ZERO_TORQUE = 0.1       # [N m at the joint]: below this a motor-mode firmware produces no torque to speak of


class DriveWatch:
    """What every simulated drive did, at the instants it did it.

    Wraps the twins' on_period / on_frame (where the drives' timers fire and their frames
    arrive) and records each drive's transitions between its safe state (is_safe) and
    producing torque, with the simulated instant, the host-clock instant (time.monotonic:
    comparable across processes on one machine), and the time since the drive last heard a
    frame that feeds its command timeout (`last_command_rx`). For `window` seconds after each
    enable it records the largest joint step per period and the largest displacement: a jump at bring-up shows there.
    """

    def __init__(self, sim, window: float = 1.0):
        self.sim = sim
        self.window = window
        self.names = [j.name for j in sim.robot.joints]
        n = len(sim.twins)
        self.events: collections.deque = collections.deque()     # appended by the world's thread
        self.log: list[dict[str, Any]] = []
        self.safe = [is_safe(tw) for tw in sim.twins]
        self.initial = list(self.safe)
        self.last_rx = [-math.inf] * n
        self.max_torque = [0.0] * n
        self._window: list[dict[str, Any] | None] = [None] * n
        self._pending: list[tuple[float, float, str] | None] = [None] * n     # a drive that just produced torque
        for i, tw in enumerate(sim.twins):
            tw.on_period = self._period_wrapper(i, tw, tw.on_period)
            tw.on_frame = self._frame_wrapper(i, tw, tw.on_frame)

    def _period_wrapper(self, i: int, tw, on_period):
        def watched(t: float, q: float, qd: float) -> None:
            on_period(t, q, qd)
            self._after(i, tw, t)
            w = self._window[i]
            if w is not None:
                w["max_step_deg"] = max(w["max_step_deg"], abs(math.degrees(tw.q - w["_prev"])))
                w["max_displacement_deg"] = max(w["max_displacement_deg"], abs(math.degrees(tw.q - w["_q0"])))
                w["_prev"] = tw.q
                if t - w["t_enabled"] >= self.window - 1e-9:
                    self._window[i] = None
                    self._emit({k: v for k, v in w.items() if not k.startswith("_")})
        return watched

    def _frame_wrapper(self, i: int, tw, on_frame):
        def watched(msg: can.Message, t: float) -> None:
            # heard: a frame the drive took (its own ids; a bus carries every node's frames, and
            # another node's command after this one's last is not one this drive heard)
            before = tw.frames_in
            on_frame(msg, t)
            if tw.frames_in != before:
                self.last_rx[i] = t
            self._after(i, tw, t)
        return watched

    def _after(self, i: int, tw, t: float) -> None:
        tau = abs(tw.joint_torque())
        self.max_torque[i] = max(self.max_torque[i], tau)
        w = self._window[i]
        if w is not None:
            w["max_torque"] = max(w["max_torque"], tau)
        safe = is_safe(tw)
        pending = self._pending[i]
        if safe == self.safe[i]:
            # an enable undone at the same instant (MIT's safe state: a zero command, then exit motor
            # mode) never produced torque: it is not a re-enable
            self._pending[i] = None
            return
        if safe:
            self.safe[i] = True
            self._pending[i] = None
            self._emit(self._transition(i, tw, t, "safe"))
            self._window[i] = None
            return
        if hasattr(tw, "timed_out") and tau <= ZERO_TORQUE:
            # a firmware that keeps its motor mode (MIT) leaves its zeroed state only by a command with
            # torque in it: the zero command the driver sends before it exits motor mode is not one
            return
        if pending is None:
            self._pending[i] = (t, tw.q, state_text(tw))
            return
        if t <= pending[0]:
            return
        # still producing torque a moment later: enabled since the pending instant
        t0, q0, state = pending
        self._pending[i] = None
        self.safe[i] = False
        ev = self._transition(i, tw, t0, "enabled")
        ev.update(state=state, q_deg=math.degrees(q0))
        self._emit(ev)
        self._window[i] = {"watch": "enabled_window", "joint": self.names[i], "index": i, "t_enabled": t0,
                           "monotonic": self.sim.host_time(t0), "window_s": self.window, "max_step_deg": 0.0,
                           "max_displacement_deg": abs(math.degrees(tw.q - q0)), "max_torque": tau, "_q0": q0,
                           "_prev": tw.q}

    def _transition(self, i: int, tw, t: float, what: str) -> dict[str, Any]:
        return {"watch": what, "joint": self.names[i], "index": i, "protocol": tw.protocol, "t": t,
                "monotonic": self.sim.host_time(t), "since_last_rx_s": t - self._heard(i, tw),
                "state": state_text(tw), "q_deg": math.degrees(tw.q)}

    def _heard(self, i: int, tw) -> float:
        """The instant the drive's own timeout runs from (its last command frame), else its last frame."""
        t = tw.last_command_rx()
        return self.last_rx[i] if t is None else t

    def _emit(self, ev: dict[str, Any]) -> None:
        self.log.append(ev)
        self.events.append(ev)

    def snapshot(self) -> dict[str, Any]:
        """Every drive now: position, safe state, torque (for a status line)."""
        sim = self.sim
        t = sim.t
        return {"watch": "state", "t": t, "monotonic": sim.host_time(t),
                "q_deg": [math.degrees(tw.q) for tw in sim.twins], "safe": list(self.safe),
                "torque": [tw.joint_torque() for tw in sim.twins], "state": [state_text(tw) for tw in sim.twins]}

    def safe_at(self, i: int, t: float) -> bool:
        """Was drive i in its safe state at simulated time t?"""
        safe = self.initial[i]
        for e in self.log:
            if e["index"] == i and e["watch"] in ("safe", "enabled") and e["t"] <= t:
                safe = e["watch"] == "safe"
        return safe

    def safe_times(self, after: float = -math.inf) -> list[float | None]:
        """Per drive, the first simulated instant at or after `after` it was in its safe state (None: never)."""
        out: list[float | None] = []
        for i in range(len(self.names)):
            if self.safe_at(i, after):
                out.append(after)
                continue
            ts = [e["t"] for e in self.log if e["index"] == i and e["watch"] == "safe" and e["t"] > after]
            out.append(min(ts) if ts else None)
        return out

    def enabled_after(self, t: float) -> list[dict[str, Any]]:
        """Re-enables (a drive leaving its safe state) at or after simulated time t."""
        return [e for e in self.log if e["watch"] == "enabled" and e["t"] >= t]
