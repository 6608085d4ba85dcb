"""The simulated robot behind one or more CAN channels: plant + firmware twins, event-driven.

Everything that happens on the robot side is an event at an exact instant of simulated time:
a frame reaching the drives, a drive's timer (heartbeat, ODrive's encoder estimate), a period
boundary, a periodic frame such as CiA 402's SYNC produced on the bus (`send_periodic`), a frame
reaching the host. `advance_to(t)` integrates the plant from event to event, so a drive samples
its encoder and applies its torque at the instant the protocol says, whatever the host does: a
real robot's physics does not pause when the PC does. After a host stall the world catches up
through every missed SYNC in order, and the host finds the frames queued with their own stamps,
as SocketCAN would have kept them.

Time advances either in lockstep (the control loop's clock, or a bus's `recv(timeout)`, calls
`advance_to`; `sim_bus.timing` can make the host late, slow or its frames delayed, in simulated
time) or in real time (a thread follows the wall clock; frames from the host are stamped and
queued by the sending thread, and the physics is done by the world's thread).

No protocol is named here: the twins decide what each frame does.
"""

from __future__ import annotations

import collections
import copy
import heapq
import itertools
import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import can
import numpy as np

from cdr_rt.config import CaseConfig, RobotConfig
from cdr_rt.rt.timing import epoch_minus_monotonic

from .firmware import TWINS
from .plant import Plant

log = logging.getLogger(__name__)

_REGISTRY: dict[str, SimRobot] = {}
_REG_LOCK = threading.Lock()


def lookup(channel: str) -> SimRobot | None:
    with _REG_LOCK:
        return _REGISTRY.get(channel)


class PeriodicFrames:
    """Frames a node on the bus sends on a fixed schedule of simulated time (CiA 402's SYNC).

    The simulated bus's native `send_periodic`: the instants are exact on the world's clock,
    independent of the thread that asked for them (on SocketCAN the kernel's broadcast manager
    does the same with a high-resolution timer).
    """

    def __init__(self, world: SimRobot, channel: str, msgs: list[can.Message], period: float, start: float,
                 sender: Any, duration: float | None = None,
                 source: Callable[[int], can.Message] | None = None):
        self.world, self.channel, self.period = world, channel, float(period)
        self.msgs = [_copy(m) for m in msgs]
        # the frame to send n-th, asked for at its instant (sim_bus.periodic: python-can's task, whose
        # messages may be replaced or edited in place while it runs); the copies above otherwise
        self.source = source
        self.start_time = float(start)          # world time of the first frame
        self.end_time = None if duration is None else start + duration
        self.sender = sender
        self.n = 0
        self.stopped = False
        self.on_sent: Callable[[can.Message], None] | None = None    # each frame, stamped, as it goes out

    def time_of(self, n: int) -> float:
        return self.start_time + n * self.period

    def fire(self, t: float) -> None:
        if self.stopped:
            return
        msg = self.msgs[self.n % len(self.msgs)] if self.source is None else _copy(self.source(self.n))
        self.n += 1
        self.world._bus_frame(self.channel, msg, self.sender, t)
        if self.on_sent is not None:
            self.on_sent(msg)
        nxt = self.time_of(self.n)
        # python-can's duration: frames while the clock is before start + duration
        if self.end_time is None or nxt < self.end_time - 1e-9:
            self.world._at(nxt, self.fire)
        else:
            self.stopped = True

    def stop(self) -> None:
        self.stopped = True


def _copy(m: can.Message) -> can.Message:
    return can.Message(arbitration_id=m.arbitration_id, data=bytes(m.data), is_extended_id=m.is_extended_id,
                       is_remote_frame=m.is_remote_frame, dlc=m.dlc)


class _HostFrame:
    """An event: a frame from a node other than the drives reaches the bus."""

    __slots__ = ("channel", "msg", "sender")

    def __init__(self, channel: str, msg: can.Message, sender: Any):
        self.channel, self.msg, self.sender = channel, msg, sender


class SimRobot:
    """A simulated robot: one plant, one twin per joint, one channel per configured bus."""

    def __init__(self, robot: RobotConfig, case: CaseConfig | None = None, period: float = 0.001,
                 realtime: bool = False, seed: int | None = None):
        if robot.plant is None:
            raise can.CanInitializationError(
                f"robot {robot.name!r} has no plant section: it cannot be simulated (add one, as in "
                f"configs/robots/paper_2dof.yaml, or put its buses on real interfaces)")
        self.robot = robot
        self.realtime = realtime
        self.control_period = self.period = float(period)
        self.lock = threading.RLock()
        self._kick = threading.Event()              # real time: a frame or a task is waiting
        # real time: called after each burst of the world's work (sim_bus.proc sends the frames it
        # produced across the pipe at once, not one write per frame)
        self.after_work: list[Callable[[], None]] = []
        self._inbox: collections.deque = collections.deque()
        self.plant = self._make_plant(robot, case, seed)
        self.t = 0.0                  # the plant's time
        self._events: list = []       # heap of (time, seq, fn or _HostFrame)
        self._seq = itertools.count()
        self._make_twins(robot)
        self.brakes = robot.plant.brakes
        self._hold: list[float | None] = [None] * robot.n_joints
        self.frame_hooks: list[Callable[[str, can.Message], can.Message | None]] = []  # fault injection
        # Lockstep timing emulation (sim_bus.timing): the host's frames reach the bus this long
        # after the clock's 'now' (its compute time), the drives' frames reach the host this long
        # after they leave (a late read). Zero: the frames of one instant are handled at it.
        self.host_delay = 0.0
        self.feedback_delay: Callable[[], float] | None = None
        self.periodic: list[PeriodicFrames] = []
        self._meas_t = -1.0
        self._meas = self.plant.measure()[0].copy()
        self._warm_up()
        self._init_realtime()
        self._power_on(robot)

    def _make_plant(self, robot: RobotConfig, case: CaseConfig | None, seed: int | None) -> Plant:
        """The plant at the case's initial state (at rest at 0, motors at equilibrium, without a case)."""
        assert robot.plant is not None
        n = robot.n_joints
        plant = Plant.from_config(robot.plant, n, self.period,
                                  seed=case.seed if case and seed is None else (seed or 0))
        if case is not None:
            plant.set_disturbance(case.disturbance)
            init = case.initial
            phi = "equilibrium" if isinstance(init.motor_deg, str) else np.radians(init.motor_deg)
            plant.reset(np.radians(init.q_deg), np.radians(init.qd_deg_s), phi, np.radians(init.motor_deg_s))
        else:
            plant.reset(np.zeros(n), np.zeros(n), "equilibrium")
        return plant

    def _make_twins(self, robot: RobotConfig) -> None:
        """One channel per bus, one twin per joint (its protocol's firmware) on its bus's channel."""
        self.channels: dict[str, str] = {name: bus.channel for name, bus in robot.buses.items()}
        self.endpoints: dict[str, list] = {ch: [] for ch in self.channels.values()}
        self.twins = []
        self.twins_on: dict[str, list] = {ch: [] for ch in self.channels.values()}
        for j in robot.joints:
            ch = self.channels[j.bus]
            twin = TWINS[j.driver.protocol](j, self._sender(ch))
            self.twins.append(twin)
            self.twins_on[ch].append(twin)

    def _init_realtime(self) -> None:
        """The real-time world's thread, clocks and load accounting (unused in lockstep)."""
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._t0 = time.monotonic()                   # monotonic time of world time 0 (real time)
        self._epoch = epoch_minus_monotonic()  # frame stamps: seconds since the epoch, as python-can's
        self.overruns = 0
        self.behind_max = 0.0
        # While the world's work is heavy (load above DEFER_ABOVE, light again below DEFER_BELOW; it
        # starts heavy) and every endpoint pumps (SimBus.recv catches the world up from the reader's
        # thread), the world's thread runs `defer` behind the events' instants, a backstop for when
        # nobody reads: the thread and the reader would otherwise take turns at the same work under one
        # interpreter lock. Physics is unaffected (events are handled at their own instants).
        # docs/realtime.md has the measurements behind it.
        self.defer = 3.0 * self.period
        self.deferring = True
        self.load = math.nan                          # the world's work per wall-clock second
        self._load_at = (time.monotonic(), 0.0)
        self._last_pump = -math.inf
        self._readers_pump = True
        self.work_s = 0.0                             # simulator work, apart from the host's
        self.pumped_s = 0.0                           # the part of it done in readers' threads (pump)

    def _power_on(self, robot: RobotConfig) -> None:
        """The twins see the plant, power on, and the period grid starts; drives with their own crystal
        (plant.drive_clock_ppm) get their own timers."""
        assert robot.plant is not None
        self._sample_twins()
        for tw in self.twins:
            tw.on_period(self.t, tw.q, tw.qd)
        for tw in self.twins:
            tw.power_on(self.t)
        self._at(self.period, self._period_boundary)
        ppm = np.broadcast_to(np.asarray(robot.plant.drive_clock_ppm, dtype=float), (robot.n_joints,))
        for i, tw in enumerate(self.twins):
            if ppm[i] != 0.0 and hasattr(tw, "start_own_clock"):
                self._own_timer(tw, tw.start_own_clock(float(ppm[i])), 0.5 * self.period)

    def _warm_up(self) -> None:
        """Compile (or load) the numba kernels now, not in the middle of a real-time run."""

        scratch = copy.deepcopy(self.plant)
        scratch.advance()
        scratch.advance_by(0.3 * self.plant.period)
        scratch.accelerations()

    # ------------------------------------------------------------ registry
    def register(self) -> SimRobot:
        with _REG_LOCK:
            for ch in self.channels.values():
                if ch in _REGISTRY and _REGISTRY[ch] is not self:
                    raise RuntimeError(f"simulated channel {ch!r} is already in use by another robot")
                _REGISTRY[ch] = self
        return self

    def unregister(self) -> None:
        self.stop()
        with _REG_LOCK:
            for ch in list(_REGISTRY):
                if _REGISTRY[ch] is self:
                    del _REGISTRY[ch]

    # ------------------------------------------------------------ clocks
    def now(self) -> float:
        """World time now: the wall clock's in real time, the plant's in lockstep."""
        return time.monotonic() - self._t0 if self.realtime else self.t

    def stamp(self, t: float) -> float:
        """A frame's timestamp for world time t (real time: seconds since the epoch)."""
        return t + self._t0 + self._epoch if self.realtime else t

    def host_time(self, t: float) -> float:
        """World time t on the host's clock (time.monotonic in real time, the same in lockstep)."""
        return t + self._t0 if self.realtime else t

    # ------------------------------------------------------------ events
    def _at(self, t: float, fn: Callable[[float], None] | _HostFrame) -> None:
        heapq.heappush(self._events, (t, next(self._seq), fn))

    def next_event_time(self) -> float:
        return self._events[0][0] if self._events else float("inf")

    # ------------------------------------------------------------ frames
    def _sender(self, channel: str):
        def send(msg: can.Message) -> None:        # a twin transmits, at the world's time
            msg.timestamp = self.stamp(self.t)
            msg.channel = channel
            self._to_endpoints(channel, msg, None)
        return send

    def _to_endpoints(self, channel: str, msg: can.Message, sender) -> None:
        for hook in self.frame_hooks:
            hooked = hook(channel, msg)
            if hooked is None:
                return
            msg = hooked
        delay = self.feedback_delay() if (self.feedback_delay is not None and sender is None) else 0.0
        for ep in self.endpoints[channel]:
            if ep is not sender or ep.receive_own_messages:
                if delay > 0.0:
                    self._at(self.t + delay, lambda t, ep=ep, msg=msg: ep._push(msg))  # type: ignore[misc]
                else:
                    ep._push(msg)

    def deliver(self, channel: str, msg: can.Message, sender) -> None:
        """A frame sent by an endpoint on `channel`: it reaches the bus (the twins and the other
        endpoints) at the sender's 'now' (plus the emulated compute time in lockstep)."""
        copy = can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data),
                           is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
                           dlc=msg.dlc, channel=channel)
        if self.realtime:
            # no lock, no wake: the sending thread (the control loop) never waits for the simulator's
            # work, nor competes with it for the interpreter right after sending. The frame keeps the
            # instant the host stamped; the world handles it at that instant when it next runs (its
            # next event, or a reader's pump), which is exact because the plant is integrated lazily
            # (advance_to): the world is never past a frame's stamp unless it was working then.
            t = self.now()
            msg.timestamp = copy.timestamp = self.stamp(t)
            self._inbox.append((t, channel, copy, sender))
            return
        with self.lock:
            msg.timestamp = copy.timestamp = self.stamp(self.t + self.host_delay)
            if self.host_delay <= 0.0:       # on the bus at the present instant: handled at once
                self._bus_frame(channel, copy, sender, self.t)
            else:
                self._at(self.t + self.host_delay, _HostFrame(channel, copy, sender))

    def _take_inbox(self) -> None:
        inbox = self._inbox
        while inbox:
            t, channel, msg, sender = inbox.popleft()
            # the world may have run past the instant the host stamped (it was working): the frame
            # is on the bus at the world's present instead, never in its past
            self._at(max(t, self.t), _HostFrame(channel, msg, sender))

    def _passive(self, ev: _HostFrame) -> bool:
        """Does a host frame leave the plant alone at its instant: no drive samples its encoder or
        changes its torque for it (a synchronous RPDO waits for the next SYNC)? Then the world need
        not integrate up to it: the plant is integrated later, in one piece, under the same torques.
        In real time this saves one integration per host frame (12 a period for 12 joints)."""
        return not self.frame_hooks and all(tw.passive(ev.msg) for tw in self.twins_on[ev.channel])

    def _event(self, te: float, fn: Callable[[float], None] | _HostFrame) -> None:
        """Run one event of the heap at its instant te, the plant integrated up to it first unless
        the event is a passive host frame (above)."""
        if isinstance(fn, _HostFrame):
            if self._passive(fn):
                self._bus_frame(fn.channel, fn.msg, fn.sender, max(te, self.t), sample=False)
            else:
                self._integrate_to(max(te, self.t))
                self._bus_frame(fn.channel, fn.msg, fn.sender, self.t)
            return
        self._integrate_to(max(te, self.t))
        fn(self.t)

    def _bus_frame(self, channel: str, msg: can.Message, sender, t: float, sample: bool = True) -> None:
        """A frame from a node other than the drives is on the bus at world time t (the plant is
        there already, unless `sample` is False: no drive looks at it for this frame). The frame
        hooks (a bus spy, fault injection) see every frame on the bus."""
        msg.timestamp = self.stamp(t)
        for hook in self.frame_hooks:
            hooked = hook(channel, msg)
            if hooked is None:
                return
            msg = hooked
        for ep in self.endpoints[channel]:
            if ep is not sender:
                ep._push(msg)
            elif ep.receive_own_messages:        # its own frame back, marked sent (SocketCAN's MSG_DONTROUTE)
                echo = _copy(msg)
                echo.timestamp, echo.channel, echo.is_rx = msg.timestamp, msg.channel, False
                ep._push(echo)
        if self.twins_on[channel]:
            if sample:
                self._sample_twins()
            for tw in self.twins_on[channel]:
                tw.on_frame(msg, t)

    def send_periodic(self, channel: str, msgs: list[can.Message], period: float, sender,
                      duration: float | None = None, start: float | None = None,
                      source: Callable[[int], can.Message] | None = None) -> PeriodicFrames:
        """Native periodic transmission on the world's clock; the first frame goes out at `start`
        (world time), or now.

        Without a start, a task with the period of one already running (the SYNC of each of a
        robot's buses, started one after the other) joins that task's grid at its next instant:
        all buses' SYNCs then go out together, as from one adapter's timer, and the world
        integrates the plant once per period for them instead of once per bus (in real time each
        distinct instant is an integration of the whole robot)."""
        with self.lock:
            if start is None:
                start = self.now()
                for task in self.periodic:
                    if not task.stopped and abs(task.period - period) < 1e-12 and task.end_time is None:
                        start = task.time_of(max(0, math.ceil((start - task.start_time) / period - 1e-9)))
                        break
            start = max(start, self.t)
            task = PeriodicFrames(self, channel, msgs, period, start, sender, duration, source)
            self.periodic.append(task)
            self._at(start, task.fire)
        self._kick.set()
        return task

    def attach(self, channel: str, endpoint) -> None:
        with self.lock:
            if channel not in self.endpoints:
                raise can.CanInitializationError(
                    f"simulated robot {self.robot.name!r} has no channel {channel!r} "
                    f"(has: {', '.join(self.endpoints)})")
            self.endpoints[channel].append(endpoint)
            self._endpoints_changed()

    def detach(self, channel: str, endpoint) -> None:
        with self.lock:
            if endpoint in self.endpoints.get(channel, []):
                self.endpoints[channel].remove(endpoint)
                self._endpoints_changed()
            for task in self.periodic:
                if task.sender is endpoint:
                    task.stop()

    # ------------------------------------------------------------ time
    def _sample_twins(self) -> None:
        """The sensors' reading at the plant's present time (once per instant): the joint encoder
        (the plant's sensor model) and the motor's angle before the cable (joint side; each drive
        quantises it with its own motor encoder)."""
        if self._meas_t != self.t:
            self._meas = self.plant.measure()[0].copy()
            self._meas_t = self.t
            p = self.plant
            for tw, q, qd, phi, phid in zip(self.twins, self._meas.tolist(), p.qd[0].tolist(), p.phi[0].tolist(),
                                            p.phid[0].tolist(), strict=True):
                tw.sample(q, qd, phi, phid)

    def _own_timer(self, tw, period: float, t: float) -> None:
        """A drive's timer on its own crystal: at t, then every `period` of world time."""
        n = itertools.count(1)

        def fire(now: float) -> None:
            self._sample_twins()
            tw.on_own_timer(now)
            self._at(t + next(n) * period, fire)     # on the crystal's own schedule, whenever this ran
        self._at(t, fire)

    def _period_boundary(self, t: float) -> None:
        self._sample_twins()
        for tw in self.twins:
            tw.on_period(t, tw.q, tw.qd)
        self._at(t + self.period, self._period_boundary)

    def _integrate_to(self, t: float) -> None:
        """Integrate the plant from self.t to t under the torques the drives apply now."""
        dt = t - self.t
        if dt <= 1e-12:
            return
        tau = np.array([tw.joint_torque() for tw in self.twins])
        self.plant.apply(tau)
        # the drives' torques, and so their brakes, do not change within one call
        held = self._held_joints() if self.brakes else ()
        while dt > 1e-12:
            # at most one control period per call, so the brakes act between calls
            step = min(dt, self.period)
            if abs(step - self.period) < 1e-12:
                self.plant.advance()
            else:
                self.plant.advance_by(step)
            self.t += step
            dt = t - self.t
            if held:
                self._apply_brakes(held)
        self.t = t
        self.plant.t = t

    def _held_joints(self) -> list[int]:
        """A motor-side holding brake per joint, engaged while its drive produces no torque: the
        joints held now (a brake released forgets its hold position)."""
        held = []
        for i, tw in enumerate(self.twins):
            if tw.torque_enabled:
                self._hold[i] = None
            else:
                held.append(i)
        return held

    def _apply_brakes(self, held: list[int]) -> None:
        n = self.plant.n
        x = self.plant.x
        for i in held:
            if self._hold[i] is None:
                self._hold[i] = float(x[0, i])
            x[0, i] = self._hold[i]
            x[0, n + i] = 0.0

    def advance_to(self, t: float) -> None:
        """Process every event up to world time t in order, integrating the plant between them."""
        with self.lock:
            self._take_inbox()
            events = self._events
            while events and events[0][0] <= t + 1e-12:
                te, _, fn = heapq.heappop(events)
                self._event(te, fn)
            if not self.realtime:
                self._integrate_to(t)
            # real time: the plant stays at the last event's instant. Nothing samples it between
            # events (the drives sample at their own instants, which are events), a host frame that
            # comes later is handled at its own stamp instead of at the world's present, and the
            # world does one integration per event instead of one per wake and per reader's pump.

    def advance_until(self, t_limit: float, done: Callable[[], bool]) -> None:
        """Lockstep: process events in order until done() or world time t_limit (a bus's blocking
        recv in simulated time: it returns when a frame arrives, as on the wall clock)."""
        with self.lock:
            events = self._events
            while not done() and events and events[0][0] <= t_limit + 1e-12:
                te, _, fn = heapq.heappop(events)
                self._event(te, fn)
            if not done():
                self._integrate_to(t_limit)

    def pump(self, timeout: float = 0.002) -> None:
        """Real time: catch the world up to now from the caller's thread. A reader never depends on
        the world's thread being scheduled (in one interpreter it competes for the GIL with every
        other thread, and on a loaded machine for a CPU): the frames due by now are there when the
        host looks, with the stamps of their own instants. If the world's thread is at it, wait
        for it (at most `timeout`)."""
        if self.lock.acquire(timeout=timeout):
            try:
                t_work = time.perf_counter()
                self.advance_to(self.now())
                done = time.perf_counter() - t_work
                self.work_s += done
                self.pumped_s += done
                self._last_pump = time.monotonic()
            finally:
                self.lock.release()

    def step(self, m: int = 1) -> None:
        """m control periods (lockstep)."""
        self.advance_to(self.t + m * self.period)

    def start(self) -> None:
        """Real time: follow the wall clock in a thread, processing events at their instants."""
        if self._thread is not None:
            return
        if not self.realtime:
            raise RuntimeError("construct the SimRobot with realtime=True to run it on the wall clock")
        self._stop.clear()
        self._t0 = time.monotonic() - self.t
        self._thread = threading.Thread(target=self._run, name=f"sim-{self.robot.name}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        kick = self._kick
        while not self._stop.is_set():
            kick.clear()               # before taking the inbox: a frame sent after this wakes us at once
            with self.lock:
                now = self.now()
                behind = now - self.next_event_time()
                if behind > self.period:
                    self.overruns += 1
                    self.behind_max = max(self.behind_max, behind)
                t_work = time.perf_counter()
                self.advance_to(now)
                for fn in self.after_work:
                    fn()
                self.work_s += time.perf_counter() - t_work
                nxt = min(self.next_event_time(), now + self.period)
            wait = self._thread_wait(nxt)
            if wait > 0:
                kick.wait(wait)

    DEFER_ABOVE, DEFER_BELOW = 0.2, 0.12

    def _judge_load(self, now: float) -> None:
        """Once a second: is the world's work heavy enough for its thread to defer (above)?"""
        t0, w0 = self._load_at
        if now - t0 < 1.0:
            return
        self.load = (self.work_s - w0) / (now - t0)
        self._load_at = (now, self.work_s)
        self.deferring = self.load > (self.DEFER_BELOW if self.deferring else self.DEFER_ABOVE)

    def _thread_wait(self, nxt: float) -> float:
        """How long the world's thread sleeps before its next turn at world time nxt: `defer`
        longer while its work is heavy and a reader pumps (the work is then done in the reader's
        thread, when it looks)."""
        now = time.monotonic()
        self._judge_load(now)
        wait = nxt - self.now()
        if self.deferring and self._readers_pump and now - self._last_pump < self.defer:
            wait += self.defer
        return wait

    def _endpoints_changed(self) -> None:
        # defer only where every endpoint pumps when it reads (SimBus): a socketcand client or a
        # pipe to another process does not, and gets its frames from the thread, on time
        self._readers_pump = all(ep.pumps for eps in self.endpoints.values() for ep in eps)

    def stop(self) -> None:
        self._stop.set()
        self._kick.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    # ------------------------------------------------------------ truth, for tests and studies
    @property
    def q(self) -> np.ndarray:
        return self.plant.q[0].copy()


class LockstepClock:
    """The simulator's clock: sleeping to a deadline advances the simulated robot to it.

    With a `sim_bus.timing.TimingModel` the clock does to the loop, in simulated time, what the
    wall clock does: wakes come late (the plant runs on under the held torque meanwhile), the
    cycle's frames leave after its compute time, and the drives' frames may arrive late.
    """

    def __init__(self, *robots: SimRobot, timing: Any = None):
        self.robots = list(robots)
        self.timing = timing
        self.cycle = 0
        for r in self.robots:
            if timing is not None:
                r.feedback_delay = timing.feedback_delay
        self._t = robots[0].t if robots else 0.0

    def now(self) -> float:
        return self.robots[0].t if self.robots else self._t

    def sleep_until(self, deadline: float) -> float:
        """Returns the wake instant. With a timing model whose reads take time, the world is then
        already at the read's end (the frames that arrived meanwhile are there to be read), and the
        commands leave the compute time after that."""
        late = read = 0.0
        if self.timing is not None:
            late, compute = self.timing.next_cycle(self.cycle)
            read = self.timing.read_time(self.cycle)
            for r in self.robots:
                r.host_delay = compute
        self.cycle += 1
        target = deadline + late
        woke = max(target, self.now())
        if woke + read > self.now():
            for r in self.robots:
                r.advance_to(woke + read)
            self._t = woke + read
        return woke
