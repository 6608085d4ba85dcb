"""The fixed-rate control loop: wait -> read -> estimate -> control -> safety -> write -> record.

The same code runs on hardware and on the simulator; only the buses and the clock differ
(`cdr_rt.rt.timing.WallClock`, or `sim_bus.world.LockstepClock`). The loop sees drivers only
through their interface and never a protocol's bytes. Each stage is its own object with one
job (cdr_rt.rt.pacing, .reading, .estimate, the controller, .safety, the write below, the
record stage below) and passes one preallocated `CycleRecord` on.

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
import math
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any, cast

import numpy as np

from cdr_rt.config import ControllerConfig, RunConfig
from cdr_rt.controllers import REGISTRY, Controller, Measurement, make_controller
from cdr_rt.controllers.lean import LeanController, lean
from cdr_rt.estimation import compiled
from cdr_rt.reference.join import HoldMeasured, Joined
from cdr_rt.reference.setpoints import Limits
from cdr_rt.reference.trajectory import Trajectory
from cdr_rt.rt.blackbox import BlackBox
from cdr_rt.rt.estimate import EstimateStage
from cdr_rt.rt.interfaces import Clock, Monitor, ReferenceSource, Session
from cdr_rt.rt.pacing import OverrunMonitor, Pacer
from cdr_rt.rt.reactions import Reaction, reaction_for
from cdr_rt.rt.read import POLL_S, Reader
from cdr_rt.rt.record import CycleRecord
from cdr_rt.rt.requests import Inbox, Request
from cdr_rt.rt.safety import INTERNAL_ERROR, Fault, Safety
from cdr_rt.rt.telemetry import Ring
from cdr_rt.rt.timing import LoopStats, apply_rt_settings, restore_rt_settings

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


class RateLimitedLog:
    """At most one record per `interval` seconds per key; counts what it suppressed."""

    def __init__(self, interval: float = 1.0):
        self.interval = interval
        self._last: dict[str, float] = {}
        self.suppressed: dict[str, int] = {}

    def __call__(self, key: str, now: float, level: int, msg: str, *args, exc_info: bool = False) -> None:
        last = self._last.get(key, -math.inf)
        if now - last >= self.interval:
            n = self.suppressed.pop(key, 0)
            log.log(level, msg + (f" ({n} similar suppressed)" if n else ""), *args, exc_info=exc_info)
            self._last[key] = now
        else:
            self.suppressed[key] = self.suppressed.get(key, 0) + 1


class ControlLoop:
    """One robot's control loop. Lifecycle: start() (bring-up, enable) -> run()/cycle() -> stop()."""

    def __init__(self, run: RunConfig, buses: dict, drivers: list, clock: Clock, session: Session,
                 ring_capacity: int = 8192):
        self.run_cfg = run
        self.buses = buses
        self.drivers = drivers
        self.clock = clock
        self.session = session
        lc = run.loop
        self.T = lc.period
        self.n = run.n_joints
        self.safety = Safety(run.robot.joints, run.safety, self.T, fast=lc.lean)
        self.stats = LoopStats()
        self.overruns = OverrunMonitor(lc.overrun_warn_rate, lc.overrun_warn_streak)
        self.ring = Ring(self.n, ring_capacity)
        # the run's motion (the case, or a hold of the measured pose) and what the loop samples:
        # the motion joined from the measured state at each begin, or an operator's source
        self.motion: ReferenceSource = HoldMeasured(self.n) if run.case.reference.type == "hold_measured" \
            else Trajectory(run.case.reference, self.n, self.T)
        self.traj: ReferenceSource = self.motion
        sp = run.setpoints
        self.join_limits = Limits.of(run.robot.joints, sp)
        self.join_tolerance = (math.radians(sp.join_tolerance_deg), math.radians(sp.join_tolerance_deg_s))
        self.t_begin = 0.0                       # loop time the motion last started (metrics after 1 s count from it)
        self.ref_t0 = 0.0                        # the reference is sampled at rec.t - ref_t0 (the motion's clock)
        self._joining: Joined | None = None      # the transition from the measured state, while it runs
        self._begun = False
        # Drives whose sample is one period old when read (the SYNC / command that applies the
        # torque samples the encoder) show a torque one call later: the TDE pairs across it.
        self.feedback_delay = max((d.feedback_delay for d in drivers), default=0)
        self.controller_cfg = run.controller
        self.ctrl: Controller | LeanController = self._make(run.controller)
        self.rec = CycleRecord(self.n, self.T)
        self.pacer = Pacer(clock, self.T, lc.overrun_policy, self.stats, self.overruns,
                           read_offset=lc.read_offset * self.T)
        self.reader = Reader(buses, drivers, clock, lc.read_wait * self.T)
        self._sync_align = lc.sync_align
        self._drive_timed_feedback = any(d.feedback_on_drive_timer for d in drivers)
        self._telemetry_names: tuple = (None, None, None, None)
        self.estimate = EstimateStage(run.controller.estimation, self.T, self.n, self.ctrl.p.get("mbar"),
                                      torque_lag=self.feedback_delay,
                                      acts_at_sync=lc.sync == "periodic" and any(d.needs_sync for d in drivers))
        self.tau = np.zeros(self.n)              # torque sent last cycle (after safety)
        self._state = LoopState.CONFIGURED
        self.reaction: Reaction | None = None
        self.safe_since_cycle: int | None = None
        self._fault_cycle: int | None = None
        self.inbox = Inbox()                     # swaps, reference switches, setpoints (cdr_rt.rt.requests)
        self._calls: list[tuple[Callable[[], Any], Future]] = []     # reset and other blocking calls
        # what happened in the control thread that a record should hold (kind, detail, data): the
        # daemon's supervisor takes them off this thread and records them
        self.events: collections.deque = collections.deque(maxlen=1000)
        self.swaps = 0
        self.swap_cycle: int | None = None
        self._stop = threading.Event()
        self.rt_reports: list = []
        self.ratelog = RateLimitedLog(1.0)
        self.on_fault: list[Callable[[Fault], None]] = []
        # the tracking metric: each fresh sample against the reference at the sample's own instant
        # (_judge); per joint, as a joint's samples may be missing from a cycle
        self.err_sum2, self.err_sum2_after = np.zeros(self.n), np.zeros(self.n)
        self.err_max, self.err_max_after = np.zeros(self.n), np.zeros(self.n)
        self.err_n, self.err_n_after = np.zeros(self.n, dtype=np.int64), np.zeros(self.n, dtype=np.int64)
        self._e = np.zeros(self.n)
        self._prev_ref = np.zeros((3, self.n))   # the last cycle's reference (q, dq, ddq) and its time
        self._prev_t = -math.inf
        # frames carry stamps of a clock of their own (python-can's: the epoch) where the loop's clock
        # is the monotonic one: stamp = loop clock + stamp_offset
        self._stamp_offset_of: Callable[[], float] | None = getattr(clock, "stamp_offset", None)
        self.stamp_offset = 0.0
        # (wake delay [s], max |e| over the next second [rad], t)
        self.longest_wake_error: tuple[float, float, float] | None = None
        self._after_stall: tuple[float, float, int] | None = None
        self.sync_start: float | None = None
        self._remote_sync: list = []             # buses whose SYNC producer runs on a clock of its own
        self._bus_joints = [(io, [(self.drivers.index(d), d) for d in io.drivers]) for io in buses.values()]
        self._nan = np.full(self.n, np.nan)
        self.ios = list(buses.values())
        self.blackbox = BlackBox([j.name for j in run.robot.joints], list(buses), self.T,
                                 deadlines=[d.drive_timeout().seconds for d in drivers],
                                 joint_bus=[list(buses).index(j.bus) for j in run.robot.joints])
        self.black_boxes: list[tuple[Fault, np.ndarray]] = []     # one frozen window per fault (the last 10)
        self._freeze = False
        self._sent = self.blackbox.frames_out
        # simulated robots that do work in this thread when it reads (sim_bus's in-process pump):
        # that work is the drives' and the plant's, not the host's, and the statistics keep it apart
        sims = (getattr(io.bus, "simulator", None) for io in self.ios)
        self._sims = list({id(s): s for s in sims if s is not None and hasattr(s, "pumped_s")}.values())
        # supervisors beyond the drivers' own: each has check(rec) -> [(cause, joint, detail, values)]
        # and status() -> dict (cdr_rt.rt.supervision)
        self.monitors: list[Monitor] = []
        self._judge = _judge
        self._judge(self.rec.q, self.rec.stamp, 0.0, False, self.rec.ref.q, self.rec.ref.dq, self.rec.ref.ddq,
                    self._prev_ref.copy(), math.inf, self.rec.fresh, False, False, self._e, self.err_sum2.copy(),
                    self.err_max.copy(), self.err_n.copy(), self.err_sum2.copy(), self.err_max.copy(),
                    self.err_n.copy())        # compile (or load) it now, not in the first cycle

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

    # compatibility views of the newest cycle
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
    def read_wait(self) -> float:
        return self.reader.read_wait

    @read_wait.setter
    def read_wait(self, v: float) -> None:
        self.reader.read_wait = v

    @property
    def extrapolated(self) -> int:
        return self.estimate.extrapolated

    @property
    def gain_name(self) -> str | None:
        return self.ctrl.adaptive_gain

    # ------------------------------------------------------------------ lifecycle
    def _make(self, cfg: ControllerConfig) -> Controller | LeanController:
        """The controller for cfg, on the lean path (one compiled call per cycle) where it has one."""
        ctrl = make_controller(cfg, self.T, torque_lag=self.feedback_delay)
        return lean(ctrl, self.n) if self.run_cfg.loop.lean else ctrl

    def start(self) -> None:
        """Bring up and enable the drives with zero torque (the SYNC producer runs from here on)."""
        self._start_sync()
        self.session.bring_up(self.drivers)
        self._to(LoopState.ENABLED)

    def _start_sync(self) -> None:
        """The SYNC producer (loop.sync: periodic), independent of this thread; its first SYNC
        anchors the schedule. Where it runs on a clock of its own (socketcand's broadcast manager
        in the server), the drives' feedback does. loop.sync: loop sends one SYNC per cycle after
        the commands."""
        if self.run_cfg.loop.sync != "periodic":
            return
        now = self.clock.now()
        started = [io for io in self.buses.values() if io.sync_task is None]
        starts = [s for s in (io.start_sync(self.T, now) for io in started) if s is not None]
        if starts:
            self.sync_start = min(starts)
        self._remote_sync = [io for io in self.buses.values() if io.sync_task is not None and not io.sync_phase_known]

    @property
    def schedule(self) -> str:
        """What times the cycle: a periodic SYNC, a drive's own feedback timer, or the loop itself."""
        if not self.pacer.synced:
            return "loop"
        return "periodic" if self.sync_start is not None or self._remote_sync else "drive timer"

    PHASE_PERIODS = 8      # feedback arrivals watched for the phase of a drive's (or a server's) timer

    def _feedback_phase(self) -> float | None:
        """Feedback on a timer the loop neither runs nor knows (ODrive's encoder estimates on the
        drive's own timer; CiA 402 TPDOs after a SYNC produced by a socketcand server): the
        host-clock phase of its frames' arrival, the earliest over PHASE_PERIODS periods (a frame
        delayed in transit or a late poll only ever makes an arrival later). The schedule is
        anchored read_offset after that phase, as after a SYNC: each read then finds the newest
        sample a fixed fraction of a period old. Unanchored (a host-timed schedule at an arbitrary
        phase), the deadline can sit on the drive's timer, and the wake's jitter decides from cycle
        to cycle whether this period's sample or the last one's is read: measured in real time on
        the ODrive robot, RMS after 1 s 0.67-0.95 deg (0.037 in lockstep).
        The drive's crystal is not the host's: its phase drifts (tens of ppm on real drives), which
        the bounded read wait and the SYNC-count realignment absorb without re-anchoring (measured at
        +-200 ppm in lockstep: tests/test_timing_emulation.py, plant.drive_clock_ppm)."""
        remote = {id(io) for io in self._remote_sync}
        found = next(((io, d) for io in self.buses.values() for d in io.drivers
                      if d.feedback_on_drive_timer or id(io) in remote), None)
        if found is None:
            return None
        io, d = found
        seen = d.feedback.frames
        clock, T = self.clock, self.T
        until = clock.now() + 3 * T
        first: float | None = None
        phase = 0.0
        while clock.now() < until:
            io.receive(POLL_S, clock.now())
            if d.feedback.frames == seen:
                continue
            seen = d.feedback.frames
            t = clock.now()
            if first is None:
                first, phase = t, t
                until = t + self.PHASE_PERIODS * T
            else:                 # the same instant of the timer's period, one or more periods on
                phase = min(phase, t - round((t - first) / T) * T)
        if first is None:
            log.warning("no feedback frame from %s within 3 periods: the schedule is not anchored to its timer",
                        d.joint)
            return None
        return phase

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
        start = self.sync_start
        if start is None and (self._drive_timed_feedback or self._remote_sync):
            start = self._feedback_phase()
            now = self.clock.now()
        k = rec.k if self._begun else 0
        self._begun = True
        for monitor in self.monitors:     # k goes on across a reset: the monitors are told it restarts
            monitor.reset()
        self.pacer.anchor(now, start, k)
        rec.k, rec.t = k, k * self.T
        self.t_begin = rec.t
        self._start_reference(rec, q, v)
        rec.ref = self.safety.clamp_reference(self.traj.sample(rec.t - self.ref_t0))
        self._prev_t = -math.inf                 # the metric's reference history restarts here
        if self._stamp_offset_of is not None:
            self.stamp_offset = self._stamp_offset_of()
        self.tau[:] = 0.0
        rec.tau[:] = 0.0
        self.ctrl.reset(Measurement(q, rec.qd, rec.qdd, self.tau.copy()), rec.ref, self.tau.copy())
        self._to(LoopState.RUNNING)

    def _start_reference(self, rec: CycleRecord, q: np.ndarray, v: np.ndarray) -> None:
        """From the measured state: the run's motion joined over a transition, a hold of the pose,
        or (an operator's source: setpoints, a trajectory) that source's own restart, which holds
        where the robot is until it is told more (it never resumes a command given before a fault)."""
        src = self.traj
        self._joining, self.ref_t0 = None, 0.0
        if src is not self.motion and not isinstance(src, (Joined, HoldMeasured)):
            rec.qd[:] = v                        # the operator's source restarts from the measured state
            src.reset()
            rec.qd[:] = 0.0
            self._event("reference", f"{type(src).__name__} restarted at the measured pose {_deg(q)} deg",
                        {"q_deg": np.degrees(q).tolist()})
            return
        if isinstance(self.motion, HoldMeasured):
            self.motion.hold(q)
            self.traj = self.motion
            self._event("reference", f"holding the measured pose {_deg(q)} deg", {"hold_deg": np.degrees(q).tolist()})
            return
        joined = Joined(self.motion, self.join_limits, self.T, self.join_tolerance,
                        name=f"case {self.run_cfg.case.name}")
        try:
            plan = joined.start(rec.t, q, v)
        except ValueError as exc:           # no transition within the limits: hold instead
            log.error("%s; holding the measured pose", exc)
            hold = HoldMeasured(self.n)
            hold.hold(q)
            self.traj = hold
            self._event("reference", f"{exc}; holding the measured pose", {"hold_deg": np.degrees(q).tolist()})
            return
        if not plan["transition"]:
            self.traj, self.ref_t0 = self.motion, rec.t
            return
        self.traj, self._joining = joined, joined
        self.t_begin = joined.t_join            # "after 1 s" of the motion, as in a study
        self._event("transition", f"from {_deg(q)} deg to the {joined.name}'s start {_deg(joined.q_to)} deg "
                    f"over {plan['duration_s']:.3f} s; the case's clock starts at the join", plan)
        log.info("reference: a %.3f s transition from %s deg to the %s's start, then the case",
                 plan["duration_s"], _deg(q), joined.name)

    def _joined(self, rec: CycleRecord) -> None:
        """The transition ended: the motion from its t = 0, on the loop's grid."""
        joined = self._joining
        assert joined is not None               # called only while a transition runs
        self._joining = None
        self.traj, self.ref_t0 = self.motion, joined.t_join
        self._event("joined", f"the {joined.name} starts at t = {joined.t_join:.3f} s", {"t_join": joined.t_join})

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
            for io in self.buses.values():
                io.stop_sync()
            self._to(LoopState.STOPPED)

    def request_stop(self) -> None:
        self._stop.set()

    # ------------------------------------------------------------------ requests from other threads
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
        self.pacer.resume(self.rec.k)

    def _apply(self, rec: CycleRecord, kinds: tuple[str, ...]) -> None:
        for req in self.inbox.take(kinds):
            req.run(rec)

    # ------------------------------------------------------------------ one cycle
    def cycle(self) -> None:
        if self._calls:
            self._serve_calls()
        rec = self.rec
        self.pacer.wait(rec)                                       # wait
        sims = self._sims
        sim0 = sum(s.pumped_s for s in sims) if sims else 0.0
        t_read = time.perf_counter()
        # wait (bounded) for feedback where it may be just about due: read_offset after a SYNC, or a
        # drive's own timer (ODrive) whose phase may sit at the deadline, where without a wait every
        # other cycle would find nothing fresh and the next one two samples. A reply to last
        # cycle's command (MIT) that is not there now will not be there in a fraction of a period.
        self.reader.read(rec, wait=(self.pacer.synced or self._drive_timed_feedback) and self.safety.fault is None)
        if self.pacer.synced and self._sync_align:
            ahead = self.reader.sync_ahead(rec, self.T)
            if ahead:
                self.pacer.realign(rec, ahead)
        safety = self.safety
        safety.check_io(self.buses.values(), self.drivers, rec, self.run_cfg.safety.feedback_timeout_cycles)
        for monitor in self.monitors:        # supervision beyond the drivers' own (cdr_rt.rt.supervision)
            if safety.fault is not None:
                break
            for cause, joint, detail, values in monitor.check(rec):
                safety.trip(cause, joint, detail, rec.k, rec.t, **values)
        if self.run_cfg.loop.overrun_policy == "fault":
            safety.check_timing(self.stats.streak, self.run_cfg.loop.overrun_fault_after, rec)
        t_est = time.perf_counter()
        self.estimate.update(rec, self.tau)                        # estimate
        # the safety stage's common case (all within limits) is one compiled test on each side of
        # the law (Safety.state_ok, .torque_ok); anything else takes the stages that clamp and diagnose
        fast = safety.fast
        if safety.fault is None:                                   # control
            if self.inbox.pending:
                self._apply(rec, REFERENCE_REQUESTS)
            if self._joining is not None and rec.t >= self._joining.t_join - 0.5 * self.T:
                self._joined(rec)
            ref = self.traj.sample(rec.t - self.ref_t0)
            if not (fast and safety.state_ok(rec.q, rec.qd, ref)):
                ref = safety.clamp_reference(ref)
                safety.check_state(rec.q, rec.qd, ref, rec.k, rec.t)
            rec.ref = ref
        if safety.fault is None:
            if self.inbox.pending:
                self._apply(rec, CONTROLLER_REQUESTS)
            ctrl = self.ctrl
            off = self.stamp_offset                                # at the instant the torque acts
            q_law, ref_law = self.estimate.law_inputs(rec, self.clock.now() + off, self.t_clock(rec) + off)
            rec.tau_cmd[:] = ctrl.update(Measurement(q_law, rec.qd, rec.qdd, self.tau, rec.hold), ref_law)
            tau: np.ndarray | None = safety.torque_ok(ctrl, rec.tau_cmd) \
                if fast and type(ctrl) is LeanController else None
            if tau is None:                                        # safety
                safety.check_controller(ctrl, rec.k, rec.t)
                tau = safety.limit_torque(rec.tau_cmd, rec.k, rec.t)
        if safety.fault is not None:
            if self.inbox.pending:               # nothing asked before the fault is applied after it
                self.inbox.drop_all(f"the loop faulted ({safety.fault.cause})")
            tau = self._react(rec)
        t_write = time.perf_counter()
        if tau is not None:                                        # write
            self._write(tau)
            self.tau[:] = tau
            rec.tau[:] = tau
        else:
            self.tau[:] = 0.0
            rec.tau[:] = 0.0
        # the master heartbeat the drives' consumers watch comes from this thread, faulted or not:
        # a frozen or killed loop stops it, a running one keeps the drives from timing out
        self.session.send_heartbeats()
        t_end = time.perf_counter()
        rec.read_s, rec.compute_s, rec.write_s, rec.cycle_s = t_est - t_read, t_write - t_est, t_end - t_write, \
            t_end - t_read
        rec.sim_s = sum(s.pumped_s for s in sims) - sim0 if sims else 0.0
        self._record(rec)                                          # record
        rec.k += 1

    def _write(self, tau: np.ndarray) -> None:
        taus = tau.tolist()
        sent = self._sent
        for b, (io, joints) in enumerate(self._bus_joints):
            frames = [m for i, d in joints for m in d.command(taus[i])]
            sent[b] = len(frames)
            if not io.send(frames):
                self.ratelog("send", self.rec.woke, logging.ERROR, "bus %s: send failed: %s", io.name, io.last_error)
            io.sync()

    def _react(self, rec: CycleRecord) -> np.ndarray | None:
        """The configured safe state, started once in the cycle that latched the fault."""
        fault = self.safety.fault
        assert fault is not None                 # called only with a latched fault
        if self.reaction is None:
            self._fault_cycle = rec.k
            self.reaction = reaction_for(self.run_cfg.safety.reaction, fault.cause, rec.finite)
            self.reaction.start(self, rec)
            if self._state is not LoopState.FAULTED:
                self._to(LoopState.FAULTED)
            self._freeze = True
            for cb in self.on_fault:
                cb(fault)
        return self.reaction.torque(self, rec)

    def _cycle_failed(self, exc: Exception) -> None:
        """A cycle raised (a bug, a driver that should not raise): latch a fault, reach the safe
        state, keep the thread alive so the daemon still answers and a reset is possible."""
        self.ratelog("cycle_error", self.clock.now(), logging.ERROR, "control cycle %d raised %s: %s",
                     self.rec.k, type(exc).__name__, exc, exc_info=True)
        self.safety.trip(INTERNAL_ERROR, None, f"the control cycle raised {type(exc).__name__}: {exc}",
                         self.rec.k, self.rec.k * self.T)
        if self.reaction is None or self.reaction.commands:
            try:
                self.reaction = reaction_for("disable", INTERNAL_ERROR, False)
                self._fault_cycle = self.rec.k
                self.reaction.start(self, self.rec)
            except Exception:  # best effort: the drives' own watchdogs are the last line
                log.exception("safe state after a failed cycle")
            self._freeze = True
            for cb in self.on_fault:
                cb(cast(Fault, self.safety.fault))   # just tripped
        if self._state is not LoopState.STOPPED:
            self._state = LoopState.FAULTED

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
        self._start_sync()
        if (self.reaction is not None and not self.reaction.commands) or not all(d.enabled for d in self.drivers):
            self.session.bring_up(self.drivers)
        self.safety.reset()
        self.reaction = None
        self._fault_cycle = self.safe_since_cycle = None
        self.ctrl = self._make(self.controller_cfg)
        self.stats.streak = 0
        self._to(LoopState.ENABLED)
        self.begin()
        log.warning("fault %s reset; motion resumes from the measured position", cause)
        return f"reset {cause}"

    # ------------------------------------------------------------------ references
    def set_reference(self, source: ReferenceSource, what: str = "") -> Request:
        """Follow another reference source (setpoints, a trajectory file) from the next cycle
        boundary; the request is applied there, or dropped (faulted, stopped, superseded). A
        source has `sample(t) -> Reference` and `reset()`; `start(rec)` is called at the switch
        with the present cycle record, so it can start from where the robot is (bumpless)."""
        return self.submit(Request("reference", lambda rec: self._switch_reference(rec, source),
                                   what or f"follow {type(source).__name__}"), supersede=True)

    def _switch_reference(self, rec: CycleRecord, source: ReferenceSource) -> dict:
        start = getattr(source, "start", None)
        if start is not None:
            start(rec)
        self.traj, self.ref_t0, self._joining = source, 0.0, None
        log.info("reference source: %s from t=%.3f s", type(source).__name__, rec.t)
        return {"source": type(source).__name__, "t": rec.t}

    # ------------------------------------------------------------------ swaps
    def request_swap(self, cfg: ControllerConfig, what: str = "") -> Request:
        """Build (off the control thread) and queue a controller; it switches at the next cycle
        boundary, or the request is dropped (faulted, stopped, superseded): wait on it for the answer."""
        if cfg.type not in REGISTRY:
            raise ValueError(f"unknown controller type {cfg.type!r}")
        ctrl = self._make(cfg)
        return self.submit(Request("swap", lambda rec: self._swap(rec, cfg, ctrl), what or f"swap to {cfg.type}"),
                           supersede=True)

    def _swap(self, rec: CycleRecord, cfg: ControllerConfig, ctrl: Controller | LeanController) -> dict:
        if cfg.estimation != self.controller_cfg.estimation:
            self.estimate.rebuild(cfg.estimation, ctrl.p.get("mbar"), rec)
        # Bumpless: the new controller starts from the measured state and the last torque.
        ctrl.reset(Measurement(rec.q, rec.qd, rec.qdd, self.tau), rec.ref, self.tau)
        self.ctrl, self.controller_cfg = ctrl, cfg
        self.swaps += 1
        self.swap_cycle = rec.k
        log.info("controller swapped to %s at cycle %d", cfg.type, rec.k)
        return {"controller": cfg.type}

    # ------------------------------------------------------------------ record stage
    def t_clock(self, rec: CycleRecord) -> float:
        """The loop clock's instant of the cycle's time rec.t (at which the reference is sampled):
        its deadline, or on a schedule anchored to a SYNC or a drive's timer, that SYNC (the
        deadline is read_offset after it)."""
        return rec.deadline - (self.pacer.read_offset if self.pacer.synced else 0.0)

    def _record(self, rec: CycleRecord) -> None:
        st = self.stats
        st.hist["read"].add(rec.read_s)
        st.hist["compute"].add(rec.compute_s)
        st.hist["write"].add(rec.write_s)
        st.hist["cycle"].add(rec.cycle_s)
        st.hist["sim"].add(rec.sim_s)
        st.hist["host_cycle"].add(rec.cycle_s - rec.sim_s)
        st.cycles += 1
        e = self._error(rec)
        self._telemetry(rec, e)
        bb = self.blackbox
        for b, io in enumerate(self.ios):
            bb.received[b] = io.received
        handled = bb.handled
        for j, d in enumerate(self.drivers):
            handled[j] = d.feedback.stamp
        bb.write(rec)
        if self._freeze:                        # the cycle that latched a fault: keep its window
            self._freeze = False
            f = self.safety.fault
            if f is not None:
                self.black_boxes = [*self.black_boxes[-9:], (f, self.blackbox.freeze())]
                self._event("black_box", str(f), {"cause": f.cause})

    def _error(self, rec: CycleRecord) -> np.ndarray:
        """The tracking error of the cycle's samples, each against the reference at its own instant,
        and (running) the metrics of the fresh ones.

        A sample of the periodic SYNC the schedule is anchored to (CiA 402) belongs to its SYNC's
        cycle (Reader.sync_ahead relabels a read that ran past the next one), exactly; its frame's
        receive stamp is later by the transit. Every other sample is as old as its stamp says: an
        MIT reply holds the state when the previous command arrived, about a period before the
        cycle's time less the previous cycle's wake delay and compute time; a drive's timer (ODrive)
        drifts on its own crystal away from the phase the schedule was anchored to. Judged at the
        cycle's time, the wall clock's jitter in that instant would count as tracking error (0.3 ms
        at 31 deg/s is 0.009 deg). The reference at the sample's instant is carried from the nearer of this
        cycle's and the last cycle's reference by its own derivatives (second order:
        cdr_rt.estimation.predict.lead_reference's rule), so no reference source is asked for
        another instant."""
        running = self._state is LoopState.RUNNING
        stamped = not self.estimate.acts_at_sync
        base = self.t_clock(rec) + self.stamp_offset if stamped else 0.0
        ref = rec.ref
        worst = self._judge(rec.q, self.estimate.last_stamp, base, stamped, ref.q, ref.dq, ref.ddq,
                            self._prev_ref, rec.t - self._prev_t, rec.fresh, running,
                            running and rec.t - self.t_begin >= 1.0, self._e,
                            self.err_sum2, self.err_max, self.err_n,
                            self.err_sum2_after, self.err_max_after, self.err_n_after)
        self._prev_t = rec.t
        if running:
            self._stall_error(rec, worst)
        if self._stamp_offset_of is not None and not rec.k & 1023:   # a stepped system time, once a second
            self.stamp_offset = self._stamp_offset_of()
        return self._e

    def _stall_error(self, rec: CycleRecord, worst_now: float) -> None:
        # the error a long wake delay caused: the largest |e| in the second after it
        if rec.wake_delay > 2 * self.T and (self.longest_wake_error is None
                                             or rec.wake_delay > self.longest_wake_error[0]):
            self._after_stall = (rec.wake_delay, 0.0, rec.k)
        if self._after_stall is not None:
            late, worst, k0 = self._after_stall
            worst = max(worst, worst_now)
            self._after_stall = (late, worst, k0)
            if self.longest_wake_error is None or late >= self.longest_wake_error[0]:
                self.longest_wake_error = (late, worst, k0 * self.T)
            if rec.k - k0 > int(1.0 / self.T):
                self._after_stall = None

    def tracking(self) -> dict[str, Any]:
        deg = 180.0 / math.pi
        out: dict[str, Any] = {
            "rms_deg": (np.sqrt(self.err_sum2 / np.maximum(self.err_n, 1)) * deg).tolist(),
            "max_deg": (self.err_max * deg).tolist(),
            "rms_deg_after_1s": (np.sqrt(self.err_sum2_after / np.maximum(self.err_n_after, 1)) * deg).tolist(),
            "max_deg_after_1s": (self.err_max_after * deg).tolist()}
        w = self.longest_wake_error
        out["longest_wake"] = None if w is None else {"delay_s": w[0], "max_error_deg_after": w[1] * deg,
                                                      "at_s": w[2]}
        return out

    def _telemetry(self, rec: CycleRecord, e: np.ndarray) -> None:
        n = self.n
        row = self.ring.row()
        c = self.ctrl
        if self._telemetry_names[0] is not c:      # the controller's declared internals, once per controller
            self._telemetry_names = (c, c.sliding_variable, c.adaptive_gain, c.tde_estimate)
        _, s_name, g_name, n_name = self._telemetry_names
        internals = c.internals
        nan = self._nan
        np.concatenate((rec.q, rec.qd, rec.ref.q, e, rec.tau_cmd, rec.tau,
                        internals.get(s_name, nan) if s_name else nan,
                        internals.get(g_name, nan) if g_name else nan,
                        internals.get(n_name, nan) if n_name else nan), out=row[2:2 + 9 * n])
        b = 2 + 9 * n
        row[0], row[1] = rec.t, rec.k
        foreign = 0
        for io in self.ios:
            foreign += io.foreign
        row[b:b + 8] = (rec.wake_delay, rec.read_s, rec.compute_s, rec.write_s, rec.cycle_s,
                        0.0 if self.safety.fault is None else 1.0, float(self.safety.clamped_total), float(foreign))
        self.ring.commit()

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
            self.pacer.resume(self.rec.k)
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

    def reference_status(self) -> dict[str, Any]:
        """What the loop tracks: the transition to the motion, the motion (on its own clock), a
        hold, or an operator's source."""
        t = self.rec.t
        if self._joining is not None:
            return self._joining.status(t)
        src = self.traj
        if src is self.motion and not isinstance(src, HoldMeasured):
            return {"source": f"case {self.run_cfg.case.name}", "joining": False, "motion_time_s": t - self.ref_t0}
        sub = getattr(src, "status", None)
        return sub() if sub is not None else {"source": type(src).__name__}

    def status(self) -> dict[str, Any]:
        latest = self.ring.latest()
        s: dict[str, Any] = {"state": self._state.value, "cycle": self.rec.k, "time": self.rec.k * self.T,
             "controller": self.controller_cfg.type,
             "fault": None if self.safety.fault is None else self.safety.fault.as_dict(),
             "loop": {**self.stats.summary(), "overruns_detail": self.overruns.summary(),
                      "feedback_waits": self.reader.waited, "feedback_wait_timeouts": self.reader.wait_timeouts,
                      "reads_past_next_sync": self.reader.ahead, "sample_count_corrections": self.reader.relabelled,
                      "extrapolated": self.estimate.extrapolated, "reseeded": self.estimate.reseeded,
                      "sync": self.schedule},
             "safety": self.safety.counters(), "swaps": self.swaps, "reference": self.reference_status(),
             "monitors": {type(m).__name__: m.status() for m in self.monitors},
             "buses": {name: {"received": io.received, "foreign": io.foreign, "rejected": io.rejected,
                              "send_errors": io.send_errors, "error_frames": io.error_frames}
                       for name, io in self.buses.items()}}
        if latest is not None:
            idx = self.ring.index
            s["q_deg"] = [math.degrees(latest[idx[f"q{j}"]]) for j in range(self.n)]
            s["e_deg"] = [math.degrees(latest[idx[f"e{j}"]]) for j in range(self.n)]
            s["tau"] = [latest[idx[f"tau{j}"]] for j in range(self.n)]
            s["gain"] = [latest[idx[f"gain{j}"]] for j in range(self.n)]
        return s


@compiled
def _judge(q, stamps, base, stamped, ref_q, ref_dq, ref_ddq, prev, back, fresh, count, after, e,
           sum2, mx, cnt, sum2_after, mx_after, cnt_after):
    """ControlLoop._error, per joint, in one call: e = reference at the sample's instant - sample,
    the instant `stamps[j] - base` seconds from the cycle's time where `stamped` (else the cycle's
    time); the reference from this cycle's (ref_*) or, nearer, the last cycle's (`prev`, `back`
    seconds before). Accumulates the fresh samples' squares and maxima where `count` (and `after`);
    returns the largest |e| among them. Then `prev` holds this cycle's reference."""
    worst = 0.0
    for j in range(q.shape[0]):
        h = stamps[j] - base if stamped else 0.0
        if h == 0.0:
            r = ref_q[j]
        elif h < -0.5 * back:
            d = h + back
            r = prev[0, j] + d * prev[1, j] + 0.5 * d * d * prev[2, j]
        else:
            r = ref_q[j] + h * ref_dq[j] + 0.5 * h * h * ref_ddq[j]
        ej = r - q[j]
        e[j] = ej
        if count and fresh[j]:
            a = abs(ej)
            sum2[j] += ej * ej
            cnt[j] += 1
            if a > mx[j]:
                mx[j] = a
            if after:
                sum2_after[j] += ej * ej
                cnt_after[j] += 1
                if a > mx_after[j]:
                    mx_after[j] = a
            if a > worst:
                worst = a
    for j in range(q.shape[0]):
        prev[0, j] = ref_q[j]
        prev[1, j] = ref_dq[j]
        prev[2, j] = ref_ddq[j]
    return worst


def _deg(q: np.ndarray) -> str:
    return "/".join(f"{x:.2f}" for x in np.degrees(q))


__all__ = ["ControlLoop", "LoopState", "RateLimitedLog"]
