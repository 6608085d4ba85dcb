"""The lockstep runner: one scenario on one protocol's shipped run, the simulated world stepped by the
loop's own clock, with the injector, the bus spy and the drives' watch on it."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from cdr_rt.config import load_run
from cdr_rt.faults.scenarios import HARNESS_KINDS, SAFE_DRIVE, Scenario
from cdr_rt.faults.spy import TorqueSpy
from cdr_rt.protocols import protocol as bundle
from cdr_rt.service.launch import launch
from drivers.watchdogs import drive_timeouts
from sim_bus.faults import DriveWatch, FaultSpec, injector, is_safe


def lockstep_run(protocol: str, duration: float, overrides: dict | None = None):
    """The protocol's shipped run in lockstep, an overrun streak of 5 latching a fault."""
    return load_run(bundle(protocol).run_file(),
                    {"loop.clock": "lockstep", "case.duration": duration, "loop.overrun_policy": "fault",
                     "loop.overrun_fault_after": 5, **(overrides or {})})


class _ClockFault:
    """The harness's own faults, done to the loop's clock: every wake late from `start` on (cpu_hog),
    or one wake `stall` late while the plant runs on (host_freeze)."""

    def __init__(self, kind: str, params: dict, clock, start: float, T: float):
        self.kind, self.params, self.clock, self.start, self.T = kind, params, clock, start, T
        self.real_sleep = clock.sleep_until
        self.frozen = False

    def at(self, t: float) -> None:
        if t < self.start:
            return
        real_sleep, clock = self.real_sleep, self.clock
        if self.kind == "cpu_hog":
            clock.sleep_until = lambda d: real_sleep(d) + 1.5 * self.T  # every wake late
        elif self.kind == "host_freeze" and not self.frozen:
            self.frozen = True

            def late(d, stall=self.params["stall"]):
                clock.sleep_until = real_sleep
                return real_sleep(d + stall)
            clock.sleep_until = late


class _Observer:
    """What a run shows cycle by cycle: tracking error (fault-free, after 1 s, before any reset), the
    torque the drives apply from the fault on, the safe state's cycle, motion after it."""

    def __init__(self, loop, sim, start: float, judged_by_service: bool):
        self.loop, self.sim, self.start, self.by_service = loop, sim, start, judged_by_service
        self.s2, self.n = np.zeros(loop.n), 0
        self.tau_after = 0.0
        self.moved_after_safe = False
        self.safe_cycle: int | None = None

    def after_cycle(self, reset: str | None) -> None:
        loop, sim = self.loop, self.sim
        f = loop.safety.fault
        if self.safe_cycle is None and reset is None and loop.safe_since_cycle is not None:
            self.safe_cycle = loop.safe_since_cycle
        if f is None and loop.k * loop.T >= 1.0 and reset is None:
            e = loop.ref.q - sim.q
            self.s2 += e * e
            self.n += 1
        if sim.t >= self.start:
            self.tau_after = max(self.tau_after, float(np.max(np.abs([tw.joint_torque() for tw in sim.twins]))))
        if f is not None and reset is None and self.by_service:
            if loop.safe_since_cycle is not None and loop.k > loop.safe_since_cycle + 2:
                self.moved_after_safe |= not all(is_safe(tw) for tw in sim.twins)

    def rms_deg(self) -> list[float]:
        return np.degrees(np.sqrt(self.s2 / max(self.n, 1))).tolist()


def _reset(loop) -> str:
    try:
        return loop.reset_fault()
    except Exception as exc:  # reported in the row, judged as not running after it
        return f"reset failed: {type(exc).__name__}: {exc}"


def _cycles(loop, sim, sc: Scenario | None, obs: _Observer, clock_fault: _ClockFault | None,
            K: int) -> tuple[str | None, float | None]:
    """Run K cycles; an explicit reset at sc.reset_at. Returns (the reset's answer, its instant)."""
    reset: str | None = None
    reset_t = None
    for _ in range(K):
        t = sim.t            # the fault's start is simulated (world) time, as the injectors' is
        if clock_fault is not None:
            clock_fault.at(t)
        if sc is not None and sc.reset_at is not None and reset is None and sim.t >= sc.reset_at:
            reset_t = sim.t
            reset = _reset(loop)
        loop.cycle()
        obs.after_cycle(reset)
    return reset, reset_t


def _drives_truth(loop, watch: DriveWatch, start: float, reset_t: float | None) -> dict[str, Any]:
    """The drives' own truth: when each reached its safe state after the fault began, and whether
    any produced torque again before the explicit reset."""
    timeouts = [t_.seconds for t_ in drive_timeouts(loop.run_cfg.robot, loop.T)]
    safe_t = watch.safe_times(after=start)
    until = reset_t if reset_t is not None else math.inf
    return {"drive_timeouts_s": timeouts,
            "drive_safe_s": [None if s_ is None else s_ - start for s_ in safe_t],
            "reenabled_before_reset": any(
                e["t"] < until and safe_t[e["index"]] is not None and e["t"] > safe_t[e["index"]]
                for e in watch.enabled_after(start))}


def _result(loop, obs: _Observer, inj, spy: TorqueSpy) -> dict[str, Any]:
    first = loop.safety.faults_seen[0] if loop.safety.faults_seen else None
    return {"fault": None if first is None else first.cause, "fault_cycle": None if first is None else first.cycle,
            "fault_detail": None if first is None else first.detail,
            "safe_cycle": obs.safe_cycle,
            "tau_after": obs.tau_after, "limit": float(loop.safety.tau_max.max()),
            "moved_after_safe": obs.moved_after_safe, "rms_deg": obs.rms_deg(),
            "frames_lost": 0 if inj is None else inj.dropped,
            "injected": 0 if inj is None else inj.injected,
            "monitors": loop.status()["monitors"], **spy.summary()}


def _close(L) -> None:
    loop = L.loop
    loop.stop()
    for io in loop.buses.values():        # a bus an explicit reset reopened is not among L.buses
        if all(io.bus is not b for b in L.buses.values()):
            io.bus.shutdown()
    L.close()


def run_scenario(sc: Scenario | None, protocol: str, duration: float | None = None, start: float | None = None,
                 seed: int = 0) -> dict[str, Any]:
    """One row of the table in lockstep (sc None: the clean run the ride-through rows compare with)."""
    duration = (sc.duration if sc else 3.0) if duration is None else duration
    start = (sc.start if sc else 1.5) if start is None else start
    L = launch(lockstep_run(protocol, duration, sc.overrides_for(protocol) if sc else None))
    loop, sim = L.loop, L.sims[0]
    inj = None
    params = sc.params_for(protocol) if sc else {}
    try:
        if sc is not None and sc.kind not in HARNESS_KINDS:
            inj = injector(sim, FaultSpec(sc.kind, start=start, seed=seed, **params))
        watch = DriveWatch(sim)
        spy = TorqueSpy(loop.drivers, loop.safety.tau_max)
        for io in loop.buses.values():
            io.taps.append(spy)
        loop.start()
        loop.begin()
        clock_fault = _ClockFault(sc.kind, params, loop.clock, start, loop.T) \
            if sc is not None and sc.kind in ("cpu_hog", "host_freeze") else None
        obs = _Observer(loop, sim, start, sc is not None and sc.expect(protocol) != SAFE_DRIVE)
        reset, reset_t = _cycles(loop, sim, sc, obs, clock_fault, int(round(duration / loop.T)))
        out = _result(loop, obs, inj, spy)
        out.update(_drives_truth(loop, watch, start, reset_t))
        if reset is not None:
            f = loop.safety.fault
            out["reset"] = reset
            out["running_after_reset"] = loop.state == "running" and all(d.enabled for d in loop.drivers)
            out["fault_after_reset"] = None if f is None else str(f)
        return out
    finally:
        _close(L)
