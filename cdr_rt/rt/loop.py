"""The fixed-rate control loop: wait -> read -> estimate -> control -> safety -> write -> record.

The same code runs on hardware and on the simulator; only the buses and the clock differ
(`cdr_rt.rt.timing.WallClock`, or `sim_bus.world.LockstepClock`). The loop sees drivers only
through their interface and never a protocol's bytes. It only wires its stages, each an object
with one job whose docstring lists what it reads and writes of the one preallocated
`CycleRecord`: schedule (cdr_rt.rt.schedule) -> read (.read) -> supervise (.supervise) ->
estimate (.estimate) -> reference (.reference_stage) -> control (the slot, .slot) -> safety
(.safety) or the safe state (.reactions) -> write (.write) -> record (.record_stage).

Lifecycle (LoopState): CONFIGURED -start-> ENABLED -begin-> RUNNING -fault-> FAULTED
-reset_fault-> ENABLED -> RUNNING; any -stop-> STOPPED. A fault latches; the configured
reaction (cdr_rt.rt.reactions) runs until an explicit reset.

Every begin (the start, each reset) starts the reference from the measured state and joins the
run's motion over a shaped transition (cdr_rt.reference.join); the loop's clock (cycle k, time k T) runs on
across resets, the motion keeps a clock of its own. Requests from other threads (swaps,
reference switches, setpoints; cdr_rt.rt.requests) are applied at a cycle boundary or dropped, and
a fault drops what is pending.
"""

from __future__ import annotations

import collections
import enum
import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any, cast

import numpy as np

from cdr_rt.config import ControllerConfig, RunConfig
from cdr_rt.controllers import Controller
from cdr_rt.rt.blackbox import BlackBox
from cdr_rt.rt.estimate import EstimateStage
from cdr_rt.rt.interfaces import Clock, Monitor, ReferenceSource, Session
from cdr_rt.rt.pacing import OverrunMonitor, Pacer
from cdr_rt.rt.reactions import FaultStage, Reaction, Robot
from cdr_rt.rt.read import Reader
from cdr_rt.rt.record import CycleRecord
from cdr_rt.rt.record_stage import RecordStage
from cdr_rt.rt.reference_stage import ReferenceStage
from cdr_rt.rt.requests import Inbox, Request
from cdr_rt.rt.safety import INTERNAL_ERROR, Fault, Safety
from cdr_rt.rt.schedule import Schedule
from cdr_rt.rt.slot import ControllerSlot
from cdr_rt.rt.status import loop_status
from cdr_rt.rt.supervise import SuperviseStage
from cdr_rt.rt.telemetry import Ring
from cdr_rt.rt.timing import LoopStats, apply_rt_settings, restore_rt_settings
from cdr_rt.rt.write import RateLimitedLog, WriteStage

# request kinds applied before the reference is sampled (they change what is tracked), and after
REFERENCE_REQUESTS = ("reference", "setpoint")
CONTROLLER_REQUESTS = ("swap",)

log = logging.getLogger(__name__)


class LoopState(str, enum.Enum):  # noqa: UP042 - keeps str() as LoopState.X
    CONFIGURED = "configured"
    ENABLED = "enabled"
    RUNNING = "running"
    FAULTED = "faulted"
    STOPPED = "stopped"


_TRANSITIONS = {
    LoopState.CONFIGURED: {LoopState.ENABLED, LoopState.STOPPED},
    LoopState.ENABLED: {LoopState.RUNNING, LoopState.FAULTED, LoopState.STOPPED},
    LoopState.RUNNING: {LoopState.FAULTED, LoopState.STOPPED, LoopState.ENABLED},
    LoopState.FAULTED: {LoopState.FAULTED, LoopState.ENABLED, LoopState.STOPPED},
    LoopState.STOPPED: {LoopState.STOPPED},
}


class ControlLoop:
    """One robot's control loop. Lifecycle: start() (bring-up, enable) -> run()/cycle() -> stop()."""

    def __init__(self, run: RunConfig, buses: dict, drivers: list, clock: Clock, session: Session,
                 ring_capacity: int = 8192):
        self.run_cfg, self.buses, self.drivers, self.clock, self.session = run, buses, drivers, clock, session
        lc = run.loop
        self.T, self.n = lc.period, run.n_joints
        self.safety = Safety(run.robot.joints, run.safety, self.T)
        stats = LoopStats()
        self.rec = CycleRecord(self.n, self.T)
        self.scheduler = Schedule(lc, buses, drivers, clock, stats)
        self.reader = Reader(buses, drivers, clock, lc.read_wait * self.T)
        self.supervisor = SuperviseStage(run, self.safety, buses, drivers, stats)
        # Drives whose sample is one period old when read (the SYNC / command that applies the
        # torque samples the encoder) show a torque one call later: the TDE pairs across it.
        lag = max((d.feedback_delay for d in drivers), default=0)
        self.slot = ControllerSlot(run.controller, self.T, lag)
        self.estimate = EstimateStage(run.controller.estimation, self.T, self.n, self.slot.mbar, torque_lag=lag,
                                      acts_at_sync=lc.sync == "periodic" and any(d.needs_sync for d in drivers))
        self.reference = ReferenceStage(run, self._event)
        blackbox = BlackBox([j.name for j in run.robot.joints], list(buses), self.T,
                            deadlines=[d.drive_timeout().seconds for d in drivers],
                            joint_bus=[list(buses).index(j.bus) for j in run.robot.joints])
        self.writer = WriteStage(buses, drivers, session, blackbox.frames_out, RateLimitedLog(1.0))
        self.faults = FaultStage(run.safety.reaction, Robot(run, session, drivers, self.writer.tau,
                                                            self.safety.tau_max, lag, lambda: self.slot.mbar))
        self.recorder = RecordStage(self.n, self.T, buses, drivers, stats, blackbox, Ring(self.n, ring_capacity),
                                    (self.scheduler, self.estimate, self.reference, self.slot, self.safety),
                                    self._event)
        self._state = LoopState.CONFIGURED
        self.inbox = Inbox()                     # swaps, reference switches, setpoints (cdr_rt.rt.requests)
        self._calls: list[tuple[Callable[[], Any], Future]] = []     # reset and other blocking calls
        # what happened in the control thread that a record should hold (kind, detail, data): the
        # daemon's supervisor takes them off this thread and records them
        self.events: collections.deque = collections.deque(maxlen=1000)
        self._stop = threading.Event()
        self.rt_reports: list = []

    # ------------------------------------------------------------------ state
    @property
    def state(self) -> LoopState:
        return self._state

    def _to(self, new: LoopState) -> None:
        if new not in _TRANSITIONS[self._state]:
            raise RuntimeError(f"control loop: no transition {self._state.value} -> {new.value}")
        self._state = new

    @property
    def k(self) -> int:
        return self.rec.k

    @k.setter
    def k(self, value: int) -> None:
        self.rec.k = value

    # views of the stages for the daemon, the tools and the tests
    @property
    def q(self) -> np.ndarray:
        return self.rec.q

    @property
    def qd(self) -> np.ndarray:
        return self.rec.qd

    @property
    def ref(self):
        return self.rec.ref

    @property
    def tau(self) -> np.ndarray:
        """The torque sent last cycle (after safety)."""
        return self.writer.tau

    @property
    def read_wait(self) -> float:
        return self.reader.read_wait

    @read_wait.setter
    def read_wait(self, v: float) -> None:
        self.reader.read_wait = v

    @property
    def extrapolated(self) -> int:
        return self.estimate.extrapolated

    @property
    def ctrl(self) -> Controller:
        return self.slot.ctrl

    @ctrl.setter
    def ctrl(self, ctrl: Controller) -> None:
        self.slot.ctrl = ctrl

    @property
    def controller_cfg(self) -> ControllerConfig:
        return self.slot.cfg

    @property
    def swaps(self) -> int:
        return self.slot.swaps

    @property
    def swap_cycle(self) -> int | None:
        return self.slot.swap_cycle

    @property
    def gain_name(self) -> str | None:
        return self.slot.ctrl.adaptive_gain

    @property
    def feedback_delay(self) -> int:
        return self.slot.torque_lag

    @property
    def traj(self) -> ReferenceSource:
        return self.reference.traj

    @traj.setter
    def traj(self, source: ReferenceSource) -> None:
        self.reference.traj = source

    @property
    def motion(self) -> ReferenceSource:
        return self.reference.motion

    @property
    def ref_t0(self) -> float:
        return self.reference.t0

    @property
    def t_begin(self) -> float:
        return self.reference.t_begin

    @property
    def monitors(self) -> list[Monitor]:
        return self.supervisor.monitors

    @monitors.setter
    def monitors(self, monitors: list[Monitor]) -> None:
        self.supervisor.monitors = monitors

    @property
    def stats(self) -> LoopStats:
        return self.recorder.stats

    @property
    def overruns(self) -> OverrunMonitor:
        return self.scheduler.overruns

    @property
    def pacer(self) -> Pacer:
        return self.scheduler.pacer

    @property
    def sync_start(self) -> float | None:
        return self.scheduler.sync_start

    @property
    def schedule(self) -> str:
        """What times the cycle: a periodic SYNC, a drive's own feedback timer, or the loop itself."""
        return self.scheduler.name

    @property
    def stamp_offset(self) -> float:
        return self.scheduler.stamp_offset

    @property
    def _stamp_offset_of(self) -> Callable[[], float] | None:
        return self.scheduler.stamp_offset_of

    @_stamp_offset_of.setter
    def _stamp_offset_of(self, fn: Callable[[], float] | None) -> None:
        self.scheduler.stamp_offset_of = fn

    @property
    def ring(self) -> Ring:
        return self.recorder.ring

    @property
    def blackbox(self) -> BlackBox:
        return self.recorder.blackbox

    @property
    def black_boxes(self) -> list[tuple[Fault, np.ndarray]]:
        return self.recorder.black_boxes

    @property
    def _e(self) -> np.ndarray:
        return self.recorder.tracking.e

    @property
    def longest_wake_error(self) -> tuple[float, float, float] | None:
        return self.recorder.tracking.longest_wake_error

    @property
    def reaction(self) -> Reaction | None:
        return self.faults.reaction

    @property
    def safe_since_cycle(self) -> int | None:
        return self.faults.safe_since_cycle

    @property
    def on_fault(self) -> list[Callable[[Fault], None]]:
        """Called in the control thread in the cycle that latched a fault (after the safe state started)."""
        return self.faults.on_fault

    @property
    def ratelog(self) -> RateLimitedLog:
        return self.writer.ratelog

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Bring up and enable the drives with zero torque (the SYNC producer runs from here on)."""
        self.scheduler.start_sync()
        self.session.bring_up(self.drivers)
        self._to(LoopState.ENABLED)

    def begin(self, now: float | None = None) -> None:
        """Anchor the schedule, start the reference from the measured state (joining the run's
        motion, cdr_rt.reference.join) and the controller from it (bumpless). The loop's clock goes on from
        where it was: cycle 0 only at the first begin."""
        now = self.clock.now() if now is None else now
        self.session.poll()
        rec = self.rec
        q = np.array([d.feedback.position for d in self.drivers], dtype=float)
        v = np.array([d.feedback.velocity for d in self.drivers], dtype=float)
        v = np.where(np.isfinite(v), v, 0.0)     # the drive's velocity where it reports one
        stamps = np.array([d.feedback.sample_time for d in self.drivers], dtype=float)
        rec.q[:], rec.qd[:], rec.qdd[:] = q, 0.0, 0.0
        rec.q_raw[:], rec.stamp[:], rec.stale[:] = q, stamps, 0
        self.estimate.reset(q, stamps)
        self.reader.reset()
        start, now = self.scheduler.find_start(now)
        k = rec.k if self.scheduler.anchors else 0
        self.supervisor.reset()
        self.scheduler.anchor(now, start, k)
        rec.k, rec.t = k, k * self.T
        self.reference.start(rec, q, v)
        rec.ref = self.safety.clamp_reference(self.reference.traj.sample(rec.t - self.reference.t0))
        self.recorder.tracking.restart()         # the metric's reference history restarts here
        self.scheduler.refresh_offset()
        self.writer.tau[:] = 0.0
        rec.tau[:] = 0.0
        self.slot.reset(q, rec, self.writer.tau)
        self._to(LoopState.RUNNING)

    def _event(self, kind: str, detail: str, data: dict | None = None) -> None:
        """Something a record should hold, queued for the daemon (never I/O in this thread)."""
        self.events.append((kind, detail, {"t": self.rec.t, "cycle": self.rec.k, **(data or {})}))

    def stop(self) -> None:
        """Safe stop: every protocol's safe state, drives disabled; nothing pending is applied later."""
        self._stop.set()
        self.inbox.drop_all("the loop stopped")
        for _, fut in self._calls:
            fut.cancel()
        if self._state is not LoopState.STOPPED:
            self.session.shutdown(self.drivers)
            self.scheduler.stop_sync()
            self._to(LoopState.STOPPED)

    def request_stop(self) -> None:
        self._stop.set()

    def reset_fault(self) -> str:
        """Explicit reset: re-enable the drives and restart from the measured state (begin): the
        reference joins the run's motion from where the robot stands, the controller starts bumplessly."""
        if self.safety.fault is None:
            return "no fault latched"
        cause = self.safety.fault.cause
        for d in self.drivers:
            d.clear_fault()
        for io in self.buses.values():
            io.protocol_errors.clear()
            if io.broken:
                io.reopen()            # only on an explicit reset: a reconnect never resumes motion
                io.sync_task = None
        self.scheduler.start_sync()
        disabled = self.faults.clear()
        if disabled or not all(d.enabled for d in self.drivers):
            self.session.bring_up(self.drivers)
        self.safety.reset()
        self.slot.renew()
        self.stats.streak = 0
        self._to(LoopState.ENABLED)
        self.begin()
        log.warning("fault %s reset; motion resumes from the measured position", cause)
        return f"reset {cause}"

    # ------------------------------------------------------------------ requests from other threads
    def set_reference(self, source: ReferenceSource, what: str = "") -> Request:
        """Follow another reference source (setpoints, a trajectory file) from the next cycle
        boundary; the request is applied there, or dropped (faulted, stopped, superseded). A
        source has `sample(t) -> Reference` and `reset()`; `start(rec)` is called at the switch
        with the present cycle record, so it can start from where the robot is (bumpless)."""
        return self.submit(Request("reference", lambda rec: self.reference.switch(rec, source),
                                   what or f"follow {type(source).__name__}"), supersede=True)

    def request_swap(self, cfg: ControllerConfig, what: str = "") -> Request:
        """Build (off the control thread) and queue a controller; it switches at the next cycle
        boundary, or the request is dropped (faulted, stopped, superseded): wait on it for the answer."""
        return self.submit(self.slot.request(cfg, self.estimate, self.writer.tau, what), supersede=True)

    def call_in_loop(self, fn: Callable[[], Any]) -> Future:
        """Run fn in the control thread at the next cycle boundary (reset, anything that sends).
        A caller that gives up cancels the future: a cancelled call is never run."""
        fut: Future = Future()
        self._calls.append((fn, fut))
        return fut

    def submit(self, req: Request, supersede: bool = False) -> Request:
        """Queue a request for the next cycle boundary (cdr_rt.rt.requests); refused at once if the
        loop is faulted or not running, so a "no" is never applied later."""
        why = self.refusal()
        if why is not None:
            req.drop(why)
            return req
        self.inbox.put(req, supersede)
        if self.refusal() is not None:          # faulted meanwhile: the loop may not see it pending
            self.inbox.drop_all(f"the loop is {self.refusal()}")
        return req

    def refusal(self) -> str | None:
        """Why a request would be refused now, or None."""
        f = self.safety.fault
        if f is not None:
            return f"faulted ({f.cause}); `cdr-rt reset-fault` first"
        if self._state is not LoopState.RUNNING:
            return f"{self._state.value}, not running"
        return None

    def _serve_calls(self) -> None:
        while self._calls:
            fn, fut = self._calls.pop(0)
            if not fut.set_running_or_notify_cancel():
                continue                          # its caller gave up: it never runs
            try:
                fut.set_result(fn())
            except Exception as exc:  # the caller gets the error; the loop goes on
                fut.set_exception(exc)
        # a request may have blocked (a reset's bring-up): continue the schedule from now
        self.scheduler.resume(self.rec.k)

    def _apply(self, rec: CycleRecord, kinds: tuple[str, ...]) -> None:
        for req in self.inbox.take(kinds):
            req.run(rec)

    # ------------------------------------------------------------------ one cycle
    def cycle(self) -> None:
        if self._calls:
            self._serve_calls()
        rec, sched = self.rec, self.scheduler
        sched.wait(rec)                                            # schedule
        t_read = self.recorder.started()
        self.reader.read(rec, wait=sched.feedback_due and self.safety.fault is None)   # read
        if sched.aligns:
            sched.realign(rec, self.reader)
        self.supervisor.check(rec)                                 # supervise
        t_est = time.perf_counter()
        self.estimate.update(rec, self.writer.tau)                 # estimate
        tau = self._control(rec)                                   # reference, control, safety
        t_write = time.perf_counter()
        self.writer.write(rec, tau)                                # write
        self.recorder.record(rec, t_read, t_est, t_write, self._state is LoopState.RUNNING)   # record
        rec.k += 1

    def _control(self, rec: CycleRecord) -> np.ndarray | None:
        """The reference (checked against the state), the law's torque (checked and limited), or,
        with a fault latched, the safe state's. Each safety check is one compiled verdict; only a
        hit is diagnosed into a Fault."""
        safety = self.safety
        tau: np.ndarray | None = None
        if safety.fault is None:
            if self.inbox.pending:
                self._apply(rec, REFERENCE_REQUESTS)
            ref = self.reference.sample(rec)
            rec.ref = safety.check_reference(rec.q, rec.qd, ref, rec.k, rec.t)
        if safety.fault is None:
            if self.inbox.pending:
                self._apply(rec, CONTROLLER_REQUESTS)
            sched = self.scheduler
            off = sched.stamp_offset                               # at the instant the torque acts
            q_law, ref_law = self.estimate.law_inputs(rec, self.clock.now() + off, sched.t_clock(rec) + off)
            ctrl = self.slot.ctrl
            tau_cmd = self.slot.control(rec, q_law, ref_law, self.writer.tau)
            safety.check_controller(ctrl, rec.k, rec.t)
            tau = safety.limit_torque(tau_cmd, rec.k, rec.t)
        if safety.fault is not None:
            if self.inbox.pending:               # nothing asked before the fault is applied after it
                self.inbox.drop_all(f"the loop faulted ({safety.fault.cause})")
            tau = self.faults.react(safety.fault, rec, self._latched)
        return tau

    def _latched(self, fault: Fault) -> None:
        """The cycle that latched a fault, after its safe state started."""
        if self._state is not LoopState.FAULTED:
            self._to(LoopState.FAULTED)
        self._notify(fault)

    def _notify(self, fault: Fault) -> None:
        """A fault latched and its safe state started: the black box keeps this cycle's window,
        the listeners (the daemon) hear of it."""
        self.recorder.freeze = True
        for cb in self.faults.on_fault:
            cb(fault)

    def _write(self, tau: np.ndarray) -> None:
        """Send tau now (the write stage's frames, without the bookkeeping of a cycle)."""
        self.writer.send(tau, self.rec.woke)

    def _cycle_failed(self, exc: Exception) -> None:
        """A cycle raised (a bug, a driver that should not raise): latch a fault, reach the safe
        state, keep the thread alive so the daemon still answers and a reset is possible."""
        self.ratelog("cycle_error", self.clock.now(), logging.ERROR, "control cycle %d raised %s: %s",
                     self.rec.k, type(exc).__name__, exc, exc_info=True)
        self.safety.trip(INTERNAL_ERROR, None, f"the control cycle raised {type(exc).__name__}: {exc}",
                         self.rec.k, self.rec.k * self.T)
        if self.faults.fail_safe(self.rec):
            self._notify(cast(Fault, self.safety.fault))   # just tripped
        if self._state is not LoopState.STOPPED:
            self._state = LoopState.FAULTED

    # ------------------------------------------------------------------ running
    def run(self, cycles: int | None = None, duration: float | None = None) -> None:
        """Run until stopped, for a number of cycles, or for a duration of loop time."""
        if duration is not None:
            cycles = int(round(duration / self.T))
        self.rt_reports = apply_rt_settings(self.run_cfg.loop)
        for r in self.rt_reports:
            (log.info if r.applied else log.warning)("real-time setting %s", r)
        # Enable the drives only now, after the settings (gc.collect takes milliseconds), and
        # start commanding in the same breath: an enabled drive left without commands falls
        # (gravity) or trips its own watchdog.
        if self._state is LoopState.CONFIGURED:
            self.start()
        if self._state is LoopState.ENABLED:
            self.begin()
        else:
            self.scheduler.resume(self.rec.k)
        try:
            end = None if cycles is None else self.rec.k + cycles
            while not self._stop.is_set() and (end is None or self.rec.k < end):
                k = self.rec.k
                try:
                    self.cycle()
                except Exception as exc:
                    self._cycle_failed(exc)
                    if self.rec.k == k:
                        self.rec.k += 1
        finally:
            restore_rt_settings(self.run_cfg.loop)

    # ------------------------------------------------------------------ what the daemon shows
    def t_clock(self, rec: CycleRecord) -> float:
        return self.scheduler.t_clock(rec)

    def tracking(self) -> dict[str, Any]:
        return self.recorder.tracking.summary()

    def reference_status(self) -> dict[str, Any]:
        """What the loop tracks: the transition to the motion, the motion (on its own clock), a
        hold, or an operator's source."""
        return self.reference.status(self.rec.t)

    def status(self) -> dict[str, Any]:
        return loop_status(self)


__all__ = ["ControlLoop", "LoopState"]
